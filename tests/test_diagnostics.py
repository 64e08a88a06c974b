"""The identifiability diagnostics against a plain SVD reference (they work on the Gram
matrix, falling back to the SVD of J near singularity)."""

import numpy as np
import pytest

from difflight._diagnostics import identifiability

NAMES = [f"p{i}" for i in range(5)]


def _reference(J, r):
    """Column-scaled SVD and the Gauss-Newton covariance of a full-rank J, no gauge."""
    cb = np.linalg.norm(J, axis=0)
    s = np.linalg.svd(J / cb, compute_uv=False)
    n, q = J.shape
    sigma2 = float(np.sum(r**2)) / (n - q)
    return s, np.sqrt(np.diag(sigma2 * np.linalg.inv(J.T @ J)))


@pytest.mark.parametrize("spread", [1.0, 1e-3, 3e-5])
def test_identifiability_matches_the_svd(spread):
    """Well conditioned, and with a weak direction (singular values down to 3e-5 of the
    largest: Gram path above 1e-6, still resolved)."""
    rng = np.random.default_rng(3)
    n, q = 4000, 5
    u, _ = np.linalg.qr(rng.normal(size=(n, q)))
    v, _ = np.linalg.qr(rng.normal(size=(q, q)))
    J = (u * np.geomspace(1.0, spread, q)) @ v.T * np.array([1.0, 30.0, 0.01, 2.0, 5.0])
    r = rng.normal(0.0, 0.01, n)
    out = identifiability(J.astype(np.float32), np.zeros((q, 0)), r, NAMES, "d3d9", 1e-6)
    s_ref, std_ref = _reference(J.astype(np.float32).astype(np.float64), r)
    assert out["rank"] == q and not out["undetermined"]
    np.testing.assert_allclose(out["singular_values"], s_ref, rtol=1e-6)
    np.testing.assert_allclose(out["std"], std_ref, rtol=1e-5)


def test_identifiability_rank_deficient_falls_back_to_the_svd():
    rng = np.random.default_rng(4)
    J = rng.normal(size=(3000, 5))
    J[:, 4] = J[:, 0] - 2.0 * J[:, 1]  # an exact null direction through p0, p1, p4
    out = identifiability(J, np.zeros((5, 0)), rng.normal(size=3000), NAMES, "d3d9", 1e-4)
    assert out["rank"] == 4
    assert out["undetermined"] == [0, 1, 4]
    # The SVD resolves the null singular value to rounding (the Gram matrix only to ~1e-8).
    assert out["condition_number"] > 1e12
    assert np.isfinite(out["std"][[2, 3]]).all() and out["std"][2] > 0
