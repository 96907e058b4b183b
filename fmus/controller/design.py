r"""Passive reduced-order LQG control of a pH plant (paper section 3.2; docs/theory.md#passive-lqg-design).

Steps, each a function that takes a model and returns one (pyMOR style):

1. :func:`q_conjugated_lqg` -- for a pH model (J, R, Q, B) with
   ``A = (J - R) Q``, ``C = B^T Q`` and weights (Qt, Rt): the control Riccati
   equation :math:`A^T P_c + P_c A - P_c B R_t^{-1} B^T P_c + Q_t = 0`,
   :math:`P_f = Q^{-1} P_c Q^{-1}` (Theorem 1 with :math:`R_w = R_t`), the filter
   weight :math:`Q_v = -(A P_f + P_f A^T - P_f C^T R_t^{-1} C P_f)`, gains
   :math:`K = R_t^{-1} B^T P_c`, :math:`F = P_f Q B R_t^{-1}` (so :math:`K = F^T Q`)
   and the controller as a pH system

   .. math:: J_c = J,\ Q_c = Q,\ B_c = F,\ R_c = R + S + S^T,\ S = B R_t^{-1} B^T Q P_f,

   i.e. :math:`\dot z = (A - BK - FC) z + F y`, :math:`y_c = B_c^T Q_c z = K z`,
   plant input = reference - y_c.
2. :func:`lqg_balance` -- characteristic values :math:`\mu_i` (eigenvalues of
   :math:`P_c Q^{-1}`, descending) and the transform from the generalised
   symmetric eigenproblem :math:`P_c v = \mu Q v`, :math:`V^T Q V = I`; in the
   new coordinates Q = I and both Gramians equal diag(mu).
3. :func:`effort_constraint_reduction` -- Polyuga & van der Schaft: keep
   J11, R11, B1 and the Schur complement of Q (= truncation when Q = I).
4. :func:`passivity_certificate`, :func:`enforce_passivity`.
5. :func:`design_reduced_controller` -- the whole chain plus the closed-loop
   verification against the full-order plant (:func:`closed_loop`,
   :func:`step_response_metrics`, :func:`slowest_visible_mode`), the full-order
   checks (:func:`full_order_checks`) and the design's claims (``checks``: certified
   passive, stabilises the full plant, tail ratio <= ``TAIL_RATIO_FLOOR``).

Weights are physical (:func:`design_weights`): ``Qt = theta_weight c_theta^T c_theta +
energy_weight Q + state_weight I``, so the defaults mean the same continuous problem on
every mesh. A second reduction, pH-IRKA (:func:`phirka_reduction`, pyMOR), replaces
steps 2-3 with ``reduction='phirka'``. On large meshes (4N > ``DENSE_MAX_STATES``) the
design runs on :func:`modal_projection` of the sparse :attr:`fmus.plant.Plant.structured`
model and is verified on the sparse full plant.

numpy/scipy only, plus pyMOR for the 'phirka' route.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla

from ..ph import PHSystem

__all__ = [
    "DesignError",
    "LQGDesign",
    "q_conjugated_lqg",
    "riccati_residual",
    "lqg_balance",
    "effort_constraint_reduction",
    "passivity_certificate",
    "enforce_passivity",
    "closed_loop",
    "popov_grid",
    "ReducedDesign",
    "design_reduced_controller",
    "step_response_metrics",
    "DEFAULT_STATE_WEIGHT",
    "DEFAULT_INPUT_WEIGHT",
    "DEFAULT_ORDER",
    "DEFAULT_HORIZON",
    "DEFAULT_THETA_WEIGHT",
    "DEFAULT_ENERGY_WEIGHT",
    "DEFAULT_PASSIVITY",
    "DEFAULT_REDUCTION",
    "TAIL_RATIO_FLOOR",
    "HORIZON_RANGE",
    "PREVIOUS_DEFAULT",
    "design_weights",
    "full_order_checks",
    "phirka_reduction",
    "slowest_visible_mode",
    "pr_lqg",
    "SYNTHESES",
    "DEFAULT_SYNTHESIS",
    "DEFAULT_OBSERVER_SCALE",
]

import time

from ..metrics import comparison_metrics, response_metrics
from ..plant import splu_checked
from .baselines import STATIC_LAG_BANDWIDTH, static_feedback_realisation, tune_static_gain
from .defaults import (  # noqa: E402, F401
    DEFAULT_ENERGY_WEIGHT,  # noqa: E402, F401
    DEFAULT_HORIZON,
    DEFAULT_INPUT_WEIGHT,
    DEFAULT_OBSERVER_SCALE,
    DEFAULT_ORDER,
    DEFAULT_PASSIVITY,
    DEFAULT_REDUCTION,
    DEFAULT_SEED,
    DEFAULT_STATE_WEIGHT,
    DEFAULT_SYNTHESIS,
    DEFAULT_THETA_WEIGHT,
    HORIZON_RANGE,
    SYNTHESES,
    TAIL_RATIO_FLOOR,
)

#: The weights of the design before issue 10 (Qt = I in design coordinates, Rt = 1e-3 I, passivity 'check').
PREVIOUS_DEFAULT = {"theta_weight": 0.0, "energy_weight": 0.0, "state_weight": 1.0, "input_weight": 1e-3,
                    "passivity": "check"}


class DesignError(ValueError):
    """A design option is outside its allowed range, or a design step failed."""


def _weight_matrix(W, n: int, name: str, semidefinite: bool = False) -> np.ndarray:
    """Scalar (times I) or symmetric matrix weight; definite, or semidefinite and nonzero."""
    W = np.asarray(W, dtype=float)
    if W.ndim == 0:
        if not (np.isfinite(W) and W > 0):
            raise DesignError(f"{name} must be a finite number > 0; got {float(W)!r}")
        return float(W) * np.eye(n)
    if W.shape != (n, n):
        raise DesignError(f"{name} must be a scalar or an {n} x {n} matrix; got shape {W.shape}")
    if not np.all(np.isfinite(W)):
        raise DesignError(f"{name} has non-finite entries")
    W = 0.5 * (W + W.T)
    lmin = np.linalg.eigvalsh(W)[0]
    scale = max(1e-300, np.abs(W).max())
    if semidefinite:
        if lmin < -1e-12 * scale or not np.any(W):
            raise DesignError(f"{name} must be symmetric positive semidefinite and nonzero")
    elif lmin <= 0:
        raise DesignError(f"{name} must be symmetric positive definite")
    return W


def _nonnegative(value, name):
    v = float(value)
    if not (np.isfinite(v) and v >= 0):
        raise DesignError(f"{name} must be a finite number >= 0; got {value!r}")
    return v


def design_weights(plant, theta_weight=DEFAULT_THETA_WEIGHT, energy_weight=DEFAULT_ENERGY_WEIGHT,
                   state_weight=DEFAULT_STATE_WEIGHT) -> np.ndarray:
    r"""State weight of the design in the design (restricted) coordinates :math:`\zeta`.

    .. math:: Q_t = w_\theta\, c_\theta^T c_\theta + w_E\, Q + w_s I,

    so that :math:`\zeta^T Q_t \zeta = w_\theta \theta_b^2 + w_E\, 2H + w_s |\zeta|^2`.
    :math:`\theta_b = c_\theta \zeta` (angular position at b) and the energy
    :math:`H` are physical quantities that converge with the mesh, so the first two
    terms define the same continuous problem at every N; the last one depends on the
    coordinates (and therefore on N) and is kept only to reproduce earlier designs.

    Parameters
    ----------
    plant : fmus.plant.Plant
    theta_weight, energy_weight, state_weight : float
        Each finite and >= 0, not all zero.

    Returns
    -------
    (4N, 4N) ndarray, symmetric positive semidefinite
    """
    wt = _nonnegative(theta_weight, "theta weight")
    we = _nonnegative(energy_weight, "energy weight")
    ws = _nonnegative(state_weight, "state weight")
    if wt == we == ws == 0:
        raise DesignError("theta weight, energy weight and state weight are all 0: at least one must be > 0")
    fom = plant.restricted
    n = fom.nstates
    Qt = np.zeros((n, n))
    if wt:
        c = plant.output_rows("restricted", ("theta_b",))[0]
        Qt += wt * np.outer(c, c)
    if we:
        Qt += we * fom.dense().Q
    if ws:
        Qt += ws * np.eye(n)
    return 0.5 * (Qt + Qt.T)


def riccati_residual(A, B, Qt, Rt, P) -> float:
    r"""Relative residual of :math:`A^T P + P A - P B R_t^{-1} B^T P + Q_t = 0`.

    Normalised by :math:`\|A^T P\| + \|P A\| + \|P B R_t^{-1} B^T P\| + \|Q_t\|` (Frobenius).
    """
    PBRB = P @ B @ np.linalg.solve(Rt, B.T @ P)
    res = A.T @ P + P @ A - PBRB + Qt
    scale = 2 * np.linalg.norm(A.T @ P) + np.linalg.norm(PBRB) + np.linalg.norm(Qt)
    return float(np.linalg.norm(res) / scale)


def _care_hamiltonian(A, B, Qt, Rt):
    r"""Stabilising CARE solution from the ordered real Schur form of the Hamiltonian.

    :math:`H = [[A, -B R_t^{-1} B^T], [-Q_t, -A^T]]`; with the stable invariant
    subspace spanned by :math:`[U_{11}; U_{21}]`, :math:`P = U_{21} U_{11}^{-1}`.
    About 6x faster than scipy's QZ-based solver for 400 states.
    """
    n = A.shape[0]
    H = np.block([[A, -B @ np.linalg.solve(Rt, B.T)], [-Qt, -A.T]])
    _, Z, sdim = sla.schur(H, sort="lhp")
    if sdim != n:
        raise np.linalg.LinAlgError(f"Hamiltonian has {sdim} stable eigenvalues, expected {n}")
    U11, U21 = Z[:n, :n], Z[n:, :n]
    return np.linalg.solve(U11.T, U21.T).T


def _solve_care(A, B, Qt, Rt, tol=1e-12, max_refine=3):
    """CARE (Hamiltonian Schur, scipy's solver as fallback), refined by Newton-Kleinman steps if poor."""
    P = None
    try:
        P = _care_hamiltonian(A, B, Qt, Rt)
        if not np.all(np.isfinite(P)) or riccati_residual(A, B, Qt, Rt, 0.5 * (P + P.T)) > 1e-9:
            P = None
    except (np.linalg.LinAlgError, ValueError):
        P = None
    if P is None:
        try:
            P = sla.solve_continuous_are(A, B, Qt, Rt)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise DesignError(f"control Riccati equation has no stabilising solution: {exc}") from exc
    P = 0.5 * (P + P.T)
    res = riccati_residual(A, B, Qt, Rt, P)
    refined = 0
    while res > tol and refined < max_refine:
        K = np.linalg.solve(Rt, B.T @ P)
        Acl = A - B @ K
        Pn = sla.solve_continuous_lyapunov(Acl.T, -(Qt + K.T @ Rt @ K))
        Pn = 0.5 * (Pn + Pn.T)
        rn = riccati_residual(A, B, Qt, Rt, Pn)
        refined += 1
        if rn >= res:
            break
        P, res = Pn, rn
    return P, res, refined


@dataclass(frozen=True, eq=False)
class LQGDesign:
    """Result of :func:`q_conjugated_lqg`.

    Attributes
    ----------
    plant : PHSystem
    Qt, Rt : ndarray
        State and input weights (Rt is also the measurement-noise covariance Rw).
    Pc, Pf, Qv : ndarray
        Control and filter Gramians (``Pc = Q Pf Q``) and the implied process-noise covariance.
    K, F : ndarray
        State-feedback and filter gains (``K = F^T Q``).
    controller : PHSystem
        ``(Jc, Rc, Qc, Bc)``; input: plant output y, output y_c = K z.
    riccati_residual : float
    riccati_refinements : int
    Qv_min_eig : float
    """

    plant: PHSystem
    Qt: np.ndarray
    Rt: np.ndarray
    Pc: np.ndarray
    Pf: np.ndarray
    Qv: np.ndarray
    K: np.ndarray
    F: np.ndarray
    controller: PHSystem
    riccati_residual: float
    riccati_refinements: int
    Qv_min_eig: float
    Rc_raw: np.ndarray = field(repr=False, default=None)


def q_conjugated_lqg(plant: PHSystem, state_weight=DEFAULT_STATE_WEIGHT,
                     input_weight=DEFAULT_INPUT_WEIGHT, allow_indefinite_Rc: bool = True) -> LQGDesign:
    r"""Q-conjugated LQG design (paper Theorem 1) for a pH plant.

    Parameters
    ----------
    plant : PHSystem
        Unconstrained pH model; dense.
    state_weight : float or (n, n) array
        Qt (a scalar means ``Qt = state_weight * I``).
    input_weight : float or (m, m) array
        Rt = Rw (a scalar means ``Rt = input_weight * I``).
    allow_indefinite_Rc : bool
        The controller's Rc may have small negative eigenvalues (a non-passive
        LQG controller); it is then represented with J, R split off so that its
        dynamics are exact, and :func:`passivity_certificate` reports it.

    Returns
    -------
    LQGDesign
    """
    if plant.nconstraints:
        raise DesignError("the LQG design needs an unconstrained plant: eliminate the clamp first")
    s = plant.dense()
    n, m = s.nstates, s.ninputs
    Qt = _weight_matrix(state_weight, n, "state weight", semidefinite=True)
    Rt = _weight_matrix(input_weight, m, "input weight")
    A, B, Q, J, R = s.A, s.B, s.Q, s.J, s.R
    Pc, res, refined = _solve_care(A, B, Qt, Rt)
    Qinv = np.linalg.inv(Q)
    Pf = Qinv @ Pc @ Qinv
    Pf = 0.5 * (Pf + Pf.T)
    C = B.T @ Q
    Qv = -(A @ Pf + Pf @ A.T - Pf @ C.T @ np.linalg.solve(Rt, C @ Pf))
    Qv = 0.5 * (Qv + Qv.T)
    K = np.linalg.solve(Rt, B.T @ Pc)
    F = Pf @ Q @ B @ np.linalg.inv(Rt)
    S = B @ np.linalg.solve(Rt, B.T) @ Q @ Pf
    Rc = R + S + S.T
    Rc = 0.5 * (Rc + Rc.T)
    ctrl = _controller_system(J, Rc, Q, F, m)
    return LQGDesign(s, Qt, Rt, Pc, Pf, Qv, K, F, ctrl, res, refined,
                     float(np.linalg.eigvalsh(Qv)[0]), Rc)


class _RawController:
    """Controller data with a possibly indefinite Rc (not a valid PHSystem)."""

    def __init__(self, J, R, Q, B):
        self.J, self.R, self.Q, self.B = J, R, Q, B
        self.G = None
        self.nconstraints = 0
        self.sparse = False

    nstates = property(lambda self: self.J.shape[0])
    ninputs = property(lambda self: self.B.shape[1])
    A = property(lambda self: (self.J - self.R) @ self.Q)
    C = property(lambda self: self.B.T @ self.Q)

    def dense(self):
        return self


def _controller_system(J, Rc, Q, F, m):
    names = tuple(f"y_{i}" for i in range(1, m + 1))
    try:
        return PHSystem(J, Rc, Q, F, input_names=names, sparse=False, tol=1e-13)
    except ValueError:
        return _RawController(J, Rc, Q, F)




def pr_lqg(plant: PHSystem, state_weight, input_weight, observer_scale: float = DEFAULT_OBSERVER_SCALE) -> LQGDesign:
    r"""Positive-real LQG controller for a passive (pH) plant: passive by construction.

    In the spirit of Lozano-Leal and Joshi (dissipative LQG-type controllers): with
    :math:`C = B^T Q` and a storage scale :math:`\alpha > 0`, solve the control Riccati
    equation with the collocated output added to the state weight,

    .. math:: A^T P + P A - P B R_t^{-1} B^T P + Q_t + \alpha^{-2} C^T R_t^{-1} C = 0,

    and take :math:`K = R_t^{-1} B^T P`, the output-injection filter :math:`F = \alpha^{-1} B R_t^{-1}`
    (its error dynamics :math:`A - FC = (J - R - \alpha^{-1} B R_t^{-1} B^T) Q` are those of the
    plant with added damping, stable for every pH plant), and :math:`A_k = A - BK - FC`. With the
    storage :math:`X = \alpha P`, :math:`X F = K^T` and

    .. math:: -(A_k^T X + X A_k) = \alpha Q_t + W R_t^{-1} W^T \succeq 0,\quad
              W = \sqrt\alpha\, P B + C^T / \sqrt\alpha,

    so the KYP inequality holds exactly: the controller is passive with storage
    :math:`\tfrac12 z^T X z`, as the pH system :math:`Q_c = X`, :math:`B_c = F`,
    :math:`J_c - R_c = A_k X^{-1}`, :math:`R_c = X^{-1} (\alpha Q_t + W R_t^{-1} W^T) X^{-1} / 2`.
    No projection is involved. ``Pf``, ``Qv`` of the result are set to ``F``-related quantities
    for reporting only (``Pf = X^{-1}``; ``Qv`` the empty matrix).
    """
    if plant.nconstraints:
        raise DesignError("the LQG design needs an unconstrained plant: eliminate the clamp first")
    a = float(observer_scale)
    if not (np.isfinite(a) and a > 0):
        raise DesignError(f"observer scale must be a finite number > 0; got {observer_scale!r}")
    s = plant.dense()
    n, m = s.nstates, s.ninputs
    Qt = _weight_matrix(state_weight, n, "state weight", semidefinite=True)
    Rt = _weight_matrix(input_weight, m, "input weight")
    A, B, Q = s.A, s.B, s.Q
    C = B.T @ Q
    Rinv = np.linalg.inv(Rt)
    Qaug = Qt + C.T @ Rinv @ C / a ** 2
    Qaug = 0.5 * (Qaug + Qaug.T)
    P, res, refined = _solve_care(A, B, Qaug, Rt)
    K = Rinv @ B.T @ P
    F = B @ Rinv / a
    X = a * P
    W = np.sqrt(a) * P @ B + C.T / np.sqrt(a)
    M = a * Qt + W @ Rinv @ W.T                       # = -(Ak^T X + X Ak), PSD by construction
    Xinv = np.linalg.inv(X)
    Xinv = 0.5 * (Xinv + Xinv.T)
    Rc = 0.5 * Xinv @ (0.5 * (M + M.T)) @ Xinv
    Rc = 0.5 * (Rc + Rc.T)
    Ak = A - B @ K - F @ C
    Jc = Ak @ Xinv + Rc
    Jc = 0.5 * (Jc - Jc.T)
    ctrl = _controller_system(Jc, Rc, 0.5 * (X + X.T), F, m)
    return LQGDesign(s, Qaug, Rt, P, Xinv, np.zeros((0, 0)), K, F, ctrl, res, refined, float("nan"), Rc)


def lqg_balance(plant: PHSystem, Pc: np.ndarray):
    r"""Q-conjugated LQG balanced realization.

    Solves :math:`P_c v = \mu Q v` with :math:`V^T Q V = I` (mu descending).
    With :math:`x = V x_b`: :math:`Q_b = V^T Q V = I`,
    :math:`J_b = V^T Q J Q V`, :math:`R_b = V^T Q R Q V`, :math:`B_b = V^T Q B`,
    and both Gramians become diag(mu): :math:`V^T P_c V = (V^T Q) P_f (V^T Q)^T`.

    Returns
    -------
    mu : (n,) ndarray
    V : (n, n) ndarray
        Columns are the balanced basis (x = V x_b); ``T = V^{-1} = V^T Q``.
    balanced : PHSystem
    """
    s = plant.dense()
    mu, V = sla.eigh(Pc, s.Q)
    order = np.argsort(mu)[::-1]
    mu, V = mu[order], V[:, order]
    T = V.T @ s.Q
    Jb = T @ s.J @ T.T
    Rb = T @ s.R @ T.T
    Qb = V.T @ s.Q @ V
    bal = PHSystem(0.5 * (Jb - Jb.T), 0.5 * (Rb + Rb.T), 0.5 * (Qb + Qb.T), T @ s.B,
                   input_names=s.input_names, sparse=False, tol=1e-9)
    return mu, V, bal


def effort_constraint_reduction(system: PHSystem, r: int) -> PHSystem:
    r"""Effort-constraint reduction to order r (Polyuga and van der Schaft 2012).

    Setting the efforts of the truncated states to zero gives

    .. math:: J_r = J_{11},\ R_r = R_{11},\ B_r = B_1,\ Q_r = Q_{11} - Q_{12} Q_{22}^{-1} Q_{21},

    which keeps the pH structure (and equals truncation when Q = I).
    """
    n = system.nstates
    if not (1 <= r < n):
        raise DesignError(f"order must be an integer with 1 <= order < {n} (the design-state dimension); got {r}")
    s = system.dense()
    J, R, Q, B = s.J, s.R, s.Q, s.B
    Q11, Q12, Q22 = Q[:r, :r], Q[:r, r:], Q[r:, r:]
    Qr = Q11 - Q12 @ np.linalg.solve(Q22, Q12.T)
    return PHSystem(J[:r, :r], R[:r, :r], 0.5 * (Qr + Qr.T), B[:r], input_names=s.input_names,
                    sparse=False, tol=1e-9)


def closed_loop(plant: PHSystem, controller) -> PHSystem:
    r"""Negative-feedback, power-conserving interconnection of plant and controller.

    Plant input u = r - y_c, controller input = y. The result is pH with

    .. math:: J_{cl} = \begin{bmatrix} J & -B B_c^T \\ B_c B^T & J_c \end{bmatrix},\
              R_{cl} = \mathrm{diag}(R, R_c),\ Q_{cl} = \mathrm{diag}(Q, Q_c),\
              B_{cl} = \begin{bmatrix} B \\ 0 \end{bmatrix}

    (when R_c is indefinite the returned object is not a validated PHSystem but
    has the same fields). Constraints G of the plant are kept (padded with zeros).
    """
    p = plant.dense()
    c = controller
    nc, m = c.nstates, p.ninputs
    J = np.block([[p.J, -p.B @ c.B.T], [c.B @ p.B.T, c.J]])
    R = sla.block_diag(p.R, c.R)
    Q = sla.block_diag(p.Q, c.Q)
    B = np.vstack([p.B, np.zeros((nc, m))])
    G = None if p.G is None else np.vstack([p.G, np.zeros((nc, p.G.shape[1]))])
    try:
        return PHSystem(J, R, Q, B, G, input_names=p.input_names, sparse=False, tol=1e-12)
    except ValueError:
        return _RawController(J, R, Q, B)


def popov_grid(*systems, n: int = 4000) -> np.ndarray:
    """Frequency grid [rad/s] resolving the resonances of the given systems.

    Log-spaced over four decades around the eigenvalue moduli, plus a dense
    cluster (+-5 damping widths) around every lightly damped pole.
    """
    lam = np.concatenate([np.linalg.eigvals(s.A) for s in systems])
    mags = np.abs(lam[np.abs(lam) > 0])
    lo = max(1e-4, mags.min() / 100 if mags.size else 1e-3)
    hi = max(10.0, mags.max() * 100 if mags.size else 10.0)
    grid = [np.logspace(np.log10(lo), np.log10(hi), n)]
    for l in lam:
        w0, d = abs(l.imag), abs(l.real)
        if w0 > 0:
            width = max(d, 1e-9 * w0)
            grid.append(w0 + width * np.linspace(-5, 5, 41))
    g = np.concatenate(grid)
    return np.unique(g[g > 0])


def transfer_function(system, w: np.ndarray) -> np.ndarray:
    r"""Frequency response :math:`G(j w) = C (j w I - A)^{-1} B`, shape (len(w), p, m)."""
    A, B, C = system.A, system.B, system.C
    lam, X = np.linalg.eig(A)
    Xi_B = np.linalg.solve(X, B)
    CX = C @ X
    w = np.asarray(w, dtype=float)
    out = np.empty((len(w), C.shape[0], B.shape[1]), dtype=complex)
    chunk = max(1, 2_000_000 // max(1, len(lam)))
    for k0 in range(0, len(w), chunk):
        D = 1.0 / (1j * w[k0:k0 + chunk, None] - lam[None, :])          # (k, n)
        out[k0:k0 + chunk] = np.einsum("pn,kn,nm->kpm", CX, D, Xi_B, optimize=True)
    return out


def passivity_certificate(controller, plant: PHSystem | None = None, w: np.ndarray | None = None) -> dict:
    r"""Passivity certificate of a (controller) pH realisation.

    Returns
    -------
    dict
        ``Rc_min_eig`` (smallest eigenvalue of Rc; >= 0 certifies passivity with
        storage :math:`\tfrac12 z^T Q_c z`), ``popov_min`` (minimum over the grid of
        :math:`\lambda_{\min}(G(jw) + G(jw)^H)`), ``popov_argmin`` [rad/s],
        ``passive`` (True only if Rc >= 0 up to rounding), ``grid_points``.
    """
    Rc = controller.R
    scale = max(1.0, np.abs(Rc).max())
    rmin = float(np.linalg.eigvalsh(0.5 * (Rc + Rc.T))[0])
    if w is None:
        w = popov_grid(controller, *( [plant] if plant is not None else []))
    Gw = transfer_function(controller, w)
    pm = np.linalg.eigvalsh(Gw + np.conj(np.swapaxes(Gw, 1, 2)))[:, 0]
    k = int(np.argmin(pm))
    return {
        "Rc_min_eig": rmin,
        "popov_min": float(pm[k]),
        "popov_argmin": float(w[k]),
        "passive": bool(rmin >= -1e-12 * scale),
        "grid_points": int(len(w)),
    }


def enforce_passivity(controller):
    """Replace Rc by its positive semidefinite part (eigenvalues clipped at 0); J, Q, B kept.

    Returns
    -------
    PHSystem
        A controller that is passive with storage Qc by construction.
    """
    Rc = 0.5 * (controller.R + controller.R.T)
    lam, V = np.linalg.eigh(Rc)
    Rp = (V * np.clip(lam, 0.0, None)) @ V.T
    Rp = 0.5 * (Rp + Rp.T)
    names = tuple(f"y_{i}" for i in range(1, controller.B.shape[1] + 1))
    return PHSystem(controller.J, Rp, controller.Q, controller.B, input_names=names, sparse=False, tol=1e-12)


def step_response_metrics(plant_ol: PHSystem, system_cl, out_row_ol: np.ndarray, out_row_cl: np.ndarray,
                          horizon: float = DEFAULT_HORIZON, dt: float = 0.05, u=None) -> dict:
    r"""Open- vs closed-loop response of a scalar output to held step inputs.

    Both systems start at rest; the responses are computed exactly (matrix
    exponential with the input held) on a grid of step dt. The figures of merit
    are those of :mod:`fmus.metrics` (one definition for design, runs and sweeps),
    with the final value of each loop taken as its static gain.

    Returns
    -------
    dict
        ``t``, ``open``, ``closed`` (arrays), ``open_final``, ``closed_final``,
        ``theta_b_tail_ratio``, ``theta_b_deviation_ratio`` (from
        :func:`fmus.metrics.comparison_metrics`), ``closed_response`` and
        ``open_response`` (:func:`fmus.metrics.response_metrics`: peak, peak time,
        2 % and 5 % settling times).

    Raises
    ------
    DesignError
        If a response is not finite (e.g. an unstable loop over a long horizon).
    """
    m = plant_ol.ninputs
    u = np.ones(m) if u is None else np.asarray(u, dtype=float)
    steps = int(round(horizon / dt))
    if steps < 20:
        raise DesignError(f"horizon must be >= {20 * dt:g} s (at least 20 samples of {dt:g} s); got {horizon:g}")
    t = np.arange(steps + 1) * dt

    def simulate(sys, row):
        Phi, Gam = _zoh(sys, dt)
        x = np.zeros(sys.A.shape[0])
        ys = np.empty(steps + 1)
        ys[0] = row @ x
        gu = Gam @ u
        for k in range(steps):
            x = Phi @ x + gu
            ys[k + 1] = row @ x
        xinf = -np.linalg.solve(sys.A, sys.B @ u)
        return ys, float(row @ xinf)

    yo, yo_inf = simulate(plant_ol, out_row_ol)
    yc, yc_inf = simulate(system_cl, out_row_cl)
    if not (np.all(np.isfinite(yo)) and np.all(np.isfinite(yc)) and np.isfinite(yo_inf) and np.isfinite(yc_inf)):
        raise DesignError("the step response of the closed loop is not finite (unstable or singular loop)")
    try:
        comp = comparison_metrics(t, yo, yc, yo_inf, yc_inf)
    except ValueError as exc:
        raise DesignError(f"theta_b figures of merit: {exc} (the torques do not move theta_b on this plant)") from exc
    return {"t": t, "open": yo, "closed": yc, "theta_b_tail_ratio": comp["tail_ratio"],
            "theta_b_deviation_ratio": comp["deviation_ratio"], "open_final": yo_inf, "closed_final": yc_inf,
            "closed_response": response_metrics(t, yc, yc_inf), "open_response": response_metrics(t, yo, yo_inf)}


def _zoh(sys, h):
    A, B = sys.A, sys.B
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = sla.expm(h * M)
    return E[:n, :n], E[:n, n:]


def slowest_visible_mode(system, row: np.ndarray, u=None, share: float = 1e-2) -> dict:
    r"""Slowest closed-loop mode that the step response of ``row @ x`` actually shows.

    With :math:`A = X \Lambda X^{-1}` the step response is
    :math:`y(t) = y_\infty + \sum_i a_i e^{\lambda_i t}`, :math:`a_i = (c x_i)(X^{-1} B u)_i / \lambda_i`.
    A mode is *visible* (controlled in the sense of the objective) when
    :math:`|a_i| \ge \text{share} \cdot \max_j |a_j|`; the result is the visible mode with
    the largest real part. Untouched, unobservable grid modes (which dominate the
    closed-loop max real part on fine meshes) are left out.

    Returns
    -------
    dict
        ``real_part``, ``frequency`` [rad/s], ``time_constant`` [s] (= -1/real part),
        ``amplitude_share`` (|a_i| / max |a_j|), ``visible_modes`` (count).
    """
    A, B = system.A, system.B
    u = np.ones(B.shape[1]) if u is None else np.asarray(u, dtype=float)
    lam, X = np.linalg.eig(A)
    b = np.linalg.solve(X, B @ u)
    a = (row @ X) * b / lam
    amp = np.abs(a)
    vis = amp >= share * amp.max()
    k = np.flatnonzero(vis)[np.argmax(lam.real[vis])]
    re = float(lam[k].real)
    return {"real_part": re, "frequency": float(abs(lam[k].imag)),
            "time_constant": float(-1.0 / re) if re < 0 else float("inf"),
            "amplitude_share": float(amp[k] / amp.max()), "visible_modes": int(vis.sum())}


#: Above this many design states the scipy (QZ) comparison of the filter solution is skipped (cost).
FILTER_REFERENCE_MAX_STATES = 200


def full_order_checks(full: LQGDesign, reference: bool | None = None) -> dict:
    r"""Properties of the full-order Q-conjugated LQG design (issue 10, item 3).

    * ``Qv_min_eig``: smallest eigenvalue of the implied process-noise covariance.
      Theorem 1's uniqueness argument needs :math:`Q_v \succeq 0`.
    * ``observer_max_real_part``, ``observer_unstable``: spectrum of the observer
      error dynamics :math:`A - F C`.
    * ``Pf_is_stabilising``: :math:`A - F C` is Hurwitz, i.e. :math:`P_f = Q^{-1} P_c Q^{-1}`
      is the stabilising solution of the filter Riccati equation
      :math:`A P + P A^T - P C^T R_t^{-1} C P + Q_v = 0`.
    * ``Pf_reference_rel_diff``: :math:`\|P_f - P_f^{\rm scipy}\|_F / \|P_f^{\rm scipy}\|_F`, with
      the stabilising solution from :func:`scipy.linalg.solve_continuous_are` of the same
      equation (an independent computation; None when skipped above
      ``FILTER_REFERENCE_MAX_STATES`` states or when scipy finds no stabilising solution).
    * ``controller_max_real_part``, ``controller_Rc_min_eig``, ``controller_passive``:
      the full-order controller :math:`\dot z = (A - BK - FC) z + F y`.
    * ``closed_loop_max_real_part``: full-order controller on the design plant.
    * ``regulator_max_real_part``: :math:`A - B K`.
    """
    s = full.plant
    A, B, C = s.A, s.B, s.C
    n = s.nstates
    lam_obs = np.linalg.eigvals(A - full.F @ C)
    ctrl = full.controller
    lam_c = np.linalg.eigvals(ctrl.A)
    cl = closed_loop(s, ctrl)
    lam_cl = np.linalg.eigvals(cl.A)
    Rc = full.Rc_raw
    rc_min = float(np.linalg.eigvalsh(Rc)[0])
    out = {
        "Qv_min_eig": float(full.Qv_min_eig),
        "observer_max_real_part": float(lam_obs.real.max()),
        "observer_unstable": int(np.sum(lam_obs.real >= 0)),
        "Pf_is_stabilising": bool(lam_obs.real.max() < 0),
        "regulator_max_real_part": float(np.linalg.eigvals(A - B @ full.K).real.max()),
        "controller_max_real_part": float(lam_c.real.max()),
        "controller_unstable": int(np.sum(lam_c.real >= 0)),
        "controller_Rc_min_eig": rc_min,
        "controller_passive": bool(rc_min >= -1e-12 * max(1.0, np.abs(Rc).max())),
        "closed_loop_max_real_part": float(lam_cl.real.max()),
        "Pf_reference_rel_diff": None,
        "Pf_reference": "skipped",
    }
    if reference is None:
        reference = n <= FILTER_REFERENCE_MAX_STATES
    if reference:
        try:
            Pref = sla.solve_continuous_are(A.T, C.T, full.Qv, full.Rt)
            out["Pf_reference_rel_diff"] = float(np.linalg.norm(full.Pf - Pref) / np.linalg.norm(Pref))
            out["Pf_reference"] = "scipy.linalg.solve_continuous_are"
        except (np.linalg.LinAlgError, ValueError) as exc:
            out["Pf_reference"] = f"scipy found no stabilising solution: {exc}"
    return out


#: pH-IRKA starting shifts are drawn log-uniformly from this range [rad/s] (the physical modes of the
#: default plant lie near 1.1 and 1.4 rad/s).
PHIRKA_SHIFT_RANGE = (0.05, 5.0)


def phirka_reduction(plant: PHSystem, r: int, seed: int = DEFAULT_SEED, tol: float = 1e-4, maxit: int = 100):
    r"""pH-preserving IRKA (pyMOR's ``PHIRKAReductor``) of the design plant.

    The initial interpolation data (real shifts drawn log-uniformly from
    ``PHIRKA_SHIFT_RANGE``, tangential directions) come from ``numpy.random.default_rng(seed)``,
    so a seed gives one deterministic result, the same on every mesh. ``plant`` is a
    :class:`~fmus.ph.PHSystem` or, on large meshes, the sparse eliminated model
    (:attr:`fmus.plant.Plant.eliminated_sparse`), whose two conserved quantities the Krylov
    spaces never reach. The projection is orthonormal in the ``Q`` inner
    product (``projection='QTEorth'``): with :math:`V^T Q V = I` and :math:`W = Q V`
    the reduced model is pH with :math:`J_r = W^T J W`, :math:`R_r = W^T R W`,
    :math:`Q_r = I`, :math:`B_r = W^T B`, and :math:`x \approx V x_r`.

    Returns
    -------
    reduced : PHSystem
    V : (n, r) ndarray
    info : dict
        ``iterations``, ``converged`` (final convergence criterion < tol), ``seed``.
    """
    try:
        from pymor.core.logger import set_log_levels  # pyMOR (about 1 s to import): only for the pH-IRKA reduction
        from pymor.models.iosys import PHLTIModel
        from pymor.reductors.ph.ph_irka import PHIRKAReductor
    except ImportError as exc:  # pragma: no cover
        raise DesignError("the 'phirka' reduction needs pyMOR: pip install pymor") from exc
    set_log_levels({"pymor": "ERROR"})
    if isinstance(plant, dict):                      # sparse eliminated model (large meshes)
        import scipy.sparse as sps  # scipy.sparse: only for the sparse path on large meshes
        J, R, B, Qm = plant["J"], plant["R"], plant["B"], sps.diags(plant["Qd"]).tocsr()
        n, m = B.shape
        names = ()
    else:
        s = plant.dense()
        J, R, B, Qm = s.J, s.R, s.B, s.Q
        n, m = s.nstates, s.ninputs
        names = s.input_names
    if not (1 <= r < n):
        raise DesignError(f"order must be an integer with 1 <= order < {n} (the design-state dimension); got {r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise DesignError(f"seed must be an integer >= 0; got {seed!r}")
    rng = np.random.default_rng(int(seed))
    lo, hi = PHIRKA_SHIFT_RANGE                       # the same starting shifts on every mesh
    sigma = np.exp(rng.uniform(np.log(lo), np.log(hi), size=r))
    b = rng.standard_normal((r, m))
    c = rng.standard_normal((r, m))
    fom = PHLTIModel.from_matrices(J, R, B, Q=Qm)
    red = PHIRKAReductor(fom)
    rom = red.reduce({"sigma": sigma, "b": b, "c": c}, tol=tol, maxit=maxit, projection="QTEorth")
    Jr, Rr, Gr = (np.asarray(M) for M in rom.to_matrices()[:3])
    V = red.V.to_numpy()
    V = V if V.shape[0] == n else V.T
    Rr = 0.5 * (Rr + Rr.T)
    lr, Ur = np.linalg.eigh(Rr)
    Rr = (Ur * np.clip(lr, 0.0, None)) @ Ur.T            # rounding only: W^T R W >= 0 exactly
    reduced = PHSystem(0.5 * (Jr - Jr.T), 0.5 * (Rr + Rr.T), np.eye(r), Gr, input_names=names,
                       sparse=False, tol=1e-9)
    info = {"iterations": len(red.conv_crit), "converged": bool(red.conv_crit[-1] < tol), "seed": int(seed)}
    return reduced, V, info


#: Above this many design states the ECM route works on a pH modal projection of the plant.
DENSE_MAX_STATES = 400
#: Number of plant eigenvalues (nearest 0) whose invariant subspace the modal projection keeps.
MODAL_EIGENVALUES = 120


def modal_projection(model, k: int = MODAL_EIGENVALUES):
    r"""pH-preserving Galerkin projection of a structured plant onto its k eigenvalues nearest 0.

    The eigenvectors of :math:`A` for the k eigenvalues of smallest modulus (ARPACK,
    shift-invert at 0 through ``model.solver``) span, in real form, a subspace with a
    basis V orthonormal in the energy product (:math:`V^T Q V = I`); with :math:`W = Q V`

    .. math:: J_k = W^T J W,\ R_k = W^T R W,\ Q_k = I,\ B_k = W^T B

    is again port-Hamiltonian (pyMOR's ``ph_preserving`` projection) and keeps the slow,
    physical modes exactly up to the coupling through R, which is what the Q-conjugated
    LQG balancing ranks first (the leading characteristic values agree to 1e-5 with the
    full-order ones at N = 100 for k = 100; see docs/design_report.md).

    Returns
    -------
    projected : PHSystem
    V : (n, k') ndarray
        ``x ~ V x_k``.
    """
    import scipy.sparse.linalg as spla  # scipy.sparse: only for the sparse path on large meshes

    n = model.nstates
    k = int(min(k, n - 2))
    solve = model.solver(0.0)
    op = spla.LinearOperator((n, n), matvec=solve, dtype=float)
    _, vecs = spla.eigs(op, k=k, which="LM", ncv=min(n, 2 * k + 1), tol=1e-10,
                        v0=np.ones(n) / np.sqrt(n))
    V = np.hstack([vecs.real, vecs.imag])
    G = V.T @ model.Q_apply(V)
    lam, E = np.linalg.eigh(0.5 * (G + G.T))
    keep = lam > 1e-12 * lam.max()
    V = V @ (E[:, keep] / np.sqrt(lam[keep]))
    W = model.Q_apply(V)
    J = W.T @ (model.J @ W)
    R = W.T @ (model.R @ W)
    lr, Ur = np.linalg.eigh(0.5 * (R + R.T))
    R = (Ur * np.clip(lr, 0.0, None)) @ Ur.T
    B = np.asarray(model.B.T @ W).T
    proj = PHSystem(0.5 * (J - J.T), 0.5 * (R + R.T), np.eye(V.shape[1]), B, sparse=False, tol=1e-9)
    return proj, V


class _StructuredClosedLoop:
    """Closed loop of a structured plant with a small dense controller: solves and eigenvalues near 0."""

    def __init__(self, model, ctrl):
        self.m, self.c = model, ctrl
        self.n = model.nstates + ctrl.nstates

    def apply(self, x):
        m, c = self.m, self.c
        n = m.nstates
        xp, z = x[:n], x[n:]
        Cp = m.B.T @ m.Q_apply(xp)
        return np.concatenate([m.A_apply(xp) - m.B @ (c.C @ z), c.B @ Cp + c.A @ z])

    def solver(self, sigma=0.0):
        r"""(A_cl - sigma I)^{-1} by the Schur complement on the controller block."""
        m, c = self.m, self.c
        n = m.nstates
        sp_solve = m.solver(sigma)
        Bd = m.B.toarray()
        X = sp_solve(Bd)                                   # (A - s I)^{-1} B
        CX = Bd.T @ m.Q_apply(X)                           # C_p (A - s I)^{-1} B
        Ac = c.A - sigma * np.eye(c.nstates)
        S = Ac + c.B @ CX @ c.C                            # Schur complement
        def solve(b):
            bp, bz = b[:n], b[n:]
            y = sp_solve(bp)
            z = np.linalg.solve(S, bz - c.B @ (Bd.T @ m.Q_apply(y)))
            xp = y + X @ (c.C @ z)
            return np.concatenate([xp, z])
        return solve

    def eigenvalues_near_zero(self, k):
        import scipy.sparse.linalg as spla  # scipy.sparse: only for the sparse path on large meshes

        solve = self.solver(0.0)
        op = spla.LinearOperator((self.n, self.n), matvec=solve, dtype=float)
        mu = spla.eigs(op, k=k, which="LM", ncv=min(self.n, 2 * k + 1), tol=1e-10,
                       v0=np.ones(self.n) / np.sqrt(self.n), return_eigenvectors=False)
        return 1.0 / mu


#: Sub-steps per sample of the large-mesh step responses (implicit midpoint + Richardson extrapolation).
LARGE_SUBSTEPS = 10


def _sparse_step_responses(plant, ctrl, row_elim, horizon, dt, u, substeps: int = LARGE_SUBSTEPS):
    r"""Open- and closed-loop step responses on the sparse eliminated model (large meshes).

    The eliminated model (clamp multipliers removed, 4N + 2 states, sparse, diagonal Q) starts at
    rest on the zero level set of its conserved quantities and stays there, so it has the design
    model's response. Each sample interval dt is integrated by ``substeps`` implicit-midpoint steps
    and by twice as many; Richardson extrapolation :math:`(4 y_{h/2} - y_h)/3` cancels the
    :math:`O(h^2)` error (the slow, controlled modes are then accurate to :math:`O((\omega h)^4)`;
    docs/design_report.md compares it with the exact path at N = 100). One sparse LU per step size.
    """
    import scipy.sparse as sps  # scipy.sparse: only for the sparse path on large meshes

    e = plant.eliminated_sparse
    Qd = sps.diags(e["Qd"])
    A = ((e["J"] - e["R"]) @ Qd).tocsr()
    B = e["B"].toarray()
    Cp = (e["B"].T @ Qd).toarray()
    n = A.shape[0]
    I = sps.identity(n, format="csc")
    steps = int(round(horizon / dt))
    t = np.arange(steps + 1) * dt
    Bu = B @ u
    out = []
    # closed loop [[A, -B Cc], [Bc Cp, Ac]]: the sparse plant block is factorised alone and the small
    # controller block is handled by its Schur complement (a dense border would ruin the sparse LU's fill)
    for closed in (False, True):
        ys = []
        for k in (substeps, 2 * substeps):
            h = dt / k
            lu = splu_checked(I - 0.5 * h * A, "implicit-midpoint step matrix")
            P = (I + 0.5 * h * A).tocsr()
            hb = h * Bu
            x = np.zeros(n)
            y = np.empty(steps + 1)
            y[0] = 0.0
            if closed:
                r = ctrl.nstates
                E = 0.5 * h * (B @ ctrl.C)                  # plant rows:      P x + E z
                F = -0.5 * h * (ctrl.B @ Cp)                 # controller rows: F x + G z
                G = np.eye(r) - 0.5 * h * ctrl.A
                PinvE = lu.solve(E)
                Sinv = np.linalg.inv(G - F @ PinvE)
                Ep, Fp, Gp = -E, -F, np.eye(r) + 0.5 * h * ctrl.A   # explicit half step: [[P, -E], [-F, Gp]]
                z = np.zeros(r)
                for j in range(steps):
                    for _ in range(k):
                        b1 = P @ x + Ep @ z + hb
                        b2 = Fp @ x + Gp @ z
                        yv = lu.solve(b1)
                        z = Sinv @ (b2 - F @ yv)
                        x = yv - PinvE @ z
                    y[j + 1] = row_elim @ x
            else:
                for j in range(steps):
                    for _ in range(k):
                        x = lu.solve(P @ x + hb)
                    y[j + 1] = row_elim @ x
            ys.append(y)
        out.append((4.0 * ys[1] - ys[0]) / 3.0)
    return t, out[0], out[1]


@dataclass(eq=False)
class ReducedDesign:
    """Everything :func:`design_reduced_controller` computed (see its docstring)."""

    full: LQGDesign
    mu: np.ndarray
    V: np.ndarray
    balanced: object
    reduced_plant: PHSystem
    reduced: LQGDesign
    controller: PHSystem
    certificate: dict
    passivity_enforced: bool
    closed_loop: object
    closed_loop_max_real_part: float
    metrics: dict
    order: int
    balancing_error: float
    timings: dict
    reduction: str = "ecm"
    reduction_info: dict = field(default_factory=dict)
    full_checks: dict = field(default_factory=dict)
    slowest_mode: dict = field(default_factory=dict)
    checks: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)

    @property
    def failed_checks(self) -> list:
        """One reason per failed check (empty when the design meets all its claims)."""
        reasons = []
        c = self.checks
        if not c.get("passive", True):
            reasons.append(f"the order-{self.order} controller is not certified passive (min eig Rc = "
                           f"{self.certificate['Rc_min_eig']:.3e}; use --passivity enforce)")
        if not c.get("stabilises_full_plant", True):
            reasons.append(f"the controller does not stabilise the full plant (closed-loop max real part "
                           f"{self.closed_loop_max_real_part:.3e} >= 0)")
        if not c.get("tail_ratio_floor", True):
            reasons.append(f"theta_b tail ratio {self.metrics['theta_b_tail_ratio']:.3g} exceeds the performance "
                           f"floor {TAIL_RATIO_FLOOR:g}")
        return reasons


def design_reduced_controller(plant, order: int = DEFAULT_ORDER, state_weight=DEFAULT_STATE_WEIGHT,
                              input_weight=DEFAULT_INPUT_WEIGHT, passivity: str = DEFAULT_PASSIVITY,
                              horizon: float = DEFAULT_HORIZON, dt: float = 0.05, *,
                              theta_weight=DEFAULT_THETA_WEIGHT, energy_weight=DEFAULT_ENERGY_WEIGHT,
                              reduction: str = DEFAULT_REDUCTION, seed: int = DEFAULT_SEED,
                              full_checks: bool = True, model: str = "auto", synthesis: str = DEFAULT_SYNTHESIS,
                              observer_scale: float = DEFAULT_OBSERVER_SCALE, static_gain=None,
                              lag_bandwidth: float | None = None) -> ReducedDesign:
    r"""Reduced-order passive LQG controller for a :class:`~fmus.plant.Plant`, verified on the full plant.

    Parameters
    ----------
    plant : fmus.plant.Plant
        The design model is ``plant.restricted`` (4N states).
    order : int
        Controller order r, ``1 <= r < 4N``.
    state_weight, theta_weight, energy_weight : float or array
        :math:`Q_t` from :func:`design_weights`; a (4N, 4N) matrix passed as
        ``state_weight`` is used as :math:`Q_t` directly (the other two are then ignored).
    input_weight : float
        :math:`R_t = R_w = ` input_weight I.
    passivity : {'enforce', 'check'}
        'enforce' replaces Rc by its PSD part when the certificate fails.
    horizon, dt : float
        Step-response horizon T (within ``HORIZON_RANGE``) and sampling for the figures of merit.
    reduction : {'ecm', 'phirka'}
        'ecm': Q-conjugated LQG balancing and effort-constraint reduction (needs the
        full-order Riccati solution); 'phirka': pH-IRKA of the plant (pyMOR), seeded by ``seed``.
    full_checks : bool
        Compute :func:`full_order_checks` (for 'phirka' they describe the full-order
        design with the same weights, which that route does not otherwise need).
    synthesis : {'paper', 'pr-lqg'}
        Synthesis of the reduced controller on the reduced model: 'paper', the Q-conjugated
        LQG of Theorem 1 (:func:`q_conjugated_lqg`; passive only after enforcement in general);
        'pr-lqg', the positive-real LQG (:func:`pr_lqg`), passive by construction (no
        enforcement step is ever needed; ``passivity`` only matters if rounding broke it).
    observer_scale : float
        alpha of :func:`pr_lqg` (> 0).
    static_gain, lag_bandwidth : float, optional
        For ``synthesis='static'``: the gain k of u_c = k y (default: tuned on the quadratic cost,
        :func:`fmus.controller.baselines.tune_static_gain`) and the bandwidth of its pH realisation
        (default ``baselines.STATIC_LAG_BANDWIDTH``). ``order`` and ``reduction`` are then unused.
    model : {'auto', 'dense', 'modal'}
        'dense': the dense restricted plant (4N states) and dense verification; 'modal':
        the large-mesh route (structured plant, :func:`modal_projection` onto
        ``MODAL_EIGENVALUES`` eigenvalues, sparse verification); 'auto': 'dense' up to
        ``DENSE_MAX_STATES`` design states.

    Returns
    -------
    ReducedDesign
        ``checks`` says which claims hold (``passive``, ``stabilises_full_plant``,
        ``tail_ratio_floor``); ``failed_checks`` lists the reasons of those that do not.
    """

    if passivity not in ("check", "enforce"):
        raise DesignError(f"passivity must be 'check' or 'enforce'; got {passivity!r}")
    if reduction not in ("ecm", "phirka"):
        raise DesignError(f"reduction must be 'ecm' or 'phirka'; got {reduction!r}")
    if synthesis not in SYNTHESES:
        raise DesignError(f"synthesis must be one of {', '.join(SYNTHESES)}; got {synthesis!r}")
    lo, hi = HORIZON_RANGE
    if not (np.isfinite(horizon) and lo <= horizon <= hi):
        raise DesignError(f"horizon must be between {lo:g} and {hi:g} s; got {horizon:g}")
    n = 4 * plant.params.N
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or not (1 <= order < n):
        raise DesignError(f"order must be an integer with 1 <= order < {n} (the design-state dimension); got {order!r}")
    order = int(order)
    if reduction == "phirka" and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
        raise DesignError(f"seed must be an integer >= 0; got {seed!r}")
    if model not in ("auto", "dense", "modal"):
        raise DesignError(f"model must be 'auto', 'dense' or 'modal'; got {model!r}")
    large = n > DENSE_MAX_STATES if model == "auto" else model == "modal"
    timings = {}
    t0 = time.perf_counter()
    route = {"design_model": "restricted (dense, 4N states)"}
    if large:
        st = plant.structured
        if np.ndim(state_weight) == 2:
            raise DesignError(f"a matrix state weight needs the dense design model (4N <= {DENSE_MAX_STATES})")
        if reduction == "ecm" or full_checks or synthesis == "static":
            fom, Vm = modal_projection(st, MODAL_EIGENVALUES)
            route = {"design_model": f"pH modal projection of the structured plant onto its {MODAL_EIGENVALUES} "
                                     f"eigenvalues nearest 0 ({fom.nstates} states)"}
            c = st.theta_row @ Vm
            Qt = float(theta_weight) * np.outer(c, c) + float(energy_weight) * np.eye(fom.nstates) \
                + float(state_weight) * (Vm.T @ Vm)
            for v, nm in ((theta_weight, "theta weight"), (energy_weight, "energy weight"), (state_weight, "state weight")):
                _nonnegative(v, nm)
            if not np.any(Qt):
                raise DesignError("theta weight, energy weight and state weight are all 0: at least one must be > 0")
            Qt = 0.5 * (Qt + Qt.T)
        else:
            fom = None
        timings["model"] = time.perf_counter() - t0
    else:
        fom = plant.restricted
        if np.ndim(state_weight) == 2:
            Qt = _weight_matrix(state_weight, n, "state weight", semidefinite=True)
        else:
            Qt = design_weights(plant, theta_weight, energy_weight, state_weight)
        timings["model"] = time.perf_counter() - t0
    full = None
    static = synthesis == "static"
    if fom is not None and not static and (reduction == "ecm" or full_checks):
        t0 = time.perf_counter()
        full = q_conjugated_lqg(fom, Qt, input_weight)
        timings["riccati_full"] = time.perf_counter() - t0
    Rt = full.Rt if full is not None else _weight_matrix(input_weight, plant.fom.ninputs, "input weight")
    t0 = time.perf_counter()
    info = {}
    if static:
        wc = STATIC_LAG_BANDWIDTH if lag_bandwidth is None else lag_bandwidth
        row_s = st.theta_row @ Vm if large else plant.output_rows("restricted", ("theta_b",))[0]
        cost = None
        if static_gain is None:
            k, cost = tune_static_gain(fom, row_s, float(theta_weight), float(input_weight))
        else:
            k = float(static_gain)
            if not (np.isfinite(k) and k > 0):
                raise DesignError(f"static gain must be a finite number > 0; got {static_gain!r}")
        try:
            ctrl0 = static_feedback_realisation(k, plant.fom.ninputs, wc)
        except ValueError as exc:
            raise DesignError(str(exc)) from None
        info = {"static_gain": k, "tuned": static_gain is None, "tuned_cost": cost, "lag_bandwidth": float(wc)}
        red = None
        reduced = LQGDesign(fom, Qt, Rt, None, None, np.zeros((0, 0)), None, None, ctrl0, 0.0, 0, float("nan"),
                            ctrl0.R)
        mu, V, bal, bal_err = np.zeros(0), None, None, float("nan")
        timings["static_gain"] = time.perf_counter() - t0
        t0 = time.perf_counter()
    elif reduction == "ecm":
        mu, V, bal = lqg_balance(fom, full.Pc)
        Pc_b = V.T @ full.Pc @ V
        T = V.T @ fom.Q
        Pf_b = T @ full.Pf @ T.T
        D = np.diag(mu)
        bal_err = float(max(np.abs(Pc_b - D).max(), np.abs(Pf_b - D).max()) / max(1.0, mu[0]))
        timings["balancing"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        red = effort_constraint_reduction(bal, order)
        Vr = V[:, :order]
        Qt_r = Vr.T @ Qt @ Vr
    else:
        if large:
            e = plant.eliminated_sparse
            red, Vr, info = phirka_reduction(e, order, seed)
            ce = np.zeros(len(e["index"]))
            ce[int(np.flatnonzero(e["index"] == plant.object_index("q_2"))[0])] = 1.0
            c = ce @ Vr
            Qt_r = float(theta_weight) * np.outer(c, c) + float(energy_weight) * np.eye(order) \
                + float(state_weight) * (Vr.T @ Vr)
        else:
            red, Vr, info = phirka_reduction(fom, order, seed)
            Qt_r = Vr.T @ Qt @ Vr
        mu = np.linalg.eigvalsh(full.Pc @ np.linalg.inv(fom.Q))[::-1] if full is not None else np.zeros(0)
        V, bal, bal_err = Vr, None, float("nan")
        timings["phirka"] = time.perf_counter() - t0
        t0 = time.perf_counter()
    if synthesis == "pr-lqg":
        reduced = pr_lqg(red, 0.5 * (Qt_r + Qt_r.T), Rt, observer_scale)
    elif not static:
        reduced = q_conjugated_lqg(red, 0.5 * (Qt_r + Qt_r.T), Rt)
    timings["reduced_design"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ctrl = reduced.controller
    grid_model = fom if fom is not None else red
    cert = passivity_certificate(ctrl, grid_model)
    enforced = False
    if not cert["passive"] and passivity == "enforce":
        ctrl = enforce_passivity(ctrl)
        cert = passivity_certificate(ctrl, grid_model)
        enforced = True
    timings["certificate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    m_in = plant.fom.ninputs
    if not large:
        cl = closed_loop(fom, ctrl)
        lam = np.linalg.eigvals(cl.A)
        if not np.all(np.isfinite(lam)):
            raise DesignError("the closed-loop matrix is not finite: the design failed numerically")
        row = plant.output_rows("restricted", ("theta_b",))[0]
        row_cl = np.concatenate([row, np.zeros(ctrl.nstates)])
        maxre = float(lam.real.max())
        ol_maxre = float(np.linalg.eigvals(fom.A).real.max())
        metrics = step_response_metrics(fom, cl, row, row_cl, horizon=horizon, dt=dt)
        slow = slowest_visible_mode(cl, row_cl)
        route["closed_loop_spectrum"] = "complete (dense eigenvalues of the full closed loop)"
    else:
        st = plant.structured
        scl = _StructuredClosedLoop(st, ctrl)
        k = min(scl.n - 2, 2 * MODAL_EIGENVALUES)
        lam = scl.eigenvalues_near_zero(k)
        maxre = float(lam.real.max())
        ol_maxre = float("nan")
        cl = scl
        route["closed_loop_spectrum"] = (f"partial: the {k} eigenvalues nearest 0 of the full closed loop (ARPACK, "
                                         "shift-invert); all others have Re <= 0 because plant and certified "
                                         "controller are port-Hamiltonian with R >= 0")
        e = plant.eliminated_sparse
        row_e = np.zeros(len(e["index"]))
        row_e[int(np.flatnonzero(e["index"] == plant.object_index("q_2"))[0])] = 1.0
        u = np.ones(m_in)
        t, yo, yc = _sparse_step_responses(plant, ctrl, row_e, horizon, dt, u)
        # final values from the invertible structured model
        X = st.solver(0.0)(st.B.toarray())                 # A^-1 B
        yo_inf = float(-(st.theta_row @ X) @ u)
        CX = st.B.T @ st.Q_apply(X)
        Sc = ctrl.A + ctrl.B @ CX @ ctrl.C
        z = np.linalg.solve(Sc, ctrl.B @ (CX @ u))
        yc_inf = float(st.theta_row @ (X @ (ctrl.C @ z - u)))
        if not (np.all(np.isfinite(yo)) and np.all(np.isfinite(yc))):
            raise DesignError("the step response of the closed loop is not finite (unstable or singular loop)")
        comp = comparison_metrics(t, yo, yc, yo_inf, yc_inf)
        metrics = {"t": t, "open": yo, "closed": yc, "theta_b_tail_ratio": comp["tail_ratio"],
                   "theta_b_deviation_ratio": comp["deviation_ratio"], "open_final": yo_inf, "closed_final": yc_inf,
                   "closed_response": response_metrics(t, yc, yc_inf), "open_response": response_metrics(t, yo, yo_inf)}
        if fom is not None:
            pc = closed_loop(fom, ctrl)
            slow = slowest_visible_mode(pc, np.concatenate([st.theta_row @ Vm, np.zeros(ctrl.nstates)]))
            slow["evaluated_on"] = "closed loop with the modal projection of the plant"
        else:
            slow = {}
    timings["verification"] = time.perf_counter() - t0
    fchecks = {}
    if full_checks and full is not None and not static:
        t0 = time.perf_counter()
        fchecks = full_order_checks(full)
        if large:
            fchecks["computed_on"] = route["design_model"]
        timings["full_order_checks"] = time.perf_counter() - t0
    checks = {"passive": bool(cert["passive"]), "stabilises_full_plant": bool(maxre < 0),
              "tail_ratio_floor": bool(metrics["theta_b_tail_ratio"] <= TAIL_RATIO_FLOOR)}
    figures = [metrics["theta_b_tail_ratio"], metrics["theta_b_deviation_ratio"], maxre,
               cert["Rc_min_eig"], cert["popov_min"]]
    if not all(np.isfinite(figures)):
        raise DesignError("the design produced non-finite figures of merit (tail ratio, deviation ratio, "
                          "closed-loop max real part or certificate): the design failed numerically")
    settings = {"order": order, "theta_weight": float(theta_weight), "energy_weight": float(energy_weight),
                "state_weight": float(state_weight) if np.ndim(state_weight) == 0 else "matrix",
                "input_weight": float(input_weight), "passivity": passivity, "reduction": reduction,
                "seed": int(seed) if reduction == "phirka" else None, "horizon": float(horizon),
                "synthesis": synthesis, "observer_scale": float(observer_scale) if synthesis == "pr-lqg" else None,
                "static_gain": info.get("static_gain") if static else None}
    if static:
        settings["order"] = 0
    d = ReducedDesign(full, mu, V, bal, red, reduced, ctrl, cert, enforced, cl, maxre, metrics, 0 if static else order,
                      bal_err, timings, reduction, info, fchecks, slow, checks, settings)
    d.route = route
    d.open_loop_max_real_part = ol_maxre
    d.design_plant = fom
    return d
