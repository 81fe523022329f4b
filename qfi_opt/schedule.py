"""Gain scheduling across a parameter (the vehicle's speed): certified between grid points.

:func:`schedule` designs and certifies the QFI law at every grid point in bulk (A, B, Bw in one
CasADi call, LQR by one batched Riccati computation, the LMIs as one block-diagonal Clarabel
problem each, every answer re-verified). :meth:`Schedule.gains_at` gives the gains to deploy at
any value in the range:

* K and L linearly interpolated in the parameter between neighbouring grid points;
* Kw evaluated exactly from the plant at that value, Kw(v) = -B(v)^+ Bw(v), so that
  B(v) Kw(v) + Bw(v) = 0 at every speed.

**Between grid points.** For every grid interval the schedule proves that A(v) + B(v) K(v) and
-L(v) Bw(v) are Hurwitz for *every* v in it, with the gains ``gains_at`` returns, and gives the
Theorem 1 bound and the state bound valid on the whole interval. The matrices are enclosed over
the interval by interval arithmetic on the model's own CasADi expressions (mean-value form, see
:mod:`qfi_opt.interval`); a Lyapunov matrix (from the neighbouring grid points' certificates, or
the Lyapunov equation at the interval's centre) is then verified against the whole enclosure with
the rigorous checks of :mod:`qfi_opt.verify`. An interval that fails is bisected, up to
``depth`` times; one that still fails is reported as not certified, with the reason. The matching
condition B(v) Kw(v) + Bw(v) = 0, on which the state bounds and the time-varying certificate
rest, is re-checked at sampled values inside every interval; an interval where it fails is
reported as not certified too.

**Time-varying speed.** A common quadratic Lyapunov function V = z'Pz of the closed loop (15),
z = [x; e], verified on every interval's enclosure, proves exponential stability and the
ultimate bounds ||x||, ||e|| <= alpha M_z / |beta_z| for any speed trajectory v(t) in the range:
arbitrarily fast when the observer uses the rate correction -dL/dt x (the scheduled
simulation does; dL/dt = L'(v) dv/dt with v and dv/dt measured) or a constant L, and for
|dv/dt| <= ``rate_bound`` otherwise, the term L'(v) dv/dt x of the error dynamics being enclosed.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import lmi
from .certify import (
    Certificate,
    CertificateArrays,
    DecayBounds,
    certify_arrays,
    ellipsoid_bounds,
    lyapunov_many,
    verify_decay,
)
from .design import Design, check_weight, lqr_many
from .errors import AssumptionError, InputError
from .interval import IntervalFunction, to_enclosure
from .plant import MATCH_RTOL, AssumptionCheck, LinearPlant, check_stabilizable
from .symbolic import SymbolicPlant
from .verify import Enclosure, exact, norm2_upper

__all__ = ["IntervalCertificate", "Schedule", "TimeVaryingCertificate", "schedule"]

Array = NDArray[np.float64]

_U = 2.0**-53


@dataclass(frozen=True)
class IntervalCertificate:
    """What is proven for every frozen v in [lo, hi] with the interpolated gains.

    ``error_gain`` = max M / |beta| of -L(v) Bw(v) over the interval's pieces (the Theorem 1 bound
    per unit alpha); ``state_gain`` the state bound per unit alpha (on each piece the smaller of
    the cascade and the invariant ellipsoid of (15) verified on the piece's enclosure); ``beta``/``beta0`` the
    worst certified decay rates of -L Bw and A + B K; ``pieces`` how many sub-intervals the proof
    needed. ``matching`` says how B(v) Kw(v) + Bw(v) = 0 is known on the interval: "proven"
    (Bw(v) in the range of B(v) at every v of it, see ``_matching_proven``), or "sampled" (the
    residual is below MATCH_RTOL at MATCH_SAMPLES values: a check, not a proof; then
    ``state_gain`` is inf while the stability proof stands).
    """

    lo: float
    hi: float
    verified: bool
    pieces: int
    beta: float
    beta0: float
    error_gain: float
    state_gain: float
    reason: str = ""
    matching: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class TimeVaryingCertificate:
    """A common Lyapunov function V = z'Pz of (15), z = [x; e], for every v(t) in the range.

    Valid for any speed trajectory when ``rate_bound`` is None (rate-corrected or constant
    observer), else for |dv/dt| <= rate_bound. ||z(t)|| <= M e^{beta t} ||z(0)|| +
    alpha M / |beta| (1 - e^{beta t}); ``bound_gain`` = M / |beta|.
    """

    verified: bool
    M: float
    beta: float
    P: Array
    rate_bound: float | None
    observer: str
    reason: str = ""

    @property
    def bound_gain(self) -> float:
        return self.M / abs(self.beta) if self.verified and self.beta < 0 else math.inf

    def as_dict(self) -> dict[str, Any]:
        return {
            "verified": self.verified,
            "M": self.M,
            "beta": self.beta,
            "P": self.P.tolist(),
            "rate_bound": self.rate_bound,
            "observer": self.observer,
            "bound_gain": self.bound_gain,
            "reason": self.reason,
        }


@dataclass(frozen=True, eq=False)
class Schedule:
    """The QFI law designed and certified over a grid of one parameter.

    Per-point arrays have the grid's length N first: ``K`` (N, m, n), ``Kw`` (N, m, nw), ``L``
    (N, nw, n), ``M``, ``beta``, ``error_bound``, ``state_bound``, ``verified`` (N,).
    ``error_gain`` and ``state_gain`` are the bounds per unit alpha (M / |beta| and the state
    bound at alpha = 1); ``error_bound`` = alpha * error_gain (nan when alpha was not given).
    """

    model: SymbolicPlant
    parameter: str
    grid: Array
    A: Array
    B: Array
    Bw: Array
    K: Array
    Kw: Array
    L: Array
    Q: Array
    R: Array
    alpha: float | None
    observer: str
    points: CertificateArrays
    intervals: tuple[IntervalCertificate, ...]
    time_varying: TimeVaryingCertificate | None
    assumptions: tuple[AssumptionCheck, ...] = field(default=())

    # --- per-point figures -----------------------------------------------------------------
    @property
    def M(self) -> Array:
        return self.points.observer.M

    @property
    def beta(self) -> Array:
        return self.points.observer.beta

    @property
    def error_gain(self) -> Array:
        return self.points.error_gain

    @property
    def state_gain(self) -> Array:
        return self.points.state_gain

    @property
    def error_bound(self) -> Array:
        return self.points.error_gain * (math.nan if self.alpha is None else self.alpha)

    @property
    def state_bound(self) -> Array:
        return self.points.state_gain * (math.nan if self.alpha is None else self.alpha)

    @property
    def verified(self) -> NDArray[np.bool_]:
        return self.points.verified

    # --- the whole range --------------------------------------------------------------------
    @property
    def certified(self) -> bool:
        """True only when every grid point and every interval between them is proven."""
        return bool(self.points.verified.all()) and all(c.verified for c in self.intervals)

    @property
    def interval_error_gain(self) -> float:
        """The Theorem 1 bound per unit alpha valid at every v in the range (inf if not proven)."""
        if not self.certified:
            return math.inf
        return max(float(self.points.error_gain.max()), max(c.error_gain for c in self.intervals))

    @property
    def interval_state_gain(self) -> float:
        if not self.certified:
            return math.inf
        return max(float(self.points.state_gain.max()), max(c.state_gain for c in self.intervals))

    def why_not(self) -> str:
        """Why the range is not certified ("" when it is)."""
        bad = [
            f"{self.parameter} = {v:g}"
            for v, ok in zip(self.grid, self.points.verified, strict=True)
            if not ok
        ]
        out = []
        if bad:
            out.append(
                "grid points not verified: " + ", ".join(bad[:5]) + (" ..." if len(bad) > 5 else "")
            )
        for c in self.intervals:
            if not c.verified:
                out.append(f"[{c.lo:g}, {c.hi:g}]: {c.reason}")
        return "; ".join(out)

    # --- deployment -----------------------------------------------------------------------
    def _locate(self, v: ArrayLike) -> tuple[Array, NDArray[np.intp], Array]:
        vv = np.atleast_1d(np.asarray(v, dtype=np.float64))
        lo, hi = float(self.grid[0]), float(self.grid[-1])
        if not np.all(np.isfinite(vv)) or np.any(vv < lo) or np.any(vv > hi):
            bad = vv[~(np.isfinite(vv) & (vv >= lo) & (vv <= hi))][0]
            raise InputError(
                f"{self.parameter} = {bad:g} is outside the scheduled range [{lo:g}, {hi:g}]; "
                f"schedule over a wider grid"
            )
        i = np.clip(np.searchsorted(self.grid, vv, side="right") - 1, 0, self.grid.size - 2)
        s = (vv - self.grid[i]) / (self.grid[i + 1] - self.grid[i])
        return vv, i, s

    def gains_at(self, v: ArrayLike) -> tuple[Array, Array, Array]:
        """K, Kw, L to deploy at v (a number, or a 1-D array for stacked gains).

        K and L: linear interpolation in v between the neighbouring grid points; Kw: exact,
        -B(v)^+ Bw(v) from the model at v.
        """
        vv, i, s = self._locate(v)
        K = self.K[i] + s[:, None, None] * (self.K[i + 1] - self.K[i])
        L = self.L[i] + s[:, None, None] * (self.L[i + 1] - self.L[i])
        _, B, Bw = self.model.linearize_many(**{self.parameter: vv})
        Kw = -np.linalg.pinv(B) @ Bw
        if np.ndim(v) == 0:
            return K[0], Kw[0], L[0]
        return K, Kw, L

    def plant_at(self, v: float) -> LinearPlant:
        return self.model.linearize(**{self.parameter: float(v)})

    def design_at(self, v: float) -> Design:
        """The Design deployed at one value of the parameter (for simulation and checks)."""
        from .plant import matching_gain

        plant = self.plant_at(v)
        K, Kw, L = self.gains_at(float(v))
        _, residual = matching_gain(plant)
        return Design(
            plant=plant,
            K=K,
            Kw=Kw,
            L=L,
            Q=self.Q,
            R=self.R,
            P=None,
            K_method="scheduled",
            L_method="scheduled",
            state_decay=None,
            observer_decay=None,
            matching_residual=residual,
            matched=residual <= MATCH_RTOL,
            assumptions=(),
        )

    def certificate_at(self, k: int, alpha: float) -> Certificate:
        """The pointwise certificate at grid point k as a Certificate for ``alpha``.

        The schedule's own (M, beta) and bounds per unit alpha (no new proof): the Theorem 1 and
        state bounds scale linearly in alpha.
        """
        pts = self.points
        ell_gain = float(pts.ellipsoid.gain[k])
        finite_ell = math.isfinite(ell_gain)
        bounds = {"cascade": float(pts.cascade_gain[k]) * alpha, "ellipsoid": ell_gain * alpha}
        if math.isfinite(float(pts.state_l1_gain[k])):
            bounds["l1"] = float(pts.state_l1_gain[k]) * alpha
        l1_error = float(pts.error_l1_gain[k])
        return Certificate(
            design=self.design_at(float(self.grid[k])),
            alpha=alpha,
            M=float(pts.observer.M[k]),
            beta=float(pts.observer.beta[k]),
            error_bound=float(pts.error_gain[k]) * alpha,
            state_bound=min(bounds.values()),
            state_bounds=bounds,
            observer=pts.observer.at(k),
            closed_loop=pts.closed_loop.at(k),
            ellipsoid_Q=pts.ellipsoid.Q[k] if finite_ell else None,
            ellipsoid_rate=float(pts.ellipsoid.rate[k]) if finite_ell else None,
            w_max=None,
            BKw_norm=float(pts.BKw_norm[k]),
            residual_gain=float(pts.mismatch_gain[k]),
            error_bound_l1=l1_error * alpha if math.isfinite(l1_error) else None,
            verified=bool(pts.verified[k]),
        )

    def table(self) -> list[dict[str, Any]]:
        """One row per grid point (plain data)."""
        rows = []
        pts = self.points
        for k, v in enumerate(self.grid):
            AK = self.A[k] + self.B[k] @ self.K[k]
            F = -self.L[k] @ self.Bw[k]
            rows.append(
                {
                    "v": float(v),
                    "K": self.K[k].tolist(),
                    "Kw": self.Kw[k].tolist(),
                    "L": self.L[k].tolist(),
                    "eig_A_BK": [[float(z.real), float(z.imag)] for z in np.linalg.eigvals(AK)],
                    "eig_minus_L_Bw": [
                        [float(z.real), float(z.imag)] for z in np.linalg.eigvals(F)
                    ],
                    "M": float(pts.observer.M[k]),
                    "beta": float(pts.observer.beta[k]),
                    "M0": float(pts.closed_loop.M[k]),
                    "beta0": float(pts.closed_loop.beta[k]),
                    "error_bound": float(self.error_bound[k]),
                    "state_bound": float(self.state_bound[k]),
                    "error_gain": float(pts.error_gain[k]),
                    "state_gain": float(pts.state_gain[k]),
                    "margin_observer": float(pts.observer.margin[k]),
                    "margin_closed_loop": float(pts.closed_loop.margin[k]),
                    "residual_gain": float(pts.mismatch_gain[k]),
                    "verified": bool(pts.verified[k]),
                }
            )
        return rows


# --- enclosures of the plant and the gains over intervals -----------------------------------------
@dataclass(frozen=True, eq=False)
class _PlantIntervals:
    """A(v), B(v), Bw(v) and their derivatives in v, as interval functions of v."""

    n: int
    m: int
    nw: int
    value: IntervalFunction
    derivative: IntervalFunction

    @staticmethod
    def build(model: SymbolicPlant, parameter: str) -> _PlantIntervals:
        v = ca.SX.sym(parameter)
        values = model.values
        pv = ca.vertcat(
            *[v if p.name == parameter else ca.SX(values[p.name]) for p in model.parameter_info]
        )
        _, A, B, Bw = model.jacobians(pv)
        out = ca.densify(ca.vertcat(ca.vec(A), ca.vec(B), ca.vec(Bw)))
        value = IntervalFunction(ca.Function("abw_v", [v], [out]))
        derivative = IntervalFunction(ca.Function("dabw_v", [v], [ca.densify(ca.jacobian(out, v))]))
        return _PlantIntervals(model.n, model.m, model.nw, value, derivative)

    def _split(self, lo: Array, hi: Array) -> tuple[Enclosure, Enclosure, Enclosure]:
        n, m, nw = self.n, self.m, self.nw
        enc = to_enclosure(lo, hi)
        K = lo.shape[0]

        def take(a: int, b: int, cols: int) -> Enclosure:
            return Enclosure(
                enc.mid[:, a:b].reshape(K, cols, n).transpose(0, 2, 1),
                enc.rad[:, a:b].reshape(K, cols, n).transpose(0, 2, 1),
            )

        return (
            take(0, n * n, n),
            take(n * n, n * n + n * m, m),
            take(n * n + n * m, n * (n + m + nw), nw),
        )

    def at_points(self, c: Array) -> tuple[Enclosure, Enclosure, Enclosure]:
        lo, hi = self.value.natural(c, c)[0]
        return self._split(lo, hi)

    def derivatives(self, lo: Array, hi: Array) -> tuple[Enclosure, Enclosure, Enclosure]:
        dlo, dhi = self.derivative.natural(lo, hi)[0]
        return self._split(dlo, dhi)

    def natural(self, lo: Array, hi: Array) -> tuple[Enclosure, Enclosure, Enclosure]:
        """A, B, Bw over each [lo, hi] by the natural extension (valid even across jumps)."""
        vlo, vhi = self.value.natural(lo, hi)[0]
        return self._split(vlo, vhi)

    def may_jump(self, lo: Array, hi: Array) -> NDArray[np.bool_]:
        """True where A, B or Bw may be discontinuous on [lo, hi] (see IntervalFunction.may_jump):
        there the mean-value form is invalid and the natural extension is used instead."""
        return self.value.may_jump(lo, hi)


def _radius(lo: Array, hi: Array, c: Array) -> Array:
    """An upper bound on |v - c| for every v in [lo, hi].

    Not (hi - lo) / 2: c = fl((lo + hi) / 2) is rounded (by up to u |c|, far more than the
    interval's half width times u when the interval is narrow), so the distance to the farther
    end is taken, rounded up.
    """
    return np.maximum(hi - c, c - lo) * (1 + 4 * _U)


def _where(mask: NDArray[np.bool_], a: Enclosure, b: Enclosure) -> Enclosure:
    """a on the stack's entries where mask holds, else b."""
    m = mask[:, None, None]
    return Enclosure(np.where(m, a.mid, b.mid), np.where(m, a.rad, b.rad))


def _widen(center: Enclosure, slope: Enclosure, r: Array) -> Enclosure:
    """center + slope * [-r, r] (the mean-value form), rounded outward."""
    rr = r[:, None, None]
    extra = (np.abs(slope.mid) + slope.rad) * rr
    return Enclosure(center.mid, (center.rad + extra) * (1 + 4 * _U) + 1e-300)


def _gain_enclosure(
    G0: Array, G1: Array, lo: Array, hi: Array, v0: Array, v1: Array
) -> tuple[Enclosure, Enclosure, Array]:
    """The linearly interpolated gain over [lo, hi] within [v0, v1]: at the centre, its slope, and r."""
    c = 0.5 * (lo + hi)
    r = _radius(lo, hi, c)
    h = v1 - v0
    slope = (G1 - G0) / h[:, None, None]
    Gc = G0 + ((c - v0) / h)[:, None, None] * (G1 - G0)
    # rounding of the deployed interpolation K_i + s (K_i+1 - K_i), s = (v - v_i) / h
    rad = 8 * _U * (np.abs(G0) + np.abs(G1)) + 1e-300
    return Enclosure(Gc, rad), Enclosure(slope, 8 * _U * np.abs(slope) + 1e-300), r


@dataclass(frozen=True)
class _Pieces:
    """Sub-intervals [lo, hi] of grid intervals ``seg`` and the enclosures over them."""

    seg: NDArray[np.intp]
    lo: Array
    hi: Array
    AK: Enclosure
    F: Enclosure
    Bw: Enclosure
    dL: Enclosure


def _enclose(
    pi: _PlantIntervals, s: Schedule | _Draft, seg: NDArray[np.intp], lo: Array, hi: Array
) -> _Pieces:
    grid = s.grid
    v0, v1 = grid[seg], grid[seg + 1]
    c = 0.5 * (lo + hi)
    Ac, Bc, Bwc = pi.at_points(c)
    dA, dB, dBw = pi.derivatives(lo, hi)
    Kc, dK, r = _gain_enclosure(s.K[seg], s.K[seg + 1], lo, hi, v0, v1)
    Lc, dL, _ = _gain_enclosure(s.L[seg], s.L[seg + 1], lo, hi, v0, v1)
    K_S = _widen(Kc, dK, r)
    L_S = _widen(Lc, dL, r)
    B_S = _widen(Bc, dB, r)
    Bw_S = _widen(Bwc, dBw, r)
    AKc = Ac + Bc @ Kc
    dAK = dA + dB @ K_S + B_S @ dK
    AK = _widen(AKc, dAK, r)
    Fc = -(Lc @ Bwc)
    dF = -(dL @ Bw_S + L_S @ dBw)
    F = _widen(Fc, dF, r)
    jump = pi.may_jump(lo, hi)
    if jump.any():  # the mean-value form does not hold across a jump: natural extensions there
        An, Bn, Bwn = pi.natural(lo, hi)
        AK = _where(jump, An + Bn @ K_S, AK)
        F = _where(jump, -(L_S @ Bwn), F)
        Bw_S = _where(jump, Bwn, Bw_S)
    return _Pieces(seg, lo, hi, AK, F, Bw_S, dL)


def _lyapunov_candidates(M: Array) -> Array:
    """P with M'P + PM = -I at each matrix of the stack (a candidate Lyapunov matrix)."""
    P = lyapunov_many(M)
    P[~np.isfinite(P).all(axis=(1, 2))] = np.eye(M.shape[1])
    return P


def _best(F: Enclosure, candidates: list[Array]) -> DecayBounds:
    """The verified candidate with the smallest M / |beta| for each matrix of the stack."""
    best: DecayBounds | None = None
    for P in candidates:
        cand = verify_decay(F, P)
        best = cand if best is None else best.better(cand)
    assert best is not None
    return best


def _certify_intervals(
    pi: _PlantIntervals, s: _Draft, depth: int
) -> tuple[list[IntervalCertificate], _Pieces | None]:
    N = s.grid.size
    seg = np.arange(N - 1)
    lo, hi = s.grid[:-1].copy(), s.grid[1:].copy()
    results: dict[int, list[tuple[float, float, float, float]]] = {i: [] for i in range(N - 1)}
    failed: dict[int, str] = {}
    done: list[_Pieces] = []
    n_pieces = np.zeros(N - 1, dtype=int)
    for level in range(depth + 1):
        if seg.size == 0:
            break
        P = _enclose(pi, s, seg, lo, hi)
        obs = _best(
            P.F,
            [
                np.broadcast_to(np.eye(s.nw), P.F.mid.shape).copy(),
                s.points.observer.P[seg],
                s.points.observer.P[seg + 1],
                _lyapunov_candidates(P.F.mid),
            ],
        )
        cl = _best(
            P.AK,
            [
                s.points.closed_loop.P[seg],
                s.points.closed_loop.P[seg + 1],
                _lyapunov_candidates(P.AK.mid),
            ],
        )
        nbw = norm2_upper(P.Bw) * (1.0 + MATCH_RTOL)
        ok = obs.verified & cl.verified
        # the invariant ellipsoid of (15) over each verified piece (usually much tighter than
        # the cascade); verified against the piece's whole enclosure
        ell = np.full(ok.size, np.inf)
        if ok.any():
            okp = _Pieces(
                P.seg[ok],
                P.lo[ok],
                P.hi[ok],
                _take(P.AK, ok),
                _take(P.F, ok),
                _take(P.Bw, ok),
                _take(P.dL, ok),
            )
            # at the rate that was best at the grid point on the left (no search per piece)
            rate = s.points.ellipsoid.rate[okp.seg]
            rate = np.where(np.isfinite(rate), rate, s.points.ellipsoid.rate[okp.seg + 1])
            ell[ok] = ellipsoid_bounds(_closed_loop_enclosure(okp, 0.0), s.n, lam=rate).gain
        for k in np.flatnonzero(ok):
            i = int(seg[k])
            eg = float(obs.M[k] / abs(obs.beta[k]))
            sg = min(float(cl.M[k] * nbw[k] / abs(cl.beta[k])) * eg, float(ell[k]))
            results[i].append((float(obs.beta[k]), float(cl.beta[k]), eg, sg))
            n_pieces[i] += 1
        done.append(
            _Pieces(
                P.seg[ok],
                P.lo[ok],
                P.hi[ok],
                _take(P.AK, ok),
                _take(P.F, ok),
                _take(P.Bw, ok),
                _take(P.dL, ok),
            )
        )
        bad = ~ok
        if level == depth:
            for k in np.flatnonzero(bad):
                why = "-L Bw" if not obs.verified[k] else "A + B K"
                failed.setdefault(
                    int(seg[k]),
                    f"no Lyapunov matrix proves {why} Hurwitz on "
                    f"[{lo[k]:.6g}, {hi[k]:.6g}] after {depth} bisections",
                )
            break
        mid = 0.5 * (lo[bad] + hi[bad])
        seg = np.repeat(seg[bad], 2)
        lo, hi = np.column_stack([lo[bad], mid]).ravel(), np.column_stack([mid, hi[bad]]).ravel()
    out = []
    for i in range(N - 1):
        res = results[i]
        if i in failed or not res:
            out.append(
                IntervalCertificate(
                    float(s.grid[i]),
                    float(s.grid[i + 1]),
                    False,
                    int(n_pieces[i]),
                    math.nan,
                    math.nan,
                    math.inf,
                    math.inf,
                    failed.get(i, "not proven"),
                )
            )
            continue
        arr = np.array(res)
        out.append(
            IntervalCertificate(
                float(s.grid[i]),
                float(s.grid[i + 1]),
                True,
                len(res),
                float(arr[:, 0].max()),
                float(arr[:, 1].max()),
                float(arr[:, 2].max()),
                float(arr[:, 3].max()),
            )
        )
    pieces = _concat(done) if done else None
    return out, pieces


def _take(e: Enclosure, mask: NDArray[np.bool_]) -> Enclosure:
    return Enclosure(e.mid[mask], e.rad[mask])


def _concat(parts: list[_Pieces]) -> _Pieces:
    def cat(name: str) -> Enclosure:
        encs = [getattr(p, name) for p in parts]
        return Enclosure(
            np.concatenate([e.mid for e in encs]), np.concatenate([e.rad for e in encs])
        )

    return _Pieces(
        np.concatenate([p.seg for p in parts]),
        np.concatenate([p.lo for p in parts]),
        np.concatenate([p.hi for p in parts]),
        cat("AK"),
        cat("F"),
        cat("Bw"),
        cat("dL"),
    )


def _closed_loop_enclosure(p: _Pieces, rate: float) -> Enclosure:
    """[[A + B K, B Kw], [L' dv/dt, -L Bw]] over each piece, with B Kw = -Bw and |dv/dt| <= rate."""
    K = p.AK.mid.shape[0]
    n, nw = p.AK.mid.shape[1], p.F.mid.shape[1]
    mid = np.zeros((K, n + nw, n + nw))
    rad = np.zeros_like(mid)
    mid[:, :n, :n], rad[:, :n, :n] = p.AK.mid, p.AK.rad
    # B Kw = -Bw + r with ||r|| <= MATCH_RTOL ||Bw|| (the residual test): every entry of r is
    # within MATCH_RTOL ||Bw||, also where Bw has a zero entry (an elementwise-relative allowance
    # missed the float pinv's residual there, ~1e-16)
    nbw = norm2_upper(p.Bw)[:, None, None]
    mid[:, :n, n:], rad[:, :n, n:] = (
        -p.Bw.mid,
        (p.Bw.rad + MATCH_RTOL * nbw) * (1 + 4 * _U),
    )
    mid[:, n:, n:], rad[:, n:, n:] = p.F.mid, p.F.rad
    rad[:, n:, :n] = rate * (np.abs(p.dL.mid) + p.dL.rad) * (1 + 4 * _U)
    return Enclosure(mid, rad)


#: Rounds of refinement of the time-varying certificate: pieces where the common P fails are
#: bisected (tighter enclosures) and their centres added to the LMI's vertices.
TV_ROUNDS = 4
#: Pieces whose centres are the common-Lyapunov LMI's first vertices (more are added where the
#: candidate fails).
TV_VERTICES = 12


def _vertices(Z: Enclosure, idx: NDArray[np.intp], n: int, nw: int, rate: float) -> list[Array]:
    """The closed-loop matrices at the pieces' centres (and at dv/dt = +-rate)."""
    mats = [Z.mid[k] for k in idx]
    if rate > 0:
        mats += [Z.mid[k] + np.pad(Z.rad[k][n:, :n], ((n, 0), (0, nw))) for k in idx]
        mats += [Z.mid[k] - np.pad(Z.rad[k][n:, :n], ((n, 0), (0, nw))) for k in idx]
    return mats


def _split_pieces(pi: _PlantIntervals, s: _Draft, p: _Pieces, bad: NDArray[np.bool_]) -> _Pieces:
    """The pieces with the ``bad`` ones bisected (their enclosures recomputed)."""
    mid = 0.5 * (p.lo[bad] + p.hi[bad])
    seg = np.repeat(p.seg[bad], 2)
    lo = np.column_stack([p.lo[bad], mid]).ravel()
    hi = np.column_stack([mid, p.hi[bad]]).ravel()
    keep = ~bad
    kept = _Pieces(
        p.seg[keep],
        p.lo[keep],
        p.hi[keep],
        _take(p.AK, keep),
        _take(p.F, keep),
        _take(p.Bw, keep),
        _take(p.dL, keep),
    )
    return _concat([kept, _enclose(pi, s, seg, lo, hi)])


def _time_varying(
    pi: _PlantIntervals, s: _Draft, pieces: _Pieces | None, rate_bound: float | None
) -> TimeVaryingCertificate:
    """One P for the closed loop (15) at every v (and dv/dt) in the range, verified on every
    piece's enclosure; where it fails the pieces are bisected and become LMI vertices."""
    n, nw = s.n, s.nw
    nz = n + nw
    rate = 0.0 if (rate_bound is None or s.observer == "constant") else float(rate_bound)

    def refuse(reason: str) -> TimeVaryingCertificate:
        return TimeVaryingCertificate(
            False, math.inf, math.nan, np.eye(nz), rate_bound, s.observer, reason
        )

    if pieces is None or pieces.seg.size == 0:
        return refuse("no interval is certified")
    Z = _closed_loop_enclosure(pieces, rate)
    K = Z.mid.shape[0]
    mats = _vertices(
        Z, np.unique(np.linspace(0, K - 1, min(K, TV_VERTICES)).round().astype(int)), n, nw, rate
    )
    absc = max(float(np.linalg.eigvals(M).real.max()) for M in mats)
    if not absc < 0:
        return refuse("a frozen closed loop is not Hurwitz")
    thetas = (0.2, 0.45, 0.7, 0.9)
    reason = "no common Lyapunov matrix found"
    for _ in range(TV_ROUNDS):
        best: tuple[float, float, Array] | None = None
        worst_bad: NDArray[np.bool_] | None = None
        for P in lmi.common_lyapunov(mats, [theta * absc for theta in thetas]):
            if P is None:
                reason = "the common Lyapunov LMI was not solved"
                continue
            cand = verify_decay(Z, np.broadcast_to(P, Z.mid.shape).copy())
            if not cand.verified.all():
                bad = ~cand.verified
                if worst_bad is None or bad.sum() < worst_bad.sum():
                    worst_bad = bad
                reason = "the common Lyapunov matrix fails on some interval's enclosure"
                continue
            M, beta = float(cand.M.max()), float(cand.beta.max())  # one (M, beta) for all pieces
            if best is None or M / abs(beta) < best[0] / abs(best[1]):
                best = (M, beta, P)
        if best is not None:
            return TimeVaryingCertificate(True, best[0], best[1], best[2], rate_bound, s.observer)
        if worst_bad is None:
            break
        # tighter enclosures where the best candidate failed, and those places as vertices
        pieces = _split_pieces(pi, s, pieces, worst_bad)
        Z = _closed_loop_enclosure(pieces, rate)
        failing = np.flatnonzero(np.isin(pieces.seg, pieces.seg[-2 * int(worst_bad.sum()) :]))
        mats = mats + _vertices(Z, failing[:: max(1, failing.size // 24)], n, nw, rate)
    return refuse(reason)


#: Values per grid interval at which the matching condition B Kw + Bw = 0 is re-checked
#: (Assumption 3 between grid points; sampled, not proven).
MATCH_SAMPLES = 16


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
    c = 0.5 * (lo + hi)
    _, Bc, _ = pi.at_points(c)
    _, dB, _ = pi.derivatives(lo, hi)
    B_S = _widen(Bc, dB, _radius(lo, hi, c))
    jump = pi.may_jump(lo, hi)
    if jump.any():  # no mean-value form across a jump
        B_S = _where(jump, pi.natural(lo, hi)[1], B_S)
    for pattern in np.unique(zero_B[candidates], axis=0):
        sel = np.flatnonzero(candidates & np.all(zero_B == pattern, axis=1))
        rows = np.flatnonzero(~pattern)
        if rows.size == 0:  # B and Bw both 0 on the piece: nothing to match
            out[sel] = True
            continue
        if rows.size > m:  # more rows than inputs: never of full row rank
            continue
        Br = Enclosure(B_S.mid[sel][:, rows], B_S.rad[sel][:, rows])
        W = Br @ Br.T
        with np.errstate(all="ignore"):
            try:
                C = np.linalg.inv(W.mid)
            except np.linalg.LinAlgError:
                continue
        eye = exact(np.broadcast_to(np.eye(rows.size), W.mid.shape).copy())
        out[sel] = np.asarray(norm2_upper(exact(C) @ W - eye) < 1.0)
    return out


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
    lo, hi = grid[:-1], grid[1:]
    proven = np.zeros(lo.size, dtype=bool)
    for split in (1, 4, 16, 64):  # bisect until matching is proven on every piece
        todo = np.flatnonzero(~proven)
        if todo.size == 0:
            break
        edges = lo[todo, None] + (hi - lo)[todo, None] * np.linspace(0, 1, split + 1)[None, :]
        a, b = edges[:, :-1].ravel(), edges[:, 1:].ravel()
        proven[todo] = _matching_proven(pi, a, b).reshape(todo.size, split).all(axis=1)
    frac = (np.arange(MATCH_SAMPLES) + 0.5) / MATCH_SAMPLES
    v = (lo[:, None] + frac[None, :] * np.diff(grid)[:, None]).ravel()
    bad = np.zeros((grid.size - 1, MATCH_SAMPLES), dtype=bool)
    resid = np.zeros(v.size)
    nbw = np.ones(v.size)
    sample = np.repeat(~proven, MATCH_SAMPLES)  # only where it is not proven
    if sample.any():
        _, B, Bw = plant.linearize_many(**{parameter: v[sample]})
        resid[sample] = np.linalg.norm(B @ (-np.linalg.pinv(B) @ Bw) + Bw, axis=(1, 2), ord=2)
        nbw[sample] = np.linalg.norm(Bw, axis=(1, 2), ord=2)
        bad = (~(resid <= MATCH_RTOL * nbw)).reshape(grid.size - 1, MATCH_SAMPLES)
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


@dataclass(frozen=True, eq=False)
class _Draft:
    """The pointwise part of a schedule (what the interval proofs start from)."""

    grid: Array
    K: Array
    L: Array
    points: CertificateArrays
    observer: str
    n: int
    nw: int


def _observer_gains(
    A: Array, B: Array, Bw: Array, K: Array, observer: str, decay: float | None
) -> Array:
    N, n, nw = Bw.shape
    rates = -np.linalg.eigvals(A + B @ K).real.max(axis=1)
    sigma = np.full(N, decay) if decay is not None else rates
    if observer == "scheduled":
        L, res = lmi.observer_gains(Bw, sigma)
        for k, st in enumerate(res.status):
            lmi.raise_for_status(st, f"observer-gain LMI at grid point {k} (decay {sigma[k]:.4g})")
        return L
    # one L for all grid points: the LMI at a subsample of them, then every grid point checked
    # (-L Bw at the decay rate asked); points that miss it join the LMI
    rate = float(np.min(sigma))
    use = np.unique(np.linspace(0, N - 1, min(N, 40)).round().astype(int))
    for _ in range(4):
        L = lmi.common_observer_gain(Bw[use], rate)
        slow = -np.linalg.eigvals(-L @ Bw).real.max(axis=1) < rate * (1 - 1e-6)
        if not slow.any():
            break
        use = np.union1d(use, np.flatnonzero(slow))
    return np.broadcast_to(L, (N, nw, n)).copy()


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
    depth: int = 8,
    search: Literal["coarse", "full"] = "coarse",
    rate_bound: float | None = None,
    progress: Callable[[float, str], None] | None = None,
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
        LQR weights; default the model's.
    alpha : float, optional
        Bound on ||dw/dt||; without it the bounds are reported per unit alpha.
    observer : {"scheduled", "constant"}
        "scheduled": L(v) from the observer LMI at each grid point (decay = that of A + B K unless
        ``observer_decay``); "constant": one L for the whole range with a common Lyapunov matrix.
    depth : int
        Bisections allowed per grid interval before it is reported as not certified.
    search : {"coarse", "full"}
        Effort of the pointwise (M, beta) searches (coarse: a few decay rates per point).
    rate_bound : float, optional
        Bound on |dv/dt| for the time-varying certificate of an observer without the rate
        correction; None certifies arbitrarily fast variation with the corrected observer.
    progress : callable, optional
        Called as progress(fraction done, stage) after each stage (for progress bars).
    """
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
    if observer not in ("scheduled", "constant"):
        raise InputError(f"observer must be 'scheduled' or 'constant'; got {observer!r}")
    if alpha is not None and not (math.isfinite(alpha) and alpha >= 0):
        raise InputError(f"alpha must be finite and >= 0; got {alpha}")
    if rate_bound is not None and not (math.isfinite(rate_bound) and rate_bound >= 0):
        raise InputError(f"rate_bound must be finite and >= 0; got {rate_bound}")
    if not (isinstance(depth, int) and 0 <= depth <= 20):
        raise InputError(f"depth must be an integer in [0, 20]; got {depth}")
    n, m, nw = plant.n, plant.m, plant.nw
    Q = plant.weights.get("Q") if Q is None else Q
    R = plant.weights.get("R") if R is None else R
    if Q is None or R is None:
        raise InputError("give the LQR weights Q and R (the model has no defaults)")
    Qm, Rm = check_weight(Q, "Q", n, definite=False), check_weight(R, "R", m, definite=True)

    report = progress or (lambda fraction, stage: None)
    A, B, Bw = plant.linearize_many(**{parameter: g})
    report(0.05, "linearized")
    # Assumptions 2 and 3 at every grid point, before any work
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
    K, _ = lqr_many(A, B, Qm, Rm)
    L = _observer_gains(A, B, Bw, K, observer, observer_decay)
    report(0.25, "gains designed")
    pts = certify_arrays(A, B, Bw, K, Kw, L, search=search)
    report(0.55, "grid points certified")
    draft = _Draft(g, K, L, pts, observer, n, nw)
    pi = _PlantIntervals.build(plant, parameter)
    intervals, pieces = _certify_intervals(pi, draft, depth)
    intervals = _check_matching_between(pi, plant, parameter, g, intervals)
    report(0.85, "intervals certified")
    if all(c.verified and c.matching == "proven" for c in intervals):
        tv = _time_varying(pi, draft, pieces, rate_bound)
    else:
        # a common Lyapunov function of the certified pieces says nothing about the others
        tv = TimeVaryingCertificate(
            False,
            math.inf,
            math.nan,
            np.eye(n + nw),
            rate_bound,
            observer,
            "not every grid interval is certified for frozen values of the parameter, or the "
            "matching condition is only sampled on some",
        )
    report(1.0, "time-varying certificate")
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
    )
