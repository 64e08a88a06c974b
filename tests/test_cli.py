"""The ``difflight`` command line: renders end to end, bad input gets one line and exit 2."""

import os

import numpy as np
import pytest

from difflight._cli import main
from difflight._io import read_image

DEMO = os.path.join(os.path.dirname(__file__), "..", "data", "demo_scene.toml")


def run(args):
    """main() as the shell sees it: argparse errors exit through SystemExit."""
    try:
        return main(args)
    except SystemExit as e:
        return e.code


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    text = open(DEMO).read().replace("width = 256", "width = 48").replace(
        "height = 256", "height = 40").replace("subdivisions = 64", "subdivisions = 12")
    path = tmp_path_factory.mktemp("scene") / "small.toml"
    path.write_text(text)
    return path


def test_render_png_and_exr(small_scene, tmp_path):
    png, exr = tmp_path / "out.png", tmp_path / "out.exr"
    assert main(["render", str(small_scene), "--out", str(png), "--quiet"]) == 0
    assert main(["render", str(small_scene), "--out", str(exr), "--quiet"]) == 0
    a, b = read_image(png), read_image(exr)
    assert a.shape == b.shape == (40, 48, 3)
    assert b[20, 24].mean() > 0.3 > b[0, 0].mean()  # lit centre, dark corner
    # The PNG is the EXR through sRGB 8-bit: equal within one code step in sRGB space.
    np.testing.assert_allclose(a, b, atol=0.02)


def test_existing_output_needs_force(small_scene, tmp_path, capsys):
    out = tmp_path / "out.png"
    out.write_bytes(b"keep me")
    assert main(["render", str(small_scene), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "exists" in err and "--force" in err and len(err.strip().splitlines()) == 1
    assert out.read_bytes() == b"keep me"
    assert main(["render", str(small_scene), "--out", str(out), "--quiet", "--force"]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("args, needle", [
    (["render", "missing.toml", "--out", "x.png"], "not found"),
    (["render", DEMO, "--out", "/nonexistent-folder/x.png"], "does not exist"),
    (["render", DEMO, "--out", "x.bmp"], "bmp"),
    (["render", DEMO, "--out", "x.png", "--model", "phong"], "invalid choice"),
    (["frobnicate"], "invalid choice"),
])
def test_bad_input_one_line(args, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code = run(args)
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert needle in err.lower() and len(err.splitlines()) == 1, err
    assert "Traceback" not in err
