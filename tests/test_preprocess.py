"""A newcomer's commands: `capsprep preprocess`, the whole pipeline in one command, outside the checkout too; one
split per `--split` for every other command; `--help` in pipeline order; `capstrain summary` of the profile that
`fit` trains."""

from __future__ import annotations

import re
from pathlib import Path

import click
import pytest
import zarr

from capsprep.pipeline.cli import cli as capsprep_cli
from capsprep.pipeline.config import RenderConfig
from capsprep.train.cli import cli as capstrain_cli
from tests.cli import capsprep, capstrain


def _files(out):
    """Each output file's bytes (the run's lock files aside)."""
    return {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file() and ".locks" not in p.parts}


@pytest.mark.slow  # seven stage processes: ~25 s
def test_preprocess_runs_every_stage_of_each_split_with_the_options_given_and_a_rerun_changes_nothing(
        tiny_root, tmp_path):
    out = tmp_path / "out"
    r = capsprep("preprocess", "--dataroot", tiny_root, "--out", out, "--split", "val", "--no-plan",
                 "--extent-m", "15", "--future-s", "4")
    assert r.returncode == 0, r.stderr
    # val's three stages, and train's tracks: its statistics standardise val's states
    for path in ("tracks/val.parquet", "tracks/train.parquet", "states/val.parquet", "render/val.zarr"):
        assert (out / path).exists(), path
    assert not (out / "states" / "train.parquet").exists() and not (out / "render" / "train.zarr").exists()
    attrs = zarr.open_group(out / "render" / "val.zarr", mode="r").attrs
    assert attrs["config"]["extent_m"] == 15.0 and attrs["dims"]["F"] == 8  # the options reached their stages
    before = _files(out)
    again = capsprep("preprocess", "--dataroot", tiny_root, "--out", out, "--split", "val", "--no-plan",
                     "--extent-m", "15", "--future-s", "4")
    assert again.returncode == 0 and _files(out) == before


def test_preprocess_refuses_a_config_before_any_work(tiny_root, tmp_path):
    out = tmp_path / "out"
    r = capsprep("preprocess", "--dataroot", tiny_root, "--out", out, "--split", "val", "--no-plan",
                 "--layers", "lane,no_such_layer")
    assert r.returncode == 2 and "unknown layer" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = capsprep("preprocess", "--dataroot", tiny_root, "--out", out, "--split", "no_such_split")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.slow
def test_preprocess_stops_at_a_stage_that_fails(tiny_root, tmp_path):
    out = tmp_path / "out"
    assert capsprep("preprocess", "--dataroot", tiny_root, "--out", out, "--split", "val", "--no-plan").returncode == 0
    # render's store was made with the default extent: another without --overwrite is refused by render, which stops it
    r = capsprep("preprocess", "--dataroot", tiny_root, "--out", out, "--split", "val", "--no-plan", "--extent-m", "15")
    assert r.returncode != 0
    assert zarr.open_group(out / "render" / "val.zarr", mode="r").attrs["config"]["extent_m"] == RenderConfig().extent_m


@pytest.mark.parametrize("main, line", [
    (capsprep, ["tracks", "--split", "train", "--split", "val"]),
    (capsprep, ["render", "--split", "val", "--split", "val"]),
    (capsprep, ["trajectory-sets", "--split", "train", "--split", "val"]),
    (capstrain, ["eval", "--split", "val", "--split", "train_val"]),
])
def test_a_command_of_one_split_refuses_a_repeated_split_in_one_line_that_says_what_runs_several(main, line, tmp_path):
    r = main(*line, "--out", tmp_path / "out")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "given 2 times" in r.stderr and "`capsprep preprocess` takes several (--split A --split B)" in r.stderr
    assert not (tmp_path / "out").exists()


def test_help_lists_the_commands_in_pipeline_order_and_an_alias_once():
    names = capsprep_cli.list_commands(click.Context(capsprep_cli))
    assert names.index("tracks") < names.index("states") < names.index("render") < names.index("baselines")
    assert "raster" not in names and "input-representation" in names  # the alias is input-representation's
    assert "preprocess" in names and "preprocess" in capsprep("--help").stdout
    assert capstrain_cli.list_commands(click.Context(capstrain_cli))  # the trainer's group is left as it is


def test_summary_describes_the_profile_fit_trains_by_default_and_another_on_request():
    quick, paper = capstrain("summary"), capstrain("summary", "--profile", "paper")
    assert quick.returncode == paper.returncode == 0
    assert "(profile quick, maps_of last)" in quick.stdout and "(profile paper, maps_of all)" in paper.stdout
    assert "maps_of all" in capstrain("summary", "--maps-of", "all").stdout  # an option still overrides it
    readme = next(line for line in (Path(__file__).parents[1] / "README.md").read_text().splitlines()
                  if line.startswith("capstrain summary "))  # its comment gives the counts: they are these
    assert readme.split("#")[0].split()[1:] == ["summary", "--profile", "paper"]
    encoder, whole = re.search(r"encoder ([\d,]+), whole model ([\d,]+)", readme).groups()
    assert f"map encoder {encoder}; whole model {whole} " in paper.stdout
    # quick reads all seven layers of a default store, the paper profile five: two more input channels
    counts = [int(re.search(r"map encoder ([\d,]+)", r.stdout).group(1).replace(",", "")) for r in (quick, paper)]
    assert counts[0] > counts[1]

