"""Actuator gains g_1..g_3 of Beam and BeamClamped (issue 21), both backends.

The torque applied to the beam is g_i tau_i while the port power stays tau_i y_i; the unit books the
difference in E_ext, so H - H(0) = E_in + E_ext - E_diss closes with g != 1, and the native unit (which takes
the gains at run time, before initialisation) equals the pythonfmu one.
"""
import numpy as np
import pytest

from orchestrator.engine.fmu import FmuCallError

from .helpers import open_unit, run_random

GAINS = {"g_1": 0.5, "g_2": 2.0, "g_3": 1.3}


def _run(fmu_dir, name, gains, tag, steps=3000):
    u = open_unit(fmu_dir, name, parameters=gains, instance=f"{name.lower()}_{tag}")
    try:
        outs = u.names("output")
        rec, _, _ = run_random(u, steps, np.random.default_rng(3), step_sizes=(0.01, 0.005, 0.02), record=outs)
    finally:
        u.close()
    return rec


@pytest.fixture(scope="module")
def runs(native_dir, reference_dir):
    out = {}
    for name in ("Beam", "BeamClamped"):
        for backend, folder in (("pythonfmu", reference_dir), ("native", native_dir)):
            out[name, backend, "g"] = _run(folder, name, GAINS, f"{backend}_g")
            out[name, backend, "1"] = _run(folder, name, None, f"{backend}_1")
    return out


@pytest.mark.parametrize("name", ["Beam", "BeamClamped"])
@pytest.mark.parametrize("backend", ["pythonfmu", "native"])
def test_gain_balance_closes(runs, name, backend):
    r = runs[name, backend, "g"]
    H, E_in, E_ext, E_diss = r["H"], r["E_in"], r["E_ext"], r["E_diss"]
    scale = max(np.abs(H).max(), np.abs(E_in).max(), np.abs(E_ext).max())
    assert np.abs((H - H[0]) - (E_in + E_ext - E_diss)).max() <= 1e-12 * scale
    assert np.abs(E_ext).max() > 1e-3 * scale              # the gain error really supplies energy
    assert np.abs((H - H[0]) - (E_in - E_diss)).max() > 1e-3 * scale   # without E_ext the books do not close
    nominal = runs[name, backend, "1"]
    assert np.all(nominal["E_ext"] == 0.0)                 # g = 1: the passive unit, nothing booked
    assert np.abs(nominal["y_1"] - r["y_1"]).max() > 1e-3 * np.abs(nominal["y_1"]).max()


@pytest.mark.parametrize("name", ["Beam", "BeamClamped"])
def test_gain_native_equals_pythonfmu(runs, name):
    ref, nat = runs[name, "pythonfmu", "g"], runs[name, "native", "g"]
    assert sorted(ref) == sorted(nat)
    for var in ref:
        scale = max(1.0, float(np.abs(ref[var]).max()))
        err = float(np.abs(ref[var] - nat[var]).max()) / scale
        assert err <= 1e-12, f"{name}.{var}: relative difference {err:.2e}"


def test_native_gain_is_a_parameter_before_initialisation(native_dir):
    u = open_unit(native_dir, "Beam", parameters={"g_2": 1.7}, instance="beam_gain_get")
    try:
        assert u.get_real([u.ref("g_2")]) == [1.7]
        with pytest.raises(FmuCallError, match="g_1 can only be set before"):
            u.set_real([u.ref("g_1")], [2.0])
    finally:
        u.close()
