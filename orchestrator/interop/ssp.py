"""Export a scenario as an SSP 1.0 archive that libcosim (and other SSP importers) can run.

Importers such as libcosim cannot enforce the clamp constraint, so the export
replaces the ``Beam.fmu`` unit that carries the clamp by ``BeamClamped.fmu``
(the clamp inside the unit, reactions as outputs): :func:`to_clamped`. Each
power bond becomes two connections; its sign, and a constant or t = 0 step
source on a bonded input, become an ``ssc:LinearTransformation`` (factor,
offset). Sources on inputs without a bond, and unit parameters, become inline
``ssd:ParameterBindings``. Time-varying sources cannot be expressed and are
reported.

The default experiment carries the communication step for libcosim's
fixed-step algorithm (an ``osp:FixedStepAlgorithm`` annotation, which
``CosimExecution.from_ssp_file(path)`` honours when no step is given). That
algorithm is a Jacobi scheme: every unit steps with the inputs from the previous
communication point (our ``--algorithm jacobi`` on the same constraint-free
system reproduces it to 1e-8, tests/integration/test_coupling.py). It is only
stable and accurate for small enough steps, so the export's default step is the
one the suite's tests check with libcosim for the shipped scenario
(:data:`VERIFIED_FIXED_STEPS`, measured against the exact monolithic solution),
else the scenario's step with a warning: see :func:`fixed_step_for`.

"Verified" is said only for what a verification covered: ``--verify`` runs the
exported system as libcosim computes it, under the energy watchdog, and records
the scenario file's SHA-256, every FMU's build hash, the step, the stop time and
the algorithm in ``ssp-verifications.json`` beside the FMUs; a later export is
"verified" only when all of these are the same (:func:`verification_key`), and
anything else (another controller order, another stop time, another build)
prints "not verified: run with --verify".
"""
from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import os
import shutil
import sys
import tempfile
import zipfile
from xml.etree.ElementTree import Element, SubElement, tostring

from fmus.packaging.build import BUILD_HASH_SUFFIX
from fmus.packaging.files import open_nofollow
from fmus.parameters import PlantParameters
from orchestrator.engine.master import RunFailed, RunInterrupted, run_system
from orchestrator.engine.units import unit_infos
from orchestrator.spec.checks import effective_plant
from orchestrator.spec.scenario import SystemSpec
from orchestrator.spec.settings import WatchdogSettings
from orchestrator.spec.toml import ScenarioError

NS = {
    "xmlns:ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "xmlns:ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "xmlns:ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
    "xmlns:osp": "http://opensimulationplatform.com/SSP/OSPAnnotations",
}


#: Fixed communication steps verified for libcosim's fixed-step (Jacobi) algorithm on the shipped
#: scenarios (default plant, N = 10, order-4 controller): scenario name -> (step in s, max deviation of
#: object.q_2 from the exact monolithic solution over the whole scenario in rad, the tolerance the test
#: asserts in rad). How the steps were chosen: docs/coupling.md.
VERIFIED_FIXED_STEPS = {
    "closed_loop_step": (0.0025, 1.6e-4, 5e-4),   # 4.1e-4 rad with the earlier default controller
}


def fixed_step_for(spec: SystemSpec, step_size: float | None = None, default_plant: bool = True):
    """The communication step to export and a warning (None when the step is verified).

    ``step_size`` given: used as is (warned about unless it is at most the verified step).
    Otherwise the verified step of the scenario, else the scenario's own step with a warning.
    """
    known = VERIFIED_FIXED_STEPS.get(spec.name) if default_plant else None
    h = float(step_size) if step_size is not None else (known[0] if known else float(spec.step_size))
    if known and h <= known[0] * (1 + 1e-12):
        return h, None
    why = (f"the verified step for {spec.name!r} is {known[0]:g} s" if known else
           "no step is verified for this scenario and plant")
    return h, (f"warning: the SSP's default experiment uses libcosim's fixed-step algorithm with h = {h:g} s, which "
               f"the suite has not verified ({why}); explicit fixed-step coupling is a Jacobi scheme and can diverge "
               f"silently at too large a step (check with: python -m orchestrator run {spec.path} --algorithm jacobi "
               f"--step-size {h:g}, whose energy watchdog detects it, or export with --verify)")


def to_clamped(spec: SystemSpec) -> SystemSpec:
    """The same system with the clamp inside the beam unit (BeamClamped.fmu) instead of a master constraint."""
    problems = []
    clamped_units = set()
    for c in spec.constraints:
        unit = c.inputs[0].unit
        if (spec.units[unit].fmu != "Beam.fmu" or sorted(p.var for p in c.inputs) != ["F_a", "T_a"]
                or sorted(p.var for p in c.outputs) != ["v_a", "w_a"] or any(v != 0 for v in c.values)):
            problems.append(f"constraint '{c.name}': only the clamp of a Beam.fmu unit (v_a = w_a = 0 by F_a, T_a) "
                            "can be moved into a unit (BeamClamped.fmu)")
        clamped_units.add(unit)
    if problems:
        raise ScenarioError(spec.path, problems)
    units = {n: dataclasses.replace(u, fmu="BeamClamped.fmu") if n in clamped_units else u
             for n, u in spec.units.items()}
    record = [p for p in spec.record if not (p.unit in clamped_units and p.var in ("v_a", "w_a"))]
    return dataclasses.replace(spec, units=units, constraints=[], record=record)


def _linear_offset(spec, port, problems):
    srcs = [s for s in spec.sources if s.input == port]
    total = 0.0
    for s in srcs:
        if s.kind == "constant" or (s.kind == "step" and s.start <= 0.0):
            total += s.value
        else:
            problems.append(f"source on {port} ({s.kind}, start {s.start}) cannot be expressed in SSP "
                            "(only constants and steps at t = 0)")
    return total


def export_ssp(spec: SystemSpec, paths: dict, out_file: str, step_size: float | None = None) -> str:
    """Write ``out_file`` (an .ssp zip with SystemStructure.ssd and resources/*.fmu) for a constraint-free spec.

    ``step_size``: the default experiment's fixed step for libcosim (osp:FixedStepAlgorithm
    annotation); None writes no step (the importer must choose one).
    """

    if spec.constraints:
        spec = to_clamped(spec)
    infos = unit_infos(paths)
    problems = []
    root = Element("ssd:SystemStructureDescription", dict(NS, version="1.0", name=spec.name))
    system = SubElement(root, "ssd:System", {"name": spec.name})
    elements = SubElement(system, "ssd:Elements")
    bonded = {b.a_in for b in spec.bonds} | {b.b_in for b in spec.bonds}
    for name, u in spec.units.items():
        comp = SubElement(elements, "ssd:Component", {"name": name, "source": f"resources/{os.path.basename(paths[name])}",
                                                      "type": "application/x-fmu-sharedlibrary"})
        conns = SubElement(comp, "ssd:Connectors")
        for var, c in infos[name]["causality"].items():
            if c in ("input", "output"):
                SubElement(SubElement(conns, "ssd:Connector", {"name": var, "kind": c}), "ssc:Real")
        values = dict(u.parameters)
        for s in spec.sources:
            if s.input.unit == name and s.input not in bonded:
                values[s.input.var] = values.get(s.input.var, 0.0) + _linear_offset(spec, s.input, problems)
        if values:
            pv = SubElement(SubElement(SubElement(comp, "ssd:ParameterBindings"), "ssd:ParameterBinding"),
                            "ssd:ParameterValues")
            params = SubElement(SubElement(pv, "ssv:ParameterSet", {"version": "1.0", "name": f"{name}_values"}),
                                "ssv:Parameters")
            for k, v in values.items():
                integer = k == "N"  # the only Integer parameter of the suite's units
                SubElement(SubElement(params, "ssv:Parameter", {"name": k}), "ssv:Integer" if integer else "ssv:Real",
                           {"value": repr(int(v) if integer else float(v))})
    connections = SubElement(system, "ssd:Connections")
    for b in spec.bonds:
        for (src, dst, factor) in ((b.b_out, b.a_in, b.sign), (b.a_out, b.b_in, -b.sign)):
            c = SubElement(connections, "ssd:Connection", {"startElement": src.unit, "startConnector": src.var,
                                                           "endElement": dst.unit, "endConnector": dst.var})
            offset = _linear_offset(spec, dst, problems)
            if factor != 1.0 or offset != 0.0:
                SubElement(c, "ssc:LinearTransformation", {"factor": repr(float(factor)), "offset": repr(float(offset))})
    exp = SubElement(root, "ssd:DefaultExperiment", {"startTime": "0", "stopTime": repr(float(spec.stop_time))})
    if step_size is not None:
        ann = SubElement(SubElement(exp, "ssd:Annotations"), "ssc:Annotation", {"type": "com.opensimulationplatform"})
        SubElement(SubElement(ann, "osp:Algorithm"), "osp:FixedStepAlgorithm", {"baseStepSize": repr(float(step_size))})
    if problems:
        raise ScenarioError(spec.path, problems)

    os.makedirs(os.path.dirname(os.path.abspath(out_file)), exist_ok=True)
    tmp = f"{out_file}.tmp"
    if os.path.islink(tmp):
        os.unlink(tmp)
    try:   # written beside, then renamed: never through a symbolic link, never a half-written archive
        with os.fdopen(open_nofollow(tmp), "wb") as f, zipfile.ZipFile(f, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr("SystemStructure.ssd", b'<?xml version="1.0" encoding="UTF-8"?>\n' + tostring(root))
            for name, path in paths.items():
                z.write(path, f"resources/{os.path.basename(path)}")
    except OSError as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise OSError(exc.errno, exc.strerror, out_file) from None
    os.replace(tmp, out_file)
    return out_file


#: beside the FMUs: the verifications ``export-ssp --verify`` passed, each with exactly what it covered
VERIFICATIONS_FILE = "ssp-verifications.json"

#: what ``--verify`` runs: the coupling libcosim's fixed-step algorithm computes
VERIFY_ALGORITHM = "jacobi (libcosim fixed-step)"


def verification_key(spec: SystemSpec, paths: dict, h: float):
    """What a verification of this export covers: the scenario file (SHA-256), the build hash of every
    FMU, the fixed step, the stop time and the algorithm. None when an FMU has no ``.build-hash``
    (not built by this suite: nothing could be recorded for it)."""


    builds = {}
    for name, path in sorted(paths.items()):
        try:
            with open(str(path) + BUILD_HASH_SUFFIX) as f:
                builds[name] = f.read().strip()
        except OSError:
            return None
    try:
        with open(spec.path, "rb") as f:
            scenario = hashlib.sha256(f.read()).hexdigest()
    except (OSError, TypeError):
        return None
    return {"scenario": spec.name, "scenario_sha256": scenario, "builds": builds, "step_size": float(h),
            "stop_time": float(spec.stop_time), "algorithm": VERIFY_ALGORITHM}


def _records_path(paths: dict) -> str:
    return os.path.join(os.path.dirname(os.path.abspath(next(iter(paths.values())))), VERIFICATIONS_FILE)


def _read_records(path: str) -> list:

    try:
        with open(path) as f:
            data = json.load(f)
        return data if isinstance(data, list) else []
    except (OSError, ValueError):
        return []


def find_verification(paths: dict, key):
    """The recorded verification whose coverage is exactly ``key`` (:func:`verification_key`), or None."""
    if key is None:
        return None
    for rec in _read_records(_records_path(paths)):
        if isinstance(rec, dict) and rec.get("covers") == key:
            return rec
    return None


def record_verification(paths: dict, key, result: dict) -> str:
    """Add a passed verification to ``ssp-verifications.json`` beside the FMUs (written atomically)."""

    path = _records_path(paths)
    records = [r for r in _read_records(path) if not (isinstance(r, dict) and r.get("covers") == key)]
    records.append({"covers": key, "result": result,
                    "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")})
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(records, f, indent=1)
    os.replace(tmp, path)
    return path


def verification_coverage(key) -> str:
    return (f"scenario {key['scenario']} (file SHA-256 {key['scenario_sha256'][:12]}), builds "
            + ", ".join(f"{n} {b[:12]}" for n, b in key["builds"].items())
            + f", fixed step {key['step_size']:g} s, 0 .. {key['stop_time']:g} s, {key['algorithm']}")


def is_default_plant(spec, paths) -> bool:
    """True when the scenario's beam and object form the default plant (the one the verified steps are for)."""


    infos = unit_infos(paths)
    try:
        plant = effective_plant(spec, {n: i for n, i in infos.items() if i["model"] in ("BeamClamped", "Beam", "Object")})
    except KeyError:
        return False
    return plant is not None and plant == PlantParameters()


def verify_fixed_step(spec, paths, h, out_dir=None):
    """Run the exported system with a fixed-step Jacobi coupling (what libcosim computes) and the energy watchdog.

    Prints the energy created by the coupling and the watchdog's verdict. Returns the figures
    (``energy_created``, ``energy_scale``, ``watchdog``) when trustworthy, else None.
    """


    own = out_dir is None
    out_dir = out_dir or tempfile.mkdtemp(prefix="ssp_verify_")
    try:
        r = run_system(spec, out_dir, algorithm="jacobi", step_size=h, progress=False, paths=paths,
                       watchdog=WatchdogSettings("stop"))
    except RunInterrupted:     # a signal: the caller exits 128 + N, no verdict
        raise
    except RunFailed as exc:
        print(f"verification FAILED: fixed-step coupling at h = {h:g} s is not trustworthy: {exc}", file=sys.stderr)
        return None
    finally:
        if own:
            shutil.rmtree(out_dir, ignore_errors=True)
    w = r.energy["watchdog"]
    print(f"  verification: fixed step {h:g} s over 0 .. {spec.stop_time:g} s: energy created by the coupling "
          f"{r.energy['bond_residual_sum']:.3e} J (energy scale {r.energy['energy_scale']:.3e} J), watchdog {w['status']}")
    if w["trustworthy"] is False:
        print(f"verification FAILED: the energy watchdog flagged the fixed-step coupling at h = {h:g} s", file=sys.stderr)
        return None
    return {"energy_created": r.energy["bond_residual_sum"], "energy_scale": r.energy["energy_scale"],
            "watchdog": w["status"]}
