"""What runs on a sweep's Dask worker: its FMU cache and folder, the FMU build tasks, :func:`run_sample`
(one sample as a record) and the scenario file that reruns a sample."""
from __future__ import annotations

import atexit
import io
import json
import os
import shutil
import sys
import tempfile
import time
import tomllib
import warnings
import zipfile

import numpy as np

from fmus.controller.model import controller_from_dict
from fmus.packaging.build import build_fmus
from fmus.parameters import PlantParameters
from fmus.plant import assemble_plant
from orchestrator.commands.sweep.metrics import (DECISIVE, OBJECT_OUTPUTS, _channel_bonds, _loop_settings,
                                                 _prediction_error, _roles, _step_metrics, closed_loop_max_real,
                                                 cosim_metrics, monolithic)
from orchestrator.engine import fmu as fmu_mod
from orchestrator.engine.loop_prediction import sampled_growth_rate
from orchestrator.engine.master import RunFailed, run_system
from orchestrator.spec.scenario import BUILD_KEYS, Port, parse_scenario
from orchestrator.spec.sweep import Sample, SweepSpec
from orchestrator.spec.toml import ScenarioError
from orchestrator.store.csv import read_results
from orchestrator.store.files import restore_nonfinite

_WORKER = {"dir": None, "files": {}, "twins": {}, "plant_order": []}


def _worker_dir() -> str:
    """This worker process's private folder: the FMUs it received, their extraction folders (the
    process's temporary folder is pointed here, so fmpy extracts inside it) and the sample runs."""
    if _WORKER["dir"] is None or not os.path.isdir(_WORKER["dir"]):
        try:
            from dask.distributed import get_worker  # dask only inside a worker (0.4 s import)
            base = get_worker().local_directory  # the worker's scratch space, removed when it closes
        except (ImportError, ValueError):
            base = None
        _WORKER["dir"] = tempfile.mkdtemp(prefix="sweep_worker_", dir=base)
        atexit.register(shutil.rmtree, _WORKER["dir"], True)
        if base is not None:
            tempfile.tempdir = _WORKER["dir"]  # only inside a Dask worker process
    return _WORKER["dir"]


def _local_fmus(tag: str, blobs: dict) -> dict:
    """Write FMU bytes to this worker's folder once per (tag, name); returns name -> path."""
    out = {}
    for name, data in blobs.items():
        key = (tag, name)
        path = _WORKER["files"].get(key)
        if path is None or not os.path.exists(path):
            d = os.path.join(_worker_dir(), tag)
            os.makedirs(d, exist_ok=True)
            path = os.path.join(d, f"{name}.fmu")
            with open(path + ".part", "wb") as f:
                f.write(data)
            os.replace(path + ".part", path)
            _WORKER["files"][key] = path
        out[name] = path
    return out


#: plant FMU folders a worker keeps (most recently used); older ones are removed with their extraction
MAX_PLANTS = 32


def _forget_plants(keep: int = MAX_PLANTS) -> None:
    """Remove this worker's plant FMU folders beyond the ``keep`` most recently used, with their
    extraction folders: a Monte Carlo sweep brings a new true plant with every sample (about 1.5 MB
    of files per plant) and would otherwise fill the worker's disk. The extraction folder that holds
    the first copy of a shared library (:func:`orchestrator.engine.fmu._share_binaries`) is kept, so later
    FMUs still map that one copy."""
    tags = [t for t in _WORKER["plant_order"] if t.startswith("plant_")]
    if len(tags) <= keep:
        return

    firsts = {os.path.abspath(p) for p in fmu_mod._BINARIES.values()}
    for tag in tags[:len(tags) - keep]:
        _WORKER["plant_order"].remove(tag)
        for key in [k for k in _WORKER["files"] if k[0] == tag]:
            path = os.path.abspath(_WORKER["files"].pop(key))
            for ekey in [k for k in fmu_mod._EXTRACTED if k[0] == path]:
                d = os.path.abspath(fmu_mod._EXTRACTED.pop(ekey))
                if not any(f.startswith(d + os.sep) for f in firsts):
                    shutil.rmtree(d, ignore_errors=True)
        shutil.rmtree(os.path.join(_worker_dir(), tag), ignore_errors=True)


def _build_bytes(params_dict: dict, names, design: dict) -> dict:

    params = PlantParameters.from_dict(params_dict)
    with tempfile.TemporaryDirectory(prefix="sweep_build_") as d:
        design = dict(design)
        order = design.pop("order", 4)
        res = build_fmus(params, order, d, names=list(names), **design)
        return {name: open(path, "rb").read() for name, (path, _) in res.items()}


def build_plant_fmus(params_dict: dict, names, backend: str = "pythonfmu") -> dict:
    """Dask task: the true plant's unit FMUs (e.g. Beam, Object) as bytes (``backend``: the design's)."""
    return _build_bytes(params_dict, names, {} if backend == "pythonfmu" else {"backend": backend})


def build_controller_fmu(nominal_dict: dict, design: dict) -> dict:
    """Dask task: the Controller FMU designed for the nominal plant with ``design`` (build settings), as bytes.

    The settings are passed to :func:`~fmus.packaging.build.build_fmus` as keywords.
    """
    return _build_bytes(nominal_dict, ["Controller"], design)


def _controller_info(blob: bytes) -> dict:
    with zipfile.ZipFile(io.BytesIO(blob)) as z:
        return json.loads(z.read("resources/build_info.json"))["controller"]


def _rss_mb() -> float | None:
    try:
        import psutil  # optional (a dask dependency), read once per sample
        return psutil.Process().memory_info().rss / 2 ** 20
    except Exception:  # noqa: BLE001 - psutil is a dask dependency; figure omitted without it
        return None


def _sampled_prediction(spec, sample, params, controller) -> float:
    """Growth rate of the co-simulated loop of the sample (orchestrator.engine.loop_prediction; the implicit coupling)."""

    d, kind, imps, gains, sign = _loop_settings(spec, sample)
    cache = _WORKER.setdefault("restricted", {})
    fp = params.fingerprint()
    if fp not in cache:
        if len(cache) > 16:
            cache.clear()
        cache[fp] = assemble_plant(params).restricted
    return sampled_growth_rate(cache[fp], controller, float(sample["simulation"]["step_size"]), d, kind, imps,
                               gains, sign)


def _sample_spec(scenario_name: str, scenario_text: str, sample: dict, nominal: dict, controller=None):
    """The sample's scenario: the base scenario with its [build] table set to the true plant, the design
    and the declared nominal plant of the controller; the channel bonds, actuator gains and the true
    plant's mesh of the sample."""

    d = os.path.join(_worker_dir(), "scenarios")
    os.makedirs(d, exist_ok=True)
    path = os.path.join(d, scenario_name)
    if not os.path.exists(path):
        with open(path, "w") as f:
            f.write(scenario_text)
    spec = parse_scenario(path, scenario_text)
    N = int(spec.build.get("elements", 10))
    spec.build = dict(spec.build, elements=N, parameters=dict(sample["plant"]),
                      design_parameters={k: v for k, v in nominal.items() if k not in ("N", "actuators")},
                      **sample["design"])
    if sample.get("mesh"):   # the true plant on its own mesh, the controller designed on the nominal one
        spec.build.update(elements=int(sample["mesh"]), design_elements=int(nominal["N"]))
    if sample.get("channel"):
        for b, delay, kind, imp in _channel_bonds(spec, sample, controller):
            b.delay, b.kind, b.impedance = delay, kind, imp
            if sample.get("_impedances") is not None and imp is not None:
                sample["_impedances"][b.name] = imp
    if sample.get("unit"):
        roles = _roles(spec)
        beam = roles.get("Beam") or roles.get("BeamClamped")
        spec.units[beam].parameters.update(sample["unit"])
    obj = _roles(spec)["Object"]
    for var in OBJECT_OUTPUTS:
        if Port(obj, var) not in spec.record:
            spec.record.append(Port(obj, var))
    return spec


def run_sample(sample: dict, scenario: tuple, nominal: dict, plant_fmus: dict | None, controller_fmu: dict,
               cosim: bool, keep: str, metric: str = "cosim") -> dict:
    """Dask task: one sample, summarised as a record (never raises).

    Parameters
    ----------
    sample : dict
        A :class:`~orchestrator.spec.sweep.Sample` as a dict.
    scenario : (str, str)
        File name and text of the base scenario.
    nominal : dict
        The nominal plant (``PlantParameters.to_dict``) the controller is designed for.
    plant_fmus, controller_fmu : dict
        FMU bytes by name (``plant_fmus`` None when not co-simulated), or an
        exception message string when the build failed.
    cosim : bool
        Co-simulate (else the eigenvalue fast path only).
    keep : {'none', 'failures', 'all'}
        Return the recorded time series (``series``: CSV text) for these samples.
    metric : {'cosim', 'eigen'}
        Which verdict is the sample's ``stable`` (the other is kept as a check).
    """

    started = time.perf_counter()
    sim = sample["simulation"]
    rec = {"index": sample["index"], "key": sample["key"], "design": sample["design_label"], "status": "ok",
           "error": "", "algorithm": sim["algorithm"], "step_size": sim["step_size"]}
    rec.update({f"axis:{k}": v for k, v in sample["axes"].items()})
    series = None
    try:
        from dask.distributed import get_worker  # dask only inside a worker (0.4 s import)
        rec["worker"] = get_worker().address
    except (ImportError, ValueError):
        rec["worker"] = "local"
    try:
        if isinstance(controller_fmu, str):
            raise RunFailed(f"building the controller failed: {controller_fmu}")
        info = _controller_info(controller_fmu["Controller"])
        controller, _ = controller_from_dict(info)
        rec["controller_passive"] = bool(info.get("design", {}).get("controller", {}).get("passive"))
        rec["controller_plant_fingerprint"] = info["plant_fingerprint"]
        mesh = sample.get("mesh")
        params = PlantParameters.from_dict(dict(nominal, **sample["plant"], **({"N": mesh} if mesh else {})))
        rec["plant_fingerprint"] = params.fingerprint()
        sample = dict(sample, _impedances={})
        spec = _sample_spec(scenario[0], scenario[1], sample, nominal, controller)
        if sample["_impedances"]:
            rec["impedances"] = sample["_impedances"]
        if sample.get("channel") or sample.get("unit"):
            eig, rec["eig_method"] = _sampled_prediction(spec, sample, params, controller), "sampled"
        else:
            eig, rec["eig_method"] = closed_loop_max_real(params, controller), "continuous"
        rec["eig_max_real"] = eig
        rec["stable_eigen"] = bool(eig < 0.0)
        stop, h = float(sim["stop_time"]), float(sim["step_size"])
        twin_key = (rec["plant_fingerprint"], stop, h)
        if not cosim and rec["eig_method"] == "sampled":
            pass   # the monolithic closed loop has no delay line and no gain error: no step metrics to give
        elif twin_key not in _WORKER["twins"]:
            if len(_WORKER["twins"]) > 64:
                _WORKER["twins"].clear()
            _WORKER["twins"][twin_key] = monolithic(spec, params, None, stop, h)
        twin = _WORKER["twins"].get(twin_key)
        if not cosim:
            if rec["eig_method"] != "sampled":
                cl = monolithic(spec, params, controller, stop, h)
                rec.update(_step_metrics(cl["time"], cl["q_2"], twin["q_2"]))
        else:
            if isinstance(plant_fmus, str):
                raise RunFailed(f"building the plant FMUs failed: {plant_fmus}")
            paths = {}
            backend = sample["design"].get("backend", "pythonfmu")
            tag = f"plant_{rec['plant_fingerprint']}_{backend}"     # the worker holds each backend's units apart
            local = _local_fmus(tag, plant_fmus)
            if tag in _WORKER["plant_order"]:
                _WORKER["plant_order"].remove(tag)
            _WORKER["plant_order"].append(tag)
            local.update(_local_fmus(f"controller_{sample['design_key']}", controller_fmu))
            for unit, u in spec.units.items():
                paths[unit] = local[os.path.splitext(os.path.basename(u.fmu))[0]]
            out = tempfile.mkdtemp(prefix=f"sample{sample['index']}_", dir=_worker_dir())
            obj = _roles(spec)["Object"]
            try:
                failure = None
                saved_path = list(sys.path)
                try:
                    with warnings.catch_warnings(), np.errstate(all="ignore"):
                        warnings.simplefilter("ignore", RuntimeWarning)  # a diverging run overflows on purpose
                        run_system(spec, out, algorithm=sim["algorithm"], step_size=h, stop_time=stop,
                                   progress=False, paths=paths)
                except RunFailed as exc:
                    failure = exc
                finally:
                    # each FMU instance adds its resources folder to sys.path: over thousands of samples
                    # every later import would search them all
                    sys.path[:] = saved_path
                csv_path = os.path.join(out, "results.csv")
                cols = read_results(csv_path) if os.path.exists(csv_path) else {}
                with open(os.path.join(out, "energy.json")) as f:
                    energy = restore_nonfinite(json.load(f))
                rec["backend"], rec["stepper"] = backend, energy.get("stepper")
                if keep == "all" or (keep == "failures" and failure is not None):
                    series = open(csv_path).read() if os.path.exists(csv_path) else None
                rec.update(cosim_metrics(cols, energy, obj, twin, failure))
                if rec["eig_method"] == "sampled" and f"{obj}.q_2" in cols:
                    rec["prediction_error"] = _prediction_error(spec, sample, params, controller,
                                                                cols[f"{obj}.q_2"])
                if failure is not None and series:
                    rec["error"] += "; time series kept"
            finally:
                shutil.rmtree(out, ignore_errors=True)
                _forget_plants()
        if rec.get("eig_method") == "sampled" and rec.get("stable_cosim") is not None \
                and abs(eig) * float(sim["stop_time"]) / 4 < DECISIVE:
            # the predicted mode changes the amplitude by less than DECISIVE over a quarter of the record: the
            # record cannot tell its sign from the decay of the faster transients; kept, not counted as a check
            rec["cosim_decisive"] = False
        elif rec.get("stable_cosim") is not None:
            rec["cosim_decisive"] = True
        if metric == "eigen":
            rec["stable"], rec["stable_by"] = rec["stable_eigen"], "eigen"
        elif rec.get("stable_cosim") is not None:
            rec["stable"], rec["stable_by"] = rec["stable_cosim"], "cosim"
        elif rec.get("status") == "ok":
            rec["stable"], rec["stable_by"] = None, "cosim: undecided (marginal decay over the record)"
    except (RunFailed, ScenarioError, ValueError) as exc:
        rec["status"], rec["error"] = "failed", str(exc).replace("\n", " ")
    except Exception as exc:  # noqa: BLE001 - a sample never stops the sweep; the message says what broke
        rec["status"], rec["error"] = "error", f"{type(exc).__name__}: {exc}".replace("\n", " ")
    rec["sample_wall_s"] = time.perf_counter() - started
    rec["worker_rss_mb"] = _rss_mb()
    if series is not None:
        rec["series"] = series
    return rec


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} to TOML")


def _toml(data: dict, prefix: str = "") -> list:
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict) and not (
        isinstance(v, list) and v and isinstance(v[0], dict))]
    for k, v in data.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            lines += ["", f"[{name}]"] + _toml(v, name + ".")
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                lines += ["", f"[[{name}]]"] + _toml(item, name + ".")
    return lines


def sample_scenario_text(spec: SweepSpec, sample: Sample, record: dict | None = None) -> str:
    """A scenario file that reruns ``sample`` with ``python -m orchestrator run`` (it builds the FMUs).

    ``record``: the sample's record, for the wave impedances the worker chose ("matched")."""

    data = tomllib.loads(spec.scenario_text)
    data["name"] = f"{spec.name}_sample{sample.index}"
    data["description"] = (f"sample {sample.index} of sweep {spec.name}: " + ", ".join(
        f"{k} = {v}" for k, v in sample.axes.items()) + f"; design {sample.design_label}")
    data.setdefault("simulation", {}).update(sample.simulation)
    data["simulation"].pop("compare_with", None)  # the sweep's twin is the exact open loop (sweep.csv)
    build = dict(data.get("build", {}))

    build.update({k: v for k, v in sample.design.items() if k in BUILD_KEYS})
    extra = {k: v for k, v in sample.design.items() if k not in build}
    build["parameters"] = dict(sample.plant)
    build["design_parameters"] = spec.nominal.physical()
    if sample.mesh:
        build["elements"], build["design_elements"] = int(sample.mesh), int(spec.nominal.N)
    data["build"] = build
    if sample.unit:
        beam = next((n for n, u in data.get("units", {}).items()
                     if os.path.splitext(os.path.basename(u.get("fmu", "")))[0] in ("Beam", "BeamClamped")), None)
        if beam is not None:
            data["units"][beam].setdefault("parameters", {}).update(sample.unit)
    if sample.channel:
        imps = (record or {}).get("impedances", {})
        for b in data.get("bonds", []):
            if b.get("name") in spec.channels:
                b["delay"] = float(sample.channel.get("delay", b.get("delay", 0.0)))
                b["kind"] = sample.channel.get("bond_kind", b.get("kind", "direct"))
                b.pop("impedance", None)
                if b["kind"] == "wave":
                    imp = sample.channel.get("impedance")
                    b["impedance"] = float(imps.get(b["name"], 1.0) if imp == "matched" else imp)
    head = [f"# Sample {sample.index} of sweep {spec.name} (key {sample.key}): the true plant in [build.parameters],",
            "# the controller designed for the nominal plant [build.design_parameters]."]
    if extra:
        head.append("# Design settings passed to build_fmus by the sweep: " + json.dumps(extra, sort_keys=True))
    return "\n".join(head + _toml(data)) + "\n"


def _guarded(fn, *args):
    """Run a build task; a failure becomes its message (the samples that need it record it)."""
    try:
        return fn(*args)
    except Exception as exc:  # noqa: BLE001
        return f"{type(exc).__name__}: {exc}".replace("\n", " ")
