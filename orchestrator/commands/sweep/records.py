"""A sweep's records and tables: reading and checking records.jsonl, and writing sweep.csv, sweep.parquet,
sweep.json (the summary, the channel maps) and the figures."""
from __future__ import annotations

import csv
import io
import json
import math
import os

from fmus.packaging.files import write_text_nofollow
from orchestrator.commands.sweep.figures import _channel_figures, _figures
from orchestrator.spec.sweep import SweepSpec
from orchestrator.store.files import json_dumps, restore_nonfinite
from orchestrator.store.signals import signal_name

#: metric columns of the table, in order (axis columns come first)
COLUMNS = ("index", "key", "design", "status", "error", "stable", "stable_by", "stable_cosim", "stable_eigen",
           "eig_max_real", "eig_method", "cosim_decisive", "prediction_error", "growth_rate", "theta_b_peak",
           "theta_b_peak_time", "theta_b_final", "settling_2", "settling_5", "tail_ratio", "deviation_ratio",
           "energy_residual", "energy_residual_rel", "bond_residual_sum", "max_constraint_violation", "steps",
           "run_wall_s", "sample_wall_s", "controller_passive", "plant_fingerprint",
           "controller_plant_fingerprint", "algorithm", "step_size", "worker", "worker_rss_mb")


#: Types of the record fields (other fields: axis values, checked against the sweep's samples)
_BOOL_FIELDS = {"stable", "stable_cosim", "stable_eigen", "controller_passive", "cosim_decisive"}
_STR_FIELDS = {"key", "design", "status", "error", "stable_by", "plant_fingerprint", "controller_plant_fingerprint",
               "algorithm", "worker", "eig_method", "backend", "stepper"}
_INT_FIELDS = {"index", "steps"}
_STATUSES = ("ok", "failed", "error")


def _record_problem(rec, samples: dict):
    """Why a record read back from records.jsonl is not one this sweep wrote (None: it is)."""
    if not isinstance(rec, dict):
        return "not a JSON object"
    key = rec.get("key")
    if not isinstance(key, str) or key not in samples:
        return f"key {key!r} is not a sample of this sweep"
    s = samples[key]
    if rec.get("index") != s.index or isinstance(rec.get("index"), bool):
        return f"index {rec.get('index')!r} is not the index {s.index} of sample {key}"
    if rec.get("status") not in _STATUSES:
        return f"status {rec.get('status')!r} is not one of {', '.join(_STATUSES)}"
    for k, v in rec.items():
        if v is None or k.startswith("axis:") or k == "nonfinite":
            continue
        if k in _BOOL_FIELDS and not isinstance(v, bool):
            return f"{k} = {v!r} is not true/false"
        if k in _STR_FIELDS and not isinstance(v, str):
            return f"{k} = {v!r} is not a string"
        if k in _INT_FIELDS and (isinstance(v, bool) or not isinstance(v, int)):
            return f"{k} = {v!r} is not an integer"
        if k in COLUMNS and k not in _BOOL_FIELDS | _STR_FIELDS | _INT_FIELDS and (
                isinstance(v, bool) or not isinstance(v, (int, float))):
            return f"{k} = {v!r} is not a number"
    for a, v in s.axes.items():
        if rec.get(f"axis:{a}") != v and not (isinstance(v, float) and isinstance(rec.get(f"axis:{a}"), (int, float))
                                              and math.isclose(rec[f"axis:{a}"], v, rel_tol=1e-15)):
            return f"axis {a} = {rec.get(f'axis:{a}')!r} is not the sample's value {v!r}"
    return None


def _read_records(path: str, samples: dict | None = None, warn=None) -> dict:
    """key -> record from records.jsonl, each checked against the sweep's samples (``samples``: key -> Sample).

    A line cut short by a crash is ignored; a line that is not a record this
    sweep wrote (tampered, random bytes, another sweep's) is left out and its
    sample is run again, with one warning naming the file and the lines.
    """

    out, bad = {}, []
    if not os.path.exists(path):
        return out
    with open(path, "rb") as f:
        lines = f.read().split(b"\n")
    for i, raw in enumerate(lines, start=1):
        if not raw.strip():
            continue
        try:
            rec = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            if i < len(lines):     # not the last, possibly cut line
                bad.append((i, "not a JSON record"))
            continue
        why = _record_problem(rec, samples) if samples is not None else (
            None if isinstance(rec, dict) and isinstance(rec.get("key"), str) else "not a record")
        if why:
            bad.append((i, why))
            continue
        out[rec["key"]] = restore_nonfinite(rec)
    if bad and warn is not None:
        shown = "; ".join(f"line {i}: {why}" for i, why in bad[:3])
        warn(f"warning: {path}: {len(bad)} line(s) are not records of this sweep and are ignored (their samples "
             f"run again): {shown}" + (" ..." if len(bad) > 3 else ""))
    return out


def _table(spec: SweepSpec, records: dict) -> tuple:
    axis_cols = [f"axis:{a.name}" for a in spec.axes]
    rows = sorted(records.values(), key=lambda r: r["index"])
    cols = axis_cols + list(COLUMNS)
    return cols, rows


def write_outputs(spec: SweepSpec, out: str, records: dict, complete: bool, wall: float, workers, ran: int,
                  interrupted=None) -> dict:
    """sweep.csv, sweep.parquet (with pyarrow), sweep.json and the figures, from the records so far.

    Every file is written beside and renamed (never through a symbolic link); sweep.json says
    ``"status"``: ``complete``, ``incomplete`` or ``interrupted`` (with ``"signal"``).
    """

    cols, rows = _table(spec, records)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow([c.replace("axis:", "") for c in cols])
    for r in rows:
        w.writerow(["" if r.get(c) is None else r.get(c) for c in cols])
    write_text_nofollow(os.path.join(out, "sweep.csv"), buf.getvalue())
    files = ["sweep.csv"]
    try:
        import pyarrow as pa  # optional: sweep.parquet only with pyarrow installed
        import pyarrow.parquet as pq  # optional, as above

        table = {}
        for c in cols:
            vals = [r.get(c) for r in rows]
            if all(v is None or isinstance(v, bool) for v in vals):
                table[c.replace("axis:", "")] = pa.array(vals, type=pa.bool_())
            elif all(v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)) for v in vals):
                table[c.replace("axis:", "")] = pa.array([None if v is None else float(v) for v in vals],
                                                         type=pa.float64())
            else:
                table[c.replace("axis:", "")] = pa.array([None if v is None else str(v) for v in vals],
                                                         type=pa.string())
        sink = pa.BufferOutputStream()
        pq.write_table(pa.table(table), sink)
        write_text_nofollow(os.path.join(out, "sweep.parquet"), sink.getvalue().to_pybytes())
        files.append("sweep.parquet")
    except ImportError:
        pass
    summary = _summary(spec, rows, complete, wall, workers, ran)
    if any(a.kind in ("channel", "unit", "mesh") for a in spec.axes):
        summary["channel_maps"] = channel_maps(spec, rows)
    try:
        files += _figures(spec, out, rows)
        if "channel_maps" in summary:
            files += _channel_figures(spec, out, summary["channel_maps"])
    except Exception as exc:  # noqa: BLE001 - a figure problem must not lose the table
        summary["figure_error"] = f"{type(exc).__name__}: {exc}"
    summary["files"] = files + ["sweep.json", "records.jsonl"]
    summary["status"] = ("interrupted" if interrupted is not None else
                         "complete" if summary["complete"] else "incomplete")
    if interrupted is not None:
        summary["signal"] = signal_name(interrupted.signum)
    write_text_nofollow(os.path.join(out, "sweep.json"), json_dumps(summary, indent=1) + "\n")
    return summary


def _summary(spec, rows, complete, wall, workers, ran) -> dict:
    by_design = {}
    for label, settings in spec.designs:
        rs = [r for r in rows if r.get("design") == label]
        n_stable = sum(1 for r in rs if r.get("stable") is True)
        n_unstable = sum(1 for r in rs if r.get("stable") is False)
        by_design[label] = {"settings": settings, "samples": sum(1 for s in spec.samples if s.design_label == label),
                            "done": len(rs), "stable": n_stable, "unstable": n_unstable,
                            "undecided": len(rs) - n_stable - n_unstable,
                            "failed": sum(1 for r in rs if r.get("status") != "ok"),
                            "controller_passive": next((r.get("controller_passive") for r in rs
                                                        if r.get("controller_passive") is not None), None)}
    checked = [r for r in rows if r.get("stable_cosim") is not None and r.get("stable_eigen") is not None
               and r.get("cosim_decisive", True)]
    agree = sum(1 for r in checked if r["stable_cosim"] == r["stable_eigen"])
    headline = "; ".join(f"{lab}: stable in {d['stable']} of {d['samples']} samples"
                         + (f" ({d['undecided']} undecided)" if d["undecided"] else "") for lab, d in by_design.items())
    n_ok = sum(1 for r in rows if r.get("status") == "ok")
    return {"name": spec.name, "description": spec.description, "complete": complete and len(rows) == len(spec.samples),
            "samples": len(spec.samples), "done": len(rows), "ok": n_ok, "failed": len(rows) - n_ok,
            "metric": spec.metric, "stability_decided_by": ("eigenvalues of the co-simulated loop (its one-step "
            "map: true plant, nominal controller, delay lines, wave ends, actuator gains)" if any(
                r.get("eig_method") == "sampled" for r in rows) else "eigenvalues of the closed loop (true plant, "
            "nominal controller)") if spec.metric == "eigen" else "the co-simulation record (decay of the object "
            "outputs over the last two quarters)", "headline": headline, "designs": by_design,
            "eigen_vs_cosim": {"checked": len(checked), "agree": agree},
            "prediction_vs_cosim": _prediction_check(rows),
            "nominal_plant_fingerprint": spec.nominal.fingerprint(), "sampling": spec.method, "seed": spec.seed,
            "axes": [a.name for a in spec.axes], "backend": spec.backend, "backend_reason": spec.backend_reason,
            "wall_time_s": wall, "samples_run_now": ran, "workers": workers,
            "failures": [{"index": r["index"], "design": r.get("design"), "error": r.get("error")}
                         for r in rows if r.get("status") != "ok"][:50]}


def _is_nominal_gain(r) -> bool:
    return all(r.get(f"axis:g_{i}", 1.0) == 1.0 for i in (1, 2, 3))


def channel_maps(spec: SweepSpec, rows) -> dict:
    """Per design and bond kind: the verdict of every (delay, N) cell at nominal actuator gains, and the
    fraction of the actuator-gain draws (not the nominal one) that stay stable in each cell."""
    axes = {a.name: a for a in spec.axes}
    delays = list(axes["delay"].values) if "delay" in axes and axes["delay"].values else [None]
    meshes = list(axes["N"].values) if "N" in axes and axes["N"].values else [None]
    kinds = list(axes["bond_kind"].values) if "bond_kind" in axes and axes["bond_kind"].values else [None]
    out = {}
    for label, _ in spec.designs:
        for kind in kinds:
            cells, gains = [], []
            for d in delays:
                for n in meshes:
                    rs = [r for r in rows if r.get("design") == label and (kind is None or r.get("axis:bond_kind") == kind)
                          and (d is None or r.get("axis:delay") == d) and (n is None or r.get("axis:N") == n)]
                    nom = [r for r in rs if _is_nominal_gain(r)]
                    drawn = [r for r in rs if not _is_nominal_gain(r)]
                    v = nom[0] if nom else None
                    cells.append({"delay": d, "N": n, "stable": None if v is None else v.get("stable"),
                                  "eig_max_real": None if v is None else v.get("eig_max_real"),
                                  "stable_cosim": None if v is None else v.get("stable_cosim")})
                    if drawn:
                        gains.append({"delay": d, "N": n, "draws": len(drawn),
                                      "stable": sum(1 for r in drawn if r.get("stable") is True)})
            out[f"{label}/{kind or 'bonds'}"] = {"design": label, "bond_kind": kind, "nominal_gains": cells,
                                                 "gain_draws": gains}
    return out


#: a co-simulation equals the recursion of its predicted one-step map when they differ by less than this
#: (relative to the peak of theta_b): then the map's eigenvalues are the co-simulation's
PREDICTION_TOL = 1e-8


def _prediction_check(rows) -> dict:
    errs = [r["prediction_error"] for r in rows if isinstance(r.get("prediction_error"), float)]
    return {"checked": len(errs), "agree": sum(1 for e in errs if e <= PREDICTION_TOL), "tolerance": PREDICTION_TOL,
            "max_error": max(errs) if errs else None}
