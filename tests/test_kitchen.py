"""The Franka kitchen microwave task (paper A.2, A.5) on gymnasium-robotics' real FrankaKitchen-v1 model:
env, scripted demonstration, teacher measure, clip, and training through the CLI."""

from __future__ import annotations


import imageio
import numpy as np
import pytest

from trainer.config import ConfigError, TrainConfig
from trainer.demos import Demonstration, grasped_state, record_demo
from trainer.envs.kitchen import GOAL_ANGLE, SUCCESS_ANGLE_TOLERANCE
from trainer.tasks import TASKS
from dipper_cli import small_flags, train_then_eval

TASK = TASKS["kitchen"]
SMALL = small_flags(buffer_episodes=4, segment_length=5, demo=True)


def windows(achieved: np.ndarray, k: int) -> np.ndarray:
    """(T + 1, G) -> (T // k, k + 1, G): the achieved goals of each higher-level step."""
    return achieved[np.arange(len(achieved) // k)[:, None] * k + np.arange(k + 1)]


def random_rollout(seed: int, steps: int = TASK.horizon):
    """The env after ``steps`` uniform random actions from ``seed``, with its achieved goals and last info."""
    env = TASK.make()
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    achieved, info = [obs["achieved_goal"]], {}
    for _ in range(steps):
        obs, _, _, _, info = env.step(rng.uniform(-1, 1, 9).astype(np.float32))
        achieved.append(obs["achieved_goal"])
    return env, obs, np.asarray(achieved), info


@pytest.fixture(scope="module")
def demo() -> Demonstration:
    return record_demo("kitchen")


def test_reset_and_step_have_the_project_layout():
    env = TASK.make()
    obs, _ = env.reset(seed=1)
    unwrapped = env.unwrapped
    assert env.action_space.shape == (9,)
    assert {k: v.shape for k, v in obs.items()} == {"observation": (62,), "achieved_goal": (4,), "desired_goal": (4,)}
    assert all(v.dtype == np.float32 for v in obs.values())
    np.testing.assert_allclose(obs["observation"][59:], obs["achieved_goal"][:3])  # the end effector, appended
    assert obs["achieved_goal"][3] == pytest.approx(0.0, abs=1e-3)  # the door starts closed
    np.testing.assert_allclose(obs["desired_goal"][:3], unwrapped.handle_position(obs["desired_goal"][3]), atol=1e-6)
    assert obs["desired_goal"][3] == pytest.approx(0.75 * unwrapped.handle_radius, rel=1e-5)
    low, high = unwrapped.subgoal_low, unwrapped.subgoal_high
    for point in (obs["achieved_goal"], obs["desired_goal"]):
        assert np.all(low <= point) and np.all(point <= high)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert reward == -1.0 and not terminated and not truncated and info["is_success"] is False
    assert unwrapped.get_replay_state().shape == (unwrapped.model.nq + unwrapped.model.nv,)
    assert (TASK.horizon, TASK.subgoal_period, TASK.context_dims, TASK.demo) == (225, 15, 0, True)


def test_a_seed_reproduces_the_episode_and_replay_states_restore_it():
    (_, obs_a, achieved_a, _), (env_b, obs_b, achieved_b, _) = random_rollout(5, 20), random_rollout(5, 20)
    np.testing.assert_array_equal(achieved_a, achieved_b)
    np.testing.assert_array_equal(obs_a["observation"], obs_b["observation"])
    _, _, achieved_other, _ = random_rollout(5, 0)
    assert not np.array_equal(random_rollout(6, 20)[2], achieved_a)  # the seed drives the observation noise
    np.testing.assert_array_equal(achieved_other[0], achieved_a[0])  # ... not the start state
    other = TASK.make().unwrapped
    other.reset(seed=9)
    other.set_replay_state(np.zeros(0), obs_b["desired_goal"], env_b.unwrapped.get_replay_state())
    restored = other._get_obs(np.zeros(59))
    np.testing.assert_allclose(restored["achieved_goal"], obs_b["achieved_goal"], atol=1e-6)


def test_the_door_model_follows_the_handle(demo):
    env = TASK.make().unwrapped
    env.reset(seed=0)
    for state, achieved in zip(demo.replay_states[::25], demo.achieved[::25]):
        env.set_replay_state(demo.context, demo.desired_goal, state)
        handle = env.data.site_xpos[env.model.site("microhandle_site").id]
        np.testing.assert_allclose(env.handle_position(achieved[3]), handle, atol=1e-4)


def test_the_scripted_controller_opens_the_door_from_every_seed(demo):
    for seed in (1, 2, 3):
        assert record_demo("kitchen", seed).success
    env = TASK.make().unwrapped
    angle = -demo.achieved[:, 3] / env.handle_radius
    opened = np.abs(angle - GOAL_ANGLE) < SUCCESS_ANGLE_TOLERANCE  # the environment's own test
    first = int(np.argmax(opened))
    assert demo.success and 0 < first < 100 and opened[first:].all()  # open within 100 of 225 steps, and it stays
    np.testing.assert_array_equal(env.compute_reward(demo.achieved, demo.desired_goal, {}) == 0.0, opened)
    np.testing.assert_array_equal(demo.action, record_demo("kitchen", 0).action)
    assert np.all(env.subgoal_low <= demo.achieved) and np.all(demo.achieved <= env.subgoal_high)


def test_the_grasped_state_holds_the_handle_and_the_demonstration_opens_the_door_from_it(demo):
    """--grasped-start's kitchen state: the demonstration's hand closed on the handle, the door pulled
    1 cm; installed after any reset it gives that state's observation, and the controller goes on
    from it to open the door."""
    env = TASK.make()
    env.reset(seed=5)
    unwrapped = env.unwrapped
    state = grasped_state(demo)
    obs = unwrapped.restart_from(state)
    achieved = obs["achieved_goal"]
    assert 0.01 < achieved[3] < 0.03  # pulled 1 cm of arc, far from open
    assert np.linalg.norm(achieved[:3] - unwrapped.handle_position(achieved[3])) < 0.03  # the hand at the handle
    assert unwrapped.finger_opening() < 0.06  # closed on the bar (0.08 wide open)
    np.testing.assert_allclose(obs["observation"][:9], state[:9], atol=0.02)  # FrankaKitchen's noisy joint reading
    np.testing.assert_allclose(obs["observation"][59:], achieved[:3])
    for _ in range(40):
        obs, _, _, _, info = env.step(unwrapped.demo_action(obs))
    assert info["is_success"]
    TrainConfig(env="kitchen", grasped_start=0.5).validate()
    with pytest.raises(ConfigError, match="drop it for --env maze"):
        TrainConfig(env="maze", grasped_start=0.5).validate()


def test_the_teacher_ranks_the_demo_above_a_random_rollout(demo):
    for seed in (0, 1):
        env, _, achieved, info = random_rollout(seed)
        assert not info["is_success"]
        demo_return = TASK.progress(env, windows(demo.achieved, TASK.subgoal_period)).sum()
        random_return = TASK.progress(env, windows(achieved, TASK.subgoal_period)).sum()
        start = env.unwrapped.distance_to_open(demo.achieved[0])
        assert demo_return > random_return and demo_return > 0.8 * start


def test_a_clip_renders_and_decodes(tmp_path):
    from trainer.clips import ClipRenderer, random_rollout_segment

    segment = random_rollout_segment(3, 1, TASK.subgoal_period, "kitchen")
    assert segment.context.shape == (0,) and segment.replay_states.shape == (1, 16, 59)
    with ClipRenderer(width=128, height=128) as renderer:
        path = renderer.render_to_file(segment, tmp_path / "clip.mp4")
    with imageio.get_reader(path, format="FFMPEG") as reader:
        frames = np.stack(list(reader.iter_data()))
    assert frames.shape == (16, 128, 128, 3)  # 1 x 15 steps, every state once
    assert frames.std() > 20  # a picture, not a blank frame


def test_the_raps_primitives_move_the_arm_as_specified_and_open_the_door():
    """``--algo raps``'s kitchen set, each call k = 15 steps: *reach* ends within 1.5 cm of its point,
    *grasp* closes the fingers on the handle, reaches along the handle's arc then open the door (the
    environment's own test), *lift* and *pull* / *push* move the hand by their amounts along z and y,
    *rotate* turns the gripper's yaw by its angle, and *open* opens the fingers again."""
    from trainer.raps import KITCHEN_MOVE, KITCHEN_TURN, Primitives

    env = TASK.make()
    obs, _ = env.reset(seed=4)
    unwrapped = env.unwrapped
    primitives = Primitives("kitchen", unwrapped.subgoal_low, unwrapped.subgoal_high)
    primitives.reset(env)
    low, high = unwrapped.subgoal_low[:3].astype(float), unwrapped.subgoal_high[:3].astype(float)
    assert primitives.names == ("reach", "grasp", "lift", "push", "pull", "rotate", "open", "close")

    def call(name, args=()):
        nonlocal obs
        action = np.full(primitives.action_dim, -1.0, np.float32)
        index = primitives.names.index(name)
        action[index] = 1.0
        start = len(primitives.names) + sum(primitives.arg_dims[:index])
        action[start : start + len(args)] = args
        primitives.begin(env, obs, action)
        for _ in range(TASK.subgoal_period):
            obs, _, _, _, info = env.step(primitives.act(env, obs))
        return info

    def at(point):  # the arguments of a point of the hand's part of the subgoal box
        return (np.asarray(point) - low) / (high - low) * 2 - 1

    handle = unwrapped.handle_position(0.0)
    in_front = handle + np.array([0.0, -0.1, 0.0])  # 10 cm in front of the closed door
    call("reach", at(in_front))
    call("reach", at(in_front))
    assert np.linalg.norm(unwrapped.end_effector() - in_front) < 0.015
    opening = unwrapped.finger_opening()
    call("grasp", at(handle))
    assert np.linalg.norm(unwrapped.end_effector() - handle) < 0.02 and unwrapped.finger_opening() < opening - 0.03
    infos = [call("reach", at(unwrapped.handle_position(arc))) for arc in (0.1, 0.2, 0.3)]
    assert not infos[0]["is_success"] and infos[-1]["is_success"]  # the door opened, by the env's own test

    start = unwrapped.end_effector()
    call("lift", [0.4])
    np.testing.assert_allclose(unwrapped.end_effector() - start, [0, 0, 0.4 * KITCHEN_MOVE], atol=0.01)
    start = unwrapped.end_effector()
    call("pull", [0.0])
    np.testing.assert_allclose(unwrapped.end_effector() - start, [0, -0.5 * KITCHEN_MOVE, 0], atol=0.01)
    start = unwrapped.end_effector()
    call("push", [-0.2])
    np.testing.assert_allclose(unwrapped.end_effector() - start, [0, 0.4 * KITCHEN_MOVE, 0], atol=0.01)
    call("rotate", [0.5])
    turned = unwrapped.data.site_xmat[unwrapped.model.site("end_effector").id].reshape(3, 3) @ unwrapped.home_rotation.T
    assert np.arctan2(turned[1, 0], turned[0, 0]) == pytest.approx(0.5 * KITCHEN_TURN, abs=0.03)
    closed = unwrapped.finger_opening()
    call("open")
    assert unwrapped.finger_opening() > closed + 0.03
    env.close()


@pytest.mark.parametrize("algo", ["dipper-reparam", "raps"])
def test_train_and_eval_through_the_cli(algo, tmp_path):
    run_dir = tmp_path / "kitchen"
    report = train_then_eval("kitchen", algo, 450, run_dir, SMALL, episodes=1)
    if algo == "raps":  # hand-written primitives: no SAC primitive to imitate a demonstration
        assert not (run_dir / "demo.npz").exists()
    else:
        assert Demonstration.load(run_dir / "demo.npz").success
    assert report["env"] == "kitchen" and report["episodes"] == 1 and 0.0 <= report["success_rate"] <= 1.0
