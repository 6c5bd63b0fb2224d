"""Four-room maze navigation with the Fetch arm (DIPPER paper, appendix A.5.1).

The closed Fetch gripper, held at table height, moves through a four-room maze drawn anew at every
reset. The robot, its meshes and the table come from gymnasium-robotics' Fetch assets; the model
adds one wall block per maze cell (geom ``wall_{row}_{col}``) and is compiled once. Each episode
switches the blocks on or off (collision bits and alpha) instead of recompiling.

Coordinates. The grid has ``W = 11`` columns along world y and ``H = 10`` rows along world x; row 0
is the one nearest the robot. Cell ``(r, c)`` covers ``x in [x0 + r*cs, x0 + (r+1)*cs]`` and
``y in [y0 + c*cs, y0 + (c+1)*cs]`` with ``cs = cell_size = 0.05`` m; the grid is centred on
``MAZE_CENTER = (1.30, 0.75)``, so ``(x0, y0) = (1.05, 0.475)`` and it covers the table top from
x = 1.05 to 1.55 and y = 0.475 to 1.025. The grip site is held at ``z = GRIPPER_Z = 0.425``
(finger tips 6.5 mm above the table); walls rise 6 cm above the table, below the palm. Over the
whole free area the gripper settles within 2 mm of its target; farther from the robot than
x = 1.5 the arm starts to fall short, which bounds the grid's size and placement.

Physics choices, each for a measured reason:

- The arm links are gravity-compensated. Fetch's arm has no actuators: the mocap weld holds the
  gripper and the rest of the arm hangs. At table height the hanging elbow came down onto the
  near boundary wall whenever the gripper was in the first rows.
- The wall blocks are box-shaped meshes, not ``box`` geoms: MuJoCo 3.11's box-box collider
  returns phantom contacts about a box width deep (google-deepmind/mujoco#3476) between the
  box fingers and a box wall, which kick the gripper sideways. Mesh-box pairs use the general
  convex collider.
- The walls have contact priority and a stiff ``solref``/``solimp``, so pushing into a wall at
  full action penetrates it by under 1 mm (the mixed default gave about 7 mm).
"""

from __future__ import annotations

import trainer.gl  # noqa: F401  (must precede `import mujoco`: picks the offscreen GL backend)

import os
from collections import deque
from typing import Any, NamedTuple

import gymnasium
import gymnasium_robotics
import mujoco
import numpy as np
from gymnasium import spaces

MAZE_WIDTH = 11
"""Columns of the grid (along world y)."""
MAZE_HEIGHT = 10
"""Rows of the grid (along world x)."""
CELL_SIZE = 0.05
"""Side of a maze cell in metres: with this the arm reaches every free cell at table height."""
MAZE_CENTER = (1.30, 0.75)
"""World (x, y) of the grid centre: the centre of the Fetch table top."""
TABLE_TOP_Z = 0.4
"""World z of the table top (Fetch's table: centre z 0.2, half-height 0.2)."""
GRIPPER_Z = 0.425
"""Fixed world z of the grip site: finger tips 6.5 mm above the table, palm above the walls."""
WALL_HEIGHT = 0.06
"""Height of a wall block above the table top."""
ACTION_SCALE = 0.05
"""Metres of mocap offset per unit of action, as in Fetch."""
N_SUBSTEPS = 20
"""MuJoCo steps (of 0.002 s) per env step, as in Fetch."""
SUBGOAL_Z_HALF_RANGE = 0.005
"""Half-range of z in the subgoal box around ``GRIPPER_Z``."""
ARM_RENDER_ALPHA = 0.3
"""Opacity of the arm (all but the gripper) in ``render()``, so it hides no maze cell."""

_ASSETS = os.path.join(os.path.dirname(gymnasium_robotics.__file__), "envs", "assets")
_GRIPPER_ORIENTATION = np.array([1.0, 0.0, 1.0, 0.0]) / np.sqrt(2.0)  # pointing down, as in Fetch
_LINK_ABOVE_GRIP = 0.02  # the weld holds the gripper link, 2 cm above the grip site (robot.xml)
_FINGERS = ("robot0:l_gripper_finger_link", "robot0:r_gripper_finger_link")
_NEIGHBOURS = ((1, 0), (-1, 0), (0, 1), (0, -1))


def generate_maze(
    rng: np.random.Generator, width: int = MAZE_WIDTH, height: int = MAZE_HEIGHT
) -> np.ndarray:
    """Draw a four-room maze (paper A.5.1); returns ``(height, width)`` uint8, 1 = wall.

    The rule, with all ranges inclusive and the draws made in this order:

    1. The outer boundary (rows ``0`` and ``height-1``, columns ``0`` and ``width-1``) is wall.
    2. ``W_P ~ U{2, width-3}``: a vertical wall fills column ``W_P``, rows ``1 .. height-2``.
    3. ``H_P ~ U{2, height-3}``: a horizontal wall fills row ``H_P``, columns ``1 .. width-2``.
       Both ranges keep every room at least one cell wide.
    4. Four gates (one free cell each) open the inner walls: on the horizontal wall at columns
       ``~ U{1, W_P-1}`` and ``~ U{W_P+1, width-2}``, then on the vertical wall at rows
       ``~ U{1, H_P-1}`` and ``~ U{H_P+1, height-2}``. The crossing ``(H_P, W_P)`` stays wall.

    Every room touches two gates, so all free cells are 4-connected.
    """
    maze = np.zeros((height, width), dtype=np.uint8)
    maze[[0, -1], :] = 1
    maze[:, [0, -1]] = 1
    w_p = int(rng.integers(2, width - 2))
    h_p = int(rng.integers(2, height - 2))
    maze[1:-1, w_p] = 1
    maze[h_p, 1:-1] = 1
    maze[h_p, int(rng.integers(1, w_p))] = 0
    maze[h_p, int(rng.integers(w_p + 1, width - 1))] = 0
    maze[int(rng.integers(1, h_p)), w_p] = 0
    maze[int(rng.integers(h_p + 1, height - 1)), w_p] = 0
    return maze


def bfs_steps(maze: np.ndarray, source: tuple[int, int]) -> np.ndarray:
    """4-connected BFS over the free cells of ``maze`` from ``source``; -1 where not reached."""
    steps = np.full(maze.shape, -1, dtype=np.int64)
    if maze[source]:
        return steps
    steps[source] = 0
    queue = deque([source])
    while queue:
        r, c = queue.popleft()
        for dr, dc in _NEIGHBOURS:
            nr, nc = r + dr, c + dc
            if 0 <= nr < maze.shape[0] and 0 <= nc < maze.shape[1]:
                if not maze[nr, nc] and steps[nr, nc] < 0:
                    steps[nr, nc] = steps[r, c] + 1
                    queue.append((nr, nc))
    return steps


class GoalField(NamedTuple):
    """Per-episode tables behind ``FourRoomMazeEnv.geodesic_distance``."""

    steps: np.ndarray
    """``(H, W)``: 4-connected BFS steps from the goal's cell; -1 at walls and unreached cells."""
    centre: np.ndarray
    """``(H, W)``: ``steps * cell_size`` at each reached cell's centre."""
    corner: np.ndarray
    """``(H + 1, W + 1)``: the value at each grid corner, shared by the cells around it."""
    nearest: np.ndarray
    """``(H, W, 4, 2)``: up to 4 reached cells nearest each cell (itself when it is reached)."""
    goal_cell: tuple[int, int]
    """The cell holding the goal."""


def goal_field(
    maze: np.ndarray, goal_xy: np.ndarray, origin: np.ndarray, cell_size: float
) -> GoalField:
    """BFS from the goal's cell and the centre and corner values interpolated between them.

    A corner takes ``min steps * cell_size + cell_size / 2`` over the reached cells around it
    (half a cell past the nearest one), raised to its straight-line distance from the goal where
    that is larger, so the interpolated field never falls below the straight-line distance.
    """
    height, width = maze.shape
    limit = (height - 1, width - 1)
    goal_cell = tuple(int(v) for v in np.clip(np.floor((goal_xy - origin) / cell_size), 0, limit))
    steps = bfs_steps(maze, goal_cell)
    reached = steps >= 0
    reached[goal_cell] = True  # a goal inside a wall is still where distances lead
    centre = np.where(reached, np.maximum(steps, 0) * cell_size, np.inf)
    padded = np.pad(centre, 1, constant_values=np.inf)
    around = np.stack(
        [padded[i : i + height + 1, j : j + width + 1] for i in (0, 1) for j in (0, 1)]
    )
    corner_xy = origin + np.stack(np.mgrid[: height + 1, : width + 1], axis=-1) * cell_size
    straight = np.linalg.norm(corner_xy - goal_xy, axis=-1)
    corner = np.maximum(around.min(axis=0) + cell_size / 2, straight)
    reached_cells = np.argwhere(reached)
    nearest = np.zeros((height, width, 4, 2), dtype=np.int64)
    for r in range(height):
        for c in range(width):
            gap = np.abs(reached_cells - (r, c)).sum(axis=1)
            closest = reached_cells[gap == gap.min()][:4]
            nearest[r, c] = closest[np.arange(4) % len(closest)]
    return GoalField(steps, centre, corner, nearest, goal_cell)


def _compile_model(cell_size: float) -> mujoco.MjModel:
    """Fetch robot and table (as in gymnasium-robotics' reach.xml) plus one wall block per cell."""
    x0 = MAZE_CENTER[0] - MAZE_HEIGHT * cell_size / 2
    y0 = MAZE_CENTER[1] - MAZE_WIDTH * cell_size / 2
    half = (cell_size / 2, cell_size / 2, WALL_HEIGHT / 2)
    corners = " ".join(
        f"{sx * half[0]:.6f} {sy * half[1]:.6f} {sz * half[2]:.6f}"
        for sx in (-1, 1)
        for sy in (-1, 1)
        for sz in (-1, 1)
    )
    walls = "\n    ".join(
        f'<geom name="wall_{r}_{c}" type="mesh" mesh="wall_block" pos="'
        f'{x0 + (r + 0.5) * cell_size:.6f} {y0 + (c + 0.5) * cell_size:.6f} '
        f'{TABLE_TOP_Z + half[2]:.6f}" class="maze_wall"/>'
        for r in range(MAZE_HEIGHT)
        for c in range(MAZE_WIDTH)
    )
    xml = f"""<mujoco model="dipper_four_room_maze">
  <compiler angle="radian" coordinate="local" meshdir="{_ASSETS}/stls/fetch"
            texturedir="{_ASSETS}/textures"/>
  <option timestep="0.002"><flag warmstart="enable"/></option>
  <include file="{_ASSETS}/fetch/shared.xml"/>
  <asset><mesh name="wall_block" vertex="{corners}"/></asset>
  <default>
    <default class="maze_wall">
      <geom rgba="0.35 0.4 0.6 1" condim="3" priority="1" solref="0.004 1"
            solimp="0.99 0.999 0.001"/>
    </default>
  </default>
  <worldbody>
    <geom name="floor0" pos="0.8 0.75 0" size="0.85 0.7 1" type="plane" condim="3"
          material="floor_mat"/>
    <site name="target0" pos="{MAZE_CENTER[0]} {MAZE_CENTER[1]} {GRIPPER_Z}" size="0.02"
          rgba="1 0 0 1" type="sphere"/>
    <include file="{_ASSETS}/fetch/robot.xml"/>
    <body pos="1.3 0.75 0.2" name="table0">
      <geom size="0.25 0.35 0.2" type="box" mass="2000" material="table_mat"/>
    </body>
    {walls}
    <light directional="true" ambient="0.2 0.2 0.2" diffuse="0.8 0.8 0.8" specular="0.3 0.3 0.3"
           castshadow="false" pos="0 0 4" dir="0 0 -1" name="light0"/>
  </worldbody>
</mujoco>"""
    spec = mujoco.MjSpec.from_string(xml)
    for body in spec.bodies:
        if body.name.startswith("robot0:") and body.name != "robot0:mocap":
            body.gravcomp = 1.0
    for joint in spec.joints:
        if joint.name in ("robot0:l_gripper_finger_joint", "robot0:r_gripper_finger_joint"):
            damping = joint.damping.copy()  # [linear, higher-order terms...]
            damping[0] = 1e11  # closed for good: as stiff as Fetch's base slides
            joint.damping = damping
    for geom in spec.body("robot0:mocap").geoms:
        geom.rgba[3] = 0.0  # hide the mocap crosshair in renders
    return spec.compile()


class FourRoomMazeEnv(gymnasium.Env):
    """Goal-conditioned four-room maze for the closed Fetch gripper (paper A.5.1).

    Observation (all float32): ``observation`` = [grip position (3), maze flattened row-major
    (110)], ``achieved_goal`` = grip position, ``desired_goal`` = goal position. Action
    ``Box(-1, 1, (4,))``: dims 0-1 put the mocap target ``0.05 * a`` from the gripper in x, y;
    dim 2 is ignored (the target z is fixed at ``GRIPPER_Z``) and dim 3 is ignored (the gripper is
    always closed). Reward: -1 while the grip site is farther than ``distance_threshold`` from the
    goal, else 0. Episodes never terminate; the registered env truncates at 225 steps.

    Walls stop the gripper by contact alone: the fingers are the only part of the arm below the
    wall tops, and the mocap target never leads the gripper by more than 5 cm, so the weld pulls
    with bounded force and the stiff wall contacts hold it.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

    def __init__(
        self,
        render_mode: str | None = None,
        width: int = 256,
        height: int = 256,
        distance_threshold: float = 0.05,
    ) -> None:
        """Compile the model once and settle the arm in its home pose over the grid centre.

        Args:
            render_mode: ``None`` or ``"rgb_array"``.
            width: width in pixels of ``render()`` images.
            height: height in pixels of ``render()`` images.
            distance_threshold: success radius around the goal in metres.
        """
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.width, self.height = width, height
        self.cell_size = CELL_SIZE
        """Side of a maze cell, metres."""
        self.distance_threshold = float(distance_threshold)
        """Success radius around the goal, metres."""
        self.grid_origin = np.array(
            [
                MAZE_CENTER[0] - MAZE_HEIGHT * self.cell_size / 2,
                MAZE_CENTER[1] - MAZE_WIDTH * self.cell_size / 2,
            ]
        )
        """World (x, y) of the outer corner of cell (0, 0)."""

        self.model = _compile_model(self.cell_size)
        """The compiled MuJoCo model (compiled once; walls are switched per episode)."""
        self.data = mujoco.MjData(self.model)
        """The MuJoCo state."""
        self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, width)
        self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, height)
        self._wall_geoms = np.array(
            [
                self.model.geom(f"wall_{r}_{c}").id
                for r in range(MAZE_HEIGHT)
                for c in range(MAZE_WIDTH)
            ]
        )
        self._grip_site = self.model.site("robot0:grip").id
        self._target_site = self.model.site("target0").id
        self._gripper_body = self.model.body("robot0:gripper_link").id
        self._home_qpos = self._settle_home()
        self._cell_states: dict[tuple[int, int], np.ndarray] = {}

        self.maze = np.zeros((MAZE_HEIGHT, MAZE_WIDTH), dtype=np.uint8)
        """The current maze, ``(H, W)`` uint8, 1 = wall."""
        self.goal = np.array([*MAZE_CENTER, GRIPPER_Z])
        """The current goal position (world, metres)."""
        self._goal_field: GoalField | None = None

        finger_half = self._finger_half_extent()
        inner_low = self.grid_origin + self.cell_size + finger_half
        inner_high = self.grid_origin + self.cell_size * np.array([MAZE_HEIGHT - 1, MAZE_WIDTH - 1])
        self.subgoal_low = np.array([*inner_low, GRIPPER_Z - SUBGOAL_Z_HALF_RANGE], np.float32)
        """Low corner of the grip positions inside the boundary walls (fingers touching them)."""
        self.subgoal_high = np.array(
            [*(inner_high - finger_half), GRIPPER_Z + SUBGOAL_Z_HALF_RANGE], np.float32
        )
        """High corner of the grip positions inside the boundary walls (fingers touching them)."""

        position = spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.observation_space = spaces.Dict(
            {
                "observation": spaces.Box(
                    -np.inf, np.inf, (3 + MAZE_HEIGHT * MAZE_WIDTH,), np.float32
                ),
                "achieved_goal": position,
                "desired_goal": position,
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)

        gripper = {self._gripper_body, *(self.model.body(f).id for f in _FINGERS)}
        self._see_through = {
            g
            for g in range(self.model.ngeom)
            if self.model.body(self.model.geom_bodyid[g]).name.startswith("robot0:")
            and self.model.geom_bodyid[g] not in gripper
        }
        self._renderer = None
        self.camera = mujoco.MjvCamera()
        """The render camera: from beyond the far edge of the table, 72 degrees down."""
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.lookat[:] = (*MAZE_CENTER, TABLE_TOP_Z)
        self.camera.distance = 1.0
        self.camera.azimuth = 180.0
        self.camera.elevation = -72.0

    # ---------------------------------------------------------------- gymnasium API

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Draw a new maze, start cell and goal cell; put the gripper at the start cell's centre.

        The start is a uniformly drawn free cell; the goal is the centre of a uniformly drawn free
        cell at least 2 BFS steps from it. ``options`` (all optional, for tests and scripted
        teachers) override the draws: ``"maze"`` an ``(H, W)`` array, ``"start_cell"`` and
        ``"goal_cell"`` ``(row, col)`` of free cells.
        """
        super().reset(seed=seed)
        options = options or {}
        maze = options.get("maze")
        maze = generate_maze(self.np_random) if maze is None else np.asarray(maze, np.uint8)
        start = options.get("start_cell")
        if start is None:
            free = np.argwhere(maze == 0)
            start = free[self.np_random.integers(len(free))]
        goal_cell = options.get("goal_cell")
        if goal_cell is None:
            far = np.argwhere(bfs_steps(maze, tuple(start)) >= 2)
            goal_cell = far[self.np_random.integers(len(far))]
        start, goal_cell = (int(start[0]), int(start[1])), (int(goal_cell[0]), int(goal_cell[1]))
        if maze[start] or maze[goal_cell]:
            raise ValueError(f"start {start} and goal {goal_cell} must be free cells")
        goal = np.array([*self.cell_center(goal_cell), GRIPPER_Z])
        self.set_replay_state(maze, goal, self._cell_state(start))
        return self._get_obs(), {}

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Put the mocap target ``0.05 * action[:2]`` from the gripper and run 20 substeps."""
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        link = self.data.xpos[self._gripper_body]
        self.data.mocap_pos[0, :2] = link[:2] + ACTION_SCALE * action[:2]
        self.data.mocap_pos[0, 2] = GRIPPER_Z + _LINK_ABOVE_GRIP
        mujoco.mj_step(self.model, self.data, nstep=N_SUBSTEPS)
        # mj_step leaves positions from before its last integration; bring them up to qpos so the
        # observation is a function of the replay state.
        mujoco.mj_kinematics(self.model, self.data)
        obs = self._get_obs()
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], {}))
        return obs, reward, False, False, {"is_success": reward == 0.0}

    def compute_reward(
        self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any
    ) -> np.ndarray:
        """-1.0 where ``||achieved - desired|| > distance_threshold``, else 0.0 (leading dims)."""
        distance = np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)
        return -(distance > self.distance_threshold).astype(np.float32)

    def render(self) -> np.ndarray | None:
        """An ``(height, width, 3)`` uint8 view of the whole maze (``render_mode="rgb_array"``).

        Row 0 (next to the robot) is at the top of the image and column 0 on the left, as the
        maze array prints; the arm is drawn translucent (``ARM_RENDER_ALPHA``).
        """
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            self._renderer = trainer.gl.make_renderer(self.model, self.height, self.width)
        self._renderer.update_scene(self.data, camera=self.camera)
        scene = self._renderer.scene
        for i in range(scene.ngeom):  # see the maze through the arm; the gripper stays opaque
            geom = scene.geoms[i]
            if geom.objtype == mujoco.mjtObj.mjOBJ_GEOM and geom.objid in self._see_through:
                geom.rgba[3] = ARM_RENDER_ALPHA
        return self._renderer.render()

    def close(self) -> None:
        """Release the offscreen renderer."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ---------------------------------------------------------------- extras used by the trainer

    def cell_center(self, cell: tuple[int, int] | np.ndarray) -> np.ndarray:
        """World (x, y) of the centre of cell ``(row, col)``, or of each of ``(..., 2)`` cells."""
        return self.grid_origin + (np.asarray(cell, dtype=np.float64) + 0.5) * self.cell_size

    def point_cell(self, points: np.ndarray) -> np.ndarray:
        """Integer ``(row, col)`` of the cell under each point ``(..., >=2)``; may be off-grid."""
        xy = np.asarray(points, dtype=np.float64)[..., :2]
        return np.floor((xy - self.grid_origin) / self.cell_size).astype(np.int64)

    def waypoint(self, point: np.ndarray, cells: int) -> np.ndarray:
        """The centre of the cell ``cells`` BFS steps nearer the goal than ``point``'s along a shortest
        path (the goal itself when it is nearer than that), at the gripper's height: the subgoal an
        oracle higher level proposes (``--algo oracle``), to measure the primitive alone."""
        steps = self._field().steps
        cell = tuple(int(v) for v in np.clip(self.point_cell(point), 0, [MAZE_HEIGHT - 1, MAZE_WIDTH - 1]))
        if steps[cell] < 0 or steps[cell] <= cells:
            return np.asarray(self.goal, np.float64).copy()
        for _ in range(cells):
            r, c = cell
            cell = min(((r + dr, c + dc) for dr, dc in _NEIGHBOURS
                        if 0 <= r + dr < MAZE_HEIGHT and 0 <= c + dc < MAZE_WIDTH and steps[r + dr, c + dc] >= 0),
                       key=lambda rc: steps[rc])
        return np.array([*self.cell_center(cell), GRIPPER_Z])

    def demo_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """A scripted controller along the BFS shortest path (``--algo dac``'s one demonstration; the
        other algos get none on the maze, as in the paper): head for the centre of the next cell on
        the path (``waypoint(·, 1)``, the goal once it is that near), a full step where it is more
        than ``ACTION_SCALE`` away."""
        grip = np.asarray(obs["achieved_goal"], np.float64)
        target = self.waypoint(grip, 1)
        action = np.zeros(4, np.float32)
        action[:2] = np.clip((target[:2] - grip[:2]) / ACTION_SCALE, -1.0, 1.0)
        return action

    def goal_steps(self) -> np.ndarray:
        """BFS steps from each cell to the goal's cell, ``(H, W)`` int64; -1 at walls/unreached."""
        return self._field().steps.copy()

    def geodesic_distance(self, points: np.ndarray) -> np.ndarray:
        """Distance in metres from each point (``(..., 3)``) to the goal, around the walls.

        A 4-connected BFS over the free cells from the goal's cell gives ``steps * cell_size`` at
        every cell centre; each grid corner gets half a cell more than the lowest cell around it
        (never less than its straight-line distance). Inside a cell the value is interpolated
        linearly on the four triangles centre-corner-corner, so it is continuous across the sides
        shared by free cells and decreases cell by cell along every BFS path. In the goal's cell
        it is the Euclidean distance (its border is the one place the value jumps, by at most
        0.21 cell). It is never below the straight-line distance. The planar value is combined
        with the z offset from the goal. A point in a wall cell, off the grid or where the goal
        cannot be reached from takes the value at its nearest point of the nearest reached cell.
        The BFS is computed once per episode.
        """
        field = self._field()
        p = np.asarray(points, dtype=np.float64)
        xy = p[..., :2]
        cell = self.point_cell(xy)
        rows = np.clip(cell[..., 0], 0, MAZE_HEIGHT - 1)
        cols = np.clip(cell[..., 1], 0, MAZE_WIDTH - 1)
        candidates = field.nearest[rows, cols]  # (..., 4, 2): the nearest reached cells
        low = self.grid_origin + candidates * self.cell_size
        outside = xy[..., None, :] - np.clip(xy[..., None, :], low, low + self.cell_size)
        choice = np.argmin(np.linalg.norm(outside, axis=-1), axis=-1)[..., None, None]
        home = np.take_along_axis(candidates, choice.repeat(2, axis=-1), axis=-2)[..., 0, :]
        r, c = home[..., 0], home[..., 1]
        low = self.grid_origin + home * self.cell_size
        xy = np.clip(xy, low, low + self.cell_size)
        u = (xy - low) / self.cell_size - 0.5  # in [-0.5, 0.5]^2 about the centre
        # The triangle is the one toward the side nearest p: along rows (axis 0) or columns.
        along_rows = np.abs(u[..., 0]) >= np.abs(u[..., 1])
        ahead = np.where(along_rows, u[..., 0], u[..., 1]) > 0
        depth = np.abs(np.where(along_rows, u[..., 0], u[..., 1]))
        across = np.where(along_rows, u[..., 1], u[..., 0])
        first_row = np.where(along_rows, r + ahead, r)  # the side's first corner ...
        first_col = np.where(along_rows, c, c + ahead)
        second_row = first_row + ~along_rows  # ... and its second, one step across
        second_col = first_col + along_rows
        centre = field.centre[r, c]
        first = field.corner[first_row, first_col]
        second = field.corner[second_row, second_col]
        planar = (
            centre
            + (depth - across) * (first - centre)
            + (depth + across) * (second - centre)
        )
        in_goal_cell = (r == field.goal_cell[0]) & (c == field.goal_cell[1])
        planar = np.where(in_goal_cell, np.linalg.norm(xy - self.goal[:2], axis=-1), planar)
        return np.sqrt(planar**2 + (p[..., 2] - self.goal[2]) ** 2)

    def get_replay_state(self) -> np.ndarray:
        """The physics state: ``qpos`` and ``qvel`` concatenated, float64."""
        return np.concatenate([self.data.qpos, self.data.qvel])

    def set_replay_state(self, maze: np.ndarray, goal: np.ndarray, state: np.ndarray) -> None:
        """Install a maze, goal and physics state (from ``get_replay_state``); run ``mj_forward``.

        The mocap target is put on the gripper, so stepping on from here starts at rest.
        """
        self.maze = np.array(maze, dtype=np.uint8).reshape(MAZE_HEIGHT, MAZE_WIDTH)
        self.goal = np.array(goal, dtype=np.float64).reshape(3)
        self._goal_field = None
        self._set_walls(self.maze.ravel())
        self.model.site_pos[self._target_site] = self.goal
        state = np.asarray(state, dtype=np.float64)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = state[: self.model.nq]
        self.data.qvel[:] = state[self.model.nq :]
        mujoco.mj_kinematics(self.model, self.data)
        self.data.mocap_pos[0] = self.data.xpos[self._gripper_body]
        self.data.mocap_quat[0] = _GRIPPER_ORIENTATION
        mujoco.mj_forward(self.model, self.data)

    # ---------------------------------------------------------------- internals

    def _get_obs(self) -> dict[str, np.ndarray]:
        grip = self.data.site_xpos[self._grip_site].astype(np.float32)
        return {
            "observation": np.concatenate([grip, self.maze.ravel().astype(np.float32)]),
            "achieved_goal": grip.copy(),
            "desired_goal": self.goal.astype(np.float32),
        }

    def _set_walls(self, on: np.ndarray) -> None:
        """Switch each wall block's collisions and visibility (``on``: 110 values, 1 = wall)."""
        self.model.geom_contype[self._wall_geoms] = on
        self.model.geom_conaffinity[self._wall_geoms] = on
        self.model.geom_rgba[self._wall_geoms, 3] = on

    def _drive_mocap(self, target: np.ndarray, move_substeps: int, hold_substeps: int) -> None:
        """Slide the mocap target in a straight line to ``target``, then hold it there."""
        start = self.data.mocap_pos[0].copy()
        for i in range(1, move_substeps + 1):
            self.data.mocap_pos[0] = start + (target - start) * (i / move_substeps)
            mujoco.mj_step(self.model, self.data)
        mujoco.mj_step(self.model, self.data, nstep=hold_substeps)

    def _settle_home(self) -> np.ndarray:
        """Fetch's ``_env_setup``: place the base, zero the weld, bring the gripper to the maze."""
        m, d = self.model, self.data
        self._set_walls(np.zeros(len(self._wall_geoms), np.uint8))
        base = {"robot0:slide0": 0.4049, "robot0:slide1": 0.48, "robot0:slide2": 0.0}  # as Fetch
        for name, value in base.items():
            d.qpos[m.joint(name).qposadr[0]] = value
        m.eq_data[m.eq_type == mujoco.mjtEq.mjEQ_WELD, :7] = [0, 0, 0, 0, 0, 0, 1]
        mujoco.mj_forward(m, d)
        d.mocap_pos[0] = d.xpos[self._gripper_body]
        d.mocap_quat[0] = _GRIPPER_ORIENTATION
        link_z = GRIPPER_Z + _LINK_ABOVE_GRIP
        self._drive_mocap(np.array([*MAZE_CENTER, link_z + 0.1]), 200, 200)
        self._drive_mocap(np.array([*MAZE_CENTER, link_z]), 100, 200)
        return d.qpos.copy()

    def _cell_state(self, cell: tuple[int, int]) -> np.ndarray:
        """Settled physics state with the grip site over ``cell``'s centre (cached per cell).

        Driven there from the home pose with every wall off, so the state depends on the cell
        alone and a reset is the same whether or not the cache is warm.
        """
        if cell not in self._cell_states:
            m, d = self.model, self.data
            self._set_walls(np.zeros(len(self._wall_geoms), np.uint8))
            mujoco.mj_resetData(m, d)
            d.qpos[:] = self._home_qpos
            mujoco.mj_forward(m, d)
            d.mocap_pos[0] = d.xpos[self._gripper_body]
            d.mocap_quat[0] = _GRIPPER_ORIENTATION
            target = np.array([*self.cell_center(cell), GRIPPER_Z + _LINK_ABOVE_GRIP])
            self._drive_mocap(target, 150, 150)
            self._cell_states[cell] = np.concatenate([d.qpos, d.qvel])
        return self._cell_states[cell].copy()

    def _finger_half_extent(self) -> np.ndarray:
        """Half-extent (x, y) of the closed fingers around the grip site, in the home pose."""
        corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
        grip = self.data.site_xpos[self._grip_site, :2]
        half = np.zeros(2)
        for name in _FINGERS:
            g = self.model.geom(name).id
            rotation = self.data.geom_xmat[g].reshape(3, 3)
            world = self.data.geom_xpos[g] + (corners * self.model.geom_size[g]) @ rotation.T
            half = np.maximum(half, np.abs(world[:, :2] - grip).max(axis=0))
        return half

    def _field(self) -> GoalField:
        """This episode's ``GoalField`` (computed on first use after each reset)."""
        if self._goal_field is None:
            self._goal_field = goal_field(
                self.maze, self.goal[:2], self.grid_origin, self.cell_size
            )
        return self._goal_field
