"""Benchmark: memory and cost of the run-integrity machinery (issues "Runs that never lie", "Hostile input, round two").

Prints, in one invocation:

* the maximum resident set size of ``run scenarios/closed_loop_step.toml`` (the
  whole command: build check, run, its open-loop twin, figures, summary and
  fig4) at a short and a long stop time (100 s and 5000 s by default), each in a
  fresh process, and their ratio (target: <= 1.10, i.e. the memory of a run does
  not grow with its length), for both backends (pythonfmu, native) and both step
  controls (fixed implicit coupling; energy-controlled jacobi coupling, with
  ``--watchdog warn``: over 5000 s its energy drift passes the stop threshold
  near t = 660 s, and this measures memory, not accuracy). The
  step size is given per backend (``--h-pythonfmu``, ``--h-native``): the
  pythonfmu units cost about 1.5 ms per macro step, so their long runs use a
  coarser step to stay within minutes;
* the time spent in the integrity machinery (output lock, moving stale files
  aside, energy.json status writes with fsync, signal handlers and the per-step
  stop check) over a closed-loop run, as a share of the run's wall time,
  measured by timing those calls inside the run;
* the wall time of the same run with the machinery in place and with it
  bypassed (no lock, no status writes, no signal handling), alternated in one
  process, and the ratio of the medians (target: < 2 % overhead).

Run: flock /tmp/bench.lock python benchmarks/bench_integrity.py [--long 5000] [--repeat 3]
(``--write-docs`` replaces the memory table in docs/integrity.md with the figures of this run.)
"""
import argparse
import contextlib
import json
import os
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENARIO = os.path.join(ROOT, "scenarios", "closed_loop_step.toml")
TWIN = os.path.join(ROOT, "scenarios", "open_loop_step.toml")
CONTROLS = {"fixed": [], "energy": ["--algorithm", "jacobi", "--step-control", "energy", "--watchdog", "warn"]}


def child(argv):
    """One CLI run in this process; prints its exit code and max RSS in MiB."""
    from orchestrator.cli import main as cli

    code = cli(argv)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"{code} {rss:.1f}")


def scenario_for(backend, tmp):
    """The closed-loop scenario (and its twin) for ``backend``: the shipped files, or copies with build.backend."""
    if backend == "pythonfmu":
        return SCENARIO
    d = os.path.join(tmp, f"scenarios_{backend}")
    os.makedirs(d, exist_ok=True)
    for src in (SCENARIO, TWIN):
        text = open(src).read().replace("[build]", f'[build]\nbackend = "{backend}"', 1)
        with open(os.path.join(d, os.path.basename(src)), "w") as f:
            f.write(text)
    return os.path.join(d, os.path.basename(SCENARIO))


def max_rss(scenario, stop, h, control, tmp, fmu_dir, tag):
    out = os.path.join(tmp, f"rss_{tag}_{stop:g}")
    argv = ["run", scenario, "--out", out, "--fmu-dir", fmu_dir, "--quiet", "--stop-time", str(stop),
            "--step-size", str(h)] + CONTROLS[control]
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, __file__, "--child", json.dumps(argv)], capture_output=True, text=True,
                       cwd=ROOT)
    wall = time.perf_counter() - t0
    line = r.stdout.strip().splitlines()[-1] if r.stdout.strip() else ""
    if r.returncode != 0 or not line.startswith("0 "):
        raise SystemExit(f"run {tag} at {stop} s failed: {r.stdout[-2000:]} {r.stderr[-2000:]}")
    rows = sum(1 for _ in open(os.path.join(out, "results.csv"))) - 1
    size = os.path.getsize(os.path.join(out, "energy.json"))
    shutil.rmtree(out, ignore_errors=True)
    return float(line.split()[1]), wall, rows, size


@contextlib.contextmanager
def timed_machinery(acc):
    """Time every call of the integrity machinery into acc['s'] (and count the per-step stop checks)."""
    from orchestrator.engine import master
    from orchestrator.store import run_folder

    saved = {}

    def wrap(owner, name):
        fn = getattr(owner, name)
        saved[(owner, name)] = fn

        def timed(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                acc["s"] += time.perf_counter() - t0
                acc["calls"] += 1
        setattr(owner, name, timed)

    for name in ("check", "open", "update", "finish", "release"):
        wrap(run_folder.RunOutput, name)
    wrap(master, "stop_requested")
    real_deferred = master.deferred_signals

    @contextlib.contextmanager
    def deferred():
        t0 = time.perf_counter()
        cm = real_deferred()
        cm.__enter__()
        acc["s"] += time.perf_counter() - t0
        try:
            yield
        finally:
            t0 = time.perf_counter()
            cm.__exit__(None, None, None)
            acc["s"] += time.perf_counter() - t0
    master.deferred_signals = deferred
    try:
        yield
    finally:
        master.deferred_signals = real_deferred
        for (owner, name), fn in saved.items():
            setattr(owner, name, fn)


@contextlib.contextmanager
def bypassed():
    """The run without the machinery: plain folder, no lock, no status writes, no signal handling."""
    from orchestrator.engine import master
    from orchestrator.store import run_folder

    R = run_folder.RunOutput
    saved = {n: getattr(R, n) for n in ("check", "open", "update", "finish", "release")}
    R.check = lambda self: None
    R.open = lambda self, header: (os.makedirs(self.out, exist_ok=True), setattr(self, "header", dict(header)))
    R.update = lambda self, **k: None
    R.finish = lambda self, report: None
    R.release = lambda self: None
    real = (master.deferred_signals, master.stop_requested)
    master.deferred_signals = contextlib.nullcontext
    master.stop_requested = lambda: None
    try:
        yield
    finally:
        for n, fn in saved.items():
            setattr(R, n, fn)
        master.deferred_signals, master.stop_requested = real


def overhead(tmp, fmu_dir, stop, repeat):
    from orchestrator.engine.units import resolve_fmus
    from orchestrator.engine.master import run_system
    from orchestrator.spec.scenario import load_scenario

    spec = load_scenario(SCENARIO)
    paths = resolve_fmus(spec, fmu_dir)
    run = lambda tag: run_system(spec, os.path.join(tmp, tag), stop_time=stop, progress=False,  # noqa: E731
                                 paths=paths).wall_time
    run("warmup")
    acc = {"s": 0.0, "calls": 0}
    with timed_machinery(acc):
        t_in = run("timed")
    on, off = [], []
    for i in range(repeat):
        on.append(run(f"on{i}"))
        with bypassed():
            off.append(run(f"off{i}"))
    return acc, t_in, on, off


def memory(args, tmp):
    """The max-RSS table: (backend, control, h, short MiB, long MiB, rows short, rows long, energy.json bytes)."""
    from fmus.packaging.build import build_fmus

    rows = []
    for backend in args.backends:
        fmu_dir = os.path.join(tmp, f"fmus_{backend}")
        build_fmus(out=fmu_dir, backend=backend)
        scenario = scenario_for(backend, tmp)
        h = args.h_pythonfmu if backend == "pythonfmu" else args.h_native
        for control in args.controls:
            tag = f"{backend}_{control}"
            rs, ws, ns, _ = max_rss(scenario, args.short, h, control, tmp, fmu_dir, tag)
            rl, wl, nl, el = max_rss(scenario, args.long, h, control, tmp, fmu_dir, tag)
            rows.append((backend, control, h, rs, rl, ns, nl, el))
            print(f"  {backend:9s} {control:6s} h = {h:g} s: max RSS {rs:7.1f} MiB at {args.short:g} s ({ns} rows, "
                  f"{ws:.0f} s), {rl:7.1f} MiB at {args.long:g} s ({nl} rows, {wl:.0f} s); ratio {rl / rs:.3f} "
                  f"(target <= 1.10); energy.json {el / 1024:.1f} KiB", flush=True)
    return rows


_CONTROL_NAMES = {"fixed": "fixed step, implicit", "energy": "energy-controlled, jacobi"}


def write_docs(rows, args):
    """Write ``rows`` into the generated memory table of docs/integrity.md.

    A row replaces the table's row of the same backend and step control; rows of the other cases
    (measured by an earlier invocation with other ``--backends`` / ``--controls``) are kept.
    """
    path = os.path.join(ROOT, "docs", "integrity.md")
    text = open(path).read()
    pattern = re.compile(r"<!-- memory table: generated.*?<!-- end of memory table -->", re.S)
    old = pattern.search(text)
    kept = {}
    if old:
        for line in old.group(0).splitlines():
            cells = [c.strip() for c in line.strip("|").split("|")]
            if len(cells) == 8 and cells[0] in ("native", "pythonfmu"):
                kept[(cells[0], cells[1])] = line
    for backend, c, h, rs, rl, ns, nl, el in rows:
        kept[(backend, _CONTROL_NAMES[c])] = (f"| {backend} | {_CONTROL_NAMES[c]} | {h:g} | {rs:.1f} MiB | {rl:.1f} MiB "
                                               f"| {rl / rs:.3f} | {nl} | {el / 1024:.1f} KiB |")
    table = ["<!-- memory table: generated by benchmarks/bench_integrity.py --write-docs -->",
             f"| backend | step control | h [s] | max RSS at {args.short:g} s | max RSS at {args.long:g} s "
             "| ratio (target <= 1.10) | rows at the long stop time | energy.json |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    table += [kept[k] for k in sorted(kept)]
    table.append("<!-- end of memory table -->")
    block = "\n".join(table)
    text = pattern.sub(block, text) if old else text.rstrip() + "\n\n" + block + "\n"
    with open(path, "w") as f:
        f.write(text)
    print(f"  wrote the memory table into {path}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--short", type=float, default=100.0, help="stop time of the short runs (s)")
    ap.add_argument("--long", type=float, default=5000.0, help="stop time of the long runs (s)")
    ap.add_argument("--h-pythonfmu", type=float, default=0.1, help="step size of the pythonfmu runs (s)")
    ap.add_argument("--h-native", type=float, default=0.01, help="step size of the native runs (s)")
    ap.add_argument("--backends", nargs="+", default=["native", "pythonfmu"], choices=["native", "pythonfmu"])
    ap.add_argument("--controls", nargs="+", default=["fixed", "energy"], choices=list(CONTROLS))
    ap.add_argument("--overhead-stop", type=float, default=100.0, help="stop time of the overhead runs (s)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--skip-rss", action="store_true", help="only the overhead part")
    ap.add_argument("--skip-overhead", action="store_true", help="only the memory part")
    ap.add_argument("--write-docs", action="store_true", help="write the memory table into docs/integrity.md")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(json.loads(args.child))
    from fmus.packaging.build import build_fmus

    tmp = tempfile.mkdtemp(prefix="bench_integrity_")
    try:
        print("closed-loop scenario (with its open-loop twin, figures and summary), N = 10")
        if not args.skip_rss:
            rows = memory(args, tmp)
            if args.write_docs:
                write_docs(rows, args)
        if args.skip_overhead:
            return
        fmu_dir = os.path.join(tmp, "fmus")
        build_fmus(out=fmu_dir)
        acc, t_in, on, off = overhead(tmp, fmu_dir, args.overhead_stop, args.repeat)
        print(f"  integrity machinery inside a {args.overhead_stop:g} s run: {acc['s'] * 1e3:.1f} ms in "
              f"{acc['calls']} calls of {t_in:.2f} s = {100 * acc['s'] / t_in:.2f} % (target < 2 %)")
        m_on, m_off = statistics.median(on), statistics.median(off)
        print(f"  run wall time with / without the machinery (median of {args.repeat}): {m_on:.3f} s / "
              f"{m_off:.3f} s, ratio {m_on / m_off:.4f} (runs: on {', '.join(f'{x:.3f}' for x in on)}; "
              f"off {', '.join(f'{x:.3f}' for x in off)})")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
