"""Gain scheduling (qfi_opt.schedule): the design and its certificate at every grid point, the
gains deployed between grid points, the interval certificates and the time-varying certificate.

The 4WS vehicle of the paper's sec. 5.2 (eqs. (21)-(26), Q = I, R = 2 I) is scheduled over
5..60 m/s. References: python-control's ``lqr`` (sign convention u = -K x, ours u = K x), the
scalar Riccati equation in closed form, qfi_opt.certify on the same design point by point, and
plain eigenvalues (numpy) at many speeds that are not grid points.

Small models written in the form of models/scalar_input.py (parameter ``v``) give intervals that
cannot be certified: the interpolated loop really loses stability between grid points (A + B K
or -L Bw), or the disturbance is matched at the grid points only.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import textwrap

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qfi_opt import (
    InputError,
    Schedule,
    certify,
    design,
    load_model,
    schedule,
    simulate_batch,
)

#: The grid of the brief: 12 speeds 5, 10, ..., 60 m/s.
GRID = np.linspace(5.0, 60.0, 12)
#: Bound on ||dw/dt|| used for the per-point bounds.
ALPHA = 0.1
#: The paper's LQR weights for the 4WS vehicle (sec. 5.2): Q = I_2, R = 2 I_2.
Q_4WS, R_4WS = np.eye(2), 2.0 * np.eye(2)
#: Batched LQR (Hamiltonian + Newton-Kleinman) against python-control's lqr, relative to max |K|:
#: both solve the Riccati equation to rounding level (observed ~1e-15).
LQR_RTOL = 1e-10
#: B Kw + Bw = 0 "to 1e-12" (the brief), entrywise; |Bw| <= 3 here and the residual is ~1e-14.
MATCH_ATOL = 1e-12
#: Interpolation done two ways (ours, np.interp) differs by a few roundings.
INTERP_RTOL = 1e-13
#: The schedule and qfi_opt.certify compute the same figures (the schedule's bound is not rounded
#: up by the last ulp-sized factor, so exact equality is not expected).
SAME_RTOL = 1e-12
#: With nw = 1, -L Bw is a negative number F and the tightest Theorem 1 pair is M = 1, beta = F
#: (closed form); the verified beta is F raised by proven rounding margins (~1e-9 relative).
SCALAR_BETA_RTOL = 1e-8
#: Speeds sampled per grid interval when checking an interval's claims.
SAMPLES_PER_INTERVAL = 41
#: A float evaluation of a Lyapunov inequality at a sampled speed may exceed the rigorously
#: verified bound (which holds for the exact matrices) by rounding only.
LYAP_SLACK = 1e-9


# --- models -------------------------------------------------------------------------------------
# The "dip" model (input gain dipping between grid points) is the fixture dip_model_file of
# conftest.py.
# x' = a x + u + (v - 3) w: matched everywhere, A + B K constant, but Bw changes sign at v = 3.
BW_FLIP_MODEL = textwrap.dedent(
    '''
    """x' = a x + u + bw(v) w, bw(v) = v - 3: the disturbance gain changes sign at v = 3."""

    from __future__ import annotations

    from dataclasses import dataclass
    from typing import Any

    from qfi_opt.symbolic import Signal, parameter

    NAME = "bw_flip"
    STATES = (Signal("x", "1", "state"),)
    INPUTS = (Signal("u", "1", "control input"),)
    DISTURBANCES = (Signal("w", "1", "input perturbation"),)
    WEIGHTS = {"Q": [[1.0]], "R": [[1.0]]}


    @dataclass(frozen=True)
    class Parameters:
        a: float = parameter(1.0, "1/s", "drift coefficient", source="test")
        v: float = parameter(3.0, "1", "scheduling parameter", source="test", lower=0.0)


    def f(x: Any, u: Any, w: Any, p: Parameters) -> Any:
        return p.a * x[0] + u[0] + (p.v - 3.0) * w[0]
    '''
)

# x1' = x1 + x2 + u + w, x2' = -x2 + sin(pi v) w: Bw = [1, sin(pi v)]' is in range(B) = span([1, 0]')
# only at integer v, i.e. matched at the grid points {1, 2, 3} and nowhere in between.
MISMATCH_MODEL = textwrap.dedent(
    '''
    """x1' = x1 + x2 + u + w, x2' = -x2 + sin(pi v) w: matched only at integer v."""

    from __future__ import annotations

    from dataclasses import dataclass
    from typing import Any

    import casadi as ca

    from qfi_opt.symbolic import Signal, parameter

    NAME = "mismatch"
    STATES = (Signal("x1"), Signal("x2"))
    INPUTS = (Signal("u"),)
    DISTURBANCES = (Signal("w"),)
    WEIGHTS = {"Q": [[1.0, 0.0], [0.0, 1.0]], "R": [[1.0]]}


    @dataclass(frozen=True)
    class Parameters:
        v: float = parameter(1.0, "1", "scheduling parameter", source="test", lower=0.0)


    def f(x: Any, u: Any, w: Any, p: Parameters) -> Any:
        return ca.vertcat(x[0] + x[1] + u[0] + w[0], -x[1] + ca.sin(ca.pi * p.v) * w[0])
    '''
)


def _dip_b(v: float) -> float:
    return 0.1 + (v - 3.0) ** 2


def _scalar_lqr(a: float, b: float, q: float = 1.0, r: float = 1.0) -> float:
    """u = K x for x' = a x + b u: the Riccati equation 2 a P - b^2 P^2 / r + q = 0 has the root
    P = r (a + sqrt(a^2 + b^2 q / r)) / b^2, so K = -b P / r = -(a + sqrt(a^2 + b^2 q / r)) / b."""
    return -(a + math.sqrt(a * a + b * b * q / r)) / b


@pytest.fixture(scope="module")
def fws():
    return load_model("four_wheel_steering")


@pytest.fixture(scope="module")
def sched(fws) -> Schedule:
    return schedule(fws, "v", GRID, alpha=ALPHA)


@pytest.fixture
def dip(dip_model_file):
    return load_model(dip_model_file)


@pytest.fixture
def bw_flip(tmp_path):
    path = tmp_path / "bw_flip.py"
    path.write_text(BW_FLIP_MODEL)
    return load_model(path)


def _abscissae(s: Schedule, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Plain eigenvalues: the spectral abscissae of A(v) + B(v) K(v) and -L(v) Bw(v) with the
    gains gains_at returns (the plant from the model at v)."""
    K, _, L = s.gains_at(v)
    A, B, Bw = s.model.linearize_many(v=v)
    return (
        np.linalg.eigvals(A + B @ K).real.max(axis=1),
        np.linalg.eigvals(-L @ Bw).real.max(axis=1),
    )


def _interval_violations(s: Schedule) -> list[str]:
    """What sampling finds wrong with the interval certificates (empty when nothing is).

    For sampled v in each verified interval: the true decay of A + B K and of -L Bw is at least the
    certified one (abscissa <= beta0, beta), and error_gain = max M / |beta| >= 1 / |abscissa of
    -L Bw| (necessary for any bound ||exp(F t)|| <= M e^{beta t}: it integrates to >= 1/|s|).
    """
    out = []
    for c in s.intervals:
        if not c.verified:
            continue
        v = np.linspace(c.lo, c.hi, SAMPLES_PER_INTERVAL)
        s_cl, s_obs = _abscissae(s, v)
        if np.any(s_cl > c.beta0):
            out.append(
                f"[{c.lo:g}, {c.hi:g}]: abscissa of A + B K {s_cl.max():.6g} > {c.beta0:.6g}"
            )
        if np.any(s_obs > c.beta):
            out.append(f"[{c.lo:g}, {c.hi:g}]: abscissa of -L Bw {s_obs.max():.6g} > {c.beta:.6g}")
        if np.any(c.error_gain < 1.0 / np.abs(s_obs)):
            out.append(f"[{c.lo:g}, {c.hi:g}]: error_gain {c.error_gain:.6g} < 1/|s|")
    return out


# --- per-point arrays -----------------------------------------------------------------------------
def test_per_point_arrays_have_the_documented_shapes(sched):
    N = GRID.size
    assert isinstance(sched, Schedule)
    np.testing.assert_array_equal(sched.grid, GRID)
    assert sched.parameter == "v"
    assert sched.K.shape == (N, 2, 2)  # (N, m, n)
    assert sched.Kw.shape == (N, 2, 1)  # (N, m, nw)
    assert sched.L.shape == (N, 1, 2)  # (N, nw, n)
    for name in ("M", "beta", "error_bound", "state_bound", "error_gain", "state_gain"):
        arr = getattr(sched, name)
        assert arr.shape == (N,), name
        assert np.all(np.isfinite(arr)), name
    assert sched.verified.shape == (N,)
    assert sched.verified.dtype == np.bool_
    assert sched.A.shape == (N, 2, 2) and sched.B.shape == (N, 2, 2) and sched.Bw.shape == (N, 2, 1)
    assert len(sched.intervals) == N - 1
    assert [(c.lo, c.hi) for c in sched.intervals] == list(itertools.pairwise(GRID))
    assert len(sched.table()) == N


def test_K_at_every_grid_point_is_python_controls_lqr(sched, fws):
    for k, v in enumerate(GRID):
        p = fws.linearize(v=float(v))
        np.testing.assert_array_equal(sched.A[k], p.A)
        K_ctrl, _, _ = control.lqr(p.A, p.B, Q_4WS, R_4WS)  # u = -K_ctrl x
        scale = float(np.abs(K_ctrl).max())
        np.testing.assert_allclose(sched.K[k], -K_ctrl, rtol=0, atol=LQR_RTOL * scale)
        # the sign convention is what is tested: +K_ctrl is far off
        assert np.abs(sched.K[k] - K_ctrl).max() > 0.1 * scale


def test_matching_and_hurwitz_at_every_grid_point(sched):
    resid = np.abs(sched.B @ sched.Kw + sched.Bw).max(axis=(1, 2))
    assert np.all(resid <= MATCH_ATOL)
    assert np.all(np.linalg.eigvals(sched.A + sched.B @ sched.K).real < 0)
    assert np.all(np.linalg.eigvals(-sched.L @ sched.Bw).real < 0)
    # the check is not vacuous: a Kw off by 1e-9 fails it
    broken = sched.Kw * (1.0 + 1e-9)
    assert np.any(np.abs(sched.B @ broken + sched.Bw).max(axis=(1, 2)) > MATCH_ATOL)


def test_per_point_certificates_agree_with_certify(sched, fws):
    assert sched.verified.all()
    for k, v in enumerate(GRID):
        d = design(fws.linearize(v=float(v)), L=sched.L[k])  # the same design at this point
        np.testing.assert_allclose(d.K, sched.K[k], rtol=0, atol=LQR_RTOL)
        c = certify(d, alpha=ALPHA)
        assert c.verified
        assert sched.M[k] == pytest.approx(c.M, rel=SAME_RTOL)
        assert sched.beta[k] == pytest.approx(c.beta, rel=SAME_RTOL)
        assert sched.error_bound[k] == pytest.approx(c.error_bound, rel=SAME_RTOL)
        # Theorem 1 / eq. (9): error_bound = alpha M / |beta|
        assert sched.error_bound[k] == pytest.approx(
            ALPHA * sched.M[k] / abs(sched.beta[k]), rel=SAME_RTOL
        )
        # closed form for nw = 1: -L Bw = F < 0, so M = 1 and beta = F
        F = float((-sched.L[k] @ sched.Bw[k])[0, 0])
        assert sched.M[k] == pytest.approx(1.0, rel=SAME_RTOL)
        assert F <= sched.beta[k] < 0
        assert sched.beta[k] == pytest.approx(F, rel=SCALAR_BETA_RTOL)
        assert sched.state_bound[k] == pytest.approx(ALPHA * sched.state_gain[k], rel=SAME_RTOL)
        assert math.isfinite(c.state_bound) and sched.state_bound[k] > 0


def test_without_alpha_bounds_are_per_unit_alpha(fws):
    s = schedule(fws, "v", GRID[:3])
    assert s.alpha is None
    assert np.all(np.isnan(s.error_bound)) and np.all(np.isnan(s.state_bound))
    assert np.all(np.isfinite(s.error_gain))


def test_the_4ws_range_is_certified_on_every_interval(sched):
    assert sched.certified
    assert sched.why_not() == ""
    for c in sched.intervals:
        assert c.verified, c
        assert c.reason == ""
        assert c.pieces >= 1
        assert c.beta < 0 and c.beta0 < 0
        assert math.isfinite(c.error_gain) and math.isfinite(c.state_gain)
    # the whole-range Theorem 1 bound covers the grid points and every interval
    gain = sched.interval_error_gain
    assert gain >= sched.error_gain.max()
    assert gain == max(c.error_gain for c in sched.intervals)
    assert math.isfinite(sched.interval_state_gain)


# --- gains between grid points -----------------------------------------------------------------
@settings(max_examples=150, deadline=None)
@given(v=st.floats(min_value=5.0, max_value=60.0, allow_nan=False))
def test_gains_at_off_grid_speeds(sched, v):
    K, Kw, L = sched.gains_at(v)
    assert K.shape == (2, 2) and Kw.shape == (2, 1) and L.shape == (1, 2)
    p = sched.plant_at(v)
    assert np.linalg.eigvals(p.A + p.B @ K).real.max() < 0
    assert np.linalg.eigvals(-L @ p.Bw).real.max() < 0
    # Kw exactly from the plant at v: B(v) Kw(v) + Bw(v) = 0
    assert np.abs(p.B @ Kw + p.Bw).max() <= MATCH_ATOL
    # K and L: the linear interpolation of the neighbouring grid gains, entry by entry
    for G, got in ((sched.K, K), (sched.L, L)):
        ref = np.array(
            [[np.interp(v, GRID, G[:, i, j]) for j in range(G.shape[2])] for i in range(G.shape[1])]
        )
        np.testing.assert_allclose(got, ref, rtol=INTERP_RTOL, atol=INTERP_RTOL * np.abs(G).max())


def test_gains_at_grid_points_are_the_grid_gains(sched):
    for k, v in enumerate(GRID):
        K, Kw, L = sched.gains_at(float(v))
        np.testing.assert_allclose(K, sched.K[k], rtol=INTERP_RTOL, atol=0)
        np.testing.assert_allclose(L, sched.L[k], rtol=INTERP_RTOL, atol=0)
        np.testing.assert_allclose(Kw, sched.Kw[k], rtol=INTERP_RTOL, atol=0)
    # an interior grid point is hit exactly (s = 0)
    np.testing.assert_array_equal(sched.gains_at(30.0)[0], sched.K[5])


def test_gains_at_a_vector_of_speeds_stacks_the_scalar_answers(sched):
    v = np.array([5.0, 7.3, 30.0, 41.25, 60.0])
    K, Kw, L = sched.gains_at(v)
    assert K.shape == (5, 2, 2) and Kw.shape == (5, 2, 1) and L.shape == (5, 1, 2)
    for k, vk in enumerate(v):
        for got, ref in zip((K[k], Kw[k], L[k]), sched.gains_at(float(vk)), strict=True):
            np.testing.assert_allclose(got, ref, rtol=INTERP_RTOL, atol=0)


@pytest.mark.parametrize("v", [4.999, 60.001, 0.0, -10.0, math.nan, math.inf])
def test_gains_at_outside_the_range_is_refused(sched, v):
    with pytest.raises(InputError, match=r"outside the scheduled range \[5, 60\]"):
        sched.gains_at(v)
    with pytest.raises(InputError, match="outside the scheduled range"):
        sched.gains_at(np.array([30.0, v]))


def test_interval_claims_hold_at_sampled_speeds(sched):
    assert _interval_violations(sched) == []
    # the whole-range bound is at least the true one at every sampled speed
    v = np.linspace(5.0, 60.0, 551)
    _, s_obs = _abscissae(sched, v)
    assert sched.interval_error_gain >= float(np.max(1.0 / np.abs(s_obs)))
    # the sampling check has teeth: certificates claiming three times the decay rate are caught
    fake = dataclasses.replace(
        sched,
        intervals=tuple(
            dataclasses.replace(
                c, beta=3.0 * c.beta, beta0=3.0 * c.beta0, error_gain=0.3 * c.error_gain
            )
            for c in sched.intervals
        ),
    )
    bad = _interval_violations(fake)
    assert len(bad) == 3 * len(sched.intervals), bad


def test_all_sampled_speeds_are_stable_for_the_certified_range(sched):
    v = np.linspace(5.0, 60.0, 2001)
    s_cl, s_obs = _abscissae(sched, v)
    assert s_cl.max() < 0 and s_obs.max() < 0


# --- intervals that cannot be certified -----------------------------------------------------------
def test_dip_interval_is_not_certified_and_really_unstable(dip):
    s = schedule(dip, "v", [1.0, 5.0])
    # reference: the scalar Riccati equation at b(1) = b(5) = 4.1 (a = q = r = 1)
    K_ref = _scalar_lqr(1.0, _dip_b(1.0))
    np.testing.assert_allclose(s.K[:, 0, 0], [K_ref, K_ref], rtol=LQR_RTOL)
    assert s.verified.all()  # both grid points are fine ...
    assert not s.certified  # ... the interval between them is not
    (c,) = s.intervals
    assert not c.verified
    assert "A + B K" in c.reason and "8 bisections" in c.reason
    assert c.error_gain == math.inf and c.state_gain == math.inf
    assert "[1, 5]" in s.why_not() and c.reason in s.why_not()
    assert s.interval_error_gain == math.inf and s.interval_state_gain == math.inf
    assert not s.time_varying.verified
    # sanity: the interpolated loop really is unstable at v = 3 (a + b(3) K = 1 - 0.1 * 1.27 > 0)
    K, _, _ = s.gains_at(3.0)
    assert 1.0 + _dip_b(3.0) * float(K[0, 0]) == pytest.approx(1.0 + 0.1 * K_ref, rel=1e-12)
    s_cl, _ = _abscissae(s, np.array([3.0]))
    assert s_cl[0] > 0.5


def test_refining_the_dip_grid_certifies_it(dip):
    s = schedule(dip, "v", [1.0, 2.0, 3.0, 4.0, 5.0])
    assert s.certified, s.why_not()
    assert all(c.verified for c in s.intervals)
    v = np.linspace(1.0, 5.0, 801)
    s_cl, s_obs = _abscissae(s, v)
    assert s_cl.max() < 0 and s_obs.max() < 0
    assert _interval_violations(s) == []


def test_observer_interval_that_fails_is_reported(bw_flip):
    s = schedule(bw_flip, "v", [1.0, 4.0])
    assert s.verified.all()
    assert not s.certified
    (c,) = s.intervals
    assert not c.verified and "-L Bw" in c.reason
    assert "[1, 4]" in s.why_not()
    # the interpolated L crosses 0 at v = 2 while bw = v - 3 < 0: -L Bw > 0 on (2, 3)
    _, _, L = s.gains_at(2.5)
    assert float(L[0, 0]) > 0
    _, s_obs = _abscissae(s, np.array([2.5]))
    assert s_obs[0] > 0


def test_a_coarse_grid_on_the_4ws_is_not_certified_until_bisected(fws):
    coarse = schedule(fws, "v", [5.0, 60.0], depth=0)
    assert not coarse.certified
    assert "after 0 bisections" in coarse.intervals[0].reason
    assert "[5, 60]" in coarse.why_not()
    assert coarse.interval_error_gain == math.inf
    # the loop is stable (plain eigenvalues): not certified is the honest answer, not "unstable"
    s_cl, s_obs = _abscissae(coarse, np.linspace(5.0, 60.0, 501))
    assert s_cl.max() < 0 and s_obs.max() < 0
    refined = schedule(fws, "v", [5.0, 60.0], depth=8)
    assert refined.certified and refined.intervals[0].pieces > 1
    assert _interval_violations(refined) == []


def test_time_varying_certificate_needs_every_interval(dip):
    # [1, 1.1] is certified, [1.1, 5] is not: a common Lyapunov function of the certified piece
    # alone must not be reported as a certificate for v(t) anywhere in [1, 5] (v = 3 is unstable)
    s = schedule(dip, "v", [1.0, 1.1, 5.0], depth=0)
    assert [c.verified for c in s.intervals] == [True, False]
    assert not s.certified
    assert not s.time_varying.verified
    assert "not every grid interval" in s.time_varying.reason
    assert s.time_varying.bound_gain == math.inf


def test_disturbance_unmatched_between_grid_points_is_not_certified(tmp_path):
    path = tmp_path / "mismatch.py"
    path.write_text(MISMATCH_MODEL)
    s = schedule(load_model(path), "v", [1.0, 2.0, 3.0], alpha=0.0)
    assert s.verified.all()  # matched (sin(pi v) = 0) and stable at the grid points
    # stability between grid points is proven; the state bound (it needs B Kw + Bw = 0) is not
    v = np.linspace(1.0, 3.0, 201)
    s_cl, s_obs = _abscissae(s, v)
    assert s_cl.max() < 0 and s_obs.max() < 0
    assert not s.certified
    for c in s.intervals:
        assert not c.verified and "not matched" in c.reason and c.state_gain == math.inf
    assert "not matched" in s.why_not()
    assert s.interval_state_gain == math.inf
    assert not s.time_varying.verified
    # sanity: with a constant w (alpha = 0) a state bound alpha * gain would be 0, yet at v = 1.5,
    # x2' = -x2 + sin(1.5 pi) w drives x2 to -w
    p = s.plant_at(1.5)
    assert np.abs(p.B @ s.gains_at(1.5)[1] + p.Bw).max() == pytest.approx(1.0, rel=1e-12)
    tr = simulate_batch(s, v=[1.5], x0=[0.0, 0.0], w=1.0, t_final=30.0, dt=0.05)
    assert tr.x[0, -1, 1] == pytest.approx(-1.0, rel=1e-9)


# --- bad inputs ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("args", "kwargs", "match"),
    [
        (("speed", GRID), {}, "has no parameter 'speed'"),
        (("v", [5.0, 20.0, 10.0]), {}, "strictly increasing"),
        (("v", [5.0, 5.0, 10.0]), {}, "strictly increasing"),
        (("v", [30.0]), {}, "at least 2 values"),
        (
            ("v", [[5.0, 10.0]]),
            {},
            r"grid must be a non-empty 1-D list of numbers; got shape \(1, 2\)",
        ),
        (("v", [0.0, 10.0]), {}, r"parameter v = 0 m/s .* must be > 0"),
        (("v", [-5.0, 10.0]), {}, "must be > 0"),
        (("v", [5.0, math.nan, 60.0]), {}, "v = nan is not finite"),
        (("v", [5.0, math.inf]), {}, "v = inf is not finite"),
        (("v", GRID), {"alpha": -0.1}, r"alpha must be finite and >= 0; got -0.1"),
        (("v", GRID), {"alpha": math.nan}, "alpha must be finite"),
        (("v", GRID), {"observer": "adaptive"}, "observer must be 'scheduled' or 'constant'"),
        (("v", GRID), {"depth": -1}, r"depth must be an integer in \[0, 20\]"),
        (("v", GRID), {"depth": 2.5}, "depth must be a whole number; got the number 2.5"),
        (("v", GRID), {"rate_bound": -1.0}, "rate_bound must be finite and >= 0"),
        (("v", GRID), {"Q": -np.eye(2)}, "Q must be positive semidefinite"),
    ],
)
def test_bad_inputs_raise_input_error(fws, args, kwargs, match):
    with pytest.raises(InputError, match=match):
        schedule(fws, *args, **kwargs)


def test_a_linear_plant_is_refused(fws):
    with pytest.raises(InputError, match=r"schedule needs a SymbolicPlant .* got LinearPlant"):
        schedule(fws.linearize(v=30.0), "v", GRID)


# --- time-varying speed ---------------------------------------------------------------------------
def _tv_violation(s: Schedule, v: np.ndarray, rate: float = 0.0) -> float:
    """max over sampled v (and dv/dt in {-rate, 0, rate}) of lambda_max of
    P^-1/2 (Z'P + PZ) P^-1/2 / 2 - beta, Z = [[A + B K, -Bw], [L'(v) dv/dt, -L Bw]] the closed loop
    (15) in z = [x; e] with B Kw = -Bw; <= 0 when V = z'Pz proves the decay rate beta at v."""
    tv = s.time_varying
    n, nw = s.model.n, s.model.nw
    K, _, L = s.gains_at(v)
    A, B, Bw = s.model.linearize_many(v=v)
    i = np.clip(np.searchsorted(s.grid, v, side="right") - 1, 0, s.grid.size - 2)
    dL = (s.L[i + 1] - s.L[i]) / (s.grid[i + 1] - s.grid[i])[:, None, None]
    lam, V = np.linalg.eigh(tv.P)
    S = V @ np.diag(lam**-0.5) @ V.T
    worst = -math.inf
    for vdot in (-rate, 0.0, rate):
        Z = np.zeros((v.size, n + nw, n + nw))
        Z[:, :n, :n] = A + B @ K
        Z[:, :n, n:] = -Bw
        Z[:, n:, :n] = dL * vdot
        Z[:, n:, n:] = -L @ Bw
        G = Z.transpose(0, 2, 1) @ tv.P + tv.P @ Z
        worst = max(worst, float(np.linalg.eigvalsh(S @ G @ S).max() / 2.0 - tv.beta))
    return worst


def test_time_varying_certificate_of_the_4ws(sched):
    tv = sched.time_varying
    assert tv.verified, tv.reason
    assert tv.rate_bound is None and tv.observer == "scheduled"
    assert tv.beta < 0 and tv.M >= 1.0
    lam = np.linalg.eigvalsh(tv.P)
    assert lam[0] > 0
    assert tv.M >= math.sqrt(lam[-1] / lam[0]) * (1.0 - 1e-12)  # M = sqrt(cond P)
    assert tv.bound_gain == pytest.approx(tv.M / abs(tv.beta), rel=1e-15)
    # the common Lyapunov inequality holds at speeds off the grid (rate-corrected observer: no L')
    v = np.linspace(5.0, 60.0, 1101)
    assert _tv_violation(sched, v) <= LYAP_SLACK * abs(tv.beta)
    # ... and the check has teeth: a decay rate twice as fast is refuted
    fake = dataclasses.replace(sched, time_varying=dataclasses.replace(tv, beta=2.0 * tv.beta))
    assert _tv_violation(fake, v) > 0


def test_time_varying_certificate_with_a_rate_bound(fws):
    # without the rate correction the error dynamics gain L'(v) dv/dt x; |dv/dt| <= 1 m/s^2
    s = schedule(fws, "v", GRID, rate_bound=1.0)
    tv = s.time_varying
    assert tv.verified, tv.reason
    assert tv.rate_bound == 1.0
    v = np.linspace(5.0, 60.0, 551)
    assert _tv_violation(s, v, rate=1.0) <= LYAP_SLACK * abs(tv.beta)


def test_constant_observer(fws):
    s = schedule(fws, "v", GRID, observer="constant")
    assert s.observer == "constant"
    np.testing.assert_array_equal(s.L, np.broadcast_to(s.L[0], s.L.shape))  # one L everywhere
    v = np.linspace(5.0, 60.0, 1101)
    _, _, L = s.gains_at(v)
    np.testing.assert_allclose(L, np.broadcast_to(s.L[0], L.shape), rtol=INTERP_RTOL, atol=0)
    _, s_obs = _abscissae(s, v)
    assert s_obs.max() < 0  # -L Bw(v) Hurwitz at every sampled v
    assert s.certified, s.why_not()
    assert _interval_violations(s) == []


def test_constant_observer_time_varying_certificate_on_a_fine_grid(fws):
    # the one ~200-point schedule of this file: the common Lyapunov proof needs finer pieces
    s = schedule(fws, "v", np.linspace(5.0, 60.0, 200), observer="constant")
    tv = s.time_varying
    assert s.certified and tv.verified, tv.reason
    assert tv.observer == "constant" and tv.rate_bound is None
    v = np.linspace(5.0, 60.0, 1101)
    assert _tv_violation(s, v) <= LYAP_SLACK * abs(tv.beta)


def test_progress_is_reported_in_order(fws):
    calls: list[tuple[float, str]] = []
    schedule(fws, "v", GRID[:4], progress=lambda f, stage: calls.append((f, stage)))
    fractions = [f for f, _ in calls]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert len(calls) >= 4
    assert all(isinstance(stage, str) and stage for _, stage in calls)
