"""``reference`` and ``compare``: the monolithic reference solution (open loop, or a scenario's plant and
controller) and the deviation table of a run against it."""
from __future__ import annotations

import json
import os
import zipfile

import numpy as np

from fmus.controller.model import controller_from_dict
from fmus.parameters import PlantParameters
from fmus.plant import assemble_plant
from fmus.reference import simulate
from orchestrator.commands.options import CliError, plant_parameters
from orchestrator.engine.units import resolve_fmus, unit_infos
from orchestrator.results.plots import plot_series
from orchestrator.spec.checks import effective_plant
from orchestrator.spec.grid import TimeGrid
from orchestrator.spec.scenario import load_scenario
from orchestrator.spec.toml import ScenarioError
from orchestrator.store.csv import read_results, write_csv_columns
from orchestrator.store.files import check_input_dir, check_output_dir, json_dumps, sanitize_name


# -------------------------------------------------------------------- reference
def monolithic_for_scenario(spec, method: str, stop_time=None, step_size=None, paths=None):
    """The monolithic solution of a scenario built from the suite's units.

    Reads the plant parameters and the controller from the scenario's FMUs
    (build info), the unit parameter overrides (initial deflection, object
    parameters), the step/constant sources on the torques, and whether the
    actuator bonds close the loop with a controller.

    Returns
    -------
    dict
        Columns in the layout of results.csv: time, object.q_1, object.q_2,
        object.v, object.w, beam.F_a, beam.T_a, plus H, E_in, E_diss.
    """


    paths = paths or resolve_fmus(spec)
    infos = unit_infos(paths)
    models = {n: i["model"] for n, i in infos.items()}
    beam = next((n for n, m in models.items() if m in ("Beam", "BeamClamped")), None)
    obj = next((n for n, m in models.items() if m == "Object"), None)
    ctrl = next((n for n, m in models.items() if m == "Controller"), None)
    if beam is None or obj is None:
        raise ScenarioError(spec.path, ["the monolithic reference needs a Beam (or BeamClamped) and an Object unit"])
    params = effective_plant(spec, {n: infos[n] for n in (beam, obj)})
    if params is None:
        raise ScenarioError(spec.path, ["cannot form the plant parameters from the beam and object units"])
    plant = assemble_plant(params)
    bp = dict(infos[beam]["starts"]); bp.update(spec.units[beam].parameters)
    op = dict(infos[obj]["starts"]); op.update(spec.units[obj].parameters)
    x0 = plant.initial_state(float(bp.get("w_tip_0", 0.0)), float(bp.get("phi_tip_0", 0.0)))
    for i, name in enumerate(("q_1_0", "q_2_0", "p_1_0", "p_2_0")):
        x0[plant.n_beam + i] = float(op.get(name, 0.0))
    m = plant.fom.ninputs
    srcs = {i: [s for s in spec.sources if s.input.unit == beam and s.input.var == f"tau_{i + 1}"] for i in range(m)}
    inputs = lambda t: np.array([sum(s(t) for s in srcs[i]) for i in range(m)])
    controller = None
    if ctrl is not None and any(b.b_in.unit == ctrl or b.a_in.unit == ctrl for b in spec.bonds):
        with zipfile.ZipFile(paths[ctrl]) as z:
            info = json.loads(z.read("resources/build_info.json"))
        controller, _ = controller_from_dict(info["controller"])
    stop = float(stop_time or spec.stop_time)
    h = float(step_size or spec.step_size)
    level = "constrained" if method == "midpoint" else "eliminated"
    r = simulate(plant, stop, h, inputs=inputs, method=method, x0=x0, controller=controller, level=level)
    return {"time": r["time"], "object.q_1": r["q_b"], "object.q_2": r["theta_b"], "object.v": r["v_b"],
            "object.w": r["w_b"], "beam.F_a": r["F_a"], "beam.T_a": r["T_a"], "H": r["H"], "E_in": r["E_in"],
            "E_diss": r["E_diss"]}


def reference_scenario(args) -> int:
    spec = load_scenario(args.scenario)
    out = args.out if args.out != "results/reference" else os.path.join("results",
                                                                      f"{sanitize_name(spec.name)}_reference")

    check_reference_grid(float(args.stop_time or spec.stop_time), float(args.step_size or spec.step_size),
                         f" (scenario {args.scenario} and options)")
    check_output_dir(out, "--out", create=True)
    exact = monolithic_for_scenario(spec, "exact", args.stop_time, args.step_size)
    mid = monolithic_for_scenario(spec, "midpoint", args.stop_time, args.step_size)
    write_csv_columns(os.path.join(out, "results.csv"), mid)
    write_csv_columns(os.path.join(out, "results_exact.csv"), exact)
    plot_series(os.path.join(out, "theta_b.png"), exact["time"],
                {"exact": exact["object.q_2"], "implicit midpoint": mid["object.q_2"]},
                "angular position at b [rad]", f"{spec.name}: monolithic reference")
    print(f"wrote {out}/results.csv (implicit midpoint), {out}/results_exact.csv (exact) and {out}/theta_b.png")
    return 0


# ---------------------------------------------------------------------- compare
def compare_results(run: dict, ref: dict) -> list:
    """Deviation of a run from a reference over time, per shared column.

    Where both files have the same time grid the samples are compared directly;
    otherwise (a variable-step run, a reference on a finer grid) the reference is
    interpolated linearly onto the run's times inside the reference's time range.

    Returns
    -------
    list of dict
        ``column``, ``max_abs`` (max over time of |run - ref|), ``time_of_max``,
        ``max_rel`` (max_abs / max |ref|), ``final_abs`` (|run - ref| at the last
        compared time), ``rms``, ``samples``, ``interpolated``, ``t_end``.
    """
    t_run, t_ref = np.asarray(run["time"]), np.asarray(ref["time"])
    if len(t_run) == 0 or len(t_ref) == 0:
        raise ValueError("no samples to compare")
    n = min(len(t_run), len(t_ref))
    same = np.abs(t_run[:n] - t_ref[:n]).max() <= 1e-9 * max(1.0, abs(t_run[n - 1]))
    if same:
        keep = np.arange(n)
        interp = False
    else:
        if len(t_ref) < 2 or np.any(np.diff(t_ref) <= 0):
            raise ValueError("the reference's time column must increase strictly to be interpolated")
        keep = np.flatnonzero((t_run >= t_ref[0] - 1e-12) & (t_run <= t_ref[-1] + 1e-9 * max(1.0, t_ref[-1])))
        if keep.size == 0:
            raise ValueError(f"the run's times ({t_run[0]:g} .. {t_run[-1]:g} s) do not overlap the reference's "
                             f"({t_ref[0]:g} .. {t_ref[-1]:g} s)")
        interp = True
    t = t_run[keep]
    rows = []
    for col in run:
        if col == "time" or col not in ref:
            continue
        a = np.asarray(run[col])[keep]
        b = np.asarray(ref[col])[:n] if same else np.interp(t, t_ref, ref[col])
        dev = np.abs(a - b)
        i = int(np.nanargmax(dev)) if np.isfinite(dev).any() else 0
        if not np.isfinite(dev).all():
            i = int(np.flatnonzero(~np.isfinite(dev))[0])
        scale = max(float(np.abs(b).max()), 1e-300)
        rows.append({"column": col, "max_abs": float(dev[i]) if np.isfinite(dev[i]) else float("inf"),
                     "time_of_max": float(t[i]), "max_rel": float(dev[i] / scale) if np.isfinite(dev[i]) else float("inf"),
                     "final_abs": float(dev[-1]), "rms": float(np.sqrt(np.mean(dev ** 2))), "samples": int(len(t)),
                     "interpolated": interp, "t_end": float(t[-1])})
    return rows


def compare_cli(args) -> int:
    name = "results_exact.csv" if getattr(args, "exact", False) else "results.csv"
    check_input_dir(args.run_dir, "RUN_DIR", needs=("results.csv",))
    check_input_dir(args.reference_dir, "REFERENCE_DIR", needs=(name,))
    run = read_results(os.path.join(args.run_dir, "results.csv"))
    ref = read_results(os.path.join(args.reference_dir, name))
    rows = compare_results(run, ref)
    if not rows:
        raise ValueError(f"{args.run_dir} and {args.reference_dir} share no result columns")
    if args.json:
        print(json_dumps(rows))      # standard JSON: non-finite deviations null, flagged in "nonfinite"
    else:
        r0 = rows[0]
        print(f"{r0['samples']} samples over 0 .. {r0['t_end']:g} s"
              + (" (reference interpolated linearly onto the run's times)" if r0["interpolated"] else ""))
        print(f"{'column':20s} {'max |run - ref|':>16s} {'at t [s]':>10s} {'relative':>10s} {'final':>10s}")
        for r in rows:
            print(f"{r['column']:20s} {r['max_abs']:16.3e} {r['time_of_max']:10.4g} {r['max_rel']:10.3e} "
                  f"{r['final_abs']:10.3e}")
    return 0


def run_reference(params: PlantParameters, stop_time: float, step_size: float, out: str) -> dict:
    """Open-loop unit-step response of all torques; writes reference.csv and reference.png."""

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

    write_csv_columns(os.path.join(out, "reference.csv"), cols)   # shortest-repr numbers, no -0
    plot_series(os.path.join(out, "reference.png"), res["time"],
                {"exact": res["theta_b"], "implicit midpoint": mid["theta_b"]},
                "angular position at b [rad]", f"Open-loop unit step torques, N = {params.N}")
    return {"steps": len(res["time"]) - 1, "theta_b_final": float(res["theta_b"][-1]),
            "max_midpoint_balance_error": float(np.nanmax(np.abs(mid["E_balance_error"])))}


def cmd_reference(args) -> int:

    check_output_dir(args.out, "--out")
    if args.scenario:
        return reference_scenario(args)


    params = plant_parameters(args)
    stop = args.stop_time if args.stop_time is not None else 100.0
    h = args.step_size if args.step_size is not None else 0.01
    check_reference_grid(stop, h)
    info = run_reference(params, stop, h, args.out)
    print(f"wrote {args.out}/reference.csv and {args.out}/reference.png ({info['steps']} steps; "
          f"final angular position at b {info['theta_b_final']:.6f} rad; "
          f"max midpoint energy-balance error {info['max_midpoint_balance_error']:.2e} J)")
    return 0


def check_reference_grid(stop: float, h: float, where: str = "") -> None:
    """The monolithic reference's grid: at least one full step (h <= stop) and no absurd step count."""

    if h > stop:
        raise CliError(f"--step-size {h:g} s is larger than the stop time {stop:g} s{where}: the reference takes "
                       "whole steps of h; use a step <= the stop time")
    TimeGrid(stop, h, limit_option=None)       # refuses absurd step counts with their number
