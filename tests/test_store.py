"""The store round-trips segments, pairs and labels through a real SQLite file."""

import datetime as dt
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from contextlib import closing
from pathlib import Path

import numpy as np
import pytest

from conftest import build_segment
import db.store as store_module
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


def test_retired_pairs_go_to_nobody_new_and_stay_in_the_store(tmp_path, clock):
    """The trainer keeps the 2 newest waiting pairs; the server stops handing the older ones out
    (but its holder may still answer one), and every row stays."""
    rng = np.random.default_rng(6)
    server, trainer = Store.for_run(tmp_path), Store.for_run(tmp_path)
    ids = trainer.add_segments([build_segment(rng) for _ in range(10)])
    pair_ids = trainer.add_pairs([(ids[2 * i], ids[2 * i + 1]) for i in range(5)])
    trainer.add_label(pair_ids[0], "alice", "left")  # labelled: never retired
    held = server.next_pair("bob", now=clock.now)
    assert held.pair_id == pair_ids[1]
    assert trainer.retire_waiting(keep=2) == 2  # pairs 2 and 3 of 5; 4 and 5 wait
    assert trainer.retire_waiting(keep=2) == 0
    assert server.queue_counts(clock.now)["pairs_ready"] == 2 and server.queue_counts()["pairs_retired"] == 2
    from app.clip_worker import ready_segment_ids

    assert ready_segment_ids(server, 10) == ids[6:]  # clips rendered ahead for the waiting pairs only
    undone = trainer.add_label(pair_ids[4], "zoe", "left", answered_at=clock.now)
    assert ready_segment_ids(server, 10) == ids[6:8]
    trainer.retract_label(undone, "zoe", now=clock.now)
    assert ready_segment_ids(server, 10) == ids[6:]  # an undone answer leaves the pair waiting
    clock.advance(0.1)
    time.sleep(0.06)  # past READ_EVERY_SECONDS: the server reads the retirements
    assert server.next_pair("carol", now=clock.now).pair_id == pair_ids[3]
    assert server.next_pair("bob", now=clock.now).pair_id == pair_ids[1]  # bob's lease holds; he may answer it
    server.add_label(pair_ids[1], "bob", "right")
    assert server.next_pair("bob", now=clock.now).pair_id == pair_ids[4]
    # the last rule (pairs others labelled) gives pair 1 of 5, never the retired pair bob answered
    assert server.next_pair("dave", now=clock.now).pair_id == pair_ids[0]
    assert server.next_pair("erin", now=clock.now) is None  # the rest is retired or leased
    with closing(sqlite3.connect(tmp_path / "dipper.db")) as connection:
        rows = connection.execute("SELECT id, retired_at IS NOT NULL FROM pairs ORDER BY id").fetchall()
    assert rows == [(pair_ids[0], 0), (pair_ids[1], 1), (pair_ids[2], 1), (pair_ids[3], 0), (pair_ids[4], 0)]
    assert [r.pair_id for r in trainer.label_records()] == [pair_ids[0], pair_ids[1]]
    server.close()
    trainer.close()


def test_retirements_at_one_instant_are_each_read_once(tmp_path, clock):
    """Two retirements stamped with the same clock reading (a clock that stands still) get strictly
    later instants, so the server reads each retired pair once: none missed, none fetched again on
    later reads (re-reading a large retirement on every read made each `next` cost its size)."""
    rng = np.random.default_rng(7)
    server, trainer = Store.for_run(tmp_path), Store.for_run(tmp_path)
    ids = trainer.add_segments([build_segment(rng) for _ in range(12)])
    pair_ids = trainer.add_pairs([(ids[2 * i], ids[2 * i + 1]) for i in range(4)])
    assert server.next_pair("alice", now=clock.now).pair_id == pair_ids[0]  # the server knows the 4 pairs
    stood_still = clock.now
    assert trainer.retire_waiting(keep=2, now=stood_still) == 2  # pairs 1 and 2 of 4
    clock.advance(0.1)
    time.sleep(0.06)  # past READ_EVERY_SECONDS: the server reads the first retirement
    assert server.next_pair("bob", now=clock.now).pair_id == pair_ids[2]
    later = trainer.add_pairs([(ids[8], ids[9]), (ids[10], ids[11])])
    assert trainer.retire_waiting(keep=1, now=stood_still) == 3  # pairs 3 (bob's), 4 and 5 of 6, at the same reading
    with closing(sqlite3.connect(tmp_path / "dipper.db")) as connection:
        stamps = [row[0] for row in connection.execute(
            "SELECT retired_at FROM pairs WHERE retired_at IS NOT NULL ORDER BY retired_at, id")]
    assert len(stamps) == 5 and stamps[0] == stamps[1] < stamps[2] == stamps[3] == stamps[4]  # one instant each, increasing
    time.sleep(0.06)
    # the newest pair waits for carol; bob may still answer his
    assert server.next_pair("carol", now=clock.now).pair_id == later[1]
    assert server.next_pair("dave", now=clock.now) is None
    assert server.next_pair("bob", now=clock.now).pair_id == pair_ids[2]
    with server.engine.connect() as connection:  # what a later read would fetch of the retirements: nothing
        assert connection.execute(store_module._RETIRED_SINCE, {"since": server._retired_since}).all() == []
    server.close()
    trainer.close()


OLD_SCHEMA = """
CREATE TABLE segments (id INTEGER NOT NULL, env VARCHAR(32) NOT NULL, episode INTEGER NOT NULL,
    start_step INTEGER NOT NULL, num_steps INTEGER NOT NULL, task_return FLOAT NOT NULL, payload BLOB NOT NULL,
    created_at DATETIME NOT NULL, PRIMARY KEY (id));
CREATE TABLE pairs (id INTEGER NOT NULL, segment_1_id INTEGER NOT NULL, segment_2_id INTEGER NOT NULL,
    created_at DATETIME NOT NULL, PRIMARY KEY (id), FOREIGN KEY(segment_1_id) REFERENCES segments (id),
    FOREIGN KEY(segment_2_id) REFERENCES segments (id));
CREATE TABLE labels (id INTEGER NOT NULL, pair_id INTEGER NOT NULL, annotator VARCHAR(128) NOT NULL,
    preference VARCHAR(8) NOT NULL, p_left FLOAT, shown_at DATETIME, answered_at DATETIME NOT NULL, PRIMARY KEY (id),
    CONSTRAINT one_label_per_annotator UNIQUE (pair_id, annotator),
    CONSTRAINT known_preference CHECK (preference IN ('left', 'right', 'equal', 'skip')),
    FOREIGN KEY(pair_id) REFERENCES pairs (id));
CREATE INDEX ix_labels_pair_id ON labels (pair_id);
"""
"""The store's tables as the code before undo made them (SQLAlchemy's DDL of that commit)."""


def test_a_store_made_before_undo_is_upgraded_in_place(tmp_path):
    """Its labels keep their ids and values; the table then allows undo and a second answer."""
    rng = np.random.default_rng(7)
    segment = build_segment(rng)
    with closing(sqlite3.connect(tmp_path / "dipper.db")) as connection, connection:
        connection.executescript(OLD_SCHEMA)
        for segment_id in (1, 2):
            connection.execute("INSERT INTO segments VALUES (?, 'maze', 0, 0, 3, 0.5, ?, '2026-01-01 11:00:00')",
                               (segment_id, segment.arrays_to_bytes()))
        connection.execute("INSERT INTO pairs VALUES (1, 1, 2, '2026-01-01 11:00:00')")
        connection.execute("INSERT INTO labels VALUES (4, 1, 'ann', 'left', 1.0, '2026-01-01 11:59:00.000000', "
                           "'2026-01-01 12:00:00.000000')")
        connection.execute("INSERT INTO labels VALUES (9, 1, 'bob', 'skip', NULL, NULL, '2026-01-01 12:00:05.000000')")
    stores = [Store.for_run(tmp_path), Store.for_run(tmp_path)]  # the trainer and the server open it at once
    store = stores[0]
    records = store.label_records()
    assert [(r.id, r.annotator, r.preference, r.p_left, r.shown_at and r.shown_at.isoformat(), r.retracted_at)
            for r in records] == [(4, "ann", "left", 1.0, "2026-01-01T11:59:00+00:00", None),
                                  (9, "bob", "skip", None, None, None)]
    with closing(sqlite3.connect(tmp_path / "dipper.db")) as connection:
        tables = {row[0] for row in connection.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        indexes = {row[0] for row in connection.execute("SELECT name FROM sqlite_master WHERE type = 'index'")}
        columns = [row[1] for row in connection.execute("PRAGMA table_info(labels)")]
        pair_rows = connection.execute("SELECT * FROM pairs").fetchall()
    # the old copy is gone; demand and annotators: new, empty; alembic_version: the schema's revision now
    assert tables == {"segments", "pairs", "labels", "demand", "annotators", "alembic_version"}
    assert {"ix_labels_pair_id", "one_label_per_annotator", "retracted_labels", "retired_pairs"} <= indexes
    assert columns[-1] == "retracted_at"
    assert pair_rows == [(1, 1, 2, "2026-01-01 11:00:00", None)]  # the pair kept, with an empty retired_at
    with closing(sqlite3.connect(tmp_path / "dipper.db.before-0001.bak")) as backup:  # the store as it was
        assert backup.execute("SELECT id, annotator FROM labels ORDER BY id").fetchall() == [(4, "ann"), (9, "bob")]
        assert "retracted_at" not in [row[1] for row in backup.execute("PRAGMA table_info(labels)")]
    undone = store.retract_label(4, "ann", now=records[0].answered_at)
    assert undone.retracted_at == records[0].answered_at
    again = store.add_label(1, "ann", "right")
    assert again == 10  # ids go on after the old ones
    with pytest.raises(DuplicateLabelError):
        store.add_label(1, "ann", "equal")
    assert [(r.id, r.preference) for r in stores[1].label_records(include_retracted=True)] == [
        (4, "left"), (9, "skip"), (10, "right")]
    assert stores[1].retracted_label_ids() == {4}
    for each in stores:
        each.close()
    reopened = Store.for_run(tmp_path)  # a store the current code made opens as it is
    assert [r.id for r in reopened.label_records()] == [9, 10]
    reopened.close()


def schema_differences(url: str) -> list:
    """What Alembic's autogenerate would change to make the store at ``url`` match ``db/models.py``."""
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext
    from sqlalchemy import create_engine

    from db.models import Base

    engine = create_engine(url)
    try:
        with engine.connect() as connection:
            return compare_metadata(MigrationContext.configure(connection), Base.metadata)
    finally:
        engine.dispose()


def test_every_revision_ends_at_the_models_schema_and_a_new_file_is_private(tmp_path):
    """A store upgraded from the first revision and a new one both have exactly the models' tables,
    columns, indexes and constraints, and are stamped with the newest revision."""
    from db.migrate import head_revision

    old, new = tmp_path / "old", tmp_path / "new"
    old.mkdir()
    with closing(sqlite3.connect(old / "dipper.db")) as connection, connection:
        connection.executescript(OLD_SCHEMA)
    for folder in (old, new):
        Store.for_run(folder).close()
        url = f"sqlite:///{folder / 'dipper.db'}"
        assert schema_differences(url) == []
        with closing(sqlite3.connect(folder / "dipper.db")) as connection:
            assert connection.execute("SELECT version_num FROM alembic_version").fetchall() == [(head_revision(),)]
    assert (new / "dipper.db").stat().st_mode & 0o777 == 0o600
    assert not list(new.glob("*.bak"))  # nothing to back up in a new store


def test_a_store_from_a_newer_dipper_is_refused_and_left_as_it_is(tmp_path):
    from db import StoreSchemaError

    Store.for_run(tmp_path).close()
    with closing(sqlite3.connect(tmp_path / "dipper.db")) as connection, connection:
        connection.execute("UPDATE alembic_version SET version_num = '9999'")
    before = (tmp_path / "dipper.db").read_bytes()
    with pytest.raises(StoreSchemaError, match="made by a newer dipper"):
        Store.for_run(tmp_path)
    assert (tmp_path / "dipper.db").read_bytes() == before
    result = subprocess.run([sys.executable, "-m", "app.cli", "export", "--run-dir", str(tmp_path)],
                            capture_output=True, text=True, timeout=120, cwd=Path(__file__).resolve().parent.parent)
    assert result.returncode == 2 and "newer than this dipper knows" in result.stderr and "Traceback" not in result.stderr


def test_retract_label_refuses_and_changes_nothing(tmp_path):
    from db import AlreadyRetractedError, NotYourLabelError, UndoTooLateError, UnknownLabelError

    rng = np.random.default_rng(8)
    store = Store.for_run(tmp_path)
    a, b = store.add_segments([build_segment(rng), build_segment(rng)])
    (pair,) = store.add_pairs([(a, b)])
    label_id = store.add_label(pair, "ann", "left")
    (record,) = store.label_records()
    with pytest.raises(UnknownLabelError):
        store.retract_label(label_id + 1, "ann")
    with pytest.raises(NotYourLabelError):
        store.retract_label(label_id, "bob")
    late = record.answered_at + dt.timedelta(seconds=61)
    with pytest.raises(UndoTooLateError) as too_late:
        store.retract_label(label_id, "ann", now=late, within_seconds=60)
    assert too_late.value.label == record
    assert store.label_records() == [record] and store.retracted_label_ids() == set()
    store.retract_label(label_id, "ann", now=record.answered_at, within_seconds=60)
    with pytest.raises(AlreadyRetractedError):
        store.retract_label(label_id, "ann", now=record.answered_at, within_seconds=60)
    assert store.counts()["labels"] == 0 and store.retracted_label_ids() == {label_id}
    store.close()


def test_processes_opening_one_new_store_at_once_all_succeed(tmp_path):
    """`dipper serve`'s trainer child and server make the same new store at the same moment: none of
    several processes started together fails with SQLite's "table ... already exists"."""
    import time

    code = ("import sys, time; from db import Store; t = float(sys.argv[2]); time.sleep(max(0, t - time.time()));"
            "Store.for_run(sys.argv[1]).close()")
    for round_ in range(3):
        run_dir = tmp_path / f"run{round_}"
        run_dir.mkdir()
        start = time.time() + 4  # all import first, then open together
        procs = [subprocess.Popen([sys.executable, "-c", code, str(run_dir), str(start)], stderr=subprocess.PIPE,
                                  text=True) for _ in range(6)]
        errors = [p.communicate(timeout=120)[1] for p in procs]
        assert [p.returncode for p in procs] == [0] * 6, "\n".join(errors)
