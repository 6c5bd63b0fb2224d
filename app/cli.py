"""The ``dipper`` command: train, eval, and the web-app commands as they land."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import tyro

from trainer.config import ConfigError, TrainConfig

EXIT_USAGE = 2


def train(config: Annotated[TrainConfig, tyro.conf.arg(name="")]) -> None:
    """Train the hierarchy on a task with a scripted teacher; resumes from --run-dir's checkpoint."""
    from trainer.train import train as run_training

    trainer = run_training(config)
    row = trainer.metrics_row(0.0, 0)
    print(json.dumps({"run_dir": config.run_dir, "env_steps": trainer.env_steps, "labels": row["labels"],
                      "train_success_rate": row["train_success_rate"]}))


def eval(run_dir: str, episodes: int = 20, seed: int = 0) -> None:  # noqa: A001 (the subcommand's name)
    """Evaluate a run's checkpoint on held-out maze seeds; prints one JSON line.

    Args:
        run_dir: run folder written by `dipper train`.
        episodes: evaluation episodes.
        seed: seed of the held-out evaluation mazes.
    """
    from db import Store
    from trainer.train import CHECKPOINT, CONFIG, Trainer, load_checkpoint

    folder = Path(run_dir)
    if not (folder / CONFIG).exists() or not (folder / CHECKPOINT).exists():
        raise ConfigError(f"{folder} has no {CONFIG} and {CHECKPOINT}; run `dipper train --run-dir {folder}` first")
    if episodes <= 0:
        raise ConfigError(f"--episodes must be > 0; got {episodes}")
    state = load_checkpoint(folder / CHECKPOINT)
    config = TrainConfig.from_dict(state["config"])
    config.run_dir = str(folder)
    trainer = Trainer(config, Store.for_run(folder))
    trainer.load_state_dict(state)
    result = trainer.evaluate(episodes, seed)
    print(json.dumps({"env": config.env, "algo": config.algo, "env_steps": trainer.env_steps,
                      "labels": trainer.store.counts()["labels"], "seed": seed, **result}))


def _not_built(name: str, issue: str):
    def command() -> None:
        raise ConfigError(f"`dipper {name}` is not built yet ({issue}); use `dipper train` and `dipper eval` for now")

    command.__doc__ = f"Not built yet: {issue}."
    return command


def main(argv: list[str] | None = None) -> None:
    commands = {
        "train": train,
        "eval": eval,
        "serve": _not_built("serve", "the labelling web app, issue 3"),
        "label": _not_built("label", "the HTTP scripted labeller, issue 3"),
        "export": _not_built("export", "label export, issue 3"),
    }
    try:
        tyro.extras.subcommand_cli_from_dict(commands, args=argv, prog="dipper")
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE) from None


if __name__ == "__main__":
    main()
