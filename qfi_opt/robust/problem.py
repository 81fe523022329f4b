"""The plain data of a robust certificate: the box of uncertain parameters, the problem a worker
needs (model name or file, parameter values, grid gains, options) and the cells it certifies.

Nothing here holds a CasADi object or a cvxpy problem: a :class:`RobustProblem` and a list of
:class:`Cell` pickle to a few kilobytes and can be sent to another process, which rebuilds the
model's functions itself (:mod:`qfi_opt.robust.closed_loop`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError, option
from ..plant import RANK_RTOL
from ..symbolic import SymbolicPlant

Array = NDArray[np.float64]

#: Bisections allowed per cell by default.
DEPTH = 8
#: Further bisections of a proven piece, by default, to tighten its bounds. A piece's halves keep
#: the smaller of their own and its bounds, so more refinement tightens the bounds in practice
#: (the tests check it never loosened one); not a theorem cell by cell, because the costliest
#: route (the vertex ellipsoids) runs only on pieces that will not be bisected again.
REFINE = 8
#: Largest number of sub-boxes a box may be split into up front (the product of ``splits``).
MAX_SPLIT_BOXES = 10**7


@dataclass(frozen=True)
class UncertainBox:
    """Uncertain parameters ``names`` with their ranges [lo, hi] and nominal values (all (d,)).

    The gains are designed at the nominal values; the certificate holds at every point of the
    box. ``splits`` (d,) cuts each range into that many equal parts up front (the sub-boxes of
    the per-box results).
    """

    names: tuple[str, ...]
    lo: Array
    hi: Array
    nominal: Array
    splits: tuple[int, ...]

    @property
    def nominal_values(self) -> dict[str, float]:
        return {k: float(v) for k, v in zip(self.names, self.nominal, strict=True)}

    def sub_boxes(self) -> tuple[Array, Array]:
        """The sub-boxes of the split, (B, d) lower and upper corners, the first name slowest."""
        edges = [
            np.linspace(a, b, s + 1) for a, b, s in zip(self.lo, self.hi, self.splits, strict=True)
        ]
        for e, a, b in zip(edges, self.lo, self.hi, strict=True):
            e[0], e[-1] = a, b  # the ends exactly
        idx = np.indices(self.splits).reshape(len(self.splits), -1).T
        lo = np.array([[edges[j][i[j]] for j in range(len(i))] for i in idx])
        hi = np.array([[edges[j][i[j] + 1] for j in range(len(i))] for i in idx])
        return lo.reshape(-1, len(self.names)), hi.reshape(-1, len(self.names))


def _set_hint(name: str) -> str:
    """How the interface in use sets a parameter's value."""
    if option("parameters") == "--set":
        return f"use --set {name}=VALUE"
    return f"use load_model(..., {name}=VALUE) or nominal={{{name!r}: VALUE}}"


def _range(name: str, spec: Any) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in spec)
    except (TypeError, ValueError):
        raise InputError(
            f"uncertain {name} must be a pair (LO, HI) of numbers; got {spec!r}"
        ) from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise InputError(f"uncertain {name} = [{lo:g}, {hi:g}] is not finite; give finite bounds")
    if not lo < hi:
        raise InputError(
            f"uncertain {name} = [{lo:g}, {hi:g}] needs LO < HI; to fix the parameter instead, "
            f"{_set_hint(name)}"
        )
    return lo, hi


def check_uncertain(
    plant: SymbolicPlant,
    parameter: str,
    uncertain: Mapping[str, Any],
    nominal: Mapping[str, Any] | None = None,
    splits: Mapping[str, int] | None = None,
) -> UncertainBox:
    """Validate the box of uncertain parameters before any work; InputError names the fault.

    Each name must be a parameter of the model other than the scheduling ``parameter``, its
    range finite with LO < HI and admissible for the model, and its nominal value (``nominal``,
    else the plant's bound value) inside the range.
    """
    if not isinstance(uncertain, Mapping) or not uncertain:
        raise InputError(f"{option('uncertain')} must give at least one NAME with its (LO, HI)")
    names = tuple(str(k) for k in uncertain)
    nominal = dict(nominal or {})
    splits = dict(splits or {})
    for what, keys in (("nominal", nominal), ("splits", splits)):
        for key in keys:
            if key in uncertain:
                continue
            raise InputError(
                f"{option(what)} names {key!r}, which is not uncertain; uncertain parameters: "
                f"{', '.join(names)}"
            )
    lo, hi, nom, cuts = [], [], [], []
    for name in names:
        info = plant.parameter(name)  # InputError for an unknown name
        if name == parameter:
            raise InputError(
                f"{name} is the scheduling parameter; its range is the grid, it cannot be "
                f"uncertain as well"
            )
        a, b = _range(name, uncertain[name])
        info.check(a)  # admissible (e.g. a mass > 0)
        info.check(b)
        value = nominal.get(name, plant.values[name])
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise InputError(f"nominal {name} must be a number; got {value!r}") from None
        if not math.isfinite(value):
            raise InputError(f"nominal {name} = {value:g} is not finite; give a finite value")
        if not a <= value <= b:
            raise InputError(
                f"the nominal {name} = {value:g} is outside its uncertain range [{a:g}, {b:g}]; "
                f"give a range that contains it, or another nominal value ({_set_hint(name)})"
            )
        k = splits.get(name, 1)
        if not (isinstance(k, int | np.integer) and k >= 1):
            raise InputError(f"{option('splits')} of {name} must be a positive integer; got {k!r}")
        lo.append(a)
        hi.append(b)
        nom.append(value)
        cuts.append(int(k))
    if math.prod(cuts) > MAX_SPLIT_BOXES:
        raise InputError(f"splits give {math.prod(cuts)} sub-boxes; at most {MAX_SPLIT_BOXES}")
    return UncertainBox(names, np.array(lo), np.array(hi), np.array(nom), tuple(cuts))


def check_full_rank(B: Array, grid: Array, parameter: str) -> None:
    """The robust closed loop uses the exact -B0^+ Bw0 expanded for a B0 of full (column or row)
    rank: InputError naming a grid point where the nominal B (N, n, m) is rank deficient."""
    sv = np.linalg.svd(B, compute_uv=False)
    low = sv[:, -1] <= RANK_RTOL * np.maximum(sv[:, 0], 1e-300)
    if low.any():
        k = int(np.argmax(low))
        raise InputError(
            f"robust certificates need the nominal B of full rank; at {parameter} = "
            f"{grid[k]:g} its singular values are {np.array2string(sv[k], precision=3)}"
        )


@dataclass(frozen=True)
class RobustOptions:
    """How the cells are certified.

    ``alpha`` bounds ||dw/dt|| and ``w_max`` bounds ||w||: an off-nominal car's state and error
    bounds need both (the mismatch feeds w itself into the loop); without them only stability is
    certified. ``depth``: bisections allowed per cell; ``refine``: bisections a proven piece
    may still take (within ``depth``) to tighten its bounds while they exceed 1.25 times its
    cell's floor (:func:`qfi_opt.robust.cells._near_floor`; each doubles that piece's cost).
    """

    alpha: float | None = None
    w_max: float | None = None
    depth: int = DEPTH
    refine: int = REFINE

    def __post_init__(self) -> None:
        for name, val in (("alpha", self.alpha), ("w_max", self.w_max)):
            if val is not None and not (math.isfinite(val) and val >= 0):
                raise InputError(f"{option(name)} must be finite and >= 0; got {val}")
        for name, count in (("depth", self.depth), ("refine", self.refine)):
            if isinstance(count, bool) or not (isinstance(count, int) and 0 <= count <= 30):
                raise InputError(f"{option(name)} must be an integer in [0, 30]; got {count!r}")


@dataclass(frozen=True)
class RobustProblem:
    """Everything a worker needs to certify cells, as plain data.

    ``source`` is the model's built-in name or file path and ``source_sha256`` its file's hash
    (checked when the worker loads it); ``values`` every parameter's nominal value;
    ``parameter`` the scheduling parameter and ``names`` the uncertain ones; ``grid`` (N,) with
    the schedule's gains ``K`` (N, m, n) and ``L`` (N, nw, n) at its points (linearly
    interpolated in between, as :meth:`qfi_opt.Schedule.gains_at` deploys them) and the
    pointwise Lyapunov matrices ``P_cl`` (N, n, n) of A + B K and ``P_obs`` (N, nw, nw) of
    -L Bw (candidates for the proofs).
    """

    source: str
    source_sha256: str
    values: tuple[tuple[str, float], ...]
    parameter: str
    names: tuple[str, ...]
    grid: Array
    K: Array
    L: Array
    P_cl: Array
    P_obs: Array
    options: RobustOptions


@dataclass(frozen=True)
class Cell:
    """One cell: the speeds [v_lo, v_hi] (inside one grid interval) times the box [lo, hi] (d,)."""

    v_lo: float
    v_hi: float
    lo: Array
    hi: Array


def make_cells(grid: Array, box: UncertainBox) -> list[Cell]:
    """Every grid interval times every sub-box of the split: interval-major order."""
    blo, bhi = box.sub_boxes()
    return [
        Cell(float(grid[i]), float(grid[i + 1]), blo[b], bhi[b])
        for i in range(grid.size - 1)
        for b in range(blo.shape[0])
    ]


def grid_interval(grid: Array, cells: Sequence[Cell]) -> NDArray[np.intp]:
    """The grid interval of each cell; InputError when a cell is not inside one."""
    v_lo = np.array([c.v_lo for c in cells], dtype=np.float64)
    v_hi = np.array([c.v_hi for c in cells], dtype=np.float64)
    i = np.clip(np.searchsorted(grid, v_lo, side="right") - 1, 0, grid.size - 2)
    bad = ~((grid[i] <= v_lo) & (v_lo <= v_hi) & (v_hi <= grid[i + 1]))
    if bad.any():
        k = int(np.argmax(bad))
        raise InputError(
            f"cell {k} spans [{v_lo[k]:g}, {v_hi[k]:g}], which is not inside one grid interval"
        )
    return i
