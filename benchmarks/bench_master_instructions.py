"""Benchmark: instructions per macro step of the master over native units (deterministic, load-independent).

Timings on a shared machine move by tens of percent from one run to the next; the
number of instructions a macro step executes does not. This script runs the
closed-loop scenario (and its constraint-free twin, the system of the exported SSP)
under valgrind's callgrind for two lengths and prints

    (instructions of a run of --long steps - those of --short steps) / (--long - --short)

per algorithm, so start-up (imports, extraction, instantiation) cancels. With
``--parts`` it also splits the jacobi step of the full system by switching the
observers on one at a time (the compiled kernel alone, + the step buffer, + the recorder,
+ the energy monitor with its watchdog). ``run`` cases are ``run_system`` as users run it (the
compiled block-stepping kernel), ``python`` the same with ``kernel=False`` (the Python path). With ``--rev REV`` the same is measured
for the sources of a git revision (a temporary worktree), on the same FMUs, for an
A/B comparison in one run.

Run: python benchmarks/bench_master_instructions.py [--rev HEAD~3] [--parts] [--short 500] [--long 3000]
(needs valgrind; about a minute per figure).
"""
import argparse
import os
import shutil
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: One run of the scenario, its steps and observers chosen on the command line (argv: tree case steps).
_RUN = r"""
import os, sys, tempfile
from orchestrator.spec.scenario import load_scenario
from orchestrator.interop.ssp import to_clamped
fmu_dir, case, steps = sys.argv[1], sys.argv[2], int(sys.argv[3])
system, alg, part = case.split(":")
spec = load_scenario(os.path.join(sys.argv[4], "scenarios", "closed_loop_step.toml"))
spec = to_clamped(spec) if system == "clamped" else spec
paths = {n: os.path.join(fmu_dir, u.fmu) for n, u in spec.units.items()}
if part in ("run", "python"):
    from orchestrator.engine.master import run_system
    run_system(spec, tempfile.mkdtemp(), algorithm=alg, stop_time=steps * 0.01, step_size=0.01, progress=False,
               paths=paths, **({} if part == "run" else {"kernel": False}))
    sys.exit(0)
from orchestrator.engine.algorithms import Coupling, make_algorithm
from orchestrator.engine.fmu import FmuUnit
from orchestrator.store.csv import CsvWriter
from orchestrator.spec.grid import TimeGrid
from orchestrator.engine.observers import HISTORY_COLUMNS, EnergyMonitor, Recorder, StepBuffer
from orchestrator.spec.settings import WatchdogSettings
from orchestrator.spec.scenario import Port
units = {n: FmuUnit(paths[n], n) for n in spec.units}
for n, u in spec.units.items():
    units[n].initialize(0.0, u.parameters)
record = [Port("object", "q_2")] + list(spec.record)
coupling = Coupling(spec, units, watch=record + EnergyMonitor.watched(units), rows=501)
a = make_algorithm(alg, coupling)
a.initialize(0.0)
grid = TimeGrid(steps * 0.01, 0.01, 1e8)
out = tempfile.mkdtemp()
rec = Recorder(os.path.join(out, "results.csv"), coupling, record)
hist = CsvWriter(os.path.join(out, "energy_history.csv"), HISTORY_COLUMNS)
mon = EnergyMonitor(coupling, units, history=hist, watchdog=WatchdogSettings("stop"))
obs = {"algorithm": None, "buffer": [], "recorder": [rec], "monitor": [rec, mon]}[part]
buf = StepBuffer(coupling, obs, block=500) if obs is not None else None
try:
    from orchestrator.engine.kernel import attach_kernel
    attach_kernel(a)                   # the compiled kernel's blocks, as run_system takes them
except ImportError:                    # a revision without the kernel: its Python steps
    from orchestrator.engine.master import _fixed_steps
    for k, (h, t1, U, Y0, Y1, last) in enumerate(_fixed_steps(a, grid)):
        if buf is not None:
            buf.step_complete(k, t1, h, U, Y0, Y1, last)
    grid.steps = 0
k = 0
while k < grid.steps:
    n = min(buf.room() if buf is not None else 500, grid.steps - k)
    pts = grid.points(k, k + n)
    done, err = a.steps(pts[:-1], 0.01)
    if err is not None:
        raise err
    if buf is not None:
        buf.steps_complete(k, pts[1:], 0.01, a._row, k + n == grid.steps)
    k += n
if buf is not None:
    buf.flush()
rec.close()
hist.close()
for u in units.values():
    u.close()
"""


_ECOS = r"""
import sys
from ecospy import EcosSimulation
sim = EcosSimulation(step_size=0.01, ssp_path=sys.argv[1])
sim.init()
sim.step(int(sys.argv[2]))
sim.terminate()
sim.free()
"""


def ecos_instructions(ssp, steps):
    """Instructions callgrind counts for ecos (ecospy) taking ``steps`` fixed steps of the SSP (all threads)."""
    with tempfile.TemporaryDirectory() as tmp:
        script = os.path.join(tmp, "run_ecos.py")
        with open(script, "w") as f:
            f.write(_ECOS)
        r = subprocess.run(["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", sys.executable,
                            script, ssp, str(steps)], capture_output=True, text=True, cwd=tmp)
    for line in r.stderr.splitlines():
        if "Collected :" in line:
            return int(line.split()[-1].replace(",", ""))
    raise RuntimeError(f"callgrind run of ecos failed (exit {r.returncode}): {r.stderr[-800:]}")


def instructions(tree, fmu_dir, case, steps, script_text=_RUN, env=None):
    """Instructions callgrind counts for one run (the sources of ``tree`` first on the path) of
    ``script_text`` (argv: fmu_dir case steps tree; ``env``: extra environment variables)."""
    with tempfile.TemporaryDirectory() as tmp:
        script = os.path.join(tmp, "run_case.py")
        with open(script, "w") as f:
            f.write(script_text)
        env = dict(os.environ, PYTHONPATH=tree, **(env or {}))
        r = subprocess.run(["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", sys.executable,
                            script, fmu_dir, case, str(steps), tree], capture_output=True, text=True, env=env,
                           cwd=tmp)
    if r.returncode == 0:
        for line in r.stderr.splitlines():
            if "Collected :" in line:
                return int(line.split()[-1].replace(",", ""))
    raise RuntimeError(f"callgrind run failed ({case}, {steps} steps, exit {r.returncode}): {r.stderr[-800:]}")


def per_step(tree, fmu_dir, case, short, long):
    return (instructions(tree, fmu_dir, case, long) - instructions(tree, fmu_dir, case, short)) / (long - short)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", help="also measure the sources of this git revision (A/B), e.g. HEAD~3")
    ap.add_argument("--parts", action="store_true", help="split the jacobi step of the full system by observer")
    ap.add_argument("--short", type=int, default=500, help="steps of the short run (default 500)")
    ap.add_argument("--long", type=int, default=3000, help="steps of the long run (default 3000)")
    ap.add_argument("--cases", default=None, help="comma-separated cases to measure (default: all), e.g. "
                    "full:jacobi:run,clamped:jacobi:run")
    args = ap.parse_args(argv)
    if shutil.which("valgrind") is None:
        print("valgrind is needed (apt install valgrind)", file=sys.stderr)
        return 2
    if not 0 < args.short < args.long:
        print("--short must be > 0 and < --long", file=sys.stderr)
        return 2
    from fmus.parameters import PlantParameters
    from fmus.packaging.build import build_fmus

    fmu_dir = os.path.join(ROOT, "build", "fmus-native")
    build_fmus(PlantParameters(), 4, fmu_dir, backend="native")
    trees = [("this tree", ROOT)]
    worktree = None
    if args.rev:
        worktree = tempfile.mkdtemp(prefix="bench_rev_")
        subprocess.run(["git", "-C", ROOT, "worktree", "add", "--detach", worktree, args.rev], check=True,
                       capture_output=True)
        trees.append((args.rev, worktree))
    try:
        cases = [f"{s}:{a}:run" for s in ("full", "clamped") for a in ("jacobi", "gauss-seidel", "implicit")]
        cases += ["full:jacobi:python", "clamped:jacobi:python"]
        if args.cases:
            cases = [c for c in args.cases.split(",") if c]
        print(f"instructions per macro step (callgrind, ({args.long} - {args.short}) steps), native units, "
              "closed-loop scenario (clamped: the constraint-free system of the SSP)")
        print(f"   {'case':28s}" + "".join(f"{name:>14s}" for name, _ in trees))
        got = {}
        for case in cases:
            row = [per_step(tree, fmu_dir, case, args.short, args.long) for _, tree in trees]
            got[case] = row[0]
            extra = f"   ratio {row[0] / row[1]:.2f}" if len(row) == 2 else ""
            print(f"   {case:28s}" + "".join(f"{v / 1e3:12.1f} k" for v in row) + extra, flush=True)
        print("   (run: run_system with the scenario's recording, the compiled kernel; python: the same, "
              "Python path)")
        sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
        from bench_native import ecos_missing

        why = ecos_missing()
        if why is None:
            from orchestrator.interop.ssp import export_ssp, to_clamped
            from orchestrator.spec.scenario import load_scenario

            clamped = to_clamped(load_scenario(os.path.join(ROOT, "scenarios", "closed_loop_step.toml")))
            ssp = export_ssp(clamped, {n: os.path.join(fmu_dir, u.fmu) for n, u in clamped.units.items()},
                             os.path.join(tempfile.mkdtemp(prefix="bench_ecos_"), "closed_loop.ssp"))
            ec = (ecos_instructions(ssp, args.long) - ecos_instructions(ssp, args.short)) / (args.long - args.short)
            mine = got.get("clamped:jacobi:run")
            print(f"   ecos (ecospy), clamped system, no observer    {ec / 1e3:12.1f} k"
                  + (f"   ours / ecos {mine / ec:.2f} (run_system with recording)" if mine else ""))
        else:
            print(f"   ecos: skipped ({why})")
        need = ("full:jacobi:run", "clamped:jacobi:run", "full:implicit:run", "clamped:implicit:run",
                "full:jacobi:python")
        if all(k in got for k in need):
            print(f"   targets: full:jacobi:run {got['full:jacobi:run'] / 1e3:.1f} k <= 45 k (2 x the C floor 21.3 k); "
                  f"clamped:jacobi:run {got['clamped:jacobi:run'] / 1e3:.1f} k < ecos 37.4 k; implicit / jacobi "
                  f"{got['full:implicit:run'] / got['full:jacobi:run']:.2f} (full), "
                  f"{got['clamped:implicit:run'] / got['clamped:jacobi:run']:.2f} (clamped) <= 2; "
                  f"kernel / Python path {got['full:jacobi:run'] / got['full:jacobi:python']:.3f} (full)")
        if args.parts:
            print("   full:jacobi split (this tree): cumulative, observers switched on one at a time")
            prev = 0.0
            for part in ("algorithm", "buffer", "recorder", "monitor"):
                v = per_step(ROOT, fmu_dir, f"full:jacobi:{part}", args.short, args.long)
                print(f"   + {part:26s}{v / 1e3:12.1f} k  (+{(v - prev) / 1e3:.1f} k)")
                prev = v
    finally:
        if worktree:
            subprocess.run(["git", "-C", ROOT, "worktree", "remove", "--force", worktree], capture_output=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
