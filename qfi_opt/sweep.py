"""Simulation of whole sweeps: many speeds at once, and a time-varying speed.

* :func:`simulate_batch` simulates the scheduled law at N constant speeds in one call. The
  reference path runs the CasADi integrator of :func:`qfi_opt.simulate` at every speed; the fast
  path (``method="exact"``, for models whose f is linear) steps the exact discretisation of the
  closed loop: one matrix exponential per speed of the loop augmented with the disturbance's
  cubic Hermite interpolant (w and dw/dt at the samples, dw/dt from CasADi's derivative of w),
  then one batched matrix-vector product per output sample for all speeds together.
* :func:`simulate_scheduled` simulates a speed trajectory v(t) (e.g. braking 40 -> 10 m/s)
  through a CasADi integrator, with the gains scheduled along it and the observer's rate
  correction -dL/dt x (see :mod:`qfi_opt.schedule`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Literal, cast, overload

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .arguments import checked, function, matrix, one_of, optional, real
from .disturbances import (
    AnyDisturbance,
    Constant,
    Disturbance,
    Function_,
    RateSamples,
    Samples,
    SmoothStep,
    as_disturbance,
    parse_disturbance,
)
from .errors import InputError, SolverError
from .peaks import BatchPeaks, check_fits, chunk_speeds
from .plant import as_matrix
from .scan import ScanOutputs, backend, scan
from .schedule import Schedule
from .simulate import ATOL, RTOL, Trajectory, output_grid, simulate

__all__ = [
    "BatchPeaks",
    "BatchTrajectory",
    "ScheduledTrajectory",
    "SpeedProfile",
    "simulate_batch",
    "simulate_chunks",
    "simulate_scheduled",
]

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class BatchTrajectory:
    """N simulated closed loops on one output grid.

    ``t`` (T,), ``v`` (N,), ``x`` (N, T, n), ``w``, ``w_hat``, ``e`` (N, T, nw), ``u`` (N, T, m).
    """

    t: Array
    v: Array
    x: Array
    w: Array
    w_hat: Array
    e: Array
    u: Array
    compensate: bool
    method: str
    disturbances: tuple[AnyDisturbance, ...] = ()

    def at(self, k: int, schedule: Schedule) -> Trajectory:
        """Trajectory k of the batch (for :meth:`qfi_opt.Trajectory.check` and the figures)."""
        scale = max(
            float(np.abs(self.x[k, 0]).max(initial=0.0)), float(np.abs(self.w[k]).max(initial=0.0))
        )
        return Trajectory(
            t=self.t,
            x=self.x[k],
            w=self.w[k],
            w_hat=self.w_hat[k],
            e=self.e[k],
            u=self.u[k],
            compensate=self.compensate,
            design=schedule.design_at(float(self.v[k])),
            disturbance=self.disturbances[k],
            atol=ATOL * (scale if scale > 0 else 1.0),
        )


@dataclass(frozen=True)
class _AtSpeed:
    """What a disturbance spec needs of a plant (model, parameter values, nw), without a
    linearization per speed."""

    model: Any
    parameters: dict[str, float]
    nw: int


def _per_speed(w: Any, schedule: Schedule, v: Array) -> list[AnyDisturbance]:
    """One disturbance per speed: a spec string built at each speed's parameters, a list of N
    library disturbances (one per speed, e.g. each speed's worst case), or w itself."""
    nw = schedule.model.nw
    if _is_list(w):
        if len(w) != v.size:
            raise InputError(f"{len(w)} disturbances given for {v.size} speeds; give one per speed")
        return [as_disturbance(d, nw) for d in w]
    if isinstance(w, str):
        return _spec_per_speed(w, schedule, v)
    d = as_disturbance(w, nw)
    return [d] * v.size


def _spec_per_speed(spec: str, schedule: Schedule, v: Array) -> list[AnyDisturbance]:
    """A spec string at each speed. Only "crosswind" depends on the plant's parameters: it is
    parsed once, and its amplitude at every speed comes from one mapped CasADi evaluation of
    the model's ``crosswind(v_w, p)`` (the per-speed parse when that is not possible)."""
    model, nw = schedule.model, schedule.model.nw

    def at(vk: float) -> AnyDisturbance:
        return parse_disturbance(
            spec, _AtSpeed(model, {**model.values, schedule.parameter: vk}, nw)
        )

    first = at(float(v[0]))
    if spec.partition(":")[0].strip().lower() != "crosswind":
        return [first] * v.size
    amps = _crosswind_amplitudes(schedule, spec, v)
    if (
        amps is None
        or not isinstance(first, Disturbance)
        or not np.allclose(amps[0], first.amplitude, rtol=1e-13, atol=0.0)
    ):
        return [first, *(at(float(vk)) for vk in v[1:])]
    return _Scaled(first, amps)


class _Scaled(list[AnyDisturbance]):
    """One disturbance per speed, all ``profile`` with the amplitudes ``amps`` (N, nw)."""

    def __init__(self, profile: Disturbance, amps: Array):
        cls, state = type(profile), profile.__dict__
        items = []
        for a in amps:  # copies of profile with another (already checked) amplitude
            d = object.__new__(cls)
            d.__dict__.update(state)
            d.__dict__["amplitude"] = a
            items.append(d)
        super().__init__(items)
        self.profile, self.amps = profile, amps


def _crosswind_amplitudes(schedule: Schedule, spec: str, v: Array) -> Array | None:
    """F_w / (m v) of ``crosswind:vw=..`` at every speed (N, nw), or None when the model's
    crosswind function does not take CasADi symbols or gives a non-finite value."""
    model, module = schedule.model, schedule.model.module
    if module is None:
        return None
    try:
        items = (x.strip() for x in spec.partition(":")[2].split(","))
        v_w = float(dict(x.split("=", 1) for x in items if x)["vw"])
        vs = ca.SX.sym("v")
        values = {
            q.name: (vs if q.name == schedule.parameter else model.values[q.name])
            for q in model.parameter_info
        }
        g = ca.densify(ca.vertcat(module.crosswind(v_w, module.Parameters(**values))))
        amps = np.array(ca.Function("g", [vs], [g]).map(v.size)(v[None, :]), dtype=np.float64).T
    except Exception:  # a model function written for numbers only: the per-speed parse
        return None
    if amps.shape != (v.size, model.nw) or not np.all(np.isfinite(amps)):
        return None
    amps.setflags(write=False)
    return amps


def _profile_key(dist: AnyDisturbance) -> Any:
    """Disturbances with equal keys differ at most in amplitude (and label)."""
    if isinstance(dist, Disturbance):
        fields = tuple(
            (name, getattr(dist, name))
            for name in dist.__dataclass_fields__
            if name not in ("amplitude", "label")
        )
        return (type(dist), fields)
    return id(dist)


def _samples(dists: list[AnyDisturbance], t: Array) -> tuple[Array, Array]:
    """w and dw/dt at the output times for each speed: (N, T, nw) each.

    Library disturbances that differ only in amplitude share one time profile, evaluated once
    (through CasADi, which also gives dw/dt) and scaled by each amplitude.
    """
    tsym = ca.SX.sym("t")
    if isinstance(dists, _Scaled):
        base = dists.profile
        expr = ca.vertcat(type(base)(np.ones(1), **dict(_profile_key(base)[1]))(tsym))
        out = ca.Function("w", [tsym], [expr, ca.jacobian(expr, tsym)]).map(t.size)(t[None, :])
        amps = dists.amps[:, None, :]
        return np.array(out[0]).T[None] * amps, np.array(out[1]).T[None] * amps
    W = np.empty((len(dists), t.size, dists[0].nw))
    D = np.empty_like(W)
    groups: dict[Any, list[int]] = {}
    for k, dist in enumerate(dists):
        if isinstance(dist, RateSamples):  # exact in closed form, no CasADi graph per speed
            W[k], D[k] = dist(t), dist.rate_at(t)
            continue
        groups.setdefault(_profile_key(dist), []).append(k)
    for key, idx in groups.items():
        one = dists[idx[0]]
        unit = type(one)(np.ones(1), **dict(key[1])) if isinstance(one, Disturbance) else one
        expr = ca.vertcat(unit(tsym))
        out = ca.Function("w", [tsym], [expr, ca.jacobian(expr, tsym)]).map(t.size)(t[None, :])
        val, der = np.array(out[0]).T, np.array(out[1]).T  # (T, nw or 1)
        if isinstance(one, Disturbance):
            amps = np.array([cast(Disturbance, dists[k]).amplitude for k in idx])[:, None, :]
            W[idx], D[idx] = val[None] * amps, der[None] * amps
        else:
            W[idx], D[idx] = val[None], der[None]
    return W, D


def expm_many(A: Array, order: int = 16) -> Array:
    """exp(A_k) for a stack of small matrices: scaling and squaring with a Taylor polynomial.

    Each A_k is scaled by 2^-s_k so that ||A_k 2^-s_k||_1 <= 1/2, where the Taylor remainder of
    degree ``order`` is below 1e-20 relative; then squared s_k times. Plain numpy matmul on the
    whole stack (scipy's expm calls LAPACK per matrix, which is slow for many tiny matrices and
    erratic when BLAS threads compete for the cores).
    """
    norm = np.abs(A).sum(axis=-2).max(axis=-1)
    with np.errstate(divide="ignore"):
        s = np.maximum(0, np.ceil(np.log2(np.maximum(norm, 1e-300) / 0.5))).astype(int)
    X = A / (2.0**s)[:, None, None]
    eye = np.broadcast_to(np.eye(A.shape[-1]), A.shape)
    E, term = eye.copy(), eye.copy()
    for j in range(1, order + 1):
        term = term @ X / j
        E = E + term
    for j in range(int(s.max(initial=0))):
        more = s > j
        E[more] = E[more] @ E[more]
    return E


def _discretise(
    schedule: Schedule, v: Array, h: float, compensate: bool, gains: tuple[Array, Array, Array]
) -> tuple[Array, Array]:
    """Phi (N, nz, nz) and Gam (N, nz, 4 nw) of the exact discretisation over one step h of
    z' = Acl z + Bw w, z = [x; p] (plant (1), observer (2), law (3)), w cubic on the step."""
    N = v.size
    n, nw = schedule.model.n, schedule.model.nw
    A, B, Bw = schedule.model.linearize_many(**{schedule.parameter: v})
    K, Kw, L = gains
    c = 1.0 if compensate else 0.0
    Ku = K + c * Kw @ L  # u = Ku x + c Kw p
    Acl = np.zeros((N, n + nw, n + nw))
    Acl[:, :n, :n] = A + B @ Ku
    Acl[:, :n, n:] = c * B @ Kw
    Acl[:, n:, :n] = -L @ Bw @ L - L @ A - L @ B @ Ku
    Acl[:, n:, n:] = -L @ Bw - c * L @ B @ Kw
    nz, k = n + nw, 4
    # augmented generator: z' = Acl z + Bw d0, d0' = d1, d1' = d2, d2' = d3 (Taylor coefficients)
    Mg = np.zeros((N, nz + k * nw, nz + k * nw))
    Mg[:, :nz, :nz] = Acl
    Mg[:, :n, nz : nz + nw] = Bw
    for j in range(k - 1):
        Mg[:, nz + j * nw : nz + (j + 1) * nw, nz + (j + 1) * nw : nz + (j + 2) * nw] = np.eye(nw)
    E = expm_many(Mg * h)
    return E[:, :nz, :nz], E[:, :nz, nz:]  # Gam maps (d0, d1, d2, d3) to z(h)


def _exact(
    schedule: Schedule,
    v: Array,
    x0: Array,
    wh0: Array,
    W: Array,
    D: Array,
    t: Array,
    compensate: bool,
    gains: tuple[Array, Array, Array],
    *,
    signals: bool = True,
    norms: bool = False,
) -> ScanOutputs:
    """Exact discretisation of z' = Acl z + Bcl w with w cubic between samples, then the time
    loop (:func:`qfi_opt.scan.scan`: compiled when a C compiler is there)."""
    h = float(t[1] - t[0])
    Phi, Gam = _discretise(schedule, v, h, compensate, gains)
    K, Kw, L = gains
    n = schedule.model.n
    z0 = np.empty((v.size, n + schedule.model.nw))
    z0[:, :n] = x0
    z0[:, n:] = wh0 - (L @ x0[:, :, None])[:, :, 0]  # p(0) = w_hat(0) - L x(0)
    return scan(Phi, Gam, L, K, Kw, W, D, z0, h, compensate, signals=signals, norms=norms)


def _checked_inputs(
    schedule: Schedule,
    v: ArrayLike,
    x0: ArrayLike,
    w_hat0: ArrayLike | None,
    method: str,
    keep: str,
) -> tuple[Array, Array, Array, str]:
    """v, x0 (N, n), w_hat0 (N, nw) and the method, checked before any work (InputError)."""
    if not isinstance(schedule, Schedule):
        raise InputError(f"simulate_batch needs a Schedule; got {type(schedule).__name__}")
    if keep not in ("all", "peaks"):
        raise InputError(f"keep must be 'all' or 'peaks'; got {keep!r}")
    if method not in ("auto", "exact", "integrator"):
        raise InputError(f"method must be 'auto', 'exact' or 'integrator'; got {method!r}")
    vv = np.atleast_1d(np.asarray(v, dtype=np.float64))
    if vv.ndim != 1 or vv.size == 0:
        raise InputError(f"v must be a 1-D array of speeds; got shape {vv.shape}")
    n, nw = schedule.model.n, schedule.model.nw
    X0 = np.asarray(x0, dtype=np.float64)
    X0 = np.broadcast_to(as_matrix(X0, "x0", (n, 1))[:, 0], (vv.size, n)) if X0.ndim <= 1 else X0
    if X0.shape != (vv.size, n) or not np.all(np.isfinite(X0)):
        raise InputError(f"x0 must be finite of shape ({n},) or ({vv.size}, {n}); got {X0.shape}")
    WH0 = (
        np.zeros((vv.size, nw))
        if w_hat0 is None
        else np.broadcast_to(np.asarray(w_hat0, dtype=np.float64), (vv.size, nw))
    )
    linear = schedule.model.is_linear if method != "integrator" else False
    if method == "auto":
        method = "exact" if linear else "integrator"
    if method == "exact" and not linear:
        raise InputError(
            "method='exact' needs a model whose f is linear in x, u, w; use method='integrator'"
        )
    return vv, X0, WH0, method


def _integrated(
    schedule: Schedule, v: Array, X0: Array, WH0: Array, dists: list[AnyDisturbance], t: Array,
    compensate: bool,
) -> BatchTrajectory:  # fmt: skip
    """The CasADi integrator of :func:`qfi_opt.simulate` at every speed, stacked."""
    runs = [
        simulate(
            schedule.design_at(float(vk)),
            x0=X0[k],
            w=dists[k],
            t_final=float(t[-1]),
            dt=float(t[1] - t[0]),
            w_hat0=WH0[k],
            compensate=compensate,
        )
        for k, vk in enumerate(v)
    ]
    stack = {
        name: np.stack([getattr(r, name) for r in runs]) for name in ("x", "w", "w_hat", "e", "u")
    }
    return BatchTrajectory(
        t, v, compensate=compensate, method="integrator", disturbances=tuple(dists), **stack
    )


def _check_fits(schedule: Schedule, N: int, T: int, method: str) -> None:
    """keep="all": refuse (InputError with the memory needed) what does not fit."""
    model = schedule.model
    c_loop = backend(model.n, model.nw, model.m) == "c"
    key = "exact-c" if method == "exact" and c_loop else method
    check_fits(N, T, model.n, model.nw, model.m, key)


def _grid_index(schedule: Schedule, v: Array) -> NDArray[np.int64]:
    """For each speed the index of the grid point it is on (-1 when between grid points)."""
    grid = schedule.grid
    i = np.clip(np.searchsorted(grid, v), 0, grid.size - 1)
    j = np.clip(i - 1, 0, grid.size - 1)
    tol = 1e-12 * np.maximum(np.abs(grid[i]), 1.0)
    k = np.where(np.abs(grid[i] - v) <= tol, i, np.where(np.abs(grid[j] - v) <= tol, j, -1))
    return k.astype(np.int64)


def _is_list(w: Any) -> bool:
    library = Disturbance | Samples | RateSamples | Function_
    return isinstance(w, list | tuple) and bool(w) and all(isinstance(d, library) for d in w)


class _Checker:
    """The envelope check of one run against its grid point's certificate (cached per point)."""

    def __init__(self, schedule: Schedule, alpha: float | None):
        self.schedule, self.alpha = schedule, alpha
        self.certs: dict[tuple[int, float], Any] = {}

    def ratios(self, tr: BatchTrajectory, j: int, k: int) -> tuple[float, float, float]:
        a = self.alpha
        if a is None:
            a = getattr(tr.disturbances[j], "alpha", None)
        if a is None or k < 0:
            return math.nan, math.nan, math.nan
        key = (k, float(a))
        if key not in self.certs:
            self.certs[key] = self.schedule.certificate_at(k, float(a))
        chk = tr.at(j, self.schedule).check(self.certs[key])
        return chk.error_ratio, chk.state_envelope_ratio, chk.state_ratio


def _chunks(
    schedule: Schedule,
    v: Array,
    X0: Array,
    WH0: Array,
    w: Any,
    t: Array,
    compensate: bool,
    method: str,
    gains: tuple[Array, Array, Array],
) -> Iterator[tuple[slice, BatchTrajectory, Array, Array]]:
    """The runs chunk by chunk of speeds (work arrays of about peaks.CHUNK_BYTES each): the
    speeds' slice, their BatchTrajectory, ||x(t)|| and ||e(t)|| ((chunk, T) each)."""
    model = schedule.model
    N = v.size
    if _is_list(w) and len(w) != N:
        raise InputError(f"{len(w)} disturbances given for {N} speeds; give one per speed")
    size = chunk_speeds(t.size, model.n, model.nw, model.m)
    for a in range(0, N, size):
        sl = slice(a, min(N, a + size))
        dists = _per_speed(w[sl] if _is_list(w) else w, schedule, v[sl])
        g = (gains[0][sl], gains[1][sl], gains[2][sl])
        if method != "exact":
            tr = _integrated(schedule, v[sl], X0[sl], WH0[sl], dists, t, compensate)
            yield sl, tr, np.linalg.norm(tr.x, axis=2), np.linalg.norm(tr.e, axis=2)
            continue
        W, D = _samples(dists, t)
        out = _exact(schedule, v[sl], X0[sl], WH0[sl], W, D, t, compensate, g, norms=True)
        assert out.x is not None and out.w_hat is not None and out.e is not None
        assert out.u is not None and out.x_norm is not None and out.e_norm is not None
        tr = BatchTrajectory(
            t, v[sl], out.x, W, out.w_hat, out.e, out.u, compensate, method, tuple(dists)
        )
        yield sl, tr, out.x_norm, out.e_norm


#: the boundary checks shared by simulate_chunks and simulate_batch (the same arguments)
_batch_checks = checked(
    v=matrix,
    x0=matrix,
    w_hat0=optional(matrix),
    t_final=real,
    dt=real,
    method=one_of("auto", "exact", "integrator"),
)


@_batch_checks
def simulate_chunks(
    schedule: Schedule,
    *,
    v: ArrayLike,
    x0: ArrayLike,
    w: Any,
    t_final: float,
    dt: float,
    w_hat0: ArrayLike | None = None,
    compensate: bool = True,
    method: Literal["auto", "exact", "integrator"] = "auto",
) -> Iterator[tuple[int, BatchTrajectory]]:
    """:func:`simulate_batch` chunk by chunk of speeds: (index of the chunk's first speed, its
    BatchTrajectory), each chunk's arrays about ``qfi_opt.peaks.CHUNK_BYTES``. Inputs are
    checked (InputError) before the first chunk is simulated."""
    vv, X0, WH0, how = _checked_inputs(schedule, v, x0, w_hat0, method, "all")
    t = output_grid(t_final, dt, whole_steps=True)
    gains = schedule.gains_at(vv)
    if _is_list(w) and len(w) != vv.size:
        raise InputError(f"{len(w)} disturbances given for {vv.size} speeds; give one per speed")
    if not _is_list(w):
        _per_speed(w, schedule, vv[:1])  # a bad disturbance fails here, not at the first chunk
    chunks = _chunks(schedule, vv, X0, WH0, w, t, compensate, how, gains)
    return ((sl.start, tr) for sl, tr, _, _ in chunks)


def _peaks(
    schedule: Schedule,
    v: Array,
    X0: Array,
    WH0: Array,
    w: Any,
    t: Array,
    compensate: bool,
    method: str,
    gains: tuple[Array, Array, Array],
    alpha: float | None,
) -> BatchPeaks:
    """keep="peaks": chunk by chunk of speeds, max_t ||x||, max_t ||e|| and envelope ratios."""
    model = schedule.model
    N = v.size
    grid_k = _grid_index(schedule, v)
    check = _Checker(schedule, alpha if alpha is not None else schedule.alpha)
    cols = np.full((6, N), math.nan)  # peak_x, peak_e, three ratios, alpha of w
    size = chunk_speeds(t.size, model.n, model.nw, model.m)
    for sl, tr, xn, en in _chunks(schedule, v, X0, WH0, w, t, compensate, method, gains):
        cols[0, sl], cols[1, sl] = xn.max(axis=1), en.max(axis=1)
        alphas = (getattr(d, "alpha", None) for d in tr.disturbances)
        cols[5, sl] = [math.nan if a_w is None else float(a_w) for a_w in alphas]
        for j in np.flatnonzero(grid_k[sl] >= 0):
            cols[2:5, sl.start + j] = check.ratios(tr, int(j), int(grid_k[sl.start + j]))
    return BatchPeaks(
        float(t[-1]), float(t[1] - t[0]), t.size, v, cols[0], cols[1], cols[2], cols[3], cols[4],
        cols[5], check.alpha, compensate, method, size,
        backend(model.n, model.nw, model.m) if method == "exact" else "integrator",
    )  # fmt: skip


def _distributed(
    schedule: Schedule, v: Array, X0: Array, WH0: Array, method: str, *, client: Any,
    chunk: int | None, w: Any, t_final: float, dt: float, compensate: bool, keep: str,
    alpha: float | None,
) -> BatchTrajectory | BatchPeaks:  # fmt: skip
    """simulate_batch in chunks of speeds, on a cluster when ``client`` is given
    (:mod:`qfi_opt.distributed`); the inputs (checked by :func:`_checked_inputs`) and the
    disturbance checked here, on the client, before any chunk is sent."""
    from . import distributed

    t = output_grid(t_final, dt, whole_steps=True)
    if keep == "all":  # the whole result is gathered here
        _check_fits(schedule, v.size, t.size, method)
    schedule.gains_at(v)  # range check before any work
    if _is_list(w) and len(w) != v.size:
        raise InputError(f"{len(w)} disturbances given for {v.size} speeds; give one per speed")
    if not _is_list(w):
        _per_speed(w, schedule, v[:1])  # a bad disturbance fails here, not on a worker
    return distributed.simulate_batch(
        schedule, client=client, chunk=chunk, keep=keep, v=v, x0=X0, w=w, t_final=t_final,
        dt=dt, w_hat0=WH0, compensate=compensate, method=method, alpha=alpha,
    )  # fmt: skip


@overload
def simulate_batch(
    schedule: Schedule,
    *,
    v: ArrayLike,
    x0: ArrayLike,
    w: Any,
    t_final: float,
    dt: float,
    w_hat0: ArrayLike | None = ...,
    compensate: bool = ...,
    method: Literal["auto", "exact", "integrator"] = ...,
    keep: Literal["all"] = ...,
    alpha: float | None = ...,
    client: Any = ...,
    chunk: int | None = ...,
) -> BatchTrajectory: ...


@overload
def simulate_batch(
    schedule: Schedule,
    *,
    v: ArrayLike,
    x0: ArrayLike,
    w: Any,
    t_final: float,
    dt: float,
    w_hat0: ArrayLike | None = ...,
    compensate: bool = ...,
    method: Literal["auto", "exact", "integrator"] = ...,
    keep: Literal["peaks"],
    alpha: float | None = ...,
    client: Any = ...,
    chunk: int | None = ...,
) -> BatchPeaks: ...


@_batch_checks
def simulate_batch(
    schedule: Schedule,
    *,
    v: ArrayLike,
    x0: ArrayLike,
    w: Any,
    t_final: float,
    dt: float,
    w_hat0: ArrayLike | None = None,
    compensate: bool = True,
    method: Literal["auto", "exact", "integrator"] = "auto",
    keep: Literal["all", "peaks"] = "all",
    alpha: float | None = None,
    client: Any = None,
    chunk: int | None = None,
) -> BatchTrajectory | BatchPeaks:
    """Simulate the scheduled law at N constant speeds at once.

    Parameters
    ----------
    schedule : Schedule
    v : (N,) array
        Speeds (each inside the scheduled range); gains from ``schedule.gains_at``.
    x0 : (n,) or (N, n) array
    w : disturbance
        Shared by all speeds (a number, vector, callable of t, samples or library object), a
        spec string (e.g. "crosswind:vw=10") built at each speed, or a list of N, one a speed.
    t_final, dt : float
        Output grid 0, dt, ..., t_final (t_final a whole number of steps).
    method : {"auto", "exact", "integrator"}
        "exact": exact discretisation (linear models only), w cubic between samples, the time
        loop compiled (:mod:`qfi_opt.scan`; numpy without a C compiler);
        "integrator": the CasADi integrator of :func:`qfi_opt.simulate` at every speed;
        "auto": "exact" when the model's f is linear in x, u, w, else "integrator".
    keep : {"all", "peaks"}
        "all": every trajectory (a :class:`BatchTrajectory`; refused with an InputError stating
        the memory it needs when that exceeds half the available memory); "peaks": per speed
        max_t ||x(t)||, max_t ||e(t)|| and the envelope ratios of eq. (8) (a :class:`BatchPeaks`),
        computed chunk by chunk of speeds so that memory stays bounded whatever N.
    alpha : float, optional
        keep="peaks": the alpha of the certificates the envelope ratios are taken against
        (default: the schedule's alpha); speeds on the schedule's grid only.
    client : dask.distributed.Client, optional
        Simulate chunks of ``chunk`` speeds on the cluster's workers
        (:mod:`qfi_opt.distributed`), with keep="all" or keep="peaks" (each worker returns its
        chunk's peaks); every speed is simulated on its own, so the result is the same to the
        last bit.
    chunk : int, optional
        Speeds per chunk (with or without a client).
    """
    vv, X0, WH0, how = _checked_inputs(schedule, v, x0, w_hat0, method, keep)
    if client is not None or chunk is not None:
        return _distributed(
            schedule, vv, X0, WH0, how, client=client, chunk=chunk, w=w, t_final=t_final, dt=dt,
            compensate=compensate, keep=keep, alpha=alpha,
        )  # fmt: skip
    t = output_grid(t_final, dt, whole_steps=True)
    if keep == "all":
        _check_fits(schedule, vv.size, t.size, how)
    gains = schedule.gains_at(vv)  # range check before any work
    if keep == "peaks":
        return _peaks(schedule, vv, X0, WH0, w, t, compensate, how, gains, alpha)
    dists = _per_speed(w, schedule, vv)
    if how == "integrator":
        return _integrated(schedule, vv, X0, WH0, dists, t, compensate)
    W, D = _samples(dists, t)
    out = _exact(schedule, vv, X0, WH0, W, D, t, compensate, gains)
    assert out.x is not None and out.w_hat is not None and out.e is not None
    assert out.u is not None
    return BatchTrajectory(
        t, vv, out.x, W, out.w_hat, out.e, out.u, compensate, "exact", tuple(dists)
    )


# --- a time-varying speed -----------------------------------------------------------------------
@dataclass(frozen=True)
class SpeedProfile:
    """v(t) = v0 + (v1 - v0) s((t - t0) / duration), s the C^1 smooth step 3 tau^2 - 2 tau^3.

    E.g. braking from 40 to 10 m/s in 4 s: ``SpeedProfile(40, 10, t0=1, duration=4)``; its
    largest |dv/dt| is 1.5 |v1 - v0| / duration.
    """

    v0: float
    v1: float
    t0: float = 0.0
    duration: float = 1.0

    def __post_init__(self) -> None:
        for name in ("v0", "v1", "t0", "duration"):
            val = float(getattr(self, name))
            if not math.isfinite(val):
                raise InputError(f"speed profile {name} must be finite; got {val}")
        if not self.duration > 0:
            raise InputError(f"speed profile duration must be positive; got {self.duration}")

    def __call__(self, t: Any) -> Any:
        step = SmoothStep(np.array([self.v1 - self.v0]), t0=self.t0, rise=self.duration)
        if isinstance(t, ca.SX | ca.MX):
            return self.v0 + step(t)[0]
        return self.v0 + np.asarray(step(t))[..., 0]

    @property
    def max_rate(self) -> float:
        return 1.5 * abs(self.v1 - self.v0) / self.duration

    @property
    def bounds(self) -> tuple[float, float]:
        return min(self.v0, self.v1), max(self.v0, self.v1)


@dataclass(frozen=True, eq=False)
class ScheduledTrajectory:
    """A simulation along v(t): ``t`` (T,), ``v`` (T,), ``x`` (T, n), ``w``, ``w_hat``, ``e``, ``u``.

    ``alpha`` is a proven bound on ||dw/dt|| along the trajectory (None when unknown);
    ``speed_rate`` a bound on |dv/dt| (None when unknown).
    """

    t: Array
    v: Array
    x: Array
    w: Array
    w_hat: Array
    e: Array
    u: Array
    compensate: bool
    rate_correction: bool
    alpha: float | None
    speed_rate: float | None = None

    def check(self, schedule: Schedule) -> dict[str, Any]:
        """||[x; e](t)|| against the time-varying certificate's envelope
        M e^{beta t} ||z(0)|| + alpha M / |beta| (1 - e^{beta t})."""
        tv = schedule.time_varying
        if tv is None or not tv.verified or self.alpha is None:
            return {
                "ok": False,
                "ratio": math.nan,
                "reason": "no verified time-varying certificate or unknown alpha",
            }
        z = np.hstack([self.x, self.e])
        zn = np.linalg.norm(z, axis=1)
        decay = np.exp(tv.beta * self.t)
        env = tv.M * decay * zn[0] + self.alpha * tv.bound_gain * (1.0 - decay)
        slack = 1e-6 * float(zn.max()) + 1e-15
        ratio = float(np.max(zn / (env + slack)))
        within_rate = (
            tv.rate_bound is not None
            and self.speed_rate is not None
            and self.speed_rate <= tv.rate_bound
        )
        applies = self.rate_correction or schedule.observer == "constant" or within_rate
        ok = ratio <= 1.0 and self.compensate and applies
        reason = (
            "inside the time-varying envelope"
            if ok
            else (
                f"ratio {ratio:.4g}"
                + (
                    ""
                    if applies
                    else "; the certificate needs the rate-corrected observer (or a rate bound covering this speed profile)"
                )
            )
        )
        return {"ok": ok, "ratio": ratio, "reason": reason}


def _wind_rate_bound(
    schedule: Schedule, v_w: float, profile: Disturbance, v_rate: float | None
) -> float | None:
    """A proven bound on sup ||dw/dt|| for w = g(v(t)) * a s(t), g(v) = crosswind(v_w; v) and
    the profile a s(t) (amplitude a, channel by channel): with ||g * a|| <= ||g|| max|a_i|,
    ||dw/dt|| <= max|a_i| (sup||g'|| sup|dv/dt| sup|s| + sup||g|| sup|s'|), sup||g||, sup||g'||
    over the scheduled range by interval evaluation of the model's CasADi expressions (None if
    not available)."""
    from .errors import ModelError
    from .interval import IntervalFunction

    model = schedule.model
    if v_rate is None or model.module is None:
        return None
    vs = ca.SX.sym("v")
    params = model.module.Parameters(
        **{
            q.name: (vs if q.name == schedule.parameter else model.values[q.name])
            for q in model.parameter_info
        }
    )
    g = ca.densify(ca.vertcat(model.module.crosswind(v_w, params)))
    edges = np.linspace(float(schedule.grid[0]), float(schedule.grid[-1]), 257)
    fun = IntervalFunction(ca.Function("g", [vs], [g, ca.densify(ca.jacobian(g, vs))]))
    try:
        (g_lo, g_hi), (d_lo, d_hi) = fun.natural(edges[:-1], edges[1:])
        if fun.may_jump(edges[:-1], edges[1:]).any():
            return None  # CasADi's derivative is 0 across a jump: sup|g'| would be wrong
    except ModelError:
        return None
    G0 = float(np.sqrt(np.square(np.maximum(np.abs(g_lo), np.abs(g_hi)).max(axis=0)).sum()))
    G1 = float(np.sqrt(np.square(np.maximum(np.abs(d_lo), np.abs(d_hi)).max(axis=0)).sum()))
    amp = float(np.max(np.abs(profile.amplitude)))
    bound = amp * (G1 * v_rate * profile.max_shape() + G0 * profile.max_rate()) * (1 + 1e-9)
    return bound if math.isfinite(bound) else None


def _check_wind_profile(profile: Any, nw: int) -> None:
    """A wind profile is a library Disturbance (amplitude and proven rates) of 1 or nw channels."""
    if profile is None:
        return
    if not isinstance(profile, Disturbance):
        raise InputError(
            "wind_profile must be a qfi_opt.disturbances profile (Constant, SmoothStep, Ramp, "
            f"Sinusoid, Gust); got {type(profile).__name__}"
        )
    if profile.nw not in (1, nw):
        raise InputError(
            f"wind_profile has {profile.nw} channels; the plant has nw = {nw} (give 1 or {nw})"
        )


def _interp(G: Array, vt: ca.SX, grid: ca.DM, lo: float, hi: float) -> ca.SX:
    """G(v) piecewise linear in v over the grid, v clamped to [lo, hi]."""
    out = ca.SX.zeros(G.shape[1], G.shape[2])
    for i in range(G.shape[1]):
        for j in range(G.shape[2]):
            out[i, j] = ca.pw_lin(ca.fmin(ca.fmax(vt, lo), hi), grid, ca.DM(G[:, i, j]))
    return out


def _disturbance_expr(
    schedule: Schedule,
    t: ca.SX,
    vt: ca.SX,
    w: Any,
    wind_speed: float | None,
    wind_profile: Disturbance | None,
) -> ca.SX:
    """w(t) of :func:`simulate_scheduled`: the crosswind at v(t) times its profile, or ``w``."""
    model = schedule.model
    nw = model.nw
    values = model.values
    if wind_speed is not None:
        fun = getattr(model.module, "crosswind", None)
        if fun is None or model.module is None:
            raise InputError("wind_speed needs a model with a crosswind(v_w, p) function")
        params = model.module.Parameters(
            **{
                q.name: (vt if q.name == schedule.parameter else values[q.name])
                for q in model.parameter_info
            }
        )
        shape = wind_profile(t) if wind_profile is not None else ca.DM.ones(nw)
        w_expr = ca.vertcat(fun(float(wind_speed), params)) * shape
    elif w is not None:
        w_expr = ca.vertcat(as_disturbance(w, nw)(t))
    else:
        raise InputError("give a disturbance w or a wind_speed")
    return w_expr


def _integrate(
    zsym: ca.SX, t: ca.SX, ode: ca.SX, w_expr: ca.SX, L: ca.SX, t_grid: Array, x0v: Array
) -> tuple[Array, Array]:
    """z(0) = (x0, -L(0) x0) and z at t_grid[1:] of z' = ode (CVODES, tolerances scaled)."""
    w_fun = ca.Function("w_of_t", [t], [w_expr, ca.jacobian(w_expr, t)])
    w_grid = np.array(w_fun.map(t_grid.size)(t_grid[None, :])[0], dtype=np.float64)
    scale = max(float(np.abs(x0v).max(initial=0.0)), float(np.abs(w_grid).max(initial=0.0)))
    opts = {
        "abstol": ATOL * (scale if scale > 0 else 1.0),
        "reltol": RTOL,
        "max_num_steps": 100000,
        "max_step_size": float(t_grid[1] - t_grid[0]),
    }
    integ = ca.integrator(
        "scheduled",
        "cvodes",
        {"x": zsym, "t": t, "ode": ode},
        0.0,
        t_grid[1:],
        opts,
    )
    z0 = np.concatenate([x0v, -np.array(ca.Function("L0", [t], [L])(0.0)) @ x0v])
    try:
        zf = np.array(integ(x0=z0)["xf"], dtype=np.float64)
    except RuntimeError as exc:
        raise SolverError(f"the integrator failed: {str(exc).splitlines()[-1]}") from None
    return z0, zf


def _proven_alpha(
    schedule: Schedule,
    speed: SpeedProfile | Callable[[Any], Any],
    w: Any,
    wind_speed: float | None,
    wind_profile: Disturbance | None,
) -> float | None:
    """The bound on ||dw/dt|| proven for the simulated disturbance (None when unknown)."""
    nw = schedule.model.nw
    alpha: float | None = None
    if wind_speed is not None:
        profile = wind_profile if wind_profile is not None else Constant(np.ones(nw))
        rate = speed.max_rate if isinstance(speed, SpeedProfile) else None
        alpha = _wind_rate_bound(schedule, float(wind_speed), profile, rate)
    elif w is not None:
        alpha = getattr(as_disturbance(w, nw), "alpha", None)
    return alpha


@checked(
    speed=function,
    x0=matrix,
    t_final=real,
    dt=real,
    wind_speed=optional(real),
)
def simulate_scheduled(
    schedule: Schedule,
    *,
    speed: SpeedProfile | Callable[[Any], Any],
    x0: ArrayLike,
    t_final: float,
    dt: float,
    w: Any = None,
    wind_speed: float | None = None,
    wind_profile: Disturbance | None = None,
    compensate: bool = True,
    rate_correction: bool = True,
) -> ScheduledTrajectory:
    """Simulate the scheduled law while the parameter follows ``speed`` (a function of t).

    The plant is the model's own f(x, u, w; p) with the parameter set to v(t); K(v), L(v) are
    the schedule's interpolations (CasADi piecewise-linear functions of v), Kw(v) = -B(v)^+ Bw(v)
    exactly, and the observer is eq. (2) with A(v), B(v), Bw(v), plus -dL/dt x when
    ``rate_correction`` (so that e' = -L Bw e - dw/dt still holds).

    The disturbance is ``w`` (a function of t) or, for a model with a ``crosswind`` function,
    the crosswind of speed ``wind_speed`` whose force follows ``wind_profile`` (a library
    disturbance, e.g. ``Gust(np.ones(1), duration=2)``, that scales the force channel by channel;
    default: constant 1): w = F_w(t) / (m v(t)) times the profile. ``alpha`` of the result is
    proven for the profile as given, its amplitude included.
    """
    if not isinstance(schedule, Schedule):
        raise InputError(f"simulate_scheduled needs a Schedule; got {type(schedule).__name__}")
    model = schedule.model
    n, m, nw = model.n, model.m, model.nw
    _check_wind_profile(wind_profile, nw)
    t_grid = output_grid(t_final, dt, whole_steps=True)
    vfun = speed
    v_samples = np.asarray([float(vfun(tk)) for tk in t_grid])
    lo, hi = float(schedule.grid[0]), float(schedule.grid[-1])
    if np.any(v_samples < lo) or np.any(v_samples > hi) or not np.all(np.isfinite(v_samples)):
        raise InputError(f"the speed profile leaves the scheduled range [{lo:g}, {hi:g}]")
    x0v = as_matrix(x0, "x0", (n, 1))[:, 0]
    t = ca.SX.sym("t")
    vt = vfun(t)
    values = model.values
    pv = ca.vertcat(
        *[
            vt if p.name == schedule.parameter else ca.SX(values[p.name])
            for p in model.parameter_info
        ]
    )
    _, A, B, Bw = model.jacobians(pv)
    grid = ca.DM(schedule.grid)
    K, L = _interp(schedule.K, vt, grid, lo, hi), _interp(schedule.L, vt, grid, lo, hi)
    Kw = -ca.solve(ca.mtimes(B.T, B), ca.mtimes(B.T, Bw))
    w_expr = _disturbance_expr(schedule, t, vt, w, wind_speed, wind_profile)
    zsym = ca.SX.sym("z", n + nw)
    x, p = zsym[:n], zsym[n:]
    w_hat = p + ca.mtimes(L, x)
    u = ca.mtimes(K, x) + (ca.mtimes(Kw, w_hat) if compensate else 0)
    xdot = model.f(x, u, w_expr, pv)
    pdot = -ca.mtimes(ca.mtimes(L, Bw), w_hat) - ca.mtimes(L, ca.mtimes(A, x) + ca.mtimes(B, u))
    if rate_correction:
        Ldot = ca.reshape(ca.jacobian(ca.vec(L), t), L.shape[0], L.shape[1])
        pdot = pdot - ca.mtimes(Ldot, x)
    z0, zf = _integrate(zsym, t, ca.vertcat(xdot, pdot), w_expr, L, t_grid, x0v)
    Z = np.hstack([z0[:, None], zf]).T
    outs = ca.Function("outs", [zsym, t], [ca.vertcat(u, w_hat, w_expr)]).map(t_grid.size)
    sig = np.array(outs(Z.T, t_grid[None, :]), dtype=np.float64).T
    uu, wh, ww = sig[:, :m], sig[:, m : m + nw], sig[:, m + nw :]
    alpha = _proven_alpha(schedule, speed, w, wind_speed, wind_profile)
    speed_rate = speed.max_rate if isinstance(speed, SpeedProfile) else None
    return ScheduledTrajectory(
        t_grid,
        v_samples,
        Z[:, :n],
        ww,
        wh,
        wh - ww,
        uu,
        compensate,
        rate_correction,
        alpha,
        speed_rate,
    )
