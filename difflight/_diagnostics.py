"""What a fit can claim: uncertainties, identifiability, image metrics and BIC.

* Uncertainty: Gauss-Newton covariance ``s^2 (J^T J)^+`` in the unconstrained coordinates with
  the noise variance ``s^2 = RSS / (n - rank)`` estimated from the residuals, carried to the
  natural parameters by the delta method ``G C G^T`` (``G`` the Jacobian of the transforms).
* Identifiability: singular values of the column-scaled residual Jacobian at the solution.
  Directions with a singular value below ``rtol * s_max`` cannot be determined by the data;
  the parameters they involve are reported as undetermined (no standard deviation), with a
  sentence naming the reason where it is a known degeneracy (lighting reference section 4).
* Metrics: RMSE and PSNR in linear radiance over the fitted pixels, SSIM (scikit-image) on the
  sRGB-encoded images, mean CIEDE2000 (colour-science) over the fitted pixels.
* BIC: ``n ln(RSS / n) + k ln(n)`` with ``k`` the number of identifiable parameters.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["identifiability", "image_metrics", "bic"]


def _explain(names: list[str], model: str, zero: bool) -> str:
    """A sentence for one undetermined combination of natural parameter names."""
    base = sorted({n.split("[")[0].split(".")[-1].removesuffix("_deg") for n in names})
    listed = ", ".join(names)
    if zero:
        if base == ["theta"] and model == "opengl":
            return f"{listed}: theta does not enter the opengl model (no inner cone)"
        if base == ["phi"] and model == "opengl":
            return (f"{listed}: the opengl cutoff is a hard edge, so phi has no gradient; fit "
                    "it with --multistart or use a model with a penumbra (d3d9, gltf)")
        if base == ["falloff"] and model == "gltf":
            return f"{listed}: falloff is fixed at 2 in the gltf model"
        return f"{listed}: has no effect on (no gradient at) the fitted pixels"
    if "theta" in base and model == "paper":
        return (f"{listed}: theta only scales brightness in the paper model (paper = d3d9 with "
                "theta = 0 times a gain), so it cannot be told from the light's intensity")
    if "attenuation" in base and ("diffuse" in base or "gain" in base):
        return f"{listed}: intensity and attenuation share one scale"
    if base == ["attenuation"]:
        return (f"{listed}: the attenuation terms are confounded on this view (distance and "
                "angle off-axis are tied; an oblique wall or several distances separate them)")
    return f"{listed}: cannot be determined separately from this image"


def identifiability(J: np.ndarray, G: np.ndarray, residual: np.ndarray, u_names: list[str],
                    nat_names: list[str], model: str, rtol: float) -> dict:
    """Rank, condition number, covariance and undetermined parameters.

    ``J`` (n, p) residual Jacobian in the unconstrained coordinates, ``G`` (q, p) Jacobian of
    the natural parameters, ``residual`` (n,) at the solution.
    """
    J = np.asarray(J, np.float64)
    G = np.asarray(G, np.float64)
    n, p = J.shape
    col = np.linalg.norm(J, axis=0)
    zero_cols = col <= 1e-12 * max(col.max(), 1e-300)
    scale = np.where(zero_cols, 1.0, col)
    Js = J / scale
    U, s, Vt = np.linalg.svd(Js, full_matrices=False)
    s_max = s.max() if s.size else 0.0
    keep = s > rtol * s_max
    rank = int(keep.sum())
    cond = float(s_max / s.min()) if s.size and s.min() > 0 else math.inf
    rss = float(np.sum(np.asarray(residual, np.float64) ** 2))
    dof = max(n - rank, 1)
    sigma2 = rss / dof
    # Covariance in scaled coordinates over the identifiable subspace, then unscaled.
    Vk = Vt[keep].T
    cov_s = (Vk / s[keep] ** 2) @ Vk.T * sigma2
    cov_u = cov_s / np.outer(scale, scale)
    cov_nat = G @ cov_u @ G.T
    std = np.sqrt(np.maximum(np.diag(cov_nat), 0.0))
    # Undetermined natural parameters: those moved by a null direction of J.
    undetermined: set[int] = set()
    messages: list[str] = []
    # Parameters with no gradient at all: one message each.
    for j in np.flatnonzero(zero_cols):
        involved = [i for i in range(len(nat_names)) if abs(G[i, j]) > 0]
        undetermined.update(involved)
        messages.append(_explain([u_names[j]], model, True))
    # Other null directions: combinations of parameters the data cannot separate.
    null_rows = [k for k in np.flatnonzero(~keep) if not np.any(
        zero_cols[np.abs(Vt[k]) > 0.2])]
    null = Vt[null_rows].T / scale[:, None]  # (p, m) in unconstrained units
    for k in range(null.shape[1]):
        v = null[:, k]
        moved = G @ v
        ref = np.linalg.norm(G, axis=1) * np.linalg.norm(v) + 1e-300
        involved = [i for i in range(len(nat_names)) if abs(moved[i]) > 0.05 * ref[i]]
        if not involved:
            continue
        undetermined.update(involved)
        u_involved = [u_names[j] for j in range(p) if abs(Vt[null_rows[k], j]) > 0.2]
        messages.append(_explain([nat_names[i] for i in involved], model, False)
                        + (f" [unconstrained: {', '.join(u_involved)}]" if u_involved else ""))
    d = np.sqrt(np.maximum(np.diag(cov_nat), 1e-300))
    corr = cov_nat / np.outer(d, d)
    for i in undetermined:
        corr[i, :] = np.nan
        corr[:, i] = np.nan
    return {"rank": rank, "n_free": p, "condition_number": cond,
            "singular_values": s.tolist(), "unidentified": messages,
            "undetermined": sorted(undetermined), "std": std, "cov": cov_nat,
            "correlation": corr, "noise_sigma": math.sqrt(sigma2), "rss": rss, "n": n}


def image_metrics(fit: np.ndarray, target: np.ndarray, mask: np.ndarray) -> dict:
    """RMSE/PSNR (linear), SSIM (sRGB) and mean CIEDE2000 over ``mask`` (H, W) pixels."""
    import colour
    from skimage.metrics import structural_similarity

    from ._io import linear_to_srgb

    fit = np.asarray(fit, np.float64)
    target = np.asarray(target, np.float64)
    m = np.asarray(mask, bool)
    diff = (fit - target)[m]
    rmse = float(np.sqrt(np.mean(diff**2))) if diff.size else math.nan
    peak = float(np.max(target[m])) if m.any() else 1.0
    psnr = float(20 * math.log10(peak / rmse)) if rmse > 0 else math.inf
    a = linear_to_srgb(np.clip(fit, 0.0, 1.0))
    b = linear_to_srgb(np.clip(target, 0.0, 1.0))
    win = min(7, *[d if d % 2 else d - 1 for d in a.shape[:2]])
    ssim = float(structural_similarity(a, b, data_range=1.0, channel_axis=-1, win_size=win))
    with np.errstate(all="ignore"):
        lab_a = colour.XYZ_to_Lab(colour.sRGB_to_XYZ(a[m], apply_cctf_decoding=True))
        lab_b = colour.XYZ_to_Lab(colour.sRGB_to_XYZ(b[m], apply_cctf_decoding=True))
        de = colour.delta_E(lab_a, lab_b, method="CIE 2000")
    return {"rmse": rmse, "psnr": psnr, "ssim": ssim,
            "delta_e2000": float(np.mean(de)) if np.size(de) else math.nan}


def bic(rss: float, n: int, k: int) -> float:
    """Bayesian information criterion for Gaussian residuals."""
    return float(n * math.log(max(rss, 1e-300) / n) + k * math.log(n))
