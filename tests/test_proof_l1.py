"""The L1 bound in the Lyapunov norm (qfi_opt.l1_bound): sound, finite where interval powers wrap.

The reference is the L1 norm int_0^inf ||C exp(A s) G|| ds itself, computed independently by a
fine trapezoid quadrature of scipy's expm (shrunk by QUAD_RTOL before the comparison, so that
quadrature error cannot make an unsound bound pass), and for Jordan blocks its closed form
int_0^inf s^{k-1} / (k-1)! e^{-l s} ds = 1 / l^k.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from fractions import Fraction

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from qfi_opt.l1_bound import spectral_norm_upper
from qfi_opt.verify import Enclosure, exact

cm = importlib.import_module("qfi_opt.certify")
l1 = importlib.import_module("qfi_opt.l1_bound")

QUAD_RTOL = 1e-3
#: The upper Riemann sum is above the integral by about the step's relative size.
L1_RTOL = 3e-2


def l1_quadrature(A: np.ndarray, G: np.ndarray, C: np.ndarray, points: int = 20001) -> float:
    """int_0^T ||C exp(A s) G||_2 ds by the trapezoid rule, T = 60 / |spectral abscissa|."""
    s_max = -np.linalg.eigvals(A).real.max()
    s = np.linspace(0.0, 60.0 / s_max, points)
    step = scipy.linalg.expm(A * (s[1] - s[0]))
    X = G.copy()
    vals = np.empty(points)
    for k in range(points):
        vals[k] = np.linalg.norm(C @ X, 2)
        X = step @ X
    return float(scipy.integrate.trapezoid(vals, s))


def jordan(lam: float, k: int, off: float = 1.0) -> np.ndarray:
    return -lam * np.eye(k) + off * np.diag(np.ones(k - 1), 1)


def random_matrices(count: int, seed: int = 3) -> list[np.ndarray]:
    """Hurwitz matrices of n = 2..6: random, strongly non-normal (large upper part), Jordan."""
    rng = np.random.default_rng(seed)
    out: list[np.ndarray] = []
    while len(out) < count:
        n = int(rng.integers(2, 7))
        kind = len(out) % 3
        if kind == 2:
            A = jordan(float(rng.uniform(0.3, 3.0)), n, float(rng.uniform(1.0, 6.0)))
        else:
            A = rng.normal(size=(n, n)) + (np.triu(rng.normal(size=(n, n)) * 5, 1) if kind else 0)
            A = A - (np.linalg.eigvals(A).real.max() + rng.uniform(0.2, 2.0)) * np.eye(n)
        out.append(A)
    return out


@pytest.mark.parametrize("k", range(9))
def test_l1_bound_dominates_the_quadrature_and_is_finite(k):
    A = random_matrices(9)[k]
    n = A.shape[0]
    C, G = np.eye(n)[:2], np.eye(n)[:, -2:]  # a 2 x 2 block: the spectral norm matters
    enc = exact(A[None])
    d = cm.decay_bounds(enc, search="full")
    gain = float(cm.l1_gains(enc, G, C, d)[0])
    ref = l1_quadrature(A, G, C)
    assert math.isfinite(gain)
    assert gain >= ref * (1 - QUAD_RTOL)
    assert gain <= ref * (1 + L1_RTOL)
    old = float(cm.l1_gains(enc, G, C, d, method="entrywise")[0])
    assert gain <= old * (1 + 1e-9)  # never looser than the interval powers


@pytest.mark.parametrize(("lam", "size", "off"), [(0.5, 5, 4.0), (2.0, 4, 10.0), (1.0, 4, 3.0)])
def test_jordan_block_in_rotated_coordinates_does_not_wrap(lam, size, off):
    # A = Q J Q' (Q orthogonal): C exp(A s) G with C = (Q e_1)', G = Q e_k is
    # [exp(J s)]_{1k} = off^{k-1} s^{k-1} / (k-1)! e^{-l s}, whose integral is off^{k-1} / l^k
    # (up to the rounding of Q); the interval powers of exp(A h) wrap to 1e14 .. inf here
    Q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(size, size)))
    A = Q @ jordan(lam, size, off) @ Q.T
    enc = exact(A[None])
    d = cm.decay_bounds(enc, search="full")
    C, G = Q[:, :1].T, Q[:, -1:]
    gain = float(cm.l1_gains(enc, G, C, d)[0])
    closed = off ** (size - 1) / lam**size
    assert math.isfinite(gain)
    assert gain >= l1_quadrature(A, G, C) * (1 - QUAD_RTOL)
    assert gain >= closed * (1 - 1e-6)
    assert gain <= closed * (1 + L1_RTOL)
    old = float(cm.l1_gains(enc, G, C, d, method="entrywise")[0])
    assert old > 1e6 * gain


def test_jordan_block_against_its_closed_form():
    for lam, size, off in [(1.0, 6, 8.0), (0.5, 5, 4.0)]:
        A = jordan(lam, size, off)
        enc = exact(A[None])
        d = cm.decay_bounds(enc, search="full")
        C, G = np.eye(size)[:1], np.eye(size)[:, -1:]
        gain = float(cm.l1_gains(enc, G, C, d)[0])
        exact_value = Fraction(off) ** (size - 1) / Fraction(lam) ** size
        assert Fraction(gain) >= exact_value
        assert gain <= float(exact_value) * (1 + L1_RTOL)


def test_optimistic_decay_certificate_is_rejected():
    A = jordan(1.0, 4, 6.0)
    enc = exact(A[None])
    honest = cm.decay_bounds(enc, search="full")
    liar = dataclasses.replace(honest, M=np.array([1.0]), beta=np.array([-50.0]), P=np.eye(4)[None])
    G, C = np.eye(4), np.eye(4)
    assert cm.l1_gains(enc, G, C, liar)[0] == math.inf
    boast = dataclasses.replace(honest, M=np.array([1.0]), beta=np.array([-50.0]))
    assert cm.l1_gains(enc, G, C, boast)[0] == cm.l1_gains(enc, G, C, honest)[0]


def test_enclosure_radius_is_covered():
    # a perturbed A inside the enclosure: the bound holds for it too
    A = jordan(1.0, 3, 3.0)
    rad = np.full_like(A, 1e-3)
    enc = Enclosure(A[None], rad[None])
    d = cm.decay_bounds(enc, search="full")
    gain = float(cm.l1_gains(enc, np.eye(3), np.eye(3), d)[0])
    rng = np.random.default_rng(0)
    for _ in range(3):
        Ap = A + rng.uniform(-1e-3, 1e-3, size=A.shape)
        assert gain >= l1_quadrature(Ap, np.eye(3), np.eye(3), points=8001) * (1 - QUAD_RTOL)


def test_spectral_norm_upper_is_an_upper_bound_and_tight():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(50, 3, 4))
    rad = np.full_like(X, 1e-9)
    up = spectral_norm_upper(Enclosure(X, rad))
    true = np.linalg.norm(X, 2, axis=(1, 2))
    assert (up >= true).all()
    assert (up <= true * (1 + 1e-6)).all()
    assert (up <= np.linalg.norm(X, "fro", axis=(1, 2)) * (1 + 1e-12)).all()
    # a stack of one: the spectral bound, not the Frobenius one
    one = spectral_norm_upper(Enclosure(X[:1], rad[:1]))
    assert true[0] <= one[0] <= true[0] * (1 + 1e-6)


@pytest.mark.parametrize("shape", [(3, 4), (4, 3)])
def test_spectral_norm_upper_covers_every_member_of_the_enclosure(shape):
    # the member mid + rad * sign(u v') (u, v the top singular vectors of mid) has norm about
    # ||mid|| + rad sum |u_i| |v_j|: the radius term is needed, and the bound covers it
    rng = np.random.default_rng(7)
    X = rng.normal(size=(20, *shape))
    rad = np.full_like(X, 1e-6)
    up = spectral_norm_upper(Enclosure(X, rad))
    for k in range(X.shape[0]):
        U_, _, Vt = np.linalg.svd(X[k])
        Y = X[k] + rad[k] * np.sign(np.outer(U_[:, 0], Vt[0]))
        top = np.linalg.norm(Y, 2)
        assert top > np.linalg.norm(X[k], 2) + 1e-6  # the corner is outside ||mid||
        assert up[k] >= top * (1 + 1e-14)
        assert up[k] <= top + 2 * np.linalg.norm(rad[k])  # the Frobenius radius, no more
    # a row: the Frobenius bound, which its worst member || |mid| + rad || attains; a
    # non-finite radius: no bound
    row = Enclosure(X[:, :1, :], rad[:, :1, :])
    fro = np.linalg.norm(np.abs(X[:, 0, :]) + rad[:, 0, :], axis=1)
    assert (spectral_norm_upper(row) >= fro).all()
    assert (spectral_norm_upper(row) <= fro * (1 + 1e-12)).all()
    bad = Enclosure(X[:2], np.where(np.arange(shape[1]) == 0, np.inf, rad[:2]))
    assert np.isposinf(spectral_norm_upper(bad)).all()


@pytest.mark.parametrize("eps", [0.0, 1e-3])
def test_tail_bound_is_tight_for_a_normal_matrix(eps):
    # A = -I, P = I, M = 1, beta = -1: exp(A t) = Phi + e with Phi = (e^-t - eps) I and e = eps I
    # (||e||_P = eps); the tail int_t^inf ||exp(A s)|| ds is e^-t exactly, and both of _tail's
    # bounds are ||Phi|| + eps = e^-t: each term is needed, and the bound is no looser
    n, t = 3, 2.0
    tail = math.exp(-t)
    st = l1._State(((tail - eps) * np.eye(n))[None], np.array([eps]), np.zeros(1))
    for C, G, g in (
        (np.eye(n), np.eye(n), 1.0),
        (np.eye(n)[:1], np.eye(n)[:, :2], 1.0),
        (np.eye(n)[:1], np.eye(n)[:, :1], 1.0),  # one column: the plain bound is tight too
        (np.eye(n)[:1], 2.0 * np.eye(n)[:, :1], 2.0),  # ||G|| = 2: the tail is 2 e^-t
    ):
        got = l1._tail(st, C, G, np.ones(1), -np.ones(1), np.eye(n)[None])
        assert Fraction(float(got[0])) >= Fraction(tail) * Fraction(g)
        assert got[0] <= g * tail * (1 + 1e-12)
    # P = 4 I (||.||_P = ||.||_2): the tight bound is (2 ||Phi G|| + 2 eps) / 2 = e^-t, below
    # the plain one for two columns of G (Frobenius norm), so each factor of it is needed
    got = l1._tail(
        st, np.eye(n)[:1], np.eye(n)[:, :2], np.ones(1), -np.ones(1), 4 * np.eye(n)[None]
    )
    assert Fraction(float(got[0])) >= Fraction(tail)
    assert got[0] <= tail * (1 + 1e-12)
    # beta = -2 halves the tail (the factor 1 / |beta|); M = 2 with P = diag(1, 1, 4) (cond 4):
    # a sound bound, and a P with lambda_min <= 0 gives the plain bound, whose ||Phi G|| is
    # the Frobenius norm (sqrt(n) ||Phi||)
    got = l1._tail(st, np.eye(n), np.eye(n), np.ones(1), np.array([-2.0]), np.eye(n)[None])
    assert tail / 2 <= got[0] <= tail / 2 * (1 + 1e-12)
    P = np.diag([1.0, 1.0, 4.0])[None]
    got = l1._tail(st, np.eye(n), np.eye(n), np.array([2.0]), -np.ones(1), P)
    assert got[0] >= tail
    plain = 2.0 * (math.sqrt(n) * (tail - eps) + 2.0 * eps)
    bad = l1._tail(st, np.eye(n), np.eye(n), np.array([2.0]), -np.ones(1), -P)
    assert plain <= bad[0] <= plain * (1 + 1e-12)


@pytest.mark.parametrize(
    ("A", "G", "C", "exact_value", "rtol"),
    [
        # int_0^inf |c g| e^{-l s} ds = |c g| / l: the integrand is convex, the trapezoid of its
        # linear part is below it by about a^2 h^3 / 6 per step, so the second-order remainder
        # bound (a h)^2 e^{a h} h / 6 is tight to a few parts in 1e8 here
        (np.array([[-1.0]]), np.array([[1.0]]), np.array([[1.0]]), Fraction(1), 1e-6),
        (np.array([[-0.5]]), np.array([[0.5]]), np.array([[-2.0]]), Fraction(2), 1e-6),
        (np.array([[-3.0]]), np.array([[1.0]]), np.array([[1.0]]), Fraction(1, 3), 1e-6),
        # a slow mode: steps longer than 1 (h**3 > h**-3)
        (np.array([[-0.001]]), np.array([[1.0]]), np.array([[1.0]]), Fraction(1000), 1e-6),
        # e^{-s} + e^{-2 s}: int = 3 / 2 (C, G of ones on diag(-1, -2)); a = ||A|| = 2 makes
        # the remainder bound of the slow mode 4 times its own
        (np.diag([-1.0, -2.0]), np.ones((2, 1)), np.ones((1, 2)), Fraction(3, 2), 1e-4),
    ],
)
def test_l1_bound_of_decaying_exponentials_is_above_the_closed_form_exactly(
    A, G, C, exact_value, rtol
):
    enc = exact(A[None])
    d = cm.decay_bounds(enc, search="full")
    gain = float(cm.l1_gains(enc, G, C, d)[0])
    assert Fraction(gain) >= exact_value
    assert gain <= float(exact_value) * (1 + rtol)


def test_step_terms_cover_their_specification():
    # _step_terms against its formulas, with norms away from 1 (so that no factor can be
    # dropped or divided by): err_k >= h ||C|| M eps_k ||hull|| ||G|| (the error e_k of Phi_k,
    # which end-to-end tests cannot see: eps_k is a rounding-level radius) and
    # rem_k >= ||C Phi_k|| ||G|| a^2 h^3 e^{a h} / 6 with a = ||A||_2
    A = np.array([[-1.0, 2.0], [0.0, -3.0]])
    C, G = 4.0 * np.eye(2), np.array([[2.0, 0.0], [1.0, 2.0]])
    phi = np.stack([np.eye(2), np.array([[0.5, 0.25], [0.0, 0.75]])])[None]  # (1, 2 steps, 2, 2)
    cphi = Enclosure(C @ phi, np.full(phi.shape, 1e-9))
    hull = Enclosure((1.5 * np.eye(2))[None], np.full((1, 2, 2), 0.01))
    M, h, eps = np.array([2.5]), np.array([0.25]), np.array([[1e-3, 3e-3]])
    terms = l1._step_terms({"cphi": cphi}, eps, hull, exact(A[None]), C, G, M, h)
    below = 1 - 1e-12
    nC, nG, a = (np.linalg.norm(X, 2) for X in (C, G, A))
    want_err = h[0] * nC * M[0] * eps[0] * 1.5 * nG
    assert (terms["err"][0] >= want_err * below).all()
    assert (terms["err"][0] <= want_err * 2).all()  # Frobenius bounds, no more
    fro = np.linalg.norm(A, "fro")  # the a used (any a >= ||A||_2 is sound)
    for k in range(2):
        base = np.linalg.norm(C @ phi[0, k], 2) * nG * h[0] ** 3 / 6
        low, high = base * a**2 * math.exp(a * h[0]), base * fro**2 * math.exp(fro * h[0])
        assert low * below <= terms["rem"][0, k] <= high * (1 + 1e-6)


@pytest.mark.parametrize("T", [-1.0, -1e-3, 0.0, 1e-3])
def test_l1_bound_is_sound_for_any_horizon(T):
    # int_0^inf e^{-s} ds = 1, whatever horizon T the caller passes: a step h = T / steps <= 0
    # must not run (negative steps make the Riemann sum negative and exp(A h) grow, so the
    # contraction e^{beta h} < 1 fails); T = 0 and a short T leave the tail from t = 0 (or the
    # first chunk), which is a bound. With T = 1e-3 the steps are so short (h ~ 7e-7) that
    # the bound is within ~1.5e-12 of 1: the final (1 + 1e-12) on sum + tail is then needed
    one = np.ones((1, 1))
    got = l1.l1_lyapunov(
        exact(np.array([[[-1.0]]])),
        one,
        one,
        np.ones(1),
        -np.ones(1),
        np.ones((1, 1, 1)),
        np.array([T]),
        steps=1500,
        max_steps=20000,
    )
    assert got[0] == math.inf or Fraction(float(got[0])) >= 1
    if T > 0:
        assert got[0] <= 1 + 1e-11


@pytest.mark.parametrize("r", [1e-4, 0.0])
def test_recursion_covers_its_specification(r):
    # _recursion against the module's recursion eps_{k+1} >= e^{beta h} eps_k + M (||Phi_k||_2
    # ||Delta||_2 + ||rho_k||_2), with every term significant (eps_0 = 1e-3, ||Delta||_2 = 2 r
    # for a radius of r on every entry) or, with r = 0 and eps_0 = 0, the product's rounding
    # rho_k alone (eps_k is a rounding-level radius in every real case, so no end-to-end test
    # sees it); and the enclosures of C Phi_k, C Phi_k G, C Phi_k (I + h A) G and
    # C Phi_k hull G contain those products
    A = np.array([[-1.0, 2.0], [0.0, -3.0]])
    C, G = np.array([[4.0, 1.0]]), np.array([[2.0, 0.0], [1.0, 2.0]])
    h, beta, M = 0.25, -1.0, 2.5
    E_mid = scipy.linalg.expm(A * h) * (1 + 1e-3)  # any midpoint: the recursion takes it as is
    E = Enclosure(E_mid[None], np.full((1, 2, 2), r))
    hull = Enclosure((1.5 * np.eye(2))[None], np.full((1, 2, 2), 0.01))
    eps0 = 1e-3 if r else 0.0
    st = l1._State(np.eye(2)[None].copy(), np.array([eps0]), np.array([7.0]))
    args = (np.array([M]), np.array([beta]), np.array([h]))
    parts, eps_k, out = l1._recursion(E, hull, exact(A[None]), C, G, *args, 3, st)
    eps = [*eps_k[0], out.eps[0]]
    assert eps[0] == eps0 and out.total[0] == 7.0
    phi = np.eye(2)
    for k in range(3):
        prod = exact(phi) @ exact(E_mid)
        rho = np.linalg.norm(prod.rad, 2)
        lower = math.exp(beta * h) * eps[k] + M * (np.linalg.norm(phi, 2) * 2 * r + rho)
        upper = math.exp(beta * h) * eps[k] + M * (np.linalg.norm(phi) * 2 * r + 2 * rho)
        assert lower * (1 - 1e-12) <= eps[k + 1] <= upper * (1 + 1e-9) + 1e-300
        assert eps[k + 1] > 0
        for name, want in [
            ("cphi", C @ phi),
            ("start", C @ phi @ G),
            ("end", C @ phi @ (np.eye(2) + h * A) @ G),
            ("hull", C @ phi @ (1.5 * np.eye(2)) @ G),
        ]:
            got = Enclosure(parts[name].mid[0, k], parts[name].rad[0, k])
            assert (np.abs(got.mid - want) <= got.rad + 1e-12 * np.abs(want).max()).all(), name
        hull_rad = np.abs(C @ phi) @ np.full((2, 2), 0.01) @ np.abs(G)  # |C Phi_k| rad |G|
        assert (parts["hull"].rad[0, k] >= hull_rad * (1 - 1e-12)).all()
        phi = prod.mid
    np.testing.assert_array_equal(out.phi[0], phi)
