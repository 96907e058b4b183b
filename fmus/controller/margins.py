r"""Robustness margins of a plant-controller loop (docs/design_report.md#margins).

The loop: plant :math:`P(s) = C (sI - A)^{-1} B` (torques -> collocated outputs y), controller
:math:`K(s) = C_k (sI - A_k)^{-1} B_k + D_k` (y -> u_c), plant input = -u_c. Broken at the plant
input the loop transfer is :math:`L = K P`, with sensitivity :math:`S = (I + L)^{-1}` and
complementary sensitivity :math:`T = L S`. Every margin is a number about the continuous-time loop:

* **input delay margin** :math:`\tau^*`: the smallest common delay :math:`e^{-s\tau}` on all
  actuators that destabilises. :math:`\det(I + e^{-j\omega\tau} L(j\omega)) = 0` iff L has the
  eigenvalue :math:`\lambda = -e^{j\omega\tau}`; so at each frequency where an eigenvalue of
  :math:`L(j\omega)` crosses the unit circle, :math:`\omega\tau = (\arg\lambda - \pi) \bmod 2\pi`, and
  :math:`\tau^*` is the smallest such :math:`\tau`;
* **per-channel gain margins**: actuator i multiplied by g, the others exact.
  :math:`\det(I + L G) = \det(I + L)(1 + (g - 1) T_{ii})`, so the loop crosses the imaginary axis
  where :math:`T_{ii}(j\omega)` is real, at :math:`g = 1 - 1/T_{ii}(j\omega)`; the margin is the
  interval (largest such g below 1, smallest above 1);
* **simultaneous gain margin**: all actuators times g: where an eigenvalue of L is real negative,
  :math:`g = -1/\lambda`;
* **disk margins** (balanced, skew 0; Blight, Bates and Seiler): loop at a time
  :math:`\alpha_i = 1/\sup_\omega |T_{ii} - \tfrac12|` and multiloop with a full complex block,
  :math:`\alpha = 1/\sup_\omega \bar\sigma(S - \tfrac12 I)` (a lower bound of the diagonal,
  structured multiloop disk margin). A disk margin :math:`\alpha < 2` guarantees stability for
  simultaneous gain and phase variations in the disk with gain range
  :math:`[(1 - \alpha/2)/(1 + \alpha/2), (1 + \alpha/2)/(1 - \alpha/2)]` and phase
  :math:`\pm 2\arctan(\alpha/2)`;
* **decay rate**: :math:`-\max \operatorname{Re} \lambda(A_{cl})`;
* **passivity index of the controller** (frequency domain, on the same grid): the input
  feed-forward index :math:`\nu = \tfrac12 \min_\omega \lambda_{\min}(K + K^H)` (> 0: excess,
  < 0: shortage of passivity; 0 for a passive, strictly proper controller) and the output
  feedback index :math:`\rho = \tfrac12 \min_\omega \lambda_{\min}(K^{-1} + K^{-H})` (> 0: output
  strictly passive).

The frequency responses are evaluated in modal form (plant similar to the nearly normal
:math:`L_Q^T (J - R) L_Q`, :math:`Q = L_Q L_Q^T`, diagonalised once), on a grid that is log-spaced
plus clusters around every lightly damped pole of plant, controller and closed loop; crossings
are bracketed on the grid and refined by Brent's method. numpy/scipy only.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

__all__ = ["LTI", "as_lti", "ModalPlant", "loop_margins", "closed_loop_matrix", "static_gain"]


@dataclass(frozen=True)
class LTI:
    """A state-space system (A, B, C, D); ``A`` may be 0 x 0 (a static gain D)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray

    @property
    def nstates(self) -> int:
        return self.A.shape[0]

    def _modal(self):
        cache = self.__dict__.get("_modal_cache")
        if cache is None:
            lam, V = np.linalg.eig(self.A)
            cache = (lam, self.C @ V, np.linalg.solve(V, self.B)) if np.linalg.cond(V) < 1e8 else False
            object.__setattr__(self, "_modal_cache", cache)
        return cache or None

    def freq(self, w) -> np.ndarray:
        """Frequency response at j w for an array of w: shape (len(w), p, m)."""
        w = np.atleast_1d(np.asarray(w, dtype=float))
        out = np.empty((w.size,) + self.D.shape, dtype=complex)
        n = self.nstates
        if n == 0:
            out[:] = self.D
            return out
        lam, V = np.linalg.eig(self.A)
        if np.linalg.cond(V) < 1e8:
            CV = self.C @ V
            VB = np.linalg.solve(V, self.B)
            for i, x in enumerate(w):
                out[i] = (CV / (1j * x - lam)) @ VB + self.D
        else:
            I = np.eye(n)
            for i, x in enumerate(w):
                out[i] = self.C @ np.linalg.solve(1j * x * I - self.A, self.B) + self.D
        return out


def as_lti(system) -> LTI:
    """An :class:`LTI` from an LTI, a pH system (A, B, C = B^T Q) or a controller object with ``lti``."""
    if isinstance(system, LTI):
        return system
    if hasattr(system, "lti"):
        return system.lti
    d = system.dense() if hasattr(system, "dense") else system
    A, B, C = (np.asarray(M, dtype=float) for M in (d.A, d.B, d.C))
    return LTI(A, B, C, np.zeros((C.shape[0], B.shape[1])))


def static_gain(k, m: int) -> LTI:
    """The static controller u_c = k y (k a scalar or an m x m matrix)."""
    K = np.asarray(k, dtype=float)
    K = K * np.eye(m) if K.ndim == 0 else K
    return LTI(np.zeros((0, 0)), np.zeros((0, m)), np.zeros((m, 0)), K)


class ModalPlant:
    r"""A pH plant diagonalised once: :math:`P(j\omega)` in O(n m^2) per frequency.

    With :math:`Q = L L^T` (Cholesky) the plant is similar to :math:`\tilde A = L^T (J - R) L`,
    :math:`\tilde B = L^T B`, :math:`\tilde C = \tilde B^T`: skew plus a small symmetric part, so
    its eigenvector matrix is well conditioned (about 1.02 for the beam).
    """

    def __init__(self, system):
        s = system.dense() if hasattr(system, "dense") else system
        J, R, Q, B = (np.asarray(M, dtype=float) for M in (s.J, s.R, s.Q, s.B))
        Lq = np.linalg.cholesky(0.5 * (Q + Q.T))
        At = Lq.T @ (J - R) @ Lq
        Bt = Lq.T @ B
        self.lam, V = np.linalg.eig(At)
        self.cond = float(np.linalg.cond(V))
        self.CV = Bt.T @ V
        self.VB = np.linalg.solve(V, Bt)
        self.lti = LTI(At, Bt, Bt.T, np.zeros((B.shape[1], B.shape[1])))
        self.nstates = At.shape[0]
        self.ninputs = B.shape[1]

    def freq(self, w, chunk: int = 256) -> np.ndarray:
        w = np.atleast_1d(np.asarray(w, dtype=float))
        out = np.empty((w.size, self.ninputs, self.ninputs), dtype=complex)
        for i in range(0, w.size, chunk):
            d = 1.0 / (1j * w[i:i + chunk, None] - self.lam[None, :])          # (k, n)
            out[i:i + chunk] = np.einsum("pn,kn,nm->kpm", self.CV, d, self.VB, optimize=True)
        return out


def closed_loop_matrix(plant: LTI, ctrl: LTI) -> np.ndarray:
    """A of the loop u = -(C_k z + D_k y), y = C x (states [x; z])."""
    A, B, C = plant.A, plant.B, plant.C
    Ak, Bk, Ck, Dk = ctrl.A, ctrl.B, ctrl.C, ctrl.D
    top = np.hstack([A - B @ Dk @ C, -B @ Ck])
    if ctrl.nstates == 0:
        return top
    return np.vstack([top, np.hstack([Bk @ C, Ak])])


def _poles_grid(lams, w_lo, w_hi, per_pole=24):
    """Frequencies clustered around the lightly damped poles ``lams`` (upper half plane)."""
    pts = []
    for lam in lams:
        wk = abs(lam.imag)
        if wk <= 0 or not (w_lo <= wk <= w_hi):
            continue
        d = max(abs(lam.real), 1e-14 * wk)
        offs = np.geomspace(d * 0.2, max(0.5 * wk, d * 0.3), per_pole)
        pts.append(wk + offs)
        pts.append(wk - offs[offs < wk])
        if abs(lam.real) > 1e-9 * wk:
            pts.append([wk])
    return np.concatenate(pts) if pts else np.zeros(0)


def frequency_grid(*pole_sets, w_lo=1e-3, w_hi=None, n_log=400) -> np.ndarray:
    """Log grid plus clusters around every pole of the given sets (sorted, unique, > 0)."""
    allp = np.concatenate([np.asarray(p, dtype=complex).ravel() for p in pole_sets if len(p)])
    if w_hi is None:
        w_hi = 10.0 * max(1.0, float(np.abs(allp).max()) if allp.size else 1.0)
    g = np.concatenate([np.geomspace(w_lo, w_hi, n_log), _poles_grid(allp[allp.imag >= 0], w_lo, w_hi)])
    g = np.unique(g[(g > 0) & np.isfinite(g)])
    return g


def _refine(fun, a, b, fa, fb):
    try:
        return brentq(fun, a, b, xtol=1e-14 * max(1.0, b), rtol=1e-11, maxiter=100)
    except (ValueError, RuntimeError):
        return a if abs(fa) < abs(fb) else b


#: A destabilising gain beyond this is reported as infinite (it is within rounding of |T_ii| = 1).
GAIN_INFINITE = 1e8


def _tii_gain(L, ch):
    t = (L @ np.linalg.inv(np.eye(L.shape[0]) + L))[ch, ch].real
    return 1.0 - 1.0 / t if t else np.inf


def _extreme_crossings(f, w, estimate, fun, value, rel=1.5):
    """Refined gains at the sign changes of f that can be the smallest above 1 or the largest below 1.

    Grid estimates are sorted; brackets are refined (Brent) in order of closeness to 1 on a log
    scale until the estimates are further than ``rel`` times the best refined value.
    """
    brackets = np.flatnonzero(np.sign(f[:-1]) * np.sign(f[1:]) < 0)
    if brackets.size == 0:
        return []
    est = np.array([min(estimate(i), estimate(i + 1), key=lambda g: abs(np.log(abs(g))) if np.isfinite(g) and g
                        else np.inf) for i in brackets])
    out = []
    for side in (1, -1):                  # above 1, below 1
        cand = [(abs(np.log(g)), j) for j, g in enumerate(est) if np.isfinite(g) and g > 0 and (g > 1) == (side > 0)]
        best = None
        for d, j in sorted(cand):
            if best is not None and d > rel * best:
                break
            i = brackets[j]
            x = _refine(fun, w[i], w[i + 1], f[i], f[i + 1])
            g = value(x)
            if np.isfinite(g) and g > 0:
                out.append(float(g))
                dd = abs(np.log(g))
                best = dd if best is None else min(best, dd)
    return out


def loop_margins(plant, controller, *, grid=None, closed_loop_eigenvalues=None) -> dict:
    r"""All margins of the loop of ``plant`` (pH system or :class:`ModalPlant`) and ``controller``.

    Parameters
    ----------
    plant : PHSystem, ModalPlant
        Torques -> collocated outputs (the design model of a mesh).
    controller : PHSystem, LTI or object with ``lti``
        y -> u_c; plant input = -u_c.
    grid : array, optional
        Frequencies [rad/s]; default :func:`frequency_grid` of all poles involved.

    Returns
    -------
    dict
        ``delay_margin`` [s] (None: no crossing, infinite) and its ``delay_margin_frequency``,
        ``gain_margins`` (per channel: ``[low, high]``; ``high`` None = infinite, ``low`` 0 = down
        to zero), ``simultaneous_gain_margin`` ``[low, high]``, ``disk_margin`` (multiloop,
        full block) with its gain and phase ranges, ``disk_margins_loop`` (per channel),
        ``decay_rate`` (= -max Re of the closed loop), ``closed_loop_max_real_part``,
        ``passivity_index`` (``nu``, ``rho``, ``kind``, ``strict``), ``grid_points``.
    """
    mp = plant if isinstance(plant, ModalPlant) else ModalPlant(plant)
    K = as_lti(controller)
    m = mp.ninputs
    if closed_loop_eigenvalues is None:
        closed_loop_eigenvalues = np.linalg.eigvals(closed_loop_matrix(mp.lti, K))
    lam_cl = np.asarray(closed_loop_eigenvalues)
    maxre = float(lam_cl.real.max())
    ctrl_poles = np.linalg.eigvals(K.A) if K.nstates else np.zeros(0)
    if grid is None:
        grid = frequency_grid(mp.lam, ctrl_poles, lam_cl)
    w = np.asarray(grid, dtype=float)
    Pw = mp.freq(w)
    Kw = K.freq(w)

    kmod = K._modal() if K.nstates else None

    def loop(x):
        P = (mp.CV * (1.0 / (1j * x - mp.lam))) @ mp.VB
        if K.nstates == 0:
            Kx = K.D
        elif kmod is not None:
            Kx = (kmod[1] * (1.0 / (1j * x - kmod[0]))) @ kmod[2] + K.D
        else:
            Kx = K.freq([x])[0]
        return Kx @ P

    Lw = Kw @ Pw
    I = np.eye(m)
    Sw = np.linalg.inv(I + Lw)
    Tw = Lw @ Sw
    out = {"closed_loop_max_real_part": maxre, "decay_rate": -maxre, "grid_points": int(w.size),
           "stable": bool(maxre < 0)}

    # ---- delay margin: eigenvalues of L crossing the unit circle
    def f_unit(x):
        return float(np.prod(np.abs(np.linalg.eigvals(loop(x))) - 1.0))

    ev = np.linalg.eigvals(Lw)
    fu = np.prod(np.abs(ev) - 1.0, axis=1)
    def tau_at(x, lam):
        lk = lam[np.argmin(np.abs(np.abs(lam) - 1.0))]
        return float(np.mod(np.angle(lk) - np.pi, 2 * np.pi) / x)

    brackets = np.flatnonzero(np.sign(fu[:-1]) * np.sign(fu[1:]) < 0)
    est = [min(tau_at(w[i], ev[i]), tau_at(w[i + 1], ev[i + 1])) for i in brackets]
    taus = []
    for j in np.argsort(est):
        if taus and est[j] > 1.5 * min(taus)[0]:
            break                      # grid estimates are within a few % of the refined values
        i = brackets[j]
        x = _refine(f_unit, w[i], w[i + 1], fu[i], fu[i + 1])
        taus.append((tau_at(x, np.linalg.eigvals(loop(x))), x))
    if maxre >= 0:
        out["delay_margin"], out["delay_margin_frequency"] = 0.0, None
    elif taus:
        t, x = min(taus)
        out["delay_margin"], out["delay_margin_frequency"] = float(t), float(x)
    else:
        out["delay_margin"], out["delay_margin_frequency"] = None, None

    # ---- per-channel gain margins and loop-at-a-time disk margins
    gms, dls = [], []
    K0 = K.freq([0.0])[0]
    P0 = mp.freq([0.0])[0]
    L0 = K0 @ P0
    T0 = L0 @ np.linalg.inv(I + L0)
    for ch in range(m):
        tii = Tw[:, ch, ch]

        def f_im(x, ch=ch):
            L = loop(x)
            return float((L @ np.linalg.inv(I + L))[ch, ch].imag)

        gs = [1.0 - 1.0 / T0[ch, ch].real] if abs(T0[ch, ch].real) > 1e-300 else []
        im = tii.imag
        gs += _extreme_crossings(im, w, lambda i: 1.0 - 1.0 / tii[i].real if tii[i].real else np.inf, f_im,
                                 lambda x, ch=ch: _tii_gain(loop(x), ch))
        gs = np.array(gs)
        hi = gs[gs > 1.0]
        lo = gs[(gs < 1.0) & (gs >= 0.0)]
        gms.append([float(lo.max()) if lo.size else 0.0,
                    float(hi.min()) if hi.size and hi.min() < GAIN_INFINITE else None])
        dls.append(float(1.0 / np.abs(tii - 0.5).max()))
    if maxre >= 0:
        gms = [[1.0, 1.0] for _ in range(m)]
    out["gain_margins"] = gms
    out["disk_margins_loop"] = dls

    # ---- simultaneous gain margin: eigenvalues of L on the negative real axis
    def f_real(x):
        return float(np.prod(np.linalg.eigvals(loop(x)).imag))

    fr = np.prod(ev.imag, axis=1)
    gs = [-1.0 / l.real for l in np.linalg.eigvals(L0) if l.real < 0]

    def g_real(lam):
        lk = lam[np.argmin(np.abs(lam.imag))]
        return -1.0 / lk.real if lk.real < 0 else np.inf

    gs += _extreme_crossings(fr, w, lambda i: g_real(ev[i]), f_real, lambda x: g_real(np.linalg.eigvals(loop(x))))
    gs = np.array(gs)
    hi, lo = gs[gs > 1.0], gs[gs < 1.0]
    out["simultaneous_gain_margin"] = ([1.0, 1.0] if maxre >= 0 else
                                       [float(lo.max()) if lo.size else 0.0,
                                        float(hi.min()) if hi.size and hi.min() < GAIN_INFINITE else None])

    # ---- multiloop disk margin (full complex block)
    smax = np.linalg.svd(Sw - 0.5 * I, compute_uv=False)[:, 0]
    s0 = np.linalg.norm(np.linalg.inv(I + L0) - 0.5 * I, 2)
    alpha = 0.0 if maxre >= 0 else float(1.0 / max(smax.max(), s0))
    out["disk_margin"] = alpha
    out["disk_margin_frequency"] = float(w[int(np.argmax(smax))])
    if 0 < alpha < 2:
        out["disk_gain_range"] = [(1 - alpha / 2) / (1 + alpha / 2), (1 + alpha / 2) / (1 - alpha / 2)]
        out["disk_phase_margin_deg"] = float(np.degrees(2 * np.arctan(alpha / 2)))
    else:
        out["disk_gain_range"] = [0.0, None] if alpha >= 2 else [1.0, 1.0]
        out["disk_phase_margin_deg"] = 90.0 if alpha >= 2 else 0.0

    # ---- passivity index of the controller
    KwH = np.conj(np.swapaxes(Kw, 1, 2))
    nu = float(np.linalg.eigvalsh(0.5 * (Kw + KwH))[:, 0].min())
    nu = min(nu, float(np.linalg.eigvalsh(0.5 * (K.D + K.D.T))[0]))    # w -> inf: K -> D
    try:
        Ki = np.linalg.inv(Kw)
        rho = float(np.linalg.eigvalsh(0.5 * (Ki + np.conj(np.swapaxes(Ki, 1, 2))))[:, 0].min())
    except np.linalg.LinAlgError:
        rho = None
    scale = max(1e-300, float(np.abs(Kw).max()))
    kind = "excess" if nu > 1e-9 * scale else ("shortage" if nu < -1e-9 * scale else "passive (nu = 0)")
    out["passivity_index"] = {"nu": nu, "rho": rho, "kind": kind,
                              "strict": bool(rho is not None and rho > 1e-9 and nu >= -1e-9 * scale)}
    return out
