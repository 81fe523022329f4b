"""The proof steps of qfi_opt.certify attacked directly, the truth decided independently.

The float estimates of the project are accurate, so an end-to-end check passes whatever a proof
step does. Here each step gets candidates that are slightly too good (a decay rate a little
better than its Lyapunov matrix proves, a Q a little too small, a decay certificate that lies)
and Lyapunov matrices that are wrong, and every figure that comes back verified is re-checked in
exact rational arithmetic (tests/_exact.py): P > 0 and 2 beta P - F'P - PF > 0 for the exact
F = -L Bw or A + B K of the float gains, M^2 >= cond(P), the invariant-ellipsoid LMI, the norms
and products behind the state bounds, each rounded figure against its exact value; the L1 bounds
against integrals known in closed form.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import types
from fractions import Fraction

import numpy as np
import pytest
import scipy.linalg
from _envelopes import cascade, quad
from _exact import (
    add,
    cond_at_most,
    decay_holds,
    frac,
    is_pd,
    is_pd_exact,
    matmul,
    neg,
    norm2_at_most,
    scale,
    shifted,
    transpose,
)

import qfi_opt
from qfi_opt import LinearPlant, certify, design
from qfi_opt.verify import Enclosure, exact, norm2_upper

cm = importlib.import_module("qfi_opt.certify")

#: A proven decay rate is at most this much (relative) above the best rate its P proves: the
#: slack of verify_decay is 1e-9 |beta| plus the enclosure's and the rounding's share.
BETA_RTOL = 1e-8
#: ||exp(F t)|| by scipy's expm against a proven envelope (a few ulps of error).
ENVELOPE_RTOL = 1e-9
#: The L1 bound is an upper Riemann sum of 1500 steps over interval enclosures: observed 0.3 %
#: above the integral for a scalar loop and 1.2 % for a Jordan block (the enclosure of
#: exp(A k h) exp(A [0, h]) overestimates the maximum on each step).
L1_RTOL = 2e-2


# --- matrices with known structure ---------------------------------------------------------------
def _fws_loop() -> np.ndarray:
    d = design(qfi_opt.load_model("four_wheel_steering", v=30.0).linearize())
    return d.plant.A + d.plant.B @ d.K


MATRICES = {
    "scalar": np.array([[-0.25]]),
    "normal": -np.array([[2.0, 1.0], [-1.0, 2.0]]),  # P = I is optimal, beta = -2
    "jordan": np.array([[-1.0, 1.0], [0.0, -1.0]]),
    "nonnormal": -np.array([[1.0, 10.0], [0.0, 2.0]]),
    "4ws": _fws_loop(),
    "random": np.array([[-1.2, 0.7, 0.3], [-0.4, -0.9, 1.1], [0.2, -0.6, -2.1]]),
    # the Jordan block in the units diag(1e6, 1e-6): its Lyapunov matrices have cond >~1e24
    "scaled": np.array([[-1.0, 1e12], [0.0, -1.0]]),
}


def assert_decay_proven(F: np.ndarray, M: float, beta: float, P: np.ndarray) -> None:
    """The exact checks of a claim ||exp(F t)|| <= M e^{beta t} resting on P."""
    assert decay_holds(frac(F), P, beta), (F, P, beta)
    assert M >= 1.0 and cond_at_most(P, M), (P, M)


def envelope_holds(F: np.ndarray, M: float, beta: float, points: int = 300) -> bool:
    t = np.linspace(0.0, 12.0 / abs(beta), points)
    step = scipy.linalg.expm(F * (t[1] - t[0]))
    E = np.eye(F.shape[0])
    for tk in t:
        if np.linalg.norm(E, 2) > M * math.exp(beta * tk) * (1 + ENVELOPE_RTOL):
            return False
        E = step @ E
    return True


class _Certificates:
    """decay_bounds of MATRICES[name], computed when asked for (inside the test that asks, so
    that mutation testing knows which tests rest on it; nothing is cached across tests)."""

    def __getitem__(self, name: str) -> cm.DecayBound:
        return cm.decay_bounds(exact(MATRICES[name][None]), search="full").at(0)


@pytest.fixture
def good() -> _Certificates:
    return _Certificates()


# --- verify_decay ------------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(MATRICES))
def test_decay_certificates_hold_exactly(name, good):
    b = good[name]
    assert b.verified, name
    assert_decay_proven(MATRICES[name], b.M, b.beta, b.P)
    assert envelope_holds(MATRICES[name], b.M, b.beta)
    # p_min and margin are proven lower bounds (exact): P - p_min I > 0, and
    # 2 beta P - F'P - PF - margin lambda_max(P) I > 0 (lambda_max(P) <= its float upper bound)
    assert is_pd(b.P, b.p_min)
    F, P = frac(MATRICES[name]), frac(b.P)
    S = add(scale(P, 2 * Fraction(b.beta)), neg(add(matmul(transpose(F), P), matmul(P, F))))
    p_hi = float(np.linalg.eigvalsh(b.P)[-1]) * (1 + 1e-12)
    assert is_pd(-b.P, -p_hi)
    assert is_pd_exact(shifted(S, Fraction(b.margin) * Fraction(p_hi)))


@pytest.mark.parametrize("factor", [1e-12, 1e-9, 1e-7, 1e-4, 0.05, 0.3, 1.0])
@pytest.mark.parametrize("name", ["jordan", "nonnormal", "4ws", "random", "normal"])
def test_an_optimistic_decay_estimate_is_never_proven(monkeypatch, good, name, factor):
    """verify_decay raises the float estimate of beta by a slack and proves the result; an
    estimate that is too good (beta more negative than P supports) must fail that proof, or be
    raised until it is true."""
    F, P = MATRICES[name], good[name].P
    estimate = cm._estimate

    def optimistic(Fs, Ps):
        beta, M = estimate(Fs, Ps)
        return beta - factor * np.abs(beta), M

    monkeypatch.setattr(cm, "_estimate", optimistic)
    b = cm.verify_decay(exact(F[None]), P[None]).at(0)
    if b.verified:
        assert_decay_proven(F, b.M, b.beta, b.P)
    if factor <= 1e-9:  # within the slack: still proven
        assert b.verified
    if factor <= 1e-4:  # the slack grows tenfold per round (8 rounds from ~1e-9 |beta|): the
        assert b.verified  # estimate is raised until proven, not refused


def test_a_best_decay_rate_in_closed_form():
    # F = [[-1, a], [0, -1]], P = I: F' + F = [[-2, a], [a, -2]] has lambda_max = -2 + |a|, so P
    # proves exactly beta_P = -1 + |a| / 2 and M = 1
    for a in (0.5, 1.0, 1.5, 0.125):
        F = np.array([[-1.0, a], [0.0, -1.0]])
        b = cm.verify_decay(exact(F[None]), np.eye(2)[None]).at(0)
        beta_P = Fraction(-1) + Fraction(a) / 2
        assert b.verified and Fraction(b.beta) > beta_P  # decay_holds needs strict
        assert b.beta <= float(beta_P) * (1 - BETA_RTOL)
        assert 1.0 <= b.M <= 1.0 + 1e-12
        assert_decay_proven(F, b.M, b.beta, b.P)
    # a = 2: lambda_max = 0, beta_P = 0 is not a decay: never verified
    b = cm.verify_decay(exact(np.array([[[-1.0, 2.0], [0.0, -1.0]]])), np.eye(2)[None]).at(0)
    assert not b.verified


def _wrong_matrices(good):
    P = good["nonnormal"].P
    rng = np.random.default_rng(4)
    R = rng.normal(size=(2, 2))
    return {
        "for another F": good["jordan"].P,
        "random SPD": R @ R.T + 0.1 * np.eye(2),
        "indefinite": np.diag([1.0, -1.0]),
        "singular": np.ones((2, 2)),
        "nan": np.where(np.eye(2) > 0, P, np.nan),
        "tiny": 1e-300 * P,
        "huge": 1e300 * P,
        "skew part": P + 0.3 * np.abs(P).max() * np.array([[0.0, 1.0], [-1.0, 0.0]]),
        "perturbed": P + 1e-6 * np.abs(P).max() * (R + R.T),
        "identity": np.eye(2),
    }


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_wrong_lyapunov_matrices_prove_only_what_is_true(good):
    F = MATRICES["nonnormal"]
    for what, P in _wrong_matrices(good).items():
        b = cm.verify_decay(exact(F[None]), P[None]).at(0)
        if what in ("indefinite", "singular", "nan", "identity", "for another F"):
            assert not b.verified, what  # these prove no decay of F at all
        if b.verified:
            assert_decay_proven(F, b.M, b.beta, b.P)


def test_the_lyapunov_matrix_of_a_nearby_plant_does_not_carry_over(good):
    F = MATRICES["nonnormal"]
    P = good["nonnormal"].P
    for eps in (1e-3, 0.05, 0.3):
        F2 = F + np.array([[0.0, 0.0], [eps, 0.0]])
        b = cm.verify_decay(exact(F2[None]), P[None]).at(0)
        if b.verified:
            assert_decay_proven(F2, b.M, b.beta, b.P)
            # and beta is no better than the exact best rate of P for F2 (safety gap 1e-6)
            L = np.linalg.cholesky(P)
            Li = np.linalg.inv(L)
            best = np.linalg.eigvalsh(Li @ (F2.T @ P + P @ F2) @ Li.T)[-1] / 2
            assert b.beta >= best - 1e-6 * abs(best)


@pytest.mark.parametrize("radius", [1e-12, 1e-6, 1e-3])
def test_verify_decay_on_an_enclosure_holds_at_every_vertex(good, radius):
    # the decay inequality is affine in F for fixed P and beta: checking every vertex of the box
    # of F decides it for the whole enclosure exactly
    for name in ("jordan", "nonnormal", "normal"):
        F = MATRICES[name]
        enc = Enclosure(F[None], np.full((1, 2, 2), radius))
        b = cm.verify_decay(enc, good[name].P[None]).at(0)
        assert b.verified, (name, radius)
        signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * 4)).reshape(4, -1).T
        for s in signs:
            V = [
                [Fraction(F[i, j]) + int(s[2 * i + j]) * Fraction(radius) for j in range(2)]
                for i in range(2)
            ]
            assert decay_holds(V, b.P, b.beta), (name, radius, s)
        assert cond_at_most(b.P, b.M)


def test_stacks_are_verified_per_matrix(good):
    names = ["jordan", "nonnormal", "normal"]
    F = np.stack([MATRICES[k] for k in names])
    P = np.stack([good[k].P for k in names])
    P[1] = good["jordan"].P  # a wrong P for the second one
    bs = cm.verify_decay(exact(F), P)
    for k, name in enumerate(names):
        b = bs.at(k)
        if b.verified:
            assert_decay_proven(MATRICES[name], b.M, b.beta, b.P)
    assert bs.verified[0] and bs.verified[2] and not bs.verified[1]


def test_decay_certificate_in_balanced_coordinates(good):
    # regression: the 4WS closed loop in the units diag(1e-6, 1e6) (and this Jordan block) got no
    # verified certificate (every Lyapunov matrix has cond ~1e24, beyond a float64 Cholesky proof);
    # now proven for D^-1 F D and mapped back, M times cond(D), with P = D^-1 P_b D^-1 exact
    b = good["scaled"]
    assert b.verified and "balanced" in b.method
    assert_decay_proven(MATRICES["scaled"], b.M, b.beta, b.P)
    assert (
        b.M >= 1e11
    )  # sup_t ||exp(F t)|| = sup 1e-12 t e^{-t} + ... is not the point: M rests on D
    assert envelope_holds(MATRICES["scaled"], b.M, b.beta)


# --- what certify() reports: every figure rounded up, every claim exact ------------------------
def _designs() -> dict[str, qfi_opt.Design]:
    fws = qfi_opt.load_model("four_wheel_steering")
    base = fws.linearize()
    T = np.diag([1e-6, 1e6])
    scaled = LinearPlant(T @ base.A @ np.linalg.inv(T), T @ base.B, T @ base.Bw)
    rng = np.random.default_rng(12)
    B = rng.normal(size=(3, 2))
    return {
        "example 5.1": design(qfi_opt.load_model("scalar_input").linearize()),
        "4ws v=30": design(base),
        "4ws v=5": design(fws.linearize(v=5.0)),
        "nonnormal L": design(
            LinearPlant([[1.0, 2.0], [0.0, -1.0]], np.eye(2), np.eye(2)),
            Q=np.eye(2),
            R=np.eye(2),
            L=[[1.0, 10.0], [0.0, 2.0]],
        ),
        "random": design(
            LinearPlant(rng.normal(size=(3, 3)), B, B @ rng.normal(size=(2, 1))),
            Q=np.eye(3),
            R=np.eye(2),
        ),
        "4ws scaled": design(scaled, Q=np.linalg.inv(T) @ np.linalg.inv(T), R=2 * np.eye(2)),
    }


DESIGNS = _designs()


def _loop(d: qfi_opt.Design):
    """Exact A + B K, B Kw, -L Bw and the closed loop (15) of the float matrices."""
    p = d.plant
    AK = add(frac(p.A), matmul(frac(p.B), frac(d.K)))
    BKw = matmul(frac(p.B), frac(d.Kw))
    F = neg(matmul(frac(d.L), frac(p.Bw)))
    n, nw = p.n, p.nw
    Acl = [AK[i] + BKw[i] for i in range(n)] + [[Fraction(0)] * n + F[j] for j in range(nw)]
    return AK, BKw, F, Acl


def ellipsoid_lmi_holds(Acl, n: int, Q: np.ndarray, lam: float) -> bool:
    """Q > 0 and -[[Acl Q + Q Acl' + lam Q, G], [G', -lam I]] > 0 exactly (G = [0; -I])."""
    Qf = frac(Q)
    if not is_pd_exact(Qf):
        return False
    nz = len(Acl)
    nw = nz - n
    AQ = matmul(Acl, Qf)
    top = add(add(AQ, transpose(AQ)), scale(Qf, Fraction(lam)))
    size = nz + nw
    S = [[Fraction(0)] * size for _ in range(size)]
    for i in range(nz):
        for j in range(nz):
            S[i][j] = -top[i][j]
    for j in range(nw):  # G = [0; -I]: -G entries at rows n + j, column nz + j
        S[n + j][nz + j] = S[nz + j][n + j] = Fraction(1)
        S[nz + j][nz + j] = Fraction(lam)
    return is_pd_exact(S)


@pytest.mark.parametrize("name", list(DESIGNS))
def test_every_certified_figure_is_exact(name):
    d = DESIGNS[name]
    alpha = 0.7
    c = certify(d, alpha=alpha, tight=True)
    assert c.verified, (name, c.notes)
    AK, BKw, F, Acl = _loop(d)
    # Theorem 1 for the exact -L Bw, and the closed loop's certificate for the exact A + B K
    assert decay_holds(F, c.observer.P, c.beta) and cond_at_most(c.observer.P, c.M)
    cl = c.closed_loop
    assert decay_holds(AK, cl.P, cl.beta) and cond_at_most(cl.P, cl.M)
    # eq. (9), rounded up: error_bound >= alpha M / |beta|
    a = Fraction(alpha)
    ratio = Fraction(c.M) / abs(Fraction(c.beta))
    assert Fraction(c.error_bound) >= a * ratio
    # ||B Kw|| and the cascade bound M0 ||B Kw|| / |beta0| * error bound
    assert norm2_at_most(BKw, Fraction(c.BKw_norm))
    ratio0 = Fraction(cl.M) / abs(Fraction(cl.beta))
    assert Fraction(c.state_bounds["cascade"]) >= ratio0 * Fraction(c.BKw_norm) * a * ratio
    # the rounding residual of B Kw + Bw: residual_gain >= M0 ||B Kw + Bw|| / |beta0|
    r = add(BKw, frac(d.plant.Bw))
    if c.residual_gain > 0:
        assert norm2_at_most(r, Fraction(c.residual_gain) / ratio0)
        assert any("B Kw + Bw" in note for note in c.notes)
    else:
        assert all(v == 0 for row in r for v in row)
    if all(v == 0 for row in r for v in row):  # exactly matched: no residual, no caveat
        assert c.residual_gain == 0 and not any("B Kw + Bw" in note for note in c.notes)
    assert set(c.state_bounds) == {"cascade", "l1", "l1_direction", "ellipsoid"}
    # the invariant ellipsoid: the LMI exactly, and alpha sqrt(lambda_max(Q_xx)) <= the bound
    # (for "4ws scaled" Q = D Q_b D, proven in balanced coordinates: regression, it was refused)
    assert math.isfinite(c.state_bounds["ellipsoid"]), name
    if math.isfinite(c.state_bounds.get("ellipsoid", math.inf)):
        n = d.plant.n
        assert ellipsoid_lmi_holds(Acl, n, c.ellipsoid_Q, c.ellipsoid_rate)
        g = Fraction(c.state_bounds["ellipsoid"]) / a
        Qxx = frac(c.ellipsoid_Q[:n, :n])
        assert is_pd_exact(shifted(neg(Qxx), -(g * g)))
    assert c.state_bound == min(c.state_bounds.values())


def test_state_bounds_with_w_max_include_the_residual():
    d = DESIGNS["4ws v=30"]
    c = certify(d, alpha=0.7)
    w = 3.0
    cw = certify(d, alpha=0.7, w_max=w)
    assert c.residual_gain > 0
    extra = Fraction(w) * Fraction(c.residual_gain)
    for k, v in cw.state_bounds.items():
        assert Fraction(v) >= Fraction(c.state_bounds[k]) + extra, k


@pytest.mark.parametrize("factor", [1 - 1e-12, 1 - 1e-9, 1 - 1e-7, 1 - 1e-5, 0.999, 0.9])
@pytest.mark.parametrize("name", ["example 5.1", "4ws v=30", "random"])
def test_a_slightly_too_small_ellipsoid_is_never_proven(monkeypatch, name, factor):
    original = cm.ellipsoid_Q

    def shrunk(F, lam, n, eps=1e-8):
        return factor * original(F, lam, n, eps)

    monkeypatch.setattr(cm, "ellipsoid_Q", shrunk)
    d = DESIGNS[name]
    c = certify(d, alpha=1.0)
    *_, Acl = _loop(d)
    bound = c.state_bounds["ellipsoid"]
    if math.isfinite(bound):
        assert ellipsoid_lmi_holds(Acl, d.plant.n, c.ellipsoid_Q, c.ellipsoid_rate)


def test_an_ellipsoid_of_another_rate_is_checked_at_the_rate_reported(monkeypatch):
    original = cm.ellipsoid_Q

    def wrong_rate(F, lam, n, eps=1e-8):
        return original(F, 1.5 * lam, n, eps)  # Q of another rate

    monkeypatch.setattr(cm, "ellipsoid_Q", wrong_rate)
    d = DESIGNS["4ws v=30"]
    c = certify(d, alpha=1.0)
    *_, Acl = _loop(d)
    if c.ellipsoid_Q is not None:
        assert ellipsoid_lmi_holds(Acl, d.plant.n, c.ellipsoid_Q, c.ellipsoid_rate)


@pytest.mark.parametrize("radius", [1e-9, 1e-4])
def test_ellipsoid_bounds_on_an_enclosure_hold_at_every_vertex(radius):
    # z' = Acl z + [0; -1] d for Acl = [[-1, 1], [0, -0.5]] +- radius (where not structurally 0):
    # the LMI is affine in Acl, so it holds on the box iff it holds at every vertex
    mid = np.array([[[-1.0, 1.0], [0.0, -0.5]]])
    rad = np.array([[[radius, radius], [0.0, radius]]])
    e = cm.ellipsoid_bounds(Enclosure(mid, rad), 1)
    assert math.isfinite(e.gain[0])
    signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * 3)).reshape(3, -1).T
    for s in signs:
        V = [
            [
                Fraction(-1.0) + int(s[0]) * Fraction(radius),
                Fraction(1.0) + int(s[1]) * Fraction(radius),
            ],
            [Fraction(0), Fraction(-0.5) + int(s[2]) * Fraction(radius)],
        ]
        assert ellipsoid_lmi_holds(V, 1, e.Q[0], float(e.rate[0])), s
    g = Fraction(float(e.gain[0]))
    assert g * g > Fraction(float(e.Q[0, 0, 0]))


# --- the L1 bounds ---------------------------------------------------------------------------------
def test_l1_bound_of_a_jordan_block_against_its_closed_form():
    # A = [[-l, 1], [0, -l]]: [exp(A s)]_{12} = s e^{-l s}, whose integral is 1 / l^2 exactly;
    # the bound is an upper Riemann sum over enclosures of exp(A [kh, (k+1)h]): above the
    # integral, by L1_RTOL at most
    for lam in (1.0, 0.5, 3.0):
        A = np.array([[-lam, 1.0], [0.0, -lam]])
        enc = exact(A[None])
        d = cm.decay_bounds(enc, search="full")
        C, G = np.array([[1.0, 0.0]]), np.array([[0.0], [1.0]])
        gain = float(cm.l1_gains(enc, G, C, d)[0])
        exact_value = 1 / Fraction(lam) ** 2
        assert Fraction(gain) >= exact_value
        assert gain <= float(exact_value) * (1 + L1_RTOL)


def test_l1_bound_of_a_scalar_loop():
    # int_0^inf e^{-l s} ds = 1 / l: the integrand decreases, so the upper sum is h sum e^{-l k h}
    for lam in (0.25, 4.0):
        enc = exact(np.array([[[-lam]]]))
        d = cm.decay_bounds(enc, search="none")
        gain = float(cm.l1_gains(enc, np.eye(1), np.eye(1), d)[0])
        assert Fraction(gain) >= 1 / Fraction(lam)
        assert gain <= (1 / lam) * (1 + L1_RTOL)


def test_l1_bound_does_not_trust_the_decay_certificate_it_is_given():
    # a DecayBounds that claims more than its P proves (P = I proves nothing for this F): the
    # tail of the L1 bound rests on (M, beta), so it must be re-proven, not taken
    F = MATRICES["nonnormal"]
    enc = exact(F[None])
    honest = cm.decay_bounds(enc, search="full")
    liar = dataclasses.replace(honest, M=np.array([1.0]), beta=np.array([-50.0]), P=np.eye(2)[None])
    assert cm.l1_gains(enc, np.eye(2), np.eye(2), liar)[0] == math.inf
    # the honest P with an optimistic (M, beta): the result is what the honest P proves
    boast = dataclasses.replace(honest, M=np.array([1.0]), beta=np.array([-50.0]))
    g_honest = cm.l1_gains(enc, np.eye(2), np.eye(2), honest)[0]
    g_boast = cm.l1_gains(enc, np.eye(2), np.eye(2), boast)[0]
    assert g_boast == g_honest


def test_expm_step_encloses_the_exact_exponential():
    # exp(A h) in exact arithmetic (Taylor sum in Fractions with a proven remainder) lies in the
    # enclosure, and so does exp(A tau) for tau in {0, h/3, h/2, h} in the hull
    from _exact import expm_enclosure

    A = np.array([[-1.0, 10.0], [0.3, -2.0]])
    h = 0.04  # ||A h||_inf = 0.44 <= 1/2
    E, hull = cm._expm_step(exact(A[None]), np.array([h]))
    for tau, enc in ((h, E), (0.0, hull), (h / 3, hull), (h / 2, hull), (h, hull)):
        X = [[Fraction(v) * Fraction(tau) for v in row] for row in A.tolist()]
        S, R = expm_enclosure(X)
        mid, rad = frac(enc.mid[0]), frac(enc.rad[0])
        for i in range(2):
            for j in range(2):
                assert mid[i][j] - rad[i][j] <= S[i][j] - R, (tau, i, j)
                assert S[i][j] + R <= mid[i][j] + rad[i][j], (tau, i, j)


@pytest.mark.parametrize("c", [3.0, 5.0, 7.0, 1e6 + 1])  # fl(sqrt 3)^2 < 3: the root falls short
def test_m_covers_the_rounding_of_its_square_root_with_exact_eigenvalue_bounds(monkeypatch, c):
    # M = sqrt(p_hi / p_lo) rounded up (verify.UP): shown with the tightest valid bounds, the exact
    # eigenvalues 1 and c of P = diag(1, c) (min_eig_lower's own bounds are looser by far more
    # than the rounding, so they hide it); F = -I, F'P + PF = -2 P: beta = -1, M^2 >= c exactly
    P = np.diag([1.0, c])[None]
    lower, upper = cm.min_eig_lower, cm.max_eig_upper

    def exact_lower(S):
        return np.array([1.0]) if S is P or np.array_equal(S, P) else lower(S)

    def exact_upper(S):
        return np.array([c]) if np.array_equal(S, P) else upper(S)

    monkeypatch.setattr(cm, "min_eig_lower", exact_lower)
    monkeypatch.setattr(cm, "max_eig_upper", exact_upper)
    b = cm.verify_decay(exact(-np.eye(2)[None]), P).at(0)
    assert b.verified
    assert Fraction(b.M) ** 2 >= Fraction(c)
    assert_decay_proven(-np.eye(2), b.M, b.beta, b.P)


# --- the mismatched cascade bound and the inputs of the claim ---------------------------------


@pytest.fixture(scope="module")
def mismatched() -> qfi_opt.Design:
    # Bw = [0, 1]' is not in range(B) = span [1, 1]': ||B Kw + Bw|| >= 1/sqrt(2) for every Kw
    plant = LinearPlant(np.diag([1.0, -1.0]), [[1.0], [1.0]], [[0.0], [1.0]])
    return design(plant, Q=np.eye(2), R=1.0, allow_mismatch=True)


def _note_value(notes, prefix: str) -> float:
    (note,) = [n for n in notes if n.startswith(prefix)]
    return float(note[len(prefix) :].split(",")[0])


def test_a_mismatched_state_bound_needs_w_max_and_covers_w_exactly(mismatched):
    d, alpha, w = mismatched, 0.5, 2.0
    AK, BKw, F, _ = _loop(d)
    r = add(BKw, frac(d.plant.Bw))
    r2 = sum(v * v for row in r for v in row)  # ||B Kw + Bw||^2 (one column), exact
    assert r2 >= Fraction(1, 2)
    c = certify(d, alpha=alpha)
    assert c.verified and math.isfinite(c.error_bound)  # Theorem 1 needs no matching
    assert c.state_bounds == {"cascade": math.inf} and c.state_bound == math.inf
    assert c.ellipsoid_Q is None and c.ellipsoid_rate is None
    # the note states ||B Kw + Bw|| (3 digits) and names the missing input
    shown = _note_value(c.notes, "mismatched disturbance: ||B Kw + Bw|| = ")
    assert abs(Fraction(shown) ** 2 / r2 - 1) < 1e-2
    assert any(n.endswith(f"the state bound needs {cm.option('w_max')}") for n in c.notes)
    cw = certify(d, alpha=alpha, w_max=w)
    assert cw.w_max == w and f"state bound assumes ||w|| <= w_max = {w:g}" in cw.notes
    # x' = (A + B K) x + B Kw e + r w: M0/|beta0| (||B Kw|| sup|e| + ||r|| w_max), exactly
    cl = cw.closed_loop
    assert decay_holds(AK, cl.P, cl.beta) and cond_at_most(cl.P, cl.M)
    ratio0 = Fraction(cl.M) / abs(Fraction(cl.beta))
    assert norm2_at_most(BKw, Fraction(cw.BKw_norm))
    assert decay_holds(F, cw.observer.P, cw.beta) and cond_at_most(cw.observer.P, cw.M)
    e_sup = Fraction(alpha) * Fraction(cw.M) / abs(Fraction(cw.beta))
    rest = Fraction(cw.state_bounds["cascade"]) - ratio0 * Fraction(cw.BKw_norm) * e_sup
    assert rest > 0 and (rest / (ratio0 * Fraction(w))) ** 2 >= r2
    assert cw.state_bound == cw.state_bounds["cascade"]
    # the matching residual is the mismatch itself here, counted once
    assert not any("the state bounds include" in n for n in cw.notes)


def test_alpha_and_w_max_are_checked_before_work():
    d = DESIGNS["example 5.1"]
    bad_alpha = ["fast", None, -1.0, -1e-300, math.nan, math.inf, -math.inf]
    for alpha in bad_alpha:
        with pytest.raises(qfi_opt.InputError) as err:
            certify(d, alpha=alpha)
        assert str(err.value).startswith(cm.option("alpha") + " "), (alpha, str(err.value))
    for w_max in [-1.0, -1e-300, math.nan, math.inf]:
        with pytest.raises(qfi_opt.InputError) as err:
            certify(d, alpha=1.0, w_max=w_max)
        assert str(err.value).startswith(cm.option("w_max") + " "), (w_max, str(err.value))
    # the keyword check comes first; the function's own check refuses a non-number too
    for alpha in ["fast", None, [1.0]]:
        with pytest.raises(qfi_opt.InputError) as err:
            cm._checked_alpha(alpha, None)
        assert str(err.value).startswith(cm.option("alpha") + " must be a number")
    # 0 is a bound (a constant disturbance); w_max = 0 or below 1 is one too
    c0 = certify(d, alpha=0.0, ellipsoid=False)
    assert c0.verified and c0.error_bound == 0.0 and c0.state_bound == 0.0
    for w_max in [0.0, 0.5]:
        assert certify(d, alpha=1.0, w_max=w_max, ellipsoid=False).w_max == w_max


def test_times_rounds_up_and_an_unproven_gain_stays_unproven():
    rng = np.random.default_rng(3)
    for a, g in rng.uniform(0.0, 10.0, size=(200, 2)) * 10.0 ** rng.integers(-5, 5, (200, 2)):
        assert Fraction(cm._times(float(a), float(g))) >= Fraction(float(a)) * Fraction(float(g))
    assert cm._times(0.0, math.inf) == math.inf  # not 0 * inf = nan
    assert cm._times(2.0, math.nan) == math.inf and cm._times(0.0, 3.0) == 0.0


def _margin_and_p_min_hold(F: np.ndarray, b) -> bool:
    """p_min <= lambda_min(P) and margin <= lambda_min(2 beta P - F'P - PF) / lambda_max(P),
    exactly (lambda_max(P) bounded above by t, t I - P checked positive definite)."""
    Pf, Ff = frac(b.P), frac(F)
    if not is_pd_exact(shifted(Pf, Fraction(b.p_min))):
        return False
    t = Fraction(float(np.linalg.eigvalsh(b.P)[-1]) * (1 + 2.0**-40))
    if not is_pd_exact(shifted(neg(Pf), -t)):
        return False
    S = add(scale(Pf, 2 * Fraction(b.beta)), neg(add(matmul(transpose(Ff), Pf), matmul(Pf, Ff))))
    return is_pd_exact(shifted(S, Fraction(b.margin) * t)) if b.margin > 0 else True


@pytest.mark.parametrize("name", ["scaled", "jordan", "4ws"])
def test_the_margin_and_p_min_of_a_certificate_hold_exactly(good, name):
    # in balanced coordinates (scaled) they are mapped back by kappa^2 and max(d)^2: each
    # reported figure is a true lower bound for the P reported
    b = good[name]
    assert b.verified and b.margin > 0 and b.p_min > 0
    assert _margin_and_p_min_hold(MATRICES[name], b), (name, b.margin, b.p_min)


def test_a_similarity_is_used_only_where_it_is_exact_per_instance():
    # D^-1 F D with D = diag(1, 2^-40): instance 0 scales exactly; in 1 the radius underflows
    # (a 5e-324 radius times 2^-40 is 0: the enclosure would lose it) while the midpoint scales
    # exactly; in 2 the midpoint overflows. Only instance 0 may be scaled, and it contains
    # D^-1 X D for every X in F (exactly); the others come back unchanged.
    mid = np.array([[[-1.0, 3.0], [0.5, -2.0]]] * 3)
    rad = np.full((3, 2, 2), 1e-3)
    rad[1, 0, 1] = 5e-324
    mid[2, 1, 0] = 1e300
    d = np.array([[1.0, 2.0**-40]] * 3)
    out, ok = cm._similar(Enclosure(mid, rad), d)
    assert ok.tolist() == [True, False, False]
    for k in (1, 2):
        assert np.array_equal(out.mid[k], mid[k]) and np.array_equal(out.rad[k], rad[k])
    r = [[Fraction(d[0, j]) / Fraction(d[0, i]) for j in range(2)] for i in range(2)]
    for i in range(2):
        for j in range(2):
            lo = (Fraction(mid[0, i, j]) - Fraction(rad[0, i, j])) * r[i][j]
            hi = (Fraction(mid[0, i, j]) + Fraction(rad[0, i, j])) * r[i][j]
            m, h = Fraction(out.mid[0, i, j]), Fraction(out.rad[0, i, j])
            assert m - h <= lo and hi <= m + h


def test_no_ellipsoid_bound_where_no_member_can_have_one_even_after_balancing():
    # the 4WS loop in the units diag(1e-6, 1e6), proven only in balanced coordinates; the same
    # loop as an enclosure whose -L Bw entry ranges over [-3 |l|, |l|] holds unstable members,
    # for which no invariant ellipsoid exists: retried in balanced coordinates too, and refused
    d = DESIGNS["4ws scaled"]
    n, nw = d.plant.n, d.plant.nw
    _, _, _, Acl = _loop(d)
    mid = np.array([[[float(v) for v in row] for row in Acl]] * 2)
    assert (cm._balancing(mid[:1, :n, :n]) != 1.0).any()
    assert not np.isfinite(cm._ellipsoid_bounds(exact(mid), n, "full", None).gain).any()
    rad = np.zeros_like(mid)
    for j in range(n, n + nw):
        rad[0, j, j] = 2.0 * abs(mid[0, j, j])
    ell = cm.ellipsoid_bounds(Enclosure(mid, rad), n)
    assert ell.gain[0] == math.inf and math.isnan(ell.rate[0])
    assert math.isfinite(ell.gain[1])
    assert ellipsoid_lmi_holds(Acl, n, ell.Q[1], float(ell.rate[1]))
    g = Fraction(float(ell.gain[1]))
    assert is_pd_exact(shifted(neg(frac(ell.Q[1][:n, :n])), -(g * g)))


def _tight_max_eig_upper(S: np.ndarray) -> np.ndarray:
    """The smallest float t >= the float estimate with t I - S positive definite, exactly: an
    upper bound of lambda_max within an ulp or two (max_eig_upper's own is looser)."""
    out = []
    for X in np.asarray(S):
        t = float(np.linalg.eigvalsh(X)[-1])
        while not is_pd_exact(shifted(neg(frac(X)), -Fraction(t))):
            t = math.nextafter(t, math.inf)
        out.append(t)
    return np.array(out)


def test_the_ellipsoid_bound_covers_the_rounding_of_its_square_root(monkeypatch):
    # g = sqrt(lambda_max(Q_xx)) rounded up (verify.UP), shown with a tight lambda_max bound, in the
    # original coordinates (example 5.1) and in balanced ones (the 4WS in diag(1e-6, 1e6) units)
    monkeypatch.setattr(cm, "max_eig_upper", _tight_max_eig_upper)
    for name in ("example 5.1", "4ws scaled"):
        d = DESIGNS[name]
        n = d.plant.n
        _, _, _, Acl = _loop(d)
        mid = np.array([[[float(v) for v in row] for row in Acl]])
        ell = cm.ellipsoid_bounds(exact(mid), n)
        assert math.isfinite(ell.gain[0]), name
        g = Fraction(float(ell.gain[0]))
        assert is_pd_exact(shifted(neg(frac(ell.Q[0][:n, :n])), -(g * g))), name
        assert ellipsoid_lmi_holds(Acl, n, ell.Q[0], float(ell.rate[0])), name


def test_ellipsoid_bounds_without_a_search_or_a_hurwitz_instance_claim_nothing():
    stable = DESIGNS["example 5.1"]
    n = stable.plant.n
    mid = np.array([[[float(v) for v in row] for row in _loop(stable)[3]]])
    assert math.isfinite(cm.ellipsoid_bounds(exact(mid), n).gain[0])
    none = cm.ellipsoid_bounds(exact(mid), n, search="none")
    assert none.gain.tolist() == [math.inf] and np.isnan(none.rate).all()
    unstable = mid.copy()
    unstable[0, 0, 0] = abs(unstable[0, 0, 0]) + 1.0  # a positive eigenvalue (triangular blocks)
    assert np.linalg.eigvals(unstable[0]).real.max() > 0
    for search in ("full", "coarse"):
        out = cm.ellipsoid_bounds(exact(unstable), n, search=search)
        assert out.gain.tolist() == [math.inf] and np.isnan(out.rate).all()
        assert out.Q.shape == mid.shape


# --- the steps of the L1 bound, each attacked directly ------------------------------------------
def test_inf_norm_upper_covers_the_rounding_of_its_sums_exactly():
    # rows whose float sums round down: 1 + 2^-53 (|mid| + rad, a tie rounded to even) and
    # 1 + 3 2^-53 (three such terms added to 1); the bound is >= the exact max row sum of
    # |mid| + rad for every matrix in the enclosure
    u = 2.0**-53
    cases = [
        (np.array([[[1.0]]]), np.array([[[u]]])),
        (np.array([[[1.0, u, u, u]] * 4]), np.zeros((1, 4, 4))),
        (np.array([[[-1.0, 3.0], [0.5, -2.0]]]), np.array([[[u, 1e-3], [0.0, u]]])),
    ]
    for mid, rad in cases:
        up = cm._inf_norm_upper(Enclosure(mid, rad))
        for k in range(mid.shape[0]):
            rows = [
                sum(abs(Fraction(m)) + Fraction(r) for m, r in zip(mr, rr, strict=True))
                for mr, rr in zip(mid[k].tolist(), rad[k].tolist(), strict=True)
            ]
            assert Fraction(float(up[k])) >= max(rows), (mid, rad)
            assert float(up[k]) <= float(max(rows)) * (1 + 1e-12)


@pytest.mark.parametrize("order", [2, 3, 5])
def test_expm_step_of_a_low_order_encloses_the_exponential_by_its_remainder(order):
    # with few Taylor terms the remainder bound ||Ah||^{k+1} / (k+1)! / (1 - ||Ah|| / (k+2)) is
    # what encloses exp(A h) (not the rounding radii); for a positive scalar a h = 1/2 it is
    # within 1 % of the true remainder sum_{j > k} (a h)^j / j!, so a remainder rounded down, a
    # term dropped or a hull that misses tau in (0, h] fails
    from _exact import expm_enclosure

    for A, h in ((np.array([[2.0]]), 0.25), (np.array([[-1.0, 10.0], [0.3, -2.0]]), 0.04)):
        E, hull = cm._expm_step(exact(A[None]), np.array([h]), order=order)
        n = A.shape[0]
        for tau, enc in ((h, E), (0.0, hull), (h / 4, hull), (h / 2, hull), (h, hull)):
            X = [[Fraction(v) * Fraction(tau) for v in row] for row in A.tolist()]
            S, R = expm_enclosure(X)
            mid, rad = frac(enc.mid[0]), frac(enc.rad[0])
            for i in range(n):
                for j in range(n):
                    assert mid[i][j] - rad[i][j] <= S[i][j] - R, (order, tau, i, j)
                    assert S[i][j] + R <= mid[i][j] + rad[i][j], (order, tau, i, j)
        # and the enclosure is tight: its radius is the remainder bound, to 2 %
        nrm = Fraction(float(cm._inf_norm_upper(exact(A[None] * h))[0]))
        fact = math.factorial(order + 1)
        rem = nrm ** (order + 1) / fact / (1 - nrm / (order + 2))
        assert float(E.rad[0].max()) <= float(rem) * 1.02 + 1e-15, order


def test_l1_bound_by_interval_powers_covers_its_riemann_sum_and_its_tail():
    # the scalar loop z' = -l z + d: exp(A [kh, (k+1)h]) has its largest value e^{-l k h} at the
    # left end, so the entrywise bound is at least the upper Riemann sum h sum_k e^{-l k h} over
    # [0, T] plus the tail M / |beta| e^{-l T} (T = steps h; the tail is 1e-4 of the whole, far
    # above the rounding); both computed here to 40 digits
    import mpmath

    mpmath.mp.dps = 40
    for lam in (0.25, 4.0, 20.0):  # 20: a horizon T = ln(1e4 M) / |beta| below 1
        enc = exact(np.array([[[-lam]]]))
        d = cm.decay_bounds(enc, search="none")
        gain = float(cm.l1_gains(enc, np.eye(1), np.eye(1), d, method="entrywise")[0])
        dec = cm.verify_decay(enc, d.P)
        M, beta = float(dec.M[0]), float(dec.beta[0])
        T = math.log(1e4 * M) / abs(beta)
        steps = max(cm.L1_STEPS, math.ceil(2.0 * float(cm._inf_norm_upper(enc)[0]) * T))
        h = mpmath.mpf(T / steps)
        q = mpmath.exp(-lam * h)
        riemann = h * (1 - q**steps) / (1 - q)
        tail = mpmath.mpf(M) / abs(mpmath.mpf(beta)) * q**steps
        assert mpmath.mpf(gain) >= riemann + tail, lam
        # above it by the hull's second-order term (l h)^2 / 2 on each step, at most
        assert gain <= float(riemann + tail) * (1 + float(lam * h) ** 2), lam
        # the Lyapunov-norm bound (the default) obeys the integral's closed form as well
        lyap = float(cm.l1_gains(enc, np.eye(1), np.eye(1), d)[0])
        assert math.isfinite(lyap) and Fraction(lyap) >= 1 / Fraction(lam), lam


def test_a_badly_scaled_enclosure_with_unstable_members_is_refused_in_both_coordinates():
    # "scaled" (a Jordan block in units diag(1e6, 1e-6)) with diagonal entries in [-3, 1]: its
    # midpoint is Hurwitz, so the refused bound is retried in balanced coordinates, where it is
    # refused again (the member with diagonal 1 is unstable); the balanced bound mapped back
    # claims nothing: M = inf, margin = -inf, as float arrays (DecayBounds' types)
    F = MATRICES["scaled"]
    rad = np.diag([2.0, 2.0])[None]
    enc = Enclosure(F[None], rad)
    out = cm.decay_bounds(enc)
    assert not out.verified[0] and out.M[0] == math.inf and out.ratio[0] == math.inf
    Fb, d = cm._balance(enc)
    assert (d != 1.0).any()
    sub = cm._decay_bounds(Fb, "full")
    assert not sub.verified.any()
    back = cm._unbalance(sub, d)
    assert not back.verified[0]
    assert back.M.dtype == np.float64 and back.M[0] == math.inf
    assert back.margin.dtype == np.float64 and back.margin[0] == -math.inf


def test_l1_entrywise_sum_and_tail_against_exact_arithmetic():
    # exp(A h) = I / 2 and its hull over [0, h] = I, exactly (no radius): C exp(A k h) G =
    # 6 / 2^k, so the upper Riemann sum is h sum_k 6 / 2^k, and the tail ||C|| M / |beta|
    # ||exp(A T) G|| = 2 M / |beta| 5 / 2^steps; the bound is at least their sum, exactly, and
    # above it by its rounding only (M, beta chosen apart from 1 so that each factor counts)
    E, hull = exact((np.eye(2) / 2)[None]), exact(np.eye(2)[None])
    C, G = np.array([[2.0, 0.0]]), np.array([[3.0], [4.0]])
    M, beta, h, steps = 4.0, -0.5, 0.25, 12
    out = cm._l1_entrywise(E, hull, C, G, np.array([M]), np.array([beta]), np.array([h]), steps)
    riemann = sum(Fraction(h) * 6 / Fraction(2) ** k for k in range(steps))
    tail = 2 * Fraction(M) / abs(Fraction(beta)) * 5 / Fraction(2) ** steps
    assert Fraction(float(out[0])) >= riemann + tail
    assert float(out[0]) <= float(riemann + tail) * (1 + 1e-9)


def test_the_l1_bounds_of_example_5_1_against_their_closed_forms():
    # scalar x and e: e' = l2 e - dw/dt, x' = l1 x + b Kw e (l1 = a + b K, l2 = -L Bw, exact
    # for the float gains), so int |e-response| = 1 / |l2| and the state's impulse response
    # b Kw (e^{l1 s} - e^{l2 s}) / (l1 - l2) has one sign: int = |b Kw| / (l1 l2), exactly.
    # The L1 bounds (operator norm and direction-wise; one channel) are at least alpha times
    # these and above them by the Riemann sum's excess only
    d = DESIGNS["example 5.1"]
    alpha = 0.7
    c = certify(d, alpha=alpha, tight=True)
    AK, BKw, F, _ = _loop(d)
    l1, l2, bkw = AK[0][0], F[0][0], BKw[0][0]
    assert l1 < 0 and l2 < 0 and bkw != 0
    a = Fraction(alpha)
    err, state = a / abs(l2), a * abs(bkw) / (l1 * l2)
    assert c.error_bound_l1 is not None and Fraction(c.error_bound_l1) >= err
    assert c.error_bound_l1 <= float(err) * (1 + L1_RTOL)
    for key in ("l1", "l1_direction"):
        assert Fraction(c.state_bounds[key]) >= state, key
        assert c.state_bounds[key] <= float(state) * (1 + L1_RTOL), key


def _direction_l1(F: np.ndarray, c: np.ndarray, points: int = 8001) -> float:
    """int_0^inf ||exp(F' s) c|| ds by the trapezoid rule over [0, 60 / |abscissa|] (scipy's
    expm), shrunk by 1e-3 for the quadrature error: a lower bound of every valid L1 bound of the
    error (eq. (5): e' = F e - dw/dt, so the response to dw/dt in direction c is exp(F s) c)."""
    s_max = 60.0 / -np.linalg.eigvals(F).real.max()
    ds = s_max / (points - 1)
    step = scipy.linalg.expm(F.T * ds)
    x, vals = c.copy(), np.empty(points)
    for k in range(points):
        vals[k] = np.linalg.norm(x)
        x = step @ x
    return float(np.trapezoid(vals, dx=ds)) * (1 - 1e-3)


def test_the_error_l1_bound_of_two_channels_covers_each_direction():
    # nw = 2: the direction-wise refinement is computed too (and noted when it is the smaller);
    # either way alpha int ||exp(F' s) c|| ds <= the error bound for each unit c
    d = DESIGNS["nonnormal L"]
    alpha = 0.7
    c = certify(d, alpha=alpha, tight=True)
    F = np.asarray(d.observer_matrix, dtype=float)
    assert c.error_bound_l1 is not None and c.error_bound_l1 < c.error_bound
    for v in (np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([0.6, -0.8])):
        assert c.error_bound_l1 >= alpha * _direction_l1(F, v), v
    # the smaller of the two gains is used, rounded up, and a note names the direction-wise one
    # (with the operator-norm figure) exactly when it is the smaller
    arr = cm.certify_arrays(
        d.plant.A[None], d.plant.B[None], d.plant.Bw[None], d.K[None], d.Kw[None], d.L[None]
    )
    for l1, by_dir in ((2.0, 1.5), (1.5, 2.0), (1.5, math.inf), (math.inf, math.inf)):
        notes: list[str] = []
        got = cm._error_l1(
            dataclasses.replace(
                arr, error_l1_gain=np.array([l1]), error_dir_gain=np.array([by_dir])
            ),
            alpha,
            notes,
        )
        if math.isfinite(min(l1, by_dir)):
            assert Fraction(got) >= Fraction(alpha) * Fraction(min(l1, by_dir)), (l1, by_dir)
            assert got <= alpha * min(l1, by_dir) * (1 + 1e-15)
        else:
            assert got == math.inf
        assert len(notes) == (by_dir < l1), (l1, by_dir, notes)
        if notes:
            assert notes[0].startswith("error_bound_l1 is the direction-wise L1 bound")
            assert float(notes[0].rsplit(" ", 1)[1]) >= alpha * l1


def test_expm_step_beyond_its_remainder_bound_encloses_nothing():
    # the remainder bound ||Ah||^{k+1} / (k+1)! / (1 - ||Ah|| / (k+2)) holds for ||Ah|| < k + 2
    # only (beyond it, it is negative: an "enclosure" with a negative radius, excluding exp(A h));
    # there both enclosures are unbounded, whatever the caller passes
    A = np.array([[-4000.0, 0.0], [0.0, -1.0]])
    for h, order in ((0.006, 18), (0.0011, 2), (0.001, 2)):  # ||A h||: 24, 4.4, 4 (= k + 2)
        E, hull = cm._expm_step(exact(A[None]), np.array([h]), order=order)
        assert (E.rad == math.inf).all() and (hull.rad == math.inf).all(), (h, order)
    E, hull = cm._expm_step(exact(A[None]), np.array([0.00099]), order=2)  # 3.96 < 4
    assert np.isfinite(E.rad).all() and (E.rad > 0).all()


def test_a_stiff_loop_gets_enough_steps_or_no_entrywise_bound():
    # A = diag(-1, -k): int ||exp(A s)|| ds = int e^{-s} ds = 1. The entrywise bound needs
    # 2 ||A|| T steps to keep ||A h|| <= 1/2 (T = ln(1e4 M) / |beta| ~ 9.2): k = 300 takes
    # ~5500 steps (more than the default 1500) and is then tight; k = 4000 would need more
    # than L1_MAX_STEPS and gets no entrywise bound; the default (Lyapunov-norm) bound is
    # finite and sound for both
    for k, entrywise_finite in ((300.0, True), (4000.0, False)):
        enc = exact(np.diag([-1.0, -k])[None])
        d = cm.decay_bounds(enc)
        got = float(cm.l1_gains(enc, np.eye(2), np.eye(2), d, method="entrywise")[0])
        if entrywise_finite:
            assert 1.0 <= got <= 1.0 + L1_RTOL, k
        else:
            assert got == math.inf, k
        lyap = float(cm.l1_gains(enc, np.eye(2), np.eye(2), d)[0])
        assert 1.0 <= lyap <= 1.0 + L1_RTOL, k


def bounds_of(enc: Enclosure) -> tuple[list[list[Fraction]], list[list[Fraction]]]:
    """mid -+ rad of the first matrix of an enclosure, exactly."""
    m, r = frac(enc.mid[0]), frac(enc.rad[0])
    return add(m, neg(r)), add(m, r)


def test_expm_step_encloses_the_exponential_of_every_member_of_an_enclosure():
    # A = mid +- rad: the enclosures hold exp(X h) and exp(X tau), tau in [0, h], for every X in
    # it; checked exactly at the vertices (each entry of exp(X tau) is monotone in X here: X >= 0
    # entrywise, so the vertices are the extremes), a radius of the terms dropped or subtracted
    # in the hull leaves the upper vertex out
    from _exact import expm_enclosure

    mid = np.array([[1.0, 0.5], [0.25, 2.0]])
    rad = np.array([[0.1, 0.05], [0.0, 0.2]])
    h = 0.15  # ||(mid + rad) h||_inf = 0.3675 <= 1/2
    E, hull = cm._expm_step(Enclosure(mid[None], rad[None]), np.array([h]))
    lo_e, hi_e = bounds_of(E)
    lo_h, hi_h = bounds_of(hull)
    for sign in (-1, 1):
        X = add(frac(mid), scale(frac(rad), Fraction(sign)))
        for tau, lo, hi in (
            (h, lo_e, hi_e),
            (0.0, lo_h, hi_h),
            (h / 2, lo_h, hi_h),
            (h, lo_h, hi_h),
        ):
            S, R = expm_enclosure([[v * Fraction(tau) for v in row] for row in X])
            for i in range(2):
                for j in range(2):
                    assert lo[i][j] <= S[i][j] - R and S[i][j] + R <= hi[i][j], (sign, tau, i, j)


def test_the_rounding_residual_note_says_why_and_names_w_max():
    # the 4WS: Bw = -B Kw has an exact solution Kw (exact_matching), its float Kw only rounds;
    # "random": Bw = B X in floats, so Bw is in range(B) only to rounding
    for name, why in (
        ("4ws v=30", "an exact Kw exists"),
        ("random", "Bw is in the range of B only to rounding"),
    ):
        c = certify(DESIGNS[name], alpha=1.0, ellipsoid=False)
        assert c.residual_gain > 0, name
        (note,) = [n for n in c.notes if "B Kw + Bw = 0 only to rounding" in n]
        assert note.endswith(f"({why}; give {cm.option('w_max')} to include it)"), (name, note)


def test_l1_entrywise_covers_a_sum_that_loses_every_term_after_the_first(monkeypatch):
    # the Riemann sum of steps terms h ||C exp(A k h) hull G||: with norm bounds 1, then u (each
    # a tie that rounds back to the even 1.0), the float sum loses every term after the first,
    # (steps - 1) u in all; at L1_MAX_STEPS steps that is above a fixed 1e-12 allowance, so the
    # allowance must grow with the number of steps (the norms are given: only the sum is tested)
    cm = importlib.import_module("qfi_opt.certify")
    u, steps = 2.0**-53, cm.L1_MAX_STEPS
    calls = iter([1.0] + [u] * (steps - 1) + [1.0, 0.0])  # the steps, then ||C|| and ||P G||
    monkeypatch.setattr(cm, "norm2_upper", lambda X: np.array([next(calls)]))
    E = exact(np.full((1, 1, 1), 0.5))
    one = np.ones((1, 1))
    got = cm._l1_entrywise(E, E, one, one, np.ones(1), -np.ones(1), np.ones(1), steps)
    assert Fraction(float(got[0])) >= 1 + (steps - 1) * Fraction(u)
    assert float(got[0]) <= 1 + 1e-10


# --- DecayBounds.better / merge: a whole proven instance is kept, never a mix ------------------
_FIELDS = ("M", "beta", "P", "margin", "p_min", "verified", "method")


def _stack(M, beta, verified, tag: str) -> cm.DecayBounds:
    """A stack whose every field differs per instance and per stack (a mix is visible)."""
    k = len(M)
    off = 0.5 if tag == "b" else 0.0
    return cm.DecayBounds(
        np.array(M, dtype=float),
        np.array(beta, dtype=float),
        np.stack([(i + 1 + off) * np.eye(2) + off for i in range(k)]),
        np.arange(k) + 0.1 + off,
        np.arange(k) + 0.2 + off,
        np.array(verified, dtype=bool),
        tuple(f"{tag}{i}" for i in range(k)),
    )


def _same(got: cm.DecayBound, want: cm.DecayBound) -> bool:
    return all(np.array_equal(getattr(got, f), getattr(want, f)) for f in _FIELDS)


def test_better_keeps_the_whole_instance_with_the_smaller_proven_ratio():
    # ratios (self, other): 2 vs 1, 1 vs 2, unverified 0.1 vs 3, 3 vs unverified 0.1,
    # beta >= 0 (no ratio) vs 5, 4 vs beta >= 0
    a = _stack([2, 1, 0.1, 3, 1, 4], [-1, -1, -1, -1, 0.5, -1], [1, 1, 0, 1, 1, 1], "a")
    b = _stack([1, 2, 3, 0.1, 5, 1], [-1, -1, -1, -1, -1, 0.5], [1, 1, 1, 0, 1, 1], "b")
    want = ["b", "a", "b", "a", "b", "a"]
    got = a.better(b)
    assert got.method == tuple(f"{w}{i}" for i, w in enumerate(want))
    for i, w in enumerate(want):
        assert _same(got.at(i), (b if w == "b" else a).at(i)), i
    assert np.array_equal(got.ratio, np.minimum(a.ratio, b.ratio))


def test_merge_replaces_only_the_given_entries_and_only_where_better():
    a = _stack([2, 1, 3, 4, 5], [-1, -1, -1, -1, -1], [1, 1, 1, 1, 1], "a")
    before = {f: np.copy(getattr(a, f)) for f in _FIELDS}
    b = _stack([1, 9], [-1, -1], [1, 1], "b")  # for entries 3 (better) and 1 (worse)
    idx = np.array([3, 1])
    got = a.merge(idx, b)
    assert got.method == ("a0", "a1", "a2", "b0", "a4")
    for i in (0, 1, 2, 4):
        assert _same(got.at(i), a.at(i)), i
    assert _same(got.at(3), b.at(0))
    for f in _FIELDS:  # the stack merged into is left as it was
        assert np.array_equal(getattr(a, f), before[f]), f


# --- Certificate.error_envelope / state_envelope / summary -------------------------------------
TIMES = (0.0, 0.05, 0.7, 3.0, 20.0)


def test_error_envelope_is_eq_8_by_quadrature():
    c = certify(DESIGNS["example 5.1"], alpha=0.7)
    M, b, e0 = c.M, c.beta, 0.3
    for t in TIMES:
        conv = quad(lambda s, t=t: c.alpha * M * math.exp(b * (t - s)), t)
        want = M * math.exp(b * t) * e0 + conv
        assert c.error_envelope(np.array([t]), e0)[0] == pytest.approx(want, rel=1e-11), t
    assert c.error_envelope(np.array([1e4 / abs(b)]), e0)[0] <= c.error_bound


def _ellipsoid(c, t: float, z0: np.ndarray) -> float:
    n = c.design.plant.n
    Q, lam = c.ellipsoid_Q, c.ellipsoid_rate
    V0 = float(z0 @ np.linalg.solve(Q, z0))
    qx = float(np.linalg.eigvalsh(Q[:n, :n])[-1])
    return math.sqrt(qx * (math.exp(-lam * t) * V0 + c.alpha**2 * (1.0 - math.exp(-lam * t))))


def test_state_envelope_is_the_smaller_of_the_cascade_and_the_ellipsoid_envelope():
    d = DESIGNS["example 5.1"]
    c = certify(d, alpha=0.7)
    assert all(math.isfinite(c.state_bounds[k]) for k in ("cascade", "ellipsoid"))
    x0 = np.linspace(1.0, 2.0, d.plant.n)
    e0 = np.linspace(-0.5, 0.5, d.plant.nw) + 0.1
    z0 = np.concatenate([x0, e0])
    x0n, e0n = float(np.linalg.norm(x0)), float(np.linalg.norm(e0))
    only_cascade = dataclasses.replace(c, ellipsoid_Q=None)
    only_ellipsoid = dataclasses.replace(c, state_bounds={**c.state_bounds, "cascade": math.inf})
    unverified_loop = dataclasses.replace(
        c, closed_loop=dataclasses.replace(c.closed_loop, verified=False)
    )
    no_rate = dataclasses.replace(only_ellipsoid, ellipsoid_rate=None)
    no_bound = dataclasses.replace(c, state_bounds={k: math.inf for k in c.state_bounds})
    for t in TIMES:
        ts = np.array([t])
        cas, ell = cascade(c, t, x0n, e0n), _ellipsoid(c, t, z0)
        for cert, want in (
            (c, min(cas, ell)),
            (only_cascade, cas),
            (only_ellipsoid, ell),
            (unverified_loop, ell),
            (no_rate, math.inf),
            (no_bound, math.inf),
        ):
            got = float(cert.state_envelope(ts, x0, e0)[0])
            if math.isinf(want):
                assert got == math.inf, t
            else:  # a float evaluation: the ellipsoid's V0 and lambda_max are inflated by 1e-9
                assert want * (1 - 1e-11) <= got <= want * (1 + 1e-8), (t, got, want)


def test_state_envelope_with_equal_or_nearly_equal_rates_bounds_the_convolution():
    c = certify(DESIGNS["example 5.1"], alpha=0.7)
    c = dataclasses.replace(c, ellipsoid_Q=None)
    x0, e0 = np.ones(c.design.plant.n), np.ones(c.design.plant.nw)
    x0n, e0n = float(np.linalg.norm(x0)), float(np.linalg.norm(e0))
    for rel in (0.0, 1e-10, -1e-10, 1e-6):
        b0 = c.beta * (1 + rel)
        cert = dataclasses.replace(c, closed_loop=dataclasses.replace(c.closed_loop, beta=b0))
        for t in TIMES[1:]:
            want = cascade(c, t, x0n, e0n, beta0=b0)
            got = float(cert.state_envelope(np.array([t]), x0, e0)[0])
            # t e^{max(b, b0) t} for the rates within 1e-9, the closed form beyond
            assert want * (1 - 1e-9) <= got <= want * (1 + 1e-8), (rel, t, got, want)


def test_summary_carries_every_figure_of_the_certificate():
    import json

    d = DESIGNS["example 5.1"]
    for c in (certify(d, alpha=0.7, tight=True), certify(d, alpha=0.5, w_max=2.0)):
        s = json.loads(json.dumps(c.summary()))
        assert set(d.summary()) <= set(s)
        for key in ("alpha", "M", "beta", "error_bound", "error_bound_l1", "residual_gain"):
            assert s[key] == getattr(c, key), key
        for key in ("state_bound", "ellipsoid_rate", "w_max", "verified"):
            assert s[key] == getattr(c, key), key
        assert s["state_bounds"] == c.state_bounds
        assert s["observer_certificate"] == json.loads(json.dumps(c.observer.as_dict()))
        assert s["closed_loop_certificate"] == json.loads(json.dumps(c.closed_loop.as_dict()))
        assert s["ellipsoid_Q"] == c.ellipsoid_Q.tolist()
        assert s["notes"] == list(c.notes)
    s = dataclasses.replace(c, ellipsoid_Q=None).summary()
    assert s["ellipsoid_Q"] is None


# --- certify_arrays / _tight_gains of a stack ----------------------------------------------------
_GAINS = (
    "error_gain",
    "cascade_gain",
    "mismatch_gain",
    "BKw_norm",
    "verified",
    "error_l1_gain",
    "state_l1_gain",
    "error_dir_gain",
    "state_dir_gain",
)


def _arrays(*ds, **kw) -> cm.CertificateArrays:
    def st(get):
        return np.stack([get(d) for d in ds])

    return cm.certify_arrays(
        st(lambda d: d.plant.A),
        st(lambda d: d.plant.B),
        st(lambda d: d.plant.Bw),
        st(lambda d: d.K),
        st(lambda d: d.Kw),
        st(lambda d: d.L),
        **kw,
    )


def test_certify_arrays_of_a_stack_certifies_each_design_as_if_alone():
    # example 5.1 (one channel: no direction-wise error bound, the L1 bound is it) with L and 2 L
    d = DESIGNS["example 5.1"]
    d2 = design(d.plant, L=2 * d.L)
    both = _arrays(d, d2, tight=True)
    for k, dk in enumerate((d, d2)):
        alone = _arrays(dk, tight=True)
        for f in _GAINS:
            got = getattr(both, f)
            assert got.shape == (2,), f
            # the same up to the step counts of the L1 sums (chosen for the stack)
            assert got[k] == pytest.approx(getattr(alone, f)[0], rel=1e-8), (f, k)
        assert both.ellipsoid.gain[k] == alone.ellipsoid.gain[0]
        assert both.observer.at(k).M == alone.observer.at(0).M
        assert both.closed_loop.at(k).beta == alone.closed_loop.at(0).beta
    assert both.verified.all() and np.isinf(both.error_dir_gain).all()
    for f in ("error_l1_gain", "state_l1_gain", "state_dir_gain"):
        assert np.isfinite(getattr(both, f)).all(), f
    # eq. (9) per unit alpha in closed form: -L Bw = -l (scalar), M = 1, so M / |beta| = 1 / l
    assert Fraction(both.error_gain[1]) >= 1 / (2 * Fraction(d.L[0, 0]))
    assert both.error_gain[1] <= 0.5 / d.L[0, 0] * (1 + 1e-8)


def test_two_channels_get_a_direction_wise_error_bound():
    # nw = 2 (nonnormal L): the direction-wise refinement is computed, finite and covers each
    # direction's exact L1 integral (the error bound uses the smaller of the two)
    d = DESIGNS["nonnormal L"]
    arr = _arrays(d, tight=True)
    F = np.asarray(d.observer_matrix, dtype=float)
    assert np.isfinite(arr.error_dir_gain[0]) and np.isfinite(arr.error_l1_gain[0])
    for v in (np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([0.6, -0.8])):
        assert arr.error_dir_gain[0] >= _direction_l1(F, v), v


@pytest.mark.parametrize("name", ["example 5.1", "4ws v=30", "nonnormal L", "random"])
def test_certify_arrays_gains_are_exact_upper_bounds_of_their_products(name):
    # per unit alpha, each figure in rational arithmetic against the proven factors it is made of
    # (not through certify, whose own rounding up of alpha times the gain would hide a gain
    # rounded down)
    d = DESIGNS[name]
    arr = _arrays(d)
    AK, BKw, F, _ = _loop(d)
    obs, cl = arr.observer.at(0), arr.closed_loop.at(0)
    assert arr.verified[0] and obs.verified and cl.verified
    assert decay_holds(F, obs.P, obs.beta) and cond_at_most(obs.P, obs.M)
    assert decay_holds(AK, cl.P, cl.beta) and cond_at_most(cl.P, cl.M)
    ratio = Fraction(obs.M) / abs(Fraction(obs.beta))
    ratio0 = Fraction(cl.M) / abs(Fraction(cl.beta))
    assert Fraction(arr.error_gain[0]) >= ratio
    assert norm2_at_most(BKw, Fraction(arr.BKw_norm[0]))
    assert Fraction(arr.cascade_gain[0]) >= ratio0 * Fraction(arr.BKw_norm[0]) * ratio
    r = add(BKw, frac(d.plant.Bw))
    if any(v != 0 for row in r for v in row):
        assert norm2_at_most(r, Fraction(arr.mismatch_gain[0]) / ratio0)
    else:
        assert arr.mismatch_gain[0] >= 0
    # the product M0 / |beta0| times the proven bound on ||B Kw + Bw|| rounded up, not only
    # covering ||r|| (the norm bound's own slack would hide a product rounded down)
    p = d.plant
    nr = norm2_upper(exact(p.B[None]) @ exact(d.Kw[None]) + exact(p.Bw[None]))[0]
    assert Fraction(arr.mismatch_gain[0]) >= Fraction(cl.ratio) * Fraction(nr)
    assert arr.mismatch_gain[0] <= cl.ratio * nr * (1 + 1e-14)  # of B Kw + Bw, not another
    # and no looser than the rounding: a few ulps above the float products
    assert arr.error_gain[0] <= float(ratio) * (1 + 1e-14)
    assert arr.cascade_gain[0] <= float(ratio0 * Fraction(arr.BKw_norm[0]) * ratio) * (1 + 1e-14)


def test_certify_arrays_without_an_ellipsoid_search_claims_no_ellipsoid():
    d = DESIGNS["example 5.1"]
    n, nw = d.plant.n, d.plant.nw
    for kw in ({"ellipsoid": False}, {"search": "none"}):
        arr = _arrays(d, **kw)
        assert np.isinf(arr.ellipsoid.gain).all(), kw
        assert arr.ellipsoid.Q.shape == (1, n + nw, n + nw) and np.isnan(arr.ellipsoid.rate).all()
        assert arr.state_gain[0] == arr.cascade_gain[0] and np.isfinite(arr.cascade_gain[0])
    arr = _arrays(d, ellipsoid=False, tight=True)  # the direction-wise tail then has no Q
    assert np.isinf(arr.ellipsoid.gain).all() and np.isfinite(arr.state_dir_gain).all()


def test_certify_arrays_defaults_and_an_unproven_observer():
    # the defaults: the full search with the ellipsoid, no L1 bounds (tight=False)
    d = DESIGNS["example 5.1"]
    arr = _arrays(d)
    assert np.isfinite(arr.ellipsoid.gain).all() and np.isfinite(arr.ellipsoid.rate).all()
    for f in ("error_l1_gain", "state_l1_gain", "error_dir_gain", "state_dir_gain"):
        assert np.isinf(getattr(arr, f)).all(), f
    # the search named "full" is the default one: the same proven figures
    full = _arrays(d, search="full")
    for f in _GAINS:
        assert np.array_equal(getattr(arr, f), getattr(full, f)), f
    # L of the wrong sign (-L Bw not Hurwitz): nothing about the error is proven, and so no
    # cascade; the closed loop's own figures stay (a float array, inf where unproven)
    bad = types.SimpleNamespace(plant=d.plant, K=d.K, Kw=d.Kw, L=-d.L)  # design() refuses it
    both = _arrays(d, bad, tight=True)
    assert both.verified.tolist() == [True, False]
    for f in ("error_gain", "cascade_gain", "error_l1_gain"):
        got = getattr(both, f)
        assert got.dtype == np.float64 and np.isfinite(got[0]) and got[1] == np.inf, f
    assert both.mismatch_gain.dtype == np.float64 and np.isfinite(both.mismatch_gain).all()


def test_verify_ellipsoid_decides_the_invariance_lmi():
    # z' = -z + d (scalar): Q > 0 satisfies -[[-2 Q + lam Q, 1], [1, -lam]] > 0 iff
    # lam (2 - lam) Q > 1 (lam < 2), smallest Q = 1 at lam = 1: the reachable set |z| < 1
    enc, G = exact(np.array([[[-1.0]]])), np.ones((1, 1))
    Q = lambda q: np.full((1, 1, 1), q)  # noqa: E731
    lam1 = np.array([1.0])
    assert cm.verify_ellipsoid(enc, G, Q(1.0 + 1e-12), lam1).all()
    assert not cm.verify_ellipsoid(enc, G, Q(1.0), lam1).any()  # the boundary: not strict
    assert not cm.verify_ellipsoid(enc, G, Q(1.0 - 1e-12), lam1).any()
    assert cm.verify_ellipsoid(enc, G, Q(4.0 / 3.0 + 1e-9), np.array([0.5])).all()
    assert not cm.verify_ellipsoid(enc, G, Q(4.0 / 3.0 - 1e-9), np.array([0.5])).any()
    for lam in (0.0, -1.0, np.nan, np.inf, 2.0):
        assert not cm.verify_ellipsoid(enc, G, Q(10.0), np.array([lam])).any(), lam
    assert not cm.verify_ellipsoid(enc, G, Q(np.nan), lam1).any()
    # for every A of the enclosure: A = -a, a in [0.99, 1.01], needs lam (2 a - lam) Q > 1 at
    # a = 0.99, i.e. Q > 1 / 0.98 = 1.0204...
    wide = Enclosure(np.array([[[-1.0]]]), np.array([[[0.01]]]))
    assert not cm.verify_ellipsoid(wide, G, Q(1.02), lam1).any()  # fails at a = 0.99
    assert cm.verify_ellipsoid(exact(np.array([[[-1.01]]])), G, Q(1.02), lam1).all()
    assert cm.verify_ellipsoid(wide, G, Q(1.1), lam1).all()


def test_ratio_is_m_over_abs_beta_only_where_proven_and_decaying():
    # M / |beta| bounds int_0^inf ||exp(F t)|| dt only for a verified beta < 0; anything else
    # (unverified, beta = 0, beta > 0) is inf, for one bound and for each instance of a stack
    cases = [(2.0, -0.5, True), (2.0, -0.5, False), (2.0, 0.0, True), (2.0, 0.5, True)]
    one = [cm.DecayBound(M, b, np.eye(1), 0.0, 1.0, ok, "test").ratio for M, b, ok in cases]
    assert one == [4.0, math.inf, math.inf, math.inf]
    M, beta, ok = (np.array(v) for v in zip(*cases, strict=True))
    stack = cm.DecayBounds(M, beta, np.ones((4, 1, 1)), np.zeros(4), np.ones(4), ok, ("t",) * 4)
    assert stack.ratio.tolist() == one
    assert [stack.at(k).ratio for k in range(4)] == one


def test_a_certificate_is_verified_only_when_both_decay_bounds_are():
    # example 5.1 (a = 1, b = 4, bw = 1) with a gain replaced: K = (0.5 - a) / b puts A + B K
    # at +0.5, L = -0.5 / bw puts -L Bw at +0.5. The certificate then claims nothing it has not
    # proven: the error bound alpha M / |beta| = 0.1 / 0.25 = 0.4 of the intact observer stands,
    # the state bound is inf, and the whole is not verified, with a note naming the failure
    d = DESIGNS["example 5.1"]
    p = d.plant
    assert certify(d, alpha=0.1).verified
    bad_k = certify(dataclasses.replace(d, K=(0.5 - p.A) / p.B), alpha=0.1)
    assert bad_k.observer.verified and not bad_k.closed_loop.verified and not bad_k.verified
    assert Fraction(bad_k.error_bound) >= Fraction(4, 10) and bad_k.error_bound <= 0.4 * (1 + 1e-8)
    assert bad_k.state_bound == math.inf
    assert "no (M0, beta0) of A + B K verified" in bad_k.notes
    bad_l = certify(dataclasses.replace(d, L=-0.5 / p.Bw), alpha=0.1)
    assert bad_l.closed_loop.verified and not bad_l.observer.verified and not bad_l.verified
    assert bad_l.error_bound == math.inf and bad_l.state_bound == math.inf
    assert "no (M, beta) of -L Bw verified" in bad_l.notes
