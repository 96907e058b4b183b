"""``python -m orchestrator build``: the unit FMUs of a plant and its controller.
"""
from __future__ import annotations

from fmus.packaging.build import build_fmus, default_fmu_dir
from orchestrator.commands.design import design_kwargs
from orchestrator.commands.options import plant_parameters
from orchestrator.store.files import check_output_dir


def cmd_build(args) -> int:



    params = plant_parameters(args, check_order=True)
    args.out = args.out or default_fmu_dir(args.backend)
    check_output_dir(args.out, "--out", create=True)
    build_fmus(params, args.order, args.out, force=args.force, seed=args.seed,
               allow_failed_checks=args.allow_failed_checks, log=print, backend=args.backend,
               **design_kwargs(args))
    return 0
