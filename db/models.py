"""SQLAlchemy tables: one row per segment, pair, label and annotator with a personal link."""

from __future__ import annotations

import datetime as dt

from sqlalchemy import (
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


class Base(DeclarativeBase):
    pass


class SegmentRow(Base):
    __tablename__ = "segments"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    env: Mapped[str] = mapped_column(String(32))
    episode: Mapped[int] = mapped_column(Integer)
    start_step: Mapped[int] = mapped_column(Integer)
    num_steps: Mapped[int] = mapped_column(Integer)
    task_return: Mapped[float] = mapped_column(Float)
    payload: Mapped[bytes] = mapped_column(LargeBinary)  # npz of the Segment's arrays
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


PAIR_RETIRED = text("retired_at IS NOT NULL")


class PairRow(Base):
    """A pair of segments to label. A retired pair (``retired_at`` set: the trainer made fresher
    ones, ``--max-pairs-waiting``) is handed to nobody new; its row, and any label it got, stay."""

    __tablename__ = "pairs"
    __table_args__ = (
        Index("retired_pairs", "retired_at", sqlite_where=PAIR_RETIRED, postgresql_where=PAIR_RETIRED),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    segment_1_id: Mapped[int] = mapped_column(ForeignKey("segments.id"))  # shown on the left
    segment_2_id: Mapped[int] = mapped_column(ForeignKey("segments.id"))  # shown on the right
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    retired_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)


NOT_RETRACTED = text("retracted_at IS NULL")
RETRACTED = text("retracted_at IS NOT NULL")


class LabelRow(Base):
    """One answer. An undone answer keeps its row with ``retracted_at`` set (the retraction's record);
    only answers not retracted count, so an annotator may answer a pair again after undoing."""

    __tablename__ = "labels"
    __table_args__ = (
        Index("one_label_per_annotator", "pair_id", "annotator", unique=True,
              sqlite_where=NOT_RETRACTED, postgresql_where=NOT_RETRACTED),
        Index("retracted_labels", "retracted_at", sqlite_where=RETRACTED, postgresql_where=RETRACTED),
        CheckConstraint("preference IN ('left', 'right', 'equal', 'skip')", name="known_preference"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    pair_id: Mapped[int] = mapped_column(ForeignKey("pairs.id"), index=True)
    annotator: Mapped[str] = mapped_column(String(128))
    preference: Mapped[str] = mapped_column(String(8))
    p_left: Mapped[float | None] = mapped_column(Float, nullable=True)  # P(segment 1 preferred)
    shown_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    answered_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    retracted_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)  # undone then



class AnnotatorRow(Base):
    """A person given a personal link (``dipper annotators add``, ``POST /api/annotators``). Only the
    SHA-256 of their token is kept, so the store file gives no one a way in; with ``dipper serve
    --auth tokens`` the API takes an annotator's labels only with their token."""

    __tablename__ = "annotators"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(128), unique=True)
    token_sha256: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class DemandRow(Base):
    """One row (id 1): when an annotator last asked for a pair and got none (a 204 from
    ``GET /api/pairs/next``). The trainer reads it at each label poll and, with random pairing, forms
    a feedback round then instead of waiting for ``--feedback-every`` episodes."""

    __tablename__ = "demand"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    wanted_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))
