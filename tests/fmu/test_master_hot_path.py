"""The master's hot path: zero-copy exchanges, the ring of step vectors, the step buffer.

With native units a macro step costs a few microseconds of FMI calls, so the master
keeps the held inputs and outputs of each step in one row of a preallocated array
(``Coupling.X``), lets the units' fmi2SetReal/fmi2GetReal read and write those rows
in place (``FmuUnit.bind``), and hands the rows to the observers a block at a time
(``StepBuffer``). These tests show that none of that changes a single bit of what a
run computes: the same bits as the copying path, with every algorithm; the same unit
outputs to the bit (and the energy books, summed by blocks, to rounding) with a ring of
5 rows that wraps around every 4 steps, also with the energy-controlled step size.
"""
import json
import os
from types import SimpleNamespace

import numpy as np
import pytest

from orchestrator.engine import master
from orchestrator.engine.fmu import FmuUnit
from orchestrator.engine.master import run_system
from orchestrator.engine.observers import WATCHDOG_BLOCK, WATCHDOG_QUIET_BLOCK, StepBuffer
from orchestrator.interop.ssp import to_clamped
from orchestrator.spec.settings import StepControlSettings
from orchestrator.spec.scenario import load_scenario

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _spec(clamped=False):
    spec = load_scenario(os.path.join(ROOT, "scenarios", "closed_loop_step.toml"))
    return to_clamped(spec) if clamped else spec


def _run(spec, out, fmu_dir, algorithm, stop_time=1.5, **kw):
    paths = {n: os.path.join(fmu_dir, u.fmu) for n, u in spec.units.items()}
    r = run_system(spec, str(out), algorithm=algorithm, stop_time=stop_time, progress=False, paths=paths, **kw)
    files = {f: open(os.path.join(out, f), "rb").read() for f in ("results.csv", "energy_history.csv")}
    keep = ("bonds", "bonds_abs", "bonds_max_step", "total_residual", "max_abs_total_residual", "constraint_work",
            "max_constraint_violation", "external_supply", "energy_scale", "units", "steps", "steps_done")
    return r, files, {k: r.energy[k] for k in keep}, r.energy["watchdog"]


CASES = [("jacobi", False), ("gauss-seidel", False), ("implicit", False), ("jacobi", True), ("implicit", True)]


@pytest.mark.parametrize("algorithm,clamped", CASES)
def test_zero_copy_exchanges_write_the_same_bits_as_copies(tmp_path, native_dir, monkeypatch, algorithm, clamped):
    spec = _spec(clamped)
    fast = _run(spec, tmp_path / "fast", native_dir, algorithm)
    assert fast[0].energy["loop_fmi_calls"] > 0
    monkeypatch.setattr(FmuUnit, "bind", lambda self, *a: None)   # every exchange copies through RealIO buffers
    slow = _run(spec, tmp_path / "slow", native_dir, algorithm)
    assert fast[1] == slow[1]
    assert fast[2] == slow[2]


@pytest.mark.parametrize("algorithm", ["jacobi", "implicit"])
def test_a_ring_of_five_step_vectors_writes_the_same_bits(tmp_path, native_dir, monkeypatch, algorithm):
    spec = _spec()
    wide = _run(spec, tmp_path / "wide", native_dir, algorithm)
    monkeypatch.setattr(master, "STEP_BLOCK", 4)       # 5 rows: the ring wraps every 4 steps, blocks of <= 4 steps
    narrow = _run(spec, tmp_path / "narrow", native_dir, algorithm)
    _same_run(wide, narrow)


def _numbers(x):
    if isinstance(x, dict):
        return [v for k in sorted(x) for v in _numbers(x[k])]
    return [float(x)]


def _same_run(a, b):
    """The same unit outputs to the bit; the energy books to rounding (their sums are grouped by block)."""
    assert a[1]["results.csv"] == b[1]["results.csv"]
    ha, hb = (np.loadtxt(x[1]["energy_history.csv"].decode().splitlines(), delimiter=",", skiprows=1) for x in (a, b))
    assert ha.shape == hb.shape
    assert np.abs(ha - hb).max() <= 1e-13 * np.abs(ha).max()
    na, nb = np.array(_numbers(a[2])), np.array(_numbers(b[2]))
    assert np.abs(na - nb).max() <= 1e-13 * np.abs(na).max()
    assert abs(a[3]["max_ratio"] - b[3]["max_ratio"]) <= 1e-9 * a[3]["max_ratio"]


def test_step_control_with_rejections_on_the_ring(tmp_path, native_dir, monkeypatch):
    """Rejected steps are rolled back onto their row: the same run with 5 rows as with 501, steps were rejected."""
    spec = _spec()
    ctrl = StepControlSettings("energy", max_step=0.05, first_step=0.05)   # the first step is far too large
    wide = _run(spec, tmp_path / "wide", native_dir, "jacobi", stop_time=2.0, step_control=ctrl)
    assert wide[0].energy["step_control"]["rejected"] > 0
    monkeypatch.setattr(master, "STEP_BLOCK", 4)
    narrow = _run(spec, tmp_path / "narrow", native_dir, "jacobi", stop_time=2.0, step_control=ctrl)
    _same_run(wide, narrow)


# ---------------------------------------------------------------- StepBuffer alone
class _Ring:
    """The part of a Coupling the StepBuffer uses: rows of [U, Y]."""

    def __init__(self, rows=6, nu=2, ny=3):
        self.rows, self.nu = rows, nu
        self.X = np.zeros((rows, nu + ny))
        self.Uv = [x[:nu] for x in self.X]
        self.Yv = [x[nu:] for x in self.X]

    def row_of(self, U, Y):
        for r in range(self.rows):
            if U is self.Uv[r] and Y is self.Yv[r]:
                return r
        return None


class _Observer:
    def __init__(self, fail=False, ask=None):
        self.blocks, self.fail, self.ask = [], fail, ask

    def block(self, k, t1, h, U, Y0, Y1, last=False):
        self.blocks.append(SimpleNamespace(k=k.copy(), t1=t1.copy(), U=U.copy(), Y0=Y0.copy(), Y1=Y1.copy(),
                                           last=last))
        if self.fail:
            raise OSError("disk full")

    def next_block(self):
        return self.ask


def _feed(ring, buf, steps, start_row=0):
    r = start_row
    for k in range(steps):
        nxt = (r + 1) % ring.rows
        ring.X[nxt] = k + 1.0       # the step's U and Y1
        buf.step_complete(k, 0.1 * (k + 1), 0.1, ring.Uv[nxt], ring.Yv[r], ring.Yv[nxt], k == steps - 1)
        r = nxt


def test_step_buffer_hands_every_observer_the_rows_with_y0_from_the_row_before():
    ring = _Ring()
    a, b = _Observer(), _Observer()
    buf = StepBuffer(ring, [a, b], block=4)
    _feed(ring, buf, 10)
    buf.flush()
    assert [len(x.k) for x in a.blocks] == [4, 4, 2]
    got = a.blocks[1]
    assert got.k.tolist() == [4, 5, 6, 7]
    assert got.Y1[:, 0].tolist() == [5.0, 6.0, 7.0, 8.0] and got.Y0[:, 0].tolist() == [4.0, 5.0, 6.0, 7.0]
    assert np.allclose(got.t1, [0.5, 0.6, 0.7, 0.8])
    assert a.blocks[-1].last and not a.blocks[0].last
    assert all(np.array_equal(x.Y1, y.Y1) for x, y in zip(a.blocks, b.blocks))


def test_step_buffer_gives_the_block_to_every_observer_before_raising():
    ring = _Ring()
    failing, other = _Observer(fail=True), _Observer()
    buf = StepBuffer(ring, [failing, other], block=3)
    with pytest.raises(OSError, match="disk full"):
        _feed(ring, buf, 3)
    assert len(other.blocks) == 1 and len(other.blocks[0].k) == 3


def test_step_buffer_block_follows_what_the_observers_ask():
    ring = _Ring(rows=11)
    asking = _Observer(ask=2)
    buf = StepBuffer(ring, [asking, _Observer()], block=10)
    assert buf.block_size == 2
    _feed(ring, buf, 2)
    asking.ask = 7                  # asked again after each block: the block already begun keeps its size
    _feed(ring, buf, 9, start_row=2)
    assert [len(x.k) for x in asking.blocks] == [2, 2, 7]
    asking.ask = 50                 # never more than the ring allows
    _feed(ring, buf, 1, start_row=0)
    buf.flush()
    assert buf.block_size == 10


def test_step_buffer_refuses_steps_out_of_row_order():
    ring = _Ring()
    buf = StepBuffer(ring, [_Observer()], block=4)
    buf.step_complete(0, 0.1, 0.1, ring.Uv[1], ring.Yv[0], ring.Yv[1])
    with pytest.raises(RuntimeError, match="not in the coupling's next step vector"):
        buf.step_complete(1, 0.2, 0.1, ring.Uv[3], ring.Yv[2], ring.Yv[3])
    with pytest.raises(ValueError, match="block must be 1 .. 5"):
        StepBuffer(ring, [], block=6)


def test_watchdog_blocks_are_short_first_and_after_a_violation(tmp_path, native_dir):
    """A quiet jacobi run books 500-step blocks after the first 50; once over the tolerance, 50-step blocks."""
    from orchestrator.engine.observers import EnergyMonitor

    seen = []
    orig = EnergyMonitor.block

    def spy(self, k, *a, **kw):
        seen.append(len(k))
        return orig(self, k, *a, **kw)

    EnergyMonitor.block = spy
    try:
        _run(_spec(), tmp_path / "quiet", native_dir, "jacobi", stop_time=12.0)
        quiet, seen[:] = list(seen), []
        from orchestrator.spec.settings import WatchdogSettings

        _run(_spec(), tmp_path / "tight", native_dir, "jacobi", stop_time=12.0,
             watchdog=WatchdogSettings("warn", tolerance=1e-9))
        tight = list(seen)
    finally:
        EnergyMonitor.block = orig
    assert quiet[0] == WATCHDOG_BLOCK and quiet[1:3] == [WATCHDOG_QUIET_BLOCK] * 2
    assert sum(quiet) == 1200
    assert set(tight[:-1]) == {WATCHDOG_BLOCK} and sum(tight) == 1200
    report = json.load(open(tmp_path / "tight" / "energy.json"))["watchdog"]
    assert report["status"] == "warned" and report["first_violation"]["time"] <= 0.5


# ---------------------------------------------------------------- the compiled block-stepping kernel
def _kernel_available():
    from fmus.native.kernel import load_kernel, unavailable_reason

    if load_kernel() is None:
        pytest.skip(f"block-stepping kernel unavailable: {unavailable_reason()}")


def _pair(tmp_path, native_dir, spec, algorithm, stop_time, **kw):
    """The same run by the kernel and by the Python path: (kernel run, Python run)."""
    _kernel_available()
    fast = _run(spec, tmp_path / "kernel", native_dir, algorithm, stop_time=stop_time, **kw)
    slow = _run(spec, tmp_path / "python", native_dir, algorithm, stop_time=stop_time, kernel=False, **kw)
    assert fast[0].energy["stepper"] == "kernel"
    assert slow[0].energy["stepper"] == "python: asked for"
    return fast, slow


KERNEL_CASES = [(a, cl) for a in ("jacobi", "gauss-seidel", "implicit") for cl in (False, True)]


@pytest.mark.parametrize("algorithm,clamped", KERNEL_CASES)
def test_kernel_writes_the_python_paths_bits_over_ten_thousand_steps(tmp_path, native_dir, algorithm, clamped):
    """10^4 macro steps of 0.01 s: results.csv (every unit output recorded) and the energy books identical."""
    fast, slow = _pair(tmp_path, native_dir, _spec(not clamped), algorithm, 100.0)
    assert fast[0].steps == slow[0].steps == 10000
    _same_run(fast, slow)     # results.csv to the bit; the energy books to rounding (blocks cut by the clock)
    assert fast[0].stats == slow[0].stats
    assert fast[0].energy["loop_fmi_calls"] == slow[0].energy["loop_fmi_calls"]


@pytest.mark.parametrize("algorithm", ["jacobi", "gauss-seidel"])
def test_kernel_with_energy_controlled_steps_writes_the_same_bits(tmp_path, native_dir, algorithm):
    """The controller (Python) chooses and rejects steps; the kernel takes each step: the same run."""
    ctrl = StepControlSettings("energy", max_step=0.05, first_step=0.05)
    fast, slow = _pair(tmp_path, native_dir, _spec(), algorithm, 10.0, step_control=ctrl)
    assert fast[0].energy["step_control"]["rejected"] > 0
    assert fast[0].energy["step_control"]["accepted"] == slow[0].energy["step_control"]["accepted"]
    _same_run(fast, slow)


def test_kernel_with_sources_switching_inside_a_block_and_source_only_inputs(tmp_path, native_dir):
    """A sine and a step that starts inside a block (per-step source records), and the open loop, whose
    torques are driven by sources only (their own fmi2SetReal): the same bits."""
    from dataclasses import replace

    spec = _spec()
    spec.sources = [replace(spec.sources[0], kind="sine", frequency=0.7), replace(spec.sources[1], start=1.234),
                    spec.sources[2]]
    for algorithm in ("jacobi", "implicit"):
        fast, slow = _pair(tmp_path / algorithm, native_dir, spec, algorithm, 12.0)
        _same_run(fast, slow)
    open_loop = load_scenario(os.path.join(ROOT, "scenarios", "open_loop_step.toml"))
    fast, slow = _pair(tmp_path / "open", native_dir, open_loop, "gauss-seidel", 12.0)
    _same_run(fast, slow)


def _failing(tmp_path, native_dir, spec, algorithm, stop_time, **kw):
    """Both paths of a run that fails: (energy.json, results.csv bytes, message) of each."""
    _kernel_available()
    out = []
    for kernel in (None, False):
        d = tmp_path / ("kernel" if kernel is None else "python")
        paths = {n: os.path.join(native_dir, u.fmu) for n, u in spec.units.items()}
        with pytest.raises(master.RunFailed) as err:
            run_system(spec, str(d), algorithm=algorithm, stop_time=stop_time, progress=False, paths=paths,
                       kernel=kernel, **kw)
        energy = json.load(open(d / "energy.json"))
        out.append((energy, open(d / "results.csv", "rb").read(), str(err.value).replace(str(d), "OUT")))
    assert out[0][0]["stepper"] == "kernel"
    return out


@pytest.mark.parametrize("algorithm", ["jacobi", "implicit"])
def test_an_fmu_error_inside_a_block_stops_at_the_same_step_with_the_same_message(tmp_path, native_dir, algorithm):
    from dataclasses import replace

    spec = _spec()
    spec.sources = [replace(spec.sources[0], value=1e300, start=3.37)] + spec.sources[1:]   # overflows the beam
    from orchestrator.spec.settings import WatchdogSettings

    (ek, rk, mk), (ep, rp, mp) = _failing(tmp_path, native_dir, spec, algorithm, 10.0,
                                          watchdog=WatchdogSettings("off"))
    assert "overflows" in mk and "fmi2DoStep" in mk
    assert mk == mp
    assert rk == rp
    assert (ek["steps_done"], ek["t"], ek["error"]) == (ep["steps_done"], ep["t"], ep["error"])
    assert 330 <= ek["steps_done"] <= 340


def test_a_watchdog_stop_ends_the_kernel_run_at_the_same_step_with_the_same_message(tmp_path, native_dir):
    from orchestrator.spec.settings import WatchdogSettings

    (ek, rk, mk), (ep, rp, mp) = _failing(tmp_path, native_dir, _spec(), "jacobi", 12.0,
                                          watchdog=WatchdogSettings("stop", tolerance=1e-7))
    assert "energy watchdog" in mk and mk == mp
    assert rk == rp
    assert (ek["steps_done"], ek["t"]) == (ep["steps_done"], ep["t"])
    assert ek["watchdog"]["stop"]["time"] == ep["watchdog"]["stop"]["time"]


@pytest.mark.parametrize("algorithm", ["jacobi", "gauss-seidel", "implicit"])
def test_a_correction_the_kernel_hands_back_fails_as_on_the_python_path(tmp_path, native_dir, monkeypatch, algorithm):
    """With a tolerance no correction meets, the kernel hands the step back after the corrections it makes
    with the cached inverse; the Python path probes again and gives up: the same step, the same message."""
    orig = master.make_algorithm

    def strict(name, coupling):
        alg = orig(name, coupling)
        step, steps = alg.step, alg.steps

        def tighten(t):
            if t >= 0.5:          # from the second watchdog block on (the first is 50 steps)
                alg.tol = 1e-30
                if alg.kernel is not None:
                    alg.kernel.plan.tol = 1e-30

        def one(t, h):
            tighten(t)
            return step(t, h)

        def block(ts, h):
            tighten(ts[0])
            return steps(ts, h)

        alg.step, alg.steps = one, block
        return alg

    monkeypatch.setattr(master, "make_algorithm", strict)
    (ek, rk, mk), (ep, rp, mp) = _failing(tmp_path, native_dir, _spec(), algorithm, 1.0)
    assert ("not met" in mk or "not solved" in mk) and mk == mp
    assert rk == rp and ek["steps_done"] == ep["steps_done"] == 50 and ek["stats"] == ep["stats"]


def test_pythonfmu_units_take_the_python_path(tmp_path, reference_dir):
    spec = _spec()
    r = _run(spec, tmp_path / "ref", reference_dir, "jacobi", stop_time=0.05)
    assert r[0].energy["stepper"].startswith("python: unit ") and "not a native unit" in r[0].energy["stepper"]
