"""The time-varying certificate: one Lyapunov function for every speed trajectory in the range.

A common quadratic Lyapunov function V = z'Pz of the closed loop (15), z = [x; e], verified on
every interval's enclosure, proves exponential stability and the ultimate bounds ||x||, ||e|| <=
alpha M_z / |beta_z| for any speed trajectory v(t) in the range: arbitrarily fast when the
observer uses the rate correction -dL/dt x (the scheduled simulation does; dL/dt = L'(v) dv/dt
with v and dv/dt measured) or a constant L, and for |dv/dt| <= ``rate_bound`` otherwise, the term
L'(v) dv/dt x of the error dynamics being enclosed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .. import lmi
from ..certify import verify_decay
from ..verify import UP, Enclosure
from .enclosure import _closed_loop_enclosure, _Pieces, _PlantIntervals, _split_pieces
from .intervals import IntervalCertificate

if TYPE_CHECKING:
    from .core import _Draft

Array = NDArray[np.float64]

#: Rounds of refinement of the time-varying certificate: pieces where the common P fails are
#: bisected (tighter enclosures) and their centres added to the LMI's vertices.
TV_ROUNDS = 4
#: Pieces whose centres are the common-Lyapunov LMI's first vertices (more are added where the
#: candidate fails).
TV_VERTICES = 12
#: Decay rates tried by the common-Lyapunov LMI, as fractions of the vertices' worst abscissa.
_THETAS = (0.2, 0.45, 0.7, 0.9)


@dataclass(frozen=True)
class TimeVaryingCertificate:
    """A common Lyapunov function V = z'Pz of (15), z = [x; e], for every v(t) in the range.

    Valid for any speed trajectory when ``rate_bound`` is None (rate-corrected or constant
    observer), else for |dv/dt| <= rate_bound. ||z(t)|| <= M e^{beta t} ||z(0)|| +
    alpha M / |beta| (1 - e^{beta t}); ``bound_gain`` = M / |beta| (rounded up).
    """

    verified: bool
    M: float
    beta: float
    P: Array
    rate_bound: float | None
    observer: str
    reason: str = ""

    @property
    def bound_gain(self) -> float:
        """M / |beta| rounded up (the quotient's rounding to nearest covered by ``UP``)."""
        return self.M / abs(self.beta) * UP if self.verified and self.beta < 0 else math.inf

    def as_dict(self) -> dict[str, Any]:
        return {
            "verified": self.verified,
            "M": self.M,
            "beta": self.beta,
            "P": self.P.tolist(),
            "rate_bound": self.rate_bound,
            "observer": self.observer,
            "bound_gain": self.bound_gain,
            "reason": self.reason,
        }


def _refused(s: _Draft, rate_bound: float | None, reason: str) -> TimeVaryingCertificate:
    """A time-varying certificate that is not proven, with the reason."""
    return TimeVaryingCertificate(
        False, math.inf, math.nan, np.eye(s.n + s.nw), rate_bound, s.observer, reason
    )


def time_varying_certificate(
    pi: _PlantIntervals,
    s: _Draft,
    intervals: Sequence[IntervalCertificate],
    pieces: _Pieces | None,
    rate_bound: float | None,
) -> TimeVaryingCertificate:
    """The time-varying certificate, attempted only when every interval is certified with the
    matching condition proven (a common Lyapunov function of the certified pieces says nothing
    about the others)."""
    if all(c.verified and c.matching == "proven" for c in intervals):
        return _time_varying(pi, s, pieces, rate_bound)
    return _refused(
        s,
        rate_bound,
        "not every grid interval is certified for frozen values of the parameter, or the "
        "matching condition is only sampled on some",
    )


def _vertices(Z: Enclosure, idx: NDArray[np.intp], n: int, nw: int, rate: float) -> list[Array]:
    """The closed-loop matrices at the pieces' centres (and at dv/dt = +-rate)."""
    mats = [Z.mid[k] for k in idx]
    if rate > 0:
        mats += [Z.mid[k] + np.pad(Z.rad[k][n:, :n], ((n, 0), (0, nw))) for k in idx]
        mats += [Z.mid[k] - np.pad(Z.rad[k][n:, :n], ((n, 0), (0, nw))) for k in idx]
    return mats


@dataclass(frozen=True, eq=False)
class _Round:
    """One round of the common-Lyapunov search: the best verified (M, beta, P), if any, and
    otherwise the pieces where the candidate failing on the fewest pieces fails."""

    best: tuple[float, float, Array] | None
    worst_bad: NDArray[np.bool_] | None
    reason: str


def _search_round(Z: Enclosure, mats: list[Array], absc: float, reason: str) -> _Round:
    """Solve the common-Lyapunov LMI at the vertices ``mats`` for each decay rate tried and
    verify every candidate P on the whole enclosure Z; keep the smallest M / |beta|."""
    best: tuple[float, float, Array] | None = None
    worst_bad: NDArray[np.bool_] | None = None
    for P in lmi.common_lyapunov(mats, [theta * absc for theta in _THETAS]):
        if P is None:
            reason = "the common Lyapunov LMI was not solved"
            continue
        cand = verify_decay(Z, np.broadcast_to(P, Z.mid.shape).copy())
        if not cand.verified.all():
            bad = ~cand.verified
            if worst_bad is None or bad.sum() < worst_bad.sum():
                worst_bad = bad
            reason = "the common Lyapunov matrix fails on some interval's enclosure"
            continue
        M, beta = float(cand.M.max()), float(cand.beta.max())  # one (M, beta) for all pieces
        if best is None or M / abs(beta) < best[0] / abs(best[1]):
            best = (M, beta, P)
    return _Round(best, worst_bad, reason)


def _time_varying(
    pi: _PlantIntervals, s: _Draft, pieces: _Pieces | None, rate_bound: float | None
) -> TimeVaryingCertificate:
    """One P for the closed loop (15) at every v (and dv/dt) in the range, verified on every
    piece's enclosure; where it fails the pieces are bisected and become LMI vertices."""
    n, nw = s.n, s.nw
    rate = 0.0 if (rate_bound is None or s.observer == "constant") else float(rate_bound)
    if pieces is None or pieces.seg.size == 0:
        return _refused(s, rate_bound, "no interval is certified")
    Z = _closed_loop_enclosure(pieces, rate)
    K = Z.mid.shape[0]
    mats = _vertices(
        Z, np.unique(np.linspace(0, K - 1, min(K, TV_VERTICES)).round().astype(int)), n, nw, rate
    )
    absc = max(float(np.linalg.eigvals(M).real.max()) for M in mats)
    if not absc < 0:
        return _refused(s, rate_bound, "a frozen closed loop is not Hurwitz")
    reason = "no common Lyapunov matrix found"
    for _ in range(TV_ROUNDS):
        found = _search_round(Z, mats, absc, reason)
        reason = found.reason
        if found.best is not None:
            M, beta, P = found.best
            return TimeVaryingCertificate(True, M, beta, P, rate_bound, s.observer)
        if found.worst_bad is None:
            break
        # tighter enclosures where the best candidate failed, and those places as vertices
        worst_bad = found.worst_bad
        pieces = _split_pieces(pi, s, pieces, worst_bad)
        Z = _closed_loop_enclosure(pieces, rate)
        failing = np.flatnonzero(np.isin(pieces.seg, pieces.seg[-2 * int(worst_bad.sum()) :]))
        mats = mats + _vertices(Z, failing[:: max(1, failing.size // 24)], n, nw, rate)
    return _refused(s, rate_bound, reason)
