"""π_U's log-density matches torch.distributions' tanh-Gaussian, and samples stay in the box."""

import numpy as np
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
