"""Benchmark: the master on the closed-loop scenario (issue 5).

N = 10, 10^4 macro steps of 0.01 s. Prints, in one run:
* wall time per macro step for jacobi, gauss-seidel and implicit;
* the master's own overhead as a share of the time spent inside FMI calls
  (time of the stepping loop minus the time inside FMI calls, over the latter;
  instantiation and initialisation excluded; target below 30 % for jacobi);
* implicit / jacobi (target <= 3);
* our jacobi against libcosim's fixed-step algorithm on the same FMUs and step
  (the constraint-free system exported as SSP: BeamClamped + Object + Controller),
  target: ours not slower.

Run: python benchmarks/bench_orchestrator.py [steps]
"""
import gc
import os
import sys
import tempfile
import time

from orchestrator.engine.units import resolve_fmus
from orchestrator.engine.master import run_system
from orchestrator.spec.settings import WatchdogSettings
from orchestrator.interop.ssp import export_ssp, to_clamped
from orchestrator.spec.scenario import load_scenario

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main(steps):
    spec = load_scenario(os.path.join(ROOT, "scenarios", "closed_loop_step.toml"))
    h = 0.01
    T = steps * h
    tmp = tempfile.mkdtemp(prefix="bench_orch_")
    clamped = to_clamped(spec)
    paths = resolve_fmus(clamped)
    # jacobi diverges at 10 ms (issue 9): the watchdog warns instead of stopping, so the whole loop is timed
    r = run_system(clamped, os.path.join(tmp, "jacobi_clamped"), algorithm="jacobi", stop_time=T, step_size=h,
                   progress=False, paths=paths, watchdog=WatchdogSettings("warn"))
    ours = r.energy["loop_time_s"] / steps
    del r
    gc.collect()
    ssp = export_ssp(clamped, paths, os.path.join(tmp, "closed_loop.ssp"))
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level

    log_output_level(CosimLogLevel.ERROR)
    ex = CosimExecution.from_ssp_file(ssp, step_size=int(round(h * 1e9)))
    t0 = time.perf_counter()
    ex.simulate_until(int(round(T * 1e9)))
    theirs = (time.perf_counter() - t0) / steps
    print(f"constraint-free system (BeamClamped + Object + Controller), fixed step {h} s:")
    print(f"  our jacobi (with recorder and energy monitor) {ours * 1e6:8.1f} us/step")
    print(f"  libcosim fixed-step (no observer)            {theirs * 1e6:8.1f} us/step")
    print(f"  ours / libcosim = {ours / theirs:.2f} (target <= 1)")
    gc.collect()

    per = {}
    print(f"closed-loop scenario, N = 10, {steps} steps of {h} s")
    for alg in ("jacobi", "gauss-seidel", "implicit"):
        r = run_system(spec, os.path.join(tmp, alg), algorithm=alg, stop_time=T, step_size=h, progress=False,
                       watchdog=WatchdogSettings("warn"))
        e = r.energy
        per[alg] = e["loop_time_s"] / steps
        over = (e["loop_time_s"] - e["loop_fmi_call_time_s"]) / e["loop_fmi_call_time_s"]
        print(f"  {alg:13s} {per[alg] * 1e6:8.1f} us/step   FMI calls {e['loop_fmi_calls'] / steps:5.1f}/step, "
              f"{e['loop_fmi_call_time_s'] / steps * 1e6:7.1f} us/step inside them; master overhead {100 * over:5.1f} %")
    print(f"  implicit / jacobi = {per['implicit'] / per['jacobi']:.2f} (target <= 3)")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 10_000)
