"""Model selection (difflight._select): BIC with a model-error floor over (model, number of
spots) candidates."""

import math

import numpy as np
import pytest
from fit_scenes import TRUE, _scene

import difflight as dl
from difflight._select import floored_bic, spill_guess


def test_model_selection_prefers_the_smallest_model_that_fits():
    """A single spot rendered by d3d9: the d3d9 one-spot fit reaches the floor, so no
    two-spot candidate is fitted (none could score better) and the notes say so."""
    scene = _scene(TRUE, res=32, subdiv=12)
    target = np.asarray(dl.render(scene))
    selection = dl.select_model(target, scene, free="theta,phi,falloff",
                                models=("d3d9", "opengl"))
    best, table = selection.best, selection.table()
    assert best.model == "d3d9"
    assert [(r["model"], r["lights"]) for r in table] == [("d3d9", 1), ("opengl", 1)]
    assert selection.get("opengl", 1).result.model == "opengl"
    assert [r["bic"] for r in table] == sorted(r["bic"] for r in table)
    assert any("two-spot candidates not fitted" in n for n in selection.notes)
    assert selection.floor_rmse > 0
    text = selection.ranking()
    assert "d3d9" in text and "opengl" in text and "model-error floor" in text


def test_plain_bic_fits_every_two_spot_candidate():
    scene = _scene(TRUE, res=32, subdiv=12)
    target = np.asarray(dl.render(scene))
    selection = dl.select_model(target, scene, free="theta,phi,falloff",
                                models=("d3d9", "opengl"), model_error=0.0)
    assert len(selection.candidates) == 4 and selection.get("opengl", 2).result.model == "opengl"
    assert selection.floor_rmse == 0.0
    assert not any("not fitted" in n for n in selection.notes)


def test_a_spill_the_first_spot_cannot_explain_selects_two_spots():
    """Hot spot plus a wide spill of a fifth of its brightness: one spot misses the spill by
    far more than the floor, and the two-spot candidate is fitted and wins."""
    spill = spill_guess(TRUE)
    spill = dl.SpotLight(spill.position, spill.direction, theta=math.radians(40),
                         phi=math.radians(100), falloff=1.0, attenuation=TRUE.attenuation,
                         diffuse=(0.2, 0.2, 0.2))
    scene = _scene(TRUE, res=32, subdiv=12)
    target = np.asarray(dl.render(scene, [TRUE, spill]))
    selection = dl.select_model(target, scene, free="theta,phi,falloff", models=("d3d9",))
    assert (selection.candidates[0].model, selection.candidates[0].lights) == ("d3d9", 2)
    one = selection.get("d3d9", 1).result
    assert math.sqrt(one.rss / one.n_residuals) > selection.floor_rmse
    assert any("axis passes through it" in n for n in selection.notes)  # a spill, coaxial


def test_floored_bic():
    assert floored_bic(2.0, 100, 3) == pytest.approx(100 * math.log(0.02) + 3 * math.log(100))
    # below the floor only the parameter count matters
    assert floored_bic(1e-6, 100, 3, floor=0.01) == floored_bic(1e-3, 100, 3, floor=0.01)
    assert floored_bic(1e-6, 100, 3, floor=0.01) < floored_bic(1e-6, 100, 4, floor=0.01)


def test_model_error_must_be_a_non_negative_number():
    scene = _scene(TRUE, res=16, subdiv=4)
    with pytest.raises(ValueError, match="model_error"):
        dl.select_model(np.zeros((16, 16, 3)), scene, model_error=-1.0)


def test_two_separate_spots_are_found_and_each_aimed_at_its_own():
    """Two spots from one place aimed left and right: one spot leaves a region off its axis
    unexplained, the second spot is aimed at it (directions free) and two spots win."""
    def aimed(x):
        d = np.array([x, 1.0, 0.0])
        return dl.SpotLight(TRUE.position, tuple(d / np.linalg.norm(d)),
                            theta=math.radians(16), phi=math.radians(30), falloff=1.0,
                            attenuation=TRUE.attenuation)
    left, right = aimed(-0.35), aimed(0.35)
    scene = _scene(TRUE, res=48, subdiv=16)
    target = np.asarray(dl.render(scene, [left, right]))
    selection = dl.select_model(target, scene, free="theta,phi,falloff", models=("d3d9",))
    best = selection.candidates[0]
    assert (best.model, best.lights) == ("d3d9", 2)
    assert any("a second spot is aimed at it" in n for n in selection.notes)
    got = sorted(float(lt.direction[0]) for lt in best.result.lights)
    want = [float(left.direction[0]), float(right.direction[0])]
    np.testing.assert_allclose(got, want, atol=0.02)


def test_a_spill_is_a_ring_on_the_axis_not_a_second_light():
    from difflight._select import separate_spot

    spill = dl.SpotLight(TRUE.position, TRUE.direction, theta=math.radians(40),
                         phi=math.radians(100), falloff=1.0, attenuation=TRUE.attenuation,
                         diffuse=(0.2, 0.2, 0.2))
    scene = _scene(TRUE, res=32, subdiv=12)
    target = np.asarray(dl.render(scene, [TRUE, spill]))
    one = dl.fit(target, scene, free="theta,phi,falloff")
    seed, why = separate_spot(one, dl.model_error_floor(one))
    assert seed is None and "axis passes through it" in why, why
