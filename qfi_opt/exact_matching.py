"""Whether the residual of the matching condition B Kw + Bw = 0 is rounding, decided exactly.

Theorem 2 (b) needs B Kw + Bw = 0. The float gain Kw meets it only to a residual r, which couples
w itself into x (x' = (A + B K) x + B Kw e + r w). A state bound stated without sup ||w|| (with
the caveat "up to residual_gain * sup||w||") is allowed only when r is proven to be *rounding*:
its norm, bounded from above in rigorous arithmetic, is within what rounding in computing Kw
explains (:data:`ROUNDING`). Whether the float matrices admit an exact solution at all (Bw in the
range of B, decided in rational arithmetic on the float entries, which are exact rationals) is
decided too, and said. A genuine mismatch, however small (e.g. 9e-10, below the least-squares
test's tolerance MATCH_RTOL), is not rounding: an unbounded w (a ramp) drives x without limit,
so the state bound needs sup ||w||.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
from numpy.typing import NDArray

from .verify import exact, norm2_upper

__all__ = ["ROUNDING", "in_range_exactly", "residual_is_rounding", "residual_is_zero"]

Array = NDArray[np.float64]

#: The float Kw's residual counts as rounding when ||B Kw + Bw|| <= ROUNDING (n m + 1) u
#: (||B|| ||Kw|| + ||Bw||), u = 2^-53: a few times the error bound of a backward-stable solve.
ROUNDING = 16.0
_U = 2.0**-53


def _rank(columns: list[list[Fraction]]) -> int:
    """The rank of a matrix given by its columns, by exact Gaussian elimination."""
    rows = [list(r) for r in zip(*columns, strict=True)] if columns else []
    rank, ncol = 0, len(columns)
    for c in range(ncol):
        pivot = next((i for i in range(rank, len(rows)) if rows[i][c] != 0), None)
        if pivot is None:
            continue
        rows[rank], rows[pivot] = rows[pivot], rows[rank]
        p = rows[rank]
        for i in range(rank + 1, len(rows)):
            if rows[i][c] != 0:
                f = rows[i][c] / p[c]
                rows[i] = [a - f * b for a, b in zip(rows[i], p, strict=True)]
        rank += 1
    return rank


def _columns(M: Array) -> list[list[Fraction]]:
    return [[Fraction(float(x)) for x in col] for col in np.asarray(M, dtype=np.float64).T]


def in_range_exactly(B: Array, Bw: Array) -> bool:
    """True when every column of Bw lies in the range of B exactly (rank [B Bw] = rank B over
    the rationals of the float entries): an exact Kw with B Kw + Bw = 0 exists."""
    cb = _columns(B)
    return _rank(cb + _columns(Bw)) == _rank(cb)


def residual_is_zero(B: Array, Kw: Array, Bw: Array) -> bool:
    """B Kw + Bw = 0 exactly for the float matrices (rational arithmetic)."""
    Bq, Kq = _columns(B), _columns(Kw)
    Bwq = _columns(Bw)
    n, m = len(Bq[0]) if Bq else 0, len(Bq)
    return all(
        sum((Bq[k][i] * Kq[j][k] for k in range(m)), Bwq[j][i]) == 0
        for i in range(n)
        for j in range(len(Kq))
    )


def residual_is_rounding(B: Array, Kw: Array, Bw: Array) -> bool:
    """The float Kw's residual, bounded from above in rigorous arithmetic, is within
    ROUNDING (n m + 1) u (||B|| ||Kw|| + ||Bw||)."""
    n, m = B.shape
    r = float(norm2_upper(exact(B) @ exact(Kw) + exact(Bw)))
    size = float(np.linalg.norm(B, 2) * np.linalg.norm(Kw, 2) + np.linalg.norm(Bw, 2))
    return r <= ROUNDING * (n * m + 1) * _U * size
