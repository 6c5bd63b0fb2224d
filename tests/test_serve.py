"""End to end: `dipper serve` as a subprocess, `dipper label` over real HTTP, labels feed DPO and survive kill -9."""

import datetime as dt
import json
import os
import signal
import socket
import sqlite3
from contextlib import closing
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from trainer.config import TrainConfig
from trainer.status import read_status

ROOT = Path(__file__).resolve().parent.parent
SMALL = [
    "--lower.hidden", "32", "--lower.layers", "1", "--lower.batch-size", "32", "--lower.buffer-episodes", "50",
    "--higher-hidden", "32", "--higher-layers", "1", "--higher-batch-size", "8", "--segment-length", "5",
    "--feedback-every", "1", "--pairs-per-feedback", "3", "--eval-every", "0", "--checkpoint-every", "1",
    "--torch-threads", "1",
]
TOKEN = "test-admin-token"


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def start_serve(run_dir: Path, port: int) -> subprocess.Popen:
    env = {**os.environ, "DIPPER_ADMIN_TOKEN": TOKEN}
    process = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--run-dir", str(run_dir), "--port", str(port),
         "--viser-port", str(free_port()), *SMALL],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        assert process.poll() is None, process.stdout.read()
        try:
            if httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=1).status_code == 200:
                return process
        except httpx.TransportError:
            time.sleep(0.3)
    raise AssertionError("dipper serve did not answer /api/health within 90 s")


def kill_all(process: subprocess.Popen) -> None:
    os.killpg(process.pid, signal.SIGKILL)  # the server and its trainer process, without warning
    process.wait(timeout=10)


def stats(port: int) -> dict:
    return httpx.get(f"http://127.0.0.1:{port}/api/stats", timeout=5).json()


def wait_for(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.5)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.slow
def test_serve_label_train_kill_and_resume(tmp_path):
    run_dir, port = tmp_path / "run", free_port()
    server = start_serve(run_dir, port)
    try:
        assert stats(port)["dpo_updates"] == 0  # no label yet, so no DPO step (higher_update needs preferences)
        labelled = subprocess.run(
            [sys.executable, "-m", "app.cli", "label", "--url", f"http://127.0.0.1:{port}", "--annotator", "bot",
             "--max-labels", "6", "--idle-timeout", "90"],
            cwd=ROOT, capture_output=True, text=True, timeout=180,
        )
        assert labelled.returncode == 0, labelled.stderr
        assert json.loads(labelled.stdout.strip().splitlines()[-1]) == {"annotator": "bot", "labels": 6}
        assert stats(port)["labels"] == 6

        export = httpx.get(f"http://127.0.0.1:{port}/api/labels/export", headers={"Authorization": f"Bearer {TOKEN}"})
        rows = [json.loads(line) for line in export.text.splitlines()]
        assert [r["annotator"] for r in rows] == ["bot"] * 6
        assert all(r["shown_at"] is not None and r["p_left"] in (0.0, 0.5, 1.0) for r in rows)
        # The trainer read every label and took DPO steps on them, and no more than they pay for
        # (--dpo-steps-per-label each). Not "more steps than when the labeller stopped": a fast
        # trainer may already have spent the last label's steps by then.
        newest = max(r["label_id"] for r in rows)
        folded = wait_for(lambda: (s := read_status(run_dir))["last_label_id"] >= newest and s["dpo_updates"] > 0 and s,
                          60, "the trainer to fold every label into DPO")
        assert folded["dpo_updates"] <= TrainConfig().dpo_steps_per_label * 6
        wait_for(lambda: (run_dir / "checkpoint.pt").exists(), 60, "a checkpoint")
    finally:
        kill_all(server)

    with closing(sqlite3.connect(run_dir / "dipper.db")) as db:  # every acknowledged label survived kill -9
        assert db.execute("SELECT COUNT(*) FROM labels WHERE annotator = 'bot'").fetchone()[0] == 6

    restarted_at = time.time()
    server = start_serve(run_dir, port)
    try:
        assert stats(port)["labels"] == 6

        def resumed_status():
            status = json.loads((run_dir / "status.json").read_text())
            written = dt.datetime.fromisoformat(status["updated_at"]).timestamp()
            return status if written >= restarted_at else None

        status = wait_for(resumed_status, 90, "the restarted trainer's first status")
        assert status["env_steps"] > 225  # continued from the checkpoint, not from zero
    finally:
        kill_all(server)


def trainer_children(server: subprocess.Popen) -> list:
    import psutil

    children = []
    for child in psutil.Process(server.pid).children():
        try:
            if child.status() != psutil.STATUS_ZOMBIE and "spawn_main" in " ".join(child.cmdline()):
                children.append(child)
        except (psutil.ZombieProcess, psutil.NoSuchProcess):
            pass  # it died (a killed trainer not yet reaped) between the listing and the question
    return children


@pytest.mark.slow
def test_serve_restarts_a_dead_trainer_and_keeps_storing_labels(tmp_path):
    """kill -9 of the trainer alone: the death is said on stderr, /api/health says degraded, labels
    still get 201, and a new trainer process starts from the checkpoint; health is ok again."""
    run_dir, port = tmp_path / "run", free_port()
    server = start_serve(run_dir, port)
    try:
        (first,) = wait_for(lambda: trainer_children(server), 30, "the trainer process")
        pair = wait_for(lambda: httpx.get(f"http://127.0.0.1:{port}/api/pairs/next", params={"annotator": "a"},
                                          timeout=5).json() if stats(port)["pairs_ready"] else None, 90, "a pair")
        wait_for(lambda: (run_dir / "checkpoint.pt").exists(), 60, "a checkpoint")
        first.kill()
        health = wait_for(lambda: (r := httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=5)).status_code == 503
                          and r.json(), 10, "health to say degraded")
        assert health["status"] == "degraded" and "trainer died" in health["detail"]
        label = httpx.post(f"http://127.0.0.1:{port}/api/labels", timeout=10,
                           json={"pair_id": pair["pair_id"], "annotator": "a", "preference": "left"})
        assert label.status_code == 201  # the web app stores labels while the trainer is down
        (second,) = wait_for(lambda: trainer_children(server), 30, "a new trainer process")
        assert second.pid != first.pid
        wait_for(lambda: httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=5).status_code == 200, 30,
                 "health to be ok again")
    finally:
        kill_all(server)
    output = server.stdout.read()
    assert f"the trainer (pid {first.pid}) died with exit code -9" in output
