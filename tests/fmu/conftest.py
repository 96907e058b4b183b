"""Fixture of the native FMUs (built once per session with ``build_fmus(..., backend="native")``)."""
import os
import shutil

import pytest

from fmus.parameters import PlantParameters


def _build_native(tmp_path_factory, folder, params, names=None, **design):
    """Native FMUs built from ``params`` into a new session folder (skips without a C compiler)."""
    from fmus.packaging.build import build_fmus

    cc = os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        pytest.skip(f"no C compiler ({cc}): the native backend needs one to build its FMUs")
    out = tmp_path_factory.mktemp(folder)
    build_fmus(params, 4, str(out), names=names, backend="native", **design)
    return str(out)


@pytest.fixture(scope="session")
def native_dir(tmp_path_factory):
    """Native Beam, BeamClamped, Object, Controller FMUs; the pythonfmu FMUs they derive from are in .pythonfmu/."""
    return _build_native(tmp_path_factory, "native", PlantParameters())


@pytest.fixture(scope="session")
def reference_dir(native_dir):
    """The pythonfmu FMUs of the same build (the reference of every comparison)."""
    return os.path.join(native_dir, ".pythonfmu")


@pytest.fixture(scope="session")
def static_controller_dir(tmp_path_factory):
    """Native Controller of the static rate feedback (a diagonal pH lag: M(h) has band half-width 0)."""
    return _build_native(tmp_path_factory, "native_static", PlantParameters(), names=["Controller"],
                         synthesis="static")


@pytest.fixture(scope="session")
def beam100_dir(tmp_path_factory):
    """Native Beam at N = 100 (400 unknowns: no refinement, the fused step); its pythonfmu FMU in .pythonfmu/."""
    return _build_native(tmp_path_factory, "native100", PlantParameters(N=100), names=["Beam"])
