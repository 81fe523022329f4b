"""qfi_opt.interval's operations on two interval operands, its NaN tracking and its jump flags,
decided in exact arithmetic.

tests/test_proof_interval.py checks every operation with one interval operand and an exact
constant; here both operands vary (boxes of BoxFunction: q0 op q1 on [a, b] x [c, d], every sign
pattern, zero ends and ties), so each of the four products of a multiplication, each end of a
division and each side of a comparison matters. The exact range of such an operation on a box
is attained at its corners (each is monotone in each operand, or bilinear), computed in Fractions
(60-digit decimals for powers). Integer powers reach the interval code only with an exponent
that is itself an exact input (CasADi rewrites x**3 with a constant 3 into products), so they are
checked as q0 ** q1 with q1 fixed. Every value that may be NaN in CasADi's own evaluation must
give [-inf, inf] (the value CasADi itself computes at the bad point is shown to be outside any
finite range the arithmetic would give without the NaN flag), and every comparison that is not
decided on an interval must be flagged as a possible jump (the mean-value form is wrong across
one).
"""

from __future__ import annotations

import decimal
import itertools
import math
from fractions import Fraction

import casadi as ca
import numpy as np
import pytest

from qfi_opt import ModelError
from qfi_opt.interval import BoxFunction, IntervalFunction

D = decimal.Decimal
CTX = decimal.Context(prec=60)

#: Interval ends: every sign, zeros, ties and full mantissas.
VALUES = [-2.5, -1.0, -0.1, -(2.0**-60), 0.0, 2.0**-60, 0.1, 1.0, 3.7]


def _intervals(values: list[float]) -> list[tuple[float, float]]:
    return [(a, b) for a, b in itertools.product(values, repeat=2) if a <= b]


def _box2(expr) -> BoxFunction:
    q = ca.SX.sym("q", 2)
    return BoxFunction(ca.Function("f", [q], [expr(q[0], q[1])]))


def _boxes(pairs) -> tuple[np.ndarray, np.ndarray]:
    lo = np.array([[a, c] for (a, _), (c, _) in pairs])
    hi = np.array([[b, d] for (_, b), (_, d) in pairs])
    return lo, hi


def _both(bf: BoxFunction, lo: np.ndarray, hi: np.ndarray):
    """The natural extension and the mean-value form (each must enclose)."""
    return {"natural": bf.natural(lo, hi)[0], "mean value": bf.enclose(lo, hi).outputs[0]}


F = Fraction
RATIONAL = {
    "+": (lambda x, y: x + y, lambda x, y: x + y),
    "-": (lambda x, y: x - y, lambda x, y: x - y),
    "*": (lambda x, y: x * y, lambda x, y: x * y),
    "/": (lambda x, y: x / y, lambda x, y: x / y),
    "fmin": (ca.fmin, min),
    "fmax": (ca.fmax, max),
}


@pytest.mark.parametrize("name", list(RATIONAL))
def test_binary_operations_enclose_their_exact_range_on_boxes(name):
    expr, exact = RATIONAL[name]
    ivs = _intervals(VALUES)
    pairs = [
        (x, y) for x, y in itertools.product(ivs, repeat=2) if name != "/" or y[0] > 0 or y[1] < 0
    ]
    lo, hi = _boxes(pairs)
    for path, (e_lo, e_hi) in _both(_box2(expr), lo, hi).items():
        for k, ((a, b), (c, d)) in enumerate(pairs):
            corners = [exact(F(x), F(y)) for x in (a, b) for y in (c, d)]
            assert F(e_lo[k, 0]) <= min(corners), (name, path, a, b, c, d, e_lo[k, 0])
            assert max(corners) <= F(e_hi[k, 0]), (name, path, a, b, c, d, e_hi[k, 0])


def test_real_powers_enclose_their_exact_range_on_boxes():
    # x^y = exp(y log x) on x > 0: monotone in each operand, so the range is at the corners
    xs = _intervals([0.05, 0.5, 1.0, 1.7, 9.3])
    ys = _intervals([-2.5, -0.3, 0.0, 0.5, 2.25])
    pairs = list(itertools.product(xs, ys))
    lo, hi = _boxes(pairs)
    with decimal.localcontext(CTX):
        for path, (e_lo, e_hi) in _both(_box2(lambda x, y: x**y), lo, hi).items():
            for k, ((a, b), (c, d)) in enumerate(pairs):
                corners = [CTX.exp(D(y) * CTX.ln(D(x))) for x in (a, b) for y in (c, d)]
                tol = D(10) ** -45 * max(abs(v) for v in corners)
                assert D(e_lo[k, 0]) <= min(corners) + tol, (path, a, b, c, d)
                assert max(corners) - tol <= D(e_hi[k, 0]), (path, a, b, c, d)


def test_integer_powers_enclose_their_exact_range():
    # q0 ** q1 with q1 an exact integer k (lo == hi): the integer-power rules, k of every sign
    # and parity together in one call (one rule per distinct k)
    ivs = _intervals([-2.5, -1.0, -0.1, 0.0, 0.1, 1.3, 3.7])
    ks = [-3, -2, -1, 0, 1, 2, 3, 4, 5]
    pairs = [(x, (k, k)) for x in ivs for k in ks]
    lo, hi = _boxes(pairs)
    bf = _box2(lambda x, y: x**y)
    for path, (e_lo, e_hi) in {"natural": bf.natural(lo, hi)[0]}.items():
        for i, ((a, b), (k, _)) in enumerate(pairs):
            if k < 0 and a <= 0 <= b:  # x^k is unbounded (CasADi: 0^-k = inf)
                assert e_hi[i, 0] == np.inf and (k % 2 == 0 or e_lo[i, 0] == -np.inf), (a, b, k)
                continue
            vals = [F(a) ** int(k), F(b) ** int(k)]
            if k > 0 and k % 2 == 0 and a <= 0 <= b:
                vals.append(F(0))
            assert F(e_lo[i, 0]) <= min(vals) and max(vals) <= F(e_hi[i, 0]), (path, a, b, k)
    # alone in a call as well (a k of its own: no other selection to fill the result)
    for k in (-3, 2, 3):
        lo1, hi1 = np.array([[-2.5, k]]), np.array([[-0.1, k]])
        e_lo, e_hi = bf.natural(lo1, hi1)[0]
        vals = [F(-2.5) ** k, F(-0.1) ** k]
        assert F(e_lo[0, 0]) <= min(vals) and max(vals) <= F(e_hi[0, 0]), k


def test_an_exponent_that_is_not_an_exact_integer_takes_the_real_power():
    # [2, 2] ** [2, 2.5]: the exponent is an interval, not an integer, so exp(y log x) is used
    bf = _box2(lambda x, y: x**y)
    for c, d in ((2.0, 2.5), (1.5, 1.5), (64.0, 64.0), (-64.0, -64.0), (65.0, 65.0)):
        e_lo, e_hi = bf.natural(np.array([[2.0, c]]), np.array([[2.0, d]]))[0]
        with decimal.localcontext(CTX):
            vals = [CTX.power(D(2), D(y)) for y in (c, d)]
        assert D(e_lo[0, 0]) <= min(vals) and max(vals) <= D(e_hi[0, 0]), (c, d)


def _casadi_values(fun: ca.Function, points: list[float]) -> list[float]:
    return [float(fun(p)) for p in points]


#: f, an interval, points in it where CasADi's own f is NaN (shown by the test), and the
#: finite range the interval rules give without NaN tracking
NAN_CASES = {
    "sqrt < 0": (lambda x: ca.sqrt(x) <= ca.inf, (-1.0, 1.0), [-1.0]),
    "log 0 * 0": (lambda x: ca.fmin(ca.log(x), 0.0) * ca.fmin(x, 0.0) <= ca.inf, (0.0, 1.0), [0.0]),
    "log < 0": (lambda x: ca.log(x) <= ca.inf, (-1.0, 1.0), [-1.0]),
    "log at 0 only": (
        lambda x: ca.fmin(ca.log(x), 0.0) * ca.fmin(x, 0.0) <= ca.inf,
        (0.0, 0.0),
        [0.0],
    ),
    "1/x at 0": (lambda x: ca.fmax(1.0 / x, 0.0) * ca.fmax(-x, 0.0) <= ca.inf, (0.0, 1.0), [0.0]),
    "c/x at 0": (lambda x: ca.fmax(3.0 / x, 0.0) * ca.fmax(-x, 0.0) <= ca.inf, (0.0, 1.0), [0.0]),
    "x^0.5 < 0": (lambda x: x**0.5 <= ca.inf, (-1.0, 1.0), [-1.0]),
    "x^0.5 at 0": (lambda x: ca.fmin(x**-0.5, 1.0) * 0.0 + (x**-0.5 <= ca.inf), (0.0, 1.0), []),
    "nan constant": (lambda x: ca.fmax(x, math.nan), (0.0, 1.0), []),
    "sin of an overflow": (lambda x: ca.sin(ca.exp(x)) <= 2.0, (0.0, 800.0), [800.0]),
    "cos of an overflow": (lambda x: ca.cos(ca.exp(x)) <= 2.0, (0.0, 800.0), [800.0]),
    "tan of an overflow": (lambda x: ca.tan(ca.exp(x)) <= ca.inf, (0.0, 800.0), [800.0]),
    "0 / 0 from above": (lambda x: ca.fmin(x, 0.0) / x <= ca.inf, (0.0, 1.0), [0.0]),
    "0 / 0 from below": (lambda x: ca.fmax(x, 0.0) / x <= ca.inf, (-1.0, 0.0), [0.0]),
    "0 / 0 across": (lambda x: ca.fmax(x, 0.0) * 0.5 / (x - 0.25) <= ca.inf, (0.0, 0.5), []),
    "inf * 0": (lambda x: ca.exp(x) * ca.fmin(x, 0.0) <= ca.inf, (0.0, 800.0), [800.0]),
    "inf - inf": (lambda x: ca.atan(ca.exp(x) - ca.exp(2.0 * x)) <= 2.0, (0.0, 800.0), [800.0]),
    "-inf + inf": (lambda x: ca.atan(ca.exp(x) + -ca.exp(2.0 * x)) <= 2.0, (0.0, 800.0), [800.0]),
}


@pytest.mark.parametrize("name", list(NAN_CASES))
def test_a_value_that_may_be_nan_makes_the_output_unbounded(name):
    build, (a, b), bad = NAN_CASES[name]
    x = ca.SX.sym("x")
    fun = ca.Function("f", [x], [build(x)])
    for p in bad:  # CasADi's own value there: NaN turned into a number by the comparison
        assert float(fun(p)) == 0.0, (name, p)
    for path, (lo, hi) in {
        "scalar": IntervalFunction(fun).natural(np.array([a]), np.array([b]))[0],
        "box": BoxFunction(fun).natural(np.array([[a]]), np.array([[b]]))[0],
    }.items():
        assert (lo[0, 0], hi[0, 0]) == (-np.inf, np.inf), (name, path)


def test_nan_in_a_second_operand_or_only_in_one_output():
    # the NaN flag of either operand propagates; an output that does not depend on it stays
    q = ca.SX.sym("q", 2)
    fun = ca.Function(
        "f", [q], [ca.vertcat(q[0] + ca.sqrt(q[1]), ca.sqrt(q[1]) * q[0], q[0] + 1.0)]
    )
    lo, hi = np.array([[1.0, -1.0]]), np.array([[2.0, 1.0]])
    e_lo, e_hi = BoxFunction(fun).natural(lo, hi)[0]
    assert np.all(e_lo[0, :2] == -np.inf) and np.all(e_hi[0, :2] == np.inf)
    assert e_lo[0, 2] <= 2.0 and 3.0 <= e_hi[0, 2] and e_hi[0, 2] - e_lo[0, 2] < 1.0 + 1e-14
    # a power of a base that may be 0 with a negative integer exponent: 0^-1 = inf in CasADi
    bf = _box2(lambda x, y: ca.fmax(x**y, 0.0) * ca.fmax(-x, 0.0) <= ca.inf)
    assert float(bf.fun(ca.DM([0.0, -1.0]))) == 0.0
    e_lo, e_hi = bf.natural(np.array([[0.0, -1.0]]), np.array([[1.0, -1.0]]))[0]
    assert (e_lo[0, 0], e_hi[0, 0]) == (-np.inf, np.inf)
    # an exponent interval with an integer end is not an integer power: (-1)^2.25 is NaN
    pw = _box2(lambda x, y: x**y <= ca.inf)
    assert float(pw.fun(ca.DM([-1.0, 2.25]))) == 0.0
    e_lo, e_hi = pw.natural(np.array([[-1.0, 2.0]]), np.array([[1.0, 2.5]]))[0]
    assert (e_lo[0, 0], e_hi[0, 0]) == (-np.inf, np.inf)
    # a real power of a base that may be 0: CasADi gives 0^-0.5 = inf
    e_lo, e_hi = bf.natural(np.array([[0.0, -0.5]]), np.array([[1.0, -0.5]]))[0]
    assert (e_lo[0, 0], e_hi[0, 0]) == (-np.inf, np.inf)


def _indicator_range(possible_true: bool, possible_false: bool) -> tuple[float, float]:
    return (0.0 if possible_false else 1.0, 1.0 if possible_true else 0.0)


@pytest.mark.parametrize("op", ["<=", "<"])
def test_comparisons_of_two_intervals_are_decided_exactly(op):
    # q0 <= q1 on [a, b] x [c, d]: true is possible iff a <= d, false iff b > c (for <: a < d and
    # b >= c); the indicator's range is exact, and it may jump iff both are possible
    expr = (lambda x, y: x <= y) if op == "<=" else (lambda x, y: x < y)
    ivs = _intervals([-1.0, 0.0, 0.1, 1.0])
    pairs = list(itertools.product(ivs, repeat=2))
    lo, hi = _boxes(pairs)
    bf = _box2(expr)
    (e_lo, e_hi), jumps = bf.natural(lo, hi)[0], bf.may_jump(lo, hi)
    x = ca.SX.sym("x")
    for k, ((a, b), (c, d)) in enumerate(pairs):
        t = (a <= d) if op == "<=" else (a < d)
        f = (b > c) if op == "<=" else (b >= c)
        assert (e_lo[k, 0], e_hi[k, 0]) == _indicator_range(t, f), (op, a, b, c, d)
        assert bool(jumps[k]) == (t and f), (op, a, b, c, d)
    # the same on the scalar path, with the constant on either side
    for c in (0.1, -1.0):
        for fun in (expr(x, c), expr(c, x)):
            fn = IntervalFunction(ca.Function("f", [x], [fun]))
            one = [iv for iv in ivs]
            lo1, hi1 = np.array([a for a, _ in one]), np.array([b for _, b in one])
            (s_lo, s_hi), s_jumps = fn.natural(lo1, hi1)[0], fn.may_jump(lo1, hi1)
            for k, (a, b) in enumerate(one):
                vals = {
                    bool(float(ca.Function("g", [x], [fun])(v))) for v in (a, b, c) if a <= v <= b
                }
                assert s_lo[k, 0] <= min(vals) and max(vals) <= s_hi[k, 0], (op, a, b, c)
                if len(vals) == 2:
                    assert s_jumps[k], (op, a, b, c)


def test_if_else_zero_and_not_on_every_condition_interval():
    # if_else(q0, q1, 0) (CasADi's if-else-zero) and not(q0): the condition q0 != 0 is decided on
    # [a, b] unless it may be 0 and may be nonzero; the ranges are the exact hulls of the values
    # taken, and an undecided condition is a possible jump
    ivs = _intervals([-1.0, 0.0, 1.0])
    xs = [(-2.0, 3.0), (0.5, 0.75), (-3.0, -2.0)]
    pairs = list(itertools.product(ivs, xs))
    lo, hi = _boxes(pairs)
    cases = {
        "if_else_zero": _box2(lambda c, x: ca.if_else(c, x, 0.0)),
        "not": _box2(lambda c, x: ca.logic_not(c)),
        "if_else": _box2(lambda c, x: ca.if_else(c, x, 1.0)),
    }
    for name, bf in cases.items():
        (e_lo, e_hi), jumps = bf.natural(lo, hi)[0], bf.may_jump(lo, hi)
        for k, ((a, b), (c, d)) in enumerate(pairs):
            zero_possible = a <= 0.0 <= b
            nonzero_possible = not (a == 0.0 and b == 0.0)
            vals: list[float] = []
            if name == "not":
                vals = ([1.0] if zero_possible else []) + ([0.0] if nonzero_possible else [])
            else:
                if nonzero_possible:
                    vals += [c, d]
                if zero_possible:
                    vals += [0.0] if name == "if_else_zero" else [1.0]
            assert e_lo[k, 0] <= min(vals) and max(vals) <= e_hi[k, 0], (name, a, b, c, d)
            if name != "if_else":  # the if-else sum is wider than its hull (two terms)
                assert (e_lo[k, 0], e_hi[k, 0]) == (min(vals), max(vals)), (name, a, b, c, d)
            assert bool(jumps[k]) == (zero_possible and nonzero_possible), (name, a, b)
    # the scalar path's own walk: the condition is the input itself, the value a constant
    x = ca.SX.sym("x")
    lo1, hi1 = np.array([a for a, _ in ivs]), np.array([b for _, b in ivs])
    for name, expr in (("if_else_zero", ca.if_else(x, 2.0, 0.0)), ("not", ca.logic_not(x))):
        fn = IntervalFunction(ca.Function("f", [x], [expr]))
        (s_lo, s_hi), s_jumps = fn.natural(lo1, hi1)[0], fn.may_jump(lo1, hi1)
        for k, (a, b) in enumerate(ivs):
            zero_possible, nonzero_possible = a <= 0.0 <= b, not (a == 0.0 and b == 0.0)
            on = 2.0 if name == "if_else_zero" else 0.0
            off = 0.0 if name == "if_else_zero" else 1.0
            vals = ([on] if nonzero_possible else []) + ([off] if zero_possible else [])
            assert (s_lo[k, 0], s_hi[k, 0]) == (min(vals), max(vals)), (name, a, b)
            assert bool(s_jumps[k]) == (zero_possible and nonzero_possible), (name, a, b)


def test_every_undecided_comparison_is_a_possible_jump_whatever_comes_after():
    # several comparisons in one function: one undecided among decided ones, in each position
    x = ca.SX.sym("x")
    undecided = x <= 0.3
    decided = [x <= 5.0, x < -1.0, ca.if_else(x, 1.0, 0.0), ca.logic_not(x - 7.0)]
    lo, hi = np.array([0.2, 0.25]), np.array([0.4, 0.26])  # 0.3 inside the first only
    for exprs in (
        [undecided, *decided],
        [*decided, undecided],
        [decided[0], undecided, decided[2]],
    ):
        fun = ca.Function("f", [x], [ca.vertcat(*exprs)])
        for jumps in (
            IntervalFunction(fun).may_jump(lo, hi),
            BoxFunction(fun).may_jump(lo[:, None], hi[:, None]),
        ):
            assert jumps.tolist() == [True, False]
    # an undecided if-else condition or a not after decided comparisons
    for cond in (ca.if_else(x - 0.3, 1.0, 2.0), ca.logic_not(x - 0.3) + 0.0):
        fun = ca.Function("f", [x], [ca.vertcat(x <= 5.0, cond, x <= 6.0)])
        for jumps in (
            IntervalFunction(fun).may_jump(lo, hi),
            BoxFunction(fun).may_jump(lo[:, None], hi[:, None]),
        ):
            assert jumps.tolist() == [True, False]


def test_a_comparison_or_condition_that_may_be_nan_is_a_possible_jump():
    # sqrt(x) <= inf is 0 at x = -1 and 1 at x = 1 in CasADi: a jump the interval ranges alone
    # ([1, 1] <= inf) would not show; likewise a NaN-flagged if-else condition or not operand
    x = ca.SX.sym("x")
    for expr in (
        ca.sqrt(x) <= ca.inf,
        ca.sqrt(x) < ca.inf,
        ca.if_else(ca.fmax(ca.sqrt(x), 1.0), 2.0, 0.0),
        ca.logic_not(ca.fmax(ca.sqrt(x), 1.0)),
    ):
        fun = ca.Function("f", [x], [expr])
        lo, hi = np.array([-1.0, 1.0]), np.array([1.0, 2.0])
        assert IntervalFunction(fun).may_jump(lo, hi).tolist() == [True, False], expr
        assert BoxFunction(fun).may_jump(lo[:, None], hi[:, None]).tolist() == [True, False]


def test_assignments_and_repeated_nodes_keep_their_own_ranges():
    # an output that is an input or a copy of another value (CasADi's assign instruction), and
    # several outputs sharing nodes: each output's range is its own
    x = ca.SX.sym("x")
    y = ca.sqrt(x)
    fun = ca.Function("f", [x], [ca.vertcat(x, y, x, -x, y * 2.0)])
    lo, hi = np.array([4.0, -1.0]), np.array([9.0, 1.0])
    for e_lo, e_hi in (
        IntervalFunction(fun).natural(lo, hi)[0],
        BoxFunction(fun).natural(lo[:, None], hi[:, None])[0],
    ):
        assert e_lo[0, 0] == 4.0 and e_hi[0, 0] == 9.0
        assert e_lo[0, 1] <= 2.0 and 3.0 <= e_hi[0, 1] and e_hi[0, 1] - e_lo[0, 1] < 1.0 + 1e-14
        assert (e_lo[0, 2], e_hi[0, 2], e_lo[0, 3], e_hi[0, 3]) == (4.0, 9.0, -9.0, -4.0)
        assert e_lo[1, 1] == -np.inf and e_hi[1, 4] == np.inf  # sqrt of [-1, 1]: NaN-flagged
        assert (e_lo[1, 0], e_hi[1, 0], e_lo[1, 3], e_hi[1, 3]) == (-1.0, 1.0, -1.0, 1.0)


def test_a_jump_of_the_value_alone_turns_the_mean_value_form_off():
    # f = (q0 <= 1) + q1: CasADi's df/dq0 is 0 and has no comparison of its own, so only the
    # value's jump shows that the mean-value form f(c) + 0 (q0 - c0) + ... does not hold
    bf = _box2(lambda x, y: (x <= 1.0) + y)
    lo, hi = np.array([[0.5, 2.0]]), np.array([[1.5, 2.0]])
    enc = bf.enclose(lo, hi)
    assert not enc.mean_value[0]
    assert enc.outputs[0][0][0, 0] <= 2.0 and 3.0 <= enc.outputs[0][1][0, 0]
    assert np.all(enc.jacobian[0][0] == -np.inf) and np.all(enc.jacobian[0][1] == np.inf)


def test_an_interval_function_takes_one_scalar_input():
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    with pytest.raises(ModelError, match="one scalar input"):
        IntervalFunction(ca.Function("f", [x, y], [x * y]))
    with pytest.raises(ModelError, match="one scalar input"):
        q = ca.SX.sym("q", 2)
        IntervalFunction(ca.Function("f", [q], [q[0] * q[1]]))


def test_the_input_may_be_nan():
    x = ca.SX.sym("x")
    fun = ca.Function("f", [x], [ca.fmax(x, 0.0)])
    for lo, hi in ((np.nan, 1.0), (0.0, np.nan)):
        for e_lo, e_hi in (
            IntervalFunction(fun).natural(np.array([lo]), np.array([hi]))[0],
            BoxFunction(fun).natural(np.array([[lo]]), np.array([[hi]]))[0],
        ):
            assert (e_lo[0, 0], e_hi[0, 0]) == (-np.inf, np.inf)


# --- BoxFunction.enclose: the mean-value form's contract, checked exactly ------------------


def _mean_value_holds(bf: BoxFunction, lo: np.ndarray, hi: np.ndarray, points) -> None:
    """For every q (Fractions) in each box: f(q) lies in the outputs, |q_j - c_j| <= radius_j,
    and where ``mean_value`` holds, f(q) in center + sum_j jacobian_j (q_j - c_j) with the
    centre c as enclose() takes it; slope_i = max |jacobian_i| there."""
    enc = bf.enclose(lo, hi)
    c = np.minimum(np.maximum(0.5 * (lo + hi), lo), hi)
    vary = list(bf.vary or ())
    for k in range(lo.shape[0]):
        for q in points(lo[k], hi[k]):
            fq = bf.fun(ca.DM([float(v) for v in q]))
            exact = EXACT_F(q)
            d = [q[j] - F(c[k, j]) for j in vary]
            for j, dj in zip(vary, d, strict=True):
                assert abs(dj) <= F(enc.radius[k, vary.index(j)])
            for i, v in enumerate(exact):
                o_lo, o_hi = enc.outputs[0][0][k, i], enc.outputs[0][1][k, i]
                assert F(o_lo) <= v <= F(o_hi), ("output", k, q, i, float(fq[i]))
                if not enc.mean_value[k]:
                    continue
                j_lo, j_hi = enc.jacobian[0][0][k, i], enc.jacobian[0][1][k, i]
                low = F(enc.center[0][0][k, i]) + sum(
                    min(F(a) * dj, F(b) * dj) for a, b, dj in zip(j_lo, j_hi, d, strict=True)
                )
                high = F(enc.center[0][1][k, i]) + sum(
                    max(F(a) * dj, F(b) * dj) for a, b, dj in zip(j_lo, j_hi, d, strict=True)
                )
                assert low <= v <= high, ("mean value", k, q, i)
                s = np.maximum(np.abs(j_lo), np.abs(j_hi))
                assert np.all(enc.slope[0][k, i] >= s)


def _quadratic(q):
    """f = (q0 (2 - q0) + q1 (3 - q1), q0^2 + q0 q1 + q1^2, 3 q0 - 2 q1): at a maximum, with a
    positive Hessian and linear; q a list of Fractions or SX."""
    return [
        q[0] * (2 - q[0]) + q[1] * (3 - q[1]),
        q[0] * q[0] + q[0] * q[1] + q[1] * q[1],
        3 * q[0] - 2 * q[1],
    ]


def EXACT_F(q):
    return _quadratic(q)


def _corners_and_inside(lo, hi):
    axes = [
        [F(a), F(b), (F(a) + F(b)) / 2, F(a) + (F(b) - F(a)) / 7]
        for a, b in zip(lo, hi, strict=True)
    ]
    return list(itertools.product(*axes))


@pytest.mark.parametrize("second", [(), (0, 1), (1,)])
def test_the_mean_value_form_holds_exactly_at_corners_and_inside(second):
    # corners are where the first-order form (linear f) and the second-order form (quadratic f,
    # constant Hessian: J_j = df/dq_j(c) + H_j (q - c) / 2 exactly) are tight, so halving a
    # radius or a rounding term, or mixing up an end, puts a corner outside
    q = ca.SX.sym("q", 2)
    bf = BoxFunction(ca.Function("f", [q], [ca.vertcat(*_quadratic([q[0], q[1]]))]), second=second)
    lo = np.array([[1.0 - 1e-3, 1.5 - 1e-3], [0.1, -0.3], [-2.0, 0.7], [0.3, 0.3]])
    hi = np.array([[1.0 + 1e-3, 1.5 + 1e-3], [0.7, 0.9], [-1.0, 0.7], [0.3, 0.3]])
    _mean_value_holds(bf, lo, hi, _corners_and_inside)
    enc = bf.enclose(lo, hi)
    assert enc.mean_value.all()
    # the point box: exact centre, zero radius
    assert np.all(enc.radius[3] == 0.0)


def test_the_second_order_slopes_are_tighter_and_still_hold():
    # on a small box the second-order slope of the quadratic at its maximum has width ~ 2 r
    # where the first-order one has ~ 4 r (the Hessian is exact); the form holds for both
    q = ca.SX.sym("q", 2)
    fun = ca.Function("f", [q], [ca.vertcat(*_quadratic([q[0], q[1]]))])
    lo, hi = np.array([[1.0 - 1e-3, 1.5 - 1e-3]]), np.array([[1.0 + 1e-3, 1.5 + 1e-3]])
    first = BoxFunction(fun).enclose(lo, hi)
    both = BoxFunction(fun, second=(0, 1)).enclose(lo, hi)
    w1 = first.jacobian[0][1] - first.jacobian[0][0]
    w2 = both.jacobian[0][1] - both.jacobian[0][0]
    assert np.all(w2[0, :2] <= 0.55 * w1[0, :2])  # the two quadratic outputs
    assert np.all(w2[0, 2] <= w1[0, 2] + 1e-12)  # linear: both exact
    assert np.all(both.slope[0] <= first.slope[0] + 1e-15)


def test_vary_takes_only_the_listed_coordinates():
    # q1 fixed (exact), q0 varying: the form is in q0 alone; the radius has one column
    q = ca.SX.sym("q", 2)
    bf = BoxFunction(
        ca.Function("f", [q], [ca.vertcat(*_quadratic([q[0], q[1]]))]), vary=(0,), second=(0,)
    )
    lo, hi = np.array([[0.9, 1.5], [-0.2, -0.7]]), np.array([[1.1, 1.5], [0.4, -0.7]])
    enc = bf.enclose(lo, hi)
    assert enc.radius.shape == (2, 1) and enc.jacobian[0][0].shape == (2, 3, 1)
    _mean_value_holds(bf, lo, hi, _corners_and_inside)


def test_no_mean_value_form_where_the_hessian_may_jump_or_a_slope_is_unbounded():
    # f = q0 |q0|-like via if_else: smooth first derivative, a jump in the second; and sqrt near 0
    # (unbounded slope): the outputs still hold exactly, the first-order form stands or the
    # natural extension is used
    q = ca.SX.sym("q", 2)
    f_jump = ca.if_else(q[0] >= 0, q[0] * q[0], -q[0] * q[0]) + q[1]
    f_sqrt = ca.sqrt(q[0]) + q[1]
    lo, hi = (
        np.array([[-0.5, 1.0], [0.0, 1.0], [0.25, 1.0]]),
        np.array([[0.5, 2.0], [1.0, 2.0], [1.0, 2.0]]),
    )
    for expr, exact in (
        (f_jump, lambda v: (v[0] * v[0] if v[0] >= 0 else -v[0] * v[0]) + v[1]),
        (f_sqrt, None),
    ):
        bf = BoxFunction(ca.Function("f", [q], [expr]), second=(0, 1))
        enc = bf.enclose(lo, hi)
        for k in range(lo.shape[0]):
            for p in _corners_and_inside(lo[k], hi[k]):
                v = float(bf.fun(ca.DM([float(x) for x in p])))
                if exact is not None:
                    ev = exact(p)
                    assert F(enc.outputs[0][0][k, 0]) <= ev <= F(enc.outputs[0][1][k, 0]), (k, p)
                elif math.isnan(v):  # sqrt of a negative number
                    assert enc.outputs[0][0][k, 0] == -np.inf and enc.outputs[0][1][k, 0] == np.inf
                else:
                    assert (
                        enc.outputs[0][0][k, 0] <= v + 1e-15
                        and v - 1e-15 <= enc.outputs[0][1][k, 0]
                    )
    # the sqrt's slope 1 / (2 sqrt(q0)) is unbounded on [0, 1]: no mean-value form there
    enc = BoxFunction(ca.Function("f", [q], [f_sqrt])).enclose(lo, hi)
    assert enc.mean_value.tolist() == [False, False, True]
    assert np.all(enc.slope[0][1] == np.inf) and np.all(enc.jacobian[0][0][1] == -np.inf)


def test_an_overflow_is_a_bound_not_a_value():
    # exp(800) and (1e200)^2 are finite reals beyond the largest float: a lower bound of +inf
    # would exclude them (and exp(2x) / exp(x) on [800, 801] became [0, 0] through inf * 0);
    # CasADi's own 0 * exp(800) is NaN, so fmax(fmin(x, 0) exp(x), -1) is -1 there
    x = ca.SX.sym("x")
    cases = [
        (ca.exp(x), (800.0, 900.0), CTX.exp),
        (x * x, (1e200, 1e201), lambda v: v * v),
        (x * 1e300, (1e10, 1e20), lambda v: v * D(1e300)),
        (-x * 1e300, (1e10, 1e20), lambda v: -v * D(1e300)),
        (x * -1e300, (1e10, 1e20), lambda v: -v * D(1e300)),
        (ca.exp(2.0 * x) / ca.exp(x), (800.0, 801.0), CTX.exp),
        (ca.sinh(x), (800.0, 900.0), lambda v: (CTX.exp(v) - CTX.exp(-v)) / 2),
        (ca.cosh(x), (-900.0, -800.0), lambda v: (CTX.exp(v) + CTX.exp(-v)) / 2),
    ]
    with decimal.localcontext(CTX), np.errstate(over="ignore", invalid="ignore"):
        for expr, (a, b), exact in cases:
            fun = ca.Function("f", [x], [expr])
            for path, (lo, hi) in {
                "scalar": IntervalFunction(fun).natural(np.array([a]), np.array([b]))[0],
                "box": BoxFunction(fun).natural(np.array([[a]]), np.array([[b]]))[0],
            }.items():
                for v in (D(a), D(b)):
                    val = exact(v)
                    assert (lo[0, 0] == -np.inf or D(lo[0, 0]) <= val) and (
                        hi[0, 0] == np.inf or val <= D(hi[0, 0])
                    ), (str(expr), path, a, b, lo[0, 0], hi[0, 0])
        fun = ca.Function("f", [x], [ca.fmax(ca.fmin(x, 0.0) * ca.exp(x), -1.0)])
        assert float(fun(800.0)) == -1.0 and float(fun(0.0)) == 0.0
        lo, hi = IntervalFunction(fun).natural(np.array([0.0]), np.array([800.0]))[0]
        assert lo[0, 0] <= -1.0 and 0.0 <= hi[0, 0]
