"""`dipper sweep`: every (env, algo, seed, grid point) as its own `dipper train` run folder, each a Ray task.

A cell is one run folder ``DIR/{env}__{algo}__{seed}`` (plus ``__`` and a short hash of its override
flags when it has any), trained by ``trainer.train.train`` in a Ray worker and then scored by
``evaluate_run`` (`dipper eval`) on held-out seeds into ``score.json``. A cell whose ``score.json``
answers the same request (steps, minutes, evaluation) is finished and skipped on a rerun; any other
cell is (re)started, and `dipper train` resumes it from its checkpoint. Without an address Ray starts
on this machine's cores; with one it joins that cluster (``DIR`` must then be on a filesystem every
node sees, and every node needs this package installed).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import datetime as dt
import hashlib
import io
import itertools
import json
import os
import shlex
import sys
import time
import traceback
import typing
from pathlib import Path

from trainer.config import ConfigError, TrainConfig
from trainer.tasks import TASKS

SCORE = "score.json"
"""A finished cell's `dipper eval` figures and the request (steps, minutes, evaluation) they answer."""
LOG = "sweep.log"
"""What a cell printed, one run after another; a failed cell is reported with its last line."""
RESULTS = "results.csv"
MANIFEST = "sweep.json"
"""The sweep's request (envs, algos, seeds, grid, flags), for `dipper plot`."""
RESULT_COLUMNS = ("env", "algo", "seed", "grid", "overrides", "run_dir", "env_steps", "labels", "success_rate",
                  "subgoal_distance", "wall_time_s", "eval_episodes", "eval_seed")
SWEEP_FLAGS = {"env": "--envs", "algo": "--algos", "seed": "--seeds", "steps": "--steps", "minutes": "--minutes",
               "run_dir": "--out"}
"""TrainConfig fields the sweep sets itself: neither a --grid key nor a flag after --."""
DEFAULT_ALGO = "default"
"""The --algos name of each task's default learner (`trainer.config.TASK_ALGOS`)."""


@dataclasses.dataclass(frozen=True)
class Cell:
    """One run of the sweep: a task, a learner, a seed and the flags that make it differ from the rest."""

    env: str
    algo: str
    seed: int
    grid: tuple[tuple[str, str], ...]  # (field, value) of this grid point, e.g. (("lam", "0.05"),)
    extra: tuple[str, ...]  # the `dipper train` flags after -- (the same for every cell)

    @property
    def overrides(self) -> list[str]:
        """The `dipper train` flags of this cell beyond env, algo, seed, steps and minutes."""
        return [*(part for name, value in self.grid for part in (field_flag(name), value)), *self.extra]

    @property
    def grid_label(self) -> str:
        return ",".join(f"{name}={value}" for name, value in self.grid)

    @property
    def name(self) -> str:
        base = f"{self.env}__{self.algo}__{self.seed}"
        if not self.overrides:
            return base
        return f"{base}__{hashlib.sha1(json.dumps(self.overrides).encode()).hexdigest()[:8]}"

    @property
    def method(self) -> str:
        """What the figures compare: the learner and its grid point (the seed is what they average over)."""
        return f"{self.algo} {self.grid_label}".strip()


@dataclasses.dataclass
class SweepRequest:
    """What `dipper sweep` was asked for (checked by ``plan``)."""

    envs: list[str]
    algos: list[str]
    seeds: list[int]
    steps: int
    minutes: float
    grid: list[tuple[str, list[str]]]
    extra: list[str]
    out: Path
    cpus_per_run: float
    eval_episodes: int
    eval_seed: int
    address: str | None = None

    def score_request(self) -> dict:
        """A cell is finished when its score answers exactly this."""
        return {"steps": self.steps, "minutes": self.minutes, "eval_episodes": self.eval_episodes,
                "eval_seed": self.eval_seed}


# -- the request, checked before anything is written -----------------------------------------------
def field_types() -> dict[str, type]:
    """Every settable TrainConfig field by its dotted name (``lam``, ``lower.hidden``) and its type."""
    types: dict[str, type] = {}

    def walk(cls: type, prefix: str) -> None:
        for name, kind in typing.get_type_hints(cls).items():
            if dataclasses.is_dataclass(kind):
                walk(kind, f"{prefix}{name}.")
            elif not name.isupper():
                types[prefix + name] = kind

    walk(TrainConfig, "")
    return types


def field_flag(name: str) -> str:
    """The `dipper train` flag of a dotted field name: ``lower.batch_size`` -> ``--lower.batch-size``."""
    return "--" + name.replace("_", "-")


def split_list(text: str, flag: str, example: str) -> list[str]:
    items = [item.strip() for item in text.split(",")]
    if not text.strip() or any(not item for item in items):
        raise ConfigError(f"{flag} takes names joined by commas, e.g. {flag} {example}; got {text!r}")
    return items


def parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(item) for item in text.split(",")]
    except ValueError:
        raise ConfigError(f"--seeds takes integers joined by commas, e.g. --seeds 0,1,2; got {text!r}") from None
    if any(seed < 0 for seed in seeds) or len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds takes distinct integers >= 0 joined by commas, e.g. --seeds 0,1,2; got {text!r}")
    return seeds


def parse_grid(entries: list[str]) -> list[tuple[str, list[str]]]:
    """``["lam=0,0.05", "lower.hidden=64,256"]`` -> fields and their values, each checked against its type."""
    types = field_types()
    grid: list[tuple[str, list[str]]] = []
    for entry in entries:
        key, sep, values = entry.partition("=")
        name = key.strip().lstrip("-").replace("-", "_")
        if not sep or not name or not values.strip():
            raise ConfigError(f"--grid takes FIELD=V1,V2,... (e.g. --grid lam=0,0.05,0.1); got {entry!r}")
        if name in SWEEP_FLAGS:
            raise ConfigError(f"--grid {name}: the sweep sets {name} itself; use {SWEEP_FLAGS[name]}")
        if name not in types:
            raise ConfigError(f"--grid {key!r}: no such `dipper train` flag; use a field of `dipper train --help` "
                              "(e.g. lam, alpha, lower.hidden)")
        if name in (seen for seen, _ in grid):
            raise ConfigError(f"--grid {name} is given twice; give all its values in one --grid {name}=V1,V2")
        kind = types[name]
        items = [item.strip() for item in values.split(",")]
        for item in items:
            try:
                grid_value(kind, item)
            except ValueError:
                raise ConfigError(f"--grid {name}: {item!r} is not a {type_name(kind)}; give {type_name(kind)} values "
                                  f"joined by commas, e.g. --grid {name}=V1,V2") from None
        if len(set(items)) != len(items):
            raise ConfigError(f"--grid {name} repeats a value ({values}); give each value once")
        grid.append((name, items))
    return grid


def grid_value(kind: typing.Any, text: str) -> typing.Any:
    """``text`` as a value of the field type ``kind`` (``float | None`` takes ``None`` too); ValueError if not."""
    options = [option for option in typing.get_args(kind) if option is not type(None)] or [kind]
    if len(options) < len(typing.get_args(kind)) and text == "None":
        return None
    kind = options[0]
    if kind is bool:
        if text.lower() not in ("true", "false"):
            raise ValueError(text)
        return text.lower() == "true"
    value = kind(text)
    if not text or value != value:  # an empty string or NaN is not a grid point
        raise ValueError(text)
    return value


def type_name(kind: typing.Any) -> str:
    return getattr(kind, "__name__", str(kind))


def _tyro_reason(text: str) -> str:
    """The gist of tyro's boxed error message, on one line."""
    lines = [line.strip(" │╭╮╰╯─-") for line in text.splitlines()]
    lines = [line for line in lines if line and not line.startswith("For full helptext")]
    return " ".join(" ".join(lines[1:4]).split()) or "unparsable"


def base_config(request: SweepRequest, cell: Cell) -> TrainConfig:
    """The config a cell starts from: what `dipper train --env ENV --algo ALGO` fills in given the
    cell's overrides (``task_defaults``; a grid point's --segment-length can drop a group), and the
    flags after --."""
    import tyro

    from trainer.config import task_defaults, task_switches

    messages = io.StringIO()
    try:
        with contextlib.redirect_stderr(messages), contextlib.redirect_stdout(messages):
            return tyro.cli(TrainConfig, args=list(request.extra), prog="dipper train",
                            default=task_defaults(cell.env, cell.algo, task_switches(cell.overrides)[1]))
    except SystemExit:
        raise ConfigError(f"the flags after -- are not `dipper train` flags ({_tyro_reason(messages.getvalue())}); "
                          "fix them (see `dipper train --help`)") from None


def cell_config(cell: Cell, request: SweepRequest) -> TrainConfig:
    config = base_config(request, cell)
    config.env, config.algo, config.seed = cell.env, cell.algo, cell.seed
    config.steps, config.minutes = request.steps, request.minutes
    config.run_dir = str(request.out / cell.name)
    if "--torch-threads" not in request.extra:
        config.torch_threads = max(1, int(request.cpus_per_run))
    types = field_types()
    for name, value in cell.grid:
        *parents, leaf = name.split(".")
        owner = config
        for parent in parents:
            owner = getattr(owner, parent)
        setattr(owner, leaf, grid_value(types[name], value))
    return config


def task_algos(env: str, algos: list[str]) -> list[str]:
    """``algos`` on ``env``: ``DEFAULT_ALGO`` becomes the task's own learner (``default_algo``: what
    `dipper train --env ENV` trains without --algo), each learner once, in the order given."""
    from trainer.config import default_algo

    return list(dict.fromkeys(default_algo(env) if algo == DEFAULT_ALGO else algo for algo in algos))


def plan(request: SweepRequest) -> list[tuple[Cell, TrainConfig]]:
    """Every cell and its config, or ``ConfigError`` naming the fix (nothing is written either way)."""
    for env in request.envs:
        if env not in TASKS:
            raise ConfigError(f"unknown env {env!r} in --envs; use names from: {', '.join(TASKS)}")
    from trainer.config import ALGOS

    for algo in request.algos:
        if algo not in ALGOS and algo != DEFAULT_ALGO:
            raise ConfigError(f"unknown algo {algo!r} in --algos; use {DEFAULT_ALGO} (each task's own) or "
                              f"names from: {', '.join(ALGOS)}")
    if request.steps <= 0:
        raise ConfigError(f"--steps must be > 0; got {request.steps}")
    if request.minutes < 0:
        raise ConfigError(f"--minutes must be >= 0; got {request.minutes}")
    if request.cpus_per_run <= 0:
        raise ConfigError(f"--cpus-per-run must be > 0; got {request.cpus_per_run}")
    if request.eval_episodes <= 0:
        raise ConfigError(f"--final-eval-episodes must be > 0; got {request.eval_episodes}")
    if request.out.exists() and not request.out.is_dir():
        raise ConfigError(f"--out {request.out} is a file; give a folder (made if missing) for the sweep's run folders")
    for flag in request.extra:
        name = flag.lstrip("-").partition("=")[0].replace("-", "_")
        if flag.startswith("--") and name in SWEEP_FLAGS:
            raise ConfigError(f"{flag} after --: the sweep sets {name} itself; use {SWEEP_FLAGS[name]} instead")
    cells = []
    points = itertools.product(*[[(name, value) for value in values] for name, values in request.grid])
    for point in points:
        for env in request.envs:
            for algo, seed in itertools.product(task_algos(env, request.algos), request.seeds):
                cell = Cell(env, algo, seed, tuple(point), tuple(request.extra))
                config = cell_config(cell, request)
                try:
                    config.validate()
                except ConfigError as exc:
                    raise ConfigError(f"cell {cell.name} ({' '.join(cell.overrides) or 'no overrides'}): {exc}") from None
                cells.append((cell, config))
    return cells


# -- one cell, in a Ray worker ---------------------------------------------------------------------
def read_score(run_dir: Path) -> dict | None:
    try:
        return json.loads((run_dir / SCORE).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def is_finished(run_dir: Path, request: SweepRequest) -> bool:
    score = read_score(run_dir)
    return score is not None and score.get("request") == request.score_request()


def training_wall_time(run_dir: Path) -> float:
    """Seconds of training over every `dipper train` run of the folder. metrics.csv's ``wall_time_s``
    and ``env_steps_per_s`` count from each run's start, so env_steps − env_steps_per_s × wall_time_s
    is the step a row's run started from: it changes where a resumed run begins."""
    from trainer.train import METRICS

    last_wall: dict[int, float] = {}
    with contextlib.suppress(OSError), (run_dir / METRICS).open() as handle:
        for row in csv.DictReader(handle):
            wall = float(row["wall_time_s"])
            start = round(float(row["env_steps"]) - float(row["env_steps_per_s"]) * wall)
            last_wall[start] = wall
    return sum(last_wall.values())


def last_line(path: Path) -> str:
    with contextlib.suppress(OSError):
        lines = [line for line in path.read_text(errors="replace").splitlines() if line.strip()]
        if lines:
            return lines[-1].strip()
    return "(no log)"


def train_cell(config: dict, request: dict) -> bool:
    """Train one cell to its budget (resuming its checkpoint), then score it with `dipper eval` into
    ``score.json``; everything it prints goes to the cell's log. True when it finished."""
    from trainer.train import evaluate_run, train

    config = TrainConfig.from_dict(config)
    run_dir = Path(config.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    with (run_dir / LOG).open("a") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        print(f"--- {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M:%S} UTC: dipper train "
              f"{shlex.join(train_flags(config))}", flush=True)
        try:
            train(config, progress=False)
            score = evaluate_run(run_dir, request["eval_episodes"], request["eval_seed"])
        except ConfigError as exc:
            print(f"error: {exc}", flush=True)
            return False
        except Exception:  # noqa: BLE001 (any failure of one cell is reported; the others go on)
            traceback.print_exc(file=log)
            log.flush()
            return False
        score.update(request=request, wall_time_s=training_wall_time(run_dir))
        (run_dir / (SCORE + ".tmp")).write_text(json.dumps(score) + "\n")
        os.replace(run_dir / (SCORE + ".tmp"), run_dir / SCORE)
        print(f"score: {json.dumps(score)}", flush=True)
    return True


def train_flags(config: TrainConfig) -> list[str]:
    """The `dipper train` flags that train this cell: each field that differs from the dataclass's
    default or from its task's (``task_defaults``; a field equal to both is the same whichever
    group `dipper train` fills in)."""
    from trainer.config import task_defaults

    default, task, flags = TrainConfig().to_dict(), task_defaults(config.env, config.algo).to_dict(), []

    def walk(mine: dict, theirs: dict, tasks: dict, prefix: str) -> None:
        for name, value in mine.items():
            if isinstance(value, dict):
                walk(value, theirs[name], tasks[name], f"{prefix}{name}.")
            elif value != theirs[name] or value != tasks[name] or name in ("env", "algo", "seed", "steps", "run_dir"):
                flags.extend([field_flag(prefix + name), str(value)])

    walk(config.to_dict(), default, task, "")
    return flags


# -- the sweep -------------------------------------------------------------------------------------
def start_ray(address: str | None, tries: int = 3) -> None:
    """Join the Ray cluster at ``address``, or start Ray on this machine's cores (retried: on a loaded
    machine its raylet can miss Ray's 30 s start-up limit while its Python agents start)."""
    import logging

    import ray

    os.environ.setdefault("RAY_agent_register_timeout_ms", "600000")  # the raylet's wait for its agents
    for attempt in range(tries):
        try:
            if address:
                ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
            else:  # a small object store: a cell returns a flag, nothing bigger
                ray.init(include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING,
                         object_store_memory=100 * 2**20)
            return
        except Exception as exc:  # noqa: BLE001 (Ray raises plain Exception for a slow start)
            ray.shutdown()
            if attempt + 1 == tries:
                reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                raise ConfigError(f"cannot {'join Ray at ' + address if address else 'start Ray here'} ({reason}); "
                                  + ("check --address (e.g. ray://head:10001 or head:6379), or leave it out to run "
                                     "here" if address else "rerun when the machine is less loaded")) from None


def status_steps(run_dir: Path) -> int:
    from trainer.status import STATUS_FILE

    with contextlib.suppress(OSError, json.JSONDecodeError, KeyError):
        return int(json.loads((run_dir / STATUS_FILE).read_text())["env_steps"])
    return 0


def run_sweep(request: SweepRequest) -> dict:
    """Run every unfinished cell as a Ray task (``cpus_per_run`` CPUs each) under one progress display,
    then write ``results.csv``; returns the counts. ``ConfigError`` before anything is written."""
    import ray
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    cells = plan(request)
    todo = [(cell, config) for cell, config in cells if not is_finished(request.out / cell.name, request)]
    started_ray = False
    if todo and not ray.is_initialized():
        start_ray(request.address)
        started_ray = True
    request.out.mkdir(parents=True, exist_ok=True)
    (request.out / MANIFEST).write_text(json.dumps({
        "envs": request.envs, "algos": request.algos, "seeds": request.seeds, "steps": request.steps,
        "minutes": request.minutes, "grid": dict(request.grid), "extra": request.extra,
        "cells": [cell.name for cell, _ in cells], **request.score_request()}, indent=2) + "\n")

    failed: dict[str, str] = {}
    launched = time.time()
    run = ray.remote(train_cell).options(num_cpus=request.cpus_per_run, max_retries=0) if todo else None
    pending = {run.remote(config.to_dict(), request.score_request()): cell for cell, config in todo}
    columns = [TextColumn("{task.description}"), BarColumn(),
               TextColumn("{task.completed:,.0f}/{task.total:,.0f}"), TextColumn("{task.fields[status]}"),
               TimeElapsedColumn()]
    with Progress(*columns, console=Console(stderr=True), transient=False) as progress:
        overall = progress.add_task("cells", total=len(cells), completed=len(cells) - len(todo), status="")
        rows: dict[str, int] = {}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=len(pending), timeout=1.0)
            for ref in done:
                cell = pending.pop(ref)
                try:
                    finished = ray.get(ref)
                except ray.exceptions.RayError as exc:  # the worker died (killed, out of memory)
                    finished = False
                    (request.out / cell.name).mkdir(exist_ok=True)
                    with (request.out / cell.name / LOG).open("a") as log:
                        log.write(f"the cell's Ray worker died: {type(exc).__name__}: {str(exc).splitlines()[0]}\n")
                if not finished:
                    failed[cell.name] = last_line(request.out / cell.name / LOG)
                if cell.name in rows:
                    progress.remove_task(rows.pop(cell.name))
            for cell in pending.values():
                log = request.out / cell.name / LOG
                running = log.exists() and log.stat().st_mtime >= launched - 1
                if running and cell.name not in rows:
                    rows[cell.name] = progress.add_task(f"  {cell.name}", total=request.steps, status="env steps")
                if cell.name in rows:
                    progress.update(rows[cell.name], completed=status_steps(request.out / cell.name))
            progress.update(overall, completed=len(cells) - len(pending) - len(failed),
                            status=f"running {len(rows)}  queued {len(pending) - len(rows)}  failed {len(failed)}")
    if started_ray:
        ray.shutdown()
    for name, line in failed.items():
        print(f"dipper sweep: cell {name} failed: {line} (log: {request.out / name / LOG})", file=sys.stderr)
    results = write_results(request.out, [cell for cell, _ in cells], request)
    return {"out": str(request.out), "cells": len(cells), "trained": len(todo) - len(failed),
            "skipped": len(cells) - len(todo), "failed": len(failed), "results": len(results)}


def write_results(out: Path, cells: list[Cell], request: SweepRequest) -> list[dict]:
    """``DIR/results.csv``: one row per finished cell, from its ``score.json``."""
    rows = []
    for cell in cells:
        score = read_score(out / cell.name)
        if score is None or score.get("request") != request.score_request():
            continue
        rows.append({"env": cell.env, "algo": cell.algo, "seed": cell.seed, "grid": cell.grid_label,
                     "overrides": shlex.join(cell.overrides), "run_dir": cell.name, "env_steps": score["env_steps"],
                     "labels": score["labels"], "success_rate": score["success_rate"],
                     "subgoal_distance": score["subgoal_distance"], "wall_time_s": round(score["wall_time_s"], 3),
                     "eval_episodes": score["episodes"], "eval_seed": score["seed"]})
    with (out / RESULTS).open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=RESULT_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    return rows
