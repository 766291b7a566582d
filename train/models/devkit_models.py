"""Table II's MTP and CoverNet: the devkit's classes and losses as they are, behind our model interface.

`nuscenes.prediction.models.mtp.MTP` and `covernet.CoverNet` on `ResNetBackbone('resnet50')`, fed by
the devkit's own input (the raster store: `capsprep input-representation`) and trained with `MTPLoss` and
`ConstantLatticeLoss`. They predict in the devkit's agent frame (+y ahead, +x right); here their
inputs arrive as the raster store's rows and their outputs leave as global-axes offsets like every
other model's, so that the loop, metrics, submissions and tables treat all models alike:
- images [B, 3, H, W] in [0, 1] (the stored uint8 / 255);
- states [B, 4] = the devkit's agent state vector (velocity, acceleration, heading change rate;
  NaN, where the devkit has no history, as 0) and the current yaw, which turns the agent frame
  back to global axes.
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import nn

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store.readers import load_set
from capsprep.train.models.frame import rotate_xy
from capsprep.train.models.protocol import Predictor

# MTPLoss takes float() of a tensor that requires grad (the devkit's code, as it is): PyTorch warns on every batch.
warnings.filterwarnings("ignore", message="Converting a tensor with requires_grad=True to a scalar")

# The head is sized by a forward pass at `input_shape`; ResNet-50 pools globally, so any size gives its
# 2048 features, and a small one keeps construction cheap.
_SIZING_SHAPE = (3, 64, 64)


def to_agent(offsets: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Global-axes offsets [B, ..., 2] -> the devkit's agent frame (`convert_global_coords_to_local`)."""
    return rotate_xy(offsets, (math.pi / 2 - yaw).reshape(-1, *[1] * (offsets.ndim - 2)))


def to_global(local: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Agent-frame trajectories [B, ..., 2] -> global-axes offsets (the inverse of to_agent)."""
    return rotate_xy(local, (yaw - math.pi / 2).reshape(-1, *[1] * (local.ndim - 2)))


class DevkitPredictor(Predictor):
    """Common shell: the devkit network in `self.net`, agent frame inside, global axes outside. The devkit is
    imported when a model is built, so the registry reads these classes' protocol without loading it."""

    store = "raster"  # the devkit's RGB raster, not our layers

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg

    @staticmethod
    def _split(states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.nan_to_num(states[:, :3]), states[:, 3]

    def backbone(self) -> nn.Module:
        return self.net.backbone

    def map_encoder(self) -> None:  # the devkit's network reads its raster whole: no encoder of our layers
        return None

    def grad_blocks(self) -> dict[str, list]:
        ids = {id(p) for p in self.net.backbone.parameters()}
        return {"backbone": [p.grad for p in self.net.backbone.parameters()],
                "head": [p.grad for p in self.net.parameters() if id(p) not in ids]}

    def set_standardisation(self, *args, **kwargs) -> None:
        """The devkit feeds its state vector raw: nothing to set."""

    def prepare(self) -> None:
        """Nothing to build before training (CoverNet: its trajectory set)."""

    def forward(self, images: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """The most likely trajectory, global-axes offsets [B, tau, 2]."""
        trajs, logits = self.forward_modes(images, states)
        return trajs[torch.arange(trajs.shape[0]), logits.argmax(1)]


class MTPPredictor(DevkitPredictor):
    """MTP (Cui et al., 2019) with `cfg.modes` modes, trained by the devkit's MTPLoss."""

    def __init__(self, cfg):
        from nuscenes.prediction.models.backbone import ResNetBackbone
        from nuscenes.prediction.models.mtp import MTP, MTPLoss

        super().__init__(cfg)
        self.net = MTP(ResNetBackbone("resnet50"), cfg.modes, seconds=cfg.future_steps / cfg.hz,
                       frequency_in_hz=cfg.hz, input_shape=_SIZING_SHAPE)
        self.loss_fn = MTPLoss(cfg.modes)

    def forward_modes(self, images: torch.Tensor, states: torch.Tensor):
        asv, yaw = self._split(states)
        out = self.net(images, asv)
        k = self.cfg.modes
        trajs = out[:, :-k].reshape(out.shape[0], k, self.cfg.future_steps, 2)
        # MTP returns logits in training and softmax probabilities in eval: hand back logits either way
        logits = out[:, -k:] if self.training else out[:, -k:].clamp_min(1e-12).log()
        return to_global(trajs, yaw), logits

    def training_loss(self, images: torch.Tensor, states: torch.Tensor, target: torch.Tensor, alpha: float = 1.0,
                      beta: float = 1.0) -> torch.Tensor:
        """The devkit's MTPLoss (the paper's J weights do not apply)."""
        asv, yaw = self._split(states)
        return self.loss_fn(self.net(images, asv), to_agent(target, yaw)[:, None])


class CoverNetPredictor(DevkitPredictor):
    """CoverNet (Phan-Minh et al., 2020) over a fixed trajectory set (`cfg.modes` members), trained by the
    devkit's ConstantLatticeLoss. The set is a buffer, so a checkpoint carries it."""

    def __init__(self, cfg):
        from nuscenes.prediction.models.backbone import ResNetBackbone
        from nuscenes.prediction.models.covernet import CoverNet

        super().__init__(cfg)
        self.net = CoverNet(ResNetBackbone("resnet50"), cfg.modes, input_shape=_SIZING_SHAPE)
        self.register_buffer("lattice", torch.zeros(cfg.modes, cfg.future_steps, 2))

    uses_trajectory_set = True

    def prepare(self) -> None:
        """The trajectory set from the file the config names, checked to be the size the config says."""
        members = load_set(self.cfg.trajectory_set, self.cfg.future_steps)
        if len(members) != self.cfg.modes:
            raise CapsprepError(f"{self.cfg.trajectory_set} now holds {len(members)} trajectories, the run's config "
                                f"{self.cfg.modes}: it was rebuilt since; start a new --run-dir")
        self.set_trajectory_set(members)

    def set_trajectory_set(self, members) -> None:
        members = torch.as_tensor(members, dtype=torch.float32)
        if members.shape != self.lattice.shape:
            raise ValueError(f"the trajectory set has shape {list(members.shape)}, "
                             f"the model {list(self.lattice.shape)}")
        self.lattice.copy_(members)

    def forward_modes(self, images: torch.Tensor, states: torch.Tensor):
        asv, yaw = self._split(states)
        logits = self.net(images, asv)
        trajs = self.lattice.unsqueeze(0).expand(logits.shape[0], -1, -1, -1)
        return to_global(trajs, yaw), logits

    def training_loss(self, images: torch.Tensor, states: torch.Tensor, target: torch.Tensor, alpha: float = 1.0,
                      beta: float = 1.0) -> torch.Tensor:
        """The devkit's ConstantLatticeLoss."""
        from nuscenes.prediction.models.covernet import ConstantLatticeLoss

        asv, yaw = self._split(states)
        return ConstantLatticeLoss(self.lattice)(self.net(images, asv), to_agent(target, yaw)[:, None])
