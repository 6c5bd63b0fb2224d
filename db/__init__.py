"""The preference store: segments, pairs and labels in SQLite (WAL) or any SQLAlchemy URL.

Public surface: ``Store`` (all reads and writes, the web app's leases: ``next_pair``, and
``retract_label`` to undo an answer), ``Segment`` (the typed container a segment travels in; ``shared_start`` compares two's beginnings),
``PREFERENCES`` and ``preference_probability`` (how a label becomes P(segment 1 preferred)).
"""

from db.schemas import PREFERENCES, Segment, SharedStart, preference_probability, shared_start
from db.store import (
    AlreadyRetractedError,
    DuplicateAnnotatorError,
    DuplicateLabelError,
    LabelRecord,
    LabelStoreError,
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
    "DuplicateAnnotatorError",
    "DuplicateLabelError",
    "LabelRecord",
    "LabelStoreError",
    "Lease",
    "NotYourLabelError",
    "RetractionError",
    "Segment",
    "SharedStart",
    "Store",
    "StoreSchemaError",
    "UndoTooLateError",
    "UnknownLabelError",
    "UnknownPairError",
    "database_url_for",
    "preference_probability",
    "shared_start",
]
