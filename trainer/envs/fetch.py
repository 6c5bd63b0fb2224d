"""Push and pick-and-place with the Fetch arm (DIPPER paper, appendix A.5.2).

Thin subclasses of gymnasium-robotics' ``MujocoFetchPushEnv`` and ``MujocoFetchPickAndPlaceEnv``
(the envs behind ``FetchPush-v4`` / ``FetchPickAndPlace-v4``: same model, physics, goal sampling,
sparse reward and 0.05 success radius) that add what the DIPPER trainer needs:

- the A.5.2 observation ``[p, o, q, e]`` (20 values, float32): grip position ``p`` (3), block
  position ``o`` (3), block relative to the grip ``q = o - p`` (3), and ``e`` (11): the block's
  linear velocity relative to the grip (3) and angular velocity (3), the grip's linear velocity
  (3) and the two finger velocities (2), each per env step as Fetch scales them. Fetch's finger
  positions and block Euler angles are left out, as the paper's sizes (3, 3, 3, 11) say;
  ``achieved_goal`` is the block position, ``desired_goal`` the goal;
- ``subgoal_low`` / ``subgoal_high``: the box the higher level's subgoals (block positions) live in;
- ``get_replay_state`` / ``set_replay_state``: the physics state (qpos, qvel) for clips; these
  tasks have no per-episode context; ``restart_from(state)`` installs one under the reset's goal;
- ``demo_action(obs)``: a scripted controller that reads the true state (privileged) and solves
  the task; ``trainer.demos`` records the one demonstration of §5 with it;
- ``camera`` and ``_see_through`` for ``trainer.clips.ClipRenderer``.

The mocap is re-placed on the gripper at every step (Fetch's ``mocap_set_action``), so qpos and
qvel are the whole state and a replayed state steps on exactly as the original did.
"""

from __future__ import annotations

import trainer.gl  # noqa: F401  (must precede `import mujoco`: picks the offscreen GL backend)

from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium_robotics.envs.fetch.pick_and_place import MujocoFetchPickAndPlaceEnv
from gymnasium_robotics.envs.fetch.push import MujocoFetchPushEnv

BLOCK_HALF = 0.025
"""Half the side of Fetch's cube (geom ``object0``), metres."""
SUBGOAL_XY_MARGIN = 0.05
"""The subgoal box reaches this far past the ±0.15 m ranges the block and goal are drawn from."""
PUSH_SUBGOAL_Z_HALF_RANGE = 0.005
"""Push: the block stays on the table, so the box is this thin around the block's resting height."""
PICK_SUBGOAL_Z_RANGE = 0.45
"""Pick-and-place: subgoal heights from the table-resting block up to the highest goal (+0.45 m)."""
ACTION_SCALE = 0.05
"""Metres of mocap offset per unit of action (Fetch's ``pos_ctrl *= 0.05``)."""
FINGER_JOINTS = ("robot0:l_gripper_finger_joint", "robot0:r_gripper_finger_joint")


class _DipperFetch:
    """What both tasks add to their gymnasium-robotics base (mixed in before it)."""

    subgoal_z_range: tuple[float, float]  # (below, above) the block's resting height

    def _dipper_setup(self) -> None:
        self.observation_space = spaces.Dict(
            {
                "observation": spaces.Box(-np.inf, np.inf, (20,), np.float32),
                "achieved_goal": spaces.Box(-np.inf, np.inf, (3,), np.float32),
                "desired_goal": spaces.Box(-np.inf, np.inf, (3,), np.float32),
            }
        )
        centre = self.initial_gripper_xpos[:2]
        half = max(self.obj_range, self.target_range) + SUBGOAL_XY_MARGIN
        below, above = self.subgoal_z_range
        self.subgoal_low = np.array([*(centre - half), self.height_offset - below], np.float32)
        """Low corner of the subgoal box (block positions the higher level may propose)."""
        self.subgoal_high = np.array([*(centre + half), self.height_offset + above], np.float32)
        """High corner of the subgoal box."""
        self._finger_qpos = [self.model.joint(name).qposadr[0] for name in FINGER_JOINTS]
        gripper = {self.model.body(name).id for name in
                   ("robot0:gripper_link", "robot0:l_gripper_finger_link", "robot0:r_gripper_finger_link")}
        self._see_through = {
            g for g in range(self.model.ngeom)
            if self.model.body(self.model.geom_bodyid[g]).name.startswith("robot0:")
            and self.model.geom_bodyid[g] not in gripper
        }
        """The arm above the gripper: the clip renderer hides it so it never covers the block."""
        self.camera = mujoco.MjvCamera()
        """The clip camera: over the robot's shoulder, looking down at the table."""
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.lookat[:] = (*centre, self.height_offset)
        self.camera.distance = 1.1
        self.camera.azimuth = 180.0
        self.camera.elevation = -50.0

    def _step_callback(self) -> None:
        super()._step_callback()  # push: pins the fingers closed, then mj_forward
        if not self.block_gripper:
            # mj_step leaves positions and velocities from before its last integration; bring them
            # up to qpos and qvel so an observation is a function of the replay state
            mujoco.mj_forward(self.model, self.data)

    # ---------------------------------------------------------------- observation (A.5.2)

    def _get_obs(self) -> dict[str, np.ndarray]:
        (grip_pos, object_pos, object_rel_pos, _fingers, _rot, object_velp, object_velr, grip_velp,
         gripper_vel) = self.generate_mujoco_observations()
        state = np.concatenate([grip_pos, object_pos, object_rel_pos,
                                object_velp, object_velr, grip_velp, gripper_vel]).astype(np.float32)
        return {
            "observation": state,
            "achieved_goal": object_pos.astype(np.float32),
            "desired_goal": np.asarray(self.goal, np.float32) if len(self.goal) else np.zeros(3, np.float32),
        }

    # ---------------------------------------------------------------- replay (clips, 3-D view)

    def get_replay_state(self) -> np.ndarray:
        """The physics state: ``qpos`` and ``qvel`` concatenated, float64."""
        return np.concatenate([self.data.qpos, self.data.qvel])

    def set_replay_state(self, context: np.ndarray, goal: np.ndarray, state: np.ndarray) -> None:
        """Install a goal and a physics state (``context`` is empty for these tasks); ``mj_forward``."""
        state = np.asarray(state, np.float64)
        self.goal = np.array(goal, np.float64).reshape(3)
        self.data.qpos[:] = state[: self.model.nq]
        self.data.qvel[:] = state[self.model.nq:]
        mujoco.mj_forward(self.model, self.data)

    def restart_from(self, state: np.ndarray) -> dict[str, np.ndarray]:
        """Install a physics state under the goal the last reset drew; the observation there
        (``--grasped-start``: a training episode begins with the block held)."""
        self.set_replay_state(np.empty(0), self.goal, state)
        return self._get_obs()

    def finger_width(self) -> float:
        """Opening between the fingers, metres (0 closed, 0.1 wide open)."""
        return float(self.data.qpos[self._finger_qpos].sum())

    # ---------------------------------------------------------------- scripted controller

    def _move(self, grip: np.ndarray, target: np.ndarray, gripper: float) -> np.ndarray:
        """The action that puts the mocap on ``target`` (as far as one step allows)."""
        delta = np.clip((target - grip) / ACTION_SCALE, -1.0, 1.0)
        return np.array([*delta, gripper], np.float32)


class PushEnv(_DipperFetch, MujocoFetchPushEnv):
    """``FetchPush-v4`` with the DIPPER additions (module docstring); the gripper stays closed."""

    subgoal_z_range = (PUSH_SUBGOAL_Z_HALF_RANGE, PUSH_SUBGOAL_Z_HALF_RANGE)

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._dipper_setup()

    def demo_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Push the block to the goal: get behind it on the goal line, then push along that line.

        Stateless: each step recomputes the push direction ``u`` (block to goal, in the plane).
        When the grip is behind the block (more than 2 cm back along ``u``, within 1.5 cm of the
        line, at table height) it pushes: a step of at most 2 cm along ``u`` (never past the goal,
        so the block does not slide beyond it) plus half the sideways error back onto the line.
        Otherwise it goes to the point 6 cm behind the block, first rising 5 cm clear of the
        table when it is within 8 cm of the block, so it does not knock it. It stops within
        1 cm of the goal.
        """
        grip, block, goal = (np.asarray(obs[key], np.float64) for key in ("observation", "achieved_goal", "desired_goal"))
        grip = grip[:3]
        to_goal = (goal - block)[:2]
        distance = float(np.linalg.norm(to_goal))
        push_z = self.height_offset
        if distance < 0.01:
            return self._move(grip, np.array([*grip[:2], push_z]), -1.0)
        u = to_goal / distance
        offset = (grip - block)[:2]
        along = float(offset @ u)
        sideways = offset - along * u
        if along < -0.02 and np.linalg.norm(sideways) < 0.015 and grip[2] < push_z + 0.02:
            target_xy = grip[:2] + min(0.02, distance) * u - 0.5 * sideways
            return self._move(grip, np.array([*target_xy, push_z]), -1.0)
        behind = block[:2] - 0.06 * u
        clear_z = push_z + 0.05
        if np.linalg.norm(grip[:2] - behind) > 0.01:
            if np.linalg.norm(offset) < 0.08 and grip[2] < clear_z - 0.01:
                return self._move(grip, np.array([*grip[:2], clear_z]), -1.0)  # rise clear first
            return self._move(grip, np.array([*behind, max(grip[2], clear_z) if np.linalg.norm(offset) < 0.08
                                               else push_z]), -1.0)
        return self._move(grip, np.array([*behind, push_z]), -1.0)  # descend behind the block


class PickAndPlaceEnv(_DipperFetch, MujocoFetchPickAndPlaceEnv):
    """``FetchPickAndPlace-v4`` with the DIPPER additions (module docstring)."""

    subgoal_z_range = (0.0, PICK_SUBGOAL_Z_RANGE)

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._dipper_setup()

    def demo_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Reach over the block, descend with the fingers open, grasp, lift and carry to the goal.

        Stateless: the phase follows from the true state. With the block between the fingers
        (within 2 cm of the grip) and the fingers closed on it (opening under 5.5 cm) it carries
        the block to the goal, lifting first so it does not drag on the table; with the block
        between open fingers it closes them in place; with the grip within 1 cm of above the block
        it descends, fingers open; otherwise it goes to 6 cm above the block, fingers open.
        """
        grip, block, goal = (np.asarray(obs[key], np.float64) for key in ("observation", "achieved_goal", "desired_goal"))
        grip = grip[:3]
        between = np.linalg.norm(block - grip) < 0.02
        if between and self.finger_width() < 2 * BLOCK_HALF + 0.005:
            if block[2] < self.height_offset + 0.02 and np.linalg.norm((goal - block)[:2]) > 0.03:
                target = np.array([*grip[:2], max(goal[2], self.height_offset + 0.03)])  # lift first
            else:
                target = goal
            return self._move(grip, target, -1.0)
        if between:
            return self._move(grip, block, -1.0)  # close on the block
        above = block + np.array([0.0, 0.0, 0.06])
        if np.linalg.norm((grip - block)[:2]) < 0.01 and grip[2] < above[2] + 0.01:
            return self._move(grip, block, 1.0)  # descend, fingers open
        return self._move(grip, above, 1.0)
