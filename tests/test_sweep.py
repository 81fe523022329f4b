"""Simulation of sweeps (qfi_opt.sweep): simulate_batch at many constant speeds and
simulate_scheduled along a time-varying speed, for the 4WS vehicle of the paper's sec. 5.2.

References: the CasADi integrator path (method="integrator"), qfi_opt.simulate of
schedule.design_at(v) speed by speed, and scipy's solve_ivp (DOP853, rtol 1e-12) of the same
closed loop written out by hand with numpy from the paper's matrices, eqs. (24) and (26):

    A = [[-(kf + kr)/(m v), (b kr - a kf)/(m v^2) - 1], [(b kr - a kf)/Iz, -(a^2 kf + b^2 kr)/(Iz v)]]
    B = [[kf/(m v), kr/(m v)], [a kf/Iz, -b kr/Iz]],   Bw = [1, m v lw/Iz]'

with the crosswind w = F_w / (m v), F_w = 1/2 rho CF Ac v_w^2 (sec. 5.2).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import textwrap

import numpy as np
import pytest
import scipy.integrate
import scipy.optimize

from qfi_opt import (
    InputError,
    LinearPlant,
    SpeedProfile,
    load_model,
    schedule,
    simulate,
    simulate_batch,
    simulate_scheduled,
)
from qfi_opt.disturbances import Gust, Sinusoid, SmoothStep, parse_disturbance

# the paper's parameters (sec. 5.2, Zhang 2007)
MASS, IZ, A_CG, B_CG, KF, KR, LW = 1500.0, 6000.0, 1.1, 1.4, 64000.0, 52000.0, 0.2
RHO, CF, AC = 1.2258, 0.7, 0.001
#: the paper's wind speed (sec. 5.2) and its force F_w = 1/2 rho CF Ac v_w^2 [N].
V_WIND = 10.0
F_WIND = 0.5 * RHO * CF * AC * V_WIND**2

#: The schedule's grid (the brief's 12 speeds) and the speeds simulated: both ends, off-grid ones
#: and a grid point.
GRID = np.linspace(5.0, 60.0, 12)
SPEEDS = np.array([5.0, 12.3, 30.0, 47.9, 60.0])
T_FINAL, DT = 5.0, 0.01
#: Batch paths against each other and against simulate (CVODES at rtol 1e-10), relative to the
#: largest |x| and |e| of each run (the brief's accuracy; observed <= 2e-8).
BATCH_RTOL = 1e-6
#: The exact path and the scheduled simulation against solve_ivp of the hand-built loop (observed
#: ~1e-9).
SCIPY_RTOL = 1e-6
#: solve_ivp tolerances: DOP853 with rtol 1e-12; atol far below the signals (x ~ 1e-7).
ODE_RTOL, ODE_ATOL = 1e-12, 1e-22
#: linearize (CasADi Jacobians) against the paper's closed forms.
CLOSED_FORM_RTOL = 1e-13
#: The braking manoeuvre of the brief: 40 -> 10 m/s in 4 s from t = 1 s, a 1-cos gust of 2 s.
BRAKE = SpeedProfile(40.0, 10.0, t0=1.0, duration=4.0)
GUST = Gust(np.ones(1), t0=2.0, duration=2.0)
T_BRAKE = 8.0

NONLINEAR_MODEL = textwrap.dedent(
    '''
    """x' = x - x^3 + v (u + w): linear at the origin, nonlinear away from it."""

    from __future__ import annotations

    from dataclasses import dataclass
    from typing import Any

    from qfi_opt.symbolic import Signal, parameter

    NAME = "cubic"
    STATES = (Signal("x", "1", "state"),)
    INPUTS = (Signal("u", "1", "control input"),)
    DISTURBANCES = (Signal("w", "1", "input perturbation"),)
    WEIGHTS = {"Q": [[1.0]], "R": [[1.0]]}


    @dataclass(frozen=True)
    class Parameters:
        v: float = parameter(2.0, "1", "input gain (scheduling parameter)", source="test", lower=0.0)


    def f(x: Any, u: Any, w: Any, p: Parameters) -> Any:
        return x[0] - x[0] ** 3 + p.v * (u[0] + w[0])
    '''
)


def paper_plant(v: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A, B, Bw of the 4WS vehicle at speed v: paper eqs. (24) and (26)."""
    m, Iz, a, b, kf, kr = MASS, IZ, A_CG, B_CG, KF, KR
    A = np.array(
        [
            [-(kf + kr) / (m * v), (b * kr - a * kf) / (m * v * v) - 1.0],
            [(b * kr - a * kf) / Iz, -(a * a * kf + b * b * kr) / (Iz * v)],
        ]
    )
    B = np.array([[kf / (m * v), kr / (m * v)], [a * kf / Iz, -b * kr / Iz]])
    Bw = np.array([[1.0], [m * v * LW / Iz]])
    return A, B, Bw


def _rel(got: np.ndarray, ref: np.ndarray) -> float:
    return float(np.abs(got - ref).max() / np.abs(ref).max())


def _interp_gain(G: np.ndarray, grid: np.ndarray, v: float) -> np.ndarray:
    """Linear interpolation of each entry (numpy's np.interp)."""
    return np.array(
        [[np.interp(v, grid, G[:, i, j]) for j in range(G.shape[2])] for i in range(G.shape[1])]
    )


def _slope(G: np.ndarray, grid: np.ndarray, v: float) -> np.ndarray:
    """dG/dv of the piecewise-linear interpolation at v (right-hand slope)."""
    i = min(max(int(np.searchsorted(grid, v, side="right")) - 1, 0), grid.size - 2)
    return (G[i + 1] - G[i]) / (grid[i + 1] - grid[i])


def _brake_v(t: float) -> float:
    """v(t) = 40 - 30 (3 tau^2 - 2 tau^3), tau = clip((t - 1) / 4, 0, 1)."""
    tau = min(max((t - 1.0) / 4.0, 0.0), 1.0)
    return 40.0 - 30.0 * tau * tau * (3.0 - 2.0 * tau)


def _brake_vdot(t: float) -> float:
    tau = (t - 1.0) / 4.0
    return 0.0 if not 0.0 < tau < 1.0 else -30.0 * 6.0 * tau * (1.0 - tau) / 4.0


def _gust_shape(t: float) -> tuple[float, float]:
    """The 1-cos gust of GUST: s(t) and s'(t)."""
    tau = (t - 2.0) / 2.0
    if not 0.0 < tau < 1.0:
        return 0.0, 0.0
    return 0.5 * (1.0 - math.cos(2.0 * math.pi * tau)), 0.5 * math.pi * math.sin(
        2.0 * math.pi * tau
    )


def _piecewise_ivp(rhs, z0: np.ndarray, t: np.ndarray, breaks: list[float]) -> np.ndarray:
    """solve_ivp on each segment between breakpoints (where the right-hand side has kinks)."""
    Z = np.empty((t.size, z0.size))
    Z[0] = z0
    z = z0
    edges = sorted({float(t[0]), float(t[-1]), *breaks})
    for a, b in itertools.pairwise(edges):
        sel = (t > a) & (t <= b)
        t_eval = np.append(t[sel], b) if not (sel.any() and t[sel][-1] == b) else t[sel]
        sol = scipy.integrate.solve_ivp(
            rhs, (a, b), z, method="DOP853", rtol=ODE_RTOL, atol=ODE_ATOL, t_eval=t_eval
        )
        assert sol.success, sol.message
        Z[sel] = sol.y.T[: sel.sum()]
        z = sol.y[:, -1]
    return Z


@pytest.fixture(scope="module")
def fws():
    return load_model("four_wheel_steering")


@pytest.fixture(scope="module")
def sched(fws):
    return schedule(fws, "v", GRID, alpha=0.1)


@pytest.fixture
def cubic(tmp_path):
    path = tmp_path / "cubic.py"
    path.write_text(NONLINEAR_MODEL)
    return load_model(path)


def test_linearize_is_the_paper_closed_form(fws):
    for v in (5.0, 23.7, 60.0):
        p = fws.linearize(v=v)
        for got, ref in zip((p.A, p.B, p.Bw), paper_plant(v), strict=True):
            np.testing.assert_allclose(got, ref, rtol=CLOSED_FORM_RTOL, atol=0)


# --- simulate_batch -----------------------------------------------------------------------------
def test_batch_shapes(sched):
    tr = simulate_batch(sched, v=SPEEDS, x0=[0.01, -0.02], w=0.001, t_final=T_FINAL, dt=DT)
    N, T = SPEEDS.size, round(T_FINAL / DT) + 1
    np.testing.assert_allclose(tr.t, np.linspace(0.0, T_FINAL, T), rtol=0, atol=1e-15)
    assert tr.t.shape == (T,)
    np.testing.assert_array_equal(tr.v, SPEEDS)
    assert tr.x.shape == (N, T, 2)
    assert tr.u.shape == (N, T, 2)
    for name in ("w", "w_hat", "e"):
        assert getattr(tr, name).shape == (N, T, 1), name
    assert tr.method == "exact" and tr.compensate
    np.testing.assert_array_equal(tr.x[:, 0], np.broadcast_to([0.01, -0.02], (N, 2)))
    np.testing.assert_allclose(tr.e, tr.w_hat - tr.w, rtol=0, atol=0)


@pytest.mark.parametrize(
    ("w", "x0"),
    [
        # the paper's crosswind at each speed's plant, as a 1-cos gust; x(0) = 0 as in sec. 5.2
        ("crosswind:vw=10,gust=2,t0=1", [0.0, 0.0]),
        (SmoothStep(np.array([0.01]), t0=0.5, rise=1.0), [0.01, -0.02]),
        (Sinusoid(np.array([0.01]), omega=2.0), [0.01, -0.02]),
    ],
    ids=["crosswind-gust", "smooth-step", "sinusoid"],
)
def test_batch_equals_integrator_and_per_speed_simulate(sched, w, x0):
    exact = simulate_batch(sched, v=SPEEDS, x0=x0, w=w, t_final=T_FINAL, dt=DT)
    integ = simulate_batch(sched, v=SPEEDS, x0=x0, w=w, t_final=T_FINAL, dt=DT, method="integrator")
    assert exact.method == "exact" and integ.method == "integrator"
    for k, v in enumerate(SPEEDS):
        dist = parse_disturbance(w, sched.plant_at(v)) if isinstance(w, str) else w
        ref = simulate(sched.design_at(v), x0=x0, w=dist, t_final=T_FINAL, dt=DT)
        assert np.abs(ref.x).max() > 0 and np.abs(ref.e).max() > 0  # no 0/0 below
        np.testing.assert_allclose(integ.t, ref.t, rtol=0, atol=1e-12)
        np.testing.assert_allclose(exact.w[k], ref.w, rtol=1e-14, atol=0)
        for name in ("x", "e", "w_hat", "u"):
            r = getattr(ref, name)
            assert _rel(getattr(exact, name)[k], r) <= BATCH_RTOL, (v, name)
            assert _rel(getattr(integ, name)[k], r) <= BATCH_RTOL, (v, name)
    # the comparison tells speeds apart: 30 m/s is not 47.9 m/s by far more than the tolerance
    assert _rel(exact.x[3], exact.x[2]) > 1e3 * BATCH_RTOL


def test_batch_with_one_x0_per_speed(sched):
    rng = np.random.default_rng(4)
    X0 = rng.normal(scale=0.01, size=(SPEEDS.size, 2))
    tr = simulate_batch(sched, v=SPEEDS, x0=X0, w=GUST, t_final=T_FINAL, dt=DT)
    for k, v in enumerate(SPEEDS):
        ref = simulate(sched.design_at(v), x0=X0[k], w=GUST, t_final=T_FINAL, dt=DT)
        assert _rel(tr.x[k], ref.x) <= BATCH_RTOL
        assert _rel(tr.e[k], ref.e) <= BATCH_RTOL


def test_compensate_false_is_the_lqr_loop(sched):
    w = SmoothStep(np.array([0.01]), t0=0.5, rise=1.0)
    base = simulate_batch(
        sched, v=SPEEDS, x0=[0.0, 0.0], w=w, t_final=T_FINAL, dt=DT, compensate=False
    )
    qfi = simulate_batch(sched, v=SPEEDS, x0=[0.0, 0.0], w=w, t_final=T_FINAL, dt=DT)
    assert not base.compensate
    for k, v in enumerate(SPEEDS):
        d = sched.design_at(v)
        ref = simulate(d, x0=[0.0, 0.0], w=w, t_final=T_FINAL, dt=DT, compensate=False)
        assert _rel(base.x[k], ref.x) <= BATCH_RTOL
        assert _rel(base.u[k], ref.u) <= BATCH_RTOL
        # u = K x exactly
        np.testing.assert_allclose(base.u[k], base.x[k] @ d.K.T, rtol=1e-12, atol=1e-300)
        # and the QFI law does better against the step (paper Fig. 2): it is another loop
        assert np.abs(qfi.x[k, -1]).max() < 1e-2 * np.abs(base.x[k, -1]).max()


def test_exact_path_against_scipy_reference(sched):
    v = 23.7  # off the grid
    A, B, Bw = paper_plant(v)
    K, L = _interp_gain(sched.K, GRID, v), _interp_gain(sched.L, GRID, v)
    Kw = np.linalg.lstsq(B, -Bw, rcond=None)[0]
    x0 = np.array([0.01, -0.02])

    def w_of(t: float) -> float:
        return F_WIND / (MASS * v) * _gust_shape(t + 1.0)[0]  # the gust from t0 = 1 s

    def rhs(t, z):
        x, p = z[:2], z[2:]
        w_hat = p + L @ x
        u = K @ x + Kw @ w_hat
        return np.concatenate(
            [A @ x + B @ u + Bw[:, 0] * w_of(t), -L @ Bw @ w_hat - L @ (A @ x + B @ u)]
        )

    t = np.linspace(0.0, T_FINAL, round(T_FINAL / DT) + 1)
    Z = _piecewise_ivp(rhs, np.concatenate([x0, -L @ x0]), t, [1.0, 3.0])
    x = Z[:, :2]
    e = Z[:, 2:] + x @ L.T - np.array([[w_of(tk)] for tk in t])
    tr = simulate_batch(
        sched, v=[v], x0=x0, w="crosswind:vw=10,gust=2,t0=1", t_final=T_FINAL, dt=DT
    )
    assert _rel(tr.x[0], x) <= SCIPY_RTOL
    assert _rel(tr.e[0], e) <= SCIPY_RTOL
    np.testing.assert_allclose(tr.w[0, :, 0], [w_of(tk) for tk in t], rtol=1e-13, atol=0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"t_final": 5.005, "dt": 0.01}, "must be a whole number of steps"),
        ({"t_final": -1.0}, "t_final must be a positive number"),
        ({"dt": 0.0}, "dt must be positive"),
        ({"v": [30.0, 61.0]}, r"v = 61 is outside the scheduled range \[5, 60\]"),
        ({"v": [4.0]}, "outside the scheduled range"),
        ({"v": []}, r"v must be a non-empty 1-D list of numbers; got shape \(0,\)"),
        ({"x0": [0.0, 0.0, 0.0]}, r"x0 has shape \(3, 1\); expected \(2, 1\)"),
        ({"x0": np.zeros((3, 2))}, r"x0 must be finite of shape \(2,\) or \(2, 2\)"),
        ({"method": "euler"}, "method must be one of 'auto', 'exact' or 'integrator'; got 'euler'"),
        ({"w": "crosswind:speed=3"}, "does not take speed"),
    ],
)
def test_batch_bad_inputs(sched, kwargs, match):
    args = {"v": [10.0, 20.0], "x0": [0.0, 0.0], "w": 0.0, "t_final": 1.0, "dt": 0.01}
    args.update(kwargs)
    with pytest.raises(InputError, match=match):
        simulate_batch(sched, **args)


def test_batch_needs_a_schedule(sched):
    with pytest.raises(
        InputError, match=r"schedule must be a Schedule \(qfi_opt.schedule\); got a Design"
    ):
        simulate_batch(sched.design_at(30.0), v=[30.0], x0=[0, 0], w=0.0, t_final=1.0, dt=0.1)


def test_exact_path_refuses_a_nonlinear_model_and_the_integrator_runs_it(cubic):
    s = schedule(cubic, "v", [1.0, 2.0, 3.0])
    assert s.certified, s.why_not()
    args = {"v": [1.5, 2.5], "x0": [0.5], "w": 0.2, "t_final": 2.0, "dt": 0.01}
    with pytest.raises(InputError, match="method='exact' needs a model whose f is linear"):
        simulate_batch(s, method="exact", **args)
    tr = simulate_batch(s, method="integrator", **args)
    auto = simulate_batch(s, **args)  # "auto" picks the integrator for a nonlinear f
    assert auto.method == "integrator" and np.array_equal(auto.x, tr.x)
    for k, v in enumerate(args["v"]):
        ref = simulate(s.design_at(v), x0=[0.5], w=0.2, t_final=2.0, dt=0.01)
        assert _rel(tr.x[k], ref.x) <= BATCH_RTOL
    # the integrator runs the model's own f: the linearised loop with the same gains differs
    d = s.design_at(1.5)
    linear = dataclasses.replace(d, plant=LinearPlant(d.plant.A, d.plant.B, d.plant.Bw))
    lin = simulate(linear, x0=[0.5], w=0.2, t_final=2.0, dt=0.01)
    assert _rel(tr.x[0], lin.x) > 1e-2


# --- simulate_scheduled ---------------------------------------------------------------------------
def _brake(sched, **options):
    """The braking manoeuvre (BRAKE) from rest in the gusty crosswind, with other options."""
    return simulate_scheduled(
        sched,
        speed=BRAKE,
        x0=[0.0, 0.0],
        t_final=T_BRAKE,
        dt=DT,
        wind_speed=V_WIND,
        wind_profile=GUST,
        **options,
    )


@pytest.fixture(scope="module")
def braking(sched):
    return _brake(sched)


def test_speed_profile_closed_form():
    t = np.linspace(0.0, T_BRAKE, 801)
    np.testing.assert_allclose(BRAKE(t), [_brake_v(tk) for tk in t], rtol=1e-15, atol=1e-13)
    assert BRAKE.max_rate == pytest.approx(1.5 * 30.0 / 4.0, rel=1e-15)  # 1.5 |dv| / duration
    assert max(abs(_brake_vdot(tk)) for tk in t) <= BRAKE.max_rate
    assert BRAKE.bounds == (10.0, 40.0)
    with pytest.raises(InputError, match="duration must be positive"):
        SpeedProfile(40.0, 10.0, duration=0.0)


def test_braking_follows_the_profile_and_stays_certified(sched, braking):
    tr = braking
    np.testing.assert_allclose(tr.v, [_brake_v(tk) for tk in tr.t], rtol=0, atol=1e-12)
    assert tr.v[0] == 40.0 and tr.v[-1] == pytest.approx(10.0, abs=1e-12)
    # the wind: w = F_w / (m v(t)) s(t)
    w_ref = [F_WIND / (MASS * _brake_v(tk)) * _gust_shape(tk)[0] for tk in tr.t]
    np.testing.assert_allclose(tr.w[:, 0], w_ref, rtol=1e-12, atol=1e-20)
    assert tr.x.shape == (tr.t.size, 2) and tr.e.shape == (tr.t.size, 1)
    # the time-varying certificate: ||[x; e](t)|| inside its envelope (here z(0) = [0; -w(0)] = 0)
    check = tr.check(sched)
    assert check["ok"], check
    assert 0 < check["ratio"] <= 1.0
    tv = sched.time_varying
    x_norm = np.linalg.norm(tr.x, axis=1)
    assert 0 < x_norm.max() <= tr.alpha * tv.bound_gain
    # ... and compensation helps (paper Fig. 5): the sideslip peak is below the LQR loop's
    base = _brake(sched, compensate=False)
    assert np.abs(tr.x[:, 0]).max() < np.abs(base.x[:, 0]).max()
    assert not base.check(sched)["ok"]


def test_without_rate_correction_the_certificate_does_not_apply(sched, braking):
    tr = _brake(sched, rate_correction=False)
    assert not tr.rate_correction
    check = tr.check(sched)
    assert not check["ok"]
    assert "needs the rate-corrected observer" in check["reason"]
    # the rate correction changes the estimate visibly (the comparison below is not vacuous)
    assert _rel(tr.e, braking.e) > 1e-2


def test_reported_alpha_bounds_the_wind_rate(braking):
    tr = braking
    assert tr.alpha is not None and math.isfinite(tr.alpha)
    # mean-value theorem: |w(t+dt) - w(t)| / dt = |w'(xi)| <= sup |w'| <= alpha
    fd = np.abs(np.diff(tr.w[:, 0])) / np.diff(tr.t)
    assert fd.max() <= tr.alpha
    # w' = F_w (-v' s / (m v^2) + s' / (m v)) on a dense grid
    dense = np.linspace(0.0, T_BRAKE, 8001)
    wdot = [
        F_WIND
        * (
            -_brake_vdot(t) * _gust_shape(t)[0] / (MASS * _brake_v(t) ** 2)
            + _gust_shape(t)[1] / (MASS * _brake_v(t))
        )
        for t in dense
    ]
    assert max(abs(d) for d in wdot) <= tr.alpha
    assert fd.max() == pytest.approx(max(abs(d) for d in wdot), rel=1e-2)


def _scheduled_reference(sched, rate_correction: bool) -> tuple[np.ndarray, np.ndarray]:
    """The braking loop with numpy and solve_ivp: x, w_hat on the output grid."""
    grid = sched.grid

    def rhs(t, z):
        v, vdot = _brake_v(t), _brake_vdot(t)
        A, B, Bw = paper_plant(v)
        K, L = _interp_gain(sched.K, grid, v), _interp_gain(sched.L, grid, v)
        Kw = np.linalg.lstsq(B, -Bw, rcond=None)[0]
        x, p = z[:2], z[2:]
        w = F_WIND / (MASS * v) * _gust_shape(t)[0]
        w_hat = p + L @ x
        u = K @ x + Kw @ w_hat
        pdot = -L @ Bw @ w_hat - L @ (A @ x + B @ u)
        if rate_correction:
            pdot = pdot - _slope(sched.L, grid, v) * vdot @ x
        return np.concatenate([A @ x + B @ u + Bw[:, 0] * w, pdot])

    # kinks: the profile's ends, the gust's ends and the times v(t) crosses a grid point
    crossings = [
        scipy.optimize.brentq(lambda t, g=g: _brake_v(t) - g, 1.0, 5.0, xtol=1e-15)
        for g in grid
        if 10.0 < g < 40.0
    ]
    t = np.linspace(0.0, T_BRAKE, round(T_BRAKE / DT) + 1)
    Z = _piecewise_ivp(rhs, np.zeros(3), t, [1.0, 2.0, 4.0, 5.0, *crossings])
    x = Z[:, :2]
    L = np.stack([_interp_gain(sched.L, grid, _brake_v(tk)) for tk in t])
    return x, Z[:, 2:] + np.einsum("tij,tj->ti", L, x)


@pytest.mark.parametrize("rate_correction", [True, False])
def test_scheduled_simulation_against_scipy_reference(sched, braking, rate_correction):
    x, w_hat = _scheduled_reference(sched, rate_correction)
    tr = braking if rate_correction else _brake(sched, rate_correction=False)
    assert _rel(tr.x, x) <= SCIPY_RTOL
    assert _rel(tr.w_hat, w_hat) <= SCIPY_RTOL
    # the reference has teeth: the other observer is far outside the tolerance
    _, w_hat_other = _scheduled_reference(sched, not rate_correction)
    assert _rel(tr.w_hat, w_hat_other) > 1e3 * SCIPY_RTOL


@pytest.mark.parametrize("v", [30.0, 23.7])
def test_constant_speed_profile_equals_the_batch(sched, v):
    # v(t) = v: no rate correction term; the wind of sec. 5.2 as a 2 s gust from t = 1 s
    tr = simulate_scheduled(
        sched,
        speed=SpeedProfile(v, v),
        x0=[0.01, -0.02],
        t_final=T_FINAL,
        dt=DT,
        wind_speed=V_WIND,
        wind_profile=Gust(np.ones(1), t0=1.0, duration=2.0),
    )
    b = simulate_batch(
        sched, v=[v], x0=[0.01, -0.02], w="crosswind:vw=10,gust=2,t0=1", t_final=T_FINAL, dt=DT
    )
    np.testing.assert_allclose(tr.w, b.w[0], rtol=1e-13, atol=0)
    assert _rel(tr.x, b.x[0]) <= BATCH_RTOL
    assert _rel(tr.u, b.u[0]) <= BATCH_RTOL


@pytest.mark.parametrize(
    "profile", [SpeedProfile(40.0, 2.0, t0=1.0, duration=4.0), SpeedProfile(70.0, 30.0)]
)
def test_speed_profile_leaving_the_range_is_refused(sched, profile):
    with pytest.raises(InputError, match=r"the speed profile leaves the scheduled range \[5, 60\]"):
        simulate_scheduled(
            sched, speed=profile, x0=[0.0, 0.0], t_final=T_BRAKE, dt=DT, wind_speed=V_WIND
        )


def test_scheduled_bad_inputs(sched):
    with pytest.raises(InputError, match="give a disturbance w or a wind_speed"):
        simulate_scheduled(sched, speed=BRAKE, x0=[0.0, 0.0], t_final=1.0, dt=0.1)
    with pytest.raises(InputError, match="whole number of steps"):
        simulate_scheduled(sched, speed=BRAKE, x0=[0.0, 0.0], t_final=1.05, dt=0.1, w=0.0)
    with pytest.raises(InputError, match="simulate_scheduled needs a Schedule"):
        simulate_scheduled(None, speed=BRAKE, x0=[0.0, 0.0], t_final=1.0, dt=0.1, w=0.0)
