"""All reads and writes of segments, pairs and labels go through ``Store``.

SQLite runs in WAL mode with ``synchronous=FULL``: a label that was acknowledged survives a
``kill -9`` of every process, and the trainer can read while the web app writes.

The web app hands pairs out with ``next_pair`` (leases kept in memory, see ``db/pair_queue.py``)
and stores answers with ``add_label`` or ``submit_label`` (group commit on one writer thread, see
``db/label_writer.py``), which take ``shown_at`` from that lease. ``retract_label`` undoes an
answer: its row stays, with ``retracted_at`` set, and every count and read but the export's
``include_retracted`` leaves it out.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import os
import secrets
import sqlite3
import threading
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import Future
from pathlib import Path

from sqlalchemy import bindparam, create_engine, event, exists, func, select, update
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import sessionmaker

from db.label_writer import LABELS, DuplicateLabelError, LabelStoreError, LabelWriter, UnknownPairError
from db.migrate import StoreSchemaError, upgrade
from db.models import AnnotatorRow, DemandRow, PairRow, SegmentRow, utcnow
from db.pair_queue import Lease, PairQueue
from db.schemas import Segment, preference_probability

DATABASE_FILE = "dipper.db"
PAIRS = PairRow.__table__
ANNOTATORS = AnnotatorRow.__table__
READ_EVERY_SECONDS = 0.05  # how stale next_pair may be about pairs and labels other processes store
WANT_EVERY_SECONDS = 1.0  # ``want_pairs`` writes the demand at most this often (a 204 per poll costs no write)

_PAIRS_AFTER = (select(PAIRS.c.id, PAIRS.c.segment_1_id, PAIRS.c.segment_2_id)
                .where(PAIRS.c.id > bindparam("after")).order_by(PAIRS.c.id))
_RETIRED_SINCE = (select(PAIRS.c.id, PAIRS.c.retired_at)
                  .where(PAIRS.c.retired_at.is_not(None), PAIRS.c.retired_at > bindparam("since")))
"""Retirements after the newest one read: each retirement's instant is later than every earlier one's
(``Store.retire_waiting``), so nothing is missed and nothing read again (re-reading the newest
instant's rows, as ``>=`` would, fetched every pair of a large retirement on every read)."""
_STANDING = LABELS.c.retracted_at.is_(None)  # a label that was not undone
_ACTIVE = PAIRS.c.retired_at.is_(None)  # a pair that was not retired
_UNLABELLED = ~exists().where(LABELS.c.pair_id == PAIRS.c.id, _STANDING)  # a pair with no standing label
_WAITING = select(func.count()).select_from(PAIRS).where(_UNLABELLED, _ACTIVE)  # unlabelled, not retired
_LABELS_AFTER = (select(LABELS.c.id, LABELS.c.pair_id, LABELS.c.annotator)
                 .where(LABELS.c.id > bindparam("after"), _STANDING).order_by(LABELS.c.id))


@dataclasses.dataclass(frozen=True)
class LabelRecord:
    """One stored label with everything the export needs (times are timezone-aware UTC)."""

    id: int
    pair_id: int
    annotator: str
    preference: str
    p_left: float | None
    shown_at: dt.datetime | None
    answered_at: dt.datetime
    segment_1_id: int  # shown on the left
    segment_2_id: int  # shown on the right
    retracted_at: dt.datetime | None = None  # when its annotator undid it (None: it stands)


class RetractionError(Exception):
    """Why ``Store.retract_label`` refused; ``label`` is the stored label (None when unknown)."""

    def __init__(self, message: str, label: LabelRecord | None = None) -> None:
        super().__init__(message)
        self.label = label


class UnknownLabelError(RetractionError, LookupError):
    """No label has this id."""


class AlreadyRetractedError(RetractionError):
    """The label was undone before."""


class NotYourLabelError(RetractionError, PermissionError):
    """Another annotator gave this label."""


class UndoTooLateError(RetractionError):
    """The label is older than the undo window."""


class DuplicateAnnotatorError(ValueError):
    """An annotator of that name has a personal link already."""


def as_utc(moment: dt.datetime) -> dt.datetime:
    """``moment`` as an aware UTC datetime; a naive one (as SQLite returns them) is taken to be UTC."""
    if moment.tzinfo is None:
        return moment.replace(tzinfo=dt.timezone.utc)
    return moment.astimezone(dt.timezone.utc)


SQLITE_TIMEOUT_S = 30.0
"""How long a SQLite connection waits for another process's lock before it fails."""


def database_url_for(run_dir: str | os.PathLike) -> str:
    """``DIPPER_DATABASE_URL`` if set, else a SQLite file in the run folder."""
    return os.environ.get("DIPPER_DATABASE_URL") or f"sqlite:///{Path(run_dir).resolve() / DATABASE_FILE}"


def _make_engine(url: str) -> Engine:
    if not url.startswith("sqlite"):
        return create_engine(url, pool_pre_ping=True)
    engine = create_engine(url, connect_args={"timeout": SQLITE_TIMEOUT_S, "check_same_thread": False})

    @event.listens_for(engine, "connect")
    def _sqlite_pragmas(dbapi_connection, _record) -> None:
        cursor = dbapi_connection.cursor()
        # Switching a new file to WAL needs it to itself, and SQLite answers "database is locked" at
        # once (no busy wait) while another process switches it: `dipper serve`'s trainer child and
        # server open a new store together. WAL is kept in the file, so the first switch is the only one.
        deadline = time.monotonic() + SQLITE_TIMEOUT_S
        while True:
            try:
                if cursor.execute("PRAGMA journal_mode").fetchone()[0].lower() != "wal":
                    cursor.execute("PRAGMA journal_mode=WAL")
                break
            except sqlite3.OperationalError as error:
                if "locked" not in str(error) or time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        cursor.execute("PRAGMA synchronous=FULL")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.close()

    return engine


class Store:
    """The preference store of one run."""

    def __init__(self, url: str, overlap: float = 0.0, record_handed: bool = False) -> None:
        """``overlap``: the share of pairs handed to a second annotator once one answered (``PairQueue``);
        ``record_handed``: remember every pair ``next_pair`` handed to each annotator (``was_handed``),
        for a server that takes a label only for a pair it gave that annotator (``--auth tokens``)."""
        self.url = url
        self.engine = _make_engine(url)
        upgrade(self.engine)  # new: the tables; older: a backup copy, then Alembic's revisions (db/migrate.py)
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)
        self._queue = PairQueue(overlap, record_handed=record_handed)  # this process's leases and hand-out order
        self._token_names: dict[str, str] = {}  # SHA-256 of a token -> its annotator, as read from the store
        self._queue_lock = threading.Lock()  # request threads and the writer thread share the queue
        self._read_at = -float("inf")  # time.monotonic() of the queue's last read of the store
        self._retired_since = dt.datetime.min.replace(tzinfo=dt.timezone.utc)  # newest retired_at read
        self._writer = LabelWriter(self.engine, on_commit=self._labels_committed)
        self._wanted_at = -float("inf")  # time.monotonic() of this process's last demand written

    @classmethod
    def for_run(cls, run_dir: str | os.PathLike) -> "Store":
        return cls(database_url_for(run_dir))

    def writer_health(self, recent_seconds: float = 60.0) -> str | None:
        """None while labels are being stored; else what is wrong: the writer thread died, or its
        last failure (the database refused a write, or its connection failed and was reopened) is
        under ``recent_seconds`` old."""
        if not self._writer.alive():
            return "the label writer thread has stopped; restart the server"
        error = self._writer.last_error
        if error is not None and time.monotonic() - error[0] < recent_seconds:
            return f"storing labels failed {time.monotonic() - error[0]:.0f} s ago: {error[1]}"
        return None

    def close(self) -> None:
        """Commit the labels still queued, then close every connection."""
        self._writer.close()
        self.engine.dispose()

    # -- segments -------------------------------------------------------------------------------
    def add_segments(self, segments: Sequence[Segment]) -> list[int]:
        """Insert segments in one transaction; sets and returns their ids."""
        rows = [
            SegmentRow(
                env=s.env,
                episode=s.episode,
                start_step=s.start_step,
                num_steps=s.num_steps,
                task_return=s.task_return,
                payload=s.arrays_to_bytes(),
            )
            for s in segments
        ]
        with self._sessions.begin() as session:
            session.add_all(rows)
            session.flush()
            ids = [row.id for row in rows]
        for segment, segment_id in zip(segments, ids):
            segment.id = segment_id
        return ids

    def segment(self, segment_id: int) -> Segment | None:
        with self._sessions() as session:
            row = session.get(SegmentRow, segment_id)
            if row is None:
                return None
            return Segment.from_bytes(
                row.payload, id=row.id, env=row.env, episode=row.episode, start_step=row.start_step
            )

    def segment_exists(self, segment_id: int) -> bool:
        """Whether the segment is stored (without loading its arrays)."""
        with self._sessions() as session:
            return session.scalar(select(SegmentRow.id).where(SegmentRow.id == segment_id)) is not None

    # -- pairs ----------------------------------------------------------------------------------
    def add_pairs(self, pairs: Iterable[tuple[int, int]]) -> list[int]:
        rows = [PairRow(segment_1_id=a, segment_2_id=b) for a, b in pairs]
        with self._sessions.begin() as session:
            session.add_all(rows)
            session.flush()
            return [row.id for row in rows]

    def retire_waiting(self, keep: int, now: dt.datetime | None = None) -> int:
        """Retire the pairs waiting for a first answer (none yet, not retired) but the ``keep``
        newest: nobody new is shown them (an annotator holding one may still answer it); nothing is
        deleted. Returns how many were retired (``--max-pairs-waiting``: people label the current policy).

        Their ``retired_at`` is ``now``, or 1 µs after the newest earlier retirement where the clock
        stood still or stepped back, so retirements' instants increase strictly, in commit order (the read
        of the newest one and the write share a transaction, and the trainer is the one process that
        retires), which ``_RETIRED_SINCE`` relies on."""
        now = as_utc(now) if now is not None else utcnow()
        with self.engine.begin() as connection:
            newest = connection.execute(select(func.max(PAIRS.c.retired_at))).scalar()
            if newest is not None and as_utc(newest) >= now:
                now = as_utc(newest) + dt.timedelta(microseconds=1)
            old = connection.execute(select(PAIRS.c.id).where(_ACTIVE, _UNLABELLED).order_by(PAIRS.c.id.desc())
                                     .offset(keep)).scalars().all()
            if not old:
                return 0
            return connection.execute(update(PAIRS).where(PAIRS.c.id.in_(old), _ACTIVE)
                                      .values(retired_at=now)).rowcount

    def pair(self, pair_id: int) -> tuple[int, int] | None:
        with self._sessions() as session:
            row = session.get(PairRow, pair_id)
            return None if row is None else (row.segment_1_id, row.segment_2_id)

    # -- labels ---------------------------------------------------------------------------------
    def add_label(
        self,
        pair_id: int,
        annotator: str,
        preference: str,
        shown_at: dt.datetime | None = None,
        answered_at: dt.datetime | None = None,
    ) -> int:
        """Store one answer and return its id once it is durable; raises ``UnknownPairError`` or
        ``DuplicateLabelError`` and stores nothing. See ``submit_label``."""
        return self.submit_label(pair_id, annotator, preference, shown_at, answered_at).result()

    def submit_label(
        self,
        pair_id: int,
        annotator: str,
        preference: str,
        shown_at: dt.datetime | None = None,
        answered_at: dt.datetime | None = None,
    ) -> Future:
        """Queue one answer for the writer thread; the future gives the label id once it is committed.

        Without ``shown_at``, the time ``next_pair`` first showed this pair to this annotator is
        used (None if it never did); the annotator's lease on the pair ends with the label. An
        unknown preference raises ``ValueError`` here; an unknown pair or a second answer of the
        same annotator fails the future (``UnknownPairError``, ``DuplicateLabelError``).
        """
        p_left = preference_probability(preference)
        if shown_at is None:
            with self._queue_lock:
                shown_at = self._queue.shown_at(pair_id, annotator)
        return self._writer.submit({
            "pair_id": pair_id,
            "annotator": annotator,
            "preference": preference,
            "p_left": p_left,
            "shown_at": as_utc(shown_at) if shown_at is not None else None,
            "answered_at": as_utc(answered_at) if answered_at is not None else utcnow(),
        })

    def _labels_committed(self, rows: list[dict]) -> None:
        with self._queue_lock:
            self._queue.add_labels((row["pair_id"], row["annotator"]) for row in rows)

    def retract_label(
        self, label_id: int, annotator: str, now: dt.datetime | None = None, within_seconds: float = 600.0
    ) -> LabelRecord:
        """Undo ``annotator``'s label ``label_id`` given at most ``within_seconds`` before ``now`` (0: never).

        Nothing is deleted: the row keeps its answer and gets ``retracted_at = now``. From then on it
        is left out of every count and read (the trainer drops it from its DPO data at its next
        poll, ``retracted_label_ids``), the annotator may answer the pair again, and ``next_pair``
        shows them that pair next. Raises ``UnknownLabelError``, ``NotYourLabelError``,
        ``AlreadyRetractedError`` or ``UndoTooLateError`` (in that order of checks) and changes nothing.
        """
        now = as_utc(now) if now is not None else utcnow()
        (label,) = self._label_records(LABELS.c.id == label_id) or (None,)
        if label is None:
            raise UnknownLabelError(f"label {label_id} does not exist")
        if label.annotator != annotator:
            raise NotYourLabelError(f"label {label_id} was given by another annotator", label)
        if label.retracted_at is not None:
            raise AlreadyRetractedError(f"label {label_id} was undone at {label.retracted_at.isoformat()}", label)
        if within_seconds <= 0 or (now - label.answered_at).total_seconds() > within_seconds:
            raise UndoTooLateError(f"label {label_id} was given more than {within_seconds:g} s ago", label)
        with self.engine.begin() as connection:
            undone = connection.execute(update(LABELS).where(LABELS.c.id == label_id, _STANDING)
                                        .values(retracted_at=now)).rowcount
        if not undone:  # a concurrent undo of the same label came first
            raise AlreadyRetractedError(f"label {label_id} was undone just now", label)
        with self._queue_lock:
            self._queue.retract_label(label.pair_id, annotator)
        return dataclasses.replace(label, retracted_at=now)

    def was_handed(self, pair_id: int, annotator: str) -> bool:
        """Whether ``next_pair`` handed ``pair_id`` to ``annotator`` in this process (needs ``record_handed``)."""
        with self._queue_lock:
            return self._queue.was_handed(pair_id, annotator)

    # -- annotators with a personal link ---------------------------------------------------------
    def add_annotator(self, name: str, now: dt.datetime | None = None) -> str:
        """Give ``name`` a personal token and return it: only its SHA-256 is stored, so this is the one
        time it can be read. Raises ``DuplicateAnnotatorError`` (and changes nothing) if ``name`` has one."""
        token = secrets.token_urlsafe(24)
        try:
            with self.engine.begin() as connection:
                connection.execute(ANNOTATORS.insert().values(name=name, token_sha256=_sha256(token),
                                                              created_at=as_utc(now) if now else utcnow()))
        except IntegrityError:
            raise DuplicateAnnotatorError(f"annotator {name!r} has a personal link already") from None
        return token

    def annotator_of_token(self, token: str) -> str | None:
        """The annotator whose token this is, or None. A known token costs a dictionary lookup; an unknown
        one a read of the store (by its unique hash), so a link made by another process works at once."""
        digest = _sha256(token)
        name = self._token_names.get(digest)
        if name is None:
            with self.engine.connect() as connection:
                name = connection.execute(select(ANNOTATORS.c.name).where(ANNOTATORS.c.token_sha256 == digest)).scalar()
            if name is not None:
                self._token_names[digest] = name
        return name

    def annotators_with_links(self) -> list[tuple[str, dt.datetime]]:
        """(name, when their link was made) of every annotator with a personal link, oldest first."""
        with self.engine.connect() as connection:
            rows = connection.execute(select(ANNOTATORS.c.name, ANNOTATORS.c.created_at).order_by(ANNOTATORS.c.id))
            return [(name, as_utc(created)) for name, created in rows]

    def retracted_label_ids(self) -> set[int]:
        """Ids of every label that was undone (few: an index holds just them)."""
        with self.engine.connect() as connection:
            return set(connection.execute(select(LABELS.c.id).where(LABELS.c.retracted_at.is_not(None))).scalars())

    # -- handing pairs out ------------------------------------------------------------------------
    def next_pair(
        self, annotator: str, now: dt.datetime | None = None, lease_seconds: float = 60.0
    ) -> Lease | None:
        """Lease the next pair to show ``annotator``, or None when no pair is ready for them.

        In order of preference:

        1. the pair this annotator already holds an unexpired lease on (a reload shows the same
           pair; the lease is renewed, ``shown_at`` stays the first showing), renewed to at most
           ``db.pair_queue.LEASE_RENEWALS`` lease lengths after that showing: a pair kept that long unanswered
           goes to others, and not back to its keeper for one lease length;
        2. with ``overlap``, the oldest overlapped pair (``db.pair_queue.overlapped``) that one
           other annotator answered;
        3. the oldest pair nobody has labelled yet;
        4. the oldest pair other annotators labelled but this one did not.

        Never a pair this annotator labelled, and never a pair leased to someone else until that
        lease expires (even when nothing else is left: the caller then gets None and asks again
        later, so two annotators never label the same pair at the same time by accident). The
        lease lasts ``lease_seconds`` from ``now``. Leases are kept in this object's memory and
        nothing is written. The pairs and labels other processes stored are read (only those since
        the last read) at most every ``READ_EVERY_SECONDS``, and whenever nothing known is left.
        """
        now = as_utc(now) if now is not None else utcnow()
        with self._queue_lock:
            fresh = time.monotonic() - self._read_at < READ_EVERY_SECONDS
            if not fresh:
                self._read_new_pairs_and_labels()
            lease = self._queue.next_pair(annotator, now, lease_seconds)
            if lease is None and fresh:  # nothing for them among the pairs known: look for newer ones
                self._read_new_pairs_and_labels()
                lease = self._queue.next_pair(annotator, now, lease_seconds)
            return lease

    def _read_new_pairs_and_labels(self) -> None:
        """Tell the queue of the pairs and labels any process stored since the last read."""
        queue = self._queue
        with self.engine.connect() as connection:  # one read transaction: labels never precede their pair
            pairs = connection.execute(_PAIRS_AFTER, {"after": queue.last_pair_id}).all()
            labels = connection.execute(_LABELS_AFTER, {"after": queue.last_label_id}).all()
            retired = connection.execute(_RETIRED_SINCE, {"since": self._retired_since}).all()
        queue.add_pairs(pairs)
        queue.add_labels((pair_id, annotator) for _, pair_id, annotator in labels)
        if retired:
            queue.retire(pair_id for pair_id, _ in retired)
            self._retired_since = max(as_utc(moment) for _, moment in retired)
        if labels:
            queue.last_label_id = labels[-1].id
        self._read_at = time.monotonic()

    def queue_counts(self, now: dt.datetime | None = None) -> dict[str, int]:
        """``pairs_ready``: pairs nobody has labelled yet (retired ones left out); ``pairs_leased``:
        pairs on someone's screen now; ``pairs_retired``: pairs the trainer retired unlabelled."""
        now = as_utc(now) if now is not None else utcnow()
        with self.engine.connect() as connection:
            ready = connection.execute(_WAITING).scalar_one()
            retired = connection.execute(select(func.count()).select_from(PAIRS).where(~_ACTIVE)).scalar_one()
        with self._queue_lock:
            return {"pairs_ready": ready, "pairs_leased": self._queue.leased(now), "pairs_retired": retired}

    def pairs_waiting(self) -> int:
        """Pairs nobody has labelled yet, retired ones left out (``queue_counts``' ``pairs_ready``)."""
        with self.engine.connect() as connection:
            return connection.execute(_WAITING).scalar_one()

    def want_pairs(self, now: dt.datetime | None = None) -> bool:
        """Record that an annotator asked for a pair and got none (at most every
        ``WANT_EVERY_SECONDS`` from this process); True when it wrote."""
        if time.monotonic() - self._wanted_at < WANT_EVERY_SECONDS:
            return False
        self._wanted_at = time.monotonic()
        now = as_utc(now) if now is not None else utcnow()
        with self._sessions.begin() as session:
            session.merge(DemandRow(id=1, wanted_at=now))
        return True

    def pairs_wanted_at(self) -> dt.datetime | None:
        """When an annotator last got no pair (``want_pairs``), or None if none ever did."""
        with self._sessions() as session:
            moment = session.scalar(select(DemandRow.wanted_at).where(DemandRow.id == 1))
        return None if moment is None else as_utc(moment)

    def label_records(
        self, after: int = 0, limit: int | None = None, include_retracted: bool = False
    ) -> list[LabelRecord]:
        """Labels with id > ``after``, oldest first, at most ``limit``, with times and segment ids;
        undone labels only with ``include_retracted``."""
        return self._label_records(LABELS.c.id > after, *(() if include_retracted else (_STANDING,)), limit=limit)

    def _label_records(self, *where, limit: int | None = None) -> list[LabelRecord]:
        query = (
            select(LABELS.c.id, LABELS.c.pair_id, LABELS.c.annotator, LABELS.c.preference, LABELS.c.p_left,
                   LABELS.c.shown_at, LABELS.c.answered_at, PAIRS.c.segment_1_id, PAIRS.c.segment_2_id,
                   LABELS.c.retracted_at)
            .join(PAIRS, LABELS.c.pair_id == PAIRS.c.id)
            .where(*where)
            .order_by(LABELS.c.id)
            .limit(limit)
        )
        with self.engine.connect() as connection:
            rows = connection.execute(query).all()
        return [
            LabelRecord(**{
                **row._asdict(),
                "shown_at": as_utc(row.shown_at) if row.shown_at is not None else None,
                "answered_at": as_utc(row.answered_at),
                "retracted_at": as_utc(row.retracted_at) if row.retracted_at is not None else None,
            })
            for row in rows
        ]

    def task_returns(self, segment_ids: Iterable[int]) -> dict[int, float]:
        """Each listed segment's ``task_return`` (the scripted teacher's measure), by id; unknown ids left out."""
        ids = sorted(set(segment_ids))
        if not ids:
            return {}
        query = select(SegmentRow.id, SegmentRow.task_return).where(SegmentRow.id.in_(bindparam("ids", expanding=True)))
        with self.engine.connect() as connection:
            return dict(connection.execute(query, {"ids": ids}).all())

    def several_answer_labels(self) -> list[tuple[int, str, str]]:
        """(pair_id, annotator, preference) of every standing strict or equal answer on a pair that
        has two or more of them (skips left out): what inter-annotator agreement is computed over."""
        answered = LABELS.c.preference != "skip"
        shared = (select(LABELS.c.pair_id).where(_STANDING, answered)
                  .group_by(LABELS.c.pair_id).having(func.count() >= 2))
        query = (select(LABELS.c.pair_id, LABELS.c.annotator, LABELS.c.preference)
                 .where(_STANDING, answered, LABELS.c.pair_id.in_(shared)).order_by(LABELS.c.id))
        with self.engine.connect() as connection:
            return [tuple(row) for row in connection.execute(query).all()]

    def event_times(self) -> tuple[list[dt.datetime], list[dt.datetime]]:
        """When each pair was stored and each standing label answered (UTC, oldest first)."""
        with self.engine.connect() as connection:
            pairs = connection.execute(select(PAIRS.c.created_at).order_by(PAIRS.c.id)).scalars().all()
            labels = connection.execute(select(LABELS.c.answered_at).where(_STANDING)
                                        .order_by(LABELS.c.answered_at)).scalars().all()
        return [as_utc(t) for t in pairs if t is not None], [as_utc(t) for t in labels]

    def label_count(self, annotator: str) -> int:
        """How many labels ``annotator`` has given and not undone."""
        with self._sessions() as session:
            return session.scalar(select(func.count()).select_from(LABELS)
                                  .where(LABELS.c.annotator == annotator, _STANDING)) or 0

    def counts(self) -> dict[str, int]:
        """Segments, pairs and labels in the store (undone labels left out)."""
        with self._sessions() as session:
            return {
                "segments": session.scalar(select(func.count()).select_from(SegmentRow)) or 0,
                "pairs": session.scalar(select(func.count()).select_from(PairRow)) or 0,
                "labels": session.scalar(select(func.count()).select_from(LABELS).where(_STANDING)) or 0,
            }


def _sha256(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


__all__ = [
    "DATABASE_FILE",
    "AlreadyRetractedError",
    "DuplicateAnnotatorError",
    "DuplicateLabelError",
    "LabelRecord",
    "LabelStoreError",
    "Lease",
    "NotYourLabelError",
    "RetractionError",
    "Store",
    "StoreSchemaError",
    "UndoTooLateError",
    "UnknownLabelError",
    "UnknownPairError",
    "as_utc",
    "utcnow",
]
