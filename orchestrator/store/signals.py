"""SIGINT, SIGTERM and SIGHUP: deferred across writes, read between macro steps, one exit code (128 + N).
"""
from __future__ import annotations

import os
import signal
import threading
from contextlib import contextmanager

#: Default limit on the number of macro steps of one run (``--max-steps``).


# ---------------------------------------------------------------- signals
#: The signals every command ends on in the same documented way (status written, lock freed, exit 128 + N).
HANDLED_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_SIGNALS = HANDLED_SIGNALS
_state = {"depth": 0, "requested": None, "old": {}}


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP received outside a run's stepping (``signum``); handled like SIGINT's KeyboardInterrupt."""

    def __init__(self, signum):
        super().__init__(signum)
        self.signum = signum


def _raise_terminated(signum, frame):
    raise Terminated(signum)


def install_exit_signals() -> dict:
    """Make SIGTERM and SIGHUP raise :class:`Terminated` (SIGINT raises KeyboardInterrupt) in the main thread, so
    that every command, outside the runs' deferred stepping too, unwinds: files closed, locks freed, exit 128 + N.

    Returns the previous handlers (for :func:`restore_signals`)."""
    old = {}
    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGTERM, signal.SIGHUP):
            old[s] = signal.signal(s, _raise_terminated)
    return old


def restore_signals(old: dict) -> None:
    """Put back the handlers :func:`install_exit_signals` replaced."""
    for s, h in old.items():
        signal.signal(s, h if h is not None else signal.SIG_DFL)


def signal_number(exc: BaseException) -> int:
    """The signal a KeyboardInterrupt stands for: its ``signum`` (:class:`Terminated`), else SIGINT."""
    return int(getattr(exc, "signum", signal.SIGINT))


def signal_name(signum) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def stop_requested():
    """The number of the first SIGINT/SIGTERM/SIGHUP received inside :func:`deferred_signals`, else None."""
    return _state["requested"]


def _handler(signum, frame):
    # only a flag and a raw write: this may run inside a unit's Python code (pythonfmu)
    if _state["requested"] is None:
        _state["requested"] = signum
        os.write(2, f"\n{signal_name(signum)}: stopping after the current step\n".encode())
    else:
        os.write(2, f"\n{signal_name(signum)}: already stopping after the current step\n".encode())


@contextmanager
def deferred_signals():
    """While active (outermost use, main thread), SIGINT/SIGTERM/SIGHUP set :func:`stop_requested` instead of raising.

    Nested uses share the outermost one; in other threads this does nothing
    (signal handlers can only be installed by the main thread).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if _state["depth"] == 0:
        _state["requested"] = None
        _state["old"] = {s: signal.getsignal(s) for s in _SIGNALS}
        for s in _SIGNALS:
            signal.signal(s, _handler)
    _state["depth"] += 1
    try:
        yield
    finally:
        _state["depth"] -= 1
        if _state["depth"] == 0:
            for s, h in _state["old"].items():
                signal.signal(s, h if h is not None else signal.SIG_DFL)
