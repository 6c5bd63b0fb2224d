"""The higher-level policy π_U(g | s, g*): a tanh-squashed Gaussian over the subgoal box."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from trainer.losses import gaussian_kl

LOG_STD_MIN, LOG_STD_MAX = -5.0, 1.0
WALL_LOGIT = -1e4  # MazePlanner's logit of a wall cell: no probability, and never a subgoal's cell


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


class SharedValue:
    """The lower level's V_L^k(s, g) as the plan π_U's value channel reads it (``--higher-plan-value``):
    a callable that ``copy.deepcopy`` shares instead of copying, so π_U's KL anchor (a deep copy of
    π_U) reads the same, current primitive, and π_U's ``state_dict`` holds none of it."""

    def __init__(self, value: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], scale: float):
        self.value, self.scale = value, scale

    def __call__(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.value(obs, goal) * self.scale

    def __deepcopy__(self, memo: dict) -> "SharedValue":
        return self


@functools.lru_cache(maxsize=4096)
def maze_step_table(free_bits: bytes, grid_shape: tuple[int, int], iterations: int, gamma: float) -> np.ndarray:
    """(H·W, H·W) maze steps between every two cells of one maze (``free_bits``: its free-cell mask,
    ``np.packbits`` of the flat grid), rows the sources, whole numbers; read-only, cached per maze
    (12 KB a maze as uint8: 4,096 mazes take 50 MB)."""
    rows, cols = grid_shape
    free = torch.as_tensor(np.unpackbits(np.frombuffer(free_bits, np.uint8))[: rows * cols], dtype=torch.float32)
    cells = rows * cols
    steps = MazePlanner.value_iteration(free.reshape(1, rows, cols).expand(cells, -1, -1), torch.arange(cells),
                                        iterations, gamma)
    table = steps.round().to(torch.uint8).reshape(cells, cells).numpy()
    table.setflags(write=False)
    return table


class MazePlanner(nn.Module):
    """π_U's choice among the maze's free cells (``--higher-arch plan``, maze only).

    A value-iteration-style planning layer (Tamar et al. 2016, value iteration networks) with the
    grid's 4-neighbour moves as its fixed transition: from the gripper's cell and from the goal's
    cell, ``iterations`` rounds of v ← free · max(v, γ · max over the 4 neighbours of v) give every
    free cell its number of maze steps to each (d = log v / log γ, capped at ``iterations``). It has
    no parameters and reads only the observation (the grid, the gripper's and the goal's positions).
    What π_U learns is which cell to propose: a per-cell network (1×1 convolutions, so one rule for
    every cell of every maze) turns [d to the gripper, d to the goal] (with ``straight_line``, also the
    gripper's straight-line distance to the cell: a cell whose maze steps exceed it lies behind a
    wall; with ``value``, the primitive's own V_L^k(s, cell), what it expects of chasing that cell:
    eq. 9's reference π_ref ∝ exp(m V_L^k) made an input, so π_U can see where the primitive gets
    stuck) into a logit; walls are never
    proposed (with ``reach``, nor cells more than that many maze steps from the gripper, bar the
    goal's); the goal's cell stands for the goal itself. ``SubgoalPolicy`` makes π_U a categorical
    over the cells' points. At initialisation the goal's cell has a logit ``goal_bonus`` above the rest,
    so π_U proposes the goal, like the MLP with its goal anchor.
    """

    def __init__(self, grid_shape: tuple[int, int], grid_origin: np.ndarray, cell_size: float, state_dim: int,
                 hidden: int = 32, iterations: int = 40, gamma: float = 0.9, goal_bonus: float = 3.0,
                 straight_line: bool = False, reach: int = 0, value: SharedValue | None = None):
        super().__init__()
        rows, cols = grid_shape
        centres = np.stack(np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij"), -1)
        centres = np.asarray(grid_origin, np.float64) + (centres + 0.5) * cell_size  # (H, W, 2) world x, y
        self.register_buffer("centres", torch.as_tensor(centres.reshape(-1, 2), dtype=torch.float32))
        self.register_buffer("origin", torch.as_tensor(np.asarray(grid_origin, np.float32)))
        self.grid_shape, self.state_dim, self.cell_size = (rows, cols), state_dim, float(cell_size)
        self.iterations, self.gamma, self.straight_line, self.reach = iterations, gamma, straight_line, reach
        if value is not None and reach <= 0:
            raise ValueError("the value channel needs reach > 0: V_L is evaluated on the cells π_U may propose")
        self.value = value
        channels = 2 + straight_line + (value is not None)
        self.head = nn.Sequential(nn.Conv2d(channels, hidden, 1), nn.ReLU(), nn.Conv2d(hidden, hidden, 1), nn.ReLU(),
                                  nn.Conv2d(hidden, 1, 1))
        nn.init.uniform_(self.head[-1].weight, -1e-3, 1e-3)
        nn.init.zeros_(self.head[-1].bias)
        self.goal_bonus = nn.Parameter(torch.tensor(float(goal_bonus)))

    def _cell_index(self, xy: torch.Tensor) -> torch.Tensor:
        rows, cols = self.grid_shape
        rc = torch.floor((xy - self.origin) / self.cell_size).long()
        return rc[:, 0].clamp(0, rows - 1) * cols + rc[:, 1].clamp(0, cols - 1)

    @torch.no_grad()
    def maze_steps(self, free: torch.Tensor, sources: torch.Tensor) -> torch.Tensor:
        """(B, H, W) maze steps from each row's source cell (flat index) over ``free`` cells, capped at
        ``iterations``: the fixed planning layer. A maze's steps from every source are computed once
        (``maze_step_table``) and looked up after: the layer runs at every higher-level step and on
        every row of every DPO batch, where value iteration took 14 % of a plan run's CPU time."""
        batch, rows, cols = free.shape
        masks = (free > 0.5).reshape(batch, -1).numpy()
        out = np.empty((batch, rows * cols), np.float32)
        keys = np.packbits(masks, axis=1)
        sources = sources.numpy()
        for i in range(batch):
            out[i] = maze_step_table(keys[i].tobytes(), (rows, cols), self.iterations, self.gamma)[sources[i]]
        return torch.from_numpy(out).reshape(batch, rows, cols)

    @staticmethod
    def value_iteration(free: torch.Tensor, sources: torch.Tensor, iterations: int, gamma: float) -> torch.Tensor:
        """(B, H, W) maze steps by value iteration with the grid's 4-neighbour moves: v ← free · max(v,
        γ · max over the neighbours of v) from v = 1 at the source, d = log v / log γ (``iterations``
        where unreached)."""
        batch, rows, cols = free.shape
        v = torch.zeros(batch, rows * cols)
        v[torch.arange(batch), sources] = 1.0
        v = v.reshape(batch, rows, cols)
        for _ in range(iterations):
            padded = F.pad(v, (1, 1, 1, 1))
            neighbours = torch.stack([padded[:, :-2, 1:-1], padded[:, 2:, 1:-1], padded[:, 1:-1, :-2],
                                      padded[:, 1:-1, 2:]]).amax(0)
            v, before = torch.maximum(v, gamma * neighbours) * free, v
            if torch.equal(v, before):  # every reachable cell reached
                break
        floor = gamma ** iterations
        return torch.log(v.clamp_min(floor)) / math.log(gamma)

    def _cells_of(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The free cells (B, H·W; the goal's counts as free), the gripper's and the goal's cells (B,)."""
        rows, cols = self.grid_shape
        walls = raw[:, self.state_dim : self.state_dim + rows * cols].reshape(-1, rows, cols)
        grip, goal = self._cell_index(raw[:, :2]), self._cell_index(raw[:, -3:-1])
        free = (1.0 - walls).reshape(-1, rows * cols)
        free[torch.arange(len(goal)), goal] = 1.0  # a goal inside a wall is still where distances lead
        return free, grip, goal

    def _steps(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The free cells, the goal's cell (B,) and the maze steps (2B, H, W): rows [:B] from the
        gripper's cell, rows [B:] from the goal's."""
        free, grip, goal = self._cells_of(raw)
        return free, goal, self.maze_steps(free.reshape(-1, *self.grid_shape).repeat(2, 1, 1), torch.cat([grip, goal]))

    def gripper_steps(self, raw: torch.Tensor) -> torch.Tensor:
        """(B, H·W) maze steps from the gripper's cell to every cell (``iterations`` where unreached)."""
        free, grip, _ = self._cells_of(raw)
        return self.maze_steps(free.reshape(-1, *self.grid_shape), grip).flatten(1)

    def forward(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Log-probabilities (B, H·W) of the cells and their points (B, H·W, 3) (the goal's cell: the
        goal) for (B, D) raw higher-level inputs [state (gripper x, y, z first), cells, goal]."""
        rows, cols = self.grid_shape
        free, goal, steps = self._steps(raw)
        rows_ = torch.arange(len(goal))
        channels = [steps[: len(goal)], steps[len(goal) :]]
        if self.straight_line:  # the gripper's straight-line distance to each cell, in cells: beside the maze
            # steps it says which cells lie in the open (steps ≈ distance) and which behind a wall
            channels.append((torch.linalg.vector_norm(self.centres[None] - raw[:, None, :2], dim=-1)
                             / self.cell_size).reshape(-1, rows, cols))
        proposable = free > 0.5
        if self.reach > 0:  # --higher-plan-reach: the goal or a cell the gripper is at most ``reach`` maze steps from
            proposable &= (channels[0].flatten(1) <= self.reach + 0.5) | F.one_hot(goal, rows * cols).bool()
        points = torch.cat([self.centres.expand(len(goal), -1, -1), raw[:, None, -1:].expand(-1, rows * cols, 1)], -1)
        points[rows_, goal] = raw[:, -3:]
        features = torch.stack(channels, 1) / 10.0  # (B, 2 or 3, H, W)
        if self.value is not None:  # --higher-plan-value: V_L^k(s, cell)·(1 − γ) in [−1, 0], on proposable cells only
            row, cell = proposable.nonzero(as_tuple=True)
            value = torch.zeros(len(goal), rows * cols)
            value[row, cell] = self.value(raw[row, :-3], points[row, cell])
            features = torch.cat([features, value.reshape(-1, 1, rows, cols)], 1)
        logits = self.head(features).flatten(1) + self.goal_bonus * F.one_hot(goal, rows * cols)
        logits = logits.masked_fill(~proposable, WALL_LOGIT)
        return torch.log_softmax(logits, -1), points


class SubgoalPolicy(nn.Module):
    """π_U(g | s, g*) with g = low + (tanh(u) + 1)/2 · (high − low), u ~ N(μ, σ(s, g*)).

    μ = atanh(a) + f(s, g*), where a is an optional *anchor* point in the box mapped to [-1, 1]
    (the desired goal g*, or the current achieved goal as HIRO's relative subgoals do): at
    initialisation f ≈ 0, so the policy starts by proposing its anchor and learns offsets from it.
    Without an anchor, μ = f(s, g*) (absolute subgoals). Inputs are normalised by the caller (the
    trainer owns the normaliser, saved in its checkpoints).
    """

    def __init__(self, input_dim: int, subgoal_low: np.ndarray, subgoal_high: np.ndarray, hidden: int, layers: int,
                 init_log_std: float = 0.0, encoder: MazeEncoder | None = None, planner: MazePlanner | None = None):
        super().__init__()
        # with an encoder, inputs are [normalised input (input_dim), raw input (input_dim)]; the MLP
        # sees the normalised one and the encoder's features of the raw one
        # with a planner (the same two inputs), π_U is a categorical over the planner's cells and has no MLP
        self.encoder, self.planner, self.input_dim = encoder, planner, input_dim
        low = torch.as_tensor(subgoal_low, dtype=torch.float32)
        high = torch.as_tensor(subgoal_high, dtype=torch.float32)
        self.register_buffer("low", low)
        self.register_buffer("half_range", (high - low) / 2)
        self.subgoal_dim = int(low.shape[0])
        if planner is not None:  # the cells are the exploration; a fixed σ in u only jitters the drawn cell's point
            self.register_buffer("log_std", torch.full((self.subgoal_dim,), float(init_log_std)))
            return
        self.net = mlp(input_dim + (encoder.out_dim if encoder else 0), 2 * self.subgoal_dim, hidden, layers)
        # a near-zero last layer: the first subgoals are the anchor (or the box centre) with σ = e^init_log_std in u
        nn.init.uniform_(self.net[-1].weight, -1e-3, 1e-3)
        nn.init.zeros_(self.net[-1].bias)
        nn.init.constant_(self.net[-1].bias[self.subgoal_dim :], init_log_std)

    def gaussian(self, inputs: torch.Tensor, anchor: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log std of the pre-tanh Gaussian over u (the subgoal is the squashed u); with a
        planner, the most probable cell's point (in u) and the draws' fixed jitter."""
        if self.planner is not None:
            log_p, points, log_std = self._cells(inputs)
            return self._unsquash(self._pick(points, log_p.argmax(-1)), margin=1e-3), log_std
        if self.encoder is not None:
            inputs = torch.cat([inputs[..., : self.input_dim], self.encoder(inputs[..., self.input_dim :])], -1)
        offset, log_std = self.net(inputs).chunk(2, dim=-1)
        mean = offset if anchor is None else self._unsquash(anchor, margin=1e-3) + offset
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def _cells(self, inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """With a planner, π_U is a categorical over the free cells: log p (..., C), the cells'
        points (..., C, G) and log σ (..., G) of the jitter a draw adds in u (fixed)."""
        batch = inputs.shape[:-1]
        flat = inputs.reshape(-1, inputs.shape[-1])
        log_p, points = self.planner(flat[:, self.input_dim :])
        cells = log_p.shape[-1]
        return (log_p.reshape(*batch, cells), points.reshape(*batch, cells, -1),
                self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).expand(*batch, -1))

    def _pick(self, points: torch.Tensor, cell: torch.Tensor) -> torch.Tensor:
        return points.gather(-2, cell[..., None, None].expand(*points.shape[:-2], 1, points.shape[-1]))[..., 0, :]

    def _unsquash(self, subgoal: torch.Tensor, margin: float) -> torch.Tensor:
        return torch.atanh(((subgoal - self.low) / self.half_range - 1).clamp(-1 + margin, 1 - margin))

    def _squash(self, u: torch.Tensor) -> torch.Tensor:
        return self.low + (torch.tanh(u) + 1) * self.half_range

    def log_prob(self, inputs: torch.Tensor, subgoal: torch.Tensor, anchor: torch.Tensor | None = None) -> torch.Tensor:
        """log π_U(g | s, g*) of given subgoals, summed over subgoal dimensions: shape inputs[:-1].

        With a planner: log p of the free cell whose point is nearest g in x, y (π_U discretised
        into those cells' regions, so a subgoal anywhere, a wall included, counts for one cell and
        eq. 15's Δlog π_U is the difference of two cells' logits)."""
        if self.planner is not None:
            log_p, points, _ = self._cells(inputs)
            gap = (points[..., :2] - subgoal[..., None, :2]).norm(dim=-1).masked_fill(log_p < WALL_LOGIT / 2, float("inf"))
            return log_p.gather(-1, gap.argmin(-1, keepdim=True))[..., 0]
        mean, log_std = self.gaussian(inputs, anchor)
        u = self._unsquash(subgoal, margin=1e-5)
        gaussian = -0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        # change of variables through tanh and the box scaling: log |dg/du| = log(1 − tanh²u) + log half_range
        log_det = 2 * (math.log(2) - u - F.softplus(-2 * u)) + torch.log(self.half_range)
        return (gaussian - log_det).sum(dim=-1)

    def sample(self, inputs: torch.Tensor, anchor: torch.Tensor | None = None, deterministic: bool = False,
               widen: float = 0.0, near: int = 0) -> torch.Tensor:
        """A subgoal per input row; reparameterised, so it is differentiable w.r.t. the policy.
        ``widen`` adds that many nats to log σ for this draw (an exploratory alternative); with a
        planner it also divides the cells' logits by e^widen, and the cell is drawn (not
        reparameterised: no gradient reaches the choice) and jittered by the fixed σ in u. ``near``
        (planner only, > 0) draws only among the cells within that many maze steps of the gripper
        (``--branch-near``), π_U renormalised over them."""
        if self.planner is not None and not deterministic:
            log_p, points, log_std = self._cells(inputs)
            logits = log_p / math.exp(widen)
            if near > 0:  # the gripper's own cell (0 steps) is always among them
                steps = self.planner.gripper_steps(inputs.reshape(-1, inputs.shape[-1])[:, self.input_dim :])
                logits = logits.masked_fill(steps.reshape(logits.shape) > near + 0.5, WALL_LOGIT)
            cell = torch.distributions.Categorical(logits=logits).sample()
            mean = self._unsquash(self._pick(points, cell), margin=1e-3)
        else:
            mean, log_std = self.gaussian(inputs, anchor)
        u = mean if deterministic else mean + (log_std + widen).exp() * torch.randn_like(mean)
        return self._squash(u)

    def expected_value(self, inputs: torch.Tensor, obs: torch.Tensor,
                       value: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
                       anchor: torch.Tensor | None = None) -> torch.Tensor:
        """E_{g̃ ~ π_U(·|s)} V_L^k(s, g̃) per input row (``dipper-reparam``'s feasibility term, eq. 10),
        differentiable w.r.t. π_U; ``obs`` (rows, obs_dim) the primitive's observation of each row.

        The MLP π_U: one reparameterised draw g̃, the gradient through V_L^k's goal input. With a
        planner: the exact expectation Σ_c π_U(c|s) V_L^k(s, c) over the cells π_U may propose, V_L^k
        a constant per cell (no gradient reaches the primitive): its gradient moves probability to the
        cells the primitive expects to reach, without the variance of a score-function estimate."""
        if self.planner is None:
            resampled = self.sample(inputs, anchor)
            return value(obs, resampled.reshape(-1, resampled.shape[-1])).reshape(inputs.shape[:-1])
        log_p, points, _ = self._cells(inputs)
        log_p, points = log_p.reshape(-1, log_p.shape[-1]), points.reshape(-1, *points.shape[-2:])
        row, cell = (log_p > WALL_LOGIT / 2).nonzero(as_tuple=True)
        cell_values = torch.zeros_like(log_p)
        with torch.no_grad():
            cell_values[row, cell] = value(obs[row], points[row, cell]).float()
        return (log_p.exp() * cell_values).sum(-1).reshape(inputs.shape[:-1])

    def kl(self, other: "SubgoalPolicy", inputs: torch.Tensor, anchor: torch.Tensor | None = None) -> torch.Tensor:
        """KL(π_U ‖ other) per input row (``--dpo-kl``'s anchor term): Gaussian; with a planner, the
        cells' categorical KL."""
        if self.planner is None:
            return gaussian_kl(*self.gaussian(inputs, anchor), *other.gaussian(inputs, anchor))
        log_p, other_log_p = self._cells(inputs)[0], other._cells(inputs)[0]
        return (log_p.exp() * (log_p - other_log_p)).sum(-1)

    def kl_to_uniform(self, inputs: torch.Tensor, anchor: torch.Tensor | None = None) -> torch.Tensor:
        """KL(π ‖ uniform on the box) per input row, one reparameterised draw: dpo-flat's regulariser,
        eq. 5's KL with the uniform reference of §5 (−H(π) + the box's log-volume, entropy maximisation).

        With g = low + (tanh(u) + 1) · half, u ~ N(μ, σ²): log π(g) = log N(u) − Σ log(1 − tanh²u) − Σ log
        half, and the uniform density is Π 1/(2 half), so KL = −Σ (log σ + ½ log 2πe) − E[Σ log(1 −
        tanh²u)] + d log 2 (the box's size cancels). Gaussian π_U only."""
        if self.planner is not None:
            raise ValueError("kl_to_uniform is for the Gaussian policy; the plan π_U is a categorical over cells")
        mean, log_std = self.gaussian(inputs, anchor)
        u = mean + log_std.exp() * torch.randn_like(mean)
        log_one_minus_tanh2 = 2 * (math.log(2) - u - F.softplus(-2 * u))
        gaussian_entropy = log_std + 0.5 * math.log(2 * math.pi * math.e)
        return (-gaussian_entropy - log_one_minus_tanh2 + math.log(2)).sum(-1)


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
