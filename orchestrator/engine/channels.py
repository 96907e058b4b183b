r"""Bond channels with a transport delay: delayed direct bonds and wave-variable bonds.

A bond joins port (u_a, y_a) of unit a to port (u_b, y_b) of unit b, power into
a unit being input x output (:mod:`orchestrator.spec.scenario`). Without a delay the
master sets :math:`u_a = s\,y_b + r_a`, :math:`u_b = -s\,y_a + r_b`. A delayed
bond (``delay = T = d h``, d whole steps) and a wave bond are *channels*: what
each side receives was sent d steps earlier and is held here, in a ring of the
last d sent values (initial history: the values sent at t = 0).

**Delayed direct bond.** Each side receives the other's output as it would
without the delay, from T earlier: :math:`u_{a,k} = s\,\hat y_{b,k-d} + r_a` with
:math:`\hat y_k = y(t_k)` for the explicit algorithms (jacobi, gauss-seidel) and
:math:`\hat y_k = \bar y_k = (y(t_k) + y(t_{k+1}))/2` for the implicit one (its
undelayed bond uses the step average). Such a channel is not passive: the
energy it puts into the units, :math:`h \sum (\bar y_a (u_a - r_a) + \bar y_b (u_b - r_b))`,
is no longer zero; it is the bond residual of the energy books and the
watchdog judges it.

**Wave bond** (``kind = "wave"``, impedance b). With :math:`\beta_a = b`,
:math:`\beta_b = 1/b` (b is in units of a's output per unit of a's input, so
:math:`\beta_j u_j` has the units of :math:`y_j`), the waves at end j of step k are

.. math:: a_{j,k} = \frac{\beta_j \tilde u_{j,k} + \bar y_{j,k}}{\sqrt{2\beta_j}}\ \text{(into the unit)},\qquad
          w_{j,k} = \frac{\beta_j \tilde u_{j,k} - \bar y_{j,k}}{\sqrt{2\beta_j}}\ \text{(into the line)},

:math:`\tilde u = u - r` the bonded part of the input, so that exactly
:math:`h\,\tilde u_{j,k} \bar y_{j,k} = \tfrac h2 (a_{j,k}^2 - w_{j,k}^2)`: the energy
into the unit is what arrives minus what it sends back. The line carries

.. math:: a_{b,k} = s\, w_{a,k-d},\qquad a_{a,k} = -s\, w_{b,k-d},

signs chosen so that with d = 0 the wave bond *is* the direct bond
(:math:`u_a = s y_b`, :math:`u_b = -s y_a`, for every b). The line stores the
waves in flight, :math:`E_{line} = \sum_{i=k-d+1}^{k} \tfrac{h_i}{2}(w_{a,i}^2 + w_{b,i}^2)`,
and the two ends plus the line then do no net work:
:math:`h(\tilde u_a \bar y_a + \tilde u_b \bar y_b) + \Delta E_{line} = 0` for every
delay: the channel is passive (lossless) whatever T.

Each end condition :math:`a_{j,k} = a^*_{j,k}` (the arriving wave) is the linear
interface equation :math:`\tilde u_j + \bar y_j/\beta_j = \sqrt{2/\beta_j}\, a^*_j`;
the implicit algorithm solves it with the other interface equations (exact to
rounding); the explicit ones use :math:`y(t_k)` for :math:`\bar y_j`, and the energy
this costs, :math:`\tfrac h2 (a_j^2 - a_j^{*2})` per end and step, is the wave bond's
residual in the books.

Everything a step needs is linear in the step's held inputs and outputs, so a
step costs one product for the values sent and one gather for the values
received (:class:`ChannelLine`).
"""
from __future__ import annotations

import math

import numpy as np

from orchestrator.spec.scenario import delay_steps

__all__ = ["ChannelLine", "LineBooks", "channel_bonds", "wave_betas"]


def channel_bonds(spec):
    """The bonds that are channels (a delay of at least one step), in the order of ``spec.bonds``."""
    return [b for b in spec.bonds if b.delay > 0.0]


def wave_betas(bond):
    """(beta_a, beta_b) of a wave bond: b at side a, 1/b at side b."""
    return float(bond.impedance), 1.0 / float(bond.impedance)


class ChannelLine:
    """The delay lines of a coupling's channel bonds (see the module docstring).

    Two columns per channel bond, the values sent by side a and by side b. Per
    macro step k the master calls :meth:`prepare` (the term the channels add to
    the held inputs, :attr:`D`) before the units step and :meth:`record` after.

    Parameters
    ----------
    coupling : orchestrator.engine.algorithms.Coupling
    h : float
        The (fixed) macro step; every channel's delay is a whole number of it.
    """

    def __init__(self, coupling, h: float):
        c = coupling
        self.c = c
        self.bonds = channel_bonds(c.spec)
        self.index = [c.spec.bonds.index(b) for b in self.bonds]      # positions among all bonds
        nb, nu, ny = len(self.bonds), c.nu, c.ny
        nv = 2 * nb
        self.h = float(h)
        self.steps = np.zeros(nv, dtype=int)
        self.wave = np.zeros(nv, dtype=bool)
        self.rows = np.zeros(nv, dtype=int)    # the unknown each column feeds (the *other* side's input)
        self.coef = np.zeros(nv)               # input += coef * value sent d steps earlier
        self.Cu = np.zeros((nv, nu))           # value sent = Cu (U - S) + C0 Y0 + C1 Y1
        self.C0 = np.zeros((nv, ny))
        self.C1 = np.zeros((nv, ny))
        self._start = []                       # (column, output index): the explicit algorithms' y(t_k)
        self._mid = []
        for i, b in enumerate(self.bonds):
            d = delay_steps(b.delay, self.h)
            if d is None:
                raise ValueError(f"bond {b.name}: delay {b.delay:g} s is not a multiple of the step {self.h:g} s")
            ca, cb = 2 * i, 2 * i + 1
            ia, oa, ib, ob = c.uidx[b.a_in], c.oidx[b.a_out], c.uidx[b.b_in], c.oidx[b.b_out]
            self.steps[[ca, cb]] = d
            self.rows[ca], self.rows[cb] = ib, ia     # what a sends drives b's input, and vice versa
            if b.kind == "wave":
                ba, bb = wave_betas(b)
                self.wave[[ca, cb]] = True
                for col, iu, oy, beta in ((ca, ia, oa, ba), (cb, ib, ob, bb)):
                    g = 1.0 / math.sqrt(2.0 * beta)
                    self.Cu[col, iu] = beta * g
                    self.C0[col, oy] = self.C1[col, oy] = -0.5 * g
                # a_b = s w_a: u_b~ = sqrt(2/beta_b) s w_a - y_b/beta_b; a_a = -s w_b
                self.coef[ca] = b.sign * math.sqrt(2.0 / bb)
                self.coef[cb] = -b.sign * math.sqrt(2.0 / ba)
            else:
                self._start += [(ca, oa), (cb, ob)]
                self.coef[ca] = -b.sign       # u_b = -s y_a(earlier)
                self.coef[cb] = b.sign        # u_a = s y_b(earlier)
        self.dmax = int(self.steps.max(initial=0))
        self.L = self.dmax + 1
        self.ring = np.zeros((self.L, nv))
        self.cols = np.arange(nv)
        self.k = 0
        self.D = np.zeros(nu)
        self.v0 = np.zeros(nv)
        self.midpoint = False
        self._pair = None
        self.configure(False)

    def configure(self, midpoint: bool) -> None:
        """Direct channels send y(t_k) (explicit algorithms) or the step average (``midpoint``: implicit)."""
        self.midpoint = bool(midpoint)
        for col, oy in self._start:
            self.C0[col, :] = 0.0
            self.C1[col, :] = 0.0
            if self.midpoint:
                self.C0[col, oy] = self.C1[col, oy] = 0.5
            else:
                self.C0[col, oy] = 1.0
        nu = self.c.nu
        # the value sent, from the contiguous pair of step vectors [U_prev, Y0, U, Y1]
        self._pair = np.hstack([np.zeros((len(self.cols), nu)), self.C0, self.Cu, self.C1])

    # ------------------------------------------------------------ the line
    def initialize(self, Y0, S) -> None:
        """Fill the history with the values sent at t = 0 (outputs Y0; wave ends as if directly bonded)."""
        c = self.c
        Ut = np.zeros(c.nu)                  # bonded part of the inputs of the direct interconnection at t = 0
        for b in self.bonds:
            Ut[c.uidx[b.a_in]] = b.sign * Y0[c.oidx[b.b_out]]
            Ut[c.uidx[b.b_in]] = -b.sign * Y0[c.oidx[b.a_out]]
        self.v0 = self.Cu @ Ut + (self.C0 + self.C1) @ Y0
        self.ring[:] = self.v0
        self.k = 0
        self.prepare()

    def prepare(self) -> np.ndarray:
        """:attr:`D`: what the channels add to the held inputs of step k (values sent d steps earlier)."""
        got = self.ring[(self.k - self.steps) % self.L, self.cols]
        self.D[self.rows] = self.coef * got
        return self.D

    def record(self, U, Y0, Y1, S, pair=None) -> None:
        """Store the values sent over step k (held inputs U, sources S on them, outputs Y0 -> Y1); k += 1."""
        if pair is not None:
            v = self._pair @ pair - self.Cu @ S
        else:
            v = self.Cu @ (U - S) + self.C0 @ Y0 + self.C1 @ Y1
        self.ring[self.k % self.L] = v
        self.k += 1

    # ------------------------------------------------------------ energy books
    def sent(self, U, Y0, Y1, S) -> np.ndarray:
        """Values sent over many steps (rows): shape (steps, 2 x channel bonds)."""
        return (U - S) @ self.Cu.T + Y0 @ self.C0.T + Y1 @ self.C1.T

    def stored0(self) -> np.ndarray:
        """Energy in flight at t = 0 per channel bond (wave bonds; 0 for direct ones)."""
        e = np.where(self.wave, 0.5 * self.h * self.steps * self.v0 ** 2, 0.0)
        return e[0::2] + e[1::2]

    def describe(self) -> dict:
        """bond name -> kind, delay, steps, impedance (for energy.json)."""
        out = {}
        for i, b in enumerate(self.bonds):
            out[b.name] = {"kind": b.kind, "delay": b.delay, "delay_steps": int(self.steps[2 * i]),
                           "impedance": b.impedance}
        return out


class LineBooks:
    """The energy in flight on the wave channels, booked a block of steps at a time (the energy monitor's part).

    Per wave bond and step, :math:`\\Delta E_{line,k} = \\tfrac{h_k}{2}(w_{a,k}^2 + w_{b,k}^2)
    - \\tfrac{h_{k-d}}{2}(w_{a,k-d}^2 + w_{b,k-d}^2)` (what was sent minus what arrived);
    direct channels store nothing the books can name (their effect is all in the bond residual).
    """

    def __init__(self, line: ChannelLine, nbonds: int):
        self.line = line
        self.nb = nbonds
        d = line.dmax
        self.tail_v = np.tile(line.v0, (d, 1))              # the last d values sent (oldest first)
        self.tail_h = np.full(d, line.h)
        self.E0 = float(line.stored0().sum())
        self.E = self.E0
        self.per_bond = np.zeros(nbonds)           # energy in flight per bond (all bonds; 0 unless wave)
        self.per_bond[line.index] = line.stored0()

    def block(self, U, Y0, Y1, S, h) -> tuple:
        """(change of the line energy per step and bond (n, all bonds), line energy after each step (n))."""
        ln = self.line
        n = len(U)
        h = np.broadcast_to(np.asarray(h, dtype=float), (n,))
        V = ln.sent(U, Y0, Y1, S)
        allv = np.vstack([self.tail_v, V])
        allh = np.concatenate([self.tail_h, h])
        d = ln.dmax
        dE = np.zeros((n, self.nb))
        for col in np.flatnonzero(ln.wave):
            dc = ln.steps[col]
            new = 0.5 * h * V[:, col] ** 2
            old = 0.5 * allh[d - dc:d - dc + n] * allv[d - dc:d - dc + n, col] ** 2
            dE[:, ln.index[col // 2]] += new - old
        if d:
            self.tail_v = allv[-d:].copy()
            self.tail_h = allh[-d:].copy()
        E = self.E + np.cumsum(dE.sum(axis=1))
        if n:
            self.E = float(E[-1])
            self.per_bond += dE.sum(axis=0)
        return dE, E
