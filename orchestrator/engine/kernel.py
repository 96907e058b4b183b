"""The coupling algorithms' steps taken by the compiled block-stepping kernel (fmus/native/kernel.c).

With native units a macro step costs the units a few microseconds; the master's
Python per-step loop (ctypes calls, numpy on small vectors) cost ten times that.
:class:`BlockStepper` hands the kernel fmpy's loaded FMI functions and the
instance handles of the units, the coupling's ring of step vectors
(:attr:`orchestrator.engine.algorithms.Coupling.X`) and the coupling as data (one
(destination, source, factor) triplet per held input, the interface residual as
per-row terms, the clamp's step response inverse, the implicit Jacobian inverse)
once, and then takes a block of macro steps per call. fmpy still loads,
instantiates, initialises, and the algorithm objects keep their Python path: the
kernel computes what :mod:`orchestrator.engine.algorithms` computes, in the same order
of floating-point operations, and hands a step back to the Python algorithm
where that path does something the kernel does not (probe a step response or a
Jacobian for a new step size, refresh one after a failed correction). The unit
outputs are the same to the bit (tests/fmu/test_master_hot_path.py).

The kernel is used when every unit is a native unit of this suite (it overwrites
a given FMU state in place: rollback without allocation) loaded through fmpy's
library, the compiler is there (:func:`fmus.native.kernel.load_kernel`), and the
coupling has the form above (one source per held input, constraints of at most
two inputs); :func:`kernel_reason` says why not otherwise, and the run's
``energy.json`` records it (``"stepper"``).
"""
from __future__ import annotations

import ctypes
from ctypes import POINTER, c_double, c_long, c_size_t, c_ubyte, c_void_p

import numpy as np

from fmus.native import kernel as K
from fmus.native.kernel import load_kernel, unavailable_reason
from orchestrator.engine.algorithms import single_terms as _single_terms
from orchestrator.engine.fmu import _STATUS, FmuCallError

__all__ = ["BlockStepper", "kernel_reason", "attach_kernel"]


def _ptr(a, ctype):
    return a.ctypes.data_as(POINTER(ctype))


def kernel_reason(alg) -> str | None:
    """Why the kernel cannot take ``alg``'s steps (None: it can)."""

    c = alg.c
    if alg.name not in ("jacobi", "gauss-seidel", "implicit"):
        return f"algorithm {alg.name!r} has no kernel"
    for n, u in c.units.items():
        if not u.reuses_states or u._lean is None:
            return f"unit '{n}' is not a native unit of this suite (pythonfmu or another tool's FMU)"
    if not c.nu:
        return "the system has no coupled inputs"
    if getattr(c, "kernel_unsupported", None):
        return c.kernel_unsupported
    if _single_terms(c.W) is None:
        return "a held input depends on more than one value (not a plain bond)"
    if alg.name == "implicit" and c.residual_terms is None:
        return "the interface residual has more than one term per row"
    for n, cons in c.constraints_of.items():
        if cons:
            usl, ysl, target, _ = c.constraint_index[n]
            k = usl.stop - usl.start
            if not 1 <= k <= 2 or ysl.stop - ysl.start != k or len(target) != k:
                return f"unit '{n}' has a constraint block of {k} inputs (the kernel takes 1 or 2)"
    if load_kernel() is None:
        return unavailable_reason()
    return None


def attach_kernel(alg):
    """Let the compiled kernel take ``alg``'s steps when it can; returns the reason when it cannot (else None)."""
    reason = kernel_reason(alg)
    if reason is None:
        alg.kernel = BlockStepper(alg)
    return reason


class BlockStepper:
    """The kernel's plan for one algorithm on one coupling (see the module docstring)."""

    def __init__(self, alg):

        self.K = K
        self.lib = K.load_kernel()
        self.alg = alg
        c = self.c = alg.c
        names = list(c.spec.order)
        self.names = names
        self.units = [c.units[n] for n in names]
        nu, ny = c.nu, c.ny
        keep = self._keep = []

        def arr(a, dtype):
            a = np.ascontiguousarray(a, dtype=dtype)
            keep.append(a)
            return a

        p = self.plan = K.KernelPlan()
        p.algorithm = {"jacobi": K.JACOBI, "gauss-seidel": K.GAUSS_SEIDEL, "implicit": K.IMPLICIT}[alg.name]
        p.nu, p.ny, p.rows = nu, ny, c.rows
        p.X = _ptr(c.X, c_double)
        src, fac = _single_terms(c.W)
        p.w_src = _ptr(arr(src, np.int64), c_long)
        p.w_fac = _ptr(arr(fac, float), c_double)
        p.bond = _ptr(arr(c.bond_mask, np.uint8), c_ubyte)
        terms = c.residual_terms
        if terms is None:
            zeros, zidx = np.zeros(nu), np.zeros(nu, dtype=np.int64)
            terms = (zeros, zeros, zidx, zeros, zidx)
        ru, c0, o0, c1, o1 = terms
        p.ru, p.c0, p.c1 = (_ptr(arr(v, float), c_double) for v in (ru, c0, c1))
        p.o0, p.o1 = (_ptr(arr(v, np.int64), c_long) for v in (o0, o1))
        p.coupled = _ptr(arr(c.coupled, np.int64), c_long)
        p.n_coupled = len(c.coupled)
        p.tol = alg.tol
        p.max_iter = getattr(alg, "max_iter", 0)
        self.work = arr(np.zeros(3 * nu + 1), float)
        p.work = _ptr(self.work, c_double)
        # the source-only inputs of every unit: their offsets in the source record after [sb (nu), rhs (nu)]
        self.src_only = []
        s0 = {}
        for n in names:
            s0[n] = len(self.src_only)
            self.src_only += [srcs for _, srcs in c.src_only_of[n]]
        self.rec_len = 2 * nu + len(self.src_only)
        units = (K.KernelUnit * len(names))()
        self._vr = []
        for j, (n, u) in enumerate(zip(names, self.units)):
            ku = units[j]
            lean = u._lean
            ku.comp = u._comp
            for field, fname in (("set_real", "fmi2SetReal"), ("get_real", "fmi2GetReal"), ("do_step", "fmi2DoStep"),
                                 ("get_state", "fmi2GetFMUstate"), ("set_state", "fmi2SetFMUstate")):
                setattr(ku, field, ctypes.cast(lean[fname], c_void_p).value)
            u.snapshot()                     # the unit's rollback state (overwritten in place from now on)
            ku.state = ctypes.addressof(u._snapshot)
            usl, ysl = c.u_slice[n], c.y_slice[n]
            for field, refs, sl in (("vr_u", c.set_io[n].vr, usl), ("vr_y", c.read_io[n].vr, ysl),
                                    ("vr_s", c.src_io[n].vr, None)):
                self._vr.append(refs)
                setattr(ku, field, ctypes.cast(refs, POINTER(ctypes.c_uint)))
            ku.n_u, ku.u0 = usl.stop - usl.start, usl.start
            ku.n_y, ku.y0 = ysl.stop - ysl.start, ysl.start
            ku.n_s, ku.s0 = c.src_io[n].n, s0[n]
            if c.constraints_of[n]:
                cusl, _, target, _ = c.constraint_index[n]
                ku.n_c = cusl.stop - cusl.start
                for i, v in enumerate(target):
                    ku.target[i] = v
        self.kunits = units
        p.units = units
        p.n_units = len(names)
        order = arr([names.index(n) for n in c.units], np.uint64)
        p.save_order = order.ctypes.data_as(POINTER(c_size_t))
        self.constrained = [(j, n) for j, n in enumerate(names) if c.constraints_of[n]]
        self._jinv = None
        self._rec1 = np.zeros(self.rec_len)
        self.steps = 0               # steps the kernel took
        self.handbacks = 0           # steps (or rests of steps) taken by the Python path

    # ------------------------------------------------------------ sources
    def _record(self, t, out) -> float:
        """Write the source record of a step starting at t into ``out``; returns until when it holds."""
        c, nu = self.c, self.c.nu
        _, sb, rhs = c._sources(t)
        out[:nu] = sb
        out[nu:2 * nu] = rhs
        for i, srcs in enumerate(self.src_only):
            out[2 * nu + i] = sum(src(t) for src in srcs)
        cache = c._sou
        return cache[1] if cache is not None else t

    def _records(self, ts):
        """(records, stride in doubles) of the steps starting at ``ts`` (stride 0: one record for all)."""
        n = len(ts)
        until = self._record(ts[0], self._rec1)
        if n == 1 or ts[-1] < until:
            return self._rec1, 0
        recs = np.empty((n, self.rec_len))
        i = 0
        while i < n:
            until = self._record(ts[i], recs[i])
            j = max(i + 1, int(np.searchsorted(ts, until, side="left")))
            recs[i + 1:j] = recs[i]
            i = j
        return recs, self.rec_len

    # --------------------------------------------------------------- steps
    def _ready(self, h) -> bool:
        """Hand the kernel what the Python path has probed for steps of h; False when something is missing."""
        alg = self.alg
        if alg.name == "implicit":
            J = alg._jac_inv.get(h)
            if J is None:
                return False
            if self._jinv is None or self._jinv[0] is not J:
                a = np.ascontiguousarray(J, dtype=float)
                self._jinv = (J, a)
                self.plan.jinv = _ptr(a, c_double)
            return True
        for j, n in self.constrained:
            S = alg._sens_inv.get((n, h))
            if S is None:
                return False
            ku = self.kunits[j]
            flat = np.asarray(S[0], dtype=float).ravel()
            for i, v in enumerate(flat):
                ku.sinv[i] = v
        return True

    def run(self, ts, h):
        """Take the steps starting at ``ts`` (a list or array of floats, all of size h).

        Returns ``(done, error)``: the steps completed (their rows are written and the algorithm
        points at the last), and None or the :class:`FmuCallError` that stopped step ``done``.
        """
        alg, c, p = self.alg, self.c, self.plan
        ts = np.asarray(ts, dtype=float)
        n = len(ts)
        i = 0
        while i < n:
            if not self._ready(h):
                alg._python_step(float(ts[i]), h)
                self.handbacks += 1
                i += 1
                continue
            recs, stride = self._records(ts[i:])
            calls0 = [ku.calls for ku in self.kunits]
            p.corrections = p.rollbacks = 0
            done = self.lib.kp_run(ctypes.byref(p), alg._row, n - i, _ptr(ts[i:], c_double) if i else
                                   _ptr(ts, c_double), h, _ptr(recs, c_double), stride)
            for ku, u, c0 in zip(self.kunits, self.units, calls0):
                u.calls += ku.calls - c0
            alg.stats["corrections"] += p.corrections
            alg.stats["rollbacks"] += p.rollbacks
            self.steps += done
            if done:
                self._moved(done, float(ts[i + done - 1]) + h)
            i += done
            if p.code == self.K.DONE:
                continue
            t = float(ts[i])
            if p.code == self.K.FMU_ERROR:
                u = self.units[p.fail_unit]
                u.time = t
                st = p.fail_status
                return i, FmuCallError(u.name, self.K.CALLS[p.fail_call], t,
                                       _STATUS[st] if 0 <= st < len(_STATUS) else str(st), u.messages)
            if p.code == self.K.HANDBACK:
                alg._python_step(t, h, start=max(0, p.fail_unit))
                self.handbacks += 1
                i += 1
                continue
            raise RuntimeError(f"internal error: the block-stepping kernel refused its plan (code {p.code})")
        return n, None

    def _moved(self, done, t1):
        """The algorithm's view after ``done`` kernel steps: the current row, U, Y and the units' time."""
        alg, c = self.alg, self.c
        r = (alg._row + done) % c.rows
        alg._row, alg.U, alg.Y = r, c.Uv[r], c.Yv[r]
        c.Z = alg.Y
        for u in self.units:
            u.time = t1
