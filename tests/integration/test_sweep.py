"""Sweeps on Dask: local cluster vs one-by-one runs, an external scheduler, resumption, failures,
sweep-file validation and the shipped robustness sweep's headline."""
import json
import math
import os
import socket
import subprocess
import sys

import pytest

from orchestrator.commands.sweep import SweepInterrupted, cosim_metrics, monolithic, run_sweep
from orchestrator.spec.sweep import SweepError, load_sweep, parse_sweep

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BASE = os.path.join(ROOT, "scenarios", "closed_loop_step.toml")

SMALL = f"""
name = "small"
scenario = "{BASE}"
keep = "all"
[simulation]
stop_time = 10.0
step_size = 0.05
[axes]
m_o = {{ values = [0.5, 2.0], relative = true }}
[[designs]]
label = "passive"
passivity = "enforce"
[[designs]]
label = "unenforced"
passivity = "check"
allow_failed_checks = true
"""

#: metrics that must agree between the sweep and a one-by-one run
COMPARED = ("theta_b_peak", "theta_b_peak_time", "settling_2", "settling_5", "tail_ratio", "deviation_ratio",
            "energy_residual", "max_constraint_violation", "steps", "stable_cosim", "growth_rate")


def _write(path, text):
    with open(path, "w") as f:
        f.write(text)
    return str(path)


def _records(out):
    from orchestrator.store.files import restore_nonfinite

    with open(os.path.join(out, "records.jsonl")) as f:   # standard JSON: non-finite numbers flagged, restored
        return {r["key"]: r for r in (restore_nonfinite(json.loads(line)) for line in f)}


def _same(a, b, rel=1e-12, key=None):
    if isinstance(a, bool) or isinstance(b, bool) or a is None or b is None:
        return a == b
    if key == "energy_residual":   # rounding noise (~1e-17 J): its last bits follow the energy monitor's block
        return abs(a - b) <= 1e-15  # boundaries, which the master's wall-clock flushes move on a loaded machine
    if math.isinf(a) or math.isinf(b):
        return a == b
    return abs(a - b) <= rel * max(abs(a), abs(b), 1e-300)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep")
    path = _write(d / "small.toml", SMALL)
    out = str(d / "local")
    summary = run_sweep(load_sweep(path), out, workers=2, progress=False)
    return path, out, summary


def test_local_cluster_matches_one_by_one_runs(small, tmp_path):
    """2 worker processes give the metrics of running each sample's scenario with `run`."""
    from orchestrator.cli import main
    from orchestrator.store.csv import read_results
    from fmus.parameters import PlantParameters
    from orchestrator.spec.scenario import load_scenario

    path, out, summary = small
    assert summary["complete"] and summary["done"] == 4 and summary["failed"] == 0
    assert summary["workers"] == 2
    recs = _records(out)
    assert len({r["worker"] for r in recs.values()}) >= 1
    for rec in recs.values():
        assert rec["status"] == "ok", rec["error"]
        assert rec["stable_by"] == "cosim"
        assert rec["plant_fingerprint"] != rec["controller_plant_fingerprint"]  # the deliberate pairing
        scen = os.path.join(out, "series", f"sample{rec['index']:05d}.toml")
        run_out = str(tmp_path / f"run{rec['index']}")
        fmu_dir = str(tmp_path / f"fmus{rec['index']}")  # one folder per true plant (run refuses to replace FMUs)
        assert main(["run", scen, "--out", run_out, "--fmu-dir", fmu_dir, "--quiet"]) == 0
        spec = load_scenario(scen)
        params = PlantParameters.from_dict(dict(spec.build["parameters"], N=10))
        assert params.fingerprint() == rec["plant_fingerprint"]
        with open(os.path.join(run_out, "energy.json")) as f:
            energy = json.load(f)
        twin = monolithic(spec, params, None, spec.stop_time, spec.step_size)
        mine = cosim_metrics(read_results(os.path.join(run_out, "results.csv")), energy, "object", twin)
        for k in COMPARED:
            assert _same(mine[k], rec[k], key=k), (k, mine[k], rec[k])


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_external_scheduler_and_worker(small, tmp_path):
    """`dask scheduler` and `dask worker` as separate processes on 127.0.0.1, reached through --scheduler."""
    from orchestrator.cli import main

    path, local_out, _ = small
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    procs = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]
    try:
        procs.append(subprocess.Popen([sys.executable, "-m", "dask", "worker", addr, "--nthreads", "1",
                                       "--nworkers", "1", "--no-dashboard", "--local-directory", str(tmp_path / "w")],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                                      cwd=str(tmp_path)))
        from dask.distributed import Client
        with Client(addr, timeout="60s") as c:
            c.wait_for_workers(1, timeout=60)
        out = str(tmp_path / "remote")
        assert main(["sweep", path, "--scheduler", addr, "--out", out, "--quiet"]) == 0
        remote, local = _records(out), _records(local_out)
        assert set(remote) == set(local)
        for key, rec in remote.items():
            assert rec["worker"] != "local" and rec["status"] == "ok"
            for k in COMPARED:
                assert _same(rec[k], local[key][k], key=k), (k, rec[k], local[key][k])
        with open(os.path.join(out, "sweep.json")) as f:
            assert json.load(f)["workers"] == 1
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def test_resume_after_interruption(tmp_path):
    path = _write(tmp_path / "small.toml", SMALL.replace('keep = "all"', 'keep = "none"'))
    spec = load_sweep(path)
    out = str(tmp_path / "out")
    with pytest.raises(SweepInterrupted, match="resume"):
        run_sweep(spec, out, workers=1, progress=False, stop_after=2)
    first = _records(out)
    assert 2 <= len(first) < 4
    with open(os.path.join(out, "sweep.json")) as f:
        assert json.load(f)["complete"] is False
    summary = run_sweep(load_sweep(path), out, workers=1, progress=False)
    assert summary["complete"] and summary["done"] == 4
    assert summary["samples_run_now"] == 4 - len(first)
    after = _records(out)
    for key, rec in first.items():
        assert after[key] == rec  # not recomputed (wall times and worker address identical)
    with open(os.path.join(out, "records.jsonl")) as f:
        assert sum(1 for _ in f) == 4  # every sample recorded once
    # a different sweep in the same folder is refused, nothing overwritten
    other = _write(tmp_path / "other.toml", SMALL.replace("[0.5, 2.0]", "[0.5, 3.0]"))
    with pytest.raises(SweepError, match="different sweep"):
        run_sweep(load_sweep(other), out, workers=1, progress=False)
    assert _records(out) == after


def test_failing_sample_is_recorded_and_the_sweep_completes(tmp_path, capsys):
    """Jacobi at h = 0.3 diverges until the energy watchdog stops it: recorded, not fatal."""
    from orchestrator.cli import main

    path = _write(tmp_path / "fail.toml", f"""
name = "fail"
scenario = "{BASE}"
keep = "failures"
[simulation]
stop_time = 800.0
algorithm = "jacobi"
[axes]
step_size = [0.3, 0.5]
""")
    out = str(tmp_path / "out")
    assert main(["sweep", path, "--out", out, "--workers", "2", "--quiet"]) == 3
    err = capsys.readouterr().err
    assert "warning: 2 sample(s) failed" in err and "Traceback" not in err
    recs = sorted(_records(out).values(), key=lambda r: r["index"])
    for r in recs:
        assert r["status"] == "failed"
        assert "energy watchdog" in r["error"] and "run stopped at t = " in r["error"]
        assert r["stable"] is False and r["stable_by"] == "cosim" and r["stable_eigen"] is True
        assert os.path.exists(os.path.join(out, "series", f"sample{r['index']:05d}.csv"))
    with open(os.path.join(out, "sweep.json")) as f:
        s = json.load(f)
    assert s["complete"] and s["failed"] == 2 and s["done"] == 2


def test_sweep_file_problems_reported_together_with_locations(tmp_path, capsys):
    from orchestrator.cli import main

    path = _write(tmp_path / "bad.toml", f"""name = "bad"
scenario = "{BASE}"
metric = "fast"
[sampling]
method = "monte-carlo"
samples = 0
[axes]
m_o = {{ values = [0.5, -1.0], relative = true }}
EI = {{ distribution = "log-uniform", low = 0.0, high = 5.0 }}
algorithm = ["jacobi", "rk4"]
colour = [1, 2]
[[designs]]
label = "a"
passivity = "maybe"
order = 99
no_such_setting = 2.0
""")
    with pytest.raises(SweepError) as exc:
        load_sweep(path)
    text = "\n".join(exc.value.problems)
    for needle in ("metric (line 3): must be one of cosim, eigen",
                   "sampling.samples (line 6): monte-carlo needs samples",
                   "axes.EI.low (line 9): a log-uniform distribution needs low > 0",
                   "axes.algorithm.values[2] (line 10): must be one of jacobi, gauss-seidel, implicit; got 'rk4'",
                   "axes.colour (line 11): unknown axis",
                   "designs[1].passivity (line 14): must be one of check, enforce; got 'maybe' (as build.passivity)",
                   "designs[1].order (line 15): must be an integer with 1 <= order < 40",
                   "designs[1].no_such_setting (line 16): unknown design setting; the design settings are: order",
                   "axes.m_o (line 8): sample 2: parameter m_o (object mass) must be > 0"):
        assert needle in text, (needle, text)
    assert main(["sweep", path]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "Traceback" not in err
    assert not os.path.exists(os.path.join("results", "bad"))
    with pytest.raises(SweepError, match="scenario.*missing.toml"):
        parse_sweep(str(tmp_path / "x.toml"), 'scenario = "missing.toml"\n')


def test_design_keys_follow_build_fmus_signature(monkeypatch):
    import fmus.packaging.build as build

    def fake(params=None, order=4, out="x", *, state_weight=1.0, input_weight=1e-3, passivity="check",
             theta_weight=1.0, allow_failed_checks=False, force=False, names=None):
        return {}

    monkeypatch.setattr(build, "build_fmus", fake)
    spec = parse_sweep(os.path.join(ROOT, "scenarios", "x.toml"), f"""scenario = "{BASE}"
[axes]
theta_weight = [1.0, 10.0]
[[designs]]
label = "lenient"
allow_failed_checks = true
""")
    assert [s.design["theta_weight"] for s in spec.samples] == [1.0, 10.0]
    assert all(s.design["allow_failed_checks"] is True for s in spec.samples)


def test_monte_carlo_and_latin_hypercube_are_seeded(tmp_path):
    text = f"""scenario = "{BASE}"
[sampling]
method = "latin-hypercube"
samples = 8
seed = 3
[axes]
m_o = {{ distribution = "log-uniform", low = 0.2, high = 5.0, relative = true }}
algorithm = ["implicit", "jacobi"]
"""
    a = parse_sweep(str(tmp_path / "a.toml"), text)
    b = parse_sweep(str(tmp_path / "a.toml"), text)
    assert len(a.samples) == 16 and [s.key for s in a.samples] == [s.key for s in b.samples]
    mo = sorted(s.plant["m_o"] for s in a.samples if s.simulation["algorithm"] == "jacobi")
    # one draw in each of the 8 equal-probability strata of the log-uniform law
    import numpy as np
    strata = np.floor((np.log(mo) - np.log(0.2)) / (np.log(25.0) / 8)).astype(int)
    assert sorted(strata) == list(range(8))
    c = parse_sweep(str(tmp_path / "a.toml"), text.replace("seed = 3", "seed = 4"))
    assert [s.key for s in c.samples] != [s.key for s in a.samples]


def test_robustness_headline(tmp_path):
    """The shipped robustness sweep (81 true plants x 2 controllers), stability by the eigenvalue fast
    path, with 4 samples co-simulated as a check."""
    path = os.path.join(ROOT, "scenarios", "robustness_mass_stiffness.toml")
    with open(path) as f:
        text = f.read().replace('metric = "cosim"', 'metric = "eigen"').replace("check_subset = 6",
                                                                              "check_subset = 4")
    spec = parse_sweep(path, text)
    assert len(spec.samples) == 162
    s = run_sweep(spec, str(tmp_path / "rob"), workers=2, progress=False)
    assert s["complete"] and s["failed"] == 0, s["failures"]
    passive, other = s["designs"]["passive"], s["designs"]["unenforced"]
    assert passive["controller_passive"] is True
    # measured on this branch: passive stable in 81 of 81, unenforced in 81 of 81 (with the default
    # weights the unenforced design is itself certified passive); theory: passive => stable for every sample
    assert passive["stable"] == passive["samples"] == 81
    assert other["stable"] + other["unstable"] == 81
    assert passive["stable"] >= other["stable"]
    # the co-simulated check samples: every decided record verdict agrees with the eigenvalues
    assert s["eigen_vs_cosim"]["checked"] >= 3 and s["eigen_vs_cosim"]["agree"] == s["eigen_vs_cosim"]["checked"]
    recs = _records(str(tmp_path / "rob"))
    worst = max(r["eig_max_real"] for r in recs.values() if r["design"] == "passive")
    assert worst < 0
    assert all(r["stable_by"] == "eigen" for r in recs.values())
    assert os.path.exists(tmp_path / "rob" / "stability_map.png")


@pytest.mark.parametrize("backend", ["native", "pythonfmu"])
def test_sweep_runs_the_units_of_the_backend_it_asks_for(tmp_path, capsys, backend):
    """``backend`` at the top of the sweep file: the FMUs built for the samples (and held by the workers)
    are of that backend (their generationTool), the native ones stepped by the compiled kernel."""
    import shutil
    import zipfile

    from fmpy import read_model_description

    from orchestrator.cli import main

    if backend == "native" and shutil.which(os.environ.get("CC", "cc")) is None:
        pytest.skip("no C compiler for the native units")
    text = SMALL.replace('keep = "all"', f'keep = "none"\nbackend = "{backend}"').replace(
        "stop_time = 10.0", "stop_time = 2.0").replace("[0.5, 2.0]", "[0.5]")
    text = text[:text.index("[[designs]]\nlabel = \"unenforced\"")]
    path = _write(tmp_path / "b.toml", text)
    spec = load_sweep(path)
    assert spec.backend == backend and spec.backend_reason == "asked for"
    assert {s.design["backend"] for s in spec.samples} == {backend}
    out = str(tmp_path / "out")
    assert main(["sweep", path, "--out", out, "--workers", "1", "--quiet"]) == 0
    assert f"{backend} units (asked for)" in capsys.readouterr().err
    fmus = [os.path.join(r, f) for r, _, fs in os.walk(os.path.join(out, "fmus")) for f in fs if f.endswith(".fmu")]
    assert {os.path.basename(f) for f in fmus} == {"Beam.fmu", "Object.fmu", "Controller.fmu"}
    for f in fmus:
        tool = read_model_description(f).generationTool or ""
        assert ("native backend" in tool) == (backend == "native"), (f, tool)
        if backend == "native":
            with zipfile.ZipFile(f) as z:
                assert any(n.endswith("ph_unit.c") for n in z.namelist())
    rec = next(iter(_records(out).values()))
    assert rec["status"] == "ok" and rec["backend"] == backend
    assert (rec["stepper"] == "kernel") == (backend == "native")
    assert json.load(open(os.path.join(out, "sweep.json")))["backend"] == backend


def test_sweep_backend_default_and_bad_values(tmp_path, monkeypatch):
    from orchestrator.spec.sweep import default_backend

    monkeypatch.setenv("CC", "no-such-compiler-here")
    assert default_backend()[0] == "pythonfmu"
    spec = parse_sweep(str(tmp_path / "d.toml"), SMALL)
    assert spec.backend == "pythonfmu" and "no C compiler" in spec.backend_reason
    monkeypatch.setenv("CC", "cc")
    if default_backend()[0] == "native":
        assert parse_sweep(str(tmp_path / "d.toml"), SMALL).samples[0].design["backend"] == "native"
    bad = SMALL.replace('keep = "all"', 'keep = "all"\nbackend = "fortran"').replace(
        'passivity = "enforce"', 'passivity = "enforce"\nbackend = "cobol"')
    with pytest.raises(SweepError) as err:
        parse_sweep(str(tmp_path / "e.toml"), bad)
    text = "\n".join(err.value.problems)
    assert "must be one of native, pythonfmu; got 'fortran'" in text and text.startswith("backend (line 5)")
    assert "designs[1].backend (line" in text and "must be one of pythonfmu, native; got 'cobol' (as build.backend)" in text
