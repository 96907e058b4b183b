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
   also with the reference row formatter, ``repr`` of each number); targets: jacobi <= 30 us per
   macro step, implicit <= 2x jacobi (``run_system`` takes the compiled block-stepping kernel,
   orchestrator/engine/kernel.py);
3. the size of each FMU (target < 100 KB for the native ones);
4. ("peers") the constraint-free system exported as SSP (BeamClamped + Object + Controller): our jacobi
   (``run_system`` with the scenario's recording) against libcosim's fixed-step algorithm and ecos
   (ecospy; skipped with the reason when ecospy or the OS's libtbb.so.12 is missing) on the same native
   FMUs, CPU time per macro step (libcosim and ecos in a child process, as they run by default and
   confined to one CPU; ours also on one CPU), and, with valgrind, the instructions per macro step of
   ours and of ecos (callgrind, the difference of two run lengths, so start-up cancels); targets: ours
   fewer instructions than ecos and less CPU time than both.

With ``--json docs/timings.json`` the figures and the quotes the documents make of them are written
into that file's section "bench_native" (benchmarks/timings.py; tests/unit/test_docs_numbers.py checks
the quotes).

Times are CPU time of this process (``time.process_time``: libcosim's worker
threads included), best of the repeats; wall-clock figures are printed beside
them, as on a shared machine they are inflated by the other processes.

Run: flock /tmp/bench.lock python benchmarks/bench_native.py [--steps 10000] [--repeat 3] [--only peers] [--json docs/timings.json]
"""
import argparse
import gc
import os
import shutil
import sys
import tempfile
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy, as `python -m orchestrator` sets it

import numpy as np  # noqa: E402

from fmus.parameters import PlantParameters  # noqa: E402
from fmus.packaging.build import build_fmus  # noqa: E402
from orchestrator.engine.fmu import FmuUnit  # noqa: E402
from orchestrator.engine.master import run_system  # noqa: E402
from orchestrator.interop.ssp import export_ssp, to_clamped  # noqa: E402
from orchestrator.spec.scenario import load_scenario  # noqa: E402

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
    return {str(N): v for N, v in res.items()}


def _ours(args, s, alg, fmu_dir, tmp, every=1, steps=None):
    """(CPU s per step, wall s per step, wall s inside FMI calls per step, FMI calls per step) of ``run_system``.

    CPU time per step = (least CPU of the runs of ``steps`` - least CPU of the runs of steps / 10) / (0.9 steps),
    each the least of ``--repeat`` runs, interleaved; so the set-up of a run (extraction, instantiation) cancels."""
    steps, h = steps or args.steps, 0.01
    paths = {n: os.path.join(fmu_dir, u.fmu) for n, u in s.units.items()}
    cpu = {steps // 10: [], steps: []}
    loop = []
    for i in range(args.repeat):
        for n in (steps // 10, steps):
            gc.collect()
            c0 = time.process_time()
            r = run_system(s, os.path.join(tmp, f"{s.name}_{alg}_{every}_{i}_{n}"), algorithm=alg, stop_time=n * h,
                           step_size=h, progress=False, record_every=every, paths=paths)
            cpu[n].append(time.process_time() - c0)
        e = r.energy
        loop.append((e["loop_time_s"] / steps, e["loop_fmi_call_time_s"] / steps, e["loop_fmi_calls"] / steps))
    return ((min(cpu[steps]) - min(cpu[steps // 10])) / (steps - steps // 10),) + min(loop)


def _native_fmus():
    fmu_dir = os.path.join(ROOT, "build", "fmus-native")
    build_fmus(PlantParameters(), 4, fmu_dir, backend="native")
    return fmu_dir, load_scenario(os.path.join(ROOT, "scenarios", "closed_loop_step.toml"))


def closed_loop(args):
    steps, h = args.steps, 0.01
    fmu_dir, spec = _native_fmus()
    tmp = tempfile.mkdtemp(prefix="bench_native_")
    print(f"2. closed-loop scenario, native units, N = 10, {steps} macro steps of {h} s, best of {args.repeat}")
    per = {}
    for alg in ("jacobi", "implicit"):
        for every in (1, 100):
            cpu, dt, fmi, calls = _ours(args, spec, alg, fmu_dir, tmp, every)
            per[alg, every] = cpu
            print(f"   ours {alg:9s} record every {every:3d} step(s): {cpu * 1e6:7.1f} us/step CPU "
                  f"(wall {dt * 1e6:6.1f} us; {calls:4.1f} FMI calls, wall {fmi * 1e6:5.1f} us inside them)")
    from orchestrator.store import csv as csv_store
    fast, csv_store._orjson = csv_store._orjson, None      # the reference formatter: repr of each number
    try:
        cpu_repr = _ours(args, spec, "jacobi", fmu_dir, tmp, 1)[0]
    finally:
        csv_store._orjson = fast
    print(f"   ours jacobi    record every   1 step(s), rows formatted by repr: {cpu_repr * 1e6:7.1f} us/step CPU; "
          f"recording every step costs {(per['jacobi', 1] - per['jacobi', 100]) * 1e6:.1f} us/step "
          f"({(cpu_repr - per['jacobi', 100]) * 1e6:.1f} us with repr)"
          + ("" if fast is not None else " [orjson not installed: repr used for both]"))
    print(f"   implicit / jacobi = {per['implicit', 1] / per['jacobi', 1]:.2f} (recording every step), "
          f"{per['implicit', 100] / per['jacobi', 100]:.2f} (every 100th) (target <= 2)")
    return {f"{alg}_every_{every}": v for (alg, every), v in per.items()} | {"jacobi_every_1_repr": cpu_repr}


def peers(args):
    """The constraint-free system of the exported SSP: ours against libcosim and ecos on the same native FMUs,
    CPU time per macro step (ours: run_system with the scenario's recording, the compiled kernel) and, with
    valgrind, instructions per macro step of ours and of ecos (callgrind; load-independent)."""
    steps, h = args.peer_steps, 0.01
    fmu_dir, spec = _native_fmus()
    tmp = tempfile.mkdtemp(prefix="bench_native_")
    clamped = to_clamped(spec)
    paths = {n: os.path.join(fmu_dir, u.fmu) for n, u in clamped.units.items()}
    print(f"4. the constraint-free system (BeamClamped + Object + Controller, the exported SSP), same native FMUs, "
          f"{steps} macro steps of {h} s, best of {args.repeat}")
    jc = {every: _ours(args, clamped, "jacobi", fmu_dir, tmp, every, steps) for every in (1, 100)}
    cpu0 = sorted(os.sched_getaffinity(0))[0]
    allowed = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {cpu0})
    try:
        jc1 = _ours(args, clamped, "jacobi", fmu_dir, tmp, 1, steps)
    finally:
        os.sched_setaffinity(0, allowed)
    bare = _bare(clamped, paths, "jacobi", steps, h, args.repeat)
    bare_py = _bare(clamped, paths, "jacobi", steps, h, args.repeat, kernel=False)
    ssp = export_ssp(clamped, paths, os.path.join(tmp, "closed_loop.ssp"))
    lc, lc_wall = _libcosim(ssp, steps, h, args.repeat, None)
    lc1, lc1_wall = _libcosim(ssp, steps, h, args.repeat, cpu0)
    out = {"ours_every_1": jc[1][0], "ours_every_100": jc[100][0], "ours_every_1_one_cpu": jc1[0],
           "ours_algorithm_alone": bare[0], "ours_algorithm_alone_python": bare_py[0], "libcosim": lc,
           "libcosim_one_cpu": lc1}
    print(f"   ours jacobi, recording every step     {jc[1][0] * 1e6:7.1f} us/step CPU (wall {jc[1][1] * 1e6:6.1f}); "
          f"on one CPU {jc1[0] * 1e6:.1f} (wall {jc1[1] * 1e6:.1f})")
    print(f"   ours jacobi, recording every 100th    {jc[100][0] * 1e6:7.1f} us/step CPU (wall {jc[100][1] * 1e6:6.1f})")
    print(f"   ours jacobi, the algorithm alone      {bare[0] * 1e6:7.1f} us/step CPU (the kernel, no observer, no "
          f"recording); its Python path {bare_py[0] * 1e6:.1f} us ({bare_py[1] * 1e6:.1f} us inside the "
          f"{bare_py[2]:.0f} FMI calls)")
    print(f"   libcosim fixed-step (no observer)     {lc * 1e6:7.1f} us/step CPU (wall {lc_wall * 1e6:6.1f}); "
          f"its worker threads on one CPU {lc1 * 1e6:.1f} (wall {lc1_wall * 1e6:.1f})")
    why = ecos_missing()
    if why is not None:
        print(f"   ecos: skipped ({why})")
        out["ecos_skipped"] = why
    else:
        ec, ec_wall = _ecos(ssp, steps, h, args.repeat, None)
        ec1, ec1_wall = _ecos(ssp, steps, h, args.repeat, cpu0)
        out.update(ecos=ec, ecos_one_cpu=ec1)
        print(f"   ecos fixed-step (ecospy, no observer) {ec * 1e6:7.1f} us/step CPU (wall {ec_wall * 1e6:6.1f}); "
              f"on one CPU {ec1 * 1e6:.1f} (wall {ec1_wall * 1e6:.1f})")
    for peer in ("libcosim", "ecos"):
        if peer in out:
            print(f"   ours / {peer} CPU time = {out['ours_every_1'] / out[peer]:.2f} (ours recording every step; "
                  f"target < 1); both on one CPU: {out['ours_every_1_one_cpu'] / out[peer + '_one_cpu']:.2f}")
    if args.no_callgrind or shutil.which("valgrind") is None:
        print("   instructions: skipped (" + ("--no-callgrind" if args.no_callgrind else "valgrind is not installed") + ")")
        return out
    from bench_master_instructions import ecos_instructions, per_step

    short, long = args.callgrind_steps
    ours_i = per_step(ROOT, fmu_dir, "clamped:jacobi:run", short, long)
    out["ours_instructions"] = ours_i
    line = (f"   instructions per macro step (callgrind, ({long} - {short}) steps): ours (run_system, recording every "
            f"step) {ours_i / 1e3:.1f} k")
    if "ecos" in out:
        ec_i = (ecos_instructions(ssp, long) - ecos_instructions(ssp, short)) / (long - short)
        out["ecos_instructions"] = ec_i
        line += f", ecos {ec_i / 1e3:.1f} k; ours / ecos = {ours_i / ec_i:.2f} (target < 1)"
    print(line)
    return out


def _bare(spec, paths, algorithm, steps, h, repeat, kernel=True):
    """(CPU s per step, wall s inside FMI calls per step, FMI calls per step) of the coupling algorithm alone,
    no observer (what libcosim's and ecos' figures without observers compare with), best of repeat:
    ``kernel``: its ``steps`` in blocks of 500 through the compiled kernel (as run_system takes them), else
    its Python ``step`` in a loop (then the FMI calls are timed; the kernel's are not)."""
    from orchestrator.engine.algorithms import Coupling, make_algorithm
    from orchestrator.engine.kernel import attach_kernel
    from orchestrator.engine.observers import EnergyMonitor
    from orchestrator.spec.grid import TimeGrid

    best_ = None
    for _ in range(repeat):
        units = {n: FmuUnit(paths[n], n) for n in spec.units}
        try:
            for n, u in spec.units.items():
                units[n].initialize(0.0, u.parameters)
            c = Coupling(spec, units, watch=list(spec.record) + EnergyMonitor.watched(units))
            alg = make_algorithm(algorithm, c)
            alg.initialize(0.0)
            if kernel:
                why = attach_kernel(alg)
                if why is not None:
                    raise RuntimeError(f"the kernel cannot run this system: {why}")
                alg.steps(np.arange(1) * h, h)   # the first step of a step size goes through Python (the probes)
                pts = TimeGrid((steps + 1) * h, h, 1e8).points(1, steps + 1)
            f0, n0 = sum(u.call_time for u in units.values()), sum(u.calls for u in units.values())
            gc.collect()
            c0 = time.process_time()
            if kernel:
                for k in range(0, steps, 500):
                    done, err = alg.steps(pts[k:min(k + 500, steps)], h)
                    if err is not None:
                        raise err
            else:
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
    out = {}
    for name in NAMES:
        a = os.path.getsize(os.path.join(nat, f"{name}.fmu")) / 1000
        b = os.path.getsize(os.path.join(nat, ".pythonfmu", f"{name}.fmu")) / 1000
        out[name] = {"native": a, "pythonfmu": b}
        print(f"   {name:12s} native {a:6.1f}   pythonfmu {b:6.1f}")
    return out


def claims(m: dict, args) -> list:
    """The quotes docs/native.md and README.md make of these figures (see benchmarks/timings.py)."""
    us = lambda x: f"{x * 1e6:.1f} us"
    out = []
    b = m.get("beam")
    if b:
        for N in ("10", "100", "1000"):
            r = b[N]
            out.append(("docs/native.md", f"| N = {N} | {r['nat_raw'] * 1e6:.2f} us | {r['nat_lean'] * 1e6:.2f} us | "
                        f"{r['nat_fmpy'] * 1e6:.2f} us | {r['py_raw'] * 1e6:.1f} us | {r['py_fmpy'] * 1e6:.1f} us |",
                        f"one Beam step with I/O, N = {N}"))
        out.append(("README.md", f"| about {b['10']['py_raw'] * 1e6:.0f} us | about {b['10']['nat_raw'] * 1e6:.1f} us",
                    "one Beam step, bare ctypes loop, N = 10"))
        r10, r1k = b["10"], b["1000"]
        out.append(("docs/native.md", f"Native is **{r10['py_raw'] / r10['nat_raw']:.1f}x** faster than pythonfmu at N = 10 "
                    f"through bare ctypes calls ({r10['py_lean'] / r10['nat_lean']:.1f}x through `exchange_step`, "
                    f"{r10['py_fmpy'] / r10['nat_fmpy']:.1f}x through fmpy's wrappers", "pythonfmu / native, N = 10"))
        out.append(("docs/native.md", f"Native N = 1000 costs **{r1k['nat_raw'] / r10['nat_raw']:.1f}x** N = 10 through "
                    f"bare calls", "native N = 1000 / N = 10, raw"))
    lp = m.get("loop")
    if lp:
        out.append(("docs/native.md", f"| our jacobi | **{us(lp['jacobi_every_1'])}** | {us(lp['jacobi_every_100'])} |",
                    "closed loop, jacobi, per macro step"))
        out.append(("docs/native.md", f"| our implicit | {us(lp['implicit_every_1'])} | {us(lp['implicit_every_100'])} |",
                    "closed loop, implicit, per macro step"))
        out.append(("docs/native.md", f"implicit / jacobi = {lp['implicit_every_1'] / lp['jacobi_every_1']:.2f}",
                    "closed loop, recording every step"))
        out.append(("docs/native.md", f"Recording every step costs {(lp['jacobi_every_1'] - lp['jacobi_every_100']) * 1e6:.1f} "
                    f"us per macro step with this formatter and {(lp['jacobi_every_1_repr'] - lp['jacobi_every_100']) * 1e6:.1f}"
                    " us with `repr`", "closed loop, jacobi, every step - every 100th"))
        out.append(("README.md", f"about {lp['jacobi_every_1'] * 1e6:.0f} us (implicit: about "
                    f"{lp['implicit_every_1'] * 1e6:.0f} us)", "closed loop per macro step, native"))
    z = m.get("sizes_kb")
    if z:
        nat = [v["native"] for v in z.values()]
        py = [v["pythonfmu"] for v in z.values()]
        out.append(("docs/native.md", f"{min(nat):.1f}-{max(nat):.1f} KB native", "FMU sizes, native"))
        out.append(("docs/native.md", f"{min(py):.1f}-{max(py):.1f} KB for the pythonfmu ones", "FMU sizes, pythonfmu"))
        out.append(("README.md", f"| FMU size | about {round(sum(py) / len(py), -1):.0f} KB | about "
                    f"{round(sum(nat) / len(nat), -1):.0f} KB |", "FMU sizes, means"))
    p = m.get("peers")
    if p:
        out.append(("docs/native.md", f"| ours, `run_system` (recording every step) | {us(p['ours_every_1'])} | "
                    f"{us(p['ours_every_1_one_cpu'])} |", "constraint-free SSP system, ours"))
        out.append(("docs/native.md", f"| ours, the coupling algorithm alone (the kernel, no observer) | "
                    f"{us(p['ours_algorithm_alone'])} | |", "constraint-free SSP system, ours without observers"))
        out.append(("docs/native.md", f"| libcosim (fixed step, no observer) | {us(p['libcosim'])} | "
                    f"{us(p['libcosim_one_cpu'])} |", "constraint-free SSP system, libcosim"))
        if "ecos" in p:
            out.append(("docs/native.md", f"| ecos (ecospy, fixed step, no observer) | {us(p['ecos'])} | "
                        f"{us(p['ecos_one_cpu'])} |", "constraint-free SSP system, ecos"))
        for peer in ("libcosim", "ecos"):
            if peer in p:
                out.append(("docs/native.md", f"ours / {peer} = {p['ours_every_1'] / p[peer]:.2f}",
                            f"constraint-free SSP system, CPU time, ours recording every step / {peer}"))
        if "ours_instructions" in p and "ecos_instructions" in p:
            out.append(("docs/native.md", f"ours {p['ours_instructions'] / 1e3:.1f} k, ecos "
                        f"{p['ecos_instructions'] / 1e3:.1f} k instructions per macro step",
                        "constraint-free SSP system, callgrind"))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10_000, help="macro steps of the closed loop (default 10000)")
    ap.add_argument("--repeat", type=int, default=3, help="timings per figure; the best is printed (default 3)")
    ap.add_argument("--only", choices=("beam", "loop", "sizes", "peers"), default=None, help="run one part only")
    ap.add_argument("--peer-steps", type=int, default=30_000, help="peers: macro steps of each system (default 30000, "
                    "300 s: the constraint-free jacobi stays within the energy watchdog's tolerance until about 358 s)")
    ap.add_argument("--no-callgrind", action="store_true", help="peers: skip the instruction counts (valgrind)")
    ap.add_argument("--callgrind-steps", type=int, nargs=2, default=(300, 1500), metavar=("SHORT", "LONG"),
                    help="peers: the two run lengths whose difference the instruction counts are taken over")
    ap.add_argument("--json", default=None, metavar="FILE", help="write the figures to FILE (section \"bench_native\" "
                    "of the docs' timing file, see benchmarks/timings.py)")
    args = ap.parse_args(argv)
    measured = {}
    if args.only in (None, "beam"):
        measured["beam"] = beam_step(args)
    if args.only in (None, "loop"):
        measured["loop"] = closed_loop(args)
    if args.only in (None, "sizes", "loop"):
        measured["sizes_kb"] = sizes()
    if args.only in (None, "peers"):
        measured["peers"] = peers(args)
    if args.json:
        from timings import update_section

        update_section(args.json, "bench_native", measured,
                       " ".join(["python benchmarks/bench_native.py", *(sys.argv[1:] if argv is None else argv)]),
                       lambda m: claims(m, args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
