"""The last upward roundings of the L1 bounds (``qfi_opt.verify.UP``), where they decide.

Every norm and eigenvalue bound that enters l1_bound is itself an upper bound with a few ulps
of room (verify's gamma factors), and that room hides a final product rounded down. Here the
bounds the proof step receives are the exact values (monkeypatched in l1_bound's namespace:
the step's own arithmetic is what is tested), on inputs whose float operations round down
(1/3, sqrt(3)), so each step's result must still be at least the exact quantity, checked in
Fractions. The chunk's sum of its per-step bounds (``_add_steps``) is held to its contract the
same way, on rows built so that the float sum loses the most it can.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

import qfi_opt.l1_bound as l1
from qfi_opt.verify import Enclosure, exact


@pytest.fixture
def exact_bounds(monkeypatch):
    """Norm and eigenvalue bounds of l1_bound replaced by exact ones on 1 x 1 inputs and on the
    Gram matrix [[2, 1], [1, 2]] (lambda_max 3); anything else goes to the proven functions."""
    upper, lower, norm2 = l1.max_eig_upper, l1.min_eig_lower, l1.norm2_upper

    def one(S):
        # 1 x 1 products of exact floats (x * 1): the midpoint is the exact value (the radius
        # is the product's rounding allowance, zero in fact)
        mid = np.asarray(S.mid if hasattr(S, "mid") else S)
        return mid.shape[-2:] == (1, 1)

    def max_eig(S):
        mid = np.asarray(S.mid if hasattr(S, "mid") else S)
        if np.array_equal(mid, [[2.0, 1.0], [1.0, 2.0]]):
            return np.array(3.0)
        return np.abs(mid[..., 0, 0]) if one(S) else upper(S)

    monkeypatch.setattr(l1, "max_eig_upper", max_eig)
    monkeypatch.setattr(l1, "min_eig_lower", lambda S: np.abs(S[..., 0, 0]) if one(S) else lower(S))
    monkeypatch.setattr(
        l1, "norm2_upper", lambda X: np.abs(X.mid[..., 0, 0]) if one(X) else norm2(X)
    )
    monkeypatch.setattr(l1, "_norm", lambda X: float(abs(np.asarray(X)[0, 0])))


def test_the_spectral_bound_covers_a_square_root_rounded_down(exact_bounds):
    # Y = [[1, 0], [1, 1], [0, 1]]: Y'Y = [[2, 1], [1, 2]], ||Y||_2 = sqrt(3) exactly, and the
    # float sqrt(3) is below it; the Frobenius bound (2) is looser, so the spectral one decides
    Y = np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert Fraction(math.sqrt(3.0)) ** 2 < 3
    got = float(l1.spectral_norm_upper(exact(Y)))
    assert Fraction(got) ** 2 >= 3
    assert got < 2.0  # the spectral bound, not the Frobenius one
    assert got <= math.sqrt(3.0) * (1 + 1e-14)


@pytest.mark.parametrize("x", [1.0, 0.75, 2.0**-20])
def test_the_plain_tail_covers_its_products_rounded_down(exact_bounds, x):
    # a = -3, C = G = 1, M = 1, P = 1, exp(A t) = x exactly (eps = 0): the tail
    # int_t^inf e^{-3 s} ds = x / 3, and the plain bound C M / |beta| ||Phi G|| is that value;
    # fl(1 / 3) is below 1/3, so its two upward roundings are what keep the bound above it
    st = l1._State(np.array([[[x]]]), np.zeros(1), np.zeros(1))
    one = np.ones((1, 1))
    got = l1._tail(st, one, one, np.ones(1), np.array([-3.0]), np.ones((1, 1, 1)))
    assert Fraction(float(got[0])) >= Fraction(x) / 3
    assert float(got[0]) <= x / 3 * (1 + 1e-14)


@pytest.mark.parametrize("x", [1.0, 0.75, 2.0**-20])
def test_the_tight_tail_covers_its_products_rounded_down(exact_bounds, x):
    # as above with M = 2 (a valid, loose envelope constant): the plain bound doubles, and the
    # bound in the norm of P, C sqrt(lambda_max(G'Phi'P Phi G)) / sqrt(lambda_min(P)) / |beta|
    # = x / 3, decides
    st = l1._State(np.array([[[x]]]), np.zeros(1), np.zeros(1))
    one = np.ones((1, 1))
    got = l1._tail(st, one, one, np.array([2.0]), np.array([-3.0]), np.ones((1, 1, 1)))
    assert Fraction(float(got[0])) >= Fraction(x) / 3
    assert float(got[0]) <= x / 3 * (1 + 1e-14)


def test_the_error_term_covers_its_products_rounded_down(exact_bounds):
    # err_k = h ||C|| M eps_k ||hull|| ||G|| (the error e_k of Phi_k) with every norm exact
    # (1 x 1 inputs): h = ||C|| = M = ||hull|| = ||G|| = fl(1/3), eps_k = fl(0.7), whose float
    # product (in _step_terms' order) is below the exact one, so the final upward rounding is
    # what keeps err_k above it; the main terms' own margins cannot stand in for it (err is
    # added after them)
    third, eps = 1.0 / 3.0, 0.7
    factors = [third, third, third, eps, third, third]
    exact_err = math.prod(Fraction(f) for f in factors)
    assert Fraction(math.prod(factors)) < exact_err
    one = np.array([[third]])
    cphi = exact(np.array([[[[0.5]]]]))  # (N = 1, 1 step, 1, 1)
    hull = exact(np.array([[[third]]]))
    terms = l1._step_terms(
        {"cphi": cphi},
        np.array([[eps]]),
        hull,
        exact(np.array([[[-1.0]]])),
        one,
        one,
        np.array([third]),
        np.array([third]),
    )
    got = float(terms["err"][0, 0])
    assert Fraction(got) >= exact_err
    assert got <= float(exact_err) * (1 + 1e-14)


def _exp_below(x: float) -> Fraction:
    """e^x from below to ~2^-250 relative (mpmath at 300 bits), as a Fraction."""
    import mpmath

    with mpmath.workprec(300):
        man, ex = mpmath.exp(mpmath.mpf(x)).man_exp
    return Fraction(int(man)) * Fraction(2) ** int(ex) * (1 - Fraction(1, 2**250))


@pytest.mark.parametrize(
    ("phi", "r", "M", "eps0"),
    [
        (0.0, 0.0, 1.0, 1.0 / 7.0),  # the contraction e^{beta h} eps_k decides
        (1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0, 0.0),  # M ||Phi_k|| ||Delta|| decides
        (0.0, 0.0, 1.0, 0.0),  # rho_k alone: the product's allowance of 1e-290 (TINY)
    ],
)
def test_the_eps_recursion_covers_its_roundings(monkeypatch, phi, r, M, eps0):
    # eps_{k+1} >= e^{beta h} eps_k + M (||Phi_k|| ||Delta|| + ||rho_k||) with the norms exact
    # (1 x 1: the norm of an enclosure is |mid| + rad, here 0 + rad or |Phi_k| exactly) and
    # e^{beta h} from below in 300-bit arithmetic, on factors whose float products round down,
    # so the recursion's own upward roundings (and TINY) are what keep eps_{k+1} above
    monkeypatch.setattr(
        l1,
        "norm2_upper",
        lambda X: (
            np.abs(X.mid[..., 0, 0]) + X.rad[..., 0, 0]
            if hasattr(X, "mid")
            else np.abs(np.asarray(X)[..., 0, 0])
        ),
    )
    beta, h, e = -1.0, 0.25, 0.5
    E = Enclosure(np.array([[[e]]]), np.array([[[r]]]))
    st = l1._State(np.array([[[phi]]]), np.array([eps0]), np.zeros(1))
    one = np.ones((1, 1))
    args = (np.array([M]), np.array([beta]), np.array([h]))
    _, _, out = l1._recursion(E, E, exact(np.array([[[-1.0]]])), one, one, *args, 1, st)
    rho = Fraction(float((exact(np.array([[[phi]]])) @ exact(np.array([[[e]]]))).rad[0, 0, 0]))
    want = _exp_below(beta * h) * Fraction(eps0) + Fraction(M) * (Fraction(phi) * Fraction(r) + rho)
    assert want > 0
    got = Fraction(float(out.eps[0]))
    assert got >= want
    assert got <= want * (1 + Fraction(1, 10**14)) + Fraction(1e-290)


def _exact_total(total: np.ndarray, per_step: np.ndarray) -> list[Fraction]:
    """st.total + the sum of each row of per_step, in exact arithmetic."""
    return [
        Fraction(float(t)) + sum((Fraction(float(x)) for x in row), Fraction(0))
        for t, row in zip(total, per_step, strict=True)
    ]


def _lost_to_ties(first: float, n: int) -> np.ndarray:
    """A row whose float sum in index order loses every term after the first: ``first`` (an
    even last bit of the significand) and n - 1 terms of half its ulp, each a tie that rounds
    back to ``first`` (ties to even), so that n - 1 roundings of u are lost, the most that n
    terms can lose."""
    half_ulp = math.ulp(first) / 2
    row = np.array([first] + [half_ulp] * (n - 1))
    assert float(np.add.accumulate(row)[-1]) == first  # every later term lost
    return row


@pytest.mark.parametrize("n", [1, 2, 3, 7, 8, 129, l1.CHUNK])
def test_the_sum_of_the_steps_covers_every_term_lost_to_rounding(n):
    # _chunk's total (via _add_steps) against its contract: st.total + the exact sum of the
    # per-step bounds. Rows built so that the float sum loses the most it can, (n - 1) u of
    # the exact sum (1 + (n - 1) u for the first row): the sum's allowance 1 + 2 (n + 2) u is
    # what keeps the total above it; halved, divided out or negated the total falls below
    # at n = CHUNK. Two rows of different magnitudes, so a sum over both is seen too.
    per_step = np.stack([_lost_to_ties(1.0, n), _lost_to_ties(0.75 * 2.0**-30, n)])
    want = _exact_total(np.zeros(2), per_step)
    assert want[0] == 1 + Fraction(n - 1, 2**53)
    got = l1._add_steps(np.zeros(2), per_step)
    for g, w in zip(got, want, strict=True):
        assert Fraction(float(g)) >= w
        assert float(g) <= float(w) * (1 + 1e-12)


@pytest.mark.parametrize("n", [1, 8, l1.CHUNK])
def test_the_sum_of_the_steps_covers_its_addition_to_the_total(n):
    # st.total dominant (the integral so far; each chunk adds less and less): the chunk's sum
    # is below half an ulp of it (lost) or 1.25 ulp (rounded down to 1), and the last
    # upward rounding is what keeps the result above the exact total (the sum's allowance only
    # scales the sum, not what it is added to)
    total = np.array([1.0, 1.0, 3.0])
    ulp = 2.0**-52  # of 1
    per_step = np.zeros((3, n))
    per_step[0] = 0.25 * ulp / n  # the sum below half an ulp of 1: lost
    per_step[1, 0] = 1.25 * ulp  # 1 + 1.25 ulp rounds down to 1 + 1 ulp
    # the last row adds nothing: the total itself
    want = _exact_total(total, per_step)
    got = l1._add_steps(total, per_step)
    for g, w in zip(got, want, strict=True):
        assert Fraction(float(g)) >= w
        assert float(g) <= float(w) * (1 + 1e-12)


@pytest.mark.parametrize("n", [1, 5, 64, 200])
def test_the_sum_of_the_steps_covers_random_steps(n):
    # per-step bounds over many magnitudes (the integrand decays over a chunk), a large last
    # term among them, and a total of any size: the contract in exact arithmetic, and the
    # result within the allowances of it
    rng = np.random.default_rng(n)
    per_step = np.exp(rng.normal(0.0, 6.0, (6, n))) / 3.0
    per_step[1, -1] = 1e6  # a step that dominates the chunk (the last one counts too)
    per_step[2] = np.geomspace(1.0, 1e-12, n) / 7.0  # decaying
    total = np.array([0.0, 0.1, 1e3, 1e-9, 2.0 / 3.0, 0.0])
    want = _exact_total(total, per_step)
    got = l1._add_steps(total, per_step)
    for g, w in zip(got, want, strict=True):
        assert Fraction(float(g)) >= w
        assert float(g) <= float(w) * (1 + 1e-12)
