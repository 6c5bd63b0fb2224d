"""Does preference learning work? DIPPER variants beside HIER over seeds, each on a wall-clock budget.

Every cell (a variant × a seed) trains through the real CLI (`dipper train --minutes M`, scripted
teacher, the same label budget and extra flags for all) with one torch thread; ``--jobs`` cells
run at once (2 on this 2-core machine: one core each). The last checkpoint of each is scored by
`dipper eval` on ``--final-eval-episodes`` held-out seeds (evaluation seeds start at 1,000,000;
training resets never use them), and again with the task's goal as every subgoal (``--goal-eval``,
on by default: `dipper eval --subgoals goal`, the same primitive without its higher level, on the
same seeds; what the higher level adds). Per variant: mean success over seeds with a 95 % bootstrap
interval (10,000 resamples of the seeds), success curves with a band (min–max over seeds) in a PNG,
and a Markdown table to paste into the README.

    python benchmarks/learner.py --env maze --minutes 10 --seeds 0 1 2 -- --lower.hidden 256 ...
    python benchmarks/learner.py --env maze --minutes 1 --seeds 0 --variants dipper   # a smoke run
    python benchmarks/learner.py --variants goal-only goal-only@--n-batches=60      # a variant plus flags
    python benchmarks/learner.py --collect benchmarks/results/r38a benchmarks/results/r38b --rescore \
        --final-eval-episodes 500 --out benchmarks/results/r38-500   # the same checkpoints on 500 seeds

With two variants or more, the summary also gives each one's paired difference from the first on the
seeds both have (mean, bootstrap and t intervals, per seed), the comparison a side-by-side run makes.

A variant is a name and the `dipper train` flags that make it (``VARIANTS``); ``before`` is the
trainer's configuration before issue 9 (dipper-reparam with the MLP π_U, random pairs from different
resets, no DPO reference, DPO steps on old labels without end).
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

import numpy as np
import psutil
from _common import write_csv
from maze import read_curve, score_run

from trainer.config import LABEL_LEARNERS, NO_SAC_PRIMITIVE

ROOT = Path(__file__).resolve().parent.parent
VARIANTS: dict[str, list[str]] = {
    "dipper": [],  # the defaults (`dipper train --env E` with no other flags)
    "dipper-eq15": ["--algo", "dipper"],
    "dipper-reparam": ["--algo", "dipper-reparam"],
    "dipper-no-v": ["--algo", "dipper-no-v"],
    "hier": ["--algo", "hier"],
    # controls: π_U as initialised (proposes the goal, with the same exploration) and never trained,
    # and the maze's shortest-path waypoints (the primitive's ceiling at the budget)
    "goal-only": ["--algo", "dipper-no-v", "--higher-updates", "0"],
    "oracle": ["--algo", "oracle"],
    # the paper's cheap baselines: no higher level (goal-conditioned SAC + HER on g*), and DIPPER with
    # a random reference (V_rand in place of V_L^k in eq. 9 / 15)
    "flat": ["--algo", "flat"],
    "dpo-flat": ["--algo", "dpo-flat"],
    "dipper-random": ["--algo", "dipper-random"],
    "hac": ["--algo", "hac"],
    "raps": ["--algo", "raps"],
    "dac": ["--algo", "dac"],
    "dipper-one": ["--twin-explore", "one"],
    "before": ["--algo", "dipper-reparam", "--higher-arch", "mlp", "--pairing", "random", "--dpo-reference", "none",
               "--dpo-steps-per-label", "0", "--holdout-share", "0", "--dpo-kl", "0", "--higher-init-log-std", "0"],
}

DEFAULT_VARIANTS = ("dipper", "hier", "dipper-no-v", "before")
"""What a plain run trains: the defaults, HIER, λ = 0 (eq. 15 without V_L^k) and the trainer before issue 9."""


def variant_flags(variant: str) -> list[str]:
    """The `dipper train` flags of ``variant``: a name of ``VARIANTS``, optionally followed by
    ``@`` and more flags joined by commas (``goal-only@--n-batches=60,--lower.her-window=45``)."""
    base, _, more = variant.partition("@")
    if base not in VARIANTS:
        raise SystemExit(f"unknown variant {base!r}; use one of {', '.join(VARIANTS)}, optionally "
                         "followed by @ and flags joined by commas (goal-only@--n-batches=60)")
    return [*VARIANTS[base], *(flag for flag in more.split(",") if flag)]


def cell_name(env: str, variant: str, seed: int) -> str:
    """Run-folder name of a cell; the flags of an ad-hoc variant become safe characters."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in variant.replace("@", "+").replace("--", ""))
    return f"{env}__{safe}__{seed}"


def bootstrap_interval(values: list[float], rng: np.random.Generator, resamples: int = 10_000) -> tuple[float, float]:
    """95 % percentile bootstrap interval of the mean of ``values`` (resampling the seeds)."""
    values = np.asarray(values, float)
    means = values[rng.integers(0, len(values), size=(resamples, len(values)))].mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


LABEL_TARGET = 0.5
"""Label efficiency (issue 9): the labels a run had used when its success first reached this."""


def labels_to_reach(curve: list[dict], target: float = LABEL_TARGET, window: int = 3) -> float:
    """Labels used at the first eval point where the mean success of it and the ``window`` − 1
    points before it reaches ``target`` (one eval point is only 10 episodes); NaN if never."""
    rows = [row for row in curve if row["eval_success_rate"] == row["eval_success_rate"]]
    success = np.array([row["eval_success_rate"] for row in rows])
    for i in range(window - 1, len(rows)):
        if success[i - window + 1 : i + 1].mean() >= target:
            return rows[i]["labels"]
    return float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="maze")
    parser.add_argument("--variants", nargs="+",
                        help=f"names of {', '.join(VARIANTS)}, each optionally with @ and flags joined by commas "
                             f"(default: {' '.join(DEFAULT_VARIANTS)}); with --collect, the collected variants in "
                             "the table's order, the first the one the others are paired against (default: as found)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--minutes", type=float, default=45.0, help="wall-clock budget of each cell")
    parser.add_argument("--steps", type=int, default=10_000_000, help="env-step cap of each cell")
    parser.add_argument("--label-budget", type=int, default=1000)
    parser.add_argument("--jobs", type=int, default=2, help="cells trained at once (one core each)")
    parser.add_argument("--eval-every", type=int, default=50, help="episodes between the curve's eval points")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--final-eval-episodes", type=int, default=100, help="held-out seeds for the final score")
    parser.add_argument("--eval-seed", type=int, default=77, help="`dipper eval --seed` of the final score")
    parser.add_argument("--goal-eval", action=argparse.BooleanOptionalAction, default=True,
                        help="also score each checkpoint with the task's goal as every subgoal (`dipper eval "
                             "--subgoals goal`): what the higher level adds over its primitive alone")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "learner")
    parser.add_argument("--collect", nargs="+", type=Path, metavar="DIR",
                        help="train nothing: summarise and plot into --out the cells already scored in these "
                             "earlier --out folders (their ENV.csv and run folders), e.g. one sweep run in two parts")
    parser.add_argument("--rescore", action="store_true",
                        help="with --collect: score each collected cell's last checkpoint again, --jobs at once, on "
                             "--final-eval-episodes held-out seeds from --eval-seed (the first ones are those of the "
                             "earlier score), e.g. 500 to cut a 100-seed score's evaluation noise (±0.04 near 0.8); "
                             "needs the run folders (checkpoint.pt), which a record under benchmarks/records/ lacks")
    parser.add_argument("--record", type=Path, metavar="DIR",
                        help="also write into DIR what --collect reads (ENV.csv, each cell's metrics.csv and "
                             "config.json) with the summary, the plot and how it was run (record.json): tens of kB "
                             "to commit under benchmarks/records/, so that seeds run in different sessions, on "
                             "machines whose run folders are gone, can be merged later with --collect")
    parser.add_argument("extra", nargs="*", help="more `dipper train` flags for every cell, after --")
    args = parser.parse_args()
    if args.rescore and not args.collect:
        parser.error("--rescore scores the cells of --collect folders again; pass --collect DIR ... with it")
    args.out.mkdir(parents=True, exist_ok=True)
    if args.collect:
        results = collect(args.collect, args.env)
        found = list(dict.fromkeys(r["variant"] for r in results))
        if unknown := [v for v in args.variants or [] if v not in found]:  # before a --rescore's minutes
            raise SystemExit(f"--variants {' '.join(unknown)}: not among the collected cells' variants; those are "
                             f"{', '.join(found)}")
        args.variants = [*(args.variants or []), *(v for v in found if v not in (args.variants or []))]
        if args.rescore:
            results = rescore(results, args)
        report(results, args)
        if args.record:
            record(results, args)
        return

    args.variants = args.variants or list(DEFAULT_VARIANTS)
    for variant in args.variants:
        variant_flags(variant)  # an unknown name stops here, before any cell runs
    cells = [(variant, seed) for seed in args.seeds for variant in args.variants]
    pending, running, results = list(cells), {}, []
    scoring = ThreadPoolExecutor(max_workers=args.jobs)  # a slot stays taken while its cell is scored
    while pending or running:
        while pending and len(running) < args.jobs:
            variant, seed = pending.pop(0)
            name = cell_name(args.env, variant, seed)
            run_dir = args.out / name
            shutil.rmtree(run_dir, ignore_errors=True)
            command = [sys.executable, "-m", "app.cli", "train", "--env", args.env, "--seed", str(seed),
                       "--run-dir", str(run_dir), "--teacher", "scripted", "--steps", str(args.steps),
                       "--minutes", str(args.minutes), "--label-budget", str(args.label_budget),
                       "--eval-every", str(args.eval_every), "--eval-episodes", str(args.eval_episodes),
                       "--torch-threads", "1", *variant_flags(variant), *args.extra]
            log = (args.out / f"{name}.log").open("w")
            process = subprocess.Popen(command, cwd=ROOT, stdout=log, stderr=log)
            running[name] = {"variant": variant, "seed": seed, "process": process, "started": time.perf_counter(),
                             "peak": 0.0, "run_dir": run_dir, "score": None}
            print(f"started {name}", flush=True)
        time.sleep(1.0)
        for name, cell in list(running.items()):
            process = cell["process"]
            if cell["score"] is not None:  # trained; being scored
                if cell["score"].done():
                    del running[name]
                    if (score := cell["score"].result()) is not None:
                        results.append({"env": args.env, "variant": cell["variant"], "seed": cell["seed"], **score,
                                        "run_dir": cell["run_dir"]})
                        print(json.dumps(table_row(results[-1])), flush=True)
                continue
            if process.poll() is None:
                try:
                    cell["peak"] = max(cell["peak"], psutil.Process(process.pid).memory_info().rss / 2**30)
                except psutil.NoSuchProcess:
                    pass
                continue
            wall = time.perf_counter() - cell["started"]
            if process.returncode != 0:
                del running[name]
                print(f"{name}: training failed (exit {process.returncode}), see {args.out / (name + '.log')}",
                      file=sys.stderr)
                continue
            cell["score"] = scoring.submit(score_cell, cell["run_dir"], args, wall, cell["peak"])

    report(results, args)
    if args.record:
        record(results, args)


def score_cell(run_dir: Path, args: argparse.Namespace, wall: float, peak: float) -> dict | None:
    """A trained cell's final score on the held-out seeds and, with ``--goal-eval``, the same
    checkpoint's with the task's goal as every subgoal (`dipper eval --subgoals goal`: its primitive
    alone; nan for an algo without a SAC primitive), on the same seeds."""
    score = score_run(run_dir, args.final_eval_episodes, args.eval_seed, wall, peak)
    if score is None:
        return score
    score["final_eval_episodes"] = args.final_eval_episodes
    if not args.goal_eval:
        return score
    score["goal_success_rate"] = float("nan")  # every cell has the column, measured or not
    if json.loads((run_dir / "config.json").read_text()).get("algo") not in NO_SAC_PRIMITIVE:
        alone = score_run(run_dir, args.final_eval_episodes, args.eval_seed, wall, peak, subgoals="goal")
        if alone is not None:
            score["goal_success_rate"] = alone["eval_success_rate"]
    return score


def collect(folders: list[Path], env: str) -> list[dict]:
    """The scored cells of earlier runs of this script (``--collect``), with their curves."""
    results = []
    for folder in folders:
        table = folder / f"{env}.csv"
        if not table.exists():
            raise SystemExit(f"{table} does not exist; pass --out folders of finished runs of this script (and --env)")
        with table.open() as handle:
            for row in csv.DictReader(handle):
                cell = {k: (v if k in ("env", "variant") else float(v or "nan")) for k, v in row.items()}
                cell["seed"] = int(cell["seed"])
                cell["run_dir"] = folder / cell_name(env, cell["variant"], cell["seed"])
                if not (cell["run_dir"] / "metrics.csv").exists():
                    raise SystemExit(f"{cell['run_dir']}/metrics.csv does not exist: --collect reads the --out folders "
                                     "the cells trained in or --record folders; an earlier --collect's --out holds only "
                                     "its tables (pass its --record folder, or the folders it collected)")
                cell["curve"] = read_curve(cell["run_dir"])
                results.append(cell)
    return results


def rescore(results: list[dict], args: argparse.Namespace) -> list[dict]:
    """``--rescore``: the collected cells with their final scores measured again on the checkpoints in
    their run folders (``score_cell``, ``--jobs`` at once); wall time, peak memory and curve as
    collected. Without ``--goal-eval`` the g* score is dropped (nan) rather than left on other seeds."""
    missing = [str(r["run_dir"]) for r in results if not (r["run_dir"] / "checkpoint.pt").exists()]
    if missing:
        raise SystemExit(f"--rescore needs each cell's checkpoint; there is none in {', '.join(missing)}. A record "
                         "under benchmarks/records/ keeps only metrics.csv and config.json: pass the --out folders "
                         "the cells trained in")
    print(f"rescoring {len(results)} cells on {args.final_eval_episodes} held-out seeds, {args.jobs} at once", flush=True)
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = {pool.submit(score_cell, r["run_dir"], args, r["wall_time_min"] * 60, r["peak_rss_gb"]): i
                   for i, r in enumerate(results)}
        scores = [None] * len(results)
        for done, future in enumerate(as_completed(futures), 1):  # minutes each: say so as they come
            scores[futures[future]] = score = future.result()
            print(f"[{done}/{len(results)}] {results[futures[future]]['run_dir'].name}: "
                  f"{'failed' if score is None else score['eval_success_rate']}", flush=True)
    rescored = []
    for result, score in zip(results, scores):
        if score is None:
            raise SystemExit(f"{result['run_dir']}: `dipper eval` failed (its error is above); nothing was written")
        score.pop("curve")  # the training curve, as collected
        rescored.append({**result, "goal_success_rate": float("nan"), **score})
    return rescored


def learns_from_labels(result: dict) -> bool:
    """Whether a cell's algo (its config.json, beside the metrics.csv every cell has) trains a policy on
    the labels (``LABEL_LEARNERS``, with DPO steps: ``goal-only``'s ``--higher-updates 0`` takes none):
    the others' label counts are the teacher's answers to pairs nothing learns from, so no
    label-efficiency figure is drawn or tabled for them."""
    config = json.loads((result["run_dir"] / "config.json").read_text())
    return config.get("algo") in LABEL_LEARNERS and config.get("higher_updates", 1) > 0


def labels_column(rows: list[dict]) -> str:
    """The summary's "labels (mean)": the teacher answers every cell's pairs, but for a variant that
    learns nothing from them (hac, raps, dac, hier, goal-only) the count says so rather than pass for labels used."""
    mean = np.mean([r["labels"] for r in rows])
    unused = bool(mean > 0) and not any(learns_from_labels(r) for r in rows)  # dac's pairs go unlabelled: plain 0
    return f"{mean:,.0f}" + " answered, none used" * unused


def table_row(result: dict) -> dict:
    """A cell's row of ENV.csv: its scores, without its curve and folder."""
    return {k: v for k, v in result.items() if k not in ("curve", "run_dir")}


def record(results: list[dict], args: argparse.Namespace) -> None:
    """``--record DIR``: a folder ``--collect`` reads (ENV.csv and each cell's metrics.csv and config.json),
    with the summary, the plot and record.json (the command, the commit, the machine), small enough to commit."""
    dest = args.record
    dest.mkdir(parents=True, exist_ok=True)
    for suffix in (".csv", "_summary.md", ".png"):
        shutil.copy2(args.out / f"{args.env}{suffix}", dest / f"{args.env}{suffix}")
    for result in results:
        cell = dest / result["run_dir"].name
        cell.mkdir(exist_ok=True)
        for name in ("metrics.csv", "config.json"):
            if (result["run_dir"] / name).exists() and (result["run_dir"] / name).resolve() != (cell / name).resolve():
                shutil.copy2(result["run_dir"] / name, cell / name)
    commit = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=ROOT, capture_output=True,
                            text=True).stdout.strip()
    sources = [json.loads((folder / "record.json").read_text()) for folder in (args.collect or [])
               if (folder / "record.json").exists()]  # merged records keep how each part was run
    (dest / "record.json").write_text(json.dumps({
        "command": ["python", "benchmarks/learner.py", *sys.argv[1:]], "commit": commit or None,
        "recorded_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "cpus": psutil.cpu_count(),
        "memory_gb": round(psutil.virtual_memory().total / 2**30, 1),
        "cells": [f"{r['variant']} seed {r['seed']}" for r in results], "sources": sources}, indent=2) + "\n")
    print(f"recorded {len(results)} cells in {dest} (merge later with --collect {dest} ...)")


def report(results: list[dict], args: argparse.Namespace) -> None:
    """ENV.csv, ENV_summary.md (printed) and ENV.png in --out."""
    write_csv(args.out / f"{args.env}.csv", [table_row(r) for r in results])
    summary = summarise(results, args)
    (args.out / f"{args.env}_summary.md").write_text(summary)
    print(summary)
    plot(results, args.out / f"{args.env}.png", args.env)
    print(f"wrote {args.out / (args.env + '_summary.md')} and {args.out / (args.env + '.png')}")


def summarise(results: list[dict], args: argparse.Namespace) -> str:
    rng = np.random.default_rng(0)
    results = sorted(results, key=lambda r: r["seed"])  # every "per seed" list in seed order, whatever finished first
    if args.collect:  # merged cells: their own budgets (config.json), not this command's defaults
        minutes = sorted({json.loads((r["run_dir"] / "config.json").read_text()).get("minutes", float("nan"))
                          for r in results if (r["run_dir"] / "config.json").exists()})
        budget = (f"{' / '.join(f'{m:g}' for m in minutes) or '?'} min per cell, merged from {len(args.collect)} "
                  f"earlier run{'s' * (len(args.collect) > 1)} (cells at once: see each run's record.json)")
    else:
        budget = f"{args.minutes:g} min per cell, {args.jobs} cells at once"
    lines = [f"{args.env}, {budget}, ≤ {args.label_budget} labels, "
             f"last checkpoint on {eval_episodes_text(results, args)} held-out seeds; flags for all: "
             f"`{' '.join(args.extra) or '(defaults)'}`", "",
             "| variant | seeds | success mean | 95 % bootstrap CI | per seed | env steps (mean) | labels (mean) | "
             f"labels to {LABEL_TARGET:g} (per seed) | subgoal distance (m) | g* as every subgoal (mean; per seed) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for variant in args.variants:
        rows = [r for r in results if r["variant"] == variant]
        if not rows:
            continue
        success = [r["eval_success_rate"] for r in rows]
        low, high = bootstrap_interval(success, rng)
        lines.append(f"| {variant} | {len(rows)} | {np.mean(success):.3f} | [{low:.3f}, {high:.3f}] | "
                     f"{', '.join(f'{s:.2f}' for s in success)} | {np.mean([r['env_steps'] for r in rows]):,.0f} | "
                     f"{labels_column(rows)} | "
                     f"{', '.join(format(labels_to_reach(r['curve']), '.0f') if learns_from_labels(r) else '–' for r in rows)} | "
                     f"{np.mean([r['subgoal_distance'] for r in rows]):.3f} | {goal_column(rows)} |")
    kinds = sorted({k for r in results for k in r if k.startswith("by_goal_")})
    if kinds:  # pick-and-place: where the successes are
        lines += ["", "Success per kind of goal (mean over seeds; per seed):", ""]
        for variant in args.variants:
            rows = [r for r in results if r["variant"] == variant]
            if not rows:
                continue
            parts = [f"{kind[len('by_goal_'):]} {np.mean([r.get(kind, np.nan) for r in rows]):.3f} "
                     f"({', '.join(f'{r.get(kind, np.nan):.2f}' for r in rows)})" for kind in kinds]
            lines.append(f"- {variant}: {'; '.join(parts)}")
    lines += paired_lines(results, args.variants, rng)
    return "\n".join(lines) + "\n"


def eval_episodes_text(results: list[dict], args: argparse.Namespace) -> str:
    """How many held-out seeds the final scores used: the cells' own count (``final_eval_episodes``;
    records from before the column have none: this command's ``--final-eval-episodes``)."""
    counts = sorted({int(r["final_eval_episodes"]) for r in results if r.get("final_eval_episodes", np.nan) > 0})
    return " / ".join(f"{n:,}" for n in counts) if counts else f"{args.final_eval_episodes:,}"


def paired_lines(results: list[dict], variants: list[str], rng: np.random.Generator) -> list[str]:
    """Each variant after the first against the first, on the seeds both have: the per-seed
    difference of the final scores, its mean with a 95 % bootstrap interval (resampling the seeds)
    and a t interval (the bootstrap's is too narrow at a few seeds), and on how many seeds the first
    is ahead. Two cells of a seed share its training seed and held-out seeds, so their difference
    is far less noisy than the two means' intervals suggest."""
    from scipy import stats

    scores = {(r["variant"], r["seed"]): r["eval_success_rate"] for r in results}
    first, lines = variants[0], []
    for other in variants[1:]:
        seeds = sorted(seed for variant, seed in scores if variant == first and (other, seed) in scores)
        if not seeds:
            continue
        diff = np.array([scores[first, seed] - scores[other, seed] for seed in seeds])
        low, high = bootstrap_interval(diff, rng)
        if len(diff) > 1:
            half = stats.t.ppf(0.975, len(diff) - 1) * diff.std(ddof=1) / np.sqrt(len(diff))
            t_text = f"t [{diff.mean() - half:+.3f}, {diff.mean() + half:+.3f}], sd {diff.std(ddof=1):.3f}"
        else:
            t_text = "t interval needs 2 seeds"
        lines.append(f"- {first} − {other}, paired on seeds {', '.join(map(str, seeds))}: **{diff.mean():+.3f}**, "
                     f"95 % bootstrap [{low:+.3f}, {high:+.3f}], {t_text}; per seed "
                     f"{', '.join(f'{d:+.3f}' for d in diff)}; ahead on {int((diff > 0).sum())} of {len(diff)}, "
                     f"behind on {int((diff < 0).sum())}")
    return ["", f"Paired differences of the final score against {first} (same seed, same held-out seeds):", "", *lines] if lines else []


def goal_column(rows: list[dict]) -> str:
    """The ``--goal-eval`` scores of a variant's cells: mean and per seed (– where not measured)."""
    alone = [r.get("goal_success_rate", float("nan")) for r in rows]
    if all(np.isnan(alone)):
        return "–"
    return f"{np.nanmean(alone):.3f}; {', '.join(f'{a:.2f}' for a in alone)}"


def plot(results: list[dict], path: Path, env: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, (success_ax, labels_ax, accuracy_ax) = plt.subplots(1, 3, figsize=(16, 4))
    for variant in dict.fromkeys(r["variant"] for r in results):
        curves = []
        for r in (r for r in results if r["variant"] == variant):
            rows = [row for row in r["curve"] if row["eval_success_rate"] == row["eval_success_rate"]]
            curves.append((np.array([row["env_steps"] for row in rows]), np.array([row["eval_success_rate"] for row in rows]),
                           np.array([row["env_steps"] for row in r["curve"]]),
                           np.array([row.get("held_out_accuracy", np.nan) for row in r["curve"]]),
                           np.array([row.get("held_out_accuracy_policy", np.nan) for row in r["curve"]])))
        start, end = max(c[0][0] for c in curves), min(c[0][-1] for c in curves)  # where every seed has a point
        grid = np.linspace(start, end, 50)
        success = np.array([np.interp(grid, c[0], c[1]) for c in curves])
        line, = success_ax.plot(grid, success.mean(0), label=f"{variant} (n={len(curves)})")
        success_ax.fill_between(grid, success.min(0), success.max(0), color=line.get_color(), alpha=0.2)
        no_labels = not learns_from_labels(next(r for r in results if r["variant"] == variant))
        for r in ([] if no_labels else (r for r in results if r["variant"] == variant)):  # label efficiency
            rows = [row for row in r["curve"] if row["eval_success_rate"] == row["eval_success_rate"]]
            labels_ax.plot([row["labels"] for row in rows], [row["eval_success_rate"] for row in rows],
                           color=line.get_color(), alpha=0.6)
        for steps, _, acc_steps, accuracy, policy_part in ([c for c in curves] if not no_labels else []):
            ok = ~np.isnan(accuracy)
            accuracy_ax.plot(acc_steps[ok], accuracy[ok], color=line.get_color(), alpha=0.6)
            ok = ~np.isnan(policy_part)  # runs from before the column have none
            accuracy_ax.plot(acc_steps[ok], policy_part[ok], color=line.get_color(), alpha=0.6, ls=":")
    success_ax.set(xlabel="env steps", ylabel="eval success (10 held-out seeds per point)", ylim=(0, 1),
                   title=f"{env}: mean over seeds, band = min–max")
    labels_ax.set(xlabel="labels used", ylabel="eval success (10 held-out seeds per point)", ylim=(0, 1),
                  title="success against labels, one line per seed")
    labels_ax.axhline(LABEL_TARGET, color="grey", lw=0.5)
    accuracy_ax.set(xlabel="env steps", ylabel="held-out pair accuracy of π_U's implied preference", ylim=(0, 1),
                    title="one line per seed; dotted: Σ αΔlog π_U alone")
    accuracy_ax.axhline(0.5, color="grey", lw=0.5)
    for ax in (success_ax, accuracy_ax):  # 40k, not 40000 (six-digit step counts run into each other)
        ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda x, _: f"{x / 1000:g}k" if x else "0"))
    if not any(learns_from_labels(r) for r in results):  # HIER alone, say: two empty panels would puzzle
        for ax in (labels_ax, accuracy_ax):
            ax.set_xticks([])
            ax.text(0.5, 0.75, "no variant here learns from labels", ha="center", va="center",
                    transform=ax.transAxes, color="grey")
    fig.tight_layout()
    # below the panels: variant names with their flags are long, and inside a panel they squeeze it
    handles, labels = success_ax.get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper left", bbox_to_anchor=(0.0, 0.0), fontsize=8, frameon=False)
    fig.savefig(path, dpi=120, bbox_inches="tight")


if __name__ == "__main__":
    main()
