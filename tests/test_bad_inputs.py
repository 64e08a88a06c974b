"""Every bad input of the README's table gets exit code 2 and one line naming the problem,
never a traceback, and leaves its input files as they were."""

import hashlib
import os

import pytest
from bad_inputs import CASES, run_case, setup_dir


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


@pytest.mark.parametrize("what, build, code, needle", CASES, ids=[c[0] for c in CASES])
def test_bad_input(folder, what, build, code, needle):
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


def test_at_least_25_cases():
    assert len(CASES) >= 25
