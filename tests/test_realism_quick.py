"""Smoke test of experiments/realism.py (E1 of issue 4) in --quick mode (~1 min)."""

import json
import math
import re

import numpy as np
import pytest

import difflight as dl


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    import realism

    out = tmp_path_factory.mktemp("realism")
    assert realism.main(["--quick", "--out-dir", str(out)]) == 0
    return realism, out


def test_markdown_has_one_row_per_model(quick_run):
    _, out = quick_run
    text = (out / "realism.md").read_text()
    table = text.split("## All fits", 1)[1].split("theta / phi:", 1)[0]
    rows = [line for line in table.splitlines() if line.startswith("| bell | clean |")]
    # one row per model with one light (plus the d3d9 fit started at theta0 = 1)
    fits = [r for r in rows if r.split("|")[3].strip() in dl.MODELS]
    assert len(rows) == len(dl.MODELS) + 1
    assert sorted(r.split("|")[3].strip() for r in fits) == sorted(dl.MODELS)
    for r in fits:
        cells = [c.strip() for c in r.split("|")[1:-1]]
        assert math.isfinite(float(cells[5]))          # RMSE
        assert math.isfinite(float(cells[9]))          # BIC
    assert "preferred (lowest BIC)" in text
    assert (out / "realism-profiles.png").stat().st_size > 1000


def test_geometry_validation_passes(quick_run):
    _, out = quick_run
    text = (out / "realism.md").read_text()
    assert re.search(r"Renderer geometry check .* -> PASS", text)
    doc = json.loads((out / "realism.json").read_text())
    geo = doc["geometry_check"]
    assert geo["passed"] and geo["median_rel_diff"] < 1e-5 and geo["max_rel_diff"] < 2e-3


def test_own_renderer_point_light_matches_difflight(quick_run):
    """Independent of the run: own numpy renderer x pi equals difflight pixel shading."""
    realism, _ = quick_run
    res = 24
    scene = realism.wall_scene(res, 4)
    pl = dl.PointLight(realism.LIGHT_POS, diffuse=(1.0, 1.0, 1.0), attenuation=(0.0, 0.0, 1.0))
    ref = np.asarray(dl.render(scene, [pl], shading="pixel", saturate=False), np.float64)
    own = realism.render_beam(None, res, res).astype(np.float64) * math.pi
    diff = np.abs(ref - own) / ref.max()
    assert np.median(diff) < 1e-5 and diff.max() < 2e-3
