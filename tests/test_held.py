"""The held parameters' check (difflight._held): its scores as projections, its columns, the
names a light can hold, and its lines. Fits it turns to model_mismatch are in
tests/test_diagnostics.py (phi held 10 degrees wide) and tests/test_recheck.py (the light
5 cm off its place, without the recheck: through its held direction)."""

import math

import numpy as np
import pytest

import difflight as dl
from difflight._held import (
    HELD_GAIN_MAX,
    HELD_PLACEMENT_MAX,
    held_columns,
    held_gains,
    held_mismatch,
    line,
    stepped_gains,
    theta_trials,
)
from difflight._params import ParamLayout, held_names


def test_gains_are_the_extra_projection_per_degree_of_freedom():
    """r = a free column + b held column + noise orthogonal to both: setting the held one
    free explains b^2 |h|^2 more (per dof); a held column that repeats a free one, or is
    orthogonal to r, explains nothing; the weights whiten the rows first."""
    rng = np.random.default_rng(0)
    n = 400
    f, h = rng.normal(size=n), rng.normal(size=n)
    h -= f * (f @ h) / (f @ f)  # held column orthogonal to the free one
    noise = rng.normal(size=n)
    for c in (f, h):
        noise -= c * (c @ noise) / (c @ c)
    o = noise / np.linalg.norm(noise)  # orthogonal to f and h, and r's noise along it
    r = 2.0 * f + 0.5 * h + 0.1 * o
    J = np.stack([f, h, 3.0 * f], 1)
    gains = held_gains(J, r, np.ones(n), [0], {"h": [1], "again": [2]})
    assert gains["h"] == pytest.approx(0.25 * (h @ h) / (n - 1), rel=1e-9)
    assert gains["again"] == pytest.approx(0.0, abs=1e-12)
    w = rng.uniform(0.5, 2.0, n)  # weighted: the same projections of the whitened rows
    got = held_gains(J / w[:, None], r / w, w, [0], {"h": [1]})
    assert got["h"] == pytest.approx(gains["h"], rel=1e-9)
    assert held_gains(J, r, np.ones(n), [0], {}) == {}


def test_columns_of_the_free_and_the_held_groups():
    """A spot fitted for theta and phi: in the layout with everything free, its free
    natural values keep their columns and each held parameter is one group."""
    spot = dl.SpotLight((0, -1, 0), (0, 1, 0), theta=math.radians(20), phi=math.radians(40))
    layout = ParamLayout.build([spot], [("theta", "phi")])
    full = layout.with_held([spot])
    free_cols, groups = held_columns(layout, full)
    names = full.natural_names()
    assert [names[j][1] for j in free_cols] == ["theta_deg", "phi_deg"]
    assert list(groups) == ["light0.falloff", "light0.attenuation", "light0.diffuse",
                            "light0.position", "light0.direction"]
    assert [len(c) for c in groups.values()] == [1, 3, 3, 3, 3]
    assert held_columns(full, full)[1] == {}


def test_what_each_light_type_can_hold():
    point = dl.PointLight((0, -1, 0))
    directional = dl.DirectionalLight((0, 1, 0))
    spot = dl.SpotLight((0, -1, 0), (0, 1, 0))
    assert held_names(point, ("attenuation",)) == ("diffuse", "position")
    assert held_names(directional, ("diffuse",)) == ()
    assert held_names(spot, ("theta", "phi", "falloff", "attenuation")) == (
        "diffuse", "position", "direction")


def test_lines_and_message():
    """Placement gets the higher line; the message names every group above its line,
    largest first, and none is given below."""
    assert line("light0.position") == line("light1.direction") == HELD_PLACEMENT_MAX
    assert line("light0.phi_deg") == line("light0.diffuse") == HELD_GAIN_MAX
    assert held_mismatch({"light0.position": 0.2, "light0.phi_deg": 0.05}) is None
    msg = held_mismatch({"light0.position": 0.5, "light0.phi_deg": 0.9,
                         "light0.diffuse": 0.01})
    assert msg.index("light0.phi_deg") < msg.index("light0.position")
    assert "light0.diffuse" not in msg and msg.startswith("the solver met its tolerance")


def test_stepped_gains_refit_the_free_columns_to_first_order():
    """A trial that removes c h from the residuals (h orthogonal to the free column) gains
    (|r|^2 - |r - c h|^2) / dof; one that only moves r along the free column gains nothing
    (the refit takes it back); one that makes things worse scores 0; non-finite trials are
    skipped. Theta's trials lie between it and phi."""
    rng = np.random.default_rng(1)
    n = 300
    f, h = rng.normal(size=n), rng.normal(size=n)
    h -= f * (f @ h) / (f @ f)
    r = 0.7 * h + 0.05 * rng.normal(size=n)
    r -= f * (f @ r) / (f @ f)  # at the fit: no residual left along the free column
    J = f[:, None]
    got = stepped_gains(J, r, {"a": np.stack([r - 0.5 * h, r + 3.0 * f]),
                               "b": np.stack([r + h, np.full(n, np.nan)])}, np.ones(n), [0])
    want = (r @ r - (r - 0.5 * h) @ (r - 0.5 * h)) / (n - 1)
    assert got["a"] == pytest.approx(want, rel=1e-9) and got["b"] == 0.0
    along = stepped_gains(J, r, {"a": (r + 3.0 * f)[None]}, np.ones(n), [0])
    assert along["a"] == pytest.approx(0.0, abs=1e-9)
    assert theta_trials(0.0, 40.0) == [10.0, 20.0, 30.0] and theta_trials(40.0, 40.0) == []
