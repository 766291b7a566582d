"""`make bench-peers`: capsprep beside trajdata 1.4.0, the peer people use, on the same dataroot in one run.

trajdata runs in its own venv (`.venv-peers`, its pins: numpy < 2, zarr 2) through
`bench/peers_trajdata.py`; ours runs in fresh processes of the project's venv, so that both sides
pay their imports and the devkit's table load. Measured on both, train + val:
- first-time preprocessing: from the dataroot to trajectories and map patches on disk (trajdata: its
  cache with raster maps; ours: tracks, states and render), one process, serial;
- trajectories only (trajdata without maps; ours tracks + states), whole and after the devkit's load;
- loader samples/s, batch 32, with map patches and without, at 0 and 2 workers;
- bytes on disk, real (allocated blocks) and apparent.

    python -m bench.peers [--dataroot D] [--version V] [--peers-python .venv-peers/bin/python]
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import click

from . import windows

SPLITS = ("train", "val")
HERE = Path(__file__).resolve().parent


def disk_bytes(path: Path) -> tuple[int, int]:
    """(real, apparent) bytes under path, as `du` and `du --apparent-size` count them."""
    real = apparent = 0
    for d, _, files in os.walk(path):
        for f in files:
            st = os.lstat(os.path.join(d, f))
            real, apparent = real + st.st_blocks * 512, apparent + st.st_size
    return real, apparent


def ours_build(dataroot: str, version: str, out: str, maps: bool) -> dict:
    """One fresh process's preprocessing (run as `python -m bench.peers --ours ...`): phase times in s."""
    t0 = time.perf_counter()
    import nuscenes  # noqa: F401 - the devkit's import, timed with ours

    from capsprep.pipeline.config import RenderConfig, TracksConfig
    from capsprep.pipeline.devkit import door
    from capsprep.pipeline.stages.render import run_render
    from capsprep.pipeline.stages.states import run_states
    from capsprep.pipeline.stages.tracks import run_tracks

    rec = {"import_s": time.perf_counter() - t0}
    t = time.perf_counter()
    door.open_nuscenes(Path(dataroot), version)
    rec["devkit_load_s"] = time.perf_counter() - t
    t = time.perf_counter()
    for split in SPLITS:
        run_tracks(dataroot, version, out, split, TracksConfig())
    for split in SPLITS:
        run_states(out, split)
    rec["trajectories_s"] = time.perf_counter() - t
    if maps:
        t = time.perf_counter()
        for split in SPLITS:
            run_render(dataroot, out, split, RenderConfig(), workers=1, progress=False)
        rec["maps_s"] = time.perf_counter() - t
    rec["total_s"] = time.perf_counter() - t0
    return rec


def fresh(args: list[str]) -> tuple[dict, float]:
    """Run a bench step in a fresh process; its JSON (last stdout line) and its wall time."""
    t = time.perf_counter()
    res = subprocess.run(args, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    wall = time.perf_counter() - t
    if res.returncode != 0:
        raise click.ClickException(f"{' '.join(args[:3])} failed: {res.stderr.strip().splitlines()[-1:]}")
    return json.loads(res.stdout.strip().splitlines()[-1]), wall


def loader_rate(out: Path, fields: tuple, workers: int, batches: int, seconds: float) -> dict:
    """Our loader's samples/s after its first batch, over the span `windows.rate` reads (its dict)."""
    import torch

    from capsprep.train.data.batches import batches as make

    torch.set_num_threads(1)
    it = iter(make(out, "train", fields=fields, batch_size=32, workers=workers))
    next(it)  # workers started, first batch out: not part of the rate (the same on trajdata's side)
    return windows.rate((len(b.rows) for b in it), batches, seconds)


def table(theirs: dict, ours: dict) -> str:
    def row(name, a, b, unit="s", higher_better=False, note=""):
        ratio = (b / a) if higher_better else (a / b)
        fmt = "{:.0f}" if unit == "samples/s" else "{:.2f}"
        return (f"| {name} | {fmt.format(a)} {unit} | {fmt.format(b)} {unit} | **{ratio:.1f}x** "
                f"{'ours faster' if ratio >= 1 else 'trajdata faster'} | {note} |")

    def mb(v):
        return f"{v / 1e6:.1f} MB"

    t, o = theirs, ours
    tr = t["trajectories_only_phases"]
    lines = ["| train + val | trajdata 1.4.0 | capsprep | ratio | what |", "|---|---|---|---|---|",
             row("first-time preprocessing", t["first_time_wall_s"], o["full_wall_s"],
                 note="fresh process: imports, devkit load, trajectories, map patches"),
             row("... trajectories only", t["trajectories_only_wall_s"], o["traj_wall_s"],
                 note="fresh process; trajdata without maps, ours tracks + states"),
             row("... trajectories, after the devkit load", tr["trajectories_s"], o["traj"]["trajectories_s"],
                 note="in-process: trajdata's agent extraction, our tracks + states stages"),
             row("... maps only", t["first_time_phases"]["maps_s"], o["full"]["maps_s"],
                 note="trajdata: map caching (4 maps); ours: render (map cache + 64 x 64 layers)")]
    def span(key):  # how steady each side's windows were; a record made before windows were kept has none
        if "loader_windows" not in t or "loader_windows" not in o:
            return ""
        a, b = t["loader_windows"][key], o["loader_windows"][key]
        return (f"; read {a['seconds']:.0f} s / {b['seconds']:.0f} s in {len(a['windows'])} / {len(b['windows'])} "
                f"windows, their spread {a['spread']:.0%} / {b['spread']:.0%}")

    steps, layers = o.get("sample_steps_layers", (5, 5))  # a record made before it was kept: the paper's five
    for w in (0, 2):
        lines.append(row(f"loader, map patches, {w} workers", t["loader"][f"maps_w{w}"], o["loader"][f"maps_w{w}"],
                         "samples/s", True, f"trajdata 1 x 64 x 64 x 3 now; ours {steps} steps x {layers} layers"
                         + span(f"maps_w{w}")))
    for w in (0, 2):
        lines.append(row(f"loader, no maps, {w} workers", t["loader"][f"no_maps_w{w}"],
                         o["loader"][f"no_maps_w{w}"], "samples/s", True,
                         "states + target only" + span(f"no_maps_w{w}")))
    for name, a, b in (("on disk, real", t["cache_bytes"][0], o["disk"][0]),
                       ("on disk, apparent", t["cache_bytes"][1], o["disk"][1]),
                       ("map cache, real", t["map_cache_bytes"][0], o["map_cache"][0]),
                       ("map cache, apparent", t["map_cache_bytes"][1], o["map_cache"][1])):
        who = "ours smaller" if b <= a else "trajdata smaller"
        lines.append(f"| {name} | {mb(a)} | {mb(b)} | **{a / b:.2f}x** {who} | |")
    return "\n".join(lines)


@click.command()
@click.option("--dataroot", type=click.Path(path_type=Path), default=None)
@click.option("--version", default="v1.0-trainval", show_default=True)
@click.option("--peers-python", type=click.Path(path_type=Path), default=Path(".venv-peers/bin/python"),
              show_default=True)
@click.option("--batches", default=30, show_default=True, help="Batches in one timed window of a loader setting.")
@click.option("--seconds", default=20.0, show_default=True,
              help="Each loader setting is read for at least this long (and at least 3 windows), on both sides.")
@click.option("--record", default=None, help="Also save the measurements as results/bench/NAME.json and rewrite "
                                            "docs/benchmarks.md's block of it (make bench-peers: bench-peers).")
@click.option("--ours", "ours_only", type=click.Choice(["full", "traj"]), default=None, hidden=True)
@click.option("--out", type=click.Path(path_type=Path), default=None, hidden=True)
def main(dataroot, version, peers_python, batches, seconds, record, ours_only, out):
    from capsprep.pipeline.config import DEFAULT_DATAROOT

    dataroot = Path(dataroot or os.environ.get("CAPSPREP_DATAROOT", DEFAULT_DATAROOT))
    if ours_only:  # the fresh process of one of our builds
        print(json.dumps(ours_build(str(dataroot), version, str(out), maps=ours_only == "full")))
        return
    from capsprep.pipeline.config import RenderConfig

    from . import record as records

    at, cfg = records.commit(), RenderConfig()  # trajdata's raster covers our window at 64 px
    if not Path(peers_python).is_file():
        raise click.ClickException(f"no trajdata venv at {peers_python}: `make bench-peers` installs it")
    with tempfile.TemporaryDirectory(prefix="capsprep-peers-") as tmp:
        tmp = Path(tmp)
        click.echo(f"trajdata on {dataroot} ...", err=True)
        theirs, _ = fresh([str(peers_python), str(HERE / "peers_trajdata.py"), str(dataroot), str(tmp / "trajdata"),
                           "--batches", str(batches), "--seconds", str(seconds),
                           "--px-per-m", str(cfg.out_px / (2 * cfg.extent_m))])
        theirs["first_time_wall_s"] = theirs["import_s"] + theirs["first_time_s"]
        theirs["trajectories_only_wall_s"] = theirs["import_s"] + theirs["trajectories_only_s"]
        click.echo("capsprep ...", err=True)
        me = [sys.executable, "-m", "bench.peers", "--dataroot", str(dataroot), "--version", version]
        ours: dict = {}
        ours["full"], ours["full_wall_s"] = fresh([*me, "--ours", "full", "--out", str(tmp / "ours")])
        ours["traj"], ours["traj_wall_s"] = fresh([*me, "--ours", "traj", "--out", str(tmp / "ours-traj")])
        ours["disk"] = disk_bytes(tmp / "ours")
        ours["map_cache"] = disk_bytes(tmp / "ours" / "map_cache")
        maps, bare = ("layers", "states", "target"), ("states", "target")
        import zarr

        from capsprep.pipeline.store import layout

        ours["sample_steps_layers"] = list(zarr.open_group(str(layout.store(tmp / "ours", "render", "train")),
                                                           mode="r")["layers"].shape[1:3])
        ours["loader_windows"] = {f"{name}_w{w}": loader_rate(tmp / "ours", fields, w, batches, seconds)
                                  for name, fields in (("maps", maps), ("no_maps", bare)) for w in (0, 2)}
        ours["loader"] = {k: v["samples_per_s"] for k, v in ours["loader_windows"].items()}
    click.echo(table(theirs, ours))
    if record:
        command = "python -m bench.peers " + " ".join(sys.argv[1:])
        records.save(record, command, {"trajdata": theirs, "capsprep": ours}, at)
        click.echo("docs/benchmarks.md: rewrote " + (", ".join(records.rewrite()) or "nothing"))
    click.echo(f"\n{theirs['samples']} trajdata samples (vehicles, train + val); raster {theirs['raster']}; "
               f"trajdata's phases {json.dumps(theirs['first_time_phases'])}; ours "
               f"{json.dumps({k: round(v, 2) for k, v in ours['full'].items()})}")


if __name__ == "__main__":
    main()
