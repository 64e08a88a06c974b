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


@pytest.fixture(scope="module")
def photo_files(tmp_path_factory):
    """Issue 15's photos: a 48x40 render under an orange light (an sRGB PNG, upright), the
    same stored as phones and wide-gamut cameras write it (turned, with EXIF orientation 6;
    in Display P3 with its ICC profile; in Display P3 untagged), one tagged 6 but stored
    upright, and a first guess with a white light and the cone off."""
    import colour_files as cf
    from PIL import Image

    d = tmp_path_factory.mktemp("photo")
    text = open(DEMO).read().replace("width = 256", "width = 48").replace(
        "height = 256", "height = 40").replace("subdivisions = 64", "subdivisions = 16").replace(
        "diffuse = [1.0, 1.0, 1.0]", "diffuse = [1.0, 0.55, 0.25]")
    (d / "true.toml").write_text(text)
    (d / "guess.toml").write_text(text.replace("theta_deg = 25.0", "theta_deg = 18.0").replace(
        "phi_deg = 50.0", "phi_deg = 58.0"))
    assert main(["render", str(d / "true.toml"), "--out", str(d / "upright.png"),
                 "--quiet"]) == 0
    with Image.open(d / "upright.png") as im:
        im.load()
    cf.stored_for(im, 6).save(d / "rot6.png", exif=cf.exif_bytes(6))
    im.save(d / "sideways.png", exif=cf.exif_bytes(6))
    codes = cf.encode_in(read_image(d / "upright.png"), "Display P3")
    Image.fromarray(codes).save(d / "p3.png", icc_profile=cf.space_profile("Display P3"))
    Image.fromarray(codes).save(d / "p3_untagged.png")
    return d


def _fitted(target, d, *extra, status="converged"):
    """(theta, phi, falloff, rmse) of a fit of ``target`` from the guess, which must end
    with ``status`` (exit code 0 for converged, else 1)."""
    out = d / (os.path.basename(target) + "".join(extra) + ".json")
    code = fit_light_params([str(target), "--scene", str(d / "guess.toml"), "--free",
                             "theta,phi,falloff", "--out", str(out), "--quiet", "--force",
                             *extra])
    doc = json.loads(out.read_text())
    assert (doc["status"], code) == (status, 0 if status == "converged" else 1)
    light = doc["lights"][0]
    return np.array([light["theta_deg"], light["phi_deg"], light["falloff"],
                     doc["metrics"]["rmse"]])


def test_cli_fit_photos_read_as_shown(photo_files, capsys):
    """Issue 15 end to end: a target turned by its EXIF orientation fits exactly as the
    upright one; a Display P3 one (profile embedded, or untagged with --colourspace) as the
    sRGB one within its 8-bit quantisation, while read as if sRGB its colours miss the
    light's and the fit ends model_mismatch (exit 1). A tagged image whose upright size is
    not the camera's says it was turned."""
    d = photo_files
    upright = _fitted(d / "upright.png", d)
    assert abs(upright[0] - 25) < 0.3 and abs(upright[1] - 50) < 0.3
    np.testing.assert_array_equal(_fitted(d / "rot6.png", d), upright)
    files = json.loads((d / "rot6.png.json").read_text())["target_files"]
    assert files[0]["orientation"] == 6 and files[0]["colourspace"] == "sRGB"
    p3 = _fitted(d / "p3.png", d)
    assert json.loads((d / "p3.png.json").read_text())["target_files"][0]["colourspace"] \
        == "Display P3"
    np.testing.assert_allclose(p3[:3], upright[:3], atol=0.05)
    assert p3[3] < 2 * upright[3]  # quantised in P3, then converted
    np.testing.assert_array_equal(_fitted(d / "p3_untagged.png", d, "--colourspace",
                                          "display-p3"), p3)
    # read as if sRGB its colours miss the light's: the fit says so (it used to exit 0)
    as_srgb = _fitted(d / "p3.png", d, "--colourspace", "srgb", status="model_mismatch")
    assert as_srgb[3] > 3 * upright[3]  # the profile matters
    assert fit_light_params([str(d / "sideways.png"), "--scene", str(d / "guess.toml"),
                             "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("sideways.png: image is 40x48 (turned upright as its EXIF orientation "
                        "tag 6 says; its pixels are stored 48x40) but the scene's camera is "
                        "48x40"), err
