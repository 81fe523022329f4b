"""The rigorous L1 bound int_0^inf ||C exp(A s) G|| ds without wrapping (Theorem 2(b), eq. (15)).

The upper Riemann sum of :func:`qfi_opt.certify.l1_gains` needs exp(A k h) for k = 0 .. N.
Multiplying interval enclosures step by step lets their radii grow like || |exp(A h)| ||^k (the
wrapping effect): for a non-normal A, whose exp(A h) has a norm above 1 although exp(A t)
decays, they grow past the value itself (1e128 and inf have been seen). Here the powers are
carried as float matrices Phi_k with ONE error radius eps_k in the norm of the verified
Lyapunov matrix P of A (A'P + PA <= 2 beta P, :func:`qfi_opt.certify.verify_decay`):

    ||X||_P = ||P^{1/2} X P^{-1/2}||_2,   ||exp(A h)||_P <= e^{beta h} < 1,
    ||X||_P <= kappa ||X||_2,   ||X||_2 <= kappa ||X||_P,   kappa = sqrt(cond P) <= M.

With Phi_{k+1} = fl(Phi_k E~) (E~ the midpoint of the Taylor enclosure of exp(A h), Delta =
exp(A h) - E~ inside its radius, rho_k the rounding of the product) the error
e_k = exp(A k h) - Phi_k obeys e_{k+1} = e_k exp(A h) + Phi_k Delta - rho_k, so

    eps_{k+1} <= e^{beta h} eps_k + M (||Phi_k||_2 ||Delta||_2 + ||rho_k||_2):

a contraction, so the radius stays at the level of the rounding errors whatever the number of
steps. P is never factorised or inverted: only the norm equivalence above is used.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from .verify import TINY, Enclosure, U, exact, max_eig_upper, norm2_upper

__all__ = ["l1_riemann_lyapunov", "spectral_norm_upper"]

Array = NDArray[np.float64]

_UP = 1.0 + 2.0**-50


def spectral_norm_upper(X: Enclosure) -> Array:
    """A proven upper bound on ||Y||_2 for every Y in X (stacks (..., p, q)).

    ||Y||_2 <= ||mid||_2 + ||Y - mid||_F, with ||mid||_2 = sqrt(lambda_max(mid' mid)) proven by
    :func:`qfi_opt.verify.max_eig_upper` on the enclosure of mid' mid; the Frobenius bound of
    :func:`qfi_opt.verify.norm2_upper` where that is smaller (always for a row or a column).
    """
    fro = norm2_upper(X)
    if min(X.mid.shape[-2:]) == 1:
        return fro
    mid = exact(X.mid)
    gram = mid.T @ mid if X.mid.shape[-1] <= X.mid.shape[-2] else mid @ mid.T
    with np.errstate(invalid="ignore", over="ignore"):
        lam = max_eig_upper(gram)
        spec = np.sqrt(np.maximum(lam, 0.0)) * _UP + norm2_upper(Enclosure(0.0 * X.rad, X.rad))
    spec = np.where(np.isfinite(spec), spec * _UP + TINY, np.inf)
    return np.minimum(fro, spec)


def l1_riemann_lyapunov(
    E: Enclosure,
    hull: Enclosure,
    C: Array,
    G: Array,
    M: Array,
    beta: Array,
    h: Array,
    steps: int,
) -> Array:
    """Proven upper bounds on int_0^inf ||C exp(A s) G|| ds for each A of a stack.

    ``E`` encloses exp(A h) and ``hull`` exp(A tau) for every tau in [0, h] (for every A of the
    enclosure the decay certificate was proven for); (M, beta) a proven decay certificate of A
    (beta < 0, M >= sqrt(cond P) of its Lyapunov matrix P); ``steps`` steps of length h cover
    [0, T]. On [k h, (k+1) h] the integrand is C Phi_k X G + C e_k X G with X in ``hull``, so it
    is at most ||C Phi_k hull G|| + ||C|| M eps_k ||hull|| ||G|| (the module's recursion for
    eps_k); beyond T = steps h at most ||C|| M / |beta| (||Phi_N G|| + M eps_N ||G||).
    inf where a figure is not finite.
    """
    N, n, _ = E.mid.shape
    Et = E.mid
    with np.errstate(all="ignore"):
        delta = norm2_upper(Enclosure(np.zeros_like(E.rad), E.rad))
        contract = np.exp(beta * h) * _UP  # ||exp(A h)||_P <= e^{beta h}
        n_hull = norm2_upper(hull)
    nC, nG = float(norm2_upper(C)), float(norm2_upper(G))
    Ce, Ge = exact(C), exact(G)
    Phi = np.broadcast_to(np.eye(n), (N, n, n)).copy()
    eps = np.zeros(N)
    pieces = []
    extra = np.zeros(N)
    for _ in range(steps):
        pieces.append(Ce @ exact(Phi) @ hull @ Ge)
        with np.errstate(all="ignore"):
            extra = extra + h * (nC * M * eps * n_hull * nG) * _UP
        prod = exact(Phi) @ exact(Et)
        with np.errstate(all="ignore"):
            rho = norm2_upper(Enclosure(np.zeros_like(prod.rad), prod.rad))
            eps = (contract * eps + M * (norm2_upper(Phi) * delta + rho) * _UP) * _UP + TINY
        Phi = prod.mid
    mid = np.stack([p.mid for p in pieces], axis=1)
    rad = np.stack([p.rad for p in pieces], axis=1)
    norms = spectral_norm_upper(Enclosure(mid, rad))  # (N, steps)
    with np.errstate(all="ignore"):
        total = (h[:, None] * norms * _UP).sum(axis=1) * (1.0 + steps * U * 2) + extra
        end = norm2_upper(exact(Phi) @ Ge) + M * eps * nG
        tail = nC * M / np.abs(beta) * end * _UP
        res = (total + tail) * (1 + 1e-12)
    return np.where(np.isfinite(res) & (res >= 0), res, math.inf)
