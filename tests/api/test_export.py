"""GET /api/labels/export: every label as JSON lines, for the admin token only."""

import datetime as dt
import json

import pytest

from app.api.routes import labels as labels_route

EXPORT = "/api/labels/export"


@pytest.fixture
def admin(settings):
    return {"Authorization": f"Bearer {settings.admin_token}"}


def lines(response):
    return [json.loads(line) for line in response.text.splitlines()]


@pytest.mark.parametrize("headers", [
    {},
    {"Authorization": "Bearer wrong-token"},
    {"Authorization": "Bearer "},
    {"Authorization": "test-admin-token"},
    {"Authorization": "Basic dGVzdC1hZG1pbi10b2tlbjo="},
    {"Authorization": "Bearer test-admin-token-and-more"},
    {"Authorization": "Bearer t\u00e9st-\u00fc".encode("utf-8")},
], ids=["none", "wrong", "empty", "no-scheme", "basic", "longer", "non-ascii"])
def test_export_needs_the_admin_token(client, seed, store, headers):
    _, (pair_id,) = seed(1)
    store.add_label(pair_id, "alice", "left")
    response = client.get(EXPORT, headers=headers)
    assert response.status_code == 401
    assert response.headers["www-authenticate"].startswith("Bearer")
    assert "Authorization: Bearer" in response.json()["detail"] or "not the admin token" in response.json()["detail"]
    assert "alice" not in response.text


def test_export_is_every_label_as_json_lines(client, seed, clock, admin):
    segment_ids, pair_ids = seed(2)
    shown = client.get("/api/pairs/next", params={"annotator": "alice"}).json()
    clock.advance(3)
    client.post("/api/labels", json={"pair_id": shown["pair_id"], "annotator": "alice", "preference": "equal"})
    client.post("/api/labels", json={"pair_id": pair_ids[1], "annotator": "bob", "preference": "skip"})
    response = client.get(EXPORT, headers=admin)
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("application/x-ndjson")
    assert response.text.endswith("\n")
    first, second = lines(response)
    assert first == {
        "label_id": first["label_id"], "pair_id": pair_ids[0], "annotator": "alice", "preference": "equal",
        "p_left": 0.5, "shown_at": "2026-01-01T12:00:00Z", "answered_at": "2026-01-01T12:00:03Z",
        "segment_1_id": segment_ids[0], "segment_2_id": segment_ids[1],
    }
    assert dt.datetime.fromisoformat(first["shown_at"]) == dt.datetime.fromisoformat(shown["shown_at"])
    assert (second["annotator"], second["preference"], second["p_left"], second["shown_at"]) == ("bob", "skip", None, None)
    assert (second["segment_1_id"], second["segment_2_id"]) == (segment_ids[2], segment_ids[3])
    assert second["label_id"] > first["label_id"]
    after = client.get(EXPORT, params={"after": first["label_id"]}, headers=admin)
    assert lines(after) == [second]


def test_empty_export_is_an_empty_body(client, admin):
    response = client.get(EXPORT, headers=admin)
    assert response.status_code == 200 and response.text == ""


def test_export_streams_in_pages(client, seed, store, admin, monkeypatch):
    monkeypatch.setattr(labels_route, "EXPORT_PAGE", 2)
    _, pair_ids = seed(5)
    for pair_id in pair_ids:
        store.add_label(pair_id, "alice", "left")
    assert [row["pair_id"] for row in lines(client.get(EXPORT, headers=admin))] == pair_ids


def test_bad_after_is_422(client, admin):
    response = client.get(EXPORT, params={"after": "-1"}, headers=admin)
    assert response.status_code == 422 and ">= 0" in response.json()["detail"]
