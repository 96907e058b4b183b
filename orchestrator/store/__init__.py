"""How a run is stored: safe files, CSV tables, standard JSON, the run folder and its lock, exit signals.

The bottom layer: imports nothing from the orchestrator (only :mod:`fmus.packaging.files`).
"""
