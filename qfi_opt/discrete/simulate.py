"""Simulation of the sampled controller on the continuous plant (the model's own, possibly
nonlinear, f) through a CasADi integrator between samples.

One integrator over [0, h] is built once, with the held input u[k], the sample time t_k (the
disturbance is w(t_k + t)) and, for a schedule, nothing else: the speed enters as v(t_k + t)
from the speed profile. It is called once per sample with x(t_k) and returns x on a fine grid
of ``substeps`` points in (t_k, t_k + h]; between calls the controller's own step
(:meth:`~qfi_opt.discrete.DiscreteDesign.step`, the reference of the generated C code) computes
u[k] from the sample x[k], saturated by the controller's limits.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..arguments import PLUGINS, checked, integer, matrix, one_of, optional, real, tolerance
from ..disturbances import AnyDisturbance, as_disturbance
from ..envelope import late_state_ratio, transient_end
from ..errors import InputError, SolverError
from ..plant import as_matrix
from ..simulate import ATOL, CHECK_RTOL, RTOL, output_grid
from ..symbolic import SymbolicPlant
from .controller import DiscreteDesign, DiscreteSchedule

__all__ = ["SampledCheck", "SampledTrajectory", "simulate_sampled"]

Array = NDArray[np.float64]

#: Default number of output points per sampling period (the fine grid between samples).
SUBSTEPS = 10


@dataclass(frozen=True)
class SampledCheck:
    """A sampled simulation against a :class:`~qfi_opt.discrete.DiscreteCertificate`.

    ``error_ratio``: max_k ||e[k]|| / the error envelope; ``state_envelope_ratio``:
    max over the fine grid (between samples too) of ||x(t)|| / the state envelope;
    ``state_ratio``: max ||x(t)|| / state_bound after ``transient``. ``ok`` when all are <= 1,
    the disturbance's alpha is within the certified one and no limit was reached.
    """

    error_ratio: float
    state_ratio: float
    state_envelope_ratio: float
    transient: float
    alpha_used: float | None
    alpha_certified: float
    limited_samples: int
    ok: bool
    reason: str

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True, eq=False)
class SampledTrajectory:
    """A sampled-data simulation.

    Fine grid: ``t`` (T,), ``x`` (T, n), ``w`` (T, nw), ``u`` (T, m) (held), ``v`` (T,).
    Samples: ``t_k`` (K,), ``x_k``, ``w_k``, ``w_hat_k``, ``e_k`` = w_hat_k - w_k, ``u_k``,
    ``v_k``, ``codes`` (the step's return codes), ``limited`` (a limit was active at sample k).
    """

    t: Array
    x: Array
    w: Array
    u: Array
    v: Array
    t_k: Array
    x_k: Array
    w_k: Array
    w_hat_k: Array
    e_k: Array
    u_k: Array
    v_k: Array
    codes: NDArray[np.int_]
    limited: NDArray[np.bool_]
    controller: DiscreteDesign | DiscreteSchedule
    disturbance: AnyDisturbance
    atol: float = ATOL

    def check(self, certificate: Any, *, transient: float | None = None) -> SampledCheck:
        """Compare with a DiscreteCertificate (of the same controller at the simulated speed)."""
        c = certificate
        alpha_used = getattr(self.disturbance, "alpha", None)
        e_norm = np.linalg.norm(self.e_k, axis=1)
        x_norm = np.linalg.norm(self.x, axis=1)
        e_slack = CHECK_RTOL * float(np.max(e_norm)) + 100.0 * self.atol
        x_slack = CHECK_RTOL * float(np.max(x_norm)) + 100.0 * self.atol
        k = np.arange(self.t_k.size)
        env_e = c.error_envelope(k, self.e_k[0], self.x_k[0])
        error_ratio = float(np.max(e_norm / (env_e + e_slack)))
        env_x = c.state_envelope(self.t, self.x_k[0], self.e_k[0])
        state_env_ratio = float(np.max(x_norm / (env_x + x_slack)))
        if transient is None:
            transient = transient_end(self.t, env_x, c.state_bound)
        state_ratio = late_state_ratio(self.t, x_norm, env_x, c.state_bound, transient, x_slack)
        reasons = []
        if alpha_used is None:
            reasons.append("the disturbance's alpha is unknown")
        elif alpha_used > c.alpha * (1 + 1e-12):
            reasons.append(
                f"the disturbance's alpha {alpha_used:.4g} exceeds the certified {c.alpha:.4g}"
            )
        n_lim = int(self.limited.sum())
        if n_lim:
            reasons.append(
                f"an actuator limit was active at {n_lim} samples (the loop left the linear region)"
            )
        if error_ratio > 1.0:
            reasons.append(f"||e[k]|| leaves the error envelope (ratio {error_ratio:.4g})")
        if state_env_ratio > 1.0:
            reasons.append(f"||x(t)|| leaves the state envelope (ratio {state_env_ratio:.4g})")
        if state_ratio > 1.0:
            reasons.append(
                f"||x(t)|| exceeds the state bound after t = {transient:.3g} s (ratio {state_ratio:.4g})"
            )
        return SampledCheck(
            error_ratio,
            state_ratio,
            state_env_ratio,
            float(transient),
            alpha_used,
            c.alpha,
            n_lim,
            not reasons,
            "; ".join(reasons) or "inside every certified bound (between samples too)",
        )


def _speed(
    controller: DiscreteDesign | DiscreteSchedule, speed: Any
) -> Callable[[Any], Any] | None:
    """The speed v(t) (None for a fixed design); checked to lie in the scheduled range."""
    if isinstance(controller, DiscreteDesign):
        if speed is not None:
            raise InputError(
                "a DiscreteDesign has fixed gains: give speed only for a DiscreteSchedule"
            )
        return None
    if speed is None:
        raise InputError(
            "simulating a DiscreteSchedule needs speed= (a number or a v(t), e.g. SpeedProfile)"
        )
    if callable(speed):
        return speed
    try:
        v = float(speed)
    except (TypeError, ValueError):
        raise InputError(f"speed must be a number or a callable v(t); got {speed!r}") from None
    if not math.isfinite(v):
        raise InputError(f"speed must be finite; got {speed!r}")
    return lambda t: v + 0.0 * t


def _integrator(
    model: SymbolicPlant | None,
    controller: DiscreteDesign | DiscreteSchedule,
    dist: AnyDisturbance,
    vfun: Callable[[Any], Any] | None,
    substeps: int,
    opts: dict[str, Any],
    plugin: str,
) -> ca.Function:
    """x' = f(x, u[k], w(t_k + t); p(t_k + t)) on [0, h], parameters [u[k]; t_k]."""
    n, m = controller.n, controller.m
    h = controller.dt
    x, t = ca.SX.sym("x", n), ca.SX.sym("t")
    u, tk = ca.SX.sym("u", m), ca.SX.sym("tk")
    w = ca.vertcat(dist(tk + t))
    if model is None:
        assert isinstance(controller, DiscreteDesign)
        pl = controller.plant
        xdot = ca.mtimes(ca.DM(pl.A), x) + ca.mtimes(ca.DM(pl.B), u) + ca.mtimes(ca.DM(pl.Bw), w)
    else:
        values = dict(model.values)
        if isinstance(controller, DiscreteDesign):
            values.update(controller.plant.parameters)
        pv = [ca.SX(values[q.name]) for q in model.parameter_info]
        if vfun is not None:
            assert isinstance(controller, DiscreteSchedule)
            names = [q.name for q in model.parameter_info]
            pv[names.index(controller.parameter)] = vfun(tk + t)
        xdot = model.f(x, u, w, ca.vertcat(*pv))
    tout = [h * (j + 1) / substeps for j in range(substeps)]
    dae = {"x": x, "t": t, "p": ca.vertcat(u, tk), "ode": xdot}
    try:
        return ca.integrator("sampled_plant", plugin, dae, 0.0, tout, opts)
    except RuntimeError as exc:
        raise InputError(
            f"cannot build a {plugin!r} integrator: {str(exc).splitlines()[-1]}"
        ) from None


@checked(
    x0=matrix,
    w_hat0=optional(matrix),
    t_final=real,
    substeps=integer,
    plugin=one_of(*PLUGINS),
    rtol=tolerance,
    atol=optional(tolerance),
)
def simulate_sampled(
    controller: DiscreteDesign | DiscreteSchedule,
    *,
    x0: ArrayLike,
    w: Any,
    t_final: float,
    w_hat0: ArrayLike | None = None,
    speed: Any = None,
    model: SymbolicPlant | None = None,
    substeps: int = SUBSTEPS,
    plugin: str = "cvodes",
    rtol: float = RTOL,
    atol: float | None = None,
) -> SampledTrajectory:
    """Simulate the sampled controller on the continuous plant from x0 under w.

    Parameters
    ----------
    controller : DiscreteDesign or DiscreteSchedule
        From :func:`qfi_opt.discretize`; its limits (if any) saturate u.
    x0 : (n,) array
    w : a disturbance (as for :func:`qfi_opt.simulate`)
    t_final : float
        A whole number of sampling periods.
    w_hat0 : (nw,) array, optional
        The controller's initial estimate (default 0).
    speed : float or callable, optional
        For a schedule: the speed v(t) (a number, or e.g. a :class:`qfi_opt.SpeedProfile`); the
        plant's parameter follows v(t), the controller samples v(t_k).
    model : SymbolicPlant, optional
        The plant to simulate; default the design's model (its own f: a nonlinear model stays
        nonlinear), or the linear plant (1) for a design given by matrices.
    substeps : int
        Output points per period (the fine grid on which the intersample state is checked).
    plugin, rtol, atol
        As for :func:`qfi_opt.simulate`.
    """
    if not isinstance(controller, DiscreteDesign | DiscreteSchedule):
        raise InputError(
            f"simulate_sampled needs a DiscreteDesign or DiscreteSchedule; got {type(controller).__name__}"
        )
    if not (isinstance(substeps, int) and substeps >= 1):
        raise InputError(f"substeps must be a positive integer; got {substeps!r}")
    n, nw = controller.n, controller.nw
    h = controller.dt
    tk_grid = output_grid(t_final, h, whole_steps=True)
    x0v = as_matrix(x0, "x0", (n, 1))[:, 0]
    dist = as_disturbance(w, nw)
    vfun = _speed(controller, speed)
    if model is None:
        model = (
            controller.schedule.model
            if isinstance(controller, DiscreteSchedule)
            else controller.plant.model
        )
    fine = (tk_grid[:-1, None] + h * np.arange(1, substeps + 1)[None, :] / substeps).ravel()
    t_all = np.concatenate([[0.0], fine])
    if atol is None:
        w_scale = float(np.max(np.abs(np.asarray(dist(t_all), dtype=np.float64)), initial=0.0))
        scale = max(float(np.abs(x0v).max()), w_scale)
        atol = ATOL * (scale if scale > 0 else 1.0)
    opts: dict[str, Any] = {}
    if plugin in ("cvodes", "idas"):
        opts = {
            "abstol": atol,
            "reltol": rtol,
            "max_num_steps": 100000,
            "max_step_size": h / substeps,
        }
    integ = _integrator(model, controller, dist, vfun, substeps, opts, plugin)
    return _run(controller, integ, dist, vfun, x0v, w_hat0, tk_grid, t_all, substeps, atol)


def _run(
    controller: DiscreteDesign | DiscreteSchedule,
    integ: ca.Function,
    dist: AnyDisturbance,
    vfun: Callable[[Any], Any] | None,
    x0: Array,
    w_hat0: ArrayLike | None,
    tk_grid: Array,
    t_all: Array,
    substeps: int,
    atol: float,
) -> SampledTrajectory:
    """The sample loop: controller step at x[k], integrator over the period with u[k] held."""
    K = tk_grid.size - 1
    n, m, nw = controller.n, controller.m, controller.nw
    state = controller.initial_state(x0, w_hat0)
    x = x0.copy()
    xs, us, whs, vs, codes, lim = [], [], [], [], [], []
    fine_x = [x0[None, :]]
    for k in range(K):
        tk = float(tk_grid[k])
        vk = None if vfun is None else float(np.asarray(vfun(tk), dtype=np.float64))
        nxt, u, w_hat, code = controller.step(state, x, vk)
        u_lin = u if controller.limits is None else _unlimited(controller, state, x, vk)
        try:
            xf = np.array(integ(x0=x, p=np.concatenate([u, [tk]]))["xf"], dtype=np.float64)
        except RuntimeError as exc:
            raise SolverError(
                f"the integrator failed at t = {tk:g}: {str(exc).splitlines()[-1]}"
            ) from None
        xs.append(x)
        us.append(u)
        whs.append(w_hat)
        vs.append(math.nan if vk is None else vk)
        codes.append(code)
        lim.append(bool(np.any(np.abs(u - u_lin) > 1e-12 * (1 + np.abs(u_lin)))))
        fine_x.append(xf.T)
        state, x = nxt, xf[:, -1]
    t_k = tk_grid[:-1]
    w_k = np.asarray(dist(t_k), dtype=np.float64).reshape(K, nw)
    w_hat_k = np.array(whs).reshape(K, nw)
    u_k = np.array(us).reshape(K, m)
    u_fine = np.concatenate([u_k[:1], np.repeat(u_k, substeps, axis=0)])
    v_k = np.array(vs)
    v_fine = (
        np.full(t_all.shape, math.nan)
        if vfun is None
        else np.asarray(vfun(t_all), dtype=np.float64).reshape(-1)
    )
    return SampledTrajectory(
        t=t_all,
        x=np.concatenate(fine_x).reshape(-1, n),
        w=np.asarray(dist(t_all), dtype=np.float64).reshape(-1, nw),
        u=u_fine,
        v=v_fine,
        t_k=t_k,
        x_k=np.array(xs).reshape(K, n),
        w_k=w_k,
        w_hat_k=w_hat_k,
        e_k=w_hat_k - w_k,
        u_k=u_k,
        v_k=v_k,
        codes=np.array(codes, dtype=int),
        limited=np.array(lim, dtype=bool),
        controller=controller,
        disturbance=dist,
        atol=atol,
    )


def _unlimited(
    controller: DiscreteDesign | DiscreteSchedule, state: Array, x: Array, v: float | None
) -> Array:
    """The law's output K x + Kw w_hat without limits (to flag the samples where a limit acts)."""
    mats = controller.layout.unpack(controller.theta_at(v)[0])
    nw, n = controller.nw, controller.n
    w_hat = state[:nw] + mats["Ld"] @ (x - state[nw : nw + n])
    return np.asarray(mats["K"] @ x + mats["Kw"] @ w_hat, dtype=np.float64)
