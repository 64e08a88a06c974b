"""Experiment scripts run end to end in their --quick mode (numbers are not checked here:
timing belongs in the benchmark output, never in a test)."""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "experiments"))


def test_bench_render_quick(capsys):
    import bench_render

    assert bench_render.main(["--quick", "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    assert "| 32x32 | 32 |" in out and "dense / cached" in out
