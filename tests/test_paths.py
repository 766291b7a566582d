"""A name taken from data or the environment is joined under its root by one function, which refuses what would
leave it; a number from the environment is an integer in range."""

from __future__ import annotations

from pathlib import Path

import pytest

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.paths import env_int, join_under


@pytest.mark.parametrize("name", ["a/../../x", "..", "/etc/passwd", "", "a//b", "./a", "a\\..\\b", "a\0b"])
def test_a_name_that_could_leave_its_root_is_refused(name):
    with pytest.raises(CapsprepError, match="refused"):
        join_under(Path("/r"), name, "object")


def test_a_plain_name_is_joined_part_by_part():
    assert join_under(Path("/r"), "sub/best.pt", "object") == Path("/r/sub/best.pt")


def test_an_environment_number_is_an_integer_in_range(monkeypatch):
    assert env_int("CAPSPREP_TEST_N", 3) == 3
    monkeypatch.setenv("CAPSPREP_TEST_N", "7")
    assert env_int("CAPSPREP_TEST_N", 3) == 7
    for bad, says in (("x", "not an integer"), ("-1", "outside 0"), (str(1 << 40), "outside 0")):
        monkeypatch.setenv("CAPSPREP_TEST_N", bad)
        with pytest.raises(CapsprepError, match=says):
            env_int("CAPSPREP_TEST_N", 3)


def _url_options():
    import click

    from capsprep.pipeline.cli import cli as capsprep_cli
    from capsprep.train.cli import cli as capstrain_cli
    from tests import cli

    for group, main in ((capsprep_cli, cli.capsprep), (capstrain_cli, cli.capstrain)):
        for name, cmd in group.commands.items():
            for p in cmd.params:
                if isinstance(p, click.Option) and p.type.name == "PATH|URL":
                    yield pytest.param(main, name, p.opts[0], id=f"{name}-{p.opts[0]}")


@pytest.mark.parametrize("main, command, option", list(_url_options()))
def test_every_option_that_takes_a_url_refuses_a_web_server_in_one_line(main, command, option):
    r = main(command, option, "https://example.org/data")
    assert r.returncode == 2 and "not a store capsprep can list and write" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_a_name_read_from_a_bucket_is_joined_under_its_prefix_or_refused():
    from capsprep.pipeline.store import location

    assert location.join_read("s3://b/p/render/val.zarr", "v/abc", "prefix") == "s3://b/p/render/val.zarr/v/abc"
    with pytest.raises(CapsprepError, match="not a plain relative name"):
        location.join_read("s3://b/p/render/val.zarr", "../../../other/v/abc", "the version prefix in its manifest")
