"""`dipper train` and `dipper eval` through the real console script, as a user runs them."""

import csv
import hashlib
import json
import sqlite3
from contextlib import closing
from pathlib import Path

import numpy as np
import pytest
from dipper_cli import dipper, small_flags

SMALL = small_flags()


def folder_digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


def metrics(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "metrics.csv").open() as handle:
        return list(csv.DictReader(handle))


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("runs") / "maze"
    result = dipper("train", "--env", "maze", "--algo", "dipper", "--teacher", "scripted", "--steps", "450",
                    "--seed", "3", "--run-dir", str(run_dir), *SMALL)
    assert result.returncode == 0, result.stderr
    return run_dir


def test_train_writes_metrics_checkpoint_and_labels(trained_run):
    rows = metrics(trained_run)
    assert [int(r["env_steps"]) for r in rows] == [225, 450]
    assert (trained_run / "checkpoint.pt").stat().st_size > 0
    assert int(rows[-1]["dpo_updates"]) > 0 and int(rows[-1]["sac_updates"]) == 20
    with closing(sqlite3.connect(trained_run / "dipper.db")) as db:
        # same-start pairing: the two episodes are one reset rolled out twice, 5 segments of 3 steps each
        assert db.execute("SELECT COUNT(*) FROM pairs").fetchone()[0] == 5
        labels = db.execute("SELECT annotator, preference FROM labels").fetchall()
    assert len(labels) == 5 and {a for a, _ in labels} == {"scripted-teacher"}
    assert int(rows[-1]["labels"]) == 5
    assert rows[-1]["eval_success_rate"] not in ("", "nan")  # the final evaluation
    assert (trained_run / "tb").is_dir() and any((trained_run / "tb").iterdir())  # TensorBoard events


def test_minutes_stops_on_time_with_a_checkpoint_and_a_final_evaluation(tmp_path):
    run_dir = tmp_path / "timed"
    result = dipper("train", "--env", "maze", "--steps", "10000000", "--minutes", "0.1", "--run-dir", str(run_dir),
                    *SMALL)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert 0 < report["env_steps"] < 10_000_000
    rows = metrics(run_dir)
    assert float(rows[-1]["wall_time_s"]) < 6 + 30  # 6 s of budget, one episode and the evaluation past it
    assert int(rows[-1]["env_steps"]) == report["env_steps"] and rows[-1]["eval_success_rate"] not in ("", "nan")
    import torch

    assert torch.load(run_dir / "checkpoint.pt", weights_only=False)["counters"]["env_steps"] == report["env_steps"]


def test_eval_prints_one_json_line(trained_run):
    result = dipper("eval", "--run-dir", str(trained_run), "--episodes", "2", "--seed", "1")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1
    report = json.loads(lines[0])
    assert 0.0 <= report["success_rate"] <= 1.0
    assert 0.0 < report["subgoal_distance"] < 1.0  # metres on a 0.6 m maze
    assert report["env_steps"] == 450 and report["episodes"] == 2


def test_eval_with_the_goal_as_every_subgoal_runs_the_primitive_alone(tmp_path):
    """`dipper eval --subgoals goal`: every subgoal is the task's goal (clipped to the box), so the report
    is the trained primitive's alone; a wrong value is refused in one line and the run is untouched.
    (On a HIER run: its SAC higher level's subgoals are not the goal, as a goal-anchored π_U's can be.)"""
    from trainer.train import EVAL_SEED_BASE, load_run

    run_dir = tmp_path / "hier"
    assert dipper("train", "--env", "maze", "--algo", "hier", "--steps", "225", "--run-dir", str(run_dir),
                  *SMALL).returncode == 0
    result = dipper("eval", "--run-dir", str(run_dir), "--episodes", "2", "--seed", "1", "--subgoals", "goal")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["subgoals"] == "goal" and report["episodes"] == 2 and 0.0 <= report["success_rate"] <= 1.0
    trainer = load_run(run_dir)
    env = trainer.task.make()
    obs, _ = env.reset(seed=EVAL_SEED_BASE + 10_000)
    goal = np.clip(obs["desired_goal"], trainer.subgoal_low, trainer.subgoal_high)
    policy = trainer.run_episode(env, obs, explore=False).subgoals
    trainer.subgoals_are_goal = True
    obs, _ = env.reset(seed=EVAL_SEED_BASE + 10_000)
    chased = trainer.run_episode(env, obs, explore=False).subgoals
    trainer.store.close()
    np.testing.assert_allclose(chased, np.broadcast_to(goal, chased.shape))
    assert not np.allclose(policy, chased)  # the higher level's own subgoals are not the goal
    before = (run_dir / "checkpoint.pt").read_bytes()
    bad = dipper("eval", "--run-dir", str(run_dir), "--subgoals", "oracle")
    assert bad.returncode == 2 and "unknown --subgoals 'oracle'; use one of: policy, goal" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and (run_dir / "checkpoint.pt").read_bytes() == before


def test_rerun_resumes_from_the_checkpoint(trained_run):
    result = dipper("train", "--env", "maze", "--algo", "dipper", "--teacher", "scripted", "--steps", "675",
                    "--seed", "3", "--run-dir", str(trained_run), *SMALL)
    assert result.returncode == 0, result.stderr
    rows = metrics(trained_run)
    assert [int(r["env_steps"]) for r in rows] == [225, 450, 675]  # continued, not restarted
    assert int(rows[-1]["sac_updates"]) == 30
    with closing(sqlite3.connect(trained_run / "dipper.db")) as db:
        # the third episode is the first rollout of a new twin: its pair comes with the fourth
        assert db.execute("SELECT COUNT(*) FROM labels").fetchone()[0] == 5


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env", "moon"], "unknown env 'moon'"),
        (["--algo", "ppo"], "unknown algo 'ppo'"),
        (["--pairing", "pairs"], "unknown pairing 'pairs'; use --pairing with one of: same-start, random"),
        (["--holdout-share", "1"], "--holdout-share must be in [0, 1)"),
        (["--algo", "dpo-flat", "--pairing", "branch", "--segment-length", "1"], "--algo dpo-flat has no subgoals to branch on"),
        (["--hac-test-share", "1.5"], "--hac-test-share must be in [0, 1]"),
        (["--steps", "-5"], "--steps must be >= 0"),
        (["--seed", "3", "--alpha", "0.7"], "made by another config"),
    ],
)
def test_bad_input_exits_2_and_changes_nothing(trained_run, args, message):
    before = folder_digest(trained_run)
    result = dipper("train", "--run-dir", str(trained_run), *SMALL, *args)
    assert result.returncode == 2
    assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert folder_digest(trained_run) == before


def test_unreadable_checkpoint_is_reported_and_kept(tmp_path):
    run_dir = tmp_path / "broken"
    run_dir.mkdir()
    (run_dir / "checkpoint.pt").write_bytes(b"not a checkpoint")
    result = dipper("train", "--run-dir", str(run_dir), "--steps", "10", *SMALL)
    assert result.returncode == 2
    assert "unreadable" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert (run_dir / "checkpoint.pt").read_bytes() == b"not a checkpoint"
    assert sorted(p.name for p in run_dir.iterdir()) == ["checkpoint.pt"]
    missing = dipper("eval", "--run-dir", str(tmp_path / "nothing"))
    assert missing.returncode == 2 and "dipper train" in missing.stderr


def test_serve_refuses_an_unreadable_checkpoint_before_it_writes_anything(tmp_path, trained_run):
    """`dipper serve` checks the checkpoint as a file (no torch before its trainer starts): a foreign
    file and a truncated checkpoint are refused with exit 2, a whole one passes the check."""
    from trainer.config import ConfigError, check_checkpoint_file

    whole = (trained_run / "checkpoint.pt").read_bytes()
    check_checkpoint_file(trained_run / "checkpoint.pt")
    for name, content in (("foreign", b"not a checkpoint"), ("truncated", whole[: len(whole) // 2])):
        run_dir = tmp_path / name
        run_dir.mkdir()
        (run_dir / "checkpoint.pt").write_bytes(content)
        with pytest.raises(ConfigError, match="unreadable"):
            check_checkpoint_file(run_dir / "checkpoint.pt")
        result = dipper("serve", "--run-dir", str(run_dir), "--port", "0")
        assert result.returncode == 2 and "unreadable" in result.stderr
        assert sorted(p.name for p in run_dir.iterdir()) == ["checkpoint.pt"]  # nothing written beside it


def test_serve_refuses_a_busy_port_and_a_foreign_run_folder(trained_run, tmp_path):
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        result = dipper("serve", "--run-dir", str(tmp_path / "fresh"), "--port", str(port))
    assert result.returncode == 2 and "pick another with --port" in result.stderr
    before = folder_digest(trained_run)
    result = dipper("serve", "--run-dir", str(trained_run), "--port", "0")
    assert result.returncode == 2 and "made by another config" in result.stderr
    assert folder_digest(trained_run) == before



@pytest.mark.parametrize(("auth", "env_auth", "host", "mode"), [
    (None, "", "127.0.0.1", "none"), (None, "", "localhost", "none"), (None, "", "::1", "none"),
    (None, "", "0.0.0.0", "tokens"), (None, "", "192.168.1.20", "tokens"), (None, "", "labels.example.org", "tokens"),
    ("tokens", "", "127.0.0.1", "tokens"), (None, "tokens", "127.0.0.1", "tokens"), ("none", "tokens", "127.0.0.1", "none"),
    ("none", "", "0.0.0.0", None), (None, "none", "10.0.0.5", None),
])
def test_serve_checks_annotator_tokens_off_loopback(auth, env_auth, host, mode):
    from app.cli import _auth_mode
    from trainer.config import ConfigError

    if mode is None:
        with pytest.raises(ConfigError, match="drop --auth none"):
            _auth_mode(auth, env_auth, host)
    else:
        assert _auth_mode(auth, env_auth, host) == mode


def test_serve_off_loopback_without_annotator_tokens_exits_2(tmp_path):
    result = dipper("serve", "--run-dir", str(tmp_path / "open"), "--host", "0.0.0.0", "--port", "0", "--auth", "none")
    assert result.returncode == 2 and "--auth none would take labels under any name" in result.stderr
    assert "dipper annotators add" in result.stderr


HOLD_LOCK = """
import sys, time
from trainer.run_lock import hold_run_dir
with hold_run_dir(sys.argv[1], "dipper serve"):
    print("held", flush=True)
    time.sleep(600)
"""


def test_a_run_folder_has_one_owner(trained_run, tmp_path):
    """While another process holds a run folder (as `dipper serve` does), `dipper train` and `dipper
    serve` on it exit 2 naming that process, and change nothing; once the holder is killed
    (kill -9: the kernel drops its lock), the folder can be trained again."""
    import signal
    import subprocess
    import sys

    from dipper_cli import ROOT

    def hold(folder: Path) -> subprocess.Popen:
        holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(folder)], cwd=ROOT, stdout=subprocess.PIPE,
                                  text=True)
        assert holder.stdout.readline().strip() == "held"
        return holder

    holder = hold(trained_run)
    try:
        before = folder_digest(trained_run)
        same = ["--env", "maze", "--algo", "dipper", "--teacher", "scripted", "--steps", "900", "--seed", "3", *SMALL]
        for command in (["train", *same], ["serve", "--port", "0", *same]):
            result = dipper(*command, "--run-dir", str(trained_run))
            assert result.returncode == 2, result.stderr
            assert f"in use by `dipper serve` (pid {holder.pid}" in result.stderr
            assert len(result.stderr.strip().splitlines()) == 1
        assert folder_digest(trained_run) == before
    finally:
        holder.kill()
        holder.wait()
    fresh = tmp_path / "fresh"
    holder = hold(fresh)
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    result = dipper("train", "--env", "maze", "--steps", "225", "--run-dir", str(fresh), *SMALL)
    assert result.returncode == 0, result.stderr
    assert '"command": "dipper train"' in (fresh / "owner.lock").read_text()


def test_serve_refuses_a_negative_undo_window(tmp_path):
    result = dipper("serve", "--run-dir", str(tmp_path / "fresh"), "--port", "0", "--undo-seconds", "-1")
    assert result.returncode == 2
    assert "--undo-seconds" in result.stderr and "got -1" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize("algo", ["flat", "dipper-random", "dpo-flat", "hac", "dac", "raps"])
def test_cheap_baselines_train_and_eval_through_the_cli(algo, tmp_path):
    """`dipper train --algo flat|dipper-random|dpo-flat` then `dipper eval`: flat stores no pair or
    label and takes no DPO step (held-out accuracy NaN); dipper-random learns from its labels like
    DIPPER; dpo-flat learns from its labels and takes no SAC step (it has no primitive), and its
    stored segments carry the primitive actions its policy chose; hac's pairs are labelled (the
    same pair flow as HIER's) but it takes no DPO step, and its penalties are in the replay file;
    dac, like flat, forms no pairs, and its discriminator is in the checkpoint; raps, like hac, takes
    no DPO step, and no SAC step at the lower level (its primitives are hand-written)."""
    from dipper_cli import train_then_eval

    run_dir = tmp_path / algo
    report = train_then_eval("maze", algo, 450, run_dir, SMALL, episodes=1)
    assert report["algo"] == algo and report["env_steps"] == 450 and 0.0 <= report["success_rate"] <= 1.0
    row = metrics(run_dir)[-1]
    assert int(row["sac_updates"]) == (0 if algo in ("dpo-flat", "raps") else 20) and row["eval_success_rate"] not in ("", "nan")
    with closing(sqlite3.connect(run_dir / "dipper.db")) as db:
        pairs = db.execute("SELECT COUNT(*) FROM pairs").fetchone()[0]
    if algo == "dpo-flat":
        from db import Store

        store = Store.for_run(run_dir)
        segment = store.segment(1)
        store.close()
        assert segment.actions.shape[:2] == (segment.num_steps, 15) and np.abs(segment.actions).max() <= 1
    if algo in ("flat", "dac"):
        assert pairs == 0 and int(row["labels"]) == 0 and int(row["dpo_updates"]) == 0
        assert row["held_out_accuracy"] == "nan"
    else:
        assert pairs == 5 and int(row["labels"]) == 5 and (int(row["dpo_updates"]) > 0) == (algo not in ("hac", "raps"))
    if algo == "dac":
        import torch

        assert "discriminator" in torch.load(run_dir / "checkpoint.pt", weights_only=False)
    if algo == "hac":
        with np.load(run_dir / "replay.npz") as replay:
            assert replay["penalties.obs"].shape[0] > 0 and replay["higher.action"].shape[0] == 2


RECIPE = {"higher_arch": "plan", "pairing": "branch", "branch_against": "mode", "branch_near": 3, "branch_candidates": 2,
          "branches_per_episode": 1, "higher_plan_reach": 3, "higher_init_log_std": -3.0, "higher_updates": 8,
          "query_ratio": 3, "query_selection": "uncertain"}
PLAIN = {"higher_arch": "mlp", "pairing": "same-start", "branch_against": "draw", "branch_near": 0, "branch_candidates": 1,
         "branches_per_episode": 3, "higher_plan_reach": 0, "higher_init_log_std": -1.0, "higher_updates": 2,
         "query_ratio": 1, "query_selection": "uniform"}
BRANCH_KEYS = ("pairing", "branch_against", "branch_near", "branch_candidates", "branches_per_episode", "query_ratio",
               "query_selection")


@pytest.mark.parametrize(("env", "algo", "given", "expected"), [
    ("maze", "dipper-feasible", {}, RECIPE),
    ("maze", "dipper-no-v", {}, RECIPE),
    ("maze", "hier", {}, PLAIN),  # HIER's π_U is SAC's: the plan π_U and branch pairs are DIPPER's
    ("maze", "dipper-reparam", {}, RECIPE),  # the maze's default algo (before round 39: the MLP π_U)
    ("maze", None, {}, {**RECIPE, "algo": "dipper-reparam"}),  # --algo not given: the task's
    ("maze", "dipper-reparam", {"higher_arch": "mlp"}, PLAIN),
    ("push", None, {}, {**PLAIN, "algo": "dipper-feasible"}),
    ("maze", "dpo-flat", {}, PLAIN),  # it proposes no subgoals
    ("push", "dipper-feasible", {}, {**PLAIN, "grasped_start": 0.0}),
    # pick-and-place: half the training resets start with the block held, for every algo (HER's setting)
    ("pick_and_place", "dipper-feasible", {}, {**PLAIN, "grasped_start": 0.5}),
    ("pick_and_place", "hier", {}, {**PLAIN, "grasped_start": 0.5}),
    ("pick_and_place", "raps", {"higher_arch": "mlp"}, {"grasped_start": 0.5}),
    # the kitchen: more SAC updates and grasped starts for every algo, a narrow π_U start for DIPPER's
    ("kitchen", "dipper-feasible", {}, {**PLAIN, "n_batches": 90, "grasped_start": 0.5, "higher_init_log_std": -3.0}),
    ("kitchen", "dipper-no-v", {}, {"n_batches": 90, "grasped_start": 0.5, "higher_init_log_std": -3.0}),
    ("kitchen", "hier", {}, {**PLAIN, "n_batches": 90, "grasped_start": 0.5}),
    ("kitchen", "dpo-flat", {}, {"n_batches": 90, "higher_init_log_std": -1.0}),
    ("push", "hier", {}, {"n_batches": 20, "higher_init_log_std": -1.0}),
    ("maze", "dipper-feasible", {"higher_arch": "mlp"}, PLAIN),
    # an explicit pairing or segment length keeps the plan π_U and leaves the branch settings out
    ("maze", "dipper-feasible", {"pairing": "same-start"},
     {**RECIPE, **{k: PLAIN[k] for k in BRANCH_KEYS}}),
    ("maze", "dipper-feasible", {"segment_length": 3},
     {**RECIPE, **{k: PLAIN[k] for k in BRANCH_KEYS}}),
])
def test_task_defaults_depend_on_the_task_the_algo_and_the_switches_given(env, algo, given, expected):
    from trainer.config import task_defaults

    config = task_defaults(env, algo, given)
    assert {k: getattr(config, k) for k in expected} == expected
    config = config.__class__(**{**config.__dict__, **given})  # the flags as tyro fills them in
    config.validate()  # no default contradicts a flag given


def saved_config_of_a_small_run(env: str, run_dir, flags: list[str]) -> dict:
    """The config.json of `dipper train --env ENV --steps 0 FLAGS` with small networks."""
    result = dipper("train", "--env", env, "--steps", "0", "--run-dir", str(run_dir), "--eval-episodes", "1",
                    "--lower.hidden", "32", "--lower.layers", "1", "--higher-hidden", "32", "--higher-layers", "1",
                    "--torch-threads", "1", *flags)
    assert result.returncode == 0, result.stderr
    return json.loads((run_dir / "config.json").read_text())


@pytest.mark.parametrize(("flags", "expected"), [
    ([], {**RECIPE, "algo": "dipper-reparam"}),
    (["--algo", "dipper-feasible"], {**RECIPE, "algo": "dipper-feasible"}),
    (["--algo", "hier"], PLAIN),
    (["--pairing=same-start"], {**RECIPE, **{k: PLAIN[k] for k in BRANCH_KEYS}, "pairing": "same-start"}),
])
def test_dipper_train_on_the_maze_uses_the_task_defaults(flags, expected, tmp_path):
    saved = saved_config_of_a_small_run("maze", tmp_path / "run", flags)
    assert {k: saved[k] for k in expected} == expected
    shown = dipper("train", "--env", "maze", *flags, "--help")
    assert shown.returncode == 0
    assert f"(default: {expected['pairing']})" in shown.stdout  # --help shows the defaults that apply
    if "algo" in expected:  # the algo's help is long: its default is read across the wrapped lines
        assert f"(default: {expected['algo']})" in " ".join(shown.stdout.replace("│", " ").split())


@pytest.mark.parametrize(("flags", "expected"), [([], 0.5), (["--algo", "hier"], 0.5), (["--grasped-start", "0"], 0.0)])
def test_dipper_train_on_pick_and_place_starts_half_its_resets_grasped_unless_told(flags, expected, tmp_path):
    assert saved_config_of_a_small_run("pick_and_place", tmp_path / "run", flags)["grasped_start"] == expected


def test_dipper_train_on_the_kitchen_uses_its_recipe_unless_told(tmp_path):
    saved = saved_config_of_a_small_run("kitchen", tmp_path / "run", ["--n-batches", "30"])
    assert (saved["n_batches"], saved["grasped_start"], saved["higher_init_log_std"]) == (30, 0.5, -3.0)


def test_the_command_line_picks_the_offscreen_backend_before_anything_imports_mujoco():
    """`dipper serve`'s server process imports mujoco (the 3-D view, the clip worker) after app.cli:
    with MUJOCO_GL unset, importing the command line must already have set it (else MuJoCo picks
    GLFW, clip rendering fails and the process aborts)."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    code = "import os, app.cli; import mujoco; print(os.environ['MUJOCO_GL'])"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120,
                            cwd=Path(__file__).resolve().parent.parent)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "egl"
