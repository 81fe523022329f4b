"""Mid-size plants: the Lyapunov-equation solvers, the decay search above n = 6, the data map of
the batched SDPs and the 2 x 2 PSD cones passed as second-order cones.

Every verified figure is re-checked in exact rational arithmetic (tests/_exact.py); corrupted
candidates (from the LMI and from the Lyapunov equations) must never verify a wrong bound.
"""

from __future__ import annotations

import dataclasses
import importlib
import math

import clarabel
import cvxpy as cp
import numpy as np
import pytest
import scipy.linalg
import scipy.sparse as sp
from _exact import add, cond_at_most, decay_holds, frac, matmul, neg
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import dims_to_solver_cones

import qfi_opt
from qfi_opt import lmi, sdp
from qfi_opt.lyapunov import KRON_MAX, solve_lyapunov

certify_module = importlib.import_module("qfi_opt.certify")

#: Relative residual of a float Lyapunov solve (backward stable solvers, well-conditioned A).
LYAP_RTOL = 1e-10
#: Two solves of the same LMI (with and without the cone rewrite) agree to the solver's tolerance.
SOLVER_RTOL = 1e-6
MID_N = 8  # above _GOLDEN_MAX_N: the mid-size search path


def _stable(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n)) / math.sqrt(n)
    return A - (np.linalg.eigvals(A).real.max() + 0.5) * np.eye(n)


@pytest.mark.parametrize("n", [2, KRON_MAX, KRON_MAX + 3, 15])
def test_solve_lyapunov_residual(n):
    # both methods (Kronecker up to KRON_MAX, Bartels-Stewart above) solve A X + X A' = C
    A = np.stack([_stable(n, s) for s in range(3)])
    C = -np.eye(n)
    X = solve_lyapunov(A, C)
    for k in range(3):
        R = A[k] @ X[k] + X[k] @ A[k].T - C
        assert np.abs(R).max() <= LYAP_RTOL * np.abs(A[k]).max() * np.abs(X[k]).max()
        assert np.allclose(X[k], X[k].T, rtol=0, atol=0)
        # the reference: scipy's own solver
        ref = scipy.linalg.solve_continuous_lyapunov(A[k], C)
        assert np.allclose(X[k], ref, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("n", [2, KRON_MAX + 2])
def test_solve_lyapunov_singular_and_nonfinite_are_nan(n):
    # eigenvalues +1 and -1: lambda_i + lambda_j = 0, the equation is singular
    sing = np.diag(np.r_[1.0, -1.0, -np.arange(1.0, n - 1.0)])
    bad = _stable(n, 0)
    bad[0, 0] = np.nan
    good = _stable(n, 1)
    X = solve_lyapunov(np.stack([sing, bad, good]), -np.eye(n))
    assert np.isnan(X[1]).all()
    assert np.isfinite(X[2]).all()
    # the singular one: NaN, or (when rounding makes it solvable) at least not a certificate
    if np.isfinite(X[0]).all():
        assert np.linalg.eigvalsh(X[0])[0] <= 0 or np.abs(X[0]).max() > 1e12


def test_small_psd_as_soc_is_the_same_set():
    # [[a, c], [c, d]] >= 0 iff (a + d, a - d, 2c) in the second-order cone, on random and
    # boundary matrices; the rows passed are Clarabel's (a, sqrt(2) c, d)
    rng = np.random.default_rng(5)
    mats = [rng.standard_normal((2, 2)) for _ in range(200)]
    mats = [0.5 * (S + S.T) for S in mats] + [np.outer(v, v) for v in rng.standard_normal((20, 2))]
    svec = np.array([[S[0, 0], math.sqrt(2.0) * S[0, 1], S[1, 1]] for S in mats])
    A = sp.csc_matrix((svec.size, 1))
    b = svec.ravel()
    A2, b2, cones = sdp.small_psd_as_soc(A, b, [clarabel.PSDTriangleConeT(2)] * len(mats))
    assert all(isinstance(c, clarabel.SecondOrderConeT) for c in cones) and A2.nnz == 0
    s = b2.reshape(-1, 3)
    for S, row in zip(mats, s, strict=True):
        lam = np.linalg.eigvalsh(S)[0]
        soc = row[0] - math.hypot(row[1], row[2])
        assert np.sign(round(lam, 12)) == np.sign(round(soc, 12)) or abs(lam) < 1e-12


def test_soc_rewrite_keeps_the_optimum():
    # the 2 x 2 decay LMI solved by Clarabel on cvxpy's data as it is and through run_clarabel
    F = np.array([[-1.0, 5.0], [0.0, -2.0]])
    P, t = cp.Variable((2, 2), symmetric=True), cp.Variable()
    G = F.T @ P + P @ F + 1.0 * P
    prob = cp.Problem(
        cp.Minimize(t), [P >> np.eye(2), P << t * np.eye(2), 0.5 * (G + G.T) << -1e-6 * np.eye(2)]
    )
    data, _, _ = prob.get_problem_data(cp.CLARABEL)
    cones = dims_to_solver_cones(data["dims"])
    assert any(isinstance(c, clarabel.PSDTriangleConeT) for c in cones)
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    n = data["A"].shape[1]
    plain = clarabel.DefaultSolver(
        sp.csc_matrix((n, n)), data["c"], data["A"], data["b"], cones, settings
    ).solve()
    ours = sdp.run_clarabel(data["c"], data["A"], data["b"], cones)
    assert str(plain.status) == str(ours.status) == "Solved"
    assert math.isclose(plain.obj_val, ours.obj_val, rel_tol=SOLVER_RTOL)


def test_batch_sdp_map_read_off_cvxpy_equals_probing():
    # the affine data map read off cvxpy's parametrised program is the one probing finds
    tpl = lmi._decay_template(3)
    A0, Ak, rows, cols = tpl._A0.copy(), tpl._Ak.copy(), tpl._rows.copy(), tpl._cols.copy()
    b0, bk, c0, ck = tpl._b0.copy(), tpl._bk.copy(), tpl._c0.copy(), tpl._ck.copy()
    base, _, _ = tpl._data_at(np.zeros(sum(tpl._sizes)))
    tpl._probe_map(base)
    theta = np.random.default_rng(2).standard_normal(sum(tpl._sizes))
    shape = (tpl.m, tpl.nx)
    read = sp.csc_matrix((A0 + theta @ Ak, (rows, cols)), shape=shape)
    probed = sp.csc_matrix((tpl._A0 + theta @ tpl._Ak, (tpl._rows, tpl._cols)), shape=shape)
    assert abs(read - probed).max() <= 1e-14
    assert np.allclose(b0 + theta @ bk, tpl._b0 + theta @ tpl._bk, rtol=0, atol=1e-14)
    assert np.allclose(c0 + theta @ ck, tpl._c0 + theta @ tpl._ck, rtol=0, atol=1e-14)


@pytest.fixture(scope="module")
def mid_design() -> qfi_opt.Design:
    rng = np.random.default_rng([20240611, MID_N, 0])
    A = rng.standard_normal((MID_N, MID_N)) / math.sqrt(MID_N)
    B = rng.standard_normal((MID_N, 2))
    T = rng.standard_normal((2, 2))
    plant = qfi_opt.LinearPlant(A, B, B @ T)
    return qfi_opt.design(plant, Q=np.eye(MID_N), R=np.eye(2))


def _exact_closed_loop(d: qfi_opt.Design):
    p = d.plant
    return add(frac(p.A), matmul(frac(p.B), frac(d.K)))


def _assert_closed_loop_holds(c: qfi_opt.Certificate) -> None:
    """The closed-loop (M0, beta0) re-proven from its P in exact arithmetic."""
    cl = c.closed_loop
    assert cl.verified and cl.beta < 0
    assert decay_holds(_exact_closed_loop(c.design), cl.P, cl.beta)
    assert cond_at_most(cl.P, cl.M)


def test_midsize_certificate_holds_exactly_with_few_solves(monkeypatch, mid_design):
    calls = []
    original = lmi.decay_lmi

    def counted(F, beta):
        calls.append(F.shape)
        return original(F, beta)

    monkeypatch.setattr(lmi, "decay_lmi", counted)
    c = qfi_opt.certify(mid_design, alpha=0.1)
    assert c.verified
    _assert_closed_loop_holds(c)
    # the mid-size search: at most 4 decay LMI solves of the n x n closed loop
    assert 3 <= sum(1 for s in calls if s[-1] == MID_N) <= 4
    # no looser than the best Lyapunov-equation candidate alone (the LMI only adds candidates)
    F = qfi_opt.verify.exact((mid_design.plant.A + mid_design.plant.B @ mid_design.K)[None])
    s = np.linalg.eigvals(F.mid[0]).real.max()
    P, _ = certify_module._shifted_lyapunov(F.mid, np.array([s]))
    alone = certify_module.verify_decay(F, P)
    assert c.closed_loop.M / abs(c.closed_loop.beta) <= alone.ratio[0]


def _mid_corruptions():
    rng = np.random.default_rng(13)
    return {
        "negated": lambda P: -P,
        "noise": lambda P: P + 0.3 * np.abs(P).max() * rng.standard_normal(P.shape),
        "rank-one": lambda P: np.outer(P[:, 0], P[:, 0]),
        "diagonal": lambda P: np.diag(np.diag(P)),
        "shrunk off-diagonal": lambda P: np.diag(np.diag(P)) + 0.2 * (P - np.diag(np.diag(P))),
        "identity": lambda P: np.eye(P.shape[0]),
    }


@pytest.mark.parametrize("where", ["lmi", "lyapunov"])
@pytest.mark.parametrize("corruption", list(_mid_corruptions()))
def test_corrupted_midsize_candidates_never_verify_a_wrong_bound(
    monkeypatch, mid_design, where, corruption
):
    corrupt = _mid_corruptions()[corruption]
    if where == "lmi":
        original = lmi.decay_lmi

        def decay_lmi(F, beta):
            res = original(F, beta)
            P = np.stack([corrupt(P) for P in res.values["P"]])
            return dataclasses.replace(res, values={**res.values, "P": P})

        monkeypatch.setattr(lmi, "decay_lmi", decay_lmi)
    else:
        original_lyap = certify_module.solve_lyapunov

        def solve(A, C):
            return np.stack([corrupt(X) for X in original_lyap(A, C)])

        monkeypatch.setattr(certify_module, "solve_lyapunov", solve)
    c = qfi_opt.certify(mid_design, alpha=0.1)
    if c.closed_loop.verified:
        _assert_closed_loop_holds(c)
    if c.observer.verified:
        F = neg(matmul(frac(mid_design.L), frac(mid_design.plant.Bw)))
        assert decay_holds(F, c.observer.P, c.observer.beta)
        assert cond_at_most(c.observer.P, c.observer.M)
