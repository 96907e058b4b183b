r"""Coupling algorithms: how one macro step of the coupled units is taken.

All algorithms hold every unit input constant over the step (FMI
co-simulation) and differ in how the held values are chosen:

* :class:`Jacobi` -- non-iterative: bond inputs from the outputs at the start of
  the step; the constraint inputs (the clamp) by a linear correction from the
  unit's step response (probed once per step size with rollback), so the
  constrained outputs are zero at the end of every step to rounding.
* :class:`GaussSeidel` -- the same, units stepped one after another in the
  stated order, each using the end-of-step outputs of the units already stepped.
* :class:`Implicit` -- the interface equations (DESIGN.md section 7)

  .. math:: u_a = s\,\bar y_b + r_a,\quad u_b = -s\,\bar y_a + r_b,\quad
            y^{c}(t_{k+1}) = c,\qquad \bar y = \tfrac12 (y(t_k) + y(t_{k+1}))

  solved every step with the interface Jacobian obtained by probing with
  rollback (cached per step size, refreshed when the step changes or the
  residual check fails). With linear units one corrected step reproduces the
  monolithic implicit-midpoint solution and the bonds do zero net work.

The shared loop lives in :class:`CouplingAlgorithm` (template method: subclasses
override :meth:`CouplingAlgorithm.advance` only), like libcosim's algorithm
classes and pyMOR's reductors.
"""
from __future__ import annotations

import numpy as np

from .system import Port, SystemSpec

__all__ = ["AlgorithmError", "Coupling", "CouplingAlgorithm", "Jacobi", "GaussSeidel", "Implicit", "make_algorithm"]


class AlgorithmError(RuntimeError):
    """The coupling could not be solved (names the step time and the residual)."""


class Coupling:
    """The interface of a system: unknown held inputs, coupled outputs, sources, residual.

    Parameters
    ----------
    spec : SystemSpec
    units : dict
        name -> :class:`orchestrator.fmu.FmuUnit` (initialised).
    """

    def __init__(self, spec: SystemSpec, units: dict):
        self.spec = spec
        self.units = units
        unknowns = []
        for b in spec.bonds:
            unknowns += [b.a_in, b.b_in]
        for c in spec.constraints:
            unknowns += list(c.inputs)
        self.unknowns = unknowns
        self.uidx = {p: i for i, p in enumerate(unknowns)}
        outs = []
        for b in spec.bonds:
            outs += [b.a_out, b.b_out]
        for c in spec.constraints:
            outs += list(c.outputs)
        for s in spec.sources:
            outs.append(s.conjugate)
        self.outputs = list(dict.fromkeys(outs))
        self.oidx = {p: i for i, p in enumerate(self.outputs)}
        self.sources = spec.sources
        # per unit: value references of its unknown inputs, its source-only inputs and its coupled outputs
        self.unit_unknowns = {n: [i for i, p in enumerate(unknowns) if p.unit == n] for n in units}
        self.unit_outputs = {n: [i for i, p in enumerate(self.outputs) if p.unit == n] for n in units}
        self.in_refs = {n: [units[n].ref(unknowns[i].var) for i in self.unit_unknowns[n]] for n in units}
        self.out_refs = {n: [units[n].ref(self.outputs[i].var) for i in self.unit_outputs[n]] for n in units}
        src_only = {}
        for s in spec.sources:
            if s.input not in self.uidx:
                src_only.setdefault(s.input, []).append(s)
        self.source_only = src_only
        self.src_refs = {n: [(units[n].ref(p.var), srcs) for p, srcs in src_only.items() if p.unit == n] for n in units}
        self.constraints_of = {n: [c for c in spec.constraints if c.inputs[0].unit == n] for n in units}
        # residual as an affine map: r = Ru @ U + Ry @ (Y0 + Y1)/2 + Rc @ Y1 - rhs(t)
        nu, ny = len(unknowns), len(self.outputs)
        Ru = np.zeros((nu, nu))
        Ry = np.zeros((nu, ny))
        Rc = np.zeros((nu, ny))
        row = 0
        for b in spec.bonds:
            Ru[row, self.uidx[b.a_in]] = 1.0
            Ry[row, self.oidx[b.b_out]] = -b.sign
            Ru[row + 1, self.uidx[b.b_in]] = 1.0
            Ry[row + 1, self.oidx[b.a_out]] = b.sign
            row += 2
        self.constraint_rows = []
        self.constraint_values = np.zeros(nu)
        for c in spec.constraints:
            for o, v in zip(c.outputs, c.values):
                Rc[row, self.oidx[o]] = 1.0
                self.constraint_values[row] = v
                self.constraint_rows.append(row)
                row += 1
        self.Ru, self.Ry, self.Rc = Ru, Ry, Rc
        self.bond_rows = np.arange(2 * len(spec.bonds))

    # ---------------------------------------------------------------- values
    def source_value(self, port: Port, t: float) -> float:
        return float(sum(s(t) for s in self.sources if s.input == port))

    def rhs(self, t: float) -> np.ndarray:
        """Sources on the bonded inputs, and the constraint values."""
        r = self.constraint_values.copy()
        row = 0
        for b in self.spec.bonds:
            r[row] += self.source_value(b.a_in, t)
            r[row + 1] += self.source_value(b.b_in, t)
            row += 2
        return r

    def residual(self, U, Y0, Y1, t) -> np.ndarray:
        return self.Ru @ U + self.Ry @ (0.5 * (Y0 + Y1)) + self.Rc @ Y1 - self.rhs(t)

    def explicit_inputs(self, U, Y, t) -> np.ndarray:
        """Bond inputs from outputs Y (Jacobi prediction); constraint inputs kept from U."""
        U = U.copy()
        for b in self.spec.bonds:
            U[self.uidx[b.a_in]] = b.sign * Y[self.oidx[b.b_out]] + self.source_value(b.a_in, t)
            U[self.uidx[b.b_in]] = -b.sign * Y[self.oidx[b.a_out]] + self.source_value(b.b_in, t)
        return U

    # ------------------------------------------------------------ unit calls
    def read_outputs(self, name: str, Y: np.ndarray) -> None:
        idx = self.unit_outputs[name]
        if idx:
            Y[idx] = self.units[name].get_real(self.out_refs[name])

    def read_all(self) -> np.ndarray:
        Y = np.zeros(len(self.outputs))
        for n in self.units:
            self.read_outputs(n, Y)
        return Y

    def step_unit(self, name: str, t: float, h: float, U: np.ndarray, Y1: np.ndarray) -> None:
        """Set the unit's held inputs (unknowns from U, sources at t), step it, read its outputs into Y1."""
        unit = self.units[name]
        refs = list(self.in_refs[name])
        vals = [float(U[i]) for i in self.unit_unknowns[name]]
        for ref, srcs in self.src_refs[name]:
            refs.append(ref)
            vals.append(float(sum(s(t) for s in srcs)))
        if refs:
            unit.set_real(refs, vals)
        unit.do_step(t, h)
        self.read_outputs(name, Y1)


class CouplingAlgorithm:
    """Template for a coupling algorithm: :meth:`step` calls :meth:`advance`.

    Attributes
    ----------
    U : ndarray
        Held inputs of the last step (the unknowns of :class:`Coupling`).
    Y : ndarray
        Coupled outputs at the current time.
    """

    name = "base"

    def __init__(self, coupling: Coupling, tol: float = 1e-11):
        self.c = coupling
        self.tol = tol
        self.U = np.zeros(len(coupling.unknowns))
        self.Y = None
        self._sens = {}
        self.stats = {"probes": 0, "corrections": 0, "jacobian_refreshes": 0, "rollbacks": 0}

    def initialize(self, t0: float) -> None:
        self.Y = self.c.read_all()
        self.U = self.c.explicit_inputs(self.U, self.Y, t0)

    def step(self, t: float, h: float):
        """One macro step from t to t + h; returns (U held, Y at t, Y at t + h)."""
        Y0 = self.Y
        U, Y1 = self.advance(t, h, Y0)
        self.U, self.Y = U, Y1
        return U, Y0, Y1

    def advance(self, t, h, Y0):  # pragma: no cover - abstract
        raise NotImplementedError

    # -- shared pieces ------------------------------------------------------
    def _save(self, names):
        out = {}
        for n in names:
            out[n] = self.c.units[n].get_state()
        return out

    def _restore(self, states, t):
        for n, s in states.items():
            self.c.units[n].set_state(s, t)
        self.stats["rollbacks"] += 1

    def _free(self, states):
        for n, s in states.items():
            self.c.units[n].free_state(s)

    def _scale(self, *arrays) -> float:
        return max([1.0] + [float(np.abs(a).max()) for a in arrays if a is not None and a.size])

    def _unit_sensitivity(self, name, t, h, U, Y1, state):
        """d(outputs of unit)/d(its unknown inputs) over a step of h, by probing with rollback (cached per h)."""
        key = (name, h)
        D = self._sens.get(key)
        if D is None:
            idx_u = self.c.unit_unknowns[name]
            idx_y = self.c.unit_outputs[name]
            D = np.zeros((len(idx_y), len(idx_u)))
            unit = self.c.units[name]
            for j, iu in enumerate(idx_u):
                unit.set_state(state, t)
                Up = U.copy()
                Up[iu] += 1.0
                Yp = Y1.copy()
                self.c.step_unit(name, t, h, Up, Yp)
                D[:, j] = Yp[idx_y] - Y1[idx_y]
                self.stats["probes"] += 1
            unit.set_state(state, t)
            self._sens[key] = D
        return D

    def _constrained_step(self, name, t, h, U, Y1):
        """Step a unit with constraints: correct its constraint inputs so the constrained outputs hit their values."""
        cons = self.c.constraints_of[name]
        if not cons:
            self.c.step_unit(name, t, h, U, Y1)
            return
        unit = self.c.units[name]
        state = unit.get_state()
        try:
            self.c.step_unit(name, t, h, U, Y1)
            cin = [self.c.uidx[p] for c in cons for p in c.inputs]
            cout = [self.c.oidx[p] for c in cons for p in c.outputs]
            target = np.array([v for c in cons for v in c.values])
            miss = Y1[cout] - target
            for attempt in range(3):
                if np.abs(miss).max() <= self.tol * self._scale(Y1[cout], U[cin]):
                    return
                D = self._unit_sensitivity(name, t, h, U, Y1, state)
                idx_u = self.c.unit_unknowns[name]
                idx_y = self.c.unit_outputs[name]
                S = D[np.ix_([idx_y.index(o) for o in cout], [idx_u.index(i) for i in cin])]
                U[cin] -= np.linalg.solve(S, miss)
                unit.set_state(state, t)
                self.stats["rollbacks"] += 1
                self.c.step_unit(name, t, h, U, Y1)
                self.stats["corrections"] += 1
                miss = Y1[cout] - target
                if attempt == 1:
                    self._sens.pop((name, h), None)
            raise AlgorithmError(f"constraint of unit '{name}' not met at t = {t + h:.10g}: residual "
                                 f"{np.abs(miss).max():.3e}")
        finally:
            unit.free_state(state)


class Jacobi(CouplingAlgorithm):
    """Non-iterative parallel coupling with the clamp enforced by a linear correction."""

    name = "jacobi"

    def advance(self, t, h, Y0):
        U = self.c.explicit_inputs(self.U, Y0, t)
        Y1 = Y0.copy()
        for name in self.c.spec.order:
            self._constrained_step(name, t, h, U, Y1)
        return U, Y1


class GaussSeidel(CouplingAlgorithm):
    """Sequential coupling in ``simulation.order``: each unit uses the newest outputs of the units before it."""

    name = "gauss-seidel"

    def advance(self, t, h, Y0):
        U = self.U.copy()
        Ynew = Y0.copy()
        for name in self.c.spec.order:
            mine = self.c.unit_unknowns[name]
            U[mine] = self.c.explicit_inputs(U, Ynew, t)[mine]  # only this unit's inputs: the others are held
            self._constrained_step(name, t, h, U, Ynew)
        return U, Ynew


class Implicit(CouplingAlgorithm):
    """Interface equations solved each step with a probed, cached interface Jacobian."""

    name = "implicit"

    def __init__(self, coupling, tol=1e-11, max_iter=4):
        super().__init__(coupling, tol)
        self.max_iter = max_iter
        self._jac = {}

    def _jacobian(self, t, h, U, Y1, states):
        """dr/dU = Ru + (Ry/2 + Rc) dY1/dU with dY1/dU block-diagonal per unit (probed with rollback)."""
        J = self._jac.get(h)
        if J is not None:
            return J
        c = self.c
        dY = np.zeros((len(c.outputs), len(c.unknowns)))
        for name in c.units:
            if not c.unit_unknowns[name]:
                continue
            D = self._unit_sensitivity(name, t, h, U, Y1, states[name])
            dY[np.ix_(c.unit_outputs[name], c.unit_unknowns[name])] = D
        J = c.Ru + (0.5 * c.Ry + c.Rc) @ dY
        self._jac[h] = J
        self.stats["jacobian_refreshes"] += 1
        return J

    def _step_all(self, t, h, U, Y0):
        Y1 = Y0.copy()
        for name in self.c.spec.order:
            self.c.step_unit(name, t, h, U, Y1)
        return Y1

    def advance(self, t, h, Y0):
        c = self.c
        states = self._save(c.units)
        try:
            U = self.U.copy()
            if h not in self._jac:  # better first guess when nothing is known yet
                U = c.explicit_inputs(U, Y0, t)
            Y1 = self._step_all(t, h, U, Y0)
            r = c.residual(U, Y0, Y1, t)
            for it in range(self.max_iter):
                if np.abs(r).max() <= self.tol * self._scale(U, Y1):
                    return U, Y1
                if it == 2:  # the cached Jacobian does not fit (non-linear unit or changed unit): refresh it
                    self._jac.pop(h, None)
                    for name in c.units:
                        self._sens.pop((name, h), None)
                J = self._jacobian(t, h, U, Y1, states)
                U = U - np.linalg.solve(J, r)
                self._restore(states, t)
                Y1 = self._step_all(t, h, U, Y0)
                r = c.residual(U, Y0, Y1, t)
                self.stats["corrections"] += 1
            if np.abs(r).max() <= self.tol * self._scale(U, Y1):
                return U, Y1
            raise AlgorithmError(f"interface equations not solved at t = {t:.10g} (residual {np.abs(r).max():.3e} "
                                 f"after {self.max_iter} corrections)")
        finally:
            self._free(states)


ALGORITHM_CLASSES = {cls.name: cls for cls in (Jacobi, GaussSeidel, Implicit)}


def make_algorithm(name: str, coupling: Coupling) -> CouplingAlgorithm:
    try:
        return ALGORITHM_CLASSES[name](coupling)
    except KeyError:
        raise ValueError(f"--algorithm must be one of {', '.join(ALGORITHM_CLASSES)}; got {name!r}") from None
