"""qfi_opt.verify against exact rational arithmetic (fractions.Fraction).

The floats of a matrix are exact binary rationals; an LDL^T factorisation in Fractions decides
positive definiteness exactly (Sylvester: all leading pivots > 0), and so decides whether a
claimed lower bound ``lo`` on lambda_min really is one (A - lo I positive definite).
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qfi_opt.verify import (
    Enclosure,
    exact,
    is_positive_definite,
    max_eig_upper,
    min_eig_lower,
    norm2_upper,
)

#: For a well-conditioned matrix, min_eig_lower is within this of lambda_min, relative to ||A||.
TIGHT_RTOL = 1e-12
#: lambda_min / ||A|| at or below this stays negative after A is rounded to floats (~1e-16).
CLEARLY_NEGATIVE = -1e-14

EPS = 2.0**-52  # float64 machine epsilon


def fractions(A) -> list[list[Fraction]]:
    return [[Fraction(float(v)) for v in row] for row in np.atleast_2d(np.asarray(A, float))]


def exact_is_pd(A, shift=0.0) -> bool:
    """Whether the exact symmetric matrix A - shift I (A, shift floats) is positive definite."""
    S = fractions(A)
    n = len(S)
    s = Fraction(float(shift))
    for i in range(n):
        S[i][i] -= s
    for j in range(n):
        d = S[j][j]
        if d <= 0:
            return False
        for i in range(j + 1, n):
            f = S[i][j] / d
            for k in range(j + 1, n):
                S[i][k] -= f * S[j][k]
    return True


def exact_matmul(X: list[list[Fraction]], Y: list[list[Fraction]]) -> list[list[Fraction]]:
    return [
        [sum((X[i][k] * Y[k][j] for k in range(len(Y))), Fraction(0)) for j in range(len(Y[0]))]
        for i in range(len(X))
    ]


def contains(enc: Enclosure, exact_value: list[list[Fraction]]) -> bool:
    mid, rad = fractions(enc.mid), fractions(enc.rad)
    return all(
        abs(exact_value[i][j] - mid[i][j]) <= rad[i][j]
        for i in range(len(mid))
        for j in range(len(mid[0]))
    )


def random_symmetric(rng: np.random.Generator, eigenvalues) -> np.ndarray:
    """Q diag(eigenvalues) Q' rounded to floats and made exactly symmetric."""
    n = len(eigenvalues)
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    A = Q @ np.diag(eigenvalues) @ Q.T
    return np.triu(A) + np.triu(A, 1).T


# --- exact checks of the exact-arithmetic helper itself ------------------------------------


def test_exact_helper():
    assert exact_is_pd([[2.0, 1.0], [1.0, 2.0]])  # eigenvalues 1, 3
    assert not exact_is_pd([[2.0, 1.0], [1.0, 2.0]], shift=1.0)  # singular
    assert exact_is_pd([[2.0, 1.0], [1.0, 2.0]], shift=0.999)
    assert not exact_is_pd([[1.0, 2.0], [2.0, 1.0]])  # eigenvalue -1


# --- positive definiteness and eigenvalue bounds -------------------------------------------


def test_rank_deficient_and_barely_indefinite_are_never_certified():
    # [[1, 1], [1, 1]]: eigenvalues 0, 2
    assert not is_positive_definite(np.ones((2, 2)))
    assert min_eig_lower(np.ones((2, 2))) <= 0.0
    # det [[1, 1], [1, 1 - eps]] = -eps: one eigenvalue ~ -eps/2, exactly negative
    A = np.array([[1.0, 1.0], [1.0, 1.0 - EPS]])
    assert not exact_is_pd(A)
    assert not is_positive_definite(A)
    assert min_eig_lower(A) < 0.0
    # det [[1, 1], [1, 1 + 2 eps]] = 2 eps > 0: positive definite, lambda_min ~ eps
    A = np.array([[1.0, 1.0], [1.0, 1.0 + 2 * EPS]])
    assert exact_is_pd(A)
    lo = float(min_eig_lower(A))
    assert exact_is_pd(A, lo)  # lo < lambda_min, whatever its sign


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8])
def test_well_conditioned(n):
    rng = np.random.default_rng(n)
    for _ in range(10):
        lam = rng.uniform(0.5, 3.0, size=n) * 10.0 ** rng.uniform(-3, 3)
        A = random_symmetric(rng, lam)
        lo = float(min_eig_lower(A))
        scale = max(1.0, float(np.abs(A).max()))
        assert exact_is_pd(A, lo)  # never above lambda_min
        assert not exact_is_pd(A, lo + TIGHT_RTOL * scale)  # and close to it
        assert is_positive_definite(A)
        assert exact_is_pd(A)
        hi = float(max_eig_upper(A))
        negA = -A
        assert exact_is_pd(negA, -hi)  # hi I - A > 0: hi above lambda_max
        assert not exact_is_pd(negA, -(hi - TIGHT_RTOL * scale))


# magnitude 1e200 overflows the radius computation (soundly: the answer is "not proven")
@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(1, 6),
    seed=st.integers(0, 2**32 - 1),
    rel=st.sampled_from([1e-10, 1e-13, 1e-14, 3e-15, 1e-15, 0.0, -1e-15, -1e-14, -1e-12, -0.5]),
    magnitude=st.sampled_from([1e-200, 1e-8, 1.0, 1e8, 1e200]),
)
def test_nearly_singular(n, seed, rel, magnitude):
    # lambda_min ~ rel * ||A||: the rounding of A moves it by ~1e-16 ||A||, so only exact
    # arithmetic knows its sign
    rng = np.random.default_rng(seed)
    lam = rng.uniform(1.0, 2.0, size=n)
    lam[0] = rel
    A = magnitude * random_symmetric(rng, lam)
    truly_pd = exact_is_pd(A)
    if is_positive_definite(A):
        assert truly_pd
    lo = float(min_eig_lower(A))
    if np.isfinite(lo):
        assert exact_is_pd(A, lo)
    if rel <= CLEARLY_NEGATIVE:
        assert not truly_pd and not is_positive_definite(A)


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(1, 6),
    seed=st.integers(0, 2**32 - 1),
    margin=st.floats(-2.0, 2.0),
)
def test_margin(n, seed, margin):
    rng = np.random.default_rng(seed)
    A = random_symmetric(rng, rng.uniform(-1.0, 3.0, size=n))
    if is_positive_definite(A, margin):
        assert exact_is_pd(A, margin)


def test_negative_eigenvalue_is_never_certified():
    rng = np.random.default_rng(5)
    for n in range(1, 7):
        for _ in range(20):
            lam = rng.uniform(0.1, 10.0, size=n)
            lam[rng.integers(n)] = -rng.uniform(1e-12, 1.0)
            A = random_symmetric(rng, lam)
            assert not exact_is_pd(A)
            assert not is_positive_definite(A)
            assert not is_positive_definite(A, margin=-1e-300)
            lo = float(min_eig_lower(A))
            assert lo < 0.0 and exact_is_pd(A, lo)


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_non_finite_matrices_are_never_certified():
    for bad in (np.nan, np.inf, -np.inf):
        A = np.array([[bad, 0.0], [0.0, 1.0]])
        assert not is_positive_definite(A)
        assert not (min_eig_lower(A) > 0)


def test_stacks_answer_per_matrix():
    rng = np.random.default_rng(9)
    mats = [random_symmetric(rng, rng.uniform(-1.0, 2.0, size=4)) for _ in range(12)]
    stack = np.stack(mats)
    pd = is_positive_definite(stack)
    lo = min_eig_lower(stack)
    assert pd.shape == (12,) and lo.shape == (12,)
    for k, A in enumerate(mats):
        assert bool(pd[k]) == bool(is_positive_definite(A))
        assert lo[k] == min_eig_lower(A)
        assert exact_is_pd(A, lo[k])
        assert bool(pd[k]) == exact_is_pd(A)  # these are far from singular: both decide alike


def test_enclosure_radius_is_respected():
    # every symmetric matrix within the radius must be positive definite for a True answer
    A = np.diag([1.0, 2.0])
    assert is_positive_definite(Enclosure(A, np.full((2, 2), 0.4)))
    assert not is_positive_definite(Enclosure(A, np.full((2, 2), 0.6)))  # [[0.4, .6], [.6, 1.4]]
    lo = float(min_eig_lower(Enclosure(A, np.full((2, 2), 0.3))))
    # the worst matrix in the enclosure, [[0.7, 0.3], [0.3, 1.7]], has lambda_min ~ 0.6172
    assert exact_is_pd([[0.7, 0.3], [0.3, 1.7]], lo) and exact_is_pd([[0.7, -0.3], [-0.3, 1.7]], lo)


# --- enclosure arithmetic ------------------------------------------------------------------


def vertices(enc: Enclosure, rng: np.random.Generator, count: int):
    """Exact matrices at random corners of the enclosure (where bilinear extremes lie)."""
    mid, rad = fractions(enc.mid), fractions(enc.rad)
    out = [mid]
    for _ in range(count):
        signs = rng.choice([-1, 1], size=enc.mid.shape)
        out.append(
            [
                [mid[i][j] + int(signs[i, j]) * rad[i][j] for j in range(len(mid[0]))]
                for i in range(len(mid))
            ]
        )
    return out


@settings(max_examples=40, deadline=None)
@given(
    shape=st.tuples(st.integers(1, 4), st.integers(1, 5), st.integers(1, 4)),
    seed=st.integers(0, 2**32 - 1),
    radius=st.sampled_from([0.0, 1e-16, 1e-8, 0.1]),
)
def test_enclosure_products_contain_the_exact_product(shape, seed, radius):
    rng = np.random.default_rng(seed)
    k, inner, p = shape
    # wide dynamic range and signs to make the rounding errors count
    A = rng.normal(size=(k, inner)) * 10.0 ** rng.integers(-8, 9, size=(k, inner))
    B = rng.normal(size=(inner, p)) * 10.0 ** rng.integers(-8, 9, size=(inner, p))
    EA = Enclosure(A, radius * np.abs(A))
    EB = Enclosure(B, radius * np.abs(B))
    prod = EA @ EB
    for X in vertices(EA, rng, 3):
        for Y in vertices(EB, rng, 3):
            assert contains(prod, exact_matmul(X, Y))
    assert contains(A @ EB, exact_matmul(fractions(A), fractions(B)))  # ndarray @ Enclosure
    assert contains(EA @ B, exact_matmul(fractions(A), fractions(B)))


def test_enclosure_product_with_cancellation():
    # 1e16 + 1 - 1e16 = 1 exactly, but 0 or 2 in floats
    A = np.array([[1e16, 1.0, -1e16]])
    B = np.ones((3, 1))
    prod = exact(A) @ exact(B)
    assert contains(prod, [[Fraction(1)]])


def test_enclosure_sums_scaling_symmetric_part():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(3, 3)) * 1e3
    B = rng.normal(size=(3, 3)) * 1e-3
    FA, FB = fractions(A), fractions(B)
    s_ = Enclosure(A, np.zeros((3, 3))) + B
    assert contains(s_, [[FA[i][j] + FB[i][j] for j in range(3)] for i in range(3)])
    d_ = exact(A) - exact(B)
    assert contains(d_, [[FA[i][j] - FB[i][j] for j in range(3)] for i in range(3)])
    n_ = -exact(A)
    assert contains(n_, [[-FA[i][j] for j in range(3)] for i in range(3)])
    s = 0.1  # not a binary fraction: 0.1 * A rounds
    sc = exact(A).scale(s)
    assert contains(sc, [[Fraction(s) * FA[i][j] for j in range(3)] for i in range(3)])
    t_ = exact(A).T
    assert contains(t_, [[FA[j][i] for j in range(3)] for i in range(3)])
    sym = exact(A).sym()
    assert contains(sym, [[(FA[i][j] + FA[j][i]) / 2 for j in range(3)] for i in range(3)])
    # the stacked form scales each matrix by its own factor
    stack = exact(np.stack([A, B])).scale(np.array([0.1, 3.0]))
    assert contains(
        Enclosure(stack.mid[1], stack.rad[1]), [[3 * FB[i][j] for j in range(3)] for i in range(3)]
    )


def test_norm2_upper_is_an_upper_bound():
    rng = np.random.default_rng(4)
    for _ in range(20):
        A = rng.normal(size=(3, 2)) * 10.0 ** rng.integers(-5, 6)
        bound = float(norm2_upper(A))
        # bound^2 I - A'A positive definite, decided exactly
        FA = fractions(A)
        AtA = exact_matmul([list(r) for r in zip(*FA, strict=True)], FA)
        b2 = Fraction(bound) ** 2
        S = [[(b2 if i == j else 0) - AtA[i][j] for j in range(2)] for i in range(2)]
        assert S[0][0] > 0 and S[0][0] * S[1][1] - S[0][1] * S[1][0] > 0
        # ||A||_F <= sqrt(rank) ||A||_2 with rank <= 2: the bound is the Frobenius norm, no looser
        assert bound <= np.sqrt(2.0) * np.linalg.norm(A, 2) * (1.0 + TIGHT_RTOL)
