"""Benchmark: time and memory of instantiate/step/free cycles of each FMU, both backends (issues 8, 17).

Builds the four FMUs (default plant) of both backends into a temporary folder,
plus a minimal FMU made by pythonfmu's own builder and export library (one Real,
no numpy) as a reference for what pythonfmu's runtime keeps per instantiation.
Each FMU runs in a fresh subprocess: one fmpy ``FMU2Slave`` (the library loaded
once, as a host would), 50 warm-up cycles, then N cycles of instantiate ->
setupExperiment -> enter/exit initialisation -> one doStep -> terminate ->
freeInstance. Printed per FMU:

* ``cycle``: wall time of one cycle (mean over the N cycles);

* ``rss``: growth of the resident set over the N cycles (``/proc/self/statm``);
* ``rss_trim``: the same after ``malloc_trim(0)`` (memory freed but not yet
  returned to the system by the C allocator is not a leak);
* ``objects``: growth of the number of objects the garbage collector tracks;
* ``sys.path``: its length before and after.

With ``--unit`` the cycles go through :class:`orchestrator.engine.fmu.FmuUnit` (the
master's wrapper: model description parsed and fmpy objects created per cycle).

Run: flock /tmp/bench.lock python benchmarks/bench_fmu_memory.py [cycles] [--unit] > docs/fmu_cycles.txt
"""
import ctypes
import gc
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NAMES = ["Beam", "BeamClamped", "Object", "Controller"]

MINIMAL = '''
from pythonfmu import Fmi2Causality, Fmi2Slave, Real


class Minimal(Fmi2Slave):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.x = 0.0
        self.register_variable(Real("x", causality=Fmi2Causality.output))

    def do_step(self, t, h):
        self.x += h
        return True
'''


def _rss_kib():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1024


def _trim():
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except OSError:  # not glibc
        pass


def child(path, cycles, use_unit):
    """Run in the subprocess: the cycles on one FMU; prints one JSON line."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    if use_unit:
        from orchestrator.engine.fmu import FmuUnit

        def cycle(i):
            u = FmuUnit(path, "unit")
            u.initialize(0.0)
            u.do_step(0.0, 0.01)
            u.close()
    else:
        md = read_model_description(path)
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(path, unzipdir=tempfile.mkdtemp(prefix="fmumem_")),
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName="unit")
        from orchestrator.engine.fmu import keep_pythonfmu_exit_safe
        keep_pythonfmu_exit_safe(fmu)

        def cycle(i):
            fmu.instantiate(loggingOn=False)
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
            fmu.exitInitializationMode()
            fmu.doStep(0.0, 0.01)
            fmu.terminate()
            fmu.fmi2FreeInstance(fmu.component)

    for i in range(50):
        cycle(i)
    gc.collect()
    _trim()
    r0, o0, p0 = _rss_kib(), len(gc.get_objects()), len(sys.path)
    t0 = time.perf_counter()
    for i in range(cycles):
        cycle(i)
    dt = (time.perf_counter() - t0) / cycles
    gc.collect()
    r1 = _rss_kib()
    _trim()
    r2 = _rss_kib()
    print("RESULT " + json.dumps({"cycle_s": dt, "rss_kib": r1 - r0, "rss_trim_kib": r2 - r0, "objects": len(gc.get_objects()) - o0,
                                  "sys_path": [p0, len(sys.path)]}))


def build(out):
    from fmus.parameters import PlantParameters
    from fmus.packaging.build import build_fmus
    from pythonfmu.builder import FmuBuilder

    paths = {f"{n} (pythonfmu)": p for n, (p, _) in build_fmus(PlantParameters(), 4, out).items()}
    native = build_fmus(PlantParameters(), 4, os.path.join(out, "native"), backend="native")
    paths.update({f"{n} (native)": p for n, (p, _) in native.items()})
    src = os.path.join(out, "minimal_slave.py")
    with open(src, "w") as f:
        f.write(MINIMAL)
    paths["pythonfmu minimal (reference)"] = str(FmuBuilder.build_FMU(src, dest=os.path.join(out, "Minimal.fmu")))
    return paths


def main(cycles, use_unit):
    with tempfile.TemporaryDirectory(prefix="bench_fmu_memory_") as out:
        paths = build(out)
        via = "orchestrator.engine.fmu.FmuUnit" if use_unit else "one fmpy FMU2Slave"
        print(f"instantiate/step/free cycles: {cycles} per FMU, each with one doStep, via {via}; fresh process per FMU")
        print(f"{'FMU':<32}{'cycle':>10}{'rss growth':>14}{'after trim':>14}{'per cycle':>12}{'gc objects':>12}  sys.path")
        worst = 0.0
        for name, path in paths.items():
            cmd = [sys.executable, __file__, "--child", path, str(cycles)] + (["--unit"] if use_unit else [])
            r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
            lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
            if r.returncode != 0 or not lines:
                print(f"{name:<32} FAILED (exit {r.returncode}): {r.stderr.strip()[-300:]}")
                worst = float("inf")
                continue
            d = json.loads(lines[-1][7:])
            if name.split()[0] in NAMES:
                worst = max(worst, d["rss_trim_kib"])
            print(f"{name:<32}{d['cycle_s'] * 1e3:>7.3f} ms{d['rss_kib'] / 1024:>11.2f} MB{d['rss_trim_kib'] / 1024:>11.2f} MB"
                  f"{d['rss_trim_kib'] / cycles:>9.2f} KB{d['objects']:>12d}  {d['sys_path'][0]} -> {d['sys_path'][1]}")
        verdict = "meets" if worst < 1024 else "MISSES"
        print(f"largest growth after trim among the suite's FMUs: {worst / 1024:.2f} MB over {cycles} cycles "
              f"({verdict} the target < 1 MB)")
        return 0 if worst < 1024 else 1


if __name__ == "__main__":
    args = sys.argv[1:]
    if args and args[0] == "--child":
        child(args[1], int(args[2]), "--unit" in args)
    else:
        n = int(next((a for a in args if a.isdigit()), 1000))
        sys.exit(main(n, "--unit" in args))
