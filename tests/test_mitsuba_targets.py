"""Mitsuba 3 targets (experiments/make_mitsuba_targets.py): the --quick run writes a loadable
target, and Mitsuba and difflight agree on geometry and orientation (a point light off-centre
lights the same pixels in both, up to the constant albedo/pi vs diffuse*Ld scale).

Skipped when Mitsuba is not installed (it is a target generator, not a dependency)."""

import importlib.util
import json
import math

import numpy as np
import pytest

if importlib.util.find_spec("mitsuba") is None:
    pytest.skip("mitsuba is not installed", allow_module_level=True)

import make_mitsuba_targets as mmt  # noqa: E402

# Through the target maker, which imports Mitsuba with Dr.Jit's LLVM backend off: Dr.Jit's
# libLLVM beside XLA's in this process made XLA's CPU compiler segfault in later tests.
mi = mmt._mitsuba()

import difflight as dl  # noqa: E402


def test_quick_run_writes_a_loadable_target(tmp_path, capsys):
    assert mmt.main(["--quick", "--out-dir", str(tmp_path), "--no-check"]) == 0
    assert "spot_wall: 32x32, 4 spp" in capsys.readouterr().out
    image = dl.read_image(tmp_path / "spot_wall.exr")
    assert image.shape == (32, 32, 3) and image.dtype == np.float32
    scene = dl.load_scene(tmp_path / "spot_wall.toml")
    assert (scene.camera.width, scene.camera.height) == (32, 32)
    (spot,) = scene.lights
    assert math.degrees(float(spot.phi)) == pytest.approx(60.0)  # the rough first guess
    info = json.loads((tmp_path / "spot_wall.json").read_text())
    light = info["light"]
    assert light["cutoff_angle_deg"] == 25.0 and light["cutoff_angle_full_deg"] == 50.0
    assert light["beam_width_deg"] == 12.5 and light["beam_width_full_deg"] == 25.0
    assert info["spp"] == 4 and info["mitsuba_version"] == mi.__version__
    # Centre of the wall, straight under the spot at d = 1.2: albedo/pi * I / d^2.
    centre = image[14:18, 14:18].mean()
    assert centre == pytest.approx(0.7 / math.pi / 1.2**2, rel=0.02)


@pytest.mark.parametrize("wall", ["front", "oblique"])
def test_mitsuba_and_difflight_agree_on_geometry(wall):
    r = mmt.geometry_check(wall, res=64, spp=16)
    # Same brightest pixel (a mirrored or flipped image would move it by tens of pixels).
    assert r["argmax_offset_px"] <= 1.5, r
    assert r["centroid_offset_px"] < 0.5, r
    # Normalised by their own max the images agree where lit ...
    assert r["max_rel_diff"] < 0.03, r
    # ... the silhouettes agree ...
    assert r["lit_mismatch_fraction"] < 0.01, r
    # ... and the absolute scale is albedo/pi * I vs diffuse * Ld with Ld = I.
    assert r["scale_mitsuba_over_difflight"] == pytest.approx(1 / math.pi, rel=0.01), r
