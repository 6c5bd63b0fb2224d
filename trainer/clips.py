"""Render a stored higher-level segment (``db.Segment``) to a short H.264 clip for annotators.

    renderer = ClipRenderer(width=256, height=256)
    data = renderer.render_segment(segment)            # mp4 bytes
    renderer.render_to_file(segment, "clips/17.mp4")   # atomic: temp file, then os.replace
    renderer.close()

What a clip shows. Every low-level step of the segment is a frame candidate: step ``j`` of
higher-level step ``t`` is ``segment.replay_states[t, j]``, for ``j < k`` plus the very last
state; ``replay_states[t, k]`` and ``replay_states[t + 1, 0]`` are the same state and shown once.
When there are more candidates than ``fps * max_seconds`` they are subsampled evenly (first and
last kept), and when there are too few for ``min_seconds`` the frame rate is lowered, so every clip
lasts between ``min_seconds`` and ``max_seconds`` (1 to 3 s by default). On each frame:

| marker | colour (``*_RGBA``) | meaning |
| --- | --- | --- |
| goal | red sphere | the desired goal g* (``segment.desired_goal``) |
| subgoal | cyan sphere | g_t, the subgoal the primitive is chasing in this frame |
| past_subgoal (``history=True``) | faded cyan, smaller | g_0 .. g_{t-1} of this segment |
| trail (``history=True``) | amber line | where the gripper (the achieved goal) has been |

The goal and subgoal colours come from ``trainer.legend`` (which ``GET /api/legend`` serves to the
labelling page), so clip and legend agree; ``legend(history)`` lists what a renderer draws. The
scene's own sites (the maze env's red ``target0``) are hidden, so the goal marker is drawn once.

Task-generic: the renderer builds the segment's environment from ``trainer.tasks.TASKS[segment.env]``
and installs each frame with the env's ``set_replay_state(context, desired_goal, state)`` (the maze
env's context is its flattened (10, 11) maze). It uses the env's ``camera`` (a ``mujoco.MjvCamera``)
when it has one. The geoms in the env's optional ``_see_through`` set (the maze: the arm above
the gripper) are hidden by default (``see_through="hide"``: the gripper and every maze cell stay
in view), or drawn translucent as the env's own ``render()`` does (``"translucent"``).

Speed. Mesa's software rasteriser spends most of its time on multisampling, shadow maps and
large translucent geoms, so the renderer's own env (a private model) turns them off
(``vis.quality.offsamples = 0``, ``shadowsize = 0``, the scene flags for shadows, reflections and
the skybox, the hidden arm) and draws its marker spheres coarse; the gripper trail is GL lines.
An env with a ``use_clip_geometry()`` method swaps in cheaper meshes there (the Franka kitchen
draws the arm with its 2,300-face collision meshes instead of 134,000 visual faces).
``benchmarks/clips.py`` compares it with the env's ``render()``.

Threads. A ``ClipRenderer`` owns an OpenGL context, which is bound to the thread that made it and
is not thread-safe: make one renderer per process or thread, and call it only from the thread
that created it (other threads get a ``RuntimeError``). ``app.clip_worker`` runs one on its own
thread.
"""

from __future__ import annotations

import trainer.gl  # noqa: F401  (must precede `import mujoco`: picks the offscreen GL backend)

import math
import os
import tempfile
import threading
from pathlib import Path

import imageio
import mujoco
import numpy as np

import trainer.legend as _legend  # imports nothing: the one source of the marker colours
from db.schemas import Segment

GOAL_RGBA = _legend.GOAL_RGBA
"""The desired goal: red (``trainer.legend``, shared with the labelling page's legend)."""
SUBGOAL_RGBA = _legend.SUBGOAL_RGBA
"""The current subgoal g_t: cyan (``trainer.legend``)."""
PAST_SUBGOAL_RGBA = (*SUBGOAL_RGBA[:3], 0.35)
"""Subgoals earlier in the segment (``history=True`` only): the subgoal colour, faded."""
TRAIL_RGBA = (1.00, 0.65, 0.00, 1.0)
"""The achieved-goal trail (``history=True`` only): amber."""

GOAL_RADIUS = 0.02  # as the maze's target0 site
SUBGOAL_RADIUS = 0.016
PAST_SUBGOAL_RADIUS = 0.011
TRAIL_WIDTH = 3.0
"""Pixels: the trail is drawn as GL lines (cheap, unlike a string of tessellated spheres)."""
MARKER_SLICES, MARKER_STACKS = 12, 8
"""Sphere tessellation of the clip model (MuJoCo's 28 x 16 costs Mesa much on tiny markers)."""
SEE_THROUGH_ALPHA = 0.3
"""Opacity of the env's ``_see_through`` geoms with ``see_through="translucent"``, as in its ``render()``."""
SEE_THROUGH_MODES = ("hide", "translucent", "opaque")

HISTORY_LEGEND: tuple[dict[str, object], ...] = (
    {"name": "past_subgoal", "description": "earlier subgoals of this segment",
     "css_color": _legend.css_color(PAST_SUBGOAL_RGBA), "rgba": list(PAST_SUBGOAL_RGBA)},
    {"name": "trail", "description": "where the gripper has been in this clip",
     "css_color": _legend.css_color(TRAIL_RGBA), "rgba": list(TRAIL_RGBA)},
)
"""Legend entries (in ``trainer.legend.legend()``'s shape) of the two markers ``history=True`` adds."""


def legend(history: bool = False) -> list[dict[str, object]]:
    """The markers a renderer made with ``history`` draws, as ``GET /api/legend`` shows them."""
    return _legend.legend() + (list(HISTORY_LEGEND) if history else [])


MACRO_BLOCK = 16
"""Width and height must be multiples of this (H.264 macro blocks; no resizing by imageio)."""


def frame_indices(num_steps: int, k: int, max_frames: int) -> list[tuple[int, int]]:
    """The ``(t, j)`` replay-state indices shown, in order, at most ``max_frames`` of them.

    The candidates are ``(t, j)`` for ``j < k`` and then ``(num_steps - 1, k)``: every distinct
    state once. More than ``max_frames`` are thinned evenly, keeping the first and the last.
    """
    candidates = [(t, j) for t in range(num_steps) for j in range(k)] + [(num_steps - 1, k)]
    if len(candidates) <= max_frames:
        return candidates
    keep = np.unique(np.round(np.linspace(0, len(candidates) - 1, max(2, max_frames))).astype(int))
    return [candidates[i] for i in keep]


def clip_timing(
    num_steps: int, k: int, fps: int = 30, min_seconds: float = 1.0, max_seconds: float = 3.0
) -> tuple[list[tuple[int, int]], int]:
    """The frames ``(t, j)`` of a ``num_steps`` x ``k`` segment's clip and its (integer) fps.

    At most ``fps * max_seconds`` frames; a clip with fewer than ``fps * min_seconds`` plays at
    ``floor(frames / min_seconds)`` fps instead, so it lasts ``min_seconds`` to ``2 * min_seconds``.
    """
    frames = frame_indices(num_steps, k, max(2, int(fps * max_seconds)))
    if len(frames) / fps < min_seconds:
        fps = max(1, math.floor(len(frames) / min_seconds))
    return frames, int(fps)


class ClipRenderer:
    """Renders segments to mp4 clips; one per thread (see the module docstring)."""

    def __init__(
        self,
        width: int = 256,
        height: int = 256,
        fps: int = 30,
        min_seconds: float = 1.0,
        max_seconds: float = 3.0,
        crf: int = 23,
        history: bool = False,
        see_through: str = "hide",
    ) -> None:
        """Args:
            width, height: clip size in pixels, multiples of 16.
            fps: the frame rate of clips with enough frames; shorter ones play slower.
            min_seconds, max_seconds: every clip lasts this long or between.
            crf: libx264 quality (lower is better and larger; 23 is x264's default).
            history: also draw the earlier subgoals (faded) and the gripper's trail; their colours
                are ``HISTORY_LEGEND``, not (yet) in ``trainer.legend``, so the page does not list them.
            see_through: what to do with the env's ``_see_through`` geoms (the maze: the arm above
                the gripper, which would hide maze cells): ``"hide"`` them (the default: Mesa
                spends about 70% of a frame on the translucent arm), draw them ``"translucent"``
                as the env's ``render()`` does, or leave them ``"opaque"``.
        """
        if see_through not in SEE_THROUGH_MODES:
            raise ValueError(f"see_through must be one of {', '.join(SEE_THROUGH_MODES)}; got {see_through!r}")
        if width <= 0 or height <= 0 or width % MACRO_BLOCK or height % MACRO_BLOCK:
            raise ValueError(
                f"clip size {width}x{height} is not a multiple of {MACRO_BLOCK} pixels; "
                "use sizes like 256x256 or 320x240"
            )
        if fps < 1 or not 0 < min_seconds <= max_seconds:
            raise ValueError(
                f"need fps >= 1 and 0 < min_seconds <= max_seconds; got fps={fps}, "
                f"min_seconds={min_seconds}, max_seconds={max_seconds}"
            )
        self.width, self.height = int(width), int(height)
        self.fps = int(fps)
        self.min_seconds, self.max_seconds = float(min_seconds), float(max_seconds)
        self.crf = int(crf)
        self.history = bool(history)
        self.see_through = see_through
        self._thread = threading.get_ident()
        self._envs: dict[str, object] = {}
        self._renderers: dict[str, mujoco.Renderer] = {}
        self._option = mujoco.MjvOption()
        self._option.sitegroup[:] = 0  # the markers draw the goal; hide the env's own sites

    # ---------------------------------------------------------------- public API

    def timing(self, num_steps: int, k: int) -> tuple[list[tuple[int, int]], int]:
        """The frames ``(t, j)`` a segment of ``num_steps`` x ``k`` steps shows, and the fps."""
        return clip_timing(num_steps, k, self.fps, self.min_seconds, self.max_seconds)

    def render_frames(self, segment: Segment) -> tuple[np.ndarray, int]:
        """``(frames (n, height, width, 3) uint8, fps)`` of the clip of ``segment``."""
        self._check_thread()
        env, renderer = self._env_for(segment.env)
        states = np.asarray(segment.replay_states, dtype=np.float64)
        if states.ndim != 3 or states.shape[0] != segment.num_steps or states.shape[1] < 2:
            raise ValueError(
                f"segment {segment.id}: replay_states has shape {states.shape}; "
                f"expected ({segment.num_steps}, k + 1, Q)"
            )
        expected = env.model.nq + env.model.nv
        if states.shape[2] != expected:
            raise ValueError(
                f"segment {segment.id}: replay states have {states.shape[2]} values, the "
                f"{segment.env!r} env needs {expected} (qpos and qvel); it was not recorded by this env"
            )
        k = states.shape[1] - 1
        frames, fps = self.timing(segment.num_steps, k)
        context = np.asarray(segment.context)
        goal = np.asarray(segment.desired_goal, dtype=np.float64)
        subgoals = np.asarray(segment.subgoals, dtype=np.float64)
        achieved = np.asarray(segment.achieved, dtype=np.float64)
        see_through = getattr(env, "_see_through", ()) if self.see_through == "translucent" else ()
        camera = getattr(env, "camera", None)
        images = np.empty((len(frames), self.height, self.width, 3), dtype=np.uint8)
        for n, (t, j) in enumerate(frames):
            env.set_replay_state(context, goal, states[t, j])
            if camera is None:
                renderer.update_scene(env.data, scene_option=self._option)
            else:
                renderer.update_scene(env.data, camera=camera, scene_option=self._option)
            scene = renderer.scene
            if see_through:
                for i in range(scene.ngeom):
                    geom = scene.geoms[i]
                    if geom.objtype == mujoco.mjtObj.mjOBJ_GEOM and geom.objid in see_through:
                        geom.rgba[3] = SEE_THROUGH_ALPHA
            if self.history:
                trail = [achieved[tt, jj] for tt, jj in frames[: n + 1]]
                for start, end in zip(trail[:-1], trail[1:]):
                    _add_line(scene, start, end, TRAIL_WIDTH, TRAIL_RGBA)
                for past in subgoals[:t]:
                    _add_sphere(scene, past, PAST_SUBGOAL_RADIUS, PAST_SUBGOAL_RGBA)
            _add_sphere(scene, subgoals[t], SUBGOAL_RADIUS, SUBGOAL_RGBA)
            _add_sphere(scene, goal, GOAL_RADIUS, GOAL_RGBA)
            renderer.render(out=images[n])
        return images, fps

    def render_segment(self, segment: Segment) -> bytes:
        """The segment's clip as mp4 bytes (H.264, yuv420p, ``+faststart``)."""
        with tempfile.TemporaryDirectory(prefix="dipper-clip-") as folder:
            path = Path(folder) / "clip.mp4"
            self._encode(*self.render_frames(segment), path)
            return path.read_bytes()

    def render_to_file(self, segment: Segment, path: str | os.PathLike) -> Path:
        """Write the clip to ``path`` atomically (a temp file in the same folder, then ``os.replace``)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        frames, fps = self.render_frames(segment)
        handle, temp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp.mp4", dir=path.parent)
        os.close(handle)
        try:
            self._encode(frames, fps, Path(temp))
            os.chmod(temp, 0o644)
            os.replace(temp, path)
        except BaseException:
            Path(temp).unlink(missing_ok=True)
            raise
        return path

    def close(self) -> None:
        """Release the GL contexts (from the thread that made the renderer)."""
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
        for env in self._envs.values():
            env.close()
        self._envs.clear()

    def __enter__(self) -> "ClipRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---------------------------------------------------------------- internals

    def _check_thread(self) -> None:
        if threading.get_ident() != self._thread:
            raise RuntimeError(
                "a ClipRenderer was called from a thread other than the one that made it; OpenGL "
                "contexts are not thread-safe: make one ClipRenderer per thread"
            )

    def _env_for(self, name: str):
        """The env (unwrapped) and fast renderer of task ``name``, built on first use."""
        if name not in self._envs:
            from trainer.tasks import TASKS

            if name not in TASKS:
                raise ValueError(f"segment env {name!r} is unknown; the clip renderer knows {', '.join(TASKS)}")
            env = TASKS[name].make(width=self.width, height=self.height).unwrapped
            if not hasattr(env, "set_replay_state"):
                raise ValueError(f"the {name!r} env has no set_replay_state(context, goal, state); it cannot replay clips")
            quality = env.model.vis.quality
            quality.offsamples = 0  # no multisampling
            quality.shadowsize = 0  # no shadow maps
            quality.numslices, quality.numstacks = MARKER_SLICES, MARKER_STACKS
            if self.see_through == "hide":  # alpha 0: update_scene leaves them out altogether
                hidden = sorted(getattr(env, "_see_through", ()))
                env.model.geom_rgba[hidden, 3] = 0.0
            if hasattr(env, "use_clip_geometry"):  # the env's cheaper stand-in meshes (the kitchen's arm)
                env.use_clip_geometry()
            env.model.vis.global_.offwidth = max(env.model.vis.global_.offwidth, self.width)
            env.model.vis.global_.offheight = max(env.model.vis.global_.offheight, self.height)
            renderer = trainer.gl.make_renderer(env.model, self.height, self.width)
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                         mujoco.mjtRndFlag.mjRND_SKYBOX):
                renderer.scene.flags[flag] = 0
            self._envs[name], self._renderers[name] = env, renderer
        return self._envs[name], self._renderers[name]

    def _encode(self, frames: np.ndarray, fps: int, path: Path) -> None:
        writer = imageio.get_writer(
            path,
            format="FFMPEG",
            mode="I",
            fps=fps,
            codec="libx264",
            pixelformat="yuv420p",
            macro_block_size=MACRO_BLOCK,
            quality=None,
            ffmpeg_log_level="error",
            output_params=["-preset", "veryfast", "-crf", str(self.crf), "-movflags", "+faststart"],
        )
        try:
            for frame in frames:
                writer.append_data(frame)
        finally:
            writer.close()


def _add_sphere(scene: mujoco.MjvScene, position: np.ndarray, radius: float, rgba) -> None:
    """Append a marker sphere to ``scene`` (after ``update_scene``); silently skipped when full."""
    if scene.ngeom >= scene.maxgeom:
        return
    mujoco.mjv_initGeom(
        scene.geoms[scene.ngeom],
        mujoco.mjtGeom.mjGEOM_SPHERE,
        np.array([radius, radius, radius]),
        np.asarray(position, dtype=np.float64)[:3],
        np.eye(3).ravel(),
        np.asarray(rgba, dtype=np.float32),
    )
    scene.ngeom += 1


def _add_line(scene: mujoco.MjvScene, start: np.ndarray, end: np.ndarray, width: float, rgba) -> None:
    """Append a GL line from ``start`` to ``end`` (``width`` pixels) to ``scene``; skipped when full."""
    if scene.ngeom >= scene.maxgeom:
        return
    geom = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_LINE, np.zeros(3), np.zeros(3), np.eye(3).ravel(),
                        np.asarray(rgba, dtype=np.float32))
    mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_LINE, width,
                         np.asarray(start, dtype=np.float64)[:3], np.asarray(end, dtype=np.float64)[:3])
    scene.ngeom += 1


__all__ = [
    "ClipRenderer", "GOAL_RGBA", "HISTORY_LEGEND", "PAST_SUBGOAL_RGBA", "SUBGOAL_RGBA", "TRAIL_RGBA",
    "clip_timing", "frame_indices", "legend",
]


def random_rollout_segment(seed: int, steps: int, k: int, env_name: str = "maze") -> Segment:
    """A segment of ``steps`` higher-level steps of ``k`` random actions from a real rollout (reset with
    ``seed``), with real replay states: something to render in tests and benchmarks."""
    from trainer.tasks import TASKS

    env = TASKS[env_name].make().unwrapped
    try:
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        states, achieved = [env.get_replay_state()], [obs["achieved_goal"]]
        for _ in range(steps * k):
            obs, *_ = env.step(rng.uniform(-1, 1, size=env.action_space.shape).astype(np.float32))
            states.append(env.get_replay_state())
            achieved.append(obs["achieved_goal"])
    finally:
        env.close()
    windows = np.arange(steps)[:, None] * k + np.arange(k + 1)
    states, achieved = np.asarray(states, np.float32), np.asarray(achieved, np.float32)
    state_dims = obs["observation"].shape[0] - TASKS[env_name].context_dims
    return Segment(
        env=env_name, episode=seed, start_step=0, desired_goal=obs["desired_goal"],
        higher_obs=achieved[windows[:, 0]], subgoals=achieved[windows[:, -1]] + np.float32(0.01),
        achieved=achieved[windows], replay_states=states[windows], step_rewards=np.zeros(steps, np.float32),
        context=obs["observation"][state_dims:].copy(),
    )
