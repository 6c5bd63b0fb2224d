"""Annotator identity (`--auth tokens`): personal links, and who may ask for pairs and label.

The app on a real SQLite file; links made through the API (admin token) and through the real
`dipper annotators add` command. Every refusal is JSON naming the fix and stores nothing.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sqlite3
from urllib.parse import parse_qs, urlsplit

import pytest
from fastapi.testclient import TestClient

from conftest import ADMIN_TOKEN
from dipper_cli import dipper

ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
NEXT, LABELS, ANNOTATORS = "/api/pairs/next", "/api/labels", "/api/annotators"


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture
def tokens_client(settings, clock):
    """The app with ``--auth tokens``."""
    from app.main import create_app

    app = create_app(dataclasses.replace(settings, auth="tokens"), clock=clock)
    with TestClient(app, base_url="http://127.0.0.1") as client:
        yield client
    assert app.state.internal_errors == 0


def link(client, name: str) -> str:
    response = client.post(ANNOTATORS, headers=ADMIN, json={"annotator": name})
    assert response.status_code == 201, response.text
    return response.json()["token"]


def label_rows(tmp_path) -> list[tuple]:
    with sqlite3.connect(tmp_path / "dipper.db") as connection:
        return connection.execute("SELECT pair_id, annotator, preference FROM labels ORDER BY id").fetchall()


def test_a_link_is_made_once_per_name_and_only_its_hash_is_stored(tokens_client, tmp_path):
    response = tokens_client.post(ANNOTATORS, headers=ADMIN, json={"annotator": "alice"})
    assert response.status_code == 201
    body = response.json()
    assert body["annotator"] == "alice" and len(body["token"]) >= 32
    query = parse_qs(urlsplit(body["url"]).query)
    assert body["url"].startswith("http://127.0.0.1/?") and query == {"annotator": ["alice"], "token": [body["token"]]}
    with sqlite3.connect(tmp_path / "dipper.db") as connection:
        (stored,) = connection.execute("SELECT name, token_sha256 FROM annotators").fetchall()
    assert stored == ("alice", hashlib.sha256(body["token"].encode()).hexdigest())  # never the token itself

    again = tokens_client.post(ANNOTATORS, headers=ADMIN, json={"annotator": "alice"})
    assert again.status_code == 409 and "has a personal link already" in again.json()["detail"]
    assert tokens_client.post(ANNOTATORS, json={"annotator": "bob"}).status_code == 401  # admin only
    assert tokens_client.post(ANNOTATORS, headers=bearer(body["token"]), json={"annotator": "bob"}).status_code == 401
    assert tokens_client.post(ANNOTATORS, headers=ADMIN, json={"annotator": "a\u200bb"}).status_code == 422
    assert tokens_client.post(ANNOTATORS, headers=ADMIN, json={"annotator": "bob", "admin": True}).status_code == 422
    with sqlite3.connect(tmp_path / "dipper.db") as connection:
        assert connection.execute("SELECT name FROM annotators").fetchall() == [("alice",)]


def test_each_status_code_of_the_identity_contract(tokens_client, seed, tmp_path):
    _, (first, second) = seed(2)
    alice, bob = link(tokens_client, "alice"), link(tokens_client, "bob")

    missing = tokens_client.get(NEXT, params={"annotator": "alice"})
    assert missing.status_code == 401 and "personal link" in missing.json()["detail"]
    assert missing.headers["www-authenticate"] == "Bearer"
    wrong = tokens_client.get(NEXT, params={"annotator": "alice"}, headers=bearer("not-a-token"))
    assert wrong.status_code == 401 and "belongs to no annotator" in wrong.json()["detail"]
    admin = tokens_client.get(NEXT, params={"annotator": "alice"}, headers=ADMIN)
    assert admin.status_code == 401 and "admin token" in admin.json()["detail"]
    other = tokens_client.get(NEXT, params={"annotator": "alice"}, headers=bearer(bob))
    assert other.status_code == 403 and "'bob'" in other.json()["detail"]

    handed = tokens_client.get(NEXT, params={"annotator": "alice"}, headers=bearer(alice))
    assert handed.status_code == 200 and handed.json()["pair_id"] == first
    # bob names himself but labels the pair handed to alice, and a pair nobody handed him: 409 both
    for pair_id in (first, second):
        refused = tokens_client.post(LABELS, headers=bearer(bob),
                                     json={"pair_id": pair_id, "annotator": "bob", "preference": "left"})
        assert refused.status_code == 409 and "was not handed to 'bob'" in refused.json()["detail"]
    unknown = tokens_client.post(LABELS, headers=bearer(bob), json={"pair_id": 999, "annotator": "bob",
                                                                    "preference": "left"})
    assert unknown.status_code == 404
    as_alice = tokens_client.post(LABELS, headers=bearer(bob), json={"pair_id": first, "annotator": "alice",
                                                                     "preference": "left"})
    assert as_alice.status_code == 403
    no_token = tokens_client.post(LABELS, json={"pair_id": first, "annotator": "alice", "preference": "left"})
    assert no_token.status_code == 401
    assert label_rows(tmp_path) == []  # nothing of the refused answers was stored

    stored = tokens_client.post(LABELS, headers=bearer(alice), json={"pair_id": first, "annotator": "alice",
                                                                     "preference": "right"})
    assert stored.status_code == 201
    assert label_rows(tmp_path) == [(first, "alice", "right")]

    label_id = stored.json()["label_id"]
    undo = f"{LABELS}/{label_id}"
    assert tokens_client.delete(undo, params={"annotator": "alice"}).status_code == 401
    assert tokens_client.delete(undo, params={"annotator": "alice"}, headers=bearer(bob)).status_code == 403
    assert tokens_client.delete(undo, params={"annotator": "alice"}, headers=bearer(alice)).status_code == 204
    # the undone pair comes back to alice, and she may answer it again
    again = tokens_client.get(NEXT, params={"annotator": "alice"}, headers=bearer(alice))
    assert again.json()["pair_id"] == first
    assert tokens_client.post(LABELS, headers=bearer(alice), json={"pair_id": first, "annotator": "alice",
                                                                   "preference": "left"}).status_code == 201


def test_without_tokens_any_name_labels_as_before(client, seed):
    _, (pair_id,) = seed(1)
    assert client.get(NEXT, params={"annotator": "carol"}).status_code == 200
    assert client.post(LABELS, json={"pair_id": pair_id, "annotator": "dave", "preference": "left"}).status_code == 201


def test_a_link_made_by_the_cli_while_the_server_runs_works_at_once(tokens_client, seed, tmp_path):
    _, (pair_id,) = seed(1)
    result = dipper("annotators", "add", "erin", "--run-dir", str(tmp_path), "--url", "https://labels.example.org")
    assert result.returncode == 0, result.stderr
    made = json.loads(result.stdout)
    assert made["url"].startswith("https://labels.example.org/?annotator=erin&token=")
    response = tokens_client.get(NEXT, params={"annotator": "erin"}, headers=bearer(made["token"]))
    assert response.status_code == 200 and response.json()["pair_id"] == pair_id

    listed = dipper("annotators", "list", "--run-dir", str(tmp_path))
    assert listed.returncode == 0 and [row["annotator"] for row in json.loads(listed.stdout)] == ["erin"]
    twice = dipper("annotators", "add", "erin", "--run-dir", str(tmp_path))
    assert twice.returncode == 2 and "has a personal link already" in twice.stderr
    bad = dipper("annotators", "add", "x\x07y", "--run-dir", str(tmp_path))
    assert bad.returncode == 2 and "not usable" in bad.stderr
    nowhere = dipper("annotators", "add", "frank", "--run-dir", str(tmp_path / "missing"))
    assert nowhere.returncode == 2 and "does not exist" in nowhere.stderr
    assert [row["annotator"] for row in json.loads(dipper("annotators", "list", "--run-dir", str(tmp_path)).stdout)] == ["erin"]


def test_the_openapi_page_documents_both_bearer_schemes(client):
    schema = client.get("/openapi.json").json()
    assert {"HTTPBearer", "annotator token"} <= set(schema["components"]["securitySchemes"])
    next_codes = set(schema["paths"][NEXT]["get"]["responses"])
    assert {"200", "204", "401", "403", "422"} <= next_codes
    assert {"201", "401", "403", "404", "409"} <= set(schema["paths"][LABELS]["post"]["responses"])
    assert {"201", "401", "409", "422"} <= set(schema["paths"][ANNOTATORS]["post"]["responses"])


def test_with_tokens_the_openapi_page_says_the_annotator_routes_need_the_token(tokens_client):
    paths = tokens_client.get("/openapi.json").json()["paths"]
    for path, method in ((NEXT, "get"), (LABELS, "post"), (LABELS + "/{label_id}", "delete")):
        assert paths[path][method]["security"] == [{"annotator token": []}], path
