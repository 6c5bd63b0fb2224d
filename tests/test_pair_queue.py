"""``PairQueue``'s hand-out order against a brute-force reading of the rule, on random histories."""

from __future__ import annotations

import datetime as dt
import random

import pytest

from db.pair_queue import PairQueue

T0 = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)


def reference_next(pairs, labellers, leases, held, annotator, now, again):
    """The rule of ``Store.next_pair``, by scanning everything: the lease they hold, the pair whose
    answer they undid (even if leased to another), the oldest pair nobody labelled, the oldest pair
    they did not label; never one leased to another, never theirs."""
    if annotator in held and held[annotator].leased_until > now:
        return held[annotator].pair_id
    undone = again.pop(annotator, None)
    if undone is not None and annotator not in labellers.get(undone, ()):
        return undone

    def free(p):
        lease = leases.get(p)
        return lease is None or lease.annotator == annotator or lease.leased_until <= now

    for wanted in (lambda p: not labellers.get(p), lambda p: annotator not in labellers.get(p, ())):
        for p, _, _ in pairs:
            if wanted(p) and free(p):
                return p
    return None


@pytest.mark.parametrize("seed", range(5))
def test_the_queue_hands_out_pairs_as_the_rule_says(seed):
    rng = random.Random(seed)
    queue, pairs, labellers, again = PairQueue(), [], {}, {}
    names = [f"a{i}" for i in range(6)]
    now = T0
    for step in range(3000):
        now += dt.timedelta(seconds=rng.choice([0.1, 0.5, 3.0]))
        roll = rng.random()
        if roll < 0.05 or not pairs:
            new = [(len(pairs) + i + 1, 0, 0) for i in range(rng.randint(1, 4))]
            pairs.extend(new)
            queue.add_pairs(new)
        elif roll < 0.5:
            annotator = rng.choice(names)
            expected = reference_next(pairs, labellers, queue._leases, queue._held, annotator, now, again)
            lease = queue.next_pair(annotator, now, lease_seconds=10.0)
            assert (lease.pair_id if lease else None) == expected, f"step {step}"
        elif roll < 0.55:  # someone undoes one of their answers
            annotator = rng.choice(names)
            theirs = [p for p, who in labellers.items() if annotator in who]
            if theirs:
                undone = rng.choice(theirs)
                labellers[undone].discard(annotator)
                again[annotator] = undone
                queue.retract_label(undone, annotator)
                assert annotator not in queue._held  # the pair they were shown meanwhile is let go
        else:  # someone answers the pair they hold (or walks away: no label)
            annotator = rng.choice(names)
            held = queue._held.get(annotator)
            if held is not None and held.leased_until > now and rng.random() < 0.8:
                labellers.setdefault(held.pair_id, set()).add(annotator)
                queue.add_labels([(held.pair_id, annotator)])
            elif rng.random() < 0.1:  # another process stored a pair and its label: the label is read first
                future = len(pairs) + 1
                labellers.setdefault(future, set()).add(annotator)
                pairs.append((future, 0, 0))
                queue.add_labels([(future, annotator)])
                queue.add_pairs([(future, 0, 0)])


def test_an_undone_pair_comes_back_first_and_again_after_its_lease_lapses():
    queue = PairQueue()
    queue.add_pairs([(1, 10, 11), (2, 12, 13)])
    queue.add_labels([(1, "alice"), (2, "alice"), (1, "bob"), (2, "bob")])
    assert queue.next_pair("alice", T0, lease_seconds=10.0) is None  # she labelled everything
    queue.retract_label(1, "alice")
    lease = queue.next_pair("alice", T0, lease_seconds=10.0)
    assert (lease.pair_id, lease.shown_at) == (1, T0)
    later = T0 + dt.timedelta(seconds=11)  # she walked away; her lease lapsed
    assert queue.next_pair("alice", later, lease_seconds=10.0).pair_id == 1  # still hers to answer
    assert queue.next_pair("bob", later, lease_seconds=10.0) is None
    queue.add_labels([(1, "alice")])
    assert queue.next_pair("alice", later, lease_seconds=10.0) is None
