"""Peak memory of a DIPPER maze run at the default configuration, with the replay buffer full.

A training run only fills A.2.1's 1e7-transition buffer after ~44k episodes, far beyond a
benchmark's budget, so this script builds the trainer at its defaults, writes synthetic episodes
into every slot of the lower level's buffer, trains a few episodes (SAC at its default sizes and
the DPO update), writes a checkpoint (which holds the buffer), and reports the process's peak
resident memory after each stage.

    python benchmarks/memory.py            # prints one JSON line
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from db import Store
from trainer.config import TrainConfig
from trainer.train import Trainer


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # Linux reports KiB


def main() -> None:
    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args()
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as run_dir:
        config = TrainConfig(run_dir=run_dir)
        trainer = Trainer(config, Store.for_run(run_dir))
        after_init = peak_rss_gb()
        episode = trainer.run_episode(trainer.env, trainer.env.reset(seed=0)[0], explore=True)
        buffer = trainer.lower_buffer
        subgoals = np.repeat(episode.subgoals, trainer.k, axis=0)
        for _ in range(buffer.n_episodes):  # every slot written, so every page is resident
            buffer.store_episode(episode.context, episode.state, episode.achieved, subgoals, episode.action)
        after_fill = peak_rss_gb()
        for _ in range(3):
            trainer.train_episode()
        after_training = peak_rss_gb()
        trainer.save(Path(run_dir))  # the checkpoint holds the whole buffer
        print(json.dumps({
            "buffer_episodes": buffer.n_episodes,
            "buffer_transitions": buffer.n_episodes * buffer.horizon,
            "lower_hidden": config.lower.hidden, "lower_layers": config.lower.layers,
            "batch_size": config.lower.batch_size,
            "peak_rss_gb_after_init": round(after_init, 3),
            "peak_rss_gb_buffer_full": round(after_fill, 3),
            "peak_rss_gb_after_training": round(after_training, 3),
            "peak_rss_gb_after_checkpoint": round(peak_rss_gb(), 3),
            "seconds": round(time.perf_counter() - started, 1),
        }))


if __name__ == "__main__":
    main()
