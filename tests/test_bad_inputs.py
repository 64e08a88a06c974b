"""Every bad input of the table in docs/reliability.md gets exit code 2 and one line naming
the problem, never a traceback, and leaves its input files as they were; the document's table
is what the CLI prints (regenerate it with ``python tests/bad_inputs.py --write``)."""

import hashlib
import os

import pytest
from bad_inputs import CASES, doc_rows, machine_neutral, run_case, setup_dir, table_row


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    d = str(tmp_path_factory.mktemp("bad"))
    setup_dir(d)
    return d


def _digest(d):
    out = {}
    for name in sorted(os.listdir(d)):
        p = os.path.join(d, name)
        if os.path.isfile(p):
            out[name] = hashlib.sha1(open(p, "rb").read()).hexdigest()
    return out


@pytest.fixture(scope="module")
def documented():
    """The rows of the table in docs/reliability.md."""
    return doc_rows()


@pytest.mark.parametrize("what, build, code, needle", CASES, ids=[c[0] for c in CASES])
def test_bad_input(folder, documented, what, build, code, needle):
    before = _digest(folder)
    got, err = run_case(folder, build)
    lines = err.splitlines()
    assert got == code, err
    assert lines and needle in lines[-1], err
    assert len(lines) == 1, err  # one line, no traceback
    assert "Traceback" not in err
    after = _digest(folder)
    for name, digest in before.items():  # inputs untouched
        assert after.get(name) == digest, name
    # The document shows what the CLI prints (free memory masked: it is the machine's).
    k = [c[0] for c in CASES].index(what) + 1
    assert machine_neutral(documented[k - 1]) == machine_neutral(
        table_row(k, what, got, err, folder)), "run python tests/bad_inputs.py --write"


def test_document_lists_every_case(documented):
    assert len(documented) == len(CASES), "run python tests/bad_inputs.py --write"


def test_at_least_25_cases():
    assert len(CASES) >= 25


def test_render_too_large_for_memory_is_refused(tmp_path, capsys):
    """A camera whose render would not fit in free memory: one line with the size it needs,
    before anything is allocated (XLA's memory analysis of the compiled render)."""
    from bad_inputs import small_scene_text

    from difflight._cli import main

    scene = tmp_path / "big.toml"
    scene.write_text(small_scene_text().replace("width = 48", "width = 16000").replace(
        "height = 48", "height = 16000"))
    out = tmp_path / "big.exr"
    assert main(["render", str(scene), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rendering 16000x16000 pixels" in err[0] and "GiB" in err[0]
    assert "needs" in err[0] and "is free on" in err[0]
    assert not out.exists()
