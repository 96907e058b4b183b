r"""Plant assembly: beam + object + clamp, multiplier elimination, level-set restriction.

Three levels of the same plant, each a :class:`~fmus.ph.PHSystem` with the
three torques as inputs:

1. **constrained** (``fom``, 4N + 4 states): power-conserving interconnection at b,

   .. math:: J = \begin{bmatrix} J_d & B_b B_o^T \\ -B_o B_b^T & J_o \end{bmatrix},

   (beam input (v(b), w(b)) = object velocities, object input = -(F(b), T(b))),
   and the clamp ``v(a) = w(a) = 0`` kept as the constraint ``G^T Q x = 0`` with
   multipliers ``lam = (F(a), T(a))`` (reaction force and torque).
2. **eliminated** (4N + 2 states): with U an orthonormal basis of ker G^T,
   ``z = U^T x``, ``Jbar = U^T J U``, ``Rbar = U^T R U``, ``Bbar = U^T B``,
   ``Qs = (U^T Q^{-1} U)^{-1}``; back to physical states by ``x = Q^{-1} U Qs z``.
3. **restricted** (4N states): the eliminated model has two conserved
   quantities (object position minus beam tip kinematics) that no input
   reaches; with C spanning the common left kernel of [Jbar, Rbar, Bbar] and W an
   orthonormal basis of ker C^T the restriction to the zero level set is
   ``(W^T Jbar W, W^T Rbar W, W^T Qs W, W^T Bbar)``, ``z = W zeta``.

Physical read-outs (angular position at b, tip velocity, reaction force and
torque) are available on every level through :meth:`Plant.output_rows` and
:meth:`Plant.reactions`.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from .beam.model import BeamModel, beam_model
from .object.model import object_model
from .parameters import PlantParameters
from .ph import PHSystem, _dense

__all__ = ["Plant", "StructuredModel", "assemble_plant", "PHYSICAL_OUTPUTS"]

#: Physical quantities reported by the plant and the reference.
PHYSICAL_OUTPUTS = ("theta_b", "q_b", "v_b", "w_b", "beam_tip_rotation", "beam_tip_displacement")


def _orth_complement(G: np.ndarray) -> np.ndarray:
    """Orthonormal basis of ker G^T (columns), via a full QR of G."""
    n, k = G.shape
    Qf, Rf = np.linalg.qr(G, mode="complete")
    rank = int(np.sum(np.abs(np.diag(Rf[:k, :k])) > 1e-12 * max(1.0, np.abs(Rf).max())))
    return Qf[:, rank:]


@dataclass(frozen=True, eq=False)
class Plant:
    """The clamped beam carrying the object, on all three levels.

    Use :func:`assemble_plant` to build it.

    Attributes
    ----------
    params : PlantParameters
    beam : BeamModel
    fom : PHSystem
        Constrained model, 4N + 4 states, G = clamp, inputs tau_1..tau_m.
    """

    params: PlantParameters
    beam: BeamModel
    fom: PHSystem

    # ---------------------------------------------------------------- indices
    @property
    def n_beam(self) -> int:
        return 4 * self.params.N

    def object_index(self, name: str) -> int:
        """Index of object state ``q_1, q_2, p_1, p_2`` in the full state."""
        return self.n_beam + ("q_1", "q_2", "p_1", "p_2").index(name)

    # ------------------------------------------------------------- elimination
    @cached_property
    def U(self) -> np.ndarray:
        """Orthonormal basis of ker G^T (n x (n - k))."""
        return _orth_complement(_dense(self.fom.G))

    @cached_property
    def eliminated(self) -> PHSystem:
        """Canonical ODE after eliminating the clamp multipliers (4N + 2 states)."""
        s, U = self.fom, self.U
        J, R, Q, B = (_dense(M) for M in (s.J, s.R, s.Q, s.B))
        Qinv = np.linalg.inv(Q) if not _is_diag(Q) else np.diag(1.0 / np.diag(Q))
        Qs = np.linalg.inv(U.T @ Qinv @ U)
        Qs = 0.5 * (Qs + Qs.T)
        Jb = U.T @ J @ U
        Jb = 0.5 * (Jb - Jb.T)
        Rb = U.T @ R @ U
        Rb = 0.5 * (Rb + Rb.T)
        return PHSystem(Jb, Rb, Qs, U.T @ B, input_names=s.input_names, sparse=False)

    @cached_property
    def X_eliminated(self) -> np.ndarray:
        """Map z -> physical state x = Q^{-1} U Qs z (n x (n - k))."""
        Q = _dense(self.fom.Q)
        return np.linalg.solve(Q, self.U @ self.eliminated.Q)

    @cached_property
    def conserved(self) -> np.ndarray:
        """Basis C of the common left kernel of [Jbar, Rbar, Bbar] (columns, orthonormal)."""
        e = self.eliminated
        M = np.hstack([e.J, e.R, e.B])
        Uu, svals, _ = np.linalg.svd(M, full_matrices=False)
        tol = max(M.shape) * np.finfo(float).eps * max(1.0, svals[0]) * 10
        rank = int(np.sum(svals > tol))
        return Uu[:, rank:]

    @cached_property
    def W(self) -> np.ndarray:
        """Orthonormal basis of ker C^T ((n - k) x (n - k - c))."""
        C = self.conserved
        if C.shape[1] == 0:
            return np.eye(self.eliminated.nstates)
        return _orth_complement(C)

    @cached_property
    def restricted(self) -> PHSystem:
        """Model on the zero level set of the conserved quantities (4N states); the design model."""
        e, W = self.eliminated, self.W
        Jr = W.T @ e.J @ W
        Rr = W.T @ e.R @ W
        Qr = W.T @ e.Q @ W
        return PHSystem(0.5 * (Jr - Jr.T), 0.5 * (Rr + Rr.T), 0.5 * (Qr + Qr.T), W.T @ e.B,
                        input_names=e.input_names, sparse=False)

    @cached_property
    def X_restricted(self) -> np.ndarray:
        """Map zeta -> physical state x (n x 4N)."""
        return self.X_eliminated @ self.W

    @cached_property
    def eliminated_sparse(self) -> dict:
        """Sparse form of :attr:`eliminated` when the clamp columns are unit vectors: J, R, B, Qd, index."""
        self.structured              # checks that the clamp columns are unit vectors and Q is diagonal
        n = self.fom.nstates
        idx = np.array([i for i in range(n) if i not in self._clamped])
        J, R, Q, B = (sp.csr_matrix(M) for M in (self.fom.J, self.fom.R, self.fom.Q, self.fom.B))
        return {"J": J[idx][:, idx].tocsr(), "R": R[idx][:, idx].tocsr(), "B": B[idx].tocsr(),
                "Qd": Q.diagonal()[idx], "index": idx}

    @cached_property
    def _clamped(self) -> tuple:
        Gc = sp.csc_matrix(self.fom.G)
        return tuple(int(Gc[:, j].indices[0]) for j in range(Gc.shape[1]))

    @cached_property
    def structured(self) -> StructuredModel:
        """The design model in sparse physical coordinates (:class:`StructuredModel`); O(N) to build."""
        return _structured_model(self)

    def level(self, name: str) -> PHSystem:
        """System on level ``'constrained'``, ``'eliminated'`` or ``'restricted'``."""
        try:
            return {"constrained": self.fom, "eliminated": self.eliminated, "restricted": self.restricted}[name]
        except KeyError:
            raise ValueError(f"level must be 'constrained', 'eliminated' or 'restricted'; got {name!r}") from None

    def to_physical(self, level: str):
        """Matrix mapping the state of ``level`` to the physical (constrained) state."""
        if level == "constrained":
            return np.eye(self.fom.nstates)
        return {"eliminated": self.X_eliminated, "restricted": self.X_restricted}[level]

    def from_physical(self, x, level: str, check: bool = True, tol: float = 1e-9) -> np.ndarray:
        """Coordinates of a physical state on ``level``.

        Raises
        ------
        ValueError
            If ``check`` and x violates the clamp (for 'eliminated') or lies off
            the zero level set of the conserved quantities (for 'restricted').
        """
        x = np.asarray(x, dtype=float)
        if level == "constrained":
            return x
        scale = max(1.0, float(np.abs(x).max()))
        if check:
            viol = np.abs(self.fom.constraint_residual(x)).max()
            if viol > tol * scale * max(1.0, np.abs(_dense(self.fom.Q)).max()):
                raise ValueError(f"state violates the clamp: |v(a)|, |w(a)| up to {viol:.3e}")
        z = self.U.T @ x
        if level == "eliminated":
            return z
        if check:
            c = np.abs(self.conserved.T @ z).max() if self.conserved.size else 0.0
            if c > tol * scale:
                raise ValueError(f"state is off the zero level set of the conserved quantities (|C^T z| = {c:.3e}); "
                                 "use the 'eliminated' level for it")
        return self.W.T @ z

    # --------------------------------------------------------------- read-outs
    @cached_property
    def _physical_rows(self) -> dict:
        n = self.fom.nstates
        Q = _dense(self.fom.Q)
        rows = {}
        e = np.zeros(n)
        e[self.object_index("q_2")] = 1.0
        rows["theta_b"] = e.copy()
        e[:] = 0.0
        e[self.object_index("q_1")] = 1.0
        rows["q_b"] = e.copy()
        rows["v_b"] = Q[self.object_index("p_1")] * 1.0
        rows["w_b"] = Q[self.object_index("p_2")] * 1.0
        rows["beam_tip_rotation"] = np.concatenate([self.beam.tip_rotation_row(), np.zeros(4)])
        rows["beam_tip_displacement"] = np.concatenate([self.beam.tip_displacement_row(), np.zeros(4)])
        return rows

    def output_rows(self, level: str = "constrained", names=PHYSICAL_OUTPUTS) -> np.ndarray:
        """Rows mapping the state of ``level`` to the named physical quantities."""
        P = np.vstack([self._physical_rows[n] for n in names])
        return P @ self.to_physical(level)

    def reactions(self, x, u) -> np.ndarray:
        """Clamp reaction force and torque (F(a), T(a)) at physical state x with input u."""
        return self.fom.multipliers(x, u)

    def initial_state(self, tip_displacement: float = 0.0, tip_rotation: float = 0.0) -> np.ndarray:
        """Physical state at rest with the beam in its static cantilever shape.

        The object is placed at the beam tip (q1 = tip displacement, q2 = tip
        rotation), so the state is on the clamp manifold and on the zero level set.
        """
        xb = self.beam.deflected_state(tip_displacement, tip_rotation)
        return np.concatenate([xb, [tip_displacement, tip_rotation, 0.0, 0.0]])


@dataclass(frozen=True, eq=False)
class StructuredModel:
    r"""The design model in physical coordinates: sparse J, R, B and Q = diag + rank 2.

    Same system as :attr:`Plant.restricted` (same spectrum and transfer function), in the
    coordinates :math:`\zeta` = the physical states without the two clamped momenta
    (``x2_1``, ``x4_1``) and without the object positions ``q_1, q_2``, which on the zero level
    set of the conserved quantities equal the beam tip displacement and rotation,
    :math:`q_1 = d^T \zeta`, :math:`q_2 = r^T \zeta`. With the left inverse L (selection) and
    :math:`W_s = L^T + e_{q_1} d^T + e_{q_2} r^T`:

    .. math:: J_s = L \bar J L^T,\ R_s = L \bar R L^T,\ B_s = L \bar B,\
              Q_s = W_s^T \bar Q W_s = D + U S U^T,\ U = [d, r],\ S = \mathrm{diag}(k_1, k_2),

    exact because the range of :math:`\bar J, \bar R, \bar B` lies in the range of :math:`W_s`
    (the conserved quantities are Casimirs). Everything is O(N) to store and apply, and
    :meth:`solve` factorises :math:`A - \sigma I` with a sparse LU and a rank-2 correction.

    Attributes
    ----------
    J, R, B : scipy.sparse.csr_matrix
    Qd : (n,) ndarray
        Diagonal part D of Q.
    U : (n, 2) ndarray
    S : (2, 2) ndarray
    keep : (n,) ndarray of int
        Physical state index of each coordinate.
    theta_row : (n,) ndarray
        :math:`\theta_b = r^T \zeta`.
    """

    J: object
    R: object
    B: object
    Qd: np.ndarray
    U: np.ndarray
    S: np.ndarray
    keep: np.ndarray
    theta_row: np.ndarray
    n_physical: int
    q_index: tuple

    @property
    def nstates(self) -> int:
        return self.J.shape[0]

    @property
    def ninputs(self) -> int:
        return self.B.shape[1]

    def Q_apply(self, X):
        """Q X for a vector or a block of columns."""
        X = np.asarray(X)
        D = self.Qd if X.ndim == 1 else self.Qd[:, None]
        return D * X + self.U @ (self.S @ (self.U.T @ X))

    def A_apply(self, X):
        """A X = (J - R) Q X."""
        return (self.J - self.R) @ self.Q_apply(X)

    def AT_apply(self, X):
        """A^T X = Q (J - R)^T X."""
        return self.Q_apply((self.J - self.R).T @ np.asarray(X))

    def Q_dense(self) -> np.ndarray:
        return np.diag(self.Qd) + self.U @ self.S @ self.U.T

    def dense(self):
        """The same system as a dense :class:`~fmus.ph.PHSystem`."""
        return PHSystem(self.J.toarray(), self.R.toarray(), self.Q_dense(), self.B.toarray(), sparse=False)

    def solver(self, sigma: complex = 0.0, transpose: bool = False):
        r"""Function solving :math:`(A - \sigma I) x = b` (or with :math:`A^T`) for vectors or blocks.

        :math:`A - \sigma I = M + P S U^T` with :math:`M = (J - R) D - \sigma I` sparse and
        :math:`P = (J - R) U`: sparse LU of M plus the Sherman-Morrison-Woodbury correction.
        """
        JR = (self.J - self.R).tocsc()
        n = self.nstates
        dtype = complex if np.iscomplexobj(sigma) and np.imag(sigma) != 0 else float
        M = (JR @ sp.diags(self.Qd) - sigma * sp.identity(n)).astype(dtype)
        P = np.asarray(JR @ self.U)                    # A = M + P S U^T (+ sigma I)
        if transpose:                                  # A^T - sigma I = M^T + U S P^T
            lu = splu_checked(M.T, "shifted design model")
            left, right = self.U, P
        else:
            lu = splu_checked(M, "shifted design model")
            left, right = P, self.U
        Minv_left = lu.solve(left.astype(dtype))
        cap = np.linalg.inv(self.S) + right.T @ Minv_left

        def solve(b):
            b = np.asarray(b)
            y = lu.solve(b.astype(np.result_type(dtype, b.dtype)))
            return y - Minv_left @ np.linalg.solve(cap, right.T @ y)
        return solve

    def to_physical(self, zeta) -> np.ndarray:
        """Physical state (4N + 4) of design coordinates zeta (vector or columns)."""
        zeta = np.asarray(zeta)
        shape = (self.n_physical,) + zeta.shape[1:]
        x = np.zeros(shape, dtype=zeta.dtype)
        x[self.keep] = zeta
        x[self.q_index[0]] = self.U[:, 0] @ zeta
        x[self.q_index[1]] = self.U[:, 1] @ zeta
        return x


def splu_checked(M, what: str = "matrix"):
    """Sparse LU whose solve is checked on a random right-hand side.

    SuperLU's default column ordering (COLAMD) returned a wrong factorisation (residual 3e4 at
    condition number 4) for the closed loop of the sparse plant with a dense controller block, and
    MMD_AT_PLUS_A filled the plant's step matrix 150-fold at N = 700; the orderings are tried and the
    sparsest factorisation that solves to 1e-10 is kept.

    Raises
    ------
    ValueError
        If no ordering gives an accurate solve.
    """
    import scipy.sparse.linalg as spla  # scipy.sparse: only for the sparse eigensolver on large meshes

    M = sp.csc_matrix(M)
    M.sum_duplicates()
    M.sort_indices()
    b = np.random.default_rng(12345).standard_normal(M.shape[0])
    scale = max(1.0, float(abs(M).max()))
    worst, best = np.inf, None
    for spec in ("COLAMD", "MMD_AT_PLUS_A", "NATURAL"):
        try:
            lu = spla.splu(M, permc_spec=spec)
        except RuntimeError:
            continue
        x = lu.solve(b.astype(M.dtype))
        res = float(np.abs(M @ x - b).max() / (scale * max(1.0, np.abs(x).max())))
        if res < 1e-10 and (best is None or lu.L.nnz + lu.U.nnz < best.L.nnz + best.U.nnz):
            best = lu
        worst = min(worst, res)
    if best is not None:
        return best
    raise ValueError(f"sparse LU of the {what} failed (best relative residual {worst:.2e})")


def _structured_model(plant: "Plant") -> StructuredModel:
    """Build :class:`StructuredModel`; checks the clamp columns and the two Casimirs it relies on."""
    fom = plant.fom
    n = fom.nstates
    J, R, Q, B, G = (sp.csr_matrix(M) for M in (fom.J, fom.R, fom.Q, fom.B, fom.G))
    Gc = G.tocsc()
    clamped = []
    for j in range(Gc.shape[1]):
        col = Gc[:, j]
        if col.nnz != 1:
            raise ValueError("the structured design model needs clamp columns that are multiples of unit vectors")
        clamped.append(int(col.indices[0]))
    qdiag = Q.diagonal()
    if abs(Q - sp.diags(qdiag)).max() > 0:
        raise ValueError("the structured design model needs a diagonal Q of the constrained plant")
    iq1, iq2 = plant.object_index("q_1"), plant.object_index("q_2")
    keep = np.array([i for i in range(n) if i not in clamped and i not in (iq1, iq2)])
    d_full = np.concatenate([plant.beam.tip_displacement_row(), np.zeros(4)])
    r_full = np.concatenate([plant.beam.tip_rotation_row(), np.zeros(4)])
    # the conserved quantities q1 - d x and q2 - r x must be Casimirs of the clamped plant
    elim = np.array([i for i in range(n) if i not in clamped])
    for name, ell in (("q_1 - tip displacement", d_full), ("q_2 - tip rotation", r_full)):
        c = -ell.copy()
        c[iq1 if name.startswith("q_1") else iq2] += 1.0
        ce = c[elim]
        res = max(np.abs(J[elim][:, elim].T @ ce).max(), np.abs(R[elim][:, elim] @ ce).max(),
                  np.abs(B[elim].T @ ce).max())
        if res > 1e-12 * max(1.0, np.abs(ce).max()) * max(1.0, abs(J).max()):
            raise ValueError(f"{name} is not a conserved quantity of the clamped plant (residual {res:.2e})")
    U = np.column_stack([d_full[keep], r_full[keep]])
    S = np.diag([qdiag[iq1], qdiag[iq2]])
    return StructuredModel(J[keep][:, keep].tocsr(), R[keep][:, keep].tocsr(), B[keep].tocsr(), qdiag[keep],
                           U, S, keep, r_full[keep].copy(), n, (iq1, iq2))


def _is_diag(M: np.ndarray) -> bool:
    return bool(np.count_nonzero(M - np.diag(np.diag(M))) == 0)


def assemble_plant(params: PlantParameters | None = None) -> Plant:
    """Interconnect beam and object at b and add the clamp at a as a constraint.

    Returns
    -------
    Plant
        ``plant.fom`` has 4N + 4 states, 2 constraints, m torque inputs.
    """
    p = params or PlantParameters()
    bm = beam_model(p)
    ob = object_model(p)
    bs = bm.system
    Bfull = sp.csr_matrix(bs.B)
    Bb = Bfull[:, 0:2]          # v_b, w_b columns
    Ba = Bfull[:, 2:4]          # F_a, T_a columns: the clamp
    Bd = Bfull[:, 4:]           # torques
    Bo = sp.csr_matrix(ob.B)
    coupling = Bb @ Bo.T        # beam <- object velocity
    J = sp.bmat([[bs.J, coupling], [-coupling.T, sp.csr_matrix(ob.J)]], format="csr")
    R = sp.block_diag([bs.R, sp.csr_matrix(ob.R)], format="csr")
    Q = sp.block_diag([bs.Q, sp.csr_matrix(ob.Q)], format="csr")
    B = sp.vstack([Bd, sp.csr_matrix((4, Bd.shape[1]))], format="csr")
    G = sp.vstack([Ba, sp.csr_matrix((4, 2))], format="csr")
    names = bs.input_names[4:]
    fom = PHSystem(J, R, Q, B, G, input_names=names, constraint_names=("F_a", "T_a"),
                   state_names=bs.state_names + ("q_1", "q_2", "p_1", "p_2"))
    return Plant(p, bm, fom)
