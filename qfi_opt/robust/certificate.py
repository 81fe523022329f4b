"""The robust certificate of a schedule: every cell's result, and summaries per grid interval
(over the whole box) and per sub-box (over the whole speed range)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..symbolic import SymbolicPlant
from .cells import CERTIFIED, COUNTEREXAMPLE, NOT_PROVEN, BoxCertificate, certify_cells
from .closed_loop import KW_RTOL, KwCheck, check_kw
from .problem import Cell, RobustOptions, RobustProblem, UncertainBox, make_cells

Array = NDArray[np.float64]

#: What certifies a list of cells: :func:`certify_cells` in this process, or anything with its
#: signature that sends chunks of them elsewhere (e.g. to a cluster's workers).
Runner = Callable[[RobustProblem, Sequence[Cell]], list[BoxCertificate]]


def summarise(
    results: Sequence[BoxCertificate], v_lo: float, v_hi: float, lo: Array, hi: Array
) -> BoxCertificate:
    """The union of cells as one region: a counterexample if any cell has one, else not proven
    if any is, else certified with the worst figures (the failing cell's details kept)."""
    status = CERTIFIED
    for want in (COUNTEREXAMPLE, NOT_PROVEN):
        if any(r.status == want for r in results):
            status = want
            break
    pieces = sum(r.pieces for r in results)
    if status != CERTIFIED:
        first = next(r for r in results if r.status == status)
        return BoxCertificate(
            v_lo, v_hi, lo, hi, status, len(results), pieces, math.nan, math.inf, math.inf,
            math.inf, first.failed_lo, first.failed_hi, first.car, first.car_abscissa,
            first.reason,
        )  # fmt: skip
    return BoxCertificate(
        v_lo,
        v_hi,
        lo,
        hi,
        CERTIFIED,
        len(results),
        pieces,
        max(r.beta for r in results),
        max(r.M for r in results),
        max(r.state_bound for r in results),
        max(r.error_bound for r in results),
    )


@dataclass(frozen=True)
class RobustCertificate:
    """The scheduled law certified for every speed of the grid's range and every car in the box.

    ``cells`` has one result per grid interval x sub-box (interval-major); ``intervals`` one per
    grid interval (over the whole box); ``boxes`` one per sub-box (over the whole range).
    ``state_bound`` and ``error_bound`` (limsup ||x||, ||e||) hold under ||w|| <= w_max and
    ||dw/dt|| <= alpha together (``options``): an off-nominal car's mismatch feeds w itself into
    the loop.
    """

    parameter: str
    box: UncertainBox
    options: RobustOptions
    cells: tuple[BoxCertificate, ...]
    intervals: tuple[BoxCertificate, ...]
    boxes: tuple[BoxCertificate, ...]
    notes: tuple[str, ...] = ()
    #: Whether the deployed Kw's allowance KW_RTOL was found to cover the float pinv's error
    #: (:func:`~qfi_opt.robust.closed_loop.check_kw`); the certificate needs it.
    kw_covered: bool = True

    @property
    def certified(self) -> bool:
        return self.kw_covered and all(c.verified for c in self.cells)

    @property
    def state_bound(self) -> float:
        return max(c.state_bound for c in self.cells) if self.certified else math.inf

    @property
    def error_bound(self) -> float:
        return max(c.error_bound for c in self.cells) if self.certified else math.inf

    @property
    def counterexample(self) -> BoxCertificate | None:
        """The first cell with a destabilising car, if any."""
        return next((c for c in self.cells if c.status == COUNTEREXAMPLE), None)

    def box_text(self, units: dict[str, str] | None = None) -> str:
        """The box in words: "m in [1300, 1800] kg, kf in [51200, 70400] N/rad"."""
        units = units or {}
        return ", ".join(
            f"{k} in [{a:g}, {b:g}]" + (f" {units[k]}" if units.get(k) else "")
            for k, a, b in zip(self.box.names, self.box.lo, self.box.hi, strict=True)
        )

    def describe(self, c: BoxCertificate) -> str:
        """One cell's failure in words (its sub-box and car named)."""
        names = (self.parameter, *self.box.names)
        where = ""
        if c.failed_lo is not None and c.failed_hi is not None:
            where = " on " + " x ".join(
                f"{k} in [{a:.6g}, {b:.6g}]"
                for k, a, b in zip(names, c.failed_lo, c.failed_hi, strict=True)
            )
        if c.car is not None:
            car = ", ".join(f"{k} = {x:.6g}" for k, x in zip(names, c.car, strict=True))
            return (
                f"counterexample{where}: the car {car} makes the closed loop unstable (an "
                f"eigenvalue with real part {c.car_abscissa:.4g})"
            )
        return f"not proven{where}: {c.reason}"

    def why_not(self) -> str:
        """Why the box is not certified ("" when it is)."""
        if not self.kw_covered:
            return next(n for n in self.notes if "KW_RTOL" in n)
        bad = [c for c in self.cells if not c.verified]
        if not bad:
            return ""
        first = self.counterexample or bad[0]
        more = f" ({len(bad)} of {len(self.cells)} cells fail)" if len(bad) > 1 else ""
        return self.describe(first) + more

    def as_dict(self) -> dict[str, Any]:
        """Plain data (for certificate.json)."""
        names, p = self.box.names, self.parameter
        return {
            "parameter": p,
            "names": list(names),
            "lo": {k: float(x) for k, x in zip(names, self.box.lo, strict=True)},
            "hi": {k: float(x) for k, x in zip(names, self.box.hi, strict=True)},
            "nominal": self.box.nominal_values,
            "splits": {k: int(x) for k, x in zip(names, self.box.splits, strict=True)},
            "alpha": self.options.alpha,
            "w_max": self.options.w_max,
            "depth": self.options.depth,
            "refine": self.options.refine,
            "kw_rtol": KW_RTOL,
            "certified": self.certified,
            "why_not": self.why_not(),
            "state_bound": self.state_bound,
            "error_bound": self.error_bound,
            "notes": list(self.notes),
            "intervals": [c.as_dict(p, names) for c in self.intervals],
            "boxes": [c.as_dict(p, names) for c in self.boxes],
            "cells": [c.as_dict(p, names) for c in self.cells],
        }


def robust_problem(
    plant: SymbolicPlant,
    parameter: str,
    grid: Array,
    gains: tuple[Array, Array],
    lyapunov: tuple[Array, Array],
    box: UncertainBox,
    options: RobustOptions,
) -> RobustProblem:
    """The plain data of the robust certificate of a schedule of the nominal ``plant``:
    ``gains`` (K, L) at the grid points and ``lyapunov`` (P of A + B K, P of -L Bw) there."""
    return RobustProblem(
        source=plant.source,
        source_sha256=plant.source_sha256,
        values=tuple((k, float(v)) for k, v in plant.values.items()),
        parameter=parameter,
        names=box.names,
        grid=np.asarray(grid, dtype=np.float64),
        K=np.asarray(gains[0], dtype=np.float64),
        L=np.asarray(gains[1], dtype=np.float64),
        P_cl=np.asarray(lyapunov[0], dtype=np.float64),
        P_obs=np.asarray(lyapunov[1], dtype=np.float64),
        options=options,
    )


def _notes(options: RobustOptions, kw: KwCheck, parameter: str) -> tuple[str, ...]:
    notes = [
        "the observer and the compensation Kw are built on the nominal model; the certificate "
        "is of the full closed loop of the true car (plant and observer states)",
        f"for every constant {parameter} and car: the scheduling and the uncertain parameters are "
        "taken constant in time (a time-varying scheduling parameter is covered by the "
        "time-varying certificate of the nominal car only)",
        kw.note(),
    ]
    if options.alpha is None or options.w_max is None:
        notes.append(
            "stability only: the state and error bounds of an off-nominal car need both "
            "||w|| <= w_max and ||dw/dt|| <= alpha; give alpha and w_max"
        )
    else:
        notes.append(
            f"the bounds hold for ||w|| <= w_max = {options.w_max:g} and ||dw/dt|| <= alpha = "
            f"{options.alpha:g} together"
        )
    return tuple(notes)


def robust_certificate(
    problem: RobustProblem, box: UncertainBox, *, run: Runner = certify_cells
) -> RobustCertificate:
    """Certify every grid interval x sub-box of ``box`` with ``run`` and summarise.

    ``run(problem, cells)`` must return one :class:`BoxCertificate` per cell, in order
    (:func:`certify_cells`, or a function sending chunks of the cells elsewhere).
    """
    grid = problem.grid
    cells = make_cells(grid, box)
    results = list(run(problem, cells))
    if len(results) != len(cells):
        raise RuntimeError(f"the runner returned {len(results)} results for {len(cells)} cells")
    nb = int(np.prod(box.splits))
    blo, bhi = box.sub_boxes()
    intervals = tuple(
        summarise(
            results[i * nb : (i + 1) * nb], float(grid[i]), float(grid[i + 1]), box.lo, box.hi
        )
        for i in range(grid.size - 1)
    )
    boxes = tuple(
        summarise(results[b::nb], float(grid[0]), float(grid[-1]), blo[b], bhi[b])
        for b in range(nb)
    )
    kw = check_kw(problem)
    return RobustCertificate(
        problem.parameter, box, problem.options, tuple(results), intervals, boxes,
        _notes(problem.options, kw, problem.parameter), kw.covered,
    )  # fmt: skip
