"""The rigorous L1 bound int_0^inf ||C exp(A s) G|| ds without wrapping (Theorem 2(b), eq. (15)).

The upper Riemann sum of :func:`qfi_opt.certify.l1_gains` needs exp(A k h) for k = 0 .. N.
Multiplying interval enclosures step by step lets their radii grow like || |exp(A h)| ||^k (the
wrapping effect): for a non-normal A, whose exp(A h) has a norm above 1 although exp(A t)
decays, they grow past the value itself (1e128 and inf have been seen). Here the powers are
carried as float matrices Phi_k with ONE error radius eps_k in the norm of the verified
Lyapunov matrix P of A (A'P + PA <= 2 beta P, :func:`qfi_opt.certify.verify_decay`):

    ||X||_P = ||P^{1/2} X P^{-1/2}||_2,   ||exp(A h)||_P <= e^{beta h} < 1,
    ||X||_P <= kappa ||X||_2,   ||X||_2 <= kappa ||X||_P,   kappa = sqrt(cond P) <= M.

With Phi_{k+1} = fl(Phi_k E~) (E~ the midpoint of the Taylor enclosure of exp(A h), Delta =
exp(A h) - E~ inside its radius, rho_k the rounding of the product) the error
e_k = exp(A k h) - Phi_k obeys e_{k+1} = e_k exp(A h) + Phi_k Delta - rho_k, so

    eps_{k+1} <= e^{beta h} eps_k + M (||Phi_k||_2 ||Delta||_2 + ||rho_k||_2):

a contraction, so the radius stays at the level of the rounding errors whatever the number of
steps. P is never factorised or inverted: only the norm equivalence above is used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .verify import TINY, UP, Enclosure, U, exact, max_eig_upper, min_eig_lower, norm2_upper

__all__ = ["l1_lyapunov", "spectral_norm_upper"]

Array = NDArray[np.float64]


def spectral_norm_upper(X: Enclosure) -> Array:
    """A proven upper bound on ||Y||_2 for every Y in X (stacks (..., p, q)).

    ||Y||_2 <= ||mid||_2 + ||Y - mid||_F, with ||mid||_2 = sqrt(lambda_max(mid' mid)) proven by
    :func:`qfi_opt.verify.max_eig_upper` on the enclosure of mid' mid; the Frobenius bound of
    :func:`qfi_opt.verify.norm2_upper` where that is smaller (always for a row or a column).
    """
    fro = norm2_upper(X)
    if min(X.mid.shape[-2:]) == 1:
        return fro
    mid = exact(X.mid)
    gram = mid.T @ mid if X.mid.shape[-1] <= X.mid.shape[-2] else mid @ mid.T
    with np.errstate(invalid="ignore", over="ignore"):
        lam = max_eig_upper(gram)
        spec = np.sqrt(np.maximum(lam, 0.0)) * UP + norm2_upper(Enclosure(0.0 * X.rad, X.rad))
    spec = np.where(np.isfinite(spec), spec * UP + TINY, np.inf)
    return np.minimum(fro, spec)


#: Step length: a h <= H_RATE (a >= ||A||_2), so that the second-order step bound is within
#: about (a h)^2 / 6 of the integrand's average over the step.
H_RATE = 0.05
#: Steps between checks of the tail; an instance stops once its tail bound is below TAIL_RTOL
#: of the integral so far (or at the horizon T where M e^{beta T} = 1e-4).
CHUNK = 200
TAIL_RTOL = 1e-4
#: ... or once a chunk improves its bound (sum so far + tail) by less than this, relatively.
STALL_RTOL = 1e-6


@dataclass
class _State:
    """Per instance: exp(A k h) = Phi + e with ||e||_P <= eps, and the integral so far."""

    phi: Array
    eps: Array
    total: Array


def _recursion(
    E: Enclosure,
    hull: Enclosure,
    A: Enclosure,
    C: Array,
    G: Array,
    M: Array,
    beta: Array,
    h: Array,
    steps: int,
    st: _State,
) -> tuple[dict[str, Enclosure], Array, _State]:
    """``steps`` steps of the module's recursion from ``st``: per step k (axis 1) the enclosures
    ``cphi`` of C Phi_k, ``hull`` of C Phi_k exp(A [0, h]) G, ``start`` of C Phi_k G and ``end``
    of C Phi_k (I + h A) G, the radii eps_k (N, steps), and the state after the last step."""
    n = E.mid.shape[1]
    with np.errstate(all="ignore"):
        delta = norm2_upper(Enclosure(np.zeros_like(E.rad), E.rad))
        contract = np.exp(beta * h) * UP  # ||exp(A h)||_P <= e^{beta h}
    Ce, Ge = exact(C), exact(G)
    first = (exact(np.broadcast_to(np.eye(n), A.mid.shape)) + A.scale(h)) @ Ge  # (I + h A) G
    Phi, eps = st.phi, st.eps
    parts: dict[str, list[Enclosure]] = {"hull": [], "start": [], "end": [], "cphi": []}
    eps_k = []
    for _ in range(steps):
        CP = Ce @ exact(Phi)
        parts["cphi"].append(CP)
        parts["hull"].append(CP @ hull @ Ge)
        parts["start"].append(CP @ Ge)
        parts["end"].append(CP @ first)
        eps_k.append(eps)
        prod = exact(Phi) @ exact(E.mid)
        with np.errstate(all="ignore"):
            rho = norm2_upper(Enclosure(np.zeros_like(prod.rad), prod.rad))
            eps = (contract * eps + M * (norm2_upper(Phi) * delta + rho) * UP) * UP + TINY
        Phi = prod.mid
    stacked = {k: _stack(v) for k, v in parts.items()}
    return stacked, np.stack(eps_k, 1), _State(Phi, eps, st.total)


def _step_terms(
    parts: dict[str, Enclosure],
    eps_k: Array,
    hull: Enclosure,
    A: Enclosure,
    C: Array,
    G: Array,
    M: Array,
    h: Array,
) -> dict[str, Array]:
    """Per step (N, steps): ``rem``, the bound ||C Phi_k|| ||G|| a^2 h^3 e^{a h} / 6 on the
    integral of the second-order remainder, and ``err``, h ||C|| M eps_k ||hull|| ||G|| (the
    error e_k of Phi_k), both added to every bound of the step (:func:`l1_lyapunov`)."""
    nC, nG = _norm(C), _norm(G)
    with np.errstate(all="ignore"):
        a = norm2_upper(A)
        rem = (a * a * h**3 * np.exp(a * h) / 6.0 * UP * UP)[:, None]
        cphi = spectral_norm_upper(parts["cphi"])
        hk = h[:, None]
        err = hk * nC * M[:, None] * eps_k * norm2_upper(hull)[:, None] * nG * UP
        return {"rem": cphi * nG * rem * UP, "err": err}


def _chunk(
    E: Enclosure,
    hull: Enclosure,
    A: Enclosure,
    C: Array,
    G: Array,
    M: Array,
    beta: Array,
    h: Array,
    steps: int,
    st: _State,
) -> _State:
    """``steps`` steps of the module's recursion from ``st``, adding the integral over them
    (the bounds of :func:`l1_lyapunov`, computed batched after the recursion)."""
    parts, eps_k, st = _recursion(E, hull, A, C, G, M, beta, h, steps, st)
    terms = _step_terms(parts, eps_k, hull, A, C, G, M, h)
    nrm = {k: spectral_norm_upper(parts[k]) for k in ("hull", "start", "end")}
    with np.errstate(all="ignore"):
        hk = h[:, None]
        upper = hk * nrm["hull"]
        trap = (0.5 * hk * (nrm["start"] + nrm["end"]) * UP + terms["rem"]) * UP
        per_step = np.minimum(upper, trap) * UP + terms["err"]
    return _State(st.phi, st.eps, _add_steps(st.total, per_step))


def _add_steps(total: Array, per_step: Array) -> Array:
    """``total`` plus the sum of each row of ``per_step`` (N, n; nonnegative), rounded up.

    The row is added in index order (``np.add.accumulate``, which numpy defines as that loop;
    ``sum`` picks its order by memory layout, pairwise along a contiguous axis, so its error
    bound would be numpy's, not this code's). Each addition of nonnegative numbers rounds to
    (a + b)(1 + d) with d >= -u / (1 + u), so the float sum s of n terms is at least
    S / (1 + u)^(n - 1) (S the exact sum; nearly reached when every term after the first is
    lost to a tie), and s f rounds to at least s f / (1 + u): at least S once f >= (1 + u)^n,
    and (1 + u)^n <= 1 + n u + (n u)^2 < 1 + 2 (n + 2) u = f for any n < 2^52 (twice what is
    needed: (n + 4) u of room).
    The last ``* UP`` covers the addition to ``total`` and its own rounding
    ((1 + 8 u) / (1 + u)^2 > 1). Underflow loses nothing here: a sum of floats that ends
    subnormal is exact, and a product x (1 + c u), c > 0, never rounds below x.
    """
    steps = per_step.shape[1]
    with np.errstate(all="ignore"):
        s = np.add.accumulate(per_step, axis=1)[:, -1]
        return (total + s * (1.0 + (steps + 2) * U * 2)) * UP


def _norm(X: Array) -> float:
    """A proven upper bound on ||X||_2 of a float matrix."""
    return float(spectral_norm_upper(exact(np.asarray(X, dtype=np.float64))))


def _stack(parts: list[Enclosure]) -> Enclosure:
    return Enclosure(np.stack([p.mid for p in parts], 1), np.stack([p.rad for p in parts], 1))


def _tail(st: _State, C: Array, G: Array, M: Array, beta: Array, P: Array) -> Array:
    """A bound on int_t^inf ||C exp(A s) G|| ds, exp(A t) = Phi + e, ||e||_P <= eps: the
    smaller of ||C|| M / |beta| (||Phi G|| + M eps ||G||) and, by ||exp(A s) y||_P <= e^{beta s}
    ||y||_P and ||C y|| <= ||C|| ||y||_P / sqrt(lambda_min(P)),
    ||C|| (sqrt(lambda_max(G'Phi'P Phi G)) + eps sqrt(lambda_max(P)) ||G||) / sqrt(lambda_min(P))
    / |beta| (which keeps the direction of Phi G relative to P)."""
    nC, nG = _norm(C), _norm(G)
    with np.errstate(all="ignore"):
        end = norm2_upper(exact(st.phi) @ exact(G)) + M * st.eps * nG
        plain = nC * M / np.abs(beta) * end * UP * UP
        Y = exact(st.phi) @ exact(G)
        p_lo, p_hi = min_eig_lower(P), max_eig_upper(P)
        quad = np.sqrt(np.maximum(max_eig_upper((Y.T @ exact(P) @ Y).sym()), 0.0)) * UP
        in_p = (quad + st.eps * np.sqrt(p_hi) * nG * UP) * UP
        tight = nC * in_p / np.sqrt(p_lo) / np.abs(beta) * UP * UP
        tight = np.where((p_lo > 0) & np.isfinite(tight), tight, np.inf)
    return np.minimum(plain, tight)


def l1_lyapunov(
    A: Enclosure,
    C: Array,
    G: Array,
    M: Array,
    beta: Array,
    P: Array,
    T: Array,
    *,
    steps: int,
    max_steps: int,
) -> Array:
    """Proven upper bounds on int_0^inf ||C exp(A s) G|| ds for each A of a stack.

    (M, beta) is a proven decay certificate of every A in the enclosure by the Lyapunov matrix
    P (A'P + PA <= 2 beta P proven, beta < 0, M >= sqrt(cond P)), T the horizon where M e^{beta T} is small. The step
    is h = min(T / steps, H_RATE / a, 1 / (2 ||A||_inf)) (a >= ||A||_2); with the Taylor
    enclosures E of exp(A h) and ``hull`` of exp(A tau), tau in [0, h]
    (:func:`qfi_opt.certify._expm_step`) and exp(A k h) = Phi_k + e_k, the integral over
    [k h, (k+1) h] is at most h ||C|| M eps_k ||hull|| ||G|| plus the smaller of

    * h ||C Phi_k hull G|| (an upper Riemann sum), and
    * h (||C Phi_k G|| + ||C Phi_k (I + h A) G||) / 2 + ||C Phi_k|| ||G|| a^2 h^3 e^{a h} / 6:
      exp(A tau) = I + tau A + R(tau) with ||R(tau)|| <= (a tau)^2 e^{a tau} / 2, and
      tau -> ||Y0 + tau Y1|| is convex, so its integral is below the trapezoid.

    From t on, the rest is at most ||C|| M / |beta| (||Phi G|| + M eps ||G||) (any t: this holds
    whenever the sum stops, and the smallest is kept); each instance stops once that is below
    TAIL_RTOL of its sum, when a chunk improves the bound by less than STALL_RTOL, at T, or
    after ``max_steps``. inf where a figure is not finite.
    """
    from .certify import _expm_step, _inf_norm_upper

    N, n, _ = A.mid.shape
    with np.errstate(all="ignore"):
        h = np.minimum(np.minimum(T / steps, H_RATE / norm2_upper(A)), 0.5 / _inf_norm_upper(A))
    out = np.full(N, math.inf)
    ok = np.isfinite(h) & (h > 0)
    act = np.flatnonzero(ok)
    st = _State(
        np.broadcast_to(np.eye(n), (act.size, n, n)).copy(), np.zeros(act.size), np.zeros(act.size)
    )
    done_steps = 0
    while act.size and done_steps < max_steps:
        Ak = Enclosure(A.mid[act], A.rad[act])
        E, hull = _expm_step(Ak, h[act])
        k = min(CHUNK, max_steps - done_steps)
        st = _chunk(E, hull, Ak, C, G, M[act], beta[act], h[act], k, st)
        done_steps += k
        with np.errstate(all="ignore"):
            res = (st.total + _tail(st, C, G, M[act], beta[act], P[act])) * (1 + 1e-12)
        stall = res >= out[act] * (1.0 - STALL_RTOL)  # a stiff loop: the tail shrinks slowly
        out[act] = np.minimum(out[act], res)  # every (sum so far + tail) is a bound
        stop = (res <= st.total * (1 + TAIL_RTOL)) | (done_steps * h[act] >= T[act])
        stop |= ~np.isfinite(res) | (done_steps >= max_steps) | stall
        keep = ~stop
        act = act[keep]
        st = _State(st.phi[keep], st.eps[keep], st.total[keep])
    return np.where(np.isfinite(out) & (out >= 0), out, math.inf)
