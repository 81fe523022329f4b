"""The entry function :func:`schedule` and its pointwise stage: the inputs and Assumptions 2 and
3 checked at every grid point, K by one batched Riccati computation, L by the observer LMIs, and
the certificate of every grid point (:func:`qfi_opt.certify.certify_arrays`); then the interval
and time-varying certificates of the other modules of this package."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import lmi
from ..arguments import checked, grid, instance, integer, matrix, one_of, optional, real
from ..certify import CertificateArrays, Search, certify_arrays
from ..design import check_weight, lqr_many
from ..errors import AssumptionError, InfeasibleError, InputError, option
from ..plant import MATCH_RTOL, LinearPlant, check_stabilizable
from ..robust import (
    RobustOptions,
    check_full_rank,
    check_uncertain,
    robust_certificate,
    robust_problem,
)
from ..symbolic import SymbolicPlant
from .core import Schedule, _Draft
from .enclosure import _PlantIntervals
from .intervals import _certify_intervals
from .matching import _check_matching_between, withdraw_unmatched_points
from .time_varying import time_varying_certificate

Array = NDArray[np.float64]

#: Grid points at which the common observer LMI is first solved (observer="constant").
_COMMON_OBSERVER_POINTS = 40


def _check_grid(plant: SymbolicPlant, parameter: str, grid: ArrayLike) -> Array:
    """The grid as a float64 array: 1-D, at least 2 values, strictly increasing, admissible."""
    if not isinstance(plant, SymbolicPlant):
        raise InputError(
            f"schedule needs a SymbolicPlant (load_model(...)); got {type(plant).__name__}"
        )
    info = plant.parameter(parameter)
    g = np.asarray(grid, dtype=np.float64)
    if g.ndim != 1 or g.size < 2:
        raise InputError(
            f"the grid of {parameter} must be 1-D with at least 2 values; got shape {g.shape}"
        )
    for val in (g[0], g[-1], *g[~np.isfinite(g)]):
        info.check(float(val))
    if not np.all(np.diff(g) > 0):
        raise InputError(f"the grid of {parameter} must be strictly increasing")
    if info.lower is not None:
        low = g <= info.lower if info.strict else g < info.lower
        if low.any():
            info.check(float(g[np.argmax(low)]))
    return g


@dataclass(frozen=True)
class _Options:
    """The design options of a schedule (as :func:`qfi_opt.design` takes them)."""

    K_method: str = "lqr"
    state_decay: float | None = None
    observer_decay: float | None = None
    max_observer_gain: float | None = None


def _check_options(
    observer: str, alpha: float | None, rate_bound: float | None, depth: int, design: _Options
) -> None:
    if observer not in ("scheduled", "constant"):
        raise InputError(
            f"{option('observer')} must be 'scheduled' or 'constant'; got {observer!r}"
        )
    if alpha is not None and not (math.isfinite(alpha) and alpha >= 0):
        raise InputError(f"{option('alpha')} must be finite and >= 0; got {alpha}")
    if rate_bound is not None and not (math.isfinite(rate_bound) and rate_bound >= 0):
        raise InputError(f"{option('rate_bound')} must be finite and >= 0; got {rate_bound}")
    if not (isinstance(depth, int) and 0 <= depth <= 20):
        raise InputError(f"{option('depth')} must be an integer in [0, 20]; got {depth}")
    if design.K_method not in ("lqr", "lmi"):
        raise InputError(f"{option('K_method')} must be 'lqr' or 'lmi'; got {design.K_method!r}")
    for name in ("state_decay", "observer_decay", "max_observer_gain"):
        val = getattr(design, name)
        if val is not None and not (math.isfinite(val) and val > 0):
            raise InputError(f"{option(name)} must be a positive finite number; got {val}")


def _check_robust(
    plant: SymbolicPlant,
    parameter: str,
    alpha: float | None,
    depth: int,
    uncertain: Mapping[str, Any] | None,
    nominal: Mapping[str, Any] | None,
    w_max: float | None,
    splits: Mapping[str, int] | None,
    refine: int | None,
) -> tuple[Any, RobustOptions | None]:
    """The box of uncertain parameters and how its cells are certified (None, None without
    ``uncertain``), checked before any work."""
    if uncertain is None:
        named = {"nominal": nominal, "w_max": w_max, "splits": splits, "refine": refine}
        given = [k for k, v in named.items() if v is not None]
        if given:
            raise InputError(
                f"{' and '.join(option(k) for k in given)} {'needs' if len(given) == 1 else 'need'} "
                f"{option('uncertain')} (a box of uncertain parameters NAME: (LO, HI))"
            )
        return None, None
    if w_max is not None and not (math.isfinite(w_max) and w_max >= 0):
        raise InputError(
            f"{option('w_max')} (the bound on ||w||) must be finite and >= 0; got {w_max}"
        )
    if refine is not None and not 0 <= refine <= 30:
        raise InputError(
            f"{option('refine')} (bisections of a proven piece to tighten its bounds) must be an "
            f"integer in [0, 30]; got {refine}"
        )
    box = check_uncertain(plant, parameter, uncertain, nominal, splits)
    more = {} if refine is None else {"refine": refine}
    return box, RobustOptions(alpha=alpha, w_max=w_max, depth=depth, **more)


@dataclass(frozen=True)
class _Bulk:
    """How the bulk work runs: ``cells`` certifies the uncertain cars' cells (None: here, as one
    batch); ``points`` the grid points in chunks of speeds (None: the whole grid as one joint
    problem, here)."""

    cells: Callable[[Any, Any], Any] | None = None
    points: Callable[[_Points, Callable[[float], None]], Any] | None = None


def _check_bulk(client: Any, chunk: int | None, stream: Any, box: Any) -> _Bulk:
    """What certifies the cells (with ``uncertain``: ``chunk`` cells a task) or the grid points
    (without: ``chunk`` speeds a task) in chunks, on a cluster and/or streamed
    (:mod:`qfi_opt.distributed`); the options checked before any work. Without ``chunk`` the
    grid points are one joint problem, with or without a client (chunks of speeds change the
    LMIs' arithmetic, so their last bits: the client never changes a result, ``chunk`` may)."""
    if client is None and chunk is None and stream is None:
        return _Bulk()
    from ..distributed import certify_box, check_bulk, chunked_points

    target = check_bulk(client, chunk, stream)
    if target is not None and box is None:
        raise InputError(
            f"{option('stream')} writes the uncertain cars' cells; give {option('uncertain')}"
        )
    if box is not None:
        return _Bulk(
            cells=lambda problem, box: certify_box(
                problem, box, client=client, chunk=chunk, stream=target
            )
        )
    if chunk is None:
        return _Bulk()
    return _Bulk(
        points=lambda points, progress: chunked_points(
            points, client=client, chunk=chunk, progress=progress
        )
    )


def _weights(plant: SymbolicPlant, Q: ArrayLike | None, R: ArrayLike | None) -> tuple[Array, Array]:
    """The LQR weights given, or the model's."""
    Q = plant.weights.get("Q") if Q is None else Q
    R = plant.weights.get("R") if R is None else R
    if Q is None or R is None:
        raise InputError(f"give the LQR weights {option('Q')} and {option('R')}")
    return check_weight(Q, "Q", plant.n, definite=False), check_weight(
        R, "R", plant.m, definite=True
    )


def _check_assumptions(
    plant: SymbolicPlant, parameter: str, g: Array, A: Array, B: Array, Bw: Array
) -> Array:
    """Assumptions 2 (stabilizable) and 3 (matched) at every grid point; returns Kw = -B^+ Bw."""
    # the PBH test only where A has an eigenvalue that is not clearly stable
    scale = np.maximum(1.0, np.abs(A).max(axis=(1, 2)) + np.abs(B).max(axis=(1, 2)))
    suspect = np.linalg.eigvals(A).real.max(axis=1) >= -1e-6 * scale
    for j in np.flatnonzero(suspect):
        lp = LinearPlant(A[j], B[j], Bw[j], name=plant.name)
        try:
            check_stabilizable(lp)
        except AssumptionError as exc:
            raise AssumptionError(f"at {parameter} = {g[j]:g}: {exc}") from None
    Kw = -np.linalg.pinv(B) @ Bw
    resid = np.linalg.norm(B @ Kw + Bw, axis=(1, 2), ord=2) / np.linalg.norm(Bw, axis=(1, 2), ord=2)
    if np.any(resid > MATCH_RTOL):
        k = int(np.argmax(resid))
        raise AssumptionError(
            f"the disturbance is not matched at {parameter} = {g[k]:g} (Assumption 3): relative "
            f"residual {resid[k]:.3g}; scheduling needs a matched disturbance at every grid point"
        )
    return Kw


def _state_feedback(
    A: Array, B: Array, Qm: Array, Rm: Array, opts: _Options, where: list[str]
) -> Array:
    """K at every grid point: batched LQR, or the decay-rate LMI (one block-diagonal solve) at
    ``state_decay`` (default: each point's LQR loop's decay rate), as :func:`qfi_opt.design`."""
    if opts.K_method == "lqr" or opts.state_decay is None:
        K, _ = lqr_many(A, B, Qm, Rm)
        if opts.K_method == "lqr":
            return K
        decay = -np.linalg.eigvals(A + B @ K).real.max(axis=1)
    else:
        decay = np.full(A.shape[0], opts.state_decay)
    K, res = lmi.state_feedback_gains(A, B, decay)
    for k, st in enumerate(res.status):
        lmi.raise_for_status(st, f"state-feedback LMI at {where[k]} (decay {decay[k]:.4g})")
    bad = np.linalg.eigvals(A + B @ K).real.max(axis=1) >= 0
    if bad.any():
        raise InfeasibleError(
            f"the state-feedback LMI returned a K that does not stabilize A + B K at "
            f"{where[int(np.argmax(bad))]}"
        )
    return K


def _observer_gains(
    A: Array, B: Array, Bw: Array, K: Array, observer: str, opts: _Options, first: int = 0
) -> Array:
    """L at every grid point (the observer LMIs, one block-diagonal solve); ``first``: the index
    in the whole grid of the stack's first point (for the messages)."""
    N, n, nw = Bw.shape
    rates = -np.linalg.eigvals(A + B @ K).real.max(axis=1)
    decay, bound = opts.observer_decay, opts.max_observer_gain
    sigma = np.full(N, decay) if decay is not None else rates
    if observer == "scheduled":
        L, res = lmi.observer_gains(Bw, sigma, bound)
        what = "" if bound is None else f", ||L|| <= {bound:g}"
        for k, st in enumerate(res.status):
            lmi.raise_for_status(
                st, f"observer-gain LMI at grid point {first + k} (decay {sigma[k]:.4g}{what})"
            )
        return L
    # one L for all grid points: the LMI at a subsample of them, then every grid point checked
    # (-L Bw at the decay rate asked); points that miss it join the LMI
    rate = float(np.min(sigma))
    use = np.unique(np.linspace(0, N - 1, min(N, _COMMON_OBSERVER_POINTS)).round().astype(int))
    for _ in range(4):
        L = lmi.common_observer_gain(Bw[use], rate, bound)
        slow = -np.linalg.eigvals(-L @ Bw).real.max(axis=1) < rate * (1 - 1e-6)
        if not slow.any():
            break
        use = np.union1d(use, np.flatnonzero(slow))
    return np.broadcast_to(L, (N, nw, n)).copy()


@dataclass(frozen=True, eq=False)
class _Points:
    """The pointwise stage over a run of grid points, as plain numpy data (what a worker is
    sent): A, B, Bw and Kw = -B^+ Bw there (N first), the weights Q and R, the design options,
    ``where`` (the points as messages name them) and ``first`` (the run's first index in the
    whole grid); K and L when they are already designed (a constant L is one gain for the whole
    grid, so it is designed from every point's K before the runs are certified)."""

    A: Array
    B: Array
    Bw: Array
    Kw: Array
    Q: Array
    R: Array
    where: tuple[str, ...]
    first: int
    observer: str
    opts: _Options
    search: Search
    K: Array | None = None
    L: Array | None = None

    def take(self, a: int, b: int) -> _Points:
        """Points a..b-1 (of this run)."""

        def cut(x: Array | None) -> Array | None:
            return None if x is None else x[a:b]

        return replace(
            self, A=self.A[a:b], B=self.B[a:b], Bw=self.Bw[a:b], Kw=self.Kw[a:b],
            where=self.where[a:b], first=self.first + a, K=cut(self.K), L=cut(self.L),
        )  # fmt: skip

    def feedback(self) -> Array:
        """K at every point of the run (one joint problem with K_method="lmi")."""
        if self.K is not None:
            return self.K
        return _state_feedback(self.A, self.B, self.Q, self.R, self.opts, list(self.where))

    def gains(self) -> tuple[Array, Array]:
        """K and L at every point of the run (the observer LMIs: one joint problem)."""
        K = self.feedback()
        if self.L is not None:
            return K, self.L
        return K, _observer_gains(self.A, self.B, self.Bw, K, self.observer, self.opts, self.first)

    def certify(self, K: Array, L: Array) -> CertificateArrays:
        """Every point's certificate (:func:`qfi_opt.certify.certify_arrays`), the state bound
        withdrawn where B Kw + Bw is not proven rounding."""
        raw = certify_arrays(self.A, self.B, self.Bw, K, self.Kw, L, search=self.search)
        pts, _ = withdraw_unmatched_points(raw, self.B, self.Kw, self.Bw)
        return pts


def certify_points(points: _Points) -> tuple[Array, Array, CertificateArrays]:
    """K, L and the certificates of a run of grid points: the work of one chunk of speeds (on
    a worker with a cluster, :func:`qfi_opt.distributed.chunked_points`)."""
    K, L = points.gains()
    return K, L, points.certify(K, L)


def _pointwise(
    points: _Points, bulk: _Bulk, report: Callable[[float, str], None]
) -> tuple[Array, Array, CertificateArrays]:
    """K, L and the certificates at every grid point: the whole grid as one joint problem
    (without ``chunk``, as always), or in chunks of speeds (:mod:`qfi_opt.distributed`)."""
    if bulk.points is None:
        K, L = points.gains()
        report(0.25, "gains designed")
        pts = points.certify(K, L)
    else:
        K, L, pts = bulk.points(points, lambda done: report(0.05 + 0.5 * done, "grid points"))
    report(0.55, "grid points certified")
    return K, L, pts


def _design_and_certify(
    plant: SymbolicPlant,
    parameter: str,
    g: Array,
    Q: ArrayLike | None,
    R: ArrayLike | None,
    alpha: float | None,
    observer: Literal["scheduled", "constant"],
    opts: _Options,
    depth: int,
    search: Literal["coarse", "full"],
    rate_bound: float | None,
    box: Any,
    robust_options: RobustOptions | None,
    bulk: _Bulk,
    progress: Callable[[float, str], None] | None,
) -> Schedule:
    """The work of :func:`schedule` once its inputs are checked: gains and certificates at the
    grid points, the intervals between them, the time-varying and the uncertain cars' ones."""
    Qm, Rm = _weights(plant, Q, R)
    report = progress or (lambda fraction, stage: None)
    A, B, Bw = plant.linearize_many(**{parameter: g})
    report(0.05, "linearized")
    Kw = _check_assumptions(plant, parameter, g, A, B, Bw)  # before any work
    if box is not None:
        check_full_rank(B, g, parameter)
    where = tuple(f"{parameter} = {v:g}" for v in g)
    points = _Points(A, B, Bw, Kw, Qm, Rm, where, 0, observer, opts, search)
    K, L, pts = _pointwise(points, bulk, report)
    draft = _Draft(g, K, L, pts, observer, plant.n, plant.nw)
    pi = _PlantIntervals.build(plant, parameter)
    intervals, pieces = _certify_intervals(pi, draft, depth)
    intervals = _check_matching_between(pi, plant, parameter, g, intervals)
    report(0.85, "intervals certified")
    tv = time_varying_certificate(pi, draft, intervals, pieces, rate_bound)
    report(1.0 if box is None else 0.9, "time-varying certificate")
    robust = None
    if box is not None and robust_options is not None:
        gains, lyap = (K, L), (pts.closed_loop.P, pts.observer.P)
        problem = robust_problem(plant, parameter, g, gains, lyap, box, robust_options)
        robust = (
            robust_certificate(problem, box) if bulk.cells is None else bulk.cells(problem, box)
        )
        report(1.0, "uncertain cars certified")
    return Schedule(
        model=plant,
        parameter=parameter,
        grid=g,
        A=A,
        B=B,
        Bw=Bw,
        K=K,
        Kw=Kw,
        L=L,
        Q=Qm,
        R=Rm,
        alpha=alpha,
        observer=observer,
        points=pts,
        intervals=tuple(intervals),
        time_varying=tv,
        assumptions=(),
        K_method=opts.K_method,
        state_decay=opts.state_decay,
        observer_decay=opts.observer_decay,
        max_observer_gain=opts.max_observer_gain,
        uncertain=robust,
    )


@checked(
    parameter=instance(str, what="the name of a parameter"),
    grid=grid,
    Q=optional(matrix),
    R=optional(matrix),
    alpha=optional(real),
    observer=one_of("scheduled", "constant"),
    K_method=one_of("lqr", "lmi"),
    state_decay=optional(real),
    observer_decay=optional(real),
    max_observer_gain=optional(real),
    depth=integer,
    search=one_of("coarse", "full"),
    rate_bound=optional(real),
    w_max=optional(real),
    refine=optional(integer),
)
def schedule(
    plant: SymbolicPlant,
    parameter: str,
    grid: ArrayLike,
    *,
    Q: ArrayLike | None = None,
    R: ArrayLike | None = None,
    alpha: float | None = None,
    observer: Literal["scheduled", "constant"] = "scheduled",
    observer_decay: float | None = None,
    K_method: Literal["lqr", "lmi"] = "lqr",
    state_decay: float | None = None,
    max_observer_gain: float | None = None,
    depth: int = 8,
    search: Literal["coarse", "full"] = "coarse",
    rate_bound: float | None = None,
    progress: Callable[[float, str], None] | None = None,
    uncertain: Mapping[str, tuple[float, float]] | None = None,
    nominal: Mapping[str, float] | None = None,
    w_max: float | None = None,
    splits: Mapping[str, int] | None = None,
    refine: int | None = None,
    client: Any = None,
    chunk: int | None = None,
    stream: Any = None,
) -> Schedule:
    """Design and certify the QFI law at every grid point of ``parameter`` and between them.

    Parameters
    ----------
    plant : SymbolicPlant
        The model (``load_model(...)``); its other parameters keep their bound values.
    parameter : str
        The scheduling parameter (e.g. "v").
    grid : (N,) array
        Strictly increasing admissible values, N >= 2.
    Q, R : arrays, optional
        LQR weights (default the model's).
    alpha : float, optional
        Bound on ||dw/dt|| (without it, the bounds per unit alpha).
    observer : {"scheduled", "constant"}
        "scheduled": L(v) from the observer LMI at each grid point (decay = that of A + B K unless
        ``observer_decay``); "constant": one L for the whole range with a common Lyapunov matrix.
    observer_decay : float, optional
        Decay rate [1/s] asked of -L Bw (default: that of A + B K there; the slowest, constant L).
    K_method : {"lqr", "lmi"}
        "lqr": K by LQR at each grid point; "lmi": as in :func:`qfi_opt.design` at
        ``state_decay`` (default: that point's LQR rate). K is interpolated linearly between
        grid points, and the interval certificates prove what is deployed.
    state_decay : float, optional
        Decay rate [1/s] of A + B K for ``K_method="lmi"``.
    max_observer_gain : float, optional
        Bound on ||L|| in the observer LMIs.
    depth, search : int, {"coarse", "full"}
        Bisections per grid interval before "not certified"; effort of the (M, beta) searches.
    rate_bound : float, optional
        Bound on |dv/dt| for the time-varying certificate without the rate correction (None:
        any rate, with the corrected observer).
    progress : callable, optional
        progress(fraction done, stage) after each stage.
    uncertain : mapping NAME -> (LO, HI), optional
        Parameters known only to lie in a box (any but ``parameter``): gains designed at the
        nominal values; ``Schedule.uncertain`` certifies the true car's closed loop for every
        ``parameter`` in the range and every point of the box (:mod:`qfi_opt.robust`).
    nominal : mapping NAME -> value, optional
        The uncertain parameters' nominal values, inside their ranges (default the plant's).
    w_max : float, optional
        Bound on ||w||: the robust state and error bounds need it together with ``alpha``.
    splits : mapping NAME -> int, optional
        Cut each uncertain range into that many parts up front (the per-box results).
    refine : int, optional
        Bisections a proven piece of a cell may still take (within ``depth``) to tighten its
        bounds while they exceed 1.25 times the cell's floor (default 8, 0: none; each level can
        double the cost; needs ``uncertain``). Tighter with more in practice, not cell by cell
        a theorem (:data:`qfi_opt.robust.problem.REFINE`).
    client : dask.distributed.Client, optional
        Run the chunks on the cluster's workers (:mod:`qfi_opt.distributed`); the results are
        those of the same ``chunk`` without a client, to the last bit.
    chunk : int, optional
        With ``uncertain``: cells per chunk (32 with a client; results do not depend on it).
        Without: runs of ``chunk`` speeds, each designed and certified pointwise as its own joint
        problem (default: the whole grid), which changes the last bits (every point re-verified;
        the intervals, chunk boundaries included, proven over the whole grid from both ends).
    stream : str, Path or qfi_opt.distributed.Stream, optional
        Write the cells to this Parquet file as their chunks finish (a row per interval x
        sub-box), keeping only summaries (``Schedule.uncertain.cells`` empty); needs ``uncertain``.
    """
    g = _check_grid(plant, parameter, grid)
    opts = _Options(K_method, state_decay, observer_decay, max_observer_gain)
    _check_options(observer, alpha, rate_bound, depth, opts)
    box, robust_options = _check_robust(
        plant, parameter, alpha, depth, uncertain, nominal, w_max, splits, refine
    )
    bulk = _check_bulk(client, chunk, stream, box)
    if box is not None:  # the gains are designed at the nominal car
        plant = plant.with_values(**box.nominal_values)
    return _design_and_certify(
        plant, parameter, g, Q, R, alpha, observer, opts, depth, search, rate_bound, box,
        robust_options, bulk, progress,
    )  # fmt: skip
