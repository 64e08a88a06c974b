"""Shared scenes of the fit tests: a frontal wall lit by a spot (TRUE), and a first guess
(GUESS) a few degrees off."""

import math

import jax.numpy as jnp

import difflight as dl


def _scene(light, res=40, subdiv=16, normal=(0.0, -1.0, 0.0)):
    cam = dl.Camera.look_at((0, -3, 0), (0, 0, 0), (0, 0, 1), 39.6, "x", res, res)
    wall = dl.quad((0, 0, 0), normal, (0, 0, 1), (3, 3), subdiv, dl.Material(diffuse=(0.7,) * 3))
    return dl.plan_scene(dl.Scene(camera=cam, mesh=wall, lights=(light,),
                                  global_ambient=jnp.zeros(3), background=jnp.zeros(3)))


TRUE = dl.SpotLight((0.0, -1.2, 0.0), (0.0, 1.0, 0.0), theta=math.radians(25),
                    phi=math.radians(50), falloff=1.0, attenuation=(0.2, 0.0, 1.0))
GUESS = dl.SpotLight((0.0, -1.2, 0.0), (0.0, 1.0, 0.0), theta=math.radians(18),
                     phi=math.radians(58), falloff=1.0, attenuation=(0.2, 0.0, 1.0))




def failing_solves(monkeypatch, error):
    """Every solve's compiled start raises ``error`` (as XLA's runtime would); returns the
    real ``compile_solve``, to put back."""
    import difflight._solve as solve_mod
    from difflight._solve_loop import _Compiled

    real = solve_mod.compile_solve

    def compile_solve(*args, **kwargs):
        compiled = real(*args, **kwargs)

        def start(*a):
            raise error

        return _Compiled(start, compiled.steps, compiled.step_s)

    monkeypatch.setattr(solve_mod, "compile_solve", compile_solve)
    return real
