"""The higher-level objectives of DIPPER, as pure functions of tensors."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def dipper_loss(
    logp_1: torch.Tensor,
    logp_2: torch.Tensor,
    v_1: torch.Tensor,
    v_2: torch.Tensor,
    preference: torch.Tensor,
    alpha: float,
    lam: float,
    ref_1: torch.Tensor | None = None,
    ref_2: torch.Tensor | None = None,
) -> torch.Tensor:
    """The DIPPER maximum-likelihood objective, eq. 15, with soft labels.

    With the implicit reward r̂(s, g) = α log π_U(g|s) + λ V_L^k(s, g) summed over a segment,
    the Bradley–Terry logit of "segment 1 preferred" is

        z = Σ_t α (log π_U(g¹_t|s¹_t) − log π_U(g²_t|s²_t)) + λ (V_L^k(s¹_t, g¹_t) − V_L^k(s²_t, g²_t))

    and the loss is the cross-entropy −[y log σ(z) + (1 − y) log σ(−z)], averaged over the batch.
    ``preference`` = y = P(segment 1 preferred): 1 or 0 for a strict answer, 0.5 for "equal"
    (both orderings weighted equally). "Skip" answers carry no preference and must not be passed.

    Args:
        logp_1, logp_2: (batch, steps) log π_U of each segment's subgoals under the current policy.
        v_1, v_2: (batch, steps) lower-level values V_L^k(s_t, g_t) of the same steps. In eq. 15
            they do not depend on π_U's parameters: pass them detached (they re-weight pairs, eq. 16).
        preference: (batch,) P(segment 1 preferred) in [0, 1].
        alpha: KL weight α of eq. 5.
        lam: primitive-regularisation weight λ of eq. 8 (0 gives DIPPER-NO-V). Eq. 15 as written
            adds +λΔV; the sign that eq. 9's π_ref ∝ exp(m V_L) implies is −λΔV (``dipper-feasible``
            passes −λ, see ``preference_logit``).
        ref_1, ref_2: optional (batch, steps) log π_ref of the same subgoals (DPO's reference, eq. 4:
            the behaviour policy's log-probability when the subgoal was proposed); the logit then
            uses log π_U − log π_ref, so a fixed dataset pulls π_U only as far as σ saturates
            from where the data was collected.

    Returns:
        The scalar loss.
    """
    if logp_1.shape != logp_2.shape or v_1.shape != logp_1.shape or v_2.shape != logp_1.shape:
        raise ValueError(
            f"logp_1, logp_2, v_1, v_2 must share one (batch, steps) shape; got {tuple(logp_1.shape)}, "
            f"{tuple(logp_2.shape)}, {tuple(v_1.shape)}, {tuple(v_2.shape)}"
        )
    if logp_1.ndim != 2 or preference.shape != logp_1.shape[:1]:
        raise ValueError(f"preference must have shape (batch,) = ({logp_1.shape[0]},); got {tuple(preference.shape)}")
    if not torch.all((preference >= 0) & (preference <= 1)):  # also catches NaN
        raise ValueError("preference must lie in [0, 1]; drop 'skip' answers before the loss")
    logit = preference_logit(logp_1, logp_2, v_1, v_2, alpha, lam, ref_1, ref_2)
    return -(preference * F.logsigmoid(logit) + (1 - preference) * F.logsigmoid(-logit)).mean()


def preference_logit(
    logp_1: torch.Tensor,
    logp_2: torch.Tensor,
    v_1: torch.Tensor,
    v_2: torch.Tensor,
    alpha: float,
    lam: float,
    ref_1: torch.Tensor | None = None,
    ref_2: torch.Tensor | None = None,
) -> torch.Tensor:
    """z of eq. 15 (inside σ): Σ_t α(log π_U¹ − log π_ref¹ − log π_U² + log π_ref²) + λ(V¹ − V²), shape (batch,).

    σ(z) is π_U's implied P(segment 1 preferred); its sign against a strict label is the held-out
    accuracy the trainer reports. Which way λ points: fitting z to preferences gives
    α log π_U + λ V ≈ r, i.e. π_U ∝ exp((r − λV)/α), which favours subgoals with *low* V for λ > 0
    (eq. 15 keeps −λ(−V^k) of eq. 14's −λ(V − V*) after dropping V). Eq. 9 intends
    π_ref ∝ exp(m V), i.e. r = α log(π_U/π_ref) = α log π_U − λ V: the logit with −λ. ``tests/
    test_losses.py`` fits both on a 1-D toy and checks which raises E[V] under π_U.
    """
    if ref_1 is not None:
        logp_1 = logp_1 - ref_1
    if ref_2 is not None:
        logp_2 = logp_2 - ref_2
    return (alpha * (logp_1 - logp_2) + lam * (v_1 - v_2)).sum(dim=1)


def gaussian_kl(mean_p: torch.Tensor, log_std_p: torch.Tensor, mean_q: torch.Tensor, log_std_q: torch.Tensor) -> torch.Tensor:
    """KL(p ‖ q) of diagonal Gaussians, summed over the last axis.

    π_U is a Gaussian in the pre-tanh space u; tanh and the box scaling are one bijection for both
    policies, so this is also the KL between the subgoal distributions.
    """
    var_p, var_q = (2 * log_std_p).exp(), (2 * log_std_q).exp()
    return (log_std_q - log_std_p + (var_p + (mean_p - mean_q) ** 2) / (2 * var_q) - 0.5).sum(dim=-1)


def feasibility_loss(resampled_values: torch.Tensor, lam: float) -> torch.Tensor:
    """The ``dipper-reparam`` regulariser: −λ E_{g̃ ~ π_U(·|s)} V_L^k(s, g̃).

    Eq. 10 keeps λ V_L(s_t, g_t) inside the expectation over π_U; eq. 15 evaluates it only on the
    stored subgoals, where it is constant in π_U's parameters. Re-sampling g̃ with the
    reparameterisation trick and maximising V_L^k(s, g̃) gives the regulariser a gradient that
    moves π_U toward subgoals the primitive expects to reach.

    Args:
        resampled_values: (batch, steps) V_L^k(s_t, g̃_t), differentiable w.r.t. π_U through g̃_t.
        lam: the same λ as in eq. 15.
    """
    return -lam * resampled_values.mean()
