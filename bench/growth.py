"""`make bench-scale`: how each stage's time, memory and disk grow with the data.

At each size (scenes of `capsprep synth --full`: four city-sized maps, nuScenes' split shares) it runs
what a user runs, each stage in a fresh process as `make preprocess` does, and measures:
- wall time and samples/s;
- the peak RSS of the stage's process tree (`pipeline/tools/peak_rss.py`: render's workers included);
- the bytes each stage adds to OUT, per sample;
- the devkit's own table load, alone (what no stage of ours can shrink);
- `capsprep plan` beforehand, and each estimate's error against the run it planned.
Then the growth exponent of each stage: the log-log slope of time against entries over the sizes.
At the largest size a render of train on 2 workers is killed halfway and resumed, and the store is
compared with an uninterrupted one, byte for byte.

    python -m bench.growth [--sizes 60,240,850] [--work DIR] [--no-epoch] [--no-kill]
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import click

from capsprep.pipeline.tools.peak_rss import PeakRSS

BIN = Path(sys.executable).parent
STAGES = ("tracks", "states", "render")
SPLITS = ("train", "train_val", "val")


def bytes_under(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) if path.exists() else 0


def measure(cmd: list[str], env: dict | None = None, log=None) -> dict:
    """Runs cmd; its wall time, the peak RSS of its tree, its exit status."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env={**os.environ, **(env or {})}, stdout=log or subprocess.DEVNULL,
                            stderr=subprocess.STDOUT if log else subprocess.DEVNULL)
    with PeakRSS(proc.pid) as peak:
        rc = proc.wait()
    if rc != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({rc})")
    return {"seconds": time.perf_counter() - t0, "peak_rss": peak.peak}


def slope(xs: list[float], ys: list[float]) -> float:
    """Least-squares slope of log y against log x: 1 is linear."""
    lx, ly = [math.log(x) for x in xs], [math.log(max(y, 1e-9)) for y in ys]
    mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
    spread = sum((a - mx) ** 2 for a in lx)
    if spread == 0:  # the same entries at every size (a split of one scene at small sizes): no slope to tell
        return math.nan
    return sum((a - mx) * (b - my) for a, b in zip(lx, ly)) / spread


DEVKIT_LOAD = """
import json, resource, sys, time, psutil
from pathlib import Path
from capsprep.pipeline.devkit import door
before = psutil.Process().memory_info().rss
t = time.perf_counter()
nusc = door.open_nuscenes(Path(sys.argv[1]), "v1.0-trainval")
seconds, tables = time.perf_counter() - t, psutil.Process().memory_info().rss - before
# the load's own peak, the process whole (as a stage's peak is): json.load holds the largest table's text beside
# its records, which every process that opens the devkit pays once
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
from nuscenes.prediction import PredictHelper
import tracemalloc
tracemalloc.start()
helper_object = PredictHelper(nusc)  # the baselines stage's: the devkit's own index over every annotation
# traced, not RSS: right after the load the helper reuses the memory that parsing the JSON freed, so RSS
# showed 3-5 MB where the helper holds 29 MB at 850 scenes, and baselines' growth looked like ours
helper = tracemalloc.get_traced_memory()[0]
print(json.dumps({"seconds": seconds, "rss": tables, "peak_rss": peak, "helper_rss": helper}))
"""


LOADER_EPOCH = """
import sys
import capsprep
n = sum(len(b.states) for b in capsprep.batches(sys.argv[1], "train", batch_size=64))
print(n)
"""
FIT_SAMPLES = 1024


def run_size(scenes: int, work: Path, epoch: bool, log, city: bool = True) -> dict:
    """Every measurement at one size; the dataroot is made once and kept in `work` (city: synth --full's four
    city-sized maps; else the embedded default's two small ones)."""
    dataroot, out = work / f"d{scenes}", work / f"o{scenes}"
    if not (dataroot / "SYNTH.json").is_file():
        subprocess.run([str(BIN / "capsprep"), "synth", str(dataroot), "--scenes", str(scenes), "--overwrite",
                        *(["--full"] if city else [])], check=True, stdout=log, stderr=subprocess.STDOUT)
    if (out / "dataset.json").is_file():
        shutil.rmtree(out)  # ours, from an earlier run of this benchmark
    env = {"CAPSPREP_DATAROOT": str(dataroot), "CAPSPREP_OUT": str(out), "CAPSPREP_VERSION": "v1.0-trainval"}
    cap = [str(BIN / "capsprep")]
    rec: dict = {"scenes": scenes, "rows": []}
    load = subprocess.run([sys.executable, "-c", DEVKIT_LOAD, str(dataroot)], check=True, capture_output=True,
                          text=True)
    rec["devkit"] = json.loads(load.stdout.strip().splitlines()[-1])
    t = time.perf_counter()
    plan = subprocess.run([*cap, "plan", "--json", "--workers", "2"], env={**os.environ, **env}, check=True,
                          capture_output=True, text=True)
    rec["plan"] = {"seconds": time.perf_counter() - t, "costs": json.loads(plan.stdout)}

    def row(stage: str, split: str, m: dict, entries: int, samples: int, added: int, **extra) -> None:
        rec["rows"].append({"stage": stage, "split": split, "entries": entries, "samples": samples,
                            "seconds": m["seconds"], "peak_rss": m["peak_rss"], "bytes": added, **extra})
        print(f"  {scenes:>4} scenes {stage:<12} {split:<10} {samples:>7} samples {m['seconds']:7.1f} s "
              f"{m['peak_rss'] / 1e6:7.0f} MB {added / max(1, samples):8.0f} B/sample", flush=True)

    entries = {c["split"]: c["entries"] for c in rec["plan"]["costs"]}
    import pyarrow.parquet as pq

    for stage in STAGES:
        for split in SPLITS:
            before = bytes_under(out)
            args = [*cap, stage, "--split", split] + (["--workers", "2"] if stage == "render" else [])
            m = measure(args, env, log)
            n = pq.read_metadata(out / "tracks" / f"{split}.parquet").num_rows
            row(stage, split, m, entries[split], entries[split] if stage == "tracks" else n,
                bytes_under(out) - before)
    n_train = pq.read_metadata(out / "tracks" / "train.parquet").num_rows
    n_val = pq.read_metadata(out / "tracks" / "val.parquet").num_rows
    # render again with the map caches built: the per-sample work alone, on 1 and 2 workers
    for w in (1, 2):
        m = measure([*cap, "render", "--split", "train", "--workers", str(w), "--overwrite"], env, log)
        row(f"render w{w}", "train", m, entries["train"], n_train, 0)
    m = measure([*cap, "verify", "--split", "train"], env, log)
    row("verify", "train", m, entries["train"], n_train, 0)
    before = bytes_under(out)
    m = measure([*cap, "baselines", "--split", "val"], env, log)
    row("baselines", "val", m, entries["val"], n_val, bytes_under(out) - before)
    # the trainer's stream: one shuffled epoch of the whole train split through our loader, maps included
    m = measure([sys.executable, "-c", LOADER_EPOCH, str(out)], env, log)
    row("loader epoch", "train", m, entries["train"], n_train, 0)
    if epoch:  # training proper: FIT_SAMPLES of train per epoch (the quick profile runs ~15 samples/s on 2 cores),
        # validated on the whole train_val, which grows with the size
        run = work / f"run{scenes}"
        if run.exists() and (run / "config.json").is_file():
            shutil.rmtree(run)  # ours, from an earlier run of this benchmark
        m = measure([str(BIN / "capstrain"), "fit", "--profile", "quick", "--epochs", "1", "--out", str(out),
                     "--run-dir", str(run), "--max-train-samples", str(FIT_SAMPLES)], env, log)
        row("fit epoch", "train", m, entries["train"], min(FIT_SAMPLES, n_train), 0,
            val_samples=pq.read_metadata(out / "tracks" / "train_val.parquet").num_rows)
    return rec


def kill_and_resume(scenes: int, work: Path, log) -> dict:
    """render train on 2 workers killed at half its shards, resumed; compared with the uninterrupted store."""
    out = work / f"o{scenes}"
    env = {"CAPSPREP_DATAROOT": str(work / f"d{scenes}"), "CAPSPREP_OUT": str(out)}
    cap = [str(BIN / "capsprep"), "render", "--split", "train", "--workers", "2"]
    whole = work / "whole.zarr"
    shutil.rmtree(whole, ignore_errors=True)
    shutil.copytree(out / "render" / "train.zarr", whole)
    shutil.copy2(out / "render" / "train.index.parquet", work / "whole.index.parquet")
    shutil.rmtree(out / "render" / "train.zarr")
    (out / "render" / "train.index.parquet").unlink()
    shards = math.ceil(pq_rows(out / "states" / "train.parquet") / 256)
    proc = subprocess.Popen(cap, env={**os.environ, **env}, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    committed = out / "render" / ".train.zarr.partial" / ".committed"  # a shard counts iff its marker is there
    t0 = time.perf_counter()
    while proc.poll() is None:
        done = len(list(committed.glob("*"))) if committed.is_dir() else 0
        if done >= shards // 2:
            os.killpg(proc.pid, signal.SIGKILL)
            break
        time.sleep(0.2)
    proc.wait()
    killed_at = time.perf_counter() - t0
    m = measure(cap, env, log)
    same = _same_store(whole, out / "render" / "train.zarr")
    return {"shards": shards, "killed_after_s": killed_at, "resumed_s": m["seconds"], "identical": same}


def pq_rows(path: Path) -> int:
    import pyarrow.parquet as pq

    return pq.read_metadata(path).num_rows


def _same_store(a: Path, b: Path) -> bool:
    """Every chunk file equal, and the metadata equal but for the store's id (a fresh uuid per build)."""
    fa = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    fb = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    if fa != fb:
        return False
    for rel in fa:
        x, y = (a / rel).read_bytes(), (b / rel).read_bytes()
        if rel.name == "zarr.json":
            x, y = (json.loads(v) for v in (x, y))
            for d in (x, y):
                d.get("attributes", {}).pop("store_id", None)
        if x != y:
            return False
    return True


def report(recs: list[dict], kill: dict | None, machine: str) -> str:
    """The table, the slopes, the memory bound and the plan's errors, as markdown."""
    lines = [f"Machine: {machine}.", "",
             "| scenes | stage | split | entries | samples | time (s) | samples/s | peak RSS (MB) | bytes/sample |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in recs:
        for x in r["rows"]:
            lines.append(f"| {r['scenes']} | {x['stage']} | {x['split']} | {x['entries']:,} | {x['samples']:,} | "
                         f"{x['seconds']:.1f} | {x['samples'] / x['seconds']:,.0f} | {x['peak_rss'] / 1e6:,.0f} | "
                         f"{x['bytes'] / max(1, x['samples']):,.0f} |")
    lines += ["", "| stage | split | slope of time vs entries | peak RSS, largest / smallest | "
                  "beyond the devkit's load (MB, smallest to largest) | bytes/sample, largest / smallest |",
              "|---|---|---|---|---|---|"]
    first, last = recs[0], recs[-1]
    for x in first["rows"]:
        pts = [next(y for y in r["rows"] if (y["stage"], y["split"]) == (x["stage"], x["split"])) for r in recs]
        k = slope([p["entries"] for p in pts], [p["seconds"] for p in pts])
        ks = "–" if math.isnan(k) else f"{k:.2f}"
        lo, hi = pts[0], pts[-1]
        tables = x["stage"] in ("tracks", "baselines")

        def devkit(r, stage=x["stage"]):  # the devkit's own memory in that stage: its load's peak, the process
            # whole (its tables, the text it parsed them from, the interpreter), + PredictHelper in baselines
            return r["devkit"]["peak_rss"] + (r["devkit"].get("helper_rss", 0) if stage == "baselines" else 0)

        if tables:  # a ratio of a few MB says little, and one at or under the load none: both sizes in MB
            lo_mb, hi_mb = (lo["peak_rss"] - devkit(first)) / 1e6, (hi["peak_rss"] - devkit(last)) / 1e6
            ratio = f"{hi_mb / lo_mb:.2f}x" if lo_mb >= 1 and hi_mb >= 1 else "within the load"
            beyond = f"{ratio} ({lo_mb:+,.0f} to {hi_mb:+,.0f} MB)"
        else:
            beyond = f"{hi['peak_rss'] / lo['peak_rss']:.2f}x"
        bps = [p["bytes"] / max(1, p["samples"]) for p in pts]
        lines.append(f"| {x['stage']} | {x['split']} | {ks} | {hi['peak_rss'] / lo['peak_rss']:.2f}x | {beyond} | "
                     + (f"{bps[-1] / bps[0]:.2f}x |" if bps[0] else "- |"))
    lines += ["", "The devkit's table load alone (no sensor tables), by size: " + ", ".join(
        f"{r['scenes']} scenes {r['devkit']['seconds']:.1f} s, {r['devkit']['rss'] / 1e6:,.0f} MB held, its "
        f"process peaking at {r['devkit']['peak_rss'] / 1e6:,.0f} MB"
        + (f" (+ PredictHelper {r['devkit']['helper_rss'] / 1e6:,.0f} MB)" if "helper_rss" in r["devkit"] else "")
        for r in recs)]
    lines += ["", "| scenes | plan's own time (s) | time error, worst | disk error, worst | peak RSS error, worst |",
              "|---|---|---|---|---|"]
    for r in recs:
        errs = {"seconds": [], "bytes": [], "peak_rss": []}
        for c in r["plan"]["costs"]:
            x = next(y for y in r["rows"] if (y["stage"], y["split"]) == (c["stage"], c["split"]))
            for key, est in (("seconds", c["seconds"]), ("bytes", c["disk_bytes"]), ("peak_rss", c["peak_rss_bytes"])):
                errs[key].append((est - x[key]) / max(1e-9, x[key]))
        worst = {k: max(v, key=abs) for k, v in errs.items()}
        lines.append(f"| {r['scenes']} | {r['plan']['seconds']:.1f} | {worst['seconds']:+.0%} | "
                     f"{worst['bytes']:+.0%} | {worst['peak_rss']:+.0%} |")
    if kill:
        lines += ["", f"Kill at half ({kill['shards']} shards, killed after {kill['killed_after_s']:.0f} s), "
                      f"resumed in {kill['resumed_s']:.0f} s: store identical to the uninterrupted one: "
                      f"{kill['identical']}."]
    return "\n".join(lines)


@click.command()
@click.option("--sizes", default="60,240,850", show_default=True, help="Scene counts, comma-separated.")
@click.option("--work", type=click.Path(path_type=Path), default=Path("data/bench-scale"), show_default=True,
              help="Where the dataroots (kept: synth at 850 scenes takes minutes), outputs and the report go.")
@click.option("--epoch/--no-epoch", default=True, help="One training epoch of the quick profile at each size.")
@click.option("--kill/--no-kill", default=True, help="Kill and resume a render at the largest size measured.")
@click.option("--maps", type=click.Choice(["city", "embedded"]), default="city", show_default=True,
              help="city: synth --full's four city-sized maps; embedded: the default's two small ones (tests).")
@click.option("--record", default=None, help="Also save the measurements as results/bench/NAME.json and rewrite "
                                            "docs/benchmarks.md's block of it (make bench-scale: bench-scale).")
@click.option("--merge", is_flag=True, help="Keep the other sizes already measured in WORK/growth.json (and its "
                                            "kill record) and measure only these again.")
def main(sizes: str, work: Path, epoch: bool, kill: bool, maps: str, record: str | None, merge: bool) -> None:
    from . import record as records

    at = records.commit()
    work.mkdir(parents=True, exist_ok=True)
    saved = json.loads((work / "growth.json").read_text()) if merge and (work / "growth.json").is_file() else []
    wanted = [int(s) for s in sizes.split(",")]
    recs = [r for r in saved if r["scenes"] not in wanted]
    with open(work / "bench.log", "a") as log:
        for n in wanted:
            print(f"bench-scale: {n} scenes", flush=True)
            recs = sorted([*recs, run_size(n, work, epoch, log, city=maps == "city")], key=lambda r: r["scenes"])
            (work / "growth.json").write_text(json.dumps(recs, indent=1))
        if kill:
            (work / "kill.json").write_text(json.dumps(kill_and_resume(recs[-1]["scenes"], work, log)))
    k = json.loads((work / "kill.json").read_text()) if (work / "kill.json").is_file() else None
    text = report(recs, k, records.machine())
    (work / "growth.md").write_text(text + "\n")
    print(text)
    if record:
        records.save(record, "python -m bench.growth " + " ".join(sys.argv[1:]), {"sizes": recs, "kill": k}, at)
        print("docs/benchmarks.md: rewrote " + (", ".join(records.rewrite()) or "nothing"))


if __name__ == "__main__":
    main()
