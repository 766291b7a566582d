"""`capsprep plan`: what each stage will cost on this machine, told before anything is built.

For every split and stage of `make preprocess` (tracks, states, render): the entries, the bytes it
adds to OUT, the peak memory of its process tree and its time. The entries come from the split file;
the rest from a calibration: the three stages run for real, in a temporary folder, on two samples of
one split (n1 and n2 entries, n1 < n2, each a few render shards per worker), in a fresh process per
stage as `make preprocess` runs them (states, whose run is mostly a process's start-up, also as the
command itself). Two sizes separate what a run pays once (imports, the devkit's
tables, building a map's raster) from what it pays per sample; the real run is then

    seconds = imports + once + per_sample * samples        bytes = fixed + per_sample * samples

A map cache is built once per map in OUT; the calibration builds the one its sample drives on and
scales that to the others by the size of their map files (plus the devkit's map API's import, once).
Memory: tracks and states hold a row group at a time (their calibrated peak plus what a sample adds,
measured between the two sizes, nearly nothing); render streams shards, so its peak is one process's
(sample A's) plus what each forked worker adds (sample B's, forked as a split's shards are), plus, in
the split that draws the maps, what drawing the biggest one leaves to the workers forked after it
(a cold run on sample B, scaled by map file size).
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store.parquet import ROW_GROUP

STAGES = ("tracks", "states", "render")
CAL_SHARDS = (1, 3)  # render shards per worker in the two calibration samples


@dataclass(frozen=True)
class Cost:
    """One split's stage, estimated (schemas: the `capsprep plan --json` objects)."""

    split: str
    stage: str
    entries: int
    disk_bytes: int
    peak_rss_bytes: int
    seconds: float
    done: bool = False  # its output is already in OUT: the run skips it, and it needs no disk


@dataclass(frozen=True)
class Line:
    """cost = fixed + per * n, from two measured points."""

    fixed: float
    per: float

    @classmethod
    def through(cls, n1: int, y1: float, n2: int, y2: float) -> Line:
        per = max(0.0, (y2 - y1) / (n2 - n1)) if n2 > n1 else 0.0
        return cls(max(0.0, y1 - per * n1), per)

    def at(self, n: float) -> float:
        return self.fixed + self.per * n


def sample_sizes(entries: int, workers: int, shard_samples: int) -> tuple[int, int]:
    """The two calibration sizes: CAL_SHARDS render shards per worker, no more than the split has."""
    n1, n2 = (k * shard_samples * max(1, workers) for k in CAL_SHARDS)
    # A: one shard, rendered in the process itself; B: several shards per worker, forked as a split's are
    return min(shard_samples, n1, max(1, entries // 3)), min(n2, entries)


def _forked(workers: int, n: int, shard_samples: int) -> int:
    """Worker processes render forks for n samples: none for one shard (it runs in the process itself)."""
    shards = -(-n // shard_samples)
    return min(workers, shards) if workers > 1 and shards > 1 else 0


def _render_rss(c: dict, cal: dict, n: int) -> float:
    """Render's peak for n samples. Calibrated: sample A (one shard, one process), A again in that process
    (what a process that rendered a shard keeps), sample B (several shards per forked worker). A worker
    adds B's share; one that renders a single shard, that less what a second shard keeps."""
    w, s = cal["workers"], cal.get("shard_samples", 256)
    single, again, forked = c["rss_single"], c.get("rss_again", c["rss_single"]), c["rss_forked"]
    shards, k = -(-n // s), _forked(w, n, s)
    if k == 0:
        return again if shards > 1 else single
    k_b = _forked(w, cal["n_render"][1], s)
    per = (forked - single) / k_b if k_b else 0.0
    return single + k * (per if shards > k else max(0.0, per - max(0.0, again - single)))


def _rows_rss(c: dict, cal: dict, n: int) -> float:
    """What the split's rows add beyond the calibrated sample's (fewer rows take off): the process that reads them
    holds them, and every worker it forks counts them again."""
    k = _forked(cal["workers"], n, cal.get("shard_samples", 256))
    return c.get("rows_bytes", 0.0) * (n - cal["n_render"][1 if k else 0]) * (1 + k)


def _tile_cache_rss(c: dict, cal: dict, n: int, maps: list[str], map_bytes: dict[str, int]) -> float:
    """What a split's decoded map tiles add beyond the calibration's: each rendering process keeps up to
    `tiles.CACHE_TILES` of them, and a split drives over more of its maps than sample A did (at 850 scenes A
    held 16 of the 32). A map's tiles are the calibrated map's, scaled by its file's size."""
    from capsprep.pipeline.maps.tiles import CACHE_TILES

    if "tile_bytes" not in c:
        return 0.0
    size = map_bytes.get(cal["map"], 1) or 1
    touched = min(CACHE_TILES, sum(c["map_tiles"] * map_bytes.get(x, 0) / size for x in maps))
    procs = max(1, _forked(cal["workers"], n, cal.get("shard_samples", 256)))
    return procs * max(0.0, touched - c["tiles_a"]) * c["tile_bytes"]


def makespan(jobs: list[float], workers: int) -> float:
    """How long jobs of these lengths take on `workers` (each to the least loaded worker, longest first)."""
    load = [0.0] * max(1, workers)
    for j in sorted(jobs, reverse=True):
        load[load.index(min(load))] += j
    return max(load)


def estimate(cal: dict, entries: dict[str, int], maps_of: dict[str, list[str]], map_bytes: dict[str, int],
             done: dict[tuple[str, str], bool]) -> list[Cost]:
    """The costs of every split in `entries`, in the order make preprocess runs them (pure: `cal` is the
    calibration record). `maps_of[split]`: the maps its samples drive on; a map's raster is built by the
    first split that needs it. `done[(split, stage)]`: its output is already in OUT."""
    costs: list[Cost] = []
    built: set[str] = set(cal.get("maps_cached", []))
    keep = cal["kept"] / max(1, cal["n"][1])  # the share of entries tracks keeps (vehicles with history)
    for stage in STAGES:
        c = cal["stages"][stage]
        t, b, m = Line(**c["seconds"]), Line(**c["bytes"]), Line(**c["rss"])
        for i, (split, e) in enumerate(entries.items()):
            n = e if stage == "tracks" else round(e * keep)
            seconds = c["import_s"] + t.at(n)
            if stage == "tracks":
                seconds += c["load_s"] + (c["index_s"] if i == 0 else 0.0)
            # tracks and states hold one row group: their memory grows with the entries up to a group's
            disk, rss = b.at(n), m.at(min(n, ROW_GROUP))
            if stage == "render":
                rss = (_render_rss(c, cal, n) + _tile_cache_rss(c, cal, n, maps_of.get(split, []), map_bytes)
                       + _rows_rss(c, cal, n))
            if stage == "tracks" and i == 0:
                disk += c["index_bytes"]
            if stage == "render":
                new = [x for x in maps_of.get(split, []) if x not in built]
                built.update(new)
                size = map_bytes.get(cal["map"], 1) or 1
                share = sorted((map_bytes.get(x, 0) / size for x in new), reverse=True)
                # two or more maps to draw, with workers: one map per forked worker at once (render.load_maps)
                par = min(cal["workers"], len(share)) if cal["workers"] > 1 and len(share) > 1 else 1
                seconds += c["map_build_s"] * makespan(share, par)
                seconds += c.get("map_import_s", 0.0) if new else 0.0
                disk += c["map_cache_bytes"] * sum(share)
                # drawing a map's raster parses its JSON into the devkit's records. Drawn in the process one
                # after another, each reuses what the one before freed, and the workers forked after inherit what
                # the parent kept: the calibrated cold run of the first split with its biggest map's drawing.
                # Drawn in parallel, each map in a forked worker, the parent keeps none of it: the peak is that
                # of the builders at once, or of the render after them. A builder weighs what the calibration's
                # process did to draw its map (it and the map API; the parent, which has not imported that API,
                # adds little), and the split's rows, which the parent holds when it forks them, count in it and
                # again in each builder. Measured on 2026-12-24, the first split on 2 workers: 673 MB planned,
                # 682 MB run on the embedded data's four maps; 1,898 MB planned, 2,081 MB run at 850 scenes
                if new and par == 1:
                    rss += max(0.0, c["build_rss"] - rss) * share[0]
                elif new:  # the parent holds the split's rows when it forks: it and each builder count them
                    base, rows = c["rss_before_draw"], c.get("rows_bytes", 0.0) * n * (par + 1)
                    rss = max(rss, base * par + rows + max(0.0, c["rss_draw"] - base) * sum(share[:par]))
            is_done = done.get((split, stage), False)
            costs.append(Cost(split, stage, e, 0 if is_done else round(disk), round(rss),
                              0.0 if is_done else round(seconds, 1), is_done))
    return costs


# ---------------------------------------------------------------- the calibration (each stage in a fresh process)

def _child(stage: str, runs: tuple[str, ...], args: dict, conn) -> None:
    """One stage's calibration in a spawned process: its imports timed, then `runs` in turn ("cold": sample A
    with nothing cached, "a" and "b": samples A and B once caches are warm), each with the tree's peak RSS.
    Sends a dict, or an error line."""
    import os

    import psutil

    try:
        from capsprep.pipeline.tools.peak_rss import PeakRSS

        t_start = time.perf_counter()  # the stage's own imports (a fresh process's start-up: `_startup_s`)

        if stage == "tracks":
            from capsprep.pipeline.config import TracksConfig
            from capsprep.pipeline.devkit import door
            from capsprep.pipeline.stages.tracks import run_tracks
        elif stage == "states":
            from capsprep.pipeline.config import StatesConfig
            from capsprep.pipeline.stages.states import run_states
        else:
            from capsprep.pipeline.config import RenderConfig
            from capsprep.pipeline.stages.render import run_render
        res: dict = {"import_s": time.perf_counter() - t_start}
        a, b = Path(args["a"]), Path(args["b"])
        dataroot, version, split = Path(args["dataroot"]), args["version"], args["split"]

        def run(out: Path) -> dict:
            if stage == "tracks":
                only = args["sample_a"] if out == a else args["sample_b"]
                return run_tracks(dataroot, version, out, split, TracksConfig(), overwrite=True, only=only)
            if stage == "states":
                return run_states(out, split, StatesConfig(), overwrite=True, stats_split=split)
            return run_render(dataroot, out, split, RenderConfig(), workers=args["workers"], overwrite=True,
                              progress=False)

        if "cold_b" in runs:  # drawing a map imports the devkit's map API first: once per process, not per map
            from capsprep.pipeline.devkit import door

            t = time.perf_counter()
            door.map_api()
            res["map_import_s"] = time.perf_counter() - t
        if "rows" in runs:  # in a process of its own: what reading them leaves in the allocator stays there
            res["rows_bytes"] = _rows_bytes(b, split)
            runs = tuple(r for r in runs if r != "rows")
        if "group" in runs:  # states on a whole row group, what it holds at any larger size: weighed, not timed
            g = _repeated_tracks(b, split, ROW_GROUP)
            with PeakRSS(os.getpid()) as peak:
                run_states(g, split, StatesConfig(), overwrite=True, stats_split=split)
            res["rss_group"], res["n_group"] = peak.peak, ROW_GROUP
            shutil.rmtree(g)
            runs = tuple(r for r in runs if r != "group")
        if stage == "tracks":  # the devkit's own load, timed and weighed alone: ours to tell, not to shrink
            t, before = time.perf_counter(), psutil.Process().memory_info().rss
            door.open_nuscenes(dataroot, version)
            res["load_s"], res["load_rss"] = time.perf_counter() - t, psutil.Process().memory_info().rss - before
        for name in runs:
            out = b if name in ("b", "cold_b") else a  # "a2": sample A again, in the same process
            cache = "cache" if stage == "tracks" else "map_cache"
            if name == "b" and stage != "states":  # B starts from what A built: the index, the map rasters
                shutil.copytree(a / cache, b / cache, dirs_exist_ok=True)
            if name == "a" and stage == "render" and (b / cache).is_dir():  # what the cold run on B drew
                shutil.copytree(b / cache, a / cache, dirs_exist_ok=True)
            with PeakRSS(os.getpid()) as peak:
                t = time.perf_counter()
                if name == "cold_b":  # the map drawn alone first, weighed: what a forked map builder adds
                    from capsprep.pipeline.stages import render

                    res["rss_before_draw"] = psutil.Process().memory_info().rss
                    with PeakRSS(os.getpid()) as draw:
                        render.load_maps(dataroot, [args["map"]], RenderConfig(), out, progress=False)
                    res["rss_draw"] = draw.peak
                run(out)
                took = time.perf_counter() - t
            # a run repeated: its fastest time (the others waited on something else), its largest peak
            res[f"t_{name}"] = min(took, res.get(f"t_{name}", took))
            res[f"rss_{name}"] = max(peak.peak, res.get(f"rss_{name}", 0))
            if stage == "render" and name == "a":  # sample A is one shard, rendered in this process
                from capsprep.pipeline.maps import tiles
                from capsprep.pipeline.stages import render

                px = render.loaded_map(args["map"]).pixels
                res["tiles_a"] = len(tiles._CACHE)
                res["tile_bytes"] = tiles.TILE * tiles.TILE * px.shape[2]
                res["map_tiles"] = -(-px.shape[0] // tiles.TILE) * -(-px.shape[1] // tiles.TILE)
        conn.send(res)
    except CapsprepError as e:
        conn.send({"error": str(e)})
    except Exception as e:  # noqa: BLE001 - the parent turns it into one line
        conn.send({"error": f"{stage} calibration failed: {type(e).__name__}: {e}"})
    finally:
        conn.close()


ROWS_WEIGHED = 32_768  # rows of the states table whose weight in render's process is measured


def _repeated(src: Path, dst: Path, rows: int) -> int:
    """Write the table at `src` repeated to `rows` rows at `dst` (a new folder), in row groups as a stage writes
    them: a sample's table grown to the size whose cost is weighed. Returns the rows written."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(src)
    dst.parent.mkdir(parents=True)
    whole = pa.concat_tables([table] * -(-rows // max(1, table.num_rows))).slice(0, rows)
    pq.write_table(whole, dst, row_group_size=ROW_GROUP)
    return whole.num_rows


def _repeated_tracks(b: Path, split: str, rows: int) -> Path:
    """An OUT beside B whose tracks table is B's repeated to `rows` rows (states streams its input a row group at
    a time: one whole group is what it holds at any size)."""
    from capsprep.pipeline.store import layout

    g = b.parent / "group"
    _repeated(layout.table(b, "tracks", split), layout.table(g, "tracks", split), rows)
    return g


def _rows_bytes(b: Path, split: str) -> float:
    """What render's process holds per row of its states table (`render.read_rows`: the arrays, each row's map name,
    and what reading the file leaves in the allocator), in bytes: sample B's table repeated to ROWS_WEIGHED rows,
    read as a run reads its split, its RSS before and after. Forked workers count it again, so a whole split
    weighs it once per process."""
    import gc

    import psutil

    from capsprep.pipeline.stages import render
    from capsprep.pipeline.store import layout

    src = layout.table(b, "states", split)
    big = b / "rows-weighed" / src.name
    n = _repeated(src, big, ROWS_WEIGHED)
    gc.collect()
    before = psutil.Process().memory_info().rss
    rows = render.read_rows(big, split, b)
    grown = psutil.Process().memory_info().rss - before
    del rows
    shutil.rmtree(big.parent)
    return max(0.0, grown / n)


def _run_child(stage: str, runs: tuple[str, ...], args: dict) -> dict:
    ctx = mp.get_context("spawn")  # a fresh interpreter: the imports and memory a stage's own process has
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(stage, runs, args, child))
    proc.start()
    child.close()
    try:
        res = parent.recv()
    except EOFError:
        res = {"error": f"{stage} calibration ended without a result (exit {proc.exitcode})"}
    proc.join()
    if "error" in res:
        raise CapsprepError(res["error"])
    return res


def _bytes_under(*paths: Path) -> int:
    return sum(f.stat().st_size for p in paths if p.exists() for f in ([p] if p.is_file() else p.rglob("*"))
               if f.is_file())


def _startup_s() -> float:
    """A stage process's start-up before its stage's imports: the interpreter and the CLI, as `make preprocess`
    starts each stage (the spawned calibration process's own bootstrap is no stage's: 0.6 s more)."""
    import subprocess
    import sys

    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import capsprep.pipeline.cli"], check=True)
    return time.perf_counter() - t


def _states_process_s(dataroot: Path, version: str, split: str, out: Path) -> float:
    """`capsprep states` on the tracks in `out`, run as make preprocess runs it: in a process of its own,
    start-up, imports and exit included (they are nearly all of its time at this size). Twice, the faster
    kept: a busy moment of the machine only ever adds time."""
    import subprocess
    import sys

    cmd = [sys.executable, "-c", "import sys; from capsprep.pipeline.cli import main; sys.exit(main())",
           "states", "--dataroot", str(dataroot), "--version", version, "--out", str(out), "--split", split,
           "--stats-split", split, "--overwrite"]
    times = []
    for _ in range(2):
        t = time.perf_counter()
        proc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        times.append(time.perf_counter() - t)
        if proc.returncode:
            lines = proc.stderr.decode(errors="replace").strip().splitlines()
            raise CapsprepError(f"states calibration failed: {lines[-1] if lines else f'exit {proc.returncode}'}")
    return min(times)


def calibrate(dataroot: Path, version: str, split: str, sample: list[str], workers: int, shard_samples: int,
              map_name: str) -> dict:
    """Runs tracks, states and render on two samples of `split` (prefixes of `sample`, all on the map
    `map_name`) in a temporary folder."""
    from capsprep.pipeline.store import layout

    n1, n2 = sample_sizes(len(sample), workers, shard_samples)
    t0 = time.perf_counter()
    startup = _startup_s()
    with tempfile.TemporaryDirectory(prefix="capsprep-plan-") as tmp:
        a, b = Path(tmp) / "a", Path(tmp) / "b"
        args = {"dataroot": str(dataroot), "version": version, "split": split, "a": str(a), "b": str(b),
                "sample_a": sample[:n1], "sample_b": sample[:n2], "workers": workers, "map": map_name}
        stages: dict[str, dict] = {}
        rss: dict[str, tuple[int, int]] = {}
        for stage in STAGES:
            if stage == "render":
                # a later split's render opens the rasters that the first one drew: cold and warm in two
                # processes; cold on sample B, whose shards are forked to the workers as a split's are (they
                # inherit what drawing the map left in the parent)
                cold = _run_child(stage, ("cold_b",), args)
                map_import_s = cold["map_import_s"]
                draw = {"rss_before_draw": cold["rss_before_draw"], "rss_draw": cold["rss_draw"]}
                # B in a process of its own, as a split's run forks its workers from a process that rendered
                # nothing yet (they inherit what it holds); A, then A again, in another
                r = {**_run_child(stage, ("a", "a2"), args), "rss_cold": cold["rss_cold_b"]}
                warm_b = _run_child(stage, ("b",), args)
                r["rows_bytes"] = _run_child(stage, ("rows",), args)["rows_bytes"]
                # a process's first render pays its lazy imports and first calls (A, then A again): each
                # split's, not the map's; what the cold run takes beyond that and B is drawing the map
                first = max(0.0, r["t_a"] - r["t_a2"])
                r["t_b"], r["rss_b"] = max(0.0, warm_b["t_b"] - first), warm_b["rss_b"]
                r["import_s"] = cold["import_s"] + first
                render_again_rss = r["rss_a2"]
                r["t_a"] = r["t_a2"]
                r["t_cold"] = r["t_a"] + max(0.0, cold["t_cold_b"] - r["t_b"] - first)
            else:
                # states takes milliseconds on a sample: its slope is timed thrice, the fastest kept
                r = _run_child(stage, ("cold", *(("a", "b") * (3 if stage == "states" else 1)),
                                       *(("group",) if stage == "states" else ())), args)
            rss[stage] = (r["rss_a"], r["rss_b"])
            cold_rss = r["rss_cold"]
            if stage == "tracks":
                import pyarrow.parquet as pq

                na, nb = (pq.read_metadata(layout.table(o, "tracks", split)).num_rows for o in (a, b))
            out_path = {"tracks": lambda o: layout.table(o, "tracks", split),
                        "states": lambda o: layout.table(o, "states", split),
                        "render": lambda o: layout.store(o, "render", split)}[stage]
            index = [layout.store_index(o, "render", split) for o in (a, b)] if stage == "render" else [None, None]
            size_a, size_b = (_bytes_under(out_path(o), *([i] if i else [])) for o, i in zip((a, b), index))
            xa, xb = (n1, n2) if stage == "tracks" else (na, nb)
            stages[stage] = {
                "import_s": startup + r["import_s"], "load_s": r.get("load_s", 0.0), "load_rss": r.get("load_rss", 0),
                "seconds": dataclasses.asdict(Line.through(xa, r["t_a"], xb, r["t_b"])),
                "bytes": dataclasses.asdict(Line.through(xa, size_a, xb, size_b)),
                # states' memory: through A and a whole row group (B's rows repeated), the most it holds
                "rss": dataclasses.asdict(Line.through(xa, r["rss_a"], r["n_group"], r["rss_group"]) if "n_group" in r
                                          else Line.through(xa, r["rss_a"], xb, r["rss_b"])),
                "once_s": max(0.0, r["t_cold"] - r["t_a"])}
        # states: the cost per entry from its runs timed inside one process; what a process pays beyond them
        # (start-up, imports, the first run's lazy ones, exit) from the command run whole on sample A
        per = stages["states"]["seconds"]["per"]
        whole = _states_process_s(dataroot, version, split, a)
        stages["states"]["seconds"] = {"fixed": 0.0, "per": per}
        stages["states"]["import_s"] = max(0.0, whole - per * na)
        stages["tracks"]["index_s"] = stages["tracks"]["once_s"]
        stages["tracks"]["index_bytes"] = _bytes_under(a / "cache")
        stages["render"]["map_build_s"] = stages["render"]["once_s"]
        stages["render"]["map_import_s"] = map_import_s
        stages["render"].update(draw)
        stages["render"]["map_cache_bytes"] = _bytes_under(a / "map_cache")
        # render streams: its memory is the shards in flight with these workers, whatever the split's size;
        # drawing a map's raster takes more, once, in the split that draws it
        stages["render"]["rss"] = {"fixed": max(rss["render"]), "per": 0.0}
        stages["render"]["rss_single"], stages["render"]["rss_forked"] = rss["render"]
        stages["render"]["rss_again"] = render_again_rss
        stages["render"].update({k: r[k] for k in ("tiles_a", "tile_bytes", "map_tiles", "rows_bytes")})
        stages["render"]["build_rss"] = cold_rss
    return {"split": split, "n": [n1, n2], "n_render": [na, nb], "kept": nb, "workers": workers,
            "shard_samples": shard_samples, "stages": stages, "seconds": time.perf_counter() - t0}


# ---------------------------------------------------------------- the shell: what to plan, and the plan

def _scene_maps(dataroot: Path, version: str) -> dict[str, str]:
    """scene name -> map location, from the scene and log tables alone (small even for trainval)."""
    from capsprep.pipeline.devkit import door

    logs = {lg["token"]: lg["location"] for lg in door.read_json(dataroot / version / "log.json", "log table")}
    return {sc["name"]: logs.get(sc["log_token"], "") for sc in door.read_json(dataroot / version / "scene.json",
                                                                                 "scene table")}


def _split_scenes(dataroot: Path, version: str, split: str) -> dict[str, list[str]]:
    """scene name -> its entries in `split`, in the split's order."""
    from capsprep.pipeline.devkit import door

    entries = set(door.challenge_entries(split, dataroot))
    per_scene = door.read_json(dataroot / "maps" / "prediction" / "prediction_scenes.json", "prediction split file")
    return {name: [e for e in es if e in entries] for name, es in per_scene.items() if any(e in entries for e in es)}


def _done(out: Path, split: str, stage: str) -> bool:
    from capsprep.pipeline.store import layout

    if stage == "render":
        return layout.store_index(out, "render", split).is_file() and layout.store(out, "render", split).is_dir()
    return layout.table(out, stage, split).is_file()


def plan(dataroot: Path, version: str, out: Path, splits: list[str], workers: int = 1,
         shard_samples: int = 256) -> dict:
    """The plan of make preprocess for `splits` (in that order): {"costs": [Cost], "calibration": {...} | None}."""
    from capsprep.pipeline.devkit import door
    from capsprep.pipeline.splits import check_split
    from capsprep.pipeline.store import layout

    door.check_dataroot(dataroot, version)
    for s in splits:
        check_split(version, s)
    scene_map = _scene_maps(dataroot, version)
    scenes = {s: _split_scenes(dataroot, version, s) for s in splits}
    entries = {s: sum(len(v) for v in scenes[s].values()) for s in splits}
    maps_of = {s: sorted({scene_map.get(n, "") for n in scenes[s]} - {""}) for s in splits}
    map_bytes = {m: (dataroot / "maps" / "expansion" / f"{m}.json").stat().st_size
                 for ms in maps_of.values() for m in ms if (dataroot / "maps" / "expansion" / f"{m}.json").is_file()}
    done = {(s, st): _done(out, s, st) for s in splits for st in STAGES}
    if all(done.values()):
        return {"costs": [Cost(s, st, entries[s], 0, 0, 0.0, True) for st in STAGES for s in splits],
                "calibration": None}
    # the sample: the biggest split's entries on its most used map, scene by scene
    big = max(splits, key=lambda s: entries[s])
    by_map: dict[str, list[str]] = {}
    for name, es in scenes[big].items():
        by_map.setdefault(scene_map.get(name, ""), []).extend(es)
    cal_map = max(by_map, key=lambda m: len(by_map[m]))
    cal = calibrate(dataroot, version, big, by_map[cal_map], workers, shard_samples, cal_map)
    cal["map"] = cal_map
    cache = layout.map_cache(out)  # a map already drawn there (any key: close enough for a plan) is not built again
    cal["maps_cached"] = sorted({p.name.rsplit("-", 1)[0] for p in cache.glob("*.json")}) if cache.is_dir() else []
    return {"costs": estimate(cal, entries, maps_of, map_bytes, done), "calibration": cal}


def free_bytes(out: Path) -> int:
    """Free bytes on the filesystem that holds (or will hold) `out`."""
    p = Path(out).resolve()
    while not p.exists():
        p = p.parent
    return shutil.disk_usage(p).free


def disk_problem(need: int, free: int, out: Path) -> str | None:
    """The one line that refuses a run whose outputs do not fit (None when they do)."""
    if need <= free:
        return None
    return (f"the plan needs {need / 1e9:.2f} GB in {out} and {free / 1e9:.2f} GB is free there: free some space "
            f"or choose another --out")


def to_json(costs: list[Cost]) -> str:
    return json.dumps([dataclasses.asdict(c) for c in costs], indent=1)


def _size(b: float) -> str:
    for unit, k in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if b >= k:
            return f"{b / k:.1f} {unit}"
    return f"{b:.0f} B"


def _duration(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min" if s < 7200 else f"{s / 3600:.1f} h"


def format_plan(result: dict, free: int, where: Path) -> str:
    """The plan as a table and a total line, for people."""
    costs, cal = result["costs"], result["calibration"]
    lines = [f"{'split':<11}{'stage':<8}{'entries':>9}{'disk':>10}{'peak RSS':>10}{'time':>9}"]
    for c in costs:
        lines.append(f"{c.split:<11}{c.stage:<8}{c.entries:>9,}{_size(c.disk_bytes):>10}{_size(c.peak_rss_bytes):>10}"
                     f"{'done' if c.done else _duration(c.seconds):>9}")
    need = sum(c.disk_bytes for c in costs)
    peak = max((c.peak_rss_bytes for c in costs if not c.done), default=0)
    lines.append(f"total: {_size(need)} on disk ({_size(free)} free at {where}), peak {_size(peak)} of memory, "
                 f"about {_duration(sum(c.seconds for c in costs))}")
    if cal is not None:
        t = cal["stages"]["tracks"]
        lines.append(f"of which the devkit's tables (tracks, baselines): {_size(t['load_rss'])} and "
                     f"{t['load_s']:.0f} s to load, per process: the devkit's own, not ours to shrink")
        lines.insert(0, f"plan: calibrated on {cal['n'][0]} and {cal['n'][1]} entries of {cal['split']} "
                        f"({cal['map']}, {cal['workers']} render worker(s)) in {cal['seconds']:.0f} s")
    else:
        lines.insert(0, "plan: every stage's output is already in OUT: nothing to build")
    return "\n".join(lines)
