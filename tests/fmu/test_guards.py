"""FMU guards (issue 8): overflow, set after initialisation, wrong call sequence, foreign states, and
instantiate/free cycles that do not re-create the unit's classes.

Each case runs in a subprocess (probe_guards.py), so that a crash could not take the test runner down.
pythonfmu 0.7 cannot return an error status from fmi2Set*, fmi2SetFMUstate or the mode transitions:
such a refused call returns fmi2OK, has no effect, logs an error, and the next doStep returns Discard.
"""
import json
import os
import subprocess
import sys

import pytest

from fmus.parameters import PlantParameters
from fmus.packaging.build import build_fmus

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))


def probe(*args):
    r = subprocess.run([sys.executable, os.path.join(HERE, "probe_guards.py"), *args],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def refused_step(res, *fragments):
    assert not res["ok"] and res["call"] == "fmi2DoStep" and res["status"] == "discard", res
    for f in fragments:
        assert f in res["message"], res["message"]


@pytest.mark.parametrize("name, var, unit", [("Beam", "tau_1", "N.m/m"), ("BeamClamped", "tau_2", "N.m/m"),
                                             ("Object", "F", "N"), ("Controller", "y_1", "m.rad/s")])
def test_overflow_is_refused_and_rolled_back(overflow, name, var, unit):
    r = overflow[name]
    refused_step(r["huge"], "[discard]", "non-finite", f"caused by the input {var} = 1e+200 {unit}",
                 "state rolled back")
    assert r["unchanged"]                    # outputs as before the refused step
    assert r["after"]["ok"] and r["same_as_never_refused"]   # bit for bit as if it never happened


@pytest.fixture(scope="module")
def overflow(fmu_dir):
    return probe(fmu_dir, "overflow")


@pytest.fixture(scope="module")
def set_after_init(fmu_dir):
    return probe(fmu_dir, "set-after-init")


@pytest.mark.parametrize("key, fragment", [
    ("output", "fmi2SetReal refused: H is an output"),
    ("parameter", "fmi2SetReal refused: EI is a fixed parameter and the unit is already initialised"),
    ("integer_parameter", "fmi2SetInteger refused: N is a fixed parameter"),
    ("constant", "fmi2SetString refused: plant_fingerprint is a constant"),
    ("unknown_reference", "fmi2SetReal refused: there is no variable with value reference 9999"),
    ("mixed", "fmi2SetReal refused: F_b is an output"),
])
def test_set_after_init_is_refused_with_no_effect(set_after_init, key, fragment):
    r = set_after_init[key]
    assert r["set"]["ok"]                    # pythonfmu returns fmi2OK from any setter that does not raise
    assert len(r["log"]) == 1 and r["log"][0].startswith("[error]") and fragment in r["log"][0], r["log"]
    assert "had no effect and the next fmi2DoStep returns fmi2Discard" in r["log"][0]
    assert r["EI"] == 2.0 and r["N"] == 10 and r["tau_1"] == 1.0   # nothing echoed back, no partial set
    refused_step(r["next_step"], "[discard]", "step refused because an earlier call was refused", fragment)
    assert r["step_after"]["ok"] and r["dynamics_unchanged"]


def test_set_before_init_and_bad_get(set_after_init):
    assert set_after_init["EI_before_init"] == 2.0
    assert set_after_init["H_unchanged_by_set"]
    bad = set_after_init["bad_get"]
    assert bad["value"] != bad["value"]      # NaN, not a fatal error
    assert "fmi2GetReal refused: there is no variable with value reference 9999" in bad["log"][0]


def test_wrong_call_sequence_is_refused(fmu_dir):
    r = probe(fmu_dir, "wrong-state")
    refused_step(r["step_after_instantiate"],
                 "fmi2DoStep called before fmi2ExitInitializationMode (state: instantiated)")
    refused_step(r["step_in_initialization_mode"], "before fmi2ExitInitializationMode (state: initialization mode)")
    assert r["step_in_step_mode"]["ok"]
    assert "fmi2EnterInitializationMode called in step mode" in r["enter_twice_log"][0]
    refused_step(r["step_after_enter_twice"], "earlier call was refused: fmi2EnterInitializationMode")
    assert r["step_recovers"]["ok"]
    refused_step(r["step_after_terminate"], "fmi2DoStep called after fmi2Terminate")
    assert "F cannot be set after fmi2Terminate" in r["set_after_terminate_log"][0]
    refused_step(r["still_refused"], "after fmi2Terminate")


def test_foreign_states_are_refused(fmu_dir, tmp_path):
    other = str(tmp_path / "other")
    build_fmus(PlantParameters(EI=2.0), 4, other, names=["Beam"])
    r = probe(fmu_dir, "foreign-state", other)
    for key, fragment in (("other_kind",
                           "the state belongs to a TimoshenkoBeam unit, this unit is a TimoshenkoObject"),
                          ("other_plant", "the state was taken from a unit built for plant fingerprint "
                                          + PlantParameters(EI=2.0).fingerprint()),
                          ("other_parameters", "the state was taken with other parameter values than this "
                                               "initialised unit's: w_tip_0 = 0.0 (here 0.01)"),
                          ("garbage", "the serialised state is not one of this suite's states")):
        c = r[key]
        assert c["set"]["ok"] and c["unchanged"], c
        assert c["log"][0].startswith("[error]") and "fmi2SetFMUstate refused: " + fragment in c["log"][0], c["log"]
        refused_step(c["next_step"], "earlier call was refused: fmi2SetFMUstate refused")
        assert c["step_after"]["ok"]
    assert r["own"]["set"]["ok"] and r["own"]["log"] == [] and r["own"]["next_step"]["ok"]


def test_instantiate_cycles_do_not_recreate_classes_or_grow_sys_path(fmu_dir):
    r = probe(fmu_dir, "cycles")
    assert r["sys_path"][1] == r["sys_path"][0], r
    assert r["classes"][1] == r["classes"][0], r
    # what is left is pythonfmu's own: one MRO list per fmi2Instantiate (see benchmarks/bench_fmu_memory.py)
    assert r["objects_per_cycle"] <= 1.1, r
