"""Print which part of a trained model limits its poses on one data directory (yolopose.evaluate.diagnose).

python -m benchmarks.diagnose runs/generalize/run/last.pt runs/generalize/data/test
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from yolopose.evaluate.diagnose import diagnose_summary, summary_text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("data_dir", type=Path)
    parser.add_argument("--max-frames", type=int, help="evenly spaced subset")
    parser.add_argument("--score-threshold", type=float, default=0.5)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    summary = diagnose_summary(args.checkpoint, args.data_dir, args.max_frames, args.score_threshold)
    print(
        f"{args.data_dir}: {summary['instances']:.0f} instances; object predicted {summary['predicted']:.1f} %, at "
        f"score >= {args.score_threshold:g} {summary['confident']:.1f} %; medians: {summary_text(summary)}, ADD "
        f"RotEst {100 * summary['add_m']:.1f} cm / EPnP {100 * summary['epnp_add_m']:.1f} cm; image dependence "
        f"(per-query spread of box centres over the images) {summary['spread_px']:.1f} px"
    )


if __name__ == "__main__":
    main()
