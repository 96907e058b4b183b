"""Coupling that knows when it is wrong (issue 9): the energy watchdog, the energy-controlled step, the
verified SSP step for libcosim, and compare over time."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from orchestrator.engine.units import resolve_fmus
from orchestrator.engine.master import run_system
from orchestrator.spec.settings import WatchdogSettings
from orchestrator.commands.reference import compare_results, monolithic_for_scenario
from orchestrator.store.csv import read_results
from orchestrator.interop.ssp import VERIFIED_FIXED_STEPS, export_ssp, fixed_step_for, to_clamped
from orchestrator.spec.settings import StepControlSettings
from orchestrator.engine.step_control import read_step_history
from orchestrator.spec.toml import ScenarioError
from orchestrator.spec.scenario import load_scenario, parse_scenario

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(scope="module")
def closed(scenario_path):
    return load_scenario(scenario_path("closed_loop_step"))


@pytest.fixture(scope="module")
def exact(closed, fmu_dir):
    """The exact monolithic solution of the closed loop on a 2.5 ms grid (interpolated linearly for other grids:
    error below 1e-6 rad)."""
    ref = monolithic_for_scenario(closed, "exact", step_size=0.0025, paths=resolve_fmus(closed, fmu_dir))
    return ref["time"], ref["object.q_2"]


def deviation(data, exact):
    t, q = exact
    return np.abs(data["object.q_2"] - np.interp(data["time"], t, q))


# With the default (physical-weight) controller, jacobi diverges on the closed loop from h = 40 ms (at 10 ms it
# creates 7e-4 J over 100 s and stays within the tolerance; with the previous default design it diverged at 10 ms).
H_DIVERGES = 0.04


def test_jacobi_diverging_is_stopped_by_the_watchdog(tmp_path, fmu_dir, scenario_path):
    out = tmp_path / "j40"
    r = subprocess.run([sys.executable, "-m", "orchestrator", "run", scenario_path("closed_loop_step"), "--algorithm",
                        "jacobi", "--step-size", str(H_DIVERGES), "--out", str(out), "--fmu-dir", fmu_dir, "--quiet"],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode != 0
    assert "energy watchdog: the coupling created" in r.stderr and (" on bond " in r.stderr or
                                                                    "all bonds together" in r.stderr)
    assert "error: run stopped at t = " in r.stderr
    energy = json.loads((out / "energy.json").read_text())
    w = energy["watchdog"]
    assert energy["complete"] is False and w["status"] == "stopped" and w["trustworthy"] is False
    t_stop = w["stop"]["time"]
    assert 5.0 < t_stop < 50.0                                  # well before the stop time of 100 s
    assert f"by t = {t_stop:.10g} s" in r.stderr
    assert abs(w["stop"]["energy_created"]) > w["stop_factor"] * w["tolerance"] * w["stop"]["energy_scale"]
    assert energy["stopped_at"] >= t_stop and energy["stopped_at"] - t_stop <= 50 * H_DIVERGES + 1e-9  # 50 steps
    data = read_results(str(out / "results.csv"))                # results up to the stop are kept
    assert data["time"][-1] == pytest.approx(energy["stopped_at"] + H_DIVERGES) or \
        data["time"][-1] == pytest.approx(energy["stopped_at"])
    assert (out / "theta_b.png").exists()


def test_jacobi_diverging_with_policy_warn_completes_not_trustworthy(tmp_path, fmu_dir, closed, capsys):
    # 60 s: past the time where policy 'stop' ends this run
    res = run_system(closed, str(tmp_path / "warn"), fmu_dir=fmu_dir, algorithm="jacobi", progress=False,
                     step_size=H_DIVERGES, stop_time=60.0, watchdog=WatchdogSettings("warn"))
    err = capsys.readouterr().err
    assert err.count("warning: energy watchdog") == 1            # printed once
    energy = json.loads((tmp_path / "warn" / "energy.json").read_text())
    w = energy["watchdog"]
    assert energy["complete"] is True and res.steps == 1_500
    assert w["status"] == "warned" and w["trustworthy"] is False and w["stop"] is None
    assert w["first_violation"]["time"] < 20.0 and w["max_ratio"] > w["stop_factor"]   # diverging
    assert energy["bond_residual_sum"] > 2 * w["first_violation"]["energy_scale"]   # created > all it ever held


def test_gauss_seidel_10ms_passes_the_watchdog(tmp_path, fmu_dir, closed, capsys):
    res = run_system(closed, str(tmp_path / "gs"), fmu_dir=fmu_dir, algorithm="gauss-seidel", progress=False)
    w = res.energy["watchdog"]
    assert w["policy"] == "stop" and w["status"] == "ok" and w["trustworthy"] is True
    assert 0 < w["max_ratio"] < 1
    assert "watchdog" not in capsys.readouterr().err


def test_watchdog_settings_are_validated(tmp_path):
    text = ('[simulation]\nwatchdog = "sometimes"\nenergy_tolerance = 0\nenergy_floor = -1\nstep_control = "pi"\n'
            'min_step = 0.1\nmax_step = 0.01\n[units.a]\nfmu = "A.fmu"\n')
    with pytest.raises(ScenarioError) as exc:
        parse_scenario("s.toml", text)
    msg = str(exc.value)
    for part in ("simulation.watchdog (line 2): must be one of stop, warn, off; got 'sometimes'",
                 "simulation.energy_tolerance (line 3): must be a finite number > 0; got 0",
                 "simulation.energy_floor (line 4): must be a finite number >= 0; got -1",
                 "simulation.step_control (line 5): must be one of fixed, energy; got 'pi'",
                 "simulation.min_step (line 6): must be <= simulation.max_step; got 0.1 > 0.01"):
        assert part in msg, msg
    spec = parse_scenario("s.toml", '[simulation]\nwatchdog = "off"\nstep_control = "energy"\nstep_tolerance = 0.02\n'
                                    '[units.a]\nfmu = "A.fmu"\n')
    assert spec.watchdog.policy == "off" and spec.step_control.mode == "energy" and spec.step_control.tolerance == 0.02


def test_cli_rejects_energy_step_control_for_implicit(tmp_path, fmu_dir, scenario_path):
    r = subprocess.run([sys.executable, "-m", "orchestrator", "run", scenario_path("closed_loop_step"), "--step-control",
                        "energy", "--out", str(tmp_path / "x"), "--fmu-dir", fmu_dir, "--quiet"],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2
    assert "--step-control energy works with --algorithm jacobi or gauss-seidel; got 'implicit'" in r.stderr
    assert "Traceback" not in r.stderr


def test_energy_step_control_rejects_and_rolls_back(tmp_path, fmu_dir, closed):
    """First step far too large: it is rejected, the units are rolled back and the step retried smaller."""
    out = tmp_path / "rej"
    res = run_system(closed, str(out), fmu_dir=fmu_dir, algorithm="jacobi", stop_time=1.0, step_size=0.05,
                     progress=False, step_control=StepControlSettings("energy", max_step=0.05, first_step=0.05))
    sc = res.energy["step_control"]
    assert sc["rejected"] >= 1 and res.stats["rollbacks"] >= sc["rejected"]
    assert sc["history"] == "step_history.csv"                        # the history is a file, not lists
    hist, rejections = read_step_history(str(out / "step_history.csv"))
    assert len(hist["time"]) == sc["accepted"] and len(rejections["time"]) == sc["rejected"]
    t_rej, h_rej = rejections["time"][0], rejections["h"][0]
    t_acc = np.concatenate([[0.0], hist["time"][:-1]])               # start times of the accepted steps
    retry = int(np.flatnonzero(np.isclose(t_acc, t_rej))[0])
    assert hist["h"][retry] < h_rej                                   # retried from the same time, smaller
    # the rejected attempt left no trace: the energy books close on the accepted steps
    e = res.energy
    assert abs(e["total_residual"] - e["bond_residual_sum"] - e["constraint_work"]) <= 1e-12 * e["energy_scale"]
    data = read_results(str(out / "results.csv"))
    assert np.allclose(data["time"][1:], hist["time"])


def test_energy_step_control_cli_records_the_actual_grid(tmp_path, fmu_dir, scenario_path):
    """Short run from the command line: results on the accepted steps, resampled copy, step-size figure."""
    out = tmp_path / "ec"
    r = subprocess.run([sys.executable, "-m", "orchestrator", "run", scenario_path("closed_loop_step"), "--algorithm",
                        "jacobi", "--step-control", "energy", "--step-size", "0.05", "--max-step", "0.05",
                        "--stop-time", "2", "--output-interval", "0.1", "--out", str(out), "--fmu-dir", fmu_dir,
                        "--quiet"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "energy-controlled steps" in r.stdout
    energy = json.loads((out / "energy.json").read_text())
    sc = energy["step_control"]
    assert sc["accepted"] == energy["steps"] and sc["mode"] == "energy"
    hist, _ = read_step_history(str(out / "step_history.csv"))
    h, t = hist["h"], hist["time"]
    assert sc["smallest_step"] == h.min() and sc["largest_step"] == h.max()
    assert sc["min_step"] <= h.min() and h.max() <= sc["max_step"] and h.min() < h.max()
    assert t[-1] == pytest.approx(2.0, abs=1e-12) and np.allclose(np.cumsum(h), t)
    data = read_results(str(out / "results.csv"))
    assert np.allclose(data["time"][1:], t)                      # recorded at the accepted steps
    assert np.abs(data["beam.v_a"]).max() < 1e-12                 # the clamp holds on every accepted step
    res = read_results(str(out / "results_resampled.csv"))
    assert np.allclose(res["time"], np.arange(0, 2.0001, 0.1))
    assert (out / "step_size.png").stat().st_size > 1000


def test_energy_controlled_jacobi_is_accurate_over_the_whole_run(tmp_path, fmu_dir, closed, exact):
    """The full 100 s: max deviation of object.q_2 < 5e-4 rad, with fewer steps than libcosim's ECCO needs for
    4.2e-4 rad (48,311 steps, tol 1e-5; issue 9), and the watchdog content."""
    out = tmp_path / "ecj"
    res = run_system(closed, str(out), fmu_dir=fmu_dir, algorithm="jacobi", progress=False,
                     step_control=StepControlSettings("energy", tolerance=JACOBI_TOL))
    data = read_results(str(out / "results.csv"))
    dev = deviation(data, exact)
    assert data["time"][-1] == pytest.approx(100.0, abs=1e-9)
    assert dev.max() < 5e-4, (dev.max(), data["time"][dev.argmax()])
    assert res.steps < 48_311, res.steps
    assert res.energy["watchdog"]["status"] == "ok"


JACOBI_TOL = 5e-3


def test_libcosim_on_exported_ssp_agrees_with_monolithic_over_whole_run(tmp_path, fmu_dir, closed, exact):
    """libcosim's own fixed-step algorithm, at the step the SSP's default experiment carries, over 100 s."""
    from orchestrator.interop.libcosim import ssp_samples

    spec = to_clamped(closed)
    paths = resolve_fmus(spec, fmu_dir)
    h, warning = fixed_step_for(spec)
    step, _, tol = VERIFIED_FIXED_STEPS["closed_loop_step"]
    assert warning is None and h == step
    ssp = export_ssp(spec, paths, str(tmp_path / "cl.ssp"), step_size=h)
    # the step comes from the SSP's default experiment; sampled every 10 ms
    t, q, _ = ssp_samples(ssp, "object", "q_2", h, spec.stop_time, every=max(1, int(round(0.01 / h))),
                          step_from_ssp=True)
    dev = deviation({"time": t, "object.q_2": q}, exact)
    assert t[-1] == pytest.approx(spec.stop_time)
    assert dev.max() <= tol, dev.max()
    # and the unverified step warns
    assert fixed_step_for(spec, 0.01)[1] is not None and "not verified" in fixed_step_for(spec, 0.01)[1]


def test_compare_reports_max_deviation_over_time_and_when():
    t = np.linspace(0, 10, 101)
    ref = {"time": t, "x": np.sin(t), "y": t}
    run = {"time": t, "x": np.sin(t) + np.where(np.isclose(t, 3.0), 0.5, 0.0), "y": t + 0.01}
    rows = {r["column"]: r for r in compare_results(run, ref)}
    assert rows["x"]["max_abs"] == pytest.approx(0.5) and rows["x"]["time_of_max"] == pytest.approx(3.0)
    assert rows["x"]["final_abs"] == pytest.approx(0.0, abs=1e-15) and not rows["x"]["interpolated"]
    # a variable-step run against a finer reference: the reference is interpolated onto the run's times
    tv = np.array([0.0, 0.35, 1.2, 4.0, 7.5, 10.0])
    run = {"time": tv, "y": tv.copy()}
    rows = {r["column"]: r for r in compare_results(run, ref)}
    assert rows["y"]["interpolated"] and rows["y"]["max_abs"] < 1e-12 and rows["y"]["samples"] == 6


def test_cli_summary_says_not_trustworthy(tmp_path, fmu_dir, scenario_path):
    out = tmp_path / "w"
    r = subprocess.run([sys.executable, "-m", "orchestrator", "run", scenario_path("closed_loop_step"), "--algorithm",
                        "jacobi", "--step-size", str(H_DIVERGES), "--watchdog", "warn", "--stop-time", "12", "--out",
                        str(out), "--fmu-dir", fmu_dir, "--quiet"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stderr.count("warning: energy watchdog") == 1
    assert "NOT TRUSTWORTHY: the energy watchdog found the coupling creating" in r.stdout
    energy = json.loads((out / "energy.json").read_text())
    assert energy["complete"] is True and energy["watchdog"]["trustworthy"] is False
