"""Can the standard LQG of the same order be a controller unit? (issue 21, docs/sweeps.md#delay-and-actuator-gains)

The controller unit (both backends) and the sweep's loop prediction hold a port-Hamiltonian controller
``z' = (Jc - Rc) Qc z + Bc y``, ``u = Bc^T Qc z`` with ``Qc`` symmetric positive definite
(:class:`fmus.ph.PHSystem` refuses any other). A standard LQG controller ``(Ac, F, K)`` (input y, output
``u = K z``; :func:`fmus.controller.baselines.lqgbt_controller`, pyMOR's LQG balanced truncation of the
nominal plant and a standard LQG on it) has such a realisation, in some state basis, if and only if there
is a symmetric ``P > 0`` with ``F^T P = K`` (then ``Qc = P``, ``Bc = F``, ``Jc - Rc = Ac P^-1``).

For each noise scale of the baseline this script solves ``F^T P = K`` over symmetric P (least squares),
gives the residual, the solution family ``P0 + t N`` and whether a member of it is positive definite
(:func:`positive_member`): if none is, no controller unit can hold that controller.

Run: python benchmarks/standard_lqg_realisation.py [--elements 10] [--order 4]
"""
import argparse

import numpy as np

from fmus.controller.baselines import LQGBT_NOISE_GRID, lqgbt_controller, quadratic_cost
from fmus.controller.defaults import DEFAULT_INPUT_WEIGHT, DEFAULT_THETA_WEIGHT
from fmus.parameters import PlantParameters
from fmus.plant import assemble_plant


def symmetric_solutions(F, K):
    """(P0, null basis list, relative residual, rank) of F^T P = K over symmetric P."""
    r = F.shape[0]
    idx = [(i, j) for i in range(r) for j in range(i, r)]

    def sym(v):
        P = np.zeros((r, r))
        for (i, j), x in zip(idx, v):
            P[i, j] = P[j, i] = x
        return P

    cols = []
    for k in range(len(idx)):
        e = np.zeros(len(idx))
        e[k] = 1.0
        cols.append((F.T @ sym(e)).ravel())
    M = np.column_stack(cols)
    p, *_ = np.linalg.lstsq(M, K.ravel(), rcond=None)
    res = float(np.linalg.norm(M @ p - K.ravel()) / np.linalg.norm(K))
    _, sv, Vt = np.linalg.svd(M)
    rank = int(np.sum(sv > 1e-12 * sv[0]))
    return sym(p), [sym(v) for v in Vt[rank:]], res, rank, len(idx)


def positive_member(P0, nulls):
    """Whether some P0 + sum t_i N_i is positive definite, decided exactly for the case met here.

    Returns (verdict, reason). Handled: P0 positive definite; or one null direction of rank one,
    N = sigma n n^T, and P0 with one negative eigenvalue: P0 + s n n^T has det = det(P0) (1 + s q),
    q = n^T P0^-1 n, and changes at most one eigenvalue's sign, so it is positive definite for some s iff
    q < 0 (then for s > -1/q). Anything else: None (not decided)."""
    lam = np.linalg.eigvalsh(P0)
    if lam[0] > 0:
        return True, "P0 is positive definite"
    neg = int(np.sum(lam < 0))
    if len(nulls) != 1:
        return None, f"{len(nulls)} null directions: not decided"
    mu, U = np.linalg.eigh(nulls[0])
    big = np.abs(mu) > 1e-10 * np.abs(mu).max()
    if big.sum() != 1:
        return None, f"null direction of rank {int(big.sum())}: not decided"
    if neg > 1:
        return False, f"P0 has {neg} negative eigenvalues; a rank-one change fixes at most one"
    k = int(np.flatnonzero(big)[0])
    n = U[:, k] * np.sqrt(abs(mu[k]))
    q = float(n @ np.linalg.solve(P0, n))
    return q < 0, f"rank-one family P0 + s n n^T, q = n^T P0^-1 n = {q:.3g} ({'< 0: yes' if q < 0 else '>= 0: none'})"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--elements", type=int, default=10)
    ap.add_argument("--order", type=int, default=4)
    args = ap.parse_args(argv)
    plant = assemble_plant(PlantParameters(N=args.elements))
    s = plant.restricted
    row = plant.output_rows("restricted", ("theta_b",))[0]
    for v in lqgbt_controller(s, args.order, row, DEFAULT_THETA_WEIGHT, DEFAULT_INPUT_WEIGHT, list(LQGBT_NOISE_GRID)):
        c = v["controller"]
        P0, nulls, res, rank, nu = symmetric_solutions(c.B, c.C)
        lam = np.linalg.eigvalsh(P0)
        print(f"LQGBT order {args.order}, N = {args.elements}, noise {v['noise']:g}: cost "
              f"{quadratic_cost(s, c, row, DEFAULT_THETA_WEIGHT, DEFAULT_INPUT_WEIGHT):.4g}; F^T P = K: "
              f"{c.C.size} equations, {nu} unknowns, rank {rank}, relative residual {res:.1e}; "
              f"eig P0 = [{', '.join(f'{x:.3g}' for x in lam)}]; a positive definite P: "
              f"{ {True: 'exists', False: 'none', None: 'undecided'}[positive_member(P0, nulls)[0]]} "
              f"({positive_member(P0, nulls)[1]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
