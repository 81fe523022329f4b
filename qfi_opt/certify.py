"""Certified bounds: M and beta of Theorem 1, the estimation-error bound, and a state bound.

Every figure is re-derived from the returned matrices in float64 with proven rounding margins
(:mod:`qfi_opt.verify`); a figure that does not verify is reported with ``verified = False``,
never as proven. Everything here works on stacks of plants (a sweep) as well as on one.

* ``||exp(F t)|| <= M exp(beta t)`` (Theorem 1, F = -L Bw) is proven by a Lyapunov matrix P:
  P > 0 and F'P + PF <= 2 beta P give M = sqrt(lambda_max(P) / lambda_min(P)). P comes from the
  decay-rate LMI with the smallest condition number for a fixed beta (or P = I when that is
  already optimal), and beta is searched to make M / |beta| smallest. Then
  ``error_bound = alpha M / |beta|`` (eq. (9)), and the whole envelope of eq. (8) is
  ``M e^{beta t} ||e(0)|| + alpha M / |beta| (1 - e^{beta t})``.
* The state bound follows Theorem 2(b) for the closed loop (15):
  - "cascade": the paper's route (proof of Corollary 2): ||exp((A + BK) t)|| <= M0 e^{beta0 t}
    and x' = (A + BK) x + B Kw e give limsup ||x|| <= M0 ||B Kw|| / |beta0| * error_bound;
  - "ellipsoid": an invariant ellipsoid of (15) with ||dw/dt|| <= alpha (S-procedure LMI),
    limsup ||x|| <= alpha sqrt(lambda_max(Q_xx)), usually tighter.
  ``state_bound`` is the smallest verified one; ``state_bounds`` lists each.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, overload

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from . import lmi
from .arguments import checked, optional, real
from .design import Design
from .errors import InfeasibleError, InputError, SolverError, option
from .exact_matching import in_range_exactly, residual_is_rounding, residual_is_zero
from .l1_bound import l1_lyapunov
from .lyapunov import solve_lyapunov
from .verify import (
    TINY,
    UP,
    Enclosure,
    U,
    exact,
    is_positive_definite,
    max_eig_upper,
    min_eig_lower,
    norm2_upper,
)

__all__ = [
    "Certificate",
    "CertificateArrays",
    "DecayBound",
    "DecayBounds",
    "certify",
    "certify_arrays",
    "decay_bound",
    "decay_bounds",
    "lyapunov_many",
    "verify_decay",
    "verify_ellipsoid",
]

if TYPE_CHECKING:
    from .discrete import DiscreteCertificate, DiscreteDesign, DiscreteSchedule
    from .discrete.scheduled import DiscreteScheduleCertificate

Array = NDArray[np.float64]
Search = Literal["full", "coarse", "none"]

_GOLD = (math.sqrt(5.0) - 1.0) / 2.0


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
        return self.M / abs(self.beta) if self.verified and self.beta < 0 else math.inf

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


@dataclass(frozen=True)
class DecayBounds:
    """A stack of :class:`DecayBound` (arrays with the stack's length first)."""

    M: Array
    beta: Array
    P: Array
    margin: Array
    p_min: Array
    verified: NDArray[np.bool_]
    method: tuple[str, ...]

    @property
    def ratio(self) -> Array:
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.verified & (self.beta < 0), self.M / np.abs(self.beta), np.inf)

    def at(self, k: int) -> DecayBound:
        return DecayBound(
            float(self.M[k]),
            float(self.beta[k]),
            self.P[k],
            float(self.margin[k]),
            float(self.p_min[k]),
            bool(self.verified[k]),
            self.method[k],
        )

    def better(self, other: DecayBounds) -> DecayBounds:
        """Elementwise the one with the smaller proven M / |beta|."""
        take = other.ratio < self.ratio

        def pick(a: Any, b: Any) -> Any:
            shape = (-1,) + (1,) * (np.ndim(a) - 1)
            return np.where(take.reshape(shape), b, a)

        return DecayBounds(
            pick(self.M, other.M),
            pick(self.beta, other.beta),
            pick(self.P, other.P),
            pick(self.margin, other.margin),
            pick(self.p_min, other.p_min),
            pick(self.verified, other.verified),
            tuple(o if t else s for s, o, t in zip(self.method, other.method, take, strict=True)),
        )

    def merge(self, idx: NDArray[np.intp], other: DecayBounds) -> DecayBounds:
        """These bounds with entries ``idx`` replaced by ``other`` where it is better."""
        sub = DecayBounds(
            self.M[idx],
            self.beta[idx],
            self.P[idx],
            self.margin[idx],
            self.p_min[idx],
            self.verified[idx],
            tuple(self.method[i] for i in idx),
        ).better(other)
        M, beta, P = self.M.copy(), self.beta.copy(), self.P.copy()
        margin, p_min, ver = self.margin.copy(), self.p_min.copy(), self.verified.copy()
        methods = list(self.method)
        M[idx], beta[idx], P[idx], margin[idx], p_min[idx], ver[idx] = (
            sub.M,
            sub.beta,
            sub.P,
            sub.margin,
            sub.p_min,
            sub.verified,
        )
        for j, i in enumerate(idx):
            methods[i] = sub.method[j]
        return DecayBounds(M, beta, P, margin, p_min, ver, tuple(methods))

    @staticmethod
    def single(
        M: float, beta: float, P: Array, margin: float, p_min: float, verified: bool, method: str
    ) -> DecayBounds:
        return DecayBounds(
            np.array([M]),
            np.array([beta]),
            P[None],
            np.array([margin]),
            np.array([p_min]),
            np.array([verified]),
            (method,),
        )


def _estimate(F: Array, P: Array) -> tuple[Array, Array]:
    """Float estimates of the (beta, M) that P proves for F: lambda_max(F'P + PF, P) / 2, sqrt(cond P)."""
    with np.errstate(all="ignore"):
        lam, V = np.linalg.eigh(0.5 * (P + P.transpose(0, 2, 1)))
        ok = np.isfinite(lam).all(axis=-1) & (lam[..., 0] > 1e-300)
        ok &= lam[..., 0] > 1e-15 * np.abs(lam[..., -1])
        inv_sqrt = np.where(ok[..., None], 1.0 / np.sqrt(np.where(ok[..., None], lam, 1.0)), 0.0)
        W = V * inv_sqrt[..., None, :]  # P^-1/2 = V diag(lam^-1/2) V'
        S = W @ V.transpose(0, 2, 1)
        G = F.transpose(0, 2, 1) @ P + P @ F
        C = S @ G @ S
        beta = np.linalg.eigvalsh(0.5 * (C + C.transpose(0, 2, 1)))[..., -1] / 2.0
        M = np.sqrt(lam[..., -1] / np.where(ok, lam[..., 0], np.nan))
    return np.where(ok, beta, np.nan), np.where(ok, M, np.nan)


def verify_decay(F: Enclosure, P: Array, method: str = "") -> DecayBounds:
    """The tightest (M, beta) each P proves for every F in the enclosure (stacks (N, n, n)).

    beta is the float estimate lambda_max(F'P + PF, P) / 2 raised by a slack covering the
    enclosure's radius and rounding, then proven: 2 beta P - F'P - PF > 0 and P > 0 by
    :func:`qfi_opt.verify.min_eig_lower`.
    """
    P = 0.5 * (P + P.transpose(0, 2, 1))
    N = P.shape[0]
    p_lo = min_eig_lower(P)
    p_hi = max_eig_upper(P)
    Pe = exact(P)
    G = (F.T @ Pe + Pe @ F).sym()
    beta0, _ = _estimate(F.mid, P)
    with np.errstate(all="ignore"):
        grad = np.sqrt(np.square(G.rad).sum(axis=(1, 2))) + 1e-12 * np.abs(G.mid).max(axis=(1, 2))
        slack = (
            1e-9 * np.abs(beta0) + 1.5 * grad / (2.0 * np.where(p_lo > 0, p_lo, np.nan)) + 1e-300
        )
    beta = np.full(N, np.nan)
    low = np.full(N, -np.inf)
    todo = (p_lo > 0) & np.isfinite(beta0) & np.isfinite(slack)
    for _ in range(8):
        if not todo.any():
            break
        idx = np.flatnonzero(todo)
        b = beta0[idx] + slack[idx]
        S = Enclosure(Pe.mid[idx], Pe.rad[idx]).scale(2.0 * b) - Enclosure(G.mid[idx], G.rad[idx])
        lw = min_eig_lower(S)
        good = lw > 0
        beta[idx[good]], low[idx[good]] = b[good], lw[good]
        todo[idx[good]] = False
        slack[idx[~good]] *= 10.0
    with np.errstate(all="ignore"):
        M = np.maximum(np.sqrt(p_hi / p_lo) * UP, 1.0)
        verified = np.isfinite(beta) & (beta < 0) & (p_lo > 0) & np.isfinite(M)
        margin = np.where(verified, low / p_hi, -np.inf)
    return DecayBounds(
        np.where(verified, M, np.inf),
        np.where(np.isfinite(beta), beta, np.inf),
        P,
        margin,
        p_lo,
        verified,
        (method,) * N,
    )


def _abscissa(F: Array) -> Array:
    return np.linalg.eigvals(F).real.max(axis=-1)


def lyapunov_many(F: Array) -> Array:
    """P with F'P + PF = -I for each F of the stack (:func:`qfi_opt.lyapunov.solve_lyapunov`);
    NaN where singular."""
    n = F.shape[-1]
    return solve_lyapunov(np.asarray(F, dtype=np.float64).transpose(0, 2, 1), -np.eye(n))


def _search(value: Any, grid: Array, steps: int, lo_end: float, hi_end: float) -> None:
    """Lockstep 1-D search of a per-instance objective: scan ``grid`` (shared by all instances),
    then ``steps`` golden-section steps in each instance's bracket around its best grid value.

    ``value(x)`` takes one abscissa per instance and returns the objectives; it keeps the best
    candidate itself (so nothing is evaluated twice on purpose).
    """
    vals = np.array([value(np.full(value.size, g)) for g in grid])
    if steps == 0:
        return
    k = np.argmin(vals, axis=0)
    lo = np.where(k > 0, grid[np.maximum(k - 1, 0)], lo_end)
    hi = np.where(k + 1 < grid.size, grid[np.minimum(k + 1, grid.size - 1)], hi_end)
    a, b = hi - _GOLD * (hi - lo), lo + _GOLD * (hi - lo)
    fa, fb = value(a), value(b)
    for _ in range(steps):  # one new point per step and instance
        left = fa < fb
        hi, lo = np.where(left, b, hi), np.where(left, lo, a)
        new_a = np.where(left, hi - _GOLD * (hi - lo), b)
        new_b = np.where(left, a, lo + _GOLD * (hi - lo))
        fp = value(np.where(left, new_a, new_b))
        fa, fb = np.where(left, fp, fb), np.where(left, fa, fp)
        a, b = new_a, new_b


#: Lyapunov-equation candidates of the decay search: P with (F - beta I)'P + P(F - beta I) = -I
#: at beta = theta s (s the spectral abscissa) for theta on this grid; they also locate the theta
#: around which the decay-rate LMI is solved.
_LYAP_THETA = np.linspace(0.04, 0.96, 24)
#: The decay-rate LMI is solved at three values of theta this far apart around the best
#: Lyapunov-equation theta.
_REFINE_STEP = 0.1
_THETA_LO, _THETA_HI = 0.005, 0.995
#: Up to this size (an SDP costs about a millisecond) the decay-rate LMI is searched over theta
#: by a scan of ``_THETA_GRID`` and ``_THETA_STEPS`` golden-section steps (24 solves); above it
#: (mid-size plants, where each solve costs about as much as everything else together) by
#: :func:`_refine` around the best Lyapunov-equation theta (3 solves).
_GOLDEN_MAX_N = 6
_THETA_GRID = np.array([0.05, 0.2, 0.4, 0.6, 0.75, 0.87, 0.95, 0.99])
_THETA_STEPS = 14
#: A "coarse" search runs the full one at this many anchors and interpolates their best theta.
_ANCHORS = 3


class _DecaySearch:
    """The decay-rate LMI at beta = theta s for a stack, keeping each instance's best P."""

    def __init__(self, F: Array, s: Array):
        self.F, self.s, self.size = F, s, F.shape[0]
        self.est = np.full(self.size, np.inf)
        self.theta = np.full(self.size, np.nan)
        self.P = np.broadcast_to(np.eye(F.shape[1]), F.shape).copy()
        self.solves = 0

    def __call__(self, theta: Array, only: NDArray[np.bool_] | None = None) -> Array:
        """M / |beta| (float estimate) of the LMI's P at each theta (inf where not solved);
        ``only``: solve for these instances alone (the others get inf)."""
        sel = np.arange(self.size) if only is None else np.flatnonzero(only)
        r = np.full(self.size, np.inf)
        if sel.size == 0:
            return r
        F, th = self.F[sel], theta[sel]
        res = lmi.decay_lmi(F, th * self.s[sel])
        self.solves += 1
        P = res.values["P"]
        beta, M = _estimate(F, P)
        with np.errstate(invalid="ignore", divide="ignore"):
            rs = np.where(res.ok & (beta < 0), M / np.abs(beta), np.inf)
        rs = np.where(np.isfinite(rs), rs, np.inf)
        better = rs < self.est[sel]
        k = sel[better]
        self.est[k], self.P[k], self.theta[k] = rs[better], P[better], th[better]
        r[sel] = rs
        return r


def _shifted_lyapunov(F: Array, s: Array) -> tuple[Array, Array]:
    """The best Lyapunov-equation candidate of each F (N, n, n) over ``_LYAP_THETA``, by float
    estimate of M / |beta|: its P (N, n, n) and its theta (N,) (nan where none is finite)."""
    N, n, _ = F.shape
    G = _LYAP_THETA.size
    eye = np.eye(n)
    Fs = F[:, None] - (_LYAP_THETA[None, :, None, None] * s[:, None, None, None]) * eye
    P = solve_lyapunov(Fs.transpose(0, 1, 3, 2).reshape(N * G, n, n), -eye)
    finite = np.isfinite(P).all(axis=(1, 2))
    P[~finite] = eye
    beta, M = _estimate(np.repeat(F, G, axis=0), P)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(finite & (beta < 0), M / np.abs(beta), np.inf)
    r = np.where(np.isfinite(r), r, np.inf).reshape(N, G)
    k = np.argmin(r, axis=1)
    theta = np.where(np.isfinite(r[np.arange(N), k]), _LYAP_THETA[k], np.nan)
    return P.reshape(N, G, n, n)[np.arange(N), k], theta


def _refine(run: _DecaySearch, theta0: Array) -> None:
    """Three decay-rate LMI solves per instance: at theta0 (its best Lyapunov-equation theta;
    0.5 where none) and ``_REFINE_STEP`` either side (the Lyapunov-equation theta is within a
    step of the LMI's best theta on the plants tried, and the LMI's M / |beta| is flat there)."""
    h = _REFINE_STEP
    mid = np.clip(np.where(np.isfinite(theta0), theta0, 0.5), _THETA_LO + h, _THETA_HI - h)
    for x in (mid, mid - h, mid + h):
        run(x)


def _balancing(mid: Array) -> Array:
    """Powers of 2 d (N, n) balancing each matrix (scipy.linalg.matrix_balance, scaling only);
    d = 1 for a matrix with a non-finite entry."""
    N, n, _ = mid.shape
    d = np.ones((N, n))
    for k in np.flatnonzero(np.isfinite(mid).all(axis=(1, 2))):
        with np.errstate(invalid="ignore"):  # scipy casts the (unused) scale vector to int
            _, (d[k], _) = scipy.linalg.matrix_balance(mid[k], permute=False, separate=True)
    return d


def _similar(F: Enclosure, d: Array) -> tuple[Enclosure, NDArray[np.bool_]]:
    """D^-1 F D for D = diag(d), d powers of 2, and where that is exact (F itself elsewhere).

    A product by a power of 2 is exact unless it under- or overflows, which the exact round trip
    detects; so the enclosure returned contains D^-1 X D for every X in F where ``ok``.
    """
    with np.errstate(all="ignore"):
        r = d[:, None, :] / d[:, :, None]
        mid, rad = F.mid * r, F.rad * r
        ok = (mid / r == F.mid).all(axis=(1, 2)) & (rad / r == F.rad).all(axis=(1, 2))
    keep = ok[:, None, None]
    return Enclosure(np.where(keep, mid, F.mid), np.where(keep, rad, F.rad)), ok


def _balance(F: Enclosure) -> tuple[Enclosure, Array]:
    """D^-1 F D for D = diag(d) balancing each midpoint; d = 1 where the scaling would not be
    exact, so the enclosure returned contains D^-1 X D for every X in F."""
    d = _balancing(F.mid)
    Fb, ok = _similar(F, d)
    d[~ok] = 1.0
    return Fb, d


def _unbalance(b: DecayBounds, d: Array) -> DecayBounds:
    """The bounds of D^-1 F D mapped back to F (D = diag(d), powers of 2).

    ||exp(F t)|| = ||D exp(F_b t) D^-1|| <= kappa M_b e^{beta t}, kappa = max d / min d; the
    Lyapunov matrix is P = D^-1 P_b D^-1 (F'P + PF - 2 beta P = D^-1 (...)_b D^-1), so
    lambda_min(P) >= p_min_b / max(d)^2 and the margin is at least margin_b / kappa^2.
    """
    dmax, dmin = d.max(axis=1), d.min(axis=1)
    kappa = dmax / dmin
    with np.errstate(all="ignore"):
        M = b.M * kappa
        verified = b.verified & np.isfinite(M)
        return DecayBounds(
            np.where(verified, M, np.inf),
            b.beta,
            b.P / (d[:, :, None] * d[:, None, :]),
            np.where(verified, b.margin / kappa / kappa * (1.0 - 4 * 2.0**-53) - TINY, -np.inf),
            b.p_min / dmax / dmax * (1.0 - 4 * 2.0**-53) - TINY,
            verified,
            tuple(f"{m} (balanced coordinates)" for m in b.method),
        )


def decay_bounds(F: Enclosure, *, search: Search = "full") -> DecayBounds:
    """(M, beta) with ||exp(F_k t)|| <= M_k e^{beta_k t}, M / |beta| as small as found, proven.

    Candidates: P = I (proves M = 1 when the symmetric part of F is negative definite; optimal
    when it proves beta = the spectral abscissa s), the Lyapunov equation's P (F'P + PF = -I),
    the Lyapunov equations' P at beta = theta s ((F - beta I)'P + P(F - beta I) = -I for 24
    values of theta in (0, 1), :func:`_shifted_lyapunov`), and the decay-rate LMI (smallest
    cond(P) at a fixed beta): "full" scans 8 values of theta and refines by golden section (14
    steps) for n <= 6, and for larger n solves it three times per instance around the best
    Lyapunov-equation theta (:func:`_refine`: three values of theta 0.1 apart); "coarse" runs the full search at 3 anchors of the stack and one LMI solve per instance at the
    anchors' interpolated best theta; "none" only P = I and F'P + PF = -I. The search ranks
    candidates by float estimates; every candidate kept is verified rigorously. Matrices that are
    not Hurwitz come back unverified.

    A Hurwitz matrix for which nothing verifies (a badly scaled one: its Lyapunov matrices are
    too ill-conditioned for a float64 proof) is certified in balanced coordinates D^-1 F D
    (:func:`_balance`), with M multiplied by cond(D) (:func:`_unbalance`).
    """
    best = _decay_bounds(F, search)
    retry = np.flatnonzero(~best.verified & (_abscissa(F.mid) < 0))
    if retry.size == 0:
        return best
    Fb, d = _balance(Enclosure(F.mid[retry], F.rad[retry]))
    scaled = (d != 1.0).any(axis=1)
    if not scaled.any():
        return best
    idx = retry[scaled]
    sub = _decay_bounds(Enclosure(Fb.mid[scaled], Fb.rad[scaled]), search)
    return best.merge(idx, _unbalance(sub, d[scaled]))


def _decay_bounds(F: Enclosure, search: Search) -> DecayBounds:
    """The search of :func:`decay_bounds` in the given coordinates."""
    N, n, _ = F.mid.shape
    s = _abscissa(F.mid)
    best = verify_decay(F, np.broadcast_to(np.eye(n), (N, n, n)).copy(), "identity")

    def unfinished() -> NDArray[np.bool_]:
        return (s < 0) & ~(best.verified & (best.ratio <= (1.0 + 1e-6) / np.abs(s)))

    if not unfinished().any():
        return best
    # the Lyapunov equation's P: a certificate even where the LMI solver struggles
    P_lyap = lyapunov_many(F.mid)
    P_lyap[~np.isfinite(P_lyap).all(axis=(1, 2))] = np.eye(n)
    best = best.better(verify_decay(F, P_lyap, "Lyapunov equation"))
    idx = np.flatnonzero(unfinished())
    if search == "none" or idx.size == 0:
        return best
    Fi = Enclosure(F.mid[idx], F.rad[idx])
    run = _DecaySearch(Fi.mid, s[idx])
    if search == "full" or idx.size <= 2 * _ANCHORS:
        P_shift, theta0 = _shifted_lyapunov(Fi.mid, s[idx])
        best = best.merge(idx, verify_decay(Fi, P_shift, "Lyapunov equation (shifted)"))
        _lmi_search(run, theta0)
    else:
        anchors = np.unique(np.linspace(0, idx.size - 1, _ANCHORS).round().astype(int))
        probe = _DecaySearch(run.F[anchors], run.s[anchors])
        _lmi_search(probe, _shifted_lyapunov(probe.F, probe.s)[1] if n > _GOLDEN_MAX_N else None)
        ok = np.isfinite(probe.theta)
        theta = (
            np.interp(np.arange(idx.size), anchors[ok], probe.theta[ok])
            if ok.any()
            else np.full(idx.size, 0.6)
        )
        run(theta)
    return best.merge(idx, verify_decay(Fi, run.P, "decay-rate LMI"))


def _lmi_search(run: _DecaySearch, theta0: Array | None) -> None:
    """The decay-rate LMI over theta: golden section up to ``_GOLDEN_MAX_N``, else
    :func:`_refine` around theta0 (the best Lyapunov-equation theta of each instance)."""
    if run.F.shape[1] <= _GOLDEN_MAX_N or theta0 is None:
        _search(run, _THETA_GRID, _THETA_STEPS, 0.0, 0.999)
    else:
        _refine(run, theta0)


def decay_bound(F_enc: Enclosure, *, search: bool = True) -> DecayBound:
    """One matrix: (M, beta) as in :func:`decay_bounds`; raises when F is not Hurwitz or nothing verifies."""
    F = Enclosure(F_enc.mid[None], F_enc.rad[None])
    s = float(_abscissa(F.mid)[0])
    if not s < 0:
        raise InfeasibleError(
            f"the matrix is not Hurwitz (spectral abscissa {s:.6g}); no (M, beta) exists"
        )
    out = decay_bounds(F, search="full" if search else "none").at(0)
    if not out.verified:
        raise SolverError(
            "no decay-rate certificate verified for a Hurwitz matrix (the LMI solutions failed the "
            "exact re-check); the plant may be badly scaled: rescale its states"
        )
    return out


@dataclass(frozen=True)
class Ellipsoids:
    """Invariant ellipsoids of (15) per unit alpha: proven limsup ||x|| (``gain``), Q and rate."""

    gain: Array
    Q: Array
    rate: Array


def ellipsoid_Q(F: Array, lam: Array, n: int, eps: float = 1e-8) -> Array:
    """The smallest Q of the invariant-ellipsoid LMI of z' = F z + G d at rate lam, G = [0; -I].

    Q >> 0 with [[F Q + Q F' + lam Q, G], [G', -lam I]] << 0 makes V = z'Q^-1 z satisfy
    V' <= -lam (V - ||d||^2) (S-procedure), so ||x|| <= sqrt(lambda_max(Q_xx)) ultimately for
    ||d|| <= 1. By the Schur complement the LMI reads (F + lam/2) Q + Q (F + lam/2)' + G G'/lam
    << 0, whose solutions all dominate the Lyapunov equation's solution: solving
    (F + lam/2) Q + Q (F + lam/2)' = -(G G' + eps I)/lam (eps > 0 for strictness: 1e-8, or more
    to leave room for an enclosure's radius) gives the LMI's optimum at this rate in closed form.
    Stacks: F (N, nz, nz), lam (N,).
    """
    nz = F.shape[1]
    nw = nz - n
    G = np.vstack([np.zeros((n, nw)), -np.eye(nw)])
    Ft = F + 0.5 * lam[:, None, None] * np.eye(nz)
    with np.errstate(all="ignore"):
        C = -(G @ G.T + eps * np.eye(nz))[None] / lam[:, None, None]
    return solve_lyapunov(Ft, C)


#: Strictness margins tried, in turn, when a candidate ellipsoid does not verify (the first is
#: the search's own; larger ones make room for an enclosure's radius, for a slightly larger Q).
_ELLIPSOID_EPS = (1e-8, 1e-4, 1e-2, 1e-1, 1.0)
#: Ellipsoid search: lam = rate * g on this (log-spaced) grid in (0, 2), then golden steps.
_LAM_GRID = np.log(np.geomspace(0.02, 1.98, 9))
_LAM_STEPS = 12


def ellipsoid_bounds(
    Acl: Enclosure, n: int, *, search: Search = "full", lam: Array | None = None
) -> Ellipsoids:
    """The invariant-ellipsoid state bound of z' = Acl z + G dw/dt, ||dw/dt|| <= 1, G = [0; -I].

    lam is searched in (0, 2 |s|), s the spectral abscissa of Acl (log scale: 9 values and 12
    golden steps; "coarse" is the same, the Lyapunov solves are cheap), Q from
    :func:`ellipsoid_Q`; the best candidate is verified rigorously: Q > 0 and
    -[[Acl Q + Q Acl' + lam Q, G], [G', -lam I]] > 0 for every Acl in the enclosure.
    ``lam`` given (one rate per instance) skips the search.

    A Hurwitz instance for which nothing verifies (badly scaled states: Q too ill-conditioned
    for a float64 proof) is retried in balanced coordinates z = D z_b, D = diag(D_x, I): if Q_b
    satisfies the LMI for D^-1 Acl D, then Q = D Q_b D satisfies it for Acl (a congruence; G is
    unchanged as D is I on the disturbance), and the bound is derived from that Q.
    """
    out = _ellipsoid_bounds(Acl, n, search, lam)
    retry = np.flatnonzero(~np.isfinite(out.gain) & (_abscissa(Acl.mid) < 0))
    if retry.size == 0 or search == "none":
        return out
    nz = Acl.mid.shape[1]
    d = np.ones((retry.size, nz))
    d[:, :n] = _balancing(Acl.mid[retry][:, :n, :n])
    Ab, ok = _similar(Enclosure(Acl.mid[retry], Acl.rad[retry]), d)
    use = ok & (d != 1.0).any(axis=1)
    if not use.any():
        return out
    idx, d = retry[use], d[use]
    sub = _ellipsoid_bounds(
        Enclosure(Ab.mid[use], Ab.rad[use]), n, search, None if lam is None else lam[idx]
    )
    with np.errstate(all="ignore"):
        DD = d[:, :, None] * d[:, None, :]
        Q = sub.Q * DD
        proven = np.isfinite(sub.gain) & (Q / DD == sub.Q).all(axis=(1, 2))  # D Q_b D exact
        bound = np.sqrt(np.maximum(max_eig_upper(Q[:, :n, :n]), 0.0)) * UP
    gain, Q_all, rate = out.gain.copy(), out.Q.copy(), out.rate.copy()
    gain[idx] = np.where(proven, bound, np.inf)
    Q_all[idx] = np.where(proven[:, None, None], Q, Q_all[idx])
    rate[idx] = np.where(proven, sub.rate, np.nan)
    return Ellipsoids(gain, Q_all, rate)


def verify_ellipsoid(A: Enclosure, G: Array, Q: Array, lam: Array) -> NDArray[np.bool_]:
    """True where the ellipsoid {z' Q^-1 z <= 1} is proven to hold the reachable set of
    z' = A z + G d, ||d|| <= 1, from z(0) = 0, for every A of the (stacked) enclosure: Q > 0 and
    -[[A Q + Q A' + lam Q, G], [G', -lam I]] > 0, proven in interval arithmetic (by Schur's
    complement A'P + P A + lam P + P G G' P / lam < 0 for P = Q^-1, so V = z' P z has
    V' <= lam (||d||^2 - V) <= lam (1 - V) and V(t) <= 1 - e^{-lam t} from V(0) = 0); False where
    Q or lam is not finite or lam <= 0."""
    K, nz, _ = A.mid.shape
    nw = G.shape[-1]
    lam = np.asarray(lam, dtype=np.float64).reshape(K)
    good = np.isfinite(Q).all(axis=(1, 2)) & np.isfinite(lam) & (lam > 0)
    Q = np.where(good[:, None, None], Q, 0.0)
    lam = np.where(good, lam, 1.0)
    Qe = exact(Q)
    AQ = A @ Qe
    top = AQ + AQ.T + Qe.scale(lam)
    mid = np.zeros((K, nz + nw, nz + nw))
    rad = np.zeros_like(mid)
    mid[:, :nz, :nz], rad[:, :nz, :nz] = top.mid, top.rad
    mid[:, :nz, nz:], mid[:, nz:, :nz] = G, np.swapaxes(G, -1, -2)
    mid[:, nz:, nz:] = -lam[:, None, None] * np.eye(nw)
    return good & is_positive_definite(Enclosure(-mid, rad)) & (min_eig_lower(Q) > 0)


def _ellipsoid_bounds(Acl: Enclosure, n: int, search: Search, lam: Array | None) -> Ellipsoids:
    """The search and proof of :func:`ellipsoid_bounds` in the given coordinates."""
    N, nz, _ = Acl.mid.shape
    nw = nz - n
    gain = np.full(N, np.inf)
    Q_best = np.broadcast_to(np.eye(nz), (N, nz, nz)).copy()
    lam_best = np.full(N, np.nan)
    s = _abscissa(Acl.mid)
    if search == "none" or not (s < 0).any():
        return Ellipsoids(gain, Q_best, lam_best)
    est = np.full(N, np.inf)
    rate = np.where(s < 0, -s, 1.0)

    def value(loglam: Array) -> Array:
        lam = rate * np.exp(loglam)
        Q = ellipsoid_Q(Acl.mid, lam, n)
        with np.errstate(invalid="ignore"):
            lam_Q = np.linalg.eigvalsh(np.where(np.isfinite(Q), Q, 0.0))
            t = np.where(
                np.isfinite(Q).all(axis=(1, 2)) & (lam_Q[:, 0] > 0),
                np.linalg.eigvalsh(Q[:, :n, :n])[:, -1],
                np.inf,
            )
        t = np.where(s < 0, t, np.inf)
        better = t < est
        est[better], Q_best[better], lam_best[better] = t[better], Q[better], lam[better]
        return t

    value.size = N  # type: ignore[attr-defined]
    if lam is None:
        _search(value, _LAM_GRID, _LAM_STEPS, math.log(0.005), math.log(1.999))
    else:
        given = np.where(np.isfinite(lam) & (lam > 0), lam, np.nan)
        value(np.log(given / rate))
    # verify at the best rate; where the enclosure's radius defeats the tight Q, retry with a
    # Q that leaves more room (a larger eps: a slightly larger ellipsoid)
    G = np.vstack([np.zeros((n, nw)), -np.eye(nw)])
    todo = np.isfinite(lam_best)
    for eps in _ELLIPSOID_EPS:
        if not todo.any():
            break
        idx = np.flatnonzero(todo)
        lam = lam_best[idx]
        A = Enclosure(Acl.mid[idx], Acl.rad[idx])
        Q = Q_best[idx] if eps == _ELLIPSOID_EPS[0] else ellipsoid_Q(A.mid, lam, n, eps)
        if not np.all(np.isfinite(Q)):
            Q = np.where(np.isfinite(Q), Q, 0.0)
        proven = verify_ellipsoid(A, G, Q, lam)
        bound = np.sqrt(np.maximum(max_eig_upper(Q[:, :n, :n]), 0.0)) * UP
        gain[idx[proven]] = bound[proven]
        Q_best[idx[proven]] = Q[proven]
        todo[idx[proven]] = False
    return Ellipsoids(gain, Q_best, np.where(np.isfinite(gain), lam_best, np.nan))


def _inf_norm_upper(E: Enclosure) -> Array:
    """An upper bound on the induced infinity norm (max row sum) of every matrix in E."""
    big = np.abs(E.mid) + E.rad
    return big.sum(axis=-1).max(axis=-1) * (1.0 + 2 * big.shape[-1] * 2.0**-53) + 1e-300


def _expm_step(A: Enclosure, h: Array, order: int = 18) -> tuple[Enclosure, Enclosure]:
    """Enclosures of exp(A h) and of exp(A tau) for every tau in [0, h] (stacks, h per matrix).

    Taylor series to ``order`` with the remainder bound ||Ah||^{k+1} / (k+1)! / (1 - ||Ah|| / (k+2))
    on every entry (||.|| the infinity norm; the caller keeps ||A h|| <= 1/2, and where
    ||A h|| >= k + 2, for which the bound does not hold, the enclosures are unbounded).
    """
    N, n, _ = A.mid.shape
    Ah = A.scale(h)
    nrm = _inf_norm_upper(Ah)
    term = exact(np.broadcast_to(np.eye(n), (N, n, n)).copy())
    full = term
    hull = Enclosure(term.mid.copy(), term.rad.copy())
    for j in range(1, order + 1):
        term = (term @ Ah).scale(1.0 / j)
        full = full + term
        # tau^j / h^j ranges over [0, 1]: term * [0, 1] = term/2 +- |term|/2
        half = np.abs(term.mid) * 0.5 + term.rad
        hull = hull + Enclosure(0.5 * term.mid, half)
    with np.errstate(all="ignore"):
        rem = nrm ** (order + 1) / math.factorial(order + 1) / (1.0 - nrm / (order + 2)) * 1.01
    rem = np.where(nrm < order + 2, rem + 1e-300, np.inf)
    widen = rem[:, None, None] * np.ones((1, n, n))
    return Enclosure(full.mid, full.rad + widen), Enclosure(hull.mid, hull.rad + widen)


#: Steps of the L1 bound's enclosure of [0, T] (at least; more when ||A|| T needs them).
L1_STEPS = 1500
#: An instance that would need more steps than this (a stiff loop: large ||A|| T) gets no L1
#: bound (inf) rather than an endless computation.
L1_MAX_STEPS = 20000


def l1_gains(
    A: Enclosure,
    G: Array,
    C: Array,
    decay: DecayBounds,
    *,
    steps: int = L1_STEPS,
    method: Literal["lyapunov", "entrywise"] = "lyapunov",
) -> Array:
    """Proven upper bounds on int_0^inf ||C exp(A s) G|| ds for each A of the stack.

    For z' = A z + G d with ||d|| <= 1, this bounds sup ||C z|| from z(0) = 0: the tightest bound
    of this kind (the reachable worst case is sup_c int ||G' exp(A' s) C' c|| ds for unit c),
    up to its Riemann-sum error (about 1e-3 relative).
    On [0, T] the integrand is enclosed step by step: on [k h, (k+1) h],
    C exp(A s) G lies in C exp(A k h) exp(A [0, h]) G (Taylor enclosures of exp(A h) and of its
    hull over [0, h]), so the step contributes at most h times the largest norm in that
    enclosure (an upper Riemann sum). The tail beyond T is at most ||C|| M / |beta|
    ||exp(A T) G|| by the decay certificate ||exp(A s)|| <= M e^{beta s} of A; T is chosen so
    that M e^{beta T} = 1e-4. The decay certificate is not taken on trust: (M, beta) are
    re-proven from its Lyapunov matrix P for A (:func:`verify_decay`). inf where that fails, or
    where the loop is so stiff that more than L1_MAX_STEPS steps would be needed.

    ``method="lyapunov"`` (default) carries exp(A k h) as float matrices with one error radius
    in the norm of P (:func:`qfi_opt.l1_bound.l1_lyapunov`: no wrapping, a second-order step bound and a horizon
    that stops once the tail is negligible) and falls back
    to the entrywise interval powers of exp(A h) where that gives nothing finite;
    ``"entrywise"`` uses the interval powers alone (their radii wrap for a non-normal A).
    """
    N = A.mid.shape[0]
    out = np.full(N, np.inf)
    decay = verify_decay(A, decay.P, "L1 tail")
    ok = decay.verified & (decay.beta < 0)
    if not ok.any():
        return out
    with np.errstate(all="ignore"):
        T_all = np.log(1e4 * decay.M) / np.abs(decay.beta)
        need = np.ceil(2.0 * _inf_norm_upper(A) * T_all)  # steps that keep ||A h|| <= 1/2
    ok &= np.isfinite(T_all) & (T_all > 0)
    if method == "lyapunov" and ok.any():
        i = np.flatnonzero(ok)
        out[i] = l1_lyapunov(
            Enclosure(A.mid[i], A.rad[i]),
            C,
            G,
            decay.M[i],
            decay.beta[i],
            decay.P[i],
            T_all[i],
            steps=steps,
            max_steps=L1_MAX_STEPS,
        )
    # the entrywise interval powers where the Lyapunov-norm radius gave nothing finite
    idx = np.flatnonzero(ok & ~np.isfinite(out) & np.isfinite(need) & (need <= L1_MAX_STEPS))
    if idx.size == 0:
        return out
    Ak = Enclosure(A.mid[idx], A.rad[idx])
    steps = max(steps, int(need[idx].max()))
    h = T_all[idx] / steps
    E, hull = _expm_step(Ak, h)
    out[idx] = _l1_entrywise(E, hull, C, G, decay.M[idx], decay.beta[idx], h, steps)
    return out


def _l1_entrywise(
    E: Enclosure, hull: Enclosure, C: Array, G: Array, M: Array, beta: Array, h: Array, steps: int
) -> Array:
    """The upper Riemann sum of :func:`l1_gains` with exp(A k h) enclosed by interval powers of
    E (sound, but the radii wrap for a non-normal A)."""
    nz = E.mid.shape[-1]
    CG, Gx = exact(C), exact(G)
    P = exact(np.broadcast_to(np.eye(nz), E.mid.shape).copy())  # exp(A k h)
    total = np.zeros(E.mid.shape[0])
    for _ in range(steps):
        total = total + h * norm2_upper(CG @ P @ hull @ Gx)
        P = P @ E
    tail = norm2_upper(CG) * M / np.abs(beta) * norm2_upper(P @ Gx)
    # the float sum of `steps` terms (each h * bound, one product) and the tail's three products
    # lose at most (steps + 5) u together (nonnegative terms, each addition <= u), covered
    # twice over
    res = (total + tail) * (1.0 + (steps + 8) * 2.0 * U)
    return np.where(np.isfinite(res), res, np.inf)


@dataclass(frozen=True)
class CertificateArrays:
    """Certificates of a stack of designs, per unit alpha (arrays with the stack's length first).

    ``error_gain`` = M / |beta| (error bound per unit alpha); ``cascade_gain``,
    ``ellipsoid_gain``: the state bounds per unit alpha; ``state_gain`` their minimum;
    ``mismatch_gain`` = M0 ||B Kw + Bw|| / |beta0| (multiplies ||w||max when mismatched).
    """

    observer: DecayBounds
    closed_loop: DecayBounds
    error_gain: Array
    cascade_gain: Array
    ellipsoid: Ellipsoids
    mismatch_gain: Array
    BKw_norm: Array
    verified: NDArray[np.bool_]
    error_l1_gain: Array
    state_l1_gain: Array
    error_dir_gain: Array
    state_dir_gain: Array

    @property
    def state_gain(self) -> Array:
        l1 = np.minimum(self.state_l1_gain, self.state_dir_gain)
        return np.minimum(np.minimum(self.cascade_gain, self.ellipsoid.gain), l1)


def certify_arrays(
    A: Array,
    B: Array,
    Bw: Array,
    K: Array,
    Kw: Array,
    L: Array,
    *,
    search: Search = "full",
    ellipsoid: bool = True,
    tight: bool = False,
) -> CertificateArrays:
    """Certify a stack of designs (arrays with the stack's length first), per unit alpha.

    ``tight`` also computes the L1 bounds of :func:`l1_gains` for the error and for the state of
    the closed loop (15), and their direction-wise refinements of
    :func:`qfi_opt.direction_bound.l1_direction_gains` (sup over unit c of int ||H(s)' c|| ds, the
    reachable worst case, instead of int ||H(s)|| ds; the tightest rigorous bounds here).
    """
    AK = exact(A) + exact(B) @ exact(K)
    F = -(exact(L) @ exact(Bw))
    BKw = exact(B) @ exact(Kw)
    obs = decay_bounds(F, search=search)
    cl = decay_bounds(AK, search=search)
    error_gain = np.where(obs.verified, obs.ratio * UP, np.inf)
    nbkw = norm2_upper(BKw)
    cascade = np.where(cl.verified, cl.ratio * nbkw * error_gain * UP, np.inf)
    mismatch = np.where(cl.verified, cl.ratio * norm2_upper(BKw + exact(Bw)) * UP, np.inf)
    N, n = A.shape[0], A.shape[1]
    nw = Bw.shape[2]
    mid = np.zeros((N, n + nw, n + nw))
    rad = np.zeros_like(mid)
    mid[:, :n, :n], rad[:, :n, :n] = AK.mid, AK.rad
    mid[:, :n, n:], rad[:, :n, n:] = BKw.mid, BKw.rad
    mid[:, n:, n:], rad[:, n:, n:] = F.mid, F.rad
    Acl = Enclosure(mid, rad)
    if ellipsoid and search != "none":
        ell = ellipsoid_bounds(Acl, n, search=search)
    else:
        ell = Ellipsoids(
            np.full(N, np.inf), np.zeros((N, n + Bw.shape[2], n + Bw.shape[2])), np.full(N, np.nan)
        )
    gains = {k: np.full(N, np.inf) for k in ("err_l1", "state_l1", "err_dir", "state_dir")}
    if tight:
        gains = _tight_gains(F, Acl, obs, n, search, ell)
    return CertificateArrays(
        obs,
        cl,
        error_gain,
        cascade,
        ell,
        mismatch,
        nbkw,
        obs.verified & cl.verified,
        gains["err_l1"],
        gains["state_l1"],
        gains["err_dir"],
        gains["state_dir"],
    )


def _tight_gains(
    F: Enclosure, Acl: Enclosure, obs: DecayBounds, n: int, search: Search, ell: Ellipsoids
) -> dict[str, Array]:
    """The L1 gains of :func:`l1_gains` and their direction-wise refinements
    (:func:`qfi_opt.direction_bound.l1_direction_gains`) for the error (eq. (5): F = -L Bw,
    G = -I, C = I) and the state of the closed loop (15) (z = [x; e], G = [0; -I], C = [I, 0];
    ell its invariant ellipsoids with their rates, for the direction-wise tail, where proven)."""
    from .direction_bound import l1_direction_gains

    nw = F.mid.shape[1]
    eye_w = np.eye(nw)
    cl_z = decay_bounds(Acl, search=search)  # a slow rate would need too many steps
    G = np.vstack([np.zeros((n, nw)), -eye_w])
    C = np.hstack([np.eye(n), np.zeros((n, nw))])
    err_dir = np.full(F.mid.shape[0], np.inf)
    if nw >= 2:  # one channel: the direction is +-1, the L1 bound itself
        err_dir = l1_direction_gains(F, -eye_w, eye_w, obs)
    return {
        "err_l1": l1_gains(F, -eye_w, eye_w, obs),
        "state_l1": l1_gains(Acl, G, C, cl_z),
        "err_dir": err_dir,
        "state_dir": l1_direction_gains(Acl, G, C, cl_z, Q=ell.Q, lam=ell.rate),
    }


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
    residual_gain : float
        M0 ||B Kw + Bw|| / |beta0| (proven upper bound): how much sup ||w|| itself adds to the
        ultimate ||x||. 0 when the float gains meet B Kw + Bw = 0 exactly (checked in rational
        arithmetic); otherwise the rounding residual of a matched design (~1e-16 relative), or
        the mismatch of a least-squares one. Included in the state bounds when w_max is given.
    error_bound_l1 : float or None
        With ``tight=True``: alpha times a proven bound on int ||exp(-L Bw s)|| ds, the tightest
        rigorous ultimate bound on ||e|| here (Theorem 1's alpha M / |beta| bounds that integral).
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
    residual_gain: float
    error_bound_l1: float | None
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
            # int_0^t e^{b0 (t-s)} e^{b s} ds = e^{m t} (1 - e^{-d t}) / d, m = max(b, b0),
            # d = |b - b0|: no cancellation at any gap (expm1), no overflow, t e^{m t} at d = 0
            d = abs(b - b0)
            phi = np.exp(max(b, b0) * t) * (-np.expm1(-d * t) / d if d > 0 else t)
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
                "error_bound_l1": self.error_bound_l1,
                "residual_gain": self.residual_gain,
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


def _residual_is_zero(design: Design) -> bool:
    """B Kw + Bw = 0 exactly for the float matrices (rational arithmetic)."""
    p = design.plant
    return residual_is_zero(p.B, design.Kw, p.Bw)


def _residual_bounds(
    design: Design, bounds: dict[str, float], residual_gain: float, w_max: float | None
) -> tuple[dict[str, float], list[str]]:
    """The state bounds with the effect of the matching residual r = B Kw + Bw (Theorem 2 (b)
    needs r = 0): included when w_max is given; stated when r is proven rounding
    (:func:`qfi_opt.exact_matching.residual_is_rounding`); otherwise no bound without w_max."""
    p = design.plant
    if w_max is not None:
        extra = _times(w_max, residual_gain)
        return {k: (v + extra) * UP for k, v in bounds.items()}, [
            f"the state bounds include {extra:.3g} for the residual of B Kw + Bw "
            f"under ||w|| <= w_max = {w_max:g}"
        ]
    exact_kw = in_range_exactly(p.B, p.Bw)
    if residual_is_rounding(p.B, design.Kw, p.Bw):
        where = "an exact Kw exists" if exact_kw else "Bw is in the range of B only to rounding"
        return bounds, [
            f"the state bounds hold up to {residual_gain:.3g} * sup||w||: the float gains "
            f"meet B Kw + Bw = 0 only to rounding ({where}; give {option('w_max')} to include it)"
        ]
    why = (
        "the float Kw's residual exceeds what rounding explains, although an exact Kw exists"
        if exact_kw
        else "Bw is not in the range of B"
    )
    return {k: math.inf for k in bounds}, [
        f"the disturbance is matched only to a relative residual "
        f"{design.matching_residual:.3g}, more than rounding ({why}): x depends on w itself, "
        f"so the state bound needs {option('w_max')}"
    ]


def _error_l1(arr: CertificateArrays, alpha: float, notes: list[str]) -> float:
    """alpha times the smaller of the error's L1 gain and its direction-wise refinement, with a
    note naming the refinement when it is the one used."""
    l1, by_dir = float(arr.error_l1_gain[0]), float(arr.error_dir_gain[0])
    if by_dir < l1:
        notes.append(
            "error_bound_l1 is the direction-wise L1 bound (sup over unit c of "
            "int ||exp(-Bw' L' s) c|| ds); the operator-norm one is "
            f"{_times(alpha, l1):.6g}"
        )
    return _times(alpha, min(l1, by_dir))


def _times(alpha: float, gain: float) -> float:
    """alpha * gain, rounded up; inf when the gain is not proven."""
    return alpha * gain * UP if math.isfinite(gain) else math.inf


def _checked_alpha(alpha: Any, w_max: float | None) -> float:
    """alpha (Assumption 1) and w_max as finite numbers >= 0, or InputError."""
    try:
        alpha = float(alpha)
    except (TypeError, ValueError):
        raise InputError(f"{option('alpha')} must be a number; got {alpha!r}") from None
    if not math.isfinite(alpha) or alpha < 0:
        raise InputError(
            f"{option('alpha')} (the bound on ||dw/dt||) must be finite and >= 0; got {alpha}"
        )
    if w_max is not None and (not math.isfinite(w_max) or w_max < 0):
        raise InputError(
            f"{option('w_max')} (the bound on ||w||) must be finite and >= 0; got {w_max}"
        )
    return alpha


@dataclass(frozen=True)
class _StateBounds:
    """The state bounds of one design (Theorem 2 (b) and its refinements), with their notes."""

    bounds: dict[str, float]
    notes: list[str]
    residual_gain: float
    Q_ell: Array | None
    rate: float | None


def _state_bounds(
    design: Design, arr: Any, alpha: float, w_max: float | None, *, ellipsoid: bool, tight: bool
) -> _StateBounds:
    """The cascade, L1 and ellipsoid state bounds of ``certify`` from its certified arrays, with
    the mismatch and the matching residual accounted for."""
    p = design.plant
    notes: list[str] = []
    bounds = {"cascade": _times(alpha, float(arr.cascade_gain[0]))}
    Q_ell: Array | None = None
    rate: float | None = None
    if not design.matched:
        r = float(norm2_upper(exact(p.B) @ exact(design.Kw) + exact(p.Bw)))
        notes.append(
            f"mismatched disturbance: ||B Kw + Bw|| = {r:.3g}, so x depends on w itself, not only "
            f"on dw/dt; the state bound needs {option('w_max')}"
        )
        if w_max is None:
            bounds["cascade"] = math.inf
        else:
            bounds["cascade"] = (
                bounds["cascade"] + _times(w_max, float(arr.mismatch_gain[0]))
            ) * UP
            notes.append(f"state bound assumes ||w|| <= w_max = {w_max:g}")
    if design.matched and tight:
        bounds["l1"] = _times(alpha, float(arr.state_l1_gain[0]))
        bounds["l1_direction"] = _times(alpha, float(arr.state_dir_gain[0]))
    if design.matched and ellipsoid:
        gain = float(arr.ellipsoid.gain[0])
        bounds["ellipsoid"] = _times(alpha, gain)
        if math.isfinite(gain):
            Q_ell, rate = arr.ellipsoid.Q[0], float(arr.ellipsoid.rate[0])
        else:
            notes.append("the invariant-ellipsoid LMI gave no verified bound")
    # Theorem 2 (b) needs B Kw + Bw = 0 exactly; the float gains meet it only to rounding, and
    # the residual r couples w itself into x: x' = (A + BK) x + B Kw e + r w. Its effect,
    # residual_gain * sup ||w|| (residual_gain = M0 ||r|| / |beta0|, proven), is part of the
    # claim: added to every state bound when w_max is given, stated otherwise.
    residual_gain = 0.0 if _residual_is_zero(design) else float(arr.mismatch_gain[0])
    if design.matched and residual_gain > 0:
        bounds, more = _residual_bounds(design, bounds, residual_gain, w_max)
        notes += more
    return _StateBounds(bounds, notes, residual_gain, Q_ell, rate)


@overload
def certify(
    design: Design,
    *,
    alpha: float,
    w_max: float | None = ...,
    ellipsoid: bool = ...,
    tight: bool = ...,
) -> Certificate: ...
@overload
def certify(
    design: DiscreteDesign,
    *,
    alpha: float,
    w_max: float | None = ...,
    ellipsoid: bool = ...,
    tight: bool = ...,
) -> DiscreteCertificate: ...
@overload
def certify(
    design: DiscreteSchedule,
    *,
    alpha: float,
    w_max: float | None = ...,
    ellipsoid: bool = ...,
    tight: bool = ...,
) -> DiscreteScheduleCertificate: ...
@checked(alpha=real, w_max=optional(real))
def certify(
    design: Any,
    *,
    alpha: float,
    w_max: float | None = None,
    ellipsoid: bool = True,
    tight: bool = False,
) -> Any:
    """Certify a design under ||dw/dt|| <= alpha (Assumption 1): Theorem 1 and Theorem 2(b).

    A sampled controller (:func:`qfi_opt.discretize`) gets the certificate of its sampled loop on
    the continuous plant instead (:mod:`qfi_opt.discrete.certificate`).

    Parameters
    ----------
    design : Design (or DiscreteDesign, DiscreteSchedule)
    alpha : float
        Bound on ||dw/dt|| (>= 0).
    w_max : float, optional
        Bound on ||w||; needed for a state bound only when the design is mismatched.
    ellipsoid : bool
        Also compute the invariant-ellipsoid state bound.
    tight : bool
        Also compute the L1 bounds of :func:`l1_gains` (``state_bounds["l1"]``) and their
        direction-wise refinements (:func:`qfi_opt.direction_bound.l1_direction_gains`,
        ``state_bounds["l1_direction"]``: within a few per cent of the reachable worst case; a
        few seconds). ``error_bound_l1`` is the smaller of the two for the error (a note says when
        it is the direction-wise one).

    Returns
    -------
    Certificate
    """
    from .discrete import DiscreteDesign, DiscreteSchedule, certify_discrete
    from .discrete.scheduled import certify_schedule

    if isinstance(design, DiscreteDesign):
        return certify_discrete(design, alpha=alpha, w_max=w_max)
    if isinstance(design, DiscreteSchedule):
        return certify_schedule(design, alpha=alpha, w_max=w_max)
    if not isinstance(design, Design):
        raise InputError(
            f"certify needs a Design; got {type(design).__name__} (use qfi_opt.design(...))"
        )
    alpha = _checked_alpha(alpha, w_max)
    p = design.plant
    arr = certify_arrays(
        p.A[None],
        p.B[None],
        p.Bw[None],
        design.K[None],
        design.Kw[None],
        design.L[None],
        search="full",
        ellipsoid=ellipsoid and design.matched,
        tight=tight and design.matched,
    )
    obs, cl = arr.observer.at(0), arr.closed_loop.at(0)
    error_bound = _times(alpha, float(arr.error_gain[0]))
    sb = _state_bounds(design, arr, alpha, w_max, ellipsoid=ellipsoid, tight=tight)
    bounds, notes, residual_gain = sb.bounds, list(sb.notes), sb.residual_gain
    if not obs.verified:
        notes.append("no (M, beta) of -L Bw verified")
    if not cl.verified:
        notes.append("no (M0, beta0) of A + B K verified")
    verified = obs.verified and cl.verified and math.isfinite(error_bound)
    return Certificate(
        design=design,
        alpha=alpha,
        M=obs.M,
        beta=obs.beta,
        error_bound=error_bound,
        state_bound=min(bounds.values()),
        state_bounds=bounds,
        observer=obs,
        closed_loop=cl,
        ellipsoid_Q=sb.Q_ell,
        ellipsoid_rate=sb.rate,
        w_max=w_max,
        BKw_norm=float(arr.BKw_norm[0]),
        residual_gain=residual_gain if design.matched else float(arr.mismatch_gain[0]),
        error_bound_l1=_error_l1(arr, alpha, notes) if tight else None,
        verified=verified,
        notes=tuple(notes),
    )
