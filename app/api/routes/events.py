"""GET /api/events: server-sent events that tell the labelling page when something changed.

Every ``POLL_SECONDS`` the stream reads ``GET /api/stats``'s figures (in the thread pool: the store
is synchronous) and sends

* ``event: stats`` with the ``/api/stats`` JSON, first on connect and then whenever it changed;
* ``event: pairs`` with ``{"pairs_ready": n}`` when ``pairs_ready`` grew since the last read.

A comment line goes out every ``KEEPALIVE_SECONDS`` when nothing changed, so proxies keep the
connection open. The stream ends when the client disconnects, and on its own after
``STREAM_SECONDS`` (the ``retry`` field makes ``EventSource`` reconnect a second later), so a
server shutting down never waits long on open streams.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator

from fastapi import APIRouter, Request, status
from fastapi.responses import StreamingResponse
from starlette.concurrency import run_in_threadpool

from app.api.deps import SettingsDep, StoreDep
from app.api.routes.stats import stats as read_stats
from app.settings import Settings
from db import Store

router = APIRouter(prefix="/api/events", tags=["stats"])

POLL_SECONDS = 1.0
KEEPALIVE_SECONDS = 15.0
STREAM_SECONDS = 60.0
RETRY_MILLISECONDS = 1000


def sse(event: str, data: object) -> str:
    """One server-sent event: its name and one line of JSON data."""
    return f"event: {event}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n"


async def _stream(request: Request, store: Store, settings: Settings) -> AsyncIterator[str]:
    clock = request.app.state.clock
    started = last_sent = time.monotonic()
    previous: dict | None = None
    yield f"retry: {RETRY_MILLISECONDS}\n\n"
    while not await request.is_disconnected():
        figures = (await run_in_threadpool(read_stats, store, settings, clock())).model_dump()
        if figures != previous:
            if previous is not None and figures["pairs_ready"] > previous["pairs_ready"]:
                yield sse("pairs", {"pairs_ready": figures["pairs_ready"]})
            yield sse("stats", figures)
            previous, last_sent = figures, time.monotonic()
        elif time.monotonic() - last_sent >= KEEPALIVE_SECONDS:
            yield ": keep-alive\n\n"
            last_sent = time.monotonic()
        if time.monotonic() - started >= STREAM_SECONDS:
            return
        await asyncio.sleep(POLL_SECONDS)


@router.get(
    "",
    summary="Live stats and new pairs (text/event-stream)",
    response_class=StreamingResponse,
    responses={
        status.HTTP_200_OK: {
            "content": {"text/event-stream": {}},
            "description": "events `stats` (the /api/stats JSON, on connect and on change) and `pairs` "
                           "(`{\"pairs_ready\": n}` when pairs_ready grew)",
        }
    },
)
async def events(request: Request, store: StoreDep, settings: SettingsDep) -> StreamingResponse:
    """Server-sent events for the labelling page: `stats` on connect and whenever the figures of
    `GET /api/stats` change (checked every second), `pairs` when more pairs became ready. The
    stream closes after a minute; `EventSource` reconnects by itself."""
    return StreamingResponse(
        _stream(request, store, settings),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )
