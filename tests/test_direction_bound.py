"""The direction-wise L1 bound (qfi_opt.direction_bound): sound against closed forms and
quadrature, within its tolerance, and every ingredient needed (the pyramid's m . v_j, the
radii, the tail)."""

from __future__ import annotations

import dataclasses
import importlib
import math

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import scipy.optimize
from _direction import steps as _steps

from qfi_opt import direction_bound as db
from qfi_opt.verify import Enclosure

cm = importlib.import_module("qfi_opt.certify")

#: Relative slack for the float reference values (quadrature to ~1e-10, scans refined).
REF_RTOL = 1e-7


# --- a diagonal system: f(c) = sum_i |c_i| / a_i for same-sign c, sup = ||1 / a|| -----------
RATES = np.array([1.0, 2.0, 3.0])


def _diag_f(c: np.ndarray, rates: np.ndarray = RATES) -> np.ndarray:
    """int_0^inf |sum_i c_i e^{-a_i s}| ds for rows c with entries of one sign (closed form)."""
    return np.abs(c) @ (1.0 / rates)


@pytest.fixture(scope="module")
def diag_steps() -> db.Steps:
    return _steps(np.diag(-RATES), np.ones((3, 1)), np.eye(3))


def test_diagonal_sup_is_bounded_within_tolerance(diag_steps):
    exact = float(np.linalg.norm(1.0 / RATES))  # at c = (1/a) / ||1/a|| (same signs)
    r = db.direction_sup(diag_steps)
    assert r.converged
    assert r.upper >= exact
    assert r.upper <= (1.0 + db.TOL) * exact * 1.01
    assert r.lower <= exact * (1.0 + 1e-3)  # the float estimate is close to, not far above
    op = scipy.integrate.quad(lambda s: np.linalg.norm(np.exp(-RATES * s)), 0, np.inf)[0]
    assert r.upper < op  # strictly better than the operator-norm L1 bound here


def test_upper_is_above_the_closed_form_at_every_point(diag_steps):
    rng = np.random.default_rng(3)
    Y = np.abs(rng.normal(size=(200, 3))) * rng.choice([-1.0, 1.0], size=(200, 1))
    U = db.upper(diag_steps, Y)
    f = _diag_f(Y)
    assert (U >= f).all()
    assert (U <= f * 1.01).all()  # and tight: the steps' errors are small


def test_radii_are_needed(diag_steps):
    """The enclosure A +- rad must bound f of every A inside: A' = diag(-a + rad) is slower. Its
    spread is carried by the step radii and the error radii eps_k of Phi_k (``err``); a variant
    without them falls below f of A', the real U does not."""
    rad = 0.01
    st = _steps(np.diag(-RATES), np.ones((3, 1)), np.eye(3), rad=rad)
    Y = np.abs(np.random.default_rng(4).normal(size=(50, 3)))
    f_slow = _diag_f(Y, RATES - rad)
    assert (db.upper(st, Y) >= f_slow).all()
    zero = {k: Enclosure(getattr(st, k).mid, 0.0 * getattr(st, k).rad) for k in "SEH"}
    no_rad = dataclasses.replace(st, **zero, err=0.0 * st.err)
    assert (db.upper(no_rad, Y) < f_slow).any()


def test_tail_is_needed():
    """Steps stopped early: the tail carries most of the integral; without it U falls below f."""
    st = _steps(np.diag(-RATES), np.ones((3, 1)), np.eye(3), max_steps=db.CHUNK)
    Y = np.abs(np.random.default_rng(5).normal(size=(50, 3)))
    f = _diag_f(Y)
    U = db.upper(st, Y)
    assert (U >= f).all()
    ny = np.linalg.norm(Y, axis=1)
    assert (U - db.tail_upper(st.tail, Y, ny) < f).all()


def test_ellipsoid_tail_is_sound_and_used():
    """x' = -x + b e, e' = -2 e - d (a cascade like (15), z = [x; e], G = [0; -1]): the impulse
    response of x is -b (e^-s - e^-2s), so f(c) = b |c| / 2. Stopped after CHUNK steps, the tail
    by the proven invariant ellipsoid is below the operator-norm one (whose M / |beta| grows
    with the coupling b), and U stays above f."""
    b = 10.0
    Acl = np.array([[-1.0, b], [0.0, -2.0]])
    G, C = np.array([[0.0], [-1.0]]), np.array([[1.0, 0.0]])
    ell = cm.ellipsoid_bounds(Enclosure(Acl[None], np.zeros((1, 2, 2))), 1)
    assert np.isfinite(ell.gain[0]) and ell.gain[0] >= b / 2  # it bounds the worst case too
    plain = _steps(Acl, G, C, max_steps=db.CHUNK)
    with_q = _steps(Acl, G, C, max_steps=db.CHUNK, Q=ell.Q[0])
    one = np.ones((1, 1))
    t = db.CHUNK * with_q.h
    true_tail = b * (math.exp(-t) - math.exp(-2.0 * t) / 2.0)  # int_t^inf b (e^-s - e^-2s) ds
    assert true_tail <= with_q.tail.largest < 0.8 * plain.tail.largest
    for st in (plain, with_q):
        assert db.upper(st, one)[0] >= b / 2
    assert db.upper(with_q, one)[0] < db.upper(plain, one)[0]
    assert db.upper(with_q, one)[0] - with_q.tail.largest < b / 2  # the tail is needed


# --- a rotating response: h(s) = e^{-sigma s} (cos w s, -sin w s), f by quadrature -------------
SIGMA, OMEGA = 0.5, 1.5


def _rot_f(phi: float) -> float:
    """int_0^inf e^{-sigma s} |cos(w s + phi)| ds = f(c) for c = (cos phi, sin phi): one period of
    the |cos| by quadrature (split at its zero), the rest a geometric series."""
    period = math.pi / OMEGA
    zero = ((math.pi / 2 - phi) % math.pi) / OMEGA

    def g(s: float) -> float:
        return math.exp(-SIGMA * s) * abs(math.cos(OMEGA * s + phi))

    one = sum(
        scipy.integrate.quad(g, a, b, epsabs=0, epsrel=1e-13)[0]
        for a, b in ((0.0, zero), (zero, period))
    )
    return one / (1.0 - math.exp(-SIGMA * period))


def _rot_sup() -> tuple[float, float]:
    """sup_phi f and its phi: a dense scan refined by a bounded scalar search."""
    phis = np.linspace(0.0, math.pi, 721)
    vals = np.array([_rot_f(p) for p in phis])
    k = int(np.argmax(vals))
    res = scipy.optimize.minimize_scalar(
        lambda p: -_rot_f(p), bounds=(phis[k] - 0.01, phis[k] + 0.01), method="bounded",
        options={"xatol": 1e-10},
    )  # fmt: skip
    return -float(res.fun), float(res.x)


@pytest.fixture(scope="module")
def rotation() -> tuple[db.Steps, float, float]:
    A = np.array([[-SIGMA, OMEGA], [-OMEGA, -SIGMA]])
    st = _steps(A, np.array([[1.0], [0.0]]), np.eye(2))
    return st, *_rot_sup()


def test_rotation_sup_is_bounded_within_tolerance(rotation):
    st, sup, _ = rotation
    r = db.direction_sup(st)
    assert r.converged
    assert sup * (1.0 - REF_RTOL) <= r.upper <= (1.0 + db.TOL) * sup * 1.01
    assert r.upper < 0.9 * st.l1  # the operator-norm bound 1/sigma is far above
    assert st.l1 >= 1.0 / SIGMA


def test_pyramid_needs_m_dot_v(rotation):
    """A box around the maximiser: the sup over its cone exceeds f at every vertex direction,
    so dividing U(v_j) by ||v_j|| (the vertices' own directions) is below the true value; the
    bound with m . v_j / ||m|| is not."""
    st, sup, phi = rotation
    c = np.array([math.cos(phi), math.sin(phi)])
    assert db.upper(st, c[None])[0] >= sup
    face = int(np.argmax(np.abs(c)))
    c = c / c[face]  # on the face y_face = 1
    other = c[1 - face]
    half = 0.4
    lo, hi = (round((other - half) * 2**db.DEPTH),), (round((other + half) * 2**db.DEPTH),)
    box = db._Box(face, lo, hi)
    corners = db._corners(box)
    V = np.vstack([db._point(face, np.array([k[1]], float)) for k in corners])
    cache = dict(zip(corners, db.upper(st, V), strict=True))
    optimistic = max(cache[k] / np.linalg.norm(v) for k, v in zip(corners, V, strict=True))
    assert optimistic < sup * (1.0 - REF_RTOL)  # the variant is unsound
    assert db._bound(box, cache) >= sup  # the pyramid bound is not


# --- random closed loops: the bound is above f in many random directions ----------------------
def _f_quad(F, G, C, c: np.ndarray, points: int = 6001) -> np.ndarray:
    """int ||G' exp(F' s) C' c|| ds (rows c), trapezoid on a fine grid up to 40 / decay rate."""
    s = np.linspace(0.0, 40.0 / -np.linalg.eigvals(F).real.max(), points)
    step = scipy.linalg.expm(F.T * (s[1] - s[0]))
    Y = c @ C
    vals = np.empty((points, c.shape[0]))
    for k in range(points):
        vals[k] = np.linalg.norm(Y @ G, axis=1)
        Y = Y @ step.T
    return scipy.integrate.trapezoid(vals, s, axis=0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_plants_bound_is_above_every_sampled_direction(seed):
    rng = np.random.default_rng(seed)
    n, q = 3, 1 + seed % 2
    F = rng.normal(size=(n, n)) + np.triu(rng.normal(size=(n, n)) * 2.0, 1)
    F -= (np.linalg.eigvals(F).real.max() + rng.uniform(0.5, 1.5)) * np.eye(n)
    G = rng.normal(size=(n, q))
    C = np.eye(n)[:2]
    st = _steps(F, G, C)
    r = db.direction_sup(st)
    c = rng.normal(size=(400, 2))
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    lower = float(_f_quad(F, G, C, c).max())
    assert r.upper >= lower * (1.0 - 1e-4)  # the trapezoid rule is accurate to ~1e-5 here
    assert r.converged and r.upper <= (1.0 + db.TOL) * st.l1  # at most tol above sup f <= l1
    assert (db.upper(st, c) >= _f_quad(F, G, C, c) * (1.0 - 1e-4)).all()


def test_certify_tight_uses_the_direction_wise_bound_soundly():
    """A matched plant with two channels and a user-given L making -L Bw a Jordan block: the
    direction-wise bounds are in the certificate, above the worst case reached, and the state
    bound is the smallest."""
    import qfi_opt

    rng = np.random.default_rng(7)
    A = rng.normal(size=(3, 3))
    B = rng.normal(size=(3, 2))
    Bw = B @ rng.normal(size=(2, 2))
    J = np.array([[-1.0, 3.0], [0.0, -1.0]])
    p = qfi_opt.LinearPlant(A, B, Bw)
    d = qfi_opt.design(p, Q=np.eye(3), R=np.eye(2), L=-J @ np.linalg.pinv(Bw))
    c = qfi_opt.certify(d, alpha=1.0, tight=True)
    sb = c.state_bounds
    assert c.state_bound == min(sb.values())
    assert sb["l1_direction"] <= sb["l1"] * (1.0 + db.TOL)
    rate = -max(np.linalg.eigvals(A + B @ d.K).real.max(), np.linalg.eigvals(J).real.max())
    for target, bound in (("state", sb["l1_direction"]), ("error", c.error_bound_l1)):
        wc = qfi_opt.worst_case_disturbance(d, alpha=1.0, t_final=40.0 / rate, target=target)
        reached = wc.reachable
        assert reached * (1.0 - 1e-3) <= bound <= reached * (1.0 + 2 * db.TOL), target
