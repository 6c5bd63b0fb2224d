"""RAPS, parameterised action primitives (Dalal et al., 2021): ``--algo raps``'s hand-written controllers.

The higher level is SAC (the same as HIER's) over one continuous vector: a score per primitive,
then every primitive's arguments in [-1, 1]. The primitive with the highest score runs with its own
arguments, for exactly k env steps (the task's subgoal period, so every algo's episodes keep the
same length and budget; a primitive that is done early holds still), and the higher level sees
the state after it. The primitives, as the paper's A.2 lists them:

- maze: *reach* (x, y): move in a straight line toward that point of the subgoal box;
- push and pick-and-place: *gripper-reach* (x, y, z) toward a point of the subgoal box, keeping the
  fingers as the last open/close left them; *gripper-open*; *gripper-close*;
- kitchen, the RAPS paper's Franka set in this task's terms (each through the site-Jacobian
  Cartesian control the scripted demonstration uses, ``KitchenMicrowaveEnv.move_toward``):
  *reach* (x, y, z) to a point of the subgoal box's hand coordinates; *grasp* (x, y, z): reach
  there with the fingers open and close them once within ``GRASP_TOLERANCE``; *lift* (d): up or down
  by d · ``KITCHEN_MOVE``; *push* (d) and *pull* (d): away from or toward the robot (world ±y) by
  (d + 1)/2 · ``KITCHEN_MOVE``; *rotate* (a): turn the gripper to a · ``KITCHEN_TURN`` of yaw about
  the vertical from its start orientation (later moves keep it); *open*; *close*. Moves keep the
  fingers and the orientation as the last primitives left them; the targets of relative moves are
  fixed when the call starts and clipped to the subgoal box.
"""

from __future__ import annotations

import numpy as np

ACTION_SCALE = 0.05
"""Metres the mocap target moves per unit action, on the maze and the Fetch tasks alike."""
KITCHEN_MOVE = 0.25
"""Metres a kitchen *lift*, *push* or *pull* moves at full argument."""
KITCHEN_TURN = np.pi / 2
"""Radians of yaw a kitchen *rotate* turns to at argument ±1."""
GRASP_TOLERANCE = 0.02
"""Metres from its point at which the kitchen's *grasp* closes the fingers."""
SETS: dict[str, tuple[tuple[str, int], ...]] = {
    "maze": (("reach", 2),),
    "push": (("reach", 3), ("open", 0), ("close", 0)),
    "pick_and_place": (("reach", 3), ("open", 0), ("close", 0)),
    "kitchen": (("reach", 3), ("grasp", 3), ("lift", 1), ("push", 1), ("pull", 1), ("rotate", 1),
                ("open", 0), ("close", 0)),
}
"""Each task's primitives: names and argument counts, in the order of the higher level's scores."""
ENVS = tuple(SETS)
"""The tasks with a primitive set."""


class _Call:
    """One env's running primitive call and what the last calls left: fingers and orientation."""

    def __init__(self, rotation: np.ndarray | None):
        self.name, self.aim = "", np.zeros(3)
        self.gripper = 1.0  # the fingers' command: +1 open, -1 closed
        self.rotation = rotation  # kitchen: the gripper's world orientation to hold


class Primitives:
    """A task's primitive set: ``names``, each one's argument count, and the controllers.

    Per primitive call: ``begin`` with the higher level's action at the state the call starts from,
    then ``act`` once per env step."""

    def __init__(self, env_name: str, subgoal_low: np.ndarray, subgoal_high: np.ndarray):
        if env_name not in ENVS:
            raise ValueError(f"no RAPS primitives for {env_name!r}; use one of {', '.join(ENVS)}")
        self.env_name = env_name
        self.names = tuple(name for name, _ in SETS[env_name])
        self.arg_dims = tuple(dims for _, dims in SETS[env_name])
        self.low, self.high = np.asarray(subgoal_low, np.float64), np.asarray(subgoal_high, np.float64)
        self._calls: dict[int, _Call] = {}  # per env (id of the unwrapped env)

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

    def aim(self, action: np.ndarray, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Where the call of ``action`` from ``obs`` moves the grip (world position; the maze's is
        its achieved goal): *reach*'s and *grasp*'s point, a relative move's end, else where it is."""
        index, args = self.decode(action)
        name, grip = self.names[index], self._grip(obs)
        if name in ("reach", "grasp"):
            return self.reach_target(args, grip)
        shift = np.zeros(3)
        if name == "lift":
            shift[2] = args[0] * KITCHEN_MOVE
        elif name in ("push", "pull"):
            shift[1] = (np.clip(args[0], -1, 1) + 1) / 2 * KITCHEN_MOVE * (1 if name == "push" else -1)
        return np.clip(grip + shift, self.low[:3], self.high[:3]) if shift.any() else grip

    def target(self, action: np.ndarray, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Where a primitive call aims, in goal space, for clips and the 3-D view: its ``aim``, with the
        rest of the achieved goal (Fetch's: the block, for calls that move nothing; the kitchen's door)."""
        index, _ = self.decode(action)
        achieved = np.asarray(obs["achieved_goal"], np.float64).copy()
        if self.env_name in ("push", "pick_and_place"):
            return (self.aim(action, obs) if self.names[index] == "reach" else achieved).astype(np.float32)
        aim = self.aim(action, obs)
        achieved[: len(aim)] = aim
        return achieved.astype(np.float32)

    def _grip(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self.env_name in ("push", "pick_and_place"):
            return np.asarray(obs["observation"][:3], np.float64)
        achieved = np.asarray(obs["achieved_goal"], np.float64)
        return achieved if self.env_name == "maze" else achieved[:3]  # the kitchen's: the hand, not the door

    def reset(self, env) -> None:
        """A new episode: the fingers start open (the resets open them), the gripper at its start orientation."""
        unwrapped = env.unwrapped
        self._calls[id(unwrapped)] = _Call(getattr(unwrapped, "home_rotation", None))

    def begin(self, env, obs: dict[str, np.ndarray], action: np.ndarray) -> None:
        """Start the primitive call ``action`` picks at ``obs``: fix its aim, and the fingers or
        orientation it commands."""
        call = self._calls[id(env.unwrapped)]
        index, args = self.decode(action)
        call.name, call.aim = self.names[index], self.aim(action, obs)
        if call.name in ("open", "close"):
            call.gripper = 1.0 if call.name == "open" else -1.0
        elif call.name == "grasp":
            call.gripper = 1.0
        elif call.name == "rotate":
            yaw = float(np.clip(args[0], -1, 1)) * KITCHEN_TURN
            c, s = np.cos(yaw), np.sin(yaw)
            call.rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ env.unwrapped.home_rotation

    def act(self, env, obs: dict[str, np.ndarray]) -> np.ndarray:
        """One env step of the running call (``begin``), from ``obs``."""
        call = self._calls[id(env.unwrapped)]
        grip = self._grip(obs)
        if self.env_name == "maze":  # a planar mocap step toward the point
            step = np.zeros(4, np.float32)
            step[:2] = np.clip((call.aim[:2] - grip[:2]) / ACTION_SCALE, -1, 1)
            return step
        if self.env_name == "kitchen":
            if call.name == "grasp" and np.linalg.norm(call.aim - grip) < GRASP_TOLERANCE:
                call.gripper = -1.0  # at the point: close, and stay closed for the calls after
            return env.unwrapped.move_toward(call.aim, call.gripper, call.rotation)
        delta = np.clip((call.aim - grip) / ACTION_SCALE, -1, 1)
        return np.array([*delta, call.gripper], np.float32)
