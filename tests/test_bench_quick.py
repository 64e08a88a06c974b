"""experiments/bench.py end to end in --quick mode: it exits 0 and writes bench.md and a
bench.json holding every section it ran (numbers are not checked: timings vary)."""

from __future__ import annotations

import json

SECTIONS = ("render", "fit", "scaling", "memory", "floor", "peers", "realistic")


def test_bench_quick(tmp_path, capsys):
    import bench

    assert bench.main(["--quick", "--out-dir", str(tmp_path), "--sections",
                       ",".join(SECTIONS)]) == 0
    doc = json.loads((tmp_path / "bench.json").read_text())
    assert doc["errors"] == {}
    for key in SECTIONS + ("machine", "config", "section_wall_s", "peak_rss_mb_after"):
        assert key in doc, key
    assert doc["render"]["rows"] and doc["fit"]["rows"]
    assert {"cached_fwd", "cached_bwd", "recompute_fwd", "recompute_bwd", "K", "U"} <= set(
        doc["render"]["rows"][0])
    assert doc["fit"]["rows"][0]["runs"][0]["status"]
    assert doc["scaling"]["slopes"] and doc["memory"]["render"] and doc["floor"]["machine"]
    assert "dense" in doc["peers"] and "mitsuba" in doc["peers"]
    assert doc["realistic"]["rows"][0]["status"] and doc["realistic"]["summary"]
    text = (tmp_path / "bench.md").read_text()
    for title in ("## Render", "## Fit", "## Scaling", "## Memory", "## Floor", "## Peers",
                  "## Realistic targets", "## Targets"):
        assert title in text, title


def test_bench_batch_quick(tmp_path, capsys):
    """Section batch (vmapped table and a streaming --batch run with its memory samples;
    no forced-device subprocesses) end to end."""
    import bench

    assert bench.main(["--quick", "--out-dir", str(tmp_path), "--sections", "batch",
                       "--batch-res", "32", "--batch-devices", "none", "--batch-stream", "3",
                       "--stream-res", "32"]) == 0
    doc = json.loads((tmp_path / "bench.json").read_text())
    assert doc["errors"] == {}
    batch = doc["batch"]
    assert batch["rows"] and batch["stream"] and batch["scaling"] == []
    text = (tmp_path / "bench.md").read_text()
    assert "## Batched fits" in text
