"""Which pair each annotator is shown next, and the leases: kept in the serving process's memory.

A lease is soft and short-lived (a minute): losing every lease to a ``kill -9`` costs an annotator
one re-shown pair, while writing each hand-out to the database would cost a transaction (and an
fsync) per ``GET /api/pairs/next``. So ``PairQueue`` holds, in memory, the pairs in id order, who
labelled each one and the leases, and ``Store.next_pair`` answers from it without writing. Pairs
and labels that other processes (the trainer) add are read incrementally (``id > last seen``).

The leases are those of this one object, so one process hands out a store's pairs: ``dipper
serve`` runs a single uvicorn worker. Two serving processes on one store would each lease the
same pairs to different annotators (labels would still be stored once per pair and annotator).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
from collections.abc import Callable, Iterable


@dataclasses.dataclass(frozen=True)
class Lease:
    """A pair handed to one annotator by ``Store.next_pair`` (times are timezone-aware UTC)."""

    pair_id: int
    segment_1_id: int  # shown on the left
    segment_2_id: int  # shown on the right
    annotator: str
    shown_at: dt.datetime
    leased_until: dt.datetime


class PairQueue:
    """The hand-out order and the leases of one store (not thread-safe: ``Store`` holds a lock)."""

    def __init__(self) -> None:
        self.pairs: list[tuple[int, int, int]] = []  # (pair id, left segment, right segment), oldest first
        self.last_pair_id = 0  # the largest pair id read from the store
        self.last_label_id = 0  # the largest label id read from the store
        self._labellers: dict[int, set[str]] = {}  # pair id -> who labelled it
        self._unlabelled_from = 0  # position in pairs: every pair before it has a label
        self._labelled_from: dict[str, int] = {}  # annotator -> position: they labelled every pair before it
        self._leases: dict[int, Lease] = {}  # pair id -> its latest lease (expired or not)
        self._held: dict[str, Lease] = {}  # annotator -> their latest lease
        self._shown: dict[tuple[int, str], dt.datetime] = {}  # (pair id, annotator) -> first showing, until labelled

    # -- what the store tells it --------------------------------------------------------------
    def add_pairs(self, rows: Iterable[tuple[int, int, int]]) -> None:
        """Pairs with ids above ``last_pair_id``, in id order."""
        for row in rows:
            self.pairs.append(tuple(row))
            self.last_pair_id = row[0]

    def add_labels(self, rows: Iterable[tuple[int, str]]) -> None:
        """(pair id, annotator) of new labels; each ends that annotator's lease on the pair."""
        for pair_id, annotator in rows:
            self._labellers.setdefault(pair_id, set()).add(annotator)
            self._shown.pop((pair_id, annotator), None)
            if self._leases.get(pair_id) is not None and self._leases[pair_id].annotator == annotator:
                del self._leases[pair_id]
            if self._held.get(annotator) is not None and self._held[annotator].pair_id == pair_id:
                del self._held[annotator]

    def shown_at(self, pair_id: int, annotator: str) -> dt.datetime | None:
        """When ``pair_id`` was first shown to ``annotator`` (None if never, or since labelled)."""
        return self._shown.get((pair_id, annotator))

    def leased(self, now: dt.datetime) -> int:
        """Pairs on someone's screen now (an unexpired lease)."""
        return sum(lease.leased_until > now for lease in self._leases.values())

    # -- handing pairs out --------------------------------------------------------------------
    def next_pair(self, annotator: str, now: dt.datetime, lease_seconds: float) -> Lease | None:
        """The order of ``Store.next_pair``: the pair they hold, the oldest unlabelled pair, the
        oldest pair only others labelled; never one leased to someone else, never one they labelled."""
        until = now + dt.timedelta(seconds=lease_seconds)
        held = self._held.get(annotator)
        if held is not None and held.leased_until > now:
            return self._lease(dataclasses.replace(held, leased_until=until))
        self._unlabelled_from = self._skip(self._unlabelled_from, lambda labellers: bool(labellers))
        mine = self._labelled_from[annotator] = self._skip(self._labelled_from.get(annotator, 0),
                                                           lambda labellers: annotator in labellers)
        position = self._first_free(self._unlabelled_from, annotator, now, lambda labellers: not labellers)
        if position is None:  # unlabelled pairs left are leased to others, so: pairs they did not label
            position = self._first_free(mine, annotator, now, lambda labellers: annotator not in labellers)
        if position is None:
            return None
        pair_id, left, right = self.pairs[position]
        self._shown[pair_id, annotator] = now  # a fresh showing, even of a pair whose lease lapsed
        return self._lease(Lease(pair_id, left, right, annotator, now, until))

    def _lease(self, lease: Lease) -> Lease:
        self._leases[lease.pair_id] = self._held[lease.annotator] = lease
        return lease

    def _labellers_at(self, position: int) -> set[str] | tuple[()]:
        return self._labellers.get(self.pairs[position][0], ())

    def _skip(self, position: int, done: Callable[[set[str]], bool]) -> int:
        """The first position from ``position`` on whose pair is not ``done``. Labels are never taken
        back, so a done prefix stays done and later scans start after it."""
        while position < len(self.pairs) and done(self._labellers_at(position)):
            position += 1
        return position

    def _first_free(self, position: int, annotator: str, now: dt.datetime,
                    wanted: Callable[[set[str]], bool]) -> int | None:
        """The first position from ``position`` on whose pair is ``wanted`` and not leased to another."""
        for position in range(position, len(self.pairs)):
            lease = self._leases.get(self.pairs[position][0])
            if lease is not None and lease.annotator != annotator and lease.leased_until > now:
                continue
            if wanted(self._labellers_at(position)):
                return position
        return None


__all__ = ["Lease", "PairQueue"]
