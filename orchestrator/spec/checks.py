"""A scenario against the FMUs it runs: variables, unit parameters and the plant the controller was designed for.
"""
from __future__ import annotations

import re

from fmus.parameters import PARAMETER_INFO, PlantParameters, range_problems
from orchestrator.spec.scenario import Port, SystemSpec
from orchestrator.spec.toml import _Problems, _show, toml_key_lines


def _unit_parameter_problems(p, spec, infos):
    """Every unit parameter value against the FMU's declared type and range and the plant's physical ranges."""

    for name, u in spec.units.items():
        info = infos[name]
        values = dict(info["starts"])
        values.update(u.parameters)
        for k, v in u.parameters.items():
            where, key = f"units.{name}.parameters.{k}", ("units", name, "parameters", k)
            if info["causality"].get(k) != "parameter":
                continue
            typ = info.get("types", {}).get(k)
            if typ == "Integer" and (isinstance(v, bool) or not isinstance(v, int)):
                p.add(where, f"must be an integer (an Integer parameter of {name}); got {_show(v)}", key)
                continue
            lo, hi = info.get("ranges", {}).get(k, (None, None))
            if lo is not None and float(v) < float(lo) or hi is not None and float(v) > float(hi):
                p.add(where, f"must be in [{lo if lo is not None else '-inf'}, {hi if hi is not None else 'inf'}] "
                             f"(the FMU's declared range); got {v!r}", key)
                continue
            if k in PARAMETER_INFO:
                for msg in range_problems({k: v}):
                    p.add(where, msg, key)
            elif k == "N" and v < 1:
                p.add(where, f"must be an integer >= 1 (number of beam elements); got {v}", key)
        acts = {}
        for k, v in values.items():
            m = re.fullmatch(r"act_(\d+)_([ab])", k)
            if m:
                acts.setdefault(int(m.group(1)), {})[m.group(2)] = float(v)
        L = float(values.get("L", 1.0))
        for i, ab in sorted(acts.items()):
            a, b = ab.get("a"), ab.get("b")
            if a is None or b is None:
                continue
            if not (0.0 <= a < b <= L * (1 + 1e-12)) and (f"act_{i}_a" in u.parameters or f"act_{i}_b" in u.parameters
                                                           or "L" in u.parameters):
                k = f"act_{i}_a" if f"act_{i}_a" in u.parameters else f"act_{i}_b"
                p.add(f"units.{name}.parameters.{k}", f"actuator interval {i} [{a:g}, {b:g}] must satisfy "
                      f"0 <= a < b <= L = {L:g}", ("units", name, "parameters", k))


def design_plant(spec: SystemSpec):
    """PlantParameters the controller is declared to be designed for (``[build.design_parameters]``), or None.

    A scenario that sets ``[build.design_parameters]`` knowingly runs a controller
    designed for that (nominal) plant on the plant formed by its beam and object
    units (a robustness study); the defaults complete the table, N is
    ``build.design_elements`` (default ``build.elements``: a controller designed on a
    coarser mesh than the true plant's sets it). Raises ValueError (naming the parameter) if invalid.
    """

    dp = spec.build.get("design_parameters")
    if dp is None:
        return None
    return PlantParameters.from_dict(dict(dp, N=int(spec.build.get("design_elements", spec.build.get("elements", 10)))))


def validate_against_fmus(spec: SystemSpec, infos: dict, text: str = "") -> list:
    """Problems of a parsed system against the FMUs' model descriptions.

    ``infos``: unit name -> dict with ``causality`` (var -> causality), ``types``
    (var -> type), ``ranges`` (var -> (min, max) declared), ``starts`` and
    ``constants``. Checks variables exist with the right causality, parameters
    exist and their values have the declared type and lie in the declared and
    physical ranges, every input is driven exactly once (or by sources only),
    and the controller's plant fingerprint matches the plant formed by the
    other units. ``text`` (the scenario's text) is only needed for the line
    numbers of a spec that was not parsed from it.
    """
    p = _Problems(spec.lines or (toml_key_lines(text) if text else {}))
    bond_keys = {}
    for i, b in enumerate(spec.bonds):
        bond_keys[id(b)] = i

    def check(where, port, want, key):
        c = infos[port.unit]["causality"].get(port.var)
        if c is None:
            p.add(where, f"unit '{port.unit}' has no variable '{port.var}'", key)
            return False
        if c != want:
            p.add(where, f"{port} is an {c}, expected an {want} (causality mismatch)", key)
            return False
        return True

    drivers = {}
    for i, b in enumerate(spec.bonds, start=1):
        where = f"bonds[{i}] ({b.name})"
        for port, want, side in ((b.a_in, "input", "a"), (b.a_out, "output", "a"), (b.b_in, "input", "b"),
                                 (b.b_out, "output", "b")):
            check(where, port, want, ("bonds", i - 1, side))
        for port, side in ((b.a_in, "a"), (b.b_in, "b")):
            drivers.setdefault(port, []).append((where, ("bonds", i - 1, side)))
    for i, c in enumerate(spec.constraints, start=1):
        where = f"constraints[{i}] ({c.name})"
        for port in c.outputs:
            check(where, port, "output", ("constraints", i - 1, "outputs"))
        for port in c.inputs:
            if check(where, port, "input", ("constraints", i - 1, "inputs")):
                drivers.setdefault(port, []).append((where, ("constraints", i - 1, "inputs")))
    sourced = set()
    for i, s in enumerate(spec.sources, start=1):
        if check(f"sources[{i}].input", s.input, "input", ("sources", i - 1, "input")):
            sourced.add(s.input)
        if s.conjugate is not None:
            check(f"sources[{i}].conjugate", s.conjugate, "output", ("sources", i - 1, "conjugate"))
    for port, where in drivers.items():
        if len(where) > 1:
            p.add(" and ".join(w for w, _ in where), f"input {port} is driven more than once", where[-1][1])
    for name, info in infos.items():
        for var, c in info["causality"].items():
            if c == "input" and Port(name, var) not in drivers and Port(name, var) not in sourced:
                p.add(f"units.{name}", f"input {name}.{var} is not connected (no bond, constraint or source drives it)",
                      ("units", name))
    for name, u in spec.units.items():
        for k in u.parameters:
            c = infos[name]["causality"].get(k)
            if c != "parameter":
                if k in infos[name].get("constants", {}):   # a plant parameter of a native build
                    why = (f" ({k} is a constant of this build, {infos[name]['constants'][k]}; set it in "
                           "[build.parameters] to build the FMUs for another value)")
                else:
                    why = f" ({k} is an {c})" if c else ""
                p.add(f"units.{name}.parameters.{k}", f"unit '{name}' has no parameter '{k}'" + why,
                      ("units", name, "parameters", k))
    _unit_parameter_problems(p, spec, infos)
    for port in spec.record:
        if port.var not in infos[port.unit]["causality"]:
            p.add("simulation.record", f"unit '{port.unit}' has no variable '{port.var}'", ("simulation", "record"))
    p.items += fingerprint_problems(spec, infos)
    return p.items


def effective_plant(spec: SystemSpec, infos: dict):
    """PlantParameters formed by the beam and object units (start values + scenario overrides), or None."""

    values, N, acts = {}, None, {}
    for name, info in infos.items():
        starts = dict(info.get("constants", {}))   # native builds declare the plant parameters as constants
        starts.update(info["starts"])
        starts.update(spec.units[name].parameters)
        for k, v in starts.items():
            if k in PARAMETER_INFO:
                values[k] = float(v)
            elif k == "N":
                N = int(v)
            else:
                m = re.fullmatch(r"act_(\d+)_([ab])", k)
                if m:
                    acts.setdefault(int(m.group(1)), {})[m.group(2)] = float(v)
    if set(values) != set(PARAMETER_INFO) or N is None:
        return None
    actuators = tuple((acts[i]["a"], acts[i]["b"]) for i in sorted(acts)) or None
    try:
        return PlantParameters(N=N, actuators=actuators, **values)
    except ValueError:
        return None


def fingerprint_problems(spec: SystemSpec, infos: dict) -> list:
    """The controller must be designed for the plant formed by the beam and object units, or, when the
    scenario declares ``[build.design_parameters]``, for exactly that declared (nominal) plant."""
    out = []
    plant = effective_plant(spec, infos)
    try:
        declared = design_plant(spec)
    except ValueError as exc:
        return [f"build.design_parameters: {exc}"]
    for name, info in infos.items():
        if info.get("model") == "Controller":
            want = info["constants"].get("plant_fingerprint")
            if plant is None:
                out.append(f"units.{name}: the plant (beam and object units) is incomplete or invalid, so the "
                           "controller's design fingerprint cannot be checked")
            elif declared is not None:
                if want != declared.fingerprint():
                    out.append(f"units.{name}: fingerprint mismatch: the controller was designed for plant {want}, "
                               f"but build.design_parameters declares plant {declared.fingerprint()}")
            elif want != plant.fingerprint():
                out.append(f"units.{name}: fingerprint mismatch: the controller was designed for plant {want}, but "
                           f"the beam and object units form plant {plant.fingerprint()} (rebuild the FMUs for "
                           "these parameters)")
    return out
