"""eq. 15 by hand, its gradient, and the handling of equal and skip answers."""

import math

import pytest
import torch

from trainer.losses import dipper_loss, feasibility_loss, gaussian_kl, preference_logit


def by_hand(logp_1, logp_2, v_1, v_2, y, alpha, lam):
    z = sum(alpha * (a - b) + lam * (c - d) for a, b, c, d in zip(logp_1, logp_2, v_1, v_2))
    sigma = 1 / (1 + math.exp(-z))
    return -(y * math.log(sigma) + (1 - y) * math.log(1 - sigma))


def test_matches_eq15_computed_by_hand():
    logp_1 = [[-1.0, -2.0, -0.5], [0.3, -0.7, -1.1]]
    logp_2 = [[-1.5, -0.2, -0.9], [-2.0, 0.1, -0.4]]
    v_1 = [[-3.0, -1.0, -2.0], [-0.5, -0.5, -4.0]]
    v_2 = [[-2.0, -2.5, -0.5], [-6.0, -1.0, -1.0]]
    y = [1.0, 0.0]
    alpha, lam = 0.7, 0.2
    expected = sum(by_hand(*(row[i] for row in (logp_1, logp_2, v_1, v_2)), y[i], alpha, lam) for i in range(2)) / 2
    got = dipper_loss(*(torch.tensor(x) for x in (logp_1, logp_2, v_1, v_2, y)), alpha=alpha, lam=lam)
    assert got.item() == pytest.approx(expected, rel=1e-6)


def test_gradient_raises_logp_of_preferred_segment():
    logp_1 = torch.zeros(4, 3, requires_grad=True)
    logp_2 = torch.zeros(4, 3, requires_grad=True)
    v = torch.zeros(4, 3)
    loss = dipper_loss(logp_1, logp_2, v, v, torch.ones(4), alpha=0.5, lam=0.1)
    loss.backward()
    # gradient descent moves along −grad: up for the preferred, down for the other
    assert torch.all(logp_1.grad < 0)
    assert torch.all(logp_2.grad > 0)
    # eq. 16: the weight σ(r̂₂ − r̂₁) is 1/2 at a tie, so each step's gradient is −α/2 / batch
    assert logp_1.grad[0, 0].item() == pytest.approx(-0.5 * 0.5 / 4)


def test_value_term_reweights_pairs_as_eq16_says():
    logp = torch.zeros(1, 2, requires_grad=True)
    other = torch.zeros(1, 2)
    agree = torch.tensor([[1.0, 1.0]])  # V favours the preferred segment already: smaller weight
    disagree = torch.tensor([[-1.0, -1.0]])
    grads = []
    for v_1 in (agree, disagree):
        logp.grad = None
        dipper_loss(logp, other, v_1, torch.zeros(1, 2), torch.ones(1), alpha=1.0, lam=1.0).backward()
        grads.append(logp.grad.abs().sum().item())
    assert grads[0] < grads[1]


def test_equal_is_symmetric_and_minimised_at_a_tie():
    base = torch.zeros(1, 2)
    delta = torch.tensor([[0.4, 0.4]])
    equal = torch.tensor([0.5])
    at_tie = dipper_loss(base, base, base, base, equal, alpha=1.0, lam=0.0)
    ahead = dipper_loss(base + delta, base, base, base, equal, alpha=1.0, lam=0.0)
    behind = dipper_loss(base, base + delta, base, base, equal, alpha=1.0, lam=0.0)
    assert at_tie.item() == pytest.approx(math.log(2))
    assert ahead.item() == pytest.approx(behind.item())
    assert ahead.item() > at_tie.item()


def test_no_v_ignores_values_and_skip_is_rejected():
    logp_1, logp_2 = torch.randn(3, 2), torch.randn(3, 2)
    y = torch.tensor([1.0, 0.0, 0.5])
    a = dipper_loss(logp_1, logp_2, torch.randn(3, 2), torch.randn(3, 2), y, alpha=1.0, lam=0.0)
    b = dipper_loss(logp_1, logp_2, torch.zeros(3, 2), torch.zeros(3, 2), y, alpha=1.0, lam=0.0)
    assert a.item() == pytest.approx(b.item())
    with pytest.raises(ValueError, match="skip"):
        dipper_loss(logp_1, logp_2, logp_1, logp_2, torch.tensor([1.0, float("nan"), 0.0]), 1.0, 0.1)
    with pytest.raises(ValueError, match="shape"):
        dipper_loss(logp_1, logp_2[:, :1], logp_1, logp_2, y, 1.0, 0.1)


def test_feasibility_loss_pushes_values_up():
    values = torch.tensor([[-3.0, -1.0]], requires_grad=True)
    feasibility_loss(values, lam=0.5).backward()
    assert torch.all(values.grad < 0)
    assert feasibility_loss(values, lam=0.5).item() == pytest.approx(1.0)


def fit_toy(lam: float, steps: int = 600) -> float:
    """Fit a 1-D Gaussian π_U by eq. 15's loss to soft preferences of a reward that peaks at g = 0.6,
    with V(g) = −50|g| (subgoals far from 0 are hard to reach); returns E_{g~π_U}[V(g)].

    The labels are a B-Pref teacher's P(1 ≻ 2) = σ(5 Δr), so the fit has a finite optimum:
    α log π_U + λV = 5r + c, i.e. log π_U = −5(g − 0.6)² − λV; λ = ±0.05 moves its mean to about
    0.85 and 0.35."""
    gen = torch.Generator().manual_seed(0)
    g = torch.rand(2048, 2, generator=gen) * 2 - 1  # two subgoals per pair, one step each
    reward = -(g - 0.6) ** 2
    y = torch.sigmoid(5 * (reward[:, 0] - reward[:, 1]))
    value = -50 * g.abs()
    mean, log_std = torch.zeros(1, requires_grad=True), torch.zeros(1, requires_grad=True)
    optimizer = torch.optim.Adam([mean, log_std], lr=0.03)
    for _ in range(steps):
        logp = torch.distributions.Normal(mean, log_std.exp()).log_prob(g)
        loss = dipper_loss(logp[:, :1], logp[:, 1:], value[:, :1], value[:, 1:], y, alpha=1.0, lam=lam)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    samples = mean.detach() + log_std.detach().exp() * torch.randn(20_000, generator=gen)
    return float((-50 * samples.abs()).mean())


def test_toy_direction_of_each_sign_of_lambda():
    """Eq. 15 as written (+λΔV) moves π_U toward *less* reachable subgoals than λ = 0 does; the sign
    eq. 9's π_ref ∝ exp(m V) implies (−λΔV, ``dipper-feasible``) moves it toward more reachable ones."""
    eq15, none, feasible = fit_toy(+0.05), fit_toy(0.0), fit_toy(-0.05)
    assert eq15 < none - 5.0
    assert feasible > none + 5.0


def test_reference_log_probabilities_enter_the_logit():
    """With π_ref = the behaviour policy, the logit is Σ α(log π − log π_ref)¹ − (…)²: a policy
    equal to its reference gives z = λΔV only."""
    logp_1, logp_2 = torch.tensor([[-1.0, 2.0]]), torch.tensor([[0.5, 0.5]])
    v_1, v_2 = torch.tensor([[-2.0, -1.0]]), torch.tensor([[-1.0, -1.0]])
    z = preference_logit(logp_1, logp_2, v_1, v_2, alpha=2.0, lam=0.5, ref_1=logp_1, ref_2=logp_2)
    assert z.item() == pytest.approx(0.5 * (-3.0 + 2.0))
    z = preference_logit(logp_1, logp_2, v_1, v_2, alpha=2.0, lam=0.0, ref_1=torch.zeros(1, 2), ref_2=logp_2)
    assert z.item() == pytest.approx(2.0 * 1.0)
    loss = dipper_loss(logp_1, logp_2, v_1, v_2, torch.ones(1), 2.0, 0.0, torch.zeros(1, 2), logp_2)
    assert loss.item() == pytest.approx(-math.log(1 / (1 + math.exp(-2.0))))


def test_gaussian_kl_is_zero_at_equality_and_matches_torch():
    mean_p, log_std_p = torch.tensor([[0.3, -1.0]]), torch.tensor([[0.1, -0.5]])
    mean_q, log_std_q = torch.tensor([[0.0, 0.5]]), torch.tensor([[-0.2, 0.3]])
    assert gaussian_kl(mean_p, log_std_p, mean_p, log_std_p).item() == pytest.approx(0.0, abs=1e-7)
    expected = torch.distributions.kl_divergence(torch.distributions.Normal(mean_p, log_std_p.exp()),
                                                 torch.distributions.Normal(mean_q, log_std_q.exp())).sum()
    assert gaussian_kl(mean_p, log_std_p, mean_q, log_std_q).item() == pytest.approx(expected.item(), rel=1e-5)
