"""Benchmark: the main job with native units, and the command line's start-up.

Prints, in one run:

1. ``python -m orchestrator run scenarios/closed_loop_step.toml`` (the closed loop and its open-loop
   twin, 2 x 10^4 macro steps, figures and summary) with native units (the scenario's ``[build]
   backend = "native"``, both scenarios copied to a temporary folder; the FMUs built beforehand into
   ``build/fmus-native``) and with pythonfmu units (``build/fmus``): CPU time of the child process
   (user + system), best of ``--repeat``; target <= 3 s with native units;
   With ``--rev REV`` the native job also runs on the sources of a git revision (a temporary worktree,
   its own FMU folder built by that revision), interleaved with this tree's runs: before/after CPU and
   their ratio in one run, and whether both wrote the same ``results.csv`` (byte for byte);
2. ``python -m orchestrator --help`` and an argument error (``run`` without a scenario): wall and CPU
   time, best of ``--repeat``, and whether numpy or scipy were imported (``python -X importtime``);
   target < 0.25 s.

Run: flock /tmp/bench.lock python benchmarks/bench_main_job.py [--repeat 3] [--rev REV] [--json FILE]
"""
import argparse
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENARIOS = ("closed_loop_step.toml", "open_loop_step.toml")


def child(cmd, env=None, cwd=ROOT):
    """(wall s, CPU s of the child: user + system, exit code, stderr) of one command."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, env=env)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, r.returncode, r.stderr


def scenario_copy(tmp, backend):
    """The main job's two scenarios with ``backend`` in their [build] table; returns the closed loop's path."""
    d = os.path.join(tmp, backend)
    os.makedirs(d, exist_ok=True)
    for name in SCENARIOS:
        with open(os.path.join(ROOT, "scenarios", name)) as f:
            text = f.read()
        text = re.sub(r"^\[build\][^\n]*\n", lambda m: m.group(0) + f'backend = "{backend}"\n', text, count=1,
                      flags=re.M)
        with open(os.path.join(d, name), "w") as f:
            f.write(text)
    return os.path.join(d, SCENARIOS[0])


def _same_file(a, b) -> bool:
    with open(a, "rb") as f, open(b, "rb") as g:
        return f.read() == g.read()


def rev_job(args, env, tmp, scen):
    """(CPU s, wall s) best of ``--repeat`` of the native job on ``args.rev``'s sources and on this tree's,
    interleaved; and whether the two wrote the same results.csv (closed loop and twin)."""
    tree = os.path.join(tmp, "rev")
    subprocess.run(["git", "-C", ROOT, "worktree", "add", "--detach", tree, args.rev], check=True, capture_output=True)
    try:
        renv = dict(env, PYTHONPATH=tree)
        fmus = os.path.join(tmp, "fmus-native-rev")       # that revision's own build (its generator, its digest)
        r = subprocess.run([sys.executable, "-m", "orchestrator", "build", "--backend", "native", "--out", fmus],
                           capture_output=True, text=True, cwd=tree, env=renv)
        if r.returncode != 0:
            raise RuntimeError(f"building the native FMUs of {args.rev} failed: {r.stderr[-800:]}")
        runs = {"rev": [], "this": []}
        outs = {}
        for i in range(args.repeat):
            for which, e, d, cwd in (("rev", renv, fmus, tree),
                                     ("this", env, os.path.join(ROOT, "build", "fmus-native"), ROOT)):
                out = os.path.join(tmp, f"ab_{which}_{i}")
                wall, cpu, code, err = child([sys.executable, "-m", "orchestrator", "run", scen, "--out", out,
                                              "--fmu-dir", d, "--quiet"], e, cwd=cwd)
                if code != 0:
                    raise RuntimeError(f"the main job on {which} failed (exit {code}): {err[-800:]}")
                runs[which].append((cpu, wall))
                outs[which] = out
        same = all(_same_file(os.path.join(outs["rev"], f), os.path.join(outs["this"], f))
                   for f in ("results.csv", os.path.join("open_loop_step", "results.csv")))
        return min(runs["rev"]), min(runs["this"]), same
    finally:
        subprocess.run(["git", "-C", ROOT, "worktree", "remove", "--force", tree], capture_output=True)


def main_job(args, env):
    from fmus.parameters import PlantParameters
    from fmus.packaging.build import build_fmus

    dirs = {"native": os.path.join(ROOT, "build", "fmus-native"), "pythonfmu": os.path.join(ROOT, "build", "fmus")}
    for backend, d in dirs.items():
        build_fmus(PlantParameters(), 4, d, backend=backend)
    print(f"1. the main job (closed loop + open-loop twin, 2 x 10^4 steps, figures, summary), FMUs built "
          f"beforehand, CPU time of the process, best of {args.repeat}")
    tmp = tempfile.mkdtemp(prefix="bench_main_")
    res = {}
    try:
        for backend in ("native", "pythonfmu"):
            scen = scenario_copy(tmp, backend)
            runs = []
            for i in range(args.repeat):
                out = os.path.join(tmp, f"out_{backend}_{i}")
                wall, cpu, code, err = child([sys.executable, "-m", "orchestrator", "run", scen, "--out", out,
                                              "--fmu-dir", dirs[backend], "--quiet"], env)
                if code != 0:
                    raise RuntimeError(f"the main job with {backend} units failed (exit {code}): {err[-800:]}")
                runs.append((cpu, wall))
            res[backend] = min(runs)
            print(f"   {backend:9s} units: {res[backend][0]:6.2f} s CPU ({res[backend][1]:.2f} s wall)", flush=True)
        if args.rev:
            before, after, same = rev_job(args, env, tmp, scenario_copy(tmp, "native"))
            res["rev"], res["this"], res["same"] = before, after, same
            print(f"   native units, sources of {args.rev}: {before[0]:6.2f} s CPU ({before[1]:.2f} s wall); this tree "
                  f"{after[0]:.2f} s CPU ({after[1]:.2f} s wall), interleaved; after / before = "
                  f"{after[0] / before[0]:.2f}; results.csv (run and twin) byte-identical: {'yes' if same else 'NO'}",
                  flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"   native: {res['native'][0]:.2f} s CPU (target <= 3 s); pythonfmu / native = "
          f"{res['pythonfmu'][0] / res['native'][0]:.1f}")
    return res


def startup(args, env):
    print(f"2. start-up of the command line, best of {args.repeat}")
    base = min(child([sys.executable, "-c", "pass"], env)[:2] for _ in range(args.repeat))
    res = {"bare_interpreter": {"wall_s": base[0], "cpu_s": base[1]}}
    for label, cmd, want in (("--help", ["--help"], 0), ("argument error (run without a scenario)", ["run"], 2)):
        runs = []
        for _ in range(args.repeat):
            wall, cpu, code, err = child([sys.executable, "-m", "orchestrator", *cmd], env)
            if code != want:
                raise RuntimeError(f"python -m orchestrator {' '.join(cmd)}: exit {code}, expected {want}: {err[-400:]}")
            runs.append((wall, cpu))
        wall, cpu = min(runs)
        r = subprocess.run([sys.executable, "-X", "importtime", "-m", "orchestrator", *cmd], capture_output=True,
                           text=True, cwd=ROOT, env=env)
        mods = {line.split("|")[-1].strip() for line in r.stderr.splitlines() if line.startswith("import time:")}
        heavy = sorted(m for m in mods if m.split(".")[0] in ("numpy", "scipy", "fmpy", "matplotlib", "dask"))
        print(f"   {label:40s} {wall:6.3f} s wall, {cpu:6.3f} s CPU (bare interpreter {base[0]:.3f} s wall, "
              f"{base[1]:.3f} s CPU); imports numpy/scipy/fmpy/matplotlib/dask: "
              f"{', '.join(heavy[:4]) + (' ...' if len(heavy) > 4 else '') if heavy else 'none'} "
              f"(target < 0.25 s)", flush=True)
        res[cmd[0]] = {"wall_s": wall, "cpu_s": cpu, "heavy_imports": heavy}
    return res


def claims(m: dict) -> list:
    """The quotes docs/native.md and README.md make of these figures (see benchmarks/timings.py)."""
    out = []
    job = m.get("job")
    if job:
        nat, py = job["native"][0], job["pythonfmu"][0]
        out += [("docs/native.md", f"{nat:.2f} s CPU with native units", "main job, native, best of the repeats"),
                ("docs/native.md", f"{py:.2f} s with pythonfmu units", "main job, pythonfmu, same run"),
                ("README.md", f"{nat:.2f} s CPU with native units", "main job, native")]
        if "rev" in job:
            b, a = job["rev"][0], job["this"][0]
            out.append(("docs/native.md", f"{b:.2f} s before, {a:.2f} s after (after / before = {a / b:.2f}",
                        "main job, native, --rev before against this tree, interleaved"))
            out.append(("docs/native.md", f"byte-identical `results.csv` (run and twin): {'yes' if job['same'] else 'NO'}",
                        "main job, native, --rev: the two trees' results.csv compared"))
    st = m.get("startup")
    if st:
        out.append(("docs/native.md", f"`--help` takes {st['--help']['wall_s']:.3f} s wall", "start-up, best of the repeats"))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="timings per figure; the best is printed (default 3)")
    ap.add_argument("--only", choices=("job", "startup"), default=None, help="run one part only")
    ap.add_argument("--rev", default=None, help="also time the native job on the sources of this git revision "
                    "(before/after in one run), e.g. 2ee1da5")
    ap.add_argument("--json", default=None, metavar="FILE", help="write the figures to FILE (section \"bench_main_job\" "
                    "of the docs' timing file, see benchmarks/timings.py)")
    args = ap.parse_args(argv)
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    measured = {}
    if args.only in (None, "job"):
        measured["job"] = main_job(args, env)
    if args.only in (None, "startup"):
        measured["startup"] = startup(args, env)
    if args.json:
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        from timings import update_section

        update_section(args.json, "bench_main_job", measured,
                       " ".join(["python benchmarks/bench_main_job.py", *(argv or sys.argv[1:])]), claims)
    return 0


if __name__ == "__main__":
    sys.exit(main())
