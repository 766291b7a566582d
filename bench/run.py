"""`make bench`: every benchmark, each printing ratios against a reference measured in the same run."""

from __future__ import annotations

import os
from pathlib import Path

from capsprep.pipeline.config import DEFAULT_DATAROOT, DEFAULT_OUT


def main() -> None:
    dataroot = Path(os.environ.get("CAPSPREP_DATAROOT", DEFAULT_DATAROOT))
    out = Path(os.environ.get("CAPSPREP_OUT", DEFAULT_OUT))
    from . import bucket, gpu, record, render, scale, table2, tracks_states, train

    at = record.commit()
    tracks_states.run(dataroot)
    render.run(dataroot, out)
    table2.run(dataroot, out)
    train.run(out)
    gpu.run(out)  # the GPU section: skipped, saying so, without one
    scale.run(dataroot, out)
    bucket.run(dataroot, out)  # last: it points this process's AWS_* environment at its own endpoint
    record.save("make-bench", "make bench", {"lines": record.LINES}, at)
    print("docs/benchmarks.md: rewrote " + (", ".join(record.rewrite()) or "nothing"))


if __name__ == "__main__":
    main()
