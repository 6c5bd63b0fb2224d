"""Goal-conditioned SAC + HER (trainer/sac.py): relabelling, normalisation, learning, checkpoints."""

from __future__ import annotations

import io
import os

import numpy as np
import pytest
import torch

from trainer.sac import EnsembleMLP, GoalSAC, HERBuffer, Normalizer, SACConfig, Transition, ensemble_min



@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One intra-op thread: small nets run faster and reproducibly, and CI cores are shared."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def coded_episodes(n: int, horizon: int, context_dim: int = 3) -> list[dict[str, np.ndarray]]:
    """Episodes whose arrays name their origin: state = (episode, t, 0), achieved = (episode, t, 1) * 10.

    Achieved goals are at least 10 apart, so a goal is 'reached' exactly when it is the next
    achieved goal itself, and every sampled value can be traced back to its episode and step.
    """
    episodes = []
    for e in range(n):
        t = np.arange(horizon + 1, dtype=np.float32)
        episodes.append(
            {
                "context": np.full(context_dim, 100.0 + e, np.float32),
                "state": np.stack([np.full_like(t, e), t, np.zeros_like(t)], axis=1),
                "achieved": 10.0 * np.stack([np.full_like(t, e), t, np.ones_like(t)], axis=1),
                "goal": np.full((horizon, 3), -1.0 - e, np.float32),
                "action": np.stack([np.full(horizon, e), np.arange(horizon)], axis=1).astype(np.float32),
            }
        )
    return episodes


def filled_buffer(n_slots: int, episodes: list[dict[str, np.ndarray]], horizon: int) -> HERBuffer:
    buffer = HERBuffer(n_slots, horizon, state_dim=3, context_dim=3, goal_dim=3, action_dim=2, replay_k=4)
    for ep in episodes:
        buffer.store_episode(ep["context"], ep["state"], ep["achieved"], ep["goal"], ep["action"])
    return buffer


def test_her_sample_relabels_with_future_achieved_goals_and_recomputes_rewards() -> None:
    horizon = 6
    episodes = coded_episodes(5, horizon)
    batch = filled_buffer(5, episodes, horizon).sample(4000, np.random.default_rng(0))
    assert isinstance(batch, Transition)
    e = batch.obs[:, 0].astype(int)
    t = batch.obs[:, 1].astype(int)

    # Observation = concat(state_t, context); next_obs is step t + 1 of the same episode.
    np.testing.assert_array_equal(batch.obs[:, 3:], 100.0 + e[:, None].repeat(3, axis=1))
    np.testing.assert_array_equal(batch.next_obs[:, :2], np.stack([e, t + 1], axis=1))
    np.testing.assert_array_equal(batch.next_obs[:, 3:], batch.obs[:, 3:])
    np.testing.assert_array_equal(batch.action, np.stack([e, t], axis=1))

    # A goal is either the episode's original goal or achieved_{t'} of the same episode, t < t' <= T.
    relabelled = batch.goal[:, 2] == 10.0
    original = batch.goal == (-1.0 - e)[:, None]
    assert np.all(original.all(axis=1) | relabelled)
    np.testing.assert_array_equal(batch.goal[relabelled, 0], 10.0 * e[relabelled])
    future_t = batch.goal[relabelled, 1] / 10.0
    assert np.all(future_t > t[relabelled]) and np.all(future_t <= horizon)
    assert set(np.unique(future_t - t[relabelled]).astype(int)) == set(range(1, horizon + 1))
    assert relabelled.mean() == pytest.approx(1.0 - 1.0 / (1.0 + 4), abs=0.03)

    # Reward = -1[||achieved_{t+1} - goal|| > threshold], recomputed for the relabelled goal.
    achieved_next = np.stack([episodes[i]["achieved"][j + 1] for i, j in zip(e, t)])
    expected = -(np.linalg.norm(achieved_next - batch.goal, axis=1) > 0.05).astype(np.float32)
    np.testing.assert_array_equal(batch.reward, expected)
    reached = batch.reward == 0.0
    assert reached.any() and (~reached).any()
    np.testing.assert_array_equal(reached, relabelled & (batch.goal[:, 1] / 10.0 == t + 1))


def test_her_buffer_is_a_ring_over_episodes() -> None:
    horizon = 4
    buffer = filled_buffer(3, coded_episodes(5, horizon), horizon)
    assert len(buffer) == 3 and buffer.pos == 2
    # Episodes 3 and 4 overwrote slots 0 and 1; slot 2 still holds episode 2.
    np.testing.assert_array_equal(buffer.context[:, 0], [103.0, 104.0, 102.0])
    np.testing.assert_array_equal(buffer.state[:, 0, 0], [3.0, 4.0, 2.0])
    sampled = buffer.sample(500, np.random.default_rng(1)).obs[:, 0]
    assert set(np.unique(sampled).astype(int)) == {2, 3, 4}
    with pytest.raises(ValueError):
        short_state = np.zeros((horizon, 3))  # T entries where T + 1 are needed
        buffer.store_episode(np.zeros(3), short_state, np.zeros((horizon + 1, 3)), np.zeros((horizon, 3)), np.zeros((horizon, 2)))


def test_her_buffer_checkpoint_round_trip() -> None:
    horizon = 4
    buffer = filled_buffer(5, coded_episodes(3, horizon), horizon)
    checkpoint = io.BytesIO()
    torch.save(buffer.state_dict(), checkpoint)
    checkpoint.seek(0)
    restored = filled_buffer(5, [], horizon)
    restored.load_state_dict(torch.load(checkpoint, weights_only=False))
    assert len(restored) == 3 and restored.pos == 3 and not restored.full
    a, b = buffer.sample(64, np.random.default_rng(5)), restored.sample(64, np.random.default_rng(5))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.skipif(not os.path.exists("/proc/self/statm"), reason="reads resident memory from /proc")
def test_default_buffer_is_small_and_lazily_resident() -> None:
    """A.2.1's 1e7 transitions of the maze lower level (225 steps, S=3, C=110, G=3, A=4)."""
    before = _rss_bytes()
    buffer = HERBuffer(SACConfig().buffer_episodes, 225, state_dim=3, context_dim=110, goal_dim=3, action_dim=4)
    assert buffer.n_episodes * buffer.horizon >= 9_999_000
    assert _rss_bytes() - before < 50e6  # np.zeros pages are only mapped once written
    episode = (np.ones(110), np.ones((226, 3)), np.ones((226, 3)), np.ones((225, 3)), np.ones((225, 4)))
    for _ in range(buffer.n_episodes):
        buffer.store_episode(*episode)
    assert buffer.full
    # Full: 0.54 GB resident, since the 110 maze cells are stored once per episode, not per step.
    assert _rss_bytes() - before < 0.6e9


def test_normalizer_matches_numpy_and_clips() -> None:
    rng = np.random.default_rng(0)
    data = rng.normal([3.0, -2.0, 7.0], [2.0, 0.5, 0.0], size=(1000, 3))
    norm = Normalizer(3, eps=0.01, clip=5.0)
    norm.update(data[:300])
    norm.update(torch.as_tensor(data[300:]))
    np.testing.assert_allclose(norm.mean, data.mean(axis=0), rtol=1e-5)
    np.testing.assert_allclose(norm.std, np.maximum(data.std(axis=0), 0.01), rtol=1e-4)
    assert norm.std[2] == pytest.approx(0.01)  # constant input: std floored at eps, maps to 0

    x = np.array([[3.0, -2.0, 7.0], [1e3, -1e3, 7.0], [5.0, -1.5, 7.0]])
    expected = (x - data.mean(axis=0)) / np.maximum(data.std(axis=0), 0.01)
    expected[1, :2] = [5.0, -5.0]  # clipped to +-norm_clip
    np.testing.assert_allclose(norm.normalize(x), expected, rtol=1e-4, atol=1e-4)
    as_torch = norm.normalize(torch.as_tensor(x, dtype=torch.float32))
    assert isinstance(as_torch, torch.Tensor)
    np.testing.assert_allclose(as_torch.numpy(), norm.normalize(x), rtol=1e-6)

    restored = Normalizer(3, eps=0.01, clip=5.0)
    restored.load_state_dict(norm.state_dict())
    np.testing.assert_array_equal(restored.normalize(x), norm.normalize(x))


def test_ensemble_mlp_equals_independent_mlps_in_value_and_gradient() -> None:
    """The stacked-weight twin critic (baddbmm, in-place ReLU, split first layer) is two plain MLPs."""
    net = EnsembleMLP(2, 5 + 2, hidden=16, layers=3, out_dim=1, generator=torch.Generator().manual_seed(0))
    x, a = torch.randn(9, 5), torch.randn(9, 2, requires_grad=True)
    net(x, a).sum().backward()

    a_ref = a.detach().clone().requires_grad_(True)
    for i in range(2):
        weights = [w[i].detach().clone().requires_grad_(True) for w in net.weights]
        h = torch.cat([x, a_ref], dim=1)
        for layer, (w, b) in enumerate(zip(weights, net.biases)):
            h = h @ w + b[i, 0].detach()
            h = torch.relu(h) if layer < len(weights) - 1 else h
        torch.testing.assert_close(net(x, a)[i].detach(), h.detach())
        h.sum().backward()
        for w, w_ref in zip(net.weights, weights):
            torch.testing.assert_close(w.grad[i], w_ref.grad)
    torch.testing.assert_close(a.grad, a_ref.grad)


@pytest.mark.parametrize("x_needs_grad", [False, True])
def test_ensemble_min_matches_autograd_through_both_critics(x_needs_grad: bool) -> None:
    """The argmin-only backward of min_i Q_i(x, a) equals autograd's dense backward."""
    net = EnsembleMLP(2, 5 + 2, hidden=16, layers=3, out_dim=1, generator=torch.Generator().manual_seed(1))
    x = torch.randn(64, 5, requires_grad=x_needs_grad)
    a = torch.randn(64, 2, requires_grad=True)
    weight = torch.randn(64)
    (ensemble_min(net, x, a) * weight).sum().backward()
    assert all(p.grad is None for p in net.parameters())

    x_ref = x.detach().clone().requires_grad_(x_needs_grad)
    a_ref = a.detach().clone().requires_grad_(True)
    q_ref = net(x_ref, a_ref).amin(dim=0).squeeze(-1)
    (q_ref * weight).sum().backward()
    torch.testing.assert_close(ensemble_min(net, x, a), q_ref)
    torch.testing.assert_close(a.grad, a_ref.grad)
    if x_needs_grad:
        torch.testing.assert_close(x.grad, x_ref.grad)


# ----- a tiny goal-reaching task -------------------------------------------------------------------

HORIZON = 20
SMALL = SACConfig(hidden=64, layers=2, batch_size=128, buffer_episodes=1000)


def point_mass_rollout(agent: GoalSAC, n: int, explore: bool, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """n parallel episodes of a 2-D point: position += 0.1 * action, inside [-1, 1]^2.

    Start and goal are uniform in [-0.5, 0.5]^2; the achieved goal is the position.
    """
    pos = rng.uniform(-0.5, 0.5, (n, 2)).astype(np.float32)
    goal = rng.uniform(-0.5, 0.5, (n, 2)).astype(np.float32)
    states, actions = [pos], []
    for _ in range(HORIZON):
        action = agent.act(pos, goal, explore=explore)
        pos = np.clip(pos + 0.1 * action, -1.0, 1.0).astype(np.float32)
        states.append(pos)
        actions.append(action)
    state = np.stack(states, axis=1)
    return {"state": state, "goal": np.repeat(goal[:, None], HORIZON, axis=1), "action": np.stack(actions, axis=1)}


def success_rate(agent: GoalSAC, rng: np.random.Generator, n: int = 100) -> float:
    ep = point_mass_rollout(agent, n, explore=False, rng=rng)
    return float(np.mean(np.linalg.norm(ep["state"][:, -1] - ep["goal"][:, -1], axis=1) <= SMALL.distance_threshold))


def train_point_mass(seed: int, cycles: int = 60, episodes_per_cycle: int = 4, updates_per_cycle: int = 40) -> GoalSAC:
    rng = np.random.default_rng(seed)
    agent = GoalSAC(2, 2, 2, SMALL, seed=seed)
    buffer = HERBuffer(SMALL.buffer_episodes, HORIZON, 2, 0, 2, 2, SMALL.replay_k, SMALL.distance_threshold)
    for _ in range(cycles):
        ep = point_mass_rollout(agent, episodes_per_cycle, explore=True, rng=rng)
        for i in range(episodes_per_cycle):
            buffer.store_episode(np.zeros(0), ep["state"][i], ep["state"][i], ep["goal"][i], ep["action"][i])
        # Relabelled goals are achieved positions, so the goal statistics see both kinds.
        agent.update_normalizers(ep["state"], np.concatenate([ep["goal"], ep["state"]], axis=1))
        for _ in range(updates_per_cycle):
            stats = agent.update(buffer.sample(SMALL.batch_size, rng))
    assert all(np.isfinite(v) for v in stats.values())
    return agent


def test_sac_her_learns_point_mass_goal_reaching() -> None:
    seed = 0
    untrained = GoalSAC(2, 2, 2, SMALL, seed=seed)
    assert success_rate(untrained, np.random.default_rng(100)) <= 0.3
    agent = train_point_mass(seed)
    assert success_rate(agent, np.random.default_rng(100)) >= 0.8


# ----- value gradient, acting and checkpoints ------------------------------------------------------


def small_agent(seed: int = 0) -> tuple[GoalSAC, HERBuffer]:
    rng = np.random.default_rng(seed)
    agent = GoalSAC(6, 3, 4, SMALL, seed=seed)
    buffer = HERBuffer(8, 5, state_dim=3, context_dim=3, goal_dim=3, action_dim=4)
    for _ in range(8):
        state, achieved = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
        buffer.store_episode(rng.random(3), state, achieved, rng.normal(size=(5, 3)), rng.uniform(-1, 1, (5, 4)))
    agent.update_normalizers(rng.normal(size=(50, 6)), rng.normal(size=(50, 3)))
    for _ in range(3):
        agent.update(buffer.sample(32, rng))
    return agent, buffer


def test_value_is_differentiable_wrt_goal_tensor() -> None:
    agent, _ = small_agent()
    obs = np.random.default_rng(1).normal(size=(7, 6)).astype(np.float32)
    goal = torch.randn(7, 3, requires_grad=True)
    agent.actor.zero_grad(set_to_none=True)
    agent.critic.zero_grad(set_to_none=True)
    value = agent.value(obs, goal)
    assert value.shape == (7,)
    value.sum().backward()
    assert goal.grad is not None and torch.isfinite(goal.grad).all() and goal.grad.abs().sum() > 0
    # The agent's own parameters are not part of the caller's graph.
    assert all(p.grad is None for p in [*agent.actor.parameters(), *agent.critic.parameters()])
    assert all(p.requires_grad for p in agent.critic.parameters())  # unfrozen again
    assert agent.value(obs[0], goal[0].detach().numpy()).shape == ()
    # q at the policy's mean action is V; at other actions it differs
    goal = goal.detach().numpy()
    greedy = agent.act(obs, goal, explore=False)
    np.testing.assert_allclose(agent.q(obs, goal, greedy).numpy(), agent.value(obs, goal).detach().numpy(), atol=1e-5)
    assert not np.allclose(agent.q(obs, goal, -greedy).numpy(), agent.value(obs, goal).detach().numpy())


def test_sample_log_prob_is_the_tanh_gaussian_density() -> None:
    """GoalSAC.sample's log pi(a | s, g) equals torch.distributions' tanh-transformed Gaussian at a."""
    agent, _ = small_agent()
    rng = np.random.default_rng(3)
    obs, goal = rng.normal(size=(64, 6)), rng.normal(size=(64, 3))
    action, log_prob = agent.sample(obs, goal)
    assert action.shape == (64, 4) and log_prob.shape == (64,) and not log_prob.requires_grad
    with torch.no_grad():
        mean, log_std = agent._policy(agent._inputs(obs, goal))
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean.double(), log_std.exp().double()), [torch.distributions.TanhTransform()])
    reference = dist.log_prob(action.double().clamp(-1 + 1e-6, 1 - 1e-6)).sum(-1)
    np.testing.assert_allclose(log_prob.numpy(), reference.numpy(), atol=2e-3)
    # a narrower policy has a higher density: shifting log-std down by 1 raises log pi by about action_dim
    with torch.no_grad():
        agent.actor.weights[-1][0, :, 4:] *= 0.0  # log-std head: weights 0, so log-std = its bias
        agent.actor.biases[-1][0, 0, 4:] = -1.0
        wide = agent.sample(obs, goal)[1]
        agent.actor.biases[-1][0, 0, 4:] = -2.0
        narrow = agent.sample(obs, goal)[1]
    assert narrow.mean() - wide.mean() > 3.0


def test_act_shapes_and_bounds() -> None:
    agent, _ = small_agent()
    rng = np.random.default_rng(2)
    obs, goal = rng.normal(size=(500, 6)), rng.normal(size=(500, 3))
    explore = agent.act(obs, goal, explore=True)
    greedy = agent.act(obs, goal, explore=False)
    assert explore.shape == greedy.shape == (500, 4) and explore.dtype == np.float32
    assert np.abs(explore).max() <= 1.0 and np.abs(greedy).max() < 1.0
    np.testing.assert_array_equal(agent.act(obs, goal, explore=False), greedy)  # deterministic
    assert agent.act(obs[0], goal[0], explore=True).shape == (4,)


def test_state_dict_round_trip_gives_identical_behaviour() -> None:
    agent, buffer = small_agent(seed=0)
    checkpoint = io.BytesIO()
    torch.save(agent.state_dict(), checkpoint)
    checkpoint.seek(0)
    restored = GoalSAC(6, 3, 4, SMALL, seed=123)
    restored.load_state_dict(torch.load(checkpoint))  # weights_only=True by default

    rng = np.random.default_rng(3)
    obs, goal = rng.normal(size=(20, 6)), rng.normal(size=(20, 3))
    np.testing.assert_array_equal(restored.act(obs, goal, explore=False), agent.act(obs, goal, explore=False))
    np.testing.assert_array_equal(restored.act(obs, goal, explore=True), agent.act(obs, goal, explore=True))
    batch = buffer.sample(32, np.random.default_rng(4))
    assert restored.update(batch) == agent.update(batch)  # optimiser state and sampling noise too
    np.testing.assert_array_equal(restored.act(obs, goal, explore=False), agent.act(obs, goal, explore=False))


def test_acting_noise_repeats_under_one_seed_and_leaves_learning_generators_alone():
    sac = GoalSAC(4, 2, 2, SACConfig(hidden=8, layers=1, batch_size=8), seed=0)
    obs, goal = np.zeros((16, 4), np.float32), np.ones((16, 2), np.float32)
    before = sac.generator.get_state().clone(), sac.rng.bit_generator.state
    with sac.acting_noise(7):
        a = sac.act(obs, goal, explore=True)
    with sac.acting_noise(7):
        b = sac.act(obs, goal, explore=True)
    with sac.acting_noise(8):
        c = sac.act(obs, goal, explore=True)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert torch.equal(sac.generator.get_state(), before[0]) and sac.rng.bit_generator.state == before[1]


def test_her_window_keeps_future_goals_within_the_window():
    horizon, window = 30, 5
    buffer = HERBuffer(n_episodes=2, horizon=horizon, state_dim=1, context_dim=0, goal_dim=1, action_dim=1,
                       replay_k=10**6, future_window=window)
    steps = np.arange(horizon + 1, dtype=np.float32)[:, None]  # achieved goal = the step index
    buffer.store_episode(np.zeros(0, np.float32), steps, steps, np.full((horizon, 1), -1.0, np.float32),
                         np.zeros((horizon, 1), np.float32))
    sample = buffer.sample(4000, np.random.default_rng(0))
    t, goal = sample.obs[:, 0], sample.goal[:, 0]
    ahead = goal[goal >= 0] - t[goal >= 0]
    assert ahead.min() >= 1 and ahead.max() == window  # (t, t + window], the far end reached
    whole = HERBuffer(n_episodes=2, horizon=horizon, state_dim=1, context_dim=0, goal_dim=1, action_dim=1,
                      replay_k=10**6)
    whole.store_episode(np.zeros(0, np.float32), steps, steps, np.full((horizon, 1), -1.0, np.float32),
                        np.zeros((horizon, 1), np.float32))
    sample = whole.sample(4000, np.random.default_rng(0))
    assert (sample.goal[:, 0] - sample.obs[:, 0]).max() > window


def test_a_terminal_transition_is_not_bootstrapped():
    """``Transition.done`` (HAC's penalty): the critic learns Q = r for a done transition, while the same
    transitions without ``done`` bootstrap from the next state and fall below r."""
    rng = np.random.default_rng(0)
    obs, goal, action = (rng.normal(size=(64, n)).astype(np.float32) for n in (4, 2, 2))
    action = np.tanh(action)
    reward = np.full(64, -15.0, np.float32)
    q = {}
    for done in (np.ones(64, np.float32), None):
        sac = GoalSAC(4, 2, 2, SACConfig(hidden=32, layers=2, batch_size=64, lr_critic=3e-3), seed=0)
        for _ in range(300):
            losses = sac.update(Transition(obs, goal, action, reward, obs, done))
        q["done" if done is not None else "bootstrap"] = losses["q_mean"]
    assert abs(q["done"] + 15.0) < 1.5
    assert q["bootstrap"] < -20.0


def test_q_floor_bounds_the_critic_from_below():
    """``q_floor`` (HAC's Q bound [−H, 0]): transitions whose bootstrapped return falls far below −H
    hold Q at −H, while the default floor −1/(1−γ) lets the same transitions fall past it."""
    rng = np.random.default_rng(0)
    obs, goal, action = (rng.normal(size=(64, n)).astype(np.float32) for n in (4, 2, 2))
    action, reward = np.tanh(action), np.full(64, -5.0, np.float32)
    q = {}
    for floor in (-7.0, None):
        sac = GoalSAC(4, 2, 2, SACConfig(hidden=32, layers=2, batch_size=64, lr_critic=3e-3, q_floor=floor), seed=0)
        for _ in range(300):
            losses = sac.update(Transition(obs, goal, action, reward, obs))
        q[floor] = losses["q_mean"]
    assert abs(q[-7.0] + 7.0) < 0.7
    assert q[None] < -12.0
