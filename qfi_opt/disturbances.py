"""A small library of disturbances w(t), each with its alpha = sup_t ||dw/dt|| (Assumption 1).

Every disturbance evaluates on numbers, numpy arrays of times (returning (T, nw)) and CasADi
symbols (returning an (nw, 1) expression), so the same object drives the CasADi integrator and
the plots. All profiles share one time shape per disturbance, so ||dw/dt|| = ||amplitude|| |s'(t)|
and alpha is exact.

The crosswind of the paper's sec. 5.2 (F_w = 1/2 rho CF Ac v_w^2, w = F_w / (m v)) comes from
:func:`crosswind`, which evaluates the model's own ``crosswind`` function at the plant's parameters.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InputError

__all__ = [
    "Constant",
    "Disturbance",
    "Gust",
    "Ramp",
    "RateSamples",
    "Samples",
    "Sinusoid",
    "SmoothStep",
    "as_disturbance",
    "crosswind",
    "parse_disturbance",
]

Array = NDArray[np.float64]
_CASADI = (ca.SX, ca.MX)


def _is_symbolic(t: Any) -> bool:
    return isinstance(t, _CASADI)


def _vector(value: ArrayLike, name: str) -> Array:
    try:
        arr = np.atleast_1d(np.asarray(value, dtype=np.float64))
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a finite number or vector; got {value!r}") from None
    if arr.ndim != 1 or not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be a finite number or vector; got {value!r}")
    return arr


def _finite(value: float, name: str, *, positive: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number; got {value!r}") from None
    if not math.isfinite(v) or (positive and v <= 0):
        raise InputError(
            f"{name} must be {'positive and ' if positive else ''}finite; got {value!r}"
        )
    return v


@dataclass(frozen=True)
class Disturbance:
    """w(t) = amplitude * s(t) for a scalar time profile s; subclasses define s and sup |s'|."""

    amplitude: Array
    label: str = field(default="", kw_only=True)

    def __post_init__(self) -> None:
        object.__setattr__(self, "amplitude", _vector(self.amplitude, "amplitude"))

    @property
    def nw(self) -> int:
        return int(self.amplitude.size)

    def shape(self, t: Any, lib: Any) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError

    def max_rate(self) -> float:  # pragma: no cover - abstract
        raise NotImplementedError

    def max_shape(self) -> float:
        """sup_t |s(t)| of the time profile (1 unless a subclass says otherwise)."""
        return 1.0

    @property
    def peak(self) -> float:
        """sup_t ||w(t)|| (exact for the profile)."""
        return float(np.linalg.norm(self.amplitude)) * self.max_shape()

    @property
    def alpha(self) -> float:
        """sup_t ||dw/dt|| (exact for the profile)."""
        return float(np.linalg.norm(self.amplitude)) * self.max_rate()

    def __call__(self, t: Any) -> Any:
        if _is_symbolic(t):
            return ca.DM(self.amplitude) * self.shape(t, ca)
        tt = np.asarray(t, dtype=np.float64)
        s = np.asarray(self.shape(tt, np), dtype=np.float64)
        return s[..., None] * self.amplitude if tt.ndim else s * self.amplitude

    def describe(self) -> str:
        return self.label or type(self).__name__


def _clip(x: Any, lo: float, hi: float, lib: Any) -> Any:
    return lib.fmin(lib.fmax(x, lo), hi)


@dataclass(frozen=True)
class Constant(Disturbance):
    """w(t) = amplitude for all t >= 0; alpha = 0."""

    def shape(self, t: Any, lib: Any) -> Any:
        return 0.0 * t + 1.0

    def max_rate(self) -> float:
        return 0.0


@dataclass(frozen=True)
class SmoothStep(Disturbance):
    """A C^1 step from 0 to amplitude over [t0, t0 + rise]: s = 3 tau^2 - 2 tau^3; alpha = 1.5 |a| / rise."""

    t0: float = 0.0
    rise: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "t0", _finite(self.t0, "t0"))
        object.__setattr__(self, "rise", _finite(self.rise, "rise", positive=True))

    def shape(self, t: Any, lib: Any) -> Any:
        tau = _clip((t - self.t0) / self.rise, 0.0, 1.0, lib)
        return tau * tau * (3.0 - 2.0 * tau)

    def max_rate(self) -> float:
        return 1.5 / self.rise


@dataclass(frozen=True)
class Ramp(Disturbance):
    """w = amplitude * (t - t0) on [t0, t1], constant before and after; alpha = |amplitude|.

    ``amplitude`` is the slope (units of w per second); ``t1 = inf`` ramps forever.
    """

    t0: float = 0.0
    t1: float = math.inf

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "t0", _finite(self.t0, "t0"))
        if not float(self.t1) > self.t0:
            raise InputError(f"ramp end t1 = {self.t1} must be after its start t0 = {self.t0}")

    def shape(self, t: Any, lib: Any) -> Any:
        hi = self.t1 - self.t0 if math.isfinite(self.t1) else 1e300
        return _clip(t - self.t0, 0.0, hi, lib)

    def max_rate(self) -> float:
        return 1.0

    def max_shape(self) -> float:
        return self.t1 - self.t0 if math.isfinite(self.t1) else math.inf


@dataclass(frozen=True)
class Sinusoid(Disturbance):
    """w = amplitude * sin(omega t + phase) + offset_shape; alpha = |amplitude| omega."""

    omega: float = 1.0
    phase: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "omega", _finite(self.omega, "omega", positive=True))
        object.__setattr__(self, "phase", _finite(self.phase, "phase"))

    def shape(self, t: Any, lib: Any) -> Any:
        return lib.sin(self.omega * t + self.phase)

    def max_rate(self) -> float:
        return self.omega


@dataclass(frozen=True)
class Gust(Disturbance):
    """The 1-cosine gust: w = amplitude/2 (1 - cos(2 pi (t - t0)/duration)) on [t0, t0 + duration].

    alpha = |amplitude| pi / duration.
    """

    t0: float = 0.0
    duration: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "t0", _finite(self.t0, "t0"))
        object.__setattr__(self, "duration", _finite(self.duration, "duration", positive=True))

    def shape(self, t: Any, lib: Any) -> Any:
        tau = _clip((t - self.t0) / self.duration, 0.0, 1.0, lib)
        return 0.5 * (1.0 - lib.cos(2.0 * math.pi * tau))

    def max_rate(self) -> float:
        return math.pi / self.duration


@dataclass(frozen=True)
class Samples:
    """w given by samples on a time grid, linear in between and held outside; alpha = the largest slope."""

    t: Array
    values: Array
    label: str = field(default="samples", kw_only=True)

    def __post_init__(self) -> None:
        t = _vector(self.t, "sample times")
        vals = np.asarray(self.values, dtype=np.float64)
        if vals.ndim == 1:
            vals = vals[:, None]
        if vals.ndim != 2 or vals.shape[0] != t.size or t.size < 2:
            raise InputError(
                f"samples of w must have shape (T, nw) for T = {t.size} >= 2 times; got {vals.shape}"
            )
        if not np.all(np.isfinite(vals)):
            raise InputError("samples of w contain a non-finite value")
        if np.any(np.diff(t) <= 0):
            raise InputError("sample times must be strictly increasing")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "values", vals)

    @property
    def nw(self) -> int:
        return int(self.values.shape[1])

    @property
    def alpha(self) -> float:
        slopes = np.diff(self.values, axis=0) / np.diff(self.t)[:, None]
        return float(np.max(np.linalg.norm(slopes, axis=1)))

    def __call__(self, t: Any) -> Any:
        if _is_symbolic(t):
            tc = _clip(t, float(self.t[0]), float(self.t[-1]), ca)
            tg = ca.DM(self.t)
            return ca.vertcat(
                *[ca.pw_lin(tc, tg, ca.DM(self.values[:, j])) for j in range(self.nw)]
            )
        tt = np.asarray(t, dtype=np.float64)
        out = np.stack([np.interp(tt, self.t, self.values[:, j]) for j in range(self.nw)], axis=-1)
        return out

    def describe(self) -> str:
        return self.label


def _norm_up(r: Array) -> Array:
    """Upper bounds on the exact 2-norms of the rows of r: the float norm raised by a few ulps
    per entry (one entry: |r|, exact)."""
    if r.shape[-1] == 1:
        return np.abs(r[..., 0])
    return np.linalg.norm(r, axis=-1) * (1.0 + (r.shape[-1] + 2) * 2.0**-52)


@dataclass(frozen=True)
class RateSamples:
    """w given by its rate: dw/dt = r_k at the knots t_0 < ... < t_K, linear in between.

    w is the exact integral of that rate, w(t_0) = ``w0``: on [t_k, t_k+1] (h = t_k+1 - t_k,
    tau = t - t_k) w = W_k + r_k tau + (r_k+1 - r_k) tau^2 / (2 h), piecewise quadratic and
    continuously differentiable; before t_0 it is w0, after t_K it is held at W_K (rate 0).
    The knot values W_k are the running sums of the exact integrals (trapezoids) of each piece.

    ``alpha`` = max_k ||r_k||, rounded up: a bound on sup_t ||dw/dt||, because the norm is
    convex and the rate is linear between knots, so the sup over a piece is at one of its ends
    (for one channel it is max |r_k|, exact). The exact discretisation of
    :func:`qfi_opt.simulate_batch` (cubic Hermite from w and dw/dt at the output times) is
    exact for this w when the knots are output times.

    Parameters
    ----------
    t : (K + 1,) array
        Knot times, strictly increasing.
    rate : (K + 1, nw) array
        dw/dt at the knots.
    w0 : (nw,) array, optional
        w at t_0 (default 0).
    """

    t: Array
    rate: Array
    w0: Array | None = None
    label: str = field(default="rate samples", kw_only=True)

    def __post_init__(self) -> None:
        t = _vector(self.t, "knot times")
        r = np.asarray(self.rate, dtype=np.float64)
        if r.ndim == 1:
            r = r[:, None]
        if r.ndim != 2 or r.shape[0] != t.size or t.size < 2:
            raise InputError(
                f"rate samples must have shape (K, nw) for K = {t.size} >= 2 knots; got {r.shape}"
            )
        if not np.all(np.isfinite(r)):
            raise InputError("rate samples of w contain a non-finite value")
        if np.any(np.diff(t) <= 0):
            raise InputError("knot times must be strictly increasing")
        w0 = np.zeros(r.shape[1]) if self.w0 is None else _vector(self.w0, "w0")
        if w0.shape != (r.shape[1],):
            raise InputError(f"w0 must have {r.shape[1]} entries; got {w0.shape[0]}")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "rate", r)
        object.__setattr__(self, "w0", w0)

    @property
    def nw(self) -> int:
        return int(self.rate.shape[1])

    @property
    def alpha(self) -> float:
        return float(np.max(_norm_up(self.rate)))

    @property
    def knots(self) -> Array:
        """w at the knots, (K + 1, nw): w0 plus the running sums of the pieces' integrals."""
        h = np.diff(self.t)[:, None]
        steps = 0.5 * h * (self.rate[:-1] + self.rate[1:])
        assert self.w0 is not None
        return self.w0 + np.vstack([np.zeros((1, self.nw)), np.cumsum(steps, axis=0)])

    def _breaks(self) -> Array:
        """The pieces' breakpoints: the knots, the last one moved up by one ulp so that t_K
        belongs to the last piece (dw/dt(t_K) = r_K, as the knots say)."""
        out = self.t.copy()
        out[-1] = np.nextafter(out[-1], math.inf)
        return out

    def _pieces(self) -> tuple[Array, Array, Array, Array]:
        """Per piece (before t_0, the K pieces, after t_K): start time, w, rate, curvature c
        (w = W + r tau + c tau^2), each with K + 2 rows."""
        W, r, t = self.knots, self.rate, self.t
        c = 0.5 * (r[1:] - r[:-1]) / np.diff(t)[:, None]
        zero = np.zeros((1, self.nw))
        start = np.concatenate([t[:1], t[:-1], t[-1:]])
        return (
            start,
            np.vstack([W[:1], W[:-1], W[-1:]]),
            np.vstack([zero, r[:-1], zero]),
            np.vstack([zero, c, zero]),
        )

    def __call__(self, t: Any) -> Any:
        start, W, r, c = self._pieces()
        breaks = self._breaks()
        if _is_symbolic(t):
            tau = t - ca.pw_const(t, ca.DM(breaks), ca.DM(start))
            rows = []
            for j in range(self.nw):
                sel = [ca.pw_const(t, ca.DM(breaks), ca.DM(a[:, j])) for a in (W, r, c)]
                rows.append(sel[0] + tau * (sel[1] + tau * sel[2]))
            return ca.vertcat(*rows)
        tt = np.asarray(t, dtype=np.float64)
        k = np.searchsorted(breaks, tt, side="right")  # piece index: 0 before t_0, K+1 after
        tau = (tt - start[k])[..., None]
        return W[k] + tau * (r[k] + tau * c[k])

    def rate_at(self, t: ArrayLike) -> Array:
        """dw/dt at the times t, (T, nw): linear between knots, 0 outside [t_0, t_K]."""
        start, _, r, c = self._pieces()
        tt = np.asarray(t, dtype=np.float64)
        k = np.searchsorted(self._breaks(), tt, side="right")
        out: Array = r[k] + 2.0 * (tt - start[k])[..., None] * c[k]
        return out

    def describe(self) -> str:
        return self.label


@dataclass(frozen=True)
class Function_:
    """A user callable w(t); it must also accept a CasADi symbol. alpha is unknown (None)."""

    fun: Callable[[Any], Any]
    nw: int
    label: str = "callable"

    @property
    def alpha(self) -> float | None:
        return None

    def __call__(self, t: Any) -> Any:
        if _is_symbolic(t):
            val = self.fun(t)
            return ca.vertcat(*val) if isinstance(val, list | tuple) else ca.vertcat(val)
        tt = np.asarray(t, dtype=np.float64)
        if tt.ndim == 0:
            return np.atleast_1d(np.asarray(self.fun(float(tt)), dtype=np.float64))
        return np.stack(
            [np.atleast_1d(np.asarray(self.fun(float(s)), dtype=np.float64)) for s in tt]
        )

    def describe(self) -> str:
        return self.label


AnyDisturbance = Disturbance | Samples | RateSamples | Function_


def as_disturbance(w: Any, nw: int) -> AnyDisturbance:
    """Turn what a user passes as w into a disturbance of nw channels.

    Accepts a library disturbance, a number or vector (constant), a callable of t (which must
    work on a CasADi symbol too), or a pair (t, values) of samples.
    """
    if isinstance(w, Disturbance | Samples | RateSamples | Function_):
        out: AnyDisturbance = w
    elif callable(w):
        out = Function_(w, nw)
        try:
            val = ca.vertcat(out(ca.SX.sym("t")))
        except Exception as exc:
            raise InputError(
                f"the disturbance callable must accept a CasADi symbol: {exc}"
            ) from None
        if val.shape != (nw, 1):
            raise InputError(
                f"the disturbance callable returns {val.shape[0]} values; the plant has nw = {nw}"
            )
        # a callable built from math/numpy functions may "accept" a symbol and return nan
        # (float(symbol) is nan in CasADi): its symbolic value must equal its numeric one
        tsym = ca.SX.sym("t")
        sym_fun = ca.Function("w", [tsym], [ca.vertcat(out(tsym))])
        for s in (0.0, 1.0):
            try:
                num = np.ravel(out(s))
            except Exception as exc:
                raise InputError(f"the disturbance callable fails at t = {s:g}: {exc}") from None
            sym = np.ravel(np.array(sym_fun(s), dtype=np.float64))
            if not (np.all(np.isfinite(sym)) and np.allclose(sym, num, rtol=1e-9, atol=1e-12)):
                raise InputError(
                    f"the disturbance callable gives {sym.tolist()} on a CasADi symbol but "
                    f"{num.tolist()} on the number t = {s:g}; write it with casadi functions "
                    f"(ca.sin, ca.if_else, ...), not math or numpy ones"
                )
    elif isinstance(w, tuple) and len(w) == 2:
        out = Samples(np.asarray(w[0]), np.asarray(w[1]))
    else:
        try:
            out = Constant(_vector(w, "w"), label=f"constant {w}")
        except InputError:
            raise InputError(
                "w must be a number, a vector, a callable of t, a pair (times, samples) or a "
                f"qfi_opt.disturbances object; got {type(w).__name__}"
            ) from None
    if out.nw != nw:
        raise InputError(f"the disturbance has {out.nw} channels; the plant has nw = {nw}")
    return out


def crosswind(
    plant: Any, v_w: float, *, rise: float = 0.0, t0: float = 0.0, gust: float | None = None
) -> Disturbance:
    """The crosswind of the paper's sec. 5.2 for a plant of a model with a ``crosswind`` function.

    The wind of speed ``v_w`` [m/s] gives w = F_w / (m v), F_w = 1/2 rho CF Ac v_w^2 at the plant's
    parameters. By default it blows from t = 0 on (alpha = 0: the observer starts from
    w_hat(0) = 0, so e(0) = -w); ``rise > 0`` makes it a smooth step starting at t0; ``gust`` (a
    duration in s) makes it a 1-cosine gust of that length starting at t0.
    """
    model = getattr(plant, "model", None)
    fun = getattr(getattr(model, "module", None), "crosswind", None)
    if model is None or fun is None:
        raise InputError(
            "the crosswind disturbance needs a model with a crosswind(v_w, p) function (e.g. four_wheel_steering)"
        )
    v_w = _finite(v_w, "wind speed v_w")
    rise = _finite(rise, "rise")
    if rise < 0:
        raise InputError(f"crosswind rise time must be >= 0; got {rise:g}")
    if gust is None and rise == 0 and _finite(t0, "t0") != 0:
        raise InputError(
            "a crosswind that starts at t0 > 0 needs rise > 0 or a gust duration (a sudden "
            "step has no finite alpha); e.g. crosswind:vw=10,t0=1,rise=0.5"
        )
    params = model.module.Parameters(**plant.parameters)
    amp = np.atleast_1d(np.asarray(fun(v_w, params), dtype=np.float64))
    label = f"crosswind {v_w:g} m/s"
    if gust is not None:
        return Gust(amp, t0=t0, duration=gust, label=label + f", 1-cos gust {gust:g} s")
    if rise > 0:
        return SmoothStep(amp, t0=t0, rise=rise, label=label + f", rise {rise:g} s")
    return Constant(amp, label=label)


def _settings(spec: str, rest: str) -> dict[str, float]:
    """The NAME=NUMBER settings of a disturbance spec (one bare number is the amplitude); a
    setting given twice or several amplitudes are refused, not guessed."""
    args: dict[str, float] = {}
    positional: list[float] = []
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, sep, val = item.partition("=")
        name = key.strip().lower()
        try:
            number = float(val if sep else key)
        except ValueError:
            raise InputError(f"disturbance {spec!r}: {item!r} is not NAME=NUMBER") from None
        if sep and name in args:
            raise InputError(f"disturbance {spec!r} gives {name} twice; give each setting once")
        if sep:
            args[name] = number
        else:
            positional.append(number)
    if len(positional) > 1 or (positional and "amp" in args):
        raise InputError(
            f"disturbance {spec!r} gives the amplitude {len(positional) + ('amp' in args)} "
            f"times; give one number (e.g. constant:1) or NAME=NUMBER settings"
        )
    if positional:
        args["amp"] = positional[0]
    return args


def parse_disturbance(spec: str, plant: Any) -> AnyDisturbance:
    """Parse a command-line disturbance, e.g. ``constant:5``, ``step:amp=1,t0=1,rise=0.5``,
    ``ramp:slope=0.1``, ``sin:amp=1,omega=2``, ``gust:amp=1,t0=1,duration=2``,
    ``crosswind:vw=10[,rise=1][,gust=2][,t0=0]`` or ``samples:FILE.csv`` (columns t, w1, ...).
    """
    kind, _, rest = spec.partition(":")
    kind = kind.strip().lower()
    nw = int(plant.nw)
    if kind == "samples":
        try:
            data = np.loadtxt(rest, delimiter=",", ndmin=2, comments="#")
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read disturbance samples from {rest!r}: {exc}") from None
        if data.shape[1] != nw + 1:
            raise InputError(
                f"sample file {rest!r} needs {nw + 1} columns (t, w1..w{nw}); got {data.shape[1]}"
            )
        return Samples(data[:, 0], data[:, 1:], label=f"samples {rest}")
    args = _settings(spec, rest)

    def take(*allowed: str) -> dict[str, float]:
        unknown = sorted(set(args) - set(allowed))
        if unknown:
            raise InputError(
                f"disturbance {kind!r} does not take {', '.join(unknown)}; it takes {', '.join(allowed)}"
            )
        return args

    amp = np.full(nw, args.get("amp", 1.0))
    if kind == "constant":
        take("amp")
        return Constant(amp, label=f"constant {amp[0]:g}")
    if kind == "step":
        a = take("amp", "t0", "rise")
        return SmoothStep(
            amp, t0=a.get("t0", 0.0), rise=a.get("rise", 1.0), label=f"smooth step {amp[0]:g}"
        )
    if kind == "ramp":
        a = take("slope", "t0", "t1", "amp")
        slope = np.full(nw, a.get("slope", a.get("amp", 1.0)))
        return Ramp(
            slope, t0=a.get("t0", 0.0), t1=a.get("t1", math.inf), label=f"ramp {slope[0]:g}/s"
        )
    if kind in ("sin", "sinusoid"):
        a = take("amp", "omega", "phase")
        return Sinusoid(
            amp, omega=a.get("omega", 1.0), phase=a.get("phase", 0.0), label=f"sinusoid {amp[0]:g}"
        )
    if kind == "gust":
        a = take("amp", "t0", "duration")
        return Gust(
            amp,
            t0=a.get("t0", 0.0),
            duration=a.get("duration", 1.0),
            label=f"1-cos gust {amp[0]:g}",
        )
    if kind == "crosswind":
        a = take("vw", "rise", "t0", "gust")
        if "vw" not in a:
            raise InputError("disturbance 'crosswind' needs the wind speed: crosswind:vw=10")
        return crosswind(
            plant, a["vw"], rise=a.get("rise", 0.0), t0=a.get("t0", 0.0), gust=a.get("gust")
        )
    raise InputError(
        f"unknown disturbance kind {kind!r}; use constant, step, ramp, sin, gust, crosswind or samples"
    )
