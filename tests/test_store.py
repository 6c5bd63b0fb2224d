"""The store round-trips segments, pairs and labels through a real SQLite file."""

import sqlite3

import numpy as np
import pytest

from conftest import build_segment
from db import DuplicateLabelError, Segment, Store, UnknownPairError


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
