"""One co-simulation unit driven through fmpy (the only way the master touches an FMU).

:class:`FmuUnit` extracts an FMU, instantiates it with a logger that keeps the
unit's messages, maps variable names to value references, and wraps every FMI
call so that a failing status raises :class:`FmuCallError` naming the unit, the
call, the simulation time and the status, together with the unit's last log
messages.

With native units (compiled C, about 1 us per step) the master's own Python
work is what a macro step costs, so the hot path is lean: :meth:`FmuUnit.exchange_bound`
does fmi2SetReal -> fmi2DoStep -> fmi2GetReal with fmpy's loaded FMI functions
directly on the master's coupling vectors (:meth:`FmuUnit.bind`: the units read
their inputs from and write their outputs into the rows of one numpy array, no
copy), :meth:`FmuUnit.exchange_step` does the same on preallocated ctypes buffers
(one timing per exchange, not per call), and
:meth:`FmuUnit.snapshot` keeps one rollback state per unit that units which
overwrite a given state in place (FMI 2.0, fmi2GetFMUstate with a non-NULL
state: the native units) refresh with one call and no allocation.
"""
from __future__ import annotations

import atexit
import ctypes
import hashlib
import os
import shutil
from ctypes import byref, c_double, c_int, c_size_t, c_uint, c_void_p
from time import perf_counter

import numpy as np
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, calloc, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, free)
from fmpy.logging import addLoggerProxy

from orchestrator.engine.fmu_check import safe_extract

__all__ = ["FmuCallError", "FmuUnit", "keep_pythonfmu_exit_safe"]

_STATUS = ["ok", "warning", "discard", "error", "fatal", "pending"]
_TRUE = c_int(1)

#: (path, size, mtime) -> extraction folder, shared by all instances of one FMU in this process
_EXTRACTED: dict = {}


#: (binary file name, SHA-256) -> the first extracted copy of that shared library in this process
_BINARIES: dict = {}


def _share_binaries(unzipdir: str) -> None:
    """Hard-link each binary to an identical one extracted before, so the dynamic loader maps it once.

    FMUs built from one generator (pythonfmu: the same library in every Beam.fmu, whatever its
    parameters) differ only in their resources; a process that loads many of them (a sweep
    worker: one Beam.fmu per true plant) would otherwise map a new copy of the library per FMU and
    never unmap it (see :meth:`FmuUnit.close`). glibc's dlopen identifies a loaded object by device
    and inode, so a hard link to the first copy reuses it; instances still read their own resources.
    """

    bdir = os.path.join(unzipdir, "binaries")
    for root, _, files in os.walk(bdir):
        for name in files:
            p = os.path.join(root, name)
            with open(p, "rb") as f:
                key = (os.path.relpath(p, bdir), hashlib.sha256(f.read()).hexdigest())
            first = _BINARIES.get(key)
            if first is None or not os.path.exists(first):
                _BINARIES[key] = p
                continue
            try:
                tmp = p + ".link"
                os.link(first, tmp)
                os.replace(tmp, p)
            except OSError:  # another file system: keep the copy
                pass


def _extracted(path: str) -> str:
    """Extract an FMU once per process (instances share the folder; removed at exit)."""
    st = os.stat(path)
    key = (os.path.abspath(path), st.st_size, st.st_mtime_ns)
    d = _EXTRACTED.get(key)
    if d is None or not os.path.isdir(d):
        d = safe_extract(path)     # within the size limit; a partial extraction is removed
        _share_binaries(d)
        _EXTRACTED[key] = d
    return d


#: instance name -> message list of the live unit with that name
_LOG_SINKS: dict = {}
_CALLBACKS = []


def _log(component, instance, status, category, message):
    name = instance.decode("utf-8", "replace") if instance else ""
    text = message.decode("utf-8", "replace") if message else ""
    label = _STATUS[status] if 0 <= status < len(_STATUS) else str(status)
    _LOG_SINKS.setdefault(name, []).append(f"[{label}] {text}")


def _shared_callbacks():
    """One callback structure for all units: fmpy's logger proxy (which formats the variadic
    message) keeps a single target, so messages are dispatched by instance name."""
    if not _CALLBACKS:
        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(_log)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        try:
            addLoggerProxy(byref(cb))
        except Exception:  # noqa: BLE001 - messages then arrive unformatted
            pass
        _CALLBACKS.append(cb)
    return _CALLBACKS[0]


#: pythonfmu runtime libraries loaded in this process (their finalizer is called once at exit)
_PYTHONFMU_LIBRARIES: dict = {}


def keep_pythonfmu_exit_safe(fmu) -> None:
    """Register the library of an fmpy FMU object so that pythonfmu's finalizer runs before process exit.

    pythonfmu 0.7's runtime destroys its global interpreter-state ``shared_ptr`` among the C++
    static destructors and then, in the library destructor, assigns to that destroyed object
    (``finalizePythonInterpreter``): a write into freed memory that corrupted the heap at exit
    ("corrupted double-linked list" from an unrelated ``free``, seen under valgrind as an invalid
    read in ``finalizePythonInterpreter``). Calling the exported ``finalizePythonInterpreter``
    once from a Python ``atexit`` handler, while the object is alive, releases it cleanly; the
    later calls then find it empty. With a Python host pythonfmu does not own the interpreter,
    so this only drops its bookkeeping.
    """
    dll = getattr(fmu, "dll", None)
    if dll is None:
        return
    try:
        fn = dll.finalizePythonInterpreter
    except AttributeError:  # not a pythonfmu FMU
        return
    _PYTHONFMU_LIBRARIES.setdefault(dll._handle, fn)


def _mapped_pythonfmu_finalizers():
    """finalizePythonInterpreter of every FMU binary mapped in this process (any host: fmpy, libcosim)."""

    try:
        with open("/proc/self/maps") as f:
            lines = f.read().splitlines()
    except OSError:  # not Linux
        return []
    paths = set()
    for line in lines:
        parts = line.split(None, 5)
        if len(parts) == 6:
            path = parts[5].removesuffix(" (deleted)")
            if path.endswith(".so") and "/binaries/" in path:
                paths.add(path)
    out = []
    for path in sorted(paths):
        try:  # RTLD_NOLOAD: a handle to the already loaded library, never a new load
            lib = ctypes.CDLL(path, mode=os.RTLD_NOLOAD | os.RTLD_LAZY)
            out.append((lib._handle, lib.finalizePythonInterpreter))
        except (OSError, AttributeError):
            continue
    return out


@atexit.register
def _finalize_pythonfmu_libraries():
    found = dict(_PYTHONFMU_LIBRARIES)
    found.update(_mapped_pythonfmu_finalizers())
    for fn in found.values():
        fn()
    _PYTHONFMU_LIBRARIES.clear()


@atexit.register
def _cleanup_extracted():
    for d in _EXTRACTED.values():
        shutil.rmtree(d, ignore_errors=True)


class FmuCallError(RuntimeError):
    """An FMI call returned a status other than OK (or warning).

    Attributes
    ----------
    unit, call, time, status, messages
    """

    def __init__(self, unit: str, call: str, time: float, status: str, messages=()):
        self.unit, self.call, self.time, self.status = unit, call, time, status
        self.messages = list(messages)
        detail = "; ".join(self.messages[-3:])
        super().__init__(f"unit '{unit}': {call} failed at t = {time:.10g} s with status {status}"
                         + (f": {detail}" if detail else ""))


class FmuUnit:
    """An FMI 2.0 co-simulation FMU instantiated through fmpy.

    Parameters
    ----------
    path : str
        The .fmu file.
    name : str
        Instance name (used in messages and result columns).
    logging : bool
        fmi2Instantiate's loggingOn (default True: pythonfmu forwards a unit's
        error messages only with logging on).
    """

    def __init__(self, path: str, name: str, logging: bool = True):
        self.path = str(path)
        self.name = name
        self.md = read_model_description(self.path)
        self.variables = {v.name: v for v in self.md.modelVariables}
        self.vr = {n: v.valueReference for n, v in self.variables.items()}
        self.causality = {n: v.causality for n, v in self.variables.items()}
        self.messages = []
        self.call_time = 0.0  # seconds spent inside FMI calls (for the master's overhead figure)
        self.calls = 0
        self._unzip = _extracted(self.path)
        self.time = 0.0
        _LOG_SINKS[name] = self.messages
        self._callbacks = _shared_callbacks()
        cs = self.md.coSimulation
        if cs is None:
            raise ValueError(f"{self.path} is not a co-simulation FMU")
        self.fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=self._unzip, modelIdentifier=cs.modelIdentifier,
                             instanceName=name)
        keep_pythonfmu_exit_safe(self.fmu)
        try:
            self.fmu.instantiate(callbacks=self._callbacks, loggingOn=logging)
        except Exception as exc:
            raise FmuCallError(name, "fmi2Instantiate", 0.0, "error", self.messages) from exc
        self._alive = True
        # fmpy's loaded FMI functions, called without its per-call wrapper on the hot path
        self._fast_get = self._raw("fmi2GetReal")
        self._fast_set = self._raw("fmi2SetReal")
        self._fast_step = self._raw("fmi2DoStep")
        self._fast_get_state = self._raw("fmi2GetFMUstate")
        self._fast_set_state = self._raw("fmi2SetFMUstate")
        self._comp = self.fmu.component
        # the same loaded functions without ctypes argument conversion (every argument is passed as a
        # ctypes object of the C type): about half the cost of a call through fmpy's prototypes
        self._lean = self._lean_functions()
        self._comp_p = c_void_p(self._comp) if self._lean else None
        self._h, self._hc = None, None   # the last step size of exchange_bound, as a c_double
        if self._lean:
            self._lset, self._lstep, self._lget = (self._lean[f] for f in ("fmi2SetReal", "fmi2DoStep", "fmi2GetReal"))
        #: the unit overwrites a given FMU state in place (our native units say so in generationTool)
        self.reuses_states = "native backend" in (self.md.generationTool or "")
        self._snapshot = None

    # ------------------------------------------------------------- plumbing
    def _call(self, call: str, fn, *args):
        t0 = perf_counter()
        try:
            return fn(*args)
        except FMICallException as exc:
            status = str(exc).split("(")[-1].rstrip(").") if "(" in str(exc) else "error"
            raise FmuCallError(self.name, call, self.time, status, self.messages) from exc
        finally:
            self.call_time += perf_counter() - t0
            self.calls += 1

    # ---------------------------------------------------- hot-path I/O (preallocated)
    def real_io(self, refs) -> "RealIO":
        """Preallocated buffers for repeated get/set of a fixed list of value references."""
        return RealIO(refs)

    def _raw(self, fname: str):
        fns = getattr(self.fmu, "_functions", None)
        return fns.get(fname) if fns else None

    def _check(self, call: str, status: int):
        if status > 1:
            label = _STATUS[status] if 0 <= status < len(_STATUS) else str(status)
            raise FmuCallError(self.name, call, self.time, label, self.messages)

    def _fast(self, call: str, fn, *args) -> None:
        """Call one of fmpy's loaded FMI functions directly (timed, status checked)."""
        t0 = perf_counter()
        try:
            self._check(call, fn(*args))
        finally:
            self.call_time += perf_counter() - t0
            self.calls += 1

    def _lean_functions(self):
        dll = getattr(self.fmu, "dll", None)
        if dll is None:
            return None
        fns = {}
        try:
            for name in ("fmi2SetReal", "fmi2GetReal", "fmi2DoStep", "fmi2GetFMUstate", "fmi2SetFMUstate"):
                f = dll[name]          # a new function object: fmpy's prototype stays untouched
                f.restype = c_int
                fns[name] = f
        except (AttributeError, TypeError):
            return None
        return fns

    def exchange_step(self, wio: "RealIO", values, t: float, h: float, rio: "RealIO") -> np.ndarray:
        """fmi2SetReal(wio, values), fmi2DoStep(t, h), fmi2GetReal(rio): the unit's whole step.

        ``values=None``: ``wio.arr`` holds the inputs already. Returns ``rio.arr`` itself (overwritten by
        the next read of ``rio``; copy to keep).
        """
        if self._lean is None:
            self.write(wio, wio.arr if values is None else values)
            self.do_step(t, h)
            return self.read(rio)
        if wio.n and values is not None:
            wio.arr[:] = values
        self.exchange_bound((wio.vr, wio.n_c, wio.buf, wio.n, rio.vr, rio.n_c, rio.buf, rio.n), t, h)
        return rio.arr

    def bind(self, in_refs, in_addresses, out_refs, out_addresses):
        """Zero-copy exchanges on fixed memory, for :meth:`exchange_bound`; None without fmpy's loaded library.

        One exchange per pair of addresses: ``in_addresses[i]`` and ``out_addresses[i]`` hold
        ``len(in_refs)`` and ``len(out_refs)`` doubles (numpy buffers the caller keeps alive);
        fmi2SetReal reads the inputs from the first, fmi2GetReal writes the outputs into the
        second, so the master's coupling vectors need no copy. The value reference arrays are shared.
        """
        if self._lean is None:
            return None
        ni, no = len(in_refs), len(out_refs)
        vi, vo = (c_uint * ni)(*[int(r) for r in in_refs]), (c_uint * no)(*[int(r) for r in out_refs])
        ni_c, no_c = c_size_t(ni), c_size_t(no)
        return [(vi, ni_c, c_void_p(a), ni, vo, no_c, c_void_p(b), no) for a, b in zip(in_addresses, out_addresses)]

    def exchange_bound(self, b, t: float, h: float) -> None:
        """fmi2SetReal -> fmi2DoStep -> fmi2GetReal on the memory bound by :meth:`bind` (the hot path)."""
        comp = self._comp_p
        t0 = perf_counter()
        if b[3]:
            st = self._lset(comp, b[0], b[1], b[2])
            if st > 1:
                self._check("fmi2SetReal", st)
        if h != self._h:
            self._h, self._hc = h, c_double(h)
        st = self._lstep(comp, c_double(t), self._hc, _TRUE)
        if st > 1:
            self._check("fmi2DoStep", st)
        if b[7]:
            st = self._lget(comp, b[4], b[5], b[6])
            if st > 1:
                self._check("fmi2GetReal", st)
        self.call_time += perf_counter() - t0
        self.calls += 3
        self.time = t + h

    def snapshot(self):
        """The unit's rollback state, refreshed to the current state (owned by the unit: do not free it)."""
        if self._snapshot is not None and self.reuses_states and self._lean is not None:
            t0 = perf_counter()
            st = self._lean["fmi2GetFMUstate"](self._comp_p, self._snapshot_ref)
            self.call_time += perf_counter() - t0
            self.calls += 1
            if st > 1:
                self._check("fmi2GetFMUstate", st)
            return self._snapshot
        if self._snapshot is not None:
            self.free_state(self._snapshot)
            self._snapshot = None
        if self._fast_get_state is not None:
            state = c_void_p()
            self._fast("fmi2GetFMUstate", self._fast_get_state, self._comp, byref(state))
        else:
            state = self.get_state()
        self._snapshot = state
        self._snapshot_ref = byref(state)
        return state

    def read(self, io: "RealIO") -> np.ndarray:
        """fmi2GetReal into io's buffer; returns a copy as a float array."""
        if io.n:
            if self._fast_get is not None:
                self._fast("fmi2GetReal", self._fast_get, self.fmu.component, io.vr, io.n, io.buf)
            else:
                io.arr[:] = self.get_real(io.refs)
        return io.arr.copy()

    def write(self, io: "RealIO", values) -> None:
        """fmi2SetReal of ``values`` (same order as io's references)."""
        if io.n == 0:
            return
        io.arr[:] = values
        if self._fast_set is not None:
            self._fast("fmi2SetReal", self._fast_set, self.fmu.component, io.vr, io.n, io.buf)
        else:
            self.set_real(io.refs, list(io.arr))

    def ref(self, name: str) -> int:
        try:
            return self.vr[name]
        except KeyError:
            raise KeyError(f"unit '{self.name}' has no variable '{name}'") from None

    def names(self, causality: str):
        """Variable names with the given causality, in model-description order."""
        return [n for n, c in self.causality.items() if c == causality]

    # ---------------------------------------------------------------- calls
    def initialize(self, start_time: float = 0.0, parameters: dict | None = None):
        """setupExperiment, set parameters, enter and exit initialisation mode."""
        self.time = float(start_time)
        self._call("fmi2SetupExperiment", self.fmu.setupExperiment, None, start_time)
        for name, value in (parameters or {}).items():
            v = self.variables.get(name)
            if v is None:
                raise KeyError(f"unit '{self.name}' has no variable '{name}'")
            if v.type == "Integer":
                self._call("fmi2SetInteger", self.fmu.setInteger, [v.valueReference], [int(value)])
            elif v.type == "String":
                self._call("fmi2SetString", self.fmu.setString, [v.valueReference], [str(value)])
            else:
                self._call("fmi2SetReal", self.fmu.setReal, [v.valueReference], [float(value)])
        self._call("fmi2EnterInitializationMode", self.fmu.enterInitializationMode)
        self._call("fmi2ExitInitializationMode", self.fmu.exitInitializationMode)

    def set_real(self, refs, values):
        self._call("fmi2SetReal", self.fmu.setReal, refs, values)

    def get_real(self, refs):
        return self._call("fmi2GetReal", self.fmu.getReal, refs)

    def get_string(self, name: str) -> str:
        value = self._call("fmi2GetString", self.fmu.getString, [self.ref(name)])[0]
        return value.decode("utf-8") if isinstance(value, bytes) else value

    def do_step(self, t: float, h: float):
        if self._fast_step is not None:
            self._fast("fmi2DoStep", self._fast_step, self.fmu.component, t, h, 1)
        else:
            self._call("fmi2DoStep", self.fmu.doStep, t, h)
        self.time = t + h

    def get_state(self):
        return self._call("fmi2GetFMUstate", self.fmu.getFMUstate)

    def set_state(self, state, time: float):
        if self._lean is not None and isinstance(state, c_void_p):
            t0 = perf_counter()
            st = self._lean["fmi2SetFMUstate"](self._comp_p, state)
            self.call_time += perf_counter() - t0
            self.calls += 1
            if st > 1:
                self._check("fmi2SetFMUstate", st)
        elif self._fast_set_state is not None:
            self._fast("fmi2SetFMUstate", self._fast_set_state, self._comp, state)
        else:
            self._call("fmi2SetFMUstate", self.fmu.setFMUstate, state)
        self.time = time

    def free_state(self, state):
        self._call("fmi2FreeFMUstate", self.fmu.freeFMUstate, state)

    def serialize_state(self, state) -> bytes:
        return self._call("fmi2SerializeFMUstate", self.fmu.serializeFMUstate, state)

    def deserialize_state(self, data: bytes):
        return self._call("fmi2DeSerializeFMUstate", self.fmu.deSerializeFMUstate, data)

    def close(self):
        """Terminate and free the instance (safe to call twice)."""
        if getattr(self, "_alive", False):
            self._alive = False
            if self._snapshot is not None:
                try:
                    self.fmu.freeFMUstate(self._snapshot)
                except Exception:  # noqa: BLE001
                    pass
                self._snapshot = None
            try:
                self.fmu.terminate()
            except Exception:  # noqa: BLE001 - a failed unit may refuse to terminate
                pass
            try:
                # fmi2FreeInstance only: unloading pythonfmu's shared library while the embedded
                # interpreter still holds objects made by it corrupted the heap at process exit
                # (seen here about one run in six), so the library stays loaded until exit.
                self.fmu.fmi2FreeInstance(self.fmu.component)
            except Exception:  # noqa: BLE001
                pass
            if _LOG_SINKS.get(self.name) is self.messages:  # no message can arrive after fmi2FreeInstance
                del _LOG_SINKS[self.name]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class RealIO:
    """Value references and a reusable ctypes buffer for one fmi2GetReal/fmi2SetReal list."""

    def __init__(self, refs):
        self.refs = [int(r) for r in refs]
        self.n = len(self.refs)
        self.n_c = c_size_t(self.n)
        self.vr = (c_uint * self.n)(*self.refs)
        self.buf = (c_double * self.n)()
        self.arr = np.ctypeslib.as_array(self.buf) if self.n else np.zeros(0)
