"""What every model answers: the trainer, the evaluation and the registry ask these, never a model's name.

Our models (predictors.py) and the devkit's MTP and CoverNet (devkit_models.py) subclass `Predictor`; the
registry reads the class attributes before a model is built (a devkit model imports the devkit only when
built), and a test builds every registered model and checks it against them.
"""

from __future__ import annotations

from abc import ABCMeta, abstractmethod
from typing import ClassVar

import torch
from torch import nn


class Predictor(nn.Module, metaclass=ABCMeta):
    """(inputs, states) -> future offsets [B, tau, 2] in global axes; the inputs are the model's store's rows:
    our layers [B, T, L, 64, 64] (store "render") or the devkit's images [B, 3, H, W] (store "raster")."""

    reads_layers: ClassVar[bool] = False  # a map model: reads our layers (and has a map encoder)
    store: ClassVar[str] = "render"  # the store the model reads: render (our layers) or raster (the devkit's)
    can_start_at_cv: ClassVar[bool] = False  # with the cv prior and a zero decoder it starts as constant velocity
    uses_trajectory_set: ClassVar[bool] = False  # CoverNet: a fixed set built from the training data (`prepare`)

    @abstractmethod
    def forward(self, inputs: torch.Tensor | None, states: torch.Tensor) -> torch.Tensor:
        """The most likely trajectory, [B, tau, 2]."""

    @abstractmethod
    def forward_modes(self, inputs: torch.Tensor | None, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(trajectories [B, K, tau, 2], their logits [B, K])."""

    @abstractmethod
    def training_loss(self, inputs: torch.Tensor | None, states: torch.Tensor, target: torch.Tensor,
                      alpha: float = 1.0, beta: float = 1.0) -> torch.Tensor: ...

    @abstractmethod
    def set_standardisation(self, mean, std, raw_states=None, centre=None) -> None:
        """The statistics the states arrive standardised with (and what a model derives from them)."""

    def prepare(self) -> None:  # noqa: B027 (most models build nothing)
        """Whatever the model builds from files before training (CoverNet: its trajectory set)."""

    @abstractmethod
    def backbone(self) -> nn.Module | None:
        """The part Table I counts as the backbone (None without one)."""

    @abstractmethod
    def map_encoder(self) -> nn.Module | None:
        """The encoder of our layers (its own learning rate, its own parameter count), or None."""

    @abstractmethod
    def grad_blocks(self) -> dict[str, list]:
        """Each block's gradients, by name: the health probe checks that every one is reached."""
