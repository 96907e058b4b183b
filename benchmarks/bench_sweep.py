"""Sweep engine figures: throughput with 1 and 2 workers, scheduling overhead, memory per worker.

Run under the shared lock so that no two timings overlap::

    flock /tmp/bench.lock python benchmarks/bench_sweep.py [--memory-samples 500] [--skip-backends]
        [--backends-every K] [--json docs/timings.json]

1. Throughput: the same 16-sample sweep (8 true plants x 2 controllers, 20 s co-simulations at
   h = 0.01, builds included) on a LocalCluster of 1 and of 2 worker processes; samples per minute
   and the ratio (target >= 1.8 with 2 workers on 2 cores).
2. Scheduling overhead per sample: wall time x workers / samples minus the mean time a sample
   spends inside its task, on 1 worker (no competition for the cores), as a share of a 10 s sample
   (target < 5 %).
3. Native against pythonfmu units: the shipped robustness sweep (scenarios/robustness_mass_stiffness.toml,
   162 samples) with ``backend = "native"`` and ``backend = "pythonfmu"`` on one LocalCluster of 2 workers,
   builds included; samples per minute of each and their ratio (target >= 5).
4. Memory per worker over a long sweep of short samples (Monte Carlo: every sample a new true
   plant, i.e. new Beam/Object FMUs to load): the worker's resident set size recorded after each
   sample; mean of the first and last tenth and the slope per 100 samples (target: flat).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from orchestrator.commands.sweep import _read_records, local_cluster, run_sweep  # noqa: E402
from orchestrator.spec.sweep import parse_sweep  # noqa: E402

BASE = os.path.join(ROOT, "scenarios", "closed_loop_step.toml")

THROUGHPUT = f"""name = "bench_throughput"
scenario = "{BASE}"
[simulation]
stop_time = 20.0
step_size = 0.01
[axes]
m_o = {{ values = [0.3, 0.5, 0.7, 0.9, 1.1, 1.5, 2.0, 3.0], relative = true }}
[[designs]]
label = "passive"
passivity = "enforce"
[[designs]]
label = "unenforced"
passivity = "check"
allow_failed_checks = true
"""

MEMORY = f"""name = "bench_memory"
scenario = "{BASE}"
[simulation]
stop_time = 1.0
step_size = 0.05
[sampling]
method = "monte-carlo"
samples = {{n}}
seed = 1
[axes]
m_o = {{{{ distribution = "log-uniform", low = 0.2, high = 5.0, relative = true }}}}
EI = {{{{ distribution = "log-uniform", low = 0.2, high = 5.0, relative = true }}}}
"""


def _cluster(n):
    client, cluster = local_cluster(n)
    return cluster, client


def throughput(tmp):
    out = {}
    for n in (1, 2):
        cluster, client = _cluster(n)
        try:
            spec = parse_sweep(os.path.join(tmp, "t.toml"), THROUGHPUT)
            # warm the workers (imports, first FMU load) with one sample of another sweep
            warm = parse_sweep(os.path.join(tmp, "w.toml"), THROUGHPUT.replace("[0.3, 0.5, 0.7, 0.9, 1.1, 1.5, 2.0, 3.0]",
                                                                               "[1.0]").replace("20.0", "1.0"))
            run_sweep(warm, os.path.join(tmp, f"warm{n}"), client=client, progress=False)
            t0 = time.perf_counter()
            s = run_sweep(spec, os.path.join(tmp, f"tp{n}"), client=client, progress=False)
            wall = time.perf_counter() - t0
        finally:
            client.close()
            cluster.close()
        recs = list(_read_records(os.path.join(tmp, f"tp{n}", "records.jsonl")).values())
        assert s["failed"] == 0, s["failures"]
        inside = float(np.mean([r["sample_wall_s"] for r in recs]))
        out[n] = (len(recs) / wall * 60.0, wall, inside)
        print(f"  {n} worker(s): {len(recs)} samples in {wall:.1f} s = {out[n][0]:.1f} samples/min "
              f"(mean time inside a sample task {inside:.2f} s)", flush=True)
    ratio = out[2][0] / out[1][0]
    print(f"throughput ratio 2 workers / 1 worker: {ratio:.2f} (target >= 1.8)")
    wall1, inside1 = out[1][1], out[1][2]
    per = wall1 / 16 - inside1
    print(f"scheduling overhead per sample (1 worker, builds included): {per * 1e3:.0f} ms = "
          f"{100 * per / 10.0:.2f} % of a 10 s sample (target < 5 %)")


def memory(tmp, n):
    cluster, client = _cluster(2)
    try:
        spec = parse_sweep(os.path.join(tmp, "m.toml"), MEMORY.format(n=n))
        t0 = time.perf_counter()
        s = run_sweep(spec, os.path.join(tmp, "mem"), client=client, progress=False)
        wall = time.perf_counter() - t0
    finally:
        client.close()
        cluster.close()
    recs = sorted(_read_records(os.path.join(tmp, "mem", "records.jsonl")).values(), key=lambda r: r["index"])
    print(f"memory: {len(recs)} samples ({s['failed']} failed), each a new true plant, in {wall:.0f} s")
    by_worker = {}
    for r in recs:
        by_worker.setdefault(r["worker"], []).append(r["worker_rss_mb"])
    for w, rss in by_worker.items():
        rss = np.asarray(rss, dtype=float)
        k = max(1, len(rss) // 10)
        slope = np.polyfit(np.arange(len(rss)), rss, 1)[0] * 100
        half = len(rss) // 2
        slope2 = np.polyfit(np.arange(half, len(rss)), rss[half:], 1)[0] * 100
        print(f"  worker {w}: {len(rss)} samples, RSS first tenth {rss[:k].mean():.0f} MiB, last tenth "
              f"{rss[-k:].mean():.0f} MiB, max {rss.max():.0f} MiB, slope {slope:+.1f} MiB per 100 samples "
              f"({slope2:+.1f} over the second half)")


ROBUSTNESS = os.path.join(ROOT, "scenarios", "robustness_mass_stiffness.toml")


def backends(tmp, workers=2, every=1):
    """The shipped robustness sweep (162 samples: 81 true plants x 2 controllers, 60 s at h = 0.05, implicit),
    builds included, with native and with pythonfmu units on the same LocalCluster; samples per minute of
    each and the ratio (target >= 5). ``every`` > 1: both backends run the same evenly spread subset, every
    ``every``-th sample of the sweep's order (said in the output)."""
    import re

    with open(ROBUSTNESS) as f:
        text = f.read()
    out = {}
    cluster, client = _cluster(workers)
    try:
        for backend in ("native", "pythonfmu"):   # warm the workers (imports, first FMU of each backend)
            warm = re.sub(r"values = \[[^\]]*\]", "values = [1.0]", text).replace("60.0", "1.0")
            warm = warm.replace('metric = "cosim"', f'metric = "cosim"\nbackend = "{backend}"')
            run_sweep(parse_sweep(ROBUSTNESS, warm), os.path.join(tmp, f"warm_{backend}"), client=client,
                      progress=False)
        for backend in ("native", "pythonfmu"):
            spec = parse_sweep(ROBUSTNESS, text.replace('metric = "cosim"', f'metric = "cosim"\nbackend = "{backend}"'))
            total = len(spec.samples)
            spec.samples = spec.samples[::every]
            if every > 1:
                print(f"  {backend}: the subset of every {every}th sample: {len(spec.samples)} of the sweep's {total} "
                      "(the same samples for both backends)", flush=True)
            t0 = time.perf_counter()
            s = run_sweep(spec, os.path.join(tmp, f"robust_{backend}"), client=client, progress=False)
            wall = time.perf_counter() - t0
            recs = list(_read_records(os.path.join(tmp, f"robust_{backend}", "records.jsonl")).values())
            inside = float(np.mean([r["sample_wall_s"] for r in recs]))
            steppers = sorted({str(r.get("stepper")) for r in recs})
            out[backend] = {"samples_per_min": len(recs) / wall * 60.0, "samples": len(recs), "of": total,
                            "every": every, "wall_s": wall, "failed": s["failed"], "mean_sample_s": inside,
                            "stepper": steppers}
            print(f"  robustness sweep, {backend} units: {len(recs)} samples ({s['failed']} failed) in {wall:.1f} s "
                  f"on {workers} workers = {out[backend]['samples_per_min']:.1f} samples/min (mean time inside a "
                  f"sample task {inside:.2f} s; stepper {', '.join(steppers)})", flush=True)
    finally:
        client.close()
        cluster.close()
    out["ratio"] = out["native"]["samples_per_min"] / out["pythonfmu"]["samples_per_min"]
    print(f"robustness sweep: native / pythonfmu samples per minute = {out['ratio']:.2f} (target >= 5)"
          + (f"; on the subset of every {every}th sample ({out['native']['samples']} of {out['native']['of']})"
             if every > 1 else ""))
    return out


def claims(b: dict) -> list:
    """The quotes docs/native.md and README.md make of the backends figures (see benchmarks/timings.py)."""
    n, p = b["native"], b["pythonfmu"]
    sub = f" (every {n['every']}th sample: {n['samples']} of {n['of']})" if n["every"] > 1 else f" ({n['samples']} samples)"
    q = (f"{n['samples_per_min']:.1f} samples per minute with native units, {p['samples_per_min']:.1f} with pythonfmu "
         f"units: {b['ratio']:.1f}x{sub}")
    return [("docs/native.md", q, "robustness sweep, 2 workers, builds included"),
            ("README.md", f"{b['ratio']:.1f}x the samples per minute", "robustness sweep native / pythonfmu")]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--memory-samples", type=int, default=500)
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument("--skip-backends", action="store_true", help="skip the robustness sweep native vs pythonfmu")
    ap.add_argument("--backends-every", type=int, default=1, metavar="K",
                    help="robustness sweep: run every K-th sample only (the same subset for both backends)")
    ap.add_argument("--json", default=None, metavar="FILE", help="write the backends figures to FILE (section "
                    "\"bench_sweep\" of the docs' timing file, see benchmarks/timings.py)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        if not args.skip_backends:
            b = backends(tmp, every=args.backends_every)
            if args.json:
                sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
                from timings import update_section

                update_section(args.json, "bench_sweep", {"backends": b},
                               " ".join(["python benchmarks/bench_sweep.py", *sys.argv[1:]]), claims(b))
        if not args.skip_throughput:
            throughput(tmp)
        if args.memory_samples:
            memory(tmp, args.memory_samples)


if __name__ == "__main__":
    main()
