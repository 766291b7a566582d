"""Configuration of the trainer, one typed dataclass each, the paper's values as defaults: the model
(ModelConfig, every model's options checked in one place), the run (TrainConfig), and the budget
profiles (paper, quick, cpu)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from capsprep.pipeline.config import MAX_CROPS, MAX_ROWS, MAX_SEED, MAX_WORKERS, PAPER_WINDOW, SPLITS
from capsprep.pipeline.layers import PAPER as PAPER_LAYERS
from capsprep.pipeline.options import doc

# The routings of models/capsules.py (their maths lives there): configs are checked against them here.
ROUTINGS = ("scaled", "outputs", "maxmin", "inputs")
# The models of the registry (models/registry.py): configs are checked against it before the classes exist.
MODEL_NAMES = ("capsule", "resnet50", "states", "mtp", "covernet")
# Bounds of the run's numbers (options.finite_float / click.IntRange refuse beyond them in one line)
MAX_EPOCHS = 100_000
MAX_BATCH = 65_536
MAX_SAMPLES = MAX_ROWS  # the store schemas' limit on N
# The arithmetic a training step may run in (train/engine/device.py: autocast, fp16's gradient scaler).
PRECISIONS = ("32", "bf16", "fp16")


@dataclass(frozen=True)
class ModelConfig:
    name: str = field(default="capsule", metadata=doc(
        "capsule: the paper's network; resnet50: Table I's ResNet-50 map encoder; states: the same without a map "
        "encoder; mtp, covernet: the devkit's (Table II), on the devkit's raster (`capsprep input-representation`).",
        flag="--model", choices=MODEL_NAMES))
    # the store's layers (its attrs.layer_names, set from the training store by fit): the map encoder's input
    # channels; the paper's five (its network) until a store or the profile's TrainConfig.layers says otherwise
    layer_names: tuple[str, ...] = PAPER_LAYERS
    future_steps: int = 12  # tau: 6 s at 2 Hz
    maps_of: str = field(default="all", metadata=doc(
        "all: Capsule-Encoder_rho (every observed step); last: Capsule-Encoder_1.", choices=("all", "last")))
    routing: str = field(default="scaled", metadata=doc(  # models/capsules.py
        "Routing couplings: scaled (ours: I x softmax over inputs), outputs (Sabour), maxmin (Zhao et al.), inputs "
        "(plain softmax over inputs: kills the map path, for the ablation only).", choices=ROUTINGS))
    iterations: int = 3
    hidden: int = 128
    # [ours] "batch": standardise z over the batch (BatchNorm without affine parameters: no
    # parameters, so the counts stay exact). The squash keeps |z| < 1 and a sum over 400 agreeing
    # capsules makes z mostly a common mode: the part that differs between maps is ~1 % of z, far
    # below the O(1) state features entering the same LSTM. "none" is the paper's network.
    z_norm: str = field(default="none", metadata=doc(
        "[ours] batch: standardise the map code z over the batch (no parameters); none: the paper's.",
        choices=("none", "batch")))
    # [ours] with z_norm batch, the smallest per-feature batch std z is divided by (BatchNorm's eps = floor²;
    # 0: its default eps 1e-5, a floor of 0.0032). A code that hardly varies over the batch (per-feature std
    # ~1e-3 on the drone recordings) is otherwise blown up to unit scale, and whatever the encoder's last step
    # changed in it reaches the LSTM at full strength.
    z_floor: float = field(default=0.0, metadata=doc(
        "[ours] With --z-norm batch: the smallest per-feature std over the batch the map code is divided by "
        "(0: BatchNorm's eps, 0.0032).", min=0, max=10))
    # [ours] the decoder's outputs are read in units of `output_scale` metres. Futures reach tens
    # of metres while a fresh Linear outputs ~1, and Adam moves weights by ~lr per step, so unit
    # outputs would take thousands of steps just to reach the right scale. A constant, not a parameter.
    output_scale: float = 10.0
    # [ours] "cv": the decoder predicts a correction to constant-velocity extrapolation of the last
    # observed velocity (de-standardised with the training statistics, held as buffers, not
    # parameters). The first seconds are then nearly free, and whatever the map code adds to the
    # LSTM cannot blur them. "none" is the paper's decoder.
    prior: str = field(default="none", metadata=doc(
        "[ours] cv: predict a correction to constant-velocity extrapolation; none: the paper's decoder.",
        choices=("none", "cv")))
    hz: float = 2.0  # future sampling rate (for the prior's time steps)
    # [ours] "agent": the model turns its inputs into the agent's frame (heading-up chunks, states
    # rotated by the current yaw) and its outputs back to global axes (models/frame.py). "global": the paper's.
    frame: str = field(default="global", metadata=doc(
        "[ours] agent: heading-up chunks and agent-frame states inside the model, outputs turned back to global "
        "axes; global: the paper's.", choices=("global", "agent")))
    # [ours] K > 1: the decoder emits K trajectories and K mode logits, trained as the devkit's MTPLoss
    # trains them (models/modes.py); the prediction used for ADE/FDE is the most likely mode. 1: the paper's.
    modes: int = field(default=1, metadata=doc(
        "[ours] K trajectories with probabilities, trained as the devkit's MTPLoss trains them (1: the paper's "
        "single trajectory).", min=1, max=25))
    # [ours] "zero": the decoder starts at zero, so with the cv prior an untrained model *is* constant
    # velocity and moves away from it only where the data says; "default": PyTorch's (the paper's).
    decoder_init: str = field(default="default", metadata=doc(
        "[ours] zero: the decoder starts at zero (with --prior cv the untrained model is constant velocity); "
        "default: PyTorch's.", choices=("default", "zero")))
    # [ours] in training, this share of the samples gets a zero map code (after z-norm: the batch's mean
    # code), so the network learns to predict with and without the map and cannot lean on memorised
    # streets when samples are few. Off at evaluation. 0: the paper's.
    map_dropout: float = field(default=0.0, metadata=doc(
        "[ours] share of training samples whose map code is zeroed (the batch's mean code): the network must also "
        "predict without the map, so few samples cannot make it lean on memorised streets (0: the paper's).",
        min=0, max=1, max_open=True))
    # Table II's CoverNet (name "covernet"): the fixed trajectory set it classifies over (its file, and the
    # epsilon it was built at; modes = its size). Unused by the other models.
    trajectory_set: str = ""
    epsilon: float = field(default=0.0, metadata=doc(
        "covernet: the trajectory set built at this epsilon (m) by `capsprep trajectory-sets` "
        "(OUT/trajectory_sets/epsilon_E.pkl).", min=0, min_open=True, max=1000))

    @property
    def layers(self) -> int:
        return len(self.layer_names)

    def __post_init__(self):
        """Every model's options, checked once, here (a model only reads its own)."""
        object.__setattr__(self, "layer_names", tuple(self.layer_names))
        for f in dataclasses.fields(self):  # the choices the command line offers, checked here for every caller
            what, value, allowed = f.name, getattr(self, f.name), f.metadata.get("choices")
            if allowed and value not in allowed:
                kind = "model" if what == "name" else what
                raise ValueError(f"{kind} must be one of {', '.join(allowed)}; got {value!r}")
        if self.modes < 1:
            raise ValueError(f"modes must be >= 1, got {self.modes}")
        if not 0 <= self.map_dropout < 1:
            raise ValueError(f"map_dropout must be in [0, 1), got {self.map_dropout!r}")


@dataclass(frozen=True)
class TrainConfig:
    """Defaults: the paper's profile (Adam 5e-4, x0.1 at epochs 5 and 20, 70 epochs, MAE + MSE)."""

    profile: str = "paper"
    epochs: int = field(default=70, metadata=doc("Epochs (default: the profile's).", min=1, max=MAX_EPOCHS))
    lr: float = field(default=5e-4, metadata=doc("Learning rate (default: the profile's).",
        min=0, min_open=True, max=10))
    encoder_lr_scale: float = field(default=1.0, metadata=doc(
        "[ours] The map encoder's learning rate relative to the rest (default 1).", min=0, min_open=True, max=1000))
    milestones: tuple[int, ...] = field(default=(5, 20), metadata=doc(
        "Epochs at which the lr is multiplied by 0.1, e.g. 16,24 (default: the profile's)."))
    gamma: float = 0.1
    # [ours] a linear warm-up over the first optimiser steps: the lr rises from lr/N to lr, then the schedule
    # above takes over (the jumps of the first epochs at lr 1e-3, real-data-history.md)
    warmup_steps: int = field(default=0, metadata=doc(
        "[ours] Optimiser steps over which the lr rises linearly to --lr at the start (0: none).", min=0,
        max=1_000_000))
    # [ours] early stopping: the run ends once this many epochs in a row have not bettered the selection ADE@6s
    # (best.pt is what it would have been at that epoch); a candidate against small data's memorising
    patience: int = field(default=0, metadata=doc(
        "[ours] Stop after this many epochs in a row without a better selection ADE@6s (0: every epoch).", min=0,
        max=MAX_EPOCHS))
    # [ours] decoupled weight decay (AdamW): a candidate against small data's memorising (real-data.md)
    weight_decay: float = field(default=0.0, metadata=doc(
        "[ours] AdamW's decoupled weight decay (0: Adam, the paper's).", min=0, max=1))
    batch_size: int = field(default=64, metadata=doc("Batch size (default: the profile's).",
        min=1, max=MAX_BATCH))  # not in the paper
    # the map encoder's input channels, chosen by name from the training store's layers (which a store may hold
    # more of): the same model whatever else was rendered
    layers: tuple[str, ...] = field(default=(), metadata=doc(
        "The store's layers the map encoder reads, by name and in this order, e.g. "
        "road_segment,drivable_area,lane,walkway,agent (default: the profile's: the paper's five for paper and cpu, "
        "every layer of the training store for quick)."))
    # the render window (λ, m) the profile stands for; fit says so when the store's is another (None: any)
    window_extent_m: float | None = None
    alpha: float = 1.0
    beta: float = 1.0
    seed: int = field(default=0, metadata=doc("Seed of the weights, the shuffles and the subsets.",
        min=0, max=MAX_SEED))
    # None: the version's roles (train / train_val for trainval; mini_train / "holdout" for mini)
    train_split: str | None = field(default=None, metadata=doc(
        "Split to train on (default: the version's: train for trainval, mini_train for mini).", choices=SPLITS))
    val_split: str | None = field(default=None, metadata=doc(
        "Split that selects the checkpoint (default: train_val for trainval; 'holdout' = whole scenes held out of "
        "the training split, the default for mini).", choices=(*SPLITS, "holdout")))
    holdout_frac: float = 0.2
    # None: the device's (train/engine/device.py: none on the CPU, a few on a GPU), resolved by fit and recorded
    workers: int | None = field(default=None, metadata=doc(
        "DataLoader workers (default: none on the CPU, 4 on a GPU; never more than the split has shards).",
        min=0, max=MAX_WORKERS))
    buffer: int = 512
    max_train_samples: int | None = field(default=None, metadata=doc("A seeded subset of the training split.",
        min=1, max=MAX_SAMPLES))
    # A seeded subset of the validation split (None: all of it), so that a short run's validation is as
    # small as its training. Selection only: the test split is always scored whole.
    max_val_samples: int | None = field(default=None, metadata=doc(
        "A seeded subset of the validation split (default: all of it); the test split is scored whole.",
            min=1, max=MAX_SAMPLES))
    train_fraction: float = field(default=1.0, metadata=doc(
        "[ours] Train on a seeded random share of the training rows (the low-data table).", min=0, max=1,
        min_open=True))
    # [ours] train (and select the checkpoint) only on the scenes of these maps; () = every map.
    # The cross-map table trains on one map and tests on the other.
    train_maps: tuple[str, ...] = ()
    include_flagged: bool = False
    augment: bool = field(default=False, metadata=doc(
        "[ours] Random rotations by k x 90 deg and mirrors of each training sample (default: the profile's)."))
    augment_group: str = field(default="d4", metadata=doc(
        "[ours] With augmentation: d4 (rotations and mirrors) or rotations (no mirrors: one side of the road, as "
        "where the data was recorded).", choices=("d4", "rotations")))
    # Stop after the first epoch when the map code is dead (no spread over a batch, or zeroing the
    # map leaves the prediction where it was): training on would only fit a states-only LSTM.
    check_map_path: bool = True
    # [ours] start from another run's weights (train/engine/init_from.py); "" starts from nothing
    init_from: str = field(default="", metadata=doc(
        "[ours] Start from another run's weights: its run dir (its best.pt) or a checkpoint file."))
    init_parts: str = field(default="all", metadata=doc(
        "[ours] With --init-from: all (the whole model) or encoder (the map encoder only; the rest at its init).",
        choices=("all", "encoder")))
    keep_standardisation: bool = field(default=False, metadata=doc(
        "[ours] With --init-from: standardise the states with the source's statistics (default: refitted on this "
        "training split)."))
    # [ours] other stores' splits trained on with the run's own (train/data/mixture.py); validation stays on
    # the run's val split
    also_train: tuple[str, ...] = field(default=(), metadata=doc(
        "[ours] Other stores' splits to train on too, OUT:SPLIT[@WEIGHT],... (a weight w gives round(w x n) of a "
        "store's n samples an epoch; default 1: each once). Validation and the statistics stay the run's own."))
    model: ModelConfig = field(default_factory=ModelConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def recipe(self) -> dict:
        """What the run learns from and how: every field but how its data is read (the DataLoader workers, which
        follow the device), so that a run resumes, or a table row is reused, on another machine."""
        d = self.to_dict()
        d.pop("workers")
        d.pop("window_extent_m")  # what a note compares, not how the run learns
        return d


@dataclass(frozen=True)
class RuntimeConfig:
    """Where and how a command runs its model (`--device`, `--precision`). Not part of a run's recipe: a run
    resumes on another device or precision. Recorded beside it: config.json's "runtime", results.json's "device"."""

    device: str = field(default="auto", metadata=doc(
        "auto: the GPU when there is one (under torchrun each process's LOCAL_RANK's), else the CPU; or cpu, cuda, "
        "cuda:N."))
    precision: str = field(default="32", metadata=doc(
        "Training arithmetic: 32, bf16 (autocast) or fp16 (autocast with a gradient scaler; a GPU's alone).",
        choices=PRECISIONS))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class TablesConfig:
    """`capstrain tables`: every row of Table I and ours under one budget profile."""

    profile: str = field(default="cpu", metadata=doc(
        "The budget every row trains under: cpu (4 epochs; all 36 rows in ~2.7 h on 2 cores), paper (70 epochs, "
        "for a GPU).", choices=("cpu", "quick", "paper")))
    epochs: int | None = field(default=None, metadata=doc("Override the profile's epochs.", min=1, max=MAX_EPOCHS))
    max_train_samples: int | None = field(default=None, metadata=doc("A seeded subset of each row's training "
                                                                     "split.", min=1, max=MAX_SAMPLES))
    max_val_samples: int | None = field(default=None, metadata=doc(
        "A seeded subset of each row's selection split (the test split is scored whole).", min=1, max=MAX_SAMPLES))
    rows: tuple[str, ...] = field(default=(), metadata=doc("Only these rows (default: all; see the README)."))
    seed: int = field(default=0, metadata=doc("Seed of every row's run.", min=0, max=MAX_SEED))
    low_data_fraction: float = 0.25
    split: str | None = field(default=None, metadata=doc("Test split (default: the version's).", choices=SPLITS))


PROFILES = {
    # the paper's five of the store's layers, at the paper's window (`make tables` renders that store)
    "paper": TrainConfig(layers=PAPER_LAYERS, window_extent_m=PAPER_WINDOW["extent_m"]),
    # CPU demo (the embedded dataset: 48 min on one shared core, less alone): Capsule_1 (the map of the current step)
    # trains ~8x faster than Capsule_rho; lr 1e-3 beat 5e-4 at every horizon in 10 epochs, and 14
    # epochs beat 10. The [ours] options were chosen on real recordings (docs/real-data.md: drone
    # recordings of 4 intersections and roundabouts, val ADE/FDE@6s, 4 epochs, seed 0):
    # - the agent's frame and a zero decoder on the constant-velocity prior (the untrained model is
    #   constant velocity, and best.pt's first candidate): 2.54 / 6.19 -> 2.45 / 6.13, ADE@1s 0.29 -> 0.12;
    # - no augmentation: D4 cost 2.45 -> 2.52 in the agent frame and 2.54 -> 2.88 in the global one
    #   (rotations alone 2.65): real streets are not symmetric, and a mirror is the other side of the road;
    # - z standardised over the batch: the paper's z loses the map's spread (docs/decisions.md);
    # - map dropout 0.5 (half the training samples see no map code): with 10 % / 25 % of the training
    #   samples 3.18 -> 3.00 / 2.88 -> 2.72 (the map model memorised its few streets), at the full
    #   budget 2.32 / 5.87 -> 2.31 / 5.90 (14 epochs): the same within a seed's noise;
    # - every layer of the store (by default the paper's five and the dividers) with the map code's std floored
    #   at 0.01: 2.30 / 5.91 -> 2.26 / 5.78 at the full budget (two seeds, each ahead; either alone is within
    #   its seed spread), and nothing lost on the embedded data (docs/real-data.md).
    "quick": TrainConfig(profile="quick", epochs=14, lr=1e-3, milestones=(8, 12), batch_size=32, augment=False,
                         model=ModelConfig(maps_of="last", z_norm="batch", prior="cv", frame="agent",
                                           decoder_init="zero", map_dropout=0.5, z_floor=0.01)),
    # `capstrain tables` on 2 cores: the quick profile's optimiser and its earlier [ours] options (D4
    # augmentation; each row sets its frame and decoder init), under which the tables were measured, the same
    # few epochs for every row, so that ResNet-50_rho (~10 samples/s, 18 min) fits with the other rows:
    # 36 rows in ~2.7 h (Table II's ResNet-50 rows ~9 min each). The rows set the model; a GPU takes `--profile paper`.
    "cpu": TrainConfig(profile="cpu", epochs=4, lr=1e-3, milestones=(3,), batch_size=32, augment=True,
                       layers=PAPER_LAYERS, window_extent_m=PAPER_WINDOW["extent_m"],
                       model=ModelConfig(maps_of="last", z_norm="batch", prior="cv")),
}


def window_note(cfg: TrainConfig, attrs: dict) -> str | None:
    """One line when the store's window is not the one the profile stands for (the paper's, for paper and cpu)."""
    have = attrs.get("extent_m")
    if cfg.window_extent_m is None or have is None or float(have) == cfg.window_extent_m:
        return None
    return (f"note: profile {cfg.profile} is the paper's setup, a {2 * cfg.window_extent_m:g} m window; this store's "
            f"is {2 * float(have):g} m (`make tables` renders the paper's into a store of its own, PAPER_OUT)")


def config_from_dict(d: dict) -> TrainConfig:
    d = dict(d)
    m = dict(d["model"])
    if isinstance(m.pop("layers", None), int) and "layer_names" not in m:  # before layers had names: the five
        m["layer_names"] = PAPER_LAYERS
    d["model"] = ModelConfig(**m)  # older checkpoints lack newer fields: their defaults apply
    d["milestones"] = tuple(d["milestones"])
    d["train_maps"] = tuple(d.get("train_maps", ()))
    d["also_train"] = tuple(d.get("also_train", ()))
    d["layers"] = tuple(d.get("layers", ()))
    return TrainConfig(**d)


@dataclass(frozen=True)
class PretrainMapConfig:
    """`capstrain pretrain-map`: the map encoder learns the map from crops alone, no trajectory (issue 37). [ours]

    A masked reconstruction: a share of each crop's patches is hidden, and the encoder's code must give back the
    whole crop's map layers through a small decoder (BCE per pixel). The encoder is the profile's (its frame turns
    the crops heading-up as the predictor does), so that `fit --init-from RUN --init-parts encoder` takes it.
    """

    profile: str = field(default="quick", metadata=doc(
        "Whose model is pretrained: the profile's map encoder and its options (frame, z norm).",
        choices=("paper", "quick", "cpu")))
    epochs: int = field(default=2, metadata=doc("Passes over the crops.", min=1, max=MAX_EPOCHS))
    lr: float = field(default=1e-3, metadata=doc("Adam's learning rate.", min=0, min_open=True, max=10))
    batch_size: int = field(default=64, metadata=doc("Crops per step.", min=2, max=MAX_BATCH))
    mask_ratio: float = field(default=0.5, metadata=doc(
        "Share of each crop's patches hidden from the encoder (0: a plain autoencoder).", min=0, max=1, max_open=True))
    patch_px: int = 8  # the hidden patches' side: 64 px crops in an 8 x 8 grid of patches
    val_crops: int = field(default=512, metadata=doc(
        "Crops held out (seeded) to score the reconstruction each epoch and pick the best.", min=1, max=MAX_CROPS))
    max_crops: int | None = field(default=None, metadata=doc("A seeded subset of the crops to train on.",
        min=1, max=MAX_CROPS))
    seed: int = field(default=0, metadata=doc("Seed of the weights, the held-out crops, the shuffles and masks.",
        min=0, max=MAX_SEED))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
