"""Capsule maths (Sabour et al. 2017, as used by Dulian & Murray): squash and routing-by-agreement."""

from __future__ import annotations

import torch
from torch import nn


def squash(v: torch.Tensor, dim: int = -1, eps: float = 1e-8) -> torch.Tensor:
    """squash(v) = |v|^2 / (1 + |v|^2) * v / |v|: keeps the direction, maps the length into [0, 1)."""
    sq = (v * v).sum(dim=dim, keepdim=True)
    return sq / (1.0 + sq) * v / torch.sqrt(sq + eps)


def route(u_hat: torch.Tensor, iterations: int = 3, normalise: str = "inputs") -> tuple[torch.Tensor, torch.Tensor]:
    """Routing-by-agreement from predictions u_hat [B, I, J, D] to J output capsules [B, J, D].

    :param normalise: "inputs" ([ours], default) normalises the couplings over the I input
        capsules, which still routes when J = 1; "outputs" is Sabour's softmax over the J outputs
        (constant for a single output capsule, kept for the ablation).
    :return: (output capsules [B, J, D], couplings [B, I, J]).
    """
    b = torch.zeros(u_hat.shape[:3], device=u_hat.device, dtype=u_hat.dtype)
    axis = 1 if normalise == "inputs" else 2
    for it in range(iterations):
        c = torch.softmax(b, dim=axis)
        v = squash((c.unsqueeze(-1) * u_hat).sum(dim=1))
        if it + 1 < iterations:
            b = b + (u_hat * v.unsqueeze(1)).sum(dim=-1)
    return v, c


class RoutingCapsules(nn.Module):
    """I input capsules of size D_in -> J output capsules of size D_out, one W per (input, output)."""

    def __init__(self, n_in: int, d_in: int, n_out: int, d_out: int, iterations: int = 3,
                 normalise: str = "inputs"):
        super().__init__()
        if normalise not in ("inputs", "outputs"):
            raise ValueError(f"normalise must be 'inputs' or 'outputs', got {normalise!r}")
        self.W = nn.Parameter(0.05 * torch.randn(n_in, n_out, d_out, d_in))
        self.iterations, self.normalise = iterations, normalise

    def forward(self, u: torch.Tensor) -> torch.Tensor:  # u: [B, I, D_in]
        u_hat = torch.einsum("ijod,bid->bijo", self.W, u)
        v, _ = route(u_hat, self.iterations, self.normalise)
        return v
