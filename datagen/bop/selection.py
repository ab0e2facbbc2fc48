"""Frame selection in a BOP dataset: the split folder, YCB-V keyframe lists and BOP test targets."""

from __future__ import annotations

from pathlib import Path

from datagen.bop.io import BopFormatError, load_json


def check_split(split: str) -> str:
    """A split is one folder name under the dataset root (train_real, train_synt, train_pbr, test, ...)."""
    if not split or Path(split).name != split or split in (".", ".."):
        raise BopFormatError(f"a split must be a folder name directly under the dataset root, got {split!r}")
    return split


def read_keyframes(path: Path) -> list[tuple[int, int]]:
    """A YCB-V keyframe list (lines like '0048/000001': scene folder / image id, relative to the split) as (scene, im).

    A line is a path inside the split folder, so an absolute one or one with '..' points outside the dataset root.
    """
    path = Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path} is missing")
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise BopFormatError(f"{path} cannot be read as text: {err}") from None
    frames = []
    for number, line in enumerate(lines, start=1):
        line = line.strip()
        if not line:
            continue
        parts = Path(line).parts
        if Path(line).is_absolute() or ".." in parts:
            raise BopFormatError(f"{path} line {number}: {line!r} points outside the dataset root")
        names = [p for p in parts if p != "."]
        if len(names) != 2 or not all(n.isdecimal() for n in names):
            raise BopFormatError(f"{path} line {number}: expected SCENE/IMAGE like '0048/000001', got {line!r}")
        frames.append((int(names[0]), int(names[1])))
    return frames


def read_targets(path: Path) -> list[tuple[int, int]]:
    """The (scene, im) frames of a BOP targets file (test_targets_bop19.json: [{'scene_id', 'im_id', ...}, ...]).

    Targets select frames only: every annotated instance of a selected frame is imported (the file's obj_id /
    inst_count say what a method is asked to find, which is an evaluation matter).
    """
    path = Path(path)
    raw = load_json(path)
    if not isinstance(raw, list):
        raise BopFormatError(f"{path} must be a JSON list of targets")
    frames = set()
    for k, entry in enumerate(raw):
        try:
            frames.add((int(entry["scene_id"]), int(entry["im_id"])))
        except (TypeError, KeyError, ValueError):
            raise BopFormatError(f"{path}: target {k} needs integer scene_id and im_id, got {entry!r}") from None
    return sorted(frames)


def listed_frames(keyframes_file: Path | None, targets_file: Path | None) -> set[tuple[int, int]] | None:
    """The frames the list files name (their intersection when both are given); None when there is no list."""
    lists = []
    if keyframes_file is not None:
        lists.append(set(read_keyframes(keyframes_file)))
    if targets_file is not None:
        lists.append(set(read_targets(targets_file)))
    return set.intersection(*lists) if lists else None
