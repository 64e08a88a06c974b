"""The first guess from the image (difflight._init, FitOptions(init="auto")): the cone read
from an own render and from an independent (Blender Cycles) one, kept only where it is better,
and init="scene" leaving the light as written."""

import math
import os

import numpy as np
import pytest
from fit_scenes import TRUE, _scene

import difflight as dl
from difflight._problem import build_problem

DATA = os.path.join(os.path.dirname(__file__), "..", "data")
ROUGH = dict(theta=math.radians(20), phi=math.radians(70), falloff=1.0,
             attenuation=(1.0, 0.0, 0.0))


def _rough(light):
    return dl.SpotLight(light.position, light.direction, diffuse=light.diffuse, **ROUGH)


def _guess(targets, scene, lights, **options):
    setup = build_problem(targets, scene, dl.FitOptions(**options), free=dl.DEFAULT_FREE,
                          lights=lights)
    return setup.base[0], setup.init


def test_cone_read_from_an_own_render():
    """8-bit-like noise on a 96^2 render of theta 25, phi 50, falloff 1: the image's guess is
    within a degree of the cone and far better than the rough guess it replaces."""
    scene = _scene(TRUE, res=96, subdiv=32)
    target = np.asarray(dl.render(scene, shading="pixel"))
    target = target + np.random.default_rng(0).normal(0.0, 0.002, target.shape)
    guess, how = _guess([target], scene, [_rough(TRUE)])
    assert how.startswith("auto: ") and "phi" in how and "brightness" in how, how
    assert abs(math.degrees(float(guess.phi)) - 50) < 1.0
    assert abs(math.degrees(float(guess.theta)) - 25) < 1.5
    assert 0.7 < float(guess.falloff) < 1.4


def test_cone_read_from_a_cycles_render():
    """A Blender Cycles spot (size 50, blend 0.75: its smoothstep ramp runs from the cone at
    phi 50 to full at theta 24.85): the guess reads those edges from theta 20 / phi 70 (the
    fit then moves to the best D3D9 light, phi 47.9 / theta 29.3, see bench_realistic)."""
    path = os.path.join(DATA, "blender", "cycles_wall")
    scene = dl.load_scene(path + ".toml")
    guess, how = _guess(path + ".exr", scene, None)
    assert how.startswith("auto: "), how
    assert abs(math.degrees(float(guess.phi)) - 50.0) < 1.5
    assert abs(math.degrees(float(guess.theta)) - 24.85) < 2.5


def test_a_worse_estimate_keeps_the_scene_light():
    """Starting at the truth of a noise-free render, nothing the image gives is better."""
    scene = _scene(TRUE, res=48, subdiv=16)
    target = np.asarray(dl.render(scene, shading="pixel"))
    guess, how = _guess([target], scene, [TRUE])
    assert how.startswith("scene (the image's estimate"), how
    assert guess is TRUE


def test_init_scene_fits_from_the_light_as_written():
    scene = _scene(TRUE, res=32, subdiv=8)
    target = np.asarray(dl.render(scene))
    rough = _rough(TRUE)
    guess, how = _guess([target], scene, [rough], init="scene")
    assert guess is rough and how == "scene"
    # recheck off: this rough start may end inconsistent and be solved again from the image
    res = dl.fit(target, scene, dl.FitOptions(init="scene", recheck=False), lights=[rough],
                 free="theta,phi")
    assert res.settings["first_guess"] == "scene"
    assert res.initial_lights[0] is rough


def test_unknown_init():
    with pytest.raises(ValueError, match="unknown init 'image'"):
        dl.FitOptions(init="image")
