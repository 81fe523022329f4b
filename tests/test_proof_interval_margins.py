"""The rounding margins of BoxFunction's second-order slopes, checked where they decide the result.

BoxEnclosure.jacobian is a proof object (qfi_opt.robust.cells builds the affine family
F(q) = F(c) + sum_j J_j (q_j - c_j) from it), so every true mean-value slope
J_j = int_0^1 df/dq_j(c + t (q - c)) dt must lie in it. For f = (q_0 + ... + q_{n-1})^2 / 2,
J_j = (s(q) + s(c)) / 2 with s the sum (the Hessian is the all-ones matrix, so the second-order
enclosure df/dq_j(c) +- sum_k |H_jk| r_k / 2 is tight at the box's corners). On boxes centred at
0 the slope at the centre is exactly 0 (no rounding of its own to cover a shortfall), the radius
and the Hessian are exact, so the slope's end is decided by the factor (1 + (nv + 4) 2u) on
sum_k |H_jk| r_k and by one outward rounding: with nv = 15 varying coordinates (the robust
closed loop's count for the 4WS car) a factor below 1 puts the corner's slope outside. Each
check is in exact rational arithmetic.
"""

from __future__ import annotations

from fractions import Fraction as F

import casadi as ca
import numpy as np
import pytest

from qfi_opt.interval import BoxFunction, _sum_in_order


def _sum_squared(n: int, second: tuple[int, ...]) -> BoxFunction:
    q = ca.SX.sym("q", n)
    s = ca.sum1(q)
    return BoxFunction(ca.Function("f", [q], [0.5 * s * s]), second=second)


def _exact_slopes(lo: np.ndarray, hi: np.ndarray, c: np.ndarray) -> tuple[F, F]:
    """The true mean-value slopes (every j) at the corners lo and hi: (s(q) + s(c)) / 2."""
    sc = sum(F(v) for v in c)
    return (sum(F(v) for v in lo) + sc) / 2, (sum(F(v) for v in hi) + sc) / 2


@pytest.mark.parametrize("n", [1, 3, 8, 15])
@pytest.mark.parametrize("half", [1.0, 0.3, 2.0**-20 * 3.0, 1e5])
def test_second_order_slopes_contain_the_exact_corner_slopes(n, half):
    bf = _sum_squared(n, second=tuple(range(n)))
    lo, hi = np.full((1, n), -half), np.full((1, n), half)
    enc = bf.enclose(lo, hi)
    assert enc.mean_value.all()
    c = np.minimum(np.maximum(0.5 * (lo + hi), lo), hi)[0]
    j_lo, j_hi = enc.jacobian[0]
    at_lo, at_hi = _exact_slopes(lo[0], hi[0], c)
    for j in range(n):
        assert F(j_lo[0, 0, j]) <= at_lo, (n, half, j)
        assert at_hi <= F(j_hi[0, 0, j]), (n, half, j)
        # and the enclosure is second-order tight: within a few ulps of the exact ends
        assert float(j_hi[0, 0, j]) <= float(at_hi) * (1 + 1e-13)
    # the output holds at the corner where it is tight: f(hi) = (n half)^2 / 2
    top = sum(F(v) for v in hi[0]) ** 2 / 2
    assert top <= F(enc.outputs[0][1][0, 0])


@pytest.mark.parametrize("n", [3, 15])
def test_second_order_slopes_hold_on_shifted_and_uneven_boxes(n):
    # off-centre boxes (the centre's slope is rounded) and unequal radii, some coordinates
    # enclosed to second order and some not: every corner slope still inside, exactly
    bf = _sum_squared(n, second=tuple(range(0, n, 2)))
    rng = np.random.default_rng(5)
    mid = rng.uniform(-2.0, 2.0, size=(6, n))
    rad = rng.uniform(1e-6, 0.5, size=(6, n))
    lo, hi = mid - rad, mid + rad
    enc = bf.enclose(lo, hi)
    assert enc.mean_value.all()
    c = np.minimum(np.maximum(0.5 * (lo + hi), lo), hi)
    j_lo, j_hi = enc.jacobian[0]
    for k in range(lo.shape[0]):
        at_lo, at_hi = _exact_slopes(lo[k], hi[k], c[k])
        for j in range(n):
            assert F(j_lo[k, 0, j]) <= at_lo <= at_hi <= F(j_hi[k, 0, j]), (k, j)


@pytest.mark.parametrize("nv", [1, 2, 3, 15])
@pytest.mark.parametrize("R", [1.0, 0.75, 1.0 + 2.0**-40, 3.0e-7, 7.0e9])
def test_the_near_end_of_a_second_order_slope_is_exact_to_its_margin(nv, R):
    # f = q0^2 + q1 + ... : CasADi's slope df/dq0 = 2 q0 (a doubling, exact) and the Hessian
    # entry 2 are exact, so at the centre c0 = R / 2 of [-R / 2, 3 R / 2] the slope's lower end
    # 2 c0 - rho = R - rho is decided by rho's rounding factor alone (no rounding of the centre's
    # slope to cover a shortfall): the exact mean-value slope at q0 = lo is lo + c0 = 0
    q = ca.SX.sym("q", nv)
    bf = BoxFunction(
        ca.Function("f", [q], [q[0] ** 2 + sum(q[j] for j in range(1, nv))]), second=(0,)
    )
    lo = np.array([[-R / 2] + [-1.0] * (nv - 1)])
    hi = np.array([[3 * R / 2] + [1.0] * (nv - 1)])
    enc = bf.enclose(lo, hi)
    assert enc.mean_value.all()
    c0 = np.minimum(np.maximum(0.5 * (lo + hi), lo), hi)[0, 0]
    assert F(c0) == F(R) / 2
    j_lo, j_hi = enc.jacobian[0][0][0, 0, 0], enc.jacobian[0][1][0, 0, 0]
    assert F(j_lo) <= F(lo[0, 0]) + F(c0) == 0 < F(hi[0, 0]) + F(c0) <= F(j_hi)
    # second-order tight (the first-order slope [-R, 3 R] would not be)
    assert -1e-13 * R <= j_lo and j_hi <= 2 * R * (1 + 1e-13)


# The worst case of the radii's sums: a first term 1 + 4u (the radius factor on a slope of 1)
# and then terms of exactly u, each a tie that rounds back to the even 1 + 4u, so the float sum
# loses every term after the first; the factors (1 + (nv + 2) 2u) and (1 + (nv + 4) 2u) must
# then cover (nv - 1) u and (nv - 2) u. Halved, they do only up to nv ~ 30.
_T = 2.0**-53 - 2.0**-104  # fl(_T (1 + 4u)) = u exactly


def test_the_sum_of_a_radius_loses_every_term_after_a_dominant_first_one():
    u = 2.0**-53
    for nv in (2, 15, 40):
        terms = np.array([[1.0 + 4 * u] + [u] * (nv - 1)])
        assert _sum_in_order(terms, axis=1)[0] == 1.0 + 4 * u
        assert F(float(np.float64(_T) * (1.0 + 4 * u))) == F(u)


@pytest.mark.parametrize("nv", [15, 40, 60])
def test_the_mean_value_form_holds_when_its_sum_loses_every_small_term(nv):
    # f = q0 + T (q1 + ... ) on [-1, 1]^nv: exact range +-(1 + (nv - 1) T); the natural
    # extension is looser than the mean-value form here, so the form decides the result
    q = ca.SX.sym("q", nv)
    bf = BoxFunction(ca.Function("f", [q], [q[0] + _T * ca.sum1(q[1:])]))
    enc = bf.enclose(-np.ones((1, nv)), np.ones((1, nv)))
    assert enc.mean_value.all()
    top = 1 + (nv - 1) * F(_T)
    lo, hi = F(enc.outputs[0][0][0, 0]), F(enc.outputs[0][1][0, 0])
    assert lo <= -top and top <= hi
    assert hi - top <= (2 * (nv + 2) + 16) * F(2.0**-53)  # the factor's width, no more


@pytest.mark.parametrize("nv", [15, 40, 60])
def test_second_order_slopes_hold_when_their_sum_loses_every_small_term(nv):
    # f = q0 (q1 + T (q2 + ...)): J_0 = g(q) / 2 on boxes centred at 0 (g the bracket), so the
    # exact slopes at the corners are +-(1 + (nv - 2) T) / 2; the Hessian row is (0, 1, T, ...)
    q = ca.SX.sym("q", nv)
    g = q[1] + _T * ca.sum1(q[2:])
    bf = BoxFunction(ca.Function("f", [q], [q[0] * g]), second=(0,))
    enc = bf.enclose(-np.ones((1, nv)), np.ones((1, nv)))
    assert enc.mean_value.all()
    j_lo, j_hi = enc.jacobian[0]
    top = (1 + (nv - 2) * F(_T)) / 2
    assert F(j_lo[0, 0, 0]) <= -top and top <= F(j_hi[0, 0, 0])
