"""Test-wide settings: float64, needed by the finite-difference gradient checks and by the
comparisons against the float64 numpy references; and each test module's compiled programs
freed when it ends."""

import jax
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """XLA's CPU JIT maps memory for every compiled executable, and the caches keep them all.
    Run in one process, the whole suite reached 63,619 memory maps before the last test
    modules; the kernel allows 65,530 (vm.max_map_count). The next compile then crashed inside
    LLVM, with SIGSEGV or SIGABRT. Each module's programs are freed when it ends."""
    yield
    import difflight

    difflight.clear_caches()
