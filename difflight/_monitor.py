"""Progress and cancellation of a solve: :class:`Monitor`.

The library prints nothing and installs no signal handler: a fit reports to the monitor it
is given. The default :class:`Monitor` is silent and never stops; :class:`PrintMonitor`
writes one line per iteration to a stream; :class:`SignalMonitor` (what the command line
uses) also turns the first Ctrl-C, SIGTERM or SIGHUP into a request to stop at the current
point, and a second one into ``KeyboardInterrupt``.
"""

from __future__ import annotations

import signal
import sys
import threading
from typing import TextIO

__all__ = ["Monitor", "PrintMonitor", "SignalMonitor"]

# The signals that stop a solve at its best point: Ctrl-C, a scheduler's or `kill`'s SIGTERM,
# a closed terminal's SIGHUP (where the platform has them).
STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP")
                     if hasattr(signal, n))


class Monitor:
    """Receives a fit's progress and may ask it to stop. Subclass and override.

    The solve runs in chunks of iterations (about 0.1 s each) and calls :meth:`should_stop`
    between chunks: when it returns True the fit ends at its current (best so far) point
    with status ``interrupted``.
    """

    def stage(self, name: str) -> None:
        """A solve stage begins (``"solve"``, ``"start 2/4"``, ``"censored"``, a candidate
        of model selection)."""

    def progress(self, step: int, loss: float) -> None:
        """The loss after ``step`` iterations of the current stage (the best member's, in a
        vectorized batch)."""

    def note(self, text: str) -> None:
        """A one-line message (a solve stopped by a runtime error, say)."""

    def should_stop(self) -> bool:
        """True to end the solve at its current point."""
        return False


class PrintMonitor(Monitor):
    """One line per iteration (and every stage and note) on ``stream`` (default stderr)."""

    def __init__(self, stream: TextIO | None = None):
        self.stream = stream

    def _say(self, text: str) -> None:
        print(text, file=self.stream or sys.stderr, flush=True)

    def stage(self, name: str) -> None:
        self._say(f"  {name}")

    def progress(self, step: int, loss: float) -> None:
        self._say(f"  iter {int(step):4d}  loss {float(loss):.6e}")

    def note(self, text: str) -> None:
        self._say(text)


class SignalMonitor(PrintMonitor):
    """A :class:`PrintMonitor` (silent with ``quiet``) that, inside its ``with`` block,
    handles Ctrl-C, SIGTERM and SIGHUP: the first asks the fit to stop at its current point
    (``signum`` records which), a second raises ``KeyboardInterrupt``. Outside the main
    thread no handler is installed."""

    def __init__(self, stream: TextIO | None = None, *, quiet: bool = False):
        super().__init__(stream)
        self.quiet = quiet
        self.signum = 0
        self._previous: dict = {}

    def _say(self, text: str) -> None:
        if not self.quiet:
            super()._say(text)

    def should_stop(self) -> bool:
        return self.signum != 0

    def _handler(self, signum, frame):
        if self.signum:
            raise KeyboardInterrupt
        self.signum = signum
        print(f"interrupt ({signal.Signals(signum).name}): stopping at the current point "
              "(again to abort)", file=self.stream or sys.stderr, flush=True)

    def __enter__(self) -> SignalMonitor:
        self.signum = 0
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handler) for s in STOP_SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous = {}
