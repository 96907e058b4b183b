"""Benchmark: the cost of delayed and wave bonds per macro step, and the delay/gain sweep's throughput.

Part 1 (callgrind, load-independent): instructions per macro step of ``run_system`` on the closed-loop
scenario with native units, the three actuator bonds direct, direct with a 10 ms delay, and wave bonds
(matched impedance) with a 10 ms delay, for jacobi and implicit, and the direct bonds once more on the
Python path (``TIMOSHENKO_PH_KERNEL=0``: the path of every coupling with a delayed or wave bond):

    (instructions of a run of --long steps - those of --short steps) / (--long - --short)

and the ratio wave / direct (the target of issue 21: <= 1.2).

Part 2 (wall clock, under ``flock /tmp/bench.lock``): the quick variant of
``scenarios/robustness_delay_gain.toml`` (delays 0 and 20 ms, N = 10, 2 + 1 gain draws, 8 samples
co-simulated) with native units on 2 Dask workers: samples per minute, eigenvalue-only and co-simulated.

With ``--timing`` also the wall time per macro step of the same three cases, interleaved, best of 5.

Run: python benchmarks/bench_channels.py [--short 500] [--long 3000] [--skip-callgrind] [--skip-sweep] [--timing]
"""
import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

#: one run of the closed loop (argv: fmu_dir case steps root), the actuator bonds set by the case
_RUN = r"""
import os, sys, tempfile
from orchestrator.spec.scenario import load_scenario
from orchestrator.engine.master import run_system
fmu_dir, case, steps, root = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
kind, alg = case.split(":")
spec = load_scenario(os.path.join(root, "scenarios", "closed_loop_step.toml"))
imp = [float(x) for x in os.environ["BENCH_IMPEDANCE"].split(",")]
for b in spec.bonds:
    if b.name.startswith("actuator") and kind != "direct":
        b.delay = 0.01
        b.kind = "wave" if kind == "wave" else "direct"
        b.impedance = imp[int(b.name[-1]) - 1] if kind == "wave" else None
paths = {n: os.path.join(fmu_dir, u.fmu) for n, u in spec.units.items()}
run_system(spec, tempfile.mkdtemp(), algorithm=alg, stop_time=steps * 0.01, step_size=0.01, progress=False,
           paths=paths, watchdog=__import__("orchestrator.spec.settings", fromlist=["x"]).WatchdogSettings("off"))
"""


def _impedance(fmu_dir):
    import json
    import zipfile

    from fmus.controller.model import controller_from_dict
    from orchestrator.engine.loop_prediction import matched_impedance

    with zipfile.ZipFile(os.path.join(fmu_dir, "Controller.fmu")) as z:
        c = controller_from_dict(json.loads(z.read("resources/build_info.json"))["controller"])[0]
    return [matched_impedance(c, i) for i in range(3)]


def instructions(fmu_dir, case, steps, imp, env=None):
    from bench_master_instructions import instructions as counted

    return counted(ROOT, fmu_dir, case, steps, _RUN, {"BENCH_IMPEDANCE": ",".join(repr(x) for x in imp), **(env or {})})


def part1(fmu_dir, short, long):
    imp = _impedance(fmu_dir)
    print(f"instructions per macro step (callgrind, ({long} - {short}) steps), native units, closed loop, "
          f"actuator bonds (wave impedance {', '.join(f'{b:.4g}' for b in imp)})")
    for alg in ("jacobi", "implicit"):
        row = {}
        # "python": the undelayed direct bonds on the Python path (the compiled kernel off), the path that
        # steps every coupling with a delayed or wave bond
        for kind, env in (("direct", None), ("python", {"TIMOSHENKO_PH_KERNEL": "0"}), ("delayed", None),
                          ("wave", None)):
            case = f"{'direct' if kind == 'python' else kind}:{alg}"
            row[kind] = (instructions(fmu_dir, case, long, imp, env)
                         - instructions(fmu_dir, case, short, imp, env)) / (long - short)
        print(f"   {alg:9s} direct {row['direct'] / 1e3:8.1f} k   direct, Python path {row['python'] / 1e3:8.1f} k   "
              f"direct, 10 ms {row['delayed'] / 1e3:8.1f} k   "
              f"wave, 10 ms {row['wave'] / 1e3:8.1f} k   wave / direct {row['wave'] / row['direct']:.3f}   "
              f"wave / direct on the Python path {row['wave'] / row['python']:.3f}   "
              f"wave / delayed direct {row['wave'] / row['delayed']:.3f}")


def part1_timing(fmu_dir, steps=3000, repeats=5):
    """Wall time per macro step, the three bond kinds interleaved, best of ``repeats`` (run under flock)."""
    import json

    from orchestrator.engine.master import run_system
    from orchestrator.spec.settings import WatchdogSettings
    from orchestrator.spec.scenario import load_scenario

    imp = _impedance(fmu_dir)
    print(f"wall time per macro step (best of {repeats}, {steps} steps, run_system loop time), native units")
    for alg in ("jacobi", "implicit"):
        best = {}
        for _ in range(repeats):
            for kind in ("direct", "delayed", "wave"):
                spec = load_scenario(os.path.join(ROOT, "scenarios", "closed_loop_step.toml"))
                for b in spec.bonds:
                    if b.name.startswith("actuator") and kind != "direct":
                        b.delay, b.kind = 0.01, "wave" if kind == "wave" else "direct"
                        b.impedance = imp[int(b.name[-1]) - 1] if kind == "wave" else None
                paths = {n: os.path.join(fmu_dir, u.fmu) for n, u in spec.units.items()}
                with tempfile.TemporaryDirectory() as out:
                    run_system(spec, out, algorithm=alg, stop_time=steps * 0.01, step_size=0.01, progress=False,
                               paths=paths, watchdog=WatchdogSettings("off"))
                    with open(os.path.join(out, "energy.json")) as f:
                        per = json.load(f)["loop_time_s"] / steps
                best[kind] = min(best.get(kind, float("inf")), per)
        print(f"   {alg:9s} direct {1e6 * best['direct']:7.1f} us   direct, 10 ms {1e6 * best['delayed']:7.1f} us   "
              f"wave, 10 ms {1e6 * best['wave']:7.1f} us   wave / direct {best['wave'] / best['direct']:.3f}   "
              f"wave / delayed direct {best['wave'] / best['delayed']:.3f}")


def part2():
    from orchestrator.commands.sweep import run_sweep
    from orchestrator.spec.sweep import load_sweep

    sys.path.insert(0, os.path.join(ROOT, "tests", "integration"))
    from test_sweep_channels import quick_text

    text = quick_text()
    base = os.path.join(ROOT, "scenarios", "closed_loop_step.toml")
    with tempfile.TemporaryDirectory() as tmp:
        scen = open(base).read().replace('reduction = "ecm"', 'reduction = "ecm"\nbackend = "native"')
        scen = scen.replace('compare_with = "open_loop_step.toml"', "")
        sp = os.path.join(tmp, "closed_loop_native.toml")
        with open(sp, "w") as f:
            f.write(scen)
        for label, check in (("eigenvalues only", 0), ("8 samples co-simulated", 8)):
            t = re.sub(r"(?m)^check_subset = .*$", f"check_subset = {check}", text).replace(base, sp)
            path = os.path.join(tmp, f"quick{check}.toml")
            with open(path, "w") as f:
                f.write(t)
            spec = load_sweep(path)
            out = os.path.join(tmp, f"out{check}")
            run_sweep(spec, out + "_warm", workers=2, progress=False)     # builds the FMUs once (not timed)
            shutil.copytree(os.path.join(out + "_warm", "fmus"), os.path.join(out, "fmus"))
            t0 = time.perf_counter()
            s = run_sweep(spec, out, workers=2, progress=False)
            wall = time.perf_counter() - t0
            print(f"   sweep quick variant, {label}: {s['done']} samples in {wall:.1f} s on {s['workers']} workers "
                  f"= {60 * s['done'] / wall:.0f} samples/min (cluster start-up included)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--short", type=int, default=500)
    ap.add_argument("--long", type=int, default=3000)
    ap.add_argument("--skip-callgrind", action="store_true")
    ap.add_argument("--skip-sweep", action="store_true")
    ap.add_argument("--timing", action="store_true", help="also the wall time per step (run under flock)")
    args = ap.parse_args(argv)
    from fmus.parameters import PlantParameters
    from fmus.packaging.build import build_fmus

    fmu_dir = os.path.join(ROOT, "build", "fmus-native")
    build_fmus(PlantParameters(), 4, fmu_dir, backend="native")
    if not args.skip_callgrind:
        if shutil.which("valgrind") is None:
            print("valgrind is needed for part 1 (apt install valgrind)", file=sys.stderr)
            return 2
        part1(fmu_dir, args.short, args.long)
    if args.timing:
        part1_timing(fmu_dir)
    if not args.skip_sweep:
        part2()
    return 0


if __name__ == "__main__":
    sys.exit(main())
