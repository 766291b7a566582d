"""[ours] The agent's frame: inputs turned so the agent heads up, outputs turned back to global axes.

The paper feeds north-up chunks and global-axes states. A model that sees a street in every
orientation must learn each turn once per heading, which is where small real datasets hurt most.
With `frame="agent"` the model itself turns its inputs by the current yaw psi (the last state's):
- velocities and accelerations of every observed step are rotated by -psi (x forward, y left),
  yaw becomes yaw - psi, and these are standardised with statistics of the training split in
  this frame;
- every chunk is rotated about the agent's pixel by pi/2 - psi, so that the heading points to
  row 0 (bilinear; the corners beyond the chunk's inscribed circle come in as 0, i.e. no map);
- the decoder's offsets (and the cv prior) are in the agent frame and rotated by +psi at the end.
The model's input and output are still the store's (north-up, global axes): every loader, metric,
submission and baseline is unchanged, and the checkpoint carries what the frame needs as buffers.
"""

from __future__ import annotations

import math

import torch


def rotate_xy(v: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotate [..., 2] vectors counter-clockwise by `angle` (broadcast over the leading dims)."""
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], dim=-1)


def agent_states(raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw global states [B, T, 5] = (v_x, v_y, a_x, a_y, yaw) -> (agent-frame states [B, T, 5], psi [B]).

    psi is the current (last) yaw; the yaw history is unwrapped, so yaw - psi is small and continuous.
    """
    psi = raw[:, -1, 4]
    a = -psi[:, None]
    return torch.cat([rotate_xy(raw[..., 0:2], a), rotate_xy(raw[..., 2:4], a),
                      (raw[..., 4] - psi[:, None])[..., None]], dim=-1), psi


def rotation_grid(psi: torch.Tensor, size: int, centre: torch.Tensor) -> torch.Tensor:
    """grid_sample grid [B, P, P, 2] that turns north-up chunks heading-up about `centre` (row, col).

    Output pixel q samples the input at p = centre + R(-phi)(q - centre), phi = pi/2 - psi, in world
    axes (x = +col, y = -row: row 0 is the north edge).
    """
    idx = torch.arange(size, dtype=psi.dtype, device=psi.device)
    rows, cols = torch.meshgrid(idx, idx, indexing="ij")
    q = torch.stack([cols - centre[1], centre[0] - rows], dim=-1)  # world offsets (x, y) in pixels
    phi = math.pi / 2 - psi
    p = rotate_xy(q[None], -phi[:, None, None])  # [B, P, P, 2]
    col, row = centre[1] + p[..., 0], centre[0] - p[..., 1]
    scale = 2.0 / (size - 1)  # align_corners=True: index 0 -> -1, size - 1 -> +1
    return torch.stack([col * scale - 1, row * scale - 1], dim=-1)


def heading_up(layers: torch.Tensor, psi: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """Chunks [B, T, L, P, P] (north-up) -> the same chunks with the agent's current heading up."""
    b, t, nl, p, _ = layers.shape
    grid = rotation_grid(psi, p, centre).to(layers.dtype)
    out = torch.nn.functional.grid_sample(layers.reshape(b, t * nl, p, p), grid, mode="bilinear",
                                          padding_mode="zeros", align_corners=True)
    return out.reshape(b, t, nl, p, p)
