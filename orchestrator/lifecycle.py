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
* :func:`deferred_signals` -- SIGINT and SIGTERM only set a flag that the
  master reads between macro steps (pythonfmu units run Python code in this
  interpreter, so a KeyboardInterrupt raised by the default handler would land
  inside a unit's doStep).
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
import sys
import threading
import time as _time
from contextlib import contextmanager

import numpy as np

__all__ = ["OutputError", "OutputBusy", "OutputWriteError", "GridError", "RunOutput", "CsvWriter", "TimeGrid",
           "clip_step", "deferred_signals", "stop_requested", "signal_name", "check_output_dir",
           "check_output_file", "check_input_dir", "sanitize_name", "write_json_atomic", "write_csv_columns",
           "iter_csv", "read_csv", "read_csv_decimated", "RUN_FILES", "DEFAULT_MAX_STEPS", "STATUS_RESERVE"]

#: Files a run writes into its folder (moved aside into ``previous/`` when a new run starts there).
RUN_FILES = ("results.csv", "energy.json", "energy_history.csv", "theta_b.png", "energy.png", "fig4.png",
             "summary.json")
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
    if create:
        try:
            os.makedirs(path, exist_ok=True)
            probe = os.path.join(path, f".write-test-{os.getpid()}")
            with open(probe, "w"):
                pass
            os.unlink(probe)
        except OSError as exc:
            raise OutputError(f"{name}: cannot write there: {_reason(exc)}") from None
    return path


def check_output_file(path: str, option: str = "--out") -> str:
    """Check that a file can be written at ``path`` (its folder is created if missing)."""
    if not path:
        raise OutputError(f"{option}: an empty path is not a file")
    if os.path.isdir(path):
        raise OutputError(f"{option} {path}: is a folder, expected a file")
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


def write_json_atomic(path: str, obj: dict, pad_to: int = 0) -> None:
    """Write ``obj`` as JSON to ``path`` by write-then-rename (readers never see a half-written file)."""
    text = json.dumps(obj, indent=1, allow_nan=True) + "\n"
    data = text.encode()
    if len(data) < pad_to:
        data += b" " * (pad_to - len(data) - 1) + b"\n"
    tmp = f"{path}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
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
    data = (json.dumps(obj, separators=(",", ":")) + "\n").encode()
    size = os.path.getsize(path)
    if len(data) > size:
        raise OSError(errno.ENOSPC, "no room for the final status in energy.json")
    fd = os.open(path, os.O_WRONLY)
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
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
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
        head = f.readline()
        if not head.endswith(b"\n"):
            raise OutputError(f"{path}: no complete header line")
        header = head.decode().strip().split(",")
        if columns is None:
            use = list(range(len(header)))
        else:
            missing = [c for c in columns if c not in header]
            if missing:
                raise OutputError(f"{path}: no column {', '.join(missing)} (columns: {', '.join(header)})")
            use = [header.index(c) for c in columns]
        names = [header[i] for i in use]
        rest = b""
        while True:
            data = f.read(block_bytes)
            if not data:
                break
            data = rest + data
            cut = data.rfind(b"\n") + 1
            rest = data[cut:]
            if cut:
                arr = np.loadtxt(io.BytesIO(data[:cut]), delimiter=",", usecols=use, ndmin=2, dtype=float)
                yield names, arr
        yield names, np.zeros((0, len(use)))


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
        self._lock_fd = None
        self.header = {}
        self.moved = []

    def check(self) -> None:
        check_output_dir(self.out, self.option)

    # -- lock --------------------------------------------------------------
    def _acquire(self) -> None:
        import fcntl

        path = os.path.join(self.out, ".lock")
        for _ in range(10):
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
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
                raise OutputBusy(f"{self.option} {self.out}: the folder is in use by another run ("
                                 f"{holder or 'holder unknown'}); wait for it to end or choose another {self.option}"
                                 ) from None
            try:
                same = os.path.exists(path) and os.stat(path).st_ino == os.fstat(fd).st_ino
            except OSError:
                same = False
            if same:   # not unlinked by a run that released it meanwhile
                os.ftruncate(fd, 0)
                cmd = " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv))
                os.write(fd, f"pid {os.getpid()} on {socket.gethostname()}, started {_now()}: {cmd}\n".encode())
                self._lock_fd = fd
                return
            os.close(fd)
        raise OutputBusy(f"{self.option} {self.out}: could not lock the folder")

    def release(self) -> None:
        """Give up the folder (removes the lock file; safe to call twice)."""
        if self._lock_fd is not None:
            try:
                os.unlink(os.path.join(self.out, ".lock"))
            except OSError:
                pass
            os.close(self._lock_fd)
            self._lock_fd = None

    @property
    def is_open(self) -> bool:
        return self._lock_fd is not None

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
        present = [f for f in RUN_FILES if os.path.lexists(os.path.join(self.out, f))]
        tmps = [f for f in os.listdir(self.out) if f.endswith(".tmp")]
        for f in tmps:
            os.unlink(os.path.join(self.out, f))
        if not present:
            return
        prev = os.path.join(self.out, "previous")
        if os.path.isdir(prev) and not os.path.islink(prev):
            shutil.rmtree(prev)
        elif os.path.lexists(prev):
            os.unlink(prev)
        os.mkdir(prev)
        for f in present:
            os.replace(os.path.join(self.out, f), os.path.join(prev, f))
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
_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_state = {"depth": 0, "requested": None, "old": {}}


def signal_name(signum) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def stop_requested():
    """The number of the first SIGINT/SIGTERM received inside :func:`deferred_signals`, else None."""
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
    """While active (outermost use, main thread), SIGINT/SIGTERM set :func:`stop_requested` instead of raising.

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
