"""The master against the monolithic reference: exactness of the implicit coupling, energy, convergence,
the paper's closed-loop claim, and libcosim on the exported SSP."""
import numpy as np
import pytest

from orchestrator.engine.master import run_system
from orchestrator.commands.reference import monolithic_for_scenario
from orchestrator.store.csv import read_results
from orchestrator.interop.ssp import export_ssp, to_clamped
from orchestrator.spec.scenario import load_scenario


def run(spec, tmp_path, fmu_dir, tag, **kw):
    out = tmp_path / tag
    res = run_system(spec, str(out), fmu_dir=fmu_dir, progress=False, **kw)
    return res, read_results(str(out / "results.csv"))


@pytest.fixture(scope="module")
def long_runs(tmp_path_factory, fmu_dir, scenario_path):
    """Closed loop and open loop over the design horizon T = 100 s, implicit coupling, h = 0.01."""
    tmp = tmp_path_factory.mktemp("long")
    cl = load_scenario(scenario_path("closed_loop_step"))
    ol = load_scenario(scenario_path("open_loop_step"))
    return {"closed": run(cl, tmp, fmu_dir, "closed", algorithm="implicit"),
            "open": run(ol, tmp, fmu_dir, "open", algorithm="implicit"), "spec": cl}


def test_implicit_equals_monolithic_midpoint_closed_loop(long_runs, fmu_dir):
    res, data = long_runs["closed"]
    spec = long_runs["spec"]
    from orchestrator.engine.units import resolve_fmus
    ref = monolithic_for_scenario(spec, "midpoint", paths=resolve_fmus(spec, fmu_dir))
    q, qr = data["object.q_2"], ref["object.q_2"]
    assert len(q) == len(qr) == 10_001
    assert np.abs(q - qr).max() <= 1e-9 * np.abs(qr).max()
    e = res.energy
    assert abs(e["total_residual"]) <= 1e-10 * e["energy_scale"]
    assert e["max_abs_total_residual"] <= 1e-10 * e["energy_scale"]
    assert max(abs(v) for v in e["bonds"].values()) <= 1e-12 * e["energy_scale"]
    assert e["max_constraint_violation"] <= 1e-12
    assert e["complete"] and e["steps"] == 10_000
    assert e["watchdog"]["status"] == "ok" and e["watchdog"]["trustworthy"] is True   # issue 9


def test_closed_loop_settles_while_open_loop_rings(long_runs):
    _, c = long_runs["closed"]
    _, o = long_runs["open"]
    tail = c["time"] >= 50.0
    ratio = np.var(c["object.q_2"][tail]) / np.var(o["object.q_2"][tail])
    assert ratio <= 0.1, ratio
    assert np.var(o["object.q_2"][tail]) > 1e-5   # the open loop really keeps ringing


def test_free_vibration_conserves_energy(tmp_path, fmu_dir, scenario_path):
    spec = load_scenario(scenario_path("free_vibration"))
    res, data = run(spec, tmp_path, fmu_dir, "free", algorithm="implicit")
    H = np.asarray(res.history["H"])
    assert H[0] > 1e-4
    assert np.abs(H - H[0]).max() <= 1e-12 * H[0]
    assert np.abs(data["object.q_2"]).max() > 0.05   # it does vibrate


def test_stiff_steel_strip_conserves_energy(tmp_path, scenario_path):
    """A physical strip: frequencies over 5.6 decades, h = 1 ms, no damping (FMUs built for it on the fly)."""
    spec = load_scenario(scenario_path("steel_strip_free_vibration"))
    res = run_system(spec, str(tmp_path / "steel"), fmu_dir=str(tmp_path / "fmus"), progress=False)
    H = np.asarray(res.history["H"])
    assert np.abs(H - H[0]).max() <= 1e-12 * H[0]
    assert res.energy["max_constraint_violation"] <= 1e-12


def _errors(spec, tmp_path, fmu_dir, algorithm, steps, T=2.0):
    from orchestrator.engine.units import resolve_fmus
    paths = resolve_fmus(spec, fmu_dir)
    errs, resid = [], []
    for h in steps:
        res, data = run(spec, tmp_path, fmu_dir, f"{algorithm}_{h}", algorithm=algorithm, step_size=h, stop_time=T)
        exact = monolithic_for_scenario(spec, "exact", stop_time=T, step_size=h, paths=paths)
        errs.append(np.abs(data["object.q_2"] - exact["object.q_2"]).max())
        resid.append(sum(res.energy["bonds_abs"].values()))
    return np.array(errs), np.array(resid)


def test_implicit_second_order_and_jacobi_first_order(tmp_path, fmu_dir, scenario_path):
    spec = load_scenario(scenario_path("closed_loop_step"))
    steps = (0.04, 0.02, 0.01)
    e_imp, r_imp = _errors(spec, tmp_path, fmu_dir, "implicit", steps)
    e_jac, r_jac = _errors(spec, tmp_path, fmu_dir, "jacobi", steps)
    ri = e_imp[:-1] / e_imp[1:]
    rj = e_jac[:-1] / e_jac[1:]
    assert np.all((ri > 3.5) & (ri < 4.5)), ri
    assert np.all((rj > 1.7) & (rj < 2.4)), rj
    assert np.all(r_imp < 1e-15)
    assert np.all(r_jac > 1e-8) and np.all(np.diff(r_jac) < 0)   # nonzero leak that shrinks with the step


def test_gauss_seidel_is_first_order_and_keeps_the_clamp(tmp_path, fmu_dir, scenario_path):
    spec = load_scenario(scenario_path("closed_loop_step"))
    e, _ = _errors(spec, tmp_path, fmu_dir, "gauss-seidel", (0.02, 0.01))
    assert 1.6 < e[0] / e[1] < 2.5
    res, data = run(spec, tmp_path, fmu_dir, "gs", algorithm="gauss-seidel", stop_time=1.0)
    assert np.abs(data["beam.v_a"]).max() < 1e-14 and np.abs(data["beam.w_a"]).max() < 1e-14
    e = res.energy
    # the monitor's books close: total residual = bond residuals + clamp work
    assert abs(e["total_residual"] - e["bond_residual_sum"] - e["constraint_work"]) <= 1e-12 * e["energy_scale"]


def test_libcosim_runs_exported_ssp_like_our_jacobi(tmp_path, fmu_dir, scenario_path):
    from orchestrator.interop.libcosim import ssp_samples
    from orchestrator.engine.units import resolve_fmus

    spec = to_clamped(load_scenario(scenario_path("closed_loop_step")))
    paths = resolve_fmus(spec, fmu_dir)
    ssp = export_ssp(spec, paths, str(tmp_path / "closed_loop.ssp"))
    h, T = 0.01, 5.0
    res, ours = run(spec, tmp_path, fmu_dir, "jacobi_clamped", algorithm="jacobi", stop_time=T)
    _, theirs, _ = ssp_samples(ssp, "object", "q_2", h, T)
    q = ours["object.q_2"][1:]
    assert np.abs(q - theirs).max() <= 1e-8 * np.abs(q).max()
