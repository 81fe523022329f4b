"""Shared tools of the envelope tests: the convolutions of eq. (8) and of the cascade by
quadrature."""

from __future__ import annotations

import math
from typing import Any

import scipy.integrate


def quad(f: Any, t: float) -> float:
    """int_0^t f(s) ds to 1e-13 (relative)."""
    return float(scipy.integrate.quad(f, 0.0, t, epsabs=0.0, epsrel=1e-13, limit=200)[0])


def cascade(c: Any, t: float, x0n: float, e0n: float, beta0: float | None = None) -> float:
    """state_bounds["cascade"] + M0 e^{b0 t} ||x0|| + M0 ||B Kw|| int e^{b0 (t-s)} M e^{b s} ||e0||
    (b0 the closed loop's beta unless given)."""
    cl = c.closed_loop
    b0 = cl.beta if beta0 is None else beta0
    conv = quad(lambda s: math.exp(b0 * (t - s)) * c.M * math.exp(c.beta * s) * e0n, t)
    return c.state_bounds["cascade"] + cl.M * math.exp(b0 * t) * x0n + cl.M * c.BKw_norm * conv
