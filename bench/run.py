"""`make bench`: every benchmark, each printing ratios against a reference measured in the same run."""

from __future__ import annotations

import os
from pathlib import Path

from pipeline.config import DEFAULT_DATAROOT


def main() -> None:
    dataroot = Path(os.environ.get("CAPSPREP_DATAROOT", DEFAULT_DATAROOT))
    from . import tracks_states

    tracks_states.run(dataroot)


if __name__ == "__main__":
    main()
