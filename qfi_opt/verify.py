"""Rigorous float64 checks of the matrix inequalities behind every certificate.

Nothing a solver returns is trusted. A certificate's matrices (P, gains) are treated as exact
binary numbers; everything derived from them (products such as -L Bw or F'P + PF) is carried as
an :class:`Enclosure` (midpoint and elementwise radius) that provably contains the exact result
in spite of rounding. Positive definiteness is then proven by a floating-point Cholesky
factorisation of a shifted midpoint, with the shift covering the factorisation's rounding error
(Rump, "Verification of positive definiteness", BIT 46, 2006; Demmel's bound |R'R - T| <=
gamma_{n+1} |R'| |R|) and the radius of the enclosure (Weyl's inequality).

Every function works on one matrix or on a stack (..., n, n) and returns per-matrix answers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "TINY",
    "UP",
    "Enclosure",
    "U",
    "exact",
    "is_positive_definite",
    "max_eig_upper",
    "min_eig_lower",
    "norm2_upper",
]

Array = NDArray[np.float64]

U = 2.0**-53  # unit roundoff of float64
TINY = 1e-290  # covers underflow in the error terms
# 1 + 8u: a positive float result (itself rounded to nearest, <= u off) times UP (rounded to
# nearest again) lies above the exact value as long as fewer than ~7 roundings of u are owed
UP = 1.0 + 2.0**-50


def gamma(k: int) -> float:
    """gamma_k = k u / (1 - k u), the usual bound on k rounding errors."""
    return k * U / (1.0 - k * U)


def _up(x: Array, k: int = 4) -> Array:
    """Inflate a nonnegative error bound computed in floats so it stays an upper bound."""
    return x * (1.0 + gamma(k)) + TINY


@dataclass(frozen=True)
class Enclosure:
    """A matrix known to lie in [mid - rad, mid + rad] elementwise.

    Arithmetic on enclosures returns enclosures that contain every exact result.
    """

    mid: Array
    rad: Array

    # numpy must defer to the reflected methods: ``ndarray @ Enclosure`` -> __rmatmul__
    __array_ufunc__ = None

    @property
    def T(self) -> Enclosure:
        return Enclosure(np.swapaxes(self.mid, -1, -2), np.swapaxes(self.rad, -1, -2))

    def __neg__(self) -> Enclosure:
        return Enclosure(-self.mid, self.rad)

    def __add__(self, other: Enclosure | ArrayLike) -> Enclosure:
        o = _enc(other)
        c = self.mid + o.mid
        return Enclosure(c, _up(self.rad + o.rad + U * np.abs(c)))

    def __sub__(self, other: Enclosure | ArrayLike) -> Enclosure:
        return self + (-_enc(other))

    def __matmul__(self, other: Enclosure | ArrayLike) -> Enclosure:
        o = _enc(other)
        k = self.mid.shape[-1]
        with np.errstate(over="ignore", invalid="ignore"):  # inf/nan radii mean "unknown"
            c = self.mid @ o.mid
            am, bm = np.abs(self.mid), np.abs(o.mid)
            err = gamma(k + 2) * (am @ bm) + am @ o.rad + self.rad @ (bm + o.rad)
        return Enclosure(c, np.where(np.isnan(err), np.inf, _up(err, k + 4)))

    def __rmatmul__(self, other: ArrayLike) -> Enclosure:
        return _enc(other) @ self

    def scale(self, s: float | Array) -> Enclosure:
        """s times the enclosure, for a float s (or an array of floats broadcast as (..., 1, 1))."""
        s_arr = np.asarray(s, dtype=np.float64)
        if s_arr.ndim:
            s_arr = s_arr[..., None, None]
        c = s_arr * self.mid
        return Enclosure(c, _up(np.abs(s_arr) * self.rad + U * np.abs(c)))

    def sym(self) -> Enclosure:
        """The symmetric part; contains X itself whenever X is symmetric and inside the enclosure."""
        c = 0.5 * (self.mid + np.swapaxes(self.mid, -1, -2))
        r = 0.5 * (self.rad + np.swapaxes(self.rad, -1, -2)) + U * np.abs(c)
        return Enclosure(c, _up(r))


def exact(a: ArrayLike) -> Enclosure:
    """The enclosure of a float matrix taken as exact."""
    arr = np.asarray(a, dtype=np.float64)
    return Enclosure(arr, np.zeros_like(arr))


def _enc(a: Enclosure | ArrayLike) -> Enclosure:
    return a if isinstance(a, Enclosure) else exact(a)


def _cholesky_succeeds(T: Array) -> NDArray[np.bool_]:
    """Run the textbook Cholesky factorisation on each matrix of the stack; True where it completes.

    Written out (rather than LAPACK) so that each matrix of a stack gets its own answer and the
    error analysis (Demmel: R'R = T + dT, |dT| <= gamma_{n+1} |R'||R|) is that of a known
    algorithm.
    """
    T = np.array(T, dtype=np.float64, copy=True)
    n = T.shape[-1]
    ok = np.ones(T.shape[:-2], dtype=bool)
    R = np.zeros_like(T)
    for j in range(n):
        d = T[..., j, j] - np.einsum("...k,...k->...", R[..., :j, j], R[..., :j, j])
        good = d > 0.0
        ok &= good
        rjj = np.sqrt(np.where(good, d, 1.0))
        R[..., j, j] = rjj
        if j + 1 < n:
            s = T[..., j, j + 1 :] - np.einsum(
                "...k,...kl->...l", R[..., :j, j], R[..., :j, j + 1 :]
            )
            R[..., j, j + 1 :] = s / rjj[..., None]
    return ok


def _certifies_above(M: Array, sigma: Array) -> NDArray[np.bool_]:
    """True only where the float symmetric matrix M has lambda_min(M) > sigma (exactly).

    Cholesky of fl(M - d I) with d = sigma + c succeeding proves lambda_min(M) >= d - ||dT||;
    c bounds ||dT|| <= gamma_{n+1}/(1 - gamma_{n+1}) tr(T) plus the rounding of the shift.
    """
    n = M.shape[-1]
    diag = np.abs(np.diagonal(M, axis1=-2, axis2=-1)).sum(axis=-1)
    c = 2.0 * gamma(n + 3) * (diag + n * np.abs(sigma)) + 2.0 * U * np.abs(sigma) + n * TINY
    d = sigma + c
    T = M - d[..., None, None] * np.eye(n)
    return _cholesky_succeeds(T) & np.isfinite(d)


def _split(S: Enclosure | ArrayLike) -> tuple[Array, Array]:
    """Symmetric midpoint and an upper bound on ||X - mid||_2 for every symmetric X in S."""
    e = _enc(S).sym()
    with np.errstate(over="ignore", invalid="ignore"):
        r = np.sqrt(np.square(e.rad).sum(axis=(-2, -1)))
    n = e.mid.shape[-1]  # the Frobenius sum has n^2 roundings
    return e.mid, np.where(np.isnan(r), np.inf, _up(r, n * n + 8))


def is_positive_definite(
    S: Enclosure | ArrayLike, margin: float | ArrayLike = 0.0
) -> NDArray[np.bool_]:
    """True only where every symmetric matrix in S has lambda_min > margin (proven)."""
    mid, r = _split(S)
    sigma = np.broadcast_to(np.asarray(margin, dtype=np.float64), r.shape) + r
    return _certifies_above(mid, sigma)


def min_eig_lower(S: Enclosure | ArrayLike) -> Array:
    """A proven lower bound on lambda_min of every symmetric matrix in S (-inf if none found)."""
    mid, r = _split(S)
    n = mid.shape[-1]
    # a matrix with a non-finite entry has no bound (and must not stop LAPACK on the others)
    todo = np.isfinite(mid).all(axis=(-2, -1)) & np.isfinite(r)
    lam = np.linalg.eigvalsh(np.where(todo[..., None, None], mid, 0.0))[..., 0]
    scale = np.abs(np.diagonal(mid, axis1=-2, axis2=-1)).sum(axis=-1) + n * (np.abs(lam) + r)
    out = np.full(lam.shape, -np.inf)
    gap = 8.0 * gamma(n + 3) * np.where(todo, scale, 0.0) + 1e-300
    for _ in range(12):
        sigma = lam - gap - r
        ok = todo & _certifies_above(mid, sigma + r)
        out = np.where(ok, sigma, out)
        todo &= ~ok
        if not todo.any():
            break
        gap = gap * 16.0
    return out


def max_eig_upper(S: Enclosure | ArrayLike) -> Array:
    """A proven upper bound on lambda_max of every symmetric matrix in S (+inf if none found)."""
    return -min_eig_lower(-_enc(S))


def norm2_upper(S: Enclosure | ArrayLike) -> Array:
    """A proven upper bound on the spectral norm of every matrix in S (by the Frobenius norm).

    The entries are scaled by their largest magnitude s before squaring (||S||_F = s ||S / s||_F),
    so that squares of tiny entries (below ~1e-154) do not underflow to 0; the scaling's roundings
    are in the inflation.
    """
    e = _enc(S)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        big = np.abs(e.mid) + e.rad
        s = big.max(axis=(-2, -1), keepdims=True, initial=0.0)
        scaled = np.where(s > 0, big / np.where(s > 0, s, 1.0), 0.0)
        frob = np.sqrt(np.square(scaled).sum(axis=(-2, -1))) * s[..., 0, 0]
        out = _up(frob, 2 * big.shape[-1] * big.shape[-2] + 8)
    return np.where(np.isnan(out), np.inf, out)
