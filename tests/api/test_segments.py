"""GET /api/segments/{id} returns the segment's values; GET /api/clips/{id}.mp4 serves only the clip folder."""

import numpy as np
import pytest


def test_segment_values(client, store, make_segment):
    segment = make_segment(steps=3, k=4)
    (segment_id,) = store.add_segments([segment])
    response = client.get(f"/api/segments/{segment_id}")
    assert response.status_code == 200
    body = response.json()
    assert (body["segment_id"], body["env"], body["episode"], body["start_step"], body["num_steps"]) == (
        segment_id, "maze", segment.episode, 0, 3)
    np.testing.assert_allclose(body["desired_goal"], segment.desired_goal, rtol=1e-6)
    np.testing.assert_allclose(body["subgoals"], segment.subgoals, rtol=1e-6)
    np.testing.assert_allclose(body["achieved"], segment.achieved, rtol=1e-6)
    np.testing.assert_allclose(body["achieved_start"], segment.achieved[:, 0], rtol=1e-6)
    np.testing.assert_allclose(body["achieved_end"], segment.achieved[:, 4], rtol=1e-6)
    np.testing.assert_allclose(body["step_rewards"], segment.step_rewards, rtol=1e-6)
    assert body["task_return"] == pytest.approx(float(np.sum(segment.step_rewards)), rel=1e-6)
    assert np.array(body["achieved"]).shape == (3, 5, 3)


def test_non_finite_values_are_null_not_a_500(client, store, make_segment):
    segment = make_segment()
    segment.step_rewards[1] = np.inf  # (a NaN return cannot be stored: SQLite turns NaN into NULL)
    segment.subgoals[0, 2] = np.nan
    (segment_id,) = store.add_segments([segment])
    body = client.get(f"/api/segments/{segment_id}").json()
    assert body["step_rewards"][1] is None and body["subgoals"][0][2] is None
    assert body["task_return"] is None and body["subgoals"][0][1] == pytest.approx(float(segment.subgoals[0, 1]))


@pytest.mark.parametrize("path, code, words", [
    ("/api/segments/999", 404, "segment 999 does not exist"),
    ("/api/segments/abc", 422, "must be a whole number"),
    ("/api/segments/1.5", 422, "must be a whole number"),
    ("/api/segments/0", 422, ">= 1"),
    ("/api/segments/-3", 422, ">= 1"),
    ("/api/segments/99999999999999999999", 422, "at most"),
])
def test_bad_segment_ids(client, seed, db_rows, path, code, words):
    seed(1)
    before = db_rows()
    response = client.get(path)
    assert response.status_code == code and words in response.json()["detail"]
    assert db_rows() == before


def test_a_rendered_clip_is_served(client, seed, settings):
    segment_ids, _ = seed(1)
    settings.clip_dir.mkdir()
    video = b"\x00\x00\x00\x18ftypmp42 not really a video"
    (settings.clip_dir / f"{segment_ids[0]}.mp4").write_bytes(video)
    response = client.get(f"/api/clips/{segment_ids[0]}.mp4")
    assert response.status_code == 200
    assert response.headers["content-type"] == "video/mp4" and response.content == video
    partial = client.get(f"/api/clips/{segment_ids[0]}.mp4", headers={"Range": "bytes=0-3"})
    assert partial.status_code == 206 and partial.content == video[:4]  # browsers seek with ranges


def test_missing_clips_are_json_404s(client, seed):
    segment_ids, _ = seed(1)
    response = client.get(f"/api/clips/{segment_ids[0]}.mp4")
    assert response.status_code == 404 and "has no clip yet" in response.json()["detail"]
    response = client.get("/api/clips/999.mp4")
    assert response.status_code == 404 and "segment 999 does not exist" in response.json()["detail"]


@pytest.mark.parametrize("path", [
    "/api/clips/..%2Fdipper.db",
    "/api/clips/..%2F..%2F..%2Fetc%2Fpasswd",
    "/api/clips/%2e%2e",
    "/api/clips/dipper.db",
    "/api/clips/1.mp4%00.db",
    "/api/clips/01.mp4",
    "/api/clips/1.MP4",
    "/api/clips/-1.mp4",
    "/api/clips/99999999999999999999.mp4",
    "/api/clips/%2Fetc%2Fpasswd",
])
def test_clip_paths_outside_the_clip_folder_are_refused(client, seed, settings, path):
    seed(1)
    settings.clip_dir.mkdir()
    (settings.clip_dir / "1.mp4").write_bytes(b"clip")
    response = client.get(path)
    assert response.status_code == 404
    assert response.headers["content-type"] == "application/json" and response.json()["detail"]


def test_a_link_out_of_the_clip_folder_is_refused(client, seed, settings, tmp_path):
    segment_ids, _ = seed(1)
    settings.clip_dir.mkdir()
    secret = tmp_path / "secret.txt"
    secret.write_text("not for the web")
    (settings.clip_dir / f"{segment_ids[0]}.mp4").symlink_to(secret)
    response = client.get(f"/api/clips/{segment_ids[0]}.mp4")
    assert response.status_code == 404 and b"not for the web" not in response.content
