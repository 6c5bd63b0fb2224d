"""``SACConfig``: the lower level's hyper-parameters, in a module of their own (no torch) so that
``trainer.config`` and the command line load without importing torch; ``trainer.sac`` uses them."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class SACConfig:
    """Goal-conditioned SAC + HER hyper-parameters (appendix A.2.1 unless noted; the sizes are the
    CPU sizes every benchmark here ran with)."""

    hidden: int = 256
    """Units in each hidden layer of the actor and the critics (A.2.1: 512; 256 learns more per
    CPU-second, README "Defaults per task")."""
    layers: int = 3
    """Hidden layers in the actor and the critics."""
    lr_actor: float = 1e-3
    """Adam learning rate of the actor (pi_lr)."""
    lr_critic: float = 1e-3
    """Adam learning rate of the twin critics (Q_lr)."""
    batch_size: int = 256
    """Transitions per gradient step (A.2.1: 1024; 256 with twice the steps per episode learns more
    per CPU-second, README "Defaults per task")."""
    alpha: float = 0.05
    """Fixed entropy weight of SAC (no automatic tuning)."""
    gamma: float = 0.98
    """Discount factor."""
    polyak: float = 0.95
    """Target averaging after every update: target <- polyak * target + (1 - polyak) * online."""
    random_eps: float = 0.2
    """Probability of a uniformly random action while exploring."""
    noise_eps: float = 0.05
    """Std of the Gaussian noise added to the non-random exploration actions."""
    norm_clip: float = 5.0
    """Normalised observations and goals are clipped to +-norm_clip."""
    norm_eps: float = 0.01
    """Smallest standard deviation the normalisers divide by."""
    clip_obs: float = 200.0
    """Raw observations and goals are clipped to +-clip_obs before normalising."""
    replay_k: int = 4
    """HER 'future' ratio: a sampled goal is relabelled with probability 1 - 1 / (1 + replay_k)."""
    her_window: int = 0
    """HER 'future' goals come from at most this many steps ahead (0: up to the episode's end);
    the subgoal period k focuses the primitive on goals it is given k steps to reach"""
    buffer_episodes: int = 44_444
    """Replay capacity in episodes (A.2.1's 1e7 transitions at 225 steps per episode)."""
    distance_threshold: float = 0.05
    """A goal counts as reached when the achieved goal is within this Euclidean distance."""
    imitation_weight: float = 1.0
    """Weight of the Q-filtered behaviour-cloning term on demonstration transitions (Nair et al.
    2018), the paper's "additional imitation learning objective at the lower level" (§5); used
    only for tasks with a demonstration (push, pick and place, kitchen); 0 turns it off."""
    demo_batch_size: int = 128
    """Demonstration transitions (hindsight-relabelled) per gradient step of the imitation term."""
    target_clip: bool = True
    """Clamp the critics' targets to the sparse −1/0 reward's return range [−1/(1−γ), 0]; --algo dac
    turns it off (its discriminator's reward has another range)."""
    q_floor: float | None = None
    """Lower end of the critics' target clamp (target_clip); None: −1/(1−γ). HAC's higher level
    uses −H (Levy et al. 2019 bound each level's Q to [−H, 0]), so that its subgoal-testing penalty
    −H is the lowest value a subgoal can have, never a refuge from a longer way to the goal."""

    @property
    def floor(self) -> float:
        """The lowest critic target when ``target_clip``: ``q_floor``, or −1/(1−γ)."""
        return -1.0 / (1.0 - self.gamma) if self.q_floor is None else self.q_floor
