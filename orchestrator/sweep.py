r"""Robustness sweeps of the co-simulation on Dask (``python -m orchestrator sweep``).

A sweep (see :mod:`orchestrator.sweep_spec` for the file) is a table of samples
mapped over one pure function, :func:`run_sample`, executed by
``dask.distributed`` in worker *processes* (pythonfmu units hold the GIL in
every call): a ``LocalCluster`` with one single-threaded worker process per core
by default, or an existing cluster (``--scheduler tcp://host:port`` or a
scheduler file). The client gathers the records as they complete
(``as_completed``) and appends each to ``records.jsonl`` at once, so an
interrupted sweep restarted with the same ``--out`` resumes without rerunning
a completed sample.

The true plant and the nominal controller
-----------------------------------------
Plant axes perturb the *true* plant: its Beam and Object FMUs are built (with
:func:`orchestrator.build.build_fmus`) for the perturbed parameters, once per
distinct plant (cached by fingerprint), while the Controller FMU is built once
per distinct design for the *nominal* plant of the base scenario's ``[build]``
table. Each sample's scenario declares that pairing in
``[build.design_parameters]``: the master's fingerprint check then verifies the
controller is exactly the declared nominal design instead of refusing the
deliberate mismatch, and the table records both fingerprints. Builds run as
Dask tasks; the FMUs reach the workers as bytes (no shared file system), each
worker writes and extracts an FMU once and reuses it for every sample, and the
client keeps a copy under ``OUT/fmus/`` for resumption.

Metrics of a sample
-------------------
From the recorded co-simulation (``metric = "cosim"``), with
:mod:`fmus.metrics` for every definition:

* ``theta_b`` peak, peak time, 2 % and 5 % settling times (final value: the
  mean over the second half of the record);
* tail and deviation ratios against the *open-loop twin*: the exact
  (zero-order-hold matrix exponential) monolithic response of the same true
  plant to the same sources and initial state on the same time grid
  (:func:`fmus.reference.simulate`), computed on the worker once per plant and
  grid. It is exact, so the ratio measures the controller, not the coupling;
* stability, decided from the record: with :math:`a_3, a_4` the largest
  deviation of the object's outputs (``q_1, q_2, v, w``) from their final
  values over the third and fourth quarters of the record, the run is stable
  when it completed and :math:`a_4 < a_3` (the deviation decays), or
  :math:`a_4 \le 10^{-6}` of the signal's peak (settled to rounding);
  undecided when :math:`|\ln(a_4/a_3)| < 0.03` and nothing grows clearly;
  ``growth_rate`` :math:`= \ln(a_4/a_3) / (T/4)` estimates the dominant
  exponent. A run whose values blew up before a unit refused a step counts as
  unstable ("diverged");
* the energy balance residual, bond residuals, the largest clamp violation,
  steps and wall time from the master's energy report.

Every sample also gets the closed-loop eigenvalues of the true plant (design
model level) with the nominal controller (:func:`fmus.controller.design.closed_loop`,
the model code the units use): ``eig_max_real``. A sample with channel axes
(``delay``, ``bond_kind``) or actuator gains gets instead the growth rate of the
co-simulated loop, :math:`\ln\rho/h` of its one-step map
(:func:`orchestrator.loop_prediction.sampled_growth_rate`: the implicit coupling,
the delay lines, the wave ends, the gains), ``eig_method = "sampled"``. Wave bonds
with ``impedance = "matched"`` get :math:`b_i = 1/|D_{ii}|` from the controller's static
gain (:func:`orchestrator.loop_prediction.matched_impedance`). With ``metric = "eigen"``
stability is decided by ``eig_max_real < 0`` and the step-response metrics come
from the exact monolithic closed loop; ``check_subset`` samples (spread evenly)
are co-simulated as well and the agreement is reported (for a sampled
prediction only where the record can decide: :math:`|\sigma|\,T/4 \ge` ``DECISIVE``,
column ``cosim_decisive``). A co-simulated sample with a sampled prediction is also
compared step by step with the recursion of its predicted one-step map from the
same sources (``prediction_error``, relative to the peak of theta_b; summary
``prediction_vs_cosim``): when they agree to ``PREDICTION_TOL`` the map's
eigenvalues are those of the co-simulation, whatever the record can show of a
slow mode. The column ``stable_by`` says which method decided.

A failing sample (a unit refusing a step, a design that cannot be built) is
recorded with its status and message and never stops the sweep.
"""
from __future__ import annotations

import atexit
import csv
import hashlib
import io
import json
import math
import os
import re
import shutil
import sys
import tempfile
import time
import warnings
import zipfile

import numpy as np

from .sweep_spec import Sample, SweepError, SweepSpec, load_sweep

__all__ = ["run_sweep", "sweep_cli", "run_sample", "cosim_metrics", "monolithic", "build_plant_fmus", "build_controller_fmu", "stability_verdict",
           "sample_scenario_text", "local_cluster", "COLUMNS", "SweepInterrupted"]

#: metric columns of the table, in order (axis columns come first)
COLUMNS = ("index", "key", "design", "status", "error", "stable", "stable_by", "stable_cosim", "stable_eigen",
           "eig_max_real", "eig_method", "cosim_decisive", "prediction_error", "growth_rate", "theta_b_peak",
           "theta_b_peak_time", "theta_b_final", "settling_2", "settling_5", "tail_ratio", "deviation_ratio",
           "energy_residual", "energy_residual_rel", "bond_residual_sum", "max_constraint_violation", "steps",
           "run_wall_s", "sample_wall_s", "controller_passive", "plant_fingerprint",
           "controller_plant_fingerprint", "algorithm", "step_size", "worker", "worker_rss_mb")

#: the object outputs watched for the stability verdict
OBJECT_OUTPUTS = ("q_2", "q_1", "v", "w")

#: |ln(a4 / a3)| below this (3 % change of the deviation over the last quarter): the record cannot decide
MARGINAL = 0.03
#: a co-simulated check of a sampled prediction counts when |growth| x (record / 4) reaches this: slower
#: modes change the amplitude by less over a quarter of the record than the faster transients do
DECISIVE = 0.1


class SweepInterrupted(RuntimeError):
    """The user interrupted the sweep (SIGINT, SIGTERM or SIGHUP: ``signum``); completed samples are kept in
    OUT/records.jsonl, the table and sweep.json ("status": "interrupted") are written and the folder is freed."""

    def __init__(self, message, signum=2):
        super().__init__(message)
        self.signum = int(signum)


# ============================================================== metric helpers
def stability_verdict(t, columns) -> tuple:
    r"""Decide stability from a record: ``(stable, growth_rate)``.

    ``columns``: list of 1-D arrays on the grid ``t``. With :math:`a_3, a_4` the
    largest deviation from the fourth-quarter mean over the third and fourth
    quarters (worst column), stable iff :math:`a_4 < a_3` or the deviation is
    below :math:`10^{-6}` of the column's peak; growth rate
    :math:`\ln(a_4 / a_3) / (T/4)`. ``stable`` is None (undecided) when no
    column grows clearly but one changes by less than :data:`MARGINAL`
    (:math:`|\ln(a_4/a_3)|`): a nearly undamped mode the record is too short to judge.
    """
    t = np.asarray(t, dtype=float)
    T0, T = t[0], t[-1]
    q3 = (t >= T0 + 0.5 * (T - T0)) & (t < T0 + 0.75 * (T - T0))
    q4 = t >= T0 + 0.75 * (T - T0)
    if q3.sum() < 2 or q4.sum() < 2:
        raise ValueError("the record is too short for a stability verdict (needs 8 samples or more)")
    stable, worst, marginal = True, -math.inf, False
    for y in columns:
        y = np.asarray(y, dtype=float)
        if not np.all(np.isfinite(y)):
            return False, math.inf
        y_inf = float(np.mean(y[q4]))
        a3 = float(np.max(np.abs(y[q3] - y_inf)))
        a4 = float(np.max(np.abs(y[q4] - y_inf)))
        peak = float(np.max(np.abs(y)))
        if a4 <= 1e-6 * peak or a4 == 0.0:
            continue
        change = math.log(a4 / a3) if a3 > 0 else math.inf
        worst = max(worst, change / (0.25 * (T - T0)))
        if abs(change) < MARGINAL:
            marginal = True
        elif change > 0:
            stable = False
    if stable and marginal:
        return None, worst  # too little change over the record to call (a nearly undamped mode)
    return stable, (worst if worst > -math.inf else None)


def _roles(spec) -> dict:
    out = {}
    for name, u in spec.units.items():
        out.setdefault(os.path.splitext(os.path.basename(u.fmu))[0], name)
    return out


def _initial_state(plant, spec, beam, obj):
    bp = spec.units[beam].parameters
    op = spec.units[obj].parameters
    x0 = plant.initial_state(float(bp.get("w_tip_0", 0.0)), float(bp.get("phi_tip_0", 0.0)))
    for i, name in enumerate(("q_1_0", "q_2_0", "p_1_0", "p_2_0")):
        x0[plant.n_beam + i] = float(op.get(name, 0.0))
    return x0


def monolithic(spec, params, controller, stop: float, h: float) -> dict:
    """Exact monolithic response of the scenario's plant ``params`` (open loop if ``controller`` is None).

    The plant on the eliminated level (clamp multipliers eliminated), closed
    with ``controller`` by :func:`fmus.controller.design.closed_loop`, stepped
    by :class:`fmus.ph.ExactStepper` with the scenario's sources on the beam
    torques held over each step (the co-simulation's convention), from the
    scenario's initial state, on the co-simulation's grid -- what
    :func:`fmus.reference.simulate` computes, keeping only the object outputs.
    Returns ``time``, ``q_2`` (theta_b), ``q_1``, ``v``, ``w``.
    """
    from fmus.controller.design import closed_loop
    from fmus.ph import ExactStepper
    from fmus.plant import assemble_plant

    roles = _roles(spec)
    beam = roles.get("Beam") or roles.get("BeamClamped")
    obj = roles["Object"]
    plant = assemble_plant(params)
    psys = plant.level("eliminated")
    m = psys.ninputs
    steps = int(round(stop / h))
    t = np.arange(steps + 1) * h
    U = np.zeros((steps + 1, m))
    for s in spec.sources:
        if s.input.unit == beam and s.input.var.startswith("tau_"):
            U[:, int(s.input.var[4:]) - 1] += s.values(t)
    sys = psys if controller is None else closed_loop(psys, controller)
    nz = psys.nstates
    x = np.concatenate([plant.from_physical(_initial_state(plant, spec, beam, obj), "eliminated"),
                        np.zeros(sys.nstates - nz)])
    Phi, Gam = ExactStepper(sys).matrices(float(h))
    rows = plant.output_rows("constrained", ("theta_b", "q_b", "v_b", "w_b")) @ plant.to_physical("eliminated")
    Y = np.empty((steps + 1, rows.shape[0]))      # only the outputs are kept (memory O(steps x 4))
    Y[0] = rows @ x[:nz]
    for k in range(steps):
        x = Phi @ x + Gam @ U[k]
        Y[k + 1] = rows @ x[:nz]
    return {"time": t, "q_2": Y[:, 0], "q_1": Y[:, 1], "v": Y[:, 2], "w": Y[:, 3]}


def closed_loop_max_real(params, controller) -> float:
    """Largest real part of the closed-loop eigenvalues: true plant (design level) with the controller."""
    from fmus.controller.design import closed_loop
    from fmus.plant import assemble_plant

    cl = closed_loop(assemble_plant(params).restricted, controller)
    return float(np.linalg.eigvals(cl.A).real.max())


def _step_metrics(t, theta, open_theta) -> dict:
    from fmus.metrics import comparison_metrics, response_metrics

    r = response_metrics(t, theta)
    out = {"theta_b_peak": r["peak"], "theta_b_peak_time": r["peak_time"], "theta_b_final": r["final"],
           "settling_2": r["settling_2"], "settling_5": r["settling_5"]}
    if open_theta is not None:
        c = comparison_metrics(t, open_theta, theta)
        out.update(tail_ratio=c["tail_ratio"], deviation_ratio=c["deviation_ratio"])
    return out


def cosim_metrics(cols: dict, energy: dict, obj: str, twin: dict, failure=None) -> dict:
    """Metrics of one co-simulation from its results.csv columns and energy.json (see the module docstring).

    ``obj``: the object unit's name; ``twin``: the open-loop twin (:func:`monolithic`
    without controller) on the same grid; ``failure``: the RunFailed of a run that stopped.
    """
    rec = {"steps": energy.get("steps_done"), "run_wall_s": energy.get("wall_time_s")}
    for k in ("bond_residual_sum", "max_constraint_violation"):
        rec[k] = energy.get(k)
    if "total_residual" in energy:
        rec["energy_residual"] = energy["total_residual"]
        rec["energy_residual_rel"] = energy["total_residual"] / energy["energy_scale"]
    if failure is not None:
        # the run folder is the worker's and is removed: drop the pointer to it from the message
        rec["status"] = "failed"
        rec["error"] = re.sub(r"; results up to that time are in .*\(energy.json says \"complete\": false\)", "",
                              str(failure))
        from .observers import WatchdogStop

        theta = cols.get(f"{obj}.q_2")
        peak_open = float(np.max(np.abs(twin["q_2"])))
        if isinstance(failure.__cause__, WatchdogStop):   # the coupling created more energy than the system held
            rec["stable_cosim"], rec["growth_rate"] = False, math.inf
            rec["error"] += " (the co-simulation diverged)"
        elif theta is not None and theta.size and (not np.all(np.isfinite(theta))
                                                 or np.max(np.abs(theta)) > 1e3 * peak_open):
            rec["stable_cosim"], rec["growth_rate"] = False, math.inf
            rec["error"] += " (the response diverged before the unit refused)"
        return rec
    t = cols["time"]
    rec.update(_step_metrics(t, cols[f"{obj}.q_2"], twin["q_2"]))
    rec["stable_cosim"], rec["growth_rate"] = stability_verdict(t, [cols[f"{obj}.{v}"] for v in OBJECT_OUTPUTS])
    return rec


# ====================================================================== worker
_WORKER = {"dir": None, "files": {}, "twins": {}, "plant_order": []}


def _worker_dir() -> str:
    """This worker process's private folder: the FMUs it received, their extraction folders (the
    process's temporary folder is pointed here, so fmpy extracts inside it) and the sample runs."""
    if _WORKER["dir"] is None or not os.path.isdir(_WORKER["dir"]):
        try:
            from dask.distributed import get_worker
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
    the first copy of a shared library (:func:`orchestrator.fmu._share_binaries`) is kept, so later
    FMUs still map that one copy."""
    tags = [t for t in _WORKER["plant_order"] if t.startswith("plant_")]
    if len(tags) <= keep:
        return
    from . import fmu as fmu_mod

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
    from fmus.parameters import PlantParameters

    from .build import build_fmus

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

    The settings are passed to :func:`~orchestrator.build.build_fmus` as keywords.
    """
    return _build_bytes(nominal_dict, ["Controller"], design)


def _controller_info(blob: bytes) -> dict:
    with zipfile.ZipFile(io.BytesIO(blob)) as z:
        return json.loads(z.read("resources/build_info.json"))["controller"]


def _rss_mb() -> float | None:
    try:
        import psutil
        return psutil.Process().memory_info().rss / 2 ** 20
    except Exception:  # noqa: BLE001 - psutil is a dask dependency; figure omitted without it
        return None


def _channel_bonds(spec, sample: dict, controller):
    """(bond, delay, kind, impedance) of the sample's channel bonds; impedance "matched" from the controller."""
    from .loop_prediction import matched_impedance

    ch = sample.get("channel") or {}
    names = ch.get("bonds") or []
    ctrl = _roles(spec).get("Controller")
    out = []
    for b in spec.bonds:
        if b.name not in names:
            continue
        kind = ch.get("bond_kind", b.kind)
        delay = float(ch.get("delay", b.delay))
        imp = ch.get("impedance", "matched")
        if kind != "wave":
            imp = None
        elif imp == "matched":
            a_is_ctrl = b.a_in.unit == ctrl
            port = b.a_out if a_is_ctrl else b.b_out          # the controller's output u_i
            idx = int(port.var.rsplit("_", 1)[1]) - 1
            imp = matched_impedance(controller, idx, controller_side_is_a=a_is_ctrl)
        else:
            imp = float(imp)
        out.append((b, delay, kind, imp))
    return out


def _prediction_error(spec, sample, params, controller, theta):
    """max |theta_b(co-simulation) - theta_b(recursion of the predicted one-step map)| / max |theta_b|, or None
    when the scenario is not the map's case (references switched on at t = 0 on the torques, from rest)."""
    from fmus.plant import assemble_plant

    from .loop_prediction import loop_response

    roles = _roles(spec)
    beam = roles.get("Beam") or roles.get("BeamClamped")
    if any(float(v) != 0.0 for u in spec.units.values() for k, v in u.parameters.items() if k.endswith("_0")):
        return None
    r = np.zeros(3)
    for src in spec.sources:
        if src.input.unit != beam or not src.input.var.startswith("tau_"):
            return None
        if src.kind == "constant" or (src.kind == "step" and src.start <= 0.0):
            r[int(src.input.var[4:]) - 1] += src.value
        else:
            return None
    h = float(sample["simulation"]["step_size"])
    d, kind, imps, gains, sign = _loop_settings(spec, sample)
    plant = assemble_plant(params)
    rows = plant.output_rows("constrained", ("theta_b",)) @ plant.to_physical("eliminated")
    n = len(theta) - 1
    pred = loop_response(plant.level("eliminated"), controller, h, d, n, rows, r, kind, imps, gains, sign)[:, 0]
    theta = np.asarray(theta, dtype=float)
    if not np.all(np.isfinite(theta)):
        return None
    return float(np.abs(theta - pred).max() / max(np.abs(theta).max(), 1e-300))


def _loop_settings(spec, sample):
    """(delay in steps, kind, impedances at the plant side, actuator gains, sign with the plant as side a) of
    the controller's bonds, in the order of the plant's torque inputs; they must share one delay (whole steps),
    one kind and one sign."""
    from .system import delay_steps

    h = float(sample["simulation"]["step_size"])
    ctrl = _roles(spec).get("Controller")
    chans = []
    for b in spec.bonds:
        if ctrl in (b.a_in.unit, b.b_in.unit):
            plant_in = b.b_in if b.a_in.unit == ctrl else b.a_in           # the torque input tau_i
            chans.append((int(plant_in.var.rsplit("_", 1)[1]), b))
    chans = [b for _, b in sorted(chans, key=lambda c: c[0])]
    delays = {delay_steps(b.delay, h) for b in chans}
    kinds = {b.kind if b.delay > 0 else "direct" for b in chans}
    signs = {b.sign if b.a_in.unit != ctrl else -b.sign for b in chans}   # as seen with the plant as side a
    if len(delays) != 1 or None in delays or len(kinds) != 1 or len(signs) != 1:
        raise ValueError("the sampled prediction needs one delay (a whole number of steps), one kind and one sign "
                         f"on every controller bond; got delays {sorted(b.delay for b in chans)} s, kinds "
                         f"{sorted(kinds)}")
    kind = kinds.pop()
    gains = [float(sample.get("unit", {}).get(f"g_{i}", 1.0)) for i in range(1, len(chans) + 1)]
    imps = [b.impedance if b.a_in.unit != ctrl else 1.0 / b.impedance for b in chans] if kind == "wave" else None
    return delays.pop(), kind, imps, gains, signs.pop()


def _sampled_prediction(spec, sample, params, controller) -> float:
    """Growth rate of the co-simulated loop of the sample (orchestrator.loop_prediction; the implicit coupling)."""
    from fmus.plant import assemble_plant

    from .loop_prediction import sampled_growth_rate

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
    from .system import Port, parse_scenario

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
        A :class:`~orchestrator.sweep_spec.Sample` as a dict.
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
    from fmus.controller.model import controller_from_dict
    from fmus.parameters import PlantParameters

    from .master import RunFailed, run_system
    from .scenario_run import read_results
    from .system import ScenarioError

    started = time.perf_counter()
    sim = sample["simulation"]
    rec = {"index": sample["index"], "key": sample["key"], "design": sample["design_label"], "status": "ok",
           "error": "", "algorithm": sim["algorithm"], "step_size": sim["step_size"]}
    rec.update({f"axis:{k}": v for k, v in sample["axes"].items()})
    series = None
    try:
        from dask.distributed import get_worker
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
                from .lifecycle import restore_nonfinite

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


# ================================================================ scenario text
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
    import tomllib

    data = tomllib.loads(spec.scenario_text)
    data["name"] = f"{spec.name}_sample{sample.index}"
    data["description"] = (f"sample {sample.index} of sweep {spec.name}: " + ", ".join(
        f"{k} = {v}" for k, v in sample.axes.items()) + f"; design {sample.design_label}")
    data.setdefault("simulation", {}).update(sample.simulation)
    data["simulation"].pop("compare_with", None)  # the sweep's twin is the exact open loop (sweep.csv)
    build = dict(data.get("build", {}))
    from .system import BUILD_KEYS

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


# ====================================================================== client
def _blob_key(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=repr).encode()).hexdigest()[:16]


class _Progress:
    """tqdm bar on a terminal, plain periodic lines otherwise: done / failed / remaining and an ETA."""

    def __init__(self, total: int, done: int, stream=None):
        self.total, self.done, self.failed = total, done, 0
        self.stream = stream or sys.stderr
        self.start = time.perf_counter()
        self.new = 0
        self.last = 0.0
        self.bar = None
        if self.stream.isatty():
            from tqdm import tqdm
            self.bar = tqdm(total=total, initial=done, unit="sample", file=self.stream, dynamic_ncols=True)
            self._postfix()

    def _postfix(self):
        self.bar.set_postfix_str(f"failed {self.failed}, remaining {self.total - self.done}")

    def update(self, failed: bool):
        self.done += 1
        self.new += 1
        self.failed += int(failed)
        if self.bar is not None:
            self.bar.update(1)
            self._postfix()
            return
        now = time.perf_counter()
        if now - self.last >= 5.0 or self.done == self.total:
            self.last = now
            rate = self.new / max(now - self.start, 1e-9)
            eta = (self.total - self.done) / rate if rate > 0 else float("nan")
            print(f"sweep: {self.done}/{self.total} done, {self.failed} failed, {self.total - self.done} remaining, "
                  f"ETA {eta:.0f} s", file=self.stream, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()


#: Types of the record fields (other fields: axis values, checked against the sweep's samples)
_BOOL_FIELDS = {"stable", "stable_cosim", "stable_eigen", "controller_passive", "cosim_decisive"}
_STR_FIELDS = {"key", "design", "status", "error", "stable_by", "plant_fingerprint", "controller_plant_fingerprint",
               "algorithm", "worker", "eig_method", "backend", "stepper"}
_INT_FIELDS = {"index", "steps"}
_STATUSES = ("ok", "failed", "error")


def _record_problem(rec, samples: dict):
    """Why a record read back from records.jsonl is not one this sweep wrote (None: it is)."""
    if not isinstance(rec, dict):
        return "not a JSON object"
    key = rec.get("key")
    if not isinstance(key, str) or key not in samples:
        return f"key {key!r} is not a sample of this sweep"
    s = samples[key]
    if rec.get("index") != s.index or isinstance(rec.get("index"), bool):
        return f"index {rec.get('index')!r} is not the index {s.index} of sample {key}"
    if rec.get("status") not in _STATUSES:
        return f"status {rec.get('status')!r} is not one of {', '.join(_STATUSES)}"
    for k, v in rec.items():
        if v is None or k.startswith("axis:") or k == "nonfinite":
            continue
        if k in _BOOL_FIELDS and not isinstance(v, bool):
            return f"{k} = {v!r} is not true/false"
        if k in _STR_FIELDS and not isinstance(v, str):
            return f"{k} = {v!r} is not a string"
        if k in _INT_FIELDS and (isinstance(v, bool) or not isinstance(v, int)):
            return f"{k} = {v!r} is not an integer"
        if k in COLUMNS and k not in _BOOL_FIELDS | _STR_FIELDS | _INT_FIELDS and (
                isinstance(v, bool) or not isinstance(v, (int, float))):
            return f"{k} = {v!r} is not a number"
    for a, v in s.axes.items():
        if rec.get(f"axis:{a}") != v and not (isinstance(v, float) and isinstance(rec.get(f"axis:{a}"), (int, float))
                                              and math.isclose(rec[f"axis:{a}"], v, rel_tol=1e-15)):
            return f"axis {a} = {rec.get(f'axis:{a}')!r} is not the sample's value {v!r}"
    return None


def _read_records(path: str, samples: dict | None = None, warn=None) -> dict:
    """key -> record from records.jsonl, each checked against the sweep's samples (``samples``: key -> Sample).

    A line cut short by a crash is ignored; a line that is not a record this
    sweep wrote (tampered, random bytes, another sweep's) is left out and its
    sample is run again, with one warning naming the file and the lines.
    """
    from .lifecycle import restore_nonfinite

    out, bad = {}, []
    if not os.path.exists(path):
        return out
    with open(path, "rb") as f:
        lines = f.read().split(b"\n")
    for i, raw in enumerate(lines, start=1):
        if not raw.strip():
            continue
        try:
            rec = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            if i < len(lines):     # not the last, possibly cut line
                bad.append((i, "not a JSON record"))
            continue
        why = _record_problem(rec, samples) if samples is not None else (
            None if isinstance(rec, dict) and isinstance(rec.get("key"), str) else "not a record")
        if why:
            bad.append((i, why))
            continue
        out[rec["key"]] = restore_nonfinite(rec)
    if bad and warn is not None:
        shown = "; ".join(f"line {i}: {why}" for i, why in bad[:3])
        warn(f"warning: {path}: {len(bad)} line(s) are not records of this sweep and are ignored (their samples "
             f"run again): {shown}" + (" ..." if len(bad) > 3 else ""))
    return out


def local_cluster(n: int):
    """A LocalCluster of ``n`` single-threaded worker processes and its client: ``(client, cluster)``."""
    import logging

    from dask.distributed import Client, LocalCluster

    # FMUs run in this process put their resources folders (with a copy of pythonfmu's runtime, no
    # builder binaries) at the front of sys.path; spawned workers inherit sys.path, so hide them
    saved = list(sys.path)
    sys.path[:] = [p for p in sys.path if not os.path.isfile(os.path.join(p, "slavemodule.txt"))]
    # FMU bytes (about 1 MB each) arrive for every true plant: a fixed mmap threshold makes glibc
    # return such blocks to the system instead of growing a fragmented heap (flat worker memory)
    env = {"MALLOC_MMAP_THRESHOLD_": "131072", "MALLOC_TRIM_THRESHOLD_": "65536"}
    old_env = {k: os.environ.get(k) for k in env}
    os.environ.update({k: v for k, v in env.items() if old_env[k] is None})
    # Dask's statistical profiler samples each worker's running thread every 10 ms and keeps one call
    # tree per second for the last 1000 s (distributed.admin.low-level-log-length): measured with
    # tracemalloc, about 30 MB per worker over a 160 s sweep, the whole growth of a long sweep's worker,
    # and stack walks that compete with the sample for the GIL. A sweep reads no profiles: off (the
    # nanny passes this configuration to the worker processes it starts)
    import dask

    try:
        with dask.config.set({"distributed.worker.profile.enabled": False}):
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                                   silence_logs=logging.ERROR, memory_limit=0)
    finally:
        sys.path[:] = saved
        for k, v in old_env.items():
            if v is None:
                os.environ.pop(k, None)
    return Client(cluster), cluster


#: Seconds a scheduler has to accept the connection and greet (Dask schedulers greet at once).
HANDSHAKE_TIMEOUT = 10.0
#: Resident memory one sweep worker needs (measured: 250-400 MiB with pythonfmu units, docs/sweeps.md).
WORKER_MEMORY = 512 * 2 ** 20


class SweepOptionError(SweepError):
    """A command-line option of ``sweep`` cannot be used (one line naming it and the allowed range; exit 2)."""

    def __init__(self, option, message):
        super().__init__(option, [message])

    def __str__(self):
        return self.problems[0]


class SchedulerError(SweepOptionError):
    """``--scheduler`` does not lead to a Dask scheduler (the message names the address and what answered)."""

    def __init__(self, message):
        super().__init__("--scheduler", message)


def _scheduler_address(scheduler: str) -> str:
    """The address of ``--scheduler`` (a URL, or read from a scheduler file); SchedulerError naming the file."""
    if "://" in scheduler and not os.path.exists(scheduler):
        return scheduler
    if not os.path.isfile(scheduler):
        raise SchedulerError(f"--scheduler must be tcp://host:port or an existing scheduler file; got {scheduler!r}")
    try:
        with open(scheduler, "rb") as f:
            info = json.loads(f.read(1 << 20).decode("utf-8"))
        address = info["address"]
        if not isinstance(address, str) or "://" not in address:
            raise ValueError(f"address {address!r}")
    except (OSError, ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise SchedulerError(f"--scheduler {scheduler}: not a Dask scheduler file (JSON with \"address\": "
                             f"\"tcp://host:port\"): {type(exc).__name__}: {exc}") from None
    return address


def probe_scheduler(address: str, timeout: float | None = None, shown: str | None = None) -> None:
    """Check that a Dask scheduler listens at ``tcp://host:port`` within ``timeout`` seconds.

    A Dask scheduler sends its handshake (msgpack: ``compression``,
    ``python``, ``pickle-protocol``) as soon as it accepts a connection. An
    address that refuses, does not answer, accepts and stays silent, or
    answers something else (an HTTP server, asked once) is a
    :class:`SchedulerError` naming the address and what answered.
    """
    import socket
    from urllib.parse import urlsplit

    timeout = HANDSHAKE_TIMEOUT if timeout is None else float(timeout)
    label = f"--scheduler {shown or address}"
    u = urlsplit(address)
    if u.scheme not in ("tcp", "tls"):
        return       # other transports (ucx, ws): left to Dask's own timeout
    host, port = u.hostname, u.port
    if not host or port is None:
        raise SchedulerError(f"{label}: needs host and port (tcp://host:port)")
    try:
        sock = socket.create_connection((host, port), timeout=timeout)
    except socket.timeout:
        raise SchedulerError(f"{label}: no answer from {host}:{port} within {timeout:g} s (nothing accepted the "
                             "connection)") from None
    except OSError as exc:
        raise SchedulerError(f"{label}: cannot connect to {host}:{port}: {exc.strerror or exc}") from None
    with sock:
        if u.scheme == "tls":
            return   # the TLS handshake comes first; Dask's timeout covers the rest
        sock.settimeout(timeout)
        try:
            greeting = sock.recv(256)
        except socket.timeout:
            greeting = None
        except OSError as exc:
            raise SchedulerError(f"{label}: {host}:{port} accepted the connection, then failed: "
                                 f"{exc.strerror or exc}") from None
        if greeting and (b"pickle-protocol" in greeting or b"compression" in greeting):
            return
        if greeting == b"":
            raise SchedulerError(f"{label}: {host}:{port} accepted the connection and closed it without a word "
                                 "(not a Dask scheduler)")
        if greeting is None:    # silent: ask as HTTP once, to say what is listening
            try:
                sock.settimeout(min(2.0, timeout))
                sock.sendall(b"HEAD / HTTP/1.0\r\n\r\n")
                greeting = sock.recv(256)
            except OSError:
                greeting = None
            if not greeting:
                raise SchedulerError(f"{label}: {host}:{port} accepted the connection but sent nothing within "
                                     f"{timeout:g} s (a Dask scheduler greets at once): not a Dask scheduler")
        first = greeting.split(b"\n", 1)[0].strip().decode("ascii", "replace")[:80]
        what = f"an HTTP server answered ({first!r})" if greeting.startswith(b"HTTP/") else f"it answered {first!r}"
        raise SchedulerError(f"{label}: {host}:{port} is not a Dask scheduler: {what}")


def max_workers() -> tuple[int, str]:
    """The most local worker processes this machine can run: ``(n, why)`` (cores, and memory per worker)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    avail = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")
        except (ValueError, OSError, AttributeError):
            avail = None
    by_mem = max(1, avail // WORKER_MEMORY) if avail else cores
    n = max(1, min(cores, by_mem))
    why = (f"{cores} core(s) for this process and {avail / 2 ** 30:.1f} GiB of available memory at "
           f"{WORKER_MEMORY / 2 ** 20:.0f} MiB per worker" if avail else f"{cores} core(s)")
    return n, why


def check_workers(workers: int | None) -> int:
    """``--workers`` within 1 .. :func:`max_workers` (default: that maximum); SweepError naming the bound."""
    n, why = max_workers()
    if workers is None:
        return n
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise SweepOptionError("--workers", f"--workers must be an integer >= 1; got {workers!r}")
    if workers > n:
        raise SweepOptionError("--workers", f"--workers {workers}: this machine can run at most {n} sweep worker "
                                            f"process(es) ({why}); use --workers {n} or fewer, or --scheduler for a "
                                            "cluster")
    return workers


def _client(scheduler: str | None, workers: int | None):
    from dask.distributed import Client

    if scheduler:
        address = _scheduler_address(scheduler)
        probe_scheduler(address, shown=scheduler if address == scheduler else f"{scheduler} ({address})")
        try:
            return Client(address, timeout=f"{HANDSHAKE_TIMEOUT:g}s"), None
        except (OSError, TimeoutError, ValueError) as exc:
            raise SchedulerError(f"--scheduler {scheduler}: cannot reach the Dask scheduler at {address} "
                                 f"({type(exc).__name__}: {exc})") from None
    return local_cluster(check_workers(workers))


def run_sweep(spec: SweepSpec, out: str, scheduler: str | None = None, workers: int | None = None,
              progress: bool = True, client=None, stop_after: int | None = None) -> dict:
    """Run (or resume) a sweep; writes the table, the summary and the figures into ``out``.

    Parameters
    ----------
    client : dask.distributed.Client, optional
        Use this client (else one is made from ``scheduler`` / ``workers``).
    stop_after : int, optional
        Stop (as if interrupted) after this many new records (tests of resumption).

    Returns
    -------
    dict
        The summary written to ``out/sweep.json``.

    Raises
    ------
    SweepError
        ``out`` holds a different sweep.
    SweepInterrupted
        Interrupted by the user (or ``stop_after``); completed samples are kept.
    """
    from .lifecycle import FolderLock, check_output_dir

    check_output_dir(out, "--out", create=True)
    lock = FolderLock(out, "--out", "sweep")
    lock.acquire()        # a second sweep (or a run) into this folder is refused: OutputBusy names the holder
    try:
        with _sweep_signals():
            return _run_locked(spec, out, scheduler, workers, progress, client, stop_after)
    finally:
        lock.release()


class _sweep_signals:
    """SIGTERM and SIGHUP interrupt the sweep's client like SIGINT (the client runs no unit code), main thread only."""

    def __enter__(self):
        import signal
        import threading

        from .lifecycle import _raise_terminated

        self.old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGHUP):
                self.old[sig] = signal.signal(sig, _raise_terminated)
        return self

    def __exit__(self, *exc):
        import signal

        for sig, h in self.old.items():
            signal.signal(sig, h if h is not None else signal.SIG_DFL)


def _write_nofollow(path: str, text: str) -> None:
    from .lifecycle import write_text_nofollow

    write_text_nofollow(path, text)


def _run_locked(spec, out, scheduler, workers, progress, client, stop_after) -> dict:
    """:func:`run_sweep` in its locked folder."""
    from dask.distributed import as_completed

    from .lifecycle import (Terminated, deferred_signals, json_dumps, open_nofollow, signal_name, signal_number,
                            stop_requested)

    state_path = os.path.join(out, "sweep_state.json")
    if os.path.exists(state_path):
        try:
            with open(state_path, "rb") as f:
                old = json.loads(f.read(1 << 20).decode("utf-8"))
            if not isinstance(old, dict):
                raise ValueError("not a JSON object")
        except (OSError, ValueError) as exc:
            raise SweepError(out, [f"--out {out}: {state_path} is not a sweep's state file ({exc}); choose another "
                                   "--out or delete the folder"]) from None
        if old.get("digest") != spec.digest:
            raise SweepError(out, [f"--out {out} holds the results of a different sweep ({old.get('name')}, digest "
                                   f"{old.get('digest')}; this one is {spec.digest}): choose another --out or "
                                   "delete the folder"])
    _write_nofollow(state_path, json.dumps({"name": spec.name, "digest": spec.digest, "samples": len(spec.samples)}))
    rec_path = os.path.join(out, "records.jsonl")
    by_key = {s.key: s for s in spec.samples}
    records = _read_records(rec_path, by_key, warn=lambda m: print(m, file=sys.stderr))
    todo = [s for s in spec.samples if s.key not in records]
    cosim_idx = _cosim_indices(spec)
    fmu_dir = os.path.join(out, "fmus")
    started = time.perf_counter()
    own = client is None
    cluster = None
    interrupted = None
    n_workers = None
    prog = None
    futures = {}
    try:
        if todo:
            if own:
                with deferred_signals():     # a signal while the cluster starts: acted on once it is whole
                    client, cluster = _client(scheduler, workers)
                if stop_requested() is not None:
                    raise Terminated(stop_requested())
            n_workers = len(client.scheduler_info().get("workers", {}))
            prog = _Progress(len(spec.samples), len(records)) if progress else None
            futures, new = _submit(client, spec, todo, cosim_idx, fmu_dir), 0
            sink = os.fdopen(open_nofollow(rec_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND), "w")
            with sink:
                for fut in as_completed(futures):
                    s = futures[fut]
                    try:
                        rec = fut.result()
                    except Exception as exc:  # noqa: BLE001 - a worker died or a task could not run
                        rec = {"index": s.index, "key": s.key, "design": s.design_label, "status": "error",
                               "error": f"{type(exc).__name__}: {exc}".replace("\n", " ")}
                        rec.update({f"axis:{k}": v for k, v in s.axes.items()})
                    series = rec.pop("series", None)
                    if series is not None:
                        sd = os.path.join(out, "series")
                        os.makedirs(sd, exist_ok=True)
                        _write_nofollow(os.path.join(sd, f"sample{s.index:05d}.csv"), series)
                        _write_nofollow(os.path.join(sd, f"sample{s.index:05d}.toml"), sample_scenario_text(spec, s, rec))
                    sink.write(json_dumps(rec) + "\n")
                    sink.flush()
                    os.fsync(sink.fileno())
                    records[s.key] = rec
                    del futures[fut]
                    if prog:
                        prog.update(rec["status"] != "ok")
                    new += 1
                    if stop_after is not None and new >= stop_after:
                        raise KeyboardInterrupt
    except KeyboardInterrupt as exc:
        n = signal_number(exc)
        interrupted = SweepInterrupted(
            f"sweep interrupted ({signal_name(n)}) after {len(records)} of {len(spec.samples)} samples; rerun the "
            f"same command with --out {out} to resume (completed samples are not rerun)", n)
        for fut in list(futures):
            try:
                fut.cancel()
            except Exception:  # noqa: BLE001 - the client may be closing already
                pass
    finally:
        if prog:
            prog.close()
        with deferred_signals():         # the client and the cluster are closed whole, whatever arrives
            for closer in ((client.close if own and client is not None else None),
                           (cluster.close if cluster is not None else None)):
                if closer is not None:
                    closer()
    wall = time.perf_counter() - started
    summary = write_outputs(spec, out, records, complete=interrupted is None, wall=wall, workers=n_workers,
                            ran=len(todo), interrupted=interrupted)
    if interrupted is not None:
        raise interrupted
    return summary


def _cosim_indices(spec: SweepSpec) -> set:
    n = len(spec.samples)
    if spec.metric == "cosim":
        return set(range(n))
    k = min(spec.check_subset, n)
    return {int(round(i * (n - 1) / max(k - 1, 1))) for i in range(k)} if k else set()


def _cached_or_submit(client, fmu_dir: str, tag: str, names, fn, *args):
    """Future of FMU bytes: from ``fmu_dir/tag`` when every file is there, else a build task (whose
    result the client stores there when it completes)."""
    d = os.path.join(fmu_dir, tag)
    paths = {n: os.path.join(d, f"{n}.fmu") for n in names}
    if all(os.path.exists(p) for p in paths.values()):
        return client.scatter({n: open(p, "rb").read() for n, p in paths.items()}, hash=False)

    fut = client.submit(_guarded, fn, *args, key=f"build-{tag}", pure=False, priority=10)

    def store(f):
        try:
            res = f.result()
        except Exception:  # noqa: BLE001 - the samples report the failure
            return
        if isinstance(res, dict):
            os.makedirs(d, exist_ok=True)
            for n, data in res.items():
                _write_nofollow_bytes(paths[n], data)     # beside and renamed, never through a link
    fut.add_done_callback(store)
    return fut


def _guarded(fn, *args):
    """Run a build task; a failure becomes its message (the samples that need it record it)."""
    try:
        return fn(*args)
    except Exception as exc:  # noqa: BLE001
        return f"{type(exc).__name__}: {exc}".replace("\n", " ")


def _submit(client, spec: SweepSpec, todo, cosim_idx, fmu_dir) -> dict:
    from .build import _source_hash

    src = _source_hash()[:12]
    nominal = spec.nominal.to_dict()
    roles = {os.path.splitext(os.path.basename(u.fmu))[0] for u in spec.scenario.units.values()}
    plant_names = sorted(roles - {"Controller"})
    scenario = (os.path.basename(spec.scenario.path), spec.scenario_text)
    plants, designs, futures = {}, {}, {}
    for s in todo:
        dkey = _blob_key(nominal, s.design, src)
        if dkey not in designs:
            designs[dkey] = _cached_or_submit(client, fmu_dir, f"controller_{dkey}", ["Controller"],
                                              build_controller_fmu, nominal, s.design)
        cosim = s.index in cosim_idx
        pf = None
        if cosim:
            true_plant = dict(nominal, **s.plant, **({"N": s.mesh} if s.mesh else {}))
            backend = str(s.design.get("backend", "pythonfmu"))
            pkey = _blob_key(true_plant, src, *([backend] if backend != "pythonfmu" else []))
            if pkey not in plants:
                plants[pkey] = _cached_or_submit(client, fmu_dir, f"plant_{pkey}", plant_names, build_plant_fmus,
                                                 true_plant, plant_names, backend)
            pf = plants[pkey]
        sd = {"index": s.index, "key": s.key, "axes": s.axes, "design_label": s.design_label, "plant": s.plant,
              "design": s.design, "simulation": s.simulation, "design_key": dkey,
              "channel": dict(s.channel, bonds=list(spec.channels)) if s.channel else {}, "unit": s.unit,
              "mesh": s.mesh}
        fut = client.submit(run_sample, sd, scenario, nominal, pf, designs[dkey], cosim, spec.keep, spec.metric,
                            key=f"sample-{s.key}", pure=False)
        futures[fut] = s
    return futures


# ===================================================================== outputs
def _table(spec: SweepSpec, records: dict) -> tuple:
    axis_cols = [f"axis:{a.name}" for a in spec.axes]
    rows = sorted(records.values(), key=lambda r: r["index"])
    cols = axis_cols + list(COLUMNS)
    return cols, rows


def write_outputs(spec: SweepSpec, out: str, records: dict, complete: bool, wall: float, workers, ran: int,
                  interrupted=None) -> dict:
    """sweep.csv, sweep.parquet (with pyarrow), sweep.json and the figures, from the records so far.

    Every file is written beside and renamed (never through a symbolic link); sweep.json says
    ``"status"``: ``complete``, ``incomplete`` or ``interrupted`` (with ``"signal"``).
    """
    from .lifecycle import json_dumps, signal_name

    cols, rows = _table(spec, records)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow([c.replace("axis:", "") for c in cols])
    for r in rows:
        w.writerow(["" if r.get(c) is None else r.get(c) for c in cols])
    _write_nofollow(os.path.join(out, "sweep.csv"), buf.getvalue())
    files = ["sweep.csv"]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = {}
        for c in cols:
            vals = [r.get(c) for r in rows]
            if all(v is None or isinstance(v, bool) for v in vals):
                table[c.replace("axis:", "")] = pa.array(vals, type=pa.bool_())
            elif all(v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)) for v in vals):
                table[c.replace("axis:", "")] = pa.array([None if v is None else float(v) for v in vals],
                                                         type=pa.float64())
            else:
                table[c.replace("axis:", "")] = pa.array([None if v is None else str(v) for v in vals],
                                                         type=pa.string())
        sink = pa.BufferOutputStream()
        pq.write_table(pa.table(table), sink)
        _write_nofollow_bytes(os.path.join(out, "sweep.parquet"), sink.getvalue().to_pybytes())
        files.append("sweep.parquet")
    except ImportError:
        pass
    summary = _summary(spec, rows, complete, wall, workers, ran)
    if any(a.kind in ("channel", "unit", "mesh") for a in spec.axes):
        summary["channel_maps"] = channel_maps(spec, rows)
    try:
        files += _figures(spec, out, rows)
        if "channel_maps" in summary:
            files += _channel_figures(spec, out, summary["channel_maps"])
    except Exception as exc:  # noqa: BLE001 - a figure problem must not lose the table
        summary["figure_error"] = f"{type(exc).__name__}: {exc}"
    summary["files"] = files + ["sweep.json", "records.jsonl"]
    summary["status"] = ("interrupted" if interrupted is not None else
                         "complete" if summary["complete"] else "incomplete")
    if interrupted is not None:
        summary["signal"] = signal_name(interrupted.signum)
    _write_nofollow(os.path.join(out, "sweep.json"), json_dumps(summary, indent=1) + "\n")
    return summary


def _write_nofollow_bytes(path: str, data: bytes) -> None:
    from .lifecycle import write_text_nofollow

    write_text_nofollow(path, data)


def _summary(spec, rows, complete, wall, workers, ran) -> dict:
    by_design = {}
    for label, settings in spec.designs:
        rs = [r for r in rows if r.get("design") == label]
        n_stable = sum(1 for r in rs if r.get("stable") is True)
        n_unstable = sum(1 for r in rs if r.get("stable") is False)
        by_design[label] = {"settings": settings, "samples": sum(1 for s in spec.samples if s.design_label == label),
                            "done": len(rs), "stable": n_stable, "unstable": n_unstable,
                            "undecided": len(rs) - n_stable - n_unstable,
                            "failed": sum(1 for r in rs if r.get("status") != "ok"),
                            "controller_passive": next((r.get("controller_passive") for r in rs
                                                        if r.get("controller_passive") is not None), None)}
    checked = [r for r in rows if r.get("stable_cosim") is not None and r.get("stable_eigen") is not None
               and r.get("cosim_decisive", True)]
    agree = sum(1 for r in checked if r["stable_cosim"] == r["stable_eigen"])
    headline = "; ".join(f"{lab}: stable in {d['stable']} of {d['samples']} samples"
                         + (f" ({d['undecided']} undecided)" if d["undecided"] else "") for lab, d in by_design.items())
    n_ok = sum(1 for r in rows if r.get("status") == "ok")
    return {"name": spec.name, "description": spec.description, "complete": complete and len(rows) == len(spec.samples),
            "samples": len(spec.samples), "done": len(rows), "ok": n_ok, "failed": len(rows) - n_ok,
            "metric": spec.metric, "stability_decided_by": ("eigenvalues of the co-simulated loop (its one-step "
            "map: true plant, nominal controller, delay lines, wave ends, actuator gains)" if any(
                r.get("eig_method") == "sampled" for r in rows) else "eigenvalues of the closed loop (true plant, "
            "nominal controller)") if spec.metric == "eigen" else "the co-simulation record (decay of the object "
            "outputs over the last two quarters)", "headline": headline, "designs": by_design,
            "eigen_vs_cosim": {"checked": len(checked), "agree": agree},
            "prediction_vs_cosim": _prediction_check(rows),
            "nominal_plant_fingerprint": spec.nominal.fingerprint(), "sampling": spec.method, "seed": spec.seed,
            "axes": [a.name for a in spec.axes], "backend": spec.backend, "backend_reason": spec.backend_reason,
            "wall_time_s": wall, "samples_run_now": ran, "workers": workers,
            "failures": [{"index": r["index"], "design": r.get("design"), "error": r.get("error")}
                         for r in rows if r.get("status") != "ok"][:50]}


def _is_nominal_gain(r) -> bool:
    return all(r.get(f"axis:g_{i}", 1.0) == 1.0 for i in (1, 2, 3))


def channel_maps(spec: SweepSpec, rows) -> dict:
    """Per design and bond kind: the verdict of every (delay, N) cell at nominal actuator gains, and the
    fraction of the actuator-gain draws (not the nominal one) that stay stable in each cell."""
    axes = {a.name: a for a in spec.axes}
    delays = list(axes["delay"].values) if "delay" in axes and axes["delay"].values else [None]
    meshes = list(axes["N"].values) if "N" in axes and axes["N"].values else [None]
    kinds = list(axes["bond_kind"].values) if "bond_kind" in axes and axes["bond_kind"].values else [None]
    out = {}
    for label, _ in spec.designs:
        for kind in kinds:
            cells, gains = [], []
            for d in delays:
                for n in meshes:
                    rs = [r for r in rows if r.get("design") == label and (kind is None or r.get("axis:bond_kind") == kind)
                          and (d is None or r.get("axis:delay") == d) and (n is None or r.get("axis:N") == n)]
                    nom = [r for r in rs if _is_nominal_gain(r)]
                    drawn = [r for r in rs if not _is_nominal_gain(r)]
                    v = nom[0] if nom else None
                    cells.append({"delay": d, "N": n, "stable": None if v is None else v.get("stable"),
                                  "eig_max_real": None if v is None else v.get("eig_max_real"),
                                  "stable_cosim": None if v is None else v.get("stable_cosim")})
                    if drawn:
                        gains.append({"delay": d, "N": n, "draws": len(drawn),
                                      "stable": sum(1 for r in drawn if r.get("stable") is True)})
            out[f"{label}/{kind or 'bonds'}"] = {"design": label, "bond_kind": kind, "nominal_gains": cells,
                                                 "gain_draws": gains}
    return out


def _channel_figures(spec: SweepSpec, out: str, maps: dict) -> list:
    """stability_delay_map.png (verdict per delay x mesh at nominal gains) and gain_robustness.png (stable
    fraction of the gain draws per delay x mesh), one panel per design (columns) and bond kind (rows)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    labels = [lab for lab, _ in spec.designs]
    kinds = sorted({m["bond_kind"] for m in maps.values()}, key=lambda k: (k != "direct", str(k)))
    files = []
    for name, what in (("stability_delay_map.png", "nominal_gains"), ("gain_robustness.png", "gain_draws")):
        if what == "gain_draws" and not any(m["gain_draws"] for m in maps.values()):
            continue
        fig, axs = plt.subplots(len(kinds), len(labels), figsize=(3.6 * len(labels), 3.0 * len(kinds)),
                                squeeze=False)
        for i, kind in enumerate(kinds):
            for j, lab in enumerate(labels):
                a = axs[i][j]
                m = maps[f"{lab}/{kind or 'bonds'}"]
                cells = m[what]
                ds = sorted({c["delay"] for c in cells}, key=lambda x: (x is None, x))
                ns = sorted({c["N"] for c in cells}, key=lambda x: (x is None, x))
                for c in cells:
                    x, y = ds.index(c["delay"]), ns.index(c["N"])
                    if what == "nominal_gains":
                        face = {True: "tab:green", False: "tab:red", None: "0.6"}[c["stable"]]
                        g = c["eig_max_real"]
                        text = "" if g is None else f"{g:+.1e}"
                    else:
                        frac = c["stable"] / c["draws"] if c["draws"] else 0.0
                        face = (1.0 - frac, 0.25 + 0.5 * frac, 0.2)
                        text = f"{c['stable']}/{c['draws']}"
                    a.add_patch(Rectangle((x - 0.5, y - 0.5), 1, 1, facecolor=face, edgecolor="white"))
                    a.text(x, y, text, ha="center", va="center", fontsize=6, color="white")
                a.set_xlim(-0.5, len(ds) - 0.5)
                a.set_ylim(-0.5, len(ns) - 0.5)
                a.set_xticks(range(len(ds)), ["" if d is None else f"{1e3 * d:g}" for d in ds], fontsize=7)
                a.set_yticks(range(len(ns)), ["" if n is None else str(n) for n in ns], fontsize=7)
                a.set_title(f"{lab}, {kind or 'bonds'} bonds", fontsize=9)
                if i == len(kinds) - 1:
                    a.set_xlabel("bond delay [ms]")
                if j == 0:
                    a.set_ylabel("true-plant mesh N")
        fig.suptitle(f"{spec.name}: " + ("verdict at nominal actuator gains (number: growth rate of the "
                                         "co-simulated loop, 1/s)" if what == "nominal_gains" else
                                         "stable fraction of the actuator-gain draws"), fontsize=10)
        fig.tight_layout()
        fig.savefig(os.path.join(out, name), dpi=110)
        plt.close(fig)
        files.append(name)
    return files


#: a co-simulation equals the recursion of its predicted one-step map when they differ by less than this
#: (relative to the peak of theta_b): then the map's eigenvalues are the co-simulation's
PREDICTION_TOL = 1e-8


def _prediction_check(rows) -> dict:
    errs = [r["prediction_error"] for r in rows if isinstance(r.get("prediction_error"), float)]
    return {"checked": len(errs), "agree": sum(1 for e in errs if e <= PREDICTION_TOL), "tolerance": PREDICTION_TOL,
            "max_error": max(errs) if errs else None}


def _heatmap(a, rs, ax_x, ax_y, colors) -> None:
    """Grid cells over two list axes: red unstable (any sample of the cell), grey failed or undecided,
    else green shaded by the cell's largest tail ratio (the number printed in the cell)."""
    from matplotlib.patches import Rectangle

    xv, yv = list(ax_x.values), list(ax_y.values)
    for i, x in enumerate(xv):
        for j, y in enumerate(yv):
            cell = [r for r in rs if r.get(f"axis:{ax_x.name}") == x and r.get(f"axis:{ax_y.name}") == y]
            if not cell:
                continue
            verdicts = [r.get("stable") for r in cell]
            if False in verdicts:
                face, text = colors[False], "unstable"
            elif None in verdicts:
                face, text = colors[None], "failed"
            else:
                tails = [r.get("tail_ratio") for r in cell if isinstance(r.get("tail_ratio"), (int, float))]
                tail = max(tails) if tails else None
                shade = 0.35 + 0.5 * (1 - min(1.0, tail)) if tail is not None else 0.6
                face, text = (0.1, shade, 0.2), (f"{tail:.2g}" if tail is not None else "")
            a.add_patch(Rectangle((i - 0.5, j - 0.5), 1, 1, facecolor=face, edgecolor="white"))
            a.text(i, j, text, ha="center", va="center", fontsize=6, color="white")
    a.set_xlim(-0.5, len(xv) - 0.5)
    a.set_ylim(-0.5, len(yv) - 0.5)
    a.set_xticks(range(len(xv)), [f"{v:g}" if isinstance(v, float) else str(v) for v in xv], fontsize=7)
    a.set_yticks(range(len(yv)), [f"{v:g}" if isinstance(v, float) else str(v) for v in yv], fontsize=7)


def _savefig(fig, path: str) -> None:
    """Save a sweep figure beside and rename it (never through a symbolic link)."""
    import matplotlib.pyplot as plt

    b = io.BytesIO()
    try:
        fig.savefig(b, dpi=110, format="png")
    finally:
        plt.close(fig)
    _write_nofollow_bytes(path, b.getvalue())


def _figures(spec: SweepSpec, out: str, rows) -> list:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    num_axes = [a for a in spec.axes if a.kind == "plant" or a.name == "step_size"
                or (a.values and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in a.values))]
    labels = [lab for lab, _ in spec.designs]
    colors = {True: "tab:green", False: "tab:red", None: "0.6"}

    def logish(vals):
        v = [x for x in vals if isinstance(x, (int, float)) and x > 0]
        return len(v) == len(vals) and v and max(v) / min(v) >= 10

    if len(num_axes) >= 2 and rows:
        ax_x, ax_y = num_axes[0], num_axes[1]
        fig, axs = plt.subplots(1, len(labels), figsize=(4.5 * len(labels), 4), squeeze=False, sharey=True)
        for k, lab in enumerate(labels):
            a = axs[0][k]
            rs = [r for r in rows if r.get("design") == lab]
            if ax_x.values is not None and ax_y.values is not None:
                _heatmap(a, rs, ax_x, ax_y, colors)
            else:
                for st in (True, False, None):
                    pts = [(r[f"axis:{ax_x.name}"], r[f"axis:{ax_y.name}"]) for r in rs if r.get("stable") is st]
                    if pts:
                        a.scatter(*zip(*pts), c=colors[st], marker="s", s=60,
                                  label={True: "stable", False: "unstable", None: "failed / undecided"}[st])
                xs = [r[f"axis:{ax_x.name}"] for r in rs]
                ys = [r[f"axis:{ax_y.name}"] for r in rs]
                if logish(xs):
                    a.set_xscale("log")
                if logish(ys):
                    a.set_yscale("log")
            a.set_xlabel(ax_x.name + (" / nominal" if ax_x.relative else ""))
            a.set_title(f"{lab}: stable {sum(1 for r in rs if r.get('stable') is True)}/{len(rs)}")
            a.grid(True, alpha=0.3)
        axs[0][0].set_ylabel(ax_y.name + (" / nominal" if ax_y.relative else ""))
        if axs[0][-1].get_legend_handles_labels()[0]:
            axs[0][-1].legend(loc="best", fontsize=8)
        fig.suptitle(f"{spec.name}: stability map (decided by {spec.metric}; number: largest theta_b tail ratio)")
        fig.tight_layout()
        _savefig(fig, os.path.join(out, "stability_map.png"))
        files.append("stability_map.png")
    if num_axes and rows:
        fig, axs = plt.subplots(1, len(num_axes), figsize=(4.5 * len(num_axes), 4), squeeze=False)
        for k, ax in enumerate(num_axes):
            a = axs[0][k]
            for lab in labels:
                pts = [(r[f"axis:{ax.name}"], r["tail_ratio"]) for r in rows
                       if r.get("design") == lab and isinstance(r.get("tail_ratio"), (int, float))]
                if pts:
                    a.scatter(*zip(*pts), label=lab, s=25, alpha=0.8)
            if logish([r[f"axis:{ax.name}"] for r in rows]):
                a.set_xscale("log")
            a.set_yscale("log")
            a.set_xlabel(ax.name + (" / nominal" if ax.relative else ""))
            a.set_ylabel("theta_b tail variance ratio (closed / open)")
            a.grid(True, which="both", alpha=0.3)
            if a.get_legend_handles_labels()[0]:
                a.legend(fontsize=8)
        fig.suptitle(f"{spec.name}: tail ratio against each axis")
        fig.tight_layout()
        _savefig(fig, os.path.join(out, "tail_ratio.png"))
        files.append("tail_ratio.png")
    if rows:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
        x = np.arange(len(labels))
        for st, off, name in ((True, -0.25, "stable"), (False, 0.0, "unstable"), (None, 0.25, "failed / undecided")):
            counts = [sum(1 for r in rows if r.get("design") == lab and r.get("stable") is st) for lab in labels]
            a1.bar(x + off, counts, width=0.25, color=colors[st], label=name)
        passive = {lab: next((r.get("controller_passive") for r in rows if r.get("design") == lab), None)
                   for lab in labels}
        a1.set_xticks(x, [f"{lab}\n({'passive' if passive[lab] else 'not certified passive'})" for lab in labels])
        a1.set_ylabel("samples")
        a1.legend(fontsize=8)
        data = [[r["tail_ratio"] for r in rows if r.get("design") == lab and isinstance(r.get("tail_ratio"), float)
                 and np.isfinite(r["tail_ratio"]) and r["tail_ratio"] > 0] for lab in labels]
        if any(data):
            a2.boxplot([d or [np.nan] for d in data])
            a2.set_xticks(x + 1, labels)
            a2.set_yscale("log")
        a2.set_ylabel("theta_b tail variance ratio")
        fig.suptitle(f"{spec.name}: controllers side by side")
        fig.tight_layout()
        _savefig(fig, os.path.join(out, "designs.png"))
        files.append("designs.png")
    return files


# ========================================================================= CLI
def _backends(spec: SweepSpec) -> str:
    """The units' backends the samples run, for the sweep's header (``native units (default: ...)``)."""
    used = sorted({s.design.get("backend", "pythonfmu") for s in spec.samples})
    if used == [spec.backend]:
        return f"{spec.backend} units ({spec.backend_reason})"
    return "units: " + " and ".join(used) + " (set by the designs or an axis)"


def sweep_cli(args) -> int:
    """``python -m orchestrator sweep``: exit 0 when every sample ran, 3 when some failed or the folder is in use
    (the holder named), 2 for bad input (options, sweep file, scheduler), 128 + N when stopped by signal N."""
    spec = load_sweep(args.sweep)
    if args.scheduler is None:
        check_workers(args.workers)        # before anything is written
    elif args.workers is not None:
        raise SweepOptionError("--workers", "--workers sets the local cluster's size; it cannot be used with "
                                            "--scheduler (the cluster has its own workers)")
    out = args.out or os.path.join("results", spec.name)
    print(f"sweep {spec.name}: {len(spec.samples)} samples ({len(spec.designs)} design(s), axes "
          f"{', '.join(a.name for a in spec.axes) or 'none'}; stability by {spec.metric}; {_backends(spec)}) -> {out}",
          file=sys.stderr)
    try:
        s = run_sweep(spec, out, scheduler=args.scheduler, workers=args.workers, progress=not args.quiet)
    except SweepInterrupted as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 128 + exc.signum
    print(f"{spec.name}: {s['done']} samples, {s['failed']} failed, in {s['wall_time_s']:.1f} s "
          f"({s['samples_run_now']} run now on {s['workers'] or 0} workers)")
    print(f"  {s['headline']}")
    if s["eigen_vs_cosim"]["checked"]:
        print(f"  eigenvalue and co-simulation verdicts agree on {s['eigen_vs_cosim']['agree']} of "
              f"{s['eigen_vs_cosim']['checked']} samples")
    pc = s.get("prediction_vs_cosim") or {}
    if pc.get("checked"):
        print(f"  the co-simulation equals the recursion of the predicted loop map on {pc['agree']} of "
              f"{pc['checked']} samples (largest difference {pc['max_error']:.1e} of the theta_b peak)")
    print(f"  wrote {out}/" + f", {out}/".join(s["files"]))
    if s["failed"]:
        print(f"warning: {s['failed']} sample(s) failed (status and message in sweep.csv); first: "
              f"{s['failures'][0]['error']}", file=sys.stderr)
        return 3
    return 0
