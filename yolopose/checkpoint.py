"""Training checkpoints: atomic writes, loadable with `torch.load(path, weights_only=True)`.

Everything stored is a tensor, a number, a string or a list/dict of those: the config as a JSON string, the object set
as arrays, RNG states as tensors. Nothing is pickled as an object, so a checkpoint is safe to load from anywhere and
does not break when a class is renamed.
"""

from __future__ import annotations

import json
import pickle
import random
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch

from datagen.format.atomic import open_atomic
from datagen.format.objects import METRIC_POINTS, OBJECT_ARRAYS, ObjectSetMeta
from yolopose.config import TrainConfig, config_from_json
from yolopose.model.detector import YOLOPose, build_model

CHECKPOINT_FORMAT = "yolopose-checkpoint"
CHECKPOINT_VERSION = 1
# torch.save's legacy (non-zip) format starts with this pickled magic number (torch.serialization.MAGIC_NUMBER).
_LEGACY_MAGIC = pickle.dumps(torch.serialization.MAGIC_NUMBER, protocol=2)


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or is not a yolopose checkpoint; the message names the file."""


def atomic_save(state: dict, path: str | Path) -> None:
    """Write durably (fsync) to a temp file, then rename: a kill or power loss leaves the old checkpoint or the new."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with open_atomic(path, fsync=True) as handle:
            torch.save(state, handle)
    except RuntimeError as err:
        # torch's writer reports a failed write (a full disk) as a RuntimeError about stream positions; the OSError
        # it caught says what happened.
        cause = err.__context__
        if isinstance(cause, OSError):
            raise OSError(cause.errno, f"{cause.strerror} (the previous {path.name} is unchanged)", str(path)) from None
        raise


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Load and check a checkpoint with the safe (weights-only) unpickler."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    container = _torch_container(path)
    if container is None:
        raise CheckpointError(f"{path} is not a checkpoint (neither a torch zip archive nor a legacy torch file)")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        # torch's message advises retrying with weights_only=False, which would run whatever the file holds.
        raise CheckpointError(
            f"{path} is not a yolopose checkpoint: it holds Python objects that a safe (weights-only) load refuses"
            f"{_refused_object(str(err))}; yolopose checkpoints hold tensors, numbers and strings only"
        ) from None
    except Exception as err:  # torch raises many types for truncated or damaged files
        raise CheckpointError(f"{path} is a damaged {container} (truncated or corrupted): {_first_line(err)}") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a yolopose checkpoint")
    if state.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path} has checkpoint version {state.get('version')}, expected {CHECKPOINT_VERSION}")
    return state


def _torch_container(path: Path) -> str | None:
    """'torch zip archive' or 'legacy torch file' by the file's first bytes; None for any other file."""
    try:
        with open(path, "rb") as stream:
            head = stream.read(len(_LEGACY_MAGIC))
    except OSError as err:
        raise CheckpointError(f"{path} cannot be read: {err.strerror}") from None
    if head.startswith(b"PK\x03\x04"):
        return "torch zip archive"
    return "legacy torch file" if head == _LEGACY_MAGIC else None


def _refused_object(message: str) -> str:
    """' (GLOBAL x.y)' from torch's weights-only refusal, '' where it names none."""
    found = re.search(r"GLOBAL ([\w.]+)", message)
    return f" ({found.group(1)})" if found else ""


def _first_line(err: Exception) -> str:
    """The first line of torch's error, without its advice to load with weights_only=False."""
    line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    return "a safe load failed" if "weights_only" in line else line


def meta_to_state(meta: ObjectSetMeta) -> dict:
    """The object set as tensors and strings, so evaluate / predict / export need no shards to rebuild the model.

    The arrays are ObjectSetMeta.to_arrays() (OBJECT_ARRAYS); names a list, models_info a JSON string.
    """
    state: dict[str, Any] = {name: torch.from_numpy(array) for name, array in meta.to_arrays().items()}
    state["names"] = list(meta.names)
    state["models_info"] = json.dumps(meta.models_info)
    return state


def meta_from_state(state: dict) -> ObjectSetMeta:
    arrays = {name: state[name].numpy() for name in (*OBJECT_ARRAYS, METRIC_POINTS) if name in state}
    return ObjectSetMeta.from_arrays(arrays, state["names"], json.loads(state["models_info"]), "checkpoint meta")


def capture_rng_state() -> dict:
    """This process's python, numpy, torch (and CUDA) generator states as tensors and numbers."""
    version, mt_state, gauss = random.getstate()
    _, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    state = {
        "python_version": int(version),
        "python_state": torch.tensor(mt_state, dtype=torch.int64),
        "python_gauss": float("nan") if gauss is None else float(gauss),
        "numpy_keys": torch.from_numpy(np_keys.astype(np.int64)),
        "numpy_pos": int(np_pos),
        "numpy_has_gauss": int(np_has_gauss),
        "numpy_gauss": float(np_gauss),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict) -> None:
    gauss = state["python_gauss"]
    random.setstate(
        (state["python_version"], tuple(state["python_state"].tolist()), None if np.isnan(gauss) else gauss)
    )
    np.random.set_state(
        (
            "MT19937",
            state["numpy_keys"].numpy().astype(np.uint32),
            state["numpy_pos"],
            state["numpy_has_gauss"],
            state["numpy_gauss"],
        )
    )
    torch.set_rng_state(state["torch"].cpu())
    if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])


def unwrap_model(model: torch.nn.Module) -> torch.nn.Module:
    """The plain module under DistributedDataParallel and torch.compile wrappers (its state_dict has clean keys)."""
    while True:
        if isinstance(model, torch.nn.parallel.DistributedDataParallel):
            model = model.module
        elif hasattr(model, "_orig_mod"):
            model = model._orig_mod
        else:
            return model


def build_checkpoint(
    *,
    model: torch.nn.Module,
    config_json: str,
    meta: ObjectSetMeta,
    training: dict | None = None,
) -> dict:
    """A checkpoint dict; `training` holds optimizer / scaler / counters / RNG states for resume."""
    state = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": config_json,
        "meta": meta_to_state(meta),
        "model": unwrap_model(model).state_dict(),
    }
    if training is not None:
        state["training"] = training
    return state


def load_trained_model(
    path: str | Path, device: str | torch.device = "cpu"
) -> tuple[YOLOPose, TrainConfig, ObjectSetMeta]:
    """The model of a checkpoint in eval mode on `device`, with its TrainConfig and object set."""
    state = load_checkpoint(path)
    config = config_from_json(state["config"])
    meta = meta_from_state(state["meta"])
    model = build_model(config.model, meta)
    missing, unexpected = model.load_state_dict(state["model"], strict=False)
    if missing or unexpected:
        raise CheckpointError(
            f"{path}: the weights do not fit the model of its config "
            f"(missing {missing[:3]}, unexpected {unexpected[:3]})"
        )
    return model.to(device).eval(), config, meta
