"""Free parameters <-> the unconstrained vector (difflight._params): transforms round trip
and stay valid everywhere, gauges, names."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from fit_scenes import TRUE

from difflight._params import ParamLayout, parse_free


def test_transforms_round_trip_and_stay_valid():
    layout = ParamLayout.build([TRUE], [parse_free("theta,phi,falloff,attenuation,direction")])
    u0 = layout.initial([TRUE])
    (back,), _ = layout.lights(u0, [TRUE])
    np.testing.assert_allclose(back.theta, TRUE.theta, rtol=1e-9)
    np.testing.assert_allclose(back.phi, TRUE.phi, rtol=1e-9)
    np.testing.assert_allclose(back.falloff, TRUE.falloff, rtol=1e-9)
    np.testing.assert_allclose(back.direction, [0, 1, 0], atol=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(50):  # every point of the unconstrained space is a valid light
        (lt,), _ = layout.lights(jnp.asarray(rng.normal(0, 5, u0.shape)), [TRUE])
        assert 0 <= float(lt.theta) <= float(lt.phi) < math.pi
        assert float(lt.falloff) > 0 and np.all(np.asarray(lt.attenuation) >= 0)
        assert np.any(np.asarray(lt.attenuation) > 0)
        assert abs(float(jnp.linalg.norm(lt.direction)) - 1) < 1e-12


def test_gauge_fixed_when_intensity_and_attenuation_free():
    layout = ParamLayout.build([TRUE], [parse_free("attenuation,diffuse")])
    assert layout.size == 5 and layout.gauges
    (lt,), _ = layout.lights(jnp.asarray([1.0, -2.0, 0.3, 0.1, 0.2]), [TRUE])
    np.testing.assert_allclose(jnp.sum(lt.attenuation), jnp.sum(TRUE.attenuation), rtol=1e-12)


def test_unknown_parameter_name():
    with pytest.raises(ValueError, match="unknown parameter name 'thetta'"):
        parse_free("thetta,phi")




def test_a_parameter_the_light_does_not_have():
    import difflight as dl

    with pytest.raises(ValueError, match="DirectionalLight: it has no position to fit"):
        ParamLayout.build([dl.DirectionalLight((0.0, 1.0, 0.0))], [("position",)])
