"""Helpers for driving one FMU through fmpy in tests."""
import numpy as np

from orchestrator.engine.fmu import FmuUnit


def open_unit(fmu_dir, name, parameters=None, instance=None):
    u = FmuUnit(f"{fmu_dir}/{name}.fmu", instance or name.lower())
    u.initialize(0.0, parameters)
    return u


def run_random(unit, steps, rng, step_sizes=(0.01,), scale=1.0, record=()):
    """Step with random held inputs; returns (times, dict of recorded outputs, inputs used)."""
    ins = unit.names("input")
    in_refs = [unit.ref(n) for n in ins]
    rec_refs = [unit.ref(n) for n in record]
    t = 0.0
    out = np.empty((steps + 1, len(record)))
    out[0] = unit.get_real(rec_refs)
    U = scale * rng.standard_normal((steps, len(ins)))
    H = rng.choice(np.asarray(step_sizes, dtype=float), size=steps)
    for k in range(steps):
        unit.set_real(in_refs, list(U[k]))
        unit.do_step(t, H[k])
        t += H[k]
        out[k + 1] = unit.get_real(rec_refs)
    return {n: out[:, i] for i, n in enumerate(record)}, U, H
