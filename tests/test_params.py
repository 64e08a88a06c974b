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


def _denominator(a, d):
    return float(a[0] + a[1] * d + a[2] * d * d)


def test_gauge_fixed_when_intensity_and_attenuation_free():
    """With the colour free, the attenuation's value at the reference distance stays at the
    first guess's (the colour carries the scale): anywhere in the unconstrained space."""
    layout = ParamLayout.build([TRUE], [parse_free("attenuation,diffuse")])
    assert layout.size == 5 and layout.gauges
    for u in ([1.0, -2.0, 0.3, 0.1, 0.2], [-4.0, 3.0, 0.0, 0.0, 0.0]):
        (lt,), _ = layout.lights(jnp.asarray(u), [TRUE], jnp.asarray([1.7]))
        np.testing.assert_allclose(_denominator(lt.attenuation, 1.7),
                                   _denominator(TRUE.attenuation, 1.7), rtol=1e-12)


def test_attenuation_round_trips_through_level_and_shares():
    import difflight as dl

    light = dl.SpotLight((0.0, -1.2, 0.0), (0.0, 1.0, 0.0), attenuation=(0.3, 0.2, 0.8))
    layout = ParamLayout.build([light], [parse_free("attenuation")])
    refs = jnp.asarray([1.37])
    u0 = layout.initial([light], refs)
    (back,), _ = layout.lights(u0, [light], refs)
    np.testing.assert_allclose(back.attenuation, light.attenuation, rtol=1e-9)
    # the level coordinate is log D(d_ref): +1 multiplies every term by e (e times dimmer)
    (dimmer,), _ = layout.lights(u0.at[0].add(1.0), [light], refs)
    np.testing.assert_allclose(dimmer.attenuation, np.e * np.asarray(light.attenuation),
                               rtol=1e-9)


def test_reference_distance_is_where_the_target_is_lit():
    """The brightness-weighted mean distance from the light to the fitted pixels."""
    from fit_scenes import _scene

    import difflight as dl
    from difflight._problem import reference_distances
    from difflight._shading import vertex_map
    from difflight._targets import prepare_targets

    scene = _scene(TRUE, res=32, subdiv=8)
    (t,) = prepare_targets([np.asarray(dl.render(scene))], scene, "auto", None)
    vm = vertex_map(t.fragments, t.scene.mesh.faces, transpose=False)
    (d_ref,) = reference_distances([t], [vm], [TRUE])
    # the lit disc on the wall 1.2 in front of the light: between 1.2 and 1.2 / cos(25 deg)
    assert 1.2 < d_ref < 1.2 / math.cos(math.radians(25)), d_ref


def test_unknown_parameter_name():
    with pytest.raises(ValueError, match="unknown parameter name 'thetta'"):
        parse_free("thetta,phi")




def test_a_parameter_the_light_does_not_have():
    import difflight as dl

    with pytest.raises(ValueError, match="DirectionalLight: it has no position to fit"):
        ParamLayout.build([dl.DirectionalLight((0.0, 1.0, 0.0))], [("position",)])
