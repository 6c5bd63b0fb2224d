"""What a trained HAC run's higher level thinks of its subgoals (issue 13): the higher critic's
values on its replay beside its values of the subgoal-testing penalties, from a run folder's
checkpoint and replay.

HAC's penalty −H for a tested subgoal the primitive missed is meant to be the lowest value a
subgoal can have (Levy et al. 2019 bound each level's Q to [−H, 0]). This prints, on samples of
the run's own data:

- V(s, g) = Q(s, π(s, g), g) on higher-level transitions, with HER's goals and with g* only;
- Q(s, a, g*) of the stored hindsight actions (subgoals the primitive reached);
- Q(s, a, g*) of the penalised (missed) subgoals, and the share of those states where the
  policy's own choice is rated below the missed subgoal;
- alpha log pi(a | s, g*) of the policy's sampled subgoals: the entropy term each soft target
  subtracts per higher-level step (``GoalSAC.update``). A plan of n higher-level steps is worth
  about -n (1 + alpha log pi), so a large term drags every value toward the floor -H.

When missed subgoals are rated above reached ones, the penalty is a refuge, not a floor.

    python benchmarks/hac_values.py benchmarks/results/r31b/push__hac__0
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trainer.config import ConfigError  # noqa: E402
from trainer.train import REPLAY, load_run  # noqa: E402


def quantiles(x: np.ndarray) -> str:
    return "mean {:.2f}; 5/25/50/75/95 %: {}".format(x.mean(), " ".join(f"{q:.2f}" for q in np.quantile(x, [.05, .25, .5, .75, .95])))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path, help="a run folder of `dipper train --algo hac` (checkpoint.pt, replay.npz)")
    parser.add_argument("--samples", type=int, default=4096, help="transitions sampled from each replay (default 4096)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    try:
        trainer = load_run(args.run_dir)
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    try:
        if trainer.config.algo != "hac":
            print(f"error: {args.run_dir} is a --algo {trainer.config.algo} run; this reads --algo hac runs", file=sys.stderr)
            return 2
        if not (args.run_dir / REPLAY).exists():
            print(f"error: {args.run_dir} has no {REPLAY}; it is written with each checkpoint", file=sys.stderr)
            return 2
        trainer.load_buffers(args.run_dir / REPLAY)
        rng, sac, buffer = np.random.default_rng(args.seed), trainer.higher_sac, trainer.higher_buffer
        print(f"{args.run_dir}: {trainer.episodes} episodes, {len(buffer)} in the higher replay, {len(trainer.penalties)} "
              f"penalties of {trainer.penalties.penalty:g}; this checkout clamps the higher critic's targets to [{sac.config.floor:g}, 0] "
              "(runs trained before b434b49 clamped them to [−1/(1−γ), 0])")
        batch = buffer.sample(args.samples, rng)
        print("V(s, g), HER's goals:        ", quantiles(sac.value(batch.obs, batch.goal).detach().numpy()))
        future_p, buffer.future_p = buffer.future_p, 0.0  # g* only: no relabelled goals
        try:
            batch = buffer.sample(args.samples, rng)
        finally:
            buffer.future_p = future_p
        print("V(s, g*):                    ", quantiles(sac.value(batch.obs, batch.goal).detach().numpy()))
        print("Q(s, reached subgoal, g*):   ", quantiles(sac.q(batch.obs, batch.goal, batch.action).numpy()))
        if len(trainer.penalties):
            missed = trainer.penalties.sample(args.samples, rng)
            q_missed = sac.q(missed.obs, missed.goal, missed.action).numpy()
            value = sac.value(missed.obs, missed.goal).detach().numpy()
            print("Q(s, missed subgoal, g*):    ", quantiles(q_missed))
            print(f"states where π_U's own subgoal is rated below the missed one: {(value < q_missed).mean():.3f}")
        _, log_prob = sac.sample(batch.obs, batch.goal)
        entropy_term = sac.config.alpha * log_prob.numpy()
        print(f"α log π(a|s, g*), α = {sac.config.alpha:g}:", quantiles(entropy_term))
        print(f"so a value at the floor {sac.config.floor:g} is a plan of about "
              f"{-sac.config.floor / (1.0 + np.median(entropy_term)):.1f} higher-level steps (median term)")
    finally:
        trainer.store.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
