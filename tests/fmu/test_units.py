"""The FMUs: model descriptions, energy balance from their outputs, equality with the shared stepper,
state handling, and agreement between two importers (fmpy and libcosim)."""
import subprocess
import sys
import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest
from fmpy import simulate_fmu
from fmpy.validation import validate_fmu

from fmus.beam.model import beam_model
from fmus.controller.model import controller_from_dict
from fmus.object.model import object_model
from fmus.ph import MidpointStepper
from fmus.parameters import PlantParameters

from orchestrator.interop.libcosim import LibcosimUnit

from .helpers import open_unit, run_random

NAMES = ["Beam", "BeamClamped", "Object", "Controller"]


@pytest.mark.parametrize("name", NAMES)
def test_fmpy_validate_reports_no_problem(fmu_dir, name):
    assert validate_fmu(f"{fmu_dir}/{name}.fmu") == []


@pytest.mark.parametrize("name", NAMES)
def test_fmutool_check_reports_no_problem(fmu_dir, name):
    # the console script's own entry point, run with this interpreter (no reliance on PATH)
    code = ("import sys; from fmu_manipulation_toolbox.cli.fmutool import fmutool; "
            f"sys.argv = ['fmutool', '-input', {f'{fmu_dir}/{name}.fmu'!r}, '-check']; fmutool()")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    text = r.stdout + r.stderr
    assert r.returncode == 0, text
    assert "compliant with FMI-2.0" in text and "No semantic error" in text, text


@pytest.mark.parametrize("name", NAMES)
def test_model_description_structure(fmu_dir, name):
    with zipfile.ZipFile(f"{fmu_dir}/{name}.fmu") as z:
        root = ET.fromstring(z.read("modelDescription.xml"))
    cs = root.find("CoSimulation")
    assert cs.get("canGetAndSetFMUstate") == "true" and cs.get("canSerializeFMUstate") == "true"
    svs = root.find("ModelVariables").findall("ScalarVariable")
    outputs = [i + 1 for i, sv in enumerate(svs) if sv.get("causality") == "output"]
    ms = root.find("ModelStructure")
    deps = {int(u.get("index")): u.get("dependencies") for u in ms.find("Outputs")}
    assert sorted(deps) == outputs and all(d == "" for d in deps.values())  # no direct feedthrough
    assert sorted(int(u.get("index")) for u in ms.find("InitialUnknowns")) == outputs
    units = {u.get("name") for u in root.find("UnitDefinitions")}
    for sv in svs:
        assert sv.get("description"), sv.get("name")
        real = sv.find("Real")
        if real is not None:
            assert real.get("unit") in units, sv.get("name")
        if sv.get("causality") == "input":
            assert "power into the unit is positive" in sv.get("description")


def test_beam_ports_match_the_issue(fmu_dir):
    u = open_unit(fmu_dir, "Beam")
    try:
        assert u.names("input") == ["v_b", "w_b", "F_a", "T_a", "tau_1", "tau_2", "tau_3"]
        assert u.names("output") == ["F_b", "T_b", "v_a", "w_a", "y_1", "y_2", "y_3", "H", "E_in", "E_diss",
                                     "E_ext"]
        assert {"g_1", "g_2", "g_3"} <= set(u.names("parameter"))
        assert {"L", "rho", "I_rho", "EI", "K", "N"} <= set(u.names("parameter"))
        assert u.get_string("plant_fingerprint") == PlantParameters().fingerprint()
    finally:
        u.close()
    o = open_unit(fmu_dir, "Object")
    try:
        assert o.names("input") == ["F", "T"]
        assert o.names("output") == ["v", "w", "q_1", "q_2", "H", "E_in", "E_diss"]
        assert set(o.names("parameter")) >= {"m_o", "m_I", "k1", "k2", "r1", "r2"}
    finally:
        o.close()
    c = open_unit(fmu_dir, "Controller")
    try:
        assert c.names("input") == ["y_1", "y_2", "y_3"]
        assert c.names("output") == ["u_1", "u_2", "u_3", "H", "E_in", "E_diss"]
    finally:
        c.close()


@pytest.mark.parametrize("name, params", [
    ("Beam", {"w_tip_0": 0.02, "phi_tip_0": -0.01}),
    ("BeamClamped", {"w_tip_0": 0.02}),
    ("Object", {"q_1_0": 0.1, "p_2_0": -0.2}),
    ("Controller", None),
])
def test_port_energy_balance_from_fmu_outputs(fmu_dir, name, params):
    """H - H(0) = E_in - E_diss to 1e-10 relative, random held inputs, 10^4 steps, varying step sizes."""
    u = open_unit(fmu_dir, name, params)
    try:
        rng = np.random.default_rng(11)
        rec, _, _ = run_random(u, 10_000, rng, step_sizes=(0.005, 0.01, 0.02), record=("H", "E_in", "E_diss"))
    finally:
        u.close()
    H, E_in, E_diss = rec["H"], rec["E_in"], rec["E_diss"]
    scale = max(H.max(), np.abs(E_in).max(), E_diss.max())
    assert np.abs((H - H[0]) - (E_in - E_diss)).max() <= 1e-10 * scale
    assert np.all(np.diff(E_diss) >= 0)


def _model_run(system, x0, U, Hs, out_fn):
    st = MidpointStepper(system)
    x = x0
    outs = [out_fn(st, x)]
    for u, h in zip(U, Hs):
        x = st.step(x, u, h).x
        outs.append(out_fn(st, x))
    return np.array(outs)


def test_beam_fmu_equals_shared_stepper(fmu_dir):
    u = open_unit(fmu_dir, "Beam")
    rng = np.random.default_rng(5)
    try:
        rec, U, Hs = run_random(u, 300, rng, step_sizes=(0.01, 0.02), record=("F_b", "T_b", "v_a", "w_a", "y_1", "y_2", "y_3"))
    finally:
        u.close()
    s = beam_model(PlantParameters()).system
    ref = _model_run(s, np.zeros(s.nstates), U, Hs, lambda st, x: st.output(x) * np.array([1, 1, -1, -1, 1, 1, 1]))
    got = np.column_stack([rec[n] for n in ("F_b", "T_b", "v_a", "w_a", "y_1", "y_2", "y_3")])
    np.testing.assert_array_equal(got, ref)


def test_object_and_controller_fmus_equal_shared_stepper(fmu_dir, tmp_path):
    o = open_unit(fmu_dir, "Object")
    rng = np.random.default_rng(6)
    try:
        rec, U, Hs = run_random(o, 200, rng, step_sizes=(0.01, 0.03), record=("v", "w", "q_1", "q_2"))
    finally:
        o.close()
    s = object_model(PlantParameters())
    ref = _model_run(s, np.zeros(4), U, Hs, lambda st, x: np.concatenate([st.output(x), x[:2]]))
    np.testing.assert_array_equal(np.column_stack([rec[n] for n in ("v", "w", "q_1", "q_2")]), ref)
    import json, zipfile as zf
    with zf.ZipFile(f"{fmu_dir}/Controller.fmu") as z:
        info = json.loads(z.read("resources/build_info.json"))
    cs, _ = controller_from_dict(info["controller"])
    c = open_unit(fmu_dir, "Controller")
    try:
        rec, U, Hs = run_random(c, 200, rng, step_sizes=(0.01,), record=("u_1", "u_2", "u_3"))
    finally:
        c.close()
    ref = _model_run(cs, np.zeros(cs.nstates), U, Hs, lambda st, x: st.output(x))
    np.testing.assert_array_equal(np.column_stack([rec[n] for n in ("u_1", "u_2", "u_3")]), ref)


@pytest.mark.parametrize("name", ["Beam", "Object", "Controller", "BeamClamped"])
def test_rollback_and_serialisation_reproduce_bit_for_bit(fmu_dir, name):
    u = open_unit(fmu_dir, name)
    try:
        ins = [u.ref(n) for n in u.names("input")]
        outs = [u.ref(n) for n in u.names("output")]
        rng = np.random.default_rng(3)
        U = rng.standard_normal((20, len(ins)))
        for k in range(5):
            u.set_real(ins, list(U[k]))
            u.do_step(k * 0.01, 0.01)
        state = u.get_state()
        blob = u.serialize_state(state)

        def go():
            res = []
            for k in range(5, 20):
                u.set_real(ins, list(U[k]))
                u.do_step(k * 0.01, 0.01)
                res.append(u.get_real(outs))
            return np.array(res)

        first = go()
        u.set_state(state, 0.05)
        second = go()
        restored = u.deserialize_state(blob)
        u.set_state(restored, 0.05)
        third = go()
        u.free_state(state)
    finally:
        u.close()
    np.testing.assert_array_equal(first, second)
    np.testing.assert_array_equal(first, third)


def test_serialised_state_restores_into_fresh_instance(fmu_dir):
    a = open_unit(fmu_dir, "Beam", instance="a")
    b = open_unit(fmu_dir, "Beam", instance="b")
    try:
        tau = a.ref("tau_2")
        a.set_real([tau], [1.0])
        for k in range(10):
            a.do_step(k * 0.01, 0.01)
        blob = a.serialize_state(a.get_state())
        b.set_state(b.deserialize_state(blob), 0.1)
        outs = [a.ref(n) for n in a.names("output")]
        b.set_real([tau], [1.0])
        a.do_step(0.1, 0.01)
        b.do_step(0.1, 0.01)
        assert a.get_real(outs) == b.get_real(outs)
    finally:
        a.close()
        b.close()


def _libcosim_run(path, inputs, steps, h, record):
    unit = LibcosimUnit(path, h)
    unit.set(list(inputs), list(inputs.values()))
    unit.step(steps)
    return unit.get(record)


@pytest.mark.parametrize("name, inputs, record", [
    ("Beam", {"tau_1": 1.0, "tau_2": -0.5, "v_b": 0.1, "F_a": 0.2}, ["F_b", "T_b", "v_a", "w_a", "y_1", "H", "E_in"]),
    ("BeamClamped", {"tau_3": 1.0, "w_b": 0.05}, ["F_b", "T_b", "y_3", "F_a", "T_a", "H", "E_in"]),
    ("Object", {"F": 1.0, "T": -1.0}, ["v", "w", "q_1", "q_2", "H", "E_diss"]),
    ("Controller", {"y_1": 1.0, "y_3": 0.5}, ["u_1", "u_2", "u_3", "H", "E_in"]),
])
def test_fmpy_and_libcosim_agree(fmu_dir, name, inputs, record):
    path = f"{fmu_dir}/{name}.fmu"
    h, T = 0.01, 1.0
    ref = simulate_fmu(path, stop_time=T, step_size=h, output_interval=h, output=record,
                       start_values=dict(inputs))
    got = _libcosim_run(path, inputs, int(round(T / h)), h, record)
    exp = [ref[n][-1] for n in record]
    np.testing.assert_allclose(got, exp, rtol=1e-12, atol=1e-15)
