"""The certificate between grid points: every frozen v of every grid interval.

For every grid interval the schedule proves that A(v) + B(v) K(v) and -L(v) Bw(v) are Hurwitz
for *every* v in it, with the gains :meth:`Schedule.gains_at` returns, and gives the Theorem 1
bound and the state bound valid on the whole interval. The matrices are enclosed over the
interval (:mod:`qfi_opt.schedule.enclosure`); a Lyapunov matrix (from the neighbouring grid
points' certificates, or the Lyapunov equation at the interval's centre) is then verified against
the whole enclosure with the rigorous checks of :mod:`qfi_opt.verify`. An interval that fails is
bisected, up to ``depth`` times; one that still fails is reported as not certified, with the
reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ..certify import DecayBounds, ellipsoid_bounds, lyapunov_many, verify_decay
from ..plant import MATCH_RTOL
from ..verify import UP, Enclosure, norm2_upper
from .enclosure import _bisect, _closed_loop_enclosure, _concat, _enclose, _Pieces, _PlantIntervals

if TYPE_CHECKING:
    from .core import _Draft

Array = NDArray[np.float64]

#: Per certified piece: (beta, beta0, error gain, state gain).
_PieceResult = tuple[float, float, float, float]


@dataclass(frozen=True)
class IntervalCertificate:
    """What is proven for every frozen v in [lo, hi] with the interpolated gains.

    ``error_gain`` = max M / |beta| of -L(v) Bw(v) over the interval's pieces, rounded up (the
    Theorem 1 bound per unit alpha); ``state_gain`` the state bound per unit alpha (on each piece the smaller of
    the cascade and the invariant ellipsoid of (15) verified on the piece's enclosure); ``beta``/``beta0`` the
    worst certified decay rates of -L Bw and A + B K; ``pieces`` how many sub-intervals the proof
    needed. ``matching`` says how B(v) Kw(v) + Bw(v) = 0 is known on the interval: "proven"
    (Bw(v) in the range of B(v) at every v of it, see ``_matching_proven``), or "sampled" (the
    residual is below MATCH_RTOL at MATCH_SAMPLES values: a check, not a proof; then
    ``state_gain`` is inf while the stability proof stands).
    """

    lo: float
    hi: float
    verified: bool
    pieces: int
    beta: float
    beta0: float
    error_gain: float
    state_gain: float
    reason: str = ""
    matching: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _lyapunov_candidates(M: Array) -> Array:
    """P with M'P + PM = -I at each matrix of the stack (a candidate Lyapunov matrix)."""
    P = lyapunov_many(M)
    P[~np.isfinite(P).all(axis=(1, 2))] = np.eye(M.shape[1])
    return P


def _best(F: Enclosure, candidates: list[Array]) -> DecayBounds:
    """The verified candidate with the smallest M / |beta| for each matrix of the stack."""
    best: DecayBounds | None = None
    for P in candidates:
        cand = verify_decay(F, P)
        best = cand if best is None else best.better(cand)
    assert best is not None
    return best


@dataclass(frozen=True, eq=False)
class _Level:
    """The proofs on one level of bisection: per piece, the decay bounds of -L Bw (``observer``)
    and A + B K (``closed_loop``), an upper bound on ||Bw||, and the invariant ellipsoid's
    state gain (inf where not verified)."""

    pieces: _Pieces
    observer: DecayBounds
    closed_loop: DecayBounds
    Bw_norm: Array
    ellipsoid_gain: Array
    ok: NDArray[np.bool_]


def _prove_level(
    pi: _PlantIntervals, s: _Draft, seg: NDArray[np.intp], lo: Array, hi: Array
) -> _Level:
    """Enclose the pieces and verify a Lyapunov matrix of -L Bw and of A + B K on each."""
    P = _enclose(pi, s, seg, lo, hi)
    obs = _best(
        P.F,
        [
            np.broadcast_to(np.eye(s.nw), P.F.mid.shape).copy(),
            s.points.observer.P[seg],
            s.points.observer.P[seg + 1],
            _lyapunov_candidates(P.F.mid),
        ],
    )
    cl = _best(
        P.AK,
        [
            s.points.closed_loop.P[seg],
            s.points.closed_loop.P[seg + 1],
            _lyapunov_candidates(P.AK.mid),
        ],
    )
    nbw = norm2_upper(P.Bw) * (1.0 + MATCH_RTOL)
    ok = obs.verified & cl.verified
    return _Level(P, obs, cl, nbw, _ellipsoid_gains(s, P, ok), ok)


def _ellipsoid_gains(s: _Draft, P: _Pieces, ok: NDArray[np.bool_]) -> Array:
    """The invariant ellipsoid of (15) over each verified piece (usually much tighter than the
    cascade), verified against the piece's whole enclosure; inf on the other pieces."""
    ell = np.full(ok.size, np.inf)
    if ok.any():
        okp = P.take(ok)
        # at the rate that was best at the grid point on the left (no search per piece)
        rate = s.points.ellipsoid.rate[okp.seg]
        rate = np.where(np.isfinite(rate), rate, s.points.ellipsoid.rate[okp.seg + 1])
        ell[ok] = ellipsoid_bounds(_closed_loop_enclosure(okp, 0.0), s.n, lam=rate).gain
    return ell


def _record(level: _Level, results: dict[int, list[_PieceResult]]) -> None:
    """Append each verified piece's (beta, beta0, error gain, state gain) to its interval.

    The gains are rounded up: M / |beta| takes one rounding to nearest, the cascade
    M0 ||Bw|| (1 + MATCH_RTOL) / |beta0| * eg five more (``nbw`` included), each a relative
    loss <= u, and ``* UP`` (1 + 8u, itself rounded) more than covers them.
    """
    obs, cl, nbw, ell = level.observer, level.closed_loop, level.Bw_norm, level.ellipsoid_gain
    for k in np.flatnonzero(level.ok):
        i = int(level.pieces.seg[k])
        eg = float(obs.M[k] / abs(obs.beta[k])) * UP
        sg = min(float(cl.M[k] * nbw[k] / abs(cl.beta[k])) * eg * UP, float(ell[k]))
        results[i].append((float(obs.beta[k]), float(cl.beta[k]), eg, sg))


def _failures(level: _Level, depth: int) -> dict[int, str]:
    """Why each interval with a piece still unproven after ``depth`` bisections failed."""
    failed: dict[int, str] = {}
    p = level.pieces
    for k in np.flatnonzero(~level.ok):
        why = "-L Bw" if not level.observer.verified[k] else "A + B K"
        failed.setdefault(
            int(p.seg[k]),
            f"no Lyapunov matrix proves {why} Hurwitz on "
            f"[{p.lo[k]:.6g}, {p.hi[k]:.6g}] after {depth} bisections",
        )
    return failed


def _interval_certificate(
    grid: Array, i: int, res: list[_PieceResult], failed: dict[int, str]
) -> IntervalCertificate:
    """Grid interval i's certificate: the worst figures over its verified pieces."""
    lo, hi = float(grid[i]), float(grid[i + 1])
    if i in failed or not res:
        reason = failed.get(i, "not proven")
        return IntervalCertificate(
            lo, hi, False, len(res), math.nan, math.nan, math.inf, math.inf, reason
        )
    arr = np.array(res)
    return IntervalCertificate(
        lo,
        hi,
        True,
        len(res),
        float(arr[:, 0].max()),
        float(arr[:, 1].max()),
        float(arr[:, 2].max()),
        float(arr[:, 3].max()),
    )


def _certify_intervals(
    pi: _PlantIntervals, s: _Draft, depth: int
) -> tuple[list[IntervalCertificate], _Pieces | None]:
    """Every grid interval's certificate, bisecting the unproven pieces up to ``depth`` times;
    and the verified pieces (for the time-varying certificate), None when there are none."""
    N = s.grid.size
    seg = np.arange(N - 1)
    lo, hi = s.grid[:-1].copy(), s.grid[1:].copy()
    results: dict[int, list[_PieceResult]] = {i: [] for i in range(N - 1)}
    failed: dict[int, str] = {}
    done: list[_Pieces] = []
    for level in range(depth + 1):
        if seg.size == 0:
            break
        proof = _prove_level(pi, s, seg, lo, hi)
        _record(proof, results)
        done.append(proof.pieces.take(proof.ok))
        bad = ~proof.ok
        if level == depth:
            failed = _failures(proof, depth)
            break
        seg, lo, hi = _bisect(seg[bad], lo[bad], hi[bad])
    out = [_interval_certificate(s.grid, i, results[i], failed) for i in range(N - 1)]
    pieces = _concat(done) if done else None
    return out, pieces
