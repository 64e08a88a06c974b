"""The table of bad inputs: each case builds its files, runs the CLI and states the exit code
and a piece of the one-line message. Used by tests/test_bad_inputs.py, which also checks the
table in docs/reliability.md against what the CLI prints, and by
``python tests/bad_inputs.py`` (prints the table, paths shown as DIR) or
``python tests/bad_inputs.py --write`` (replaces the table in docs/reliability.md)."""

from __future__ import annotations

import io
import os
import re
import sys
from contextlib import redirect_stderr, redirect_stdout

import numpy as np

from difflight._cli import fit_light_params, main
from difflight._io import write_image

DEMO = os.path.join(os.path.dirname(__file__), "..", "data", "demo_scene.toml")
# The document that holds the table, and the table's header row.
DOC = os.path.join(os.path.dirname(__file__), "..", "docs", "reliability.md")
HEADER = "| # | bad input | exit | message (DIR = the folder) |"


def small_scene_text() -> str:
    text = open(DEMO).read()
    return (text.replace("width = 256", "width = 48").replace("height = 256", "height = 48")
            .replace("subdivisions = 64", "subdivisions = 12"))


def setup_dir(d: str) -> None:
    """DIR/s.toml (a 48x48 demo scene) and DIR/t.png (its render)."""
    with open(os.path.join(d, "s.toml"), "w") as f:
        f.write(small_scene_text())
    assert main(["render", os.path.join(d, "s.toml"), "--out", os.path.join(d, "t.png"),
                 "--quiet"]) == 0


def _scene(d, name, old, new):
    text = small_scene_text()
    assert old in text, old
    with open(os.path.join(d, name), "w") as f:
        f.write(text.replace(old, new))
    return name


def _without(d, name, start, end):
    """The small scene with the text from ``start`` up to ``end`` removed."""
    text = small_scene_text()
    a, b = text.index(start), text.index(end)
    with open(os.path.join(d, name), "w") as f:
        f.write(text[:a] + text[b:])
    return name


def _write(d, name, data: bytes):
    with open(os.path.join(d, name), "wb") as f:
        f.write(data)
    return name


def _png(d, name, array, **kw):
    write_image(os.path.join(d, name), array, **kw)
    return name


def _grey_alpha(d, name):
    from PIL import Image

    Image.fromarray(np.zeros((48, 48, 2), np.uint8), mode="LA").save(os.path.join(d, name))
    return name


def _one_bit(d, name):
    from PIL import Image

    Image.fromarray(np.ones((48, 48), bool)).save(os.path.join(d, name))
    return name


def _nan_exr(d, name):
    img = np.full((48, 48, 3), 0.2, np.float32)
    img[3, 4, 1] = np.nan
    import OpenEXR

    chans = {c: np.ascontiguousarray(img[..., k]) for k, c in enumerate("RGB")}
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 chans).write(os.path.join(d, name))
    return name


def _window_exr(d, name):
    """A 48x48 data window that covers only part of a 64x48 display window."""
    import OpenEXR

    img = np.full((48, 48, 3), 0.2, np.float32)
    chans = {c: np.ascontiguousarray(img[..., k]) for k, c in enumerate("RGB")}
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
                  "dataWindow": ((0, 0), (47, 47)), "displayWindow": ((0, 0), (63, 47))},
                 chans).write(os.path.join(d, name))
    return name


def _lab_png(d, name):
    """The demo target with an embedded ICC profile for CIE Lab data, not RGB."""
    from PIL import Image, ImageCms

    with Image.open(os.path.join(d, "t.png")) as im:
        im.load()
        icc = ImageCms.ImageCmsProfile(ImageCms.createProfile("LAB")).tobytes()
        im.save(os.path.join(d, name), icc_profile=icc)
    return name


def _mystery_icc_jpg(d, name):
    """The demo target as a JPEG with an ICC profile of primaries no known space has."""
    from colour_files import icc_profile
    from PIL import Image

    icc = icc_profile("Mystery RGB", ((0.70, 0.29), (0.25, 0.70), (0.12, 0.08)),
                      (0.3127, 0.329))
    with Image.open(os.path.join(d, "t.png")) as im:
        im.convert("RGB").save(os.path.join(d, name), icc_profile=icc, quality=95)
    return name


def _turned_png(d, name):
    """A 48x40 image with EXIF orientation 6 (a phone's quarter turn): 40x48 upright."""
    from colour_files import exif_bytes
    from PIL import Image

    Image.fromarray(np.full((40, 48, 3), 90, np.uint8)).save(os.path.join(d, name),
                                                             exif=exif_bytes(6))
    return name


def _truncated(d, name):
    data = open(os.path.join(d, "t.png"), "rb").read()
    return _write(d, name, data[: len(data) // 2])


def _link(d, target, name):
    path = os.path.join(d, name)
    if not os.path.lexists(path):
        os.symlink(target, path)
    return name


def _obj(d, name, text):
    with open(os.path.join(d, name), "w") as f:
        f.write(text)
    return name


def _file_mesh_scene(d, name, mesh_file):
    text = small_scene_text()
    start = text.index("[[meshes]]")
    end = text.index("[[lights]]")
    mesh = (f'[[meshes]]\nkind = "file"\npath = "{mesh_file}"\nmaterial = "wall"\n\n')
    with open(os.path.join(d, name), "w") as f:
        f.write(text[:start] + mesh + text[end:])
    return name


FIT = ["--quiet"]

# (what, build(d) -> argv, exit code, piece of the message)
CASES = [
    ("missing target file", lambda d: ["nope.png", "--scene", "s.toml"], 2, "not found"),
    ("empty target file", lambda d: [_write(d, "e.png", b""), "--scene", "s.toml"], 2,
     "empty"),
    ("truncated PNG", lambda d: [_truncated(d, "half.png"), "--scene", "s.toml"], 2,
     "truncated"),
    ("not an image (text named .png)", lambda d: [_write(d, "x.png", b"hello\n"), "--scene",
                                                  "s.toml"], 2, "cannot read"),
    ("image of the wrong size", lambda d: [_png(d, "small.png", np.full((20, 30, 3), .3)),
                                           "--scene", "s.toml"], 2, "camera is 48x48"),
    ("wrong channel count (grey+alpha)", lambda d: [_grey_alpha(d, "ga.png"), "--scene",
                                                    "s.toml"], 2, "channels"),
    ("wrong bit depth (1-bit PNG)", lambda d: [_one_bit(d, "bw.png"), "--scene", "s.toml"],
     2, "1-bit"),
    ("NaN pixels in an EXR", lambda d: [_nan_exr(d, "nan.exr"), "--scene", "s.toml"], 2,
     "NaN"),
    ("all-black image", lambda d: [_png(d, "black.png", np.zeros((48, 48, 3))), "--scene",
                                   "s.toml"], 2, "black"),
    ("constant image", lambda d: [_png(d, "grey.png", np.full((48, 48, 3), 0.4)), "--scene",
                                  "s.toml"], 2, "constant"),
    ("fully clipped image", lambda d: [_png(d, "white.png", np.ones((48, 48, 3))), "--scene",
                                       "s.toml"], 2, "clipped"),
    ("missing scene file", lambda d: ["t.png", "--scene", "none.toml"], 2, "not found"),
    ("scene with a TOML syntax error", lambda d: ["t.png", "--scene",
                                                  _scene(d, "syn.toml", "[camera]", "[camera")],
     2, "syntax"),
    ("scene with an unknown key", lambda d: ["t.png", "--scene", _scene(
        d, "key.toml", "falloff = 1.0", "falof = 1.0")], 2, "unknown key 'falof'"),
    ("scene with a wrong type", lambda d: ["t.png", "--scene", _scene(
        d, "type.toml", "width = 48", 'width = "wide"')], 2, "'width'"),
    ("scene without [camera]", lambda d: ["t.png", "--scene", _without(
        d, "nocam.toml", "[camera]", "[ambient]")], 2, "[camera]"),
    ("camera inside/behind the wall", lambda d: ["t.png", "--scene", _scene(
        d, "inside.toml", "eye = [0.0, -3.0, 0.0]", "eye = [0.0, 0.5, 0.0]")], 2,
     "back of the geometry"),
    ("zero-length light direction", lambda d: ["t.png", "--scene", _scene(
        d, "dir.toml", "direction = [0.0, 1.0, 0.0]", "direction = [0.0, 0.0, 0.0]")], 2,
     "zero length"),
    ("Theta > Phi", lambda d: ["t.png", "--scene", _scene(
        d, "cone.toml", "theta_deg = 25.0", "theta_deg = 70.0")], 2, "must not exceed"),
    ("negative Falloff", lambda d: ["t.png", "--scene", _scene(
        d, "fall.toml", "falloff = 1.0", "falloff = -1.0")], 2, "falloff"),
    ("all-zero attenuation", lambda d: ["t.png", "--scene", _scene(
        d, "att.toml", "attenuation = [0.2, 0.0, 1.0]", "attenuation = [0.0, 0.0, 0.0]")], 2,
     "all zero"),
    ("mesh file missing", lambda d: ["t.png", "--scene", _file_mesh_scene(
        d, "nomesh.toml", "gone.obj")], 2, "not found"),
    ("mesh file with no faces", lambda d: ["t.png", "--scene", _file_mesh_scene(
        d, "noface.toml", _obj(d, "pts.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n"))], 2,
     "no faces"),
    ("no light in the scene", lambda d: ["t.png", "--scene", _without(
        d, "dark.toml", "[[lights]]", "[render]")], 2, "no [[lights]]"),
    ("a light the camera cannot see", lambda d: ["t.png", "--scene", _scene(
        d, "away.toml", "direction = [0.0, 1.0, 0.0]", "direction = [0.0, -1.0, 0.0]")], 2,
     "lights none of the fitted pixels"),
    ("unknown model", lambda d: ["t.png", "--scene", "s.toml", "--model", "phong"], 2,
     "invalid choice"),
    ("unknown solver", lambda d: ["t.png", "--scene", "s.toml", "--solver", "newton"], 2,
     "invalid choice"),
    ("unknown parameter name", lambda d: ["t.png", "--scene", "s.toml", "--free",
                                          "theta,gamma"], 2, "unknown parameter name"),
    ("mask of the wrong size", lambda d: ["t.png", "--scene", "s.toml", "--mask", _png(
        d, "m.png", np.ones((10, 10, 3)))], 2, "mask is 10x10"),
    ("output in a missing folder", lambda d: ["t.png", "--scene", "s.toml", "--out",
                                              "nodir/r.json"], 2, "does not exist"),
    ("output folder is a file", lambda d: ["t.png", "--scene", "s.toml", "--out",
                                           "t.png/r.json"], 2, "does not exist"),
    ("existing output without --force", lambda d: ["t.png", "--scene", "s.toml", "--out",
                                                   _write(d, "old.json", b"{}")], 2,
     "--force"),
    ("batch list missing", lambda d: ["--batch", "none.txt", "--out-dir", "."], 2,
     "batch list not found"),
    ("--out is the target", lambda d: ["t.png", "--scene", "s.toml", "--out", "t.png",
                                       "--force"], 2, "--out would overwrite the target"),
    ("--report is the target (through a link)", lambda d: ["t.png", "--scene", "s.toml",
                                                           "--report", _link(d, "t.png",
                                                                             "tl.png"),
                                                           "--force"], 2,
     "--report would overwrite the target"),
    ("--out is the scene", lambda d: ["t.png", "--scene", "s.toml", "--out", "s.toml",
                                      "--force"], 2, "--out would overwrite the scene file"),
    ("--out equal to --report", lambda d: ["t.png", "--scene", "s.toml", "--out", "o.png",
                                           "--report", "o.png"], 2,
     "--report would overwrite the --out output"),
    ("--max-steps 0", lambda d: ["t.png", "--scene", "s.toml", "--max-steps", "0"], 2,
     "--max-steps: must be in [1, 100000], got 0"),
    ("--max-steps 2147483648", lambda d: ["t.png", "--scene", "s.toml", "--max-steps",
                                          "2147483648"], 2, "must be in [1, 100000]"),
    ("--multistart 0", lambda d: ["t.png", "--scene", "s.toml", "--multistart", "0"], 2,
     "--multistart: must be in [1, 1000], got 0"),
    ("duplicate --free names", lambda d: ["t.png", "--scene", "s.toml", "--free",
                                          "theta,theta,phi"], 2,
     "'theta' given more than once"),
    ("report not a PNG", lambda d: ["t.png", "--scene", "s.toml", "--report", "r.txt"], 2,
     "--report writes a PNG figure"),
    ("EXR data window short of its display window", lambda d: [
        _window_exr(d, "win.exr"), "--scene", "s.toml"], 2, "does not cover the display"),
    ("PNG with an ICC profile for Lab data", lambda d: [_lab_png(d, "lab.png"), "--scene",
                                                        "s.toml"], 2, "for Lab data, not RGB"),
    ("a mesh too large for memory", lambda d: ["t.png", "--scene", _scene(
        d, "huge.toml", "subdivisions = 12", "subdivisions = 1000000000")], 2,
     "would make 1e+18 vertices"),
    ("sub-pixel samples below 1", lambda d: ["t.png", "--scene", "s.toml", "--samples", "0"],
     2, "samples must be an integer in [1, 16]"),
    ("negative optical blur", lambda d: ["t.png", "--scene", "s.toml", "--psf-sigma-px",
                                         "-1"], 2, "psf_sigma_px must be in [0, 64]"),
    ("samples in the scene file out of range", lambda d: ["t.png", "--scene", _scene(
        d, "ss.toml", "[render]", "[render]\nsamples = 40")], 2, "samples must be"),
    ("pixel_area in the scene file not a bool", lambda d: ["t.png", "--scene", _scene(
        d, "pa.toml", "[render]", "[render]\npixel_area = \"yes\"")], 2, "pixel_area"),
    ("JPEG with an ICC profile of an unknown colour space", lambda d: [
        _mystery_icc_jpg(d, "mystery.jpg"), "--scene", "s.toml"], 2,
     "'Mystery RGB' matches none of the colour spaces"),
    ("photo turned by its EXIF orientation to another size", lambda d: [
        _turned_png(d, "turned.png"), "--scene", "s.toml"], 2,
     "turned upright as its EXIF orientation tag 6 says"),
]


def run_case(d: str, build) -> tuple[int, str]:
    """Run one case in folder ``d``; (exit code, stderr)."""
    cwd = os.getcwd()
    os.chdir(d)
    err, out = io.StringIO(), io.StringIO()
    try:
        argv = build(d) + FIT
        with redirect_stderr(err), redirect_stdout(out):
            try:
                code = fit_light_params(argv)
            except SystemExit as e:
                code = e.code
    finally:
        os.chdir(cwd)
    return code, err.getvalue().strip()


def table_row(k: int, what: str, code: int, err: str, d: str) -> str:
    """Row ``k`` of the table: the case, its exit code and the last line of its stderr, with
    the folder ``d`` shown as DIR."""
    msg = err.splitlines()[-1] if err else ""
    msg = msg.replace(os.path.realpath(d), "DIR").replace(d, "DIR").replace("|", "\\|")
    return f"| {k} | {what} | {code} | `{msg}` |"


def markdown_table(d: str) -> str:
    rows = [HEADER, "|---|---|---|---|"]
    for k, (what, build, _, _) in enumerate(CASES, 1):
        rows.append(table_row(k, what, *run_case(d, build), d))
    return "\n".join(rows)


def machine_neutral(row: str) -> str:
    """A row with what depends on the machine (its free memory) masked."""
    return re.sub(r"[0-9.]+ GiB is free", "N GiB is free", row)


def _doc_span(lines: list[str]) -> tuple[int, int]:
    """(first, end) line indices of the table in the document, header and rule included."""
    start = lines.index(HEADER)
    end = start + 2
    while end < len(lines) and lines[end].startswith("|"):
        end += 1
    return start, end


def doc_rows(path: str = DOC) -> list[str]:
    """The table's rows in docs/reliability.md (without the header and the rule)."""
    with open(path, encoding="utf-8") as f:
        lines = f.read().splitlines()
    start, end = _doc_span(lines)
    return lines[start + 2:end]


def write_doc_table(table: str, path: str = DOC) -> None:
    """Replace the table in docs/reliability.md with ``table``."""
    with open(path, encoding="utf-8") as f:
        lines = f.read().splitlines()
    start, end = _doc_span(lines)
    with open(path, "w", encoding="utf-8") as f:
        f.write("\n".join(lines[:start] + table.splitlines() + lines[end:]) + "\n")


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        setup_dir(d)
        table = markdown_table(d)
    if "--write" in sys.argv[1:]:
        write_doc_table(table)
        print(f"wrote the table into {os.path.normpath(DOC)}")
    else:
        print(table)
