"""DELETE /api/labels/{label_id}: an annotator undoes their own answer within the undo window.

Real SQLite file, the app's own store and a second connection as the trainer has; the fake clock
moves time. Every refusal is JSON naming the fix and changes nothing in the file.
"""

import json
import sqlite3

import pytest

from conftest import ADMIN_TOKEN

LABELS = "/api/labels"
EXPORT = "/api/labels/export"
ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}


def answer(client, pair_id, annotator="alice", preference="left"):
    response = client.post(LABELS, json={"pair_id": pair_id, "annotator": annotator, "preference": preference})
    assert response.status_code == 201, response.text
    return response.json()["label_id"]


def undo(client, label_id, annotator="alice"):
    return client.delete(f"{LABELS}/{label_id}", params={"annotator": annotator})


def label_table(db_file):
    with sqlite3.connect(db_file) as connection:
        return connection.execute("SELECT id, pair_id, annotator, preference, retracted_at FROM labels ORDER BY id").fetchall()


def export(client, **params):
    response = client.get(EXPORT, headers=ADMIN, params=params)
    assert response.status_code == 200
    return [json.loads(line) for line in response.text.splitlines()]


def test_undo_is_204_and_keeps_the_row_as_the_record(client, seed, clock, tmp_path, store):
    _, (pair_id,) = seed(1)
    client.get("/api/pairs/next", params={"annotator": "alice"})
    label_id = answer(client, pair_id)
    clock.advance(599)
    response = undo(client, label_id)
    assert response.status_code == 204 and response.content == b""
    ((row_id, row_pair, row_annotator, preference, retracted_at),) = label_table(tmp_path / "dipper.db")
    assert (row_id, row_pair, row_annotator, preference) == (label_id, pair_id, "alice", "left")
    assert retracted_at is not None and retracted_at.startswith("2026-01-01 12:09:59")  # the undo's time
    assert store.label_records() == []
    (record,) = store.label_records(include_retracted=True)
    assert record.retracted_at == clock.now
    assert store.retracted_label_ids() == {label_id}


def test_undo_leaves_export_stats_and_the_annotators_count(client, seed, clock):
    _, (first, second) = seed(2)
    kept = answer(client, first, preference="right")
    undone = answer(client, second, preference="equal")
    answer(client, second, annotator="bob", preference="left")
    before = client.get("/api/stats").json()
    assert (before["labels"], before["pairs_ready"]) == (3, 0)
    assert client.get("/api/annotators/stats", params={"annotator": "alice"}).json()["labels"] == 2
    clock.advance(10)
    assert undo(client, undone).status_code == 204

    assert [line["label_id"] for line in export(client)] == [kept, undone + 1]  # bob's label stays
    assert "retracted_at" not in export(client)[0]
    full = export(client, include_retracted="true")
    assert [(line["label_id"], line["retracted_at"]) for line in full] == [
        (kept, None), (undone, "2026-01-01T12:00:10Z"), (undone + 1, None)]
    assert full[1]["preference"] == "equal" and full[1]["annotator"] == "alice"
    stats = client.get("/api/stats").json()
    assert (stats["labels"], stats["pairs_ready"]) == (2, 0)  # bob's answer still labels the second pair
    assert client.get("/api/annotators/stats", params={"annotator": "alice"}).json()["labels"] == 1


def test_an_undone_pair_is_unlabelled_again_when_it_was_the_only_answer(client, seed):
    _, (pair_id,) = seed(1)
    label_id = answer(client, pair_id)
    assert client.get("/api/stats").json()["pairs_ready"] == 0
    assert undo(client, label_id).status_code == 204
    stats = client.get("/api/stats").json()
    assert (stats["labels"], stats["pairs_ready"]) == (0, 1)


def test_the_pair_comes_back_to_its_annotator_who_may_answer_again(client, seed, clock, store):
    _, (first, second) = seed(2)
    assert client.get("/api/pairs/next", params={"annotator": "alice"}).json()["pair_id"] == first
    label_id = answer(client, first, preference="left")
    shown = client.get("/api/pairs/next", params={"annotator": "alice"}).json()
    assert shown["pair_id"] == second  # the page has moved on to the next pair
    clock.advance(4)
    assert undo(client, label_id).status_code == 204
    again = client.get("/api/pairs/next", params={"annotator": "alice"}).json()
    assert again["pair_id"] == first  # the undone pair is shown again, first
    assert again["shown_at"] == "2026-01-01T12:00:04Z"
    # the pair alice was shown meanwhile is free for others at once
    assert client.get("/api/pairs/next", params={"annotator": "bob"}).json()["pair_id"] == second
    clock.advance(3)
    relabel = answer(client, first, preference="right")
    assert relabel != label_id
    (record,) = [r for r in store.label_records() if r.pair_id == first]
    assert (record.id, record.preference, record.p_left) == (relabel, "right", 0.0)
    assert (record.answered_at - record.shown_at).total_seconds() == 3  # timed from the showing again
    # a second answer on top of the new one is still refused
    assert client.post(LABELS, json={"pair_id": first, "annotator": "alice", "preference": "left"}).status_code == 409
    # after the re-answer alice's next pair is not the undone one any more
    assert client.get("/api/pairs/next", params={"annotator": "alice"}).status_code == 204


def test_another_annotators_label_is_403_and_stays(client, seed, tmp_path):
    _, (pair_id,) = seed(1)
    label_id = answer(client, pair_id, annotator="alice")
    before = label_table(tmp_path / "dipper.db")
    response = undo(client, label_id, annotator="mallory")
    assert response.status_code == 403
    detail = response.json()["detail"]
    assert f"label {label_id}" in detail and "another annotator" in detail and "only its annotator" in detail
    assert label_table(tmp_path / "dipper.db") == before
    assert client.get("/api/stats").json()["labels"] == 1


def test_an_unknown_label_is_404(client, seed, tmp_path):
    _, (pair_id,) = seed(1)
    answer(client, pair_id)
    before = label_table(tmp_path / "dipper.db")
    response = undo(client, 999)
    assert response.status_code == 404
    assert "label 999 does not exist" in response.json()["detail"]
    assert "label_id POST /api/labels answered" in response.json()["detail"]
    assert label_table(tmp_path / "dipper.db") == before


def test_undoing_twice_is_404_and_the_first_retraction_stays(client, seed, clock, tmp_path):
    _, (pair_id,) = seed(1)
    label_id = answer(client, pair_id)
    assert undo(client, label_id).status_code == 204
    before = label_table(tmp_path / "dipper.db")
    clock.advance(1)
    response = undo(client, label_id)
    assert response.status_code == 404 and "was undone at 2026-01-01T12:00:00" in response.json()["detail"]
    assert "Answer the pair again" in response.json()["detail"]
    assert label_table(tmp_path / "dipper.db") == before


def test_past_the_window_is_409_and_the_label_stays(client, seed, clock, tmp_path):
    _, (pair_id,) = seed(1)
    label_id = answer(client, pair_id)
    clock.advance(600.5)
    before = label_table(tmp_path / "dipper.db")
    response = undo(client, label_id)
    assert response.status_code == 409
    detail = response.json()["detail"]
    assert "undo window of 600 s" in detail and "--undo-seconds" in detail
    assert label_table(tmp_path / "dipper.db") == before
    assert client.get("/api/stats").json()["labels"] == 1


@pytest.mark.parametrize("undo_seconds, wait, code, words", [
    (30, 29, 204, None), (30, 30.5, 409, "undo window of 30 s"), (0, 0, 409, "undo is off on this server")])
def test_the_window_is_the_settings(tmp_path, clock, seed, undo_seconds, wait, code, words):
    import dataclasses

    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.settings import Settings

    settings = Settings.for_run(tmp_path, admin_token=ADMIN_TOKEN, render_clips=False, undo_seconds=undo_seconds)
    assert dataclasses.asdict(settings)["undo_seconds"] == undo_seconds
    with TestClient(create_app(settings, clock=clock), base_url="http://127.0.0.1") as client:
        _, (pair_id,) = seed(1)
        label_id = answer(client, pair_id)
        clock.advance(wait)
        response = undo(client, label_id)
        assert response.status_code == code
        if words:
            assert words in response.json()["detail"]


@pytest.mark.parametrize("path, params, code, words", [
    (f"{LABELS}/1", {}, 422, ["query parameter 'annotator' is required"]),
    (f"{LABELS}/1", {"annotator": ""}, 422, ["must not be empty"]),
    (f"{LABELS}/0", {"annotator": "alice"}, 422, [">= 1"]),
    (f"{LABELS}/one", {"annotator": "alice"}, 422, ["whole number"]),
])
def test_bad_undo_requests_are_json_422(client, seed, path, params, code, words):
    _, (pair_id,) = seed(1)
    answer(client, pair_id)
    response = client.delete(path, params=params)
    assert response.status_code == code and response.headers["content-type"] == "application/json"
    for word in words:
        assert word in response.json()["detail"]
    assert client.get("/api/stats").json()["labels"] == 1


def test_undo_seconds_is_read_from_the_environment_and_checked(tmp_path):
    from app.settings import Settings, SettingsError

    assert Settings.from_env(tmp_path, environ={}).undo_seconds == 600
    assert Settings.from_env(tmp_path, environ={"DIPPER_UNDO_SECONDS": "45"}).undo_seconds == 45
    for bad in ("-1", "nan", "inf"):
        with pytest.raises(SettingsError, match="undo window"):
            Settings.from_env(tmp_path, environ={"DIPPER_UNDO_SECONDS": bad})
    with pytest.raises(SettingsError, match="DIPPER_UNDO_SECONDS"):
        Settings.from_env(tmp_path, environ={"DIPPER_UNDO_SECONDS": "ten"})
