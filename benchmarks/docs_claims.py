"""Regenerate docs/claims.json: the figures that README.md, docs/theory.md and docs/sweeps.md quote.

Each claim names the document, the quoted text (formatted here from the measured value) and how it was
measured; tests/unit/test_docs_numbers.py checks that every quote appears verbatim in its document, so
a document that quotes another figure, or a regenerated figure the documents do not quote, fails.

Run: python benchmarks/docs_claims.py [--skip-runs]   (--skip-runs keeps the co-simulation figures of the
existing file; the run takes about half a minute: the shipped closed loop with jacobi at 10 ms).
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
OUT = os.path.join(ROOT, "docs", "claims.json")


def e2(x):
    """Two significant digits in the docs' style: 7.4e-4."""
    m, ex = f"{x:.1e}".split("e")
    return f"{m}e{int(ex)}"


def read_run(run):
    with open(os.path.join(run, "energy.json")) as f:
        e = json.load(f)
    with open(os.path.join(run, "summary.json")) as f:
        s = json.load(f)
    return {"bond_energy": float(sum(e["bonds"].values())), "total_residual": float(e["total_residual"]),
            "energy_scale": float(e["energy_scale"]), "status": e["status"], "summary": s}


def jacobi_run(h):
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "orchestrator", "run", os.path.join(ROOT, "scenarios", "closed_loop_step.toml"),
               "--algorithm", "jacobi", "--step-size", str(h), "--out", os.path.join(tmp, "run"), "--quiet",
               "--fmu-dir", os.path.join(tmp, "fmus")]
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        run = os.path.join(tmp, "run")
        if not os.path.exists(os.path.join(run, "energy.json")):
            raise SystemExit(f"{' '.join(cmd)} failed: {r.stderr[-2000:]}")
        return read_run(run)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-runs", action="store_true")
    ap.add_argument("--jacobi-run", metavar="DIR", default=None,
                    help="use the output folder of an existing `run scenarios/closed_loop_step.toml --algorithm "
                         "jacobi` (10 ms) instead of running it")
    a = ap.parse_args()
    from fmus.controller.design import closed_loop, design_reduced_controller
    from fmus.parameters import PlantParameters
    from fmus.plant import assemble_plant

    old = {}
    if os.path.exists(OUT):
        with open(OUT) as f:
            old = json.load(f).get("measured", {})
    measured = dict(old)
    if a.jacobi_run:
        measured["jacobi_0.01"] = dict(read_run(a.jacobi_run), source=f"run folder {a.jacobi_run}")
    elif not a.skip_runs:
        measured["jacobi_0.01"] = jacobi_run(0.01)
    # the unenforced reduced controller on its own reduced model, and its Rc
    for N in (10, 20, 50):
        d = design_reduced_controller(assemble_plant(PlantParameters(N=N)), full_checks=False)
        raw = d.reduced.controller
        lam = np.linalg.eigvals(closed_loop(d.reduced_plant, raw).A)
        measured[f"unenforced_N{N}"] = {"reduced_loop_max_real_part": float(lam.real.max()),
                                        "Rc_min_eig": float(np.linalg.eigvalsh(d.reduced.Rc_raw)[0]),
                                        "Rc_rank_after_enforcement": int(np.linalg.matrix_rank(d.controller.R, tol=1e-10))}
    rep_path = os.path.join(ROOT, "docs", "design_report.json")
    if not os.path.exists(rep_path):
        with open(OUT, "w") as f:
            json.dump({"generated_by": "python benchmarks/docs_claims.py", "measured": measured, "claims": []}, f, indent=1)
        raise SystemExit(f"{rep_path} is missing: run benchmarks/design_report.py first, then this script with "
                         "--skip-runs (the measured runs are kept in docs/claims.json)")
    with open(rep_path) as f:
        rep = json.load(f)
    mg = rep["margins_default"]
    j10 = measured["jacobi_0.01"]
    u = {N: measured[f"unenforced_N{N}"] for N in (10, 20, 50)}
    dm = lambda N, key: mg[str(N)][key]["delay_margin"]
    nmax = str(max(int(n) for n in mg if "skipped" not in mg[n]["design"]))
    claims = [
        ("docs/theory.md", f"the bonds create {e2(j10['bond_energy'])} J", "jacobi, h = 10 ms, closed loop, 100 s"),
        ("README.md", f"creates {e2(j10['bond_energy'])} J at h = 10 ms", "jacobi, h = 10 ms"),
        ("docs/theory.md", f"{dm(10, 'design') * 1e3:.3g} ms", "delay margin of the default, N = 10"),
        ("docs/theory.md", f"{dm(10, 'refined') * 1e3:.3g} ms on the N = 40 plant", "delay margin, N = 40 plant"),
        ("docs/theory.md", f"max Re {u[20]['reduced_loop_max_real_part']:+.2g}", "unenforced loop, N = 20"),
        ("docs/theory.md", f"rank {u[10]['Rc_rank_after_enforcement']}", "rank of Rc after enforcement, N = 10"),
        ("docs/theory.md", f"{e2(mg[nmax]['design']['decay_rate'])} 1/s at N = {nmax}", "decay rate, finest mesh"),
        ("docs/theory.md", f"{e2(mg['10']['design']['decay_rate'])} 1/s at N = 10", "decay rate, N = 10"),
        ("docs/sweeps.md", f"min eig Rc = {u[10]['Rc_min_eig']:.3f}", "unenforced Rc, N = 10"),
        ("README.md", f"{dm(10, 'design') * 1e3:.3g} ms", "delay margin of the default, N = 10"),
    ]
    doc = {"generated_by": "python benchmarks/docs_claims.py", "measured": measured,
           "claims": [{"doc": d, "quote": q, "what": w} for d, q, w in claims]}
    with open(OUT, "w") as f:
        json.dump(doc, f, indent=1)
    for d, q, w in claims:
        print(f"{d}: {q!r}  ({w})")


if __name__ == "__main__":
    main()
