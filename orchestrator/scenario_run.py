"""Command-line glue for ``run``, ``reference SCENARIO`` and ``compare``."""
from __future__ import annotations

import json
import os
import sys

import numpy as np

from .lifecycle import (DEFAULT_MAX_STEPS, RunOutput, TimeGrid, check_input_dir, check_output_dir, deferred_signals,
                        json_dumps, read_csv, read_csv_decimated, sanitize_name, signal_name, stop_requested,
                        write_csv_columns)
from .master import RunFailed, RunInterrupted, resolve_fmus, run_system, unit_infos
from .summary import summarise_run, twin_path
from .system import ScenarioError, load_scenario

__all__ = ["run_scenario_cli", "reference_scenario", "compare_cli", "monolithic_for_scenario", "read_results",
           "compare_results"]


def read_results(path: str, columns=None) -> dict:
    """Columns of a results.csv (all, or ``columns`` by name) as float arrays, read in chunks.

    A last line without its newline (a run killed while writing) is not a
    complete row and is left out.
    """
    return read_csv(path, columns)


def _last_row(path: str) -> dict:
    """The last complete row of a CSV, name -> value (reads only the end of the file)."""
    with open(path, "rb") as f:
        header = f.readline().decode().strip().split(",")
        size = os.fstat(f.fileno()).st_size
        f.seek(max(0, size - 65536))
        lines = f.read().split(b"\n")
    complete = [ln for ln in lines[:-1] if ln and not ln.startswith(b"time")]
    if not complete:
        return {}
    try:
        return dict(zip(header, (float(v) for v in complete[-1].split(b","))))
    except ValueError:
        return {}


def _plots(out: str, title: str) -> list:
    """theta_b.png and energy.png from the files of ``out`` (read in chunks, decimated: memory O(1) in the
    run length). Returns the names of the figures written."""
    from .plots import plot_energy, plot_series

    written = []
    results = os.path.join(out, "results.csv")
    if os.path.exists(results):
        with open(results) as f:
            has_q2 = "object.q_2" in f.readline().strip().split(",")
        if has_q2:
            res = read_csv_decimated(results, ["time", "object.q_2"])
            plot_series(os.path.join(out, "theta_b.png"), res["time"], {"object.q_2": res["object.q_2"]},
                        "angular position at b [rad]", title)
            written.append("theta_b.png")
    hist_path = os.path.join(out, "energy_history.csv")
    if os.path.exists(hist_path):
        cols = ["time", "H", "E_ext", "E_diss", "bond_residual", "total_residual"]
        hist = read_csv_decimated(hist_path, cols)
        plot_energy(os.path.join(out, "energy.png"), hist["time"], {
            "stored H (all units)": hist["H"], "external supply": hist["E_ext"], "dissipated": hist["E_diss"],
            "bond residual (cumulated)": hist["bond_residual"], "residual": hist["total_residual"]},
            f"Energy, {title}")
        written.append("energy.png")
    return written


def _post_process(out: str, spec, algorithm: str, h: float, step_control, args) -> list:
    """Everything written after the stepping, while the folder is still locked: figures and resampled results.

    Runs for complete, failed and interrupted runs alike; writes from the files
    in ``out``. Returns file names. (summary.json and fig4.png follow, from
    :func:`orchestrator.summary.summarise_run`, for complete runs.)
    """
    variable = step_control.mode == "energy"
    title = f"{spec.name} ({algorithm}, {'energy-controlled step' if variable else f'h = {h:g}'})"
    written = _plots(out, title)
    energy = _read_energy(out)
    steps_file = os.path.join(out, "step_history.csv")
    if variable and energy.get("step_control") and os.path.exists(steps_file):
        from .plots import plot_step_size

        hist = read_csv_decimated(steps_file, ["time", "h", "eps", "accepted"])
        acc = hist["accepted"] > 0.5
        plot_step_size(os.path.join(out, "step_size.png"), {k: hist[k][acc] for k in ("time", "h", "eps")},
                       {k: hist[k][~acc] for k in ("time", "h", "eps")},
                       f"{spec.name} ({algorithm}, step tolerance {step_control.tolerance:g})",
                       counts=(energy["step_control"].get("accepted"), energy["step_control"].get("rejected")))
        written.append("step_size.png")
    results = os.path.join(out, "results.csv")
    if getattr(args, "output_interval", None) and os.path.exists(results):
        res = read_results(results)
        if len(res.get("time", ())):
            write_csv_columns(os.path.join(out, "results_resampled.csv"), resample(res, args.output_interval))
            written.append("results_resampled.csv")
    return written


def _report(spec, out: str, res, algorithm: str, h: float, figures: list, variable: bool = False) -> None:
    """The console lines of a completed run: its grid, files, final angle, energy balance and watchdog verdict."""
    e = res.energy
    if variable:
        sc = e["step_control"]
        grid = (f"{res.steps} energy-controlled steps ({sc['rejected']} rejected, h from "
                f"{sc['smallest_step']:.3g} to {sc['largest_step']:.3g} s)")
    else:
        grid = f"{res.steps} steps of {h:g} s" + (
            f" (the last one {e['final_step']:.6g} s, to end at the stop time)" if e.get("final_step") else "")
    print(f"{spec.name}: {grid} with {algorithm} in {res.wall_time:.1f} s")
    print(f"  wrote {out}/results.csv, {out}/energy.json, {out}/energy_history.csv"
          + "".join(f", {out}/{f}" for f in figures))
    last = _last_row(os.path.join(out, "results.csv"))
    if "object.q_2" in last:
        print(f"  final angular position at b: {last['object.q_2']:.6f} rad (t = {last['time']:g} s)")
    print(f"  energy: total balance residual {e['total_residual']:.3e} J (scale {e['energy_scale']:.3e} J), "
          f"bond residuals {e['bond_residual_sum']:.3e} J, max constraint violation {e['max_constraint_violation']:.2e}")
    w = e.get("watchdog", {})
    if w.get("trustworthy") is False:
        v = w["first_violation"]
        where = v["bond"] if v["bond"] != "all bonds" else "all bonds together"
        print(f"  NOT TRUSTWORTHY: the energy watchdog found the coupling creating {v['energy_created']:.3e} J on "
              f"{where} by t = {v['time']:.6g} s (allowed {v['allowed']:.3e} J; worst {w['max_ratio']:.3g} x the "
              f"allowed energy at t = {w['max_ratio_at']['time']:.6g} s); see energy.json \"watchdog\"")
    elif w.get("policy") == "off":
        print("  energy watchdog off: the coupling's energy was not checked")


def apply_backend(spec, backend) -> None:
    """``--backend``: the FMU backend of a scenario that names none; a scenario's own ``[build] backend``
    is never overridden (another ``--backend`` is refused with one line)."""
    if backend is None:
        return
    have = spec.build.get("backend")
    if have is not None and have != backend:
        raise ScenarioError(spec.path, [f"build.backend = \"{have}\" but --backend {backend} was given; a scenario's "
                                        "backend is never overridden (drop --backend, or change build.backend)"])
    spec.build["backend"] = backend


def run_scenario_cli(args) -> int:
    """``run``: exit 0 when complete, 1 when the run failed, 128 + signal number when interrupted."""
    spec = load_scenario(args.scenario, getattr(args, "fmu_dir", None))
    apply_backend(spec, getattr(args, "backend", None))
    twin_file = twin_path(spec)     # compare_with: its twin must exist before anything runs
    out = args.out or os.path.join("results", sanitize_name(spec.name))
    algorithm = args.algorithm or spec.algorithm
    h = args.step_size or spec.step_size
    watchdog, step_control = _control_options(spec, args)
    output = RunOutput(out)
    output.check()
    code, res = 0, None
    with deferred_signals():
        try:
            try:
                res = run_system(spec, out, fmu_dir=args.fmu_dir, algorithm=algorithm, step_size=args.step_size,
                                 stop_time=args.stop_time, progress=not args.quiet, output=output,
                                 max_steps=getattr(args, "max_steps", DEFAULT_MAX_STEPS),
                                 rebuild=getattr(args, "rebuild", False), watchdog=watchdog,
                                 step_control=step_control)
            except RunInterrupted as exc:
                print(f"{exc}", file=sys.stderr)
                code = 128 + int(exc.signum)
            except RunFailed as exc:
                print(f"error: {exc}", file=sys.stderr)
                code = 1
            if not output.is_open:       # refused before the run began: nothing was written
                return code
            try:
                figures = _post_process(out, spec, algorithm, h, step_control, args)
            except OSError as exc:
                print(f"error: writing the figures in {out} failed: {exc.strerror or exc}", file=sys.stderr)
                return code or 1
            if res is None:
                if figures:
                    print(f"  wrote {', '.join(os.path.join(out, f) for f in figures)} from the results so far",
                          file=sys.stderr)
                return code
            _report(spec, out, res, algorithm, h, figures, step_control.mode == "energy")
            if stop_requested() is not None:   # a signal while the figures were written: no twin, no summary
                n = stop_requested()
                print(f"{signal_name(n)}: stopped after the run (it is complete, see {out}/energy.json); the "
                      "summary was not written", file=sys.stderr)
                return 128 + n
            # the twin run, fig4.png and summary.json, while the folder is still ours
            code = summarise_run(spec, out, args, twin_file)
        finally:
            output.release()
    return code


def _control_options(spec, args):
    """Watchdog and step-control settings: the scenario's, overridden by the command line."""
    import dataclasses

    wd = spec.watchdog
    if args.watchdog is not None:
        wd = dataclasses.replace(wd, policy=args.watchdog)
    if args.energy_tolerance is not None:
        wd = dataclasses.replace(wd, tolerance=args.energy_tolerance)
    if args.energy_floor is not None:
        wd = dataclasses.replace(wd, floor=args.energy_floor)
    sc = spec.step_control
    for opt, field in (("step_control", "mode"), ("step_tolerance", "tolerance"), ("min_step", "min_step"),
                       ("max_step", "max_step")):
        if getattr(args, opt, None) is not None:
            sc = dataclasses.replace(sc, **{field: getattr(args, opt)})
    if sc.min_step is not None and sc.max_step is not None and sc.min_step > sc.max_step:
        raise ValueError(f"--min-step ({sc.min_step:g}) must be <= --max-step ({sc.max_step:g})")
    return wd, sc


def _read_energy(out):
    try:
        with open(os.path.join(out, "energy.json")) as f:
            return json.load(f)
    except (OSError, ValueError):
        return {}


def resample(results: dict, dt: float) -> dict:
    """Columns of a variable-step results.csv linearly interpolated onto 0, dt, 2 dt, ... (up to the last time)."""
    t = results["time"]
    grid = np.arange(0.0, t[-1] + 1e-9 * dt, dt)
    return {k: (grid if k == "time" else np.interp(grid, t, v)) for k, v in results.items()}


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
    import zipfile

    from fmus.controller.model import controller_from_dict
    from fmus.plant import assemble_plant
    from fmus.reference import simulate

    paths = paths or resolve_fmus(spec)
    infos = unit_infos(paths)
    models = {n: i["model"] for n, i in infos.items()}
    beam = next((n for n, m in models.items() if m in ("Beam", "BeamClamped")), None)
    obj = next((n for n, m in models.items() if m == "Object"), None)
    ctrl = next((n for n, m in models.items() if m == "Controller"), None)
    if beam is None or obj is None:
        raise ScenarioError(spec.path, ["the monolithic reference needs a Beam (or BeamClamped) and an Object unit"])
    from .system import effective_plant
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
    from .cli import check_reference_grid

    check_reference_grid(float(args.stop_time or spec.stop_time), float(args.step_size or spec.step_size),
                         f" (scenario {args.scenario} and options)")
    check_output_dir(out, "--out", create=True)
    exact = monolithic_for_scenario(spec, "exact", args.stop_time, args.step_size)
    mid = monolithic_for_scenario(spec, "midpoint", args.stop_time, args.step_size)
    write_csv_columns(os.path.join(out, "results.csv"), mid)
    write_csv_columns(os.path.join(out, "results_exact.csv"), exact)
    from .plots import plot_series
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
