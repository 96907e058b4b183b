"""``python -m orchestrator run``: load the scenario -> resolve its FMUs -> execute -> run the twin -> summarise.

:func:`run_scenario_cli` is the whole flow of one run; :func:`summarise_run` runs the scenario's twin
(``[simulation] compare_with``) into ``OUT/<twin name>/`` with the run's algorithm, step and stop
time, then writes ``summary.json`` and ``fig4.png`` (:mod:`orchestrator.results.summary`).
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys

from fmus.metrics import MetricsError
from fmus.packaging.files import write_text_nofollow
from orchestrator.engine.master import RunFailed, RunInterrupted, run_system
from orchestrator.results.plots import plot_energy, plot_series, plot_step_size
from orchestrator.results.summary import SummaryError, print_summary, summary_from_folders, summary_warnings, write_fig4
from orchestrator.spec.defaults import DEFAULT_MAX_STEPS
from orchestrator.spec.scenario import load_scenario
from orchestrator.spec.settings import twin_path
from orchestrator.spec.toml import ScenarioError
from orchestrator.store.csv import read_csv_decimated, read_results, resample, write_csv_columns
from orchestrator.store.files import json_dumps, sanitize_name
from orchestrator.store.run_folder import RunOutput
from orchestrator.store.signals import deferred_signals, signal_name, stop_requested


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
    :func:`orchestrator.commands.run.summarise_run`, for complete runs.)
    """
    variable = step_control.mode == "energy"
    title = f"{spec.name} ({algorithm}, {'energy-controlled step' if variable else f'h = {h:g}'})"
    written = _plots(out, title)
    energy = _read_energy(out)
    steps_file = os.path.join(out, "step_history.csv")
    if variable and energy.get("step_control") and os.path.exists(steps_file):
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


def run_twin(spec, twin_file: str, out: str, args):
    """Run the twin scenario of ``spec`` into ``out/<twin name>`` with the main run's settings.

    The same algorithm, step size, stop time, ``--max-steps``, energy watchdog and step control as the
    run (its scenario's, overridden by the command line), so that the two runs are compared on equal terms.

    Returns
    -------
    (SystemSpec, str)
        The twin's spec and folder.

    Raises
    ------
    ScenarioError, RunFailed
        As :func:`orchestrator.engine.master.run_system` (the twin's results so far are kept).
    """

    twin = load_scenario(twin_file)
    if "backend" in spec.build and "backend" not in twin.build:   # the twin runs with the run's backend
        twin.build["backend"] = spec.build["backend"]
    folder = os.path.join(out, twin.name)
    algorithm = getattr(args, "algorithm", None) or spec.algorithm
    h = getattr(args, "step_size", None) or spec.step_size
    stop = getattr(args, "stop_time", None) or spec.stop_time
    print(f"{spec.name}: running its twin {twin.name} ({os.path.basename(twin_file)}) into {folder}",
          file=sys.stderr)
    watchdog, step_control = _control_options(spec, args)     # the run's own: its scenario's and the options
    run_system(twin, folder, fmu_dir=getattr(args, "fmu_dir", None), algorithm=algorithm, step_size=h,
               stop_time=stop, progress=not getattr(args, "quiet", False), watchdog=watchdog,
               step_control=step_control, max_steps=getattr(args, "max_steps", DEFAULT_MAX_STEPS))
    return twin, folder


def summarise_run(spec, out: str, args, twin_file: str | None = None) -> int:
    """Run the twin (if the scenario names one), write summary.json and fig4.png, print the summary.

    ``twin_file``: the twin's path as :func:`twin_path` gave it before the run (looked up again when
    None). Returns the exit code: 0, or 1 when the twin is missing or its run failed, or the folder
    cannot be summarised (with a one-line reason on stderr; everything written so far is kept).
    """

    info = {"scenario": spec.name, "description": spec.description,
            "algorithm": getattr(args, "algorithm", None) or spec.algorithm,
            "step_size": float(getattr(args, "step_size", None) or spec.step_size),
            "stop_time": float(getattr(args, "stop_time", None) or spec.stop_time)}
    twin_folder = None
    twin = None
    code, twin_error = 0, None
    try:
        twin_file = twin_file or twin_path(spec)
    except ScenarioError as exc:
        twin_error = str(exc).replace("\n", " ")
        print(f"error: {twin_error}", file=sys.stderr)
        code = 1
    if twin_file is not None:
        try:
            twin, twin_folder = run_twin(spec, twin_file, out, args)
        except RunInterrupted as exc:   # a signal during the twin: the same exit as for the run itself
            print(f"{exc}", file=sys.stderr)
            return 128 + int(exc.signum)
        except (RunFailed, ScenarioError) as exc:
            twin_error = f"the twin run ({os.path.basename(twin_file)}) failed: {exc}"
            print(f"error: {twin_error}", file=sys.stderr)
            code, twin_folder = 1, None
    try:
        summary = summary_from_folders(out, twin_folder, info)
    except (SummaryError, MetricsError) as exc:
        print(f"error: no summary for {out}: {exc}", file=sys.stderr)
        return 1
    if twin is not None:
        summary["compare_with"]["scenario"] = twin.name
        summary["figure"] = "fig4.png"
    if twin_error is not None:
        summary["compare_with_error"] = twin_error     # no comparison: the summary says why
    summary["warnings"] = summary_warnings(summary)

    path = os.path.join(out, "summary.json")
    write_text_nofollow(path, json_dumps(summary, indent=1) + "\n")   # write, then rename; standard JSON
    if twin is not None:
        names = (spec.name, twin.name)
        write_fig4(os.path.join(out, "fig4.png"), out, twin_folder, summary, names)
        print(f"  wrote {path} and {os.path.join(out, 'fig4.png')} ({spec.name} against its twin {twin.name})")
    else:
        print(f"  wrote {path}")
    print_summary(summary, path)
    return code
