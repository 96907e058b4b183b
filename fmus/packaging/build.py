"""Build the suite's FMUs with pythonfmu (``python -m orchestrator build``).

Each FMU bundles the whole :mod:`fmus` package in its resources and a
``build_info.json`` with the plant parameters and their fingerprint; the
controller FMU also carries the reduced controller designed for exactly those
parameters. Its binary is the suite's C runtime (``fmus/pyruntime/python_unit.c``,
compiled here; pythonfmu's export library is not shipped), which loads the
interpreter recorded in ``resources/fmu_runtime.txt`` (:func:`python_environment`)
and calls the unit's pythonfmu slave. The builder completes pythonfmu's model
description (:func:`fmus.packaging.metadata.finalize_model_description`:
SI base units, default experiment, log categories; the model structure probed on
the unit, :func:`unit_dependencies`) and adds ``documentation/index.html`` (with
what a host needs) and ``documentation/licenses/LICENSE.txt``.

Beside each ``NAME.fmu`` it writes

* ``NAME.fmu.sha256``: the file's SHA-256 checksum in ``sha256sum -c`` format;
* ``NAME.fmu.build-hash``: the digest of the build inputs
  (:func:`build_inputs_digest`: the backend, the source of :mod:`fmus`, the metadata,
  pythonfmu's version, the interpreter, the plant parameters and, for the
  controller, the design settings).

An FMU is rebuilt only when its build inputs changed or the file no longer
matches its checksum; ``log`` receives one line per FMU saying which and why.

The FMU file names stay ``Beam.fmu``, ``BeamClamped.fmu``, ``Object.fmu`` and
``Controller.fmu``; their FMI model identifiers are specific to the suite
(:data:`~fmus.packaging.metadata.MODEL_IDENTIFIERS`: ``TimoshenkoBeam`` ...).
The entry script written here only imports the unit's class; the runtime
imports it once per process (:mod:`fmus.fmu_bootstrap`).
"""
from __future__ import annotations

import hashlib
import importlib
import json
import os
import shutil
import sys
import sysconfig
import tempfile
import warnings
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import fmus
from fmus.packaging import metadata as fmu_metadata
from fmus.packaging.files import BUILD_HASH_SUFFIX, CHECKSUM_SUFFIX, file_sha256, reuse_problem, write_text_nofollow
from fmus.packaging.metadata import (MODEL_IDENTIFIERS, MetadataError, documentation_html, finalize_model_description,
                                     license_text, probe_dependencies, set_model_structure)
from fmus.parameters import PlantParameters

__all__ = ["BuildError", "build_fmus", "build_inputs_digest", "reuse_problem", "file_sha256", "FMU_SCRIPTS",
           "FMU_CLASSES", "BUILD_HASH_SUFFIX", "CHECKSUM_SUFFIX", "BACKENDS", "fmu_backend", "default_fmu_dir"]

#: FMU backends: pythonfmu (the reference, needs Python with numpy/scipy on the host) and native (compiled C)
BACKENDS = ("pythonfmu", "native")

FMUS_DIR = Path(fmus.__file__).resolve().parent

#: FMU name -> slave module file (relative to the fmus package); the entry script imports its class
FMU_SCRIPTS = {
    "Beam": "beam/beam_slave.py",
    "BeamClamped": "beam/beam_clamped_slave.py",
    "Object": "object/object_slave.py",
    "Controller": "controller/controller_slave.py",
}


#: FMU name -> (module, class) of its slave
FMU_CLASSES = {
    "Beam": ("fmus.beam.beam_slave", "Beam"),
    "BeamClamped": ("fmus.beam.beam_clamped_slave", "BeamClamped"),
    "Object": ("fmus.object.object_slave", "Object"),
    "Controller": ("fmus.controller.controller_slave", "Controller"),
}



class BuildError(RuntimeError):
    """pythonfmu or the controller design failed while building an FMU."""


def _source_hash() -> str:
    """The code an FMU is made of: :mod:`fmus` (this builder and the metadata among it), licence, default experiment."""

    h = hashlib.sha256()
    for path in sorted([*FMUS_DIR.rglob("*.py"), *FMUS_DIR.rglob("*.c"), *FMUS_DIR.rglob("*.h")]):
        h.update(str(path.relative_to(FMUS_DIR)).encode())
        h.update(path.read_bytes())
    h.update(license_text().encode())
    h.update(json.dumps(fmu_metadata.default_experiment(), sort_keys=True).encode())
    try:
        import pythonfmu  # pythonfmu: only for the pythonfmu backend (its version is part of the hash)
        h.update(pythonfmu.__version__.encode())
    except ImportError:  # pragma: no cover
        pass
    return h.hexdigest()


#: The design keywords of :func:`build_fmus` and their defaults (the scenario [build] keys of the same names).
DESIGN_DEFAULTS = {"state_weight": 0.0, "input_weight": 0.1, "theta_weight": 100.0, "energy_weight": 0.0,
                   "passivity": "enforce", "reduction": "ecm", "seed": 0, "allow_failed_checks": False,
                   "synthesis": "paper", "observer_scale": 0.03, "static_gain": 0.0}


def design_settings(table: dict) -> dict:
    """Design keywords (without ``order``) from a scenario's [build] table, defaults filled in."""
    out = {}
    for key, default in DESIGN_DEFAULTS.items():
        v = table.get(key, default)
        out[key] = type(default)(v) if not isinstance(default, bool) else bool(v)
    return out


def _design_controller(params, order, state_weight, input_weight, passivity, theta_weight=100.0,
                       energy_weight=0.0, reduction="ecm", seed=0, allow_failed_checks=False, synthesis="paper",
                       observer_scale=0.03, static_gain=None):
    """Design the controller for ``params``; refuse (BuildError) one that fails its checks unless allowed."""
    # the controller design (scipy.optimize, the baselines: 0.2 s to import) only when a controller is built
    from fmus.controller.model import controller_to_dict
    from fmus.controller.report import controller_info, design_report


    try:
        report, d, _ = design_report(params, order, state_weight, input_weight, passivity, 100.0,
                                     theta_weight=theta_weight, energy_weight=energy_weight, reduction=reduction,
                                     seed=seed, synthesis=synthesis, observer_scale=observer_scale,
                                     static_gain=static_gain or None, margins=False)
    except ValueError as exc:
        raise BuildError(f"controller design failed: {exc}") from exc
    if report["failed_checks"]:
        reason = "; ".join(report["failed_checks"])
        if not allow_failed_checks:
            raise BuildError(f"controller design failed its checks: {reason} (override with --allow-failed-checks)")
        warnings.warn(f"building a controller that failed its checks: {reason}", stacklevel=3)
    return controller_to_dict(d.controller, params, controller_info(report))


def build_inputs_digest(name: str, params: PlantParameters, design: dict | None = None,
                        extra: dict | None = None) -> str:
    """SHA-256 (hex) of everything FMU ``name`` is built from.

    The source of :mod:`fmus` (Python and C), of the builder and of :mod:`fmus.packaging.metadata`
    (the metadata), the licence, the default experiment and pythonfmu's version (:func:`_source_hash`),
    the backend, the interpreter the FMU will need (:func:`python_environment`), the FMU name,
    the plant parameters and, for the controller, the design settings ``design``
    (order, weights, passivity, ...); ``extra`` holds further build options (e.g. the
    backend). Two builds with the same digest produce equivalent FMUs; this is the
    content of ``NAME.fmu.build-hash``.
    """
    env = python_environment()
    key = {"name": name, "backend": "pythonfmu", "parameters": params.to_dict(), "fingerprint": params.fingerprint(),
           "fmus_version": fmus.__version__,
           "python": {k: env[k] for k in ("version", "executable", "libpython")}}
    if name == "Controller":
        key["design"] = dict(design or {})
    if extra:
        key["extra"] = dict(extra)
    return hashlib.sha256((_source_hash() + json.dumps(key, sort_keys=True, default=repr)).encode()).hexdigest()


def fmu_backend(path):
    """The backend an FMU of this suite was built with (``"pythonfmu"`` or ``"native"``), from its
    model description's ``generationTool``; None for an FMU that is not ours or not readable."""
    try:
        with zipfile.ZipFile(path) as z:
            tool = ET.fromstring(z.read("modelDescription.xml")).get("generationTool", "")
    except (OSError, KeyError, zipfile.BadZipFile, ET.ParseError):
        return None
    if "native backend" in tool:
        return "native"
    if "pythonfmu backend" in tool or tool.startswith("PythonFMU"):
        return "pythonfmu"
    return None


def default_fmu_dir(backend: str) -> str:
    """The default build folder of a backend: ``build/fmus`` (pythonfmu), ``build/fmus-native``."""
    return os.path.join("build", "fmus" if backend == "pythonfmu" else f"fmus-{backend}")


def _entry_script(name: str) -> tuple:
    """(module name, text) of the pythonfmu entry script of FMU ``name``."""
    module, cls = FMU_CLASSES[name]
    ident = MODEL_IDENTIFIERS[name]
    stem = "".join("_" + c.lower() if c.isupper() else c for c in ident).lstrip("_")
    text = (f'"""Entry module of the {ident} FMU ({name}.fmu), written by fmus/packaging/build.py.\n\n'
            f"The unit is {module}.{cls}; the FMU's runtime (fmus/pyruntime/python_unit.c) imports this\n"
            'module once per process through fmu_bootstrap.create()."""\n'
            "from fmu_bootstrap import use_bundled_fmus\n"
            "use_bundled_fmus(__file__)\n"
            f"from {module} import {cls}  # noqa: E402,F401\n")
    return stem, text


#: the C runtime of the pythonfmu backend's FMUs (replaces pythonfmu's export library, see its header)
PY_RUNTIME_SOURCE = FMUS_DIR / "pyruntime" / "python_unit.c"


def python_environment() -> dict:
    """The interpreter and environment an FMU built now needs (recorded in ``resources/fmu_runtime.txt``).

    ``libpython`` is the shared library of this interpreter (empty for a statically linked Python:
    such an FMU then loads only into a Python host of the same version); ``path`` the ``sys.path``
    folders that exist (the standard library and the site-packages with numpy and scipy).
    """

    libdir = sysconfig.get_config_var("LIBDIR") or ""
    soname = sysconfig.get_config_var("INSTSONAME") or ""
    lib = ""
    if sysconfig.get_config_var("Py_ENABLE_SHARED"):
        for cand in (soname, sysconfig.get_config_var("LDLIBRARY") or ""):
            if cand and os.path.exists(os.path.join(libdir, cand)):
                lib = os.path.join(libdir, cand)
                break
    # not the current folder nor this source tree: the FMU brings its own copy of fmus
    skip = {os.path.realpath(os.getcwd()), os.path.realpath(FMUS_DIR.parent)}
    paths = [p for p in sys.path if p and os.path.isabs(p) and os.path.isdir(p) and os.path.realpath(p) not in skip]
    return {"version": f"{sys.version_info.major}.{sys.version_info.minor}", "executable": sys.executable,
            "libpython": lib, "soname": soname if lib else "", "path": list(dict.fromkeys(paths))}


def runtime_record(identifier: str, guid: str, env: dict) -> str:
    """Text of ``resources/fmu_runtime.txt`` (``key=value`` lines; ``path`` repeated)."""
    lines = ["# read by the FMU's C runtime at fmi2Instantiate (fmus/pyruntime/python_unit.c)",
             f"identifier={identifier}", f"guid={guid}"]
    lines += [f"{k}={env[k]}" for k in ("version", "executable", "libpython", "soname")]
    lines += [f"path={p}" for p in env["path"]]
    return "\n".join(lines) + "\n"


#: (compiler command, flags, source and headers digest) -> the compiled runtime's bytes, kept for the process:
#: a sweep worker builds the FMUs of one true plant after another and compiles the runtime once, not per plant.
_RUNTIME_BYTES: dict = {}


def compile_python_runtime(dest: Path, cc: str | None = None) -> Path:
    """Compile :data:`PY_RUNTIME_SOURCE` into the shared library ``dest`` (C99, libc and libdl only).

    The same compiler, flags, source and FMI headers give the same library: compiled once per process,
    later calls write the bytes of the first compilation."""
    from fmus.native.generate import compile_flags, fmi_headers_dir  # the C toolchain's flags: only to compile

    cc = cc or os.environ.get("CC", "cc")
    cmd = [cc, *compile_flags(), "-fvisibility=default", "-I", str(fmi_headers_dir()), "-o", str(dest),
           str(PY_RUNTIME_SOURCE), "-ldl", "-s"]
    h = hashlib.sha256(" ".join([shutil.which(cc) or cc, *cmd[1:]]).replace(str(dest), "").encode())
    h.update(PY_RUNTIME_SOURCE.read_bytes())
    for f in sorted(fmi_headers_dir().glob("fmi2*.h")):
        h.update(f.read_bytes())
    key = h.hexdigest()
    if key in _RUNTIME_BYTES:
        Path(dest).write_bytes(_RUNTIME_BYTES[key])
        return dest
    _compile_python_runtime(cmd, cc)
    _RUNTIME_BYTES[key] = Path(dest).read_bytes()
    return dest


def _compile_python_runtime(cmd: list, cc: str) -> None:
    try:
        r = __import__("subprocess").run(cmd, capture_output=True, text=True)
    except OSError as exc:
        raise BuildError(f"the C compiler {cc!r} could not be run ({exc.strerror}); building the FMUs needs a C99 "
                         "compiler for their runtime (set CC)") from None
    if r.returncode != 0 or r.stderr.strip():
        raise BuildError(f"compiling the FMU runtime failed or warned ({' '.join(cmd)}):\n{r.stderr}")


def unit_dependencies(name: str, info: dict) -> tuple:
    """(outputs, initial) dependencies of unit ``name`` built with ``info``, probed on its slave class
    (:func:`fmus.packaging.metadata.probe_dependencies`)."""

    module, cls_name = FMU_CLASSES[name]
    cls = getattr(importlib.import_module(module), cls_name)
    with tempfile.TemporaryDirectory(prefix="fmuprobe_") as res:
        Path(res, "build_info.json").write_text(json.dumps(info))
        return probe_dependencies(lambda: cls(instance_name="dependency-probe", resources=res))


def _finalize_fmu(path: Path, name: str, info: dict, runtime: Path, env: dict) -> None:
    """Rewrite the FMU at ``path``: final model description, our runtime as the only binary, the
    recorded environment, the runtime's source, documentation and licence."""
    import pythonfmu  # pythonfmu: only for the pythonfmu backend

    tmp = path.with_name(path.name + ".tmp")
    if tmp.is_symlink():
        tmp.unlink()         # never written through a link
    with zipfile.ZipFile(path) as src:
        root = ET.fromstring(src.read("modelDescription.xml"))
        set_model_structure(root, *unit_dependencies(name, info))
        root.set("generationTool", f"timoshenko-ph pythonfmu backend (slave API of pythonfmu {pythonfmu.__version__}, "
                                   "C runtime python_unit.c)")
        xml = finalize_model_description(ET.tostring(root), name, info)
        ident = root.find("CoSimulation").get("modelIdentifier")
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as dst:
            dst.writestr("modelDescription.xml", xml)
            for item in src.infolist():
                if (item.filename != "modelDescription.xml" and not item.filename.startswith("documentation/")
                        and not item.filename.startswith("binaries/")):
                    dst.writestr(item.filename, src.read(item.filename))
            dst.write(runtime, f"binaries/linux64/{ident}.so")
            dst.writestr("resources/fmu_runtime.txt", runtime_record(ident, root.get("guid"), env))
            dst.writestr("sources/python_unit.c", PY_RUNTIME_SOURCE.read_text())
            dst.writestr("documentation/index.html", documentation_html(xml, name, info, env))
            dst.writestr("documentation/licenses/LICENSE.txt", license_text())
    os.replace(tmp, path)


def build_fmus(params: PlantParameters | None = None, order: int = 4, out: str = "build/fmus", *,
               state_weight: float = 0.0, input_weight: float = 0.1, theta_weight: float = 100.0,
               energy_weight: float = 0.0, passivity: str = "enforce", reduction: str = "ecm", seed: int = 0,
               allow_failed_checks: bool = False, force: bool = False, names=None, log=None,
               backend: str = "pythonfmu", synthesis: str = "paper", observer_scale: float = 0.03,
               static_gain: float | None = None) -> dict:
    """Build (or reuse) the FMUs for ``params``.

    ``backend="native"`` writes the same units as compiled C (:mod:`fmus.native.generate`), derived from
    the pythonfmu FMUs built for the same settings in ``out/.pythonfmu``.

    The design keywords (``order, state_weight, input_weight, theta_weight, energy_weight,
    passivity, reduction, seed, allow_failed_checks, synthesis, observer_scale, static_gain``; a
    ``static_gain`` of None or 0 means tuned) are those of ``python -m orchestrator design``; all of them enter the build-input hash of Controller.fmu. A design that fails
    its checks (not certified passive, not stabilising the full plant, tail ratio above the
    floor) raises :class:`BuildError` unless ``allow_failed_checks`` (then a warning).

    Parameters
    ----------
    log : callable, optional
        Receives one line per FMU: ``"Beam.fmu: built (reason)"`` or ``"Beam.fmu: reused (...)"``.

    Returns
    -------
    dict
        name -> (path, rebuilt: bool)

    Raises
    ------
    BuildError
        If pythonfmu is missing or fails, or the controller design fails or fails its checks.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
    if backend == "native":
        reference = build_fmus(params, order, str(Path(out) / ".pythonfmu"), state_weight=state_weight,
                               input_weight=input_weight, theta_weight=theta_weight, energy_weight=energy_weight,
                               passivity=passivity, reduction=reduction, seed=seed,
                               allow_failed_checks=allow_failed_checks, force=force, names=names, log=log,
                               synthesis=synthesis, observer_scale=observer_scale, static_gain=static_gain)
        # the native generator: only for that backend
        from fmus.native.generate import NativeBuildError, build_native_fmus
        try:
            results = build_native_fmus(reference, out, force=force)
        except NativeBuildError as exc:
            raise BuildError(str(exc)) from exc
        if log:
            for path, rebuilt in results.values():
                log(f"{path}: {'built (compiled C, from its pythonfmu twin in .pythonfmu/)' if rebuilt else 'reused (native, same sources)'}")
        return results
    try:
        from pythonfmu.builder import FmuBuilder  # pythonfmu: only for the pythonfmu backend
    except ImportError as exc:
        raise BuildError("pythonfmu is not installed: pip install pythonfmu") from exc
    params = params or PlantParameters()
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = list(names or FMU_SCRIPTS)
    base_info = {"parameters": params.to_dict(), "fingerprint": params.fingerprint(), "fmus_version": fmus.__version__}
    design = {"order": order, "state_weight": state_weight, "input_weight": input_weight,
              "theta_weight": theta_weight, "energy_weight": energy_weight, "passivity": passivity,
              "reduction": reduction, "seed": seed, "allow_failed_checks": bool(allow_failed_checks)}
    if synthesis != "paper":      # keys only when used, so the default build hashes stay as they were
        design.update(synthesis=synthesis, observer_scale=observer_scale, static_gain=static_gain or None)
    controller = None
    results = {}
    env = python_environment()
    runtime = None
    with tempfile.TemporaryDirectory(prefix="fmuruntime_") as runtime_dir:
        for name in names:
            info = dict(base_info)
            digest = build_inputs_digest(name, params, design)
            fmu_path = out_dir / f"{name}.fmu"
            problem = "forced (--force)" if force else reuse_problem(fmu_path, digest)
            if problem is None:
                results[name] = (str(fmu_path), False)
                if log:
                    log(f"{fmu_path}: reused (same build inputs, checksum verified)")
                continue
            if name == "Controller":
                if controller is None:
                    controller = _design_controller(params, order, state_weight, input_weight, passivity,
                                                    theta_weight, energy_weight, reduction, seed, allow_failed_checks,
                                                    synthesis, observer_scale, static_gain)
                info["controller"] = controller
            with tempfile.TemporaryDirectory(prefix="fmubuild_") as tmp:
                tmp = Path(tmp)
                info_path = tmp / "build_info.json"
                info_path.write_text(json.dumps(info, indent=1))
                pkg = tmp / "fmus"
                shutil.copytree(FMUS_DIR, pkg, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
                stem, text = _entry_script(name)
                script = tmp / "entry" / f"{stem}.py"
                script.parent.mkdir()
                script.write_text(text)
                shutil.copy2(FMUS_DIR / "fmu_bootstrap.py", script.parent / "fmu_bootstrap.py")
                partial = out_dir / f".{name}.partial.fmu"
                if partial.is_symlink():
                    partial.unlink()     # never written through a link
                try:
                    FmuBuilder.build_FMU(script, dest=partial,
                                         project_files=[pkg, info_path, script.parent / "fmu_bootstrap.py"],
                                         canGetAndSetFMUstate=True, canSerializeFMUstate=True)
                    if runtime is None:
                        runtime = compile_python_runtime(Path(runtime_dir) / "python_unit.so")
                    _finalize_fmu(partial, name, info, runtime, env)
                except MetadataError as exc:
                    partial.unlink(missing_ok=True)
                    raise BuildError(f"{name}.fmu: {exc}") from exc
                except BuildError:
                    partial.unlink(missing_ok=True)
                    raise
                except Exception as exc:  # noqa: BLE001
                    partial.unlink(missing_ok=True)
                    raise BuildError(f"pythonfmu failed to build {name}.fmu: {exc}") from exc
                finally:
                    # the builder imports the entry script from the temporary folder: forget it
                    sys.modules.pop(stem, None)
                    while str(script.parent) in sys.path:
                        sys.path.remove(str(script.parent))
                # the build-hash file is the commit marker: removed first, written last
                Path(str(fmu_path) + BUILD_HASH_SUFFIX).unlink(missing_ok=True)
                os.replace(partial, fmu_path)
            # sidecars written beside and renamed: never through a symbolic link planted in the FMU folder
            write_text_nofollow(str(fmu_path) + CHECKSUM_SUFFIX, f"{file_sha256(fmu_path)}  {fmu_path.name}\n")
            write_text_nofollow(str(fmu_path) + BUILD_HASH_SUFFIX, digest + "\n")
            results[name] = (str(fmu_path), True)
            if log:
                log(f"{fmu_path}: built ({problem})")
    return results
