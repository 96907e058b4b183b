r"""Observers of a run: a CSV recorder and the energy monitor.

Both receive ``step_complete(k, t1, h, U, Y0, Y1)`` after every macro step
(libcosim's observer interface, plus the held inputs and coupled outputs).

Energy monitor, per step of size h with held inputs and averaged outputs
:math:`\bar y = (y(t_k) + y(t_{k+1}))/2`:

* bond residual :math:`\Delta E = h(\bar y_a u_a + \bar y_b u_b) - h(\bar y_a r_a + \bar y_b r_b)`:
  the energy the bond created (what libcosim's ECCO algorithm measures as a
  power residual); zero for the implicit coupling;
* external supply :math:`E_{ext} = \sum h\, \bar y_{conj}\, r` over the sources;
* constraint work :math:`h\,\sigma \sum u_c \bar y_c` (sigma: the port's power sign);
* per unit H, E_in, E_diss (from the units' own outputs), and the total balance
  :math:`\sum (H - H_0) + \sum E_{diss} - E_{ext}`, which equals the sum of the
  bond residuals and the constraint work.
"""
from __future__ import annotations

import csv
import json
import os

import numpy as np

__all__ = ["Recorder", "EnergyMonitor"]


class Recorder:
    """Time series of chosen variables, written to CSV row by row as the run goes."""

    def __init__(self, path: str, units: dict, ports, every: int = 1):
        self.path = path
        self.units = units
        self.ports = list(ports)
        self.every = max(1, int(every))
        self.by_unit = {}
        for j, p in enumerate(self.ports):
            self.by_unit.setdefault(p.unit, []).append((j, units[p.unit].ref(p.var)))
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        self._f = open(path, "w", newline="")
        self._w = csv.writer(self._f)
        self._w.writerow(["time"] + [str(p) for p in self.ports])
        self.rows = 0

    def sample(self, t: float) -> None:
        row = [0.0] * len(self.ports)
        for name, items in self.by_unit.items():
            vals = self.units[name].get_real([r for _, r in items])
            for (j, _), v in zip(items, vals):
                row[j] = v
        self._w.writerow([repr(float(t))] + [repr(float(v)) for v in row])
        self.rows += 1
        if self.rows % 200 == 0:
            self._f.flush()

    def step_complete(self, k, t1, h, U, Y0, Y1):
        if (k + 1) % self.every == 0:
            self.sample(t1)

    def close(self):
        if not self._f.closed:
            self._f.flush()
            self._f.close()


class EnergyMonitor:
    """Per-bond energy residuals, external supply, constraint work and unit energies (see module docstring)."""

    def __init__(self, coupling, units: dict):
        self.c = coupling
        self.units = units
        self.energy_units = {n: [u.ref(v) for v in ("H", "E_in", "E_diss")] for n, u in units.items()
                             if all(v in u.vr for v in ("H", "E_in", "E_diss"))}
        spec = coupling.spec
        self.bond_names = [b.name for b in spec.bonds]
        self.bond_residual = np.zeros(len(spec.bonds))
        self.bond_abs = np.zeros(len(spec.bonds))
        self.bond_residual_max_step = np.zeros(len(spec.bonds))
        self.E_ext = 0.0
        self.constraint_work = 0.0
        self.max_constraint_violation = 0.0
        self.H0 = self._unit_energies()[:, 0].copy() if self.energy_units else np.zeros(0)
        self.history = {"time": [0.0], "H": [float(self.H0.sum())], "E_ext": [0.0], "E_diss": [0.0],
                        "bond_residual": [0.0], "total_residual": [0.0]}
        self.energy_scale = max(1e-300, float(np.abs(self.H0).sum()))
        self.steps = 0

    def _unit_energies(self) -> np.ndarray:
        return np.array([self.units[n].get_real(refs) for n, refs in self.energy_units.items()])

    def step_complete(self, k, t1, h, U, Y0, Y1):
        c = self.c
        t0 = t1 - h
        Ybar = 0.5 * (Y0 + Y1)
        for i, b in enumerate(c.spec.bonds):
            ua, ub = U[c.uidx[b.a_in]], U[c.uidx[b.b_in]]
            ya, yb = Ybar[c.oidx[b.a_out]], Ybar[c.oidx[b.b_out]]
            ra, rb = c.source_value(b.a_in, t0), c.source_value(b.b_in, t0)
            dE = h * (ya * (ua - ra) + yb * (ub - rb))
            self.bond_residual[i] += dE
            self.bond_abs[i] += abs(dE)
            self.bond_residual_max_step[i] = max(self.bond_residual_max_step[i], abs(dE))
        for s in c.sources:
            self.E_ext += h * Ybar[c.oidx[s.conjugate]] * s(t0)
        for con in c.spec.constraints:
            w = sum(U[c.uidx[i]] * Ybar[c.oidx[o]] for i, o in zip(con.inputs, con.outputs))
            self.constraint_work += h * con.power_sign * w
            viol = max(abs(Y1[c.oidx[o]] - v) for o, v in zip(con.outputs, con.values))
            self.max_constraint_violation = max(self.max_constraint_violation, float(viol))
        self.steps += 1
        E = self._unit_energies() if self.energy_units else np.zeros((0, 3))
        H = float(E[:, 0].sum()) if E.size else 0.0
        Ed = float(E[:, 2].sum()) if E.size else 0.0
        total = (H - float(self.H0.sum())) + Ed - self.E_ext
        self.energy_scale = max(self.energy_scale, abs(H), abs(self.E_ext), abs(Ed))
        h_ = self.history
        h_["time"].append(t1)
        h_["H"].append(H)
        h_["E_ext"].append(self.E_ext)
        h_["E_diss"].append(Ed)
        h_["bond_residual"].append(float(self.bond_residual.sum()))
        h_["total_residual"].append(total)
        self._last = E

    def report(self) -> dict:
        units = {}
        if self.energy_units and self.steps:
            for (n, _), row, H0 in zip(self.energy_units.items(), self._last, self.H0):
                units[n] = {"H": float(row[0]), "H0": float(H0), "E_in": float(row[1]), "E_diss": float(row[2]),
                            "balance_residual": float(row[0] - H0 - (row[1] - row[2]))}
        tot = np.asarray(self.history["total_residual"])
        return {
            "bonds": {n: float(v) for n, v in zip(self.bond_names, self.bond_residual)},
            "bonds_abs": {n: float(v) for n, v in zip(self.bond_names, self.bond_abs)},
            "bonds_max_step": {n: float(v) for n, v in zip(self.bond_names, self.bond_residual_max_step)},
            "total_residual": float(tot[-1]),
            "max_abs_total_residual": float(np.abs(tot).max()),
            "bond_residual_sum": float(self.bond_residual.sum()),
            "constraint_work": float(self.constraint_work),
            "max_constraint_violation": float(self.max_constraint_violation),
            "external_supply": float(self.E_ext),
            "energy_scale": float(self.energy_scale),
            "units": units,
            "steps": self.steps,
        }

    def write(self, path: str, extra: dict) -> dict:
        rep = self.report()
        rep.update(extra)
        with open(path, "w") as f:
            json.dump(rep, f, indent=1)
        return rep
