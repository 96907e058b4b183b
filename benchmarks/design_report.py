"""Regenerate docs/design_report.md and docs/figures/design_convergence.png (issue 10).

Every number in the design report is computed here (the cost tables come from
benchmarks/bench_design.py, written to docs/design_cost.md). Deterministic: pH-IRKA starts
from numpy.random.default_rng(seed).

Run: python benchmarks/design_report.py [--out docs/design_report.md] [--quick]
"""
import argparse
import json
import os
import re
import time

import numpy as np

from fmus.controller.design import (DEFAULT_INPUT_WEIGHT, DEFAULT_THETA_WEIGHT, DENSE_MAX_STATES, MODAL_EIGENVALUES,
                                    PREVIOUS_DEFAULT, TAIL_RATIO_FLOOR, design_reduced_controller, design_weights,
                                    full_order_checks, q_conjugated_lqg, transfer_function)
from fmus.parameters import PlantParameters
from fmus.plant import assemble_plant

NS = [10, 20, 50, 100, 200]


def fmt(x, p=3):
    if x is None:
        return "n/a"
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    if isinstance(x, str):
        return x
    if not np.isfinite(x):
        return "inf" if x > 0 else "-inf" if x < 0 else "nan"
    return f"{x:.{p}g}"


def table(header, rows):
    out = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def previous(plant, **kw):
    p = dict(PREVIOUS_DEFAULT)
    return design_reduced_controller(plant, 4, p["state_weight"], p["input_weight"], p["passivity"],
                                     theta_weight=p["theta_weight"], energy_weight=p["energy_weight"], **kw)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/design_report.md")
    ap.add_argument("--quick", action="store_true", help="N = 10, 20 only (for a smoke test of the script)")
    ap.add_argument("--ns", type=int, nargs="+", default=None, metavar="N",
                    help=f"meshes of the report (default {' '.join(map(str, NS))}; the first must be 10)")
    a = ap.parse_args()
    Ns = [10, 20] if a.quick else (sorted(a.ns) if a.ns else NS)
    t_start = time.perf_counter()
    plants = {N: assemble_plant(PlantParameters(N=N)) for N in Ns}
    S = []     # sections

    # ------------------------------------------------------------ defaults on every mesh
    designs = {N: design_reduced_controller(plants[N], full_checks=N <= 100) for N in Ns}
    rows = []
    for N, d in designs.items():
        r = d.metrics["closed_response"]
        sm = d.slowest_mode
        rows.append([N, 4 * N, "dense" if 4 * N <= DENSE_MAX_STATES else "modal",
                     ", ".join(f"{m:.3f}" for m in d.mu[:4]),
                     fmt(float(np.linalg.eigvalsh(d.reduced.Rc_raw)[0])), fmt(d.certificate["passive"]),
                     fmt(d.metrics["theta_b_tail_ratio"]), fmt(d.metrics["theta_b_deviation_ratio"]),
                     f"{r['peak']:.4f} ({r['peak_time']:.2f})", fmt(r["settling_5"]), fmt(r["settling_2"]),
                     f"{fmt(sm.get('real_part'))} ({fmt(sm.get('time_constant'))} s)",
                     fmt(d.closed_loop_max_real_part), fmt(not d.failed_checks)])
    open_r = designs[Ns[0]].metrics["open_response"]
    S.append("## Defaults on every mesh\n\n"
             f"Weights `Qt = {DEFAULT_THETA_WEIGHT:g} c_theta^T c_theta` (no energy or coordinate term), "
             f"`Rt = Rw = {DEFAULT_INPUT_WEIGHT:g} I`, order 4, ECM reduction, passivity `enforce`. Figures of the "
             "angular position at b after unit step torques on the full plant over T = 100 s "
             "(`fmus.metrics`: tail ratio = variance closed/open on [T/2, T]; settling to 5 % / 2 % of the final "
             "value). Open loop: 5 % settling "
             f"{fmt(open_r['settling_5'])} s, 2 % {fmt(open_r['settling_2'])} s (N = {Ns[0]}).\n\n"
             + table(["N", "design states", "route", "mu_1..4", "min eig Rc before enforcement", "certified passive",
                      "tail ratio", "deviation ratio", "peak [rad] (time [s])", "5 % settling [s]",
                      "2 % settling [s]", "slowest visible mode: Re (time constant)", "closed-loop max Re",
                      "all checks"], rows)
             + "\n\nThe leading characteristic values converge with the mesh and the time-domain figures do not "
               "depend on N; the closed-loop max real part does (it is set by grid modes the controller does not "
               f"touch, {fmt(designs[max(Ns)].closed_loop_max_real_part)} at N = {max(Ns)}), which is why designs are "
               "ranked by the time-domain figures. The slowest "
               "*visible* mode is the closed-loop eigenvalue with the largest real part among those whose "
               "amplitude in the theta_b step response is at least 1 % of the largest "
               "(`fmus.controller.design.slowest_visible_mode`). The unprojected reduced controller always has an "
               "indefinite Rc at these weights; the passivity enforcement (Rc replaced by its positive "
               "semidefinite part) is therefore part of the default and is reported.")

    # ------------------------------------------------------------ why these weights
    wrows = []
    for N in [n for n in (100, 200) if n in plants]:
        p = plants[N]
        for label, kw in (("theta only (default)", {}), ("+ 1e-6 x energy", {"energy_weight": 1e-6}),
                          ("+ 1e-4 x identity", {"state_weight": 1e-4})):
            d = design_reduced_controller(p, full_checks=False, model="dense", **kw)
            wrows.append([N, label, ", ".join(f"{m:.3f}" for m in d.mu[:4]), fmt(d.metrics["theta_b_tail_ratio"]),
                          fmt(d.metrics["closed_response"]["settling_5"])])
    prev_rows = []
    for N in [n for n in (10, 20, 50, 100) if n in plants]:
        d = previous(plants[N], full_checks=False)
        prev_rows.append([N, ", ".join(f"{m:.3f}" for m in d.mu[:4]), fmt(d.certificate["passive"]),
                          fmt(d.metrics["theta_b_tail_ratio"]), fmt(d.metrics["closed_response"]["settling_5"]),
                          "; ".join(k for k, v in d.checks.items() if not v) or "none"])
    S.append("## Why these weights\n\n"
             "The LQG cost is `int theta_w theta_b^2 + energy_w 2H + state_w |zeta|^2 + u^T Rt u dt` "
             "(`fmus.controller.design.design_weights`). The angular position at b and the stored energy H are "
             "physical quantities that converge with the mesh, so the same `--theta-weight` and "
             "`--energy-weight` mean the same continuous problem at every N; `--state-weight` weights the "
             "Euclidean norm of the design coordinates, which depends on the mesh, and is kept only to reproduce "
             "earlier designs. The previous default (`Qt = I` in design coordinates, `Rt = 1e-3 I`, "
             "`--passivity check`; `--theta-weight 0 --state-weight 1 --input-weight 1e-3 --passivity check`):\n\n"
             + table(["N", "mu_1..4", "passive under check", "tail ratio", "5 % settling [s]", "failed checks"],
                     prev_rows)
             + "\n\nA regularising term is not needed (the plant is asymptotically stable, so a rank-one "
               "`Qt` has a stabilising Riccati solution) and is harmful on fine meshes: any full-rank state weight "
               "also weights the nearly undamped grid modes (the beam is lossless; only the object damps), whose "
               "cost-to-go grows as their damping vanishes with N, so their characteristic values climb past the "
               "physical ones (dense design, same Rt):\n\n"
             + (table(["N", "state weight", "mu_1..4", "tail ratio", "5 % settling [s]"], wrows) if wrows else
                "(skipped with --quick)")
             + "\n\nSo the default has no regularising term; `--energy-weight` is offered for users who want to "
               "penalise the total energy, with this caveat.")

    # ------------------------------------------------------------ full-order checks
    frows = []
    def frow(label, N, chk):
        frows.append([label, N, fmt(chk["Qv_min_eig"]), fmt(chk["observer_max_real_part"]), chk["observer_unstable"],
                      fmt(chk["Pf_is_stabilising"]), fmt(chk["Pf_reference_rel_diff"]),
                      fmt(chk["controller_max_real_part"]), fmt(chk["controller_Rc_min_eig"]),
                      fmt(chk["closed_loop_max_real_part"])])
    for N, d in designs.items():
        if d.full_checks and N <= 100:
            frow("default", N, d.full_checks)
    s10 = plants[10].restricted
    prev_chk = full_order_checks(q_conjugated_lqg(s10, 1.0, 1e-3))
    frow("previous default (Qt = I, Rt = 1e-3)", 10, prev_chk)
    for rt in (1e-3, 1e-2, 1.0):
        frow(f"theta weight 100, Rt = {rt:g}", 10,
             full_order_checks(q_conjugated_lqg(s10, design_weights(plants[10]), rt)))
    if 50 in plants:
        rt1 = full_order_checks(q_conjugated_lqg(plants[50].restricted, design_weights(plants[50]), 1.0))
        frow("theta weight 100, Rt = 1", 50, rt1)
    stab = [N for N, d in designs.items() if d.full_checks and d.full_checks["Pf_is_stabilising"]]
    unstab = [N for N, d in designs.items() if d.full_checks and not d.full_checks["Pf_is_stabilising"]]
    S.append("## Full-order checks (Theorem 1 at full order)\n\n"
             "`Pf = Q^-1 Pc Q^-1` always solves the filter Riccati equation with the implied `Qv`; whether it is the "
             "*stabilising* solution is checked by the spectrum of `A - F C` and against scipy's stabilising solution "
             "of the same equation (`scipy.linalg.solve_continuous_are`, for 4N <= 200). `design --json` reports these "
             "under `full_order`.\n\n"
             + table(["weights", "N", "min eig Qv", "A - F C max Re", "unstable A - F C", "Pf stabilising",
                      "rel. diff. to scipy", "full controller max Re", "full controller min eig Rc",
                      "full closed loop max Re"], frows)
             + "\n\nAt the previous default `Qv` is indefinite, `Pf` is not the stabilising solution "
               f"({prev_chk['observer_unstable']} unstable observer eigenvalues), and the full-order controller and "
               "closed loop are unstable. At the default weights `Qv` is indefinite on every mesh; `Pf` is the "
               f"stabilising filter solution for N = {', '.join(map(str, stab)) or 'none'} and not for N = "
               f"{', '.join(map(str, unstab)) or 'none'} (there `A - F C` and the full-order closed loop have an "
               "unstable eigenvalue). The full-order controller is unstable and not passive (indefinite `Rc`) "
               "throughout. None of this carries over to the reduced controller, which is a different system: "
               "it is made passive by the reported enforcement and its closed loop with the full plant is "
               "verified directly (previous sections). A larger `Rt` moves the design towards a stabilising `Pf` "
               "and a stable full-order controller (rows with Rt = 1), but `Rc` stays indefinite; we found no "
               "weights that give `Qv >= 0` and a passive full-order controller, and claim no such variant.")

    # ------------------------------------------------------------ pH-IRKA
    prow = []
    for N in [n for n in (10, 50, 100) if n in plants]:
        res = [design_reduced_controller(plants[N], reduction="phirka", seed=s, full_checks=False) for s in range(5)]
        tails = np.array([r.metrics["theta_b_tail_ratio"] for r in res])
        s5 = np.array([r.metrics["closed_response"]["settling_5"] for r in res])
        prow.append([N, ", ".join(fmt(t) for t in tails), ", ".join(fmt(x) for x in s5),
                     f"{sum(r.certificate['passive'] for r in res)}/5",
                     f"{sum(not r.failed_checks for r in res)}/5",
                     ", ".join(str(r.reduction_info["iterations"]) for r in res)])
    S.append("## Second reduction: pH-IRKA (`--reduction phirka`)\n\n"
             "pyMOR's `PHIRKAReductor` (Q-orthonormal projection, so the reduced model is pH with `Q = I`) reduces "
             "the plant to order 4; the Q-conjugated synthesis with the same weights (`Qt` carried by the "
             "projection basis) gives the controller, followed by the same certificate, enforcement and full-plant "
             "verification. The starting shifts are drawn log-uniformly from [0.05, 5] rad/s with "
             "`numpy.random.default_rng(seed)`, the same on every mesh; seeds 0..4:\n\n"
             + table(["N", "tail ratio per seed", "5 % settling per seed [s]", "certified passive", "all checks",
                      "IRKA iterations"], prow)
             + "\n\nSeed 0 is the default (`--seed`).")

    # ------------------------------------------------------------ large-mesh route
    if 100 in plants:
        dd = designs[100]
        dm = design_reduced_controller(plants[100], full_checks=False, model="modal")
        mrows = [[lab, ", ".join(f"{m:.5f}" for m in d.mu[:4]), fmt(d.metrics["theta_b_tail_ratio"], 4),
                  fmt(d.metrics["closed_response"]["settling_5"]), f"{d.metrics['closed_response']['peak']:.6f}",
                  fmt(d.closed_loop_max_real_part)]
                 for lab, d in (("dense (exact ZOH responses, full spectrum)", dd),
                                (f"modal projection ({MODAL_EIGENVALUES} eigenvalues) + sparse verification", dm))]
        S.append("## Large meshes\n\n"
                 f"Above {DENSE_MAX_STATES} design states the dense Riccati equation (ordered Schur form of a 2n x 2n "
                 "Hamiltonian) is replaced by structure: `Plant.structured` is the design model in physical "
                 "coordinates (clamped momenta and object positions removed; sparse J, R, B and Q = diagonal + rank "
                 "2), built in O(N); the ECM design runs on its pH Galerkin projection onto the invariant subspace of "
                 f"the {MODAL_EIGENVALUES} eigenvalues nearest 0 (ARPACK shift-invert with a sparse LU and a "
                 "Woodbury correction; `modal_projection`), which holds the slow physical modes that the balancing "
                 "ranks first. The verification stays on the full plant: the eigenvalues of the full closed loop "
                 "nearest 0 (ARPACK; the others have Re <= 0 because plant and certified controller are pH), and the "
                 "step responses on the sparse eliminated model by implicit midpoint with 10 and 20 sub-steps per "
                 "0.05 s sample and Richardson extrapolation. Both routes at N = 100:\n\n"
                 + table(["route", "mu_1..4", "tail ratio", "5 % settling [s]", "peak [rad]", "closed-loop max Re"],
                         mrows)
                 + "\n\nThe partial spectrum misses the least damped high-frequency grid modes, so on large meshes "
                   "the reported closed-loop max real part is the maximum over the computed eigenvalues only "
                   f"({fmt(dm.closed_loop_max_real_part)} against {fmt(dd.closed_loop_max_real_part)} over the full "
                   "spectrum at N = 100); that the remaining eigenvalues have Re <= 0 follows from passivity, strict "
                   "stability of those untouched modes is not verified there (`design --json`, `route`).")

    # ------------------------------------------------------------ margins, baselines, pr-lqg, Kelvin-Voigt
    lead, margin_sections, J = robustness_sections(Ns, plants, designs, os.path.dirname(a.out))
    S.extend(margin_sections)

    # ------------------------------------------------------------ convergence figure
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    w = np.logspace(-2, 2, 600)
    for N, d in designs.items():
        ax[0].semilogy(np.arange(1, 9), d.mu[:8], "o-", ms=3, label=f"N = {N}")
        G = transfer_function(d.controller, w)
        ax[1].loglog(w, [np.linalg.svd(g, compute_uv=False)[0] for g in G], lw=1, label=f"N = {N}")
        ax[2].plot(d.metrics["t"], d.metrics["closed"], lw=1, label=f"N = {N}")
    ax[2].plot(designs[Ns[0]].metrics["t"], designs[Ns[0]].metrics["open"], "k:", lw=0.8, label=f"open loop, N = {Ns[0]}")
    ax[0].set(xlabel="index i", ylabel="characteristic value mu_i", title="leading characteristic values")
    ax[1].set(xlabel="frequency [rad/s]", ylabel="sigma_max K(jw)", title="reduced controller (order 4), y -> u")
    ax[2].set(xlabel="time [s]", ylabel="theta_b [rad]", title="closed-loop theta_b, unit step torques, full plant")
    ax[2].set_ylim(-0.05, 0.2)
    for x in ax:
        x.grid(True, which="both", alpha=0.3)
        x.legend(fontsize=7)
    fig.tight_layout()
    fig_path = os.path.join(os.path.dirname(a.out), "figures", "design_convergence.png")
    os.makedirs(os.path.dirname(fig_path), exist_ok=True)
    fig.savefig(fig_path, dpi=110)
    plt.close(fig)
    S.insert(1, "## Convergence with the mesh\n\n![convergence](figures/design_convergence.png)\n\n"
                "Left: the leading characteristic values; middle: the largest singular value of the reduced "
                "controller's frequency response; right: the closed-loop theta_b step response on the full plant, "
                f"for N = {', '.join(str(n) for n in Ns)}. The retained characteristic values mu_1..mu_4, the controller's frequency response and the closed-loop response agree from N = 20 on; mu_5 and beyond still move with N (mu_7: {designs[Ns[1]].mu[6]:.2g} at N = {Ns[1]}, {designs[Ns[-1]].mu[6]:.2g} at N = {Ns[-1]}), which is why the reduction keeps only the leading ones.")

    head = ("# Design report: the reduced-order passive LQG controller\n\n"
            "Written by `python benchmarks/design_report.py` (every number and the figure); the cost tables are in "
            "[design_cost.md](design_cost.md) (`flock /tmp/bench.lock python benchmarks/bench_design.py "
            f"--markdown docs/design_cost.md`).\n\n"
            "## Chain\n\n"
            "1. Design model: the plant with the clamp multipliers eliminated and the two conserved quantities "
            "(object position minus beam-tip kinematics) removed, 4N states (`Plant.restricted`, or "
            "`Plant.structured` in sparse physical coordinates on large meshes).\n"
            "2. Q-conjugated LQG (paper Theorem 1): control Riccati equation for `Pc`, `Pf = Q^-1 Pc Q^-1`, "
            "`Qv` implied by the filter equation, gains `K = F^T Q`, controller `(J, R + S + S^T, Q, F)`.\n"
            "3. LQG balancing `Pc v = mu Q v` and effort-constraint reduction to order r (`--reduction ecm`), or "
            "pH-IRKA (`--reduction phirka`).\n"
            "4. The same synthesis on the reduced model; passivity certificate (min eig Rc >= 0 with storage Qc, "
            "sampled Popov function); with `--passivity enforce` (default) Rc is replaced by its PSD part when the "
            "certificate fails (reported).\n"
            "5. Verification on the full plant: closed-loop spectrum, theta_b step response and its figures "
            "(`fmus.metrics`), full-order checks.\n"
            "6. Checks: certified passive, stabilises the full plant, tail ratio <= "
            f"{TAIL_RATIO_FLOOR:g} (the performance floor). `design` and `build` exit non-zero with one line per "
            "reason when one fails (`--allow-failed-checks` keeps the controller with a warning); `design --json` "
            "says which passed (`checks`, `failed_checks`, `passed`). Example: `python -m orchestrator design "
            "--order 8 --passivity check` exits 1: the order-8 controller is not certified passive, does not "
            "stabilise the full plant and misses the tail floor.")
    head = head.replace("## Chain\n\n", lead + "\n\n## Chain\n\n", 1)
    body = "\n\n".join([head] + S)
    body += "\n"
    with open(a.out, "w") as f:
        f.write(body)
    J["numbers"] = numbers_in(body)
    json_path = os.path.splitext(a.out)[0] + ".json"
    with open(json_path, "w") as f:
        json.dump(json_safe(J), f, indent=1)
    print(f"wrote {a.out}, {json_path} and {fig_path} in {time.perf_counter() - t_start:.0f} s")


NUMBER = re.compile(r"(?<![\w.])[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:e[-+]?\d+)?(?![\w.])")


def numbers_in(text: str) -> list:
    """Every numeric token of a markdown text, in order (the docs-numbers test compares these)."""
    return NUMBER.findall(text)


def json_safe(v):
    if isinstance(v, dict):
        return {str(k): json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_safe(x) for x in v]
    if isinstance(v, (float, np.floating)):
        return float(v) if np.isfinite(v) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def ms(v):
    return "inf" if v is None else f"{1e3 * v:.3g}"


def gmr(g):
    return f"[{fmt(g[0])}, {'inf' if g[1] is None else fmt(g[1])}]"


def robustness_sections(Ns, plants, designs, docs_dir):
    """Margins of the default on every mesh, the baseline table, pr-lqg, Kelvin-Voigt (issue 20)."""
    from fmus.controller import baselines as BL
    from fmus.controller.design import DEFAULT_OBSERVER_SCALE
    from fmus.controller.margins import ModalPlant, loop_margins
    from orchestrator.results.plots import plot_baselines
    from fmus.controller.report import baseline_verdict

    J = {"margins_default": {}, "baselines": None, "pr_lqg": {}, "kelvin_voigt": {}}
    out = []
    modal = {}

    def mp(N, tau_kv=0.0):
        key = (N, tau_kv)
        if key not in modal:
            modal[key] = ModalPlant(assemble_plant(PlantParameters(N=N, tau_kv=tau_kv)).structured.dense())
        return modal[key]

    # -- margins of the default design on its mesh and on true plants N = 10, 20, 40, 80 (design at N = 10)
    rows = []
    for N, d in designs.items():
        mg = BL.margins_on_meshes(PlantParameters(N=N), d.controller,
                                  modal=mp(N) if 4 * N <= BL.MARGIN_MAX_STATES else None,
                                  refined_modal=None)
        J["margins_default"][N] = mg
        for key in ("design", "refined"):
            m = mg[key]
            if "skipped" in m:
                rows.append([N, key, m.get("N") or "-", m["skipped"], "", "", "", "", ""])
                continue
            rows.append([N, key, m["N"], ms(m["delay_margin"]), "; ".join(gmr(g) for g in m["gain_margins"]),
                         gmr(m["simultaneous_gain_margin"]), fmt(m["disk_margin"]), fmt(m["decay_rate"]),
                         f"{fmt(m['passivity_index']['nu'])} / {fmt(m['passivity_index']['rho'])}"])
    c10 = designs[Ns[0]].controller
    true_rows = []
    J["true_plants"] = {}
    for Nt in (10, 20, 40, 80):
        m = loop_margins(mp(Nt), c10)
        ms_ = loop_margins(mp(Nt), BL.static_rate_feedback(100.0))
        J["true_plants"][Nt] = {"default": m, "static_100": ms_}
        true_rows.append([Nt, ms(m["delay_margin"]), ms(ms_["delay_margin"]), fmt(m["decay_rate"]),
                          gmr(m["gain_margins"][1]), fmt(m["disk_margin"])])
    out.append("## Margins\n\n"
               "Every margin is a property of the continuous-time loop, plant input = -u_c, broken at the plant input "
               "(`fmus.controller.margins.loop_margins`): the **input delay margin** (smallest common delay on the "
               "three actuators that destabilises: where an eigenvalue of L(jw) crosses the unit circle, w tau = "
               "arg(lambda) - pi mod 2 pi), the **per-channel gain margins** (actuator i times g, the others exact: "
               "the interval of g around 1 that keeps the loop stable, from the real crossings of T_ii(jw)), the "
               "**simultaneous gain margin** (all actuators times g), the balanced **disk margin** of the MIMO loop "
               "(full complex block, 1 / sup sigma_max(S - I/2), a lower bound of the structured multiloop one; "
               "alpha guarantees gains in [(1 - alpha/2)/(1 + alpha/2), (1 + alpha/2)/(1 - alpha/2)] and phases "
               "within 2 atan(alpha/2)), the **closed-loop decay rate** -max Re lambda, and the controller's "
               "**passivity index** nu = 1/2 min lambda_min(K + K^H) (input feed-forward: > 0 excess, < 0 shortage) "
               "and rho = 1/2 min lambda_min(K^-1 + K^-H) (output feedback: > 0 output strictly passive). The "
               "frequency responses are evaluated in modal form on a log grid plus clusters around every lightly "
               "damped pole; crossings are refined by Brent's method. `tests/unit/test_margins.py` checks the delay "
               "margin by closed-loop eigenvalues with a 40-section Pade delay at 0.95 and 1.05 tau, the gain "
               "margins likewise, at N = 10 and 40, and static rate feedback against its closed form. "
               f"`design` prints them and `design --json` reports them under `margins`; the refined true plant has "
               f"{BL.DEFAULT_REFINE_FACTOR} x the design mesh (`--refine-factor`), capped at N = "
               f"{BL.MARGIN_MAX_STATES // 4} (the dense limit of the computation).\n\n"
               "Default design, each on its design mesh and on the refined plant:\n\n"
               + table(["design N", "plant", "plant N", "delay margin [ms]", "per-channel gain margins",
                        "simultaneous gain margin", "disk margin", "decay rate [1/s]", "nu / rho"], rows)
               + f"\n\nThe controller designed at N = {Ns[0]} on true plants of finer meshes, against static rate "
                 "feedback k = 100:\n\n"
               + table(["true plant N", "delay margin, default [ms]", "delay margin, static k = 100 [ms]",
                        "decay rate, default [1/s]", "gain margin of actuator 2, default", "disk margin, default"],
                       true_rows)
               + "\n\nThe delay margin of the order-4 design shrinks about 4x per doubling of N (like N^-2): the "
                 "loop gain stays near 1 at the ever faster, nearly undamped grid modes, where a small delay is a "
                 "large phase. Static rate feedback loses only 2x per doubling (like N^-1). The decay rate is the "
                 "damping of the untouched grid modes (about N^-4). The co-simulation step of 10 ms is above the "
                 "delay margin of the default at every mesh: the explicit (jacobi) coupling, which delays by about "
                 "a step, is outside what the continuous margins cover; the implicit coupling reproduces the "
                 "monolithic midpoint loop and has no such delay. The default controller is passive (nu = 0) but "
                 "not strictly (rho < 0 to rounding: Rc after enforcement has rank 2 at N = 10).")

    # -- baselines at N = 10
    p10 = plants[Ns[0]]
    d10 = designs[Ns[0]]
    des = {"project default (paper synthesis, ECM, order 4)": d10.controller,
           "pH-IRKA + paper synthesis, order 4": design_reduced_controller(p10, reduction="phirka",
                                                                            full_checks=False).controller,
           f"positive-real LQG (pr-lqg, alpha {DEFAULT_OBSERVER_SCALE:g}), order 4":
               design_reduced_controller(p10, synthesis="pr-lqg", full_checks=False).controller}
    brows = BL.baseline_suite(p10, des, DEFAULT_THETA_WEIGHT, DEFAULT_INPUT_WEIGHT, 4)
    verdict = baseline_verdict(brows)
    J["baselines"] = {"N": Ns[0], "rows": [{k: v for k, v in r.items() if k != "step"} for r in brows],
                      "verdict": verdict}
    fig_b = os.path.join(docs_dir, "figures", "baselines.png")
    os.makedirs(os.path.dirname(fig_b), exist_ok=True)
    plot_baselines(fig_b, brows)
    btab = []
    for r in brows:
        f, md, mr = r["figures"], r["margins"]["design"], r["margins"]["refined"]
        btab.append([r["label"], r["order"], fmt(r["passive"]), fmt(f["tail_ratio"]), fmt(f["settling_5"]),
                     fmt(f["settling_2"]), f"{f['peak']:.4f}", fmt(f["cost"]), ms(md["delay_margin"]),
                     ms(mr.get("delay_margin")), fmt(md["disk_margin"]), fmt(mr.get("disk_margin")),
                     gmr(min(md["gain_margins"], key=lambda g: g[1] if g[1] is not None else np.inf))])
    out.append(f"## Baselines (N = {Ns[0]}, refined plant N = {4 * Ns[0]})\n\n"
               "![baselines](figures/baselines.png)\n\n"
               "The same plant, the same figures, computed (`fmus.controller.baselines.baseline_suite`; "
               "`python -m orchestrator design --baselines`): static collocated rate feedback u_c = k y with k tuned "
               "on the cost and with the hand-tuned k = 150, a standard (not passive) LQG balanced truncation of "
               "order 4 (pyMOR `LQGBTReductor` of the plant, standard LQG with stabilising Riccati solutions on the "
               "reduced model, process-noise scale of lowest cost), pH-IRKA + the paper's synthesis, the "
               "positive-real LQG and the project's default. Step figures from the exact (matrix-exponential) "
               "response on the design mesh; cost = the H2 cost of unit torque impulses, sum_i int 100 theta_b^2 + "
               "0.1 |u_c|^2 dt (the design's weights); the gain margin column is the weakest actuator.\n\n"
               + table(["candidate", "order", "passive", "tail ratio", "5 % settling [s]", "2 % settling [s]",
                        "peak [rad]", "cost", "delay margin [ms]", "delay margin refined [ms]", "disk margin",
                        "disk margin refined", "weakest per-channel gain margin"], btab)
               + "\n\n" + "\n".join(f"* {line}." for line in verdict["lines"]))

    # -- pr-lqg: alpha sweep and the by-construction claim
    arows = []
    for alpha in (0.01, 0.02, 0.03, 0.05, 0.1):
        d = design_reduced_controller(p10, synthesis="pr-lqg", observer_scale=alpha, full_checks=False)
        m = loop_margins(mp(40), d.controller)
        r = d.metrics["closed_response"]
        J["pr_lqg"].setdefault("alpha", {})[alpha] = {"tail": d.metrics["theta_b_tail_ratio"], "s5": r["settling_5"],
                                                      "s2": r["settling_2"], "dm40": m["delay_margin"]}
        arows.append([alpha, fmt(d.metrics["theta_b_tail_ratio"]), fmt(r["settling_5"]), fmt(r["settling_2"]),
                      f"{r['peak']:.4f}", ms(m["delay_margin"]), fmt(m["disk_margin"])])
    crow = []
    for N in [n for n in (10, 20, 50, 100) if n in plants]:
        d = design_reduced_controller(plants[N], synthesis="pr-lqg", passivity="check", full_checks=False)
        J["pr_lqg"].setdefault("by_mesh", {})[N] = {"enforced": d.passivity_enforced, "Rc_min": d.certificate["Rc_min_eig"],
                                                   "maxre": d.closed_loop_max_real_part,
                                                   "tail": d.metrics["theta_b_tail_ratio"]}
        crow.append([N, fmt(d.passivity_enforced), fmt(d.certificate["Rc_min_eig"]), fmt(d.certificate["popov_min"]),
                     fmt(d.closed_loop_max_real_part), fmt(d.metrics["theta_b_tail_ratio"]),
                     fmt(d.metrics["closed_response"]["settling_5"]), fmt(not d.failed_checks)])
    out.append("## Passivity by construction: positive-real LQG (`--synthesis pr-lqg`)\n\n"
               "With the default weights the paper's synthesis cannot be passive by itself: in Q^(1/2) coordinates "
               "Qv = Qt + 2 [Pc, J], a traceless commutator with negative eigenvalues at every N, so its reduced "
               "controller has an indefinite Rc and is passive only after the enforcement step (and at N >= 20 the "
               "unenforced order-4 controller is unstable on its own reduced model). The positive-real LQG "
               "(`fmus.controller.design.pr_lqg`, in the spirit of Lozano-Leal and Joshi's dissipative LQG) makes "
               "passivity a consequence of the synthesis: the collocated output is added to the state weight, "
               "Qt + alpha^-2 C^T Rt^-1 C, the filter is the output injection F = alpha^-1 B Rt^-1 (its error "
               "dynamics are the plant with added damping, stable for every pH plant), and with storage X = alpha P "
               "-(A_k^T X + X A_k) = alpha Qt + W Rt^-1 W^T >= 0 exactly (W = sqrt(alpha) P B + C^T / sqrt(alpha)), "
               "so the controller is a pH system with Rc >= 0 by construction. It is applied to the same ECM-reduced "
               "model as the paper's synthesis. No LMI solver is needed (the KYP inequality holds in closed form), "
               "so no convex-optimisation dependency was added.\n\n"
               f"Storage scale alpha at N = {Ns[0]} (delay and disk margin on the N = 40 plant):\n\n"
               + table(["alpha", "tail ratio", "5 % settling [s]", "2 % settling [s]", "peak [rad]",
                        "delay margin N = 40 [ms]", "disk margin N = 40"], arows)
               + f"\n\nalpha = {DEFAULT_OBSERVER_SCALE:g} is the default of `--observer-scale`. With "
                 "`--passivity check` (no enforcement possible) on every mesh:\n\n"
               + table(["N", "enforced", "min eig Rc", "Popov min", "closed-loop max Re", "tail ratio",
                        "5 % settling [s]", "all checks"], crow))

    # -- Kelvin-Voigt damping: margins N = 10..200
    kv_rows = []
    for tau in (0.0, 1e-3):
        for N in Ns:
            pk = plants[N] if tau == 0 else assemble_plant(PlantParameters(N=N, tau_kv=tau))
            d = designs[N] if tau == 0 else design_reduced_controller(pk, full_checks=False)
            mk = BL.margins_on_meshes(pk.params, d.controller, modal=mp(N, tau) if 4 * N <= BL.MARGIN_MAX_STATES
                                      else None)["design"]
            st = loop_margins(mp(N, tau), BL.static_rate_feedback(150.0)) if 4 * N <= BL.MARGIN_MAX_STATES else None
            J["kelvin_voigt"].setdefault(str(tau), {})[N] = {"design": mk, "static_150_delay": st and st["delay_margin"],
                                                            "tail": d.metrics["theta_b_tail_ratio"]}
            if "skipped" in mk:
                kv_rows.append([fmt(tau), N, mk["skipped"], "", "", "", "", ""])
                continue
            kv_rows.append([fmt(tau), N, ms(mk["delay_margin"]), ms(st["delay_margin"]) if st else "n/a",
                            fmt(mk["disk_margin"]), fmt(mk["decay_rate"]),
                            gmr(min(mk["gain_margins"], key=lambda g: g[1] if g[1] is not None else np.inf)),
                            fmt(d.metrics["theta_b_tail_ratio"])])
    out.append("## Structural damping: Kelvin-Voigt beam (`tau_kv`)\n\n"
               "`tau_kv` [s] is the Kelvin-Voigt retardation time of the beam material: shear force K (strain + "
               "tau_kv strain rate), moment EI (curvature + tau_kv curvature rate). The viscous terms enter the beam's "
               "R (`fmus.beam.model.kelvin_voigt_dissipation`: R = D_s^T (tau_kv K / b) D_s + D_b^T (tau_kv EI / b) "
               "D_b, the strain rates being rows of J applied to the co-energies), so the pH structure, the midpoint "
               "energy identity and the E_diss books hold (`tests/fmu/test_kelvin_voigt.py`, both backends); the "
               "last cell, whose strain rate contains the boundary input, is left undamped (O(1/N)). Default 0, the "
               "paper's plant. Each row: the default design for that plant and mesh, margins on its own mesh:\n\n"
               + table(["tau_kv [s]", "N", "delay margin [ms]", "delay margin, static k = 150 [ms]", "disk margin",
                        "decay rate [1/s]", "weakest per-channel gain margin", "tail ratio"], kv_rows)
               + "\n\nWithout structural damping the margins are properties of the mesh (they shrink with N); with "
                 "it, the decay rate and the margins converge with N: the grid modes are damped like the material, "
                 "and the margins become properties of the beam.")

    # -- the lead: what the table says, first
    lead = ["## What the table says (read first)", ""]
    for line in verdict["lines"]:
        lead.append(f"* **A baseline wins:** {line} (section [Baselines](#baselines-n--{Ns[0]}-refined-plant-n--"
                    f"{4 * Ns[0]})).")
    names = {"tail_ratio": "tail ratio", "settling_5": "5 % settling", "settling_2": "2 % settling",
             "peak": "peak", "cost": "cost", "delay_margin": "delay margin on the design mesh",
             "delay_margin_refined": "delay margin on the refined plant", "disk_margin": "disk margin"}
    lead.append("* Best candidate on each figure: " + "; ".join(f"{names[k]}: {v}" for k, v in verdict["best"].items())
                + ".")
    dm_def = brows[0]["margins"]["design"]["delay_margin"], brows[0]["margins"]["refined"]["delay_margin"]
    st = [r for r in brows if r["kind"] == "static" and "150" in r["label"]][0]
    dm_st = st["margins"]["design"]["delay_margin"], st["margins"]["refined"]["delay_margin"]
    J["lead"] = {"delay_ratio_static_design": dm_st[0] / dm_def[0], "delay_ratio_static_refined": dm_st[1] / dm_def[1]}
    lead.append("* The project default stays the paper's synthesis (`--synthesis paper`): it is what this suite "
                "reproduces, and every closed-loop figure of the README, docs/coupling.md, docs/native.md and "
                "docs/sweeps.md is measured with it. The table does not support it as the best controller for this "
                "plant: the positive-real LQG (`--synthesis pr-lqg`, passive by construction, no enforcement) and "
                "static collocated rate feedback (`--synthesis static --static-gain 150`) beat it on most figures; "
                f"the static feedback has {dm_st[0] / dm_def[0]:.2g}x its delay margin on the design mesh and "
                f"{dm_st[1] / dm_def[1]:.2g}x on the refined plant. Changing the default would regenerate all of "
                "those figures; that is left to a separate change, and the choice is the user's with the options "
                "above.")
    ok10 = [r["label"] for r in brows if r["margins"]["refined"].get("delay_margin") is None
            or r["margins"]["refined"]["delay_margin"] >= 0.01]
    lead.append(f"* On the refined plant (N = {4 * Ns[0]}) the candidates whose input delay margin covers the 10 ms "
                f"co-simulation step are: {', '.join(ok10) or 'none'} (section [Margins](#margins)).")
    return "\n".join(lead), out, J


if __name__ == "__main__":
    main()
