"""The decay-rate LMI of a mid-size matrix with its Clarabel data assembled directly (no cvxpy).

For fixed beta: P >= I, P <= t I, F'P + PF - 2 beta P << -delta I, minimise t (the LMI of
:func:`qfi_opt.lmi.decay_lmi`; sqrt(t) bounds sqrt(cond P), Theorem 1's M). Compiling the
parametrised cvxpy problem of an n x n matrix costs about as much as a solve at n = 20 (its
parameter F has n^2 entries); here the data are written down at once: the unknowns are the
entries p_ij (i <= j, stacked by columns) of P and t, and each constraint is one Clarabel
PSD-triangle cone of size n (rows: the upper triangle by columns, off-diagonals times sqrt(2);
s = b - A x). Only a candidate comes back: the caller verifies P (:mod:`qfi_opt.verify`).
"""

from __future__ import annotations

import math

import clarabel
import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from . import sdp
from .sdp import BatchResult

__all__ = ["decay_lmi_direct"]

Array = NDArray[np.float64]


def _triangle(n: int) -> tuple[NDArray[np.intp], NDArray[np.intp], Array]:
    """Row and column of each upper-triangle entry (by columns) and its svec weight."""
    j, i = np.divmod(np.arange(n * n), n)
    keep = i <= j
    i, j = i[keep], j[keep]
    return i, j, np.where(i == j, 1.0, math.sqrt(2.0))


def _decay_data(F: Array, beta: float, delta: float) -> tuple[Array, sp.csc_matrix, Array]:
    """q, A, b of the decay LMI of one n x n F (3 PSD-triangle cones of size n)."""
    n = F.shape[0]
    i, j, w = _triangle(n)
    nv = i.size
    Fb = F - beta * np.eye(n)
    # basis of symmetric P: E_k = e_i e_j' + e_j e_i' (i < j) or e_i e_i'; F_b'E_k + E_k F_b
    FtE = np.zeros((nv, n, n))
    k = np.arange(nv)
    FtE[k, :, j] += Fb[i, :]
    off = i != j
    FtE[k[off], :, i[off]] += Fb[j[off], :]
    G = FtE + FtE.transpose(0, 2, 1)
    svec_G = G[:, i, j] * w  # (nv, nv): column k of the operator
    svec_I = np.where(i == j, 1.0, 0.0)
    J = sp.diags(w)  # svec(P) = J x_P
    zero = sp.csc_matrix((nv, 1))
    e = sp.csc_matrix(svec_I[:, None])
    A = sp.vstack(
        [
            sp.hstack([-J, zero]),  # s = svec(P - I)
            sp.hstack([J, -e]),  # s = svec(t I - P)
            sp.hstack([sp.csc_matrix(svec_G.T), zero]),  # s = svec(-(F_b'P + P F_b) - delta I)
        ]
    ).tocsc()
    b = np.concatenate([-svec_I, np.zeros(nv), -delta * svec_I])
    q = np.zeros(nv + 1)
    q[-1] = 1.0
    return q, A, b


def decay_lmi_direct(F: Array, beta: Array, delta: Array) -> BatchResult:
    """The decay LMI for each F (N, n, n) at its beta and delta (N,), one Clarabel solve each
    with ``sdp.SEARCH_SETTINGS``; values "P" (N, n, n) and "t" (N,) as :func:`qfi_opt.lmi.decay_lmi`."""
    N, n, _ = F.shape
    i, j, _ = _triangle(n)
    P = np.full((N, n, n), np.nan)
    t = np.full(N, np.nan)
    status: list[str] = []
    iters, time = 0, 0.0
    token = sdp._OVERRIDES.set(sdp.SEARCH_SETTINGS)
    try:
        for m in range(N):
            q, A, b = _decay_data(F[m], float(beta[m]), float(delta[m]))
            sol = sdp.run_clarabel(q, A, b, [clarabel.PSDTriangleConeT(n)] * 3)
            x = np.asarray(sol.x, dtype=np.float64)
            Pm = np.zeros((n, n))
            Pm[i, j] = x[:-1]
            Pm[j, i] = x[:-1]
            P[m], t[m] = Pm, x[-1]
            status.append(str(sol.status))
            iters += int(sol.iterations)
            time += float(sol.solve_time)
    finally:
        sdp._OVERRIDES.reset(token)
    return BatchResult(status, {"P": P, "t": t}, iters, time)
