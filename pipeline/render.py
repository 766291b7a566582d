"""Stage 3 shell: render every sample's chunks into a sharded Zarr v3 store + a Parquet index.

Atomicity and resumption:
- the store is built in `render/.<split>.zarr.partial/`; the previous complete store stays
  readable at `render/<split>.zarr` until the new one is finished and renamed over it;
- each shard is written by one worker into a private temporary array and committed by renaming
  its shard files into the partial store, then renaming a marker into `.committed/`: a shard
  counts iff its marker exists, so a killed run (even kill -9) resumes shard by shard and a
  half-committed shard is simply rewritten;
- the index is written last.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import shutil
import time
import uuid
from pathlib import Path

import numpy as np
import pandas as pd
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec

import schemas

from . import __version__, dataset, store
from .config import RenderConfig
from .errors import CapsprepError, located
from .mapcheck import MAP_ISSUES, map_issue
from .raster import render_chunk

ARRAYS = ("states", "target", "history_len", "origin", "issue", "layers")  # commit order: layers last
_MAPS: dict = {}  # map name -> ((dataroot, layers), MapIndex), built once per process, inherited by forks


def store_path(out, split: str) -> Path:
    return Path(out) / "render" / f"{split}.zarr"


def index_path(out, split: str) -> Path:
    return Path(out) / "render" / f"{split}.index.parquet"


def partial_path(out, split: str) -> Path:
    return Path(out) / "render" / f".{split}.zarr.partial"


def load_maps(dataroot, names: list[str], layers: tuple[str, ...], progress: bool = True) -> None:
    """Load and index each map at most once per process (forked workers inherit them).

    Real map-expansion files are 50-150 MB and take the devkit seconds each, so say which and how long.
    """
    from . import nusc as door
    from .mapindex import build_map_index

    todo = [n for n in names if _MAPS.get(n, (None,))[0] != (str(Path(dataroot).resolve()), layers)]
    if not todo:
        return
    t0 = time.perf_counter()
    if progress:
        print(f"loading maps: {', '.join(todo)} ...", end="", flush=True)
    for name in todo:
        _MAPS[name] = ((str(Path(dataroot).resolve()), layers),
                       build_map_index(door.open_map(Path(dataroot), name), layers))
    if progress:
        print(f" {time.perf_counter() - t0:.1f} s", flush=True)


def _map(name: str):
    return _MAPS[name][1]


def render_sample(mi, past_xy: np.ndarray, past_yaw: np.ndarray, size_wlh: np.ndarray, cfg: RenderConfig):
    """[T, 5, P, P] layers of one sample: a chunk per observed step, centred on that step's position."""
    half = cfg.extent_m * (1.5 if cfg.rotate_to_heading else 1.0) + 1.0
    out = np.zeros((len(past_xy), len(cfg.map_layers) + 1, cfg.out_px, cfg.out_px), np.uint8)
    for t, (c, yaw) in enumerate(zip(past_xy, past_yaw)):
        if not (np.isfinite(c).all() and np.isfinite(yaw)):
            continue
        centre = (float(c[0]), float(c[1]))
        rings = [mi.query(layer, centre, half) for layer in cfg.map_layers]
        out[t] = render_chunk(rings, centre, float(yaw), (float(size_wlh[1]), float(size_wlh[0])),
                              cfg.extent_m, cfg.px_per_m, cfg.out_px, cfg.rotate_to_heading)
    return out


def _render_rows(data: dict, cfg: RenderConfig) -> dict[str, np.ndarray]:
    n = len(data["map_name"])
    layers = np.zeros((n, data["past_xy"].shape[1], len(cfg.layer_names_out), cfg.out_px, cfg.out_px), np.uint8)
    issue = np.zeros(n, np.int8)
    for k in range(n):
        mi = _map(data["map_name"][k])
        xy, yaw = data["past_xy"][k], data["past_yaw"][k]
        layers[k] = render_sample(mi, xy, yaw, data["size_wlh"][k], cfg)
        code = map_issue(layers[k], xy, yaw, mi.inside_extent(xy), int(data["history_len"][k]), cfg.min_drivable_frac)
        issue[k] = MAP_ISSUES.index(code)
    origin = np.concatenate([data["past_xy"][:, -1], data["past_yaw"][:, -1:]], axis=1)
    return {"layers": layers, "issue": issue, "origin": origin, "states": data["states"].astype(np.float32),
            "target": data["target_xy"].astype(np.float32), "history_len": data["history_len"].astype(np.int8)}


def _write_shard(task) -> tuple[int, np.ndarray]:
    """Render one shard and commit it into the partial store by renames. Returns (shard, issue codes)."""
    shard, lo, data, partial, cfg = task
    arrays = _render_rows(data, cfg)
    tmp = partial / f".tmp-shard-{shard}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        for name in ARRAYS:
            (tmp / name).mkdir(parents=True)
            shutil.copy(partial / name / "zarr.json", tmp / name / "zarr.json")
            arr = zarr.open_array(tmp / name, mode="r+", config={"write_empty_chunks": True})
            arr[lo:lo + len(arrays[name])] = arrays[name]
        for name in ARRAYS:
            key = _shard_key(partial, name, shard)
            dst = partial / name / key
            if (tmp / name / key).is_file():
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(tmp / name / key, dst)
            elif dst.exists():  # zarr skips all-fill chunks: absence means zeros
                dst.unlink()
        # The marker, created by rename, is what makes the shard count as committed.
        (tmp / "marker").write_text(str(len(arrays["issue"])))
        os.replace(tmp / "marker", partial / ".committed" / f"{shard}")
    except OSError as e:  # zarr's store errors carry no path: name the shard being written
        raise located(e, tmp) from e
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return shard, arrays["issue"]


def _shard_key(root: Path, name: str, shard: int) -> str:
    arr = zarr.open_array(root / name, mode="r")
    return arr.metadata.encode_chunk_key((shard,) + (0,) * (arr.ndim - 1))


def _create_store(path: Path, n: int, dims: dict, cfg: RenderConfig, attrs: dict) -> None:
    s = cfg.shard_samples
    t, f, p, nl = dims["T"], dims["F"], cfg.out_px, len(cfg.layer_names_out)
    group = zarr.open_group(path, mode="w", attributes=attrs)
    comp = [ZstdCodec(level=cfg.codec_level), Crc32cCodec()]  # a checksum on every chunk (and shard index)
    group.create_array("layers", shape=(n, t, nl, p, p), dtype="uint8", chunks=(1, t, nl, p, p),
                       shards=(s, t, nl, p, p), compressors=comp, fill_value=0)
    for name, shape, dtype in (("states", (t, 5), "float32"), ("target", (f, 2), "float32"),
                               ("history_len", (), "int8"), ("origin", (3,), "float64"), ("issue", (), "int8")):
        group.create_array(name, shape=(n, *shape), dtype=dtype, chunks=(s, *shape), compressors=comp, fill_value=0)


def _committed(partial: Path, n_shards: int) -> set[int]:
    return {i for i in range(n_shards) if (partial / ".committed" / str(i)).is_file()}


def run_render(dataroot, out, split: str, cfg: RenderConfig, workers: int = 1, overwrite: bool = False,
               limit_shards: int | None = None, progress: bool = True) -> dict:
    """Stage 3 for one split. `limit_shards` stops after that many new shards (to test resumption)."""
    from .states import output_path as states_path

    t0 = time.perf_counter()
    src = states_path(out, split)
    table, smeta = store.read_table(src, "states", f"capsprep states --split {split}")
    tracks_meta = smeta.get("tracks_meta", {})
    dataset.claim(out, dataroot, tracks_meta.get("version", ""))
    df_meta = {k: smeta[k] for k in ("inputs_hash", "stats", "dims")}
    inputs_hash = store.file_digest(src, extra={"config": cfg.to_dict(), "code": __version__})
    final, partial, index = store_path(out, split), partial_path(out, split), index_path(out, split)
    if final.exists() and not overwrite:
        attrs = _attrs_of(final)
        if attrs.get("inputs_hash") == inputs_hash and index.is_file():
            return {"split": split, "written": None, "path": final, "elapsed": time.perf_counter() - t0}
        if attrs.get("inputs_hash") == inputs_hash:
            raise CapsprepError(f"{index} is missing beside {final} (a run stopped while swapping them in): "
                                "pass --overwrite to render it again")
        raise CapsprepError(f"{final} was written with a different config, schema or input "
                            f"(schema v{attrs.get('schema_version')}); pass --overwrite to replace it")

    cols = {name: store.column_array(table, name) for name in
            ("past_xy", "past_yaw", "size_wlh", "history_len", "states", "target_xy")}
    meta_cols = table.select(["entry", "instance_token", "sample_token", "scene_name", "map_name"]).to_pandas()
    n = len(meta_cols)
    if n == 0:
        raise CapsprepError(f"split {split} has no samples to render")
    load_maps(dataroot, sorted(meta_cols.map_name.unique()), cfg.map_layers, progress)

    s = cfg.shard_samples
    n_shards = (n + s - 1) // s
    attrs = {"schema": "render_store", "schema_version": schemas.load_doc("render_store")["version"],
             "code_version": __version__, "config": cfg.to_dict(), "layer_names": list(cfg.layer_names_out),
             "px_per_m": cfg.px_per_m, "extent_m": cfg.extent_m, "out_px": cfg.out_px, "split": split,
             "n": n, "shard_samples": s, "stats": df_meta["stats"], "dims": df_meta["dims"],
             "map_issues": list(MAP_ISSUES), "inputs_hash": inputs_hash, "store_id": uuid.uuid4().hex,
             "codec": f"zstd level {cfg.codec_level} + crc32c", "complete": False}
    if partial.exists() and (overwrite or _attrs_of(partial).get("inputs_hash") != inputs_hash):
        shutil.rmtree(partial)
    if not partial.exists():
        partial.parent.mkdir(parents=True, exist_ok=True)
        _create_store(partial, n, df_meta["dims"], cfg, attrs)
        (partial / ".committed").mkdir()
    done = _committed(partial, n_shards)
    todo = [i for i in range(n_shards) if i not in done]
    if limit_shards is not None:
        todo = todo[:limit_shards]
    tasks = []
    mnames = meta_cols.map_name.to_numpy()
    for i in todo:
        lo, hi = i * s, min(n, (i + 1) * s)
        data = {k: v[lo:hi] for k, v in cols.items()}
        data["map_name"] = mnames[lo:hi]
        tasks.append((i, lo, data, partial, cfg))

    from tqdm import tqdm

    rendered = 0
    with tqdm(total=sum(len(t[2]["map_name"]) for t in tasks), desc=f"render {split}", unit="sample",
              disable=not progress or None) as bar:
        if workers > 1 and len(tasks) > 1:
            with mp.get_context("fork").Pool(workers) as pool:
                for _, issue in pool.imap_unordered(_write_shard, tasks):
                    bar.update(len(issue))
                    rendered += len(issue)
        else:
            for task in tasks:
                _, issue = _write_shard(task)
                bar.update(len(issue))
                rendered += len(issue)
    if len(_committed(partial, n_shards)) < n_shards:
        return {"split": split, "written": rendered, "complete": False, "path": partial,
                "elapsed": time.perf_counter() - t0}

    # All shards committed: finish the group, index it, and swap it in.
    grp = zarr.open_group(partial, mode="r+")
    issue = grp["issue"][:]
    origin = grp["origin"][:]
    grp.attrs.update({"complete": True})
    shutil.rmtree(partial / ".committed")
    idx = {"entry": meta_cols.entry.tolist(), "instance_token": meta_cols.instance_token.tolist(),
           "sample_token": meta_cols.sample_token.tolist(), "scene_name": meta_cols.scene_name.tolist(),
           "map_name": meta_cols.map_name.tolist(), "split": [split] * n,
           "x": origin[:, 0], "y": origin[:, 1], "yaw": origin[:, 2], "row": np.arange(n, dtype=np.int64),
           "shard": (np.arange(n) // s).astype(np.int32), "map_ok": issue == 0,
           "map_issue": [MAP_ISSUES[c] for c in issue]}
    tmp_index = index.with_name(f".{index.name}.partial")
    store.write_table(tmp_index, "render_index", {}, idx, {"stage": "render", "split": split,
                                                           "store_id": grp.attrs["store_id"],
                                                           "inputs_hash": inputs_hash})
    old = final.with_name(f".{final.name}.old")
    shutil.rmtree(old, ignore_errors=True)
    if final.exists():
        os.replace(final, old)
    os.replace(partial, final)
    os.replace(tmp_index, index)
    shutil.rmtree(old, ignore_errors=True)
    counts = {c: int((issue == i).sum()) for i, c in enumerate(MAP_ISSUES) if c}
    return {"split": split, "written": rendered, "complete": True, "path": final, "samples": n,
            "flagged": counts, "bytes": _du(final), "elapsed": time.perf_counter() - t0}


def _attrs_of(path: Path) -> dict:
    try:
        return dict(zarr.open_group(path, mode="r").attrs)
    except Exception:
        return {}


def _du(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def read_rows(grp: zarr.Group, name: str, lo: int, hi: int) -> np.ndarray:
    """Rows lo:hi of one array of a render store. Every chunk carries a CRC32C (and so does every
    shard index): damaged bytes raise here, named by array, shard and rows, never read as data."""
    try:
        return grp[name][lo:hi]
    except Exception as e:
        s = int(grp.attrs["shard_samples"])
        bad = lo // s
        for shard in range(lo // s, (hi - 1) // s + 1):  # which shard it was
            try:
                grp[name][max(lo, shard * s):min(hi, (shard + 1) * s)]
            except Exception:
                bad = shard
                break
        split = grp.attrs.get("split", "SPLIT")
        raise CapsprepError(f"{grp.store_path} is damaged: array {name}, shard {bad} (rows {bad * s}-"
                            f"{min((bad + 1) * s, grp[name].shape[0]) - 1}): {str(e).splitlines()[0][:80]}; "
                            f"rerun `capsprep render --split {split} --overwrite`") from None


def open_store(out, split: str) -> tuple[zarr.Group, pd.DataFrame]:
    """Reader: the store and its index, with schema / completeness / pairing checks."""
    final, index = store_path(out, split), index_path(out, split)
    if not final.exists():
        raise CapsprepError(f"{final} is missing: run `capsprep render --split {split}` first")
    grp = zarr.open_group(final, mode="r")
    want = schemas.load_doc("render_store")["version"]
    if grp.attrs.get("schema_version") != want or not grp.attrs.get("complete"):
        raise CapsprepError(f"{final} has schema v{grp.attrs.get('schema_version')} (want v{want}) or is "
                            f"incomplete: rerun `capsprep render --split {split} --overwrite`")
    table, meta = store.read_table(index, "render_index", f"capsprep render --split {split}")
    if meta.get("store_id") != grp.attrs.get("store_id"):
        raise CapsprepError(f"{index} does not belong to {final}: rerun `capsprep render --split {split}`")
    return grp, table.to_pandas()
