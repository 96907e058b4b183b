"""Delayed and wave bonds (issue 21) on a single mass-spring pair with a known characteristic equation.

Two Object units (mass m, spring k, damper r in translation) joined by one bond
a.F = s b.v(t - T), b.F = -s a.v(t - T): with P(l) = m l^2 + r l + k the pair obeys
P(l)^2 = -l^2 exp(-2 l T), i.e. P(l) = +-i l exp(-l T). Undelayed, every root has
Re l = -r/(2m)-ish < 0; a delay of 0.5 s moves one pair to Re l = +0.32.
"""
import os

import numpy as np
import pytest

from orchestrator.store.csv import read_csv
from orchestrator.engine.master import RunFailed, run_system
from orchestrator.spec.toml import ScenarioError
from orchestrator.spec.scenario import parse_scenario

M, K, R = 1.0, 1.0, 0.05


def pair_scenario(fmu_dir, delay=0.0, kind="direct", impedance=None, algorithm="implicit", step=0.01, stop=10.0,
                  watchdog="off", r=R):
    imp = f"impedance = {impedance}" if impedance is not None else ""
    obj = os.path.join(fmu_dir, "Object.fmu")
    text = f'''
name = "pair"
[simulation]
stop_time = {stop}
step_size = {step}
algorithm = "{algorithm}"
watchdog = "{watchdog}"
record = ["a.q_1", "b.q_1"]
[units.a]
fmu = "{obj}"
parameters = {{ q_1_0 = 0.1, r1 = {r}, m_o = {M}, k1 = {K} }}
[units.b]
fmu = "{obj}"
parameters = {{ r1 = {r}, m_o = {M}, k1 = {K} }}
[[bonds]]
name = "link"
a = ["a.F", "a.v"]
b = ["b.F", "b.v"]
delay = {delay}
kind = "{kind}"
{imp}
[[sources]]
input = "a.T"
conjugate = "a.w"
kind = "constant"
value = 0.0
[[sources]]
input = "b.T"
conjugate = "b.w"
kind = "constant"
value = 0.0
'''
    return parse_scenario(os.path.join(fmu_dir, "pair.toml"), text)


def delay_roots(T, m=M, r=R, k=K):
    """Roots of P(l) = +-i l exp(-l T) continued by Newton from the undelayed ones (the rightmost ones for
    the retarded equation here)."""
    out = []
    for sg in (1.0, -1.0):
        for lam in np.roots([m, r - sg * 1j, k]):
            for _ in range(100):
                f = m * lam * lam + r * lam + k - sg * 1j * lam * np.exp(-lam * T)
                df = 2 * m * lam + r - sg * 1j * (1 - lam * T) * np.exp(-lam * T)
                lam = lam - f / df
            out.append(lam)
    return np.array(out)


def growth_rate(out, t_from):
    """Slope of log |q_a| through its local maxima after t_from (a single dominant mode there)."""
    d = read_csv(os.path.join(out, "results.csv"))
    t, q = np.asarray(d["time"]), np.abs(np.asarray(d["a.q_1"]))
    sel = t > t_from
    t, q = t[sel], q[sel]
    i = np.flatnonzero((q[1:-1] >= q[:-2]) & (q[1:-1] >= q[2:])) + 1
    return float(np.polyfit(t[i], np.log(q[i]), 1)[0])


def test_delayed_direct_bond_grows_at_the_root_of_the_delay_equation(fmu_dir, tmp_path):
    sigma = float(delay_roots(0.5).real.max())
    assert sigma > 0.3                                   # the undelayed pair is stable, this one is not
    assert delay_roots(0.0).real.max() < 0
    got = {}
    for alg, h in (("implicit", 0.02), ("jacobi", 0.02), ("jacobi", 0.01)):
        out = str(tmp_path / f"{alg}{h}")
        res = run_system(pair_scenario(fmu_dir, delay=0.5, algorithm=alg, step=h, stop=30.0), out, progress=False)
        got[alg, h] = growth_rate(out, 12.0)
        ch = res.energy["channels"]["link"]
        assert ch["kind"] == "direct" and ch["delay_steps"] == round(0.5 / h)
        # the delayed channel created energy: the books say so (bond residual = the whole imbalance)
        assert res.energy["bond_residual_sum"] > 1e3 * res.energy["units"]["a"]["H0"]
        assert abs(res.energy["total_residual"] - res.energy["bond_residual_sum"]) <= 1e-9 * res.energy["energy_scale"]
    # implicit: the midpoint discretisation of the delayed pair, second order: the root to 1 %
    assert got["implicit", 0.02] == pytest.approx(sigma, rel=1e-2)
    # jacobi adds its own half-step lag: first order, the error halves with the step
    e1, e2 = got["jacobi", 0.02] - sigma, got["jacobi", 0.01] - sigma
    assert e1 > 0 and 0.35 < e2 / e1 < 0.65


@pytest.mark.parametrize("steps", [1, 5, 50])
def test_wave_bond_closes_the_balance_and_is_stable_where_direct_is_not(fmu_dir, tmp_path, steps):
    h = 0.01
    T = steps * h
    wave = run_system(pair_scenario(fmu_dir, delay=T, kind="wave", impedance=1.0, step=h, stop=10.0),
                      str(tmp_path / "wave"), progress=False).energy
    scale = wave["energy_scale"]
    assert abs(wave["total_residual"]) <= 1e-12 * scale
    assert wave["max_abs_total_residual"] <= 1e-12 * scale
    ch = wave["channels"]["link"]
    assert abs(ch["energy_created"]) <= 1e-12 * scale
    assert ch["stored_energy"] == pytest.approx(wave["line_energy"], abs=1e-15)
    assert wave["line_energy"] > 0 and ch["delay_steps"] == steps
    # the energy balance with the line: units + line + dissipated = initial
    H = sum(u["H"] for u in wave["units"].values())
    Ed = sum(u["E_diss"] for u in wave["units"].values())
    assert H + wave["line_energy"] + Ed == pytest.approx(wave["units"]["a"]["H0"], rel=1e-12)
    assert Ed > 0 and H < wave["units"]["a"]["H0"]     # passive line, damped units: no growth
    if steps == 50:   # the same delay on the direct bond: unstable (delay equation), the energy grows
        direct = run_system(pair_scenario(fmu_dir, delay=T, step=h, stop=10.0), str(tmp_path / "direct"),
                            progress=False).energy
        assert delay_roots(T).real.max() > 0
        assert sum(u["H"] for u in direct["units"].values()) > 10 * wave["units"]["a"]["H0"]


def test_wave_bond_jacobi_and_zero_delay(fmu_dir, tmp_path):
    """jacobi: each end uses y(t_k) for the step average; the energy that costs is the bond's residual (small,
    first order in h). delay 0: the wave bond is the direct bond, for every impedance."""
    e = run_system(pair_scenario(fmu_dir, delay=0.05, kind="wave", impedance=0.5, algorithm="jacobi", step=0.01),
                   str(tmp_path / "j"), progress=False).energy
    assert abs(e["total_residual"] - e["bond_residual_sum"]) <= 1e-12 * e["energy_scale"]
    assert 0 < abs(e["bond_residual_sum"]) < 0.05 * e["energy_scale"]
    a = run_system(pair_scenario(fmu_dir, kind="wave", impedance=3.0), str(tmp_path / "w0"), progress=False)
    b = run_system(pair_scenario(fmu_dir), str(tmp_path / "d0"), progress=False)
    qa = read_csv(os.path.join(a.out, "results.csv"))["a.q_1"]
    qb = read_csv(os.path.join(b.out, "results.csv"))["a.q_1"]
    assert np.array_equal(np.asarray(qa), np.asarray(qb))


def test_delayed_direct_bond_watchdog_stops_it(fmu_dir, tmp_path):
    with pytest.raises(RunFailed, match="energy watchdog.*bond link"):
        run_system(pair_scenario(fmu_dir, delay=0.5, algorithm="jacobi", stop=30.0, watchdog="stop"),
                   str(tmp_path / "wd"), progress=False)


def test_channel_problems_against_the_run(fmu_dir, tmp_path):
    from orchestrator.spec.settings import StepControlSettings

    spec = pair_scenario(fmu_dir, delay=0.05, kind="wave", impedance=1.0, algorithm="jacobi")
    with pytest.raises(ScenarioError, match=r"bonds\[1\] \(link\)\.delay must be a multiple of the step size 0\.03 s"):
        run_system(spec, str(tmp_path / "a"), step_size=0.03, progress=False)
    with pytest.raises(ScenarioError, match="needs fixed steps"):
        run_system(spec, str(tmp_path / "b"), step_control=StepControlSettings("energy"), progress=False)
    assert not os.path.exists(tmp_path / "a") and not os.path.exists(tmp_path / "b")


def test_zero_delay_wave_bond_with_energy_step_control(fmu_dir, tmp_path):
    """delay 0: the wave bond is the direct bond, so it works with --step-control energy (the same steps; a short
    run: on this pair the controller takes about 1.6e4 steps per second, its bond power crossing zero)."""
    from orchestrator.spec.settings import StepControlSettings

    runs = {}
    for kind, imp in (("wave", 2.0), ("direct", None)):
        res = run_system(pair_scenario(fmu_dir, kind=kind, impedance=imp, algorithm="jacobi", stop=0.02),
                         str(tmp_path / kind), step_control=StepControlSettings("energy", tolerance=1e-2),
                         progress=False)
        runs[kind] = res.energy
    assert runs["wave"]["step_control"]["accepted"] == runs["direct"]["step_control"]["accepted"] > 0
    assert runs["wave"]["bond_residual_sum"] == runs["direct"]["bond_residual_sum"]
