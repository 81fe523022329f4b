"""The sampled observer and law: :func:`discretize` and the controllers it returns.

**Derivation (zero-order hold of u, paper eqs. (1)-(5)).** With u held at u[k] on
[t_k, t_k + h), eq. (1) integrates to

    x[k+1] = Ad x[k] + Bd u[k] + Bwd w[k] + r_k,                                          (D1)

Ad = e^{A h}, Bd = G(h) B, Bwd = G(h) Bw, G(s) = int_0^s e^{A sigma} dsigma, w[k] = w(t_k), and

    r_k = int_0^h e^{A (h - tau)} Bw (w(t_k + tau) - w[k]) dtau = int_0^h G(h - s) Bw w'(t_k + s) ds

(the second form by exchanging the integrals), so ||r_k|| <= alpha int_0^h ||G(s) Bw|| ds under
Assumption 1. Matching carries over: B Kw + Bw = 0 gives Bd Kw + Bwd = G(h) (B Kw + Bw) = 0.

The observer (2) is the continuous-time filter w_hat' = -L Bw w_hat + L (x' - A x - B u) written
without x'. Its sampled analogue replaces the model x' = A x + B u + Bw w by (D1) (eq. (2) with
A -> Ad - I, B -> Bd, Bw -> Bwd, L -> Ld):

    p[k+1] = p[k] - Ld Bwd (p[k] + Ld x[k]) - Ld ((Ad - I) x[k] + Bd u[k]),  w_hat[k] = p[k] + Ld x[k],  (D2)

which is the innovation form

    w_hat[k+1] = w_hat[k] + Ld (x[k+1] - Ad x[k] - Bd u[k] - Bwd w_hat[k]).                   (D3)

The law (3) is u[k] = K x[k] + Kw w_hat[k], held until t_{k+1}. From (D1) and (D3), the error
e[k] = w_hat[k] - w[k] (eq. (4)) obeys the discrete analogue of eq. (5):

    e[k+1] = Phi e[k] + Ld r_k - (w[k+1] - w[k]),   Phi = I - Ld Bwd,                        (D4)

so for a constant w (r_k = 0, w[k+1] = w[k]) the estimate converges to w exactly whenever Phi is
Schur, and with matching x[k+1] = (Ad + Bd K) x[k] + Bd Kw e[k] + r_k: no offset. The gain is

    Ld = (I - e^{-L Bw h}) (L Bwd)^{-1} L,                                                   (D5)

so that Phi = e^{-L Bw h} in exact arithmetic: the sampled observer inherits the continuous
(M, beta) of Theorem 1 with rho = e^{beta h} (and Ld -> h^{-1} (I - e^{-L Bw h}) (L Bw)^{-1} L
-> L as h -> 0). The certificate (:mod:`qfi_opt.discrete.certificate`) never assumes this: it
verifies Phi computed from the float Ld and Bwd.

**The controller's state.** The step (D3) is computed in the order an ECU can run it: at sample
k, with the stored w_hat[k-1] and prediction pred[k-1] = Ad x[k-1] + Bd u[k-1] + Bwd w_hat[k-1],

    w_hat[k] = w_hat[k-1] + Ld (x[k] - pred[k-1]),  u[k] = K x[k] + Kw w_hat[k],
    pred[k] = Ad x[k] + Bd u[k] + Bwd w_hat[k],

so the state is [w_hat; pred] (nw + n numbers; with a rate limit also u[k-1] and a flag).
At a frozen speed this is exactly (D2). For a schedule, pred[k] uses the matrices at v[k] (the
plant's speed during the period) and the innovation the Ld at v[k+1]: the estimate gets no term
in dLd/dv (x), unlike (D2) with a varying Ld (whose continuous analogue is the rate correction
-dL/dt x of :mod:`qfi_opt.schedule`).

**Schedules.** :class:`DiscreteSchedule` holds the controller's matrices at every grid speed and
interpolates them linearly in v between neighbouring grid points, entry by entry, exactly as the
generated C code does (:mod:`qfi_opt.codegen`); outside the grid it uses the nearest end and
returns a nonzero code.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, overload

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from ..arguments import checked, real
from ..design import Design
from ..errors import InputError
from ..limits import Limits
from ..plant import MATCH_RTOL, LinearPlant, as_matrix
from .stein import spectral_radius
from .zoh import zoh

if TYPE_CHECKING:
    from ..schedule import Schedule

__all__ = [
    "CODE_ABOVE",
    "CODE_BELOW",
    "CODE_NAN",
    "CODE_NONFINITE",
    "CODE_OK",
    "DiscreteDesign",
    "DiscreteSchedule",
    "Layout",
    "discretize",
    "observer_gain",
]

Array = NDArray[np.float64]

#: Return codes of a step (the same in the generated C code). CODE_NONFINITE: the sample x[k]
#: had a NaN or an infinity (the step used the controller's own prediction of x[k] instead), or
#: the step would have made the state non-finite (the state was left as it was); it takes
#: precedence over the speed's codes.
CODE_OK, CODE_BELOW, CODE_ABOVE, CODE_NAN, CODE_NONFINITE = 0, 1, 2, 3, 4
#: (L Bwd) must be invertible for eq. (D5): its condition number must stay below this.
COND_MAX = 1e10


@dataclass(frozen=True)
class Layout:
    """Sizes, and where each matrix sits in the packed parameter vector theta.

    theta = [Ad, Bd, Bwd, Ld, K, Kw], each matrix row by row (C order).
    """

    n: int
    m: int
    nw: int
    rate_limited: bool = False

    @property
    def shapes(self) -> tuple[tuple[str, int, int], ...]:
        n, m, nw = self.n, self.m, self.nw
        return (
            ("Ad", n, n),
            ("Bd", n, m),
            ("Bwd", n, nw),
            ("Ld", nw, n),
            ("K", m, n),
            ("Kw", m, nw),
        )

    @property
    def ntheta(self) -> int:
        return sum(r * c for _, r, c in self.shapes)

    @property
    def nstate(self) -> int:
        """w_hat (nw), pred (n), and with a rate limit u[k-1] (m) and a started flag (1)."""
        return self.nw + self.n + (self.m + 1 if self.rate_limited else 0)

    def pack(self, mats: dict[str, Array]) -> Array:
        return np.concatenate(
            [np.asarray(mats[k], dtype=np.float64).ravel() for k, _, _ in self.shapes]
        )

    def unpack(self, theta: Array) -> dict[str, Array]:
        out, off = {}, 0
        for name, r, c in self.shapes:
            out[name] = theta[off : off + r * c].reshape(r, c)
            off += r * c
        return out


def step_numpy(
    layout: Layout,
    theta: Array,
    state: Array,
    x: Array,
    lo: Array | None,
    hi: Array | None,
    rate_step: Array | None,
) -> tuple[Array, Array, Array]:
    """One controller step (the module docstring's order): (next state, u[k], w_hat[k]).

    ``lo``/``hi``: magnitude bounds of u (None: none); ``rate_step``: rate_max * dt per input.
    Clipping is fmin(fmax(u, lo), hi), as C99's fmin/fmax in the generated code, on the channels
    with a finite limit only (as the C code: an unlimited channel is not clipped at all, so a
    NaN stays NaN there instead of fmax(NaN, -inf) = -inf).
    """
    n, nw, m = layout.n, layout.nw, layout.m
    mats = layout.unpack(theta)
    w_prev, pred = state[:nw], state[nw : nw + n]
    w_hat = w_prev + mats["Ld"] @ (x - pred)
    u = mats["K"] @ x + mats["Kw"] @ w_hat
    if lo is not None and hi is not None:
        u = np.where(np.isfinite(lo) | np.isfinite(hi), np.fmin(np.fmax(u, lo), hi), u)
    tail: list[Array] = []
    if rate_step is not None:
        u_prev, started = state[nw + n : nw + n + m], state[nw + n + m]
        if started > 0.5:
            clipped = np.fmin(np.fmax(u, u_prev - rate_step), u_prev + rate_step)
            u = np.where(np.isfinite(rate_step), clipped, u)
        tail = [u, np.ones(1)]
    pred = mats["Ad"] @ x + mats["Bd"] @ u + mats["Bwd"] @ w_hat
    return np.concatenate([w_hat, pred, *tail]), u, w_hat


def observer_gain(L: Array, Bw: Array, Bwd: Array, h: float) -> Array:
    """Ld = (I - e^{-L Bw h}) (L Bwd)^{-1} L, eq. (D5); InputError when L Bwd is singular."""
    LBwd = L @ Bwd
    cond = float(np.linalg.cond(LBwd))
    if not math.isfinite(cond) or cond > COND_MAX:
        raise InputError(
            f"dt = {h:g} s is too long for the sampled observer: L Bwd is singular (condition "
            f"number {cond:.3g}); use a shorter dt"
        )
    Phi = scipy.linalg.expm(-(L @ Bw) * h)
    return np.asarray((np.eye(L.shape[0]) - Phi) @ np.linalg.solve(LBwd, L), dtype=np.float64)


def _check_dt(dt: Any) -> float:
    try:
        h = float(dt)
    except (TypeError, ValueError):
        raise InputError(f"dt must be a number of seconds; got {dt!r}") from None
    if not (math.isfinite(h) and h > 0):
        raise InputError(f"dt (the sampling period) must be positive and finite; got {dt!r}")
    return h


class _Controller:
    """What both controllers share: sizes, limits, the state, and the step on theta."""

    layout: Layout
    dt: float
    limits: Limits | None

    @property
    def n(self) -> int:
        return self.layout.n

    @property
    def m(self) -> int:
        return self.layout.m

    @property
    def nw(self) -> int:
        return self.layout.nw

    @property
    def nstate(self) -> int:
        return self.layout.nstate

    def initial_state(self, x0: ArrayLike, w_hat0: ArrayLike | None = None) -> Array:
        """The state after qfi_init(x0, w_hat0): the first step at x[0] = x0 gives w_hat0."""
        x = as_matrix(x0, "x0", (self.n, 1))[:, 0]
        w = np.zeros(self.nw) if w_hat0 is None else as_matrix(w_hat0, "w_hat0", (self.nw, 1))[:, 0]
        tail = [np.zeros(self.m + 1)] if self.layout.rate_limited else []
        return np.concatenate([w, x, *tail])

    def bounds(self) -> tuple[Array | None, Array | None, Array | None]:
        """(lo, hi, rate_max * dt) of the saturation (None where there is no such limit)."""
        lim = self.limits
        if lim is None:
            return None, None, None
        lo = hi = rate = None
        if lim.u_max is not None:
            lo, hi = -lim.u_max, lim.u_max
        if lim.rate_max is not None:
            rate = lim.rate_max * self.dt
        return lo, hi, rate

    def theta_at(self, v: float | None) -> tuple[Array, int]:  # pragma: no cover - abstract
        raise NotImplementedError

    def step(
        self, state: ArrayLike, x: ArrayLike, v: float | None = None
    ) -> tuple[Array, Array, Array, int]:
        """One sample: (next state, u[k], w_hat[k], code) for the sample x[k] at speed v[k].

        ``code`` is 0, or CODE_BELOW / CODE_ABOVE / CODE_NAN when v is outside the range (the
        gains are then those of the nearest end; the lower end for NaN). Fixed gains ignore v.
        A sample with a NaN or an infinity is replaced by the prediction pred[k-1] of x[k] (the
        innovation is then 0: the estimate is held), and a step whose next state would not be
        finite leaves the state as it was; both return CODE_NONFINITE. So one bad sample never
        poisons the state (a NaN in it would otherwise stay there for ever, and fmax/fmin would
        turn it into an output at a limit with code 0).
        """
        s = np.asarray(state, dtype=np.float64).reshape(-1)
        xv = np.asarray(x, dtype=np.float64).reshape(-1)
        if s.size != self.nstate or xv.size != self.n:
            raise InputError(
                f"step needs a state of length {self.nstate} and x of length {self.n}; got "
                f"{s.size} and {xv.size}"
            )
        theta, code = self.theta_at(v)
        if not np.all(np.isfinite(xv)):
            xv, code = s[self.nw : self.nw + self.n].copy(), CODE_NONFINITE
        lo, hi, rate = self.bounds()
        nxt, u, w_hat = step_numpy(self.layout, theta, s, xv, lo, hi, rate)
        if not np.all(np.isfinite(nxt)):
            nxt, code = s.copy(), CODE_NONFINITE
        return nxt, u, w_hat, code


@dataclass(frozen=True, eq=False)
class DiscreteDesign(_Controller):
    """The sampled observer (D3) and law u[k] = K x[k] + Kw w_hat[k] of one design.

    Attributes
    ----------
    design : Design
        The continuous design (K, Kw, L and the plant (1)).
    dt : float
        The sampling period h [s]; u is held between samples.
    Ad, Bd, Bwd : (n, n), (n, m), (n, nw) arrays
        The float ZOH matrices of (D1) the controller uses (scipy's expm).
    Ld : (nw, n) array
        The sampled observer gain of eq. (D5).
    K, Kw : arrays
        The law's gains (the design's).
    limits : Limits or None
        Actuator limits the controller saturates its output to.
    method : str
        "zoh".
    """

    design: Design
    dt: float
    Ad: Array
    Bd: Array
    Bwd: Array
    Ld: Array
    limits: Limits | None = None
    method: str = "zoh"
    layout: Layout = field(init=False)

    def __post_init__(self) -> None:
        p = self.design.plant
        rate = self.limits is not None and self.limits.rate_max is not None
        object.__setattr__(self, "layout", Layout(p.n, p.m, p.nw, rate))

    @property
    def K(self) -> Array:
        return self.design.K

    @property
    def Kw(self) -> Array:
        return self.design.Kw

    @property
    def plant(self) -> LinearPlant:
        return self.design.plant

    @property
    def Phi(self) -> Array:
        """I - Ld Bwd, the float error dynamics (D4) (the certificate verifies the exact one)."""
        return np.eye(self.nw) - self.Ld @ self.Bwd

    @property
    def closed_loop(self) -> Array:
        """Ad + Bd K (floats)."""
        return self.Ad + self.Bd @ self.K

    @property
    def theta(self) -> Array:
        return self.layout.pack(
            {
                "Ad": self.Ad,
                "Bd": self.Bd,
                "Bwd": self.Bwd,
                "Ld": self.Ld,
                "K": self.K,
                "Kw": self.Kw,
            }
        )

    def theta_at(self, v: float | None = None) -> tuple[Array, int]:
        return self.theta, CODE_OK

    def summary(self) -> dict[str, Any]:
        out = self.design.summary()
        out.update(
            {
                "dt": self.dt,
                "method": self.method,
                "Ad": self.Ad.tolist(),
                "Bd": self.Bd.tolist(),
                "Bwd": self.Bwd.tolist(),
                "Ld": self.Ld.tolist(),
                "Phi": self.Phi.tolist(),
                "limits": None if self.limits is None else self.limits.as_dict(),
            }
        )
        return out


@dataclass(frozen=True, eq=False)
class DiscreteSchedule(_Controller):
    """The sampled controller at every grid speed, linearly interpolated in v between them.

    ``points[k]`` is the :class:`DiscreteDesign` at ``grid[k]``; ``table`` (N, ntheta) their
    packed matrices (the gain table of the generated C code).
    """

    schedule: Schedule
    dt: float
    points: tuple[DiscreteDesign, ...]
    limits: Limits | None = None
    method: str = "zoh"
    layout: Layout = field(init=False)
    table: Array = field(init=False)

    def __post_init__(self) -> None:
        d0 = self.points[0]
        object.__setattr__(self, "layout", d0.layout)
        object.__setattr__(self, "table", np.stack([d.theta for d in self.points]))

    @property
    def grid(self) -> Array:
        return self.schedule.grid

    @property
    def parameter(self) -> str:
        return self.schedule.parameter

    def locate(self, v: float | None) -> tuple[int, float, int]:
        """(i, s, code): theta(v) = table[i] + s (table[i+1] - table[i]), as the C code does.

        v is clamped to the grid's range (code CODE_BELOW / CODE_ABOVE; NaN -> the lower end,
        CODE_NAN). At v = grid[-1], i = N - 1 and s = 0 (the last entry itself).
        """
        g = self.grid
        code = CODE_OK
        vv = math.nan if v is None else float(v)
        if math.isnan(vv):
            vv, code = float(g[0]), CODE_NAN
        elif vv < g[0]:
            vv, code = float(g[0]), CODE_BELOW
        elif vv > g[-1]:
            vv, code = float(g[-1]), CODE_ABOVE
        if vv >= g[-1]:
            return g.size - 1, 0.0, code
        i = int(np.searchsorted(g, vv, side="right")) - 1
        return i, (vv - float(g[i])) / (float(g[i + 1]) - float(g[i])), code

    def theta_at(self, v: float | None) -> tuple[Array, int]:
        i, s, code = self.locate(v)
        if i == self.grid.size - 1:
            return self.table[i].copy(), code
        return self.table[i] + s * (self.table[i + 1] - self.table[i]), code

    def matrices_at(self, v: float) -> dict[str, Array]:
        """Ad, Bd, Bwd, Ld, K, Kw deployed at v (interpolated as the C code does)."""
        return self.layout.unpack(self.theta_at(v)[0])

    def design_at(self, v: float) -> DiscreteDesign:
        """The controller deployed at a frozen speed v, as a DiscreteDesign on the plant at v.

        Its matrices are the interpolated ones: between grid points Kw no longer meets
        B(v) Kw + Bw(v) = 0 exactly (Kw(v) is not linear in v), so the design is "matched" only
        when that residual is below MATCH_RTOL; the certificate then states its effect.
        """
        i, _, code = self.locate(v)
        if code != CODE_OK:
            lo, hi = float(self.grid[0]), float(self.grid[-1])
            raise InputError(
                f"{self.parameter} = {v} is outside the scheduled range [{lo:g}, {hi:g}]"
            )
        if float(v) == float(self.grid[i]):
            return self.points[i]
        mats = self.matrices_at(v)
        plant = self.schedule.plant_at(float(v))
        scale = max(float(np.linalg.norm(plant.Bw)), 1e-300)
        resid = float(np.linalg.norm(plant.B @ mats["Kw"] + plant.Bw)) / scale
        d0 = self.points[i].design
        design = Design(
            plant=plant,
            K=mats["K"],
            Kw=mats["Kw"],
            L=d0.L,
            Q=d0.Q,
            R=d0.R,
            P=None,
            K_method="scheduled (interpolated)",
            L_method="scheduled (interpolated Ld)",
            state_decay=None,
            observer_decay=None,
            matching_residual=resid,
            matched=resid <= MATCH_RTOL,
            assumptions=(),
        )
        return DiscreteDesign(
            design=design,
            dt=self.dt,
            Ad=mats["Ad"],
            Bd=mats["Bd"],
            Bwd=mats["Bwd"],
            Ld=mats["Ld"],
            limits=self.limits,
        )


def _discretize_design(d: Design, h: float, limits: Limits | None) -> DiscreteDesign:
    p = d.plant
    Ad, Bd, Bwd = zoh(p.A, p.B, p.Bw, h)
    Ld = observer_gain(d.L, p.Bw, Bwd, h)
    return DiscreteDesign(design=d, dt=h, Ad=Ad, Bd=Bd, Bwd=Bwd, Ld=Ld, limits=limits)


def _grid_designs(s: Schedule) -> list[Design]:
    """The Design at each grid point, with the schedule's own grid matrices (no interpolation)."""
    from ..plant import matching_gain

    out = []
    for k, v in enumerate(s.grid):
        params = dict(s.model.values)
        params[s.parameter] = float(v)
        plant = LinearPlant(
            s.A[k], s.B[k], s.Bw[k], name=s.model.name, parameters=params, model=s.model
        )
        _, residual = matching_gain(plant)
        out.append(
            Design(
                plant=plant,
                K=s.K[k],
                Kw=s.Kw[k],
                L=s.L[k],
                Q=s.Q,
                R=s.R,
                P=None,
                K_method="scheduled",
                L_method="scheduled",
                state_decay=None,
                observer_decay=None,
                matching_residual=residual,
                matched=residual <= MATCH_RTOL,
                assumptions=(),
            )
        )
    return out


def _unstable_part(d: DiscreteDesign) -> str:
    """ "" if Ad + Bd K and Phi are Schur (floats), else which one is not, with its radius."""
    for name, M in (("Ad + Bd K", d.closed_loop), ("I - Ld Bwd", d.Phi)):
        radius = spectral_radius(M)
        if not radius < 1.0:
            return f"spectral radius of {name} {radius:.4g} >= 1"
    return ""


def _refuse_unstable(designs: Sequence[DiscreteDesign], where: Sequence[str], h: float) -> None:
    """InputError when a sampled loop is not Schur at dt, naming the largest dt found to verify."""
    bad = [(k, why) for k, d in enumerate(designs) if (why := _unstable_part(d))]
    if not bad:
        return
    from .certificate import dt_found, largest_dt_all

    # found where every design verifies: one design's largest dt may fail at another
    best = largest_dt_all([d.design for d in designs], dt_max=h, limits=designs[0].limits)
    k, why = bad[0]
    at = f" at {where[k]}" if where[k] else ""
    raise InputError(
        f"dt = {h:g} s is too long: the sampled loop is unstable{at} ({why}); {dt_found(best)}"
    )


@overload
def discretize(
    design_or_schedule: Design, *, dt: float, method: str = ..., limits: Limits | None = ...
) -> DiscreteDesign: ...
@overload
def discretize(
    design_or_schedule: Schedule, *, dt: float, method: str = ..., limits: Limits | None = ...
) -> DiscreteSchedule: ...
@checked(dt=real)
def discretize(
    design_or_schedule: Design | Schedule,
    *,
    dt: float,
    method: str = "zoh",
    limits: Limits | None = None,
) -> DiscreteDesign | DiscreteSchedule:
    """The sampled observer (D3) and law of a design or a schedule, for the sampling period dt.

    Parameters
    ----------
    design_or_schedule : Design or Schedule
    dt : float
        Sampling period h [s]; u is held between samples (zero-order hold).
    method : {"zoh"}
        The only one: the exact discretisation of the plant under a held input.
    limits : Limits, optional
        Actuator limits the controller saturates its output to (:mod:`qfi_opt.limits`).

    Returns
    -------
    DiscreteDesign (for a Design) or DiscreteSchedule (for a Schedule).

    Raises
    ------
    InputError
        dt not positive, an unknown method, L Bwd singular, or a sampled loop that is not stable
        at this dt (the message gives the largest dt found to verify, by halving and bisection,
        at every grid point of a schedule).
    """
    from ..schedule import Schedule

    h = _check_dt(dt)
    if method != "zoh":
        raise InputError(f"method must be 'zoh' (zero-order hold of u); got {method!r}")
    if isinstance(design_or_schedule, Design):
        d = design_or_schedule
        lim = None if limits is None else limits.checked(d.plant.m)
        out = _discretize_design(d, h, lim)
        _refuse_unstable([out], [""], h)
        return out
    if isinstance(design_or_schedule, Schedule):
        s = design_or_schedule
        lim = None if limits is None else limits.checked(s.model.m)
        points = [_discretize_design(d, h, lim) for d in _grid_designs(s)]
        _refuse_unstable(points, [f"{s.parameter} = {v:g}" for v in s.grid], h)
        return DiscreteSchedule(schedule=s, dt=h, points=tuple(points), limits=lim)
    raise InputError(
        f"discretize needs a Design or a Schedule; got {type(design_or_schedule).__name__}"
    )
