"""π_U's log-density matches torch.distributions' tanh-Gaussian, and samples stay in the box."""

import numpy as np
import pytest
import torch
from torch.distributions import Normal, TransformedDistribution
from torch.distributions.transforms import AffineTransform, TanhTransform

from trainer.higher import SubgoalPolicy


def test_log_prob_matches_transformed_normal():
    torch.manual_seed(0)
    low, high = np.array([1.0, 0.4, 0.42]), np.array([1.6, 1.1, 0.43])
    policy = SubgoalPolicy(5, low, high, hidden=16, layers=2)
    inputs = torch.randn(7, 5)
    subgoals = policy.sample(inputs)
    assert torch.all(subgoals >= torch.tensor(low, dtype=torch.float32))
    assert torch.all(subgoals <= torch.tensor(high, dtype=torch.float32))
    mean, log_std = policy.gaussian(inputs, None)
    half = torch.tensor((high - low) / 2, dtype=torch.float32)
    reference = TransformedDistribution(
        Normal(mean, log_std.exp()),
        [TanhTransform(), AffineTransform(loc=torch.tensor(low, dtype=torch.float32) + half, scale=half)],
    )
    expected = reference.log_prob(subgoals).sum(-1)
    torch.testing.assert_close(policy.log_prob(inputs, subgoals), expected, rtol=1e-3, atol=1e-3)


def test_sample_is_differentiable_and_deterministic_mode_is_the_mean():
    policy = SubgoalPolicy(4, np.zeros(2), np.ones(2), hidden=8, layers=1)
    inputs = torch.randn(3, 4)
    policy.sample(inputs).sum().backward()
    assert all(p.grad is not None for p in policy.parameters())
    mean, _ = policy.gaussian(inputs, None)
    torch.testing.assert_close(policy.sample(inputs, deterministic=True), (torch.tanh(mean) + 1) / 2)


def test_anchored_policy_starts_at_its_anchor():
    torch.manual_seed(1)
    policy = SubgoalPolicy(4, np.zeros(2), np.ones(2), hidden=8, layers=1)
    torch.nn.init.zeros_(policy.net[-1].weight)
    torch.nn.init.zeros_(policy.net[-1].bias)
    anchor = torch.tensor([[0.2, 0.9], [0.5, 0.1]])
    torch.testing.assert_close(policy.sample(torch.randn(2, 4), anchor, deterministic=True), anchor)


def test_init_log_std_sets_the_first_spread():
    policy = SubgoalPolicy(4, np.zeros(2), np.ones(2), hidden=8, layers=1, init_log_std=-1.5)
    _, log_std = policy.gaussian(torch.randn(16, 4))
    torch.testing.assert_close(log_std, torch.full_like(log_std, -1.5), atol=0.05, rtol=0)
    samples = policy.sample(torch.zeros(4000, 4), torch.full((4000, 2), 0.5))
    assert 0.05 < float(samples.detach().std()) < 0.15  # e^-1.5 = 0.22 in u, halved by the box scaling at its centre


def test_widen_spreads_one_draw_and_leaves_the_policy_alone():
    """``sample(widen=w)`` (the branch's alternative subgoal) draws u with σ · e^w; the policy's own
    log-probability and its mean are unchanged."""
    torch.manual_seed(2)
    policy = SubgoalPolicy(4, np.zeros(2), np.ones(2), hidden=8, layers=1, init_log_std=-2.0)
    inputs, anchor = torch.zeros(20_000, 4), torch.full((20_000, 2), 0.5)
    u = {w: policy._unsquash(policy.sample(inputs, anchor, widen=w).detach(), margin=1e-6) for w in (0.0, 1.0)}
    ratio = float(u[1.0].std() / u[0.0].std())
    assert abs(ratio - np.e) < 0.1
    subgoal = torch.full((1, 2), 0.6)
    before = policy.log_prob(inputs[:1], subgoal, anchor[:1])
    policy.sample(inputs, anchor, widen=3.0)
    torch.testing.assert_close(policy.log_prob(inputs[:1], subgoal, anchor[:1]), before)


def test_maze_encoder_draws_gripper_and_goal_where_they_are_and_sees_walls():
    """``--higher-arch conv``: the blobs peak in the gripper's and the goal's cells, and a wall
    flipped in the grid changes the features."""
    from trainer.higher import MazeEncoder
    from trainer.tasks import TASKS

    env = TASKS["maze"].make()
    obs, _ = env.reset(seed=3)
    maze = env.unwrapped
    encoder = MazeEncoder(maze.maze.shape, maze.grid_origin, maze.cell_size, state_dim=3)
    raw = torch.as_tensor(np.concatenate([obs["observation"], obs["desired_goal"]]), dtype=torch.float32)[None]
    for xy in (obs["achieved_goal"][:2], obs["desired_goal"][:2]):
        blob = encoder._blob(torch.as_tensor(xy, dtype=torch.float32)[None])[0]
        peak = np.unravel_index(int(blob.argmax()), blob.shape)
        assert tuple(peak) == tuple(maze.point_cell(np.asarray(xy)))
    torch.manual_seed(0)
    features = encoder(raw)
    assert features.shape == (1, encoder.out_dim)
    flipped = raw.clone()
    free = int(np.flatnonzero(maze.maze.reshape(-1) == 0)[0])
    flipped[0, 3 + free] = 1.0
    assert not torch.allclose(encoder(flipped), features)
    torch.testing.assert_close(encoder(raw.clone()), features)
    env.close()


def test_maze_planner_step_table_matches_value_iteration_on_every_row():
    """The per-maze table the planning layer looks steps up in gives what value iteration gives, row
    by row, for a batch mixing mazes (some repeated, cells cut off from the source, a cap of 5
    iterations reached), and a planner with another cap gets its own table, not a cached one."""
    from trainer.higher import MazePlanner, maze_step_table

    rng = np.random.default_rng(3)
    mazes = torch.as_tensor(rng.random((4, 10, 11)) > 0.35, dtype=torch.float32)
    free = mazes[rng.integers(0, 4, 40)]
    sources = torch.as_tensor(rng.integers(0, 110, 40))
    for iterations in (5, 40):
        planner = MazePlanner((10, 11), np.zeros(2), 0.05, state_dim=3, iterations=iterations)
        direct = MazePlanner.value_iteration(free, sources, iterations, planner.gamma)
        looked_up = planner.maze_steps(free, sources)
        np.testing.assert_allclose(looked_up.numpy(), direct.numpy(), atol=1e-4)
        assert float(looked_up.max()) == iterations  # walls and cut-off cells sit at the cap
        assert 0 < float(direct[direct < iterations].max()) <= iterations
    key = np.packbits(mazes[0].reshape(-1).numpy() > 0.5).tobytes()
    capped, full = (maze_step_table(key, (10, 11), cap, planner.gamma) for cap in (5, 40))
    assert capped.max() == 5 and full.max() == 40 and (capped < full).any()  # one table per cap


def test_maze_planner_counts_maze_steps_as_bfs_does_and_never_proposes_a_wall():
    """``--higher-arch plan``: the fixed planning layer's steps from the goal are the maze's BFS
    steps (``goal_field``) on every reached cell; π_U starts at the goal (its mode, and nearly all
    its draws' cells); walls get no probability even where the head prefers them, and a head that
    prefers a free cell makes that cell's centre π_U's mode; log π_U is the mixture's density."""
    from trainer.higher import MazePlanner
    from trainer.tasks import TASKS

    env = TASKS["maze"].make()
    maze = env.unwrapped
    rows, cols = maze.maze.shape
    planner = MazePlanner(maze.maze.shape, maze.grid_origin, maze.cell_size, state_dim=3)
    low, high = maze.subgoal_low, maze.subgoal_high
    policy = SubgoalPolicy(3 + rows * cols + 3, low, high, hidden=16, layers=1, init_log_std=-1.0, planner=planner)
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        raw = torch.as_tensor(np.concatenate([obs["observation"], obs["desired_goal"]]), dtype=torch.float32)[None]
        field = maze._field().steps
        goal = planner._cell_index(raw[:, -3:-1])
        steps = planner.maze_steps(torch.as_tensor(1.0 - maze.maze, dtype=torch.float32)[None], goal)[0].numpy()
        reached = field >= 0
        np.testing.assert_allclose(steps[reached], field[reached], atol=1e-3)
        assert np.all(steps[maze.maze == 1] == planner.iterations)
        inputs = torch.cat([raw, raw], -1)  # [normalised, raw]: the MLP's half is only read for log σ
        np.testing.assert_allclose(policy.sample(inputs, deterministic=True)[0].detach().numpy(),
                                   np.clip(obs["desired_goal"], low, high), atol=1e-4)

    walls = maze.maze.reshape(-1) == 1
    wall, free = int(np.flatnonzero(walls)[0]), int(np.flatnonzero(~walls)[0])
    with torch.no_grad():
        planner.goal_bonus.zero_()
        planner.head[-1].weight.zero_()
        for cell in (wall, free):
            planner.head[-1].bias.zero_()
            original = planner.head.forward
            bias = torch.zeros(rows * cols)
            bias[cell] = 50.0
            planner.head.forward = lambda x, bias=bias: bias.reshape(1, 1, rows, cols).expand(len(x), 1, rows, cols)
            log_p, points = planner(raw)
            mode = policy.sample(inputs, deterministic=True)[0].numpy()
            density = policy.log_prob(inputs, torch.as_tensor(mode)[None])
            planner.head.forward = original
            assert float(log_p[0, walls].exp().sum()) < 1e-6
            if cell == free:
                np.testing.assert_allclose(mode[:2], maze.cell_center(divmod(free, cols)), atol=1e-4)
                torch.testing.assert_close(density[0], log_p[0, free])
            else:  # every free cell alike
                np.testing.assert_allclose(log_p[0, ~walls].exp().numpy(), 1 / (~walls).sum(), rtol=1e-4)
    # log π_U of a point: its nearest free cell's log p, a point inside a wall included
    wall_cell = next((r, c) for r in range(1, rows - 1) for c in range(1, cols - 1) if maze.maze[r, c]
                     and maze.maze[r, c + 1] == 0 and maze.maze[r, c - 1] == 1)
    nearest = wall_cell[0] * cols + wall_cell[1] + 1
    inside = maze.cell_center(wall_cell) + np.array([0.0, 0.4 * maze.cell_size])  # in the wall, near its free side
    subgoal = torch.as_tensor(np.array([*inside, obs["desired_goal"][2]]), dtype=torch.float32)[None]
    log_p, _ = planner(raw)
    torch.testing.assert_close(policy.log_prob(inputs, subgoal)[0], log_p[0, nearest])
    env.close()


@pytest.mark.parametrize("arch, part", [("conv", "encoder"), ("plan", "planner")])
def test_maze_policy_trains_from_labels_and_starts_at_the_goal(tmp_path, arch, part):
    """``--higher-arch conv`` and ``plan``: π_U first proposes the goal, DPO moves the maze part's
    weights (the conv encoder's, the planner's head), and other tasks refuse them."""
    from db import Store
    from trainer.config import ConfigError, TrainConfig
    from trainer.sac import SACConfig
    from trainer.train import Trainer

    config = TrainConfig(algo="dipper", run_dir=str(tmp_path), higher_arch=arch, pairing="branch", holdout_share=0.0,
                         lower=SACConfig(hidden=32, layers=1, batch_size=32, buffer_episodes=10),
                         higher_hidden=32, higher_layers=1, higher_batch_size=8, torch_threads=1)
    trainer = Trainer(config, Store.for_run(tmp_path))
    obs = trainer.env.reset(seed=5)[0]
    subgoal, _, _ = trainer.propose_subgoal(obs, explore=False)
    np.testing.assert_allclose(subgoal, np.clip(obs["desired_goal"], trainer.subgoal_low, trainer.subgoal_high), atol=2e-3)
    before = [p.detach().clone() for p in getattr(trainer.policy, part).parameters()]
    for _ in range(2):
        trainer.train_episode()
    assert trainer.dpo_updates > 0
    assert any(not torch.equal(a, b) for a, b in zip(before, getattr(trainer.policy, part).parameters()))
    trainer.store.close()
    with pytest.raises(ConfigError, match=f"--higher-arch {arch} reads the maze grid"):
        TrainConfig(env="push", higher_arch=arch).validate()


def test_plan_policy_kl_is_the_cells_categorical_kl():
    import copy

    from trainer.higher import MazePlanner
    from trainer.tasks import TASKS

    env = TASKS["maze"].make()
    maze = env.unwrapped
    rows, cols = maze.maze.shape
    obs, _ = env.reset(seed=2)
    raw = torch.as_tensor(np.concatenate([obs["observation"], obs["desired_goal"]]), dtype=torch.float32)[None]
    inputs = torch.cat([raw, raw], -1)
    torch.manual_seed(0)
    policy = SubgoalPolicy(raw.shape[-1], maze.subgoal_low, maze.subgoal_high, hidden=16, layers=1, init_log_std=-3.0,
                           planner=MazePlanner(maze.maze.shape, maze.grid_origin, maze.cell_size, state_dim=3))
    other = copy.deepcopy(policy)
    assert float(policy.kl(other, inputs).detach()[0]) == pytest.approx(0.0, abs=1e-6)
    with torch.no_grad():
        other.planner.goal_bonus.fill_(0.0)
    log_p, log_q = policy.planner(raw)[0][0].detach(), other.planner(raw)[0][0].detach()
    expected = float((log_p.exp() * (log_p - log_q)).sum())
    assert expected > 0.1
    assert float(policy.kl(other, inputs).detach()[0]) == pytest.approx(expected, rel=1e-5)
    env.close()


def test_plan_feasibility_term_is_the_exact_expectation_and_moves_pi_u_to_reachable_cells(tmp_path):
    """``dipper-reparam --higher-arch plan``: E_{π_U} V_L^k is Σ_c π_U(c|s) V_L^k(s, c) over the cells
    π_U may propose; with a V that falls with the distance to the gripper (the toy of
    ``test_losses.fit_toy``: far subgoals are hard to reach), descending eq. 10's −λ E V alone raises
    it, moving π_U from the far goal to nearer cells; in the trainer a DPO step takes the term."""
    from db import Store
    from trainer.config import TrainConfig, task_defaults
    from trainer.higher import WALL_LOGIT, MazePlanner
    from trainer.losses import feasibility_loss
    from trainer.sac import SACConfig
    from trainer.tasks import TASKS
    from trainer.train import Trainer

    env = TASKS["maze"].make()
    maze = env.unwrapped
    raws = []
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        raws.append(np.concatenate([obs["observation"], obs["desired_goal"]]))
    env.close()
    raw = torch.as_tensor(np.stack(raws), dtype=torch.float32)
    inputs, obs = torch.cat([raw, raw], -1), raw[:, :-3]
    torch.manual_seed(0)
    policy = SubgoalPolicy(raw.shape[-1], maze.subgoal_low, maze.subgoal_high, hidden=16, layers=1, init_log_std=-3.0,
                           planner=MazePlanner(maze.maze.shape, maze.grid_origin, maze.cell_size, state_dim=3))

    def value(o: torch.Tensor, g: torch.Tensor) -> torch.Tensor:  # −50 per metre from the gripper
        return -50 * (g[:, :2] - o[:, :2]).norm(dim=-1)

    def by_hand() -> torch.Tensor:
        log_p, points, _ = policy._cells(inputs)
        sums = []
        for i in range(len(raws)):
            cells = log_p[i] > WALL_LOGIT / 2
            sums.append((log_p[i, cells].exp() * value(obs[i].expand(int(cells.sum()), -1), points[i, cells])).sum())
        return torch.stack(sums).detach()

    before = by_hand()
    torch.testing.assert_close(policy.expected_value(inputs, obs, value).detach(), before)
    optimizer = torch.optim.Adam(policy.parameters(), lr=0.01)
    for _ in range(100):
        optimizer.zero_grad()
        feasibility_loss(policy.expected_value(inputs, obs, value), lam=0.05).backward()
        optimizer.step()
    after = by_hand()
    assert torch.all(after > before + 5.0), (before, after)  # metres nearer, on every state
    assert policy.planner.goal_bonus.item() < 3.0  # the goal (far, at the start) lost its head start

    config = task_defaults("maze", "dipper-reparam", {"higher_arch": "plan"}, TrainConfig(
        run_dir=str(tmp_path), holdout_share=0.0, torch_threads=1, higher_hidden=16, higher_layers=1,
        higher_batch_size=8, feedback_every=1, lower=SACConfig(hidden=32, layers=1, batch_size=32, buffer_episodes=10)))
    assert (config.higher_arch, config.pairing, config.higher_plan_reach) == ("plan", "branch", 3)
    config.validate()
    trainer = Trainer(config, Store.for_run(tmp_path))
    for _ in range(3):
        trainer.train_episode()
    assert trainer.dpo_updates > 0 and trainer.last_dpo["feasibility_grad_norm"] > 0
    trainer.store.close()


def test_plan_straight_line_feature_tells_the_open_from_behind_a_wall():
    """``--higher-plan-straight``: the cell network's third input is the gripper's straight-line
    distance to each cell centre (in cells); it never exceeds the cell's maze steps (+ the gripper's
    offset from its cell centre), and behind the maze's walls the maze steps exceed it by far."""
    from trainer.config import ConfigError, TrainConfig
    from trainer.higher import MazePlanner
    from trainer.tasks import TASKS

    env = TASKS["maze"].make()
    maze = env.unwrapped
    rows, cols = maze.maze.shape
    planner = MazePlanner(maze.maze.shape, maze.grid_origin, maze.cell_size, state_dim=3, straight_line=True)
    seen = []
    planner.head.register_forward_pre_hook(lambda module, args: seen.append(args[0]))
    obs, _ = env.reset(seed=4)
    raw = torch.as_tensor(np.concatenate([obs["observation"], obs["desired_goal"]]), dtype=torch.float32)[None]
    planner(raw)
    features = seen[-1][0].numpy() * 10.0  # (3, H, W): maze steps to the gripper, to the goal, straight line
    assert features.shape == (3, rows, cols)
    centres = maze.cell_center(np.stack(np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij"), -1))
    expected = np.linalg.norm(centres - obs["observation"][:2], axis=-1) / maze.cell_size
    np.testing.assert_allclose(features[2], expected, rtol=1e-4, atol=1e-4)
    free = maze.maze == 0
    steps, straight = features[0][free], features[2][free]
    assert np.all(straight <= steps + 0.75)
    assert (steps - straight).max() > 3  # some free cell lies well behind a wall
    with pytest.raises(ConfigError, match="--higher-arch plan"):
        TrainConfig(higher_plan_straight=True).validate()
    env.close()


def _bfs_steps(free: np.ndarray, source: tuple[int, int]) -> np.ndarray:
    """Maze steps from ``source`` over the free cells by breadth-first search (−1: unreached)."""
    steps = np.full(free.shape, -1)
    steps[source], frontier = 0, [source]
    while frontier:
        nxt = []
        for r, c in frontier:
            for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                cell = (r + dr, c + dc)
                if 0 <= cell[0] < free.shape[0] and 0 <= cell[1] < free.shape[1] and free[cell] and steps[cell] < 0:
                    steps[cell] = steps[r, c] + 1
                    nxt.append(cell)
        frontier = nxt
    return steps


def test_branch_near_draws_only_cells_a_few_maze_steps_from_the_gripper(tmp_path):
    """``--branch-near R``: a branch's cell is drawn among the free cells within R maze steps (BFS)
    of the gripper's, several of them, its stored log π_U the unrestricted π_U's; without it draws
    land farther too. Other architectures or pairings refuse the flag."""
    from db import Store
    from trainer.config import ConfigError, TrainConfig
    from trainer.sac import SACConfig
    from trainer.train import Trainer

    config = TrainConfig(algo="dipper-feasible", run_dir=str(tmp_path), higher_arch="plan", pairing="branch",
                         branch_near=2, higher_goal_bonus=0.0, higher_init_log_std=-6.0, lower=SACConfig(hidden=32, layers=1, batch_size=32),
                         higher_hidden=16, higher_layers=1, torch_threads=1)
    trainer = Trainer(config, Store.for_run(tmp_path))
    maze = trainer.env.unwrapped
    obs = trainer.env.reset(seed=3)[0]
    steps = _bfs_steps(maze.maze == 0, tuple(int(v) for v in maze.point_cell(obs["achieved_goal"])))
    torch.manual_seed(0)
    near = [trainer.branch(trainer.env, obs, step=0, noise_seed=None) for _ in range(60)]
    cells = [tuple(int(v) for v in maze.point_cell(b.subgoal)) for b in near]
    assert all(0 <= steps[cell] <= 2 for cell in cells), sorted({int(steps[cell]) for cell in cells})
    assert len(set(cells)) >= 4
    inputs = trainer.higher_inputs(obs["observation"], obs["desired_goal"])
    with torch.no_grad():
        logps = [float(trainer.policy.log_prob(inputs, torch.as_tensor(b.subgoal))) for b in near[:5]]
    assert [b.behaviour_logp for b in near[:5]] == pytest.approx(logps, abs=1e-5)
    anywhere = [trainer.propose_subgoal(obs, True)[0] for _ in range(60)]
    assert max(steps[tuple(int(v) for v in maze.point_cell(g))] for g in anywhere) > 2
    trainer.store.close()
    for bad in ({"branch_near": 2, "pairing": "branch"}, {"branch_near": 2, "higher_arch": "plan"}):
        with pytest.raises(ConfigError, match="--branch-near 2"):
            TrainConfig(env="maze", **bad).validate()
    with pytest.raises(ConfigError, match="--branch-near must be >= 0"):
        TrainConfig(env="maze", higher_arch="plan", pairing="branch", branch_near=-1).validate()


def test_plan_reach_proposes_only_the_goal_or_cells_near_the_gripper():
    """``--higher-plan-reach R``: π_U's categorical puts mass only on the goal's cell and on free cells
    within R maze steps (BFS) of the gripper's cell, all of those; other architectures refuse it."""
    from trainer.config import ConfigError, TrainConfig
    from trainer.higher import WALL_LOGIT, MazePlanner
    from trainer.tasks import TASKS

    env = TASKS["maze"].make()
    maze = env.unwrapped
    rows, cols = maze.maze.shape
    for seed in (1, 6):
        obs, _ = env.reset(seed=seed)
        raw = torch.as_tensor(np.concatenate([obs["observation"], obs["desired_goal"]]), dtype=torch.float32)[None]
        steps = _bfs_steps(maze.maze == 0, tuple(int(v) for v in maze.point_cell(obs["achieved_goal"])))
        goal = tuple(int(v) for v in maze.point_cell(obs["desired_goal"]))
        expected = (steps >= 0) & (steps <= 2)
        expected[goal] = True
        log_p, _ = MazePlanner(maze.maze.shape, maze.grid_origin, maze.cell_size, state_dim=3, reach=2)(raw)
        proposed = (log_p[0] > WALL_LOGIT / 2).reshape(rows, cols).numpy()
        np.testing.assert_array_equal(proposed, expected)
        assert 3 <= expected.sum() < (maze.maze == 0).sum() - 5
        torch.testing.assert_close(log_p[0].exp().sum(), torch.tensor(1.0))
    env.close()
    with pytest.raises(ConfigError, match="--higher-plan-reach 3"):
        TrainConfig(env="maze", higher_plan_reach=3).validate()


def test_plan_value_channel_is_the_primitives_value_of_each_cell_it_may_propose(tmp_path):
    """``--higher-plan-value``: the cell network's last input is V_L^k(s, cell)·(1 − γ) of the live
    primitive on the proposable cells (the goal's: the goal itself), 0 elsewhere; π_U's KL anchor
    reads the same primitive; a DPO step runs; without --higher-plan-reach it is refused."""
    import copy

    from db import Store
    from trainer.config import ConfigError, TrainConfig
    from trainer.higher import WALL_LOGIT
    from trainer.sac import SACConfig
    from trainer.train import Trainer

    config = TrainConfig(algo="dipper-feasible", run_dir=str(tmp_path), higher_arch="plan", pairing="branch",
                         higher_plan_reach=2, higher_plan_value=True, holdout_share=0.0, torch_threads=1,
                         lower=SACConfig(hidden=32, layers=1, batch_size=32, buffer_episodes=10),
                         higher_hidden=16, higher_layers=1, higher_batch_size=8)
    trainer = Trainer(config, Store.for_run(tmp_path))
    planner = trainer.policy.planner
    seen = []
    planner.head.register_forward_pre_hook(lambda module, args: seen.append(args[0]))
    obs = trainer.env.reset(seed=3)[0]
    raw = torch.as_tensor(np.concatenate([obs["observation"], obs["desired_goal"]]), dtype=torch.float32)[None]
    log_p, points = planner(raw)
    value = seen[-1][0, -1].flatten()
    proposable = log_p[0] > WALL_LOGIT / 2
    assert value[~proposable].abs().max() == 0 and 3 <= int(proposable.sum()) < 40
    expected = trainer.lower.value(np.repeat(obs["observation"][None], int(proposable.sum()), 0),
                                   points[0, proposable].numpy()) * (1 - config.lower.gamma)
    torch.testing.assert_close(value[proposable], expected.float())
    with torch.no_grad():  # the primitive changes: the channel follows, in π_U and in its deep-copied anchor
        for param in trainer.lower.critic.parameters():
            param.add_(0.5)
    anchor = copy.deepcopy(trainer.policy)
    assert anchor.planner.value is planner.value
    planner(raw)
    assert not torch.allclose(seen[-1][0, -1].flatten()[proposable], value[proposable])
    for _ in range(2):
        trainer.train_episode()
    assert trainer.dpo_updates > 0
    trainer.store.close()
    with pytest.raises(ConfigError, match="--higher-plan-value"):
        TrainConfig(env="maze", higher_arch="plan", higher_plan_value=True).validate()


def test_kl_to_uniform_matches_a_monte_carlo_estimate_and_grows_as_the_policy_narrows():
    """dpo-flat's regulariser: KL(π ‖ uniform on the box) = E_π[log π(a)] + log vol(box), estimated
    here with torch.distributions' tanh-Gaussian and set against ``kl_to_uniform``'s closed form."""
    torch.manual_seed(0)
    low, high = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    policy = SubgoalPolicy(3, low, high, hidden=8, layers=1)
    inputs = torch.randn(4, 3)
    kls = []
    for log_std in (-2.0, -0.5, 0.0):
        with torch.no_grad():
            policy.net[-1].bias[2:] = log_std
        mean, std = (t.detach() for t in policy.gaussian(inputs))
        pi = TransformedDistribution(Normal(mean, std.exp()), [TanhTransform(cache_size=1)])
        draws = pi.rsample((20_000,))
        expected = (pi.log_prob(draws).sum(-1) + 2 * np.log(2.0)).mean(0)
        estimate = torch.stack([policy.kl_to_uniform(inputs) for _ in range(4_000)]).mean(0).detach()
        torch.testing.assert_close(estimate, expected, atol=0.05, rtol=0.02)
        kls.append(float(estimate.mean()))
    assert kls[0] > kls[1] > kls[2] > 0  # a narrower π is further from uniform; KL ≥ 0


def test_dpo_flat_acts_with_its_own_policy_and_its_loss_is_eq15_over_primitive_actions(tmp_path):
    """``--algo dpo-flat``: the policy chooses every primitive action, segments carry those actions,
    and the DPO loss of a labelled pair is −log σ(α Σ_t (log π(a¹_t|s¹_t, g*) − log π(a²_t|s²_t, g*)))
    with log π from torch.distributions' tanh-Gaussian (the uniform reference cancels)."""
    from db import Store
    from trainer.config import TrainConfig
    from trainer.losses import dipper_loss
    from trainer.sac import SACConfig
    from trainer.train import PreferenceDataset, Trainer

    config = TrainConfig(algo="dpo-flat", run_dir=str(tmp_path), segment_length=3, alpha=0.5, holdout_share=0.0,
                         lower=SACConfig(hidden=32, layers=1, batch_size=32, buffer_episodes=10),
                         higher_hidden=32, higher_layers=1, higher_batch_size=8, torch_threads=1)
    trainer = Trainer(config, Store.for_run(tmp_path))
    assert trainer.policy.subgoal_dim == trainer.env.action_space.shape[0]
    episode = trainer.train_episode()
    trainer.train_episode()  # the twin: its pairs go to the teacher
    assert trainer.sac_updates == 0 and trainer.dpo_updates > 0 and len(trainer.preferences) > 0
    first, second = trainer.cut_segments(episode)[:2]
    k, length = trainer.k, config.segment_steps()
    assert first.actions.shape == (length, k, episode.action.shape[1])
    np.testing.assert_array_equal(second.actions.reshape(-1, episode.action.shape[1]),
                                  episode.action[length * k : 2 * length * k])
    np.testing.assert_array_equal(first.states.reshape(-1, first.states.shape[-1]), episode.state[: length * k])

    data = PreferenceDataset()
    data.add(first, second, 1.0)
    batch = data.batch(np.arange(1))
    f = trainer.dpo_forward(batch)
    loss = dipper_loss(f["logp"][:, 0], f["logp"][:, 1], f["values"][:, 0], f["values"][:, 1], f["preference"],
                       config.alpha, trainer.signed_lam())

    def log_pi(segment):  # by hand: π's tanh-Gaussian on the normalised [state, context, g*] of each step
        states = segment.states.reshape(-1, segment.states.shape[-1])
        obs = np.concatenate([states, np.tile(segment.context, (len(states), 1))], 1)
        goal = np.tile(segment.desired_goal, (len(states), 1))
        mean, log_std = trainer.policy.gaussian(trainer.higher_inputs(obs, goal))
        pi = TransformedDistribution(Normal(mean, log_std.exp()), [TanhTransform()])
        actions = torch.as_tensor(segment.actions.reshape(len(states), -1)).clamp(-1 + 1e-6, 1 - 1e-6)
        return pi.log_prob(actions).sum()

    with torch.no_grad():
        z = config.alpha * (log_pi(first) - log_pi(second))
        expected = -torch.nn.functional.logsigmoid(z)
    torch.testing.assert_close(loss.detach(), expected, atol=1e-3, rtol=1e-3)
    trainer.store.close()
