"""Attenuation that stopped at a false bound (difflight._diagnostics._inward and
difflight._bounds.leave_bounds): the check against a reference written out, and issue 11's
oblique wall, where the solve from the rough guess stopped at attenuation (0, 0, 1.3)
(the shape's sigmoid saturated, its gradient vanished) and now reaches the truth."""

import os

import numpy as np
from exact_photo import GUESSES, TRUTH, exact_image, scene_text

import difflight as dl
from difflight._diagnostics import _inward

NAMES = ["light0.theta_deg", "light0.attenuation[0]", "light0.attenuation[1]",
         "light0.attenuation[2]"]


def test_inward_names_only_bounds_the_loss_would_leave():
    """One coefficient at 0 whose column, the inner parameters refitted, points downhill by
    far more than the noise and 1% of the loss: named. The same at a gradient pointing out
    of the domain, or by too little: not."""
    rng = np.random.default_rng(0)
    n = 4000
    J = rng.normal(size=(n, 4))
    nat = np.array([25.0, 0.0, 0.4, 0.5])
    noise = rng.normal(0.0, 0.01, n)
    noise -= J @ np.linalg.lstsq(J, noise, rcond=None)[0]  # stationary in every column

    def named(pull):
        r = noise - pull * J[:, 1]  # the loss falls as attenuation[0] grows when pull > 0
        return _inward(J.T @ J, J.T @ r, nat, NAMES, np.ones(1), float(np.std(r)))

    assert named(1.0) == ["light0.attenuation[0]"]
    assert named(-1.0) == []  # a genuine bound: the loss rises inside
    assert named(1e-4) == []  # within the noise
    inside = nat.copy()
    inside[1] = 0.3
    r = noise - J[:, 1]
    assert _inward(J.T @ J, J.T @ r, inside, NAMES, np.ones(1), float(np.std(r))) == []
    # Near the bound counts too: under 1% of the terms' sum (E3's LM end had attenuation[1]
    # at 0.002 against the truth's 0.2, 4 sd off, and was not looked at under 0.1%).
    near = nat.copy()
    near[1] = 0.005  # 0.55% of 0.905
    assert _inward(J.T @ J, J.T @ r, near, NAMES, np.ones(1), float(np.std(r))) == [
        "light0.attenuation[0]"]
    near[1] = 0.02  # 2.2%: inside
    assert _inward(J.T @ J, J.T @ r, near, NAMES, np.ones(1), float(np.std(r))) == []

    # Written out on the tall J: the column refitted on the others, against the residual
    # refitted; the Gram-matrix form decides the same on both sides of the threshold.
    inner = [0, 2, 3]
    Ji = J[:, inner]
    proj = np.linalg.pinv(Ji.T @ Ji) @ Ji.T
    col = J[:, 1] - Ji @ (proj @ J[:, 1])
    decided = set()
    for pull in np.geomspace(1e-5, 1e-2, 31):
        r = noise - pull * J[:, 1]
        sigma = float(np.std(r))
        g, h = col @ (r - Ji @ (proj @ r)), col @ col
        want = g < 0 and g * g / h / sigma**2 > 25.0
        assert named(pull) == (["light0.attenuation[0]"] if want else []), pull
        decided.add(bool(want))
    assert decided == {True, False}  # the sweep crosses the threshold


def test_oblique_wall_attenuation_leaves_its_false_bound(tmp_path):
    """Issue 11's photo at 48^2 (numpy D3D9 at the pixel centres, no noise), fitted per pixel
    from the rough guess: the attenuation (0.3, 0.4, 0.5) within 1%, not a corner."""
    path = os.path.join(tmp_path, "scene.toml")
    with open(path, "w") as f:
        f.write(scene_text(48, 12, GUESSES["rough"]))
    scene = dl.load_scene(path)
    target = exact_image(scene.camera, 1).astype(np.float32)
    res = dl.fit(target, scene, dl.FitOptions(shading="pixel"))
    assert res.status is dl.FitStatus.CONVERGED, res.message
    np.testing.assert_allclose(res.light_dicts()[0]["attenuation"], TRUTH["attenuation"],
                               rtol=0.01)
    assert "solved again from inside" in res.message
    assert res.identifiability.inward == ()
    assert res.metrics is not None and res.goodness is not None  # of the solve kept


def test_first_solve_kept_gets_its_metrics(tmp_path, monkeypatch):
    """Where the solve from inside is no lower (here: made to end non-finite), the first solve
    is kept, and its image metrics and goodness, left out while it might be replaced, are
    there; it ends local_minimum, the loss still falling inside the bound."""
    import dataclasses

    from difflight import _fit

    path = os.path.join(tmp_path, "scene.toml")
    with open(path, "w") as f:
        f.write(scene_text(48, 12, GUESSES["rough"]))
    scene = dl.load_scene(path)
    target = exact_image(scene.camera, 1).astype(np.float32)
    once = _fit._fit_once

    def no_lower(*args, leave_bounds=True, **kw):
        res = once(*args, leave_bounds=leave_bounds, **kw)
        return res if leave_bounds else dataclasses.replace(res, rss=float("nan"))
    monkeypatch.setattr(_fit, "_fit_once", no_lower)
    res = dl.fit(target, scene, dl.FitOptions(shading="pixel"))
    assert "solved again from inside (no lower)" in res.message
    assert res.identifiability.inward != ()
    # The bound is still one the loss would leave: no minimum, so not converged (session 21).
    assert res.status is dl.FitStatus.LOCAL_MINIMUM, res.message
    assert res.message.startswith("the solver met its tolerance, but the loss still falls "
                                  "moving light0.attenuation["), res.message
    assert res.metrics is not None and res.goodness is not None
    assert res.metrics.rmse > 0 and res.time_s["diagnostics"] > 0


def test_an_attenuation_left_at_its_starting_corner_is_tried_from_the_others(tmp_path):
    """bench's streaming photo 3 (8-bit, 1% noise, 64^2 of a frontal 16x16 vertex-shaded
    wall, truth theta 20.25 / phi 51.69, inverse-square attenuation): from the rough guess's
    (1, 0, 0) the solve ended at that constant corner with theta 17.10 (3.4 reported sd off,
    converged: silent). Solved again from the other corners it reaches the truth's basin."""
    from bench_fits import _photo_targets

    truths: dict = {}
    paths, guess = _photo_targets(str(tmp_path), 64, 16, 4, truths)
    theta, phi = truths[os.path.normpath(paths[3])]
    res = dl.fit(dl.read_image(paths[3]), dl.load_scene(guess))
    assert res.converged, res.message
    assert "attenuation ended at its starting corner (light0 constant)" in res.message
    assert "the lower kept" in res.message
    lt = res.light_dicts()[0]
    assert abs(lt["theta_deg"] - theta) < 0.5 and abs(lt["phi_deg"] - phi) < 0.5, lt
