"""The label writer survives its own failures: faults injected where the writer thread used to die
(its connection, a refusal's lookup, the after-commit hook) fail at most the labels in flight, with
a clear error, and later labels are stored; /api/health says degraded meanwhile."""

import threading

import sqlalchemy.exc

from db import Store
from db.label_writer import RETRY_SECONDS


def pair_in(store: Store, make_segment) -> int:
    segment_ids = store.add_segments([make_segment(), make_segment()])
    (pair_id,) = store.add_pairs([(segment_ids[0], segment_ids[1])])
    return pair_id


def test_a_connection_that_fails_to_open_is_reopened(tmp_path, make_segment, monkeypatch):
    store = Store.for_run(tmp_path)
    pair_id = pair_in(store, make_segment)
    writer = store._writer
    connect, calls = writer._engine.connect, []

    def flaky_connect():  # the writer thread's first connection fails
        if threading.current_thread().name == "dipper-label-writer":
            calls.append(1)
            if len(calls) == 1:
                raise sqlalchemy.exc.OperationalError("connect", {}, Exception("disk I/O error"))
        return connect()

    monkeypatch.setattr(writer._engine, "connect", flaky_connect)
    label_id = store.submit_label(pair_id, "alice", "left").result(timeout=10)  # queued, stored after the retry
    assert [r.id for r in store.label_records()] == [label_id]
    assert writer.failures == 1 and len(calls) == 2
    assert "disk I/O error" in store.writer_health()
    store.close()


def test_an_after_commit_failure_still_acknowledges_the_committed_labels(tmp_path, make_segment, monkeypatch):
    store = Store.for_run(tmp_path)
    pair_id = pair_in(store, make_segment)
    hook, calls = store._writer._on_commit, []

    def failing_once(rows):
        calls.append(rows)
        if len(calls) == 1:
            raise RuntimeError("queue bookkeeping broke")
        hook(rows)

    monkeypatch.setattr(store._writer, "_on_commit", failing_once)
    first = store.add_label(pair_id, "alice", "left")
    second = store.add_label(pair_id, "bob", "right")
    assert sorted(r.id for r in store.label_records()) == sorted([first, second])
    assert store.writer_health() is None  # the labels are stored: nothing to report
    store.close()


def test_a_failed_refusal_lookup_is_a_503_then_labels_flow_again(client, app, store, seed, monkeypatch):
    _, (pair_id, other_pair) = seed(2)
    writer = app.state.store._writer
    assert client.post("/api/labels", json={"pair_id": pair_id, "annotator": "alice", "preference": "left"}).status_code == 201
    assert client.get("/api/health").json() == {"status": "ok"}

    def broken_lookup(connection, row):
        raise sqlalchemy.exc.OperationalError("select", {}, Exception("database disk image is malformed"))

    monkeypatch.setattr(writer, "_refusal", broken_lookup)
    # a second answer by alice hits the unique index, and then the lookup of why fails
    again = client.post("/api/labels", json={"pair_id": pair_id, "annotator": "alice", "preference": "right"})
    assert again.status_code == 503
    assert "not stored" in again.json()["detail"] and "malformed" in again.json()["detail"]
    health = client.get("/api/health")
    assert health.status_code == 503 and health.json()["status"] == "degraded"
    assert "malformed" in health.json()["detail"]
    monkeypatch.undo()
    fresh = client.post("/api/labels", json={"pair_id": other_pair, "annotator": "alice", "preference": "equal"})
    assert fresh.status_code == 201  # the writer reopened its connection and goes on
    assert [(r.pair_id, r.preference) for r in store.label_records()] == [(pair_id, "left"), (other_pair, "equal")]
    assert writer.failures == 1


def test_the_back_off_starts_over_once_labels_were_stored_again(client, app, store, seed, monkeypatch):
    """Three faults, each after labels were stored again: each reopening waits the first back-off,
    not one that grew with the faults of the past."""
    _, pairs = seed(4)
    writer = app.state.store._writer
    refusal = writer._refusal

    def broken_lookup(connection, row):
        raise sqlalchemy.exc.OperationalError("select", {}, Exception("database disk image is malformed"))

    for i, pair_id in enumerate(pairs[:3]):
        assert client.post("/api/labels", json={"pair_id": pair_id, "annotator": "alice", "preference": "left"}).status_code == 201
        monkeypatch.setattr(writer, "_refusal", broken_lookup)
        again = client.post("/api/labels", json={"pair_id": pair_id, "annotator": "alice", "preference": "right"})
        assert again.status_code == 503
        monkeypatch.setattr(writer, "_refusal", refusal)
        assert client.post("/api/labels", json={"pair_id": pairs[3], "annotator": f"bob{i}", "preference": "equal"}).status_code == 201
        assert writer.failures == i + 1 and writer.last_backoff_s == RETRY_SECONDS[0]
    assert len(store.label_records()) == 6
