"""Margins checked independently: closed-loop eigenvalues with a Pade-approximated delay or a perturbed gain
on both sides of each computed margin; static rate feedback against its closed form; the baseline and the
positive-real synthesis claims of docs/design_report.md."""
import numpy as np
import pytest

from fmus.controller.baselines import (closed_loop_step, lqgbt_controller, quadratic_cost, static_feedback_realisation,
                                       static_rate_feedback, tune_static_gain)
from fmus.controller.design import design_reduced_controller
from fmus.controller.margins import LTI, ModalPlant, as_lti, closed_loop_matrix, loop_margins
from fmus.parameters import PlantParameters
from fmus.ph import PHSystem
from fmus.plant import assemble_plant


@pytest.fixture(scope="module")
def default_controller():
    return design_reduced_controller(assemble_plant(PlantParameters(N=10)), full_checks=False).controller


@pytest.fixture(scope="module")
def modal_plants():
    return {N: ModalPlant(assemble_plant(PlantParameters(N=N)).structured.dense()) for N in (10, 40)}


def pade_delay(tau, sections=40):
    """Cascade of first-order Pade sections (1 - s a)/(1 + s a), a = tau / (2 sections): e^{-s tau}."""
    a = tau / (2 * sections)
    A = np.zeros((sections, sections))
    B = np.zeros((sections, 1))
    C = np.zeros((1, sections))
    # section j: x_j' = (u_j - x_j)/a, y_j = 2 x_j - u_j; u_0 = u, u_{j+1} = y_j
    for j in range(sections):
        A[j, j] = -1.0 / a
        # u_j = sum over previous: u_j = (-1)^j u + sum_{i<j} 2 (-1)^(j-1-i) x_i
        for i in range(j):
            A[j, i] += 2.0 * (-1.0) ** (j - 1 - i) / a
        B[j, 0] = (-1.0) ** j / a
    for i in range(sections):
        C[0, i] = 2.0 * (-1.0) ** (sections - 1 - i)
    D = np.array([[(-1.0) ** sections]])
    return A, B, C, D


def delayed_loop_max_real(plant: LTI, ctrl: LTI, tau, sections=40):
    """Max Re of the loop with e^{-s tau} (Pade cascade) on every actuator: u = -delay(C_k z + D_k y)."""
    Ad, Bd, Cd, Dd = pade_delay(tau, sections)
    m = plant.B.shape[1]
    Ad3, Bd3, Cd3, Dd3 = (np.kron(np.eye(m), M) for M in (Ad, Bd, Cd, Dd))
    # controller output v = C_k z + D_k y; plant input u = -(Cd3 w + Dd3 v); w' = Ad3 w + Bd3 v
    n, nk, nd = plant.nstates, ctrl.nstates, Ad3.shape[0]
    A, B, C = plant.A, plant.B, plant.C
    Ak, Bk, Ck, Dk = ctrl.A, ctrl.B, ctrl.C, ctrl.D
    V = np.hstack([Dk @ C, Ck, np.zeros((m, nd))])            # v as a function of [x; z; w]
    U = -(np.hstack([np.zeros((m, n + nk)), Cd3]) + Dd3 @ V)
    top = np.hstack([A, np.zeros((n, nk + nd))]) + B @ U
    mid = np.hstack([Bk @ C, Ak, np.zeros((nk, nd))])
    bot = np.hstack([np.zeros((nd, n + nk)), Ad3]) + Bd3 @ V
    return float(np.linalg.eigvals(np.vstack([top, mid, bot])).real.max())


def gain_loop_max_real(plant: LTI, ctrl: LTI, gains):
    G = np.diag(gains)
    return float(np.linalg.eigvals(closed_loop_matrix(LTI(plant.A, plant.B @ G, plant.C, plant.D), ctrl)).real.max())


@pytest.mark.parametrize("N", [10, 40])
def test_delay_margin_by_closed_loop_eigenvalues(default_controller, modal_plants, N):
    mp = modal_plants[N]
    K = as_lti(default_controller)
    m = loop_margins(mp, default_controller)
    tau = m["delay_margin"]
    assert tau is not None and 0 < tau < 0.05
    assert delayed_loop_max_real(mp.lti, K, 0.95 * tau) < 0
    assert delayed_loop_max_real(mp.lti, K, 1.05 * tau) > 0


@pytest.mark.parametrize("N", [10, 40])
def test_per_channel_gain_margins_by_closed_loop_eigenvalues(default_controller, modal_plants, N):
    mp = modal_plants[N]
    K = as_lti(default_controller)
    m = loop_margins(mp, default_controller)
    checked = 0
    for ch, (lo, hi) in enumerate(m["gain_margins"]):
        for g, inside, outside in ((hi, 0.95, 1.05), (lo, 1.05, 0.95)):
            if g is None or g == 0.0 or g > 1e3:
                continue
            gi = np.ones(3)
            gi[ch] = inside * g
            assert gain_loop_max_real(mp.lti, K, gi) < 0, (ch, g)
            gi[ch] = outside * g
            assert gain_loop_max_real(mp.lti, K, gi) > 0, (ch, g)
            checked += 1
    assert checked >= 3
    lo, hi = m["simultaneous_gain_margin"]
    if hi is not None and hi < 1e3:
        assert gain_loop_max_real(mp.lti, K, 0.95 * hi * np.ones(3)) < 0
        assert gain_loop_max_real(mp.lti, K, 1.05 * hi * np.ones(3)) > 0


def test_static_rate_feedback_delay_margin_closed_form_single_mode():
    """Mass m on a spring k_s with rate feedback k: L = k s / (m s^2 + k_s); |L| = 1 at
    w2 = (k + sqrt(k^2 + 4 m k_s)) / (2 m) with phase -90 deg, so tau* = pi / (2 w2)."""
    ks, mass, k = 4.0, 2.0, 3.0
    mode = PHSystem(np.array([[0.0, 1.0], [-1.0, 0.0]]), np.zeros((2, 2)), np.diag([ks, 1.0 / mass]),
                    np.array([[0.0], [1.0]]))
    m = loop_margins(mode, static_rate_feedback(k, 1))
    w2 = (k + np.sqrt(k ** 2 + 4 * mass * ks)) / (2 * mass)
    assert m["delay_margin"] == pytest.approx(np.pi / (2 * w2), rel=1e-9)
    assert m["delay_margin_frequency"] == pytest.approx(w2, rel=1e-9)
    assert m["gain_margins"] == [[0.0, None]]             # rate feedback: any gain >= 0 keeps the loop pH
    assert m["passivity_index"]["nu"] == pytest.approx(k) and m["passivity_index"]["strict"]


def test_static_feedback_baseline_at_N10_exact_step():
    """The figures of the issue: k = 150 gives tail <= 1.2e-4 and 5 % settling <= 3 s (exact ZOH response)."""
    p = assemble_plant(PlantParameters(N=10))
    row = p.output_rows("restricted", ("theta_b",))[0]
    st = closed_loop_step(p.restricted, static_rate_feedback(150.0), row)
    assert st["tail_ratio"] <= 1.2e-4
    assert st["closed_response"]["settling_5"] <= 3.0
    assert abs(st["closed_response"]["peak"]) == pytest.approx(0.0814, abs=5e-4)
    # the pH lag that realises it as a unit reproduces the figures
    lag = closed_loop_step(p.restricted, static_feedback_realisation(150.0), row)
    assert lag["closed_response"]["settling_5"] == st["closed_response"]["settling_5"]
    assert lag["tail_ratio"] == pytest.approx(st["tail_ratio"], rel=1e-3)
    # tuning on the cost finds an interior minimum lower than both neighbours
    k, j = tune_static_gain(p.restricted, row, 100.0, 0.1)
    for f in (0.8, 1.25):
        assert quadratic_cost(p.restricted, static_rate_feedback(f * k), row, 100.0, 0.1) > j


def test_lqgbt_baseline_is_a_stable_non_pH_controller():
    p = assemble_plant(PlantParameters(N=10))
    row = p.output_rows("restricted", ("theta_b",))[0]
    c = lqgbt_controller(p.restricted, 4, row, 100.0, 0.1)["controller"]
    assert c.nstates == 4
    assert np.linalg.eigvals(closed_loop_matrix(as_lti(p.restricted), c)).real.max() < 0
    m = loop_margins(p.restricted, c)
    assert m["passivity_index"]["nu"] < 0 and m["passivity_index"]["kind"] == "shortage"     # not passive


@pytest.mark.parametrize("N", [10, 20, 50, 100])
def test_pr_lqg_passive_by_construction_and_stabilising(N):
    d = design_reduced_controller(assemble_plant(PlantParameters(N=N)), synthesis="pr-lqg", passivity="check",
                                  full_checks=False)
    c = d.controller
    assert not d.passivity_enforced and d.certificate["passive"] and not d.failed_checks
    # KYP directly with storage Qc: A_k^T Qc + Qc A_k <= 0 and Qc Bc = output map^T
    Ak = (c.J - c.R) @ c.Q
    M = -(Ak.T @ c.Q + c.Q @ Ak)
    assert np.linalg.eigvalsh(0.5 * (M + M.T))[0] >= -1e-10 * np.abs(M).max()
    np.testing.assert_allclose(c.B.T @ c.Q, d.reduced.K, rtol=1e-9, atol=1e-12 * np.abs(d.reduced.K).max())
    assert d.closed_loop_max_real_part < 0


def test_design_cli_reports_margins_and_builds_static_and_pr_lqg_controllers(tmp_path, capsys):
    import json

    from fmus.controller.model import load_controller
    from orchestrator.cli import main

    assert main(["design", "--json", "--synthesis", "pr-lqg", "--passivity", "check"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["synthesis"] == "pr-lqg" and rep["controller"]["passivity_enforced"] is False
    mg = rep["margins"]
    assert mg["design"]["N"] == 10 and mg["refined"]["N"] == 40
    for key in ("delay_margin", "gain_margins", "simultaneous_gain_margin", "disk_margin", "decay_rate",
                "passivity_index"):
        assert key in mg["design"] and key in mg["refined"]
    out = tmp_path / "static"
    assert main(["design", "--synthesis", "static", "--static-gain", "150", "--baselines", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.splitlines()[0].startswith("BASELINE WINS") or "static collocated rate feedback" in text.splitlines()[0]
    assert (out / "baselines.png").stat().st_size > 10_000
    ctrl, params, d = load_controller(out / "controller.json")
    assert d["design"]["synthesis"] == "static" and ctrl.nstates == 3
    with pytest.raises(SystemExit):                 # argparse: one line naming the option and its range
        main(["design", "--synthesis", "static", "--static-gain", "-1"])
    assert "--static-gain" in capsys.readouterr().err
