"""The success a policy gets for doing nothing: the zero action on every step of the held-out
episodes `benchmarks/learner.py` scores its cells on (`dipper eval --seed 77`, 100 episodes).

Some resets of push and pick-and-place start with the block already within the success
threshold of its goal, so a success rate of a few per cent says nothing about what a method
learned. This prints that floor per task, to read beside a learner table (for example DAC on push).

    python benchmarks/idle_floor.py                      # every task, learner.py's seeds
    python benchmarks/idle_floor.py --envs push --episodes 100 --seed 77
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trainer.tasks import TASKS  # noqa: E402
from trainer.train import eval_reset_seed  # noqa: E402


def idle_success(env_name: str, episodes: int, seed: int) -> float:
    """Share of held-out episodes (``Trainer.evaluate``'s reset seeds) that end in success when every
    action is zero for the task's training episode length."""
    task = TASKS[env_name]
    env = task.make()
    successes = []
    try:
        for i in range(episodes):
            env.reset(seed=eval_reset_seed(seed, i))
            info: dict = {}
            for _ in range(task.episode_steps):
                _, _, terminated, truncated, info = env.step(np.zeros(env.action_space.shape, env.action_space.dtype))
                if terminated or truncated:
                    break
            successes.append(float(info.get("is_success", 0.0)))
    finally:
        env.close()
    return float(np.mean(successes))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--episodes", type=int, default=100, help="held-out episodes per task")
    parser.add_argument("--seed", type=int, default=77, help="`dipper eval --seed` (learner.py's --eval-seed)")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be at least 1; got {args.episodes}")
    print(f"| task | zero action's success on {args.episodes} held-out episodes (eval seed {args.seed}) |")
    print("| --- | --- |")
    for name in args.envs:
        print(f"| {name} | {idle_success(name, args.episodes, args.seed):.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
