"""qfi_opt.interval against exact and 60-digit arithmetic: every operation's outward rounding.

For each supported CasADi operation, f(x) = op(x) or op(x, c) with an exact float constant c is
evaluated on many intervals [a, b] by IntervalFunction.natural, and the result must contain the
exact range of f on [a, b]: its values at the ends and at the extrema inside, computed in
Fractions (rational operations) or with Python's decimal module at 60 digits (exp, log and sqrt
are decimal's own; sin, cos and atan are Taylor series here, with a 110-digit pi). The ends are
drawn so that the float result rounds either way (full mantissas, ties, results that
underflow), so removing or shrinking the outward rounding (_REL, _ABS) fails a case.
"""

from __future__ import annotations

import decimal
import functools
import math
from collections.abc import Callable
from fractions import Fraction

import casadi as ca
import numpy as np
import pytest

from qfi_opt import ModelError
from qfi_opt.interval import BoxFunction, IntervalFunction, to_enclosure

D = decimal.Decimal
CTX = decimal.Context(prec=60)
#: The 60-digit references are accurate to ~1e-58 relative (far below a float's ulp).
REF_RTOL = D(10) ** -50


def slack(v: D) -> D:
    return REF_RTOL * max(D(1), abs(v))


PI = D(
    "3.14159265358979323846264338327950288419716939937510582097494459230781640628620899862803"
    "482534211706798214808651"
)


def sixty_digits(test):
    """Run a test with all decimal arithmetic at 60 digits."""

    @functools.wraps(test)
    def run(*args, **kwargs):
        with decimal.localcontext(CTX):
            return test(*args, **kwargs)

    return run


def dec(x) -> D:
    """The exact value of a float (Decimal's conversion of a float is exact)."""
    return x if isinstance(x, D) else D(float(x))


def _series(terms: Callable[[int], D], n: int = 200) -> D:
    total = D(0)
    for k in range(n):
        t = terms(k)
        total = CTX.add(total, t)
        if t == 0 or abs(t) < D(10) ** -70:
            break
    return total


def d_sin(x: D) -> D:
    k = CTX.to_integral_value(CTX.divide(x, 2 * PI))
    y = CTX.subtract(x, CTX.multiply(k, 2 * PI))
    term = [y]

    def t(i: int) -> D:
        if i > 0:
            term[0] = CTX.divide(CTX.multiply(-term[0], CTX.multiply(y, y)), (2 * i) * (2 * i + 1))
        return term[0]

    return _series(t)


def d_cos(x: D) -> D:
    return d_sin(CTX.add(x, PI / 2))


def d_atan(x: D) -> D:
    # atan(x) = 2 atan(x / (1 + sqrt(1 + x^2))), applied until |x| < 0.1, then the series
    halvings = 0
    while abs(x) >= D("0.1"):
        x = CTX.divide(x, CTX.add(1, CTX.sqrt(CTX.add(1, CTX.multiply(x, x)))))
        halvings += 1
    term = [x]

    def t(i: int) -> D:
        if i > 0:
            term[0] = CTX.multiply(-term[0], CTX.multiply(x, x))
        return CTX.divide(term[0], 2 * i + 1)

    return _series(t) * (2**halvings)


def d_exp(x: D) -> D:
    return CTX.exp(x)


def _ops():
    """name -> (expression of x, exact f on a Decimal, interior extremes on [a, b])."""
    c = 0.1  # not a binary fraction: every operation with it rounds

    def none(a, b):
        return []

    return {
        "x + c": (lambda x: x + c, lambda v: v + dec(c), none),
        "x - c": (lambda x: x - c, lambda v: v - dec(c), none),
        "c - x": (lambda x: c - x, lambda v: dec(c) - v, none),
        "c * x": (lambda x: c * x, lambda v: dec(c) * v, none),
        "x / c": (lambda x: x / c, lambda v: CTX.divide(v, dec(c)), none),
        "c / x": (lambda x: c / x, lambda v: CTX.divide(dec(c), v), none),
        "1 / x": (lambda x: 1 / x, lambda v: CTX.divide(1, v), none),
        "2 x": (lambda x: 2 * x, lambda v: 2 * v, none),
        "-x": (lambda x: -x, lambda v: -v, none),
        "x^2": (lambda x: x**2, lambda v: v * v, lambda a, b: [D(0)] if a <= 0 <= b else []),
        "x^3": (lambda x: x**3, lambda v: v * v * v, none),
        "x^-2": (lambda x: x**-2, lambda v: CTX.divide(1, v * v), none),
        "fmin(x, c)": (lambda x: ca.fmin(x, c), lambda v: min(v, dec(c)), none),
        "fmax(x, c)": (lambda x: ca.fmax(x, c), lambda v: max(v, dec(c)), none),
        "|x|": (lambda x: ca.fabs(x), lambda v: abs(v), lambda a, b: [D(0)] if a <= 0 <= b else []),
        "sqrt": (lambda x: ca.sqrt(x), lambda v: CTX.sqrt(v), none),
        "exp": (lambda x: ca.exp(x), d_exp, none),
        "log": (lambda x: ca.log(x), lambda v: CTX.ln(v), none),
        "sinh": (lambda x: ca.sinh(x), lambda v: (d_exp(v) - d_exp(-v)) / 2, none),
        "cosh": (
            lambda x: ca.cosh(x),
            lambda v: (d_exp(v) + d_exp(-v)) / 2,
            lambda a, b: [D(1)] if a <= 0 <= b else [],
        ),
        "tanh": (
            lambda x: ca.tanh(x),
            lambda v: CTX.divide(d_exp(2 * v) - 1, d_exp(2 * v) + 1),
            none,
        ),
        "atan": (lambda x: ca.atan(x), d_atan, none),
        "sin": (lambda x: ca.sin(x), d_sin, None),
        "cos": (lambda x: ca.cos(x), d_cos, None),
        "tan": (lambda x: ca.tan(x), lambda v: CTX.divide(d_sin(v), d_cos(v)), None),
        "x^x": (lambda x: x**x, lambda v: d_exp(v * CTX.ln(v)), None),
    }


OPS = _ops()
#: where each operation is defined and finite (the interval ends are drawn inside); the
#: operations with a pole get both of its sides
DOMAIN = {
    "c / x": [(0.01, 50.0), (-50.0, -0.01)],
    "1 / x": [(0.01, 50.0), (-50.0, -0.01)],
    "x^-2": [(0.01, 50.0), (-50.0, -0.01)],
    "sqrt": [(0.0, 50.0)],
    "log": [(1e-3, 50.0)],
    "exp": [(-30.0, 30.0)],
    "sinh": [(-30.0, 30.0)],
    "cosh": [(-30.0, 30.0)],
    "x^x": [(0.05, 20.0)],
    "tan": [(-1.5, 1.5)],
}


def three_ways(fun: ca.Function, lo: np.ndarray, hi: np.ndarray) -> dict[str, tuple]:
    """Output 0 on [lo_k, hi_k] by the scalar path, by a box of one coordinate (its own copy of
    the instruction walk) and by the box's mean-value form: each must enclose on its own. (The
    mean-value form is left out where the derivative uses an operation interval evaluation does
    not support, e.g. sign for |x|: enclose() then raises ModelError, refusing.)"""
    box = BoxFunction(fun)
    out = {
        "scalar": IntervalFunction(fun).natural(lo, hi)[0],
        "box": box.natural(lo[:, None], hi[:, None])[0],
    }
    try:
        out["mean value"] = box.enclose(lo[:, None], hi[:, None]).outputs[0]
    except ModelError:
        pass
    return out


def endpoints(rng: np.random.Generator, lo: float, hi: float, count: int):
    """Random intervals [a, b] in [lo, hi]: wide and narrow (down to 0 width), full mantissas."""
    out = []
    for k in range(count):
        a = float(rng.uniform(lo, hi))
        width = (hi - lo) * 10.0 ** float(rng.uniform(-15, 0)) if k % 5 else 0.0
        b = min(hi, a + width)
        out.append((a, b))
    return np.array(out)


def periodic_extremes(name: str, a: D, b: D) -> list[D]:
    """Values of sin, cos at the extrema inside [a, b] (exact positions k pi / 2)."""
    vals = []
    shift = D(0) if name == "sin" else PI / 2
    k0 = int(CTX.to_integral_value(CTX.divide(a + shift, PI / 2))) - 1
    k = k0
    while True:
        x = k * PI / 2 - shift
        if x > b:
            break
        if x >= a and k % 2:
            vals.append(D(1) if k % 4 == 1 else D(-1))
        k += 1
    return vals


@pytest.mark.parametrize("name", list(OPS))
@sixty_digits
def test_every_operation_encloses_its_exact_range(name):
    build, f, extremes = OPS[name]
    x = ca.SX.sym("x")
    fn = IntervalFunction(ca.Function("f", [x], [build(x)]))
    rng = np.random.default_rng(abs(hash(name)) % 2**32)
    domains = DOMAIN.get(name, [(-40.0, 40.0)])
    ends = np.vstack([endpoints(rng, lo, hi, 150 // len(domains)) for lo, hi in domains])
    if domains[0][0] == 0.0:  # an end exactly at the domain's edge
        ends = np.vstack([ends, [[0.0, 0.0], [0.0, 1e-300], [0.0, 2.0]]])
    paths = three_ways(fn.fun, ends[:, 0], ends[:, 1])
    for k, (a, b) in enumerate(ends):
        da, db = dec(a), dec(b)
        values = [f(da), f(db)]
        if extremes is not None:
            values += extremes(da, db)
        elif name in ("sin", "cos"):
            values += periodic_extremes(name, da, db)
        for path, (lo, hi) in paths.items():
            for v in values:
                assert dec(lo[k, 0]) <= v + slack(v) and v - slack(v) <= dec(hi[k, 0]), (
                    name,
                    path,
                    a,
                    b,
                    v,
                )


def test_results_that_underflow_are_enclosed():
    # c x with c x ~ 1e-320 (subnormal): the float product's relative error is huge, so only
    # the absolute outward rounding covers it
    x = ca.SX.sym("x")
    for c in (1e-120, 3.3e-121):
        fn = IntervalFunction(ca.Function("f", [x], [c * x]))
        a = np.array([1e-200, 3e-201, 7.7e-203, -1e-200])
        lo, hi = fn.natural(a, a)[0]
        for k, v in enumerate(a):
            exact = Fraction(c) * Fraction(v)
            assert Fraction(lo[k, 0]) <= exact <= Fraction(hi[k, 0]), (c, v)


def test_sums_at_ties_are_enclosed():
    # 1 + 2^-53 is a tie (rounds to 1): both ends of [a, a] + c need the outward rounding
    x = ca.SX.sym("x")
    for c, a in ((2.0**-53, 1.0), (-(2.0**-54), 1.0), (2.0**-53 * 3, 1.0), (1e-17, 1.0)):
        fn = IntervalFunction(ca.Function("f", [x], [x + c]))
        lo, hi = fn.natural(np.array([a]), np.array([a]))[0]
        exact = Fraction(a) + Fraction(c)
        assert Fraction(lo[0, 0]) <= exact <= Fraction(hi[0, 0])


@pytest.mark.parametrize("k", [0, 1, 7, 1000, 123456])
@sixty_digits
def test_sin_and_cos_near_their_extrema(k):
    # intervals that end within an ulp of an extremum k pi + pi / 2 (sin) or k pi (cos): the
    # extremum's value must be in the range
    x = ca.SX.sym("x")
    for name, offset in (("sin", PI / 2), ("cos", D(0))):
        fn = IntervalFunction(ca.Function("f", [x], [OPS[name][0](x)]))
        peak = float(offset + k * PI)
        for a, b in ((peak, peak + 1e-3), (peak - 1e-3, peak), (np.nextafter(peak, 0), peak)):
            lo, hi = fn.natural(np.array([a]), np.array([b]))[0]
            values = [OPS[name][1](dec(a)), OPS[name][1](dec(b))]
            values += periodic_extremes(name, dec(a), dec(b))
            for v in values:
                assert dec(lo[0, 0]) <= v + slack(v) and v - slack(v) <= dec(hi[0, 0]), (name, a, b)


def test_comparisons_and_jumps_in_exact_arithmetic():
    # f = (x <= c) and if_else(x > c, x, 0): on [a, b] the comparison may switch exactly when
    # c lies in [a, b] (decided in Fractions); may_jump must say so, and the range must hold
    x = ca.SX.sym("x")
    c = 0.3
    fns = {
        "le": IntervalFunction(ca.Function("f", [x], [x <= c])),
        "if": IntervalFunction(ca.Function("f", [x], [ca.if_else(x > c, x, 0)])),
    }
    rng = np.random.default_rng(5)
    ends = endpoints(rng, 0.29, 0.31, 100)
    ends = np.vstack([ends, [[c, c], [np.nextafter(c, 0), c], [c, np.nextafter(c, 1)]]])
    for key, fn in fns.items():
        jumps = fn.may_jump(ends[:, 0], ends[:, 1])
        lo, hi = fn.natural(ends[:, 0], ends[:, 1])[0]
        for k, (a, b) in enumerate(ends):
            fa, fb, fc = Fraction(a), Fraction(b), Fraction(c)
            switches = fa <= fc < fb  # some x in [a, b] on each side of the comparison
            if switches:
                assert jumps[k], (key, a, b)
            vals = (
                [int(fa <= fc), int(fb <= fc)]
                if key == "le"
                else [fa if fa > fc else 0, fb if fb > fc else 0]
            )
            for v in vals:
                assert Fraction(lo[k, 0]) <= v <= Fraction(hi[k, 0]), (key, a, b)


def test_to_enclosure_contains_the_interval_exactly():
    rng = np.random.default_rng(6)
    lo = rng.normal(size=400) * 10.0 ** rng.integers(-300, 300, size=400)
    width = np.abs(rng.normal(size=400)) * 10.0 ** rng.integers(-20, 1, size=400) * np.abs(lo)
    hi = lo + width
    ties = np.array([1.0, 1.0 + 2.0**-52, -1.0, 3.0])
    # intervals across 0: the midpoint is ~0, so only the radius's own rounding covers hi
    across = np.array([-1.0, -3.0, -(1.0 + 2.0**-52), -0.7])
    lo = np.concatenate([lo, ties, [1e-310, -5e-324], across])
    hi = np.concatenate(
        [
            hi,
            ties + np.array([2.0**-52, 2.0**-51, 2.0**-52, 0.0]),
            [3e-310, 0.0],
            [1.0 + 2.0**-52, 3.0 + 2.0**-51, 1.0 + 2.0**-51, 0.7 + 2.0**-53],
        ]
    )
    enc = to_enclosure(lo[:, None], hi[:, None])
    for k in range(lo.size):
        m, r = Fraction(enc.mid[k, 0]), Fraction(enc.rad[k, 0])
        assert m - r <= Fraction(lo[k]) and Fraction(hi[k]) <= m + r, (lo[k], hi[k])


def test_the_enclosure_is_not_wider_than_the_rounding_needs():
    # no false refusals downstream: on a narrow interval the result is within a few ulps
    x = ca.SX.sym("x")
    fn = IntervalFunction(ca.Function("f", [x], [ca.exp(x) + 0.1 * x]))
    a = np.array([0.5, 1.0, 2.0])
    lo, hi = fn.natural(a, a)[0]
    val = np.exp(a) + 0.1 * a
    assert np.all(hi[:, 0] - lo[:, 0] <= 64 * np.spacing(val))
    assert math.isfinite(float(lo.min()))


@sixty_digits
def test_extrema_of_sin_and_cos_at_large_arguments_are_not_missed():
    # near x = -1e10 the float quotient (x - pi/2) / 2 pi that locates sin's peaks is off by
    # ~1e-7 (fl(2 pi) < 2 pi), so a peak up to ~1e-6 before b is computed to lie after it, and
    # sin(b) there is below 1 by more than the outward rounding covers (375 of 3000 such peaks):
    # an interval [b - 1, b] that ends just past an exact peak must still reach 1 (and -1 for
    # the troughs, and the same for cos)
    rows = []
    for name, offset in (("sin", PI / 2), ("cos", D(0))):
        for sign in (1, -1):
            k0 = -int(D(10) ** 10 / (2 * PI))
            for k in range(k0, k0 + 1000):
                p = offset + (2 * k + (0 if sign == 1 else 1)) * PI  # a peak, or a trough
                b = float(p)
                if dec(b) < p:
                    b = float(np.nextafter(b, np.inf))
                rows.append((name, sign, b - 1.0, b))
    x = ca.SX.sym("x")
    for name in ("sin", "cos"):
        fn = IntervalFunction(ca.Function("f", [x], [OPS[name][0](x)]))
        sel = [r for r in rows if r[0] == name]
        lo, hi = fn.natural(np.array([r[2] for r in sel]), np.array([r[3] for r in sel]))[0]
        for i, (_, sign, a, b) in enumerate(sel):
            if sign == 1:
                assert hi[i, 0] == 1.0, (name, a, b, hi[i, 0])
            else:
                assert lo[i, 0] == -1.0, (name, a, b, lo[i, 0])


def test_to_enclosure_of_an_unbounded_entry_is_refused_by_the_verifiers():
    # an infinite end has no midpoint-radius form: the entry becomes NaN (no warning), and no
    # bound is proven from it
    from qfi_opt.verify import is_positive_definite, norm2_upper

    inf = math.inf
    for lo, hi in ((-inf, 1.0), (0.0, inf), (-inf, inf)):
        with np.errstate(all="raise"):
            enc = to_enclosure(
                np.array([[[lo, 0.0], [0.0, 1.0]]]), np.array([[[hi, 0.0], [0.0, 1.0]]])
            )
        assert not np.isfinite(enc.rad[0, 0, 0])
        with np.errstate(invalid="ignore"):  # the verifiers' own NaN arithmetic
            assert not np.isfinite(norm2_upper(enc)).any()
            assert not is_positive_definite(enc).any()
