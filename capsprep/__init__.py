"""capsprep: map-aware short-term motion prediction on nuScenes (Dulian & Murray, Capsule Networks).

One namespace: `capsprep.pipeline` (the staged preprocessing, `capsprep` CLI), `capsprep.train` (the
trainer, `capstrain` CLI) and `capsprep.schemas` (every file we write, described once). The names below
are the public API: what the README and the docs use. Everything else is internal and may change.

    from capsprep import batches, StoreDataset

They load lazily (PEP 562): `import capsprep` imports neither torch nor the devkit, so the CLIs start fast.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> (module, attribute)
_API = {
    "batches": ("capsprep.train.data.batches", "batches"),
    "Batch": ("capsprep.train.data.batches", "Batch"),
    "StoreDataset": ("capsprep.train.data.batches", "StoreDataset"),
    "open_store": ("capsprep.pipeline.store.readers", "open_store"),
    "read_baselines": ("capsprep.pipeline.store.readers", "read_baselines"),
    "column_array": ("capsprep.pipeline.store.parquet", "column_array"),
    "CapsprepError": ("capsprep.pipeline.errors", "CapsprepError"),
}
__all__ = ["__version__", *_API]


def __getattr__(name: str):
    if name not in _API:
        raise AttributeError(f"module 'capsprep' has no attribute {name!r} (the public API: {', '.join(_API)})")
    module, attr = _API[name]
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value  # looked up once
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
