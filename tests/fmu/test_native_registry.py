"""Native runtime under hostile calls (issue "Hostile input, round two"): a registry of live instances makes
calls on a freed instance fmi2Error and a double free harmless; tampered FMU states are refused field by field."""
import os
import shutil

import pytest


def test_native_double_free_and_calls_after_free(native_dir):
    from fmpy import read_model_description
    from fmpy.fmi1 import FMICallException
    from fmpy.fmi2 import FMU2Slave

    from orchestrator.engine.fmu_check import safe_extract

    path = os.path.join(native_dir, "Object.fmu")
    md = read_model_description(path)
    d = safe_extract(path)
    try:
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=d, modelIdentifier=md.coSimulation.modelIdentifier,
                        instanceName="x")
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        fmu.doStep(0.0, 0.01)
        c = fmu.component
        fmu.fmi2FreeInstance(c)
        fmu.fmi2FreeInstance(c)            # aborted the process ("double free")
        with pytest.raises(FMICallException) as exc:
            fmu.fmi2DoStep(c, 0.01, 0.01, 1)   # segfaulted
        assert exc.value.status == 3
        fmu.freeLibrary()
    finally:
        shutil.rmtree(d, ignore_errors=True)


def test_native_tampered_states_refused(native_dir):
    import ctypes
    import struct

    from fmpy.fmi1 import FMICallException

    from orchestrator.engine.fmu import FmuUnit

    u = FmuUnit(os.path.join(native_dir, "Object.fmu"), "obj")
    try:
        u.initialize(0.0)
        u.do_step(0.0, 0.01)
        good = u.serialize_state(u.get_state())
        phase_at = 4 + 4 + ctypes.sizeof(ctypes.c_ulong) + 48 + 32
        values_at = phase_at + 8 + 32
        for patch in ((phase_at, struct.pack("i", 3)), (phase_at, struct.pack("i", 64)),
                      (values_at, struct.pack("d", float("nan"))), (phase_at + 8, struct.pack("d", float("inf")))):
            bad = bytearray(good)
            bad[patch[0]:patch[0] + len(patch[1])] = patch[1]
            with pytest.raises((FMICallException, Exception)) as exc:
                u.deserialize_state(bytes(bad))
            assert "fmi2DeSerializeFMUstate" in str(exc.value) or getattr(exc.value, "status", 3) == 3
        s = u.deserialize_state(good)       # the untouched state is still accepted
        u.free_state(s)
    finally:
        u.close()
