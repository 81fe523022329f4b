"""The direction-wise L1 bound (qfi_opt.direction_bound), each proof step attacked directly.

The quantity bounded is sup_{||c|| = 1} f(c), f(c) = int_0^inf ||H(s)' c|| ds, H(s) = C exp(A s) G.
References in closed form: for A = diag(-1, -2), G = (1, 1)', C = I, with x = e^{-s},
f(c) = int_0^1 |c_1 + c_2 x| dx (a rational function of c, exact in Fractions), and for any
diagonal A = -diag(a) with G of ones, sup f = ||1 / a|| (at c proportional to 1 / a: the
triangle inequality gives f(c) <= sum |c_i| / a_i <= ||c|| ||1 / a||, with equality there);
for the Jordan block A = [[-1, 1], [0, -1]], G = e_2, C = I, H(s)' c = e^{-s} (c_1 s + c_2), so
f(c) = c_1 + c_2 on the positive quadrant and sup f = sqrt(2). The step-level tests hold each
function to its docstring's formula on hand-made inputs, in 300-bit mpmath (exact for the sums
and products of floats used here; the square roots to 2^-300), so that a term dropped, a factor
divided instead of multiplied or an upward rounding inverted fails.
"""

from __future__ import annotations

import dataclasses
import importlib
import itertools
import math
from fractions import Fraction

import mpmath
import numpy as np
import pytest
from _direction import steps as _steps

from qfi_opt import direction_bound as db
from qfi_opt.l1_bound import _State
from qfi_opt.verify import TINY, Enclosure, exact

cm = importlib.import_module("qfi_opt.certify")

#: The bounds' room above the exact value, relative, where only roundings separate them.
ROUND_RTOL = 1e-12

mpf = mpmath.mpf


def _f_diag(c1: float, c2: float) -> Fraction:
    """f(c) = int_0^1 |c_1 + c_2 x| dx for A = diag(-1, -2), G = (1, 1)', C = I, exactly."""
    a, b = Fraction(c1), Fraction(c2)
    if b == 0 or not 0 < -a / b < 1:
        return abs(a + b / 2)
    return (a * a + (a + b) ** 2) / (2 * abs(b))


@pytest.fixture(scope="module")
def diag2() -> db.Steps:
    return _steps(np.diag([-1.0, -2.0]), np.ones((2, 1)), np.eye(2))


@pytest.fixture(scope="module")
def jordan2() -> db.Steps:
    return _steps(np.array([[-1.0, 1.0], [0.0, -1.0]]), np.array([[0.0], [1.0]]), np.eye(2))


def _worst_norm(mid: np.ndarray, rad: np.ndarray, y: np.ndarray) -> mpmath.mpf:
    """max ||X' y|| over the members X of [mid +- rad] (p, q): || |y' mid| + |y|' rad ||, the
    columns being independent; in 300-bit arithmetic (exact up to the square root)."""
    total = mpf(0)
    for j in range(mid.shape[1]):
        dot = mpmath.fsum(mpf(float(y[i])) * mpf(float(mid[i, j])) for i in range(len(y)))
        spread = mpmath.fsum(abs(mpf(float(y[i]))) * mpf(float(rad[i, j])) for i in range(len(y)))
        total += (abs(dot) + spread) ** 2
    return mpmath.sqrt(total)


def _norm(y: np.ndarray) -> mpmath.mpf:
    return mpmath.sqrt(mpmath.fsum(mpf(float(v)) ** 2 for v in y))


# --- step 1: U(y) >= f(y), closed forms ------------------------------------------------------


@pytest.mark.parametrize(("a", "c", "g"), [(1.0, 1.0, 1.0), (3.0, 0.7, 1.0), (0.5, -2.0, 0.5)])
def test_one_state_upper_is_above_the_closed_form_exactly(a, c, g):
    # z' = -a z + g d, y = c z: f(y) = |y c g| / a; the trapezoid of the convex integrand is
    # above it by ~ (a h)^2 / 12 and the remainder bound adds ~ (a h)^2 / 6: within 1e-6
    st = _steps(np.array([[-a]]), np.array([[g]]), np.array([[c]]))
    for y in (1.0, -1.0, 0.3, 1e-3):
        got = float(db.upper(st, np.array([[y]]))[0])
        want = abs(Fraction(y) * Fraction(c) * Fraction(g)) / Fraction(a)
        assert Fraction(got) >= want
        assert got <= float(want) * (1 + 1e-6)
    r = db.direction_sup(st)  # p = 1: one face, one box (a point)
    want = abs(Fraction(c) * Fraction(g)) / Fraction(a)
    assert Fraction(r.upper) >= want
    assert r.upper <= float(want) * (1 + 1e-6)
    assert r.converged and r.splits == 0


def test_upper_is_above_the_closed_form_in_every_direction(diag2):
    # both signs of c_2 / c_1 (the integrand changes sign inside (0, inf) for some): U >= f
    # exactly, and above it by at most the lumped steps and the tail taken at ||y|| (their
    # direction-wise value is smaller) plus the trapezoid's second-order terms
    rng = np.random.default_rng(11)
    Y = np.vstack([np.eye(2), [[1.0, -1.0], [1.0, 0.5], [-1.0, 3.0]], rng.normal(size=(60, 2))])
    U = db.upper(diag2, Y)
    slack = diag2.lumped + diag2.tail.largest + diag2.rem.sum() + diag2.err.sum()
    for y, u in zip(Y, U, strict=True):
        f = _f_diag(float(y[0]), float(y[1]))
        assert Fraction(float(u)) >= f, y
        assert u <= float(f) * (1 + 2e-5) + slack * np.linalg.norm(y) * (1 + 1e-9), y
    assert slack < 3e-3  # the pin above is tight: lumping and tail are small


def test_upper_of_a_jordan_block_is_above_its_closed_form(jordan2):
    # f(c) = c_1 + c_2 on the positive quadrant (e^{-s} (c_1 s + c_2) >= 0)
    for y in ([1.0, 1.0], [1.0, 0.0], [0.25, 2.0], [3.0, 1e-3]):
        got = float(db.upper(jordan2, np.array([y]))[0])
        want = Fraction(y[0]) + Fraction(y[1])
        assert Fraction(got) >= want
        assert got <= float(want) * (1 + 1e-5) + 3e-3 * math.hypot(*y)


def test_step_enclosures_contain_the_response(diag2):
    # the kept steps are the first K (the decayed ones are lumped), k h apart: S_k contains
    # H(k h) = (e^{-k h}, e^{-2 k h})', E_k its expansion (I + h A) H(k h), H_k every H(k h + t),
    # t in [0, h]; h is min(T / steps, H_RATE / ||A||, 0.5 / ||A||_inf) (here T / steps)
    h = diag2.h
    Ae = exact(np.diag([-1.0, -2.0])[None])
    dec = cm.verify_decay(Ae, cm.decay_bounds(Ae).P)
    T = float(np.log(1e4 * dec.M[0]) / abs(dec.beta[0]))
    assert h == pytest.approx(T / cm.L1_STEPS, rel=1e-12)
    assert h <= db.H_RATE / 2.0 and h <= 0.25
    K = diag2.S.mid.shape[0]
    assert K > 500
    # (up to the error e_k of the float Phi_k, carried by err_k >= h ||e_k|| (||hull|| >= 1 here)
    # and needed: it is above the radius of S_k in the middle steps)
    needed = False
    with mpmath.workprec(300):
        for k in (0, 1, K // 2, K - 1):
            e_k = mpf(float(diag2.err[k])) / mpf(h)
            for t in (0, 1):
                true = [mpmath.exp(-mpf(i + 1) * mpf(h) * (k + t)) for i in range(2)]
                for i in range(2):
                    enc = diag2.H.mid[k, i, 0], diag2.H.rad[k, i, 0]
                    assert abs(true[i] - mpf(enc[0])) <= mpf(enc[1]) + e_k
                    if t == 0:
                        off = abs(true[i] - mpf(diag2.S.mid[k, i, 0]))
                        assert off <= diag2.S.rad[k, i, 0] + e_k
                        needed |= off > diag2.S.rad[k, i, 0]
                        expand = true[i] * (1 - mpf(i + 1) * mpf(h))
                        assert abs(expand - mpf(diag2.E.mid[k, i, 0])) <= diag2.E.rad[k, i, 0] + e_k
    assert needed
    assert diag2.rem.shape == diag2.err.shape == (K,)
    assert (diag2.rem > 0).all() and (diag2.err >= 0).all()


# --- the step functions against their docstrings ---------------------------------------------


@pytest.mark.parametrize("k", [0, 1, 2, 5, 40])
def test_inflate_covers_k_roundings_and_its_own_two(k):
    # x computed with k roundings of an exact t >= 0: x >= t (1 - gamma_k), so t <= x / (1 -
    # gamma_k) (gamma_k = k u / (1 - k u) exactly); the result must cover that after its own two
    # roundings, for x of every size, and be at least TINY (underflow)
    u = Fraction(2) ** -53
    gam = k * u / (1 - k * u)
    xs = [1.0, 1.0 / 3.0, 2.0 / 3.0, 1e300, 1e-300, 0.0]
    xs += list(np.random.default_rng(k).uniform(0.5, 1.0, 300) * 2.0 ** np.arange(-150, 150))
    for x in xs:
        got = Fraction(float(db._inflate(np.array(x), k)))
        assert got >= Fraction(float(x)) / (1 - gam)
        assert got >= Fraction(TINY)
        assert got <= Fraction(float(x)) * (1 + 2 * (k + 3) * u) + Fraction(TINY) * 2


def test_radius_covers_the_rounding_of_the_products():
    # _radius raises rad by gamma(p) |mid| (and rounds up): with it, ||X' y|| of the worst
    # member is bounded even where y' mid cancels (its float value's relative error is then
    # large); without it, the float product is below the exact value for some of these
    rng = np.random.default_rng(5)
    p, q, K = 3, 2, 200
    mid = rng.normal(size=(K, p, q))
    y = rng.normal(size=(1, p))
    # columns nearly orthogonal to y: y' mid_j ~ 1e-12 of its terms
    for j in range(q):
        w = mid[:, :, j]
        w -= (
            np.outer(w @ y[0], y[0])
            / (y[0] @ y[0])
            * (1 - 1e-12 * rng.uniform(0.5, 1, size=K))[:, None]
        )
    rad = np.zeros_like(mid)
    raised = db._radius(Enclosure(mid, rad), p)
    assert (raised.mid == mid).all()
    assert Fraction(float(raised.rad[0, 0, 0])) >= Fraction(db.gamma(p)) * Fraction(
        abs(float(mid[0, 0, 0]))
    )
    got = db._row_norms(db._flat(raised), q, y, np.abs(y))[0]
    below = 0
    with mpmath.workprec(300):
        for k in range(K):
            want = _worst_norm(mid[k], rad[k], y[0])
            assert mpf(float(got[k])) >= want
            fl = np.linalg.norm(y[0] @ mid[k])
            below += mpf(float(fl)) < want
    assert below > 0  # the cancellation does round down: the radius is needed


def test_row_norms_bound_the_worst_member():
    # an enclosure with radii of every size against || |y' mid| + |y|' rad || (the worst
    # member, attained): the bound covers it and is within a few roundings of it
    rng = np.random.default_rng(2)
    K, p, q = 30, 3, 2
    mid = rng.normal(size=(K, p, q))
    rad = np.abs(rng.normal(size=(K, p, q))) * rng.choice([1e-12, 1e-3, 1.0], size=(K, 1, 1))
    enc = db._radius(Enclosure(mid, rad), p)
    Y = rng.normal(size=(4, p)) * np.array([[1.0], [1e-5], [1e5], [1.0]])
    got = db._row_norms(db._flat(enc), q, Y, np.abs(Y))
    assert got.shape == (4, K)
    with mpmath.workprec(300):
        for b in range(4):
            for k in range(K):
                want = _worst_norm(mid[k], rad[k], Y[b])
                assert mpf(float(got[b, k])) >= want
                assert mpf(float(got[b, k])) <= want * (1 + mpf(1e-13)) + mpf(1e-150)


@pytest.mark.parametrize("q", [1, 2, 3])
def test_row_norms_cover_their_own_roundings(q):
    # one output (p = 1, y = 1: y' mid is exact, and _radius adds only u |mid|): the roundings of
    # the squares, their sum and the square root are what the (q + 4) allowance covers
    rng = np.random.default_rng(20 + q)
    K = 2000
    mid = rng.uniform(0.5, 2.0, size=(K, 1, q))
    enc = db._radius(Enclosure(mid, np.zeros_like(mid)), 1)
    y = np.ones((1, 1))
    got = db._row_norms(db._flat(enc), q, y, y)[0]
    for k in range(K):
        exact_sq = sum(Fraction(float(v)) ** 2 for v in mid[k, 0])
        assert Fraction(float(got[k])) ** 2 >= exact_sq


def test_row_norms_cover_underflow():
    # y of size 1e-170: the squares of y' X_k (~1e-170) underflow to 0, and only the additive
    # sqrt(q) 2^-530 keeps the bound above the norm (TINY = 1e-290 is far too small)
    rng = np.random.default_rng(21)
    K, p, q = 5, 2, 3
    mid = rng.uniform(0.5, 2.0, size=(K, p, q))
    enc = db._radius(Enclosure(mid, np.zeros_like(mid)), p)
    y = np.array([[1e-170, 3e-171]])
    got = db._row_norms(db._flat(enc), q, y, np.abs(y))[0]
    assert float(np.square(y @ mid[0]).sum()) == 0.0  # the squares do underflow
    with mpmath.workprec(300):
        for k in range(K):
            assert mpf(float(got[k])) >= _worst_norm(mid[k], np.zeros((p, q)), y[0])
    assert (got <= 1e-150).all()


def _hand_steps(tail: db.Tail) -> tuple[db.Steps, dict[str, np.ndarray]]:
    """Steps of K = 4, p = 2, q = 2 with every term significant: the hull branch decides for
    steps 0 and 1 (a small H), the trapezoid for 2 and 3 (a large H); rem and err of the size of
    the main terms. The radii raised by _radius (as _lump does); the original enclosures kept."""
    rng = np.random.default_rng(9)
    K, p, q = 4, 2, 2
    raw = {k: rng.normal(size=(K, p, q)) for k in "SEH"}
    raw["H"][:2] *= 0.1
    raw["H"][2:] *= 10.0
    rads = {k: np.abs(rng.normal(size=(K, p, q))) * 0.05 for k in "SEH"}
    enc = {k: db._radius(Enclosure(raw[k], rads[k]), p) for k in "SEH"}
    rem, err = np.array([0.3, 0.1, 0.7, 1.1]), np.array([0.2, 0.05, 0.4, 0.9])
    st = db.Steps(1.0 / 3.0, enc["S"], enc["E"], enc["H"], rem, err, 0.37, tail, 99.0)
    return st, {**raw, **{"r" + k: rads[k] for k in "SEH"}}


def _upper_formula(st: db.Steps, raw: dict[str, np.ndarray], y: np.ndarray) -> tuple:
    """The docstring of :func:`upper`: per step min(h ||H_k' y||, h/2 (||S_k' y|| + ||E_k' y||)
    + rem_k ||y||) + err_k ||y||, plus lumped ||y|| and the plain tail op ||y|| (the worst
    members); and per step whether the hull branch h ||H_k' y|| decides the min."""
    h, ny = mpf(st.h), _norm(y)
    total = (mpf(st.lumped) + mpf(st.tail.op)) * ny
    hull_decides = []
    for k in range(len(st.rem)):
        n = {x: _worst_norm(raw[x][k], raw["r" + x][k], y) for x in "SEH"}
        trap = h / 2 * (n["S"] + n["E"]) + mpf(st.rem[k]) * ny
        hull_decides.append(bool(h * n["H"] < trap))
        total += min(h * n["H"], trap) + mpf(st.err[k]) * ny
    return total, hull_decides


@pytest.mark.parametrize("K", [4, 1])
def test_upper_against_its_formula(K):
    # every term of U (both branches of the min, rem, err, lumped, the plain tail) on
    # hand-made steps: U >= the formula on the enclosures' worst members, and no looser; one
    # step (K = 1): the final rounding's allowance K + 8 is then what covers the sum
    st, raw = _hand_steps(db.Tail(0.61))
    if K == 1:
        one = {k: Enclosure(getattr(st, k).mid[:1], getattr(st, k).rad[:1]) for k in "SEH"}
        st = dataclasses.replace(st, **one, rem=st.rem[:1], err=st.err[:1])
    rng = np.random.default_rng(1)
    Y = np.vstack([np.eye(2), rng.normal(size=(200, 2)), [[1e-3, 2e-3], [1e4, -3e4]]])
    got = db.upper(st, Y)
    branches = set()
    with mpmath.workprec(300):
        for b, y in enumerate(Y):
            want, hull_decides = _upper_formula(st, raw, y)
            assert mpf(float(got[b])) >= want
            assert mpf(float(got[b])) <= want * (1 + mpf(ROUND_RTOL))
            if b < 30:
                branches |= set(enumerate(hull_decides))
    both = {(0, True), (1, True), (2, False), (3, False)} if K == 4 else {(0, True)}
    assert both <= branches  # which branch of the min decides, per step
    # non-finite terms: inf, not nan
    # (an inf rem alone is not: the hull branch of the min is a bound too)
    err, rem = st.err.copy(), st.rem.copy()
    err[0] = rem[0] = np.inf
    assert np.isposinf(db.upper(dataclasses.replace(st, err=err), Y[:3])).all()
    assert np.isfinite(db.upper(dataclasses.replace(st, rem=rem), Y[:3])).all()


def test_upper_in_blocks_is_the_same(monkeypatch):
    # the rows are bounded BLOCK // (K q) at a time: a small block gives the same bounds
    st, _ = _hand_steps(db.Tail(0.61))
    Y = np.random.default_rng(4).normal(size=(7, 2))
    whole = db.upper(st, Y)
    monkeypatch.setattr(db, "BLOCK", 2 * 4 * 2)  # two rows per block
    np.testing.assert_array_equal(db.upper(st, Y), whole)
    monkeypatch.setattr(db, "BLOCK", 1)
    np.testing.assert_array_equal(db.upper(st, Y), whole)


def _sym_enc(rng, p: int, scale: float) -> tuple[np.ndarray, np.ndarray]:
    B = rng.normal(size=(p, p))
    R = B @ B.T + 0.1 * np.eye(p)
    rad = np.abs(rng.normal(size=(p, p))) * scale
    return R, (rad + rad.T) / 2


def test_tail_upper_against_its_formula():
    # min(op ||y||, sqrt(y' R y) + err ||y||) for the worst R of the enclosure
    # (y' R y <= y' R.mid y + |y|' R.rad |y|), each side deciding for some y, and R = None
    rng = np.random.default_rng(6)
    p = 3
    R, rad = _sym_enc(rng, p, 0.01)
    Y = np.vstack([np.eye(p), rng.normal(size=(30, p)), [[1e-4, 0, 0], [3e3, -1e3, 2e3]]])
    ny = np.linalg.norm(Y, axis=1) * (1 + 1e-15)
    lam = np.linalg.eigvalsh(R)
    op = math.sqrt(lam[0] * lam[-1]) + 0.02  # between the two: each bound decides somewhere
    tail = db.Tail(op, Enclosure(R, rad), 0.02)
    got = db.tail_upper(tail, Y, ny)
    sides = set()
    with mpmath.workprec(300):
        for b, y in enumerate(Y):
            m = [mpf(float(v)) for v in y]
            quad = mpmath.fsum(
                m[i] * mpf(float(R[i, j])) * m[j] + abs(m[i]) * mpf(float(rad[i, j])) * abs(m[j])
                for i in range(p)
                for j in range(p)
            )
            ell = mpmath.sqrt(quad) + mpf(0.02) * mpf(float(ny[b]))
            plain = mpf(op) * mpf(float(ny[b]))
            want = min(ell, plain)
            sides.add(bool(ell < plain))
            assert mpf(float(got[b])) >= want
            assert mpf(float(got[b])) <= want * (1 + mpf(ROUND_RTOL))
    assert sides == {True, False}
    plain = db.tail_upper(db.Tail(op), Y, ny)
    for b in range(len(Y)):
        assert Fraction(float(plain[b])) >= Fraction(op) * Fraction(float(ny[b]))
        assert plain[b] <= op * ny[b] * (1 + ROUND_RTOL)


def test_tail_upper_covers_the_rounding_of_the_quadratic_form():
    # R = [[a, a - d], [a - d, a]] exactly (radius 0, entries ~ 3e3), y near (1, -1): y' R y is
    # ~ 1e-6 of |y|' |R| |y|, so its float value is off by far more than its roundings'
    # relative size; the allowance gamma(2 p + 2) |R.mid| is what covers it
    a, d = 3000.0 + 1.0 / 3.0, 1e-3
    R = np.array([[a, a - d], [a - d, a]])
    rng = np.random.default_rng(15)
    Y = np.column_stack([np.ones(200), -1.0 + rng.uniform(-1e-4, 1e-4, 200)])
    ny = np.linalg.norm(Y, axis=1) * (1 + 1e-15)
    got = db.tail_upper(db.Tail(1e6, Enclosure(R, np.zeros((2, 2))), 0.0), Y, ny)
    below = 0
    with mpmath.workprec(300):
        for b, y in enumerate(Y):
            m = [mpf(float(v)) for v in y]
            quad = mpmath.fsum(
                m[i] * mpf(float(R[i, j])) * m[j] for i in range(2) for j in range(2)
            )
            assert mpf(float(got[b])) >= mpmath.sqrt(quad)
            below += mpf(float(y @ R @ y)) < quad
    assert below > 0  # the float quadratic form does fall below


def test_tail_upper_covers_the_worst_rounding_of_the_quadratic_form():
    # p = 3, R = [[r0, r1, x], [x, x, 0], [x, x, 0]] (radius 0), y = (y0, y1, 1): y0 = 1 + 2^-26,
    # y1 = fl(1 + 2^-26 / 3), r0 = 1 + 2^-27 - 2^-52, r1 = -(1 + 2^-27 + 2^-52), x = u (1 - 2^-20).
    # Built for the order numpy 2.4.6 with OpenBLAS (Haswell dgemm) uses: Y @ R is
    # z_j = fma(y2, R_2j, fma(y1, R_1j, fl(y0 R_0j))) and einsum's sum (t_0 + t_2) + t_1,
    # t_j = fl(z_j y_j). Each of the 9 roundings then loses nearly u, half an ulp in [1, 2), the
    # same way: y0 r0 = 1 + 2^-26 + 2^-27 - u - 2^-78 rounds down and y0 r1 away from 0 (by
    # u - 2^-78), the terms ~x of z_0 and z_1 are lost (|z_0| falls, |z_1| rises), t_0 rounds
    # down and |t_1| up (y1's mantissa 0x1555555 puts y1 z_1 just past a midpoint), t_2 =
    # fl(y0 x) < u is lost in t_0 + t_2, and t_0 + t_1 ~ 1e-8 is exact (Sterbenz). So fl(y' R y)
    # is 9 u (1 - 6e-7) = 4.5 u |y|' |R| |y| below y' R y: more than the 4 u |y|' |R| |y| that
    # gamma(2p - 2) would allow (and 2.7 u for gamma(2/p + 2)), within the 8 u of gamma(2p + 2).
    # (In this order about 1.5 p u |y|' |R| |y| is reachable, 2p - 2 only for p < 4; at p = 2,
    # 3 u = (2/p + 2) u.) Another build may not line the roundings up; the bound holds anyway.
    y0, y1, x = 1 + 2.0**-26, 1 + 2.0**-26 / 3, 2.0**-53 - 2.0**-73
    R = np.array([[1 + 2.0**-27 - 2.0**-52, -(1 + 2.0**-27 + 2.0**-52), x], [x, x, 0], [x, x, 0]])
    y = np.array([y0, y1, 1.0])
    Y = np.array([y, -y, y * 2.0**-20, y * 2.0**20])  # the sign and powers of 2 change nothing
    ny = np.linalg.norm(Y, axis=1) * (1 + 1e-15)
    got = db.tail_upper(db.Tail(1e300, Enclosure(R, np.zeros((3, 3))), 0.0), Y, ny)
    for b, row in enumerate(Y):
        v = [Fraction(c) for c in row]
        quad = sum(
            v[i] * Fraction(R[i, j]) * v[j] for i, j in itertools.product(range(3), repeat=2)
        )
        assert quad > 0 and Fraction(float(got[b])) ** 2 >= quad


def test_tail_largest_is_the_worst_unit_direction():
    # R = diag(4, 1) (+ radius), err = 0.5: the worst unit y gives sqrt(4 + rad) + 0.5; op
    # decides when smaller; without R, op
    R = Enclosure(np.diag([4.0, 1.0]), np.full((2, 2), 1e-3))
    ell = math.sqrt(np.linalg.eigvalsh(np.diag([4.0, 1.0]) + 1e-3).max()) + 0.5
    got = db.Tail(10.0, R, 0.5).largest
    assert ell <= got <= ell + 1e-3  # lambda_max of the worst member: 4.001 (max_eig_upper 4.002)
    assert db.Tail(1.5, R, 0.5).largest == 1.5
    assert db.Tail(0.7).largest == 0.7
    # an R whose largest eigenvalue is not bounded (inf radius): op
    assert db.Tail(3.0, Enclosure(np.eye(2), np.full((2, 2), np.inf)), 0.5).largest == 3.0


def test_ellipsoid_tail_against_its_specification():
    # R encloses C Phi Q Phi' C' and err >= sqrt(lambda_max(Q)) M eps ||C|| (norms away from 1)
    rng = np.random.default_rng(8)
    n, p = 3, 2
    C = rng.normal(size=(p, n)) * 2.0
    phi = rng.normal(size=(n, n)) * 0.3
    Q, _ = _sym_enc(rng, n, 0.0)
    M, eps = 2.5, 1e-3
    st = _State(phi[None], np.array([eps]), np.zeros(1))
    tail = db._ellipsoid_tail(st, C, M, Q, 7.0)
    assert tail.op == 7.0 and tail.R is not None
    truth = C @ phi @ Q @ phi.T @ C.T
    assert (np.abs(tail.R.mid - truth) <= tail.R.rad + 1e-14 * np.abs(truth).max()).all()
    want = math.sqrt(np.linalg.eigvalsh(Q).max()) * M * eps * np.linalg.norm(C, 2)
    assert want * (1 - 1e-12) <= tail.err <= want * 1.5
    # no Q, or a Q that is not finite: the plain tail
    assert db._ellipsoid_tail(st, C, M, None, 7.0) == db.Tail(7.0)
    assert db._ellipsoid_tail(st, C, M, np.full((n, n), np.nan), 7.0) == db.Tail(7.0)
    assert db._ellipsoid_tail(st, C, M, Q * np.inf, 7.0) == db.Tail(7.0)
    # a finite Q whose C Phi Q Phi' C' overflows: the plain tail too
    assert db._ellipsoid_tail(st, C, M, 1e308 * np.eye(n), 7.0) == db.Tail(7.0)


def _parts(rng, K: int, p: int, q: int) -> dict[str, Enclosure]:
    parts = {}
    for k in ("start", "end", "hull"):
        parts[k] = Enclosure(rng.normal(size=(K, p, q)), np.full((K, p, q), 1e-3))
    hull = parts["hull"].mid * np.linspace(0.1, 3.0, K)[:, None, None]
    parts["hull"] = Enclosure(hull, np.full(hull.shape, 0.01))
    parts["rem"] = exact(np.abs(rng.normal(size=K)) * 0.5)
    parts["err"] = exact(np.abs(rng.normal(size=K)) * 0.2)
    return parts


def test_lumps_against_their_specification():
    # per step min(h ||H_k||, h/2 (||S_k|| + ||E_k||) + rem_k) + err_k (operator norms of the
    # worst members, so at least the midpoints'), both branches deciding
    rng = np.random.default_rng(3)
    K, p, q, h = 12, 2, 3, 0.4
    parts = _parts(rng, K, p, q)
    each = db._lumps(parts, h)
    branches = set()
    for k in range(K):
        nS, nE, nH = (np.linalg.norm(parts[x].mid[k], 2) for x in ("start", "end", "hull"))
        trap = 0.5 * h * (nS + nE) + parts["rem"].mid[k]
        low = min(h * nH, trap) + parts["err"].mid[k]
        branches.add(bool(h * nH < trap))
        assert each[k] >= low
        assert each[k] <= low + 0.05  # the radii (1e-3, 1e-2 on 6 entries), no more
    assert branches == {True, False}


def test_lump_keeps_the_large_steps_and_bounds_the_rest():
    # the steps adding up to at most LUMP_RTOL of l1 are lumped, the others kept in order with
    # radii raised by _radius; lumped + kept = all, l1 >= sum + tail.op
    rng = np.random.default_rng(4)
    K, p, q, h = 400, 3, 2, 0.05  # q < p: the radii's gamma(p) is the outputs' count
    parts = _parts(rng, K, p, q)
    decay = np.exp(-np.arange(K) / 20.0)
    for k in ("start", "end", "hull"):
        parts[k] = Enclosure(parts[k].mid * decay[:, None, None], parts[k].rad)
    tail = db.Tail(0.25)
    each = db._lumps(parts, h)
    st = db._lump(h, parts, tail)
    K_kept = st.S.mid.shape[0]
    assert 0 < K_kept < K
    assert st.l1 >= each.sum() + tail.op
    assert st.l1 <= (each.sum() + tail.op) * (1 + ROUND_RTOL)
    order = np.argsort(each)
    n_drop = K - K_kept
    dropped = each[order[:n_drop]]
    assert Fraction(st.lumped) >= sum(Fraction(float(x)) for x in dropped)
    assert st.lumped <= dropped.sum() * (1 + ROUND_RTOL)
    assert dropped.sum() <= db.LUMP_RTOL * st.l1
    assert dropped.sum() + each[order[n_drop]] > db.LUMP_RTOL * st.l1  # as many as allowed
    keep = np.sort(order[n_drop:])
    for x, name in ((st.S, "start"), (st.E, "end"), (st.H, "hull")):
        np.testing.assert_array_equal(x.mid, parts[name].mid[keep])
        assert (x.rad >= parts[name].rad[keep] + db.gamma(p) * np.abs(x.mid)).all()
    np.testing.assert_array_equal(st.rem, parts["rem"].mid[keep])
    np.testing.assert_array_equal(st.err, parts["err"].mid[keep])
    assert st.h == h and st.tail is tail


# --- step 2: the cones over the boxes --------------------------------------------------------


def test_point_and_corners_are_exact():
    ints = np.array([[3.0, -(2.0**40)], [2.0**40 - 1, 5.0]])
    for face in range(3):
        P = db._point(face, ints)
        assert P.shape == (2, 3)
        assert (P[:, face] == 1.0).all()
        rest = np.delete(P, face, axis=1)
        for a, b in zip(rest.ravel(), ints.ravel(), strict=True):
            assert Fraction(float(a)) == Fraction(float(b)) / 2**40
    box = db._Box(1, (-4, 2, 0), (6, 3, 1))
    keys = db._corners(box)
    assert len(keys) == 8 and len(set(keys)) == 8
    assert set(keys) == {(1, c) for c in itertools.product((-4, 6), (2, 3), (0, 1))}
    assert db._corners(db._Box(0, (), ())) == [(0, ())]


def test_split_halves_cover_the_box():
    box = db._Box(2, (-(2**40), 10, 0), (2**40, 17, 1))
    a, b = db._split(box)
    assert a.face == b.face == 2
    assert a.lo == box.lo and b.hi == box.hi
    assert a.hi == (0, 17, 1) and b.lo == (0, 10, 0)  # the widest side, at its middle
    assert a.hi[1:] == box.hi[1:] and b.lo[1:] == box.lo[1:]
    c, d = db._split(db._Box(0, (10, 5), (13, 9)))  # widths 3, 4: the second
    assert c.hi == (13, 7) and d.lo == (10, 7)
    e, f = db._split(db._Box(0, (10,), (13,)))  # an odd width: halves 1 and 2, no gap
    assert e.hi == f.lo == (11,)
    g, k = db._split(db._Box(0, (3, 5), (5, 6)))  # width 2: split
    assert g.hi == (4, 6) and k.lo == (4, 5)
    assert db._split(db._Box(0, (3, 5), (4, 6))) is None  # widths < 2: a point
    assert db._split(db._Box(0, (), ())) is None  # p = 1


def test_box_bound_against_its_formula():
    # max_j U(v_j) ||m|| / (m . v_j) in 300-bit arithmetic, for boxes with coordinates of many
    # bits (the dot products round) and vertex values of different sizes
    rng = np.random.default_rng(12)
    for p in (2, 3, 4):
        for _ in range(10):
            lo = rng.integers(-(2**40), 2**40 - 2**30, size=p - 1)
            hi = lo + rng.integers(2, 2**40, size=p - 1)
            hi = np.minimum(hi, 2**40)
            box = db._Box(
                int(rng.integers(p)), tuple(int(x) for x in lo), tuple(int(x) for x in hi)
            )
            keys = db._corners(box)
            cache = {
                k: float(v) for k, v in zip(keys, rng.uniform(0.5, 2.0, len(keys)), strict=True)
            }
            got = db._bound(box, cache)
            with mpmath.workprec(300):
                m = [(mpf(int(a)) + int(b)) / 2 / mpf(2) ** 40 for a, b in zip(lo, hi, strict=True)]
                m.insert(box.face, mpf(1))
                nm = mpmath.sqrt(mpmath.fsum(x * x for x in m))
                want = mpf(0)
                for key in keys:
                    v = [mpf(x) / mpf(2) ** 40 for x in key[1]]
                    v.insert(box.face, mpf(1))
                    dot = mpmath.fsum(a * b for a, b in zip(m, v, strict=True))
                    assert dot > 0
                    want = max(want, mpf(cache[key]) * nm / dot)
                assert mpf(got) >= want
                assert mpf(got) <= want * (1 + mpf(ROUND_RTOL))


def test_box_bound_is_inf_where_a_vertex_is_not_in_front_of_the_centre():
    # a box that is not on the face (coordinates beyond 1): m . v_j <= 0 for a vertex
    D = 2**db.DEPTH
    for lo, hi in (((-3 * D,), (D,)), ((-5 * D,), (D,))):  # m . v = 0, < 0 at v = (1, 1)
        box = db._Box(0, lo, hi)
        cache = {k: 1.0 for k in db._corners(box)}
        assert db._bound(box, cache) == math.inf


def test_cone_bound_covers_every_direction_in_the_cone(diag2):
    # the pyramid bound of a box is at least f at every unit direction in its cone (the claim
    # of step 2), with f in closed form: random boxes on both faces, directions inside them
    rng = np.random.default_rng(13)
    D = 2**db.DEPTH
    for _ in range(25):
        face = int(rng.integers(2))
        a, b = np.sort(rng.uniform(-1, 1, size=2))
        box = db._Box(face, (int(a * D),), (int(b * D) + 2,))
        keys = db._corners(box)
        V = np.vstack([db._point(face, np.array([k[1]], float)) for k in keys])
        cache = dict(zip(keys, db.upper(diag2, V), strict=True))
        got = Fraction(db._bound(box, cache))
        for t in np.linspace(box.lo[0], box.hi[0], 9) / D:
            y = np.insert(np.array([t]), face, 1.0)
            y /= np.linalg.norm(y)
            # |f(y) - f(fl(y))| is a few ulps: covered by 1e-14
            assert got >= _f_diag(float(y[0]), float(y[1])) * (1 - Fraction(1, 10**14))


# --- step 3: the search ------------------------------------------------------------------------


def test_estimate_is_the_trapezoid_sum_and_its_gradient(diag2):
    # val = sum_k h/2 (||S_k' y|| + ||E_k' y||) on the midpoints; the gradient of this
    # positively homogeneous sum satisfies grad . y = val (Euler) and, on the positive quadrant
    # of the diagonal example (f linear there: f = y_1 + y_2 / 2), is close to (1, 1/2)
    rng = np.random.default_rng(14)
    Y = np.vstack([np.abs(rng.normal(size=(5, 2))), rng.normal(size=(5, 2))])
    val, grad = db.estimate(diag2, Y)
    h = diag2.h
    for b, y in enumerate(Y):
        want = (
            0.5
            * h
            * sum(
                np.linalg.norm(y @ X[k]) for X in (diag2.S.mid, diag2.E.mid) for k in range(len(X))
            )
        )
        assert val[b] == pytest.approx(want, rel=1e-12)
        assert grad[b] @ y == pytest.approx(val[b], rel=1e-12)
        f = float(_f_diag(float(y[0]), float(y[1])))
        missing = (diag2.lumped + diag2.tail.largest) * np.linalg.norm(y)  # no tail, no lumps
        assert f - missing <= val[b] <= f * (1 + 1e-5)
        if b < 5:
            np.testing.assert_allclose(grad[b], [1.0, 0.5], rtol=3e-3)
    # a zero row: value 0, gradient 0 (not nan)
    v0, g0 = db.estimate(diag2, np.zeros((1, 2)))
    assert v0[0] == 0 and (g0 == 0).all()


def test_ascent_and_start_find_the_maximiser(diag2, jordan2):
    # c <- grad f(c) / ||grad f(c)|| never decreases f; from the axes it reaches the
    # maximisers (1, 1/2) / ||.|| and (1, 1) / sqrt 2 (up to the steps' errors)
    for st, best in ((diag2, np.array([1.0, 0.5])), (jordan2, np.array([1.0, 1.0]))):
        best = best / np.linalg.norm(best)
        start = np.array([1.0, 0.0])
        val, c = db._ascend(st, start)
        assert val >= db.estimate(st, start[None])[0][0]
        assert val == db.estimate(st, c[None])[0][0]
        assert abs(abs(c @ best) - 1) < 1e-4
        val2, c2 = db._start(st)
        assert abs(abs(c2 @ best) - 1) < 1e-4
        assert val2 >= db.estimate(st, np.eye(2))[0].max()


@pytest.mark.parametrize("tol", [db.TOL, 5e-3])
def test_sup_of_the_diagonal_example_is_bounded_within_tolerance(diag2, tol):
    # sup f = sqrt(5) / 2: the proven bound is above it (exactly) and, converged, at most
    # (1 + tol) above the best value found, itself at most sup (up to the trapezoid's h^2)
    r = db.direction_sup(diag2, tol=tol)
    assert Fraction(r.upper) ** 2 >= Fraction(5, 4)
    sup = math.sqrt(5) / 2
    assert r.converged
    assert r.upper <= (1 + tol) * r.lower
    assert sup * (1 - 3e-3) <= r.lower <= sup * (1 + 1e-5)
    assert r.upper <= (1 + tol) * sup * (1 + 1e-5)
    assert abs(np.linalg.norm(r.direction) - 1) < 1e-12
    assert r.lower == pytest.approx(db.estimate(diag2, r.direction[None])[0][0], rel=1e-12)
    if tol < db.TOL:
        assert r.splits > 0


@pytest.mark.parametrize("tol", [db.TOL, 2e-3])
def test_sup_of_the_jordan_example_is_bounded_within_tolerance(jordan2, tol):
    r = db.direction_sup(jordan2, tol=tol)
    assert Fraction(r.upper) ** 2 >= 2
    assert r.converged
    assert r.upper <= (1 + tol) * r.lower
    assert r.upper <= (1 + tol) * math.sqrt(2) * (1 + 1e-5)
    assert r.upper < 0.95 * jordan2.l1  # the operator-norm bound (int (1 + s) e^{-s}...) is looser


def test_sup_is_sound_at_any_stop():
    # three modes, sup = ||(1, 1/2, 1/4)|| = sqrt(21) / 4 at c ~ (1, 1/2, 1/4): a budget too
    # small to converge (or a tolerance of 0) still gives a proven bound
    st = _steps(np.diag([-1.0, -2.0, -4.0]), np.ones((3, 1)), np.eye(3))
    for max_splits, tol in itertools.product((0, 1, 3), (0.0, 1e-9)):
        r = db.direction_sup(st, tol=tol, max_splits=max_splits)
        assert Fraction(r.upper) ** 2 >= Fraction(21, 16)
        assert not r.converged
        assert r.splits <= max_splits + db.BATCH - 1
        if max_splits == 0:
            assert r.splits == 0
    full = db.direction_sup(st)
    assert full.converged and Fraction(full.upper) ** 2 >= Fraction(21, 16)
    assert full.upper <= (1 + db.TOL) * math.sqrt(21) / 4 * (1 + 1e-5)


# --- the entry point ---------------------------------------------------------------------------


def test_gains_reprove_the_decay_and_reject_optimistic_candidates():
    # A = [[-1, 3], [0, -1]], G = e_2, C = I: H(s)' c = e^{-s} (3 c_1 s + c_2), f = 3 c_1 + c_2
    # on the positive quadrant, sup f = sqrt(10). P = I does not prove its decay (A + A' is
    # indefinite), nor does -I: such a candidate gives inf, whatever M and beta it claims; an
    # honest one gives a bound >= sqrt(10); a stack keeps the instances apart; an M, beta
    # claimed better than P proves are re-proven from P; more than MAX_DIM outputs: inf
    A = np.array([[-1.0, 3.0], [0.0, -1.0]])
    enc = exact(np.stack([A, np.diag([-1.0, -2.0])]))
    honest = cm.decay_bounds(enc, search="full")
    G, C = np.array([[0.0], [1.0]]), np.eye(2)
    got = db.l1_direction_gains(enc, G, C, honest)
    assert Fraction(float(got[0])) ** 2 >= 10
    assert got[0] <= (1 + db.TOL) * math.sqrt(10) * (1 + 1e-5)
    # second instance: H(s)' c = c_2 e^{-2 s}, sup f = 1 / 2
    assert Fraction(float(got[1])) >= Fraction(1, 2)
    assert got[1] <= 0.5 * (1 + 2e-4)
    for P0 in (np.eye(2), -np.eye(2)):
        liar = dataclasses.replace(
            honest,
            M=np.array([1.0, honest.M[1]]),
            beta=np.array([-50.0, honest.beta[1]]),
            P=np.stack([P0, honest.P[1]]),
        )
        lied = db.l1_direction_gains(enc, G, C, liar)
        assert lied[0] == math.inf
        assert lied[1] == got[1]
    boast = dataclasses.replace(honest, M=np.array([1.0, 1.0]), beta=np.array([-50.0, -50.0]))
    np.testing.assert_array_equal(db.l1_direction_gains(enc, G, C, boast), got)
    wide = np.vstack([C] * 5)  # 10 outputs
    assert np.isposinf(db.l1_direction_gains(enc, G, wide, honest)).all()


def test_gains_are_refused_above_max_dim(monkeypatch):
    # more than MAX_DIM outputs (a box has 2^(p-1) vertices): inf; MAX_DIM itself is bounded
    # (MAX_DIM lowered to 2 here: the 8-output search is slow)
    enc = exact(np.diag([-1.0, -2.0])[None])
    d = cm.decay_bounds(enc, search="full")
    G = np.ones((2, 1))
    monkeypatch.setattr(db, "MAX_DIM", 2)
    got = db.l1_direction_gains(enc, G, np.eye(2), d)
    assert Fraction(float(got[0])) ** 2 >= Fraction(5, 4)
    assert np.isposinf(db.l1_direction_gains(enc, G, np.vstack([np.eye(2), [[1.0, 1.0]]]), d))


@pytest.mark.parametrize("a", [1.0, 100.0])
def test_gains_of_one_state_are_its_closed_form(a):
    # z' = -a z + d, y = z: f = |c| / a, within 1e-6 (a = 100: a horizon T = ln(1e4) / 100 < 1)
    enc = exact(np.array([[[-a]]]))
    d = cm.decay_bounds(enc, search="full")
    one = np.ones((1, 1))
    got = float(db.l1_direction_gains(enc, one, one, d)[0])
    assert Fraction(got) >= 1 / Fraction(a)
    assert got <= (1 + 1e-6) / a


@pytest.mark.parametrize(("lam", "off"), [(0.5, 1.0), (2.0, 3.0)])
def test_gains_of_a_jordan_block_within_a_given_tolerance(lam, off):
    # A = [[-l, o], [0, -l]], G = e_2, C = I: H(s)' c = e^{-l s} (o c_1 s + c_2), so on the
    # positive quadrant f = o c_1 / l^2 + c_2 / l and sup f = ||(o / l^2, 1 / l)||; with
    # tol = 1e-2 (passed through: the default 5 % leaves 3.4 % for l = 2) the bound is within
    # 1 % of it; |beta| != 1 and M > 1 here, so the horizon T = ln(1e4 M) / |beta| matters
    enc = exact(np.array([[[-lam, off], [0.0, -lam]]]))
    d = cm.decay_bounds(enc, search="full")
    assert d.M[0] > 1.2  # (beta = -0.25 for l = 0.5)
    got = float(db.l1_direction_gains(enc, np.array([[0.0], [1.0]]), np.eye(2), d, tol=1e-2)[0])
    sup2 = (Fraction(off) / Fraction(lam) ** 2) ** 2 + 1 / Fraction(lam) ** 2
    assert Fraction(got) ** 2 >= sup2
    assert got <= (1 + 1e-2) * math.sqrt(sup2) * (1 + 1e-5)


def test_gains_with_the_invariant_ellipsoid():
    # x' = -x + b e, e' = -2 e - d: f(c) = b |c| / 2; with the proven ellipsoid Q for the tail
    # the bound is above f and no looser than without
    b = 10.0
    A = np.array([[-1.0, b], [0.0, -2.0]])
    G, C = np.array([[0.0], [-1.0]]), np.array([[1.0, 0.0]])
    enc = exact(A[None])
    d = cm.decay_bounds(enc, search="full")
    ell = cm.ellipsoid_bounds(enc, 1)
    plain = float(db.l1_direction_gains(enc, G, C, d)[0])
    with_q = float(db.l1_direction_gains(enc, G, C, d, Q=ell.Q, lam=ell.rate)[0])
    assert Fraction(with_q) >= Fraction(b) / 2
    assert with_q <= b / 2 * (1 + 1e-3)
    assert with_q < plain * (1 - 1e-4)  # the ellipsoid's tail is used (plain: 6.4e-4 above f)
    # the caller's ellipsoid is re-proven, not taken on trust: one too small (its tail would
    # put the bound below f), one without its rate, one with a rate it does not satisfy
    assert cm.verify_ellipsoid(enc, G, ell.Q, ell.rate).all()
    for Q, lam in ((ell.Q * 1e-4, ell.rate), (ell.Q, None), (ell.Q, ell.rate * 1e-6)):
        assert float(db.l1_direction_gains(enc, G, C, d, Q=Q, lam=lam)[0]) == plain


def test_sup_stops_soundly_when_the_boxes_are_points(monkeypatch, diag2):
    # box coordinates over 2^3 (DEPTH lowered): with tol = 0 the boxes are split down to
    # width 1, where they cannot be split; the search then stops with every box kept, and the
    # bound over them is still above sup f = sqrt(5) / 2 (and near it: the boxes are small)
    monkeypatch.setattr(db, "DEPTH", 3)
    r = db.direction_sup(diag2, tol=0.0)
    assert not r.converged
    assert 0 < r.splits < db.MAX_SPLITS
    assert Fraction(r.upper) ** 2 >= Fraction(5, 4)
    assert r.upper <= math.sqrt(5) / 2 * 1.05


@pytest.mark.parametrize("T", [-1.0, 0.0])
def test_step_enclosures_refuse_a_horizon_that_is_not_positive(T):
    # h = T / steps <= 0 must not run: negative steps make the sums negative and exp(A h)
    # grow (step_enclosures is public; l1_direction_gains passes T > 0); no steps: None
    A = exact(np.array([[[-1.0]]]))
    one = np.ones((1, 1))
    st = db.step_enclosures(A, one, one, 1.0, -1.0, np.ones((1, 1)), T, steps=100, max_steps=400)
    assert st is None
