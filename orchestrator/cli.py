"""Command line: ``python -m orchestrator <subcommand>``.

Subcommands
-----------
model        plant summary (dimensions, spectrum, structure)
reference    monolithic reference (open-loop unit step, or a scenario)
design       reduced-order passive LQG controller with its verification
build        Beam.fmu, BeamClamped.fmu, Object.fmu, Controller.fmu
run          co-simulate a scenario with the fmpy master
compare      deviation table between a run and a reference
export-ssp   the scenario's system as an SSP archive (libcosim loads it)
sweep        parameter and design sweeps of the co-simulation on Dask

Every failure exits non-zero with one message naming the option, variable or
path, never a traceback for a user mistake. Exit codes: 0 success; 1 a run or a
computation failed (a run's results so far are kept and its energy.json says
why); 2 invalid input (option, scenario file, path); 3 the output folder is in
use by another run or sweep (the message names the holder; ``sweep`` also exits
3 when some samples failed); 128 + N a command stopped by signal N (130 SIGINT, 143
SIGTERM, 129 SIGHUP): a run finishes its current step, writes its status
(``energy.json`` ``"status": "interrupted"``, ``"signal"``) and figures and frees its
folder; a sweep keeps its completed records, writes its table and frees its folder;
the open-loop twin of a run and ``export-ssp --verify`` end the same way.

JSON written by any subcommand (files and ``--json``) is standard JSON: a
non-finite number is ``null`` and its key path is listed in the object's
``"nonfinite"`` member with ``"inf"``, ``"-inf"`` or ``"nan"``.
"""
from __future__ import annotations

import argparse
import atexit
import errno
import importlib
import os
import sys

import fmus.controller.defaults as D
from fmus.controller.defaults import DEFAULT_INPUT_WEIGHT, DEFAULT_ORDER
from fmus.parameters import PARAMETER_INFO, ParameterError
from orchestrator.spec.defaults import DEFAULT_MAX_STEPS
from orchestrator.store.signals import install_exit_signals, restore_signals, signal_name, signal_number


def _add_plant_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--elements", type=int, default=10, metavar="N",
                   help="number of beam elements N (integer >= 1; default 10, giving 44 states)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a physical parameter; repeatable. Names: " + ", ".join(
                       f"{k} [{v[0]}]" for k, v in PARAMETER_INFO.items())
                   + ". All must be > 0 except r1, r2 >= 0.")
    p.add_argument("--actuators", default=None, metavar="A:B,...",
                   help="distributed torque intervals in metres, e.g. 0:0.1,0.7:0.8,0.9:1 "
                        "(each 0 <= A < B <= L; default: the paper's three intervals scaled by L)")


def _positive(name):
    def conv(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number > 0; got {text!r}")
        if not (v > 0 and v < float("inf")):
            raise argparse.ArgumentTypeError(f"{name} must be a finite number > 0; got {text!r}")
        return v
    return conv


def _nonnegative(name):
    def conv(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number >= 0; got {text!r}")
        if not (v >= 0 and v < float("inf")):
            raise argparse.ArgumentTypeError(f"{name} must be a finite number >= 0; got {text!r}")
        return v
    return conv


def _in_range(name, lo, hi):
    def conv(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number between {lo:g} and {hi:g}; got {text!r}")
        if not (lo <= v <= hi):
            raise argparse.ArgumentTypeError(f"{name} must be between {lo:g} and {hi:g}; got {text!r}")
        return v
    return conv


def build_parser() -> argparse.ArgumentParser:


    ap = argparse.ArgumentParser(prog=_prog(),
                                 description="Structure-preserving co-simulation and passive LQG control "
                                             "of a clamped Timoshenko beam carrying an object.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="SUBCOMMAND")

    p = sub.add_parser("model", help="plant summary: dimensions, spectrum, structure",
                       description="Assemble the plant and print its dimensions on every level "
                                   "(44 / 42 / 40 states for N = 10), spectrum and structure checks.")
    _add_plant_options(p)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.set_defaults(command_fn="design:cmd_model")

    p = sub.add_parser("reference", help="monolithic reference solution",
                       description="Without SCENARIO: the open-loop response to unit step torques, "
                                   "exact (matrix exponential) and implicit midpoint; writes DIR/reference.csv "
                                   "and DIR/reference.png. With SCENARIO: the monolithic solution of that "
                                   "scenario in the CSV layout of 'run'.")
    p.add_argument("scenario", nargs="?", help="scenario TOML file (optional)")
    _add_plant_options(p)
    p.add_argument("--stop-time", type=_positive("--stop-time"), default=None, metavar="T",
                   help="simulated time in s (> 0; default 100, or the scenario's)")
    p.add_argument("--step-size", type=_positive("--step-size"), default=None, metavar="h",
                   help="step size in s (> 0; default 0.01, or the scenario's)")
    p.add_argument("--out", default="results/reference", metavar="DIR", help="output folder (default results/reference)")
    p.set_defaults(command_fn="reference:cmd_reference")

    def design_options(p):
        p.add_argument("--order", type=int, default=DEFAULT_ORDER, metavar="r",
                       help=f"controller order r, 1 <= r < 4N (default {DEFAULT_ORDER})")
        p.add_argument("--theta-weight", type=_nonnegative("--theta-weight"), default=D.DEFAULT_THETA_WEIGHT,
                       metavar="W", help="weight on theta_b^2, the squared angular position at b (>= 0; default "
                                         f"{D.DEFAULT_THETA_WEIGHT:g}); the same number means the same problem at every N")
        p.add_argument("--energy-weight", type=_nonnegative("--energy-weight"), default=D.DEFAULT_ENERGY_WEIGHT,
                       metavar="W", help="weight on 2H = x^T Q x, twice the stored energy (>= 0; default "
                                         f"{D.DEFAULT_ENERGY_WEIGHT:g}; mesh-independent, but it lifts the nearly "
                                         "undamped grid modes on fine meshes: see docs/design_report.md)")
        p.add_argument("--state-weight", type=_nonnegative("--state-weight"), default=D.DEFAULT_STATE_WEIGHT,
                       metavar="A", help="weight A*I on the design coordinates (>= 0; default "
                                         f"{D.DEFAULT_STATE_WEIGHT:g}; depends on the mesh; 1 with --theta-weight 0 "
                                         "--input-weight 1e-3 --passivity check is the previous default)")
        p.add_argument("--input-weight", type=_positive("--input-weight"), default=DEFAULT_INPUT_WEIGHT,
                       metavar="G", help=f"LQG input weight and measurement-noise covariance, Rt = Rw = G*I "
                                         f"(> 0; default {DEFAULT_INPUT_WEIGHT:g})")
        p.add_argument("--passivity", choices=("check", "enforce"), default=D.DEFAULT_PASSIVITY,
                       help="'enforce' (default): if the certificate fails, replace Rc by its positive semidefinite "
                            "part (reported); 'check': certify only, and fail when the controller is not passive")
        p.add_argument("--reduction", choices=("ecm", "phirka"), default=D.DEFAULT_REDUCTION,
                       help="'ecm' (default): LQG balancing + effort-constraint reduction; 'phirka': pH-IRKA "
                            "(pyMOR) of the plant, then the same synthesis and certificate")
        p.add_argument("--synthesis", choices=D.SYNTHESES, default=D.DEFAULT_SYNTHESIS,
                       help="'paper' (default): the paper's Q-conjugated LQG on the reduced model (passive after "
                            "--passivity enforce); 'pr-lqg': positive-real LQG, passive by construction (no "
                            "enforcement); 'static': collocated rate feedback u = k y realised as a pH lag "
                            "(see docs/design_report.md)")
        p.add_argument("--observer-scale", type=_positive("--observer-scale"), default=D.DEFAULT_OBSERVER_SCALE,
                       metavar="A", help=f"storage scale alpha of --synthesis pr-lqg (> 0; default "
                                         f"{D.DEFAULT_OBSERVER_SCALE:g})")
        p.add_argument("--static-gain", type=_positive("--static-gain"), default=None, metavar="K",
                       help="gain k of --synthesis static (> 0; default: tuned on the design's quadratic cost)")
        p.add_argument("--seed", type=int, default=0, metavar="S",
                       help="seed of the pH-IRKA starting point (integer >= 0; default 0; only with --reduction phirka)")
        p.add_argument("--allow-failed-checks", action="store_true",
                       help="keep the controller (exit 0, with a warning) even if it is not certified passive, does "
                            f"not stabilise the full plant or has a theta_b tail ratio above {D.TAIL_RATIO_FLOOR:g}")

    p = sub.add_parser("design", help="reduced-order passive LQG controller",
                       description="Q-conjugated LQG design, LQG balancing, effort-constraint reduction, "
                                   "reduced design, passivity certificate and closed-loop verification "
                                   "against the full-order plant.")
    _add_plant_options(p)
    design_options(p)
    p.add_argument("--horizon", type=_in_range("--horizon", *D.HORIZON_RANGE), default=100.0, metavar="T",
                   help=f"step-response horizon for the figures of merit in s ({D.HORIZON_RANGE[0]:g} .. "
                        f"{D.HORIZON_RANGE[1]:g}; default 100)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="write controller.json, design.json and PNG figures to DIR")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.add_argument("--refine-factor", type=int, default=4, metavar="F",
                   help="margins also on a true plant with F x N elements (integer >= 1; default 4; capped at "
                        "N = 200, the dense limit of the margin computation)")
    p.add_argument("--baselines", action="store_true",
                   help="also compute the comparison table (static rate feedback, LQGBT, pH-IRKA, pr-lqg, the "
                        "default) on the same plant and write baselines.png with --out (needs N <= 100)")
    p.set_defaults(command_fn="design:cmd_design")

    p = sub.add_parser("build", help="build the FMUs",
                       description="Write Beam.fmu, BeamClamped.fmu, Object.fmu and Controller.fmu (pythonfmu, or --backend native), "
                                   "rebuilding only what changed. The controller is designed for exactly these "
                                   "plant parameters; every FMU records them and their fingerprint.")
    _add_plant_options(p)
    design_options(p)
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default build/fmus for pythonfmu, build/fmus-native for native)")
    p.add_argument("--force", action="store_true", help="rebuild even if up to date")
    p.add_argument("--backend", choices=("pythonfmu", "native"), default="pythonfmu",
                   help="pythonfmu (reference; needs Python with numpy and scipy on the host) or native (compiled C, "
                        "libc/libm only; needs a C99 compiler to build); default pythonfmu")
    p.set_defaults(command_fn="build:cmd_build")

    p = sub.add_parser("run", help="co-simulate a scenario",
                       description="Couple the FMUs of a scenario with the fmpy master; writes DIR/results.csv "
                                   "(as it goes), DIR/energy.json and PNG figures. Missing FMUs are built first.")
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--algorithm", choices=("jacobi", "gauss-seidel", "implicit"), default=None,
                   help="coupling algorithm (default: the scenario's, else implicit)")
    p.add_argument("--step-size", type=_positive("--step-size"), default=None, metavar="h",
                   help="communication step in s (default: the scenario's)")
    p.add_argument("--stop-time", type=_positive("--stop-time"), default=None, metavar="T",
                   help="stop time in s (default: the scenario's)")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default results/<scenario name>)")
    p.add_argument("--fmu-dir", default=None, metavar="DIR",
                   help="where the FMUs are (default build/fmus, build/fmus-native for the native backend; built if "
                        "missing); FMUs of the other backend there are refused")
    p.add_argument("--backend", choices=("pythonfmu", "native"), default=None,
                   help="FMU backend for a scenario whose [build] names none (default pythonfmu); a scenario's own "
                        "backend is never overridden")
    p.add_argument("--rebuild", action="store_true",
                   help="replace FMUs in the FMU folder that were built from other inputs or with the other backend "
                        "(otherwise refused)")
    p.add_argument("--max-steps", type=_positive("--max-steps"), default=DEFAULT_MAX_STEPS, metavar="N",
                   help=f"refuse runs of more macro steps (default {DEFAULT_MAX_STEPS:.0e})")
    p.add_argument("--quiet", action="store_true", help="no progress bar or progress lines")
    p.add_argument("--watchdog", choices=("stop", "warn", "off"), default=None,
                   help="energy watchdog on the energy the coupling creates (per bond and in total): 'stop' ends the "
                        "run as a failure past 10 x the tolerance (scenario key energy_stop_factor), 'warn' warns "
                        "once and marks the "
                        "run not trustworthy, 'off' (default: the scenario's, else stop for jacobi and gauss-seidel, "
                        "warn for implicit)")
    p.add_argument("--energy-tolerance", type=_positive("--energy-tolerance"), default=None, metavar="TOL",
                   help="watchdog tolerance relative to the system's energy scale (> 0; default 0.1)")
    p.add_argument("--energy-floor", type=_nonnegative("--energy-floor"), default=None, metavar="J",
                   help="absolute floor of the watchdog tolerance in J (>= 0; default 1e-12)")
    p.add_argument("--step-control", choices=("fixed", "energy"), default=None,
                   help="'energy': the bond residuals choose the macro step (PI controller as in ECCO, with "
                        "rejection and rollback; jacobi and gauss-seidel only); default fixed")
    p.add_argument("--step-tolerance", type=_positive("--step-tolerance"), default=None, metavar="TOL",
                   help="relative tolerance of --step-control energy (> 0; default 1e-2)")
    p.add_argument("--min-step", type=_positive("--min-step"), default=None, metavar="h",
                   help="smallest step of --step-control energy in s (default step size / 1000)")
    p.add_argument("--max-step", type=_positive("--max-step"), default=None, metavar="h",
                   help="largest step of --step-control energy in s (default 2 x step size)")
    p.add_argument("--output-interval", type=_positive("--output-interval"), default=None, metavar="DT",
                   help="also write results_resampled.csv, linearly interpolated onto the grid 0, DT, 2 DT, ... "
                        "(for --step-control energy, whose results.csv is on the accepted steps)")
    p.set_defaults(command_fn="run:run_scenario_cli")

    p = sub.add_parser("compare", help="deviation table between two result folders",
                       description="Compare RUN_DIR/results.csv with REFERENCE_DIR/results.csv on their "
                                   "shared columns: the maximum deviation over time and when it occurs, relative "
                                   "deviation, final and RMS deviation. Different time grids (a variable-step run) "
                                   "are handled by interpolating the reference linearly onto the run's times.")
    p.add_argument("run_dir")
    p.add_argument("reference_dir")
    p.add_argument("--exact", action="store_true",
                   help="compare with REFERENCE_DIR/results_exact.csv (the exact monolithic solution written by "
                        "'reference SCENARIO') instead of results.csv")
    p.add_argument("--json", action="store_true", help="print the table as JSON")
    p.set_defaults(command_fn="reference:compare_cli")

    p = sub.add_parser("export-ssp", help="export the scenario as an SSP archive",
                       description="Write the scenario's system as an SSP 1.0 archive with BeamClamped.fmu "
                                   "(the clamp inside the beam), loadable by libcosim; its default experiment "
                                   "carries a fixed step for libcosim's fixed-step algorithm. It says 'verified' "
                                   "only when a --verify run covered exactly this scenario file, these FMU builds, "
                                   "step, stop time and algorithm (recorded beside the FMUs).")
    p.add_argument("scenario")
    p.add_argument("--out", required=True, metavar="FILE.ssp", help="archive to write")
    p.add_argument("--fmu-dir", default=None, metavar="DIR",
                   help="where the FMUs are (default build/fmus, build/fmus-native for a native scenario); FMUs of "
                        "the other backend there are refused")
    p.add_argument("--rebuild", action="store_true",
                   help="replace FMUs in the FMU folder that were built from other inputs or with the other backend "
                        "(otherwise refused)")
    p.add_argument("--step-size", type=_positive("--step-size"), default=None, metavar="h",
                   help="fixed step of the default experiment for libcosim's fixed-step algorithm (default: the step "
                        "the suite verified for this scenario, else the scenario's step with a warning)")
    p.add_argument("--verify", action="store_true",
                   help="run the exported system with fixed-step Jacobi coupling (what libcosim computes) under the "
                        "energy watchdog over the whole scenario; exit non-zero if it is not trustworthy")
    p.set_defaults(command_fn="export_ssp:export_ssp_cli")

    p = sub.add_parser("sweep", help="robustness sweep of the co-simulation on Dask",
                       description="Run every sample of a sweep file (a base scenario, plant axes of the true plant, "
                                   "design and simulation axes; see scenarios/quick_sweep.toml) as one "
                                   "co-simulation in Dask worker processes; writes DIR/sweep.csv, sweep.parquet, "
                                   "sweep.json and figures. Rerun with the same --out to resume. The sweep owns "
                                   "its --out while it runs (a second sweep or run there is refused). Exit status "
                                   "0: every sample ran; 2: invalid input (sweep file, options, scheduler); 3: some "
                                   "samples failed (recorded) or --out is in use (the holder named); 128 + N: "
                                   "stopped by signal N (130 SIGINT, 143 SIGTERM, 129 SIGHUP; completed samples "
                                   "kept, rerun to resume).")
    p.add_argument("sweep", help="sweep TOML file")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default results/<sweep name>)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing Dask scheduler: tcp://host:port or a scheduler file "
                        "(default: a local cluster of worker processes)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes of the local cluster (integer from 1 to the machine's bound: its cores, "
                        "and its available memory at 512 MiB per worker; default: that bound)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or progress lines")
    p.set_defaults(command_fn="sweep:sweep_cli")
    return ap


def _prog() -> str:
    """The program name for usage lines: the console script's own name, or ``python -m orchestrator``."""
    name = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else ""
    return "python -m orchestrator" if name in ("", "__main__.py", "-c") else name


#: errno values of OSErrors that are the user's mistake (a path), exit code 2
_PATH_ERRNOS = {errno.ENOENT, errno.ENOTDIR, errno.EISDIR, errno.EACCES, errno.EPERM, errno.EROFS, errno.EEXIST,
                errno.ENAMETOOLONG, errno.ELOOP}


def _given_options(args) -> str:
    """The numeric options the user set, for the message of a numerical failure."""
    parts = [f"--set {a}" for a in getattr(args, "set", []) or []]
    for opt in ("elements", "order", "state_weight", "input_weight", "horizon", "stop_time", "step_size"):
        v = getattr(args, opt, None)
        if v is not None and (opt != "elements" or v != 10):
            name = "--" + opt.replace("_", "-")
            parts.append(f"{name} {v:g}" if isinstance(v, float) else f"{name} {v}")
    if getattr(args, "scenario", None):
        parts.append(f"scenario {args.scenario}")
    return ", ".join(parts) or "the default values"


def _output_of(args) -> str | None:
    """The file or folder the command writes (named in an error that carries no file name), or None."""
    out = getattr(args, "out", None)
    return str(out) if out else None


def console_main() -> None:
    """Entry point of ``python -m orchestrator`` and ``timoshenko-cosim``: :func:`main`, then exit.

    The process exits without finalising the interpreter (after the atexit
    handlers ran and stdio was flushed): pythonfmu units leave objects in this
    interpreter whose finalisation at exit corrupted the heap in about one
    process in thirty here ("corrupted double-linked list", SIGABRT, after
    every file had been written), which turned an honest exit code into 134.
    """

    code = main()
    try:
        sys.stdout.flush()
    except BrokenPipeError:                 # the reader closed the pipe (``| head``): quietly, as SIGPIPE would
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except OSError:
            pass
        code = code or 128 + 13
    except (OSError, ValueError) as exc:    # e.g. ``model > /dev/full``: say so, never a silent success
        reason = getattr(exc, "strerror", None) or str(exc)
        try:
            print(f"error: cannot write the standard output: {reason}", file=sys.stderr)
        except (OSError, ValueError):
            pass
        code = code or 1
    try:
        sys.stderr.flush()
    except (OSError, ValueError):
        pass
    atexit._run_exitfuncs()
    os._exit(code)


def main(argv=None) -> int:
    """Run one subcommand; every user mistake ends in one ``error:`` line and a non-zero exit code.

    ``--help`` and argument errors end in the parser, before numpy or scipy are imported (the
    subcommands import what they need). SIGTERM and SIGHUP unwind like Ctrl-C while it runs
    (exit 128 + N); the handlers are put back after.
    """
    ap = build_parser()
    args = ap.parse_args(argv)

    saved = install_exit_signals()
    try:
        return _dispatch(args)
    except KeyboardInterrupt as exc:   # a signal that arrived while an error was being reported
        n = signal_number(exc)
        print(f"\n{args.command}: interrupted ({signal_name(n)})", file=sys.stderr)
        return 128 + n
    finally:
        restore_signals(saved)


def _command(target: str):
    """The function ``module:function`` of :mod:`orchestrator.commands` that runs a subcommand."""
    module, function = target.split(":")
    return getattr(importlib.import_module(f"orchestrator.commands.{module}"), function)


def _dispatch(args) -> int:
    """Run the subcommand of ``args``; every exception a user can cause becomes one line and an exit code."""
    # imported after parsing, so that --help and a bad option load neither numpy nor the layers
    import numpy as np

    from fmus.packaging.files import OutputError
    from orchestrator.commands.options import CliError
    from orchestrator.spec.grid import GridError
    from orchestrator.spec.toml import ScenarioError
    from orchestrator.store.files import OutputBusy

    try:
        return int(_command(args.command_fn)(args) or 0)
    except KeyboardInterrupt as exc:
        n = signal_number(exc)
        print(f"\n{args.command}: interrupted ({signal_name(n)})", file=sys.stderr)
        return 128 + n
    except BrokenPipeError:   # the reader of the standard output closed it (``| head``): as SIGPIPE would, quietly
        return 128 + 13
    except OutputBusy as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 3
    except MemoryError:
        print(f"error: out of memory with {_given_options(args)}; use fewer elements or a shorter run",
              file=sys.stderr)
        return 1
    except (np.linalg.LinAlgError, FloatingPointError, OverflowError, ZeroDivisionError) as exc:
        print(f"error: numerical failure ({type(exc).__name__}: {exc}) with {_given_options(args)}; the values are "
              "outside what the model can compute in double precision", file=sys.stderr)
        return 1
    except (CliError, ParameterError, ScenarioError, OutputError, GridError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:     # raised by the model for values it cannot use: name what the user set
        print(f"error: {exc} (with {_given_options(args)})", file=sys.stderr)
        return 2
    except OSError as exc:
        if exc.filename:
            where = f"{exc.filename}: "
        elif _output_of(args):
            where = f"{_output_of(args)}: "
        else:   # a subcommand without an output file writes only to the standard output
            where = ("cannot write the standard output: " if exc.errno in (errno.ENOSPC, errno.EIO, errno.EFBIG)
                     else "")
        print(f"error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2 if exc.errno in _PATH_ERRNOS else 1
    except RuntimeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001 - a bug: one line, the traceback on request
        if os.environ.get("TIMOSHENKO_COSIM_TRACEBACK"):
            raise
        print(f"error: internal error ({type(exc).__name__}: {exc}); please report it with the traceback that "
              "TIMOSHENKO_COSIM_TRACEBACK=1 prints", file=sys.stderr)
        return 1
