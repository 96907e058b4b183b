"""Thin pythonfmu base class shared by the Beam, BeamClamped, Object and Controller FMUs.

A unit is a linear pH system stepped with :class:`fmus.ph.MidpointStepper` over
each communication step with its inputs held; it reports its stored energy
``H``, the supplied energy ``E_in`` and the dissipated energy ``E_diss`` as
outputs, so that ``H - H(0) = E_in - E_diss`` can be checked from outside.

What this class adds to :class:`pythonfmu.Fmi2Slave`:

* variables with units and descriptions, written into a model description that
  passes ``fmpy validate`` and ``fmutool -check`` (UnitDefinitions, ModelStructure
  with ``Outputs`` whose ``dependencies=""`` -- no direct feedthrough -- and
  ``InitialUnknowns``);
* argument checks on every doStep (finite inputs, step > 0, step starting at
  the unit's current time) and parameter validation at initialisation. A failed
  check logs an error naming the variable and value and makes doStep return
  ``fmi2Discard``; pythonfmu 0.7 turns any Python exception into ``fmi2Fatal``,
  so no check raises, and the unit's state is left untouched;
* FMU state capture of the numpy state, time and energy counters
  (``canGetAndSetFMUstate``, ``canSerializeFMUstate``), so rollback and re-step
  reproduce outputs bit for bit.

Subclasses implement :meth:`make_system`, :meth:`initial_state` and
:meth:`read_outputs`; their ``__init__`` stays cheap (the builder instantiates it).
"""
from __future__ import annotations

import json
import math
import os
from xml.etree.ElementTree import Element, SubElement

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real, String
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Initial, Fmi2Status

from .ph import MidpointStepper

__all__ = ["PortHamiltonianSlave", "read_build_info", "POWER_NOTE"]

POWER_NOTE = "sign convention: power into the unit is positive"

#: Relative tolerance for "the step starts at the unit's current time".
TIME_TOL = 1e-9


def read_build_info(resources) -> dict:
    """Read ``build_info.json`` (plant parameters, fingerprint, controller) from the FMU resources."""
    if resources:
        path = os.path.join(resources, "build_info.json")
        if os.path.exists(path):
            with open(path) as f:
                return json.load(f)
    return {}


class PortHamiltonianSlave(Fmi2Slave):
    """Base of the suite's FMUs: a pH unit stepped by implicit midpoint (see module docstring)."""

    author = "Timoshenko pH co-simulation suite"
    license = "MIT"
    version = "0.1.0"
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=10.0, step_size=0.01)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._units = {}
        self._inputs = []
        self._outputs = []
        self._parameters = []
        self.build_info = read_build_info(self.resources)
        self.time = 0.0
        self.H = 0.0
        self.E_in = 0.0
        self.E_diss = 0.0
        self._x = None
        self._system = None
        self._stepper = None
        self._init_error = None

    # ------------------------------------------------------------- variables
    def add_real(self, name, causality, description, unit=None, start=0.0, variability=None):
        """Register a Real variable with unit and description and set its start value."""
        setattr(self, name, float(start))
        if causality == "input":
            c, v, init = Fmi2Causality.input, Fmi2Variability.continuous, None
            self._inputs.append(name)
        elif causality == "output":
            c, v, init = Fmi2Causality.output, Fmi2Variability.continuous, None
            self._outputs.append(name)
        elif causality == "parameter":
            c, v, init = Fmi2Causality.parameter, variability or Fmi2Variability.fixed, Fmi2Initial.exact
            self._parameters.append(name)
        else:
            raise ValueError(f"unknown causality {causality!r}")
        self.register_variable(Real(name, causality=c, variability=v, initial=init, description=description))
        if unit:
            self._units[name] = unit

    def add_integer_parameter(self, name, description, start):
        setattr(self, name, int(start))
        self._parameters.append(name)
        self.register_variable(Integer(name, causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed,
                                       initial=Fmi2Initial.exact, description=description))

    def add_string_constant(self, name, description, value):
        setattr(self, name, str(value))
        self.register_variable(String(name, causality=Fmi2Causality.local, variability=Fmi2Variability.constant,
                                      initial=Fmi2Initial.exact, description=description))

    def add_plant_parameters(self, names):
        """The plant parameters this FMU was built for (build info), its fingerprint as a constant,
        and the named physical parameters as FMI parameters with units and ranges."""
        from .parameters import PARAMETER_INFO, PlantParameters

        p = PlantParameters.from_dict(self.build_info["parameters"]) if self.build_info else PlantParameters()
        self.built = p
        self.add_string_constant("plant_fingerprint", "fingerprint of the plant parameters this FMU was built for",
                                 p.fingerprint())
        for name in names:
            unit, desc, zero_ok = PARAMETER_INFO[name]
            self.add_real(name, "parameter", f"{desc} ({'>= 0' if zero_ok else '> 0'})", unit, getattr(p, name))
        return p

    def add_energy_outputs(self):
        self.add_real("H", "output", "stored energy H = 1/2 x^T Q x at the end of the step", "J")
        self.add_real("E_in", "output", "energy supplied through all ports since the start, sum of h*y_mid^T*u "
                                        f"({POWER_NOTE})", "J")
        self.add_real("E_diss", "output", "energy dissipated since the start, sum of h*e_mid^T*R*e_mid (>= 0)", "J")

    # ------------------------------------------------------- subclass hooks
    def make_system(self):
        """Return the unit's PHSystem from the current parameters (raise ValueError if invalid)."""
        raise NotImplementedError

    def initial_state(self, system) -> np.ndarray:
        return np.zeros(system.nstates)

    def read_outputs(self, x, step_result=None) -> None:
        """Set the output attributes from state x (and the last step's result)."""
        raise NotImplementedError

    def parameter_problems(self) -> list:
        """Problems with the current parameter values (non-finite ones are found here already)."""
        out = []
        for name in self._parameters:
            v = getattr(self, name)
            if isinstance(v, float) and not math.isfinite(v):
                out.append(f"parameter {name} = {v} is not finite")
        return out

    # ------------------------------------------------------------ lifecycle
    def exit_initialization_mode(self):
        self._init_error = None
        try:
            problems = self.parameter_problems()
            if problems:
                raise ValueError("; ".join(problems))
            system = self.make_system()
            x0 = np.asarray(self.initial_state(system), dtype=float)
        except Exception as exc:  # noqa: BLE001 - reported through the FMI logger, never raised
            self._init_error = f"invalid parameters at initialisation: {exc}"
            self.log(self._init_error, Fmi2Status.error)
            return
        self._system = system
        self._stepper = MidpointStepper(system)
        self._x = x0
        self.H = self._stepper.energy(x0)
        self.E_in = 0.0
        self.E_diss = 0.0
        self.read_outputs(x0)

    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        self.time = float(start_time)

    def _fail(self, message):
        self.log(f"{self.instance_name}: {message}", Fmi2Status.error)
        return False

    def do_step(self, current_time, step_size):
        if self._init_error is not None:
            return self._fail(self._init_error + " (fix the parameters and instantiate again)")
        if self._system is None:
            return self._fail("doStep called before exitInitializationMode")
        if not (math.isfinite(step_size) and step_size > 0):
            return self._fail(f"communication step size must be a finite number > 0; got {step_size!r}")
        if not math.isfinite(current_time) or abs(current_time - self.time) > TIME_TOL * max(1.0, abs(self.time)):
            return self._fail(f"expected currentCommunicationPoint = {self.time:.16g} but was {current_time:.16g}")
        bad = [f"{n} = {getattr(self, n)!r}" for n in self._inputs if not math.isfinite(getattr(self, n))]
        if bad:
            return self._fail("input not finite: " + ", ".join(bad) + "; step refused, state unchanged")
        try:
            u = np.array([getattr(self, n) for n in self._inputs], dtype=float)
            res = self._stepper.step(self._x, u, step_size)
            if not np.all(np.isfinite(res.x)):
                return self._fail("step produced a non-finite state; step refused, state unchanged")
        except Exception as exc:  # noqa: BLE001
            return self._fail(f"step failed: {exc}")
        self._x = res.x
        self.E_in += res.E_in
        self.E_diss += res.E_diss
        self.H = self._stepper.energy(res.x)
        self.time = current_time + step_size
        self.read_outputs(res.x, res)
        return True

    # ------------------------------------------------------------ FMU state
    def _get_fmu_state(self):
        state = super()._get_fmu_state()
        state["__time"] = self.time
        state["__x"] = None if self._x is None else [float(v) for v in self._x]
        state["__energy"] = [self.H, self.E_in, self.E_diss]
        state["__extra"] = self.extra_state()
        return state

    def _set_fmu_state(self, state):
        state = dict(state)
        t = state.pop("__time")
        x = state.pop("__x")
        energy = state.pop("__energy")
        extra = state.pop("__extra", None)
        super()._set_fmu_state(state)
        self.time = float(t)
        if x is not None and self._system is None:
            # state restored into a fresh instance (deserialised): rebuild the model first
            self.exit_initialization_mode()
        self._x = None if x is None else np.array(x, dtype=float)
        self.H, self.E_in, self.E_diss = (float(v) for v in energy)
        self.restore_extra_state(extra)

    def extra_state(self):
        return None

    def restore_extra_state(self, extra):
        pass

    # --------------------------------------------------- model description
    def to_xml(self, model_options=dict()):
        root = super().to_xml(model_options)
        index = {}
        for i, v in enumerate(self.vars.values(), start=1):
            index[v.name] = i
        # units on the Real elements, and their definitions
        for sv in root.iter("ScalarVariable"):
            unit = self._units.get(sv.get("name"))
            real = sv.find("Real")
            if unit and real is not None:
                real.set("unit", unit)
        units = sorted(set(self._units.values()))
        if units:
            ud = Element("UnitDefinitions")
            for u in units:
                SubElement(ud, "Unit", {"name": u})
            pos = list(root).index(root.find("CoSimulation")) + 1
            root.insert(pos, ud)
        # model structure: no direct feedthrough; outputs are initial unknowns
        old = root.find("ModelStructure")
        root.remove(old)
        ms = SubElement(root, "ModelStructure")
        outs = SubElement(ms, "Outputs")
        for name in self._outputs:
            SubElement(outs, "Unknown", {"index": str(index[name]), "dependencies": ""})
        init = SubElement(ms, "InitialUnknowns")
        for name in self._outputs:
            SubElement(init, "Unknown", {"index": str(index[name]), "dependencies": ""})
        return root
