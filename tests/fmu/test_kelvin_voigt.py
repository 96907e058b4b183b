"""Kelvin-Voigt (strain-rate) damping of the beam: pH structure, energy books of the Beam FMU, FMU = model,
both backends from the one Python model."""
import numpy as np
import pytest

from fmus.beam.model import beam_model, kelvin_voigt_dissipation
from fmus.parameters import ParameterError, PlantParameters
from fmus.ph import MidpointStepper
from fmus.plant import assemble_plant

from .conftest import _build_native
from .helpers import open_unit, run_random

TAU = 0.02
OUTPUTS = ("F_b", "T_b", "v_a", "w_a", "y_1", "y_2", "y_3")


def test_kelvin_voigt_dissipation_structure_and_convergence():
    p = PlantParameters(tau_kv=TAU)
    R = kelvin_voigt_dissipation(p).toarray()
    assert np.abs(R - R.T).max() == 0 and np.linalg.eigvalsh(R)[0] >= -1e-12 * np.abs(R).max()
    assert not kelvin_voigt_dissipation(PlantParameters()).nnz
    # a rigid motion of the beam (uniform velocity, no rotation) does not dissipate
    e = np.zeros(40)
    e[10:20] = 1.0
    assert abs(e @ R @ e) <= 1e-14
    with pytest.raises(ParameterError, match="tau_kv"):
        PlantParameters(tau_kv=-1.0)
    # the decay rate of the plant is a property of the beam: it converges with the mesh
    decay = [-np.linalg.eigvals(assemble_plant(PlantParameters(N=N, tau_kv=1e-3)).structured.dense().A).real.max()
             for N in (20, 40)]
    assert decay[0] == pytest.approx(decay[1], rel=0.05) and decay[0] > 1e-3


def test_beam_fmu_energy_books_with_kelvin_voigt(fmu_dir):
    """H - H(0) = E_in - E_diss to 1e-12 relative with the dissipation booked in E_diss; FMU = model."""
    u = open_unit(fmu_dir, "Beam", {"tau_kv": TAU})
    try:
        rng = np.random.default_rng(3)
        rec, U, Hs = run_random(u, 2000, rng, step_sizes=(0.005, 0.01, 0.02), record=("H", "E_in", "E_diss") + OUTPUTS)
    finally:
        u.close()
    H, E_in, E_diss = rec["H"], rec["E_in"], rec["E_diss"]
    scale = max(H.max(), np.abs(E_in).max(), E_diss.max())
    assert np.abs((H - H[0]) - (E_in - E_diss)).max() <= 1e-12 * scale
    assert np.all(np.diff(E_diss) >= 0) and E_diss[-1] > 1e-3 * scale
    s = beam_model(PlantParameters(tau_kv=TAU)).system
    st = MidpointStepper(s)
    x = np.zeros(s.nstates)
    ref = [st.output(x)]
    for uk, h in zip(U, Hs):
        x = st.step(x, uk, h).x
        ref.append(st.output(x))
    ref = np.array(ref) * np.array([1, 1, -1, -1, 1, 1, 1])
    got = np.column_stack([rec[n] for n in OUTPUTS])
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_native_beam_with_kelvin_voigt_equals_pythonfmu(tmp_path_factory):
    out = _build_native(tmp_path_factory, "native_kv", PlantParameters(tau_kv=TAU), names=["Beam"])
    recs = []
    for d in (out, f"{out}/.pythonfmu"):
        u = open_unit(d, "Beam")
        try:
            rec, _, _ = run_random(u, 500, np.random.default_rng(8), step_sizes=(0.01, 0.02),
                                   record=("H", "E_in", "E_diss") + OUTPUTS)
        finally:
            u.close()
        recs.append(rec)
    for n in ("H", "E_diss") + OUTPUTS:
        np.testing.assert_allclose(recs[0][n], recs[1][n], rtol=1e-11, atol=1e-13 * max(1.0, np.abs(recs[1][n]).max()))
    assert recs[0]["E_diss"][-1] > 0
