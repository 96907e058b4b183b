"""Probe: the master's runs with the block-stepping kernel against the Python path, in a process of its own.

Run by tests/fmu/test_native_c.py with the kernel compiled under AddressSanitizer/UBSan
(``TIMOSHENKO_PH_KERNEL_CFLAGS``, the sanitizer runtimes preloaded): every algorithm with and without
the clamp, a block that hands a step back, an FMU error inside a block, the CSV layout pass.
Prints ``RESULT {json}``.
"""
import json
import os
import sys
import tempfile
from dataclasses import replace

import numpy as np

from fmus.native.kernel import load_kernel, unavailable_reason
from orchestrator.store.csv import _format_rows
from orchestrator.engine.master import RunFailed, run_system
from orchestrator.spec.settings import WatchdogSettings
from orchestrator.interop.ssp import to_clamped
from orchestrator.spec.scenario import load_scenario

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def run(spec, fmu_dir, alg, kernel, stop=3.0, **kw):
    out = tempfile.mkdtemp()
    paths = {n: os.path.join(fmu_dir, u.fmu) for n, u in spec.units.items()}
    try:
        r = run_system(spec, out, algorithm=alg, stop_time=stop, progress=False, paths=paths, kernel=kernel, **kw)
        err = None
        stepper = r.energy["stepper"]
    except RunFailed as exc:
        err = str(exc).replace(out, "OUT")
        stepper = json.load(open(os.path.join(out, "energy.json")))["stepper"]
    return open(os.path.join(out, "results.csv"), "rb").read(), err, stepper


def main():
    fmu_dir = sys.argv[1]
    if load_kernel() is None:
        print("RESULT " + json.dumps({"error": unavailable_reason()}))
        return
    base = load_scenario(os.path.join(ROOT, "scenarios", "closed_loop_step.toml"))
    res = {}
    for clamped in (False, True):
        spec = to_clamped(base) if clamped else base
        for alg in ("jacobi", "gauss-seidel", "implicit"):
            a, b = run(spec, fmu_dir, alg, None), run(spec, fmu_dir, alg, False)
            res[f"{alg}:{clamped}"] = a[0] == b[0] and a[2] == "kernel"
    spec = replace(base, sources=[replace(base.sources[0], value=1e300, start=1.37)] + base.sources[1:])
    a = run(spec, fmu_dir, "jacobi", None, watchdog=WatchdogSettings("off"))
    b = run(spec, fmu_dir, "jacobi", False, watchdog=WatchdogSettings("off"))
    res["fmu_error"] = a[1] is not None and a[1] == b[1] and a[0] == b[0]
    x = np.random.default_rng(5).standard_normal((400, 9)) * 10.0 ** np.arange(-7, 2)
    res["csv"] = _format_rows(x) == ("\n".join(",".join(map(repr, r)) for r in (x + 0.0).tolist()) + "\n").encode()
    print("RESULT " + json.dumps(res))


if __name__ == "__main__":
    main()
