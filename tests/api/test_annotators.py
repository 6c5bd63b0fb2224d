"""GET /api/annotators (admin token): per-annotator quality; /api/stats' inter-annotator agreement."""

import numpy as np
import pytest

from app.labeller import label_pairs
from app.quality import krippendorff_alpha
from trainer.teacher import ScriptedTeacher, TeacherConfig

ANNOTATORS = "/api/annotators"
# (left, right) task returns: left better twice, right better twice, and a 3 mm difference the
# default teacher calls equal
RETURNS = [(0.30, 0.10), (0.05, -0.20), (0.00, 0.25), (-0.10, 0.40), (0.100, 0.103)]


@pytest.fixture
def admin(settings):
    return {"Authorization": f"Bearer {settings.admin_token}"}


@pytest.fixture
def pairs(store, make_segment):
    """The pairs of RETURNS, each segment's progress in one step; returns their pair ids."""
    segments = []
    for left, right in RETURNS:
        for value in (left, right):
            segment = make_segment(steps=1)
            segment.step_rewards = np.array([value], dtype=np.float32)
            segments.append(segment)
    ids = store.add_segments(segments)
    return store.add_pairs([(ids[2 * i], ids[2 * i + 1]) for i in range(len(RETURNS))])


def rows(client, admin):
    response = client.get(ANNOTATORS, headers=admin)
    assert response.status_code == 200, response.text
    return {row["annotator"]: row for row in response.json()}


def test_annotators_needs_the_admin_token(client, pairs, store):
    store.add_label(pairs[0], "alice", "left")
    for headers in ({}, {"Authorization": "Bearer wrong"}):
        response = client.get(ANNOTATORS, headers=headers)
        assert response.status_code == 401
        assert "admin token" in response.json()["detail"]
        assert "alice" not in response.text


def test_teacher_agreement_of_an_always_right_and_an_always_wrong_scripted_labeller(client, pairs, admin):
    right = ScriptedTeacher(TeacherConfig(), seed=0)
    wrong = ScriptedTeacher(TeacherConfig(epsilon=1.0), seed=0)  # flips every strict answer
    assert label_pairs(client, "right", right, max_labels=None, idle_timeout=0) == len(RETURNS)
    assert label_pairs(client, "wrong", wrong, max_labels=None, idle_timeout=0) == len(RETURNS)
    table = rows(client, admin)
    assert table["right"]["teacher_agreement"] == 1.0
    assert table["wrong"]["teacher_agreement"] == 0.0
    for name in ("right", "wrong"):
        assert (table[name]["labels"], table[name]["strict_labels"]) == (5, 4)  # the 3 mm pair is "equal" to both
        assert table[name]["peer_agreement"] == pytest.approx(1 / 5)  # they agree on the equal pair only
    # two coders, units (L,R), (L,R), (R,L), (R,L), (E,E): D_o = 8/10, D_e = (2·4·4 + 2·4·2 + 2·4·2)/(10·9),
    # α = 1 − D_o/D_e = −0.125
    stats = client.get("/api/stats").json()
    assert stats["pairs_answered_twice"] == 5
    assert stats["agreement_alpha"] == pytest.approx(-0.125)


def test_a_strict_answer_where_the_teacher_says_equal_does_not_agree(client, pairs, store, admin):
    store.add_label(pairs[4], "carol", "left")  # 3 mm: the teacher answers equal
    store.add_label(pairs[0], "carol", "left")  # right
    store.add_label(pairs[1], "carol", "equal")  # not strict: not judged
    store.add_label(pairs[2], "carol", "skip")
    row = rows(client, admin)["carol"]
    assert (row["labels"], row["strict_labels"], row["teacher_agreement"]) == (4, 2, 0.5)
    assert row["peer_agreement"] is None  # nobody else answered those pairs


def test_pace_last_answer_and_undo(client, pairs, clock, admin):
    answered = []
    for seconds, preference in ((3, "left"), (10, "left"), (5, "right")):
        lease = client.get("/api/pairs/next", params={"annotator": "dana"}).json()
        clock.advance(seconds)
        response = client.post("/api/labels", json={"pair_id": lease["pair_id"], "annotator": "dana",
                                                    "preference": preference})
        assert response.status_code == 201, response.text
        answered.append(response.json())
    row = rows(client, admin)["dana"]
    assert row["median_seconds_per_label"] == 5.0
    assert row["last_label_at"] == "2026-01-01T12:00:18Z"
    assert (row["labels"], row["teacher_agreement"]) == (3, 1.0)  # pairs 0, 1 left; pair 2 right
    undo = client.delete(f"/api/labels/{answered[-1]['label_id']}", params={"annotator": "dana"})
    assert undo.status_code == 204
    row = rows(client, admin)["dana"]
    assert (row["labels"], row["strict_labels"], row["median_seconds_per_label"]) == (2, 2, 6.5)
    assert row["last_label_at"] == "2026-01-01T12:00:13Z"


def test_agreement_needs_two_answers_on_a_pair(client, pairs, store, admin):
    assert client.get(ANNOTATORS, headers=admin).json() == []
    store.add_label(pairs[0], "erin", "left")
    store.add_label(pairs[1], "frank", "right")
    store.add_label(pairs[2], "erin", "right")
    store.add_label(pairs[2], "frank", "skip")  # a skip is no answer to agree with
    stats = client.get("/api/stats").json()
    assert (stats["pairs_answered_twice"], stats["agreement_alpha"]) == (0, None)
    store.add_label(pairs[0], "frank", "left")
    stats = client.get("/api/stats").json()
    assert (stats["pairs_answered_twice"], stats["agreement_alpha"]) == (1, None)  # one value only: α undefined
    table = rows(client, admin)
    assert list(table) == ["frank", "erin"]  # most labels first: frank 3 (a skip counts), erin 2
    assert table["frank"]["peer_agreement"] == table["erin"]["peer_agreement"] == 1.0


def test_krippendorff_alpha_is_one_for_perfect_agreement_and_skips_missing_values():
    answers = [(1, "a", "left"), (1, "b", "left"), (2, "a", "right"), (2, "b", "right"), (3, "a", "equal"),
               (3, "c", "equal"), (4, "c", "skip")]
    assert krippendorff_alpha(answers) == pytest.approx(1.0)
    assert krippendorff_alpha([(1, "a", "left"), (2, "a", "right")]) is None  # one coder
    assert krippendorff_alpha([]) is None


def test_with_overlap_the_next_annotator_gets_the_pair_another_answered_first(settings, clock, pairs, admin):
    import dataclasses

    from fastapi.testclient import TestClient

    from app.main import create_app

    app = create_app(dataclasses.replace(settings, overlap=1.0), clock=clock)  # every pair wanted twice
    with TestClient(app, base_url="http://127.0.0.1") as client:
        first = client.get("/api/pairs/next", params={"annotator": "alice"}).json()["pair_id"]
        assert client.post("/api/labels", json={"pair_id": first, "annotator": "alice",
                                                "preference": "left"}).status_code == 201
        assert client.get("/api/pairs/next", params={"annotator": "bob"}).json()["pair_id"] == first
        assert client.get("/api/pairs/next", params={"annotator": "alice"}).json()["pair_id"] == pairs[1]
        assert client.post("/api/labels", json={"pair_id": first, "annotator": "bob",
                                                "preference": "left"}).status_code == 201
        assert rows(client, admin)["bob"]["peer_agreement"] == 1.0
        assert client.get("/api/stats").json()["pairs_answered_twice"] == 1
    assert app.state.internal_errors == 0


def test_timeline_buckets_rates_and_the_budget_eta():
    import datetime as dt

    from app.quality import timeline

    t0 = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)
    at = lambda seconds: t0 + dt.timedelta(seconds=seconds)  # noqa: E731
    pairs, labels = [at(0), at(30), at(90)], [at(70), at(100)]
    line = timeline(pairs, labels, at(150), bucket_seconds=60, label_budget=10)
    assert [(b["start"], b["pairs"], b["labels"]) for b in line["buckets"]] == [
        (at(0), 2, 0), (at(60), 1, 2), (at(120), 0, 0)]
    assert (line["labels_per_minute"], line["pairs_per_minute"]) == (pytest.approx(0.2), pytest.approx(0.3))
    assert (line["labels_left"], line["eta_minutes"]) == (8, pytest.approx(40.0))
    assert timeline(pairs, labels, at(150), label_budget=2)["eta_minutes"] == 0.0
    assert timeline(pairs, labels, at(150))["label_budget"] is None
    assert timeline(pairs, labels, at(10_000), label_budget=10)["eta_minutes"] is None  # no label for 10 minutes
    long = timeline(pairs, labels, at(86_400), bucket_seconds=60)
    assert len(long["buckets"]) <= 501 and long["bucket_seconds"] == pytest.approx(86_400 / 500)
    assert sum(b["pairs"] for b in long["buckets"]) == 3 and sum(b["labels"] for b in long["buckets"]) == 2
    assert timeline([], [], at(0))["buckets"] == [{"start": at(0), "pairs": 0, "labels": 0}]


def test_timeline_endpoint_reads_the_store_and_the_trainers_budget(client, pairs, store, clock, settings, admin):
    from db.models import utcnow
    from trainer.status import write_status

    clock.now = utcnow()  # the pairs were stored at the real time
    store.add_label(pairs[0], "alice", "left", answered_at=clock.now)
    assert client.get("/api/annotators/timeline").status_code == 401
    line = client.get("/api/annotators/timeline", headers=admin).json()
    assert (line["pairs"], line["labels"], line["label_budget"], line["eta_minutes"]) == (5, 1, None, None)
    write_status(settings.run_dir, label_budget=3)
    line = client.get("/api/annotators/timeline", headers=admin, params={"bucket_seconds": 5}).json()
    assert (line["label_budget"], line["labels_left"]) == (3, 2)
    assert line["eta_minutes"] == pytest.approx(2 / 0.1)  # one label in the last 10 minutes
    assert sum(b["pairs"] for b in line["buckets"]) == 5
    bad = client.get("/api/annotators/timeline", headers=admin, params={"bucket_seconds": 0})
    assert bad.status_code == 422 and "bucket_seconds" in bad.text
