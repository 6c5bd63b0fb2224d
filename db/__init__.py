"""The preference store: segments, pairs and labels in SQLite (WAL) or any SQLAlchemy URL.

Public surface: ``Store`` (all reads and writes, and the web app's leases: ``next_pair``),
``Segment`` (the typed container a segment travels in), ``PREFERENCES`` and
``preference_probability`` (how a label becomes P(segment 1 preferred)).
"""

from db.schemas import PREFERENCES, Segment, preference_probability
from db.store import DuplicateLabelError, LabelRecord, Lease, Store, UnknownPairError, database_url_for

__all__ = [
    "PREFERENCES",
    "DuplicateLabelError",
    "LabelRecord",
    "Lease",
    "Segment",
    "Store",
    "UnknownPairError",
    "database_url_for",
    "preference_probability",
]
