"""The ``difflight`` command line (difflight._cli): renders and fits end to end, bad input
gets one line and exit 2, --version, defaults in --help equal to FitOptions'."""

import json
import os

import numpy as np
import pytest

import difflight as dl
from difflight._cli import fit_light_params, main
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


@pytest.fixture(scope="module")
def demo_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("demo")
    text = open(os.path.join(os.path.dirname(__file__), "..", "data", "demo_scene.toml")).read()
    text = text.replace("width = 256", "width = 48").replace("height = 256", "height = 48")
    text = text.replace("subdivisions = 64", "subdivisions = 16")
    (d / "true.toml").write_text(text)
    (d / "guess.toml").write_text(text.replace("theta_deg = 25.0", "theta_deg = 18.0")
                                  .replace("phi_deg = 50.0", "phi_deg = 58.0"))
    assert main(["render", str(d / "true.toml"), "--out", str(d / "target.png"), "--quiet"]) == 0
    return d


def test_cli_fit_end_to_end(demo_files, capsys):
    d = demo_files
    code = fit_light_params([str(d / "target.png"), "--scene", str(d / "guess.toml"),
                             "--free", "theta,phi,falloff", "--out", str(d / "r.json"),
                             "--report", str(d / "r.png"), "--quiet"])
    assert code == 0
    doc = json.loads((d / "r.json").read_text())
    assert doc["status"] == "converged" and doc["model"] == "d3d9"
    for key in ("message", "iterations", "time_s", "lights", "std", "identifiability",
                "metrics"):
        assert key in doc
    assert abs(doc["lights"][0]["theta_deg"] - 25) < 0.3  # 8-bit sRGB target
    assert abs(doc["lights"][0]["phi_deg"] - 50) < 0.3
    assert (d / "r.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("extra, needle", [
    (["--free", "theta,bogus"], "unknown parameter name"),
    (["--out", "/nonexistent-dir/r.json"], "does not exist"),
])
def test_cli_fit_bad_input(demo_files, extra, needle, capsys):
    d = demo_files
    code = fit_light_params([str(d / "target.png"), "--scene", str(d / "guess.toml"),
                             "--quiet", *extra])
    err = capsys.readouterr().err.strip()
    assert code == 2 and needle in err and len(err.splitlines()) == 1, err


def test_cli_fit_missing_target(demo_files, capsys):
    d = demo_files
    code = fit_light_params([str(d / "nope.png"), "--scene", str(d / "guess.toml"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "nope.png" in err and len(err.splitlines()) == 1



@pytest.fixture()
def clipped_png(tmp_path):
    path = tmp_path / "white.png"
    dl.write_image(path, np.ones((48, 48, 3)))
    return path


def test_cli_all_clipped_image(demo_files, clipped_png, capsys):
    code = fit_light_params([str(clipped_png), "--scene", str(demo_files / "guess.toml"),
                             "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "clipped" in err and len(err.splitlines()) == 1, err


def test_cli_wrong_size_and_bad_scene(demo_files, tmp_path, capsys):
    small = tmp_path / "small.png"
    dl.write_image(small, np.full((20, 30, 3), 0.3))
    assert fit_light_params([str(small), "--scene", str(demo_files / "guess.toml"),
                             "--quiet"]) == 2
    assert "30x20" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[camera\n")
    assert fit_light_params([str(demo_files / "target.png"), "--scene", str(bad),
                             "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "bad.toml" in err and len(err.splitlines()) == 1




def test_version(capsys):
    assert run(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"difflight {dl.__version__}"
    with pytest.raises(SystemExit):
        fit_light_params(["--version"])
    assert capsys.readouterr().out.strip() == f"fit-light-params {dl.__version__}"


def test_batch_out_dir_is_made_when_its_parent_exists(demo_files, tmp_path, capsys):
    d = demo_files
    lst = tmp_path / "list.txt"
    lst.write_text(f"{d / 'target.png'} {d / 'guess.toml'}\n")
    out = tmp_path / "new"
    assert fit_light_params(["--batch", str(lst), "--out-dir", str(out), "--quiet",
                             "--free", "theta,phi"]) == 0
    assert (out / "batch.json").exists()
    capsys.readouterr()
    code = fit_light_params(["--batch", str(lst), "--out-dir", str(tmp_path / "a" / "b"),
                             "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "no parent folder" in err and len(err.splitlines()) == 1
