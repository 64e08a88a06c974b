"""The target's noise level, estimated from the image alone (independent of any fit): the
yardstick of the goodness-of-fit numbers in :mod:`difflight._diagnostics`.

The high-pass is the fourth difference ``[1, -2, 1] x [1, -2, 1] / 6`` of each channel on
non-overlapping 3x3 blocks (independent values; unit gain on white noise; overlapping ones
when a channel would have fewer than 800). It cancels every
cubic in x and y: the smooth ramps of a spot's penumbra leave ~10-20 times less than the
2x2 difference ``(a - b - c + d) / 2`` does (which cancels only ``f(x) + g(y)``: measured on
the Cycles and Mitsuba EXRs of ``data/``, whose nearly noise-free penumbrae read as 1e-4
"noise" through the 2x2 difference, 5e-6 through this one); ``highpass="2x2"`` is kept for
comparison. It is taken on the blocks wholly inside the mask with no channel at the black
level (for codes: at code 0 or the top code, clipped values), and its spread is a 3-sigma
clipped RMS (robust to the few blocks on an edge; unlike the median absolute deviation it
does not jump between the steps of quantised values).

* **8/16-bit images** (sRGB or linear codes; recognised from the values: every pixel on the
  decoded code lattice) are high-passed in *code values*, and mapped to linear radiance
  through the derivative of the decoding at the level (``sd_lin ~ sd_code * d lin / d
  code``). Rounding to steps of ``q = 1`` code is uniform noise of ``q / sqrt(12)``: the
  floor, so a noise-free 8-bit render still gets a non-zero noise level.
* **Float images** (EXR half or float, and arrays off any code lattice) are high-passed in
  linear radiance. The floor is the rounding of the float type at the pixel's level (at
  least at 1e-3 of the peak): a noise-free render gets a tiny noise level, honestly, and a
  fit's residuals against it measure the model's error, not the noise (a render of 1%
  model error is then "thousands of sd" off).

The noise may depend on the level (shot noise, noise added in linear then encoded), so the
blocks are binned by level (up to 8 bins of at least 100 blocks) and a *noise level
function* is fitted to the bins' variances beyond the floor (non-negative least squares,
relative errors)::

    var_lin(L) = a + b L + c (d lin / d code (L))^2

``a``: noise constant in linear radiance; ``b L``: shot noise (Poisson-Gaussian, Foi et al.
2008); ``c``: noise constant in code values (float images have no ``c``). Bins darker than 3
of their standard deviations are left out (noise clipped at black is narrower). Each pixel's
variance is the function at its 3x3 mean level plus the floor's. ``model="code"`` is the
plain estimate: one standard deviation in code values (in linear radiance for float
images) for the whole image, as also used when there are too few blocks to bin.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

__all__ = ["NoiseEstimate", "detect_encoding", "estimate_noise"]

_CLIP = 3.0
_CLIP_SD = 0.986582  # sd of a unit normal truncated to +-3: the clipped RMS's bias
_MIN_BIN = 100  # blocks per level bin at least (the clipped RMS to ~8% at 100)
_MAX_BINS = 8
_LEVEL_SDS = 3.0  # bins darker than this many noise sd are left out (clipped at black)
_FLOAT_FLOOR_LEVEL = 1e-3  # float floor: rounding at no less than this fraction of the peak


@dataclasses.dataclass(frozen=True)
class NoiseEstimate:
    """A target's noise, in linear radiance.

    ``sd`` (H, W, 3) its standard deviation per pixel and channel; ``level`` (H, W, 3) the
    level it was taken at (the 3x3 mean of the image; of its codes, decoded); ``encoding``
    what the values were recognised as (``"srgb"`` or ``"linear"`` codes of ``bit_depth``
    8 or 16, or ``"float"`` of ``bit_depth`` 16 or 32); ``model`` ``"level"`` or
    ``"code"``; ``highpass`` ``"3x3"`` or ``"2x2"``; ``terms`` per channel the level
    function's ``(a, b, c)`` (``c`` in codes^2; NaN where not fitted); ``floor`` (H, W, 3)
    where the floor (quantisation or float rounding) is at least half the variance;
    ``blocks`` the blocks it used (all channels).
    """

    sd: np.ndarray = dataclasses.field(repr=False)
    level: np.ndarray = dataclasses.field(repr=False)
    encoding: str
    bit_depth: int
    model: str
    highpass: str
    terms: tuple[tuple[float, float, float], ...]
    floor: np.ndarray = dataclasses.field(repr=False)
    blocks: int

    @property
    def method(self) -> str:
        """One line: the values, the high-pass and the model (the JSON's ``noise_method``)."""
        what = (f"{self.bit_depth}-bit {self.encoding} codes" if self.encoding != "float"
                else f"float{self.bit_depth} linear")
        return f"{what}, {self.highpass} high-pass, {self.model}"


# -- the values ----------------------------------------------------------------------------

def _srgb_encode(x):
    x = np.maximum(x, 0.0)
    return np.where(x <= 0.0031308, x * 12.92, 1.055 * np.maximum(x, 0.0031308) ** (1 / 2.4)
                    - 0.055)


def _srgb_decode(c):
    return np.where(c <= 0.04045, c / 12.92, ((np.maximum(c, 0.04045) + 0.055) / 1.055) ** 2.4)


def _srgb_slope(c):
    """d lin / d c of the sRGB decoding at normalised codes ``c`` (0..1)."""
    return np.where(c <= 0.04045, 1 / 12.92,
                    (2.4 / 1.055) * ((np.maximum(c, 0.04045) + 0.055) / 1.055) ** 1.4)


_CODES = (("srgb", 8), ("linear", 8), ("srgb", 16), ("linear", 16))


@functools.cache
def _decoded(encoding: str, top: int) -> np.ndarray:
    """Linear radiance of each code 0..top (float32)."""
    c = np.arange(top + 1, dtype=np.float64) / top
    return (_srgb_decode(c) if encoding == "srgb" else c).astype(np.float32)


def _on_lattice(x: np.ndarray, encoding: str, top: int) -> np.ndarray | None:
    """The codes (int, 0..top) of ``x`` if every value decodes from one, else None."""
    enc = _srgb_encode(x) if encoding == "srgb" else x
    codes = np.rint(enc * np.float32(top))
    if codes.min() < 0 or codes.max() > top:
        return None
    codes = codes.astype(np.int32)
    back = _decoded(encoding, top)[codes]
    # Decoded in float32, or in float64 and then cast: within a few float32 ulps of the
    # code's value (1e-6 relative); a value off the lattice is mostly far from any code.
    return codes if bool(np.all(np.abs(x - back) <= np.float32(1e-6) * back)) else None


def detect_encoding(image: np.ndarray) -> tuple[str, int, np.ndarray | None]:
    """(encoding, bit depth, codes) of a linear ``image`` (H, W, 3): ``("srgb", 8, codes)``
    when every value is the decoding of an 8-bit sRGB code (likewise ``"linear"`` codes and
    16 bits), else ``("float", 16 or 32, None)``. A sample of the values is tried first."""
    x = np.asarray(image)
    flat = x.reshape(-1)
    sample = flat[:: max(1, flat.size // 4096)]
    for encoding, depth in _CODES:
        top = 2**depth - 1
        if _on_lattice(sample, encoding, top) is not None:
            codes = _on_lattice(x, encoding, top)
            if codes is not None:
                return encoding, depth, codes
    half = bool(np.all(flat.astype(np.float16).astype(flat.dtype) == flat))
    return "float", 16 if half else 32, None


# -- the high-pass and its spread ----------------------------------------------------------

def _core_var(x: np.ndarray, least: float = 0.0) -> float:
    """Variance of the Gaussian core of zero-mean values ``x``: the mean square of the
    values within 3 standard deviations, divided by its bias for a normal, iterated from
    the median absolute value (or from ``least``, a standard deviation: half the step of
    quantised values, where most of them are 0). 0 for no values."""
    if x.size == 0:
        return 0.0
    x2 = x * x
    s2 = max(float(np.partition(x2, x2.size // 2)[x2.size // 2]) / 0.6745**2, least**2)
    for _ in range(50):
        kept = x2[x2 <= _CLIP**2 * s2]
        new = float(np.mean(kept)) / _CLIP_SD**2 if kept.size else 0.0
        if abs(new - s2) <= 1e-3 * s2:
            return new
        s2 = new
    return s2


def _box3(x: np.ndarray) -> np.ndarray:
    """3x3 sums over the first two axes of ``x`` (H, W, C), edges repeated."""
    p = np.pad(x, ((1, 1), (1, 1), (0, 0)), mode="edge")
    rows = p[:-2] + p[1:-1] + p[2:]
    return rows[:, :-2] + rows[:, 1:-1] + rows[:, 2:]


@functools.cache
def _code_tables(encoding: str, top: int) -> tuple[np.ndarray, np.ndarray]:
    """Linear radiance and (d lin / d code)^2 at the 3x3 mean codes ``s / 9``, by the sum
    ``s`` of 9 codes (0 .. 9 top): a table look-up per pixel instead of two powers."""
    c = np.arange(9 * top + 1, dtype=np.float64) / (9.0 * top)
    if encoding == "srgb":
        lin, slope = _srgb_decode(c), _srgb_slope(c) / top
    else:
        lin, slope = c, np.full_like(c, 1.0 / top)
    return lin.astype(np.float32), (slope * slope).astype(np.float32)


def nnls_small(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``argmin |A x - b|`` over ``x >= 0`` for a few columns (``A`` (n, p), p <= 4): the
    least-squares solution on each subset of the columns, the best of those that are
    non-negative. Exact (the optimum is the unconstrained solution on its own support),
    and it keeps ``scipy.optimize`` (0.1-0.2 s to import) out of every fit's diagnostics."""
    n, p = A.shape
    if p > 4:
        raise ValueError(f"nnls_small: at most 4 columns, got {p}")
    best, best_rss = np.zeros(p), float(b @ b)
    for mask in range(1, 1 << p):
        cols = [j for j in range(p) if mask >> j & 1]
        x = np.linalg.lstsq(A[:, cols], b, rcond=None)[0]
        if np.any(x < 0):
            continue
        rss = float(np.sum(np.square(A[:, cols] @ x - b)))
        if rss < best_rss:
            best, best_rss = np.zeros(p), rss
            best[cols] = x
    return best


def _fit_terms(levels, variances, counts, slopes2, quantised: bool):
    """Non-negative (a, b, c) of ``a + b L + c slope^2`` fitted to the bins' noise
    variances beyond the rounding floor (``variances - floor``; for codes the floor is
    ``slope^2 / 12``; relative to the bins' whole variances, weighted by their blocks).
    With fewer bins than terms, the first ones of (c, a, b) for codes, (a, b) for floats;
    terms not fitted are 0 (c: NaN for floats)."""
    excess = variances - (slopes2 / 12.0 if quantised else 0.0)
    cols = {"a": np.ones_like(levels), "b": levels, "c": slopes2}
    use = (["c", "a", "b"] if quantised else ["a", "b"])[:len(levels)]
    A = np.stack([cols[k] for k in use], 1)
    w = np.sqrt(counts) / np.maximum(variances, 1e-300)
    Aw = A * w[:, None]
    scale = np.maximum(np.abs(Aw).max(0), 1e-300)
    x = nnls_small(Aw / scale, excess * w) / scale
    out = {"a": 0.0, "b": 0.0, "c": 0.0 if quantised else math.nan}
    out.update(zip(use, (float(v) for v in x)))
    return out["a"], out["b"], out["c"]


_HIGHPASS = {  # weights (rows of the block), their norm, the lattice step on integer codes
    "2x2": (np.array([[1.0, -1.0], [-1.0, 1.0]]), 2.0, 0.5),
    "3x3": (np.outer([1.0, -2.0, 1.0], [1.0, -2.0, 1.0]), 6.0, 1.0 / 6.0),
}


def _highpass(v: np.ndarray, ok: np.ndarray, name: str, stride: int | None = None):
    """The high-pass of ``v`` (H, W, C) on blocks ``stride`` apart (default: the block size,
    non-overlapping, independent values): (values, block means, blocks wholly in ``ok``,
    the values' step on integer ``v``), each (blocks down, blocks across, C) but the step.
    Unit gain on white noise."""
    weights, norm, step = _HIGHPASS[name]
    k = weights.shape[0]
    s = k if stride is None else stride
    hh, ww = v.shape[0] - k + 1, v.shape[1] - k + 1  # block corners
    cells = [(i, j) for i in range(k) for j in range(k)]
    q = {c: v[c[0]:c[0] + hh:s, c[1]:c[1] + ww:s] for c in cells}
    diff = sum(np.float32(weights[c] / norm) * q[c] for c in cells)
    mean = sum(q.values()) * np.float32(1.0 / (k * k))
    inside = np.logical_and.reduce([ok[i:i + hh:s, j:j + ww:s] for i, j in cells])
    return diff, mean, inside, step


def estimate_noise(image: np.ndarray, mask: np.ndarray | None = None,
                   censored: np.ndarray | None = None, *, model: str = "level",
                   highpass: str = "3x3") -> NoiseEstimate:
    """The noise of linear ``image`` (H, W, 3) from its 2x2 high-pass over the blocks of
    ``mask`` (H, W; default every pixel) with no channel in ``censored`` (H, W, 3; channels
    at the black level, whose noise is clipped). ``model`` ``"level"`` (the noise level
    function of the module docstring) or ``"code"`` (one standard deviation in code
    values, linear for float images). Linear radiance throughout."""
    if model not in ("level", "code"):
        raise ValueError(f"model must be 'level' or 'code', got {model!r}")
    if highpass not in _HIGHPASS:
        raise ValueError(f"highpass must be '3x3' or '2x2', got {highpass!r}")
    x = np.asarray(image, np.float32)
    h, w, nch = x.shape
    m = np.ones((h, w), bool) if mask is None else np.asarray(mask, bool)
    ok = m[..., None] if censored is None else m[..., None] & ~np.asarray(censored, bool)
    encoding, depth, codes = detect_encoding(x)
    quantised = codes is not None
    top = 2**depth - 1 if quantised else 1
    srgb = encoding == "srgb"

    def slope(c):  # linear radiance per unit of v (a code, or linear radiance itself)
        if not quantised:
            return np.ones_like(c)
        return (_srgb_slope(c / top) if srgb else np.ones_like(c)) / top

    def level(c):  # linear radiance at v
        return (_srgb_decode(c / top) if srgb else c / top) if quantised else c

    # Per pixel: the level (3x3 mean), (linear radiance per unit of v)^2 there, the floor.
    if quantised:
        v = codes.astype(np.float32)
        ok = ok & (codes > 0) & (codes < top)  # code 0 and the top code are clipped values
        if depth == 8:
            lin_t, s2_t = _code_tables(encoding, top)
            s9 = _box3(codes)
            lvl_pix, s2_pix = lin_t[s9], s2_t[s9]
        else:
            v9 = _box3(v) * np.float32(1 / 9)
            lvl_pix, s2_pix = level(v9), slope(v9) ** 2
        floor2 = s2_pix / np.float32(12)  # rounding to 1 code: uniform, q^2 / 12
    else:
        v = x
        lvl_pix, s2_pix = _box3(v) * np.float32(1 / 9), None
        peak = float(np.max(x[m])) if m.any() else float(np.max(x))
        ftype = np.float16 if depth == 16 else np.float32
        at = np.maximum(np.abs(lvl_pix), np.float32(_FLOAT_FLOOR_LEVEL * max(peak, 1e-30)))
        floor2 = np.spacing(at.astype(ftype)).astype(np.float32) ** 2 / np.float32(12)
    ok = np.broadcast_to(ok, x.shape)
    diff, mean, inside, least = _highpass(v, ok, highpass)
    if inside.sum(axis=(0, 1)).min() < _MAX_BINS * _MIN_BIN:
        # a small image or mask: overlapping blocks (correlated values, but more of them)
        diff, mean, inside, least = _highpass(v, ok, highpass, stride=1)
    if not quantised:
        least = 0.0
    coef = np.zeros((3, nch))  # per channel (a, b, c): var = a + b level + c slope^2
    terms: list[tuple[float, float, float]] = []
    blocks = 0
    for ch in range(nch):
        d, lc = diff[..., ch][inside[..., ch]], mean[..., ch][inside[..., ch]]
        blocks += d.size
        n_bins = int(min(_MAX_BINS, d.size // _MIN_BIN))
        rows = []
        if model == "level" and n_bins >= 2:
            # equal-count level bins: contiguous after one partial sort
            cuts = (np.arange(1, n_bins) * d.size) // n_bins
            order = np.argpartition(lc, cuts)
            for d_k, lc_k in zip(np.split(d[order], cuts), np.split(lc[order], cuts)):
                lvl = float(np.mean(lc_k))
                s2 = _core_var(d_k, least)  # in units of v, at this level
                if s2 > 0 and lvl >= _LEVEL_SDS * math.sqrt(s2):  # not clipped at black
                    g = float(slope(np.asarray(lvl)))
                    rows.append((float(level(np.asarray(lvl))), s2 * g * g, d_k.size, g * g))
        if rows:
            lv, vv, nn, gg = (np.asarray(col, np.float64) for col in zip(*rows))
            t = _fit_terms(lv, vv, nn, gg, quantised)
        else:  # model "code", a small image, or every bin near black: one sd of v
            s2 = _core_var(d, least)
            if quantised:  # beyond the rounding (1/12 code^2), which the floor adds back
                t = (math.nan, math.nan, max(s2 - 1.0 / 12.0, 0.0))
            else:
                t = (s2, math.nan, math.nan)
        terms.append(t)
        coef[:, ch] = np.nan_to_num(t)
    a, b, c = coef.astype(np.float32)
    var = np.broadcast_to(a, x.shape)
    if np.any(b > 0):
        var = var + b * np.maximum(lvl_pix, np.float32(0))
    if quantised:
        var = var + c * s2_pix
    floor_at = var <= floor2  # the floor is at least half the variance
    sd = np.sqrt(var + floor2)
    return NoiseEstimate(sd=sd, level=lvl_pix, encoding=encoding, bit_depth=depth,
                         model=model, highpass=highpass, terms=tuple(terms), floor=floor_at,
                         blocks=blocks)
