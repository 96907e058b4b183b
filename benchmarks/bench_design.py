"""Benchmark: time of the whole reduced passive LQG design (issue 3).

For N = 10, 50, 100, 200 prints the wall time of: model (assembly, elimination,
restriction), full-order Riccati, balancing, reduction + reduced design,
passivity certificate, closed-loop verification (eigenvalues + 100 s step
responses), and which step dominates. Target: N = 100 under 10 s.

Run: python benchmarks/bench_design.py [N ...]
"""
import sys
import time

from fmus.controller.design import design_reduced_controller
from fmus.parameters import PlantParameters
from fmus.plant import assemble_plant


def main(Ns):
    print(f"{'N':>4} {'states':>6} {'model':>7} {'riccati':>8} {'balance':>8} {'reduce':>8} {'passive':>8} "
          f"{'verify':>8} {'total':>8}  dominant   tail ratio")
    for N in Ns:
        t0 = time.perf_counter()
        plant = assemble_plant(PlantParameters(N=N))
        plant.restricted
        t_model = time.perf_counter() - t0
        d = design_reduced_controller(plant)
        t = dict(model=t_model, **d.timings)
        total = sum(t.values())
        dom = max(t, key=t.get)
        print(f"{N:4d} {plant.fom.nstates:6d} {t['model']:7.2f} {t['riccati_full']:8.2f} {t['balancing']:8.2f} "
              f"{t['reduction_and_reduced_design']:8.2f} {t['passivity']:8.2f} {t['verification']:8.2f} "
              f"{total:8.2f}  {dom:10s} {d.metrics['theta_b_tail_ratio']:.4f}")


if __name__ == "__main__":
    main([int(a) for a in sys.argv[1:]] or [10, 50, 100, 200])
