"""The execution: owns time, the units, the algorithm and the observers (libcosim's ``execution``).

:func:`run_system` validates the scenario against the FMUs' model descriptions
(every problem at once, before anything is written), plans the time grid
(:class:`~orchestrator.spec.grid.TimeGrid`: the run ends exactly at the stop
time; absurd step counts are refused), takes the output folder
(:class:`~orchestrator.store.run_folder.RunOutput`: lock, previous results moved
aside, ``energy.json`` saying ``"status": "running"``), instantiates the units
through fmpy, couples them with the chosen algorithm and steps to the stop time,
feeding the recorder (results.csv, written by whole rows as it goes) and the
energy monitor (energy_history.csv, energy.json).

Every way a run can end leaves ``energy.json`` saying how and when
(``status``: ``complete``, ``failed`` or ``interrupted``; ``stopped_at``) and a
``results.csv`` whose last row is complete:

* a failing FMU call, an unsolvable coupling or a numerical failure raises
  :class:`RunFailed` naming the unit, the call, the simulation time and the status;
* SIGINT, SIGTERM or SIGHUP (handled here, between macro steps, never inside a unit)
  finishes the current step and raises :class:`RunInterrupted`;
* a write error (full disk) cuts the CSV back to its last complete row and
  raises :class:`RunFailed`.
"""
from __future__ import annotations

import os
import sys
import time as _time
from dataclasses import dataclass, field

from orchestrator.engine.algorithms import AlgorithmError, Coupling, make_algorithm
from orchestrator.engine.errors import NUMERIC_ERRORS, RunFailed, RunInterrupted
from orchestrator.engine.fmu import FmuCallError, FmuUnit
from orchestrator.engine.fmu_check import check_fmus
from orchestrator.engine.kernel import attach_kernel
from orchestrator.engine.observers import HISTORY_COLUMNS, EnergyMonitor, Recorder, StepBuffer, WatchdogStop
from orchestrator.engine.step_control import EnergyStepController
from orchestrator.engine.units import resolve_fmus, unit_infos
from orchestrator.spec.checks import validate_against_fmus
from orchestrator.spec.defaults import DEFAULT_MAX_STEPS
from orchestrator.spec.grid import TimeGrid
from orchestrator.spec.scenario import Port, SystemSpec, delay_problem
from orchestrator.spec.settings import WatchdogSettings
from orchestrator.spec.toml import ScenarioError
from orchestrator.store.csv import CsvWriter, read_csv
from orchestrator.store.files import OutputWriteError
from orchestrator.store.run_folder import RunOutput
from orchestrator.store.signals import deferred_signals, signal_name, signal_number, stop_requested


@dataclass
class RunResult:
    out: str
    energy: dict
    steps: int
    wall_time: float
    stats: dict
    complete: bool = True
    _history: dict | None = field(default=None, repr=False)

    @property
    def history(self) -> dict:
        """The energy history (columns of ``energy_history.csv``), read from disk when asked for."""
        if self._history is None:
            self._history = read_csv(os.path.join(self.out, "energy_history.csv"))
        return self._history


# -------------------------------------------------------------- progress
class Progress:
    """A tqdm bar on a terminal; plain, newline-terminated lines every ``every`` seconds otherwise."""

    def __init__(self, stop: float, enabled: bool = True, stream=None, every: float = 10.0):
        self.stream = stream or sys.stderr
        self.stop = stop
        self.enabled = enabled
        self.every = every
        self.started = _time.perf_counter()
        self._last_line = self.started
        self.bar = None
        if enabled and getattr(self.stream, "isatty", lambda: False)():
            from tqdm import tqdm  # tqdm only for a progress bar on a terminal

            self.bar = tqdm(total=stop, file=self.stream, unit="s", unit_scale=False, dynamic_ncols=True,
                            bar_format="  {l_bar}{bar}| t = {n:.4g}/{total:g} s [{elapsed}<{remaining}]")

    def update(self, t: float, now: float) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(t - self.bar.n)
        elif now - self._last_line >= self.every:
            self._last_line = now
            self._line(t, now)

    def _line(self, t, now):
        frac = t / self.stop if self.stop else 1.0
        el = now - self.started
        eta = el * (1 - frac) / frac if frac > 0 else float("nan")
        print(f"  t = {t:.6g} / {self.stop:g} s ({100 * frac:.1f} %), {el:.1f} s elapsed, ~{eta:.1f} s left",
              file=self.stream, flush=True)

    def close(self, t: float) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(t - self.bar.n)
            self.bar.close()
        elif _time.perf_counter() - self.started >= self.every:
            self._line(t, _time.perf_counter())


# ------------------------------------------------------------------ run
def run_system(spec: SystemSpec, out: str, fmu_dir: str | None = None, algorithm: str | None = None,
               step_size: float | None = None, stop_time: float | None = None, progress: bool = True,
               record_every: int = 1, paths: dict | None = None, *, output: RunOutput | None = None,
               max_steps: float = DEFAULT_MAX_STEPS, rebuild: bool = False,
               watchdog: WatchdogSettings | None = None, step_control=None, kernel: bool | None = None) -> RunResult:
    """Co-simulate ``spec``; writes ``out/results.csv``, ``out/energy_history.csv`` and ``out/energy.json``.

    Parameters
    ----------
    output : RunOutput, optional
        The output folder, when the caller keeps it locked after the run (to
        write figures); by default run_system takes and releases ``out`` itself.
    max_steps : float
        Refuse runs of more macro steps (before anything runs).
    rebuild : bool
        Replace FMUs in ``fmu_dir`` that were built from other inputs.

    ``watchdog`` (default: the scenario's, see :class:`orchestrator.engine.observers.EnergyWatchdog`)
    checks the energy the coupling creates; ``step_control``
    (:class:`orchestrator.spec.settings.StepControlSettings`, default the scenario's)
    with mode ``energy`` lets the bond residuals choose the steps. ``kernel`` (default: whenever it can)
    lets the compiled block-stepping kernel take the steps (:mod:`orchestrator.engine.kernel`; native units and
    a C compiler), ``False`` keeps the Python path; ``energy.json`` says which ran (``"stepper"``).

    Raises
    ------
    GridError, ScenarioError, OutputError, FmuDirConflict
        Problems found before anything runs (nothing in ``out`` is touched).
    OutputBusy
        Another run holds ``out``.
    RunFailed
        An FMU call failed, the coupling could not be solved, a numerical
        failure or a write error; results so far are kept. :class:`RunInterrupted`
        for SIGINT/SIGTERM/SIGHUP.
    """
    algorithm = algorithm or spec.algorithm
    grid = TimeGrid(float(stop_time or spec.stop_time), float(step_size or spec.step_size), max_steps)
    watchdog = (watchdog or spec.watchdog).resolved(algorithm, any(b.delay > 0 and b.kind == "direct"
                                                                   for b in spec.bonds))
    step_control = step_control or spec.step_control
    if step_control.mode != "fixed" and algorithm not in ("jacobi", "gauss-seidel"):
        raise ValueError(f"--step-control energy works with --algorithm jacobi or gauss-seidel; got {algorithm!r} "
                         "(the implicit coupling creates no energy to control)")
    channel_problems = _channel_problems(spec, grid.h, step_control)
    if channel_problems:
        raise ScenarioError(spec.path, channel_problems)
    own = output is None
    output = output or RunOutput(out)
    output.check()
    paths = paths or resolve_fmus(spec, fmu_dir, rebuild=rebuild)

    check_fmus({name: paths[name] for name in spec.units})   # before the folder is taken: exit 2 naming the FMU
    infos = unit_infos(paths)
    problems = validate_against_fmus(spec, infos)
    if problems:
        raise ScenarioError(spec.path, problems)
    record = list(spec.record)
    if "object" in spec.units and Port("object", "q_2") not in record and "q_2" in infos["object"]["causality"]:
        record.insert(0, Port("object", "q_2"))
    header = {"scenario": spec.path, "name": spec.name, "algorithm": algorithm, **grid.describe()}
    with deferred_signals():
        output.open(header)
        try:
            return _execute(spec, out, paths, algorithm, grid, record, record_every, progress, output, watchdog,
                            step_control, kernel)
        finally:
            if own:
                output.release()


def _channel_problems(spec: SystemSpec, h: float, step_control) -> list:
    """Delayed bonds against the run's step: a delay must be a whole number of steps, and fixed steps."""

    out = []
    for i, b in enumerate(spec.bonds, start=1):
        if b.delay <= 0.0:
            continue
        where = f"bonds[{i}] ({b.name})"
        msg = delay_problem(where, b.delay, h)
        if msg is not None:
            out.append(msg)
        if step_control.mode != "fixed":
            out.append(f"{where}.delay = {b.delay:g} s needs fixed steps: --step-control {step_control.mode} "
                       "changes the step, and a delay line holds a whole number of steps (use delay = 0, where a "
                       "wave bond is the direct bond, or --step-control fixed)")
    return out


def _execute(spec, out, paths, algorithm, grid, record, record_every, progress, output, watchdog,
             step_control, kernel=None) -> RunResult:
    """Instantiate, step and finish one run in an opened output folder (see :func:`run_system`)."""
    units = {}
    recorder = monitor = history = alg = ctrl = buffer = None
    pos = [0, 0.0]    # complete macro steps, simulation time reached (kept by the step loop)
    error = None      # (status, message, exception)
    started = _time.perf_counter()
    loop = None       # (start time, FMI time, FMI calls) when the stepping loop began
    stepper = None    # "kernel", or "python: <why not the kernel>"
    bar = Progress(grid.stop, progress)
    try:
        for name in spec.units:
            units[name] = FmuUnit(paths[name], name)
        for name, u in spec.units.items():
            units[name].initialize(0.0, u.parameters)
        coupling = Coupling(spec, units, watch=record + EnergyMonitor.watched(units), rows=STEP_BLOCK + 1,
                            step_size=grid.h)
        alg = make_algorithm(algorithm, coupling)
        alg.initialize(0.0)
        stepper = "python: " + (attach_kernel(alg) or "") if kernel is not False else "python: asked for"
        if alg.kernel is not None:
            stepper = "kernel"
        recorder = Recorder(os.path.join(out, "results.csv"), coupling, record, every=record_every)
        recorder.sample(0.0)
        history = CsvWriter(os.path.join(out, "energy_history.csv"), HISTORY_COLUMNS)
        monitor = EnergyMonitor(coupling, units, history=history, watchdog=watchdog)
        buffer = StepBuffer(coupling, [recorder, monitor], block=STEP_BLOCK)   # smaller while the watchdog asks
        loop = (_time.perf_counter(), sum(u.call_time for u in units.values()), sum(u.calls for u in units.values()))
        if step_control.mode != "fixed":   # the bond residuals choose the steps (explicit algorithms)

            ctrl = EnergyStepController(coupling, step_control, grid.h,
                                        history_path=os.path.join(out, "step_history.csv"))
            _step_loop(_controlled_steps(alg, ctrl, grid), buffer, recorder, output, bar, pos)
        elif alg.kernel is not None:
            _block_loop(alg, grid, buffer, recorder, output, bar, pos)
        else:
            _step_loop(_fixed_steps(alg, grid), buffer, recorder, output, bar, pos)
        buffer.flush()                     # the watchdog decides on the last block too
    except FmuCallError as exc:
        error = ("failed", str(exc), exc)
    except AlgorithmError as exc:
        error = ("failed", str(exc), exc)
    except OutputWriteError as exc:
        error = ("failed", str(exc), exc)
    except WatchdogStop as exc:
        error = ("failed", str(exc), exc)
    except NUMERIC_ERRORS as exc:
        error = ("failed", f"numerical failure in the step from t = {pos[1]:.10g} s: {type(exc).__name__}: {exc} "
                           "(check the scenario's source values and unit parameters)", exc)
    except _Stopped as exc:
        error = ("interrupted", f"interrupted by the user at t = {pos[1]:.10g} s ({signal_name(exc.signum)})", exc)
    except KeyboardInterrupt as exc:  # outside the main thread no handler is installed
        error = ("interrupted", f"interrupted by the user at t = {pos[1]:.10g} s "
                                f"({signal_name(signal_number(exc))})", exc)
    except Exception as exc:  # noqa: BLE001 - recorded honestly in energy.json, then re-raised below
        error = ("failed", f"internal error: {type(exc).__name__}: {exc}", exc)
    finally:
        bar.close(pos[1])
        loop_end = _time.perf_counter()
        for closer in (buffer.flush if buffer else None, recorder.close if recorder else None,
                       history.close if history else None, ctrl.close if ctrl else None):
            if closer is None:
                continue
            try:
                closer()
            except (OutputWriteError, WatchdogStop) as exc:   # the steps before the failure, booked now
                if error is None or error[0] != "failed":
                    error = ("failed", str(exc), exc)
        fmi_time = sum(u.call_time for u in units.values())
        fmi_calls = sum(u.calls for u in units.values())
        for u in units.values():
            u.close()
    wall = _time.perf_counter() - started
    done, t_done = pos
    status = "complete" if error is None else error[0]
    extra = {"complete": error is None, "status": status, "steps_done": done, "t": t_done,
             "wall_time_s": wall, "fmi_call_time_s": fmi_time, "fmi_calls": fmi_calls,
             "loop_time_s": loop_end - loop[0] if loop else None,
             "loop_fmi_call_time_s": fmi_time - loop[1] if loop else None,
             "loop_fmi_calls": fmi_calls - loop[2] if loop else None,
             "stats": alg.stats if alg else {}, "stepper": stepper}
    if ctrl is not None:
        extra["step_control"] = ctrl.report()
        extra["step_size"] = None
    if error is not None:
        extra["error"] = error[1]
        extra["stopped_at"] = t_done
        if isinstance(error[2], _Stopped):
            extra["signal"] = signal_name(error[2].signum)
        elif isinstance(error[2], KeyboardInterrupt):
            extra["signal"] = signal_name(signal_number(error[2]))
    report = dict(monitor.report(), **extra) if monitor is not None else extra
    output.finish(report)
    energy = dict(output.header, **report)
    if error is None:
        return RunResult(out, energy, done, wall, alg.stats, True, monitor.history)
    where = f"results up to that time are in {out} (energy.json says \"status\": \"{status}\")"
    if status == "interrupted":
        signum = error[2].signum if isinstance(error[2], _Stopped) else signal_number(error[2])
        raise RunInterrupted(f"{error[1]}; {where}", signum, t_done)
    if isinstance(error[2], Exception) and not isinstance(
            error[2], (FmuCallError, AlgorithmError, OutputWriteError, WatchdogStop) + NUMERIC_ERRORS):
        raise error[2]
    raise RunFailed(f"run stopped at t = {t_done:.10g} s: {error[1]}; {where}") from error[2]


class _Stopped(Exception):
    """Raised by the step loop, between steps, when SIGINT/SIGTERM/SIGHUP was received."""

    def __init__(self, signum):
        super().__init__(signum)
        self.signum = signum


#: Steps booked by the observers at once at most (the coupling keeps one more step vector than this;
#: the energy watchdog asks for smaller blocks, see orchestrator.engine.observers.WATCHDOG_BLOCK).
STEP_BLOCK = 500

#: Seconds between status updates of energy.json (and flushes of the result rows) while running.
STATUS_EVERY = 5.0
#: Seconds between progress refreshes.
TICK = 0.2


def _fixed_steps(alg, grid):
    """The macro steps of ``grid`` (a shorter final step ends exactly at the stop time).

    Yields ``(h, t1, U, Y0, Y1, last)`` per step, each computed only when the loop asks for it.
    """
    last = grid.steps - 1
    step = alg.step
    for k0 in range(0, grid.steps, 4096):     # the communication points a block at a time
        k1 = min(grid.steps, k0 + 4096)
        pts = grid.points(k0, k1)
        for i in range(k1 - k0):
            k = k0 + i
            h = grid.final_step if k == grid.n_full else grid.h
            U, Y0, Y1 = step(pts[i], h)
            yield h, pts[i + 1], U, Y0, Y1, k == last


def _controlled_steps(alg, ctrl, grid):
    """The accepted steps chosen by ``ctrl`` (``--step-control energy``), as :func:`_fixed_steps` yields them.

    Every step starts from a saved state of all units (fmi2GetFMUstate); a
    rejected step restores it and is retried with a smaller step, so the
    observers see accepted steps only. The controller shortens the last step to
    end exactly at the stop time; more accepted steps than ``grid.max_steps``
    stop the run.
    """
    stop = grid.stop
    k = 0
    while stop - ctrl.t > 1e-12 * max(1.0, stop):
        t = ctrl.t
        h = ctrl.next_step(stop)
        snap = alg.snapshot()
        try:
            U, Y0, Y1 = alg.step(t, h)
            accepted = ctrl.assess(t, h, U, Y0, Y1)
            if not accepted:
                alg.restore(snap, t)
        finally:
            alg.release(snap)
        if not accepted:
            continue
        k += 1
        if k > grid.max_steps:
            raise AlgorithmError(f"the step-size controller needs more than --max-steps {grid.max_steps:g} "
                                 f"steps (at t = {ctrl.t:.10g} s); raise --step-tolerance or --min-step")
        yield h, ctrl.t, U, Y0, Y1, stop - ctrl.t <= 1e-12 * max(1.0, stop)


def _step_loop(steps, buffer, recorder, output, bar, pos):
    """Run ``steps`` (:func:`_fixed_steps` or :func:`_controlled_steps`) through the observers.

    Signals are looked at between steps only (the next step is computed after
    the check); ``pos`` = [steps done, time reached]; the progress bar, the
    result rows and the status in energy.json are refreshed on a wall-clock
    schedule, not every step.
    """
    now = _time.perf_counter()
    next_tick, next_status = now + TICK, now + STATUS_EVERY
    if stop_requested() is not None:
        raise _Stopped(stop_requested())
    k = 0
    step_complete = buffer.step_complete
    clock = _time.perf_counter
    for h, t1, U, Y0, Y1, last in steps:
        step_complete(k, t1, h, U, Y0, Y1, last)
        k += 1
        pos[0] = k
        pos[1] = t1
        if stop_requested() is not None:
            raise _Stopped(stop_requested())
        now = clock()
        if now >= next_tick:
            next_tick = now + TICK
            bar.update(t1, now)
            if now >= next_status:
                next_status = now + STATUS_EVERY
                buffer.flush()
                recorder.flush()
                output.update(t=t1, steps_done=k)


def _block_loop(alg, grid, buffer, recorder, output, bar, pos):
    """The fixed steps of ``grid`` taken by the compiled kernel a block at a time (:func:`_step_loop`'s
    contract: the observers get the same blocks of steps, a failing step ends the run after the steps
    before it were handed over, ``pos`` as the step loop keeps it).

    Each call takes the steps up to the observers' next block boundary (:attr:`StepBuffer.room`) and
    never across the shorter final step; signals and the wall-clock schedule are looked at between blocks.
    """
    now = _time.perf_counter()
    next_tick, next_status = now + TICK, now + STATUS_EVERY
    if stop_requested() is not None:
        raise _Stopped(stop_requested())
    clock = _time.perf_counter
    k, total, n_full = 0, grid.steps, grid.n_full
    while k < total:
        n = min(buffer.room(), total - k)
        if k < n_full:
            n = min(n, n_full - k)
        h = grid.final_step if k == n_full else grid.h
        pts = grid.points(k, k + n)
        done, error = alg.steps(pts[:-1], h)
        if done:
            # as the step loop counts: a failing observer at the block's last step leaves that step uncounted
            pos[0], pos[1] = k + done - 1, pts[done - 1] if done > 1 else pos[1]
            buffer.steps_complete(k, pts[1:done + 1], h, alg._row, k + done == total)
            k += done
            pos[0], pos[1] = k, pts[done]
        if error is not None:
            raise error
        if stop_requested() is not None:
            raise _Stopped(stop_requested())
        now = clock()
        if now >= next_tick:
            next_tick = now + TICK
            bar.update(pos[1], now)
            if now >= next_status:
                next_status = now + STATUS_EVERY
                buffer.flush()
                recorder.flush()
                output.update(t=pos[1], steps_done=k)
