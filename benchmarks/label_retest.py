"""How much a scripted label on a pair says about its subgoals, and how much about the noise.

For each run folder's last checkpoint, from ``--resets`` held-out resets (evaluation seeds, which
training never used), the pairs training would send are made as training makes them and labelled
by the run's scripted teacher, then made again with the same subgoals under another
primitive-noise stream (the same for both sides of a pair) and labelled again:

- ``--pairs twin`` (same-start runs): the twin's two rollouts (``Trainer.twin_rollout``: subgoals
  drawn from π_U, one noise stream for both with ``--twin-noise common``) give the segment pairs;
  the same reset is replayed twice more, each rollout's subgoals held fixed (chased in order, open
  loop) under the other stream.
- ``--pairs branch`` (the default for branch runs; on a same-start run it asks what branch pairs
  would have said): an episode branches at ``--branches-per-episode`` higher-level steps as
  training does (``Trainer.branch``: from the saved physics state, the episode's own subgoal and
  the ``--branch-candidates`` others, k steps each, one noise stream for all); every subgoal of a
  branch step is chased again from that saved state under the other stream. (A ``--twin-noise
  mean`` run's chases have no noise: its labels repeat by construction.) Every pair a branch
  step forms is scored, also those ``--query-ratio`` would drop.

Per run, over the strict first labels:

- ``retest_agreement``: the share the replay labels the same way (1: the label is a property of
  the two subgoal sequences; 0.5: of the noise they met);
- ``retest_strict``: the share the replay still calls strict;
- ``subgoal_effect`` and ``noise_effect``: the median |progress A − progress B| within a rollout
  pair and the median |progress of A − progress of A replayed| (the teacher's measure, metres).

A label that the same subgoals do not repeat under other noise cannot teach π_U which subgoal is
better, whatever DPO does with it.

    python benchmarks/label_retest.py benchmarks/results/r20p/pick_and_place__dipper__0 ... --resets 100
    python benchmarks/label_retest.py benchmarks/results/r23b/maze__dipper__2 --resets 100   # branch pairs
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


class Scores:
    """The first and replayed labels of each pair and the two effects, summed up by ``summary``."""

    def __init__(self, trainer: Trainer):
        self.teacher = trainer.teacher
        self.first, self.again, self.subgoal_effect, self.noise_effect = [], [], [], []

    def add(self, a: np.ndarray, b: np.ndarray, a2: np.ndarray, b2: np.ndarray) -> None:
        """A pair's two sides' step rewards as first made (a, b) and replayed (a2, b2)."""
        measure = self.teacher.weighted_return
        self.first.append(self.teacher.label(a, b))
        self.again.append(self.teacher.label(a2, b2))
        self.subgoal_effect.append(abs(measure(a) - measure(b)))
        self.noise_effect.extend([abs(measure(a) - measure(a2)), abs(measure(b) - measure(b2))])

    def summary(self) -> dict[str, float]:
        first, again = np.asarray(self.first), np.asarray(self.again)
        strict = np.isin(first, ("left", "right"))
        return {
            "segment_pairs": int(len(first)),
            "first_strict": float(strict.mean()),
            "retest_agreement": float(np.mean(again[strict] == first[strict])) if strict.any() else float("nan"),
            "retest_strict": float(np.mean(np.isin(again[strict], ("left", "right")))) if strict.any() else float("nan"),
            "subgoal_effect": float(np.median(self.subgoal_effect)),
            "noise_effect": float(np.median(self.noise_effect)),
        }


def retest(trainer: Trainer, resets: int, noise_offset: int = REPLAY_NOISE_OFFSET) -> dict[str, float]:
    """Twin pairs (same-start pairing): see the module's docstring."""
    scores = Scores(trainer)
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
        for a, b, a2, b2 in zip(first[0], first[1], again[0], again[1]):
            scores.add(a, b, a2, b2)
    trainer.twin_seed = None
    return scores.summary()


@dataclasses.dataclass
class BranchStep:
    """What a branch step chased from one saved state: the observation there, the physics state,
    the noise seed all its chases shared, and their subgoals (the episode's own first)."""

    obs: dict
    saved: np.ndarray
    noise_seed: int | None
    subgoals: list[np.ndarray]
    achieved: list[np.ndarray]  # (k + 1, G) each, as training made them


def chase_from(trainer: Trainer, step: BranchStep, subgoal: np.ndarray, noise_seed: int | None) -> np.ndarray:
    """``subgoal`` chased for k steps from ``step``'s saved state under ``noise_seed``, as
    ``Trainer.branch`` chases (and puts the state back): the achieved goals (k + 1, G)."""
    obs = step.obs
    trainer.env.unwrapped.set_replay_state(obs["observation"][trainer.state_dim :], obs["desired_goal"], step.saved)
    return trainer.branch(trainer.env, obs, 0, noise_seed, own=(subgoal, 0.0)).achieved


def branch_episode(trainer: Trainer, obs: dict) -> list[BranchStep]:
    """One training-like episode from ``obs`` that branches as ``Trainer.twin_rollout`` does under
    branch pairing; each branch step's saved state, noise seed, subgoals and achieved goals."""
    steps: dict[int, BranchStep] = {}
    branch = trainer.branch

    def recording(env, obs, step, noise_seed, tried=(), own=None):
        made = branch(env, obs, step, noise_seed, tried=tried, own=own)
        if step not in steps:
            steps[step] = BranchStep(obs={key: value.copy() for key, value in obs.items()}, saved=made.replay_states[0],
                                     noise_seed=noise_seed, subgoals=[], achieved=[])
        steps[step].subgoals.append(made.subgoal)  # with --twin-noise mean the own subgoal comes first, as a branch
        steps[step].achieved.append(made.achieved)
        return made

    chosen = trainer.rng.choice(trainer.higher_steps, size=trainer.config.branches_per_episode, replace=False)
    drawn = set(range(trainer.higher_steps)) - set(chosen.tolist()) if trainer.config.branch_against == "mode" else None
    trainer.branch = recording
    try:
        episode = trainer.run_episode(trainer.env, obs, explore=True, explore_subgoals=drawn, branch_steps=set(chosen.tolist()))
    finally:
        del trainer.branch  # the class's method again
    k = trainer.k
    if trainer.config.twin_noise != "mean":
        for index, step in steps.items():  # the episode's own chase from the same state comes first
            step.subgoals.insert(0, episode.subgoals[index])
            step.achieved.insert(0, episode.achieved[index * k : index * k + k + 1])
    return list(steps.values())


def retest_branches(trainer: Trainer, resets: int, noise_offset: int = REPLAY_NOISE_OFFSET) -> dict[str, float]:
    """Branch pairs: see the module's docstring. The pairs of a step are ``Trainer.collect_pairs``'
    (each branch against the episode's own subgoal, and every two branches)."""
    scores = Scores(trainer)
    for i in range(resets):
        obs = trainer.env.reset(seed=EVAL_SEED_BASE + i)[0]
        if trainer.draw_grasped():
            obs = trainer.env.unwrapped.restart_from(trainer.grasped_state)
        for step in branch_episode(trainer, obs):
            seed = None if step.noise_seed is None else step.noise_seed + noise_offset
            first = [trainer.task.progress(trainer.env, achieved[None]) for achieved in step.achieved]
            again = [trainer.task.progress(trainer.env, chase_from(trainer, step, subgoal, seed)[None])
                     for subgoal in step.subgoals]
            pairs = [(0, j) for j in range(1, len(first))]
            pairs += [(i, j) for i in range(1, len(first)) for j in range(i + 1, len(first))]
            for a, b in pairs:
                scores.add(first[a], first[b], again[a], again[b])
    return scores.summary()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dirs", nargs="+", type=Path)
    parser.add_argument("--resets", type=int, default=100, help="held-out resets per run (two rollouts and two replays each)")
    parser.add_argument("--pairs", choices=("twin", "branch"), default=None,
                        help="which pairs to make (default: the run's own; branch on a same-start run asks what branch pairs would say)")
    parser.add_argument("--noise-offset", type=int, default=REPLAY_NOISE_OFFSET,
                        help="the replay's primitive-noise seed is the twin's plus this (0: the twin's own noise, a check)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for folder in args.run_dirs:
        trainer = load_run(folder)
        pairs = args.pairs or ("branch" if trainer.config.pairing == "branch" else "twin")
        if pairs == "twin" and trainer.config.pairing != "same-start":
            parser.error(f"{folder}: --pairing {trainer.config.pairing}; twins are replayed from same-start runs "
                         "only (use --pairs branch)")
        if not trainer.learns_from_labels:
            parser.error(f"{folder}: --algo {trainer.config.algo} makes no pairs")
        torch.manual_seed(0)
        scores = (retest if pairs == "twin" else retest_branches)(trainer, args.resets, args.noise_offset)
        print(json.dumps({"run": folder.name, "pairs": pairs, **scores}))
        trainer.store.close()


if __name__ == "__main__":
    main()
