"""Accuracy figures quoted in the issue notes (the tests assert bounds; this prints the values).

* energy balance of the midpoint stepper, beam alone and clamped plant, 10^4 random held steps;
* eliminated ODE vs constrained step; clamp work;
* co-simulation: implicit vs monolithic midpoint (closed loop, 100 s), energy residuals;
  error ratios per halved step against the exact solution for implicit and jacobi;
  jacobi bond leak per step size; closed/open tail-variance ratio of object.q_2.

Run: python benchmarks/accuracy_report.py
"""
import os
import tempfile

import numpy as np

from fmus.beam.model import beam_model
from fmus.parameters import PlantParameters
from fmus.ph import MidpointStepper
from fmus.plant import assemble_plant
from orchestrator.engine.units import resolve_fmus
from orchestrator.engine.master import run_system
from orchestrator.commands.reference import monolithic_for_scenario
from orchestrator.store.csv import read_results
from orchestrator.spec.scenario import load_scenario

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def balance(system, x, steps=10_000, seed=0):
    st = MidpointStepper(system)
    rng = np.random.default_rng(seed)
    H0, E, worst, Hmax = system.energy(x), 0.0, 0.0, system.energy(x)
    Ec = 0.0
    for _ in range(steps):
        r = st.step(x, rng.standard_normal(system.ninputs), 0.01)
        x = r.x
        E += r.E_in - r.E_diss
        Ec += r.E_constraint
        H = system.energy(x)
        Hmax = max(Hmax, H)
        worst = max(worst, abs(H - H0 - E))
    return worst / Hmax, abs(Ec) / Hmax


def main():
    p = PlantParameters()
    plant = assemble_plant(p)
    b = beam_model(p).system
    rb, _ = balance(b, np.random.default_rng(1).standard_normal(b.nstates) * 0.1)
    rp, rc = balance(plant.fom, plant.initial_state(0.02, 0.05))
    print(f"midpoint energy balance, 10^4 steps: beam {rb:.2e}, clamped plant {rp:.2e} (relative); clamp work {rc:.2e}")
    x = plant.initial_state(0.01, -0.03)
    z = plant.from_physical(x, "eliminated")
    sf, se = MidpointStepper(plant.fom), MidpointStepper(plant.eliminated)
    rng = np.random.default_rng(2)
    worst = 0.0
    for _ in range(2000):
        u = rng.standard_normal(3)
        x, z = sf.step(x, u, 0.02).x, se.step(z, u, 0.02).x
        worst = max(worst, np.abs(plant.X_eliminated @ z - x).max() / np.abs(x).max())
    print(f"eliminated ODE vs constrained step, 2000 steps: {worst:.2e} relative")

    tmp = tempfile.mkdtemp(prefix="acc_")
    spec = load_scenario(os.path.join(ROOT, "scenarios", "closed_loop_step.toml"))
    paths = resolve_fmus(spec)
    res = run_system(spec, os.path.join(tmp, "cl"), algorithm="implicit", progress=False, paths=paths)
    q = read_results(os.path.join(tmp, "cl", "results.csv"))["object.q_2"]
    qr = monolithic_for_scenario(spec, "midpoint", paths=paths)["object.q_2"]
    e = res.energy
    print(f"closed loop, implicit, 100 s: max |q_2 - monolithic midpoint| / max|q_2| = "
          f"{np.abs(q - qr).max() / np.abs(qr).max():.2e}; total energy residual {abs(e['total_residual']):.2e} J of "
          f"{e['energy_scale']:.2e} J; max bond residual {max(abs(v) for v in e['bonds'].values()):.2e} J")
    ol = load_scenario(os.path.join(ROOT, "scenarios", "open_loop_step.toml"))
    run_system(ol, os.path.join(tmp, "ol"), algorithm="implicit", progress=False)
    o = read_results(os.path.join(tmp, "ol", "results.csv"))
    tail = o["time"] >= 50
    print(f"tail variance of object.q_2 over [50, 100] s, closed / open: {np.var(q[tail]) / np.var(o['object.q_2'][tail]):.4f}")
    for alg in ("implicit", "jacobi", "gauss-seidel"):
        errs, leaks = [], []
        for h in (0.04, 0.02, 0.01, 0.005):
            r = run_system(spec, os.path.join(tmp, f"{alg}{h}"), algorithm=alg, step_size=h, stop_time=2.0,
                           progress=False, paths=paths)
            d = read_results(os.path.join(tmp, f"{alg}{h}", "results.csv"))
            ex = monolithic_for_scenario(spec, "exact", stop_time=2.0, step_size=h, paths=paths)
            errs.append(np.abs(d["object.q_2"] - ex["object.q_2"]).max())
            leaks.append(sum(r.energy["bonds_abs"].values()))
        ratios = np.array(errs[:-1]) / np.array(errs[1:])
        print(f"{alg:12s} error vs exact (h = 0.04 .. 0.005): {', '.join(f'{v:.2e}' for v in errs)}; "
              f"ratios {', '.join(f'{v:.2f}' for v in ratios)}; |bond residual| sum {', '.join(f'{v:.1e}' for v in leaks)} J")


if __name__ == "__main__":
    main()
