"""The store round-trips segments, pairs and labels through a real SQLite file."""

import signal
import sqlite3
import subprocess
import sys
import threading
from contextlib import closing
from pathlib import Path

import numpy as np
import pytest

from conftest import build_segment
from db import DuplicateLabelError, Segment, Store, UnknownPairError

ROOT = Path(__file__).resolve().parent.parent


def test_segments_pairs_and_labels_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    store = Store.for_run(tmp_path)
    segments = [build_segment(rng) for _ in range(4)]
    ids = store.add_segments(segments)
    assert ids == [s.id for s in segments] and len(set(ids)) == 4
    loaded = store.segment(ids[2])
    for name in Segment._ARRAYS:
        np.testing.assert_array_equal(getattr(loaded, name), getattr(segments[2], name))
    assert loaded.task_return == pytest.approx(segments[2].task_return)
    assert store.segment(9999) is None

    pair_ids = store.add_pairs([(ids[0], ids[1]), (ids[2], ids[3])])
    assert store.pair(pair_ids[1]) == (ids[2], ids[3])
    first = store.add_label(pair_ids[0], "ann", "left")
    store.add_label(pair_ids[1], "ann", "equal")
    store.add_label(pair_ids[1], "bob", "skip")
    labels = store.label_records(0)
    assert [(l.pair_id, l.annotator, l.p_left) for l in labels] == [
        (pair_ids[0], "ann", 1.0), (pair_ids[1], "ann", 0.5), (pair_ids[1], "bob", None)
    ]
    assert labels[0].segment_1_id == ids[0] and labels[0].segment_2_id == ids[1]
    assert [l.id for l in store.label_records(first)] == [labels[1].id, labels[2].id]
    assert store.counts() == {"segments": 4, "pairs": 2, "labels": 3}
    store.close()

    # a second process opening the same file sees everything (and the file is in WAL mode)
    connection = sqlite3.connect(tmp_path / "dipper.db")
    assert connection.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert connection.execute("SELECT COUNT(*) FROM labels").fetchone()[0] == 3


def test_bad_labels_change_nothing(tmp_path):
    rng = np.random.default_rng(1)
    store = Store.for_run(tmp_path)
    a, b = store.add_segments([build_segment(rng), build_segment(rng)])
    (pair,) = store.add_pairs([(a, b)])
    store.add_label(pair, "ann", "right")
    with pytest.raises(DuplicateLabelError):
        store.add_label(pair, "ann", "left")
    with pytest.raises(UnknownPairError):
        store.add_label(pair + 100, "ann", "left")
    with pytest.raises(ValueError, match="unknown preference"):
        store.add_label(pair, "bob", "better")
    labels = store.label_records(0)
    assert len(labels) == 1 and labels[0].preference == "right" and labels[0].p_left == 0.0


def test_labels_from_many_threads_are_one_row_each_and_share_commits(tmp_path):
    """Each label is in the file once answered, and of threads answering for the same annotator and
    pair at once, one is stored and the others are refused."""
    rng = np.random.default_rng(2)
    store = Store.for_run(tmp_path)
    segment_ids = store.add_segments([build_segment(rng) for _ in range(8)])
    pair_ids = store.add_pairs([(segment_ids[i], segment_ids[i + 4]) for i in range(4)])
    threads_per_annotator, annotators = 4, [f"annotator-{i}" for i in range(4)]
    barrier = threading.Barrier(threads_per_annotator * len(annotators))
    outcomes: dict[tuple[int, str], list] = {(p, a): [] for p in pair_ids for a in annotators}

    def answer(annotator: str) -> None:
        barrier.wait()
        for pair_id in pair_ids:
            try:
                outcomes[pair_id, annotator].append(store.add_label(pair_id, annotator, "left"))
            except DuplicateLabelError:
                outcomes[pair_id, annotator].append("refused")

    threads = [threading.Thread(target=answer, args=(name,)) for name in annotators * threads_per_annotator]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    answered = [next(v for v in values if v != "refused") for values in outcomes.values()]
    assert all(values.count("refused") == threads_per_annotator - 1 for values in outcomes.values())
    with closing(sqlite3.connect(tmp_path / "dipper.db")) as connection:  # read while the store is open
        stored = connection.execute("SELECT id, pair_id, annotator FROM labels ORDER BY id").fetchall()
    assert sorted(answered) == [row[0] for row in stored]
    assert len({(pair_id, annotator) for _, pair_id, annotator in stored}) == len(stored) == len(outcomes)
    store.close()


def test_labels_given_together_share_a_commit(tmp_path):
    rng = np.random.default_rng(6)
    store = Store.for_run(tmp_path)
    a, b = store.add_segments([build_segment(rng), build_segment(rng)])
    (pair,) = store.add_pairs([(a, b)])
    futures = [store.submit_label(pair, f"annotator-{i}", "left") for i in range(50)]
    label_ids = [future.result() for future in futures]
    with closing(sqlite3.connect(tmp_path / "dipper.db")) as connection:
        assert sorted(label_ids) == [row[0] for row in connection.execute("SELECT id FROM labels ORDER BY id")]
    assert store._writer.commits < len(label_ids)  # one fsync for many labels
    store.close()


def test_a_bad_label_in_a_batch_fails_alone(tmp_path):
    rng = np.random.default_rng(3)
    store = Store.for_run(tmp_path)
    a, b = store.add_segments([build_segment(rng), build_segment(rng)])
    (pair,) = store.add_pairs([(a, b)])
    futures = [store.submit_label(pair, "ann", "left"), store.submit_label(pair + 1, "ann", "left"),
               store.submit_label(pair, "ann", "right"), store.submit_label(pair, "bob", "equal")]
    assert isinstance(futures[0].result(), int) and isinstance(futures[3].result(), int)
    with pytest.raises(UnknownPairError):
        futures[1].result()
    with pytest.raises(DuplicateLabelError):
        futures[2].result()
    assert [(l.annotator, l.preference) for l in store.label_records()] == [("ann", "left"), ("bob", "equal")]
    store.close()


LABEL_UNTIL_KILLED = """
import sys, threading
from db import Store
store = Store.for_run(sys.argv[1])
pairs = [int(p) for p in sys.argv[2].split(",")]
lock = threading.Lock()

def label(worker):
    for pair in pairs:
        label_id = store.add_label(pair, f"annotator-{worker}", "left")
        with lock:
            print(label_id, flush=True)

threads = [threading.Thread(target=label, args=(i,)) for i in range(8)]
for thread in threads:
    thread.start()
for thread in threads:
    thread.join()
"""


def test_an_answered_label_survives_kill_9(tmp_path):
    """Every label id the writer gave back before the process was killed is in the file."""
    rng = np.random.default_rng(4)
    store = Store.for_run(tmp_path)
    segment_ids = store.add_segments([build_segment(rng) for _ in range(2)])
    pair_ids = store.add_pairs([(segment_ids[0], segment_ids[1])] * 2000)
    store.close()
    process = subprocess.Popen([sys.executable, "-c", LABEL_UNTIL_KILLED, str(tmp_path), ",".join(map(str, pair_ids))],
                               cwd=ROOT, stdout=subprocess.PIPE, text=True)
    answered = [int(process.stdout.readline()) for _ in range(300)]
    process.send_signal(signal.SIGKILL)
    answered += [int(line) for line in process.stdout.read().split()]  # printed before the kill
    process.wait(10)
    with closing(sqlite3.connect(tmp_path / "dipper.db")) as connection:
        stored = {row[0] for row in connection.execute("SELECT id FROM labels")}
    assert set(answered) <= stored and len(stored) < 8 * len(pair_ids)  # killed mid-way, nothing answered lost


def test_next_pair_finds_pairs_another_process_stored(tmp_path, clock):
    rng = np.random.default_rng(5)
    server, trainer = Store.for_run(tmp_path), Store.for_run(tmp_path)
    a, b = trainer.add_segments([build_segment(rng), build_segment(rng)])
    (first,) = trainer.add_pairs([(a, b)])
    assert server.next_pair("alice", now=clock.now).pair_id == first
    (second,) = trainer.add_pairs([(b, a)])  # at once: every pair the server knew is leased, so it reads again
    assert server.next_pair("bob", now=clock.now).pair_id == second
    server.close()
    trainer.close()
