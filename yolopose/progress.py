"""Progress for people on stderr: a tqdm bar on an interactive terminal, plain lines in a log file.

A bar's carriage returns would fill a log file with fragments, so where stderr is not a terminal a long loop prints
a line every LINE_INTERVAL_S seconds and one at its end. Training has its own report of epochs and evaluations
(yolopose.train.logger.TrainingProgress); evaluate and predict wrap their pass over the frames in `progress_over`.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import TextIO, TypeVar

from tqdm import tqdm

# Non-interactive output: at most one line this often inside a long loop.
LINE_INTERVAL_S = 60.0
T = TypeVar("T")


def progress_over(
    items: Iterable[T], total: int | None, what: str, *, stream: TextIO | None = None, interactive: bool | None = None
) -> Iterator[T]:
    """`items`, reporting `what` (e.g. "evaluate: frames") on stderr as they are consumed."""
    stream = sys.stderr if stream is None else stream
    if stream.isatty() if interactive is None else interactive:
        yield from tqdm(items, total=total, desc=what, file=stream)
        return
    start = last = time.monotonic()
    count = 0
    of = f"/{total}" if total is not None else ""
    for item in items:
        yield item
        count += 1
        if time.monotonic() - last >= LINE_INTERVAL_S:
            last = time.monotonic()
            print(f"{what} {count}{of} ({(last - start) / 60:.1f} min)", file=stream, flush=True)
    print(f"{what} {count}{of} done in {time.monotonic() - start:.0f} s", file=stream, flush=True)
