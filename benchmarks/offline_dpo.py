"""How many labels, and what regularisation, does π_U need? DPO fitted offline on stored labels,
scored with a frozen primitive.

A full training run couples everything (the primitive keeps learning, labels arrive as π_U moves),
so one variant costs 3 × 8 minutes of a core per comparison. This script separates the higher level:

1. pool the labelled branch pairs of finished runs (``--pool``; each run's store and segments, every
   label but "skip"), and keep whole runs apart as the test set (``--test``: their segments are in
   no training pair and come from other seeds' mazes);
2. for each primitive (``--primitives``: finished run folders whose lower level, V_L^k and
   higher-level normaliser are used, frozen) and each fit spec, fit a fresh π_U (as initialised by
   ``dipper train``: it proposes the goal) by ``Trainer.dpo_step`` — eq. 15 with the run's reference,
   KL anchor and λ — on N labels drawn from the pool;
3. report the test pairs' implied accuracy (sign of α Σ Δlog π_U against the strict labels, as
   ``Trainer.held_out_accuracy``) and the success of π_U's mean subgoals with that primitive on
   ``--episodes`` held-out mazes, beside the untrained π_U (goal-only) and the shortest-path oracle.

A fit spec is ``key=value`` pairs joined by commas: ``n`` labels (0: the untrained π_U), ``spl`` DPO
steps per label, ``hidden``/``layers``/``arch`` (mlp or conv) of π_U, ``wd`` (AdamW weight decay), ``kl`` (--dpo-kl), ``lr``,
``lam`` (λ as it enters the logit; 0: dipper-no-v), ``ref`` (behaviour or none), ``alpha`` (α of
eq. 15), ``tau`` (--dpo-anchor-tau; 1e-6 keeps the KL's anchor at the initial π_U), ``eps``
(--label-smoothing), ``ils`` (--higher-init-log-std), ``bonus`` (--higher-goal-bonus, plan), ``straight`` (1:
--higher-plan-straight), ``reach`` (--higher-plan-reach), ``value`` (1: --higher-plan-value),
``gen`` and ``gen_h`` (``GENERATED``), ``cands`` (with ``gen=list``: the near cells beside the goal,
every two of them a pair). ``oracle`` alone is
the shortest-path waypoints; ``greedy=M`` (with ``widen``) is what the labels ask for, fitted perfectly:
at each higher-level step it tries π_U's mean and M − 1 draws with log σ + widen for k steps each
(the physics state put back after each, as a branch) and keeps the subgoal the scripted teacher's
measure rates best. ``bc=E`` (with ``greedy``, ``widen``) asks whether π_U could represent that
choice at all: it rolls the greedy planner out for E episodes on training mazes and fits π_U by
maximum likelihood to the subgoals it picked (no preferences), then scores π_U alone;
``bc_oracle=1`` clones the shortest-path oracle's waypoints instead (clean targets: can π_U's network
learn a routing map from that many examples at all?).

    python benchmarks/offline_dpo.py --pool e2/maze__dipper_pairing_branch__0 ... --test e3/... \
        --primitives e2/maze__goal-only__0 e2/maze__goal-only__1 --fits n=0 n=500 n=2000 oracle
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
import time
import types
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from _common import near_cell  # noqa: E402
from db import preference_probability  # noqa: E402
from trainer.teacher import ScriptedTeacher, TeacherConfig  # noqa: E402
from trainer.train import PreferenceDataset, Trainer, load_run  # noqa: E402

DEFAULTS = {"n": 500, "spl": 4.0, "hidden": 256, "layers": 2, "wd": 0.0, "kl": 1.0, "lr": 1e-3, "lam": 0.0,
            "ref": "behaviour",
            "greedy": 0, "widen": 1.0, "alpha": 1.0, "tau": 0.01, "eps": 0.0, "bc": 0, "bc_oracle": 0, "arch": "mlp",
            "ils": -1.0, "bonus": 3.0, "straight": 0, "reach": 0, "value": 0, "gen": "pool", "gen_h": 1, "cands": 2}
GENERATED = ("pool", "near", "waypoint", "list")
"""``gen``: where the labels come from. ``pool`` the stored runs'; the others are made here by the
scripted teacher on training mazes, from states of the untrained π_U's rollouts (``generated_labels``)."""


def parse_fit(spec: str) -> dict:
    if spec.split(",")[0] == "oracle":  # oracle[,noise=M]: its waypoints, optionally with Gaussian noise (m)
        noise = dict(item.partition("=")[::2] for item in spec.split(",")[1:]).get("noise", "0")
        return {"oracle": True, "noise": float(noise)}
    fit = dict(DEFAULTS)
    for item in filter(None, spec.split(",")):
        key, _, value = item.partition("=")
        if key not in DEFAULTS:
            raise SystemExit(f"unknown fit key {key!r} in {spec!r}; use {', '.join(DEFAULTS)} (or the word oracle)")
        fit[key] = value if key in ("ref", "arch", "gen") else type(DEFAULTS[key])(float(value))
    if fit["gen"] not in GENERATED:
        raise SystemExit(f"gen={fit['gen']!r} in {spec!r}: use one of {', '.join(GENERATED)}")
    return fit


def every_label(folder: Path) -> PreferenceDataset:
    """All of a run's labelled pairs (its training and held-out ones), in label order."""
    trainer = load_run(folder)
    pool = PreferenceDataset()
    for data in (trainer.preferences, trainer.held_out):
        extend(pool, data, range(len(data)))
    trainer.store.close()
    return pool


def extend(target: PreferenceDataset, source: PreferenceDataset, idx) -> None:
    for name in ("obs", "goal", "achieved", "subgoals", "reference", "preference", "label_ids"):
        getattr(target, name).extend(getattr(source, name)[i] for i in idx)


def fresh_policy(trainer: Trainer, fit: dict, seed: int) -> None:
    """π_U as ``dipper train`` initialises it, with the fit's size, optimiser and DPO settings."""
    torch.manual_seed(seed)
    trainer.config = dataclasses.replace(trainer.config, dpo_kl=fit["kl"], dpo_reference=fit["ref"], algo="dipper",
                                         alpha=fit["alpha"], dpo_anchor_tau=fit["tau"], label_smoothing=fit["eps"],
                                         higher_hidden=fit["hidden"], higher_layers=fit["layers"], higher_arch=fit["arch"],
                                         higher_init_log_std=fit["ils"], higher_goal_bonus=fit["bonus"],
                                         higher_plan_straight=bool(fit["straight"]), higher_plan_reach=int(fit["reach"]),
                                         higher_plan_value=bool(fit["value"]))
    trainer.policy = trainer.new_policy(trainer.policy.input_dim)
    trainer.policy_optimizer = torch.optim.AdamW(trainer.policy.parameters(), lr=fit["lr"], weight_decay=fit["wd"])
    trainer.anchor_policy = copy.deepcopy(trainer.policy).requires_grad_(False) if fit["kl"] > 0 else None
    trainer.lam = fit["lam"]  # dipper: signed_lam() is +lam, so lam here is λ as it enters the logit


def greedy_proposals(trainer: Trainer, candidates: int, widen: float):
    """``Trainer.propose_subgoal`` that picks, among π_U's mean and ``candidates`` − 1 wider draws,
    the subgoal whose k-step chase by the (deterministic) primitive makes the most progress."""
    propose = trainer.propose_subgoal

    def best(obs: dict, explore: bool, env=None, widen_: float = 0.0):  # noqa: ARG001
        env = env or trainer.env
        saved = env.unwrapped.get_replay_state()
        options = [propose(obs, False, env=env)] + [propose(obs, True, env=env, widen=widen)
                                                   for _ in range(candidates - 1)]
        scores = []
        for subgoal, _, _ in options:
            _, _, trace = trainer.chase(env, obs, subgoal, explore=False, raw=True)
            achieved = np.asarray([obs["achieved_goal"], *(t[1] for t in trace)], np.float32)
            scores.append(float(trainer.task.progress(env, achieved[None])[0]))
            env.unwrapped.set_replay_state(obs["observation"][trainer.state_dim:], obs["desired_goal"], saved)
        choice = options[int(np.argmax(scores))]
        best.picked.append((obs, choice[0]))
        return choice

    best.picked = []
    return best


def noisy(propose, noise: float, seed: int, trainer: Trainer):
    """``propose`` with N(0, noise²) added to each subgoal's x and y (m), kept in the box: how precise
    must subgoals be for this primitive?"""
    rng = np.random.default_rng(seed)

    def proposal(obs: dict, explore: bool, env=None, widen: float = 0.0):
        subgoal, action, logp = propose(obs, explore, env=env, widen=widen)
        subgoal = subgoal.copy()
        subgoal[:2] += rng.normal(0.0, noise, size=2)
        return np.clip(subgoal, trainer.subgoal_low, trainer.subgoal_high).astype(np.float32), action, logp

    return proposal


def recorded_oracle(trainer: Trainer):
    """``Trainer.propose_subgoal`` of ``--algo oracle``, keeping (observation, waypoint) as the greedy planner does."""
    def oracle(obs: dict, explore: bool, env=None, widen: float = 0.0):  # noqa: ARG001
        subgoal = trainer.oracle_subgoal(obs, env or trainer.env)
        oracle.picked.append((obs, subgoal))
        return subgoal, np.zeros_like(subgoal), 0.0

    oracle.picked = []
    return oracle


def one_step_segment(trainer: Trainer, env, obs: dict, subgoal: np.ndarray, horizon: int):
    """The segment of chasing ``subgoal`` from ``obs`` for k steps (deterministic primitive), then the
    goal for ``horizon`` − 1 more periods, judged by the teacher over all of them; the physics state
    is put back. As a DPO segment it holds the first step only (its choice is what is compared)."""
    saved = env.unwrapped.get_replay_state()
    start, achieved, replay, rewards = obs, None, None, 0.0
    for h in range(horizon):
        target = subgoal if h == 0 else obs["desired_goal"]
        before = obs["achieved_goal"]
        obs, _, trace = trainer.chase(env, obs, np.asarray(target, np.float32), explore=False, raw=True)
        reached = np.asarray([before, *(t[1] for t in trace)], np.float32)
        rewards += float(trainer.task.progress(env, reached[None])[0])
        if h == 0:
            achieved, replay = reached, np.asarray([saved, *(t[3] for t in trace)], np.float32)
    env.unwrapped.set_replay_state(start["observation"][trainer.state_dim:], start["desired_goal"], saved)
    with torch.no_grad():
        logp = float(trainer.policy.log_prob(trainer.higher_inputs(start["observation"], start["desired_goal"]),
                                             torch.as_tensor(subgoal, dtype=torch.float32), None))
    episode = types.SimpleNamespace(desired_goal=start["desired_goal"], context=start["observation"][trainer.state_dim:],
                                 state=start["observation"][None, : trainer.state_dim])
    segment = trainer.segment(episode, 0, np.asarray(subgoal, np.float32)[None], achieved[None], replay[None],
                              np.array([logp], np.float32))
    segment.step_rewards = np.array([rewards], np.float32)
    return segment


GENERATED_CACHE: dict[tuple, PreferenceDataset] = {}


def generated_labels(trainer: Trainer, design: str, n: int, horizon: int, seed: int,
                     candidates: int = 2) -> PreferenceDataset:
    """``n`` labels the scripted teacher gives, on training mazes, to pairs of one-step segments
    from one state: ``near`` the goal against a free cell drawn within 3 maze steps of the gripper
    (as ``--branch-against mode --branch-near 3``); ``waypoint`` the goal against the oracle's
    waypoint; ``list`` the goal and ``candidates`` such cells, every two of them a pair. The states are those of the
    untrained π_U's rollouts (it proposes the goal), the primitive exploring so that they vary,
    at 3 higher-level steps of each episode. ``horizon`` > 1 judges each side over that many periods
    (the first subgoal, then the goal)."""
    teacher, rng, env = ScriptedTeacher(TeacherConfig(), seed), np.random.default_rng(seed), trainer.task.make()
    data, episode = PreferenceDataset(), 0

    while len(data) < n:
        obs, _ = env.reset(seed=20_000 * (seed + 1) + episode)
        episode += 1
        branch_steps = set(rng.choice(trainer.higher_steps - horizon + 1, size=3, replace=False).tolist())
        for step in range(trainer.higher_steps):
            if step in branch_steps:
                goal = obs["desired_goal"].astype(np.float32)
                if design == "waypoint":
                    options = [goal, trainer.oracle_subgoal(obs, env)]
                else:
                    options = [goal] + [near_cell(env, rng, obs["achieved_goal"], 3) for _ in range(1 if design == "near" else candidates)]
                segments = [one_step_segment(trainer, env, obs, g, horizon) for g in options]
                for a in range(len(segments)):
                    for b in range(a + 1, len(segments)):
                        first, second = (segments[a], segments[b]) if rng.random() < 0.5 else (segments[b], segments[a])
                        preference = preference_probability(teacher.label(first.step_rewards, second.step_rewards))
                        if preference is not None and len(data) < n:  # a skip says nothing
                            data.add(first, second, preference)
            subgoal = trainer.propose_subgoal(obs, False, env=env)[0]
            obs, _, _ = trainer.chase(env, obs, subgoal, explore=True)
    env.close()
    return data


def planner_picks(trainer: Trainer, fit: dict, episodes: int, first_seed: int) -> tuple[torch.Tensor, ...]:
    """The greedy planner's (or the oracle's) (π_U inputs, anchor, picked subgoal) on ``episodes``
    training mazes from ``first_seed`` (training seeds: below EVAL_SEED_BASE)."""
    planner = recorded_oracle(trainer) if fit["bc_oracle"] else greedy_proposals(trainer, int(fit["greedy"]), fit["widen"])
    trainer.propose_subgoal = planner
    env = trainer.task.make()
    for i in range(episodes):
        obs, _ = env.reset(seed=first_seed + i)
        trainer.run_episode(env, obs, explore=False)
    env.close()
    trainer.propose_subgoal = Trainer.propose_subgoal.__get__(trainer)
    obs = np.stack([o["observation"] for o, _ in planner.picked])
    goal = np.stack([o["desired_goal"] for o, _ in planner.picked])
    achieved = np.stack([o["achieved_goal"] for o, _ in planner.picked])
    anchor = trainer.anchor(goal, achieved)
    return (trainer.higher_inputs(obs, goal), None if anchor is None else torch.as_tensor(anchor, dtype=torch.float32),
            torch.as_tensor(np.stack([g for _, g in planner.picked])))


def fit_error(trainer: Trainer, inputs: torch.Tensor, anchor: torch.Tensor | None, target: torch.Tensor) -> float:
    """Mean x, y distance of π_U's mean subgoal from the planner's pick (m)."""
    with torch.no_grad():
        mean = trainer.policy.sample(inputs, anchor, deterministic=True)
    return float((mean - target)[:, :2].norm(dim=-1).mean())


def behaviour_cloning(trainer: Trainer, fit: dict, seed: int) -> int:
    """Fit π_U by maximum likelihood to the greedy planner's (or the oracle's) picks on ``fit["bc"]``
    training mazes; its error on them and on the picks of 20 other mazes (the same planner's states)."""
    inputs, anchor, target = planner_picks(trainer, fit, int(fit["bc"]), 10_000 * (seed + 1))
    rng = np.random.default_rng(seed)
    for _ in range(int(fit["n"] * fit["spl"]) or 2000):
        idx = torch.as_tensor(rng.integers(0, len(target), size=trainer.config.higher_batch_size))
        loss = -trainer.policy.log_prob(inputs[idx], target[idx], None if anchor is None else anchor[idx]).mean()
        trainer.policy_optimizer.zero_grad()
        loss.backward()
        trainer.policy_optimizer.step()
    behaviour_cloning.fit_error = fit_error(trainer, inputs, anchor, target)
    behaviour_cloning.new_maze_error = fit_error(trainer, *planner_picks(trainer, fit, 20, 10_000 * (seed + 1) + 5_000))
    return len(target)


def mean_offsets(trainer: Trainer, data: PreferenceDataset) -> dict[str, float]:
    """How far π_U's mean subgoal is from the goal g* at the test pairs' states (m): over all of them,
    and where the gripper is already within 5 cm of g* (there any offset costs the success)."""
    batch = data.batch(np.arange(len(data)))
    with torch.no_grad():
        f = trainer.dpo_forward(batch)
        mean = trainer.policy.sample(f["inputs"], f["anchor"], deterministic=True)[:, 0, 0]  # (B, G)
    goal, achieved = torch.as_tensor(batch[1][:, 0]), torch.as_tensor(batch[2][:, 0, 0])
    offset = (mean - goal)[:, :2].norm(dim=-1)
    near = (achieved - goal)[:, :2].norm(dim=-1) < 0.05
    return {"mean_offset": float(offset.mean()), "mean_offset_near_goal": float(offset[near].mean()),
            "near_goal_states": int(near.sum())}


def accuracy(trainer: Trainer, data: PreferenceDataset) -> float:
    held, trainer.held_out = trainer.held_out, data
    try:
        return trainer.held_out_accuracy()
    finally:
        trainer.held_out = held


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pool", nargs="+", type=Path, required=True, help="run folders whose labels train π_U")
    parser.add_argument("--test", nargs="+", type=Path, required=True, help="run folders whose labels test it")
    parser.add_argument("--primitives", nargs="+", type=Path, required=True, help="run folders of frozen primitives")
    parser.add_argument("--fits", nargs="+", default=["n=0", "n=500", "oracle"])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--eval-seed", type=int, default=77)
    parser.add_argument("--out", type=Path, default=None, help="JSON lines of the results (default: stdout only)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    fits = [parse_fit(spec) for spec in args.fits]

    pool, test = PreferenceDataset(), PreferenceDataset()
    for folders, target in ((args.pool, pool), (args.test, test)):
        for folder in folders:
            data = every_label(folder)
            extend(target, data, range(len(data)))
    print(f"pool: {len(pool)} labelled pairs from {len(args.pool)} runs; test: {len(test)} from {len(args.test)}",
          file=sys.stderr, flush=True)

    out = args.out.open("a") if args.out else None
    for p, folder in enumerate(args.primitives):
        trainer = load_run(folder)
        base_config = trainer.config
        for spec, fit in zip(args.fits, fits):
            started = time.perf_counter()
            trainer.config = base_config
            trainer.propose_subgoal = Trainer.propose_subgoal.__get__(trainer)
            if fit.get("oracle"):
                trainer.config = dataclasses.replace(base_config, algo="oracle")
                if fit["noise"]:
                    trainer.propose_subgoal = noisy(Trainer.propose_subgoal.__get__(trainer), fit["noise"], p, trainer)
                row = {"fit": spec}
            else:
                fresh_policy(trainer, fit, seed=p)
                rng = np.random.default_rng(p)
                n = min(int(fit["n"]), len(pool))
                trainer.preferences = PreferenceDataset()
                if fit["gen"] == "pool":
                    extend(trainer.preferences, pool, rng.choice(len(pool), size=n, replace=False))
                else:
                    n = int(fit["n"])
                    key = (fit["gen"], n, int(fit["gen_h"]), int(fit["cands"]), p)  # fits of one design share its labels
                    if key not in GENERATED_CACHE:
                        GENERATED_CACHE[key] = generated_labels(trainer, fit["gen"], n, int(fit["gen_h"]), seed=p,
                                                                candidates=int(fit["cands"]))
                    trainer.preferences = GENERATED_CACHE[key]
                trainer.rng = rng
                steps = 0 if fit["bc"] else int(n * fit["spl"])
                for _ in range(steps):
                    trainer.dpo_step()
                extra = {}
                if fit["bc"]:
                    n = behaviour_cloning(trainer, fit, seed=p)
                    extra["bc_fit_error_m"] = behaviour_cloning.fit_error
                    extra["bc_new_maze_error_m"] = behaviour_cloning.new_maze_error
                if fit["greedy"] and not fit["bc"]:
                    trainer.propose_subgoal = greedy_proposals(trainer, int(fit["greedy"]), fit["widen"])
                row = {"fit": spec, "labels": n, "dpo_steps": steps, "test_accuracy": accuracy(trainer, test),
                       "train_accuracy": accuracy(trainer, trainer.preferences) if n else float("nan"),
                       **mean_offsets(trainer, test), **extra}
            row.update(primitive=folder.name, **trainer.evaluate(args.episodes, args.eval_seed),
                       seconds=round(time.perf_counter() - started, 1))
            print(json.dumps(row), flush=True)
            if out:
                out.write(json.dumps(row) + "\n")
                out.flush()
        trainer.store.close()


if __name__ == "__main__":
    main()
