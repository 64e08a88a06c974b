"""The report figure (difflight._report): written for a plain fit and for a model selection,
with a text panel saying the status, the goodness check, how the target file was read and
the candidates' ranking."""

import numpy as np
import pytest
from fit_scenes import TRUE, _scene

import difflight as dl
from difflight._report import report_lines, save_report


@pytest.fixture(scope="module")
def selection(tmp_path_factory):
    """A 32x32 8-bit PNG of a d3d9 spot, selected among d3d9 and opengl with one spot."""
    scene = _scene(TRUE, res=32, subdiv=12)
    path = tmp_path_factory.mktemp("report") / "target.png"
    dl.write_image(str(path), np.asarray(dl.render(scene)))
    return dl.select_model(str(path), scene, free="theta,phi,falloff",
                           models=("d3d9", "opengl"), max_lights=1)


def _is_png(path) -> bool:
    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5000


def test_report_of_a_plain_fit(selection, tmp_path):
    result = selection.best
    save_report(result, str(tmp_path / "plain.png"))
    assert _is_png(tmp_path / "plain.png")
    text = "\n".join(report_lines(result))
    assert f"status: {result.status.value}" in text
    assert "chi2_red" in text and "chi2_model" in text and "autocorr" in text
    assert "target.png: PNG 8-bit, srgb curve, no EXIF rotation, colour space sRGB" in text
    assert "model selection" not in text


def test_report_of_a_selection(selection, tmp_path):
    result = selection.best
    save_report(result, str(tmp_path / "sel.png"), selection=selection)
    assert _is_png(tmp_path / "sel.png")
    lines = report_lines(result, selection)
    head = next(i for i, line in enumerate(lines) if line.startswith("model selection"))
    ranks = lines[head + 2:head + 4]
    assert ranks[0].split()[1:3] == ["d3d9", "1"] and ranks[1].split()[1:3] == ["opengl", "1"]
    assert ranks[0].split()[5] == "+0.0" and float(ranks[1].split()[5]) > 0  # dBIC
    assert any(line.startswith("model-error floor") for line in lines)
    # the CLI passes the result JSON (its "models" and "model_selection") instead
    doc = {"models": selection.table(), "model_selection": {
        "floor_rmse": selection.floor_rmse, "notes": list(selection.notes)}}
    assert report_lines(result, doc) == lines
    save_report(result, str(tmp_path / "doc.png"), selection=doc)
    assert _is_png(tmp_path / "doc.png")


def test_report_of_an_array_target(tmp_path):
    scene = _scene(TRUE, res=32, subdiv=12)  # the fixture's scene: its programs are reused
    result = dl.fit(np.asarray(dl.render(scene)), scene, free="theta,phi,falloff")
    save_report(result, str(tmp_path / "array.png"))
    assert _is_png(tmp_path / "array.png")
    assert any("an array" in line for line in report_lines(result))
