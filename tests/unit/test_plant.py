"""Beam, object and plant assembly; elimination; restriction; energy balance; convergence."""
import numpy as np
import pytest

from fmus.beam.model import beam_model, torque_input_matrix
from fmus.object.model import object_model
from fmus.parameters import ParameterError, PlantParameters
from fmus.ph import ExactStepper, MidpointStepper
from fmus.plant import assemble_plant


def structure_ok(s, tol=1e-12):
    r = s.report
    assert r["skew_error"] <= tol
    assert r["R_symmetry_error"] <= tol and r["Q_symmetry_error"] <= tol
    assert r["R_min_eig"] >= -tol * r["R_scale"]
    assert r["Q_min_eig"] > 0


def test_dimensions_and_structure(plant, params):
    bm = beam_model(params)
    for s in (bm.system, object_model(params), plant.fom, plant.eliminated, plant.restricted):
        structure_ok(s)
    assert (plant.fom.nstates, plant.eliminated.nstates, plant.restricted.nstates) == (44, 42, 40)
    assert plant.fom.nconstraints == 2 and plant.conserved.shape == (42, 2)
    assert bm.system.input_names == ("v_b", "w_b", "F_a", "T_a", "tau_1", "tau_2", "tau_3")


def test_conserved_quantities_are_object_minus_beam_tip(plant):
    """The two conserved quantities are q1 - w_tip(beam) and q2 - phi_tip(beam)."""
    P = np.vstack([plant.output_rows("eliminated", ("q_b",)) - plant.output_rows("eliminated", ("beam_tip_displacement",)),
                   plant.output_rows("eliminated", ("theta_b",)) - plant.output_rows("eliminated", ("beam_tip_rotation",))])
    C = plant.conserved
    # rows of P span the same space as the columns of C
    coef, *_ = np.linalg.lstsq(C, P.T, rcond=None)
    assert np.abs(C @ coef - P.T).max() < 1e-12 * np.abs(P).max()
    e = plant.eliminated
    assert np.abs(C.T @ e.J).max() < 1e-13 and np.abs(C.T @ e.B).max() < 1e-13


def test_torque_weights_integrate_each_interval(params):
    W = torque_input_matrix(params)
    np.testing.assert_allclose(W.sum(axis=0), [0.1, 0.1, 0.1], rtol=1e-14)
    fine = PlantParameters(N=37)
    np.testing.assert_allclose(torque_input_matrix(fine).sum(axis=0), [0.1, 0.1, 0.1], rtol=1e-13)


def test_every_actuator_acts_after_the_clamp(plant):
    for s in (plant.eliminated, plant.restricted):
        B = s.B
        assert np.all(np.linalg.norm(B, axis=0) > 1e-3)
    # a plain element indicator would put tau_1 only on the clamped node: ours does not
    clamped_share = torque_input_matrix(plant.params)[0, 0]
    assert clamped_share < torque_input_matrix(plant.params)[:, 0].sum()


def test_restricted_controllable_and_observable(plant):
    s = plant.restricted
    A, B, C = s.A, s.B, s.C
    n = A.shape[0]
    for lam in np.linalg.eigvals(A):
        sc = np.linalg.svd(np.hstack([A - lam * np.eye(n), B]), compute_uv=False)[-1]
        so = np.linalg.svd(np.vstack([A - lam * np.eye(n), C]), compute_uv=False)[-1]
        assert sc > 1e-6 and so > 1e-6, (lam, sc, so)


def test_eliminated_has_uncontrollable_zero_modes_that_restriction_removes(plant):
    lam_e = np.linalg.eigvals(plant.eliminated.A)
    assert np.sum(np.abs(lam_e) < 1e-10) == 2
    lam_r = np.linalg.eigvals(plant.restricted.A)
    assert np.abs(lam_r).min() > 1e-3
    assert lam_r.real.max() < 0


def _random_inputs(rng, steps, m):
    return rng.standard_normal((steps, m))


def test_beam_energy_balance_boundary_and_distributed(params):
    """H(t_k) - H(0) = E_in - E_diss over 10^4 steps for the beam alone, all 7 inputs random."""
    s = beam_model(params).system
    st = MidpointStepper(s)
    rng = np.random.default_rng(7)
    x = rng.standard_normal(s.nstates) * 0.1
    H0 = s.energy(x)
    E_in = 0.0
    Hmax = H0
    worst = 0.0
    U = _random_inputs(rng, 10_000, s.ninputs)
    for k in range(10_000):
        r = st.step(x, U[k], 0.01)
        x = r.x
        E_in += r.E_in
        H = s.energy(x)
        Hmax = max(Hmax, H)
        worst = max(worst, abs(H - H0 - E_in))
    assert worst <= 1e-12 * Hmax


def test_plant_energy_balance_with_clamp(plant):
    s = plant.fom
    st = MidpointStepper(s)
    rng = np.random.default_rng(8)
    x = plant.initial_state(0.02, 0.05)
    H0 = s.energy(x)
    E_in = E_diss = E_c = 0.0
    worst = 0.0
    Hmax = H0
    U = _random_inputs(rng, 10_000, 3)
    for k in range(10_000):
        r = st.step(x, U[k], 0.01)
        x = r.x
        E_in += r.E_in
        E_diss += r.E_diss
        E_c += r.E_constraint
        H = s.energy(x)
        Hmax = max(Hmax, H)
        worst = max(worst, abs(H - H0 - (E_in - E_diss)))
    assert worst <= 1e-12 * Hmax
    assert abs(E_c) <= 1e-13 * Hmax      # the clamp does no net work
    assert E_diss > 0


def test_eliminated_midpoint_equals_constrained_step(plant):
    x = plant.initial_state(0.01, -0.03)
    z = plant.from_physical(x, "eliminated")
    sf, se = MidpointStepper(plant.fom), MidpointStepper(plant.eliminated)
    X = plant.X_eliminated
    rng = np.random.default_rng(2)
    worst = 0.0
    for k in range(2000):
        u = rng.standard_normal(3)
        x = sf.step(x, u, 0.02).x
        z = se.step(z, u, 0.02).x
        worst = max(worst, np.abs(X @ z - x).max() / np.abs(x).max())
    assert worst <= 1e-12
    # restricted too, from a state on the zero level set
    zeta = plant.from_physical(plant.initial_state(0.01, -0.03), "restricted")
    sr = MidpointStepper(plant.restricted)
    x = plant.initial_state(0.01, -0.03)
    for k in range(500):
        x = sf.step(x, np.ones(3), 0.02).x
        zeta = sr.step(zeta, np.ones(3), 0.02).x
    assert np.abs(plant.X_restricted @ zeta - x).max() <= 1e-12 * np.abs(x).max()


def test_initial_state_consistency(plant):
    x = plant.initial_state(0.1, 0.2)
    assert np.abs(plant.fom.constraint_residual(x)).max() < 1e-14
    z = plant.from_physical(x, "eliminated")
    assert np.abs(plant.conserved.T @ z).max() < 1e-12
    bad = x.copy()
    bad[plant.object_index("q_2")] += 0.1
    with pytest.raises(ValueError, match="off the zero level set"):
        plant.from_physical(bad, "restricted")


def test_midpoint_converges_at_order_two_on_plant(plant):
    s = plant.restricted
    z0 = np.zeros(s.nstates)
    u = np.ones(3)
    T = 2.0
    exact = ExactStepper(s).step(z0, u, T)
    errs = []
    for h in (0.02, 0.01, 0.005):
        st, z = MidpointStepper(s), z0
        for _ in range(int(round(T / h))):
            z = st.step(z, u, h).x
        errs.append(np.linalg.norm(z - exact))
    r = np.array(errs[:-1]) / np.array(errs[1:])
    assert np.all(np.abs(r - 4) < 0.3), r


def lowest_frequencies(N, k=2):
    s = assemble_plant(PlantParameters(N=N)).restricted
    lam = np.linalg.eigvals(s.A)
    f = np.sort(np.abs(lam.imag[lam.imag > 1e-9]))
    return f[:k]


def test_discretisation_convergence_of_lowest_frequencies():
    Ns = [10, 20, 40, 80, 160]
    F = np.array([lowest_frequencies(N) for N in Ns])
    d = np.abs(np.diff(F, axis=0))
    # successive differences shrink (about halve: first order)
    ratios = d[:-1] / d[1:]
    assert np.all(ratios > 1.7), ratios
    np.testing.assert_allclose(F[-1], [1.09, 1.37], atol=0.01)


def test_bad_parameters_are_reported_together():
    with pytest.raises(ParameterError) as exc:
        PlantParameters(L=-1, K=0, r1=-0.1, N=0)
    msg = str(exc.value)
    for part in ("parameter L (beam length) must be > 0", "parameter K", "r1 (object translational damping) must be >= 0",
                 "elements (N, number of beam elements) must be an integer >= 1"):
        assert part in msg
    with pytest.raises(ParameterError, match=r"actuator interval 1 \[0.5, 1.5\] must satisfy 0 <= a < b <= L = 1"):
        PlantParameters(actuators=((0.5, 1.5),))
    PlantParameters(r1=0.0, r2=0.0)  # zero damping is allowed


def test_fingerprint_changes_with_parameters():
    a, b = PlantParameters(), PlantParameters(k1=2.0)
    assert a.fingerprint() != b.fingerprint()
    assert a.fingerprint() == PlantParameters.from_dict(a.to_dict()).fingerprint()


def test_sparse_beam_for_large_N():
    bm = beam_model(PlantParameters(N=200))
    assert bm.system.sparse and bm.system.nstates == 800
    dense = beam_model(PlantParameters(N=200), sparse=False).system
    rng = np.random.default_rng(0)
    x = rng.standard_normal(800)
    u = rng.standard_normal(7)
    a = MidpointStepper(bm.system).step(x, u, 0.01)
    b = MidpointStepper(dense).step(x, u, 0.01)
    assert np.abs(a.x - b.x).max() < 1e-12 * np.abs(x).max()
