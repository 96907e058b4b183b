"""The FMU files of a run's units: found where the scenario says, or built from its [build] table.
"""
from __future__ import annotations

import json
import os
import zipfile

from fmpy import read_model_description

from fmus.packaging.build import (DESIGN_DEFAULTS, FMU_SCRIPTS, BuildError, build_fmus, default_fmu_dir,
                                  design_settings, fmu_backend)
from fmus.packaging.files import OutputError
from fmus.packaging.metadata import unit_kind
from fmus.parameters import PlantParameters
from orchestrator.engine.errors import RunFailed
from orchestrator.spec.checks import design_plant
from orchestrator.spec.scenario import SystemSpec
from orchestrator.spec.toml import ScenarioError
from orchestrator.store.files import check_output_dir


class FmuDirConflict(ValueError):
    """An FMU in the FMU folder was built from other inputs; it is not replaced without ``rebuild``."""


def unit_infos(paths: dict) -> dict:
    """unit name -> causality, types, ranges, start values and constants from each FMU's model description.

    ``model`` is the suite's unit kind (``Beam``, ``BeamClamped``, ``Object``, ``Controller``, from
    the model identifier, see :func:`fmus.packaging.metadata.unit_kind`); other FMUs keep their identifier.
    """

    infos = {}
    for name, path in paths.items():
        try:
            md = read_model_description(path)
        except Exception as exc:  # noqa: BLE001 - fmpy raises several kinds for a broken archive
            raise ScenarioError(path, [f"units.{name}.fmu: {path} is not a readable FMU ({exc})"]) from None
        causality, starts, constants, types, ranges = {}, {}, {}, {}, {}
        for v in md.modelVariables:
            causality[v.name] = v.causality
            types[v.name] = v.type
            if v.min is not None or v.max is not None:
                ranges[v.name] = (v.min, v.max)
            if v.causality == "parameter" and v.start is not None:
                starts[v.name] = v.start
            if v.variability == "constant" and v.start is not None:
                constants[v.name] = v.start
        ident = md.coSimulation.modelIdentifier if md.coSimulation else md.modelName
        infos[name] = {"causality": causality, "starts": starts, "constants": constants, "types": types,
                       "ranges": ranges, "model": unit_kind(ident), "model_identifier": ident}
    return infos


# ------------------------------------------------------------------ FMUs
def _build_settings(spec: SystemSpec):

    b = dict(spec.build)
    try:
        params = PlantParameters.from_dict(dict(b.get("parameters", {}), N=b.get("elements", 10)))
    except ValueError as exc:
        raise ScenarioError(spec.path, [f"build: {exc}"]) from None

    design = dict(design_settings(b), order=b.get("order", 4))
    return params, design


def _backend_conflict(fmu_dir: str, names, backend: str):
    """One line when FMUs of ``names`` in ``fmu_dir`` were built with another backend than ``backend``."""

    found = {}
    for name in names:
        path = os.path.join(fmu_dir, f"{name}.fmu")
        if os.path.exists(path):
            b = fmu_backend(path)
            if b is not None and b != backend:
                found.setdefault(b, []).append(f"{name}.fmu")
    if not found:
        return None
    b, files = next(iter(found.items()))
    return (f"--fmu-dir {fmu_dir} holds {b} FMUs ({', '.join(files)}) but the {backend} backend is asked for; "
            f"pass --rebuild to replace them with {backend} builds, or choose another --fmu-dir")


def _fmu_conflicts(fmu_dir: str, names, params, design) -> list:
    """Why existing FMUs in ``fmu_dir`` were not built from these inputs (empty: none would be replaced)."""
    out = []
    for name in names:
        path = os.path.join(fmu_dir, f"{name}.fmu")
        if not os.path.exists(path):
            continue
        try:
            with zipfile.ZipFile(path) as z:
                info = json.loads(z.read("resources/build_info.json"))
        except (OSError, KeyError, ValueError, zipfile.BadZipFile):
            out.append(f"{path} was not built by this suite (no build_info.json)")
            continue
        if json.loads(json.dumps(info.get("parameters"))) != json.loads(json.dumps(params.to_dict())):
            out.append(f"{path} was built for plant {info.get('fingerprint')}, the scenario asks for plant "
                       f"{params.fingerprint()}")
        elif name == "Controller":
            have = info.get("controller", {}).get("design", {})
            # a static feedback has no order (its design records 0 whatever order the [build] table names)
            unused = {"order"} if have.get("synthesis") == design.get("synthesis") == "static" else set()
            diff = [k for k in design if k in have and k != "allow_failed_checks" and k not in unused
                    and have[k] != design[k]]
            if diff:
                out.append(f"{path} has a controller designed with " + ", ".join(
                    f"{k} = {have[k]}" for k in diff) + ", the scenario asks for " + ", ".join(
                    f"{k} = {design[k]}" for k in diff))
    return out


def resolve_fmus(spec: SystemSpec, fmu_dir: str | None = None, build: bool = True, rebuild: bool = False) -> dict:
    """Paths of the scenario's FMUs; the suite's own FMUs are built (or refreshed) first when ``build``.

    An FMU already in the folder that was built from other inputs (another
    plant, another controller design, or not by this suite) is not replaced
    unless ``rebuild``: :class:`FmuDirConflict` names it and the difference.
    """


    params, design = _build_settings(spec)
    backend = str(spec.build.get("backend", "pythonfmu"))
    try:
        ctrl_params = design_plant(spec)  # a controller knowingly designed for another (nominal) plant
    except ValueError as exc:
        raise ScenarioError(spec.path, [f"build.design_parameters: {exc}"]) from None
    if fmu_dir is None:
        default = params == PlantParameters() and ctrl_params is None and design == dict(DESIGN_DEFAULTS, order=4)

        top = default_fmu_dir(backend)
        fmu_dir = top if default else os.path.join(
            top, f"{params.fingerprint()}_r{design['order']}"
            + (f"_c{ctrl_params.fingerprint()}" if ctrl_params is not None else ""))
    paths, ours, problems = {}, [], []
    for name, u in spec.units.items():
        if os.path.dirname(u.fmu):
            paths[name] = os.path.join(spec.base_dir, u.fmu)
        else:
            paths[name] = os.path.join(fmu_dir, u.fmu)
            stem = os.path.splitext(u.fmu)[0]
            if stem in FMU_SCRIPTS:
                ours.append(stem)
    if os.path.lexists(fmu_dir) and not os.path.isdir(fmu_dir):
        raise OutputError(f"--fmu-dir {fmu_dir}: exists and is not a folder")
    if build and ours:
        ours = sorted(set(ours))
        groups = [(params, ours)]
        if ctrl_params is not None and "Controller" in ours:
            groups = [(params, [n for n in ours if n != "Controller"]), (ctrl_params, ["Controller"])]
        mixed = None if rebuild else _backend_conflict(fmu_dir, ours, backend)
        if mixed:
            raise FmuDirConflict(mixed)
        conflicts = [] if rebuild else [c for gp, names in groups for c in _fmu_conflicts(fmu_dir, names, gp, design)]
        if conflicts:
            raise FmuDirConflict(f"--fmu-dir {fmu_dir}: " + "; ".join(conflicts)
                                 + "; pass --rebuild to replace them, or choose another --fmu-dir")
        check_output_dir(fmu_dir, "--fmu-dir", create=True)
        try:
            for group_params, names in groups:
                if names:
                    build_fmus(group_params, out=fmu_dir, names=names, force=rebuild, backend=backend,
                               **design)
        except (BuildError, ValueError) as exc:
            raise RunFailed(f"building the FMUs failed: {exc}") from exc
        except OSError as exc:
            raise OutputError(f"--fmu-dir {fmu_dir}: cannot build the FMUs there: "
                              f"{exc.strerror or exc}") from None
    for name, path in paths.items():
        if not os.path.exists(path):
            problems.append(f"units.{name}.fmu: {path} does not exist")
    if problems:
        raise ScenarioError(spec.path, problems)
    return paths
