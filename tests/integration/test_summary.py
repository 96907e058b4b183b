"""The main job's summary: the twin run, fig4.png and summary.json, recomputed from the CSV files."""
import json
import math
import os
import subprocess
import sys

import pytest

from fmus.metrics import comparison_metrics, response_metrics
from orchestrator.store.csv import read_results
from orchestrator.spec.toml import ScenarioError
from orchestrator.spec.scenario import parse_scenario

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _same(a, b):
    """Summary value (None for 'not settled') against the metrics function's value (inf)."""
    if b is None or (isinstance(b, float) and math.isinf(b)):
        return a is None
    return a == pytest.approx(b, rel=1e-12, abs=1e-15)


@pytest.fixture(scope="module")
def main_job(tmp_path_factory, fmu_dir, scenario_path):
    """The README's main job, shortened to 60 s (two runs of 6000 steps)."""
    out = tmp_path_factory.mktemp("main") / "closed_loop"
    r = subprocess.run([sys.executable, "-m", "orchestrator", "run", scenario_path("closed_loop_step"), "--out",
                        str(out), "--stop-time", "60", "--fmu-dir", fmu_dir, "--quiet"],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return out, r.stdout


def test_main_job_writes_fig4_and_a_summary_that_matches_the_csv(main_job):
    out, stdout = main_job
    assert (out / "fig4.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    s = json.loads((out / "summary.json").read_text())
    twin = out / "open_loop_step"
    run, ref = read_results(str(out / "results.csv")), read_results(str(twin / "results.csv"))
    assert s["samples"] == len(run["time"]) == len(ref["time"]) == 6001 and s["t_end"] == pytest.approx(60.0)
    for got, cols in ((s["theta_b"], run), (s["compare_with"]["theta_b"], ref)):
        want = response_metrics(cols["time"], cols["object.q_2"])
        for k in ("peak", "peak_time", "final", "settling_2", "settling_5"):
            assert _same(got[k], want[k]), (k, got[k], want[k])
    want = comparison_metrics(run["time"], ref["object.q_2"], run["object.q_2"])
    assert s["comparison"]["tail_ratio"] == pytest.approx(want["tail_ratio"], rel=1e-12)
    assert s["comparison"]["deviation_ratio"] == pytest.approx(want["deviation_ratio"], rel=1e-12)
    assert s["comparison"]["tail_ratio"] < 0.5        # the controller damps the ringing
    for got, folder in ((s["energy"], out), (s["compare_with"]["energy"], twin)):
        energy = json.loads((folder / "energy.json").read_text())
        assert got["total_residual"] == energy["total_residual"]
        assert got["relative_residual"] == pytest.approx(abs(energy["total_residual"]) / energy["energy_scale"])
        assert got["relative_residual"] < 1e-10 and got["complete"] is True
    assert s["compare_with"]["scenario"] == "open_loop_step" and s["figure"] == "fig4.png"
    # the console summary prints the same figures
    assert "tail ratio" in stdout and f"{s['comparison']['tail_ratio']:.3e}" in stdout
    assert f"{s['theta_b']['peak']:+.4f} rad" in stdout


def test_compare_with_must_name_another_scenario_and_exist_before_the_run(tmp_path, fmu_dir, scenario_path):
    text = open(scenario_path("closed_loop_step")).read()
    path = str(tmp_path / "x.toml")
    for value, message in (("3", "must be the file name of another scenario"), ('"/abs/twin.toml"', "relative"),
                           ('"x.toml"', "not this file")):
        with open(path, "w") as f:
            f.write(text.replace('compare_with = "open_loop_step.toml"', f"compare_with = {value}"))
        with pytest.raises(ScenarioError) as exc:
            parse_scenario(path, open(path).read())
        assert "simulation.compare_with" in str(exc.value) and message in str(exc.value)
    # a copy elsewhere parses (a sweep parses copies), but `run` refuses it before anything runs
    with open(path, "w") as f:
        f.write(text)
    parse_scenario(path, text)
    out = tmp_path / "o"
    r = subprocess.run([sys.executable, "-m", "orchestrator", "run", path, "--out", str(out), "--fmu-dir", fmu_dir,
                        "--quiet"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode != 0
    assert "simulation.compare_with" in r.stderr and "open_loop_step.toml does not exist" in r.stderr
    assert not (out / "results.csv").exists()


def test_failing_twin_exits_nonzero_and_keeps_both_runs(tmp_path, fmu_dir, scenario_path):
    """A twin that fails (bad parameter) makes the main job exit 1; the main run's files stay."""
    twin = open(scenario_path("open_loop_step")).read().replace(
        '[units.beam]\nfmu = "Beam.fmu"', '[units.beam]\nfmu = "Beam.fmu"\n[units.beam.parameters]\nEI = -1.0')
    (tmp_path / "bad_twin.toml").write_text(twin)
    main = open(scenario_path("closed_loop_step")).read().replace('"open_loop_step.toml"', '"bad_twin.toml"')
    (tmp_path / "main.toml").write_text(main)
    out = tmp_path / "o"
    r = subprocess.run([sys.executable, "-m", "orchestrator", "run", str(tmp_path / "main.toml"), "--out", str(out),
                        "--stop-time", "0.5", "--fmu-dir", fmu_dir, "--quiet"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 1
    assert "the twin run" in r.stderr and "EI" in r.stderr
    assert (out / "results.csv").exists() and (out / "summary.json").exists() and not (out / "fig4.png").exists()
    twin_energy = out / "open_loop_step" / "energy.json"   # refused before it ran, or stopped: never "complete"
    assert not twin_energy.exists() or json.loads(twin_energy.read_text())["complete"] is False
    s = json.loads((out / "summary.json").read_text())
    assert "comparison" not in s and "EI" in s["compare_with_error"]


def test_the_twin_runs_with_the_runs_step_control_and_watchdog(tmp_path, fmu_dir, scenario_path):
    """--step-control energy and --watchdog warn reach the twin too: it is compared on equal terms (the twin of a
    long energy-controlled jacobi run was once stopped by the default watchdog at fixed steps, exit 1)."""
    out = tmp_path / "o"
    r = subprocess.run([sys.executable, "-m", "orchestrator", "run", scenario_path("closed_loop_step"), "--out",
                        str(out), "--stop-time", "0.5", "--algorithm", "jacobi", "--step-control", "energy",
                        "--watchdog", "warn", "--energy-tolerance", "0.05", "--max-steps", "100000", "--fmu-dir",
                        fmu_dir, "--quiet"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    run, twin = (json.loads((d / "energy.json").read_text()) for d in (out, out / "open_loop_step"))
    for e in (run, twin):
        assert e["status"] == "complete" and e["algorithm"] == "jacobi"
        assert e["watchdog"]["policy"] == "warn" and e["watchdog"]["tolerance"] == 0.05
        assert e["step_control"]["accepted"] > 0 and e["step_size"] is None


def _fake_run(folder, residual, scale=1.0):
    import numpy as np
    folder.mkdir()
    t = np.linspace(0.0, 10.0, 101)
    np.savetxt(folder / "results.csv", np.column_stack([t, np.sin(t)]), delimiter=",", header="time,object.q_2",
               comments="")
    (folder / "energy.json").write_text(json.dumps({"total_residual": residual, "energy_scale": scale,
                                                    "complete": True}))


def test_summary_warns_when_the_energy_balance_does_not_close(tmp_path):
    from orchestrator.results.summary import SummaryError, summary_warnings, summary_from_folders
    _fake_run(tmp_path / "good", 1e-15)
    _fake_run(tmp_path / "leaky", 0.3)
    assert summary_warnings(summary_from_folders(str(tmp_path / "good"))) == []
    w = summary_warnings(summary_from_folders(str(tmp_path / "leaky"), info={"scenario": "leaky"}))
    assert len(w) == 1 and "leaky" in w[0] and "does not close" in w[0]
    s = summary_from_folders(str(tmp_path / "good"))
    assert s["theta_b"]["settling_5"] is None        # a sine never settles: null, not inf
    with pytest.raises(SummaryError, match="does not exist"):
        summary_from_folders(str(tmp_path / "missing"))


def test_runs_on_different_time_grids_are_compared_on_this_runs_times(tmp_path):
    """With step control the twin may take other steps: it is interpolated onto the run's times."""
    import numpy as np

    from orchestrator.results.summary import SummaryError, summary_from_folders
    for name, n, amp in (("run", 201, 0.1), ("twin", 81, 1.0)):
        d = tmp_path / name
        d.mkdir()
        t = np.linspace(0.0, 20.0, n)
        np.savetxt(d / "results.csv", np.column_stack([t, 1 + amp * np.sin(t)]), delimiter=",",
                   header="time,object.q_2", comments="")
        (d / "energy.json").write_text(json.dumps({"total_residual": 0.0, "energy_scale": 1.0, "complete": True}))
    s = summary_from_folders(str(tmp_path / "run"), str(tmp_path / "twin"))
    assert s["comparison"]["twin_interpolated"] is True
    assert s["comparison"]["tail_ratio"] == pytest.approx(0.01, rel=0.05)
    short = tmp_path / "short"
    short.mkdir()
    np.savetxt(short / "results.csv", np.column_stack([np.linspace(0, 5, 11), np.ones(11)]), delimiter=",",
               header="time,object.q_2", comments="")
    (short / "energy.json").write_text("{}")
    with pytest.raises(SummaryError, match="cannot be compared"):
        summary_from_folders(str(tmp_path / "run"), str(short))


def test_a_rewritten_results_file_is_read_again(tmp_path):
    """The summary keeps a parsed results.csv for its later passes, never a stale copy of a changed file."""
    import numpy as np

    from orchestrator.results.summary import summary_from_folders
    _fake_run(tmp_path / "run", 0.0)
    first = summary_from_folders(str(tmp_path / "run"))
    assert summary_from_folders(str(tmp_path / "run")) == first      # from the kept blocks: the same figures
    t = np.linspace(0.0, 10.0, 101)
    np.savetxt(tmp_path / "run" / "results.csv", np.column_stack([t, 2 * np.sin(t)]), delimiter=",",
               header="time,object.q_2", comments="")
    again = summary_from_folders(str(tmp_path / "run"))
    assert again["theta_b"]["peak"] == pytest.approx(2 * first["theta_b"]["peak"], rel=1e-12)
