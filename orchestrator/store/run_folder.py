"""The life of a run's output folder (results that never lie), and how the pieces of this layer and the
time grid (:mod:`orchestrator.spec.grid`) serve it:

* :class:`RunOutput` -- a run owns its output folder for its lifetime: a lock
  (``.lock``, ``flock``; released by the kernel even on SIGKILL) that a second
  run refuses with :class:`OutputBusy` naming the holder; the results of a
  previous run moved aside into ``previous/``; ``energy.json`` written at the
  start with ``"complete": false`` and ``"status": "running"``, updated as the
  run goes and finalised by write-then-rename. ``energy.json`` versions written
  while running are padded to :data:`STATUS_RESERVE` bytes, so that on a full
  disk the final status can still be written in place into blocks the file
  already owns.
* :class:`~orchestrator.store.csv.CsvWriter` -- rows written whole: each block of rows goes out in one
  ``write``; on any OSError (a full disk) the file is cut back to the last
  complete row, so ``results.csv`` always ends with a complete row. Numbers are
  written shortest-repr (``repr(float)``, which round-trips) and never ``-0``.
* :func:`~orchestrator.store.signals.deferred_signals` -- SIGINT, SIGTERM and SIGHUP only set a flag that
  the master reads between macro steps (pythonfmu units run Python code in this
  interpreter, so a KeyboardInterrupt raised by the default handler would land
  inside a unit's doStep). Every command ends the same way on any of the three:
  status written, lock freed, exit code 128 + N (130, 143, 129).
* Symbolic links: nothing this module writes, locks, renames or deletes is
  reached through a symbolic link (files are opened with ``O_NOFOLLOW``, folder
  entries are examined with ``lstat``), so a link planted in a shared results
  folder cannot make a run overwrite a file elsewhere; such a link is refused
  with a message naming it.
* JSON: every JSON file and ``--json`` output is standard JSON; a non-finite
  number is written as ``null`` and listed in the object's ``"nonfinite"``
  member (key path -> ``"inf"``, ``"-inf"`` or ``"nan"``), see :func:`json_safe`.
* :class:`~orchestrator.spec.grid.TimeGrid` -- the communication points: regular steps of h, and a
  shorter final step when the stop time is not a multiple of h, so every run
  ends exactly at its stop time; absurd step counts are refused before the run.
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import socket
import stat
import sys

from fmus.packaging import files as disk  # disk.write_all: the one low-level writer (one place to patch)
from fmus.packaging.files import OutputError, open_nofollow
from orchestrator.store.files import (OutputBusy, OutputWriteError, _now, _reason, _write_json_in_place,
                                      check_output_dir, write_json_atomic)

#: Default limit on the number of macro steps of one run (``--max-steps``).

#: Files a run writes into its folder (moved aside into ``previous/`` when a new run starts there).
RUN_FILES = ("results.csv", "energy.json", "energy_history.csv", "theta_b.png", "energy.png", "fig4.png",
             "summary.json", "step_history.csv", "step_size.png", "results_resampled.csv")
#: Marker file of a ``previous/`` folder made by a run (only such a folder is ever replaced).
PREVIOUS_MARKER = ".previous-run"
#: Size energy.json is padded to while the run goes (room for the final status on a full disk).
STATUS_RESERVE = 4096


# ------------------------------------------------------------ the folder
def _is_run_status(path: str) -> bool:
    """True when ``path`` is a regular file holding a run's status (a JSON object with ``complete``)."""
    try:
        if not stat.S_ISREG(os.lstat(path).st_mode):
            return False
        fd = open_nofollow(path, os.O_RDONLY)
        with os.fdopen(fd, "rb") as f:
            data = json.loads(f.read(1 << 24))
    except (OSError, ValueError, OutputError):
        return False
    return isinstance(data, dict) and "complete" in data


def _is_previous(path: str) -> bool:
    """True when the folder ``path`` is a ``previous/`` a run made: its marker, or only run files (older runs)."""
    names = os.listdir(path)
    if PREVIOUS_MARKER in names:
        return True
    return all(n in RUN_FILES and stat.S_ISREG(os.lstat(os.path.join(path, n)).st_mode) for n in names)


class FolderLock:
    """Exclusive ownership of a folder by one process: ``.lock`` held with ``flock`` (freed by the kernel even on
    SIGKILL), the holder (pid, host, start, command) written in it; never reached through a symbolic link.

    Used by every run (:class:`RunOutput`) and every sweep for their ``--out``.
    """

    def __init__(self, folder: str, option: str = "--out", user: str = "run"):
        self.folder, self.option, self.user = folder, option, user
        self.path = os.path.join(folder, ".lock")
        self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> None:
        """Take the lock; raises :class:`OutputBusy` naming the holder, :class:`OutputError` for a planted link."""

        if self._fd is not None:
            return
        path = self.path
        for _ in range(10):
            fd = open_nofollow(path, os.O_RDWR | os.O_CREAT)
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
                raise OutputBusy(f"{self.option} {self.folder}: the folder is in use by another run or sweep ("
                                 f"{holder or 'holder unknown'}); wait for it to end or choose another {self.option}"
                                 ) from None
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                os.close(fd)
                raise OutputError(f"{self.option} {self.folder}: .lock there is not a regular file; remove it")
            try:
                same = os.lstat(path).st_ino == os.fstat(fd).st_ino
            except OSError:
                same = False
            if same:   # not unlinked by a run that released it meanwhile
                os.ftruncate(fd, 0)
                cmd = " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv))
                disk.write_all(fd, f"pid {os.getpid()} on {socket.gethostname()}, started {_now()}: {cmd}\n".encode())
                self._fd = fd
                return
            os.close(fd)
        raise OutputBusy(f"{self.option} {self.folder}: could not lock the folder")

    def release(self) -> None:
        """Give up the folder (removes the lock file; safe to call twice)."""
        if self._fd is not None:
            try:
                if os.lstat(self.path).st_ino == os.fstat(self._fd).st_ino:
                    os.unlink(self.path)
            except OSError:
                pass
            os.close(self._fd)
            self._fd = None

    def __enter__(self):
        self.acquire()
        return self

    def __exit__(self, *exc):
        self.release()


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
        self._lock = FolderLock(out, option)
        self.header = {}
        self.moved = []

    def check(self) -> None:
        check_output_dir(self.out, self.option)

    # -- lock --------------------------------------------------------------
    def _acquire(self) -> None:
        self._lock.acquire()

    def release(self) -> None:
        """Give up the folder (removes the lock file; safe to call twice)."""
        self._lock.release()

    @property
    def is_open(self) -> bool:
        return self._lock.held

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
        """Move the files of an earlier run into ``previous/`` (replacing an older ``previous/`` of a run).

        Only files a run of this suite wrote move: the names of :data:`RUN_FILES`,
        regular files (never a link), in a folder whose ``energy.json`` is a run's
        status. Anything else in the way is refused with :class:`OutputError`
        naming it; nothing is moved or deleted then.
        """
        out = self.out
        present = [f for f in RUN_FILES if os.path.lexists(os.path.join(out, f))]
        for f in present:
            st = os.lstat(os.path.join(out, f))
            if not stat.S_ISREG(st.st_mode):
                kind = "a symbolic link" if stat.S_ISLNK(st.st_mode) else "not a regular file"
                raise OutputError(f"{self.option} {out}: {f} there is {kind}, not a file a run wrote; remove it or "
                                  f"choose another {self.option}")
        tmps = [f for f in os.listdir(out) if f.endswith(".tmp") and f[:-4] in RUN_FILES + (".lock",)]
        for f in tmps:
            os.unlink(os.path.join(out, f))      # unlink never follows a link
        if not present:
            return
        if not _is_run_status(os.path.join(out, "energy.json")):
            raise OutputError(f"{self.option} {out}: holds {', '.join(present)} but no energy.json of a run: these "
                              f"files were not written by a run of this suite and are left alone; move them or choose "
                              f"another {self.option}")
        prev = os.path.join(out, "previous")
        if os.path.lexists(prev):
            st = os.lstat(prev)
            if not stat.S_ISDIR(st.st_mode) or not _is_previous(prev):
                what = ("a symbolic link" if stat.S_ISLNK(st.st_mode) else "a file" if not stat.S_ISDIR(st.st_mode)
                        else "a folder that does not hold an earlier run's files")
                raise OutputError(f"{self.option} {out}: previous there is {what}; a run moves the earlier results "
                                  f"into previous/ and will not replace it: rename it or choose another {self.option}")
            shutil.rmtree(prev)
        os.mkdir(prev)
        os.close(open_nofollow(os.path.join(prev, PREVIOUS_MARKER), os.O_WRONLY | os.O_CREAT | os.O_EXCL))
        for f in present:
            os.replace(os.path.join(out, f), os.path.join(prev, f))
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
