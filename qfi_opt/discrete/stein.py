"""Discrete-time decay certificates: ||F^k|| <= M rho^k from a Stein inequality, proven.

P > 0 with F'P F <= rho^2 P for every F of an enclosure gives V(F z) <= rho^2 V(z) for
V = z'P z, hence ||F_k ... F_1 z|| <= sqrt(cond P) rho^k ||z|| for any sequence of F_i in the
enclosure (the discrete analogue of the decay certificate F'P + PF <= 2 beta P of Theorem 1).
Candidates P come from the Stein equation (F / r)' P (F / r) - P = -I over a search of r in
(spectral radius, 1), ranked by a float objective; the chosen one is verified by the rigorous
Cholesky test of :mod:`qfi_opt.verify` on rho^2 P - F'P F, with rho^2 raised by a slack that
covers the enclosure's radius.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from ..certify import _search
from ..verify import UP, Enclosure, U, exact, is_positive_definite, max_eig_upper, min_eig_lower

__all__ = ["SteinBound", "best_stein", "div_up", "mu_bound", "rate_search", "verify_stein"]

Array = NDArray[np.float64]

#: Rate searches: x = s + (1 - s)(1 - theta) for theta on this grid (s: the smallest admissible
#: value), then golden-section steps.
THETA_GRID = np.array([0.05, 0.2, 0.4, 0.6, 0.75, 0.87, 0.95, 0.99])
THETA_STEPS = 10


def div_up(a: float, b: float) -> float:
    """a / b rounded up for a >= 0, b > 0 (b may itself carry one rounding, e.g. 1 - rho)."""
    if not (b > 0 and math.isfinite(a) and math.isfinite(b)):
        return math.inf
    return a / (b * (1.0 - 4 * U)) * UP


@dataclass(frozen=True)
class SteinBound:
    """A proven ||F^k|| <= M rho^k from F'P F <= rho^2 P, P > 0 (for every F in an enclosure)."""

    M: float
    rho: float
    P: Array
    verified: bool
    method: str

    @property
    def gain(self) -> float:
        """M / (1 - rho): a bound on sum_k ||F^k||, the l_inf gain of z+ = F z + d."""
        return div_up(self.M, 1.0 - self.rho) if self.verified and self.rho < 1 else math.inf

    def as_dict(self) -> dict[str, Any]:
        return {
            "M": self.M,
            "rho": self.rho,
            "P": self.P.tolist(),
            "verified": self.verified,
            "method": self.method,
        }


def estimate(F: Array, P: Array) -> tuple[float, float]:
    """Float (rho, M) that P proves for F: sqrt(lambda_max(F'PF, P)), sqrt(cond P)."""
    try:
        lp = np.linalg.eigvalsh(P)
        if not lp[0] > 0:
            return math.inf, math.inf
        lam = scipy.linalg.eigh(F.T @ P @ F, P, eigvals_only=True)
    except (np.linalg.LinAlgError, ValueError):
        return math.inf, math.inf
    if not np.all(np.isfinite(lam)):
        return math.inf, math.inf
    return math.sqrt(max(float(lam[-1]), 0.0)), math.sqrt(float(lp[-1] / lp[0]))


def verify_stein(F: Enclosure, P: Array, method: str = "") -> SteinBound:
    """The (M, rho) that P proves for every F in the enclosure: rho^2 P - F'PF > 0 and P > 0.

    rho^2 is the float estimate raised by a slack covering the enclosure's radius and rounding
    (retried ten times larger, up to 8 times); rho is reported as sqrt(rho^2) rounded up.
    """
    P = 0.5 * (P + P.T)
    rho0, _ = estimate(F.mid, P)
    p_lo, p_hi = float(min_eig_lower(P)), float(max_eig_upper(P))
    fail = SteinBound(math.inf, math.inf, P, False, method)
    if not (p_lo > 0 and math.isfinite(rho0) and rho0 < 1):
        return fail
    Pe = exact(P)
    G = (F.T @ Pe @ F).sym()
    grad = float(np.sqrt(np.square(G.rad).sum())) + 1e-13 * float(np.abs(G.mid).max())
    slack = 1e-10 * rho0**2 + 1.5 * grad / p_lo + 1e-300
    for _ in range(8):
        rho2 = rho0**2 + slack
        if rho2 >= 1.0:
            return fail
        if bool(is_positive_definite(Pe.scale(rho2) - G)):
            M = max(math.sqrt(p_hi / p_lo) * UP, 1.0)
            return SteinBound(M, math.sqrt(rho2) * UP, P, True, method)
        slack *= 10.0
    return fail


def spectral_radius(F: Array) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(F))))


def stein_P(F: Array, r: float) -> Array | None:
    """P with (F/r)' P (F/r) - P = -I, so F'P F = r^2 (P - I) < r^2 P; None if it fails."""
    try:
        with warnings.catch_warnings():  # an ill-conditioned candidate is verified (or not) later
            warnings.simplefilter("ignore", scipy.linalg.LinAlgWarning)
            P = scipy.linalg.solve_discrete_lyapunov((F / r).T, np.eye(F.shape[0]))
    except (np.linalg.LinAlgError, ValueError):
        return None
    P = 0.5 * (P + P.T)
    return P if np.all(np.isfinite(P)) else None


class _Search:
    """Score the candidates make(x) over x in (lo, 1) by a float objective; keep the best."""

    size = 1

    def __init__(self, lo: float, make: Callable[[float], Any], score: Callable[[Any], float]):
        self.lo, self.make, self.score = lo, make, score
        self.best: Any = None
        self.value = math.inf

    def __call__(self, theta: Array) -> Array:
        x = self.lo + (1.0 - self.lo) * (1.0 - float(np.atleast_1d(theta)[0]))
        cand = self.make(x) if self.lo < x < 1 else None
        val = math.inf if cand is None else float(self.score(cand))
        if not math.isfinite(val):
            val = math.inf
        if val < self.value:
            self.best, self.value = cand, val
        return np.array([val])


def rate_search(lo: float, make: Callable[[float], Any], score: Callable[[Any], float]) -> Any:
    """The candidate make(x), x in (lo, 1), with the smallest score (grid, then golden section)."""
    run = _Search(lo, make, score)
    _search(run, THETA_GRID, THETA_STEPS, 0.0, 0.999)
    return run.best


def best_stein(F: Enclosure, method: str) -> SteinBound:
    """A Stein certificate of F with a small M / (1 - rho): P = I, or the best P(r) verified."""
    n = F.mid.shape[0]
    s = spectral_radius(F.mid)
    if s >= 1.0:
        return SteinBound(math.inf, math.inf, np.eye(n), False, method)

    def score(P: Array) -> float:
        rho, M = estimate(F.mid, P)
        return M / (1.0 - rho) if rho < 1 else math.inf

    best = rate_search(s, lambda r: stein_P(F.mid, r), score)
    out = verify_stein(F, np.eye(n), method + ", P = I")
    if best is not None:
        cand = verify_stein(F, best, method)
        out = cand if cand.gain < out.gain else out
    return out


def mu_bound(C: Enclosure, P: Array) -> float:
    """A proven mu with C'C <= mu P for every C of the (stacked) enclosure; inf if none found.

    Then ||C z|| <= sqrt(mu) sqrt(z'P z): the largest ||C z|| on an ellipsoid z'P z <= gamma^2.
    """
    Cm = C.mid if C.mid.ndim == 3 else C.mid[None]
    Cr = C.rad if C.rad.ndim == 3 else C.rad[None]
    Ce = Enclosure(Cm, Cr)
    p_lo = float(min_eig_lower(P))
    if not p_lo > 0:
        return math.inf
    Q = np.linalg.inv(P)
    est = float(np.max(np.linalg.eigvalsh(Cm @ Q @ Cm.transpose(0, 2, 1))[:, -1]))
    gram = (Ce.T @ Ce).sym()
    if not math.isfinite(est):
        return math.inf
    slack = 1e-9 * est + 2.0 * float(np.sqrt(np.square(gram.rad).sum(axis=(1, 2)).max())) / p_lo
    Pe = exact(np.broadcast_to(P, (Cm.shape[0], *P.shape)).copy())
    for _ in range(8):
        mu = est + slack + 1e-300
        if bool(np.all(is_positive_definite(Pe.scale(mu) - gram))):
            return mu * UP
        slack = 10.0 * slack + 1e-12 * est
    return math.inf
