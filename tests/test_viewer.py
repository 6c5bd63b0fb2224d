"""The 3-D research view: geometry sizes, live rollouts from a real training run, pairs, the serve wiring.

The scene is read back from the viser server itself: the handles the view moves and the server's
registry of scene nodes (``server.scene._handle_from_node_name``), which is what a browser that
connects gets. ``tests/test_viewer_browser.py`` opens the same view in Chromium.
"""

from __future__ import annotations

import contextlib
import io
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import mujoco
import numpy as np
import pytest
import torch
import trimesh
import viser
import viser.transforms as vtf
from PIL import Image

from trainer.legend import GOAL_RGBA, SUBGOAL_RGBA
from app.viewer import RolloutPublisher
from app.viewer.scene import ModelScene
from app.viewer.view import CAPTION_MERGE_DISTANCE, PAIR_RGB, ResearchView, Track, distance_rgb, rgb, subgoal_captions
from db import Store
from trainer.config import TrainConfig
from trainer.sac import SACConfig
from trainer.train import train

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parent.parent
K = 15  # the maze's subgoal period

MESH_VERTICES = np.array([[0.3, 0.1, 0.0], [0.5, 0.1, 0.0], [0.3, 0.4, 0.0], [0.3, 0.1, 0.2]])  # a tetrahedron, off-centre
GEOMS = {  # name: (XML attributes, half-extents along x, y, z of the geom in its frame)
    "box": ('type="box" size="0.1 0.2 0.3"', (0.1, 0.2, 0.3)),
    "sphere": ('type="sphere" size="0.05"', (0.05, 0.05, 0.05)),
    "capsule": ('type="capsule" size="0.04 0.1"', (0.04, 0.04, 0.14)),  # half-length + radius along z
    "cylinder": ('type="cylinder" size="0.06 0.15"', (0.06, 0.06, 0.15)),
}


def small_model() -> mujoco.MjModel:
    """Each shape twice: as a fixed geom of the world body (x = 0), and in a free body (x = 2)."""
    vertices = " ".join(f"{v:g}" for v in MESH_VERTICES.ravel())
    fixed, moving = [], []
    for i, (name, (attributes, _)) in enumerate(GEOMS.items()):
        fixed.append(f'<geom name="fixed_{name}" {attributes} pos="0 {i} 1" rgba="0.2 0.4 0.6 1"/>')
        moving.append(f'<body name="moving_{name}" pos="2 {i} 1"><freejoint/><geom {attributes} rgba="0.6 0.4 0.2 1"/></body>')
    xml = f"""<mujoco><asset><mesh name="tetra" vertex="{vertices}"/></asset><worldbody>
      {''.join(fixed)}<geom name="fixed_mesh" type="mesh" mesh="tetra" pos="0 5 1"/>
      {''.join(moving)}<body name="moving_mesh" pos="2 5 1"><freejoint/><geom type="mesh" mesh="tetra"/></body>
    </worldbody></mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


def fixed_instance_points(scene: ModelScene, geom_id: int) -> np.ndarray:
    """World-space vertices of one fixed geom as the scene draws it (its instance of a batched mesh)."""
    for group in scene.fixed_groups:
        if geom_id in group.geom_ids:
            i = list(group.geom_ids).index(geom_id)
            handle = group.handle
            rotation = vtf.SO3(handle.batched_wxyzs[i]).as_matrix()
            return (handle.vertices * handle.batched_scales[i]) @ rotation.T + handle.batched_positions[i]
    raise AssertionError(f"geom {geom_id} is not drawn")


def glb_points(handle) -> np.ndarray:
    """Vertices of a body's mesh as mjviser sent it (GLB bytes), in the body frame."""
    loaded = trimesh.load(io.BytesIO(handle.glb_data), file_type="glb", force="mesh")
    return np.asarray(loaded.vertices)


@pytest.fixture
def server():
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server
    server.stop()


def test_the_distance_scale_reads_by_lightness_alone():
    """Colour-blind safe: relative luminance rises strictly from 0 m to the scale's end (so the scale
    needs no hue to read), and distances past the end are drawn as the end."""
    from app.viewer.view import DISTANCE_SCALE

    colors = distance_rgb(np.linspace(0.0, DISTANCE_SCALE, 11)).astype(np.float64) / 255
    linear = np.where(colors <= 0.04045, colors / 12.92, ((colors + 0.055) / 1.055) ** 2.4)
    luminance = linear @ np.array([0.2126, 0.7152, 0.0722])
    assert np.all(np.diff(luminance) > 0) and luminance[-1] > 5 * luminance[0]
    np.testing.assert_array_equal(distance_rgb(np.array([DISTANCE_SCALE * 3])), distance_rgb(np.array([DISTANCE_SCALE])))
    assert distance_rgb(np.zeros((2, 3))).shape == (2, 3, 3)


def expand(caption: str) -> list[int]:
    """"1–3, 5" → [1, 2, 3, 5]."""
    numbers = []
    for run in caption.split(", "):
        first, _, last = run.partition("–")
        numbers += list(range(int(first), int(last or first) + 1))
    return numbers


def test_subgoal_numbers_never_print_over_each_other():
    """Subgoals at about one point share one caption; captions drawn stay CAPTION_MERGE_DISTANCE apart."""
    d = CAPTION_MERGE_DISTANCE
    points = np.array([[0, 0, 0], [0.3 * d, 0, 0], [0.6 * d, 0, 0], [5 * d, 0, 0], [0, 0.5 * d, 0], [5 * d, 0.2 * d, 0],
                       [10 * d, 0, 0]])
    assert subgoal_captions(points) == ["1–3, 5", "", "", "4, 6", "", "", "7"]
    assert subgoal_captions(np.zeros((15, 3))) == ["1–15"] + [""] * 14  # π_U at the goal all episode
    assert subgoal_captions(np.arange(4)[:, None] * np.array([[2 * d, 0, 0]])) == ["1", "2", "3", "4"]
    rng = np.random.default_rng(0)
    points = rng.uniform(0, 4 * d, (40, 3))
    captions = subgoal_captions(points)
    shown = points[[bool(c) for c in captions]]
    gaps = np.linalg.norm(shown[:, None] - shown[None], axis=-1)[np.triu_indices(len(shown), 1)]
    assert gaps.min() >= d and sorted(n for c in captions if c for n in expand(c)) == list(range(1, 41))


def test_geometry_sizes_match_the_mujoco_model(server):
    model = small_model()
    scene = ModelScene(server, model)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    for i, (name, (_, half)) in enumerate(GEOMS.items()):
        points = fixed_instance_points(scene, model.geom(f"fixed_{name}").id)
        np.testing.assert_allclose(points.max(0) - points.min(0), 2 * np.array(half), rtol=0.03, err_msg=name)
        np.testing.assert_allclose((points.max(0) + points.min(0)) / 2, [0, i, 1], atol=1e-6, err_msg=name)
        body = glb_points(server.scene._handle_from_node_name[f"/bodies/moving_{name}/group0"])
        np.testing.assert_allclose(body.max(0) - body.min(0), 2 * np.array(half), rtol=0.03, err_msg=name)
    sphere = fixed_instance_points(scene, model.geom("fixed_sphere").id)
    np.testing.assert_allclose(np.linalg.norm(sphere - [0, 1, 1], axis=1), 0.05, rtol=1e-5)  # every vertex on the sphere
    # a mesh is drawn from the model's vertex and face arrays: the XML's vertices, where the XML put them
    mesh = fixed_instance_points(scene, model.geom("fixed_mesh").id)
    np.testing.assert_allclose(np.unique(mesh.round(6), axis=0), np.unique((MESH_VERTICES + [0, 5, 1]).round(6), axis=0),
                               atol=1e-6)
    np.testing.assert_allclose(np.unique(glb_points(server.scene._handle_from_node_name["/bodies/moving_mesh/group0"])
                                         .round(5), axis=0), np.unique(MESH_VERTICES.round(5), axis=0), atol=1e-5)
    # bodies are placed from the physics state
    data.qpos[model.joint(model.body("moving_box").jntadr[0]).qposadr[0]:][:3] = [3.0, -1.0, 0.5]
    mujoco.mj_kinematics(model, data)
    scene.show_state(data)
    handle = server.scene._handle_from_node_name["/bodies/moving_box/group0"]
    np.testing.assert_allclose(handle.batched_positions[0], [3.0, -1.0, 0.5], atol=1e-6)


def test_fixed_geoms_follow_the_models_switches(server):
    model = small_model()
    scene = ModelScene(server, model)
    box = model.geom("fixed_box").id
    assert np.ptp(fixed_instance_points(scene, box), axis=0).max() > 0
    visible = np.ones(model.ngeom, bool)
    visible[box] = False
    colors = np.zeros((model.ngeom, 3), np.uint8)
    colors[box] = (1, 2, 3)
    scene.show_fixed(visible, colors)
    assert np.ptp(fixed_instance_points(scene, box), axis=0).max() == 0  # hidden: scale 0
    assert np.ptp(fixed_instance_points(scene, model.geom("fixed_sphere").id), axis=0).max() > 0
    group = next(g for g in scene.fixed_groups if box in g.geom_ids)
    assert tuple(group.handle.batched_colors[list(group.geom_ids).index(box)]) == (1, 2, 3)


def test_textured_fixed_geoms_keep_their_image_and_collision_geoms_are_not_drawn(server):
    """As MuJoCo draws them in the clips: a geom in group 4 (the kitchen's blue collision boxes) is not
    drawn; a box whose material has a one-image cube texture gets that image on each face (UVs spanning
    it once per face), and keeps it when show_fixed tints the others, while still hiding by scale 0."""
    pixels = np.zeros((4, 4, 3), np.uint8)
    pixels[:2] = (200, 30, 30)  # top rows red, bottom rows blue: the image's orientation shows
    pixels[2:] = (30, 30, 200)
    png = io.BytesIO()
    Image.fromarray(pixels).save(png, format="PNG")
    xml = """<mujoco><asset><texture name="metal" type="cube" file="metal.png"/>
      <material name="metal" texture="metal"/></asset><worldbody>
      <geom name="textured" type="box" size="0.1 0.2 0.3" material="metal"/>
      <geom name="plain" type="box" size="0.1 0.1 0.1" pos="1 0 0" rgba="0 1 0 1"/>
      <geom name="collision" type="box" size="0.1 0.1 0.1" pos="2 0 0" group="4" rgba="0.3 0.3 1 0.5"/>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml, {"metal.png": png.getvalue()})
    scene = ModelScene(server, model)
    textured, plain, collision = (model.geom(name).id for name in ("textured", "plain", "collision"))
    assert all(collision not in g.geom_ids for g in scene.fixed_groups)
    group = next(g for g in scene.fixed_groups if textured in g.geom_ids)
    assert group.textured and not next(g for g in scene.fixed_groups if plain in g.geom_ids).textured
    drawn = trimesh.load(io.BytesIO(group.handle.glb_data), file_type="glb", force="mesh")
    image = np.asarray(drawn.visual.material.baseColorTexture.convert("RGB"))
    np.testing.assert_array_equal(image, pixels)  # the file's image, its rows the right way up
    uv = np.asarray(drawn.visual.uv)
    assert uv.min() == pytest.approx(0.0, abs=1e-6) and uv.max() == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(np.ptp(drawn.vertices, axis=0), [0.2, 0.4, 0.6], rtol=1e-5)  # its size, as before
    side = np.repeat(drawn.face_normals[:, 0] > 0.9, 3)  # the +x face's corners: the image's top up (v = 1 at z max)
    corners = drawn.vertices[drawn.faces.ravel()][side]
    np.testing.assert_allclose(uv[drawn.faces.ravel()][side][:, 1], (corners[:, 2] + 0.3) / 0.6, atol=1e-6)
    visible = np.ones(model.ngeom, bool)
    visible[textured] = False
    scene.show_fixed(visible, np.full((model.ngeom, 3), 7, np.uint8))
    assert np.all(group.handle.batched_scales == 0)
    assert tuple(next(g for g in scene.fixed_groups if plain in g.geom_ids).handle.batched_colors[0]) == (7, 7, 7)


# ---- a real training run --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Three maze episodes of a tiny DIPPER run, each recorded and sent through the real publisher."""
    run_dir = tmp_path_factory.mktemp("viewer") / "run"
    config = TrainConfig(
        run_dir=str(run_dir), steps=3 * 225, teacher="none", segment_length=5, feedback_every=1, pairs_per_feedback=3,
        lower=SACConfig(hidden=32, layers=1, batch_size=32, buffer_episodes=10), higher_hidden=32, higher_layers=1,
        higher_batch_size=8, torch_threads=1, eval_every=0, log_every=1)
    live, full = queue.Queue(maxsize=10), queue.Queue(maxsize=1)
    publishers = [RolloutPublisher(live, min_interval=0.0), RolloutPublisher(full, min_interval=0.0)]
    episodes = []

    def on_episode(trainer, episode):
        episodes.append(episode)
        for publisher in publishers:
            publisher(trainer, episode)

    trainer = train(config, progress=False, on_episode=on_episode)
    return {"run_dir": run_dir, "episodes": episodes, "queue": live, "publishers": publishers, "trainer": trainer}


def test_the_publisher_never_blocks_and_drops_when_full(trained):
    live, full = trained["publishers"]
    assert (live.sent, live.dropped) == (3, 0)
    assert (full.sent, full.dropped) == (1, 2)  # nobody read it: the trainer went on
    throttled = RolloutPublisher(queue.Queue(), min_interval=3600.0)
    for episode in trained["episodes"]:
        throttled(trained["trainer"], episode)
    assert (throttled.sent, throttled.dropped, throttled.queue.qsize()) == (1, 0, 1)  # one per interval


@pytest.fixture
def view(trained):
    view = ResearchView("maze", port=0, run_dir=trained["run_dir"])
    yield view
    view.stop()


def wait_until(predicate, timeout=20.0, what="condition"):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_the_arm_is_cut_away_until_asked_for(view):
    """The arm above the gripper (the env's see-through geoms, hidden in the clips too) is hidden so
    it never covers the maze; "Show the arm" brings it back; the gripper itself always shows."""
    arm = {int(view.unwrapped.model.geom_bodyid[g]) for g in view.see_through}
    groups = view.scene.bodies._mesh_groups
    arm_groups = [g for g in groups if set(g.body_ids.tolist()) <= arm]
    gripper = view.unwrapped._gripper_body
    assert arm_groups and all(not g.handle.visible for g in arm_groups)
    assert any(gripper in g.body_ids.tolist() and g.handle.visible for g in groups)
    view.show_arm.value = True
    wait_until(lambda: all(g.handle.visible for g in arm_groups), what="the arm shown")
    view.show_arm.value = False
    wait_until(lambda: not any(g.handle.visible for g in arm_groups), what="the arm cut away again")


def test_live_rollout_puts_goal_subgoals_path_and_distances_in_the_scene(trained, view):
    view.playing = False
    view.attach(trained["queue"])
    wait_until(lambda: view.shown is not None and view.shown.episode == 3, what="the third episode in the view")
    episode = trained["episodes"][-1]
    nodes = view.server.scene._handle_from_node_name
    assert nodes["/live"].visible and not nodes["/pair/left"].visible
    np.testing.assert_allclose(nodes["/live/goal"].position, episode.desired_goal, atol=1e-6)
    assert tuple(nodes["/live/goal"].color) == rgb(GOAL_RGBA)
    assert len(episode.subgoals) == 15
    captions = subgoal_captions(episode.subgoals)
    for i, subgoal in enumerate(episode.subgoals):
        sphere = nodes[f"/live/subgoals/{i}"]
        np.testing.assert_allclose(sphere.position, subgoal, atol=1e-6)
        assert sphere.visible and tuple(sphere.color) == rgb(SUBGOAL_RGBA)
        label = nodes[f"/live/subgoals/{i}/label"]
        assert label.visible == bool(captions[i]) and (label.text == captions[i] or not captions[i])
    shown = [i for i, c in enumerate(captions) if c]  # every subgoal's number is in exactly one shown caption
    assert shown[0] == 0 and sorted(n for i in shown for n in expand(captions[i])) == list(range(1, 16))
    path = nodes["/live/path"].points
    np.testing.assert_allclose(path[:, 0], episode.achieved[:-1], atol=1e-6)
    np.testing.assert_allclose(path[:, 1], episode.achieved[1:], atol=1e-6)
    distances = nodes["/live/distances"]
    reached = episode.achieved[K::K]
    np.testing.assert_allclose(distances.points[:, 0], episode.subgoals, atol=1e-6)
    np.testing.assert_allclose(distances.points[:, 1], reached, atol=1e-6)
    lengths = np.linalg.norm(distances.points[:, 1] - distances.points[:, 0], axis=1)
    assert lengths.mean() == pytest.approx(episode.subgoal_distance(K), rel=1e-5)  # Fig. 3/4's measure
    np.testing.assert_array_equal(distances.colors[:, 0], distance_rgb(lengths))
    assert len(set(map(tuple, distances.colors[:, 0]))) > 1 or lengths.std() < 0.01
    # the three episodes are in the picker, newest first
    assert view.episode_picker.options[0].startswith("episode 3 ") and len(view.episode_picker.options) == 3
    # the arm replays the episode: at the last step the gripper is where the physics state puts it
    view._set_step(len(episode.achieved) - 1)
    env = view.unwrapped
    env.set_replay_state(episode.context, episode.desired_goal, episode.replay_states[-1])
    gripper = env.model.body("robot0:gripper_link").id
    handle = nodes["/bodies/robot0:gripper_link/group0"]
    np.testing.assert_allclose(handle.batched_positions[0], env.data.xpos[gripper], atol=1e-5)
    # this episode's walls: a wall block is drawn exactly where the maze has a wall
    walls = [g for g in view.scene.fixed_groups if "wall" in g.handle.name]
    assert len(walls) == 1
    drawn = walls[0].handle.batched_scales[:, 0] > 0
    np.testing.assert_array_equal(drawn, episode.context.astype(bool))


@pytest.mark.parametrize("algo", ["hac", "raps", "dac"])
def test_the_baselines_rollouts_show_their_own_subgoals(algo, tmp_path):
    """Issue 13's baselines in the view: a live HAC, RAPS or DAC episode puts its goal and each of its
    own subgoals (HAC's higher SAC's point, RAPS's reach target, DAC's clipped g*) in the scene."""
    config = TrainConfig(
        run_dir=str(tmp_path / algo), algo=algo, steps=225, teacher="none", segment_length=5,
        lower=SACConfig(hidden=32, layers=1, batch_size=32, buffer_episodes=10), higher_hidden=32, higher_layers=1,
        higher_batch_size=8, torch_threads=1, eval_every=0, log_every=1)
    live, episodes = queue.Queue(maxsize=4), []

    def on_episode(trainer, episode):
        episodes.append(episode)
        RolloutPublisher(live, min_interval=0.0)(trainer, episode)

    train(config, progress=False, on_episode=on_episode)
    view = ResearchView("maze", port=0, run_dir=tmp_path / algo)
    try:
        view.playing = False
        view.attach(live)
        wait_until(lambda: view.shown is not None, what=f"the {algo} episode in the view")
        episode = episodes[-1]
        nodes = view.server.scene._handle_from_node_name
        np.testing.assert_allclose(nodes["/live/goal"].position, episode.desired_goal, atol=1e-6)
        assert len(episode.subgoals) == 15
        for i, subgoal in enumerate(episode.subgoals):
            np.testing.assert_allclose(nodes[f"/live/subgoals/{i}"].position, subgoal, atol=1e-6)
        spread = np.ptp(np.asarray(episode.subgoals), axis=0).max()
        assert (spread < 1e-6) == (algo == "dac")  # DAC has no higher level: g* at every step
    finally:
        view.stop()


def test_figures_and_curves_come_from_the_run_folder(trained, view):
    view.refresh_figures()
    assert "env steps **675**" in view.figures.content and "episodes **3**" in view.figures.content
    steps, distance = view.distance_plot.data
    np.testing.assert_allclose(steps, [225, 450, 675])
    expected = [episode.subgoal_distance(K) for episode in trained["episodes"]]
    np.testing.assert_allclose(distance, expected, rtol=1e-5)  # log_every=1: one episode per row


def test_pair_shows_both_segments_as_ghost_trajectories_in_sync(trained, view):
    store = Store.for_run(trained["run_dir"])
    try:
        pair_id = 1
        left, right = (store.segment(i) for i in store.pair(pair_id))
    finally:
        store.close()
    view.playing = False
    view.show_pair(pair_id, left, right)
    nodes = view.server.scene._handle_from_node_name
    assert view.mode == "pair" and not view.follow.value
    assert not nodes["/live"].visible and nodes["/pair/left"].visible and nodes["/pair/right"].visible
    steps = left.num_steps * K + 1
    assert view.slider.max == steps - 1
    for side, segment in (("left", left), ("right", right)):
        assert tuple(nodes[f"/pair/{side}/subgoals/0"].color) == PAIR_RGB[side]
        np.testing.assert_allclose(nodes[f"/pair/{side}/subgoals/{segment.num_steps - 1}"].position,
                                   segment.subgoals[-1], atol=1e-6)
        np.testing.assert_allclose(nodes[f"/pair/{side}/path"].points[0, 0], segment.achieved[0, 0], atol=1e-6)
        np.testing.assert_allclose(nodes[f"/pair/{side}/path"].points[-1, 1], segment.achieved[-1, -1], atol=1e-6)
    view._set_step(K + 3)  # the slider's step moves both ghosts: step 3 of the second subgoal of each
    for side, segment in (("left", left), ("right", right)):
        np.testing.assert_allclose(nodes[f"/pair/{side}/ghost"].position, segment.achieved[1, 3], atol=1e-6)
        assert nodes[f"/pair/{side}/subgoals/1"].scale != nodes[f"/pair/{side}/subgoals/0"].scale
    # walls in one maze only are tinted with that side's colour
    walls = next(g for g in view.scene.fixed_groups if "wall" in g.handle.name)
    only_left = left.context.astype(bool) & ~right.context.astype(bool)
    if only_left.any():
        assert tuple(walls.handle.batched_colors[np.argmax(only_left)]) == PAIR_RGB["left"]
    np.testing.assert_array_equal(walls.handle.batched_scales[:, 0] > 0,
                                  left.context.astype(bool) | right.context.astype(bool))
    track = Track.from_segment(left)
    assert track.steps == steps and np.allclose(track.reached, left.achieved[:, -1])
    view.follow.value = True  # back to live
    view.show_live()
    assert view.mode == "live"


def test_the_api_shows_a_pair_in_the_view(trained, view):
    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.settings import Settings

    app = create_app(Settings.for_run(trained["run_dir"], admin_token="t", render_clips=False))
    with TestClient(app, base_url="http://127.0.0.1") as client:
        assert client.get("/api/viewer").json() == {"running": False, "port": None, "mode": None, "pair_id": None}
        assert client.post("/api/viewer/pairs/1").status_code == 503
        app.state.viewer = view
        assert client.get("/api/viewer").json()["port"] == view.port
        assert client.post("/api/viewer/pairs/999").status_code == 404
        answer = client.post("/api/viewer/pairs/2")
        assert answer.status_code == 200, answer.text
        assert answer.json() == {"running": True, "port": view.port, "mode": "pair", "pair_id": 2}
    assert view.pair_id == 2


@contextlib.contextmanager
def app_on_loopback(app):
    """``app`` under uvicorn on a free loopback port, in a thread; yields its URL."""
    import uvicorn

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on", timeout_graceful_shutdown=3))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    wait_until(lambda: server.started, timeout=60.0, what="uvicorn")
    try:
        yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)
        sock.close()


def test_the_label_panel_answers_through_the_api_and_undoes(trained, view):
    """The "Label in 3-D" panel leases a pair, shows it, stores the answer under the typed name
    through the app's own API (real HTTP) and undoes it; the API's refusals reach the panel."""
    from app.main import create_app
    from app.settings import Settings

    app = create_app(Settings.for_run(trained["run_dir"], admin_token="t", render_clips=False, undo_seconds=600))
    app.state.viewer = view
    with app_on_loopback(app) as url:
        view.enable_labelling(url)
        panel = view.labelling
        assert all(button.disabled for button in panel.answers.values())  # live mode: nothing to answer
        panel.next_pair()
        assert "your name" in panel.status.content.lower() and view.mode == "live"
        panel.name.value = "rita"
        panel.next_pair()
        pair_id = view.pair_id
        assert view.mode == "pair" and pair_id is not None and f"Pair **{pair_id}**" in panel.status.content
        assert not any(button.disabled for button in panel.answers.values())
        panel.answer("left")
        store = Store.for_run(trained["run_dir"])
        try:
            labels = store.label_records(include_retracted=True)
            assert [(r.pair_id, r.annotator, r.preference) for r in labels] == [(pair_id, "rita", "left")]
            assert labels[0].shown_at is not None  # the lease the panel took gave the showing time
            assert view.pair_id != pair_id and not panel.undo_button.disabled  # the next pair is up
            assert panel.status.content.startswith(f"Stored **left** for pair {pair_id} as rita.")
            panel.undo()
            assert view.pair_id == pair_id and "Undone" in panel.status.content
            assert store.retracted_label_ids() == {labels[0].id} and panel.undo_button.disabled
            panel.answer("right")  # answered anew
            panel.name.value = "x" * 200  # the API's 422 reaches the panel
            panel.next_pair()
            assert "128" in panel.status.content
            assert [(r.annotator, r.preference) for r in store.label_records()] == [("rita", "right")]
        finally:
            store.close()
    assert app.state.internal_errors == 0


# ---- dipper serve -----------------------------------------------------------------------------

SMALL = ["--lower.hidden", "32", "--lower.layers", "1", "--lower.batch-size", "32", "--lower.buffer-episodes", "10",
         "--higher-hidden", "32", "--higher-layers", "1", "--segment-length", "5", "--eval-every", "0",
         "--torch-threads", "1"]


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def serve(run_dir: Path, port: int, viser_port: int):
    process = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--run-dir", str(run_dir), "--port", str(port),
         "--viser-port", str(viser_port), *SMALL],
        cwd=ROOT, env={**os.environ, "DIPPER_ADMIN_TOKEN": "t"}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True, start_new_session=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(process.stdout), daemon=True).start()
    deadline = time.monotonic() + 90
    while True:
        assert process.poll() is None, "".join(lines)
        assert time.monotonic() < deadline, "dipper serve did not answer /api/health within 90 s"
        try:
            if httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=1).status_code == 200:
                return process, lines
        except httpx.TransportError:
            time.sleep(0.3)


def stop(process) -> None:
    os.killpg(process.pid, signal.SIGTERM)
    try:
        process.wait(timeout=15)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait(timeout=10)


@pytest.mark.slow
def test_serve_says_when_the_viser_port_is_busy_and_keeps_the_labelling_page(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        viser_port, port = busy.getsockname()[1], free_port()
        process, lines = serve(tmp_path / "run", port, viser_port)
        try:
            wait_until(lambda: any("3-D view" in line for line in lines), what="the 3-D view line")
            line = next(line for line in lines if "3-D view" in line)
            assert f"dipper: 3-D view not started: port {viser_port} busy (" in line
            assert "pick another with --viser-port" in line
            assert httpx.get(f"http://127.0.0.1:{port}/").status_code == 200
            assert httpx.get(f"http://127.0.0.1:{port}/api/viewer").json()["running"] is False
        finally:
            stop(process)


@pytest.mark.slow
def test_serve_runs_the_view_with_live_rollouts_and_pairs(tmp_path):
    viser_port, port = free_port(), free_port()
    process, lines = serve(tmp_path / "run", port, viser_port)
    try:
        assert httpx.get(f"http://127.0.0.1:{port}/api/viewer").json()["port"] == viser_port
        assert "<html" in httpx.get(f"http://127.0.0.1:{viser_port}/").text.lower()
        assert any(f"3-D research view http://127.0.0.1:{viser_port}/" in line for line in lines)
        pair = None
        deadline = time.monotonic() + 120
        while pair is None:
            assert time.monotonic() < deadline, "no pair within 120 s"
            response = httpx.get(f"http://127.0.0.1:{port}/api/pairs/next", params={"annotator": "a"})
            pair = response.json() if response.status_code == 200 else time.sleep(1)
        shown = httpx.post(f"http://127.0.0.1:{port}/api/viewer/pairs/{pair['pair_id']}").json()
        assert shown == {"running": True, "port": viser_port, "mode": "pair", "pair_id": pair["pair_id"]}
    finally:
        stop(process)


# ---- the other tasks ------------------------------------------------------------------------------

@pytest.mark.parametrize("env_name, body", [("push", "object0"), ("pick_and_place", "object0"),
                                            ("kitchen", "microdoorroot")])
def test_every_task_draws_its_scene_and_a_demonstration(env_name, body):
    """Push, pick and place, kitchen: the scripted demonstration as a live rollout. Goals and subgoals
    are drawn at their first three coordinates (the kitchen's fourth, the door's arc, is not a place),
    the moving body the task is about is where the replayed physics state puts it."""
    from trainer.demos import record_demo
    from trainer.tasks import TASKS

    from app.viewer.rollouts import LiveRollout
    from app.viewer.view import initial_camera, xyz

    task = TASKS[env_name]
    demo = record_demo(env_name)
    k = task.subgoal_period
    subgoals = demo.achieved[k::k][: task.episode_steps // k] + 0.01  # stand-ins: just off where it went
    rollout = LiveRollout(env=env_name, episode=1, env_steps=len(demo.action), subgoal_period=k, context=demo.context,
                          desired_goal=demo.desired_goal, subgoals=subgoals, achieved=demo.achieved,
                          replay_states=demo.replay_states, success=demo.success)
    view = ResearchView(env_name, port=0)
    try:
        view.playing = False
        view.push(rollout)
        nodes = view.server.scene._handle_from_node_name
        assert nodes["/live"].visible
        np.testing.assert_allclose(nodes["/live/goal"].position, demo.desired_goal[:3], atol=1e-6)
        for i, subgoal in enumerate(subgoals):
            np.testing.assert_allclose(nodes[f"/live/subgoals/{i}"].position, subgoal[:3], atol=1e-6)
        np.testing.assert_allclose(nodes["/live/path"].points[:, 1], xyz(demo.achieved[1:]), atol=1e-6)
        lengths = np.linalg.norm(subgoals - demo.achieved[k::k][: len(subgoals)], axis=-1)
        np.testing.assert_array_equal(nodes["/live/distances"].colors[:, 0], distance_rgb(lengths))
        # the last step of the demonstration: its block (its door) where the physics state has it
        view._set_step(len(demo.achieved) - 1)
        env = view.unwrapped
        env.set_replay_state(demo.context, demo.desired_goal, demo.replay_states[-1])
        body_id = env.model.body(body).id
        groups = [name for name in nodes if name.startswith(f"/bodies/{body}/group")
                  and hasattr(nodes[name], "batched_positions") and nodes[name].visible]
        assert groups, f"{body} is not drawn"
        for name in groups:
            np.testing.assert_allclose(nodes[name].batched_positions[0], env.data.xpos[body_id], atol=1e-5, err_msg=name)
        # the viser camera starts where the clips look from, a little further back
        position, look_at = initial_camera(env.camera)
        np.testing.assert_allclose(view.server.initial_camera.look_at, look_at, atol=1e-6)
        assert np.linalg.norm(position - look_at) == pytest.approx(1.3 * env.camera.distance, rel=1e-6)
    finally:
        view.stop()
