"""Image files for the colour-space and orientation tests, made from scratch: ICC v2
matrix/TRC profiles with given primaries, white and tone curve (the layout of ICC.1:2001-04),
files encoded in a colour space with colour-science, and stored-rotated files with an EXIF
Orientation tag."""

from __future__ import annotations

import struct
import zlib

import numpy as np

ICC_D50 = (0.9642, 1.0, 0.8249)
SRGB_PARA = (2.4, 1 / 1.055, 0.055 / 1.055, 1 / 12.92, 0.04045)  # para type 3 of sRGB


def _s15(v: float) -> bytes:
    return struct.pack(">i", round(v * 65536))


def _xyz(xyz) -> bytes:
    return b"XYZ \0\0\0\0" + b"".join(_s15(v) for v in xyz)


def _desc(text: str) -> bytes:
    ascii_ = text.encode("ascii") + b"\0"
    return (b"desc\0\0\0\0" + struct.pack(">I", len(ascii_)) + ascii_
            + struct.pack(">II", 0, 0) + struct.pack(">HB", 0, 0) + b"\0" * 67)


def _curve(curve) -> bytes:
    """("gamma", g): curv with one u8.8 gamma; ("para", g, a, b, c, d): parametric type 3;
    ("table", fn, n): curv with n entries of fn on [0, 1]."""
    kind = curve[0]
    if kind == "gamma":
        return b"curv\0\0\0\0" + struct.pack(">IH", 1, round(curve[1] * 256)) + b"\0\0"
    if kind == "para":
        body = b"para\0\0\0\0" + struct.pack(">HH", 3, 0) + b"".join(_s15(v) for v in curve[1:])
        return body
    fn, n = curve[1], curve[2]
    table = np.clip(np.rint(fn(np.linspace(0.0, 1.0, n)) * 65535), 0, 65535).astype(">u2")
    return b"curv\0\0\0\0" + struct.pack(">I", n) + table.tobytes() + b"\0\0" * (n % 2)


def colorants_d50(primaries, white) -> np.ndarray:
    """The (3, 3) colorant matrix (columns R, G, B) Bradford-adapted to D50, as ICC stores."""
    import colour

    npm = colour.normalised_primary_matrix(primaries, white)
    cat = colour.adaptation.matrix_chromatic_adaptation_VonKries(
        colour.xy_to_XYZ(white), np.asarray(ICC_D50), "Bradford")
    return cat @ npm


def icc_profile(description: str, primaries=None, white=None, curve=("para", *SRGB_PARA)
                ) -> bytes:
    """A display-class ICC v2 matrix/TRC RGB profile (the three channels share one curve),
    or with no primaries a grey profile (its one curve as kTRC)."""
    trc = _curve(curve)
    tags = [(b"desc", _desc(description)), (b"cprt", b"text\0\0\0\0no copyright\0"),
            (b"wtpt", _xyz(ICC_D50))]
    if primaries is None:
        tags.append((b"kTRC", trc))
    else:
        m = colorants_d50(primaries, white)
        tags += [(b"rXYZ", _xyz(m[:, 0])), (b"gXYZ", _xyz(m[:, 1])), (b"bXYZ", _xyz(m[:, 2])),
                 (b"rTRC", trc), (b"gTRC", trc), (b"bTRC", trc)]
    offset = 128 + 4 + 12 * len(tags)
    table, data = [], b""
    for sig, body in tags:
        body += b"\0" * (-len(body) % 4)
        table.append(struct.pack(">4sII", sig, offset + len(data), len(body)))
        data += body
    size = offset + len(data)
    space = b"RGB " if primaries is not None else b"GRAY"
    header = (struct.pack(">I", size) + b"none" + struct.pack(">I", 0x02100000) + b"mntr"
              + space + b"XYZ "
              + struct.pack(">6H", 2024, 1, 1, 0, 0, 0) + b"acsp" + b"\0" * 24
              + struct.pack(">I", 0) + b"".join(_s15(v) for v in ICC_D50) + b"none")
    header += b"\0" * (128 - len(header))
    return header + struct.pack(">I", len(tags)) + b"".join(table) + data


def space_profile(name: str, curve=None) -> bytes:
    """A profile of one of colour-science's RGB colourspaces, with its own curve by default
    (sRGB's for Display P3, gamma 563/256 for Adobe RGB (1998), ROMM's 1.8 for ProPhoto, the
    BT.2020 OETF's inverse as a table for BT.2020)."""
    import colour

    cs = colour.RGB_COLOURSPACES[name]
    if curve is None:
        curve = {"Adobe RGB (1998)": ("gamma", 563 / 256), "ProPhoto RGB": ("gamma", 1.8),
                 "ITU-R BT.2020": ("table", cs.cctf_decoding, 1024)}.get(name,
                                                                         ("para", *SRGB_PARA))
    return icc_profile(name, cs.primaries, cs.whitepoint, curve)


def derived(name: str):
    """colour-science's colourspace ``name`` with its matrices derived from its chromaticities
    (as ICC profiles and difflight have them; colour-science keeps the standards' rounded
    matrices for sRGB, Adobe RGB (1998) and ProPhoto RGB, up to 3e-4 away)."""
    import colour

    cs = colour.RGB_COLOURSPACES[name]
    return colour.RGB_Colourspace(f"{name} (derived)", cs.primaries, cs.whitepoint,
                                  cctf_encoding=cs.cctf_encoding, cctf_decoding=cs.cctf_decoding,
                                  use_derived_matrix_RGB_to_XYZ=True,
                                  use_derived_matrix_XYZ_to_RGB=True)


def encode_in(linear_srgb: np.ndarray, name: str, bits: int = 8) -> np.ndarray:
    """Linear sRGB as integer codes of colour-science's colourspace ``name`` (Bradford)."""
    import colour

    rgb = colour.RGB_to_RGB(np.asarray(linear_srgb, np.float64), derived("sRGB"),
                            derived(name), "Bradford")
    rgb = derived(name).cctf_encoding(np.clip(rgb, 0.0, 1.0))
    top = 2**bits - 1
    return np.clip(np.rint(rgb * top), 0, top).astype(np.uint8 if bits == 8 else np.uint16)


def exif_bytes(orientation: int) -> bytes:
    from PIL import Image

    exif = Image.Exif()
    exif[0x0112] = orientation
    return exif.tobytes()


# How to store an upright image so that a viewer applying ``orientation`` shows it upright:
# the inverse of the display transform (Pillow's names; 5 and 7 are their own inverses too).
STORE = {1: None, 2: "FLIP_LEFT_RIGHT", 3: "ROTATE_180", 4: "FLIP_TOP_BOTTOM",
         5: "TRANSPOSE", 6: "ROTATE_90", 7: "TRANSVERSE", 8: "ROTATE_270"}


def stored_for(image, orientation: int):
    """A Pillow image turned so that EXIF ``orientation`` turns it back upright."""
    from PIL import Image

    op = STORE[orientation]
    return image if op is None else image.transpose(getattr(Image.Transpose, op))


def dcf_adobe_exif() -> bytes:
    """An EXIF block as a camera set to Adobe RGB writes it (DCF 2.0, no ICC profile):
    ColorSpace 0xFFFF (uncalibrated) in the Exif IFD and InteropIndex "R03" in the
    interoperability IFD that the Exif IFD points to. Little-endian TIFF layout, by hand
    (Pillow does not write a nested interoperability IFD)."""
    def ifd(entries, next_at):  # entries: (tag, type, count, 4-byte value)
        body = struct.pack("<H", len(entries))
        for tag, kind, count, value in entries:
            body += struct.pack("<HHI", tag, kind, count) + value
        return body + struct.pack("<I", next_at)

    ifd0_at = 8
    exif_at = ifd0_at + 2 + 12 + 4
    interop_at = exif_at + 2 + 2 * 12 + 4
    ifd0 = ifd([(0x8769, 4, 1, struct.pack("<I", exif_at))], 0)
    exif = ifd([(0xA001, 3, 1, struct.pack("<HH", 0xFFFF, 0)),
                (0xA005, 4, 1, struct.pack("<I", interop_at))], 0)
    interop = ifd([(0x0001, 2, 4, b"R03\0")], 0)
    return b"Exif\0\0" + b"II*\0" + struct.pack("<I", ifd0_at) + ifd0 + exif + interop


def png_chunk(kind: bytes, body: bytes) -> bytes:
    return (struct.pack(">I", len(body)) + kind + body
            + struct.pack(">I", zlib.crc32(kind + body)))


def with_chunks(png: bytes, chunks: list[tuple[bytes, bytes]], *, late: bool = False) -> bytes:
    """A PNG file with chunks added after IHDR (``late``: just before IEND, after the
    image data)."""
    extra = b"".join(png_chunk(k, b) for k, b in chunks)
    at = len(png) - 12 if late else 8 + 25  # IEND is 12 bytes; IHDR 25 after the signature
    assert png[at + 4: at + 8] == b"IEND" if late else png[12:16] == b"IHDR"
    return png[:at] + extra + png[at:]


def iccp(profile: bytes) -> tuple[bytes, bytes]:
    return b"iCCP", b"profile\0\0" + zlib.compress(profile)
