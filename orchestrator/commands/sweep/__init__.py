r"""Robustness sweeps of the co-simulation on Dask (``python -m orchestrator sweep``).

A sweep (see :mod:`orchestrator.spec.sweep` for the file) is a table of samples
mapped over one pure function, :func:`run_sample`, executed by
``dask.distributed`` in worker *processes* (pythonfmu units hold the GIL in
every call): a ``LocalCluster`` with one single-threaded worker process per core
by default, or an existing cluster (``--scheduler tcp://host:port`` or a
scheduler file). The client gathers the records as they complete
(``as_completed``) and appends each to ``records.jsonl`` at once, so an
interrupted sweep restarted with the same ``--out`` resumes without rerunning
a completed sample.

The true plant and the nominal controller
-----------------------------------------
Plant axes perturb the *true* plant: its Beam and Object FMUs are built (with
:func:`fmus.packaging.build.build_fmus`) for the perturbed parameters, once per
distinct plant (cached by fingerprint), while the Controller FMU is built once
per distinct design for the *nominal* plant of the base scenario's ``[build]``
table. Each sample's scenario declares that pairing in
``[build.design_parameters]``: the master's fingerprint check then verifies the
controller is exactly the declared nominal design instead of refusing the
deliberate mismatch, and the table records both fingerprints. Builds run as
Dask tasks; the FMUs reach the workers as bytes (no shared file system), each
worker writes and extracts an FMU once and reuses it for every sample, and the
client keeps a copy under ``OUT/fmus/`` for resumption.

Metrics of a sample
-------------------
From the recorded co-simulation (``metric = "cosim"``), with
:mod:`fmus.metrics` for every definition:

* ``theta_b`` peak, peak time, 2 % and 5 % settling times (final value: the
  mean over the second half of the record);
* tail and deviation ratios against the *open-loop twin*: the exact
  (zero-order-hold matrix exponential) monolithic response of the same true
  plant to the same sources and initial state on the same time grid
  (:func:`fmus.reference.simulate`), computed on the worker once per plant and
  grid. It is exact, so the ratio measures the controller, not the coupling;
* stability, decided from the record: with :math:`a_3, a_4` the largest
  deviation of the object's outputs (``q_1, q_2, v, w``) from their final
  values over the third and fourth quarters of the record, the run is stable
  when it completed and :math:`a_4 < a_3` (the deviation decays), or
  :math:`a_4 \le 10^{-6}` of the signal's peak (settled to rounding);
  undecided when :math:`|\ln(a_4/a_3)| < 0.03` and nothing grows clearly;
  ``growth_rate`` :math:`= \ln(a_4/a_3) / (T/4)` estimates the dominant
  exponent. A run whose values blew up before a unit refused a step counts as
  unstable ("diverged");
* the energy balance residual, bond residuals, the largest clamp violation,
  steps and wall time from the master's energy report.

Every sample also gets the closed-loop eigenvalues of the true plant (design
model level) with the nominal controller (:func:`fmus.controller.design.closed_loop`,
the model code the units use): ``eig_max_real``. A sample with channel axes
(``delay``, ``bond_kind``) or actuator gains gets instead the growth rate of the
co-simulated loop, :math:`\ln\rho/h` of its one-step map
(:func:`orchestrator.engine.loop_prediction.sampled_growth_rate`: the implicit coupling,
the delay lines, the wave ends, the gains), ``eig_method = "sampled"``. Wave bonds
with ``impedance = "matched"`` get :math:`b_i = 1/|D_{ii}|` from the controller's static
gain (:func:`orchestrator.engine.loop_prediction.matched_impedance`). With ``metric = "eigen"``
stability is decided by ``eig_max_real < 0`` and the step-response metrics come
from the exact monolithic closed loop; ``check_subset`` samples (spread evenly)
are co-simulated as well and the agreement is reported (for a sampled
prediction only where the record can decide: :math:`|\sigma|\,T/4 \ge` ``DECISIVE``,
column ``cosim_decisive``). A co-simulated sample with a sampled prediction is also
compared step by step with the recursion of its predicted one-step map from the
same sources (``prediction_error``, relative to the peak of theta_b; summary
``prediction_vs_cosim``): when they agree to ``PREDICTION_TOL`` the map's
eigenvalues are those of the co-simulation, whatever the record can show of a
slow mode. The column ``stable_by`` says which method decided.

A failing sample (a unit refusing a step, a design that cannot be built) is
recorded with its status and message and never stops the sweep.
"""
from __future__ import annotations

import json
import os
import sys
import time

from tqdm import tqdm

from fmus.packaging.files import open_nofollow, write_text_nofollow
from orchestrator.commands.sweep.cluster import (SweepOptionError, _client, _cosim_indices, _submit, _sweep_signals,
                                                 check_workers, local_cluster, max_workers)
from orchestrator.commands.sweep.metrics import cosim_metrics, monolithic, stability_verdict
from orchestrator.commands.sweep.records import COLUMNS, _read_records, write_outputs
from orchestrator.commands.sweep.worker import build_controller_fmu, build_plant_fmus, run_sample, sample_scenario_text
from orchestrator.spec.sweep import SweepError, SweepSpec, load_sweep
from orchestrator.store.files import check_output_dir, json_dumps
from orchestrator.store.run_folder import FolderLock
from orchestrator.store.signals import Terminated, deferred_signals, signal_name, signal_number, stop_requested

__all__ = ["run_sweep", "sweep_cli", "run_sample", "cosim_metrics", "monolithic", "build_plant_fmus",
           "build_controller_fmu", "stability_verdict", "sample_scenario_text", "local_cluster", "COLUMNS",
           "SweepInterrupted", "max_workers"]


class SweepInterrupted(RuntimeError):
    """The user interrupted the sweep (SIGINT, SIGTERM or SIGHUP: ``signum``); completed samples are kept in
    OUT/records.jsonl, the table and sweep.json ("status": "interrupted") are written and the folder is freed."""

    def __init__(self, message, signum=2):
        super().__init__(message)
        self.signum = int(signum)


class _Progress:
    """tqdm bar on a terminal, plain periodic lines otherwise: done / failed / remaining and an ETA."""

    def __init__(self, total: int, done: int, stream=None):
        self.total, self.done, self.failed = total, done, 0
        self.stream = stream or sys.stderr
        self.start = time.perf_counter()
        self.new = 0
        self.last = 0.0
        self.bar = None
        if self.stream.isatty():
            self.bar = tqdm(total=total, initial=done, unit="sample", file=self.stream, dynamic_ncols=True)
            self._postfix()

    def _postfix(self):
        self.bar.set_postfix_str(f"failed {self.failed}, remaining {self.total - self.done}")

    def update(self, failed: bool):
        self.done += 1
        self.new += 1
        self.failed += int(failed)
        if self.bar is not None:
            self.bar.update(1)
            self._postfix()
            return
        now = time.perf_counter()
        if now - self.last >= 5.0 or self.done == self.total:
            self.last = now
            rate = self.new / max(now - self.start, 1e-9)
            eta = (self.total - self.done) / rate if rate > 0 else float("nan")
            print(f"sweep: {self.done}/{self.total} done, {self.failed} failed, {self.total - self.done} remaining, "
                  f"ETA {eta:.0f} s", file=self.stream, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def run_sweep(spec: SweepSpec, out: str, scheduler: str | None = None, workers: int | None = None,
              progress: bool = True, client=None, stop_after: int | None = None) -> dict:
    """Run (or resume) a sweep; writes the table, the summary and the figures into ``out``.

    Parameters
    ----------
    client : dask.distributed.Client, optional
        Use this client (else one is made from ``scheduler`` / ``workers``).
    stop_after : int, optional
        Stop (as if interrupted) after this many new records (tests of resumption).

    Returns
    -------
    dict
        The summary written to ``out/sweep.json``.

    Raises
    ------
    SweepError
        ``out`` holds a different sweep.
    SweepInterrupted
        Interrupted by the user (or ``stop_after``); completed samples are kept.
    """

    check_output_dir(out, "--out", create=True)
    lock = FolderLock(out, "--out", "sweep")
    lock.acquire()        # a second sweep (or a run) into this folder is refused: OutputBusy names the holder
    try:
        with _sweep_signals():
            return _run_locked(spec, out, scheduler, workers, progress, client, stop_after)
    finally:
        lock.release()


def _run_locked(spec, out, scheduler, workers, progress, client, stop_after) -> dict:
    """:func:`run_sweep` in its locked folder."""
    from dask.distributed import as_completed  # dask only when a sweep runs (0.4 s import)

    state_path = os.path.join(out, "sweep_state.json")
    if os.path.exists(state_path):
        try:
            with open(state_path, "rb") as f:
                old = json.loads(f.read(1 << 20).decode("utf-8"))
            if not isinstance(old, dict):
                raise ValueError("not a JSON object")
        except (OSError, ValueError) as exc:
            raise SweepError(out, [f"--out {out}: {state_path} is not a sweep's state file ({exc}); choose another "
                                   "--out or delete the folder"]) from None
        if old.get("digest") != spec.digest:
            raise SweepError(out, [f"--out {out} holds the results of a different sweep ({old.get('name')}, digest "
                                   f"{old.get('digest')}; this one is {spec.digest}): choose another --out or "
                                   "delete the folder"])
    write_text_nofollow(state_path, json.dumps({"name": spec.name, "digest": spec.digest,
                                                "samples": len(spec.samples)}))
    rec_path = os.path.join(out, "records.jsonl")
    by_key = {s.key: s for s in spec.samples}
    records = _read_records(rec_path, by_key, warn=lambda m: print(m, file=sys.stderr))
    todo = [s for s in spec.samples if s.key not in records]
    cosim_idx = _cosim_indices(spec)
    fmu_dir = os.path.join(out, "fmus")
    started = time.perf_counter()
    own = client is None
    cluster = None
    interrupted = None
    n_workers = None
    prog = None
    futures = {}
    try:
        if todo:
            if own:
                with deferred_signals():     # a signal while the cluster starts: acted on once it is whole
                    client, cluster = _client(scheduler, workers)
                if stop_requested() is not None:
                    raise Terminated(stop_requested())
            n_workers = len(client.scheduler_info().get("workers", {}))
            prog = _Progress(len(spec.samples), len(records)) if progress else None
            futures, new = _submit(client, spec, todo, cosim_idx, fmu_dir), 0
            sink = os.fdopen(open_nofollow(rec_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND), "w")
            with sink:
                for fut in as_completed(futures):
                    s = futures[fut]
                    try:
                        rec = fut.result()
                    except Exception as exc:  # noqa: BLE001 - a worker died or a task could not run
                        rec = {"index": s.index, "key": s.key, "design": s.design_label, "status": "error",
                               "error": f"{type(exc).__name__}: {exc}".replace("\n", " ")}
                        rec.update({f"axis:{k}": v for k, v in s.axes.items()})
                    series = rec.pop("series", None)
                    if series is not None:
                        sd = os.path.join(out, "series")
                        os.makedirs(sd, exist_ok=True)
                        write_text_nofollow(os.path.join(sd, f"sample{s.index:05d}.csv"), series)
                        write_text_nofollow(os.path.join(sd, f"sample{s.index:05d}.toml"),
                                            sample_scenario_text(spec, s, rec))
                    sink.write(json_dumps(rec) + "\n")
                    sink.flush()
                    os.fsync(sink.fileno())
                    records[s.key] = rec
                    del futures[fut]
                    if prog:
                        prog.update(rec["status"] != "ok")
                    new += 1
                    if stop_after is not None and new >= stop_after:
                        raise KeyboardInterrupt
    except KeyboardInterrupt as exc:
        n = signal_number(exc)
        interrupted = SweepInterrupted(
            f"sweep interrupted ({signal_name(n)}) after {len(records)} of {len(spec.samples)} samples; rerun the "
            f"same command with --out {out} to resume (completed samples are not rerun)", n)
        for fut in list(futures):
            try:
                fut.cancel()
            except Exception:  # noqa: BLE001 - the client may be closing already
                pass
    finally:
        if prog:
            prog.close()
        with deferred_signals():         # the client and the cluster are closed whole, whatever arrives
            for closer in ((client.close if own and client is not None else None),
                           (cluster.close if cluster is not None else None)):
                if closer is not None:
                    closer()
    wall = time.perf_counter() - started
    summary = write_outputs(spec, out, records, complete=interrupted is None, wall=wall, workers=n_workers,
                            ran=len(todo), interrupted=interrupted)
    if interrupted is not None:
        raise interrupted
    return summary


def _backends(spec: SweepSpec) -> str:
    """The units' backends the samples run, for the sweep's header (``native units (default: ...)``)."""
    used = sorted({s.design.get("backend", "pythonfmu") for s in spec.samples})
    if used == [spec.backend]:
        return f"{spec.backend} units ({spec.backend_reason})"
    return "units: " + " and ".join(used) + " (set by the designs or an axis)"


def sweep_cli(args) -> int:
    """``python -m orchestrator sweep``: exit 0 when every sample ran, 3 when some failed or the folder is in use
    (the holder named), 2 for bad input (options, sweep file, scheduler), 128 + N when stopped by signal N."""
    spec = load_sweep(args.sweep)
    if args.scheduler is None:
        check_workers(args.workers)        # before anything is written
    elif args.workers is not None:
        raise SweepOptionError("--workers", "--workers sets the local cluster's size; it cannot be used with "
                                            "--scheduler (the cluster has its own workers)")
    out = args.out or os.path.join("results", spec.name)
    print(f"sweep {spec.name}: {len(spec.samples)} samples ({len(spec.designs)} design(s), axes "
          f"{', '.join(a.name for a in spec.axes) or 'none'}; stability by {spec.metric}; {_backends(spec)}) -> {out}",
          file=sys.stderr)
    try:
        s = run_sweep(spec, out, scheduler=args.scheduler, workers=args.workers, progress=not args.quiet)
    except SweepInterrupted as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 128 + exc.signum
    print(f"{spec.name}: {s['done']} samples, {s['failed']} failed, in {s['wall_time_s']:.1f} s "
          f"({s['samples_run_now']} run now on {s['workers'] or 0} workers)")
    print(f"  {s['headline']}")
    if s["eigen_vs_cosim"]["checked"]:
        print(f"  eigenvalue and co-simulation verdicts agree on {s['eigen_vs_cosim']['agree']} of "
              f"{s['eigen_vs_cosim']['checked']} samples")
    pc = s.get("prediction_vs_cosim") or {}
    if pc.get("checked"):
        print(f"  the co-simulation equals the recursion of the predicted loop map on {pc['agree']} of "
              f"{pc['checked']} samples (largest difference {pc['max_error']:.1e} of the theta_b peak)")
    print(f"  wrote {out}/" + f", {out}/".join(s["files"]))
    if s["failed"]:
        print(f"warning: {s['failed']} sample(s) failed (status and message in sweep.csv); first: "
              f"{s['failures'][0]['error']}", file=sys.stderr)
        return 3
    return 0
