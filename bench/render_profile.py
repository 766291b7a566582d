"""Where render's time goes in one process: the stage run twice on a split whose tracks and states are in OUT,
once plain (its samples/s) and once under cProfile (the share of each part).

The parts are the functions every sample passes through, by their cumulative time in the profile: the crops from
the map cache (of which cv2's warps and the tiles' decoding), the nearest-neighbour resize to 64 px, the agent's
boxes, the broken-map check, the shard commit (zarr's encoding and the file writes) and the maps' load. What is
left is the loop's own bookkeeping. The bytes line says how much the stage makes: every output pixel is drawn,
resized, checked and compressed once, so the parts that touch pixels set the bound together.

    python -m bench.render_profile --dataroot /tmp/scale/d850 --out /tmp/prof850 --split train \
        --record render-profile-850
"""

from __future__ import annotations

import cProfile
import pstats
import time
from pathlib import Path

import click
import zarr

# (label, file suffix, function name): cumulative times, none of them inside another (the warps and the tiles are
# inside the crops, and are given as shares of them)
PARTS = (("crops from the map cache", "stages/render.py", "crop"),
         ("  of which cv2 warps", "~", "<warpAffine>"),
         ("  of which tiles decoded", "maps/tiles.py", "_tile"),
         ("resize to 64 px", "maps/raster.py", "to_out_px"),
         ("agent boxes", "maps/raster.py", "agent_boxes"),
         ("broken-map check", "maps/mapcheck.py", "map_issues"),
         ("shard commit (zarr encode, files)", "store/commit.py", "commit_shard"),
         ("maps loaded", "stages/render.py", "load_maps"))
TOTAL = ("stages/render.py", "run_render")


def _cumulative(stats: pstats.Stats, suffix: str, name: str) -> float:
    return sum(v[3] for (f, _, n), v in stats.stats.items()
               if n == name and (f == suffix or f.endswith(suffix)))


def shares(stats: pstats.Stats) -> list[tuple[str, float]]:
    """(label, seconds) for each part, then the rest of run_render's time."""
    total = _cumulative(stats, *TOTAL)
    out = [(label, _cumulative(stats, suffix, name)) for label, suffix, name in PARTS]
    top = sum(s for label, s in out if not label.startswith(" "))
    return [*out, ("the loop's own work, the rest", max(0.0, total - top)), ("render, in all", total)]


def _render(dataroot, out, split, cfg):
    from capsprep.pipeline.stages.render import run_render

    return run_render(dataroot, out, split, cfg, workers=1, overwrite=True, progress=False)


@click.command()
@click.option("--dataroot", type=click.Path(path_type=Path, exists=True), required=True)
@click.option("--out", type=click.Path(path_type=Path, exists=True), required=True,
              help="An OUT whose tracks and states of SPLIT are written (its render store is replaced).")
@click.option("--split", default="train", show_default=True)
@click.option("--record", default=None, help="Also save the lines as results/bench/NAME.json and rewrite "
              "docs/benchmarks.md's block of it.")
def main(dataroot: Path, out: Path, split: str, record: str | None) -> None:
    from capsprep.pipeline.config import RenderConfig

    from . import record as records

    at, cfg = records.commit(), RenderConfig()
    _render(dataroot, out, split, cfg)  # the map caches built and the page cache warm: both runs alike
    t0 = time.perf_counter()
    summary = _render(dataroot, out, split, cfg)
    plain = time.perf_counter() - t0
    prof = cProfile.Profile()
    prof.enable()
    _render(dataroot, out, split, cfg)
    prof.disable()
    parts = shares(pstats.Stats(prof))
    shape = zarr.open_array(str(Path(summary["path"]) / "layers"), mode="r").shape  # [N, T, L, P, P]
    n, total = shape[0], parts[-1][1]
    px = n * shape[1] * shape[2] * shape[3] * shape[4]
    lines = [f"render {split}, one process, {n:,} samples: {n / plain:,.0f} samples/s ({plain:.1f} s; "
             f"{plain * 1e3 / n:.2f} ms a sample)"]
    lines.append(f"pixels made: {shape[1]} steps x {shape[2]} layers x {shape[3]} x {shape[4]}, "
                 f"{px / n / 1e3:.0f} kB a sample before compression, {px / plain / 1e6:,.0f} MB/s")
    lines.append(f"under cProfile ({total:.1f} s), the share of each part:")
    lines += [f"  {label:<36}{s:7.1f} s  {100 * s / total:5.1f} %" for label, s in parts[:-1]]
    for line in lines:
        click.echo(line)
    if record:
        command = f"python -m bench.render_profile --dataroot {dataroot} --out {out} --split {split}"
        records.save(record, command, {"lines": lines}, at)
        click.echo("docs/benchmarks.md: rewrote " + (", ".join(records.rewrite()) or "nothing"))


if __name__ == "__main__":
    main()
