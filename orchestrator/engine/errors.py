"""How a run ends when it does not complete: the errors of the engine (results so far are always kept)."""
from __future__ import annotations

import numpy as np

#: Numerical failures that stop a run (reported with the time and the cause, never as a traceback).
NUMERIC_ERRORS = (np.linalg.LinAlgError, FloatingPointError, OverflowError, ZeroDivisionError, MemoryError)


class RunFailed(RuntimeError):
    """A run stopped before its stop time; results so far are kept (``out`` folder)."""


class RunInterrupted(RunFailed):
    """SIGINT, SIGTERM or SIGHUP stopped the run after a complete macro step (``signum``, ``time``)."""

    def __init__(self, message, signum, time):
        super().__init__(message)
        self.signum, self.time = signum, time
