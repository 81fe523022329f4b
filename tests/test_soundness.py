"""Soundness: no certified bound is ever below what the plant can actually reach.

For z' = F z + G d with ||d|| <= alpha and z(0) = 0, the input
d(t) = alpha G' exp(F'(T - t)) C' c / ||G' exp(F'(T - t)) C' c|| (c a unit vector) drives c'C z(T)
to alpha int_0^T ||G' exp(F' s) C' c|| ds, so every valid bound on ||C z|| is at least that
(the reachable worst case). Here it is computed independently (scipy expm and quadrature) for
the estimation error (F = -L Bw, G = -I: eq. (5)) and for the state of the closed loop (15)
(F = [[A + BK, B Kw], [0, -L Bw]], G = [0; -I]), over random matched plants of up to 6 states
(hypothesis), and the whole QFI loop is simulated under that worst-case disturbance and must stay
inside the certified envelopes. Ill-conditioned plants (the same system in badly scaled units)
must certify, and an unstabilizable one must be refused, at every scaling.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import qfi_opt
from qfi_opt import LinearPlant, certify, design
from qfi_opt.disturbances import Samples
from qfi_opt.plant import check_stabilizable

#: The quadrature of the reachable worst case is shrunk by this much before it is compared
#: with a bound (a lower bound must not be inflated by quadrature error).
QUAD_RTOL = 2e-3
#: A simulated norm may exceed a proven envelope only by the integrator's error.
SIM_RTOL = 1e-6
#: ||exp(F t)|| on a grid against M e^{beta t}: expm and the 2-norm are accurate to a few ulps.
ENVELOPE_RTOL = 1e-9
ALPHA = 0.7


def reachable(F: np.ndarray, G: np.ndarray, C: np.ndarray, *, points: int = 3001, seed: int = 0):
    """alpha-free reachable worst case sup_c int_0^inf ||G' exp(F' s) C' c|| ds (a lower bound:
    the sup over a finite set of directions c), the best c and the horizon used."""
    s_max = -np.linalg.eigvals(F).real.max()
    T = 40.0 / s_max
    s = np.linspace(0.0, T, points)
    step = scipy.linalg.expm(F.T * (s[1] - s[0]))
    rng = np.random.default_rng(seed)
    p = C.shape[0]
    dirs = [np.eye(p)[i] for i in range(p)] + [
        v / np.linalg.norm(v) for v in rng.normal(size=(24, p))
    ]
    best, best_c = 0.0, dirs[0]
    for c in dirs:
        y = C.T @ c
        vals = np.empty(points)
        for k in range(points):
            vals[k] = np.linalg.norm(G.T @ y)
            y = step @ y
        val = float(scipy.integrate.trapezoid(vals, s))
        if val > best:
            best, best_c = val, c
    return best, best_c, T


def closed_loop(d: qfi_opt.Design) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = d.plant
    n, nw = p.n, p.nw
    F = np.block([[p.A + p.B @ d.K, p.B @ d.Kw], [np.zeros((nw, n)), -d.L @ p.Bw]])
    G = np.vstack([np.zeros((n, nw)), -np.eye(nw)])
    C = np.hstack([np.eye(n), np.zeros((n, nw))])
    return F, G, C


@st.composite
def matched_plants(draw):
    n = draw(st.integers(1, 6))
    m = draw(st.integers(1, 3))
    nw = draw(st.integers(1, min(m, n)))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n)) + rng.uniform(-1.5, 1.0) * np.eye(n)
    B = rng.normal(size=(n, m))
    Bw = B @ rng.normal(size=(m, nw))
    plant = LinearPlant(A, B, Bw)
    check = check_stabilizable(plant, raise_error=False)
    assume(check.value >= 0.05)  # keep away from nearly unstabilizable pairs
    assume(np.linalg.svd(Bw, compute_uv=False)[-1] > 0.05)
    return plant


def check_decay(bound: qfi_opt.DecayBound, F: np.ndarray) -> None:
    """||exp(F t)|| <= M exp(beta t) on a dense grid."""
    t = np.linspace(0.0, 12.0 / abs(bound.beta), 400)
    step = scipy.linalg.expm(F * (t[1] - t[0]))
    E = np.eye(F.shape[0])
    for tk in t:
        assert np.linalg.norm(E, 2) <= bound.M * math.exp(bound.beta * tk) * (1 + ENVELOPE_RTOL)
        E = step @ E


@given(plant=matched_plants())
@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_every_certified_bound_dominates_the_reachable_worst_case(plant):
    d = design(plant, Q=np.eye(plant.n), R=np.eye(plant.m))
    c = certify(d, alpha=ALPHA, tight=True)
    # the right outcome is a certificate: the pair is stabilizable with a margin, Bw is matched
    # and of full rank, so the design's loops are Hurwitz and their decay LMIs feasible (a
    # refusal here is a false one: 0 of 35 such plants drawn outside hypothesis were refused)
    assert c.verified, c.notes
    F = -d.L @ plant.Bw
    check_decay(c.observer, F)
    check_decay(c.closed_loop, plant.A + plant.B @ d.K)
    nw = plant.nw
    reach_e, _, _ = reachable(F, -np.eye(nw), np.eye(nw))
    assert c.error_bound >= ALPHA * reach_e * (1 - QUAD_RTOL)
    assert c.error_bound_l1 is not None and c.error_bound_l1 >= ALPHA * reach_e * (1 - QUAD_RTOL)
    reach_x, _, _ = reachable(*closed_loop(d))
    for name, bound in c.state_bounds.items():
        assert bound >= ALPHA * reach_x * (1 - QUAD_RTOL), name
    assert c.state_bound >= ALPHA * reach_x * (1 - QUAD_RTOL)


def worst_case_disturbance(F, G, C, c, T, alpha, t):
    """w(t) with dw/dt = alpha G' exp(F'(T - t)) C' c / ||.|| on the grid t (w(0) = 0)."""
    y = np.array([G.T @ scipy.linalg.expm(F.T * (T - tk)) @ C.T @ c for tk in t])
    norm = np.linalg.norm(y, axis=1, keepdims=True)
    d = alpha * np.divide(y, norm, out=np.zeros_like(y), where=norm > 0)
    w = scipy.integrate.cumulative_trapezoid(d, t, axis=0, initial=0.0)
    return w, d


def _4ws(v: float) -> qfi_opt.Design:
    return design(qfi_opt.load_model("four_wheel_steering", v=v).linearize())


@pytest.mark.parametrize("v", [5.0, 30.0, 60.0])
@pytest.mark.parametrize("target", ["error", "state"])
def test_simulation_under_the_worst_case_input_stays_inside(v, target):
    d = _4ws(v)
    cert = certify(d, alpha=ALPHA)
    F, G, C = (-d.L @ d.plant.Bw, -np.eye(1), np.eye(1)) if target == "error" else closed_loop(d)
    reach, c, T = reachable(F, G, C)
    T = min(T, 8.0)
    t = np.linspace(0.0, T, 4001)
    w, _ = worst_case_disturbance(F, G, C, c, T, ALPHA, t)
    dist = Samples(t, w)
    assert dist.alpha <= ALPHA * (1 + 1e-12)  # the samples' slopes average dw/dt
    tr = qfi_opt.simulate(d, x0=np.zeros(2), w=dist, t_final=T, dt=t[1] - t[0])
    check = tr.check(cert)
    assert check.error_ratio <= 1.0 and check.state_envelope_ratio <= 1.0, check
    # the input does what it is built for: it nearly reaches the worst case at T
    reached = abs(float(c @ (tr.e[-1] if target == "error" else tr.x[-1])))
    assert reached >= 0.98 * ALPHA * reach  # T = 8 s is many time constants of these loops


def scaled(
    plant: LinearPlant, Q: np.ndarray, exponents: list[int]
) -> tuple[LinearPlant, np.ndarray]:
    """The same plant in the coordinates x' = T x, T = diag(10^k); Q' = T^-T Q T^-1."""
    T = np.diag([10.0**k for k in exponents])
    Ti = np.linalg.inv(T)
    return LinearPlant(T @ plant.A @ Ti, T @ plant.B, T @ plant.Bw), Ti.T @ Q @ Ti


#: The 4WS (paper sec. 5.2, v = 30 m/s, Q = I, R = 2 I) in the coordinates T x, T = diag(10^k):
#: the same system in other units, so the right outcome is the same at every scaling. A + B K
#: is Hurwitz and B (2 x 2) is invertible, so (A, B) is stabilizable whatever the units: every
#: case must certify (the PBH test once refused diag(1e-6, 1e6) and diag(1e6, 1e-6) as "not
#: stabilizable", and the decay certificate of A + B K failed at those two, its Lyapunov
#: matrices having cond ~1e24).
FWS_SCALINGS = [[-6, -6], [6, 6], [-6, 6], [6, -6], [3, -3], [-3, 0], [0, 6]]
#: ... and its state bound stays useful in every unit: at most this times the reachable worst
#: case (observed 1.05-1.09 with the invariant ellipsoid, 1.91 for diag(1e-6, 1e-6) where only
#: the cascade is tight; in the units diag(1e-6, 1e6) it was 1.9e12 times it until the ellipsoid
#: was retried in balanced coordinates).
FWS_STATE_RATIO = 2.0


def _check_certified(
    plant: LinearPlant, d: qfi_opt.Design, c: qfi_opt.Certificate, state_ratio: float = math.inf
) -> None:
    """A verified certificate whose every claim holds for the plant (independent checks), with a
    state bound at most ``state_ratio`` times the reachable worst case."""
    assert c.verified, c.notes
    assert check_stabilizable(plant, raise_error=False).holds
    F = -d.L @ plant.Bw
    check_decay(c.observer, F)
    check_decay(c.closed_loop, plant.A + plant.B @ d.K)
    nw = plant.nw
    reach_e, _, _ = reachable(F, -np.eye(nw), np.eye(nw))
    assert c.error_bound >= ALPHA * reach_e * (1 - QUAD_RTOL)
    assert math.isfinite(c.state_bound)
    reach_x, _, _ = reachable(*closed_loop(d))
    for name, bound in c.state_bounds.items():
        assert bound >= ALPHA * reach_x * (1 - QUAD_RTOL), name
    assert c.state_bound <= state_ratio * ALPHA * reach_x


@pytest.mark.parametrize("exponents", FWS_SCALINGS)
def test_ill_conditioned_4ws_certifies_at_every_scaling(exponents):
    base = qfi_opt.load_model("four_wheel_steering").linearize()
    plant, Q = scaled(base, np.eye(2), exponents)
    d = design(plant, Q=Q, R=2 * np.eye(2))
    _check_certified(plant, d, certify(d, alpha=ALPHA), FWS_STATE_RATIO)


def _hidden_unstable_mode() -> LinearPlant:
    """x' = S diag(1, -1, -2) S^-1 x + S [0; 1; 1] (u + w): the mode at 1 is not reached by u
    (its left eigenvector e1' S^-1 annihilates B exactly), so (A, B) is not stabilizable."""
    S = np.array([[1.0, 0.5, -0.25], [0.5, 1.0, 0.5], [-0.25, 0.5, 1.0]])
    Si = np.linalg.inv(S)
    B = S @ np.array([[0.0], [1.0], [1.0]])
    return LinearPlant(S @ np.diag([1.0, -1.0, -2.0]) @ Si, B, B)


@pytest.mark.parametrize("exponents", [[0, 0, 0], [-6, 0, 6], [6, -6, 0], [3, 3, -3]])
def test_a_hidden_unstabilizable_mode_is_refused_at_every_scaling(exponents):
    # the right outcome at every scaling: refused, naming the eigenvalue 1
    plant, Q = scaled(_hidden_unstable_mode(), np.eye(3), exponents)
    assert not check_stabilizable(plant, raise_error=False).holds
    with pytest.raises(qfi_opt.AssumptionError, match=r"not stabilizable .* eigenvalue 1 "):
        design(plant, Q=Q, R=np.eye(1))


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("spread", [3, 6])
def test_ill_conditioned_random_plants_certify(seed, spread):
    # generic A (3 x 3), B (3 x 2) and Bw = B T: stabilizable (relative PBH singular value of the
    # unscaled pair >= 0.26) and matched, in the units diag(10^k), |k| <= spread: every case is
    # the same system in other units and must certify (at spread 6 three of them were refused:
    # one as "not stabilizable", two with no verified decay certificate of A + B K)
    rng = np.random.default_rng(seed)
    n, m = 3, 2
    base = LinearPlant(rng.normal(size=(n, n)), rng.normal(size=(n, m)), np.zeros((n, 1)) + 1.0)
    base = LinearPlant(base.A, base.B, base.B @ rng.normal(size=(m, 1)))
    assert check_stabilizable(base, raise_error=False).value >= 0.25
    exps = list(rng.integers(-spread, spread + 1, size=n))
    plant, Q = scaled(base, np.eye(n), exps)
    d = design(plant, Q=Q, R=np.eye(m))
    _check_certified(plant, d, certify(d, alpha=ALPHA))


# --- the verifier catches what it should ------------------------------------------------------


def _nonnormal_design() -> qfi_opt.Design:
    """-L Bw = -[[1, 10], [0, 2]]: P = I proves nothing; the certificate must come from an LMI."""
    plant = LinearPlant([[1.0, 2.0], [0.0, -1.0]], np.eye(2), np.eye(2))
    return design(plant, Q=np.eye(2), R=np.eye(2), L=[[1.0, 10.0], [0.0, 2.0]])


def test_an_lmi_row_with_a_wrong_sign_never_verifies_a_wrong_bound(monkeypatch):
    """A decay-rate LMI whose main row has the wrong sign (F'P + PF - 2 beta P >> +delta I) hands
    back matrices that prove nothing; the certificate must fall back or refuse, never accept."""
    import cvxpy as cp

    from qfi_opt import lmi
    from qfi_opt.sdp import BatchSDP

    def wrong(n: int) -> BatchSDP:
        F, beta, delta = cp.Parameter((n, n)), cp.Parameter(), cp.Parameter()
        P, t = cp.Variable((n, n), symmetric=True), cp.Variable()
        eye = np.eye(n)
        lhs = F.T @ P + P @ F - 2 * beta * P
        cons = [P >> eye, P << t * eye, 0.5 * (lhs + lhs.T) >> delta * eye]  # the wrong sign
        return BatchSDP(cp.Problem(cp.Minimize(t), cons), [F, beta, delta], {"P": P, "t": t})

    monkeypatch.setattr(lmi, "_decay_template", wrong)
    d = _nonnormal_design()
    c = certify(d, alpha=1.0)
    assert c.observer.method != "decay-rate LMI"  # nothing the wrong LMI returned was used
    if c.observer.verified:
        check_decay(c.observer, -d.L @ d.plant.Bw)


@pytest.mark.parametrize("scale", [1e-3, 1e-6, 1e-9])
def test_a_perturbed_lyapunov_matrix_proves_only_what_is_true(scale):
    """verify_decay on P + perturbation: whatever (M, beta) it proves must hold for exp(F t)."""
    from qfi_opt.certify import decay_bounds, verify_decay
    from qfi_opt.verify import exact

    F = -np.array([[1.0, 10.0], [0.0, 2.0]])
    good = decay_bounds(exact(F[None]), search="full")
    rng = np.random.default_rng(5)
    for _ in range(20):
        E = rng.normal(size=(2, 2))
        P = good.P[0] + scale * np.abs(good.P[0]).max() * (E + E.T)
        cand = verify_decay(exact(F[None]), P[None])
        if cand.verified[0]:
            check_decay(cand.at(0), F)
        # a perturbation never makes the proven ratio better than any valid pair can be:
        # M >= 1 and beta >= the spectral abscissa s = -1, so M / |beta| >= 1 / |s|
        s = np.linalg.eigvals(F).real.max()
        assert cand.ratio[0] >= 1.0 / abs(s) * (1 - 1e-12)


def test_a_lyapunov_matrix_for_the_wrong_plant_is_rejected():
    """P proving a decay rate for F does not prove it for a slightly different plant."""
    from qfi_opt.certify import decay_bounds, verify_decay
    from qfi_opt.verify import exact

    F = -np.array([[1.0, 10.0], [0.0, 2.0]])
    P = decay_bounds(exact(F[None]), search="full").P
    F_bad = F + np.array([[0.0, 0.0], [0.3, 0.0]])  # eigenvalues move right
    cand = verify_decay(exact(F_bad[None]), P)
    if cand.verified[0]:
        check_decay(cand.at(0), F_bad)
    # the true abscissa of F_bad bounds beta from below for any valid certificate
    assert cand.beta[0] >= np.linalg.eigvals(F_bad).real.max() - 1e-12


def test_a_stiff_loop_gets_a_sound_l1_bound_without_an_endless_computation():
    """||A|| T of 1e8 would need ~1e8 enclosure steps: the entrywise L1 bound is refused (inf);
    the Lyapunov-norm one stops once its tail stops shrinking, and still holds:
    int ||exp(F s)|| ds = int e^{-1e-3 s} ds = 1000 for F = diag(-1e-3, -1e4)."""
    import time

    from qfi_opt.certify import decay_bounds, l1_gains
    from qfi_opt.verify import exact

    F = np.diag([-1e-3, -1e4])
    enc = exact(F[None])
    d = decay_bounds(enc, search="none")
    t0 = time.perf_counter()
    assert l1_gains(enc, np.eye(2), np.eye(2), d, method="entrywise")[0] == math.inf
    gain = float(l1_gains(enc, np.eye(2), np.eye(2), d)[0])
    assert 1000.0 <= gain <= 1000.0 * (1 + 1e-3)
    assert time.perf_counter() - t0 < 5.0
