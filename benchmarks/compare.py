"""Compare two evaluations of the same frames: each figure of both, and A - B with its 95 % paired bootstrap interval.

A and B are evaluation directories (`yolopose evaluate ... --out DIR`, the demo's eval/, generalize's eval/): their
instances.csv and images.csv hold the per-instance errors and per-image counts. Every resample draws the same scenes
for both runs (yolopose.evaluate.intervals.paired_differences), so a difference whose interval excludes 0 is one
the held-out set resolves. Evaluations of other frames, or at another score threshold, are refused in one line.

    python -m benchmarks.compare runs/demo_seed1/eval runs/demo/eval
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from datagen.format.cli import EXIT_BAD_INPUT, OneLineParser
from yolopose.evaluate.intervals import (
    CONFIDENCE,
    FIGURES,
    IntervalError,
    SceneErrors,
    paired_differences,
    scene_intervals,
)


def score_threshold(eval_dir: Path) -> float:
    path = eval_dir / "metrics.json"
    if not path.is_file():
        raise IntervalError(f"{path} does not exist (an evaluation directory of `yolopose evaluate` holds it)")
    return float(json.loads(path.read_text())["score_threshold"])


def compare(a_dir: Path, b_dir: Path) -> str:
    """The comparison's lines: per figure A and B with their own intervals, then A - B with the paired one."""
    thresholds = score_threshold(a_dir), score_threshold(b_dir)
    if thresholds[0] != thresholds[1]:
        raise IntervalError(f"{a_dir} and {b_dir} count detections at other score thresholds {thresholds}")
    a, b = SceneErrors.read(a_dir), SceneErrors.read(b_dir)
    differences = paired_differences(a, b, (str(a_dir), str(b_dir)))
    own = scene_intervals(a), scene_intervals(b)
    lines = [
        f"A = {a_dir}, B = {b_dir}: {len(a.scenes)} scenes, {len(a.image_scene_id)} images; "
        f"{CONFIDENCE:.0%} bootstrap intervals over the scenes (the difference's paired)"
    ]
    for key, title in FIGURES:
        digits = 2 if key == "cardinality_error" else 1
        d = differences[key]
        verdict = "resolved" if d.low > 0 or d.high < 0 else "not resolved"
        lines.append(
            f"{title:>18}: A {own[0][key].text(digits)}  B {own[1][key].text(digits)}  "
            f"A - B {d.text(digits)}  ({verdict})"
        )
    return "\n".join(lines)


def main() -> None:
    parser = OneLineParser(prog="benchmarks.compare", description=__doc__.splitlines()[0])
    parser.add_argument("a", type=Path, help="evaluation directory A")
    parser.add_argument("b", type=Path, help="evaluation directory B (the same frames)")
    args = parser.parse_args()
    try:
        print(compare(args.a, args.b))
    except IntervalError as err:
        print(f"benchmarks.compare: error: {err}", file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)


if __name__ == "__main__":
    main()
