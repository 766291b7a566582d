"""Every file capsprep writes, described once (JSON beside this file) and used by writer and reader.

A column type is "string", "int32", "int64", "float64", "bool", or a fixed-shape array such as
"float64[T,2]", whose symbolic sizes (T, F, ...) are fixed when a stage writes the file.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import pyarrow as pa

HERE = Path(__file__).resolve().parent
_SCALARS = {"string": pa.string(), "int8": pa.int8(), "int32": pa.int32(), "int64": pa.int64(),
            "float32": pa.float32(), "float64": pa.float64(), "bool": pa.bool_()}


class SchemaError(ValueError):
    """A file does not match the schema its reader expects."""


@dataclass(frozen=True)
class Schema:
    name: str
    version: int
    columns: tuple[dict, ...]
    description: str

    def shape_of(self, column: str, dims: dict[str, int]) -> tuple[int, ...]:
        _, shape = _parse(self.column(column)["type"])
        return tuple(d if isinstance(d, int) else dims[d] for d in shape)

    def column(self, name: str) -> dict:
        for c in self.columns:
            if c["name"] == name:
                return c
        raise KeyError(name)

    def arrow(self, dims: dict[str, int]) -> pa.Schema:
        fields = []
        for c in self.columns:
            base, shape = _parse(c["type"])
            t = _SCALARS[base]
            for d in reversed(shape):
                t = pa.list_(t, d if isinstance(d, int) else dims[d])
            fields.append(pa.field(c["name"], t, nullable=False))
        return pa.schema(fields)

    def check(self, schema: pa.Schema, dims: dict[str, int], what: str) -> None:
        """Raise SchemaError naming the first column that differs from this schema."""
        want = self.arrow(dims)
        for f in want:
            if f.name not in schema.names:
                raise SchemaError(f"{what}: column '{f.name}' is missing (schema {self.name} v{self.version})")
            if not schema.field(f.name).type.equals(f.type):
                raise SchemaError(f"{what}: column '{f.name}' is {schema.field(f.name).type}, "
                                  f"expected {f.type} (schema {self.name} v{self.version})")


def _parse(t: str) -> tuple[str, tuple]:
    m = re.fullmatch(r"(\w+)(?:\[([\w,]+)\])?", t)
    if not m:
        raise ValueError(f"bad column type {t!r}")
    shape = tuple(int(d) if d.isdigit() else d for d in m.group(2).split(",")) if m.group(2) else ()
    return m.group(1), shape


@lru_cache
def load(name: str) -> Schema:
    doc = json.loads((HERE / f"{name}.json").read_text())
    columns = tuple(doc["columns"])
    if "extends" in doc:
        columns = load(doc["extends"]).columns + columns
    return Schema(doc["name"], int(doc["version"]), columns, doc["description"])


@lru_cache
def load_doc(name: str) -> dict:
    """The raw JSON description (for stores whose entries are arrays, not columns)."""
    return json.loads((HERE / f"{name}.json").read_text())


def array_meta(store: str, array: str) -> dict:
    """What a store's writer gives zarr's `create_array` for one array, from its schema: `dimension_names` and
    the array's own attributes (description, units, frame), so that the store describes itself to zarr and
    xarray without this package."""
    for a in load_doc(store)["arrays"]:
        if a["name"] == array:
            return {"dimension_names": tuple(a["dimension_names"]),
                    "attributes": {k: a[k] for k in ("description", "units", "frame")}}
    raise KeyError(f"{store} has no array {array!r}")
