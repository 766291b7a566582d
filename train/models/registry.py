"""The registry: every model by name, and what each declares (the store it reads, whether it reads our
layers, starts at constant velocity, or classifies over a trajectory set). Nothing outside this module
asks a model's name or probes its attributes."""

from __future__ import annotations

from torch import nn

from capsprep.train.config import MODEL_NAMES, ModelConfig
from capsprep.train.models.devkit_models import CoverNetPredictor, MTPPredictor
from capsprep.train.models.predictors import CapsulePredictor, ResNetPredictor, StatesPredictor
from capsprep.train.models.protocol import Predictor

# Table II's MTP and CoverNet are the devkit's own (devkit_models.py), on the devkit's raster; every class answers
# the protocol (protocol.py) as class attributes, read here before a model is built.
MODELS: dict[str, type[Predictor]] = {"capsule": CapsulePredictor, "resnet50": ResNetPredictor,
                                      "states": StatesPredictor, "mtp": MTPPredictor, "covernet": CoverNetPredictor}
assert tuple(MODELS) == MODEL_NAMES


def store_of(cfg: ModelConfig) -> str:
    """Which store the model reads: "render" or "raster"."""
    return MODELS[cfg.name].store


def reads_images(cfg: ModelConfig) -> bool:
    """Whether the model reads its store's pixels (our layers, or the devkit's images): a stream for one that
    reads none (states only) reads no pixels."""
    cls = MODELS[cfg.name]
    return cls.reads_layers or cls.store == "raster"


def starts_at_constant_velocity(cfg: ModelConfig) -> bool:
    """A zero decoder on the cv prior: the untrained model predicts constant velocity exactly."""
    return MODELS[cfg.name].can_start_at_cv and cfg.prior == "cv" and cfg.decoder_init == "zero"


def uses_trajectory_set(cfg: ModelConfig) -> bool:
    return MODELS[cfg.name].uses_trajectory_set


def get_model(cfg: ModelConfig) -> nn.Module:
    return MODELS[cfg.name](cfg)


def parameter_counts(model: nn.Module) -> dict[str, int]:
    def n(m: nn.Module) -> int:
        return sum(p.numel() for p in m.parameters())

    enc, body = model.map_encoder(), model.backbone()
    backbone = n(body) if body is not None else 0
    return {"backbone": backbone, "encoder": n(enc) if enc is not None else backbone, "total": n(model)}


def check_layers(model, data, cfg: ModelConfig):
    """`data` read as the layers the model was built for (its input channels), by name and in order: a store
    that holds them (among others, or in another order) feeds each channel its own layer; one without them is
    refused in one line. Returns the SplitData to read."""
    from capsprep.train.data.stream import with_layers

    return with_layers(data, cfg.layer_names) if model.reads_layers else data
