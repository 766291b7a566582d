"""Capsule maths (Sabour et al. 2017, as used by Dulian & Murray): squash and routing-by-agreement.

Every layer of the paper routes to a *single* output capsule, where Sabour's softmax over the
outputs is the constant 1: a plain sum that never routes. The couplings must therefore be
normalised over the inputs, and how matters (measured, docs/decisions.md):

- ``scaled`` [ours, default]: c_i = I * softmax_i(b). Uniform couplings give Sabour's sum, and
  agreement still moves weight between the inputs.
- ``outputs``: Sabour's softmax over the outputs (for J = 1 the plain sum, no routing).
- ``maxmin``: max-min normalisation of the logits over the inputs (Zhao et al. 2019, "Capsule
  networks with max-min normalization"): c_i in [lo, 1], all 1 while the logits are uniform.
- ``inputs``: a plain softmax over the inputs. It turns the sum into an average (/ 400), and
  squash maps a small length L to about L^2, so after three capsule layers the map code is ~1e-16
  and carries no gradient. Kept only to reproduce that failure (the map-path health check must
  catch it); never use it to train.
"""

from __future__ import annotations

import torch
from torch import nn

from capsprep.train.config import ROUTINGS

MAXMIN_LOW = 0.01  # Zhao et al.'s lower bound: a disagreeing input keeps a little weight


def squash(v: torch.Tensor, dim: int = -1, eps: float = 1e-8) -> torch.Tensor:
    """squash(v) = |v|^2 / (1 + |v|^2) * v / |v|: keeps the direction, maps the length into [0, 1)."""
    sq = (v * v).sum(dim=dim, keepdim=True)
    return sq / (1.0 + sq) * v / torch.sqrt(sq + eps)


def couplings(b: torch.Tensor, normalise: str) -> torch.Tensor:
    """Coupling coefficients c [B, I, J] from routing logits b [B, I, J]."""
    n_in = b.shape[1]
    if normalise == "scaled":
        return n_in * torch.softmax(b, dim=1)
    if normalise == "outputs":
        return torch.softmax(b, dim=2)
    if normalise == "inputs":
        return torch.softmax(b, dim=1)
    if normalise == "maxmin":
        lo, hi = b.amin(dim=1, keepdim=True), b.amax(dim=1, keepdim=True)
        span = hi - lo
        unit = (b - lo) / span.clamp_min(1e-12)
        return torch.where(span > 1e-12, MAXMIN_LOW + (1 - MAXMIN_LOW) * unit, torch.ones_like(b))
    raise ValueError(f"routing must be one of {', '.join(ROUTINGS)}; got {normalise!r}")


def route(u_hat: torch.Tensor, iterations: int = 3, normalise: str = "scaled",
          return_history: bool = False):
    """Routing-by-agreement from predictions u_hat [B, I, J, D] to J output capsules [B, J, D].

    :param normalise: how the couplings are normalised (see the module docstring).
    :param return_history: also return the couplings of every iteration (for tests and health).
    :return: (output capsules [B, J, D], last couplings [B, I, J]) [, list of couplings].
    """
    b = torch.zeros(u_hat.shape[:3], device=u_hat.device, dtype=u_hat.dtype)
    history = []
    for it in range(iterations):
        c = couplings(b, normalise)
        history.append(c)
        v = squash((c.unsqueeze(-1) * u_hat).sum(dim=1))
        if it + 1 < iterations:
            b = b + (u_hat * v.unsqueeze(1)).sum(dim=-1)
    return (v, c, history) if return_history else (v, c)


class RoutingCapsules(nn.Module):
    """I input capsules of size D_in -> J output capsules of size D_out, one W per (input, output)."""

    def __init__(self, n_in: int, d_in: int, n_out: int, d_out: int, iterations: int = 3,
                 normalise: str = "scaled"):
        super().__init__()
        if normalise not in ROUTINGS:
            raise ValueError(f"routing must be one of {', '.join(ROUTINGS)}; got {normalise!r}")
        self.W = nn.Parameter(0.05 * torch.randn(n_in, n_out, d_out, d_in))
        self.iterations, self.normalise = iterations, normalise

    def forward(self, u: torch.Tensor) -> torch.Tensor:  # u: [B, I, D_in]
        u_hat = torch.einsum("ijod,bid->bijo", self.W, u)
        v, _ = route(u_hat, self.iterations, self.normalise)
        return v
