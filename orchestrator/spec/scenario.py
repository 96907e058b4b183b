"""System description: units, power bonds, sources, constraints, loaded from a TOML scenario.

A scenario file has the sections (see ``scenarios/*.toml`` and the README)::

    name, description
    [simulation]   stop_time, step_size, algorithm, record = ["unit.var", ...], order = [...]
    [build]        elements, order, theta_weight, energy_weight, state_weight, input_weight, passivity,
                   reduction, seed, allow_failed_checks, backend, [build.parameters]
    [units.NAME]   fmu = "Beam.fmu", [units.NAME.parameters]
    [[bonds]]      name, a = ["unit.input", "unit.output"], b = [...], sign = +1 or -1,
                   delay = T (s, a multiple of the step), kind = "direct" | "wave", impedance = b (wave)
    [[sources]]    input = "unit.var", conjugate = "unit.output", kind = "step" | "constant" | "sine", value, start, ...
    [[constraints]] name, outputs = [...], inputs = [...], values = [...], power_sign

A **power bond** joins port (input, output) of unit a to port (input, output)
of unit b; "power into a unit through a port" is input x output. With sign s,

    a.input = s * b.output (+ sources on a.input),   b.input = -s * a.output (+ sources on b.input)

so the bond itself neither creates nor destroys energy (s = +1: the beam tip
takes the object's velocity and the object takes minus the beam's force;
s = -1: the torque is reference minus controller output and the controller
measures the beam's collocated output). A bond with ``delay = T`` hands each
side the other's output from T earlier; ``kind = "wave"`` sends wave
variables of impedance ``impedance`` through the delay instead, so that the
channel stays passive for any delay (:mod:`orchestrator.engine.channels`,
docs/coupling.md). A **constraint** holds outputs of one
unit at given values by choosing inputs of that unit (the clamp: F_a, T_a such
that v_a = w_a = 0). Every input must be driven by exactly one bond or
constraint, or by sources only.

:func:`load_scenario` reports every problem of a file at once, each with its
location (``bonds[2].b``, and the line where it can be found), before anything runs.
"""
from __future__ import annotations

import math
import os
import re
import tomllib
from dataclasses import dataclass, field

import numpy as np
from fmpy import read_model_description

from fmus.controller.defaults import SYNTHESES
from fmus.parameters import PARAMETER_INFO, range_problems
from orchestrator.spec.settings import (StepControlSettings, WatchdogSettings, compare_with_problems,
                                        step_control_settings, watchdog_settings)
from orchestrator.spec.toml import (ScenarioError, _integer, _list, _number, _Problems, _show, _sign, _string, _table,
                                    _unknown_keys, read_toml_text, toml_key_lines, toml_loads)

ALGORITHMS = ("jacobi", "gauss-seidel", "implicit")
#: What a bond carries: the outputs themselves, or wave variables (orchestrator.engine.channels).
BOND_KINDS = ("direct", "wave")
SOURCE_KINDS = ("constant", "step", "sine")


@dataclass(frozen=True)
class Port:
    unit: str
    var: str

    def __str__(self):
        return f"{self.unit}.{self.var}"


@dataclass
class UnitSpec:
    name: str
    fmu: str
    parameters: dict = field(default_factory=dict)


@dataclass
class Bond:
    name: str
    a_in: Port
    a_out: Port
    b_in: Port
    b_out: Port
    sign: float = 1.0
    #: transport delay in seconds (a multiple of the step size), 0: none
    delay: float = 0.0
    #: "direct" or "wave" (BOND_KINDS)
    kind: str = "direct"
    #: wave impedance b > 0 (kind "wave"): in units of a's output per unit of a's input
    impedance: float | None = None


def delay_steps(delay: float, step: float):
    """The whole number of steps ``delay / step`` (None if the delay is not a multiple of the step)."""
    if delay == 0.0:
        return 0
    n = round(delay / step)
    if n >= 1 and abs(n * step - delay) <= 1e-9 * max(delay, step):
        return int(n)
    return None


def delay_problem(where: str, delay: float, step: float):
    """The message for a delay that is not a multiple of the step (None if it is)."""
    if delay_steps(delay, step) is not None:
        return None
    return (f"{where}.delay must be a multiple of the step size {step:g} s (0, {step:g}, {2 * step:g}, "
            f"{3 * step:g}, ... s); got {delay:g} s")


@dataclass
class Source:
    input: Port
    conjugate: Port | None
    kind: str = "step"
    value: float = 1.0
    start: float = 0.0
    frequency: float = 0.0

    def __call__(self, t: float) -> float:
        """Value held over the step that starts at t."""
        if self.kind == "constant":
            return self.value
        if self.kind == "step":
            return self.value if t >= self.start - 1e-12 else 0.0
        return self.value * math.sin(2 * math.pi * self.frequency * t) if t >= self.start else 0.0

    def values(self, t):
        """Vectorised :meth:`__call__` over an array of step start times."""

        t = np.asarray(t, dtype=float)
        if self.kind == "constant":
            return np.full(t.shape, self.value)
        if self.kind == "step":
            return np.where(t >= self.start - 1e-12, self.value, 0.0)
        with np.errstate(invalid="ignore"):
            return np.where(t >= self.start, self.value * np.sin(2 * np.pi * self.frequency * t), 0.0)


@dataclass
class Constraint:
    name: str
    outputs: list
    inputs: list
    values: list
    power_sign: float = 1.0


@dataclass
class SystemSpec:
    """A validated co-simulation system (see the module docstring)."""

    name: str
    description: str
    path: str
    units: dict
    bonds: list
    sources: list
    constraints: list
    stop_time: float
    step_size: float
    algorithm: str
    record: list
    order: list
    build: dict
    watchdog: object = None       # orchestrator.spec.settings.WatchdogSettings
    step_control: object = None   # orchestrator.spec.settings.StepControlSettings

    def __post_init__(self):

        if self.watchdog is None:
            self.watchdog = WatchdogSettings()
        if self.step_control is None:
            self.step_control = StepControlSettings()
    lines: dict = field(default_factory=dict, repr=False, compare=False)  # key path -> line (toml_key_lines)

    @property
    def base_dir(self):
        return os.path.dirname(os.path.abspath(self.path))


def _port(p, where, text, units, key):
    if not isinstance(text, str) or not re.fullmatch(r"[A-Za-z_]\w*\.[A-Za-z_][\w.\[\]]*", text):
        p.add(where, f"must be 'unit.variable'; got {_show(text)}", key)
        return None
    unit, var = text.split(".", 1)
    if unit not in units:
        p.add(where, f"unit '{unit}' is not defined (units: {', '.join(units) or 'none'})", key)
        return None
    return Port(unit, var)


BUILD_KEYS = ("elements", "order", "theta_weight", "energy_weight", "state_weight", "input_weight", "passivity",
              "reduction", "seed", "allow_failed_checks", "backend", "parameters", "design_parameters",
              "synthesis", "observer_scale", "static_gain", "design_elements")


def _build_problems(p, build):
    """Types and ranges of the [build] table (all problems, including every one of [build.parameters])."""

    _unknown_keys(p, "build", build, BUILD_KEYS, key=("build",))
    if "elements" in build:
        _integer(p, "build.elements", build["elements"], ("build", "elements"), minimum=1)
    if "order" in build:
        _integer(p, "build.order", build["order"], ("build", "order"), minimum=1)
    if "design_elements" in build:
        _integer(p, "build.design_elements", build["design_elements"], ("build", "design_elements"), minimum=1)
        if "design_parameters" not in build:
            p.add("build.design_elements", "needs [build.design_parameters] (the plant the controller is designed "
                  "for; design_elements is its mesh)", ("build", "design_elements"))
    for k in ("theta_weight", "energy_weight", "state_weight"):
        if k in build:
            _number(p, f"build.{k}", build[k], ("build", k), positive=True, allow_zero=True)
    if "input_weight" in build:
        _number(p, "build.input_weight", build["input_weight"], ("build", "input_weight"), positive=True,
                allow_zero=False)
    if "passivity" in build:
        _string(p, "build.passivity", build["passivity"], ("build", "passivity"), ("check", "enforce"))
    if "backend" in build:
        _string(p, "build.backend", build["backend"], ("build", "backend"), ("pythonfmu", "native"))
    if "reduction" in build:
        _string(p, "build.reduction", build["reduction"], ("build", "reduction"), ("ecm", "phirka"))
    if "synthesis" in build:
        _string(p, "build.synthesis", build["synthesis"], ("build", "synthesis"), SYNTHESES)
    if "observer_scale" in build:
        _number(p, "build.observer_scale", build["observer_scale"], ("build", "observer_scale"), positive=True,
                allow_zero=False)
    if "static_gain" in build:
        _number(p, "build.static_gain", build["static_gain"], ("build", "static_gain"), positive=True,
                allow_zero=True)
    if "seed" in build:
        _integer(p, "build.seed", build["seed"], ("build", "seed"), minimum=0)
    if "allow_failed_checks" in build and not isinstance(build["allow_failed_checks"], bool):
        p.add("build.allow_failed_checks", f"must be true or false; got {_show(build['allow_failed_checks'])}",
              ("build", "allow_failed_checks"))
    # [build.design_parameters]: the plant a controller is knowingly designed for (see design_plant)
    for table in ("parameters", "design_parameters"):
        params = _table(p, f"build.{table}", build.get(table), ("build", table))
        _unknown_keys(p, f"build.{table}", params, tuple(PARAMETER_INFO), "plant parameter", key=("build", table))
        for k, v in params.items():
            if k not in PARAMETER_INFO:
                continue
            where, key = f"build.{table}.{k}", ("build", table, k)
            if _number(p, where, v, key) is not None:
                for msg in range_problems({k: v}):
                    p.add(where, msg, key)


def _bond_channel(p, where, b, key, step):
    """``delay``, ``kind`` and ``impedance`` of a [[bonds]] entry (None where invalid; every problem reported)."""
    delay = _number(p, f"{where}.delay", b.get("delay", 0.0), key + ("delay",), positive=True)
    if delay is not None and step is not None:
        msg = delay_problem(where, delay, step)
        if msg is not None:
            p.add(where + ".delay", msg.split(".delay ", 1)[1], key + ("delay",))
            delay = None
    kind = _string(p, f"{where}.kind", b.get("kind", "direct"), key + ("kind",), BOND_KINDS)
    impedance = None
    if "impedance" in b:
        impedance = _number(p, f"{where}.impedance", b["impedance"], key + ("impedance",), positive=True,
                            allow_zero=False)
        if kind == "direct":
            p.add(f"{where}.impedance", "only a wave bond (kind = \"wave\") has an impedance", key + ("impedance",))
    elif kind == "wave":
        p.add(f"{where}.impedance", "a wave bond needs impedance = b > 0 (units of a's output per unit of a's "
                                    "input; docs/coupling.md#wave-bonds says how to choose it)", key)
    return delay, kind, impedance


def parse_scenario(path: str, text: str) -> SystemSpec:
    """Parse and structurally validate scenario text (no FMU needed); raises ScenarioError.

    Types are strict (booleans are not numbers, integers must be integers) and
    every problem of the file is reported at once, each with its key and line.
    """
    try:
        data = toml_loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(path, [f"TOML syntax error: {exc}"]) from None
    p = _Problems(toml_key_lines(text))
    _unknown_keys(p, "", data, sorted({"name", "description", "simulation", "build", "units", "bonds", "sources",
                                       "constraints"}), "section or key")
    name = data.get("name", os.path.splitext(os.path.basename(path))[0])
    if not isinstance(name, str) or not name.strip():
        p.add("name", f"must be a non-empty string; got {_show(name)}", ("name",))
        name = os.path.splitext(os.path.basename(path))[0]
    description = data.get("description", "")
    if not isinstance(description, str):
        p.add("description", f"must be a string; got {_show(description)}", ("description",))
        description = ""
    sim = _table(p, "simulation", data.get("simulation"), ("simulation",))
    _unknown_keys(p, "simulation", sim, ("stop_time", "step_size", "algorithm", "record", "order", "compare_with")
                  + CONTROL_KEYS, key=("simulation",))
    controls = _controls(p, sim)
    for problem in compare_with_problems(path, sim.get("compare_with")):
        p.add("simulation.compare_with", problem, ("simulation", "compare_with"))
    stop = _number(p, "simulation.stop_time", sim.get("stop_time", 10.0), ("simulation", "stop_time"), positive=True,
                   allow_zero=False)
    step = _number(p, "simulation.step_size", sim.get("step_size", 0.01), ("simulation", "step_size"), positive=True,
                   allow_zero=False)
    algorithm = _string(p, "simulation.algorithm", sim.get("algorithm", "implicit"), ("simulation", "algorithm"),
                        ALGORITHMS)
    units = {}
    raw_units = data.get("units", {})
    if not isinstance(raw_units, dict) or not raw_units:
        p.add("units", "at least one [units.NAME] table is required", ("units",))
        raw_units = {}
    for uname, u in raw_units.items():
        where, key = f"units.{uname}", ("units", uname)
        if not re.fullmatch(r"[A-Za-z_]\w*", uname):
            p.add(where, "a unit name must be letters, digits and _ (not starting with a digit)", key)
        if not isinstance(u, dict) or not isinstance(u.get("fmu"), str) or not u.get("fmu"):
            p.add(where, "needs fmu = \"File.fmu\"" + (f"; got fmu = {_show(u.get('fmu'))}"
                                                      if isinstance(u, dict) and "fmu" in u else ""),
                  key + (("fmu",) if isinstance(u, dict) and "fmu" in u else ()))
            continue
        _unknown_keys(p, where, u, ("fmu", "parameters"), key=key)
        params = _table(p, f"{where}.parameters", u.get("parameters"), key + ("parameters",))
        good = {}
        for k, v in params.items():
            if _number(p, f"{where}.parameters.{k}", v, key + ("parameters", k)) is not None:
                good[k] = v
        units[uname] = UnitSpec(uname, u["fmu"], good)
    bonds = []
    for i, b in enumerate(_list(p, "bonds", data.get("bonds"), ("bonds",))):
        key = ("bonds", i)
        where = f"bonds[{i + 1}]" + (f" ({b.get('name')})" if isinstance(b, dict) and b.get("name") else "")
        if not isinstance(b, dict):
            p.add(where, "must be a table", key)
            continue
        _unknown_keys(p, where, b, ("name", "a", "b", "sign", "delay", "kind", "impedance"), key=key)
        if "name" in b:
            _string(p, f"{where}.name", b["name"], key + ("name",))
        ports = []
        for side in ("a", "b"):
            pair = b.get(side)
            if not (isinstance(pair, list) and len(pair) == 2):
                p.add(f"{where}.{side}", "must be [\"unit.input\", \"unit.output\"]", key + (side,))
                ports += [None, None]
                continue
            ports += [_port(p, f"{where}.{side}[{j}]", pair[j], units, key + (side,)) for j in range(2)]
        sign = _sign(p, f"{where}.sign", b.get("sign", 1), key + ("sign",))
        delay, kind, impedance = _bond_channel(p, where, b, key, step)
        if None not in ports and None not in (sign, delay, kind) and (kind == "direct" or impedance is not None):
            bonds.append(Bond(str(b.get("name", f"bond{i + 1}")), *ports, float(sign), delay, kind, impedance))
    sources = []
    for i, s in enumerate(_list(p, "sources", data.get("sources"), ("sources",))):
        key = ("sources", i)
        where = f"sources[{i + 1}]"
        if not isinstance(s, dict):
            p.add(where, "must be a table", key)
            continue
        _unknown_keys(p, where, s, ("input", "conjugate", "kind", "value", "start", "frequency"), key=key)
        port = _port(p, f"{where}.input", s.get("input"), units, key + ("input",))
        conj = s.get("conjugate")
        cport = None
        if conj is None:
            p.add(f"{where}.conjugate", "the collocated output of the driven input is required (energy accounting)",
                  key)
        else:
            cport = _port(p, f"{where}.conjugate", conj, units, key + ("conjugate",))
        kind = _string(p, f"{where}.kind", s.get("kind", "step"), key + ("kind",), SOURCE_KINDS)
        value = _number(p, f"{where}.value", s.get("value", 1.0), key + ("value",))
        start = _number(p, f"{where}.start", s.get("start", 0.0), key + ("start",), positive=True)
        freq = _number(p, f"{where}.frequency", s.get("frequency", 0.0), key + ("frequency",), positive=True)
        if port and cport and None not in (value, start, freq, kind):
            sources.append(Source(port, cport, kind, value, start, freq))
    constraints = []
    for i, c in enumerate(_list(p, "constraints", data.get("constraints"), ("constraints",))):
        key = ("constraints", i)
        where = f"constraints[{i + 1}]" + (f" ({c.get('name')})" if isinstance(c, dict) and c.get("name") else "")
        if not isinstance(c, dict):
            p.add(where, "must be a table", key)
            continue
        _unknown_keys(p, where, c, ("name", "outputs", "inputs", "values", "power_sign"), key=key)
        outs = [_port(p, f"{where}.outputs", o, units, key + ("outputs",))
                for o in _list(p, f"{where}.outputs", c.get("outputs"), key + ("outputs",))]
        ins = [_port(p, f"{where}.inputs", o, units, key + ("inputs",))
               for o in _list(p, f"{where}.inputs", c.get("inputs"), key + ("inputs",))]
        values = _list(p, f"{where}.values", c.get("values", [0.0] * len(outs)), key + ("values",))
        ps = _sign(p, f"{where}.power_sign", c.get("power_sign", 1), key + ("power_sign",))
        if not outs or len(outs) != len(ins) or len(values) != len(outs):
            p.add(where, f"needs as many inputs as outputs and values; got {len(outs)} outputs, {len(ins)} inputs, "
                         f"{len(values)} values", key)
            continue
        vals = [_number(p, f"{where}.values", v, key + ("values",)) for v in values]
        if None in outs or None in ins or None in vals or ps is None:
            continue
        owners = {port.unit for port in outs + ins}
        if len(owners) != 1:
            p.add(where, f"outputs and inputs must belong to one unit; got {', '.join(sorted(owners))}", key)
            continue
        constraints.append(Constraint(str(c.get("name", f"constraint{i + 1}")), outs, ins, vals, float(ps)))
    record = []
    for r in _list(p, "simulation.record", sim.get("record"), ("simulation", "record")):
        port = _port(p, "simulation.record", r, units, ("simulation", "record"))
        if port:
            record.append(port)
    order = _list(p, "simulation.order", sim.get("order", list(units)), ("simulation", "order"))
    for u in order:
        if not isinstance(u, str) or u not in units:
            p.add("simulation.order", f"unit {_show(u)} is not defined", ("simulation", "order"))
    if sorted(map(str, order)) != sorted(units) and all(u in units for u in order if isinstance(u, str)):
        p.add("simulation.order", f"must list every unit once; got {order}", ("simulation", "order"))
    build = _table(p, "build", data.get("build"), ("build",))
    _build_problems(p, build)
    if p.items:
        raise ScenarioError(path, p.items)
    return SystemSpec(name, description, path, units, bonds, sources, constraints, stop, step, algorithm, record,
                      [str(u) for u in order], build, *controls, lines=p.lines)


#: [simulation] keys of the energy watchdog and the step control.
CONTROL_KEYS = ("watchdog", "energy_tolerance", "energy_floor", "energy_stop_factor", "step_control", "step_tolerance",
                "step_abs_tolerance", "min_step", "max_step")


def _controls(p, sim):
    """Watchdog and step-control settings from [simulation] (problems reported with the key's line)."""

    out = []
    for fn, keys in ((watchdog_settings, ("watchdog", "energy_tolerance", "energy_floor", "energy_stop_factor")),
                     (step_control_settings, ("step_control", "step_tolerance", "step_abs_tolerance", "min_step",
                                              "max_step"))):
        try:
            out.append(fn(*(sim.get(k) for k in keys)))
        except ValueError as exc:
            for msg in str(exc).split("\n"):
                where, text = msg.split(" ", 1)
                p.add(where, text, ("simulation", where.split(".", 1)[-1]))
            out.append(None)
    return out


def _early_record_problems(path: str, text: str, fmu_dir: str | None) -> list:
    """``simulation.record`` entries naming a variable their unit's FMU does not have, found from the FMU
    files that are already there (``fmu_dir``, default build/fmus, or the unit's own path), so that a file
    with other problems reports these in the same pass instead of after the FMUs were built."""
    try:
        data = toml_loads(text)
    except tomllib.TOMLDecodeError:
        return []
    sim, units = data.get("simulation"), data.get("units")
    if not isinstance(sim, dict) or not isinstance(units, dict) or not isinstance(sim.get("record"), list):
        return []
    p = _Problems(toml_key_lines(text))
    names = {}
    for entry in sim["record"]:
        if not isinstance(entry, str) or "." not in entry:
            continue
        unit, var = entry.split(".", 1)
        u = units.get(unit)
        if not isinstance(u, dict) or not isinstance(u.get("fmu"), str) or not u["fmu"]:
            continue
        fmu = u["fmu"]
        f = os.path.join(os.path.dirname(os.path.abspath(path)), fmu) if os.path.dirname(fmu) else \
            os.path.join(fmu_dir or os.path.join("build", "fmus"), fmu)
        if f not in names:
            try:
                names[f] = {v.name for v in read_model_description(f).modelVariables} if os.path.isfile(f) else None
            except Exception:  # noqa: BLE001 - a broken FMU is reported when the run checks it
                names[f] = None
        if names[f] is not None and var not in names[f]:
            p.add("simulation.record", f"unit '{unit}' has no variable '{var}' (in {f})", ("simulation", "record"))
    return p.items


def load_scenario(path: str, fmu_dir: str | None = None) -> SystemSpec:
    """Read and structurally validate a scenario file (see :func:`parse_scenario`).

    When the file has problems, ``simulation.record`` entries are also checked against the FMU files
    already in ``fmu_dir`` (default build/fmus), so unknown record variables are reported in the same pass.
    """
    text = read_toml_text(path)
    try:
        return parse_scenario(path, text)
    except ScenarioError as exc:
        extra = _early_record_problems(path, text, fmu_dir)
        if extra:
            raise ScenarioError(path, exc.problems + extra) from None
        raise
