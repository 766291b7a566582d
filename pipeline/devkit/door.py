"""The single door to nuscenes-devkit: tables, maps and splits, with bad input turned into one line.

Everything the devkit would answer with an AssertionError or a KeyError deep inside is checked
here first, so that a user sees what to fix ("dataroot X has no folder v1.0-trainval").
"""

from __future__ import annotations

import contextlib
import gc
import io
import json
from pathlib import Path

from capsprep.pipeline.errors import CapsprepError

TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
          "sample_annotation", "sample_data", "scene", "sensor", "visibility")
MAP_NAMES = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")


def check_dataroot(dataroot: Path, version: str) -> None:
    dataroot = Path(dataroot)
    if not dataroot.is_dir():
        raise CapsprepError(f"dataroot {dataroot} does not exist (run `capsprep synth` or pass --dataroot)")
    vdir = dataroot / version
    if not vdir.is_dir():
        found = sorted(p.name for p in dataroot.glob("v1.0-*") if p.is_dir())
        raise CapsprepError(f"dataroot {dataroot} has no version folder {version!r} "
                            f"(found: {', '.join(found) or 'none'}); pass --version")
    missing = [t for t in TABLES if not (vdir / f"{t}.json").is_file()]
    if missing:
        raise CapsprepError(f"{vdir} lacks tables: {', '.join(missing)}")


# What no stage reads: the sensor rig's records. In v1.0-trainval they are 2.6 M sample_data and as many
# ego poses, most of the devkit's load time and memory; every stage works from annotations, scenes and logs.
SENSOR_TABLES = ("sample_data", "ego_pose", "calibrated_sensor", "sensor")
_OPENED: dict[tuple, object] = {}  # one devkit object per (dataroot, version, tables on disk) per process


def _table_stamp(vdir: Path) -> tuple:
    return tuple((t, st.st_mtime_ns, st.st_size) for t in TABLES for st in [(vdir / f"{t}.json").stat()])


def _devkit_class(sensors: bool):
    from nuscenes import NuScenes

    class LargestFirst(NuScenes):
        """The devkit's NuScenes, its own loading and indexing, with its tables parsed largest first, and without
        the sensor tables unless `sensors`: the devkit has no option for either, so its table loader is
        overridden.

        json.load holds a table's whole text beside the records it parses. In the devkit's order the largest
        table, sample_annotation, comes when nearly every other table is loaded already, so its text (~140 MB at
        850 scenes, ~0.6 GB for nuScenes trainval) was every stage's peak beyond the tables. Largest first, each
        text sits beside only the tables larger than itself."""

        def __load_table__(self, table_name):
            if not sensors and table_name in SENSOR_TABLES:
                return []
            ahead = self.__dict__.setdefault("_ahead", None)
            if ahead is None:
                root = Path(self.table_root)
                names = [t for t in TABLES if (sensors or t not in SENSOR_TABLES) and (root / f"{t}.json").is_file()]
                names.sort(key=lambda t: -(root / f"{t}.json").stat().st_size)
                self._ahead = ahead = {t: NuScenes.__load_table__(self, t) for t in names}
            return ahead.pop(table_name) if table_name in ahead else NuScenes.__load_table__(self, table_name)

    return LargestFirst


def open_nuscenes(dataroot: Path, version: str, sensors: bool = False):
    """The devkit's NuScenes, loaded quietly; malformed tables become a CapsprepError.

    sensors=False (every stage): sample_data, ego_pose, calibrated_sensor and sensor stay empty. Opened
    once per process for the same tables on disk, so stages run in one process share the load."""
    check_dataroot(dataroot, version)
    key = (str(Path(dataroot).resolve()), version, sensors, _table_stamp(Path(dataroot) / version))
    if key in _OPENED:
        return _OPENED[key]
    cls = _devkit_class(sensors)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            nusc = cls(version=version, dataroot=str(dataroot), verbose=False)
    except json.JSONDecodeError as e:
        raise CapsprepError(f"a table in {Path(dataroot) / version} is not valid JSON: {e}") from None
    except (AssertionError, KeyError, TypeError, ValueError) as e:
        raise CapsprepError(f"the devkit could not load {Path(dataroot) / version}: {type(e).__name__}: {e}") from None
    if _OPENED:  # the dataset before, frozen below: collectable again once it is dropped
        gc.unfreeze()
    _OPENED.clear()  # keep one: a process moves from dataset to dataset (tests), never back and forth
    _OPENED[key] = nusc
    # The tables stay alive as long as the process uses them: frozen, the cyclic GC stops walking their
    # millions of records on every full collection (tracks train at 850 scenes: 1.74 -> 0.51 s).
    gc.freeze()
    return nusc


@contextlib.contextmanager
def reading_tables(dataroot: Path, version: str):
    """Around code that follows the devkit's records from one table to another: a token that names no record
    (the devkit's `get` raises KeyError) or a record without a field is a malformed table, said in one line."""
    try:
        yield
    except (KeyError, TypeError, AttributeError) as e:
        what = f"names no record or field {e}" if isinstance(e, KeyError) else f"{type(e).__name__}: {str(e)[:80]}"
        raise CapsprepError(f"a record in {Path(dataroot) / version} refers to what is not there ({what}): the "
                            f"tables are malformed") from None


def read_json(path: Path, what: str, missing_hint: str = ""):
    """Parse a JSON input file; a missing or malformed file becomes one CapsprepError naming it."""
    if not path.is_file():
        raise CapsprepError(f"{what} {path} is missing{missing_hint}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CapsprepError(f"{what} {path} is not valid JSON: {e}") from None


def challenge_entries(split: str, dataroot: Path) -> list[str]:
    """`get_prediction_challenge_split`, after checking that the split file exists and parses."""
    path = Path(dataroot) / "maps" / "prediction" / "prediction_scenes.json"
    obj = read_json(path, "prediction split file")
    if not isinstance(obj, dict) or not all(isinstance(v, list) for v in obj.values()):
        raise CapsprepError(f"prediction split file {path} must map scene names to lists of entries")
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split

    try:
        return get_prediction_challenge_split(split, str(dataroot))
    except ValueError as e:
        raise CapsprepError(str(e)) from None


def map_api():
    """The devkit's NuScenesMap class (its import is a second of scipy, shapely and matplotlib, once per process)."""
    from nuscenes.map_expansion.map_api import NuScenesMap

    return NuScenesMap


def open_map(dataroot: Path, map_name: str):
    """The devkit's NuScenesMap, after checking the map-expansion JSON."""
    if map_name not in MAP_NAMES:
        raise CapsprepError(f"unknown map {map_name!r}; nuScenes maps are {', '.join(MAP_NAMES)}")
    path = Path(dataroot) / "maps" / "expansion" / f"{map_name}.json"
    if not path.is_file():  # existence only: the devkit parses it next, and its errors are caught below
        raise CapsprepError(f"map expansion file {path} is missing (map expansion pack v1.3)")
    try:
        return map_api()(dataroot=str(dataroot), map_name=map_name)
    except json.JSONDecodeError as e:
        raise CapsprepError(f"map expansion file {path} is not valid JSON: {e}") from None
    except KeyError as e:
        raise CapsprepError(f"map expansion file {path} lacks {e} (needs the v1.3 schema)") from None
    except Exception as e:  # the devkit raises bare Exception for old versions
        raise CapsprepError(f"map expansion file {path}: {e}") from None
