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
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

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
from .plant import as_matrix
from .schedule import Schedule
from .simulate import ATOL, RTOL, Trajectory, output_grid, simulate

__all__ = [
    "BatchTrajectory",
    "ScheduledTrajectory",
    "SpeedProfile",
    "simulate_batch",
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
    library = Disturbance | Samples | RateSamples | Function_
    if isinstance(w, list | tuple) and w and all(isinstance(d, library) for d in w):
        if len(w) != v.size:
            raise InputError(f"{len(w)} disturbances given for {v.size} speeds; give one per speed")
        return [as_disturbance(d, nw) for d in w]
    if isinstance(w, str):
        base = schedule.model.values
        return [
            parse_disturbance(
                w, _AtSpeed(schedule.model, {**base, schedule.parameter: float(vk)}, nw)
            )
            for vk in v
        ]
    d = as_disturbance(w, nw)
    return [d] * v.size


def _samples(dists: list[AnyDisturbance], t: Array) -> tuple[Array, Array]:
    """w and dw/dt at the output times for each speed: (N, T, nw) each.

    Library disturbances that differ only in amplitude share one time profile, evaluated once
    (through CasADi, which also gives dw/dt) and scaled by each amplitude.
    """
    tsym = ca.SX.sym("t")
    cache: dict[Any, tuple[Array, Array]] = {}
    W = np.empty((len(dists), t.size, dists[0].nw))
    D = np.empty_like(W)
    for k, dist in enumerate(dists):
        if isinstance(dist, RateSamples):  # exact in closed form, no CasADi graph per speed
            W[k], D[k] = dist(t), dist.rate_at(t)
            continue
        if isinstance(dist, Disturbance):
            fields = tuple(
                (name, getattr(dist, name))
                for name in dist.__dataclass_fields__
                if name not in ("amplitude", "label")
            )
            key: Any = (type(dist), fields)
        else:
            key = id(dist)
        if key not in cache:
            base = type(dist)(np.ones(1), **dict(fields)) if isinstance(dist, Disturbance) else dist
            expr = ca.vertcat(base(tsym))
            fun = ca.Function("w", [tsym], [expr, ca.jacobian(expr, tsym)]).map(t.size)
            out = fun(t[None, :])
            cache[key] = (np.array(out[0]).T, np.array(out[1]).T)
        val, der = cache[key]
        amp = dist.amplitude if isinstance(dist, Disturbance) else 1.0
        W[k], D[k] = val * amp, der * amp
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


def _exact(
    schedule: Schedule,
    v: Array,
    x0: Array,
    wh0: Array,
    W: Array,
    D: Array,
    t: Array,
    compensate: bool,
) -> Array:
    """Exact discretisation of z' = Acl z + Bcl w with w cubic between samples: z (N, T, n+nw)."""
    N = v.size
    n, nw = schedule.model.n, schedule.model.nw
    A, B, Bw = schedule.model.linearize_many(**{schedule.parameter: v})
    K, Kw, L = schedule.gains_at(v)
    c = 1.0 if compensate else 0.0
    Ku = K + c * Kw @ L  # u = Ku x + c Kw p
    Acl = np.zeros((N, n + nw, n + nw))
    Acl[:, :n, :n] = A + B @ Ku
    Acl[:, :n, n:] = c * B @ Kw
    Acl[:, n:, :n] = -L @ Bw @ L - L @ A - L @ B @ Ku
    Acl[:, n:, n:] = -L @ Bw - c * L @ B @ Kw
    h = float(t[1] - t[0])
    nz, k = n + nw, 4
    # augmented generator: z' = Acl z + Bw d0, d0' = d1, d1' = d2, d2' = d3 (Taylor coefficients)
    Mg = np.zeros((N, nz + k * nw, nz + k * nw))
    Mg[:, :nz, :nz] = Acl
    Mg[:, :n, nz : nz + nw] = Bw
    for j in range(k - 1):
        Mg[:, nz + j * nw : nz + (j + 1) * nw, nz + (j + 1) * nw : nz + (j + 2) * nw] = np.eye(nw)
    E = expm_many(Mg * h)
    Phi, Gam = E[:, :nz, :nz], E[:, :nz, nz:]  # Gam maps (d0, d1, d2, d3) to z(h)
    # cubic Hermite on each step from w and dw/dt at its ends: Taylor coefficients at its start
    w0, w1, m0, m1 = W[:, :-1], W[:, 1:], D[:, :-1], D[:, 1:]
    c2 = (3.0 * (w1 - w0) / h - 2.0 * m0 - m1) / h
    c3 = (2.0 * (w0 - w1) / h + m0 + m1) / h**2
    d = np.concatenate([w0, m0, 2.0 * c2, 6.0 * c3], axis=2)  # (N, T-1, 4 nw)
    U = d @ Gam.transpose(0, 2, 1)  # (N, T-1, nz)
    Z = np.empty((N, t.size, nz))
    Z[:, 0, :n] = x0
    Z[:, 0, n:] = wh0 - (L @ x0[:, :, None])[:, :, 0]  # p(0) = w_hat(0) - L x(0)
    z = Z[:, 0]
    for i in range(t.size - 1):
        z = sum(Phi[:, :, j] * z[:, j, None] for j in range(nz)) + U[:, i]
        Z[:, i + 1] = z
    return Z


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
    client: Any = None,
    chunk: int | None = None,
) -> BatchTrajectory:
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
        "exact": exact discretisation (linear models only), w cubic between samples;
        "integrator": the CasADi integrator of :func:`qfi_opt.simulate` at every speed;
        "auto": "exact" when the model's f is linear in x, u, w, else "integrator".
    client : dask.distributed.Client, optional
        Simulate chunks of ``chunk`` speeds on the cluster's workers
        (:mod:`qfi_opt.distributed`); every speed is simulated on its own, so the result is the
        same to the last bit.
    chunk : int, optional
        Speeds per chunk (with or without a client).
    """
    if not isinstance(schedule, Schedule):
        raise InputError(f"simulate_batch needs a Schedule; got {type(schedule).__name__}")
    if client is not None or chunk is not None:
        from . import distributed

        return distributed.simulate_batch(
            schedule, client=client, chunk=chunk, v=v, x0=x0, w=w, t_final=t_final, dt=dt,
            w_hat0=w_hat0, compensate=compensate, method=method,
        )  # fmt: skip
    vv = np.atleast_1d(np.asarray(v, dtype=np.float64))
    if vv.ndim != 1 or vv.size == 0:
        raise InputError(f"v must be a 1-D array of speeds; got shape {vv.shape}")
    schedule.gains_at(vv)  # range check before any work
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
    t = output_grid(t_final, dt, whole_steps=True)
    dists = _per_speed(w, schedule, vv)
    if method not in ("auto", "exact", "integrator"):
        raise InputError(f"method must be 'auto', 'exact' or 'integrator'; got {method!r}")
    if method == "auto":
        method = "exact" if schedule.model.is_linear else "integrator"
    if method == "exact":
        if not schedule.model.is_linear:
            raise InputError(
                "method='exact' needs a model whose f is linear in x, u, w; use method='integrator'"
            )
        W, D = _samples(dists, t)
        Z = _exact(schedule, vv, X0, WH0, W, D, t, compensate)
        K, Kw, L = schedule.gains_at(vv)
        x, p = Z[:, :, :n], Z[:, :, n:]
        w_hat = p + x @ L.transpose(0, 2, 1)
        u = x @ K.transpose(0, 2, 1) + (w_hat @ Kw.transpose(0, 2, 1) if compensate else 0.0)
        return BatchTrajectory(t, vv, x, W, w_hat, w_hat - W, u, compensate, "exact", tuple(dists))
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
        for k, vk in enumerate(vv)
    ]
    stack = {
        name: np.stack([getattr(r, name) for r in runs]) for name in ("x", "w", "w_hat", "e", "u")
    }
    return BatchTrajectory(
        t, vv, compensate=compensate, method="integrator", disturbances=tuple(dists), **stack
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
    """A proven bound on sup ||dw/dt|| for w = g(v(t)) s(t), g(v) = crosswind(v_w; v):
    ||dw/dt|| <= sup|g'| sup|dv/dt| sup|s| + sup|g| sup|s'|, with sup|g|, sup|g'| over the scheduled
    range by interval evaluation of the model's CasADi expressions (None if not available)."""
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
    bound = (G1 * v_rate * profile.max_shape() + G0 * profile.max_rate()) * (1 + 1e-9)
    return bound if math.isfinite(bound) else None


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
    disturbance of amplitude 1; default: constant): w = F_w(t) / (m v(t)).
    """
    if not isinstance(schedule, Schedule):
        raise InputError(f"simulate_scheduled needs a Schedule; got {type(schedule).__name__}")
    model = schedule.model
    n, m, nw = model.n, model.m, model.nw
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

    def interp(G: Array) -> ca.SX:
        out = ca.SX.zeros(G.shape[1], G.shape[2])
        for i in range(G.shape[1]):
            for j in range(G.shape[2]):
                out[i, j] = ca.pw_lin(ca.fmin(ca.fmax(vt, lo), hi), grid, ca.DM(G[:, i, j]))
        return out

    K, L = interp(schedule.K), interp(schedule.L)
    Kw = -ca.solve(ca.mtimes(B.T, B), ca.mtimes(B.T, Bw))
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
    zsym = ca.SX.sym("z", n + nw)
    x, p = zsym[:n], zsym[n:]
    w_hat = p + ca.mtimes(L, x)
    u = ca.mtimes(K, x) + (ca.mtimes(Kw, w_hat) if compensate else 0)
    xdot = model.f(x, u, w_expr, pv)
    pdot = -ca.mtimes(ca.mtimes(L, Bw), w_hat) - ca.mtimes(L, ca.mtimes(A, x) + ca.mtimes(B, u))
    if rate_correction:
        Ldot = ca.reshape(ca.jacobian(ca.vec(L), t), L.shape[0], L.shape[1])
        pdot = pdot - ca.mtimes(Ldot, x)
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
        {"x": zsym, "t": t, "ode": ca.vertcat(xdot, pdot)},
        0.0,
        t_grid[1:],
        opts,
    )
    z0 = np.concatenate([x0v, -np.array(ca.Function("L0", [t], [L])(0.0)) @ x0v])
    try:
        zf = np.array(integ(x0=z0)["xf"], dtype=np.float64)
    except RuntimeError as exc:
        raise SolverError(f"the integrator failed: {str(exc).splitlines()[-1]}") from None
    Z = np.hstack([z0[:, None], zf]).T
    outs = ca.Function("outs", [zsym, t], [ca.vertcat(u, w_hat, w_expr)]).map(t_grid.size)
    sig = np.array(outs(Z.T, t_grid[None, :]), dtype=np.float64).T
    uu, wh, ww = sig[:, :m], sig[:, m : m + nw], sig[:, m + nw :]
    alpha: float | None = None
    if wind_speed is not None:
        profile = wind_profile if wind_profile is not None else Constant(np.ones(nw))
        rate = speed.max_rate if isinstance(speed, SpeedProfile) else None
        alpha = _wind_rate_bound(schedule, float(wind_speed), profile, rate)
    elif w is not None:
        alpha = getattr(as_disturbance(w, nw), "alpha", None)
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
