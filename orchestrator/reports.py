"""Reports behind the ``model``, ``reference`` and ``design`` subcommands."""
from __future__ import annotations

import json
import os

import numpy as np

from fmus.controller.design import TAIL_RATIO_FLOOR as TAIL_FLOOR
from fmus.controller.design import design_reduced_controller, transfer_function
from fmus.controller.model import controller_to_dict
from fmus.parameters import PlantParameters
from fmus.plant import assemble_plant
from fmus.reference import simulate


def model_summary(params: PlantParameters) -> dict:
    """Dimensions, spectrum and structure of the plant on every level."""
    plant = assemble_plant(params)
    fom, elim, res = plant.fom, plant.eliminated, plant.restricted
    lam = np.linalg.eigvals(res.A)
    f = np.sort(np.abs(lam.imag[lam.imag > 1e-9 * max(1.0, np.abs(lam).max())]))
    structure = {}
    for name, s in (("constrained", fom), ("eliminated", elim), ("restricted", res)):
        r = s.report
        structure[name] = {"skew_error": r["skew_error"], "R_min_eig": r["R_min_eig"], "Q_min_eig": r["Q_min_eig"]}
    return {
        "elements": params.N,
        "states": fom.nstates,
        "constraints": fom.nconstraints,
        "constrained_states": elim.nstates,
        "conserved_quantities": int(plant.conserved.shape[1]),
        "design_states": res.nstates,
        "inputs": list(res.input_names),
        "max_real_part": float(lam.real.max()),
        "frequencies": [float(x) for x in f],
        "structure": structure,
        "parameters": params.to_dict(),
        "fingerprint": params.fingerprint(),
    }


def format_model_summary(s: dict) -> str:
    lines = [
        f"Timoshenko beam + object, N = {s['elements']} elements (fingerprint {s['fingerprint']})",
        f"  states (constrained pH descriptor system): {s['states']}  constraints (clamp): {s['constraints']}",
        f"  after multiplier elimination: {s['constrained_states']} states, "
        f"{s['conserved_quantities']} conserved quantities",
        f"  design model (zero level set): {s['design_states']} states, inputs {', '.join(s['inputs'])}",
        f"  max real part of eigenvalues: {s['max_real_part']:.3e}",
        "  lowest frequencies [rad/s]: " + ", ".join(f"{x:.4f}" for x in s["frequencies"][:6]),
        "  structure (skew error, min eig R, min eig Q):",
    ]
    for name, r in s["structure"].items():
        lines.append(f"    {name:12s} {r['skew_error']:.2e}  {r['R_min_eig']:+.2e}  {r['Q_min_eig']:.3e}")
    return "\n".join(lines)


def run_reference(params: PlantParameters, stop_time: float, step_size: float, out: str) -> dict:
    """Open-loop unit-step response of all torques; writes reference.csv and reference.png."""
    from .plots import plot_series

    plant = assemble_plant(params)
    m = plant.fom.ninputs
    res = simulate(plant, stop_time, step_size, inputs=np.ones(m), method="exact")
    mid = simulate(plant, stop_time, step_size, inputs=np.ones(m), method="midpoint")
    os.makedirs(out, exist_ok=True)
    cols = {
        "time": res["time"],
        "theta_b": res["theta_b"],
        "theta_b_midpoint": mid["theta_b"],
        "F_a": res["F_a"],
        "T_a": res["T_a"],
        "H": res["H"],
        "H_midpoint": mid["H"],
        "E_in_midpoint": mid["E_in"],
        "E_diss_midpoint": mid["E_diss"],
    }
    from .lifecycle import write_csv_columns

    write_csv_columns(os.path.join(out, "reference.csv"), cols)   # shortest-repr numbers, no -0
    plot_series(os.path.join(out, "reference.png"), res["time"],
                {"exact": res["theta_b"], "implicit midpoint": mid["theta_b"]},
                "angular position at b [rad]", f"Open-loop unit step torques, N = {params.N}")
    return {"steps": len(res["time"]) - 1, "theta_b_final": float(res["theta_b"][-1]),
            "max_midpoint_balance_error": float(np.nanmax(np.abs(mid["E_balance_error"])))}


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
    import fmus.controller.baselines as BL
    import fmus.controller.design as D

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
    import time as _time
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


def _s(v):
    return v if isinstance(v, str) else ("not settled" if v is None else f"{v:.3g} s")


def format_design_report(report: dict) -> str:
    """Text form of a design report (the header says whether the design met its checks)."""
    c = report["controller"]
    ns = lambda v: "not settled" if v is None else v
    th = {k: ns(v) for k, v in report["theta_b"]["closed"].items()}
    op = {k: ns(v) for k, v in report["theta_b"]["open"].items()}
    kind = "passive" if c["passive"] else "NOT certified passive"
    status = "all checks passed" if report["passed"] else "FAILED: " + ", ".join(
        k for k, v in report["checks"].items() if not v)
    syn = report.get("synthesis", "paper")
    what = {"paper": f"reduced LQG controller, order {report['order']}, reduction {report['reduction']}",
            "pr-lqg": f"positive-real LQG controller (passive by construction, alpha {report.get('observer_scale')}), "
                      f"order {report['order']}, reduction {report['reduction']}",
            "static": f"static collocated rate feedback k = {report.get('static_gain') or 0:.4g} (pH lag realisation)"}[syn]
    lines = []
    verdict = report.get("baseline_verdict")
    if verdict:
        for line in verdict["lines"]:
            lines.append(f"BASELINE WINS: {line} (table below)")
    lines += [f"{what} ({kind}): {status}",
              f"  weights: {report['weights']}; passivity {report['passivity']}; synthesis {syn}"]
    if report["riccati_residual"] is not None:
        lines.append(f"  Riccati residual {report['riccati_residual']:.2e}")
    if report["characteristic_values"]:
        lines.append("  characteristic values: " + ", ".join(f"{x:.4g}" for x in report["characteristic_values"][:8])
                     + " ...")
    if report["reduction_info"] and "seed" in report["reduction_info"]:
        ri = report["reduction_info"]
        lines.append(f"  pH-IRKA: seed {ri['seed']}, {ri['iterations']} iterations, converged {ri['converged']}")
    lines.append(f"  passive: {c['passive']} (min eig Rc {c['Rc_min_eig']:.3e}, before enforcement "
                 f"{c['Rc_min_eig_before_enforcement']:.3e}; Popov min {c['popov_min']:.3e} at "
                 f"{c['popov_argmin']:.3g} rad/s; enforcement {'used' if c['passivity_enforced'] else 'not used'})")
    how = "exact" if "dense" in report["route"]["design_model"] else "sparse midpoint + Richardson"
    lines.append(f"  theta_b step (full plant, {how}, T = {report['horizon']:g} s): peak {th['peak']:.4g} rad at "
                 f"{th['peak_time']:.3g} s; settling 5 % {_s(th['settling_5'])}, 2 % {_s(th['settling_2'])} "
                 f"(open loop: {_s(op['settling_5'])}, {_s(op['settling_2'])})")
    lines.append(f"  tail ratio {report['theta_b_tail_ratio']:.3e} (floor {TAIL_FLOOR:g}); deviation ratio "
                 f"{report['theta_b_deviation_ratio']:.3e}")
    sm = report["slowest_controlled_mode"] or {"real_part": float("nan"), "time_constant": None, "frequency": float("nan")}
    lines.append(f"  slowest mode visible in theta_b: Re {sm['real_part']:.3e} (time constant {'none: unstable' if sm['time_constant'] is None else _s(sm['time_constant'])}, "
                 f"{sm['frequency']:.3g} rad/s); closed-loop max real part {report['closed_loop_max_real_part']:.3e} "
                 f"(open loop {report['open_loop_max_real_part'] if report['open_loop_max_real_part'] is None else format(report['open_loop_max_real_part'], '.3e')}; "
                 "dominated by untouched grid modes)")
    f = report["full_order"]
    if f:
        ref = ("n/a" if f["Pf_reference_rel_diff"] is None else f"{f['Pf_reference_rel_diff']:.1e}")
        lines.append(f"  full order: min eig Qv {f['Qv_min_eig']:.3e}; A - F C max Re {f['observer_max_real_part']:.3e} "
                     f"(Pf stabilising: {f['Pf_is_stabilising']}, vs scipy {ref}); controller max Re "
                     f"{f['controller_max_real_part']:.3e}, passive {f['controller_passive']}; closed loop max Re "
                     f"{f['closed_loop_max_real_part']:.3e}")
    if report.get("margins"):
        lines += format_margins(report["margins"])
    if report.get("baselines"):
        lines += format_baselines(report["baselines"])
    for reason in report["failed_checks"]:
        lines.append(f"  failed: {reason}")
    return "\n".join(lines)


def _ms(v):
    return "inf" if v is None else f"{1e3 * v:.3g} ms"


def _gm(g):
    return f"[{g[0]:.3g}, {'inf' if g[1] is None else format(g[1], '.3g')}]"


def format_margins(mg: dict) -> list:
    """Margin lines, design mesh and refined true plant side by side."""
    out = ["  margins (continuous loop; docs/design_report.md#margins):   " +
           " | ".join(f"N = {m['N']}" + (" (refined)" if key == "refined" else " (design)")
                      for key, m in mg.items() if m.get("N"))]
    cols = [m for m in mg.values() if "skipped" not in m]
    for key, m in mg.items():
        if "skipped" in m:
            out.append(f"    {key} mesh: {m['skipped']}")
    if not cols:
        return out
    rows = [("input delay margin", lambda m: _ms(m["delay_margin"])),
            ("per-channel gain margins", lambda m: ", ".join(_gm(g) for g in m["gain_margins"])),
            ("simultaneous gain margin", lambda m: _gm(m["simultaneous_gain_margin"])),
            ("disk margin (multiloop; per loop)", lambda m: f"{m['disk_margin']:.3g}; " +
             ", ".join(f"{a:.3g}" for a in m["disk_margins_loop"])),
            ("closed-loop decay rate [1/s]", lambda m: f"{m['decay_rate']:.3g}"),
            ("controller passivity index nu / rho", lambda m: f"{m['passivity_index']['nu']:.3g} / "
             f"{'n/a' if m['passivity_index']['rho'] is None else format(m['passivity_index']['rho'], '.3g')} "
             f"({m['passivity_index']['kind']}, {'strict' if m['passivity_index']['strict'] else 'not strict'})")]
    for name, f in rows:
        out.append(f"    {name}: " + " | ".join(f(m) for m in cols))
    return out


def format_baselines(rows) -> list:
    out = ["  baselines (same plant, exact step response; cost = H2 cost of unit torque impulses, "
           "theta weight and Rt of the design):",
           "    " + " | ".join(["candidate", "tail", "settle 5 %", "settle 2 %", "peak", "cost",
                                "delay margin design/refined", "disk margin"])]
    for r in rows:
        f, md, mr = r["figures"], r["margins"]["design"], r["margins"]["refined"]
        out.append("    " + " | ".join([r["label"], f"{f['tail_ratio']:.3g}", _s(f["settling_5"]), _s(f["settling_2"]),
                                        f"{f['peak']:.4g}", f"{f['cost']:.4g}" if f["cost"] is not None else "inf",
                                        f"{_ms(md.get('delay_margin'))} / {_ms(mr.get('delay_margin')) if 'skipped' not in mr else 'n/a'}",
                                        f"{md.get('disk_margin', float('nan')):.3g}"]))
    return out


def write_design_outputs(out: str, report: dict, d, plant, params: PlantParameters, controller: bool = True) -> None:
    """design.json, the PNG figures and (when ``controller``) controller.json."""
    from .plots import plot_characteristic_values, plot_frequency_responses, plot_series

    from .lifecycle import json_dumps, write_text_nofollow

    os.makedirs(out, exist_ok=True)
    # standard JSON (non-finite numbers null, flagged), written beside and renamed: never through a link
    write_text_nofollow(os.path.join(out, "design.json"), json_dumps(report, indent=1))
    ctrl_path = os.path.join(out, "controller.json")
    if controller:
        write_text_nofollow(ctrl_path, json_dumps(controller_to_dict(d.controller, params, controller_info(report)),
                                                  indent=1))
    elif os.path.exists(ctrl_path):
        os.remove(ctrl_path)     # never leave a controller from an earlier design looking current
    if len(d.mu):
        plot_characteristic_values(os.path.join(out, "characteristic_values.png"), d.mu, d.order)
    w = np.logspace(-2, 2, 800)
    sv = lambda s: np.array([np.linalg.svd(G, compute_uv=False)[0] for G in transfer_function(s, w)])
    big = d.design_plant is not None and d.design_plant is not plant.__dict__.get("restricted")
    ref_plant = d.design_plant if d.design_plant is not None else plant.restricted
    curves = {"plant": {("plant, modal projection (%d states)" % ref_plant.nstates if big
                         else "full design plant (4N states)"): sv(ref_plant)},
              "controller": {f"reduced controller (r = {d.order})": sv(d.controller)}}
    if d.reduced_plant is not None:
        curves["plant"][f"reduced plant ({d.reduction}, r = {d.order})"] = sv(d.reduced_plant)
    if d.full is not None:
        curves["controller"]["full-order LQG controller (same weights)"] = sv(d.full.controller)
    plot_frequency_responses(os.path.join(out, "singular_values.png"), w, curves)
    m = d.metrics
    plot_series(os.path.join(out, "step_response.png"), m["t"],
                {"open loop": m["open"], f"closed loop, reduced controller (r = {d.order})": m["closed"]},
                "angular position at b [rad]", "Unit step torques (paper Fig. 4), full plant")
    rows = getattr(d, "baseline_rows", None)
    if rows:
        from .plots import plot_baselines
        plot_baselines(os.path.join(out, "baselines.png"), rows)
