"""Report figure of a fit: target, fit, residual map and a profile through the spot centre."""

from __future__ import annotations

import io
import os

import numpy as np

from ._io import linear_to_srgb, write_bytes_atomically

__all__ = ["save_report"]


def save_report(result, path: str, *, overwrite: bool = True) -> None:
    """Write a PNG with, per target: target, fit (sRGB), residual (linear, diverging colour
    map) and the row through the brightest fitted pixel with both curves. Atomic write."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(result.targets)
    fig, axes = plt.subplots(n, 4, figsize=(14, 3.4 * n), squeeze=False)
    for row, (t, img) in enumerate(zip(result.targets, result.images)):
        target = t.image
        lum_t = target.mean(-1) * t.mask
        i, j = np.unravel_index(np.argmax(lum_t), lum_t.shape)
        ax = axes[row]
        ax[0].imshow(linear_to_srgb(np.clip(target, 0, 1)))
        ax[0].set_title(f"target {os.path.basename(t.source)}")
        ax[1].imshow(linear_to_srgb(np.clip(img, 0, 1)))
        ax[1].set_title(f"fit ({result.model}, {result.status.value})")
        res = (img - target).mean(-1)
        res = np.where(t.mask, res, np.nan)
        lim = float(np.nanmax(np.abs(res))) or 1e-6
        im = ax[2].imshow(res, cmap="RdBu_r", vmin=-lim, vmax=lim)
        ax[2].set_title("residual fit - target (linear)")
        fig.colorbar(im, ax=ax[2], fraction=0.046)
        for a in ax[:3]:
            a.axhline(i, color="y", lw=0.5)
            a.set_xticks([])
            a.set_yticks([])
        x = np.arange(target.shape[1])
        ax[3].plot(x, target[i].mean(-1), "k.", ms=3, label="target")
        ax[3].plot(x, img[i].mean(-1), "r-", lw=1, label="fit")
        ax[3].set_title(f"row {i} through the spot centre")
        ax[3].set_xlabel("column (px)")
        ax[3].set_ylabel("linear radiance")
        ax[3].legend()
    m = result.metrics
    nan = float("nan")
    rmse, psnr, ssim, de = ((m.rmse, m.psnr, m.ssim, m.delta_e2000) if m is not None
                            else (nan,) * 4)
    fig.suptitle(f"RMSE {rmse:.4g}  PSNR {psnr:.1f} dB  SSIM {ssim:.4f}  dE2000 {de:.3f}  "
                 f"iterations {result.iterations}")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    write_bytes_atomically(path, buf.getvalue(), overwrite=overwrite)

