"""Test-wide settings: float64, needed by the finite-difference gradient checks and by the
comparisons against the float64 numpy references."""

import jax

jax.config.update("jax_enable_x64", True)
