"""Table I's other backbone: torchvision's ResNet-50 (no pretrained weights) on the same 5 layers.

[ours] The 5 layers are ResNet's 5 input channels (conv1 takes 5 instead of 3), its fc is dropped
and the 2048-d pooled output goes through one Linear to the 128-d map code, as the paper says.
The global average pool makes the code independent of the chunk size (64x64 ends at 2x2).
"""

from __future__ import annotations

import torch
from torch import nn

from capsprep.pipeline.errors import CapsprepError

TORCHVISION_HINT = "pip install torch==2.14.1 torchvision==0.29.1 (the pair the project pins; `make install`)"


def resnet50_trunk(in_channels: int) -> nn.Module:
    """torchvision's resnet50(weights=None) with a `in_channels`-channel conv1 and no fc ([B, C, H, W] -> [B, 2048])."""
    try:
        from torchvision.models import resnet50
    except (ImportError, RuntimeError) as e:  # RuntimeError: a torchvision built for another torch
        raise CapsprepError(f"--model resnet50 needs torchvision, which does not load here ({e}): "
                            f"{TORCHVISION_HINT}") from None
    net = resnet50(weights=None)
    old = net.conv1
    net.conv1 = nn.Conv2d(in_channels, old.out_channels, old.kernel_size, old.stride, old.padding, bias=False)
    nn.init.kaiming_normal_(net.conv1.weight, mode="fan_out", nonlinearity="relu")  # torchvision's own init
    net.fc = nn.Identity()
    return net


class ResNetEncoder(nn.Module):
    """One step's L layer images [B, L, 64, 64] -> z_t [B, 128]: ResNet-50 trunk, then Linear(2048 -> 128)."""

    def __init__(self, layers: int = 5, hidden: int = 128):
        super().__init__()
        self.backbone = resnet50_trunk(layers)
        self.project = nn.Linear(2048, hidden)

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        return self.project(self.backbone(maps))

    def grad_blocks(self) -> dict[str, list]:
        """Gradients per block, in the order data flows (for the health figures)."""
        b = self.backbone
        out = {"resnet.stem": [p.grad for m in (b.conv1, b.bn1) for p in m.parameters()]}
        for name in ("layer1", "layer2", "layer3", "layer4"):
            out[f"resnet.{name}"] = [p.grad for p in getattr(b, name).parameters()]
        out["project"] = [p.grad for p in self.project.parameters()]
        return out
