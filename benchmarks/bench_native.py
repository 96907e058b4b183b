"""Benchmark: native (compiled C) units against the pythonfmu reference (issue 12).

Prints, in one run (best of ``--repeat`` timings each, so that load from other
processes counts as little as possible):

1. one Beam doStep with its I/O (set 7 inputs, step, get 10 outputs) at
   N = 10, 100, 1000, native and pythonfmu, through the lean ctypes loop the
   master uses (:meth:`orchestrator.engine.fmu.FmuUnit.exchange_step`) and through
   fmpy's own wrappers (``FMU2Slave.setReal/doStep/getReal``); targets: native
   >= 50x faster than pythonfmu at N = 10, native N = 1000 <= 10x N = 10;
2. the closed-loop scenario with native units, 10^4 macro steps of 0.01 s:
   our jacobi and implicit (the clamp kept by the master), with the scenario's
   recording and with recording every 100th step (jacobi recording every step
   also with the reference row formatter, ``repr`` of each number), and, on the constraint-free
   system exported as SSP (BeamClamped + Object + Controller), our jacobi
   against libcosim's fixed-step algorithm and ecos (ecospy, when installed with the OS's libtbb12) on
   the same native FMUs (libcosim and ecos in
   a child process, as it runs by default and with its worker threads confined
   to one CPU; ours also on one CPU); targets: jacobi <= 30 us per macro step,
   implicit <= 2x jacobi, our jacobi faster than libcosim and ecos (``run_system`` takes the compiled
   block-stepping kernel, orchestrator/engine/kernel.py);
3. the size of each FMU (target < 100 KB for the native ones).

Times are CPU time of this process (``time.process_time``: libcosim's worker
threads included), best of the repeats; wall-clock figures are printed beside
them, as on a shared machine they are inflated by the other processes.

Run: flock /tmp/bench.lock python benchmarks/bench_native.py [--steps 10000] [--repeat 3]
"""
import argparse
import gc
import os
import sys
import tempfile
import time

import numpy as np

from fmus.parameters import PlantParameters
from fmus.packaging.build import build_fmus
from orchestrator.engine.fmu import FmuUnit
from orchestrator.engine.master import run_system
from orchestrator.interop.ssp import export_ssp, to_clamped
from orchestrator.spec.scenario import load_scenario

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NAMES = ["Beam", "BeamClamped", "Object", "Controller"]


def _unit(path, name):
    u = FmuUnit(path, name)
    u.initialize(0.0)
    return u


def lean_loop(path, steps, h=0.01):
    """Seconds per set -> doStep -> get through FmuUnit.exchange_step (the master's hot path)."""
    u = _unit(path, "beam_lean")
    wio = u.real_io([u.ref(n) for n in u.names("input")])
    rio = u.real_io([u.ref(n) for n in u.names("output")])
    vals = np.linspace(1e-3, 7e-3, wio.n)
    t = 0.0
    for _ in range(10):
        u.exchange_step(wio, vals, t, h, rio)
        t += h
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        u.exchange_step(wio, vals, t, h, rio)
        t += h
    dt = ((time.perf_counter() - t0) / steps, (time.process_time() - c0) / steps)
    u.close()
    return dt


def raw_loop(path, steps, h=0.01):
    """Seconds per set -> doStep -> get as three bare ctypes calls on preallocated arguments (the floor)."""
    from ctypes import c_double, c_int

    u = _unit(path, "beam_raw")
    wio = u.real_io([u.ref(n) for n in u.names("input")])
    rio = u.real_io([u.ref(n) for n in u.names("output")])
    wio.arr[:] = np.linspace(1e-3, 7e-3, wio.n)
    fs, fd, fg = (u._lean[f] for f in ("fmi2SetReal", "fmi2DoStep", "fmi2GetReal"))
    comp, one = u._comp_p, c_int(1)
    hc, tc = c_double(h), c_double(0.0)   # preallocated: tc.value = t is cheaper than a new c_double per call
    t = 0.0
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        fs(comp, wio.vr, wio.n_c, wio.buf)
        tc.value = t
        if fd(comp, tc, hc, one):
            raise RuntimeError(f"{path}: fmi2DoStep at t = {t} failed")
        fg(comp, rio.vr, rio.n_c, rio.buf)
        t += h
    dt = ((time.perf_counter() - t0) / steps, (time.process_time() - c0) / steps)
    u.close()
    return dt


def fmpy_loop(path, steps, h=0.01):
    """Seconds per set -> doStep -> get through fmpy's FMU2Slave methods."""
    u = _unit(path, "beam_fmpy")
    f = u.fmu
    ins = [u.ref(n) for n in u.names("input")]
    outs = [u.ref(n) for n in u.names("output")]
    vals = list(np.linspace(1e-3, 7e-3, len(ins)))
    t = 0.0
    for _ in range(10):
        f.setReal(ins, vals)
        f.doStep(t, h)
        f.getReal(outs)
        t += h
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        f.setReal(ins, vals)
        f.doStep(t, h)
        f.getReal(outs)
        t += h
    dt = ((time.perf_counter() - t0) / steps, (time.process_time() - c0) / steps)
    u.close()
    return dt


def best(fn, repeat, *args):
    """Best of ``repeat`` (wall, CPU) timings, by CPU time (the machine may be shared)."""
    out = []
    for _ in range(repeat):
        gc.collect()
        out.append(fn(*args))
    return min(out, key=lambda wc: wc[1])


def beam_step(args):
    print("1. one Beam doStep with its I/O (7 inputs, 10 outputs), microseconds per step, best of "
          f"{args.repeat}")
    print("   raw: three bare ctypes calls; lean: FmuUnit.exchange_step (the master's path); fmpy: FMU2Slave methods")
    print("   CPU time of this process per step (wall-clock times, inflated when the machine is shared, below)")
    wall = {}
    print(f"   {'N':>5s} {'native raw':>11s} {'native lean':>12s} {'native fmpy':>12s} {'py raw':>8s} "
          f"{'py lean':>8s} {'py fmpy':>8s} {'py/nat raw':>11s} {'py/nat lean':>12s} {'py/nat fmpy':>12s}")
    res = {}
    for N in (10, 100, 1000):
        out = os.path.join(ROOT, "build", "bench_native", f"N{N}")
        nat = build_fmus(PlantParameters(N=N), 4, out, names=["Beam"], backend="native")["Beam"][0]
        py = os.path.join(out, ".pythonfmu", "Beam.fmu")
        ns = args.steps * 2
        ps = max(200, args.steps // (5 if N < 1000 else 20))
        r = {"nat_raw": best(raw_loop, args.repeat, nat, ns), "nat_lean": best(lean_loop, args.repeat, nat, ns),
             "nat_fmpy": best(fmpy_loop, args.repeat, nat, ns // 2), "py_raw": best(raw_loop, args.repeat, py, ps),
             "py_lean": best(lean_loop, args.repeat, py, ps), "py_fmpy": best(fmpy_loop, args.repeat, py, ps)}
        res[N] = {k: v[1] for k, v in r.items()}
        wall[N] = {k: v[0] for k, v in r.items()}
        r = res[N]
        print(f"   {N:5d} {r['nat_raw'] * 1e6:11.2f} {r['nat_lean'] * 1e6:12.2f} {r['nat_fmpy'] * 1e6:12.2f} "
              f"{r['py_raw'] * 1e6:8.1f} {r['py_lean'] * 1e6:8.1f} {r['py_fmpy'] * 1e6:8.1f} "
              f"{r['py_raw'] / r['nat_raw']:11.1f} {r['py_lean'] / r['nat_lean']:12.1f} "
              f"{r['py_fmpy'] / r['nat_fmpy']:12.1f}")
    print("   wall-clock: " + "; ".join(f"N = {N}: " + ", ".join(f"{k} {v * 1e6:.1f}" for k, v in wall[N].items())
                                         for N in wall))
    for k in ("raw", "lean", "fmpy"):
        print(f"   {k:4s}: native N = 1000 / N = 10 = {res[1000]['nat_' + k] / res[10]['nat_' + k]:6.2f} (target <= 10); "
              f"pythonfmu / native at N = 10 = {res[10]['py_' + k] / res[10]['nat_' + k]:6.1f}x (target >= 50)")


def closed_loop(args):
    steps, h = args.steps, 0.01
    fmu_dir = os.path.join(ROOT, "build", "fmus-native")
    build_fmus(PlantParameters(), 4, fmu_dir, backend="native")
    spec = load_scenario(os.path.join(ROOT, "scenarios", "closed_loop_step.toml"))
    tmp = tempfile.mkdtemp(prefix="bench_native_")

    def ours(s, alg, every=1):
        """(CPU s per step, wall s per step, wall s inside FMI calls per step, FMI calls per step), best of repeat.

        CPU time per step = (CPU of a run of ``steps`` - CPU of a run of steps / 10) / (0.9 steps), so the
        set-up of a run (extraction, instantiation) cancels."""
        paths = {n: os.path.join(fmu_dir, u.fmu) for n, u in s.units.items()}
        times = []
        for i in range(args.repeat):
            cpu = []
            for n in (steps // 10, steps):
                gc.collect()
                c0 = time.process_time()
                r = run_system(s, os.path.join(tmp, f"{alg}_{every}_{i}_{n}"), algorithm=alg, stop_time=n * h,
                               step_size=h, progress=False, record_every=every, paths=paths)
                cpu.append(time.process_time() - c0)
            e = r.energy
            times.append(((cpu[1] - cpu[0]) / (steps - steps // 10), e["loop_time_s"] / steps,
                          e["loop_fmi_call_time_s"] / steps, e["loop_fmi_calls"] / steps))
        return min(times)

    print(f"2. closed-loop scenario, native units, N = 10, {steps} macro steps of {h} s, best of {args.repeat}")
    per = {}
    for alg in ("jacobi", "implicit"):
        for every in (1, 100):
            cpu, dt, fmi, calls = ours(spec, alg, every)
            per[alg, every] = cpu
            print(f"   ours {alg:9s} record every {every:3d} step(s): {cpu * 1e6:7.1f} us/step CPU "
                  f"(wall {dt * 1e6:6.1f} us; {calls:4.1f} FMI calls, wall {fmi * 1e6:5.1f} us inside them)")
    from orchestrator.store import csv as csv_store
    fast, csv_store._orjson = csv_store._orjson, None      # the reference formatter: repr of each number
    try:
        cpu_repr = ours(spec, "jacobi", 1)[0]
    finally:
        csv_store._orjson = fast
    print(f"   ours jacobi    record every   1 step(s), rows formatted by repr: {cpu_repr * 1e6:7.1f} us/step CPU; "
          f"recording every step costs {(per['jacobi', 1] - per['jacobi', 100]) * 1e6:.1f} us/step "
          f"({(cpu_repr - per['jacobi', 100]) * 1e6:.1f} us with repr)"
          + ("" if fast is not None else " [orjson not installed: repr used for both]"))
    print(f"   implicit / jacobi = {per['implicit', 1] / per['jacobi', 1]:.2f} (recording every step), "
          f"{per['implicit', 100] / per['jacobi', 100]:.2f} (every 100th) (target <= 2)")
    clamped = to_clamped(spec)
    paths = {n: os.path.join(fmu_dir, u.fmu) for n, u in clamped.units.items()}
    jc = {every: ours(clamped, "jacobi", every) for every in (1, 100)}
    cpu0 = sorted(os.sched_getaffinity(0))[0]
    allowed = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {cpu0})
    try:
        jc1 = ours(clamped, "jacobi", 100)
    finally:
        os.sched_setaffinity(0, allowed)
    bare = _bare(clamped, paths, "jacobi", steps, h, args.repeat)
    ssp = export_ssp(clamped, paths, os.path.join(tmp, "closed_loop.ssp"))
    lc, lc_wall = _libcosim(ssp, steps, h, args.repeat, None)
    lc1, lc1_wall = _libcosim(ssp, steps, h, args.repeat, cpu0)
    print("   constraint-free system (BeamClamped + Object + Controller, the exported SSP), same native FMUs:")
    print(f"   ours jacobi, recording every step     {jc[1][0] * 1e6:7.1f} us/step CPU (wall {jc[1][1] * 1e6:6.1f})")
    print(f"   ours jacobi, recording every 100th    {jc[100][0] * 1e6:7.1f} us/step CPU (wall {jc[100][1] * 1e6:6.1f}); "
          f"on one CPU {jc1[0] * 1e6:.1f} (wall {jc1[1] * 1e6:.1f})")
    print(f"   ours jacobi, the algorithm alone      {bare[0] * 1e6:7.1f} us/step CPU (no observer, no recording; "
          f"{bare[1] * 1e6:.1f} us inside the {bare[2]:.0f} FMI calls)")
    print(f"   libcosim fixed-step (no observer)     {lc * 1e6:7.1f} us/step CPU (wall {lc_wall * 1e6:6.1f}); "
          f"its worker threads on one CPU {lc1 * 1e6:.1f} (wall {lc1_wall * 1e6:.1f})")
    print(f"   ours / libcosim = {jc[1][0] / lc:.2f} (recording every step), {jc[100][0] / lc:.2f} (every 100th), "
          f"CPU time (target < 1); both on one CPU: {jc1[0] / lc1:.2f} (every 100th)")
    why = ecos_missing()
    if why is not None:
        print(f"   ecos: skipped ({why})")
    else:
        ec, ec_wall = _ecos(ssp, steps, h, args.repeat, None)
        ec1, ec1_wall = _ecos(ssp, steps, h, args.repeat, cpu0)
        print(f"   ecos fixed-step (ecospy, no observer)  {ec * 1e6:7.1f} us/step CPU (wall {ec_wall * 1e6:6.1f}); "
              f"on one CPU {ec1 * 1e6:.1f} (wall {ec1_wall * 1e6:.1f})")
        print(f"   ours / ecos = {jc[1][0] / ec:.2f} (recording every step), {jc[100][0] / ec:.2f} (every 100th), "
              f"CPU time (target < 1); both on one CPU: {jc1[0] / ec1:.2f} (every 100th)")


def _bare(spec, paths, algorithm, steps, h, repeat):
    """(CPU s per step, wall s inside FMI calls per step, FMI calls per step) of the coupling algorithm alone:
    its ``step`` in a loop, no observer (what libcosim's figure without observers compares with), best of repeat."""
    from orchestrator.engine.algorithms import Coupling, make_algorithm
    from orchestrator.engine.observers import EnergyMonitor

    best_ = None
    for _ in range(repeat):
        units = {n: FmuUnit(paths[n], n) for n in spec.units}
        try:
            for n, u in spec.units.items():
                units[n].initialize(0.0, u.parameters)
            c = Coupling(spec, units, watch=list(spec.record) + EnergyMonitor.watched(units))
            alg = make_algorithm(algorithm, c)
            alg.initialize(0.0)
            f0, n0 = sum(u.call_time for u in units.values()), sum(u.calls for u in units.values())
            gc.collect()
            c0 = time.process_time()
            for k in range(steps):
                alg.step(k * h, h)
            cpu = (time.process_time() - c0) / steps
            fmi = (sum(u.call_time for u in units.values()) - f0) / steps
            calls = (sum(u.calls for u in units.values()) - n0) / steps
        finally:
            for u in units.values():
                u.close()
        if best_ is None or cpu < best_[0]:
            best_ = (cpu, fmi, calls)
    return best_


_LIBCOSIM = """
import sys, time
from libcosimpy.CosimExecution import CosimExecution
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
log_output_level(CosimLogLevel.ERROR)
ssp, steps, h, repeat = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
out = []
for _ in range(repeat):
    ex = CosimExecution.from_ssp_file(ssp, step_size=int(round(h * 1e9)))
    t0, c0 = time.perf_counter(), time.process_time()
    ex.simulate_until(int(round(steps * h * 1e9)))
    out.append(((time.process_time() - c0) / steps, (time.perf_counter() - t0) / steps))
    del ex
print(*min(out))
"""


_ECOS = """
import sys, time
from ecospy import EcosSimulation
ssp, steps, h, repeat = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
out = []
for _ in range(repeat):
    sim = EcosSimulation(step_size=h, ssp_path=ssp)
    sim.init()
    t0, c0 = time.perf_counter(), time.process_time()
    sim.step(steps)
    out.append(((time.process_time() - c0) / steps, (time.perf_counter() - t0) / steps))
    sim.terminate()
    sim.free()
print(*min(out))
"""


def ecos_missing() -> str | None:
    """Why ecos (ecospy, C++) cannot run here, or None. It needs ``pip install ecospy`` and the OS's
    libtbb.so.12 (``apt-get install libtbb12``), which its wheel does not ship."""
    import subprocess

    r = subprocess.run([sys.executable, "-c", "import ecospy"], capture_output=True, text=True)
    if r.returncode == 0:
        return None
    last = (r.stderr.strip().splitlines() or ["?"])[-1]
    if "libtbb" in r.stderr:
        return f"ecospy needs libtbb.so.12 from the OS (apt-get install libtbb12): {last}"
    return f"ecospy is not importable (pip install ecospy): {last}"


def _ecos(ssp, steps, h, repeat, cpu):
    """(CPU s, wall s) per macro step of ecos (ecospy) on ``ssp`` in a child process, best of ``repeat``."""
    import subprocess

    pre = (lambda: os.sched_setaffinity(0, {cpu})) if cpu is not None else None
    r = subprocess.run([sys.executable, "-c", _ECOS, ssp, str(steps), repr(h), str(repeat)], capture_output=True,
                       text=True, preexec_fn=pre, check=True)
    cpu_s, wall_s = map(float, r.stdout.split()[-2:])
    return cpu_s, wall_s


def _libcosim(ssp, steps, h, repeat, cpu):
    """(CPU s, wall s) per macro step of libcosim's fixed-step algorithm on ``ssp``, best of ``repeat``.

    Run in a child process; ``cpu``: confine it (and its worker threads) to that CPU. On this
    2-vCPU virtual machine libcosim's per-step hand-over to its worker threads costs tens of
    microseconds when the other CPU has to be woken, and little on one CPU.
    """
    import subprocess

    pre = (lambda: os.sched_setaffinity(0, {cpu})) if cpu is not None else None
    r = subprocess.run([sys.executable, "-c", _LIBCOSIM, ssp, str(steps), repr(h), str(repeat)], capture_output=True,
                       text=True, preexec_fn=pre, check=True)
    cpu_s, wall_s = map(float, r.stdout.split()[-2:])
    return cpu_s, wall_s


def sizes():
    print("3. FMU sizes (default plant), KB")
    nat = os.path.join(ROOT, "build", "fmus-native")
    for name in NAMES:
        a = os.path.getsize(os.path.join(nat, f"{name}.fmu")) / 1000
        b = os.path.getsize(os.path.join(nat, ".pythonfmu", f"{name}.fmu")) / 1000
        print(f"   {name:12s} native {a:6.1f}   pythonfmu {b:6.1f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10_000, help="macro steps of the closed loop (default 10000)")
    ap.add_argument("--repeat", type=int, default=3, help="timings per figure; the best is printed (default 3)")
    ap.add_argument("--only", choices=("beam", "loop", "sizes"), default=None, help="run one part only")
    args = ap.parse_args(argv)
    if args.only in (None, "beam"):
        beam_step(args)
    if args.only in (None, "loop"):
        closed_loop(args)
    if args.only in (None, "sizes", "loop"):
        sizes()
    return 0


if __name__ == "__main__":
    sys.exit(main())
