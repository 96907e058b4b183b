"""Benchmark: one Beam doStep plus its input/output exchange, through fmpy and under libcosim (issue 4).

For N = 10, 100, 1000 builds Beam.fmu (cached in build/bench_fmus/N*), then times
a loop of set 7 inputs -> doStep -> get 10 outputs through fmpy, and the same
loop under libcosim (override manipulator sets the inputs, last-value observer
reads the outputs, one execution step). Prints microseconds per step and the
ratio N = 1000 / N = 10 (target <= 3 for fmpy).

Run: python benchmarks/bench_fmus.py [steps]
"""
import os
import sys
import time

import numpy as np

from fmus.parameters import PlantParameters
from fmus.packaging.build import build_fmus
from orchestrator.engine.fmu import FmuUnit
from orchestrator.interop.libcosim import LibcosimUnit

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def fmpy_loop(path, steps, h=0.01):
    u = FmuUnit(path, "beam")
    u.initialize(0.0)
    ins = [u.ref(n) for n in u.names("input")]
    outs = [u.ref(n) for n in u.names("output")]
    vals = list(np.linspace(0.1, 0.7, len(ins)))
    t = 0.0
    for _ in range(10):
        u.set_real(ins, vals); u.do_step(t, h); u.get_real(outs); t += h
    t0 = time.perf_counter()
    for _ in range(steps):
        u.set_real(ins, vals)
        u.do_step(t, h)
        u.get_real(outs)
        t += h
    dt = (time.perf_counter() - t0) / steps
    u.close()
    return dt


def libcosim_loop(path, steps, h=0.01):
    u = LibcosimUnit(path, h, "beam")
    ins, outs = u.names("input"), u.names("output")
    vals = list(np.linspace(0.1, 0.7, len(ins)))
    u.step(10)
    t0 = time.perf_counter()
    for _ in range(steps):
        u.set(ins, vals)
        u.step(1)
        u.get(outs)
    return (time.perf_counter() - t0) / steps


def main(steps):
    res = {}
    for N in (10, 100, 1000):
        out = os.path.join(ROOT, "build", "bench_fmus", f"N{N}")
        path = build_fmus(PlantParameters(N=N), 4, out, names=["Beam"])["Beam"][0]
        res[N] = (fmpy_loop(path, steps), libcosim_loop(path, steps))
        print(f"N = {N:5d} ({4 * N} states): fmpy {res[N][0] * 1e6:8.1f} us/step   libcosim {res[N][1] * 1e6:8.1f} us/step")
    print(f"ratio N=1000 / N=10: fmpy {res[1000][0] / res[10][0]:.2f}x (target <= 3x), "
          f"libcosim {res[1000][1] / res[10][1]:.2f}x")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 3000)
