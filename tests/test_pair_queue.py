"""``PairQueue``'s hand-out order against a brute-force reading of the rule, on random histories."""

from __future__ import annotations

import datetime as dt
import random

import pytest

from db.pair_queue import PairQueue

T0 = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)


def reference_next(pairs, labellers, leases, annotator, now):
    """The rule of ``Store.next_pair``, by scanning everything: the lease they hold, the oldest pair
    nobody labelled, the oldest pair they did not label; never one leased to another, never theirs."""
    held = [p for p, lease in leases.items() if lease.annotator == annotator and lease.leased_until > now]
    if held:
        return held[0]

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
    queue, pairs, labellers = PairQueue(), [], {}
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
            expected = reference_next(pairs, labellers, queue._leases, annotator, now)
            lease = queue.next_pair(annotator, now, lease_seconds=10.0)
            assert (lease.pair_id if lease else None) == expected, f"step {step}"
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
