"""[ours] Several modes: which predicted trajectory is "the" one for a target, and the MTP-style loss.

The best mode is chosen as the devkit's `MTPLoss` chooses it: among the modes whose final point is
within `angle_deg` of the target's final point (seen from the origin), the one with the smallest
mean L2 distance. Where no mode is within the angle, `MTPLoss` draws one at random; we take the
closest by mean L2 instead, so that a batch always trains the mode nearest to what happened and a
run stays deterministic. The loss is the paper's regression loss J = alpha MAE + beta MSE on the
best mode plus the cross-entropy of the mode logits against it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def final_angles_deg(trajs: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Angle (degrees, [0, 180]) between each mode's final point and the target's: [B, K]."""
    a, b = trajs[:, :, -1], target[:, None, -1]
    norms = a.norm(dim=-1) * b.norm(dim=-1)
    cos = (a * b).sum(-1) / norms.clamp_min(1e-12)
    ang = torch.rad2deg(torch.acos(cos.clamp(-1.0, 1.0)))
    return torch.where(norms < 1e-9, torch.zeros_like(ang), ang)  # MTPLoss: a zero vector has angle 0


def best_mode(trajs: torch.Tensor, target: torch.Tensor, angle_deg: float = 5.0) -> torch.Tensor:
    """Index [B] of the best of K modes trajs [B, K, F, 2] for target [B, F, 2]."""
    dist = (trajs - target[:, None]).norm(dim=-1).mean(-1)  # [B, K] mean L2
    within = final_angles_deg(trajs, target) <= angle_deg
    masked = torch.where(within, dist, torch.full_like(dist, float("inf")))
    return torch.where(within.any(1), masked.argmin(1), dist.argmin(1))


def loss_fn(pred: torch.Tensor, target: torch.Tensor, alpha: float = 1.0, beta: float = 1.0) -> torch.Tensor:
    """The paper's regression loss J = alpha MAE + beta MSE of one trajectory per sample."""
    err = pred - target
    return alpha * err.abs().mean() + beta * (err * err).mean()


def multimodal_loss(trajs: torch.Tensor, logits: torch.Tensor, target: torch.Tensor, alpha: float, beta: float,
                    angle_deg: float = 5.0) -> torch.Tensor:
    """J on the best mode + cross-entropy of the logits [B, K] against it (trajs [B, K, F, 2])."""
    best = best_mode(trajs.detach(), target, angle_deg)
    err = trajs[torch.arange(len(best)), best] - target
    return alpha * err.abs().mean() + beta * (err * err).mean() + F.cross_entropy(logits, best)
