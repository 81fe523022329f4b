"""Certified bounds: M and beta of Theorem 1, the estimation-error bound, and a state bound.

Every figure is re-derived from the returned matrices in float64 with proven rounding margins
(:mod:`qfi_opt.verify`); a figure that does not verify is reported with ``verified = False``,
never as proven.

* ``||exp(F t)|| <= M exp(beta t)`` (Theorem 1, F = -L Bw) is proven by a Lyapunov matrix P:
  P > 0 and F'P + PF <= 2 beta P give M = sqrt(lambda_max(P) / lambda_min(P)). P comes from the
  decay-rate LMI with the smallest condition number for a fixed beta, and beta is searched to
  make M / |beta| smallest. Then ``error_bound = alpha M / |beta|`` (eq. (9)), and the whole
  envelope of eq. (8) is ``M e^{beta t} ||e(0)|| + alpha M / |beta| (1 - e^{beta t})``.
* The state bound follows Theorem 2(b) for the closed loop (15):
  - "cascade": the paper's route (proof of Corollary 2): ||exp((A + BK) t)|| <= M0 e^{beta0 t}
    and x' = (A + BK) x + B Kw e give limsup ||x|| <= M0 ||B Kw|| / |beta0| * error_bound;
  - "ellipsoid": an invariant ellipsoid of (15) with ||dw/dt|| <= alpha (S-procedure LMI),
    limsup ||x|| <= alpha sqrt(lambda_max(C Q C')), usually tighter.
  ``state_bound`` is the smallest verified one; ``state_bounds`` lists each.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from . import lmi
from .design import Design
from .errors import InfeasibleError, InputError, SolverError
from .verify import (
    Enclosure,
    exact,
    is_positive_definite,
    max_eig_upper,
    min_eig_lower,
    norm2_upper,
)

__all__ = ["Certificate", "DecayBound", "certify", "decay_bound"]

Array = NDArray[np.float64]

_UP = 1.0 + 2.0**-50  # rounds a positive float result upward by a few ulps


@dataclass(frozen=True)
class DecayBound:
    """A proven bound ||exp(F t)|| <= M exp(beta t) and the Lyapunov matrix P behind it.

    ``margin`` is a proven lower bound on lambda_min(2 beta P - F'P - PF) / lambda_max(P) (how
    strictly the decay inequality holds); ``p_min`` a proven lower bound on lambda_min(P).
    """

    M: float
    beta: float
    P: Array
    margin: float
    p_min: float
    verified: bool
    method: str

    @property
    def ratio(self) -> float:
        """M / |beta|, the bound on the integral of ||exp(F t)||."""
        return self.M / abs(self.beta) if self.beta < 0 else math.inf

    def envelope(self, t: Array, z0: float = 1.0) -> Array:
        """M e^{beta t} z0."""
        return self.M * np.exp(self.beta * np.asarray(t)) * z0

    def as_dict(self) -> dict[str, Any]:
        return {
            "M": self.M,
            "beta": self.beta,
            "P": self.P.tolist(),
            "margin": self.margin,
            "p_min": self.p_min,
            "verified": self.verified,
            "method": self.method,
        }


def _verify_decay(F: Enclosure, P: Array, method: str) -> DecayBound | None:
    """The tightest (M, beta) that P proves for every F in the enclosure, or None."""
    P = 0.5 * (P + P.T)
    p_lo = float(min_eig_lower(P))
    if not p_lo > 0:
        return None
    p_hi = float(max_eig_upper(P))
    G = (F.T @ exact(P) + exact(P) @ F).sym()
    try:
        beta0 = float(scipy.linalg.eigh(G.mid, P, eigvals_only=True)[-1]) / 2.0
    except (np.linalg.LinAlgError, ValueError):
        return None
    if not math.isfinite(beta0):
        return None
    slack = 1e-9 * abs(beta0) + 1e-12 * float(np.abs(G.mid).max()) / p_lo + 1e-300
    for _ in range(8):
        beta = beta0 + slack
        S = exact(P).scale(2.0 * beta) - G
        low = float(min_eig_lower(S))
        if low > 0:
            M = math.sqrt(p_hi / p_lo) * _UP
            return DecayBound(max(M, 1.0), beta, P, low / p_hi, p_lo, beta < 0, method)
        slack *= 10.0
    return None


def decay_bound(F_enc: Enclosure, *, search: bool = True) -> DecayBound:
    """(M, beta) with ||exp(F t)|| <= M e^{beta t}, M / |beta| as small as found, proven.

    Candidates: P = I (proves M = 1 when the symmetric part of F is negative definite), and the
    decay-rate LMI (:class:`qfi_opt.lmi.DecayLMI`) at beta = theta * s for theta in (0, 1), s the
    spectral abscissa of F, by a coarse scan and a golden-section refinement of M / |beta|.
    Raises InfeasibleError when F is not Hurwitz.
    """
    F = F_enc.mid
    n = F.shape[0]
    s = float(np.max(np.linalg.eigvals(F).real))
    if not s < 0:
        raise InfeasibleError(
            f"the matrix is not Hurwitz (spectral abscissa {s:.6g}); no (M, beta) exists"
        )
    best = _verify_decay(F_enc, np.eye(n), "identity")
    if best is not None and best.verified and best.ratio <= (1.0 + 1e-6) / abs(s):
        return best  # M = 1 and beta = s: the smallest M / |beta| possible
    if not search:
        if best is None or not best.verified:
            raise SolverError("P = I does not prove a decay rate and the LMI search is off")
        return best
    problem = lmi.DecayLMI(F)
    cache: dict[float, float] = {}

    def ratio(theta: float) -> float:
        nonlocal best
        if theta in cache:
            return cache[theta]
        try:
            P, _ = problem.solve(theta * s)
        except (InfeasibleError, SolverError):
            cache[theta] = math.inf
            return math.inf
        cand = _verify_decay(F_enc, P, "decay-rate LMI")
        r = cand.ratio if cand is not None and cand.verified else math.inf
        if (
            cand is not None
            and cand.verified
            and (best is None or not best.verified or r < best.ratio)
        ):
            best = cand
        cache[theta] = r
        return r

    grid = [0.05, 0.2, 0.4, 0.6, 0.75, 0.87, 0.95, 0.99]
    values = [ratio(t) for t in grid]
    k = int(np.argmin(values))
    if math.isfinite(values[k]):
        lo = grid[k - 1] if k > 0 else 0.0
        hi = grid[k + 1] if k + 1 < len(grid) else 0.999
        g = (math.sqrt(5.0) - 1.0) / 2.0
        a, b = hi - g * (hi - lo), lo + g * (hi - lo)
        for _ in range(14):
            if ratio(a) < ratio(b):
                hi = b
            else:
                lo = a
            a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    if best is None or not best.verified:
        raise SolverError(
            "no decay-rate certificate verified for a Hurwitz matrix (the LMI solutions failed the "
            "exact re-check); the plant may be badly scaled: rescale its states"
        )
    return best


@dataclass(frozen=True, eq=False)
class Certificate:
    """What is proven about a design under ||dw/dt|| <= alpha (Assumption 1).

    Attributes
    ----------
    design : Design
    alpha : float
    M, beta : float
        ||exp(-L Bw t)|| <= M e^{beta t} (Theorem 1), M >= 1, beta < 0.
    error_bound : float
        alpha M / |beta|: the ultimate bound on ||w_hat - w|| (eq. (9)).
    state_bound : float
        The smallest verified ultimate bound on ||x|| for the closed loop (15) (inf if none).
    state_bounds : dict
        Each state bound by method ("cascade", "ellipsoid"), with inf where it did not verify.
    observer, closed_loop : DecayBound
        The certificates of -L Bw and of A + B K (M0, beta0 of the proof of Corollary 2).
    ellipsoid_Q : array or None
        Q of the invariant ellipsoid z' Q^-1 z <= alpha^2 of (15), z = [x; e], and its rate.
    w_max : float or None
        The bound on ||w|| a mismatched design's state bound rests on.
    BKw_norm : float
        A proven upper bound on ||B Kw|| (the coupling of e into x in (15)).
    verified : bool
        True only when M, beta and the error bound are proven and so is every finite state bound.
    notes : tuple of str
        What limits the claims (e.g. a mismatched disturbance).
    """

    design: Design
    alpha: float
    M: float
    beta: float
    error_bound: float
    state_bound: float
    state_bounds: dict[str, float]
    observer: DecayBound
    closed_loop: DecayBound
    ellipsoid_Q: Array | None
    ellipsoid_rate: float | None
    w_max: float | None
    BKw_norm: float
    verified: bool
    notes: tuple[str, ...] = field(default=())

    def error_envelope(self, t: Array, e0: float) -> Array:
        """The bound of eq. (8) on ||e(t)|| for ||e(0)|| = e0."""
        t = np.asarray(t, dtype=np.float64)
        decay = np.exp(self.beta * t)
        return self.M * decay * e0 + self.alpha * self.M / abs(self.beta) * (1.0 - decay)

    def state_envelope(self, t: Array, x0: Array, e0: Array) -> Array:
        """A bound on ||x(t)|| for all t >= 0 from x(0) = x0, e(0) = e0 (transient included).

        The smaller of two envelopes (each inf when its certificate did not verify):

        * cascade (proof of Corollary 2): with eps(t) the envelope (8) of ||e||,
          ||x(t)|| <= M0 e^{beta0 t} ||x0|| + M0 ||B Kw|| int_0^t e^{beta0 (t-s)} eps(s) ds
          (+ M0 ||B Kw + Bw|| w_max / |beta0| when mismatched), in closed form;
        * ellipsoid: V = z'Q^-1 z <= e^{-lam t} V(0) + alpha^2 (1 - e^{-lam t}) and
          ||x||^2 <= lambda_max(Q_xx) V, z = [x; e].

        Evaluated in floating point (for comparisons with simulations, not as a proof).
        """
        t = np.asarray(t, dtype=np.float64)
        x0n = float(np.linalg.norm(np.ravel(x0)))
        e0n = float(np.linalg.norm(np.ravel(e0)))
        out = np.full(t.shape, math.inf)
        cl = self.closed_loop
        if cl.verified and math.isfinite(self.state_bounds.get("cascade", math.inf)):
            b0, b = cl.beta, self.beta
            if abs(b - b0) > 1e-9 * abs(b0):
                phi = (np.exp(b * t) - np.exp(b0 * t)) / (b - b0)
            else:
                phi = t * np.exp(b0 * t)
            transient = cl.M * np.exp(b0 * t) * x0n + cl.M * self.BKw_norm * self.M * e0n * phi
            out = np.minimum(out, self.state_bounds["cascade"] + transient)
        if (
            self.ellipsoid_Q is not None
            and self.ellipsoid_rate is not None
            and math.isfinite(self.state_bounds.get("ellipsoid", math.inf))
        ):
            z0 = np.concatenate([np.ravel(x0), np.ravel(e0)])
            Q = self.ellipsoid_Q
            V0 = float(z0 @ np.linalg.solve(Q, z0)) * (1.0 + 1e-9)
            n = self.design.plant.n
            qx = float(np.linalg.eigvalsh(Q[:n, :n])[-1]) * (1.0 + 1e-9)
            decay = np.exp(-self.ellipsoid_rate * t)
            out = np.minimum(out, np.sqrt(qx * (decay * V0 + self.alpha**2 * (1.0 - decay))))
        return out

    def summary(self) -> dict[str, Any]:
        out = self.design.summary()
        out.update(
            {
                "alpha": self.alpha,
                "M": self.M,
                "beta": self.beta,
                "error_bound": self.error_bound,
                "state_bound": self.state_bound,
                "state_bounds": dict(self.state_bounds),
                "observer_certificate": self.observer.as_dict(),
                "closed_loop_certificate": self.closed_loop.as_dict(),
                "ellipsoid_Q": None if self.ellipsoid_Q is None else self.ellipsoid_Q.tolist(),
                "ellipsoid_rate": self.ellipsoid_rate,
                "w_max": self.w_max,
                "verified": self.verified,
                "notes": list(self.notes),
            }
        )
        return out


def _loop_enclosures(d: Design) -> tuple[Enclosure, Enclosure, Enclosure]:
    """A + B K, -L Bw and B Kw as enclosures of the exact products of the float matrices."""
    p = d.plant
    AK = exact(p.A) + exact(p.B) @ exact(d.K)
    F = -(exact(d.L) @ exact(p.Bw))
    BKw = exact(p.B) @ exact(d.Kw)
    return AK, F, BKw


def _ellipsoid_bound(
    d: Design, AK: Enclosure, F: Enclosure, BKw: Enclosure, rate_max: float
) -> tuple[float, Array | None, float | None]:
    """Invariant ellipsoid of (15) for ||dw/dt|| <= 1: the proven limsup ||x||, Q and its rate."""
    n, nw = d.plant.n, d.plant.nw
    top = np.hstack([AK.mid, BKw.mid])
    bottom = np.hstack([np.zeros((nw, n)), F.mid])
    Acl = np.vstack([top, bottom])
    G = np.vstack([np.zeros((n, nw)), -np.eye(nw)])
    C = np.hstack([np.eye(n), np.zeros((n, nw))])
    # the enclosure of the exact closed-loop matrix, blockwise
    mid = Acl
    rad = np.vstack([np.hstack([AK.rad, BKw.rad]), np.hstack([np.zeros((nw, n)), F.rad])])
    Acl_enc = Enclosure(mid, rad)
    problem = lmi.ellipsoid_lmi(Acl, G, C)
    best: tuple[float, Array | None, float | None] = (math.inf, None, None)

    def value(lam: float) -> float:
        nonlocal best
        try:
            Q, _ = problem.solve(lam)
        except (InfeasibleError, SolverError):
            return math.inf
        if not float(min_eig_lower(Q)) > 0:
            return math.inf
        Qe = exact(Q)
        blk_top = Acl_enc @ Qe
        top_blk = blk_top + blk_top.T + Qe.scale(lam)
        N = Enclosure(
            np.block([[top_blk.mid, G], [G.T, -lam * np.eye(nw)]]),
            np.block(
                [
                    [top_blk.rad, np.zeros((n + nw, nw))],
                    [np.zeros((nw, n + nw)), np.zeros((nw, nw))],
                ]
            ),
        )
        if not bool(is_positive_definite(-N)):
            return math.inf
        bound = math.sqrt(max(float(max_eig_upper(Q[:n, :n])), 0.0)) * _UP
        if bound < best[0]:
            best = (bound, Q, lam)
        return bound

    # lam in (0, 2 rate_max): scan on a log grid, then refine by golden section in log(lam)
    grid = list(np.geomspace(0.02, 1.9, 9) * rate_max)
    vals = [value(float(lam)) for lam in grid]
    k = int(np.argmin(vals))
    if math.isfinite(vals[k]):
        lo = math.log(grid[max(k - 1, 0)])
        hi = math.log(grid[min(k + 1, len(grid) - 1)])
        g = (math.sqrt(5.0) - 1.0) / 2.0
        a, b = hi - g * (hi - lo), lo + g * (hi - lo)
        for _ in range(10):
            if value(math.exp(a)) < value(math.exp(b)):
                hi = b
            else:
                lo = a
            a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    return best


def certify(
    design: Design, *, alpha: float, w_max: float | None = None, ellipsoid: bool = True
) -> Certificate:
    """Certify a design under ||dw/dt|| <= alpha (Assumption 1): Theorem 1 and Theorem 2(b).

    Parameters
    ----------
    design : Design
    alpha : float
        Bound on ||dw/dt|| (>= 0).
    w_max : float, optional
        Bound on ||w||; needed for a state bound only when the design is mismatched.
    ellipsoid : bool
        Also compute the invariant-ellipsoid state bound (an LMI line search).

    Returns
    -------
    Certificate
    """
    if not isinstance(design, Design):
        raise InputError(
            f"certify needs a Design; got {type(design).__name__} (use qfi_opt.design(...))"
        )
    try:
        alpha = float(alpha)
    except (TypeError, ValueError):
        raise InputError(f"alpha must be a number; got {alpha!r}") from None
    if not math.isfinite(alpha) or alpha < 0:
        raise InputError(f"alpha (the bound on ||dw/dt||) must be finite and >= 0; got {alpha}")
    if w_max is not None and (not math.isfinite(w_max) or w_max < 0):
        raise InputError(f"w_max (the bound on ||w||) must be finite and >= 0; got {w_max}")
    AK, F, BKw = _loop_enclosures(design)
    obs = decay_bound(F)
    cl = decay_bound(AK)
    notes: list[str] = []
    error_bound = alpha * obs.M / abs(obs.beta) * _UP if obs.verified else math.inf
    nbkw = float(norm2_upper(BKw))
    cascade = cl.M * nbkw / abs(cl.beta) * error_bound * _UP if cl.verified else math.inf
    bounds = {"cascade": cascade}
    Q_ell: Array | None = None
    rate: float | None = None
    if not design.matched:
        r = float(norm2_upper(BKw + exact(design.plant.Bw)))
        notes.append(
            f"mismatched disturbance: ||B Kw + Bw|| = {r:.3g}, so x depends on w itself, not only "
            f"on dw/dt; the state bound needs w_max"
        )
        if w_max is None:
            bounds["cascade"] = math.inf
        else:
            bounds["cascade"] = (cascade + cl.M * r / abs(cl.beta) * w_max) * _UP
            notes.append(f"state bound assumes ||w|| <= w_max = {w_max:g}")
    elif ellipsoid:
        rate_max = min(abs(cl.beta), abs(obs.beta)) if cl.verified and obs.verified else 1.0
        unit, Q_ell, rate = _ellipsoid_bound(design, AK, F, BKw, rate_max)
        bounds["ellipsoid"] = unit * alpha * _UP if math.isfinite(unit) else math.inf
        if not math.isfinite(unit):
            notes.append("the invariant-ellipsoid LMI gave no verified bound")
    state_bound = min(bounds.values())
    verified = obs.verified and cl.verified and math.isfinite(error_bound)
    return Certificate(
        design=design,
        alpha=alpha,
        M=obs.M,
        beta=obs.beta,
        error_bound=error_bound,
        state_bound=state_bound,
        state_bounds=bounds,
        observer=obs,
        closed_loop=cl,
        ellipsoid_Q=Q_ell,
        ellipsoid_rate=rate,
        w_max=w_max,
        BKw_norm=nbkw,
        verified=verified,
        notes=tuple(notes),
    )
