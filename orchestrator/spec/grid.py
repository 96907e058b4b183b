"""The communication points of a run: steps of h and a shorter last step, so every run ends at its stop time.
"""
from __future__ import annotations

import math
import sys

import numpy as np

#: Default limit on the number of macro steps of one run (``--max-steps``).
from orchestrator.spec.defaults import DEFAULT_MAX_STEPS  # noqa: E402


class GridError(ValueError):
    """The stop time and step size do not give a usable time grid (names both and the step count)."""


# --------------------------------------------------------------- time grid
def clip_step(t: float, h: float, stop: float, rtol: float = 1e-9):
    """The step to take from ``t`` with a proposed ``h`` so that a run ends exactly at ``stop``.

    Returns ``(h_taken, t_end, last)``: ``h_taken = min(h, stop - t)``, where a
    remainder below ``rtol * h`` after a full step is absorbed (the end is then
    ``stop`` exactly, the step stays ``h``); ``t_end`` is ``stop`` for the last step.
    Works for any step size per step (fixed or variable step control).
    """
    remaining = stop - t
    if remaining <= h * (1.0 + rtol):
        if remaining >= h * (1.0 - rtol):
            return h, stop, True
        return remaining, stop, True
    return h, t + h, False


class TimeGrid:
    """Fixed-step communication points from 0 to ``stop`` (see the module docstring).

    ``n_full`` steps of ``h``, then, if ``stop`` is not a multiple of ``h``
    (beyond ``rtol``), one shorter final step ``final_step``; the last point is
    ``stop`` exactly. Times are ``k / (1/h)`` when 1/h is an integer (so
    ``t = 0.03`` is written as 0.03), else ``k h``.

    Raises
    ------
    GridError
        Non-finite or non-positive values, more than ``max_steps`` steps, or a
        step below the time resolution at ``stop``.
    """

    def __init__(self, stop: float, h: float, max_steps: float = DEFAULT_MAX_STEPS, rtol: float = 1e-9,
                 limit_option: str | None = "--max-steps"):
        stop, h = float(stop), float(h)
        if not (math.isfinite(stop) and stop > 0):
            raise GridError(f"stop time must be a finite number > 0; got {stop!r}")
        if not (math.isfinite(h) and h > 0):
            raise GridError(f"step size must be a finite number > 0; got {h!r}")
        ratio = stop / h
        if not math.isfinite(ratio) or ratio > max_steps:
            how = f"raise it with {limit_option}, or use a larger step" if limit_option else "use a larger step"
            raise GridError(f"stop time {stop:g} s with step size {h:g} s would take {ratio:.3g} steps, more than "
                            f"the limit of {max_steps:.3g} ({how})")
        if h < 4 * sys.float_info.epsilon * stop:
            raise GridError(f"step size {h:g} s is below the time resolution at the stop time {stop:g} s")
        n = round(ratio)
        if n >= 1 and abs(n * h - stop) <= rtol * h:
            n_full, final = n, None
        else:
            n_full = math.floor(ratio)
            while n_full > 0 and n_full * h >= stop - rtol * h:
                n_full -= 1
            final = stop - n_full * h
        self.stop, self.h, self.n_full, self.final_step = stop, h, int(n_full), final
        self.max_steps = max_steps
        self.steps = self.n_full + (1 if final is not None else 0)
        inv = 1.0 / h
        self._inv = round(inv) if abs(inv - round(inv)) <= 1e-12 * inv and round(inv) >= 1 else None

    def time(self, k: int) -> float:
        """The k-th communication point (k = 0 .. steps); the last one is ``stop``."""
        if k >= self.steps:
            return self.stop
        return k / self._inv if self._inv is not None else k * self.h

    def points(self, k0: int, k1: int) -> list:
        """``[time(k0), ..., time(k1)]`` as Python floats, computed at once (the same numbers as :meth:`time`)."""
        k = np.arange(k0, k1 + 1, dtype=float)
        t = k / self._inv if self._inv is not None else k * self.h
        t[k >= self.steps] = self.stop
        return t.tolist()

    def step(self, k: int):
        """``(t_k, h_k, t_{k+1})`` of step k."""
        t = self.time(k)
        if k == self.n_full:           # the shorter final step
            return t, self.final_step, self.stop
        return t, self.h, self.time(k + 1)

    def describe(self) -> dict:
        return {"step_size": self.h, "stop_time": self.stop, "steps_planned": self.steps,
                "final_step": self.final_step}
