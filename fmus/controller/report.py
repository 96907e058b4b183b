"""The design report of a controller: the design, its checks, baselines and margins as one dict (numpy/scipy only).
"""
from __future__ import annotations

import time as _time

import numpy as np

import fmus.controller.baselines as BL
import fmus.controller.design as D
from fmus.controller.design import design_reduced_controller
from fmus.parameters import PlantParameters
from fmus.plant import assemble_plant


def design_report(params: PlantParameters, order: int = 4, state_weight=None, input_weight=None,
                  passivity=None, horizon: float = 100.0, *, theta_weight=None, energy_weight=None,
                  reduction=None, seed: int = 0, synthesis=None, observer_scale=None, static_gain=None,
                  refine_factor: int | None = None, baselines: bool = False, margins: bool = True):
    """Run the whole design chain; returns (report dict, ReducedDesign, Plant).

    ``None`` for a weight or option means its default (``fmus.controller.design.DEFAULT_*``).
    The report's ``checks`` say which claims hold and ``failed_checks`` gives one reason per
    failed claim; the caller decides whether a failure is an error. ``margins``: the robustness
    margins on the design mesh and on a refined true plant (``refine_factor`` x N;
    :func:`fmus.controller.baselines.margins_on_meshes`); ``baselines``: the comparison table
    (:func:`fmus.controller.baselines.baseline_suite`, needs 4N <= 400).
    """

    kw = {"state_weight": D.DEFAULT_STATE_WEIGHT if state_weight is None else state_weight,
          "input_weight": D.DEFAULT_INPUT_WEIGHT if input_weight is None else input_weight,
          "passivity": D.DEFAULT_PASSIVITY if passivity is None else passivity,
          "theta_weight": D.DEFAULT_THETA_WEIGHT if theta_weight is None else theta_weight,
          "energy_weight": D.DEFAULT_ENERGY_WEIGHT if energy_weight is None else energy_weight,
          "reduction": D.DEFAULT_REDUCTION if reduction is None else reduction,
          "synthesis": D.DEFAULT_SYNTHESIS if synthesis is None else synthesis,
          "observer_scale": D.DEFAULT_OBSERVER_SCALE if observer_scale is None else observer_scale,
          "static_gain": static_gain}
    rf = BL.DEFAULT_REFINE_FACTOR if refine_factor is None else int(refine_factor)
    if rf < 1:
        raise D.DesignError(f"refine factor must be an integer >= 1; got {refine_factor!r}")
    if baselines and 4 * params.N > D.DENSE_MAX_STATES:
        raise D.DesignError(f"--baselines needs the dense design model: 4N <= {D.DENSE_MAX_STATES} (N <= "
                            f"{D.DENSE_MAX_STATES // 4}); got N = {params.N}")
    plant = assemble_plant(params)
    d = design_reduced_controller(plant, order, horizon=horizon, seed=seed, **kw)
    t0 = _time.perf_counter()
    margin_report = BL.margins_on_meshes(params, d.controller, rf) if margins else None
    if margins:
        d.timings["margins"] = _time.perf_counter() - t0
    base_rows = None
    if baselines:
        t0 = _time.perf_counter()
        designs = {f"this design ({kw['synthesis']}, order {d.order})": d.controller}
        if kw["synthesis"] != "paper" or kw["reduction"] != "ecm":
            designs[f"paper synthesis, ECM, order {order} (project default)"] = design_reduced_controller(
                plant, order, full_checks=False, horizon=horizon, **{k: v for k, v in kw.items() if k not in
                                                                      ("synthesis", "reduction", "observer_scale",
                                                                       "static_gain")}).controller
        if kw["synthesis"] != "paper" or kw["reduction"] != "phirka":
            designs[f"pH-IRKA + paper synthesis, order {order}"] = design_reduced_controller(
                plant, order, full_checks=False, horizon=horizon, seed=seed, reduction="phirka",
                **{k: v for k, v in kw.items() if k not in ("synthesis", "reduction", "observer_scale",
                                                             "static_gain")}).controller
        if kw["synthesis"] != "pr-lqg":
            designs[f"positive-real LQG (pr-lqg, alpha {kw['observer_scale']:g}), order {order}"] = \
                design_reduced_controller(plant, order, full_checks=False, horizon=horizon, synthesis="pr-lqg",
                                          observer_scale=kw["observer_scale"],
                                          **{k: v for k, v in kw.items() if k not in
                                             ("synthesis", "reduction", "observer_scale", "static_gain")}).controller
        base_rows = BL.baseline_suite(plant, designs, float(kw["theta_weight"]), float(kw["input_weight"]), order,
                                      rf, horizon)
        d.timings["baselines"] = _time.perf_counter() - t0
    d.baseline_rows = base_rows
    cert = d.certificate
    m = d.metrics
    rc_raw = float(np.linalg.eigvalsh(d.reduced.Rc_raw)[0])
    report = {
        "characteristic_values": [float(x) for x in d.mu],
        "riccati_residual": d.full.riccati_residual if d.full is not None else None,
        "riccati_residual_reduced": d.reduced.riccati_residual,
        "Qv_min_eig": d.full.Qv_min_eig if d.full is not None else None,
        "balancing_error": d.balancing_error if np.isfinite(d.balancing_error) else None,
        "order": d.order,
        "reduction": d.reduction,
        "reduction_info": d.reduction_info,
        "state_weight": kw["state_weight"],
        "input_weight": kw["input_weight"],
        "theta_weight": kw["theta_weight"],
        "energy_weight": kw["energy_weight"],
        "passivity": kw["passivity"],
        "synthesis": kw["synthesis"],
        "observer_scale": kw["observer_scale"] if kw["synthesis"] == "pr-lqg" else None,
        "static_gain": d.reduction_info.get("static_gain") if kw["synthesis"] == "static" else None,
        "weights": (f"Qt = {kw['theta_weight']:g} c_theta^T c_theta + {kw['energy_weight']:g} Q + "
                    f"{kw['state_weight']:g} I, Rt = Rw = {kw['input_weight']:g} I"),
        "controller": {
            "passive": cert["passive"],
            "Rc_min_eig": cert["Rc_min_eig"],
            "Rc_min_eig_before_enforcement": rc_raw,
            "popov_min": cert["popov_min"],
            "popov_argmin": cert["popov_argmin"],
            "popov_grid_points": cert["grid_points"],
            "passivity_enforced": d.passivity_enforced,
        },
        "closed_loop_max_real_part": d.closed_loop_max_real_part,
        "open_loop_max_real_part": (None if not np.isfinite(d.open_loop_max_real_part)
                                    else d.open_loop_max_real_part),
        "route": d.route,
        "theta_b_tail_ratio": m["theta_b_tail_ratio"],
        "theta_b_deviation_ratio": m["theta_b_deviation_ratio"],
        "theta_b": {"closed": m["closed_response"], "open": m["open_response"]},
        "slowest_controlled_mode": d.slowest_mode,
        "full_order": d.full_checks,
        "checks": d.checks,
        "failed_checks": d.failed_checks,
        "passed": not d.failed_checks,
        "horizon": horizon,
        "timings": d.timings,
        "plant_fingerprint": params.fingerprint(),
        "margins": margin_report,
        "baselines": None if base_rows is None else [{k: v for k, v in r.items() if k != "step"} for r in base_rows],
        "baseline_verdict": None if base_rows is None else baseline_verdict(base_rows),
    }
    return _json_safe(report), d, plant


#: Figures of the baseline comparison and whether larger is better.
VERDICT_FIGURES = (("tail_ratio", False), ("settling_5", False), ("settling_2", False), ("peak", False),
                   ("cost", False), ("delay_margin", True), ("delay_margin_refined", True), ("disk_margin", True))


def _figure(row, name):
    f = row["figures"]
    if name in f:
        v = f[name]
        return abs(v) if name == "peak" else v
    mg = row["margins"]["refined" if name.endswith("_refined") else "design"]
    v = mg.get(name.replace("_refined", ""))
    if name.startswith("delay_margin") and v is None and "skipped" not in mg:
        return float("inf")            # no crossing: infinite delay margin
    return v


def baseline_verdict(rows) -> dict:
    """Which candidate is best on each figure, and every baseline that beats this design (row 0) on more
    than half of the figures: ``{"best": {figure: label}, "beats_design": [(label, wins, of)], "lines": [...]}``."""
    best, beats = {}, []
    for name, larger in VERDICT_FIGURES:
        vals = [(_figure(r, name), r["label"]) for r in rows]
        vals = [(v, lab) for v, lab in vals if v is not None and np.isfinite(v if v is not None else np.nan)
                or (v == float("inf") and larger)]
        if vals:
            best[name] = (max if larger else min)(vals, key=lambda x: x[0])[1]
    me = rows[0]
    for r in rows[1:]:
        wins = total = 0
        for name, larger in VERDICT_FIGURES:
            a, b = _figure(me, name), _figure(r, name)
            if a is None or b is None:
                continue
            total += 1
            wins += (b > a) if larger else (b < a)
        if total and wins > total / 2:
            beats.append([r["label"], wins, total])
    lines = [f"{lab} beats this design on {w} of {t} figures" for lab, w, t in beats]
    return {"best": best, "beats_design": beats, "lines": lines}


def _json_safe(v):
    """Non-finite floats become None (JSON has no inf/nan): a settling time of None means not settled."""
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, (float, np.floating)):
        return float(v) if np.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def controller_info(report: dict) -> dict:
    """The part of a design report stored with the controller (controller.json, Controller.fmu)."""
    keys = ("order", "reduction", "reduction_info", "weights", "theta_weight", "energy_weight", "state_weight",
            "input_weight", "passivity", "synthesis", "controller", "closed_loop_max_real_part", "theta_b_tail_ratio",
            "theta_b_deviation_ratio", "theta_b", "checks", "failed_checks", "passed", "horizon")
    return {k: report[k] for k in keys}
