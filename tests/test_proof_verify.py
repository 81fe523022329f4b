"""The rigorous checks of qfi_opt.verify attacked at their exact boundary.

Every claim (a matrix is positive definite, lambda_min > sigma, a lower bound on lambda_min, an
upper bound on a norm, an enclosure of a sum or product) is decided independently in exact
rational arithmetic (tests/_exact.py): matrices whose smallest eigenvalue is a few ulps either
side of the threshold, and enclosures whose float midpoint and radius are computed with the
rounding at its worst (ties, cancellation, underflow). A claim must never be wrong; claims that
are clearly true must be made (no false refusals). Each section names the rounding term it pins:
removing or shrinking that term makes a test here fail (benchmarks/mutation.py checks it).
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from _exact import (
    bounds,
    box_vertices,
    frac,
    hull_contained,
    is_pd,
    is_pd_exact,
    norm2_at_most,
    product_hull,
    shifted,
    symmetric_vertices,
)

from qfi_opt import verify
from qfi_opt.verify import (
    Enclosure,
    exact,
    is_positive_definite,
    max_eig_upper,
    min_eig_lower,
    norm2_upper,
)

U = 2.0**-53  # unit roundoff of float64 (IEEE 754), independent of qfi_opt.verify.U
#: No false refusals: a claim lambda_min > sigma must be made when lambda_min - sigma exceeds
#: this many units u (tr|A| + n |sigma|) (the Cholesky test's shift is 2 gamma_{n+3} (...)).
REFUSAL_BAND = 64
#: min_eig_lower of a well-conditioned matrix is within this of lambda_min, relative to ||A||.
TIGHT_RTOL = 1e-12


def random_symmetric(rng: np.random.Generator, eigenvalues) -> np.ndarray:
    """Q diag(eigenvalues) Q' rounded to floats and made exactly symmetric."""
    n = len(eigenvalues)
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    A = Q @ np.diag(eigenvalues) @ Q.T
    return np.triu(A) + np.triu(A, 1).T


def ulp_window(x: float, width: int, step: int = 1) -> list[float]:
    """Floats x + k step ulp(x) for |k| <= width."""
    return [x + k * step * math.ulp(x) for k in range(-width, width + 1)]


def boundary_matrices():
    """(A, lambda_estimate) for symmetric matrices of sizes 1..6, well conditioned and scaled."""
    rng = np.random.default_rng(20261215)
    out = []
    for n in range(1, 7):
        for _ in range(6):
            A = random_symmetric(rng, rng.uniform(1.0, 4.0, size=n))
            out.append(A)
            D = np.diag(2.0 ** rng.integers(-6, 7, size=n))  # exact scaling: badly scaled rows
            out.append(D @ A @ D)
        # a matrix with a negative smallest eigenvalue and a threshold near it
        out.append(
            random_symmetric(rng, np.append(-rng.uniform(0.5, 1.0), rng.uniform(1, 3, n - 1)))
        )
    return [(A, float(np.linalg.eigvalsh(A)[0])) for A in out]


BOUNDARY = boundary_matrices()


# --- the Cholesky test: lambda_min > sigma (the shift 2 gamma_{n+3} (...) + 2 u |sigma|) ------
def test_cholesky_claims_are_exact_at_the_boundary():
    """_certifies_above and is_positive_definite at thresholds a few ulps either side of
    lambda_min: every claim is checked exactly, and the band of refusals is narrow."""
    claims = near = 0
    for A, lam in BOUNDARY:
        n = A.shape[0]
        scale = float(np.abs(np.diag(A)).sum()) + n * abs(lam)
        for sigma in ulp_window(lam, 40) + ulp_window(lam, 40, step=64):
            claim = bool(verify._certifies_above(A, np.array(sigma)))
            if bool(is_positive_definite(A, sigma)):
                assert is_pd(A, sigma), (A, sigma)
            if claim:
                claims += 1
                assert is_pd(A, sigma), (A, sigma)
                near += abs(lam - sigma) < 64 * U * scale
            elif lam - sigma > REFUSAL_BAND * U * scale:
                pytest.fail(f"false refusal: lambda_min - sigma = {lam - sigma:.3g} for\n{A}")
    assert claims > 1000 and near > 100  # the boundary was really probed


def test_cholesky_claims_on_matrices_with_exactly_known_eigenvalues():
    # a I + b J (J = ones) has the eigenvalues a (n - 1 times) and a + n b; entries are exact
    # floats, so lambda_min = min(a, a + n b) exactly: thresholds one ulp apart around it
    for n in range(2, 7):
        for a, b in ((1.0, 0.25), (3.0, -0.5), (1.0e-3, 3.0e-4), (7.5, -1.875)):
            A = a * np.eye(n) + b * np.ones((n, n))
            lam = Fraction(a) + min(0, n * Fraction(b))
            for sigma in ulp_window(float(lam), 64):
                if bool(is_positive_definite(A, sigma)):
                    assert Fraction(sigma) < lam


def required_shift(n: int, diag_abs: float, sigma: float) -> Fraction:
    """What the error analysis of the textbook Cholesky needs between lambda_min(M) and sigma
    for a claim (qfi_opt.verify._certifies_above's docstring): Demmel's bound
    ||R'R - T|| <= gamma_{n+1} / (1 - gamma_{n+1}) tr|T| with tr|T| <= tr|M| + n |d|, plus the
    rounding of the shift d = sigma + c in fl(M - d I)."""
    u = Fraction(U)
    g = (n + 1) * u / (1 - (n + 1) * u)
    return g / (1 - g) * (Fraction(diag_abs) + n * abs(Fraction(sigma))) + u * abs(Fraction(sigma))


def test_the_shift_is_at_least_the_error_analysis():
    # On M = m I the textbook Cholesky is exact, so whether lambda_min - sigma = delta is claimed
    # shows the shift c itself: at the analysis' requirement no claim may be made (a general
    # matrix with this diagonal can have that much rounding error); well above it, it is made
    for n in range(1, 7):
        for m in (1.0, 1e-3, 5.0, -2.0, 3e5):
            M = m * np.eye(n)
            need = required_shift(n, n * abs(m), m)  # >= the requirement at every sigma < m
            at_need = float(Fraction(m) - need)
            assert not bool(verify._certifies_above(M, np.array(at_need))), (n, m)
            assert not bool(is_positive_definite(M, at_need)), (n, m)
            well_inside = float(Fraction(m) - 8 * need)
            assert bool(verify._certifies_above(M, np.array(well_inside))), (n, m)


def test_stacks_get_their_own_threshold():
    A = np.stack([np.diag([1.0, 2.0]), np.diag([3.0, 4.0]), np.diag([0.5, 9.0])])
    sigma = np.array([0.9, 3.1, 0.4])
    assert verify._certifies_above(A, sigma).tolist() == [True, False, True]
    assert is_positive_definite(A, sigma).tolist() == [True, False, True]


# --- min_eig_lower / max_eig_upper: proven bounds, and tight ------------------------------------
def test_min_and_max_eig_bounds_are_proven_and_tight():
    for A, _ in BOUNDARY:
        n = A.shape[0]
        lo, hi = float(min_eig_lower(A)), float(max_eig_upper(A))
        scale = max(1.0, float(np.abs(A).max()))
        assert is_pd(A, lo)  # lambda_min > lo exactly
        assert not is_pd(A, lo + TIGHT_RTOL * scale * n)
        assert is_pd(-A, -hi)  # hi > lambda_max
        assert not is_pd(-A, -(hi - TIGHT_RTOL * scale * n))


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.parametrize("magnitude", [1e-280, 1e-150, 1.0, 1e150, 1e280])
def test_eig_bounds_at_extreme_magnitudes(magnitude):
    rng = np.random.default_rng(3)
    for n in (1, 2, 4):
        A = magnitude * random_symmetric(rng, rng.uniform(-1.0, 2.0, size=n))
        lo, hi = float(min_eig_lower(A)), float(max_eig_upper(A))
        if math.isfinite(lo):
            assert is_pd(A, lo)
        if math.isfinite(hi):
            assert is_pd(-A, -hi)
        if magnitude <= 1e150:  # no overflow in the error terms: bounds are found
            assert math.isfinite(lo) and math.isfinite(hi)


def test_nearly_singular_matrices_in_exact_arithmetic():
    # [[1, 1], [1, 1 + k eps]]: det = k eps, lambda_min ~ k eps / 2 (k < 0: indefinite)
    eps = 2.0**-52
    for k in (-4, -1, 1, 2, 4, 64, 1024):
        A = np.array([[1.0, 1.0], [1.0, 1.0 + k * eps]])
        lo = float(min_eig_lower(A))
        assert is_pd(A, lo)
        assert bool(is_positive_definite(A)) <= is_pd(A)
    # lambda_min = 2^-30 exactly for diag(2^-30, 1): refused at 2^-30, claimed 2^-40 below it
    # (the refusal band is ~1e-15 tr|A|)
    A = np.diag([2.0**-30, 1.0])
    assert is_positive_definite(A, 2.0**-30 - 2.0**-40)
    assert not is_positive_definite(A, 2.0**-30)


# --- enclosures: is_positive_definite and the bounds against every vertex ------------------------
def _enclosures():
    rng = np.random.default_rng(7)
    cases = []
    for n in (1, 2, 3):
        for _ in range(8):
            mid = random_symmetric(rng, rng.uniform(0.2, 2.0, size=n))
            rad = np.abs(rng.normal(size=(n, n))) * 10.0 ** rng.integers(-6, -1)
            cases.append(Enclosure(mid, rad))
            cases.append(Enclosure(mid, np.zeros((n, n))))
    # the worst matrix of the box is diag(l - rho, ...): Weyl's bound is attained
    for rho in (0.25, 1e-3, 3.0 * 2.0**-50, 1.0 / 3.0):
        cases.append(Enclosure(np.diag([1.0, 2.0]), np.diag([rho, 0.0])))
        cases.append(Enclosure(np.diag([1.0, 1.0, 2.0]), np.diag([rho, rho, 0.0])))
    return cases


@pytest.mark.parametrize("case", range(len(_enclosures())))
def test_enclosure_claims_hold_at_every_vertex(case):
    S = _enclosures()[case]
    verts = symmetric_vertices(S)
    lo = float(min_eig_lower(S))
    hi = float(max_eig_upper(S))
    for X in verts:
        assert is_pd_exact(shifted(X, Fraction(lo)))
        assert is_pd_exact(shifted([[-v for v in r] for r in X], Fraction(-hi)))
    worst = min(float(np.linalg.eigvalsh(np.array(X, dtype=float))[0]) for X in verts)
    for margin in [*ulp_window(worst, 8, step=2**20), lo, worst * (1 - 1e-9)]:
        if bool(is_positive_definite(S, margin)):
            for X in verts:
                assert is_pd_exact(shifted(X, Fraction(margin))), margin
    # no false refusal: well inside, the claim is made
    n = S.mid.shape[0]
    slack = 1e-9 * max(1.0, abs(worst)) + float(np.sqrt(np.square(S.rad).sum())) * (n - 1)
    assert bool(is_positive_definite(S, worst - slack - 1e-12))


@pytest.mark.parametrize(
    "rho", [1.0 + 2.0**-52, 1.0 + 3 * 2.0**-52, 0.7, 1.0 / 3.0, 3.0 * 2.0**-60]
)
def test_the_radius_of_the_weyl_bound_is_rounded_up(rho):
    # S = {diag(x, 4): |x - 2| <= rho}: lambda_min over S is exactly 2 - rho, so the claimed lower
    # bound must be below it even where sqrt(fl(rho^2)) < rho
    S = Enclosure(np.diag([2.0, 4.0]), np.diag([rho, 0.0]))
    _, r = verify._split(S)
    assert Fraction(float(r)) >= Fraction(rho)
    assert Fraction(float(min_eig_lower(S))) < 2 - Fraction(rho)


@pytest.mark.parametrize("case", range(12))
def test_norm2_upper_bounds_every_vertex(case):
    rng = np.random.default_rng(100 + case)
    rows, cols = int(rng.integers(1, 4)), int(rng.integers(1, 3))
    mid = rng.normal(size=(rows, cols)) * 10.0 ** rng.integers(-3, 4)
    rad = np.abs(rng.normal(size=(rows, cols))) * 10.0 ** rng.integers(-8, 0) * (case % 3 > 0)
    S = Enclosure(mid, rad)
    b = Fraction(float(norm2_upper(S)))
    for X in box_vertices(S):  # ||X||_2 is convex: its maximum over the box is at a vertex
        assert norm2_at_most(X, b)


def test_norm2_upper_rounding_of_the_frobenius_sum():
    # entries whose squares and sum round down: the bound must still be >= the exact norm
    for v in (1.0 + 2.0**-52, 1.0 + 2.0**-26, 3.0 + 2.0**-51, 0.1):
        for shape in ((1, 1), (1, 2), (3, 1), (2, 2)):
            X = np.full(shape, v)
            b = Fraction(float(norm2_upper(X)))
            assert b * b >= sum((x * x for row in frac(X) for x in row), Fraction(0))
            assert norm2_at_most(frac(X), b)


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
def test_non_finite_enclosures_claim_nothing():
    for bad in (np.nan, np.inf):
        S = Enclosure(np.eye(2), np.array([[0.0, bad], [bad, 0.0]]))
        assert not is_positive_definite(S)
        assert min_eig_lower(S) == -np.inf
        assert norm2_upper(S) == np.inf
        assert not is_positive_definite(np.array([[1.0, bad], [bad, 1.0]]))
    big = Enclosure(np.eye(2), np.full((2, 2), 1e300))  # the radius' square overflows
    assert not is_positive_definite(big)
    # the Frobenius norm is 2e300 (+1): scaled before squaring, the bound stays finite and sound
    assert 2e300 <= norm2_upper(big) <= 2.0000001e300
    assert norm2_upper(Enclosure(np.eye(2), np.full((2, 2), 1e308))) == np.inf  # 2e308 overflows


def test_norm_of_tiny_matrices_does_not_underflow():
    """Squares of entries below ~1e-154 underflow: ||[3e-209, 4e-209]|| used to be bounded by
    1e-290, below its true value 5e-209."""
    for scale in (1e-160, 1e-209, 1e-300, 5e-324):
        S = np.array([[3.0, 4.0]]) * scale
        true = float(np.hypot(S[0, 0], S[0, 1]))
        assert true <= norm2_upper(S) <= 1.0000001 * true + 1e-290


# --- enclosure arithmetic against the exact hull --------------------------------------------------
def _rand(rng: np.random.Generator, shape, spread: int) -> np.ndarray:
    """Signed floats with random exponents in [-spread, spread] and full mantissas."""
    return rng.normal(size=shape) * 10.0 ** rng.integers(-spread, spread + 1, size=shape)


def _operands(seed: int, shape, radius: bool):
    rng = np.random.default_rng(seed)
    spread = (0, 4, 40, 150)[seed % 4]
    mid = _rand(rng, shape, spread)
    rad = np.abs(_rand(rng, shape, spread)) * 1e-8 if radius else np.zeros(shape)
    return Enclosure(mid, rad)


@pytest.mark.parametrize("radius", [False, True])
@pytest.mark.parametrize("seed", range(16))
def test_sums_differences_negation_contain_the_exact_hull(seed, radius):
    a = _operands(seed, (3, 2), radius)
    b = _operands(seed + 1000, (3, 2), radius)
    alo, ahi = bounds(a)
    blo, bhi = bounds(b)
    add = [[alo[i][j] + blo[i][j] for j in range(2)] for i in range(3)]
    add_hi = [[ahi[i][j] + bhi[i][j] for j in range(2)] for i in range(3)]
    assert hull_contained(a + b, add, add_hi)
    sub = [[alo[i][j] - bhi[i][j] for j in range(2)] for i in range(3)]
    sub_hi = [[ahi[i][j] - blo[i][j] for j in range(2)] for i in range(3)]
    assert hull_contained(a - b, sub, sub_hi)
    bm = frac(b.mid)
    assert hull_contained(
        a - b.mid,
        [[alo[i][j] - bm[i][j] for j in range(2)] for i in range(3)],
        [[ahi[i][j] - bm[i][j] for j in range(2)] for i in range(3)],
    )
    neg = -a
    assert hull_contained(neg, [[-v for v in r] for r in ahi], [[-v for v in r] for r in alo])
    t = a.T
    assert hull_contained(
        t, [list(r) for r in zip(*alo, strict=True)], [list(r) for r in zip(*ahi, strict=True)]
    )


@pytest.mark.parametrize("radius", [False, True])
@pytest.mark.parametrize("seed", range(24))
def test_products_contain_the_exact_hull(seed, radius):
    rng = np.random.default_rng(seed)
    rows, inner, cols = (int(x) for x in rng.integers(1, 5, size=3))
    a = _operands(seed, (rows, inner), radius)
    b = _operands(seed + 500, (inner, cols), radius)
    hull = product_hull(*bounds(a), *bounds(b))
    assert hull_contained(a @ b, *hull)
    if not radius:  # ndarray @ Enclosure and Enclosure @ ndarray
        assert hull_contained(a.mid @ b, *hull)
        assert hull_contained(a @ b.mid, *hull)


@pytest.mark.parametrize("seed", range(8))
def test_stacked_non_square_products(seed):
    # stacks (N, rows, inner) @ (N, inner, cols): each product is enclosed with its own inner size
    rng = np.random.default_rng(seed)
    N, rows, inner, cols = 3, 2, 5, 3
    A = Enclosure(_rand(rng, (N, rows, inner), 8), np.abs(_rand(rng, (N, rows, inner), 8)) * 1e-12)
    B = Enclosure(_rand(rng, (N, inner, cols), 8), np.abs(_rand(rng, (N, inner, cols), 8)) * 1e-12)
    C = A @ B
    for k in range(N):
        a, b = Enclosure(A.mid[k], A.rad[k]), Enclosure(B.mid[k], B.rad[k])
        assert hull_contained(Enclosure(C.mid[k], C.rad[k]), *product_hull(*bounds(a), *bounds(b)))


@pytest.mark.parametrize("radius", [False, True])
@pytest.mark.parametrize("seed", range(12))
def test_scale_and_sym_contain_the_exact_hull(seed, radius):
    a = _operands(seed, (3, 3), radius)
    alo, ahi = bounds(a)
    for s in (0.1, -3.7, 1.0 / 3.0, 2.0**-1000, 1e300 * 1e-310):
        fs = Fraction(s)
        lo = [
            [min(fs * x, fs * y) for x, y in zip(r1, r2, strict=True)]
            for r1, r2 in zip(alo, ahi, strict=True)
        ]
        hi = [
            [max(fs * x, fs * y) for x, y in zip(r1, r2, strict=True)]
            for r1, r2 in zip(alo, ahi, strict=True)
        ]
        assert hull_contained(a.scale(s), lo, hi), s
    # the symmetric part: (X + X') / 2 over the box
    lo = [[(alo[i][j] + alo[j][i]) / 2 for j in range(3)] for i in range(3)]
    hi = [[(ahi[i][j] + ahi[j][i]) / 2 for j in range(3)] for i in range(3)]
    assert hull_contained(a.sym(), lo, hi)


def test_scale_of_a_stack_by_its_own_factors():
    a = _operands(3, (2, 2, 2), True)
    s = np.array([0.1, -7.3])
    out = a.scale(s)
    for k in range(2):
        ak = Enclosure(a.mid[k], a.rad[k])
        lo_, hi_ = bounds(ak)
        fs = Fraction(float(s[k]))
        lo = [
            [min(fs * x, fs * y) for x, y in zip(r1, r2, strict=True)]
            for r1, r2 in zip(lo_, hi_, strict=True)
        ]
        hi = [
            [max(fs * x, fs * y) for x, y in zip(r1, r2, strict=True)]
            for r1, r2 in zip(lo_, hi_, strict=True)
        ]
        assert hull_contained(Enclosure(out.mid[k], out.rad[k]), lo, hi)


# --- the rounding terms, each at its worst -------------------------------------------------------
def test_sum_rounding_u_times_the_result():
    # 1 + 0.99 * 2^-53 rounds to 1: an error of 0.99 u |c|, so the radius needs the full u |c|
    a, b = exact(np.array([[1.0]])), exact(np.array([[0.99 * 2.0**-53]]))
    exact_sum = [[Fraction(1) + Fraction(0.99 * 2.0**-53)]]
    assert hull_contained(a + b, exact_sum, exact_sum)
    # a tie: 2 + 2^-52 rounds to 2 (even); with radii 1 and 0.9 * 2^-53 (whose sum rounds down)
    # the exact vertex 3 + 2^-52 + 0.9 * 2^-53 needs the radius' own rounding covered (_up)
    x = Enclosure(np.array([[2.0]]), np.array([[1.0]]))
    y = Enclosure(np.array([[2.0**-52]]), np.array([[0.9 * 2.0**-53]]))
    lo, hi = bounds(x)
    lo2, hi2 = bounds(y)
    assert hull_contained(x + y, [[lo[0][0] + lo2[0][0]]], [[hi[0][0] + hi2[0][0]]])


def test_sym_rounding_of_the_midpoint():
    # (a + a') / 2 with a + a' inexact: 1 + (2^-53 + 2^-60) rounds up by ~u
    A = np.array([[0.0, 1.0], [2.0**-53 + 2.0**-60, 0.0]])
    lo, _ = bounds(exact(A))
    want = [[(lo[i][j] + lo[j][i]) / 2 for j in range(2)] for i in range(2)]
    assert hull_contained(exact(A).sym(), want, want)


def test_scale_rounding_of_the_product():
    # 0.1 * (1 + 2^-52): the float product is off by up to u |c|
    for v in (1.0 + 2.0**-52, 3.0, 1.0 / 3.0, 0.7):
        e = exact(np.array([[v]])).scale(0.1)
        p = Fraction(0.1) * Fraction(v)
        assert hull_contained(e, [[p]], [[p]])
        r = Enclosure(np.array([[v]]), np.array([[v * 2.0**-30]])).scale(0.1)
        lo, hi = bounds(Enclosure(np.array([[v]]), np.array([[v * 2.0**-30]])))
        assert hull_contained(r, [[Fraction(0.1) * lo[0][0]]], [[Fraction(0.1) * hi[0][0]]])


def test_products_with_cancellation_and_underflow():
    # 1e16 + 1 - 1e16 = 1 exactly (0 in floats); products of 1e-160 underflow to subnormals
    # (absolute error ~1e-324 that only TINY covers)
    cases = [
        (np.array([[1e16, 1.0, -1e16]]), np.ones((3, 1))),
        (np.array([[1e-160, 3e-161]]), np.array([[1.1e-160], [-7e-161]])),
        (np.array([[3e-170]]), np.array([[5e-160]])),
        (np.array([[1.0 + 2.0**-52, -1.0]]), np.array([[1.0 - 2.0**-53], [1.0]])),
    ]
    for A, B in cases:
        want = product_hull(frac(A), frac(A), frac(B), frac(B))
        assert hull_contained(exact(A) @ exact(B), *want), (A, B)
        # and with radii at the same scales (the radius terms' own rounding)
        ea = Enclosure(A, np.abs(A) * 2.0**-40)
        eb = Enclosure(B, np.abs(B) * 2.0**-40)
        assert hull_contained(ea @ eb, *product_hull(*bounds(ea), *bounds(eb)))


def test_gamma_is_the_standard_bound():
    # gamma_k = k u / (1 - k u) (Higham, Accuracy and Stability, Lemma 3.1)
    # (its float value may be one rounding below: every use carries a larger index or factor)
    for k in (1, 2, 5, 9, 100):
        g = Fraction(k) * Fraction(U) / (1 - k * Fraction(U))
        assert Fraction(verify.gamma(k)) >= g * (1 - 2 * Fraction(U))
    assert Fraction(verify._up(np.array(1.0), 4)) >= 1 + 4 * Fraction(U)
    assert verify._up(np.array(0.0)) > 0  # covers underflow


# --- the rounding of long sums (the index k of gamma_k and of _up) --------------------------------
def _lossy_row(length: int, small: float) -> np.ndarray:
    """[1, s, s, ...]: every s added to an accumulator holding 1 is lost to rounding (s < u)."""
    return np.array([1.0] + [small] * (length - 1))


def test_a_long_product_with_lost_terms_is_enclosed():
    # 1 + 60 u summed in floats gives 1 + (a few) u: the error is ~k u, not ~u, so the radius
    # needs gamma_k with k the inner dimension (not the number of rows); stacks too
    a = _lossy_row(61, U)[None, :]
    b = np.ones((61, 1))
    for A, B in ((a, b), (np.vstack([a, a]), b), (a[None], b[None])):
        E = exact(A) @ exact(B)
        lo, hi = bounds(Enclosure(E.mid.reshape(-1, 1)[:1], E.rad.reshape(-1, 1)[:1]))
        want = Fraction(1) + 60 * Fraction(U)
        assert lo[0][0] <= want <= hi[0][0]
    # the radius part: X = a exactly times Y in [-1, 1]: the hull is +-sum |a_i| = +-(1 + 60 u),
    # and the float sum of |a_i| * 1 loses the same terms (_up must inflate by gamma_{k+4})
    for A in (a, np.vstack([a, a]), a[None]):
        B = np.zeros((*A.shape[:-2], 61, 1))
        E = exact(A) @ Enclosure(B, np.ones_like(B))
        assert Fraction(float(E.rad.reshape(-1)[0])) >= 1 + 60 * Fraction(U)


def test_norm2_upper_of_a_long_vector_with_lost_squares():
    # squares 0.99 u added to 1 are lost in the float sum: the Frobenius sum's error grows with
    # the number of entries, which the inflation of the result must cover (rows, columns, stacks)
    x = _lossy_row(128, math.sqrt(0.99 * U))
    exact_sq = sum((Fraction(v) ** 2 for v in x), Fraction(0))
    assert Fraction(float(np.square(x).sum())) < exact_sq * (1 - 8 * Fraction(U))  # really lossy
    for X in (x[None, :], x[:, None], np.stack([x[None, :]] * 3), np.stack([x[:, None]] * 2)):
        b = norm2_upper(X)
        assert b.shape == X.shape[:-2]
        for v in np.atleast_1d(b):
            assert Fraction(float(v)) ** 2 >= exact_sq


def test_the_weyl_radius_with_a_zero_midpoint():
    # mid = 0 and rad = rho (all entries): X = rho J (J = ones(n)) is in the box and
    # ||X - mid||_2 = n rho equals the Frobenius norm, so _split's radius (the float Frobenius
    # sum, then sqrt) must be rounded up; sym() adds no rounding of a zero midpoint
    rng = np.random.default_rng(11)
    rounds_down = 0
    for n in (3, 5):
        for rho in rng.uniform(0.1, 10.0, size=40):
            S = Enclosure(np.zeros((n, n)), np.full((n, n), rho))
            need = n * Fraction(rho)
            rounds_down += Fraction(math.sqrt(float(np.square(S.rad).sum()))) < need
            _, r = verify._split(S)
            assert Fraction(float(r)) >= need, (rho, n)
            assert Fraction(float(min_eig_lower(S))) < -need  # lambda_min(-rho J) = -n rho
            assert Fraction(float(max_eig_upper(S))) > need
    assert rounds_down > 10  # the case that needs the inflation occurs


def test_zero_and_tiny_matrices_are_not_positive_definite():
    # lambda_min = 0: never > 0, whatever the underflow guard does
    for M in (np.zeros((2, 2)), np.full((3, 3), 1e-320), np.array([[5e-324, 0.0], [0.0, 1.0]]) * 0):
        assert not bool(verify._certifies_above(M, np.array(0.0)))
        assert not bool(is_positive_definite(M))
        assert float(min_eig_lower(M)) < 0.0 or not is_pd(M)
    M = np.diag([1e-310, 1e-310])  # subnormal but positive: any claim must be exact
    if bool(is_positive_definite(M)):
        assert is_pd(M)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_a_nan_matrix_has_no_lower_bound():
    for A in (np.array([[np.nan, 0.0], [0.0, 1.0]]), np.full((2, 2), np.nan)):
        assert min_eig_lower(A) == -np.inf
        assert max_eig_upper(A) == np.inf


def test_an_unknown_radius_stays_unknown():
    # 0 * inf = nan in the radius of a product: it must come out as inf ("unknown"), not nan
    E = Enclosure(np.zeros((1, 1)), np.full((1, 1), np.inf)) @ exact(np.zeros((1, 1)))
    assert E.rad[0, 0] == np.inf


def test_stacks_of_bounds_answer_per_matrix():
    # one matrix of the stack needs many rounds of the search (NaN: never certified): the others'
    # bounds must stay as tight as alone
    rng = np.random.default_rng(8)
    A = random_symmetric(rng, [1.0, 2.0, 3.0])
    stack = np.stack([A, np.full((3, 3), np.nan), 2 * A])
    with np.errstate(invalid="ignore"):
        lo = min_eig_lower(stack)
    assert lo[0] == min_eig_lower(A) and lo[2] == min_eig_lower(2 * A)
    assert lo[1] == -np.inf


def test_stacked_symmetric_parts():
    rng = np.random.default_rng(9)
    A = _rand(rng, (3, 2, 2), 3)
    R = np.abs(_rand(rng, (3, 2, 2), 3)) * 1e-6
    S = Enclosure(A, R).sym()
    for k in range(3):
        lo_, hi_ = bounds(Enclosure(A[k], R[k]))
        lo = [[(lo_[i][j] + lo_[j][i]) / 2 for j in range(2)] for i in range(2)]
        hi = [[(hi_[i][j] + hi_[j][i]) / 2 for j in range(2)] for i in range(2)]
        assert hull_contained(Enclosure(S.mid[k], S.rad[k]), lo, hi)


def test_integer_input_is_taken_as_float():
    # 2^62 * 4 = 2^64 overflows int64 but not float64: an integer matrix must be read as floats
    E = exact(np.array([[2**62]])) @ exact(np.array([[4]]))
    assert E.mid.dtype == np.float64
    assert hull_contained(E, [[Fraction(2**64)]], [[Fraction(2**64)]])


def test_an_optimistic_eigenvalue_estimate_is_not_taken(monkeypatch):
    # min_eig_lower starts from the float estimate eigvalsh(mid)[0] and proves sigma below it;
    # an estimate that is too high (by more than the search's first gap, or by the enclosure's
    # radius) must not become the answer
    rng = np.random.default_rng(10)
    cases = [
        exact(random_symmetric(rng, [1.0, 2.0, 3.0])),
        Enclosure(random_symmetric(rng, [1.0, 2.0]), np.full((2, 2), 0.05)),
    ]
    true_eigvalsh = np.linalg.eigvalsh
    for delta in (1e-13, 1e-6, 0.04, 0.5):

        def optimistic(M, delta=delta):
            w = true_eigvalsh(M)
            return w + delta

        monkeypatch.setattr(np.linalg, "eigvalsh", optimistic)
        for S in cases:
            lo = float(min_eig_lower(S))
            monkeypatch.setattr(np.linalg, "eigvalsh", true_eigvalsh)
            if delta <= 0.04:  # within the search's range (16^11 times the first gap)
                assert math.isfinite(lo)
            if not math.isfinite(lo):
                continue
            for X in symmetric_vertices(S):
                assert is_pd_exact(shifted(X, Fraction(lo))), (delta, lo)
            monkeypatch.setattr(np.linalg, "eigvalsh", optimistic)
    monkeypatch.setattr(np.linalg, "eigvalsh", true_eigvalsh)


def test_the_weyl_radius_of_a_long_star():
    # rad = [[1, y'], [y, 0]] with y_i^2 = 0.99 u: the float Frobenius sum loses many y_i^2, and
    # X - mid = rad itself is in the box, with lambda_max = (1 + sqrt(1 + 4 ||y||^2)) / 2, which
    # _split's radius must bound: its inflation must grow with the number of entries
    n = 128
    s = math.sqrt(0.99 * U)
    rad = np.zeros((n, n))
    rad[0, :] = rad[:, 0] = s
    rad[0, 0] = 1.0
    _, r = verify._split(Enclosure(np.zeros((n, n)), rad))
    Y = (n - 1) * Fraction(s) ** 2
    two_r_minus_1 = 2 * Fraction(float(r)) - 1
    assert two_r_minus_1 > 0 and two_r_minus_1**2 >= 1 + 4 * Y


def test_the_zero_matrix_has_a_lower_bound():
    # lambda_min(0) = 0: some bound <= 0 must be found (no false refusal at scale 0)
    for n in (1, 3):
        lo = float(min_eig_lower(np.zeros((n, n))))
        assert math.isfinite(lo) and lo <= 0.0


def test_a_zero_pivot_is_not_a_positive_pivot():
    # singular positive semidefinite matrices whose float Cholesky meets an exact zero pivot
    # (1 - 1 = 0, 1 - 0.5^2 * 4 = 0): the factorisation has not proven lambda_min > 0
    for T in ([[1.0, 1.0], [1.0, 1.0]], [[4.0, 2.0], [2.0, 1.0]], [[0.0]]):
        T = np.array(T)
        assert not is_pd_exact(frac(T))
        assert not bool(verify._cholesky_succeeds(T))
        assert not bool(verify._cholesky_succeeds(T[None, None]).any())
    assert bool(verify._cholesky_succeeds(np.array([[1.0, 1.0], [1.0, 1.0 + 2**-52]])))


def test_stacks_of_any_depth_check_every_row_and_column():
    # (2, 2, 3, 3): the documented stack shape (..., n, n), with the matrices' size (3) unlike
    # the stack's (2); a matrix whose leading 2 x 2 block is positive definite but which is
    # indefinite (the last pivot 1 - 2 < 0) must be refused at its own place in the stack
    rng = np.random.default_rng(11)
    good = random_symmetric(rng, [1.0, 2.0, 3.0])
    bad = np.array([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    assert is_pd_exact(frac(bad[:2, :2])) and not is_pd_exact(frac(bad))
    stack = np.stack([np.stack([good, bad]), np.stack([bad, 2 * good])])
    np.testing.assert_array_equal(is_positive_definite(stack), [[True, False], [False, True]])
    np.testing.assert_array_equal(verify._cholesky_succeeds(stack), [[True, False], [False, True]])
    lo = min_eig_lower(stack)
    assert lo.shape == (2, 2)
    for i, j in np.ndindex(2, 2):
        assert lo[i, j] == min_eig_lower(stack[i, j])
        assert is_pd_exact(shifted(frac(stack[i, j]), Fraction(float(lo[i, j]))))
    assert lo[0, 1] < 0 and lo[1, 0] < 0


def test_the_weyl_radius_of_a_rank_one_box_covers_the_lost_squares():
    # rad = v v' with v = (1 x 8, s x 120), s^2 = 0.99 u: in numpy's pairwise sum each of the
    # 8 accumulators of a 128-block holds a 1 in the first 8 rows, and every s^2 added to it is
    # lost, so the float Frobenius norm falls ~8.8 u below lambda_max(rad) (X = rad is in the
    # box; for a rank-one matrix the Frobenius and spectral norms agree): the radius's inflation
    # (n^2 + 8 roundings) must cover that, a fixed few roundings do not
    n, b = 128, 8
    s = math.sqrt(0.99 * U)
    v = np.full(n, s)
    v[:b] = 1.0
    rad = np.outer(v, v)
    _, r = verify._split(Enclosure(np.zeros((n, n)), rad))
    vf = [Fraction(float(x)) for x in v]
    R = frac(rad)
    rayleigh = sum(vf[i] * sum(R[i][j] * vf[j] for j in range(n)) for i in range(n)) / sum(
        x * x for x in vf
    )  # <= lambda_max(rad)
    raw = Fraction(float(np.sqrt(np.square(rad).sum())))
    assert raw < rayleigh * (1 - 4 * Fraction(U))  # the case occurs: more than 4 u is lost
    assert Fraction(float(r)) >= rayleigh


@pytest.mark.parametrize("n", [1, 2, 3])
@pytest.mark.parametrize("R", [1e3, 1e10, 3.0e15])
def test_a_radius_that_dwarfs_the_midpoint_is_never_deflated(n, R):
    # S = {X: |X - I| <= R e1 e1'}: lambda_min over S is exactly 1 - R (X = I - R e1 e1'). A
    # Weyl radius shrunk by a few ulps of R (an inflation with fewer roundings than the
    # Frobenius sum has, or a negative count) would claim lambda_min > margin for margins up
    # to ~u R above 1 - R, far beyond the Cholesky shift's slack (~u |sigma|, sigma ~ 1 here)
    rad = np.zeros((n, n))
    rad[0, 0] = R
    S = Enclosure(np.eye(n), rad)
    truth = 1 - Fraction(R)
    claims = 0
    for margin in ulp_window(1.0 - R, 16, step=1):
        if bool(is_positive_definite(S, margin)):
            claims += 1
            assert truth > Fraction(margin), (margin, float(truth))
    assert bool(is_positive_definite(S, (1.0 - R) - 64 * U * R))  # no false refusal
    lo = Fraction(float(min_eig_lower(S)))
    assert lo < truth
