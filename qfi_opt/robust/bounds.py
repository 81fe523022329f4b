"""Ultimate bounds on ||x|| and ||e|| of z' = F z + G1 w + G2 dw/dt, ||w|| <= w_max and
||dw/dt|| <= alpha, for every (F, G1) in an enclosure (stacks of pieces), all proven.

Three routes, each giving both bounds; the certificate takes the smallest proven one:

* ``decay``: a Lyapunov matrix P proving ||exp(F t)|| <= M e^{beta t} (verified on F's
  enclosure) gives limsup ||z|| <= M / |beta| (||G1|| w_max + alpha), ||G2|| = 1.
* ``cascade``: the paper's route (proof of Corollary 2) closed by a small-gain step. With
  g0 = M0 / |beta0| of A + B K (the x block F_xx) and ge = Me / |beta_e| of the error block
  F_ee, limsup ||x|| = X and limsup ||e|| = E (finite: F is Hurwitz) satisfy
  X <= g0 (||F_xe|| E + ||D|| w_max) and E <= ge (||F_ex|| X + ||G1_e|| w_max + alpha)
  (G1_e = L (dB Kw + dBw), the error rows of G1); when b d < 1 (b = g0 ||F_xe||,
  d = ge ||F_ex||) they give X <= (a_x + b a_e) / (1 - b d) and E <= (a_e + d a_x) / (1 - b d). At the nominal car F_ex = 0 and D = 0: E = alpha Me / |beta_e|
  (Theorem 1, eq. (9)) and X = g0 ||B Kw|| E (the cascade bound of :mod:`qfi_opt.certify`).
* ``ellipsoid``: an invariant ellipsoid with two bounded inputs (S-procedure). With
  d1 = w / w_max, d2 = dw/dt / alpha (||d_i|| <= 1), mu1 = s lam, mu2 = (1 - s) lam, Q > 0 and
  [[F Q + Q F' + lam Q, w_max G1, alpha G2], [., -mu1 I, 0], [., 0, -mu2 I]] < 0 give
  V = z'Q^-1 z with V' <= -lam V + mu1 ||d1||^2 + mu2 ||d2||^2 <= -lam (V - 1), so limsup V <= 1
  and limsup ||x|| <= sqrt(lambda_max(Q_xx)) (Q_ee for e). For fixed lam and s the smallest Q
  solves a Lyapunov equation (Schur complement) and is Q1 / s + Q2 / (1 - s) by linearity;
  lam and s are searched, the best Q verified on the enclosure. With G1 = 0 it is the
  single-input ellipsoid of :func:`qfi_opt.certify.ellipsoid_bounds`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .. import lmi
from ..certify import DecayBounds, verify_decay
from ..verify import (
    UP,
    Enclosure,
    exact,
    is_positive_definite,
    max_eig_upper,
    min_eig_lower,
    norm2_upper,
)
from .family import AffineTest, Family, _each, abscissa_nan, eigvalsh_nan, norm_upper

Array = NDArray[np.float64]

_GOLD = (math.sqrt(5.0) - 1.0) / 2.0
#: Ellipsoid search: lam = |abscissa| g, g log-spaced in (0, 2), then golden steps; the share s
#: of lam given to w searched on logit(s) in [-_LOGIT, _LOGIT] (s in [1e-6, 1 - 1e-6], so the
#: certified Cholesky can still see the -mu I blocks).
_LAM_GRID = np.log(np.geomspace(0.02, 1.98, 9))
_LAM_STEPS = 8
_S_STEPS = 16
_LOGIT = 14.0
#: Rates tried in turn (fractions of the searched one) when the best ellipsoid fails on a piece.
_LAM_FALLBACK = (1.0, 0.4)
#: Coordinates whose vertices the vertex ellipsoid LMI takes (2 ** VERTEX_LMI_DIMS vertices),
#: and the rounds of raising its strictness to the family's rest.
VERTEX_LMI_DIMS = 4
_VERTEX_ROUNDS = 3
#: Strictness margins tried in turn when the best ellipsoid does not verify (relative).
_EPS = (1e-8, 1e-4, 1e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0)


def _solve_each(op: Array, rhs: Array) -> Array:
    """np.linalg.solve on a stack; where it is singular, each matrix alone (nan where singular),
    so that a matrix's answer never depends on the others in its batch."""
    with np.errstate(all="ignore"):
        try:
            return np.asarray(np.linalg.solve(op, rhs), dtype=np.float64)
        except np.linalg.LinAlgError:
            out = np.full(rhs.shape, np.nan)
            for k in range(op.shape[0]):
                try:
                    out[k] = np.linalg.solve(op[k], rhs[k])
                except np.linalg.LinAlgError:
                    pass
            return out


def lyap(F: Array, R: Array) -> Array:
    """X with F X + X F' = R for each F (N, k, k) and R (N, k, k) (symmetric; nan if singular)."""
    N, k, _ = F.shape
    eye = np.eye(k)
    op = (np.einsum("ij,nkl->nikjl", eye, F) + np.einsum("nij,kl->nikjl", F, eye)).reshape(
        N, k * k, k * k
    )
    X = _solve_each(op, R.transpose(0, 2, 1).reshape(N, k * k, 1))
    X = X.reshape(N, k, k).transpose(0, 2, 1)
    return np.where(np.isfinite(X), 0.5 * (X + X.transpose(0, 2, 1)), np.nan)


def decay_candidates(F: Array) -> Array:
    """P with F'P + PF = -I (identity where that fails): a Lyapunov candidate per matrix."""
    k = F.shape[1]
    P = lyap(F.transpose(0, 2, 1), -np.broadcast_to(np.eye(k), F.shape))
    bad = ~np.isfinite(P).all(axis=(1, 2))
    P[bad] = np.eye(k)
    return P


def _sym_inv_sqrt(P: Array) -> Array:
    """P^-1/2 of each symmetric positive definite P (nan where it is not)."""
    with np.errstate(all="ignore"):
        lam, V = np.linalg.eigh(np.where(np.isfinite(P), P, 0.0))
        ok = (lam[:, 0] > 1e-15 * np.abs(lam[:, -1])) & np.isfinite(P).all(axis=(1, 2))
        inv = np.where(ok[:, None], 1.0 / np.sqrt(np.where(lam > 0, lam, np.nan)), np.nan)
    return (V * inv[:, None, :]) @ V.transpose(0, 2, 1)


def verify_decay_family(fam: Family, P: Array, method: str = "") -> DecayBounds:
    """The tightest (M, beta) each P proves for every F of the family (stacks (N, n, n)).

    beta: the largest generalised eigenvalue lambda_max(F'P + PF, P) / 2 over the vertices,
    raised by a slack covering the rest and the rounding, then proven on the whole family
    (:class:`~qfi_opt.robust.family.AffineTest`): 2 beta P - F'P - PF > 0. The elementwise
    check :func:`qfi_opt.certify.verify_decay` of the hull is kept where it is better.
    """
    P = 0.5 * (P + P.transpose(0, 2, 1))
    N = P.shape[0]
    p_lo, p_hi = min_eig_lower(P), max_eig_upper(P)
    Pe4 = exact(P[:, None])

    def lin(E: Enclosure) -> Enclosure:
        return -(E.T @ Pe4 + Pe4 @ E).sym()

    test = AffineTest.prepare(fam, lin)
    S = _sym_inv_sqrt(P)[:, None]
    with np.errstate(all="ignore"):
        V = -test.vertex_matrices(np.zeros_like(P))
        beta0 = eigvalsh_nan(S @ V @ S)[..., -1].max(axis=1) / 2.0
        spread = test.rest + norm2_upper(Enclosure(0 * test.lin_center.rad, test.lin_center.rad))
        spread = spread + (
            norm2_upper(Enclosure(0 * test.lin_dirs.rad, test.lin_dirs.rad)) * fam.r[:, : fam.major]
        ).sum(axis=1)
        slack = (
            1e-9 * np.abs(beta0) + 1.5 * spread / (2.0 * np.where(p_lo > 0, p_lo, np.nan)) + 1e-300
        )
    beta = np.full(N, np.nan)
    todo = (p_lo > 0) & np.isfinite(beta0) & np.isfinite(slack)
    for _ in range(8):
        if not todo.any():
            break
        b = np.where(todo, beta0 + slack, 0.0)
        good = todo & test.holds(exact(P).scale(2.0 * b))
        beta[good] = b[good]
        todo &= ~good
        slack = np.where(todo, slack * 10.0, slack)
    with np.errstate(all="ignore"):
        M = np.maximum(np.sqrt(p_hi / p_lo) * UP, 1.0)
        verified = np.isfinite(beta) & (beta < 0) & (p_lo > 0) & np.isfinite(M)
    structured = DecayBounds(
        np.where(verified, M, np.inf),
        np.where(np.isfinite(beta), beta, np.inf),
        P,
        np.where(verified, 0.0, -np.inf),
        p_lo,
        verified,
        (method,) * N,
    )
    return structured.better(_hull_decay(fam.hull, P, method))


#: Entries up to which the elementwise check of a hull is run: beyond, products of its entries
#: and P's may overflow (LAPACK then fails on inf or nan); such pieces are not proven by it.
_HULL_MAX = 1e100


def _hull_decay(hull: Enclosure, P: Array, method: str) -> DecayBounds:
    """:func:`qfi_opt.certify.verify_decay` of the hull on the pieces where it and P are
    finite and of moderate size; unverified (M = inf) on the others (an enclosure that overflowed
    proves nothing)."""
    with np.errstate(all="ignore"):
        size = np.maximum(
            (np.abs(hull.mid) + hull.rad).max(axis=(1, 2)), np.abs(P).max(axis=(1, 2))
        )
    ok = np.isfinite(size) & (size < _HULL_MAX)
    N = P.shape[0]
    none = DecayBounds(
        np.full(N, np.inf),
        np.full(N, np.inf),
        np.where(np.isfinite(P), P, 0.0),
        np.full(N, -np.inf),
        np.zeros(N),
        np.zeros(N, dtype=bool),
        (method,) * N,
    )
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return none
    sub = Enclosure(hull.mid[idx], hull.rad[idx])
    return none.merge(idx, verify_decay(sub, P[idx], method))


def best_decay(fam: Family, candidates: Sequence[Array]) -> DecayBounds:
    """The verified candidate with the smallest M / |beta| for each matrix of the family."""
    best: DecayBounds | None = None
    for P in candidates:
        cand = verify_decay_family(fam, P)
        best = cand if best is None else best.better(cand)
    assert best is not None
    return best


@dataclass(frozen=True)
class Bounds:
    """Proven limsup ||x|| and ||e|| per piece by each route (inf where a route fails)."""

    x: dict[str, Array]
    e: dict[str, Array]
    #: Float estimates (not proven) of the centre car's own ellipsoid bounds: a floor the
    #: piece's proven bounds could approach when it is bisected.
    estimate_x: Array
    estimate_e: Array

    @property
    def state(self) -> Array:
        return np.min(np.stack(list(self.x.values())), axis=0)

    @property
    def error(self) -> Array:
        return np.min(np.stack(list(self.e.values())), axis=0)

    @property
    def tight(self) -> NDArray[np.bool_]:
        """Where both bounds come from the cascade or the ellipsoid (not the decay route
        alone, which is loose: a piece where it is all there is gets refined)."""
        x = np.minimum(self.x["cascade"], self.x["ellipsoid"])
        e = np.minimum(self.e["cascade"], self.e["ellipsoid"])
        return np.asarray(np.isfinite(x) & np.isfinite(e))


def eig_upper(S: Enclosure | Array) -> Array:
    """A proven upper bound on lambda_max of every symmetric matrix in S: the smaller of
    :func:`qfi_opt.verify.max_eig_upper` and Gershgorin's max_i (S_ii + sum_j!=i |S_ij|) (the
    latter also where the enclosure's radius dwarfs its midpoint)."""
    E = S if isinstance(S, Enclosure) else exact(S)
    E = E.sym()
    k = E.mid.shape[-1]
    u = 2.0**-53
    with np.errstate(all="ignore"):
        big = np.abs(E.mid) + E.rad
        diag = np.diagonal(E.mid, axis1=-2, axis2=-1)
        off = (
            big.sum(axis=-1)
            - np.diagonal(big, axis1=-2, axis2=-1)
            + np.diagonal(E.rad, axis1=-2, axis2=-1)
        )
        g = diag + np.abs(off) * (1.0 + (k + 4) * u)
        g = (g + np.abs(g) * 4 * u + 1e-300).max(axis=-1)
    g = np.where(np.isnan(g), np.inf, g)
    return np.minimum(max_eig_upper(E), g)


def _projection_lower(P: Array, rows: slice) -> Array:
    """A proven lower bound c > 0 on 1 / lambda_max((P^-1)[rows, rows]) (0 where none).

    (P^-1)_rr is the inverse of the Schur complement S of the other block, and lambda_min(S) >= c
    exactly when P - c E_rr >= 0 (E_rr the identity on ``rows``): c is the float estimate,
    lowered until that is proven.
    """
    N, k, _ = P.shape
    E = np.zeros((k, k))
    E[rows, rows] = np.eye(E[rows, rows].shape[0])
    with np.errstate(all="ignore"):
        inv = _each(np.linalg.inv, P, np.nan)
        c = 1.0 / eigvalsh_nan(inv[:, rows, rows])[:, -1]
    c = np.where(np.isfinite(c) & (c > 0), c, 0.0)
    out = np.zeros(N)
    todo = c > 0
    for shrink in (1e-9, 1e-6, 1e-3, 0.1, 0.5):
        if not todo.any():
            break
        cand = c * (1.0 - shrink)
        ok = todo & is_positive_definite(exact(P) - exact(cand[:, None, None] * E))
        out[ok], todo = cand[ok], todo & ~ok
    return out


def lyapunov_route(
    decay: DecayBounds, G1: Family, n: int, w_max: float, alpha: float
) -> tuple[Array, Array]:
    """(X, E) from the verified V = z'Pz with F'P + PF <= 2 beta P on the whole family.

    V' <= 2 beta V + 2 sqrt(V) ||P^1/2 (G1 w + G2 dw/dt)|| gives limsup sqrt(V) <= rho =
    (w_max sqrt(lambda_max(G1'P G1)) + alpha sqrt(lambda_max(P_ee))) / |beta| (G2 = [0; -I]),
    and ||x|| <= rho sqrt(lambda_max((P^-1)_xx)) (e alike). inf where the decay is not proven.
    """
    P = decay.P
    GPG = (G1.hull.T @ exact(P)) @ G1.hull
    g1 = np.sqrt(np.maximum(eig_upper(GPG), 0.0)) * UP
    g2 = np.sqrt(np.maximum(eig_upper(P[:, n:, n:]), 0.0)) * UP
    with np.errstate(all="ignore"):
        rho = (w_max * g1 * UP + alpha * g2) * UP / np.abs(decay.beta) * UP
        X = rho / np.sqrt(_projection_lower(P, slice(0, n))) * UP
        E = rho / np.sqrt(_projection_lower(P, slice(n, None))) * UP
    ok = decay.verified & (decay.beta < 0)
    return (
        np.where(ok & np.isfinite(X), X, np.inf),
        np.where(ok & np.isfinite(E), E, np.inf),
    )


def cascade_route(
    Z: Family,
    n: int,
    w_max: float,
    alpha: float,
    P_x: Sequence[Array],
    P_e: Sequence[Array],
) -> tuple[Array, Array]:
    """(X, E) of the small-gain cascade (module docstring) on the family of Z = [F | G1];
    P_x, P_e: extra candidate Lyapunov matrices of the blocks (stacks)."""
    nz = Z.center.mid.shape[1]
    xs, es, gs = slice(0, n), slice(n, nz), slice(nz, None)
    Fxx, Fee = Z.block(xs, xs), Z.block(es, es)
    cl = best_decay(Fxx, [decay_candidates(Fxx.center.mid), *P_x])
    ob = best_decay(Fee, [decay_candidates(Fee.center.mid), *P_e])
    g0, ge = cl.ratio * UP, ob.ratio * UP
    nxe, nex = norm_upper(Z.block(xs, es)), norm_upper(Z.block(es, xs))
    nD, nLD = norm_upper(Z.block(xs, gs)), norm_upper(Z.block(es, gs))
    with np.errstate(all="ignore"):
        a_x = g0 * nD * w_max * UP
        a_e = ge * (nLD * w_max * UP + alpha) * UP
        b, d = g0 * nxe * UP, ge * nex * UP
        den = (1.0 - b * d * UP) / UP
        X = (a_x + b * a_e) * UP**2 / den
        E = (a_e + d * a_x) * UP**2 / den
    ok = cl.verified & ob.verified & (den > 0) & np.isfinite(X) & np.isfinite(E)
    return np.where(ok, X, np.inf), np.where(ok, E, np.inf)


def _golden(value: Callable[[Array], Array], lo: Array, hi: Array, steps: int) -> Array:
    """The minimiser found by ``steps`` golden-section steps per instance on [lo, hi]."""
    a, b = hi - _GOLD * (hi - lo), lo + _GOLD * (hi - lo)
    fa, fb = value(a), value(b)
    for _ in range(steps):
        left = fa < fb
        hi, lo = np.where(left, b, hi), np.where(left, lo, a)
        new = np.where(left, hi - _GOLD * (hi - lo), lo + _GOLD * (hi - lo))
        fn = value(new)
        a, b, fa, fb = (
            np.where(left, new, b),
            np.where(left, a, new),
            np.where(left, fn, fb),
            np.where(left, fa, fn),
        )
    return np.where(fa < fb, a, b)


class _Ellipsoid:
    """The two-input ellipsoid's Q = Q1 / s + Q2 / (1 - s) at rate lam, for a stack."""

    def __init__(self, F: Array, G1: Array, G2: Array, rows: slice):
        self.F, self.G1, self.rows = F, G1, rows
        self.R1 = G1 @ G1.transpose(0, 2, 1)
        self.R2 = np.broadcast_to(G2 @ G2.T, F.shape)
        self.eye = np.broadcast_to(np.eye(F.shape[1]), F.shape)

    def parts(self, lam: Array) -> tuple[Array, Array, Array]:
        Fl = self.F + 0.5 * lam[:, None, None] * self.eye
        li = 1.0 / lam[:, None, None]
        return lyap(Fl, -self.R1 * li), lyap(Fl, -self.R2 * li), lyap(Fl, -self.eye * li)

    def size(self, Q: Array) -> Array:
        """lambda_max of Q's block ``rows`` (inf where Q is not positive definite)."""
        r = self.rows
        with np.errstate(invalid="ignore"):
            good = np.asarray(np.isfinite(Q).all(axis=(1, 2)))
            Qf = np.where(np.asarray(good)[:, None, None], Q, 0.0)
            pd = eigvalsh_nan(Qf)[:, 0] > 0
            top = eigvalsh_nan(Qf[:, r, r])[:, -1]
        return np.where(good & pd, top, np.inf)

    def best_s(self, Q1: Array, Q2: Array) -> tuple[Array, Array]:
        """(t, value): the share s = 1 / (1 + e^-t) minimising the bound, for each instance."""
        N = Q1.shape[0]

        def value(t: Array) -> Array:
            s = 1.0 / (1.0 + np.exp(-t))
            return self.size(Q1 / s[:, None, None] + Q2 / (1.0 - s[:, None, None]))

        t = _golden(value, np.full(N, -_LOGIT), np.full(N, _LOGIT), _S_STEPS)
        return t, value(t)

    def search(self, rate: Array) -> tuple[Array, Array, Array]:
        """(lam, s, value) with the smallest bound found: lam on a log grid, then golden steps;
        ``value`` is that bound (a float estimate, not proven)."""
        N = rate.size
        best_v, best_g = np.full(N, np.inf), np.full(N, np.nan)

        def value(g: Array) -> Array:
            Q1, Q2, _ = self.parts(rate * np.exp(g))
            _, val = self.best_s(Q1, Q2)
            better = val < best_v
            best_v[better], best_g[better] = val[better], g[better]
            return val

        vals = np.array([value(np.full(N, g)) for g in _LAM_GRID])
        k = np.argmin(vals, axis=0)
        lo = np.where(k > 0, _LAM_GRID[np.maximum(k - 1, 0)], math.log(0.005))
        hi = np.where(
            k + 1 < _LAM_GRID.size,
            _LAM_GRID[np.minimum(k + 1, _LAM_GRID.size - 1)],
            math.log(1.999),
        )
        _golden(value, lo, hi, _LAM_STEPS)
        lam = rate * np.exp(np.where(np.isfinite(best_g), best_g, 0.0))
        Q1, Q2, _ = self.parts(lam)
        t, size = self.best_s(Q1, Q2)
        return lam, 1.0 / (1.0 + np.exp(-t)), np.sqrt(np.maximum(size, 0.0))


def _ellipsoid_test(Z: Family, Q: Array, w_max: float) -> AffineTest:
    """-[[F Q + Q F', w_max G1, 0], [., 0, 0], [0, 0, 0]] as an affine test on Z = [F | G1]."""
    nz = Q.shape[1]
    Qe4 = exact(Q[:, None])

    def lin(E: Enclosure) -> Enclosure:
        F = Enclosure(E.mid[..., :nz], E.rad[..., :nz])
        G = Enclosure(E.mid[..., nz:], E.rad[..., nz:]).scale(w_max)
        FQ = F @ Qe4
        top = FQ + FQ.T
        nw = G.mid.shape[-1]
        size = nz + 2 * nw
        mid = np.zeros((*E.mid.shape[:-2], size, size))
        rad = np.zeros_like(mid)
        mid[..., :nz, :nz], rad[..., :nz, :nz] = top.mid, top.rad
        mid[..., :nz, nz : nz + nw], rad[..., :nz, nz : nz + nw] = G.mid, G.rad
        GT = G.T
        mid[..., nz : nz + nw, :nz], rad[..., nz : nz + nw, :nz] = GT.mid, GT.rad
        return Enclosure(-mid, rad)

    return AffineTest.prepare(Z, lin)


def _ellipsoid_const(Q: Array, G2: Array, lam: Array, s: Array) -> Enclosure:
    """-[[lam Q, 0, G2], [0, -mu1 I, 0], [G2', 0, -mu2 I]], mu1 = s lam, mu2 = (1 - s) lam."""
    N, nz, _ = Q.shape
    nw = G2.shape[1]
    size = nz + 2 * nw
    lQ = exact(Q).scale(lam)
    mid, rad = np.zeros((N, size, size)), np.zeros((N, size, size))
    mid[:, :nz, :nz], rad[:, :nz, :nz] = lQ.mid, lQ.rad
    mid[:, :nz, nz + nw :], mid[:, nz + nw :, :nz] = G2, G2.T
    eye = np.eye(nw)
    mu1, mu2 = s * lam, (1.0 - s) * lam
    mid[:, nz : nz + nw, nz : nz + nw] = -mu1[:, None, None] * eye
    mid[:, nz + nw :, nz + nw :] = -mu2[:, None, None] * eye
    # the products s lam and (1 - s) lam are rounded: a relative radius covers them
    rad[:, nz:, nz:] = 4.0 * 2.0**-53 * np.abs(mid[:, nz:, nz:])
    return Enclosure(-mid, rad)


def _verify_ellipsoid(
    Z: Family, ell: _Ellipsoid, G2: Array, lam: Array, w_max: float, rows: slice
) -> Array:
    """The proven bound of the best Q at rate lam (its best share s), with growing strictness
    margins until it verifies on the family (inf where none does)."""
    out = np.full(lam.size, np.inf)
    Q1, Q2, Qe = ell.parts(lam)
    t, _ = ell.best_s(Q1, Q2)
    s = 1.0 / (1.0 + np.exp(-t))
    Q0 = Q1 / s[:, None, None] + Q2 / (1.0 - s[:, None, None])
    scale = np.abs(ell.R1 / s[:, None, None] + ell.R2 / (1.0 - s[:, None, None])).max(axis=(1, 2))
    todo = np.isfinite(Q0).all(axis=(1, 2)) & np.isfinite(lam)
    for eps in _EPS:
        k = np.flatnonzero(todo)
        if k.size == 0:
            break
        Q = Q0[k] + (eps * np.maximum(scale[k], 1e-300))[:, None, None] * Qe[k]
        Q = np.where(np.isfinite(Q), Q, 0.0)
        test = _ellipsoid_test(Z.take(k), Q, w_max)
        ok = test.holds(_ellipsoid_const(Q, G2, lam[k], s[k])) & (min_eig_lower(Q) > 0)
        bound = np.sqrt(np.maximum(eig_upper(Q[:, rows, rows]), 0.0)) * UP
        out[k[ok]] = bound[ok]
        todo[k[ok]] = False
    return out


def _vertex_ellipsoids(
    Z: Family, n: int, w_max: float, alpha: float, rows: slice, lam: Array, s: Array
) -> Array:
    """The bound of the smallest ellipsoid common to the vertices of each piece's family (an
    SDP per piece, :func:`qfi_opt.lmi.vertex_ellipsoid_lmi`), verified on the whole family; the
    LMI's strictness is raised to twice the family's second-order rest until it verifies."""
    nz = Z.center.mid.shape[1]
    nw = Z.center.mid.shape[2] - nz
    out = np.full(Z.size, np.inf)
    verts = Z.vertices(VERTEX_LMI_DIMS)
    F, G1 = verts[..., :nz], verts[..., nz:] * w_max
    G2 = alpha * np.vstack([np.zeros((n, nw)), -np.eye(nw)])
    absc = abscissa_nan(F).max(axis=1)
    todo = np.isfinite(verts).all(axis=(1, 2, 3)) & (absc < 0)
    lam = np.where(todo, np.minimum(lam, -absc), 1.0)
    delta = 1e-7 * np.maximum(1.0, np.abs(F).max(axis=(1, 2, 3)))
    for _ in range(_VERTEX_ROUNDS):
        k = np.flatnonzero(todo)
        if k.size == 0:
            break
        res = lmi.vertex_ellipsoid_lmi(
            F[k], G1[k], G2, lam[k], s[k], delta[k], n, error=rows.start == n
        )
        solved = np.asarray(res.ok)
        todo[k[~solved]] = False
        k, Q = k[solved], res.values["Q"][solved]
        if k.size == 0:
            break
        Q = 0.5 * (Q + Q.transpose(0, 2, 1))
        test = _ellipsoid_test(Z.take(k), Q, w_max)
        ok = test.holds(_ellipsoid_const(Q, G2, lam[k], s[k])) & (min_eig_lower(Q) > 0)
        bound = np.sqrt(np.maximum(eig_upper(Q[:, rows, rows]), 0.0)) * UP
        out[k[ok]] = bound[ok]
        todo[k[ok]] = False
        delta[k] = 2.0 * np.where(np.isfinite(test.rest), test.rest, np.inf) + delta[k]
        todo &= np.isfinite(delta)
    return out


def ellipsoid_route(
    Z: Family,
    n: int,
    w_max: float,
    alpha: float,
    rows: slice,
    exhaustive: NDArray[np.bool_] | None = None,
) -> tuple[Array, Array]:
    """Proven limsup ||z[rows]|| by the two-input invariant ellipsoid (inf where not proven),
    and the float estimate of the bound of the best ellipsoid of the centre's car alone (not
    proven: what refining the piece could approach; nan where there is none).

    lam and s are searched at the centre; the best Q is verified on the family, and where it
    fails, Q at smaller rates (more robust, larger); where those fail too and the piece is
    ``exhaustive`` (it will not be bisected further; default all), the ellipsoid common to the
    family's vertices (an SDP per piece).
    """
    N, nz = Z.size, Z.center.mid.shape[1]
    nw = Z.center.mid.shape[2] - nz
    out, estimate = np.full(N, np.inf), np.full(N, np.nan)
    F0, G0 = Z.center.mid[:, :, :nz], Z.center.mid[:, :, nz:]
    with np.errstate(all="ignore"):
        absc = abscissa_nan(F0)
    idx = np.flatnonzero((absc < 0) & np.isfinite(Z.center.mid).all(axis=(1, 2)))
    if idx.size == 0:
        return out, estimate
    G2 = alpha * np.vstack([np.zeros((n, nw)), -np.eye(nw)])
    ell = _Ellipsoid(F0[idx], G0[idx] * w_max, G2, rows)
    lam, _, estimate[idx] = ell.search(-absc[idx])
    Zk = Z.take(idx)
    for factor in _LAM_FALLBACK:
        k = np.flatnonzero(~np.isfinite(out[idx]))
        if k.size == 0:
            break
        sub = _Ellipsoid(ell.F[k], ell.G1[k], G2, rows)
        out[idx[k]] = _verify_ellipsoid(Zk.take(k), sub, G2, lam[k] * factor, w_max, rows)
    last = np.ones(N, dtype=bool) if exhaustive is None else exhaustive
    k = np.flatnonzero(~np.isfinite(out[idx]) & Zk.valid & last[idx])
    if k.size:
        t, _ = ell.best_s(*ell.parts(lam)[:2])
        s = (1.0 / (1.0 + np.exp(-t)))[k]
        out[idx[k]] = _vertex_ellipsoids(Zk.take(k), n, w_max, alpha, rows, lam[k], s)
    return out, estimate


def all_bounds(
    Z: Family,
    decay: DecayBounds,
    n: int,
    w_max: float,
    alpha: float,
    P_x: Sequence[Array] = (),
    P_e: Sequence[Array] = (),
    exhaustive: NDArray[np.bool_] | None = None,
) -> Bounds:
    """Every route's bounds on every piece of the family of Z = [F | G1] (F already proven
    Hurwitz by ``decay``); ``exhaustive``: the pieces that will not be bisected further (the
    costly vertex ellipsoids are tried on those only; default all)."""
    nz = Z.center.mid.shape[1]
    zx, ze = lyapunov_route(decay, Z.block(slice(None), slice(nz, None)), n, w_max, alpha)
    X, E = cascade_route(Z, n, w_max, alpha, P_x, P_e)
    ex, est_x = ellipsoid_route(Z, n, w_max, alpha, slice(0, n), exhaustive)
    ee, est_e = ellipsoid_route(Z, n, w_max, alpha, slice(n, None), exhaustive)
    return Bounds(
        {"lyapunov": zx, "cascade": X, "ellipsoid": ex},
        {"lyapunov": ze, "cascade": E, "ellipsoid": ee},
        est_x,
        est_e,
    )
