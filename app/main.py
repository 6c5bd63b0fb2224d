"""The labelling web app: ``create_app(settings)`` builds the FastAPI application of one run.

    uvicorn --factory app.main:app_from_env     # settings from DIPPER_* variables (see app/settings.py)

The app holds one ``Store`` (closed when the app shuts down) and, with ``Settings.render_clips``,
one ``ClipWorker`` thread (started and stopped with the app) that renders clips ahead and on
demand. Most endpoints are plain ``def`` functions, run in FastAPI's thread pool, because the store
is synchronous SQLAlchemy. The two an annotator calls per label are ``async``: ``GET
/api/pairs/next`` answers from the store's in-memory leases, and ``POST /api/labels`` awaits the
store's group-commit writer thread. Run one worker process per store (uvicorn's default): the
leases live in that process's memory (``db/pair_queue.py``).
"""

from __future__ import annotations

import datetime as dt
import gc
import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from importlib.metadata import PackageNotFoundError, version

from fastapi import FastAPI

from app.api.errors import BodySizeLimit, install_error_handlers
from app.api.routes import annotators, clips, events, health, labels, legend, pairs, segments, stats, viewer
from app.api.security import OriginGuard
from app.clip_worker import ClipWorker
from app.frontend import mount_frontend
from app.settings import Settings, SettingsError
from db import Store
from db.models import utcnow

log = logging.getLogger("dipper.app")

DESCRIPTION = """\
Human-preference labelling for DIPPER. An annotator asks for a pair of higher-level segments
(`GET /api/pairs/next?annotator=NAME`), watches both clips, and answers which one made better
progress toward the desired goal (`POST /api/labels`): `left` (segment 1), `right` (segment 2),
`equal` or `skip`. The trainer reads the labels from the same store.

Every error is JSON `{"detail": "..."}` saying what is wrong and how to fix it.
"""

TAGS = [
    {"name": "health", "description": "is the server up"},
    {"name": "pairs", "description": "pairs handed out to annotators, with leases"},
    {"name": "labels", "description": "answers, and their export (admin token)"},
    {"name": "annotators", "description": "personal links: with `--auth tokens` an annotator labels only with theirs"},
    {"name": "segments", "description": "what a segment holds"},
    {"name": "clips", "description": "rendered clips of segments"},
    {"name": "stats", "description": "labelling and training progress"},
    {"name": "viewer", "description": "the 3-D research view (viser), when `dipper serve` runs one"},
]


def _version() -> str:
    try:
        return version("dipper")
    except PackageNotFoundError:
        return "0.0.0"


def create_app(settings: Settings, clock: Callable[[], dt.datetime] = utcnow) -> FastAPI:
    """The app of one run; ``clock`` (UTC-aware) is when "now" is, for leases and ``answered_at``."""
    if not settings.run_dir.is_dir():
        raise SettingsError(
            f"run folder {settings.run_dir} does not exist; train into it first (`dipper train --run-dir "
            f"{settings.run_dir}`) or set DIPPER_RUN_DIR to an existing run folder"
        )
    store = Store(settings.database_url, overlap=settings.overlap, record_handed=settings.auth == "tokens")
    worker = ClipWorker(store, settings.clip_dir, ahead=settings.clips_ahead) if settings.render_clips else None

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        # What is loaded by now (FastAPI, SQLAlchemy, MuJoCo and the 3-D view's scene: a few
        # hundred thousand objects) lives as long as the server: keep it out of the cyclic
        # collector's way. Under 32 labellers a full collection otherwise stopped the process
        # for about 140 ms every 1.7 s, the whole tail of the label latency (benchmarks/api.py).
        gc.collect()
        gc.freeze()
        if worker is not None:
            worker.start()
        try:
            yield
        finally:
            if worker is not None:
                worker.stop()
            store.close()

    app = FastAPI(
        title="dipper labelling API",
        description=DESCRIPTION,
        version=_version(),
        openapi_tags=TAGS,
        lifespan=lifespan,
        strict_content_type=True,  # a JSON body only with Content-Type: application/json (no cross-site form posts)
    )
    app.state.settings = settings
    app.state.store = store
    app.state.clip_worker = worker  # None when settings.render_clips is off
    app.state.clock = clock
    app.state.viewer = None  # dipper serve sets its ResearchView here
    install_error_handlers(app)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(OriginGuard, allowed_hosts=settings.allowed_hosts)  # outermost: Host and Origin first
    for module in (health, pairs, labels, segments, clips, stats, annotators, legend, events, viewer):
        app.include_router(module.router)
    mount_frontend(app)  # the labelling page at / and /static/
    if settings.auth != "tokens":
        _annotator_token_optional(app)
    return app


def _annotator_token_optional(app: FastAPI) -> None:
    """Without ``--auth tokens`` the annotator token is not needed: say so in /openapi.json (an empty
    requirement beside it, OpenAPI's "optional"), so the schema tells clients what the server does."""

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = FastAPI.openapi(app)
            for operations in schema["paths"].values():
                for operation in operations.values():
                    if operation.get("security") == [{"annotator token": []}]:
                        operation["security"] = [{}, {"annotator token": []}]
        return app.openapi_schema

    app.openapi = openapi


def app_from_env() -> FastAPI:
    """``create_app`` with ``Settings.from_env()``; logs a generated admin token once."""
    settings = Settings.from_env()
    if settings.admin_token_generated:
        log.warning("admin token for GET /api/labels/export: %s", settings.admin_token)
    return create_app(settings)
