"""fmpy master for the beam / object / controller FMUs, scenarios and command line.

Layout (after libcosim): ``system`` (scenario description and validation) ->
``algorithms`` (jacobi, gauss-seidel, implicit) -> ``master`` (execution loop)
-> ``observers`` (recorder, energy monitor). The master talks to FMUs only
through fmpy.
"""
