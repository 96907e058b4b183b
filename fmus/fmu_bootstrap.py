"""Import guard run first by every slave script inside an FMU.

Each FMU bundles a copy of the :mod:`fmus` package in its resources folder,
which pythonfmu appends to ``sys.path``. Several FMUs in one host process share
the first ``fmus`` that was imported; if that copy's folder has since been
deleted (a host that extracts each FMU to a temporary folder and removes it
after use), this guard drops the stale modules so the current FMU imports its
own copy. A valid ``fmus`` already imported (an installed package) is kept.
"""
import os
import sys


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
