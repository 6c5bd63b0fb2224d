"""How much a scripted label on a twin pair says about its subgoals, and how much about the noise.

For each run folder's last checkpoint, from ``--resets`` held-out resets (evaluation seeds, which
training never used): the twin's two rollouts, made exactly as training makes them
(``Trainer.twin_rollout``: subgoals drawn from π_U, one primitive-noise stream for both with
``--twin-noise common``), give the segment pairs training would send, labelled by the run's
scripted teacher. Then the same reset is replayed twice more, each rollout's subgoals held fixed
(chased in order, open loop) under another primitive-noise stream (the same for both), and
labelled again. Per run, over the strict first labels:

- ``retest_agreement``: the share the replay labels the same way (1: the label is a property of
  the two subgoal sequences; 0.5: of the noise they met);
- ``retest_strict``: the share the replay still calls strict;
- ``subgoal_effect`` and ``noise_effect``: the median |progress A − progress B| within a rollout
  pair and the median |progress of A − progress of A replayed| (the teacher's measure, metres).

A label that the same subgoals do not repeat under other noise cannot teach π_U which subgoal is
better, whatever DPO does with it.

    python benchmarks/label_retest.py benchmarks/results/r20p/pick_and_place__dipper__0 ... --resets 100
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from trainer.train import EVAL_SEED_BASE, Episode, Trainer, load_run

REPLAY_NOISE_OFFSET = 7_919
"""The replay's noise seed is the twin's plus this (``--noise-offset``; 0 replays the twin's own noise,
which must give back the first labels: the check that the replay is the rollout)."""


def replay(trainer: Trainer, obs: dict, episode: Episode, noise_seed: int) -> Episode:
    """``episode`` again from ``obs`` (the same reset), its subgoals chased in order under
    ``noise_seed``'s primitive noise: the states, actions and achieved goals that gives."""
    states, achieved, actions, physics = [episode.state[0]], [obs["achieved_goal"]], [], [episode.replay_states[0]]
    with trainer.lower.acting_noise(noise_seed):
        for subgoal in episode.subgoals:
            obs, _, trace = trainer.chase(trainer.env, obs, subgoal, explore=True)
            for state, reached, action, replay_state in trace:
                states.append(state)
                achieved.append(reached)
                actions.append(action)
                physics.append(replay_state)
    return dataclasses.replace(episode, state=np.asarray(states, np.float32), achieved=np.asarray(achieved, np.float32),
                               action=np.asarray(actions, np.float32), replay_states=np.asarray(physics, np.float32))


def step_rewards(trainer: Trainer, episode: Episode) -> list[np.ndarray]:
    """The teacher's per-step progress of each of ``episode``'s segments (as ``cut_segments`` cuts them)."""
    return [s.step_rewards for s in trainer.cut_segments(episode)]


def retest(trainer: Trainer, resets: int, noise_offset: int = REPLAY_NOISE_OFFSET) -> dict[str, float]:
    first_labels, again_labels, subgoal_effect, noise_effect = [], [], [], []
    for i in range(resets):
        trainer.twin_seed = EVAL_SEED_BASE + i
        trainer.twin_grasped = trainer.draw_grasped()
        twins, starts = [], []
        for _ in range(2):
            starts.append(trainer.reset_env())
            twins.append(trainer.twin_rollout(starts[-1]))
        seed = trainer.twin_seed + noise_offset
        first = [step_rewards(trainer, twin) for twin in twins]
        again = []
        for twin in twins:
            obs = trainer.reset_env()  # the same reset (twin_seed is still set)
            again.append(step_rewards(trainer, replay(trainer, obs, twin, seed)))
        measure = trainer.teacher.weighted_return
        for a, b, a2, b2 in zip(first[0], first[1], again[0], again[1]):
            first_labels.append(trainer.teacher.label(a, b))
            again_labels.append(trainer.teacher.label(a2, b2))
            subgoal_effect.append(abs(measure(a) - measure(b)))
            noise_effect.extend([abs(measure(a) - measure(a2)), abs(measure(b) - measure(b2))])
    trainer.twin_seed = None
    first_labels, again_labels = np.asarray(first_labels), np.asarray(again_labels)
    strict = np.isin(first_labels, ("left", "right"))
    return {
        "segment_pairs": int(len(first_labels)),
        "first_strict": float(strict.mean()),
        "retest_agreement": float(np.mean(again_labels[strict] == first_labels[strict])) if strict.any() else float("nan"),
        "retest_strict": float(np.mean(np.isin(again_labels[strict], ("left", "right")))) if strict.any() else float("nan"),
        "subgoal_effect": float(np.median(subgoal_effect)),
        "noise_effect": float(np.median(noise_effect)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dirs", nargs="+", type=Path)
    parser.add_argument("--resets", type=int, default=100, help="held-out resets per run (two rollouts and two replays each)")
    parser.add_argument("--noise-offset", type=int, default=REPLAY_NOISE_OFFSET,
                        help="the replay's primitive-noise seed is the twin's plus this (0: the twin's own noise, a check)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for folder in args.run_dirs:
        trainer = load_run(folder)
        if trainer.config.pairing != "same-start":
            parser.error(f"{folder}: --pairing {trainer.config.pairing}; this script replays same-start twins only")
        torch.manual_seed(0)
        print(json.dumps({"run": folder.name, **retest(trainer, args.resets, args.noise_offset)}))
        trainer.store.close()


if __name__ == "__main__":
    main()
