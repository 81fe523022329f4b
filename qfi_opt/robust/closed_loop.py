"""The closed loop of the true car and the nominal controller as one CasADi SX function of a
vector q, for the box evaluation of :class:`qfi_opt.interval.BoxFunction`.

q holds, in order, the coordinates the enclosures vary over,

* the scheduling parameter v and the uncertain parameters theta (d),
* dK (m n), dL (nw n): the rounding of the deployed interpolation of K and L,
* eps (m nw): the deployed Kw = Kw0 + eps ||Kw0||_F, |eps| <= KW_RTOL,

and then the exact data of the grid interval (v0, v1, K0, K1, L0, L1; vectors column-major).
The outputs are F and G1 of z' = F z + G1 w + G2 dw/dt (see :mod:`qfi_opt.robust`), with
G1 = [B Kw + Bw; L (dB Kw + dBw)] exactly for the deployed Kw (not L (B Kw + Bw) in the error
row: the two differ by L (B0 Kw + Bw0), which the deployed Kw does not make 0).

Functions are built from the model's name or file path and cached per process
(:func:`functions`), so that a worker given a :class:`~qfi_opt.robust.problem.RobustProblem`
rebuilds them once.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ..errors import ModelError
from ..interval import BoxFunction
from ..symbolic import SymbolicPlant, load_model
from .problem import RobustProblem

Array = NDArray[np.float64]

#: Relative accuracy (Frobenius norm) assumed of the deployed disturbance gain: the float
#: -pinv(B0) Bw0 that :meth:`qfi_opt.Schedule.gains_at` returns is within KW_RTOL ||Kw0|| of the
#: exact one (the float pinv is accurate to about cond(B0) u; KW_RTOL = 1e-9 covers cond(B0) up
#: to 1e6, the tolerance MATCH_RTOL of the matching test alike).
KW_RTOL = 1e-9
#: Inputs up to which the exact pseudo-inverse is expanded symbolically (minors).
MAX_INPUTS = 6


@dataclass(frozen=True)
class Layout:
    """Where each block of q is (slices into q) for n states, m inputs, nw disturbances and d
    uncertain parameters."""

    n: int
    m: int
    nw: int
    d: int

    @property
    def nz(self) -> int:
        return self.n + self.nw

    def _sizes(self) -> list[tuple[str, int]]:
        n, m, nw = self.n, self.m, self.nw
        return [
            ("point", 1 + self.d),
            ("dK", m * n),
            ("dL", nw * n),
            ("eps", m * nw),
            ("v01", 2),
            ("K0", m * n),
            ("K1", m * n),
            ("L0", nw * n),
            ("L1", nw * n),
        ]

    def slice(self, name: str) -> slice:
        start = 0
        for key, size in self._sizes():
            if key == name:
                return slice(start, start + size)
            start += size
        raise KeyError(name)

    @property
    def size(self) -> int:
        return sum(s for _, s in self._sizes())

    @property
    def varying(self) -> int:
        """The number of leading coordinates the mean-value form expands over."""
        return self.slice("eps").stop


def _pinv(B0: ca.SX) -> ca.SX:
    """The exact pseudo-inverse of B0 where it has full rank: B0^-1, (B0'B0)^-1 B0' or
    B0'(B0 B0')^-1 by minors (a singular matrix gives an unbounded enclosure, i.e. no proof)."""
    n, m = B0.shape
    if n == m:
        return ca.inv_minor(B0)
    if m < n:
        return ca.mtimes(ca.inv_minor(ca.mtimes(B0.T, B0)), B0.T)
    return ca.mtimes(B0.T, ca.inv_minor(ca.mtimes(B0, B0.T)))


def _parameters(
    model: SymbolicPlant, parameter: str, names: Sequence[str], v: ca.SX, theta: ca.SX | None
) -> ca.SX:
    """The model's parameter vector: v, theta for ``names`` (nominal values when None), the rest
    at their bound values."""
    out = []
    for p in model.parameter_info:
        if p.name == parameter:
            out.append(v)
        elif theta is not None and p.name in names:
            out.append(theta[list(names).index(p.name)])
        else:
            out.append(ca.SX(model.values[p.name]))
    return ca.vertcat(*out)


def closed_loop_sx(model: SymbolicPlant, parameter: str, names: Sequence[str]) -> ca.Function:
    """F(q) and G1(q) (column-major, dense) of the true car under the nominal controller.

    F = [[A + B K, B Kw], [L (dA + dB K), -L Bw0 + L dB Kw]], G1 = [D; L (dB Kw + dBw)],
    D = B Kw + Bw, with A, B, Bw at (v, theta), A0, B0, Bw0 at (v, nominal), dA = A - A0,
    dB = B - B0, dBw = Bw - Bw0, and the deployed gains K, L (interpolated, plus the rounding
    coordinates) and Kw. The error row's w term is L (dB Kw + dBw), not L D: the observer (2)
    subtracts the nominal L (B0 u + Bw0 w_hat), and B0 Kw + Bw0 is not 0 for the deployed Kw.
    """
    n, m, nw = model.n, model.m, model.nw
    if m > MAX_INPUTS:
        raise ModelError(
            f"robust certificates expand the pseudo-inverse of B symbolically, for up to "
            f"{MAX_INPUTS} inputs; the model has {m}"
        )
    lay = Layout(n, m, nw, len(names))
    q = ca.SX.sym("q", lay.size)

    def block(name: str, rows: int, cols: int) -> ca.SX:
        return ca.reshape(q[lay.slice(name)], rows, cols)

    pt = q[lay.slice("point")]
    v, theta = pt[0], pt[1:]
    v01 = q[lay.slice("v01")]
    s = (v - v01[0]) / (v01[1] - v01[0])
    K = block("K0", m, n) + s * (block("K1", m, n) - block("K0", m, n)) + block("dK", m, n)
    L = block("L0", nw, n) + s * (block("L1", nw, n) - block("L0", nw, n)) + block("dL", nw, n)
    _, A, B, Bw = model.jacobians(_parameters(model, parameter, names, v, theta))
    _, A0, B0, Bw0 = model.jacobians(_parameters(model, parameter, names, v, None))
    Kw0 = -ca.mtimes(_pinv(B0), Bw0)
    Kw = Kw0 + block("eps", m, nw) * ca.norm_fro(Kw0)
    dA, dB, dBw = A - A0, B - B0, Bw - Bw0
    F = ca.blockcat(
        [
            [A + ca.mtimes(B, K), ca.mtimes(B, Kw)],
            [
                ca.mtimes(L, dA + ca.mtimes(dB, K)),
                -ca.mtimes(L, Bw0) + ca.mtimes(L, ca.mtimes(dB, Kw)),
            ],
        ]
    )
    D = ca.mtimes(B, Kw) + Bw
    G1 = ca.vertcat(D, ca.mtimes(L, ca.mtimes(dB, Kw) + dBw))
    return ca.Function(
        "robust_closed_loop", [q], [ca.densify(ca.vec(F)), ca.densify(ca.vec(G1))], {"cse": True}
    )


@dataclass(frozen=True, eq=False)
class Functions:
    """The model loaded for a problem, the layout of q and the box function of F and G1."""

    model: SymbolicPlant
    layout: Layout
    box: BoxFunction


@lru_cache(maxsize=8)
def _functions(
    source: str,
    sha256: str,
    values: tuple[tuple[str, float], ...],
    parameter: str,
    names: tuple[str, ...],
) -> Functions:
    model = load_model(source, **dict(values))
    if sha256 and model.source_sha256 != sha256:
        raise ModelError(
            f"model {source} has changed since the schedule was made (its hash differs); "
            f"schedule it again"
        )
    lay = Layout(model.n, model.m, model.nw, len(names))
    fun = closed_loop_sx(model, parameter, names)
    box = BoxFunction(fun, vary=tuple(range(lay.varying)), second=tuple(range(1 + lay.d)))
    return Functions(model, lay, box)


def functions(problem: RobustProblem) -> Functions:
    """The problem's functions, built once per process (cached on the model and its values)."""
    return _functions(
        problem.source, problem.source_sha256, problem.values, problem.parameter, problem.names
    )


#: The float pinv's relative error is taken as at most KW_SAFETY cond(B0) u (u = 2^-53; LAPACK's
#: SVD and the products, a generous constant for the small m of a model).
KW_SAFETY = 1024.0


@dataclass(frozen=True)
class KwCheck:
    """How the deployed Kw's allowance KW_RTOL was checked: the largest cond(B0) at the grid
    points and the intervals' midpoints, and whether KW_SAFETY cond(B0) u stays within KW_RTOL
    there (between those points it is assumed, as the note says)."""

    cond: float
    covered: bool

    def note(self) -> str:
        est = KW_SAFETY * self.cond * 2.0**-53
        verdict = "within" if self.covered else "NOT within"
        return (
            f"the deployed Kw (-pinv(B0) Bw0 in floats) is taken within KW_RTOL = {KW_RTOL:g} "
            f"||Kw|| of the exact one: cond(B0) <= {self.cond:.4g} at the grid points and the "
            f"intervals' midpoints, so its error estimate {est:.2g} is {verdict} KW_RTOL there "
            f"(assumed between them)"
        )


def check_kw(problem: RobustProblem) -> KwCheck:
    """cond(B0) of the nominal model at the grid points and the intervals' midpoints."""
    model = functions(problem).model
    g = problem.grid
    v = np.concatenate([g, 0.5 * (g[:-1] + g[1:])])
    _, B, _ = model.linearize_many(**{problem.parameter: v})
    with np.errstate(all="ignore"):
        cond = float(np.max(np.linalg.cond(B)))
    ok = math.isfinite(cond) and KW_SAFETY * cond * 2.0**-53 <= KW_RTOL
    return KwCheck(cond if math.isfinite(cond) else math.inf, ok)
