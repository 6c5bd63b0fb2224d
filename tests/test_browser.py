"""The labelling page in a real browser, and the event stream over real HTTP.

The app runs under uvicorn on a free loopback port (a background thread) on a run folder whose
store holds one pair of two segments, with two small H.264 clips in its clip folder. The browser
test drives Debian's Chromium through Playwright (``apt-get install -y chromium``; Playwright's own
browser download is never used) and checks the answer in the SQLite file with ``sqlite3``.

``DIPPER_SCREENSHOT=/path.png`` makes the browser test save screenshots of the page (1280x800): the
pair at ``/path.png``, the waiting state after the answer at ``/path-waiting.png``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import socket
import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from conftest import ADMIN_TOKEN, build_segment
from db import Store

CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]
STATS_KEYS = {"segments", "pairs", "pairs_ready", "pairs_leased", "pairs_retired", "labels", "env_steps", "episodes",
              "sac_updates", "dpo_updates", "success_rate", "status_updated_at", "label_budget", "pairs_answered_twice",
              "agreement_alpha"}


def write_clip(path: Path, seed: int, frames: int = 24, size: int = 64) -> None:
    """A small valid H.264 mp4 (yuv420p) of coloured noise."""
    import imageio.v2 as imageio

    rng = np.random.default_rng(seed)
    tint = rng.integers(0, 256, size=3)
    video = (rng.integers(0, 256, size=(frames, size, size, 3)) // 2 + tint // 2).astype(np.uint8)
    imageio.mimwrite(path, list(video), fps=12, codec="libx264", pixelformat="yuv420p", macro_block_size=16)


@dataclasses.dataclass
class LiveRun:
    url: str
    run_dir: Path
    pair_id: int
    segment_ids: list[int]
    server: object  # uvicorn.Server

    @property
    def db_file(self) -> Path:
        return self.run_dir / "dipper.db"


@pytest.fixture
def live_run(tmp_path, request) -> Iterator[LiveRun]:
    """The served run; ``indirect`` parametrisation with "tokens" serves it with ``--auth tokens``."""
    import uvicorn

    from app.main import create_app
    from app.settings import Settings

    store = Store.for_run(tmp_path)
    try:
        rng = np.random.default_rng(0)
        segment_ids = store.add_segments([build_segment(rng), build_segment(rng)])
        (pair_id,) = store.add_pairs([(segment_ids[0], segment_ids[1])])
    finally:
        store.close()
    clip_dir = tmp_path / "clips"
    clip_dir.mkdir()
    for seed, segment_id in enumerate(segment_ids):
        write_clip(clip_dir / f"{segment_id}.mp4", seed)

    overrides = {"admin_token": ADMIN_TOKEN, "auth": getattr(request, "param", "none")}
    if "render_clips" in {field.name for field in dataclasses.fields(Settings)}:
        overrides["render_clips"] = False  # the clips above are the ones served
    app = create_app(Settings.for_run(tmp_path, **overrides))

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on", timeout_graceful_shutdown=3))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.02)
    try:
        yield LiveRun(f"http://127.0.0.1:{port}", tmp_path, pair_id, segment_ids, server)
    finally:
        server.should_exit = True
        thread.join(timeout=10)
        sock.close()
        assert not thread.is_alive(), "uvicorn did not shut down (an event stream kept it open?)"
        assert app.state.internal_errors == 0, "a request reached the last-resort 500 handler"


def label_rows(db_file: Path, columns: str = "pair_id, annotator, preference") -> list[tuple]:
    connection = sqlite3.connect(db_file)
    try:
        return connection.execute(f"SELECT {columns} FROM labels ORDER BY id").fetchall()
    finally:
        connection.close()


def wait_for_rows(db_file: Path, count: int, columns: str = "pair_id, annotator, preference",
                  timeout: float = 10.0) -> list[tuple]:
    deadline = time.monotonic() + timeout
    while len(rows := label_rows(db_file, columns)) < count and time.monotonic() < deadline:
        time.sleep(0.05)
    return rows


def wait_until_answerable(page, timeout_ms: int = 20_000) -> None:
    """Both clips have played through once: the answers are enabled."""
    page.wait_for_function("() => [...document.querySelectorAll('.answer')].every(b => !b.disabled)",
                           timeout=timeout_ms)


# ---- server-sent events -------------------------------------------------------------------------

def read_events(lines: Iterator[str], count: int, timeout: float = 10.0) -> list[tuple[str, dict]]:
    """The next ``count`` named events (comments and the retry field skipped) as (name, JSON data)."""
    events, name, data, deadline = [], None, [], time.monotonic() + timeout
    for line in lines:
        assert time.monotonic() < deadline, f"only {events} within {timeout} s"
        if line == "":
            if name is not None:
                events.append((name, json.loads("\n".join(data))))
                if len(events) == count:
                    return events
            name, data = None, []
        elif line.startswith("event:"):
            name = line[len("event:"):].strip()
        elif line.startswith("data:"):
            data.append(line[len("data:"):].strip())
    raise AssertionError(f"the stream ended after {events}")


def open_connections(server) -> int:
    return len(server.server_state.connections)


def test_event_stream_sends_stats_then_new_pairs_and_ends_on_disconnect(live_run, monkeypatch):
    from app.api.routes import events

    monkeypatch.setattr(events, "POLL_SECONDS", 0.1)
    with httpx.Client(base_url=live_run.url, timeout=10) as client:
        with client.stream("GET", "/api/events") as response:
            assert response.status_code == 200
            assert response.headers["content-type"].startswith("text/event-stream")
            lines = response.iter_lines()
            ((name, stats),) = read_events(lines, 1)
            assert name == "stats"
            assert set(stats) == STATS_KEYS
            assert (stats["segments"], stats["pairs"], stats["pairs_ready"], stats["labels"]) == (2, 1, 1, 0)
            assert stats == client.get("/api/stats").json()

            store = Store.for_run(live_run.run_dir)  # the trainer adds a pair
            try:
                store.add_pairs([(live_run.segment_ids[1], live_run.segment_ids[0])])
            finally:
                store.close()
            (pairs_name, pairs), (stats_name, stats) = read_events(lines, 2)
            assert (pairs_name, pairs) == ("pairs", {"pairs_ready": 2})
            assert stats_name == "stats" and stats["pairs"] == 2 and stats["pairs_ready"] == 2
    # the client has gone: the stream notices and its connection closes
    deadline = time.monotonic() + 5
    while open_connections(live_run.server) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert open_connections(live_run.server) == 0


def test_event_stream_ends_by_itself_and_tells_the_client_to_reconnect(live_run, monkeypatch):
    from app.api.routes import events

    monkeypatch.setattr(events, "POLL_SECONDS", 0.05)
    monkeypatch.setattr(events, "STREAM_SECONDS", 0.3)
    started = time.monotonic()
    with httpx.Client(base_url=live_run.url, timeout=10) as client:
        with client.stream("GET", "/api/events") as response:
            lines = list(response.iter_lines())  # returns only because the server ends the stream
    assert time.monotonic() - started < 5
    assert lines[0] == f"retry: {events.RETRY_MILLISECONDS}"
    assert [line for line in lines if line.startswith("event:")] == ["event: stats"]  # nothing changed after


# ---- the labelling page in Chromium -------------------------------------------------------------

@contextlib.contextmanager
def chromium_page(viewport=(1280, 800)):
    chromium = shutil.which("chromium")
    if chromium is None:
        pytest.skip("Debian's chromium is not installed and could not be (apt-get install -y chromium; .ci/run does it)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=chromium, headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
            yield page
        finally:
            browser.close()


def test_labelling_page_plays_both_clips_and_stores_the_arrow_key_answer(live_run):
    with chromium_page() as page:
        problems: list[str] = []
        page.on("pageerror", lambda error: problems.append(f"page error: {error}"))
        page.on("console", lambda message: problems.append(message.text) if message.type == "error" else None)
        page.on("response", lambda response: problems.append(f"{response.status} {response.url}")
                if response.status >= 400 else None)

        page.goto(f"{live_run.url}/?annotator=tester")
        page.wait_for_function(
            "() => [...document.querySelectorAll('video')].every(v => v.readyState >= 3 && !v.paused)",
            timeout=20_000,
        )
        assert page.evaluate("localStorage.getItem('dipper.annotator')") == "tester"
        assert page.text_content("#annotator-name") == "tester"
        # "A" and "B", not the segment ids (an older policy's lower id is a hint); the ids stay as data
        assert (page.text_content("#left-caption"), page.text_content("#right-caption")) == ("A", "B")
        assert page.get_attribute("#left-caption", "data-segment") == str(live_run.segment_ids[0])
        assert page.get_attribute("#right-caption", "data-segment") == str(live_run.segment_ids[1])
        page.wait_for_selector("#legend-list [data-marker='subgoal']")
        page.wait_for_function("() => document.getElementById('count-ready').textContent === '1'")
        assert page.is_visible("#waiting") is False
        if os.environ.get("DIPPER_SCREENSHOT"):
            page.screenshot(path=os.environ["DIPPER_SCREENSHOT"])

        wait_until_answerable(page)
        page.keyboard.press("ArrowRight")
        deadline = time.monotonic() + 10
        while not label_rows(live_run.db_file) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert label_rows(live_run.db_file) == [(live_run.pair_id, "tester", "right")]

        # the only pair is answered: the page says it waits for the trainer, and counts the answer
        page.wait_for_selector("#waiting", state="visible", timeout=10_000)
        page.wait_for_function("() => document.getElementById('count-session').textContent === '1'")
        page.wait_for_function("() => document.getElementById('count-total').textContent === '1'")
        page.wait_for_function("() => document.getElementById('count-ready').textContent === '0'")
        assert page.locator(".answer").first.is_disabled()
        if os.environ.get("DIPPER_SCREENSHOT"):
            page.screenshot(path=os.environ["DIPPER_SCREENSHOT"].replace(".png", "-waiting.png"))
        assert page.is_hidden("#error")
        assert problems == []


@pytest.mark.parametrize("live_run", ["tokens"], indirect=True)
def test_a_personal_link_labels_and_its_token_leaves_the_address(live_run):
    made = httpx.post(f"{live_run.url}/api/annotators", headers={"Authorization": f"Bearer {ADMIN_TOKEN}"},
                      json={"annotator": "grace"})
    assert made.status_code == 201, made.text
    token = made.json()["token"]
    with chromium_page() as page:
        page.goto(f"{live_run.url}/?annotator=nobody")  # no token: the API's 401 is shown, nothing stored
        page.wait_for_function("() => document.getElementById('error').textContent.includes('personal link')",
                               timeout=20_000)
        assert page.locator(".answer").first.is_disabled()

        page.goto(made.json()["url"])
        wait_until_answerable(page)
        assert "token" not in page.url and "annotator=grace" in page.url  # kept in the browser, not the address
        assert page.evaluate("localStorage.getItem('dipper.token')") == token
        page.keyboard.press("ArrowLeft")
        assert wait_for_rows(live_run.db_file, 1) == [(live_run.pair_id, "grace", "left")]
        page.wait_for_selector("#waiting", state="visible", timeout=10_000)

        page.reload()  # the token stays in the browser: the page goes on asking as grace
        page.wait_for_selector("#waiting", state="visible", timeout=20_000)
        assert page.is_hidden("#error")


@pytest.mark.parametrize("live_run", ["tokens"], indirect=True)
def test_the_scripted_labeller_labels_with_its_token_over_http(live_run):
    from app.labeller import LabellerError, label_over_http
    from trainer.teacher import ScriptedTeacher, TeacherConfig

    teacher = ScriptedTeacher(TeacherConfig(), seed=0)
    with pytest.raises(LabellerError, match="401"):  # no token: refused before any label
        label_over_http(live_run.url, "ivan", teacher, max_labels=1, idle_timeout=1.0)
    token = httpx.post(f"{live_run.url}/api/annotators", headers={"Authorization": f"Bearer {ADMIN_TOKEN}"},
                       json={"annotator": "ivan"}).json()["token"]
    assert label_over_http(live_run.url, "ivan", teacher, max_labels=1, idle_timeout=1.0, token=token) == 1
    assert [row[:2] for row in label_rows(live_run.db_file)] == [(live_run.pair_id, "ivan")]


CLIP_TIMES = "() => [document.getElementById('video-left').currentTime, document.getElementById('video-right').currentTime]"
PAUSED = "() => [...document.querySelectorAll('video')].map(v => v.paused)"


def test_pause_and_the_time_bar_move_both_clips_together_and_fake_no_playing_through(live_run):
    with chromium_page() as page:
        problems: list[str] = []
        page.on("pageerror", lambda error: problems.append(f"page error: {error}"))
        page.on("console", lambda message: problems.append(message.text) if message.type == "error" else None)
        page.goto(f"{live_run.url}/?annotator=tester")
        page.wait_for_function(PLAYING, timeout=20_000)
        # before either clip played through, a drag to the end and back is not "played through"
        page.fill("#scrub", "990")
        page.fill("#scrub", "10")
        assert page.evaluate(PAUSED) == [True, True]
        assert page.get_attribute("#pause", "aria-pressed") == "true"
        page.wait_for_timeout(300)
        assert page.evaluate(ANSWERS_DISABLED) == [True, True, True, True]
        page.fill("#scrub", "500")  # both clips at the same moment: half of the (equally long) clips
        page.wait_for_function("() => [...document.querySelectorAll('video')].every(v => v.readyState >= 2)")
        left, right = page.evaluate(CLIP_TIMES)
        duration = page.evaluate("document.getElementById('video-left').duration")
        assert abs(left - duration / 2) < 0.1 and abs(right - left) < 0.05
        page.wait_for_timeout(500)  # held: a seek's canplay does not restart them
        assert page.evaluate(PAUSED) == [True, True] and page.evaluate(CLIP_TIMES) == [left, right]

        page.keyboard.press("p")  # play again; both then play through and the answers wake up
        assert page.evaluate(PAUSED) == [False, False]
        wait_until_answerable(page)
        page.keyboard.press(" ")  # Space pauses too
        assert page.evaluate(PAUSED) == [True, True]
        assert page.evaluate(ANSWERS_DISABLED) == [False, False, False, False]
        page.keyboard.press("r")  # replay plays both from the start
        page.wait_for_function(PLAYING, timeout=10_000)
        assert page.get_attribute("#pause", "aria-pressed") == "false"
        assert label_rows(live_run.db_file) == []  # none of it answered anything
        assert problems == []


def test_page_asks_for_a_name_and_shows_the_apis_error_for_a_missing_clip(live_run):
    (live_run.run_dir / "clips" / f"{live_run.segment_ids[1]}.mp4").unlink()
    with chromium_page() as page:
        page.goto(live_run.url + "/")
        page.wait_for_selector("#name-input", state="visible")
        assert page.locator(".answer").first.is_disabled()
        page.keyboard.press("ArrowLeft")  # typing goes to the name, not to an answer
        page.fill("#name-input", "  bea  ")
        page.press("#name-input", "Enter")
        page.wait_for_selector("#error", state="visible", timeout=20_000)
        detail = page.text_content("#error")
        assert f"segment {live_run.segment_ids[1]} has no clip yet" in detail, detail
        assert page.evaluate("localStorage.getItem('dipper.annotator')") == "bea"
        assert page.text_content("#annotator-name") == "bea"

        page.keyboard.press("s")  # the annotator can still skip the pair
        deadline = time.monotonic() + 10
        while not label_rows(live_run.db_file) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert label_rows(live_run.db_file) == [(live_run.pair_id, "bea", "skip")]
        page.wait_for_selector("#waiting", state="visible", timeout=10_000)


# ---- waiting for playback, undo, what the annotator is told, a phone's width ------------------

ANSWERS_DISABLED = "() => [...document.querySelectorAll('.answer')].map(b => b.disabled)"
PLAYING = "() => [...document.querySelectorAll('video')].every(v => v.readyState >= 3 && !v.paused)"


def open_page(page, url: str) -> list[str]:
    """Load the page and wait for both clips to play; returns the list page errors go to."""
    problems: list[str] = []
    page.on("pageerror", lambda error: problems.append(f"page error: {error}"))
    page.on("console", lambda message: problems.append(message.text) if message.type == "error" else None)
    page.goto(url)
    page.wait_for_function(PLAYING, timeout=20_000)
    return problems


def test_answers_wait_until_both_clips_have_played_through(live_run):
    with chromium_page() as page:
        problems = open_page(page, f"{live_run.url}/?annotator=tester")
        started = time.monotonic()
        assert page.evaluate(ANSWERS_DISABLED) == [True, True, True, True]
        assert "Watch both clips through once" in page.text_content("#watch")
        for key in ("ArrowLeft", "1", "ArrowRight", "ArrowDown", "s"):
            page.keyboard.press(key)
        page.locator(".answer").first.click(force=True)  # a click on a disabled button does nothing
        time.sleep(0.5)
        assert label_rows(live_run.db_file) == []
        duration = page.evaluate("Math.max(...[...document.querySelectorAll('video')].map(v => v.duration))")
        assert 1.5 < duration < 2.5  # the clips are 24 frames at 12 fps
        wait_until_answerable(page)
        assert time.monotonic() - started >= duration - 0.5  # not before a clip's length has gone by
        assert page.text_content("#watch").startswith("Both clips have played")
        page.keyboard.press("1")
        assert wait_for_rows(live_run.db_file, 1) == [(live_run.pair_id, "tester", "left")]
        assert problems == []


def test_u_undoes_the_last_answer_and_shows_that_pair_again(live_run):
    columns = "id, pair_id, annotator, preference, retracted_at"
    with chromium_page() as page:
        problems = open_page(page, f"{live_run.url}/?annotator=tester")
        assert page.locator("#undo").is_disabled()  # nothing to undo yet
        wait_until_answerable(page)
        page.keyboard.press("ArrowRight")
        ((first_id, pair_id, _, preference, retracted),) = wait_for_rows(live_run.db_file, 1, columns)
        assert (pair_id, preference, retracted) == (live_run.pair_id, "right", None)
        page.wait_for_selector("#waiting", state="visible", timeout=10_000)  # the only pair is answered
        page.wait_for_function("() => document.getElementById('count-session').textContent === '1'")
        assert not page.locator("#undo").is_disabled()

        page.keyboard.press("u")
        page.wait_for_selector("#waiting", state="hidden", timeout=10_000)
        page.wait_for_function(PLAYING, timeout=20_000)
        assert page.get_attribute("#left-caption", "data-segment") == str(live_run.segment_ids[0])  # the same pair, again
        assert page.get_attribute("#right-caption", "data-segment") == str(live_run.segment_ids[1])
        ((row_id, _, _, _, retracted),) = label_rows(live_run.db_file, columns)
        assert row_id == first_id and retracted is not None  # kept, as a retraction
        assert "Undone" in page.text_content("#notice")
        page.wait_for_function("() => document.getElementById('count-session').textContent === '0'")
        page.wait_for_function("() => document.getElementById('count-total').textContent === '0'")
        with httpx.Client(base_url=live_run.url) as client:
            assert client.get("/api/stats").json()["labels"] == 0

        # both clips were watched already: the corrected answer may go at once
        assert page.evaluate(ANSWERS_DISABLED) == [False, False, False, False]
        page.keyboard.press("ArrowLeft")
        rows = wait_for_rows(live_run.db_file, 2, columns)
        assert [(r[1], r[2], r[3], r[4] is None) for r in rows] == [
            (live_run.pair_id, "tester", "right", False), (live_run.pair_id, "tester", "left", True)]
        page.wait_for_selector("#waiting", state="visible", timeout=10_000)

        page.keyboard.press("Control+z")  # Ctrl+Z undoes too
        page.wait_for_selector("#waiting", state="hidden", timeout=10_000)
        assert page.get_attribute("#left-caption", "data-segment") == str(live_run.segment_ids[0])
        assert [r[4] is None for r in label_rows(live_run.db_file, columns)] == [False, False]
        page.keyboard.press("u")  # one answer is undone at a time: nothing left to undo
        page.wait_for_function("() => document.getElementById('notice').textContent.startsWith('Nothing to undo')")
        assert page.is_hidden("#error")
        assert problems == []


def add_twin_pair(live_run) -> int:
    """A pair of two rollouts from the same reset (what --pairing same-start makes), with its clips."""
    store = Store.for_run(live_run.run_dir)
    try:
        first = store.segment(live_run.segment_ids[0])
        twin = dataclasses.replace(first, id=None, subgoals=first.subgoals + 0.1)
        ids = store.add_segments([dataclasses.replace(first, id=None), twin])
        (pair_id,) = store.add_pairs([tuple(ids)])
    finally:
        store.close()
    for seed, segment_id in enumerate(ids, start=5):
        write_clip(live_run.run_dir / "clips" / f"{segment_id}.mp4", seed)
    return pair_id


def test_the_page_says_whether_the_clips_start_alike_and_keeps_researcher_figures_aside(live_run):
    twin_pair = add_twin_pair(live_run)
    with chromium_page() as page:
        problems = open_page(page, f"{live_run.url}/?annotator=tester")
        # first visit: the instructions are open, say what "better" means here and list the keys
        assert page.locator("#help").evaluate("d => d.open") is True
        help_text = page.inner_text("#help")
        assert "nearer the red goal" in help_text and "around the walls" in help_text  # the maze's measure
        for key in ("←", "→", "↓", "u", "Ctrl", "?"):
            assert key in help_text
        # the fixture's pair: two unrelated segments, and the page warns so
        page.wait_for_selector("#pair-context", state="visible")
        assert page.text_content("#pair-context") == ("The two clips have a different maze, start and goal: judge each by "
                                                      "its own progress toward its own goal.")
        # no researcher figures in front of the annotator
        visible = page.inner_text("body").lower()  # (the figures' names are in capitals on screen)
        assert "pairs waiting" in visible
        for word in ("env steps", "dpo updates", "success rate"):
            assert word not in visible
        assert not page.is_visible("#stat-env-steps")
        page.click("#help-close")
        assert page.locator("#help").evaluate("d => d.open") is False
        wait_until_answerable(page)
        page.keyboard.press("s")
        page.wait_for_function("() => document.getElementById('pair-context').textContent.startsWith('Both')",
                               timeout=20_000)
        assert page.text_content("#pair-context") == ("Both clips start from the same maze, the same start and the same "
                                                      "goal: only what the learner chose differs.")
        assert label_rows(live_run.db_file) == [(live_run.pair_id, "tester", "skip")]
        page.keyboard.press("?")
        assert page.locator("#help").evaluate("d => d.open") is True
        page.keyboard.press("?")
        assert page.locator("#help").evaluate("d => d.open") is False
        page.reload()  # closed once: it stays closed on the next visit
        page.wait_for_function(PLAYING, timeout=20_000)
        assert page.locator("#help").evaluate("d => d.open") is False

        page.goto(f"{live_run.url}/?annotator=tester&researcher=1")  # the researcher's view keeps them
        page.wait_for_function("() => document.getElementById('stat-env-steps').textContent !== '–'")
        for word in ("env steps", "dpo updates", "success rate"):
            assert word in page.inner_text(".counts").lower()
        assert page.is_visible("#stat-dpo-updates")
        assert problems == []
    assert twin_pair != live_run.pair_id


def test_the_admin_page_asks_for_the_token_then_shows_annotators_figures_and_the_plot(live_run):
    store = Store.for_run(live_run.run_dir)
    try:
        store.add_label(live_run.pair_id, "alice", "left")
        store.add_label(live_run.pair_id, "bob", "left")
    finally:
        store.close()
    with chromium_page() as page:
        problems: list[str] = []
        page.on("pageerror", lambda error: problems.append(f"page error: {error}"))
        page.goto(f"{live_run.url}/admin")
        page.wait_for_selector("#token-form", state="visible")
        assert page.text_content("#annotators tbody") == "–"  # nothing shown without the token
        page.fill("#token-input", "not-the-token")
        page.press("#token-input", "Enter")
        page.wait_for_function("() => !document.getElementById('error').hidden")
        assert "not the admin token" in page.text_content("#error")
        assert page.is_visible("#token-form")
        page.fill("#token-input", ADMIN_TOKEN)
        page.press("#token-input", "Enter")
        page.wait_for_selector("#annotators tbody tr[data-annotator='alice']")
        names = page.eval_on_selector_all("#annotators tbody tr", "rows => rows.map(r => r.dataset.annotator)")
        assert names == ["alice", "bob"]
        alice = page.eval_on_selector_all("#annotators tbody tr[data-annotator='alice'] td", "cells => cells.map(c => c.textContent)")
        assert alice[:3] == ["alice", "1", "1"] and alice[4] == "100 %"  # bob answered the same
        assert page.text_content("#fig-labels") == "2"
        assert page.text_content("#fig-alpha").startswith("– (1 pairs answered twice)")  # one value: α undefined
        assert page.eval_on_selector_all("#plot polyline", "lines => lines.length") == 2
        assert page.is_hidden("#token-form") and page.is_visible("#signed-in")
        page.fill("#link-name", "carol")  # a personal link, made and shown once
        page.press("#link-name", "Enter")
        page.wait_for_selector("#link-made a")
        link = page.get_attribute("#link-made a", "href")
        assert link.startswith(f"{live_run.url}/?annotator=carol&token=")
        token = link.rsplit("token=", 1)[1]
        check = Store.for_run(live_run.run_dir)
        try:
            assert check.annotator_of_token(token) == "carol"
        finally:
            check.close()
        page.fill("#link-name", "carol")  # a second link for the name: the API's 409 is shown
        page.press("#link-name", "Enter")
        page.wait_for_function("() => document.getElementById('error').textContent.includes('has a personal link')")
        page.reload()  # the token is kept for this tab
        page.wait_for_selector("#annotators tbody tr[data-annotator='bob']")
        page.click("#forget-token")
        assert page.is_visible("#token-form")
        assert problems == []


@pytest.mark.parametrize("viewport", [(375, 667), (390, 844)])
def test_every_button_fits_a_phones_width(live_run, viewport):
    with chromium_page(viewport) as page:
        problems = open_page(page, f"{live_run.url}/?annotator=tester")
        width = viewport[0]
        assert page.evaluate("document.documentElement.scrollWidth") <= width  # no horizontal scrolling
        for selector in (".answer", "#undo", "#replay", ".speed", "#help summary"):
            for box in [element.bounding_box() for element in page.locator(selector).all()]:
                assert box is not None and box["width"] > 0
                assert 0 <= box["x"] and box["x"] + box["width"] <= width, (selector, box)
        assert page.locator(".answer").count() == 4
        clips = [page.locator(f"#video-{side}").bounding_box() for side in ("left", "right")]
        assert all(0 <= clip["x"] and clip["x"] + clip["width"] <= width and clip["width"] > 100 for clip in clips)
        wait_until_answerable(page)
        page.click(".answer[data-preference='equal']")
        assert wait_for_rows(live_run.db_file, 1) == [(live_run.pair_id, "tester", "equal")]
        assert problems == []
