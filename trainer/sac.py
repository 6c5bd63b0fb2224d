"""Goal-conditioned SAC with hindsight experience replay (HER).

DIPPER uses one such agent as the lower-level primitive (observation = gripper state and maze
context, goal = the subgoal the higher level predicted) and its value ``V_{pi_L}(s, g)`` in the
primitive regularisation term of the higher-level objective (§4, eq. 11); the HIER baseline uses a
second one as the higher level (action = subgoal in [-1, 1]^3, goal = desired goal).
Hyper-parameters follow appendix A.2.1.

Reading order: ``SACConfig`` (``trainer/sac_config.py``) -> ``Normalizer`` -> ``HERBuffer`` (storage and 'future'
relabelling) -> ``EnsembleMLP`` (the networks) -> ``GoalSAC`` (acting, ``value`` and the one
gradient step in ``GoalSAC.update``).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from trainer.sac_config import SACConfig

TensorLike = np.ndarray | torch.Tensor


class Transition(NamedTuple):
    """A batch of relabelled transitions, numpy arrays with a leading batch axis."""

    obs: np.ndarray
    """(B, S + C) observation at t: state_t followed by the episode's context."""
    goal: np.ndarray
    """(B, G) goal the transition is conditioned on (relabelled or original)."""
    action: np.ndarray
    """(B, A) action taken at t."""
    reward: np.ndarray
    """(B,) sparse reward: 0 if achieved_{t+1} is within the threshold of goal, else -1."""
    next_obs: np.ndarray
    """(B, S + C) observation at t + 1."""
    done: np.ndarray | None = None
    """(B,) 1 where the transition ends the return (no bootstrap from t + 1: HAC's subgoal-testing
    penalty); None: none does."""


def goal_reward(achieved: np.ndarray, goal: np.ndarray, distance_threshold: float) -> np.ndarray:
    """Sparse goal reward -1[||achieved - goal|| > threshold] (0 when the goal is reached)."""
    far = np.linalg.norm(achieved - goal, axis=-1) > distance_threshold
    return -far.astype(np.float32)


class Normalizer:
    """Running mean/std normaliser; float64 sums, float32 numpy and torch results."""

    def __init__(self, size: int, eps: float = 0.01, clip: float = 5.0, device: torch.device | str = "cpu"):
        self.size, self.eps, self.clip = size, eps, clip
        self.device = torch.device(device)
        self.sum = np.zeros(size, np.float64)
        self.sumsq = np.zeros(size, np.float64)
        self.count = 0
        self._refresh()

    def update(self, x: TensorLike) -> None:
        """Add the rows of ``x`` (any leading shape, last axis ``size``) to the statistics."""
        if isinstance(x, torch.Tensor):
            x = x.detach().cpu().numpy()
        x = np.asarray(x, np.float64).reshape(-1, self.size)
        self.sum += x.sum(axis=0)
        self.sumsq += np.square(x).sum(axis=0)
        self.count += len(x)
        self._refresh()

    def _refresh(self) -> None:
        """Recompute mean and std; std is floored at eps so constant inputs map to 0."""
        n = max(self.count, 1)
        mean = self.sum / n
        var = np.maximum(self.eps**2, self.sumsq / n - np.square(mean))
        self.mean = mean.astype(np.float32)
        self.std = np.sqrt(var).astype(np.float32)
        self._mean_t = torch.as_tensor(self.mean, device=self.device)
        self._std_t = torch.as_tensor(self.std, device=self.device)

    def normalize(self, x: TensorLike) -> TensorLike:
        """(x - mean) / std clipped to +-clip; torch in (differentiable) -> torch out, numpy -> numpy."""
        if isinstance(x, torch.Tensor):
            return ((x - self._mean_t) / self._std_t).clamp(-self.clip, self.clip)
        return np.clip((np.asarray(x, np.float32) - self.mean) / self.std, -self.clip, self.clip)

    def state_dict(self) -> dict[str, Any]:
        """Statistics as tensors (loadable with ``torch.load(weights_only=True)``)."""
        return {
            "sum": torch.from_numpy(self.sum.copy()),
            "sumsq": torch.from_numpy(self.sumsq.copy()),
            "count": self.count,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore the statistics saved by ``state_dict``."""
        self.sum = np.asarray(state["sum"], np.float64).copy()
        self.sumsq = np.asarray(state["sumsq"], np.float64).copy()
        self.count = int(state["count"])
        self._refresh()


class Ring:
    """A ring of ``capacity`` rows in the arrays named by ``_ARRAYS`` (first axis), written at ``pos``;
    its checkpoint holds only the rows filled."""

    _ARRAYS: tuple[str, ...] = ()
    capacity: int
    pos: int
    full: bool

    def __len__(self) -> int:
        """Number of rows stored."""
        return self.capacity if self.full else self.pos

    def _advance(self) -> None:
        self.pos = (self.pos + 1) % self.capacity
        self.full = self.full or self.pos == 0

    def state_dict(self) -> dict[str, Any]:
        """The stored rows only (not the empty capacity), for checkpoints.

        The arrays are views, not copies (a full A.2.1 buffer is 0.5 GB): write them out before
        the buffer changes, e.g. with ``np.savez``, which streams them to disk.
        """
        filled = len(self)
        return {"pos": self.pos, "full": self.full, **{name: getattr(self, name)[:filled] for name in self._ARRAYS}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        first = self._ARRAYS[0]
        filled = len(state[first])
        if filled > self.capacity or any(state[n].shape[1:] != getattr(self, n).shape[1:] for n in self._ARRAYS):
            raise ValueError(f"saved {type(self).__name__} of shape {state[first].shape} does not fit "
                             f"{getattr(self, first).shape}")
        for name in self._ARRAYS:
            getattr(self, name)[:filled] = state[name]
        self.pos, self.full = int(state["pos"]), bool(state["full"])


class HERBuffer(Ring):
    """Episode ring buffer with HER 'future' relabelling.

    Storage is per episode so that the constant part of the observation (the maze's 110 cells)
    is kept once per episode instead of once per step; a transition's observation is
    ``concat(state_t, context)``. Arrays come from ``np.zeros``, whose pages the OS only maps when
    written, so resident memory grows with the episodes stored (about 12 KB per 225-step maze
    episode, 0.54 GB when A.2.1's 1e7 transitions are full).
    """

    def __init__(
        self,
        n_episodes: int,
        horizon: int,
        state_dim: int,
        context_dim: int,
        goal_dim: int,
        action_dim: int,
        replay_k: int = 4,
        distance_threshold: float = 0.05,
        future_window: int = 0,
    ):
        self.n_episodes = self.capacity = n_episodes
        self.horizon = horizon
        self.future_window = future_window  # 0: 'future' goals up to the episode's end
        self.future_p = 1.0 - 1.0 / (1.0 + replay_k)
        self.distance_threshold = distance_threshold
        self.context = np.zeros((n_episodes, context_dim), np.float32)
        self.state = np.zeros((n_episodes, horizon + 1, state_dim), np.float32)
        self.achieved = np.zeros((n_episodes, horizon + 1, goal_dim), np.float32)
        self.goal = np.zeros((n_episodes, horizon, goal_dim), np.float32)
        self.action = np.zeros((n_episodes, horizon, action_dim), np.float32)
        self.pos = 0
        self.full = False

    def store_episode(
        self, context: np.ndarray, state: np.ndarray, achieved: np.ndarray, goal: np.ndarray, action: np.ndarray
    ) -> None:
        """Store one episode: context (C,), state (T+1, S), achieved (T+1, G), goal (T, G), action (T, A)."""
        T = self.horizon
        if len(state) != T + 1 or len(achieved) != T + 1 or len(goal) != T or len(action) != T:
            raise ValueError(f"episode lengths must be T+1 (state, achieved) and T (goal, action) with T={T}")
        i = self.pos
        self.context[i], self.state[i], self.achieved[i] = context, state, achieved
        self.goal[i], self.action[i] = goal, action
        self._advance()

    def sample(self, batch_size: int, rng: np.random.Generator) -> Transition:
        """Uniform transitions; with probability future_p the goal becomes a later achieved goal."""
        if len(self) == 0:
            raise ValueError("cannot sample from an empty buffer")
        T = self.horizon
        ep = rng.integers(0, len(self), batch_size)
        t = rng.integers(0, T, batch_size)
        # 'future' strategy: t' uniform in (t, T] (or (t, t + window]); achieved has T + 1 entries,
        # so t' = T is valid.
        span = T - t if not self.future_window else np.minimum(T - t, self.future_window)
        future_t = t + 1 + (rng.random(batch_size) * span).astype(np.int64)
        relabel = rng.random(batch_size) < self.future_p
        goal = np.where(relabel[:, None], self.achieved[ep, future_t], self.goal[ep, t])
        # Reward is recomputed for the (possibly new) goal from the achieved goal after the action.
        reward = goal_reward(self.achieved[ep, t + 1], goal, self.distance_threshold)
        context = self.context[ep]
        obs = np.concatenate([self.state[ep, t], context], axis=1)
        next_obs = np.concatenate([self.state[ep, t + 1], context], axis=1)
        return Transition(obs, goal, self.action[ep, t], reward, next_obs)

    _ARRAYS = ("state", "context", "achieved", "goal", "action")


class PenaltyBuffer(Ring):
    """HAC's subgoal-testing penalties (Levy et al. 2019): transitions (s, a, g) whose subgoal a was
    tested and missed, each with reward ``penalty`` and no bootstrap (``Transition.done``), kept for
    the goal g they were proposed for (never relabelled). A ring of ``capacity`` transitions."""

    def __init__(self, capacity: int, obs_dim: int, goal_dim: int, action_dim: int, penalty: float):
        self.capacity, self.penalty = capacity, penalty
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.goal = np.zeros((capacity, goal_dim), np.float32)
        self.action = np.zeros((capacity, action_dim), np.float32)
        self.pos = 0
        self.full = False

    def add(self, obs: np.ndarray, goal: np.ndarray, action: np.ndarray) -> None:
        """Penalties (N, S + C), (N, G), (N, A)."""
        for row in zip(obs, goal, action):
            self.obs[self.pos], self.goal[self.pos], self.action[self.pos] = row
            self._advance()

    def sample(self, batch_size: int, rng: np.random.Generator) -> Transition:
        i = rng.integers(0, len(self), batch_size)
        return Transition(self.obs[i], self.goal[i], self.action[i], np.full(batch_size, self.penalty, np.float32),
                          self.obs[i], np.ones(batch_size, np.float32))

    _ARRAYS = ("obs", "goal", "action")


def mix(first: Transition, second: Transition) -> Transition:
    """One batch of two (``done`` zeros where one of them has none)."""
    def done(batch: Transition) -> np.ndarray:
        return np.zeros(len(batch.reward), np.float32) if batch.done is None else batch.done

    return Transition(*(np.concatenate(parts) for parts in zip(first[:5], second[:5])),
                      np.concatenate([done(first), done(second)]))


class EnsembleMLP(nn.Module):
    """``n`` independent ReLU MLPs evaluated together: one ``baddbmm`` per layer on stacked weights.

    The twin critics are ``n=2`` (one batched matmul instead of two), the actor is ``n=1``.
    Initialisation matches ``nn.Linear`` (U(+-1/sqrt(fan_in)) for weights and biases).
    """

    def __init__(self, n: int, in_dim: int, hidden: int, layers: int, out_dim: int, generator: torch.Generator):
        super().__init__()
        dims = [in_dim] + [hidden] * layers + [out_dim]
        self.n = n
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(dims[:-1], dims[1:]):
            bound = 1.0 / math.sqrt(fan_in)
            weight = torch.empty(n, fan_in, fan_out).uniform_(-bound, bound, generator=generator)
            bias = torch.empty(n, 1, fan_out).uniform_(-bound, bound, generator=generator)
            self.weights.append(nn.Parameter(weight))
            self.biases.append(nn.Parameter(bias))

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        """Inputs (B, d_1), ..., (B, d_k) with sum d_i = in_dim, concatenated -> (n, B, out_dim)."""
        return self.hidden_and_output(torch.cat(inputs, dim=-1) if len(inputs) > 1 else inputs[0])[1]

    def hidden_and_output(self, x: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
        """Post-ReLU activations of each hidden layer, (n, B, hidden), and the output for (B, in_dim) x."""
        h = x.expand(self.n, *x.shape)
        hidden = []
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            if i > 0:
                # ReLU in place: baddbmm's backward needs only its inputs, so overwriting its
                # output is safe and saves one (n, B, hidden) tensor and memory pass per layer.
                h = h.relu_()
                hidden.append(h)
            h = torch.baddbmm(b, h, w)
        return hidden, h


class _EnsembleMin(torch.autograd.Function):
    """min_i Q_i(x, a) over an ``EnsembleMLP``; differentiable w.r.t. x and a, weights held constant.

    The gradient of a minimum flows through one member per sample (the argmin; ties, a measure-zero
    event, go to the first), so the backward sends each row through that member only: half the
    matmuls of autograd's dense backward through both critics, and no weight gradients.
    """

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, a: torch.Tensor, net: EnsembleMLP) -> torch.Tensor:
        hidden, out = net.hidden_and_output(torch.cat([x, a], dim=-1))
        q, member = out.squeeze(-1).min(dim=0)
        # Detached weights share the version counter, so an optimiser step before backward raises.
        ctx.save_for_backward(member, *hidden, *(w.detach() for w in net.weights))
        ctx.x_dim = x.shape[-1]
        return q

    @staticmethod
    def backward(ctx: Any, grad_q: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None, None]:
        member, *saved = ctx.saved_tensors
        hidden, weights = saved[: len(saved) // 2], saved[len(saved) // 2 :]
        need_x, need_a = ctx.needs_input_grad[:2]
        first = 0 if need_x else ctx.x_dim  # first input column whose gradient is needed
        grad_in = grad_q.new_zeros(len(grad_q), weights[0].shape[1] - first)
        for i in range(len(weights[0])):
            rows = (member == i).nonzero().squeeze(1)
            g = grad_q[rows, None] @ weights[-1][i].T  # dq / d(last hidden activation)
            for k in reversed(range(len(hidden))):
                w = weights[k][i] if k > 0 else weights[0][i, first:]
                g = (g * (hidden[k][i, rows] > 0)) @ w.T  # back through ReLU k, then layer k
            grad_in[rows] = g
        grad_x = grad_in[:, : ctx.x_dim] if need_x else None
        grad_a = grad_in[:, ctx.x_dim - first :] if need_a else None
        return grad_x, grad_a, None


def ensemble_min(net: EnsembleMLP, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """(B,) min over the members of net(x, a); gradients reach x and a, never net's weights."""
    return _EnsembleMin.apply(x, a, net)


@contextlib.contextmanager
def frozen(*modules: nn.Module) -> Iterator[None]:
    """Build the graph without edges into these parameters (gradients still flow *through* them)."""
    params = [p for m in modules for p in m.parameters()]
    flags = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, flag in zip(params, flags):
            p.requires_grad_(flag)


LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


class GoalSAC:
    """Goal-conditioned SAC: tanh-Gaussian actor, twin Q critics with Polyak targets, fixed alpha.

    Inputs are ``obs`` (B, obs_dim) and ``goal`` (B, goal_dim), each clipped to +-clip_obs and
    normalised by its own running ``Normalizer`` before entering the networks.
    """

    def __init__(
        self,
        obs_dim: int,
        goal_dim: int,
        action_dim: int,
        config: SACConfig,
        seed: int = 0,
        device: torch.device | str = "cpu",
    ):
        self.obs_dim, self.goal_dim, self.action_dim = obs_dim, goal_dim, action_dim
        self.config = config
        self.device = torch.device(device)
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        init_gen = torch.Generator().manual_seed(seed)
        c = config
        critic_in = obs_dim + goal_dim + action_dim
        self.actor = EnsembleMLP(1, obs_dim + goal_dim, c.hidden, c.layers, 2 * action_dim, init_gen).to(self.device)
        self.critic = EnsembleMLP(2, critic_in, c.hidden, c.layers, 1, init_gen).to(self.device)
        self.critic_target = EnsembleMLP(2, critic_in, c.hidden, c.layers, 1, init_gen).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=c.lr_actor, fused=True)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=c.lr_critic, fused=True)
        self.obs_normalizer = Normalizer(obs_dim, c.norm_eps, c.norm_clip, self.device)
        self.goal_normalizer = Normalizer(goal_dim, c.norm_eps, c.norm_clip, self.device)
        self._online = list(self.critic.parameters())
        self._target = list(self.critic_target.parameters())

    # ----- inputs -------------------------------------------------------------------------------
    def _tensor(self, x: TensorLike) -> torch.Tensor:
        """float32 tensor on the agent's device; a torch input keeps its autograd graph."""
        if isinstance(x, torch.Tensor):
            return x.to(self.device, torch.float32)
        return torch.as_tensor(np.asarray(x, np.float32), device=self.device)

    def _inputs(self, obs: TensorLike, goal: TensorLike) -> torch.Tensor:
        """concat(normalised obs, normalised goal), torch ops throughout so goal gradients flow."""
        clip = self.config.clip_obs
        o = self.obs_normalizer.normalize(self._tensor(obs).clamp(-clip, clip))
        g = self.goal_normalizer.normalize(self._tensor(goal).clamp(-clip, clip))
        return torch.cat([o, g], dim=-1)

    def transition_inputs(self, batch: Transition) -> torch.Tensor:
        """[normalised s, normalised g, a] of each transition (``trainer.dac.Discriminator``'s input)."""
        return torch.cat([self._inputs(batch.obs, batch.goal), self._tensor(batch.action)], -1)

    def update_normalizers(self, obs: TensorLike, goal: TensorLike) -> None:
        """Add observations and goals (clipped to +-clip_obs, as they will be fed) to the statistics."""
        clip = self.config.clip_obs
        self.obs_normalizer.update(np.clip(np.asarray(obs, np.float64), -clip, clip))
        self.goal_normalizer.update(np.clip(np.asarray(goal, np.float64), -clip, clip))

    # ----- policy ---------------------------------------------------------------------------------
    def _policy(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Gaussian mean and log-std of the pre-tanh action."""
        mean, log_std = self.actor(x)[0].chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def _sample(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised a = tanh(mean + std * eps) and log pi(a | x) with the tanh correction."""
        mean, log_std = self._policy(x)
        eps = torch.randn(mean.shape, generator=self.generator, device=self.device)
        u = mean + log_std.exp() * eps
        gaussian_log_prob = -0.5 * eps.square() - log_std - 0.5 * math.log(2 * math.pi)
        # tanh change of variables (SAC paper, appendix C), with log(1 - tanh(u)^2) written as
        # 2 (log 2 - u - softplus(-2u)) so it stays finite for large |u|.
        log_det = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
        return torch.tanh(u), (gaussian_log_prob - log_det).sum(dim=-1)

    @contextlib.contextmanager
    def acting_noise(self, seed: int) -> Iterator[None]:
        """Draw exploration noise from fresh generators seeded with ``seed`` inside the block (the
        learning updates keep their own): two rollouts acting under the same seed get the same
        sequence of noise, random actions at the same steps (common random numbers)."""
        saved = self.rng, self.generator
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        try:
            yield
        finally:
            self.rng, self.generator = saved

    @torch.no_grad()
    def act(self, obs: TensorLike, goal: TensorLike, explore: bool) -> np.ndarray:
        """Actions for (B, obs_dim)/(B, goal_dim) inputs, or a single (obs_dim,)/(goal_dim,) pair.

        ``explore=False``: tanh(mean). ``explore=True`` (HER-style): with probability random_eps a
        uniform random action, otherwise the sampled action plus N(0, noise_eps), clipped to [-1, 1].
        """
        single = np.ndim(obs) == 1
        x = self._inputs(obs, goal).reshape(-1, self.obs_dim + self.goal_dim)
        if explore:
            action = self._sample(x)[0].cpu().numpy()
            c = self.config
            action = np.clip(action + c.noise_eps * self.rng.standard_normal(action.shape), -1.0, 1.0)
            random = self.rng.random(len(action)) < c.random_eps
            action[random] = self.rng.uniform(-1.0, 1.0, (int(random.sum()), self.action_dim))
        else:
            action = torch.tanh(self._policy(x)[0]).cpu().numpy()
        action = action.astype(np.float32)
        return action[0] if single else action

    def sample(self, obs: TensorLike, goal: TensorLike) -> tuple[torch.Tensor, torch.Tensor]:
        """a ~ pi(. | s, g) and log pi(a | s, g), shapes (B, action_dim) and (B,); for inspection
        (no gradient). alpha * log pi is the entropy term each soft target subtracts (``update``)."""
        with torch.no_grad():
            return self._sample(self._inputs(obs, goal))

    def q(self, obs: TensorLike, goal: TensorLike, action: TensorLike) -> torch.Tensor:
        """min_i Q_i(s, a, g) of the online critics, shape (B,); for inspection (no gradient)."""
        with torch.no_grad():
            return ensemble_min(self.critic, self._inputs(obs, goal), self._tensor(action))

    def value(self, obs: TensorLike, goal: TensorLike) -> torch.Tensor:
        """V(s, g) = min_i Q_i(s, tanh(mean(s, g)), g), shape (B,) or () for a single pair.

        Differentiable w.r.t. a ``goal`` tensor that requires grad (through both the critic's and
        the actor's goal input); the agent's own parameters get no gradient.
        """
        single = np.ndim(goal) == 1
        x = self._inputs(obs, goal).reshape(-1, self.obs_dim + self.goal_dim)
        with frozen(self.actor):
            q = ensemble_min(self.critic, x, torch.tanh(self._policy(x)[0]))
        return q[0] if single else q

    # ----- learning -------------------------------------------------------------------------------
    def update(self, batch: Transition, demo: Transition | None = None) -> dict[str, float]:
        """One gradient step of both critics and the actor, then the Polyak target update.

        With ``demo`` (transitions of a demonstration) the actor also imitates it: the Q-filtered
        behaviour-cloning loss of Nair et al. (2018), ``imitation_weight`` times the mean over the
        demo batch of ``1[Q(s, a_demo, g) > Q(s, pi(s, g), g)] * ||pi(s, g) - a_demo||^2`` with
        ``pi(s, g)`` the actor's mean action and Q the min of the twin critics: the actor copies
        the demonstration only where the critic rates the demonstrated action above its own.
        """
        c = self.config
        x = self._inputs(batch.obs, batch.goal)
        x_next = self._inputs(batch.next_obs, batch.goal)
        action = self._tensor(batch.action)
        reward = self._tensor(batch.reward)

        # Critic target: y = r + gamma (min_i Q'_i(s', a') - alpha log pi(a'|s')), a' ~ pi(.|s'),
        # clipped to the return range [-1/(1-gamma), 0] of the sparse -1/0 reward (``target_clip``), or
        # to [q_floor, 0] (``SACConfig.floor``).
        with torch.no_grad():
            next_action, next_log_prob = self._sample(x_next)
            next_q = ensemble_min(self.critic_target, x_next, next_action)
            bootstrap = c.gamma * (next_q - c.alpha * next_log_prob)
            if batch.done is not None:
                bootstrap = bootstrap * (1.0 - self._tensor(batch.done))
            target = reward + bootstrap
            if c.target_clip:
                target = target.clamp(c.floor, 0.0)
        q = self.critic(x, action).squeeze(-1)
        critic_loss = 0.5 * (q - target).square().mean(dim=1).sum()  # sum of both critics' MSE / 2, as SB3
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()

        # Actor: minimise E[alpha log pi(a|s) - min_i Q_i(s, a)], a ~ pi reparameterised. The
        # gradient reaches the actor through dQ/da only; no critic weight gradients are computed.
        pi_action, log_prob = self._sample(x)
        q_pi = ensemble_min(self.critic, x, pi_action)
        actor_loss = (c.alpha * log_prob - q_pi).mean()
        imitation = self._imitation_loss(demo) if demo is not None and c.imitation_weight > 0 else None
        if imitation is not None:
            actor_loss = actor_loss + c.imitation_weight * imitation
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()

        # target <- polyak * target + (1 - polyak) * online
        with torch.no_grad():
            torch._foreach_lerp_(self._target, self._online, 1.0 - c.polyak)
        critic_value, actor_value, q_mean = torch.stack([critic_loss, actor_loss, q.mean()]).tolist()
        losses = {"critic_loss": critic_value, "actor_loss": actor_value, "q_mean": q_mean}
        if imitation is not None:
            losses["imitation_loss"] = float(imitation.detach())
        return losses

    def _imitation_loss(self, demo: Transition) -> torch.Tensor:
        """Q-filtered behaviour cloning on demonstration transitions (``update``'s docstring)."""
        x = self._inputs(demo.obs, demo.goal)
        demo_action = self._tensor(demo.action)
        mean_action = torch.tanh(self._policy(x)[0])
        with torch.no_grad():
            q_demo = ensemble_min(self.critic, x, demo_action)
            q_policy = ensemble_min(self.critic, x, mean_action)
            keep = (q_demo > q_policy).float()
        return (keep * (mean_action - demo_action).square().sum(dim=-1)).mean()

    # ----- checkpoints ----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Networks, optimisers, normalisers and RNG states (``torch.load(weights_only=True)``-safe)."""
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "obs_normalizer": self.obs_normalizer.state_dict(),
            "goal_normalizer": self.goal_normalizer.state_dict(),
            "rng": self.rng.bit_generator.state,
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore everything saved by ``state_dict``."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.obs_normalizer.load_state_dict(state["obs_normalizer"])
        self.goal_normalizer.load_state_dict(state["goal_normalizer"])
        self.rng.bit_generator.state = state["rng"]
        self.generator.set_state(state["generator"])
