"""Soundness audit: concrete counterexamples to "every certified figure is proven".

Each test builds a case where a figure the code reports as verified/enclosed is false, and checks
the truth independently: exact rational arithmetic (fractions), a 110-digit pi, CasADi's own
evaluation of the model, or plain eigenvalues at a parameter value inside a certified interval.

* tan, sin and cos: a pole or an extremum within rounding distance of an interval's end was
  missed (tan on [np.pi / 2, 2] gave an inverted "range").
* NaN: sqrt/log/pow outside their domain were enclosed as [-inf, inf], yet later operations map
  CasADi's NaN to numbers outside the narrowed bounds (fmax(NaN, x) = x).
* The mean-value form in the schedule: its radius ignored the rounding of the centre, and it
  was applied across jumps (a comparison in the model has derivative 0 in CasADi), certifying
  an interval on which A + B K is unstable.
* Matching (not fixed here, see the report): B Kw + Bw = 0 is assumed for the state bounds
  although the float gains only satisfy it up to a tolerance (1e-9 relative) or at samples.
"""

from __future__ import annotations

import math
import textwrap
import types
from fractions import Fraction
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from _models import two_state_model

from qfi_opt import LinearPlant, certify, design, load_model, schedule
from qfi_opt.interval import IntervalFunction
from qfi_opt.schedule import _enclose, _PlantIntervals

#: pi to 110 digits: the exact extrema and poles of sin, cos, tan (errors ~1e-100, irrelevant).
PI = Fraction(
    "3.14159265358979323846264338327950288419716939937510582097494459230781640628620899862803"
    "482534211706798214808651"
)


def _fn(expr_of: object) -> IntervalFunction:
    x = ca.SX.sym("x")
    return IntervalFunction(ca.Function("f", [x], [expr_of(x)]))  # type: ignore[operator]


def _inside(lo: float, hi: float, value: float) -> bool:
    return bool(lo <= value <= hi)


# --- interval evaluation --------------------------------------------------------------------------
def test_tan_range_contains_the_pole_just_above_float_pi_half() -> None:
    # np.pi / 2 < pi / 2, so [np.pi / 2, 2] contains the pole of tan: the range is unbounded
    a, b = np.pi / 2, 2.0
    assert Fraction(a) < PI / 2 < Fraction(b)
    lo, hi = _fn(ca.tan).natural(np.array([a]), np.array([b]))[0]
    for v in (a, b, 1.6, 1.9):
        assert _inside(lo[0, 0], hi[0, 0], float(np.tan(v))), (v, lo, hi)


@pytest.mark.parametrize("k", [-3, 0, 1, 100, 12345])
def test_tan_range_contains_poles_near_interval_ends(k: int) -> None:
    pole = PI / 2 + PI * k
    p = float(pole)
    a = p if Fraction(p) < pole else float(np.nextafter(p, -np.inf))
    b = p if Fraction(p) > pole else float(np.nextafter(p, np.inf))
    lo, hi = _fn(ca.tan).natural(np.array([a - 0.5, a]), np.array([b, b + 0.5]))[0]
    assert np.all(lo <= hi)
    assert np.all(lo == -np.inf) and np.all(hi == np.inf)  # tan is unbounded on both


def test_sin_range_contains_a_peak_at_a_large_argument() -> None:
    # [a, b] (two adjacent floats near 6.3e9) contains the peak pi/2 + 2 pi k, k = 1000000015,
    # so the maximum of sin on it is 1; the float test "pi/2 + 2 pi k <= b" missed it
    k = 1000000015
    a, b = 6283185402.998162, 6283185402.998163
    assert Fraction(a) <= PI / 2 + 2 * PI * k <= Fraction(b)
    _, hi = _fn(ca.sin).natural(np.array([a]), np.array([b]))[0]
    assert hi[0, 0] >= 1.0


def test_nan_of_casadi_is_not_enclosed_as_a_real_number() -> None:
    # fmax(exp(sqrt(x)), x) at x < 0: sqrt gives NaN, exp(NaN) = NaN, fmax(NaN, x) = x; the
    # interval code took sqrt to [-inf, inf], exp to [0, inf] and fmax to [0, inf], missing x
    f = _fn(lambda x: ca.fmax(ca.exp(ca.sqrt(x)), x))
    F = f.fun
    lo, hi = f.natural(np.array([-2.0]), np.array([-1.0]))[0]
    for v in (-2.0, -1.5, -1.0):
        assert _inside(lo[0, 0], hi[0, 0], float(F(v))), (v, lo, hi)


def test_integer_power_of_a_negative_base_in_a_mixed_stack() -> None:
    # pow(x, x) at the point x = -3 is -1/27, but with another (non-integer) exponent in the
    # same stack every element took the exp(y log x) path, giving [0, inf]
    f = _fn(lambda x: x**x)
    lo, hi = f.natural(np.array([-3.0, 0.5]), np.array([-3.0, 0.6]))[0]
    assert _inside(lo[0, 0], hi[0, 0], float(f.fun(-3.0)))
    assert _inside(lo[1, 0], hi[1, 0], float(f.fun(0.55)))


# --- mean-value enclosures of the schedule ----------------------------------------------------
_MODEL = textwrap.dedent(
    '''
    """A one-state test model with parameter v."""

    from __future__ import annotations

    from dataclasses import dataclass
    from typing import Any

    from qfi_opt.symbolic import parameter

    NAME = "{name}"
    STATES = ("x",)
    INPUTS = ("u",)
    DISTURBANCES = ("w",)
    WEIGHTS = {{"Q": [[1.0]], "R": [[1.0]]}}


    @dataclass(frozen=True)
    class Parameters:
        v: float = parameter({default}, "1", "parameter")


    def f(x: Any, u: Any, w: Any, p: Parameters) -> Any:
        return ({a}) * x[0] + u[0] + w[0]
    '''
)


def _model(tmp_path: Path, name: str, a: str, default: float) -> Path:
    path = tmp_path / f"{name}.py"
    path.write_text(_MODEL.format(name=name, a=a, default=default))
    return path


def test_mean_value_enclosure_contains_the_piece_ends(tmp_path: Path) -> None:
    # A(v) = v - 30, K = 0, L = 1: the enclosure of A + B K over [lo, hi] must contain A(lo) and
    # A(hi) exactly; c = fl((lo + hi) / 2) is off by up to u |c| and the radius (hi - lo) / 2
    # did not cover that
    model = load_model(_model(tmp_path, "shifted", "p.v - 30.0", 30.0))
    pi = _PlantIntervals.build(model, "v")
    lo, hi = 30.00508219365413, 30.967269481301066
    draft = types.SimpleNamespace(
        grid=np.array([lo, hi]), K=np.zeros((2, 1, 1)), L=np.ones((2, 1, 1))
    )
    pieces = _enclose(pi, draft, np.array([0]), np.array([lo]), np.array([hi]))  # type: ignore[arg-type]
    mid, rad = Fraction(pieces.AK.mid[0, 0, 0]), Fraction(pieces.AK.rad[0, 0, 0])
    for v in (lo, hi):
        assert mid - rad <= Fraction(v) - 30 <= mid + rad, v


def test_a_jump_in_the_model_is_not_certified_across(tmp_path: Path) -> None:
    # A(v) = -1 + 3 (v > 5) (v < 5.9): -1 at the grid points 4 and 6, +2 on (5, 5.9), where
    # A + B K = 2 - 0.414 > 0. CasADi's derivative of the comparisons is 0, so the mean-value
    # form over [4, 6] was A(5) + 0 and the interval was "proven" Hurwitz.
    model = load_model(_model(tmp_path, "bump", "-1.0 + 3.0 * (p.v > 5.0) * (p.v < 5.9)", 4.0))
    sched = schedule(model, "v", [4.0, 6.0], alpha=1.0)
    for v in np.linspace(4.0, 6.0, 201):
        plant = sched.plant_at(float(v))
        K, _, _ = sched.gains_at(float(v))
        unstable = np.linalg.eigvals(plant.A + plant.B @ K).real.max() >= 0
        if unstable:
            assert not sched.intervals[0].verified, f"certified, but A + B K unstable at v = {v}"
            assert not sched.certified


def test_closed_loop_enclosure_contains_the_deployed_coupling(tmp_path: Path) -> None:
    # The block B Kw of the closed loop (15) on a piece (used by the piece's ellipsoid and the
    # time-varying certificate) was -Bw +- 1e-9 |Bw| elementwise: where Bw = 0 the deployed
    # B(v) Kw(v) = -B(v) pinv(B(v)) Bw(v) is ~1e-16, outside the enclosure.
    from qfi_opt.schedule import _closed_loop_enclosure

    # B(v) invertible, Bw = [0; 1]: matched, with a structural zero in Bw
    model = two_state_model(
        tmp_path,
        "zero_bw",
        "x[1] + 0.3 * u[0] + (2.0 + p.v) * u[1]",
        "-x[0] - x[1] + 3.1 * u[0] + 0.7 * u[1] + w[0]",
        2,
    )
    sched = schedule(model, "v", [1.0, 2.0], alpha=1.0)
    pi = _PlantIntervals.build(model, "v")
    pieces = _enclose(pi, sched, np.array([0]), np.array([1.0]), np.array([2.0]))  # type: ignore[arg-type]
    Z = _closed_loop_enclosure(pieces, 0.0)
    n = model.n
    for v in np.linspace(1.0, 2.0, 41)[:-1]:
        plant = sched.plant_at(float(v))
        _, Kw, _ = sched.gains_at(float(v))
        for i in range(n):
            bkw = sum(
                (Fraction(plant.B[i, k]) * Fraction(Kw[k, 0]) for k in range(model.m)), Fraction(0)
            )
            mid, rad = Fraction(Z.mid[0, i, n]), Fraction(Z.rad[0, i, n])
            assert mid - rad <= bkw <= mid + rad, (v, i, float(bkw))


# --- the matching condition B Kw + Bw = 0 (not fixed: see the audit report) -------------------
def _exact_matmul(X: np.ndarray, Y: np.ndarray) -> list[list[Fraction]]:
    return [
        [
            sum((Fraction(X[i, k]) * Fraction(Y[k, j]) for k in range(X.shape[1])), Fraction(0))
            for j in range(Y.shape[1])
        ]
        for i in range(X.shape[0])
    ]


def _exact_solve(A: list[list[Fraction]], b: list[Fraction]) -> list[Fraction]:
    n = len(b)
    M = [[*row, b[i]] for i, row in enumerate(A)]
    for k in range(n):
        piv = next(i for i in range(k, n) if M[i][k] != 0)
        M[k], M[piv] = M[piv], M[k]
        for i in range(n):
            if i != k and M[i][k] != 0:
                f = M[i][k] / M[k][k]
                M[i] = [a - f * c for a, c in zip(M[i], M[k], strict=True)]
    return [M[i][n] / M[i][i] for i in range(n)]


def _steady_state_per_unit_w(plant: LinearPlant, K: np.ndarray, Kw: np.ndarray) -> Fraction:
    """||x_ss||^2 for w = 1 constant and e(0) = 0: e stays 0 (e' = -L Bw e - dw/dt) and
    x' = (A + B K) x + (B Kw + Bw) w, so x -> -(A + B K)^-1 (B Kw + Bw) (exact, rational)."""
    BK = _exact_matmul(plant.B, K)
    AK = [[Fraction(plant.A[i, j]) + BK[i][j] for j in range(plant.n)] for i in range(plant.n)]
    BKw = _exact_matmul(plant.B, Kw)
    r = [BKw[i][0] + Fraction(plant.Bw[i, 0]) for i in range(plant.n)]
    x = _exact_solve(AK, [-ri for ri in r])
    return sum((xi * xi for xi in x), Fraction(0))


@pytest.mark.parametrize("case", ["within-tolerance", "four_wheel_steering", "exact"])
def test_a_matched_state_bound_holds_for_a_constant_disturbance(case: str) -> None:
    # Theorem 2 (b): the state bound is independent of ||w|| -- only when B Kw + Bw = 0 exactly.
    # With the float gains the residual r is not 0 (1e-10 relative: below MATCH_RTOL, so the
    # design counts as matched; 4WS: ~5e-16), and w = W constant (dw/dt = 0 <= alpha) drives x to
    # -(A + B K)^-1 r W, as large as W is. The certificate must account for it: its state bounds
    # hold up to residual_gain * sup||w|| (stated in its notes), and with w_max they include it.
    if case == "within-tolerance":
        plant = LinearPlant(
            np.array([[0.0, 1.0], [-1.0, -1.0]]),
            np.array([[0.0], [1.0]]),
            np.array([[1e-10], [1.0]]),
        )
        d = design(plant, Q=np.eye(2), R=np.eye(1))
    elif case == "four_wheel_steering":
        d = design(load_model("four_wheel_steering", v=30.0).linearize())
    else:  # the paper's example 5.1: 4 * (-0.25) + 1 = 0 exactly in floats
        d = design(load_model("scalar_input").linearize())
    assert d.matched
    x_ss_sq = _steady_state_per_unit_w(d.plant, d.K, d.Kw)
    cert = certify(d, alpha=1.0)
    if case == "exact":
        assert x_ss_sq == 0 and cert.residual_gain == 0  # nothing to account for
        return
    assert x_ss_sq > 0  # the residual is not 0 in exact arithmetic
    assert cert.residual_gain > 0
    if case == "within-tolerance":
        # Bw is not in the range of B in exact arithmetic: the residual is a genuine mismatch,
        # not rounding, so no state bound holds without w_max (issue 9, near-matched plants)
        assert cert.state_bound == math.inf
        assert any("needs w_max" in n for n in cert.notes)
        W = 2 * certify(d, alpha=1.0, w_max=1.0).state_bound / float(x_ss_sq) ** 0.5
    else:
        assert any("sup||w||" in n for n in cert.notes)
        # the stated claim ||x|| <= state_bound + residual_gain * W, for W making the
        # residual's effect twice the alpha part
        W = 2 * cert.state_bound / float(x_ss_sq) ** 0.5
        assert cert.state_bound + cert.residual_gain * W >= W * float(x_ss_sq) ** 0.5 * (1 - 1e-12)
    reached = W * float(x_ss_sq) ** 0.5
    # with w_max = W every state bound includes it
    with_w = certify(d, alpha=1.0, w_max=W)
    assert with_w.state_bound >= reached * (1 - 1e-12)
    assert all(b >= reached * (1 - 1e-12) for b in with_w.state_bounds.values())


def test_a_certified_schedule_does_not_rest_on_sampled_matching(tmp_path: Path) -> None:
    # m < n: matching between grid points is only sampled, yet the interval counts as verified
    # and the schedule as certified with a finite state bound. At v = 1/64 the deployed law has
    # B Kw + Bw = [0.1; 0], so w = W constant drives x to -(A + B K)^-1 [0.1; 0] W.
    # Bw(v) = [0.1 sin(32 pi v); 1] is in the range of B = [0; 1] only at v = j / 32: the grid
    # points 0 and 1 and all 16 matching samples (2 k + 1) / 32 of [0, 1], and nowhere between
    model = two_state_model(
        tmp_path,
        "sampled_matching",
        "x[1] + 0.1 * ca.sin(32.0 * ca.pi * v) * w[0]",
        "-x[0] - x[1] + u[0] + w[0]",
        1,
    )
    sched = schedule(model, "v", [0.0, 1.0], alpha=1.0)
    v = 1.0 / 64.0
    plant = sched.plant_at(v)
    K, Kw, _ = sched.gains_at(v)
    x_ss_sq = _steady_state_per_unit_w(plant, K, Kw)
    assert x_ss_sq > 0
    gain = sched.interval_state_gain
    if sched.certified and np.isfinite(gain):
        W_sq = 4 * Fraction(gain) ** 2 / x_ss_sq
        assert Fraction(gain) ** 2 >= W_sq * x_ss_sq, (
            f"certified state gain {gain:.3g} exceeded at v = {v} for w = {float(W_sq) ** 0.5:.3g}"
        )
