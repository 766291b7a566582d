"""One typed configuration dataclass per stage; defaults are the paper's values (or ours, marked)."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from capsprep import schemas
from capsprep.pipeline import layers as maplayers
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.options import doc
from capsprep.pipeline.splits import ALL_SPLITS

# Defaults are relative to the working folder (the repository's root for `make`, which passes absolute paths),
# never to where the package is installed: an installed wheel has no repository around it.
# Where `capsprep synth` writes the embedded dataroot. It never follows CAPSPREP_DATAROOT: that variable
# points the readers at a user's own nuScenes, and synth writes (it would replace what is there).
EMBEDDED_DATAROOT = Path("data") / "nuscenes-synth"
# The marker synth writes into every embedded dataroot: the only non-empty folder it may replace.
SYNTH_MARKER = "SYNTH.json"
# The dataroot every reading stage opens: the embedded one unless CAPSPREP_DATAROOT names another.
DEFAULT_DATAROOT = Path(os.environ.get("CAPSPREP_DATAROOT", EMBEDDED_DATAROOT))
DEFAULT_VERSION = os.environ.get("CAPSPREP_VERSION", "v1.0-trainval")
_OUT = os.environ.get("CAPSPREP_OUT", str(Path("data") / "processed"))
DEFAULT_OUT = _OUT.rstrip("/") if "://" in _OUT and not _OUT.startswith("file://") else Path(_OUT.removeprefix("file://"))

SPLITS = ALL_SPLITS  # every prediction-challenge split (pipeline/splits.py: which version has which)


@dataclass(frozen=True)
class SynthConfig:
    """The embedded nuScenes-format dataset. All choices here are ours: the paper uses real nuScenes."""

    seed: int = 0
    scenes: int = 60  # 10 real mini scene names + 3:1:1 train / train_val / val
    # every v1.0-trainval scene: the devkit's 500 train / 200 train_val / 150 val
    FULL_SCENES: ClassVar[int] = 850
    samples_per_scene: int = 40  # 20 s at 2 Hz, as in nuScenes
    vehicles_per_scene: int = 22
    pedestrians_per_scene: int = 6
    parked_per_scene: int = 4
    ghost_every: int = 6  # about one scene in k gets a car on unmapped ground (broken-map filter work)
    entry_stride: int = 2  # challenge entries every k-th eligible sample of a track
    city: bool = False  # boston-seaport becomes a city-sized grid (thousands of lanes)
    # All four maps city-sized and driven on, in v1.0-trainval's shares (`synth --full`: with its 850 scenes).
    four_cities: bool = False
    # On city-sized maps the cars spread over more road and drive out of the ego's range: this many instead
    # of vehicles_per_scene keep v1.0-trainval's ~64 challenge entries per scene (32k train in 500 scenes).
    city_vehicles_per_scene: int = 40
    mini: bool = False  # write v1.0-mini as the download has it: the 10 mini scenes, mini splits only
    # [ours] every scene centred on a junction, whose cars turn at 60 % of junctions (37 % off): futures that
    # turn as often as real traffic's, where the map explains them (data/README.md); off, the embedded data
    # as it was until 2026-12-24, whose futures the states alone predict as well as the map
    junctions: bool = True
    lane_width: float = 3.5
    lanes_per_direction: int = 2
    junction_half: float = 12.0  # half side of an intersection box (m)
    lane_record_length: float = 25.0  # straights are split into lane records of about this length
    annotate_radius: float = 75.0  # objects are annotated within this distance of the ego car
    # The sensor rig (12 channels). Real nuScenes has about 5 camera, 6 radar and 9 lidar sweeps between key
    # frames; one of each keeps the dataroot small while every channel has key frames, sweeps and ego poses.
    sweeps_per_sample: int = 1
    sensor_files: bool = True  # placeholder files (hard links to one per modality) under every filename

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class TracksConfig:
    """Stage 1. [ours] 2 s of history at 2 Hz = current + 4 past annotations; 6 s of future."""

    history_s: float = field(default=2.0, metadata=doc(
        "Observed history in seconds (current + history_s * 2 Hz past annotations).", min=0.5, max=60))
    future_s: float = field(default=6.0, metadata=doc("Future to predict, in seconds.", min=0.5, max=60))
    hz: float = 2.0
    max_gap_s: float = 1.5  # consecutive annotations further apart than this break a track
    # [ours] Plausibility: an entry whose window moves faster than this between two annotations (250 km/h), or
    # whose box is larger than this on a side, is damaged data (skipped with a reason, never a sample).
    max_speed_mps: float = 70.0
    max_size_m: float = 30.0

    @property
    def n_past(self) -> int:
        return int(round(self.history_s * self.hz))

    @property
    def n_future(self) -> int:
        return int(round(self.future_s * self.hz))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class StatesConfig:
    """Stage 2. State rows s_t = [v_x, v_y, a_x, a_y, yaw] in the global frame."""

    features: tuple[str, ...] = ("vx", "vy", "ax", "ay", "yaw")
    # A feature whose spread on the statistics split is below this (1 mm/s, 1 mm/s^2, 1 mrad: none) is left
    # unscaled, divided by 1: divided by its ~0 std, another split's values would reach millions.
    std_floor: float = 1e-3

    def scale(self, std) -> np.ndarray:
        """What each feature is divided by: its std, or 1 where the std is below the floor."""
        std = np.asarray(std, np.float64)
        return np.where(std < self.std_floor, 1.0, std)

    def checked(self, mean, scale, where: str, n: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(mean, scale) as float32 vectors once they are fit to standardise with: one finite value per feature
        (`n` of them, by default the states'), every divisor at or above the floor (a std of 0 from a file would
        make every state inf). Else one line naming `where` they came from."""
        try:
            m, s = (np.asarray(v, np.float64).reshape(-1) for v in (mean, scale))
        except (TypeError, ValueError):
            raise CapsprepError(f"{where}: its standardisation statistics are not numbers") from None
        want = len(self.features) if n is None else n
        if m.shape != (want,) or s.shape != (want,):
            what = f"the states {want} ({', '.join(self.features)})" if n is None else f"the inputs {want}"
            raise CapsprepError(f"{where}: its standardisation statistics have {m.size} and {s.size} values, {what}")
        if not (np.isfinite(m).all() and np.isfinite(s).all()) or (s < self.std_floor).any():
            raise CapsprepError(f"{where}: its standardisation statistics are not finite or divide by less than "
                                f"{self.std_floor:g} (mean {m.tolist()}, scale {s.tolist()})")
        return m.astype(np.float32), s.astype(np.float32)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


MAX_RAW_PX = 2048  # a chunk's side before the resize: 2048^2 px x 5 layers x T steps is ~100 MB a sample
MAX_EXTENT_M = 200.0  # half side of a chunk: ten times the paper's lambda
MAX_SHARD_SAMPLES = 4096  # a render shard in memory: ~100 kB a sample, so ~400 MB
MAX_RASTER_SHARD = 512  # an input-representation shard in memory: 750 kB a 500 x 500 sample, so ~400 MB
MAX_WORKERS = 256  # worker processes on one machine (capped again at the number of tasks)
MAX_SEED = 2 ** 32 - 1  # what every generator takes (numpy's and torch's alike)


# The paper's window (λ, px/m): what `make tables` renders its own store with (Table I is the paper's setup).
PAPER_WINDOW = {"extent_m": 10.0, "px_per_m": 3.0}


@dataclass(frozen=True)
class RenderConfig:
    """Stage 3. Paper: λ = 10 m offset, 3 px/m → 60×60 px over 20 m × 20 m, resized to 64×64 (PAPER_WINDOW)."""

    # What the store holds, in its order (pipeline/layers.py: any map layer the devkit knows, and the agent);
    # the paper's five and the dividers by default (layers.DEFAULT: why).
    layers: tuple[str, ...] = field(default=maplayers.DEFAULT, metadata=doc(
        f"The layers the store holds, in this order: any of {', '.join(maplayers.KNOWN)} (line layers drawn "
        f"--line-width-m wide; default: {','.join(maplayers.DEFAULT)}, the paper's five and the dividers)."))
    line_width_m: float = field(default=maplayers.LINE_WIDTH_M, metadata=doc(
        "Width of a line layer (road_divider, lane_divider, lane_centerline) in metres.", min=0, min_open=True,
        max=MAX_EXTENT_M))
    # [ours] λ = 20 m at 1.5 px/m: the paper's 60 px over a 40 m window. It won at the full budget on the real
    # recordings and on the embedded data (docs/real-data.md: the next leads); the paper's 20 m is PAPER_WINDOW.
    extent_m: float = field(default=20.0, metadata=doc(  # λ
        "Half side of the chunk in metres (default: a 40 m x 40 m window; paper: lambda = 10, 20 m x 20 m).",
        min=0, max=MAX_EXTENT_M, min_open=True))
    px_per_m: float = field(default=1.5, metadata=doc(
        "Map resolution before the resize to 64x64 (default 1.5: 60 px over 40 m; paper: 3 over 20 m).", min=0,
        min_open=True, max=MAX_RAW_PX))  # a chunk of any extent is bounded again by MAX_RAW_PX
    out_px: int = 64
    rotate_to_heading: bool = field(default=False, metadata=doc(  # [ours] rotation kept for the ablation
        "Rotate chunks to the agent's heading (ablation; paper: global).", flag="--rotate"))
    shard_samples: int = field(default=256, metadata=doc("Samples per Zarr shard.", min=1, max=MAX_SHARD_SAMPLES))
    # [ours] samples per compressed chunk inside a shard: zarr decodes a one-sample chunk in ~0.26 ms,
    # mostly overhead; 32 cut a shuffled epoch's reads ~5x and a single sample still reads in ~3 ms.
    chunk_samples: int = 32
    # [ours] "raster": chunks are crops of each map drawn once (map_cache.py); "polygons": each chunk
    # fills the polygons near it (the reference the raster is checked against).
    map_source: str = field(default="raster", metadata=doc(
        "raster: crop each chunk from the map drawn once (cached in OUT/map_cache); polygons: fill the polygons "
        "near each chunk (the reference).", choices=("raster", "polygons")))
    codec_level: int = 3  # zstd: binary layers are long runs; ~100x smaller, fast to decode
    min_drivable_frac: float = 0.0  # a vehicle chunk with drivable share <= this is flagged

    def __post_init__(self):
        object.__setattr__(self, "layers", maplayers.check(self.layers))
        if not 0 < self.line_width_m <= self.extent_m:
            raise ValueError(f"line_width_m must be in (0, extent_m], got {self.line_width_m}")
        if self.map_source not in ("raster", "polygons"):
            raise ValueError(f"map_source must be 'raster' or 'polygons', got {self.map_source!r}")
        if self.chunk_samples < 1:
            raise ValueError(f"chunk_samples must be >= 1, got {self.chunk_samples}")
        if not 0 < self.raw_px <= MAX_RAW_PX:
            raise ValueError(f"a chunk of 2 x {self.extent_m:g} m at {self.px_per_m:g} px/m is {self.raw_px} px a "
                             f"side: at most {MAX_RAW_PX} are drawn (lower --px-per-m or --extent-m)")

    @property
    def raw_px(self) -> int:
        return int(round(2 * self.extent_m * self.px_per_m))

    @property
    def map_layers(self) -> tuple[str, ...]:
        """The stored layers drawn from the map (all but the agent)."""
        return maplayers.map_layers(self.layers)

    @property
    def drawn(self) -> tuple[str, ...]:
        """What is drawn from the map (and cached): the map layers, and drivable_area for the broken-map check."""
        return maplayers.drawn(self.layers)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class InputRepresentationConfig:
    """`capsprep input-representation`: the devkit's input representation for MTP / CoverNet (Table II).

    Defaults are the devkit's: 0.1 m/px over 40 m ahead, 10 m behind, 25 m to each side (500x500),
    agents' boxes with 1 s of faded history (the devkit tutorial's). A CPU profile takes a coarser
    resolution over the same field: the ResNet-50 backbone pools globally, so the parameter counts
    do not change.
    """

    resolution: float = field(default=0.1, metadata=doc(
        "m/px over the devkit's 50 m x 50 m field: 0.1 is the devkit's 500x500; the tables' CPU profile uses 0.5 "
        "(100x100).", min=0, max=1, min_open=True))
    meters_ahead: float = 40.0
    meters_behind: float = 10.0
    meters_left: float = 25.0
    meters_right: float = 25.0
    seconds_of_history: float = 1.0
    shard_samples: int = field(default=64, metadata=doc(  # one-sample chunks inside: 500x500 RGB are 750 kB raw
        "Samples per Zarr shard.", min=1, max=MAX_RASTER_SHARD))
    codec_level: int = 3

    def __post_init__(self):
        if not 0 < self.resolution <= 1:
            raise ValueError(f"resolution must be in (0, 1] m/px, got {self.resolution}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# a crops store in memory when the trainer reads it: 20 kB a crop (5 layers), so ~4 GB; the schema's limit, which
# every reader checks
MAX_CROPS = schemas.load_doc("crops_store")["limits"]["N"]
MAX_ROWS = schemas.load_doc("render_store")["limits"]["N"]  # a split's samples, as every reader bounds them


@dataclass(frozen=True)
class CropsConfig:
    """`capsprep crops`: map crops with no trajectory, to pretrain the map encoder on (issue 37). [ours]

    A crop is a chunk as `render` draws one (its RenderConfig: layers, window, resolution), centred on a pose
    along a lane's centre line (the devkit's `discretize_lanes`) moved by a seeded jitter, with a car's box as
    the agent layer. A map's crops need its map alone: a place with few recorded tracks gives as many as one
    with many.
    """

    crops: int = field(default=20_000, metadata=doc(
        "Crops in all, drawn over the maps' lane poses uniformly (so a map gets a share in proportion to its "
        "lanes' length).", min=1, max=MAX_CROPS))
    maps: tuple[str, ...] = field(default=(), metadata=doc(
        "The maps to crop (default: every map of the dataroot's map expansion)."))
    seed: int = field(default=0, metadata=doc("Seed of the poses' draw and jitter.", min=0, max=MAX_SEED))
    jitter_m: float = field(default=1.0, metadata=doc(
        "Each pose moved by up to this many metres off the centre line, in x and y (uniform).", min=0, max=100))
    yaw_jitter_deg: float = field(default=15.0, metadata=doc(
        "Each pose turned by up to this many degrees off the lane's direction (uniform).", min=0, max=180))
    lane_step_m: float = 1.0  # the lanes discretised every metre: the poses the crops are drawn from
    agent_wl_m: tuple[float, float] = (1.9, 4.6)  # the agent's box, width and length: a typical car's

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
