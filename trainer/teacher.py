"""Scripted teachers: label a pair of segments as a person watching the two clips would.

The measure is the task's progress (for the maze: how much closer, around the walls, the gripper
got to the goal at each higher-level step), not the sparse environment reward, which ties almost
always. On top of it, the simulated-teacher models of B-Pref (Lee et al., 2021): rationality β,
myopia γ, mistakes ε, and the skip and equal thresholds.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np


@dataclasses.dataclass
class TeacherConfig:
    """B-Pref's simulated teacher. The defaults are a perfectly rational, far-sighted teacher that
    calls two segments equal only when their progress differs by less than 5 mm."""

    beta: float = math.inf
    """rationality: P(1 ≻ 2) = σ(β (R₁ − R₂)); inf answers the better segment always"""
    gamma: float = 1.0
    """myopia: step t of L is weighted γ^(L−1−t), so γ < 1 looks mostly at the end of a clip"""
    epsilon: float = 0.0
    """probability of a mistake: the answer is flipped"""
    skip_threshold: float | None = None
    """skip the pair when both weighted returns are below this (None: never skip)"""
    equal_threshold: float = 0.005
    """answer 'equal' when the weighted returns differ by less than this (metres of progress)"""

    def validate(self) -> None:
        if self.beta <= 0 or math.isnan(self.beta):
            raise ValueError(f"teacher beta must be > 0 (inf for a rational teacher); got {self.beta}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"teacher gamma must be in (0, 1]; got {self.gamma}")
        if not 0 <= self.epsilon <= 1:
            raise ValueError(f"teacher epsilon must be in [0, 1]; got {self.epsilon}")
        if self.equal_threshold < 0:
            raise ValueError(f"teacher equal_threshold must be >= 0; got {self.equal_threshold}")


class ScriptedTeacher:
    """Answers "left", "right", "equal" or "skip" from each segment's per-step progress."""

    def __init__(self, config: TeacherConfig, seed: int = 0) -> None:
        config.validate()
        self.config = config
        self.rng = np.random.default_rng(seed)

    def weighted_return(self, step_rewards: np.ndarray) -> float:
        steps = len(step_rewards)
        weights = self.config.gamma ** np.arange(steps - 1, -1, -1)
        return float(np.dot(weights, step_rewards))

    def label(self, left_rewards: np.ndarray, right_rewards: np.ndarray) -> str:
        c = self.config
        r_left, r_right = self.weighted_return(left_rewards), self.weighted_return(right_rewards)
        if c.skip_threshold is not None and max(r_left, r_right) < c.skip_threshold:
            return "skip"
        if abs(r_left - r_right) < c.equal_threshold:
            return "equal"
        if math.isinf(c.beta):
            left_better = r_left > r_right
        else:
            p_left = 1.0 / (1.0 + math.exp(-c.beta * (r_left - r_right)))
            left_better = bool(self.rng.random() < p_left)
        if self.rng.random() < c.epsilon:
            left_better = not left_better
        return "left" if left_better else "right"
