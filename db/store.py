"""All reads and writes of segments, pairs and labels go through ``Store``.

SQLite runs in WAL mode with ``synchronous=FULL``: a label that was acknowledged survives a
``kill -9`` of every process, and the trainer can read while the web app writes.

The web app hands pairs out with ``next_pair`` (a lease per pair and annotator, see its docstring)
and stores answers with ``add_label``, which takes ``shown_at`` from that lease.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import os
import threading
from collections.abc import Iterable, Sequence
from pathlib import Path

from sqlalchemy import create_engine, event, exists, func, select, update
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import sessionmaker

from db.models import Base, LabelRow, PairLeaseRow, PairRow, SegmentRow, utcnow
from db.schemas import Segment, preference_probability

DATABASE_FILE = "dipper.db"


class UnknownPairError(LookupError):
    """The pair id does not exist in the store."""


class DuplicateLabelError(ValueError):
    """This annotator already labelled this pair."""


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


@dataclasses.dataclass(frozen=True)
class Lease:
    """A pair handed to one annotator by ``Store.next_pair`` (times are timezone-aware UTC)."""

    pair_id: int
    segment_1_id: int  # shown on the left
    segment_2_id: int  # shown on the right
    annotator: str
    shown_at: dt.datetime
    leased_until: dt.datetime


def as_utc(moment: dt.datetime) -> dt.datetime:
    """``moment`` as an aware UTC datetime; a naive one (as SQLite returns them) is taken to be UTC."""
    if moment.tzinfo is None:
        return moment.replace(tzinfo=dt.timezone.utc)
    return moment.astimezone(dt.timezone.utc)


def database_url_for(run_dir: str | os.PathLike) -> str:
    """``DIPPER_DATABASE_URL`` if set, else a SQLite file in the run folder."""
    return os.environ.get("DIPPER_DATABASE_URL") or f"sqlite:///{Path(run_dir).resolve() / DATABASE_FILE}"


def _make_engine(url: str) -> Engine:
    if not url.startswith("sqlite"):
        return create_engine(url, pool_pre_ping=True)
    engine = create_engine(url, connect_args={"timeout": 30, "check_same_thread": False})

    @event.listens_for(engine, "connect")
    def _sqlite_pragmas(dbapi_connection, _record) -> None:
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA synchronous=FULL")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.close()

    return engine


class Store:
    """The preference store of one run."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.engine = _make_engine(url)
        Base.metadata.create_all(self.engine)
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)
        self._is_sqlite = self.engine.dialect.name == "sqlite"
        # Serialises this process's label writes and lease hand-outs: threads queue on a lock
        # instead of on SQLite's busy handler, whose back-off sleeps (up to 100 ms) would dominate
        # the request latency of concurrent labellers. Other processes still serialise on SQLite.
        self._write_lock = threading.Lock()

    @classmethod
    def for_run(cls, run_dir: str | os.PathLike) -> "Store":
        return cls(database_url_for(run_dir))

    def close(self) -> None:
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
        """Store one answer; raises ``UnknownPairError`` or ``DuplicateLabelError`` and stores nothing.

        Without ``shown_at``, the time ``next_pair`` first showed this pair to this annotator is
        used (None if it never did); the annotator's lease on the pair ends with the label.
        """
        p_left = preference_probability(preference)
        answered_at = as_utc(answered_at) if answered_at is not None else utcnow()
        try:
            with self._write_lock, self._sessions.begin() as session:
                if session.get(PairRow, pair_id) is None:
                    raise UnknownPairError(f"pair {pair_id} does not exist")
                lease = session.get(PairLeaseRow, (pair_id, annotator))
                if shown_at is None and lease is not None:
                    shown_at = lease.shown_at
                row = LabelRow(
                    pair_id=pair_id,
                    annotator=annotator,
                    preference=preference,
                    p_left=p_left,
                    shown_at=as_utc(shown_at) if shown_at is not None else None,
                    answered_at=answered_at,
                )
                session.add(row)
                session.flush()
                if lease is not None:
                    session.delete(lease)
                return row.id
        except IntegrityError as exc:
            raise DuplicateLabelError(f"annotator {annotator!r} already labelled pair {pair_id}") from exc

    # -- handing pairs out ------------------------------------------------------------------------
    def next_pair(
        self, annotator: str, now: dt.datetime | None = None, lease_seconds: float = 60.0
    ) -> Lease | None:
        """Lease the next pair to show ``annotator``, or None when no pair is ready for them.

        In order of preference, in one transaction:

        1. the pair this annotator already holds an unexpired lease on (a reload shows the same
           pair; the lease is renewed, ``shown_at`` stays the first showing);
        2. the oldest pair nobody has labelled yet;
        3. the oldest pair other annotators labelled but this one did not.

        Never a pair this annotator labelled, and never a pair leased to someone else until that
        lease expires (even when nothing else is left: the caller then gets None and asks again
        later, so two annotators never label the same pair at the same time by accident). The
        lease lasts ``lease_seconds`` from ``now``.
        """
        now = as_utc(now) if now is not None else utcnow()
        until = now + dt.timedelta(seconds=lease_seconds)
        labelled_by_annotator = exists().where(LabelRow.pair_id == PairRow.id, LabelRow.annotator == annotator)
        labelled_by_anyone = exists().where(LabelRow.pair_id == PairRow.id)
        leased_to_another = exists().where(
            PairLeaseRow.pair_id == PairRow.id,
            PairLeaseRow.annotator != annotator,
            PairLeaseRow.leased_until > now,
        )
        columns = select(PairRow.id, PairRow.segment_1_id, PairRow.segment_2_id)
        with self._write_lock, self._sessions.begin() as session:
            # The first statement writes, so SQLite takes its write lock before anything is read:
            # two processes handing out pairs at once cannot both pick the same pair.
            session.execute(
                update(PairLeaseRow)
                .where(PairLeaseRow.annotator == annotator, PairLeaseRow.leased_until > now)
                .values(leased_until=until)
                .execution_options(synchronize_session=False)
            )
            held = session.execute(
                select(PairRow.id, PairRow.segment_1_id, PairRow.segment_2_id, PairLeaseRow.shown_at)
                .join(PairLeaseRow, PairLeaseRow.pair_id == PairRow.id)
                .where(PairLeaseRow.annotator == annotator, PairLeaseRow.leased_until > now)
                .order_by(PairRow.id)
                .limit(1)
            ).first()
            if held is not None:
                pair_id, first, second, shown_at = held
                return Lease(pair_id, first, second, annotator, as_utc(shown_at), until)
            found = None
            for unlabelled in (~labelled_by_anyone, ~labelled_by_annotator):
                query = columns.where(unlabelled, ~leased_to_another).order_by(PairRow.id).limit(1)
                if not self._is_sqlite:  # other databases: concurrent transactions skip a row being leased
                    query = query.with_for_update(skip_locked=True, of=PairRow)
                found = session.execute(query).first()
                if found is not None:
                    break
            if found is None:
                return None
            pair_id, first, second = found
            lease = session.get(PairLeaseRow, (pair_id, annotator))  # an expired lease of this annotator
            if lease is None:
                session.add(PairLeaseRow(pair_id=pair_id, annotator=annotator, shown_at=now, leased_until=until))
            else:
                lease.shown_at, lease.leased_until = now, until
            return Lease(pair_id, first, second, annotator, now, until)

    def queue_counts(self, now: dt.datetime | None = None) -> dict[str, int]:
        """``pairs_ready``: pairs nobody has labelled yet; ``pairs_leased``: pairs on someone's screen now."""
        now = as_utc(now) if now is not None else utcnow()
        unlabelled = ~exists().where(LabelRow.pair_id == PairRow.id)
        with self._sessions() as session:
            return {
                "pairs_ready": session.scalar(select(func.count()).select_from(PairRow).where(unlabelled)) or 0,
                "pairs_leased": session.scalar(
                    select(func.count(func.distinct(PairLeaseRow.pair_id))).where(PairLeaseRow.leased_until > now)
                ) or 0,
            }

    def label_records(self, after: int = 0, limit: int | None = None) -> list[LabelRecord]:
        """Labels with id > ``after``, oldest first, at most ``limit``, with times and segment ids."""
        query = (
            select(LabelRow, PairRow)
            .join(PairRow, LabelRow.pair_id == PairRow.id)
            .where(LabelRow.id > after)
            .order_by(LabelRow.id)
            .limit(limit)
        )
        with self._sessions() as session:
            return [
                LabelRecord(
                    id=label.id,
                    pair_id=label.pair_id,
                    annotator=label.annotator,
                    preference=label.preference,
                    p_left=label.p_left,
                    shown_at=as_utc(label.shown_at) if label.shown_at is not None else None,
                    answered_at=as_utc(label.answered_at),
                    segment_1_id=pair.segment_1_id,
                    segment_2_id=pair.segment_2_id,
                )
                for label, pair in session.execute(query)
            ]

    def label_count(self, annotator: str) -> int:
        """How many labels ``annotator`` has given."""
        with self._sessions() as session:
            return session.scalar(select(func.count()).select_from(LabelRow).where(LabelRow.annotator == annotator)) or 0

    def counts(self) -> dict[str, int]:
        with self._sessions() as session:
            return {
                "segments": session.scalar(select(func.count()).select_from(SegmentRow)) or 0,
                "pairs": session.scalar(select(func.count()).select_from(PairRow)) or 0,
                "labels": session.scalar(select(func.count()).select_from(LabelRow)) or 0,
            }


__all__ = [
    "DATABASE_FILE",
    "DuplicateLabelError",
    "LabelRecord",
    "Lease",
    "Store",
    "UnknownPairError",
    "as_utc",
    "utcnow",
]
