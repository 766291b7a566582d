"""Parquet writer and reader of our stage outputs, checked against `schemas/`, written atomically.

Every file carries its provenance in the Parquet key-value metadata under b"capsprep": schema
name and version, stage, config, code version and a hash of its inputs, so a file says how it
was made and a stage can tell when a rerun has nothing to do.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from capsprep import schemas
from capsprep.pipeline import __version__
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store import location
from capsprep.pipeline.store.atomic import atomic_file

META_KEY = b"capsprep"


def file_digest(*paths: Path, extra: object = None) -> str:
    """sha256 over file contents (and a JSON-able extra), as a short hex string."""
    h = hashlib.sha256()
    for p in paths:
        with _open(p) as f:
            for block in iter(lambda: f.read(1 << 22), b""):
                h.update(block)
    if extra is not None:
        h.update(json.dumps(extra, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def _arrow_column(values: np.ndarray | list, typ: pa.DataType) -> pa.Array:
    """Fixed-size list columns from an (N, d1, d2, ...) ndarray without a Python loop; an Arrow column as it is."""
    if isinstance(values, (pa.Array, pa.ChunkedArray)):
        return values.cast(typ)
    if not pa.types.is_fixed_size_list(typ):
        return pa.array(values, type=typ)
    arr = np.ascontiguousarray(values)
    leaf = typ
    sizes = []
    while pa.types.is_fixed_size_list(leaf):
        sizes.append(leaf.list_size)
        leaf = leaf.value_type
    flat = pa.array(arr.reshape(-1), type=leaf)
    for size in reversed(sizes):
        flat = pa.FixedSizeListArray.from_arrays(flat, size)
    return flat


def column_array(table: pa.Table, name: str) -> np.ndarray:
    """A fixed-size list column back to an (N, d1, d2, ...) ndarray (zero-copy where possible)."""
    col = table.column(name).combine_chunks()
    typ, sizes = col.type, []
    while pa.types.is_fixed_size_list(typ):
        sizes.append(typ.list_size)
        typ = typ.value_type
    if not sizes:
        return col.to_numpy(zero_copy_only=False)
    flat = col
    for _ in sizes:
        flat = flat.flatten()
    return flat.to_numpy(zero_copy_only=False).reshape(len(col), *sizes)


def write_table(path: Path, schema_name: str, dims: dict[str, int], columns: dict[str, object],
                meta: dict) -> None:
    sch = schemas.load(schema_name)
    arrow_schema = sch.arrow(dims)
    arrays = [_arrow_column(columns[f.name], f.type) for f in arrow_schema]
    full_meta = {"schema": sch.name, "schema_version": sch.version, "dims": dims, "code_version": __version__,
                 **meta}
    table = pa.Table.from_arrays(arrays, schema=arrow_schema.with_metadata(
        {META_KEY: json.dumps(full_meta, sort_keys=True, default=str).encode()}))
    if location.is_remote(path):  # one object, put whole: readers see the old file or the new one
        import tempfile

        with tempfile.TemporaryDirectory(prefix="capsprep-parquet-") as tmp:
            pq.write_table(table, f"{tmp}/t.parquet", compression="zstd", write_page_checksum=True)
            fs, key = location.filesystem(path)
            fs.put_file(f"{tmp}/t.parquet", key)
        return
    with atomic_file(path) as tmp:  # an OSError here becomes one line in run_cli
        pq.write_table(table, tmp, compression="zstd", write_page_checksum=True)


def _open(path):
    """A binary file object of a local path or a URL."""
    if location.is_remote(path):
        fs, key = location.filesystem(str(path))
        return fs.open(key, "rb")
    return open(path, "rb")


def exists(path) -> bool:
    if location.is_remote(path):
        fs, key = location.filesystem(str(path))
        return fs.isfile(key)
    return Path(path).is_file()


def read_meta(path: Path) -> dict | None:
    """The capsprep metadata of a Parquet file, or None when it is absent / not ours."""
    try:
        with _open(path) as f:
            md = pq.read_schema(f).metadata or {}
    except (OSError, pa.ArrowInvalid):
        return None
    raw = md.get(META_KEY)
    return json.loads(raw) if raw else None


def _has_footer(path: Path) -> bool:
    with _open(path) as f:
        f.seek(0, os.SEEK_END)
        if f.tell() < 8:
            return False
        f.seek(-4, os.SEEK_END)
        return f.read(4) == b"PAR1"


def read_table(path: Path, schema_name: str, missing_hint: str) -> tuple[pa.Table, dict]:
    """Read a stage output, checking schema name, version and columns. `missing_hint`: what to run."""
    path = path if location.is_remote(path) else Path(path)
    if not exists(path):
        raise CapsprepError(f"{path} is missing: run `{missing_hint}` first")
    meta = read_meta(path)
    sch = schemas.load(schema_name)
    if meta is None and not _has_footer(path):
        raise CapsprepError(f"{path} is damaged (truncated: no Parquet footer): rerun `{missing_hint} --overwrite`")
    if meta is None or meta.get("schema") != sch.name:
        raise CapsprepError(f"{path} is not a capsprep {schema_name} file: rerun `{missing_hint}`")
    if meta.get("schema_version") != sch.version:
        raise CapsprepError(f"{path} has {schema_name} schema v{meta.get('schema_version')}, this code reads "
                            f"v{sch.version}: rerun `{missing_hint} --overwrite`")
    try:
        with _open(path) as f:
            table = pq.read_table(f, page_checksum_verification=True)
    except (OSError, pa.ArrowException) as e:
        first = str(e).splitlines()[0]
        raise CapsprepError(f"{path} is damaged ({first}): rerun `{missing_hint} --overwrite`") from None
    try:
        sch.check(table.schema, meta["dims"], str(path))
    except schemas.SchemaError as e:
        raise CapsprepError(str(e)) from None
    return table, meta


def up_to_date(path: Path, inputs_hash: str) -> bool:
    meta = read_meta(path) if exists(path) else None
    return bool(meta) and meta.get("inputs_hash") == inputs_hash and meta.get("code_version") == __version__
