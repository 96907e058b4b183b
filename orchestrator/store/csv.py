"""CSV tables written whole rows at a time (shortest-repr numbers) and read back in blocks.
"""
from __future__ import annotations

import io
import math
import os
import re

import numpy as np

from fmus.native.kernel import csv_rows_from_json
from fmus.packaging import files as disk  # disk.write_all: the one low-level writer (one place to patch)
from fmus.packaging.files import OutputError, open_nofollow
from orchestrator.store.files import OutputWriteError, _reason

#: Default limit on the number of macro steps of one run (``--max-steps``).


def _format_rows_repr(a: np.ndarray) -> bytes:
    """Rows of a float array as CSV text, ``repr`` of each number (the reference formatter)."""
    return ("\n".join(",".join(map(repr, r)) for r in a.tolist()) + "\n").encode()


try:  # orjson writes the shortest round-trip digits of a whole float64 array in C (Ryu)
    import orjson as _orjson  # optional: orjson formats whole arrays at once (repr of each number otherwise)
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
            disk.write_all(self._fd, data)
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


def read_results(path: str, columns=None) -> dict:
    """Columns of a results.csv (all, or ``columns`` by name) as float arrays, read in chunks.

    A last line without its newline (a run killed while writing) is not a
    complete row and is left out.
    """
    return read_csv(path, columns)


def resample(results: dict, dt: float) -> dict:
    """Columns of a variable-step results.csv linearly interpolated onto 0, dt, 2 dt, ... (up to the last time)."""
    t = results["time"]
    grid = np.arange(0.0, t[-1] + 1e-9 * dt, dt)
    return {k: (grid if k == "time" else np.interp(grid, t, v)) for k, v in results.items()}
