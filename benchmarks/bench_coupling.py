"""Benchmark: coupling algorithms on the closed-loop scenario over the full 100 s (issue 9).

For each coupling, prints steps (accepted / rejected), wall time, the maximum deviation of
object.q_2 (angular position at b) from the exact monolithic solution over the whole run and when
it occurs, the energy created by the coupling (sum of the bond residuals) and the energy
watchdog's verdict (all runs with policy 'warn', so that every run finishes):

* fixed step: jacobi, gauss-seidel, implicit at 10 / 5 / 2.5 ms;
* --step-control energy: jacobi and gauss-seidel at a few tolerances;
* ECCO: libcosim's ecco_algorithm step-size rule (power residual |u_a y_a - u_b y_b| at the
  communication point, level = largest residual x h, PI gains s = 0.8, kP = 0.2, kI = 0.15,
  no rejection) driving the same non-iterative Jacobi coupling, at abs = rel tolerance 1e-5
  (and 1e-6 with --full). libcosim itself cannot run ECCO on this system: its power bonds
  must be plain variable connections, and the bonds here need a sign (tip force) and an
  offset (reference torque) -- see docs/coupling.md;
* libcosim's own fixed-step algorithm on the exported SSP (BeamClamped + Object + Controller).

Targets (issue 9): energy-controlled jacobi reaches ECCO's accuracy with fewer steps than ECCO,
energy-controlled gauss-seidel with at most half; implicit the most accurate per unit wall time
(smallest max deviation x wall time).

Run: flock /tmp/bench.lock python benchmarks/bench_coupling.py [--full] [--quick]
"""
import argparse
import gc
import os
import sys
import tempfile
import time

import numpy as np

from orchestrator.engine.units import resolve_fmus
from orchestrator.engine.master import run_system
from orchestrator.spec.settings import WatchdogSettings
from orchestrator.commands.reference import monolithic_for_scenario
from orchestrator.store.csv import read_results
from orchestrator.interop.ssp import export_ssp, to_clamped
from orchestrator.spec.settings import StepControlSettings
from orchestrator.spec.scenario import load_scenario

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_ours(spec, paths, tmp, label, algorithm, h, step_control=None):
    out = os.path.join(tmp, label.replace(" ", "_").replace("=", ""))
    gc.collect()
    t0 = time.perf_counter()
    r = run_system(spec, out, algorithm=algorithm, step_size=h, progress=False, paths=paths,
                   watchdog=WatchdogSettings("warn"), step_control=step_control)
    wall = time.perf_counter() - t0
    d = read_results(os.path.join(out, "results.csv"))
    e = r.energy
    rej = e.get("step_control", {}).get("rejected", 0) if step_control else 0
    return {"label": label, "steps": r.steps, "rejected": rej, "wall": wall, "t": d["time"], "q": d["object.q_2"],
            "created": e["bond_residual_sum"], "watchdog": e["watchdog"]["status"]}


def run_libcosim(spec, paths, tmp, h, T):
    from orchestrator.interop.libcosim import ssp_samples

    ssp = export_ssp(spec, paths, os.path.join(tmp, f"cl_{h}.ssp"), step_size=h)
    every = max(1, int(round(0.01 / h)))
    gc.collect()
    t, q, wall = ssp_samples(ssp, "object", "q_2", h, T, every=every, step_from_ssp=True)
    return {"label": f"libcosim fixed step {h * 1e3:g} ms (SSP)", "steps": len(t) * every, "rejected": 0,
            "wall": wall, "t": np.concatenate([[0.0], t]), "q": np.concatenate([[0.0], q]), "created": float("nan"),
            "watchdog": "-"}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="also ECCO at tolerance 1e-6 (3e5 steps, slow)")
    ap.add_argument("--quick", action="store_true", help="fewer rows (for a smoke test)")
    args = ap.parse_args(argv)
    spec = load_scenario(os.path.join(ROOT, "scenarios", "closed_loop_step.toml"))
    T = spec.stop_time
    tmp = tempfile.mkdtemp(prefix="bench_coupling_")
    paths = resolve_fmus(spec)
    ref = monolithic_for_scenario(spec, "exact", step_size=0.001, paths=paths)
    t_ref, q_ref = ref["time"], ref["object.q_2"]
    peak = np.abs(q_ref).max()

    rows = []

    def show(r):
        dev = np.abs(r["q"] - np.interp(r["t"], t_ref, q_ref))
        r["dev"], r["dev_t"] = float(dev.max()), float(r["t"][dev.argmax()])
        rows.append(r)
        print(f"{r['label']:42s} {r['steps']:8d} {r['rejected']:5d} {r['wall']:8.2f} {r['dev']:11.3e} "
              f"{r['dev_t']:7.2f} {r['created']:11.3e}  {r['watchdog']:8s} {r['dev'] * r['wall']:10.3e}", flush=True)

    print(f"closed-loop scenario, N = 10, 0 .. {T:g} s; exact monolithic reference on a 1 ms grid "
          f"(peak |q_2| = {peak:.4f} rad), interpolated linearly onto each run's times")
    print(f"{'run':42s} {'steps':>8s} {'rej':>5s} {'wall[s]':>8s} {'max dev':>11s} {'at t':>7s} "
          f"{'created[J]':>11s}  {'watchdog':8s} {'dev*wall':>10s}")
    fixed = [("jacobi", 0.01), ("jacobi", 0.005), ("jacobi", 0.0025), ("gauss-seidel", 0.01),
             ("gauss-seidel", 0.005), ("implicit", 0.01), ("implicit", 0.005), ("implicit", 0.0025)]
    if args.quick:
        fixed = [("jacobi", 0.01), ("gauss-seidel", 0.01), ("implicit", 0.01)]
    for alg, h in fixed:
        show(run_ours(spec, paths, tmp, f"{alg} h = {h * 1e3:g} ms", alg, h))
    tols = {"jacobi": (1e-2, 5e-3, 3e-3, 1e-3, 5e-4), "gauss-seidel": (3e-2, 1e-2, 3e-3)}
    if args.quick:
        tols = {"jacobi": (1e-2,), "gauss-seidel": (3e-2,)}
    for alg, ts in tols.items():
        for tol in ts:
            show(run_ours(spec, paths, tmp, f"{alg} energy-controlled tol {tol:g}", alg, spec.step_size,
                          StepControlSettings("energy", tolerance=tol)))
    ecco_tols = (1e-5, 1e-6) if args.full else (1e-5,)
    for tol in ([] if args.quick else ecco_tols):
        show(run_ours(spec, paths, tmp, f"ECCO rule on jacobi tol {tol:g}", "jacobi", spec.step_size,
                      StepControlSettings("ecco", tolerance=tol, abs_tolerance=tol, min_step=1e-5, max_step=0.02,
                                          min_change=0.2, max_change=1.5)))
    clamped = to_clamped(spec)
    cpaths = resolve_fmus(clamped)
    for h in ((0.01,) if args.quick else (0.01, 0.005, 0.0025)):
        show(run_libcosim(clamped, cpaths, tmp, h, T))

    def get(prefix):
        return [r for r in rows if r["label"].startswith(prefix)]

    print()
    ecco = get("ECCO rule on jacobi tol 1e-05")
    if ecco:
        e = ecco[0]
        for alg, factor in (("jacobi", 1.0), ("gauss-seidel", 0.5)):
            ok = [r for r in get(f"{alg} energy-controlled") if r["dev"] <= e["dev"]]
            best = min(ok, key=lambda r: r["steps"]) if ok else None
            if best:
                print(f"{alg} energy-controlled at ECCO's accuracy ({e['dev']:.2e} rad): {best['steps']} steps "
                      f"({best['label']}, {best['dev']:.2e} rad) vs ECCO {e['steps']} steps: ratio "
                      f"{best['steps'] / e['steps']:.3f} (target < {factor:g})")
            else:
                print(f"{alg} energy-controlled: no tolerance reached ECCO's accuracy {e['dev']:.2e} rad")
    best = min(rows, key=lambda r: r["dev"] * r["wall"])
    imp = min(get("implicit"), key=lambda r: r["dev"] * r["wall"])
    print(f"most accurate per unit wall time (smallest max dev x wall): {best['label']} ({best['dev'] * best['wall']:.3e});"
          f" best implicit {imp['label']} ({imp['dev'] * imp['wall']:.3e})")
    for r in sorted(rows, key=lambda r: r["wall"]):   # the accuracy frontier: best deviation reached within a wall time
        better = [o for o in rows if o["wall"] <= r["wall"] and o["dev"] < r["dev"]]
        if not better:
            print(f"  frontier: {r['label']:42s} wall {r['wall']:7.2f} s  max dev {r['dev']:.3e}")
    print(f"(results in {tmp})")


if __name__ == "__main__":
    sys.exit(main())
