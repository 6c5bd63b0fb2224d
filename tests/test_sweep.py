"""`dipper sweep` on a real local Ray and `dipper plot` on what it wrote, through the CLI's entry point."""

import contextlib
import csv
import hashlib
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest

from app.cli import main

SMALL = ["--lower.hidden", "32", "--lower.layers", "1", "--lower.batch-size", "32", "--higher-hidden", "32",
         "--higher-layers", "1", "--eval-episodes", "2", "--log-every", "1"]
STEPS = 450  # two maze episodes


def sweep_args(out: Path, seeds: str = "0,1") -> list[str]:
    return ["sweep", "--envs", "maze", "--algos", "dipper,hier", "--seeds", seeds, "--steps", str(STEPS),
            "--out", str(out), "--final-eval-episodes", "2", "--", *SMALL]


def episode_steps(config: dict) -> int:
    """Env steps of one of a cell's maze episodes: 225, and with branch pairs (the maze default of a
    label learner) each branch step's candidates' k steps from the saved state."""
    from trainer.tasks import TASKS

    maze = TASKS["maze"]
    branches = config["branches_per_episode"] * config["branch_candidates"] if config["pairing"] == "branch" else 0
    return maze.episode_steps + branches * maze.subgoal_period


def run(args: list[str], capsys) -> tuple[int, str, str]:
    """`dipper ARGS`: its exit status, standard output and standard error."""
    try:
        main(args)
        code = 0
    except SystemExit as exc:
        code = exc.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def results(out: Path) -> list[dict[str, str]]:
    with (out / "results.csv").open() as handle:
        return list(csv.DictReader(handle))


def tree_digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray for the module's sweeps (a sweep uses a Ray already started and leaves it running):
    on a loaded 2-core machine a second start can miss Ray's 30 s raylet limit."""
    import ray

    from trainer.sweep import start_ray

    start_ray(None)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def swept(tmp_path_factory, local_ray) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("sweep") / "maze"
    stdout = io.StringIO()  # capsys is per test; this fixture serves the whole module
    with contextlib.redirect_stdout(stdout):
        main(sweep_args(out))
    return out, json.loads(stdout.getvalue().strip().splitlines()[-1])


def test_sweep_trains_every_cell_into_its_own_run_folder(swept):
    out, report = swept
    assert report == {"out": str(out), "cells": 4, "trained": 4, "skipped": 0, "failed": 0, "results": 4}
    rows = results(out)
    assert sorted((r["env"], r["algo"], int(r["seed"])) for r in rows) == [
        ("maze", "dipper", 0), ("maze", "dipper", 1), ("maze", "hier", 0), ("maze", "hier", 1)]
    folders = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert folders == sorted(r["run_dir"] for r in rows) and len(set(folders)) == 4
    for row in rows:
        # env__algo__seed plus the hash of the flags after --, the same for every cell
        assert re.fullmatch(rf"maze__{row['algo']}__{row['seed']}__[0-9a-f]{{8}}", row["run_dir"])
        assert row["overrides"] == " ".join(SMALL)
        config = json.loads((out / row["run_dir"] / "config.json").read_text())
        assert (config["algo"], config["seed"], config["lower"]["hidden"]) == (row["algo"], int(row["seed"]), 32)
        # the maze's task defaults, as `dipper train --env maze --algo ALGO` fills them in
        assert (config["higher_arch"], config["pairing"]) == (("plan", "branch") if row["algo"] == "dipper" else
                                                              ("mlp", "same-start"))
        episode = episode_steps(config)  # two episodes: 225 steps each, 255 with the branch's
        assert int(row["env_steps"]) == 2 * episode >= STEPS
        assert 0.0 <= float(row["success_rate"]) <= 1.0 and int(row["eval_episodes"]) == 2
        assert 0.0 < float(row["subgoal_distance"]) < 1.0  # metres on a 0.6 m maze
        assert int(row["labels"]) >= 0 and float(row["wall_time_s"]) > 0
        with (out / row["run_dir"] / "metrics.csv").open() as handle:
            assert [int(m["env_steps"]) for m in csv.DictReader(handle)] == [episode, 2 * episode]  # the per-cell curve
    score = json.loads((out / rows[0]["run_dir"] / "score.json").read_text())
    assert score["success_rate"] == float(rows[0]["success_rate"]) and score["seed"] == 77  # held-out eval seed


def test_rerun_skips_finished_cells(swept, capsys):
    out, _ = swept
    before = tree_digest(out)
    code, stdout, _ = run(sweep_args(out), capsys)
    assert code == 0
    assert json.loads(stdout.strip().splitlines()[-1])["skipped"] == 4
    after = tree_digest(out)
    changed = {name for name in before if before[name] != after.get(name)}
    assert changed <= {"sweep.json", "results.csv"}  # no checkpoint, metrics row or label was touched
    assert len(results(out)) == 4


def test_a_failed_cell_is_reported_and_the_others_finish(swept, capsys):
    out, _ = swept
    finished = tree_digest(out)
    rows = results(out)
    broken = out / f"maze__hier__2__{rows[0]['run_dir'].rsplit('__', 1)[1]}"  # a damaged cell of seed 2
    broken.mkdir()
    (broken / "checkpoint.pt").write_bytes(b"not a checkpoint")
    code, stdout, stderr = run(sweep_args(out, seeds="0,1,2"), capsys)
    assert code == 1
    report = json.loads(stdout.strip().splitlines()[-1])
    assert (report["skipped"], report["trained"], report["failed"], report["results"]) == (4, 1, 1, 5)
    assert f"cell {broken.name} failed: error: checkpoint" in stderr and "unreadable" in stderr
    assert (broken / "checkpoint.pt").read_bytes() == b"not a checkpoint"
    new = results(out)
    assert sorted((r["algo"], int(r["seed"])) for r in new) == [
        ("dipper", 0), ("dipper", 1), ("dipper", 2), ("hier", 0), ("hier", 1)]
    seed_2 = next(r for r in new if r["seed"] == "2")
    assert int(seed_2["env_steps"]) == 2 * episode_steps(json.loads((out / seed_2["run_dir"] / "config.json").read_text()))
    now = tree_digest(out)
    assert all(now[name] == digest for name, digest in finished.items() if name not in ("sweep.json", "results.csv"))


def read_summary(out: Path) -> dict[str, dict]:
    table = {}
    for line in (out / "summary.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 10 and cells[0] == "maze":
            low, high = (float(v) for v in cells[4].strip("[]").split(","))
            table[cells[1]] = {"seeds": cells[2], "mean": float(cells[3]), "low": low, "high": high,
                               "iqm": float(cells[5]), "per_seed": [float(v) for v in cells[6].split(",")]}
    return table


def test_plot_writes_figures_and_a_summary_that_matches_results(swept, capsys):
    out, _ = swept
    code, stdout, stderr = run(["plot", str(out)], capsys)
    assert code == 0, stderr
    for name in ("success", "subgoal_distance", "success_vs_labels"):
        assert (out / f"{name}.png").stat().st_size > 0 and "<path" in (out / f"{name}.svg").read_text()
    import matplotlib.image

    image = matplotlib.image.imread(out / "subgoal_distance.png")[..., :3]
    colour = (image.max(axis=2) - image.min(axis=2)) > 0.3  # lines and bands, not the grey axes and text
    assert colour.sum() > 500
    rows = results(out)
    table = read_summary(out)
    assert set(table) == {"dipper", "hier"}
    for method, entry in table.items():
        success = [float(r["success_rate"]) for r in sorted(rows, key=lambda r: int(r["seed"])) if r["algo"] == method]
        assert entry["per_seed"] == pytest.approx([round(s, 2) for s in success])
        assert entry["mean"] == pytest.approx(np.mean(success), abs=5e-4)
        assert entry["low"] - 5e-4 <= entry["mean"] <= entry["high"] + 5e-4
        assert min(success) - 5e-4 <= entry["low"] and entry["high"] <= max(success) + 5e-4
        assert entry["seeds"] == ", ".join(sorted({r["seed"] for r in rows if r["algo"] == method}, key=int))


def test_bootstrap_interval_brackets_the_mean():
    from trainer.report import interval_estimates

    band = interval_estimates(np.array([[0.1, 0.5], [0.3, 0.5], [0.8, 0.5], [0.4, 0.5]]))
    assert band["mean"] == pytest.approx([0.4, 0.5])
    assert band["low"][0] < 0.4 < band["high"][0] and 0.1 <= band["low"][0] and band["high"][0] <= 0.8
    assert band["low"][1] == band["high"][1] == pytest.approx(0.5)  # every seed alike: no spread


@pytest.mark.parametrize(
    "args, message",
    [
        (["--envs", "moon"], "unknown env 'moon' in --envs; use names from: maze"),
        (["--algos", "dipper,ppo"], "unknown algo 'ppo' in --algos"),
        (["--seeds", "0,a"], "--seeds takes integers joined by commas"),
        (["--grid", "lam"], "--grid takes FIELD=V1,V2,..."),
        (["--grid", "lam=0,x"], "--grid lam: 'x' is not a float"),
        (["--grid", "lamda=0,1"], "no such `dipper train` flag"),
        (["--grid", "seed=1,2"], "use --seeds"),
        (["--", "--lower.hiddn", "32"], "the flags after -- are not `dipper train` flags"),
        (["--", "--run-dir", "elsewhere"], "the sweep sets run_dir itself; use --out"),
        (["--grid", "segment-length=3,99"], "--segment-length 99 exceeds"),
    ],
)
def test_bad_input_exits_2_and_changes_nothing(tmp_path, capsys, args, message):
    out = tmp_path / "sweep"
    (out / "maze__dipper__0").mkdir(parents=True)  # what an earlier sweep left
    (out / "maze__dipper__0" / "score.json").write_text('{"success_rate": 0.5}')
    (out / "results.csv").write_text("env,algo\nmaze,dipper\n")
    before = tree_digest(tmp_path)
    base = ["sweep", "--envs", "maze", "--algos", "dipper", "--seeds", "0", "--steps", "10", "--out", str(out)]
    if "--" in args:
        code, _, stderr = run([*base, *args], capsys)
    else:
        flags = dict(zip(base[1::2], base[2::2]))
        flags.update(zip(args[::2], args[1::2]))
        code, _, stderr = run(["sweep", *(part for item in flags.items() for part in item)], capsys)
    assert code == 2
    assert message in stderr and len(stderr.strip().splitlines()) == 1, stderr
    assert tree_digest(tmp_path) == before


def test_an_out_that_is_a_file_and_a_missing_sweep_are_refused(tmp_path, capsys):
    file = tmp_path / "notes.txt"
    file.write_text("mine")
    code, _, stderr = run(["sweep", "--seeds", "0", "--out", str(file)], capsys)
    assert code == 2 and "is a file; give a folder" in stderr
    assert file.read_text() == "mine"
    code, _, stderr = run(["plot", str(tmp_path / "nothing")], capsys)
    assert code == 2 and "pass the --out of a `dipper sweep`" in stderr


def test_grid_makes_a_cell_per_combination_with_its_values(tmp_path):
    from trainer.sweep import SweepRequest, parse_grid, plan

    request = SweepRequest(envs=["maze"], algos=["dipper", "hier"], seeds=[0, 1], steps=1000, minutes=0.0,
                           grid=parse_grid(["lam=0,0.1", "lower.batch-size=16,32,64"]), extra=["--alpha", "0.5"],
                           out=tmp_path / "grid", cpus_per_run=2, eval_episodes=3, eval_seed=77)
    cells = plan(request)
    assert len(cells) == 2 * 3 * 2 * 2 and not request.out.exists()  # planning writes nothing
    assert len({cell.name for cell, _ in cells}) == len(cells)
    for cell, config in cells:
        grid = dict(cell.grid)
        assert (config.lam, config.lower.batch_size) == (float(grid["lam"]), int(grid["lower.batch_size"]))
        assert (config.alpha, config.torch_threads, config.steps) == (0.5, 2, 1000)
        assert config.run_dir == str(request.out / cell.name) and cell.name.startswith(f"maze__{cell.algo}__{cell.seed}__")
        assert cell.overrides == ["--lam", grid["lam"], "--lower.batch-size", grid["lower.batch_size"], "--alpha", "0.5"]
    same_point = {cell.name.rsplit("__", 1)[1] for cell, _ in cells if cell.grid == cells[0][0].grid}
    assert len(same_point) == 1  # the hash is of the overrides alone, not of env, algo or seed


def test_wall_time_adds_up_every_resumed_run(tmp_path):
    from trainer.sweep import training_wall_time

    rows = [(225, 10.0), (450, 20.0), (675, 4.0), (900, 8.0)]  # the third row starts a resumed run at 450
    starts = [0, 0, 450, 450]
    lines = ["env_steps,wall_time_s,env_steps_per_s"]
    lines += [f"{steps},{wall},{(steps - start) / wall}" for (steps, wall), start in zip(rows, starts)]
    (tmp_path / "metrics.csv").write_text("\n".join(lines) + "\n")
    assert training_wall_time(tmp_path) == pytest.approx(20.0 + 8.0)


def test_cells_get_their_tasks_defaults_and_print_the_command_that_trains_them(tmp_path):
    """A sweep cell starts from what `dipper train --env ENV --algo ALGO` fills in (the maze's plan
    π_U and branch pairs for a label learner), flags after -- win, and its logged `dipper train`
    flags rebuild exactly its config."""
    import tyro

    from trainer.config import TrainConfig, task_defaults, task_switches
    from trainer.sweep import SweepRequest, plan, train_flags

    def cells(extra):
        request = SweepRequest(envs=["maze", "push"], algos=["dipper", "hier"], seeds=[0], steps=1000, minutes=0.0,
                               grid=[], extra=extra, out=tmp_path / "s", cpus_per_run=1, eval_episodes=3, eval_seed=77)
        configs = {(cell.env, cell.algo): config for cell, config in plan(request)}
        for config in configs.values():
            flags = train_flags(config)
            rebuilt = tyro.cli(TrainConfig, args=flags, default=task_defaults(config.env, config.algo, task_switches(flags)[1]))
            assert rebuilt.to_dict() == config.to_dict(), flags
        return configs

    def arch_pairing(config):
        return config.higher_arch, config.pairing, config.query_selection

    plain = cells([])
    assert arch_pairing(plain["maze", "dipper"]) == ("plan", "branch", "uncertain")
    assert arch_pairing(plain["maze", "hier"]) == arch_pairing(plain["push", "dipper"]) == ("mlp", "same-start", "uniform")
    assert arch_pairing(cells(["--pairing", "same-start"])["maze", "dipper"]) == ("plan", "same-start", "uniform")
    assert arch_pairing(cells(["--higher-arch=mlp", "--alpha", "0.5"])["maze", "dipper"]) == ("mlp", "same-start", "uniform")


def test_default_algo_is_each_tasks_own_learner_with_its_defaults(tmp_path):
    """`--algos default` (a sweep's default) trains what `dipper train --env ENV` trains without --algo on
    each task (the maze's dipper-reparam with the plan π_U, push's dipper-feasible), a learner named
    twice for a task once, and the cells' configs are the ones `dipper train` fills in for them."""
    from trainer.config import default_algo, task_defaults
    from trainer.sweep import SweepRequest, plan

    def cells(algos):
        request = SweepRequest(envs=["maze", "push"], algos=algos, seeds=[0, 1], steps=1000, minutes=0.0, grid=[],
                               extra=[], out=tmp_path / "s", cpus_per_run=1, eval_episodes=3, eval_seed=77)
        return plan(request)

    planned = cells(["default", "hier"])
    assert [cell.name for cell, _ in planned] == [
        "maze__dipper-reparam__0", "maze__dipper-reparam__1", "maze__hier__0", "maze__hier__1",
        "push__dipper-feasible__0", "push__dipper-feasible__1", "push__hier__0", "push__hier__1"]
    assert (default_algo("maze"), default_algo("push")) == ("dipper-reparam", "dipper-feasible")
    for cell, config in planned:
        expected = task_defaults(cell.env)
        if cell.algo == default_algo(cell.env):
            assert (config.algo, config.higher_arch, config.pairing) == (expected.algo, expected.higher_arch,
                                                                         expected.pairing)
    maze = {cell.algo: config for cell, config in planned if cell.env == "maze"}
    assert maze["dipper-reparam"].higher_arch == "plan" and maze["hier"].higher_arch == "mlp"
    twice = [cell.name for cell, _ in cells(["dipper-reparam", "default"])]
    assert twice == ["maze__dipper-reparam__0", "maze__dipper-reparam__1", "push__dipper-reparam__0",
                     "push__dipper-reparam__1", "push__dipper-feasible__0", "push__dipper-feasible__1"]


def test_learner_collect_merges_records_and_says_which_labels_nothing_learnt_from(tmp_path):
    """benchmarks/learner.py --collect on three committed records (DIPPER, HAC + RAPS, DAC + HIER):
    one table with each cell's score as recorded, and the label counts of the algos that train nothing on
    labels marked as such, while DIPPER's stand as labels used."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    records = root / "benchmarks" / "records"
    done = subprocess.run([sys.executable, "benchmarks/learner.py", "--env", "maze", "--collect",
                           str(records / "maze-r25d"), str(records / "maze-r26a"), str(records / "maze-r27a"), "--out", str(tmp_path)],
                          cwd=root, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    rows = {line.split(" | ")[0].strip("| "): [c.strip() for c in line.strip("|").split("|")]
            for line in (tmp_path / "maze_summary.md").read_text().splitlines()
            if line.startswith("| ") and not line.startswith("| variant") and not line.startswith("| ---")}
    assert set(rows) == {"dipper", "hac", "raps", "dac", "hier"}
    assert rows["dipper"][2] == "0.810" and rows["hac"][2] == "0.120" and rows["raps"][2] == "0.310"
    assert rows["dipper"][6] == "1,000"
    assert rows["hac"][6] == rows["raps"][6] == rows["hier"][6] == "1,000 answered, none used"
    assert rows["dac"][6] == "0"  # no pair of dac's is put to the teacher
    assert (tmp_path / "maze.png").stat().st_size > 10_000


def test_learner_rescore_measures_the_same_checkpoints_again_on_more_held_out_seeds(tmp_path):
    """benchmarks/learner.py --collect --rescore: two cells trained (real `dipper train`, 400 maze env
    steps each) and scored on 2 held-out seeds are scored again on 6 from their checkpoints, each the
    same as `dipper eval` on those seeds gives; the rows say how many seeds; the paired line is the
    difference of the two cells' scores, against the first of --variants when given; a record (no
    checkpoint), --rescore alone or a variant nothing collected has is refused with nothing written."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]

    def learner(*flags: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "benchmarks/learner.py", "--env", "maze", "--no-goal-eval", *flags],
                              cwd=root, capture_output=True, text=True, timeout=600)

    def rows(folder: Path) -> dict[str, dict]:
        with (folder / "maze.csv").open() as handle:
            return {row["variant"]: row for row in csv.DictReader(handle)}

    trained, again = tmp_path / "trained", tmp_path / "again"
    done = learner("--minutes", "2", "--steps", "400", "--seeds", "0", "--variants", "dipper-no-v", "goal-only",
                   "--final-eval-episodes", "2", "--eval-every", "2", "--out", str(trained))
    assert done.returncode == 0, done.stderr
    done = learner("--collect", str(trained), "--rescore", "--final-eval-episodes", "6", "--variants", "dipper-no-v",
                   "--out", str(again))
    assert done.returncode == 0, done.stderr
    before, after = rows(trained), rows(again)
    assert set(after) == {"dipper-no-v", "goal-only"}
    for variant, row in after.items():
        assert row["final_eval_episodes"] == "6" and before[variant]["final_eval_episodes"] == "2"
        assert row["env_steps"] == before[variant]["env_steps"] and float(row["env_steps"]) >= 400
        assert row["goal_success_rate"] == "nan"  # not measured on these 6 seeds: not carried over from the 2
        direct = subprocess.run([sys.executable, "-m", "app.cli", "eval", "--run-dir",
                                 str(trained / f"maze__{variant}__0"), "--episodes", "6", "--seed", "77"],
                                cwd=root, capture_output=True, text=True, timeout=300)
        assert direct.returncode == 0, direct.stderr
        assert float(row["eval_success_rate"]) == json.loads(direct.stdout.strip().splitlines()[-1])["success_rate"]
    summary = (again / "maze_summary.md").read_text()
    assert "last checkpoint on 6 held-out seeds" in summary
    diff = float(after["dipper-no-v"]["eval_success_rate"]) - float(after["goal-only"]["eval_success_rate"])
    assert f"- dipper-no-v − goal-only, paired on seeds 0: **{diff:+.3f}**" in summary
    done = learner("--collect", str(trained), "--variants", "goal-only", "--out", str(tmp_path / "order"))
    assert done.returncode == 0, done.stderr  # the first of --variants is the one the others are paired against
    reverse = float(before["goal-only"]["eval_success_rate"]) - float(before["dipper-no-v"]["eval_success_rate"])
    assert f"- goal-only − dipper-no-v, paired on seeds 0: **{reverse:+.3f}**" in (tmp_path / "order" / "maze_summary.md").read_text()
    refused = learner("--collect", str(trained), "--variants", "hier", "--out", str(tmp_path / "typo"))
    assert refused.returncode != 0 and "not among the collected cells' variants" in refused.stderr
    refused = learner("--collect", str(again), "--out", str(tmp_path / "tables"))  # a --collect's --out: no run folders
    assert refused.returncode != 0 and "metrics.csv does not exist" in refused.stderr

    record = root / "benchmarks" / "records" / "maze-r37a"
    refused = learner("--collect", str(record), "--rescore", "--out", str(tmp_path / "no"))
    assert refused.returncode != 0 and "needs each cell's checkpoint" in refused.stderr
    assert not (tmp_path / "no" / "maze.csv").exists()
    alone = learner("--rescore", "--out", str(tmp_path / "alone"))
    assert alone.returncode == 2 and "pass --collect" in alone.stderr
