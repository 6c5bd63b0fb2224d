"""Running the real `dipper` command from tests, with networks small enough to train in seconds."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def small_flags(buffer_episodes: int = 20, segment_length: int = 3, demo: bool = False) -> list[str]:
    """`dipper train` flags for a tiny run: one 32-unit layer per network, a feedback round, an
    evaluation and a checkpoint every episode or two, 10 SAC steps per episode; ``demo`` adds the
    imitation batch size and takes two SAC steps per episode (the tasks with a demonstration)."""
    flags = [
        "--lower.hidden", "32", "--lower.layers", "1", "--lower.batch-size", "32",
        "--lower.buffer-episodes", str(buffer_episodes),
        "--higher-hidden", "32", "--higher-layers", "1", "--higher-batch-size", "8",
        "--segment-length", str(segment_length), "--feedback-every", "1", "--pairs-per-feedback", "2",
        "--eval-every", "2", "--eval-episodes", "1", "--log-every", "1", "--checkpoint-every", "1", "--torch-threads", "1",
    ]
    flags += ["--lower.demo-batch-size", "16", "--n-batches", "2"] if demo else ["--n-batches", "10"]
    return flags


def dipper(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """`dipper ARGS...` as a user runs it, from the repository root; its output captured."""
    return subprocess.run([sys.executable, "-m", "app.cli", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)


def train_then_eval(env: str, algo: str, steps: int, run_dir: Path, flags: list[str], episodes: int) -> dict:
    """`dipper train` for ``steps`` env steps, then `dipper eval` of the run; the eval's JSON report.

    Asserts that both commands succeed and that training stopped at ``steps``."""
    result = dipper("train", "--env", env, "--algo", algo, "--steps", str(steps), "--run-dir", str(run_dir), *flags)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout.strip().splitlines()[-1])["env_steps"] == steps
    result = dipper("eval", "--run-dir", str(run_dir), "--episodes", str(episodes), "--seed", "1")
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])
