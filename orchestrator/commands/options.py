"""Option values the subcommands share, checked with one line naming the option.
"""
from __future__ import annotations

import os

from fmus.parameters import PlantParameters


class CliError(ValueError):
    """A command-line option is invalid (the message names it and its allowed range)."""


def plant_parameters(args, check_order: bool = False) -> PlantParameters:
    """Plant parameters from --elements, --set and --actuators (and the --order range check)."""
    if args.elements < 1:
        raise CliError(f"--elements must be an integer >= 1; got {args.elements}")
    check_dense_size(args.elements)
    params = PlantParameters.from_assignments(args.set, N=args.elements)
    if getattr(args, "actuators", None):
        try:
            acts = tuple(tuple(float(v) for v in item.split(":")) for item in args.actuators.split(","))
            if any(len(a) != 2 for a in acts):
                raise ValueError
        except ValueError:
            raise CliError(f"--actuators must look like A:B,A:B (numbers in metres); got {args.actuators!r}") from None
        params = params.with_updates(actuators=acts)
    n = 4 * params.N
    if check_order and not (1 <= args.order < n):
        raise CliError(f"--order must be an integer with 1 <= order < {n} (the design-state dimension 4N); got {args.order}")
    return params


def check_dense_size(N: int, option: str = "--elements") -> None:
    """Refuse an N whose dense 4N x 4N matrices (model summary, design) cannot fit in this machine's memory."""
    n = 4 * N
    need = 10 * 8 * n * n          # about ten dense n x n float64 matrices live at once in a design
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not POSIX
        return
    if need > total:
        raise CliError(f"{option} {N}: the dense {n} x {n} matrices need about {need / 2**30:.3g} GiB, more than "
                       f"this machine's {total / 2**30:.3g} GiB; use fewer elements")
