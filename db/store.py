"""All reads and writes of segments, pairs and labels go through ``Store``.

SQLite runs in WAL mode with ``synchronous=FULL``: a label that was acknowledged survives a
``kill -9`` of every process, and the trainer can read while the web app writes.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

from sqlalchemy import create_engine, event, func, select
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import sessionmaker

from db.models import Base, LabelRow, PairRow, SegmentRow, utcnow
from db.schemas import Segment, preference_probability

DATABASE_FILE = "dipper.db"


class UnknownPairError(LookupError):
    """The pair id does not exist in the store."""


class DuplicateLabelError(ValueError):
    """This annotator already labelled this pair."""


@dataclasses.dataclass(frozen=True)
class Label:
    id: int
    pair_id: int
    annotator: str
    preference: str
    p_left: float | None
    segment_1_id: int
    segment_2_id: int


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
        self, pair_id: int, annotator: str, preference: str, shown_at: dt.datetime | None = None
    ) -> int:
        """Store one answer; raises ``UnknownPairError`` or ``DuplicateLabelError`` and stores nothing."""
        p_left = preference_probability(preference)
        row = LabelRow(
            pair_id=pair_id, annotator=annotator, preference=preference, p_left=p_left, shown_at=shown_at
        )
        try:
            with self._sessions.begin() as session:
                if session.get(PairRow, pair_id) is None:
                    raise UnknownPairError(f"pair {pair_id} does not exist")
                session.add(row)
                session.flush()
                return row.id
        except IntegrityError as exc:
            raise DuplicateLabelError(f"annotator {annotator!r} already labelled pair {pair_id}") from exc

    def labels_after(self, label_id: int = 0) -> list[Label]:
        """Every label with id > ``label_id``, oldest first, with the pair's two segment ids."""
        query = (
            select(LabelRow, PairRow)
            .join(PairRow, LabelRow.pair_id == PairRow.id)
            .where(LabelRow.id > label_id)
            .order_by(LabelRow.id)
        )
        with self._sessions() as session:
            return [
                Label(
                    id=label.id,
                    pair_id=label.pair_id,
                    annotator=label.annotator,
                    preference=label.preference,
                    p_left=label.p_left,
                    segment_1_id=pair.segment_1_id,
                    segment_2_id=pair.segment_2_id,
                )
                for label, pair in session.execute(query)
            ]

    def counts(self) -> dict[str, int]:
        with self._sessions() as session:
            return {
                "segments": session.scalar(select(func.count()).select_from(SegmentRow)) or 0,
                "pairs": session.scalar(select(func.count()).select_from(PairRow)) or 0,
                "labels": session.scalar(select(func.count()).select_from(LabelRow)) or 0,
            }


__all__ = ["DATABASE_FILE", "DuplicateLabelError", "Label", "Store", "UnknownPairError", "utcnow"]
