"""Run in a subprocess by test_native_errors.py: bad input to the native FMUs through fmpy and libcosim.

Prints one ``RESULT {json}`` line; a crash of the host shows up as a non-zero exit code without it.
"""
import json
import math
import sys
from ctypes import byref

from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions,
                       fmi2CallbackLoggerTYPE, calloc, free)

MESSAGES = []


def _logger(env, name, status, category, message):
    MESSAGES.append((status, message.decode()))


def _callbacks():
    from fmpy.logging import addLoggerProxy

    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(_logger)
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    addLoggerProxy(byref(cb))
    return cb


CALLBACKS = _callbacks()


def open_fmu(path, name="unit", init=True):
    md = read_model_description(path)
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(path), modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName=name)
    fmu.instantiate(callbacks=CALLBACKS, loggingOn=False)   # errors must be logged with debug logging off
    vr = {v.name: v.valueReference for v in md.modelVariables}
    if init:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
    return fmu, vr, md


def attempt(fmu, outs, fn):
    """Call fn; report the status, the message logged by it and whether the outputs stayed the same."""
    before = fmu.getReal(outs)
    n = len(MESSAGES)
    try:
        fn()
        status = 0
    except FMICallException as exc:
        status = exc.status
    after = fmu.getReal(outs)
    return {"status": status, "messages": [m for _, m in MESSAGES[n:]], "unchanged": before == after}


def fmpy_cases(fmu_dir):
    out = {}
    fmu, vr, md = open_fmu(f"{fmu_dir}/Beam.fmu", "beam")
    outs = [v.valueReference for v in md.modelVariables if v.causality == "output"]
    ins = [vr["tau_1"], vr["F_a"]]
    fmu.setReal(ins, [0.3, 0.1])
    fmu.doStep(0.0, 0.01)
    t = 0.01
    out["nan_input"] = attempt(fmu, outs, lambda: fmu.setReal(ins, [math.nan, 0.0]))
    out["inf_input"] = attempt(fmu, outs, lambda: fmu.setReal(ins, [0.0, math.inf]))
    out["zero_step"] = attempt(fmu, outs, lambda: fmu.doStep(t, 0.0))
    out["negative_step"] = attempt(fmu, outs, lambda: fmu.doStep(t, -0.1))
    out["nan_step"] = attempt(fmu, outs, lambda: fmu.doStep(t, math.nan))
    out["wrong_time"] = attempt(fmu, outs, lambda: fmu.doStep(0.5, 0.01))
    out["wrong_order"] = attempt(fmu, outs, lambda: fmu.enterInitializationMode())
    out["set_output"] = attempt(fmu, outs, lambda: fmu.setReal([vr["F_b"]], [1.0]))
    out["set_parameter_late"] = attempt(fmu, outs, lambda: fmu.setReal([vr["w_tip_0"]], [0.1]))

    def overflow():
        fmu.setReal(ins, [1e300, 1e300])
        fmu.doStep(t, 1e10)

    out["overflow"] = attempt(fmu, outs, overflow)
    fmu.setReal(ins, [0.3, 0.1])
    out["recovers"] = attempt(fmu, outs, lambda: fmu.doStep(t, 0.01))
    fmu.terminate()
    fmu.freeInstance()
    # a plant parameter is a constant of the build; an initial-condition parameter is tunable
    fmu, vr, md = open_fmu(f"{fmu_dir}/Beam.fmu", "beam2", init=False)
    fmu.setupExperiment(startTime=0.0)
    out["other_plant_parameter"] = attempt(fmu, outs, lambda: fmu.setReal([vr["EI"]], [2.0]))
    out["same_plant_parameter"] = attempt(fmu, outs, lambda: fmu.setReal([vr["EI"]], [1.0]))
    out["other_N"] = attempt(fmu, outs, lambda: fmu.setInteger([vr["N"]], [11]))
    out["nan_parameter"] = attempt(fmu, outs, lambda: fmu.setReal([vr["w_tip_0"]], [math.nan]))
    out["step_before_init"] = attempt(fmu, outs, lambda: fmu.doStep(0.0, 0.01))
    fmu.freeInstance()
    return out


def libcosim_cases(fmu_dir):
    from orchestrator.interop.libcosim import LibcosimUnit

    out = {}
    u = LibcosimUnit(f"{fmu_dir}/Beam.fmu", 0.01, "beam")
    u.set(["tau_1"], [0.5])
    u.step(3)
    good = u.get(["F_b", "y_1"])
    u.set(["tau_1"], [math.nan])
    out["nan_input_step"] = bool(u.ex.step(1))
    out["outputs_after"] = u.get(["F_b", "y_1"])
    out["outputs_before"] = good
    v = LibcosimUnit(f"{fmu_dir}/Object.fmu", 0.01, "object")
    v.set(["F", "T"], [1e300, 1e300])
    out["overflow_step"] = bool(v.ex.step(1))
    return out


def cycles(fmu_dir, n):
    """RSS after 1000 and after n instantiate/free cycles through fmpy's loaded FMI functions."""
    fmu, vr, md = open_fmu(f"{fmu_dir}/Beam.fmu", "first")
    lib_inst = fmu.fmi2Instantiate

    def rss_kib():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * 4

    guid = md.guid.encode()
    res = b"file:///"  # the native units read no resources
    marks = {}
    for i in range(n):
        c = lib_inst(b"cycle", 1, guid, res, byref(CALLBACKS), 0, 0)
        assert c
        assert fmu.fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0) == 0
        assert fmu.fmi2EnterInitializationMode(c) == 0 and fmu.fmi2ExitInitializationMode(c) == 0
        assert fmu.fmi2DoStep(c, 0.0, 0.01, 1) == 0
        fmu.fmi2FreeInstance(c)
        if i + 1 in (1000, n):
            marks[i + 1] = rss_kib()
    fmu.freeInstance()
    return {"rss_kib": marks}


if __name__ == "__main__":
    fmu_dir, case = sys.argv[1], sys.argv[2]
    if case == "fmpy":
        result = fmpy_cases(fmu_dir)
    elif case == "libcosim":
        result = libcosim_cases(fmu_dir)
    else:
        result = cycles(fmu_dir, int(sys.argv[3]))
    print("RESULT " + json.dumps(result))
