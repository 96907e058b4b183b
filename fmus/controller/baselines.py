r"""Competitors of the reduced passive LQG design on the same plant (docs/design_report.md#baselines).

Every candidate is a controller from the collocated outputs y to u_c (plant torque =
reference - u_c) and is judged by the same figures on the same plant
(:func:`evaluate`):

* the Fig. 4 figures of the angular position at b after unit step torques, from the exact
  (matrix-exponential, zero-order-hold) step response of the full closed loop
  (:func:`fmus.metrics.response_metrics`, :func:`fmus.metrics.comparison_metrics`);
* the quadratic cost of the design with control effort (:func:`quadratic_cost`): the H2 cost
  of unit impulses on each torque,

  .. math:: \mathcal J = \sum_i \int_0^\infty w_\theta\, \theta_b^2 + u_c^T R_t u_c \, dt
            \Big|_{x(0) = B e_i} = \operatorname{tr}(B_w^T X B_w),\quad
            A_{cl}^T X + X A_{cl} + C_z^T C_z = 0,

  the LQG cost with process noise entering at the actuators;
* the margins of :func:`fmus.controller.margins.loop_margins`.

Candidates:

* :func:`static_rate_feedback` -- decentralised collocated rate feedback
  :math:`u_c = k y` (order 0; :func:`tune_static_gain` minimises :math:`\mathcal J` over k). Its
  closed loop :math:`((J - R - k B B^T) Q)` is port-Hamiltonian for every k >= 0. As a unit it is
  realised by :func:`static_feedback_realisation`, a pH first-order lag at a bandwidth far above
  the loop's (the FMU format has no direct feedthrough);
* :func:`lqgbt_controller` -- the standard (not passive) route: pyMOR's LQG balanced truncation
  of the plant to order r and a standard LQG controller (stabilising Riccati solutions, process
  noise at the actuators, scaled by ``noise``) on the reduced model;
* the project's own syntheses through :func:`fmus.controller.design.design_reduced_controller`
  (the paper's, pH-IRKA + the paper's synthesis, the positive-real LQG).

numpy/scipy, plus pyMOR for LQGBT.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as sla
from scipy.optimize import minimize_scalar

from ..metrics import comparison_metrics, response_metrics
from ..ph import PHSystem
from ..plant import assemble_plant
from .margins import LTI, ModalPlant, as_lti, closed_loop_matrix, loop_margins, static_gain

__all__ = ["quadratic_cost", "static_rate_feedback", "tune_static_gain", "static_feedback_realisation",
           "lqgbt_controller", "closed_loop_step", "evaluate", "margins_on_meshes", "baseline_suite", "refined_mesh",
           "modal_plant", "STATIC_GAIN_RANGE", "STATIC_LAG_BANDWIDTH", "MARGIN_MAX_STATES", "DEFAULT_REFINE_FACTOR"]

#: Search interval of the tuned static gain k [N.m/m per m.rad/s].
STATIC_GAIN_RANGE = (1.0, 1.0e4)
#: Bandwidth [rad/s] of the pH lag that realises static feedback as a unit (1 ms time constant).
STATIC_LAG_BANDWIDTH = 1000.0


def _plant_lti(plant) -> LTI:
    return as_lti(plant)


def quadratic_cost(plant, controller, theta_row, theta_weight: float, input_weight: float) -> float:
    r"""H2 cost :math:`\mathcal J` of the loop (module docstring); ``inf`` for an unstable loop."""
    P = _plant_lti(plant)
    K = as_lti(controller)
    n, nk, m = P.nstates, K.nstates, P.B.shape[1]
    Acl = closed_loop_matrix(P, K)
    if np.linalg.eigvals(Acl).real.max() >= 0:
        return float("inf")
    Bw = np.vstack([P.B, np.zeros((nk, m))])
    Cu = np.hstack([K.D @ P.C, K.C]) if nk else K.D @ P.C              # u_c = D y + C_k z
    ct = np.concatenate([np.asarray(theta_row, dtype=float), np.zeros(nk)])
    Cz = np.vstack([np.sqrt(theta_weight) * ct[None, :], np.sqrt(input_weight) * Cu])
    X = sla.solve_continuous_lyapunov(Acl.T, -Cz.T @ Cz)
    return float(np.trace(Bw.T @ X @ Bw))


def static_rate_feedback(k: float, m: int = 3) -> LTI:
    """The decentralised collocated rate feedback u_c = k y (an order-0 controller)."""
    k = float(k)
    if not (np.isfinite(k) and k >= 0):
        raise ValueError(f"static gain k must be a finite number >= 0; got {k!r}")
    return static_gain(k, m)


def tune_static_gain(plant, theta_row, theta_weight: float, input_weight: float,
                     gain_range=STATIC_GAIN_RANGE) -> tuple:
    """The k of :func:`static_rate_feedback` minimising :func:`quadratic_cost` (bounded, on log k).

    Returns
    -------
    (k, cost)
    """
    m = _plant_lti(plant).B.shape[1]
    f = lambda lk: quadratic_cost(plant, static_gain(10.0 ** lk, m), theta_row, theta_weight, input_weight)
    lo, hi = np.log10(gain_range[0]), np.log10(gain_range[1])
    grid = np.linspace(lo, hi, 13)
    vals = [f(x) for x in grid]
    i = int(np.argmin(vals))
    a, b = grid[max(0, i - 1)], grid[min(len(grid) - 1, i + 1)]
    res = minimize_scalar(f, bounds=(a, b), method="bounded", options={"xatol": 1e-4})
    k = 10.0 ** float(res.x)
    return k, float(res.fun)


def static_feedback_realisation(k: float, m: int = 3, bandwidth: float = STATIC_LAG_BANDWIDTH) -> PHSystem:
    r"""The pH unit realising u_c = k y up to a lag: :math:`k\,\omega_c / (s + \omega_c)` per channel.

    :math:`J_c = 0`, :math:`R_c = \omega_c I`, :math:`Q_c = I`, :math:`B_c = \sqrt{k \omega_c}\, I`
    (strictly passive: :math:`R_c > 0`). At the default 1000 rad/s the lag costs about 1 ms of
    delay margin.
    """
    k, wc = float(k), float(bandwidth)
    if not (np.isfinite(k) and k > 0):
        raise ValueError(f"static gain k must be a finite number > 0; got {k!r}")
    if not (np.isfinite(wc) and wc > 0):
        raise ValueError(f"lag bandwidth must be a finite number > 0 [rad/s]; got {bandwidth!r}")
    names = tuple(f"y_{i}" for i in range(1, m + 1))
    return PHSystem(np.zeros((m, m)), wc * np.eye(m), np.eye(m), np.sqrt(k * wc) * np.eye(m),
                    input_names=names, sparse=False)


def lqgbt_controller(plant, order: int, theta_row, theta_weight: float, input_weight: float,
                     noise=1.0, weighted: bool = False):
    r"""Standard LQG balanced truncation (pyMOR ``LQGBTReductor``) and a standard LQG controller.

    The plant (A, B, C) is reduced to order r by LQG balanced truncation; on the reduced model
    :math:`(A_r, B_r, C_r)`, with :math:`c_{\theta, r} = c_\theta V` (V the projection basis), the
    control Riccati equation with :math:`Q_t = w_\theta c_{\theta,r}^T c_{\theta,r}`, :math:`R_t`
    and the filter Riccati equation with process noise ``noise`` :math:`B_r B_r^T` and measurement
    noise :math:`R_t` give K, F; the controller is
    :math:`(A_r - B_r K - F C_r, F, K)`: an LTI system with no pH structure (not passive in general).
    ``weighted=True`` balances the plant with the weighted angular position as an extra output
    (it destabilises this plant: measured in docs/design_report.md).

    ``noise`` may be a sequence: one reduction, one controller per noise scale (a list is returned).

    Returns
    -------
    dict (or list of dicts)
        ``controller`` (:class:`LTI`), ``reduced`` (LTI of the reduced plant), ``noise``.
    """
    from pymor.models.iosys import LTIModel  # pyMOR (about 1 s to import): only for the LQGBT baseline
    from pymor.reductors.bt import LQGBTReductor

    P = _plant_lti(plant)
    ct0 = np.asarray(theta_row, dtype=float)
    Cb = np.vstack([P.C, np.sqrt(theta_weight) * ct0[None, :]]) if weighted else P.C
    fom = LTIModel.from_matrices(P.A, P.B, Cb)
    red = LQGBTReductor(fom)
    rom = red.reduce(order)
    V = red.V.to_numpy()
    V = V.T if V.shape[0] != P.nstates else V
    Ar, Br, Cr = (np.asarray(M.matrix if hasattr(M, "matrix") else M, dtype=float)
                  for M in (rom.A, rom.B, rom.C))
    Ar, Br, Cr = (M.toarray() if hasattr(M, "toarray") else M for M in (Ar, Br, Cr))
    if rom.E is not None and hasattr(rom.E, "matrix"):
        E = np.asarray(rom.E.matrix if not hasattr(rom.E.matrix, "toarray") else rom.E.matrix.toarray())
        Ar, Br = np.linalg.solve(E, Ar), np.linalg.solve(E, Br)
    m = Br.shape[1]
    Cr = Cr[:P.C.shape[0]]
    ct = ct0 @ V
    Qt = theta_weight * np.outer(ct, ct)
    Rt = input_weight * np.eye(m)
    Pc = sla.solve_continuous_are(Ar, Br, Qt, Rt)
    K = np.linalg.solve(Rt, Br.T @ Pc)
    out = []
    for q in np.atleast_1d(noise):
        Pf = sla.solve_continuous_are(Ar.T, Cr.T, float(q) * Br @ Br.T, Rt)
        F = Pf @ Cr.T @ np.linalg.inv(Rt)
        out.append({"controller": LTI(Ar - Br @ K - F @ Cr, F, K, np.zeros((m, m))),
                    "reduced": LTI(Ar, Br, Cr, np.zeros((m, m))), "noise": float(q)})
    return out if np.ndim(noise) else out[0]


def closed_loop_step(plant, controller, theta_row, horizon: float = 100.0, dt: float = 0.05) -> dict:
    """Exact theta_b step response (unit step torques) of open and closed loop; :mod:`fmus.metrics` figures."""
    P = _plant_lti(plant)
    K = as_lti(controller)
    nk, m = K.nstates, P.B.shape[1]
    Acl = closed_loop_matrix(P, K)
    Bcl = np.vstack([P.B, np.zeros((nk, m))])
    row_cl = np.concatenate([np.asarray(theta_row, dtype=float), np.zeros(nk)])
    steps = int(round(horizon / dt))
    t = np.arange(steps + 1) * dt
    u = np.ones(m)

    def sim(A, B, row):
        n = A.shape[0]
        M = np.zeros((n + m, n + m))
        M[:n, :n], M[:n, n:] = A, B
        E = sla.expm(dt * M)
        Phi, gu = E[:n, :n], E[:n, n:] @ u
        x = np.zeros(n)
        y = np.empty(steps + 1)
        y[0] = 0.0
        for j in range(steps):
            x = Phi @ x + gu
            y[j + 1] = row @ x
        return y, float(row @ -np.linalg.solve(A, B @ u))

    yo, yo_inf = sim(P.A, P.B, np.asarray(theta_row, dtype=float))
    yc, yc_inf = sim(Acl, Bcl, row_cl)
    comp = comparison_metrics(t, yo, yc, yo_inf, yc_inf)
    return {"t": t, "open": yo, "closed": yc, "tail_ratio": comp["tail_ratio"],
            "deviation_ratio": comp["deviation_ratio"], "closed_response": response_metrics(t, yc, yc_inf),
            "open_response": response_metrics(t, yo, yo_inf)}


def evaluate(plant, controller, theta_row, theta_weight: float, input_weight: float, refined=None,
             horizon: float = 100.0, modal=None) -> dict:
    """Every figure of one candidate on ``plant`` (design mesh) and margins also on ``refined``.

    ``plant``: the design model (pH, dense); ``refined``: a :class:`ModalPlant` (or pH system) of a
    finer true plant, or None; ``modal``: the ModalPlant of ``plant`` if already built.
    """
    step = closed_loop_step(plant, controller, theta_row, horizon)
    out = {"step": step, "tail_ratio": step["tail_ratio"], "peak": step["closed_response"]["peak"],
           "settling_5": step["closed_response"]["settling_5"], "settling_2": step["closed_response"]["settling_2"],
           "cost": quadratic_cost(plant, controller, theta_row, theta_weight, input_weight)}
    out["margins"] = loop_margins(modal if modal is not None else plant, controller)
    out["margins_refined"] = loop_margins(refined, controller) if refined is not None else None
    return out


#: Margins are computed on dense modal forms up to this many design states (4N).
MARGIN_MAX_STATES = 800
#: Refined true plant of the margins: this many times the design mesh (capped by MARGIN_MAX_STATES).
DEFAULT_REFINE_FACTOR = 4
#: The hand-tuned static gain of the comparison (tuned for settling, not on the cost).
STATIC_COMPARISON_GAIN = 150.0
#: Process-noise scales tried for the LQGBT baseline (the one of lowest cost is kept).
LQGBT_NOISE_GRID = (1e-2, 1.0, 1e2, 1e4)


def refined_mesh(N: int, refine_factor: int = DEFAULT_REFINE_FACTOR):
    """(N of the refined true plant or None, note): factor x N, capped at MARGIN_MAX_STATES / 4."""
    cap = MARGIN_MAX_STATES // 4
    Nr = int(refine_factor) * int(N)
    if Nr > cap:
        if cap <= N:
            return None, (f"not computed: the refined mesh {Nr} exceeds the dense limit N = {cap} "
                          f"({MARGIN_MAX_STATES} states) of the margin computation")
        return cap, f"N = {cap} (capped from {Nr}: dense limit of the margin computation)"
    return Nr, f"N = {Nr} ({refine_factor} x the design mesh)"


def modal_plant(params):
    """:class:`ModalPlant` of the design model of ``params`` (via the O(N) structured model)."""
    return ModalPlant(assemble_plant(params).structured.dense())


def margins_on_meshes(params, controller, refine_factor: int = DEFAULT_REFINE_FACTOR, modal=None,
                      refined_modal=None) -> dict:
    """Margins of ``controller`` on the design mesh of ``params`` and on the refined true plant.

    Returns
    -------
    dict
        ``design`` and ``refined``: each ``{"N": .., **loop_margins}`` or ``{"N": .., "skipped": reason}``.
    """
    out = {}
    N = params.N
    if 4 * N > MARGIN_MAX_STATES:
        out["design"] = {"N": N, "skipped": f"not computed: 4N = {4 * N} design states exceed the dense limit "
                                             f"{MARGIN_MAX_STATES} of the margin computation"}
    else:
        mp = modal if modal is not None else modal_plant(params)
        out["design"] = {"N": N, **loop_margins(mp, controller)}
    Nr, note = refined_mesh(N, refine_factor)
    if Nr is None:
        out["refined"] = {"N": None, "skipped": note}
    else:
        mp = refined_modal if refined_modal is not None else modal_plant(params.with_updates(N=Nr))
        out["refined"] = {"N": Nr, "note": note, **loop_margins(mp, controller)}
    return out


def baseline_suite(plant, designs: dict, theta_weight: float, input_weight: float, order: int,
                   refine_factor: int = DEFAULT_REFINE_FACTOR, horizon: float = 100.0) -> list:
    """The comparison table: every design of ``designs`` (label -> controller) and the baselines.

    Adds static rate feedback (gain tuned on :func:`quadratic_cost`, and the hand-tuned
    ``STATIC_COMPARISON_GAIN``) and LQGBT of the same order (noise scale of lowest cost from
    ``LQGBT_NOISE_GRID``). Every row: ``label``, ``kind``, ``passive``, ``figures`` (of :func:`evaluate`
    without the time series), ``margins`` (:func:`margins_on_meshes`), ``step`` (t, closed).
    """
    s = plant.restricted
    row = plant.output_rows("restricted", ("theta_b",))[0]
    mp = modal_plant(plant.params) if 4 * plant.params.N <= MARGIN_MAX_STATES else None
    Nr, _ = refined_mesh(plant.params.N, refine_factor)
    mpr = modal_plant(plant.params.with_updates(N=Nr)) if Nr is not None else None
    m = s.ninputs
    cands = [(label, "design", c) for label, c in designs.items()]
    k, _ = tune_static_gain(s, row, theta_weight, input_weight)
    cands.append((f"static rate feedback, k = {k:.3g} (tuned on the cost)", "static", static_rate_feedback(k, m)))
    cands.append((f"static rate feedback, k = {STATIC_COMPARISON_GAIN:g} (hand-tuned)", "static",
                  static_rate_feedback(STATIC_COMPARISON_GAIN, m)))
    best = None
    try:
        variants = lqgbt_controller(s, order, row, theta_weight, input_weight, list(LQGBT_NOISE_GRID))
    except (np.linalg.LinAlgError, ValueError):       # a failed Riccati solve: no LQGBT row (reported absent)
        variants = []
    for v in variants:
        j = quadratic_cost(s, v["controller"], row, theta_weight, input_weight)
        if best is None or j < best[0]:
            best = (j, v["noise"], v["controller"])
    if best is not None:
        cands.append((f"LQGBT order {order} (pyMOR, noise scale {best[1]:g}), not passive", "lqgbt", best[2]))
    rows = []
    for label, kind, c in cands:
        ev = evaluate(s, c, row, theta_weight, input_weight, horizon=horizon, modal=mp) if mp is not None else \
            evaluate(s, c, row, theta_weight, input_weight, horizon=horizon)
        K = as_lti(c)
        pi = ev["margins"]["passivity_index"]
        rows.append({"label": label, "kind": kind, "order": K.nstates if kind != "static" else 0,
                     "passive": bool(pi["nu"] >= -1e-9 * max(1.0, abs(pi["nu"]))),
                     "figures": {k2: ev[k2] for k2 in ("tail_ratio", "peak", "settling_5", "settling_2", "cost")},
                     "margins": {"design": {"N": plant.params.N, **ev["margins"]},
                                 "refined": ({"N": Nr, **loop_margins(mpr, c)} if mpr is not None
                                             else {"N": None, "skipped": "refined mesh above the dense limit"})},
                     "step": {"t": ev["step"]["t"], "closed": ev["step"]["closed"], "open": ev["step"]["open"]}})
    return rows
