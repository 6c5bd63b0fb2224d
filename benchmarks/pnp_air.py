"""Why pick-and-place's air goals fail: each trained run's air-goal episodes, sorted by where they stop.

For every run folder given, the last checkpoint plays the air goals (``trainer.tasks.pick_and_place_goal_kind``)
among the first ``--episodes`` held-out seeds of ``dipper eval --seed SEED`` (the same resets), deterministic
as ``dipper eval``; per episode it records the closest the grip came to the block (‖observation[0:3] − block‖),
the block's highest lift and its final distance to the goal. An episode is then one of

- solved (Fetch's success at the end);
- never reached: the grip never came within ``--near`` (10 cm) of the block;
- stopped short: it came within 10 cm but not within ``--touch`` (3 cm);
- reached, not placed: within 3 cm of the block, yet the block did not end at the goal;

so a change to the primitive (``--grasped-start``, the demonstration) can be read as which of these it
moves. Output: a Markdown table on stdout and ``--out`` as CSV, one row per run.

    python benchmarks/pnp_air.py benchmarks/results/r15a/pick_and_place__dipper__0 ... --out benchmarks/results/air.csv
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from _common import write_csv  # noqa: E402

KINDS = ("solved", "never reached", "stopped short", "reached, not placed")


def classify(closest: float, success: bool, near: float, touch: float) -> str:
    if success:
        return "solved"
    if closest > near:
        return "never reached"
    return "stopped short" if closest > touch else "reached, not placed"


def air_episodes(run_dir: Path, episodes: int, seed: int, near: float, touch: float) -> dict:
    """The run's air-goal episodes among the first ``episodes`` held-out resets of ``seed``, counted by kind."""
    import torch

    from trainer.train import eval_reset_seed, load_run

    torch.set_num_threads(1)
    trainer = load_run(run_dir)
    if trainer.config.env != "pick_and_place":
        trainer.store.close()
        raise SystemExit(f"error: {run_dir} is a {trainer.config.env} run; this looks at pick_and_place air goals")
    env = trainer.task.make()
    counts, lifts = dict.fromkeys(KINDS, 0), []
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=eval_reset_seed(seed, i))  # Trainer.evaluate's resets
            if trainer.task.goal_kind(env, obs) != "air":
                continue
            episode = trainer.run_episode(env, obs, explore=False)
            closest = float(np.linalg.norm(episode.state[:, :3] - episode.achieved, axis=1).min())
            lifts.append(float(episode.achieved[:, 2].max() - episode.achieved[0, 2]))
            counts[classify(closest, episode.success, near, touch)] += 1
    finally:
        env.close()
        trainer.store.close()
    n = sum(counts.values())
    return {"run": str(run_dir), "algo": trainer.config.algo, "seed": trainer.config.seed,
            "grasped_start": trainer.config.grasped_start, "env_steps": trainer.env_steps, "air_goals": n,
            **{kind.replace(", ", "_").replace(" ", "_"): counts[kind] for kind in KINDS},
            "lifted_2cm": int(sum(lift > 0.02 for lift in lifts))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="pick_and_place run folders (with checkpoint.pt)")
    parser.add_argument("--episodes", type=int, default=40, help="held-out resets to look among (about half are air goals)")
    parser.add_argument("--seed", type=int, default=77, help="dipper eval --seed: which held-out resets")
    parser.add_argument("--near", type=float, default=0.10, help="metres: farther than this the grip never reached the block")
    parser.add_argument("--touch", type=float, default=0.03, help="metres: within this the grip reached the block")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/pnp_air.csv"))
    args = parser.parse_args()
    if args.episodes <= 0 or not 0 < args.touch < args.near:
        parser.error("--episodes must be > 0 and 0 < --touch < --near")
    missing = [str(run) for run in args.runs if not (run / "checkpoint.pt").exists()]
    if missing:
        parser.error(f"no checkpoint.pt in {', '.join(missing)}; pass run folders that `dipper train` wrote")
    rows = [air_episodes(run, args.episodes, args.seed, args.near, args.touch) for run in args.runs]
    keys = ["solved", "never_reached", "stopped_short", "reached_not_placed", "lifted_2cm"]
    print("| run | algo | seed | grasped start | env steps | air goals | " + " | ".join(keys) + " |")
    print("| --- " * (6 + len(keys)) + "|")
    for row in rows:
        print(f"| {Path(row['run']).name} | {row['algo']} | {row['seed']} | {row['grasped_start']} | {row['env_steps']:,} | "
              f"{row['air_goals']} | " + " | ".join(str(row[k]) for k in keys) + " |")
    write_csv(args.out, rows)


if __name__ == "__main__":
    main()
