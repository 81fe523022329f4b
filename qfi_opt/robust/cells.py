"""The unit of work: certify a list of cells (speed interval x parameter box) of a problem.

:func:`certify_cells` is a pure function of plain data (a
:class:`~qfi_opt.robust.problem.RobustProblem` and a list of
:class:`~qfi_opt.robust.problem.Cell`) returning one :class:`BoxCertificate` per cell; cells are
independent, so a list may be cut into chunks run anywhere (another process, a cluster's
workers) and the answers are the same as those of one call over all cells.

Per cell: F and G1 are enclosed on the cell (:class:`qfi_opt.interval.BoxFunction`, mean-value
form); a Lyapunov matrix of F (the Lyapunov equation's at the centre, or the identity) is
verified on the enclosure (:func:`qfi_opt.certify.verify_decay`). A piece that fails is checked
at its centre (eigenvalues of F there; an eigenvalue with Re >= 0 in floats is a candidate, and
a counterexample, which stops the cell, once the inertia theorem proves an eigenvalue with
Re > 0: :func:`proven_unstable`), then bisected along the coordinate that contributes most to the enclosure's width
(the mean-value form's |dF/dq_j| r_j; the widest relative to the cell where the form is not
used), up to ``depth`` times; at the last level its corners are checked too. A cell is
"certified" when every piece is proven, "counterexample" when a car was proven to have an
eigenvalue of F with Re > 0, and "not proven" otherwise.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import lmi
from ..certify import DecayBounds
from ..errors import InputError
from ..interval import BoxEnclosure, to_enclosure
from ..verify import Enclosure, exact, is_positive_definite
from .bounds import all_bounds, best_decay, decay_candidates, lyap, verify_decay_family
from .closed_loop import KW_RTOL, Functions, functions
from .family import Family, abscissa_nan
from .problem import Cell, RobustProblem, grid_interval

Array = NDArray[np.float64]

_U = 2.0**-53
#: Coordinates whose vertices the vertex LMI of a hard piece takes (2 ** LMI_VERTEX_DIMS
#: matrices); and its decay rates, as fractions of the vertices' worst spectral abscissa.
LMI_VERTEX_DIMS = 4
_LMI_THETAS = (0.5, 0.8)
#: Corners checked per failing piece at the last level (the widest coordinates' corners).
_MAX_CORNER_DIMS = 6
#: A proven piece is bisected further (within ``refine``) while its state or error bound exceeds
#: 1 + REFINE_RTOL times its cell's floor (:func:`_near_floor`).
REFINE_RTOL = 0.25

CERTIFIED = "certified"
COUNTEREXAMPLE = "counterexample"
NOT_PROVEN = "not proven"


@dataclass(frozen=True)
class BoxCertificate:
    """What is proven on the region [v_lo, v_hi] x [lo, hi] (a cell, or a union of cells).

    ``status``: "certified" (F Hurwitz at every point, proven), "counterexample" (``car``, the
    point (v, theta) (1 + d,), is proven to have an eigenvalue of F with real part > 0; the
    float estimate of the largest is ``car_abscissa``), or
    "not proven" (neither; ``failed_lo``/``failed_hi`` (1 + d,) the sub-box whose proof failed,
    v first). ``beta`` and ``M``: the worst proven ||exp(F t)|| <= M e^{beta t} over the pieces;
    ``state_bound``/``error_bound``: proven limsup ||x|| and ||e|| for ||w|| <= w_max and
    ||dw/dt|| <= alpha (inf when not proven or when alpha or w_max is not given); ``cells`` and
    ``pieces``: how many cells and proven sub-boxes it covers.
    """

    v_lo: float
    v_hi: float
    lo: Array
    hi: Array
    status: str
    cells: int
    pieces: int
    beta: float
    M: float
    state_bound: float
    error_bound: float
    failed_lo: Array | None = None
    failed_hi: Array | None = None
    car: Array | None = None
    car_abscissa: float = math.nan
    reason: str = ""

    @property
    def verified(self) -> bool:
        return self.status == CERTIFIED

    def as_dict(self, parameter: str, names: Sequence[str]) -> dict[str, Any]:
        """Plain data, the points named (``car`` as {parameter: v, name: value, ...})."""
        keys = [parameter, *names]

        def named(p: Array | None) -> dict[str, float] | None:
            return None if p is None else {k: float(x) for k, x in zip(keys, p, strict=True)}

        return {
            "v_lo": self.v_lo,
            "v_hi": self.v_hi,
            "lo": {k: float(x) for k, x in zip(names, self.lo, strict=True)},
            "hi": {k: float(x) for k, x in zip(names, self.hi, strict=True)},
            "status": self.status,
            "verified": self.verified,
            "cells": self.cells,
            "pieces": self.pieces,
            "beta": self.beta,
            "M": self.M,
            "state_bound": self.state_bound,
            "error_bound": self.error_bound,
            "failed_lo": named(self.failed_lo),
            "failed_hi": named(self.failed_hi),
            "car": named(self.car),
            "car_abscissa": self.car_abscissa,
            "reason": self.reason,
        }


# --- the pieces of a batch of cells ----------------------------------------------------------
@dataclass(frozen=True)
class _Pieces:
    """Sub-boxes [lo, hi] ((P, 1 + d), v first) of the batch's cells ``cell`` (P,), with what
    their parent piece proved on them (``M``, ``beta``, ``state``, ``error``; inf where the
    parent proved nothing): a sub-box of a proven piece is proven by the parent's certificate."""

    cell: NDArray[np.intp]
    lo: Array
    hi: Array
    M: Array
    beta: Array
    state: Array
    error: Array
    refined: NDArray[np.intp]  # bisections since the piece was first proven

    @staticmethod
    def roots(lo: Array, hi: Array) -> _Pieces:
        inf = np.full(lo.shape[0], np.inf)
        zero = np.zeros(lo.shape[0], dtype=np.intp)
        return _Pieces(np.arange(lo.shape[0]), lo.copy(), hi.copy(), inf, inf, inf, inf, zero)

    def take(self, mask: NDArray[np.bool_] | NDArray[np.intp]) -> _Pieces:
        return _Pieces(
            self.cell[mask],
            self.lo[mask],
            self.hi[mask],
            self.M[mask],
            self.beta[mask],
            self.state[mask],
            self.error[mask],
            self.refined[mask],
        )

    @staticmethod
    def concat(parts: Sequence[_Pieces]) -> _Pieces:
        return _Pieces(
            *(np.concatenate([getattr(p, k) for p in parts]) for k in _Pieces.__dataclass_fields__)
        )


@dataclass
class _Tally:
    """What is known of one cell so far."""

    pieces: int = 0
    beta: float = -math.inf
    M: float = 1.0
    state: float = 0.0
    error: float = 0.0
    status: str = CERTIFIED
    failed: tuple[Array, Array] | None = None
    car: Array | None = None
    car_abscissa: float = -math.inf
    closest: float = -math.inf  # the largest abscissa seen at a failing piece's sampled points
    floor_x: float = 0.0  # the largest float estimate of a piece centre's own bounds seen
    floor_e: float = 0.0
    reason: str = ""
    open: bool = field(default=True)


def _vec(M: Array) -> Array:
    """Column-major vec of each matrix of a stack (the order of CasADi's reshape)."""
    return M.transpose(0, 2, 1).reshape(M.shape[0], -1)


def _q_boxes(
    problem: RobustProblem,
    fns: Functions,
    seg: NDArray[np.intp],
    lo: Array,
    hi: Array,
    *,
    exact: bool,
) -> tuple[Array, Array]:
    """The boxes of q (closed_loop's layout) for pieces of grid intervals ``seg``.

    ``exact`` leaves out the rounding of the deployed gains (for point evaluations).
    """
    lay = fns.layout
    P = lo.shape[0]
    qlo, qhi = np.zeros((P, lay.size)), np.zeros((P, lay.size))
    qlo[:, lay.slice("point")], qhi[:, lay.slice("point")] = lo, hi
    K0, K1, L0, L1 = problem.K[seg], problem.K[seg + 1], problem.L[seg], problem.L[seg + 1]
    if not exact:
        # rounding of the deployed interpolation G0 + s (G1 - G0), s = (v - v0) / (v1 - v0)
        rK = _vec(8 * _U * (np.abs(K0) + np.abs(K1))) + 1e-300
        rL = _vec(8 * _U * (np.abs(L0) + np.abs(L1))) + 1e-300
        qlo[:, lay.slice("dK")], qhi[:, lay.slice("dK")] = -rK, rK
        qlo[:, lay.slice("dL")], qhi[:, lay.slice("dL")] = -rL, rL
        qlo[:, lay.slice("eps")], qhi[:, lay.slice("eps")] = -KW_RTOL, KW_RTOL
    for name, val in (
        ("v01", np.column_stack([problem.grid[seg], problem.grid[seg + 1]])),
        ("K0", _vec(K0)),
        ("K1", _vec(K1)),
        ("L0", _vec(L0)),
        ("L1", _vec(L1)),
    ):
        qlo[:, lay.slice(name)] = qhi[:, lay.slice(name)] = val
    return qlo, qhi


def _matrices(lo: Array, hi: Array, rows: int, cols: int) -> Enclosure:
    """Column-major (P, rows * cols) bounds as an enclosure of (P, rows, cols) matrices."""
    e = to_enclosure(lo, hi)
    P = lo.shape[0]
    return Enclosure(
        e.mid.reshape(P, cols, rows).transpose(0, 2, 1),
        e.rad.reshape(P, cols, rows).transpose(0, 2, 1),
    )


def point_matrices(
    problem: RobustProblem, points: Array, seg: NDArray[np.intp] | None = None
) -> tuple[Array, Array]:
    """F and G1 of the true car at points (K, 1 + d) = (v, theta), with the exact interpolated
    gains (enclosed at the point; their midpoints returned)."""
    fns = functions(problem)
    pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
    if seg is None:
        g = problem.grid
        seg = np.clip(np.searchsorted(g, pts[:, 0], side="right") - 1, 0, g.size - 2)
    qlo, qhi = _q_boxes(problem, fns, seg, pts, pts, exact=True)
    (flo, fhi), (glo, ghi) = fns.box.natural(qlo, qhi)
    nz, nw = fns.layout.nz, fns.layout.nw
    return _matrices(flo, fhi, nz, nz).mid, _matrices(glo, ghi, nz, nw).mid


def _abscissa(problem: RobustProblem, seg: NDArray[np.intp], points: Array) -> Array:
    """The largest real part of an eigenvalue of F at each point (nan where F is not finite:
    no counterexample there)."""
    F, _ = point_matrices(problem, points, seg)
    return abscissa_nan(F)


def proven_unstable(
    problem: RobustProblem, points: Array, seg: NDArray[np.intp] | None = None
) -> NDArray[np.bool_]:
    """True where F at the car (K, 1 + d) is proven to have an eigenvalue with real part > 0,
    for the deployed gains with their rounding and the Kw allowance (F enclosed at the point).

    The inertia theorem (Ostrowski and Schneider, 1962): if F'P + PF > 0, then F has no
    eigenvalue on the imaginary axis and as many with positive real part as P has positive
    eigenvalues. P solves F'P + PF = I at F's midpoint (floats, taken as exact);
    F'P + PF > 0 is proven on the enclosure (:func:`qfi_opt.verify.is_positive_definite`) and a
    positive diagonal entry of P gives lambda_max(P) > 0.
    """
    fns = functions(problem)
    pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
    if seg is None:
        g = problem.grid
        seg = np.clip(np.searchsorted(g, pts[:, 0], side="right") - 1, 0, g.size - 2)
    qlo, qhi = _q_boxes(problem, fns, seg, pts, pts, exact=False)
    (flo, fhi), _ = fns.box.natural(qlo, qhi)
    nz = fns.layout.nz
    F = _matrices(flo, fhi, nz, nz)
    good = np.asarray(np.isfinite(F.mid).all(axis=(1, 2)) & np.isfinite(F.rad).all(axis=(1, 2)))
    mid = np.where(good[:, None, None], F.mid, 0.0)
    P = lyap(mid.transpose(0, 2, 1), np.broadcast_to(np.eye(nz), mid.shape).copy())
    good &= np.isfinite(P).all(axis=(1, 2))
    P = np.where(good[:, None, None], P, 0.0)
    Pe = exact(P)
    Fe = Enclosure(mid, np.where(good[:, None, None], F.rad, 0.0))
    S = (Fe.T @ Pe + Pe @ Fe).sym()
    positive = np.diagonal(P, axis1=1, axis2=2).max(axis=1) > 0
    return np.asarray(good & positive & is_positive_definite(S))


# --- one level of bisection ---------------------------------------------------------------------
def _split_dims(
    pieces: _Pieces, slope: Array, radius: Array, used: NDArray[np.bool_], span: Array
) -> tuple[NDArray[np.intp], NDArray[np.bool_]]:
    """The coordinate (of v, theta) to bisect each piece along, and whether it can be bisected.

    The one contributing most to F's mean-value radius (the sum of |dF/dq_j| r_j over F's
    entries); where the mean-value form was not used, the widest relative to its cell.
    """
    d1 = pieces.lo.shape[1]
    with np.errstate(invalid="ignore"):
        sens = (slope[:, :, :d1] * radius[:, None, :d1]).sum(axis=1)
        width = np.where(span > 0, (pieces.hi - pieces.lo) / np.where(span > 0, span, 1.0), 0.0)
    good = used & np.isfinite(sens).all(axis=1) & (sens.max(axis=1) > 0)
    by_sens = np.argmax(np.where(np.isfinite(sens), sens, 0.0), axis=1)
    dim = np.where(good, by_sens, np.argmax(width, axis=1))
    rows = np.arange(dim.size)
    return dim, width[rows, dim] > 0


def _bisect(p: _Pieces, dim: NDArray[np.intp]) -> _Pieces:
    """Each piece as its two halves along ``dim``, in order (both inherit its figures)."""
    rows = np.arange(dim.size)
    mid = 0.5 * p.lo[rows, dim] + 0.5 * p.hi[rows, dim]  # no overflow; inside [lo, hi]
    left_hi, right_lo = p.hi.copy(), p.lo.copy()
    left_hi[rows, dim], right_lo[rows, dim] = mid, mid
    lo = np.stack([p.lo, right_lo], axis=1).reshape(-1, p.lo.shape[1])
    hi = np.stack([left_hi, p.hi], axis=1).reshape(-1, p.hi.shape[1])

    def two(a: Any) -> Any:
        return np.repeat(a, 2)

    return _Pieces(
        two(p.cell), lo, hi, two(p.M), two(p.beta), two(p.state), two(p.error), two(p.refined)
    )


def _corners(lo: Array, hi: Array) -> tuple[NDArray[np.intp], Array]:
    """(owner, points): the centre of each box and its corners over its widest coordinates (at
    most 2 ** _MAX_CORNER_DIMS of them; the other coordinates at the centre)."""
    d1 = lo.shape[1]
    k = min(d1, _MAX_CORNER_DIMS)
    owner, pts = [], []
    for j in range(lo.shape[0]):
        c = 0.5 * lo[j] + 0.5 * hi[j]
        pts.append(c)
        owner.append(j)
        dims = np.argsort(-(hi[j] - lo[j]), kind="stable")[:k]
        for signs in itertools.product((False, True), repeat=k):
            p = c.copy()
            p[dims] = np.where(np.array(signs), hi[j, dims], lo[j, dims])
            pts.append(p)
            owner.append(j)
    return np.array(owner, dtype=np.intp), np.array(pts).reshape(-1, d1)


def _check_points(
    problem: RobustProblem,
    pieces: _Pieces,
    seg_of_cell: NDArray[np.intp],
    owner: NDArray[np.intp],
    points: Array,
    tallies: list[_Tally],
) -> Array:
    """Eigenvalues of F at ``points`` (in pieces ``owner``): a real part >= 0 in floats that
    :func:`proven_unstable` proves makes the cell a counterexample (the worst point kept);
    returns the largest real part per piece."""
    seg = seg_of_cell[pieces.cell[owner]]
    absc = _abscissa(problem, seg, points)
    worst = np.full(pieces.cell.size, -np.inf)
    np.fmax.at(worst, owner, absc)
    proven = np.zeros(absc.size, dtype=bool)
    cand = np.flatnonzero(absc >= 0)
    if cand.size:  # a float eigenvalue is not a proof: the inertia theorem is
        proven[cand] = proven_unstable(problem, points[cand], seg[cand])
    for j in np.argsort(-absc, kind="stable"):
        t = tallies[int(pieces.cell[owner[j]])]
        if proven[j] and t.status != COUNTEREXAMPLE:
            k = int(owner[j])
            t.status, t.open = COUNTEREXAMPLE, False
            t.car, t.car_abscissa = points[j].copy(), float(absc[j])
            t.failed = (pieces.lo[k].copy(), pieces.hi[k].copy())
            t.reason = "F has an eigenvalue with real part > 0 at this car (proven)"
    return worst


def _not_proven(pieces: _Pieces, worst: Array, tallies: list[_Tally], depth: int) -> None:
    """Cells whose pieces failed for good (and showed no counterexample): not proven, with the
    failing sub-box closest to instability."""
    for k in np.argsort(-worst, kind="stable"):
        t = tallies[int(pieces.cell[k])]
        if t.status == COUNTEREXAMPLE:
            continue
        if t.status == CERTIFIED or worst[k] > t.closest:
            t.failed = (pieces.lo[k].copy(), pieces.hi[k].copy())
            t.closest = float(worst[k])
        t.status = NOT_PROVEN
        t.reason = (
            f"no Lyapunov matrix proves F Hurwitz on a sub-box after {depth} bisections, and "
            f"no car was proven unstable (an eigenvalue of F with Re > 0; largest real part "
            f"at the points tried: {t.closest:.4g})"
        )


def _family(enc: BoxEnclosure, nz: int, nw: int, points: int) -> Family:
    """The affine family of Z = [F | G1] on each piece (column-major vec Z = [vec F; vec G1])."""
    P, nv = enc.radius.shape
    cols = nz + nw

    def mats(lo: Array, hi: Array) -> Enclosure:
        return _matrices(lo, hi, nz, cols)

    hull = mats(*[np.hstack([a, b]) for a, b in zip(*enc.outputs, strict=True)])
    center = mats(*[np.hstack([a, b]) for a, b in zip(*enc.center, strict=True)])
    jlo, jhi = (np.concatenate([a, b], axis=1) for a, b in zip(*enc.jacobian, strict=True))
    J = to_enclosure(jlo.transpose(0, 2, 1), jhi.transpose(0, 2, 1))  # (P, nv, nnz)
    Jm = J.mid.reshape(P, nv, cols, nz).transpose(0, 1, 3, 2)
    Jr = J.rad.reshape(P, nv, cols, nz).transpose(0, 1, 3, 2)
    return Family.build(hull, center, Jm, Jr, enc.radius, enc.mean_value, points)


def _prove(Z: Family, nz: int) -> DecayBounds:
    """A proven decay of F on each piece: the Lyapunov equation's P at the centre and the
    identity first; where neither proves it, the vertex LMI's P (two decay rates)."""
    F = Z.block(slice(None), slice(0, nz))
    eye = np.broadcast_to(np.eye(nz), F.center.mid.shape).copy()
    decay = best_decay(F, [decay_candidates(F.center.mid), eye])
    bad = np.flatnonzero(~decay.verified & F.valid)
    if bad.size == 0:
        return decay
    Fb = F.take(bad)
    verts = Fb.vertices(LMI_VERTEX_DIMS)
    absc = abscissa_nan(verts).max(axis=1)
    use = np.flatnonzero(np.isfinite(verts).all(axis=(1, 2, 3)) & (absc < 0))
    for theta in _LMI_THETAS:
        if use.size == 0:
            break
        res = lmi.vertex_decay_lmi(verts[use], theta * absc[use])
        solved = np.flatnonzero(res.ok)
        if solved.size:
            idx = use[solved]
            cand = verify_decay_family(Fb.take(idx), res.values["P"][solved])
            decay = decay.merge(bad[idx], cand)
        use = use[~decay.verified[bad[use]]]
    return decay


@dataclass(frozen=True)
class _Proof:
    """What is proven on each piece (its own proof, or its parent's): F Hurwitz (``proven``)
    with (M, beta), the bounds, and whether they are ``tight`` (given by the cascade or the
    ellipsoid, or not asked for): a proven piece whose bounds are not tight is refined."""

    proven: NDArray[np.bool_]
    M: Array
    beta: Array
    state: Array
    error: Array
    tight: NDArray[np.bool_]
    estimate_x: Array  # the centre car's own float bounds (nan where none)
    estimate_e: Array


def _prove_pieces(
    problem: RobustProblem,
    pieces: _Pieces,
    seg: NDArray[np.intp],
    Z: Family,
    final: NDArray[np.bool_],
) -> _Proof:
    """Prove F Hurwitz on each piece and bound x and e there (module docstring); ``final``:
    the pieces that will not be bisected for their bounds."""
    nz = Z.center.mid.shape[1]
    decay = _prove(Z, nz)
    own = decay.verified
    N = own.size
    x, e = np.full(N, np.inf), np.full(N, np.inf)
    opt = problem.options
    wanted = opt.alpha is not None and opt.w_max is not None
    tight = np.full(N, not wanted)
    est_x, est_e = np.full(N, np.nan), np.full(N, np.nan)
    idx = np.flatnonzero(own)
    if wanted and idx.size:
        s = seg[idx]
        b = all_bounds(
            Z.take(idx),
            _take_decay(decay, idx),
            problem.K.shape[2],
            float(opt.w_max),  # type: ignore[arg-type]
            float(opt.alpha),  # type: ignore[arg-type]
            (problem.P_cl[s], problem.P_cl[s + 1]),
            (problem.P_obs[s], problem.P_obs[s + 1]),
            final[idx],
        )
        x[idx], e[idx] = b.state, b.error
        tight[idx] = b.tight
        est_x[idx], est_e[idx] = b.estimate_x, b.estimate_e
    inherited = np.isfinite(pieces.M)
    with np.errstate(invalid="ignore", divide="ignore"):
        parent_ratio = np.where(inherited, pieces.M / np.abs(pieces.beta), np.inf)
    mine = own & (decay.ratio <= parent_ratio)
    return _Proof(
        own | inherited,
        np.where(mine, decay.M, pieces.M),
        np.where(mine, decay.beta, pieces.beta),
        np.minimum(x, pieces.state),
        np.minimum(e, pieces.error),
        tight & own,
        est_x,
        est_e,
    )


def _tally(pieces: _Pieces, proof: _Proof, done: NDArray[np.bool_], tallies: list[_Tally]) -> None:
    """Add the finished proven pieces to their cells' figures."""
    for k in np.flatnonzero(done):
        t = tallies[int(pieces.cell[k])]
        t.pieces += 1
        t.beta = max(t.beta, float(proof.beta[k]))
        t.M = max(t.M, float(proof.M[k]))
        t.state = max(t.state, float(proof.state[k]))
        t.error = max(t.error, float(proof.error[k]))


def _take_decay(decay: DecayBounds, idx: NDArray[np.intp]) -> DecayBounds:
    return DecayBounds(
        decay.M[idx],
        decay.beta[idx],
        decay.P[idx],
        decay.margin[idx],
        decay.p_min[idx],
        decay.verified[idx],
        tuple(decay.method[i] for i in idx),
    )


def _failures(
    problem: RobustProblem,
    failing: _Pieces,
    seg_of_cell: NDArray[np.intp],
    final: NDArray[np.bool_],
    last: bool,
    tallies: list[_Tally],
) -> NDArray[np.bool_]:
    """Check the unproven pieces for counterexamples (centres; all corners of the final ones)
    and mark the cells whose final pieces show none as not proven; returns where the failing
    pieces are still to be bisected."""
    if last:
        owner, pts = _corners(failing.lo, failing.hi)
    else:
        owner, pts = _corners(failing.lo[final], failing.hi[final])
        owner = np.flatnonzero(final)[owner]
        centres = 0.5 * failing.lo[~final] + 0.5 * failing.hi[~final]
        owner = np.concatenate([owner, np.flatnonzero(~final)])
        pts = np.concatenate([pts, centres]) if pts.size else centres
    worst = _check_points(problem, failing, seg_of_cell, owner, pts, tallies)
    still = np.array([tallies[int(c)].open for c in failing.cell], dtype=bool)
    _not_proven(failing.take(final & still), worst[final & still], tallies, problem.options.depth)
    return ~final & still


def _level(
    problem: RobustProblem,
    fns: Functions,
    pieces: _Pieces,
    seg_of_cell: NDArray[np.intp],
    span: Array,
    tallies: list[_Tally],
    last: bool,
) -> _Pieces:
    """Prove every piece; finish the proven ones with tight bounds (all at the last level);
    check the unproven ones for counterexamples; return the rest bisected."""
    seg = seg_of_cell[pieces.cell]
    qlo, qhi = _q_boxes(problem, fns, seg, pieces.lo, pieces.hi, exact=False)
    enc = fns.box.enclose(qlo, qhi)
    Z = _family(enc, fns.layout.nz, fns.layout.nw, pieces.lo.shape[1])
    dim, can = _split_dims(pieces, enc.slope[0], enc.radius, enc.mean_value, span[pieces.cell])
    final = last | ~can | (pieces.refined >= problem.options.refine)
    proof = _prove_pieces(problem, pieces, seg, Z, final)
    is_open = np.array([tallies[int(c)].open for c in pieces.cell], dtype=bool)
    opt = problem.options
    if opt.alpha is None or opt.w_max is None:  # stability only: nothing to tighten
        near = np.ones(pieces.cell.size, dtype=bool)
    else:
        near = _near_floor(pieces, proof, tallies)
    done = proof.proven & ((proof.tight & near) | final)
    _tally(pieces, proof, done & is_open, tallies)
    refine = np.flatnonzero(proof.proven & ~done & is_open)
    bad = np.flatnonzero(~proof.proven & is_open)
    parts = [_bisect(_inherit(pieces.take(refine), proof, refine), dim[refine])]
    if bad.size:
        go = _failures(problem, pieces.take(bad), seg_of_cell, ~can[bad] | last, last, tallies)
        parts.append(_bisect(pieces.take(bad[go]), dim[bad[go]]))
    return _Pieces.concat(parts)


def _near_floor(pieces: _Pieces, proof: _Proof, tallies: list[_Tally]) -> NDArray[np.bool_]:
    """Where a proven piece's bounds are within REFINE_RTOL of its cell's floor (the largest
    float estimate of a piece centre's own ellipsoid bounds seen in the cell, this level's
    included): bisecting it could not lower the cell's figures much. The floor only decides
    what is refined; every figure reported is proven."""
    for k in np.flatnonzero(np.isfinite(proof.estimate_x) & np.isfinite(proof.estimate_e)):
        t = tallies[int(pieces.cell[k])]
        t.floor_x = max(t.floor_x, float(proof.estimate_x[k]))
        t.floor_e = max(t.floor_e, float(proof.estimate_e[k]))
    fx = np.array([tallies[int(c)].floor_x for c in pieces.cell])
    fe = np.array([tallies[int(c)].floor_e for c in pieces.cell])
    slack = 1.0 + REFINE_RTOL
    with np.errstate(invalid="ignore"):
        return np.asarray((proof.state <= slack * fx) & (proof.error <= slack * fe))


def _inherit(p: _Pieces, proof: _Proof, idx: NDArray[np.intp]) -> _Pieces:
    """The pieces ``idx`` (``p``) carrying their proof, one refinement further (for their
    halves)."""
    return _Pieces(
        p.cell,
        p.lo,
        p.hi,
        proof.M[idx],
        proof.beta[idx],
        proof.state[idx],
        proof.error[idx],
        p.refined + 1,
    )


def _result(cell: Cell, t: _Tally) -> BoxCertificate:
    lo, hi = np.asarray(cell.lo, dtype=np.float64), np.asarray(cell.hi, dtype=np.float64)
    if t.status != CERTIFIED:
        flo, fhi = t.failed if t.failed is not None else (None, None)
        return BoxCertificate(
            cell.v_lo,
            cell.v_hi,
            lo,
            hi,
            t.status,
            1,
            t.pieces,
            math.nan,
            math.inf,
            math.inf,
            math.inf,
            flo,
            fhi,
            t.car,
            t.car_abscissa if t.car is not None else math.nan,
            t.reason,
        )
    return BoxCertificate(
        cell.v_lo, cell.v_hi, lo, hi, CERTIFIED, 1, t.pieces, t.beta, t.M, t.state, t.error
    )


def _roots(problem: RobustProblem, cells: Sequence[Cell]) -> tuple[Array, Array]:
    """The cells as (C, 1 + d) boxes, v first; InputError for a malformed cell."""
    d = len(problem.names)
    lo = np.array([[c.v_lo, *np.ravel(c.lo)] for c in cells], dtype=np.float64)
    hi = np.array([[c.v_hi, *np.ravel(c.hi)] for c in cells], dtype=np.float64)
    if lo.shape != (len(cells), 1 + d) or hi.shape != lo.shape:
        raise InputError(f"each cell needs {d} uncertain bounds ({', '.join(problem.names)})")
    if not (np.isfinite(lo).all() and np.isfinite(hi).all() and np.all(lo <= hi)):
        raise InputError("every cell needs finite bounds with lo <= hi")
    return lo, hi


def certify_cells(problem: RobustProblem, cells: Sequence[Cell]) -> list[BoxCertificate]:
    """Certify each cell (speed interval x parameter box) of the problem; see the module doc.

    Parameters
    ----------
    problem : RobustProblem
        Plain data (model name or file, values, grid gains, options).
    cells : sequence of Cell
        Each inside one grid interval of ``problem.grid``; independent of each other.

    Returns
    -------
    list of BoxCertificate
        One per cell, in order.
    """
    cells = list(cells)
    if not cells:
        return []
    fns = functions(problem)
    seg_of_cell = grid_interval(problem.grid, cells)
    lo, hi = _roots(problem, cells)
    span = hi - lo
    tallies = [_Tally() for _ in cells]
    pieces = _Pieces.roots(lo, hi)
    for level in range(problem.options.depth + 1):
        if pieces.cell.size == 0:
            break
        pieces = _level(
            problem, fns, pieces, seg_of_cell, span, tallies, level == problem.options.depth
        )
    return [_result(c, t) for c, t in zip(cells, tallies, strict=True)]
