"""How many worker processes a generate or import run uses: the request, capped by the work and the cores.

A worker beyond the shards still to write has nothing to do, and one beyond the usable cores only competes for them
(each renders or encodes full-time), so the run uses fewer and says so in one line on stderr.
"""

from __future__ import annotations

import os

from datagen.format.cli import note


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask where the OS has one, e.g. under a batch scheduler)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def worker_count(requested: int, shards: int) -> int:
    """`requested` workers, at most one per shard to write and per usable core (at least 1); a reduction is noted."""
    cores = usable_cores()
    count = max(1, min(requested, shards, cores))
    if shards and count < requested:
        reason = f"{shards} shard(s) to write" if shards <= cores else f"{cores} usable CPU cores"
        note(f"--workers {requested} is more than the {reason}; using {count}")
    return count
