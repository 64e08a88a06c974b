"""Report figure of a fit: target, fit, residual map and a profile through the spot centre,
and a text panel: the status, the goodness check, how each target file was read and, for a
model selection, the ranking of its candidates."""

from __future__ import annotations

import io
import math
import os
import textwrap

import numpy as np

from ._io import linear_to_srgb, write_bytes_atomically

__all__ = ["report_lines", "save_report"]


def _num(x, spec: str) -> str:
    return "n/a" if x is None or not math.isfinite(x) else format(x, spec)


def _file_line(i: int, t) -> str:
    """How target ``t`` was read (the JSON's ``target_files`` entry, in words)."""
    name = os.path.basename(str(getattr(t, "source", "<array>")))
    info = getattr(t, "info", None)
    if info is None:
        return f"target {i}: {name}: an array (linear RGB, nothing read)"
    orient = int(getattr(info, "orientation", 1))
    return (f"target {i}: {name}: {str(info.format).upper()} {info.bit_depth}-bit, "
            f"{info.encoding} curve, "
            + (f"EXIF orientation {orient} applied" if orient != 1 else "no EXIF rotation")
            + f", colour space {getattr(info, 'colourspace', 'sRGB')} "
            f"({getattr(info, 'colour_source', 'default')})")


def _ranking_rows(selection) -> tuple[list[dict], float | None, list[str]]:
    """(rows best first, floor RMSE, notes) of a ``dl.Selection`` or of a result JSON
    document holding ``models`` (and ``model_selection``), as ``--model all`` writes it."""
    if hasattr(selection, "table"):
        return selection.table(), selection.floor_rmse, list(selection.notes)
    extra = selection.get("model_selection") or {}
    return list(selection["models"]), extra.get("floor_rmse"), list(extra.get("notes", ()))


def report_lines(result, selection=None) -> list[str]:
    """The report's text panel: status and message, the goodness check, how each target
    file was read and, given a ``selection`` (a ``dl.Selection`` or a result JSON with
    ``models``), the candidates' ranking (model, spots, k, BIC, dBIC, RMSE, status)."""
    lines = [f"status: {result.status.value} ({result.model}, {result.iterations} iterations)"]
    lines += textwrap.wrap(result.message or "", 150, initial_indent="  ",
                           subsequent_indent="  ", max_lines=3, placeholder=" ...")
    g = result.goodness
    if g is None:
        lines.append("goodness: not computed (non-finite fit)")
    else:
        lines.append(f"goodness: chi2_red {_num(g.chi2_red, '.3g')} (noise), chi2_model "
                     f"{_num(g.chi2_model, '.3g')} (noise + {100 * g.model_error:g}% "
                     f"model-error floor), autocorr {_num(g.autocorr, '.2f')}, blob "
                     f"{100 * g.blob_fraction:.1f}%: "
                     + ("consistent with the image" if g.consistent else
                        "INCONSISTENT with the image (chi2_model > 3 and autocorr > 0.6)"))
    lines += [_file_line(i, t) for i, t in enumerate(result.targets)]
    if selection is not None:
        rows, floor, notes = _ranking_rows(selection)
        b0 = min((r["bic"] for r in rows if r.get("bic") is not None
                  and math.isfinite(r["bic"])), default=math.nan)
        lines += ["", "model selection (BIC with the model-error floor; first = chosen):",
                  f"{'rank':>4}  {'model':8} {'spots':>5} {'k':>3} {'BIC':>13} "
                  f"{'dBIC':>11} {'RMSE':>10}  status"]
        for i, r in enumerate(rows, 1):
            bic = r.get("bic")
            bic = math.nan if bic is None else bic
            lines.append(f"{i:4d}  {r['model']:8} {r['lights']:5d} {r['n_params']:3d} "
                         f"{_num(bic, '13.6g')} {_num(bic - b0, '+11.1f')} "
                         f"{_num(r.get('rmse'), '10.4g')}  {r['status']}")
        if floor is not None:
            lines.append(f"model-error floor: RMSE {floor:.4g}")
        for note in notes:
            lines += textwrap.wrap(note, 150, max_lines=2, placeholder=" ...")
    return lines


def save_report(result, path: str, *, overwrite: bool = True, selection=None) -> None:
    """Write a PNG with, per target: target, fit (sRGB), residual (linear, diverging colour
    map) and the row through the brightest fitted pixel with both curves; below them the
    text of :func:`report_lines` (status, goodness, how the files were read and, given a
    ``selection`` from ``dl.select_model`` or ``--model all``'s JSON, the ranking). Atomic
    write."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(result.targets)
    text = report_lines(result, selection)
    text_h = 0.19 * len(text) + 0.3
    fig = plt.figure(figsize=(14, 3.4 * n + text_h))
    grid = fig.add_gridspec(n + 1, 4, height_ratios=[3.4] * n + [text_h])
    axes = np.array([[fig.add_subplot(grid[r, c]) for c in range(4)] for r in range(n)])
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
    fig.suptitle(f"{result.status.value}: RMSE {rmse:.4g}  PSNR {psnr:.1f} dB  SSIM "
                 f"{ssim:.4f}  dE2000 {de:.3f}  iterations {result.iterations}")
    panel = fig.add_subplot(grid[n, :])
    panel.axis("off")
    panel.text(0.0, 1.0, "\n".join(text), family="monospace", fontsize=8.5, va="top",
               ha="left", transform=panel.transAxes)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    write_bytes_atomically(path, buf.getvalue(), overwrite=overwrite)

