"""Certificate.error_envelope and Certificate.state_envelope with figures away from 1.

The envelopes are the time-domain curves of the report (its figures and its simulated check):
eq. (8) for ||e(t)||, and for ||x(t)|| the smaller of the cascade of the proof of Corollary 2 and
the invariant ellipsoid of (15). With M = 1, ||x0|| = 1 and ||B Kw|| = 1 a product and a quotient
by them agree, so here every factor differs from 1 (M, M0, ||B Kw||, ||x0||, ||e0||, alpha, the
rates) and each envelope is compared with a reference computed another way: the convolution of
eq. (8) by scipy quadrature, the cascade's convolution by quadrature or exactly in mpmath, and the
ellipsoid's V0 = z0' Q^-1 z0 and lambda_max(Q_xx) in mpmath (50 digits) from the float Q.

The certificates' figures are replaced (dataclasses.replace) where a real plant would not give
them: the envelopes are functions of those figures, whatever proved them.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import mpmath
import numpy as np
import pytest
from _envelopes import cascade, quad

import qfi_opt
from qfi_opt import certify, design

#: Relative agreement of a closed form with its quadrature (scipy's quad at epsrel 1e-13).
QUAD_RTOL = 1e-10
#: The ellipsoid envelope's allowance for the rounding of V0 and lambda_max(Q_xx): each is
#: inflated by 1e-9 relative, so the envelope lies at least ~1e-9 above the exact value at t = 0
#: (asserted: 5e-10) and at most this far above it at any t.
ALLOWANCE_MAX = 1e-8
ALLOWANCE_MIN_AT_0 = 5e-10
EPS = float(np.finfo(np.float64).eps)


@functools.cache
def _certificate(model: str) -> qfi_opt.Certificate:
    return certify(design(qfi_opt.load_model(model).linearize()), alpha=0.7)


def _with(c: qfi_opt.Certificate, **figures: float) -> qfi_opt.Certificate:
    """``c`` with the observer's M, beta, alpha, ||B Kw|| and the closed loop's M0, beta0 set."""
    loop = {k[:-1]: figures.pop(k) for k in ("M0", "beta0") if k in figures}
    cl = dataclasses.replace(c.closed_loop, **loop)
    return dataclasses.replace(c, closed_loop=cl, **figures)


# --- error_envelope: eq. (8) ---------------------------------------------------------------------
@pytest.mark.parametrize(
    ("M", "beta", "alpha", "e0"),
    [
        (2.5, -0.3, 0.35, 0.4),
        (7.0, -4.0, 3.0, 6.0),
        (1.6, -0.05, 1.7, 0.0),
        (3.3, -11.0, 0.02, 2.5),
    ],
)
def test_error_envelope_is_eq_8_for_figures_away_from_one(M, beta, alpha, e0):
    c = _with(_certificate("four_wheel_steering"), M=M, beta=beta, alpha=alpha)
    for tau in (0.0, 0.02, 0.3, 1.0, 4.0, 30.0):
        t = tau / abs(beta)
        # eq. (8): ||e(t)|| <= M e^{beta t} e0 + int_0^t M e^{beta (t - s)} alpha ds
        conv = quad(lambda s, t=t: M * math.exp(beta * (t - s)) * alpha, t)
        want = M * math.exp(beta * t) * e0 + conv
        got = float(c.error_envelope(np.array([t]), e0)[0])
        assert got == pytest.approx(want, rel=QUAD_RTOL, abs=1e-300), (tau, got, want)
    # and the ultimate bound of eq. (9), alpha M / |beta|, far beyond the transient
    far = float(c.error_envelope(np.array([60.0 / abs(beta)]), e0)[0])
    assert far == pytest.approx(alpha * M / abs(beta), rel=1e-12)


# --- state_envelope: the cascade -----------------------------------------------------------------
CASCADES = {
    # the certified 4WS itself: ||B Kw|| = 1.80 (M, M0 = 1 to rounding)
    "4ws": {},
    "observer slower": {"M": 2.5, "beta": -0.6, "M0": 1.7, "BKw_norm": 3.2},
    "observer faster": {"M": 4.0, "beta": -9.0, "M0": 2.2, "beta0": -0.8, "BKw_norm": 0.45},
}


@pytest.mark.parametrize("name", list(CASCADES))
def test_state_envelope_cascade_is_the_convolution_for_figures_away_from_one(name):
    c = _with(_certificate("four_wheel_steering"), **CASCADES[name])
    c = dataclasses.replace(c, ellipsoid_Q=None)
    assert c.closed_loop.verified and math.isfinite(c.state_bounds["cascade"])
    x0, e0 = np.array([2.4, -3.2]), np.array([-1.5])  # ||x0|| = 4, ||e0|| = 1.5
    slow = 1.0 / min(abs(c.beta), abs(c.closed_loop.beta))
    for tau in (0.0, 0.05, 0.4, 1.5, 6.0):
        t = tau * slow
        want = cascade(c, t, 4.0, 1.5)
        got = float(c.state_envelope(np.array([t]), x0, e0)[0])
        assert got == pytest.approx(want, rel=QUAD_RTOL), (tau, got, want)


def _phi_exact(b: float, b0: float, t: float) -> mpmath.mpf:
    """int_0^t e^{b0 (t-s)} e^{b s} ds = (e^{b t} - e^{b0 t}) / (b - b0) for the float rates."""
    B, B0, T = mpmath.mpf(b), mpmath.mpf(b0), mpmath.mpf(t)
    if B == B0:
        return T * mpmath.exp(B * T)
    return (mpmath.exp(B * T) - mpmath.exp(B0 * T)) / (B - B0)


@pytest.mark.parametrize("b0", [-40.0, -1.0, -0.3, -0.02])
def test_state_envelope_with_nearly_equal_fast_or_slow_rates_is_the_convolution(b0):
    """The coupling term's int_0^t e^{b0 (t-s)} e^{b s} ds at every gap between the rates, from
    equal to far apart, to a few ulps of the exact value: the closed form
    (e^{bt} - e^{b0 t}) / (b - b0) would cancel (relative error ~1e-16 / (|b - b0| t), below the
    curve it bounds by up to ~3e-7 at gaps just over 1e-9), e^{m t} expm1 does not."""
    base = _with(_certificate("four_wheel_steering"), M=2.5, M0=1.7, beta0=b0, BKw_norm=3.2)
    base = dataclasses.replace(base, ellipsoid_Q=None)
    x0, e0 = np.array([2.4, -3.2]), np.array([6.0])
    cl = base.closed_loop
    rels = (0.0, 1e-11, -1e-11, 1e-9, -1e-9, 2e-9, 5e-9, -5e-9, 3e-10, 1e-6, -1e-6, 0.5, -0.5, 9.0)
    with mpmath.workdps(50):
        for rel in rels:
            c = dataclasses.replace(base, beta=b0 * (1 + rel))
            for tau in (0.4, 1.0, 2.0, 4.0, 40.0):
                t = tau / abs(b0)
                phi = _phi_exact(c.beta, b0, t)
                transient = cl.M * mpmath.exp(mpmath.mpf(b0) * t) * 4.0
                coupling = cl.M * c.BKw_norm * c.M * 6.0 * phi
                want = float(c.state_bounds["cascade"] + transient + coupling)
                got = float(c.state_envelope(np.array([t]), x0, e0)[0])
                assert got == pytest.approx(want, rel=1e-13), (rel, tau, got, want)
    # far apart and late: e^{b0 t} underflows while e^{b t} expm1 stays finite
    c = dataclasses.replace(base, beta=b0 / 40.0)
    late = c.state_envelope(np.array([2000.0 / abs(b0)]), x0, e0)
    assert np.isfinite(late).all()


# --- state_envelope: the invariant ellipsoid -------------------------------------------------------
def _ellipsoid_exact(c: qfi_opt.Certificate, t: float, z0: np.ndarray) -> mpmath.mpf:
    """sqrt(lambda_max(Q_xx) (e^{-lam t} V0 + alpha^2 (1 - e^{-lam t}))), V0 = z0' Q^-1 z0, in
    mpmath from the float Q (call inside mpmath.workdps)."""
    n = c.design.plant.n
    Q = mpmath.matrix(c.ellipsoid_Q.tolist())
    z = mpmath.matrix(z0.tolist())
    V0 = (z.T * mpmath.lu_solve(Q, z))[0]
    qx = max(mpmath.eigsy(Q[:n, :n], eigvals_only=True))
    decay = mpmath.exp(-mpmath.mpf(c.ellipsoid_rate) * mpmath.mpf(t))
    return mpmath.sqrt(qx * (decay * V0 + mpmath.mpf(c.alpha) ** 2 * (1 - decay)))


@pytest.mark.parametrize("model", ["four_wheel_steering", "scalar_input"])
@pytest.mark.parametrize("alpha", [0.7, 2.3])
def test_state_envelope_ellipsoid_is_at_least_the_exact_value_and_at_most_its_allowance(
    model, alpha
):
    c = _certificate(model)
    assert math.isfinite(c.state_bounds["ellipsoid"]) and c.ellipsoid_rate is not None
    c = dataclasses.replace(c, alpha=alpha, state_bounds={**c.state_bounds, "cascade": math.inf})
    n, nw = c.design.plant.n, c.design.plant.nw
    rng = np.random.default_rng(15)
    with mpmath.workdps(50):
        for k in range(12):
            x0 = rng.normal(size=n) * 10.0 ** rng.uniform(-1, 1)
            e0 = rng.normal(size=nw) * 10.0 ** rng.uniform(-1, 1)
            z0 = np.concatenate([x0, e0])
            for tau in (0.0, 0.3, 2.0, 20.0):
                t = tau / c.ellipsoid_rate
                exact = _ellipsoid_exact(c, t, z0)
                got = float(c.state_envelope(np.array([t]), x0, e0)[0])
                assert mpmath.mpf(got) >= exact, (k, tau, got, exact)
                assert got <= float(exact) * (1 + ALLOWANCE_MAX), (k, tau, got, exact)
                if tau == 0.0:  # sqrt(lambda_max V0): both float figures carry their allowance
                    assert got >= float(exact) * (1 + ALLOWANCE_MIN_AT_0), (k, got, exact)
