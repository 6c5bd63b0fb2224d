"""Discriminator Actor-Critic (Kostrikov et al., 2018): ``--algo dac``'s adversarial imitation.

A discriminator D(s, g, a) learns to tell the task's one demonstration from the agent's own replay;
its logit is the reward SAC maximises, log D − log(1 − D) (DAC's reward, unbiased for episodes of
any length), in place of the environment's. Here the agent is single-level (the primitive chases
the task's goal g*, as ``--algo flat``), so D sees the same goal-conditioned transitions as SAC:
both sides hindsight-relabelled by the same rule (``HERBuffer.sample``), so D judges "is this the
action the demonstration takes toward g". DAC's absorbing-state treatment concerns episodes that
end in a terminal state; every episode here ends on the time limit, which SAC bootstraps through
(DAC's own handling of time-outs), so no absorbing state arises.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from trainer.higher import mlp

REWARD_CLIP = 10.0
"""The reward log D − log(1 − D) is D's logit, clipped to ±REWARD_CLIP so one confident output
cannot blow up SAC's targets."""


class Discriminator(nn.Module):
    """D(x) = σ(f(x)) for x = [normalised s, normalised g, a]: 1 on the demonstration, 0 on replay."""

    def __init__(self, input_dim: int, hidden: int, layers: int, gradient_penalty: float = 10.0):
        super().__init__()
        self.net = mlp(input_dim, 1, hidden, layers)
        self.gradient_penalty = gradient_penalty

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The logit f(x), shape (B,)."""
        return self.net(x).squeeze(-1)

    def loss(self, expert: torch.Tensor, agent: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """Binary cross-entropy (expert 1, agent 0) plus DAC's gradient penalty,
        ``gradient_penalty`` · E[(‖∇_x f(x̂)‖ − 1)²] on points x̂ between an expert and an agent input."""
        expert_logit, agent_logit = self(expert), self(agent)
        bce = (F.binary_cross_entropy_with_logits(expert_logit, torch.ones_like(expert_logit))
               + F.binary_cross_entropy_with_logits(agent_logit, torch.zeros_like(agent_logit)))
        mix = torch.rand(len(expert), 1)
        between = (mix * expert + (1 - mix) * agent).requires_grad_(True)
        grad, = torch.autograd.grad(self(between).sum(), between, create_graph=True)
        penalty = (grad.norm(dim=-1) - 1).square().mean()
        stats = {"bce": float(bce.detach()), "penalty": float(penalty.detach()),
                 "expert_accuracy": float((expert_logit > 0).float().mean()),
                 "agent_accuracy": float((agent_logit < 0).float().mean())}
        return bce + self.gradient_penalty * penalty, stats

    @torch.no_grad()
    def reward(self, x: torch.Tensor) -> torch.Tensor:
        """DAC's reward log D(x) − log(1 − D(x)) = f(x), clipped to ±REWARD_CLIP."""
        return self(x).clamp(-REWARD_CLIP, REWARD_CLIP)
