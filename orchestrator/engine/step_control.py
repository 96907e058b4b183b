r"""Energy-controlled macro step: the bond residuals choose the next communication step.

After each macro step of size h every power bond i reports the energy it created,
:math:`\Delta E_i`, and the energy it transmitted, :math:`E^{lvl}_i`
(:func:`orchestrator.engine.observers.bond_energy`). As in the ECCO algorithm
(Sadjina and Pedersen, *Energy conservation and coupling error reduction in
non-iterative co-simulations*, Engineering with Computers 36, 2020; libcosim's
``ecco_algorithm``) the error estimate is

.. math:: \varepsilon = \sqrt{\frac1n \sum_i \Big(\frac{\Delta E_i}{\mathrm{tol_{abs}}
          + \mathrm{tol_{rel}}\, \max_j E^{lvl}_j}\Big)^2}

ECCO divides each bond's residual by that bond's own level :math:`E^{lvl}_i`;
here the level is the largest energy any bond transmitted in the step, so a
bond whose power passes through zero does not force tiny steps (measured on the
closed-loop scenario: with per-bond levels and no absolute tolerance the
controller took 5 x 10^5 steps for tol 1e-2).

and a PI controller proposes

.. math:: h_{new} = h\; \mathrm{clamp}\big(s\, \varepsilon^{-(k_I + k_P)}\,
          \varepsilon_{prev}^{k_P},\ r_{min},\ r_{max}\big), \qquad
          s = 0.8,\ k_P = 0.2,\ k_I = 0.15,

limited to :math:`[h_{min}, h_{max}]`. Unlike ECCO, which cannot undo a step, the
master rejects a step whose :math:`\varepsilon > 1` (and :math:`h > h_{min}`): it
restores every unit with fmi2SetFMUstate (the state saved by fmi2GetFMUstate
before the step) and retries with :math:`h\,\mathrm{clamp}(s/\varepsilon, r_{min}, 0.9)`.

The first step is 1/64 of the scenario's step. Step sizes are taken from the geometric grid :math:`h_{max} 2^{-j/8}` (rounded
down), so the per-step-size caches of the units and of the clamp correction
stay small; the last step is shortened to end exactly at the stop time.
Results are recorded at the accepted steps (the actual time grid). The step
history (every accepted and rejected step: time, step, error estimate) goes to
``step_history.csv`` a block of rows at a time (:data:`STEP_HISTORY_COLUMNS`;
``accepted`` 1 with the step's end time, 0 with a rejected step's start time),
so a run's memory does not grow with its length; ``energy.json`` holds the
summary (counts, smallest and largest step) and the file's name.
"""
from __future__ import annotations

import math

import numpy as np

from orchestrator.engine.observers import bond_energy
from orchestrator.spec.settings import StepControlSettings
from orchestrator.store.csv import CsvWriter, read_csv

#: Columns of step_history.csv, one row per tried step.
STEP_HISTORY_COLUMNS = ("time", "h", "eps", "accepted")
#: The step history's file in the run folder.
STEP_HISTORY_FILE = "step_history.csv"
LEVELS_PER_OCTAVE = 8


class EnergyStepController:
    """The PI step-size controller of the module docstring, with rejection.

    Parameters
    ----------
    coupling : orchestrator.engine.algorithms.Coupling
    settings : StepControlSettings
    h0 : float
        First step (the scenario's step size, limited to [h_min, h_max]).
    history_path : str, optional
        Write the step history there (:data:`STEP_HISTORY_COLUMNS`, memory O(block)); without it the
        history is kept in the lists of :attr:`history` and :attr:`rejections`.
    """

    def __init__(self, coupling, settings: StepControlSettings, h0: float, history_path: str | None = None):
        self.c = coupling
        self.s = settings
        self.h_max = settings.max_step if settings.max_step is not None else 2.0 * h0
        self.h_min = settings.min_step if settings.min_step is not None else min(h0, self.h_max) / 1000.0
        if self.h_min > self.h_max:
            raise ValueError(f"min_step ({self.h_min:g}) must be <= max_step ({self.h_max:g})")
        self.abs_tol = settings.abs_tolerance if settings.abs_tolerance is not None else 1e-15
        # start small: the sources switch on at t = 0 and a first explicit step of full length there leaves an
        # error the rest of the run carries (measured: 3e-4 rad of the 3.8e-4 rad max deviation at tol 5e-3);
        # the controller grows the step by up to max_change per step. ECCO's rule starts at h0.
        first = settings.first_step or (h0 if settings.mode == "ecco" else min(h0, self.h_max) / 64.0)
        self.h = self._level(min(max(first, self.h_min), self.h_max))
        self.eps_prev = None
        self.eps_env = None
        self.power_scale = 0.0
        self.t = 0.0
        self.steps = 0
        self.rejected = 0
        self.smallest = math.inf
        self.largest = -math.inf
        self.history_path = history_path
        self._sink = None
        if history_path is not None:
            self._sink = CsvWriter(history_path, STEP_HISTORY_COLUMNS)
            self.history = self.rejections = None
        else:
            self.history = {"time": [], "h": [], "eps": []}
            self.rejections = {"time": [], "h": [], "eps": []}

    def _record(self, t, h, eps, accepted: bool) -> None:
        if self._sink is not None:
            self._sink.append((t, h, eps if math.isfinite(eps) else 1e300, 1.0 if accepted else 0.0))
            return
        d = self.history if accepted else self.rejections
        d["time"].append(t)
        d["h"].append(h)
        d["eps"].append(eps)

    def close(self) -> None:
        """Write the queued history rows and close step_history.csv (safe to call twice)."""
        if self._sink is not None:
            self._sink.close()

    def _level(self, h: float) -> float:
        """Round h down onto the grid h_max 2^(-j/8), within [h_min, h_max]."""
        if h >= self.h_max:
            return self.h_max
        j = math.ceil(LEVELS_PER_OCTAVE * math.log2(self.h_max / h) - 1e-9)
        return max(self.h_min, self.h_max * 2.0 ** (-j / LEVELS_PER_OCTAVE))

    def next_step(self, stop: float) -> float:
        """The step to try from the current time: the controller's, shortened to end at ``stop``."""
        rest = stop - self.t
        h = self.h
        if h >= rest or rest - h < 1e-3 * self.h_min:
            h = rest
        return h

    def error(self, t, h, U, Y0, Y1) -> float:
        """The error estimate of the step (see the module docstring)."""
        if self.s.mode == "ecco":
            return self._ecco_error(h, U, Y1)
        dE, level = bond_energy(self.c, U, Y0, Y1, h, self.c.sources_on_unknowns(t))
        if not dE.size:
            return 0.0
        with np.errstate(invalid="ignore", over="ignore"):
            p = float(np.abs(level).max()) / h
            if math.isfinite(p) and p > self.power_scale:
                self.power_scale = p
            eps = float(np.sqrt(np.mean((dE / (self.abs_tol + self.s.tolerance * h * self.power_scale)) ** 2)))
        return eps if math.isfinite(eps) else math.inf

    def _ecco_error(self, h, U, Y1) -> float:
        """libcosim's ECCO estimate, for comparison: per bond the power residual |u_a y_a - u_b y_b| at the
        communication point (held inputs, end-of-step outputs), level = the largest residual x h.

        With this suite's ports ("power into the unit" at both ends) that residual is about twice the
        transmitted power, not the energy the coupling creates; it is what ECCO computes on these units.
        """
        (ia, oa), (ib, ob) = self.c.bond_a, self.c.bond_b
        r = np.abs(U[ia] * Y1[oa] - U[ib] * Y1[ob]) * h
        if not r.size:
            return 0.0
        eps = float(np.sqrt(np.mean((r / (self.abs_tol + self.s.tolerance * r.max())) ** 2)))
        return eps if math.isfinite(eps) else math.inf

    def assess(self, t, h, U, Y0, Y1) -> bool:
        """Accept (True, advance the time) or reject (False) the step just taken; sets the next step."""
        s = self.s
        eps = self.error(t, h, U, Y0, Y1)
        if eps > 1.0 and s.reject and s.mode != "ecco" and h > self.h_min * (1 + 1e-9):
            self.rejected += 1
            self._record(t, h, eps, False)
            gain = s.safety / eps if math.isfinite(eps) else s.min_change
            self.h = self._level(h * min(max(gain, s.min_change), 0.9))
            return False
        # the residual oscillates with the bond powers: control its envelope. eps grows like h (dE ~ h^2,
        # level ~ h), so the envelope is taken of eps / h (peak hold, decay time s.envelope), which does not
        # depend on the step itself: a filter of eps would let the step collapse while the filter lags.
        if s.mode == "ecco":   # libcosim's controller: no envelope; keeps h when either estimate is 0
            self.eps_env = None
            if eps == 0.0 or not self.eps_prev:
                self.eps_prev = eps
                return self._accept(t, h, eps, 1.0)
            gain = s.safety * eps ** (-(s.kI + s.kP)) * self.eps_prev ** s.kP
            self.eps_prev = eps
            return self._accept(t, h, eps, min(max(gain, s.min_change), s.max_change))
        if s.envelope > 0 and self.eps_env is not None and math.isfinite(eps):
            self.eps_env = max(eps / h, self.eps_env * math.exp(-h / s.envelope))
        else:
            self.eps_env = eps / h
        eps_c = self.eps_env * h
        if eps_c == 0.0:
            gain = s.max_change
        elif self.eps_prev is None or self.eps_prev == 0.0:
            gain = s.safety * eps_c ** (-(s.kI + s.kP))
        else:
            gain = s.safety * eps_c ** (-(s.kI + s.kP)) * self.eps_prev ** s.kP
        gain = min(max(gain, s.min_change), s.max_change) if math.isfinite(gain) else s.min_change
        self.eps_prev = eps_c
        return self._accept(t, h, eps, gain)

    def _accept(self, t, h, eps, gain) -> bool:
        self.t = t + h
        self.steps += 1
        self.smallest = min(self.smallest, h)
        self.largest = max(self.largest, h)
        self._record(self.t, h, eps, True)
        # grow from the controller's step, not from a shortened last step
        h_new = min(max(max(h, self.h) * gain, self.h_min), self.h_max)
        self.h = h_new if self.s.mode == "ecco" else self._level(h_new)
        return True

    def report(self) -> dict:
        """The controller's summary; ``history``: the file name of the step history, or (no file) the lists."""
        return {"mode": self.s.mode, "tolerance": self.s.tolerance, "abs_tolerance": self.abs_tol,
                "min_step": self.h_min, "max_step": self.h_max,
                "gains": {"safety": self.s.safety, "kP": self.s.kP, "kI": self.s.kI,
                          "min_change": self.s.min_change, "max_change": self.s.max_change},
                "accepted": self.steps, "rejected": self.rejected,
                "smallest_step": self.smallest if self.steps else None,
                "largest_step": self.largest if self.steps else None,
                **({"history": STEP_HISTORY_FILE} if self._sink is not None else
                   {"history": self.history, "rejections": self.rejections})}


def read_step_history(path: str) -> tuple[dict, dict]:
    """``(accepted, rejected)`` steps of a step_history.csv: dicts of ``time``, ``h``, ``eps`` arrays."""

    d = read_csv(path)
    acc = d["accepted"] > 0.5
    return ({k: d[k][acc] for k in ("time", "h", "eps")}, {k: d[k][~acc] for k in ("time", "h", "eps")})
