"""Interval evaluation of CasADi SX functions of one scalar parameter, for certificates that hold
between grid points.

:class:`IntervalFunction` walks the instructions of an SX ``casadi.Function`` and evaluates them
in interval arithmetic on a stack of intervals [lo, hi], rounding every bound outward, so the
result encloses every value the function takes on each interval. The enclosure is tightened by
the mean-value form f(X) in f(c) + f'(X) (X - c), with f' the CasADi derivative (by the caller,
:mod:`qfi_opt.schedule`), which is valid only where f is continuous: :meth:`IntervalFunction.may_jump`
flags intervals on which a comparison of f may switch. A value that may be NaN in CasADi's own
evaluation (e.g. sqrt of a negative number) makes every output that depends on it [-inf, inf].

Supported operations: + - * /, negation, powers, sqrt, exp, log, sin, cos, tan, atan, tanh,
sinh, cosh, abs, min, max, 1/x, the comparisons <= and < and if-else-zero (as CasADi's
derivatives of min and max use them), and constants; anything else raises ModelError (the model
then cannot be certified between grid points, which the schedule reports).

:class:`BoxFunction` does the same for an SX function of one vector input q on boxes (several
parameters at once, :mod:`qfi_opt.robust`), with the mean-value form
f(X) in f(c) + sum_j df/dq_j(X) (X_j - c_j) over the coordinates that vary, used only where no
comparison may switch on the box; the one-parameter path above is kept as it is.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .errors import ModelError
from .verify import Enclosure

__all__ = ["BoxEnclosure", "BoxFunction", "IntervalFunction", "to_enclosure"]

Array = NDArray[np.float64]

_REL = 4.0 * 2.0**-52  # outward rounding: a few ulps, covers libm's error on transcendentals
_ABS = 1e-300
_U = 2.0**-53
_MAX = float(np.finfo(np.float64).max)


def _sum_in_order(terms: Array, axis: int) -> Array:
    """The sum of ``terms`` along ``axis``, added one after another in index order.

    The mean-value radii below take their rounding factor from the error bound of this order:
    each addition of nonnegative numbers rounds to (a + b)(1 + d) with |d| <= u, so the float
    sum of n terms is at least (1 - u)^(n - 1) times the exact one. numpy's ``sum`` chooses its
    order by memory layout (pairwise along a contiguous axis, which loses far less), so the
    order is fixed here: the bound is then the code's own, and its worst case (every term
    after the first lost to rounding) can be built and tested.
    """
    terms = np.moveaxis(terms, axis, 0)
    total = np.zeros(terms.shape[1:])
    for term in terms:
        total = total + term
    return total


def _out(lo: Array, hi: Array) -> tuple[Array, Array]:
    """[lo, hi] rounded outward. A lower bound of +inf (or an upper one of -inf) is an overflow
    of a finite value (exp(800), 1e200 * 1e200): it becomes the largest float, a true bound."""
    lo = np.where(np.isfinite(lo), lo - (np.abs(lo) * _REL + _ABS), lo)
    hi = np.where(np.isfinite(hi), hi + (np.abs(hi) * _REL + _ABS), hi)
    lo = np.where(lo == np.inf, _MAX, lo)
    hi = np.where(hi == -np.inf, -_MAX, hi)
    bad = np.isnan(lo) | np.isnan(hi)
    return np.where(bad, -np.inf, lo), np.where(bad, np.inf, hi)


def _mul(a: Array, b: Array, c: Array, d: Array) -> tuple[Array, Array]:
    with np.errstate(invalid="ignore"):
        p = np.stack([a * c, a * d, b * c, b * d])
    p = np.where(np.isnan(p), 0.0, p)  # 0 * inf: the product of an exact 0 is 0
    return _out(p.min(axis=0), p.max(axis=0))


def _inv(a: Array, b: Array) -> tuple[Array, Array]:
    zero = (a <= 0) & (b >= 0)
    with np.errstate(divide="ignore"):
        lo, hi = 1.0 / b, 1.0 / a
    return _out(np.where(zero, -np.inf, lo), np.where(zero, np.inf, hi))


def _monotone(fun: Callable[[Array], Array], a: Array, b: Array) -> tuple[Array, Array]:
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        return _out(fun(a), fun(b))


def _sq(a: Array, b: Array) -> tuple[Array, Array]:
    lo = np.where((a <= 0) & (b >= 0), 0.0, np.minimum(a * a, b * b))
    return _out(lo, np.maximum(a * a, b * b))


def _intpow(a: Array, b: Array, k: int) -> tuple[Array, Array]:
    if k == 0:
        return np.ones_like(a), np.ones_like(a)
    if k < 0:
        lo, hi = _intpow(a, b, -k)
        return _inv(lo, hi)
    if k % 2:
        return _out(a**k, b**k)
    lo = np.where((a <= 0) & (b >= 0), 0.0, np.minimum(np.abs(a), np.abs(b)) ** k)
    return _out(lo, np.maximum(np.abs(a), np.abs(b)) ** k)


def _may_contain(a: Array, b: Array, offset: float, period: float) -> NDArray[np.bool_]:
    """True where a point offset + k period (k an integer) may lie in [a, b] (conservative).

    ``offset`` and ``period`` are the float values of exact reals (pi / 2, 2 pi, ...), each within
    a few ulps. The quotients q = (x - offset) / period are then within 4 u (|q| + (|offset| + 1)
    / period) of the exact ones (the offset's and period's errors, the subtraction's and the
    division's rounding); eps is twice that, so an integer in [q_a - eps, q_b + eps] is reported
    whenever one lies in the exact range. (A plain float test ``offset + period k <= b`` misses
    extrema and poles within rounding distance of an endpoint, e.g. the pole of tan at pi / 2 in
    [np.pi / 2, 2], since np.pi / 2 < pi / 2.)
    """
    with np.errstate(invalid="ignore", over="ignore"):
        qa = (a - offset) / period
        qb = (b - offset) / period
        slack = (abs(offset) + 1.0) / period
        ea = 8.0 * _U * (np.abs(qa) + slack)
        eb = 8.0 * _U * (np.abs(qb) + slack)
        hit = np.floor(qb + eb) >= np.ceil(qa - ea)
    return np.asarray(hit | ~np.isfinite(qa) | ~np.isfinite(qb))


def _periodic(
    fun: Callable[[Array], Array], a: Array, b: Array, peak: float
) -> tuple[Array, Array]:
    """Range of sin (peak = pi/2) or cos (peak = 0) on [a, b]."""
    fa, fb = fun(a), fun(b)
    lo, hi = np.minimum(fa, fb), np.maximum(fa, fb)
    two_pi = 2.0 * np.pi
    has_max = _may_contain(a, b, peak, two_pi)  # a peak peak + 2 pi k inside [a, b]
    has_min = _may_contain(a, b, peak + np.pi, two_pi)
    wide = (b - a) >= two_pi
    hi = np.where(has_max | wide, 1.0, hi)
    lo = np.where(has_min | wide, -1.0, lo)
    lo, hi = _out(lo, hi)
    return np.maximum(lo, -1.0), np.minimum(hi, 1.0)


_UNARY: dict[int, Callable[[Array, Array], tuple[Array, Array]]] = {
    ca.OP_NEG: lambda a, b: (-b, -a),
    ca.OP_SQ: _sq,
    ca.OP_TWICE: lambda a, b: (2.0 * a, 2.0 * b),
    ca.OP_INV: _inv,
    ca.OP_EXP: lambda a, b: _monotone(np.exp, a, b),
    ca.OP_LOG: lambda a, b: _monotone(np.log, np.where(a > 0, a, np.nan), b),
    ca.OP_SQRT: lambda a, b: _monotone(np.sqrt, np.where(a >= 0, a, np.nan), b),
    ca.OP_SIN: lambda a, b: _periodic(np.sin, a, b, np.pi / 2),
    ca.OP_COS: lambda a, b: _periodic(np.cos, a, b, 0.0),
    ca.OP_ATAN: lambda a, b: _monotone(np.arctan, a, b),
    ca.OP_TANH: lambda a, b: _monotone(np.tanh, a, b),
    ca.OP_SINH: lambda a, b: _monotone(np.sinh, a, b),
    ca.OP_FABS: lambda a, b: (
        np.where((a <= 0) & (b >= 0), 0.0, np.minimum(np.abs(a), np.abs(b))),
        np.maximum(np.abs(a), np.abs(b)),
    ),
    ca.OP_COSH: lambda a, b: _out(
        np.where((a <= 0) & (b >= 0), 1.0, np.minimum(np.cosh(a), np.cosh(b))),
        np.maximum(np.cosh(a), np.cosh(b)),
    ),
}


def _tan(a: Array, b: Array) -> tuple[Array, Array]:
    pole = _may_contain(a, b, np.pi / 2, np.pi)
    lo, hi = _monotone(np.tan, a, b)
    pole |= ~(lo <= hi)  # a pole missed by rounding would show as an inverted range
    return np.where(pole, -np.inf, lo), np.where(pole, np.inf, hi)


_UNARY[ca.OP_TAN] = _tan


def _not(a: Array, b: Array) -> tuple[Array, Array]:
    """Logical not (ca.if_else builds it): 1 on [0, 0], 0 on a range without 0, else [0, 1]."""
    zero = (a == 0.0) & (b == 0.0)
    has_zero = (a <= 0.0) & (b >= 0.0)
    return np.where(zero, 1.0, 0.0), np.where(has_zero, 1.0, 0.0)


_UNARY[ca.OP_NOT] = _not


def _check_binary(op: int, ins: Any) -> None:
    """An operation outside the tables must have two operands (else it is not supported)."""
    if len(ins) < 2:
        raise ModelError(f"interval evaluation does not support the CasADi operation {op}")


def _binary(op: int, a: Array, b: Array, c: Array, d: Array) -> tuple[Array, Array]:
    if op == ca.OP_ADD:
        return _out(a + c, b + d)
    if op == ca.OP_SUB:
        return _out(a - d, b - c)
    if op == ca.OP_MUL:
        return _mul(a, b, c, d)
    if op == ca.OP_DIV:
        lo, hi = _inv(c, d)
        return _mul(a, b, lo, hi)
    if op == ca.OP_FMIN:
        return np.minimum(a, c), np.minimum(b, d)
    if op == ca.OP_FMAX:
        return np.maximum(a, c), np.maximum(b, d)
    if op in (ca.OP_LE, ca.OP_LT):  # an indicator in {0, 1}
        true = (b <= c) if op == ca.OP_LE else (b < c)
        false = (a > d) if op == ca.OP_LE else (a >= d)
        return np.where(true, 1.0, 0.0), np.where(false, 0.0, 1.0)
    if op == ca.OP_IF_ELSE_ZERO:  # c ? x : 0 with c in [a, b], x in [c, d] (names shifted)
        never = (a == 0.0) & (b == 0.0)
        always = (a > 0.0) | (b < 0.0)
        lo = np.where(never, 0.0, np.where(always, c, np.minimum(c, 0.0)))
        hi = np.where(never, 0.0, np.where(always, d, np.maximum(d, 0.0)))
        return lo, hi
    if op in (ca.OP_POW, ca.OP_CONSTPOW):
        exact_int = (c == d) & (np.round(c) == c) & (np.abs(c) < 64)
        if np.all(exact_int):
            out_lo, out_hi = np.empty_like(a), np.empty_like(a)
            for k in np.unique(c):
                sel = c == k
                lo, hi = _intpow(a[sel], b[sel], int(k))
                out_lo[sel], out_hi[sel] = lo, hi
            return out_lo, out_hi
        # x^y = exp(y log x), x > 0
        la, lb = _UNARY[ca.OP_LOG](a, b)
        pl, ph = _mul(la, lb, c, d)
        return _monotone(np.exp, pl, ph)
    raise ModelError(f"interval evaluation does not support the CasADi operation {op}")


def _unbounded(a: Array, b: Array) -> NDArray[np.bool_]:
    """Where [a, b] has an infinite end (a value there may be inf in CasADi's evaluation)."""
    return np.asarray(~(np.isfinite(a) & np.isfinite(b)))


def _may_be_nan(op: int, a: Array, b: Array, c: Array, d: Array) -> NDArray[np.bool_]:
    """Where the operation may produce NaN (or an infinity that later gives NaN) from operands
    in [a, b] (and [c, d] for binary ones): outside the domain of sqrt, log and real powers,
    1/x or y/x for an x interval containing 0, and inf - inf, 0 * inf, inf / inf or sin, cos,
    tan of inf where the operands' intervals have an infinite end (an overflow: CasADi's 0 * exp(800) and
    sin(exp(800)) are NaN)."""
    with np.errstate(invalid="ignore"):
        if op == ca.OP_SQRT:
            return np.asarray(a < 0)
        if op == ca.OP_LOG:
            return np.asarray(a <= 0)
        if op in (ca.OP_SIN, ca.OP_COS, ca.OP_TAN):  # sin(inf) is NaN (exp(800) = inf)
            return _unbounded(a, b)
        if op in (ca.OP_ADD, ca.OP_SUB):  # inf - inf
            return _unbounded(a, b) & _unbounded(c, d)
        if op == ca.OP_INV:
            return np.asarray((a <= 0) & (b >= 0))
        if op == ca.OP_DIV:  # y / 0, and inf / inf (an overflow in each operand)
            return np.asarray(((c <= 0) & (d >= 0)) | (_unbounded(a, b) & _unbounded(c, d)))
        if op == ca.OP_MUL:  # 0 * inf: an operand that may be 0 times one that may overflow
            return np.asarray(
                ((a <= 0) & (b >= 0) & _unbounded(c, d)) | ((c <= 0) & (d >= 0) & _unbounded(a, b))
            )
        if op in (ca.OP_POW, ca.OP_CONSTPOW):
            exact_int = (c == d) & (np.round(c) == c) & (np.abs(c) < 64)
            if np.all(exact_int):  # the integer powers of _binary: 1/0 only for k < 0
                return np.asarray((c < 0) & (a <= 0) & (b >= 0))
            return np.asarray(a <= 0)  # exp(y log x) needs x > 0
    return np.zeros(np.shape(a), dtype=bool)


@dataclass(frozen=True, eq=False)
class IntervalFunction:
    """A CasADi SX function of one scalar input, evaluated on intervals.

    ``fun(s) -> [outputs]`` with dense outputs; ``jac`` is the same function's derivative.
    """

    fun: ca.Function

    def __post_init__(self) -> None:
        if self.fun.n_in() != 1 or self.fun.nnz_in(0) != 1:
            raise ModelError("an interval function takes exactly one scalar input")
        if not self.fun.is_a("SXFunction"):
            raise ModelError("interval evaluation needs an SX function (expand the model)")

    def natural(self, lo: Array, hi: Array) -> list[tuple[Array, Array]]:
        """The natural interval extension on each [lo_k, hi_k]: per output (lo, hi) of shape (K, nnz).

        Every value is tracked together with whether it may be NaN in CasADi's own evaluation
        (sqrt or log of a negative number, a power of a negative base, a division by zero, a NaN
        constant). Such a value cannot be enclosed by real bounds: later operations can turn NaN
        into any number (fmax(NaN, x) = x, NaN <= y is 0), so every output that depends on one is
        [-inf, inf] on that interval.
        """
        return self._run(lo, hi)[0]

    def may_jump(self, lo: Array, hi: Array) -> NDArray[np.bool_]:
        """True where the function may be discontinuous on [lo_k, hi_k]: a comparison (<=, <) or
        an if-else-zero condition of it is not decided on the whole interval.

        CasADi differentiates a comparison as 0, so the mean-value form f(c) + f'(X) (X - c) is
        wrong across a jump (f = 3 (v > 5) has f' = 0); it is valid only where this is False.
        """
        return self._run(lo, hi)[1]

    def _run(self, lo: Array, hi: Array) -> tuple[list[tuple[Array, Array]], NDArray[np.bool_]]:
        f = self.fun
        lo = np.atleast_1d(np.asarray(lo, dtype=np.float64))
        hi = np.atleast_1d(np.asarray(hi, dtype=np.float64))
        work_lo: dict[int, Array] = {}
        work_hi: dict[int, Array] = {}
        work_nan: dict[int, NDArray[np.bool_]] = {}
        jumps = np.zeros(lo.shape, dtype=bool)
        outs = [
            (np.zeros((lo.size, f.nnz_out(i))), np.zeros((lo.size, f.nnz_out(i))))
            for i in range(f.n_out())
        ]
        for k in range(f.n_instructions()):
            op = f.instruction_id(k)
            ins = f.instruction_input(k)
            res = f.instruction_output(k)
            if op == ca.OP_CONST:
                const = float(f.instruction_constant(k))
                work_lo[res[0]] = np.full(lo.shape, const)
                work_hi[res[0]] = np.full(lo.shape, const)
                work_nan[res[0]] = np.full(lo.shape, math.isnan(const))
            elif op == ca.OP_INPUT:
                work_lo[res[0]], work_hi[res[0]] = lo, hi
                work_nan[res[0]] = np.isnan(lo) | np.isnan(hi)
            elif op == ca.OP_OUTPUT:
                o_lo, o_hi = outs[res[0]]
                nan = work_nan[ins[0]]
                o_lo[:, res[1]] = np.where(nan, -np.inf, work_lo[ins[0]])
                o_hi[:, res[1]] = np.where(nan, np.inf, work_hi[ins[0]])
            elif op == ca.OP_ASSIGN:
                work_lo[res[0]], work_hi[res[0]] = work_lo[ins[0]], work_hi[ins[0]]
                work_nan[res[0]] = work_nan[ins[0]]
            elif op in _UNARY:
                a, b = work_lo[ins[0]], work_hi[ins[0]]
                work_nan[res[0]] = work_nan[ins[0]] | _may_be_nan(op, a, b, a, b)
                work_lo[res[0]], work_hi[res[0]] = _UNARY[op](a, b)
                if op == ca.OP_NOT:  # an undecided indicator may switch inside
                    jumps |= (work_lo[res[0]] != work_hi[res[0]]) | work_nan[res[0]]
            else:
                _check_binary(op, ins)
                a, b = work_lo[ins[0]], work_hi[ins[0]]
                c, d = work_lo[ins[1]], work_hi[ins[1]]
                nan = work_nan[ins[0]] | work_nan[ins[1]] | _may_be_nan(op, a, b, c, d)
                work_nan[res[0]] = nan
                r_lo, r_hi = _binary(op, a, b, c, d)
                work_lo[res[0]], work_hi[res[0]] = r_lo, r_hi
                if op in (ca.OP_LE, ca.OP_LT):  # an undecided indicator may switch inside
                    jumps |= (r_lo != r_hi) | nan
                elif op == ca.OP_IF_ELSE_ZERO:
                    decided = ((a == 0.0) & (b == 0.0)) | (a > 0.0) | (b < 0.0)
                    jumps |= ~decided | work_nan[ins[0]]
        return outs, jumps


def to_enclosure(lo: Array, hi: Array) -> Enclosure:
    """Midpoint-radius form of an interval matrix (radius rounded up; an entry with an infinite
    end becomes NaN, which no verifier accepts)."""
    with np.errstate(invalid="ignore"):
        mid = 0.5 * (lo + hi)
        rad = np.maximum(hi - mid, mid - lo)
        rad = rad * (1.0 + 4.0 * 2.0**-52) + 2.0**-52 * np.abs(mid) + 1e-300
    return Enclosure(mid, rad)


# --- boxes: functions of a vector input ------------------------------------------------------
# The one-parameter path above (IntervalFunction) is kept as it is; the walk below is its
# generalisation to one dense vector input q of d entries, evaluated on boxes [lo, hi] (K, d).


def _walk_box(
    f: ca.Function, lo: Array, hi: Array
) -> tuple[list[tuple[Array, Array]], NDArray[np.bool_]]:
    """The natural interval extension of ``f`` on each box [lo_k, hi_k] (rows of (K, d) arrays)
    and where a comparison may switch inside it: the instruction walk of
    :meth:`IntervalFunction.natural`, with OP_INPUT reading entry ``i1`` of the input vector."""
    K = lo.shape[0]
    work_lo: dict[int, Array] = {}
    work_hi: dict[int, Array] = {}
    work_nan: dict[int, NDArray[np.bool_]] = {}
    jumps = np.zeros(K, dtype=bool)
    outs = [(np.zeros((K, f.nnz_out(i))), np.zeros((K, f.nnz_out(i)))) for i in range(f.n_out())]
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        ins = f.instruction_input(k)
        res = f.instruction_output(k)
        if op == ca.OP_CONST:
            const = float(f.instruction_constant(k))
            work_lo[res[0]] = np.full(K, const)
            work_hi[res[0]] = np.full(K, const)
            work_nan[res[0]] = np.full(K, math.isnan(const))
        elif op == ca.OP_INPUT:
            a, b = lo[:, ins[1]].copy(), hi[:, ins[1]].copy()
            work_lo[res[0]], work_hi[res[0]] = a, b
            work_nan[res[0]] = np.isnan(a) | np.isnan(b)
        elif op == ca.OP_OUTPUT:
            o_lo, o_hi = outs[res[0]]
            nan = work_nan[ins[0]]
            o_lo[:, res[1]] = np.where(nan, -np.inf, work_lo[ins[0]])
            o_hi[:, res[1]] = np.where(nan, np.inf, work_hi[ins[0]])
        elif op == ca.OP_ASSIGN:
            work_lo[res[0]], work_hi[res[0]] = work_lo[ins[0]], work_hi[ins[0]]
            work_nan[res[0]] = work_nan[ins[0]]
        elif op in _UNARY:
            a, b = work_lo[ins[0]], work_hi[ins[0]]
            work_nan[res[0]] = work_nan[ins[0]] | _may_be_nan(op, a, b, a, b)
            work_lo[res[0]], work_hi[res[0]] = _UNARY[op](a, b)
            if op == ca.OP_NOT:
                jumps |= (work_lo[res[0]] != work_hi[res[0]]) | work_nan[res[0]]
        else:
            _check_binary(op, ins)
            a, b = work_lo[ins[0]], work_hi[ins[0]]
            c, d = work_lo[ins[1]], work_hi[ins[1]]
            nan = work_nan[ins[0]] | work_nan[ins[1]] | _may_be_nan(op, a, b, c, d)
            work_nan[res[0]] = nan
            work_lo[res[0]], work_hi[res[0]] = _binary(op, a, b, c, d)
            if op in (ca.OP_LE, ca.OP_LT):
                jumps |= (work_lo[res[0]] != work_hi[res[0]]) | nan
            elif op == ca.OP_IF_ELSE_ZERO:
                decided = ((a == 0.0) & (b == 0.0)) | (a > 0.0) | (b < 0.0)
                jumps |= ~decided | work_nan[ins[0]]
    return outs, jumps


def _check_sx_vector(fun: ca.Function) -> int:
    """The length d of the one dense column input of an SX function (ModelError otherwise)."""
    if fun.n_in() != 1 or fun.size2_in(0) != 1 or fun.nnz_in(0) != fun.size1_in(0):
        raise ModelError("a box function takes exactly one dense column vector input")
    if not fun.is_a("SXFunction"):
        raise ModelError("interval evaluation needs an SX function (expand the model)")
    return int(fun.nnz_in(0))


def _intersect_slopes(
    j_lo: Array, j_hi: Array, second: tuple[Array, Array], cols: list[int]
) -> tuple[Array, Array]:
    """The first-order slopes (K, nnz, nv) intersected, in columns ``cols``, with the
    second-order ones (K, nnz, len(cols)): both enclose the same mean-value slope."""
    s_lo, s_hi = second
    j_lo, j_hi = j_lo.copy(), j_hi.copy()
    j_lo[:, :, cols] = np.maximum(j_lo[:, :, cols], s_lo)
    j_hi[:, :, cols] = np.minimum(j_hi[:, :, cols], s_hi)
    return j_lo, j_hi


@dataclass(frozen=True)
class BoxEnclosure:
    """Enclosures of a box function's outputs on K boxes.

    ``outputs[i]`` is (lo, hi), each (K, nnz_i): every value of output i on the box;
    ``center[i]`` (lo, hi) (K, nnz_i): its value at the box's centre c; ``jacobian[i]`` (lo, hi)
    (K, nnz_i, len(vary)): every value of d f_i / d q_j on the box ([-inf, inf] where the
    mean-value form is not valid); ``slope[i]`` = max |jacobian[i]|; ``radius`` (K, len(vary))
    bounds |q_j - c_j| for every q in the box; ``mean_value`` (K,) says where the mean-value form
    was used (no jump, finite slopes). So f(q) = f(c) + sum_j J_j (q_j - c_j) with J_j in
    ``jacobian`` for every q in the box where ``mean_value`` holds.
    """

    outputs: list[tuple[Array, Array]]
    center: list[tuple[Array, Array]]
    jacobian: list[tuple[Array, Array]]
    slope: list[Array]
    radius: Array
    mean_value: NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class BoxFunction:
    """A CasADi SX function f(q) of one dense vector input q (d entries), evaluated on boxes.

    :meth:`natural` is the natural interval extension (every value in a box enclosed, NaN
    tracked as by :class:`IntervalFunction`). :meth:`enclose` tightens it by the mean-value form

        f(X) in f(c) + sum_j df/dq_j(X) (X_j - c_j),  j in ``vary``,

    with c the box's centre, f(c) enclosed on the point box [c, c], and the partial derivatives
    (CasADi's, of the same SX graph) enclosed naturally on the whole box; the result is
    intersected with the natural extension. The form rests on f(q) - f(c) =
    int_0^1 J(c + t (q - c)) (q - c) dt, i.e. on f being continuously differentiable on the box:
    where a comparison may switch (:meth:`may_jump`), or a derivative is unbounded or NaN, only
    the natural extension is used. Coordinates outside ``vary`` are taken as exact: they must
    have lo == hi (e.g. the grid gains a piece's interpolation starts from).
    """

    fun: ca.Function
    vary: tuple[int, ...] | None = None
    #: Positions in ``vary`` whose slopes are also enclosed to second order (module docstring
    #: of :meth:`enclose`); none by default.
    second: tuple[int, ...] = ()
    jac: ca.Function = field(init=False, repr=False)
    hess: ca.Function | None = field(init=False, repr=False)

    def __post_init__(self) -> None:
        d = _check_sx_vector(self.fun)
        for i in range(self.fun.n_out()):
            if self.fun.nnz_out(i) != self.fun.numel_out(i):
                raise ModelError("a box function's outputs must be dense (use casadi.densify)")
        vary = tuple(range(d)) if self.vary is None else tuple(int(j) for j in self.vary)
        if any(not 0 <= j < d for j in vary) or len(set(vary)) != len(vary):
            raise ModelError(f"vary must list distinct coordinates in [0, {d}); got {vary}")
        q = ca.SX.sym("q", d)
        outs = self.fun.call([q])
        jac = [ca.densify(ca.jacobian(ca.vec(o), q[list(vary)])) for o in outs]
        object.__setattr__(self, "vary", vary)
        object.__setattr__(self, "jac", ca.Function(self.fun.name() + "_jac", [q], jac))
        second = tuple(int(j) for j in self.second)
        if any(not 0 <= j < len(vary) for j in second) or len(set(second)) != len(second):
            raise ModelError(f"second must list distinct positions in vary; got {second}")
        object.__setattr__(self, "second", second)
        hess = None
        if second:
            # d/dq_vary of the columns ``second`` of each Jacobian: (nnz * ns) x nv, dense
            cols = [ca.densify(ca.jacobian(ca.vec(J[:, list(second)]), q[list(vary)])) for J in jac]
            hess = ca.Function(self.fun.name() + "_hess", [q], cols)
        object.__setattr__(self, "hess", hess)

    @property
    def size(self) -> int:
        """d, the length of the input vector."""
        return int(self.fun.nnz_in(0))

    def _boxes(self, lo: Array, hi: Array) -> tuple[Array, Array]:
        lo = np.atleast_2d(np.asarray(lo, dtype=np.float64))
        hi = np.atleast_2d(np.asarray(hi, dtype=np.float64))
        if lo.shape != hi.shape or lo.shape[1] != self.size:
            raise ValueError(f"boxes must be (K, {self.size}) arrays; got {lo.shape}, {hi.shape}")
        return lo, hi

    def natural(self, lo: Array, hi: Array) -> list[tuple[Array, Array]]:
        """The natural interval extension on each box: per output (lo, hi) of shape (K, nnz)."""
        return _walk_box(self.fun, *self._boxes(lo, hi))[0]

    def may_jump(self, lo: Array, hi: Array) -> NDArray[np.bool_]:
        """True where f may be discontinuous on the box (a comparison of it not decided there)."""
        return _walk_box(self.fun, *self._boxes(lo, hi))[1]

    def enclose(self, lo: Array, hi: Array) -> BoxEnclosure:
        """The mean-value form intersected with the natural extension, on each box."""
        lo, hi = self._boxes(lo, hi)
        vary = list(self.vary or ())
        fixed = np.setdiff1d(np.arange(self.size), vary)
        if np.any(lo[:, fixed] != hi[:, fixed]):
            raise ValueError("coordinates outside `vary` must be exact (lo == hi)")
        natural, jumps = _walk_box(self.fun, lo, hi)
        c = 0.5 * (lo + hi)
        c = np.minimum(np.maximum(c, lo), hi)  # inside the box in spite of rounding
        at_c, _ = _walk_box(self.fun, c, c)
        slopes, jac_jumps = _walk_box(self.jac, lo, hi)
        r = (np.maximum(hi - c, c - lo) * (1.0 + 4.0 * _U))[:, vary]
        K, nv = lo.shape[0], len(vary)
        usable = ~(jumps | jac_jumps)
        outputs, slope, jacobian = [], [], []
        second = self._second_order(lo, hi, c, r)
        for i, ((n_lo, n_hi), (c_lo, c_hi), (j_lo, j_hi)) in enumerate(
            zip(natural, at_c, slopes, strict=True)
        ):
            nnz = n_lo.shape[1]
            # the Jacobian's nonzeros run down its columns: entry (i, j) is at i + nnz j
            j_lo = j_lo.reshape(K, nv, nnz).transpose(0, 2, 1)
            j_hi = j_hi.reshape(K, nv, nnz).transpose(0, 2, 1)
            if second is not None:
                j_lo, j_hi = _intersect_slopes(j_lo, j_hi, second[i], list(self.second))
            S = np.maximum(np.abs(j_lo), np.abs(j_hi))
            with np.errstate(invalid="ignore", over="ignore"):
                terms = np.where(r[:, None, :] > 0, S * r[:, None, :], 0.0)
                extra = _sum_in_order(terms, axis=2) * (1.0 + (nv + 2) * 2.0 * _U) + _ABS
            ok = usable[:, None] & np.isfinite(extra)
            with np.errstate(invalid="ignore", over="ignore"):
                m_lo, m_hi = _out(c_lo - extra, c_hi + extra)
            outputs.append(
                (
                    np.where(ok, np.maximum(m_lo, n_lo), n_lo),
                    np.where(ok, np.minimum(m_hi, n_hi), n_hi),
                )
            )
            slope.append(np.where(ok[:, :, None], S, np.inf))
            jacobian.append((j_lo, j_hi))
        used = usable & np.all([np.isfinite(s).all(axis=(1, 2)) for s in slope], axis=0)
        # (the second-order slopes need no more than the first-order form: an unusable one is
        # [-inf, inf] and leaves the first-order slope as it is)
        jacobian = [
            (np.where(used[:, None, None], a, -np.inf), np.where(used[:, None, None], b, np.inf))
            for a, b in jacobian
        ]
        return BoxEnclosure(outputs, at_c, jacobian, slope, r, used)

    def _second_order(
        self, lo: Array, hi: Array, c: Array, r: Array
    ) -> list[tuple[Array, Array]] | None:
        """Second-order enclosures of the mean-value slopes J_j, j in ``second`` (positions in
        ``vary``), per output (lo, hi) (K, nnz, len(second)); None without ``second``.

        J_j = int_0^1 df/dq_j(c + t (q - c)) dt = df/dq_j(c) + int_0^1 (1 - t) sum_k
        d2f/dq_j dq_k(c + t (q - c)) (q_k - c_k) dt (Taylor with integral rest, f twice
        continuously differentiable on the box), so J_j lies in df/dq_j([c, c]) +-
        sum_k max|d2f/dq_j dq_k(X)| r_k / 2: the rest is quadratic in the box's size where the
        first-order slope's width is linear. Where a comparison of the Hessian's graph may
        switch, or it is not finite, the interval is [-inf, inf] (the first order stands).
        """
        if self.hess is None:
            return None
        K, nv, ns = lo.shape[0], r.shape[1], len(self.second)
        at_c, _ = _walk_box(self.jac, c, c)
        H, h_jumps = _walk_box(self.hess, lo, hi)
        out = []
        for (c_lo, c_hi), (h_lo, h_hi) in zip(at_c, H, strict=True):
            nnz = c_lo.shape[1] // nv
            jc_lo = c_lo.reshape(K, nv, nnz).transpose(0, 2, 1)[:, :, list(self.second)]
            jc_hi = c_hi.reshape(K, nv, nnz).transpose(0, 2, 1)[:, :, list(self.second)]
            # entry (i + nnz j', k) of the Hessian block is at i + nnz j' + nnz ns k
            S = np.maximum(np.abs(h_lo), np.abs(h_hi)).reshape(K, nv, ns, nnz)
            with np.errstate(invalid="ignore", over="ignore"):
                terms = np.where(r[:, :, None, None] > 0, S * r[:, :, None, None], 0.0)
                rho = (
                    0.5
                    * _sum_in_order(terms, axis=1).transpose(0, 2, 1)
                    * (1.0 + (nv + 4) * 2.0 * _U)
                )
                rho = rho + _ABS
                m_lo, m_hi = _out(jc_lo - rho, jc_hi + rho)
            bad = (h_jumps[:, None, None] | ~np.isfinite(rho)) | np.isnan(m_lo) | np.isnan(m_hi)
            out.append((np.where(bad, -np.inf, m_lo), np.where(bad, np.inf, m_hi)))
        return out
