"""Run configuration. The CLI is generated from these dataclasses (tyro), CleanRL style."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from trainer.sac_config import SACConfig
from trainer.tasks import TASKS
from trainer.teacher import TeacherConfig

ALGOS = ("dipper", "dipper-feasible", "dipper-reparam", "dipper-no-v", "dipper-random", "hier", "hac", "raps", "oracle",
         "flat", "dpo-flat", "dac")
SAC_HIGHER = ("hier", "hac", "raps")
"""The algos whose higher level is a goal-conditioned SAC on the environment's sparse reward, with its
own hindsight replay: HIER, HAC (Levy et al. 2019: + hindsight actions and subgoal testing) and RAPS
(Dalal et al. 2021: its action a parameterised primitive, run by a hand-written controller)."""
LABEL_LEARNERS = ("dipper", "dipper-feasible", "dipper-reparam", "dipper-no-v", "dipper-random", "dpo-flat")
"""The algos whose policy learns from labels (DPO, eq. 15): π_U over subgoals, or dpo-flat's π over
primitive actions; hier, oracle and flat learn nothing from them (held-out accuracy NaN, no DPO
step, no branches or one-step twin exploration)."""
ACTION_LEARNERS = ("dpo-flat",)
"""The algos whose DPO policy chooses primitive actions, not subgoals (§5's DPO-FLAT): no higher level,
no SAC primitive; its segments carry every primitive step's state and action."""
NO_SAC_PRIMITIVE = ("raps", *ACTION_LEARNERS)
"""The algos without a goal-conditioned SAC primitive: raps' primitives are hand-written, dpo-flat's π
acts itself (no lower-level SAC steps, no demonstration to imitate, no `dipper eval --subgoals goal`)."""
PAIRLESS = ("flat", "dac")
"""The algos that form no preference pairs at all (no higher level a label could speak of): no
twins, no branches, no segments, pairs or labels in the store."""
ANCHORS = ("goal", "state", "none")
TEACHERS = ("scripted", "none")
GRASPED_TASKS = tuple(name for name, task in TASKS.items() if task.held_axis is not None)
"""The tasks whose demonstration holds an object, where ``--grasped-start`` can start from it."""
CHOICES = {  # the flags that take one of a few words
    "algo": ALGOS,
    "subgoal_anchor": ANCHORS,
    "teacher": TEACHERS,
    "pairing": ("same-start", "random", "branch"),
    "branch_against": ("draw", "mode"),
    "query_selection": ("uniform", "uncertain"),
    "twin_noise": ("common", "independent", "mean"),
    "twin_explore": ("all", "one"),
    "dpo_reference": ("behaviour", "none"),
    "higher_arch": ("mlp", "conv", "plan"),
}


class ConfigError(ValueError):
    """A bad flag or run folder; the message says what is wrong and how to fix it."""


@dataclasses.dataclass
class TrainConfig:
    env: str = "maze"
    """task: maze, push, pick_and_place or kitchen (trainer.tasks.TASKS)"""
    algo: str = "dipper-feasible"
    """higher-level learner (by default dipper-reparam on the maze, dipper-feasible on the other tasks:
    ``TASK_ALGOS``): dipper (eq. 15 as written, +λΔV), dipper-feasible (the sign eq. 9's
    π_ref ∝ exp(m V_L) implies, −λΔV), dipper-reparam (eq. 15 + eq. 10's −λ E_{π_U} V_L^k: a
    reparameterised draw, exact over the plan's cells), dipper-no-v (λ = 0), dipper-random
    (dipper-feasible with eq. 9's π_ref ∝ exp(m V) built on a fixed random value function V_rand
    in place of the primitive's V_L^k: a never-trained network of the lower critic's width and depth on (s, g), drawn from --seed, squashed into V_L^k's range
    [−1/(1−γ), 0] as −σ(raw)/(1−γ), saved in the checkpoint; Fig. 5's random reference), hier (SAC on the environment
    reward), hac (Hierarchical Actor-Critic, Levy et al. 2019: hier's two SAC levels with hindsight action
    transitions, the subgoal replaced by the goal the primitive reached, and subgoal testing: with
    probability --hac-test-share a subgoal is chased without exploration noise, and if the primitive
    misses it the higher level gets a terminal transition with reward −H, H its steps per episode and
    the floor of its Q, bounded to [−H, 0] as HAC's are; no labels), raps (RAPS,
    Dalal et al. 2021: hier's higher SAC choosing a hand-written primitive and its arguments every k
    steps, trainer.raps: reach on the maze; gripper-reach, open, close on push and pick_and_place; reach,
    grasp, lift, push, pull, rotate, open, close in the kitchen; no SAC primitive, no labels), oracle
    (maze only: a higher level that proposes a point 3 cells ahead on a shortest path, to measure the
    primitive alone), flat (no higher level: single-level goal-conditioned
    SAC with hindsight relabelling, the primitive always chasing the task's goal g*, with the
    task's demonstration and imitation term where it has one; no pairs, labels or DPO) or dpo-flat
    (§5's DPO-FLAT: one tanh-Gaussian policy π(a | s, g*) over primitive actions, trained only by
    DPO on labels of primitive-level segments with a uniform reference, so eq. 15's logit is
    α Σ Δlog π and --dpo-kl weighs KL(π ‖ uniform) = −H(π) + const, entropy maximisation; no SAC,
    no demonstration) or dac (Discriminator Actor-Critic, Kostrikov et al. 2018: flat's single-level
    SAC on the reward of a discriminator between the task's one scripted demonstration, the maze's
    included, and the agent's replay, with DAC's gradient penalty; no environment reward, no pairs)"""
    teacher: str = "scripted"
    """who labels pairs: scripted (in-process, B-Pref models) or none (labels come from the store)"""
    steps: int = 50_000
    """total environment steps to train for (a rerun on the same folder continues to this many)"""
    seed: int = 0
    """seed of the environment, the networks and the teacher"""
    demo_seed: int = 0
    """reset seed of the one scripted demonstration (push, pick_and_place and kitchen; and dac's on the
    maze): pick_and_place's seed 0 has its goal on the table (the block carried 3 cm up), seed 2 has it
    12 cm in the air"""
    grasped_start: float = 0.0
    """pick_and_place and the kitchen (0.5 on both by default, ``PNP_GRASPED``, ``KITCHEN_RECIPE``):
    share of training resets (each drawn afresh, a twin's two rollouts alike) that start from the
    demonstration's first state holding its object (``trainer.demos.grasped_state``: the block held
    and lifted; the door's handle held and pulled 1 cm), under the reset's own goal, as HER started half
    of its pick-and-place training episodes with the box grasped; evaluation always starts from the
    env's own reset (0: never)"""
    run_dir: str = ""
    """run folder for the checkpoint, metrics and the SQLite store (default runs/{env}__{algo}__{seed})"""
    minutes: float = 0.0
    """wall-clock budget: stop after this many minutes (or --steps, whichever comes first) with a
    checkpoint and a final evaluation; 0: no time limit"""

    segment_length: int = 0
    """higher-level steps per preference segment; 0: a whole episode, so the teacher sees where it
    ends (15 on the maze and kitchen, 7 on push and pick and place)"""
    label_budget: int = 1000
    """most labels the scripted teacher gives over the run"""
    pairing: str = "same-start"
    """how pairs are formed: same-start (every reset is rolled out twice, both rollouts train the
    primitive, and their segments are paired, so both clips start from the same maze, start and
    goal), branch (two subgoals tried from one saved state, k steps each: one-step segments, see
    branches_per_episode) or random (random pairs of the last feedback_every episodes' segments,
    from different resets)"""
    branches_per_episode: int = 3
    """branch pairing: higher-level steps per episode where, from the saved physics state, a second
    subgoal drawn from π_U is chased for k steps beside the one the episode goes on with; the two
    one-step segments are a pair (the branch's k steps count as env steps, not as replay)"""
    branch_candidates: int = 1
    """branch pairing: subgoals drawn and chased at each branch step (distinct cells with the plan
    π_U). Each is paired with the episode's own subgoal there and, with more than one, every two of
    them with each other too, so the labels rank π_U's alternatives among themselves (M + M(M − 1)/2
    pairs a branch step), not only against what the episode did"""
    branch_widen: float = 0.0
    """branch pairing: nats added to π_U's log σ when the branch's subgoal is drawn, so a pair can
    compare π_U's own choice with a farther alternative (0: the same π_U)"""
    branch_near: int = 0
    """branch pairing, --higher-arch plan: draw the branch's cell from π_U restricted to the free
    cells within this many maze steps of the gripper (the cells a k-step chase can reach, where a
    waypoint that beats the goal lies), its stored log π_U still π_U's own; 0: anywhere in the maze"""
    branch_against: str = "draw"
    """branch pairing: what the branch is compared with, the subgoal the episode goes on with at that
    step: draw (another draw of π_U) or mode (π_U's most probable subgoal, the one evaluation
    proposes; every other step still draws). With mode a label says whether a draw beats what π_U
    would do now, so a won pair moves the mode itself"""
    twin_noise: str = "common"
    """same-start and branch pairing: common (both rollouts of a twin get the same primitive exploration noise,
    so they differ by π_U's subgoals) or independent; branch pairing also mean (every chase of a
    branch step follows the primitive's mean action, as evaluation does, the episode's own subgoal
    chased once more so from the saved state: k more env steps a branch step, and a label that no
    exploration noise can flip)"""
    twin_explore: str = "all"
    """same-start pairing, DIPPER variants: all (every subgoal of both rollouts drawn from π_U) or
    one (π_U's mean subgoals except at one step where each rollout draws its own)"""
    feedback_every: int = 10
    """random pairing: episodes between feedback rounds (Algorithm 1: relabel D every g timesteps)"""
    pairs_per_feedback: int = 10
    """random pairing: distinct pairs formed (and labelled by a scripted teacher) each feedback round"""
    max_pairs_waiting: int = 30
    """--teacher none (people label): after each round of new pairs, the pairs still waiting for a
    first answer beyond this many newest are retired (kept in the store, shown to nobody new), so
    annotators label what the current policy does (0: keep every pair waiting)"""
    max_owed_episodes: int = 5
    """--teacher none (people label): while an annotator waits for a same-start or branch pair, the
    episode's SAC batches are put off so the rollout that makes the pair comes at once; at most this
    many episodes' worth (× --n-batches) stay owed, and past that the batches run even while someone
    waits, so labelling without a pause holds the primitive's learning back by no more than this
    (0: never put a batch off)"""
    query_ratio: int = 1
    """label efficiency: candidate pairs formed for each pair sent to be labelled (1: every pair
    formed is sent; 3: one in three, so the labels last three times as long)"""
    query_selection: str = "uniform"
    """--query-ratio above 1: which candidate goes to the labellers: uniform (one at random) or
    uncertain (active selection for DPO: the one whose implied preference σ(z) of eq. 15 under the
    current π_U is nearest 0.5, |z| smallest; the others are dropped unsent)"""
    subgoal_anchor: str = "goal"
    """where the higher level's subgoals start from: goal (offsets from the desired goal g*),
    state (offsets from the achieved goal, as HIRO) or none (absolute points in the box)"""
    alpha: float = 1.0
    """KL weight α of eq. 5 and 15"""
    lam: float = 0.05
    """primitive-regularisation weight λ of eq. 8 and 15 (dipper-no-v sets it to 0)"""
    higher_hidden: int = 256
    """width of the higher-level policy's hidden layers (A.2.1: 512; the CPU size every benchmark here ran with)"""
    higher_layers: int = 2
    """hidden layers of the higher-level policy (A.2.1: 3; the CPU size every benchmark here ran with)"""
    higher_arch: str = "mlp"
    """π_U's network: mlp (A.2.1), conv (maze only: 3×3 convolutions over the maze grid with the
    gripper and the goal drawn in, ``trainer.higher.MazeEncoder``, beside the MLP) or plan (maze
    only: a choice among the free cells from their maze steps to the gripper and to the goal,
    ``trainer.higher.MazePlanner``; π_U is a categorical over those cells, with no MLP)"""
    higher_plan_straight: bool = False
    """--higher-arch plan: give the per-cell network the gripper's straight-line distance to each cell
    beside its maze steps to the gripper and to the goal, so it can tell a cell in the open from one
    behind a wall (the goal behind a wall is where a waypoint beats it)"""
    higher_plan_reach: int = 0
    """--higher-arch plan: π_U proposes only the goal or a free cell within this many maze steps of
    the gripper (a subgoal range about the state, as HIRO bounds its subgoals; the k-step chase's
    reach), so its draws are the local alternatives a waypoint is found among; 0: any free cell"""
    higher_plan_value: bool = False
    """--higher-arch plan with --higher-plan-reach: give the per-cell network the primitive's own
    V_L^k(s, cell) (scaled by 1 − γ into [−1, 0]) for every cell π_U may propose: eq. 9's reference
    π_ref ∝ exp(m V_L^k) as an input, so π_U can tell where the primitive would get stuck"""
    higher_goal_bonus: float = 3.0
    """--higher-arch plan: the goal cell's logit above the other cells' at the start (the mode is the
    goal whatever it is; 3 draws the goal's cell about 1 time in 4 and another free cell otherwise)"""
    higher_init_log_std: float = -1.0
    """π_U's log σ at the start (pre-tanh): 0 spreads the first subgoals over most of the box, −1.5
    keeps them within a few cm of the anchor"""
    higher_lr: float = 1e-3
    """learning rate of the higher level (A.2.1 pi_lr)"""
    higher_batch_size: int = 64
    """labelled pairs per DPO step"""
    higher_updates: int = 2
    """higher-level gradient steps per episode"""
    dpo_reference: str = "behaviour"
    """DPO's reference policy: behaviour (log π_U of each subgoal when it was proposed, stored with
    the segment) or none (eq. 15 as written: log π_U alone)"""
    dpo_steps_per_label: float = 4.0
    """each new label lets the higher level take this many more DPO steps (at most higher_updates
    per episode), so DPO stops when labels stop instead of over-fitting the old ones; 0: no limit"""
    label_smoothing: float = 0.0
    """ε of conservative DPO: a strict label enters eq. 15 as P(preferred) = 1 − ε instead of 1, so
    the logit's optimum is log((1 − ε)/ε) instead of +∞ and π_U's mean stops moving once it fits
    (0: labels as given; "equal" stays 0.5)"""
    dpo_kl: float = 1.0
    """weight of KL(π_U ‖ π_anchor) per DPO step, π_anchor an EMA of π_U (0: off); without it DPO
    widened π_U from log σ −1.5 to +0.35 within 20 labels and eval success fell to 0 (maze pilot)"""
    dpo_anchor_tau: float = 0.01
    """EMA rate of π_anchor's parameters per DPO step"""
    dpo_select_every: int = 0
    """held-out model selection: every this many DPO steps, the trained π_U's eq. 15 loss on the
    held-out pairs is compared with that of the π_U the rollouts and evaluations act with (at first
    the untrained, goal-anchored one), and the lower becomes the acting π_U, so labels that do not
    carry to new pairs leave it where it started (0: off, act with the trained π_U)"""
    hac_test_share: float = 0.3
    """--algo hac: share of subgoals that are tested (chased without the primitive's exploration noise,
    a miss penalised by −H, the floor of the higher level's Q); Levy et al. (2019) use 0.3"""
    holdout_share: float = 0.1
    """share of labelled pairs kept out of DPO to measure π_U's implied-preference accuracy (their
    segments are in no training pair)"""
    n_batches: int = 20
    """lower-level SAC gradient steps per episode (A.2.1: 10 per cycle of batch 1024; 20 of batch 256 here;
    90 on the kitchen by default, ``KITCHEN_RECIPE``)"""
    lower: SACConfig = dataclasses.field(default_factory=SACConfig)
    """the lower-level primitive (A.2.1 but for its CPU sizes)"""
    teacher_model: TeacherConfig = dataclasses.field(default_factory=TeacherConfig)
    """the scripted teacher's B-Pref model"""
    eval_every: int = 50
    """episodes between evaluations on held-out maze seeds (0: never during training); one that falls due
    while an annotator waits for a pair waits for the episode that makes it, at most as many episodes again"""
    eval_episodes: int = 10
    """episodes per evaluation"""
    log_every: int = 10
    """episodes between rows of metrics.csv"""
    checkpoint_every: int = 50
    """episodes between checkpoints (one is always written at the end); put off like evaluations while an
    annotator waits for a pair"""
    torch_threads: int = 0
    """torch intra-op threads (0: torch's default)"""

    def resolved_run_dir(self) -> Path:
        return Path(self.run_dir or f"runs/{self.env}__{self.algo}__{self.seed}")

    def validate(self) -> None:
        """Raise ``ConfigError`` with a fix for the first bad value."""
        if self.env not in TASKS:
            raise ConfigError(f"unknown env {self.env!r}; use --env with one of: {', '.join(TASKS)}")
        for name, allowed in CHOICES.items():
            if getattr(self, name) not in allowed:
                raise ConfigError(f"unknown {name.replace('_', ' ')} {getattr(self, name)!r}; use "
                                  f"--{name.replace('_', '-')} with one of: {', '.join(allowed)}")
        for name in ("minutes", "dpo_steps_per_label", "dpo_kl", "higher_updates", "n_batches"):
            if getattr(self, name) < 0:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 0; got {getattr(self, name)}")
        if not 0 <= self.demo_seed < 1_000_000:  # trainer.train.EVAL_SEED_BASE: held-out seeds start there
            raise ConfigError(f"--demo-seed must be in [0, 1000000) (evaluation seeds start at 1000000); got {self.demo_seed}")
        if not 0 <= self.grasped_start <= 1:
            raise ConfigError(f"--grasped-start is a share of training resets, in [0, 1]; got {self.grasped_start}")
        if self.grasped_start and self.env not in GRASPED_TASKS:
            raise ConfigError(f"--grasped-start starts episodes with the demonstration's object held, which only "
                              f"{' and '.join(GRASPED_TASKS)} have; drop it for --env {self.env}")
        if not 0 <= self.label_smoothing < 0.5:
            raise ConfigError(f"--label-smoothing must be in [0, 0.5); got {self.label_smoothing}")
        if not 0 <= self.hac_test_share <= 1:
            raise ConfigError(f"--hac-test-share must be in [0, 1]; got {self.hac_test_share}")
        if not 0 <= self.holdout_share < 1:
            raise ConfigError(f"--holdout-share must be in [0, 1); got {self.holdout_share}")
        if not 0 < self.dpo_anchor_tau <= 1:
            raise ConfigError(f"--dpo-anchor-tau must be in (0, 1]; got {self.dpo_anchor_tau}")
        for name in ("steps", "segment_length", "label_budget", "eval_every", "torch_threads", "branch_near",
                     "higher_plan_reach", "max_pairs_waiting", "dpo_select_every", "max_owed_episodes"):
            if getattr(self, name) < 0:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 0; got {getattr(self, name)}")
        if self.query_selection == "uncertain" and self.algo not in LABEL_LEARNERS:
            raise ConfigError(f"--query-selection uncertain ranks pairs by π_U's implied preference; --algo {self.algo} "
                              "has no π_U trained on labels: use --query-selection uniform")
        for name in ("feedback_every", "pairs_per_feedback", "higher_batch_size", "query_ratio",
                     "log_every", "checkpoint_every", "eval_episodes", "higher_hidden", "higher_layers"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"--{name.replace('_', '-')} must be > 0; got {getattr(self, name)}")
        if self.algo == "oracle" and self.env != "maze":
            raise ConfigError(f"--algo oracle needs the maze's shortest paths; use --env maze (got {self.env!r})")
        task = TASKS[self.env]
        if self.higher_arch in ("conv", "plan") and self.env != "maze":
            raise ConfigError(f"--higher-arch {self.higher_arch} reads the maze grid; use --env maze or --higher-arch mlp "
                              f"(got {self.env!r})")
        if self.branch_against != "draw" and self.pairing != "branch":
            raise ConfigError(f"--branch-against {self.branch_against} says what a branch is paired with; add "
                              "--pairing branch or drop it")
        if self.twin_noise == "mean" and self.pairing != "branch":
            raise ConfigError("--twin-noise mean chases a branch step's subgoals with the primitive's mean action; "
                              "add --pairing branch or use --twin-noise common")
        if self.branch_near and (self.higher_arch != "plan" or self.pairing != "branch"):
            raise ConfigError(f"--branch-near {self.branch_near} restricts a branch's draw to the plan π_U's cells near "
                              "the gripper; add --higher-arch plan --pairing branch (maze) or drop it")
        if self.higher_plan_reach and self.higher_arch != "plan":
            raise ConfigError(f"--higher-plan-reach {self.higher_plan_reach} bounds the plan π_U's cells; add "
                              "--higher-arch plan (maze) or drop it")
        if self.higher_plan_value and (self.higher_arch != "plan" or self.higher_plan_reach <= 0):
            raise ConfigError("--higher-plan-value evaluates V_L^k on the cells the plan π_U may propose; add "
                              "--higher-arch plan --higher-plan-reach R (3 is about a k-step chase) or drop it")
        if self.higher_plan_straight and self.higher_arch != "plan":
            raise ConfigError("--higher-plan-straight is a feature of --higher-arch plan's cell network; add "
                              "--higher-arch plan (maze) or drop it")
        if self.pairing == "branch" and self.segment_length not in (0, 1):
            raise ConfigError(f"--pairing branch compares one-step segments; drop --segment-length "
                              f"{self.segment_length} (or pass 1), or use --pairing same-start")
        if not 1 <= self.branch_candidates <= 8:
            raise ConfigError(f"--branch-candidates must be in [1, 8] (each costs k env steps per branch step); "
                              f"got {self.branch_candidates}")
        if self.algo in ACTION_LEARNERS and (self.pairing == "branch" or self.twin_explore != "all"
                                             or self.higher_arch != "mlp"):
            raise ConfigError(f"--algo {self.algo} has no subgoals to branch on, explore at one step or plan over: "
                              "use --pairing same-start or random, --twin-explore all and --higher-arch mlp")
        if self.branch_candidates > 1 and self.pairing != "branch":
            raise ConfigError(f"--branch-candidates {self.branch_candidates} draws several branches per branch step; "
                              "add --pairing branch or drop it")
        if not 1 <= self.branches_per_episode <= task.horizon // task.subgoal_period:
            raise ConfigError(f"--branches-per-episode must be in [1, {task.horizon // task.subgoal_period}] "
                              f"(the higher-level steps of a {self.env} episode); got {self.branches_per_episode}")
        if self.segment_steps() > task.horizon // task.subgoal_period:
            raise ConfigError(
                f"--segment-length {self.segment_length} exceeds the {task.horizon // task.subgoal_period} "
                f"higher-level steps of a {self.env} episode; pick a smaller one"
            )
        if self.alpha <= 0:
            raise ConfigError(f"--alpha must be > 0; got {self.alpha}")
        try:
            self.teacher_model.validate()
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc

    def segment_steps(self) -> int:
        """Higher-level steps per preference segment (``segment_length``, 0 resolved to an episode; 1
        with branch pairing)."""
        task = TASKS[self.env]
        if self.pairing == "branch":
            return 1
        return self.segment_length or task.horizon // task.subgoal_period

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "TrainConfig":
        data = dict(data)
        lower = SACConfig(**data.pop("lower"))
        teacher_model = TeacherConfig(**data.pop("teacher_model"))
        return cls(lower=lower, teacher_model=teacher_model, **data)

    # fields a rerun may change without starting a different experiment
    RESUMABLE = ("steps", "minutes", "run_dir", "eval_every", "eval_episodes", "log_every", "checkpoint_every", "torch_threads")

    def check_same_experiment(self, saved: dict) -> None:
        """A run folder belongs to one experiment; refuse to mix configs in it."""
        try:  # fields added since the folder was made take their defaults
            saved = json.loads(json.dumps(self.from_dict(saved).to_dict()))
        except (TypeError, KeyError):  # a field this version does not know: compared as saved, so it differs
            pass
        mine = {k: v for k, v in json.loads(json.dumps(self.to_dict())).items() if k not in self.RESUMABLE}
        theirs = {k: v for k, v in saved.items() if k not in self.RESUMABLE}
        diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
        if diff:
            shown = ", ".join(f"{k}={theirs.get(k)!r} (now {mine.get(k)!r})" for k in diff[:3])
            raise ConfigError(
                f"run folder {self.resolved_run_dir()} was made by another config ({shown}); "
                "rerun with the same flags to resume, or pick a new --run-dir"
            )


MAZE_PLAN = {"higher_arch": "plan", "higher_plan_reach": 3, "higher_init_log_std": -3.0, "higher_updates": 8}
"""The maze's π_U by default (every label learner that proposes subgoals): a
categorical over the free cells within 3 maze steps of the gripper or the goal (``trainer.higher.MazePlanner``),
its mode the goal at the start, 8 DPO steps an episode while labels last. Measured (benchmarks/LEARNER.md, ninth round): 0.78 success over 3 seeds in
45 minutes against HIER's 0.33."""
MAZE_BRANCH = {"pairing": "branch", "branch_against": "mode", "branch_near": 3, "branch_candidates": 2,
               "branches_per_episode": 1, "query_ratio": 3, "query_selection": "uncertain"}
"""The maze's pairs by default, with the plan π_U: once an episode, two cells within 3 maze steps drawn
from the saved state beside π_U's mode, k steps each, so a label compares subgoals from one state; of
the 3 pairs a branch step makes, the one whose implied preference under π_U is nearest 0.5 is sent
(active selection), so the labels last the run. Measured (benchmarks/LEARNER.md, eleventh round): 0.81 over 3 seeds
in 45 minutes with about 650–830 labels, against 0.78 with every pair sent and 1,000 labels. On a VM 2.5× as
fast (twenty-fifth round) the 1,000 labels are spent by 255k env steps, and the random pick of the same pool
scores about as well (0.785 against 0.805, 2 seeds each); every pair labelled, without a budget, 0.817."""
PNP_GRASPED = {"grasped_start": 0.5}
"""pick_and_place's training resets by default, for every algo: half start with the block held and
lifted (the demonstration's grasped state) under the reset's goal, as HER's did; evaluation starts from
Fetch's own reset. Measured (benchmarks/LEARNER.md, sixteenth round): DIPPER 0.757 over 3 seeds in 60 minutes against
0.570 without; its air goals 0.52 against 0.13 (means over the same seeds)."""
KITCHEN_RECIPE = {"n_batches": 90, "grasped_start": 0.5}
"""The kitchen's training by default, for every algo: 90 SAC batches an episode (0.4 per env step,
pick-and-place's 20 per 49 steps; 20 gives 0.09 on the kitchen's 225-step episodes) and half the
training resets with the hand on the handle (the demonstration's grasped state); a label learner's π_U
also starts narrow about the goal (``KITCHEN_NARROW``). Measured (benchmarks/LEARNER.md, seventeenth round): the three
together open the door on every held-out seed after 14 minutes on 3 seeds of 3; 60 minutes of
``--n-batches 90`` alone, and 15 minutes of it with grasped starts, 0.00."""
KITCHEN_NARROW = {"higher_init_log_std": -3.0}
"""The kitchen's π_U start for label learners: log σ −3 about the goal, so the first subgoals are near
g* and the primitive's training episodes look like the evaluation's (−1 asks for points all over the
4-D box, most of which the arm cannot reach from where it is)."""
PLAN_LEARNERS = tuple(algo for algo in LABEL_LEARNERS if algo not in ACTION_LEARNERS)
"""The algos the maze's plan π_U serves by default (dpo-flat proposes no subgoals). dipper-reparam's
feasibility term is then eq. 10's exact sum over the cells; before the thirty-ninth round it kept the MLP
π_U by default (its measurements before the plan; ``--higher-arch mlp`` gives it back)."""
TASK_ALGOS = {"maze": "dipper-reparam"}
"""The algo `dipper train --env ENV` trains when --algo is not given, where it is not ``TrainConfig.algo``'s
dipper-feasible. Measured (benchmarks/LEARNER.md, rounds 35–39): on the maze, with the plan π_U at the bound
of 3, eq. 10's term −λ E_{π_U} V_L^k scores 0.806 on 500 held-out mazes against λ = 0's (dipper-no-v)
0.759 over 8 paired seeds, +0.047 (t interval [+0.010, +0.085]), ahead on 8 of 8; 0.824 against 0.781 over
12 paired seeds on 100 mazes. dipper-feasible with the same recipe: 0.810 over 3 seeds. Not on pick_and_place:
there the term drew π_U to subgoals that leave the block where it is (round 41, seed 3: 0.03 against λ = 0's 0.93)."""


def default_algo(env: str) -> str:
    """The algo `dipper train --env ENV` trains unless --algo says otherwise (``TASK_ALGOS``)."""
    return TASK_ALGOS.get(env, TrainConfig.algo)


TASK_SWITCHES = ("higher_arch", "pairing", "segment_length")
"""The flags a group of ``task_defaults`` depends on (a group is dropped when one asks for something else)."""


def task_switches(args: list[str]) -> tuple[dict[str, str], dict[str, object]]:
    """The --env and --algo given in ``args`` and the ``TASK_SWITCHES`` flags given, read before tyro
    parses them (the defaults it shows and fills in depend on them)."""
    import argparse

    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    for name in ("env", "algo", *TASK_SWITCHES):
        parser.add_argument(f"--{name.replace('_', '-')}", f"--{name}", dest=name)
    known, _ = parser.parse_known_args(args)
    given: dict[str, object] = {k: v for k, v in vars(known).items() if v is not None and k not in ("env", "algo")}
    if "segment_length" in given:
        try:
            given["segment_length"] = int(given["segment_length"])
        except ValueError:
            pass  # tyro refuses it with its own message
    return {k: getattr(known, k) for k in ("env", "algo") if getattr(known, k) is not None}, given


def task_defaults(env: str, algo: str | None = None, given: dict[str, object] | None = None,
                  base: TrainConfig | None = None) -> TrainConfig:
    """The defaults of `dipper train --env ENV --algo ALGO` (``base``'s other fields; no ``algo``: the
    task's, ``default_algo``): on the maze, a
    label learner gets ``MAZE_PLAN`` and ``MAZE_BRANCH``; on pick_and_place every algo gets
    ``PNP_GRASPED``; on the kitchen every algo gets ``KITCHEN_RECIPE`` and a subgoal-proposing label
    learner ``KITCHEN_NARROW`` too; every other task and algo, the dataclass's.

    ``given`` holds the flags the user passed that a group depends on (``higher_arch``, ``pairing``,
    ``segment_length``): a group is left out when one of them asks for something else (for example
    ``--pairing same-start`` keeps the plan π_U and drops the branch settings), so no default
    contradicts an explicit flag.
    """
    given = given or {}
    algo = algo or default_algo(env)
    config = dataclasses.replace(base or TrainConfig(), env=env, algo=algo)
    if env == "pick_and_place":
        return dataclasses.replace(config, **PNP_GRASPED)
    if env == "kitchen":
        narrow = KITCHEN_NARROW if algo in LABEL_LEARNERS and algo not in ACTION_LEARNERS else {}
        return dataclasses.replace(config, **KITCHEN_RECIPE, **narrow)
    plan = given.get("higher_arch", "plan" if algo in PLAN_LEARNERS else "mlp") == "plan"
    if env != "maze" or algo not in LABEL_LEARNERS or algo in ACTION_LEARNERS or not plan:
        return config
    changes = dict(MAZE_PLAN)
    if given.get("pairing", "branch") == "branch" and given.get("segment_length", 0) in (0, 1):
        changes.update(MAZE_BRANCH)
    return dataclasses.replace(config, **changes)


CHECKPOINT = "checkpoint.pt"
"""The run folder's checkpoint (``trainer.train.Trainer.state_dict``)."""
CONFIG = "config.json"
"""The run folder's configuration, written once when the folder is made."""


def unreadable_checkpoint(path: Path, exc: Exception) -> ConfigError:
    return ConfigError(f"checkpoint {path} is unreadable ({type(exc).__name__}); move it away to start over, "
                       "or pick a new --run-dir (nothing was changed)")


def check_checkpoint_file(path: Path) -> None:
    """``unreadable_checkpoint`` unless ``path`` is a whole torch.save archive (a zip whose every
    member's CRC checks): a damaged or foreign file is refused without importing torch."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
            if bad is not None or not any(name.endswith("data.pkl") for name in archive.namelist()):
                raise zipfile.BadZipFile(f"member {bad} is damaged" if bad else "no data.pkl")
    except (OSError, zipfile.BadZipFile, EOFError) as exc:
        raise unreadable_checkpoint(path, exc) from exc


def prepare_run_dir(config: TrainConfig, load: bool = True) -> tuple[Path, dict | None]:
    """Check the run folder before anything is written (its config.json must be the same
    experiment, its checkpoint readable), make it, and return it with its checkpoint, if any. Without
    ``load`` the checkpoint is only checked as a file (``check_checkpoint_file``) and None is
    returned: nothing imports torch, so `dipper serve` starts its trainer sooner."""
    run_dir = config.resolved_run_dir()
    config_path = run_dir / CONFIG
    if config_path.exists():
        try:
            saved = json.loads(config_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"{config_path} is unreadable ({exc}); fix or remove it, or pick a new --run-dir") from exc
        config.check_same_experiment(saved)
    checkpoint = None
    if (run_dir / CHECKPOINT).exists():
        if load:
            from trainer.train import load_checkpoint

            checkpoint = load_checkpoint(run_dir / CHECKPOINT)
        else:
            check_checkpoint_file(run_dir / CHECKPOINT)
    run_dir.mkdir(parents=True, exist_ok=True)
    if not config_path.exists():
        config_path.write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    return run_dir, checkpoint
