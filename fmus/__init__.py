"""Port-Hamiltonian core and FMI co-simulation units for a clamped Timoshenko beam.

Subpackages and modules
-----------------------
ph          linear pH building block (structure, energy, midpoint and exact steppers)
parameters  physical parameters, validation, fingerprint
beam        Timoshenko beam model (``beam.model``) and its FMU slaves (``beam.slave``)
object      mass-spring-damper object model and FMU slave
controller  passive reduced LQG design (``controller.design``) and FMU slave
plant       assembly, clamp constraint, multiplier elimination, level-set restriction
reference   monolithic reference simulation

The model modules import numpy and scipy only; FMI lives in the ``slave`` modules.
"""
import os as _os

# Single-threaded BLAS, set before numpy is first imported (setdefault: a user's choice wins).
# The matrices here are small (threads bring nothing; measured), and with OpenBLAS worker
# threads alive a process that had loaded pythonfmu FMUs aborted at exit with a corrupted
# heap in about one run in twelve (seen here; 0 in 80 runs single-threaded).
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"
