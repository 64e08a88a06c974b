"""Image files in and out: EXR, PNG and JPEG as linear RGB ``float32`` arrays of shape (H, W, 3).

Images are read as a viewer shows them, in difflight's working space: linear RGB with the
sRGB / Rec.709 primaries and the D65 white. EXR holds linear radiance, converted only when its
``chromaticities`` attribute names other primaries. PNG and JPEG hold encoded codes (8- or
16-bit) that are normalised, decoded to linear with the file's transfer curve (a lookup
table) and converted with one 3x3 matrix from the file's colour space: an embedded ICC profile
(sRGB, Display P3, Adobe RGB (1998), ProPhoto RGB, ITU-R BT.2020), PNG ``sRGB``/``gAMA``/
``cHRM``/``cICP`` chunks, or sRGB when the file says nothing; ``colourspace=`` overrides the
file (see `difflight._colour`). Colours outside sRGB's gamut come out above 1 or below 0 and
are kept. The EXIF Orientation tag (JPEG, PNG ``eXIf``) is applied: the array is upright.
The file's content picks the decoder, so a JPEG saved as ``.png`` still reads. Anything
wrong with a file raises `ImageError` with one line naming the file. Writing encodes by
extension (sRGB for PNG/JPEG, untagged) and is atomic: the image goes to a temporary file in
the target's folder, which then replaces the target, so a failed write leaves neither a
half-written file nor a changed target.

The heavy libraries (OpenEXR, scikit-image, Pillow, colour-science) are imported when first
needed.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import struct
import tempfile
import warnings
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import _colour
from ._colour import Colour, ColourError, linear_to_srgb, srgb_to_linear
from ._colour import _float as _float

__all__ = ["ImageError", "ImageInfo", "read_image", "read_image_with_info", "write_image",
           "srgb_to_linear", "linear_to_srgb", "COLOURSPACES"]  # fmt: skip

COLOURSPACES = _colour.COLOURSPACES  # the names colourspace= takes
_FORMATS = {".exr": "exr", ".png": "png", ".jpg": "jpeg", ".jpeg": "jpeg"}
_MAGIC = {"exr": b"v/1\x01", "png": b"\x89PNG\r\n\x1a\n", "jpeg": b"\xff\xd8\xff"}
_BIT_DEPTHS = {"exr": (32, 16), "png": (8, 16), "jpeg": (8,)}  # first is the default
ImagePath = str | os.PathLike[str]  # what the functions accept as a file name


class ImageError(ValueError):
    """A bad image file, or an image that cannot be written; the message is one line."""


@dataclass(frozen=True)
class ImageInfo:
    """What `read_image_with_info` learned about a file.

    ``bit_depth`` is 8 or 16 for PNG/JPEG (1, 2 or 4 for low-bit grey PNG), 16 (half) or 32
    (float) for EXR. ``encoding`` is the transfer curve the codes were decoded with (see
    `difflight._colour.decode`). ``clip_level`` is the linear value at which pixels were
    clipped when the file was made (1.0 for PNG/JPEG, whose brightest code means "this bright
    or brighter"), or None for EXR; it is in the file's own RGB, before ``matrix``.
    ``orientation`` is the EXIF Orientation tag applied (1: none; 6: stored turned a quarter
    counter-clockwise, as phones write). ``colourspace`` names the file's primaries and white
    (colour-science's name: ``"sRGB"`` is also Rec.709; ``"grey"``; ``"custom (...)"``),
    ``colour_source`` what said so (``"default"``, ``"ICC profile 'Display P3'"``, ``"PNG
    cHRM chunk"``, ``"colourspace 'adobe-rgb'"``, ...), and ``matrix`` the 3x3 matrix (rows)
    from the file's linear RGB to the working space, None for the identity.
    """

    path: str
    format: str  # "exr" | "png" | "jpeg"
    bit_depth: int
    encoding: str  # "linear" | "srgb" | "gamma G" | "adobe-rgb" | "prophoto" | "rec2020"
    clip_level: float | None
    orientation: int = 1
    colourspace: str = "sRGB"
    colour_source: str = "default"
    matrix: tuple | None = None

    def to_linear(self, codes: Any) -> np.ndarray:
        """Code values in [0, 1] to linear radiance with this file's transfer curve (in the
        file's own RGB: ``matrix`` is not applied)."""
        return _colour.decode(self.encoding, codes)


def _format_of(name: str) -> str:
    ext = os.path.splitext(name)[1]
    if ext.lower() not in _FORMATS:
        what = f"'{ext}'" if ext else "no extension"
        raise ImageError(f"{name}: unsupported image type ({what}); use .exr, .png, .jpg or .jpeg")
    return _FORMATS[ext.lower()]


def _count_nonfinite(rgb: np.ndarray) -> int:
    return int(np.count_nonzero(~np.isfinite(rgb).all(axis=-1)))


def _pixels(n: int) -> str:
    return f"{n} pixel{'s are' if n != 1 else ' is'}"


def read_image(path: ImagePath, *, allow_nonfinite: bool = False,
               colourspace: str | None = None) -> np.ndarray:
    """Read an EXR/PNG/JPEG file as linear RGB radiance, ``float32`` of shape (H, W, 3),
    upright and in the working space (see the module's docstring).

    ``colourspace``: None reads what the file says (untagged PNG/JPEG: sRGB; EXR: linear
    Rec.709). A name of `COLOURSPACES` (``srgb``, ``display-p3``, ``adobe-rgb``,
    ``prophoto``, ``rec2020``, or ``linear-`` one of them for linear codes) says what the
    codes are and overrides the file's own tags (ICC profile, PNG chunks, EXR chromaticities):
    use it for untagged files that are not sRGB, or files whose tags are wrong. For EXR only
    the primaries count (EXR values are linear).
    """
    return read_image_with_info(path, allow_nonfinite=allow_nonfinite,
                                colourspace=colourspace)[0]


def read_image_with_info(
    path: ImagePath, *, allow_nonfinite: bool = False, colourspace: str | None = None
) -> tuple[np.ndarray, ImageInfo]:
    """Like `read_image`, also returning an `ImageInfo` (format, bit depth, clip level,
    orientation, colour space)."""
    name = os.fspath(path)
    _format_of(name)
    if colourspace is not None and colourspace not in COLOURSPACES:
        raise ValueError(f"unknown colourspace {colourspace!r}; expected one of "
                         f"{', '.join(COLOURSPACES)}")
    if os.path.isdir(name):
        raise ImageError(f"{name}: is a folder, not an image file")
    try:
        with open(name, "rb") as fh:
            head = fh.read(32)
    except FileNotFoundError:
        raise ImageError(f"{name}: file not found") from None
    except OSError as e:
        raise ImageError(f"{name}: cannot open ({e.strerror or e})") from None
    if not head:
        raise ImageError(f"{name}: file is empty")
    fmt = next((f for f, magic in _MAGIC.items() if head.startswith(magic)), None)
    if fmt is None:
        raise ImageError(f"{name}: cannot read image (not a PNG/JPEG/EXR or truncated)")
    orientation = 1
    try:
        if fmt == "exr":
            rgb, depth, colour = _read_exr(name, colourspace)
        else:
            colour, orientation = _colour.file_colour(name, fmt, colourspace)
            rgb, depth = _read_srgb(name, fmt, head, colour.encoding)
            rgb = _colour.orient(rgb, orientation)
        rgb = _colour.apply_matrix(rgb, colour.matrix)
    except ImageError:
        raise
    except ColourError as e:
        raise ImageError(f"{name}: {e}") from None
    except Exception as e:  # the decoders raise anything from OSError to IndexError
        reason = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise ImageError(f"{name}: cannot read image (bad {fmt.upper()}: {reason})") from None
    if not allow_nonfinite and (bad := _count_nonfinite(rgb)):
        raise ImageError(f"{name}: {_pixels(bad)} NaN or infinite")
    clip = None if fmt == "exr" else 1.0
    return rgb, ImageInfo(name, fmt, depth, colour.encoding, clip, orientation, colour.space,
                          colour.source, colour.matrix)


def _read_exr(name: str, colourspace: str | None) -> tuple[np.ndarray, int, Colour]:
    import OpenEXR

    with OpenEXR.File(name, separate_channels=True) as f:
        if not f.parts:  # a truncated file prints a warning and gives no parts, no exception
            raise RuntimeError("no readable image part")
        chans = {k: np.asarray(c.pixels) for k, c in f.parts[0].channels.items()}
        header = f.parts[0].header
        data_win, display_win = header.get("dataWindow"), header.get("displayWindow")
        chroma = header.get("chromaticities")
    colour = _colour.exr_colour(chroma, colourspace)
    if all(k in chans for k in "RGB"):  # separate_channels: never an interleaved "RGB(A)"
        planes = [chans[k] for k in "RGB"]
    elif "Y" in chans and not {"RY", "BY"} & chans.keys():
        planes = [chans["Y"]] * 3
    else:
        found = ", ".join(sorted(chans)) or "none"
        raise ImageError(f"{name}: expected R, G, B (or Y) channels, found {found}")
    if len({p.shape for p in planes}) != 1 or planes[0].ndim != 2:
        raise ImageError(f"{name}: subsampled or mismatched channels are not supported")
    depth = 16 if all(p.dtype == np.float16 for p in planes) else 32
    rgb = np.stack(planes, axis=-1).astype(np.float32)
    if data_win is not None and display_win is not None:
        rgb = _display_window(name, rgb, data_win, display_win)
    return rgb, depth, colour


def _display_window(name: str, rgb: np.ndarray, data_win, display_win) -> np.ndarray:
    """The pixels of the EXR's display window (the image as viewers show it), cut from the
    data window's pixels; a display window the data does not cover is refused, not padded."""
    (dx0, dy0), (dx1, dy1) = (tuple(int(v) for v in c) for c in data_win)
    (vx0, vy0), (vx1, vy1) = (tuple(int(v) for v in c) for c in display_win)
    if (dx0, dy0, dx1, dy1) == (vx0, vy0, vx1, vy1):
        return rgb
    if not (dx0 <= vx0 and dy0 <= vy0 and dx1 >= vx1 and dy1 >= vy1):
        raise ImageError(f"{name}: the data window ({dx0},{dy0})-({dx1},{dy1}) does not cover "
                         f"the display window ({vx0},{vy0})-({vx1},{vy1}): part of the image "
                         "has no pixels")
    return rgb[vy0 - dy0: vy1 - dy0 + 1, vx0 - dx0: vx1 - dx0 + 1]


def _read_srgb(name: str, fmt: str, head: bytes, encoding: str = "srgb"
               ) -> tuple[np.ndarray, int]:
    import skimage.io

    bits, ctype = (head[24], head[25]) if fmt == "png" and head[12:16] == b"IHDR" else (0, -1)
    if ctype == 4:  # Pillow turns 16-bit grey+alpha into RGBA, so check the header
        raise ImageError(f"{name}: expected 3 colour channels (RGB), got 2 (grey+alpha)")
    with warnings.catch_warnings():  # a damaged EXIF block is ignored, as viewers do
        warnings.simplefilter("ignore", UserWarning)
        codes = (_read_png16_rgb(name) if bits == 16 and ctype in (2, 6)
                 else skimage.io.imread(name))
    if codes.ndim == 2:
        codes = codes[..., None]
    chans = codes.shape[-1] if codes.ndim == 3 else 0
    if chans not in (1, 3, 4) or (chans == 4 and fmt == "jpeg"):
        what = {2: "2 (grey+alpha)", 4: "4 (CMYK)"}.get(chans, f"an array of shape {codes.shape}")
        raise ImageError(f"{name}: expected 3 colour channels (RGB), got {what}")
    if codes.dtype == np.bool_:  # 1-bit PNG
        codes = codes.astype(np.uint8) * np.uint8(255)
    if codes.dtype not in (np.uint8, np.uint16):
        raise ImageError(f"{name}: unsupported pixel type {codes.dtype}")
    top = np.iinfo(codes.dtype).max
    lut = _colour.decode(encoding, np.arange(top + 1, dtype=np.float32) / np.float32(top))
    rgb = lut[codes[..., :3] if chans >= 3 else np.repeat(codes, 3, axis=-1)]
    if bits in (1, 2, 4) and ctype != 3:  # low-bit grey PNG (palette images index 8 bits)
        return rgb, int(bits)
    return rgb, 16 if top == 65535 else 8


def _read_png16_rgb(name: str) -> np.ndarray:
    """16-bit RGB(A) PNG as uint16: Pillow (behind skimage) would silently cut it to 8 bits.

    Pillow's C decoder still undoes the PNG filters; we run it twice, unpacking the high bytes
    ("RGB;16B") and then the low bytes (the little-endian unpacker "RGB;16L" picks byte 1).
    """
    from PIL import Image

    planes = []
    for order in ("16B", "16L"):
        with Image.open(name) as im:
            (tile,) = im.tile
            if tile[3] != f"{im.mode};16B":
                raise RuntimeError(f"unexpected 16-bit PNG layout {tile[3]!r}")
            raw = f"{im.mode};{order}"
            im.tile = [tile._replace(args=raw) if hasattr(tile, "_replace") else (*tile[:3], raw)]
            im.load()
            planes.append(np.asarray(im, dtype=np.uint16))
    return (planes[0] << 8) | planes[1]


def _png16_bytes(codes: np.ndarray) -> bytes:
    """Encode uint16 (H, W, C), C in 1..4, as a 16-bit PNG (Pillow cannot write 16-bit RGB).

    Each row gets the filter with the smallest sum of |signed byte| (libpng's heuristic).
    """
    h, w, c = codes.shape
    bpp, width = 2 * c, 2 * c * w
    data = codes.astype(">u2").view(np.uint8).reshape(h, width).astype(np.int16)
    packer, prev = zlib.compressobj(6), np.zeros((1, width), np.int16)
    out = []
    for start in range(0, h, 256):  # blocks of rows bound the memory the filters need
        x = data[start : start + 256]
        up = np.concatenate([prev, x[:-1]])
        left = np.pad(x, ((0, 0), (bpp, 0)))[:, :width]
        upleft = np.pad(up, ((0, 0), (bpp, 0)))[:, :width]
        p = left + up - upleft
        pa, pb, pc = np.abs(p - left), np.abs(p - up), np.abs(p - upleft)
        paeth = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, upleft))
        cands = np.stack([x, x - left, x - up, x - ((left + up) >> 1), x - paeth]) & 0xFF
        scores = np.abs(cands.astype(np.uint8).view(np.int8).astype(np.int32)).sum(axis=-1)
        best = scores.argmin(axis=0)
        rows = cands[best, np.arange(len(x))].astype(np.uint8)
        out.append(packer.compress(np.concatenate([best[:, None].astype(np.uint8), rows], 1)))
        prev = x[-1:]
    out.append(packer.flush())

    ihdr = struct.pack(">IIBBBBB", w, h, 16, {1: 0, 2: 4, 3: 2, 4: 6}[c], 0, 0, 0)
    chunks = [(b"IHDR", ihdr), (b"IDAT", b"".join(out)), (b"IEND", b"")]
    return _MAGIC["png"] + b"".join(
        struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
        for kind, body in chunks
    )


def _encode(name: str, fmt: str, rgb: np.ndarray, depth: int) -> bytes:
    buf = io.BytesIO()
    if fmt == "exr":
        import OpenEXR

        with np.errstate(over="ignore"):
            px = rgb.astype(np.float16 if depth == 16 else np.float32)
        if bad := _count_nonfinite(px):
            limit = "half-float range (65504); use bit_depth=32" if depth == 16 else "float32 range"
            raise ImageError(f"{name}: {_pixels(bad)} beyond the {limit}")
        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        chans = {k: np.ascontiguousarray(px[..., i]) for i, k in enumerate("RGB")}
        with OpenEXR.File(header, chans) as f:
            f.write(buf)
        return buf.getvalue()
    srgb = np.clip(linear_to_srgb(rgb), 0.0, 1.0)
    if depth == 16:
        return _png16_bytes(np.rint(srgb * 65535.0).astype(np.uint16))
    from PIL import Image

    image = Image.fromarray(np.rint(srgb * 255.0).astype(np.uint8))
    if fmt == "png":
        image.save(buf, format="PNG")
    else:
        image.save(buf, format="JPEG", quality=95, subsampling=0)  # 4:4:4 keeps colour edges
    return buf.getvalue()


def write_image(
    path: ImagePath, image: Any, *, bit_depth: int | None = None, overwrite: bool = True
) -> None:
    """Write linear RGB ``image`` (H, W, 3), numpy or JAX, in the format the extension names.

    ``.exr``: float32 (``bit_depth`` None/32) or half (16). ``.png``: sRGB-encoded, clipped to
    [0, 1], 8-bit (None/8) or 16-bit (16). ``.jpg``/``.jpeg``: sRGB 8-bit, quality 95.
    """
    name = os.fspath(path)
    fmt = _format_of(name)
    rgb = np.asarray(image)
    if rgb.ndim != 3 or rgb.shape[-1] != 3 or 0 in rgb.shape or rgb.dtype.kind not in "fiub":
        raise ImageError(f"{name}: expected an (H, W, 3) image, got {rgb.shape} {rgb.dtype}")
    rgb = _float(rgb)
    if bad := _count_nonfinite(rgb):
        raise ImageError(f"{name}: {_pixels(bad)} NaN or infinite; not writing")
    depth = _BIT_DEPTHS[fmt][0] if bit_depth is None else bit_depth
    if depth not in _BIT_DEPTHS[fmt]:
        allowed = " or ".join(map(str, _BIT_DEPTHS[fmt]))
        raise ImageError(f"{name}: bit_depth {bit_depth} is not {allowed} for {fmt.upper()}")
    write_bytes_atomically(name, _encode(name, fmt, rgb, depth), overwrite=overwrite)


def check_output_path(name: str, *, overwrite: bool) -> None:
    """Fail early (before any work) if ``name`` cannot be written."""
    folder = os.path.dirname(os.path.abspath(name))
    if not os.path.isdir(folder):
        raise ImageError(f"{folder}: output folder does not exist (writing {name})")
    if not overwrite and os.path.lexists(name):
        raise ImageError(f"{name}: file exists; pass --force to overwrite")
    if not os.access(folder, os.W_OK):
        raise ImageError(f"{name}: output folder is not writable")


def write_bytes_atomically(path: str | os.PathLike[str], payload: bytes, *,
                           overwrite: bool = True) -> None:
    """Write ``payload`` to a temporary file in the target's folder, then rename it onto the
    target: the output is written whole or not at all."""
    name = os.fspath(path)
    check_output_path(name, overwrite=overwrite)
    folder = os.path.dirname(os.path.abspath(name))
    base, ext = os.path.splitext(os.path.basename(name))
    try:
        fd, tmp = tempfile.mkstemp(suffix=ext, prefix=f".{base}.", dir=folder)
    except OSError as e:
        raise ImageError(f"{name}: cannot write ({e.strerror or e})") from None
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(payload)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, _new_file_mode(name))  # mkstemp makes 0600; act like a plain open()
        os.replace(tmp, name)
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(e, OSError):
            raise ImageError(f"{name}: cannot write ({e.strerror or e})") from None
        raise


def _new_file_mode(name: str) -> int:
    with contextlib.suppress(OSError):
        return os.stat(name).st_mode & 0o7777  # keep an existing target's permissions
    umask = os.umask(0o022)
    os.umask(umask)
    return 0o666 & ~umask


def finite_json(doc):
    """``doc`` with every NaN or infinite number replaced by ``null``; each replacement is
    named in ``doc["nonfinite"]`` (``"identifiability.condition_number: inf"``), so the JSON
    stays strict and says why a value is missing."""
    found: list[str] = []

    def walk(x, where):
        if isinstance(x, dict):
            return {k: walk(v, f"{where}.{k}" if where else str(k)) for k, v in x.items()}
        if isinstance(x, list | tuple):
            return [walk(v, f"{where}[{i}]") for i, v in enumerate(x)]
        if isinstance(x, float | np.floating) and not math.isfinite(float(x)):
            found.append(f"{where}: {float(x)}")
            return None
        if isinstance(x, np.floating | np.integer):
            return x.item()
        return x

    out = walk(doc, "")
    if found and isinstance(out, dict):
        out["nonfinite"] = found
    return out


def json_bytes(doc) -> bytes:
    """Strict JSON (no NaN or Infinity: see :func:`finite_json`), indented, with a newline."""
    return (json.dumps(finite_json(doc), indent=2, allow_nan=False) + "\n").encode()
