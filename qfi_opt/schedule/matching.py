"""The matching condition B(v) Kw(v) + Bw(v) = 0 between grid points (Assumption 3).

The state bounds and the time-varying certificate rest on x' = (A + B K) x + B Kw e, i.e. on the
matching condition at every v of the range. It is proven on an interval where Bw(v) lies in
the range of B(v) at every v (:func:`_matching_proven`); elsewhere it is checked at
``MATCH_SAMPLES`` values per interval and labelled "sampled" (a check, not a proof).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import NDArray

from ..certify import CertificateArrays
from ..exact_matching import residual_is_rounding
from ..plant import MATCH_RTOL
from ..symbolic import SymbolicPlant
from ..verify import Enclosure, exact, norm2_upper
from .enclosure import _PlantIntervals, _radius, _where, _widen
from .intervals import IntervalCertificate

Array = NDArray[np.float64]

#: Values per grid interval at which the matching condition B Kw + Bw = 0 is re-checked
#: (Assumption 3 between grid points; sampled, not proven).
MATCH_SAMPLES = 16
#: Pieces per grid interval tried in turn to prove the matching condition (bisection).
_MATCH_SPLITS = (1, 4, 16, 64)


def _matching_proven(pi: _PlantIntervals, lo: Array, hi: Array) -> NDArray[np.bool_]:
    """True where Bw(v) lies in the range of B(v) for every v in [lo, hi] (proven).

    The rows where B(v) is exactly 0 on the whole piece (its natural interval extension is
    [0, 0]: structural zeros, as in B = [0; b(v)]) must be exactly 0 in Bw(v) too, and the other
    rows of B(v) must have full row rank on the piece: W = B_r B_r' is enclosed (mean-value form,
    or the natural extension across a jump) and ||C W - I|| < 1 with C = mid(W)^-1 proves W
    nonsingular. Then B_r's range is everything on those rows, and B Kw + Bw = 0 has an exact
    solution Kw(v) at every v.
    """
    n, m, nw = pi.n, pi.m, pi.nw
    K = lo.size
    vlo, vhi = pi.value.natural(lo, hi)[0]

    def block(arr: Array, a: int, cols: int) -> Array:
        return arr[:, a : a + n * cols].reshape(K, cols, n).transpose(0, 2, 1)

    zero_B = np.all((block(vlo, n * n, m) == 0) & (block(vhi, n * n, m) == 0), axis=2)
    off = n * n + n * m
    zero_Bw = np.all((block(vlo, off, nw) == 0) & (block(vhi, off, nw) == 0), axis=2)
    out = np.zeros(K, dtype=bool)
    candidates = np.all(~zero_B | zero_Bw, axis=1)
    if not candidates.any():
        return out
    B_S = _B_enclosure(pi, lo, hi)
    for pattern in np.unique(zero_B[candidates], axis=0):
        sel = np.flatnonzero(candidates & np.all(zero_B == pattern, axis=1))
        rows = np.flatnonzero(~pattern)
        if rows.size == 0:  # B and Bw both 0 on the piece: nothing to match
            out[sel] = True
            continue
        if rows.size > m:  # more rows than inputs: never of full row rank
            continue
        out[sel] = _full_row_rank(Enclosure(B_S.mid[sel][:, rows], B_S.rad[sel][:, rows]))
    return out


def _B_enclosure(pi: _PlantIntervals, lo: Array, hi: Array) -> Enclosure:
    """B(v) over each [lo, hi]: mean-value form, or the natural extension across a jump."""
    c = 0.5 * (lo + hi)
    _, Bc, _ = pi.at_points(c)
    _, dB, _ = pi.derivatives(lo, hi)
    B_S = _widen(Bc, dB, _radius(lo, hi, c))
    jump = pi.may_jump(lo, hi)
    if jump.any():  # no mean-value form across a jump
        B_S = _where(jump, pi.natural(lo, hi)[1], B_S)
    return B_S


def _full_row_rank(Br: Enclosure) -> NDArray[np.bool_] | bool:
    """True where every matrix in the enclosure has full row rank: W = Br Br' is nonsingular
    for each of them (:func:`_nonsingular` on the enclosure of W)."""
    return _nonsingular(Br @ Br.T)


def _nonsingular(W: Enclosure) -> NDArray[np.bool_] | bool:
    """True where every matrix in the (stack of square) enclosure W is proven nonsingular:
    ||C W - I|| < 1 with C = mid(W)^-1 (a singular W0 in W has C W0 singular, so ||C W0 - I|| >= 1;
    False where mid(W) is singular)."""
    with np.errstate(all="ignore"):
        try:
            C = np.linalg.inv(W.mid)
        except np.linalg.LinAlgError:  # some mid(W) singular: that one (only) is not proven
            C = np.stack([_inverse_or_nan(w) for w in W.mid])
    eye = exact(np.broadcast_to(np.eye(W.mid.shape[-1]), W.mid.shape).copy())
    return np.asarray(norm2_upper(exact(C) @ W - eye) < 1.0)


def _inverse_or_nan(W: Array) -> Array:
    """W^-1, or NaN (nothing proven) where W is singular."""
    try:
        return np.asarray(np.linalg.inv(W), dtype=np.float64)
    except np.linalg.LinAlgError:
        return np.full_like(W, np.nan)


def _proven_on_intervals(pi: _PlantIntervals, grid: Array) -> NDArray[np.bool_]:
    """Per grid interval, whether matching is proven (bisecting up to 64 pieces)."""
    lo, hi = grid[:-1], grid[1:]
    proven = np.zeros(lo.size, dtype=bool)
    for split in _MATCH_SPLITS:  # bisect until matching is proven on every piece
        todo = np.flatnonzero(~proven)
        if todo.size == 0:
            break
        edges = lo[todo, None] + (hi - lo)[todo, None] * np.linspace(0, 1, split + 1)[None, :]
        a, b = edges[:, :-1].ravel(), edges[:, 1:].ravel()
        proven[todo] = _matching_proven(pi, a, b).reshape(todo.size, split).all(axis=1)
    return proven


def withdraw_unmatched_points(
    pts: CertificateArrays, B: Array, Kw: Array, Bw: Array
) -> tuple[CertificateArrays, NDArray[np.bool_]]:
    """The grid points' certificates with no state bound where the residual B Kw + Bw of the
    float matrices is not proven rounding (:func:`qfi_opt.exact_matching.residual_is_rounding`):
    a genuine mismatch below MATCH_RTOL couples w itself into x (Theorem 2 (b) fails). Returns
    the certificates and the mask of the points withdrawn."""
    bad = np.array(
        [not residual_is_rounding(B[k], Kw[k], Bw[k]) for k in range(B.shape[0])], dtype=bool
    )
    if not bad.any():
        return pts, bad

    def inf_at(a: Array) -> Array:
        return np.where(bad, math.inf, a)

    ell = dataclasses.replace(pts.ellipsoid, gain=inf_at(pts.ellipsoid.gain))
    out = dataclasses.replace(
        pts,
        cascade_gain=inf_at(pts.cascade_gain),
        state_l1_gain=inf_at(pts.state_l1_gain),
        state_dir_gain=inf_at(pts.state_dir_gain),
        ellipsoid=ell,
    )
    return out, bad


def _sampled_residuals(
    plant: SymbolicPlant, parameter: str, grid: Array, proven: NDArray[np.bool_]
) -> tuple[Array, Array, Array, NDArray[np.bool_]]:
    """(v, residual, ||Bw||, bad): ||B Kw + Bw|| at MATCH_SAMPLES values inside each interval
    where matching is not proven (``bad`` (N - 1, MATCH_SAMPLES) where it exceeds MATCH_RTOL)."""
    frac = (np.arange(MATCH_SAMPLES) + 0.5) / MATCH_SAMPLES
    v = (grid[:-1, None] + frac[None, :] * np.diff(grid)[:, None]).ravel()
    bad = np.zeros((grid.size - 1, MATCH_SAMPLES), dtype=bool)
    resid = np.zeros(v.size)
    nbw = np.ones(v.size)
    sample = np.repeat(~proven, MATCH_SAMPLES)  # only where it is not proven
    if sample.any():
        _, B, Bw = plant.linearize_many(**{parameter: v[sample]})
        resid[sample] = np.linalg.norm(B @ (-np.linalg.pinv(B) @ Bw) + Bw, axis=(1, 2), ord=2)
        nbw[sample] = np.linalg.norm(Bw, axis=(1, 2), ord=2)
        bad = (~(resid <= MATCH_RTOL * nbw)).reshape(grid.size - 1, MATCH_SAMPLES)
    return v, resid, nbw, bad


def _check_matching_between(
    pi: _PlantIntervals,
    plant: SymbolicPlant,
    parameter: str,
    grid: Array,
    intervals: list[IntervalCertificate],
) -> list[IntervalCertificate]:
    """How B(v) Kw(v) + Bw(v) = 0 is known between grid points; withdraw claims where it fails.

    The state bounds and the time-varying certificate rest on x' = (A + B K) x + B Kw e, i.e. on
    the matching condition at every v. It is proven on an interval by :func:`_matching_proven`
    (bisecting up to 64 pieces); otherwise it is checked at MATCH_SAMPLES values inside the
    interval and labelled "sampled", and the interval keeps its stability proof but gets no state
    bound (a sampled check proves nothing between its samples).
    """
    proven = _proven_on_intervals(pi, grid)
    v, resid, nbw, bad = _sampled_residuals(plant, parameter, grid, proven)
    out = []
    for i, cert in enumerate(intervals):
        how = "proven" if proven[i] else "sampled"
        if cert.verified and not proven[i] and bad[i].any():
            k = i * MATCH_SAMPLES + int(np.argmax(bad[i]))
            cert = dataclasses.replace(
                cert,
                verified=False,
                state_gain=math.inf,
                reason=f"the disturbance is not matched at {parameter} = {v[k]:.6g} (relative "
                f"residual ||B Kw + Bw|| / ||Bw|| = {resid[k] / nbw[k]:.3g}, Assumption 3): no "
                f"state bound",
            )
        elif not proven[i]:
            cert = dataclasses.replace(cert, state_gain=math.inf)  # stability stays proven
        out.append(dataclasses.replace(cert, matching=how))
    return out
