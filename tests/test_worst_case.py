"""The worst-case disturbance (qfi_opt.worst_case_disturbance) and its rate samples.

For z' = F z + G d, z(0) = 0, ||d|| <= alpha, every unit c gives
c' C z(T) <= alpha int_0^T ||G' exp(F' s) C' c|| ds, reached by d aligned with the impulse
response. The tests check that the library disturbance built from this

* reaches Theorem 1's bound alpha M / |beta| where it is known to be tight: one disturbance
  channel (the paper's example 5.1 in closed form, the 4WS vehicle);
* never exceeds a certified bound (soundness) over random matched plants, for the error and the
  state, with one or several channels;
* has a proven alpha (the largest slope of w, from its rate samples and from finite differences)
  and an exact w between samples;
* reaches the reachable worst case computed independently (scipy expm, a scan of directions);
* works as ``w=`` in simulate and simulate_batch, which agree on it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
from hypothesis import given, settings

import qfi_opt
from qfi_opt import InputError, certify, design, simulate
from qfi_opt.disturbances import RateSamples
from qfi_opt.simulate import CHECK_RTOL
from qfi_opt.worst_case import WorstCase, worst_case_disturbance

#: Example 5.1 (paper, sec. 5.1): -L Bw = -0.25, so M = 1, beta = -0.25 and the bound is 4 alpha;
#: the ramp dw/dt = -alpha drives e(T) = 4 alpha (1 - e^{-T/4}): 1 - 3e-7 of it at T = 60 s.
EX51_T = 60.0
#: Where a bound is tight the simulated peak reaches it to within this (the certificate's
#: rounding and margins, e^{beta T}, the O(dt^2) of a linear rate between samples).
TIGHT_RTOL = 1e-3
#: A simulated peak may exceed a proven bound only by the integration slack.
SOUND_RTOL = CHECK_RTOL
#: The worst case against the independent reachable value: the quadrature of the reference and the
#: finite T (many time constants) differ by at most this.
REACH_RTOL = 3e-3
#: Finite-difference step for the slope of w and its allowed excess over alpha (rounding only).
FD_STEP = 1e-6
FD_RTOL = 1e-6
ALPHA = 0.1


def _reachable(F: np.ndarray, G: np.ndarray, C: np.ndarray, T: float, directions: int = 720):
    """Independent reference: max over a scan of unit c of alpha-free int_0^T ||G' e^{F's} C'c||
    ds (scipy expm, trapezoid on 8001 points; c over a half circle in 2-D, exact in 1-D)."""
    s = np.linspace(0.0, T, 8001)
    step = scipy.linalg.expm(F.T * (s[1] - s[0]))
    p = C.shape[0]
    if p == 1:
        dirs = np.ones((1, 1))
    else:
        th = np.linspace(0.0, np.pi, directions, endpoint=False)
        dirs = np.stack([np.cos(th), np.sin(th)], axis=1)
    Y = dirs @ C  # rows: (C' c)'
    vals = np.empty((s.size, dirs.shape[0]))
    for k in range(s.size):
        vals[k] = np.linalg.norm(Y @ G, axis=1)
        Y = Y @ step.T
    return float(scipy.integrate.trapezoid(vals, s, axis=0).max())


def _closed_loop(d: qfi_opt.Design):
    p = d.plant
    n, nw = p.n, p.nw
    F = np.block([[p.A + p.B @ d.K, p.B @ d.Kw], [np.zeros((nw, n)), -d.L @ p.Bw]])
    return F, np.vstack([np.zeros((n, nw)), -np.eye(nw)]), np.hstack([np.eye(n), np.zeros((n, nw))])


def _peak(tr: qfi_opt.Trajectory, target: str) -> float:
    return float(np.linalg.norm(tr.e if target == "error" else tr.x, axis=1).max())


def _fws(v: float) -> qfi_opt.Design:
    return design(qfi_opt.load_model("four_wheel_steering", v=v).linearize())


# --- tight where the theory says so ----------------------------------------------------------------
def test_example_51_reaches_theorem_1_in_closed_form(scalar_design):
    c = certify(scalar_design, alpha=1.0)
    assert c.M == pytest.approx(1.0, rel=1e-12) and c.beta == pytest.approx(-0.25, rel=1e-6)
    w = worst_case_disturbance(c, t_final=EX51_T, dt=0.01)
    assert isinstance(w, WorstCase) and isinstance(w, RateSamples)
    assert w.alpha == 1.0 and np.all(w.rate == -1.0)  # the ramp dw/dt = -alpha
    tr = simulate(scalar_design, x0=[0.0], w=w, t_final=EX51_T, dt=0.01)
    closed = 4.0 * (1.0 - math.exp(-EX51_T / 4.0))  # e(T) = alpha (1 - e^{-L Bw T}) / (L Bw)
    assert tr.e[-1, 0] == pytest.approx(closed, rel=1e-7)
    assert 1.0 - TIGHT_RTOL <= _peak(tr, "error") / c.error_bound <= 1.0


@pytest.mark.parametrize("v", [5.0, 30.0, 60.0])
def test_4ws_error_bound_is_reached(v):
    """One disturbance channel: exp(-L Bw t) = e^{beta t}, M = 1, and the bound is reached."""
    d = _fws(v)
    c = certify(d, alpha=ALPHA)
    w = worst_case_disturbance(c, t_final=10.0, dt=0.01)
    assert w.alpha == ALPHA  # bang-bang: exactly +-alpha
    tr = simulate(d, x0=[0.0, 0.0], w=w, t_final=10.0, dt=0.01)
    ratio = _peak(tr, "error") / c.error_bound
    assert 1.0 - TIGHT_RTOL <= ratio <= 1.0 + SOUND_RTOL


@pytest.mark.parametrize("v", [5.0, 30.0, 60.0])
def test_4ws_state_worst_case_reaches_the_reachable_set(v):
    """The searched direction c gives what a scan of 720 directions gives, within quadrature."""
    d = _fws(v)
    c = certify(d, alpha=ALPHA, tight=True)
    T = 10.0
    w = worst_case_disturbance(c, t_final=T, dt=0.01, target="state")
    assert w.direction.shape == (2,) and np.linalg.norm(w.direction) == pytest.approx(1.0)
    tr = simulate(d, x0=[0.0, 0.0], w=w, t_final=T, dt=0.01)
    reach = ALPHA * _reachable(*_closed_loop(d), T)
    reached = float(w.direction @ tr.x[-1])  # the sup is at t = T, along c
    assert reached == pytest.approx(reach, rel=REACH_RTOL)
    assert _peak(tr, "state") <= c.state_bound * (1 + SOUND_RTOL)  # sound, against every bound
    assert reached / c.state_bound > 0.9  # the L1 bound is close to what is reachable


# --- sound everywhere ----------------------------------------------------------------------------------
def _sound(plant: qfi_opt.LinearPlant) -> None:
    d = design(plant, Q=np.eye(plant.n), R=np.eye(plant.m))
    c = certify(d, alpha=ALPHA, tight=True)
    # the plants (conftest.matched_plants) are stabilizable with a margin and matched: they
    # must certify (a refusal would be a false one)
    assert c.verified, c.notes
    T = min(40.0 / abs(c.beta), 30.0)
    dt = T / 1000
    for target, bound in (("error", c.error_bound), ("state", c.state_bound)):
        w = worst_case_disturbance(c, t_final=T, dt=dt, target=target)
        assert w.alpha <= ALPHA
        tr = simulate(d, x0=np.zeros(plant.n), w=w, t_final=T, dt=dt)
        assert _peak(tr, target) <= bound * (1 + SOUND_RTOL), target
        if target == "error" and plant.nw == 1:  # M = 1: alpha (1 - e^{beta T}) / |beta|
            assert _peak(tr, target) >= bound * (1 - math.exp(c.beta * T)) * (1 - TIGHT_RTOL)


def test_never_above_a_certified_bound_on_random_plants(matched_plants):
    """Random matched plants of 1-5 states and 1-3 channels (hypothesis, deterministic),
    against every bound (tight=True: the L1 bounds, the tightest here)."""

    @given(plant=matched_plants)
    @settings(max_examples=8, deadline=None)
    def run(plant: qfi_opt.LinearPlant) -> None:
        _sound(plant)

    run()


def test_several_channels_search_the_direction():
    """Two channels with a non-normal -L Bw (a Jordan-like observer): the direction of the error
    is searched; the result matches a scan of 720 directions and stays below the bound."""
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -2.0, -1.0]])
    B = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    plant = qfi_opt.LinearPlant(A, B, B.copy())
    L = np.array([[2.0, 3.0, 0.0], [0.0, 2.0, 0.0]])  # -L Bw = [[-2, -3], [0, -2]]
    d = design(plant, Q=np.eye(3), R=np.eye(2), L=L)
    c = certify(d, alpha=ALPHA, tight=True)
    T = 12.0
    w = worst_case_disturbance(c, t_final=T, dt=0.005)
    assert w.nw == 2 and ALPHA * (1 - 1e-12) <= w.alpha <= ALPHA
    tr = simulate(d, x0=np.zeros(3), w=w, t_final=T, dt=0.005)
    F = -L @ plant.Bw
    reach = ALPHA * _reachable(F, -np.eye(2), np.eye(2), T)
    assert float(w.direction @ tr.e[-1]) == pytest.approx(reach, rel=REACH_RTOL)
    assert _peak(tr, "error") <= c.error_bound * (1 + SOUND_RTOL)
    assert c.error_bound_l1 is not None and _peak(tr, "error") <= c.error_bound_l1


# --- the disturbance itself --------------------------------------------------------------------------
def test_alpha_is_the_largest_slope(fws_certificate):
    for target in ("error", "state"):
        w = worst_case_disturbance(fws_certificate, t_final=4.0, dt=0.01, target=target)
        assert w.alpha == fws_certificate.alpha  # the certificate's alpha by default
        # the rate samples are the slopes: max ||r_k|| (exact for one channel)
        assert w.alpha == float(np.abs(w.rate).max())
        t = np.linspace(-0.5, 4.5, 20001)
        slope = (w(t + FD_STEP) - w(t - FD_STEP)) / (2 * FD_STEP)
        assert np.abs(slope).max() <= w.alpha * (1 + FD_RTOL)
        assert np.abs(slope).max() >= w.alpha * (1 - 1e-3)  # bang-bang: the slope is +-alpha


def test_w_is_the_exact_integral_of_its_rate():
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.1, 0.5, size=12))
    rate = rng.normal(size=(12, 2))
    w = RateSamples(t, rate, w0=np.array([0.5, -1.0]))
    fine = np.linspace(t[0], t[-1], 200001)
    # the rate is linear between knots: its integral by a fine trapezoid rule
    r = np.stack([np.interp(fine, t, rate[:, j]) for j in range(2)], axis=1)
    ref = np.array([0.5, -1.0]) + scipy.integrate.cumulative_trapezoid(r, fine, axis=0, initial=0)
    np.testing.assert_allclose(w(fine), ref, atol=1e-9)
    np.testing.assert_allclose(w.rate_at(t), rate, rtol=0, atol=1e-15)  # knots, last included
    assert np.all(w(np.array([t[0] - 1.0])) == np.array([0.5, -1.0]))  # held before ...
    after, last = w(np.array([t[-1] + 1.0])), w(np.array([t[-1]]))
    np.testing.assert_allclose(after, last, rtol=0, atol=1e-15)  # ... and after
    bound = w.alpha
    assert bound >= np.linalg.norm(rate, axis=1).max()  # rounded up: a bound


def test_usable_in_simulate_and_simulate_batch():
    s = qfi_opt.schedule(qfi_opt.load_model("four_wheel_steering"), "v", [10.0, 40.0], alpha=ALPHA)
    ws = [worst_case_disturbance(s.certificate_at(k, ALPHA), t_final=3.0, dt=0.01) for k in (0, 1)]
    batch = qfi_opt.simulate_batch(s, v=s.grid, x0=[0.0, 0.0], w=ws, t_final=3.0, dt=0.01)
    assert batch.method == "exact" and batch.disturbances == tuple(ws)
    for k in (0, 1):
        tr = simulate(s.design_at(float(s.grid[k])), x0=[0.0, 0.0], w=ws[k], t_final=3.0, dt=0.01)
        # exact discretisation (exact for a piecewise quadratic w) against CVODES at rtol 1e-10
        np.testing.assert_allclose(batch.e[k], tr.e, rtol=0, atol=1e-7 * np.abs(tr.e).max())
    with pytest.raises(InputError, match="2 disturbances given for 3 speeds"):
        qfi_opt.simulate_batch(s, v=[10.0, 20.0, 40.0], x0=[0, 0], w=ws, t_final=3.0, dt=0.01)


def test_many_designs_at_once_equal_one_at_a_time():
    designs = [_fws(v) for v in (10.0, 45.0)]
    for target in ("error", "state"):
        many = qfi_opt.worst_case_disturbances(designs, alpha=ALPHA, t_final=2.0, target=target)
        for d, w in zip(designs, many, strict=True):
            one = worst_case_disturbance(d, alpha=ALPHA, t_final=2.0, target=target)
            np.testing.assert_array_equal(w.rate, one.rate)
            assert w.reachable == pytest.approx(one.reachable, rel=1e-12)
    assert qfi_opt.worst_case_disturbances([], alpha=ALPHA, t_final=2.0) == ()
    scalar = design(qfi_opt.load_model("scalar_input").linearize())
    with pytest.raises(InputError, match="same numbers of states"):
        qfi_opt.worst_case_disturbances([designs[0], scalar], alpha=ALPHA, t_final=2.0)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda d: worst_case_disturbance(d, t_final=1.0), "needs alpha"),
        (lambda d: worst_case_disturbance("design", alpha=1.0, t_final=1.0), "Design or a Cert"),
        (lambda d: worst_case_disturbance(d, alpha=-1.0, t_final=1.0), "finite and >= 0"),
        (lambda d: worst_case_disturbance(d, alpha=1.0, t_final=1.0, target="x"), "'error' or"),
        (lambda d: worst_case_disturbance(d, alpha=1.0, t_final=1.0, dt=0.3), "whole number"),
        (lambda d: worst_case_disturbance(d, alpha=1.0, t_final=-1.0), "t_final must be"),
    ],
)
def test_bad_input_is_refused(scalar_design, call, match):
    with pytest.raises(InputError, match=match):
        call(scalar_design)


def test_state_worst_case_needs_a_matched_design():
    plant = qfi_opt.LinearPlant(np.array([[0.0, 1.0], [-1.0, -1.0]]), np.array([[0.0], [1.0]]),
                                np.array([[1.0], [0.0]]))  # fmt: skip
    d = design(plant, Q=np.eye(2), R=np.eye(1), L=np.array([[1.0, 0.0]]), allow_mismatch=True)
    assert not d.matched
    with pytest.raises(InputError, match="needs a matched design"):
        worst_case_disturbance(d, alpha=1.0, t_final=1.0, target="state")
    assert worst_case_disturbance(d, alpha=1.0, t_final=1.0).alpha == 1.0  # the error's is fine
