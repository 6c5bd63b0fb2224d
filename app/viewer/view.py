"""The 3-D research view: what the higher level asks of the lower level, in the MuJoCo scene.

``ResearchView`` owns a ``viser.ViserServer``. It draws the environment (``ModelScene``), the
latest live rollout from the trainer (desired goal, numbered subgoal spheres, the achieved path,
and per subgoal a segment from g_t to the achieved goal k steps later, coloured by that distance:
the paper's subgoal distance of Fig. 3/4), and, on request from the labelling page, one pair of
segments as two coloured ghost trajectories scrubbed together by one time slider; with
``enable_labelling``, a panel to answer that pair (``app.viewer.labelling``).

Every node is created once and then updated in place inside ``server.atomic()``; viser keeps the
latest state of each node, so a browser that connects late gets the current scene, and every
connected browser sees the same one. Rollouts arrive through a queue (``attach``), consumed by a
thread of this process; a playback thread replays the shown episode in real time (``PLAYBACK_FPS``),
and does nothing while no browser is connected.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import queue
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import viser

from trainer.legend import GOAL_RGBA, SUBGOAL_RGBA
from app.viewer.labelling import LabellingPanel
from app.viewer.rollouts import LiveRollout
from app.viewer.scene import ModelScene, geom_rgba
from db import Segment
from trainer.status import read_status
from trainer.tasks import TASKS

PLAYBACK_FPS = 12.5
"""Frames per second sent while replaying; each frame advances ``STEPS_PER_FRAME`` env steps."""
STEPS_PER_FRAME = 2
"""With 12.5 frames/s: real time (an env step is 0.04 s), at half the view's CPU of 25 frames/s."""
RECENT_EPISODES = 20
"""Live rollouts kept for the episode picker."""
DISTANCE_SCALE = 0.1
"""Subgoal distance (m) drawn at the scale's far end, bright yellow; 0 is dark blue (two maze cells: clearly missed)."""
DISTANCE_COLORMAP = "cividis"
"""matplotlib's colour-vision-deficiency-optimised map (Nuñez et al., 2018): its lightness rises
steadily from 0 m to DISTANCE_SCALE, so the scale reads the same with any colour vision (red to
green did not)."""
FIGURES_EVERY = 5.0
"""Seconds between two reads of the run's status.json and metrics.csv."""
GOAL_RADIUS = 0.02  # the maze's target0 site
SUBGOAL_RADIUS = 0.012
GHOST_RADIUS = 0.018
ACTIVE_SUBGOAL_SCALE = 1.6
"""The subgoal being chased at the slider's step is drawn this much larger."""
CAPTION_MERGE_DISTANCE = 2.5 * SUBGOAL_RADIUS
"""Subgoals closer than this (m) to an earlier captioned one share its caption ("1–3, 7"), so the
numbers never print over each other where π_U proposes about the same point again and again."""
PATH_RGB = (40, 40, 40)
PAIR_RGB = {"left": (255, 140, 0), "right": (150, 60, 220)}
"""The two segments of a pair: orange (left, segment 1) and purple (right, segment 2)."""


class ViewerPortBusy(RuntimeError):
    """viser could not listen on the requested port."""


def rgb(rgba: tuple[float, ...]) -> tuple[int, int, int]:
    return tuple(int(round(255 * min(max(c, 0.0), 1.0))) for c in rgba[:3])  # type: ignore[return-value]


def xyz(points: np.ndarray) -> np.ndarray:
    """Where goals and subgoals are drawn: their first three coordinates, a point in metres.

    The maze, push and pick and place goals are exactly that (a ball or block position); the
    kitchen's are the end effector's position and, fourth, the door's arc length, which is left out
    of the drawing (it is in the distances, the episode's text and the arm's replayed door)."""
    return np.asarray(points, np.float32)[..., :3]


def initial_camera(camera: mujoco.MjvCamera, zoom_out: float = 1.3) -> tuple[np.ndarray, np.ndarray]:
    """A free ``MjvCamera`` (the env's clip camera) as viser's (position, look-at), ``zoom_out`` further back.

    MuJoCo's free camera sits ``distance`` behind ``lookat`` along its forward direction
    (cos el cos az, cos el sin az, sin el), azimuth and elevation in degrees."""
    azimuth, elevation = np.radians(camera.azimuth), np.radians(camera.elevation)
    forward = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    look_at = np.array(camera.lookat, np.float64)
    return look_at - zoom_out * camera.distance * forward, look_at


def distance_rgb(distance: np.ndarray) -> np.ndarray:
    """(…, 3) uint8: ``DISTANCE_COLORMAP`` from 0 m (dark blue) to DISTANCE_SCALE and beyond (yellow)."""
    from matplotlib import colormaps

    x = np.clip(np.asarray(distance, np.float64) / DISTANCE_SCALE, 0.0, 1.0)
    return (colormaps[DISTANCE_COLORMAP](x)[..., :3] * 255).round().astype(np.uint8)


def number_ranges(numbers: list[int]) -> str:
    """Ascending integers as runs: [1, 2, 3, 5, 7, 8] → "1–3, 5, 7–8"."""
    runs: list[list[int]] = []
    for n in numbers:
        if runs and n == runs[-1][-1] + 1:
            runs[-1].append(n)
        else:
            runs.append([n])
    return ", ".join(str(r[0]) if len(r) == 1 else f"{r[0]}–{r[-1]}" for r in runs)


def subgoal_captions(points: np.ndarray, within: float = CAPTION_MERGE_DISTANCE) -> list[str]:
    """One caption per subgoal (numbered from 1, in order) such that no two captions are drawn
    closer than ``within``: a subgoal that near an earlier captioned one adds its number to that
    caption and gets an empty one. ``points``: (H, 3)."""
    points = np.asarray(points, np.float64)
    members: dict[int, list[int]] = {}  # captioned subgoal -> the numbers its caption carries
    for i, point in enumerate(points):
        near = next((a for a in members if np.linalg.norm(points[a] - point) < within), None)
        members.setdefault(i if near is None else near, []).append(i + 1)
    return [number_ranges(members[i]) if i in members else "" for i in range(len(points))]


@dataclasses.dataclass
class Track:
    """One trajectory to draw: the goal, subgoals, the path, the reached points and physics states."""

    desired_goal: np.ndarray  # (G,)
    subgoals: np.ndarray  # (H, G)
    achieved: np.ndarray  # (T + 1, G) the path, one point per env step
    reached: np.ndarray  # (H, G) achieved goal k steps after each subgoal
    subgoal_steps: np.ndarray  # (H,) the env step at which each subgoal was set
    context: np.ndarray
    replay_states: np.ndarray  # (T + 1, Q)

    @classmethod
    def from_rollout(cls, rollout: LiveRollout) -> "Track":
        k = rollout.subgoal_period
        return cls(rollout.desired_goal, rollout.subgoals, rollout.achieved, rollout.reached,
                   np.arange(len(rollout.subgoals)) * k, rollout.context, rollout.replay_states)

    @classmethod
    def from_segment(cls, segment: Segment) -> "Track":
        """A segment's (L, k + 1) windows flattened to one path of L·k + 1 steps."""
        length, window = segment.achieved.shape[:2]
        k = window - 1
        path = np.concatenate([segment.achieved[:, :k].reshape(-1, segment.achieved.shape[-1]),
                               segment.achieved[-1:, k]])
        states = np.concatenate([segment.replay_states[:, :k].reshape(-1, segment.replay_states.shape[-1]),
                                 segment.replay_states[-1:, k]])
        return cls(segment.desired_goal, segment.subgoals, path, segment.achieved[:, k], np.arange(length) * k,
                   segment.context, states)

    @property
    def distances(self) -> np.ndarray:
        return np.linalg.norm(self.subgoals - self.reached, axis=-1)

    @property
    def steps(self) -> int:
        return len(self.achieved)


class TrackNodes:
    """The scene nodes of one trajectory under ``root``, created once and moved in place.

    ``goal``, ``subgoals/{i}`` (numbered spheres, captioned by ``subgoal_captions``), ``path`` (the
    achieved path as line segments), ``distances`` (subgoal → achieved goal k steps later, coloured by distance),
    ``reached`` (those achieved points) and ``ghost`` (where the gripper is at the slider's step).
    """

    def __init__(self, server: viser.ViserServer, root: str, subgoal_rgb: tuple[int, int, int],
                 path_rgb: tuple[int, int, int], ghost_rgb: tuple[int, int, int], goal_label: str = "goal") -> None:
        self.server, self.root = server, root
        self.subgoal_rgb, self.path_rgb = subgoal_rgb, path_rgb
        scene = server.scene
        self.frame = scene.add_frame(root, show_axes=False)
        self.goal = scene.add_icosphere(f"{root}/goal", radius=GOAL_RADIUS, color=rgb(GOAL_RGBA), opacity=0.8)
        self.goal_label = scene.add_label(f"{root}/goal/label", goal_label, position=(0.0, 0.0, 0.035))
        self.path = scene.add_line_segments(f"{root}/path", np.zeros((1, 2, 3)), path_rgb, thickness=0.004)
        self.distances = scene.add_line_segments(f"{root}/distances", np.zeros((1, 2, 3)), (0, 200, 0), thickness=0.003)
        self.reached = scene.add_point_cloud(f"{root}/reached", np.zeros((1, 3)), (0, 0, 0), point_size=0.008,
                                             point_shape="circle")
        self.ghost = scene.add_icosphere(f"{root}/ghost", radius=GHOST_RADIUS, color=ghost_rgb, opacity=0.45)
        self.subgoals: list[viser.IcosphereHandle] = []
        self.labels: list[viser.LabelHandle] = []
        self.track: Track | None = None
        self.active = -1  # the subgoal drawn larger

    def _ensure(self, count: int) -> None:
        while len(self.subgoals) < count:
            i = len(self.subgoals)
            self.subgoals.append(self.server.scene.add_icosphere(
                f"{self.root}/subgoals/{i}", radius=SUBGOAL_RADIUS, color=self.subgoal_rgb, opacity=0.9))
            self.labels.append(self.server.scene.add_label(
                f"{self.root}/subgoals/{i}/label", str(i + 1), position=(0.0, 0.0, 0.02)))

    def show(self, track: Track) -> None:
        """Move every node to ``track`` (call inside ``server.atomic()``)."""
        self.track = track
        count = len(track.subgoals)
        self._ensure(count)
        for sphere in self.subgoals:
            sphere.scale = 1.0
        self.active = -1
        self.goal.position = xyz(track.desired_goal)
        subgoals, achieved, reached = xyz(track.subgoals), xyz(track.achieved), xyz(track.reached)
        captions = subgoal_captions(subgoals)
        for i, (sphere, label) in enumerate(zip(self.subgoals, self.labels)):
            sphere.visible = i < count
            if i < count:
                sphere.position = subgoals[i]
                label.visible = bool(captions[i])
                if captions[i]:
                    label.text = captions[i]
        self.path.points = np.stack([achieved[:-1], achieved[1:]], axis=1)
        self.distances.points = np.stack([subgoals, reached], axis=1)
        self.distances.colors = np.repeat(distance_rgb(track.distances)[:, None], 2, axis=1)
        self.reached.points = reached
        self.reached.colors = distance_rgb(track.distances)
        self.set_step(0)

    def set_step(self, step: int) -> None:
        """The ghost at the path's ``step``; the subgoal being chased then drawn larger."""
        if self.track is None:
            return
        step = min(step, self.track.steps - 1)
        self.ghost.position = xyz(self.track.achieved[step])
        active = min(int(np.searchsorted(self.track.subgoal_steps, step, side="right")) - 1, len(self.track.subgoals) - 1)
        if active != self.active:
            if 0 <= self.active < len(self.subgoals):
                self.subgoals[self.active].scale = 1.0
            self.subgoals[active].scale = ACTIVE_SUBGOAL_SCALE
            self.active = active


class ResearchView:
    """The viser server of one run: the scene, live rollouts, pair inspection and the GUI panel."""

    def __init__(self, env: str, *, host: str = "127.0.0.1", port: int = 8080, run_dir: Path | None = None,
                 playback_fps: float = PLAYBACK_FPS) -> None:
        self.server = viser.ViserServer(host=host, port=port, label="dipper · 3-D research view", verbose=False)
        if port and self.server.get_port() != port:  # viser moves to the next free port by itself
            self.server.stop()
            raise ViewerPortBusy(f"port {port} is busy")
        self.host, self.port = host, self.server.get_port()
        self.env_name = env
        self.run_dir = run_dir
        self.env = TASKS[env].make()
        self.env.reset(seed=0)
        self.unwrapped = self.env.unwrapped
        if hasattr(self.unwrapped, "use_clip_geometry"):  # the kitchen arm's light meshes, as in the clips
            self.unwrapped.use_clip_geometry()
        self.playback_fps = playback_fps
        self.lock = threading.RLock()  # one writer of the scene at a time (consumer, playback, GUI, API)
        self.stop_event = threading.Event()
        self.recent: deque[LiveRollout] = deque(maxlen=RECENT_EPISODES)
        self.mode = "live"  # or "pair"
        self.shown: LiveRollout | None = None
        self.pair_id: int | None = None
        self.tracks: dict[str, Track] = {}
        self.step = 0
        self.robot_scene: Track | None = None  # the track whose scene the view's env holds
        self.playing = True
        self.robot_follows = "left"
        self.last_figures = 0.0
        self.metrics_mtime = 0.0
        self.curve_lines: list[str] = []  # the figures read from metrics.csv, kept between reads
        self.labelling: LabellingPanel | None = None  # enable_labelling: answers given in the panel

        self.server.scene.set_up_direction("+z")
        position, look_at = initial_camera(self.unwrapped.camera)  # the clips' view, from a little further back
        self.server.initial_camera.position = tuple(position)
        self.server.initial_camera.look_at = tuple(look_at)
        self.see_through = sorted(getattr(self.unwrapped, "_see_through", ()))  # the arm above the gripper
        with self.server.atomic():
            self.scene = ModelScene(self.server, self.unwrapped.model)
            self.live = TrackNodes(self.server, "/live", rgb(SUBGOAL_RGBA), PATH_RGB, rgb(SUBGOAL_RGBA))
            self.pair = {side: TrackNodes(self.server, f"/pair/{side}", color, color, color, f"{side} goal")
                         for side, color in PAIR_RGB.items()}
            for nodes in self.pair.values():
                nodes.frame.visible = False
            self.live.frame.visible = False  # until the first rollout
            self.live.ghost.visible = False  # the arm itself shows where the gripper is
        self._build_gui()
        self.scene.show_bodies(self.see_through, False)  # cut away until "Show the arm"
        self.show_arm.on_update(lambda _event: self.scene.show_bodies(self.see_through, self.show_arm.value))
        self._show_model()  # the scene of the env's first reset, until a rollout comes
        self.threads = [threading.Thread(target=self._play, name="viewer-playback", daemon=True)]
        self.threads[0].start()

    # -- the GUI panel ---------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        with gui.add_folder("Live rollouts"):
            self.follow = gui.add_checkbox("Follow live", initial_value=True,
                                           hint="untick to pause: the scene keeps the episode shown")
            self.episode_picker = gui.add_dropdown("Episode", options=("(waiting for the trainer)",))
            self.showing = gui.add_markdown("Waiting for the trainer's first rollout.")
        with gui.add_folder("Playback"):
            self.slider = gui.add_slider("Step", min=0, max=1, step=1, initial_value=0)
            self.show_arm = gui.add_checkbox(
                "Show the arm", initial_value=False,
                hint="the arm above the gripper is cut away, as in the clips, so it never hides the maze or the block")
            self.play_button = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self.robot_picker = gui.add_dropdown("Robot shows", options=("left", "right"), initial_value="left",
                                                 visible=False, hint="which segment of the pair the arm replays")
            self.back_to_live = gui.add_button("Back to live", visible=False)
        with gui.add_folder("Training"):
            self.figures = gui.add_markdown("No figures yet.")
            self.distance_plot = self._plot("mean subgoal distance (m)", "#d9480f")
            self.success_plot = self._plot("train success rate", "#2f9e44")
        with gui.add_folder("Legend", expand_by_default=False):
            gui.add_markdown(
                "**red sphere** desired goal · **cyan spheres** subgoals g_t, numbered in order · "
                "**dark line** achieved path · **short lines** g_t → achieved goal k steps later, "
                f"dark blue (0 m) to yellow (≥ {DISTANCE_SCALE:g} m, a colour-blind-safe scale): the subgoal "
                "distance of Fig. 3/4 · "
                "**pairs** left segment orange, right purple; walls only in the left maze orange, "
                "only in the right maze purple")

        @self.follow.on_update
        def _(_event) -> None:
            if self.follow.value:
                self.show_live()

        @self.episode_picker.on_update
        def _(event) -> None:
            if event.client is None:  # set by the server itself
                return
            chosen = next((r for r in self.recent if self._episode_label(r) == self.episode_picker.value), None)
            if chosen is not None:
                if chosen is not self.recent[-1]:
                    self.follow.value = False  # an older episode: stop following
                self._show_rollout(chosen)

        @self.slider.on_update
        def _(event) -> None:
            if event.client is not None:
                self.playing = False
                self.play_button.label, self.play_button.icon = "Play", viser.Icon.PLAYER_PLAY
                self._set_step(int(self.slider.value))

        @self.play_button.on_click
        def _(_event) -> None:
            self.playing = not self.playing
            self.play_button.label = "Pause" if self.playing else "Play"
            self.play_button.icon = viser.Icon.PLAYER_PAUSE if self.playing else viser.Icon.PLAYER_PLAY

        @self.robot_picker.on_update
        def _(_event) -> None:
            self.robot_follows = self.robot_picker.value
            self._set_step(self.step)

        @self.back_to_live.on_click
        def _(_event) -> None:
            self.follow.value = True  # its on_update shows the latest live rollout

    def enable_labelling(self, api_url: str, tokens: bool = False) -> None:
        """Add the "Label in 3-D" panel: answers given in it go through the web app at ``api_url``
        (``app.viewer.labelling``), as the labelling page's do; with ``tokens`` (``--auth tokens``) it
        asks for the annotator's personal token too."""
        self.labelling = LabellingPanel(self, api_url, tokens=tokens)
        self.labelling.pair_shown(self.pair_id)

    def _plot(self, title: str, stroke: str) -> viser.GuiUplotHandle:
        return self.server.gui.add_uplot(
            (np.zeros(1), np.zeros(1)),
            ({"label": "env steps"}, {"label": title, "stroke": stroke, "width": 2}),
            title=title, aspect=2.0, scales={"x": {"time": False}})

    @staticmethod
    def _episode_label(rollout: LiveRollout) -> str:
        return (f"episode {rollout.episode} · {rollout.env_steps:,} steps · "
                f"{'success' if rollout.success else 'no success'}")

    # -- live rollouts ----------------------------------------------------------------------------
    def attach(self, rollout_queue: Any) -> None:
        """Consume ``LiveRollout``s from ``rollout_queue`` (and refresh the figures) in a thread."""
        thread = threading.Thread(target=self._consume, args=(rollout_queue,), name="viewer-rollouts", daemon=True)
        self.threads.append(thread)
        thread.start()

    def _consume(self, rollout_queue: Any) -> None:
        while not self.stop_event.is_set():
            try:
                rollout = rollout_queue.get(timeout=0.5)
            except queue.Empty:
                rollout = None
            except (EOFError, OSError):  # the trainer's process has gone
                return
            if rollout is not None:
                self.push(rollout)
            if time.monotonic() - self.last_figures > FIGURES_EVERY:
                self.refresh_figures()

    def push(self, rollout: LiveRollout) -> None:
        """A new live rollout: kept for the picker, and shown when following live."""
        with self.lock:
            self.recent.append(rollout)
            labels = tuple(self._episode_label(r) for r in reversed(self.recent))
            self.episode_picker.options = labels
            if self.follow.value and self.mode == "live":
                self.episode_picker.value = labels[0]
                self._show_rollout(rollout)

    def show_live(self) -> None:
        """Leave pair inspection; show the latest live rollout."""
        with self.lock:
            self.mode = "live"
            self.pair_id = None
            if self.labelling is not None:
                self.labelling.pair_shown(None)
            if self.recent:
                self._show_rollout(self.recent[-1])

    def _show_rollout(self, rollout: LiveRollout) -> None:
        with self.lock, self.server.atomic():
            self.mode = "live"
            self.tracks = {"live": Track.from_rollout(rollout)}
            self.live.show(self.tracks["live"])
            self.live.frame.visible = True
            for nodes in self.pair.values():
                nodes.frame.visible = False
            self.robot_picker.visible = self.back_to_live.visible = False
            self.showing.content = (
                f"**Episode {rollout.episode}** ({rollout.env_steps:,} env steps): "
                f"{'reached the goal' if rollout.success else 'did not reach the goal'}; "
                f"subgoal distance {rollout.subgoal_distances.mean():.3f} m (mean of {len(rollout.subgoals)})")
            self.unwrapped.set_replay_state(rollout.context, rollout.desired_goal, rollout.replay_states[0])
            self._show_model()
            self._restart_playback(len(rollout.achieved))
            self.shown = rollout  # last: whoever reads it unlocked finds the scene already showing it

    # -- pairs ------------------------------------------------------------------------------------
    def show_pair(self, pair_id: int, left: Segment, right: Segment) -> None:
        """Both segments of a pair as ghost trajectories, scrubbed together; pauses following live."""
        with self.lock, self.server.atomic():
            self.follow.value = False
            self.mode = "pair"
            self.pair_id = pair_id
            self.tracks = {"left": Track.from_segment(left), "right": Track.from_segment(right)}
            for side, nodes in self.pair.items():
                nodes.show(self.tracks[side])
                nodes.frame.visible = True
            self.live.frame.visible = False
            self.robot_picker.visible = self.back_to_live.visible = True
            self.showing.content = (
                f"**Pair {pair_id}**: left = segment {left.id} (episode {left.episode}, orange), right = segment "
                f"{right.id} (episode {right.episode}, purple); subgoal distance "
                f"{self.tracks['left'].distances.mean():.3f} vs {self.tracks['right'].distances.mean():.3f} m")
            self._show_pair_walls(left, right)
            self._restart_playback(max(t.steps for t in self.tracks.values()))
            if self.labelling is not None:
                self.labelling.pair_shown(pair_id)

    def _show_pair_walls(self, left: Segment, right: Segment) -> None:
        """Fixed geoms of both scenes: in both as they are, in one only tinted with that side's colour."""
        visible = {}
        for side, segment in (("left", left), ("right", right)):
            self.unwrapped.set_replay_state(segment.context, segment.desired_goal, segment.replay_states[0, 0])
            visible[side] = geom_rgba(self.unwrapped.model)[:, 3] > 0
        colors = (np.clip(geom_rgba(self.unwrapped.model)[:, :3], 0, 1) * 255).astype(np.uint8)
        colors[visible["left"] & ~visible["right"]] = PAIR_RGB["left"]
        colors[visible["right"] & ~visible["left"]] = PAIR_RGB["right"]
        self.scene.show_fixed(visible["left"] | visible["right"], colors)

    # -- playback ---------------------------------------------------------------------------------
    def _restart_playback(self, steps: int) -> None:
        self.slider.max = max(steps - 1, 1)
        self._set_step(0)

    def _set_step(self, step: int) -> None:
        """Every track's ghost, and the robot, at ``step`` (clamped to each track's length)."""
        with self.lock, self.server.atomic():
            self.step = step
            if self.slider.value != step:
                self.slider.value = step
            nodes = {"live": self.live, **self.pair}
            for name, track in self.tracks.items():
                nodes[name].set_step(step)
            robot = self.tracks.get("live") or self.tracks.get(self.robot_follows)
            if robot is not None:
                if robot is not self.robot_scene:  # its walls and goal, once; then only the joints per frame
                    self.unwrapped.set_replay_state(robot.context, robot.desired_goal, robot.replay_states[0])
                    self.robot_scene = robot
                model, data = self.unwrapped.model, self.unwrapped.data
                data.qpos[:] = robot.replay_states[min(step, robot.steps - 1), : model.nq]  # (qpos, qvel)
                mujoco.mj_kinematics(model, data)
                self.scene.show_state(data)

    def _show_model(self) -> None:
        """The fixed geoms (this episode's walls) and the bodies as the view's env now has them."""
        model = self.unwrapped.model
        self.scene.show_fixed(geom_rgba(model)[:, 3] > 0, (np.clip(geom_rgba(model)[:, :3], 0, 1) * 255).astype(np.uint8))
        self.scene.show_state(self.unwrapped.data)

    def _play(self) -> None:
        while not self.stop_event.wait(1.0 / self.playback_fps):
            if not self.playing or not self.tracks or not self.server.get_clients():
                continue  # nobody watching: no work
            with self.lock:
                steps = max(t.steps for t in self.tracks.values())
                self._set_step((self.step + STEPS_PER_FRAME) % steps)

    # -- training figures -------------------------------------------------------------------------
    def refresh_figures(self) -> None:
        """The run's key figures (status.json) and the curves of metrics.csv, when they changed."""
        self.last_figures = time.monotonic()
        if self.run_dir is None:
            return
        status = read_status(self.run_dir)
        last = self.recent[-1] if self.recent else None
        lines = [f"env steps **{status['env_steps']:,}** · episodes **{status['episodes']:,}**",
                 f"SAC updates {status['sac_updates']:,} · DPO updates {status['dpo_updates']:,}",
                 f"train success rate **{status['success_rate']:.2f}**"]
        if last is not None:
            lines.append(f"last live episode: subgoal distance {last.subgoal_distances.mean():.3f} m")
        metrics = self.run_dir / "metrics.csv"
        rows = []
        if metrics.exists() and metrics.stat().st_mtime != self.metrics_mtime:
            self.metrics_mtime = metrics.stat().st_mtime
            with metrics.open() as handle:
                rows = list(csv.DictReader(handle))
        if rows:
            steps = np.array([float(r["env_steps"]) for r in rows])
            self.distance_plot.data = (steps, np.array([float(r["subgoal_distance"]) for r in rows]))
            self.success_plot.data = (steps, np.array([float(r["train_success_rate"]) for r in rows]))
            evals = [float(r["eval_success_rate"]) for r in rows if not math.isnan(float(r["eval_success_rate"]))]
            self.curve_lines = [f"last logged subgoal distance {float(rows[-1]['subgoal_distance']):.3f} m"]
            if evals:
                self.curve_lines.append(f"last eval success rate **{evals[-1]:.2f}**")
        self.figures.content = "  \n".join(lines + self.curve_lines)

    def url(self, host: str | None = None) -> str:
        return f"http://{host or self.host}:{self.port}/"

    def stop(self) -> None:
        self.stop_event.set()
        for thread in self.threads:
            thread.join(timeout=5)
        self.server.stop()
        self.env.close()
        if self.labelling is not None:
            self.labelling.close()
