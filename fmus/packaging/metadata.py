"""FMU metadata shared by every backend: SI units, default experiment, log categories, documentation.

The pythonfmu slaves (``fmus/*/*_slave.py``) declare the variables: names, value
references, causality, units and descriptions. :func:`finalize_model_description`
completes the model description they produce with what an FMI importer needs
to convert and check units and to run the unit as shipped:

* ``<UnitDefinitions>`` with a ``<BaseUnit>`` (SI exponents ``kg, m, s, A, K,
  mol, cd, rad``) for every unit used, from :data:`SI_UNITS`;
* ``<DefaultExperiment>`` equal to the shipped closed-loop scenario
  (``scenarios/closed_loop_step.toml``: stop time and step size);
* ``<LogCategories>`` named after the status of the messages logged under them
  (a refused doStep returns ``fmi2Discard`` and logs under ``logStatusDiscard``).

:func:`documentation_html` writes the FMU's ``documentation/index.html`` from
the final model description and the build info (ports, units, signs,
parameters with ranges, plant fingerprint); :func:`license_text` is the
repository's licence, shipped as ``documentation/licenses/LICENSE.txt`` (the
place FMI 2.0.2+ names for licences). A native backend derives its model
description from the same functions, so both backends carry identical metadata.
"""
from __future__ import annotations

import html
import json
import re
import tomllib
from importlib.metadata import distribution
from pathlib import Path
from xml.dom.minidom import parseString
from xml.etree import ElementTree as ET

import numpy as np

import fmus
from fmus.parameters import DEFAULT_EXPERIMENT, PARAMETER_INFO

__all__ = ["MetadataError", "SI_UNITS", "LOG_CATEGORIES", "MODEL_IDENTIFIERS", "default_experiment",
           "finalize_model_description", "documentation_html", "license_text", "unit_in_description", "unit_kind",
           "probe_dependencies", "set_model_structure", "read_model_structure"]

ROOT = Path(fmus.__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "closed_loop_step.toml"

#: FMU file stem -> FMI model identifier (the name of the binary; specific to the suite)
MODEL_IDENTIFIERS = {
    "Beam": "TimoshenkoBeam",
    "BeamClamped": "TimoshenkoBeamClamped",
    "Object": "TimoshenkoObject",
    "Controller": "TimoshenkoController",
}

def unit_kind(model_identifier: str) -> str:
    """The suite's unit kind (FMU file stem) of a model identifier: ``TimoshenkoBeam`` -> ``Beam``.

    Identifiers of older builds (``Beam``, ``Object``, ...) and foreign FMUs are returned unchanged.
    """
    for kind, ident in MODEL_IDENTIFIERS.items():
        if ident == model_identifier:
            return kind
    return model_identifier


_BASE = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")

#: unit name -> (SI exponents, what it measures here). Names follow the FMI/Modelica
#: convention: "." multiplies, "/" divides everything after it, a digit is a power.
SI_UNITS = {
    "J": ({"kg": 1, "m": 2, "s": -2}, "energy"),
    "N": ({"kg": 1, "m": 1, "s": -2}, "force; shear stiffness"),
    "N.m": ({"kg": 1, "m": 2, "s": -2}, "torque, bending moment"),
    "N.m/m": ({"kg": 1, "m": 1, "s": -2}, "distributed torque (torque per unit length)"),
    "N.m2": ({"kg": 1, "m": 3, "s": -2}, "bending stiffness"),
    "m.rad/s": ({"m": 1, "s": -1, "rad": 1}, "integral of an angular velocity over a length"),
    "m": ({"m": 1}, "length, displacement"),
    "m/s": ({"m": 1, "s": -1}, "velocity"),
    "rad": ({"rad": 1}, "angle"),
    "rad/s": ({"rad": 1, "s": -1}, "angular velocity"),
    "kg": ({"kg": 1}, "mass"),
    "kg/m": ({"kg": 1, "m": -1}, "mass per unit length"),
    "kg.m": ({"kg": 1, "m": 1}, "rotational inertia per unit length"),
    "kg.m2": ({"kg": 1, "m": 2}, "moment of inertia"),
    "kg.m/s": ({"kg": 1, "m": 1, "s": -1}, "momentum"),
    "kg.m2/s": ({"kg": 1, "m": 2, "s": -1}, "angular momentum"),
    "N/m": ({"kg": 1, "s": -2}, "translational stiffness"),
    "N.m/rad": ({"kg": 1, "m": 2, "s": -2, "rad": -1}, "rotational stiffness"),
    "N.s/m": ({"kg": 1, "s": -1}, "translational damping"),
    "s": ({"s": 1}, "time (Kelvin-Voigt retardation time)"),
    "N.m.s/rad": ({"kg": 1, "m": 2, "s": -1, "rad": -1}, "rotational damping"),
    "1": ({}, "dimensionless ratio (actuator gain)"),
}

#: log category -> description; every message is logged under logStatus<its status>
LOG_CATEGORIES = {
    "logStatusWarning": "messages with status fmi2Warning",
    "logStatusDiscard": "messages with status fmi2Discard: why a doStep was refused (bad input, non-finite "
                        "result, wrong call sequence, invalid parameters); the unit's state is unchanged",
    "logStatusError": "messages with status fmi2Error: a call the unit refused without failing it (fmi2Set* on "
                      "an output, a constant or a fixed parameter after initialisation, a foreign fmi2SetFMUstate, "
                      "invalid parameters at fmi2ExitInitializationMode) had no effect and the next doStep is "
                      "refused; what the host lacks when fmi2Instantiate returns NULL; an unexpected exception in "
                      "the unit (that call returns fmi2Error)",
    "logStatusFatal": "messages with status fmi2Fatal (not used: an unexpected exception returns fmi2Error)",
    "logAll": "all messages",
}


class MetadataError(ValueError):
    """A model description uses a unit without SI definition, or a description disagrees with its unit."""


def default_experiment() -> dict:
    """startTime, stopTime, stepSize of the shipped closed-loop scenario (the slaves' constant if absent)."""
    start, stop, step = DEFAULT_EXPERIMENT
    if SCENARIO.exists():
        with open(SCENARIO, "rb") as f:
            sim = tomllib.load(f).get("simulation", {})
        stop, step = float(sim.get("stop_time", stop)), float(sim.get("step_size", step))
    return {"startTime": repr(float(start)), "stopTime": repr(float(stop)), "stepSize": repr(float(step))}


def unit_in_description(description: str):
    """The unit a description states in brackets (``"... [N.m/m]; ..."`` -> ``"N.m/m"``), or None."""
    found = re.findall(r"\[([A-Za-z0-9./]+)\]", description or "")
    return found[0] if len(set(found)) == 1 else (None if not found else tuple(found))


def finalize_model_description(xml_text: str | bytes, unit_name: str, build_info: dict) -> str:
    """Complete a slave's model description (see the module docstring).

    Parameters
    ----------
    xml_text : str or bytes
        The ``modelDescription.xml`` produced by the pythonfmu build of the unit.
    unit_name : str
        The FMU's file stem (``Beam``, ``BeamClamped``, ``Object``, ``Controller``).
    build_info : dict
        The FMU's ``build_info.json`` (parameters, fingerprint, controller).

    Returns
    -------
    str
        The final model description (UTF-8 XML text).

    Raises
    ------
    MetadataError
        A variable uses a unit that :data:`SI_UNITS` does not define, a Real variable's
        description states another unit than its ``unit`` attribute, or the model
        identifier is not the suite's for ``unit_name``.
    """
    root = ET.fromstring(xml_text)
    problems = []
    cs = root.find("CoSimulation")
    expected = MODEL_IDENTIFIERS.get(unit_name)
    if cs is None or (expected and cs.get("modelIdentifier") != expected):
        problems.append(f"modelIdentifier {None if cs is None else cs.get('modelIdentifier')!r} is not {expected!r}")
    used = []
    for sv in root.iter("ScalarVariable"):
        real = sv.find("Real")
        unit = real.get("unit") if real is not None else None
        stated = unit_in_description(sv.get("description", ""))
        if unit is not None:
            if unit not in SI_UNITS:
                problems.append(f"{sv.get('name')}: unit {unit!r} has no SI definition")
            if unit not in used:
                used.append(unit)
        if stated != unit and not (unit is None and stated is None):
            problems.append(f"{sv.get('name')}: unit {unit!r} but the description states {stated!r}")
    if problems:
        raise MetadataError(f"{unit_name}: " + "; ".join(problems))

    children = list(root)
    pos = children.index(cs) + 1
    for tag in ("UnitDefinitions", "TypeDefinitions", "LogCategories", "DefaultExperiment"):
        old = root.find(tag)
        if old is not None:
            root.remove(old)
    ud = ET.Element("UnitDefinitions")
    for name in sorted(used):
        u = ET.SubElement(ud, "Unit", {"name": name})
        exps, _ = SI_UNITS[name]
        ET.SubElement(u, "BaseUnit", {k: str(exps[k]) for k in _BASE if exps.get(k)})
    cats = ET.Element("LogCategories")
    for name, desc in LOG_CATEGORIES.items():
        ET.SubElement(cats, "Category", {"name": name, "description": desc})
    de = ET.Element("DefaultExperiment", default_experiment())
    # FMI 2.0 order: CoSimulation, UnitDefinitions, TypeDefinitions, LogCategories, DefaultExperiment, ...
    for i, el in enumerate([e for e in (ud if used else None, cats, de) if e is not None]):
        root.insert(pos + i, el)
    for el in root.iter():  # drop the old pretty-printing before printing again
        if el.text is not None and not el.text.strip():
            el.text = None
        el.tail = None
    text = ET.tostring(root, encoding="unicode")
    return parseString(text).toprettyxml(indent="  ", encoding="UTF-8").decode("utf-8")


def license_text() -> str:
    """The repository's licence (LICENSE at the root, or the installed distribution's copy)."""
    path = ROOT / "LICENSE"
    if path.exists():
        return path.read_text()
    try:
        dist = distribution("timoshenko-ph-cosim")
        for f in dist.files or ():
            if f.name in ("LICENSE", "LICENSE.txt"):
                return f.read_text()
    except Exception:  # noqa: BLE001 - reported below
        pass
    raise MetadataError(f"licence text not found ({path} is missing)")


# --------------------------------------------------------------------------- documentation
_CSS = ("body{font-family:sans-serif;max-width:70em;margin:2em auto;line-height:1.4}"
        "table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #bbb;padding:0.2em 0.5em;"
        "text-align:left;vertical-align:top}th{background:#eee}code{background:#f4f4f4}")

_ABOUT = {
    "Beam": "The discretised Timoshenko beam with free boundary ports: the importer enforces the clamp at side a "
            "(choose F_a, T_a so that v_a = w_a = 0).",
    "BeamClamped": "The discretised Timoshenko beam with the clamp v_a = w_a = 0 applied inside (a constraint with "
                   "Lagrange multipliers); the reactions F_a, T_a are outputs. For importers that cannot enforce "
                   "the clamp.",
    "Object": "The manipulated object at the beam's tip: a mass-spring-damper in translation and rotation.",
    "Controller": "The reduced-order passive LQG controller (Q-conjugated LQG balancing plus effort-constraint "
                  "reduction) as a port-Hamiltonian system (Jc, Rc, Qc, Bc).",
}


def _children(el):
    return [] if el is None else list(el)


def _table(header, rows):
    h = "".join(f"<th>{html.escape(c)}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def _host_needs(env) -> str:
    """The "what a host needs" paragraph of a pythonfmu-backend FMU (``env``: the recorded environment)."""
    e = html.escape
    if not env:
        return ""
    lib = (f"its shared library <code>{e(env['libpython'])}</code> (else <code>{e(env['soname'])}</code> from the "
           "loader's search path)" if env.get("libpython") else
           "no shared libpython (a statically linked interpreter): the FMU loads only into a Python host process")
    return f"""<h2>What a host needs</h2>
<ul>
<li>Linux x86-64 (the binary <code>binaries/linux64</code> is the suite's C runtime,
<code>sources/python_unit.c</code>: libc and libdl only).</li>
<li><b>CPython {e(env['version'])}</b>: the interpreter this FMU was built with, <code>{e(env['executable'])}</code>, and
{lib}. At <code>fmi2Instantiate</code> the FMU loads it itself (no <code>LD_PRELOAD</code>, no <code>PATH</code>
order, no environment variable), starts it with that executable as program name and puts the recorded
<code>sys.path</code> (<code>resources/fmu_runtime.txt</code>) first. In a host process that already runs Python (fmpy,
a Python tool) the host's interpreter is used: it must be CPython {e(env['version'])}.</li>
<li><b>numpy and scipy</b> importable by that interpreter (the environment recorded in
<code>resources/fmu_runtime.txt</code>). The unit's own code (the <code>fmus</code> package) and pythonfmu's slave API
are inside the FMU (<code>resources/</code>).</li>
<li>Anything missing: <code>fmi2Instantiate</code> returns NULL after one line through the logger callback
(category <code>logStatusError</code>) naming what is missing (the library, the interpreter version, the package and
the interpreter that could not import it).</li>
<li>Exit: the runtime registers no finaliser; an interpreter it started is left to the process exit.</li>
</ul>"""


def documentation_html(xml_text: str | bytes, unit_name: str, build_info: dict, env: dict | None = None) -> str:
    """``documentation/index.html`` of an FMU, from its final model description, build info and the
    recorded Python environment (:func:`fmus.packaging.build.python_environment`) it needs."""
    root = ET.fromstring(xml_text)
    e = html.escape
    ident = root.find("CoSimulation").get("modelIdentifier")
    variables = list(root.iter("ScalarVariable"))

    def rows(causality):
        out = []
        for sv in variables:
            if sv.get("causality") != causality:
                continue
            typ = next(iter(sv))
            out.append([f"<code>{e(sv.get('name'))}</code>", e(sv.get("valueReference")), e(typ.tag),
                        e(typ.get("unit", "")), e(typ.get("start", "")), e(typ.get("min", "")),
                        e(sv.get("description", ""))])
        return out

    header = ["name", "value reference", "type", "unit", "start", "min", "description"]
    units = [[f"<code>{e(u.get('name'))}</code>",
              e(" ".join(f"{k}^{v}" if v != "1" else k for k, v in u.find("BaseUnit").attrib.items())),
              e(SI_UNITS.get(u.get("name"), ({}, ""))[1])]
             for u in _children(root.find("UnitDefinitions"))]
    constants = [[f"<code>{e(sv.get('name'))}</code>", f"<code>{e(next(iter(sv)).get('start', ''))}</code>",
                  e(sv.get("description", ""))] for sv in variables if sv.get("variability") == "constant"]
    de = root.find("DefaultExperiment").attrib
    plant = build_info.get("parameters", {})
    plant_rows = [[f"<code>{e(k)}</code>", e(json.dumps(v))] for k, v in sorted(plant.items())]
    design = (build_info.get("controller") or {}).get("design")
    design_html = ""
    if design:
        design_html = ("<h2>Controller design</h2><pre>" + e(json.dumps(design, indent=1, sort_keys=True))
                       + "</pre>")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{e(ident)}</title><style>{_CSS}</style></head><body>
<h1>{e(ident)} <small>({e(unit_name)}.fmu)</small></h1>
<p>{e(root.get("description", ""))}. {e(_ABOUT.get(unit_name, ""))}</p>
<p>FMI {e(root.get("fmiVersion"))} co-simulation, generated by {e(root.get("generationTool", ""))} on
{e(root.get("generationDateAndTime", ""))}; version {e(root.get("version", ""))}; licence
<a href="licenses/LICENSE.txt">{e(root.get("license", ""))}</a>.</p>
{_host_needs(env)}
<p><b>Plant fingerprint of this build: <code>{e(str(build_info.get("fingerprint", "")))}</code></b>
(SHA-256 prefix of the plant parameters below; the string constant <code>plant_fingerprint</code> reports it
at run time, and <code>fmi2SetFMUstate</code> refuses states of units built for another plant).</p>

<h2>Sign convention</h2>
<p>Every port is a pair of power-conjugate variables, and <b>power into the unit is positive</b>: the power
flowing into the unit through a port is the product input &times; collocated output as stated in each
variable's description (at side a of the beam: <code>-(F_a v_a + T_a w_a)</code>). The energy outputs close
the balance <code>H - H(0) = E_in - E_diss</code> to rounding; no output depends directly on an input
(no direct feedthrough).</p>

<h2>Inputs</h2>{_table(header, rows("input"))}
<h2>Outputs</h2>{_table(header, rows("output"))}
<h2>Parameters</h2>
<p>Settable before <code>fmi2ExitInitializationMode</code>; the range of each is in its description. Invalid
values are reported in the log at initialisation and every doStep is then refused.</p>
{_table(header, rows("parameter"))}
<h2>Constants</h2>{_table(["name", "value", "description"], constants)}
<h2>Units</h2>{_table(["unit", "SI base units", "quantity"], units)}
<h2>Plant parameters of this build</h2>{_table(["parameter", "value"], plant_rows)}
{design_html}
<h2>Default experiment</h2>
<p>start {e(de.get("startTime", ""))} s, stop {e(de.get("stopTime", ""))} s, step {e(de.get("stepSize", ""))} s
(the shipped closed-loop scenario).</p>

<h2>Behaviour on bad input and wrong calls</h2>
<ul>
<li><code>fmi2DoStep</code> returns <code>fmi2Discard</code>, logged under <code>logStatusDiscard</code> with a
message naming the variable and value, and leaves the state untouched when: an input is not finite; the step
size is not a finite number &gt; 0; the step does not start at the unit's time; the step would make the state,
an energy or an output non-finite (the message names the input of largest magnitude); the parameters were
invalid at initialisation; the call comes before <code>fmi2ExitInitializationMode</code> or after
<code>fmi2Terminate</code>.</li>
<li>The unit's slave (pythonfmu's slave API) does not fail <code>fmi2Set*</code>, <code>fmi2SetFMUstate</code>
or the mode transitions (an unexpected exception in the unit becomes <code>fmi2Error</code> with its text logged).
Such a call on an output, a
constant, an unknown value reference, a fixed parameter after initialisation, anything after terminate, or
<code>fmi2SetFMUstate</code> with a state of another unit kind, plant or build, therefore returns
<code>fmi2OK</code> but has <b>no effect</b>; it logs an error (<code>logStatusError</code>) and the next
<code>fmi2DoStep</code> returns <code>fmi2Discard</code> with the same reason.</li>
<li>Rollback: <code>fmi2GetFMUstate</code>/<code>fmi2SetFMUstate</code> and state serialisation reproduce the
outputs bit for bit.</li>
</ul>
</body></html>
"""


# --------------------------------------------------------------------------- model structure
def _perturbed(value, up: bool = False):
    """A nearby value of a parameter or input (a different float or integer of the same type)."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    return value * (1.0 + (1e-3 if up else -1e-3)) if value != 0.0 else 1e-3


def probe_dependencies(make_slave) -> tuple:
    """The true ``<Outputs>`` and ``<InitialUnknowns>`` dependencies of a unit, probed on the model itself.

    ``make_slave()`` returns a fresh, instantiated slave of the unit (the class the FMU runs, with the
    FMU's build info). From one base point (every initial-condition parameter and input at a random
    non-zero value, the plant as built) each known -- every parameter and input -- is perturbed in
    turn (by 1e-3 relative) in a fresh slave; an output depends on the known whose perturbation changes
    its value beyond rounding (:func:`changed`)

    * at the end of initialisation (``InitialUnknowns``), or
    * when the known is set in step mode without a step (``Outputs``: direct feedthrough).

    Returns
    -------
    (outputs, initial) : tuple of dict
        output name -> sorted list of the names it depends on.
    """

    probe = make_slave()
    outputs = list(probe._outputs)
    knowns = [n for n in probe._parameters] + list(probe._inputs)
    ics = [p for p in probe._parameters if isinstance(getattr(probe, p), float) and not _is_plant_parameter(p)]
    rng = np.random.default_rng(17)
    base = {n: 0.5 + float(rng.random()) for n in ics + list(probe._inputs)}
    base = {n: v * 1e-3 if n in ics else v for n, v in base.items()}   # small initial shapes: valid states

    def initial(perturb=None, up=False):
        s = make_slave()
        for n, v in base.items():
            setattr(s, n, v)
        if perturb is not None:
            setattr(s, perturb, _perturbed(getattr(s, perturb), up))
        s.enter_initialization_mode()
        s.exit_initialization_mode()
        if s._init_error:
            if perturb is not None and not up:   # e.g. L below the end of the last actuator: perturb upwards
                return initial(perturb, up=True)
            raise MetadataError(f"{probe.modelName}: the model does not initialise at the probe point "
                                f"(perturbing {perturb}): {s._init_error}")
        return s, [float(getattr(s, o)) for o in outputs]

    s0, y0 = initial()
    init_deps = {o: [] for o in outputs}
    for k in knowns:
        _, y = initial(k)
        for o, a, b in zip(outputs, y0, y):
            if changed(a, b):
                init_deps[o].append(k)
    out_deps = {o: [] for o in outputs}
    for k in probe._inputs:
        s, y = initial()
        setattr(s, k, _perturbed(getattr(s, k)))   # set in step mode (fmi2SetReal), no step
        for o, a in zip(outputs, y):
            if changed(a, float(getattr(s, o))):
                out_deps[o].append(k)
    return out_deps, init_deps


def changed(a: float, b: float, rtol: float = 1e-9) -> bool:
    """A perturbation (relative 1e-3) moved the value: beyond rounding (a change from exactly 0 always counts)."""
    return abs(a - b) > rtol * max(abs(a), abs(b))


def _is_plant_parameter(name: str) -> bool:

    return name in PARAMETER_INFO or name == "N" or re.fullmatch(r"act_\d+_[ab]", name) is not None


def set_model_structure(root, outputs: dict, initial: dict) -> None:
    """Replace ``<ModelStructure>`` of model description ``root`` (ElementTree) with these dependencies
    (output name -> names of the inputs and parameters it depends on; indices are 1-based positions in
    ``<ModelVariables>``). A dependency on a variable that is not an input or parameter is dropped."""
    svs = list(root.find("ModelVariables"))
    index = {sv.get("name"): i for i, sv in enumerate(svs, start=1)}
    known = {sv.get("name") for sv in svs if sv.get("causality") in ("input", "parameter")}
    old = root.find("ModelStructure")
    if old is not None:
        root.remove(old)
    ms = ET.SubElement(root, "ModelStructure")
    for tag, deps in (("Outputs", outputs), ("InitialUnknowns", initial)):
        el = ET.SubElement(ms, tag)
        for name in sorted(deps, key=index.get):
            ids = sorted(index[d] for d in deps[name] if d in known)
            ET.SubElement(el, "Unknown", {"index": str(index[name]), "dependencies": " ".join(map(str, ids))})


def read_model_structure(xml_text) -> tuple:
    """(outputs, initial): output name -> list of names it depends on, or None for "depends on all"
    (no ``dependencies`` attribute), read from the XML itself (fmpy maps both to an empty list)."""
    root = ET.fromstring(xml_text)
    svs = list(root.find("ModelVariables"))
    out = []
    for tag in ("Outputs", "InitialUnknowns"):
        d = {}
        for u in root.find("ModelStructure").find(tag) if root.find("ModelStructure").find(tag) is not None else ():
            name = svs[int(u.get("index")) - 1].get("name")
            deps = u.get("dependencies")
            d[name] = None if deps is None else [svs[int(i) - 1].get("name") for i in deps.split()]
        out.append(d)
    return tuple(out)
