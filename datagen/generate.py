"""The generator driver: a config, a shard plan, and workers that render whole sequences into atomic shards.

Every shard is a pure function of (config, shard index): shard `s` holds scene ids `s*k .. s*k+k-1` and a sequence is
a pure function of (seed, scene_id). So the number of workers, the shard range a job is given, and how often it was
killed and resumed change nothing in the output; the manifest (written by datagen.format.shards) is the only record of
what is finished.
"""

from __future__ import annotations

import ctypes
import math
import multiprocessing
import os
import pickle
import queue
import signal
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from tqdm import tqdm

from datagen.format.atomic import file_sha256
from datagen.format.camera import Camera
from datagen.format.config import StrictConfig
from datagen.format.objects import ObjectSetError
from datagen.format.shards import (
    MANIFEST_NAME,
    DatasetError,
    Frame,
    ShardRecord,
    ShardWriter,
    check_output_dir,
    dataset_config,
    init_dataset,
)
from datagen.format.shards.manifest import listed_intact_shards
from datagen.objects import ObjectSet, load_object_set, model_files
from datagen.rendering.renderer import RenderConfig, Renderer
from datagen.scenes.config import SceneConfig
from datagen.scenes.sampling import prepare_objects
from datagen.sequence import render_sequence
from datagen.workers import worker_count

# A shard is the unit of loss on a kill and of work per job; beyond this it is too coarse to resume cheaply.
MAX_FRAMES_PER_SHARD = 10_000
# How long the driver waits on its workers before checking that none of them died without reporting.
_POLL_SECONDS = 1.0
# How long a terminated worker may take to finish its current frame and clean up before it is killed.
_STOP_SECONDS = 60.0


class GenerationError(RuntimeError):
    """A worker failed in a way that carries no project error (e.g. it was killed); the message says which."""


class GeneratorConfig(StrictConfig):
    """Everything that determines the dataset. Execution details (workers, shard range) are deliberately absent."""

    objects: str = Field("builtin", description="'builtin' for the stand-ins, else a BOP models directory")
    obj_ids: list[int] | None = Field(None, description="BOP object ids to use; None for all of the source")
    num_sequences: int = Field(100, gt=0)
    frames_per_sequence: int = Field(50, gt=0)
    sequences_per_shard: int = Field(10, gt=0, description="default: 500 frames per shard")
    seed: int = Field(0, ge=0)
    scene: SceneConfig = Field(default_factory=SceneConfig)
    camera: Camera = Field(default_factory=Camera)
    min_visib_fract: float = Field(0.1, ge=0.0, le=1.0)
    image_encoding: Literal["jpeg", "png"] = "jpeg"
    jpeg_quality: int = Field(90, ge=1, le=100)
    with_depth: bool = False
    with_masks: bool = False
    backend: Literal["egl", "osmesa"] = "egl"
    render: RenderConfig = Field(default_factory=RenderConfig)

    @field_validator("objects", mode="before")
    @classmethod
    def _absolute_models_dir(cls, value: str | Path | None) -> str:
        # Stored in the manifest: an absolute path makes a resume from another working directory match.
        if value is None or str(value) == "builtin":
            return "builtin"
        return str(Path(value).expanduser().resolve())

    @field_validator("obj_ids")
    @classmethod
    def _sorted_unique_ids(cls, value: list[int] | None) -> list[int] | None:
        if value is None:
            return None
        if not value:
            raise ValueError("obj_ids must name at least one object (or be omitted for all)")
        if min(value) < 1:
            raise ValueError(f"BOP object ids start at 1, got {min(value)}")
        return sorted(set(value))

    @model_validator(mode="after")
    def _shard_size(self) -> GeneratorConfig:
        frames = self.sequences_per_shard * self.frames_per_sequence
        if frames > MAX_FRAMES_PER_SHARD:
            raise ValueError(
                f"sequences_per_shard x frames_per_sequence = {frames} frames per shard; "
                f"keep it at most {MAX_FRAMES_PER_SHARD} so a killed job loses little"
            )
        return self

    @property
    def num_shards(self) -> int:
        return math.ceil(self.num_sequences / self.sequences_per_shard)

    def shard_scene_ids(self, shard_index: int) -> range:
        """The scene ids of shard `shard_index`: s*k .. s*k+k-1, the last shard possibly shorter."""
        k = self.sequences_per_shard
        return range(shard_index * k, min((shard_index + 1) * k, self.num_sequences))

    def shard_frames(self, shard_index: int) -> int:
        return len(self.shard_scene_ids(shard_index)) * self.frames_per_sequence


def check_shard_range(config: GeneratorConfig, shard_range: range | None) -> range:
    """The shards to generate: all by default; a range must lie inside 0..num_shards and be non-empty."""
    if shard_range is None:
        return range(config.num_shards)
    if shard_range.step != 1 or shard_range.start < 0 or shard_range.stop <= shard_range.start:
        raise ValueError(
            f"shard range {shard_range.start}:{shard_range.stop} must be START:STOP with 0 <= START < STOP"
        )
    if shard_range.stop > config.num_shards:
        raise ValueError(
            f"shard range {shard_range.start}:{shard_range.stop} exceeds the {config.num_shards} shards of "
            f"{config.num_sequences} sequences at {config.sequences_per_shard} per shard"
        )
    return shard_range


def open_renderer(config: GeneratorConfig) -> Renderer:
    return Renderer(config.camera, backend=config.backend, config=config.render)


def model_checksums(config: GeneratorConfig, objects: ObjectSet) -> dict[str, str]:
    """sha256 of every file the object meshes come from (PLYs and their textures), by file name; {} for builtin."""
    if config.objects == "builtin":
        return {}
    return {path.name: file_sha256(path) for path in model_files(config.objects, objects.ids)}


def check_model_files(out_dir: Path, models_dir: str, checksums: dict[str, str]) -> None:
    """A resume must read the very model files the dataset was started with; the first one that changed is named."""
    if not (out_dir / MANIFEST_NAME).is_file():
        return
    stored = dataset_config(out_dir).get("model_files")
    if not isinstance(stored, dict):
        return  # a dataset of another config: init_dataset names the differing keys
    for name in sorted(set(stored) | set(checksums)):
        if stored.get(name) != checksums.get(name):
            state = "is new" if name not in stored else "is no longer used" if name not in checksums else "changed"
            raise DatasetError(
                f"model file {Path(models_dir) / name} {state} since dataset {out_dir} was started; "
                "a resume needs the same files"
            )


def write_shard(
    config: GeneratorConfig,
    out_dir: Path,
    shard_index: int,
    objects: ObjectSet,
    renderer: Renderer,
    on_frame: Callable[[], None] = lambda: None,
) -> ShardRecord:
    """Render the sequences of one shard and commit it; on any exception the writer leaves no file behind."""
    with ShardWriter(
        out_dir,
        shard_index,
        objects=objects.meta(),
        source="generated",
        seed=config.seed,
        config=config.model_dump(mode="json"),
        image_encoding=config.image_encoding,
        jpeg_quality=config.jpeg_quality,
    ) as writer:
        for scene_id in config.shard_scene_ids(shard_index):
            for frame in _sequence_frames(config, objects, renderer, scene_id):
                writer.add(frame)
                on_frame()
            release_freed_memory()
        return writer.commit()


def _sequence_frames(config: GeneratorConfig, objects: ObjectSet, renderer: Renderer, scene_id: int) -> Iterator[Frame]:
    return render_sequence(
        objects,
        config.scene,
        renderer,
        config.seed,
        scene_id,
        config.frames_per_sequence,
        min_visib_fract=config.min_visib_fract,
        with_depth=config.with_depth,
        with_masks=config.with_masks,
    )


def release_freed_memory() -> None:
    """Return the C heap's free pages to the OS after a sequence; a no-op where the C library is not glibc."""
    # glibc keeps freed pages for reuse: what each scene freed (meshes, textures, its PyBullet world) stayed resident
    # and fragmented the heap, a little more after every sequence (docs/datagen-scenes.md, "Memory").
    libc = ctypes.CDLL(None)
    if hasattr(libc, "malloc_trim"):
        libc.malloc_trim(0)


def generate_dataset(
    config: GeneratorConfig,
    out_dir: str | Path,
    *,
    shard_range: range | None = None,
    workers: int = 1,
    progress: bool = True,
    report: Callable[[str], None] | None = None,
) -> list[ShardRecord]:
    """Generate (or resume) the shards of `shard_range` into `out_dir`; returns their records in shard order.

    The object set and the render backend are checked before anything is written, so bad input leaves no files.
    Shards already in the manifest are skipped once their files match their entries (size and SHA-256); a missing or
    damaged one is rendered again, byte-identical to the lost one. The manifest must have been made with the same
    config. `report` gets one line per damaged shard, and one when some of the shards are there already
    ("resuming: ..." or "already complete: ...").
    """
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    shards = check_shard_range(config, shard_range)
    out_dir = Path(out_dir)
    objects = load_object_set(config.objects, config.obj_ids)
    unknown = sorted(set(config.scene.obj_ids or ()) - set(objects.ids))
    if unknown:  # otherwise only the first scene to draw one would notice, after the dataset was created
        raise ObjectSetError(f"scene.obj_ids {unknown} are not in the object set {objects.ids}")
    checksums = model_checksums(config, objects)
    check_output_dir(out_dir)
    check_model_files(out_dir, config.objects, checksums)
    prepare_objects(objects, config.scene)  # once here, so that workers read the per-object cache
    with open_renderer(config) as renderer:
        init_dataset(out_dir, {**config.model_dump(mode="json"), "model_files": checksums}, config.num_shards)
        done = listed_intact_shards(out_dir, shards, report)
        todo = [s for s in shards if s not in done]
        if report is not None and len(todo) < len(shards):
            report(_resume_line(config, shards, len(shards) - len(todo)))
        workers = worker_count(workers, len(todo))
        bar = tqdm(
            total=sum(config.shard_frames(s) for s in shards),
            initial=sum(config.shard_frames(s) for s in shards if s in done),
            unit="frame",
            desc=f"datagen {out_dir.name}",
            disable=not progress,
        )
        with bar:
            if workers == 1:
                for shard_index in todo:
                    done[shard_index] = write_shard(config, out_dir, shard_index, objects, renderer, bar.update)
            else:
                # The driver's renderer stays open only as the probe above; each worker opens its own.
                done.update(_run_workers(config, out_dir, todo, workers, bar.update))
    return [done[s] for s in shards]


def _resume_line(config: GeneratorConfig, shards: range, present: int) -> str:
    what = f"{len(shards)} shards" + (
        "" if len(shards) == config.num_shards else f" in range {shards.start}:{shards.stop}"
    )
    if present == len(shards):
        return f"already complete: nothing to do (all {what} present)"
    return f"resuming: {present} of {what} present"


def _run_workers(
    config: GeneratorConfig, out_dir: Path, todo: list[int], workers: int, on_frame: Callable[[], None]
) -> dict[int, ShardRecord]:
    # 'spawn': an EGL/OSMesa context does not survive fork, and each worker must build its own.
    context = multiprocessing.get_context("spawn")
    tasks, events = context.Queue(), context.Queue()
    for shard_index in todo:
        tasks.put(shard_index)
    for _ in range(workers):
        tasks.put(None)
    procs = [
        context.Process(target=_worker_main, args=(config.model_dump_json(), str(out_dir), tasks, events), daemon=True)
        for _ in range(workers)
    ]
    for proc in procs:
        proc.start()
    records: dict[int, ShardRecord] = {}
    try:
        while len(records) < len(todo):
            try:
                kind, payload = events.get(timeout=_POLL_SECONDS)
            except queue.Empty:
                _check_alive(procs)
                continue
            if kind == "frame":
                on_frame()
            elif kind == "done":
                records[payload.shard_index] = payload
            else:
                raise payload
    except BaseException:
        # An error, Ctrl-C or SIGTERM here: SIGTERM makes each worker drop its shard (temp file included) at its next
        # frame; one that does not stop in time is killed, and a rerun deletes the temp file it leaves.
        for proc in procs:
            if proc.is_alive():
                proc.terminate()
        for proc in procs:
            proc.join(_STOP_SECONDS)
            if proc.is_alive():
                proc.kill()
        raise
    finally:
        for proc in procs:  # on success they have their end-of-queue marker and leave by themselves
            proc.join()
    return records


def _check_alive(procs: list[multiprocessing.process.BaseProcess]) -> None:
    dead = [p for p in procs if p.exitcode not in (None, 0)]
    if dead:
        raise GenerationError(f"a generator worker died with exit code {dead[0].exitcode} before reporting")


class _StopWorker(Exception):
    """The driver terminated this worker, or died (even by SIGKILL): drop the shard in progress and leave."""


def _worker_main(config_json: str, out_dir: str, tasks: multiprocessing.Queue, events: multiprocessing.Queue) -> None:
    # SIGTERM only sets a flag that is acted on between frames: an exception raised at an arbitrary point could land
    # in the middle of closing the HDF5 file or the OpenGL context. Ctrl-C reaches the whole process group: only the
    # driver handles it (and terminates the workers), so it is reported once.
    terminated = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: terminated.set())
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()

    def check_stop() -> None:
        if terminated.is_set() or os.getppid() != parent:
            raise _StopWorker

    def on_frame() -> None:
        check_stop()
        events.put(("frame", None))

    config = GeneratorConfig.model_validate_json(config_json)
    try:
        objects = load_object_set(config.objects, config.obj_ids)
        with open_renderer(config) as renderer:
            for shard_index in iter(tasks.get, None):
                check_stop()
                events.put(("done", write_shard(config, Path(out_dir), shard_index, objects, renderer, on_frame)))
    except _StopWorker:
        return
    except Exception as err:  # reported to the driver, which re-raises it as its own
        events.put(("error", _picklable(err)))


def _picklable(err: Exception) -> Exception:
    try:
        pickle.loads(pickle.dumps(err))
        return err
    except Exception:
        return GenerationError(f"{type(err).__name__}: {err}")
