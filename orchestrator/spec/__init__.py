"""What a user writes: scenario and sweep schemas, run settings and the time grid, validated with every problem at once.

Imports only :mod:`orchestrator.store` and :mod:`fmus` (parameters, defaults); nothing of the engine.
"""
