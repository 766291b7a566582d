"""The paper's Capsule Network (capsule map encoder per observed step + state encoder + LSTM decoder),
the same network with Table I's ResNet-50 map encoder, and the same without a map encoder (states
only), which measures what the map adds.

Every model takes (layers [B, T, L, 64, 64] in [0, 1], L the store's layer_names; standardised states
[B, T, 5]) and returns future offsets [B, tau, 2]; `get_model(cfg)` builds the one `cfg.name` names. Table II's MTP and
CoverNet (devkit_models.py) take the devkit's raster instead and return the same offsets.
"""

from __future__ import annotations

import torch
from torch import nn

from capsprep.train.config import ModelConfig
from capsprep.train.models.capsules import RoutingCapsules, squash
from capsprep.train.models.frame import agent_states, heading_up, rotate_xy
from capsprep.train.models.modes import loss_fn, multimodal_loss
from capsprep.train.models.protocol import Predictor


class PrimaryCapsules(nn.Module):
    """Phi_base (Conv 1->64, k9 s2, ELU) and Phi_lower (4 stacks of Conv 64->32 k9 s2, Conv 32->16 k2 s2).

    64x64 -> 28x28 -> 10x10 -> 5x5; the 4 stacks are the 4 dimensions of 16*5*5 = 400 capsules.
    The 4 stacks run fused, as one Conv(64->128, k9, s2) whose output channels 32k..32k+31 are stack
    k's, and one grouped Conv(128->64, k2, s2, groups=4): the same maths and parameters in two
    calls instead of eight (checkpoints with separate stacks still load).
    """

    STACKS, MID, OUT = 4, 32, 16

    def __init__(self):
        super().__init__()
        self.base = nn.Sequential(nn.Conv2d(1, 64, 9, stride=2), nn.ELU())
        self.lower1 = nn.Conv2d(64, self.STACKS * self.MID, 9, stride=2)
        self.lower2 = nn.Conv2d(self.STACKS * self.MID, self.STACKS * self.OUT, 2, stride=2, groups=self.STACKS)
        # Channels-last weights make oneDNN's 9x9 convolutions ~1.2x faster forward and backward on a CPU
        # (`make bench`); the values and the state dict's keys are the same.
        self.to(memory_format=torch.channels_last)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: [B, 1, 64, 64]
        h = self.lower2(self.lower1(self.base(x.contiguous(memory_format=torch.channels_last))))
        h = h.contiguous()  # [B, 4*16, 5, 5]: stack-major channels
        caps = h.reshape(h.shape[0], self.STACKS, -1).transpose(1, 2)  # [B, 400, 4]
        return squash(caps)

    def stack_slices(self, k: int) -> tuple[slice, slice]:
        """Stack k's output channels in lower1 and in lower2."""
        return slice(k * self.MID, (k + 1) * self.MID), slice(k * self.OUT, (k + 1) * self.OUT)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # Older checkpoints hold stacks.k.0 (Conv 64->32) and stacks.k.1 (Conv 32->16) per stack.
        old = [f"{prefix}stacks.{k}.{i}.{w}" for k in range(self.STACKS) for i in (0, 1) for w in ("weight", "bias")]
        if all(key in state_dict for key in old):
            for i, name in ((0, "lower1"), (1, "lower2")):
                for w in ("weight", "bias"):
                    state_dict[f"{prefix}{name}.{w}"] = torch.cat(
                        [state_dict.pop(f"{prefix}stacks.{k}.{i}.{w}") for k in range(self.STACKS)])
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


class UnfusedPrimaryCapsules(nn.Module):
    """Phi_base and Phi_lower as the paper writes them, 4 separate stacks: the reference that the
    fused `PrimaryCapsules` is tested and benchmarked against (same state-dict layout as old runs)."""

    def __init__(self):
        super().__init__()
        self.base = nn.Sequential(nn.Conv2d(1, 64, 9, stride=2), nn.ELU())
        self.stacks = nn.ModuleList(
            nn.Sequential(nn.Conv2d(64, 32, 9, stride=2), nn.Conv2d(32, 16, 2, stride=2)) for _ in range(4))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.base(x)
        return squash(torch.stack([s(h).flatten(1) for s in self.stacks], dim=-1))


class CapsuleEncoder(nn.Module):
    """One step's 5 layer images -> z_t (128D): shared primary capsules, a higher capsule per layer, final."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.primary = PrimaryCapsules()
        self.higher = nn.ModuleList(RoutingCapsules(400, 4, 1, 32, cfg.iterations, cfg.routing)
                                    for _ in range(cfg.layers))
        self.final = RoutingCapsules(cfg.layers, 32, 1, cfg.hidden, cfg.iterations, cfg.routing)

    def parts(self, maps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(primary capsules [B, L, 400, 4], layer capsules [B, L, 32], z [B, 128]) of maps [B, L, 64, 64]."""
        b, nl = maps.shape[:2]
        prim = self.primary(maps.reshape(b * nl, 1, *maps.shape[2:])).reshape(b, nl, 400, 4)
        layer_caps = torch.cat([h(prim[:, i]) for i, h in enumerate(self.higher)], dim=1)
        return prim, layer_caps, self.final(layer_caps)[:, 0]

    def forward(self, maps: torch.Tensor) -> torch.Tensor:  # maps: [B, L, 64, 64] in [0, 1]
        return self.parts(maps)[2]

    def grad_blocks(self) -> dict[str, list]:
        """Gradients per block, in the order data flows (for the health figures)."""
        p = self.primary
        out = {"primary.base": [q.grad for q in p.base.parameters()]}
        for k in range(p.STACKS):
            a, b = p.stack_slices(k)  # stack k's share of the fused convolutions
            c1, c2 = p.lower1, p.lower2
            out[f"primary.stack{k}"] = ([] if c1.weight.grad is None else
                                        [c1.weight.grad[a], c1.bias.grad[a], c2.weight.grad[b], c2.bias.grad[b]])
        for i, h in enumerate(self.higher):
            out[f"higher.{i}"] = [q.grad for q in h.parameters()]
        out["final"] = [q.grad for q in self.final.parameters()]
        return out


class StatesPredictor(Predictor):
    """State encoder Linear(5->128) + ELU, LSTM(hidden 128) over the T steps, Linear decoder to [tau, 2].

    The paper's network without its map encoder (the LSTM sees only the state features).
    """

    can_start_at_cv = True  # the protocol (protocol.py): with the cv prior and a zero decoder, it starts as cv

    def __init__(self, cfg: ModelConfig = ModelConfig(name="states"), map_features: int = 0):
        super().__init__()
        self.cfg = cfg
        self.state_encoder = nn.Sequential(nn.Linear(5, cfg.hidden), nn.ELU())
        self.lstm = nn.LSTM(map_features + cfg.hidden, cfg.hidden, batch_first=True)
        self.decoder = nn.Linear(cfg.hidden, cfg.modes * 2 * cfg.future_steps + (cfg.modes if cfg.modes > 1 else 0))
        if cfg.decoder_init == "zero":
            nn.init.zeros_(self.decoder.weight)
            nn.init.zeros_(self.decoder.bias)
        if cfg.prior == "cv" or cfg.frame == "agent":  # both need raw states
            self.register_buffer("state_mean", torch.zeros(5))
            self.register_buffer("state_std", torch.ones(5))
        if cfg.prior == "cv":
            self.register_buffer("steps_s", torch.arange(1, cfg.future_steps + 1) / cfg.hz)
        if cfg.frame == "agent":  # the agent frame's own standardisation, and where chunks are centred
            self.register_buffer("frame_mean", torch.zeros(5))
            self.register_buffer("frame_std", torch.ones(5))
            self.register_buffer("chunk_centre", torch.full((2,), 31.5))

    def set_standardisation(self, mean, std, raw_states=None, centre=None) -> None:
        """The statistics the states arrive standardised with (the prior and the agent frame need raw
        states). The agent frame also takes the training split's raw states [N, T, 5], to standardise
        its own features with, and the chunks' (row, col) centre."""
        if self.cfg.prior == "cv" or self.cfg.frame == "agent":  # the buffers exist
            self.state_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
            self.state_std.copy_(torch.as_tensor(std, dtype=torch.float32))
        if self.cfg.frame == "agent":
            if raw_states is None or centre is None:
                raise ValueError("the agent frame needs the training states and the chunk centre")
            f, _ = agent_states(torch.as_tensor(raw_states, dtype=torch.float32))
            self.frame_mean.copy_(f.mean((0, 1)))
            self.frame_std.copy_(f.std((0, 1)).clamp_min(1e-3))
            self.chunk_centre.copy_(torch.as_tensor(centre, dtype=torch.float32))

    def prepare(self) -> None:
        """Whatever the model builds from files before training (CoverNet: its trajectory set)."""

    def backbone(self) -> nn.Module | None:
        """The part Table I counts as the backbone (none without a map encoder)."""
        return None

    def map_encoder(self) -> nn.Module | None:
        """Our layers' encoder (its own learning rate, its own parameter count), or None."""
        return None

    def grad_blocks(self) -> dict[str, list]:
        """The gradients of each named block, in the order data flows through them (the health probe's)."""
        def grads(m: nn.Module) -> list:
            return [p.grad for p in m.parameters()]

        out = self.encoder.grad_blocks() if self.reads_layers else {}
        return {**out, "state_encoder": grads(self.state_encoder), "lstm": grads(self.lstm),
                "decoder": grads(self.decoder)}

    def training_loss(self, layers: torch.Tensor | None, states: torch.Tensor, target: torch.Tensor,
                      alpha: float = 1.0, beta: float = 1.0) -> torch.Tensor:
        """J of the prediction; with several modes, J of the best mode plus its classification (modes.py)."""
        if self.cfg.modes == 1:
            return loss_fn(self(layers, states), target, alpha, beta)
        trajs, logits = self.forward_modes(layers, states)
        return multimodal_loss(trajs, logits, target, alpha, beta)

    def map_code(self, layers: torch.Tensor, t: int) -> torch.Tensor | None:
        return None

    def inputs(self, layers: torch.Tensor | None, states: torch.Tensor, keep: torch.Tensor | None = None):
        """(layers, states, agent-frame raw states or None, psi or None) as the network sees them.

        The layers are only the steps that the encoder reads (the current one for maps_of="last") of the
        samples in `keep` (all without it), so that no chunk is turned heading-up only to be thrown away."""
        if layers is not None and self.reads_layers:
            layers = layers if self.cfg.maps_of == "all" else layers[:, -1:]
            layers = layers if keep is None else layers[keep]
        if self.cfg.frame != "agent":
            return layers, states, None, None
        feats, psi = agent_states(states * self.state_std + self.state_mean)
        if layers is not None and self.reads_layers:
            layers = heading_up(layers, psi if keep is None else psi[keep], self.chunk_centre)
        return layers, (feats - self.frame_mean) / self.frame_std, feats, psi

    def map_kept(self, b: int, device) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Map dropout's draw for a training batch of b: (the samples whose map code is kept, the samples the
        encoder runs on), or None when every sample keeps its map.

        A dropped sample's code would be zeroed, so the encoder skips it: its only effect was on the batch
        statistics of z, which the kept samples give alone (with dropout 0.5 this halves the encoder's work,
        forward and backward). When none is kept the encoder still runs on the first sample, zeroed, so
        that every parameter stays in the graph (DDP's reducer expects each one's gradient)."""
        if not (self.reads_layers and self.training and self.cfg.map_dropout > 0):
            return None
        keep = torch.rand(b, device=device) >= self.cfg.map_dropout
        run = keep.clone()
        if not run.any():
            run[0] = True
        return keep, run

    def forward_modes(self, layers: torch.Tensor | None, states: torch.Tensor):
        """(trajectories [B, K, tau, 2], mode logits [B, K], or None when K = 1)."""
        b, k, f = states.shape[0], self.cfg.modes, self.cfg.future_steps
        kept = self.map_kept(b, states.device)
        layers, x_states, feats, psi = self.inputs(layers, states, None if kept is None else kept[1])
        x = self.state_encoder(x_states)
        z = self.map_code(layers, states.shape[1])
        if z is not None:
            if kept is not None:  # the encoded samples' codes in place, the dropped ones' zero
                keep, run = kept
                z = z.new_zeros(b, *z.shape[1:]).index_put((run,), z * keep[run, None, None].to(z.dtype))
            x = torch.cat([z, x], dim=-1)
        h, _ = self.lstm(x)
        raw = self.decoder(h[:, -1])
        out = self.cfg.output_scale * raw[:, :k * 2 * f].reshape(b, k, f, 2)
        if self.cfg.prior == "cv":
            # [B, 2] m/s: in the agent frame when the outputs are, else in global axes
            v = feats[:, -1, :2] if feats is not None else states[:, -1, :2] * self.state_std[:2] + self.state_mean[:2]
            out = out + v[:, None, None, :] * self.steps_s[None, None, :, None]
        if psi is not None:
            out = rotate_xy(out, psi[:, None, None])  # back to global axes
        return out, (raw[:, k * 2 * f:] if k > 1 else None)

    def forward(self, layers: torch.Tensor | None, states: torch.Tensor) -> torch.Tensor:
        """layers [B, T, L, 64, 64] in [0, 1] (ignored here), standardised states [B, T, 5] -> [B, tau, 2]
        (with several modes, the most likely one)."""
        trajs, logits = self.forward_modes(layers, states)
        if logits is None:
            return trajs[:, 0]
        return trajs[torch.arange(trajs.shape[0]), logits.argmax(1)]


class MapPredictor(StatesPredictor):
    """A map encoder's z_t concatenated with the state features, into the LSTM (subclasses pick the encoder)."""

    reads_layers = True

    def __init__(self, cfg: ModelConfig, encoder: nn.Module):
        super().__init__(cfg, map_features=cfg.hidden)
        self.encoder = encoder
        self.z_norm = (nn.BatchNorm1d(cfg.hidden, affine=False, eps=max(1e-5, cfg.z_floor ** 2))
                       if cfg.z_norm == "batch" else nn.Identity())

    def map_code(self, layers: torch.Tensor, t: int) -> torch.Tensor:
        """z [B, T, 128]: every step's chunk (Encoder_rho) or the current one repeated (Encoder_1)."""
        b = layers.shape[0]
        if self.cfg.maps_of == "all":
            return self._normalise(self.encoder(layers.reshape(b * t, *layers.shape[2:]))).reshape(b, t, -1)
        return self._normalise(self.encoder(layers[:, -1])).unsqueeze(1).expand(b, t, -1)

    def _normalise(self, z: torch.Tensor) -> torch.Tensor:
        norm = self.z_norm
        if isinstance(norm, nn.BatchNorm1d) and self.training and z.shape[0] == 1:  # no batch statistics
            return nn.functional.batch_norm(z, norm.running_mean, norm.running_var, training=False, eps=norm.eps)
        return norm(z)

    def current_maps(self, layers: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """The chunk every variant encodes, as the encoder sees it: the current step's [B, L, 64, 64]."""
        return self.inputs(layers, states)[0][:, -1]

    def backbone(self) -> nn.Module:
        """The part Table I counts as the backbone."""
        return self.encoder

    def map_encoder(self) -> nn.Module:
        return self.encoder

    def encode_parts(self, maps: torch.Tensor) -> tuple[dict, torch.Tensor]:
        """(figures of the encoder's inside for the health probe, z) of the maps [B, L, 64, 64]."""
        return {}, self.encoder(maps)


class CapsulePredictor(MapPredictor):
    """The paper's model: z_t from the capsule encoder."""

    def __init__(self, cfg: ModelConfig = ModelConfig()):
        super().__init__(cfg, CapsuleEncoder(cfg))

    def encode_parts(self, maps: torch.Tensor) -> tuple[dict, torch.Tensor]:
        prim, layer_caps, z = self.encoder.parts(maps)  # capsules: their lengths too
        return {"primary_len": float(prim.norm(dim=-1).mean()),
                "layer_caps_len": [round(float(x), 6) for x in layer_caps.norm(dim=-1).mean(0)]}, z


class ResNetPredictor(MapPredictor):
    """Table I's ResNet-50_1 / ResNet-50_rho: z_t from ResNet-50 on the 5 layers, then Linear(2048 -> 128)."""

    def __init__(self, cfg: ModelConfig = ModelConfig(name="resnet50")):
        from capsprep.train.models.resnet import ResNetEncoder

        super().__init__(cfg, ResNetEncoder(cfg.layers, cfg.hidden))

    def backbone(self) -> nn.Module:
        return self.encoder.backbone
