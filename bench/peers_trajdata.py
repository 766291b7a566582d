"""The trajdata side of `make bench-peers`: run by `.venv-peers/bin/python`, never by the project's venv.

It imports nothing of capsprep (trajdata's pins, numpy < 2, cannot live beside ours) and prints one
JSON object: trajdata's build times (first-time, and trajectories only), its phases, its loader's
samples/s with and without raster maps at 0 and 2 workers, and its cache's bytes on disk.

    .venv-peers/bin/python bench/peers_trajdata.py DATAROOT CACHE_DIR [--batches N] [--seconds S] [--px-per-m P]

The phases are timed by wrapping trajdata's own methods (the devkit load, the map caching and the
per-scene agent extraction); the wrappers only read the clock.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import windows  # bench/windows.py (standard library only): this script's folder is on sys.path

T0 = time.perf_counter()
import torch  # noqa: E402 - the import is part of what is timed
from trajdata import UnifiedDataset  # noqa: E402
from trajdata.dataset_specific.nusc.nusc_dataset import NuscDataset  # noqa: E402

T_IMPORT = time.perf_counter() - T0
PHASES: dict[str, float] = {}


def timed(cls, name: str, key: str) -> None:
    inner = getattr(cls, name)

    def wrapper(*args, **kwargs):
        t = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            PHASES[key] = PHASES.get(key, 0.0) + time.perf_counter() - t

    setattr(cls, name, wrapper)


timed(NuscDataset, "load_dataset_obj", "devkit_load_s")
timed(NuscDataset, "cache_maps", "maps_s")
timed(NuscDataset, "get_agent_info", "trajectories_s")

# The nearest equivalent of our 64 x 64 layers around the agent, centred: --px-per-m is 64 over our window
# (bench/peers.py passes it from RenderConfig; 1.6 for the default 40 m). trajdata rasterises its own 3
# channels (lanes and roads, pedestrian areas, lane lines) of the current step only; ours are 5 steps x the
# store's layers.
RASTER = {"px_per_m": 1.6, "map_size_px": 64, "offset_frac_xy": (0.0, 0.0)}


def dataset(root: str, cache: Path, maps: bool, rebuild: bool, workers: int = 0) -> UnifiedDataset:
    return UnifiedDataset(
        desired_data=["nusc_trainval-train", "nusc_trainval-val"], data_dirs={"nusc_trainval": root},
        cache_location=str(cache), centric="agent", desired_dt=0.5, history_sec=(2.0, 2.0), future_sec=(6.0, 6.0),
        only_predict=[__import__("trajdata").AgentType.VEHICLE], incl_raster_map=maps,
        raster_map_params=RASTER if maps else None, num_workers=workers, verbose=False, rebuild_cache=rebuild,
        rebuild_maps=rebuild)


def disk_bytes(path: Path) -> tuple[int, int]:
    """(real, apparent): blocks allocated and file sizes, as `du` and `du --apparent-size` count them."""
    real = apparent = 0
    for d, _, files in os.walk(path):
        for f in files:
            st = os.lstat(os.path.join(d, f))
            real += st.st_blocks * 512
            apparent += st.st_size
    return real, apparent


def loader_rate(ds: UnifiedDataset, workers: int, batches: int, seconds: float) -> dict:
    loader = torch.utils.data.DataLoader(ds, batch_size=32, shuffle=True, collate_fn=ds.get_collate_fn(),
                                         num_workers=workers, generator=torch.Generator().manual_seed(0))
    it = iter(loader)
    next(it)  # workers started, first batch out: not part of the rate
    return windows.rate((len(b.agent_name) for b in it), batches, seconds)


def main() -> None:
    root, cache = sys.argv[1], Path(sys.argv[2])
    batches = int(sys.argv[sys.argv.index("--batches") + 1]) if "--batches" in sys.argv else 30
    seconds = float(sys.argv[sys.argv.index("--seconds") + 1]) if "--seconds" in sys.argv else 20.0
    if "--px-per-m" in sys.argv:
        RASTER["px_per_m"] = float(sys.argv[sys.argv.index("--px-per-m") + 1])
    torch.set_num_threads(1)
    out: dict = {"import_s": T_IMPORT}
    t = time.perf_counter()
    ds = dataset(root, cache / "full", maps=True, rebuild=True)
    out["first_time_s"] = time.perf_counter() - t
    out["first_time_phases"] = dict(PHASES)
    out["samples"] = len(ds)
    out["cache_bytes"] = disk_bytes(cache / "full")
    out["map_cache_bytes"] = disk_bytes(cache / "full" / "nusc_trainval" / "maps")
    PHASES.clear()
    t = time.perf_counter()
    dataset(root, cache / "traj", maps=False, rebuild=True)
    out["trajectories_only_s"] = time.perf_counter() - t
    out["trajectories_only_phases"] = dict(PHASES)
    warm = dataset(root, cache / "full", maps=True, rebuild=False)
    bare = dataset(root, cache / "full", maps=False, rebuild=False)
    out["loader_windows"] = {f"{name}_w{w}": loader_rate(ds_, w, batches, seconds)
                             for name, ds_ in (("maps", warm), ("no_maps", bare)) for w in (0, 2)}
    out["loader"] = {k: v["samples_per_s"] for k, v in out["loader_windows"].items()}
    out["raster"] = RASTER
    out["trajdata"] = __import__("trajdata").__version__ if hasattr(__import__("trajdata"), "__version__") else "1.4.0"
    print(json.dumps(out))


if __name__ == "__main__":
    main()
