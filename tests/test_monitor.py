"""Progress and cancellation (difflight._monitor): the library prints nothing and installs
no handler unless given a monitor; a monitor's stop request ends the fit at its best point."""

import io
import signal

import numpy as np
import pytest
from fit_scenes import GUESS, TRUE, _scene

import difflight as dl


@pytest.fixture(scope="module")
def small():
    scene = _scene(TRUE)
    return scene, np.asarray(dl.render(scene))


def test_library_is_silent_and_leaves_signals_alone(small, capsys):
    scene, target = small
    before = signal.getsignal(signal.SIGINT)
    dl.fit(target, scene, lights=[GUESS], free="theta,phi")
    out = capsys.readouterr()
    assert out.out == "" and out.err == ""
    assert signal.getsignal(signal.SIGINT) is before


def test_print_monitor_lines(small):
    scene, target = small
    stream = io.StringIO()
    res = dl.fit(target, scene, dl.FitOptions(recheck=False), lights=[GUESS],
                 free="theta,phi", monitor=dl.PrintMonitor(stream))  # one solve (no refit)
    lines = [ln for ln in stream.getvalue().splitlines() if "iter" in ln]
    assert len(lines) == res.iterations + 1 and lines[0].split()[:2] == ["iter", "0"]


class _StopAfter(dl.Monitor):
    def __init__(self, n):
        self.n, self.seen = n, 0

    def progress(self, step, loss):
        self.seen = max(self.seen, step)

    def should_stop(self):
        return self.seen >= self.n


def test_stop_request_ends_at_the_best_point(small):
    scene, target = small
    res = dl.fit(target, scene, dl.FitOptions(max_steps=1000, rtol=0.0, atol=0.0, ftol=0.0),
                 lights=[GUESS], free="theta,phi,falloff", monitor=_StopAfter(1))
    assert res.status is dl.FitStatus.INTERRUPTED and "best point so far" in res.message
    assert res.iterations >= 1 and res.loss_history[-1] <= res.loss_history[0]


def test_signal_monitor_installs_and_restores_handlers():
    before = signal.getsignal(signal.SIGTERM)
    with dl.SignalMonitor(quiet=True) as m:
        assert signal.getsignal(signal.SIGTERM) is not before
        assert not m.should_stop()
        signal.raise_signal(signal.SIGTERM)
        assert m.should_stop() and m.signum == signal.SIGTERM
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGTERM)
    assert signal.getsignal(signal.SIGTERM) is before
