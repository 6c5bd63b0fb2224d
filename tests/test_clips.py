"""Clips: real MuJoCo rendering of a real maze rollout, real ffmpeg encoding, decoded back.

Covers ``trainer.clips.ClipRenderer`` (frames, timing, markers, mp4 that decodes), the render
worker ``app.clip_worker.ClipWorker`` (render-ahead of ready pairs only, on-demand renders) and
the clip route through ``create_app`` (200 video/mp4, 404 for unknown segments, 503 when a render
fails).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import imageio
import numpy as np
import pytest

from db import Segment, Store

ADMIN_TOKEN = "test-admin-token"
STEPS, K = 4, 15  # 4 higher-level steps of 15: 61 distinct states, about 2 s at 30 fps


def rollout_segment(seed: int) -> Segment:
    from trainer.clips import random_rollout_segment

    return random_rollout_segment(seed, STEPS, K)


def decode(path: Path) -> tuple[np.ndarray, dict]:
    with imageio.get_reader(path, format="FFMPEG") as reader:
        meta = reader.get_meta_data()
        frames = np.stack([frame for frame in reader.iter_data()])
    return frames, meta


def red_pixels(frame: np.ndarray) -> int:
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    return int(np.sum((r > 140) & (g < 70) & (b < 70)))


@pytest.fixture(scope="module")
def segment() -> Segment:
    return rollout_segment(seed=3)


@pytest.fixture(scope="module")
def renderer():
    from trainer.clips import ClipRenderer

    with ClipRenderer(width=256, height=256) as clip_renderer:  # made and used on the test thread
        yield clip_renderer


def test_a_clip_decodes_to_the_frames_rendered(renderer, segment, tmp_path):
    path = renderer.render_to_file(segment, tmp_path / "clips" / "7.mp4")
    assert path == tmp_path / "clips" / "7.mp4"
    assert [p.name for p in path.parent.iterdir()] == ["7.mp4"]  # no temp file left behind
    frames, meta = decode(path)
    expected_frames, fps = renderer.timing(STEPS, K)
    assert len(frames) == len(expected_frames) == STEPS * K + 1  # 61 <= 90: every state once
    assert frames.shape[1:] == (256, 256, 3) and meta["codec"] == "h264"
    assert meta["pix_fmt"].startswith("yuv420p") and meta["fps"] == fps == 30
    duration = len(frames) / meta["fps"]
    assert 1.0 <= duration <= 3.0 and abs(meta["duration"] - duration) < 0.1
    change = np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean(axis=-1)
    assert (change > 40).sum() > 100, "the gripper should have moved between the first and last frame"
    steps = [np.abs(b.astype(int) - a.astype(int)).mean() for a, b in zip(frames[:-1], frames[1:])]
    assert sum(s > 0.05 for s in steps) > len(steps) // 2, "most frames should differ from the one before"
    assert red_pixels(frames[0]) >= 20, "the red goal marker should be in the first frame"


def test_the_goal_marker_is_drawn_by_the_renderer(renderer, segment):
    images, _ = renderer.render_frames(segment)
    elsewhere = Segment(**{**segment.__dict__, "desired_goal": np.array([5.0, 5.0, 5.0], np.float32)})
    moved, _ = renderer.render_frames(elsewhere)  # goal far out of view: no red left
    assert red_pixels(images[0]) >= 20 and red_pixels(moved[0]) == 0


def test_render_segment_returns_mp4_bytes(renderer, segment, tmp_path):
    data = renderer.render_segment(segment)
    assert data[4:8] == b"ftyp" and b"avc1" in data[:4096]
    moov, mdat = data.find(b"moov"), data.find(b"mdat")
    assert 0 < moov < mdat, "+faststart: the index comes first, so browsers start playing at once"
    (tmp_path / "x.mp4").write_bytes(data)
    assert len(decode(tmp_path / "x.mp4")[0]) == STEPS * K + 1


@pytest.mark.parametrize("steps, k", [(1, 1), (1, 5), (3, 4), (15, 15), (40, 15)])
def test_every_clip_lasts_one_to_three_seconds(steps, k):
    from trainer.clips import clip_timing, frame_indices

    frames, fps = clip_timing(steps, k, fps=30, min_seconds=1.0, max_seconds=3.0)
    assert 1.0 <= len(frames) / fps <= 3.0 and isinstance(fps, int)
    assert frames[0] == (0, 0) and frames[-1] == (steps - 1, k)
    assert len(set(frames)) == len(frames) and frames == sorted(frames)
    assert frame_indices(steps, k, 10**6) == [(t, j) for t in range(steps) for j in range(k)] + [(steps - 1, k)]


def test_bad_sizes_and_other_threads_are_refused(renderer, segment):
    from trainer.clips import ClipRenderer

    with pytest.raises(ValueError, match="multiple of 16"):
        ClipRenderer(width=250, height=256)
    errors: list[BaseException] = []
    thread = threading.Thread(target=lambda: _catch(errors, renderer.render_frames, segment))
    thread.start()
    thread.join()
    assert len(errors) == 1 and "one ClipRenderer per thread" in str(errors[0])
    wrong = Segment(**{**segment.__dict__, "replay_states": segment.replay_states[..., :7]})
    with pytest.raises(ValueError, match="needs 30"):
        renderer.render_frames(wrong)


def _catch(errors: list, function, *args) -> None:
    try:
        function(*args)
    except BaseException as exc:  # noqa: BLE001 - the test inspects it
        errors.append(exc)


def wait_for(condition, timeout: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return False


def test_the_app_renders_ahead_and_on_demand(tmp_path, segment):
    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.settings import Settings

    settings = Settings.for_run(tmp_path, admin_token=ADMIN_TOKEN, render_clips=True, clips_ahead=1)
    app = create_app(settings)
    store = Store.for_run(tmp_path)
    other = rollout_segment(seed=4)
    broken = Segment(**{**segment.__dict__, "replay_states": segment.replay_states[..., :7]})
    a, b, c, d, bad = store.add_segments([segment, other, segment, other, broken])
    labelled, ready, later = store.add_pairs([(c, d), (a, b), (c, d)])
    store.add_label(labelled, "scripted-teacher", "left")
    try:
        with TestClient(app, base_url="http://127.0.0.1") as client:
            worker = app.state.clip_worker
            clip = settings.clip_dir
            # ahead=1: the oldest unlabelled pair is (a, b); the labelled one and `later` wait.
            assert wait_for(lambda: (clip / f"{a}.mp4").is_file() and (clip / f"{b}.mp4").is_file())
            time.sleep(0.3)
            assert not (clip / f"{c}.mp4").exists() and worker.rendered == 2

            response = client.get(f"/api/clips/{a}.mp4")
            assert response.status_code == 200 and response.headers["content-type"] == "video/mp4"
            (tmp_path / "served.mp4").write_bytes(response.content)
            assert len(decode(tmp_path / "served.mp4")[0]) == STEPS * K + 1

            response = client.get(f"/api/clips/{c}.mp4")  # not rendered ahead: rendered on demand
            assert response.status_code == 200 and response.headers["content-type"] == "video/mp4"
            assert (clip / f"{c}.mp4").is_file()

            response = client.get("/api/clips/999.mp4")
            assert response.status_code == 404 and "does not exist" in response.json()["detail"]

            response = client.get(f"/api/clips/{bad}.mp4")
            assert response.status_code == 503 and response.headers["retry-after"]
            assert "replay states have 7 values" in response.json()["detail"]
            assert sorted(p.name for p in clip.iterdir()) == sorted(f"{s}.mp4" for s in (a, b, c))
        assert not worker.running  # stopped with the app
        assert app.state.internal_errors == 0
    finally:
        store.close()


def test_without_rendering_a_missing_clip_is_a_404(tmp_path, segment):
    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.settings import Settings

    settings = Settings.for_run(tmp_path, admin_token=ADMIN_TOKEN, render_clips=False)
    app = create_app(settings)
    store = Store.for_run(tmp_path)
    try:
        (segment_id,) = store.add_segments([segment])
        with TestClient(app, base_url="http://127.0.0.1") as client:
            assert app.state.clip_worker is None
            response = client.get(f"/api/clips/{segment_id}.mp4")
            assert response.status_code == 404 and "has no clip yet" in response.json()["detail"]
    finally:
        store.close()
