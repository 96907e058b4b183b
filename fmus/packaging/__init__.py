"""The units' packaging: building FMUs, their model-description metadata, the files they are written as.

Part of :mod:`fmus`: imports nothing from the orchestrator.
"""
