"""One owner per run folder: `dipper train` and `dipper serve` hold an exclusive lock on it.

Two trainers on one folder would interleave checkpoints, metrics rows and pairs, and two servers
would lease the same pairs to different annotators (``db/pair_queue.py`` keeps the leases in one
process's memory). The lock is ``flock`` on ``run_dir/owner.lock``: the kernel drops it when its
process ends, however it ends (``kill -9`` included), so a stale file never blocks a rerun. The
file names the holder (command, pid, start time) so the refusal can say who it is. `dipper serve`
holds the lock for its trainer child as well (the child passes ``own_run_dir=False``). Readers
(`dipper eval`, `dipper export`, the benchmarks' scoring) take no lock.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import json
import os
from collections.abc import Iterator
from pathlib import Path

from trainer.config import ConfigError

LOCK_FILE = "owner.lock"


@contextlib.contextmanager
def hold_run_dir(run_dir: str | os.PathLike, command: str) -> Iterator[Path]:
    """Hold ``run_dir``'s lock while the block runs; ``ConfigError`` naming the holder if another
    process (or another open of the file in this one) holds it."""
    path = Path(run_dir) / LOCK_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    handle = path.open("a+")
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            try:
                holder = json.loads(handle.read() or "{}")
            except json.JSONDecodeError:
                holder = {}
            who = (f"`{holder.get('command', 'another dipper command')}` (pid {holder.get('pid', '?')}, "
                   f"since {holder.get('since', '?')})")
            raise ConfigError(f"run folder {run_dir} is in use by {who}; stop that process, or pick another "
                              "--run-dir") from None
        handle.seek(0)
        handle.truncate()
        handle.write(json.dumps({"command": command, "pid": os.getpid(),
                                 "since": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")}))
        handle.flush()
        yield path
    finally:
        handle.close()  # closing the file releases the lock


__all__ = ["LOCK_FILE", "hold_run_dir"]
