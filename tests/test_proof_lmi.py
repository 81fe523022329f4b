"""The LMIs' optima pinned against optima known independently.

A rigorous certificate can be loose and still be "verified"; what the LMIs deliver is the
tightness. Each LMI's answer is compared here with its optimum obtained another way:

* the decay-rate LMI (min cond P s.t. F'P + PF <= 2 beta P) for triangular 2 x 2 matrices
  F = [[-l1, a], [0, -l2]]: with P = [[1, q], [q, r]] the constraint is r >= r_min(q) (derived
  by hand below), so min cond P is a one-dimensional minimum, and M / |beta| = the minimum over
  beta of sqrt(min cond) / |beta| (nested scalar minimisation); for a Jordan block in closed
  form, 2 a / l^2 at beta = -l / 2;
* scalar, normal and diagonal F: M = 1, beta = the spectral abscissa (closed form);
* the invariant ellipsoid of (15): at each rate its optimum solves a Lyapunov equation, here
  solved by scipy (not the Kronecker solve of qfi_opt) and minimised over the rate by scipy;
* the observer-gain and state-feedback LMIs in closed form for one disturbance / a scalar plant,
  and the constant observer gain of the 4WS range as a small QP solved by scipy.

Tolerances are named with where they come from (the LMI's strictness margin DELTA = 1e-6 and
the golden-section searches).
"""

from __future__ import annotations

import functools
import importlib
import math

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

import qfi_opt
from qfi_opt import lmi
from qfi_opt.verify import exact

cm = importlib.import_module("qfi_opt.certify")

#: M / |beta| of decay_bounds against the optimum over quadratic Lyapunov functions: the search
#: over beta (8 values, 14 golden steps) and the LMI's margin DELTA leave it this far above.
RATIO_RTOL = 1e-4
#: The decay rate at which that optimum is attained: the ratio is flat there, so beta is known
#: less precisely than the ratio.
BETA_RTOL = 2e-2
#: cond P of one decay-rate LMI solve against its optimum (the margin DELTA = 1e-6 relative).
COND_RTOL = 1e-4
#: The ellipsoid's state bound against the optimum over the rate (12 golden steps, eps = 1e-8).
ELLIPSOID_RTOL = 1e-4
#: Closed-form gains of the observer and state-feedback LMIs: Clarabel's tolerance (1e-8).
GAIN_RTOL = 1e-6


# --- the decay-rate LMI of a triangular 2 x 2 matrix, by hand ---------------------------------------


def _minimum(cond, span: float, points: int) -> float:
    """min over q in [-span, span] of cond(q): the best of ``points`` grid values, refined by
    a bounded scalar search between the best point's neighbours."""
    qs = np.linspace(-span, span, points)
    q0 = qs[np.argmin([cond(q) for q in qs])]
    step = qs[1] - qs[0]
    res = scipy.optimize.minimize_scalar(
        cond, bounds=(q0 - step, q0 + step), method="bounded", options={"xatol": 1e-13}
    )
    return float(min(res.fun, cond(q0)))


def triangular_min_cond(l1: float, l2: float, a: float, beta: float) -> float:
    """min cond P over P > 0 with F'P + PF <= 2 beta P, F = [[-l1, a], [0, -l2]], beta > -l1, -l2.

    P is defined up to scale with p11 > 0: P = [[1, q], [q, r]]. Then
    S = 2 beta P - F'P - PF = [[2 (beta + l1), q (2 beta + l1 + l2) - a],
                               [q (2 beta + l1 + l2) - a, 2 r (beta + l2) - 2 q a]],
    and S >= 0 iff r >= r_min(q) = ((q (2 beta + l1 + l2) - a)^2 / (2 (beta + l1)) + 2 q a)
    / (2 (beta + l2)). For fixed q, cond P = (s + d) / (s - d), s = (1 + r) / 2,
    d = sqrt(((r - 1) / 2)^2 + q^2), falls until r = 1 + 2 q^2 and rises after (d/dr of d^2 / s^2
    is 4 (r - 1 - 2 q^2) / (1 + r)^3), so r = max(r_min(q), 1 + 2 q^2); then minimise over q.
    """
    g1, g2, h = beta + l1, beta + l2, 2 * beta + l1 + l2

    def cond(q: float) -> float:
        r_min = ((q * h - a) ** 2 / (2 * g1) + 2 * q * a) / (2 * g2)
        r = max(r_min, 1 + 2 * q * q)
        s, d = (1 + r) / 2, math.hypot((r - 1) / 2, q)
        return (s + d) / (s - d)

    return _minimum(cond, 4 * (1 + abs(a) / min(g1, g2)), 801)


@functools.cache
def triangular_best_ratio(l1: float, l2: float, a: float) -> tuple[float, float]:
    """(min over beta of sqrt(min cond) / |beta|, the minimising beta): nested scalar minima."""
    s = -min(l1, l2)

    def ratio(beta: float) -> float:
        return math.sqrt(triangular_min_cond(l1, l2, a, beta)) / abs(beta)

    betas = np.linspace(s * 0.999, s * 0.001, 120)
    b0 = betas[np.argmin([ratio(b) for b in betas])]
    step = betas[1] - betas[0]
    res = scipy.optimize.minimize_scalar(
        ratio, bounds=(b0 - step, b0 + step), method="bounded", options={"xatol": 1e-10}
    )
    return float(res.fun), float(res.x)


#: (l1, l2, a): Jordan blocks and triangular matrices whose best rate lies nearer the spectral
#: abscissa than half of it (there an LMI for the rate beta / 2 loses 7 %: -[[1, 10], [0, 2]])
TRIANGULAR = [
    (1.0, 1.0, 10.0),
    (2.0, 2.0, 3.0),
    (0.5, 0.5, 4.0),
    (1.0, 2.0, 10.0),
    (1.0, 1.5, 3.0),
    (0.1, 4.0, 5.0),
]


def test_the_jordan_optimum_in_closed_form():
    # for l1 = l2 = l the minimum over q is at q = 0 (P = diag(1, t^2), t = a / (2 (l + beta))):
    # M(beta) = a / (2 (l + beta)) and M / |beta| is smallest at beta = -l / 2, where it is
    # 2 a / l^2 (valid when a >= l); the nested minimisation agrees
    for lam, a in ((1.0, 10.0), (2.0, 3.0), (0.5, 4.0)):
        ratio, beta = triangular_best_ratio(lam, lam, a)
        assert ratio == pytest.approx(2 * a / lam**2, rel=1e-9)
        assert beta == pytest.approx(-lam / 2, rel=1e-6)


@pytest.mark.parametrize(("l1", "l2", "a"), TRIANGULAR)
def test_decay_bound_of_a_triangular_matrix_is_optimal(l1, l2, a):
    F = np.array([[-l1, a], [0.0, -l2]])
    ref, beta_ref = triangular_best_ratio(l1, l2, a)
    b = cm.decay_bounds(exact(F[None]), search="full").at(0)
    assert b.verified
    assert b.ratio >= ref * (1 - 1e-9)  # no quadratic certificate beats the optimum
    assert b.ratio <= ref * (1 + RATIO_RTOL), (b.ratio, ref)
    assert abs(b.beta - beta_ref) <= BETA_RTOL * abs(beta_ref), (b.beta, beta_ref)


@pytest.mark.parametrize(("l1", "l2", "a"), TRIANGULAR)
@pytest.mark.parametrize("theta", [0.3, 0.6, 0.9])
def test_decay_lmi_at_a_fixed_rate_is_optimal(l1, l2, a, theta):
    # one solve: the P returned satisfies the rate beta (with the margin), and its cond is the
    # optimum at that rate
    F = np.array([[-l1, a], [0.0, -l2]])
    beta = -theta * min(l1, l2)
    res = lmi.decay_lmi(F[None], np.array([beta]))
    assert res.ok[0]
    P = 0.5 * (res.values["P"][0] + res.values["P"][0].T)
    S = F.T @ P + P @ F - 2 * beta * P
    assert np.linalg.eigvalsh(S)[-1] < 0  # the rate asked, not a slower one
    w = np.linalg.eigvalsh(P)
    want = triangular_min_cond(l1, l2, a, beta)
    assert w[-1] / w[0] >= want * (1 - 1e-9)
    assert w[-1] / w[0] <= want * (1 + COND_RTOL), (w[-1] / w[0], want)


@pytest.mark.parametrize(("l1", "l2", "a"), TRIANGULAR[:4])
def test_common_lyapunov_of_one_matrix_is_the_decay_lmi(l1, l2, a):
    # the optima of the non-Jordan cases have q != 0 (a P that is not diagonal); a rate faster
    # than the spectral abscissa is infeasible (None) and the later rates are still solved
    F = np.array([[-l1, a], [0.0, -l2]])
    s = min(l1, l2)
    betas = [-1.2 * s, -0.3 * s, -0.6 * s]
    out = lmi.common_lyapunov([F], betas)
    assert len(out) == 3 and out[0] is None
    for beta, P in zip(betas[1:], out[1:], strict=True):
        assert P is not None
        w = np.linalg.eigvalsh(P)
        want = triangular_min_cond(l1, l2, a, beta)
        assert want * (1 - 1e-9) <= w[-1] / w[0] <= want * (1 + COND_RTOL), (w, want)
        assert np.linalg.eigvalsh(F.T @ P + P @ F - 2 * beta * P)[-1] < 0


@pytest.mark.parametrize(
    ("F", "ratio"),
    [
        (np.array([[-0.25]]), 4.0),  # scalar: M = 1, beta = -0.25 (example 5.1's observer)
        (-np.array([[2.0, 1.0], [-1.0, 2.0]]), 0.5),  # normal, eigenvalues -2 +- i
        (np.diag([-1.0, -3.0, -0.5]), 2.0),  # diagonal: beta = -0.5
    ],
)
def test_decay_bound_of_normal_matrices_is_exact(F, ratio):
    b = cm.decay_bounds(exact(F[None]), search="full").at(0)
    assert b.verified and b.M >= 1.0
    assert ratio <= b.ratio <= ratio * (1 + RATIO_RTOL)


# --- the invariant ellipsoid --------------------------------------------------------------------
def ellipsoid_reference(Acl: np.ndarray, n: int) -> float:
    """min over the rate lam of sqrt(lambda_max(Q_xx)), Q solving (Acl + lam/2) Q +
    Q (Acl + lam/2)' = -G G' / lam (scipy's Bartels-Stewart solver), G = [0; -I]."""
    nz = Acl.shape[0]
    G = np.vstack([np.zeros((n, nz - n)), -np.eye(nz - n)])
    s = -np.linalg.eigvals(Acl).real.max()

    def gain(lam: float) -> float:
        Q = scipy.linalg.solve_continuous_lyapunov(Acl + lam / 2 * np.eye(nz), -G @ G.T / lam)
        Qxx = 0.5 * (Q[:n, :n] + Q[:n, :n].T)
        return math.sqrt(np.linalg.eigvalsh(Qxx)[-1])

    lams = np.geomspace(1e-3 * s, 1.999 * s, 400)
    k = int(np.argmin([gain(x) for x in lams]))
    lo, hi = lams[max(k - 1, 0)], lams[min(k + 1, lams.size - 1)]
    res = scipy.optimize.minimize_scalar(
        gain, bounds=(lo, hi), method="bounded", options={"xatol": 1e-12}
    )
    return float(res.fun)


def _loop(d: qfi_opt.Design) -> np.ndarray:
    p = d.plant
    return np.block([[p.A + p.B @ d.K, p.B @ d.Kw], [np.zeros((p.nw, p.n)), -d.L @ p.Bw]])


@pytest.mark.parametrize("which", ["example 5.1", "4ws v=30", "4ws v=60"])
def test_ellipsoid_bound_is_optimal(which):
    if which == "example 5.1":
        d = qfi_opt.design(qfi_opt.load_model("scalar_input").linearize())
    else:
        v = float(which.split("=")[1])
        d = qfi_opt.design(qfi_opt.load_model("four_wheel_steering", v=v).linearize())
    Acl = _loop(d)
    ref = ellipsoid_reference(Acl, d.plant.n)
    e = cm.ellipsoid_bounds(exact(Acl[None]), d.plant.n)
    assert e.gain[0] >= ref * (1 - 1e-9)
    assert e.gain[0] <= ref * (1 + ELLIPSOID_RTOL), (e.gain[0], ref)


def test_ellipsoid_lmi_template_agrees_with_the_lyapunov_optimum():
    # lmi.ellipsoid_lmi (cvxpy + Clarabel) at a fixed rate: its optimum t = lambda_max(Q_xx) is
    # that of the Lyapunov solution (every feasible Q dominates it)
    d = qfi_opt.design(qfi_opt.load_model("four_wheel_steering", v=30.0).linearize())
    Acl = _loop(d)
    n, nz = d.plant.n, Acl.shape[0]
    G = np.vstack([np.zeros((n, nz - n)), -np.eye(nz - n)])
    lam = 0.8 * -np.linalg.eigvals(Acl).real.max()
    res = lmi.ellipsoid_lmi(Acl[None], np.array([lam]), n)
    assert res.ok[0]
    Q = scipy.linalg.solve_continuous_lyapunov(Acl + lam / 2 * np.eye(nz), -G @ G.T / lam)
    want = np.linalg.eigvalsh(Q[:n, :n])[-1]
    assert want * (1 - 1e-6) <= res.values["t"][0] <= want * (1 + 1e-3)


# --- the design LMIs in closed form -----------------------------------------------------------------
@pytest.mark.parametrize("decay", [0.25, 1.0, 3.0])
def test_observer_gain_lmi_in_closed_form(decay):
    # nw = 1: min ||Z|| s.t. Z Bw - decay P >= delta, P >= 1 has P = 1 and Z = (decay + delta)
    # Bw' / ||Bw||^2: L = Z, and -L Bw = -(decay + delta)
    Bw = qfi_opt.load_model("four_wheel_steering").linearize().Bw  # [1; 1.5]
    L, _ = lmi.observer_gain_lmi(Bw, decay)
    delta = lmi.DELTA * max(1.0, float(np.abs(Bw).max())) * max(1.0, decay)
    want = (decay + delta) * Bw.T / (Bw.T @ Bw).item()
    np.testing.assert_allclose(L, want, rtol=GAIN_RTOL)


@pytest.mark.parametrize("decay", [0.5, 2.0])
def test_state_feedback_lmi_in_closed_form(decay):
    # x' = a x + b u: 2 (a X + b Y) + 2 decay X <= -delta with X >= 1, k >= Y^2 / X, minimise
    # k + X_REG X: X = 1, Y = -(a + decay + delta / 2) / b, K = Y / X
    a, b = 1.0, 4.0  # the paper's example 5.1 (eq. (20))
    K, _ = lmi.state_feedback_lmi(np.array([[a]]), np.array([[b]]), decay)
    delta = lmi.DELTA * max(1.0, a, b) * max(1.0, decay)
    assert K[0, 0] == pytest.approx(-(a + decay + delta / 2) / b, rel=GAIN_RTOL)


def test_constant_observer_gain_is_the_minimum_norm_gain():
    # one L for the 4WS range: min ||Z|| s.t. Z Bw(v_k) >= decay + delta for every grid speed
    # (P = 1): a QP in two variables, solved here by scipy's SLSQP
    model = qfi_opt.load_model("four_wheel_steering")
    _, _, Bw = model.linearize_many(v=np.linspace(5.0, 60.0, 8))
    decay = 1.2
    L = lmi.common_observer_gain(Bw, decay)
    delta = lmi.DELTA * max(1.0, float(np.abs(Bw).max())) * max(1.0, decay)
    cons = [
        {"type": "ineq", "fun": (lambda z, b=b: float(z @ b[:, 0]) - decay - delta)} for b in Bw
    ]
    ref = scipy.optimize.minimize(
        lambda z: float(z @ z), np.ones(2), constraints=cons, method="SLSQP", tol=1e-14
    )
    assert ref.success
    # the optimum value (what the LMI minimises) to Clarabel's tolerance; the minimiser itself
    # only to ~sqrt of it
    assert np.linalg.norm(L[0]) == pytest.approx(np.linalg.norm(ref.x), rel=GAIN_RTOL)
    np.testing.assert_allclose(L[0], ref.x, rtol=1e-4)
    assert all(float(L[0] @ b[:, 0]) >= decay for b in Bw)


def test_observer_gains_of_several_disturbances_in_closed_form():
    # Bw = sigma U[:, :nw] (orthonormal columns): with W = Z U the LMI is
    # sym(W_1) - decay P >= delta I / sigma, whose minimum-norm point is P = I,
    # W = [(decay + delta) / sigma I, 0] (a matrix of norm c with symmetric part >= c I is c I),
    # so L = Z = (decay + delta) Bw' / sigma^2; three instances in one batch, each its own
    rng = np.random.default_rng(4)
    sigmas, decays = [2.0, 0.5, 3.0], np.array([0.7, 2.0, 0.25])
    Us = [np.linalg.qr(rng.standard_normal((3, 3)))[0] for _ in sigmas]
    Bw = np.stack([s * U[:, :2] for s, U in zip(sigmas, Us, strict=True)])
    L, res = lmi.observer_gains(Bw, decays)
    assert res.status == ["Solved"] * 3
    for k, s in enumerate(sigmas):
        delta = lmi.DELTA * max(1.0, float(np.abs(Bw[k]).max())) * max(1.0, decays[k])
        want = (decays[k] + delta) * Bw[k].T / s**2
        # the optimum value (||L|| = ||Z||, what the LMI minimises) to Clarabel's tolerance, the
        # minimiser only to ~sqrt of it
        norm = np.linalg.norm(L[k], 2)
        assert norm == pytest.approx((decays[k] + delta) / s, rel=GAIN_RTOL)
        np.testing.assert_allclose(L[k], want, rtol=0, atol=1e-3 * np.abs(want).max())


def test_observer_gain_bound_is_imposed():
    # ||Z|| <= max_norm: above the optimum the answer is the same, below it the LMI is
    # infeasible and observer_gain_lmi says so (InfeasibleError, the bound named)
    Bw = qfi_opt.load_model("four_wheel_steering").linearize().Bw
    decay = 1.0
    free, stats = lmi.observer_gain_lmi(Bw, decay)
    best = float(np.linalg.norm(free))
    bounded, bstats = lmi.observer_gain_lmi(Bw, decay, max_norm=2 * best)
    np.testing.assert_allclose(bounded, free, rtol=GAIN_RTOL)
    assert stats.status == bstats.status == "Solved"
    assert bstats.what == f"observer-gain LMI (decay 1, ||L|| <= {2 * best:g})"
    assert stats.what == "observer-gain LMI (decay 1)"
    assert stats.iterations > 0 and stats.solve_time > 0
    with pytest.raises(qfi_opt.InfeasibleError, match=rf"decay 1, \|\|L\|\| <= {0.5 * best:g}\)"):
        lmi.observer_gain_lmi(Bw, decay, max_norm=0.5 * best)
    _, res = lmi.observer_gains(np.stack([Bw, Bw]), np.array([decay, decay]), 0.5 * best)
    assert res.status == ["PrimalInfeasible"] * 2


def test_solve_stats_and_status_rules():
    st = lmi.SolveStats("an LMI", "Solved", 7, 0.25)
    assert st.as_dict() == {
        "what": "an LMI",
        "status": "Solved",
        "iterations": 7,
        "solve_time_s": 0.25,
    }
    assert lmi.raise_for_status("Solved", "an LMI") is None
    with pytest.raises(
        qfi_opt.InfeasibleError, match=r"^an LMI: the LMI is infeasible \(Clar.*\)$"
    ):
        lmi.raise_for_status("PrimalInfeasible", "an LMI")
    with pytest.raises(qfi_opt.InfeasibleError, match=r"infeasible \(Clarabel: .*\); try this$"):
        lmi.raise_for_status("PrimalInfeasible", "an LMI", "try this")
    for status in ("AlmostSolved", "MaxIterations", "DualInfeasible", "NumericalError"):
        with pytest.raises(qfi_opt.SolverError, match=rf"^an LMI: .*'{status}'.*rescaling"):
            lmi.raise_for_status(status, "an LMI", "a hint")


# --- the vertex LMIs (robust pieces) ----------------------------------------------------------------
def triangular_common_min_cond(mats: list[tuple[float, float, float]], beta: float) -> float:
    """min cond P over P > 0 with F_k'P + P F_k <= 2 beta P for every F_k = [[-l1, a], [0, -l2]]
    of ``mats``: as in :func:`triangular_min_cond`, each F_k asks r >= r_min_k(q), so
    r = max(max_k r_min_k(q), 1 + 2 q^2), then minimise over q."""

    def cond(q: float) -> float:
        r = 1 + 2 * q * q
        for l1, l2, a in mats:
            h = 2 * beta + l1 + l2
            r = max(r, ((q * h - a) ** 2 / (2 * (beta + l1)) + 2 * q * a) / (2 * (beta + l2)))
        s, d = (1 + r) / 2, math.hypot((r - 1) / 2, q)
        return (s + d) / (s - d)

    g = min(min(l1, l2) + beta for l1, l2, _ in mats)
    return _minimum(cond, 4 * (1 + max(abs(a) for *_, a in mats) / g), 1601)


#: Pairs of triangular vertices: the first two with a common optimum above that of either
#: alone (neither constraint may be dropped), the last with different diagonals.
VERTEX_PAIRS = [
    [(1.0, 2.0, 5.0), (1.0, 2.0, -5.0)],
    [(0.5, 2.0, 4.0), (0.5, 2.0, -4.0)],
    [(1.0, 1.5, 3.0), (1.5, 1.0, -4.0)],
]


@pytest.mark.parametrize("mats", VERTEX_PAIRS)
def test_vertex_decay_lmi_is_the_common_optimum(mats):
    # two instances (two rates) and both vertex orders; every vertex's LMI holds, and cond P is
    # the common optimum, above each vertex's own optimum
    F = np.array([[[-l1, a], [0.0, -l2]] for l1, l2, a in mats])
    s = min(min(l1, l2) for l1, l2, _ in mats)
    betas = np.array([-0.3 * s, -0.7 * s])
    for order in (F, F[::-1]):
        res = lmi.vertex_decay_lmi(np.stack([order, order]), betas)
        assert res.status == ["Solved"] * 2
        for k, beta in enumerate(betas):
            P = 0.5 * (res.values["P"][k] + res.values["P"][k].T)
            # the strictness margin DELTA * scale (scale: the largest entry), to the solver's
            # tolerance, at the vertex that limits P (the tightest one)
            margin = lmi.DELTA * max(1.0, np.abs(F).max())
            tops = [np.linalg.eigvalsh(Fk.T @ P + P @ Fk - 2 * beta * P)[-1] for Fk in F]
            assert max(tops) <= -0.9 * margin and max(tops) >= -1.1 * margin
            w = np.linalg.eigvalsh(P)
            want = triangular_common_min_cond(mats, beta)
            alone = max(triangular_min_cond(*m, beta) for m in mats)
            if mats[0][:2] == mats[1][:2]:
                assert want > alone * (1 + 1e-2)  # the pair is harder than each vertex
            assert w[0] >= 1 - 1e-6 and res.values["t"][k] >= w[-1] * (1 - 1e-6)
            assert want * (1 - 1e-9) <= w[-1] / w[0] <= want * (1 + COND_RTOL), (w, want)


def test_vertex_decay_lmi_solves_each_instance_alone():
    # an infeasible instance (a rate faster than a vertex's abscissa) between two solvable
    # ones: only it fails, and the others keep their optima
    mats = VERTEX_PAIRS[1]
    F = np.array([[[-l1, a], [0.0, -l2]] for l1, l2, a in mats])
    betas = np.array([-0.2, -0.9, -0.3])
    res = lmi.vertex_decay_lmi(np.stack([F, F, F]), betas)
    assert res.status[1] == "PrimalInfeasible" and res.status[0] == res.status[2] == "Solved"
    assert res.values["P"].shape == (3, 2, 2) and res.values["t"].shape == (3,)
    for k in (0, 2):
        w = np.linalg.eigvalsh(res.values["P"][k])
        want = triangular_common_min_cond(mats, betas[k])
        assert want * (1 - 1e-9) <= w[-1] / w[0] <= want * (1 + COND_RTOL)
    assert res.iterations > 0 and res.solve_time > 0


def _two_input_lyapunov(F, G1, G2, lam, s):
    """The smallest Q with F Q + Q F' + lam Q + G1 G1' / mu1 + G2 G2' / mu2 <= 0 (the Schur
    complement of the vertex ellipsoid LMI, mu1 = s lam, mu2 = (1 - s) lam): scipy's
    Bartels-Stewart solution of the equation."""
    nz = F.shape[0]
    C = G1 @ G1.T / (s * lam) + G2 @ G2.T / ((1 - s) * lam)
    return scipy.linalg.solve_continuous_lyapunov(F + lam / 2 * np.eye(nz), -C)


def _vertex_ellipsoid_case():
    n, nw = 2, 2
    F = np.array(
        [
            [-1.0, 2.0, 0.5, 0.0],
            [0.0, -2.0, 0.0, 1.0],
            [0.0, 0.0, -1.5, 0.3],
            [0.0, 0.0, 0.0, -1.2],
        ]
    )
    G1 = np.array([[0.3, 0.0], [0.1, 0.2], [-1.0, 0.4], [0.0, -0.8]])
    G2 = 0.5 * np.vstack([np.zeros((n, nw)), -np.eye(nw)])
    return n, F, G1, G2


@pytest.mark.parametrize("error", [False, True])
def test_vertex_ellipsoid_lmi_is_the_lyapunov_optimum(error):
    # vertices (F, G1) and (F, G1 / 2), in both orders: the first dominates, so the common
    # optimum is its Lyapunov solution; a second vertex (F', G1) with another F only raises it
    n, F, G1, G2 = _vertex_ellipsoid_case()
    rows = slice(n, None) if error else slice(0, n)
    lams, s = np.array([1.0, 0.6]), np.array([0.4, 0.7])
    delta = np.full(2, 1e-8)
    wants = []
    for lam, sk in zip(lams, s, strict=True):
        Q = _two_input_lyapunov(F, G1, G2, lam, sk)
        wants.append(np.linalg.eigvalsh(Q[rows, rows])[-1])
    for Fv, Gv in (
        (np.stack([F, F, F]), np.stack([G1, 0.5 * G1, -0.7 * G1])),
        (np.stack([F, F]), np.stack([0.5 * G1, G1])),
    ):
        res = lmi.vertex_ellipsoid_lmi(
            np.stack([Fv, Fv]), np.stack([Gv, Gv]), G2, lams, s, delta, n, error=error
        )
        assert res.status == ["Solved"] * 2 and res.iterations > 0 and res.solve_time > 0
        for k, want in enumerate(wants):
            t = res.values["t"][k]
            assert want * (1 - 1e-6) <= t <= want * (1 + ELLIPSOID_RTOL), (t, want, k)
            Q = 0.5 * (res.values["Q"][k] + res.values["Q"][k].T)
            assert np.linalg.eigvalsh(Q[rows, rows])[-1] <= t * (1 + 1e-6)
    # a second F: the common Q satisfies both vertices' LMIs and lies above both optima
    F2 = F.copy()
    F2[0, 1], F2[1, 0] = -1.0, 0.8
    res = lmi.vertex_ellipsoid_lmi(
        np.stack([F, F2])[None],
        np.stack([G1, G1])[None],
        G2,
        lams[:1],
        s[:1],
        delta[:1],
        n,
        error=error,
    )
    assert res.ok[0]
    Q = 0.5 * (res.values["Q"][0] + res.values["Q"][0].T)
    lam, sk = lams[0], s[0]
    for Fk in (F, F2):
        S = Fk @ Q + Q @ Fk.T + lam * Q + G1 @ G1.T / (sk * lam) + G2 @ G2.T / ((1 - sk) * lam)
        assert np.linalg.eigvalsh(S)[-1] <= 1e-6
        ref = _two_input_lyapunov(Fk, G1, G2, lam, sk)
        assert res.values["t"][0] >= np.linalg.eigvalsh(ref[rows, rows])[-1] * (1 - 1e-6)


def test_observer_gain_bound_is_imposed_with_several_disturbances():
    # Bw = [I; 0] with nw = 2 (the PSD form of ||Z|| <= t, not the cone of nw = 1):
    # sym(Z Bw) >= decay P + delta I >= (decay + delta) I gives ||Z|| >= decay + delta, reached
    # by P = I, Z = L = (decay + delta) [I, 0]; so ||L|| <= 1.1 decay is met and 0.9 decay is not
    Bw = np.vstack([np.eye(2), np.zeros((1, 2))])
    decay = 0.5
    L, stats = lmi.observer_gain_lmi(Bw, decay, max_norm=1.1 * decay)
    assert stats.status == "Solved"
    np.testing.assert_allclose(L, decay * np.eye(2, 3), atol=1e-5)
    with pytest.raises(qfi_opt.InfeasibleError, match=r"decay 0\.5, \|\|L\|\| <= 0\.45\)"):
        lmi.observer_gain_lmi(Bw, decay, max_norm=0.9 * decay)
