"""Test-wide settings.

* float64, needed by the finite-difference gradient checks and by the comparisons against
  the float64 numpy references;
* one persistent compilation cache for the whole run (a fresh temporary folder, shared with
  the CLI subprocesses the tests start through ``DIFFLIGHT_CACHE_DIR``): a program compiled
  once is loaded, not compiled again, by later modules and subprocesses;
* each test module's compiled programs freed from memory when it ends;
* XLA's CPU backend compiles without LLVM's optimisation passes
  (``--xla_backend_optimization_level=0``, also in the CLI subprocesses through the
  environment). The suite is bound by compile time, not run time: measured on the 2-core
  session machine, tests/test_sensor.py took 38 s instead of 46 s and
  tests/test_bench_quick.py with tests/test_fit.py 128 s instead of 154 s, with the same
  results (the passes do not reorder floating-point arithmetic). Users' programs and the
  benchmarks keep the default level.
"""

import os
import shutil
import tempfile

os.environ["XLA_FLAGS"] = " ".join(
    filter(None, (os.environ.get("XLA_FLAGS"), "--xla_backend_optimization_level=0")))

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

_CACHE = tempfile.mkdtemp(prefix="difflight-tests-jax-")
os.environ["DIFFLIGHT_CACHE_DIR"] = _CACHE


def pytest_configure(config):
    import difflight

    difflight.enable_persistent_cache(_CACHE)


def pytest_unconfigure(config):
    shutil.rmtree(_CACHE, ignore_errors=True)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """XLA's CPU JIT maps memory for every compiled executable, and the caches keep them all.
    Run in one process, the whole suite reached 63,619 memory maps before the last test
    modules; the kernel allows 65,530 (vm.max_map_count). The next compile then crashed inside
    LLVM, with SIGSEGV or SIGABRT. Each module's programs are freed when it ends (the
    persistent cache on disk keeps them for later modules: loaded, not compiled again).
    Keeping them in memory across modules instead made the suite slower here (1147 s against
    865 s for the whole run on this 2-core machine): every later compile got slower."""
    from difflight import _export

    # Exporting a solve costs its first fit 0.3-0.5 s more (the compile phase of a cold
    # 32^2 fit: 3.09 against 2.57 s; it is lowered twice) and pays back only in a later
    # process, so in-process tests trace as before (with exports in every module the
    # fresh-clone suite took 826 s, 797 s in the session before them).
    # tests/test_export.py turns it on, and the CLI's own subprocesses export.
    _export.set_folder(None)
    yield
    import difflight

    difflight.clear_caches()
