"""Shared fixtures: the default plant, and the FMUs built once per session."""
import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: see fmus/__init__.py

import pytest  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from fmus.parameters import PlantParameters  # noqa: E402
from fmus.plant import assemble_plant  # noqa: E402


@pytest.fixture(scope="session")
def params():
    return PlantParameters()


@pytest.fixture(scope="session")
def plant(params):
    return assemble_plant(params)


@pytest.fixture(scope="session")
def fmu_dir(tmp_path_factory):
    """Beam.fmu, BeamClamped.fmu, Object.fmu, Controller.fmu for the default plant, built once."""
    from fmus.packaging.build import build_fmus

    out = tmp_path_factory.mktemp("fmus")
    build_fmus(PlantParameters(), 4, str(out))
    return str(out)
