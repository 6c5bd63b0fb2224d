"""DIPPER and HIER on push and pick-and-place (FetchPush-v4, FetchPickAndPlace-v4), scripted teacher.

Every run gets the same budget of env steps and labels and, as in the paper's §5, the same one
scripted demonstration and lower-level imitation loss (``trainer.demos``). Each trains through
the real CLI (`dipper train`), then `dipper eval` scores it on held-out seeds. Reports eval
success, labels used, subgoal distance, wall time, env steps/s and peak memory (RSS of the
training process), writes `benchmarks/results/manipulation.csv` and a PNG of the success curves.

    python benchmarks/manipulation.py --steps 200000 --minutes 55 --jobs 4   # the README's figures (default sizes)
    python benchmarks/manipulation.py --steps 100000 --minutes 55 --jobs 4 -- --lower.hidden 512 \
        --lower.batch-size 1024 --n-batches 10 --higher-hidden 512 --higher-layers 3   # at the A.2.1 sizes
    python benchmarks/manipulation.py --steps 2000 --envs push --algos dipper-reparam   # a smoke run
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from _common import write_csv
from maze import score_run, watch

ROOT = Path(__file__).resolve().parent.parent
ENVS = ("push", "pick_and_place")
ALGOS = ("dipper-feasible", "dipper-reparam", "dipper", "dipper-no-v", "hier", "hac", "dipper-random", "flat", "dpo-flat", "raps", "dac")


def train_command(args: argparse.Namespace, env: str, algo: str, run_dir: Path) -> list[str]:
    return [
        sys.executable, "-m", "app.cli", "train", "--env", env, "--algo", algo, "--teacher", "scripted",
        "--steps", str(args.steps), "--seed", str(args.seed), "--run-dir", str(run_dir),
        "--label-budget", str(args.label_budget), "--eval-every", str(args.eval_every),
        "--eval-episodes", str(args.eval_episodes), "--torch-threads", str(args.torch_threads),
        *args.extra,
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=100_000, help="env steps per run (same budget each)")
    parser.add_argument("--label-budget", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--envs", nargs="+", default=list(ENVS), choices=ENVS)
    parser.add_argument("--algos", nargs="+", default=["dipper-feasible", "hier"], choices=ALGOS)
    parser.add_argument("--jobs", type=int, default=4, help="runs trained at once (the machine has 2 cores)")
    parser.add_argument("--torch-threads", type=int, default=1)
    parser.add_argument("--eval-every", type=int, default=200, help="episodes between the curve's eval points")
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--final-eval-episodes", type=int, default=100, help="held-out seeds for the final score")
    parser.add_argument("--minutes", type=float, default=0.0,
                        help="stop a run still training after this long and evaluate its last checkpoint (0: never)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    parser.add_argument("extra", nargs="*", help="more `dipper train` flags after --, e.g. -- --lower.hidden 256")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    runs = [(env, algo) for env in args.envs for algo in args.algos]
    name = lambda env, algo: f"{env}__{algo}"  # noqa: E731
    results = []
    for batch_start in range(0, len(runs), args.jobs):
        batch = [name(*run) for run in runs[batch_start : batch_start + args.jobs]]
        processes, peaks, started, finished = {}, {}, {}, {}
        for (env, algo), run in zip(runs[batch_start : batch_start + args.jobs], batch):
            run_dir = args.out / f"{run}__{args.seed}"
            shutil.rmtree(run_dir, ignore_errors=True)
            log = (args.out / f"{run}.log").open("w")
            started[run] = time.perf_counter()
            processes[run] = subprocess.Popen(train_command(args, env, algo, run_dir), cwd=ROOT, stdout=log, stderr=log)
        watch(processes, peaks, started, finished, args.minutes * 60 or None)
        for run in batch:
            env, algo = run.split("__")
            run_dir = args.out / f"{run}__{args.seed}"
            stopped = processes[run].returncode != 0 and args.minutes and finished[run] > args.minutes * 60
            if processes[run].returncode != 0 and not stopped:
                print(f"{run}: training failed, see {args.out / f'{run}.log'}", file=sys.stderr)
                continue
            score = score_run(run_dir, args.final_eval_episodes, args.seed + 1, finished[run], peaks.get(run))
            if score is None:
                continue
            results.append({"env": env, "algo": algo, "stopped_at_deadline": bool(stopped), **score})
            print(json.dumps({k: v for k, v in results[-1].items() if k != "curve"}), flush=True)

    write_csv(args.out / "manipulation.csv", [{k: v for k, v in r.items() if k != "curve"} for r in results])
    plot(results, args.out / "manipulation.png")
    print(f"wrote {args.out / 'manipulation.csv'} and {args.out / 'manipulation.png'}")


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = sorted({r["env"] for r in results})
    fig, axes = plt.subplots(1, len(envs), figsize=(5.5 * len(envs), 4), squeeze=False)
    for ax, env in zip(axes[0], envs):
        for result in (r for r in results if r["env"] == env):
            curve = [row for row in result["curve"] if row["eval_success_rate"] == row["eval_success_rate"]]
            ax.step([row["env_steps"] for row in curve], [row["eval_success_rate"] for row in curve], where="post",
                    label=result["algo"])
        ax.set(xlabel="env steps", ylabel="eval success rate (held-out seeds)", ylim=(0, 1), title=env)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
