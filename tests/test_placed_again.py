"""The first guess made again where the fit moved the light (difflight._refine): E3's map
start theta 25.2 / phi 94 with the light guessed 0.4 m off, position free, ended
``converged`` with phi 53.8 against 50 (4.6 reported sd), its residuals a tenth of the
model-error floor; guessed again at the fitted position, it reaches the truth.

That wrong end is float32's (E3 and users' fits run in float32; from the same point a
float64 solve walks on to the truth), so the fits run in a child process without the
suite's x64."""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np

import difflight as dl
from difflight import _refine

FREE = "theta,phi,falloff,attenuation,position"
ROOT = pathlib.Path(__file__).resolve().parent.parent


def _e3_start():
    """E3's scene (its light the truth) and the start's guess."""
    import stability as S

    scene = S.tilted_wall(96, 32, S.light(25, 50))
    _, _, offsets = S.start_grid(False)
    off = next(o for o in offsets if abs(np.linalg.norm(o) - 0.4) < 1e-9)
    guess = S.light(25.2, 94.0, S.START["falloff"], S.START["attenuation"],
                    position=np.array([0.0, -S.DIST, 0.0]) + off)
    return scene, guess


def _child() -> None:
    """Both fits in float32: with the second look, and with it switched off."""
    scene, guess = _e3_start()
    target = np.asarray(dl.render(scene), np.float32)
    out = {}
    for name, moved in (("default", _refine.MOVED), ("off", np.inf)):
        _refine.MOVED = moved
        r = dl.fit(target, scene, free=FREE, lights=[guess])
        out[name] = dict(status=r.status.value, message=r.message, rss=r.rss,
                         iterations=r.iterations, light=r.light_dicts()[0],
                         start=np.asarray(r.initial_lights[0].position).tolist(),
                         dtype=str(np.asarray(r.lights[0].theta).dtype))
    out["guess"] = np.asarray(guess.position).tolist()
    print(json.dumps(out))


def test_a_moved_light_is_guessed_again_at_its_fitted_place():
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "experiments"), str(ROOT / "tests")])
    run = subprocess.run([sys.executable, "-c", "import test_placed_again as t; t._child()"],
                         capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    res, first = out["default"], out["off"]
    assert res["dtype"] == first["dtype"] == "float32"
    # without the second look the start ends converged at the wrong point
    assert first["status"] == "converged" and abs(first["light"]["phi_deg"] - 50.0) > 1.0
    # with it: the truth, the user's guess kept as the start, every solve counted
    assert res["status"] == "converged"
    assert "made again at the fitted position" in res["message"]
    assert abs(res["light"]["phi_deg"] - 50.0) < 0.01
    assert abs(res["light"]["theta_deg"] - 25.0) < 0.01
    np.testing.assert_allclose(res["light"]["position"], [0.0, -1.2, 0.0], atol=1e-3)
    np.testing.assert_allclose(res["start"], out["guess"], atol=1e-6)
    assert first["rss"] > 1e3 * res["rss"] and res["iterations"] > first["iterations"]


def test_only_a_moved_free_position_above_the_noise_is_guessed_again():
    """:func:`difflight._refine.moved`'s rule, on stand-ins for a fit's result (it reads
    only these fields)."""
    import dataclasses
    from types import SimpleNamespace as NS

    scene, guess = _e3_start()
    truth = scene.lights[0]  # 1.2 from the wall's centre
    above = NS(chi2_red=10 * _refine.ABOVE_NOISE)

    def result(start=guess, goodness=above, free=FREE.split(","), status="converged"):
        return NS(status=dl.FitStatus(status), targets=[NS(scene=scene)], goodness=goodness,
                  lights=[truth], initial_lights=[start], free=[tuple(free)])

    opts = dl.FitOptions()
    step = float(np.linalg.norm(np.asarray(guess.position) - np.asarray(truth.position)))
    assert step > 0.3 and abs(_refine.moved(result(), opts) - step) < 1e-9
    assert _refine.moved(result(goodness=NS(chi2_red=1.0)), opts) == 0.0  # at the noise
    assert _refine.moved(result(goodness=None), opts) == 0.0
    assert _refine.moved(result(), dl.FitOptions(init="scene")) == 0.0  # no image guess
    assert _refine.moved(result(free=["theta", "phi"]), opts) == 0.0  # the position held
    assert _refine.moved(result(status="max_steps"), opts) == 0.0
    near = dataclasses.replace(truth, position=np.asarray(truth.position) + 0.005)
    assert _refine.moved(result(start=near), opts) == 0.0  # 0.0087: under 1% of 1.2
    nearly = dataclasses.replace(truth, position=np.asarray(truth.position) + 0.01)
    assert _refine.moved(result(start=nearly), opts) > 0  # 0.017: over it


def test_the_look_is_repeated_while_it_moves_the_light_and_lowers_the_residuals():
    """:func:`difflight._refine.placed_again`'s loop on stand-in results: each refit that
    lowers the sum of squares and still moved the light is looked at again, up to LOOKS
    solves; one that fits no better ends it and the last kept fit stands; every solve's
    iterations are counted and the user's guess stays the start."""
    import dataclasses
    from types import SimpleNamespace as NS

    @dataclasses.dataclass
    class Result:  # the fields placed_again and moved read
        status: dl.FitStatus
        rss: float
        lights: list
        initial_lights: list
        message: str = "met"
        iterations: int = 10
        time_s: dict = dataclasses.field(default_factory=lambda: {"solve": 1.0})
        targets: list = ()
        goodness: object = dataclasses.field(
            default_factory=lambda: NS(chi2_red=10 * _refine.ABOVE_NOISE))
        free: list = ((tuple(FREE.split(","))),)

    scene, guess = _e3_start()

    def at(y):
        return dataclasses.replace(guess, position=np.array([0.0, y, 0.0]))

    def first():
        return Result(dl.FitStatus.CONVERGED, 1.0, [at(-1.0)], [guess],
                      targets=[NS(scene=scene)])

    def solves(plan):  # (rss, fitted y, status) per solve, each started where the last ended
        calls = []

        def fit_once(targets, scene_, options, free, lights, monitor):
            rss, y, status = plan[len(calls)]
            calls.append(lights)
            return Result(dl.FitStatus(status), rss, [at(y)], list(lights),
                          message=f"solve {len(calls)}", targets=[NS(scene=scene)])
        return fit_once, calls

    monitor = NS(stage=lambda text: None)
    opts = dl.FitOptions()
    fit_once, calls = solves([(0.5, -1.1, "converged"), (0.1, -1.2, "converged"),
                              (0.2, -1.2, "converged")])
    out = _refine.placed_again(first(), 0.3, fit_once, None, scene, opts, None, monitor)
    assert len(calls) == 3 and out.rss == 0.1 and out.message.startswith("solve 2;")
    assert "(2 times)" in out.message and out.initial_lights == [guess]
    assert out.iterations == 40 and out.time_s["solve"] == 4.0
    assert np.allclose(calls[1][0].position, [0.0, -1.1, 0.0])  # began at the kept fit
    # a refit that stops moving the light ends the looks
    fit_once, calls = solves([(0.5, -1.1, "converged"), (0.4, -1.1005, "converged")])
    assert _refine.placed_again(first(), 0.3, fit_once, None, scene, opts, None,
                                monitor).rss == 0.4 and len(calls) == 2
    # at most LOOKS solves
    plan = [(0.5 / (k + 1), -1.0 - 0.1 * (k + 1), "converged") for k in range(10)]
    fit_once, calls = solves(plan)
    _refine.placed_again(first(), 0.3, fit_once, None, scene, opts, None, monitor)
    assert len(calls) == _refine.LOOKS
    # none better: the first solve stands, with a note
    fit_once, calls = solves([(2.0, -1.1, "converged")])
    out = _refine.placed_again(first(), 0.3, fit_once, None, scene, opts, None, monitor)
    assert out.rss == 1.0 and "kept the first solve" in out.message and len(calls) == 1


def test_the_rechecks_answer_is_looked_at_again_where_it_moved_the_light(monkeypatch):
    """difflight._fit._checked's order: a look, the recheck where the fit is inconsistent,
    and a look at the recheck's answer where it moved the light; none where it did not."""
    from difflight import _fit

    calls = []

    def look(result, step, *args):
        calls.append(("look", result, step))
        return f"looked({result})"

    def recheck(result, *args, **kw):
        calls.append(("recheck", result))
        return "rechecked"

    monkeypatch.setattr(_fit, "placed_again", look)
    monkeypatch.setattr(_fit, "recheck", recheck)
    monkeypatch.setattr(_fit, "_inconsistent", lambda r: r == "first")
    for steps, want in (({"first": 0.0, "rechecked": 0.2},
                         [("recheck", "first"), ("look", "rechecked", 0.2)]),
                        ({"first": 0.0, "rechecked": 0.0}, [("recheck", "first")]),
                        ({"first": 0.3, "looked(first)": 0.1}, [("look", "first", 0.3)])):
        calls.clear()
        monkeypatch.setattr(_fit, "moved", lambda r, options, s=steps: s[r])
        _fit._checked("first", None, None, None, None, None, None)
        assert calls == want
