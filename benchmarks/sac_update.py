"""Gradient steps per second: ``GoalSAC`` (sample + update) vs stable-baselines3's ``SAC.train()``.

Both agents get the maze lower level's shapes (observation 113 = 3 gripper + 110 maze cells, goal
3, so 116 network inputs, action 4), the same network sizes, batch size and random data. SB3's
``train()`` samples its replay buffer inside each gradient step, so our timed step is
``HERBuffer.sample`` (with relabelling) followed by ``GoalSAC.update``. SB3 runs with a fixed
entropy coefficient (``--sb3-ent-coef``, default 0.05 as in A.2.1): that skips its
entropy-coefficient optimiser, so it is SB3's cheaper setting and the same algorithm as ours.
Timed blocks alternate between the two (and swap order every round) so that load from other
processes hits both alike. Reported: the median updates/s over rounds, the ratio of the medians
and the median of per-round ratios ("paired": adjacent blocks see the same machine), plus the
load average, because on a shared machine other processes can slow both several-fold.

    .venv/bin/python benchmarks/sac_update.py [--hidden 512 --layers 3 --batch-size 1024 --rounds 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from trainer.sac import GoalSAC, HERBuffer, SACConfig, goal_reward  # noqa: E402
from _common import write_csv

STATE, CONTEXT, GOAL, ACTION, HORIZON = 3, 110, 3, 4, 225
RESULTS = Path(__file__).resolve().parent / "results" / "sac_update.csv"


class _Spaces(gym.Env):
    """The smallest env SB3 accepts: it only reads the spaces, ``train()`` never steps it."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (STATE + CONTEXT + GOAL,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (ACTION,), np.float32)


def random_episodes(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Random maze-shaped episodes: binary context, Gaussian states (achieved = state), fixed goal."""
    state = rng.standard_normal((n, HORIZON + 1, STATE)).astype(np.float32)
    goal = np.repeat(rng.standard_normal((n, 1, GOAL)).astype(np.float32), HORIZON, axis=1)
    return {
        "context": (rng.random((n, CONTEXT)) < 0.3).astype(np.float32),
        "state": state,
        "achieved": state.copy(),
        "goal": goal,
        "action": rng.uniform(-1.0, 1.0, (n, HORIZON, ACTION)).astype(np.float32),
    }


def fill_sb3(model: SAC, data: dict[str, np.ndarray], distance_threshold: float) -> None:
    """Write the same episodes into SB3's replay buffer as flat (obs + goal) transitions."""
    n = len(data["context"])
    context = np.repeat(data["context"][:, None], HORIZON, axis=1)
    obs = np.concatenate([data["state"][:, :-1], context, data["goal"]], axis=2).reshape(n * HORIZON, -1)
    next_obs = np.concatenate([data["state"][:, 1:], context, data["goal"]], axis=2).reshape(n * HORIZON, -1)
    reward = goal_reward(data["achieved"][:, 1:], data["goal"], distance_threshold).reshape(-1)
    rb = model.replay_buffer
    rb.observations[:, 0] = obs
    rb.next_observations[:, 0] = next_obs
    rb.actions[:, 0] = data["action"].reshape(n * HORIZON, -1)
    rb.rewards[:, 0] = reward
    rb.dones[:] = 0.0
    rb.pos, rb.full = 0, True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hidden", type=int, default=512)
    parser.add_argument("--layers", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=1024)
    parser.add_argument("--rounds", type=int, default=5, help="timed blocks per implementation")
    parser.add_argument("--updates", type=int, default=20, help="gradient steps per timed block")
    parser.add_argument("--episodes", type=int, default=100, help="random episodes in each buffer")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--sb3-ent-coef", default="0.05", help="'auto' or a fixed float")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    config = SACConfig(hidden=args.hidden, layers=args.layers, batch_size=args.batch_size)
    data = random_episodes(args.episodes, np.random.default_rng(args.seed))

    ours = GoalSAC(STATE + CONTEXT, GOAL, ACTION, config, seed=args.seed)
    buffer = HERBuffer(args.episodes, HORIZON, STATE, CONTEXT, GOAL, ACTION, config.replay_k, config.distance_threshold)
    for i in range(args.episodes):
        buffer.store_episode(*(data[k][i] for k in ("context", "state", "achieved", "goal", "action")))
    context = np.repeat(data["context"], HORIZON, axis=0)
    obs = np.concatenate([data["state"][:, :-1].reshape(-1, STATE), context], axis=1)
    ours.update_normalizers(obs, data["goal"].reshape(-1, GOAL))
    sample_rng = np.random.default_rng(args.seed)

    ent_coef = args.sb3_ent_coef if args.sb3_ent_coef == "auto" else float(args.sb3_ent_coef)
    sb3 = SAC(
        "MlpPolicy",
        _Spaces(),
        learning_rate=config.lr_critic,
        buffer_size=args.episodes * HORIZON,
        batch_size=args.batch_size,
        tau=1.0 - config.polyak,
        gamma=config.gamma,
        ent_coef=ent_coef,
        policy_kwargs={"net_arch": [args.hidden] * args.layers},
        device="cpu",
        seed=args.seed,
    )
    sb3.set_logger(configure(None, []))
    fill_sb3(sb3, data, config.distance_threshold)

    def run_ours(n: int) -> None:
        for _ in range(n):
            ours.update(buffer.sample(args.batch_size, sample_rng))

    def run_sb3(n: int) -> None:
        sb3.train(gradient_steps=n, batch_size=args.batch_size)

    runners = {"ours (GoalSAC)": run_ours, f"sb3 SAC (ent_coef={args.sb3_ent_coef})": run_sb3}
    for run in runners.values():  # warm-up: allocator, MKL/oneDNN kernels, Adam state
        run(3)
    rates: dict[str, list[float]] = {name: [] for name in runners}
    load_before = os.getloadavg()[0]
    for r in range(args.rounds):
        order = list(runners) if r % 2 == 0 else list(reversed(runners))
        for name in order:
            start = time.perf_counter()
            runners[name](args.updates)
            rates[name].append(args.updates / (time.perf_counter() - start))
    load_after = os.getloadavg()[0]

    sb3_name = list(runners)[1]
    sb3_median = statistics.median(rates[sb3_name])
    print(
        f"\nSAC update, {args.layers}x{args.hidden}, batch {args.batch_size}, inputs {STATE + CONTEXT + GOAL}, "
        f"action {ACTION}, {args.threads} threads, {args.rounds} rounds x {args.updates} updates, "
        f"load average {load_before:.2f} -> {load_after:.2f}"
    )
    header = ["median upd/s", "min", "max", "ms/upd", "vs sb3", "paired"]
    print(f"{'implementation':<28} " + " ".join(f"{h:>{max(len(h), 8)}}" for h in header))
    rows = []
    for name, values in rates.items():
        median = statistics.median(values)
        # Ratio of medians, and the median of per-round ratios (adjacent blocks see similar load).
        ratio = median / sb3_median
        paired = statistics.median(v / s for v, s in zip(values, rates[sb3_name]))
        print(
            f"{name:<28} {median:>12.2f} {min(values):>8.2f} {max(values):>8.2f} {1e3 / median:>8.1f} "
            f"{ratio:>7.2f}x {paired:>7.2f}x"
        )
        rows.append(
            {
                "implementation": name,
                "hidden": args.hidden,
                "layers": args.layers,
                "batch_size": args.batch_size,
                "threads": args.threads,
                "rounds": args.rounds,
                "updates_per_round": args.updates,
                "median_updates_per_s": round(median, 3),
                "min_updates_per_s": round(min(values), 3),
                "max_updates_per_s": round(max(values), 3),
                "ratio_vs_sb3": round(ratio, 3),
                "paired_ratio_vs_sb3": round(paired, 3),
                "per_round_updates_per_s": " ".join(f"{v:.2f}" for v in values),
                "load_avg_before": round(load_before, 2),
                "load_avg_after": round(load_after, 2),
                "torch": torch.__version__,
            }
        )
    write_csv(args.out, rows)


if __name__ == "__main__":
    main()
