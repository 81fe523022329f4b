"""The cells of a robust certificate streamed to a Parquet file (through pyarrow, imported only
here), one row per grid interval x sub-box, one row group per chunk, while the summaries per
grid interval and per sub-box are folded as the chunks arrive (used by
:mod:`qfi_opt.distributed`)."""

from __future__ import annotations

import contextlib
import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .robust import BoxCertificate, RobustCertificate, RobustProblem, UncertainBox
from .robust.cells import CERTIFIED, COUNTEREXAMPLE, NOT_PROVEN
from .robust.certificate import _notes, summarise
from .robust.closed_loop import check_kw

__all__ = ["columns", "streamed_certificate"]

#: Fewest rows per row group: chunks are gathered until they have this many (Parquet keeps
#: every row group's metadata in memory until the footer is written, so row groups of a few
#: rows would make the client's memory grow with the grid after all).
ROW_GROUP = 4096


@dataclass
class _Fold:
    """A running :func:`~qfi_opt.robust.certificate.summarise` over a region's cells: the first
    counterexample, the first cell not proven, the worst figures, the counts."""

    cells: int = 0
    pieces: int = 0
    firsts: dict[str, BoxCertificate] = field(default_factory=dict)
    beta: float = -math.inf
    M: float = -math.inf
    state: float = -math.inf
    error: float = -math.inf

    def add(self, r: BoxCertificate) -> None:
        self.cells += 1
        self.pieces += r.pieces
        if r.status != CERTIFIED:
            self.firsts.setdefault(r.status, r)
            return
        # as max(...) over the region's cells in order (certified cells have no nan)
        self.beta, self.M = max(self.beta, r.beta), max(self.M, r.M)
        self.state, self.error = max(self.state, r.state_bound), max(self.error, r.error_bound)

    def result(self, v_lo: float, v_hi: float, lo: Any, hi: Any) -> BoxCertificate:
        reps = [self.firsts[s] for s in (COUNTEREXAMPLE, NOT_PROVEN) if s in self.firsts]
        if not reps:
            reps = [
                BoxCertificate(
                    v_lo, v_hi, lo, hi, CERTIFIED, 1, 0, self.beta, self.M, self.state, self.error
                )
            ]
        return replace(summarise(reps, v_lo, v_hi, lo, hi), cells=self.cells, pieces=self.pieces)


def columns(names: Sequence[str], parameter: str) -> list[str]:
    """The Parquet columns, in order."""
    point = [parameter, *names]
    return [
        "cell", "interval", "box", "v_lo", "v_hi",
        *[f"{k}_lo" for k in names], *[f"{k}_hi" for k in names],
        "status", "verified", "pieces", "sigma", "M", "state_bound", "error_bound",
        *[f"car_{k}" for k in point], "car_abscissa",
        *[f"failed_lo_{k}" for k in point], *[f"failed_hi_{k}" for k in point], "reason",
    ]  # fmt: skip


def _point(p: Any, size: int) -> Any:
    return np.full(size, np.nan) if p is None else np.asarray(p, dtype=np.float64)


def _table(part: Sequence[BoxCertificate], start: int, nb: int, names: Sequence[str]) -> Any:
    """One chunk's rows as a pyarrow Table (the decay rate as ``sigma``, certificate.json's)."""
    import pyarrow as pa

    d, d1 = len(names), len(names) + 1
    idx = np.arange(start, start + len(part), dtype=np.int64)
    lo = np.array([r.lo for r in part]).reshape(-1, d)
    hi = np.array([r.hi for r in part]).reshape(-1, d)
    car = np.array([_point(r.car, d1) for r in part]).reshape(-1, d1)
    flo = np.array([_point(r.failed_lo, d1) for r in part]).reshape(-1, d1)
    fhi = np.array([_point(r.failed_hi, d1) for r in part]).reshape(-1, d1)

    def num(key: str) -> Any:
        return np.array([getattr(r, key) for r in part], dtype=np.float64)

    cols: list[Any] = [idx, idx // nb, idx % nb, num("v_lo"), num("v_hi")]
    cols += [lo[:, j] for j in range(d)] + [hi[:, j] for j in range(d)]
    cols += [
        pa.array([r.status for r in part], pa.string()),
        np.array([r.verified for r in part], dtype=bool),
        np.array([r.pieces for r in part], dtype=np.int64),
        num("beta"), num("M"), num("state_bound"), num("error_bound"),
    ]  # fmt: skip
    cols += [car[:, j] for j in range(d1)] + [num("car_abscissa")]
    cols += [flo[:, j] for j in range(d1)] + [fhi[:, j] for j in range(d1)]
    cols.append(pa.array([r.reason for r in part], pa.string()))
    return cols


def streamed_certificate(
    problem: RobustProblem,
    box: UncertainBox,
    parts: Iterable[Sequence[BoxCertificate]],
    stream: Any,
    *,
    row_group: int = ROW_GROUP,
) -> RobustCertificate:
    """Write the chunks of results (``parts``, in cell order) to ``stream.path``, a row group
    as soon as ``row_group`` rows are in (atomically: a temporary file renamed when every chunk
    is in), and return the certificate of their summaries (no ``cells``; ``cells_file``)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from .distributed import temporary_beside

    grid, names = problem.grid, box.names
    nb = math.prod(box.splits)
    blo, bhi = box.sub_boxes()
    intervals, boxes = [_Fold() for _ in range(grid.size - 1)], [_Fold() for _ in range(nb)]
    names_out = columns(names, problem.parameter)
    meta = {"parameter": problem.parameter, "names": list(names), "splits": list(box.splits)}
    tmp = temporary_beside(stream.path)
    writer = None
    try:
        start, held = 0, []
        for part in parts:
            table = pa.table(_table(part, start, nb, names), names=names_out)
            if writer is None:
                schema = table.schema.with_metadata({"qfi_opt": json.dumps(meta)})
                writer = pq.ParquetWriter(tmp, schema)
            held.append(table.replace_schema_metadata(schema.metadata))
            if sum(t.num_rows for t in held) >= row_group:
                writer.write_table(pa.concat_tables(held), row_group_size=2**40)
                held = []
            for k, r in enumerate(part, start):
                intervals[k // nb].add(r)
                boxes[k % nb].add(r)
            start += len(part)
        if writer is not None:
            if held:
                writer.write_table(pa.concat_tables(held), row_group_size=2**40)
            writer.close()
        os.replace(tmp, stream.path)
    except BaseException:
        if writer is not None:
            with contextlib.suppress(Exception):
                writer.close()
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    v0, v1 = float(grid[0]), float(grid[-1])
    kw = check_kw(problem)
    return RobustCertificate(
        problem.parameter,
        box,
        problem.options,
        (),
        tuple(
            f.result(float(grid[i]), float(grid[i + 1]), box.lo, box.hi)
            for i, f in enumerate(intervals)
        ),
        tuple(f.result(v0, v1, blo[b], bhi[b]) for b, f in enumerate(boxes)),
        _notes(problem.options, kw, problem.parameter),
        kw.covered,
        cells_file=str(stream.path),
    )
