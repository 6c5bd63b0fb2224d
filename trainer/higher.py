"""The higher-level policy π_U(g | s, g*): a tanh-squashed Gaussian over the subgoal box."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

LOG_STD_MIN, LOG_STD_MAX = -5.0, 1.0


def mlp(in_dim: int, out_dim: int, hidden: int, layers: int) -> nn.Sequential:
    modules: list[nn.Module] = []
    for _ in range(layers):
        modules += [nn.Linear(in_dim, hidden), nn.ReLU()]
        in_dim = hidden
    modules.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*modules)


class MazeEncoder(nn.Module):
    """Convolutional features of the maze for π_U (``--higher-arch conv``): which way around the walls.

    An MLP on the flat 110-cell grid has to learn every wall layout separately; measured offline
    (``benchmarks/offline_dpo.py``), one cloned from 1,500 shortest-path waypoints of 100 mazes
    scored below the goal-proposing π_U it started from. Here the grid is an image with three
    channels: the walls, and Gaussian blobs (σ = one cell) at the gripper and at the goal; three
    3×3 convolutions see walls, gripper and goal side by side wherever they are, a linear layer
    turns them into ``out`` features. Input: the raw (unnormalised) higher-level input
    [state (gripper x, y, z first), cells row-major, desired goal].
    """

    def __init__(self, grid_shape: tuple[int, int], grid_origin: np.ndarray, cell_size: float, state_dim: int,
                 channels: int = 32, out: int = 128):
        super().__init__()
        rows, cols = grid_shape
        centres = np.stack(np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij"), -1)
        centres = np.asarray(grid_origin, np.float64) + (centres + 0.5) * cell_size  # (H, W, 2) world x, y
        self.register_buffer("centres", torch.as_tensor(centres, dtype=torch.float32))
        self.grid_shape, self.state_dim, self.cell_size = (rows, cols), state_dim, float(cell_size)
        self.conv = nn.Sequential(
            nn.Conv2d(3, channels, 3, padding=1), nn.ReLU(),
            nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(),
            nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(),
        )
        self.head = nn.Sequential(nn.Linear(channels * rows * cols, out), nn.ReLU())
        self.out_dim = out

    def _blob(self, xy: torch.Tensor) -> torch.Tensor:
        gap = ((self.centres - xy[:, None, None, :]) ** 2).sum(-1)  # (B, H, W)
        return torch.exp(-gap / (2 * self.cell_size**2))

    def forward(self, raw: torch.Tensor) -> torch.Tensor:
        rows, cols = self.grid_shape
        batch = raw.shape[:-1]
        raw = raw.reshape(-1, raw.shape[-1])
        walls = raw[:, self.state_dim : self.state_dim + rows * cols].reshape(-1, rows, cols)
        image = torch.stack([walls, self._blob(raw[:, :2]), self._blob(raw[:, -3:-1])], dim=1)
        return self.head(self.conv(image).flatten(1)).reshape(*batch, self.out_dim)


class SubgoalPolicy(nn.Module):
    """π_U(g | s, g*) with g = low + (tanh(u) + 1)/2 · (high − low), u ~ N(μ, σ(s, g*)).

    μ = atanh(a) + f(s, g*), where a is an optional *anchor* point in the box mapped to [-1, 1]
    (the desired goal g*, or the current achieved goal as HIRO's relative subgoals do): at
    initialisation f ≈ 0, so the policy starts by proposing its anchor and learns offsets from it.
    Without an anchor, μ = f(s, g*) (absolute subgoals). Inputs are normalised by the caller (the
    trainer owns the normaliser, saved in its checkpoints).
    """

    def __init__(self, input_dim: int, subgoal_low: np.ndarray, subgoal_high: np.ndarray, hidden: int, layers: int,
                 init_log_std: float = 0.0, encoder: MazeEncoder | None = None):
        super().__init__()
        # with an encoder, inputs are [normalised input (input_dim), raw input (input_dim)]; the MLP
        # sees the normalised one and the encoder's features of the raw one
        self.encoder, self.input_dim = encoder, input_dim
        low = torch.as_tensor(subgoal_low, dtype=torch.float32)
        high = torch.as_tensor(subgoal_high, dtype=torch.float32)
        self.register_buffer("low", low)
        self.register_buffer("half_range", (high - low) / 2)
        self.subgoal_dim = int(low.shape[0])
        self.net = mlp(input_dim + (encoder.out_dim if encoder else 0), 2 * self.subgoal_dim, hidden, layers)
        # a near-zero last layer: the first subgoals are the anchor (or the box centre) with σ = e^init_log_std in u
        nn.init.uniform_(self.net[-1].weight, -1e-3, 1e-3)
        nn.init.zeros_(self.net[-1].bias)
        nn.init.constant_(self.net[-1].bias[self.subgoal_dim :], init_log_std)

    def gaussian(self, inputs: torch.Tensor, anchor: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log std of the pre-tanh Gaussian over u (the subgoal is the squashed u)."""
        if self.encoder is not None:
            inputs = torch.cat([inputs[..., : self.input_dim], self.encoder(inputs[..., self.input_dim :])], -1)
        offset, log_std = self.net(inputs).chunk(2, dim=-1)
        mean = offset if anchor is None else self._unsquash(anchor, margin=1e-3) + offset
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def _unsquash(self, subgoal: torch.Tensor, margin: float) -> torch.Tensor:
        return torch.atanh(((subgoal - self.low) / self.half_range - 1).clamp(-1 + margin, 1 - margin))

    def _squash(self, u: torch.Tensor) -> torch.Tensor:
        return self.low + (torch.tanh(u) + 1) * self.half_range

    def log_prob(self, inputs: torch.Tensor, subgoal: torch.Tensor, anchor: torch.Tensor | None = None) -> torch.Tensor:
        """log π_U(g | s, g*) of given subgoals, summed over subgoal dimensions: shape inputs[:-1]."""
        mean, log_std = self.gaussian(inputs, anchor)
        u = self._unsquash(subgoal, margin=1e-5)
        gaussian = -0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        # change of variables through tanh and the box scaling: log |dg/du| = log(1 − tanh²u) + log half_range
        log_det = 2 * (math.log(2) - u - F.softplus(-2 * u)) + torch.log(self.half_range)
        return (gaussian - log_det).sum(dim=-1)

    def sample(self, inputs: torch.Tensor, anchor: torch.Tensor | None = None, deterministic: bool = False,
               widen: float = 0.0) -> torch.Tensor:
        """A subgoal per input row; reparameterised, so it is differentiable w.r.t. the policy.
        ``widen`` adds that many nats to log σ for this draw (an exploratory alternative)."""
        mean, log_std = self.gaussian(inputs, anchor)
        u = mean if deterministic else mean + (log_std + widen).exp() * torch.randn_like(mean)
        return self._squash(u)


class RandomValue(nn.Module):
    """``--algo dipper-random``'s V_rand(s, g): a fixed random function in place of the primitive's
    value V_L^k in eq. 9's reference π_ref ∝ exp(m · V) (and so in eq. 15's λΔV term), Fig. 5's
    DIPPER with a random reference policy.

    The network has the lower level's critic's width and depth (an ``EnsembleMLP`` of one member)
    on V's own inputs (s, g). It is drawn from a generator seeded with ``seed`` and never trained (no
    parameter requires grad or is given to an optimiser). Its inputs are fixed maps, not the
    primitive's running normalisers, so its values never move while the lower level trains: s
    clipped to ±``clip`` and scaled by 1/√S, g mapped from the subgoal box to [−1, 1] and scaled by
    1/√G, so the state and the subgoal weigh alike whatever their sizes. Weights are Gaussian, the
    first layer N(0, 1) (its input has norm of order 1), the others N(0, 2/fan_in) (He), biases 0,
    so the raw output has a spread of order 1 over the subgoal box rather than a near-constant.
    The output is squashed into V_L^k's range [−1/(1−γ), 0] (the returns of the sparse −1/0
    reward): V_rand = −σ(raw) / (1 − γ). Its weights are saved in the checkpoint (``Trainer.
    state_dict``, loaded back on resume); built again from the same seed they are the same too.
    """

    def __init__(self, obs_dim: int, goal_low: np.ndarray, goal_high: np.ndarray, hidden: int, layers: int,
                 gamma: float, seed: int, clip: float = 5.0) -> None:
        super().__init__()
        from trainer.sac import EnsembleMLP

        goal_low, goal_high = (torch.as_tensor(np.asarray(x, np.float32)) for x in (goal_low, goal_high))
        generator = torch.Generator().manual_seed(seed)
        self.net = EnsembleMLP(1, obs_dim + goal_low.shape[0], hidden, layers, 1, generator).requires_grad_(False)
        with torch.no_grad():
            for i, (weight, bias) in enumerate(zip(self.net.weights, self.net.biases)):
                std = 1.0 if i == 0 else math.sqrt(2.0 / weight.shape[1])
                weight.copy_(torch.randn(weight.shape, generator=generator) * std)
                bias.zero_()
        self.register_buffer("goal_center", (goal_high + goal_low) / 2)
        self.register_buffer("goal_half", ((goal_high - goal_low) / 2).clamp_min(1e-6))
        self.obs_dim, self.goal_dim = obs_dim, goal_low.shape[0]
        self.scale = 1.0 / (1.0 - gamma)
        self.clip = clip

    @torch.no_grad()
    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """V_rand for (B, obs_dim) observations and (B, G) goals: (B,) values in [−1/(1−γ), 0]."""
        obs = torch.as_tensor(obs, dtype=torch.float32).clamp(-self.clip, self.clip) / math.sqrt(self.obs_dim)
        goal = (torch.as_tensor(goal, dtype=torch.float32) - self.goal_center) / self.goal_half
        raw = self.net(obs, goal / math.sqrt(self.goal_dim))[0, :, 0]
        return -self.scale * torch.sigmoid(raw)
