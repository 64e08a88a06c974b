"""Progress and cancellation of a solve: :class:`Monitor`.

The library prints nothing and installs no signal handler: a fit reports to the monitor it
is given. The default :class:`Monitor` is silent and never stops; :class:`PrintMonitor`
writes one line per iteration to a stream; :class:`SignalMonitor` (what the command line
uses) also turns the first Ctrl-C, SIGTERM or SIGHUP into a request to stop at the current
point, and a second one into ``KeyboardInterrupt``.

:class:`DeviceError` is what a fit raises when the device itself fails (out of its memory, a
cuBLAS or cuSOLVER handle that cannot be made): not an answer about the target, so it is
never recorded as a fit's status.
"""

from __future__ import annotations

import signal
import sys
import threading
from typing import TextIO

__all__ = ["DeviceError", "Monitor", "PrintMonitor", "SignalMonitor", "device_failure"]

# The signals that stop a solve at its best point: Ctrl-C, a scheduler's or `kill`'s SIGTERM,
# a closed terminal's SIGHUP (where the platform has them).
STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP")
                     if hasattr(signal, n))


class DeviceError(RuntimeError):
    """The device failed during a fit (XLA's runtime error, not a numerically extreme
    step): the fit has no answer, and running it again once the device is free may give
    one. On an H100 held by another process (JAX preallocates 75% of a GPU's memory), the
    solve's cuSOLVER handle could not be made and every fit of a batch had ended
    ``nonfinite`` and been recorded as done (session 21)."""


def device_failure(e: BaseException) -> bool:
    """Whether ``e`` is the device failing: a :class:`DeviceError`, or XLA's runtime error
    (``JaxRuntimeError``: out of memory, an internal error of a GPU library) that is not
    one of Equinox's checks inside a compiled program (a solver's non-finite step raises
    those, and a fit ends ``nonfinite`` on them)."""
    if isinstance(e, DeviceError):
        return True
    return (type(e).__name__ in ("JaxRuntimeError", "XlaRuntimeError")
            and "EquinoxRuntimeError" not in str(e))


def device_message(e: BaseException) -> str:
    """One line for a device failure ``e``: what failed and what to try (a
    :class:`DeviceError`'s own message, which is that line already)."""
    first = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
    if isinstance(e, DeviceError):
        return first
    return (f"the device failed ({first}); this says nothing about the target: free the "
            "device (another process may hold its memory: run one process per GPU, or set "
            "XLA_PYTHON_CLIENT_PREALLOCATE=false in each) and run again")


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
