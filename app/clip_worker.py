"""Render-ahead clip worker: one background thread owning one ``trainer.clips.ClipRenderer``.

    worker = ClipWorker(store, settings.clip_dir, ahead=4)
    worker.start()                     # the app does this in its lifespan (Settings.render_clips)
    path = worker.ensure_clip(17)      # on demand: the clip route, when 17.mp4 is missing
    worker.stop()

The thread keeps ``{segment_id}.mp4`` rendered in the clip folder for both segments of the next
``ahead`` ready pairs (pairs nobody has labelled yet, oldest first, the order ``next_pair`` hands
them out in), and no more: render ahead only as many pairs as annotators need. Pairs a scripted
teacher labels at once are never ready, so nothing is rendered for them, and scripted labellers
never wait on this thread (they do not fetch clips).

``ensure_clip`` queues a segment to the same thread, ahead of the render-ahead work, and waits
up to ``timeout`` seconds for it. The GL context lives on the worker thread alone (OpenGL contexts
are not thread-safe), so requests from the server's thread pool are handed over, never rendered
on the caller's thread. A segment that failed to render is not retried by the render-ahead loop
(an on-demand request retries it). If no renderer can be made at all (no EGL/OSMesa), every
request fails at once with ``ClipUnavailable`` naming the fix.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from pathlib import Path

from sqlalchemy import exists, select
from sqlalchemy.orm import Session

from db import Store
from db.models import LabelRow, PairRow

log = logging.getLogger("dipper.clips")

DEFAULT_AHEAD = 4
"""Ready pairs whose clips are kept rendered ahead of the annotators."""
DEFAULT_TIMEOUT = 30.0
"""Seconds ``ensure_clip`` waits for an on-demand render."""


class ClipUnavailable(RuntimeError):
    """The clip could not be rendered now (the message says why); asking again later may work."""


class UnknownSegment(LookupError):
    """The segment is not in the store."""


def clip_path(clip_dir: Path, segment_id: int) -> Path:
    return Path(clip_dir) / f"{int(segment_id)}.mp4"


def ready_segment_ids(store: Store, pairs: int) -> list[int]:
    """Both segment ids of the ``pairs`` oldest unlabelled pairs (an undone answer is none; retired
    pairs left out: nobody new is shown them), in hand-out order, no repeats."""
    unlabelled = ~exists().where(LabelRow.pair_id == PairRow.id, LabelRow.retracted_at.is_(None))
    query = (
        select(PairRow.segment_1_id, PairRow.segment_2_id)
        .where(unlabelled, PairRow.retired_at.is_(None))
        .order_by(PairRow.id)
        .limit(pairs)
    )
    with Session(store.engine) as session:
        rows = session.execute(query).all()
    return list(dict.fromkeys(segment for row in rows for segment in row))


class ClipWorker:
    """The render thread of the web app; ``start``/``stop`` it, ask it with ``ensure_clip``."""

    def __init__(
        self,
        store: Store,
        clip_dir: str | Path,
        ahead: int = DEFAULT_AHEAD,
        poll_seconds: float = 1.0,
        renderer_factory: Callable[[], object] | None = None,
    ) -> None:
        """Args:
            store: where segments and pairs are read from.
            clip_dir: the clip folder (``settings.clip_dir``); created if missing.
            ahead: ready pairs to keep rendered (0: on-demand rendering only).
            poll_seconds: how often the thread looks for new ready pairs when idle.
            renderer_factory: builds the renderer on the worker thread (default ``ClipRenderer()``).
        """
        if ahead < 0:
            raise ValueError(f"ahead must be >= 0 ready pairs; got {ahead}")
        self.store = store
        self.clip_dir = Path(clip_dir)
        self.ahead = int(ahead)
        self.poll_seconds = float(poll_seconds)
        self._factory = renderer_factory
        self._requests: queue.Queue[int | None] = queue.Queue()
        self._pending: dict[int, Future] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._renderer = None
        self._broken: str | None = None  # why no renderer could be made
        self._failed: set[int] = set()  # render-ahead does not retry these
        self.rendered = 0
        """Clips this worker has written (ahead and on demand)."""

    # ---------------------------------------------------------------- lifecycle

    def start(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="dipper-clip-worker", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop after the clip being rendered (if any); waiting requests fail with ``ClipUnavailable``."""
        self._stop.set()
        self._requests.put(None)  # wake the thread
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        self._fail_pending("the clip renderer stopped (the server is shutting down); ask again later")

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ---------------------------------------------------------------- on demand

    def ensure_clip(self, segment_id: int, timeout: float = DEFAULT_TIMEOUT) -> Path:
        """The clip's path, rendering it first on the worker thread if it is missing.

        Raises ``UnknownSegment`` if the store has no such segment, ``ClipUnavailable`` if the
        render failed, timed out or the worker is not running.
        """
        path = clip_path(self.clip_dir, segment_id)
        if path.is_file():
            return path
        if self._broken is not None:
            raise ClipUnavailable(self._broken)
        if not self.running:
            raise ClipUnavailable("the clip renderer is not running (DIPPER_RENDER_CLIPS is off or it stopped)")
        with self._lock:
            future = self._pending.get(segment_id)
            if future is None:
                future = self._pending[segment_id] = Future()
                self._requests.put(segment_id)
        try:
            return future.result(timeout=timeout)
        except FutureTimeout:
            raise ClipUnavailable(f"rendering the clip of segment {segment_id} took over {timeout:g} s") from None

    # ---------------------------------------------------------------- the thread

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                segment_id = self._next_request(block=False)
                if segment_id is not None:
                    self._serve(segment_id)
                    continue
                if self._render_ahead_one():
                    continue
                segment_id = self._next_request(block=True)
                if segment_id is not None:
                    self._serve(segment_id)
        except Exception:  # never die silently: requests would wait for their timeout
            log.exception("the clip worker stopped on an unexpected error")
            self._broken = "the clip renderer crashed; the server log has the traceback"
        finally:
            self._fail_pending("the clip renderer stopped; ask again later")
            if self._renderer is not None:
                try:
                    self._renderer.close()
                except Exception:
                    log.exception("closing the clip renderer failed")
                self._renderer = None

    def _next_request(self, block: bool) -> int | None:
        try:
            return self._requests.get(block=block, timeout=self.poll_seconds if block else None)
        except queue.Empty:
            return None

    def _serve(self, segment_id: int) -> None:
        with self._lock:
            future = self._pending.get(segment_id)
        try:
            path = clip_path(self.clip_dir, segment_id)
            if not path.is_file():
                self._render(segment_id)
            result: object = path
        except BaseException as exc:
            result = exc
        with self._lock:
            self._pending.pop(segment_id, None)
        if future is not None and not future.done():
            if isinstance(result, BaseException):
                future.set_exception(result)
            else:
                future.set_result(result)

    def _render_ahead_one(self) -> bool:
        """Render one missing clip of the next ready pairs; False when all of them are there."""
        if self.ahead == 0 or self._broken is not None:
            return False
        try:
            wanted = ready_segment_ids(self.store, self.ahead)
        except Exception:
            log.exception("reading the ready pairs failed; retrying in %.0f s", self.poll_seconds)
            return False
        for segment_id in wanted:
            if segment_id in self._failed or clip_path(self.clip_dir, segment_id).is_file():
                continue
            try:
                self._render(segment_id)
            except ClipUnavailable as exc:
                log.warning("%s", exc)
                if self._broken is not None:
                    return False
            return True
        return False

    def _render(self, segment_id: int) -> Path:
        """Render one clip on this thread; raises ``UnknownSegment`` or ``ClipUnavailable``."""
        if self._broken is not None:
            raise ClipUnavailable(self._broken)
        segment = self.store.segment(segment_id)
        if segment is None:
            raise UnknownSegment(f"segment {segment_id} does not exist")
        if self._renderer is None:
            try:
                self._renderer = self._make_renderer()
            except Exception as exc:
                self._broken = f"no clip renderer could be made: {exc}"
                log.error("%s", self._broken)
                raise ClipUnavailable(self._broken) from exc
        started = time.perf_counter()
        try:
            path = self._renderer.render_to_file(segment, clip_path(self.clip_dir, segment_id))
        except Exception as exc:
            self._failed.add(segment_id)
            raise ClipUnavailable(f"rendering the clip of segment {segment_id} failed: {exc}") from exc
        self._failed.discard(segment_id)
        self.rendered += 1
        log.info("rendered %s in %.2f s", path.name, time.perf_counter() - started)
        return path

    def _make_renderer(self):
        if self._factory is not None:
            return self._factory()
        from trainer.clips import ClipRenderer  # imports mujoco: only when a clip is needed

        return ClipRenderer()

    def _fail_pending(self, reason: str) -> None:
        with self._lock:
            pending, self._pending = self._pending, {}
        for future in pending.values():
            if not future.done():
                future.set_exception(ClipUnavailable(reason))


__all__ = ["ClipUnavailable", "ClipWorker", "DEFAULT_AHEAD", "UnknownSegment", "ready_segment_ids"]
