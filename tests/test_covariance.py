"""The robust covariance (difflight._covariance): the tile sandwich against a float64
reference written out tile by tile, its coverage on a linear model whose residuals are
correlated within tiles (where the Gauss-Newton sd is far too small), the tiles' layout, and
the fall-back on images with too few tiles."""

import numpy as np
import pytest

from difflight import _covariance
from difflight._diagnostics import identifiability

H = W = 64
NAMES = ["a", "b", "c", "d"]


def _design():
    """(H*W*3, 4) smooth regressors over the pixels, the same in each channel."""
    y, x = np.mgrid[0:H, 0:W] / (H - 1.0)
    cols = np.stack([np.ones_like(x), x - 0.5, y - 0.5, (x - 0.5) * (y - 0.5)], -1)
    return np.repeat(cols.reshape(-1, 1, 4), 3, axis=1).reshape(-1, 4)


def test_tile_ids_follow_the_residual_rows():
    ids = _covariance.tile_ids([(5, 7), (2, 3)], 4)
    assert ids.size == (5 * 7 + 2 * 3) * 3  # one row per channel, censored ones included
    first = ids[: 5 * 7 * 3].reshape(5, 7, 3)
    assert (first[..., 0] == first[..., 2]).all()  # channels of a pixel share its tile
    assert first[0, 0, 0] == 0 and first[0, 4, 0] == 1 and first[4, 0, 0] == 2
    assert first[4, 6, 0] == 3
    second = ids[5 * 7 * 3: 5 * 7 * 3 + 2 * 3 * 3]
    assert set(second) == {4}  # the next target's tiles are numbered apart
    assert _covariance.auto_tile((256, 256)) == 16 and _covariance.auto_tile((64, 64)) == 8


def test_sandwich_equals_a_float64_reference_tile_by_tile():
    rng = np.random.default_rng(1)
    J = _design() * rng.uniform(0.5, 2.0, 4)
    r = rng.normal(size=J.shape[0])
    tiles = _covariance.tile_ids([(H, W)], 8)
    bread = np.linalg.inv(J.T @ J)
    got, count = _covariance.sandwich(J.astype(np.float32), r.astype(np.float32), tiles,
                                      bread, 4)
    meat = np.zeros((4, 4))
    for t in np.unique(tiles):
        g = J[tiles == t].T @ r[tiles == t]
        meat += np.outer(g, g)
    want = bread @ meat @ bread * count / (count - 4)
    assert count == (H // 8) * (W // 8)
    np.testing.assert_allclose(got, want, rtol=1e-5)


def test_robust_sd_covers_where_gauss_newton_does_not():
    """Residuals = an offset shared by each 8x8 tile plus a little white noise: a JPEG-like
    correlation. Over 300 draws the Gauss-Newton 2-sd interval holds the truth far less often
    than 95%; the tile sandwich's (8 px tiles, over the blocks) about 95%."""
    rng = np.random.default_rng(2)
    J = _design()
    blocks = _covariance.tile_ids([(H, W)], 8)
    tiles8 = _covariance.tile_candidates([(H, W, 3)], np.ones(J.shape[0], bool), 8)
    beta = np.array([1.0, -0.5, 0.3, 0.2])
    hit_gn, hit_rb, sd_ratio = [], [], []
    for _ in range(300):
        e = rng.normal(0, 1.0, blocks.max() + 1)[blocks] + rng.normal(0, 0.2, J.shape[0])
        yobs = J @ beta + e
        est = np.linalg.lstsq(J, yobs, rcond=None)[0]
        r = J @ est - yobs  # fit - target, as the fit's residuals
        out = identifiability(J, np.zeros((4, 0)), r, NAMES, "d3d9", 1e-6, tiles=tiles8)
        assert out["covariance"]["method"] == "tile sandwich"
        z_gn = (est - beta) / out["std_gauss_newton"]
        z_rb = (est - beta) / out["std"]
        hit_gn.append(np.abs(z_gn) <= 2)
        hit_rb.append(np.abs(z_rb) <= 2)
        sd_ratio.append(out["std"] / out["std_gauss_newton"])
    cover_gn, cover_rb = np.mean(hit_gn), np.mean(hit_rb)
    assert cover_gn < 0.6, cover_gn
    assert 0.88 <= cover_rb <= 0.99, cover_rb
    assert np.min(sd_ratio) >= 1.0  # each sd at least the Gauss-Newton one


def test_white_noise_keeps_the_gauss_newton_sd_about():
    """Independent noise: the sandwich agrees with Gauss-Newton to its own sampling error, so
    the reported sd (the larger) is at most ~30% above it."""
    rng = np.random.default_rng(3)
    J = _design()
    r = rng.normal(0, 0.01, J.shape[0])
    r -= J @ np.linalg.lstsq(J, r, rcond=None)[0]  # residuals at a least-squares solution
    tiles = _covariance.tile_candidates([(H, W, 3)], np.ones(J.shape[0], bool), None)
    out = identifiability(J, np.zeros((4, 0)), r, NAMES, "d3d9", 1e-6, tiles=tiles)
    ratio = out["std"] / out["std_gauss_newton"]
    assert np.all(ratio >= 1.0) and np.all(ratio < 1.3), ratio


def test_too_few_tiles_fall_back_to_gauss_newton_and_say_why():
    J = _design()[: 8 * W * 3]  # 8 rows of pixels: 8 tiles of 8 px, fewer than 10 x rank 4
    r = np.random.default_rng(4).normal(size=J.shape[0])
    tiles = _covariance.tile_candidates([(8, W, 3)], np.ones(J.shape[0], bool), 8)
    out = identifiability(J, np.zeros((4, 0)), r, NAMES, "d3d9", 1e-6, tiles=tiles)
    assert out["covariance"]["method"] == "gauss-newton"
    assert "only 8 image tiles" in out["covariance"]["why"]
    np.testing.assert_array_equal(out["std"], out["std_gauss_newton"])
    plain = identifiability(J, np.zeros((4, 0)), r, NAMES, "d3d9", 1e-6, tiles=tiles,
                            method="gauss-newton")
    assert plain["covariance"] == {"method": "gauss-newton"}


@pytest.mark.parametrize("bad", ["sandwich", 3])
def test_unknown_covariance_is_refused(bad):
    import difflight as dl

    with pytest.raises(ValueError, match="covariance"):
        dl.FitOptions(covariance=bad)
