"""DIPPER, DIPPER-reparam, DIPPER-NO-V and HIER on the four-room maze with the scripted teacher.

Each variant trains through the real CLI (`dipper train`) with the same budget of env steps and
labels, then `dipper eval` scores it on held-out maze seeds. Reports eval success, labels used,
subgoal distance, wall time, env steps/s and peak memory (RSS of the training process), writes
`benchmarks/results/maze.csv` and a PNG of the success curves.

    python benchmarks/maze.py --steps 150000 --jobs 2          # the full comparison
    python benchmarks/maze.py --steps 5000 --algos dipper       # a smoke run
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import psutil
from _common import write_csv

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_ALGOS = ("dipper-feasible", "dipper", "dipper-reparam", "dipper-no-v", "hier")
ALGOS = (*DEFAULT_ALGOS, "dipper-random", "flat")  # the cheap baselines only when asked for


def train_command(args: argparse.Namespace, algo: str, run_dir: Path) -> list[str]:
    return [
        sys.executable, "-m", "app.cli", "train", "--env", "maze", "--algo", algo, "--teacher", "scripted",
        "--steps", str(args.steps), "--seed", str(args.seed), "--run-dir", str(run_dir),
        "--label-budget", str(args.label_budget), "--eval-every", str(args.eval_every),
        "--eval-episodes", str(args.eval_episodes), "--torch-threads", str(args.torch_threads),
        *args.extra,
    ]


def watch(processes: dict[str, subprocess.Popen], peaks: dict[str, float], started: dict[str, float],
          finished: dict[str, float], deadline_s: float | None = None) -> None:
    """Wait for the runs, recording peak RSS; a run still going after ``deadline_s`` is stopped
    (SIGTERM: its last checkpoint, written whole, is what gets evaluated)."""
    while any(p.poll() is None for p in processes.values()):
        for algo, process in processes.items():
            if process.poll() is None and deadline_s is not None and time.perf_counter() - started[algo] > deadline_s:
                process.terminate()
            if process.poll() is None:
                try:
                    peaks[algo] = max(peaks.get(algo, 0.0), psutil.Process(process.pid).memory_info().rss / 2**30)
                except psutil.NoSuchProcess:
                    pass
            elif algo not in finished:
                finished[algo] = time.perf_counter() - started[algo]
        time.sleep(0.5)
    for algo in processes:
        finished.setdefault(algo, time.perf_counter() - started[algo])


def read_curve(run_dir: Path) -> list[dict[str, float]]:
    """A run's metrics.csv rows; ``eval_*`` only on the rows that follow an evaluation (NaN elsewhere).

    The trainer logs every ``log_every`` episodes and repeats its latest evaluation (every
    ``eval_every``) on each row, so without this one 10-episode evaluation would count as several
    points of a curve. A row follows an evaluation when an ``eval_every`` boundary lies since the
    row before it; the last row (the final evaluation) always does."""
    with (run_dir / "metrics.csv").open() as handle:
        rows = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(handle)]
    config = run_dir / "config.json"
    every = json.loads(config.read_text()).get("eval_every", 0) if config.exists() else 0
    if every > 0:
        before = 0
        for i, row in enumerate(rows):
            evaluated = row["episodes"] // every > before // every or i == len(rows) - 1
            before = row["episodes"]
            if not evaluated:
                row.update({k: float("nan") for k in row if k.startswith("eval_")})
    return rows


def score_run(run_dir: Path, episodes: int, seed: int, wall_s: float, peak_gb: float | None,
              subgoals: str = "policy") -> dict | None:
    """`dipper eval` of a run's checkpoint on held-out seeds, with its curve, wall time and peak memory
    (None, said on stderr, when the evaluation fails); ``subgoals`` is `dipper eval --subgoals`."""
    evaluation = subprocess.run(
        [sys.executable, "-m", "app.cli", "eval", "--run-dir", str(run_dir), "--episodes", str(episodes),
         "--seed", str(seed), "--subgoals", subgoals],
        cwd=ROOT, capture_output=True, text=True,
    )
    if evaluation.returncode != 0:  # e.g. stopped at a deadline before its first checkpoint
        print(f"{run_dir.name}: eval failed: {evaluation.stderr.strip()[-300:]}", file=sys.stderr)
        return None
    score = json.loads(evaluation.stdout.strip().splitlines()[-1])
    return {
        "env_steps": score["env_steps"],  # of the checkpoint evaluated
        "eval_success_rate": score["success_rate"],
        "subgoal_distance": score["subgoal_distance"],
        "labels": score["labels"],
        "wall_time_min": wall_s / 60,
        "env_steps_per_s": score["env_steps"] / wall_s,
        "peak_rss_gb": float("nan") if peak_gb is None else peak_gb,
        "curve": read_curve(run_dir),
        # pick-and-place: success per kind of goal (by_goal_air, by_goal_table)
        **{f"by_goal_{kind}": part["success_rate"] for kind, part in score.get("success_by_goal", {}).items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=150_000, help="env steps per variant (same budget each)")
    parser.add_argument("--label-budget", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--algos", nargs="+", default=list(DEFAULT_ALGOS), choices=ALGOS)
    parser.add_argument("--jobs", type=int, default=2, help="variants trained at once (the machine has 2 cores)")
    parser.add_argument("--torch-threads", type=int, default=1)
    parser.add_argument("--eval-every", type=int, default=100, help="episodes between the curve's eval points")
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--final-eval-episodes", type=int, default=100, help="held-out mazes for the final score")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    parser.add_argument("extra", nargs="*", help="more `dipper train` flags after --, e.g. -- --lower.hidden 256")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    results = []
    for batch_start in range(0, len(args.algos), args.jobs):
        batch = args.algos[batch_start : batch_start + args.jobs]
        processes, peaks, started, finished = {}, {}, {}, {}
        for algo in batch:
            run_dir = args.out / f"maze__{algo}__{args.seed}"
            shutil.rmtree(run_dir, ignore_errors=True)
            log = (args.out / f"maze__{algo}.log").open("w")
            started[algo] = time.perf_counter()
            processes[algo] = subprocess.Popen(train_command(args, algo, run_dir), cwd=ROOT, stdout=log, stderr=log)
        watch(processes, peaks, started, finished)
        for algo in batch:
            run_dir = args.out / f"maze__{algo}__{args.seed}"
            if processes[algo].returncode != 0:
                print(f"{algo}: training failed, see {args.out / f'maze__{algo}.log'}", file=sys.stderr)
                continue
            score = score_run(run_dir, args.final_eval_episodes, args.seed + 1, finished[algo], peaks.get(algo))
            if score is None:
                continue
            results.append({"algo": algo, **score})
            print(json.dumps({k: v for k, v in results[-1].items() if k != "curve"}), flush=True)

    write_csv(args.out / "maze.csv", [{k: v for k, v in r.items() if k != "curve"} for r in results])
    plot(results, args.out / "maze.png")
    print(f"wrote {args.out / 'maze.csv'} and {args.out / 'maze.png'}")


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (success_ax, distance_ax) = plt.subplots(1, 2, figsize=(11, 4))
    for result in results:
        curve = [row for row in result["curve"] if row["eval_success_rate"] == row["eval_success_rate"]]
        steps = [row["env_steps"] for row in curve]
        success_ax.step(steps, [row["eval_success_rate"] for row in curve], where="post", label=result["algo"])
        distance_ax.plot([r["env_steps"] for r in result["curve"]], [r["subgoal_distance"] for r in result["curve"]],
                         label=result["algo"])
    success_ax.set(xlabel="env steps", ylabel="eval success rate (held-out mazes)", ylim=(0, 1), title="Four-room maze")
    distance_ax.set(xlabel="env steps", ylabel="subgoal distance (m)", title="‖subgoal − achieved after k steps‖")
    success_ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
