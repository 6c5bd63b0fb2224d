"""What the trainer's process sends the 3-D view: one finished episode, now and then, never blocking.

The trainer calls a ``RolloutPublisher`` after every episode (``train(..., on_episode=...)``). It
sends at most one episode every ``min_interval`` seconds with ``put_nowait`` on a bounded
multiprocessing queue, and drops the episode when the queue is full: a slow or absent viewer
never slows training. The queue's feeder thread pickles the arrays (about 30 kB for a maze
episode) off the training loop.
"""

from __future__ import annotations

import dataclasses
import queue
import time
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from trainer.train import Episode, Trainer

DEFAULT_MIN_INTERVAL = 5.0
"""Seconds between two episodes sent to the view (the view replays each in about 9 s)."""


@dataclasses.dataclass
class LiveRollout:
    """One episode as the view draws it: the goal, the subgoals, the path and the physics states."""

    env: str
    episode: int  # the trainer's episode counter after this episode
    env_steps: int
    subgoal_period: int  # k
    context: np.ndarray  # (C,) per-episode scene (the maze cells)
    desired_goal: np.ndarray  # (G,)
    subgoals: np.ndarray  # (H, G)
    achieved: np.ndarray  # (T + 1, G)
    replay_states: np.ndarray  # (T + 1, Q)
    success: bool

    @classmethod
    def from_episode(cls, env: str, episode: "Episode", number: int, env_steps: int, k: int) -> "LiveRollout":
        return cls(env=env, episode=number, env_steps=env_steps, subgoal_period=k, context=episode.context,
                   desired_goal=episode.desired_goal, subgoals=episode.subgoals, achieved=episode.achieved,
                   replay_states=episode.replay_states, success=episode.success)

    @property
    def reached(self) -> np.ndarray:
        """(H, G): the achieved goal k steps after each subgoal was set (Fig. 3/4)."""
        k = self.subgoal_period
        return self.achieved[k::k][: len(self.subgoals)]

    @property
    def subgoal_distances(self) -> np.ndarray:
        """(H,): ‖g_t − achieved goal k steps later‖, the paper's subgoal distance per subgoal."""
        return np.linalg.norm(self.subgoals - self.reached, axis=-1)


class RolloutPublisher:
    """``on_episode`` hook for ``trainer.train.train``: throttled, non-blocking sends to a queue."""

    def __init__(self, rollout_queue: Any, min_interval: float = DEFAULT_MIN_INTERVAL,
                 clock=time.monotonic) -> None:
        self.queue = rollout_queue
        self.min_interval = min_interval
        self.clock = clock
        self.last_sent = -float("inf")
        self.sent = 0
        self.dropped = 0

    def __call__(self, trainer: "Trainer", episode: "Episode") -> None:
        now = self.clock()
        if now - self.last_sent < self.min_interval:
            return
        self.last_sent = now
        rollout = LiveRollout.from_episode(trainer.config.env, episode, trainer.episodes, trainer.env_steps, trainer.k)
        try:
            self.queue.put_nowait(rollout)
            self.sent += 1
        except queue.Full:
            self.dropped += 1
