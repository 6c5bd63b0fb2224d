"""DIPPER, Algorithm 1 of the paper, as one readable loop.

Each episode: the higher level proposes a subgoal every k steps, the SAC primitive chases it (§4);
the rollout goes into the lower level's hindsight buffer and is cut into preference segments.
Every few episodes pairs of segments go to the store; a scripted teacher (or people, through the
web app) labels them; new labels are read back from the store and feed the DPO update of the
higher level (eq. 15), while the primitive keeps training by SAC whether labels come or not.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import datetime as dt
import dataclasses
import os
import shutil
import time
from collections import deque
from collections.abc import Callable
from typing import IO
from pathlib import Path

import numpy as np
import torch

from db import Segment, Store
from trainer.config import (
    ACTION_LEARNERS,
    CHECKPOINT,
    CONFIG,
    LABEL_LEARNERS,
    NO_SAC_PRIMITIVE,
    PAIRLESS,
    SAC_HIGHER,
    ConfigError,
    TrainConfig,
    prepare_run_dir,
    unreadable_checkpoint,
)
from trainer.dac import Discriminator
from trainer.demos import DEMO_FILE, grasped_state, record_demo
from trainer.higher import MazeEncoder, MazePlanner, RandomValue, SharedValue, SubgoalPolicy
from trainer.losses import dipper_loss, feasibility_loss, preference_logit
from trainer.raps import Primitives
from trainer.run_lock import hold_run_dir
from trainer.sac import GoalSAC, HERBuffer, Normalizer, PenaltyBuffer, SACConfig, Transition, mix
from trainer.tasks import TASKS
from trainer.status import write_status
from trainer.teacher import ScriptedTeacher

REPLAY = "replay.npz"  # the hindsight buffers, beside the checkpoint (streamed, never pickled)
METRICS = "metrics.csv"
EVAL_SEED_BASE = 1_000_000  # evaluation mazes come from seeds training never resets with


def eval_reset_seed(seed: int, i: int) -> int:
    """The reset seed of the i-th held-out episode of `dipper eval --seed SEED` (``Trainer.evaluate``)."""
    return EVAL_SEED_BASE + seed * 10_000 + i


EVAL_SUBGOALS = ("policy", "goal")
"""`dipper eval --subgoals`: the higher level's subgoals, or the task's goal g* as every subgoal."""
TEACHER_NAME = "scripted-teacher"
DPO_COLUMNS = ("dpo_loss", "feasibility_loss", "kl_loss", "dpo_grad_norm", "feasibility_grad_norm", "kl_grad_norm",
               "log_std", "policy_value", "strict_share")
"""Per-DPO-step figures (``Trainer.dpo_step``): each term and its gradient norm, π_U's mean log σ,
V_L^k(s, mean subgoal of π_U) and the share of strict labels; the last step's go into metrics.csv."""
AGREEMENT_COLUMNS = ("held_out_accuracy", "held_out_accuracy_policy", "held_out_accuracy_value", "train_accuracy_fitted")
"""``Trainer.agreement_columns``: which side of strict labels eq. 15's logit picks, in metrics.csv."""
ORACLE_CELLS = 3
"""``--algo oracle``: its subgoal is the cell this many BFS steps ahead on a shortest path to the goal."""
PLAN_FEASIBILITY_STATES = 32
"""States of a DPO batch (64 pairs: 128 on the maze) dipper-reparam's exact feasibility term is taken
over with the plan π_U: every state costs V_L^k of its ~100 cells, 0.11 s a DPO step for all 128 on
this 2-core VM against 0.014 s without the term (measured); an unbiased estimate of the batch mean."""
LABEL_POLL_SECONDS = 0.5
"""Between episodes too, the trainer reads new labels at most this often (``Trainer.poll_labels``)."""


@dataclasses.dataclass
class Branch:
    """Branch pairing: a second subgoal tried at higher-level step ``step`` from the saved physics
    state, chased for k steps; the episode then went on from that state with its own subgoal."""

    step: int
    subgoal: np.ndarray  # (G,)
    behaviour_logp: float  # log π_U(subgoal | s_step, g*) when it was drawn
    achieved: np.ndarray  # (k + 1, G)
    replay_states: np.ndarray  # (k + 1, Q)


@dataclasses.dataclass
class Episode:
    """One rollout of the hierarchy: T low-level steps, T // k higher-level steps."""

    context: np.ndarray  # (C,) the maze cells
    desired_goal: np.ndarray  # (G,)
    state: np.ndarray  # (T + 1, S) per-step part of the observation
    achieved: np.ndarray  # (T + 1, G)
    action: np.ndarray  # (T, A)
    replay_states: np.ndarray  # (T + 1, Q) physics states, to replay clips
    subgoals: np.ndarray  # (H, G) g_t in the subgoal box
    higher_actions: np.ndarray  # (H, G) HIER's SAC actions in [-1, 1] (zeros for DIPPER)
    behaviour_logp: np.ndarray  # (H,) log π_U(g_t | s_t, g*) when g_t was drawn (zeros for HIER)
    success: bool
    branches: list[Branch] = dataclasses.field(default_factory=list)  # branch pairing: the other subgoals tried
    missed_tests: list[int] = dataclasses.field(default_factory=list)  # hac: tested subgoals the primitive missed
    tests: int = 0  # hac: how many of its subgoals were tested

    def subgoal_distance(self, k: int) -> float:
        """Fig. 3/4 metric: mean ‖g_t − achieved goal k steps later‖."""
        reached = self.achieved[k::k][: len(self.subgoals)]
        return float(np.linalg.norm(self.subgoals - reached, axis=-1).mean())


ANSWERS_PER_PAIR = 8
"""Most answers one pair's soft label pools (the first standing ones); later answers stay in the
store (agreement, the export) but do not move DPO, so a crowd of invented names cannot outvote the
first annotators of a pair, nor grow the trainer's memory."""


class PreferenceDataset:
    """Labelled pairs ready for eq. 15: segment arrays stacked, y = P(segment 1 preferred).

    One entry per pair of the store: several annotators' answers on one pair are one soft label,
    the mean of their P(segment 1 preferred) (two who disagree make 0.5), so the data set grows
    with pairs, not with answers; at most ``ANSWERS_PER_PAIR`` answers count per pair."""

    def __init__(self) -> None:
        # per decision (``decision_steps``: N = L subgoals, or L · k actions for dpo-flat)
        self.obs: list[np.ndarray] = []  # (2, N, S + C)
        self.goal: list[np.ndarray] = []  # (2, G)
        self.achieved: list[np.ndarray] = []  # (2, N, G) achieved goal when each choice was made
        self.subgoals: list[np.ndarray] = []  # (2, N, G) the subgoals (dpo-flat: (2, N, A) the actions)
        self.reference: list[np.ndarray] = []  # (2, N) behaviour log π_U (zeros where none was stored)
        self.preference: list[float] = []
        self.label_ids: list[int | None] = []  # the store's first label behind each entry (None: not from the store)
        self.pair_ids: list[int | None] = []  # the store's pair of each entry (None: not from the store)
        self.segment_ids: set[int] = set()  # every segment in a pair here
        self._pair_segments: list[set[int]] = []  # each pair's
        self._answers: list[dict[int | None, float]] = []  # each entry's standing answers: label id -> P(first)
        self._entry: dict[int, int] = {}  # pair id -> its entry

    def __len__(self) -> int:
        return len(self.preference)

    def add(self, first: Segment, second: Segment, preference: float, label_id: int | None = None,
            pair_id: int | None = None) -> None:
        """A labelled pair; another answer on a pair already here joins its soft label (while it has
        fewer than ``ANSWERS_PER_PAIR``)."""
        if pair_id is not None and pair_id in self._entry:
            i = self._entry[pair_id]
            if len(self._answers[i]) >= ANSWERS_PER_PAIR:
                return
            self._answers[i][label_id] = preference
            self.preference[i] = float(np.mean(list(self._answers[i].values())))
            return
        pair = [decision_steps(s) for s in (first, second)]
        for items, part in zip((self.obs, self.achieved, self.subgoals, self.reference), zip(*pair)):
            items.append(np.stack(part))
        self.goal.append(np.stack([first.desired_goal, second.desired_goal]))
        self.preference.append(preference)
        self.label_ids.append(label_id)
        self.pair_ids.append(pair_id)
        self.segment_ids.update(s.id for s in (first, second) if s.id is not None)
        self._pair_segments.append({s.id for s in (first, second) if s.id is not None})
        self._answers.append({label_id: preference})
        if pair_id is not None:
            self._entry[pair_id] = len(self) - 1

    def remove(self, label_ids: set[int]) -> int:
        """Drop these labels (undone by their annotators): a pair goes with its last standing answer,
        else its soft label is the mean of the answers left. Returns how many pairs went."""
        for i, answers in enumerate(self._answers):
            if label_ids & answers.keys():
                for label_id in label_ids & answers.keys():
                    del answers[label_id]
                if answers:
                    self.preference[i] = float(np.mean(list(answers.values())))
                    self.label_ids[i] = next(iter(answers))
        keep = [i for i, answers in enumerate(self._answers) if answers]
        dropped = len(self) - len(keep)
        if dropped:
            for items in (self.obs, self.goal, self.achieved, self.subgoals, self.reference, self.preference,
                          self.label_ids, self.pair_ids, self._pair_segments, self._answers):
                items[:] = [items[i] for i in keep]
            self.segment_ids = set().union(*self._pair_segments)
            self._entry = {pair_id: i for i, pair_id in enumerate(self.pair_ids) if pair_id is not None}
        return dropped

    def strict_share(self) -> float:
        """Share of labels that are "left" or "right" (not "equal")."""
        return float(np.mean([p != 0.5 for p in self.preference])) if self.preference else float("nan")

    def batch(self, idx: np.ndarray) -> tuple[np.ndarray, ...]:
        take = lambda items: np.stack([items[i] for i in idx]).astype(np.float32)  # noqa: E731
        preference = np.asarray(self.preference, np.float32)[idx]
        return (take(self.obs), take(self.goal), take(self.achieved), take(self.subgoals), take(self.reference),
                preference)

    def sample(self, batch_size: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        return self.batch(rng.integers(0, len(self), size=batch_size))


def is_held_out(pair_id: int, share: float) -> bool:
    """Whether a labelled pair is kept out of DPO to measure accuracy: a fixed hash of its id, so a
    resumed run splits the stored labels the same way."""
    return (pair_id * 2654435761 % 2**32) / 2**32 < share


def segment_observations(segment: Segment) -> np.ndarray:
    """The higher level's observation s_t at each step of a segment: [state_t, context]."""
    context = np.broadcast_to(segment.context, (segment.num_steps, segment.context.shape[0]))
    return np.concatenate([segment.higher_obs, context], axis=1)


def decision_steps(segment: Segment) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The decisions eq. 15 sums over in a segment, as (observations (N, S + C), achieved goals (N, G)
    when each was taken, choices (N, D), reference log-probabilities (N,)): its L subgoals (N = L),
    or for a segment that carries primitive actions (dpo-flat) its L · k actions, whose uniform
    reference is a constant that cancels between two segments (zeros)."""
    if segment.actions is None:
        reference = segment.behaviour_logp if segment.behaviour_logp is not None else np.zeros(segment.num_steps, np.float32)
        return segment_observations(segment), segment.achieved[:, 0], segment.subgoals, reference
    states = segment.states.reshape(-1, segment.states.shape[-1])
    context = np.broadcast_to(segment.context, (len(states), segment.context.shape[0]))
    actions = segment.actions.reshape(-1, segment.actions.shape[-1])
    achieved = segment.achieved[:, :-1].reshape(-1, segment.achieved.shape[-1])
    return np.concatenate([states, context], axis=1), achieved, actions, np.zeros(len(actions), np.float32)


class Trainer:
    """Owns the environment, both levels, the buffers and the store of one run."""

    def __init__(self, config: TrainConfig, store: Store) -> None:
        self.config = config
        self.task = TASKS[config.env]
        self.store = store
        self.rng = np.random.default_rng(config.seed)
        torch.manual_seed(config.seed)
        if config.torch_threads:
            torch.set_num_threads(config.torch_threads)

        self.env = self.task.make()
        obs, _ = self.env.reset(seed=config.seed)
        unwrapped = self.env.unwrapped
        self.k = self.task.subgoal_period
        self.higher_steps = self.task.horizon // self.k
        obs_dim = obs["observation"].shape[0]
        self.state_dim = obs_dim - self.task.context_dims
        goal_dim = obs["desired_goal"].shape[0]
        action_dim = self.env.action_space.shape[0]
        self.subgoal_low = np.asarray(unwrapped.subgoal_low, np.float32)
        self.subgoal_high = np.asarray(unwrapped.subgoal_high, np.float32)

        self.acts = config.algo in ACTION_LEARNERS  # dpo-flat: a DPO policy over actions, no SAC primitive
        self.trains_lower = config.algo not in NO_SAC_PRIMITIVE  # raps' hand-written primitives; dpo-flat's π acts
        self.subgoals_are_goal = False  # `dipper eval --subgoals goal`: g* in place of the higher level
        # lower level: goal-conditioned SAC with hindsight relabelling (A.2.1); dac's on its
        # discriminator's reward, whose range is not the sparse reward's (no target clamp)
        lower_config = dataclasses.replace(config.lower, target_clip=False) if config.algo == "dac" else config.lower
        self.lower = GoalSAC(obs_dim, goal_dim, action_dim, lower_config, seed=config.seed)
        self.lower_buffer = self._buffer(self.task.episode_steps, action_dim, config.lower)
        # §5: push, pick and place and kitchen give every algorithm one scripted demonstration,
        # stored in the replay buffer and imitated by the lower level (GoalSAC.update's Q-filtered
        # behaviour cloning, on the demonstration's own hindsight-relabelled transitions)
        # (dpo-flat and raps train no SAC primitive to imitate in; dac imitates by its discriminator alone, on every task)
        wants_demo = (self.task.demo and self.trains_lower) or config.algo == "dac"
        try:
            self.demo = record_demo(config.env, config.demo_seed) if wants_demo else None
        except RuntimeError as exc:  # the scripted controller failed from that reset
            raise ConfigError(f"{exc}: pick another --demo-seed") from None
        # --grasped-start: training resets that begin with the block held (the demonstration's state)
        self.grasped_state: np.ndarray | None = None
        if config.grasped_start > 0:
            self.grasped_state = grasped_state(self.demo or record_demo(config.env, config.demo_seed))
        self.demo_buffer: HERBuffer | None = None
        if self.demo is not None:
            self.demo_buffer = self._buffer(self.task.episode_steps, action_dim, config.lower, n_episodes=1)
            goals = np.repeat(self.demo.desired_goal[None], len(self.demo.action), axis=0)
            for buffer in (self.demo_buffer,) if config.algo == "dac" else (self.lower_buffer, self.demo_buffer):
                buffer.store_episode(self.demo.context, self.demo.state, self.demo.achieved, goals, self.demo.action)
            sample = self.demo_buffer.sample(len(self.demo.action), self.rng)
            self.lower.update_normalizers(sample.obs, sample.goal)
        # dac: D(s, g, a) between the demonstration and the replay, its logit SAC's reward (trainer.dac)
        self.discriminator = Discriminator(obs_dim + goal_dim + action_dim, config.lower.hidden, 2) \
            if config.algo == "dac" else None
        if self.discriminator is not None:
            self.discriminator_optimizer = torch.optim.Adam(self.discriminator.parameters(), lr=config.lower.lr_critic)
        # higher level: π_U trained by DIPPER (eq. 15), or by SAC for the HIER baseline
        self.higher_normalizer = Normalizer(obs_dim + goal_dim, eps=config.lower.norm_eps, clip=config.lower.norm_clip)
        # raps: the higher level's action is a primitive and its arguments (trainer.raps), run for k steps
        self.primitives = Primitives(config.env, self.subgoal_low, self.subgoal_high) if config.algo == "raps" else None
        self.selected_policy: torch.nn.Module | None = None  # --dpo-select-every's acting π_U (``acting_policy``)
        if config.algo in SAC_HIGHER:
            higher_dim = goal_dim if self.primitives is None else self.primitives.action_dim
            # hac: Q bounded to [−H, 0] with H the higher level's steps per episode (Levy et al. 2019), so the
            # subgoal-testing penalty −H below is its floor: with the sparse reward's −1/(1−γ) = −50 as the
            # floor, a missed test's −H = −7 on push outvalued every longer plan, and π_U learned to miss
            higher_config = dataclasses.replace(config.lower, q_floor=-float(self.higher_steps)) \
                if config.algo == "hac" else config.lower
            self.higher_sac = GoalSAC(obs_dim, goal_dim, higher_dim, higher_config, seed=config.seed + 1)
            # the higher level's own hindsight goals come from the whole episode (its horizon is H steps)
            self.higher_buffer = self._buffer(self.higher_steps, higher_dim, dataclasses.replace(config.lower, her_window=0))
            # hac: the subgoal-testing penalties, −H (the floor) and no bootstrap
            self.penalties = PenaltyBuffer(max(1, config.lower.buffer_episodes) * self.higher_steps, obs_dim, goal_dim,
                                           goal_dim, penalty=higher_config.floor) if config.algo == "hac" else None
        else:
            # dpo-flat: one π(a | s, g*) over the primitive's action box instead of π_U over subgoals
            box = (-np.ones(action_dim, np.float32), np.ones(action_dim, np.float32)) if self.acts else None
            self.policy = self.new_policy(obs_dim + goal_dim, box)
            self.policy_optimizer = torch.optim.Adam(self.policy.parameters(), lr=config.higher_lr)
            self.lam = 0.0 if config.algo in ("dipper-no-v", *ACTION_LEARNERS) else config.lam
            # π_anchor of the KL term: an EMA of π_U's parameters (only its copy's forward pass is used);
            # dpo-flat's KL is to the uniform policy instead (``SubgoalPolicy.kl_to_uniform``)
            anchored = config.dpo_kl > 0 and not self.acts
            self.anchor_policy = copy.deepcopy(self.policy).requires_grad_(False) if anchored else None
            # --dpo-select-every: the π_U that acts (rollouts, evaluations), chosen on held-out pairs
            selects = config.dpo_select_every > 0 and not self.acts
            self.selected_policy = copy.deepcopy(self.policy).requires_grad_(False) if selects else None
        # --dpo-select-every's figures, in metrics.csv: each π_U's held-out loss at the last comparison
        self.selection = {"acting_held_out_loss": float("nan"), "trained_held_out_loss": float("nan"),
                          "policy_switches": 0}
        # dipper-random: eq. 9's π_ref ∝ exp(m V) on a fixed random V_rand instead of V_L^k (``reference_values``)
        self.random_value = RandomValue(
            obs_dim, self.subgoal_low, self.subgoal_high, config.lower.hidden, config.lower.layers,
            config.lower.gamma, seed=config.seed + 2,
        ) if config.algo == "dipper-random" else None
        self.learns_from_labels = config.algo in LABEL_LEARNERS  # hier, oracle and flat learn nothing from them
        self.pairless = config.algo in PAIRLESS  # flat: no pairs at all, so no twins, branches or segments
        self.preferences = PreferenceDataset()
        self.held_out = PreferenceDataset()  # labelled pairs DPO never trains on (accuracy, ``held_out_accuracy``)
        self.teacher = ScriptedTeacher(config.teacher_model, seed=config.seed) if config.teacher == "scripted" else None

        self.env_steps = 0
        self.episodes = 0
        self.sac_updates = 0
        self.dpo_updates = 0
        self.labels_given = 0  # by the in-process teacher, counted against the budget
        self.last_label_id = 0
        self.labels_seen = 0  # every label read from the store, "skip" included
        self.retracted_label_ids: set[int] = set()  # labels undone in the store, dropped from the datasets
        self.status_dir: Path | None = None  # where poll_labels reports what it read (train() sets it)
        self._polled_at = -float("inf")
        self._demand_seen: dt.datetime | None = None  # the store's last demand (``pairs_wanted``) acted on
        # same-start and branch pairing, people labelling: a pair is wanted now, so this episode's SAC
        # batches stop early (``rush``) and the next rollout, whose segments make the pair, comes at
        # once; the batches cut short are owed and paid in later episodes (``lower_update``)
        self.rush = False
        self.owed_batches = 0
        self.sent_pairs = False  # this process has sent no pairs yet
        # random pairing: segments of the last feedback_every episodes; a segment may appear in
        # several pairs, a pair of segments only once (sent_keys)
        window = self.higher_steps // config.segment_steps() * config.feedback_every
        enough = next(n for n in range(2, 10**6) if n * (n - 1) // 2 >= config.pairs_per_feedback)
        self.candidates: deque[Segment] = deque(maxlen=max(window, enough))
        self.sent_keys: set[tuple[tuple[int, int], tuple[int, int]]] = set()
        self.query_pool: list[tuple[Segment, Segment]] = []  # candidates of --query-ratio not yet decided
        # same-start pairing: the reset seed of the twin being rolled out and its first rollout's segments
        self.twin_seed: int | None = None
        self.twin_grasped = False  # whether that twin starts from self.grasped_state
        self.twin_first: list[Segment] = []
        self.tb = None  # a torch.utils.tensorboard SummaryWriter when train() runs (run_dir/tb)
        self.last_dpo: dict[str, float] = {}
        self.segment_cache: dict[int, Segment] = {}
        self.recent = {name: deque(maxlen=config.log_every) for name in ("success", "subgoal_distance", "tests", "missed_tests")}
        self.last_losses: dict[str, float] = {}
        self.last_eval: dict[str, float] = {}

    def plan_value(self) -> SharedValue:
        """``--higher-plan-value``: the primitive's V_L^k(s, g)·(1 − γ), read live by π_U's cell network."""
        return SharedValue(self.lower.value, 1.0 - self.config.lower.gamma)

    def new_policy(self, input_dim: int, box: tuple[np.ndarray, np.ndarray] | None = None) -> SubgoalPolicy:
        """π_U as ``--higher-hidden``, ``--higher-layers``, ``--higher-arch`` and ``--higher-init-log-std`` make it,
        over the subgoal box, or over ``box`` (dpo-flat: the action box)."""
        config, unwrapped = self.config, self.env.unwrapped
        encoder = planner = None
        grid = (unwrapped.maze.shape, unwrapped.grid_origin, unwrapped.cell_size, self.state_dim) if config.env == "maze" else None
        if config.higher_arch == "conv":
            encoder = MazeEncoder(*grid)
        if config.higher_arch == "plan":
            planner = MazePlanner(*grid, goal_bonus=config.higher_goal_bonus, straight_line=config.higher_plan_straight,
                                  reach=config.higher_plan_reach, value=self.plan_value() if config.higher_plan_value else None)
        low, high = box or (self.subgoal_low, self.subgoal_high)
        return SubgoalPolicy(input_dim, low, high, config.higher_hidden, config.higher_layers,
                             init_log_std=config.higher_init_log_std, encoder=encoder, planner=planner)

    def _buffer(self, horizon: int, action_dim: int, sac: SACConfig, n_episodes: int | None = None) -> HERBuffer:
        goal_dim = self.subgoal_low.shape[0]
        return HERBuffer(
            n_episodes=n_episodes or max(1, sac.buffer_episodes),
            horizon=horizon,
            state_dim=self.state_dim,
            context_dim=self.task.context_dims,
            goal_dim=goal_dim,
            action_dim=action_dim,
            replay_k=sac.replay_k,
            distance_threshold=sac.distance_threshold,
            future_window=sac.her_window,
        )

    # -- acting -----------------------------------------------------------------------------------
    def higher_inputs(self, obs: np.ndarray | torch.Tensor, goal: np.ndarray | torch.Tensor) -> torch.Tensor:
        x = torch.cat([torch.as_tensor(obs, dtype=torch.float32), torch.as_tensor(goal, dtype=torch.float32)], -1)
        if self.config.higher_arch in ("conv", "plan"):  # MazeEncoder/MazePlanner read the raw grid and positions beside
            return torch.cat([self.higher_normalizer.normalize(x), x], -1)
        return self.higher_normalizer.normalize(x)

    def anchor(self, goal: np.ndarray, achieved: np.ndarray) -> np.ndarray | None:
        """The point subgoals are proposed as offsets from (``--subgoal-anchor``; none for dpo-flat's actions)."""
        if self.acts:
            return None
        return {"goal": goal, "state": achieved, "none": None}[self.config.subgoal_anchor]

    def hier_subgoal(self, action: np.ndarray, achieved: np.ndarray) -> np.ndarray:
        """HIER's subgoal for its SAC action in [-1, 1]: an offset from the achieved goal with
        ``--subgoal-anchor state``, else a point of the box (low + (a + 1) · half).

        Never an offset from g*: hindsight replaces g* in 80 % of HIER's samples while the stored
        action stays, so an offset from the replaced goal would mean another subgoal than the one
        the primitive chased. The subgoal depends only on the action and the achieved goal, which
        relabelling leaves alone (``tests/test_train.py``).
        """
        half = (self.subgoal_high - self.subgoal_low) / 2
        base = achieved if self.config.subgoal_anchor == "state" else self.subgoal_low + half
        return np.clip(base + action * half, self.subgoal_low, self.subgoal_high).astype(np.float32)

    def hier_action(self, subgoal: np.ndarray, achieved: np.ndarray) -> np.ndarray:
        """The SAC action in [-1, 1] whose ``hier_subgoal`` is ``subgoal`` (clipped to the box): HAC's
        hindsight action, the subgoal replaced by the goal the primitive reached."""
        half = (self.subgoal_high - self.subgoal_low) / 2
        base = achieved if self.config.subgoal_anchor == "state" else self.subgoal_low + half
        return np.clip((subgoal - base) / half, -1.0, 1.0).astype(np.float32)

    def propose_subgoal(self, obs: dict[str, np.ndarray], explore: bool, env=None,
                        widen: float = 0.0, near: int = 0) -> tuple[np.ndarray, np.ndarray, float]:
        """g_t ~ π_U(·|s_t, g*): the subgoal, HIER's SAC action in [-1, 1] and log π_U(g_t) (0 for HIER).
        ``widen`` draws DIPPER's subgoal with log σ raised by that much, ``near`` (plan) among the cells
        within that many maze steps of the gripper; either way its log π_U stays π_U's own.

        ``--algo oracle`` (maze) proposes ``env``'s waypoint ORACLE_CELLS cells ahead on a shortest path;
        ``--algo flat``, ``dac`` and ``dpo-flat`` have no higher level: the primitive (dpo-flat: its π)
        always chases g* (clipped to the box); so does every algo's while ``subgoals_are_goal`` (`dipper
        eval --subgoals goal`)."""
        goal = obs["desired_goal"]
        if self.config.algo in ("flat", "dac", *ACTION_LEARNERS) or self.subgoals_are_goal:
            subgoal = np.clip(goal, self.subgoal_low, self.subgoal_high).astype(np.float32)
            return subgoal, np.zeros_like(subgoal), 0.0
        if self.config.algo == "oracle":
            waypoint = self.oracle_subgoal(obs, env or self.env)
            return waypoint, np.zeros_like(waypoint), 0.0
        if self.config.algo in SAC_HIGHER:
            action = self.higher_sac.act(obs["observation"], goal, explore=explore).astype(np.float32)
            if self.primitives is not None:  # raps: where the primitive aims stands for its subgoal
                return self.primitives.target(action, obs), action, 0.0
            return self.hier_subgoal(action, obs["achieved_goal"]), action, 0.0
        anchor = self.anchor(goal, obs["achieved_goal"])
        anchor_t = None if anchor is None else torch.as_tensor(anchor, dtype=torch.float32)
        with torch.no_grad():
            inputs = self.higher_inputs(obs["observation"], goal)
            policy = self.acting_policy
            subgoal = policy.sample(inputs, anchor_t, deterministic=not explore, widen=widen, near=near)
            logp = float(policy.log_prob(inputs, subgoal, anchor_t))
        subgoal = subgoal.numpy()
        return subgoal, np.zeros_like(subgoal), logp

    def oracle_subgoal(self, obs: dict, env) -> np.ndarray:
        """``--algo oracle`` (maze): ``env``'s waypoint ORACLE_CELLS cells ahead on a shortest path to
        the goal, in the subgoal box."""
        waypoint = env.unwrapped.waypoint(obs["achieved_goal"], ORACLE_CELLS).astype(np.float32)
        return np.clip(waypoint, self.subgoal_low, self.subgoal_high)

    def chase(self, env, obs: dict, subgoal: np.ndarray, explore: bool, raw: bool = False,
              primitive: np.ndarray | None = None) -> tuple[dict, dict, list]:
        """k primitive actions toward ``subgoal``: the last observation and info, and per action
        (state, achieved goal, action, physics state) after it. ``raw`` steps the unwrapped env, so
        the time limit does not count the steps (a branch). With ``primitive`` (raps) the actions
        are that primitive's controller's."""
        step = env.unwrapped.step if raw else env.step
        info: dict = {"is_success": False}
        trace = []
        if primitive is not None:
            self.primitives.begin(env, obs, primitive)
        for _ in range(self.k):
            if primitive is not None:
                action = self.primitives.act(env, obs)
            elif self.acts:
                action = self.flat_action(obs, explore)
            else:
                action = self.lower.act(obs["observation"], subgoal, explore=explore)
            obs, _, _, _, info = step(action)
            trace.append((obs["observation"][: self.state_dim], obs["achieved_goal"], action,
                          env.unwrapped.get_replay_state()))
        return obs, info, trace

    def flat_action(self, obs: dict, explore: bool) -> np.ndarray:
        """dpo-flat: a ~ π(·|s, g*), its mean when not exploring."""
        with torch.no_grad():
            inputs = self.higher_inputs(obs["observation"], obs["desired_goal"])
            return self.policy.sample(inputs, deterministic=not explore).numpy()

    def branch(self, env, obs: dict, step: int, noise_seed: int | None, tried: list[np.ndarray] = (),
               own: tuple[np.ndarray, float] | None = None) -> Branch:
        """Branch pairing: draw another subgoal at ``obs`` (higher-level step ``step``; log σ raised by
        ``--branch-widen``; with ``--branch-near`` among the cells near the gripper), chase it for k steps from here and put the physics state back. Its
        stored log-probability is π_U's own, DPO's reference (the policy that collected the pair).
        With the plan π_U the draw avoids the cells of the subgoals ``tried`` at this step (the
        episode's own, the other ``--branch-candidates``; up to 20 redraws), so no pair compares a
        cell with itself. ``own`` (subgoal, log-probability) chases that subgoal instead of a draw
        (``--twin-noise mean``: the episode's own subgoal, chased as the branches are). With
        ``--twin-noise mean`` the chase follows the primitive's mean action."""
        unwrapped = env.unwrapped
        saved = unwrapped.get_replay_state()
        if own is not None:
            subgoal, logp = own
        else:
            for _ in range(20):
                subgoal, _, logp = self.propose_subgoal(obs, True, env=env, widen=self.config.branch_widen,
                                                        near=self.config.branch_near)
                if not self.same_cell(env, subgoal, tried):
                    break
        with self.noise(noise_seed):
            _, _, trace = self.chase(env, obs, subgoal, explore=self.config.twin_noise != "mean", raw=True)
        unwrapped.set_replay_state(obs["observation"][self.state_dim :], obs["desired_goal"], saved)
        return Branch(step=step, subgoal=subgoal, behaviour_logp=logp,
                      achieved=np.asarray([obs["achieved_goal"], *(t[1] for t in trace)], np.float32),
                      replay_states=np.asarray([saved, *(t[3] for t in trace)], np.float32))

    def same_cell(self, env, subgoal: np.ndarray, tried: list[np.ndarray]) -> bool:
        """Plan π_U: whether ``subgoal`` lies in the maze cell of one of ``tried`` (never, for other π_U)."""
        if self.config.higher_arch != "plan" or not tried:
            return False
        cell = env.unwrapped.point_cell
        return any(np.array_equal(cell(subgoal), cell(other)) for other in tried)

    def noise(self, seed: int | None):
        """The primitive's exploration noise drawn from ``seed`` (common random numbers), or as usual."""
        return contextlib.nullcontext() if seed is None else self.lower.acting_noise(seed)

    def run_episode(self, env, obs: dict, explore: bool, explore_subgoals: set[int] | None = None,
                    branch_steps: set[int] | None = None) -> Episode:
        """One hierarchical rollout: a subgoal every k steps, k primitive actions toward it.

        ``explore`` draws the primitive's actions and the subgoals with exploration noise;
        ``explore_subgoals`` (higher-level step indices) restricts the subgoals drawn from π_U to
        those steps, the others being π_U's mean. At each of ``branch_steps`` (branch pairing) the
        episode's own subgoal is proposed, then ``--branch-candidates`` others are tried from the same
        state (``Trainer.branch``) before the episode chases its own; with ``--twin-noise common`` all
        chases of that step get the same primitive noise; with ``--twin-noise mean`` the own subgoal is
        first chased from there as a branch too (the pair's side), and every branch chase follows the
        primitive's mean, while the episode's own chase keeps its exploration noise (it is replay)."""
        unwrapped = env.unwrapped
        goal = obs["desired_goal"].copy()
        context = obs["observation"][self.state_dim :].copy()
        states, achieved, actions, replay = [obs["observation"][: self.state_dim]], [obs["achieved_goal"]], [], []
        replay.append(unwrapped.get_replay_state())
        subgoals, higher_actions, logps, branches, missed, tests = [], [], [], [], [], 0
        info = {"is_success": False}
        if self.primitives is not None:
            self.primitives.reset(env)
        for step in range(self.higher_steps):
            # hac's subgoal testing: this subgoal is chased without the primitive's exploration noise
            tested = explore and self.config.algo == "hac" and self.rng.random() < self.config.hac_test_share
            tests += tested
            explore_here = explore and (explore_subgoals is None or step in explore_subgoals)
            noise_seed = None
            subgoal, higher_action, logp = self.propose_subgoal(obs, explore_here, env=env)
            if branch_steps and step in branch_steps:
                common = self.config.twin_noise == "common"
                noise_seed = int(self.rng.integers(2**31)) if common else None
                tried = [subgoal]
                if self.config.twin_noise == "mean":  # the pair's own side, chased as its branches are
                    branches.append(self.branch(env, obs, step, None, own=(subgoal, logp)))
                for _ in range(self.config.branch_candidates):
                    branches.append(self.branch(env, obs, step, noise_seed, tried=tried))
                    tried.append(branches[-1].subgoal)
            subgoals.append(subgoal)
            higher_actions.append(higher_action)
            logps.append(logp)
            self.poll_labels()
            with self.noise(noise_seed):
                obs, info, trace = self.chase(env, obs, subgoal, explore and not tested,
                                              primitive=higher_action if self.primitives is not None else None)
            if tested and np.linalg.norm(obs["achieved_goal"] - subgoal) > self.config.lower.distance_threshold:
                missed.append(step)
            for state, reached, action, physics in trace:
                states.append(state)
                achieved.append(reached)
                actions.append(action)
                replay.append(physics)
        return Episode(
            context=context,
            desired_goal=goal,
            state=np.asarray(states, np.float32),
            achieved=np.asarray(achieved, np.float32),
            action=np.asarray(actions, np.float32),
            replay_states=np.asarray(replay, np.float32),
            subgoals=np.asarray(subgoals, np.float32),
            higher_actions=np.asarray(higher_actions, np.float32),
            behaviour_logp=np.asarray(logps, np.float32),
            success=bool(info["is_success"]),
            branches=branches,
            missed_tests=missed,
            tests=tests,
        )

    # -- preference data --------------------------------------------------------------------------
    def cut_segments(self, episode: Episode) -> list[Segment]:
        """Non-overlapping segments of ``segment_length`` higher-level steps, with the teacher's measure."""
        k, length = self.k, self.config.segment_steps()
        windows = np.arange(self.higher_steps)[:, None] * k + np.arange(k + 1)  # (H, k + 1) step indices
        segments = []
        for start in range(0, self.higher_steps - length + 1, length):
            steps = slice(start, start + length)
            segments.append(self.segment(episode, start, episode.subgoals[steps], episode.achieved[windows[steps]],
                                         episode.replay_states[windows[steps]], episode.behaviour_logp[steps]))
        return segments

    def branch_segments(self, episode: Episode) -> list[Segment]:
        """Branch pairing: each branch as a one-step segment; it starts from the same state as the
        episode's own step there (``cut_segments``' segment of that step), its pair."""
        return [self.segment(episode, b.step, b.subgoal[None], b.achieved[None], b.replay_states[None],
                             np.array([b.behaviour_logp], np.float32)) for b in episode.branches]

    def segment(self, episode: Episode, start: int, subgoals: np.ndarray, achieved: np.ndarray,
                replay_states: np.ndarray, behaviour_logp: np.ndarray) -> Segment:
        """The segment of ``episode`` from higher-level step ``start`` with these L subgoals, achieved
        goals (L, k + 1, G), physics states (L, k + 1, Q) and behaviour log-probabilities (L,)."""
        length = len(subgoals)
        steps = slice(start * self.k, (start + length) * self.k)  # dpo-flat: every primitive step's state and action
        states, actions = (episode.state[steps], episode.action[steps]) if self.acts else (None, None)
        return Segment(
            env=self.config.env,
            episode=self.episodes,
            start_step=start,
            desired_goal=episode.desired_goal,
            higher_obs=episode.state[start * self.k : (start + length) * self.k : self.k],
            subgoals=subgoals,
            achieved=achieved,
            replay_states=replay_states,
            step_rewards=self.task.progress(self.env, achieved).astype(np.float32),  # env holds this maze and goal
            context=episode.context,
            behaviour_logp=None if self.config.algo in SAC_HIGHER else behaviour_logp,
            states=None if states is None else states.reshape(length, self.k, -1),
            actions=None if actions is None else actions.reshape(length, self.k, -1),
        )

    def select_queries(self, pairs: list[tuple[Segment, Segment]]) -> list[tuple[Segment, Segment]]:
        """Label efficiency (``--query-ratio`` C, ``--query-selection``): the candidate pairs wait in
        a pool; each time it holds C of them, one is picked to be sent (at random, or the one whose
        implied preference under the current π_U is nearest 0.5) and the other C − 1 are dropped.
        With C = 1 every pair is sent."""
        ratio = self.config.query_ratio
        if ratio <= 1:
            return pairs
        self.query_pool.extend(pairs)
        picks = len(self.query_pool) // ratio
        if picks == 0:
            return []
        window, self.query_pool = self.query_pool[: picks * ratio], self.query_pool[picks * ratio :]
        chosen = []
        for start in range(0, len(window), ratio):
            group = window[start : start + ratio]
            if self.config.query_selection == "uncertain":
                chosen.append(group[int(np.argmin(np.abs(self.candidate_logits(group))))])
            else:
                chosen.append(group[int(self.rng.integers(len(group)))])
        return chosen

    def candidate_logits(self, pairs: list[tuple[Segment, Segment]]) -> np.ndarray:
        """z of eq. 15 (``implied_logits``) for unlabelled pairs: σ(z) is π_U's P(first preferred)."""
        candidates = PreferenceDataset()
        for first, second in pairs:
            candidates.add(first, second, 0.5)
        return self.implied_logits(candidates.batch(np.arange(len(candidates)))).numpy()

    def send_pairs(self, pairs: list[tuple[Segment, Segment]]) -> None:
        """Store pairs (and their segments not stored yet), those ``select_queries`` keeps; a
        scripted teacher labels them at once, within its budget. For people (no teacher), the
        waiting pairs beyond the ``max_pairs_waiting`` newest are retired (``Store.retire_waiting``)."""
        pairs = self.select_queries(pairs)
        if not pairs:
            return
        fresh = list({id(s): s for pair in pairs for s in pair if s.id is None}.values())
        self.store.add_segments(fresh)
        self.segment_cache.update({s.id: s for s in fresh})
        pair_ids = self.store.add_pairs([(a.id, b.id) for a, b in pairs])
        self.sent_pairs, self.rush = True, False
        if self.teacher is None:
            if self.config.max_pairs_waiting:
                self.store.retire_waiting(keep=self.config.max_pairs_waiting)
            return
        for pair_id, (left, right) in zip(pair_ids, pairs):
            if self.labels_given >= self.config.label_budget:
                break
            self.store.add_label(pair_id, TEACHER_NAME, self.teacher.label(left.step_rewards, right.step_rewards))
            self.labels_given += 1

    def feedback_round(self, on_demand: bool = False) -> None:
        """Random pairing: distinct pairs of recent segments, none sent before; the first round
        waits until the segments at hand make ``pairs_per_feedback`` distinct pairs (``on_demand``,
        an annotator waiting: as many as there are, from two segments on)."""
        n, wanted = len(self.candidates), self.config.pairs_per_feedback
        if n * (n - 1) // 2 < (1 if on_demand else wanted):
            return
        key = lambda s: (s.episode, s.start_step)  # noqa: E731  (unique per segment of this process)
        unsent = [(i, j) for i in range(n) for j in range(i + 1, n)
                  if frozenset((key(self.candidates[i]), key(self.candidates[j]))) not in self.sent_keys]
        if not unsent:
            return
        picks = [unsent[c] for c in self.rng.choice(len(unsent), size=min(wanted, len(unsent)), replace=False)]
        pairs = [(self.candidates[i], self.candidates[j]) if self.rng.random() < 0.5
                 else (self.candidates[j], self.candidates[i]) for i, j in picks]
        self.sent_keys.update(frozenset((key(a), key(b))) for a, b in pairs)
        self.send_pairs(pairs)

    def ingest_labels(self) -> int:
        """Fold every label stored since the last call into the DPO dataset ("skip" is dropped), and
        drop the labels their annotators undid since (``Store.retract_label``) from it and from ``held_out``.

        A ``holdout_share`` of labelled pairs (a fixed hash of the pair id) goes to ``held_out``
        instead, and so does every later pair that shares a segment with one of them: no held-out
        segment is ever in a training pair. A pair that would join the two sets goes to neither.
        """
        undone = self.store.retracted_label_ids() - self.retracted_label_ids
        if undone:
            self.retracted_label_ids |= undone
            self.preferences.remove(undone)
            self.held_out.remove(undone)
        labels = self.store.label_records(self.last_label_id)
        self.labels_seen += len(labels)
        for label in labels:
            self.last_label_id = label.id
            if label.p_left is None:
                continue
            ids = {label.segment_1_id, label.segment_2_id}
            in_train, in_held = bool(ids & self.preferences.segment_ids), bool(ids & self.held_out.segment_ids)
            if in_train and in_held:
                continue
            first, second = (self._segment(i) for i in (label.segment_1_id, label.segment_2_id))
            if in_held or (not in_train and is_held_out(label.pair_id, self.config.holdout_share)):
                self.held_out.add(first, second, label.p_left, label.id, label.pair_id)
            else:
                self.preferences.add(first, second, label.p_left, label.id, label.pair_id)
        return len(labels) + len(undone)

    def poll_labels(self) -> None:
        """``ingest_labels`` at most every ``LABEL_POLL_SECONDS``, called mid-episode (each subgoal,
        each SAC update): a label is in the DPO dataset well within 2 s of its 201, however long an
        episode takes, and ``status.json``'s ``last_label_id`` says so."""
        now = time.monotonic()
        if now - self._polled_at < LABEL_POLL_SECONDS:
            return
        self._polled_at = now
        if self.ingest_labels() and self.status_dir is not None:
            self.write_status(self.status_dir)
        if not self.rush and self.pairs_wanted():
            if self.config.pairing == "random":
                self.feedback_round(on_demand=True)
            else:
                self.rush = True  # the pair needs a rollout, which comes once this episode's updates stop

    def pairs_wanted(self) -> bool:
        """Pairs on demand (labels from people): True when an annotator got no pair since the last
        time this said so (``Store.want_pairs``, a 204 of ``GET /api/pairs/next``), or fewer pairs wait
        for a first answer than one round makes (random pairing: ``pairs_per_feedback``; same-start
        and branch pairing: none waits, once anyone has asked, so a run nobody labels trains as ever)."""
        no_branches = self.config.pairing == "branch" and not self.learns_from_labels  # no pairs to make
        if self.teacher is not None or self.pairless or no_branches:
            return False
        wanted = self.store.pairs_wanted_at()
        if wanted is not None and wanted != self._demand_seen:
            self._demand_seen = wanted
            return True
        if self.config.pairing == "random":
            return self.store.pairs_waiting() < self.config.pairs_per_feedback
        return wanted is not None and self.store.pairs_waiting() == 0

    def _segment(self, segment_id: int) -> Segment:
        if segment_id not in self.segment_cache:
            self.segment_cache[segment_id] = self.store.segment(segment_id)
        return self.segment_cache[segment_id]

    # -- learning ---------------------------------------------------------------------------------
    def lower_update(self) -> dict[str, float]:
        """SAC on the primitive's hindsight-relabelled transitions (Algorithm 1, lines 7–9, 15–18):
        ``n_batches`` batches, and while nobody waits for a pair up to as many again of those owed
        (``rush``: a person waits, the rest of this episode's batches are owed instead, as long as no
        more than ``max_owed_episodes`` × ``n_batches`` are owed; past that they run as ever)."""
        losses: dict[str, float] = {}
        if not self.trains_lower:  # dpo-flat's π learns from labels alone; raps runs hand-written primitives
            return losses
        repaid = 0 if self.rush else min(self.owed_batches, self.config.n_batches)
        self.owed_batches -= repaid
        batches = self.config.n_batches + repaid
        done = 0
        while done < batches:
            self.poll_labels()
            if self.rush:
                room = self.config.max_owed_episodes * self.config.n_batches - self.owed_batches
                put_off = min(batches - done, max(0, room))
                self.owed_batches += put_off
                batches -= put_off
                if done == batches:
                    break
            batch = self.lower_buffer.sample(self.config.lower.batch_size, self.rng)
            if self.discriminator is not None:  # dac: the discriminator's reward, not the environment's
                batch, stats = self.discriminator_step(batch)
                losses = {**self.lower.update(batch), **stats}
            else:
                demo = None if self.demo_buffer is None else self.demo_buffer.sample(self.config.lower.demo_batch_size, self.rng)
                losses = self.lower.update(batch, demo)
            self.sac_updates += 1
            done += 1
        if self.discriminator is not None and self.tb is not None:  # D's figures, once an episode
            for name, value in losses.items():
                if name.startswith("discriminator_"):
                    self.tb.add_scalar(f"dac/{name.removeprefix('discriminator_')}", value, self.sac_updates)
        return {f"lower_{name}": value for name, value in losses.items()}

    def discriminator_step(self, batch: Transition) -> tuple[Transition, dict[str, float]]:
        """dac: one step of D on a demonstration batch against ``batch`` (same size, same relabelling),
        and ``batch`` with D's reward log D − log(1 − D) in place of the environment's."""
        expert = self.demo_buffer.sample(len(batch.reward), self.rng)
        agent = self.lower.transition_inputs(batch)
        loss, stats = self.discriminator.loss(self.lower.transition_inputs(expert), agent)
        self.discriminator_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.discriminator_optimizer.step()
        reward = self.discriminator.reward(agent)
        stats["reward"] = float(reward.mean())
        return batch._replace(reward=reward.numpy()), {f"discriminator_{k}": v for k, v in stats.items()}

    def dpo_allowance(self) -> int:
        """DPO steps the training labels read so far still pay for (``dpo_steps_per_label`` each)."""
        return max(0, int(len(self.preferences) * self.config.dpo_steps_per_label) - self.dpo_updates)

    def signed_lam(self) -> float:
        """λ as it enters the logit: eq. 15's +λ, or −λ for ``dipper-feasible`` and ``dipper-random``
        (π_ref ∝ exp(m V), eq. 9; ``trainer.losses.preference_logit`` says why the two differ)."""
        return -self.lam if self.config.algo in ("dipper-feasible", "dipper-random") else self.lam

    def reference_values(self, flat_obs: torch.Tensor, subgoals: torch.Tensor) -> torch.Tensor:
        """The V of eq. 9's reference π_ref ∝ exp(m V), as it enters eq. 15's λΔV term, for (N, S)
        observations and (N, G) subgoals: the primitive's V_L^k(s, g), or for ``dipper-random`` the
        fixed random V_rand(s, g) (``trainer.higher.RandomValue``, in the same range [−1/(1−γ), 0]
        and with the same sign convention as ``dipper-feasible``, −λΔV). No gradient either way:
        eq. 15 uses V as a constant weight."""
        with torch.no_grad():
            if self.acts:  # dpo-flat: λ = 0, no primitive to ask
                return torch.zeros(len(flat_obs))
            if self.random_value is not None:
                return self.random_value(flat_obs, subgoals)
            return self.lower.value(flat_obs, subgoals)

    def dpo_forward(self, batch: tuple[np.ndarray, ...], policy: torch.nn.Module | None = None) -> dict[str, torch.Tensor]:
        """π_U's (or ``policy``'s) log-probabilities, V_L^k and the reference of a batch of labelled
        pairs (eq. 15's inputs)."""
        obs, goal, achieved, subgoals, reference, preference = batch
        size, _, length, obs_dim = obs.shape
        goal = np.repeat(goal[:, :, None, :], length, axis=2)  # g* at every step: (B, 2, L, G)
        inputs = self.higher_inputs(obs, goal)  # (B, 2, L, D)
        anchor = self.anchor(goal, achieved)
        anchor = None if anchor is None else torch.as_tensor(anchor)
        subgoals_t = torch.as_tensor(subgoals)
        flat_obs = torch.as_tensor(obs).reshape(-1, obs_dim)
        # eq. 15: V_L^k(s_t, g_t) (V_rand for dipper-random) is a constant weight, not a gradient path
        values = self.reference_values(flat_obs, subgoals_t.reshape(-1, subgoals.shape[-1])).reshape(size, 2, length)
        return {
            "inputs": inputs, "anchor": anchor, "flat_obs": flat_obs,
            "logp": (policy or self.policy).log_prob(inputs, subgoals_t, anchor),  # (B, 2, L)
            "values": values,
            "reference": torch.as_tensor(reference) if self.config.dpo_reference == "behaviour" else None,
            "preference": torch.as_tensor(preference),
        }

    def implied_logits(self, batch: tuple[np.ndarray, ...]) -> torch.Tensor:
        """z of eq. 15 per pair as the current π_U and V_L^k see it, σ(z) = P(segment 1 preferred),
        without the reference: with the behaviour policy as reference, a pair the current π_U drew
        itself would get z = λΔV whatever π_U has learned, so accuracy asks instead whether π_U now
        finds the preferred segment's subgoals likelier."""
        with torch.no_grad():
            f = self.dpo_forward(batch)
            return preference_logit(f["logp"][:, 0], f["logp"][:, 1], f["values"][:, 0], f["values"][:, 1],
                                    self.config.alpha, self.signed_lam())

    def implied_agreement(self, data: PreferenceDataset) -> dict[str, float]:
        """Share of ``data``'s strict labels whose side each part of eq. 15's logit z picks (NaN
        without any): ``policy`` α Σ Δlog π_U (what π_U itself has learned to prefer), ``fitted``
        α Σ (Δlog π_U − Δlog π_ref) (the part DPO fits; = ``policy`` without a stored reference),
        ``value`` the signed λ Σ ΔV_L^k, and ``both`` policy + value (``implied_logits``). High
        ``fitted`` on training pairs with ``policy`` near 0.5 on held-out ones is memorisation."""
        preference = np.asarray(data.preference)
        strict = np.flatnonzero(preference != 0.5)
        if len(strict) == 0:
            return dict.fromkeys(("policy", "fitted", "value", "both"), float("nan"))
        with torch.no_grad():
            f = self.dpo_forward(data.batch(strict))
            policy = (self.config.alpha * (f["logp"][:, 0] - f["logp"][:, 1])).sum(1).numpy()
            value = (self.signed_lam() * (f["values"][:, 0] - f["values"][:, 1])).sum(1).numpy()
            ref = f["reference"]
            fitted = policy if ref is None else policy - (self.config.alpha * (ref[:, 0] - ref[:, 1])).sum(1).numpy()
        left = preference[strict] > 0.5
        return {name: float(np.mean((z > 0) == left))
                for name, z in (("policy", policy), ("fitted", fitted), ("value", value), ("both", policy + value))}

    @property
    def acting_policy(self) -> torch.nn.Module:
        """The π_U that proposes the rollouts' and evaluations' subgoals: the trained one, or with
        ``--dpo-select-every`` the one the held-out pairs chose (``select_policy``)."""
        return self.policy if self.selected_policy is None else self.selected_policy

    def held_out_loss(self, policy: torch.nn.Module) -> float:
        """Eq. 15's loss (with DPO's reference, as trained) of ``policy`` on the held-out pairs."""
        with torch.no_grad():
            f = self.dpo_forward(self.held_out.batch(np.arange(len(self.held_out))), policy)
            return float(self.eq15_loss(f, f["preference"]))

    def eq15_loss(self, f: dict[str, torch.Tensor], preference: torch.Tensor) -> torch.Tensor:
        """Eq. 15's loss on ``dpo_forward``'s outputs ``f`` against ``preference``, with DPO's reference."""
        logp, values, ref = f["logp"], f["values"], f["reference"]
        return dipper_loss(logp[:, 0], logp[:, 1], values[:, 0], values[:, 1], preference, self.config.alpha,
                           self.signed_lam(), *((None, None) if ref is None else (ref[:, 0], ref[:, 1])))

    def select_policy(self) -> None:
        """``--dpo-select-every``: the trained π_U becomes the acting one if its held-out loss is lower
        (validation-based model selection: the held-out pairs are in no DPO batch)."""
        if len(self.held_out) == 0:
            return
        trained, acting = self.held_out_loss(self.policy), self.held_out_loss(self.acting_policy)
        if trained < acting:
            self.selected_policy.load_state_dict(self.policy.state_dict())
            self.selection["policy_switches"] += 1
            acting = trained
        self.selection.update(acting_held_out_loss=acting, trained_held_out_loss=trained)

    def held_out_accuracy(self) -> float:
        """Share of strict held-out labels whose side π_U's implied preference σ(Σ αΔlog π_U ± λΔV)
        picks (NaN without any)."""
        return self.implied_agreement(self.held_out)["both"]

    def dpo_step(self) -> dict[str, float]:
        """One gradient step of eq. 15 (+ the feasibility term −λ E_{π_U} V_L^k for ``dipper-reparam``,
        + α_KL · KL(π_U ‖ π_anchor) with ``--dpo-kl``), with the figures a researcher watches."""
        f = self.dpo_forward(self.preferences.sample(self.config.higher_batch_size, self.rng))
        eps = self.config.label_smoothing  # conservative DPO: 1 → 1 − ε, 0 → ε, 0.5 stays
        preference = eps + (1 - 2 * eps) * f["preference"]
        terms = {"dpo": self.eq15_loss(f, preference)}
        _, log_std = self.policy.gaussian(f["inputs"], f["anchor"])
        if self.config.algo == "dipper-reparam":  # eq. 10's λ E_{π_U} V_L^k (a draw; the plan π_U: exact)
            inputs, obs = f["inputs"], f["flat_obs"]
            if self.policy.planner is not None:  # V_L^k of every cell of a state costs ~100 critic rows:
                rows = self.rng.choice(len(obs), min(PLAN_FEASIBILITY_STATES, len(obs)), replace=False)
                inputs, obs = inputs.reshape(len(obs), -1)[rows], obs[rows]  # the mean over a subsample
            expected = self.policy.expected_value(inputs, obs, self.lower.value, f["anchor"])
            terms["feasibility"] = feasibility_loss(expected, self.lam)
        if self.anchor_policy is not None:  # the anchor's parameters take no gradient
            terms["kl"] = self.config.dpo_kl * self.policy.kl(self.anchor_policy, f["inputs"], f["anchor"]).mean()
        elif self.acts and self.config.dpo_kl > 0:  # dpo-flat: eq. 5's KL to the uniform reference, −H(π) + const
            terms["kl"] = self.config.dpo_kl * self.policy.kl_to_uniform(f["inputs"]).mean()
        params = list(self.policy.parameters())
        grads = {name: torch.autograd.grad(term, params, retain_graph=True, allow_unused=True)
                 for name, term in terms.items()}
        stats = {f"{name}_loss": float(term.detach()) for name, term in terms.items()}
        for name, grad in grads.items():
            stats[f"{name}_grad_norm"] = float(torch.sqrt(sum((g**2).sum() for g in grad if g is not None)))
        self.policy_optimizer.zero_grad(set_to_none=True)
        for i, param in enumerate(params):
            parts = [grad[i] for grad in grads.values() if grad[i] is not None]
            param.grad = sum(parts) if parts else None
        self.policy_optimizer.step()
        if self.anchor_policy is not None:
            with torch.no_grad():
                for target, source in zip(self.anchor_policy.parameters(), params):
                    target.lerp_(source, self.config.dpo_anchor_tau)
        with torch.no_grad():
            subgoal = self.policy.sample(f["inputs"], f["anchor"], deterministic=True)
            stats["policy_value"] = float("nan") if self.acts else float(
                self.lower.value(f["flat_obs"], subgoal.reshape(-1, subgoal.shape[-1])).mean())
        stats["log_std"] = float(log_std.detach().mean())
        stats["higher_loss"] = sum(stats[f"{name}_loss"] for name in terms)
        stats["strict_share"] = self.preferences.strict_share()
        self.dpo_updates += 1
        if self.tb is not None:
            for name, value in stats.items():
                self.tb.add_scalar(f"dpo/{name}", value, self.dpo_updates)
        return stats

    def higher_update(self) -> dict[str, float]:
        """DIPPER on labelled pairs (Algorithm 1, lines 10–14, eq. 15), or SAC for HIER.

        At most ``higher_updates`` DPO steps per episode, and (``dpo_steps_per_label`` > 0) only as
        many as the labels read so far pay for: with no new labels the higher level stops moving.
        """
        if self.config.algo in SAC_HIGHER:
            losses: dict[str, float] = {}
            for _ in range(self.config.higher_updates):
                losses = self.higher_sac.update(self.higher_batch(self.config.lower.batch_size))
            return {f"higher_{name}": value for name, value in losses.items()}
        if len(self.preferences) == 0 or not self.learns_from_labels:
            return {}
        steps = self.config.higher_updates
        if self.config.dpo_steps_per_label > 0:
            steps = min(steps, self.dpo_allowance())
        for _ in range(steps):
            self.last_dpo = self.dpo_step()
            if self.selected_policy is not None and self.dpo_updates % self.config.dpo_select_every == 0:
                self.select_policy()
        return {"higher_loss": self.last_dpo["higher_loss"]} if steps else {}

    def higher_batch(self, size: int) -> Transition:
        """HIER's and HAC's higher-level SAC batch: hindsight-relabelled transitions, and for hac its
        subgoal-testing penalties in proportion to their share of all higher-level transitions (one
        replay, as HAC keeps them)."""
        share = self.penalty_share()
        tested = int(self.rng.binomial(size, share)) if share else 0
        batch = self.higher_buffer.sample(size - tested, self.rng)
        return mix(batch, self.penalties.sample(tested, self.rng)) if tested else batch

    def penalty_share(self) -> float:
        """hac: the share of subgoal-testing penalties among all higher-level transitions (what
        ``higher_batch`` mixes in); 0 for the other algos and before the first missed test."""
        penalties = len(self.penalties) if self.config.algo == "hac" else 0
        return penalties / (penalties + len(self.higher_buffer) * self.higher_steps) if penalties else 0.0

    def reset_env(self) -> dict:
        """The next training reset: with same-start pairing, each reset seed is used twice in a row
        (a twin), drawn below ``EVAL_SEED_BASE`` so training never sees an evaluation maze. With
        ``--grasped-start`` a share of resets (a twin's both rollouts alike) then installs the
        demonstration's grasped state under the reset's goal."""
        if self.config.pairing != "same-start" or self.pairless:
            obs, grasped = self.env.reset()[0], self.draw_grasped()
        else:
            if self.twin_seed is None:
                self.twin_seed = int(self.rng.integers(EVAL_SEED_BASE))
                self.twin_grasped = self.draw_grasped()
            obs, grasped = self.env.reset(seed=self.twin_seed)[0], self.twin_grasped
        return self.env.unwrapped.restart_from(self.grasped_state) if grasped else obs

    def draw_grasped(self) -> bool:
        """Whether the next reset starts with the block held (no draw without --grasped-start, so
        runs without it keep their random streams)."""
        return self.grasped_state is not None and bool(self.rng.random() < self.config.grasped_start)

    def twin_rollout(self, obs: dict) -> Episode:
        """A training rollout. With same-start pairing and ``--twin-noise common`` the primitive's
        exploration noise is seeded by the twin's reset seed, so both rollouts of a twin get the same
        noise and differ because π_U drew other subgoals: the label then speaks of the subgoals.
        With ``--twin-explore one`` (DIPPER variants) both rollouts follow π_U's mean except at one
        higher-level step j (the same in both, from the twin's seed), where each draws its own
        subgoal: up to j they are the same rollout, so the pair compares two subgoals proposed in
        one state s_j, where eq. 15's log Z(s_j) cancels exactly. With branch pairing, a DIPPER
        variant's rollout branches at ``branches_per_episode`` higher-level steps drawn at random
        (with ``--branch-against mode`` it follows π_U's mode at those steps, the branch being the draw).
        A pairless algo (flat) rolls each reset out once, with no twin, branch or common noise."""
        if self.pairless:
            return self.run_episode(self.env, obs, explore=True)
        if self.config.pairing == "branch":
            learns = self.learns_from_labels  # the others learn nothing from labels: no branches
            steps = self.rng.choice(self.higher_steps, size=self.config.branches_per_episode, replace=False)
            branch_steps = set(steps.tolist()) if learns else None
            drawn = None  # --branch-against mode: the episode's own subgoal at a branch step is π_U's mode
            if branch_steps and self.config.branch_against == "mode":
                drawn = set(range(self.higher_steps)) - branch_steps
            return self.run_episode(self.env, obs, explore=True, explore_subgoals=drawn, branch_steps=branch_steps)
        explore_at = None
        if self.config.pairing == "same-start" and self.config.twin_explore == "one" and self.learns_from_labels:
            explore_at = {self.twin_seed % self.higher_steps}
        if self.config.pairing != "same-start" or self.config.twin_noise != "common":
            return self.run_episode(self.env, obs, explore=True, explore_subgoals=explore_at)
        with self.lower.acting_noise(self.twin_seed):
            return self.run_episode(self.env, obs, explore=True, explore_subgoals=explore_at)

    def collect_pairs(self, segments: list[Segment], branches: list[Segment]) -> None:
        """Same-start pairing: the twin's second rollout is paired, segment by segment, with the first;
        branch pairing: each branch with the episode's own step there (with ``--twin-noise mean`` the own
        subgoal's chase from the branch state), and two branches of one step with each other (left and
        right drawn at random in both); random pairing: a feedback round every feedback_every episodes. Pairless algos (flat): none."""
        if self.pairless:
            return
        if self.config.pairing == "branch":
            if self.config.twin_noise == "mean":  # each step's first branch is its own subgoal chased again
                per_step = 1 + self.config.branch_candidates
                own = {segment.start_step: segment for segment in branches[::per_step]}
                branches = [b for i, b in enumerate(branches) if i % per_step]
            else:
                own = {segment.start_step: segment for segment in segments}
            pairs = [(own[b.start_step], b) for b in branches]  # each branch against the episode's own step
            for i, first in enumerate(branches):  # --branch-candidates: and every two tried at one step
                pairs.extend((first, second) for second in branches[i + 1 :] if second.start_step == first.start_step)
            if pairs:
                self.send_pairs([(a, b) if self.rng.random() < 0.5 else (b, a) for a, b in pairs])
            return
        if self.config.pairing == "same-start":
            if not self.twin_first:
                self.twin_first = segments
                return
            pairs = [(a, b) if self.rng.random() < 0.5 else (b, a) for a, b in zip(self.twin_first, segments)]
            self.twin_first, self.twin_seed = [], None
            self.send_pairs(pairs)
            return
        self.candidates.extend(segments)
        if self.episodes % self.config.feedback_every == 0 or not self.sent_pairs:
            self.feedback_round()  # the first round comes as soon as there are enough distinct segments

    def train_episode(self) -> Episode:
        obs = self.reset_env()
        episode = self.twin_rollout(obs)
        self.env_steps += len(episode.action) + self.k * len(episode.branches)

        if self.trains_lower:  # dpo-flat and raps have no SAC primitive to replay for
            self.lower_buffer.store_episode(episode.context, episode.state, episode.achieved,
                                            np.repeat(episode.subgoals, self.k, axis=0), episode.action)
            sample = self.lower_buffer.sample(len(episode.action), self.rng)
            self.lower.update_normalizers(sample.obs, sample.goal)
        # the policy's inputs where it decides: every k-th state (dpo-flat: every state it acted in)
        states = episode.state[:-1] if self.acts else episode.state[:: self.k][: self.higher_steps]
        context = np.broadcast_to(episode.context, (len(states), episode.context.shape[0]))
        goals = np.broadcast_to(episode.desired_goal, (len(states), episode.desired_goal.shape[0]))
        self.higher_normalizer.update(np.concatenate([states, context, goals], 1))
        if self.config.algo in SAC_HIGHER:  # higher-level transitions, one per subgoal, relabelled by HER too
            higher_actions = episode.higher_actions
            if self.config.algo == "hac":  # hindsight action transitions: the subgoal the primitive reached
                steps = self.higher_steps
                reached, before = episode.achieved[self.k :: self.k][:steps], episode.achieved[:: self.k][:steps]
                higher_actions = self.hier_action(reached, before)
                missed = episode.missed_tests
                obs = np.concatenate([episode.state[:: self.k][missed], context[missed]], 1)
                self.penalties.add(obs, goals[missed], episode.higher_actions[missed])
            self.higher_buffer.store_episode(episode.context, episode.state[:: self.k], episode.achieved[:: self.k],
                                             goals, higher_actions)
            sample = self.higher_buffer.sample(self.higher_steps, self.rng)
            self.higher_sac.update_normalizers(sample.obs, sample.goal)

        segments, branches = ([], []) if self.pairless else (self.cut_segments(episode), self.branch_segments(episode))
        self.episodes += 1
        self.collect_pairs(segments, branches)
        self.ingest_labels()
        self.last_losses = {**self.lower_update(), **self.higher_update()} or self.last_losses
        self.recent["success"].append(float(episode.success))
        self.recent["subgoal_distance"].append(episode.subgoal_distance(self.k))
        self.recent["tests"].append(episode.tests)
        self.recent["missed_tests"].append(len(episode.missed_tests))
        return episode

    # -- evaluation -------------------------------------------------------------------------------
    def evaluate(self, episodes: int, seed: int, subgoals: str = "policy") -> dict[str, float]:
        """Deterministic policies on held-out seeds: success rate and subgoal distance (and, for a task
        with kinds of goal, the success rate per kind).

        ``subgoals="goal"`` replaces the higher level by the task's goal g* (clipped to the subgoal
        box) as every subgoal: the trained primitive alone, to tell what the higher level adds."""
        check_subgoals(subgoals)
        if subgoals == "goal" and not self.trains_lower:
            raise ConfigError(f"--subgoals goal runs the SAC primitive alone; --algo {self.config.algo} has none "
                              "(use --subgoals policy)")
        env = self.task.make()
        results, kinds = [], []
        self.subgoals_are_goal = subgoals == "goal"
        try:
            for i in range(episodes):
                obs, _ = env.reset(seed=eval_reset_seed(seed, i))
                if self.task.goal_kind is not None:
                    kinds.append(self.task.goal_kind(env, obs))
                results.append(self.run_episode(env, obs, explore=False))
        finally:
            self.subgoals_are_goal = False
            env.close()
        report = {
            "success_rate": float(np.mean([e.success for e in results])),
            "subgoal_distance": float(np.mean([e.subgoal_distance(self.k) for e in results])),
            "episodes": episodes,
        }
        if kinds:  # success per kind of goal (pick-and-place: in the air, on the table)
            report["success_by_goal"] = {
                kind: {"episodes": kinds.count(kind),
                       "success_rate": float(np.mean([e.success for e, k in zip(results, kinds) if k == kind]))}
                for kind in sorted(set(kinds))}
        return report

    # -- checkpoints ------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        state = {
            "config": self.config.to_dict(),
            "counters": {name: getattr(self, name) for name in
                         ("env_steps", "episodes", "sac_updates", "dpo_updates", "labels_given", "owed_batches")},
            "lower": self.lower.state_dict(),
            "higher_normalizer": self.higher_normalizer.state_dict(),
            "rng": self.rng.bit_generator.state,
        }
        if self.config.algo in SAC_HIGHER:
            state["higher_sac"] = self.higher_sac.state_dict()
        else:
            state["policy"] = self.policy.state_dict()
            state["policy_optimizer"] = self.policy_optimizer.state_dict()
            if self.anchor_policy is not None:
                state["anchor_policy"] = self.anchor_policy.state_dict()
            if self.selected_policy is not None:
                state["selected_policy"] = self.selected_policy.state_dict()
                state["selection"] = dict(self.selection)
            if self.random_value is not None:
                state["random_value"] = self.random_value.state_dict()
        if self.discriminator is not None:
            state["discriminator"] = self.discriminator.state_dict()
            state["discriminator_optimizer"] = self.discriminator_optimizer.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        for name, value in state["counters"].items():
            setattr(self, name, value)
        self.lower.load_state_dict(state["lower"])
        self.higher_normalizer.load_state_dict(state["higher_normalizer"])
        self.rng.bit_generator.state = state["rng"]
        if self.config.algo in SAC_HIGHER:
            self.higher_sac.load_state_dict(state["higher_sac"])
        else:
            self.policy.load_state_dict(state["policy"])
            self.policy_optimizer.load_state_dict(state["policy_optimizer"])
            if self.anchor_policy is not None:
                self.anchor_policy.load_state_dict(state["anchor_policy"])
            if self.selected_policy is not None:  # (a checkpoint without one: a run that never selected)
                self.selected_policy.load_state_dict(state.get("selected_policy", state["policy"]))
                self.selection.update(state.get("selection", {}))
            if self.random_value is not None:  # the same V_rand the run started with
                self.random_value.load_state_dict(state["random_value"])
        if self.discriminator is not None:
            self.discriminator.load_state_dict(state["discriminator"])
            self.discriminator_optimizer.load_state_dict(state["discriminator_optimizer"])
        self.ingest_labels()  # every stored label, so the DPO dataset is whole again
        self.env.reset(seed=self.config.seed + 7919 * self.episodes)  # fresh mazes after a resume

    def buffers(self) -> dict[str, HERBuffer | PenaltyBuffer]:
        higher = {"higher": self.higher_buffer} if self.config.algo in SAC_HIGHER else {}
        if self.config.algo == "hac":
            higher["penalties"] = self.penalties
        return {"lower": self.lower_buffer, **higher}

    def save(self, run_dir: Path) -> None:
        """Write the buffers, then the checkpoint; each file is replaced whole, never half-written."""
        arrays = {f"{name}.{key}": np.asarray(value)
                  for name, buffer in self.buffers().items() for key, value in buffer.state_dict().items()}
        with open(run_dir / (REPLAY + ".tmp"), "wb") as handle:
            np.savez(handle, **arrays)
        os.replace(run_dir / (REPLAY + ".tmp"), run_dir / REPLAY)
        torch.save(self.state_dict(), run_dir / (CHECKPOINT + ".tmp"))
        os.replace(run_dir / (CHECKPOINT + ".tmp"), run_dir / CHECKPOINT)

    def load_buffers(self, path: Path) -> None:
        try:
            with np.load(path, allow_pickle=False) as arrays:
                for name, buffer in self.buffers().items():
                    buffer.load_state_dict({key.split(".", 1)[1]: arrays[key] for key in arrays.files
                                            if key.startswith(name + ".")})
        except (OSError, ValueError, KeyError) as exc:
            raise ConfigError(f"replay buffer {path} is unreadable ({type(exc).__name__}); move the run folder's "
                              "checkpoint.pt and replay.npz away to start over, or pick a new --run-dir") from exc

    def write_status(self, run_dir: Path) -> None:
        """The figures the web app shows (``GET /api/stats``), after every episode."""
        write_status(run_dir, env_steps=self.env_steps, episodes=self.episodes, sac_updates=self.sac_updates,
                     dpo_updates=self.dpo_updates, last_label_id=self.last_label_id,
                     label_budget=self.config.label_budget,
                     success_rate=float(np.mean(self.recent["success"])) if self.recent["success"] else 0.0)

    def metrics_row(self, started: float, steps_at_start: int) -> dict[str, float]:
        elapsed = time.perf_counter() - started
        counts = self.store.counts()
        return {
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "labels": counts["labels"],
            "pairs": counts["pairs"],
            "train_success_rate": float(np.mean(self.recent["success"])) if self.recent["success"] else 0.0,
            "subgoal_distance": float(np.mean(self.recent["subgoal_distance"])) if self.recent["subgoal_distance"] else 0.0,
            "eval_success_rate": self.last_eval.get("success_rate", float("nan")),
            "eval_subgoal_distance": self.last_eval.get("subgoal_distance", float("nan")),
            "sac_updates": self.sac_updates,
            "dpo_updates": self.dpo_updates,
            "lower_critic_loss": self.last_losses.get("lower_critic_loss", float("nan")),
            "lower_actor_loss": self.last_losses.get("lower_actor_loss", float("nan")),
            "higher_loss": self.last_losses.get("higher_loss", self.last_losses.get("higher_critic_loss", float("nan"))),
            "wall_time_s": elapsed,
            "env_steps_per_s": (self.env_steps - steps_at_start) / max(elapsed, 1e-9),
            # the learner's insides (DIPPER variants; NaN for HIER and before the first DPO step)
            **{name: self.last_dpo.get(name, float("nan")) for name in DPO_COLUMNS},
            "train_pairs": len(self.preferences),
            "held_out_pairs": len(self.held_out),
            **self.agreement_columns(),
            **self.selection,
            **self.subgoal_test_columns(),
        }

    def subgoal_test_columns(self) -> dict[str, float]:
        """hac's subgoal testing in metrics.csv: the share of tested subgoals the primitive missed over
        the last ``log_every`` episodes, and the penalties' share of the higher level's batches
        (NaN for the other algos, and the miss share before any test)."""
        if self.config.algo != "hac":
            return {"hac_missed_share": float("nan"), "hac_penalty_share": float("nan")}
        tests = sum(self.recent["tests"])
        missed = sum(self.recent["missed_tests"]) / tests if tests else float("nan")
        return {"hac_missed_share": missed, "hac_penalty_share": self.penalty_share()}

    def agreement_columns(self) -> dict[str, float]:
        """metrics.csv's view of ``implied_agreement``: the held-out accuracy, its π_U and V parts,
        and how well DPO fits its own training pairs (NaN for learners that ignore labels)."""
        if not self.learns_from_labels:
            return dict.fromkeys(AGREEMENT_COLUMNS, float("nan"))
        held_out, train = self.implied_agreement(self.held_out), self.implied_agreement(self.preferences)
        return {"held_out_accuracy": held_out["both"], "held_out_accuracy_policy": held_out["policy"],
                "held_out_accuracy_value": held_out["value"], "train_accuracy_fitted": train["fitted"]}


def load_checkpoint(path: Path) -> dict:
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for a damaged file
        raise unreadable_checkpoint(path, exc) from exc


def open_metrics(path: Path, columns: list[str]) -> tuple[IO[str], csv.DictWriter]:
    """Open metrics.csv to append rows with ``columns``. A resumed run's file written with other
    columns (an older version of dipper) is first rewritten under the union of both headers, the
    cells a row lacks written as ``nan``, so every row stays under its own header and every
    recorded figure is kept (a row with more cells than its header is also kept whole, in
    ``metrics.csv.bak``)."""
    header: list[str] = []
    if path.exists() and path.stat().st_size > 0:
        with path.open(newline="") as old:
            header = next(csv.reader(old), [])
    if header and header != columns:
        with path.open(newline="") as old:
            rows = list(csv.DictReader(old))
        if any(None in row for row in rows):  # cells beyond the header: keep the file as it was
            shutil.copyfile(path, path.with_suffix(".csv.bak"))
        header = header + [name for name in columns if name not in header]
        tmp = path.with_suffix(".csv.tmp")
        with tmp.open("w", newline="") as out:
            rewrite = csv.DictWriter(out, fieldnames=header, restval="nan", extrasaction="ignore")
            rewrite.writeheader()
            rewrite.writerows(rows)
        os.replace(tmp, path)
    file = path.open("a", newline="")
    writer = csv.DictWriter(file, fieldnames=header or columns, restval="nan")
    if not header:
        writer.writeheader()
    return file, writer


def train(config: TrainConfig, progress: bool = True,
          on_episode: Callable[[Trainer, Episode], None] | None = None, own_run_dir: bool = True) -> Trainer:
    """Train until ``config.steps`` env steps or ``config.minutes`` of wall time, resuming from the
    run folder's checkpoint; ends with a checkpoint and an evaluation (``eval_episodes``) whose
    figures are the last row of metrics.csv. Scalars also go to TensorBoard in ``run_dir/tb``.

    ``on_episode(trainer, episode)`` is called after every training episode (``dipper serve`` sends
    some of them to the 3-D view with it); it must return at once. The run folder's lock
    (``trainer.run_lock``) is held throughout, unless ``own_run_dir`` is false (``dipper serve``'s
    trainer child: the server holds it).
    """
    config.validate()
    run_dir, checkpoint = prepare_run_dir(config)
    config.run_dir = str(run_dir)
    with hold_run_dir(run_dir, "dipper train") if own_run_dir else contextlib.nullcontext():
        return _train(config, run_dir, checkpoint, progress, on_episode)


def _train(config: TrainConfig, run_dir: Path, checkpoint: dict | None, progress: bool,
           on_episode: Callable[[Trainer, Episode], None] | None) -> Trainer:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    store = Store.for_run(run_dir)
    trainer = Trainer(config, store)
    trainer.status_dir = run_dir
    if trainer.demo is not None:
        trainer.demo.save(run_dir / DEMO_FILE)  # the demonstration this run imitates, to inspect or replay
    if checkpoint is not None:
        trainer.load_state_dict(checkpoint)
        trainer.load_buffers(run_dir / REPLAY)
    from torch.utils.tensorboard import SummaryWriter

    trainer.tb = SummaryWriter(str(run_dir / "tb"))
    metrics_path = run_dir / METRICS
    writer_file: IO[str] | None = None
    writer: csv.DictWriter | None = None
    started, steps_at_start = time.perf_counter(), trainer.env_steps
    deadline = started + config.minutes * 60 if config.minutes else float("inf")

    def log_row() -> dict[str, float]:
        nonlocal writer, writer_file
        row = trainer.metrics_row(started, steps_at_start)
        if writer is None:
            writer_file, writer = open_metrics(metrics_path, list(row))
        writer.writerow(row)
        writer_file.flush()
        for name, value in row.items():
            trainer.tb.add_scalar(f"train/{name}", value, trainer.env_steps)
        return row

    fell_due: dict[str, int] = {}  # the episode at which an evaluation or a checkpoint fell due, not yet done

    def periodic(job: str, every: int) -> bool:
        """Whether the evaluation or checkpoint due every ``every`` episodes runs now. While an
        annotator waits for a pair (``Trainer.rush``) it waits for the episode that makes the pair,
        but never longer than ``every`` episodes, so a labeller who is always waiting cannot starve it."""
        if every and trainer.episodes % every == 0:
            fell_due.setdefault(job, trainer.episodes)
        if job not in fell_due or (trainer.rush and trainer.episodes - fell_due[job] < every):
            return False
        del fell_due[job]
        return True

    columns = [TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed:,.0f}/{task.total:,.0f} steps"),
               TextColumn("{task.fields[status]}"), TimeElapsedColumn(), TimeRemainingColumn()]
    with Progress(*columns, disable=not progress, transient=False) as bar:
        task_id = bar.add_task(f"{config.env} {config.algo}", total=config.steps, completed=trainer.env_steps, status="")
        while trainer.env_steps < config.steps and time.perf_counter() < deadline:
            episode = trainer.train_episode()
            if on_episode is not None:
                on_episode(trainer, episode)
            trainer.write_status(run_dir)
            if periodic("eval", config.eval_every):
                trainer.last_eval = trainer.evaluate(config.eval_episodes, config.seed)
            last = trainer.env_steps >= config.steps or time.perf_counter() >= deadline  # its row comes after the final eval
            if trainer.episodes % config.log_every == 0 and not last:
                row = log_row()
                status = (f"labels {row['labels']}  success {row['train_success_rate']:.2f}  "
                          f"eval {row['eval_success_rate']:.2f}  "
                          f"critic {row['lower_critic_loss']:.3f}  higher {row['higher_loss']:.3f}")
                bar.update(task_id, completed=trainer.env_steps, status=status)
            else:
                bar.update(task_id, completed=trainer.env_steps)
            if periodic("checkpoint", config.checkpoint_every):
                trainer.save(run_dir)
    trainer.save(run_dir)
    if trainer.env_steps > steps_at_start:  # this call trained: a final evaluation, the last row
        trainer.last_eval = trainer.evaluate(config.eval_episodes, config.seed)
        log_row()
    trainer.tb.close()
    if writer_file is not None:
        writer_file.close()
    store.close()  # the last connection folds the WAL back into dipper.db
    return trainer


def load_run(run_dir: str | os.PathLike) -> Trainer:
    """A run folder's trainer as its checkpoint left it (networks and counters; the replay stays on
    disk), to evaluate or inspect; close ``trainer.store`` when done."""
    folder = Path(run_dir)
    if not (folder / CONFIG).exists() or not (folder / CHECKPOINT).exists():
        raise ConfigError(f"{folder} has no {CONFIG} and {CHECKPOINT}; run `dipper train --run-dir {folder}` first")
    state = load_checkpoint(folder / CHECKPOINT)
    config = TrainConfig.from_dict(state["config"])
    config.run_dir = str(folder)
    trainer = Trainer(config, Store.for_run(folder))
    trainer.load_state_dict(state)
    return trainer


def check_subgoals(subgoals: str) -> None:
    """Refuse a `dipper eval --subgoals` value that is not one of ``EVAL_SUBGOALS``."""
    if subgoals not in EVAL_SUBGOALS:
        raise ConfigError(f"unknown --subgoals {subgoals!r}; use one of: {', '.join(EVAL_SUBGOALS)}")


def evaluate_run(run_dir: Path, episodes: int, seed: int, subgoals: str = "policy") -> dict:
    """`dipper eval`: a run folder's checkpoint on ``episodes`` held-out seeds (``seed`` picks them);
    ``subgoals`` as ``Trainer.evaluate``'s."""
    if episodes <= 0:
        raise ConfigError(f"--episodes must be > 0; got {episodes}")
    check_subgoals(subgoals)  # before loading anything: the refusal is the only line written
    trainer = load_run(run_dir)
    config = trainer.config
    try:
        result = trainer.evaluate(episodes, seed, subgoals)
        labels = trainer.store.counts()["labels"]
    finally:
        trainer.store.close()
    report = {"env": config.env, "algo": config.algo, "env_steps": trainer.env_steps, "labels": labels, "seed": seed}
    if subgoals != "policy":
        report["subgoals"] = subgoals
    return {**report, **result}
