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

import bisect
import dataclasses
import datetime as dt
from collections.abc import Callable, Iterable


LEASE_RENEWALS = 3
"""A lease renews (a reload, another ``/next``) to at most this many lease lengths after the pair was
first shown without an answer; the annotator is then not given that pair again for one lease
length, so one client polling under many names cannot keep pairs from the others."""
OVERLAP_HASH = 2654435761  # Knuth's multiplicative hash: consecutive pair ids spread evenly over [0, 2^32)
SHOWN_SECONDS = 900.0
"""How long a showing's time is kept for the label that answers it (a later answer is stored
without its shown time), so the pairs shown and never answered do not pile up in memory."""


@dataclasses.dataclass(frozen=True)
class Lease:
    """A pair handed to one annotator by ``Store.next_pair`` (times are timezone-aware UTC)."""

    pair_id: int
    segment_1_id: int  # shown on the left
    segment_2_id: int  # shown on the right
    annotator: str
    shown_at: dt.datetime
    leased_until: dt.datetime


def overlapped(pair_id: int, overlap: float) -> bool:
    """Whether ``pair_id`` is one of the share ``overlap`` of pairs that go to two annotators: a
    fixed choice by id (every process and restart agrees), about ``overlap`` of any run of ids."""
    return (pair_id * OVERLAP_HASH) % 2**32 < overlap * 2**32


class PairQueue:
    """The hand-out order and the leases of one store (not thread-safe: ``Store`` holds a lock).

    With ``overlap`` F > 0, the pairs ``overlapped`` picks (a share F) are wanted twice: once such a
    pair has one answer, it goes to the next other annotator who asks before any unlabelled pair,
    so those pairs get a second answer while the labels are fresh (agreement, the soft label)."""

    def __init__(self, overlap: float = 0.0, record_handed: bool = False) -> None:
        if not 0 <= overlap <= 1:
            raise ValueError(f"overlap must be a share in [0, 1]; got {overlap}")
        self.overlap = overlap
        # annotator -> every pair id handed to them (``was_handed``), kept only when asked for: with
        # personal tokens the names are the few the researcher made, so this grows with the labels
        self._handed: dict[str, set[int]] | None = {} if record_handed else None
        self._second: list[int] = []  # positions of overlapped pairs with exactly one labeller, in order
        self._retired: set[int] = set()  # pair ids the trainer retired: handed to nobody new
        self._retired_upto = 0  # every position before it holds a retired pair
        self.pairs: list[tuple[int, int, int]] = []  # (pair id, left segment, right segment), oldest first
        self.last_pair_id = 0  # the largest pair id read from the store
        self.last_label_id = 0  # the largest label id read from the store
        self._labellers: dict[int, set[str]] = {}  # pair id -> who labelled it
        self._position: dict[int, int] = {}  # pair id -> its position in pairs
        # The unlabelled pairs, as a union-find over positions: _skip_to[i] == i for an unlabelled
        # pair, i + 1 once it has a label; _find_unlabelled(i) follows (and shortens) the chain to
        # the first unlabelled position at or after i. A pair left unlabelled (an annotator who
        # walked away with its lease) then costs nothing to skip, and each hand-out looks at
        # the unlabelled pairs leased to others only.
        self._skip_to: list[int] = []
        self._labelled_from: dict[str, int] = {}  # annotator -> position: they labelled every pair before it
        self._leases: dict[int, Lease] = {}  # pair id -> its latest lease (expired or not)
        self._held: dict[str, Lease] = {}  # annotator -> their latest lease
        self._shown: dict[tuple[int, str], dt.datetime] = {}  # (pair id, annotator) -> first showing, until labelled
        self._again: dict[str, int] = {}  # annotator -> the pair whose answer they undid: shown to them next
        self._swept_at: dt.datetime | None = None  # when ``_sweep`` last dropped what no hand-out needs

    # -- what the store tells it --------------------------------------------------------------
    def add_pairs(self, rows: Iterable[tuple[int, int, int]]) -> None:
        """Pairs with ids above ``last_pair_id``, in id order."""
        for row in rows:
            position = len(self.pairs)
            self.pairs.append(tuple(row))
            self._position[row[0]] = position
            self._skip_to.append(position + 1 if self._done(row[0]) else position)
            self.last_pair_id = row[0]
            self._wanted_twice(row[0])
        self._advance_retired_upto()

    def add_labels(self, rows: Iterable[tuple[int, str]]) -> None:
        """(pair id, annotator) of new labels; each ends that annotator's lease on the pair."""
        for pair_id, annotator in rows:
            self._labellers.setdefault(pair_id, set()).add(annotator)
            if pair_id in self._position:  # else: marked labelled when the pair is read
                position = self._position[pair_id]
                self._skip_to[position] = position + 1
            self._shown.pop((pair_id, annotator), None)
            if self._leases.get(pair_id) is not None and self._leases[pair_id].annotator == annotator:
                del self._leases[pair_id]
            if self._held.get(annotator) is not None and self._held[annotator].pair_id == pair_id:
                del self._held[annotator]
            self._wanted_twice(pair_id)

    def retract_label(self, pair_id: int, annotator: str) -> None:
        """``annotator`` undid their answer on ``pair_id``: they may answer it again, it is the next
        pair they are shown, and the lease on the pair they were shown meanwhile ends."""
        labellers = self._labellers.get(pair_id, set())
        labellers.discard(annotator)
        self._wanted_twice(pair_id)
        position = self._position.get(pair_id)
        if position is not None:
            if not labellers:  # unlabelled again: the skip chains may jump over it, so rebuild them (undo is rare)
                self._skip_to = [i + 1 if self._done(pair[0]) else i for i, pair in enumerate(self.pairs)]
            self._labelled_from[annotator] = min(self._labelled_from.get(annotator, 0), position)
        held = self._held.pop(annotator, None)
        if held is not None and self._leases.get(held.pair_id) is held:
            del self._leases[held.pair_id]
        self._again[annotator] = pair_id

    def retire(self, pair_ids: Iterable[int]) -> None:
        """The trainer retired these pairs (``Store.retire_waiting``): nobody new is shown them. A
        lease on one stays (its holder may answer), and so does an undone answer's way back."""
        for pair_id in pair_ids:
            self._retired.add(pair_id)
            position = self._position.get(pair_id)
            if position is not None:  # else: marked when the pair is read
                self._skip_to[position] = position + 1
                self._wanted_twice(pair_id)
        self._advance_retired_upto()

    def _advance_retired_upto(self) -> None:
        while self._retired_upto < len(self.pairs) and self.pairs[self._retired_upto][0] in self._retired:
            self._retired_upto += 1

    def _done(self, pair_id: int) -> bool:
        """Off the unlabelled chain: labelled by someone, or retired."""
        return bool(self._labellers.get(pair_id)) or pair_id in self._retired

    def _wanted_twice(self, pair_id: int) -> None:
        """Keep ``_second`` to the overlapped pairs read so far that have exactly one labeller."""
        position = self._position.get(pair_id)
        if position is None or not self.overlap or not overlapped(pair_id, self.overlap):
            return
        index = bisect.bisect_left(self._second, position)
        listed = index < len(self._second) and self._second[index] == position
        wanted = len(self._labellers.get(pair_id, ())) == 1 and pair_id not in self._retired
        if wanted and not listed:
            self._second.insert(index, position)
        elif listed and not wanted:
            del self._second[index]

    def shown_at(self, pair_id: int, annotator: str) -> dt.datetime | None:
        """When ``pair_id`` was first shown to ``annotator`` (None if never, or since labelled)."""
        return self._shown.get((pair_id, annotator))

    def was_handed(self, pair_id: int, annotator: str) -> bool:
        """Whether ``next_pair`` handed ``pair_id`` to ``annotator`` (only with ``record_handed``)."""
        return self._handed is not None and pair_id in self._handed.get(annotator, ())

    def leased(self, now: dt.datetime) -> int:
        """Pairs on someone's screen now (an unexpired lease)."""
        return sum(lease.leased_until > now for lease in self._leases.values())

    # -- handing pairs out --------------------------------------------------------------------
    def next_pair(self, annotator: str, now: dt.datetime, lease_seconds: float) -> Lease | None:
        """The order of ``Store.next_pair``: the pair they hold, the pair whose answer they just
        undid (even when leased to another: it is theirs to correct), the oldest overlapped pair
        another annotator answered alone, the oldest unlabelled pair, the oldest pair only others
        labelled; never one leased to someone else, never one they labelled, and (but for the first
        two) never a retired one."""
        self._sweep(now, lease_seconds)
        lease = dt.timedelta(seconds=lease_seconds)
        held, avoid = self._held.get(annotator), None
        if held is not None:
            cap = held.shown_at + LEASE_RENEWALS * lease
            if held.leased_until > now:  # renewed, never past its cap
                return self._lease(dataclasses.replace(held, leased_until=min(now + lease, cap)), now)
            if held.leased_until >= cap and now < cap + lease:  # kept to its cap unanswered: another pair, if any
                avoid = self._position[held.pair_id]
        again = self._again.pop(annotator, None)
        if again is not None and again in self._position and annotator not in self._labellers.get(again, ()):
            position = self._position[again]
        else:
            position = self._first_second_answer(annotator, now, avoid)
            if position is None:
                position = self._first_free_unlabelled(annotator, now, avoid)
        if position is None:  # unlabelled pairs left are leased to others, so: pairs they did not label
            floor = self._retired_upto  # (the leading retired pairs are nobody's to skip one by one)
            mine = self._skip(max(self._labelled_from.get(annotator, 0), floor),
                              lambda pair_id: annotator in self._labellers.get(pair_id, ()) or pair_id in self._retired)
            if mine > floor:  # past the floor only their own labels skip: a name that labelled nothing keeps no state
                self._labelled_from[annotator] = mine
            position = self._first_free(mine, annotator, now, lambda pair_id: annotator not in
                                        self._labellers.get(pair_id, ()) and pair_id not in self._retired, avoid)
        if position is None:
            return None
        until = now + lease
        pair_id, left, right = self.pairs[position]
        self._shown[pair_id, annotator] = now  # a fresh showing, even of a pair whose lease lapsed
        return self._lease(Lease(pair_id, left, right, annotator, now, until), now)

    def _lease(self, lease: Lease, now: dt.datetime) -> Lease:
        """Hand ``lease`` out; another annotator's unexpired lease on the pair (which only an undone
        pair, shown again to its annotator, can meet) stays the one that keeps the pair from others."""
        self._held[lease.annotator] = lease
        if self._handed is not None:
            self._handed.setdefault(lease.annotator, set()).add(lease.pair_id)
        if not self._leased_to_another(self._position[lease.pair_id], lease.annotator, now):
            self._leases[lease.pair_id] = lease
        return lease

    def _sweep(self, now: dt.datetime, lease_seconds: float) -> None:
        """At most once a lease length: drop the expired leases, the held leases whose rest after
        their cap is over too, and showings older than ``SHOWN_SECONDS`` (none of them decides a
        hand-out), so memory follows the pairs on screen, not every name and showing ever seen."""
        lease = dt.timedelta(seconds=lease_seconds)
        if self._swept_at is not None and now - self._swept_at < lease:
            return
        self._swept_at = now
        self._leases = {pair_id: held for pair_id, held in self._leases.items() if held.leased_until > now}
        self._held = {name: held for name, held in self._held.items() if held.leased_until + lease > now}
        oldest = now - dt.timedelta(seconds=SHOWN_SECONDS)
        self._shown = {key: shown for key, shown in self._shown.items() if shown > oldest}

    def _labellers_at(self, position: int) -> set[str] | tuple[()]:
        return self._labellers.get(self.pairs[position][0], ())

    def _skip(self, position: int, done: Callable[[int], bool]) -> int:
        """The first position from ``position`` on whose pair (id) is not ``done``. A done prefix stays done
        (an undo moves the annotator's start back, ``retract_label``), so later scans start after it."""
        while position < len(self.pairs) and done(self.pairs[position][0]):
            position += 1
        return position

    def _find_unlabelled(self, position: int) -> int:
        """The first unlabelled position at or after ``position`` (``len(pairs)`` if none)."""
        skip_to, root = self._skip_to, position
        while root < len(skip_to) and skip_to[root] != root:
            root = skip_to[root]
        while position < len(skip_to) and skip_to[position] != root and position != root:  # path compression
            skip_to[position], position = root, skip_to[position]
        return root

    def _leased_to_another(self, position: int, annotator: str, now: dt.datetime) -> bool:
        lease = self._leases.get(self.pairs[position][0])
        return lease is not None and lease.annotator != annotator and lease.leased_until > now

    def _first_free_unlabelled(self, annotator: str, now: dt.datetime, avoid: int | None = None) -> int | None:
        """The oldest pair nobody labelled that is not leased to another annotator (nor at ``avoid``)."""
        position = self._find_unlabelled(0)
        while position < len(self.pairs):
            if position != avoid and not self._leased_to_another(position, annotator, now):
                return position
            position = self._find_unlabelled(position + 1)
        return None

    def _first_second_answer(self, annotator: str, now: dt.datetime, avoid: int | None = None) -> int | None:
        """The oldest overlapped pair with one answer, not this annotator's, not leased to another."""
        for position in self._second:
            if (position != avoid and annotator not in self._labellers_at(position)
                    and not self._leased_to_another(position, annotator, now)):
                return position
        return None

    def _first_free(self, position: int, annotator: str, now: dt.datetime,
                    wanted: Callable[[int], bool], avoid: int | None = None) -> int | None:
        """The first position from ``position`` on whose pair is ``wanted`` and not leased to another
        (nor at ``avoid``)."""
        for position in range(position, len(self.pairs)):
            if position == avoid or self._leased_to_another(position, annotator, now):
                continue
            if wanted(self.pairs[position][0]):
                return position
        return None


__all__ = ["Lease", "PairQueue", "overlapped"]
