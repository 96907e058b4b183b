"""Run in a subprocess by test_guards.py: drives the FMUs through overflow, refused sets, wrong call
sequences and foreign states, and prints what happened as one JSON line.

A crash of the host would show up as a non-zero exit code without the JSON line.
"""
import gc
import json
import sys
import tempfile

from orchestrator.engine.fmu import FmuUnit, keep_pythonfmu_exit_safe
from probe_common import attempt  # the probes run as scripts from this folder


def since(unit, n):
    """The unit's log lines after the first n."""
    return unit.messages[n:]


def outputs(u):
    return u.get_real([u.ref(n) for n in u.names("output")])


OVERFLOW_INPUT = {"Beam": "tau_1", "BeamClamped": "tau_2", "Object": "F", "Controller": "y_1"}


def overflow(fmu_dir):
    out = {}
    for name, var in OVERFLOW_INPUT.items():
        u = FmuUnit(f"{fmu_dir}/{name}.fmu", f"{name.lower()}_ovf")
        ref = FmuUnit(f"{fmu_dir}/{name}.fmu", f"{name.lower()}_ref")
        u.initialize(0.0)
        ref.initialize(0.0)
        r = {}
        for w in (u, ref):
            w.set_real([w.ref(var)], [1.0])
            w.do_step(0.0, 0.01)
        before = outputs(u)
        u.set_real([u.ref(var)], [1e200])
        r["huge"] = attempt(lambda: u.do_step(0.01, 0.01))
        r["unchanged"] = outputs(u) == before
        u.set_real([u.ref(var)], [1.0])
        r["after"] = attempt(lambda: u.do_step(0.01, 0.01))
        ref.do_step(0.01, 0.01)
        r["same_as_never_refused"] = outputs(u) == outputs(ref)
        out[name] = r
        u.close()
        ref.close()
    return out


def set_after_init(fmu_dir):
    out = {}
    u = FmuUnit(f"{fmu_dir}/Beam.fmu", "beam_set")
    ref = FmuUnit(f"{fmu_dir}/Beam.fmu", "beam_set_ref")
    u.initialize(0.0, {"EI": 2.0})          # a parameter set before initialisation is taken
    ref.initialize(0.0, {"EI": 2.0})
    out["EI_before_init"] = u.get_real([u.ref("EI")])[0]
    tau = u.ref("tau_1")
    for w in (u, ref):
        w.set_real([w.ref("tau_1")], [1.0])
        w.do_step(0.0, 0.01)
    H = u.get_real([u.ref("H")])[0]
    t = 0.01
    for key, call in (("output", lambda: u.set_real([u.ref("H")], [5.0])),
                      ("parameter", lambda: u.set_real([u.ref("EI")], [3.0])),
                      ("integer_parameter", lambda: u._call("fmi2SetInteger", u.fmu.setInteger, [u.ref("N")], [20])),
                      ("constant", lambda: u._call("fmi2SetString", u.fmu.setString, [u.ref("plant_fingerprint")],
                                                   ["x"])),
                      ("unknown_reference", lambda: u.set_real([9999], [1.0])),
                      ("mixed", lambda: u.set_real([tau, u.ref("F_b")], [7.0, 1.0]))):
        n = len(u.messages)
        r = {"set": attempt(call)}
        r["log"] = since(u, n)
        r["H"] = u.get_real([u.ref("H")])[0]
        r["EI"] = u.get_real([u.ref("EI")])[0]
        r["N"] = u._call("fmi2GetInteger", u.fmu.getInteger, [u.ref("N")])[0]
        r["tau_1"] = u.get_real([tau])[0]
        r["next_step"] = attempt(lambda: u.do_step(t, 0.01))
        r["step_after"] = attempt(lambda: u.do_step(t, 0.01))
        ref.do_step(t, 0.01)
        t += 0.01
        r["dynamics_unchanged"] = outputs(u) == outputs(ref)
        out[key] = r
    out["H_unchanged_by_set"] = out["output"]["H"] == H
    n = len(u.messages)
    out["bad_get"] = {"value": u.get_real([9999])[0], "log": since(u, n)}
    u.close()
    ref.close()
    return out


def wrong_state(fmu_dir):
    out = {}
    u = FmuUnit(f"{fmu_dir}/Object.fmu", "object_state")
    out["step_after_instantiate"] = attempt(lambda: u.do_step(0.0, 0.01))
    u._call("fmi2SetupExperiment", u.fmu.setupExperiment, None, 0.0)
    u._call("fmi2EnterInitializationMode", u.fmu.enterInitializationMode)
    out["step_in_initialization_mode"] = attempt(lambda: u.do_step(0.0, 0.01))
    u._call("fmi2ExitInitializationMode", u.fmu.exitInitializationMode)
    out["step_in_step_mode"] = attempt(lambda: u.do_step(0.0, 0.01))
    n = len(u.messages)
    u._call("fmi2EnterInitializationMode", u.fmu.enterInitializationMode)
    out["enter_twice_log"] = since(u, n)
    out["step_after_enter_twice"] = attempt(lambda: u.do_step(0.01, 0.01))
    out["step_recovers"] = attempt(lambda: u.do_step(0.01, 0.01))
    u._call("fmi2Terminate", u.fmu.terminate)
    out["step_after_terminate"] = attempt(lambda: u.do_step(0.02, 0.01))
    n = len(u.messages)
    u.set_real([u.ref("F")], [1.0])
    out["set_after_terminate_log"] = since(u, n)
    out["still_refused"] = attempt(lambda: u.do_step(0.02, 0.01))
    u.close()
    return out


def foreign_state(fmu_dir, other_plant_dir):
    out = {}
    beam = FmuUnit(f"{fmu_dir}/Beam.fmu", "beam_fs")
    beam.initialize(0.0)
    obj = FmuUnit(f"{fmu_dir}/Object.fmu", "object_fs")
    obj.initialize(0.0)
    other = FmuUnit(f"{other_plant_dir}/Beam.fmu", "beam_other_plant")
    other.initialize(0.0)
    params = FmuUnit(f"{fmu_dir}/Beam.fmu", "beam_other_parameters")
    params.initialize(0.0, {"w_tip_0": 0.01})
    for w in (beam, obj, other, params):
        w.do_step(0.0, 0.01)

    def case(target, state, t):
        before = outputs(target)
        n = len(target.messages)
        r = {"set": attempt(lambda: target.set_state(state, t))}
        r["log"] = since(target, n)
        r["unchanged"] = outputs(target) == before
        r["next_step"] = attempt(lambda: target.do_step(t, 0.01))
        r["step_after"] = attempt(lambda: target.do_step(t, 0.01))
        return r

    out["other_kind"] = case(obj, beam.get_state(), 0.01)
    out["other_plant"] = case(beam, other.get_state(), 0.01)
    out["other_parameters"] = case(params, beam.get_state(), 0.01)
    out["garbage"] = case(beam, beam.deserialize_state(b"\x00 not json"), 0.02)
    own = beam.get_state()
    beam.do_step(0.03, 0.01)
    n = len(beam.messages)
    out["own"] = {"set": attempt(lambda: beam.set_state(own, 0.03)), "log": since(beam, n),
                  "next_step": attempt(lambda: beam.do_step(0.03, 0.01))}
    for w in (beam, obj, other, params):
        w.close()
    return out


def instantiate_cycles(fmu_dir, cycles=200):
    """Instantiate/free cycles through one fmpy FMU2Slave: sys.path and the unit's classes must not grow."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    path = f"{fmu_dir}/Beam.fmu"
    md = read_model_description(path)
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(path, unzipdir=tempfile.mkdtemp(prefix="probe_")),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="cycle")
    keep_pythonfmu_exit_safe(fmu)

    def cycle():
        fmu.instantiate(loggingOn=False)
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        fmu.doStep(0.0, 0.01)
        fmu.terminate()
        fmu.fmi2FreeInstance(fmu.component)

    def classes():
        return sum(1 for o in gc.get_objects() if isinstance(o, type) and o.__name__ in ("Beam", "BeamBase"))

    for _ in range(5):
        cycle()
    gc.collect()
    p0, c0, o0 = len(sys.path), classes(), len(gc.get_objects())
    for _ in range(cycles):
        cycle()
    gc.collect()
    return {"sys_path": [p0, len(sys.path)], "classes": [c0, classes()], "objects_per_cycle":
            (len(gc.get_objects()) - o0) / cycles}


def categories(fmu_dir):
    """(status, category, message) of every message a Beam logs for a refused set, step and parameter."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import (FMU2Slave, calloc, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                           fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, free)

    seen = []

    def logger(env, name, status, category, message):
        seen.append([int(status), category.decode() if category else None, message.decode() if message else ""])

    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(logger)
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    path = f"{fmu_dir}/Beam.fmu"
    md = read_model_description(path)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(path, unzipdir=tempfile.mkdtemp(prefix="probe_")),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="cat")
    keep_pythonfmu_exit_safe(fmu)
    fmu.instantiate(callbacks=cb, loggingOn=True)
    fmu.setupExperiment(startTime=0.0)
    fmu.setReal([vr["EI"]], [-1.0])
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()                 # invalid parameter: error logged, steps refused
    fmu.setReal([vr["H"]], [1.0])                # refused set
    for _ in range(2):
        try:
            fmu.doStep(0.0, 0.01)
        except Exception:  # noqa: BLE001 - fmpy raises on discard; the status is in the log
            pass
    fmu.terminate()
    fmu.fmi2FreeInstance(fmu.component)   # the library stays loaded (see orchestrator/engine/fmu.py close)
    return seen


def main(fmu_dir, case, *extra):
    if case == "overflow":
        out = overflow(fmu_dir)
    elif case == "set-after-init":
        out = set_after_init(fmu_dir)
    elif case == "wrong-state":
        out = wrong_state(fmu_dir)
    elif case == "foreign-state":
        out = foreign_state(fmu_dir, extra[0])
    elif case == "categories":
        out = categories(fmu_dir)
    elif case == "cycles":
        out = instantiate_cycles(fmu_dir)
    else:
        raise SystemExit(f"unknown case {case}")
    print("RESULT " + json.dumps(out))


if __name__ == "__main__":
    main(*sys.argv[1:])
