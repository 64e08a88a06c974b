"""Model selection (difflight._select): BIC over (model, number of spots) candidates."""

import numpy as np
from fit_scenes import TRUE, _scene

import difflight as dl


def test_model_selection_prefers_the_smallest_model_that_fits():
    scene = _scene(TRUE, res=32, subdiv=12)
    target = np.asarray(dl.render(scene))
    selection = dl.select_model(target, scene, free="theta,phi,falloff",
                                models=("d3d9", "opengl"))
    best, table = selection.best, selection.table()
    assert best.model == "d3d9"
    assert len(selection.candidates) == 4 and selection.get("opengl", 2).result.model == "opengl"
    assert (table[0]["model"], table[0]["lights"]) == ("d3d9", 1)
    assert [r["bic"] for r in table] == sorted(r["bic"] for r in table)


