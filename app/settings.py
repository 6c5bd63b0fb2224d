"""Settings of the labelling web app, read from the environment.

| variable | default | meaning |
| --- | --- | --- |
| ``DIPPER_RUN_DIR`` | ``runs/web__maze__dipper-reparam__0`` | the run folder served (its store, ``status.json``, ``clips/``) |
| ``DIPPER_DATABASE_URL`` | SQLite ``run_dir/dipper.db`` | any SQLAlchemy URL of the store |
| ``DIPPER_ADMIN_TOKEN`` | generated at start | bearer token of ``GET /api/labels/export`` |
| ``DIPPER_LEASE_SECONDS`` | 60 | how long a pair handed to an annotator is kept from the others |
| ``DIPPER_UNDO_SECONDS`` | 600 | how long after answering an annotator may undo the answer (``DELETE /api/labels/{id}``); 0: never |
| ``DIPPER_OVERLAP`` | 0 | share of pairs handed to a second annotator once one answered (agreement, soft labels); 0 to 1 |
| ``DIPPER_MAX_BODY_BYTES`` | 16384 | largest request body accepted (413 above it) |
| ``DIPPER_CLIP_DIR`` | ``run_dir/clips`` | folder of rendered clips, ``<segment_id>.mp4`` |
| ``DIPPER_RENDER_CLIPS`` | ``1`` | run the clip worker (``app.clip_worker``); ``0`` serves only clips already rendered |
| ``DIPPER_CLIPS_AHEAD`` | 4 | ready pairs whose clips the worker keeps rendered ahead of the annotators |
| ``DIPPER_AUTH`` | ``none`` | ``tokens``: ``GET /api/pairs/next``, ``POST /api/labels`` and undo need the annotator's personal token (``Authorization: Bearer``; ``dipper annotators add``); ``none``: any name labels (loopback only; ``dipper serve`` picks ``tokens`` off loopback) |
| ``DIPPER_ALLOWED_HOSTS`` | (none) | host names the server answers to beside the loopback names, comma-separated (``app/api/security.py``; `dipper serve --host` adds its own) |

When ``DIPPER_ADMIN_TOKEN`` is unset a token is generated with ``secrets.token_urlsafe`` and
``admin_token_generated`` is true, so ``dipper serve`` can print it once at start.
"""

from __future__ import annotations

import dataclasses
import os
import secrets
from collections.abc import Mapping
from pathlib import Path

from db.store import DATABASE_FILE

DEFAULT_RUN_DIR = "runs/web__maze__dipper-reparam__0"  # the Makefile's SERVE_DIR (`make run`)
DEFAULT_LEASE_SECONDS = 60.0
DEFAULT_UNDO_SECONDS = 600.0
DEFAULT_MAX_BODY_BYTES = 16 * 1024
DEFAULT_CLIPS_AHEAD = 4
_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")
MAX_LEASE_SECONDS = 24 * 3600.0
AUTH_MODES = ("none", "tokens")


class SettingsError(ValueError):
    """A bad setting; the message names the variable and how to fix it."""


@dataclasses.dataclass(frozen=True)
class Settings:
    run_dir: Path
    database_url: str
    admin_token: str = dataclasses.field(repr=False)
    admin_token_generated: bool = False
    lease_seconds: float = DEFAULT_LEASE_SECONDS
    undo_seconds: float = DEFAULT_UNDO_SECONDS  # an answer may be undone by its annotator this long after it
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES
    overlap: float = 0.0  # share of pairs handed to a second annotator once one answered (db.pair_queue)
    clip_dir: Path | None = None  # None: run_dir / "clips"
    render_clips: bool = True  # run the clip worker in the app's lifespan (tests turn it off)
    clips_ahead: int = DEFAULT_CLIPS_AHEAD
    allowed_hosts: tuple[str, ...] = ()  # Host names answered beside 127.0.0.1, localhost and ::1
    auth: str = "none"  # tokens: an annotator labels only with their personal token (app/api/deps.py)

    def __post_init__(self) -> None:
        object.__setattr__(self, "run_dir", Path(self.run_dir))
        object.__setattr__(self, "clip_dir", Path(self.clip_dir) if self.clip_dir is not None else self.run_dir / "clips")
        if not self.admin_token:
            raise SettingsError("the admin token is empty; set DIPPER_ADMIN_TOKEN to a long random string or unset it")
        if not 0 < self.lease_seconds <= MAX_LEASE_SECONDS:
            raise SettingsError(
                f"DIPPER_LEASE_SECONDS must be > 0 and at most {MAX_LEASE_SECONDS:.0f}; got {self.lease_seconds}"
            )
        if not 0 <= self.undo_seconds < float("inf"):
            raise SettingsError(f"the undo window (--undo-seconds, DIPPER_UNDO_SECONDS) must be 0 (no undo) or a "
                                f"number of seconds; got {self.undo_seconds}")
        if not 0 <= self.overlap <= 1:
            raise SettingsError(f"the overlap (--overlap, DIPPER_OVERLAP) is the share of pairs answered twice, from 0 "
                                f"(none) to 1 (every pair); got {self.overlap}")
        if self.max_body_bytes <= 0:
            raise SettingsError(f"DIPPER_MAX_BODY_BYTES must be a positive number of bytes; got {self.max_body_bytes}")
        if self.auth not in AUTH_MODES:
            raise SettingsError(f"the annotator check (--auth, DIPPER_AUTH) must be one of {', '.join(AUTH_MODES)}; "
                                f"got {self.auth!r}")
        if self.clips_ahead < 0:
            raise SettingsError(f"DIPPER_CLIPS_AHEAD must be 0 or more pairs; got {self.clips_ahead}")

    @classmethod
    def for_run(cls, run_dir: str | os.PathLike, **overrides) -> "Settings":
        """Settings for ``run_dir`` with the defaults (SQLite store in it, generated admin token)."""
        run_dir = Path(run_dir)
        overrides.setdefault("database_url", f"sqlite:///{run_dir.resolve() / DATABASE_FILE}")
        if "admin_token" not in overrides:
            overrides.update(admin_token=secrets.token_urlsafe(32), admin_token_generated=True)
        return cls(run_dir=run_dir, **overrides)

    @classmethod
    def from_env(cls, run_dir: str | os.PathLike | None = None, environ: Mapping[str, str] | None = None) -> "Settings":
        """Settings from ``environ`` (default ``os.environ``); an explicit ``run_dir`` wins over ``DIPPER_RUN_DIR``."""
        env = os.environ if environ is None else environ
        folder = Path(run_dir if run_dir is not None else env.get("DIPPER_RUN_DIR") or DEFAULT_RUN_DIR)
        overrides: dict = {
            "lease_seconds": _number(env, "DIPPER_LEASE_SECONDS", float, DEFAULT_LEASE_SECONDS),
            "undo_seconds": _number(env, "DIPPER_UNDO_SECONDS", float, DEFAULT_UNDO_SECONDS),
            "max_body_bytes": _number(env, "DIPPER_MAX_BODY_BYTES", int, DEFAULT_MAX_BODY_BYTES),
            "overlap": _number(env, "DIPPER_OVERLAP", float, 0.0),
        }
        if env.get("DIPPER_DATABASE_URL"):
            overrides["database_url"] = env["DIPPER_DATABASE_URL"]
        if "DIPPER_ADMIN_TOKEN" in env:
            overrides["admin_token"] = env["DIPPER_ADMIN_TOKEN"]
        if env.get("DIPPER_CLIP_DIR"):
            overrides["clip_dir"] = Path(env["DIPPER_CLIP_DIR"])
        if env.get("DIPPER_RENDER_CLIPS", "").strip():
            overrides["render_clips"] = _flag(env, "DIPPER_RENDER_CLIPS")
        if env.get("DIPPER_AUTH", "").strip():
            overrides["auth"] = env["DIPPER_AUTH"].strip().lower()
        overrides["clips_ahead"] = _number(env, "DIPPER_CLIPS_AHEAD", int, DEFAULT_CLIPS_AHEAD)
        hosts = tuple(h.strip() for h in env.get("DIPPER_ALLOWED_HOSTS", "").split(",") if h.strip())
        if any(c in h for h in hosts for c in "/ @"):
            raise SettingsError(f"DIPPER_ALLOWED_HOSTS={env['DIPPER_ALLOWED_HOSTS']!r} must list bare host names "
                                "joined by commas, like labels.example.org,192.168.1.20")
        overrides["allowed_hosts"] = hosts
        return cls.for_run(folder, **overrides)


def _number(env: Mapping[str, str], name: str, kind: type, default: float) -> float:
    text = env.get(name, "").strip()
    if not text:
        return default
    try:
        return kind(text)
    except ValueError:
        raise SettingsError(f"{name}={text!r} is not {'an integer' if kind is int else 'a number'}; "
                            f"unset it for the default {default:g}") from None


def _flag(env: Mapping[str, str], name: str) -> bool:
    text = env[name].strip().lower()
    if text in _TRUE:
        return True
    if text in _FALSE:
        return False
    raise SettingsError(f"{name}={env[name]!r} is not a yes/no value; use 1 or 0")


__all__ = ["AUTH_MODES", "DEFAULT_LEASE_SECONDS", "DEFAULT_MAX_BODY_BYTES", "DEFAULT_UNDO_SECONDS", "Settings", "SettingsError"]
