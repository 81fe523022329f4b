"""The reachable worst case sup_{||c|| = 1} int_0^inf ||G' exp(A' s) C' c|| ds, bounded from above.

For z' = A z + G d, ||d|| <= alpha, the reachable worst case of ||C z|| is alpha sup_c f(c),
f(c) = int_0^inf ||H(s)' c|| ds with H(s) = C exp(A s) G (the proof of Theorem 2(b) with the
impulse response of (15); :mod:`qfi_opt.worst_case` reaches it). The L1 bound of
:mod:`qfi_opt.l1_bound` is int ||H(s)|| ds, the operator norm inside the integral: above
sup_c f(c) by up to sqrt(rank) when the response rotates. Here:

1. The step enclosures of :func:`qfi_opt.l1_bound._recursion` give, for every y,
   f(y) <= U(y) = sum_k [h/2 (||S_k' y|| + ||E_k' y||) + r_k ||y||] + tau ||y||, with S_k, E_k
   the enclosures of H at the ends of step k after its second-order expansion (the integrand is
   convex along the step), r_k its remainder and error radius and tau the tail bound; every
   term in outward rounding.
2. f is convex, positively homogeneous and even. The directions are covered by the cones over
   boxes Q on the faces y_i = 1 of the cube. For a box with vertices v_j and centre m, every
   y in cone(Q) with ||y|| <= 1 lies in conv(0, v_j ||m|| / (m . v_j)) (as m . y / ||m|| <= 1),
   so sup over those y of f <= max_j U(v_j) ||m|| / (m . v_j): the loss is 1 / cos of the
   box's angular radius (second order), not ||v_j|| / min ||y||.
3. Branch and bound: the box of largest bound is split along its widest side until that bound
   is within ``tol`` of the best value of f found (box centres, then an ascent), or a budget of
   splits is spent. The maximum bound over the boxes left is sound at any stop.

The tail beyond the steps is tau ||y|| (the L1 bound's, in the norm of P) or, given a proven
invariant ellipsoid Q of z' = A z + G d, direction-wise: sqrt(y' C Phi Q Phi' C' y) plus the
error of Phi (:func:`_ellipsoid_tail`). The float estimate of f leaves the tail out.
"""

from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from .l1_bound import CHUNK, H_RATE, _recursion, _State, _step_terms, _tail
from .verify import TINY, Enclosure, exact, gamma, max_eig_upper, norm2_upper

if TYPE_CHECKING:
    from .certify import DecayBounds

__all__ = ["DirectionSup", "direction_sup", "l1_direction_gains", "step_enclosures"]

Array = NDArray[np.float64]

#: Steps whose operator-norm contributions add up to at most this fraction of the L1 bound are
#: bounded by that contribution times ||y|| (sound; saves work on the decayed part).
LUMP_RTOL = 1e-3
#: The steps stop once the tail bound is below this fraction of their sum (it is kept in the
#: bound; the L1 bound's TAIL_RTOL is stricter, for a figure that is not searched).
TAIL_STOP = 1e-3
#: Branch and bound: stop once the largest box bound is within TOL of the best value found ...
TOL = 0.05
#: ... or after this many box splits.
MAX_SPLITS = 1000
#: Boxes split per round (their new vertices are bounded in one batch).
BATCH = 32
#: Output dimensions above this get no direction-wise bound (a box has 2^(p-1) vertices).
MAX_DIM = 8
#: Box coordinates are integers over 2^DEPTH (exact in float64).
DEPTH = 40
#: Entries of the (batch, steps, channels) arrays formed at once.
BLOCK = 2_000_000


def _inflate(x: Array, k: int) -> Array:
    """A nonnegative figure computed with k roundings, raised to stay an upper bound (two more
    roundings: the factor's and the product's)."""
    return x * (1.0 + gamma(k + 2)) + TINY


@dataclass(frozen=True)
class Tail:
    """A bound on int_t^inf ||H(s)' y|| ds beyond the steps: the smaller of ``op`` ||y|| (the
    tail of :func:`qfi_opt.l1_bound._tail`) and, given a proven invariant ellipsoid Q of
    z' = A z + G d (:func:`qfi_opt.certify.ellipsoid_bounds`), sqrt(y' R y) + ``err`` ||y||
    with R the enclosure of C Phi Q Phi' C' (:func:`_ellipsoid_tail`)."""

    op: float
    R: Enclosure | None = None
    err: float = math.inf

    @property
    def largest(self) -> float:
        """The tail bound for the worst unit y."""
        if self.R is None:
            return self.op
        big = float(np.sqrt(max(float(max_eig_upper(self.R.sym())), 0.0)))
        return min(self.op, float(_inflate(np.array(big + self.err), 4)))


@dataclass(frozen=True)
class Steps:
    """The enclosures of one impulse response H(s) = C exp(A s) G of :func:`step_enclosures`.

    Per step k of length h, (K, p, q) enclosures ``S``, ``E`` of C Phi_k G and C Phi_k (I + h A) G
    (its ends after the second-order expansion) and ``H`` of C Phi_k exp(A [0, h]) G (the step's
    hull), their radii raised by :func:`_radius`; (K,) coefficients of ||y||: ``rem`` (the
    expansion's remainder) and ``err`` (the error radius of Phi_k); ``lumped``: the steps moved
    into a coefficient of ||y||; ``tail`` beyond the steps; ``l1`` the operator-norm bound of the
    same steps.
    """

    h: float
    S: Enclosure
    E: Enclosure
    H: Enclosure
    rem: Array
    err: Array
    lumped: float
    tail: Tail
    l1: float


def _radius(X: Enclosure, p: int) -> Enclosure:
    """X with rad + gamma(p) |mid|, rounded up: covers X.rad and the rounding of y' X.mid."""
    return Enclosure(X.mid, _inflate(X.rad + gamma(p) * np.abs(X.mid), 4))


def _ellipsoid_tail(st: _State, C: Array, M: float, Q: Array | None, op: float) -> Tail:
    """The tail from t on, exp(A t) = Phi + e (||e||_2 <= M eps): with ||d|| <= 1 every
    int_0^inf exp(A tau) G d dtau lies in {w' Q^-1 w <= 1} (the reachable set of z' = A z + G d
    from 0, closed), so int_t^inf ||H(s)' y|| ds = sup_d y' C exp(A t) w <= ||Q^1/2 exp(A' t) C' y||
    <= sqrt(y' C Phi Q Phi' C' y) + sqrt(lambda_max(Q)) M eps ||C|| ||y||."""
    if Q is None or not np.isfinite(Q).all():
        return Tail(op)
    from .l1_bound import _norm

    CP = exact(C) @ exact(st.phi[0])
    R = (CP @ exact(Q) @ CP.T).sym()
    q_hi = float(max_eig_upper(exact(Q)))
    err = np.sqrt(max(q_hi, 0.0)) * M * float(st.eps[0]) * _norm(C)
    err_up = float(_inflate(np.array(err), 6))
    if not (np.isfinite(R.rad).all() and np.isfinite(R.mid).all() and math.isfinite(err_up)):
        return Tail(op)
    return Tail(op, R, err_up)


def step_enclosures(
    A: Enclosure,
    C: Array,
    G: Array,
    M: float,
    beta: float,
    P: Array,
    T: float,
    *,
    steps: int,
    max_steps: int,
    Q: Array | None = None,
) -> Steps | None:
    """The step enclosures of H(s) = C exp(A s) G for one A (an enclosure (1, n, n)) with a
    proven decay certificate (M, beta, P) (as :func:`qfi_opt.l1_bound.l1_lyapunov`, same
    step h), until the tail (with the invariant ellipsoid Q when given, :class:`Tail`) is below
    TAIL_STOP of the sum, T or ``max_steps``; None if not finite.
    """
    from .certify import _expm_step, _inf_norm_upper

    n = A.mid.shape[1]
    Mv, bv, Pv = np.array([M]), np.array([beta]), P[None]
    with np.errstate(all="ignore"):
        h = np.minimum(np.minimum(T / steps, H_RATE / norm2_upper(A)), 0.5 / _inf_norm_upper(A))
    if not (np.isfinite(h[0]) and h[0] > 0):
        return None
    E, hull = _expm_step(A, h)
    st = _State(np.eye(n)[None], np.zeros(1), np.zeros(1))
    got: list[dict[str, Enclosure]] = []
    done, total, tail = 0, 0.0, Tail(math.inf)
    while done < max_steps:
        parts, eps_k, st = _recursion(E, hull, A, C, G, Mv, bv, h, CHUNK, st)
        terms = _step_terms(parts, eps_k, hull, A, C, G, Mv, h)
        parts = {**parts, "rem": exact(terms["rem"]), "err": exact(terms["err"])}
        got.append({k: Enclosure(v.mid[0], v.rad[0]) for k, v in parts.items()})
        done += CHUNK
        total += float(_lumps(got[-1], float(h[0])).sum())
        tail = _ellipsoid_tail(st, C, M, Q, float(_tail(st, C, G, Mv, bv, Pv)[0]))
        end = tail.largest
        if not math.isfinite(end + total) or end <= TAIL_STOP * total or done * h[0] >= T:
            break
    if not math.isfinite(tail.largest + total):
        return None
    cat = {
        k: Enclosure(*(np.concatenate([getattr(g[k], a) for g in got]) for a in ("mid", "rad")))
        for k in got[0]
    }
    return _lump(float(h[0]), cat, tail)


def _lumps(parts: dict[str, Enclosure], h: float) -> Array:
    """Per step, the operator-norm bound of :mod:`qfi_opt.l1_bound` (||H' y|| <= ||H|| ||y||)."""
    from .l1_bound import spectral_norm_upper

    with np.errstate(all="ignore"):
        nS, nE = spectral_norm_upper(parts["start"]), spectral_norm_upper(parts["end"])
        nH = spectral_norm_upper(parts["hull"])
        trap = _inflate(0.5 * h * (nS + nE) + parts["rem"].mid, 3)
        return _inflate(np.minimum(h * nH, trap) + parts["err"].mid, 3)


def _lump(h: float, parts: dict[str, Enclosure], tail: Tail) -> Steps:
    """Steps sorted by operator-norm contribution; the smallest, adding up to LUMP_RTOL of the
    whole, moved into the coefficient of ||y||."""
    each = _lumps(parts, h)
    l1 = float(_inflate(np.array(each.sum() + tail.op), each.size + 4))
    order = np.argsort(each)
    small = np.cumsum(each[order]) <= LUMP_RTOL * l1
    drop, keep = order[small], np.sort(order[~small])
    lumped = float(_inflate(np.array(each[drop].sum()), drop.size + 4))
    p = parts["start"].mid.shape[1]
    enc = {
        k: _radius(Enclosure(parts[k].mid[keep], parts[k].rad[keep]), p)
        for k in ("start", "end", "hull")
    }
    rem, err = parts["rem"].mid[keep], parts["err"].mid[keep]
    return Steps(h, enc["start"], enc["end"], enc["hull"], rem, err, lumped, tail, l1)


def tail_upper(tail: Tail, Y: Array, ny: Array) -> Array:
    """The :class:`Tail` bound for each row y of Y (||y|| <= ny given), in outward rounding:
    y' R y <= fl(y' R.mid y) + |y|' (R.rad + gamma(2p + 2) |R.mid|) |y|."""
    out = tail.op * ny
    if tail.R is None:
        return _inflate(out, 2)
    p = Y.shape[1]
    ay = np.abs(Y)
    quad = np.einsum("bp,bp->b", Y @ tail.R.mid, Y)
    slack = np.einsum(
        "bp,bp->b", ay @ _inflate(tail.R.rad + gamma(2 * p + 2) * np.abs(tail.R.mid), 4), ay
    )
    q_up = _inflate(np.maximum(quad, 0.0), 2) + _inflate(slack, 2 * p + 4)
    ell = _inflate(np.sqrt(q_up), 2) + tail.err * ny
    return _inflate(np.minimum(out, ell), 2)


def _flat(X: Enclosure) -> tuple[Array, Array]:
    """The (p, K q) matrices of an enclosure (K, p, q), so that y' X_k for all k is one product."""
    K, p, q = X.mid.shape
    return tuple(
        np.ascontiguousarray(a.transpose(1, 0, 2).reshape(p, K * q)) for a in (X.mid, X.rad)
    )  # type: ignore[return-value]


def _row_norms(X: tuple[Array, Array], q: int, y: Array, ay: Array) -> Array:
    """Upper bounds on ||X_k' y|| for every X_k in the enclosure (radii of :func:`_radius`, as
    :func:`_flat`), (B, K): || |fl(y' X.mid)| + |y|' X.rad ||, rounding and underflow covered."""
    p = y.shape[1]
    mid = y @ X[0]
    rad = _inflate(ay @ X[1], 2 * p + 4)
    big = np.abs(mid) + rad
    sq = np.square(big).reshape(y.shape[0], -1, q).sum(axis=2)
    return _inflate(np.sqrt(sq), q + 4) + math.sqrt(q) * 2.0**-530


def upper(st: Steps, Y: Array) -> Array:
    """U(y) >= f(y) for each row y of Y (B, p), in outward rounding: per step the smaller of
    h ||H_k' y|| and h/2 (||S_k' y|| + ||E_k' y||) + rem_k ||y||, plus err_k ||y||, and the
    tail times ||y|| (module docstring, step 1)."""
    Y = np.asarray(Y, dtype=np.float64)
    K, _p, q = st.S.mid.shape
    S, E, H = _flat(st.S), _flat(st.E), _flat(st.H)
    ny = norm2_upper(exact(Y[:, None, :]))
    out = np.empty(Y.shape[0])
    rows = max(1, BLOCK // max(1, K * q))
    for a in range(0, Y.shape[0], rows):
        y, n_y = Y[a : a + rows], ny[a : a + rows, None]
        ay = np.abs(y)
        trap = 0.5 * st.h * (_row_norms(S, q, y, ay) + _row_norms(E, q, y, ay)) + st.rem * n_y
        hull = st.h * _row_norms(H, q, y, ay)
        terms = _inflate(np.minimum(_inflate(trap, 3), hull) + st.err * n_y, 3)
        total = terms.sum(axis=1) + st.lumped * n_y[:, 0] + tail_upper(st.tail, y, n_y[:, 0])
        out[a : a + rows] = _inflate(total, K + 8)
    return np.where(np.isfinite(out), out, math.inf)


def estimate(st: Steps, Y: Array) -> tuple[Array, Array]:
    """Float estimates of f(y) (the trapezoid sum of the midpoints, no tail) and of its gradient
    sum_k h/2 (X_k X_k' y / ||X_k' y||) for each row y of Y (not a bound: for the search)."""
    K, p, q = st.S.mid.shape
    val = np.zeros(Y.shape[0])
    grad = np.zeros_like(Y)
    for X in (st.S.mid, st.E.mid):
        flat = X.transpose(1, 0, 2).reshape(p, K * q)
        v = (Y @ flat).reshape(Y.shape[0], K, q)
        nv = np.linalg.norm(v, axis=2)
        val += 0.5 * st.h * nv.sum(axis=1)
        w = np.divide(v, nv[..., None], out=np.zeros_like(v), where=nv[..., None] > 0)
        grad += 0.5 * st.h * (w.reshape(Y.shape[0], K * q) @ flat.T)
    return val, grad


def _ascend(st: Steps, c: Array, iters: int = 30) -> tuple[float, Array]:
    """c <- grad f(c) / ||grad f(c)|| (never decreases a convex, positively homogeneous f) from
    the unit c; the best value and direction."""
    best, best_c = -math.inf, c
    for _ in range(iters):
        val, g = estimate(st, c[None])
        if val[0] <= best * (1.0 + 1e-12):
            break
        best, best_c = float(val[0]), c
        ng = np.linalg.norm(g[0])
        if not ng > 0:
            break
        c = g[0] / ng
    return best, best_c


def _start(st: Steps) -> tuple[float, Array]:
    """The best ascent from the axes and the leading eigenvectors of sum_k S_k S_k'."""
    p = st.S.mid.shape[1]
    gram = np.einsum("kpq,krq->pr", st.S.mid, st.S.mid)
    _, vecs = np.linalg.eigh(gram)
    starts = np.vstack([np.eye(p), vecs[:, ::-1][:, :2].T])
    vals, _ = estimate(st, starts)
    return max((_ascend(st, starts[k]) for k in np.argsort(vals)[::-1][:3]), key=lambda r: r[0])


@dataclass(frozen=True)
class DirectionSup:
    """The result of :func:`direction_sup`: ``upper`` is proven (>= sup_c f(c)); ``lower`` the
    best float value of f found (at ``direction``); ``converged`` whether upper <= (1 + tol)
    lower was reached within the budget; ``splits`` the boxes split."""

    upper: float
    lower: float
    direction: Array
    splits: int
    converged: bool


@dataclass(frozen=True)
class _Box:
    """A box {y_face = 1, lo_j <= y_j 2^DEPTH <= hi_j} on a face of the cube (other coords j)."""

    face: int
    lo: tuple[int, ...]
    hi: tuple[int, ...]


def _point(face: int, ints: Array) -> Array:
    """The points y with y_face = 1 and the other coordinates ints / 2^DEPTH (exact), (B, p)."""
    ints = np.atleast_2d(np.asarray(ints, dtype=np.float64))
    return np.insert(np.ldexp(ints, -DEPTH), face, 1.0, axis=1)


def _corners(box: _Box) -> list[tuple[int, tuple[int, ...]]]:
    """The keys (face, integer coordinates) of the box's vertices."""
    return [(box.face, c) for c in itertools.product(*zip(box.lo, box.hi, strict=True))]


def _bound(box: _Box, cache: dict[tuple[int, tuple[int, ...]], float]) -> float:
    """max_j U(v_j) ||m|| / (m . v_j), rounded up (module docstring, step 2); inf where some
    m . v_j is not proven positive."""
    keys = _corners(box)
    V = _point(box.face, np.array([k[1] for k in keys], dtype=np.float64).reshape(len(keys), -1))
    m = _point(box.face, (np.array(box.lo, dtype=np.float64) + np.array(box.hi)) / 2.0)
    dot = exact(V) @ exact(m.T)  # (vertices, 1), with its rounding radius
    low = dot.mid[:, 0] - dot.rad[:, 0]
    low = low - np.abs(low) * gamma(2) - TINY
    if not (low > 0).all():
        return math.inf
    nm = float(norm2_upper(exact(m))[()])
    vals = np.array([cache[k] for k in keys])
    return float(_inflate(np.max(vals * nm / low), 4))


def _split(box: _Box) -> tuple[_Box, _Box] | None:
    """The two halves along the widest side (None when the box is a point)."""
    if not box.lo:
        return None
    widths = np.array(box.hi) - np.array(box.lo)
    j = int(np.argmax(widths))
    if widths[j] < 2:
        return None
    mid = (box.lo[j] + box.hi[j]) // 2
    hi1 = (*box.hi[:j], mid, *box.hi[j + 1 :])
    lo2 = (*box.lo[:j], mid, *box.lo[j + 1 :])
    return _Box(box.face, box.lo, hi1), _Box(box.face, lo2, box.hi)


class _Search:
    """The boxes (a heap by bound), the bounds U at the vertices seen, and the best f found."""

    def __init__(self, st: Steps) -> None:
        self.st = st
        self.cache: dict[tuple[int, tuple[int, ...]], float] = {}
        self.heap: list[tuple[float, int, _Box]] = []
        self.count = 0
        self.lower, self.direction = _start(st)

    def add(self, boxes: list[_Box]) -> None:
        """Bound the boxes (their new vertices in one batch) and push them; the box centres'
        values of f raise the best found (with an ascent from a better one)."""
        new = sorted({k for b in boxes for k in _corners(b)} - self.cache.keys())
        for face in {k[0] for k in new}:
            keys = [k for k in new if k[0] == face]
            ints = np.array([k[1] for k in keys], dtype=np.float64).reshape(len(keys), -1)
            self.cache.update(zip(keys, upper(self.st, _point(face, ints)), strict=True))
        for b in boxes:
            self.count += 1
            heapq.heappush(self.heap, (-_bound(b, self.cache), self.count, b))
        centres = np.vstack(
            [_point(b.face, (np.array(b.lo, float) + np.array(b.hi)) / 2.0) for b in boxes]
        )
        centres /= np.linalg.norm(centres, axis=1, keepdims=True)
        vals, _ = estimate(self.st, centres)
        k = int(np.argmax(vals))
        if vals[k] > self.lower:
            self.lower, self.direction = _ascend(self.st, centres[k])

    @property
    def top(self) -> float:
        return -self.heap[0][0]


def direction_sup(st: Steps, *, tol: float = TOL, max_splits: int = MAX_SPLITS) -> DirectionSup:
    """A proven upper bound on sup_{||c|| = 1} f(c) (module docstring): branch and bound over
    the boxes of the p faces y_i = 1 of the cube (f is even), until the largest box bound is
    within ``tol`` of the best f found or ``max_splits`` boxes have been split."""
    p = st.S.mid.shape[1]
    full = tuple([-(2**DEPTH)] * (p - 1)), tuple([2**DEPTH] * (p - 1))
    search = _Search(st)
    search.add([_Box(i, *full) for i in range(p)])
    splits = 0
    while search.top > (1.0 + tol) * search.lower and splits < max_splits:
        todo: list[tuple[float, int, _Box]] = []
        while search.heap and len(todo) < BATCH and search.top > (1.0 + tol) * search.lower:
            todo.append(heapq.heappop(search.heap))
        halves = [_split(b[2]) for b in todo]
        if any(h is None for h in halves):  # a point: nothing left to refine
            for b in todo:
                heapq.heappush(search.heap, b)
            break
        search.add([c for h in halves if h is not None for c in h])
        splits += len(todo)
    top = search.top
    return DirectionSup(
        top, search.lower, search.direction, splits, top <= (1.0 + tol) * search.lower
    )


def l1_direction_gains(
    A: Enclosure,
    G: Array,
    C: Array,
    decay: DecayBounds,
    *,
    tol: float = TOL,
    Q: Array | None = None,
    lam: Array | None = None,
) -> Array:
    """Proven upper bounds on sup_{||c|| = 1} int_0^inf ||G' exp(A' s) C' c|| ds for each A of
    the stack (the reachable worst case of ||C z|| for z' = A z + G d, ||d|| <= 1): never above
    the operator-norm L1 bound of the same steps. The decay certificate is re-proven from its P
    (:func:`qfi_opt.certify.verify_decay`) as in :func:`qfi_opt.certify.l1_gains`; inf where
    that fails, where C has more than MAX_DIM rows, or where the steps are not finite. ``Q``,
    ``lam``: invariant ellipsoids of z' = A z + G d, ||d|| <= 1, with their rates (stacks), for
    the tail (:func:`_ellipsoid_tail`); each re-proven first
    (:func:`qfi_opt.certify.verify_ellipsoid`), and not used where that fails."""
    from .certify import L1_MAX_STEPS, L1_STEPS, verify_decay, verify_ellipsoid

    out = np.full(A.mid.shape[0], math.inf)
    if C.shape[0] > MAX_DIM:
        return out
    decay = verify_decay(A, decay.P, "L1 tail")
    if Q is not None:
        given = np.full(A.mid.shape[0], np.nan) if lam is None else lam
        Q = np.where(verify_ellipsoid(A, G, Q, given)[:, None, None], Q, np.nan)
    with np.errstate(all="ignore"):
        T_all = np.log(1e4 * decay.M) / np.abs(decay.beta)
    ok = decay.verified & (decay.beta < 0) & np.isfinite(T_all) & (T_all > 0)
    for i in np.flatnonzero(ok):
        st = step_enclosures(
            Enclosure(A.mid[i : i + 1], A.rad[i : i + 1]),
            C,
            G,
            float(decay.M[i]),
            float(decay.beta[i]),
            decay.P[i],
            float(T_all[i]),
            steps=L1_STEPS,
            max_steps=L1_MAX_STEPS,
            Q=None if Q is None else Q[i],
        )
        if st is not None:
            out[i] = min(direction_sup(st, tol=tol).upper, st.l1)
    return out
