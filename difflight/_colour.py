"""What an image file's codes mean, and which way up it is shown.

difflight works in linear RGB with the sRGB / Rec.709 primaries and the D65 white (the
*working space*). A file's codes are decoded with its transfer curve (``encoding``: a lookup
table in `difflight._io`), then multiplied by one 3x3 matrix from the file's primaries to the
working ones, with a Bradford chromatic adaptation where the whites differ (ProPhoto RGB is
D50), as ICC colour management does. What the file says is read from, first to last:

* an explicit ``colourspace`` (one of `COLOURSPACES`; it overrides whatever the file says);
* a PNG ``cICP`` chunk (sRGB or Display P3 with the sRGB curve; others are refused);
* an embedded ICC profile (JPEG APP2, PNG ``iCCP``), recognised by its colorant tags (the
  primaries, D50-adapted) as the nearest of sRGB, Display P3, Adobe RGB (1998), ProPhoto RGB
  and ITU-R BT.2020, or by its description when it has no colorants; its tone curves must be
  that space's curve, sRGB's, linear or a pure gamma. Any other profile is refused, naming it;
* a PNG ``sRGB`` chunk; else ``gAMA`` (the power law) and ``cHRM`` (the primaries and white);
* a JPEG's EXIF ColorSpace "uncalibrated" with interoperability index R03 (a camera's Adobe
  RGB, DCF 2.0), or an EXR's ``chromaticities`` attribute;
* nothing: sRGB for PNG/JPEG, linear Rec.709 for EXR.

A gamut conversion can give values above 1 or below 0 (colours outside sRGB's gamut); they
are kept, not clipped. colour-science (about a second to import) is imported only when a
space other than sRGB is met. The EXIF Orientation tag (JPEG APP1, PNG ``eXIf``) says how the
stored pixels are turned and mirrored for display; `orient` applies it.
"""

from __future__ import annotations

import dataclasses
import io
import re
import struct
import warnings
from typing import Any

import numpy as np

__all__ = ["COLOURSPACES", "Colour", "ColourError", "srgb_to_linear", "linear_to_srgb"]

# --colourspace NAME -> colour-science's RGB_COLOURSPACES key; "linear-NAME": linear codes.
SPACES = {"srgb": "sRGB", "display-p3": "Display P3", "adobe-rgb": "Adobe RGB (1998)",
          "prophoto": "ProPhoto RGB", "rec2020": "ITU-R BT.2020"}
COLOURSPACES: tuple[str, ...] = (*SPACES, *(f"linear-{k}" for k in SPACES))
# Each space's transfer curve as an encoding name (see decode).
_CURVE = {"sRGB": "srgb", "Display P3": "srgb", "Adobe RGB (1998)": "adobe-rgb",
          "ProPhoto RGB": "prophoto", "ITU-R BT.2020": "rec2020"}
_CURVE_SPACE = {"adobe-rgb": "Adobe RGB (1998)", "prophoto": "ProPhoto RGB",
                "rec2020": "ITU-R BT.2020"}
# sRGB's colorants (columns: XYZ of R, G, B), Bradford-adapted to the ICC's D50 as profiles
# store them, and unadapted (D65) as a few old profiles do; checked against colour-science.
_SRGB_D50 = ((0.436041, 0.385113, 0.143046), (0.222485, 0.716905, 0.060610),
             (0.013920, 0.097067, 0.713913))
_SRGB_D65 = ((0.412391, 0.357584, 0.180481), (0.212639, 0.715169, 0.072192),
             (0.019331, 0.119195, 0.950532))
_ICC_D50 = (0.9642, 1.0, 0.8249)
COLORANT_TOLERANCE = 0.005  # max |XYZ|: the five are 0.06+ apart, DCI-P3 0.03 from P3
CURVE_TOLERANCE = 2e-3  # max |linear| difference; sRGB and gamma 2.2 differ by 0.0085
CHROMATICITY_TOLERANCE = 2e-3  # xy of the primaries and white (PNG cHRM, EXR header)
_ADVICE = ("convert the file to sRGB, or pass --colourspace NAME (colourspace= in Python) "
           "if you know what it holds")


class ColourError(ValueError):
    """A colour space difflight cannot read; the message is one line, without the file."""


@dataclasses.dataclass(frozen=True)
class Colour:
    """How to turn a file's codes into working-space linear RGB."""

    encoding: str  # the transfer curve: see decode
    space: str  # the primaries and white: colour-science's name, or "custom (...)"
    matrix: tuple | None = None  # file linear RGB -> working linear RGB; None: the identity
    source: str = "default"  # what said so


def _float(x: Any) -> np.ndarray:
    a = np.asarray(x)
    return a.astype(np.result_type(a.dtype, np.float32), copy=False)


def srgb_to_linear(x: Any) -> np.ndarray:
    """Decode sRGB values (0..1) to linear with the piecewise sRGB curve (IEC 61966-2-1);
    keeps float dtype. (The two-line standard formula, checked against colour-science's
    ``cctf_decoding`` in the tests; importing colour-science costs about a second.)"""
    a = _float(x)
    out = np.where(a <= 0.04045, a / 12.92, ((np.maximum(a, 0.04045) + 0.055) / 1.055) ** 2.4)
    return np.asarray(out, dtype=a.dtype)


def linear_to_srgb(x: Any) -> np.ndarray:
    """Encode linear values to sRGB with the piecewise sRGB curve (no clipping)."""
    a = _float(x)
    out = np.where(a <= 0.0031308, a * 12.92, 1.055 * np.maximum(a, 0.0031308) ** (1 / 2.4) - 0.055)
    return np.asarray(out, dtype=a.dtype)


def decode(encoding: str, codes: Any) -> np.ndarray:
    """Codes in [0, 1] to linear: ``"srgb"``, ``"linear"``, ``"gamma G"`` (a PNG-style file
    gamma: codes = linear^G), or a colour-science curve: ``"adobe-rgb"`` (gamma 563/256),
    ``"prophoto"`` (ROMM RGB), ``"rec2020"`` (the inverse BT.2020 OETF)."""
    if encoding == "srgb":
        return srgb_to_linear(codes)
    if encoding == "linear":
        return _float(codes)
    if encoding.startswith("gamma "):
        return _float(codes) ** np.float32(1.0 / float(encoding.split()[1]))
    a = _float(codes)
    cctf = _colour().RGB_COLOURSPACES[_CURVE_SPACE[encoding]].cctf_decoding
    return np.asarray(cctf(np.asarray(a, np.float64)), dtype=a.dtype)


def _gamma(file_gamma: float) -> str:
    return f"gamma {file_gamma:.6g}"


def _colour():
    import colour  # about a second: only for spaces other than sRGB
    return colour


# --- matrices ---------------------------------------------------------------------------------


def _to_working(primaries, white) -> tuple | None:
    """The 3x3 matrix from linear RGB of these xy primaries and white to the working space
    (Bradford adaptation), or None where it is the identity."""
    colour = _colour()
    sRGB = colour.RGB_COLOURSPACES["sRGB"]

    def space(p, w):  # matrices derived from the chromaticities: white maps to white exactly
        return colour.RGB_Colourspace("", p, w, use_derived_matrix_RGB_to_XYZ=True,
                                      use_derived_matrix_XYZ_to_RGB=True)

    try:
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = colour.matrix_RGB_to_RGB(space(primaries, white),
                                         space(sRGB.primaries, sRGB.whitepoint), "Bradford")
    except np.linalg.LinAlgError:
        m = np.full((3, 3), np.nan)
    if not np.all(np.isfinite(m)) or np.linalg.cond(m) > 1e4:
        raise ColourError("degenerate primaries (they do not span a colour triangle)")
    return None if np.allclose(m, np.eye(3), atol=1e-9) else tuple(map(tuple, m.tolist()))


def _space_matrix(space: str) -> tuple | None:
    if space == "sRGB":
        return None
    cs = _colour().RGB_COLOURSPACES[space]
    return _to_working(cs.primaries, cs.whitepoint)


def apply_matrix(rgb: np.ndarray, matrix: tuple | None) -> np.ndarray:
    """Working-space linear RGB from the file's linear RGB (float32; no clipping)."""
    m = None if matrix is None else np.asarray(matrix, np.float32)
    return np.ascontiguousarray(rgb) if m is None else np.matmul(rgb, m.T)


# --- explicit names, chromaticities -----------------------------------------------------------


def from_option(name: str, exr: bool = False) -> Colour:
    """``colourspace=NAME``: that space's primaries and curve (``linear-NAME``: linear codes;
    an EXR is linear whatever the name says, so only the primaries count)."""
    if name not in COLOURSPACES:
        raise ValueError(f"unknown colourspace {name!r}; expected one of "
                         f"{', '.join(COLOURSPACES)}")
    space = SPACES[name.removeprefix("linear-")]
    linear = exr or name.startswith("linear-")
    return Colour("linear" if linear else _CURVE[space], space, _space_matrix(space),
                  f"colourspace {name!r}")


def _known_chromaticities():
    yield "sRGB", ((0.64, 0.33), (0.30, 0.60), (0.15, 0.06)), (0.3127, 0.3290)
    colour = _colour()
    for name in SPACES.values():
        cs = colour.RGB_COLOURSPACES[name]
        yield name, cs.primaries, cs.whitepoint


def from_chromaticities(primaries, white, encoding: str, source: str) -> Colour:
    """The space of these xy ``primaries`` (R, G, B) and ``white``: named after the known
    space they match, the matrix built from the values given."""
    p, w = np.asarray(primaries, np.float64), np.asarray(white, np.float64)
    what = source.split(" and ")[0]  # "PNG cHRM chunk", "EXR chromaticities"
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(w)) and np.all(p[:, 1] > 0)
            and w[1] > 0):
        raise ColourError(f"invalid {what}: primaries {p.tolist()}, white {w.tolist()}")
    srgb = next(_known_chromaticities())
    if max(np.abs(p - srgb[1]).max(), np.abs(w - srgb[2]).max()) <= CHROMATICITY_TOLERANCE:
        return Colour(encoding, "sRGB", None, source)
    name = next((n for n, kp, kw in _known_chromaticities()
                 if max(np.abs(p - kp).max(), np.abs(w - kw).max()) <= CHROMATICITY_TOLERANCE),
                "custom (" + ", ".join(f"{x:.4g}" for x in [*p.ravel(), *w]) + ")")
    try:
        return Colour(encoding, name, _to_working(p, w), source)
    except ColourError as e:
        raise ColourError(f"invalid {what}: {e}") from None


def from_png_gamma(gamma: float, srgb: bool = True) -> str:
    """A PNG gAMA as an encoding: 1/2.2 (as most writers store sRGB) is the sRGB curve, unless
    a cHRM names other primaries (``srgb=False``: Adobe RGB's 0.45471 is its own power law)."""
    if not (np.isfinite(gamma) and gamma > 0):
        raise ColourError(f"invalid PNG gAMA value {gamma}")
    if abs(gamma - 1.0) < 1e-3:
        return "linear"
    return "srgb" if srgb and abs(gamma - 1 / 2.2) < 5e-3 else _gamma(gamma)


def from_cicp(data: bytes) -> Colour:
    """A PNG cICP chunk (ITU-T H.273 code points): sRGB or Display P3, full-range RGB with
    the sRGB curve or linear; others (BT.2020, PQ, HLG) are refused."""
    if len(data) != 4:
        raise ColourError("invalid PNG cICP chunk")
    prim, transfer, matrix, full = data
    space = {1: "sRGB", 12: "Display P3"}.get(prim)
    encoding = {13: "srgb", 8: "linear"}.get(transfer)
    if space is None or encoding is None or matrix != 0 or full != 1:
        raise ColourError(f"PNG cICP chunk (primaries {prim}, transfer {transfer}, matrix "
                          f"{matrix}, full range {full}) is not supported; {_ADVICE}")
    return Colour(encoding, space, _space_matrix(space), "PNG cICP chunk")


# --- ICC profiles -----------------------------------------------------------------------------


def _icc_tags(icc: bytes) -> dict[str, bytes]:
    (count,) = struct.unpack_from(">I", icc, 128)
    tags = {}
    for i in range(min(count, 200)):
        sig, offset, size = struct.unpack_from(">4sII", icc, 132 + 12 * i)
        tags[sig.decode("latin-1")] = icc[offset: offset + size]
    return tags


def _icc_curve(tag: bytes):
    """An ICC ``curv`` or ``para`` tone curve as (function of codes, gamma or None)."""
    kind = tag[:4]
    if kind == b"curv":
        (n,) = struct.unpack_from(">I", tag, 8)
        if n in (0, 1):
            g = 1.0 if n == 0 else struct.unpack_from(">H", tag, 12)[0] / 256.0
            return (lambda x: x**g), g
        table = np.frombuffer(tag, ">u2", n, 12) / 65535.0
        return (lambda x: np.interp(x, np.linspace(0.0, 1.0, n), table)), None
    if kind == b"para":
        # Y = (aX + b)^g + e for X >= d, else cX + f; the five types fix some of them
        (ftype,) = struct.unpack_from(">H", tag, 8)
        n = {0: 1, 1: 3, 2: 4, 3: 5, 4: 7}[ftype]
        v = [x / 65536.0 for x in struct.unpack_from(f">{n}i", tag, 12)]
        g, a, b, c, d, e, f = v + [1.0, 0.0, 0.0, 0.0, 0.0, 0.0][n - 1:]
        if ftype in (1, 2):  # below -b/a: 0 (type 1) or the offset c (type 2)
            e = f = c if ftype == 2 else 0.0
            c, d = 0.0, -b / a

        def para(x):
            return np.where(x >= d, np.maximum(a * x + b, 0.0) ** g + e, c * x + f)

        return para, (g if ftype == 0 else None)
    raise ValueError(f"tone curve type {kind!r}")


def _icc_encoding(desc: str, trcs: list[bytes], space: str | None) -> str:
    """The profile's tone curves as an encoding: the space's own curve, sRGB's or linear
    within CURVE_TOLERANCE, else a pure gamma; anything else is refused."""
    try:
        curves = [_icc_curve(t) for t in trcs]
    except (ValueError, KeyError, struct.error, ZeroDivisionError) as e:
        raise ColourError(f"embedded ICC profile {desc!r} has an unreadable tone curve ({e}); "
                          f"{_ADVICE}") from None
    x = np.linspace(0.0, 1.0, 1025)
    ys = [np.asarray(f(x), np.float64) for f, _ in curves]
    if any(np.abs(y - ys[0]).max() > CURVE_TOLERANCE for y in ys[1:]):
        raise ColourError(f"embedded ICC profile {desc!r} has a different tone curve per "
                          f"channel; {_ADVICE}")
    candidates = dict.fromkeys(([_CURVE[space]] if space else []) + ["srgb", "linear"])
    for encoding in candidates:
        if np.abs(decode(encoding, x).astype(np.float64) - ys[0]).max() <= CURVE_TOLERANCE:
            return encoding
    gammas = {g for _, g in curves}
    if len(gammas) == 1 and (g := gammas.pop()) is not None and g > 0:
        return _gamma(1.0 / g)
    raise ColourError(f"embedded ICC profile {desc!r} has a tone curve that is neither "
                      f"{space or 'its colour space'}'s, sRGB's, linear nor a pure gamma; "
                      f"{_ADVICE}")


def _known_colorants():
    yield "sRGB", np.asarray(_SRGB_D50), np.asarray(_SRGB_D65)
    colour = _colour()
    d50 = np.asarray(_ICC_D50)
    for name in list(SPACES.values())[1:]:
        cs = colour.RGB_COLOURSPACES[name]
        npm = colour.normalised_primary_matrix(cs.primaries, cs.whitepoint)
        cat = colour.adaptation.matrix_chromatic_adaptation_VonKries(
            colour.xy_to_XYZ(cs.whitepoint), d50, "Bradford")
        yield name, cat @ npm, npm


def _match_colorants(colorants: np.ndarray) -> str | None:
    for name, adapted, plain in _known_colorants():  # sRGB first: no colour-science for it
        if min(np.abs(colorants - adapted).max(),
               np.abs(colorants - plain).max()) <= COLORANT_TOLERANCE:
            return name
    return None


_DESCRIPTIONS = (("srgb", "sRGB"), ("displayp3", "Display P3"), ("adobergb", "Adobe RGB (1998)"),
                 ("prophoto", "ProPhoto RGB"), ("rommrgb", "ProPhoto RGB"),
                 ("bt2020", "ITU-R BT.2020"), ("rec2020", "ITU-R BT.2020"))


def from_icc(icc: bytes) -> Colour:
    """An embedded ICC profile as a known space (or a ColourError naming it)."""
    from PIL import ImageCms

    try:
        profile = ImageCms.ImageCmsProfile(io.BytesIO(icc))
        desc = (ImageCms.getProfileDescription(profile) or "unnamed").strip()
        p = profile.profile
        kind, tags = p.xcolor_space.strip(), _icc_tags(icc)
    except Exception:
        raise ColourError("embedded ICC profile is unreadable (damaged); " + _ADVICE) from None
    source = f"ICC profile {desc!r}"
    if kind == "GRAY" and "kTRC" in tags:
        return Colour(_icc_encoding(desc, [tags["kTRC"]], None), "grey", None, source)
    if kind != "RGB":
        raise ColourError(f"embedded ICC profile {desc!r} is for {kind} data, not RGB; "
                          + _ADVICE)
    cols = [p.red_colorant, p.green_colorant, p.blue_colorant]
    if all(cols):
        space = _match_colorants(np.array([c[0] for c in cols], np.float64).T)
    else:  # a LUT-based profile without colorants: its description must name the space
        key = re.sub(r"[^a-z0-9]", "", desc.lower())
        space = next((s for k, s in _DESCRIPTIONS if k in key), None)
    if space is None:
        raise ColourError(f"embedded ICC profile {desc!r} matches none of the colour spaces "
                          f"difflight knows ({', '.join(SPACES.values())}); {_ADVICE}")
    trcs = [tags.get(t) for t in ("rTRC", "gTRC", "bTRC")]
    encoding = _icc_encoding(desc, trcs, space) if all(trcs) else _CURVE[space]
    return Colour(encoding, space, _space_matrix(space), source)


def file_colour(name: str, fmt: str, colourspace: str | None) -> tuple[Colour, int]:
    """What a PNG/JPEG says about its codes (see `difflight._colour`), and its EXIF
    orientation."""
    from PIL import Image

    with Image.open(name) as im:
        info = dict(im.info)
        late = png_chunks(name, (b"eXIf", b"cICP")) if fmt == "png" else {}
        try:  # a damaged EXIF block is ignored, as viewers do
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # Pillow's "Corrupt EXIF data"
                exif = im.getexif() if fmt == "jpeg" else None
                if b"eXIf" in late:
                    exif = Image.Exif()
                    exif.load(late[b"eXIf"])
                    exif.get(0x0112)
        except Exception:
            exif = None
    orientation = exif_orientation(exif)
    if colourspace is not None:
        return from_option(colourspace), orientation
    if b"cICP" in late:
        return from_cicp(late[b"cICP"]), orientation
    if info.get("icc_profile"):
        return from_icc(info["icc_profile"]), orientation
    if "srgb" in info:
        return Colour("srgb", "sRGB", None, "PNG sRGB chunk"), orientation
    encoding, source = "srgb", "default"
    if "chromaticity" in info:  # white x, y, then red, green, blue
        c = info["chromaticity"]
        source = "PNG cHRM chunk" + (" and gAMA" if "gamma" in info else "")
        space = from_chromaticities((c[2:4], c[4:6], c[6:8]), c[0:2], encoding, source)
        if "gamma" in info:
            space = dataclasses.replace(space, encoding=from_png_gamma(
                float(info["gamma"]), srgb=space.space == "sRGB"))
        return space, orientation
    if "gamma" in info:
        encoding, source = from_png_gamma(float(info["gamma"])), "PNG gAMA chunk"
    if source == "default" and exif_adobe_rgb(exif):
        return (Colour("adobe-rgb", "Adobe RGB (1998)", _space_matrix(
            "Adobe RGB (1998)"), "EXIF ColorSpace (DCF Adobe RGB)"), orientation)
    return Colour(encoding, "sRGB", None, source), orientation


def png_chunks(name: str, kinds: tuple[bytes, ...]) -> dict[bytes, bytes]:
    """The bodies of the PNG chunks of these kinds, wherever they are (eXIf may follow the
    image data, which Pillow reads only on a full decode); other chunks are skipped."""
    found: dict[bytes, bytes] = {}
    with open(name, "rb") as fh:
        fh.seek(8)
        while len(head := fh.read(8)) == 8:
            length, kind = struct.unpack(">I4s", head)
            if kind == b"IEND":
                break
            if kind in kinds and length < 1 << 24:
                found.setdefault(kind, fh.read(length))
                fh.seek(4, 1)
            else:
                fh.seek(length + 4, 1)
    return found


def exr_colour(chroma, colourspace: str | None) -> Colour:
    """An EXR's space: ``colourspace`` (primaries only), else its ``chromaticities``
    attribute (red, green, blue, white x, y), else Rec.709."""
    if colourspace is not None:
        return from_option(colourspace, exr=True)
    if chroma is None:
        return Colour("linear", "sRGB")
    c = [float(v) for v in chroma]
    return from_chromaticities((c[0:2], c[2:4], c[4:6]), c[6:8], "linear",
                               "EXR chromaticities")


# --- EXIF ---------------------------------------------------------------------------------------


def exif_orientation(exif) -> int:
    """The EXIF Orientation tag (1-8) of a Pillow ``Image.Exif``; 1 if absent or invalid."""
    value = exif.get(0x0112, 1) if exif is not None else 1
    return int(value) if isinstance(value, int) and 1 <= value <= 8 else 1


def exif_adobe_rgb(exif) -> bool:
    """A camera's Adobe RGB without a profile (DCF 2.0): ColorSpace 0xFFFF, InteropIndex R03."""
    if exif is None:
        return False
    try:
        if exif.get_ifd(0x8769).get(0xA001) != 0xFFFF:
            return False
        return str(exif.get_ifd(0xA005).get(0x0001, "")).strip("\x00 ") == "R03"
    except Exception:  # a damaged EXIF block says nothing about colour
        return False


def orient(a: np.ndarray, orientation: int) -> np.ndarray:
    """The stored pixels (H, W, ...) turned and mirrored as the EXIF Orientation says, so the
    image is upright as a viewer shows it (as Pillow's ``ImageOps.exif_transpose``)."""
    if orientation in (5, 6, 7, 8):
        a = a.swapaxes(0, 1)  # transpose: 5 is that alone
    flip = {2: (1,), 3: (0, 1), 4: (0,), 6: (1,), 7: (0, 1), 8: (0,)}.get(orientation, ())
    return np.flip(a, flip) if flip else a
