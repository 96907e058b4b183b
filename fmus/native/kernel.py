"""Loader of the master's block-stepping kernel (``kernel.c``): compiled at first use, cached by source hash.

The kernel is compiled with the system C compiler (``$CC``, default ``cc``: the
toolchain the native FMUs need) into a user cache folder
(``$TIMOSHENKO_PH_CACHE`` or ``$XDG_CACHE_HOME/timoshenko-ph``, default
``~/.cache/timoshenko-ph``) under a name made of the SHA-256 of the source, the
FMI headers, the compiler and the flags: a changed file compiles again, an
unchanged one is loaded from the cache. Concurrent first uses (sweep workers)
each compile into their own temporary file and move it into place atomically,
so no process ever loads a half-written library.

:func:`load_kernel` returns the loaded library (ctypes) or None with a reason
(:func:`unavailable_reason`) when there is no compiler or the compilation fails;
the master then takes its Python path. ``TIMOSHENKO_PH_KERNEL=0`` switches the
kernel off; ``TIMOSHENKO_PH_KERNEL_CFLAGS`` adds compiler flags (the sanitizer test).
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
from ctypes import POINTER, c_double, c_int, c_long, c_size_t, c_ubyte, c_uint, c_void_p
from pathlib import Path
import fmpy

__all__ = ["KernelPlan", "KernelUnit", "load_kernel", "unavailable_reason", "KERNEL_SOURCE", "kernel_flags",
           "csv_rows_from_json", "JACOBI", "GAUSS_SEIDEL", "IMPLICIT", "DONE", "FMU_ERROR", "HANDBACK", "CALLS"]

KERNEL_SOURCE = Path(__file__).resolve().parent / "kernel.c"
JACOBI, GAUSS_SEIDEL, IMPLICIT = 0, 1, 2
DONE, FMU_ERROR, HANDBACK, BAD_PLAN = 0, 1, 2, 3
#: the FMI call of each KP_CALL_* code
CALLS = ("fmi2SetReal", "fmi2DoStep", "fmi2GetReal", "fmi2GetFMUstate", "fmi2SetFMUstate", "fmi2SetReal")
MAX_CONSTRAINED = 2


def kernel_flags() -> list:
    """C99, optimised, no fused multiply-add (the Python path's roundings, bit for bit), shared library."""
    return ["-std=c99", "-O2", "-ffp-contract=off", "-fno-fast-math", "-fPIC", "-shared", "-fvisibility=hidden",
            "-Wall", "-Wextra", "-pedantic"]


class KernelUnit(ctypes.Structure):
    _fields_ = [("comp", c_void_p), ("set_real", c_void_p), ("get_real", c_void_p), ("do_step", c_void_p),
                ("get_state", c_void_p), ("set_state", c_void_p), ("state", c_void_p),
                ("vr_u", POINTER(c_uint)), ("n_u", c_size_t), ("u0", c_size_t),
                ("vr_y", POINTER(c_uint)), ("n_y", c_size_t), ("y0", c_size_t),
                ("vr_s", POINTER(c_uint)), ("n_s", c_size_t), ("s0", c_size_t),
                ("n_c", c_size_t), ("target", c_double * MAX_CONSTRAINED),
                ("sinv", c_double * (MAX_CONSTRAINED * MAX_CONSTRAINED)), ("has_sinv", c_int),
                ("calls", c_long)]


class KernelPlan(ctypes.Structure):
    _fields_ = [("algorithm", c_int), ("n_units", c_size_t), ("units", POINTER(KernelUnit)),
                ("save_order", POINTER(c_size_t)), ("nu", c_size_t), ("ny", c_size_t), ("rows", c_size_t),
                ("X", POINTER(c_double)), ("w_src", POINTER(c_long)), ("w_fac", POINTER(c_double)),
                ("bond", POINTER(c_ubyte)), ("ru", POINTER(c_double)), ("c0", POINTER(c_double)),
                ("c1", POINTER(c_double)), ("o0", POINTER(c_long)), ("o1", POINTER(c_long)),
                ("coupled", POINTER(c_long)), ("n_coupled", c_size_t), ("jinv", POINTER(c_double)),
                ("tol", c_double), ("max_iter", c_int), ("work", POINTER(c_double)),
                ("corrections", c_long), ("rollbacks", c_long), ("code", c_int), ("fail_status", c_int),
                ("fail_call", c_int), ("fail_unit", c_long), ("fail_step", c_long)]


_STATE = {"lib": None, "reason": None, "tried": False}


def _cache_dir() -> Path:
    base = os.environ.get("TIMOSHENKO_PH_CACHE")
    if not base:
        base = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"),
                            "timoshenko-ph")
    return Path(base) / "kernel"


def _headers() -> Path:

    return Path(fmpy.__file__).resolve().parent / "c-code"


def _key(cc: str, flags: list, headers: Path) -> str:
    h = hashlib.sha256(KERNEL_SOURCE.read_bytes())
    for name in ("fmi2FunctionTypes.h", "fmi2TypesPlatform.h"):
        h.update((headers / name).read_bytes())
    h.update(" ".join([shutil.which(cc) or cc, *flags]).encode())
    return h.hexdigest()[:20]


def compile_kernel(out: str, cc: str | None = None, extra_flags=()) -> None:
    """Compile kernel.c into the shared library ``out`` (raises RuntimeError with the compiler's message)."""
    cc = cc or os.environ.get("CC", "cc")
    cmd = [cc, *kernel_flags(), *extra_flags, "-I", str(_headers()), "-o", out, str(KERNEL_SOURCE), "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{cc} could not compile {KERNEL_SOURCE.name}: {r.stderr.strip()[-500:]}")


def _load():
    if os.environ.get("TIMOSHENKO_PH_KERNEL", "1") == "0":
        return None, "switched off (TIMOSHENKO_PH_KERNEL=0)"
    cc = os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        return None, f"no C compiler ({cc})"
    headers = _headers()
    # extra flags (the sanitizer test builds the kernel with AddressSanitizer/UBSan): another cache entry
    extra = os.environ.get("TIMOSHENKO_PH_KERNEL_CFLAGS", "").split()
    flags = kernel_flags() + extra
    d = _cache_dir()
    path = d / f"kernel-{_key(cc, flags, headers)}.so"
    if not path.exists():
        try:
            d.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=".kernel-", suffix=".so", dir=d)
            os.close(fd)
            try:
                compile_kernel(tmp, cc, extra)
                os.replace(tmp, path)      # atomic: a concurrent first use loads one complete file or the other
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)
        except (OSError, RuntimeError) as exc:
            return None, f"compiling the kernel failed: {exc}"
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as exc:
        return None, f"loading {path} failed: {exc}"
    lib.kp_run.restype = c_long
    lib.kp_run.argtypes = [POINTER(KernelPlan), c_size_t, c_size_t, POINTER(c_double), c_double,
                           POINTER(c_double), c_size_t]
    lib.kp_json_rows_to_csv.restype = c_size_t
    lib.kp_json_rows_to_csv.argtypes = [ctypes.c_char_p, c_size_t, c_void_p]
    lib.kp_plan_size.restype = c_size_t
    lib.kp_unit_size.restype = c_size_t
    if lib.kp_plan_size() != ctypes.sizeof(KernelPlan) or lib.kp_unit_size() != ctypes.sizeof(KernelUnit):
        return None, "the kernel's structure layout does not match the loader's"
    return lib, None


def load_kernel():
    """The compiled kernel (ctypes library), or None when it cannot be had (see :func:`unavailable_reason`)."""
    if not _STATE["tried"]:
        _STATE["lib"], _STATE["reason"] = _load()
        _STATE["tried"] = True
    return _STATE["lib"]


def unavailable_reason() -> str | None:
    """Why :func:`load_kernel` returns None (None when the kernel is available)."""
    load_kernel()
    return _STATE["reason"]


#: the output buffer of csv_rows_from_json, one per thread (ctypes releases the GIL during the call)
_CSV = threading.local()


def csv_rows_from_json(s: bytes):
    """orjson's ``[[a,b],[c,d]]`` of a float array as CSV lines in repr's layout (see kernel.c), or None
    without the compiled kernel."""
    lib = load_kernel()
    if lib is None:
        return None
    need = 2 * len(s) + 16
    buf = getattr(_CSV, "buf", None)
    if buf is None or len(buf) < need:
        buf = _CSV.buf = ctypes.create_string_buffer(max(need, 1 << 16))
    n = lib.kp_json_rows_to_csv(s, len(s), ctypes.addressof(buf))
    if n == ctypes.c_size_t(-1).value:
        return None
    return ctypes.string_at(buf, n)


def _reset() -> None:
    """Forget the loaded kernel (tests: switch it off and on)."""
    _STATE.update(lib=None, reason=None, tried=False)
