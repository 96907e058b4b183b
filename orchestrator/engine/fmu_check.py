"""FMU files checked before anything runs, and extracted within a size limit.

:func:`check_fmus` is called by the master after the scenario was validated
against the model descriptions and *before* the output folder is taken, so a
broken FMU file never leaves a half-started run behind. Each FMU must be

* a readable zip archive whose members pass their CRC check (a truncated or
  corrupted download is refused here, not as a crash inside the importer);
* free of members that would extract outside the extraction folder (absolute
  paths, ``..``) and of symbolic links;
* no larger than :data:`MAX_EXTRACTED_BYTES` once extracted (the sum of the
  members' sizes: a zip bomb is refused before a byte is written; environment
  variable ``TIMOSHENKO_COSIM_MAX_FMU_MB`` raises the limit);
* carrying a binary for this platform (``binaries/<platform>/<modelIdentifier>
  <extension>``), and that binary an executable of this machine's kind (ELF
  class and machine on Linux, Mach-O on macOS, PE on Windows): a binary for
  another platform, or random bytes named ``.so``, are refused naming the FMU.

Every refusal is an :class:`FmuFileError` (exit 2) whose message names the unit
and the FMU file. :func:`safe_extract` extracts an FMU member by member, counting
the bytes actually written (sizes in a zip header can lie), and removes the
partial extraction on any failure.
"""
from __future__ import annotations

import os
import platform as _platform
import shutil
import stat
import sys
import tempfile
import zipfile
import zlib

from fmpy import platform, read_model_description, sharedLibraryExtension

from fmus.packaging.files import OutputError

__all__ = ["FmuFileError", "MAX_EXTRACTED_BYTES", "check_fmu", "check_fmus", "safe_extract"]


def _limit() -> int:
    try:
        mb = float(os.environ.get("TIMOSHENKO_COSIM_MAX_FMU_MB", "1024"))
    except ValueError:
        mb = 1024.0
    return int(mb * 2 ** 20)


#: The largest total size an FMU may extract to (1 GiB; TIMOSHENKO_COSIM_MAX_FMU_MB overrides it).
MAX_EXTRACTED_BYTES = _limit()


class FmuFileError(OutputError):
    """An FMU file cannot be used (corrupt, too large, no binary for this platform); names the file."""


def _host_platform():

    return platform, sharedLibraryExtension


#: ELF e_machine of the machines Python reports (platform.machine())
_ELF_MACHINES = {"x86_64": 62, "amd64": 62, "aarch64": 183, "arm64": 183, "i386": 3, "i686": 3, "x86": 3,
                 "armv7l": 40, "ppc64le": 21, "s390x": 22, "riscv64": 243}


def _binary_problem(head: bytes) -> str | None:
    """Why the first bytes of a shared library are not one this machine can load (None: they are)."""
    if sys.platform.startswith("linux"):
        if head[:4] != b"\x7fELF":
            return "is not a shared library (no ELF header)"
        want_class = 2 if sys.maxsize > 2 ** 32 else 1
        if head[4] != want_class:
            return f"is a {32 if head[4] == 1 else 64}-bit library, this Python is {64 if want_class == 2 else 32}-bit"
        order = "little" if head[5] == 1 else "big"
        machine = int.from_bytes(head[18:20], order)
        want = _ELF_MACHINES.get(_platform.machine().lower())
        if want is not None and machine != want:
            return f"is built for another processor (ELF machine {machine}; this one is {_platform.machine()})"
        return None
    if sys.platform == "darwin":
        if head[:4] not in (b"\xcf\xfa\xed\xfe", b"\xca\xfe\xba\xbe", b"\xce\xfa\xed\xfe", b"\xbe\xba\xfe\xca"):
            return "is not a Mach-O library"
        return None
    if sys.platform == "win32" and head[:2] != b"MZ":
        return "is not a Windows DLL"
    return None


_CHECKED: dict = {}


def check_fmu(path: str, where: str | None = None) -> None:
    """Check one FMU file (see the module docstring); raises :class:`FmuFileError` naming ``where`` and ``path``."""
    label = f"{where}: {path}" if where else path
    try:
        st = os.stat(path)
    except OSError as exc:
        raise FmuFileError(f"{label}: {exc.strerror}") from None
    key = (os.path.abspath(path), st.st_size, st.st_mtime_ns)
    if key in _CHECKED:
        return
    if not stat.S_ISREG(st.st_mode):
        raise FmuFileError(f"{label}: is not a file")
    try:
        with zipfile.ZipFile(path) as z:
            infos = z.infolist()
            total = 0
            for info in infos:
                name = info.filename
                if name.startswith(("/", "\\")) or ".." in name.replace("\\", "/").split("/") or ":" in name:
                    raise FmuFileError(f"{label}: the archive member {name!r} would extract outside its folder")
                if stat.S_ISLNK(info.external_attr >> 16):
                    raise FmuFileError(f"{label}: the archive member {name!r} is a symbolic link")
                total += info.file_size
            limit = _limit()
            if total > limit:
                raise FmuFileError(f"{label}: extracts to {total / 2 ** 20:.1f} MiB, more than the limit of "
                                   f"{limit / 2 ** 20:.0f} MiB (TIMOSHENKO_COSIM_MAX_FMU_MB raises it)")
            names = {i.filename for i in infos}
            if "modelDescription.xml" not in names:
                raise FmuFileError(f"{label}: not an FMU (no modelDescription.xml in the archive)")
            bad = z.testzip()
            if bad is not None:
                raise FmuFileError(f"{label}: the archive is corrupt (CRC error in {bad})")

            try:
                md = read_model_description(path)
            except Exception as exc:  # noqa: BLE001 - fmpy raises several kinds for a broken description
                raise FmuFileError(f"{label}: the model description cannot be read ({exc})") from None
            if md.coSimulation is None:
                raise FmuFileError(f"{label}: is not a co-simulation FMU")
            plat, ext = _host_platform()
            ident = md.coSimulation.modelIdentifier
            binary = f"binaries/{plat}/{ident}{ext}"
            if binary not in names:
                have = sorted({n.split("/")[1] for n in names if n.startswith("binaries/") and n.count("/") >= 2
                               and not n.endswith("/")})
                raise FmuFileError(f"{label}: has no binary for this platform ({binary}); "
                                   + (f"it has binaries for {', '.join(have)}" if have else "it has no binaries"))
            with z.open(binary) as f:
                head = f.read(64)
            why = _binary_problem(head)
            if why:
                raise FmuFileError(f"{label}: its binary {binary} {why}")
    except zipfile.BadZipFile as exc:
        raise FmuFileError(f"{label}: not a readable FMU (corrupt zip archive: {exc})") from None
    except (zipfile.LargeZipFile, NotImplementedError, EOFError, zlib.error) as exc:
        raise FmuFileError(f"{label}: not a readable FMU ({type(exc).__name__}: {exc})") from None
    except OSError as exc:
        raise FmuFileError(f"{label}: cannot be read ({exc.strerror or exc})") from None
    _CHECKED[key] = True


def check_fmus(paths: dict) -> None:
    """:func:`check_fmu` for every unit (``name -> path``); the first problem is raised (named ``units.NAME.fmu``)."""
    for name, path in paths.items():
        check_fmu(path, f"units.{name}.fmu")


def safe_extract(path: str, unzipdir: str | None = None) -> str:
    """Extract FMU ``path`` into ``unzipdir`` (a new temporary folder by default) within the size limit.

    Bytes are counted as written, so a member whose header understates its size
    is caught too; on any failure the partial extraction is removed and
    :class:`FmuFileError` names the FMU.
    """
    d = unzipdir or tempfile.mkdtemp(prefix="fmu_")
    limit, written = _limit(), 0
    try:
        with zipfile.ZipFile(path) as z:
            for info in z.infolist():
                name = info.filename.replace("\\", "/")
                parts = [p for p in name.split("/") if p]
                if name.startswith("/") or ".." in parts or stat.S_ISLNK(info.external_attr >> 16):
                    raise FmuFileError(f"{path}: the archive member {info.filename!r} would extract outside its "
                                       "folder")
                target = os.path.join(d, *parts) if parts else d
                if name.endswith("/"):
                    os.makedirs(target, exist_ok=True)
                    continue
                os.makedirs(os.path.dirname(target), exist_ok=True)
                with z.open(info) as src, open(target, "wb") as dst:
                    while True:
                        chunk = src.read(1 << 20)
                        if not chunk:
                            break
                        written += len(chunk)
                        if written > limit:
                            raise FmuFileError(f"{path}: extracts to more than the limit of {limit / 2 ** 20:.0f} "
                                               "MiB (TIMOSHENKO_COSIM_MAX_FMU_MB raises it); the partial extraction "
                                               "was removed")
                        dst.write(chunk)
                mode = (info.external_attr >> 16) & 0o777
                if mode:
                    os.chmod(target, mode | 0o600)
    except FmuFileError:
        shutil.rmtree(d, ignore_errors=True)
        raise
    except (zipfile.BadZipFile, EOFError, NotImplementedError, zlib.error) as exc:
        shutil.rmtree(d, ignore_errors=True)
        raise FmuFileError(f"{path}: not a readable FMU ({exc}); the partial extraction was removed") from None
    except OSError as exc:
        shutil.rmtree(d, ignore_errors=True)
        raise FmuFileError(f"{path}: cannot be extracted into {d}: {exc.strerror or exc}; the partial extraction "
                           "was removed") from None
    return d
