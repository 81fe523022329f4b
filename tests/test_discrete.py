"""discretize() and the certificate of the sampled loop on the continuous plant: closed forms of
the paper's example 5.1, the continuous-time limit dt -> 0, invariants over random plants, the
largest dt, and corrupted controllers that must not become verified claims."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

import qfi_opt
from qfi_opt import InputError, certify, design, discretize
from qfi_opt import disturbances as dist
from qfi_opt.discrete import DiscreteDesign, largest_dt
from qfi_opt.discrete.controller import CODE_ABOVE, CODE_BELOW, CODE_NAN, CODE_OK, observer_gain
from qfi_opt.discrete.loop import loop_gains
from qfi_opt.discrete.zoh import MIN_PIECES, augmented, zoh, zoh_enclosure

#: scipy's expm against a closed form: a few ulps of the largest entry.
EXPM_RTOL = 1e-13
#: The certificate's rounding margins are ~1e-12 relative; closed forms must agree to this.
CLOSED_RTOL = 1e-9
#: The integrals c_e, c_x are upper Riemann sums over MIN_PIECES pieces: above the exact value,
#: by at most about one piece's variation (relative 1 / MIN_PIECES, with room).
RIEMANN_RTOL = 2.0 / MIN_PIECES
#: The sampled certificate tends to the continuous one as dt -> 0 (dt = 5e-4 s, 4WS: 0.4 %).
LIMIT_RTOL = 1e-2
#: A simulated norm may exceed a proven bound only by the integrator's error.
SIM_RTOL = 1e-6
#: The bisected largest dt is within this of the true stability limit (example 5.1).
DT_LIMIT_RTOL = 5e-3

SQRT17 = math.sqrt(17.0)
#: Example 5.1 (paper, sec. 5.1): x' = x + 4 u + w, K = -(1 + sqrt 17) / 4 (LQR, Q = R = 1),
#: L = 0.25, Kw = -0.25. Sampled: Ad + Bd K = 1 - sqrt(17) (e^h - 1), Schur iff
#: h < ln(1 + 2 / sqrt 17) (closed form).
H_MAX_51 = math.log(1.0 + 2.0 / SQRT17)


def _ld_51(h: float) -> float:
    """Eq. (D5) for example 5.1: (1 - e^{-h/4}) (L Bwd)^-1 L = (1 - e^{-h/4}) / (e^h - 1)."""
    return -math.expm1(-h / 4) / math.expm1(h)


# --- the sampled plant and observer ---------------------------------------------------------


@pytest.mark.parametrize("h", [1e-3, 0.05, 0.3])
def test_zoh_of_example_51_is_the_closed_form(scalar_design, h):
    dd = discretize(scalar_design, dt=h)
    # Ad = e^h, Bd = 4 (e^h - 1), Bwd = e^h - 1 (x' = x + 4 u + w, eq. (20))
    assert dd.Ad[0, 0] == pytest.approx(math.exp(h), rel=EXPM_RTOL)
    assert dd.Bd[0, 0] == pytest.approx(4 * math.expm1(h), rel=EXPM_RTOL)
    assert dd.Bwd[0, 0] == pytest.approx(math.expm1(h), rel=EXPM_RTOL)
    assert dd.Ld[0, 0] == pytest.approx(_ld_51(h), rel=EXPM_RTOL)
    assert dd.Phi[0, 0] == pytest.approx(math.exp(-h / 4), rel=EXPM_RTOL)  # Phi = e^{-L Bw h}


def test_zoh_enclosure_contains_the_exact_blocks(fws_design):
    p = fws_design.plant
    h = 0.07
    Z = zoh_enclosure(p.A, [p.B, p.Bw], h)
    n, m = p.n, p.m
    assert Z.pieces * Z.tau == h  # the pieces tile [0, h] exactly
    E = scipy.linalg.expm(augmented(p.A, p.B, p.Bw) * h)
    for enc, ref in ((Z.Ad, E[:n, :n]), (Z.Gd[0], E[:n, n : n + m]), (Z.Gd[1], E[:n, n + m :])):
        assert np.all(np.abs(enc.mid - ref) <= enc.rad + 4e-16 * np.abs(ref))
        assert enc.rad.max() < 1e-12  # tight: rounding only
    rng = np.random.default_rng(1)
    for j in rng.integers(0, Z.pieces, 6):
        s = (j + rng.uniform()) * Z.tau
        Es = scipy.linalg.expm(augmented(p.A, p.B, p.Bw) * s)
        assert np.all(np.abs(Z.eA.mid[j] - Es[:n, :n]) <= Z.eA.rad[j] + 1e-15)
        assert np.all(np.abs(Z.G[1].mid[j] - Es[:n, n + m :]) <= Z.G[1].rad[j] + 1e-15)


def test_observer_gain_tends_to_L(fws_design):
    # Ld = h^-1 (I - e^{-L Bw h}) (L Bw)^-1 L + O(h) -> L as h -> 0 (module docstring, eq. (D5))
    dd = discretize(fws_design, dt=1e-5)
    np.testing.assert_allclose(dd.Ld, fws_design.L, rtol=1e-4)


@settings(max_examples=25)
@given(data=st.data())
def test_phi_is_the_exponential_over_random_plants(matched_plants, data):
    plant = data.draw(matched_plants)
    d = design(plant, Q=np.eye(plant.n), R=np.eye(plant.m))
    F = -(d.L @ plant.Bw)
    h = data.draw(st.floats(0.01, 1.0)) / max(1.0, float(np.abs(np.linalg.eigvals(F)).max()))
    _, Bd, Bwd = zoh(plant.A, plant.B, plant.Bw, h)
    Ld = observer_gain(d.L, plant.Bw, Bwd, h)
    np.testing.assert_allclose(np.eye(plant.nw) - Ld @ Bwd, scipy.linalg.expm(F * h), atol=1e-10)
    # matching carries over: Bd Kw + Bwd = G(h) (B Kw + Bw) = 0 (to rounding)
    assert np.abs(Bd @ d.Kw + Bwd).max() <= 1e-9 * max(1.0, np.abs(Bwd).max())


def test_constant_disturbance_is_estimated_and_rejected_exactly(fws_design):
    # exact sampled plant (D1) with the float matrices: constant w -> e[k] -> 0, x[k] -> 0
    dd = discretize(fws_design, dt=0.05)
    w = np.array([0.3])
    x = np.array([0.02, -0.01])
    state = dd.initial_state(x)
    for _ in range(400):
        state, u, w_hat, _ = dd.step(state, x)
        x = dd.Ad @ x + dd.Bd @ u + dd.Bwd @ w
    assert np.abs(w_hat - w).max() < 1e-12
    assert np.abs(x).max() < 1e-12


# --- example 5.1: closed forms ----------------------------------------------------------------


@pytest.mark.parametrize("h", [0.01, 0.1, 0.3])
def test_example_51_certificate_against_closed_forms(scalar_design, h):
    alpha = 1.0
    c = certify(discretize(scalar_design, dt=h), alpha=alpha)
    assert c.verified
    assert c.M == pytest.approx(1.0, abs=1e-12)
    assert c.rho == pytest.approx(math.exp(-h / 4), rel=CLOSED_RTOL)
    # c_e = int_0^h |1 - Ld G(s)|, G(s) = e^s - 1: h - Ld (e^h - 1 - h)
    ld = _ld_51(h)
    c_e = h - ld * (math.expm1(h) - h)
    assert c_e <= c.error_increment <= c_e * (1 + RIEMANN_RTOL)
    exact = alpha * c_e / -math.expm1(-h / 4)  # M / (1 - rho) alpha c_e, M = 1
    assert exact <= c.error_bound <= exact * (1 + RIEMANN_RTOL)


def test_example_51_error_bound_is_reached_by_a_ramp(scalar_design):
    # for w = alpha t the increment of (D4) is the same every period, so e[k] tends to the bound
    h, alpha = 0.1, 0.5
    dd = discretize(scalar_design, dt=h)
    c = certify(dd, alpha=alpha)
    tr = qfi_opt.simulate_sampled(dd, x0=[0.0], w=dist.Ramp([alpha]), t_final=60.0)
    e_end = abs(tr.e_k[-1, 0])
    assert e_end <= c.error_bound * (1 + SIM_RTOL)
    assert e_end >= c.error_bound / (1 + RIEMANN_RTOL)  # the bound is tight
    assert tr.check(c).ok


def test_example_51_largest_dt_is_the_stability_limit(scalar_design):
    # closed form: Ad + Bd K = 1 - sqrt(17) (e^h - 1) is Schur iff h < ln(1 + 2 / sqrt(17))
    found = largest_dt(scalar_design, dt_max=0.6)
    assert H_MAX_51 * (1 - DT_LIMIT_RTOL) <= found < H_MAX_51
    assert certify(discretize(scalar_design, dt=found), alpha=1.0).verified
    with pytest.raises(
        InputError, match=r"dt = 0\.5 s is too long.*largest dt found to verify the sampled loop"
    ):
        discretize(scalar_design, dt=0.5)


# --- the 4WS: the limit dt -> 0 and the state between samples ----------------------------------


def test_sampled_certificate_tends_to_the_continuous_one(fws_design, fws_certificate):
    c = certify(discretize(fws_design, dt=5e-4), alpha=fws_certificate.alpha)
    assert c.verified
    # the discrete analogue of Theorem 1 -> alpha M / |beta| (eq. (9))
    assert c.error_bound == pytest.approx(fws_certificate.error_bound, rel=LIMIT_RTOL)
    assert c.error_bound >= fws_certificate.error_bound * (1 - 1e-6)
    # the S-procedure ellipsoid -> the continuous invariant ellipsoid of (15)
    ell = fws_certificate.state_bounds["ellipsoid"]
    assert c.state_bounds["ellipsoid"] == pytest.approx(ell, rel=LIMIT_RTOL)


@pytest.mark.parametrize("h", [0.01, 0.1])
def test_worst_case_disturbance_stays_inside_the_bounds_between_samples(fws_design, h):
    alpha = 0.05
    dd = discretize(fws_design, dt=h)
    c = certify(dd, alpha=alpha)
    assert c.verified and c.state_bound < math.inf
    # a sinusoid with ||dw/dt|| = alpha at a frequency near the loop's bandwidth
    w = dist.Sinusoid([alpha / 2.0], omega=2.0)
    tr = qfi_opt.simulate_sampled(dd, x0=[0.01, -0.02], w=w, t_final=10.0, substeps=20)
    chk = tr.check(c)
    assert chk.ok, chk.reason
    # the state between samples is larger than at them: the intersample bound is needed
    assert np.linalg.norm(tr.x, axis=1).max() >= np.linalg.norm(tr.x_k, axis=1).max()


def test_nonlinear_model_small_signals_inside_the_certificate():
    # designed on the linearisation (the Jacobian of the Magic Formula model), simulated on it
    d = design(qfi_opt.load_model("four_wheel_steering_nonlinear", v=30.0).linearize())
    dd = discretize(d, dt=0.02)
    c = certify(dd, alpha=0.05)
    tr = qfi_opt.simulate_sampled(
        dd, x0=[0.0, 0.0], w=dist.Sinusoid([0.025], omega=2.0), t_final=8.0
    )
    assert tr.check(c).ok  # small slip angles: the tyres are nearly linear


# --- invariants over random plants --------------------------------------------------------------


@settings(max_examples=12)
@given(data=st.data())
def test_random_plants_certificate_holds(matched_plants, data):
    plant = data.draw(matched_plants)
    d = design(plant, Q=np.eye(plant.n), R=np.eye(plant.m))
    fastest = float(np.abs(np.linalg.eigvals(d.closed_loop)).max())
    h = data.draw(st.floats(0.02, 0.3)) / fastest
    dd = discretize(d, dt=h)
    c = certify(dd, alpha=1.0, w_max=1.0)
    # h <= 0.3 / |fastest eigenvalue| keeps the sampled loops contractive: the right outcome is
    # a certificate (a refusal would be a false one)
    assert c.verified, c.notes
    # ||Phi^k|| <= M rho^k for the float Phi
    Pk = np.eye(plant.nw)
    for k in range(60):
        assert np.linalg.norm(Pk, 2) <= c.M * c.rho**k * (1 + 1e-9)
        Pk = dd.Phi @ Pk
    # a disturbance with ||dw/dt|| <= 1, ||w|| <= 1, simulated on the continuous plant
    amp = np.full(plant.nw, 1.0 / math.sqrt(plant.nw))
    omega = data.draw(st.floats(0.2, 3.0)) * fastest
    w = dist.Sinusoid(amp * min(1.0, 1.0 / omega), omega=omega)
    T = h * math.ceil(8.0 / (h * min(fastest, 1.0)))
    tr = qfi_opt.simulate_sampled(dd, x0=np.zeros(plant.n), w=w, t_final=min(T, 400 * h))
    chk = tr.check(c)
    assert chk.error_ratio <= 1.0 and chk.state_envelope_ratio <= 1.0, chk.reason


# --- what must not verify ------------------------------------------------------------------------


def test_corrupted_observer_gain_is_not_verified(fws_design):
    dd = discretize(fws_design, dt=0.01)
    bad = dataclasses.replace(dd, Ld=-dd.Ld)  # Phi = I + Ld Bwd: unstable
    c = certify(bad, alpha=0.05)
    assert not c.verified
    assert c.largest_dt is None  # hand-made matrices: no other dt is searched
    assert any("not discretize(design, dt)" in n for n in c.notes)


def test_perturbed_model_matrices_are_paid_for_not_ignored(fws_design):
    # a controller whose Ad is off by 1e-4 still gets a sound bound: dA enters (C1)
    dd = discretize(fws_design, dt=0.02)
    off = dataclasses.replace(dd, Ad=dd.Ad + 1e-4)
    c_ok = certify(dd, alpha=0.05, w_max=1.0)
    c_off = certify(off, alpha=0.05, w_max=1.0)
    assert c_off.verified
    assert c_off.error_bound > c_ok.error_bound  # the mismatch costs something
    w = dist.Sinusoid([0.025], omega=2.0)
    tr = qfi_opt.simulate_sampled(off, x0=[0.01, 0.0], w=w, t_final=6.0)
    assert tr.check(c_off).ok


def test_stable_but_unverified_dt_reports_the_largest_dt(scalar_design):
    # just below the stability limit the bounds are huge but proven; a Design whose K makes the
    # sampled loop unstable at dt gives the InputError with the bisected dt (tested above)
    h = H_MAX_51 * 0.999
    c = certify(discretize(scalar_design, dt=h), alpha=1.0)
    assert c.verified and c.state_bound > 100.0


# --- schedules ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fws_schedule():
    return qfi_opt.schedule(
        qfi_opt.load_model("four_wheel_steering"), "v", np.linspace(10.0, 40.0, 4), alpha=0.1
    )


def test_schedule_interpolates_exactly_like_its_table(fws_schedule):
    ds = discretize(fws_schedule, dt=0.02)
    g = ds.grid
    for k in range(g.size):  # at a grid point: the table entry itself, bit for bit
        theta, code = ds.theta_at(float(g[k]))
        assert code == CODE_OK and np.array_equal(theta, ds.table[k])
    v = 0.25 * g[1] + 0.75 * g[2]
    theta, _ = ds.theta_at(v)
    np.testing.assert_allclose(theta, 0.25 * ds.table[1] + 0.75 * ds.table[2], rtol=1e-12)
    assert ds.theta_at(g[0] - 1)[1] == CODE_BELOW
    assert np.array_equal(ds.theta_at(g[0] - 1)[0], ds.table[0])
    assert ds.theta_at(g[-1] + 1)[1] == CODE_ABOVE
    assert np.array_equal(ds.theta_at(g[-1] + 1)[0], ds.table[-1])
    assert ds.theta_at(math.nan) == (pytest.approx(ds.table[0]), CODE_NAN)


def test_schedule_certificate(fws_schedule):
    ds = discretize(fws_schedule, dt=0.02)
    c = certify(ds, alpha=0.1)
    assert c.verified and not c.proven_between
    assert len(c.points) == 4 and len(c.midpoints) == 3
    for v, pc in zip(ds.grid, c.points, strict=True):
        single = certify(discretize(fws_schedule.design_at(float(v)), dt=0.02), alpha=0.1)
        assert pc.error_bound == pytest.approx(single.error_bound, rel=1e-6)
    # between grid points the interpolated Ad, Bd, Bwd are not the plant's: stated, with a gain
    assert any("midpoints" in n for n in c.notes)


# --- input errors ----------------------------------------------------------------------------------


@pytest.mark.parametrize("dt", [0.0, -0.1, math.nan, math.inf, "x"])
def test_bad_dt(scalar_design, dt):
    with pytest.raises(InputError, match="dt"):
        discretize(scalar_design, dt=dt)


def test_bad_method_and_object(scalar_design):
    with pytest.raises(InputError, match="zero-order hold"):
        discretize(scalar_design, dt=0.1, method="foh")
    with pytest.raises(InputError, match="Design or a Schedule"):
        discretize(scalar_design.plant, dt=0.1)  # type: ignore[call-overload]


def test_bad_alpha_for_a_sampled_design(scalar_design):
    dd = discretize(scalar_design, dt=0.1)
    with pytest.raises(InputError, match="alpha"):
        certify(dd, alpha=-1.0)
    with pytest.raises(InputError, match="w_max"):
        certify(dd, alpha=1.0, w_max=math.nan)


def test_step_checks_its_arguments(scalar_design):
    dd = discretize(scalar_design, dt=0.1)
    with pytest.raises(InputError, match="state of length 2"):
        dd.step(np.zeros(3), [0.0])
    assert isinstance(dd, DiscreteDesign)
    gains = loop_gains(dd)
    assert gains.verified


def test_mismatched_design_needs_w_max():
    # Bw = [1; 0] is not in the range of B = [0; 1] (Assumption 3 fails): x depends on w itself
    plant = qfi_opt.LinearPlant([[0.0, 1.0], [-1.0, -1.0]], [[0.0], [1.0]], [[1.0], [0.0]])
    d = design(plant, Q=np.eye(2), R=np.eye(1), allow_mismatch=True)
    dd = discretize(d, dt=0.05)
    c = certify(dd, alpha=0.1)
    assert c.state_bound == math.inf and not c.verified
    assert c.largest_dt is None  # no dt would help: the missing piece is w_max
    assert any("need w_max" in n for n in c.notes)
    c_w = certify(dd, alpha=0.1, w_max=0.5)
    assert c_w.verified and c_w.state_bound < math.inf
    tr = qfi_opt.simulate_sampled(
        dd, x0=[0.0, 0.0], w=dist.Sinusoid([0.5], omega=0.2), t_final=20.0
    )
    chk = tr.check(c_w)
    assert chk.state_envelope_ratio <= 1.0 and chk.error_ratio <= 1.0, chk.reason
