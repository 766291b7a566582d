"""Which dataset an output folder belongs to: outputs of two dataroots or versions never mix.

The first stage that writes into OUT records the dataroot and version in OUT/dataset.json; every
stage that reads a dataroot refuses an OUT that records another one, with one line saying what to
do. (The Makefile gives each non-embedded dataset its own OUT and RUN, so `make` never meets this.)
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store import layout, location


def slug(dataroot, version: str) -> str:
    """A folder name for a dataset, e.g. 'nuscenes-v1.0-mini' (suggested as its own --out)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "-", f"{Path(dataroot).resolve().name}-{version}")


def check(out, dataroot, version: str | None) -> bool:
    """Refuse an OUT that belongs to another (dataroot, version); True when it is already this one's.
    version None: compare the dataroot only. Reads only: the CLI calls it before it takes the stage's
    lock, so a refused run writes nothing."""
    want = {"dataroot": str(Path(dataroot).resolve()), "version": version}
    path = layout.dataset_marker(out)
    if not location.is_file(path):
        return False
    try:
        have = json.loads(location.read_text(path))
    except ValueError:
        return False
    if version is None:
        want["version"] = have.get("version")
    if have != want:
        raise CapsprepError(
            f"{out} holds outputs of {have.get('dataroot')} ({have.get('version')}), not of {want['dataroot']} "
            f"({want['version']}): pass --out data/processed-{slug(dataroot, want['version'])} (or remove {out})")
    return True


def recorded(out) -> dict:
    """What OUT's dataset.json records ({"dataroot": ..., "version": ...}), or {} where there is none yet."""
    path = layout.dataset_marker(out)
    if not location.is_file(path):
        return {}
    try:
        have = json.loads(location.read_text(path))
    except ValueError:
        return {}
    return {k: have[k] for k in ("dataroot", "version") if isinstance(have, dict) and isinstance(have.get(k), str)}


def claim(out, dataroot, version: str) -> None:
    """Record (dataroot, version) as OUT's dataset, or refuse if OUT already belongs to another one."""
    want = {"dataroot": str(Path(dataroot).resolve()), "version": version}
    path = layout.dataset_marker(out)
    if check(out, dataroot, version):
        return
    location.put_bytes(path, (json.dumps(want, indent=2) + "\n").encode())
