"""Fixture of the native FMUs (built once per session with ``build_fmus(..., backend="native")``)."""
import os
import shutil

import pytest

from fmus.parameters import PlantParameters


@pytest.fixture(scope="session")
def native_dir(tmp_path_factory):
    """Native Beam, BeamClamped, Object, Controller FMUs; the pythonfmu FMUs they derive from are in .pythonfmu/."""
    from orchestrator.build import build_fmus

    cc = os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        pytest.skip(f"no C compiler ({cc}): the native backend needs one to build its FMUs")
    out = tmp_path_factory.mktemp("native")
    build_fmus(PlantParameters(), 4, str(out), backend="native")
    return str(out)


@pytest.fixture(scope="session")
def reference_dir(native_dir):
    """The pythonfmu FMUs of the same build (the reference of every comparison)."""
    return os.path.join(native_dir, ".pythonfmu")


@pytest.fixture(scope="session")
def beam100_dir(tmp_path_factory):
    """Native Beam at N = 100 (400 unknowns: no refinement, the fused step); its pythonfmu FMU in .pythonfmu/."""
    from orchestrator.build import build_fmus

    cc = os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        pytest.skip(f"no C compiler ({cc}): the native backend needs one to build its FMUs")
    out = tmp_path_factory.mktemp("native100")
    build_fmus(PlantParameters(N=100), 4, str(out), names=["Beam"], backend="native")
    return str(out)
