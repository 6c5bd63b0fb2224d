"""The four-room maze (paper A.5.1): maze rules, walls, geodesic distance, API, rendering, replay.

Everything runs the real MuJoCo model; one env is shared per module to keep the file fast.
"""

from __future__ import annotations

import trainer.gl  # noqa: F401  (before mujoco)

import importlib

import gymnasium
import numpy as np
import pytest

import trainer.envs
from trainer.envs.maze import (
    GRIPPER_Z,
    MAZE_HEIGHT as H,
    MAZE_WIDTH as W,
    FourRoomMazeEnv,
    bfs_steps,
    generate_maze,
)


@pytest.fixture(scope="module")
def env():
    env = FourRoomMazeEnv()
    yield env
    env.close()


def open_maze() -> np.ndarray:
    """Only the boundary walls."""
    return np.pad(np.zeros((H - 2, W - 2), np.uint8), 1, constant_values=1)


def grip(env: FourRoomMazeEnv) -> np.ndarray:
    return env.data.site_xpos[env.model.site("robot0:grip").id].copy()


def at(env: FourRoomMazeEnv, cell: tuple[int, int]) -> np.ndarray:
    """The 3-D point at the centre of ``cell``, at gripper height."""
    return np.array([*env.cell_center(cell), GRIPPER_Z])


def wall_contacts(env: FourRoomMazeEnv) -> set[str]:
    names = set()
    for contact in env.data.contact[: env.data.ncon]:
        for geom in (contact.geom1, contact.geom2):
            name = env.model.geom(geom).name
            if name.startswith("wall_"):
                names.add(name)
    return names


# ---------------------------------------------------------------- maze generation


def test_generated_mazes_follow_the_four_room_rules():
    seen_wp, seen_hp = set(), set()
    for seed in range(200):
        maze = generate_maze(np.random.default_rng(seed))
        assert maze.shape == (H, W) and maze.dtype == np.uint8
        assert set(np.unique(maze)) <= {0, 1}
        assert maze[[0, -1], :].all() and maze[:, [0, -1]].all(), "boundary must be wall"
        inner = maze[1:-1, 1:-1]
        w_p = 1 + int(np.argmax(inner.sum(axis=0)))  # the vertical wall's column
        h_p = 1 + int(np.argmax(inner.sum(axis=1)))  # the horizontal wall's row
        assert 2 <= w_p <= W - 3 and 2 <= h_p <= H - 3
        seen_wp.add(w_p)
        seen_hp.add(h_p)
        full = np.zeros_like(maze)
        full[[0, -1], :] = full[:, [0, -1]] = 1
        full[1:-1, w_p] = full[h_p, 1:-1] = 1
        assert not (maze & ~full & 1).any(), "walls only on the boundary and the two inner walls"
        gates = np.argwhere(full & ~maze & 1)
        assert len(gates) == 4, f"seed {seed}: exactly four gates"
        assert maze[h_p, w_p] == 1, "the crossing stays wall"
        on_row = sorted(int(c) for r, c in gates if r == h_p)
        on_col = sorted(int(r) for r, c in gates if c == w_p)
        assert len(on_row) == 2 and 1 <= on_row[0] <= w_p - 1 and w_p + 1 <= on_row[1] <= W - 2
        assert len(on_col) == 2 and 1 <= on_col[0] <= h_p - 1 and h_p + 1 <= on_col[1] <= H - 2
        free = np.argwhere(maze == 0)
        steps = bfs_steps(maze, tuple(free[0]))
        assert (steps[maze == 0] >= 0).all(), f"seed {seed}: every free cell reachable"
    assert seen_wp == set(range(2, W - 2)) and seen_hp == set(range(2, H - 2))


def test_generation_is_reproducible_and_seeds_differ():
    first = generate_maze(np.random.default_rng(5))
    assert np.array_equal(first, generate_maze(np.random.default_rng(5)))
    assert len({generate_maze(np.random.default_rng(s)).tobytes() for s in range(10)}) > 5


def test_reset_is_reproducible_whatever_ran_before(env):
    obs, _ = env.reset(seed=7)
    maze, goal = env.maze.copy(), env.goal.copy()
    actions = np.random.default_rng(0).uniform(-1, 1, (5, 4))
    after = [env.step(a)[0]["observation"] for a in actions]
    for seed in (1, 2, 3):
        env.reset(seed=seed)
    again, _ = env.reset(seed=7)
    for key in obs:
        np.testing.assert_array_equal(again[key], obs[key])
    assert np.array_equal(env.maze, maze) and np.array_equal(env.goal, goal)
    np.testing.assert_array_equal([env.step(a)[0]["observation"] for a in actions], after)
    other = FourRoomMazeEnv()  # a fresh env, with nothing cached
    fresh, _ = other.reset(seed=7)
    for key in obs:
        np.testing.assert_array_equal(fresh[key], obs[key])
    differ, _ = env.reset(seed=8)
    assert not np.array_equal(differ["observation"], obs["observation"])


def test_start_and_goal_are_free_cell_centres_two_steps_apart(env):
    for seed in range(30):
        obs, _ = env.reset(seed=seed)
        start = env.point_cell(obs["achieved_goal"])
        goal = env.point_cell(env.goal)
        assert env.maze[tuple(start)] == 0 and env.maze[tuple(goal)] == 0
        np.testing.assert_allclose(obs["achieved_goal"][:2], env.cell_center(start), atol=2e-3)
        np.testing.assert_allclose(obs["achieved_goal"][2], GRIPPER_Z, atol=2e-3)
        np.testing.assert_allclose(env.goal, at(env, tuple(goal)), atol=1e-12)
        assert bfs_steps(env.maze, tuple(start))[tuple(goal)] >= 2
        np.testing.assert_array_equal(obs["desired_goal"], env.goal.astype(np.float32))


# ---------------------------------------------------------------- walls


def test_walls_block_the_gripper_by_contact(env):
    maze = open_maze()
    maze[1:-1, 6] = 1  # a vertical wall with no gate
    env.reset(options={"maze": maze, "start_cell": (4, 4), "goal_cell": (4, 2)})
    start = grip(env)
    wall_face = env.grid_origin[1] + 6 * env.cell_size
    push = np.array([0.0, 1.0, 0.0, 0.0])
    ys = []
    for _ in range(100):
        obs, *_ = env.step(push)
        cell = env.point_cell(obs["achieved_goal"])
        assert maze[tuple(cell)] == 0, "the grip site entered a wall cell"
        ys.append(obs["achieved_goal"][1])
    assert ys[2] - start[1] > 0.02, "it moves while the path is free"
    assert max(ys) < wall_face - 0.01, "the fingers (1.5 cm half-width) stay out of the wall"
    assert ys[-1] > wall_face - 0.02, "it is pressed against the wall"
    assert {"wall_4_6"} & wall_contacts(env), "the wall stops it by contact"
    # The same push with that wall switched off carries the gripper through: the contacts did it.
    env.set_replay_state(open_maze(), env.goal, env.get_replay_state())
    for _ in range(10):
        obs, *_ = env.step(push)
    assert obs["achieved_goal"][1] > wall_face + env.cell_size / 2


def test_gripper_never_enters_a_wall_under_random_pushes(env):
    rng = np.random.default_rng(3)
    for seed in range(3):
        env.reset(seed=seed)
        for k in range(150):
            if k % 15 == 0:
                action = rng.uniform(-1, 1, 4)
                action[:2] /= np.abs(action[:2]).max()  # full push, held for 15 steps
            obs, *_ = env.step(action)
            assert env.maze[tuple(env.point_cell(obs["achieved_goal"]))] == 0
            assert abs(obs["achieved_goal"][2] - GRIPPER_Z) < 5e-3, "height stays fixed"
    penetration = min([c.dist for c in env.data.contact[: env.data.ncon]], default=0.0)
    assert penetration > -2e-3


# ---------------------------------------------------------------- geodesic distance


def test_geodesic_is_euclidean_in_the_open(env):
    env.reset(options={"maze": open_maze(), "start_cell": (2, 2), "goal_cell": (5, 5)})
    rng = np.random.default_rng(0)
    offsets = np.c_[rng.uniform(-0.024, 0.024, (50, 2)), rng.uniform(-5e-3, 5e-3, 50)]
    in_goal_cell = env.goal + offsets
    np.testing.assert_allclose(
        env.geodesic_distance(in_goal_cell), np.linalg.norm(in_goal_cell - env.goal, axis=1)
    )
    in_line = np.array([at(env, cell) for cell in [(5, 8), (5, 1), (1, 5), (8, 5)]])
    np.testing.assert_allclose(
        env.geodesic_distance(in_line), np.linalg.norm(in_line - env.goal, axis=1), rtol=1e-12
    )
    anywhere = np.c_[
        rng.uniform(env.subgoal_low[:2], env.subgoal_high[:2], (200, 2)), np.full(200, GRIPPER_Z)
    ]
    euclid = np.linalg.norm(anywhere - env.goal, axis=1)
    geodesic = env.geodesic_distance(anywhere)
    assert (geodesic >= euclid - 1e-12).all(), "never below the straight line"
    assert (geodesic <= np.sqrt(2) * euclid + 1e-9).all(), "at most the grid (Manhattan) detour"
    assert env.geodesic_distance(anywhere.reshape(4, 50, 3)).shape == (4, 50)


def test_geodesic_goes_around_a_wall(env):
    maze = open_maze()
    maze[1:-1, 5] = 1
    maze[1, 5] = 0  # one gate, in the first row
    env.reset(options={"maze": maze, "start_cell": (7, 7), "goal_cell": (7, 3)})
    point = at(env, (7, 7))
    gate = at(env, (1, 5))
    around = np.linalg.norm(point - gate) + np.linalg.norm(gate - env.goal)
    geodesic = float(env.geodesic_distance(point))
    assert geodesic > 2.5 * np.linalg.norm(point - env.goal)
    assert geodesic >= around
    assert geodesic == pytest.approx(16 * env.cell_size)  # the BFS steps: 6 + 2 + 6 + 2
    # Points in a wall cell or off the grid take the value of the nearest free cell.
    in_wall = at(env, (7, 5)) + [0.0, 0.02, 0.0]  # the right half of the wall cell
    beside = np.array([*env.grid_origin + np.array([7.5, 6.0]) * env.cell_size, GRIPPER_Z])
    np.testing.assert_allclose(env.geodesic_distance(in_wall), env.geodesic_distance(beside))
    off_grid = np.array([env.grid_origin[0] - 0.3, point[1], GRIPPER_Z])
    assert np.isfinite(env.geodesic_distance(off_grid))


def test_geodesic_decreases_along_bfs_paths_and_is_continuous(env):
    rng = np.random.default_rng(1)
    cs = env.cell_size
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        steps = env.goal_steps()
        cells = [tuple(env.point_cell(obs["achieved_goal"]))]
        while steps[cells[-1]] > 0:
            r, c = cells[-1]
            cells.append(
                next(
                    (r + dr, c + dc)
                    for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))
                    if steps[r + dr, c + dc] == steps[r, c] - 1
                )
            )
        centres = np.array([at(env, cell) for cell in cells])
        np.testing.assert_allclose(
            env.geodesic_distance(centres), steps[tuple(np.array(cells).T)] * cs, atol=1e-12
        )
        fractions = np.linspace(0.0, 1.0, 21)[:, None, None]
        along = (centres[:-1] + fractions * (centres[1:] - centres[:-1])).transpose(1, 0, 2)
        assert np.all(np.diff(env.geodesic_distance(along.reshape(-1, 3))) <= 1e-12)
        # Continuous across each side shared by two free cells; a jump only into the goal's cell.
        goal_cell = tuple(env.point_cell(env.goal))
        free = np.argwhere(env.maze == 0)
        for a in free[rng.integers(len(free), size=100)]:
            step = np.array([(1, 0), (0, 1)][rng.integers(2)])
            if env.maze[tuple(a + step)]:
                continue
            edge = env.cell_center(a) + step * cs / 2 + step[::-1] * rng.uniform(-0.5, 0.5) * cs
            both = np.array([[*(edge + e * step), GRIPPER_Z] for e in (-1e-9, 1e-9)])
            jump = abs(np.subtract(*env.geodesic_distance(both)))
            touches_goal = goal_cell in (tuple(a), tuple(a + step))
            assert jump < (0.21 * cs if touches_goal else 1e-7)


# ---------------------------------------------------------------- API


def test_spaces_step_and_reward(env):
    obs, info = env.reset(seed=0)
    assert info == {}
    assert env.observation_space.contains(obs)
    assert obs["observation"].shape == (3 + H * W,) and obs["observation"].dtype == np.float32
    assert obs["achieved_goal"].shape == obs["desired_goal"].shape == (3,)
    assert obs["achieved_goal"].dtype == obs["desired_goal"].dtype == np.float32
    np.testing.assert_array_equal(obs["observation"][:3], obs["achieved_goal"])
    np.testing.assert_array_equal(obs["observation"][3:], env.maze.ravel())
    assert env.action_space.shape == (4,) and env.action_space.dtype == np.float32
    assert (env.action_space.low == -1).all() and (env.action_space.high == 1).all()
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert reward == -1.0 and terminated is False and truncated is False
    assert info == {"is_success": False}
    # Starting on the goal succeeds at once.
    env.reset(options={"start_cell": (4, 4), "goal_cell": (4, 4), "maze": open_maze()})
    _, reward, _, _, info = env.step(np.zeros(4))
    assert reward == 0.0 and info["is_success"] is True
    achieved = np.zeros((2, 3, 3))
    desired = np.zeros((2, 3, 3))
    desired[0, 1, 0] = 0.06
    desired[1, 2, 1] = 0.04
    np.testing.assert_array_equal(
        env.compute_reward(achieved, desired, {}), [[0.0, -1.0, 0.0], [0.0, 0.0, 0.0]]
    )


def test_subgoal_box_and_model_stay_put(env):
    model = env.model
    obs, _ = env.reset(seed=4)
    assert env.model is model, "the model is compiled once"
    assert np.all(env.subgoal_low < env.subgoal_high)
    np.testing.assert_allclose(env.subgoal_high[2] - env.subgoal_low[2], 0.01, atol=1e-6)
    assert np.all(obs["achieved_goal"] >= env.subgoal_low - 1e-3)
    assert np.all(obs["achieved_goal"] <= env.subgoal_high + 1e-3)
    walls = [model.geom(f"wall_{r}_{c}").id for r in range(H) for c in range(W)]
    np.testing.assert_array_equal(model.geom_contype[walls], env.maze.ravel())
    np.testing.assert_array_equal(model.geom_rgba[walls, 3], env.maze.ravel())


def test_gymnasium_make_truncates_at_225():
    importlib.reload(trainer.envs)  # registering twice is harmless
    env = gymnasium.make("dipper/FourRoomMaze-v0")
    env.reset(seed=0)
    for t in range(1, 226):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert not terminated
        assert truncated == (t == 225)
    env.close()


def test_render_shows_the_maze_and_goal():
    env = FourRoomMazeEnv(render_mode="rgb_array", width=96, height=80)
    env.reset(seed=2)
    image = env.render()
    env.close()
    assert image.shape == (80, 96, 3) and image.dtype == np.uint8
    assert image.std() > 10
    red = (image[..., 0] > 150) & (image[..., 1] < 80) & (image[..., 2] < 80)
    assert red.sum() > 3, "the goal sphere is drawn"
    assert FourRoomMazeEnv().render() is None


def test_replay_state_round_trip(env):
    env.reset(seed=11)
    rng = np.random.default_rng(2)
    for _ in range(10):
        env.step(rng.uniform(-1, 1, 4))
    maze, goal, position = env.maze.copy(), env.goal.copy(), grip(env)
    state = env.get_replay_state()
    assert state.dtype == np.float64 and state.shape == (env.model.nq + env.model.nv,)
    for _ in range(10):
        env.step(rng.uniform(-1, 1, 4))
    env.reset(seed=12)
    env.set_replay_state(maze, goal, state)
    np.testing.assert_allclose(grip(env), position, atol=1e-12)
    assert np.array_equal(env.maze, maze) and np.array_equal(env.goal, goal)
    target = env.model.site("target0").id
    np.testing.assert_allclose(env.data.site_xpos[target], goal, atol=1e-12)
    other = FourRoomMazeEnv()
    other.set_replay_state(maze, goal, state)
    np.testing.assert_allclose(grip(other), position, atol=1e-12)


def test_waypoint_walks_a_shortest_path_toward_the_goal():
    """The oracle's subgoal: 3 BFS steps nearer the goal, on a free cell; the goal when nearer."""
    import gymnasium as gym

    import trainer.envs  # noqa: F401

    env = gym.make("dipper/FourRoomMaze-v0")
    env.reset(seed=5)
    maze = env.unwrapped
    steps = maze.goal_steps()
    for cell in map(tuple, np.argwhere(steps > 3)[:10]):
        point = np.array([*maze.cell_center(cell), 0.425])
        waypoint = maze.waypoint(point, 3)
        target = tuple(maze.point_cell(waypoint))
        assert steps[target] == steps[cell] - 3
        assert abs(target[0] - cell[0]) + abs(target[1] - cell[1]) <= 3
    near = tuple(np.argwhere(steps == 2)[0])
    np.testing.assert_allclose(maze.waypoint(np.array([*maze.cell_center(near), 0.425]), 3), maze.goal)
    env.close()


def test_the_maze_controller_follows_the_shortest_path_to_the_goal(env):
    """``demo_action`` (``--algo dac``'s demonstration): from every seed tried it reaches the goal, and it
    never takes more env steps than 3 per BFS step of the start's cell plus the last cell's settling."""
    from trainer.demos import record_demo

    for seed in range(4):
        demo = record_demo("maze", seed)
        distance = np.linalg.norm(demo.achieved - demo.desired_goal, axis=-1)
        first = int(np.argmax(distance <= 0.05))
        env.reset(seed=seed)
        start_steps = env.goal_steps()[tuple(env.point_cell(demo.achieved[0]))]
        assert demo.success and distance[first] <= 0.05 and 0 < first <= 3 * start_steps + 5


def test_the_raps_reach_primitive_goes_straight_to_its_point(env):
    """``--algo raps``'s *reach* on the maze: in an open maze, k = 15 steps of it from the centre end
    within 1 cm of the point its arguments name, moving along the straight line to it."""
    from trainer.raps import Primitives

    env.reset(options={"maze": open_maze(), "start_cell": (4, 4), "goal_cell": (2, 2)})
    primitives = Primitives("maze", env.subgoal_low, env.subgoal_high)
    primitives.reset(env)
    target = at(env, (7, 7))
    span = env.subgoal_high[:2] - env.subgoal_low[:2]
    action = np.array([1.0, *((target[:2] - env.subgoal_low[:2]) / span * 2 - 1)], np.float32)
    np.testing.assert_allclose(primitives.target(action, env._get_obs())[:2], target[:2], atol=1e-6)
    start, obs = grip(env), env._get_obs()
    off_line = []
    primitives.begin(env, obs, action)
    for _ in range(15):
        obs, *_ = env.step(primitives.act(env, obs))
        point = obs["achieved_goal"][:2] - start[:2]
        line = (target[:2] - start[:2]) / np.linalg.norm(target[:2] - start[:2])
        off_line.append(abs(point[0] * line[1] - point[1] * line[0]))
    assert np.linalg.norm(obs["achieved_goal"][:2] - target[:2]) < 0.01
    assert max(off_line) < 0.01
