"""The Dask side of a sweep: the local cluster and the client, scheduler probing, the worker-count bound,
the submission of the build and sample tasks, and the sweep's signal handling."""
from __future__ import annotations

import hashlib
import json
import logging
import os
import signal
import socket
import sys
import threading
from urllib.parse import urlsplit

from fmus.packaging.build import _source_hash
from fmus.packaging.files import write_text_nofollow
from orchestrator.commands.sweep.worker import _guarded, build_controller_fmu, build_plant_fmus, run_sample
from orchestrator.spec.sweep import SweepError, SweepSpec
from orchestrator.store.signals import _raise_terminated


def local_cluster(n: int):
    """A LocalCluster of ``n`` single-threaded worker processes and its client: ``(client, cluster)``."""

    from dask.distributed import Client, LocalCluster  # dask only when a sweep runs (0.4 s import)

    # FMUs run in this process put their resources folders (with a copy of pythonfmu's runtime, no
    # builder binaries) at the front of sys.path; spawned workers inherit sys.path, so hide them
    saved = list(sys.path)
    sys.path[:] = [p for p in sys.path if not os.path.isfile(os.path.join(p, "slavemodule.txt"))]
    # FMU bytes (about 1 MB each) arrive for every true plant: a fixed mmap threshold makes glibc
    # return such blocks to the system instead of growing a fragmented heap (flat worker memory)
    env = {"MALLOC_MMAP_THRESHOLD_": "131072", "MALLOC_TRIM_THRESHOLD_": "65536"}
    old_env = {k: os.environ.get(k) for k in env}
    os.environ.update({k: v for k, v in env.items() if old_env[k] is None})
    # Dask's statistical profiler samples each worker's running thread every 10 ms and keeps one call
    # tree per second for the last 1000 s (distributed.admin.low-level-log-length): measured with
    # tracemalloc, about 30 MB per worker over a 160 s sweep, the whole growth of a long sweep's worker,
    # and stack walks that compete with the sample for the GIL. A sweep reads no profiles: off (the
    # nanny passes this configuration to the worker processes it starts)
    import dask  # dask only when a sweep runs (0.4 s import)

    try:
        with dask.config.set({"distributed.worker.profile.enabled": False}):
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                                   silence_logs=logging.ERROR, memory_limit=0)
    finally:
        sys.path[:] = saved
        for k, v in old_env.items():
            if v is None:
                os.environ.pop(k, None)
    return Client(cluster), cluster


#: Seconds a scheduler has to accept the connection and greet (Dask schedulers greet at once).
HANDSHAKE_TIMEOUT = 10.0
#: Resident memory one sweep worker needs (measured: 250-400 MiB with pythonfmu units, docs/sweeps.md).
WORKER_MEMORY = 512 * 2 ** 20


class SweepOptionError(SweepError):
    """A command-line option of ``sweep`` cannot be used (one line naming it and the allowed range; exit 2)."""

    def __init__(self, option, message):
        super().__init__(option, [message])

    def __str__(self):
        return self.problems[0]


class SchedulerError(SweepOptionError):
    """``--scheduler`` does not lead to a Dask scheduler (the message names the address and what answered)."""

    def __init__(self, message):
        super().__init__("--scheduler", message)


def _scheduler_address(scheduler: str) -> str:
    """The address of ``--scheduler`` (a URL, or read from a scheduler file); SchedulerError naming the file."""
    if "://" in scheduler and not os.path.exists(scheduler):
        return scheduler
    if not os.path.isfile(scheduler):
        raise SchedulerError(f"--scheduler must be tcp://host:port or an existing scheduler file; got {scheduler!r}")
    try:
        with open(scheduler, "rb") as f:
            info = json.loads(f.read(1 << 20).decode("utf-8"))
        address = info["address"]
        if not isinstance(address, str) or "://" not in address:
            raise ValueError(f"address {address!r}")
    except (OSError, ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise SchedulerError(f"--scheduler {scheduler}: not a Dask scheduler file (JSON with \"address\": "
                             f"\"tcp://host:port\"): {type(exc).__name__}: {exc}") from None
    return address


def probe_scheduler(address: str, timeout: float | None = None, shown: str | None = None) -> None:
    """Check that a Dask scheduler listens at ``tcp://host:port`` within ``timeout`` seconds.

    A Dask scheduler sends its handshake (msgpack: ``compression``,
    ``python``, ``pickle-protocol``) as soon as it accepts a connection. An
    address that refuses, does not answer, accepts and stays silent, or
    answers something else (an HTTP server, asked once) is a
    :class:`SchedulerError` naming the address and what answered.
    """

    timeout = HANDSHAKE_TIMEOUT if timeout is None else float(timeout)
    label = f"--scheduler {shown or address}"
    u = urlsplit(address)
    if u.scheme not in ("tcp", "tls"):
        return       # other transports (ucx, ws): left to Dask's own timeout
    host, port = u.hostname, u.port
    if not host or port is None:
        raise SchedulerError(f"{label}: needs host and port (tcp://host:port)")
    try:
        sock = socket.create_connection((host, port), timeout=timeout)
    except socket.timeout:
        raise SchedulerError(f"{label}: no answer from {host}:{port} within {timeout:g} s (nothing accepted the "
                             "connection)") from None
    except OSError as exc:
        raise SchedulerError(f"{label}: cannot connect to {host}:{port}: {exc.strerror or exc}") from None
    with sock:
        if u.scheme == "tls":
            return   # the TLS handshake comes first; Dask's timeout covers the rest
        sock.settimeout(timeout)
        try:
            greeting = sock.recv(256)
        except socket.timeout:
            greeting = None
        except OSError as exc:
            raise SchedulerError(f"{label}: {host}:{port} accepted the connection, then failed: "
                                 f"{exc.strerror or exc}") from None
        if greeting and (b"pickle-protocol" in greeting or b"compression" in greeting):
            return
        if greeting == b"":
            raise SchedulerError(f"{label}: {host}:{port} accepted the connection and closed it without a word "
                                 "(not a Dask scheduler)")
        if greeting is None:    # silent: ask as HTTP once, to say what is listening
            try:
                sock.settimeout(min(2.0, timeout))
                sock.sendall(b"HEAD / HTTP/1.0\r\n\r\n")
                greeting = sock.recv(256)
            except OSError:
                greeting = None
            if not greeting:
                raise SchedulerError(f"{label}: {host}:{port} accepted the connection but sent nothing within "
                                     f"{timeout:g} s (a Dask scheduler greets at once): not a Dask scheduler")
        first = greeting.split(b"\n", 1)[0].strip().decode("ascii", "replace")[:80]
        what = f"an HTTP server answered ({first!r})" if greeting.startswith(b"HTTP/") else f"it answered {first!r}"
        raise SchedulerError(f"{label}: {host}:{port} is not a Dask scheduler: {what}")


def max_workers() -> tuple[int, str]:
    """The most local worker processes this machine can run: ``(n, why)`` (cores, and memory per worker)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    avail = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")
        except (ValueError, OSError, AttributeError):
            avail = None
    by_mem = max(1, avail // WORKER_MEMORY) if avail else cores
    n = max(1, min(cores, by_mem))
    why = (f"{cores} core(s) for this process and {avail / 2 ** 30:.1f} GiB of available memory at "
           f"{WORKER_MEMORY / 2 ** 20:.0f} MiB per worker" if avail else f"{cores} core(s)")
    return n, why


def check_workers(workers: int | None) -> int:
    """``--workers`` within 1 .. :func:`max_workers` (default: that maximum); SweepError naming the bound."""
    n, why = max_workers()
    if workers is None:
        return n
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise SweepOptionError("--workers", f"--workers must be an integer >= 1; got {workers!r}")
    if workers > n:
        raise SweepOptionError("--workers", f"--workers {workers}: this machine can run at most {n} sweep worker "
                                            f"process(es) ({why}); use --workers {n} or fewer, or --scheduler for a "
                                            "cluster")
    return workers


def _client(scheduler: str | None, workers: int | None):
    from dask.distributed import Client  # dask only when a sweep runs (0.4 s import)

    if scheduler:
        address = _scheduler_address(scheduler)
        probe_scheduler(address, shown=scheduler if address == scheduler else f"{scheduler} ({address})")
        try:
            return Client(address, timeout=f"{HANDSHAKE_TIMEOUT:g}s"), None
        except (OSError, TimeoutError, ValueError) as exc:
            raise SchedulerError(f"--scheduler {scheduler}: cannot reach the Dask scheduler at {address} "
                                 f"({type(exc).__name__}: {exc})") from None
    return local_cluster(check_workers(workers))


class _sweep_signals:
    """SIGTERM and SIGHUP interrupt the sweep's client like SIGINT (the client runs no unit code), main thread only."""

    def __enter__(self):

        self.old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGHUP):
                self.old[sig] = signal.signal(sig, _raise_terminated)
        return self

    def __exit__(self, *exc):
        for sig, h in self.old.items():
            signal.signal(sig, h if h is not None else signal.SIG_DFL)


def _blob_key(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=repr).encode()).hexdigest()[:16]


def _cosim_indices(spec: SweepSpec) -> set:
    n = len(spec.samples)
    if spec.metric == "cosim":
        return set(range(n))
    k = min(spec.check_subset, n)
    return {int(round(i * (n - 1) / max(k - 1, 1))) for i in range(k)} if k else set()


def _cached_or_submit(client, fmu_dir: str, tag: str, names, fn, *args):
    """Future of FMU bytes: from ``fmu_dir/tag`` when every file is there, else a build task (whose
    result the client stores there when it completes)."""
    d = os.path.join(fmu_dir, tag)
    paths = {n: os.path.join(d, f"{n}.fmu") for n in names}
    if all(os.path.exists(p) for p in paths.values()):
        return client.scatter({n: open(p, "rb").read() for n, p in paths.items()}, hash=False)

    fut = client.submit(_guarded, fn, *args, key=f"build-{tag}", pure=False, priority=10)

    def store(f):
        try:
            res = f.result()
        except Exception:  # noqa: BLE001 - the samples report the failure
            return
        if isinstance(res, dict):
            os.makedirs(d, exist_ok=True)
            for n, data in res.items():
                write_text_nofollow(paths[n], data)     # beside and renamed, never through a link
    fut.add_done_callback(store)
    return fut


def _submit(client, spec: SweepSpec, todo, cosim_idx, fmu_dir) -> dict:
    src = _source_hash()[:12]
    nominal = spec.nominal.to_dict()
    roles = {os.path.splitext(os.path.basename(u.fmu))[0] for u in spec.scenario.units.values()}
    plant_names = sorted(roles - {"Controller"})
    scenario = (os.path.basename(spec.scenario.path), spec.scenario_text)
    plants, designs, futures = {}, {}, {}
    for s in todo:
        dkey = _blob_key(nominal, s.design, src)
        if dkey not in designs:
            designs[dkey] = _cached_or_submit(client, fmu_dir, f"controller_{dkey}", ["Controller"],
                                              build_controller_fmu, nominal, s.design)
        cosim = s.index in cosim_idx
        pf = None
        if cosim:
            true_plant = dict(nominal, **s.plant, **({"N": s.mesh} if s.mesh else {}))
            backend = str(s.design.get("backend", "pythonfmu"))
            pkey = _blob_key(true_plant, src, *([backend] if backend != "pythonfmu" else []))
            if pkey not in plants:
                plants[pkey] = _cached_or_submit(client, fmu_dir, f"plant_{pkey}", plant_names, build_plant_fmus,
                                                 true_plant, plant_names, backend)
            pf = plants[pkey]
        sd = {"index": s.index, "key": s.key, "axes": s.axes, "design_label": s.design_label, "plant": s.plant,
              "design": s.design, "simulation": s.simulation, "design_key": dkey,
              "channel": dict(s.channel, bonds=list(spec.channels)) if s.channel else {}, "unit": s.unit,
              "mesh": s.mesh}
        fut = client.submit(run_sample, sd, scenario, nominal, pf, designs[dkey], cosim, spec.keep, spec.metric,
                            key=f"sample-{s.key}", pure=False)
        futures[fut] = s
    return futures
