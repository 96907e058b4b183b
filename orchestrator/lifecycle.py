"""The life of a run's output folder, its signals and its time grid (results that never lie).

Three independent pieces the master composes:

* :class:`RunOutput` -- a run owns its output folder for its lifetime: a lock
  (``.lock``, ``flock``; released by the kernel even on SIGKILL) that a second
  run refuses with :class:`OutputBusy` naming the holder; the results of a
  previous run moved aside into ``previous/``; ``energy.json`` written at the
  start with ``"complete": false`` and ``"status": "running"``, updated as the
  run goes and finalised by write-then-rename. ``energy.json`` versions written
  while running are padded to :data:`STATUS_RESERVE` bytes, so that on a full
  disk the final status can still be written in place into blocks the file
  already owns.
* :class:`CsvWriter` -- rows written whole: each block of rows goes out in one
  ``write``; on any OSError (a full disk) the file is cut back to the last
  complete row, so ``results.csv`` always ends with a complete row. Numbers are
  written shortest-repr (``repr(float)``, which round-trips) and never ``-0``.
* :func:`deferred_signals` -- SIGINT, SIGTERM and SIGHUP only set a flag that
  the master reads between macro steps (pythonfmu units run Python code in this
  interpreter, so a KeyboardInterrupt raised by the default handler would land
  inside a unit's doStep). Every command ends the same way on any of the three:
  status written, lock freed, exit code 128 + N (130, 143, 129).
* Symbolic links: nothing this module writes, locks, renames or deletes is
  reached through a symbolic link (files are opened with ``O_NOFOLLOW``, folder
  entries are examined with ``lstat``), so a link planted in a shared results
  folder cannot make a run overwrite a file elsewhere; such a link is refused
  with a message naming it.
* JSON: every JSON file and ``--json`` output is standard JSON; a non-finite
  number is written as ``null`` and listed in the object's ``"nonfinite"``
  member (key path -> ``"inf"``, ``"-inf"`` or ``"nan"``), see :func:`json_safe`.
* :class:`TimeGrid` -- the communication points: regular steps of h, and a
  shorter final step when the stop time is not a multiple of h, so every run
  ends exactly at its stop time; absurd step counts are refused before the run.
"""
from __future__ import annotations

import errno
import io
import json
import math
import os
import re
import shutil
import signal
import socket
import stat
import sys
import threading
import time as _time
from contextlib import contextmanager

import numpy as np

__all__ = ["OutputError", "OutputBusy", "OutputWriteError", "GridError", "RunOutput", "FolderLock", "CsvWriter",
           "TimeGrid", "open_nofollow", "json_safe", "json_dumps", "restore_nonfinite", "write_text_nofollow",
           "clip_step", "deferred_signals", "stop_requested", "signal_name", "check_output_dir",
           "check_output_file", "check_input_dir", "sanitize_name", "write_json_atomic", "write_csv_columns",
           "iter_csv", "read_csv", "read_csv_decimated", "RUN_FILES", "DEFAULT_MAX_STEPS", "STATUS_RESERVE",
           "HANDLED_SIGNALS", "Terminated", "install_exit_signals", "restore_signals", "signal_number"]

#: Files a run writes into its folder (moved aside into ``previous/`` when a new run starts there).
RUN_FILES = ("results.csv", "energy.json", "energy_history.csv", "theta_b.png", "energy.png", "fig4.png",
             "summary.json", "step_history.csv", "step_size.png", "results_resampled.csv")
#: Marker file of a ``previous/`` folder made by a run (only such a folder is ever replaced).
PREVIOUS_MARKER = ".previous-run"
#: Default limit on the number of macro steps of one run (``--max-steps``).
from .defaults import DEFAULT_MAX_STEPS  # noqa: E402
#: Size energy.json is padded to while the run goes (room for the final status on a full disk).
STATUS_RESERVE = 4096


class OutputError(ValueError):
    """An output or input path cannot be used (the message names the option and the path)."""


class OutputBusy(OutputError):
    """The output folder is locked by another run (the message names the holder)."""


class OutputWriteError(OSError):
    """Writing a result file failed (a full disk, an I/O error); the file ends at its last complete row."""


class GridError(ValueError):
    """The stop time and step size do not give a usable time grid (names both and the step count)."""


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


# ----------------------------------------------------------- writing files
def _write_all(fd: int, data: bytes) -> None:
    """os.write until everything is written (the one low-level writer of this module)."""
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)


def open_nofollow(path: str, flags: int = os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode: int = 0o644) -> int:
    """``os.open`` that never follows a symbolic link at ``path`` (the one way this suite opens a file it writes).

    Raises
    ------
    OutputError
        ``path`` is a symbolic link (named, with the reason: it is not followed).
    OSError
        Any other failure (its ``filename`` is ``path``).
    """
    try:
        return os.open(path, flags | _NOFOLLOW, mode)
    except OSError as exc:
        if exc.errno == errno.ELOOP or (exc.errno in (errno.EEXIST, errno.EMLINK) and os.path.islink(path)):
            raise OutputError(f"{path} is a symbolic link; refusing to write through it (remove it, or choose "
                              "another folder)") from None
        if exc.filename is None:
            exc.filename = path
        raise


def write_text_nofollow(path: str, data, atomic: bool = True) -> None:
    """Write ``data`` (str or bytes) to ``path``, never through a symbolic link; by write-then-rename if ``atomic``."""
    if isinstance(data, str):
        data = data.encode()
    target = f"{path}.tmp" if atomic else path
    if atomic and os.path.islink(target):
        os.unlink(target)
    fd = open_nofollow(target)
    try:
        _write_all(fd, data)
    except OSError as exc:
        os.close(fd)
        if atomic:
            try:
                os.unlink(target)
            except OSError:
                pass
        raise OSError(exc.errno, exc.strerror, path) from None
    os.close(fd)
    if atomic:
        os.replace(target, path)      # replaces a link at ``path`` itself, never its target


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
        _write_all(fd, data)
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
        _write_all(fd, data + b" " * (size - len(data) - 1) + b"\n")
        os.fsync(fd)
    finally:
        os.close(fd)


def _format_rows_repr(a: np.ndarray) -> bytes:
    """Rows of a float array as CSV text, ``repr`` of each number (the reference formatter)."""
    return ("\n".join(",".join(map(repr, r)) for r in a.tolist()) + "\n").encode()


try:  # orjson writes the shortest round-trip digits of a whole float64 array in C (Ryu)
    import orjson as _orjson
except ImportError:  # pragma: no cover - orjson is a dependency; without it rows are formatted by repr
    _orjson = None

# orjson's layout differs from repr's in three places only: it writes 1e-5 <= |x| < 1e-4 in fixed notation
# (repr: 1.5e-05), one-digit negative exponents without the leading zero (1e-7; repr: 1e-07) and positive
# exponents without the sign (1e16; repr: 1e+16). The patterns start with a literal, so re scans fast.
_NOT_BEFORE_E5 = frozenset(b"0123456789.")
_E5_LEAD = frozenset(b"123456789")
_NUM_END = re.compile(rb"[,\n]")


def _fixed_e5_to_exponent(s: bytes) -> bytes:
    """``0.0000D...`` (a number 1e-5 <= |x| < 1e-4 as orjson writes it) to repr's ``D....e-05``."""
    parts = s.split(b"0.0000")
    if len(parts) == 1:
        return s
    out, prev = [parts[0]], parts[0]
    for p in parts[1:]:
        if (not prev or prev[-1] not in _NOT_BEFORE_E5) and p and p[0] in _E5_LEAD:   # a number starts here
            e = _NUM_END.search(p).start()
            out.append((p[:1] + b"." + p[1:e] if e > 1 else p[:1]) + b"e-05" + p[e:])
        else:
            out.append(b"0.0000" + p)
        prev = p
    return b"".join(out)


_NEG_EXP1 = re.compile(rb"e-(?=\d[,\n])")   # literal replacements (no group): no Python call per match
_POS_EXP = re.compile(rb"e(?=\d)")


def _compiled_layout(s: bytes):
    """orjson's nested array as repr-layout CSV lines by the compiled kernel (None without it)."""
    from fmus.native.kernel import csv_rows_from_json

    return csv_rows_from_json(s)


def _format_rows(block: np.ndarray) -> bytes:
    """Rows as CSV text: shortest round-trip repr of every number, ``-0`` written as ``0``.

    The text is exactly ``",".join(map(repr, row))`` per row (``repr(float)``
    is the shortest string that reads back to the same double). A block of
    finite numbers is formatted by orjson in one call and brought to repr's
    layout by three substitutions (about 4x faster than ``repr`` per number);
    a block with nan or inf, or without orjson, goes through ``repr``.
    """
    a = np.ascontiguousarray(block, dtype=float) + 0.0   # + 0.0 turns -0.0 into 0.0 (and copies)
    if a.ndim != 2 or not a.size or _orjson is None or not np.isfinite(a).all():
        return _format_rows_repr(np.atleast_2d(a))
    s = _orjson.dumps(a, option=_orjson.OPT_SERIALIZE_NUMPY)       # b"[[x,y],[z,w]]"
    fixed = _compiled_layout(s)
    if fixed is not None:        # the same fix-ups in one compiled pass (fmus/native/kernel.c)
        return fixed
    s = b"\n".join(s[2:-2].split(b"],[")) + b"\n"                  # (split and join: faster than replace)
    s = _fixed_e5_to_exponent(s)
    if b"e" in s:
        s = _NEG_EXP1.sub(b"e-0", _POS_EXP.sub(b"e+", s))
    return s


class CsvWriter:
    """A CSV file written by whole rows (see the module docstring).

    Parameters
    ----------
    path : str
    header : sequence of str
    chunk : int
        Rows kept in memory before they are written (memory stays O(chunk)).
    """

    def __init__(self, path: str, header, chunk: int = 500):
        self.path = path
        self.ncols = len(header)
        self.chunk = max(1, int(chunk))
        self._buf = np.empty((self.chunk, self.ncols))
        self._n = 0
        self.rows = 0          # rows handed to the writer
        self.rows_written = 0  # rows on disk
        self._fd = open_nofollow(path)
        self._good = 0
        self._write((",".join(header) + "\n").encode(), 0)

    def _write(self, data: bytes, nrows: int) -> None:
        if self._fd is None or self.failed is not None:
            return        # closed, or a write failed already (reported then; the file ends at a complete row)
        try:
            _write_all(self._fd, data)
        except OSError as exc:
            try:
                os.ftruncate(self._fd, self._good)   # back to the last complete row (never needs space)
            except OSError:
                pass
            self._n = 0
            self.failed = OutputWriteError(exc.errno, f"cannot write {self.path}: {_reason(exc)}; the file ends at "
                                                      f"its last complete row (t = {self.last_time:.10g} s)")
            raise self.failed from None
        self._good += len(data)
        self.rows_written += nrows

    last_time = 0.0
    failed = None   # the OutputWriteError of the first failed write

    def append(self, row) -> None:
        """Queue one row (numbers); written when the chunk is full or on :meth:`flush`."""
        self._buf[self._n] = row
        self._n += 1
        self.rows += 1
        if self._n == self.chunk:
            self.flush()

    def append_taken(self, t: float, values, idx) -> None:
        """Queue the row ``[t, values[idx]]`` (copied straight into the chunk, no temporary row)."""
        r = self._buf[self._n]
        r[0] = t
        values.take(idx, out=r[1:])
        self._n += 1
        self.rows += 1
        if self._n == self.chunk:
            self.flush()

    def append_rows(self, rows) -> None:
        """Queue many rows (a 2-D array), copied into the chunk; written as the chunk fills."""
        rows = np.asarray(rows, dtype=float).reshape(-1, self.ncols)
        i, total = 0, len(rows)
        while i < total:
            m = min(self.chunk - self._n, total - i)
            self._buf[self._n:self._n + m] = rows[i:i + m]
            self._n += m
            self.rows += m
            i += m
            if self._n == self.chunk:
                self.flush()

    def append_block(self, block) -> None:
        """Queue many rows at once (a 2-D array)."""
        block = np.asarray(block, dtype=float).reshape(-1, self.ncols)
        self.flush()
        if len(block):
            t = block[-1, 0]
            self._write(_format_rows(block), len(block))
            self.rows += len(block)
            self.last_time = float(t)

    def flush(self) -> None:
        if self._fd is not None and self._n:
            n, self._n = self._n, 0
            self._write(_format_rows(self._buf[:n]), n)
            self.last_time = float(self._buf[n - 1, 0])

    def close(self) -> None:
        """Write what is queued and close (safe to call twice; the file is closed even if the write fails)."""
        if self._fd is None:
            return
        try:
            self.flush()
        finally:
            os.close(self._fd)
            self._fd = None

    @property
    def closed(self) -> bool:
        return self._fd is None


def write_csv_columns(path: str, cols: dict) -> None:
    """A CSV of equal-length columns (name -> array), written like :class:`CsvWriter` writes."""
    names = list(cols)
    w = CsvWriter(path, names)
    try:
        w.append_block(np.column_stack([np.asarray(cols[n], dtype=float) for n in names]))
    finally:
        w.close()


# ----------------------------------------------------------- reading files
def iter_csv(path: str, columns=None, block_bytes: int = 1 << 20):
    """Header and blocks of a CSV written by :class:`CsvWriter`, read in chunks (memory O(block)).

    Yields ``(header, array)``: the selected columns (all, or ``columns`` by
    name) of each block of complete rows. A last line without its newline (a
    run killed while writing) is not a complete row and is skipped.
    """
    with open(path, "rb") as f:
        head = f.readline(1 << 16)
        if not head.endswith(b"\n"):
            raise OutputError(f"{path}: no complete header line (line 1)")
        try:
            header = head.decode("utf-8").strip().split(",")
        except UnicodeDecodeError:
            raise OutputError(f"{path} (line 1): the header is not text (not a CSV written by this suite)") from None
        if not header or any(not h or not h.isprintable() for h in header) or len(set(header)) != len(header):
            raise OutputError(f"{path} (line 1): not a CSV header of named columns; got {head[:80]!r}")
        if columns is None:
            use = list(range(len(header)))
        else:
            missing = [c for c in columns if c not in header]
            if missing:
                raise OutputError(f"{path}: no column {', '.join(missing)} (columns: {', '.join(header)})")
            use = [header.index(c) for c in columns]
        names = [header[i] for i in use]
        rest = b""
        line = 1      # lines before the block
        while True:
            data = f.read(block_bytes)
            if not data:
                break
            data = rest + data
            cut = data.rfind(b"\n") + 1
            rest = data[cut:]
            if cut:
                block = data[:cut]
                try:
                    arr = np.loadtxt(io.BytesIO(block), delimiter=",", usecols=use, ndmin=2, dtype=float)
                    if arr.shape[1] != len(use) or block.count(b",") != (len(header) - 1) * len(arr):
                        raise ValueError
                except (ValueError, IndexError, UnicodeDecodeError):
                    raise OutputError(_bad_row(path, block, line, len(header))) from None
                line += len(arr)
                yield names, arr
        yield names, np.zeros((0, len(use)))


def _bad_row(path: str, block: bytes, line0: int, ncols: int) -> str:
    """The message for the first row of ``block`` that is not ``ncols`` numbers (file and line named)."""
    for i, raw in enumerate(block.split(b"\n")[:-1], start=line0 + 1):
        try:
            fields = raw.decode("ascii").split(",")
            if len(fields) != ncols:
                return f"{path} (line {i}): {len(fields)} fields, the header has {ncols}"
            [float(v) for v in fields]
        except UnicodeDecodeError:
            return f"{path} (line {i}): not text (binary data); not a CSV written by this suite"
        except ValueError:
            return f"{path} (line {i}): not a row of numbers: {raw[:80].decode('ascii', 'replace')!r}"
    return f"{path} (after line {line0}): unreadable rows"


def read_csv(path: str, columns=None) -> dict:
    """Columns of a CSV (see :func:`iter_csv`) as float arrays, name -> array."""
    names, blocks = None, []
    for names, arr in iter_csv(path, columns):
        blocks.append(arr)
    data = np.concatenate(blocks) if blocks else np.zeros((0, len(names or ())))
    return {n: data[:, i] for i, n in enumerate(names)}


def read_csv_decimated(path: str, columns, max_points: int = 20000) -> dict:
    """``columns`` (the first one the abscissa) with at most about ``max_points`` rows, for figures.

    Rows are grouped into buckets of consecutive samples; of each bucket the
    rows holding the minimum and maximum of every other column are kept, so
    peaks stay visible. Reads in chunks: memory O(max_points), not O(run length).
    """
    with open(path, "rb") as f:
        nrows = max(0, sum(chunk.count(b"\n") for chunk in iter(lambda: f.read(1 << 20), b"")) - 1)
    per_bucket = 2 + 2 * (len(columns) - 1)      # first, last, and the rows of each column's min and max
    bucket = max(1, math.ceil(nrows * per_bucket / max(1, max_points)))
    if bucket <= per_bucket:
        return read_csv(path, columns)
    out, pending = [], np.zeros((0, len(columns)))

    def reduce(rows):
        nb = len(rows) // bucket
        if nb == 0:
            return rows
        r = rows[:nb * bucket].reshape(nb, bucket, -1)
        idx = [np.zeros(nb, dtype=int), np.full(nb, bucket - 1)]
        for j in range(1, r.shape[2]):
            idx += [r[:, :, j].argmin(axis=1), r[:, :, j].argmax(axis=1)]
        idx = np.sort(np.stack(idx, axis=1), axis=1)
        sel = r[np.arange(nb)[:, None], idx]
        return sel.reshape(-1, r.shape[2])

    for _, arr in iter_csv(path, columns):
        pending = np.concatenate([pending, arr])
        nb = len(pending) // bucket
        if nb:
            out.append(reduce(pending[:nb * bucket]))
            pending = pending[nb * bucket:]
    if len(pending):
        out.append(pending)
    data = np.concatenate(out) if out else np.zeros((0, len(columns)))
    return {n: data[:, i] for i, n in enumerate(columns)}


# ------------------------------------------------------------ the folder
def _is_run_status(path: str) -> bool:
    """True when ``path`` is a regular file holding a run's status (a JSON object with ``complete``)."""
    try:
        if not stat.S_ISREG(os.lstat(path).st_mode):
            return False
        fd = open_nofollow(path, os.O_RDONLY)
        with os.fdopen(fd, "rb") as f:
            data = json.loads(f.read(1 << 24))
    except (OSError, ValueError, OutputError):
        return False
    return isinstance(data, dict) and "complete" in data


def _is_previous(path: str) -> bool:
    """True when the folder ``path`` is a ``previous/`` a run made: its marker, or only run files (older runs)."""
    names = os.listdir(path)
    if PREVIOUS_MARKER in names:
        return True
    return all(n in RUN_FILES and stat.S_ISREG(os.lstat(os.path.join(path, n)).st_mode) for n in names)


class FolderLock:
    """Exclusive ownership of a folder by one process: ``.lock`` held with ``flock`` (freed by the kernel even on
    SIGKILL), the holder (pid, host, start, command) written in it; never reached through a symbolic link.

    Used by every run (:class:`RunOutput`) and every sweep for their ``--out``.
    """

    def __init__(self, folder: str, option: str = "--out", user: str = "run"):
        self.folder, self.option, self.user = folder, option, user
        self.path = os.path.join(folder, ".lock")
        self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> None:
        """Take the lock; raises :class:`OutputBusy` naming the holder, :class:`OutputError` for a planted link."""
        import fcntl

        if self._fd is not None:
            return
        path = self.path
        for _ in range(10):
            fd = open_nofollow(path, os.O_RDWR | os.O_CREAT)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    os.close(fd)
                    raise
                try:
                    holder = os.read(fd, 4096).decode("utf-8", "replace").strip()
                finally:
                    os.close(fd)
                raise OutputBusy(f"{self.option} {self.folder}: the folder is in use by another run or sweep ("
                                 f"{holder or 'holder unknown'}); wait for it to end or choose another {self.option}"
                                 ) from None
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                os.close(fd)
                raise OutputError(f"{self.option} {self.folder}: .lock there is not a regular file; remove it")
            try:
                same = os.lstat(path).st_ino == os.fstat(fd).st_ino
            except OSError:
                same = False
            if same:   # not unlinked by a run that released it meanwhile
                os.ftruncate(fd, 0)
                cmd = " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv))
                _write_all(fd, f"pid {os.getpid()} on {socket.gethostname()}, started {_now()}: {cmd}\n".encode())
                self._fd = fd
                return
            os.close(fd)
        raise OutputBusy(f"{self.option} {self.folder}: could not lock the folder")

    def release(self) -> None:
        """Give up the folder (removes the lock file; safe to call twice)."""
        if self._fd is not None:
            try:
                if os.lstat(self.path).st_ino == os.fstat(self._fd).st_ino:
                    os.unlink(self.path)
            except OSError:
                pass
            os.close(self._fd)
            self._fd = None

    def __enter__(self):
        self.acquire()
        return self

    def __exit__(self, *exc):
        self.release()


class RunOutput:
    """The output folder of one run for its lifetime (see the module docstring).

    Use :meth:`check` early (before FMUs are built), :meth:`open` when the run
    is about to start, :meth:`update` as it goes, :meth:`finish` with the final
    report, and :meth:`release` when every file (figures included) is written.
    """

    def __init__(self, out: str, option: str = "--out"):
        self.out = out
        self.option = option
        self.energy_path = os.path.join(out, "energy.json")
        self._lock = FolderLock(out, option)
        self.header = {}
        self.moved = []

    def check(self) -> None:
        check_output_dir(self.out, self.option)

    # -- lock --------------------------------------------------------------
    def _acquire(self) -> None:
        self._lock.acquire()

    def release(self) -> None:
        """Give up the folder (removes the lock file; safe to call twice)."""
        self._lock.release()

    @property
    def is_open(self) -> bool:
        return self._lock.held

    # -- lifecycle -----------------------------------------------------------
    def open(self, header: dict) -> None:
        """Create and lock the folder, move a previous run's files aside, write the starting status."""
        if self.is_open:
            return
        check_output_dir(self.out, self.option, create=True)
        self._acquire()
        try:
            self._move_aside()
            self.header = dict(header, complete=False, status="running", started=_now(), pid=os.getpid(),
                               host=socket.gethostname())
            self.update(t=0.0, steps_done=0)
        except BaseException:
            self.release()
            raise

    def _move_aside(self) -> None:
        """Move the files of an earlier run into ``previous/`` (replacing an older ``previous/`` of a run).

        Only files a run of this suite wrote move: the names of :data:`RUN_FILES`,
        regular files (never a link), in a folder whose ``energy.json`` is a run's
        status. Anything else in the way is refused with :class:`OutputError`
        naming it; nothing is moved or deleted then.
        """
        out = self.out
        present = [f for f in RUN_FILES if os.path.lexists(os.path.join(out, f))]
        for f in present:
            st = os.lstat(os.path.join(out, f))
            if not stat.S_ISREG(st.st_mode):
                kind = "a symbolic link" if stat.S_ISLNK(st.st_mode) else "not a regular file"
                raise OutputError(f"{self.option} {out}: {f} there is {kind}, not a file a run wrote; remove it or "
                                  f"choose another {self.option}")
        tmps = [f for f in os.listdir(out) if f.endswith(".tmp") and f[:-4] in RUN_FILES + (".lock",)]
        for f in tmps:
            os.unlink(os.path.join(out, f))      # unlink never follows a link
        if not present:
            return
        if not _is_run_status(os.path.join(out, "energy.json")):
            raise OutputError(f"{self.option} {out}: holds {', '.join(present)} but no energy.json of a run: these "
                              f"files were not written by a run of this suite and are left alone; move them or choose "
                              f"another {self.option}")
        prev = os.path.join(out, "previous")
        if os.path.lexists(prev):
            st = os.lstat(prev)
            if not stat.S_ISDIR(st.st_mode) or not _is_previous(prev):
                what = ("a symbolic link" if stat.S_ISLNK(st.st_mode) else "a file" if not stat.S_ISDIR(st.st_mode)
                        else "a folder that does not hold an earlier run's files")
                raise OutputError(f"{self.option} {out}: previous there is {what}; a run moves the earlier results "
                                  f"into previous/ and will not replace it: rename it or choose another {self.option}")
            shutil.rmtree(prev)
        os.mkdir(prev)
        os.close(open_nofollow(os.path.join(prev, PREVIOUS_MARKER), os.O_WRONLY | os.O_CREAT | os.O_EXCL))
        for f in present:
            os.replace(os.path.join(out, f), os.path.join(prev, f))
        self.moved = present

    def update(self, **fields) -> None:
        """Rewrite energy.json (status running) with the header and ``fields`` (t, steps_done, ...)."""
        try:
            write_json_atomic(self.energy_path, dict(self.header, updated=_now(), **fields), pad_to=STATUS_RESERVE)
        except OSError as exc:
            raise OutputWriteError(exc.errno, f"cannot write {self.energy_path}: {_reason(exc)}") from None

    def finish(self, report: dict) -> None:
        """Final energy.json: ``report`` plus the header, by write-then-rename.

        On a full disk the compact status (how and when the run ended, no
        energy tables) is written in place into the padded running file.
        """
        final = dict(self.header, **report)
        final["ended"] = _now()
        final.pop("updated", None)
        try:
            write_json_atomic(self.energy_path, final)
        except OSError as exc:
            keys = ("complete", "status", "error", "stopped_at", "signal", "steps_done", "step_size", "stop_time",
                    "final_step", "started", "ended", "pid", "scenario")
            compact = {k: final[k] for k in keys if k in final}
            note = f"the full energy report could not be written: {_reason(exc)}"
            compact["error"] = f"{compact['error']}; {note}" if compact.get("error") else note
            _write_json_in_place(self.energy_path, compact)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


# ---------------------------------------------------------------- signals
#: The signals every command ends on in the same documented way (status written, lock freed, exit 128 + N).
HANDLED_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_SIGNALS = HANDLED_SIGNALS
_state = {"depth": 0, "requested": None, "old": {}}


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP received outside a run's stepping (``signum``); handled like SIGINT's KeyboardInterrupt."""

    def __init__(self, signum):
        super().__init__(signum)
        self.signum = signum


def _raise_terminated(signum, frame):
    raise Terminated(signum)


def install_exit_signals() -> dict:
    """Make SIGTERM and SIGHUP raise :class:`Terminated` (SIGINT raises KeyboardInterrupt) in the main thread, so
    that every command, outside the runs' deferred stepping too, unwinds: files closed, locks freed, exit 128 + N.

    Returns the previous handlers (for :func:`restore_signals`)."""
    old = {}
    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGTERM, signal.SIGHUP):
            old[s] = signal.signal(s, _raise_terminated)
    return old


def restore_signals(old: dict) -> None:
    """Put back the handlers :func:`install_exit_signals` replaced."""
    for s, h in old.items():
        signal.signal(s, h if h is not None else signal.SIG_DFL)


def signal_number(exc: BaseException) -> int:
    """The signal a KeyboardInterrupt stands for: its ``signum`` (:class:`Terminated`), else SIGINT."""
    return int(getattr(exc, "signum", signal.SIGINT))


def signal_name(signum) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def stop_requested():
    """The number of the first SIGINT/SIGTERM/SIGHUP received inside :func:`deferred_signals`, else None."""
    return _state["requested"]


def _handler(signum, frame):
    # only a flag and a raw write: this may run inside a unit's Python code (pythonfmu)
    if _state["requested"] is None:
        _state["requested"] = signum
        os.write(2, f"\n{signal_name(signum)}: stopping after the current step\n".encode())
    else:
        os.write(2, f"\n{signal_name(signum)}: already stopping after the current step\n".encode())


@contextmanager
def deferred_signals():
    """While active (outermost use, main thread), SIGINT/SIGTERM/SIGHUP set :func:`stop_requested` instead of raising.

    Nested uses share the outermost one; in other threads this does nothing
    (signal handlers can only be installed by the main thread).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if _state["depth"] == 0:
        _state["requested"] = None
        _state["old"] = {s: signal.getsignal(s) for s in _SIGNALS}
        for s in _SIGNALS:
            signal.signal(s, _handler)
    _state["depth"] += 1
    try:
        yield
    finally:
        _state["depth"] -= 1
        if _state["depth"] == 0:
            for s, h in _state["old"].items():
                signal.signal(s, h if h is not None else signal.SIG_DFL)


# --------------------------------------------------------------- time grid
def clip_step(t: float, h: float, stop: float, rtol: float = 1e-9):
    """The step to take from ``t`` with a proposed ``h`` so that a run ends exactly at ``stop``.

    Returns ``(h_taken, t_end, last)``: ``h_taken = min(h, stop - t)``, where a
    remainder below ``rtol * h`` after a full step is absorbed (the end is then
    ``stop`` exactly, the step stays ``h``); ``t_end`` is ``stop`` for the last step.
    Works for any step size per step (fixed or variable step control).
    """
    remaining = stop - t
    if remaining <= h * (1.0 + rtol):
        if remaining >= h * (1.0 - rtol):
            return h, stop, True
        return remaining, stop, True
    return h, t + h, False


class TimeGrid:
    """Fixed-step communication points from 0 to ``stop`` (see the module docstring).

    ``n_full`` steps of ``h``, then, if ``stop`` is not a multiple of ``h``
    (beyond ``rtol``), one shorter final step ``final_step``; the last point is
    ``stop`` exactly. Times are ``k / (1/h)`` when 1/h is an integer (so
    ``t = 0.03`` is written as 0.03), else ``k h``.

    Raises
    ------
    GridError
        Non-finite or non-positive values, more than ``max_steps`` steps, or a
        step below the time resolution at ``stop``.
    """

    def __init__(self, stop: float, h: float, max_steps: float = DEFAULT_MAX_STEPS, rtol: float = 1e-9,
                 limit_option: str | None = "--max-steps"):
        stop, h = float(stop), float(h)
        if not (math.isfinite(stop) and stop > 0):
            raise GridError(f"stop time must be a finite number > 0; got {stop!r}")
        if not (math.isfinite(h) and h > 0):
            raise GridError(f"step size must be a finite number > 0; got {h!r}")
        ratio = stop / h
        if not math.isfinite(ratio) or ratio > max_steps:
            how = f"raise it with {limit_option}, or use a larger step" if limit_option else "use a larger step"
            raise GridError(f"stop time {stop:g} s with step size {h:g} s would take {ratio:.3g} steps, more than "
                            f"the limit of {max_steps:.3g} ({how})")
        if h < 4 * sys.float_info.epsilon * stop:
            raise GridError(f"step size {h:g} s is below the time resolution at the stop time {stop:g} s")
        n = round(ratio)
        if n >= 1 and abs(n * h - stop) <= rtol * h:
            n_full, final = n, None
        else:
            n_full = math.floor(ratio)
            while n_full > 0 and n_full * h >= stop - rtol * h:
                n_full -= 1
            final = stop - n_full * h
        self.stop, self.h, self.n_full, self.final_step = stop, h, int(n_full), final
        self.max_steps = max_steps
        self.steps = self.n_full + (1 if final is not None else 0)
        inv = 1.0 / h
        self._inv = round(inv) if abs(inv - round(inv)) <= 1e-12 * inv and round(inv) >= 1 else None

    def time(self, k: int) -> float:
        """The k-th communication point (k = 0 .. steps); the last one is ``stop``."""
        if k >= self.steps:
            return self.stop
        return k / self._inv if self._inv is not None else k * self.h

    def points(self, k0: int, k1: int) -> list:
        """``[time(k0), ..., time(k1)]`` as Python floats, computed at once (the same numbers as :meth:`time`)."""
        k = np.arange(k0, k1 + 1, dtype=float)
        t = k / self._inv if self._inv is not None else k * self.h
        t[k >= self.steps] = self.stop
        return t.tolist()

    def step(self, k: int):
        """``(t_k, h_k, t_{k+1})`` of step k."""
        t = self.time(k)
        if k == self.n_full:           # the shorter final step
            return t, self.final_step, self.stop
        return t, self.h, self.time(k + 1)

    def describe(self) -> dict:
        return {"step_size": self.h, "stop_time": self.stop, "steps_planned": self.steps,
                "final_step": self.final_step}
