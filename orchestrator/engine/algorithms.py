r"""Coupling algorithms: how one macro step of the coupled units is taken.

All algorithms hold every unit input constant over the step (FMI
co-simulation) and differ in how the held values are chosen:

* :class:`Jacobi` -- non-iterative: bond inputs from the outputs at the start of
  the step; the constraint inputs (the clamp) by a linear correction from the
  unit's step response (probed once per step size with rollback), so the
  constrained outputs are zero at the end of every step to rounding.
* :class:`GaussSeidel` -- the same, units stepped one after another in the
  stated order, each using the end-of-step outputs of the units already stepped.
* :class:`Implicit` -- the interface equations (docs/theory.md#co-simulation-coupling)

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

import math

import numpy as np

from orchestrator.engine.coupling import Coupling, single_terms  # noqa: F401 (single_terms: for engine.kernel)
from orchestrator.engine.fmu import FmuCallError

__all__ = ["AlgorithmError", "Coupling", "CouplingAlgorithm", "Jacobi", "GaussSeidel", "Implicit", "make_algorithm"]


class AlgorithmError(RuntimeError):
    """The coupling could not be solved (names the step time and the residual)."""


class CouplingAlgorithm:
    """Template for a coupling algorithm: :meth:`step` calls :meth:`advance`.

    Attributes
    ----------
    U : ndarray
        Held inputs of the last step (the unknowns of :class:`Coupling`).
    Y : ndarray
        Coupled (and watched) outputs at the current time.

    A step writes its U and Y into the step vector of the coupling that does not
    hold the current ones (:meth:`_target`), so the previous step's values stay
    valid as Y0 while the step is taken and nothing is allocated per step.
    """

    name = "base"

    def __init__(self, coupling: Coupling, tol: float = 1e-11):
        self.c = coupling
        self.tol = tol
        self.U = coupling.Uv[0]
        self.Y = None
        self._row = 0     # the step vector holding U and Y
        self._sens = {}
        self._sens_inv = {}
        #: the compiled kernel taking the steps (orchestrator.engine.kernel.BlockStepper), or None
        self.kernel = None
        self.stats = {"probes": 0, "corrections": 0, "jacobian_refreshes": 0, "rollbacks": 0}
        if coupling.channels is not None:   # direct channels send what this algorithm's bonds would use
            coupling.channels.configure(midpoint=self.name == "implicit")

    def initialize(self, t0: float) -> None:
        c = self.c
        self.Y = c.read_all(c.Yv[0])
        if c.channels is not None:
            c.channels.initialize(self.Y, c.sources_on_unknowns(t0))
        c.explicit_inputs_into(c.Uv[0], c.Yv[0], t0, c.Uv[1])
        c.Uv[0][:] = c.Uv[1]
        self.U, self._row = c.Uv[0], 0
        c.Z = self.Y

    def _target(self):
        """The views (U, Y) of the step vector the next step writes: the row after the current one."""
        r = self._row + 1
        if r == self.c.rows:
            r = 0
        return self.c.Uv[r], self.c.Yv[r]

    def step(self, t: float, h: float):
        """One macro step from t to t + h; returns (U held, Y at t, Y at t + h).

        The returned arrays are the coupling's step vectors: valid until the step after next. Taken by
        the compiled kernel when one is attached (:mod:`orchestrator.engine.kernel`), else by :meth:`advance`.
        """
        if self.kernel is not None:
            Y0 = self.Y
            done, error = self.kernel.run((t,), h)
            if error is not None:
                raise error
            return self.U, Y0, self.Y
        return self._python_step(t, h)

    def steps(self, ts, h: float):
        """Macro steps of size h from each of the times ``ts`` in turn (their rows written in the ring).

        Returns ``(done, error)``: the number of complete steps and None, or the FmuCallError that
        stopped the next one. With the kernel one call for the whole block.
        """
        if self.kernel is not None:
            return self.kernel.run(ts, h)
        for i, t in enumerate(ts):
            try:
                self._python_step(t, h)
            except FmuCallError as exc:
                return i, exc
        return len(ts), None

    def _python_step(self, t: float, h: float, start: int = 0):
        """:meth:`step` by :meth:`advance`; ``start`` > 0: the rest of a step the kernel began (from that
        unit in the stepping order on: the held inputs and the outputs of the units before are in place)."""
        Y0 = self.Y
        U, Y1 = self.advance(t, h, Y0) if not start else self.advance(t, h, Y0, start)
        r = self.c.row_of(U, Y1)
        if r is None:  # an algorithm that made its own arrays: into the next row, so the rows stay in step order
            Ut, Yt = self._target()
            Ut[:], Yt[:] = U, Y1
            U, Y1 = Ut, Yt
            r = self.c.row_of(U, Y1)
        ch = self.c.channels
        if ch is not None:   # the values this step sent into the delay lines, then what the next step receives
            ch.record(U, Y0, Y1, self.c.sources_on_unknowns(t), self.c._pairs[r] if r and Y0 is self.c.Yv[r - 1]
                      else None)
            ch.prepare()
        self.U, self.Y, self._row = U, Y1, r
        self.c.Z = Y1
        return U, Y0, Y1

    def advance(self, t, h, Y0):  # pragma: no cover - abstract
        raise NotImplementedError

    # -- rollback of a whole macro step (variable step control) -------------
    def snapshot(self):
        """Everything a rejected macro step must undo: the unit states (fmi2GetFMUstate), U and Y.

        The states are the snapshot's own (not the units' reused rollback states, which
        the constrained step and the Jacobian probes refresh within the step): free them
        with :meth:`release`.
        """
        states = {n: u.get_state() for n, u in self.c.units.items()}
        return states, self.U.copy(), None if self.Y is None else self.Y.copy(), self._row

    def restore(self, snap, t: float) -> None:
        """Return to ``snap`` (taken at time t): unit states, held inputs and outputs (in their step vector)."""
        states, U, Y, row = snap
        self._restore(states, t)
        self._row = row
        self.U, self.Y = self.c.Uv[row], self.c.Yv[row]
        self.U[:] = U
        if Y is not None:
            self.Y[:] = Y
        self.c.Z = self.Y

    def release(self, snap) -> None:
        for n, s in snap[0].items():
            self.c.units[n].free_state(s)

    def _cache(self, cache: dict, key, value, limit: int = 64):
        """Store in a per-step-size cache, dropping the oldest entry beyond ``limit`` step sizes."""
        if len(cache) >= limit:
            cache.pop(next(iter(cache)))
        cache[key] = value
        return value

    # -- shared pieces ------------------------------------------------------
    def _save(self, names):
        return {n: self.c.units[n].snapshot() for n in names}

    def _restore(self, states, t):
        for n, s in states.items():
            self.c.units[n].set_state(s, t)
        self.stats["rollbacks"] += 1

    def _free(self, states):
        pass  # the states are the units' own snapshots (FmuUnit.snapshot), reused every step

    def _unit_sensitivity(self, name, t, h, U, Y1, state):
        """d(outputs of unit)/d(its unknown inputs) over a step of h, by probing with rollback (cached per h)."""
        key = (name, h)
        D = self._sens.get(key)
        if D is None:
            idx_u = self.c.unit_unknowns[name]
            ysl = self.c.y_slice[name]
            D = np.zeros((ysl.stop - ysl.start, len(idx_u)))
            unit = self.c.units[name]
            for j, iu in enumerate(idx_u):
                unit.set_state(state, t)
                Up = U.copy()
                Up[iu] += 1.0
                Yp = Y1.copy()
                self.c.step_unit(name, t, h, Up, Yp)
                D[:, j] = Yp[ysl] - Y1[ysl]
                self.stats["probes"] += 1
            unit.set_state(state, t)
            self._cache(self._sens, key, D)
        return D

    def _constrained_step(self, name, t, h, U, Y1):
        """Step a unit with constraints: correct its constraint inputs so the constrained outputs hit their values.

        The unit is linear in its inputs over a step, so the correction with the probed step response
        S = d y_c / d u_c (cached per step size) meets the constraint to rounding: the unit is stepped
        once with the held constraint inputs, rolled back and stepped again with the corrected ones.
        """
        cons = self.c.constraints_of[name]
        if not cons:
            self.c.step_unit(name, t, h, U, Y1)
            return
        unit = self.c.units[name]
        state = unit.snapshot()
        usl, ysl, target, block = self.c.constraint_index[name]
        step_unit = self.c.step_unit
        step_unit(name, t, h, U, Y1)
        miss = _constraint_miss(Y1[ysl].tolist(), target, U[usl].tolist(), self.tol)
        if miss is None:
            return
        for attempt in range(3):
            Sinv = self._sens_inv.get((name, h))
            if Sinv is None:
                inv = np.linalg.inv(self._unit_sensitivity(name, t, h, U, Y1, state)[block])
                Sinv = self._cache(self._sens_inv, (name, h), (inv, inv.tolist()))
            _correct(U, usl, Sinv, miss)
            unit.set_state(state, t)
            step_unit(name, t, h, U, Y1)
            miss = _constraint_miss(Y1[ysl].tolist(), target, U[usl].tolist(), self.tol)
            if miss is None:
                self.stats["rollbacks"] += attempt + 1
                self.stats["corrections"] += attempt + 1
                return
            if attempt == 1:
                self._sens.pop((name, h), None)
                self._sens_inv.pop((name, h), None)
        self.stats["rollbacks"] += 3
        self.stats["corrections"] += 3
        raise AlgorithmError(f"constraint of unit '{name}' not met at t = {t + h:.10g}: residual "
                             f"{max(abs(m) for m in miss):.3e}")


def _newton_update(Jinv, r, U) -> None:
    """U -= Jinv @ r, summed column by column (d = ((J[:, 0] r0 + J[:, 1] r1) + ...): the kernel's order)."""
    d = np.multiply(Jinv, r).cumsum(axis=1)[:, -1]
    U -= d


def _constraint_miss(yc, target, uc, tol):
    """None when the constrained outputs ``yc`` meet ``target`` within tol * max(1, |yc|, |uc|), else the miss.

    Python floats (a constraint has a few entries); a non-finite miss never counts as met."""
    miss = list(map(float.__sub__, yc, target))
    m = max(map(abs, miss))
    if m <= tol * max(1.0, max(map(abs, yc)), max(map(abs, uc))) and math.isfinite(sum(miss)):
        return None
    return miss


def _within(miss, tol, *values) -> bool:
    """max|miss| <= tol * max(1, max|values|), on Python floats (a few entries: lists or small arrays).

    A non-finite entry of ``miss`` never counts as within."""
    x = miss.tolist() if isinstance(miss, np.ndarray) else miss
    if not x:
        return True
    if not math.isfinite(sum(x)):
        return False
    scale = 1.0
    for a in values:
        if len(a):
            scale = max(scale, max(map(abs, a.tolist() if isinstance(a, np.ndarray) else a)))
    return max(map(abs, x)) <= tol * scale


def _correct(U, usl, Sinv, miss) -> None:
    """U[usl] -= Sinv @ miss; ``Sinv`` = (array, nested lists): the clamp's 2 x 2 case on Python floats."""
    if len(miss) == 2:
        (a, b), (c, d) = Sinv[1]
        m0, m1 = miss
        u0, u1 = U[usl].tolist()
        U[usl] = (u0 - (a * m0 + b * m1), u1 - (c * m0 + d * m1))
    else:
        U[usl] -= Sinv[0] @ np.asarray(miss)


class Jacobi(CouplingAlgorithm):
    """Non-iterative parallel coupling with the clamp enforced by a linear correction."""

    name = "jacobi"

    def advance(self, t, h, Y0, start=0):
        c = self.c
        U, Y1 = self._target()
        if not start:
            c.explicit_inputs_into(self.U, Y0, t, U)
        for name, unit, bound in c.order_plans[self._row + 1 if self._row + 1 < c.rows else 0][start:]:
            if bound is not None:   # one exchange in place (the common case)
                unit.exchange_bound(bound, t, h)
            else:
                self._constrained_step(name, t, h, U, Y1)
        return U, Y1


class GaussSeidel(CouplingAlgorithm):
    """Sequential coupling in ``simulation.order``: each unit uses the newest outputs of the units before it."""

    name = "gauss-seidel"

    def advance(self, t, h, Y0, start=0):
        c = self.c
        U, Ynew = self._target()
        if not start:
            U[:] = self.U
            Ynew[:] = Y0
        for name in c.spec.order[start:]:
            mine = c.u_slice[name]
            U[mine] = c.explicit_inputs(U, Ynew, t)[mine]  # only this unit's inputs: the others are held
            self._constrained_step(name, t, h, U, Ynew)
        return U, Ynew


class Implicit(CouplingAlgorithm):
    """Interface equations solved each step with a probed, cached interface Jacobian."""

    name = "implicit"

    def __init__(self, coupling, tol=1e-11, max_iter=4):
        super().__init__(coupling, tol)
        self.max_iter = max_iter
        self._jac = {}
        self._jac_inv = {}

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
            dY[c.y_slice[name], c.u_slice[name]] = D
        J = c.Ru + (0.5 * c.Ry + c.Rc) @ dY
        self._cache(self._jac, h, J)
        self._cache(self._jac_inv, h, np.linalg.inv(J))  # the Newton correction of every step is one product
        self.stats["jacobian_refreshes"] += 1
        return J

    def _step_all(self, t, h, U, Y1):
        for name in self.c.spec.order:
            self.c.step_unit(name, t, h, U, Y1)

    def _ok(self, r, U, Y1) -> bool:
        return _within(r, self.tol, U, Y1.take(self.c.coupled))

    def advance(self, t, h, Y0):
        c = self.c
        states = self._save(c.units)
        try:
            U, Y1 = self._target()
            if h not in self._jac:  # better first guess when nothing is known yet
                c.explicit_inputs_into(self.U, Y0, t, U)
            else:
                U[:] = self.U
            self._step_all(t, h, U, Y1)
            r = c.residual(U, Y0, Y1, t)
            for it in range(self.max_iter):
                if self._ok(r, U, Y1):
                    return U, Y1
                if it == 2:  # the cached Jacobian does not fit (non-linear unit or changed unit): refresh it
                    self._jac.pop(h, None)
                    self._jac_inv.pop(h, None)
                    for name in c.units:
                        self._sens.pop((name, h), None)
                        self._sens_inv.pop((name, h), None)
                self._jacobian(t, h, U, Y1, states)
                _newton_update(self._jac_inv[h], r, U)
                self._restore(states, t)
                self._step_all(t, h, U, Y1)
                r = c.residual(U, Y0, Y1, t)
                self.stats["corrections"] += 1
            if self._ok(r, U, Y1):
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
