"""The Python side of the suite's FMU runtime (``fmus/pyruntime/python_unit.c``) and the entry scripts' import guard.

The FMU binary of a Python unit is our C runtime, not pythonfmu's export library (whose exit-time
finaliser releases a static ``shared_ptr`` a second time after the C++ static destructors ran: a
use-after-free that aborts some hosts at exit). The runtime imports this module from the FMU's
resources and calls

* :func:`create` at ``fmi2Instantiate``: puts the recorded environment on ``sys.path``, checks that
  numpy and scipy import (an ImportError names the interpreter and what is missing), imports the
  unit's class and instantiates it;
* :func:`call` for every other FMI call: runs the slave's method and returns
  ``(status, value, messages)``, the log messages the unit queued (pythonfmu's ``log`` API) being
  passed to the FMI logger by the C side. An exception becomes ``fmi2Error`` with its text logged.

Each FMU bundles a copy of the :mod:`fmus` package in its resources folder,
which pythonfmu puts on ``sys.path``. Several FMUs in one host process share
the first ``fmus`` that was imported; if that copy's folder has since been
deleted (a host that extracts each FMU to a temporary folder and removes it
after use), :func:`use_bundled_fmus` drops the stale modules so the current FMU
imports its own copy. A valid ``fmus`` already imported (an installed package)
is kept.
The entry script (``resources/<module>.py``, needed by pythonfmu's builder) imports the unit's class;
the runtime imports it once per process, so instantiations never re-create classes or grow ``sys.path``.
"""
import importlib
import os
import sys
import traceback


def use_bundled_fmus(script_file: str) -> None:
    """Make ``import fmus`` resolve to a package folder that exists."""
    res = os.path.dirname(os.path.abspath(script_file))
    mod = sys.modules.get("fmus")
    mod_file = getattr(mod, "__file__", None) if mod is not None else None
    if mod is not None and mod_file and os.path.exists(mod_file):
        return
    for name in [n for n in sys.modules if n == "fmus" or n.startswith("fmus.")]:
        del sys.modules[name]
    if res in sys.path:
        sys.path.remove(res)
    sys.path.insert(0, res)


def drop_duplicate_paths() -> None:
    """Remove repeated entries of ``sys.path`` (keeping the first of each), in place."""
    seen = set()
    keep = []
    for p in sys.path:
        if p not in seen:
            seen.add(p)
            keep.append(p)
    if len(keep) != len(sys.path):
        sys.path[:] = keep


#: packages every unit needs besides the standard library
REQUIRED = ("numpy", "scipy")

#: FMI status codes (fmi2Status)
OK, WARNING, DISCARD, ERROR = 0, 1, 2, 3


def _extend_path(paths, front: bool) -> None:
    """Put the recorded ``sys.path`` entries on ``sys.path``: first in an interpreter the FMU started
    (the build environment wins), appended (only those missing) in a host's own interpreter."""
    missing = [p for p in paths if p and p not in sys.path and os.path.isdir(p)]
    if front:
        sys.path[:0] = missing
    else:
        sys.path.extend(missing)


def requirement_problems() -> list:
    """Which of :data:`REQUIRED` cannot be imported here, each with the reason."""
    out = []
    for name in REQUIRED:
        try:
            importlib.import_module(name)
        except ImportError as exc:
            out.append(f"{name} ({exc})")
    return out


def create(resources: str, model_identifier: str, instance_name: str, visible: bool, paths, own: bool):
    """Instantiate the FMU's unit (called by the C runtime at ``fmi2Instantiate`` and ``fmi2Reset``).

    Raises
    ------
    ImportError
        numpy or scipy cannot be imported by this interpreter (the message names the interpreter,
        the packages and the environment the FMU was built with), or the unit's module is missing.
    """
    _extend_path(list(paths), front=bool(own))
    missing = requirement_problems()
    if missing:
        where = (f"the Python this FMU started ({sys.executable}, prefix {sys.prefix})" if own
                 else f"the host's Python ({sys.executable})")
        raise ImportError(f"{model_identifier} needs numpy and scipy: not importable in {where}: "
                          + "; ".join(missing) + f". Recorded build environment: {', '.join(paths) or '(none)'}; "
                          "install numpy and scipy there (see the FMU's documentation/index.html)")
    with open(os.path.join(resources, "slavemodule.txt")) as f:
        module_name = f.read().strip()
    if resources not in sys.path:      # another FMU of the suite served by the same loaded binary
        sys.path.insert(0, resources)
    use_bundled_fmus(os.path.join(resources, module_name + ".py"))
    drop_duplicate_paths()
    module = importlib.import_module(module_name)
    for value in vars(module).values():
        if isinstance(value, type) and getattr(value, "model_identifier", None) == model_identifier:
            return value(instance_name=instance_name, resources=resources, visible=bool(visible))
    raise ImportError(f"{module_name} (in {resources}) defines no unit with model identifier {model_identifier}")


def _drain(slave) -> list:
    queue = getattr(slave, "log_queue", [])
    out = [(int(m.status), str(m.category or "logAll"), str(m.msg)) for m in queue]
    queue.clear()
    return out


def call(slave, method: str, args: tuple):
    """Run ``slave.<method>(*args)`` for the C runtime: ``(status, value, messages)``.

    ``do_step`` returning False is ``fmi2Discard``; any exception is ``fmi2Error`` with its text
    (and the innermost frame) logged under ``logStatusError``.
    """
    try:
        value = getattr(slave, method)(*args)
        status = OK
        if method == "do_step":
            status, value = (OK if value else DISCARD), None
    except Exception as exc:  # noqa: BLE001 - reported through the FMI logger, never raised into C
        frame = traceback.extract_tb(exc.__traceback__)[-1]
        slave.log(f"{getattr(slave, 'instance_name', '?')}: {method} failed: {type(exc).__name__}: {exc} "
                  f"({os.path.basename(frame.filename)}:{frame.lineno})", _error_status())
        status, value = ERROR, None
    return status, value, _drain(slave)


def _error_status():
    from pythonfmu.enums import Fmi2Status  # pythonfmu: present only in the FMU's own interpreter

    return Fmi2Status.error
