"""Scenario validation (all problems with locations, before anything runs) and failure handling."""
import json
import os
import subprocess
import sys

import pytest

from orchestrator.engine.master import RunFailed, run_system
from orchestrator.spec.toml import ScenarioError
from orchestrator.spec.scenario import load_scenario, parse_scenario

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_shipped_scenarios_parse(scenario_path):
    for name in ("open_loop_step", "closed_loop_step", "free_vibration", "steel_strip_free_vibration"):
        spec = load_scenario(scenario_path(name))
        assert spec.units and spec.bonds


def test_structural_problems_reported_together():
    text = '''
[simulation]
stop_time = -1
step_size = "fast"
algorithm = "magic"
[units.beam]
fmu = "Beam.fmu"
[[bonds]]
name = "tip"
a = ["beam.v_b", "beam.F_b"]
b = ["objekt.F", "objekt.v"]
sign = 2
[[sources]]
input = "beam.tau_1"
kind = "ramp"
'''
    with pytest.raises(ScenarioError) as exc:
        parse_scenario("broken.toml", text)
    msg = str(exc.value)
    for part in ["simulation.stop_time (line 3): must be > 0; got -1",
                 "simulation.step_size (line 4): must be a finite number; got 'fast'",
                 "simulation.algorithm (line 5): must be one of jacobi, gauss-seidel, implicit; got 'magic'",
                 "bonds[1] (tip).b[0] (line 11): unit 'objekt' is not defined",
                 "bonds[1] (tip).sign (line 12): must be the integer +1 or -1; got 2",
                 "sources[1].conjugate", "sources[1].kind"]:
        assert part in msg, (part, msg)
    assert len(exc.value.problems) >= 7


def test_syntax_error_is_reported():
    with pytest.raises(ScenarioError, match="TOML syntax error"):
        parse_scenario("bad.toml", "[simulation\nstop_time = 1")


def test_problems_against_fmus_reported_together(tmp_path, fmu_dir, scenario_path):
    text = open(scenario_path("closed_loop_step")).read()
    text = text.replace('b = ["object.F", "object.v"]', 'b = ["object.v", "object.F"]')      # causality mismatch
    text = text.replace('input = "beam.tau_3"', 'input = "beam.tau_9"')                      # unknown variable
    text = text.replace('name = "actuator_2"\na = ["beam.tau_2", "beam.y_2"]\nb = ["controller.y_2", "controller.u_2"]\nsign = -1',
                        'name = "actuator_2"\na = ["beam.tau_1", "beam.y_2"]\nb = ["controller.y_1", "controller.u_2"]\nsign = -1')
    text = text.replace('[units.object]\nfmu = "Object.fmu"', '[units.object]\nfmu = "Object.fmu"\n[units.object.parameters]\nk1 = 2.0\nzeta = 1.0')
    path = tmp_path / "broken.toml"
    path.write_text(text)
    spec = load_scenario(str(path))
    with pytest.raises(ScenarioError) as exc:
        run_system(spec, str(tmp_path / "out"), fmu_dir=fmu_dir, progress=False)
    msg = str(exc.value)
    for part in ["object.v is an output, expected an input (causality mismatch)",
                 "object.F is an input, expected an output (causality mismatch)",
                 "unit 'beam' has no variable 'tau_9'",
                 "input beam.tau_1 is driven more than once",
                 "input controller.y_2 is not connected",
                 "units.object.parameters.zeta", "unit 'object' has no parameter 'zeta'",
                 "fingerprint mismatch: the controller was designed for plant"]:
        assert part in msg, (part, msg)
    assert "(line " in msg
    assert not (tmp_path / "out" / "results.csv").exists()   # nothing ran


def test_unit_fed_non_finite_value_stops_run_and_keeps_results(tmp_path, fmu_dir, scenario_path):
    spec = load_scenario(scenario_path("open_loop_step"))
    spec.sources[0].kind = "sine"        # a signal that turns non-finite at run time
    spec.sources[0].frequency = 1.0
    spec.sources[0].start = 0.5
    spec.sources[0].value = float("inf")
    out = tmp_path / "fail"
    with pytest.raises(RunFailed) as exc:
        run_system(spec, str(out), fmu_dir=fmu_dir, progress=False)
    msg = str(exc.value)
    assert "unit 'beam': fmi2DoStep failed at t = 0.5" in msg and "status discard" in msg
    assert "tau_1 = nan" in msg or "tau_1 = inf" in msg
    energy = json.loads((out / "energy.json").read_text())
    assert energy["complete"] is False and energy["stopped_at"] == pytest.approx(0.5)
    assert "tau_1" in energy["error"]
    rows = (out / "results.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 51    # header, t = 0 .. 0.5 kept


def test_cli_run_bad_unit_parameter_refused_before_the_run(tmp_path, fmu_dir, scenario_path):
    text = open(scenario_path("open_loop_step")).read().replace(
        '[units.beam]\nfmu = "Beam.fmu"', '[units.beam]\nfmu = "Beam.fmu"\n[units.beam.parameters]\nEI = -1.0')
    path = tmp_path / "bad_ei.toml"
    path.write_text(text.replace("stop_time = 100.0", "stop_time = 1.0"))
    line = text.splitlines().index("EI = -1.0") + 1
    out = tmp_path / "o"
    r = subprocess.run([sys.executable, "-m", "orchestrator", "run", str(path), "--out", str(out), "--fmu-dir", fmu_dir,
                        "--quiet"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2
    assert f"units.beam.parameters.EI (line {line}): parameter EI (bending stiffness E*I) must be > 0" in r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists() or not any(out.iterdir())    # refused before anything was written


def test_cli_run_reference_compare(tmp_path, fmu_dir, scenario_path):
    run_dir, ref_dir = tmp_path / "run", tmp_path / "ref"
    base = [sys.executable, "-m", "orchestrator"]
    r = subprocess.run(base + ["run", scenario_path("closed_loop_step"), "--stop-time", "1", "--out", str(run_dir),
                               "--fmu-dir", fmu_dir, "--quiet"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    for f in ("results.csv", "energy.json", "theta_b.png", "energy.png"):
        assert (run_dir / f).exists()
    energy = json.loads((run_dir / "energy.json").read_text())
    assert {"bonds", "total_residual", "max_constraint_violation"} <= set(energy)
    header = (run_dir / "results.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "time" and "object.q_2" in header
    r = subprocess.run(base + ["reference", scenario_path("closed_loop_step"), "--stop-time", "1", "--out", str(ref_dir)],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    r = subprocess.run(base + ["compare", str(run_dir), str(ref_dir), "--json"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    table = {row["column"]: row for row in json.loads(r.stdout)}
    assert table["object.q_2"]["max_rel"] < 1e-9
    ssp = tmp_path / "cl.ssp"
    r = subprocess.run(base + ["export-ssp", scenario_path("closed_loop_step"), "--out", str(ssp), "--fmu-dir", fmu_dir],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    import zipfile
    with zipfile.ZipFile(ssp) as z:
        names = z.namelist()
        ssd = z.read("SystemStructure.ssd").decode()
    assert {"SystemStructure.ssd", "resources/BeamClamped.fmu", "resources/Object.fmu", "resources/Controller.fmu"} <= set(names)
    assert 'factor="-1.0" offset="1.0"' in ssd      # torque = reference - controller output
    r = subprocess.run(base + ["run", "no_such.toml"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode != 0 and "cannot read the file" in r.stderr


def test_unknown_keys_and_bad_parameter_values_are_reported():
    text = ('foo = 1\n[simulation]\nbar = 2\n[units.beam]\nfmu = "Beam.fmu"\nzz = 1\n'
            '[units.beam.parameters]\nEI = "x"\n[build]\nqq = 1\n')
    with pytest.raises(ScenarioError) as exc:
        parse_scenario("keys.toml", text)
    msg = str(exc.value)
    for part in ["foo (line 1): unknown section or key; allowed: bonds, build, constraints",
                 "simulation.bar (line 3): unknown key; allowed: stop_time, step_size, algorithm, record, order",
                 "units.beam.zz (line 6): unknown key; allowed: fmu, parameters",
                 "units.beam.parameters.EI (line 8): must be a finite number; got 'x'",
                 "build.qq (line 10): unknown key; allowed: elements, order"]:
        assert part in msg, (part, msg)
