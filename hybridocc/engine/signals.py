"""Signals: training stops after the current step (:class:`StopFlag`); evaluation and prediction stop at
once with :class:`Interrupted` (:func:`interrupt_on_signals`), so every ``with atomic_open(...)`` block in
progress removes its temp file and the CLI prints one line."""

from __future__ import annotations

import signal
from contextlib import contextmanager

SIGNALS = (signal.SIGTERM, signal.SIGINT)

_RECEIVED: list[int] = []
"""Stop signals this process received (any handler of this module, and :func:`record_interrupts`): an
error raised after one (a module left half-imported by a Ctrl-C during start-up) is reported as the
interruption it follows from."""


def received_since(count: int) -> int | None:
    """The first stop signal received after :func:`received_count` returned ``count``, or None."""
    return _RECEIVED[count] if len(_RECEIVED) > count else None


def received_count() -> int:
    """How many stop signals this process has received so far."""
    return len(_RECEIVED)


def record_interrupts() -> None:
    """SIGINT keeps Python's behaviour (KeyboardInterrupt) and is remembered for :func:`received_since`."""

    def handler(signum, frame):
        _RECEIVED.append(signum)
        signal.default_int_handler(signum, frame)

    try:
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            signal.signal(signal.SIGINT, handler)
    except ValueError:  # not the main thread
        pass


class Interrupted(KeyboardInterrupt):
    """SIGTERM / SIGINT during eval / predict (a KeyboardInterrupt, so ``except Exception`` does not eat it)."""

    def __init__(self, signum: int, message: str = ""):
        super().__init__(message or f"interrupted by {signal.Signals(signum).name}")
        self.signum = signum


class StopFlag:
    """SIGTERM / SIGINT -> stop after the current optimizer step (with a checkpoint); a second signal
    restores the previous handler and re-delivers the signal (Ctrl-C twice stops at once)."""

    def __init__(self):
        self.requested = False
        self._old = {}

    def install(self):
        for sig in SIGNALS:
            try:
                self._old[sig] = signal.signal(sig, self._handler)
            except ValueError:  # not the main thread
                pass

    def _handler(self, signum, frame):
        _RECEIVED.append(signum)
        if self.requested:
            self.restore()
            signal.raise_signal(signum)
            return
        self.requested = True

    def restore(self):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}


@contextmanager
def interrupt_on_signals():
    """Inside the block the first SIGTERM / SIGINT raises :class:`Interrupted` (and puts the previous
    handlers back, so a second signal acts as usual); the previous handlers are restored on exit."""
    old = {}

    def handler(signum, frame):
        _RECEIVED.append(signum)
        for sig, prev in old.items():
            signal.signal(sig, prev)
        raise Interrupted(signum)

    for sig in SIGNALS:
        try:
            old[sig] = signal.signal(sig, handler)
        except ValueError:  # not the main thread
            pass
    try:
        yield
    finally:
        for sig, prev in old.items():
            signal.signal(sig, prev)
