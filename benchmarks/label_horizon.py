"""Does a longer look change what the labels say? Goal against waypoint, judged over H higher-level steps.

The sixth round found that the one-step teacher (geodesic progress over one k-step chase) prefers
π_U's goal to a cell near the gripper 63–68 % of the time, while the shortest-path oracle's
waypoints win over whole episodes (0.74 against 0.55). This script asks whether the labels would
turn if each side of a branch pair were judged over H higher-level steps: the first subgoal, then
H − 1 more of a fixed continuation (the goal: what the untrained π_U proposes).

For a finished maze run (its primitive frozen and deterministic, as ``dipper eval`` runs it), on
``--episodes`` held-out mazes, the run's own hierarchy is rolled out (deterministic; a P run's π_U
proposes the goal at most steps); at each of its higher-level steps s_t the physics state is saved and, for every first subgoal below, the primitive
chases it for k steps and then the goal for H − 1 periods (the state put back after each):

- ``goal``: the goal (what π_U proposes now);
- ``waypoint``: the oracle's waypoint (3 cells ahead on a shortest path);
- ``near``: a free cell drawn within 3 maze steps of the gripper (as ``--branch-near 3``);
- ``oracle-all``: the oracle's waypoints at all H steps (the policy the oracle's success measures).

Reported per H: the share of states where each alternative's geodesic progress beats the goal's by
more than the teacher's 5 mm (and where the goal beats it), over states where both sides still had
H steps left in the episode and the gripper was not already in the goal's cell.

    python benchmarks/label_horizon.py benchmarks/results/r5/maze__dipper*__0 --episodes 40 --horizons 1 2 3 5
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from _common import near_cell  # noqa: E402
from trainer.teacher import TeacherConfig  # noqa: E402
from trainer.train import eval_reset_seed, load_run  # noqa: E402

EQUAL = TeacherConfig().equal_threshold


def chase_path(trainer, env, obs: dict, firsts: list[np.ndarray], horizon: int, continuation) -> np.ndarray:
    """Geodesic distance to the goal after each of ``horizon`` periods (first the subgoals in
    ``firsts``, then ``continuation(obs)``), the physics state put back afterwards: (horizon + 1,)."""
    unwrapped = env.unwrapped
    saved = unwrapped.get_replay_state()
    start = obs
    distances = [float(unwrapped.geodesic_distance(obs["achieved_goal"][None])[0])]
    for h in range(horizon):
        subgoal = firsts[h] if h < len(firsts) else continuation(obs)
        obs, _, _ = trainer.chase(env, obs, np.asarray(subgoal, np.float32), explore=False, raw=True)
        distances.append(float(unwrapped.geodesic_distance(obs["achieved_goal"][None])[0]))
    unwrapped.set_replay_state(start["observation"][trainer.state_dim:], start["desired_goal"], saved)
    return np.asarray(distances)


def study(run_dir: Path, episodes: int, horizons: list[int], seed: int) -> dict:
    trainer = load_run(run_dir)
    if trainer.config.env != "maze":
        raise SystemExit(f"{run_dir} is a {trainer.config.env} run; this script reads the maze's shortest paths")
    torch.set_num_threads(1)
    env = trainer.task.make()
    rng = np.random.default_rng(seed)
    longest = max(horizons)
    wins = {h: {name: [0, 0, 0] for name in ("waypoint", "near", "oracle-all")} for h in horizons}  # beat, lose, states
    for i in range(episodes):
        obs, _ = env.reset(seed=eval_reset_seed(seed, i))
        unwrapped = env.unwrapped
        goal_of = lambda o: o["desired_goal"]  # noqa: E731
        waypoint_of = lambda o: trainer.oracle_subgoal(o, env)  # noqa: E731
        for step in range(trainer.higher_steps):
            left = trainer.higher_steps - step
            in_goal_cell = np.array_equal(unwrapped.point_cell(obs["achieved_goal"]), unwrapped.point_cell(obs["desired_goal"]))
            near = near_cell(env, rng, obs["achieved_goal"], 3)
            if not in_goal_cell and near is not None:
                depth = min(longest, left)
                paths = {"goal": chase_path(trainer, env, obs, [], depth, goal_of),
                         "waypoint": chase_path(trainer, env, obs, [waypoint_of(obs)], depth, goal_of),
                         "near": chase_path(trainer, env, obs, [near], depth, goal_of),
                         "oracle-all": chase_path(trainer, env, obs, [], depth, waypoint_of)}
                for h in horizons:
                    if h > left:
                        continue
                    goal_progress = paths["goal"][0] - paths["goal"][h]
                    for name in ("waypoint", "near", "oracle-all"):
                        diff = (paths[name][0] - paths[name][h]) - goal_progress
                        tally = wins[h][name]
                        tally[0] += diff > EQUAL
                        tally[1] += diff < -EQUAL
                        tally[2] += 1
            proposal = trainer.propose_subgoal(obs, False, env=env)[0]  # the run's own π_U moves the episode on
            obs, _, _ = trainer.chase(env, obs, proposal, explore=False)
        print(f"{run_dir.name}: maze {i + 1}/{episodes}", file=sys.stderr, flush=True)
    env.close()
    rows = {}
    for h in horizons:
        for name, (beat, lose, states) in wins[h].items():
            rows[f"H{h}_{name}"] = {"beats_goal": round(beat / max(states, 1), 3),
                                    "goal_beats_it": round(lose / max(states, 1), 3), "states": states}
    return {"run": run_dir.name, "episodes": episodes, **rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="finished maze run folders")
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--horizons", type=int, nargs="+", default=[1, 2, 3, 5])
    parser.add_argument("--seed", type=int, default=77, help="which held-out mazes (as dipper eval --seed)")
    args = parser.parse_args()
    if min(args.horizons) < 1:
        raise SystemExit(f"--horizons must be >= 1; got {args.horizons}")
    for run in args.runs:
        print(json.dumps(study(run, args.episodes, sorted(set(args.horizons)), args.seed)), flush=True)


if __name__ == "__main__":
    main()
