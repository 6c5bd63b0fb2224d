"""`dipper plot DIR`: a sweep folder's figures (PNG and SVG) and its summary table.

Every figure shows, per method (a learner and its grid point), the mean over seeds and a 95 %
stratified-bootstrap band (rliable's ``get_interval_estimates``, percentile method, resampling the
seeds at each point of the x axis); the table gives each method's final `dipper eval` success on
held-out seeds with its mean, interval, interquartile mean (IQM) and seeds.
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from trainer.config import ConfigError
from trainer.sweep import MANIFEST, RESULTS
from trainer.train import METRICS

BOOTSTRAP_REPS = 2000
CURVE_POINTS = 50
FIGURES = ("success", "subgoal_distance", "success_vs_labels")
SUMMARY = "summary.md"


def method_of(row: dict) -> str:
    """What a figure's line stands for: the learner and its grid point (seeds are averaged over)."""
    return f"{row['algo']} {row['grid']}".strip()


def interval_estimates(scores: np.ndarray) -> dict[str, np.ndarray]:
    """The mean over seeds (axis 0) of ``scores`` (seeds × points) and its 95 % bootstrap interval at
    each point: ``{"mean", "low", "high"}`` (rliable's stratified bootstrap, percentile method)."""
    import warnings

    from rliable import library

    with warnings.catch_warnings():  # rliable hands arch a RandomState, which arch has deprecated
        warnings.simplefilter("ignore", FutureWarning)
        estimate, interval = library.get_interval_estimates(
            {"m": scores}, lambda sample: sample.mean(axis=0), reps=BOOTSTRAP_REPS,
            random_state=np.random.RandomState(0))
    return {"mean": estimate["m"], "low": interval["m"][0], "high": interval["m"][1]}


def read_results(folder: Path) -> list[dict]:
    if not folder.is_dir():
        raise ConfigError(f"{folder} is not a folder; pass the --out of a `dipper sweep`")
    path = folder / RESULTS
    if not path.exists():
        raise ConfigError(f"{folder} has no {RESULTS}; run `dipper sweep --out {folder} ...` first")
    with path.open() as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        raise ConfigError(f"{path} has no finished cell yet; rerun the `dipper sweep` that made it")
    for row in rows:
        row["curve"] = read_metrics(folder / row["run_dir"])
    return rows


def read_metrics(run_dir: Path) -> dict[str, np.ndarray]:
    with (run_dir / METRICS).open() as handle:
        rows = list(csv.DictReader(handle))
    return {name: np.array([float(row[name]) for row in rows]) for name in rows[0]} if rows else {}


def curve(rows: list[dict], x: str, y: str) -> tuple[np.ndarray, np.ndarray] | None:
    """The x points and each seed's ``y`` there (seeds × points): every seed's curve interpolated
    onto the x range all of them cover. None when a seed has no point."""
    curves = []
    for row in rows:
        xs, ys = row["curve"].get(x), row["curve"].get(y)
        if xs is None or ys is None:
            return None
        keep = ~np.isnan(ys)
        if not keep.any():
            return None
        curves.append((xs[keep], ys[keep]))
    start, end = max(c[0][0] for c in curves), min(c[0][-1] for c in curves)
    grid = np.linspace(start, end, CURVE_POINTS) if end > start else np.array([end])
    return grid, np.array([np.interp(grid, xs, ys) for xs, ys in curves])


def plot_curves(results: list[dict], x: str, y: str, xlabel: str, ylabel: str, path: Path,
                skip=lambda rows: False) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = list(dict.fromkeys(r["env"] for r in results))
    fig, axes = plt.subplots(1, len(envs), figsize=(5.5 * len(envs), 4), squeeze=False)
    for ax, env in zip(axes[0], envs):
        for method, rows in group(r for r in results if r["env"] == env).items():
            drawn = None if skip(rows) else curve(rows, x, y)
            if drawn is None:
                continue
            grid, scores = drawn
            band = interval_estimates(scores)
            line, = ax.plot(grid, band["mean"], marker="o" if len(grid) == 1 else None,
                            label=f"{method} (n={len(rows)})")
            ax.fill_between(grid, band["low"], band["high"], color=line.get_color(), alpha=0.2)
        ax.set(xlabel=xlabel, ylabel=ylabel, title=f"{env}: mean over seeds, 95 % bootstrap band")
        if y.endswith("success_rate"):
            ax.set_ylim(-0.02, 1.02)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize="small")
    save(fig, path)


def plot_ablation(results: list[dict], key: str, values: list[str], path: Path) -> None:
    """Final success against one grid field's ``values`` (Fig. 6/7): a line per learner and other grid
    values, each point the mean over seeds with its 95 % bootstrap interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    try:
        positions = {value: float(value) for value in values}
    except ValueError:  # words (e.g. --grid pairing=same-start,random): evenly spaced, named
        positions = {value: float(i) for i, value in enumerate(values)}
    envs = list(dict.fromkeys(r["env"] for r in results))
    fig, axes = plt.subplots(1, len(envs), figsize=(5.5 * len(envs), 4), squeeze=False)
    for ax, env in zip(axes[0], envs):
        lines: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
        for row in (r for r in results if r["env"] == env):
            point = dict(part.split("=", 1) for part in row["grid"].split(",") if part)
            rest = ",".join(f"{k}={v}" for k, v in point.items() if k != key)
            lines[f"{row['algo']} {rest}".strip()][point[key]].append(float(row["success_rate"]))
        for label, by_value in lines.items():
            shown = [value for value in values if value in by_value]
            bands = [interval_estimates(np.array(by_value[value])[:, None]) for value in shown]
            mean = np.array([band["mean"][0] for band in bands])
            errors = np.array([[band["mean"][0] - band["low"][0], band["high"][0] - band["mean"][0]] for band in bands]).T
            ax.errorbar([positions[value] for value in shown], mean, yerr=errors, marker="o", capsize=3, label=label)
        ax.set_xticks(list(positions.values()), list(positions))
        ax.set(xlabel=key, ylabel="final success (held-out seeds)", ylim=(-0.02, 1.02),
               title=f"{env}: {key}, mean and 95 % bootstrap interval")
        ax.legend(fontsize="small")
    save(fig, path)


def save(fig, path: Path) -> None:
    """``path`` as PNG and SVG."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    for suffix in (".png", ".svg"):
        fig.savefig(path.parent / (path.name + suffix), dpi=120)
    plt.close(fig)


def group(rows) -> dict[str, list[dict]]:
    methods: dict[str, list[dict]] = defaultdict(list)
    for row in rows:
        methods[method_of(row)].append(row)
    return dict(methods)


def summary_table(results: list[dict]) -> str:
    """Final success per task and method: mean, 95 % interval, IQM, seeds, ready for a README."""
    from rliable import metrics

    lines = ["| env | method | seeds | success mean | 95 % bootstrap CI | IQM | per seed | env steps (mean) | "
             "labels (mean) | subgoal distance (m) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for env in dict.fromkeys(r["env"] for r in results):
        for method, rows in group(r for r in results if r["env"] == env).items():
            rows = sorted(rows, key=lambda r: int(r["seed"]))
            success = np.array([float(r["success_rate"]) for r in rows])
            band = interval_estimates(success[:, None])
            lines.append(
                f"| {env} | {method} | {', '.join(r['seed'] for r in rows)} | {band['mean'][0]:.3f} | "
                f"[{band['low'][0]:.3f}, {band['high'][0]:.3f}] | {metrics.aggregate_iqm(success[:, None]):.3f} | "
                f"{', '.join(f'{s:.2f}' for s in success)} | {np.mean([float(r['env_steps']) for r in rows]):,.0f} | "
                f"{np.mean([float(r['labels']) for r in rows]):,.0f} | "
                f"{np.mean([float(r['subgoal_distance']) for r in rows]):.3f} |")
    return "\n".join(lines) + "\n"


def plot_sweep(folder: Path) -> list[Path]:
    """Write the figures and ``summary.md`` of a sweep folder; returns the files written."""
    results = read_results(folder)
    manifest_path = folder / MANIFEST
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    written = []
    plot_curves(results, "env_steps", "eval_success_rate", "env steps", "eval success rate (held-out seeds)",
                folder / "success")
    plot_curves(results, "env_steps", "subgoal_distance", "env steps",
                "subgoal distance (m): ‖subgoal − achieved after k steps‖", folder / "subgoal_distance")
    plot_curves(results, "labels", "eval_success_rate", "labels used", "eval success rate (held-out seeds)",
                folder / "success_vs_labels",
                skip=lambda rows: all(float(r["labels"]) == 0 for r in rows))  # a learner without labels (hier, flat)
    written += [folder / f"{name}{suffix}" for name in FIGURES for suffix in (".png", ".svg")]
    for key, values in manifest.get("grid", {}).items():
        if len(values) > 1:
            plot_ablation(results, key, values, folder / f"ablation_{key}")
            written += [folder / f"ablation_{key}{suffix}" for suffix in (".png", ".svg")]
    header = (f"Final `dipper eval` success on {results[0]['eval_episodes']} held-out seeds (eval seed "
              f"{results[0]['eval_seed']}) per cell; interval: 95 % stratified bootstrap over seeds (rliable, "
              f"{BOOTSTRAP_REPS} resamples); IQM: interquartile mean over seeds.\n\n")
    (folder / SUMMARY).write_text(header + summary_table(results))
    written.append(folder / SUMMARY)
    return written
