r"""Monolithic reference simulation of the plant (optionally in closed loop).

The plant is simulated on the eliminated level (4N + 2 states, any state that
satisfies the clamp) or the restricted level (4N states, zero level set),
with piecewise-constant inputs held over each step:

* ``method='exact'``: zero-order-hold matrix exponential, exact for held inputs;
* ``method='midpoint'``: implicit midpoint (:class:`fmus.ph.MidpointStepper`),
  the scheme every FMU uses, with the discrete energy balance
  :math:`H_k - H_0 = E_{in} - E_{diss}` closing to rounding.

A closed loop is the power-conserving feedback interconnection with a pH
controller (:func:`fmus.controller.design.closed_loop`): plant torque =
reference - controller output, controller input = collocated plant output.

Results are reported as physical quantities: angular position at b, tip
velocity, clamp reaction force and torque (the multipliers), energies.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .controller.design import closed_loop
from .ph import ExactStepper, MidpointStepper, PHSystem
from .plant import Plant

__all__ = ["ReferenceResult", "simulate", "REFERENCE_COLUMNS"]

REFERENCE_COLUMNS = ("time", "theta_b", "q_b", "v_b", "w_b", "F_a", "T_a", "H", "E_in", "E_diss", "E_balance_error")


@dataclass
class ReferenceResult:
    """Time series of a reference run (arrays of length steps + 1)."""

    columns: dict
    method: str
    level: str

    def __getitem__(self, key):
        return self.columns[key]

    def write_csv(self, path) -> None:
        names = list(self.columns)
        data = np.column_stack([self.columns[n] for n in names])
        np.savetxt(path, data, delimiter=",", header=",".join(names), comments="", fmt="%.17g")


def _closed_loop_system(plant_sys: PHSystem, controller):
    return closed_loop(plant_sys, controller)


def simulate(plant: Plant, stop_time: float, step_size: float, inputs=None, method: str = "exact",
             x0=None, controller=None, level: str = "eliminated") -> ReferenceResult:
    """Simulate the plant (open or closed loop) with held inputs.

    Parameters
    ----------
    plant : Plant
    stop_time, step_size : float
        Horizon T > 0 and step h > 0; ``round(T / h)`` steps.
    inputs : callable or array_like, optional
        Torque (or reference, in closed loop) per input channel: a constant
        vector, or ``inputs(t) -> vector`` evaluated at the start of each step
        (held over the step). Default: zero.
    method : {'exact', 'midpoint'}
    x0 : array_like, optional
        Physical initial state (4N + 4); default: at rest.
    controller : PHSystem, optional
        Closes the loop (plant input = inputs - controller output); its state starts at 0.
    level : {'eliminated', 'restricted', 'constrained'}
        'constrained' (midpoint only) steps the DAE with the clamp at the end of
        each step and reports the step multipliers as F_a, T_a (the values a
        co-simulation holds over the step).

    Returns
    -------
    ReferenceResult
        Columns :data:`REFERENCE_COLUMNS`; ``H`` is the total stored energy
        (plant + controller); ``E_in`` the energy supplied by the external inputs,
        ``E_diss`` the dissipated energy (midpoint only; NaN for 'exact').
    """
    if method not in ("exact", "midpoint"):
        raise ValueError(f"method must be 'exact' or 'midpoint'; got {method!r}")
    if not (np.isfinite(stop_time) and stop_time > 0):
        raise ValueError(f"stop time must be > 0; got {stop_time}")
    if not (np.isfinite(step_size) and step_size > 0):
        raise ValueError(f"step size must be > 0; got {step_size}")
    psys = plant.level(level)
    m = psys.ninputs
    if inputs is None:
        u_of = lambda t: np.zeros(m)
    elif callable(inputs):
        u_of = lambda t: np.asarray(inputs(t), dtype=float).reshape(m)
    else:
        const = np.asarray(inputs, dtype=float).reshape(m)
        u_of = lambda t: const
    xp0 = np.zeros(plant.fom.nstates) if x0 is None else np.asarray(x0, dtype=float)
    z0 = plant.from_physical(xp0, level)
    sys = psys if controller is None else _closed_loop_system(psys, controller)
    nz = psys.nstates
    x = np.concatenate([z0, np.zeros(sys.nstates - nz)])
    Xphys = plant.to_physical(level)
    rows = plant.output_rows("constrained", ("theta_b", "q_b", "v_b", "w_b"))
    steps = int(round(stop_time / step_size))
    h = float(step_size)
    cols = {name: np.empty(steps + 1) for name in REFERENCE_COLUMNS}
    if method == "exact" and level == "constrained":
        raise ValueError("the exact step needs an unconstrained level: use 'eliminated' or 'restricted'")
    stepper = MidpointStepper(sys) if method == "midpoint" else ExactStepper(sys)
    Q = sys.Q
    E_in = 0.0
    E_diss = 0.0 if method == "midpoint" else np.nan
    H0 = 0.5 * float(x @ Q @ x)

    def record(k, x, u, E_in, E_diss, lam=None):
        xp = Xphys @ x[:nz]
        t = k * h
        cols["time"][k] = t
        cols["theta_b"][k], cols["q_b"][k], cols["v_b"][k], cols["w_b"][k] = rows @ xp
        u_plant = u if controller is None else u - controller.B.T @ controller.Q @ x[nz:]
        if lam is None and level == "constrained":
            cols["F_a"][k] = cols["T_a"][k] = 0.0  # no step held yet (the co-simulation's convention)
        else:
            cols["F_a"][k], cols["T_a"][k] = plant.reactions(xp, u_plant) if lam is None or not lam.size else lam
        H = 0.5 * float(x @ Q @ x)
        cols["H"][k] = H
        cols["E_in"][k] = E_in
        cols["E_diss"][k] = E_diss
        cols["E_balance_error"][k] = (H - H0) - (E_in - E_diss) if method == "midpoint" else np.nan

    u = u_of(0.0)
    record(0, x, u, E_in, E_diss)
    lam = None
    for k in range(steps):
        u = u_of(k * h)
        if method == "midpoint":
            res = stepper.step(x, u, h)
            x = res.x
            E_in += res.E_in
            E_diss += res.E_diss
            lam = res.lam
        else:
            x = stepper.step(x, u, h)
            E_in = np.nan  # the supplied energy between samples is not available from the exact step
        record(k + 1, x, u_of((k + 1) * h) if k + 1 < steps else u, E_in, E_diss, lam)
    return ReferenceResult(cols, method, level)
