r"""Run summary: the paper's Fig. 4 and ``summary.json``, a function of the run folders alone.

After a co-simulation has written ``results.csv`` and ``energy.json``, the ``run`` command
(:func:`orchestrator.commands.run.summarise_run`)

1. runs the scenario's twin (``[simulation] compare_with = "open_loop_step.toml"``)
   with the same algorithm, step size and stop time into the subfolder
   ``OUT/<twin name>/``, so that one command gives the comparison;
2. computes the figures of merit of the angular position at b
   (``object.q_2``) with :mod:`fmus.metrics` -- peak, peak time, 2 % and 5 %
   settling times of each run (:func:`~fmus.metrics.response_metrics`), and the
   tail and deviation ratios of the run against its twin
   (:func:`~fmus.metrics.comparison_metrics`) -- from the CSV files as written,
   so anyone can recompute them;
3. reads the energy balance of each run from its ``energy.json``: the total
   residual :math:`\sum_u (H_u - H_u(0)) + \sum_u E_{diss,u} - E_{ext}` and its
   ratio to the energy scale (see docs/theory.md#energy-bookkeeping);
4. writes ``OUT/summary.json``, ``OUT/fig4.png`` (both responses of
   ``object.q_2`` overlaid, the metrics in the legend and the caption) and
   prints a short summary.

Settling times that are not reached within the record are ``null`` in
``summary.json`` (``inf`` in :mod:`fmus.metrics`).
"""
from __future__ import annotations

import json
import math
import os
import sys

import numpy as np

from fmus.metrics import MetricsError
from fmus.packaging.files import OutputError
from orchestrator.results.plots import plot_comparison
from orchestrator.store.csv import iter_csv, read_csv_decimated
from orchestrator.store.files import restore_nonfinite

#: The column every summary is about: the object's rotation, the angular position at b.
OUTPUT = "object.q_2"

#: energy.json keys copied into the summary.
_ENERGY_KEYS = ("total_residual", "max_abs_total_residual", "bond_residual_sum", "max_constraint_violation",
                "energy_scale", "complete")


class SummaryError(ValueError):
    """A run folder cannot be summarised (missing or unreadable files, no angular position at b)."""


def _finite_or_none(v):
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v


def _read_folder(folder: str) -> tuple[str, dict]:
    """(results.csv path, energy.json) of a run folder; the CSV is checked to hold the angular position at b."""

    csv_path, energy_path = os.path.join(folder, "results.csv"), os.path.join(folder, "energy.json")
    for path in (csv_path, energy_path):
        if not os.path.isfile(path):
            raise SummaryError(f"{path} does not exist")
    try:
        with open(energy_path) as f:
            energy = restore_nonfinite(json.load(f))
        next(iter_csv(csv_path, ["time", OUTPUT]))
    except OutputError as exc:
        if "no column" in str(exc):
            raise SummaryError(f"{csv_path} has no 'time' and '{OUTPUT}' columns (the angular position at b)") from None
        raise SummaryError(f"cannot read the run in {folder}: {exc}") from None
    except (OSError, ValueError) as exc:
        raise SummaryError(f"cannot read the run in {folder}: {energy_path}: {exc}") from None
    return csv_path, energy


def _energy(energy: dict) -> dict:
    out = {k: energy.get(k) for k in _ENERGY_KEYS}
    res, scale = energy.get("total_residual"), energy.get("energy_scale")
    out["relative_residual"] = abs(res) / scale if res is not None and scale else None
    return out


# --------------------------------------------------- metrics streamed from the files (memory O(block))
#: A results.csv up to this size has its (t, y) blocks kept after the first complete pass (16 bytes a row, at
#: most about 9 MB), so the summary's passes parse it once; a larger file is read again each pass (memory O(block)).
_CACHE_BYTES = 64 << 20
_cache: dict = {}


def _blocks(path: str, block_bytes: int = 1 << 20):
    """(t, y) blocks of ``time`` and :data:`OUTPUT` of a results.csv, checked as :mod:`fmus.metrics` checks.

    The blocks of a file of at most :data:`_CACHE_BYTES` are kept once read to the end (the same file: path,
    size, inode and modification time); the passes after the first take them from memory."""
    st = os.stat(path)
    key = (os.path.abspath(path), block_bytes, st.st_size, st.st_ino, st.st_mtime_ns)
    if key in _cache:
        yield from _cache[key]
        return
    keep = [] if st.st_size <= _CACHE_BYTES else None
    for t, y in _parsed_blocks(path, block_bytes):
        if keep is not None:
            keep.append((t, y))
        yield t, y
    if keep is not None:
        while len(_cache) >= 4:                    # the run and its twin, with room: never grows with a sweep
            _cache.pop(next(iter(_cache)))
        _cache[key] = keep


def _parsed_blocks(path: str, block_bytes: int):
    """The blocks of :func:`_blocks`, parsed from the file."""
    last = -math.inf
    for _, a in iter_csv(path, ["time", OUTPUT], block_bytes):
        if not len(a):
            continue
        t, y = a[:, 0], a[:, 1]
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
            raise MetricsError(f"{path}: y or t contains non-finite values")
        if t[0] <= last or np.any(np.diff(t) <= 0):
            raise MetricsError(f"{path}: t must be strictly increasing")
        last = float(t[-1])
        yield t, y


class _Settling:
    """The settling time of :func:`fmus.metrics.settling_time`, fed block by block."""

    def __init__(self, y_inf, band, scale):
        self.y_inf, self.limit = y_inf, band * scale
        self.value = None       # time of the sample after the last one outside the band
        self.pending = False    # the last sample seen was outside the band
        self.t0 = None

    def feed(self, t, y):
        if self.t0 is None:
            self.t0 = float(t[0])
        if self.pending:
            self.value, self.pending = float(t[0]), False
        outside = np.flatnonzero(np.abs(y - self.y_inf) > self.limit)
        if outside.size:
            last = int(outside[-1])
            if last == len(t) - 1:
                self.pending = True
            else:
                self.value = float(t[last + 1])

    def result(self):
        if self.pending:
            return math.inf
        return self.value if self.value is not None else self.t0


def _streamed_response(path: str, block_bytes: int = 1 << 20) -> dict:
    """:func:`fmus.metrics.response_metrics` of :data:`OUTPUT` in ``path``, in three passes over the file."""
    n, t0, T, peak, peak_t, peak_abs = 0, None, None, 0.0, 0.0, -1.0
    for t, y in _blocks(path, block_bytes):
        if t0 is None:
            t0 = float(t[0])
        T = float(t[-1])
        n += len(t)
        k = int(np.argmax(np.abs(y)))
        if abs(y[k]) > peak_abs:
            peak_abs, peak, peak_t = float(abs(y[k])), float(y[k]), float(t[k])
    if n < 2:
        raise MetricsError(f"{path}: y needs at least 2 samples; got {n}")
    half = t0 + (T - t0) / 2
    acc, cnt = 0.0, 0
    for t, y in _blocks(path, block_bytes):
        sel = y[t >= half]
        acc += float(sel.sum())
        cnt += sel.size
    y_inf = acc / cnt
    scale = abs(y_inf) if y_inf != 0 else peak_abs
    s2, s5 = _Settling(y_inf, 0.02, scale), _Settling(y_inf, 0.05, scale)
    for t, y in _blocks(path, block_bytes):
        s2.feed(t, y)
        s5.feed(t, y)
    return {"n": n, "t0": t0, "t_end": T, "half": half,
            "metrics": {"peak": peak, "peak_time": peak_t, "final": y_inf, "settling_2": s2.result(),
                        "settling_5": s5.result()}}


def _row_aligned(run_path: str, twin_path_: str):
    """(t_run, t_twin) blocks of equal length, row by row (the files' blocks hold different row counts)."""
    twin = _blocks(twin_path_)
    tt = np.zeros(0)
    for t, _ in _blocks(run_path):
        while len(tt) < len(t):
            nxt = next(twin, None)
            if nxt is None:
                yield t[:len(tt)], tt
                return
            tt = np.concatenate([tt, nxt[0]])
        yield t, tt[:len(t)]
        tt = tt[len(t):]


def _twin_on(run_path: str, twin_path_: str, same_grid: bool, block_bytes: int = 1 << 20):
    """(t, y_run, y_twin) blocks: the twin's values on the run's times (linearly interpolated unless ``same_grid``)."""
    twin = _blocks(twin_path_, block_bytes)
    tt = ty = np.zeros(0)
    done = False
    for t, y in _blocks(run_path, block_bytes):
        if same_grid:
            while len(tt) < len(t) and not done:
                nxt = next(twin, None)
                if nxt is None:
                    done = True
                    break
                tt, ty = np.concatenate([tt, nxt[0]]), np.concatenate([ty, nxt[1]])
            yield t, y, ty[:len(t)]
            tt, ty = tt[len(t):], ty[len(t):]
            continue
        while not done and (not len(tt) or tt[-1] < t[-1]):
            nxt = next(twin, None)
            if nxt is None:
                done = True
                break
            tt, ty = np.concatenate([tt, nxt[0]]), np.concatenate([ty, nxt[1]])
        yield t, y, np.interp(t, tt, ty)
        keep = max(0, int(np.searchsorted(tt, t[-1])) - 1)    # the twin points before the run's next times
        tt, ty = tt[keep:], ty[keep:]


def _streamed_comparison(run_path, twin_path_, same_grid, half, block_bytes: int = 1 << 20) -> dict:
    """:func:`fmus.metrics.comparison_metrics` (twin = open loop, run = closed loop) streamed, two passes."""
    so = sc = 0.0
    cnt = 0
    for t, yc, yo in _twin_on(run_path, twin_path_, same_grid, block_bytes):
        m = t >= half
        so += float(yo[m].sum())
        sc += float(yc[m].sum())
        cnt += int(m.sum())
    yo_inf, yc_inf = so / cnt, sc / cnt
    vo = vc = do = dc = 0.0
    n = 0
    for t, yc, yo in _twin_on(run_path, twin_path_, same_grid, block_bytes):
        m = t >= half
        vo += float(((yo[m] - yo_inf) ** 2).sum())
        vc += float(((yc[m] - yc_inf) ** 2).sum())
        do += float(((yo - yo_inf) ** 2).sum())
        dc += float(((yc - yc_inf) ** 2).sum())
        n += len(t)
    if vo == 0.0 or do == 0.0:
        raise MetricsError("the open-loop response is constant: the ratios are undefined")
    return {"tail_ratio": (vc / cnt) / (vo / cnt), "deviation_ratio": (dc / n) / (do / n)}


def _metrics(m: dict) -> dict:
    return {k: _finite_or_none(v) for k, v in m.items()}


def summary_from_folders(out: str, twin_folder: str | None = None, info: dict | None = None) -> dict:
    """The summary of the run in ``out`` (and of its twin in ``twin_folder``), computed from the files.

    The figures are those of :mod:`fmus.metrics`, computed in a few passes over
    the CSV files a block at a time (memory independent of the run's length).

    Returns
    -------
    dict
        ``theta_b`` (metrics of ``object.q_2``), ``energy``, and with a twin
        ``compare_with`` (its ``theta_b`` and ``energy``) and ``comparison``
        (``tail_ratio``, ``deviation_ratio``: this run over the twin).
    """
    path, energy = _read_folder(out)
    r = _streamed_response(path)
    summary = dict(info or {})
    summary.update({"output": OUTPUT, "samples": r["n"], "t_end": r["t_end"], "theta_b": _metrics(r["metrics"]),
                    "energy": _energy(energy)})
    if twin_folder is not None:
        tpath, tenergy = _read_folder(twin_folder)
        tr = _streamed_response(tpath)
        tol = 1e-9 * max(1.0, abs(r["t_end"]))
        same_grid = tr["n"] == r["n"] and all(np.abs(t - tt).max() <= tol for t, tt in _row_aligned(path, tpath))
        if not same_grid and (abs(tr["t0"] - r["t0"]) > tol or abs(tr["t_end"] - r["t_end"]) > tol):
            raise SummaryError(f"{twin_folder}/results.csv covers [{tr['t0']:g}, {tr['t_end']:g}] s, but "
                               f"{out}/results.csv covers [{r['t0']:g}, {r['t_end']:g}] s: the runs cannot be compared")
        summary["compare_with"] = {"folder": os.path.relpath(twin_folder, out), "theta_b": _metrics(tr["metrics"]),
                                   "energy": _energy(tenergy)}
        # with step control the two runs may take different steps: compare on this run's times
        try:
            summary["comparison"] = _streamed_comparison(path, tpath, same_grid, r["half"])
        except MetricsError as exc:
            summary["comparison"] = {"tail_ratio": None, "deviation_ratio": None, "undefined": str(exc)}
        if not same_grid:
            summary["comparison"]["twin_interpolated"] = True   # linearly, onto this run's sample times
        summary["comparison"]["definition"] = ("tail_ratio = var(this run) / var(twin) on [T/2, T]; deviation_ratio "
                                               "= mean square deviation from the final value, this run / twin")
    return summary


def _fmt_time(v, t_end):
    return f"{v:.2f} s" if v is not None else f"not within {t_end:g} s"


def _label(name, m, t_end):
    return (f"{name}: peak {m['peak']:.4f} rad at {m['peak_time']:.2f} s, "
            f"5 % settling {_fmt_time(m['settling_5'], t_end)}")


def _caption(summary, names) -> str:
    c = summary.get("comparison", {})
    parts = [f"co-simulation, {summary.get('algorithm', '?')} coupling, h = {summary.get('step_size', float('nan')):g} s"]
    if c.get("tail_ratio") is not None:
        parts.append(f"tail ratio {c['tail_ratio']:.2e} (variance on [T/2, T], {names[0]} / {names[1]})")
    e = summary["energy"]
    if e.get("total_residual") is not None:
        parts.append(f"energy residual {e['total_residual']:.1e} J ({names[0]})")
    return "; ".join(parts)


def write_fig4(path: str, out: str, twin_folder: str, summary: dict, names=("closed loop", "open loop")) -> None:
    """Both responses of ``object.q_2`` overlaid, metrics in the legend, settings and ratios in the caption."""

    # decimated (min and max of every bucket kept): the figure's memory does not grow with the run
    run = read_csv_decimated(os.path.join(out, "results.csv"), ["time", OUTPUT])
    twin = read_csv_decimated(os.path.join(twin_folder, "results.csv"), ["time", OUTPUT])
    t_end = summary["t_end"]
    plot_comparison(path, run["time"], twin[OUTPUT], run[OUTPUT], t_open=twin["time"],
                    open_label=_label(names[1], summary["compare_with"]["theta_b"], t_end),
                    closed_label=_label(names[0], summary["theta_b"], t_end),
                    closed_final=summary["theta_b"]["final"], ylabel="angular position at b [rad]",
                    title="Angular position at b, unit step torques (the paper's Fig. 4)",
                    caption=_caption(summary, names))


def print_summary(summary, path):
    t_end = summary["t_end"]
    m = summary["theta_b"]
    print(f"  summary ({path}): angular position at b ({OUTPUT})")
    rows = [(summary.get("scenario", "this run"), m, summary["energy"])]
    if "compare_with" in summary:
        tw = summary["compare_with"]
        rows.append((tw.get("scenario", tw["folder"]), tw["theta_b"], tw["energy"]))
    for name, mm, e in rows:
        res = e.get("total_residual")
        rel = e.get("relative_residual")
        print(f"    {name:22s} peak {mm['peak']:+.4f} rad at {mm['peak_time']:6.2f} s, settling 5 % "
              f"{_fmt_time(mm['settling_5'], t_end)}, 2 % {_fmt_time(mm['settling_2'], t_end)}; energy residual "
              + (f"{res:.2e} J ({rel:.1e} of scale)" if res is not None and rel is not None else "n/a"))
    for w in summary.get("warnings", []):
        print(f"warning: {w}", file=sys.stderr)
    c = summary.get("comparison")
    if c is not None:
        if c.get("tail_ratio") is None:
            print(f"    tail ratio undefined: {c.get('undefined')}")
        else:
            print(f"    tail ratio (variance on [T/2, T], this run / twin) {c['tail_ratio']:.3e}, "
                  f"deviation ratio {c['deviation_ratio']:.3e}")


#: Above this ratio of |total residual| to the energy scale the summary warns that the coupling created
#: or destroyed energy (the implicit coupling stays at rounding, about 1e-14).
ENERGY_WARNING = 1e-6


def summary_warnings(summary) -> list:
    out = []
    runs = [(summary.get("scenario", "this run"), summary["energy"])]
    if "compare_with" in summary:
        runs.append((summary["compare_with"].get("scenario", "twin"), summary["compare_with"]["energy"]))
    for name, e in runs:
        rel = e.get("relative_residual")
        if rel is not None and rel > ENERGY_WARNING:
            out.append(f"{name}: the energy balance does not close: residual {e['total_residual']:.3e} J = {rel:.1e} "
                       f"of the energy scale (> {ENERGY_WARNING:g}); the coupling created or destroyed energy, use "
                       "the implicit coupling or a smaller step (docs/theory.md#energy-bookkeeping)")
    return out

