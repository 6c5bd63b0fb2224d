"""eq. 15 by hand, its gradient, and the handling of equal and skip answers."""

import math

import pytest
import torch

from trainer.losses import dipper_loss, feasibility_loss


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
