"""Frames/s of the clip renderer beside a task env's own ``render()``, on the same states.

One random rollout of the task (``--env``, the maze by default; ``--steps`` higher-level steps of
its k, 15 x 15 as the maze's training cuts segments) gives a segment; the clip renderer shows up to
90 of its states (3 s at 30 fps). Each round renders exactly those states with

* ``env.render()``: the env made with ``render_mode="rgb_array"`` (MuJoCo's default quality:
  4x multisampling, 4096 shadow map), after ``set_replay_state`` of each state;
* ``ClipRenderer.render_frames``: the same states, installed the same way, plus its markers
  (no multisampling, shadows, reflections or skybox; coarse marker spheres; the arm hidden);
* the same with ``see_through="translucent"``: the arm drawn translucent as ``env.render()`` does
  (the like-for-like picture; only for envs with ``_see_through`` geoms, the maze);
* ``ClipRenderer.render_segment``: the whole clip, frames plus H.264 encoding (libx264 through
  ffmpeg, a separate process), counted in frames/s of the clip.

Rounds alternate between the four (interleaved, so load from other processes hits each alike);
the table gives medians, min and max, and the ratio of medians to ``env.render()``. Writes
``benchmarks/results/clips.csv``.

    python benchmarks/clips.py                  # 256x256, 7 rounds
    python benchmarks/clips.py --rounds 3 --width 320 --height 240
    python benchmarks/clips.py --env kitchen --steps 2 --rounds 3 --width 128 --height 128 \
        --csv benchmarks/results/clips_kitchen.csv   # 31 states; env.render() is ~1 frame/s here
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import trainer.gl  # noqa: E402,F401  (sets MUJOCO_GL before mujoco is imported)

import numpy as np  # noqa: E402

import trainer.envs  # noqa: E402,F401  (registers the maze)
from db.schemas import Segment  # noqa: E402
from trainer.clips import ClipRenderer, random_rollout_segment  # noqa: E402
from trainer.tasks import TASKS  # noqa: E402
from _common import write_csv  # noqa: E402



def rollout_segment(env_name: str, seed: int, steps: int) -> Segment:
    segment = random_rollout_segment(seed, steps, TASKS[env_name].subgoal_period, env_name)
    segment.id = 1
    return segment


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", choices=sorted(TASKS), default="maze")
    parser.add_argument("--steps", type=int, default=15, help="higher-level steps in the segment")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--csv", type=Path, default=ROOT / "benchmarks" / "results" / "clips.csv")
    args = parser.parse_args()

    segment = rollout_segment(args.env, args.seed, args.steps)
    clip = ClipRenderer(width=args.width, height=args.height)
    translucent = ClipRenderer(width=args.width, height=args.height, see_through="translucent")
    indices, fps = clip.timing(segment.num_steps, segment.replay_states.shape[1] - 1)
    states = [segment.replay_states[t, j].astype(np.float64) for t, j in indices]
    env = TASKS[args.env].make(render_mode="rgb_array", width=args.width, height=args.height).unwrapped

    def env_render() -> int:
        for state in states:
            env.set_replay_state(segment.context, segment.desired_goal, state)
            env.render()
        return len(states)

    def clip_frames() -> int:
        return len(clip.render_frames(segment)[0])

    def translucent_frames() -> int:
        return len(translucent.render_frames(segment)[0])

    def clip_mp4() -> int:
        clip.render_segment(segment)
        return len(states)

    runs = {"env.render() (gymnasium rgb_array)": env_render, "ClipRenderer frames": clip_frames,
            "ClipRenderer frames, translucent arm": translucent_frames,
            "ClipRenderer clip (frames + H.264)": clip_mp4}
    if not getattr(env, "_see_through", ()):
        del runs["ClipRenderer frames, translucent arm"]  # nothing to make translucent
    for run in runs.values():  # warm-up: contexts, shader compiles, ffmpeg start
        run()
    load_before = os.getloadavg()[0]
    rates: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(args.rounds):
        for name, run in runs.items():
            started = time.perf_counter()
            frames = run()
            rates[name].append(frames / (time.perf_counter() - started))
    load_after = os.getloadavg()[0]
    env.close()
    clip.close()
    translucent.close()

    baseline_name = next(iter(runs))
    baseline = statistics.median(rates[baseline_name])
    rows = []
    for name, values in rates.items():
        paired = statistics.median(v / b for v, b in zip(values, rates[baseline_name]))
        rows.append({
            "env": args.env, "implementation": name, "width": args.width, "height": args.height, "frames": len(states),
            "clip_fps": fps, "rounds": args.rounds, "median_frames_per_s": round(statistics.median(values), 1),
            "min_frames_per_s": round(min(values), 1), "max_frames_per_s": round(max(values), 1),
            "ratio_vs_env_render": round(statistics.median(values) / baseline, 2),
            "paired_ratio_vs_env_render": round(paired, 2),
            "per_round_frames_per_s": " ".join(f"{v:.1f}" for v in values),
            "load_avg_before": round(load_before, 2), "load_avg_after": round(load_after, 2),
            "mujoco_gl": os.environ.get("MUJOCO_GL"),
        })

    print(f"{len(states)} states of a {args.steps}x{TASKS[args.env].subgoal_period} {args.env} segment at "
          f"{args.width}x{args.height}, "
          f"{args.rounds} interleaved rounds, MUJOCO_GL={os.environ.get('MUJOCO_GL')}, "
          f"load average {load_before:.1f} -> {load_after:.1f}")
    header = f"{'implementation':40} {'median f/s':>10} {'min':>7} {'max':>7} {'ratio':>6} {'paired':>7}"
    print(header)
    print("-" * len(header))
    for row in rows:
        print(f"{row['implementation']:40} {row['median_frames_per_s']:>10} {row['min_frames_per_s']:>7} "
              f"{row['max_frames_per_s']:>7} {row['ratio_vs_env_render']:>6} {row['paired_ratio_vs_env_render']:>7}")
    write_csv(args.csv, rows)


if __name__ == "__main__":
    main()
