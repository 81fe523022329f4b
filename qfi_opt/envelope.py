"""Simulated norms against a certificate's state envelope and its ultimate bound.

A certificate proves ||x(t)|| <= envelope(t) for every t (transient included) and
limsup ||x(t)|| <= state_bound (Theorem 2 (b), Corollary 2). A simulation can only be held to the
ultimate bound where the envelope has come down to it: the transient ends at the first grid time
*after which* the envelope stays within ``TRANSIENT_RTOL`` of the bound (not the first time it is
close: from x(0) = 0 the cascade envelope starts at the bound and rises above it while e decays),
and after it ||x(t)|| is compared with max(state_bound, envelope(t)), the bound proven at t.
Used by every simulated check (:meth:`qfi_opt.Trajectory.check`, the sampled check and the
report's) so that they agree.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["TRANSIENT_RTOL", "late_state_ratio", "transient_end"]

Array = NDArray[np.float64]

#: The transient is over once the envelope stays within this relative distance of the bound.
TRANSIENT_RTOL = 0.01


def transient_end(t: Array, envelope: Array, bound: float) -> float:
    """The first time of ``t`` from which ``envelope`` stays <= (1 + TRANSIENT_RTOL) ``bound``.

    ``inf`` when the bound is 0 or not finite (alpha = 0: nothing ultimate to check) or when the
    envelope is above it at the last time of ``t``.
    """
    t = np.asarray(t, dtype=np.float64)
    env = np.asarray(envelope, dtype=np.float64)
    if not (bound > 0 and math.isfinite(bound)) or t.size == 0:
        return math.inf
    far = ~(env <= (1.0 + TRANSIENT_RTOL) * bound)  # nan counts as far
    if not far.any():
        return float(t[0])
    last = int(np.flatnonzero(far)[-1])
    return float(t[last + 1]) if last + 1 < t.size else math.inf


def late_state_ratio(
    t: Array, x_norm: Array, envelope: Array, bound: float, transient: float, slack: float
) -> float:
    """max over t >= ``transient`` of ||x(t)|| / (max(bound, envelope(t)) + slack); nan when no
    time of ``t`` is that late. Above 1 only when a proven bound is violated."""
    t = np.asarray(t, dtype=np.float64)
    late = t >= transient
    if not late.any():
        return math.nan
    env = np.asarray(envelope, dtype=np.float64)[late]
    proven = np.maximum(bound, np.where(np.isnan(env), math.inf, env))
    return float(np.max(np.asarray(x_norm)[late] / (proven + slack)))
