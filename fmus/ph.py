r"""Linear port-Hamiltonian (pH) building block shared by every part of the suite.

A linear pH system with optional output constraints (a pH descriptor system in
Lagrange-multiplier form) is

.. math::

    \dot x = (J - R) Q x + G \lambda + B u, \qquad
    y = B^T Q x, \qquad 0 = G^T Q x, \qquad H(x) = \tfrac12 x^T Q x

with :math:`J = -J^T`, :math:`R = R^T \succeq 0`, :math:`Q = Q^T \succ 0`.
Along solutions :math:`\dot H = -e^T R e + y^T u` with :math:`e = Q x`; the
multipliers :math:`\lambda` do no work because :math:`G^T e = 0`.

This module holds the structure (:class:`PHSystem`, validated on construction),
the energy functions and the time steppers:

* :class:`MidpointStepper` -- implicit midpoint (one-stage Gauss-Legendre) with
  the input held over the step and energy bookkeeping that closes to rounding;
* :class:`ExactStepper` -- the exact zero-order-hold step (matrix exponential),
  used by the monolithic reference for small systems.

Nothing here knows about FMI; the FMUs, the controller design, the monolithic
reference and the tests all import it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = [
    "StructureError",
    "DimensionError",
    "PHSystem",
    "StepResult",
    "MidpointStepper",
    "ExactStepper",
    "structure_report",
]

#: Relative tolerance used when validating J = -J^T, R = R^T >= 0, Q = Q^T > 0.
STRUCTURE_TOL = 1e-10
#: Above this size, dense factorisations are replaced by sparse ones.
SPARSE_THRESHOLD = 120


class StructureError(ValueError):
    """A matrix violates the port-Hamiltonian structure (skew J, R >= 0, Q > 0)."""


class DimensionError(ValueError):
    """A matrix has the wrong shape for the system it is part of."""


def _as_matrix(M, name: str, sparse: bool):
    """Normalise ``M`` to a float 2-D dense array or a CSR matrix.

    Raises
    ------
    DimensionError
        If ``M`` is not two-dimensional or contains non-finite entries.
    """
    if sp.issparse(M):
        M = sp.csr_matrix(M, dtype=float)
        if not np.all(np.isfinite(M.data)):
            raise DimensionError(f"pH matrix {name} has non-finite entries")
        return M if sparse else M.toarray()
    A = np.array(M, dtype=float)
    if A.ndim == 1:
        A = A.reshape(-1, 1)
    if A.ndim != 2:
        raise DimensionError(f"pH matrix {name} must be 2-D; got {A.ndim} dimensions")
    if not np.all(np.isfinite(A)):
        raise DimensionError(f"pH matrix {name} has non-finite entries")
    return sp.csr_matrix(A) if sparse else A


def _dense(M) -> np.ndarray:
    return M.toarray() if sp.issparse(M) else np.asarray(M)


def _absmax(M) -> float:
    if sp.issparse(M):
        return float(abs(M).max()) if M.nnz else 0.0
    return float(np.max(np.abs(M))) if M.size else 0.0


def _is_diagonal(M) -> bool:
    if sp.issparse(M):
        coo = M.tocoo()
        return bool(np.all(coo.row == coo.col))
    return bool(np.count_nonzero(M - np.diag(np.diag(M))) == 0)


def _extreme_eig(M, which: str) -> float:
    """Smallest (``which='min'``) eigenvalue of a symmetric matrix.

    Diagonal matrices are read off, dense ones use ``eigvalsh``, large sparse
    ones use ``eigsh`` with shift-invert-free Lanczos.
    """
    if _is_diagonal(M):
        d = M.diagonal() if sp.issparse(M) else np.diag(M)
        return float(d.min())
    n = M.shape[0]
    if not sp.issparse(M) or n <= 3000:
        return float(np.linalg.eigvalsh(_dense(M))[0])
    return float(spla.eigsh(M, k=1, which="SA", return_eigenvectors=False)[0])


def structure_report(J, R, Q) -> dict:
    """Measure how well ``(J, R, Q)`` satisfies the pH structure.

    Returns
    -------
    dict
        ``skew_error`` = max|J + J^T| / max(1, max|J|), ``R_symmetry_error``,
        ``Q_symmetry_error`` (relative), ``R_min_eig`` and ``Q_min_eig``.
    """
    scaleJ = max(1.0, _absmax(J))
    scaleR = max(1.0, _absmax(R))
    scaleQ = max(1.0, _absmax(Q))
    Rs = (R + R.T) * 0.5
    Qs = (Q + Q.T) * 0.5
    return {
        "skew_error": _absmax(J + J.T) / scaleJ,
        "R_symmetry_error": _absmax(R - R.T) / scaleR,
        "Q_symmetry_error": _absmax(Q - Q.T) / scaleQ,
        "R_min_eig": _extreme_eig(Rs, "min"),
        "Q_min_eig": _extreme_eig(Qs, "min"),
        "R_scale": scaleR,
        "Q_scale": scaleQ,
    }


@dataclass(frozen=True, eq=False)
class PHSystem:
    r"""Validated linear port-Hamiltonian system (J, R, Q, B) with optional constraints G.

    .. math::

        \dot x = (J - R) Q x + G \lambda + B u,\quad y = B^T Q x,\quad 0 = G^T Q x

    Parameters
    ----------
    J : (n, n) array_like or sparse
        Interconnection matrix, ``J = -J^T``.
    R : (n, n) array_like or sparse
        Dissipation matrix, ``R = R^T >= 0``.
    Q : (n, n) array_like or sparse
        Energy (Hessian of H) matrix, ``Q = Q^T > 0``.
    B : (n, m) array_like or sparse
        Input matrix; the collocated output is ``y = B^T Q x``.
    G : (n, k) array_like or sparse, optional
        Constraint matrix (output constraints ``G^T Q x = 0``, multipliers ``lam``).
    input_names, state_names, constraint_names : sequence of str, optional
        Labels used in reports and error messages.
    sparse : bool, optional
        Store the matrices as CSR (default: ``n > SPARSE_THRESHOLD``).
    tol : float
        Relative tolerance for the structural checks.

    Raises
    ------
    DimensionError
        On shape mismatch or non-finite entries.
    StructureError
        If J is not skew, R not symmetric positive semidefinite or Q not
        symmetric positive definite (the message names the offending number).
    """

    J: object
    R: object
    Q: object
    B: object
    G: Optional[object] = None
    input_names: tuple = ()
    state_names: tuple = ()
    constraint_names: tuple = ()
    sparse: Optional[bool] = None
    tol: float = STRUCTURE_TOL
    report: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        J0 = self.J
        n_guess = J0.shape[0] if hasattr(J0, "shape") and len(J0.shape) == 2 else len(np.atleast_2d(J0))
        sparse = self.sparse if self.sparse is not None else n_guess > SPARSE_THRESHOLD
        J = _as_matrix(self.J, "J", sparse)
        n = J.shape[0]
        R = _as_matrix(self.R, "R", sparse)
        Q = _as_matrix(self.Q, "Q", sparse)
        B = _as_matrix(self.B, "B", sparse)
        G = None if self.G is None else _as_matrix(self.G, "G", sparse)
        problems = []
        for name, M in (("J", J), ("R", R), ("Q", Q)):
            if M.shape != (n, n):
                problems.append(f"pH matrix {name} must be {n} x {n} (square, like J); got {M.shape[0]} x {M.shape[1]}")
        if B.shape[0] != n:
            problems.append(f"pH matrix B has the wrong number of rows; expected {n} instead of {B.shape[0]}")
        if G is not None and G.shape[0] != n:
            problems.append(f"pH matrix G has the wrong number of rows; expected {n} instead of {G.shape[0]}")
        if problems:
            raise DimensionError("; ".join(problems))
        if self.input_names and len(self.input_names) != B.shape[1]:
            raise DimensionError(f"input_names has {len(self.input_names)} entries; B has {B.shape[1]} columns")
        rep = structure_report(J, R, Q)
        tol = self.tol
        if rep["skew_error"] > tol:
            problems.append(f"J is not skew-symmetric: max|J + J^T| / max(1, max|J|) = {rep['skew_error']:.3e} > {tol:.1e}")
        if rep["R_symmetry_error"] > tol:
            problems.append(f"R is not symmetric: max|R - R^T| / max(1, max|R|) = {rep['R_symmetry_error']:.3e} > {tol:.1e}")
        if rep["R_min_eig"] < -tol * rep["R_scale"]:
            problems.append(f"R is not positive semidefinite: smallest eigenvalue {rep['R_min_eig']:.6e} < 0")
        if rep["Q_symmetry_error"] > tol:
            problems.append(f"Q is not symmetric: max|Q - Q^T| / max(1, max|Q|) = {rep['Q_symmetry_error']:.3e} > {tol:.1e}")
        if rep["Q_min_eig"] <= 0:
            problems.append(f"Q is not positive definite: smallest eigenvalue {rep['Q_min_eig']:.6e} <= 0")
        if problems:
            raise StructureError("; ".join(problems))
        set_ = object.__setattr__
        set_(self, "J", J)
        set_(self, "R", R)
        set_(self, "Q", Q)
        set_(self, "B", B)
        set_(self, "G", G)
        set_(self, "sparse", sparse)
        set_(self, "report", rep)
        set_(self, "input_names", tuple(self.input_names))
        set_(self, "state_names", tuple(self.state_names))
        set_(self, "constraint_names", tuple(self.constraint_names))

    # ----------------------------------------------------------------- sizes
    @property
    def nstates(self) -> int:
        """Number of states n."""
        return self.J.shape[0]

    @property
    def ninputs(self) -> int:
        """Number of inputs m (columns of B)."""
        return self.B.shape[1]

    noutputs = ninputs

    @property
    def nconstraints(self) -> int:
        """Number of constraints k (columns of G, 0 without constraints)."""
        return 0 if self.G is None else self.G.shape[1]

    # ----------------------------------------------------------- derived maps
    @property
    def A(self):
        """System matrix A = (J - R) Q."""
        return (self.J - self.R) @ self.Q

    @property
    def C(self):
        """Output matrix C = B^T Q."""
        return self.B.T @ self.Q

    def dense(self) -> "PHSystem":
        """The same system with dense matrices."""
        if not self.sparse:
            return self
        return PHSystem(_dense(self.J), _dense(self.R), _dense(self.Q), _dense(self.B),
                        None if self.G is None else _dense(self.G), self.input_names,
                        self.state_names, self.constraint_names, sparse=False, tol=self.tol)

    # ---------------------------------------------------------------- energy
    def energy(self, x) -> float:
        r"""Stored energy :math:`H(x) = \tfrac12 x^T Q x`."""
        x = np.asarray(x, dtype=float)
        return 0.5 * float(x @ (self.Q @ x))

    def effort(self, x) -> np.ndarray:
        """Co-energy variables e = Q x."""
        return np.asarray(self.Q @ np.asarray(x, dtype=float)).ravel()

    def output(self, x) -> np.ndarray:
        """Collocated output y = B^T Q x."""
        return np.asarray(self.B.T @ self.effort(x)).ravel()

    def constraint_residual(self, x) -> np.ndarray:
        """Constraint outputs G^T Q x (zero on the constraint manifold)."""
        if self.G is None:
            return np.zeros(0)
        return np.asarray(self.G.T @ self.effort(x)).ravel()

    def supplied_power(self, x, u) -> float:
        """Port power y^T u (power into the system through its inputs)."""
        return float(self.output(x) @ np.asarray(u, dtype=float))

    def dissipated_power(self, x) -> float:
        """Dissipation e^T R e >= 0."""
        e = self.effort(x)
        return float(e @ (self.R @ e))

    def multipliers(self, x, u) -> np.ndarray:
        r"""Multipliers that keep :math:`G^T Q x` constant along the flow.

        .. math:: \lambda = -(G^T Q G)^{-1} G^T Q \big((J - R) Q x + B u\big)
        """
        if self.G is None:
            return np.zeros(0)
        x = np.asarray(x, dtype=float)
        GtQ = _dense(self.G.T @ self.Q)
        rhs = GtQ @ np.asarray(self.A @ x + self.B @ np.asarray(u, dtype=float)).ravel()
        return -np.linalg.solve(GtQ @ _dense(self.G), rhs)

    def check_input(self, u) -> np.ndarray:
        """Return ``u`` as a float vector of length m or raise ``DimensionError``."""
        u = np.asarray(u, dtype=float).ravel()
        if u.shape != (self.ninputs,):
            raise DimensionError(f"input u must have {self.ninputs} entries; got {u.size}")
        if not np.all(np.isfinite(u)):
            bad = [self.input_names[i] if self.input_names else f"u[{i}]" for i in np.flatnonzero(~np.isfinite(u))]
            raise ValueError(f"input {', '.join(bad)} is not finite")
        return u


@dataclass
class StepResult:
    r"""Result of one step from x0 to x1 over h with held input u.

    Attributes
    ----------
    x : ndarray
        State at the end of the step.
    y_mid : ndarray
        Midpoint output :math:`y_m = B^T Q x_m = (y_0 + y_1)/2`.
    lam : ndarray
        Step multipliers (constant over the step), empty without constraints.
    E_in : float
        Supplied energy :math:`h\, y_m^T u`.
    E_diss : float
        Dissipated energy :math:`h\, e_m^T R e_m`.
    E_constraint : float
        Work of the multipliers :math:`h\, (G^T e_m)^T \lambda` (zero for consistent x0).
    E_ext : float
        With input gains g (:meth:`MidpointStepper.step`), the energy the gain error supplies,
        :math:`h\, y_m^T ((g - 1) \circ u)`, so that
        :math:`H_1 - H_0 = E_{in} + E_{ext} - E_{diss}` (zero without gains).
    """

    x: np.ndarray
    y_mid: np.ndarray
    lam: np.ndarray
    E_in: float
    E_diss: float
    E_constraint: float
    E_ext: float = 0.0


class MidpointStepper:
    r"""Implicit midpoint stepper with energy bookkeeping for a :class:`PHSystem`.

    One step over h with held input u solves

    .. math::

        x_1 = x_0 + h\big[(J - R) Q x_m + G\lambda + B u\big],\quad x_m = \tfrac12(x_0 + x_1),
        \quad G^T Q x_1 = 0,

    which satisfies the discrete energy identity, exact up to rounding,

    .. math:: H(x_1) - H(x_0) = h\, y_m^T u - h\, e_m^T R e_m + h\,(G^T e_m)^T \lambda.

    The matrix :math:`I - \tfrac h2 A` (bordered by G with constraints) is
    factorised once per step size and cached: dense LU for small systems, sparse
    LU (SuperLU, COLAMD ordering) above ``SPARSE_THRESHOLD`` states, so a step
    of the banded beam costs O(n). (Solving for x_m and setting x_1 = 2 x_m - x_0
    saves the product with A but doubles the rounding in the energy identity;
    a LAPACK banded solve was slower than SuperLU here: both measured, both dropped.)

    One step of iterative refinement (residual of the linear system, one more
    solve with the cached factors) removes the systematic part of the rounding:
    on the beam with random held inputs the identity then closes to about 1e-14
    relative over 10^4 steps instead of about 1e-12 (benchmarks/accuracy_report.py).

    Parameters
    ----------
    system : PHSystem
    cache_size : int
        How many step sizes to keep factorisations for.
    refine : int or None
        Refinement steps per step; default 1 for dense systems, 0 for sparse ones
        (where it would double the cost of a step).
    """

    def __init__(self, system: PHSystem, cache_size: int = 8, refine: int | None = None):
        self.system = system
        self.refine = int(refine) if refine is not None else (0 if system.sparse else 1)
        self._cache: dict = {}
        self._cache_size = int(cache_size)
        s = system
        self._A = sp.csr_matrix(s.A) if s.sparse else s.A
        self._B = s.B
        self._Bt = s.B.T.tocsr() if s.sparse else np.ascontiguousarray(s.B.T)
        self._qdiag = (s.Q.diagonal() if s.sparse else np.diag(s.Q)).copy() if _is_diagonal(s.Q) else None
        self._Q = s.Q
        self._R = s.R
        self._R_zero = _absmax(s.R) == 0.0
        self._G = s.G
        self._GtQ = None if s.G is None else (s.G.T @ s.Q)

    # fast read-outs used by the FMUs ---------------------------------------
    def effort(self, x) -> np.ndarray:
        """e = Q x."""
        return self._qdiag * x if self._qdiag is not None else np.asarray(self._Q @ x).ravel()

    def energy(self, x) -> float:
        """H(x) = 1/2 x^T Q x."""
        return 0.5 * float(x @ self.effort(x))

    def output(self, x) -> np.ndarray:
        """y = B^T Q x."""
        return np.asarray(self._Bt @ self.effort(x)).ravel()

    def _factor(self, h: float):
        fac = self._cache.get(h)
        if fac is not None:
            return fac
        s = self.system
        n, k = s.nstates, s.nconstraints
        if s.sparse:
            M = sp.identity(n, format="csc") - (0.5 * h) * self._A
            if k:
                M = sp.bmat([[M, -h * s.G], [self._GtQ, None]], format="csc")
            M = sp.csc_matrix(M)
            fac = _refined(spla.splu(M).solve, M, self.refine)
        else:
            M = np.eye(n) - (0.5 * h) * self._A
            if k:
                M = np.block([[M, -h * s.G], [self._GtQ, np.zeros((k, k))]])
            lu = sla.lu_factor(M)
            fac = _refined(lambda rhs, lu=lu: sla.lu_solve(lu, rhs, check_finite=False), M, self.refine)
        if len(self._cache) >= self._cache_size:
            self._cache.pop(next(iter(self._cache)))
        self._cache[h] = fac
        return fac

    def step(self, x0, u, h: float, gain=None) -> StepResult:
        r"""Advance ``x0`` by one implicit-midpoint step of size ``h`` with input ``u`` held.

        Parameters
        ----------
        x0 : (n,) ndarray
        u : (m,) ndarray
            The input at the ports (what the port power :math:`y^T u` is booked with).
        h : float, > 0
        gain : (m,) ndarray, optional
            Input gains: the system is driven by :math:`B (g \circ u)` (an actuator that applies
            g times the commanded input while the collocated sensor is unchanged). The port
            supply stays :math:`E_{in} = h\, y_m^T u`; the difference
            :math:`E_{ext} = h\, y_m^T ((g - 1) \circ u)` is booked separately (the unit is not
            passive from its ports when g differs from 1).

        Returns
        -------
        StepResult
        """
        if not (h > 0.0 and np.isfinite(h)):
            raise ValueError(f"step size h must be a finite number > 0; got {h!r}")
        s = self.system
        n, k = s.nstates, s.nconstraints
        x0 = np.asarray(x0, dtype=float)
        u = np.asarray(u, dtype=float)
        ua = u if gain is None else np.asarray(gain, dtype=float) * u     # the input applied to the dynamics
        solve = self._factor(float(h))
        rhs = x0 + (0.5 * h) * np.asarray(self._A @ x0).ravel() + h * np.asarray(self._B @ ua).ravel()
        if k:
            rhs = np.concatenate([rhs, np.zeros(k)])
        sol = solve(rhs)
        x1 = sol[:n]
        lam = sol[n:] if k else np.zeros(0)
        xm = 0.5 * (x0 + x1)
        em = self.effort(xm)
        y_mid = np.asarray(self._Bt @ em).ravel()
        E_in = h * float(y_mid @ u)
        E_diss = 0.0 if self._R_zero else h * float(em @ (self._R @ em))
        E_c = h * float((self._G.T @ em) @ lam) if k else 0.0
        E_ext = 0.0 if gain is None else h * float(y_mid @ (ua - u))
        return StepResult(x1, y_mid, lam, E_in, E_diss, E_c, E_ext)


def _refined(solve, M, refine: int):
    """``solve`` followed by ``refine`` steps of iterative refinement with the same factors."""
    if not refine:
        return solve

    def refined_solve(rhs):
        sol = solve(rhs)
        for _ in range(refine):
            sol = sol + solve(rhs - M @ sol)
        return sol

    return refined_solve


class ExactStepper:
    r"""Exact step of :math:`\dot x = A x + B u` with u held (zero-order hold).

    Uses the augmented-matrix exponential
    :math:`\exp\!\big(h\,[[A, B],[0, 0]]\big) = [[\Phi, \Gamma],[0, I]]`,
    so :math:`x_1 = \Phi x_0 + \Gamma u`. Only for systems without constraints
    (eliminate them first) and of moderate size (dense).
    """

    def __init__(self, system: PHSystem):
        if system.nconstraints:
            raise ValueError("ExactStepper needs an unconstrained system; eliminate the constraints first")
        self.system = system.dense()
        self._cache: dict = {}

    def matrices(self, h: float):
        """Return (Phi, Gamma) for step size h."""
        if h not in self._cache:
            s = self.system
            n, m = s.nstates, s.ninputs
            M = np.zeros((n + m, n + m))
            M[:n, :n] = s.A
            M[:n, n:] = s.B
            E = sla.expm(h * M)
            self._cache[h] = (E[:n, :n], E[:n, n:])
        return self._cache[h]

    def step(self, x0, u, h: float) -> np.ndarray:
        """State after one exact step of size h with u held."""
        Phi, Gamma = self.matrices(float(h))
        return Phi @ np.asarray(x0, dtype=float) + Gamma @ np.asarray(u, dtype=float)
