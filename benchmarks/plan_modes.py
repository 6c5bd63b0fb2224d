"""What a trained maze π_U proposes: its mode, step by step, on held-out mazes, beside the
shortest-path oracle.

For each run folder, the checkpoint's deterministic hierarchy (as `dipper eval` runs it) on
``--episodes`` held-out mazes; at every higher-level step, the share of subgoals that are the goal
itself (π_U never left its starting mode there), the share whose cell is nearer the goal by the
maze than the gripper's cell (a step along a way round the walls), their mean distance to the
oracle's waypoint (``--algo oracle``: 3 cells ahead on a shortest path), and the success rate;
with ``--oracle``, the success of the same primitive under the oracle's waypoints (its ceiling).

    python benchmarks/plan_modes.py benchmarks/results/r5/maze__dipper*__0 --episodes 50 [--oracle]
    python benchmarks/plan_modes.py benchmarks/results/r5/maze__dipper*__0 --labels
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

from trainer.train import ORACLE_CELLS, eval_reset_seed, load_run  # noqa: E402


def modes(run_dir: Path, episodes: int, seed: int, oracle: bool = False) -> dict:
    trainer = load_run(run_dir)
    if trainer.config.env != "maze":
        raise SystemExit(f"{run_dir} is a {trainer.config.env} run; this script reads the maze's shortest paths")
    env = trainer.task.make()
    at_goal, toward, off_oracle, success, p_goal, p_toward = [], [], [], [], [], []
    propose, seen = trainer.propose_subgoal, []

    def recording(obs, explore, env=None, **kwargs):  # π_U's categorical at each step, beside its mode
        seen.append(trainer.higher_inputs(obs["observation"], obs["desired_goal"]))
        return propose(obs, explore, env=env, **kwargs)

    trainer.propose_subgoal = recording
    for i in range(episodes):
        obs, _ = env.reset(seed=eval_reset_seed(seed, i))
        seen.clear()
        episode = trainer.run_episode(env, obs, explore=False)
        maze = env.unwrapped
        steps = maze.goal_steps()
        for subgoal, gripper, inputs in zip(episode.subgoals, episode.achieved[:: trainer.k], seen):
            cells = np.clip(maze.point_cell(np.stack([subgoal, gripper])), 0, np.array(steps.shape) - 1)
            (s_sub, s_grip) = steps[tuple(cells.T)]
            at_goal.append(float(np.linalg.norm(subgoal - episode.desired_goal) < 1e-3))
            toward.append(float(0 <= s_sub < s_grip))
            off_oracle.append(float(np.linalg.norm(subgoal[:2] - maze.waypoint(gripper, ORACLE_CELLS)[:2])))
            if trainer.policy.planner is not None:  # where π_U's mass is, not only its mode
                with torch.no_grad():
                    prob, points, _ = trainer.policy._cells(inputs[None])
                prob, points = prob[0].exp().numpy(), points[0].numpy()
                goal_cell = np.linalg.norm(points - episode.desired_goal, axis=-1) < 1e-3
                grid = np.clip(maze.point_cell(points), 0, np.array(steps.shape) - 1)
                cell_steps = steps[tuple(grid.T)]
                p_goal.append(float(prob[goal_cell].sum()))
                p_toward.append(float(prob[~goal_cell & (cell_steps >= 0) & (cell_steps < s_grip)].sum()))
        success.append(float(episode.success))
    env.close()
    result = {"run": run_dir.name, "episodes": episodes, "success_rate": float(np.mean(success)),
              "mode_is_goal": float(np.mean(at_goal)), "toward_goal": float(np.mean(toward)),
              "distance_to_oracle_m": float(np.mean(off_oracle)), "subgoals": len(at_goal)}
    if p_goal:  # π_U's probability of the goal, of the other cells nearer the goal than the gripper, and how
        # often the mode is the goal while most of the mass is elsewhere (an argmax over cells hides it)
        p_goal_, at_goal_ = np.asarray(p_goal), np.asarray(at_goal, bool)
        result.update(p_goal=float(p_goal_.mean()), p_other_toward_goal=float(np.mean(p_toward)),
                      mode_goal_with_p_goal_below_half=float(np.mean(at_goal_ & (p_goal_ < 0.5))))
    if oracle:  # the same primitive under the oracle's waypoints, on the same mazes: its ceiling
        trainer.config.algo = "oracle"
        result["oracle_success_rate"] = trainer.evaluate(episodes, seed)["success_rate"]
    trainer.store.close()
    return result


def goal_labels(run_dir: Path) -> dict:
    """What the run's labels say of the goal: how many compare the goal (as one side's subgoal)
    with another cell, and how often the goal's side is preferred (soft labels count as given)."""
    from db import Store

    store = Store.for_run(run_dir)
    segments: dict[int, object] = {}

    def segment(segment_id: int):
        if segment_id not in segments:
            segments[segment_id] = store.segment(segment_id)
        return segments[segment_id]

    labels = [label for label in store.label_records() if label.p_left is not None]
    against, wins = 0, 0.0
    for label in labels:
        at_goal = [bool(np.linalg.norm(s.subgoals[0] - s.desired_goal) < 1e-3)
                   for s in (segment(label.segment_1_id), segment(label.segment_2_id))]
        if at_goal[0] != at_goal[1]:
            against += 1
            wins += label.p_left if at_goal[0] else 1.0 - label.p_left
    store.close()
    return {"run": run_dir.name, "labels": len(labels), "goal_against_another_cell": against,
            "goal_preferred": wins / against if against else float("nan")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="run folders of maze runs")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=77, help="held-out mazes, as `dipper eval --seed`")
    parser.add_argument("--oracle", action="store_true",
                        help="also score the run's primitive under the oracle's waypoints on the same mazes")
    parser.add_argument("--labels", action="store_true",
                        help="instead: what the run's labels say of the goal (pairs of the goal against another "
                             "cell, and how often the goal won); one-step (branch) segments")
    args = parser.parse_args()
    for run in args.runs:
        result = goal_labels(run) if args.labels else modes(run, args.episodes, args.seed, args.oracle)
        print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
