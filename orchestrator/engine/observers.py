r"""Observers of a run: a CSV recorder and the energy monitor.

Both receive the complete macro steps a block at a time,
``block(k, t1, h, U, Y0, Y1, last)`` with one row per step (libcosim's observer
interface, plus the held inputs and the outputs before and after each step),
from a :class:`StepBuffer` that copies three rows per step and nothing more.

Energy monitor, per step of size h with held inputs and averaged outputs
:math:`\bar y = (y(t_k) + y(t_{k+1}))/2`:

* bond residual :math:`\Delta E = h(\bar y_a u_a + \bar y_b u_b) - h(\bar y_a r_a + \bar y_b r_b)`:
  the energy the bond created (what libcosim's ECCO algorithm measures as a
  power residual); zero for the implicit coupling;
* external supply :math:`E_{ext} = \sum h\, \bar y_{conj}\, r` over the sources;
* constraint work :math:`h\,\sigma \sum u_c \bar y_c` (sigma: the port's power sign);
* per unit H, E_in, E_diss (from the units' own outputs), and the total balance
  :math:`\sum (H - H_0) + (E_{line} - E_{line,0}) + \sum E_{diss} - E_{ext}`, which equals the sum of the
  bond residuals and the constraint work;
* channels (:mod:`orchestrator.engine.channels`): a wave bond's line stores the waves in
  flight, :math:`E_{line}`; its residual is the port energy plus the change of
  :math:`E_{line}` (zero when the end conditions are met, as with the implicit
  algorithm). A delayed direct bond stores nothing the books can name: what it
  holds and creates is all in its residual;
* a unit's own external supply ``E_ext`` (an output of the unit, e.g. the
  actuator-gain error of the beam, :math:`\sum h (g_i - 1)\tau_i \bar y_i`) counts
  as supplied from outside, like the sources.
"""
from __future__ import annotations

import sys

import numpy as np

from orchestrator.engine.channels import LineBooks
from orchestrator.spec.scenario import Port
from orchestrator.spec.settings import WatchdogSettings
from orchestrator.store.csv import CsvWriter
from orchestrator.store.files import write_json_atomic

ENERGY_VARS = ("H", "E_in", "E_diss")
#: Columns of the energy history (energy_history.csv): one row per macro step.
HISTORY_COLUMNS = ("time", "H", "E_ext", "E_diss", "bond_residual", "total_residual", "E_line")


#: The watchdog decides on blocks of WATCHDOG_BLOCK steps (the first block, and every block once a step has
#: exceeded the tolerance), of WATCHDOG_QUIET_BLOCK steps while the energy created stayed within the tolerance
#: at every step so far. A run that must stop ends at most one block after the step that stops it (that step
#: and its time are the ones reported).
WATCHDOG_BLOCK, WATCHDOG_QUIET_BLOCK = 50, 500

def bond_energy(coupling, U, Y0, Y1, h, S):
    r"""Energy each bond created over one or many steps (rows), and the energy it transmitted.

    .. math:: \Delta E_i = h\,[\bar y_a (u_a - r_a) + \bar y_b (u_b - r_b)],\qquad
              E^{lvl}_i = h \max(|\bar y_a u_a|, |\bar y_b u_b|)

    with :math:`\bar y = (y(t_k) + y(t_{k+1}))/2`, the held inputs u and the
    sources r on them (``S``: the sources on every unknown input). Zero for an
    energy-exact coupling; libcosim's ECCO measures the same power residual.

    Returns
    -------
    dE, level : ndarray
        Shape ``(..., number of bonds)``.
    """
    (ia, oa), (ib, ob) = coupling.bond_a, coupling.bond_b
    Ybar = 0.5 * (Y0 + Y1)
    ya, yb = Ybar[..., oa], Ybar[..., ob]
    ua, ub = U[..., ia], U[..., ib]
    h = np.asarray(h)[..., None] if np.ndim(h) else h
    dE = h * (ya * (ua - S[..., ia]) + yb * (ub - S[..., ib]))
    level = h * np.maximum(np.abs(ya * ua), np.abs(yb * ub))
    return dE, level


class WatchdogStop(RuntimeError):
    """The energy watchdog ended the run: the coupling created too much energy (message names bond and time)."""

    def __init__(self, message, time):
        super().__init__(message)
        self.time = time


class EnergyWatchdog:
    r"""Checks the energy the coupling created against a tolerance, step by step.

    At every step k (time :math:`t_k`) the energy created so far by bond i,
    :math:`R_i(t_k) = \sum_{j \le k} \Delta E_{i,j}`, and by all bonds,
    :math:`R(t_k) = \sum_i R_i(t_k)`, are compared with

    .. math:: E_{allowed}(t_k) = \mathrm{tol}\; S(t_k) + E_{floor},\qquad
              S(t_k) = \textstyle\sum_u |H_u(0)| + \max_{j \le k} |E_{ext}(t_j)|

    (S: the energy scale of the system, its initial energy plus the largest net
    supply of the sources so far: by passivity it bounds what the units can store
    or dissipate; stored and dissipated energy are not used because they grow with
    the energy the coupling creates). The first step where :math:`|R_i| > E_{allowed}` gives a
    warning (printed once, recorded); with policy ``stop`` the run ends at the
    first step where :math:`|R_i| > \mathrm{stop\_factor}\, E_{allowed}`.
    A non-finite residual always counts as a violation.
    """

    def __init__(self, settings: WatchdogSettings, bond_names, stream=None):
        self.s = settings
        self.names = list(bond_names) + ["all bonds"]
        self.stream = stream if stream is not None else sys.stderr
        self.first_violation = None
        self.stop = None
        self.max_ratio = 0.0
        self.max_ratio_at = None

    @property
    def active(self) -> bool:
        return self.s.policy != "off"

    def _event(self, t, j, row, S, ratio):
        allowed = self.s.tolerance * S + self.s.floor
        e = {"time": float(t), "bond": self.names[j], "energy_created": float(row[j]), "allowed": float(allowed),
             "energy_scale": float(S), "ratio": float(ratio)}
        if j == len(self.names) - 1 and len(self.names) > 1:  # the total: name the bond that contributes most
            i = int(np.abs(row[:-1]).argmax())
            e["largest_bond"], e["largest_bond_energy"] = self.names[i], float(row[i])
        return e

    @staticmethod
    def _where(e):
        if "largest_bond" in e:
            return f"all bonds together (most on bond {e['largest_bond']}: {e['largest_bond_energy']:.3e} J)"
        return f"bond {e['bond']}"

    def check(self, t1, cum, scale):
        """``t1``: step end times (n); ``cum``: created energy per bond and total (n, nb + 1); ``scale``: S (n)."""
        if not self.active or not len(t1):
            return
        allowed = self.s.tolerance * scale + self.s.floor
        with np.errstate(invalid="ignore", over="ignore"):
            ratio = np.abs(cum) / allowed[:, None]
        ratio[~np.isfinite(ratio)] = np.inf
        worst = ratio.argmax(axis=1)
        rmax = ratio[np.arange(len(t1)), worst]
        k = int(rmax.argmax())
        if rmax[k] > self.max_ratio:
            self.max_ratio = float(rmax[k])
            self.max_ratio_at = self._event(t1[k], worst[k], cum[k], scale[k], rmax[k])
        if self.first_violation is None:
            over = np.flatnonzero(rmax > 1.0)
            if over.size:
                i = int(over[0])
                self.first_violation = e = self._event(t1[i], worst[i], cum[i], scale[i], rmax[i])
                print(f"warning: energy watchdog: the coupling created {e['energy_created']:.3e} J on "
                      f"{self._where(e)} by t = {e['time']:.10g} s, more than "
                      f"the tolerance {self.s.tolerance:g} x energy scale {e['energy_scale']:.3e} J "
                      f"(+ {self.s.floor:g} J); the results are not trustworthy"
                      + (f" (the run stops at {self.s.stop_factor:g} x the tolerance)" if self.s.policy == "stop" else ""),
                      file=self.stream, flush=True)
        if self.s.policy == "stop":
            over = np.flatnonzero(rmax > self.s.stop_factor)
            if over.size:
                i = int(over[0])
                self.stop = e = self._event(t1[i], worst[i], cum[i], scale[i], rmax[i])
                raise WatchdogStop(
                    f"energy watchdog: the coupling created {e['energy_created']:.3e} J on "
                    f"{self._where(e)} by t = {e['time']:.10g} s, "
                    f"{e['ratio']:.3g} x the allowed {e['allowed']:.3e} J (tolerance {self.s.tolerance:g} x energy "
                    f"scale {e['energy_scale']:.3e} J + {self.s.floor:g} J; policy 'stop' at {self.s.stop_factor:g} x); "
                    "the coupling is unstable or too coarse at this step (use a smaller step, --algorithm implicit, "
                    "--step-control energy, or --watchdog warn to finish anyway)", e["time"])

    def report(self) -> dict:
        status = "off" if not self.active else ("stopped" if self.stop else
                                                 ("warned" if self.first_violation else "ok"))
        return {"policy": self.s.policy, "tolerance": self.s.tolerance, "floor": self.s.floor,
                "stop_factor": self.s.stop_factor, "status": status,
                "trustworthy": None if not self.active else self.first_violation is None,
                "first_violation": self.first_violation, "stop": self.stop, "max_ratio": self.max_ratio,
                "max_ratio_at": self.max_ratio_at}


class Recorder:
    """Time series of chosen variables, written to CSV by whole rows as the run goes.

    The values come from the coupling's watched vector Z (read in the same FMI
    call as the coupled outputs); rows are written every ``chunk`` samples, on
    :meth:`flush` and on :meth:`close` through :class:`orchestrator.store.csv.CsvWriter`
    (the file always ends with a complete row, even on a full disk), so a
    stopped run keeps everything it computed. Memory: O(chunk).
    """

    def __init__(self, path: str, coupling, ports, every: int = 1, chunk: int = 500):

        self.path = path
        self.c = coupling
        self.ports = list(ports)
        self.idx = np.array([coupling.widx[p] for p in self.ports], dtype=int)
        self.every = max(1, int(every))
        self._w = CsvWriter(path, ["time"] + [str(p) for p in self.ports], chunk=chunk)
        self.last_time = None

    @property
    def rows(self) -> int:
        return self._w.rows

    def sample(self, t: float) -> None:
        self._w.append_taken(t, self.c.Z, self.idx)
        self.last_time = t

    def block(self, k, t1, h, U, Y0, Y1, last: bool = False):
        """Many steps at once (rows; see :class:`StepBuffer`): their rows go to the CSV's chunk."""
        if self.every == 1:
            sel = slice(None)
        else:
            sel = (k + 1) % self.every == 0
            if last:
                sel[-1] = True
            if not sel.any():
                return
        rows = np.empty((len(t1[sel]), 1 + len(self.idx)))
        rows[:, 0] = t1[sel]
        rows[:, 1:] = Y1[sel][:, self.idx]
        self._w.append_rows(rows)
        self.last_time = float(rows[-1, 0])

    def flush(self):
        self._w.flush()

    def close(self):
        self._w.close()


class EnergyMonitor:
    """Per-bond energy residuals, external supply, constraint work and unit energies (see module docstring).

    The bookkeeping is computed vectorised over the blocks of steps the
    :class:`StepBuffer` hands over (:meth:`block`); the watchdog decides on each
    block (the master uses blocks of 50 steps while it is active).
    """

    def __init__(self, coupling, units: dict, history=None, watchdog: WatchdogSettings | None = None):

        self.c = coupling
        names = [n for n, u in units.items() if all(v in u.vr for v in ENERGY_VARS)]
        self.energy_units = names
        self.eidx = np.array([[coupling.widx[Port(n, v)] for v in ENERGY_VARS] for n in names], dtype=int).reshape(-1, 3)
        spec = coupling.spec
        self.bond_names = [b.name for b in spec.bonds]
        nb = len(spec.bonds)
        self.bond_residual = np.zeros(nb)
        self.bond_abs = np.zeros(nb)
        self.bond_residual_max_step = np.zeros(nb)
        self.E_ext = 0.0
        self.constraint_work = 0.0
        self.max_constraint_violation = 0.0
        self.cons = [(np.array([coupling.uidx[i] for i in con.inputs]), np.array([coupling.oidx[o] for o in con.outputs]),
                      np.array(con.values, dtype=float), con.power_sign) for con in spec.constraints]
        # sources as a matrix: S_unknowns(t) = M_u @ values(t)
        ns, nu = len(coupling.sources), len(coupling.unknowns)
        self.Mu = np.zeros((nu, ns))
        for j, src in enumerate(coupling.sources):
            i = coupling.uidx.get(src.input)
            if i is not None:
                self.Mu[i, j] = 1.0
        self.H0 = coupling.Z[self.eidx[:, 0]].copy()
        # units with an own external supply (output E_ext): booked with the sources
        self.xidx = np.array([coupling.widx[Port(n, "E_ext")] for n in names if "E_ext" in units[n].vr], dtype=int)
        self.X0 = coupling.Z[self.xidx].copy()

        self.line = LineBooks(coupling.channels, nb) if coupling.channels is not None else None
        self.E_line0 = self.line.E0 if self.line is not None else 0.0
        # the energy history goes to ``history`` (a CsvWriter with HISTORY_COLUMNS: memory O(block)) or,
        # without one, into the lists of self.history
        self._sink = history
        self.history = None if history is not None else {k: [] for k in HISTORY_COLUMNS}
        self._total_last = 0.0
        self._total_absmax = 0.0
        self._emit(np.zeros(1), np.array([float(self.H0.sum())]), np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1),
                   np.array([self.E_line0]))
        self.energy_scale = max(1e-300, float(np.abs(self.H0).sum()) + abs(self.E_line0))
        self._supply_max = 0.0
        self.steps = 0
        self._last = coupling.Z[self.eidx].copy()
        self.watchdog = EnergyWatchdog(watchdog or WatchdogSettings("off"), self.bond_names)
        self._eflat = self.eidx.ravel()
        self.E_ext_units = 0.0
        self._ext_units = [n for n in names if "E_ext" in units[n].vr]
        self._last_ext = self.X0.copy()

    @staticmethod
    def watched(units: dict):
        """The variables the monitor needs watched: H, E_in, E_diss of every unit that has them."""

        return [Port(n, v) for n, u in units.items() if all(x in u.vr for x in ENERGY_VARS)
                for v in ENERGY_VARS + (("E_ext",) if "E_ext" in u.vr else ())]

    def block(self, k, t1, h, U, Y0, Y1, last: bool = False):
        """Many steps at once (rows; see :class:`StepBuffer`): booked, written and checked by the watchdog."""
        self._book(t1, h, U, Y0, Y1)

    def _book(self, t1, h, U, Y0, Y1):
        """Book a block of steps (rows); may raise WatchdogStop (after the history rows are written)."""
        n = len(t1)
        if not n:
            return
        c = self.c
        self.steps += n
        t0 = t1 - h
        Ybar = 0.5 * (Y0 + Y1)
        E = Y1[:, self._eflat].reshape(n, -1, 3)   # the unit energies are watched: they are in Y1
        V = np.column_stack([src.values(t0) for src in c.sources]) if c.sources else np.zeros((len(t1), 0))
        S = V @ self.Mu.T
        dE, _ = bond_energy(c, U, Y0, Y1, h, S)
        if self.line is not None:   # the waves in flight: a wave bond's residual is ports + line
            dline, E_line = self.line.block(U, Y0, Y1, S, h)
            dE = dE + dline
        else:
            E_line = np.full(n, self.E_line0)
        cum_each = self.bond_residual + np.cumsum(dE, axis=0)
        cum_bond = cum_each.sum(axis=1)
        self.bond_residual += dE.sum(axis=0)
        self.bond_abs += np.abs(dE).sum(axis=0)
        if dE.size:
            np.maximum(self.bond_residual_max_step, np.abs(dE).max(axis=0), out=self.bond_residual_max_step)
        ext = h * (Ybar[:, c.source_conj] * V).sum(axis=1) if c.sources else np.zeros(len(t1))
        E_ext = self.E_ext + np.cumsum(ext)
        self.E_ext = float(E_ext[-1])
        if self.xidx.size:   # the units' own supply (cumulated by the units themselves)
            own = (Y1[:, self.xidx] - self.X0).sum(axis=1)
            self.E_ext_units = float(own[-1])
            E_ext = E_ext + own
        for ins, outs, vals, sign in self.cons:
            self.constraint_work += float(sign * (h * (U[:, ins] * Ybar[:, outs]).sum(axis=1)).sum())
            self.max_constraint_violation = max(self.max_constraint_violation, float(np.abs(Y1[:, outs] - vals).max()))
        Hs = E[:, :, 0].sum(axis=1)
        Ed = E[:, :, 2].sum(axis=1)
        total = (Hs - float(self.H0.sum())) + (E_line - self.E_line0) + Ed - E_ext
        self.energy_scale = max(self.energy_scale, float(np.abs(Hs).max()), float(np.abs(E_ext).max()),
                                float(np.abs(Ed).max()), float(np.abs(E_line).max()))
        self._last = E[-1].copy()
        if self.xidx.size:
            self._last_ext = Y1[-1, self.xidx].copy()
        self._emit(t1, Hs, E_ext, Ed, cum_bond, total, E_line)   # before the watchdog: a failing write must not book twice
        # the watchdog's scale: the energy the system can physically hold or dissipate, its initial energy
        # plus what the sources supplied (H and E_diss also grow with energy the coupling creates)
        wscale = float(np.abs(self.H0).sum()) + abs(self.E_line0) + np.maximum.accumulate(
            np.maximum(np.abs(E_ext), self._supply_max))
        self._supply_max = float(np.abs(E_ext).max(initial=self._supply_max))
        self.watchdog.check(t1, np.column_stack([cum_each, cum_bond]), wscale)  # may raise WatchdogStop

    def _emit(self, t1, Hs, E_ext, Ed, cum_bond, total, E_line):
        """Hand a block of the energy history (HISTORY_COLUMNS) to the sink; keep the running residual figures."""
        if len(total):
            self._total_last = float(total[-1])
            self._total_absmax = max(self._total_absmax, float(np.abs(total).max()))
        if self._sink is not None:
            self._sink.append_block(np.column_stack([t1, Hs, E_ext, Ed, cum_bond, total, E_line]))
        else:
            for k, v in zip(HISTORY_COLUMNS, (t1, Hs, E_ext, Ed, cum_bond, total, E_line)):
                self.history[k] += np.asarray(v).tolist()

    def next_block(self):
        """Steps the next block may hold (None: no limit): WATCHDOG_BLOCK for the first block and after a step
        exceeded the tolerance, WATCHDOG_QUIET_BLOCK while every step so far stayed within it."""
        if not self.watchdog.active:
            return None
        if self.steps and self.watchdog.max_ratio <= 1.0:
            return WATCHDOG_QUIET_BLOCK
        return WATCHDOG_BLOCK

    def report(self) -> dict:
        """The run's energy figures (the steps handed over so far: flush the :class:`StepBuffer` first)."""
        units = {}
        own = dict(zip([n for n in self.energy_units if n in self._ext_units], self._last_ext))
        for n, row, H0 in zip(self.energy_units, self._last, self.H0):
            units[n] = {"H": float(row[0]), "H0": float(H0), "E_in": float(row[1]), "E_diss": float(row[2]),
                        "balance_residual": float(row[0] - H0 - (row[1] + float(own.get(n, 0.0)) - row[2]))}
            if n in own:
                units[n]["E_ext"] = float(own[n])
        channels = {}
        if self.line is not None:
            ln = self.line.line
            for name, d in ln.describe().items():
                i = self.bond_names.index(name)
                channels[name] = dict(d, stored_energy=float(self.line.per_bond[i]),
                                      stored_energy_0=float(ln.stored0()[ln.index.index(i)]),
                                      energy_created=float(self.bond_residual[i]))
        return {
            "bonds": {n: float(v) for n, v in zip(self.bond_names, self.bond_residual)},
            "bonds_abs": {n: float(v) for n, v in zip(self.bond_names, self.bond_abs)},
            "bonds_max_step": {n: float(v) for n, v in zip(self.bond_names, self.bond_residual_max_step)},
            "total_residual": self._total_last,
            "max_abs_total_residual": self._total_absmax,
            "bond_residual_sum": float(self.bond_residual.sum()),
            "constraint_work": float(self.constraint_work),
            "max_constraint_violation": float(self.max_constraint_violation),
            "external_supply": float(self.E_ext + self.E_ext_units),
            "units_external_supply": float(self.E_ext_units),
            "line_energy": float(self.line.E if self.line is not None else 0.0),
            "line_energy_0": float(self.E_line0),
            "channels": channels,
            "energy_scale": float(self.energy_scale),
            "units": units,
            "steps": self.steps,
            "watchdog": self.watchdog.report(),
        }

    def write(self, path: str, extra: dict) -> dict:

        rep = self.report()
        rep.update(extra)
        write_json_atomic(path, rep)
        return rep


class StepBuffer:
    """The complete macro steps of a run, handed to the observers a block at a time.

    The held inputs and outputs of the steps are already in the coupling's step
    vectors (:attr:`orchestrator.engine.algorithms.Coupling.X`: ``rows`` > ``block`` rows,
    written in step order), so a step costs the buffer two appended floats (its
    end time and size); every ``block`` steps, on :meth:`flush` and at the end of
    the run each observer's ``block(k, t1, h, U, Y0, Y1, last)`` books the steps
    vectorised (rows: steps; Y0 is the previous row's Y). Every observer gets
    every block even if one of them raises (a failed write, the watchdog); the
    first such error is raised after.

    Parameters
    ----------
    coupling : Coupling
    observers : sequence
        Objects with ``block(k, t1, h, U, Y0, Y1, last=False)``.
    block : int
        Steps per block (the watchdog decides within a block); at most ``coupling.rows - 1``.
    """

    def __init__(self, coupling, observers, block: int = 500):
        if not 1 <= int(block) < coupling.rows:
            raise ValueError(f"block must be 1 .. {coupling.rows - 1} (the coupling's step vectors); got {block!r}")
        self.c = coupling
        self.observers = list(observers)
        self.max_block = int(block)
        self.block_size = self._next_block()
        self._t1, self._h = [], []
        self._k0 = 0
        self._row0 = None      # the row of the block's first step
        self._last = False

    def step_complete(self, k, t1, h, U, Y0, Y1, last: bool = False):
        t = self._t1
        c = self.c
        r = c.row_of(U, Y1)
        if r is None or (t and r != (self._row0 + len(t)) % c.rows):
            raise RuntimeError(f"internal error: step {k} is not in the coupling's next step vector")
        prev = r - 1 if r else c.rows - 1
        if Y0 is not c.Yv[prev]:     # the outputs before the step, given as a copy
            c.Yv[prev][:] = Y0
        if not t:
            self._k0, self._row0 = k, r
        t.append(t1)
        self._h.append(h)
        self._last = last
        if len(t) == self.block_size:
            self.flush()

    def room(self) -> int:
        """Steps the current block still takes before it is handed over."""
        return self.block_size - len(self._t1)

    def steps_complete(self, k0, t1, h, row: int, last: bool = False) -> None:
        """Many complete steps at once (:meth:`step_complete` for each, without per-step Python): steps k0, ...
        ending at the times ``t1`` (a list), all of size h, the last of them in the coupling's row ``row``
        and the others in the rows before it.

        At most :meth:`room` steps; the block is handed over when it is full.
        """
        n = len(t1)
        if not n:
            return
        c = self.c
        first = (row - n + 1) % c.rows
        t = self._t1
        if n > self.room() or (t and first != (self._row0 + len(t)) % c.rows):
            raise RuntimeError(f"internal error: steps {k0}..{k0 + n - 1} do not follow the buffered block")
        if not t:
            self._k0, self._row0 = k0, first
        t.extend(t1)
        self._h.extend([h] * n)
        self._last = last
        if len(t) == self.block_size:
            self.flush()

    def flush(self) -> None:
        """Hand the buffered steps to every observer; raises the first observer error after all had them."""
        n = len(self._t1)
        if not n:
            return
        c = self.c
        rows = np.arange(self._row0 - 1, self._row0 + n) % c.rows
        X = c.X.take(rows, axis=0)      # the rows before and of the block's steps (one copy per block)
        t1, h = np.array(self._t1), np.array(self._h)
        self._t1, self._h = [], []
        args = (self._k0 + np.arange(n), t1, h, X[1:, :c.nu], X[:-1, c.nu:], X[1:, c.nu:])
        error = None
        for obs in self.observers:
            try:
                obs.block(*args, last=self._last)
            except Exception as exc:  # noqa: BLE001 - re-raised below, once every observer has the steps
                error = error or exc
        self.block_size = self._next_block()
        if error is not None:
            raise error

    def _next_block(self) -> int:
        """The largest block every observer accepts now (``next_block()``: the watchdog's), at most ``max_block``."""
        asks = [obs.next_block() for obs in self.observers if hasattr(obs, "next_block")]
        return max(1, min([self.max_block] + [a for a in asks if a is not None]))
