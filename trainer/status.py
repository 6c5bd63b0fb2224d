"""The trainer's status file, ``run_dir/status.json``: the training figures the web app shows.

The trainer calls ``write_status(run_dir, env_steps=..., ...)`` whenever it has new figures; the
web app reads them with ``read_status`` for ``GET /api/stats``. ``STATUS_FIELDS`` is the one place
the keys are defined. Writes are atomic (a temporary file in the same folder, fsynced, then
``os.replace``), so a reader sees the old file or the new one, never half of one.

This module imports nothing heavy (no torch, no FastAPI), so the trainer can import it cheaply.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import tempfile
from pathlib import Path

STATUS_FILE = "status.json"

# key -> (type, meaning); every key defaults to zero when the file or the key is missing
STATUS_FIELDS: dict[str, tuple[type, str]] = {
    "env_steps": (int, "environment steps taken so far"),
    "episodes": (int, "episodes finished so far"),
    "sac_updates": (int, "gradient updates of the SAC primitive"),
    "dpo_updates": (int, "DPO updates of the higher-level policy"),
    "success_rate": (float, "success rate of recent training episodes, 0 to 1"),
    "last_label_id": (int, "id of the newest label the trainer has read from the store"),
    "label_budget": (int, "labels the run is planned for (--label-budget)"),
}


def default_status() -> dict[str, int | float | str | None]:
    """What ``read_status`` returns when the trainer has written nothing yet."""
    return {**{name: kind(0) for name, (kind, _) in STATUS_FIELDS.items()}, "updated_at": None}


def _checked(name: str, value: object) -> int | float:
    if name not in STATUS_FIELDS:
        raise ValueError(f"unknown status figure {name!r}; the known ones are {', '.join(STATUS_FIELDS)}")
    kind, _ = STATUS_FIELDS[name]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"status figure {name}={value!r} must be a finite number")
    if kind is int and float(value) != int(value):
        raise ValueError(f"status figure {name}={value!r} must be a whole number")
    return kind(value)


def write_status(run_dir: str | os.PathLike, **figures: int | float) -> Path:
    """Atomically replace ``run_dir/status.json`` with ``figures`` (missing ones are written as 0).

    Raises ``ValueError`` for an unknown key or a value that is not a finite number, and then
    leaves the file as it was.
    """
    values = {name: _checked(name, value) for name, value in figures.items()}
    status = {**default_status(), **values, "updated_at": dt.datetime.now(dt.timezone.utc).isoformat()}
    folder = Path(run_dir)
    handle, tmp = tempfile.mkstemp(dir=folder, prefix=".status-", suffix=".tmp")
    try:
        with os.fdopen(handle, "w") as file:
            json.dump(status, file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, folder / STATUS_FILE)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return folder / STATUS_FILE


def read_status(run_dir: str | os.PathLike) -> dict[str, int | float | str | None]:
    """The figures in ``run_dir/status.json``; zeros for a missing file, key or unusable value."""
    status = default_status()
    try:
        stored = json.loads((Path(run_dir) / STATUS_FILE).read_text())
    except (OSError, ValueError):  # missing, unreadable or not JSON (the trainer never writes that)
        return status
    if not isinstance(stored, dict):
        return status
    for name in STATUS_FIELDS:
        try:
            status[name] = _checked(name, stored.get(name, 0))
        except ValueError:
            pass
    try:
        status["updated_at"] = dt.datetime.fromisoformat(stored["updated_at"]).isoformat()
    except (KeyError, TypeError, ValueError):
        pass
    return status


__all__ = ["STATUS_FIELDS", "STATUS_FILE", "default_status", "read_status", "write_status"]
