"""Closed-loop simulation: plant (1), observer (2) and law (3) through a CasADi integrator.

The loop is assembled as CasADi expressions from the model's own f(x, u, w; p), so a nonlinear
model file simulates unchanged; the observer uses the design's A and B, as eq. (2) says. The
integrated state is z = [x; p] with w_hat = p + L x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .arguments import checked, matrix, optional, real, tolerance
from .certify import Certificate
from .design import Design
from .disturbances import AnyDisturbance, as_disturbance
from .envelope import late_state_ratio, transient_end
from .errors import InputError, SolverError, option
from .limits import Limits
from .plant import as_matrix

__all__ = ["EnvelopeCheck", "Trajectory", "output_grid", "simulate"]

Array = NDArray[np.float64]

#: Default integrator tolerances (CVODES); tight so that the simulation checks the bounds, not
#: the integrator.
RTOL = 1e-10
#: Absolute tolerance relative to the size of the problem (max of ||x0||, ||w_hat0||, max ||w||
#: on the output grid), so that tiny signals (the paper's crosswind: x ~ 1e-7) are resolved.
ATOL = 1e-12
#: Relative slack allowed when a simulated norm is compared with a proven bound (integration error).
CHECK_RTOL = 1e-6


@dataclass(frozen=True)
class EnvelopeCheck:
    """The simulated trajectory against a certificate.

    ``error_ratio``: max_t ||e(t)|| / envelope (8); ``state_envelope_ratio``: max_t ||x(t)|| / the
    certificate's state envelope (all t); ``state_ratio``: max ||x(t)|| / state_bound over
    t >= ``transient`` (nan when not evaluated). ``ok`` when all are <= 1 and the disturbance's
    alpha does not exceed the certified alpha.
    """

    error_ratio: float
    state_ratio: float
    state_envelope_ratio: float
    transient: float
    alpha_used: float | None
    alpha_certified: float
    ok: bool
    reason: str

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A simulated closed loop on the output grid.

    Attributes
    ----------
    t : (T,) array
    x : (T, n) array
    w, w_hat, e : (T, nw) arrays
        Disturbance, its estimate, and e = w_hat - w (eq. (4)).
    u : (T, m) array
    compensate : bool
        False for the baseline law u = K x.
    design : Design
    disturbance : the disturbance object used
    """

    t: Array
    x: Array
    w: Array
    w_hat: Array
    e: Array
    u: Array
    compensate: bool
    design: Design
    disturbance: AnyDisturbance
    atol: float = ATOL

    def check(self, certificate: Certificate, *, transient: float | None = None) -> EnvelopeCheck:
        """Compare with a certificate.

        * ||e(t)|| must stay inside the whole envelope of eq. (8) (transient included);
        * ||x(t)|| must stay inside the certificate's state envelope (transient included), and,
          once transients have passed, inside the ultimate ``state_bound`` (where the envelope
          is still above it, inside the envelope). By default the transient ends when the
          envelope stays within 1 % of the ultimate bound from then on
          (:func:`qfi_opt.envelope.transient_end`; not evaluated when that bound is 0, i.e.
          alpha = 0).

        Integration error is allowed for as a slack of CHECK_RTOL times the signal's size.
        """
        c = certificate
        alpha_used = getattr(self.disturbance, "alpha", None)
        e_norm = np.linalg.norm(self.e, axis=1)
        x_norm = np.linalg.norm(self.x, axis=1)
        e_slack = CHECK_RTOL * float(np.max(e_norm)) + 100.0 * self.atol
        x_slack = CHECK_RTOL * float(np.max(x_norm)) + 100.0 * self.atol
        env = c.error_envelope(self.t, float(e_norm[0]))
        error_ratio = float(np.max(e_norm / (env + e_slack)))
        envx = c.state_envelope(self.t, self.x[0], self.e[0])
        state_env_ratio = float(np.max(x_norm / (envx + x_slack)))
        if transient is None:
            transient = transient_end(self.t, envx, c.state_bound)
        state_ratio = late_state_ratio(self.t, x_norm, envx, c.state_bound, transient, x_slack)
        reasons = []
        if not self.compensate:
            reasons.append("baseline loop u = K x: the certificate is about the QFI law")
        if alpha_used is None:
            reasons.append("the disturbance's alpha is unknown")
        elif alpha_used > c.alpha * (1 + 1e-12):
            reasons.append(
                f"the disturbance's alpha {alpha_used:.4g} exceeds the certified {c.alpha:.4g}"
            )
        if error_ratio > 1.0:
            reasons.append(f"||e|| leaves the envelope of eq. (8) (ratio {error_ratio:.4g})")
        if state_env_ratio > 1.0:
            reasons.append(f"||x|| leaves the state envelope (ratio {state_env_ratio:.4g})")
        if state_ratio > 1.0:
            reasons.append(
                f"||x|| exceeds the state bound after t = {transient:.3g} s (ratio {state_ratio:.4g})"
            )
        return EnvelopeCheck(
            error_ratio,
            state_ratio,
            state_env_ratio,
            float(transient),
            alpha_used,
            c.alpha,
            not reasons,
            "; ".join(reasons) or "inside every certified bound",
        )


def _saturate(u: ca.SX, limits: Limits | None, u_a: ca.SX | None) -> tuple[ca.SX, ca.SX | None]:
    """The applied input and the servo's u_a' (see :mod:`qfi_opt.limits`): u = sat(u_c), and
    with a rate limit u_a' = clip((u - u_a) / tau, -rate_max, rate_max), u_a applied."""
    if limits is None:
        return u, None

    def sat(v: ca.SX) -> ca.SX:
        if limits.u_max is None:
            return v
        cap = ca.DM(np.where(np.isfinite(limits.u_max), limits.u_max, 1e300))
        return ca.fmin(ca.fmax(v, -cap), cap)

    u = sat(u)
    if u_a is None or limits.rate_max is None:
        return u, None
    rate = limits.rate_max
    slew = ca.DM(np.where(np.isfinite(rate), rate, 1e300))
    du = ca.fmin(ca.fmax((u - u_a) / limits.tau, -slew), slew)
    keep = ca.DM(np.isfinite(rate).astype(float))  # channels without a rate limit: no servo
    # sat(u_a): u_a stays within the limits exactly; this removes the integrator's overshoot
    return keep * sat(u_a) + (1 - keep) * u, du


def _closed_loop_rhs(
    d: Design, dist: AnyDisturbance, compensate: bool, limits: Limits | None = None
) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """CasADi expressions z' = g(z, t) of plant + observer (2) + law (3), z = [x; p] (and the
    servo state u_a with a rate limit); the observer is fed the applied input."""
    plant = d.plant
    n, nw, m = plant.n, plant.nw, plant.m
    servo = limits is not None and limits.rate_max is not None
    z = ca.SX.sym("z", n + nw + (m if servo else 0))
    t = ca.SX.sym("t")
    x, p = z[:n], z[n : n + nw]
    A, B, Bw = (ca.DM(M) for M in (plant.A, plant.B, plant.Bw))
    K, Kw, L = ca.DM(d.K), ca.DM(d.Kw), ca.DM(d.L)
    w_hat = p + ca.mtimes(L, x)
    u_c = ca.mtimes(K, x) + (ca.mtimes(Kw, w_hat) if compensate else 0)
    u, du = _saturate(u_c, limits, z[n + nw :] if servo else None)
    w = ca.vertcat(dist(t))
    model = plant.model
    if model is not None:
        pvec = ca.DM(model.parameter_vector(model.resolve(**plant.parameters)))
        xdot = model.f(x, u, w, pvec)
    else:
        xdot = ca.mtimes(A, x) + ca.mtimes(B, u) + ca.mtimes(Bw, w)
    pdot = -ca.mtimes(ca.mtimes(L, Bw), w_hat) - ca.mtimes(L, ca.mtimes(A, x) + ca.mtimes(B, u))
    rhs = ca.vertcat(xdot, pdot) if du is None else ca.vertcat(xdot, pdot, du)
    return z, t, rhs, ca.vertcat(u, w_hat, w)


def output_grid(t_final: float, dt: float, *, whole_steps: bool = False) -> Array:
    """The output times 0, dt, 2 dt, ..., t_final, checked (InputError before any work).

    The last interval is shorter when dt does not divide t_final, unless ``whole_steps``, which
    refuses such a pair (the exact discretisation steps with one dt).
    """
    try:
        tf, h = float(t_final), float(dt)
    except (TypeError, ValueError):
        raise InputError(f"{option('t_final')} and {option('dt')} must be numbers") from None
    if not (math.isfinite(tf) and tf > 0):
        raise InputError(f"{option('t_final')} must be a positive number of seconds; got {t_final}")
    if not (math.isfinite(h) and 0 < h <= tf):
        raise InputError(
            f"{option('dt')} must be positive and at most {option('t_final')}; got {dt}"
        )
    steps = math.floor(tf / h * (1.0 + 1e-12))  # whole output intervals of length dt
    if steps > 10_000_000:
        raise InputError(
            f"t_final / dt = {steps} output samples is too many; use a larger {option('dt')}"
        )
    grid = np.linspace(0.0, steps * h, steps + 1)
    if tf - grid[-1] > 1e-9 * h:
        if whole_steps:
            raise InputError(
                f"{option('t_final')} = {tf:g} must be a whole number of steps "
                f"{option('dt')} = {h:g}"
            )
        return np.append(grid, tf)  # a shorter last interval: t_final is on the grid
    grid[-1] = tf
    return grid


def _default_atol(x0v: Array, wh0: Array, dist: Any, tgrid: Array) -> float:
    """ATOL times the size of the problem: max of ||x0||, ||w_hat0|| and max ||w|| on the grid."""
    w_scale = float(np.max(np.abs(np.asarray(dist(tgrid), dtype=np.float64)), initial=0.0))
    scale = max(float(np.abs(x0v).max()), float(np.abs(wh0).max(initial=0.0)), w_scale)
    return ATOL * (scale if scale > 0 else 1.0)


def _integrator(
    z: Any, t: Any, rhs: Any, tgrid: Array, plugin: str, rtol: float, atol: float
) -> Any:
    """The CasADi integrator of the closed loop over the output grid (one user error if the
    plugin cannot be built)."""
    opts: dict[str, Any] = {}
    if plugin in ("cvodes", "idas"):
        # a step no longer than the output interval, so no feature of w(t) is stepped over
        dt = float(tgrid[1] - tgrid[0])
        opts = {"abstol": atol, "reltol": rtol, "max_num_steps": 100000, "max_step_size": dt}
    try:
        return ca.integrator(
            "closed_loop", plugin, {"x": z, "t": t, "ode": rhs}, 0.0, tgrid[1:], opts
        )
    except RuntimeError as exc:
        raise InputError(
            f"cannot build a {plugin!r} integrator: {str(exc).splitlines()[-1]}"
        ) from None


def _initial_state(
    design: Design, x0v: Array, wh0: Array, compensate: bool, lim: Any, size: int
) -> Array:
    """(x(0), p(0)) with p(0) = w_hat(0) - L x(0) (eq. (4)), and the servo's state when there is
    one: it starts at the saturated law's first output."""
    z0 = np.concatenate([x0v, wh0 - design.L @ x0v])
    if size > z0.size:
        u0 = design.K @ x0v + (design.Kw @ wh0 if compensate else 0.0)
        if lim is not None and lim.u_max is not None:
            u0 = np.clip(u0, -lim.u_max, lim.u_max)
        z0 = np.concatenate([z0, u0])
    return z0


@checked(
    x0=matrix,
    w_hat0=optional(matrix),
    t_final=real,
    dt=real,
    rtol=tolerance,
    atol=optional(tolerance),
)
def simulate(
    design: Design,
    *,
    x0: ArrayLike,
    w: Any,
    t_final: float,
    dt: float,
    w_hat0: ArrayLike | None = None,
    compensate: bool = True,
    plugin: str = "cvodes",
    rtol: float = RTOL,
    atol: float | None = None,
    limits: Limits | None = None,
) -> Trajectory:
    """Simulate the plant with the QFI law (or the baseline u = K x) from x0 under w.

    Parameters
    ----------
    design : Design
    x0 : (n,) array
    w : number, (nw,) array, callable of t, (times, samples) pair or a qfi_opt.disturbances object
    t_final, dt : float
        Output grid 0, dt, 2 dt, ..., t_final (t_final is included; the last interval is
        shorter when dt does not divide t_final).
    w_hat0 : (nw,) array, optional
        Initial estimate; default 0 (so e(0) = -w(0)).
    compensate : bool
        False simulates the baseline loop u = K x the paper compares against.
    plugin : str
        CasADi integrator plugin ("cvodes", "idas", "rk", "collocation", ...).
    rtol, atol : float
        Integrator tolerances (used by cvodes and idas); by default ``atol`` is ATOL times the
        size of the problem (max of ||x0||, ||w_hat0|| and max ||w|| on the output grid).
    limits : Limits, optional
        Actuator limits: the law saturated, with a rate limit through a rate-limited servo
        (:mod:`qfi_opt.limits`); ``u`` is then the applied input, which the observer is fed.
    """
    if not isinstance(design, Design):
        raise InputError(f"simulate needs a Design; got {type(design).__name__}")
    plant = design.plant
    n, nw = plant.n, plant.nw
    x0v = as_matrix(x0, "x0", (n, 1))[:, 0]
    wh0 = np.zeros(nw) if w_hat0 is None else as_matrix(w_hat0, "w_hat0", (nw, 1))[:, 0]
    tgrid = output_grid(t_final, dt)
    dist = as_disturbance(w, nw)
    lim = None if limits is None else limits.checked(plant.m)
    z, t, rhs, outs = _closed_loop_rhs(design, dist, compensate, lim)
    if atol is None:
        atol = _default_atol(x0v, wh0, dist, tgrid)
    integ = _integrator(z, t, rhs, tgrid, plugin, rtol, atol)
    z0 = _initial_state(design, x0v, wh0, compensate, lim, z.shape[0])
    try:
        zf = np.array(integ(x0=z0)["xf"], dtype=np.float64)
    except RuntimeError as exc:
        raise SolverError(f"the integrator failed: {str(exc).splitlines()[-1]}") from None
    Z = np.hstack([z0[:, None], zf]).T
    out_fun = ca.Function("outs", [z, t], [outs]).map(tgrid.size)
    outputs = np.array(out_fun(Z.T, tgrid[None, :]), dtype=np.float64).T
    m = plant.m
    u, w_hat, wv = outputs[:, :m], outputs[:, m : m + nw], outputs[:, m + nw :]
    return Trajectory(
        t=tgrid,
        x=Z[:, :n],
        w=wv,
        w_hat=w_hat,
        e=w_hat - wv,
        u=u,
        compensate=compensate,
        design=design,
        disturbance=dist,
        atol=atol,
    )
