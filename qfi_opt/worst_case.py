"""The worst-case disturbance: the w with ||dw/dt|| <= alpha that drives the estimation error (or
the state) furthest at t = T, so that a simulation shows how tight a certified bound is.

For z' = F z + G d, z(0) = 0, ||d(t)|| <= alpha, the output y = C z at T is
y(T) = int_0^T C exp(F (T - s)) G d(s) ds, so for every unit vector c

    c' y(T) <= alpha int_0^T ||G' exp(F' (T - s)) C' c|| ds,

with equality for d(s) = alpha G' exp(F' (T - s)) C' c / ||G' exp(F' (T - s)) C' c||: the input
aligned with the impulse response (bang-bang, d = +-alpha, for one channel), reaching its sup at
t = T. The sup over c is the reachable worst case of ||y(T)||; every sound ultimate bound is at
least that (what is reachable from rest is reachable at any later time).

* ``target="error"``: the error dynamics e' = -L Bw e - dw/dt (eq. (5)): F = -L Bw, G = -I,
  C = I, d = dw/dt. For one disturbance channel exp(-L Bw t) = e^{beta t} exactly, so
  alpha M / |beta| of Theorem 1 (M = 1) is reached as T grows.
* ``target="state"``: the closed loop (15) with B Kw + Bw = 0: z = [x; e],
  F = [[A + B K, B Kw], [0, -L Bw]], G = [0; -I], C = [I, 0].

With several outputs (p > 1: the state, or the error of several channels) the direction c is
searched: J(c) = int ||G' exp(F' s) C' c|| ds is convex and positively homogeneous, so the
ascent c <- grad J(c) / ||grad J(c)|| never decreases it; it is run from the axes, the leading
eigenvectors of int H H' and seeded random directions, and the best end point is kept
(:attr:`WorstCase.direction`).

The rate is linear between the knots 0, dt, ..., T (:class:`qfi_opt.disturbances.RateSamples`):
w is its exact integral and ``alpha`` is proven (max ||rate|| at the knots, exact for one
channel). Among such rates the construction is exactly optimal for the chosen c: with r_j the
rate at the knot T - j dt, c' y(T) = sum_j r_j' A_j' c where A_j = int C exp(F tau) G phi_j(tau)
dtau weighs the impulse response with the hat function phi_j of that knot, so
r_j = alpha A_j' c / ||A_j' c|| (bang-bang for one channel) maximises it under ||r_j|| <= alpha.
A switch then takes one step dt instead of none: the peak falls short of the continuous sup by
O(dt^2) of it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from .arguments import checked, one_of, optional, real, sequence
from .certify import Certificate
from .design import Design
from .disturbances import RateSamples, _norm_up
from .errors import InputError
from .simulate import output_grid

__all__ = ["WorstCase", "worst_case_disturbance", "worst_case_disturbances"]

Array = NDArray[np.float64]
Target = Literal["error", "state"]

#: Knots of the rate when ``dt`` is not given: T / KNOTS.
KNOTS = 1000
#: Gauss-Legendre nodes of the hat-weighted integrals over one step.
GAUSS_NODES = 8
#: Seeded random starts of the direction search (besides the axes and the leading eigenvectors),
#: directions of the half circle added for two outputs, and how many of the best starts ascend.
RANDOM_STARTS = 16
ANGLES = 36
ASCENTS = 3
#: The ascent stops when J grows by less than this, relatively (or after MAX_ASCENT steps).
ASCENT_RTOL = 1e-12
MAX_ASCENT = 500


@dataclass(frozen=True)
class WorstCase(RateSamples):
    """A worst-case disturbance (a :class:`RateSamples`, usable as ``w=`` anywhere).

    ``target``: "error" or "state"; ``direction``: the unit vector c whose component c' y(T) it
    maximises (y = e or x); ``horizon``: T; ``reachable``: alpha sum_j ||A_j' c||, the value of
    c' y(T) this disturbance gives from rest (A_j by Gauss-Legendre quadrature of the impulse
    response: a prediction, not a proof; the simulation gives the value reached).
    """

    target: str = field(default="error", kw_only=True)
    direction: Array = field(default_factory=lambda: np.ones(1), kw_only=True)
    horizon: float = field(default=0.0, kw_only=True)
    reachable: float = field(default=0.0, kw_only=True)


@dataclass(frozen=True)
class _Systems:
    """z' = F_k z + G d, y = C z for a stack of designs (F: (N, nz, nz); G, C shared): the
    dynamics whose output y(T) the worst case drives."""

    F: Array
    G: Array
    C: Array


def _systems(designs: Sequence[Design], target: str) -> _Systems:
    """The error dynamics (5) or the closed loops (15) of designs of one plant shape."""
    p = designs[0].plant
    n, nw = p.n, p.nw
    if any((d.plant.n, d.plant.nw) != (n, nw) for d in designs):
        raise InputError("the designs of one call must have the same numbers of states and w")
    F_e = np.stack([-d.L @ d.plant.Bw for d in designs])
    if target == "error":
        return _Systems(F_e, -np.eye(nw), np.eye(nw))
    if not all(d.matched for d in designs):
        raise InputError(
            "the state's worst case needs a matched design (B Kw + Bw = 0): with a mismatch, x "
            "depends on w itself, which ||dw/dt|| <= alpha does not bound; use target='error'"
        )
    F = np.zeros((len(designs), n + nw, n + nw))
    for k, d in enumerate(designs):
        q = d.plant
        F[k, :n, :n], F[k, :n, n:] = q.A + q.B @ d.K, q.B @ d.Kw
    F[:, n:, n:] = F_e
    G = np.vstack([np.zeros((n, nw)), -np.eye(nw)])
    C = np.hstack([np.eye(n), np.zeros((n, nw))])
    return _Systems(F, G, C)


def _hat_weights(F: Array, h: float) -> tuple[Array, Array]:
    """I0 = int_0^h exp(F s) (1 - s/h) ds and I1 = int_0^h exp(F s) s/h ds for each F of the
    stack (Gauss-Legendre, GAUSS_NODES nodes: exact to rounding for the small ||F|| h of a
    simulation step)."""
    x, wts = np.polynomial.legendre.leggauss(GAUSS_NODES)
    s = 0.5 * h * (x + 1.0)
    E = np.stack([scipy.linalg.expm(F * si) for si in s])  # (nodes, N, nz, nz)
    q = 0.5 * h * wts
    I0 = np.einsum("i,injk->njk", q * (1.0 - s / h), E)
    I1 = np.einsum("i,injk->njk", q * (s / h), E)
    return I0, I1


def _impulse(sys: _Systems, h: float, steps: int) -> Array:
    """A_kj = int C exp(F_k tau) G phi_j(tau) dtau for j = 0..steps, phi_j the hat function of
    the knot tau_j = j h (tau = T - t): c'y(T) = sum_j r_j' A_kj' c exactly for a rate r linear
    between knots with r(T - tau_j) = r_j. (N, steps + 1, p, nw)."""
    E = scipy.linalg.expm(sys.F * h)
    I0, I1 = _hat_weights(sys.F, h)
    ahead, behind = I0 @ sys.G, I1 @ sys.G  # the hat's parts on [tau_j, tau_j+1] and before
    out = np.zeros((sys.F.shape[0], steps + 1, sys.C.shape[0], sys.G.shape[1]))
    for j in range(steps + 1):  # ahead, behind: exp(F tau_j) I0 G and exp(F tau_j-1) I1 G
        if j < steps:
            out[:, j] += sys.C @ ahead
        if j > 0:
            out[:, j] += sys.C @ behind
            behind = E @ behind
        ahead = E @ ahead
    return out


def _objective(H: Array, c: Array) -> tuple[Array, Array]:
    """J(c) = sum_j ||A_j' c|| for a stack of directions c (S, p), and its gradients
    sum_j A_j u_j, u_j = A_j' c / ||.||."""
    y = np.einsum("jpw,sp->sjw", H, c)
    norm = np.linalg.norm(y, axis=2)
    u = np.divide(y, norm[..., None], out=np.zeros_like(y), where=norm[..., None] > 0)
    return norm.sum(axis=1), np.einsum("jpw,sjw->sp", H, u)


def _ascend(H: Array, c: Array) -> tuple[float, Array]:
    """The ascent c <- grad J / ||grad J|| from c (J never decreases); the end value and c."""
    c = c / np.linalg.norm(c)
    value, grad = (x[0] for x in _objective(H, c[None]))
    for _ in range(MAX_ASCENT):
        g = float(np.linalg.norm(grad))
        if g == 0:
            break
        new, new_grad = (x[0] for x in _objective(H, (grad / g)[None]))
        if new <= value * (1 + ASCENT_RTOL):
            if new > value:
                value, c = new, grad / g
            break
        value, c, grad = new, grad / g, new_grad
    return float(value), c


def _starts(H: Array) -> Array:
    """The axes, the two leading eigenvectors of sum A A', seeded random unit vectors and, in
    two dimensions, ANGLES directions of the half circle."""
    p = H.shape[1]
    gram = np.einsum("jpw,jqw->pq", H, H)
    _, vecs = np.linalg.eigh(gram)
    rng = np.random.default_rng(0)
    out = [np.eye(p), vecs[:, ::-1][:, :2].T, rng.standard_normal((RANDOM_STARTS, p))]
    if p == 2:
        th = np.linspace(0.0, np.pi, ANGLES, endpoint=False)
        out.append(np.stack([np.cos(th), np.sin(th)], axis=1))
    c = np.vstack(out)
    return c / np.linalg.norm(c, axis=1, keepdims=True)


def _direction(H: Array) -> tuple[float, Array]:
    """The unit c with the largest J(c) found (c = 1 for one output): every start evaluated,
    the ascent run from the ASCENTS best."""
    if H.shape[1] == 1:
        return float(_objective(H, np.ones((1, 1)))[0][0]), np.ones(1)
    starts = _starts(H)
    values, _ = _objective(H, starts)
    best = (-math.inf, starts[0])
    for k in np.argsort(values)[::-1][:ASCENTS]:
        value, c = _ascend(H, starts[k])
        if value > best[0]:
            best = (value, c)
    return best


def _rates(H: Array, c: Array, alpha: float) -> Array:
    """alpha H_j' c / ||H_j' c|| (0 where it vanishes), scaled so that its proven norm <= alpha."""
    y = np.einsum("jpw,p->jw", H, c)
    if y.shape[1] == 1:
        return alpha * np.sign(y)  # exactly +-alpha or 0
    norm = np.linalg.norm(y, axis=1)
    r = alpha * np.divide(y, norm[:, None], out=np.zeros_like(y), where=norm[:, None] > 0)
    while r.size and float(np.max(_norm_up(r))) > alpha:  # rounding: a few ulps at most
        r *= 1.0 - 2.0**-50
    return r


def _design(item: Any, alpha: float | None) -> tuple[Design, float]:
    """A design and alpha (the certificate's unless given), checked (InputError)."""
    if isinstance(item, Certificate):
        design = item.design
        alpha = item.alpha if alpha is None else alpha
    elif isinstance(item, Design):
        design = item
    else:
        raise InputError(
            f"worst_case_disturbance needs a Design or a Certificate; got {type(item).__name__}"
        )
    if alpha is None:
        raise InputError("worst_case_disturbance needs alpha (the bound on ||dw/dt||) for a Design")
    try:
        a = float(alpha)
    except (TypeError, ValueError):
        raise InputError(f"alpha must be a number; got {alpha!r}") from None
    if not (math.isfinite(a) and a >= 0):
        raise InputError(f"alpha (the bound on ||dw/dt||) must be finite and >= 0; got {alpha}")
    return design, a


def _build(H: Array, t: Array, alpha: float, kind: str) -> WorstCase:
    """The worst case of one design from its hat-weighted impulse response H (H[j]: tau = j h,
    the knot t_K-j)."""
    value, c = _direction(H)
    rate = _rates(H[::-1], c, alpha)
    what = "||w_hat - w||" if kind == "error" else "||x||"
    how = "bang-bang" if rate.shape[1] == 1 else "aligned with the impulse response"
    side = "" if c.size == 1 else f", c = [{', '.join(f'{x:.3g}' for x in c)}]"
    T = float(t[-1])
    return WorstCase(
        t,
        rate,
        label=f"worst case for {what} at T = {T:g} s (||dw/dt|| = {alpha:g}, {how}{side})",
        target=kind,
        direction=c,
        horizon=T,
        reachable=alpha * value,
    )


@checked(
    designs_or_certificates=sequence,
    alpha=optional(real),
    t_final=real,
    target=one_of("error", "state"),
    dt=optional(real),
)
def worst_case_disturbances(
    designs_or_certificates: Sequence[Design | Certificate],
    *,
    alpha: float | None = None,
    t_final: float,
    target: Target = "error",
    dt: float | None = None,
) -> tuple[WorstCase, ...]:
    """:func:`worst_case_disturbance` of many designs of one plant shape (e.g. a schedule's at
    every grid speed), their impulse responses computed together."""
    if target not in ("error", "state"):
        raise InputError(f"target must be 'error' or 'state'; got {target!r}")
    pairs = [_design(item, alpha) for item in designs_or_certificates]
    if not pairs:
        return ()
    t = output_grid(t_final, t_final / KNOTS if dt is None else dt, whole_steps=True)
    H = _impulse(_systems([d for d, _ in pairs], target), float(t[1] - t[0]), t.size - 1)
    return tuple(_build(H[k], t, a, target) for k, (_, a) in enumerate(pairs))


@checked(alpha=optional(real), t_final=real, target=one_of("error", "state"), dt=optional(real))
def worst_case_disturbance(
    design_or_certificate: Design | Certificate,
    *,
    alpha: float | None = None,
    t_final: float,
    target: Target = "error",
    dt: float | None = None,
) -> WorstCase:
    """The disturbance with ||dw/dt|| <= alpha that maximises ||e(T)|| (or ||x(T)||) from rest.

    Parameters
    ----------
    design_or_certificate : Design or Certificate
        The design whose error dynamics (5) (or closed loop (15)) the disturbance drives.
    alpha : float, optional
        The bound on ||dw/dt|| (Assumption 1); default: the certificate's alpha.
    t_final : float
        T [s], where the sup is reached (simulate at least that long).
    target : {"error", "state"}
        Maximise ||w_hat(T) - w(T)|| or ||x(T)||.
    dt : float, optional
        Step of the rate's knots [s] (default T / KNOTS); t_final must be a whole number of
        steps. The exact discretisation of :func:`qfi_opt.simulate_batch` is exact for this w
        when its output interval is dt.

    Returns
    -------
    WorstCase
        A :class:`qfi_opt.disturbances.RateSamples` on the knots 0, dt, ..., T with w(0) = 0,
        ``alpha`` proven; simulate it from x(0) = 0 and w_hat(0) = 0 (so e(0) = 0).
    """
    (out,) = worst_case_disturbances(
        [design_or_certificate], alpha=alpha, t_final=t_final, target=target, dt=dt
    )
    return out
