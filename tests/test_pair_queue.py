"""``PairQueue``'s hand-out order against a brute-force reading of the rule, on random histories."""

from __future__ import annotations

import datetime as dt
import random

import pytest

from db.pair_queue import LEASE_RENEWALS, SHOWN_SECONDS, PairQueue, overlapped

T0 = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)
LEASE = 10.0


def reference_next(pairs, labellers, leases, held, annotator, now, again, overlap=0.0, retired=frozenset()):
    """The rule of ``Store.next_pair``, by scanning everything: the lease they hold, the pair whose
    answer they undid (even if leased to another), the oldest overlapped pair with one answer (not
    theirs), the oldest pair nobody labelled, the oldest pair they did not label; never one leased
    to another, never theirs, and for one lease length not the one whose lease they kept to its cap
    (LEASE_RENEWALS lease lengths) unanswered, and but for the first two rules never a retired one."""
    avoid, lease_length = None, dt.timedelta(seconds=LEASE)
    if annotator in held:
        if held[annotator].leased_until > now:
            return held[annotator].pair_id
        cap = held[annotator].shown_at + LEASE_RENEWALS * lease_length
        if held[annotator].leased_until >= cap and now < cap + lease_length:
            avoid = held[annotator].pair_id
    undone = again.pop(annotator, None)
    if undone is not None and annotator not in labellers.get(undone, ()):
        return undone

    def free(p):
        lease = leases.get(p)
        return lease is None or lease.annotator == annotator or lease.leased_until <= now

    def second(p):
        return overlapped(p, overlap) and len(labellers.get(p, ())) == 1 and annotator not in labellers[p]

    for wanted in (second, lambda p: not labellers.get(p), lambda p: annotator not in labellers.get(p, ())):
        for p, _, _ in pairs:
            if p != avoid and p not in retired and wanted(p) and free(p):
                return p
    return None


@pytest.mark.parametrize("overlap", [0.0, 0.3])
@pytest.mark.parametrize("seed", range(5))
def test_the_queue_hands_out_pairs_as_the_rule_says(seed, overlap):
    rng = random.Random(seed)
    queue, pairs, labellers, again, retired = PairQueue(overlap), [], {}, {}, set()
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
            expected = reference_next(pairs, labellers, queue._leases, queue._held, annotator, now, again, overlap,
                                      retired)
            lease = queue.next_pair(annotator, now, lease_seconds=LEASE)
            assert (lease.pair_id if lease else None) == expected, f"step {step}"
        elif roll < 0.52:  # the trainer retires the unlabelled pairs but the 3 newest (Store.retire_waiting)
            waiting = [p for p, _, _ in pairs if not labellers.get(p) and p not in retired]
            old = waiting[:-3]
            retired.update(old)
            queue.retire(old)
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


@pytest.mark.parametrize("share", [0.1, 0.25, 0.5])
def test_overlapped_picks_that_share_of_any_run_of_pair_ids(share):
    for start in (1, 5_000):
        picked = sum(overlapped(pair_id, share) for pair_id in range(start, start + 1_000))
        assert abs(picked - 1_000 * share) <= 20
    assert not any(overlapped(pair_id, 0.0) for pair_id in range(1, 1_000))
    assert all(overlapped(pair_id, 1.0) for pair_id in range(1, 1_000))


def test_with_overlap_two_annotators_answer_that_share_of_the_pairs_twice():
    """Alice and bob label as fast as they can, in turn, 400 pairs: about the overlap's share get
    both answers (each as soon as the other asks next, before fresh pairs), the rest one, until
    no fresh pair is left (then each is given the other's pairs, the last rule)."""
    queue = PairQueue(overlap=0.2)
    queue.add_pairs([(i, 2 * i, 2 * i + 1) for i in range(1, 401)])
    answers: dict[int, list[str]] = {}
    for turn in range(1_000):
        name = ("alice", "bob")[turn % 2]
        lease = queue.next_pair(name, T0, lease_seconds=LEASE)
        if lease.pair_id in answers and not overlapped(lease.pair_id, 0.2):
            assert len(answers) == 400  # the last rule comes only once every pair has an answer
            break
        answers.setdefault(lease.pair_id, []).append(name)
        if answers[lease.pair_id] == [name, name]:
            raise AssertionError(f"{name} got pair {lease.pair_id} twice")
        queue.add_labels([(lease.pair_id, name)])
    twice = {p for p, names in answers.items() if len(names) == 2}
    assert twice == {p for p in range(1, 401) if overlapped(p, 0.2)}  # every overlapped pair, no other
    assert 60 <= len(twice) <= 100
    assert len(answers) == 400 and sum(map(len, answers.values())) == 400 + len(twice)
    assert PairQueue(overlap=0.0).overlap == 0.0
    with pytest.raises(ValueError, match="share in"):
        PairQueue(overlap=1.5)


def test_retired_pairs_cost_names_that_labelled_nothing_no_state():
    queue = PairQueue()
    queue.add_pairs([(i, 2 * i, 2 * i + 1) for i in range(1, 51)])
    queue.retire(range(1, 41))  # the trainer kept the 10 newest
    queue.add_labels([(45, "alice")])
    assert queue._retired_upto == 40
    for i in range(1_000):
        lease = queue.next_pair(f"visitor-{i}", T0, lease_seconds=LEASE)
        assert lease is None or lease.pair_id > 40
        if lease is not None:
            queue.add_labels([(lease.pair_id, f"visitor-{i}")])
    assert set(queue._labelled_from) <= {f"visitor-{i}" for i in range(1_000)}
    assert len(queue._labelled_from) <= 10  # only names whose own labels were skipped over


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


def test_a_lease_renews_to_its_cap_and_then_rests_from_the_one_who_kept_it():
    """Polling ``/next`` renews a lease only up to LEASE_RENEWALS lease lengths after the first
    showing; then the pair goes to someone else, and its keeper gets another pair (or none) until
    it has rested one lease length."""
    queue = PairQueue()
    queue.add_pairs([(1, 10, 11), (2, 12, 13)])
    second = dt.timedelta(seconds=1)
    ends = []
    for t in range(0, int(LEASE_RENEWALS * LEASE), 5):  # a client that never answers, polling every 5 s
        lease = queue.next_pair("hoarder", T0 + t * second, lease_seconds=LEASE)
        assert lease.pair_id == 1 and lease.shown_at == T0
        ends.append(lease.leased_until)
    assert max(ends) == T0 + LEASE_RENEWALS * LEASE * second  # never past the cap
    capped = T0 + (LEASE_RENEWALS * LEASE + 1) * second
    assert queue.next_pair("alice", capped, lease_seconds=LEASE).pair_id == 1  # free for others now
    assert queue.next_pair("hoarder", capped, lease_seconds=LEASE).pair_id == 2  # and not the keeper's
    queue.add_labels([(2, "hoarder")])
    queue.add_labels([(1, "alice")])
    queue.add_pairs([(3, 14, 15)])
    fresh = queue.next_pair("bob", capped, lease_seconds=LEASE)
    assert fresh.pair_id == 3 and fresh.leased_until == capped + LEASE * second


def test_the_keeper_gets_nothing_while_its_capped_pair_rests_then_gets_it_back():
    queue = PairQueue()
    queue.add_pairs([(1, 10, 11)])
    second = dt.timedelta(seconds=1)
    for t in range(0, int(LEASE_RENEWALS * LEASE), 5):
        queue.next_pair("hoarder", T0 + t * second, lease_seconds=LEASE)
    cap = T0 + LEASE_RENEWALS * LEASE * second
    assert queue.next_pair("hoarder", cap, lease_seconds=LEASE) is None
    assert queue.next_pair("hoarder", cap + (LEASE - 1) * second, lease_seconds=LEASE) is None
    again = queue.next_pair("hoarder", cap + LEASE * second, lease_seconds=LEASE)
    assert again.pair_id == 1 and again.shown_at == cap + LEASE * second  # a fresh showing


def test_names_that_got_nothing_leave_no_state_and_old_showings_are_dropped():
    import sys

    queue = PairQueue()
    queue.add_pairs([(1, 10, 11)])
    queue.add_labels([(1, "alice")])
    queue.next_pair("bob", T0, lease_seconds=LEASE)  # bob holds the only pair alice did not... label
    state = [queue._labelled_from, queue._held, queue._leases, queue._shown, queue._again]
    before = [len(part) for part in state]
    for i in range(100_000):  # nothing left for them: 204s
        assert queue.next_pair(f"visitor-{i}", T0 + dt.timedelta(microseconds=i), lease_seconds=LEASE) is None
    assert [len(part) for part in state] == before
    assert sys.getsizeof(queue._labelled_from) < 1_000
    later = T0 + dt.timedelta(seconds=SHOWN_SECONDS + LEASE + 1)
    queue.next_pair("carol", later, lease_seconds=LEASE)  # a hand-out sweeps what no hand-out needs
    assert queue.shown_at(1, "bob") is None and "bob" not in queue._held
    assert [lease.annotator for lease in queue._leases.values()] == ["carol"]
    assert queue.next_pair("bob", later, lease_seconds=LEASE) is None  # carol holds it now
