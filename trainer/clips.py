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
| current subgoal | cyan sphere | g_t, the subgoal the primitive is chasing in this frame |
| past subgoals | faded cyan, smaller | g_0 .. g_{t-1} of this segment |
| trail | small amber dots | where the gripper (the achieved goal) has been in this clip |

``LEGEND`` lists them (name, text, CSS colour) for the frontend. The scene's own sites (the maze
env's red ``target0``) are hidden so the markers are the only goal drawn.

Task-generic: the renderer builds the segment's environment from ``trainer.tasks.TASKS[segment.env]``
and installs each frame with the env's ``set_replay_state(context, desired_goal, state)`` (the maze
env's context is its flattened (10, 11) maze). It uses the env's ``camera`` (a ``mujoco.MjvCamera``)
when it has one, and draws the geoms in the env's optional ``_see_through`` set translucent, as
the env's own ``render()`` does.

Speed. Mesa's software rasteriser spends most of its time on multisampling and shadow maps, so
the renderer's model copy turns them off (``vis.quality.offsamples = 0``, ``shadowsize = 0``) and
the scene flags for shadows, reflections and the skybox; ``benchmarks/clips.py`` compares it with
the env's ``render()``.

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

from db.schemas import Segment

GOAL_RGBA = (0.90, 0.10, 0.10, 1.0)
"""The desired goal: opaque red."""
SUBGOAL_RGBA = (0.00, 0.80, 0.95, 1.0)
"""The current subgoal g_t: opaque cyan."""
PAST_SUBGOAL_RGBA = (0.00, 0.80, 0.95, 0.35)
"""Subgoals earlier in the segment: the subgoal colour, faded."""
TRAIL_RGBA = (1.00, 0.65, 0.00, 0.9)
"""The achieved-goal trail: amber."""

GOAL_RADIUS = 0.02
SUBGOAL_RADIUS = 0.016
PAST_SUBGOAL_RADIUS = 0.011
TRAIL_RADIUS = 0.005
SEE_THROUGH_ALPHA = 0.3
"""Opacity of the env's ``_see_through`` geoms (the maze env's arm), as in its ``render()``."""


def _css(rgba: tuple[float, float, float, float]) -> str:
    r, g, b, a = rgba
    return f"rgba({round(r * 255)}, {round(g * 255)}, {round(b * 255)}, {a:g})"


LEGEND: tuple[dict[str, str], ...] = (
    {"name": "goal", "label": "goal", "color": _css(GOAL_RGBA)},
    {"name": "subgoal", "label": "current subgoal", "color": _css(SUBGOAL_RGBA)},
    {"name": "past_subgoal", "label": "earlier subgoals", "color": _css(PAST_SUBGOAL_RGBA)},
    {"name": "trail", "label": "gripper path", "color": _css(TRAIL_RGBA)},
)
"""What the frontend shows beside a clip: marker name, text and CSS colour (JSON-ready)."""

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
    ) -> None:
        """Args:
            width, height: clip size in pixels, multiples of 16.
            fps: the frame rate of clips with enough frames; shorter ones play slower.
            min_seconds, max_seconds: every clip lasts this long or between.
            crf: libx264 quality (lower is better and larger; 23 is x264's default).
        """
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
        self._thread = threading.get_ident()
        self._envs: dict[str, object] = {}
        self._renderers: dict[str, mujoco.Renderer] = {}
        self._option = mujoco.MjvOption()
        self._option.sitegroup[:] = 0  # the markers draw the goal; hide the env's own sites

    # ---------------------------------------------------------------- public API

    def timing(self, num_steps: int, k: int) -> tuple[list[tuple[int, int]], int]:
        """The frames ``(t, j)`` a segment of ``num_steps`` x ``k`` steps shows, and the fps."""
        frames = frame_indices(num_steps, k, max(2, int(self.fps * self.max_seconds)))
        fps = self.fps
        if len(frames) / fps < self.min_seconds:
            fps = max(1, math.floor(len(frames) / self.min_seconds))
        return frames, fps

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
        see_through = getattr(env, "_see_through", ())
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
            for point in (achieved[tt, jj] for tt, jj in frames[: n + 1]):
                _add_sphere(scene, point, TRAIL_RADIUS, TRAIL_RGBA)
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


__all__ = [
    "ClipRenderer", "GOAL_RGBA", "LEGEND", "PAST_SUBGOAL_RGBA", "SUBGOAL_RGBA", "TRAIL_RGBA", "frame_indices",
]
