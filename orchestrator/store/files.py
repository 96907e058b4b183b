"""Output and input paths checked before anything is written, and standard JSON (non-finite numbers named).
"""
from __future__ import annotations

import errno
import json
import math
import os
import stat
import time as _time

import numpy as np

from fmus.packaging import files as disk  # disk.write_all: the one low-level writer (one place to patch)
from fmus.packaging.files import OutputError, open_nofollow

#: Default limit on the number of macro steps of one run (``--max-steps``).


class OutputBusy(OutputError):
    """The output folder is locked by another run (the message names the holder)."""


class OutputWriteError(OSError):
    """Writing a result file failed (a full disk, an I/O error); the file ends at its last complete row."""


def _now() -> str:
    return _time.strftime("%Y-%m-%dT%H:%M:%SZ", _time.gmtime())


def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc)


# ------------------------------------------------------------------- paths
def sanitize_name(name: str, default: str = "scenario") -> str:
    """A scenario name made safe as one folder name: ``[A-Za-z0-9._-]`` only, no leading dot, <= 100 chars."""
    parts = [part for part in str(name).replace("\\", "/").split("/") if part not in ("", ".", "..")]
    out = "".join(c if (c.isascii() and (c.isalnum() or c in "._-")) else "_" for c in "_".join(parts))
    out = out.lstrip(".")[:100].strip("_") or default
    return out


def _first_existing(path: str) -> str:
    p = os.path.abspath(path)
    while not os.path.lexists(p):
        parent = os.path.dirname(p)
        if parent == p:
            break
        p = parent
    return p


def check_output_dir(path: str, option: str = "--out", create: bool = False, shown: str | None = None) -> str:
    """Check that ``path`` can be (or is) a writable folder; optionally create it.

    Raises
    ------
    OutputError
        ``option PATH: ...`` naming what is wrong: an existing file where a
        folder is expected, a file on the way, a folder that is not writable or
        on a read-only file system.
    """
    if not path:
        raise OutputError(f"{option}: an empty path is not a folder")
    name = f"{option} {shown or path}"
    if os.path.lexists(path) and not os.path.isdir(path):
        raise OutputError(f"{name}: exists and is not a folder" if shown is None
                          else f"{name}: {path} is a file, not a folder")
    anchor = _first_existing(path)
    if not os.path.isdir(anchor):
        raise OutputError(f"{name}: {anchor} is a file, not a folder")
    if not os.access(anchor, os.W_OK | os.X_OK):
        raise OutputError(f"{name}: {anchor} is not writable")
    _check_path_lengths(path, anchor, name)
    if create:
        made = []
        try:
            _makedirs(path, made)
            probe = os.path.join(path, f".write-test-{os.getpid()}")
            os.close(open_nofollow(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL))
            os.unlink(probe)
        except OSError as exc:
            for d in reversed(made):     # leave nothing behind: the folders this call created
                try:
                    os.rmdir(d)
                except OSError:
                    break
            raise OutputError(f"{name}: cannot write there: {_reason(exc)}") from None
    return path


def _check_path_lengths(path: str, anchor: str, name: str) -> None:
    """Refuse a path with a component longer than the file system's NAME_MAX or longer than PATH_MAX in all."""
    try:
        name_max = os.pathconf(anchor, "PC_NAME_MAX")
        path_max = os.pathconf(anchor, "PC_PATH_MAX")
    except (OSError, ValueError):
        name_max, path_max = 255, 4096
    full = os.path.abspath(path)
    for part in full.split(os.sep):
        if len(os.fsencode(part)) > name_max:
            raise OutputError(f"{name}: the name {part[:40]}... has {len(os.fsencode(part))} bytes, more than the "
                              f"{name_max} the file system allows")
    if len(os.fsencode(full)) + 64 > path_max:   # room for the files written inside
        raise OutputError(f"{name}: the path has {len(os.fsencode(full))} bytes; with the files inside it would "
                          f"exceed the {path_max} bytes the system allows")


def _makedirs(path: str, made: list) -> None:
    """``os.makedirs(path, exist_ok=True)`` that lists the folders it created in ``made`` (outermost first)."""
    path = os.path.abspath(path)
    todo = []
    p = path
    while not os.path.lexists(p):
        todo.append(p)
        p = os.path.dirname(p)
    for d in reversed(todo):
        os.mkdir(d)
        made.append(d)
    if not os.path.isdir(path):
        raise OSError(errno.ENOTDIR, "not a folder", path)


def check_output_file(path: str, option: str = "--out") -> str:
    """Check that a file can be written at ``path`` (its folder is created if missing)."""
    if not path:
        raise OutputError(f"{option}: an empty path is not a file")
    if os.path.isdir(path):
        raise OutputError(f"{option} {path}: is a folder, expected a file")
    if os.path.islink(path):
        raise OutputError(f"{option} {path}: is a symbolic link; refusing to write through it")
    if os.path.lexists(path) and not stat.S_ISREG(os.lstat(path).st_mode):
        raise OutputError(f"{option} {path}: exists and is not a regular file (a device, pipe or socket); "
                          "choose a file name")
    check_output_dir(os.path.dirname(os.path.abspath(path)), option, create=True, shown=path)
    return path


def check_input_dir(path: str, option: str, needs=()) -> str:
    """Check that ``path`` is an existing folder holding the files ``needs``."""
    if not os.path.exists(path):
        raise OutputError(f"{option} {path}: no such folder")
    if not os.path.isdir(path):
        raise OutputError(f"{option} {path}: is not a folder")
    for name in needs:
        f = os.path.join(path, name)
        if not os.path.isfile(f):
            raise OutputError(f"{option} {path}: has no {name}")
    return path


def json_safe(obj, _path: str = "", _found: dict | None = None):
    """``obj`` with every non-finite float replaced by None, and the replaced key paths.

    Returns ``(clean, nonfinite)``: ``nonfinite`` maps the dotted key path of each
    replaced number (list items as ``[i]``) to ``"inf"``, ``"-inf"`` or ``"nan"``.
    Numpy scalars become Python numbers.
    """
    found = {} if _found is None else _found
    if isinstance(obj, dict):
        out = {k: json_safe(v, f"{_path}.{k}" if _path else str(k), found)[0] for k, v in obj.items()}
    elif isinstance(obj, (list, tuple)):
        out = [json_safe(v, f"{_path}[{i}]", found)[0] for i, v in enumerate(obj)]
    elif isinstance(obj, (bool, np.bool_)):
        out = bool(obj)
    elif isinstance(obj, (float, np.floating)):
        v = float(obj)
        if math.isfinite(v):
            out = v
        else:
            found[_path] = "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
            out = None
    elif isinstance(obj, np.integer):
        out = int(obj)
    else:
        out = obj
    return out, found


def json_dumps(obj, **kw) -> str:
    """Standard JSON of ``obj``: non-finite numbers as ``null``, listed in ``"nonfinite"`` (see :func:`json_safe`).

    A dict gets the member ``"nonfinite"`` only when something was replaced; a
    list of dicts gets it per item.
    """
    if isinstance(obj, list):
        return "[" + ", ".join(json_dumps(x, **kw) for x in obj) + "]" if obj else "[]"
    clean, found = json_safe(obj)
    if found and isinstance(clean, dict):
        clean["nonfinite"] = dict(clean.get("nonfinite") or {}, **found)
    kw.setdefault("default", str)
    return json.dumps(clean, allow_nan=False, **kw)


_NONFINITE = {"inf": math.inf, "-inf": -math.inf, "nan": math.nan}


def restore_nonfinite(obj: dict) -> dict:
    """Undo :func:`json_dumps` for top-level keys of a dict read back (``"nonfinite"`` removed)."""
    flags = obj.pop("nonfinite", None) if isinstance(obj, dict) else None
    if isinstance(flags, dict):
        for k, v in flags.items():
            if k in obj and obj[k] is None and v in _NONFINITE:
                obj[k] = _NONFINITE[v]
    return obj


def write_json_atomic(path: str, obj: dict, pad_to: int = 0) -> None:
    """Write ``obj`` as standard JSON to ``path`` by write-then-rename (readers never see a half-written file).

    Non-finite numbers are written as ``null`` and listed in ``"nonfinite"`` (:func:`json_dumps`);
    neither the temporary file nor ``path`` is ever reached through a symbolic link.
    """
    text = json_dumps(obj, indent=1) + "\n"
    data = text.encode()
    if len(data) < pad_to:
        data += b" " * (pad_to - len(data) - 1) + b"\n"
    tmp = f"{path}.tmp"
    if os.path.islink(tmp):
        os.unlink(tmp)
    fd = open_nofollow(tmp)
    try:
        disk.write_all(fd, data)
        os.fsync(fd)
    except OSError:
        os.close(fd)
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    os.close(fd)
    os.replace(tmp, path)


def _write_json_in_place(path: str, obj: dict) -> None:
    """Last resort on a full disk: overwrite ``path`` in place within the blocks it already has."""
    data = (json_dumps(obj, separators=(",", ":")) + "\n").encode()
    size = os.lstat(path).st_size
    if len(data) > size:
        raise OSError(errno.ENOSPC, "no room for the final status in energy.json")
    fd = open_nofollow(path, os.O_WRONLY)
    try:
        disk.write_all(fd, data + b" " * (size - len(data) - 1) + b"\n")
        os.fsync(fd)
    finally:
        os.close(fd)
