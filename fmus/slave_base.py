"""Thin pythonfmu base class shared by the Beam, BeamClamped, Object and Controller FMUs.

A unit is a linear pH system stepped with :class:`fmus.ph.MidpointStepper` over
each communication step with its inputs held; it reports its stored energy
``H``, the supplied energy ``E_in`` and the dissipated energy ``E_diss`` as
outputs, so that ``H - H(0) = E_in - E_diss`` can be checked from outside.

What this class adds to :class:`pythonfmu.Fmi2Slave`:

* variables with units and descriptions (every description carries its unit
  in brackets), written into a model description that passes ``fmpy validate``
  and ``fmutool -check`` (ModelStructure with ``Outputs`` whose
  ``dependencies=""`` -- no direct feedthrough -- and ``InitialUnknowns``).
  The unit definitions with their SI ``BaseUnit`` exponents, the default
  experiment and the documentation are added by the builder
  (``fmus.packaging.metadata.finalize_model_description``);
* an FMI call-sequence state machine (instantiated -> initialization mode ->
  step mode -> terminated) and guards:

  - doStep checks its arguments (finite inputs, step > 0, step starting at the
    unit's time) and refuses to step outside step mode (before
    ``fmi2ExitInitializationMode`` or after ``fmi2Terminate``);
  - after the step, a non-finite state or energy refuses the step (the state is
    rolled back; the message names the input of largest magnitude). The check is
    on the energies and the multipliers: with Q > 0 a finite H means a finite state;
  - ``fmi2Set*`` on an output, a constant, an unknown value reference, a fixed
    parameter after initialisation, or anything after terminate is refused;
  - ``fmi2SetFMUstate`` refuses a state taken from another unit kind, another
    build (plant fingerprint or controller design), other parameter values or
    a state that is not one of ours.

  A refused doStep returns ``fmi2Discard`` and logs its reason under
  ``logStatusDiscard``. pythonfmu 0.7 turns any Python exception into
  ``fmi2Fatal`` and has no way to return ``fmi2Error`` from a setter, from
  ``fmi2SetFMUstate`` or from the mode transitions; those calls therefore
  return ``fmi2OK`` but have **no effect**, log an error (status ``fmi2Error``,
  category ``logStatusError``) naming the variable, and make the next doStep
  return ``fmi2Discard`` with the same reason;
* FMU state capture of the numpy state, time, energy counters and the unit's
  identity (``canGetAndSetFMUstate``, ``canSerializeFMUstate``), so rollback
  and re-step reproduce outputs bit for bit.

Subclasses implement :meth:`make_system`, :meth:`initial_state` and
:meth:`read_outputs`; their ``__init__`` stays cheap (the builder instantiates it).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from xml.etree.ElementTree import Element, SubElement

import numpy as np
from pythonfmu import Boolean, Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real, String
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Initial, Fmi2Status

from .parameters import DEFAULT_EXPERIMENT, PARAMETER_INFO, PlantParameters
from .ph import MidpointStepper

__all__ = ["PortHamiltonianSlave", "read_build_info", "POWER_NOTE", "DEFAULT_EXPERIMENT"]

POWER_NOTE = "sign convention: power into the unit is positive"

#: Relative tolerance for "the step starts at the unit's current time".
TIME_TOL = 1e-9


#: Below these input magnitudes and stored energy a step cannot overflow a double for the suite's matrices
#: (norms far below 1e50), so numpy's floating-point error state is left alone on the fast path.
BIG_INPUT, BIG_ENERGY = 1e100, 1e200

#: FMI call-sequence states of a co-simulation slave.
INSTANTIATED, INITIALIZATION, STEP_MODE, TERMINATED = "instantiated", "initialization mode", "step mode", "terminated"

_TYPE_NAMES = {Real: "Real", Integer: "Integer", Boolean: "Boolean", String: "String"}


def read_build_info(resources) -> dict:
    """Read ``build_info.json`` (plant parameters, fingerprint, controller) from the FMU resources."""
    if resources:
        path = os.path.join(resources, "build_info.json")
        if os.path.exists(path):
            with open(path) as f:
                return json.load(f)
    return {}


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=repr).encode()).hexdigest()[:16]


class PortHamiltonianSlave(Fmi2Slave):
    """Base of the suite's FMUs: a pH unit stepped by implicit midpoint (see module docstring)."""

    author = "Timoshenko pH co-simulation suite"
    license = "MIT (see documentation/licenses/LICENSE.txt)"
    version = "0.1.0"
    default_experiment = DefaultExperiment(start_time=DEFAULT_EXPERIMENT[0], stop_time=DEFAULT_EXPERIMENT[1],
                                           step_size=DEFAULT_EXPERIMENT[2])
    #: FMI model identifier (and binary name) specific to the suite; subclasses set it.
    model_identifier: str | None = None

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        if self.model_identifier:
            self.modelName = self.model_identifier
        self._units = {}
        self._limits = {}
        self._inputs = []
        self._outputs = []
        self._parameters = []
        self.build_info = read_build_info(self.resources)
        self.time = 0.0
        self.H = 0.0
        self.E_in = 0.0
        self.E_diss = 0.0
        self._x = None
        self._gain = None       # input gains (input_gains), None: all 1
        self._system = None
        self._stepper = None
        self._init_error = None
        self._fmi_state = INSTANTIATED
        self._refused = []      # reasons of refused calls, reported by the next doStep
        self._settable = None   # (vr -> attribute name) for each type in the current FMI state

    # ------------------------------------------------------------- variables
    def add_real(self, name, causality, description, unit=None, start=0.0, variability=None, min=None):
        """Register a Real variable with unit and description and set its start value.

        The description carries the unit in brackets (``[N.m/m]``); it is appended when missing.
        ``min`` is an inclusive lower bound declared in the model description (FMI has no
        exclusive bounds: a parameter that must be > 0 states it in its description only).
        """
        if min is not None:
            self._limits[name] = min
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
        if unit and f"[{unit}]" not in description:
            description = f"{description} [{unit}]"
        self.register_variable(Real(name, causality=c, variability=v, initial=init, description=description))
        if unit:
            self._units[name] = unit

    def add_integer_parameter(self, name, description, start, min=None):
        if min is not None:
            self._limits[name] = min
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
        p = PlantParameters.from_dict(self.build_info["parameters"]) if self.build_info else PlantParameters()
        self.built = p
        self.add_string_constant("plant_fingerprint", "fingerprint of the plant parameters this FMU was built for",
                                 p.fingerprint())
        for name in names:
            unit, desc, zero_ok = PARAMETER_INFO[name]
            self.add_real(name, "parameter", f"{desc} [{unit}]; range {'>= 0' if zero_ok else '> 0'}", unit,
                          getattr(p, name))
        return p

    def add_energy_outputs(self):
        self.add_real("H", "output", "stored energy H = 1/2 x^T Q x at the end of the step [J]", "J")
        self.add_real("E_in", "output", "energy supplied through all ports since the start, sum of h*y_mid^T*u [J] "
                                        f"({POWER_NOTE})", "J")
        self.add_real("E_diss", "output", "energy dissipated since the start, sum of h*e_mid^T*R*e_mid (>= 0) [J]", "J")

    # ------------------------------------------------------- subclass hooks
    def make_system(self):
        """Return the unit's PHSystem from the current parameters (raise ValueError if invalid)."""
        raise NotImplementedError

    def initial_state(self, system) -> np.ndarray:
        return np.zeros(system.nstates)

    def read_outputs(self, x, step_result=None) -> None:
        """Set the output attributes from state x (and the last step's result)."""
        raise NotImplementedError

    def input_gains(self, system):
        """Gains on the inputs (one per input of ``system``, see :meth:`fmus.ph.MidpointStepper.step`), or None."""
        return None

    def parameter_problems(self) -> list:
        """Problems with the current parameter values (non-finite ones are found here already)."""
        out = []
        for name in self._parameters:
            v = getattr(self, name)
            if isinstance(v, float) and not math.isfinite(v):
                out.append(f"parameter {name} = {v} is not finite")
        return out

    # ------------------------------------------------------------- messages
    def _fail(self, message):
        """Refuse a doStep: log under logStatusDiscard (the status doStep returns) and return False."""
        self.log(f"{self.instance_name}: {message}", Fmi2Status.discard)
        return False

    def _refuse(self, message):
        """A call pythonfmu cannot fail: it has no effect, logs an error, and the next doStep is refused."""
        text = f"{message}; the call had no effect and the next fmi2DoStep returns fmi2Discard"
        self.log(f"{self.instance_name}: {text}", Fmi2Status.error)
        self._refused.append(message)

    # ------------------------------------------------------------ lifecycle
    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        if self._fmi_state != INSTANTIATED:
            return self._refuse(f"fmi2SetupExperiment called in {self._fmi_state} (allowed only after "
                                "fmi2Instantiate)")
        self.time = float(start_time)

    def enter_initialization_mode(self):
        if self._fmi_state != INSTANTIATED:
            return self._refuse(f"fmi2EnterInitializationMode called in {self._fmi_state} (allowed only after "
                                "fmi2Instantiate)")
        self._set_state(INITIALIZATION)

    def exit_initialization_mode(self):
        if self._fmi_state != INITIALIZATION:
            return self._refuse(f"fmi2ExitInitializationMode called in {self._fmi_state} (allowed only in "
                                "initialization mode)")
        self._initialize_model()
        self._set_state(STEP_MODE)

    def last_successful_time(self) -> float:
        """``fmi2GetRealStatus(fmi2LastSuccessfulTime)``: the unit's time after its last completed step."""
        return float(self.time)

    def terminate(self):
        if self._fmi_state == TERMINATED:
            return self._refuse("fmi2Terminate called twice")
        self._set_state(TERMINATED)

    def _set_state(self, state):
        self._fmi_state = state
        self._settable = None

    def _initialize_model(self):
        """Validate the parameters, build the system and its initial state (errors logged, never raised)."""
        self._init_error = None
        try:
            problems = self.parameter_problems()
            if problems:
                raise ValueError("; ".join(problems))
            system = self.make_system()
            x0 = np.asarray(self.initial_state(system), dtype=float)
        except Exception as exc:  # noqa: BLE001 - reported through the FMI logger, never raised
            self._init_error = f"invalid parameters at initialisation: {exc}"
            self.log(f"{self.instance_name}: {self._init_error}; every fmi2DoStep returns fmi2Discard",
                     Fmi2Status.error)
            return
        self._system = system
        self._stepper = MidpointStepper(system)
        self._x = x0
        self._gain = self.input_gains(system)
        self.H = self._stepper.energy(x0)
        self.E_in = 0.0
        self.E_diss = 0.0
        if hasattr(self, "E_ext"):
            self.E_ext = 0.0
        self.read_outputs(x0)

    def do_step(self, current_time, step_size):
        if self._refused:
            reasons, self._refused = self._refused, []
            return self._fail("step refused because an earlier call was refused: " + "; ".join(reasons))
        if self._fmi_state != STEP_MODE:
            when = ("before fmi2ExitInitializationMode" if self._fmi_state in (INSTANTIATED, INITIALIZATION)
                    else "after fmi2Terminate")
            return self._fail(f"fmi2DoStep called {when} (state: {self._fmi_state}); step refused")
        if self._init_error is not None:
            return self._fail(self._init_error + " (fix the parameters and instantiate again)")
        if not (math.isfinite(step_size) and step_size > 0):
            return self._fail(f"communication step size must be a finite number > 0; got {step_size!r}")
        if not math.isfinite(current_time) or abs(current_time - self.time) > TIME_TOL * max(1.0, abs(self.time)):
            return self._fail(f"expected currentCommunicationPoint = {self.time:.16g} but was {current_time:.16g}")
        vals = [getattr(self, n) for n in self._inputs]
        if not math.isfinite(sum(vals)):  # inf and nan propagate through the sum (a finite overflow is re-checked)
            bad = [f"{n} = {v!r}" for n, v in zip(self._inputs, vals) if not math.isfinite(v)]
            if bad:
                return self._fail("input not finite: " + ", ".join(bad) + "; step refused, state unchanged")
        u = np.array(vals, dtype=float)
        try:
            if max(map(abs, vals), default=0.0) < BIG_INPUT and self.H < BIG_ENERGY:
                res, H, E_in, E_diss = self._advance(u, step_size)
            else:  # an overflow is possible: keep numpy quiet, the check below refuses the step
                with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                    res, H, E_in, E_diss = self._advance(u, step_size)
        except Exception as exc:  # noqa: BLE001
            return self._fail(f"step failed: {exc}; step refused, state unchanged")
        # Q > 0, so a finite H = 1/2 x^T Q x means a finite state (an inf or nan entry makes H inf or nan)
        finite = (math.isfinite(H) and math.isfinite(E_in) and math.isfinite(E_diss)
                  and (res.lam.size == 0 or math.isfinite(float(res.lam.sum()))))
        if not finite:
            return self._fail(self._overflow_message(u, H, E_in, E_diss))
        self._x = res.x
        self.E_in = E_in
        self.E_diss = E_diss
        if self._gain is not None:
            self.E_ext += res.E_ext
        self.H = H
        self.time = current_time + step_size
        self.read_outputs(res.x, res)
        return True

    def _advance(self, u, h):
        res = self._stepper.step(self._x, u, h, self._gain)
        return res, self._stepper.energy(res.x), self.E_in + res.E_in, self.E_diss + res.E_diss

    def _overflow_message(self, u, H, E_in, E_diss):
        """Name what made the step non-finite: the input of largest magnitude (or the state)."""
        what = ", ".join(f"{n} = {v:.6g}" for n, v in (("H", H), ("E_in", E_in), ("E_diss", E_diss))
                         if not math.isfinite(v)) or "the state or an output"
        start = f"H at the step start = {self.H:.6g} J"
        order = sorted(range(len(u)), key=lambda i: -abs(u[i]))
        if order and u[order[0]] != 0.0:
            name = self._inputs[order[0]]
            others = ", ".join(f"{self._inputs[i]} = {u[i]:.6g}" for i in order[1:4] if u[i] != 0.0)
            cause = (f"caused by the input {name} = {u[order[0]]:.6g} {self._units.get(name, '')}".rstrip()
                     + f" (largest magnitude{'; others: ' + others if others else ''}; {start})")
        else:
            cause = f"all inputs are zero; the state itself is too large ({start})"
        return (f"the step would make the state non-finite ({what} not finite), {cause}; "
                "step refused, state rolled back to the step start")

    # ------------------------------------------------------------ setters
    def _settable_map(self, kind):
        """vr -> attribute name of the variables of ``kind`` that may be set in the current FMI state."""
        if self._settable is None:
            maps = {Real: {}, Integer: {}, Boolean: {}, String: {}}
            if self._fmi_state != TERMINATED:
                before_init = self._fmi_state in (INSTANTIATED, INITIALIZATION)
                for vr, var in self.vars.items():
                    ok = (var.causality == Fmi2Causality.input
                          or (var.causality == Fmi2Causality.parameter
                              and (before_init or var.variability == Fmi2Variability.tunable)))
                    if ok and var.variability != Fmi2Variability.constant and type(var) in maps:
                        maps[type(var)][vr] = var.local_name
            self._settable = maps
        return self._settable[kind]

    def _why_not_settable(self, vr, kind) -> str:
        var = self.vars.get(vr)
        if var is None:
            return f"there is no variable with value reference {vr}"
        if type(var) is not kind:
            return f"{var.name} (value reference {vr}) is a {_TYPE_NAMES.get(type(var), '?')} variable"
        if self._fmi_state == TERMINATED:
            return f"{var.name} cannot be set after fmi2Terminate"
        if var.causality == Fmi2Causality.output:
            return f"{var.name} is an output (only inputs and parameters can be set)"
        if var.variability == Fmi2Variability.constant:
            return f"{var.name} is a constant"
        if var.causality == Fmi2Causality.parameter:
            return (f"{var.name} is a fixed parameter and the unit is already initialised "
                    "(set it before fmi2ExitInitializationMode, or instantiate again)")
        return f"{var.name} (causality {var.causality.name}) cannot be set"

    def _set(self, call, kind, vrs, values):
        ok = self._settable_map(kind)
        names = [ok.get(vr) for vr in vrs]
        if None in names:
            why = [f"{self._why_not_settable(vr, kind)} (value {v!r})" for vr, v, n in zip(vrs, values, names)
                   if n is None]
            return self._refuse(f"{call} refused: " + "; ".join(why))
        for name, value in zip(names, values):
            setattr(self, name, value)

    def set_real(self, vrs, values):
        self._set("fmi2SetReal", Real, vrs, values)

    def set_integer(self, vrs, values):
        self._set("fmi2SetInteger", Integer, vrs, values)

    def set_boolean(self, vrs, values):
        self._set("fmi2SetBoolean", Boolean, vrs, values)

    def set_string(self, vrs, values):
        self._set("fmi2SetString", String, vrs, values)

    # getters: a bad value reference would raise (fmi2Fatal in pythonfmu); log it and return a neutral value
    def _get(self, call, kind, vrs, getter, neutral):
        try:
            return getter(vrs)
        except (KeyError, TypeError):
            out, bad = [], []
            for vr in vrs:
                var = self.vars.get(vr)
                if var is None or type(var) is not kind:
                    bad.append(self._why_not_settable(vr, kind).split(" (value")[0] if var is not None
                               else f"there is no variable with value reference {vr}")
                    out.append(neutral)
                else:
                    out.append(getter([vr])[0])
            self._refuse(f"{call} refused: " + "; ".join(bad) + f" (returned {neutral!r})")
            return out

    def get_real(self, vrs):
        return self._get("fmi2GetReal", Real, vrs, super().get_real, math.nan)

    def get_integer(self, vrs):
        return self._get("fmi2GetInteger", Integer, vrs, super().get_integer, 0)

    def get_boolean(self, vrs):
        return self._get("fmi2GetBoolean", Boolean, vrs, super().get_boolean, False)

    def get_string(self, vrs):
        return self._get("fmi2GetString", String, vrs, super().get_string, "")

    # ------------------------------------------------------------ FMU state
    def _identity(self) -> dict:
        """What a state must match to be restored here: unit kind, build and plant fingerprints."""
        return {"kind": self.modelName,
                "plant": str(getattr(self, "plant_fingerprint", "")),
                "build": _digest(self.build_info)}

    def _parameter_values(self) -> dict:
        return {n: getattr(self, n) for n in self._parameters}

    def _get_fmu_state(self):
        state = super()._get_fmu_state()
        state["__identity"] = self._identity()
        state["__parameters"] = self._parameter_values()
        state["__fmi_state"] = self._fmi_state
        state["__time"] = self.time
        state["__x"] = None if self._x is None else [float(v) for v in self._x]
        state["__energy"] = [self.H, self.E_in, self.E_diss] + ([self.E_ext] if hasattr(self, "E_ext") else [])
        state["__extra"] = self.extra_state()
        return state

    def _state_problem(self, state):
        """Why ``state`` cannot be restored into this instance (None if it can)."""
        if not isinstance(state, dict) or "__identity" not in state:
            return str(state.get("__invalid")) if isinstance(state, dict) and "__invalid" in state else \
                "the state was not produced by fmi2GetFMUstate of this suite's units"
        mine, theirs = self._identity(), state["__identity"]
        if not isinstance(theirs, dict):
            return "the state has no valid identity"
        if theirs.get("kind") != mine["kind"]:
            return f"the state belongs to a {theirs.get('kind')} unit, this unit is a {mine['kind']}"
        if theirs.get("plant") != mine["plant"]:
            return (f"the state was taken from a unit built for plant fingerprint {theirs.get('plant')}, "
                    f"this unit was built for {mine['plant']}")
        if theirs.get("build") != mine["build"]:
            return "the state was taken from a unit built from other build inputs (e.g. another controller design)"
        theirs_p, mine_p = state.get("__parameters"), self._parameter_values()
        if self._fmi_state == STEP_MODE and theirs_p != mine_p:
            diff = sorted(set(mine_p) | set(theirs_p or {}))
            diff = [f"{n} = {(theirs_p or {}).get(n)!r} (here {mine_p.get(n)!r})" for n in diff
                    if (theirs_p or {}).get(n) != mine_p.get(n)]
            return "the state was taken with other parameter values than this initialised unit's: " + ", ".join(diff)
        x = state.get("__x")
        if x is not None and self._system is not None and len(x) != self._system.nstates:
            return f"the state has {len(x)} entries, this unit has {self._system.nstates} states"
        return None

    def _set_fmu_state(self, state):
        problem = self._state_problem(state)
        if problem is not None:
            return self._refuse(f"fmi2SetFMUstate refused: {problem}")
        state = dict(state)
        state.pop("__identity")
        state.pop("__parameters", None)
        fmi_state = state.pop("__fmi_state", STEP_MODE)
        t = state.pop("__time")
        x = state.pop("__x")
        energy = state.pop("__energy")
        extra = state.pop("__extra", None)
        super()._set_fmu_state(state)
        self.time = float(t)
        if x is not None and self._system is None:
            # state restored into a fresh instance (deserialised): rebuild the model from the restored
            # parameters, then put back the saved outputs (initialisation wrote the initial ones)
            self._initialize_model()
            if self._system is not None and len(x) != self._system.nstates:
                return self._refuse(f"fmi2SetFMUstate refused: the state has {len(x)} entries, this unit has "
                                    f"{self._system.nstates} states")
            for name in self._outputs:
                if name in state:
                    setattr(self, name, float(state[name]))
        self._x = None if x is None else np.array(x, dtype=float)
        self.H, self.E_in, self.E_diss = (float(v) for v in energy[:3])
        if len(energy) > 3:
            self.E_ext = float(energy[3])
        self.restore_extra_state(extra)
        self._set_state(fmi_state if fmi_state in (INSTANTIATED, INITIALIZATION, STEP_MODE, TERMINATED)
                        else STEP_MODE)

    @staticmethod
    def _fmu_state_from_bytes(state: bytes):
        # a corrupt blob must not raise (fmi2Fatal): fmi2SetFMUstate refuses it instead
        try:
            return json.loads(state.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as exc:
            return {"__invalid": f"the serialised state is not one of this suite's states ({exc})"}

    def extra_state(self):
        return None

    def restore_extra_state(self, extra):
        pass

    # --------------------------------------------------- model description
    def to_xml(self, model_options=dict()):
        """pythonfmu's model description plus units and a ModelStructure without feedthrough.

        The builder completes it (unit definitions with base units, default experiment, log
        categories) with ``fmus.packaging.metadata.finalize_model_description``.
        """
        root = super().to_xml(model_options)
        index = {}
        for i, v in enumerate(self.vars.values(), start=1):
            index[v.name] = i
        for sv in root.iter("ScalarVariable"):
            unit = self._units.get(sv.get("name"))
            real = sv.find("Real")
            if unit and real is not None:
                real.set("unit", unit)
            if sv.get("name") in self._limits:
                lo = self._limits[sv.get("name")]
                sv[0].set("min", str(int(lo)) if sv[0].tag == "Integer" else repr(float(lo)))
        units = sorted(set(self._units.values()))
        if units:  # names only here; finalize_model_description adds the SI base units
            ud = Element("UnitDefinitions")
            for u in units:
                SubElement(ud, "Unit", {"name": u})
            root.insert(list(root).index(root.find("CoSimulation")) + 1, ud)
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
