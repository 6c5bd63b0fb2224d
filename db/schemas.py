"""Typed containers for what the store holds, independent of SQLAlchemy and torch."""

from __future__ import annotations

import dataclasses
import io
from typing import Literal

import numpy as np

Preference = Literal["left", "right", "equal", "skip"]
PREFERENCES: tuple[str, ...] = ("left", "right", "equal", "skip")

# P(segment 1 = left preferred) for each answer; "skip" carries no preference and is not trained on.
_PROBABILITY: dict[str, float | None] = {"left": 1.0, "right": 0.0, "equal": 0.5, "skip": None}


def preference_probability(preference: str) -> float | None:
    """P(left segment preferred) for an answer: 1, 0, 0.5 (equal) or None (skip)."""
    if preference not in _PROBABILITY:
        raise ValueError(f"unknown preference {preference!r}; use one of {', '.join(PREFERENCES)}")
    return _PROBABILITY[preference]


@dataclasses.dataclass
class Segment:
    """``num_steps`` consecutive higher-level steps of one episode (paper §4: a trajectory τ).

    Step ``t`` of the segment holds the higher-level input ``higher_obs[t]`` (state s_t; the desired
    goal g* is ``desired_goal``), the subgoal ``subgoals[t]`` = g_t, the achieved goals
    ``achieved[t, :]`` at each of the k low-level steps (``achieved[t, 0]`` before, ``achieved[t, k]``
    after), and the physics states ``replay_states[t, j]`` needed to replay the clip.
    """

    env: str
    episode: int
    start_step: int
    desired_goal: np.ndarray  # (G,)
    higher_obs: np.ndarray  # (L, S) higher-level state s_t without the desired goal
    subgoals: np.ndarray  # (L, G)
    achieved: np.ndarray  # (L, k + 1, G)
    replay_states: np.ndarray  # (L, k + 1, Q) physics state (qpos, qvel) for replay
    step_rewards: np.ndarray  # (L,) the scripted teacher's per-step progress measure
    context: np.ndarray  # per-episode constant part of the scene (the maze cells); may be empty
    id: int | None = None
    behaviour_logp: np.ndarray | None = None  # (L,) log π_U(g_t | s_t) when g_t was proposed (DPO's reference)
    states: np.ndarray | None = None  # (L, k, S) every primitive step's state (dpo-flat: what its π saw)
    actions: np.ndarray | None = None  # (L, k, A) every primitive action taken (dpo-flat: what its π chose)

    @property
    def num_steps(self) -> int:
        return int(self.subgoals.shape[0])

    @property
    def task_return(self) -> float:
        """Ground-truth progress over the segment (higher is better)."""
        return float(np.sum(self.step_rewards))

    _ARRAYS = ("desired_goal", "higher_obs", "subgoals", "achieved", "replay_states", "step_rewards", "context")
    _OPTIONAL = ("behaviour_logp", "states", "actions")  # absent from segments stored before they existed,
    # behaviour_logp from HIER's; states and actions only in dpo-flat's

    def arrays_to_bytes(self) -> bytes:
        buffer = io.BytesIO()
        arrays = {name: getattr(self, name) for name in self._ARRAYS}
        arrays.update({name: getattr(self, name) for name in self._OPTIONAL if getattr(self, name) is not None})
        np.savez(buffer, **arrays)
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, payload: bytes, *, id: int, env: str, episode: int, start_step: int) -> "Segment":
        with np.load(io.BytesIO(payload), allow_pickle=False) as arrays:
            fields = {name: arrays[name] for name in cls._ARRAYS}
            fields.update({name: arrays[name] for name in cls._OPTIONAL if name in arrays.files})
        return cls(env=env, episode=episode, start_step=start_step, id=id, **fields)


@dataclasses.dataclass(frozen=True)
class SharedStart:
    """What two segments have in common where they begin: what a judge of their clips must be told."""

    scene: bool  # the same per-episode scene: the maze's walls (true on tasks that have no context)
    start: bool  # the same state s_0 and achieved goal when the segment begins
    goal: bool  # the same desired goal g*


def shared_start(first: Segment, second: Segment, atol: float = 1e-6) -> SharedStart:
    """Compare two segments' beginnings (a same-start twin's first segments share all three)."""
    def same(a: np.ndarray, b: np.ndarray) -> bool:
        return a.shape == b.shape and bool(np.allclose(a, b, atol=atol, rtol=0.0))

    return SharedStart(
        scene=same(first.context, second.context),
        start=same(first.higher_obs[0], second.higher_obs[0]) and same(first.achieved[0, 0], second.achieved[0, 0]),
        goal=same(first.desired_goal, second.desired_goal),
    )
