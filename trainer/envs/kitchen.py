"""Franka kitchen, microwave task (DIPPER paper, appendix A.2 and A.5): open the microwave door.

A thin wrapper of gymnasium-robotics' ``FrankaKitchen-v1`` with ``tasks_to_complete=["microwave"]``:
its model, physics, action space (joint velocities of the 9-DoF Franka), observation noise and
success test are used as they are; the wrapper puts the observation in the project's layout
(state, achieved goal and desired goal in a low-dimensional subgoal space), never terminates
early, and adds what the trainer, the clip renderer and the demonstrations need.

Subgoal space (4-D, metres): the end-effector site (x, y, z) and the door's opening as the arc
length its handle has travelled, ``-angle * handle_radius`` (0 closed, growing as it opens). The
end effector says where the hand must go (to the handle, then along the door's arc); the door
opening says whether the task is done. Either alone is not enough: the door angle cannot ask for
a reach, and the hand position does not tell an open door from a closed one. The handle position
is a function of the angle, so one number covers the door. The angle is scaled by the handle's
distance from the hinge so that a step in the subgoal space is metres of hand travel in every
direction: with the 0.05 threshold of the sparse lower-level reward, "5 cm from the subgoal"
means 5 cm of hand or 5 cm of handle travel (0.1 rad of door), not 0.05 rad beside 5 cm.

Desired goal: the handle's position at the door angle the environment asks for (-0.75 rad) and
that opening. Success is the environment's own test: the door angle within 0.3 rad of -0.75
(``info["step_task_completions"]`` holds ``"microwave"``); the hand's position does not count.

Randomness. ``reset`` always starts from the same state (FrankaKitchen's fixed ``init_qpos``,
zero velocity). The seed drives only the observation noise (uniform, 0.001 rad on the robot's
joints and 5e-5 on the objects at the default ratios); because the env's velocity controller
integrates from the noisy joint reading, the noise also moves the arm by about a milliradian per
step, so two seeds give slightly different rollouts and one seed gives the same rollout.
"""

from __future__ import annotations

import trainer.gl  # noqa: F401  (must precede `import mujoco`: picks the offscreen GL backend)

from typing import Any

import gymnasium
import gymnasium_robotics
import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium_robotics.envs.franka_kitchen.kitchen_env import BONUS_THRESH, OBS_ELEMENT_GOALS

gymnasium.register_envs(gymnasium_robotics)

KITCHEN_ID = "FrankaKitchen-v1"
"""The gymnasium-robotics environment this one wraps."""
TASK = "microwave"
GOAL_ANGLE = float(OBS_ELEMENT_GOALS[TASK][0])
"""Door angle the task asks for (rad; -0.75, the door opens toward negative angles)."""
SUCCESS_ANGLE_TOLERANCE = BONUS_THRESH
"""The task is done while the door angle is within this of ``GOAL_ANGLE`` (0.3 rad)."""
DOOR_JOINT, HANDLE_SITE, END_EFFECTOR_SITE = "microwave", "microhandle_site", "end_effector"
ARM_JOINTS = 7
"""Joints 0-6 of the action are the arm; 7 and 8 are the two fingers."""
_VISUAL_GROUP, _COLLISION_GROUP = 0, 3
"""Geom groups of the arm's visual and collision meshes in FrankaKitchen's model."""
ACTION_SCALE = 2.0
"""rad/s (m/s for the fingers) per unit of action: FrankaKitchen's ``act_rng``."""
CAMERA = {"distance": 1.8, "azimuth": 120.0, "elevation": -50.0, "lookat": np.array([-0.6, 0.25, 1.8])}
"""The view of ``render()`` and of clips: from above the robot's right shoulder, looking down on the
microwave, so the door's swing and the hand on its handle are both in sight."""

# The scripted controller (``demo_action``).
_REACH_SPEED = 0.02
"""Metres of end-effector travel per step (0.25 m/s) while reaching."""
_PULL_STEP = 0.08
"""Radians of door opening the hand is led ahead per step while pulling."""
_STANDOFF = 0.10
"""Metres in front of the handle the hand lines up before moving in."""
_AT_HANDLE = 0.015
"""Metres: the hand is at the handle when its site is this close to it."""
_FUNNEL = 0.02
"""Metres off the handle's normal at which the hand waits the full ``_STANDOFF`` out."""
_POSITION_GAIN, _ORIENTATION_GAIN = 0.5, 0.5
"""Fractions of the position and orientation errors corrected per step."""
_DAMPING = 0.05
"""Damping of the pseudo-inverse (keeps joint speeds bounded near singular poses)."""
_LIMIT_MARGIN = 0.05
"""Radians inside the env's joint bounds where the controller stops driving a joint."""


class KitchenMicrowaveEnv(gymnasium.Env):
    """FrankaKitchen-v1 with the microwave task, in the project's goal-conditioned layout.

    Observation (float32): ``observation`` = [FrankaKitchen's 59-dim observation (robot joint
    positions and velocities, then object positions and velocities, with its noise), end-effector
    site position (3)], ``achieved_goal`` = [end effector (3), door opening arc (1)] (noise-free),
    ``desired_goal`` = the same at the open door (see the module docstring). Action
    ``Box(-1, 1, (9,))``: joint velocities, 2 rad/s (m/s for the fingers) per unit, as in
    FrankaKitchen. Reward: -1 until the door is open as the environment defines it, then 0.
    Episodes never terminate; the registered env truncates at 225 steps.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 12}

    def __init__(
        self,
        render_mode: str | None = None,
        width: int = 256,
        height: int = 256,
        robot_noise_ratio: float = 0.01,
        object_noise_ratio: float = 0.0005,
    ) -> None:
        """Build FrankaKitchen-v1 (microwave only) and measure the door's geometry.

        Args:
            render_mode: ``None`` or ``"rgb_array"``.
            width, height: size in pixels of ``render()`` images.
            robot_noise_ratio, object_noise_ratio: FrankaKitchen's observation-noise scales
                (its defaults).
        """
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.width, self.height = width, height
        self.kitchen = gymnasium.make(
            KITCHEN_ID,
            tasks_to_complete=[TASK],
            terminate_on_tasks_completed=False,
            remove_task_when_completed=False,
            robot_noise_ratio=robot_noise_ratio,
            object_noise_ratio=object_noise_ratio,
            render_mode=render_mode,
            width=width,
            height=height,
            default_camera_config=CAMERA,
            disable_env_checker=True,
        ).unwrapped
        """The wrapped gymnasium-robotics ``KitchenEnv`` (no wrappers)."""
        self.model, self.data = self.kitchen.model, self.kitchen.data
        m = self.model
        door = m.joint(DOOR_JOINT)
        self._door_qpos = int(door.qposadr[0])
        self._handle_site = m.site(HANDLE_SITE).id
        self._ee_site = m.site(END_EFFECTOR_SITE).id

        self.kitchen.reset(seed=0)
        self.data.qpos[self._door_qpos] = 0.0  # the start state has it 1 mrad past closed
        mujoco.mj_kinematics(m, self.data)
        self.hinge = self.data.xanchor[door.id].copy()
        """World position of the door's hinge (its axis is world z)."""
        self._handle_offset = self.data.site_xpos[self._handle_site] - self.hinge  # door at angle 0
        self.kitchen.reset(seed=0)
        self.handle_radius = float(np.linalg.norm(self._handle_offset[:2]))
        """Horizontal distance of the handle from the hinge (0.487 m): metres of arc per radian."""
        self.home_rotation = self.data.site_xmat[self._ee_site].reshape(3, 3).copy()
        """The end effector's start orientation (world 3×3): pointing at the door, fingers horizontal."""
        self._servo_gain = m.actuator_gainprm[:ARM_JOINTS, 0].copy()  # N m per rad of servo error
        bounds = self.kitchen.robot_env.robot_pos_bound[:ARM_JOINTS]  # where the env clips its aim
        self._arm_low, self._arm_high = bounds[:, 0] + _LIMIT_MARGIN, bounds[:, 1] - _LIMIT_MARGIN

        goal_arc = -GOAL_ANGLE * self.handle_radius
        self.goal = np.array([*self.handle_position(goal_arc), goal_arc])
        """Desired goal: the handle of the door opened to ``GOAL_ANGLE``, and that opening."""
        door_low, door_high = door.range  # (-2.094, 0)
        # FrankaKitchen starts the door 1 mrad past its closed stop: the box reaches 1 cm past it too
        self.subgoal_low = np.array([-0.95, -0.10, 1.55, -door_high * self.handle_radius - 0.01], np.float32)
        """Low corner of the subgoal box: the hand's workspace in front of the microwave, door closed."""
        self.subgoal_high = np.array([-0.15, 0.55, 2.30, -door_low * self.handle_radius], np.float32)
        """High corner of the subgoal box: the same workspace, door fully open (1.02 m of arc)."""

        goal_space = spaces.Box(-np.inf, np.inf, (4,), np.float32)
        kitchen_dims = self.kitchen.observation_space["observation"].shape[0]
        self.observation_space = spaces.Dict(
            {
                "observation": spaces.Box(-np.inf, np.inf, (kitchen_dims + 3,), np.float32),
                "achieved_goal": goal_space,
                "desired_goal": goal_space,
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (9,), np.float32)
        camera = mujoco.MjvCamera()
        camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        camera.distance, camera.azimuth, camera.elevation = CAMERA["distance"], CAMERA["azimuth"], CAMERA["elevation"]
        camera.lookat[:] = CAMERA["lookat"]
        self.camera = camera
        """The view of ``render()`` (FrankaKitchen's renderer is given the same settings)."""

    # ---------------------------------------------------------------- gymnasium API

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """FrankaKitchen's reset: the same start state always; ``seed`` seeds the observation noise."""
        super().reset(seed=seed)
        kitchen_obs, _ = self.kitchen.reset(seed=seed)
        return self._get_obs(kitchen_obs["observation"]), {}

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """One FrankaKitchen step (40 physics steps of 2 ms) with joint-velocity ``action``."""
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        kitchen_obs, _, _, _, kitchen_info = self.kitchen.step(action)
        # mj_step leaves positions from before its last integration; bring them up to qpos so the
        # achieved goal is a function of the replay state.
        mujoco.mj_kinematics(self.model, self.data)
        obs = self._get_obs(kitchen_obs["observation"])
        success = TASK in kitchen_info["step_task_completions"]  # FrankaKitchen's own test
        return obs, 0.0 if success else -1.0, False, False, {"is_success": success}

    def compute_reward(
        self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any
    ) -> np.ndarray:
        """The task's sparse reward: 0.0 where the door is within 0.3 rad of the desired opening, else -1.0.

        Only the door coordinate counts, as in FrankaKitchen (the primitive's subgoal reward is the
        trainer's, ``trainer.sac.goal_reward``, on all four coordinates).
        """
        gap = np.abs(np.asarray(achieved_goal)[..., 3] - np.asarray(desired_goal)[..., 3]) / self.handle_radius
        return -(gap >= SUCCESS_ANGLE_TOLERANCE).astype(np.float32)

    def render(self) -> np.ndarray | None:
        """FrankaKitchen's ``render()`` (its default quality: shadows, 8x multisampling) from ``CAMERA``."""
        if self.render_mode != "rgb_array":
            return None
        return self.kitchen.render()

    def close(self) -> None:
        self.kitchen.close()

    # ---------------------------------------------------------------- extras used by the trainer

    def handle_position(self, arc: np.ndarray | float) -> np.ndarray:
        """World position of the handle when the door is opened by ``arc`` metres (``(..., 3)``)."""
        angle = -np.asarray(arc, dtype=np.float64) / self.handle_radius
        c, s = np.cos(angle), np.sin(angle)
        x, y, z = self._handle_offset
        return self.hinge + np.stack([c * x - s * y, s * x + c * y, np.full_like(angle, z)], axis=-1)

    def distance_to_open(self, achieved: np.ndarray) -> np.ndarray:
        """How far, in metres, the task is from done at each achieved goal (``(..., 4)``).

        The hand's distance from the handle plus the door's remaining arc to the goal opening.
        A person watching sees both: the hand getting to the handle, then the door swinging open.
        """
        achieved = np.asarray(achieved, dtype=np.float64)
        reach = np.linalg.norm(achieved[..., :3] - self.handle_position(achieved[..., 3]), axis=-1)
        return reach + np.abs(self.goal[3] - achieved[..., 3])

    def door_angle(self) -> float:
        """The microwave door's hinge angle in radians (0 closed, negative open)."""
        return float(self.data.qpos[self._door_qpos])

    def get_replay_state(self) -> np.ndarray:
        """The physics state: ``qpos`` and ``qvel`` concatenated, float64."""
        return np.concatenate([self.data.qpos, self.data.qvel])

    def set_replay_state(self, context: np.ndarray, goal: np.ndarray, state: np.ndarray) -> None:
        """Install a physics state (from ``get_replay_state``); ``context`` is empty, the goal fixed.

        FrankaKitchen's velocity controller integrates from its last joint reading; it is set to
        the installed joint positions, so stepping on from here starts from this state.
        """
        state = np.asarray(state, dtype=np.float64)
        self.data.qpos[:] = state[: self.model.nq]
        self.data.qvel[:] = state[self.model.nq :]
        mujoco.mj_forward(self.model, self.data)
        self.kitchen.robot_env._last_robot_qpos = self.data.qpos[:9].copy()

    def restart_from(self, state: np.ndarray) -> dict[str, np.ndarray]:
        """Install a physics state and return FrankaKitchen's (noisy) observation there
        (``--grasped-start``: a training episode begins with the hand holding the door's handle)."""
        self.set_replay_state(np.empty(0), self.goal, state)
        robot_obs = self.kitchen.robot_env._get_obs()
        return self._get_obs(self.kitchen._get_obs(robot_obs)["observation"])

    def use_clip_geometry(self) -> None:
        """Draw the arm's links with their collision meshes instead of their visual ones.

        For the clip renderer's private copy of the env (``trainer.clips``): the visual meshes of
        the eight links have 134,000 faces, 95% of the scene, and Mesa's software rasteriser spends
        most of a frame on them; the collision meshes (geom group 3, 2,300 faces) have the same
        shape to within a few millimetres. They are shown in group 0 in the visual meshes' colour;
        the fingers keep their own (small) meshes. Physics is unchanged: only groups and colours move.
        """
        m = self.model
        links = {m.body(f"panda0_link{i}").id for i in range(ARM_JOINTS + 1)}
        colour = next(m.geom_rgba[g].copy() for g in range(m.ngeom)
                      if m.geom_bodyid[g] in links and m.geom_group[g] == _VISUAL_GROUP and m.geom_rgba[g, 3] > 0)
        for g in range(m.ngeom):
            if m.geom_bodyid[g] not in links:
                continue
            if m.geom_group[g] == _VISUAL_GROUP:
                m.geom_rgba[g, 3] = 0.0  # alpha 0: mjv_updateScene leaves it out
            elif m.geom_group[g] == _COLLISION_GROUP:
                m.geom_group[g] = _VISUAL_GROUP
                m.geom_rgba[g] = colour
                m.geom_matid[g] = -1

    # ---------------------------------------------------------------- the scripted demonstrator

    def demo_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """A scripted action that opens the door: reach the handle, grasp it, pull it along its arc.

        It reads the true state from ``self.data`` (``obs`` is the observation it acts on, kept
        for the demonstration API). The phase follows from the state alone: with the hand off the
        handle it lines up ``_STANDOFF`` in front of the handle, fingers open, then moves in; at
        the handle it closes the fingers; with the fingers closed it leads the hand along the
        handle's arc toward ``GOAL_ANGLE`` and holds there. The gripper keeps its start
        orientation throughout (pointing at the door, fingers either side of the vertical handle
        bar: the round bar turns in the grasp as the door swings). Each desired end-effector
        motion and orientation correction becomes joint velocities by ``arm_action``.
        """
        ee = self.end_effector()
        angle = self.door_angle()
        arc = -angle * self.handle_radius
        handle = self.handle_position(arc)
        outward = np.array([np.sin(angle), -np.cos(angle), 0.0])  # the door's normal, toward the robot
        fingers = self.finger_opening()

        offset = ee - handle
        along = float(offset @ outward)
        lateral = offset - along * outward
        if np.linalg.norm(offset) > _AT_HANDLE and fingers > 0.06:
            # reach: line up in front of the handle, then move in along the door's normal
            # (a funnel: the farther off the normal, the farther out)
            standoff = _STANDOFF * min(1.0, np.linalg.norm(lateral) / _FUNNEL) if along > 0 else _STANDOFF
            return self.move_toward(handle + outward * standoff, 1.0)
        if fingers > 0.045:
            return self.move_toward(handle, -1.0)  # grasp: hold on the handle
        lead = min(arc + _PULL_STEP * self.handle_radius, self.goal[3])
        return self.move_toward(self.handle_position(lead), -1.0)

    def move_toward(self, point: np.ndarray, finger_action: float, rotation: np.ndarray | None = None) -> np.ndarray:
        """The action of one step of the hand toward ``point`` (world, metres): ``_POSITION_GAIN`` of the
        way, at most ``_REACH_SPEED``, turning toward ``rotation`` (default: the start orientation)."""
        motion = _limit(_POSITION_GAIN * (np.asarray(point, np.float64) - self.end_effector()), _REACH_SPEED)
        return self.arm_action(motion, finger_action, self.home_rotation if rotation is None else rotation)

    def end_effector(self) -> np.ndarray:
        """World position of the end-effector site (metres)."""
        return self.data.site_xpos[self._ee_site].copy()

    def finger_opening(self) -> float:
        """The two finger joints' positions summed (metres; about 0.08 open, 0 closed)."""
        return float(self.data.qpos[ARM_JOINTS:9].sum())

    def arm_action(self, motion: np.ndarray, finger_action: float, rotation: np.ndarray) -> np.ndarray:
        """The joint-velocity action that moves the end effector by ``motion`` (metres, this step),
        turns it toward the world ``rotation`` (3×3) and drives the fingers by ``finger_action``
        (+1 opens, -1 closes): the scripted controller's and the RAPS primitives' (``trainer.raps``)
        Cartesian control.

        The twist becomes joint velocities through the site Jacobian (``mj_jacSite``) and a damped
        pseudo-inverse, with each joint that would pass its limit locked and the rest solved again.
        """
        m, d = self.model, self.data
        current = d.site_xmat[self._ee_site].reshape(3, 3)
        turn = 0.5 * sum(np.cross(current[:, i], rotation[:, i]) for i in range(3))
        jacp = np.zeros((3, m.nv))
        jacr = np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jacp, jacr, self._ee_site)
        jac = np.vstack([jacp, jacr])[:, :ARM_JOINTS]
        dt = self.kitchen.robot_env.dt
        twist = np.concatenate([motion, _ORIENTATION_GAIN * turn]) / dt
        q = d.qpos[:ARM_JOINTS]
        free = np.ones(ARM_JOINTS, bool)
        for _ in range(ARM_JOINTS):  # lock each joint the step would push past its limit, solve again
            use = jac * free
            velocity = use.T @ np.linalg.solve(use @ use.T + _DAMPING**2 * np.eye(6), twist)
            beyond = ((q + velocity * dt < self._arm_low) & (velocity < 0)) | (
                (q + velocity * dt > self._arm_high) & (velocity > 0))
            if not beyond.any():
                break
            free &= ~beyond
        # The env's position servos aim at (joint reading + velocity * dt): lead that aim by the
        # torque the servo must give to hold the arm up and to beat joint damping at this speed,
        # or gravity sags the arm a centimetre a step.
        hold = (d.qfrc_bias[:ARM_JOINTS] + m.dof_damping[:ARM_JOINTS] * velocity) / self._servo_gain
        action = np.empty(9)
        action[:ARM_JOINTS] = (velocity + hold / dt) / ACTION_SCALE
        action[ARM_JOINTS:] = finger_action
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    # ---------------------------------------------------------------- internals

    def _get_obs(self, kitchen_observation: np.ndarray) -> dict[str, np.ndarray]:
        ee = self.end_effector()
        achieved = np.array([*ee, -self.door_angle() * self.handle_radius], np.float32)
        return {
            "observation": np.concatenate([kitchen_observation, ee]).astype(np.float32),
            "achieved_goal": achieved,
            "desired_goal": self.goal.astype(np.float32),
        }


def _limit(vector: np.ndarray, length: float) -> np.ndarray:
    """``vector`` shortened to at most ``length``."""
    norm = float(np.linalg.norm(vector))
    return vector if norm <= length else vector * (length / norm)
