"""The tasks the trainer knows: how to build each environment and how a person judges progress."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import gymnasium as gym
import numpy as np

import trainer.gl  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
import trainer.envs  # noqa: F401  (registers the dipper environments)


def maze_progress(env: gym.Env, achieved: np.ndarray) -> np.ndarray:
    """Per higher-level step, how much closer the gripper got to the goal around the walls (m)."""
    distance = env.unwrapped.geodesic_distance(achieved)  # (L, k + 1)
    return distance[:, 0] - distance[:, -1]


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

    def make(self, **kwargs) -> gym.Env:
        return gym.make(self.gym_id, max_episode_steps=self.horizon, **kwargs)


TASKS: dict[str, TaskSpec] = {
    "maze": TaskSpec("maze", "dipper/FourRoomMaze-v0", 225, 15, 110, maze_progress),
}
