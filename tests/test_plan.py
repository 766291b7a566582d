"""`capsprep plan`: each stage's cost told before the work, from a calibration on a sample.

The estimates are checked against the real run (every stage in its own process, as `make
preprocess` runs them) on the embedded data; the arithmetic that turns a calibration into a plan is
checked on its own.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from capsprep.pipeline.cli import cli
from capsprep.pipeline.tools import plan as planner
from capsprep.pipeline.tools.peak_rss import PeakRSS
from tests.cli import capsprep

BIN = Path(sys.executable).parent
FIELDS = {"split", "stage", "entries", "disk_bytes", "peak_rss_bytes", "seconds", "done"}


def _cal(**over) -> dict:
    line = {"fixed": 1.0, "per": 0.01}
    stages = {s: {"import_s": 2.0, "load_s": 0.0, "seconds": line, "bytes": {"fixed": 100.0, "per": 10.0},
                  "rss": {"fixed": 1e8, "per": 1e3}, "once_s": 0.0} for s in planner.STAGES}
    stages["tracks"].update(load_s=3.0, index_s=5.0, index_bytes=1000)
    # render's memory: sample A in one process, B over 2 forked workers
    stages["render"].update(map_build_s=4.0, map_import_s=0.5, map_cache_bytes=2000, build_rss=3e8,
                            rss_before_draw=0.5e8, rss_draw=1e8,
                            rss={"fixed": 2e8, "per": 0.0}, rss_single=1e8, rss_forked=2e8)
    return {"n": [100, 300], "n_render": [50, 150], "kept": 150, "map": "m1", "workers": 2, "shard_samples": 100,
            "stages": stages, **over}


def test_a_line_through_two_measured_points_splits_once_from_per_sample():
    line = planner.Line.through(100, 3.0, 300, 7.0)
    assert (line.fixed, line.per) == pytest.approx((1.0, 0.02))
    assert line.at(1000) == pytest.approx(21.0)
    assert planner.Line.through(100, 5.0, 300, 4.0).per == 0.0  # noise never makes a cost shrink with size


def test_calibration_samples_are_render_shards_per_worker_and_never_more_than_the_split():
    assert planner.sample_sizes(10_000, 2, 256) == (256, 1536)  # A: one shard; B: 3 per worker
    assert planner.sample_sizes(900, 2, 256) == (256, 900)
    n1, n2 = planner.sample_sizes(5, 1, 256)
    assert 1 <= n1 < n2 == 5


def test_the_first_split_pays_the_index_and_each_map_once_and_done_stages_cost_nothing():
    entries = {"train": 1000, "train_val": 400, "val": 500}
    maps_of = {"train": ["m1", "m2"], "train_val": ["m1"], "val": ["m1", "m3"]}
    costs = planner.estimate(_cal(), entries, maps_of, {"m1": 10, "m2": 20, "m3": 5},
                             {("train_val", "states"): True})
    by = {(c.split, c.stage): c for c in costs}
    assert [c.stage for c in costs] == ["tracks"] * 3 + ["states"] * 3 + ["render"] * 3
    # tracks: imports + the devkit's tables every time, the annotation index only in the first split
    assert by["train", "tracks"].seconds == pytest.approx(2 + 3 + 5 + 1 + 0.01 * 1000)
    assert by["val", "tracks"].seconds == pytest.approx(2 + 3 + 1 + 0.01 * 500)
    assert by["train", "tracks"].disk_bytes == 100 + 10 * 1000 + 1000
    # later stages run on the entries tracks keeps (150 of 300 in the calibration)
    assert by["val", "states"].seconds == pytest.approx(2 + 1 + 0.01 * 250)
    # render: train draws m1 and m2 (1x and 2x the calibrated map's file), val only m3; train_val none; a split
    # that draws a map imports the devkit's map API first, once. On 2 workers m1 and m2 are drawn at once: the
    # longer one's time; memory: a builder per map, each with its map's drawing (the calibrated one's 0.5e8
    # scaled by the map's file), or the render after them, whichever is more
    assert by["train", "render"].seconds == pytest.approx(2 + 1 + 0.01 * 500 + 4.0 * 2 + 0.5)
    assert by["train_val", "render"].seconds == pytest.approx(2 + 1 + 0.01 * 200)
    assert by["val", "render"].seconds == pytest.approx(2 + 1 + 0.01 * 250 + 4.0 * 0.5 + 0.5)
    assert by["train", "render"].peak_rss_bytes == pytest.approx(max(2e8, 0.5e8 * 2 + 0.5e8 * (2 + 1)))
    assert by["train_val", "render"].peak_rss_bytes == pytest.approx(2e8)
    # on one worker they are drawn one after the other
    one_worker = {(c.split, c.stage): c for c in planner.estimate(_cal(workers=1), entries, maps_of,
                                                                  {"m1": 10, "m2": 20, "m3": 5}, {})}
    assert one_worker["train", "render"].seconds == pytest.approx(2 + 1 + 0.01 * 500 + 4.0 * 3 + 0.5)
    assert one_worker["train", "render"].peak_rss_bytes == pytest.approx(1e8 + (3e8 - 1e8) * 2)  # m2's, the biggest
    # a split of one shard renders in the process itself: no worker is forked
    costs = planner.estimate(_cal(maps_cached=["m1"]), {"val": 150}, {"val": ["m1"]}, {"m1": 10}, {})
    one, = [c for c in costs if c.stage == "render"]
    assert one.peak_rss_bytes == pytest.approx(1e8)
    # tracks and states hold a row group: their memory grows with the entries up to a group's, then stays
    assert by["train", "tracks"].peak_rss_bytes > by["train_val", "tracks"].peak_rss_bytes
    big = {(c.split, c.stage): c for c in planner.estimate(_cal(), {"train": 100_000, "val": 20_000}, {}, {}, {})}
    assert big["train", "tracks"].peak_rss_bytes == big["val", "tracks"].peak_rss_bytes == 1e8 + 1e3 * planner.ROW_GROUP
    assert by["train_val", "states"].done and by["train_val", "states"].disk_bytes == 0
    assert by["train_val", "states"].seconds == 0.0


def test_the_split_s_rows_weigh_in_the_parent_and_again_in_each_process_it_forks():
    cal = _cal(maps_cached=["m1"])
    cal["stages"]["render"]["rows_bytes"] = 1000.0  # per row of the states table
    entries = {"train": 2000, "val": 150}  # 1000 and 75 rows kept; sample B had 150, sample A 50
    by = {c.split: c for c in planner.estimate(cal, entries, {"train": ["m1"], "val": ["m1"]}, {"m1": 10}, {})
          if c.stage == "render"}
    plain = {c.split: c for c in planner.estimate(_cal(maps_cached=["m1"]), entries, {"train": ["m1"], "val": ["m1"]},
                                                  {"m1": 10}, {}) if c.stage == "render"}
    # 1000 rows on 2 forked workers: 850 more than B's, held by 3 processes; 75 rows is one shard, in the process
    assert by["train"].peak_rss_bytes - plain["train"].peak_rss_bytes == pytest.approx(1000.0 * 850 * 3)
    assert by["val"].peak_rss_bytes - plain["val"].peak_rss_bytes == pytest.approx(1000.0 * (75 - 50))
    # a split that draws maps on the workers: the parent holds its rows when it forks the builders
    draws = planner.estimate(cal | {"maps_cached": []}, {"train": 2000}, {"train": ["m1", "m2"]},
                             {"m1": 10, "m2": 10}, {})
    built, = [c for c in draws if c.stage == "render"]
    assert built.peak_rss_bytes == pytest.approx(0.5e8 * 2 + 1000.0 * 1000 * 3 + 0.5e8 * 2)


def test_each_rendering_process_of_a_long_split_adds_the_map_tiles_that_sample_a_did_not_decode():
    from capsprep.pipeline.maps.tiles import CACHE_TILES

    tiles = {"tiles_a": 3, "tile_bytes": 1e6, "map_tiles": 10}  # sample A held 3 of its map's 10 tiles

    def render_rss(maps: list[str], n: int, with_tiles: bool = True) -> float:
        c = _cal(maps_cached=["m1", "m2"])
        if with_tiles:
            c["stages"]["render"].update(tiles)
        costs = planner.estimate(c, {"val": n}, {"val": maps}, {"m1": 10, "m2": 20}, {})
        return next(x.peak_rss_bytes for x in costs if x.stage == "render")

    # one map of 10 tiles, one process (one shard): the 7 tiles that sample A did not hold
    assert render_rss(["m1"], 50) - render_rss(["m1"], 50, False) == pytest.approx(7e6)
    # two forked workers, each with its own cache, over a map twice the calibrated one's file: 20 tiles more
    assert render_rss(["m1", "m2"], 1000) - render_rss(["m1", "m2"], 1000, False) == pytest.approx(2 * 27e6)
    # however many maps, a process keeps at most the cache's tiles
    tiles["map_tiles"] = 1000
    assert render_rss(["m1"], 1000) - render_rss(["m1"], 1000, False) == pytest.approx(2 * (CACHE_TILES - 3) * 1e6)


def test_a_run_that_does_not_fit_the_disk_is_refused_in_one_line_with_the_numbers():
    assert planner.disk_problem(10, 20, Path("out")) is None
    line = planner.disk_problem(3_000_000_000, 1_000_000_000, Path("out"))
    assert "\n" not in line and "3.00 GB" in line and "1.00 GB" in line and "out" in line


@pytest.fixture(scope="module")
def planned(synth_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("plan-out")
    res = CliRunner().invoke(cli, ["plan", "--dataroot", str(synth_root), "--out", str(out), "--json",
                                   "--workers", "2"])  # as the real run below renders
    assert res.exit_code == 0, res.output
    return out, json.loads(res.output)


@pytest.mark.slow  # 18 s: the calibration (the arithmetic's fast siblings: the tests above; the CLI's: below)
def test_plan_json_is_one_object_per_split_and_stage_and_builds_nothing(planned, synth_root):
    out, costs = planned
    assert [(c["split"], c["stage"]) for c in costs] == [(s, st) for st in planner.STAGES
                                                         for s in ("train", "train_val", "val")]
    assert all(set(c) == FIELDS for c in costs)
    entries = ast.literal_eval(Path(synth_root, ".summary").read_text())["entries_per_split"]
    assert {c["split"]: c["entries"] for c in costs} == {s: entries[s] for s in ("train", "train_val", "val")}
    assert all(c["seconds"] > 0 and c["disk_bytes"] > 0 and c["peak_rss_bytes"] > 50e6 for c in costs)
    assert not any(Path(out).iterdir())  # the calibration ran elsewhere: OUT is as it was


def test_a_plan_that_needs_more_disk_than_is_free_refuses_in_one_line(synth_root, tmp_path, monkeypatch):
    monkeypatch.setattr(planner, "free_bytes", lambda out: 1000)
    monkeypatch.setattr(planner, "plan", lambda *a, **k: {"costs": [planner.Cost("train", "tracks", 1, 5000, 1, 1.0)],
                                                         "calibration": None})
    res = capsprep("plan", "--dataroot", synth_root, "--out", tmp_path / "o", "--require-disk")
    assert res.returncode != 0 and "Traceback" not in res.stderr
    line, = res.stderr.splitlines()
    assert line.startswith("capsprep: error: the plan needs") and "free there" in line


@pytest.mark.slow
def test_the_plan_is_within_a_quarter_of_the_real_run_on_the_embedded_data(planned, synth_root, tmp_path):
    """Every stage as make preprocess runs it, each in its own process: disk and memory within 25 % per split
    and stage, the whole run's time within 25 % and each stage's within a factor of 2 (the faster of two
    runs)."""
    _, costs = planned
    real: dict = {}
    # the whole run twice, each from an empty OUT, and each stage's faster time kept: a slow moment of the
    # machine only ever adds time, so the faster of two runs is the nearer to the stage's own cost
    for run in range(2):
        out = tmp_path / f"out{run}"
        env = {**os.environ, "CAPSPREP_DATAROOT": str(synth_root), "CAPSPREP_OUT": str(out)}
        for stage in planner.STAGES:
            for split in ("train", "train_val", "val"):
                before = sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) if out.exists() else 0
                t = time.perf_counter()
                proc = subprocess.Popen([str(BIN / "capsprep"), stage, "--split", split,
                                         *(["--workers", "2"] if stage == "render" else [])], env=env,
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                with PeakRSS(proc.pid) as peak:
                    assert proc.wait() == 0
                seconds = time.perf_counter() - t
                if run:
                    first = real[split, stage]["seconds"]
                    real[split, stage].update(seconds=min(first, seconds), spread=abs(first - seconds))
                else:
                    real[split, stage] = {"seconds": seconds, "peak_rss_bytes": peak.peak, "disk_bytes": sum(
                        f.stat().st_size for f in out.rglob("*") if f.is_file()) - before}
    for c in costs:
        r = real[c["split"], c["stage"]]
        for key in ("disk_bytes", "peak_rss_bytes"):
            assert c[key] == pytest.approx(r[key], rel=0.25), (c, r)
    # time: the whole run within 25 %, widened by how far the run's two times were apart (the plan cannot be
    # nearer the run than the run is to itself); each stage within a factor of 2, which a missing or doubled
    # term breaks and noise does not. A stage of three ~1 s processes, nearly all start-up, moves by a third
    # from one run to the next on a busy machine (CI: states planned 1.8 s against 2.46 s run, and 3.0 s
    # against 2.21 s), so its ±25 % is measured where it means something: at v1.0-trainval's size, in
    # docs/benchmarks.md (make bench-scale)
    est = {stage: sum(c["seconds"] for c in costs if c["stage"] == stage) for stage in planner.STAGES}
    real_s = {stage: sum(r["seconds"] for (_, st), r in real.items() if st == stage) for stage in planner.STAGES}
    spread = sum(r["spread"] for r in real.values())
    assert sum(est.values()) == pytest.approx(sum(real_s.values()), rel=0.25, abs=0.5 + spread), (est, real_s)
    for stage in planner.STAGES:
        assert 0.5 <= est[stage] / real_s[stage] <= 2.0, (stage, est, real_s)
