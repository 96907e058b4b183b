"""``python -m orchestrator export-ssp``: write the SSP of a scenario, verified when its fixed step is.
"""
from __future__ import annotations

import sys

from orchestrator.engine.master import RunInterrupted
from orchestrator.engine.units import resolve_fmus
from orchestrator.interop.ssp import (VERIFY_ALGORITHM, export_ssp, find_verification, fixed_step_for, is_default_plant,
                                      record_verification, to_clamped, verification_coverage, verification_key,
                                      verify_fixed_step)
from orchestrator.spec.scenario import load_scenario
from orchestrator.store.files import check_output_file
from orchestrator.store.signals import deferred_signals


def export_ssp_cli(args) -> int:
    """``export-ssp``: "verified" only for a verification that covered exactly this export (a
    ``--verify`` now, or one recorded in ``ssp-verifications.json`` with the same scenario file, FMU
    build hashes, step, stop time and algorithm); otherwise "not verified: run with --verify"."""
    check_output_file(args.out, "--out")

    spec = to_clamped(load_scenario(args.scenario))
    paths = resolve_fmus(spec, args.fmu_dir, rebuild=getattr(args, "rebuild", False))
    h, warning = fixed_step_for(spec, args.step_size, default_plant=is_default_plant(spec, paths))
    out = export_ssp(spec, paths, args.out, step_size=h)
    print(f"wrote {out} ({len(paths)} FMUs, {len(spec.bonds)} bonds as {2 * len(spec.bonds)} connections; "
          f"the clamp is inside BeamClamped.fmu; default experiment: libcosim fixed step {h:g} s, "
          f"0 .. {spec.stop_time:g} s)", file=sys.stdout)
    key = verification_key(spec, paths, h)
    if getattr(args, "verify", False):

        with deferred_signals():
            try:
                result = verify_fixed_step(spec, paths, h)
            except RunInterrupted as exc:   # SIGINT/SIGTERM/SIGHUP: not a verdict on the step
                print(f"verification interrupted: {exc}", file=sys.stderr)
                return 128 + int(exc.signum)
        if result is None:
            return 1
        if key is None:
            print("  not verified for later exports: an FMU has no .build-hash (not built by this suite), so what "
                  "the verification covered cannot be recorded")
        else:
            where = record_verification(paths, key, result)
            print(f"  verified: {verification_coverage(key)} (recorded in {where})")
        return 0
    rec = find_verification(paths, key)
    if rec is not None:
        print(f"  verified by --verify on {rec.get('date')}: {verification_coverage(key)}")
        return 0
    print("  not verified: run with --verify (no verification recorded for exactly this scenario file, these FMU "
          f"builds, step {h:g} s, stop time {spec.stop_time:g} s and {VERIFY_ALGORITHM})")
    if warning:
        print(warning, file=sys.stderr)
    return 0
