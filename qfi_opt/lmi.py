"""The LMIs of the design and the certificate, formulated in cvxpy and solved by Clarabel.

Each LMI is one small cvxpy problem with its data as ``Parameter`` objects (DPP), built once per
matrix size and solved for a whole stack of data by :class:`qfi_opt.sdp.BatchSDP` (one
block-diagonal Clarabel problem; one instance is a stack of one). cvxpy objects never leave this
module: callers get numpy arrays and per-instance statuses back, and must verify the answers
(:mod:`qfi_opt.verify`). Only Clarabel's ``Solved`` counts as a solution: ``AlmostSolved``,
``MaxIterations``, ``InsufficientProgress`` and numerical errors are failures, and only
``PrimalInfeasible`` proves an LMI infeasible.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any

import cvxpy as cp
import numpy as np
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import dims_to_solver_cones
from numpy.typing import NDArray

from . import sdp
from .errors import InfeasibleError, SolverError
from .sdp import CLARABEL_SETTINGS, BatchResult, BatchSDP

__all__ = [
    "CLARABEL_SETTINGS",
    "DELTA",
    "SolveStats",
    "common_lyapunov",
    "common_observer_gain",
    "decay_lmi",
    "ellipsoid_lmi",
    "observer_gain_lmi",
    "observer_gains",
    "raise_for_status",
    "state_feedback_gains",
    "state_feedback_lmi",
    "vertex_decay_lmi",
    "vertex_ellipsoid_lmi",
]

Array = NDArray[np.float64]

#: Relative strictness margin of every LMI: "<< 0" is solved as "<< -DELTA * scale * I".
DELTA = 1e-6
#: Weight of trace(X) in the state-feedback LMI's objective: keeps its optimum attained.
X_REG = 1e-4


@dataclass(frozen=True)
class SolveStats:
    """What the solver reported for one (batched) solve."""

    what: str
    status: str
    iterations: int
    solve_time: float

    def as_dict(self) -> dict[str, Any]:
        return {
            "what": self.what,
            "status": self.status,
            "iterations": self.iterations,
            "solve_time_s": self.solve_time,
        }


def raise_for_status(status: str, what: str, hint: str = "") -> None:
    """Raise unless Clarabel's status is ``Solved``; ``hint`` says what to try when infeasible."""
    if status == "Solved":
        return
    if status == "PrimalInfeasible":
        raise InfeasibleError(
            f"{what}: the LMI is infeasible (Clarabel: {status})" + (f"; {hint}" if hint else "")
        )
    raise SolverError(
        f"{what}: Clarabel stopped with status {status!r}, which is not accepted as a solution; "
        f"try rescaling the plant (states of similar size) or a smaller decay rate"
    )


def _scale(*mats: Array) -> Array:
    """max(1, max |entry|) per instance of stacks (N, ., .)."""
    return np.maximum(1.0, np.max([np.abs(m).max(axis=(-2, -1)) for m in mats], axis=0))


def _sym(X: Any) -> Any:
    return 0.5 * (X + X.T)


@cache
def _decay_template(n: int) -> BatchSDP:
    """For fixed beta: P >= I, P <= t I, F'P + PF - 2 beta P << -delta I, minimise t."""
    F, beta, delta = cp.Parameter((n, n)), cp.Parameter(), cp.Parameter()
    P, t = cp.Variable((n, n), symmetric=True), cp.Variable()
    eye = np.eye(n)
    cons = [P >> eye, P << t * eye, _sym(F.T @ P + P @ F - 2 * beta * P) << -delta * eye]
    return BatchSDP(cp.Problem(cp.Minimize(t), cons), [F, beta, delta], {"P": P, "t": t})


def decay_lmi(F: Array, beta: Array) -> BatchResult:
    """Solve the decay-rate LMI for each F (N, n, n) at its beta (N,): the smallest cond(P).

    A solution gives ||exp(F t)|| <= sqrt(cond(P)) exp(beta t) (Theorem 1's M and beta).
    """
    F = np.asarray(F, dtype=np.float64)
    return _decay_template(F.shape[-1]).solve(F, beta, DELTA * _scale(F))


@cache
def _observer_template(n: int, nw: int, bounded: bool) -> BatchSDP:
    Bw, decay, delta = cp.Parameter((n, nw)), cp.Parameter(), cp.Parameter()
    params = [Bw, decay, delta]
    P, Z, t = cp.Variable((nw, nw), symmetric=True), cp.Variable((nw, n)), cp.Variable()
    # ||Z|| <= t as [[t I, Z], [Z', t I]] >= 0; for one disturbance Z is a row and that LMI is
    # the second-order cone ||Z||_2 <= t (the same set, solved without a PSD cone)
    norm = (
        cp.norm(cp.vec(Z, order="F"), 2) <= t
        if nw == 1
        else cp.bmat([[t * np.eye(nw), Z], [Z.T, t * np.eye(n)]]) >> 0
    )
    cons = [P >> np.eye(nw), _sym(Z @ Bw) - decay * P >> delta * np.eye(nw), norm]
    if bounded:
        gmax = cp.Parameter()
        params.append(gmax)
        cons.append(t <= gmax)
    return BatchSDP(cp.Problem(cp.Minimize(t), cons), params, {"P": P, "Z": Z})


def observer_gains(
    Bw: Array, decay: Array, max_norm: float | None = None
) -> tuple[Array, BatchResult]:
    """Observer gains L with -L Bw Hurwitz at decay rate ``decay`` and ||L|| smallest.

    With P = P' >= I (nw x nw) and Z = P L: (-L Bw)'P + P(-L Bw) <= -2 decay P reads
    Z Bw + Bw'Z' - 2 decay P >= delta I; ||L|| <= ||P^-1|| ||Z|| <= ||Z||, and ||Z|| is minimised
    (Theorem 1 needs -L Bw Hurwitz; the paper asks for a law that is "not aggressive").
    ``max_norm`` adds ||Z|| <= max_norm. Bw: (N, n, nw), decay: (N,). Returns L (N, nw, n) and
    the solve's result (per-instance statuses, Clarabel's iterations and time).
    """
    Bw = np.asarray(Bw, dtype=np.float64)
    N, n, nw = Bw.shape
    decay = np.broadcast_to(np.asarray(decay, dtype=np.float64), (N,))
    delta = DELTA * _scale(Bw) * np.maximum(1.0, decay)
    tpl = _observer_template(n, nw, max_norm is not None)
    args: list[Any] = [Bw, decay, delta] + ([max_norm] if max_norm is not None else [])
    res = tpl.solve(*args)
    P = res.values["P"]
    L = np.linalg.solve(0.5 * (P + P.transpose(0, 2, 1)), res.values["Z"])
    return np.asarray(L, dtype=np.float64), res


def observer_gain_lmi(
    Bw: Array, decay: float, max_norm: float | None = None
) -> tuple[Array, SolveStats]:
    """The observer-gain LMI of :func:`observer_gains` for one plant; raises unless solved."""
    L, res = observer_gains(Bw[None], np.array([decay]), max_norm)
    what = f"observer-gain LMI (decay {decay:g}" + (
        f", ||L|| <= {max_norm:g})" if max_norm is not None else ")"
    )
    raise_for_status(res.status[0], what)
    return L[0], SolveStats(what, res.status[0], res.iterations, res.solve_time)


@cache
def _feedback_template(n: int, m: int) -> BatchSDP:
    A, B, decay, delta = cp.Parameter((n, n)), cp.Parameter((n, m)), cp.Parameter(), cp.Parameter()
    X, Y, k = cp.Variable((n, n), symmetric=True), cp.Variable((m, n)), cp.Variable()
    AXBY = A @ X + B @ Y
    cons = [
        X >> np.eye(n),
        _sym(AXBY + AXBY.T + 2 * decay * X) << -delta * np.eye(n),
        cp.bmat([[k * np.eye(m), Y], [Y.T, X]]) >> 0,
    ]
    return BatchSDP(
        cp.Problem(cp.Minimize(k + X_REG * cp.trace(X)), cons),
        [A, B, decay, delta],
        {"X": X, "Y": Y},
    )


def state_feedback_gains(A: Array, B: Array, decay: Array) -> tuple[Array, BatchResult]:
    """State feedback K with A + B K Hurwitz at decay rate ``decay`` and a small ||K||.

    With X = X' >= I and Y = K X: A X + X A' + B Y + Y'B' + 2 decay X << -delta I, and
    [[k I, Y], [Y', X]] >= 0 bounds ||K|| <= sqrt(k); k + X_REG trace(X) is minimised (the
    infimum of k alone is not attained when an open-loop mode already decays faster than
    ``decay``: X then grows without bound and Clarabel stops with AlmostSolved).
    A: (N, n, n), B: (N, n, m), decay: (N,). Returns K (N, m, n) and the solve's result.
    """
    A, B = np.asarray(A, dtype=np.float64), np.asarray(B, dtype=np.float64)
    N, n, m = B.shape
    decay = np.broadcast_to(np.asarray(decay, dtype=np.float64), (N,))
    delta = DELTA * _scale(A, B) * np.maximum(1.0, decay)
    res = _feedback_template(n, m).solve(A, B, decay, delta)
    X, Y = res.values["X"], res.values["Y"]
    K = np.linalg.solve(0.5 * (X + X.transpose(0, 2, 1)), Y.transpose(0, 2, 1))
    return np.asarray(K.transpose(0, 2, 1), dtype=np.float64), res


def state_feedback_lmi(A: Array, B: Array, decay: float) -> tuple[Array, SolveStats]:
    """The state-feedback LMI of :func:`state_feedback_gains` for one plant; raises unless solved."""
    K, res = state_feedback_gains(A[None], B[None], np.array([decay]))
    what = f"state-feedback LMI (decay {decay:g})"
    raise_for_status(res.status[0], what)
    return K[0], SolveStats(what, res.status[0], res.iterations, res.solve_time)


@cache
def _ellipsoid_template(n: int, nw: int) -> BatchSDP:
    """Invariant ellipsoid of z' = F z + G d, ||d|| <= 1, G = [0; -I], for a fixed rate lam.

    Q >> 0 with [[F Q + Q F' + lam Q, G], [G', -lam I]] << 0 makes V = z'Q^-1 z satisfy
    V' <= -lam (V - ||d||^2); then ||x|| <= sqrt(lambda_max(Q_xx)) ultimately; t >= that
    eigenvalue is minimised.
    """
    nz = n + nw
    F, lam, delta = cp.Parameter((nz, nz)), cp.Parameter(), cp.Parameter()
    Q, t = cp.Variable((nz, nz), symmetric=True), cp.Variable()
    G = np.vstack([np.zeros((n, nw)), -np.eye(nw)])
    FQ = F @ Q
    block = cp.bmat([[FQ + FQ.T + lam * Q, G], [G.T, -lam * np.eye(nw)]])
    cons = [
        Q >> delta * np.eye(nz),
        _sym(block) << -delta * np.eye(nz + nw),
        _sym(Q[:n, :n]) << t * np.eye(n),
    ]
    return BatchSDP(cp.Problem(cp.Minimize(t), cons), [F, lam, delta], {"Q": Q, "t": t})


def ellipsoid_lmi(F: Array, lam: Array, n: int) -> BatchResult:
    """Solve the invariant-ellipsoid LMI of the closed loop (15), F (N, n + nw, n + nw)."""
    F = np.asarray(F, dtype=np.float64)
    nw = F.shape[-1] - n
    return _ellipsoid_template(n, nw).solve(F, lam, DELTA * _scale(F))


def common_lyapunov(mats: Sequence[Array], betas: Sequence[float]) -> list[Array | None]:
    """For each beta: one P >= I with M'P + PM <= 2 beta P - delta I for every M, cond(P) smallest.

    The LMI of :func:`vertex_decay_lmi` (its template is built once per matrix size and number
    of matrices, so later calls reuse the compiled problem), one Clarabel solve per beta;
    returns None for a beta whose LMI was not solved.
    """
    F = np.broadcast_to(
        np.stack([np.asarray(M, dtype=np.float64) for M in mats]),
        (len(betas), len(mats), *np.shape(mats[0])),
    )
    res = vertex_decay_lmi(F, np.asarray(betas, dtype=np.float64))
    out: list[Array | None] = []
    for k, status in enumerate(res.status):
        Pv = res.values["P"][k]
        out.append(0.5 * (Pv + Pv.T) if status == "Solved" else None)
    return out


def common_observer_gain(Bw: Array, decay: float, max_norm: float | None = None) -> Array:
    """One L (and one P) with Z Bw_k + Bw_k'Z' - 2 decay P >= delta I for every Bw_k, ||Z|| smallest.

    ``max_norm`` adds ||Z|| <= max_norm (so ||L|| <= max_norm, as in :func:`observer_gains`).
    """
    N, n, nw = Bw.shape
    P, Z, t = cp.Variable((nw, nw), symmetric=True), cp.Variable((nw, n)), cp.Variable()
    delta = DELTA * float(max(1.0, np.abs(Bw).max())) * max(1.0, decay)
    cons = [P >> np.eye(nw), cp.bmat([[t * np.eye(nw), Z], [Z.T, t * np.eye(n)]]) >> 0]
    cons += [_sym(Z @ Bw[k]) - decay * P >> delta * np.eye(nw) for k in range(N)]
    if max_norm is not None:
        cons.append(t <= max_norm)
    prob = cp.Problem(cp.Minimize(t), cons)
    bound = "" if max_norm is None else f", ||L|| <= {max_norm:g}"
    _solve_plain(prob, f"constant observer-gain LMI (decay {decay:g}{bound})")
    Pv = np.asarray(P.value, dtype=np.float64)
    return np.asarray(np.linalg.solve(0.5 * (Pv + Pv.T), np.asarray(Z.value)), dtype=np.float64)


def _solve_plain(prob: cp.Problem, what: str) -> None:
    """Solve a one-off cvxpy problem through the same Clarabel seam and status rules."""
    data, chain, inverse = prob.get_problem_data(cp.CLARABEL)
    sol = sdp.run_clarabel(data["c"], data["A"], data["b"], dims_to_solver_cones(data["dims"]))
    raise_for_status(str(sol.status), what)
    inverse[-1].solver_options = {}
    prob.unpack_results(sol, chain, inverse)


@cache
def _vertex_decay_template(n: int, V: int) -> BatchSDP:
    """For fixed beta: P >= I, P <= t I, F_k'P + P F_k - 2 beta P << -delta I (k < V), min t."""
    Fs = [cp.Parameter((n, n)) for _ in range(V)]
    beta, delta = cp.Parameter(), cp.Parameter()
    P, t = cp.Variable((n, n), symmetric=True), cp.Variable()
    eye = np.eye(n)
    cons = [P >> eye, P << t * eye]
    cons += [_sym(F.T @ P + P @ F - 2 * beta * P) << -delta * eye for F in Fs]
    return BatchSDP(cp.Problem(cp.Minimize(t), cons), [*Fs, beta, delta], {"P": P, "t": t})


def vertex_decay_lmi(F: Array, beta: Array) -> BatchResult:
    """One P with the smallest cond(P) proving decay rate beta for all V matrices of an instance.

    F (N, V, n, n), beta (N,): P >= I, F_k'P + P F_k <= 2 beta P - delta I for every k (e.g. the
    vertices of a box of plants: a candidate Lyapunov matrix for all of them). Each instance is
    solved in its own Clarabel call, so its answer never depends on the other instances.
    """
    F = np.asarray(F, dtype=np.float64)
    N, V, n, _ = F.shape
    beta = np.broadcast_to(np.asarray(beta, dtype=np.float64), (N,))
    delta = DELTA * _scale(*[F[:, k] for k in range(V)])
    tpl = _vertex_decay_template(n, V)
    parts = [
        tpl.solve(*[F[i : i + 1, k] for k in range(V)], beta[i : i + 1], delta[i : i + 1])
        for i in range(N)
    ]
    return BatchResult(
        [p.status[0] for p in parts],
        {k: np.concatenate([p.values[k] for p in parts]) for k in ("P", "t")},
        sum(p.iterations for p in parts),
        sum(p.solve_time for p in parts),
    )


@cache
def _vertex_ellipsoid_template(n: int, nw: int, V: int, error: bool) -> BatchSDP:
    """Two-input invariant ellipsoid common to V vertices (F_k, G1_k), G2 given, fixed lam, mu.

    Q >> delta I, [[F_k Q + Q F_k' + lam Q, G1_k, G2], [., -mu1 I, 0], [., 0, -mu2 I]]
    << -delta I for every k, and t I >> the block of Q of x (``error`` False) or of e; min t.
    """
    nz = n + nw
    Fs = [cp.Parameter((nz, nz)) for _ in range(V)]
    Gs = [cp.Parameter((nz, nw)) for _ in range(V)]
    G2, lam, mu1, mu2, delta = (cp.Parameter((nz, nw)), *(cp.Parameter() for _ in range(4)))
    Q, t = cp.Variable((nz, nz), symmetric=True), cp.Variable()
    rows = slice(n, nz) if error else slice(0, n)
    k = nw if error else n
    cons = [Q >> delta * np.eye(nz), _sym(Q[rows, rows]) << t * np.eye(k)]
    zero = np.zeros((nw, nw))
    for F, G in zip(Fs, Gs, strict=True):
        FQ = F @ Q
        block = cp.bmat(
            [
                [FQ + FQ.T + lam * Q, G, G2],
                [G.T, -mu1 * np.eye(nw), zero],
                [G2.T, zero, -mu2 * np.eye(nw)],
            ]
        )
        cons.append(_sym(block) << -delta * np.eye(nz + 2 * nw))
    return BatchSDP(
        cp.Problem(cp.Minimize(t), cons), [*Fs, *Gs, G2, lam, mu1, mu2, delta], {"Q": Q, "t": t}
    )


def vertex_ellipsoid_lmi(
    F: Array, G1: Array, G2: Array, lam: Array, s: Array, delta: Array, n: int, *, error: bool
) -> BatchResult:
    """The smallest invariant ellipsoid of z' = F_k z + G1_k d1 + G2 d2 (||d_i|| <= 1) common to
    every vertex k of an instance, at rate lam with mu1 = s lam, mu2 = (1 - s) lam: limsup of
    ||x|| (or of ||e|| when ``error``) <= sqrt(t). F (N, V, nz, nz), G1 (N, V, nz, nw), G2
    (nz, nw), lam, s, delta (N,). Each instance is solved in its own Clarabel call.
    """
    N, V = F.shape[:2]
    nw = G1.shape[-1]
    tpl = _vertex_ellipsoid_template(n, nw, V, error)
    parts = []
    for i in range(N):
        args = [F[i : i + 1, k] for k in range(V)] + [G1[i : i + 1, k] for k in range(V)]
        args += [G2, lam[i : i + 1], s[i : i + 1] * lam[i : i + 1]]
        args += [(1.0 - s[i : i + 1]) * lam[i : i + 1], delta[i : i + 1]]
        parts.append(tpl.solve(*args))
    return BatchResult(
        [p.status[0] for p in parts],
        {k: np.concatenate([p.values[k] for p in parts]) for k in ("Q", "t")},
        sum(p.iterations for p in parts),
        sum(p.solve_time for p in parts),
    )
