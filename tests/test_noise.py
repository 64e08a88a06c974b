"""The target's noise estimated from the image alone (difflight._noise): known Gaussian noise
in code values and in linear radiance, smooth shading that must not count as noise, the
quantisation and float floors, what the values are recognised as, and scikit-image's
wavelet estimate as an outside reference."""

import numpy as np
import pytest

from difflight._io import linear_to_srgb, srgb_to_linear
from difflight._noise import detect_encoding, estimate_noise

N = 128


def _spot(n=N, peak=0.5, base=0.02):
    """A smooth spot (linear, (n, n, 3)): a flat core, a penumbra ramp over a fifth of the
    image, a dim surround."""
    yy, xx = np.mgrid[0:n, 0:n] / (n - 1)
    r = np.hypot(xx - 0.5, yy - 0.5)
    ramp = np.clip((0.45 - r) / 0.25, 0.0, 1.0)
    img = base + peak * ramp * ramp * (3 - 2 * ramp)  # smoothstep
    return np.repeat(img[..., None], 3, -1)


def _slope8(lin):
    """d lin / d code of 8-bit sRGB at linear ``lin`` (linear radiance per code)."""
    c = np.asarray(linear_to_srgb(lin), np.float64)
    return np.where(c <= 0.04045, 1 / 12.92, 2.4 / 1.055 * ((c + 0.055) / 1.055) ** 1.4) / 255


def _eight_bit(codes):
    c = np.clip(np.rint(codes), 0, 255)
    return srgb_to_linear(c / 255.0).astype(np.float32)


def test_gaussian_noise_in_code_values():
    """sd 2 codes: each pixel's estimate within 10% of sqrt(2^2 + 1/12) codes (the noise and
    the rounding) times the decoding's slope at its level."""
    rng = np.random.default_rng(0)
    clean = _spot()
    img = _eight_bit(linear_to_srgb(clean) * 255 + rng.normal(0.0, 2.0, clean.shape))
    est = estimate_noise(img)
    assert (est.encoding, est.bit_depth) == ("srgb", 8)
    ratio = est.sd / (np.sqrt(4 + 1 / 12) * _slope8(clean))
    assert np.percentile(ratio, 5) > 0.9 and np.percentile(ratio, 95) < 1.1, \
        np.percentile(ratio, [5, 50, 95])
    assert not est.floor.any()


def test_gaussian_noise_in_linear_through_the_level_function():
    """1% of the peak in linear, then 8-bit sRGB (as experiments/common.photo): the level
    function gives every level its own noise (within 10% from the dim surround to the
    core); one sd in code values ("code") would be off by a factor of 2 or more at both
    ends."""
    rng = np.random.default_rng(1)
    clean = _spot()
    sd = 0.005
    img = _eight_bit(linear_to_srgb(np.clip(clean + rng.normal(0.0, sd, clean.shape), 0, 1))
                     * 255)
    truth = np.sqrt(sd**2 + _slope8(clean) ** 2 / 12)
    ratio = estimate_noise(img).sd / truth
    assert np.percentile(ratio, 2) > 0.9 and np.percentile(ratio, 98) < 1.1, \
        np.percentile(ratio, [2, 50, 98])
    plain = estimate_noise(img, model="code").sd / truth
    assert plain.min() < 0.5 and plain.max() > 2.0


def test_float_noise_and_the_wavelet_reference():
    """Float images are high-passed in linear: sd 1e-3 to 5%, and scikit-image's wavelet
    estimate (MAD of the finest diagonal detail coefficients) agrees to 10%."""
    rng = np.random.default_rng(2)
    img = (_spot() + rng.normal(0.0, 1e-3, (N, N, 3))).astype(np.float32)
    est = estimate_noise(img)
    assert (est.encoding, est.bit_depth) == ("float", 32)
    assert np.median(est.sd) == pytest.approx(1e-3, rel=0.05)
    pytest.importorskip("pywt")  # scikit-image's estimate_sigma needs PyWavelets
    from skimage.restoration import estimate_sigma

    ref = estimate_sigma(img, channel_axis=-1, average_sigmas=True)
    assert np.median(est.sd) == pytest.approx(ref, rel=0.1)


def test_smooth_shading_is_not_noise():
    """The high-pass cancels cubics in x and y and leaves little of a spot's penumbra: a
    noise-free 8-bit spot stays within 10% of the rounding floor (median); a float image of
    f(x) + g(y) (which even the 2x2 difference cancels) gets float32 rounding (its floor is
    the same order); the spot with noise gets the noise of a flat image with that noise to
    5%, and the 2x2 difference sees over 100 times more "noise" in the noise-free spot."""
    clean = _spot()
    img = _eight_bit(linear_to_srgb(clean) * 255)
    est = estimate_noise(img)
    floor = _slope8(clean) / np.sqrt(12)
    assert np.median(est.sd / floor) < 1.1 and est.sd.min() > 0
    yy, xx = np.mgrid[0:N, 0:N] / (N - 1)
    ramps = np.repeat((0.1 + 0.3 * xx + 0.2 * np.sin(3 * yy))[..., None], 3, -1)
    assert estimate_noise(ramps.astype(np.float32)).sd.max() < 1e-7
    smooth = clean.astype(np.float32)
    fine, coarse = (np.median(estimate_noise(smooth, highpass=h).sd) for h in ("3x3", "2x2"))
    assert fine < 1e-6 and coarse > 100 * fine, (fine, coarse)
    rng = np.random.default_rng(3)
    noise = rng.normal(0.0, 2e-3, (N, N, 3))
    on_spot = estimate_noise((clean + noise).astype(np.float32))
    on_flat = estimate_noise((0.3 + noise).astype(np.float32))
    assert np.median(on_spot.sd) == pytest.approx(np.median(on_flat.sd), rel=0.05)


def test_quantisation_floor_of_a_noise_free_8bit_image():
    """Constant codes: no high-pass at all, so the estimate is the floor q / sqrt(12) of
    rounding to 1 code, times the decoding's slope (not 0)."""
    code = 150
    img = np.full((32, 32, 3), srgb_to_linear(np.float32(code / 255)), np.float32)
    est = estimate_noise(img)
    assert est.floor.all()
    np.testing.assert_allclose(est.sd, _slope8(img) / np.sqrt(12), rtol=1e-5)


def test_float_floor_is_the_type_rounding():
    """A noise-free float16 image gets the half-float rounding at its level, float32 the
    float32 rounding (at no less than 1e-3 of the peak)."""
    img = np.full((16, 16, 3), 0.3, np.float16).astype(np.float32)
    est = estimate_noise(img)
    assert (est.encoding, est.bit_depth) == ("float", 16) and est.floor.all()
    np.testing.assert_allclose(est.sd, np.spacing(np.float16(0.3)) / np.sqrt(12), rtol=1e-3)
    est = estimate_noise(img + np.float32(1e-5))  # off the float16 lattice
    assert est.bit_depth == 32
    np.testing.assert_allclose(est.sd, np.spacing(np.float32(0.3)) / np.sqrt(12), rtol=0.01)


@pytest.mark.parametrize("encoding, depth", [("srgb", 8), ("linear", 8), ("srgb", 16),
                                             ("linear", 16)])
def test_detect_encoding(encoding, depth):
    top = 2**depth - 1
    codes = np.random.default_rng(4).integers(0, top + 1, (20, 20, 3))
    c = codes / top
    img = (srgb_to_linear(c) if encoding == "srgb" else c).astype(np.float32)
    got, bits, found = detect_encoding(img)
    assert (got, bits) == (encoding, depth)
    np.testing.assert_array_equal(found, codes)
    off = img + np.float32(1e-4) * np.random.default_rng(5).random(img.shape, np.float32)
    assert detect_encoding(off)[0] == "float"


def test_mask_and_censored_channels():
    """Only blocks wholly in the mask count, and no channel at the black level: noise
    outside the mask, or noise clipped at black in the censored channel, changes nothing."""
    rng = np.random.default_rng(6)
    img = (0.3 + rng.normal(0.0, 1e-3, (N, N, 3))).astype(np.float32)
    mask = np.zeros((N, N), bool)
    mask[:, : N // 2] = True
    ref = estimate_noise(img, mask)
    loud = img.copy()
    loud[:, N // 2:] += rng.normal(0.0, 0.1, (N, N // 2, 3)).astype(np.float32)
    cens = np.zeros((N, N, 3), bool)
    cens[: N // 4, :, 1] = True
    loud[: N // 4, :, 1] = 0.0
    est = estimate_noise(loud, mask, cens)
    assert np.median(est.sd[:, : N // 2]) == pytest.approx(np.median(ref.sd[:, : N // 2]),
                                                           rel=0.03)
    with pytest.raises(ValueError, match="model must be"):
        estimate_noise(img, model="wavelet")


def test_nnls_small_matches_scipy():
    """The subset-enumeration NNLS of the noise model's terms against scipy's active-set
    solver: random tall problems with 1-3 columns, many with constraints active."""
    from scipy.optimize import nnls

    from difflight._noise import nnls_small

    rng = np.random.default_rng(3)
    active = 0
    for _ in range(300):
        p = int(rng.integers(1, 4))
        A = rng.normal(size=(int(rng.integers(p, 12)), p))
        b = rng.normal(size=A.shape[0])
        want = nnls(A, b)[0]
        got = nnls_small(A, b)
        active += int(np.any(want == 0))
        assert np.all(got >= 0)
        np.testing.assert_allclose(np.linalg.norm(A @ got - b), np.linalg.norm(A @ want - b),
                                   rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-9)
    assert active > 50  # the bounds were tested, not only interior optima
