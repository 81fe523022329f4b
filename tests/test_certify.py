"""certify(): M, beta (Theorem 1), the error bound (eq. (9)), the state bounds of (15), and that no
corrupted or inaccurate solver answer ever becomes a verified claim."""

from __future__ import annotations

import dataclasses
import importlib
import math
import types

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

import qfi_opt
from qfi_opt import InputError, LinearPlant, QfiError, certify, design
from qfi_opt import lmi as lmi_module
from qfi_opt import sdp as sdp_module

certify_module = importlib.import_module("qfi_opt.certify")  # qfi_opt.certify is the function

#: The paper's example 5.1 certificate is exact: M = 1, beta = -L Bw = -0.25. What certify returns
#: is inflated by its rigorous rounding margins (~1e-9 relative), far inside this.
CERT_ATOL = 1e-6
#: A simulated trajectory may exceed a proven bound only by the integrator's error.
SIM_RTOL = 1e-6
#: Relative error of the trapezoidal integrals of |c' h(s)| below (a lower bound must not be
#: inflated by quadrature error: we shrink it by this much before comparing).
QUAD_RTOL = 1e-3
#: ODE integrator tolerances (DOP853).
ODE_RTOL, ODE_ATOL = 1e-10, 1e-13
#: ||exp(F t)|| on a grid against a proven envelope: expm and the 2-norm are accurate to a few ulps.
ENVELOPE_RTOL = 1e-9
#: Two float evaluations of one closed-form expression.
ROUNDING_RTOL = 1e-12
#: A simulated final value against its t -> inf limit: the slowest mode, exp(-t/4), has decayed to
#: ~1e-7 at t = 60 and to ~1e-9 at t = 80.
FINAL_VALUE_RTOL = 1e-5
#: ... and a limit of 0 (Corollary 2) at t = 80: |x| ~ 4.25 e^{-20} / 4 ~ 2e-9.
SETTLED_ATOL = 1e-6

SQRT17 = math.sqrt(17.0)  # |a + b K| of example 5.1: a + b K = -sqrt(17) (see test_design.py)


# --- helpers -------------------------------------------------------------------------------


def simulate(
    d: qfi_opt.Design, w, x0, t_final: float, p0=None, points: int = 2001, compensate: bool = True
):
    """Plant (1) + observer (2) + law (3), integrated with scipy: t, x, e = w_hat - w.

    ``w(t)`` returns the disturbance (nw,). ``p0`` defaults to w(0) - L x0, i.e. e(0) = 0.
    ``compensate=False`` is the plain LQR loop u = K x (the paper's dashed lines).
    """
    p = d.plant
    A, B, Bw, K, Kw, L = p.A, p.B, p.Bw, d.K, d.Kw, d.L
    n = p.n
    x0 = np.asarray(x0, dtype=float)
    p0 = np.asarray(w(0.0) - L @ x0 if p0 is None else p0, dtype=float)

    def rhs(t, z):
        x, q = z[:n], z[n:]
        w_hat = q + L @ x
        u = K @ x + (Kw @ w_hat if compensate else 0.0)
        xdot = A @ x + B @ u + Bw @ w(t)
        qdot = -L @ Bw @ (q + L @ x) - L @ (A @ x + B @ u)
        return np.concatenate([xdot, qdot])

    ts = np.linspace(0.0, t_final, points)
    sol = scipy.integrate.solve_ivp(
        rhs,
        (0.0, t_final),
        np.concatenate([x0, p0]),
        t_eval=ts,
        method="DOP853",
        rtol=ODE_RTOL,
        atol=ODE_ATOL,
    )
    assert sol.success, sol.message
    x, q = sol.y[:n].T, sol.y[n:].T
    e = q + x @ L.T - np.array([w(t) for t in ts])
    return ts, x, e


def loop_matrices(d: qfi_opt.Design):
    """Acl, G, C of the closed loop (15): z = [x; e], z' = Acl z + G dw/dt, x = C z."""
    p = d.plant
    n, nw = p.n, p.nw
    Acl = np.block([[p.A + p.B @ d.K, p.B @ d.Kw], [np.zeros((nw, n)), -d.L @ p.Bw]])
    G = np.vstack([np.zeros((n, nw)), -np.eye(nw)])
    C = np.hstack([np.eye(n), np.zeros((n, nw))])
    return Acl, G, C


def reachable_state_norm(d: qfi_opt.Design, alpha: float, direction, points: int = 4000) -> float:
    """alpha * int_0^inf ||c' C exp(Acl s) G|| ds: reached (in the limit) by the input
    dw/dt(tau) = alpha h(T - tau)'c / ||h(T - tau)'c||, so every valid bound on limsup ||x||
    must be at least this. Trapezoidal rule on [0, 40 / decay] by exact steps exp(Acl ds)."""
    Acl, G, C = loop_matrices(d)
    decay = -float(np.max(np.linalg.eigvals(Acl).real))
    c = np.asarray(direction, dtype=float)
    c = c / np.linalg.norm(c)
    ds = 40.0 / decay / (points - 1)
    step = scipy.linalg.expm(Acl * ds)
    Z = G.copy()
    vals = np.empty(points)
    for k in range(points):
        vals[k] = np.linalg.norm(c @ C @ Z)
        Z = step @ Z
    return alpha * float(np.trapezoid(vals, dx=ds))


def check_certificate_against_plant(c: qfi_opt.Certificate, check_envelope) -> None:
    """Every verified figure of a certificate, recomputed from the plant in float64."""
    d = c.design
    assert c.M >= 1.0 and c.beta < 0.0
    assert check_envelope(d.observer_matrix, c.M, c.beta) <= 1.0 + ENVELOPE_RTOL
    cl = c.closed_loop
    assert cl.M >= 1.0 and cl.beta < 0.0
    assert check_envelope(d.closed_loop, cl.M, cl.beta) <= 1.0 + ENVELOPE_RTOL
    # Theorem 1 / eq. (9): error_bound = alpha M / |beta| (rounded up)
    assert c.error_bound >= c.alpha * c.M / abs(c.beta)
    assert math.isclose(c.error_bound, c.alpha * c.M / abs(c.beta), rel_tol=ROUNDING_RTOL)
    # the margins are proven lower bounds of positive quantities
    assert c.observer.margin > 0 and c.observer.p_min > 0
    assert cl.margin > 0 and cl.p_min > 0


# --- Example 5.1 ---------------------------------------------------------------------------


def test_example_5_1_certificate(scalar_certificate, check_envelope):
    c = scalar_certificate
    # paper sec. 5.1: -L Bw = -0.25 is a scalar, so ||exp(-L Bw t)|| = exp(-0.25 t): M = 1,
    # beta = -0.25 exactly, and the error bound (9) is alpha M / |beta| = 4 alpha
    assert c.verified
    assert abs(c.M - 1.0) <= CERT_ATOL and c.M >= 1.0
    assert abs(c.beta - (-0.25)) <= CERT_ATOL
    assert abs(c.error_bound - 4.0) <= 4.0 * CERT_ATOL
    assert c.closed_loop.verified
    assert abs(c.closed_loop.M - 1.0) <= CERT_ATOL
    assert abs(c.closed_loop.beta + SQRT17) <= CERT_ATOL * SQRT17
    check_certificate_against_plant(c, check_envelope)


@pytest.mark.parametrize("alpha", [0.0, 0.5, 2.5])
def test_example_5_1_error_bound_scales_with_alpha(scalar_design, alpha):
    c = certify(scalar_design, alpha=alpha, ellipsoid=False)
    assert c.verified and c.alpha == alpha
    assert abs(c.error_bound - 4.0 * alpha) <= 4.0 * alpha * CERT_ATOL  # eq. (9), M=1, beta=-1/4
    # cascade bound (proof of Corollary 2): M0 ||B Kw|| / |beta0| * error_bound, M0 = 1
    assert abs(c.state_bounds["cascade"] - 4.0 * alpha / SQRT17) <= 4.0 * alpha * CERT_ATOL


def test_example_5_1_state_bounds(scalar_certificate, scalar_design):
    c = scalar_certificate
    alpha = 1.0
    # cascade: |B Kw| * (alpha M / |beta|) / |a + b K| with M0 = 1 for a scalar loop
    # = 1 * 4 / sqrt(17) = 0.97014...
    closed = abs(4.0 * -0.25) * (alpha * 1.0 / 0.25) / SQRT17
    assert c.state_bounds["cascade"] >= closed
    assert math.isclose(c.state_bounds["cascade"], closed, rel_tol=CERT_ATOL)
    assert c.state_bound == min(c.state_bounds.values())
    # the reachable worst case alpha int_0^inf |C exp(Acl s) G| ds: for this loop h(s) > 0, so
    # it is reached by dw/dt = alpha; in closed form |b Kw| / (sqrt(17) * 0.25), the same as
    # the cascade bound (the cascade bound is tight here)
    worst = reachable_state_norm(scalar_design, alpha, [1.0])
    assert math.isclose(worst, closed, rel_tol=QUAD_RTOL)
    assert c.state_bounds["ellipsoid"] >= worst * (1.0 - QUAD_RTOL)
    assert c.state_bounds["ellipsoid"] >= closed  # the ellipsoid cannot beat the true worst case
    assert c.state_bounds["ellipsoid"] <= 1.1 * closed  # ...and is not vacuous either
    assert c.ellipsoid_Q is not None and c.ellipsoid_rate > 0


def test_example_5_1_simulated_worst_case(scalar_design, scalar_certificate):
    c = scalar_certificate
    alpha = c.alpha
    # w = 5 + alpha t: unbounded w, ||dw/dt|| = alpha, the worst case of this loop (h > 0)
    _, x, e = simulate(scalar_design, lambda t: np.array([5.0 + alpha * t]), [0.0], 60.0)
    assert np.all(np.abs(x[:, 0]) <= c.state_bound * (1.0 + SIM_RTOL))
    assert np.all(np.abs(e[:, 0]) <= c.error_bound * (1.0 + SIM_RTOL))
    # ... and the bounds are reached: x -> 4 alpha / sqrt(17), e -> -4 alpha (e' = -e/4 - alpha)
    assert math.isclose(x[-1, 0], 4.0 * alpha / SQRT17, rel_tol=FINAL_VALUE_RTOL)
    assert math.isclose(e[-1, 0], -4.0 * alpha, rel_tol=FINAL_VALUE_RTOL)


def test_example_5_1_constant_disturbance_is_rejected(scalar_design):
    # paper Fig. 2: x(0) = 3, w = 5 (constant). QFI: x -> 0 (Corollary 2); LQR alone: x -> the
    # equilibrium of x' = -sqrt(17) x + 5, i.e. 5 / sqrt(17)
    w = lambda t: np.array([5.0])  # noqa: E731
    # (e(0) = L x(0) - 5 = -4.25 decays as exp(-t / 4): |e(80)| ~ 1e-8)
    _, x, _ = simulate(scalar_design, w, [3.0], 80.0, p0=[0.0])
    assert abs(x[-1, 0]) < SETTLED_ATOL
    _, x_lqr, _ = simulate(scalar_design, w, [3.0], 80.0, p0=[0.0], compensate=False)
    assert math.isclose(x_lqr[-1, 0], 5.0 / SQRT17, rel_tol=FINAL_VALUE_RTOL)


def test_envelopes_bound_the_transient(scalar_design, scalar_certificate):
    c = scalar_certificate
    alpha = c.alpha
    w = lambda t: np.array([2.0 + alpha * np.sin(t)])  # noqa: E731  ||dw/dt|| <= alpha
    ts, x, e = simulate(scalar_design, w, [3.0], 40.0, p0=[0.0])  # e(0) = 0 - 2 = -2
    e0 = abs(e[0, 0])
    assert np.all(np.abs(e[:, 0]) <= c.error_envelope(ts, e0) * (1.0 + SIM_RTOL))  # eq. (8)
    env = c.state_envelope(ts, np.array([3.0]), e[0])
    assert np.all(np.isfinite(env))
    assert np.all(np.abs(x[:, 0]) <= env * (1.0 + SIM_RTOL) + ODE_ATOL)


# --- the 4WS vehicle -----------------------------------------------------------------------


def test_fws_certificate(fws_certificate, check_envelope):
    c = fws_certificate
    assert c.verified
    check_certificate_against_plant(c, check_envelope)
    assert all(math.isfinite(v) for v in c.state_bounds.values())


@pytest.mark.parametrize("omega", [0.3, 2.0, 8.0])
def test_fws_simulation_inside_the_bounds(fws_design, fws_certificate, omega):
    c = fws_certificate
    alpha = c.alpha
    # w = w0 + (alpha / omega) sin(omega t): ||dw/dt|| = alpha |cos(omega t)| <= alpha
    w = lambda t: np.array([0.3 + alpha / omega * np.sin(omega * t)])  # noqa: E731
    _, x, e = simulate(fws_design, w, [0.0, 0.0], 30.0)
    xn = np.linalg.norm(x, axis=1)
    # zero initial conditions: the ultimate bounds hold at every t
    assert np.max(xn) <= c.state_bound * (1.0 + SIM_RTOL)
    assert np.max(np.abs(e[:, 0])) <= c.error_bound * (1.0 + SIM_RTOL)
    assert np.max(xn) > 0.0


def test_fws_state_bound_is_at_least_the_reachable_worst_case(fws_design, fws_certificate):
    c = fws_certificate
    for direction in ([1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [1.0, -1.0]):
        worst = reachable_state_norm(fws_design, c.alpha, direction)
        assert worst > 0
        for bound in c.state_bounds.values():
            assert bound >= worst * (1.0 - QUAD_RTOL)


# --- invariants over random plants ---------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_random_plants_certificate_invariants(data, matched_plants, check_envelope):
    plant = data.draw(matched_plants)
    alpha = data.draw(st.floats(0.1, 10.0))
    d = design(plant, Q=np.eye(plant.n), R=np.eye(plant.m))
    c = certify(d, alpha=alpha)
    assert c.verified
    check_certificate_against_plant(c, check_envelope)
    assert math.isfinite(c.state_bound)
    for i in range(plant.n):
        direction = np.eye(plant.n)[i]
        worst = reachable_state_norm(d, alpha, direction, points=2000)
        assert c.state_bound >= worst * (1.0 - QUAD_RTOL)


# --- bad input -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("alpha", "pattern"),
    [
        (-1.0, r"alpha \(the bound on \|\|dw/dt\|\|\) must be finite and >= 0; got -1"),
        (-1e-300, r"must be finite and >= 0"),
        (math.nan, r"must be finite and >= 0; got nan"),
        (math.inf, r"must be finite and >= 0; got inf"),
        ("fast", r"alpha must be a number; got the text 'fast'"),
        (None, r"alpha must be a number; got None"),
    ],
)
def test_bad_alpha(scalar_design, alpha, pattern):
    with pytest.raises(InputError, match=pattern):
        certify(scalar_design, alpha=alpha)


@pytest.mark.parametrize("w_max", [-1.0, math.nan, math.inf])
def test_bad_w_max(scalar_design, w_max):
    with pytest.raises(InputError, match=r"w_max \(the bound on \|\|w\|\|\) must be finite"):
        certify(scalar_design, alpha=1.0, w_max=w_max)


def test_certify_needs_a_design(scalar_plant):
    with pytest.raises(InputError, match=r"certify needs a Design; got LinearPlant"):
        certify(scalar_plant, alpha=1.0)  # type: ignore[arg-type]


# --- a mismatched disturbance --------------------------------------------------------------


@pytest.fixture(scope="module")
def mismatched_design() -> qfi_opt.Design:
    # Bw = [0, 1]' is not in range(B) = span [1, 1]' (residual 1/sqrt(2), see test_plant.py)
    plant = LinearPlant(np.diag([1.0, -1.0]), [[1.0], [1.0]], [[0.0], [1.0]])
    return design(plant, Q=np.eye(2), R=1.0, allow_mismatch=True)


def test_mismatched_certificate_claims_no_state_bound_without_w_max(mismatched_design):
    c = certify(mismatched_design, alpha=1.0)
    assert c.state_bound == math.inf and c.state_bounds == {"cascade": math.inf}
    assert any("mismatched disturbance" in n and "needs w_max" in n for n in c.notes)
    assert any("||B Kw + Bw|| = 0.707" in n for n in c.notes)
    assert c.w_max is None
    # the observer does not depend on the matching: Theorem 1 still holds
    assert c.verified and math.isfinite(c.error_bound)


def test_mismatched_certificate_with_w_max(mismatched_design):
    alpha, w_max = 0.5, 2.0
    c = certify(mismatched_design, alpha=alpha, w_max=w_max)
    assert math.isfinite(c.state_bound) and c.w_max == w_max
    assert any("w_max = 2" in n for n in c.notes)
    # a worst-ish case: |w| <= w_max and |dw/dt| <= alpha, slow enough to pass the loop
    omega = alpha / w_max
    w = lambda t: np.array([w_max * np.sin(omega * t)])  # noqa: E731
    _, x, e = simulate(mismatched_design, w, [0.0, 0.0], 3.0 * 2.0 * np.pi / omega, points=4001)
    assert np.max(np.linalg.norm(x, axis=1)) <= c.state_bound * (1.0 + SIM_RTOL)
    assert np.max(np.abs(e)) <= c.error_bound * (1.0 + SIM_RTOL)
    # x depends on w itself: the bound grows with w_max
    assert certify(mismatched_design, alpha=alpha, w_max=4.0).state_bound > c.state_bound


# --- solver answers that must not be believed ----------------------------------------------


@pytest.fixture(scope="module")
def nonnormal_design() -> qfi_opt.Design:
    """-L Bw = -[[1, 10], [0, 2]]: Hurwitz, but its symmetric part is indefinite, so P = I proves
    nothing and the decay-rate LMI has to provide M > 1."""
    plant = LinearPlant([[1.0, 2.0], [0.0, -1.0]], np.eye(2), np.eye(2))
    return design(plant, Q=np.eye(2), R=np.eye(2), L=[[1.0, 10.0], [0.0, 2.0]])


def test_nonnormal_observer_needs_the_lmi(nonnormal_design, check_envelope):
    c = certify(nonnormal_design, alpha=1.0)
    assert c.verified and c.observer.method == "decay-rate LMI"
    # any valid M is at least sup_t ||exp(-L t)|| e^{-beta t} >= sup_t ||exp(-L t)|| = 2.563...
    # (scipy expm on a grid of [0, 10], step 0.002): M = 1 is impossible
    assert c.M >= 2.56
    check_certificate_against_plant(c, check_envelope)
    # beta between the spectral abscissa -1 and 0, chosen to make M / |beta| small
    assert -1.0 < c.beta < 0.0


def _corruptions():
    rng = np.random.default_rng(11)
    flip = np.array([[0.0, 1.0], [1.0, 0.0]])
    return {
        "off-diagonal": lambda P: P + 0.5 * np.abs(P).max() * flip,
        "negated": lambda P: -P,
        "nan": lambda P: np.where(np.eye(2) > 0, P, np.nan),
        "identity": lambda P: np.eye(2),
        "noise": lambda P: P + 0.2 * np.abs(P).max() * rng.normal(size=P.shape),
        "rank-one": lambda P: np.outer(P[:, 0], P[:, 0]),
        "scaled": lambda P: 1e-12 * P,
        "diagonal": lambda P: np.diag(np.diag(P)),
    }


@pytest.fixture
def clarabel_status(monkeypatch):
    """Make every Clarabel solve end with a given status (its real answer kept), or raise."""
    original = sdp_module.run_clarabel

    def install(status: str | None = None, error: bool = False) -> None:
        def run(q, A, b, cones):
            if error:
                return original(q, A, b, [])  # malformed cones: Clarabel raises inside
            sol = original(q, A, b, cones)
            return types.SimpleNamespace(
                x=sol.x, status=status, iterations=sol.iterations, solve_time=sol.solve_time
            )

        monkeypatch.setattr(sdp_module, "run_clarabel", run)

    return install


@pytest.mark.parametrize("corruption", list(_corruptions()))
def test_corrupted_decay_lmi_answers_never_verify_a_wrong_bound(
    monkeypatch, nonnormal_design, check_envelope, corruption
):
    corrupt = _corruptions()[corruption]
    original = lmi_module.decay_lmi

    def decay_lmi(F, beta):
        res = original(F, beta)
        P = np.stack([corrupt(P) for P in res.values["P"]])
        return dataclasses.replace(res, values={**res.values, "P": P})

    monkeypatch.setattr(lmi_module, "decay_lmi", decay_lmi)
    c = certify(nonnormal_design, alpha=1.0)
    if c.verified:
        check_certificate_against_plant(c, check_envelope)
    else:
        assert c.error_bound == math.inf


@pytest.mark.parametrize("factor", [0.5, 0.9, 0.999])
def test_shrunk_ellipsoid_is_rejected(monkeypatch, scalar_design, factor):
    # a Q smaller than the LMI's would give a state bound below the true worst case
    original = certify_module.ellipsoid_Q

    def ellipsoid_Q(F, lam, n, eps=1e-8):
        return factor * original(F, lam, n, eps)

    monkeypatch.setattr(certify_module, "ellipsoid_Q", ellipsoid_Q)
    c = certify(scalar_design, alpha=1.0)
    worst = 4.0 / SQRT17  # the reachable worst case of example 5.1 (test_example_5_1_state_bounds)
    assert c.state_bounds["ellipsoid"] == math.inf or c.state_bounds["ellipsoid"] >= worst
    assert c.state_bound >= worst * (1.0 - CERT_ATOL)


@pytest.mark.parametrize("status", ["AlmostSolved", "MaxIterations", "InsufficientProgress"])
def test_inaccurate_solver_answers_are_not_used(
    clarabel_status, scalar_design, nonnormal_design, check_envelope, status
):
    clarabel_status(status)
    # example 5.1 needs no solver: P = 1 proves M and beta, and the invariant ellipsoid's optimum
    # at each rate is the solution of a Lyapunov equation
    c = certify(scalar_design, alpha=1.0)
    assert c.verified and c.observer.method == "identity"
    assert c.state_bounds["ellipsoid"] >= 4.0 / SQRT17  # the reachable worst case
    assert math.isfinite(c.state_bound)
    # the non-normal observer: no LMI answer may be used; only the solver-free Lyapunov-equation
    # candidate can still prove something, and what it proves holds
    c = certify(nonnormal_design, alpha=1.0)
    assert c.observer.method != "decay-rate LMI"
    if c.verified:
        check_certificate_against_plant(c, check_envelope)


def test_solver_exceptions_are_failures(clarabel_status, nonnormal_design, check_envelope):
    clarabel_status(error=True)
    c = certify(nonnormal_design, alpha=1.0)
    assert c.observer.method != "decay-rate LMI"
    if c.verified:
        check_certificate_against_plant(c, check_envelope)


def test_not_hurwitz_is_refused():
    F = qfi_opt.verify.exact(np.array([[0.5, 0.0], [0.0, -1.0]]))
    with pytest.raises(QfiError, match=r"not Hurwitz \(spectral abscissa 0\.5\)"):
        certify_module.decay_bound(F)


# an LQR loop with ||K|| ~ 500 (eigenvector condition ~ 1e5): Clarabel fails on every
# decay-rate LMI, but the Lyapunov equation's P verifies
def test_ill_conditioned_loop_is_certified():
    # the random plant of seed 1501 (n = 5, m = 1; relative PBH singular value 0.099)
    rng = np.random.default_rng(1501)
    n, m = int(rng.integers(1, 6)), int(rng.integers(1, 4))
    nw = int(rng.integers(1, min(n, m) + 1))
    shift = rng.uniform(-1, 2)
    A = rng.normal(size=(n, n)) + shift * np.eye(n)
    B = rng.normal(size=(n, m))
    plant = LinearPlant(A, B, B @ rng.normal(size=(m, nw)))
    assert (n, m) == (5, 1)
    c = certify(design(plant, Q=np.eye(n), R=np.eye(m)), alpha=1.0, ellipsoid=False)
    assert c.verified
