"""POST /api/labels: one answer per annotator and pair; bad input is a JSON 4xx and changes nothing."""

import asyncio
import datetime as dt
import json

import pytest

from app.api.errors import BodySizeLimit

LABELS = "/api/labels"


def test_a_label_is_stored_with_the_lease_shown_at(client, seed, clock, store):
    segment_ids, (pair_id,) = seed(1)
    shown = client.get("/api/pairs/next", params={"annotator": "alice"}).json()
    clock.advance(7.5)
    response = client.post(LABELS, json={"pair_id": pair_id, "annotator": "alice", "preference": "right"})
    assert response.status_code == 201
    (record,) = store.label_records()
    assert response.json() == {"label_id": record.id}
    assert (record.pair_id, record.annotator, record.preference, record.p_left) == (pair_id, "alice", "right", 0.0)
    assert record.shown_at == dt.datetime.fromisoformat(shown["shown_at"])
    assert record.answered_at == clock.now and record.answered_at - record.shown_at == dt.timedelta(seconds=7.5)
    assert (record.segment_1_id, record.segment_2_id) == tuple(segment_ids)
    # the lease ended with the answer: bob, kept from the pair while alice held it, now gets it
    assert client.get("/api/pairs/next", params={"annotator": "bob"}).json()["pair_id"] == pair_id
    # the trainer reads it back as before
    (label,) = store.label_records(0)
    assert (label.id, label.p_left) == (record.id, 0.0)


@pytest.mark.parametrize("preference, p_left", [("left", 1.0), ("right", 0.0), ("equal", 0.5), ("skip", None)])
def test_each_preference_maps_to_p_left(client, seed, store, preference, p_left):
    _, (pair_id,) = seed(1)
    response = client.post(LABELS, json={"pair_id": pair_id, "annotator": "alice", "preference": preference})
    assert response.status_code == 201
    (record,) = store.label_records()
    assert (record.preference, record.p_left, record.shown_at) == (preference, p_left, None)  # never shown via /next


def test_a_second_answer_is_409_and_the_first_stays(client, seed, store, db_rows):
    _, (pair_id,) = seed(1)
    first = client.post(LABELS, json={"pair_id": pair_id, "annotator": "alice", "preference": "left"})
    before = db_rows()
    again = client.post(LABELS, json={"pair_id": pair_id, "annotator": "alice", "preference": "right"})
    assert again.status_code == 409
    assert "already labelled pair" in again.json()["detail"] and "GET /api/pairs/next" in again.json()["detail"]
    assert db_rows() == before
    (record,) = store.label_records()
    assert (record.id, record.preference) == (first.json()["label_id"], "left")
    # another annotator may still answer the same pair
    assert client.post(LABELS, json={"pair_id": pair_id, "annotator": "bob", "preference": "equal"}).status_code == 201


GOOD = {"pair_id": 1, "annotator": "alice", "preference": "left"}
ALLOWED = "'left', 'right', 'equal', 'skip'"

BAD_BODIES = [
    # (id, raw body, content type, status, words the detail must contain)
    ("malformed-json", b'{"pair_id": 1, "annotator": "alice"', "application/json", 400, ["not valid JSON"]),
    ("not-json", b"pair_id=1&preference=left", "application/json", 400, ["not valid JSON"]),
    ("empty-body", b"", "application/json", 422, ["body is missing"]),
    ("json-list", b"[1, 2]", "application/json", 422, ["must be a JSON object"]),
    ("json-null", b"null", "application/json", 422, ["must be a JSON object"]),
    ("form-content-type", json.dumps(GOOD).encode(), "application/x-www-form-urlencoded", 422,
     ["Content-Type: application/json"]),
    ("missing-pair", json.dumps({"annotator": "alice", "preference": "left"}).encode(), "application/json", 422,
     ["pair_id is required"]),
    ("missing-annotator", json.dumps({"pair_id": 1, "preference": "left"}).encode(), "application/json", 422,
     ["annotator is required"]),
    ("missing-preference", json.dumps({"pair_id": 1, "annotator": "alice"}).encode(), "application/json", 422,
     ["preference is required"]),
    ("empty-annotator", json.dumps({**GOOD, "annotator": ""}).encode(), "application/json", 422,
     ["annotator must not be empty"]),
    ("blank-annotator", json.dumps({**GOOD, "annotator": "  "}).encode(), "application/json", 422,
     ["annotator must not be empty"]),
    ("long-annotator", json.dumps({**GOOD, "annotator": "a" * 129}).encode(), "application/json", 422,
     ["at most 128 characters"]),
    ("unknown-preference", json.dumps({**GOOD, "preference": "better"}).encode(), "application/json", 422,
     [ALLOWED, "'better'"]),
    ("empty-preference", json.dumps({**GOOD, "preference": ""}).encode(), "application/json", 422, [ALLOWED]),
    ("uppercase-preference", json.dumps({**GOOD, "preference": "LEFT"}).encode(), "application/json", 422, [ALLOWED]),
    ("number-preference", json.dumps({**GOOD, "preference": 1}).encode(), "application/json", 422, [ALLOWED]),
    ("string-pair-id", json.dumps({**GOOD, "pair_id": "1"}).encode(), "application/json", 422, ["whole number"]),
    ("float-pair-id", json.dumps({**GOOD, "pair_id": 1.5}).encode(), "application/json", 422, ["whole number"]),
    ("bool-pair-id", json.dumps({**GOOD, "pair_id": True}).encode(), "application/json", 422, ["whole number"]),
    ("zero-pair-id", json.dumps({**GOOD, "pair_id": 0}).encode(), "application/json", 422, [">= 1"]),
    ("huge-pair-id", json.dumps({**GOOD, "pair_id": 10**30}).encode(), "application/json", 422, ["at most"]),
    ("extra-field", json.dumps({**GOOD, "confidence": 0.9}).encode(), "application/json", 422,
     ["unknown field 'confidence'"]),
    ("unknown-pair", json.dumps({**GOOD, "pair_id": 999}).encode(), "application/json", 404,
     ["pair 999 does not exist"]),
]


@pytest.mark.parametrize("body, content_type, code, words", [case[1:] for case in BAD_BODIES],
                         ids=[case[0] for case in BAD_BODIES])
def test_bad_label_is_a_json_4xx_and_changes_nothing(client, seed, db_rows, body, content_type, code, words):
    seed(1)
    client.get("/api/pairs/next", params={"annotator": "alice"})  # a lease exists, and must survive
    before = db_rows()
    response = client.post(LABELS, content=body, headers={"content-type": content_type})
    assert response.status_code == code, response.text
    assert response.headers["content-type"] == "application/json"
    detail = response.json()["detail"]
    assert isinstance(detail, str)
    for word in words:
        assert word in detail
    if code == 422:
        assert '{"pair_id": 1, "annotator": "alice", "preference": "left"}' in detail  # how to fix it
    assert db_rows() == before


def test_oversize_body_is_413_before_parsing(client, seed, db_rows):
    seed(1)
    before = db_rows()
    padded = json.dumps({**GOOD, "annotator": "a" * 20_000})  # valid JSON, but too large
    response = client.post(LABELS, content=padded, headers={"content-type": "application/json"})
    assert response.status_code == 413 and "limit is 16384 bytes" in response.json()["detail"]

    def chunks():  # no Content-Length: the body is streamed with chunked transfer encoding
        for _ in range(40):
            yield b"x" * 1024

    response = client.post(LABELS, content=chunks(), headers={"content-type": "application/json"})
    assert response.status_code == 413 and "more than 16384 bytes sent" in response.json()["detail"]
    assert db_rows() == before


def test_a_body_just_under_the_limit_is_parsed(client, seed, store):
    _, (pair_id,) = seed(1)
    body = json.dumps({"pair_id": pair_id, "annotator": "alice", "preference": "left"})
    body = body[:-1] + " " * (16 * 1024 - len(body)) + "}"
    assert len(body) == 16 * 1024
    response = client.post(LABELS, content=body, headers={"content-type": "application/json"})
    assert response.status_code == 201


def run_asgi(headers, chunks):
    """Drive ``app`` with a raw ASGI request; returns (status, body, whether the app was reached)."""
    reached = []

    async def inner(scope, receive, send):
        reached.append(True)
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    messages = [{"type": "http.request", "body": chunk, "more_body": i < len(chunks) - 1} for i, chunk in enumerate(chunks)]
    sent = []

    async def receive():
        return messages.pop(0) if messages else {"type": "http.disconnect"}

    async def send(message):
        sent.append(message)

    scope = {"type": "http", "method": "POST", "path": "/api/labels", "headers": headers}
    asyncio.run(BodySizeLimit(inner, max_bytes=100)(scope, receive, send))
    return sent[0]["status"], b"".join(m.get("body", b"") for m in sent[1:]), bool(reached)


def test_body_limit_counts_the_bytes_received_not_the_header():
    status, body, reached = run_asgi([(b"content-length", b"10")], [b"x" * 60, b"x" * 60])
    assert (status, reached) == (413, False) and b"more than 100 bytes sent" in body
    status, body, reached = run_asgi([(b"content-length", b"1000")], [b"x"])
    assert (status, reached) == (413, False) and b"1000 bytes declared" in body
    status, body, reached = run_asgi([(b"content-length", b"ten")], [b"x"])
    assert (status, reached) == (400, False) and b"not a number of bytes" in body
    status, body, reached = run_asgi([(b"content-length", b"100")], [b"x" * 50, b"x" * 50])
    assert (status, body, reached) == (200, b"ok", True)
