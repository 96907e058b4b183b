"""What the subprocess probes (probe_bad_input.py, probe_guards.py) share: one call's outcome as JSON data."""
from orchestrator.engine.fmu import FmuCallError


def attempt(fn):
    """Call ``fn``; ``{"ok": True}``, or the failing FMI call with its status and message."""
    try:
        fn()
        return {"ok": True}
    except FmuCallError as exc:
        return {"ok": False, "status": exc.status, "call": exc.call, "message": str(exc)}
