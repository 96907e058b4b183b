"""Benchmark: cost of the reduced passive LQG design (issue 10, item 7) and the design comparison table.

Part 1 -- wall time per step and peak memory, each N in a fresh process (default design,
order 4, reduction 'ecm'): model (assembly + the design model: dense restricted plant for
4N <= 400, structured sparse plant + pH modal projection above), full-order Riccati, balancing,
reduced design, certificate, then the verification on the full plant (closed-loop spectrum and
the theta_b step responses) and the full-order checks, which are reported apart from the design.

Margins (:func:`fmus.controller.baselines.margins_on_meshes`: design mesh and refined true plant) and,
for N <= 100, the baseline table (:func:`fmus.controller.baselines.baseline_suite`) are timed after the
design, and their ratio to design + verification is printed (target: margins at most 2x at N = 100).

Part 2 -- default vs previous default (Qt = I in design coordinates, Rt = 1e-3 I, passivity
'check') vs pH-IRKA (seed 0) at each N: tail ratio, 5 % settling time, peak of theta_b,
certified passive, stabilising, wall time of the whole call.

Run under the shared lock: flock /tmp/bench.lock python benchmarks/bench_design.py
       [--cost N ...] [--compare N ...] [--markdown FILE]
"""
import argparse
import json
import os
import resource
import subprocess
import sys
import time

COST_NS = [10, 50, 100, 200, 400, 1000]
COMPARE_NS = [10, 20, 50, 100, 200]
STEPS = ("model", "riccati_full", "balancing", "phirka", "reduced_design", "certificate")


def one(N, reduction="ecm", previous=False, seed=0):
    """One design in this process; returns a JSON-ready dict."""
    from fmus.controller.design import PREVIOUS_DEFAULT, design_reduced_controller
    from fmus.parameters import PlantParameters
    from fmus.plant import assemble_plant

    t0 = time.perf_counter()
    plant = assemble_plant(PlantParameters(N=N))
    t_asm = time.perf_counter() - t0
    kw = {}
    if previous:
        p = dict(PREVIOUS_DEFAULT)
        kw = dict(state_weight=p["state_weight"], input_weight=p["input_weight"], passivity=p["passivity"],
                  theta_weight=p["theta_weight"], energy_weight=p["energy_weight"], model="dense")
    d = design_reduced_controller(plant, 4, reduction=reduction, seed=seed, **kw)
    total = time.perf_counter() - t0
    t = dict(d.timings)
    t["model"] = t.get("model", 0.0) + t_asm
    design = sum(t.get(k, 0.0) for k in STEPS)
    r = d.metrics["closed_response"]
    if not previous and reduction == "ecm":
        from fmus.controller import baselines as BL
        t1 = time.perf_counter()
        BL.margins_on_meshes(plant.params, d.controller)
        t["margins"] = time.perf_counter() - t1
        if 4 * N <= 400:
            t1 = time.perf_counter()
            BL.baseline_suite(plant, {"default": d.controller}, 100.0, 0.1, 4)
            t["baselines"] = time.perf_counter() - t1
    return {"N": N, "states": plant.fom.nstates, "route": d.route["design_model"], "timings": t,
            "design": design, "total": total, "tail": d.metrics["theta_b_tail_ratio"],
            "settling_5": r["settling_5"], "settling_2": r["settling_2"], "peak": r["peak"],
            "peak_time": r["peak_time"], "passive": d.checks["passive"], "stable": d.checks["stabilises_full_plant"],
            "max_re": d.closed_loop_max_real_part, "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def run_sub(N, **kw):
    args = [sys.executable, __file__, "--one", str(N)] + (["--previous"] if kw.get("previous") else []) + \
        ["--reduction", kw.get("reduction", "ecm"), "--seed", str(kw.get("seed", 0))]
    out = subprocess.run(args, capture_output=True, text=True, env=dict(os.environ, PYTHONWARNINGS="ignore"))
    if out.returncode != 0:
        return {"N": N, "error": (out.stderr.strip().splitlines() or ["?"])[-1]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def cost_table(Ns):
    lines = ["| N | states | model [s] | Riccati [s] | balancing [s] | reduced design [s] | certificate [s] | "
             "design total [s] | verification [s] | full-order checks [s] | margins [s] | baselines [s] | "
             "margins / (design + verification) | peak RSS [MB] | design model |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for N in Ns:
        r = run_sub(N)
        if "error" in r:
            lines.append(f"| {N} | | | | | | | failed: {r['error']} | | | | |")
            continue
        t = r["timings"]
        base = f"{t['baselines']:.2f}" if "baselines" in t else "not run (N > 100)"
        lines.append(f"| {N} | {r['states']} | {t['model']:.2f} | {t.get('riccati_full', 0):.2f} | "
                     f"{t.get('balancing', 0):.2f} | {t['reduced_design']:.3f} | {t['certificate']:.2f} | "
                     f"**{r['design']:.2f}** | {t['verification']:.2f} | {t.get('full_order_checks', 0):.2f} | "
                     f"{t.get('margins', 0):.2f} | {base} | "
                     f"{t.get('margins', 0) / (r['design'] + t['verification']):.2f} | {r['maxrss_mb']:.0f} | "
                     f"{r['route']} |")
        print(lines[-1], flush=True)
    return lines


def compare_table(Ns):
    lines = ["| N | design | tail ratio | 5 % settling [s] | peak [rad] (time [s]) | certified passive | "
             "stabilising | wall time [s] |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for N in Ns:
        for label, kw in (("default", {}), ("previous default", {"previous": True}),
                          ("pH-IRKA (seed 0)", {"reduction": "phirka"})):
            r = run_sub(N, **kw)
            if "error" in r:
                lines.append(f"| {N} | {label} | failed: {r['error']} | | | | | |")
            else:
                lines.append(f"| {N} | {label} | {r['tail']:.3g} | {r['settling_5']:.3g} | {r['peak']:.4f} "
                             f"({r['peak_time']:.2f}) | {'yes' if r['passive'] else 'no'} | "
                             f"{'yes' if r['stable'] else 'no'} | {r['total']:.2f} |")
            print(lines[-1], flush=True)
    return lines


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--previous", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--reduction", default="ecm", help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--cost", type=int, nargs="*", default=None, help=f"N for the cost table (default {COST_NS})")
    ap.add_argument("--compare", type=int, nargs="*", default=None,
                    help=f"N for the comparison table (default {COMPARE_NS})")
    ap.add_argument("--markdown", default=None, metavar="FILE", help="also write both tables to FILE")
    a = ap.parse_args()
    if a.one is not None:
        print(json.dumps(one(a.one, a.reduction, a.previous, a.seed)))
        return
    cost = cost_table(a.cost if a.cost is not None else COST_NS)
    comp = compare_table(a.compare if a.compare is not None else COMPARE_NS)
    if a.markdown:
        import platform
        with open(a.markdown, "w") as f:
            f.write("# Design cost and comparison (written by `flock /tmp/bench.lock python "
                    "benchmarks/bench_design.py --markdown docs/design_cost.md`)\n\n")
            f.write(f"Machine: {platform.machine()}, {os.cpu_count()} cores shared with other jobs; "
                    "one fresh process per row; BLAS threads as configured by the environment.\n\n")
            f.write("## Wall time per step (default design, order 4, ECM)\n\n" + "\n".join(cost) + "\n\n")
            f.write("## Default vs previous default vs pH-IRKA\n\n" + "\n".join(comp) + "\n")


if __name__ == "__main__":
    main()
