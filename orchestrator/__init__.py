"""fmpy master for the beam / object / controller FMUs: scenarios, sweeps and the command line.

Layers, bottom to top; each imports only the layers below it (docs/architecture.md, checked by
tests/unit/test_layers.py): ``store`` (files, CSV, run folder, signals) -> ``spec`` (scenario and
sweep schemas, settings) -> ``engine`` (FMU units, coupling and algorithms, observers, master) ->
``results`` (summary, plots, reports) -> ``interop`` (SSP, libcosim) -> ``commands`` (one module
per subcommand) -> ``cli`` (argument parsing). The master talks to FMUs only through fmpy.
"""
