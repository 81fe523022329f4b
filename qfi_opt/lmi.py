"""The LMIs of the design and the certificate, as small cvxpy problems solved by Clarabel.

Every problem here is built once per matrix size and data, with the decay rate as a cvxpy
``Parameter`` so that a line search re-solves without recompiling (DPP). cvxpy objects never
leave this module: callers get numpy arrays back, and must verify them (:mod:`qfi_opt.verify`);
a status other than ``optimal`` is an error, never a result (Clarabel's ``AlmostSolved`` is
mapped by cvxpy to ``optimal_inaccurate`` and refused here).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any

import cvxpy as cp
import numpy as np
from numpy.typing import NDArray

from .errors import InfeasibleError, SolverError

__all__ = [
    "CLARABEL_SETTINGS",
    "DecayLMI",
    "SolveStats",
    "ellipsoid_lmi",
    "observer_gain_lmi",
    "solve",
    "state_feedback_lmi",
]

Array = NDArray[np.float64]

#: Clarabel settings used for every solve (its defaults, written out so reports can show them).
CLARABEL_SETTINGS: dict[str, Any] = {
    "tol_gap_abs": 1e-8,
    "tol_gap_rel": 1e-8,
    "tol_feas": 1e-8,
    "max_iter": 200,
}

#: Relative strictness margin of every LMI: "<< 0" is solved as "<< -DELTA * scale * I".
DELTA = 1e-6


@dataclass(frozen=True)
class SolveStats:
    """What the solver reported for one solve."""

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


def solve(problem: cp.Problem, what: str) -> SolveStats:
    """Solve with Clarabel; raise unless the status is ``optimal``.

    Raises
    ------
    InfeasibleError
        The LMI has no solution (Clarabel: PrimalInfeasible).
    SolverError
        Any other status: AlmostSolved, MaxIterations, InsufficientProgress, numerical error.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            problem.solve(solver=cp.CLARABEL, **CLARABEL_SETTINGS)
        status = str(problem.status)
    except cp.error.SolverError as exc:
        status = f"solver_error ({exc})"
    stats = problem.solver_stats
    out = SolveStats(
        what,
        status,
        int(getattr(stats, "num_iters", 0) or 0),
        float(getattr(stats, "solve_time", 0.0) or 0.0),
    )
    if status == cp.OPTIMAL:
        return out
    if status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
        raise InfeasibleError(f"{what}: the LMI is infeasible (Clarabel: {status})")
    raise SolverError(
        f"{what}: Clarabel stopped with status {status!r}, which is not accepted as a solution; "
        f"try rescaling the plant (states of similar size) or a smaller decay rate"
    )


def _scale(*mats: Array) -> float:
    return max(1.0, *(float(np.abs(m).max()) for m in mats))


@dataclass
class DecayLMI:
    """For a fixed beta: P >= I, P <= t I, F'P + PF - 2 beta P << -delta I, minimise t.

    A solution gives ||exp(F t)|| <= sqrt(cond(P)) exp(beta t) (Theorem 1's M and beta),
    with M = sqrt(t) at the optimum. ``solve(beta)`` returns P.
    """

    F: Array
    problem: cp.Problem = field(init=False)
    _P: cp.Variable = field(init=False)
    _beta: cp.Parameter = field(init=False)

    def __post_init__(self) -> None:
        n = self.F.shape[0]
        P = cp.Variable((n, n), symmetric=True)
        t = cp.Variable()
        beta = cp.Parameter()
        eye = np.eye(n)
        delta = DELTA * _scale(self.F)
        lhs = self.F.T @ P + P @ self.F - 2 * beta * P
        cons = [P >> eye, P << t * eye, 0.5 * (lhs + lhs.T) << -delta * eye]
        self.problem = cp.Problem(cp.Minimize(t), cons)
        self._P, self._beta = P, beta

    def solve(self, beta: float) -> tuple[Array, SolveStats]:
        self._beta.value = float(beta)
        stats = solve(self.problem, f"decay-rate LMI (beta = {beta:.6g})")
        P = np.asarray(self._P.value, dtype=np.float64)
        return 0.5 * (P + P.T), stats


def observer_gain_lmi(
    Bw: Array, decay: float, max_norm: float | None = None
) -> tuple[Array, SolveStats]:
    """Observer gain L with -L Bw Hurwitz at decay rate ``decay`` and ||L|| as small as possible.

    With P = P' >= I (nw x nw) and Z = P L: (-L Bw)'P + P(-L Bw) <= -2 decay P reads
    Z Bw + Bw'Z' - 2 decay P >= delta I; ||L|| <= ||P^-1|| ||Z|| <= ||Z||, and ||Z|| is minimised
    (Theorem 1 needs -L Bw Hurwitz; the paper asks for a law that is "not aggressive").
    ``max_norm`` adds ||Z|| <= max_norm (infeasible if the decay rate needs a larger gain).
    """
    n, nw = Bw.shape
    P = cp.Variable((nw, nw), symmetric=True)
    Z = cp.Variable((nw, n))
    delta = DELTA * _scale(Bw) * max(1.0, decay)
    ZB = Z @ Bw
    cons = [P >> np.eye(nw), 0.5 * (ZB + ZB.T) - decay * P >> delta * np.eye(nw)]
    norm = cp.sigma_max(Z)
    if max_norm is not None:
        cons.append(norm <= max_norm)
    prob = cp.Problem(cp.Minimize(norm), cons)
    stats = solve(
        prob,
        f"observer-gain LMI (decay {decay:g}" + (f", ||L|| <= {max_norm:g})" if max_norm else ")"),
    )
    Pv = np.asarray(P.value, dtype=np.float64)
    L = np.linalg.solve(0.5 * (Pv + Pv.T), np.asarray(Z.value, dtype=np.float64))
    return np.asarray(L, dtype=np.float64), stats


def state_feedback_lmi(A: Array, B: Array, decay: float) -> tuple[Array, SolveStats]:
    """State feedback K with A + B K Hurwitz at decay rate ``decay`` and a small ||K||.

    With X = X' >= I and Y = K X: A X + X A' + B Y + Y'B' + 2 decay X << -delta I, and
    [[k I, Y], [Y', X]] >= 0 bounds ||K|| <= sqrt(k); k is minimised.
    """
    n, m = B.shape
    X = cp.Variable((n, n), symmetric=True)
    Y = cp.Variable((m, n))
    k = cp.Variable()
    delta = DELTA * _scale(A, B) * max(1.0, decay)
    AXBY = A @ X + B @ Y
    cons = [
        X >> np.eye(n),
        AXBY + AXBY.T + 2 * decay * X << -delta * np.eye(n),
        cp.bmat([[k * np.eye(m), Y], [Y.T, X]]) >> 0,
    ]
    prob = cp.Problem(cp.Minimize(k), cons)
    stats = solve(prob, f"state-feedback LMI (decay {decay:g})")
    Xv = np.asarray(X.value, dtype=np.float64)
    K = np.linalg.solve(0.5 * (Xv + Xv.T), np.asarray(Y.value, dtype=np.float64).T).T
    return np.asarray(K, dtype=np.float64), stats


@dataclass
class EllipsoidLMI:
    """Invariant ellipsoid of z' = F z + G d, ||d|| <= 1, for a fixed rate lam > 0.

    Q = Q' >> 0 with [[F Q + Q F' + lam Q, G], [G', -lam I]] << 0 makes V = z'Q^{-1}z satisfy
    V' <= -lam (V - ||d||^2); then ||C z|| <= sqrt(lambda_max(C Q C')) ultimately. t >= that
    eigenvalue is minimised. ``solve(lam)`` returns Q.
    """

    F: Array
    G: Array
    C: Array
    problem: cp.Problem = field(init=False)
    _Q: cp.Variable = field(init=False)
    _lam: cp.Parameter = field(init=False)

    def __post_init__(self) -> None:
        nz, nd = self.G.shape
        Q = cp.Variable((nz, nz), symmetric=True)
        t = cp.Variable()
        lam = cp.Parameter(nonneg=True)
        delta = DELTA * _scale(self.F, self.G)
        FQ = self.F @ Q
        top = FQ + FQ.T + lam * Q
        block = cp.bmat([[top, self.G], [self.G.T, -lam * np.eye(nd)]])
        CQC = self.C @ Q @ self.C.T
        cons = [
            Q >> delta * np.eye(nz),
            0.5 * (block + block.T) << -delta * np.eye(nz + nd),
            0.5 * (CQC + CQC.T) << t * np.eye(self.C.shape[0]),
        ]
        self.problem = cp.Problem(cp.Minimize(t), cons)
        self._Q, self._lam = Q, lam

    def solve(self, lam: float) -> tuple[Array, SolveStats]:
        self._lam.value = float(lam)
        stats = solve(self.problem, f"invariant-ellipsoid LMI (lambda = {lam:.6g})")
        Q = np.asarray(self._Q.value, dtype=np.float64)
        return 0.5 * (Q + Q.T), stats


def ellipsoid_lmi(F: Array, G: Array, C: Array) -> EllipsoidLMI:
    """Build the invariant-ellipsoid problem once for a line search over its rate."""
    return EllipsoidLMI(F, G, C)
