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
