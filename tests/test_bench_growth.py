"""`make bench-scale` at a small size: two sizes run, the table written, the slopes computed."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest

from bench.growth import slope


def test_the_growth_exponent_is_the_log_log_slope():
    assert slope([10, 100, 1000], [2, 20, 200]) == pytest.approx(1.0)
    assert slope([10, 100], [5, 5]) == pytest.approx(0.0)
    assert slope([10, 100], [1, 100]) == pytest.approx(2.0)
    assert math.isnan(slope([40, 40], [1, 2]))  # a split as big at both sizes has no slope


@pytest.mark.slow
def test_bench_scale_at_two_small_sizes_writes_the_table_the_slopes_and_the_plans_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "bench.growth", "--sizes", "3,6", "--maps", "embedded",
                        "--no-epoch", "--work", str(tmp_path)], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    text = (tmp_path / "growth.md").read_text()
    for stage in ("tracks", "states", "render", "render w1", "render w2", "verify", "baselines"):
        assert f"| 3 | {stage} |" in text and f"| 6 | {stage} |" in text
    slopes = [line for line in text.splitlines() if line.startswith("| tracks | train | ")]
    # a number, not a placeholder: at 3 and 6 scenes tracks is all the devkit's fixed load, so its slope is noise
    # about 0 (0.00 and -0.01 seen on CI)
    assert len(slopes) == 1 and math.isfinite(float(slopes[0].split("|")[3]))
    assert "| 6 | " in text.split("plan's own time")[1]
    assert "identical to the uninterrupted one: True" in text
