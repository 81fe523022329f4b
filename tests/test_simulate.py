"""Closed-loop simulation (qfi_opt.simulate): closed forms, matrix-exponential references,
nonlinear user models against scipy's solve_ivp, certificate checks and bad inputs.

The paper's example 5.1 (sec. 5.1): x' = x + 4 u + w, Q = R = 1, Kw = -0.25, L = 0.25. The Riccati
equation 2 P - 16 P^2 + 1 = 0 gives P = (1 + sqrt 17) / 16, K = -4 P = -(1 + sqrt 17) / 4, so
a + b K = -sqrt 17; the error obeys e' = -0.25 e - w' (eq. (5)).
"""

from __future__ import annotations

import dataclasses
import math
import re
import textwrap

import casadi as ca
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from qfi_opt import InputError, LinearPlant, certify, design, load_model, simulate
from qfi_opt.disturbances import Gust, Ramp, Sinusoid, SmoothStep

#: sqrt(17) = -(a + b K) of example 5.1 (closed form of the LQR loop, see the module docstring).
S17 = math.sqrt(17.0)
#: the observer's rate L Bw = 0.25 of example 5.1 (paper sec. 5.1).
LBW = 0.25
#: closed-form trajectories vs CVODES at rtol 1e-10, atol 1e-12 (absolute, signals of size ~3).
CLOSED_FORM_ATOL = 1e-8
#: simulated states vs scipy.linalg.expm propagation, relative to the largest state.
EXPM_RTOL = 1e-8
#: the same for the fixed-step plugins "rk" and "collocation" (their own discretisation error).
RK_RTOL = 1e-3
COLLOCATION_RTOL = 1e-5
#: "identical" trajectories of the two laws when w = 0 (paper Fig. 3).
IDENTICAL_ATOL = 1e-10
#: simulate vs solve_ivp (DOP853, rtol 1e-12) of the same nonlinear loop, relative to max |x|.
NONLINEAR_RTOL = 1e-7
#: the ramp makes eq. (8) tight (w' = alpha all the time, M = 1): error_ratio within this of 1.
TIGHT_RTOL = 1e-5
#: the paper's observer gain of sec. 5.2.
L_PAPER_52 = [[0.5, 0.1667]]


@pytest.fixture(scope="module")
def d51():
    return design(load_model("scalar_input").linearize())


@pytest.fixture(scope="module")
def d52():
    return design(load_model("four_wheel_steering", v=30.0).linearize(), L=L_PAPER_52)


def _random_design(seed: int = 7):
    """A random matched plant (Bw = B C), n = 3, m = nw = 2, with -L Bw = -diag(0.8, 1.3)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(3, 3))
    B = rng.normal(size=(3, 2))
    Bw = B @ rng.normal(size=(2, 2))
    plant = LinearPlant(A, B, Bw, name="random")
    L = np.diag([0.8, 1.3]) @ np.linalg.pinv(Bw)
    return design(plant, Q=np.eye(3), R=np.eye(2), L=L)


def _loop_matrix(d, n_w_states: int):
    """z' = M z for z = [x; p; w; w'...]: plant (1), observer (2), law (3) by hand.

    u = K x + Kw (p + L x); x' = A x + B u + Bw w; p' = -L Bw (p + L x) - L (A x + B u);
    the disturbance states are w (and its slope s, w' = s, s' = 0 when n_w_states = 2).
    """
    p = d.plant
    A, B, Bw, K, Kw, L = p.A, p.B, p.Bw, d.K, d.Kw, d.L
    n, nw = p.n, p.nw
    Kx = K + Kw @ L  # u = Kx x + Kw p
    rows_x = [A + B @ Kx, B @ Kw, Bw] + [np.zeros((n, nw))] * (n_w_states - 1)
    rows_p = [-L @ Bw @ L - L @ A - L @ B @ Kx, -L @ Bw - L @ B @ Kw] + [
        np.zeros((nw, nw))
    ] * n_w_states
    size = n + nw + n_w_states * nw
    top = np.hstack(rows_x)
    mid = np.hstack(rows_p)
    bottom = np.zeros((n_w_states * nw, size))
    if n_w_states == 2:
        bottom[:nw, n + 2 * nw :] = np.eye(nw)  # w' = s
    return np.vstack([top, mid, bottom])


# --- example 5.1 in closed form ------------------------------------------------------------------


def test_example_51_gains_closed_form(d51):
    assert d51.K[0, 0] == pytest.approx(-(1 + S17) / 4, rel=1e-12)
    assert d51.P[0, 0] == pytest.approx((1 + S17) / 16, rel=1e-12)
    assert (d51.Kw[0, 0], d51.L[0, 0]) == (-0.25, 0.25)


@pytest.mark.parametrize("w", [5.0, 0.5])  # the paper's text (w = 5) and Fig. 2 caption (0.5)
def test_lqr_offset_under_constant_w(d51, w):
    tr = simulate(d51, x0=[3.0], w=w, t_final=20.0, dt=0.01, compensate=False)
    x_ss = -w / (1.0 - (1 + S17))  # -w / (a + b K) = w / sqrt 17
    assert x_ss == pytest.approx(w / 4.123105625617661, rel=1e-15)
    # x(t) = x_ss + (x0 - x_ss) e^{-sqrt17 t}
    expected = x_ss + (3.0 - x_ss) * np.exp(-S17 * tr.t)
    np.testing.assert_allclose(tr.x[:, 0], expected, rtol=0, atol=CLOSED_FORM_ATOL)
    assert tr.x[-1, 0] == pytest.approx(x_ss, abs=CLOSED_FORM_ATOL)
    np.testing.assert_allclose(tr.u[:, 0], d51.K[0, 0] * tr.x[:, 0], rtol=1e-14)
    # the observer runs in the baseline too: e = -w e^{-t/4} from w_hat(0) = 0 (eq. (5))
    np.testing.assert_allclose(tr.e[:, 0], -w * np.exp(-LBW * tr.t), atol=CLOSED_FORM_ATOL)


@pytest.mark.parametrize("w", [5.0, 0.5])
def test_qfi_drives_x_to_zero_like_the_slow_mode(d51, w):
    tr = simulate(d51, x0=[3.0], w=w, t_final=20.0, dt=0.01)
    t = tr.t
    # e = -w e^{-t/4}; x' = -sqrt17 x + B Kw e = -sqrt17 x + w e^{-t/4}:
    # x(t) = x0 e^{-sqrt17 t} + w (e^{-t/4} - e^{-sqrt17 t}) / (sqrt17 - 1/4)
    e = -w * np.exp(-LBW * t)
    x = 3.0 * np.exp(-S17 * t) + w * (np.exp(-LBW * t) - np.exp(-S17 * t)) / (S17 - LBW)
    np.testing.assert_allclose(tr.e[:, 0], e, rtol=0, atol=CLOSED_FORM_ATOL)
    np.testing.assert_allclose(tr.x[:, 0], x, rtol=0, atol=CLOSED_FORM_ATOL)
    np.testing.assert_allclose(tr.w_hat[:, 0], w + e, rtol=0, atol=CLOSED_FORM_ATOL)
    u = d51.K[0, 0] * x + d51.Kw[0, 0] * (w + e)
    np.testing.assert_allclose(tr.u[:, 0], u, rtol=0, atol=CLOSED_FORM_ATOL)
    # late times: x(t) ~ w e^{-t/4} / (sqrt17 - 1/4), i.e. log x has slope -1/4
    late = t >= 10.0
    np.testing.assert_allclose(tr.x[late, 0], w * np.exp(-LBW * t[late]) / (S17 - LBW), rtol=1e-8)
    slope = np.polyfit(t[late], np.log(tr.x[late, 0]), 1)[0]
    assert slope == pytest.approx(-LBW, rel=1e-6)
    assert abs(tr.x[-1, 0]) < 0.01 * w / S17  # far below the LQR offset


def test_sinusoid_error_amplitude_eq5(d51):
    # e' = -0.25 e - cos t, e(0) = 0: e = a cos t + b sin t - a e^{-t/4}, with
    # b = -1 / 1.0625, a = 0.25 b; steady amplitude |1 / (j + 0.25)| = 1 / sqrt(0.25^2 + 1)
    tr = simulate(d51, x0=[0.0], w=Sinusoid(np.array([1.0])), t_final=60.0, dt=0.01)
    b = -1.0 / (1.0 + LBW**2)
    a = LBW * b
    t = tr.t
    e = a * np.cos(t) + b * np.sin(t) - a * np.exp(-LBW * t)
    np.testing.assert_allclose(tr.e[:, 0], e, rtol=0, atol=CLOSED_FORM_ATOL)
    last_period = t >= 60.0 - 2 * math.pi
    amp = np.abs(tr.e[last_period, 0]).max()
    # the grid (dt = 0.01) misses the crest by <= 0.005 rad: 1 - cos(0.005) < 2e-5
    assert amp == pytest.approx(1.0 / math.sqrt(LBW**2 + 1.0), rel=2e-5)


def test_w_zero_laws_identical(d51):
    q = simulate(d51, x0=[3.0], w=0.0, t_final=20.0, dt=0.01)
    b = simulate(d51, x0=[3.0], w=0.0, t_final=20.0, dt=0.01, compensate=False)
    assert np.abs(q.x - b.x).max() <= IDENTICAL_ATOL
    assert np.abs(q.u - b.u).max() <= IDENTICAL_ATOL
    np.testing.assert_allclose(q.x[:, 0], 3.0 * np.exp(-S17 * q.t), atol=CLOSED_FORM_ATOL)
    # and with w != 0 they are not (the comparison above can fail)
    q5 = simulate(d51, x0=[3.0], w=5.0, t_final=20.0, dt=0.01)
    b5 = simulate(d51, x0=[3.0], w=5.0, t_final=20.0, dt=0.01, compensate=False)
    assert np.abs(q5.x - b5.x).max() > 1.0


def test_model_parameters_reach_the_simulation():
    # b = 8: 2P - 64 P^2 + 1 = 0, K = -8 P = -(1 + sqrt 65) / 8, a + b K = -sqrt 65
    d = design(load_model("scalar_input", b=8.0).linearize())
    tr = simulate(d, x0=[3.0], w=5.0, t_final=5.0, dt=0.01, compensate=False)
    s65 = math.sqrt(65.0)
    expected = 5.0 / s65 + (3.0 - 5.0 / s65) * np.exp(-s65 * tr.t)
    np.testing.assert_allclose(tr.x[:, 0], expected, rtol=0, atol=CLOSED_FORM_ATOL)


def test_exact_initial_estimate(d51):
    # w_hat(0) = w: e stays 0 (eq. (5) with w' = 0), so x = 3 e^{-sqrt17 t} despite w = 5
    tr = simulate(d51, x0=[3.0], w=5.0, w_hat0=[5.0], t_final=5.0, dt=0.01)
    assert np.abs(tr.e).max() <= CLOSED_FORM_ATOL
    np.testing.assert_allclose(tr.x[:, 0], 3.0 * np.exp(-S17 * tr.t), atol=CLOSED_FORM_ATOL)


# --- the integrator against the matrix exponential -----------------------------------------------


def _expm_reference(d, x0, w_state, t):
    n_w_states = len(w_state)
    M = _loop_matrix(d, n_w_states)
    x0 = np.asarray(x0, dtype=float)
    z0 = np.concatenate([x0, -d.L @ x0, *w_state])  # p(0) = w_hat(0) - L x(0), w_hat(0) = 0
    return np.array([scipy.linalg.expm(M * s) @ z0 for s in t])


def _cases():
    d4 = design(load_model("four_wheel_steering", v=30.0).linearize(), L=L_PAPER_52)
    dr = _random_design()
    return [
        pytest.param(d4, [0.02, -0.01], np.array([0.05]), id="4ws-v30"),
        pytest.param(dr, [1.0, -0.5, 0.3], np.array([0.7, -0.4]), id="random-matched"),
    ]


@pytest.mark.parametrize(("d", "x0", "w0"), _cases())
def test_constant_w_matches_expm(d, x0, w0):
    tr = simulate(d, x0=x0, w=w0, t_final=5.0, dt=0.05)
    n, nw = d.plant.n, d.plant.nw
    ref = _expm_reference(d, x0, [w0], tr.t)
    scale = np.abs(ref).max()
    assert np.abs(tr.x - ref[:, :n]).max() <= EXPM_RTOL * scale
    w_hat = ref[:, n : n + nw] + ref[:, :n] @ d.L.T
    assert np.abs(tr.w_hat - w_hat).max() <= EXPM_RTOL * scale
    np.testing.assert_array_equal(tr.w, np.broadcast_to(w0, tr.w.shape))
    np.testing.assert_allclose(tr.e, tr.w_hat - tr.w, rtol=0, atol=1e-15 * scale)
    u = ref[:, :n] @ (d.K + d.Kw @ d.L).T + ref[:, n : n + nw] @ d.Kw.T
    assert np.abs(tr.u - u).max() <= EXPM_RTOL * max(scale, np.abs(u).max())


@pytest.mark.parametrize(("d", "x0", "w0"), _cases())
def test_ramp_matches_expm(d, x0, w0):
    # w = s t (Ramp from t0 = 0): augment with w and its slope s
    tr = simulate(d, x0=x0, w=Ramp(w0), t_final=4.0, dt=0.05)
    n = d.plant.n
    ref = _expm_reference(d, x0, [np.zeros_like(w0), w0], tr.t)
    assert np.abs(tr.x - ref[:, :n]).max() <= EXPM_RTOL * np.abs(ref).max()
    np.testing.assert_allclose(tr.w, tr.t[:, None] * w0, rtol=1e-14, atol=0)


@pytest.mark.parametrize(
    ("plugin", "tol"), [("idas", EXPM_RTOL), ("rk", RK_RTOL), ("collocation", COLLOCATION_RTOL)]
)
@pytest.mark.parametrize(("d", "x0", "w0"), _cases())
def test_other_plugins(d, x0, w0, plugin, tol):
    tr = simulate(d, x0=x0, w=w0, t_final=5.0, dt=0.05, plugin=plugin)
    ref = _expm_reference(d, x0, [w0], tr.t)
    assert np.abs(tr.x - ref[:, : d.plant.n]).max() <= tol * np.abs(ref).max()


def test_output_grid(d51):
    tr = simulate(d51, x0=[1.0], w=Gust(np.array([1.0]), t0=0.2), t_final=1.0, dt=0.25)
    np.testing.assert_allclose(tr.t, [0.0, 0.25, 0.5, 0.75, 1.0], rtol=0, atol=1e-15)
    assert (tr.x.shape, tr.u.shape, tr.w.shape, tr.w_hat.shape) == ((5, 1),) * 4
    np.testing.assert_allclose(tr.w, tr.disturbance(tr.t), rtol=1e-14)
    # dt that does not divide t_final: steps of dt, then a shorter last one ending at t_final
    tr = simulate(d51, x0=[1.0], w=1.0, t_final=1.0, dt=0.3)
    np.testing.assert_allclose(tr.t, [0.0, 0.3, 0.6, 0.9, 1.0], rtol=0, atol=1e-15)
    tr = simulate(d51, x0=[1.0], w=1.0, t_final=1.0, dt=0.35)
    np.testing.assert_allclose(tr.t, [0.0, 0.35, 0.7, 1.0], rtol=0, atol=1e-15)
    assert tr.t[-1] == 1.0
    tr = simulate(d51, x0=[1.0], w=1.0, t_final=20.0, dt=0.03)
    assert tr.t[-1] == 20.0
    assert np.diff(tr.t).max() <= 0.03 * (1 + 1e-12)


def test_callable_disturbance(d51):
    # a CasADi-aware callable: same result as the library sinusoid
    tr = simulate(d51, x0=[0.5], w=lambda t: ca.sin(2 * t), t_final=3.0, dt=0.05)
    ref = simulate(d51, x0=[0.5], w=Sinusoid(np.array([1.0]), omega=2.0), t_final=3.0, dt=0.05)
    assert np.abs(tr.x - ref.x).max() <= 1e-12
    assert tr.disturbance.alpha is None


# --- Trajectory.check against a Certificate ------------------------------------------------------

_SCALAR_DISTURBANCES = [
    pytest.param(Gust(np.array([2.0]), t0=1.0, duration=2.0), id="gust"),
    pytest.param(SmoothStep(np.array([5.0]), t0=0.5, rise=1.0), id="smooth-step"),
    pytest.param(Sinusoid(np.array([1.0]), omega=1.0), id="sinusoid"),
]
_4WS_DISTURBANCES = [
    pytest.param(Gust(np.array([0.05]), t0=1.0, duration=2.0), id="gust"),
    pytest.param(SmoothStep(np.array([0.05]), t0=0.5, rise=1.0), id="smooth-step"),
    pytest.param(Sinusoid(np.array([0.02]), omega=2.0), id="sinusoid"),
]


def _assert_check_passes(tr, cert):
    chk = tr.check(cert)
    assert chk.ok, chk.reason
    assert chk.reason == "inside every certified bound"
    assert 0.0 < chk.error_ratio <= 1.0
    assert 0.0 < chk.state_envelope_ratio <= 1.0
    assert chk.state_ratio <= 1.0  # evaluated (not nan) once transients have passed
    assert chk.alpha_used == pytest.approx(cert.alpha, rel=1e-15)
    return chk


@pytest.mark.parametrize("dist", _SCALAR_DISTURBANCES)
def test_check_passes_scalar(d51, dist):
    cert = certify(d51, alpha=dist.alpha)
    assert cert.verified
    tr = simulate(d51, x0=[3.0], w=dist, t_final=30.0, dt=0.02)
    _assert_check_passes(tr, cert)


@pytest.mark.parametrize("dist", _4WS_DISTURBANCES)
def test_check_passes_4ws(d52, dist):
    cert = certify(d52, alpha=dist.alpha)
    assert cert.verified
    tr = simulate(d52, x0=[0.0, 0.0], w=dist, t_final=12.0, dt=0.01)
    _assert_check_passes(tr, cert)
    # from x0 != 0 the certified transient outlasts 12 s: the ultimate bound is not evaluated
    chk = simulate(d52, x0=[0.01, -0.02], w=dist, t_final=12.0, dt=0.01).check(cert)
    assert chk.ok, chk.reason
    assert math.isnan(chk.state_ratio)
    assert chk.transient == math.inf


def test_check_crosswind_gust_4ws(d52):
    from qfi_opt.disturbances import crosswind

    dist = crosswind(d52.plant, 10.0, gust=2.0, t0=1.0)
    tr = simulate(d52, x0=[0.0, 0.0], w=dist, t_final=8.0, dt=0.01)
    _assert_check_passes(tr, certify(d52, alpha=dist.alpha))


def test_ramp_makes_the_error_envelope_tight(d51):
    # w' = alpha from t = 0 and e(0) = 0: e = -alpha / 0.25 (1 - e^{-t/4}) is eq. (8) itself
    dist = Ramp(np.array([0.4]))
    cert = certify(d51, alpha=dist.alpha)
    assert (cert.M, cert.beta) == (pytest.approx(1.0), pytest.approx(-LBW))
    tr = simulate(d51, x0=[0.0], w=dist, t_final=20.0, dt=0.05)
    chk = tr.check(cert)
    assert chk.ok, chk.reason
    assert 1.0 - TIGHT_RTOL <= chk.error_ratio <= 1.0


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        # the envelope of eq. (8) with a smaller M / |beta| than proven
        (lambda c: {"beta": 10.0 * c.beta}, "leaves the envelope of eq. \\(8\\)"),
        (lambda c: {"M": 0.3 * c.M}, "leaves the envelope of eq. \\(8\\)"),
        # a state envelope and bound ten times too small
        (
            lambda c: {
                "state_bound": 0.1 * c.state_bound,
                "state_bounds": {"cascade": 0.1 * c.state_bound},
                "ellipsoid_Q": None,
            },
            "leaves the state envelope",
        ),
    ],
    ids=["beta", "M", "state"],
)
def test_check_fails_for_a_wrong_certificate(d51, change, reason):
    dist = Gust(np.array([2.0]), t0=1.0, duration=2.0)
    cert = certify(d51, alpha=dist.alpha)
    tr = simulate(d51, x0=[3.0], w=dist, t_final=30.0, dt=0.02)
    assert tr.check(cert).ok
    wrong = dataclasses.replace(cert, **change(cert))
    chk = tr.check(wrong)
    assert not chk.ok
    assert re.search(reason, chk.reason), chk.reason


def test_check_fails_for_a_wrong_certificate_4ws(d52):
    dist = Gust(np.array([0.05]), t0=1.0, duration=2.0)
    cert = certify(d52, alpha=dist.alpha)
    tr = simulate(d52, x0=[0.0, 0.0], w=dist, t_final=8.0, dt=0.01)
    chk = tr.check(dataclasses.replace(cert, beta=5.0 * cert.beta))
    assert not chk.ok
    assert chk.error_ratio > 1.0
    assert "leaves the envelope of eq. (8)" in chk.reason


def test_check_fails_when_alpha_is_too_small(d51):
    dist = Sinusoid(np.array([1.0]), omega=2.0)  # alpha = 2
    tr = simulate(d51, x0=[0.0], w=dist, t_final=10.0, dt=0.02)
    chk = tr.check(certify(d51, alpha=1.0))
    assert not chk.ok
    assert "the disturbance's alpha 2 exceeds the certified 1" in chk.reason
    assert chk.error_ratio > 1.0  # and the envelope for alpha = 1 is indeed left


def test_check_fails_for_baseline_and_unknown_alpha(d51):
    dist = Gust(np.array([2.0]), t0=1.0, duration=2.0)
    cert = certify(d51, alpha=dist.alpha)
    base = simulate(d51, x0=[3.0], w=dist, t_final=10.0, dt=0.02, compensate=False)
    chk = base.check(cert)
    assert not chk.ok
    assert "baseline loop u = K x" in chk.reason
    fun = simulate(d51, x0=[3.0], w=lambda t: 0.1 * ca.sin(t), t_final=5.0, dt=0.05)
    chk = fun.check(cert)
    assert not chk.ok
    assert chk.alpha_used is None
    assert "alpha is unknown" in chk.reason


# --- a nonlinear user model simulates unchanged --------------------------------------------------

_CUBIC = """
    from dataclasses import dataclass
    from qfi_opt.symbolic import Signal, parameter

    NAME = "cubic_scalar"
    STATES = (Signal("x", "1", "state"),)
    INPUTS = (Signal("u", "1", "input"),)
    DISTURBANCES = (Signal("w", "1", "disturbance"),)
    WEIGHTS = {"Q": [[1.0]], "R": [[1.0]], "L": [[0.25]]}

    @dataclass(frozen=True)
    class Parameters:
        a: float = parameter(1.0, "1/s", "drift")
        b: float = parameter(4.0, "1/s", "input gain")
        c: float = parameter(0.1, "1/s", "cubic damping")

    def f(x, u, w, p):
        return p.a * x[0] + p.b * u[0] + w[0] - p.c * x[0] ** 3
"""

_PENDULUM = """
    from dataclasses import dataclass
    import casadi as ca
    from qfi_opt.symbolic import Signal, parameter

    NAME = "pendulum"
    STATES = (Signal("theta", "rad"), Signal("omega", "rad/s"))
    INPUTS = ("torque",)
    DISTURBANCES = ("w",)
    WEIGHTS = {"Q": [[1.0, 0.0], [0.0, 1.0]], "R": [[1.0]], "L": [[0.0, 1.0]]}

    @dataclass(frozen=True)
    class Parameters:
        g_l: float = parameter(2.0, "1/s^2", "g / l")
        c: float = parameter(0.3, "1/s", "damping")

    def f(x, u, w, p):
        return ca.vertcat(x[1], -p.g_l * ca.sin(x[0]) - p.c * x[1] + u[0] + w[0])
"""


def _cubic_rhs(x):
    return np.array([x[0] - 0.1 * x[0] ** 3])  # f without the u and w terms


def _pendulum_rhs(x):
    return np.array([x[1], -2.0 * np.sin(x[0]) - 0.3 * x[1]])


@pytest.mark.parametrize(
    ("source", "drift", "x0", "w", "Bu", "Bd"),
    [
        pytest.param(_CUBIC, _cubic_rhs, [3.0], 5.0, [[4.0]], [[1.0]], id="cubic"),
        pytest.param(
            _PENDULUM,
            _pendulum_rhs,
            [1.2, 0.0],
            Sinusoid(np.array([0.5]), omega=2.0),
            [[0.0], [1.0]],
            [[0.0], [1.0]],
            id="pendulum",
        ),
    ],
)
def test_nonlinear_user_model_against_solve_ivp(tmp_path, source, drift, x0, w, Bu, Bd):
    path = tmp_path / "user_model.py"
    path.write_text(textwrap.dedent(source), encoding="utf-8")
    d = design(load_model(path).linearize())
    dist_w = w if callable(w) else (lambda t, c=w: np.array([c]))
    tr = simulate(d, x0=x0, w=w, t_final=8.0, dt=0.02)
    A, B, Bw, K, Kw, L = d.plant.A, d.plant.B, d.plant.Bw, d.K, d.Kw, d.L
    Bu, Bd = np.asarray(Bu), np.asarray(Bd)  # written by hand from the model's f
    n = len(x0)

    def rhs(t, z):
        x, p = z[:n], z[n:]
        w_hat = p + L @ x
        u = K @ x + Kw @ w_hat  # law (3)
        xdot = drift(x) + Bu @ u + Bd @ np.atleast_1d(dist_w(t))  # the nonlinear plant
        pdot = -L @ Bw @ w_hat - L @ (A @ x + B @ u)  # the linear observer (2)
        return np.concatenate([xdot, pdot])

    x0v = np.asarray(x0, dtype=float)
    z0 = np.concatenate([x0v, -L @ x0v])
    sol = scipy.integrate.solve_ivp(
        rhs, (0.0, 8.0), z0, method="DOP853", t_eval=tr.t, rtol=1e-12, atol=1e-14, max_step=0.02
    )
    assert sol.success
    scale = np.abs(sol.y).max()
    assert np.abs(tr.x - sol.y[:n].T).max() <= NONLINEAR_RTOL * scale
    w_hat = sol.y[n:].T + sol.y[:n].T @ L.T
    assert np.abs(tr.w_hat - w_hat).max() <= NONLINEAR_RTOL * scale
    # the nonlinearity matters: the linearized plant's trajectory is far from this one
    lin = LinearPlant(A, B, Bw)
    d_lin = design(lin, K=K, L=L)
    tr_lin = simulate(d_lin, x0=x0, w=w, t_final=8.0, dt=0.02)
    assert np.abs(tr_lin.x - tr.x).max() > 1e3 * NONLINEAR_RTOL * scale


# --- bad inputs ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"x0": [1.0, 2.0]}, r"x0 has shape \(2, 1\); expected \(1, 1\)"),
        ({"x0": [[1.0, 2.0]]}, r"x0 has shape \(1, 2\); expected \(1, 1\)"),
        ({"x0": [math.nan]}, "x0 has a non-finite entry nan"),
        ({"x0": "a"}, "x0 must be a matrix of numbers"),
        ({"w_hat0": [1.0, 2.0]}, r"w_hat0 has shape \(2, 1\)"),
        ({"t_final": 0.0}, "t_final must be a positive number of seconds; got 0.0"),
        ({"t_final": -1.0}, "t_final must be a positive number"),
        ({"t_final": math.inf}, "t_final must be a positive number"),
        ({"t_final": "soon"}, "t_final must be a number"),
        ({"dt": 0.0}, "dt must be positive and at most t_final; got 0.0"),
        ({"dt": -0.1}, "dt must be positive and at most t_final"),
        ({"dt": 2.0}, "dt must be positive and at most t_final; got 2.0"),
        ({"dt": math.nan}, "dt must be positive and at most t_final"),
        ({"dt": 1e-8}, "output samples is too many"),
        ({"w": Sinusoid(np.ones(2))}, "the disturbance has 2 channels; the plant has nw = 1"),
        ({"w": [1.0, 2.0]}, "the disturbance has 2 channels; the plant has nw = 1"),
        ({"w": "gusty"}, "w must be a number, a vector, a callable"),
        ({"w": lambda t: 1.0 if t > 0.5 else 0.0}, "must accept a CasADi symbol"),
        ({"w": lambda t: math.exp(-t)}, "on a CasADi symbol but \\[1.0\\] on the number"),
        ({"w": lambda t: [ca.sin(t), t]}, "returns 2 values; the plant has nw = 1"),
        ({"plugin": "nope"}, "cannot build a 'nope' integrator"),
    ],
)
def test_bad_inputs(d51, kwargs, match):
    args = {"x0": [1.0], "w": 0.5, "t_final": 1.0, "dt": 0.1, **kwargs}
    with pytest.raises(InputError, match=match):
        simulate(d51, **args)


def test_not_a_design():
    with pytest.raises(InputError, match="simulate needs a Design; got LinearPlant"):
        simulate(LinearPlant([[1.0]], [[1.0]], [[1.0]]), x0=[0.0], w=0.0, t_final=1.0, dt=0.1)
