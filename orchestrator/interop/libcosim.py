"""libcosim (package libcosimpy) as an independent FMI importer: one FMU, or an exported SSP.

Used by the tests and benchmarks to run the suite's FMUs outside fmpy; libcosimpy is a test
extra, imported only when a :class:`LibcosimUnit` is made or :func:`ssp_samples` runs.
"""
from __future__ import annotations

from time import perf_counter

import numpy as np

__all__ = ["LibcosimUnit", "ssp_samples"]

_CAUSALITY = {"input": 0, "output": 2}  # libcosimpy CosimVariableCausality: INPUT = 0, OUTPUT = 2


class LibcosimUnit:
    """A single FMU under libcosim's fixed-step algorithm, with an override manipulator and a
    last-value observer.

    Parameters
    ----------
    path : str
        The .fmu file.
    step_size : float
        Fixed step in seconds (libcosim counts nanoseconds).
    name : str
        Instance name.
    """

    def __init__(self, path: str, step_size: float, name: str = "unit"):
        # libcosimpy: an optional peer, loaded only to compare with libcosim
        from libcosimpy.CosimExecution import CosimExecution
        from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
        from libcosimpy.CosimManipulator import CosimManipulator
        from libcosimpy.CosimObserver import CosimObserver
        from libcosimpy.CosimSlave import CosimLocalSlave

        log_output_level(CosimLogLevel.ERROR)
        self.ex = CosimExecution.from_step_size(step_size=int(round(step_size * 1e9)))
        self.idx = self.ex.add_local_slave(CosimLocalSlave(fmu_path=str(path), instance_name=name))
        self.obs = CosimObserver.create_last_value()
        self.ex.add_observer(self.obs)
        self.man = CosimManipulator.create_override()
        self.ex.add_manipulator(self.man)
        variables = self.ex.slave_variables(self.idx)
        self.refs = {v.name.decode(): v.reference for v in variables}
        self.causality = {v.name.decode(): v.causality for v in variables}

    def names(self, causality: str) -> list:
        """Variable names with causality 'input' or 'output', in model-description order."""
        return [n for n, c in self.causality.items() if c == _CAUSALITY[causality]]

    def set(self, names, values) -> None:
        """Override input values from now on."""
        self.man.slave_real_values(self.idx, [self.refs[n] for n in names], [float(v) for v in values])

    def get(self, names) -> list:
        """Last observed values."""
        return self.obs.last_real_values(self.idx, [self.refs[n] for n in names])

    def step(self, count: int = 1) -> None:
        self.ex.step(count)


def ssp_samples(ssp: str, instance: str, variable: str, h: float, stop_time: float, every: int = 1,
                step_from_ssp: bool = False):
    """Run ``ssp`` under libcosim's fixed-step algorithm; one real variable every ``every`` steps of ``h``.

    ``step_from_ssp``: take the step from the SSP's default experiment (``h`` must be that step);
    otherwise libcosim is given ``h``. Returns (times, values, wall seconds of the stepping loop),
    the times k * every * h for k = 1 .. round(stop_time / h) // every; a failed step raises RuntimeError.
    """

    # libcosimpy: an optional peer, loaded only to run an SSP in libcosim
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    log_output_level(CosimLogLevel.ERROR)
    ex = (CosimExecution.from_ssp_file(ssp) if step_from_ssp
          else CosimExecution.from_ssp_file(ssp, step_size=int(round(h * 1e9))))
    obs = CosimObserver.create_last_value()
    ex.add_observer(obs)
    idx = ex.slave_index_from_instance_name(instance)
    ref = {v.name.decode(): v.reference for v in ex.slave_variables(idx)}[variable]
    n = int(round(stop_time / h)) // every
    t, q = [], []
    t0 = perf_counter()
    for k in range(1, n + 1):
        if not ex.step(every):
            raise RuntimeError(f"libcosim: the step to t = {k * every * h:g} s of {ssp} failed")
        t.append(k * every * h)
        q.append(obs.last_real_values(idx, [ref])[0])
    return np.array(t), np.array(q), perf_counter() - t0
