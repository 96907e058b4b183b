"""Files the suite writes, never through a symbolic link (the units' packaging and the orchestrator alike).
"""
from __future__ import annotations

import errno
import hashlib
import os
from pathlib import Path

#: Default limit on the number of macro steps of one run (``--max-steps``).


class OutputError(ValueError):
    """An output or input path cannot be used (the message names the option and the path)."""


# ----------------------------------------------------------- writing files
def write_all(fd: int, data: bytes) -> None:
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
        write_all(fd, data)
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


#: beside NAME.fmu: its checksum (sha256sum format) and the digest of its build inputs
CHECKSUM_SUFFIX = ".sha256"
BUILD_HASH_SUFFIX = ".build-hash"


def file_sha256(path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _read_checksum(path: Path):
    """The hex digest of a ``sha256sum`` line (``HEX  NAME``), or None."""
    try:
        parts = path.read_text().split()
    except OSError:
        return None
    return parts[0] if len(parts) == 2 and len(parts[0]) == 64 else None


def reuse_problem(fmu_path, digest: str):
    """Why the FMU at ``fmu_path`` is not the build of ``digest`` (:func:`build_inputs_digest`); None if it is.

    It is when ``NAME.fmu.build-hash`` holds ``digest`` and the file matches ``NAME.fmu.sha256``.
    """
    fmu_path = Path(fmu_path)
    hash_path = Path(str(fmu_path) + BUILD_HASH_SUFFIX)
    sha_path = Path(str(fmu_path) + CHECKSUM_SUFFIX)
    if not fmu_path.exists():
        return "not built yet"
    if not hash_path.exists():
        return f"no {hash_path.name} (built by an older version or by hand)"
    if hash_path.read_text().strip() != digest:
        return "build inputs changed (code, licence, pythonfmu version, plant parameters or design settings)"
    expected = _read_checksum(sha_path)
    if expected is None:
        return f"{sha_path.name} missing or not in sha256sum format"
    if file_sha256(fmu_path) != expected:
        return f"{fmu_path.name} does not match {sha_path.name} (modified after it was built)"
    return None
