"""The paper's Capsule Network: capsule map encoder per observed step + state encoder + LSTM decoder."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .capsules import RoutingCapsules, squash


@dataclass(frozen=True)
class ModelConfig:
    layers: int = 5  # road_segment, drivable_area, lane, walkway, agent
    future_steps: int = 12  # tau: 6 s at 2 Hz
    maps_of: str = "all"  # "all" = Capsule-Encoder_rho (paper's final), "last" = Capsule-Encoder_1
    routing: str = "inputs"  # [ours]; "outputs" = Sabour's softmax over outputs
    iterations: int = 3
    hidden: int = 128
    # [ours] the decoder's outputs are read in units of `output_scale` metres. Futures reach tens
    # of metres while a fresh Linear outputs ~1, and Adam moves weights by ~lr per step, so unit
    # outputs would take thousands of steps just to reach the right scale. A constant, not a parameter.
    output_scale: float = 10.0


class PrimaryCapsules(nn.Module):
    """Phi_base (Conv 1->64, k9 s2, ELU) and Phi_lower (4 stacks of Conv 64->32 k9 s2, Conv 32->16 k2 s2).

    64x64 -> 28x28 -> 10x10 -> 5x5; the 4 stacks are the 4 dimensions of 16*5*5 = 400 capsules.
    """

    def __init__(self):
        super().__init__()
        self.base = nn.Sequential(nn.Conv2d(1, 64, 9, stride=2), nn.ELU())
        self.stacks = nn.ModuleList(
            nn.Sequential(nn.Conv2d(64, 32, 9, stride=2), nn.Conv2d(32, 16, 2, stride=2)) for _ in range(4))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: [B, 1, 64, 64]
        h = self.base(x)
        caps = torch.stack([s(h).flatten(1) for s in self.stacks], dim=-1)  # [B, 400, 4]
        return squash(caps)


class CapsuleEncoder(nn.Module):
    """One step's 5 layer images -> z_t (128D): shared primary capsules, a higher capsule per layer, final."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.primary = PrimaryCapsules()
        self.higher = nn.ModuleList(RoutingCapsules(400, 4, 1, 32, cfg.iterations, cfg.routing)
                                    for _ in range(cfg.layers))
        self.final = RoutingCapsules(cfg.layers, 32, 1, cfg.hidden, cfg.iterations, cfg.routing)

    def forward(self, maps: torch.Tensor) -> torch.Tensor:  # maps: [B, 5, 64, 64] in [0, 1]
        b, nl = maps.shape[:2]
        prim = self.primary(maps.reshape(b * nl, 1, *maps.shape[2:])).reshape(b, nl, 400, 4)
        layer_caps = torch.cat([h(prim[:, i]) for i, h in enumerate(self.higher)], dim=1)  # [B, 5, 32]
        return self.final(layer_caps)[:, 0]  # [B, 128]


class CapsulePredictor(nn.Module):
    def __init__(self, cfg: ModelConfig = ModelConfig()):
        super().__init__()
        if cfg.maps_of not in ("all", "last"):
            raise ValueError(f"maps_of must be 'all' or 'last', got {cfg.maps_of!r}")
        self.cfg = cfg
        self.encoder = CapsuleEncoder(cfg)
        self.state_encoder = nn.Sequential(nn.Linear(5, cfg.hidden), nn.ELU())
        self.lstm = nn.LSTM(2 * cfg.hidden, cfg.hidden, batch_first=True)
        self.decoder = nn.Linear(cfg.hidden, 2 * cfg.future_steps)

    def forward(self, layers: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """layers [B, T, 5, 64, 64] in [0, 1], standardised states [B, T, 5] -> future offsets [B, tau, 2]."""
        b, t = states.shape[:2]
        if self.cfg.maps_of == "all":
            z = self.encoder(layers.reshape(b * t, *layers.shape[2:])).reshape(b, t, -1)
        else:  # Capsule-Encoder_1: the map of the current step only, repeated over the steps
            z = self.encoder(layers[:, -1]).unsqueeze(1).expand(b, t, -1)
        h, _ = self.lstm(torch.cat([z, self.state_encoder(states)], dim=-1))
        return self.cfg.output_scale * self.decoder(h[:, -1]).reshape(b, self.cfg.future_steps, 2)


def parameter_counts(model: CapsulePredictor) -> dict[str, int]:
    def n(m: nn.Module) -> int:
        return sum(p.numel() for p in m.parameters())

    return {"encoder": n(model.encoder), "total": n(model)}
