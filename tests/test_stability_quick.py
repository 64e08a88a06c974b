"""experiments/stability.py end to end in --quick mode: the outputs exist and hold the
expected rows (numbers are not checked: they are what the experiment measures)."""

import json


def test_stability_quick(tmp_path, capsys):
    import stability

    assert stability.main(["--quick", "--out-dir", str(tmp_path)]) == 0
    for name in ("stability.md", "stability.json", "stability-maps.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert (tmp_path / "stability-maps.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = (tmp_path / "stability.md").read_text()
    assert "## 1. Convergence maps" in text and "## 2. Named failure cases" in text
    assert "## Findings" in text
    lines = text.splitlines()
    for solver in ("lm", "gn"):
        assert sum(line.startswith(f"| {solver} | ") for line in lines) == 1, solver
    section2 = text.split("## 2. Named failure cases", 1)[1].split("## 3.", 1)[0]
    cases = [line for line in section2.splitlines() if line.startswith("| narrow spot") or
             line.startswith("| theta close to phi")]
    assert len(cases) == 2
    for line in cases:  # each case says what the fitter reported and a verdict
        verdict = line.rstrip(" |").rsplit("|", 1)[-1].strip()
        assert verdict.startswith(("ok", "loud", "SILENT")), line
    doc = json.loads((tmp_path / "stability.json").read_text())
    assert set(doc["summary"]) == {"lm", "gn"}
    assert all(v["starts"] == 3 for v in doc["summary"].values())  # 2x2 grid, one masked
    assert len(doc["cases"]) == 2
    assert all(c["outcome"] in ("fit", "raised", "crash") for c in doc["cases"])
