"""What a fit returns (difflight._result): the JSON form of a forced non-finite solve, the
summary in degrees, the table row, the records' types, the goodness record in the JSON."""

import json
import math

import numpy as np
import pytest
from fit_scenes import GUESS, TRUE, _scene

import difflight as dl
from difflight._io import json_bytes
from difflight._result import Goodness


@pytest.fixture(scope="module")
def small():
    scene = _scene(TRUE)
    return scene, np.asarray(dl.render(scene))


def _strict(name):
    raise ValueError(f"non-standard JSON constant {name}")


def test_forced_nonfinite_solve_writes_nulls(small, tmp_path):
    """Adam with an absurd step sends the light's position to 1e300 and the loss to NaN: the
    fit ends "nonfinite" with an infinite condition number and no noise estimate, and the
    JSON holds nulls (listed under "nonfinite"), not NaN/Infinity tokens, and no metrics."""
    scene, target = small
    res = dl.fit(target, scene, dl.FitOptions(solver="adam", learning_rate=1e300, max_steps=5),
                 lights=[GUESS], free="position")
    assert res.status is dl.FitStatus.NONFINITE, res.message
    assert math.isinf(res.identifiability.condition_number)
    assert math.isnan(res.identifiability.noise_sigma) and res.metrics is None
    doc = res.to_json()
    json.dumps(doc, allow_nan=False)  # strict as it is
    path = tmp_path / "r.json"
    path.write_bytes(json_bytes(doc))
    assert json.loads(path.read_text(), parse_constant=_strict) == doc
    assert doc["status"] == "nonfinite" and doc["metrics"] == {}
    assert res.goodness is None and doc["goodness"] == {}
    assert doc["identifiability"]["condition_number"] is None
    assert doc["identifiability"]["noise_sigma"] is None
    assert "identifiability.condition_number: inf" in doc["nonfinite"]
    assert all(s is None for s in doc["std"][0]["position"])


def test_result_records_and_json(small):
    scene, target = small
    res = dl.fit(target, scene, lights=[GUESS], free="theta,phi")
    assert isinstance(res.identifiability, dl.Identifiability)
    assert isinstance(res.metrics, dl.ImageMetrics) and res.metrics.r2 > 0.99
    doc = res.to_json()
    assert doc["version"] == dl.__version__
    assert doc["settings"]["model"] == "d3d9" and doc["settings"]["free"] == [["theta", "phi"]]
    assert doc["settings"]["max_steps"] == dl.FitOptions().max_steps
    # the first guess actually used: the image's (init auto), which replaced GUESS's 18
    assert doc["settings"]["first_guess"].startswith("auto: ")
    assert doc["initial_lights"][0]["theta_deg"] != pytest.approx(18.0)
    as_written = dl.fit(target, scene, dl.FitOptions(init="scene"), lights=[GUESS],
                        free="theta,phi").to_json()
    assert as_written["settings"]["first_guess"] == "scene"
    assert as_written["initial_lights"][0]["theta_deg"] == pytest.approx(18.0)
    assert doc["scene"] is None  # built in Python, not read from a file
    assert "time_s" in doc and "time_s" not in res.to_json(timings=False)
    assert doc["correlation"]["names"] == list(res.identifiability.names)
    # the reported sd: the tile sandwich (40^2: 8 px tiles), never below Gauss-Newton's
    cov = doc["identifiability"]["covariance"]
    assert cov["method"] == "tile sandwich" and cov["tile_px"] == 8 and cov["tiles"] >= 20
    gn = doc["identifiability"]["std_gauss_newton"]
    assert set(gn) == {"light0.theta_deg", "light0.phi_deg"}
    assert doc["std"][0]["theta_deg"] >= gn["light0.theta_deg"] > 0
    assert "tile sandwich over" in res.summary()
    plain = dl.fit(target, scene, dl.FitOptions(covariance="gauss-newton"), lights=[GUESS],
                   free="theta,phi")
    assert plain.identifiability.covariance == {"method": "gauss-newton"}
    assert plain.std[0]["theta_deg"] == pytest.approx(
        plain.identifiability.std_gauss_newton[plain.identifiability.names.index(
            "light0.theta_deg")])
    # goodness: the residuals against the target's own noise. The target is a noise-free
    # float render; its high-pass sees the Gouraud shading's kinks at the mesh's edges
    # (every few pixels at 40^2), a "noise" far below a photo's, which the fit of the same
    # model matches far better.
    assert isinstance(res.goodness, Goodness)
    g = doc["goodness"]
    assert doc["target_files"] == [None]  # an array target: no file
    assert set(g) == {"chi2_red", "chi2_model", "model_error", "consistent", "dof",
                      "autocorr", "blob_fraction", "noise_sd", "noise_method",
                      "floor_fraction"}
    assert g["consistent"] is True and g["model_error"] == 0.01
    assert g["chi2_model"] <= g["chi2_red"]
    # the channels it uses: lit (above 3 noise sd) in the target or the fit
    assert 0 < g["dof"] < res.n_residuals - res.identifiability.rank
    assert g["noise_method"] == ["float32 linear, 3x3 high-pass, level"]
    peak = float(target.max())
    assert g["noise_sd"][0] < 0.002 * peak and g["chi2_red"] < 0.1
    assert 0 <= g["blob_fraction"] <= 1
    json.dumps(g, allow_nan=False)


def test_summary_and_row_in_degrees(small):
    scene, target = small
    res = dl.fit(target, scene, lights=[GUESS], free="theta,phi")
    text = str(res)
    assert "converged" in text and "theta_deg 25" in text and "phi_deg 50" in text
    assert "f32[]" not in repr(res) and "radian" not in text
    row = res.row()
    assert row["theta_deg"] == pytest.approx(25.0, abs=1e-3)
    assert row["std_theta_deg"] > 0 and row["rank"] == 2 and row["status"] == "converged"
    assert row["chi2_red"] == res.goodness.chi2_red and "autocorr" in row
    assert "  goodness: chi2/dof " in text and "residual autocorrelation" in text
    assert res.light_dicts()[0]["phi_deg"] == pytest.approx(50.0, abs=1e-3)
