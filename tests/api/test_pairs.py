"""GET /api/pairs/next: oldest first, leased per annotator, never a pair the annotator labelled."""

import datetime as dt
import threading

import pytest

from db import Store

NEXT = "/api/pairs/next"


def next_pair(client, annotator):
    return client.get(NEXT, params={"annotator": annotator})


def label(client, pair_id, annotator, preference="left"):
    response = client.post("/api/labels", json={"pair_id": pair_id, "annotator": annotator, "preference": preference})
    assert response.status_code == 201, response.text
    return response.json()["label_id"]


def test_next_pair_is_the_oldest_with_clip_urls(client, seed, clock):
    segment_ids, pair_ids = seed(3)
    response = next_pair(client, "alice")
    assert response.status_code == 200
    body = response.json()
    assert body["pair_id"] == pair_ids[0]
    assert body["left"] == {"segment_id": segment_ids[0], "clip_url": f"/api/clips/{segment_ids[0]}.mp4"}
    assert body["right"] == {"segment_id": segment_ids[1], "clip_url": f"/api/clips/{segment_ids[1]}.mp4"}
    assert dt.datetime.fromisoformat(body["shown_at"]) == clock.now
    assert dt.datetime.fromisoformat(body["leased_until"]) == clock.now + dt.timedelta(seconds=60)


def test_no_pairs_is_204_with_no_body(client):
    response = next_pair(client, "alice")
    assert response.status_code == 204 and response.content == b""


def test_a_204_tells_the_trainer_that_pairs_are_wanted(client, store, seed):
    """The store records when an annotator got no pair (the trainer's cue for pairs on demand), at
    most once a second however often people ask; a pair handed out records nothing."""
    seed(1)
    assert next_pair(client, "alice").status_code == 200
    assert store.pairs_wanted_at() is None
    assert next_pair(client, "bob").status_code == 204
    first = store.pairs_wanted_at()
    assert first is not None and (dt.datetime.now(dt.timezone.utc) - first) < dt.timedelta(seconds=30)
    assert next_pair(client, "bob").status_code == 204  # within the second: no second write
    assert store.pairs_wanted_at() == first


def test_two_annotators_get_different_pairs(client, seed):
    _, pair_ids = seed(2)
    assert next_pair(client, "alice").json()["pair_id"] == pair_ids[0]
    assert next_pair(client, "bob").json()["pair_id"] == pair_ids[1]
    assert next_pair(client, "carol").status_code == 204  # both leased: nobody else gets them meanwhile


def test_asking_again_shows_the_same_pair_and_renews_the_lease(client, seed, clock, db_rows):
    _, pair_ids = seed(2)
    before = db_rows()
    first = next_pair(client, "alice").json()
    clock.advance(30)
    again = next_pair(client, "alice").json()
    assert again["pair_id"] == first["pair_id"] == pair_ids[0]
    assert again["shown_at"] == first["shown_at"]  # still the first showing
    assert dt.datetime.fromisoformat(again["leased_until"]) == clock.now + dt.timedelta(seconds=60)
    assert db_rows() == before  # leases live in the serving process: handing pairs out writes nothing
    clock.advance(59)  # 89 s after the first showing: the renewed lease still holds
    assert next_pair(client, "bob").json()["pair_id"] == pair_ids[1]


def test_an_annotator_never_gets_a_pair_they_labelled(client, seed):
    _, pair_ids = seed(3)
    seen = []
    for _ in range(3):
        pair_id = next_pair(client, "alice").json()["pair_id"]
        seen.append(pair_id)
        label(client, pair_id, "alice")
    assert seen == pair_ids
    assert next_pair(client, "alice").status_code == 204
    # bob has labelled nothing: he gets the same pairs, oldest first
    assert next_pair(client, "bob").json()["pair_id"] == pair_ids[0]


def test_unlabelled_pairs_come_before_pairs_others_labelled(client, seed, store):
    _, pair_ids = seed(3)
    store.add_label(pair_ids[0], "scripted-teacher", "left")
    store.add_label(pair_ids[2], "scripted-teacher", "right")
    order = []
    for _ in range(3):
        pair_id = next_pair(client, "alice").json()["pair_id"]
        order.append(pair_id)
        label(client, pair_id, "alice", "equal")
    assert order == [pair_ids[1], pair_ids[0], pair_ids[2]]
    assert next_pair(client, "alice").status_code == 204


def test_an_expired_lease_hands_the_pair_out_again(client, seed, clock, store):
    _, (pair_id,) = seed(1)
    shown = next_pair(client, "alice").json()
    assert next_pair(client, "bob").status_code == 204
    clock.advance(59)
    assert next_pair(client, "bob").status_code == 204
    clock.advance(2)  # alice's lease has run out
    handed = next_pair(client, "bob").json()
    assert handed["pair_id"] == pair_id and handed["shown_at"] != shown["shown_at"]
    assert next_pair(client, "alice").status_code == 204  # now bob holds it
    # alice may still answer the pair she was shown; her label keeps her own shown_at
    label(client, pair_id, "alice", "right")
    label(client, pair_id, "bob", "left")
    times = {record.annotator: record.shown_at for record in store.label_records()}
    assert times == {"alice": dt.datetime.fromisoformat(shown["shown_at"]),
                     "bob": dt.datetime.fromisoformat(handed["shown_at"])}


def test_a_lapsed_annotator_is_shown_the_pair_afresh(client, seed, clock):
    _, (pair_id,) = seed(1)
    first = next_pair(client, "alice").json()
    clock.advance(120)
    again = next_pair(client, "alice").json()
    assert again["pair_id"] == pair_id
    assert dt.datetime.fromisoformat(again["shown_at"]) == clock.now != dt.datetime.fromisoformat(first["shown_at"])


def test_annotator_names_are_trimmed(client, seed):
    _, pair_ids = seed(2)
    assert next_pair(client, "  alice ").json()["pair_id"] == pair_ids[0]
    assert next_pair(client, "alice").json()["pair_id"] == pair_ids[0]  # the same annotator


def test_annotator_names_are_nfkc_normalised(client, seed, store):
    """Full-width "ａｌｉｃｅ" is "alice" (NFKC): one annotator, whichever way the name was typed."""
    _, (pair_id, _) = seed(2)
    assert next_pair(client, "ａｌｉｃｅ").json()["pair_id"] == pair_id
    answer = client.post("/api/labels", json={"pair_id": pair_id, "annotator": "ａｌｉｃｅ", "preference": "left"})
    assert answer.status_code == 201
    assert [r.annotator for r in store.label_records()] == ["alice"]
    again = client.post("/api/labels", json={"pair_id": pair_id, "annotator": "alice", "preference": "right"})
    assert again.status_code == 409  # the same annotator answered already


@pytest.mark.parametrize("query, message", [
    ({}, "'annotator' is required"),
    ({"annotator": ""}, "must not be empty"),
    ({"annotator": "   "}, "must not be empty"),
    ({"annotator": "x" * 129}, "at most 128 characters"),
    ({"annotator": "bad\nname"}, "control characters"),
    ({"annotator": "bad\x85name"}, "control characters"),  # C1: NEXT LINE
    ({"annotator": "ali\u200bce"}, "invisible or formatting characters (U+200B, ZERO WIDTH SPACE)"),
    ({"annotator": "\u202eecila"}, "U+202E"),  # a right-to-left override
    ({"annotator": "al\ufffdce"}, "U+FFFD"),  # garbled on its way: not the name anyone typed
])
def test_bad_annotator_is_422_and_leases_nothing(client, seed, db_rows, query, message):
    seed(1)
    before = db_rows()
    response = client.get(NEXT, params=query)
    assert response.status_code == 422
    assert message in response.json()["detail"] and "annotator=alice" in response.json()["detail"]
    assert db_rows() == before


def test_concurrent_annotators_never_share_a_pair(tmp_path, seed, clock):
    """Threads of one serving process racing for pairs (its leases are in that process's memory)."""
    _, pair_ids = seed(8)
    store = Store.for_run(tmp_path)
    results: dict[str, int | None] = {}
    barrier = threading.Barrier(8)

    def ask(index: int) -> None:
        barrier.wait()
        lease = store.next_pair(f"annotator-{index}", now=clock.now, lease_seconds=60)
        results[f"annotator-{index}"] = None if lease is None else lease.pair_id

    threads = [threading.Thread(target=ask, args=(i,)) for i in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30)
    store.close()
    assert sorted(results.values()) == pair_ids


def test_a_pair_says_whether_its_clips_start_alike(client, store, make_segment):
    import dataclasses

    import numpy as np

    first = make_segment()
    twin = dataclasses.replace(first, id=None, subgoals=first.subgoals + 0.1)  # same reset, other subgoals
    elsewhere = make_segment()  # another maze, start and goal
    later = dataclasses.replace(twin, higher_obs=twin.higher_obs + 1.0, achieved=twin.achieved + 1.0)
    a, b, c, d = store.add_segments([first, twin, elsewhere, later])
    same, different, moved = store.add_pairs([(a, b), (a, c), (a, d)])
    body = client.get(f"/api/pairs/{same}").json()
    assert body == {"pair_id": same, "env": "maze",
                    "left": {"segment_id": a, "clip_url": f"/api/clips/{a}.mp4"},
                    "right": {"segment_id": b, "clip_url": f"/api/clips/{b}.mp4"},
                    "same_scene": True, "same_start": True, "same_goal": True}
    body = client.get(f"/api/pairs/{different}").json()
    assert (body["same_scene"], body["same_start"], body["same_goal"]) == (False, False, False)
    assert not np.array_equal(first.context, elsewhere.context)
    body = client.get(f"/api/pairs/{moved}").json()
    assert (body["same_scene"], body["same_start"], body["same_goal"]) == (True, False, True)
    missing = client.get("/api/pairs/999")
    assert missing.status_code == 404 and "pair 999 does not exist" in missing.json()["detail"]
    assert client.get("/api/pairs/0").status_code == 422


def test_the_two_requests_of_a_label_solve_one_dependency(client):
    """FastAPI's per-request cost grows with the dependencies it solves (30 % of the server's event
    loop under 32 labellers with five of them, 19 % with one over the bearer scheme; benchmarks/api.py):
    the hot pair solves one context dependency (store, settings, clock, token check), which calls the
    annotator scheme itself, and /openapi.json still says each takes the annotator token."""
    from fastapi.dependencies.utils import get_dependant

    from app.api.routes.labels import create_label
    from app.api.routes.pairs import next_pair as next_pair_endpoint

    def calls(dependant):
        return [d.call for d in dependant.dependencies] + [c for d in dependant.dependencies for c in calls(d)]

    schema = client.get("/openapi.json").json()
    for path, method, endpoint in ((NEXT, "get", next_pair_endpoint), ("/api/labels", "post", create_label)):
        names = [getattr(call, "__name__", type(call).__name__) for call in calls(get_dependant(path=path, call=endpoint))]
        assert names == ["labelling_context"], (path, names)
        # --auth none (this client): the token is optional, as on the routes that solve the scheme
        assert schema["paths"][path][method]["security"] == [{}, {"annotator token": []}], path
    assert schema["paths"]["/api/labels/{label_id}"]["delete"]["security"] == [{}, {"annotator token": []}]
