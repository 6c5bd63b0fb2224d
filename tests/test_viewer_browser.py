"""The 3-D research view in a real browser: Debian's Chromium through Playwright, software WebGL.

Chromium renders WebGL with SwiftShader (``--use-angle=swiftshader --enable-unsafe-swiftshader``).
Two pages connect after the scene was built (so they get it late, from viser's state) and each
must show it: the screenshot of the 3-D canvas is not blank and shows the red goal and the cyan
subgoal spheres. ``DIPPER_SCREENSHOT=/path.png`` keeps the first page's screenshot.
"""

from __future__ import annotations

import io
import os
import queue
import shutil
import time

import numpy as np
import pytest
import torch

from app.viewer import RolloutPublisher
from app.viewer.view import ResearchView
from trainer.config import TrainConfig
from trainer.sac import SACConfig
from trainer.train import train

torch.set_num_threads(1)
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"]


def canvas_pixels(page) -> np.ndarray:
    from PIL import Image

    # software WebGL (SwiftShader's Vulkan in Chromium 156) takes seconds a frame on 2 cores
    shot = page.locator("canvas").first.screenshot(timeout=90_000)
    return np.asarray(Image.open(io.BytesIO(shot)).convert("RGB")).astype(int)


def marker_pixels(image: np.ndarray) -> tuple[int, int]:
    """How many pixels look like the goal (red) and like a subgoal (cyan)."""
    red, green, blue = image[..., 0], image[..., 1], image[..., 2]
    goal = (red > 150) & (green < 90) & (blue < 90)
    subgoal = (red < 90) & (green > 120) & (blue > 150)
    return int(goal.sum()), int(subgoal.sum())


def test_the_view_renders_the_scene_in_chromium(tmp_path):
    chromium = shutil.which("chromium")
    if chromium is None:
        pytest.skip("Debian's chromium is not installed (apt-get install -y chromium; .ci/run does it)")
    from playwright.sync_api import sync_playwright

    config = TrainConfig(
        run_dir=str(tmp_path / "run"), steps=225, teacher="none", segment_length=5, feedback_every=1,
        lower=SACConfig(hidden=32, layers=1, batch_size=32, buffer_episodes=10), higher_hidden=32, higher_layers=1,
        higher_batch_size=8, torch_threads=1, eval_every=0)
    rollouts = queue.Queue(maxsize=2)
    train(config, progress=False, on_episode=RolloutPublisher(rollouts, min_interval=0.0))
    view = ResearchView("maze", port=0, run_dir=tmp_path / "run")
    try:
        view.attach(rollouts)
        deadline = time.monotonic() + 20
        while view.shown is None:
            assert time.monotonic() < deadline, "the rollout never reached the view"
            time.sleep(0.05)
        view.playing = False  # a still scene for the screenshot
        view.server.initial_camera.position = (1.3, 0.75, 1.6)  # straight above the maze
        view.server.initial_camera.look_at = (1.3, 0.75, 0.4)
        view.server.initial_camera.up = (1.0, 0.0, 0.0)
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=chromium, headless=True, args=CHROMIUM_ARGS)
            try:
                pages = [browser.new_page(viewport={"width": 640, "height": 480}) for _ in range(2)]
                for page in pages:
                    page.goto(view.url(), wait_until="load")
                images = []
                for page in pages:
                    page.wait_for_selector("canvas", timeout=60_000)
                    deadline, image = time.monotonic() + 90, None
                    while True:  # wait for the scene: the markers show once the meshes arrived and drew
                        image = canvas_pixels(page)
                        goal, subgoal = marker_pixels(image)
                        if goal > 20 and subgoal > 20:
                            break
                        assert time.monotonic() < deadline, f"no scene in the canvas: goal {goal}, subgoal {subgoal} px"
                        time.sleep(1.0)
                    assert image.std() > 15, "the canvas is nearly one colour"
                    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 200
                    images.append(image)
                if os.environ.get("DIPPER_SCREENSHOT"):
                    pages[0].screenshot(path=os.environ["DIPPER_SCREENSHOT"])
                view.live.frame.visible = False  # the rollout's nodes made those pixels: without them they go
                deadline = time.monotonic() + 30
                while (changed := (np.abs(canvas_pixels(pages[0]) - images[0]).sum(-1) > 60).sum()) < 200:
                    assert time.monotonic() < deadline, f"hiding the rollout changed only {changed} px"
                    time.sleep(1.0)
                assert len(view.server.get_clients()) == 2  # both browsers connected at once
            finally:
                browser.close()
    finally:
        view.stop()


def test_a_label_given_in_the_3d_panel_is_stored_under_that_name(tmp_path):
    """In Chromium: type a name in the view's "Label in 3-D" panel, ask for a pair, answer it with the
    panel's button, undo it: the store holds the label under that name, then its retraction."""
    chromium = shutil.which("chromium")
    if chromium is None:
        pytest.skip("Debian's chromium is not installed (apt-get install -y chromium; .ci/run does it)")
    from playwright.sync_api import sync_playwright
    from test_viewer import app_on_loopback

    from app.main import create_app
    from app.settings import Settings
    from db import Store

    config = TrainConfig(
        run_dir=str(tmp_path / "run"), steps=225, teacher="none", segment_length=5, feedback_every=1,
        pairs_per_feedback=2, pairing="random", lower=SACConfig(hidden=32, layers=1, batch_size=32, buffer_episodes=10),
        higher_hidden=32, higher_layers=1, higher_batch_size=8, torch_threads=1, eval_every=0)
    train(config, progress=False)
    view = ResearchView("maze", port=0, run_dir=tmp_path / "run")
    app = create_app(Settings.for_run(tmp_path / "run", admin_token="t", render_clips=False))
    app.state.viewer = view
    store = Store.for_run(tmp_path / "run")
    try:
        with app_on_loopback(app) as url, sync_playwright() as playwright:
            view.enable_labelling(url)
            browser = playwright.chromium.launch(executable_path=chromium, headless=True, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": 1000, "height": 800})
                page.goto(view.url(), wait_until="load")
                name = page.locator("xpath=//*[normalize-space(text())='Your name']/following::input[1]")
                name.wait_for(timeout=90_000)
                name.fill("orbiting-olga")
                name.press("Enter")
                deadline = time.monotonic() + 30
                while view.labelling.name.value != "orbiting-olga":  # the panel sends the text to the server
                    assert time.monotonic() < deadline, "the typed name never reached the server"
                    time.sleep(0.1)
                page.get_by_role("button", name="Next pair to label").click()
                deadline = time.monotonic() + 30
                while view.pair_id is None:
                    assert time.monotonic() < deadline, f"no pair shown: {view.labelling.status.content}"
                    time.sleep(0.1)
                pair_id = view.pair_id
                left = page.get_by_role("button", name="Left (orange) is better")
                deadline = time.monotonic() + 30
                while left.is_disabled():
                    assert time.monotonic() < deadline, "the answers never woke up"
                    time.sleep(0.1)
                left.click()
                deadline = time.monotonic() + 30
                while not (labels := store.label_records()):
                    assert time.monotonic() < deadline, f"no label stored: {view.labelling.status.content}"
                    time.sleep(0.1)
                assert [(r.pair_id, r.annotator, r.preference) for r in labels] == [(pair_id, "orbiting-olga", "left")]
                page.get_by_role("button", name="Undo last answer").click()
                deadline = time.monotonic() + 30
                while not store.retracted_label_ids():
                    assert time.monotonic() < deadline, f"the undo was not stored: {view.labelling.status.content}"
                    time.sleep(0.1)
                assert store.retracted_label_ids() == {labels[0].id}
                # the panel stores the retraction first and then shows the undone pair again
                while view.pair_id != pair_id:
                    assert time.monotonic() < deadline, f"the undone pair is not shown again: {view.pair_id}"
                    time.sleep(0.1)
            finally:
                browser.close()
    finally:
        store.close()
        view.stop()
    assert app.state.internal_errors == 0
