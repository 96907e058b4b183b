"""The pH building block: validation, energy identity of the midpoint stepper, exact stepper."""
import numpy as np
import pytest

from fmus.ph import _dense, DimensionError, ExactStepper, MidpointStepper, PHSystem, StructureError


def random_ph(n=6, m=2, k=0, seed=0, sparse=False):
    rng = np.random.default_rng(seed)
    S = rng.standard_normal((n, n))
    J = S - S.T
    L = rng.standard_normal((n, n)) * 0.3
    R = L @ L.T
    M = rng.standard_normal((n, n))
    Q = M @ M.T + n * np.eye(n)
    B = rng.standard_normal((n, m))
    G = rng.standard_normal((n, k)) if k else None
    return PHSystem(J, R, Q, B, G, sparse=sparse)


def test_rejects_non_skew_J():
    s = random_ph()
    J = s.J.copy()
    J[0, 1] += 0.5
    with pytest.raises(StructureError, match=r"J is not skew-symmetric: .* = [0-9.e+-]+"):
        PHSystem(J, s.R, s.Q, s.B)


def test_rejects_indefinite_R_and_Q_and_reports_both():
    s = random_ph()
    R = s.R - 10 * np.eye(6)
    Q = -s.Q
    with pytest.raises(StructureError) as exc:
        PHSystem(s.J, R, Q, s.B)
    msg = str(exc.value)
    assert "R is not positive semidefinite: smallest eigenvalue" in msg
    assert "Q is not positive definite" in msg


def test_rejects_asymmetric_Q_and_shapes():
    s = random_ph()
    Q = s.Q.copy()
    Q[0, 1] += 1.0
    with pytest.raises(StructureError, match="Q is not symmetric"):
        PHSystem(s.J, s.R, Q, s.B)
    with pytest.raises(DimensionError, match="B has the wrong number of rows; expected 6 instead of 5"):
        PHSystem(s.J, s.R, s.Q, s.B[:5])
    with pytest.raises(DimensionError, match="R must be 6 x 6"):
        PHSystem(s.J, s.R[:5, :5], s.Q, s.B)
    with pytest.raises(DimensionError, match="non-finite"):
        PHSystem(s.J, s.R, s.Q, np.full((6, 2), np.nan))


def test_step_rejects_bad_step_and_input():
    s = random_ph()
    st = MidpointStepper(s)
    with pytest.raises(ValueError, match="step size h must be a finite number > 0"):
        st.step(np.zeros(6), np.zeros(2), 0.0)
    with pytest.raises(ValueError, match="u\\[1\\] is not finite"):
        s.check_input([0.0, np.inf])


@pytest.mark.parametrize("sparse", [False, True])
@pytest.mark.parametrize("k", [0, 2])
def test_midpoint_energy_identity(sparse, k):
    s = random_ph(n=8, m=3, k=k, seed=3, sparse=sparse)
    st = MidpointStepper(s)
    rng = np.random.default_rng(1)
    x = rng.standard_normal(8)
    if k:  # project onto the constraint manifold G^T Q x = 0
        GtQ = _dense(s.G.T @ s.Q)
        x = x - np.linalg.pinv(GtQ) @ (GtQ @ x)
    H0 = s.energy(x)
    E_in = E_diss = E_c = 0.0
    for i in range(500):
        r = st.step(x, rng.standard_normal(3), h=0.01 * (1 + (i % 3)))
        x = r.x
        E_in += r.E_in
        E_diss += r.E_diss
        E_c += r.E_constraint
    scale = max(H0, abs(E_in), E_diss)
    assert abs(s.energy(x) - H0 - (E_in - E_diss + E_c)) <= 1e-12 * scale
    assert E_diss > 0
    if k:
        assert np.abs(s.constraint_residual(x)).max() < 1e-12 * np.abs(x).max() * 10
        assert abs(E_c) <= 1e-13 * scale


def test_midpoint_order_two_against_exact():
    s = random_ph(n=6, m=2, seed=5)
    x0 = np.ones(6)
    u = np.array([0.3, -0.2])
    T = 1.0
    errs = []
    for h in (0.02, 0.01, 0.005):
        exact = ExactStepper(s).step(x0, u, T)
        st = MidpointStepper(s)
        x = x0
        for _ in range(int(round(T / h))):
            x = st.step(x, u, h).x
        errs.append(np.linalg.norm(x - exact))
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    assert np.all((ratios > 3.8) & (ratios < 4.2)), ratios


def test_factorisation_cache_per_step_size():
    s = random_ph()
    st = MidpointStepper(s, cache_size=2)
    for h in (0.1, 0.2, 0.1, 0.3):
        st.step(np.zeros(6), np.zeros(2), h)
    assert len(st._cache) == 2


def test_power_functions_match_the_energy_rate():
    """dH/dt = y^T u - e^T R e along the flow (the continuous-time power balance)."""
    s = random_ph(n=6, m=2, seed=9)
    rng = np.random.default_rng(0)
    x, u = rng.standard_normal(6), rng.standard_normal(2)
    xdot = s.A @ x + s.B @ u
    dH = float(s.effort(x) @ xdot)
    assert abs(dH - (s.supplied_power(x, u) - s.dissipated_power(x))) < 1e-12 * max(1.0, abs(dH))
    assert s.dissipated_power(x) >= 0
