"""Lyapunov equations A X + X A' = C for stacks of matrices, in float64 (candidates only).

The solutions are candidates for certificates (Lyapunov matrices of the decay bound of Theorem 1,
the invariant ellipsoid of (15)); nothing here is trusted: every candidate is verified from the
matrices with margins (:mod:`qfi_opt.verify`). Two methods, chosen by the size n:

* n <= ``KRON_MAX``: one batched solve of the Kronecker form (I kron A + A kron I) vec X = vec C
  over the whole stack (fast for many small matrices; (n^2)^2 memory per matrix);
* larger n: Bartels-Stewart per matrix (:func:`scipy.linalg.solve_continuous_lyapunov`: a real
  Schur form and a triangular Sylvester solve), O(n^3) time and O(n^2) memory, so n in the
  hundreds fits where the Kronecker form (n^4 entries) would not.

A matrix whose equation is singular (eigenvalues with lambda_i + lambda_j = 0) or has a
non-finite entry gets NaN.
"""

from __future__ import annotations

import warnings

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

__all__ = ["KRON_MAX", "solve_lyapunov"]

Array = NDArray[np.float64]

#: Largest n solved by the batched Kronecker form; above it, Bartels-Stewart per matrix.
KRON_MAX = 6


def solve_lyapunov(A: Array, C: Array) -> Array:
    """X with A_k X_k + X_k A_k' = C_k for each k, symmetrised (C symmetric); NaN where singular.

    A : (N, n, n) array; C : (N, n, n) or (n, n) array (shared by the stack).
    """
    A = np.asarray(A, dtype=np.float64)
    N, n, _ = A.shape
    C = np.broadcast_to(np.asarray(C, dtype=np.float64), (N, n, n))
    X = np.full((N, n, n), np.nan)
    good = np.isfinite(A).all(axis=(1, 2)) & np.isfinite(C).all(axis=(1, 2))
    idx = np.flatnonzero(good)
    if idx.size == 0:
        return X
    if n <= KRON_MAX:
        X[idx] = _kronecker(A[idx], C[idx])
    else:
        for k in idx:
            X[k] = _bartels_stewart(A[k], C[k])
    with np.errstate(invalid="ignore"):
        X = 0.5 * (X + X.transpose(0, 2, 1))
    return np.where(np.isfinite(X).all(axis=(1, 2))[:, None, None], X, np.nan)


def _kronecker(A: Array, C: Array) -> Array:
    """The batched Kronecker solve; per matrix (NaN where singular) if the batch is singular."""
    N, n, _ = A.shape
    eye = np.eye(n)
    # column-major vec: (I kron A + A kron I) vec(X) = vec(C)
    op = (np.einsum("ij,nkl->nikjl", eye, A) + np.einsum("nij,kl->nikjl", A, eye)).reshape(
        N, n * n, n * n
    )
    rhs = C.transpose(0, 2, 1).reshape(N, n * n, 1)
    with np.errstate(all="ignore"):
        try:
            x = np.linalg.solve(op, rhs)
        except np.linalg.LinAlgError:
            x = np.full((N, n * n, 1), np.nan)
            for k in range(N):
                try:
                    x[k] = np.linalg.solve(op[k], rhs[k])
                except np.linalg.LinAlgError:
                    continue
    return x.reshape(N, n, n).transpose(0, 2, 1)


def _bartels_stewart(A: Array, C: Array) -> Array:
    """One matrix by scipy's Bartels-Stewart solver; NaN where it fails or the result overflows."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # near-singular: scipy perturbs A
        try:
            X = scipy.linalg.solve_continuous_lyapunov(A, C)
        except (ValueError, np.linalg.LinAlgError, scipy.linalg.LinAlgError):
            return np.full(A.shape, np.nan)
    return np.asarray(X, dtype=np.float64) if np.isfinite(X).all() else np.full(A.shape, np.nan)
