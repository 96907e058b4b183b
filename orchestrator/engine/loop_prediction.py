r"""Eigenvalue prediction of the co-simulated closed loop with delayed or wave actuator bonds.

The implicit coupling of the plant units (beam, object, clamp) reproduces the
monolithic implicit-midpoint step of the plant, and each unit steps by implicit
midpoint with its input held; with the actuator bonds delayed by d steps
(:mod:`orchestrator.engine.channels`) the co-simulation of plant and controller is
therefore the linear recursion

.. math:: x^+ = \Phi x + \Gamma u,\qquad \bar y = E x + F u,\qquad
          \Phi = (I - \tfrac h2 A)^{-1}(I + \tfrac h2 A),\ \Gamma = (I - \tfrac h2 A)^{-1} h B,\
          E = \tfrac12 C (I + \Phi),\ F = \tfrac12 C \Gamma

for each side, closed through the channel: direct,
:math:`\tau_k = s\,\bar y_{c,k-d}`, :math:`u_{c,k} = -s\,\bar y_{p,k-d}`; wave, the end
conditions :math:`\tau_k + \bar y_{p,k}/\beta_a = \sqrt{2/\beta_a}\,(-s\,w_{c,k-d})` and
:math:`u_{c,k} + \bar y_{c,k}/\beta_b = \sqrt{2/\beta_b}\,(s\,w_{p,k-d})` with the sent waves
:math:`w = (\beta u - \bar y)/\sqrt{2\beta}`. The state of the recursion is the two units'
states and the d last sent values of every channel; the co-simulation is stable
exactly when the spectral radius of its one-step map is below 1 (for d = 0 the
map is the Cayley transform of the continuous closed loop, so this is the
continuous test). :func:`sampled_growth_rate` returns :math:`\ln\rho / h`, the
growth rate of the co-simulated loop.

Actuator gains g (the torque applied is :math:`g_i \tau_i`, :mod:`fmus.beam.model`)
scale the plant's input matrix only.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["unit_step_maps", "loop_map", "loop_response", "sampled_growth_rate", "controller_static_gain",
           "matched_impedance"]


def unit_step_maps(A, B, C, h: float):
    """(Phi, Gamma, E, F) of an implicit-midpoint step with the input held (see the module docstring)."""
    n = A.shape[0]
    M = np.eye(n) - 0.5 * h * A
    Phi = np.linalg.solve(M, np.eye(n) + 0.5 * h * A)
    Gam = np.linalg.solve(M, h * B)
    return Phi, Gam, 0.5 * C @ (np.eye(n) + Phi), 0.5 * C @ Gam


def _abc(system, gain=None):
    A = np.asarray(system.A, dtype=float)
    B = np.asarray(system.B.toarray() if hasattr(system.B, "toarray") else system.B, dtype=float)
    C = B.T @ np.asarray(system.Q.toarray() if hasattr(system.Q, "toarray") else system.Q, dtype=float)
    if gain is not None:
        B = B * np.asarray(gain, dtype=float)[None, :]
    return A, B, C


def loop_map(plant, controller, h: float, steps: int, kind: str = "direct", impedance=None, gain=None,
             sign: float = -1.0, reference: bool = False) -> np.ndarray:
    """One-step map of the co-simulated loop (plant and controller pH systems, channels of ``steps`` steps).

    Parameters
    ----------
    plant : PHSystem
        The plant from torques to collocated outputs (``assemble_plant(p).restricted``).
    controller : PHSystem-like
        J, R, Q, B of the controller (input: the plant's outputs).
    h : float
    steps : int
        Delay of each actuator bond in steps (>= 0).
    kind : {'direct', 'wave'}
    impedance : float or sequence, optional
        The wave impedance b of each bond (at the plant side, units of y per unit of tau).
    gain : sequence, optional
        Actuator gains.
    sign : float
        The bonds' sign (the shipped scenarios: -1, torque = reference - controller output).
    reference : bool
        Append the held references r on the torques (sources, constant) to the state: the map is then
        affine in the original state, r+ = r.
    """
    Ap, Bp, Cp = _abc(plant, gain)
    Ac, Bc, Cc = _abc(controller)
    Pp, Gp, Ep, Fp = unit_step_maps(Ap, Bp, Cp, h)
    Pc, Gc, Ec, Fc = unit_step_maps(Ac, Bc, Cc, h)
    npl, nc, m = Ap.shape[0], Ac.shape[0], Bp.shape[1]
    d = int(steps)
    s = float(sign)
    nz = npl + nc + 2 * m * d
    nt = nz + (m if reference else 0)
    Z = np.eye(nt)
    xp, xc = Z[:npl], Z[npl:npl + nc]
    r = Z[nz:] if reference else np.zeros((m, nt))
    hist = Z[npl + nc:nz].reshape(d, 2, m, nt) if d else None   # hist[j - 1] = (sent by plant, by controller), age j
    if d == 0:
        if kind == "wave":   # a wave bond without delay is the direct bond
            kind = "direct"
        # tau = s yc, uc = -s yp with yp = Ep xp + Fp tau, yc = Ec xc + Fc uc: solve the 2m x 2m interface
        K = np.block([[np.eye(m), -s * Fc], [s * Fp, np.eye(m)]])
        rhs = np.vstack([s * (Ec @ xc), -s * (Ep @ xp + Fp @ r)])
        sol = np.linalg.solve(K, rhs)
        tau, uc = sol[:m], sol[m:]
        return np.vstack([Pp @ xp + Gp @ (tau + r), Pc @ xc + Gc @ uc] + ([r] if reference else []))
    vp_old, vc_old = hist[d - 1, 0], hist[d - 1, 1]
    if kind == "direct":
        tau, uc = s * vc_old, -s * vp_old
    elif kind == "wave":
        b = np.broadcast_to(np.asarray(impedance, dtype=float), (m,))
        ba, bb = b, 1.0 / b
        # (I + diag(1/beta) F) u = diag(sqrt(2/beta)) a* - diag(1/beta) E x
        tau = np.linalg.solve(np.eye(m) + Fp / ba[:, None],
                              np.sqrt(2.0 / ba)[:, None] * (-s * vc_old) - (Ep @ xp + Fp @ r) / ba[:, None])
        uc = np.linalg.solve(np.eye(m) + Fc / bb[:, None],
                             np.sqrt(2.0 / bb)[:, None] * (s * vp_old) - (Ec @ xc) / bb[:, None])
    else:
        raise ValueError(f"kind must be 'direct' or 'wave'; got {kind!r}")
    yp, yc = Ep @ xp + Fp @ (tau + r), Ec @ xc + Fc @ uc
    if kind == "direct":
        vp, vc = yp, yc
    else:
        vp = (ba[:, None] * tau - yp) / np.sqrt(2.0 * ba)[:, None]
        vc = (bb[:, None] * uc - yc) / np.sqrt(2.0 * bb)[:, None]
    new_hist = np.concatenate([np.stack([vp, vc])[None], hist[:-1]]).reshape(2 * m * d, nt)
    return np.vstack([Pp @ xp + Gp @ (tau + r), Pc @ xc + Gc @ uc, new_hist] + ([r] if reference else []))


def sampled_growth_rate(plant, controller, h: float, steps: int, kind: str = "direct", impedance=None, gain=None,
                        sign: float = -1.0) -> float:
    """:math:`\\ln \\rho(M) / h` of the :func:`loop_map` M: < 0 exactly when the co-simulated loop is stable."""
    M = loop_map(plant, controller, h, steps, kind, impedance, gain, sign)
    rho = float(np.abs(np.linalg.eigvals(M)).max())
    return math.log(rho) / h if rho > 0 else -math.inf


def loop_response(plant, controller, h: float, steps: int, n: int, rows, reference, kind: str = "direct",
                  impedance=None, gain=None, sign: float = -1.0) -> np.ndarray:
    """The co-simulated loop's response from rest to the held references ``reference`` on the torques (sources
    switched on at t = 0), by iterating the affine :func:`loop_map`: ``rows @ x_plant`` at t = 0, h, ..., n h.

    It equals the co-simulation with the implicit algorithm to rounding (the test of the prediction)."""
    M = loop_map(plant, controller, h, steps, kind, impedance, gain, sign, reference=True)
    m = len(reference)
    z = np.zeros(M.shape[0])
    z[-m:] = reference
    npl = plant.nstates
    rows = np.asarray(rows, dtype=float)
    out = np.empty((n + 1, rows.shape[0]))
    for k in range(n + 1):
        out[k] = rows @ z[:npl]
        z = M @ z
    return out


def controller_static_gain(controller) -> np.ndarray:
    """The controller's static gain :math:`D = C (-A)^{-1} B` (|G(j)| at 1 rad/s where A is singular)."""
    A, B, C = _abc(controller)
    try:
        return C @ np.linalg.solve(-A, B)
    except np.linalg.LinAlgError:
        return np.abs(C @ np.linalg.solve(1j * np.eye(A.shape[0]) - A, B))


def matched_impedance(controller, channel: int, controller_side_is_a: bool = False) -> float:
    """Wave impedance of the bond of controller channel ``channel`` matched to the controller's static gain.

    The controller end absorbs an arriving wave when it behaves like the resistor
    :math:`\\beta_b`; with a static gain :math:`D_{ii}` (its output per unit of its input) that is
    :math:`\\beta_b = |D_{ii}|`, i.e. b = 1/|D_ii| in units of the plant side (b is taken at side a:
    :math:`|D_{ii}|` when the controller is side a). A zero gain gives b = 1.
    """
    g = abs(float(np.real(controller_static_gain(controller)[channel, channel])))
    if not math.isfinite(g) or g <= 0.0:
        return 1.0
    return g if controller_side_is_a else 1.0 / g
