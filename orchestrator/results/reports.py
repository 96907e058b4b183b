"""Reports behind the ``model``, ``reference`` and ``design`` subcommands."""
from __future__ import annotations

import os

import numpy as np

from fmus.controller.design import TAIL_RATIO_FLOOR as TAIL_FLOOR
from fmus.controller.design import transfer_function
from fmus.controller.model import controller_to_dict
from fmus.controller.report import controller_info
from fmus.packaging.files import write_text_nofollow
from fmus.parameters import PlantParameters
from fmus.plant import assemble_plant
from orchestrator.results.plots import plot_baselines, plot_characteristic_values, plot_frequency_responses, plot_series
from orchestrator.store.files import json_dumps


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
        plot_baselines(os.path.join(out, "baselines.png"), rows)
