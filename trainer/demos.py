"""The one demonstration of §5: a scripted controller's episode, recorded from a fixed seed.

"Since the pick and place, push and kitchen task environments are complex sparse reward
environments, we assume access to a single human demonstration, and use an additional imitation
learning objective at the lower level" (§5). Here the demonstration comes from the task env's own
scripted controller, ``env.unwrapped.demo_action(obs) -> action`` (it may read the true state),
never from a download: ``record_demo`` rolls one training-length episode with it from
``DEMO_SEED`` (deterministic: the same arrays on every call), checks it succeeds, and returns it.
``dipper demo --env ENV --out PATH`` writes one to a file; the trainer records its own at start
(``Trainer.__init__``), stores it in the lower level's replay buffer and in the imitation buffer
behind ``GoalSAC.update``'s behaviour-cloning term, and writes a copy to ``run_dir/demo.npz``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from trainer.config import GRASPED_TASKS, ConfigError

DEMO_SEED = 0
"""Reset seed of the demonstration episode (evaluation seeds start at 1,000,000, so it is never one)."""
DEMO_FILE = "demo.npz"
"""The trainer's copy of its demonstration, in the run folder."""


@dataclasses.dataclass
class Demonstration:
    """One scripted episode: T steps in the layout of ``trainer.train.Episode``."""

    env: str
    seed: int
    context: np.ndarray  # (C,) per-episode constant observation part (empty for push, pick and place)
    desired_goal: np.ndarray  # (G,)
    state: np.ndarray  # (T + 1, S) per-step part of the observation
    achieved: np.ndarray  # (T + 1, G)
    action: np.ndarray  # (T, A)
    replay_states: np.ndarray  # (T + 1, Q) physics states
    success: bool

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)}
        with open(path, "wb") as handle:  # a file handle: np.savez would add ".npz" to a bare name
            np.savez(handle, **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "Demonstration":
        with np.load(path, allow_pickle=False) as data:
            values = {f.name: data[f.name] for f in dataclasses.fields(cls)}
        values.update(env=str(values["env"]), seed=int(values["seed"]), success=bool(values["success"]))
        return cls(**values)


GRASP_LIFT = 0.01
"""Metres the demonstration's held object must have moved along the task's ``held_axis`` (the block
lifted, the door's handle pulled) for its state to count as holding it."""


def grasped_state(demo: Demonstration) -> np.ndarray:
    """The physics state of the demonstration's first step holding its object: moved more than
    ``GRASP_LIFT`` from where it started along the task's ``held_axis`` (pick-and-place: the block
    lifted, which the controller does only with it grasped; the kitchen: the door pulled 1 cm by the
    hand closed on its handle).

    ``--grasped-start`` starts a share of training episodes from it, as HER started half of its
    pick-and-place training episodes from one recorded state with the box grasped (Andrychowicz et
    al. 2017, §4.1). Raises ``ConfigError`` for a task where nothing is held (push) or a
    demonstration that never moves its object.
    """
    from trainer.tasks import TASKS

    axis = TASKS[demo.env].held_axis
    held = [] if axis is None else np.flatnonzero(demo.achieved[:, axis] - demo.achieved[0, axis] > GRASP_LIFT)
    if len(held) == 0:
        raise ConfigError(f"the {demo.env} demonstration never holds and moves an object, so it has no grasped "
                          f"state; --grasped-start is for {', '.join(GRASPED_TASKS)}")
    return demo.replay_states[held[0]]


def record_demo(env_name: str, seed: int = DEMO_SEED) -> Demonstration:
    """Roll the task's scripted controller for one training-length episode from ``seed``.

    Raises ``ConfigError`` for a task without a demonstration, and ``RuntimeError`` when the
    controller fails (a bug: the tests check it succeeds).
    """
    from trainer.tasks import TASKS

    task = TASKS.get(env_name)
    if task is None or not task.controller:
        with_demo = [name for name, spec in TASKS.items() if spec.controller]
        raise ConfigError(f"env {env_name!r} has no scripted demonstration; use --env with one of: {', '.join(with_demo)}")
    env = task.make()
    try:
        obs, _ = env.reset(seed=seed)
        unwrapped = env.unwrapped
        state_dim = obs["observation"].shape[0] - task.context_dims
        states, achieved, actions = [obs["observation"][:state_dim]], [obs["achieved_goal"]], []
        replay = [unwrapped.get_replay_state()]
        info = {"is_success": False}
        for _ in range(task.episode_steps):
            action = np.asarray(unwrapped.demo_action(obs), np.float32)
            obs, _, _, _, info = env.step(action)
            states.append(obs["observation"][:state_dim])
            achieved.append(obs["achieved_goal"])
            actions.append(action)
            replay.append(unwrapped.get_replay_state())
    finally:
        env.close()
    demo = Demonstration(
        env=env_name, seed=seed, context=np.asarray(obs["observation"][state_dim:], np.float32),
        desired_goal=np.asarray(obs["desired_goal"], np.float32), state=np.asarray(states, np.float32),
        achieved=np.asarray(achieved, np.float32), action=np.asarray(actions, np.float32),
        replay_states=np.asarray(replay, np.float64), success=bool(info["is_success"]),
    )
    if not demo.success:
        raise RuntimeError(f"the scripted {env_name} controller failed from seed {seed}; its demonstration is unusable")
    return demo
