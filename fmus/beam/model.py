r"""Timoshenko beam: structure-preserving staggered discretisation (paper eq. 17-21, corrected).

States per element i = 1..N (width b = L/N), each integrated over its cell and
ordered ``[x1; x2; x3; x4]``:

* ``x1`` shear strain, effort ``e1 = K x1 / b`` (shear force F at node z_i),
* ``x2`` transverse momentum, effort ``e2 = x2 / (rho b)`` (velocity v at node z_{i-1}),
* ``x3`` curvature, effort ``e3 = EI x3 / b`` (moment T at node z_i),
* ``x4`` angular momentum, effort ``e4 = x4 / (I_rho b)`` (angular velocity w at node z_{i-1}).

.. math::

    J_d = \begin{bmatrix} 0 & M & 0 & -\Phi \\ -M^T & 0 & 0 & 0 \\
          0 & 0 & 0 & M \\ \Phi & 0 & -M^T & 0 \end{bmatrix},\quad
    M = -I + \text{superdiag}(1),\ \Phi = b I

(the paper prints ``+M^T`` in the lower-left blocks, which is symmetric, not skew).

Boundary ports in the paper's causality: inputs ``v(b), w(b)`` enter ``x1_N``,
``x3_N`` with +1 and inputs ``F(a), T(a)`` enter ``x2_1``, ``x4_1`` with -1; the
collocated outputs ``B^T e`` are ``F(b), T(b), -v(a), -w(a)`` (eq. 8).

Distributed torques: column i of the input matrix is the integral of the
indicator of interval i against the hat function of each node carrying w
(nodes z_0 .. z_{N-1}); the share that would fall on the tip node z_N (whose w
is the boundary input) is lumped onto z_{N-1}, an O(1/N) approximation that
keeps the beam free of direct feedthrough. The share on the clamped node z_0
is absorbed by the clamp. The collocated output ``y_i = B_i^T e`` is the
integral of w against the same weights.

Actuator gains: the torque actually applied on interval i is :math:`g_i \tau_i`
(a bonded patch whose gain drifts) while the collocated sensor :math:`y_i` is
unchanged, so the beam is driven by :math:`B_\tau\, \mathrm{diag}(g)\, \tau`; the port
power stays :math:`\tau_i y_i` and the difference :math:`(g_i - 1)\tau_i y_i` is a
supply from outside the ports (:func:`input_gain_vector`,
:meth:`fmus.ph.MidpointStepper.step`).

Only numpy/scipy; no FMI.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..parameters import PlantParameters
from ..ph import PHSystem

__all__ = [
    "BOUNDARY_INPUTS",
    "BOUNDARY_OUTPUTS",
    "BeamModel",
    "beam_model",
    "kelvin_voigt_dissipation",
    "input_gain_vector",
    "torque_input_matrix",
]

#: Boundary input names, in the paper's causality (eq. 8).
BOUNDARY_INPUTS = ("v_b", "w_b", "F_a", "T_a")
#: Names of the collocated boundary outputs B^T e (note the sign at a).
BOUNDARY_OUTPUTS = ("F_b", "T_b", "minus_v_a", "minus_w_a")


def _hat_integral(k: int, c: float, d: float, b: float, L: float) -> float:
    """Integral over [c, d] of the hat function of node z_k = k b, restricted to [0, L]."""
    zk = k * b
    total = 0.0
    # rising part on [zk - b, zk]: phi = (z - zk + b)/b
    lo, hi = max(c, zk - b, 0.0), min(d, zk, L)
    if hi > lo:
        F = lambda z: (z - zk + b) ** 2 / (2 * b)
        total += F(hi) - F(lo)
    # falling part on [zk, zk + b]: phi = (zk + b - z)/b
    lo, hi = max(c, zk, 0.0), min(d, zk + b, L)
    if hi > lo:
        F = lambda z: -((zk + b - z) ** 2) / (2 * b)
        total += F(hi) - F(lo)
    return total


def torque_input_matrix(params: PlantParameters) -> np.ndarray:
    r"""Weights of each distributed torque on the angular-momentum states.

    Returns the (N, n_act) matrix :math:`W_{k i} = \int_{a_i}^{b_i} \phi_k(z)\,dz`
    for nodes k = 0..N-1, with the tip node's share lumped onto node N-1.
    """
    N, b, L = params.N, params.b, params.L
    W = np.zeros((N, len(params.actuators)))
    for i, (c, d) in enumerate(params.actuators):
        for k in range(N + 1):
            w = _hat_integral(k, c, d, b, L)
            W[min(k, N - 1), i] += w
    return W


@dataclass(frozen=True, eq=False)
class BeamModel:
    """The discretised beam as a :class:`~fmus.ph.PHSystem` plus index bookkeeping.

    Attributes
    ----------
    params : PlantParameters
    system : PHSystem
        4N states; inputs ``v_b, w_b, F_a, T_a, tau_1..tau_m`` (boundary then distributed).
    """

    params: PlantParameters
    system: PHSystem

    @property
    def N(self) -> int:
        return self.params.N

    def block(self, j: int) -> slice:
        """Slice of state block j = 1..4 (x1..x4)."""
        N = self.N
        return slice((j - 1) * N, j * N)

    @property
    def n_torques(self) -> int:
        return len(self.params.actuators)

    # physical read-outs ------------------------------------------------------
    def tip_rotation_row(self) -> np.ndarray:
        r"""Row r with :math:`r x = \varphi(L) = \sum_i x_{3,i}` (rotation at b, clamp phi(a) = 0)."""
        r = np.zeros(4 * self.N)
        r[self.block(3)] = 1.0
        return r

    def tip_displacement_row(self) -> np.ndarray:
        r"""Row r with :math:`r x = w(L) = \sum_i x_{1,i} + b \sum_{k=0}^{N-1} \varphi_k`.

        :math:`\varphi_k = \sum_{j \le k} x_{3,j}` is the rotation at node z_k.
        Along the flow, :math:`\tfrac{d}{dt}(r x) = v(b) - v(a) - N b\, w(a)`,
        which is what makes the object's translation minus this a conserved quantity
        of the clamped plant.
        """
        N, b = self.N, self.params.b
        r = np.zeros(4 * N)
        r[self.block(1)] = 1.0
        # sum_{k=0}^{N-1} phi_k = sum_j x3_j * (number of k >= j with k <= N-1) = (N - j)
        j = np.arange(1, N + 1)
        r[self.block(3)] = b * (N - j)
        return r

    def static_state(self, F0: float, T0: float) -> np.ndarray:
        r"""Static state of the clamped beam with tip shear force F0 and tip moment T0.

        At rest (x2 = x4 = 0) the balance laws give a uniform shear force
        ``e1 = F0`` and a moment ``e3_i = T0 + (N - i) b F0``.
        """
        p, N, b = self.params, self.N, self.params.b
        x = np.zeros(4 * N)
        x[self.block(1)] = b * F0 / p.K
        i = np.arange(1, N + 1)
        x[self.block(3)] = b * (T0 + (N - i) * b * F0) / p.EI
        return x

    def deflected_state(self, tip_displacement: float, tip_rotation: float) -> np.ndarray:
        """Static cantilever shape with the given tip displacement [m] and rotation [rad].

        Solves the 2 x 2 linear system for the tip loads (F0, T0) of :meth:`static_state`.
        """
        rows = np.vstack([self.tip_displacement_row(), self.tip_rotation_row()])
        S = np.column_stack([rows @ self.static_state(1.0, 0.0), rows @ self.static_state(0.0, 1.0)])
        F0, T0 = np.linalg.solve(S, [tip_displacement, tip_rotation])
        return self.static_state(F0, T0)


def kelvin_voigt_dissipation(params: PlantParameters):
    r"""Dissipation matrix of Kelvin-Voigt (strain-rate) damping with retardation time tau_kv.

    The viscous shear force :math:`c_s \dot\gamma` and moment :math:`c_b \dot\kappa` with
    :math:`c_s = 	au_{kv} K`, :math:`c_b = 	au_{kv} EI` dissipate, in cell i,
    :math:`b\,(c_s \dot\gamma_i^2 + c_b \dot\kappa_i^2)`. The strain rates are rows of J applied to
    the co-energies, :math:`b\dot\gamma = (M e_2 - \Phi e_4)_i`, :math:`b\dot\kappa = (M e_4)_i`, so

    .. math:: R = D_s^T 	frac{c_s}{b} D_s + D_b^T 	frac{c_b}{b} D_b,\quad
              D_s = [0, M, 0, -\Phi]_{1..N-1},\ D_b = [0, 0, 0, M]_{1..N-1},

    symmetric positive semidefinite by construction (the pH structure and the energy identity
    hold). Cell N is left undamped: its strain rates contain the boundary input v(b), w(b), and
    damping it would give the beam a direct feedthrough (an O(1/N) omission that vanishes
    under refinement). Zero matrix when tau_kv = 0.
    """
    p = params
    N, b = p.N, p.b
    n = 4 * N
    if p.tau_kv == 0 or N < 2:
        return sp.csr_matrix((n, n))
    I = sp.identity(N, format="csr")
    Mm = sp.diags([-np.ones(N), np.ones(N - 1)], [0, 1], shape=(N, N), format="csr")
    Z = sp.csr_matrix((N, N))
    Ds = sp.hstack([Z, Mm, Z, -b * I], format="csr")[:N - 1]
    Db = sp.hstack([Z, Z, Z, Mm], format="csr")[:N - 1]
    cs, cb = p.tau_kv * p.K / b, p.tau_kv * p.EI / b
    R = cs * (Ds.T @ Ds) + cb * (Db.T @ Db)
    return sp.csr_matrix(0.5 * (R + R.T))


def beam_model(params: PlantParameters, sparse=None) -> BeamModel:
    """Assemble the discretised Timoshenko beam.

    Parameters
    ----------
    params : PlantParameters
    sparse : bool, optional
        Force sparse (CSR) or dense storage; default: sparse above ``fmus.ph.SPARSE_THRESHOLD`` states.

    Returns
    -------
    BeamModel
        ``system.B`` columns: ``v_b, w_b, F_a, T_a, tau_1, ..., tau_m``.
    """
    p = params
    N, b = p.N, p.b
    I = sp.identity(N, format="csr")
    Mm = sp.diags([-np.ones(N), np.ones(N - 1)], [0, 1], shape=(N, N), format="csr")
    Phi = b * I
    Z = None
    J = sp.bmat([[Z, Mm, Z, -Phi], [-Mm.T, Z, Z, Z], [Z, Z, Z, Mm], [Phi, Z, -Mm.T, Z]], format="csr")
    if J.shape != (4 * N, 4 * N):  # N == 1: bmat drops empty blocks differently
        J = sp.csr_matrix(J, shape=(4 * N, 4 * N))
    qdiag = np.concatenate([
        np.full(N, p.K / b), np.full(N, 1.0 / (p.rho * b)),
        np.full(N, p.EI / b), np.full(N, 1.0 / (p.I_rho * b)),
    ])
    Q = sp.diags(qdiag, format="csr")
    R = kelvin_voigt_dissipation(p)
    nt = len(p.actuators)
    B = np.zeros((4 * N, 4 + nt))
    B[N - 1, 0] = 1.0            # v(b) -> x1_N
    B[3 * N - 1, 1] = 1.0        # w(b) -> x3_N
    B[N, 2] = -1.0               # F(a) -> x2_1
    B[3 * N, 3] = -1.0           # T(a) -> x4_1
    B[3 * N:, 4:] = torque_input_matrix(p)
    names = BOUNDARY_INPUTS + tuple(f"tau_{i}" for i in range(1, nt + 1))
    states = tuple(f"x{j}_{i}" for j in range(1, 5) for i in range(1, N + 1))
    system = PHSystem(J, R, Q, sp.csr_matrix(B), input_names=names, state_names=states, sparse=sparse)
    return BeamModel(p, system)


def input_gain_vector(input_names, gains) -> np.ndarray | None:
    """Gain of every input of a beam system: ``gains[i - 1]`` on ``tau_i``, 1 on the boundary inputs.

    Returns None when every gain is 1 (the nominal, passive actuators).
    """
    g = np.ones(len(input_names))
    for j, name in enumerate(input_names):
        if name.startswith("tau_"):
            g[j] = float(gains[int(name[4:]) - 1])
    return None if np.all(g == 1.0) else g
