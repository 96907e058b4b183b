"""Benchmark: midpoint stepper cost per step and model assembly time (issue 2).

Prints
* cost per step of the beam's implicit-midpoint stepper (boundary + distributed inputs held)
  for N = 10, 100, 1000, and the ratio N=1000 / N=10 (target <= 10);
* the same for the whole constrained plant (clamp multipliers solved each step);
* time to assemble + eliminate + restrict for N = 10, 100, 400;
* the lowest two frequencies for N = 10 ... 400 and the observed convergence order.

Run: python benchmarks/bench_plant.py
"""
import time

import numpy as np

from fmus.beam.model import beam_model
from fmus.parameters import PlantParameters
from fmus.ph import MidpointStepper
from fmus.plant import assemble_plant


def per_step(system, steps, h=0.01, repeats=3):
    st = MidpointStepper(system)
    rng = np.random.default_rng(0)
    u = rng.standard_normal(system.ninputs)
    x = np.zeros(system.nstates)
    st.step(x, u, h)  # factorise outside the timing
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            x = st.step(x, u, h).x
        best = min(best, (time.perf_counter() - t0) / steps)
    return best


def main():
    print("midpoint stepper, cost per step (best of 3)")
    beam = {}
    plantc = {}
    for N in (10, 100, 1000):
        p = PlantParameters(N=N)
        beam[N] = per_step(beam_model(p).system, 2000)
        plantc[N] = per_step(assemble_plant(p).fom, 2000)
        print(f"  N = {N:5d}: beam {beam[N] * 1e6:8.1f} us   constrained plant {plantc[N] * 1e6:8.1f} us")
    print(f"  ratio N=1000 / N=10: beam {beam[1000] / beam[10]:.2f}x, plant {plantc[1000] / plantc[10]:.2f}x (target <= 10x)")

    print("assemble + eliminate + restrict")
    for N in (10, 100, 400):
        t0 = time.perf_counter()
        pl = assemble_plant(PlantParameters(N=N))
        t1 = time.perf_counter()
        pl.eliminated
        t2 = time.perf_counter()
        pl.restricted
        t3 = time.perf_counter()
        print(f"  N = {N:4d} ({pl.fom.nstates} states): assemble {t1 - t0:.3f} s, eliminate {t2 - t1:.3f} s, "
              f"restrict {t3 - t2:.3f} s, total {t3 - t0:.3f} s")

    print("lowest frequencies |Im lambda| [rad/s] (design model)")
    Ns = (10, 20, 40, 80, 160, 320, 400)
    F = []
    for N in Ns:
        s = assemble_plant(PlantParameters(N=N)).restricted
        lam = np.linalg.eigvals(s.A)
        f = np.sort(np.abs(lam.imag[lam.imag > 1e-9]))[:2]
        F.append(f)
        print(f"  N = {N:4d}: {f[0]:.6f} {f[1]:.6f}")
    F = np.array(F[:-1])  # the doubling sequence 10 ... 320
    d = np.abs(np.diff(F, axis=0))
    orders = np.log2(d[:-1] / d[1:])
    print("  observed order log2(d_k / d_k+1) over the doubling sequence 10..320: first mode",
          np.round(orders[:, 0], 2), " second mode", np.round(orders[:, 1], 2))


if __name__ == "__main__":
    main()
