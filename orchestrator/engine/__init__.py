"""The execution: FMU units through fmpy, coupling and algorithms, channels, step control, observers, the master.

Takes a validated spec and unit paths, returns a run result; imports store, spec and fmus.
"""
