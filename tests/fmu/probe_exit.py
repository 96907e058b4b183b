"""Fresh plain-fmpy processes that simulate one FMU and exit normally (test_importers.py).

    python probe_exit.py RUNS FOLDER...

For each extracted FMU folder, RUNS child processes are forked from this one (which has imported
fmpy, numpy and scipy once, so that a run costs its simulation only): each child calls fmpy's
``simulate_fmu`` (load the binary, instantiate, step, terminate, free) and then leaves the script
the ordinary way -- interpreter finalisation, C exit handlers, the shared libraries' finalisers,
the path where pythonfmu's own runtime aborted. The FMU is loaded in the child only. Prints one
``RESULT`` line: folder -> list of exit statuses (negative: killed by that signal).
"""
import json
import os
import sys

import scipy.linalg  # noqa: F401 - imported once here, as a host that already uses scipy would
import scipy.sparse  # noqa: F401
from fmpy import simulate_fmu


def main():
    runs, folders = int(sys.argv[1]), sys.argv[2:]
    statuses = {f: [] for f in folders}
    for folder in folders:
        for _ in range(runs):
            sys.stdout.flush()
            pid = os.fork()
            if pid == 0:
                return folder          # the child: simulate below, then exit through the interpreter
            _, status = os.waitpid(pid, 0)
            statuses[folder].append(os.waitstatus_to_exitcode(status))
    print("RESULT " + json.dumps(statuses))
    return None


if __name__ == "__main__":
    child = main()
    if child is not None:
        result = simulate_fmu(child, stop_time=0.03, step_size=0.01)
        if len(result) != 4:
            sys.exit(3)
        sys.stdout.flush()
