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

from .fmu import FmuCallError
from .channels import ChannelLine, channel_bonds, wave_betas
from .system import SystemSpec

__all__ = ["AlgorithmError", "Coupling", "CouplingAlgorithm", "Jacobi", "GaussSeidel", "Implicit", "make_algorithm"]


class AlgorithmError(RuntimeError):
    """The coupling could not be solved (names the step time and the residual)."""


class Coupling:
    """The interface of a system: unknown held inputs, coupled outputs, sources, residual.

    Unknowns U are the inputs driven by bonds and constraints; Y holds the outputs
    that bonds, constraints and sources refer to, followed per unit by the watched
    variables (``watch``: recorded ones, unit energies). Every unit's share of U and
    of Y is one contiguous slice (its constraint inputs and outputs first), read and
    written with one fmi2SetReal and one fmi2GetReal per step; ``Z`` is the Y of the
    latest complete step, so observers need no FMI call of their own.

    The held inputs and the outputs of a step live in one of two preallocated
    vectors X = [U, Y] (:attr:`X`; a step writes the one the previous step did not),
    bound to the units' fmi2SetReal/fmi2GetReal by address (:meth:`FmuUnit.bind`):
    the coupling of the linear bonds is the fixed matrix :attr:`W`,
    U = W [U_prev, Y_prev] + sources, and no value is copied on the hot path.

    Parameters
    ----------
    spec : SystemSpec
    units : dict
        name -> :class:`orchestrator.fmu.FmuUnit` (initialised).
    watch : sequence of Port
    """

    def __init__(self, spec: SystemSpec, units: dict, watch=(), rows: int = 2, step_size: float | None = None):
        self.spec = spec
        self.units = units
        names = list(units)
        self.constraints_of = {n: [c for c in spec.constraints if c.inputs[0].unit == n] for n in names}
        bond_in = [p for b in spec.bonds for p in (b.a_in, b.b_in)]
        coupled = [p for b in spec.bonds for p in (b.a_out, b.b_out)]
        coupled += [p for c in spec.constraints for p in c.outputs] + [src.conjugate for src in spec.sources]
        coupled = list(dict.fromkeys(coupled))
        self.watch = list(dict.fromkeys(watch))
        unknowns, outputs = [], []
        self.u_slice, self.y_slice, self.c_slices = {}, {}, {}
        for n in names:
            cin = [p for c in self.constraints_of[n] for p in c.inputs]
            cout = list(dict.fromkeys(p for c in self.constraints_of[n] for p in c.outputs))
            mine_u = list(dict.fromkeys(cin + [p for p in bond_in if p.unit == n]))
            mine_y = cout + [p for p in coupled if p.unit == n and p not in cout]
            mine_y += [p for p in self.watch if p.unit == n and p not in mine_y]
            u0, y0 = len(unknowns), len(outputs)
            unknowns += mine_u
            outputs += mine_y
            self.u_slice[n] = slice(u0, len(unknowns))
            self.y_slice[n] = slice(y0, len(outputs))
            self.c_slices[n] = (slice(u0, u0 + len(cin)), slice(y0, y0 + len(cout)))
        self.unknowns = unknowns
        self.uidx = {p: i for i, p in enumerate(unknowns)}
        self.outputs = outputs
        self.oidx = {p: i for i, p in enumerate(outputs)}
        self.coupled = np.array([self.oidx[p] for p in coupled], dtype=int)
        self.sources = spec.sources
        self.widx = {p: self.oidx[p] for p in self.watch}
        nu, ny = len(unknowns), len(outputs)
        self.unit_unknowns = {n: list(range(nu))[self.u_slice[n]] for n in names}
        self.read_io = {n: units[n].real_io([units[n].ref(p.var) for p in outputs[self.y_slice[n]]]) for n in names}
        src_only = {}
        for src in spec.sources:
            if src.input not in self.uidx:
                src_only.setdefault(src.input, []).append(src)
        self.src_only_of = {n: [(p, srcs) for p, srcs in src_only.items() if p.unit == n] for n in names}
        self.set_io = {n: units[n].real_io([units[n].ref(p.var) for p in unknowns[self.u_slice[n]]]) for n in names}
        #: inputs driven by sources only, set with their own fmi2SetReal before each step of the unit
        self.src_io = {n: units[n].real_io([units[n].ref(p.var) for p, _ in self.src_only_of[n]]) for n in names}
        self.constraint_index = {}
        for n, cons in self.constraints_of.items():
            if cons:
                usl, ysl = self.c_slices[n]
                target = [float(v) for c in cons for v in c.values]
                k = usl.stop - usl.start
                self.constraint_index[n] = (usl, ysl, target, np.ix_(range(k), range(k)))
        # bonds: U_bond = P @ Y + sources; constraints: Rc @ Y1 = values (row of the constraint's input)
        P = np.zeros((nu, ny))
        Rc = np.zeros((nu, ny))
        for b in spec.bonds:
            if b.delay > 0.0:   # a channel (orchestrator.channels): the other side's value comes from the line
                if b.kind == "wave":   # u~ = sqrt(2/beta) a* - y/beta at each end: the own output's share here
                    beta_a, beta_b = wave_betas(b)
                    P[self.uidx[b.a_in], self.oidx[b.a_out]] = -1.0 / beta_a
                    P[self.uidx[b.b_in], self.oidx[b.b_out]] = -1.0 / beta_b
                continue
            P[self.uidx[b.a_in], self.oidx[b.b_out]] = b.sign
            P[self.uidx[b.b_in], self.oidx[b.a_out]] = -b.sign
        self.bond_mask = np.zeros(nu, dtype=bool)
        self.bond_mask[[self.uidx[p] for p in bond_in]] = True
        self.constraint_values = np.zeros(nu)
        for c in spec.constraints:
            for i, o, v in zip(c.inputs, c.outputs, c.values):
                Rc[self.uidx[i], self.oidx[o]] = 1.0
                self.constraint_values[self.uidx[i]] = v
        self.P, self.Rc = P, Rc
        # residual r = Ru U + Ry (Y0 + Y1)/2 + Rc Y1 - rhs(t)
        self.Ru = np.diag(self.bond_mask.astype(float))
        self.Ry = -P
        # explicit (Jacobi) inputs U = W [U_prev, Y] + sources: bond rows from P, constraint rows kept
        self.W = np.zeros((nu, nu + ny))
        self.W[:, nu:] = P
        for i in np.flatnonzero(~self.bond_mask):
            self.W[i, i] = 1.0
        # energy bookkeeping: bond port indices, source conjugates
        self.bond_a = (np.array([self.uidx[b.a_in] for b in spec.bonds], dtype=int),
                       np.array([self.oidx[b.a_out] for b in spec.bonds], dtype=int))
        self.bond_b = (np.array([self.uidx[b.b_in] for b in spec.bonds], dtype=int),
                       np.array([self.oidx[b.b_out] for b in spec.bonds], dtype=int))
        self.source_conj = np.array([self.oidx[src.conjugate] for src in spec.sources], dtype=int)
        self._source_rows = [(j, self.uidx[src.input]) for j, src in enumerate(self.sources) if src.input in self.uidx]
        self._sou = None
        # the step vectors X[r] = [U, Y] (rows of one array) and the units' exchanges bound to each
        self.nu, self.ny = nu, ny
        self.rows = max(2, int(rows))
        self.X = np.zeros((self.rows, nu + ny))
        self.Uv = [X[:nu] for X in self.X]
        self.Yv = [X[nu:] for X in self.X]
        base, stride = self.X.ctypes.data, self.X.strides[0]
        bound = {n: units[n].bind([units[n].ref(p.var) for p in unknowns[self.u_slice[n]]],
                                  [base + r * stride + 8 * self.u_slice[n].start for r in range(self.rows)],
                                  [units[n].ref(p.var) for p in outputs[self.y_slice[n]]],
                                  [base + r * stride + 8 * (nu + self.y_slice[n].start) for r in range(self.rows)])
                 for n in names}
        #: id of a row's U view -> (row, its Y view, unit name -> bound exchange or None)
        self._rows = {id(self.Uv[r]): (r, self.Yv[r], {n: None if bound[n] is None else bound[n][r] for n in names})
                      for r in range(self.rows)}
        #: per row, the units in ``simulation.order`` as (name, unit, bound exchange or None when the
        #: unit needs more than one exchange: constraints, source-only inputs, no loaded library)
        self.order_plans = [[(n, units[n], None if (self.constraints_of[n] or self.src_only_of[n] or bound[n] is None)
                              else bound[n][r]) for n in spec.order] for r in range(self.rows)]
        self.Z = self.Yv[0]
        # the residual's matrices: Ru is the diagonal bond mask; Ry (Y0+Y1)/2 + Rc Y1 regrouped, and the same
        # acting on two consecutive rows [U_prev, Y0, U, Y1]
        self._res_mats = (self.bond_mask.astype(float), 0.5 * self.Ry, 0.5 * self.Ry + self.Rc)
        self._Rpair = np.hstack([np.zeros((nu, nu)), self._res_mats[1], np.diag(self._res_mats[0]), self._res_mats[2]])
        self._pairs = [None] + [self.X[r - 1:r + 1].reshape(-1) for r in range(1, self.rows)]
        #: the residual as one term per row of each matrix, ((ru U + c0 Y0[o0]) + c1 Y1[o1]) - rhs, evaluated in
        #: this order by the Python path and the compiled kernel alike (None: a row has more terms)
        self.residual_terms = _row_terms(self._res_mats)
        #: why the compiled kernel cannot step this coupling (None: nothing known against it)
        self.kernel_unsupported = None
        #: the delay lines of delayed and wave bonds (None without them), see orchestrator.channels
        self.channels = ChannelLine(self, step_size or spec.step_size) if channel_bonds(spec) else None
        if self.channels is not None:
            self.kernel_unsupported = "delayed or wave bonds (their delay lines are stepped by the Python path)"

    # ---------------------------------------------------------------- values
    def sources_on_unknowns(self, t: float) -> np.ndarray:
        """Sum of the sources on each unknown input at t (cached; do not modify)."""
        return self._sources(t)[0]

    def _sources(self, t: float):
        """(sources on every unknown, the same on the bond inputs only, :meth:`rhs`) at t.

        Constant and step sources are evaluated again only when they can change (at a step's start),
        sine sources every step.
        """
        cache = self._sou
        if cache is not None and cache[0] <= t < cache[1]:
            return cache[2]
        vals = [src(t) for src in self.sources]
        S = np.zeros(len(self.unknowns))
        for j, i in self._source_rows:
            S[i] += vals[j]
        until = float("inf")
        for src in self.sources:
            if src.kind == "step":
                if t < src.start - 1e-12:
                    until = min(until, src.start - 1e-12)
            elif src.kind != "constant":
                until = t
        out = (S, S * self.bond_mask, self.constraint_values + S)
        self._sou = (t, until, out) if until > t else None
        return out

    def rhs(self, t: float) -> np.ndarray:
        """Sources on the bonded inputs, and the constraint values (cached; do not modify)."""
        return self._sources(t)[2]

    def residual(self, U, Y0, Y1, t) -> np.ndarray:
        """r = Ru U + Ry (Y0 + Y1)/2 + Rc Y1 - rhs(t).

        With one term per row (:attr:`residual_terms`: every bond and constraint of this suite) in the fixed
        order ((ru U + c0 Y0[o0]) + c1 Y1[o1]) - rhs, the kernel's order; otherwise one product when Y0,
        [U, Y1] are two consecutive step vectors (the rows [U0, Y0, U, Y1] are one contiguous vector)."""
        terms = self.residual_terms
        if terms is not None:
            ru, c0, o0, c1, o1 = terms
            res = ((ru * U + c0 * Y0.take(o0)) + c1 * Y1.take(o1)) - self._sources(t)[2]
            if self.channels is not None:
                res -= self.channels.D
            return res
        r = self.row_of(U, Y1)
        if r and Y0 is self.Yv[r - 1]:
            res = self._Rpair @ self._pairs[r] - self._sources(t)[2]
        else:   # the same product on an assembled pair (the same rounding as the fused case, whatever the sizes)
            nu = self.nu
            pair = np.empty(2 * (nu + self.ny))
            pair[:nu] = 0.0
            pair[nu:nu + self.ny], pair[nu + self.ny:2 * nu + self.ny], pair[2 * nu + self.ny:] = Y0, U, Y1
            res = self._Rpair @ pair - self.rhs(t)
        if self.channels is not None:
            res -= self.channels.D
        return res

    def explicit_inputs(self, U, Y, t) -> np.ndarray:
        """Bond inputs from outputs Y (Jacobi prediction); constraint inputs kept from U."""
        S = self.sources_on_unknowns(t) if self.channels is None else self.sources_on_unknowns(t) + self.channels.D
        return np.where(self.bond_mask, self.P @ Y + S, U)

    def explicit_inputs_into(self, U, Y, t, out) -> None:
        """:meth:`explicit_inputs` written into ``out``: one product with W when U, Y are one step vector."""
        r = self.row_of(U, Y)
        if r is None:
            out[:] = self.explicit_inputs(U, Y, t)
            return
        np.matmul(self.W, self.X[r], out=out)
        out += self._sources(t)[1]
        if self.channels is not None:
            out += self.channels.D

    def row_of(self, U, Y):
        """The row r when U, Y are the views of step vector X[r], else None."""
        hit = self._rows.get(id(U))
        if hit is not None and U is self.Uv[hit[0]] and Y is hit[1]:
            return hit[0]
        return None

    # ------------------------------------------------------------ unit calls
    def read_outputs(self, name: str, Y: np.ndarray) -> None:
        """One fmi2GetReal for the unit's coupled and watched outputs (into its slice of Y)."""
        io = self.read_io[name]
        if io.n:
            Y[self.y_slice[name]] = self.units[name].read(io)

    def read_all(self, Y=None) -> np.ndarray:
        Y = np.zeros(len(self.outputs)) if Y is None else Y
        for n in self.units:
            self.read_outputs(n, Y)
        return Y

    def step_unit(self, name: str, t: float, h: float, U: np.ndarray, Y1: np.ndarray) -> None:
        """Set the unit's held inputs (unknowns from U, sources at t), step it, read its outputs into Y1.

        When U and Y1 are the views of a step vector (:attr:`X`) the unit reads and writes them in place.
        """
        unit, src_only = self.units[name], self.src_only_of[name]
        if src_only:
            unit.write(self.src_io[name], [sum(src(t) for src in srcs) for _, srcs in src_only])
        hit = self._rows.get(id(U))
        b = hit[2][name] if hit is not None and Y1 is hit[1] and U is self.Uv[hit[0]] else None
        if b is not None:
            unit.exchange_bound(b, t, h)
            return
        io, rio = self.set_io[name], self.read_io[name]
        if io.n:
            io.arr[:] = U[self.u_slice[name]]
        unit.exchange_step(io, None, t, h, rio)  # fills rio.arr
        Y1[self.y_slice[name]] = rio.arr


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
        #: the compiled kernel taking the steps (orchestrator.kernel.BlockStepper), or None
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
        the compiled kernel when one is attached (:mod:`orchestrator.kernel`), else by :meth:`advance`.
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


def single_terms(M):
    """Per row of M: (column, value) of its one nonzero, (-1, 0.0) for a zero row; None if a row has more."""
    cols, vals = np.full(M.shape[0], -1, dtype=np.int64), np.zeros(M.shape[0])
    for i in range(M.shape[0]):
        nz = np.flatnonzero(M[i])
        if len(nz) > 1:
            return None
        if len(nz):
            cols[i], vals[i] = nz[0], M[i, nz[0]]
    return cols, vals


def _row_terms(mats):
    """(ru, c0, o0, c1, o1) of the residual matrices (mask, Y0 matrix, Y1 matrix) when every row of the two
    matrices has at most one nonzero (index 0 and factor 0.0 where it has none), else None."""
    ru, A0, A1 = mats
    out = [np.asarray(ru, dtype=float).copy()]
    for A in (A0, A1):
        terms = single_terms(A)
        if terms is None:
            return None
        idx, fac = terms
        out += [fac, np.maximum(idx, 0)]
    return tuple(out)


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
