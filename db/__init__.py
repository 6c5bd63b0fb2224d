"""The preference store: segments, pairs and labels in SQLite (WAL) or any SQLAlchemy URL.

Public surface: ``Store`` (all reads and writes, the web app's leases: ``next_pair``, and
``retract_label`` to undo an answer), ``Segment`` (the typed container a segment travels in),
``PREFERENCES`` and ``preference_probability`` (how a label becomes P(segment 1 preferred)).
"""

from db.schemas import PREFERENCES, Segment, preference_probability
from db.store import (
    AlreadyRetractedError,
    DuplicateLabelError,
    LabelRecord,
    Lease,
    NotYourLabelError,
    RetractionError,
    Store,
    StoreSchemaError,
    UndoTooLateError,
    UnknownLabelError,
    UnknownPairError,
    database_url_for,
)

__all__ = [
    "PREFERENCES",
    "AlreadyRetractedError",
    "DuplicateLabelError",
    "LabelRecord",
    "Lease",
    "NotYourLabelError",
    "RetractionError",
    "Segment",
    "Store",
    "StoreSchemaError",
    "UndoTooLateError",
    "UnknownLabelError",
    "UnknownPairError",
    "database_url_for",
    "preference_probability",
]
