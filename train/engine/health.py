"""Is the map path alive? Capsule lengths, the spread of z over a batch, gradients per block, and how far
the prediction moves when the map is zeroed, all on one real batch.

Exact parameter counts and shapes once passed while z was ~1e-16 for every input (a plain softmax
over 400 inputs averages, and squash maps a small length L to ~L^2). These figures catch that.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from capsprep.train.data.stream import ShardStream, SplitData, loader

# Dead means no signal at all, not a weak one: the broken routing gives |z| spread ~1e-17 and a
# map effect of exactly 0 m, a live network at init ~1e-2 and a few mm. Thresholds sit far from both. The
# quick profile's decoder starts at zero and its z floor (0.01) damps a code that hardly varies over a batch,
# so after a 16-sample epoch (two steps) its map moves the prediction by ~1e-4 m, alive and still growing.
DEAD_Z_SPREAD = 1e-6
DEAD_MAP_EFFECT_M = 1e-5


def _norm(grads: list[torch.Tensor | None]) -> float:
    grads = [g.detach().flatten() for g in grads if g is not None]
    return float(torch.cat(grads).norm()) if grads else 0.0


def blocks(model: nn.Module) -> dict[str, list[torch.Tensor | None]]:
    """The gradients of each named block, in the order data flows through the blocks (the model names them)."""
    return model.grad_blocks()


def _moved(model: nn.Module, layers: torch.Tensor, states: torch.Tensor, other_maps: torch.Tensor) -> float:
    """Mean displacement (m, over samples and the 12 points) of the prediction when the 4 map layers
    are replaced by `other_maps` [B, T, 4, P, P]; the agent layer stays. The model's mode is kept."""
    was = model.training
    model.eval()
    with torch.no_grad():
        p = model(layers, states)
        altered = layers.clone()
        altered[:, :, :-1] = other_maps
        p1 = model(altered, states)
    model.train(was)
    return float((p - p1).norm(dim=-1).mean())


def map_effect(model: nn.Module, layers: torch.Tensor, states: torch.Tensor) -> float:
    """How far the prediction moves (m) when the map layers are zeroed."""
    return _moved(model, layers, states, torch.zeros_like(layers[:, :, :-1]))


def map_swap_effect(model: nn.Module, layers: torch.Tensor, states: torch.Tensor) -> float:
    """How far the prediction moves (m) when each sample gets another sample's map layers.

    Unlike zeroing, the swapped maps are real maps (in distribution): this is how much the
    prediction depends on *which* map it sees.
    """
    return _moved(model, layers, states, layers.roll(1, dims=0)[:, :, :-1])


def measure(model: nn.Module, layers: torch.Tensor, states: torch.Tensor, target: torch.Tensor,
            weights: tuple[float, float] = (1.0, 1.0)) -> dict:
    """Health figures of `model` on one batch (layers in [0, 1]). Leaves the model's gradients zeroed and
    its buffers as they were: the batch is the validation split's, and a batch norm's running statistics
    must never learn from it."""
    rec: dict = {"batch": int(states.shape[0])}
    buffers = {k: v.clone() for k, v in model.state_dict().items() if k in dict(model.named_buffers())}
    if model.reads_layers:
        with torch.no_grad():
            inside, z = model.encode_parts(model.current_maps(layers, states))
        rec.update(inside)
        rec.update(z_norm=float(z.norm(dim=-1).mean()), z_spread=float((z - z.mean(0)).norm(dim=-1).mean()))
        rec["map_effect_m"] = map_effect(model, layers, states)
        rec["map_swap_m"] = map_swap_effect(model, layers, states)
    model.zero_grad(set_to_none=True)
    # measured on the training loss (MTP, CoverNet: the devkit's; CoverNet's argmax has no gradient)
    loss = model.training_loss(layers, states, target, *weights)
    loss.backward()
    rec["grad_norm"] = {name: _norm(grads) for name, grads in blocks(model).items()}
    model.zero_grad(set_to_none=True)
    model.load_state_dict(buffers, strict=False)
    return rec


def dead_reason(rec: dict) -> str | None:
    """Why the map path is dead (a sentence naming what was measured), or None if it is alive."""
    if "z_spread" not in rec:
        return None
    if rec["z_spread"] < DEAD_Z_SPREAD:
        return (f"the map code z does not vary over a batch (spread {rec['z_spread']:.1e}, |z| {rec['z_norm']:.1e}; "
                f"needs >= {DEAD_Z_SPREAD:.0e})")
    if rec["map_effect_m"] < DEAD_MAP_EFFECT_M:
        return (f"zeroing the map moves the predictions by {rec['map_effect_m']:.1e} m "
                f"(needs >= {DEAD_MAP_EFFECT_M:.0e} m)")
    return None


def no_gradient(rec: dict) -> str | None:
    """Why nothing can learn any more (every block's gradient exactly 0), or None."""
    g = rec.get("grad_norm", {})
    if g and all(v == 0 for v in g.values()):
        return ("no gradient reaches any block (" + ", ".join(f"{k} 0" for k in g) + "): every output the loss "
                "sees is cut off, e.g. CoverNet's head, which ends in a ReLU, with all its logits <= 0; "
                "train again with a lower --lr")
    return None


def format_health(rec: dict) -> str:
    lines = []
    if "primary_len" in rec:
        caps = " ".join(f"{x:.3g}" for x in rec["layer_caps_len"])
        lines.append(f"primary capsules |u| {rec['primary_len']:.3g} | layer capsules |v| {caps}")
    if "z_norm" in rec:
        lines += [f"map code |z| {rec['z_norm']:.3g}, spread over the batch {rec['z_spread']:.3g} | "
                  f"zeroing the map moves the prediction {rec['map_effect_m']:.3g} m, another sample's map "
                  f"{rec['map_swap_m']:.3g} m"]
    g = rec["grad_norm"]
    lines.append("gradient norms: " + ", ".join(f"{k} {v:.2g}" for k, v in g.items()))
    return "\n".join(lines)


def health_batch(data: SplitData, n: int = 64, rows: np.ndarray | None = None) -> tuple[torch.Tensor, torch.Tensor,
                                                                                      torch.Tensor]:
    """A fixed batch (the first n of `rows`, by default the split's used rows) to measure the map path's health on."""
    probe = ShardStream(data, shuffle=False, buffer=0, rows=(data.rows if rows is None else rows)[:n])
    _, layers, states, target = next(iter(loader(probe, n)))
    return layers.float() / 255.0, states, target
