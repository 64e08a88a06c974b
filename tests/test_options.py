"""Fit settings (difflight._options): validated once, with one default each, the CLI's."""

import argparse

import numpy as np
import pytest

import difflight as dl
from difflight._cli import build_parser


@pytest.mark.parametrize("change, needle", [
    ({"model": "phong"}, "unknown model 'phong'"),
    ({"solver": "newton"}, "unknown solver 'newton'"),
    ({"shading": "flat"}, "unknown shading 'flat'"),
    ({"max_steps": 0}, "max_steps must be an integer in [1"),
    ({"max_steps": 2.5}, "max_steps must be an integer"),
    ({"multistart": 0}, "multistart must be an integer"),
    ({"rtol": -1.0}, "rtol must be a finite number >= 0"),
    ({"ftol": 2.0}, "ftol must be a finite number >= 0 and <= 1"),
    ({"learning_rate": 0.0}, "learning_rate must be a finite number > 0"),
    ({"levels": (0.5, 0.1)}, "black < white"),
    ({"mask": np.ones((2, 2, 3))}, "mask array must be (H, W)"),
    ({"mask": 3}, "mask must be 'auto', 'none', a path or an (H, W) array"),
    ({"exposure": "yes"}, "exposure must be True or False"),
])
def test_bad_options_are_refused_at_once(change, needle):
    with pytest.raises(ValueError) as e:
        dl.FitOptions(**change)
    assert needle in str(e.value)


def test_replace_validates_again():
    opts = dl.FitOptions(model="paper")
    assert opts.replace(max_steps=7).max_steps == 7 and opts.max_steps == 200
    with pytest.raises(ValueError, match="unknown model"):
        opts.replace(model="x")


def test_fit_refuses_old_keyword_style():
    with pytest.raises(TypeError):
        dl.fit("t.png", None, model="paper")
    with pytest.raises(ValueError, match="options must be a FitOptions"):
        dl.fit("t.png", None, {"model": "paper"})


def test_settings_are_json_values():
    s = dl.FitOptions(levels=(0, 1), mask=np.ones((4, 4))).settings()
    assert s["levels"] == [0.0, 1.0] and s["mask"] == "<array>" and s["model"] == "d3d9"


def _fit_parser():
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices["fit"]


def test_cli_defaults_are_the_options_defaults():
    args = _fit_parser().parse_args([])
    d = dl.FitOptions()
    assert (args.model, args.solver, args.shading, args.mask, args.max_steps, args.multistart,
            args.exposure) == (d.model, d.solver, d.shading, d.mask, d.max_steps, d.multistart,
                               d.exposure)
    assert tuple(args.free.split(",")) == dl.DEFAULT_FREE


def test_help_shows_every_default():
    text = _fit_parser().format_help()
    for needle in ("(default: 200)", "(default: lm)", "(default: d3d9)", "(default: auto)",
                   "(default: 1)", "default: the scene's"):
        assert needle in text, needle
