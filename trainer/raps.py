"""RAPS, parameterised action primitives (Dalal et al., 2021): ``--algo raps``'s hand-written controllers.

The higher level is SAC (the same as HIER's) over one continuous vector: a score per primitive,
then every primitive's arguments in [-1, 1]. The primitive with the highest score runs with its own
arguments, for exactly k env steps (the task's subgoal period, so every algo's episodes keep the
same length and budget; a primitive that is done early holds still), and the higher level sees
the state after it. The primitives, as the paper's A.2 lists them:

- maze: *reach* (x, y): move in a straight line toward that point of the subgoal box;
- push and pick-and-place: *gripper-reach* (x, y, z) toward a point of the subgoal box, keeping the
  fingers as the last open/close left them; *gripper-open*; *gripper-close*.

The kitchen's RAPS set (reach, grasp, lift, push, pull, rotate, ...) is not built yet: ``--algo
raps --env kitchen`` is refused.
"""

from __future__ import annotations

import numpy as np

ACTION_SCALE = 0.05
"""Metres the mocap target moves per unit action, on the maze and the Fetch tasks alike."""
ENVS = ("maze", "push", "pick_and_place")
"""The tasks with a primitive set."""


class Primitives:
    """A task's primitive set: ``names``, each one's argument count, and the controllers."""

    def __init__(self, env_name: str, subgoal_low: np.ndarray, subgoal_high: np.ndarray):
        if env_name not in ENVS:
            raise ValueError(f"no RAPS primitives for {env_name!r}; use one of {', '.join(ENVS)}")
        self.fetch = env_name != "maze"
        self.names = ("reach", "open", "close") if self.fetch else ("reach",)
        self.arg_dims = (3, 0, 0) if self.fetch else (2,)
        self.low, self.high = np.asarray(subgoal_low, np.float64), np.asarray(subgoal_high, np.float64)
        self._gripper: dict[int, float] = {}  # per env: the fingers' last command (+1 open, -1 closed)

    @property
    def action_dim(self) -> int:
        """Length of the higher level's action: one score per primitive, then all the arguments."""
        return len(self.names) + sum(self.arg_dims)

    def decode(self, action: np.ndarray) -> tuple[int, np.ndarray]:
        """The primitive an action picks (the highest score) and its arguments."""
        index = int(np.argmax(action[: len(self.names)]))
        start = len(self.names) + sum(self.arg_dims[:index])
        return index, np.asarray(action[start : start + self.arg_dims[index]], np.float64)

    def reach_target(self, args: np.ndarray, achieved: np.ndarray) -> np.ndarray:
        """*reach*'s point: the arguments mapped onto the subgoal box (the maze keeps the grip's z)."""
        dims = len(args)
        target = np.asarray(achieved, np.float64).copy()
        target[:dims] = self.low[:dims] + (np.clip(args, -1, 1) + 1) / 2 * (self.high[:dims] - self.low[:dims])
        return target

    def target(self, action: np.ndarray, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Where a primitive call aims, in goal space, for clips and the 3-D view: *reach*'s point,
        else the block (open or close move nothing)."""
        index, args = self.decode(action)
        if self.names[index] != "reach":
            return np.asarray(obs["achieved_goal"], np.float32)
        return self.reach_target(args, self._grip(obs)).astype(np.float32)

    def _grip(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.asarray(obs["observation"][:3] if self.fetch else obs["achieved_goal"], np.float64)

    def reset(self, env) -> None:
        """A new episode: the fingers start open (Fetch's reset opens them)."""
        self._gripper[id(env.unwrapped)] = 1.0

    def act(self, env, obs: dict[str, np.ndarray], action: np.ndarray) -> np.ndarray:
        """One env step of the primitive ``action`` picks, from ``obs``."""
        index, args = self.decode(action)
        name, grip = self.names[index], self._grip(obs)
        if not self.fetch:  # the maze: a planar mocap step toward the point
            step = np.zeros(4, np.float32)
            step[:2] = np.clip((self.reach_target(args, grip)[:2] - grip[:2]) / ACTION_SCALE, -1, 1)
            return step
        key = id(env.unwrapped)
        if name in ("open", "close"):
            self._gripper[key] = 1.0 if name == "open" else -1.0
            return np.array([0, 0, 0, self._gripper[key]], np.float32)
        delta = np.clip((self.reach_target(args, grip) - grip) / ACTION_SCALE, -1, 1)
        return np.array([*delta, self._gripper.get(key, 1.0)], np.float32)
