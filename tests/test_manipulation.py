"""Push and pick-and-place (paper A.5.2) on the real Fetch models: env, demonstration, teacher, CLI, clips."""

from __future__ import annotations

import json

import imageio
import numpy as np
import pytest
import torch

from db import Segment, Store
from trainer.config import ConfigError, TrainConfig
from trainer.demos import Demonstration, grasped_state, record_demo
from trainer.sac import SACConfig, Transition
from trainer.tasks import TASKS
from trainer.train import Trainer
from dipper_cli import dipper, small_flags, train_then_eval

ENVS = ("push", "pick_and_place")
SMALL = small_flags(buffer_episodes=10, segment_length=7, demo=True)


def random_rollout(env_name: str, seed: int) -> tuple[object, np.ndarray, bool]:
    """The env after a rollout of uniform random actions from ``seed``, its achieved goals and success."""
    env = TASKS[env_name].make()
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    achieved = [obs["achieved_goal"]]
    for _ in range(TASKS[env_name].episode_steps):
        obs, _, _, _, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        achieved.append(obs["achieved_goal"])
    return env, np.asarray(achieved), bool(info["is_success"])


def windows(achieved: np.ndarray, k: int) -> np.ndarray:
    """(T + 1, G) -> (T // k, k + 1, G): the achieved goals of each higher-level step."""
    return achieved[np.arange(len(achieved) // k)[:, None] * k + np.arange(k + 1)]


@pytest.mark.parametrize("env_name", ENVS)
def test_reset_and_step_have_the_a52_shapes(env_name):
    env = TASKS[env_name].make()
    obs, _ = env.reset(seed=1)
    assert env.action_space.shape == (4,)
    assert {k: v.shape for k, v in obs.items()} == {"observation": (20,), "achieved_goal": (3,), "desired_goal": (3,)}
    assert all(v.dtype == np.float32 for v in obs.values())
    p, o, q = obs["observation"][:3], obs["observation"][3:6], obs["observation"][6:9]
    np.testing.assert_allclose(o, obs["achieved_goal"])  # the block is the achieved goal
    np.testing.assert_allclose(q, o - p, atol=1e-6)
    low, high = env.unwrapped.subgoal_low, env.unwrapped.subgoal_high
    for point in (obs["achieved_goal"], obs["desired_goal"]):
        assert np.all(low <= point) and np.all(point <= high)  # block and goal lie in the subgoal box
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert obs["observation"].shape == (20,) and reward in (-1.0, 0.0) and not terminated and "is_success" in info
    assert TASKS[env_name].horizon == 50 and TASKS[env_name].subgoal_period == 7


@pytest.mark.parametrize("env_name", ENVS)
def test_a_seed_reproduces_the_episode_and_replay_states_restore_it(env_name):
    runs = []
    for _ in range(2):
        env = TASKS[env_name].make()
        obs, _ = env.reset(seed=5)
        rng = np.random.default_rng(0)
        trace = [np.concatenate([obs["observation"], obs["desired_goal"]])]
        for _ in range(10):
            obs, *_ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
            trace.append(np.concatenate([obs["observation"], obs["desired_goal"]]))
        runs.append((np.asarray(trace), env.unwrapped.get_replay_state(), obs))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    other = TASKS[env_name].make().unwrapped
    other.reset(seed=9)
    other.set_replay_state(np.zeros(0), runs[0][2]["desired_goal"], runs[0][1])
    restored = other._get_obs()
    np.testing.assert_allclose(restored["observation"], runs[0][2]["observation"], atol=1e-6)
    np.testing.assert_allclose(restored["desired_goal"], runs[0][2]["desired_goal"])


@pytest.mark.parametrize("env_name", ENVS)
def test_the_scripted_controller_succeeds_and_is_deterministic(env_name):
    for seed in range(6):
        demo = record_demo(env_name, seed)
        assert demo.success and len(demo.action) == TASKS[env_name].episode_steps == 49
    again = record_demo(env_name, 5)
    np.testing.assert_array_equal(demo.action, again.action)
    np.testing.assert_array_equal(demo.replay_states, again.replay_states)
    if env_name == "pick_and_place":  # the block was carried, not pushed: it left the table
        assert demo.achieved[:, 2].max() > TASKS[env_name].make().unwrapped.height_offset + 0.03


@pytest.mark.parametrize("env_name", ENVS)
def test_the_teacher_ranks_a_succeeding_demo_above_a_random_rollout(env_name):
    task = TASKS[env_name]
    for seed in range(3):
        demo = record_demo(env_name, seed)
        env, achieved, success = random_rollout(env_name, seed)  # the same block and goal as the demo
        assert not success
        demo_return = task.progress(env, windows(demo.achieved, task.subgoal_period)).sum()
        random_return = task.progress(env, windows(achieved, task.subgoal_period)).sum()
        start = np.linalg.norm(demo.achieved[0] - demo.desired_goal)
        assert demo_return > random_return and demo_return > 0.5 * start


def test_pick_and_place_credits_lifting_the_block_far_from_the_goal():
    task = TASKS["pick_and_place"]
    env = task.make().unwrapped
    env.reset(seed=0)
    rest = env.height_offset
    env.goal = np.array([1.40, 0.80, rest])  # on the table, 20 cm away in the plane
    lifted = np.array([[[1.20, 0.80, rest], [1.20, 0.80, rest + 0.05]]], np.float32)  # lifted in place
    farther = np.hypot(0.2, 0.05) - 0.2  # lifting moved the block 6 mm away from the goal ...
    assert task.progress(env, lifted)[0] == pytest.approx(0.5 * 0.05 - farther, abs=1e-5)  # ... but earns 2.5 cm
    assert TASKS["push"].progress(env, lifted)[0] == pytest.approx(-farther, abs=1e-5)


def test_the_trainer_stores_the_demo_and_imitates_it(tmp_path):
    config = TrainConfig(env="pick_and_place", run_dir=str(tmp_path), segment_length=7, feedback_every=1,
                         pairs_per_feedback=2, n_batches=2, higher_hidden=32, higher_layers=1, higher_batch_size=8,
                         lower=SACConfig(hidden=32, layers=1, batch_size=32, buffer_episodes=10, demo_batch_size=16),
                         torch_threads=1)
    trainer = Trainer(config, Store.for_run(tmp_path))
    assert len(trainer.lower_buffer) == 1 and len(trainer.demo_buffer) == 1  # the demonstration, before any rollout
    np.testing.assert_array_equal(trainer.lower_buffer.action[0], trainer.demo.action)
    trainer.train_episode()
    assert len(trainer.lower_buffer) == 2 and trainer.env_steps == 49
    assert trainer.last_losses["lower_imitation_loss"] >= 0.0


def test_the_grasped_state_holds_the_block_under_a_fresh_goal():
    """--grasped-start's state: the demonstration's block held between closed fingers, lifted; installed
    after a reset it keeps that reset's goal, the grasp holds while the fingers stay shut and the block
    rises with the grip."""
    state = grasped_state(record_demo("pick_and_place"))
    env = TASKS["pick_and_place"].make()
    unwrapped = env.unwrapped
    goal = env.reset(seed=5)[0]["desired_goal"]
    obs = unwrapped.restart_from(state)
    rest = unwrapped.height_offset
    grip, block = obs["observation"][:3], obs["achieved_goal"]
    np.testing.assert_array_equal(obs["desired_goal"], goal)
    assert block[2] > rest + 0.01 and np.linalg.norm(block - grip) < 0.02 and unwrapped.finger_width() < 0.055
    for _ in range(5):  # fingers shut, grip still: the block stays up
        obs = env.step(np.array([0, 0, 0, -1], np.float32))[0]
    assert obs["achieved_goal"][2] > rest + 0.008
    for _ in range(5):  # and goes up with the grip
        obs = env.step(np.array([0, 0, 1, -1], np.float32))[0]
    assert obs["achieved_goal"][2] > block[2] + 0.1 and np.linalg.norm(obs["achieved_goal"] - obs["observation"][:3]) < 0.03
    env.close()
    with pytest.raises(ConfigError, match="never holds and moves an object"):
        grasped_state(record_demo("push"))


def test_grasped_start_begins_that_share_of_training_twins_with_the_block_held(tmp_path):
    def trainer(share: float, name: str) -> Trainer:
        config = TrainConfig(env="pick_and_place", run_dir=str(tmp_path / name), grasped_start=share, n_batches=1,
                             higher_hidden=32, higher_layers=1, higher_batch_size=8, torch_threads=1,
                             lower=SACConfig(hidden=32, layers=1, batch_size=32, buffer_episodes=10, demo_batch_size=16))
        return Trainer(config, Store.for_run(tmp_path / name))

    rest = TASKS["pick_and_place"].make().unwrapped.height_offset
    held, fresh = trainer(1.0, "held"), trainer(0.0, "fresh")
    demo = held.demo.achieved
    first_lifted = demo[np.flatnonzero(demo[:, 2] - demo[0, 2] > 0.01)[0]]
    goals = []
    for _ in range(2):  # one same-start twin: both rollouts from the held block, under the twin's goal
        episode = held.train_episode()
        np.testing.assert_allclose(episode.achieved[0], first_lifted, atol=1e-6)
        assert episode.achieved[0, 2] > rest + 0.01
        goals.append(episode.desired_goal)
        assert abs(fresh.train_episode().achieved[0, 2] - rest) < 1e-3
    np.testing.assert_array_equal(goals[0], goals[1])
    assert not np.allclose(goals[0], held.demo.desired_goal)  # the reset's goal, not the demonstration's
    half = trainer(0.5, "half")
    assert 0.4 < np.mean([half.draw_grasped() for _ in range(400)]) < 0.6
    for bad, env, message in ((1.5, "pick_and_place", "in \\[0, 1\\]"), (0.5, "push", "drop it for --env push")):
        with pytest.raises(ConfigError, match=message):
            TrainConfig(env=env, grasped_start=bad).validate()


def test_the_imitation_term_is_q_filtered():
    from trainer.sac import GoalSAC

    sac = GoalSAC(3, 3, 2, SACConfig(hidden=4, layers=1, batch_size=8), seed=0)
    obs, goal = np.zeros((8, 3), np.float32), np.zeros((8, 3), np.float32)
    demo = Transition(obs, goal, np.full((8, 2), 0.5, np.float32), np.zeros(8, np.float32), obs)
    with torch.no_grad():  # a critic that rates every action the same: the demo is never better
        for weight, bias in zip(sac.critic.weights, sac.critic.biases):
            weight.zero_()
            bias.zero_()
    assert float(sac._imitation_loss(demo).detach()) == 0.0
    with torch.no_grad():  # Q = a_0 + a_1 (through one ReLU unit): the demo's 0.5s beat the actor's ~0
        sac.critic.weights[0][:, 6:8, 0] = 1.0
        sac.critic.weights[-1][:, 0, 0] = 1.0
    loss = sac._imitation_loss(demo).detach()
    with torch.no_grad():
        mean = torch.tanh(sac._policy(sac._inputs(obs, goal))[0])
    expected = ((mean - 0.5).square().sum(-1) * (mean.sum(-1) < 1.0)).mean()
    assert float(loss) == pytest.approx(float(expected)) and float(loss) > 0


def test_the_raps_primitives_reach_and_open_and_close_the_fingers():
    """``--algo raps`` on pick-and-place: *gripper-reach* ends within 1.5 cm of its point of the subgoal
    box after k = 7 steps; *gripper-close* closes the fingers and *gripper-open* opens them, and a
    reach keeps the fingers as the last of those left them."""
    from trainer.raps import Primitives

    env = TASKS["pick_and_place"].make()
    obs, _ = env.reset(seed=3)
    unwrapped = env.unwrapped
    primitives = Primitives("pick_and_place", unwrapped.subgoal_low, unwrapped.subgoal_high)
    primitives.reset(env)

    def run(scores, args=(0.0, 0.0, 0.0)):
        nonlocal obs
        action = np.array([*scores, *args], np.float32)
        primitives.begin(env, obs, action)
        for _ in range(7):
            obs, *_ = env.step(primitives.act(env, obs))
        return action

    reach = run((1, 0, 0), (0.3, -0.4, 0.5))
    assert np.linalg.norm(obs["observation"][:3] - primitives.target(reach, obs)) < 0.015
    width = unwrapped.finger_width()
    run((0, 0, 1))  # close
    closed = unwrapped.finger_width()
    run((1, 0, 0), (-0.3, 0.2, 0.6))
    assert closed < width - 0.03 and abs(unwrapped.finger_width() - closed) < 0.005  # a reach keeps them closed
    run((0, 1, 0))  # open
    assert unwrapped.finger_width() > closed + 0.03
    env.close()


def test_dipper_demo_writes_the_demonstration_and_refuses_bad_input(tmp_path):
    out = tmp_path / "demos" / "push.npz"
    result = dipper("demo", "--env", "push", "--out", str(out), "--seed", "2")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report == {"env": "push", "seed": 2, "out": str(out), "steps": 49, "success": True}
    demo = Demonstration.load(out)
    np.testing.assert_array_equal(demo.action, record_demo("push", 2).action)
    for args, message in ((["--env", "moon"], "no scripted demonstration; use --env with one of: maze, push"),
                          (["--env", "push", "--seed", "-1"], "--seed must be >= 0")):
        bad = dipper("demo", *args, "--out", str(tmp_path / "bad.npz"))
        assert bad.returncode == 2 and message in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "bad.npz").exists()


@pytest.mark.parametrize("env_name, algo", [("push", "dipper-reparam"), ("pick_and_place", "hier"), ("push", "flat"),
                                            ("pick_and_place", "raps"), ("push", "dac"), ("push", "hac")])
def test_train_and_eval_through_the_cli(env_name, algo, tmp_path):
    run_dir = tmp_path / env_name
    report = train_then_eval(env_name, algo, 98, run_dir, SMALL, episodes=2)
    if algo == "raps":  # hand-written primitives: no SAC primitive to imitate a demonstration
        assert not (run_dir / "demo.npz").exists()
    else:
        assert Demonstration.load(run_dir / "demo.npz").success
    assert report["env"] == env_name and report["episodes"] == 2 and 0.0 <= report["success_rate"] <= 1.0
    assert 0.0 < report["subgoal_distance"] < 1.0
    if env_name == "pick_and_place":  # success per kind of goal, which adds up to the whole
        parts = report["success_by_goal"].values()
        assert set(report["success_by_goal"]) <= {"air", "table"} and sum(p["episodes"] for p in parts) == 2
        assert sum(p["episodes"] * p["success_rate"] for p in parts) / 2 == pytest.approx(report["success_rate"])
    else:
        assert "success_by_goal" not in report


def test_demo_seed_picks_the_demonstration_and_bad_ones_are_refused(tmp_path):
    """`--demo-seed 2`: pick-and-place's demonstration lifts the block to a goal 12 cm in the air (seed 0's
    goal is on the table); a seed outside [0, 1000000) is refused before anything is written."""
    run_dir = tmp_path / "lifted"
    result = dipper("train", "--env", "pick_and_place", "--algo", "hier", "--steps", "49", "--demo-seed", "2",
                    "--run-dir", str(run_dir), *SMALL)
    assert result.returncode == 0, result.stderr
    demo, default = Demonstration.load(run_dir / "demo.npz"), record_demo("pick_and_place")
    assert demo.seed == 2 and demo.success and demo.desired_goal[2] - demo.achieved[0, 2] > 0.1
    assert demo.achieved[:, 2].max() - demo.achieved[0, 2] > 0.1 > default.achieved[:, 2].max() - default.achieved[0, 2]
    bad = dipper("train", "--env", "pick_and_place", "--demo-seed", "1000000", "--run-dir", str(tmp_path / "bad"), *SMALL)
    assert bad.returncode == 2 and "--demo-seed must be in [0, 1000000)" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()


def test_pick_and_place_goals_are_told_apart_in_the_air_and_on_the_table():
    """`dipper eval`'s kinds of pick-and-place goal: "air" exactly where the goal is over 1 cm above the
    block's resting height; FetchPickAndPlace draws both kinds, about half each."""
    task = TASKS["pick_and_place"]
    env = task.make()
    kinds = []
    for seed in range(40):
        obs, _ = env.reset(seed=seed)
        kinds.append(task.goal_kind(env, obs))
        above = obs["desired_goal"][2] - obs["achieved_goal"][2]  # the block starts at rest
        assert kinds[-1] == ("air" if above > 0.01 else "table") and (above > 0.01 or abs(above) < 1e-3)
    env.close()
    assert 10 <= kinds.count("air") <= 30
    assert TASKS["push"].goal_kind is None


@pytest.mark.parametrize("env_name", ENVS)
def test_a_clip_renders_and_decodes(env_name, tmp_path):
    from trainer.clips import ClipRenderer, random_rollout_segment

    segment = random_rollout_segment(3, 2, TASKS[env_name].subgoal_period, env_name)
    assert isinstance(segment, Segment) and segment.context.shape == (0,)
    with ClipRenderer(width=128, height=128) as renderer:
        path = renderer.render_to_file(segment, tmp_path / "clip.mp4")
    with imageio.get_reader(path, format="FFMPEG") as reader:
        frames = np.stack(list(reader.iter_data()))
    assert frames.shape == (15, 128, 128, 3)  # 2 x 7 steps, every state once
    r, g, b = (frames[0][..., i].astype(int) for i in range(3))
    assert ((r > 140) & (g < 70) & (b < 70)).sum() >= 5, "the red goal marker should be in view"
