"""The tasks the trainer knows: how to build each environment and how a person judges progress.

Importing this module is cheap (numpy, and ``trainer.gl`` setting ``MUJOCO_GL``, which must happen
before anything imports mujoco): gymnasium, MuJoCo and the environments' registration
come with the first ``TaskSpec.make``, so the command line (``trainer.config`` validates names
against ``TASKS``) starts without them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

import trainer.gl  # noqa: F401  (cheap: sets MUJOCO_GL before anything, the 3-D view included, imports mujoco)

if TYPE_CHECKING:
    import gymnasium as gym


def maze_progress(env: gym.Env, achieved: np.ndarray) -> np.ndarray:
    """Per higher-level step, how much closer the gripper got to the goal around the walls (m)."""
    distance = env.unwrapped.geodesic_distance(achieved)  # (L, k + 1)
    return distance[:, 0] - distance[:, -1]


def _goal_distance(env: gym.Env, achieved: np.ndarray) -> np.ndarray:
    return np.linalg.norm(achieved - np.asarray(env.unwrapped.goal, np.float32)[:3], axis=-1)


def push_progress(env: gym.Env, achieved: np.ndarray) -> np.ndarray:
    """Per higher-level step, how much closer the block got to the goal (m)."""
    distance = _goal_distance(env, achieved)  # (L, k + 1)
    return distance[:, 0] - distance[:, -1]


LIFT_CREDIT = 0.5
"""Pick-and-place teacher: metres of goal distance one metre of lift is worth, ..."""
LIFT_CAP = 0.05
"""... for the first 5 cm the block is off the table, ..."""
LIFT_FAR = 0.05
"""... in full while the block is at least this far from the goal in the plane (m), less nearer."""


def pick_and_place_potential(env: gym.Env, achieved: np.ndarray) -> np.ndarray:
    """Φ(b) = ‖b − g‖ − LIFT_CREDIT · min(lift, LIFT_CAP) · min(1, ‖b_xy − g_xy‖ / LIFT_FAR).

    lift = the block's height above where it rests on the table. A watcher sees picking the block
    up as progress even when the goal is on the table, where lifting adds to ‖b − g‖; the credit
    fades as the block comes over the goal, where setting it down (or into the air goal) counts.
    """
    goal = np.asarray(env.unwrapped.goal, np.float32)[:3]
    lift = np.clip(achieved[..., 2] - env.unwrapped.height_offset, 0.0, LIFT_CAP)
    planar = np.linalg.norm(achieved[..., :2] - goal[:2], axis=-1)
    return _goal_distance(env, achieved) - LIFT_CREDIT * lift * np.minimum(1.0, planar / LIFT_FAR)


def pick_and_place_progress(env: gym.Env, achieved: np.ndarray) -> np.ndarray:
    """Per higher-level step, the decrease of ``pick_and_place_potential`` (m)."""
    potential = pick_and_place_potential(env, achieved)  # (L, k + 1)
    return potential[:, 0] - potential[:, -1]


AIR_GOAL = 0.01
"""Metres above the block's resting height from which a pick-and-place goal is "in the air"."""


def pick_and_place_goal_kind(env: gym.Env, obs: dict[str, np.ndarray]) -> str:
    """"air" where the episode's goal is above the table (the block must be lifted), else "table"
    (FetchPickAndPlace puts about half its goals in the air)."""
    return "air" if float(obs["desired_goal"][2]) > env.unwrapped.height_offset + AIR_GOAL else "table"


def kitchen_progress(env: gym.Env, achieved: np.ndarray) -> np.ndarray:
    """Per higher-level step, how much nearer the microwave is to open: hand to handle, then door (m)."""
    remaining = env.unwrapped.distance_to_open(achieved)  # (L, k + 1)
    return remaining[:, 0] - remaining[:, -1]


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    name: str
    gym_id: str
    horizon: int
    """environment steps per episode (A.2: 225 for the maze)"""
    subgoal_period: int
    """k: low-level steps per subgoal (A.2: 15 for the maze)"""
    context_dims: int
    """trailing observation dims that are constant within an episode (the maze cells)"""
    progress: Callable[[gym.Env, np.ndarray], np.ndarray]
    """the scripted teacher's per-step measure: achieved goals (L, k + 1, G) -> (L,)"""
    demo: bool = False
    """whether every algorithm gets one scripted demonstration and the lower level's imitation loss
    (§5: pick and place, push and kitchen; ``trainer.demos``)"""
    controller: bool = True
    """whether the env has a scripted controller (``demo_action``) to record a demonstration with: every
    task; on the maze only ``--algo dac`` uses it"""
    goal_kind: Callable[[gym.Env, dict], str] | None = None
    """the kind of an episode's goal from its first observation, for `dipper eval`'s success per kind
    (pick-and-place: in the air or on the table); None where goals are of one kind"""
    held_axis: int | None = None
    """the achieved-goal coordinate that moves only while the demonstration holds its object
    (pick-and-place: the block's height; the kitchen: the door's arc): ``--grasped-start`` starts from
    the demonstration's first state where it has moved (``trainer.demos.grasped_state``); None where
    nothing is held (the maze, push)"""

    @property
    def episode_steps(self) -> int:
        """Steps of a training episode: whole subgoal periods (49 of push's 50-step horizon)."""
        return self.horizon // self.subgoal_period * self.subgoal_period

    def make(self, **kwargs) -> gym.Env:
        import gymnasium as gym

        import trainer.envs  # noqa: F401  (registers the dipper environments)

        return gym.make(self.gym_id, max_episode_steps=self.horizon, **kwargs)


TASKS: dict[str, TaskSpec] = {
    "maze": TaskSpec("maze", "dipper/FourRoomMaze-v0", 225, 15, 110, maze_progress),
    "push": TaskSpec("push", "dipper/FetchPush-v0", 50, 7, 0, push_progress, demo=True),
    "pick_and_place": TaskSpec("pick_and_place", "dipper/FetchPickAndPlace-v0", 50, 7, 0, pick_and_place_progress,
                               demo=True, goal_kind=pick_and_place_goal_kind, held_axis=2),
    "kitchen": TaskSpec("kitchen", "dipper/KitchenMicrowave-v0", 225, 15, 0, kitchen_progress, demo=True,
                        held_axis=3),
}
