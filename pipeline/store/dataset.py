"""Which dataset an output folder belongs to: outputs of two datasets or versions never mix.

The first stage that writes an output into OUT records the dataset in OUT/dataset.json, after that output:
its version and a digest of its tables' content (the dataroot's path too, for information). Every stage that
reads a dataroot refuses an OUT that records another dataset, with one line saying what to do. A copy or a
move of the same dataroot is the same dataset. (The Makefile gives each non-embedded dataset its own OUT and
RUN, so `make` never meets this.)
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store import layout, location

TABLES = ("sample", "sample_annotation", "instance", "scene", "log", "category")  # what the stages read of a version
_DIGESTS: dict = {}  # (the tables' paths and stat stamps) -> digest, once per process


def slug(dataroot, version: str) -> str:
    """A folder name for a dataset, e.g. 'nuscenes-v1.0-mini' (suggested as its own --out)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "-", f"{Path(dataroot).resolve().name}-{version}")


def _files(dataroot, version: str) -> list[Path]:
    return [Path(dataroot) / version / f"{t}.json" for t in TABLES]


def tables_stamp(dataroot, version: str) -> list:
    """Each table's (size, mtime_ns): where the record's path and stamp are this dataroot's, the tables are the
    ones hashed then, and no stage pays for hashing hundreds of MB again."""
    return [[f.stat().st_size, f.stat().st_mtime_ns] if f.is_file() else None for f in _files(dataroot, version)]


def tables_digest(dataroot, version: str) -> str:
    """A digest of the content of the version's tables that the stages read: the dataset's identity (a copy or a
    moved dataroot has the same one). Hashed once per process for the same files on disk."""
    from capsprep.pipeline.store.parquet import file_digest

    files = _files(dataroot, version)
    key = tuple((str(f.resolve()), *((f.stat().st_mtime_ns, f.stat().st_size) if f.is_file() else ())) for f in files)
    if key not in _DIGESTS:
        _DIGESTS[key] = file_digest(*files)  # trainval's tables are hundreds of MB: read once
    return _DIGESTS[key]


def _record(out) -> dict | None:
    path = layout.dataset_marker(out)
    if not location.is_file(path):
        return None
    try:
        have = json.loads(location.read_text(path))
    except ValueError:
        return None
    return have if isinstance(have, dict) else None


def recorded(out) -> dict:
    """What OUT's dataset.json records of the dataroot and version ({} where there is none yet)."""
    have = _record(out) or {}
    return {k: have[k] for k in ("dataroot", "version") if isinstance(have.get(k), str)}


def check(out, dataroot, version: str | None) -> bool:
    """Refuse an OUT that belongs to another dataset; True when it is already this one's. version None: the
    version OUT records. The identity is the tables' content (a record made before it was: the dataroot's
    path). Reads only: the CLI calls it before it takes the stage's lock, so a refused run writes nothing."""
    have = _record(out)
    if have is None:
        return False
    version = have.get("version") if version is None else version
    here = str(Path(dataroot).resolve())
    if "tables_sha" in have:
        try:
            unchanged = have.get("dataroot") == here and have.get("tables_stamp") == tables_stamp(dataroot, version)
            same = version == have.get("version") and (
                unchanged or tables_digest(dataroot, version) == have["tables_sha"])
        except OSError:  # a table missing here: not the recorded dataset (the stage says what is missing)
            same = False
    else:
        same = (have.get("dataroot"), have.get("version")) == (here, version)
    if not same and have.get("dataroot") == here and version == have.get("version"):
        # the same place, other tables: the dataroot was written again there (`make synth` after a change of the
        # embedded data's generator or its config): every output in OUT is of the tables before
        raise CapsprepError(
            f"{out} holds outputs of {here}'s tables as they were before it was written again ({version}'s tables "
            f"differ now): remove {out} (`make clean` for the embedded data) to make them anew, or pass --out "
            f"data/processed-{slug(dataroot, version)}")
    if not same:
        raise CapsprepError(
            f"{out} holds outputs of another dataset ({have.get('dataroot')}, {have.get('version')}), not of "
            f"{here} ({version}), whose tables differ: pass --out data/processed-{slug(dataroot, version)} (or "
            f"remove {out})")
    return True


def claim(out, dataroot, version: str) -> None:
    """Record the dataset as OUT's (a stage calls it once its first output is written), or refuse if OUT already
    belongs to another one."""
    if check(out, dataroot, version):
        return
    want = {"dataroot": str(Path(dataroot).resolve()), "version": version,
            "tables_sha": tables_digest(dataroot, version), "tables_stamp": tables_stamp(dataroot, version)}
    location.put_bytes(layout.dataset_marker(out), (json.dumps(want, indent=2) + "\n").encode())
