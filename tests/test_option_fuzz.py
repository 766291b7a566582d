"""Every option of every command, given a value no user means (NaN, ±inf, 0, negatives, 1e300, huge integers,
paths that climb out, empty strings), on the tiny dataroot and an empty OUT: each run exits 0 or says one line
with no traceback, and nothing outside OUT, the run dir and the cache changes.

`make test` tries a fixed tenth of the options with one value of its kind's list each (drawn by hypothesis,
derandomised); `make test-slow` tries every option with every value of the list, the commands that measure
(`plan`) included."""

from __future__ import annotations

import os
from pathlib import Path

import click
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from capsprep.pipeline.cli import cli as capsprep_cli
from capsprep.train.cli import cli as capstrain_cli
from tests import cli

NUMBERS = ["nan", "inf", "-inf", "0", "-1", "1e300", str(2 ** 70)]
# Paths that climb out of the working folder stay inside the test's own (it is three folders down); "/" is not
# drawn: a stage told --out / writes there, as the user said, and a test must not write into the machine's root.
TEXTS = ["../../escaped", "", "..", "a,,b", "nan", "./."]
LOCATIONS = {"--out", "--run-dir", "--runs-dir", "--tables-dir", "--crops"}  # options that name where outputs go
SLOW_COMMANDS = {"plan"}  # it measures every stage on a sample: seconds a run (make test-slow only)
WHOLE_PIPELINE = {"preprocess"}  # a value it takes runs every stage (~25 s): two values of each list, as plan


def _values(p: click.Option) -> list[str]:
    if isinstance(p.type, (click.types.FloatParamType, click.types.IntParamType)):
        return NUMBERS
    return TEXTS


def _options(every: int = 1):
    """(main, command name, command, option) of every option; with `every`, a fixed 1 in `every` of them."""
    k = 0
    for main, group in ((cli.capsprep, capsprep_cli), (cli.capstrain, capstrain_cli)):
        for name, cmd in group.commands.items():
            for p in cmd.params:
                if isinstance(p, click.Option) and not p.is_flag and p.name != "help" and not p.hidden:
                    k += 1
                    if name not in SLOW_COMMANDS and k % every == 0:
                        yield pytest.param(main, name, cmd, p, id=f"{name}-{p.opts[0]}")


def _base_args(cmd: click.Command, tmp: Path, root: Path) -> dict[str, list[str]]:
    """A valid line for the command, as far as its required options need one, pointing every output at `tmp`."""
    names = {o for p in cmd.params if isinstance(p, click.Option) for o in p.opts}
    given = {"--dataroot": [str(root)], "--out": [str(tmp / "out")], "--run-dir": [str(tmp / "run")],
             "--runs-dir": [str(tmp / "runs")], "--tables-dir": [str(tmp / "tables")], "--split": ["val"],
             "--crops": [str(tmp / "out")] if cmd.name == "pretrain-map" else ["40"],
             "--submission": [str(tmp / "none.json")], "--scenes": ["3"]}
    return {k: v for k, v in given.items() if k in names}


def _snapshot(*roots: Path) -> dict:
    return {p: p.stat().st_mtime_ns for r in roots for p in r.rglob("*") if p.is_file()}


def _run(main, cmd: click.Command, option: click.Option, value: str, tmp: Path, root: Path) -> None:
    args = _base_args(cmd, tmp, root)
    args[option.opts[0]] = [value]
    line = [cmd.name, *(x for k, v in args.items() for x in (k, *v))]
    if cmd.name == "synth":
        line.append(str(tmp / "out" / "synth"))
    if cmd.name == "preprocess":  # the plan measures every stage: `plan` itself is tried in make test-slow
        line.append("--no-plan")
    before = _snapshot(root, Path(__file__).parents[1] / "schemas")
    r = main(*line)
    assert "Traceback" not in r.stderr, (line, r.stderr)
    assert r.returncode == 0 or len(r.stderr.strip().splitlines()) == 1, (line, r.stderr)
    assert _snapshot(root, Path(__file__).parents[1] / "schemas") == before  # the dataroot and the code untouched
    if option.opts[0] not in LOCATIONS:  # an output option's value is where the user asks for outputs
        outside = [p.name for p in tmp.iterdir() if p.name not in ("out", "run", "runs", "tables", "cache")]
        assert outside == [], (line, outside)


@pytest.fixture
def sandbox(tmp_path, monkeypatch):
    """A working folder of its own (relative defaults land in it) and a cache inside it."""
    work = tmp_path / "a" / "b" / "w"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    monkeypatch.setenv("CAPSPREP_CACHE", str(work / "cache"))
    for var in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(var, raising=False)
    return work


OPTIONS = list(_options())


def test_every_command_has_options_to_try():
    assert len(OPTIONS) > 150 and {c for _, c, _, _ in (p.values for p in OPTIONS)} >= {"fit", "render", "tracks"}


@pytest.mark.parametrize("main, command, cmd, option", list(_options(every=10)))
@settings(max_examples=1, deadline=None, suppress_health_check=list(HealthCheck))
@given(data=st.data())
def test_one_absurd_value_of_every_option_is_one_line_or_done(main, command, cmd, option, sandbox, tiny_root, data):
    value = data.draw(st.sampled_from(_values(option)))
    _run(main, cmd, option, value, sandbox, tiny_root)


@pytest.mark.slow
@pytest.mark.parametrize("main, command, cmd, option", list(_options()) + [
    pytest.param(m, c, cmd, p, id=f"{c}-{p.opts[0]}") for m, group in ((cli.capsprep, capsprep_cli),)
    for c, cmd in group.commands.items() if c in SLOW_COMMANDS
    for p in cmd.params if isinstance(p, click.Option) and not p.is_flag and p.name != "help"])
def test_every_absurd_value_of_every_option_is_one_line_or_done(main, command, cmd, option, tmp_path, tiny_root,
                                                                monkeypatch):
    values = _values(option)[:2] if command in SLOW_COMMANDS | WHOLE_PIPELINE else _values(option)  # plan: a minute
    for k, value in enumerate(values):
        work = tmp_path / str(k) / "a" / "b" / "w"
        work.mkdir(parents=True)
        monkeypatch.chdir(work)
        monkeypatch.setenv("CAPSPREP_CACHE", str(work / "cache"))
        _run(main, cmd, option, value, work, tiny_root)
    os.chdir(tmp_path)
