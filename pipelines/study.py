"""The machinery every study shares: typed YAML configs, parts, resumable steps, tables, figures and the CLI.

A study (pipelines/datasize.py, rotest_vs_epnp.py, keypoint_ablation.py, query_analysis.py) is a `Study`: a
config class, a `prepare` step (data every part needs), a list of independent parts (one training per subset or
variant) and an `aggregate` step that turns the parts' metrics into the paper's figure, a table and report.md.
The command line is the same for all:

    yolopose-study-NAME run CONFIG [--out DIR] [--part I] [dotted.key=value ...]
    yolopose-study-NAME aggregate CONFIG [--out DIR]
    yolopose-study-NAME parts CONFIG          # the part list, index per line (for job arrays)

CONFIG is a YAML path or a built-in name (`smoke`, `paper`: pipelines/configs/NAME_<study>.yaml). `run` without
`--part` prepares, runs every part and aggregates; `run --part I` prepares and runs part I only (a job-array task),
and `aggregate` collects whatever parts have finished. Every step (dataset, training, evaluation) ends by writing
one JSON record atomically; a rerun skips every step whose record exists, so a killed study continues where it
stopped (a training in progress resumes from its last.pt). The out folder remembers its config once something was
computed in it (data or a part's output): running another config into it is then refused instead of mixing results.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Generic, TypeVar

import yaml
from pydantic import ValidationError

from datagen.format.atomic import write_bytes_atomic, write_text_atomic
from datagen.format.cli import INPUT_ERRORS, OneLineParser, one_line
from datagen.format.config import StrictConfig
from datagen.format.locks import held_lock
from yolopose.cli import EXIT_BAD_INPUT, EXIT_TRAINING_FAILED
from yolopose.config import ConfigError, apply_override, format_validation_error, parse_override
from yolopose.train import TrainingError

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
PARTS_DIR = "parts"
METRICS_NAME = "metrics.json"
CONFIG_RECORD = "study_config.json"
# Where the results go and how many threads compute them: a rerun or an aggregate may change these and still
# belong to the same study.
RUN_ENVIRONMENT_FIELDS = {"out", "torch_threads"}
PARTS_LOCK_NAME = "parts.lock"  # one locked range per part being run (datagen.format.locks)


class StudyError(RuntimeError):
    """A study that cannot go on (missing inputs, a preempted training, another config in the out folder)."""


class PartSkipped(Exception):  # noqa: N818 (a signal, not an error)
    """A part that cannot run here (e.g. its data is absent): logged with the reason, no record written."""


class StudyConfig(StrictConfig):
    """Fields common to every study config; each study adds its own."""

    out: str = "runs/study"


C = TypeVar("C", bound=StudyConfig)


def config_path(path_or_name: str | Path, study: str) -> Path:
    """A YAML path, or a built-in name ('smoke', 'paper') as pipelines/configs/NAME_STUDY.yaml."""
    path = Path(path_or_name)
    if path.is_file():
        return path
    builtin = CONFIG_DIR / f"{path.name}_{study}.yaml"
    if path.suffix == "" and path.parent == Path(".") and builtin.is_file():
        return builtin
    names = sorted(p.stem.removesuffix(f"_{study}") for p in CONFIG_DIR.glob(f"*_{study}.yaml"))
    raise ConfigError(f"study config {path} does not exist (built-in configs for {study}: {', '.join(names)})")


def load_study_config(cls: type[C], path_or_name: str | Path, study: str, overrides: Sequence[str] = ()) -> C:
    """Read a study config, apply `dotted.key=value` overrides, validate; raises ConfigError (one line)."""
    path = config_path(path_or_name, study)
    try:
        tree = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: not valid YAML ({str(err).splitlines()[0]})") from None
    if not isinstance(tree, dict):
        raise ConfigError(f"{path}: the top level must be a mapping, got {type(tree).__name__}")
    for text in overrides:
        keys, value = parse_override(text)
        apply_override(tree, keys, value, text)
    try:
        return cls.model_validate(tree)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, str(path), cls)) from None


def log(message: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {message}", flush=True)


def write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(data, indent=2, allow_nan=False) + "\n")


def read_json(path: Path) -> Any:
    return json.loads(path.read_text(encoding="utf-8"))


def run_step(record: Path, compute: Callable[[], dict], what: str) -> dict:
    """The record of a finished step, or compute it and write the record atomically (the step's last output)."""
    if record.is_file():
        log(f"skip {what}: done ({record})")
        return read_json(record)
    log(f"run {what}")
    start = time.monotonic()
    result = {**compute(), "seconds": round(time.monotonic() - start, 1)}
    write_json(record, result)
    log(f"done {what} in {result['seconds']:.0f} s")
    return result


def write_npz(path: Path, arrays: dict[str, Any]) -> None:
    """Arrays as a compressed .npz, atomically (raw per-instance data beside a part's metrics)."""
    import numpy as np

    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(path, buffer.getvalue())


def dataset_dirs(out: Path, given: dict[str, Path | None]) -> dict[str, Path]:
    """Where each dataset is: the given shards, or the generated ones under out/data/NAME."""
    return {name: path if path is not None else out / "data" / name for name, path in given.items()}


def prepare_datasets(
    out: Path, given: dict[str, Path | None], generate: Callable[[str, Path], dict]
) -> dict[str, Path]:
    """Generate the datasets that are not given (`generate(name, dir)`, one record each, skipped when done); the
    given ones must exist. Returns dataset_dirs."""
    dirs = dataset_dirs(out, given)
    for name, path in dirs.items():
        if given[name] is None:
            run_step(out / "data" / f"{name}.json", lambda n=name, p=path: generate(n, p), f"data {name}")
        elif not path.is_dir():
            raise StudyError(f"{name} shards {path} do not exist")
    return dirs


def set_torch_threads(threads: int | None) -> None:
    """torch's CPU threads for a study's training and evaluation (None: torch's default)."""
    if threads is not None:
        import torch

        torch.set_num_threads(threads)


def train_model(base_config: str, overrides: Sequence[str], what: str) -> dict:
    """Train `base_config` with `overrides` (they set run.dir) in this process; a resumed run continues its last.pt.

    Returns the step record: the checkpoint (last.pt) and the overrides. A preempted training raises StudyError.
    """
    from yolopose.config import load_train_config
    from yolopose.train import LAST, train

    train_config = load_train_config(base_config, list(overrides))
    result = train(train_config)
    if result.preempted:
        raise StudyError(f"the training of {what} was preempted; rerun to resume it")
    return {"checkpoint": str(Path(train_config.run.dir) / LAST), "overrides": list(overrides)}


def write_table(out_dir: Path, stem: str, rows: list[dict], columns: Sequence[tuple[str, str, str]]) -> list[Path]:
    """`stem.md` (cells formatted by their spec) and `stem.csv` (full precision); columns are (key, title, spec)."""

    def cell(value: Any, spec: str) -> str:
        if value is None or (isinstance(value, float) and value != value):
            return "-"
        return format(value, spec) if spec else str(value)

    lines = ["| " + " | ".join(title for _, title, _ in columns) + " |", "|" + "---:|" * len(columns)]
    lines += ["| " + " | ".join(cell(row.get(key), spec) for key, _, spec in columns) + " |" for row in rows]
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow([key for key, _, _ in columns])
    writer.writerows([["" if row.get(key) is None else row.get(key) for key, _, _ in columns] for row in rows])
    paths = [out_dir / f"{stem}.md", out_dir / f"{stem}.csv"]
    out_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(paths[0], "\n".join(lines) + "\n")
    write_text_atomic(paths[1], buffer.getvalue())
    return paths


def save_figure(figure: Any, path: Path, dpi: int = 120) -> Path:
    """A matplotlib Figure as PNG, atomically."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi, bbox_inches="tight")
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(path, buffer.getvalue())
    return path


def new_figure(width: float = 7.0, height: float = 4.5) -> Any:
    """A Figure on the Agg canvas (pyplot's global state stays untouched)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width, height))
    FigureCanvasAgg(figure)
    return figure


@dataclass(frozen=True)
class Study(Generic[C]):
    """What a study provides; `run_part` returns the part's metrics (JSON-ready), `aggregate` writes the report.

    `consumes`: the studies whose parts this one takes as its input (through `part_record`), declared here so that
    the table of studies (pipelines/studies.py) shows every dependency between them.
    """

    name: str
    description: str
    config_cls: type[C]
    parts: Callable[[C], list[str]]
    prepare: Callable[[C, Path], None]
    run_part: Callable[[C, Path, str], dict]
    aggregate: Callable[[C, Path, dict[str, dict], list[str]], list[Path]]
    consumes: tuple[Study, ...] = ()

    def main(self, argv: Sequence[str] | None = None) -> int:
        """The study's console entry: each study module's `main` (pyproject.toml's scripts)."""
        return study_main(self, argv)


def part_dir(out: Path, name: str) -> Path:
    return out / PARTS_DIR / name


def select_part(parts: list[str], index: int) -> str:
    if not 0 <= index < len(parts):
        raise ConfigError(f"--part {index} is not in 0..{len(parts) - 1} (parts: {', '.join(parts)})")
    return parts[index]


def computed_anything(out: Path) -> bool:
    """Whether a step wrote into the out folder: generated data or any output of a part."""
    return any(path.is_file() for name in ("data", PARTS_DIR) for path in (out / name).rglob("*"))


def claim_out_dir(config: StudyConfig, out: Path, study: str) -> None:
    """Record the config in the out folder, or refuse if the folder holds another config's results.

    The recorded config is read back through the current config class, so a field added later with a default does
    not make an old folder look foreign. A folder where nothing was computed yet (every part skipped, or a config
    that failed before its first step) takes the new config.
    """
    record = out / CONFIG_RECORD
    current = config.model_dump(mode="json", exclude=RUN_ENVIRONMENT_FIELDS)
    if record.is_file():
        stored = read_json(record)
        try:
            same = (
                stored.get("study") == study
                and type(config)
                .model_validate(stored["config"])
                .model_dump(mode="json", exclude=RUN_ENVIRONMENT_FIELDS)
                == current
            )
        except (ValidationError, KeyError, AttributeError):
            same = False
        if same:
            return
        if computed_anything(out):
            raise StudyError(f"{out} holds results of another {study} config ({record}); use another --out")
    write_json(record, {"study": study, "config": current})


def run_study(study: Study, config: C, out: Path, part: int | None = None) -> list[Path]:
    """Prepare, run one part (`part`) or all, and aggregate what is finished (all parts only); returns written files."""
    claim_out_dir(config, out, study.name)
    names = study.parts(config)
    chosen = names if part is None else [select_part(names, part)]
    study.prepare(config, out)
    skipped = {}
    for name in chosen:
        # One process per part: a second (a requeued job-array task whose first instance still runs) is refused.
        lock = held_lock(out / PARTS_LOCK_NAME, f"part {name} of {out} is being run", index=names.index(name))
        try:
            with lock:
                run_step(part_dir(out, name) / METRICS_NAME, partial(study.run_part, config, out, name), f"part {name}")
        except PartSkipped as reason:
            log(f"skip part {name}: {reason}")
            skipped[name] = str(reason)
    if part is None:
        return aggregate_study(study, config, out, skipped)
    return [path for path in [part_dir(out, chosen[0]) / METRICS_NAME] if path.is_file()]


def part_record(study: Study, config: str | Path, out: Path | None, part: str) -> dict:
    """The metrics record of part `part` of `study` (one its caller declares in `consumes`), run first unless it has
    finished.

    `config` is that study's config (a YAML path or a built-in name), `out` its out folder (None: the config's).
    """
    study_config = load_study_config(study.config_cls, config, study.name)
    study_out = Path(study_config.out) if out is None else out
    names = study.parts(study_config)
    if part not in names:
        raise StudyError(f"{config} has no part {part} (its parts: {', '.join(names)})")
    log(f"part {part} of the {study.name} study in {study_out}")
    run_study(study, study_config, study_out, names.index(part))
    return read_json(part_dir(study_out, part) / METRICS_NAME)


def aggregate_study(study: Study, config: C, out: Path, skipped: dict[str, str] | None = None) -> list[Path]:
    """Collect the finished parts' metrics and let the study write its figure, tables and report.md.

    `skipped`: the parts this run skipped and why, named when no part has finished."""
    claim_out_dir(config, out, study.name)
    metrics, missing = {}, []
    for name in study.parts(config):
        path = part_dir(out, name) / METRICS_NAME
        if path.is_file():
            metrics[name] = read_json(path)
        else:
            missing.append(name)
    if not metrics and skipped:
        reasons = "; ".join(f"part {name}: {reason}" for name, reason in skipped.items())
        raise StudyError(f"no part of {out} has finished: skipped {reasons}")
    if not metrics:
        command = f"yolopose-study-{study.name.replace('_', '-')} run CONFIG --out {out}"
        raise StudyError(f"no part of {out} has finished yet: run `{command}` (or `... --part I` per part) first")
    if missing:
        log(f"aggregating without the unfinished parts {', '.join(missing)}")
    write_json(out / "parts_metrics.json", metrics)
    return [out / "parts_metrics.json", *study.aggregate(config, out, metrics, missing)]


COMMANDS = {
    "run": "prepare, run the parts (or only part I with --part I) and aggregate",
    "aggregate": "collect the finished parts' metrics into the figure, tables and report.md",
    "parts": "list the parts with their --part index",
}


def _parser(study: Study) -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=f"yolopose-study-{study.name.replace('_', '-')}",
        description=f"{study.description}. Commands: " + "; ".join(f"{k}: {v}" for k, v in COMMANDS.items()),
    )
    parser.add_argument("command", choices=list(COMMANDS))
    parser.add_argument("config", help="study config YAML, or a built-in name: smoke, paper")
    parser.add_argument("overrides", nargs="*", help="dotted.key=value overrides of the study config")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: the config's `out`)")
    parser.add_argument("--part", type=int, default=None, help="run: this part only (0-based job-array index)")
    return parser


def study_main(study: Study, argv: Sequence[str] | None = None) -> int:
    """The console entry of a study; bad input is one line on stderr and exit status 2."""
    parser = _parser(study)
    args = parser.parse_intermixed_args(argv)
    if args.part is not None and args.command != "run":
        parser.error("--part goes with the run command")
    try:
        config = load_study_config(study.config_cls, args.config, study.name, args.overrides)
        out = Path(config.out) if args.out is None else args.out
        if args.command == "parts":
            for index, name in enumerate(study.parts(config)):
                print(f"{index}\t{name}")
            return 0
        if args.command == "run":
            written = run_study(study, config, out, args.part)
        else:
            written = aggregate_study(study, config, out)
        log("wrote " + ", ".join(str(p) for p in written))
        return 0
    except (TrainingError, StudyError) as err:
        print(f"{parser.prog}: error: {one_line(err)}", file=sys.stderr)
        return EXIT_TRAINING_FAILED
    except INPUT_ERRORS as err:
        print(f"{parser.prog}: error: {one_line(err)}", file=sys.stderr)
        return EXIT_BAD_INPUT
