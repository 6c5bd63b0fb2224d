"""Group commit of labels: one writer thread stores every label waiting in one transaction.

With SQLite's ``synchronous=FULL`` each commit fsyncs the WAL, and the disk allows a few thousand
fsyncs a second. Committing labels one by one caps labels/s at that rate and makes concurrent
requests queue for it; here, while one batch is being committed, the next one gathers, so a batch
holds every label that arrived during the previous fsync. A caller's ``Future`` resolves only
after the transaction holding its label has committed, so an acknowledged label is on disk.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future

from sqlalchemy import insert, select
from sqlalchemy.engine import Connection, Engine
from sqlalchemy.exc import IntegrityError

from db.models import LabelRow, PairRow

log = logging.getLogger("dipper.db")

MAX_BATCH = 1024  # labels per transaction at most (one INSERT ... VALUES of this many rows)
RETRY_SECONDS = (0.1, 0.5, 2.0, 5.0)
"""The writer's back-off between tries to reopen its connection after a failure (the last repeats)."""
CHECKPOINT_SECONDS = 0.5
"""SQLite: how often a thread of its own copies the WAL back into the database (a PASSIVE checkpoint)."""
SQLITE_AUTOCHECKPOINT_PAGES = 1000  # SQLite's default, restored on the writer's connection when it stops

LABELS = LabelRow.__table__
_INSERT = insert(LABELS).returning(LABELS.c.id, sort_by_parameter_order=True)


class UnknownPairError(LookupError):
    """The pair id does not exist in the store."""


class DuplicateLabelError(ValueError):
    """This annotator already labelled this pair."""


class LabelStoreError(RuntimeError):
    """The database failed while storing a label (gone, full, locked, ...): nothing of it was stored."""


class LabelWriter:
    """The thread that owns label writes: ``submit(row)`` returns a future of the label id."""

    def __init__(self, engine: Engine, on_commit: Callable[[list[dict]], None]) -> None:
        """``on_commit(rows)`` runs on the writer thread after each commit, before any future resolves."""
        self._engine = engine
        self._on_commit = on_commit
        self._waiting: queue.SimpleQueue[tuple[dict, Future] | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._checkpointer: threading.Thread | None = None
        self._stopping = threading.Event()
        self._start_lock = threading.Lock()
        self.commits = 0
        """Transactions committed so far (fewer than labels when requests came together)."""
        self.failures = 0
        """Times the writer's connection failed and was reopened (``_run``)."""
        self.last_backoff_s = 0.0  # the wait before the last reopening of the connection
        self.last_error: tuple[float, str] | None = None  # (time.monotonic(), what) of the last failure
        self._in_flight: list[tuple[dict, Future]] = []  # the batch being stored
        self._closing = False  # the batch being stored came with close()'s stop

    def submit(self, row: dict) -> Future:
        """Queue one label row (the labels table's columns but ``id``); the future gives its id, or
        raises ``UnknownPairError`` or ``DuplicateLabelError`` (then nothing was stored)."""
        with self._start_lock:
            if self._thread is None:
                self._stopping.clear()
                self._thread = threading.Thread(target=self._run, name="dipper-label-writer", daemon=True)
                self._thread.start()
                if self._engine.dialect.name == "sqlite":
                    self._checkpointer = threading.Thread(target=self._checkpoint, name="dipper-wal-checkpoint",
                                                          daemon=True)
                    self._checkpointer.start()
        done: Future = Future()
        self._waiting.put((row, done))
        return done

    def close(self) -> None:
        """Commit what is queued, then stop the thread."""
        with self._start_lock:
            if self._thread is None:
                return
            self._waiting.put(None)
            self._thread.join()
            self._thread = None
            self._stopping.set()
            if self._checkpointer is not None:
                self._checkpointer.join()
                self._checkpointer = None

    def alive(self) -> bool:
        """Whether labels are being taken: the thread runs (or has not been needed yet)."""
        thread = self._thread
        return thread is None or thread.is_alive()

    def _run(self) -> None:
        """Serve until ``close``, whatever fails: an exception outside ``_store``'s own handling
        (opening the connection, a refusal's lookup, the connection's setup) fails only the batch in flight
        with ``LabelStoreError``, is logged and counted, and the connection is reopened after a
        back-off; labels queued meanwhile wait and are stored then."""
        tries = 0
        while True:
            commits = self.commits
            try:
                self._connect_and_serve()
                return
            except Exception as exc:
                log.exception("the label writer failed; reopening its connection")
                self.failures += 1
                self.last_error = (time.monotonic(), f"{type(exc).__name__}: {exc}")
                failed, self._in_flight = self._in_flight, []
                for _, done in failed:
                    if not done.done():
                        done.set_exception(LabelStoreError(f"the store failed while storing it ({exc})"))
                if self._closing:  # close() asked for the stop with this batch: no reopening
                    return
                if self.commits > commits:  # the connection stored labels before this: a new fault, the
                    tries = 0  # first back-off again, not the longest one left over from an old fault
                self.last_backoff_s = RETRY_SECONDS[min(tries, len(RETRY_SECONDS) - 1)]
                time.sleep(self.last_backoff_s)
                tries += 1

    def _connect_and_serve(self) -> None:
        sqlite = self._engine.dialect.name == "sqlite"
        with self._engine.connect() as connection:
            if sqlite:  # a commit never does a checkpoint's work (and its fsync of the database): _checkpoint does
                connection.exec_driver_sql("PRAGMA wal_autocheckpoint=0")
                connection.commit()  # ends SQLAlchemy's autobegun transaction; _store begins its own
            try:
                self._serve(connection)
            finally:
                if sqlite:
                    connection.exec_driver_sql(f"PRAGMA wal_autocheckpoint={SQLITE_AUTOCHECKPOINT_PAGES}")
                    connection.commit()

    def _checkpoint(self) -> None:
        """Copy committed WAL frames into the database file now and then, off the commit path.

        SQLite's automatic checkpoint runs inside the commit that takes the WAL past 1,000 pages,
        copying them into the database file and fsyncing it there, so now and then one label batch
        would wait for that. A PASSIVE checkpoint takes no lock that writers need (it stops at
        frames a reader still uses), so the writer keeps committing meanwhile.
        Durability does not depend on it: a commit is on disk once its WAL frames are fsynced.
        """
        while not self._stopping.wait(CHECKPOINT_SECONDS):
            try:
                with self._engine.connect() as connection:
                    while not self._stopping.wait(CHECKPOINT_SECONDS):
                        connection.exec_driver_sql("PRAGMA wal_checkpoint(PASSIVE)").all()
                        connection.commit()
            except Exception:  # busy or gone: the next round tries again (a new connection); commits never wait on it
                log.debug("WAL checkpoint skipped", exc_info=True)

    def _serve(self, connection: Connection) -> None:
        while True:
            batch, stop = [self._waiting.get()], False
            while len(batch) < MAX_BATCH and not self._waiting.empty():
                batch.append(self._waiting.get())
            if None in batch:
                batch.remove(None)
                stop = True
            self._closing = stop  # a failure storing this batch must not lose the stop (``_run``)
            if batch:
                self._in_flight = batch
                self._store(connection, batch)
                self._in_flight = []
            if stop:
                return

    def _store(self, connection: Connection, batch: list[tuple[dict, Future]]) -> None:
        rows = [row for row, _ in batch]
        try:
            with connection.begin():
                ids = connection.execute(_INSERT, rows).scalars().all()
        except IntegrityError:
            if len(batch) > 1:  # a duplicate or an unknown pair somewhere in it: store each row alone
                for item in batch:
                    self._store(connection, [item])
            else:
                batch[0][1].set_exception(self._refusal(connection, rows[0]))
            return
        except Exception as exc:  # the database is gone, full or locked: nothing of this batch was stored
            log.exception("storing %d labels failed", len(batch))
            self.last_error = (time.monotonic(), f"{type(exc).__name__}: {exc}")
            for _, done in batch:
                done.set_exception(LabelStoreError(f"the database refused the write ({exc})"))
            return
        self.commits += 1
        try:
            self._on_commit(rows)
        except Exception:  # the labels are committed all the same: acknowledge them
            log.exception("after committing %d labels, on_commit failed", len(batch))
        for (_, done), label_id in zip(batch, ids):
            done.set_result(label_id)

    @staticmethod
    def _refusal(connection: Connection, row: dict) -> Exception:
        """Why the database refused this one row: its pair is unknown, or the annotator labelled it."""
        with connection.begin():
            known = connection.execute(select(PairRow.id).where(PairRow.id == row["pair_id"])).first()
        if known is None:
            return UnknownPairError(f"pair {row['pair_id']} does not exist")
        return DuplicateLabelError(f"annotator {row['annotator']!r} already labelled pair {row['pair_id']}")


__all__ = ["DuplicateLabelError", "LabelStoreError", "LabelWriter", "UnknownPairError"]
