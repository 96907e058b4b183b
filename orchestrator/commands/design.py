"""``model`` and ``design``: the plant's pH model and the controller design report.
"""
from __future__ import annotations

import sys

from fmus.controller.report import design_report
from orchestrator.commands.options import plant_parameters
from orchestrator.results.reports import format_design_report, format_model_summary, model_summary, write_design_outputs
from orchestrator.store.files import check_output_dir, json_dumps


# ----------------------------------------------------------------- subcommands
def cmd_model(args) -> int:

    s = model_summary(plant_parameters(args))
    if args.json:
        print(json_dumps(s))
    else:
        print(format_model_summary(s))
    return 0


def design_kwargs(args) -> dict:
    """The design keywords of build_fmus / design_report from the command-line options."""
    return {"state_weight": args.state_weight, "input_weight": args.input_weight,
            "theta_weight": args.theta_weight, "energy_weight": args.energy_weight,
            "passivity": args.passivity, "reduction": args.reduction, "synthesis": args.synthesis,
            "observer_scale": args.observer_scale, "static_gain": args.static_gain}


def cmd_design(args) -> int:

    params = plant_parameters(args, check_order=True)
    if args.out:
        check_output_dir(args.out, "--out")
    report, d, plant = design_report(params, args.order, horizon=args.horizon, seed=args.seed,
                                     refine_factor=args.refine_factor, baselines=args.baselines, **design_kwargs(args))
    ok = report["passed"] or args.allow_failed_checks
    if args.out:
        write_design_outputs(args.out, report, d, plant, params, controller=ok)
    if args.json:
        print(json_dumps(report))
    else:
        print(format_design_report(report))
        if args.out:
            print(f"  wrote {args.out}/design.json{', controller.json' if ok else ' (no controller.json)'} and figures")
    if report["failed_checks"]:
        reason = "; ".join(report["failed_checks"])
        if args.allow_failed_checks:
            print(f"warning: design failed its checks (allowed by --allow-failed-checks): {reason}", file=sys.stderr)
            return 0
        print(f"error: design failed its checks: {reason} (override with --allow-failed-checks)", file=sys.stderr)
        return 1
    return 0
