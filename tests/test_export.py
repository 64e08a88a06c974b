"""The solve's exported programs on disk (difflight._export): a later fit of the same
structure loads them instead of tracing, with the same answer; anything else traces. The
same for the other programs of a fit (``_export.exportable``)."""

import os

import jax
import numpy as np
import pytest
from fit_scenes import GUESS, TRUE, _scene

import difflight as dl
from difflight import _export, _solve_loop


@pytest.fixture
def folder(tmp_path):
    _export.set_folder(str(tmp_path / "exported"))
    _solve_loop._COMPILED.clear()
    _export._PROGRAMS.clear()
    yield tmp_path / "exported"
    _export.set_folder(None)
    _solve_loop._COMPILED.clear()
    _export._PROGRAMS.clear()


def _solves(folder):
    """The exported solves' files (the other programs' start with 'p-')."""
    return sorted(f for f in os.listdir(folder) if not f.startswith("p-"))


def _fit(image, scene):
    # one solve: no recheck and no finer-pixel refit (difflight._fit.fit's second solves)
    res = dl.fit(image, scene, dl.FitOptions(recheck=False), lights=[GUESS])
    lt = res.light_dicts()[0]
    return res, np.array([lt["theta_deg"], lt["phi_deg"], lt["falloff"], *lt["attenuation"]])


def test_a_saved_solve_is_loaded_and_gives_the_traced_answer(folder, monkeypatch):
    scene = _scene(TRUE, res=32, subdiv=8)
    image = np.asarray(dl.render(scene))
    _export.set_folder(None)
    traced, want = _fit(image, scene)  # no folder: traced as before
    assert isinstance(_solve_loop._COMPILED[next(iter(_solve_loop._COMPILED))],
                      _solve_loop._Compiled)
    _export.set_folder(str(folder))
    _solve_loop._COMPILED.clear()
    first, got1 = _fit(image, scene)  # exported and saved
    files = _solves(folder)
    assert len(files) == 1 and files[0].endswith(".bin")
    _solve_loop._COMPILED.clear()  # as a fresh process: nothing compiled in memory

    def no_tracing(*args, **kwargs):
        raise AssertionError("the saved solve was traced again")

    monkeypatch.setattr(_export, "_flat_programs", no_tracing)
    second, got2 = _fit(image, scene)  # loaded from the file
    assert isinstance(_solve_loop._COMPILED[next(iter(_solve_loop._COMPILED))],
                      _export.ExportedSolve)
    for res, got in ((first, got1), (second, got2)):
        assert res.status == traced.status and res.iterations == traced.iterations
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(res.loss_history, traced.loss_history, rtol=1e-6)


def test_a_damaged_or_foreign_file_is_traced_instead(folder):
    scene = _scene(TRUE, res=32, subdiv=8)
    image = np.asarray(dl.render(scene))
    _, want = _fit(image, scene)
    (name,) = _solves(folder)
    path = folder / name
    data = path.read_bytes()
    for bad in (data[: len(data) // 2], data.replace(b"float32", b"float99", 1)):
        path.write_bytes(bad)
        _solve_loop._COMPILED.clear()
        res, got = _fit(image, scene)
        assert res.status.value == "converged"
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-9)


@pytest.mark.filterwarnings("ignore:A JAX array is being set as static")
def test_an_unfaithful_key_is_never_saved():
    """A structure whose written form could hide a difference (numpy's shortened '...', an
    object shown by address) gets no key, so it is traced, never loaded."""
    import equinox as eqx

    class Held(eqx.Module):
        table: tuple = eqx.field(static=True)

    z, until = np.zeros(2), np.zeros((), np.int32)
    assert _export._key(Held((np.arange(5000.0),)), z, None, until) is None
    assert _export._key(Held((object(),)), z, None, until) is None
    small = _export._key(Held((np.arange(5.0),)), z, None, until)
    assert small is not None and small != _export._key(Held((np.arange(6.0),)), z, None, until)


def test_the_other_programs_are_saved_loaded_and_give_the_traced_answer(folder, monkeypatch):
    """The first look, the rasterizer and its planning, and the diagnostics' Jacobian are
    exported once; a fresh process (nothing compiled in memory) loads them without tracing,
    and every number of the result is the traced one's."""
    from difflight import _cache

    scene = _scene(TRUE, res=32, subdiv=8)
    _export.set_folder(None)
    image = np.asarray(dl.render(scene))
    traced, want = _fit(image, scene)
    _export.set_folder(str(folder))
    _cache.clear_caches()
    first, got1 = _fit(image, _scene(TRUE, res=32, subdiv=8))  # planned with exports on
    programs = sorted(f for f in os.listdir(folder) if f.startswith("p-"))
    assert len(programs) >= 5, programs  # planning (2), rasterizer, first look, Jacobian
    _cache.clear_caches()  # as a fresh process; clears _export._PROGRAMS too
    assert not _export._PROGRAMS
    exports = []
    real_export = jax.export.export
    monkeypatch.setattr(jax.export, "export",
                        lambda *a, **k: exports.append(a) or real_export(*a, **k))
    second, got2 = _fit(image, _scene(TRUE, res=32, subdiv=8))
    assert exports == [], "a saved program was traced and exported again"
    assert len(_export._PROGRAMS) >= 5
    for res, got in ((first, got1), (second, got2)):
        assert res.status == traced.status and res.iterations == traced.iterations
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-9)
        # the diagnostics' Jacobian: its singular values
        np.testing.assert_allclose(res.identifiability.singular_values[:3],
                                   traced.identifiability.singular_values[:3], rtol=1e-6)
        np.testing.assert_allclose(np.asarray(res.images[0]), np.asarray(traced.images[0]),
                                   rtol=1e-6, atol=1e-9)


def test_a_traced_call_of_an_exportable_is_part_of_the_trace(folder):
    """Under jit (a render that rasterizes inside the call) the exportable is the plain
    function: nothing is exported, and the values agree with the eager call's."""
    scene = _scene(TRUE, res=16, subdiv=4)
    eager = np.asarray(dl.render(scene))  # rasterized eagerly: exported
    count = len(os.listdir(folder))
    traced = np.asarray(jax.jit(lambda s: dl.render(s))(scene))
    np.testing.assert_allclose(traced, eager, rtol=1e-6, atol=1e-9)
    assert len(os.listdir(folder)) == count
