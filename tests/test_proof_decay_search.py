"""The decay search of certify pinned step by step against independent references.

The search (:func:`qfi_opt.certify.decay_bounds` and its helpers) only proposes Lyapunov
matrices; each one kept is proven by ``verify_decay`` afterwards, so a broken search cannot make
a false certificate, only a looser one. These tests pin its quality:

* ``_abscissa`` against eigenvalues known by construction, ``lyapunov_many`` against scipy's
  Bartels-Stewart solver, ``_balancing`` against ``scipy.linalg.matrix_balance``;
* ``_search`` (grid scan + golden section) on quadratics with known minimisers, the bracket
  after k golden steps being ``GOLD^k`` of the first one;
* the decay-rate LMI of a Jordan block J = [[-l, a], [0, -l]] in closed form (the nested
  minimisation of tests/test_proof_lmi.py agrees): at beta = -theta l, min cond P gives
  M = a / (2 l (1 - theta)) (when >= 1), so M / |beta| = a / (2 l^2 theta (1 - theta)), smallest
  at theta = 1/2: 2 a / l^2. For I_k kron J the same optimum holds (averaging an optimal P over
  the block permutations keeps it feasible and its condition number no larger);
* normal matrices: P = I proves M = 1, beta = the spectral abscissa, the optimum.
"""

from __future__ import annotations

import importlib

import numpy as np
import pytest
import scipy.linalg
from _exact import box_vertices, cond_at_most, decay_holds

from qfi_opt.errors import InfeasibleError, SolverError
from qfi_opt.verify import Enclosure, exact

cm = importlib.import_module("qfi_opt.certify")

#: M / |beta| of a golden-section search against the closed-form optimum: 14 golden steps and the
#: LMI's margin DELTA = 1e-6 (tests/test_proof_lmi.py's RATIO_RTOL).
RATIO_RTOL = 1e-4
#: The mid-size search (n > 6) solves the LMI at the best Lyapunov-equation theta (a grid
#: 0.04 apart: 0.48 and 0.52 nearest the optimum 1/2) and 0.1 either side: at |theta - 1/2| =
#: 0.02 the Jordan ratio is 1 / (1 - 4 * 0.02^2) = 1.0016 of the optimum.
MIDSIZE_RTOL = 2e-3


def jordan(lam: float, a: float) -> np.ndarray:
    return np.array([[-lam, a], [0.0, -lam]])


def jordan_ratio(lam: float, a: float, theta: float = 0.5) -> float:
    """M / |beta| of the decay-rate LMI's optimum at beta = -theta lam (closed form, a >= l)."""
    return max(a / (2 * lam * (1 - theta)), 1.0) / (theta * lam)


def proven_ratio(F: np.ndarray, P: np.ndarray) -> float:
    """M / |beta| that P proves for F, by scipy: sqrt(cond P) / |lambda_max(F'P + PF, P) / 2|."""
    w = scipy.linalg.eigvalsh(P)
    beta = scipy.linalg.eigvalsh(F.T @ P + P @ F, P)[-1] / 2
    return float(np.sqrt(w[-1] / w[0]) / abs(beta)) if beta < 0 and w[0] > 0 else np.inf


# --- the building blocks ----------------------------------------------------------------------
def test_abscissa_is_the_largest_real_part_of_the_eigenvalues():
    # eigenvalues by construction: a rotation block -c +- i w, and real ones
    def block(c, w, d):
        return scipy.linalg.block_diag([[-c, w], [-w, -c]], [[d]])

    F = np.stack([block(1.0, 5.0, -3.0), block(2.0, 0.5, -0.25), block(0.5, 9.0, 0.75)])
    T = np.array([[1.0, 2.0, 0.0], [0.0, 1.0, 3.0], [1.0, 0.0, 1.0]])  # a similarity
    F = T @ F @ np.linalg.inv(T)
    assert cm._abscissa(F) == pytest.approx([-1.0, -0.25, 0.75], abs=1e-12)
    assert cm._abscissa(F).shape == (3,)


def test_lyapunov_many_against_scipy():
    rng = np.random.default_rng([20261222, 1])
    for n in (3, 8):  # the Kronecker solve and Bartels-Stewart (n > KRON_MAX)
        F = rng.standard_normal((3, n, n)) - 2.0 * n * np.eye(n)
        P = cm.lyapunov_many(F)
        for k in range(3):
            want = scipy.linalg.solve_continuous_lyapunov(F[k].T, -np.eye(n))
            np.testing.assert_allclose(P[k], want, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(F[k].T @ P[k] + P[k] @ F[k], -np.eye(n), atol=1e-10)
    # eigenvalues 1 and -1: lambda_i + lambda_j = 0, no solution
    assert np.isnan(cm.lyapunov_many(np.diag([1.0, -1.0])[None])).all()


def test_balancing_is_scipys_diagonal_scaling_and_one_where_not_finite():
    S = np.diag([1e-6, 1.0, 1e6])
    A = np.array([[-1.0, 2.0, 0.5], [0.3, -2.0, 1.0], [1.0, 0.2, -3.0]])
    bad = A.copy()
    bad[0, 1] = np.inf
    mid = np.stack([np.linalg.inv(S) @ A @ S, A, bad, np.where(np.eye(3) > 0, A, np.nan)])
    d = cm._balancing(mid)
    assert d.shape == (4, 3)
    for k in range(2):
        _, (want, _) = scipy.linalg.matrix_balance(mid[k], permute=False, separate=True)
        np.testing.assert_array_equal(d[k], want)
        assert np.all(np.exp2(np.round(np.log2(d[k]))) == d[k])  # powers of 2
    assert d[0].max() / d[0].min() > 1e6  # the badly scaled one is scaled
    np.testing.assert_array_equal(d[2:], 1.0)


class Quadratics:
    """f_i(x) = (x - x*_i)^2 for instances i; keeps each instance's best x like _DecaySearch."""

    def __init__(self, xstar):
        self.xstar = np.asarray(xstar, dtype=float)
        self.size = self.xstar.size
        self.best = np.full(self.size, np.nan)
        self.fbest = np.full(self.size, np.inf)
        self.calls = 0

    def __call__(self, x):
        self.calls += 1
        f = (x - self.xstar) ** 2
        better = f < self.fbest
        self.best[better], self.fbest[better] = x[better], f[better]
        return f


def test_search_finds_each_minimiser_to_the_golden_section_bracket():
    # minimisers below the grid (bracket [lo_end, grid[1]]), inside it, and above it
    # (bracket [grid[-2], hi_end]); the first bracket spans two grid steps, at most 0.4 here
    grid, steps = cm._THETA_GRID, cm._THETA_STEPS
    xstar = [
        0.01,
        0.13,
        0.33,
        0.5,
        0.81,
        0.93,
        0.96,
        0.975,
        0.998,
    ]  # 0.96: grid 0.95, bracket to 0.99
    q = Quadratics(xstar)
    cm._search(q, grid, steps, 0.0, 0.999)
    assert q.calls == grid.size + 2 + steps  # one new point per golden step
    width = 0.4 * cm._GOLD**steps
    assert np.abs(q.best - xstar).max() <= width
    # the bracket ends at lo_end / hi_end: a minimiser outside them is approached, not passed
    q = Quadratics([-0.5, 1.5])
    cm._search(q, grid, steps, 0.0, 0.999)
    assert q.best[0] == pytest.approx(0.0, abs=0.2 * cm._GOLD**steps)  # bracket [0, 0.2]
    assert q.best[1] == pytest.approx(0.999, abs=0.049 * cm._GOLD**steps)  # [0.95, 0.999]
    assert 0.0 <= q.best[0] and q.best[1] <= 0.999


def test_search_without_steps_scans_the_grid_only():
    q = Quadratics([0.01, 0.42, 0.9])
    cm._search(q, cm._THETA_GRID, 0, 0.0, 0.999)
    assert q.calls == cm._THETA_GRID.size
    np.testing.assert_array_equal(q.best, [0.05, 0.4, 0.87])


# --- one decay-rate LMI solve per instance: _DecaySearch ---------------------------------------
JORDANS = [(1.0, 10.0), (2.0, 3.0), (0.5, 4.0)]


def jordan_stack(cases=JORDANS):
    F = np.stack([jordan(lam, a) for lam, a in cases])
    return F, cm._abscissa(F)


def test_decay_search_starts_with_nothing_kept():
    F, s = jordan_stack()
    run = cm._DecaySearch(F, s)
    assert run.size == 3 and run.solves == 0
    assert np.all(run.est == np.inf) and np.isnan(run.theta).all()
    np.testing.assert_array_equal(run.P, np.broadcast_to(np.eye(2), (3, 2, 2)))
    run.P[0, 0, 0] = 2.0  # its own array, not a view of a shared identity
    assert run.P[1, 0, 0] == 1.0


@pytest.mark.parametrize("theta", [0.5, 0.3, 0.8])
def test_decay_search_returns_the_lmi_optimum_at_each_rate(theta):
    F, s = jordan_stack()
    run = cm._DecaySearch(F, s)
    r = run(np.full(3, theta))
    want = np.array([jordan_ratio(lam, a, theta) for lam, a in JORDANS])
    # the LMI's margin lets P prove a rate slightly faster than asked: the ratio at theta may
    # then lie a little below the optimum at theta, never below the optimum over all rates
    optimum = np.array([jordan_ratio(lam, a) for lam, a in JORDANS])
    assert np.all(r >= optimum * (1 - 1e-9))
    np.testing.assert_allclose(r, want, rtol=RATIO_RTOL)
    np.testing.assert_array_equal(run.est, r)
    np.testing.assert_array_equal(run.theta, theta)
    for k in range(3):  # the P kept proves what it was ranked by
        assert proven_ratio(F[k], run.P[k]) == pytest.approx(r[k], rel=1e-6)
    assert run.solves == 1


def test_decay_search_keeps_each_instance_best_and_solves_only_the_asked():
    F, s = jordan_stack()
    run = cm._DecaySearch(F, s)
    r1 = run(np.array([0.3, 0.5, 0.8]))
    P1 = run.P.copy()
    r2 = run(np.array([0.5, 0.8, 0.3]))
    assert run.solves == 2
    best = np.minimum(r1, r2)
    np.testing.assert_array_equal(run.est, best)
    np.testing.assert_array_equal(run.theta, [0.5, 0.5, 0.3])  # 0.3 beats 0.8 for (0.5, 4)
    np.testing.assert_array_equal(run.P[1], P1[1])  # the worse second solve does not replace it
    assert not np.array_equal(run.P[0], P1[0]) and not np.array_equal(run.P[2], P1[2])
    # only: the other instances get inf and keep what they had
    est, theta, P = run.est.copy(), run.theta.copy(), run.P.copy()
    r3 = run(np.array([0.5, 0.45, 0.5]), only=np.array([False, True, False]))
    assert run.solves == 3
    assert r3[0] == np.inf and r3[2] == np.inf and np.isfinite(r3[1])
    np.testing.assert_array_equal(run.est[[0, 2]], est[[0, 2]])
    np.testing.assert_array_equal(run.theta[[0, 2]], theta[[0, 2]])
    np.testing.assert_array_equal(run.P[[0, 2]], P[[0, 2]])
    # nothing asked: no solve
    assert np.all(run(np.full(3, 0.5), only=np.zeros(3, dtype=bool)) == np.inf)
    assert run.solves == 3


def test_decay_search_ranks_a_rate_beyond_the_abscissa_as_inf():
    # beta = 1.5 s is faster than any member can decay: infeasible, nothing kept
    F, s = jordan_stack()
    run = cm._DecaySearch(F, s)
    r = run(np.array([1.5, 0.5, 1.5]))
    assert r[0] == np.inf and r[2] == np.inf and np.isfinite(r[1])
    assert run.est[0] == np.inf and np.isnan(run.theta[0])
    np.testing.assert_array_equal(run.P[0], np.eye(2))


# --- the Lyapunov-equation candidates and the refinement -------------------------------------
def test_shifted_lyapunov_picks_the_best_theta_of_its_grid():
    unstable = np.array([[0.5, 1.0], [0.0, -1.0]])
    F = np.stack([jordan(1.0, 10.0), np.array([[-1.0, 5.0], [0.0, -3.0]]), unstable])
    s = cm._abscissa(F)
    P, theta = cm._shifted_lyapunov(F, s)
    assert P.shape == (3, 2, 2)
    for k in range(2):
        ratios = []
        for th in cm._LYAP_THETA:  # scipy's solver, then the ratio by scipy
            Pt = scipy.linalg.solve_continuous_lyapunov(
                (F[k] - th * s[k] * np.eye(2)).T, -np.eye(2)
            )
            ratios.append(proven_ratio(F[k], Pt))
        j = int(np.argmin(ratios))
        assert theta[k] == cm._LYAP_THETA[j]
        assert proven_ratio(F[k], P[k]) == pytest.approx(ratios[j], rel=1e-8)
        assert ratios[j] < 0.999 * min(ratios[0], ratios[-1])  # an interior optimum
    # the non-Hurwitz instance: no candidate proves a decay
    assert np.isnan(theta[2])


class Recording(cm._DecaySearch):
    """A _DecaySearch (real solves) that records the thetas asked."""

    def __init__(self, F, s):
        super().__init__(F, s)
        self.asked = []

    def __call__(self, theta, only=None):
        self.asked.append(np.array(theta))
        return super().__call__(theta, only)


def test_refine_solves_at_theta0_and_one_step_either_side_inside_the_range():
    F, s = jordan_stack([(1.0, 10.0)] * 4)
    run = Recording(F, s)
    cm._refine(run, np.array([0.3, np.nan, 0.99, 0.0]))
    h, lo, hi = cm._REFINE_STEP, cm._THETA_LO, cm._THETA_HI
    mid = np.array([0.3, 0.5, hi - h, lo + h])
    assert len(run.asked) == 3 and run.solves == 3
    for got, want in zip(run.asked, (mid, mid - h, mid + h), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-14)
    # each instance keeps the best of its three rates, which is one of those asked of it
    for k in range(4):
        assert any(run.theta[k] == asked[k] for asked in run.asked), k


def test_lmi_search_is_golden_section_up_to_n_6_and_a_refinement_above():
    J = jordan(1.0, 10.0)
    F6 = scipy.linalg.block_diag(J, J, J)[None]
    run = Recording(F6, cm._abscissa(F6))
    cm._lmi_search(run, np.array([0.48]))
    assert run.solves == cm._THETA_GRID.size + 2 + cm._THETA_STEPS
    assert run.est[0] == pytest.approx(jordan_ratio(1.0, 10.0), rel=RATIO_RTOL)
    F7 = scipy.linalg.block_diag(J, J, J, [[-2.0]])[None]
    run = Recording(F7, cm._abscissa(F7))
    cm._lmi_search(run, np.array([0.48]))
    assert run.solves == 3
    np.testing.assert_allclose(np.concatenate(run.asked), [0.48, 0.38, 0.58], rtol=1e-14)
    run = Recording(F7, cm._abscissa(F7))
    cm._lmi_search(run, None)  # no Lyapunov theta: golden section at any size
    assert run.solves == cm._THETA_GRID.size + 2 + cm._THETA_STEPS


# --- the whole search -------------------------------------------------------------------------
def test_decay_bounds_of_a_mixed_stack_reach_each_optimum():
    normal = -np.array([[2.0, 1.0], [-1.0, 2.0]])  # eigenvalues -2 +- i: M = 1, beta = -2
    F = np.stack([normal, jordan(1.0, 10.0), jordan(2.0, 3.0), np.array([[0.1, 1.0], [0, -1]])])
    b = cm.decay_bounds(exact(F), search="full")
    assert list(b.verified) == [True, True, True, False]
    assert b.method[0] == "identity" and b.M[0] == pytest.approx(1.0, rel=1e-12)
    assert 0.5 <= b.ratio[0] <= 0.5 * (1 + 1e-8)  # verify_decay's slack 1e-9 |beta|
    for k, (lam, a) in ((1, (1.0, 10.0)), (2, (2.0, 3.0))):
        want = 2 * a / lam**2
        assert want * (1 - 1e-9) <= b.ratio[k] <= want * (1 + RATIO_RTOL), (k, b.ratio[k])
        assert b.beta[k] == pytest.approx(-lam / 2, rel=2e-2)
        assert b.method[k] == "decay-rate LMI"
    assert b.M[3] == np.inf


def test_decay_bounds_without_a_search_is_the_lyapunov_equation():
    # both with an indefinite symmetric part (P = I proves nothing); a third matrix whose
    # Lyapunov equation is singular (eigenvalues 1 and -1) takes nothing from the others
    cases = [(1.0, 10.0), (0.5, 4.0)]
    F, _ = jordan_stack(cases)
    F = np.concatenate([F, np.diag([1.0, -1.0])[None]])
    b = cm.decay_bounds(exact(F), search="none")
    assert not b.verified[2]
    for k, (lam, a) in enumerate(cases):
        P = scipy.linalg.solve_continuous_lyapunov(F[k].T, -np.eye(2))
        assert b.method[k] == "Lyapunov equation"
        assert b.ratio[k] == pytest.approx(proven_ratio(F[k], P), rel=1e-6)
        assert b.ratio[k] > 1.5 * 2 * a / lam**2  # far from the optimum


def test_a_full_search_of_a_stack_finds_what_each_matrix_gets_alone():
    # 8 > 2 * _ANCHORS triangular matrices with best rates at different theta: the full search is
    # per instance (in lockstep), not interpolated (a coarse search loses up to 5 % on these)
    cases = [(10, 1.5), (10, 2), (10, 3), (10, 4), (5, 6), (3, 8), (10, 1.2), (20, 1.1)]
    F = np.stack([np.array([[-1.0, a], [0.0, -l2]]) for a, l2 in cases])
    stack = cm.decay_bounds(exact(F), search="full")
    alone = np.array(
        [cm.decay_bounds(exact(F[k : k + 1]), search="full").ratio[0] for k in range(8)]
    )
    np.testing.assert_allclose(stack.ratio, alone, rtol=1e-8)


def test_a_coarse_search_reaches_the_optimum_when_the_best_rates_agree():
    # 8 Jordan blocks, all with the best theta 1/2: the anchors' theta interpolates to it
    cases = [(lam, a) for lam in (0.5, 1.0, 2.0) for a in (3.0, 8.0, 20.0)][:8]
    F, _ = jordan_stack(cases)
    b = cm.decay_bounds(exact(F), search="coarse")
    want = np.array([2 * a / lam**2 for lam, a in cases])
    assert b.verified.all()
    assert np.all(b.ratio >= want * (1 - 1e-9)) and np.all(b.ratio <= want * (1 + 1e-3))
    assert set(b.method) == {"decay-rate LMI"}


def test_a_coarse_search_of_at_most_six_is_the_full_one():
    # triangular matrices with best rates at different theta (interpolating the anchors' theta
    # would lose up to 5 % on some)
    cases = [(10, 1.5), (10, 2), (10, 3), (10, 4), (5, 6), (3, 8)]
    F = np.stack([np.array([[-1.0, a], [0.0, -l2]]) for a, l2 in cases])
    full = cm.decay_bounds(exact(F), search="full")
    coarse = cm.decay_bounds(exact(F), search="coarse")
    np.testing.assert_array_equal(coarse.M, full.M)
    np.testing.assert_array_equal(coarse.beta, full.beta)


def test_a_coarse_search_of_mid_size_matrices_refines_at_the_anchors():
    J = jordan(1.0, 10.0)
    F = np.stack([np.kron(np.eye(4), J) * c for c in np.linspace(1.0, 2.0, 7)])
    b = cm.decay_bounds(exact(F), search="coarse")
    want = 20.0 / np.linspace(1.0, 2.0, 7)  # 2 a / l^2 of c J: a c / (c l)^2 * 2
    assert np.all(b.ratio >= want * (1 - 1e-9)) and np.all(b.ratio <= want * (1 + MIDSIZE_RTOL))


def test_the_mid_size_search_refines_around_the_lyapunov_theta():
    F = np.kron(np.eye(4), jordan(1.0, 10.0))[None]  # n = 8 > _GOLDEN_MAX_N
    b = cm.decay_bounds(exact(F), search="full").at(0)
    assert b.verified and b.method == "decay-rate LMI"
    assert 20.0 * (1 - 1e-9) <= b.ratio <= 20.0 * (1 + MIDSIZE_RTOL), b.ratio


def assert_proven_at_every_vertex(F: Enclosure, b) -> None:
    # the decay inequality is affine in F for fixed P and beta: every vertex of the box decides
    # it for the whole enclosure, in exact arithmetic
    for k in np.flatnonzero(b.verified):
        for V in box_vertices(Enclosure(F.mid[k], F.rad[k])):
            assert decay_holds(V, b.P[k], float(b.beta[k])), (k, V)
        assert cond_at_most(b.P[k], float(b.M[k]))


@pytest.mark.parametrize("search", ["full", "coarse", "none"])
def test_every_candidate_kept_is_proven_for_the_whole_enclosure(search):
    # the search works on the midpoints; what it keeps must hold for every member (a rate
    # proven for the midpoint alone fails at some vertex)
    cases = [(lam, a) for lam in (0.5, 1.0, 2.0) for a in (3.0, 8.0, 20.0)][:8]
    F, _ = jordan_stack(cases)
    enc = Enclosure(F, np.full(F.shape, 1e-4))
    b = cm.decay_bounds(enc, search=search)
    assert b.verified.all()
    assert_proven_at_every_vertex(enc, b)


def test_the_mid_size_search_is_proven_for_the_whole_enclosure():
    F = np.kron(np.eye(4), jordan(1.0, 10.0))
    rad = np.zeros_like(F)
    rad[0, 1] = rad[2, 2] = rad[6, 7] = 0.05  # upper triangular: every member Hurwitz
    enc = Enclosure(np.stack([F, 1.5 * F]), np.stack([rad, rad]))
    for search in ("full", "coarse"):
        b = cm.decay_bounds(enc, search=search)
        assert b.verified.all() and set(b.method) == {"decay-rate LMI"}
        assert_proven_at_every_vertex(enc, b)


# --- decay_bound: one matrix -------------------------------------------------------------------
def test_decay_bound_of_one_matrix_searches_or_not_and_refuses_clearly():
    J = jordan(1.0, 10.0)
    b = cm.decay_bound(exact(J))
    assert b.verified and 20.0 * (1 - 1e-9) <= b.ratio <= 20.0 * (1 + RATIO_RTOL)
    ref = cm.decay_bounds(exact(J[None])).at(0)
    assert (b.M, b.beta, b.method) == (ref.M, ref.beta, ref.method)
    plain = cm.decay_bound(exact(J), search=False)
    assert plain.method == "Lyapunov equation" and plain.ratio > 1.5 * b.ratio
    for F, s in (
        (np.array([[0.1, 1.0], [0.0, -1.0]]), "0.1"),
        (np.array([[0.0, 1.0], [-1.0, 0.0]]), "0"),
    ):
        with pytest.raises(
            InfeasibleError,
            match=f"^the matrix is not Hurwitz \\(spectral abscissa {s}\\); no \\(M, beta\\) exists$",
        ):
            cm.decay_bound(exact(F))
    # Hurwitz midpoint, but the enclosure holds unstable members: nothing can verify
    want = (
        r"^no decay-rate certificate verified for a Hurwitz matrix \(the LMI solutions failed the "
        r"exact re-check\); the plant may be badly scaled: rescale its states$"
    )
    with pytest.raises(SolverError, match=want):
        cm.decay_bound(Enclosure(-np.eye(2), np.full((2, 2), 1.5)))
