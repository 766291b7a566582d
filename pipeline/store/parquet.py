"""Parquet writer and reader of our stage outputs, checked against `schemas/`, written atomically.

Every file carries its provenance in the Parquet key-value metadata under b"capsprep": schema
name and version, stage, config, code version and a hash of its inputs, so a file says how it
was made and a stage can tell when a rerun has nothing to do.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute  # noqa: F401 - pa.compute
import pyarrow.parquet as pq

from capsprep import schemas
from capsprep.pipeline import __version__
from capsprep.pipeline.errors import CapsprepError, spelled
from capsprep.pipeline.store import location
from capsprep.pipeline.store.atomic import atomic_file

META_KEY = b"capsprep"
# Rows a table stage computes and writes at once (tracks, states): beyond the devkit's tables it holds one
# group, never its split (at v1.0-trainval's size a split held whole was 4-5 KB a row).
ROW_GROUP = 8192


def _system_pool() -> None:
    """Arrow allocates from the C library's heap, unless ARROW_DEFAULT_MEMORY_POOL says otherwise. Its bundled
    allocator kept what each row group freed: a stage that streams a 57k-row table a group at a time grew 4 MB a
    group (states: 145 MB at 3k rows, 203 MB at 57k); on the system's heap, trimmed after each group
    (`release_unused`, malloc_trim), the same run stays at one group's memory."""
    if not os.environ.get("ARROW_DEFAULT_MEMORY_POOL"):
        pa.set_memory_pool(pa.system_memory_pool())


_system_pool()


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


def column_array(table, name: str) -> np.ndarray:
    """A column of one of our tables as an (N, d1, d2, ...) numeric ndarray: a fixed-size list column (past_xy
    [T, 2], states [T, 5], ...) comes back in its shape. `table`: a pyarrow Table (zero-copy where possible) or
    the DataFrame that `pd.read_parquet` made of the file, where such a column is an object column of arrays
    of arrays."""
    if not isinstance(table, pa.Table):  # pandas: back to Arrow, whose lists are then as in the file
        col = pa.array(table[name].tolist()) if table[name].dtype == object else pa.array(table[name])
    else:
        col = table.column(name).combine_chunks()
    typ, sizes, flat = col.type, [], col
    while pa.types.is_fixed_size_list(typ) or pa.types.is_list(typ):
        if pa.types.is_fixed_size_list(typ):
            sizes.append(typ.list_size)
        else:  # what pandas gave back: lists, which must all be as long as the file's fixed size was
            lengths = np.unique(pa.compute.list_value_length(flat).to_numpy(zero_copy_only=False))
            if len(lengths) > 1:
                raise ValueError(f"column {name!r} holds lists of different lengths: not an array of one shape")
            sizes.append(int(lengths[0]) if len(lengths) else 0)
        typ, flat = typ.value_type, flat.flatten()
    return flat.to_numpy(zero_copy_only=False).reshape(len(col), *sizes)


def write_table(path: Path, schema_name: str, dims: dict[str, int], columns: dict[str, object],
                meta: dict) -> None:
    """A stage's whole table in one call (`table_writer` for one written in row groups)."""
    with table_writer(path, schema_name, dims, meta) as w:
        w.write(columns)


class TableWriter:
    """Row groups of one stage table: `write(columns)` per group, so that a stage holds one group, never its
    whole split. What `meta` gains while writing (skip counts) is added to the provenance at the end."""

    def __init__(self, writer: pq.ParquetWriter, arrow_schema: pa.Schema, meta: dict):
        self._w, self._schema, self.meta, self.rows = writer, arrow_schema, meta, 0

    def write(self, columns: dict[str, object]) -> None:
        arrays = [_arrow_column(columns[f.name], f.type) for f in self._schema]
        table = pa.Table.from_arrays(arrays, schema=self._schema)
        self._w.write_table(table)
        self.rows += table.num_rows


@contextlib.contextmanager
def table_writer(path, schema_name: str, dims: dict[str, int], meta: dict):
    """A TableWriter onto `path`, published whole on success (a rename; one PUT on an object store), nothing
    on failure. The provenance (`meta`) is in the Arrow schema's metadata, which pandas and pyarrow keep
    when they rewrite a file, and, with what was added while writing, in the file's key-value metadata
    in the footer, which `read_meta` reads."""
    sch = schemas.load(schema_name)
    head = {"schema": sch.name, "schema_version": sch.version, "dims": dims, "code_version": __version__}
    arrow_schema = sch.arrow(dims).with_metadata({META_KEY: _meta_json({**head, **meta})})
    remote = location.is_remote(path)
    with (tempfile.TemporaryDirectory(prefix="capsprep-parquet-") if remote else _atomic_str(path)) as tmp:
        target = f"{tmp}/t.parquet" if remote else tmp
        with pq.ParquetWriter(target, arrow_schema, compression="zstd", write_page_checksum=True) as pw:
            w = TableWriter(pw, arrow_schema, dict(meta))
            yield w
            pw.add_key_value_metadata({META_KEY.decode(): _meta_json({**head, **w.meta}).decode()})
        if remote:
            fs, key = location.filesystem(path)
            fs.put_file(target, key)


def _meta_json(meta: dict) -> bytes:
    return json.dumps(meta, sort_keys=True, default=str).encode()


@contextlib.contextmanager
def _atomic_str(path):
    with atomic_file(Path(path)) as tmp:  # an OSError here becomes one line in run_cli
        yield str(tmp)


def _open(path):
    """A binary file object of a local path or a URL. A local file is Arrow's own (`OSFile`), never a Python
    handle: what pyarrow reads through a Python handle stays in buffers that wrap Python bytes, an Arrow pool
    thread may free the last of them (taking the GIL) while the interpreter exits, and that thread then aborts
    the process (status 134, apache/arrow#34314; docs/pipeline.md, "Parquet from pandas")."""
    if location.is_remote(path):
        fs, key = location.filesystem(str(path))
        return fs.open(key, "rb")
    return pa.OSFile(str(path), "r")


def read_meta(path: Path) -> dict | None:
    """The capsprep metadata of a Parquet file, or None when it is absent / not ours."""
    try:
        with _open(path) as f:  # the file's key-value metadata (what the footer holds), not the Arrow schema's
            md = pq.read_metadata(f).metadata or {}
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


def _checked_meta(path, schema_name: str, missing_hint) -> tuple[object, dict]:
    """(path, its capsprep metadata) once the file is there, ours, of this schema and its version."""
    path = path if location.is_remote(path) else Path(path)
    if not location.is_file(path):
        raise CapsprepError(f"{path} is missing: run `{spelled(missing_hint)}` first")
    meta = read_meta(path)
    sch = schemas.load(schema_name)
    if meta is None and not _has_footer(path):
        raise CapsprepError(f"{path} is damaged (truncated: no Parquet footer): "
                            f"rerun `{spelled(missing_hint)} --overwrite`")
    if meta is None or meta.get("schema") != sch.name:
        raise CapsprepError(f"{path} is not a capsprep {schema_name} file: rerun `{spelled(missing_hint)}`")
    if meta.get("schema_version") != sch.version:
        raise CapsprepError(f"{path} has {schema_name} schema v{meta.get('schema_version')}, this code reads "
                            f"v{sch.version}: rerun `{spelled(missing_hint)} --overwrite`")
    return path, meta


def _damaged(path, missing_hint, e: BaseException) -> CapsprepError:
    first = str(e).splitlines()[0]
    return CapsprepError(f"{path} is damaged ({first}): rerun `{spelled(missing_hint)} --overwrite`")


def _check_schema(schema_name: str, arrow_schema: pa.Schema, meta: dict, path) -> None:
    try:
        schemas.load(schema_name).check(arrow_schema, meta["dims"], str(path))
    except schemas.SchemaError as e:
        raise CapsprepError(str(e)) from None


def read_table(path: Path, schema_name: str, missing_hint) -> tuple[pa.Table, dict]:
    """Read a stage output, checking schema name, version and columns. `missing_hint`: what to run (or a function
    that builds it)."""
    path, meta = _checked_meta(path, schema_name, missing_hint)
    try:
        with _open(path) as f:
            table = pq.read_table(f, page_checksum_verification=True)
    except (OSError, pa.ArrowException) as e:
        raise _damaged(path, missing_hint, e) from None
    _check_schema(schema_name, table.schema, meta, path)
    return table, meta


def read_groups(path: Path, schema_name: str, missing_hint, rows: int, columns: list[str] | None = None):
    """(metadata, an iterator of tables of at most `rows` rows): a stage output read a part at a time, with the
    checks of `read_table` (the schema before the first part, each page's checksum as it is read)."""
    path, meta = _checked_meta(path, schema_name, missing_hint)
    try:
        with _open(path) as f:
            _check_schema(schema_name, pq.ParquetFile(f).schema_arrow, meta, path)
    except (OSError, pa.ArrowException) as e:
        raise _damaged(path, missing_hint, e) from None

    def parts():
        try:
            with _open(path) as f:
                for batch in pq.ParquetFile(f, page_checksum_verification=True).iter_batches(rows, columns=columns):
                    yield pa.Table.from_batches([batch])
                    del batch
                    pa.default_memory_pool().release_unused()  # the group before is freed: its pages go back
        except (OSError, pa.ArrowException) as e:
            raise _damaged(path, missing_hint, e) from None

    return meta, parts()


def up_to_date(path: Path, inputs_hash: str) -> bool:
    meta = read_meta(path) if location.is_file(path) else None
    return bool(meta) and meta.get("inputs_hash") == inputs_hash and meta.get("code_version") == __version__
