"""Advice that can be pasted as printed: every command a message suggests names the dataroot, version and OUT
in force (pipeline/store/advice.py), and following it gets the user further.

Each test works on a dataroot and an OUT that are not the defaults (the OUT's name has a space, so a
suggestion must quote it), provokes a message, runs the command that it suggests, as printed, and then
runs what failed again."""

from __future__ import annotations

import re
import shlex

import pytest

from capsprep.pipeline.errors import CapsprepError
from tests.cli import capsprep


def suggested(message: str) -> list[str]:
    """The first capsprep command that a message suggests, as the shell would split it (without `capsprep`)."""
    commands = re.findall(r"`(capsprep [^`]+)`", message)
    assert commands, f"no command suggested in: {message}"
    return shlex.split(commands[0])[1:]


def follow(message: str) -> list[str]:
    """Run what the message suggests; it must succeed."""
    words = suggested(message)
    r = capsprep(*words)
    assert r.returncode == 0, (words, r.stderr)
    return words


@pytest.fixture
def where(tiny_root, tmp_path):
    return tiny_root, tmp_path / "my out"


def test_each_stage_run_too_early_suggests_the_stage_before_it_with_the_users_dataroot_and_out(where):
    root, out = where
    mine = ["--dataroot", str(root), "--out", str(out)]
    r = capsprep("states", "--split", "val", *mine)  # no tracks yet
    assert r.returncode != 0
    assert follow(r.stderr)[:3] == ["tracks", "--split", "val"]
    r = capsprep("states", "--split", "val", *mine)  # the statistics split's tracks are missing too
    assert r.returncode == 2 and follow(r.stderr)[:3] == ["tracks", "--split", "train"]
    assert capsprep("states", "--split", "val", *mine).returncode == 0
    r = capsprep("render", "--split", "train", *mine)  # train has tracks, not states
    assert r.returncode == 2 and follow(r.stderr)[:3] == ["states", "--split", "train"]
    assert capsprep("render", "--split", "train", *mine).returncode == 0


def test_a_readers_advice_from_python_names_the_dataroot_that_out_records(where):
    from capsprep import StoreDataset, open_store, read_baselines

    root, out = where
    mine = ["--dataroot", str(root), "--out", str(out)]
    for stage, split in (("tracks", "train"), ("tracks", "val"), ("states", "val")):
        assert capsprep(stage, "--split", split, *mine).returncode == 0
    with pytest.raises(CapsprepError) as e:  # the user's own Python: no command line to take the dataroot from
        StoreDataset(out, "val", fields=("states",), batch_size=4)
    words = follow(str(e.value))
    assert words[:3] == ["render", "--split", "val"] and words[words.index("--dataroot") + 1] == str(root)
    store = open_store(out, "val")
    with pytest.raises(CapsprepError) as e:
        read_baselines(out, "val", store.store_id)
    assert follow(str(e.value))[:3] == ["baselines", "--split", "val"]
    assert set(read_baselines(out, "val", store.store_id)) == {"const_vel_heading", "physics_oracle"}


def test_a_split_that_no_version_has_or_a_missing_out_is_said_before_any_command_is_suggested(tmp_path):
    from capsprep import StoreDataset

    with pytest.raises(CapsprepError, match=r"'validation' is not a prediction-challenge split \(one of: train,"):
        StoreDataset(tmp_path, "validation", fields=("states",), batch_size=4)
    with pytest.raises(CapsprepError, match="nope is not a folder") as e:
        StoreDataset(tmp_path / "nope", "val", fields=("states",), batch_size=4)
    assert "`capsprep" not in str(e.value)


def test_a_damaged_store_suggests_the_rerun_that_mends_it(tiny_out, tmp_path):
    import shutil

    out = tmp_path / "my out"
    shutil.copytree(tiny_out, out)
    chunk = next(p for p in sorted((out / "render" / "val.zarr" / "layers").rglob("*")) if p.is_file())
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    r = capsprep("verify", "--split", "val", "--out", str(out))
    assert r.returncode != 0
    words = follow(r.stderr)
    assert words[:3] == ["render", "--split", "val"] and "--overwrite" in words and str(out) in words
    r = capsprep("verify", "--split", "val", "--out", str(out))  # further: the baselines are of the old render
    assert "shard" not in r.stderr and follow(r.stderr)[:4] == ["baselines", "--split", "val", "--dataroot"]
    assert capsprep("verify", "--split", "val", "--out", str(out)).returncode == 0


def test_no_message_spells_out_a_command_with_options_by_hand():
    """A suggestion with a split or a flag is built by advice.capsprep, so it names the options in force; a
    message that writes `capsprep render --split ...` itself would drop the user's --dataroot and --out."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    by_hand = [f"{p.relative_to(root)}:{i}" for pkg in ("pipeline", "train") for p in sorted((root / pkg).rglob("*.py"))
               for i, line in enumerate(p.read_text().splitlines(), 1)
               if re.search(r"`capsprep [a-z-]+ --", line) and not line.lstrip().startswith(("#", '"""'))]
    assert by_hand == []
