"""The interface of a coupled system, :class:`Coupling`: the layout of the held inputs U and outputs Y of the
units, the bond, constraint and source terms on them, and the step vectors X = [U, Y] the algorithms step."""
from __future__ import annotations

import numpy as np

from orchestrator.engine.channels import ChannelLine, channel_bonds, wave_betas
from orchestrator.spec.scenario import SystemSpec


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
        name -> :class:`orchestrator.engine.fmu.FmuUnit` (initialised).
    watch : sequence of Port
    """

    def __init__(self, spec: SystemSpec, units: dict, watch=(), rows: int = 2, step_size: float | None = None):
        self.spec, self.units, self.sources, names = spec, units, spec.sources, list(units)
        (self.constraints_of, self.watch, self.unknowns, self.outputs, self.u_slice, self.y_slice, self.c_slices,
         self.uidx, self.oidx, self.coupled, self.widx, self.unit_unknowns) = _unit_indices(spec, names, watch)
        self.nu, self.ny = nu, ny = len(self.unknowns), len(self.outputs)
        self.src_only_of, self._source_rows, self.source_conj = _source_terms(spec.sources, names, self.uidx, self.oidx)
        self.read_io, self.set_io, self.src_io = _unit_io(self)
        self.P, self.bond_mask, self.W, self.bond_a, self.bond_b = _bond_matrix(spec, self.uidx, self.oidx, nu, ny)
        self.constraint_index, self.Rc, self.constraint_values = _constraint_indices(
            spec, self.constraints_of, self.c_slices, self.uidx, self.oidx, nu, ny)
        self.Ru, self.Ry, self._res_mats, self._Rpair, self.residual_terms = _residual(self.P, self.Rc, self.bond_mask)
        self._sou, self.rows = None, max(2, int(rows))
        self.X, self.Uv, self.Yv, self._pairs, self._rows, self.order_plans = _step_vectors(self)
        self.Z = self.Yv[0]
        self.channels, self.kernel_unsupported = _channels(self, step_size or spec.step_size)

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


def _unit_indices(spec, names, watch):
    """The layout of U and Y, each unit's share one contiguous slice (its constraint ports first), and the index
    maps: ``(constraints_of, watch, unknowns, outputs, u_slice, y_slice, c_slices, uidx, oidx, coupled, widx,
    unit_unknowns)``, the attributes of :class:`Coupling` of those names."""
    constraints_of = {n: [c for c in spec.constraints if c.inputs[0].unit == n] for n in names}
    bond_in = [p for b in spec.bonds for p in (b.a_in, b.b_in)]
    coupled = [p for b in spec.bonds for p in (b.a_out, b.b_out)]
    coupled += [p for c in spec.constraints for p in c.outputs] + [src.conjugate for src in spec.sources]
    coupled = list(dict.fromkeys(coupled))
    watch = list(dict.fromkeys(watch))
    unknowns, outputs, u_slice, y_slice, c_slices = [], [], {}, {}, {}
    for n in names:
        cin = [p for c in constraints_of[n] for p in c.inputs]
        cout = list(dict.fromkeys(p for c in constraints_of[n] for p in c.outputs))
        mine_u = list(dict.fromkeys(cin + [p for p in bond_in if p.unit == n]))
        mine_y = cout + [p for p in coupled if p.unit == n and p not in cout]
        mine_y += [p for p in watch if p.unit == n and p not in mine_y]
        u0, y0 = len(unknowns), len(outputs)
        unknowns, outputs = unknowns + mine_u, outputs + mine_y
        u_slice[n], y_slice[n] = slice(u0, len(unknowns)), slice(y0, len(outputs))
        c_slices[n] = (slice(u0, u0 + len(cin)), slice(y0, y0 + len(cout)))
    uidx, oidx = {p: i for i, p in enumerate(unknowns)}, {p: i for i, p in enumerate(outputs)}
    return (constraints_of, watch, unknowns, outputs, u_slice, y_slice, c_slices, uidx, oidx,
            np.array([oidx[p] for p in coupled], dtype=int), {p: oidx[p] for p in watch},
            {n: list(range(len(unknowns)))[u_slice[n]] for n in names})


def _source_terms(sources, names, uidx, oidx):
    """The sources on the inputs, u_i += sum of the sources on i: ``(src_only_of, source_rows, source_conj)``, per
    unit the inputs driven by sources only, (source j, unknown i) pairs, and the sources' conjugates in Y."""
    src_only = {}
    for src in sources:
        if src.input not in uidx:
            src_only.setdefault(src.input, []).append(src)
    return ({n: [(p, srcs) for p, srcs in src_only.items() if p.unit == n] for n in names},
            [(j, uidx[src.input]) for j, src in enumerate(sources) if src.input in uidx],
            np.array([oidx[src.conjugate] for src in sources], dtype=int))


def _unit_io(c):
    """The value references of each unit of the coupling ``c``: ``(read_io, set_io, src_io)``, of its slice of Y, of
    its slice of U and of its inputs driven by sources only (set with their own fmi2SetReal before each step)."""
    read_io = {n: u.real_io([u.ref(p.var) for p in c.outputs[c.y_slice[n]]]) for n, u in c.units.items()}
    set_io = {n: u.real_io([u.ref(p.var) for p in c.unknowns[c.u_slice[n]]]) for n, u in c.units.items()}
    return read_io, set_io, {n: u.real_io([u.ref(p.var) for p, _ in c.src_only_of[n]]) for n, u in c.units.items()}


def _bond_matrix(spec, uidx, oidx, nu, ny):
    """The power-conserving interconnection U_bond = P Y + s (u_a = sign y_b, u_b = -sign y_a; a channel's other
    side comes from its delay line, a wave bond keeps its own output's share of u~ = sqrt(2/beta) a* - y/beta),
    ``(P, bond_mask, W, bond_a, bond_b)``: W gives the explicit (Jacobi) inputs U = W [U_prev, Y] + s (the other
    rows keep U_prev); bond_a, bond_b the (U, Y) indices of the bonds' sides (energy bookkeeping)."""
    bonds, P = spec.bonds, np.zeros((nu, ny))
    for b in bonds:
        if b.delay > 0.0:
            if b.kind == "wave":
                beta_a, beta_b = wave_betas(b)
                P[uidx[b.a_in], oidx[b.a_out]] = -1.0 / beta_a
                P[uidx[b.b_in], oidx[b.b_out]] = -1.0 / beta_b
            continue
        P[uidx[b.a_in], oidx[b.b_out]] = b.sign
        P[uidx[b.b_in], oidx[b.a_out]] = -b.sign
    bond_mask = np.zeros(nu, dtype=bool)
    bond_mask[[uidx[p] for b in bonds for p in (b.a_in, b.b_in)]] = True
    W = np.zeros((nu, nu + ny))
    W[:, nu:] = P
    for i in np.flatnonzero(~bond_mask):
        W[i, i] = 1.0
    return (P, bond_mask, W,
            (np.array([uidx[b.a_in] for b in bonds], dtype=int), np.array([oidx[b.a_out] for b in bonds], dtype=int)),
            (np.array([uidx[b.b_in] for b in bonds], dtype=int), np.array([oidx[b.b_out] for b in bonds], dtype=int)))


def _constraint_indices(spec, constraints_of, c_slices, uidx, oidx, nu, ny):
    """The clamp (algebraic constraints) Rc Y1 = values, a row per constraint input: ``(constraint_index, Rc,
    constraint_values)``, constraint_index[unit] = (input slice, output slice, targets, k x k index)."""
    constraint_index = {}
    for n, cons in constraints_of.items():
        if cons:
            usl, ysl = c_slices[n]
            target = [float(v) for c in cons for v in c.values]
            k = usl.stop - usl.start
            constraint_index[n] = (usl, ysl, target, np.ix_(range(k), range(k)))
    Rc, constraint_values = np.zeros((nu, ny)), np.zeros(nu)
    for c in spec.constraints:
        for i, o, v in zip(c.inputs, c.outputs, c.values):
            Rc[uidx[i], oidx[o]] = 1.0
            constraint_values[uidx[i]] = v
    return constraint_index, Rc, constraint_values


def _residual(P, Rc, bond_mask):
    """The residual r = Ru U + Ry (Y0 + Y1)/2 + Rc Y1 - rhs(t), Ry = -P: ``(Ru, Ry, res_mats, Rpair, terms)``, Ru
    the diagonal bond mask, res_mats = (mask, Ry/2, Ry/2 + Rc) by Y0 and Y1, Rpair the same on two consecutive rows
    [U_prev, Y0, U, Y1], terms per row ((ru U + c0 Y0[o0]) + c1 Y1[o1]) - rhs, the order of the Python path and
    the compiled kernel alike (None: a row has more terms)."""
    Ru, Ry = np.diag(bond_mask.astype(float)), -P
    res_mats = (bond_mask.astype(float), 0.5 * Ry, 0.5 * Ry + Rc)
    Rpair = np.hstack([np.zeros((P.shape[0], P.shape[0])), res_mats[1], np.diag(res_mats[0]), res_mats[2]])
    return Ru, Ry, res_mats, Rpair, _row_terms(res_mats)


def _step_vectors(c):
    """The step vectors X[r] = [U, Y] (rows of one array) bound to every unit's fmi2SetReal/fmi2GetReal:
    ``(X, Uv, Yv, pairs, rows, order_plans)``; pairs[r] = rows r-1, r as one vector; rows: id of a row's U view ->
    (row, its Y view, unit -> bound exchange or None); order_plans: per row the units in ``simulation.order`` as
    (name, unit, bound exchange, None when the unit needs more: constraints, source-only inputs, no library)."""
    X = np.zeros((c.rows, c.nu + c.ny))
    units, names, nu, R, base, stride = c.units, list(c.units), c.nu, c.rows, X.ctypes.data, X.strides[0]
    Uv, Yv = [x[:nu] for x in X], [x[nu:] for x in X]
    bound = {n: units[n].bind([units[n].ref(p.var) for p in c.unknowns[c.u_slice[n]]],
                              [base + r * stride + 8 * c.u_slice[n].start for r in range(R)],
                              [units[n].ref(p.var) for p in c.outputs[c.y_slice[n]]],
                              [base + r * stride + 8 * (nu + c.y_slice[n].start) for r in range(R)])
             for n in names}
    return (X, Uv, Yv, [None] + [X[r - 1:r + 1].reshape(-1) for r in range(1, R)],
            {id(Uv[r]): (r, Yv[r], {n: None if bound[n] is None else bound[n][r] for n in names}) for r in range(R)},
            [[(n, units[n], None if (c.constraints_of[n] or c.src_only_of[n] or bound[n] is None) else bound[n][r])
              for n in c.spec.order] for r in range(R)])


def _channels(c, h):
    """The delay lines of delayed and wave bonds (:mod:`orchestrator.engine.channels`, macro step h) and why the
    compiled kernel cannot step the coupling: ``(channels, kernel_unsupported)``, (None, None) without them."""
    why = "delayed or wave bonds (their delay lines are stepped by the Python path)"
    return (ChannelLine(c, h), why) if channel_bonds(c.spec) else (None, None)
