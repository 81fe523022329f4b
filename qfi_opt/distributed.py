"""Scale-out on a Dask cluster, and streaming of large grids to Parquet: the one module that
knows Dask and pyarrow (both imported only when used; ``pip install "qfi_opt[dask]"``).

**What is split.** The bulk work of :func:`qfi_opt.schedule` with ``uncertain=`` is the robust
certificate of every cell, a grid interval of speeds times a sub-box of the uncertain parameters
(:mod:`qfi_opt.robust`): the cells are cut into chunks of ``chunk`` consecutive cells
(interval-major, so a chunk is a run of speeds x boxes) and each chunk is certified by
:func:`qfi_opt.robust.certify_cells` on a worker. Without ``uncertain=``, ``chunk`` cuts the
grid into runs of ``chunk`` consecutive speeds, and each run's pointwise stage (K, L and the
certificate of every point, :func:`qfi_opt.schedule.grid.certify_points`) is one task
(:func:`chunked_points`); the certificates between grid points and for a time-varying speed
are then proven on the client over the whole grid, so an interval whose ends lie in two chunks
is proven with the gains and Lyapunov matrices of both. :func:`qfi_opt.simulate_batch` is cut
into chunks of ``chunk`` speeds, each simulated by the in-process function on a worker. What
crosses to a worker is plain data: a :class:`~qfi_opt.robust.RobustProblem`, a run of grid
points' matrices, or the schedule without its model (CasADi objects do not pickle); the worker
rebuilds the model from its built-in name or file (its hash checked) and caches it.

**Same answers.** Cells are independent and :func:`~qfi_opt.robust.certify_cells` is a pure
function of one cell's data, and every speed of a batch is simulated on its own, so the results
with a cluster are those of the same call without one, to the last bit (the tests compare them
with exact equality), whatever ``chunk``. The grid points are different: their LMIs are one
block-diagonal Clarabel problem over all the points solved together, and a solve over fewer
points takes other interior-point steps, so a schedule in chunks of speeds differs from the
whole-grid one in the last bits of its gains and figures (every point still re-verified; e.g.
L moves by ~1e-8 relative). Hence ``chunk=None`` (the default, also with a client) keeps the
whole grid as one problem on the client, and a given ``chunk`` cuts the same runs with and
without a cluster: the same ``chunk`` gives the same schedule to the last bit.

**Streaming.** With ``stream=`` (a path or a :class:`Stream`), the cells' rows go to a Parquet
file as the chunks finish (in order; row groups of at least ``_stream.ROW_GROUP`` rows); the client keeps only the
summaries (per grid interval and per sub-box), so its memory is bounded by the chunk size times
the chunks in flight (:data:`IN_FLIGHT` per worker), not by the grid. The file is written to a
temporary name beside the target and renamed when complete: an interrupted run leaves nothing.
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .errors import InputError, ModelError, option

if TYPE_CHECKING:  # type-only: the real imports are lazy
    from .peaks import BatchPeaks
    from .robust import BoxCertificate, Cell, RobustCertificate, RobustProblem, UncertainBox
    from .schedule import Schedule
    from .sweep import BatchTrajectory

Array = NDArray[np.float64]

#: Cells per chunk when a client is given without ``chunk``.
DEFAULT_CELL_CHUNK = 32
#: Speeds per chunk of :func:`qfi_opt.simulate_batch` when a client is given without ``chunk``.
DEFAULT_SPEED_CHUNK = 16
#: Chunks kept in flight per worker (the client holds at most this many finished chunks).
IN_FLIGHT = 2
#: Seconds to wait for a scheduler before giving up.
CONNECT_TIMEOUT = 10.0
_LOCAL = "local:"

__all__ = ["Stream", "check_bulk", "cluster", "simulate_batch"]


def _dask() -> Any:
    """``dask.distributed``, or InputError saying how to install it."""
    try:
        import dask.distributed as dd
    except ImportError:  # pragma: no cover - the test extra installs it
        raise InputError(
            'running on a Dask cluster needs dask.distributed: pip install "qfi_opt[dask]"'
        ) from None
    return dd


# --- the checks, before any work -----------------------------------------------------------------
@dataclass(frozen=True)
class Stream:
    """Where the cells' rows are streamed: a Parquet ``path`` (replaced only with ``force``)."""

    path: Path
    force: bool = False

    @staticmethod
    def of(target: str | os.PathLike[str] | Stream) -> Stream:
        """A path or a Stream, checked: a new or (with ``force``) existing file, a folder that
        exists, a name ending in .parquet."""
        s = target if isinstance(target, Stream) else Stream(Path(target))
        p = Path(s.path)
        if p.suffix.lower() != ".parquet":
            raise InputError(f"{option('stream')} {p} must be a .parquet file")
        if p.is_dir():
            raise InputError(f"{option('stream')} {p} is a folder; give a file name")
        if not p.parent.is_dir():
            raise InputError(f"{option('stream')} {p}: the folder {p.parent} does not exist")
        if p.exists() and not s.force:
            raise InputError(
                f"{option('stream')} {p} already exists; pass {option('force')} to replace it"
            )
        try:
            import pyarrow  # noqa: F401
        except ImportError:  # pragma: no cover - the test extra installs it
            raise InputError(
                f'{option("stream")} needs pyarrow: pip install "qfi_opt[dask]"'
            ) from None
        return Stream(p, s.force)


def check_bulk(client: Any, chunk: int | None, stream: Any = None) -> Stream | None:
    """Validate ``client``, ``chunk`` and ``stream`` of a bulk entry point before any work."""
    if client is not None:
        dd = _dask()
        if not isinstance(client, dd.Client):
            raise InputError(
                f"{option('client')} must be a dask.distributed.Client; got {type(client).__name__}"
            )
    if chunk is not None and not (
        isinstance(chunk, int | np.integer) and not isinstance(chunk, bool) and chunk >= 1
    ):
        raise InputError(f"{option('chunk')} must be a positive whole number; got {chunk!r}")
    return None if stream is None else Stream.of(stream)


@contextlib.contextmanager
def cluster(address: str | None) -> Iterator[Any]:
    """A client for ``address`` (None: no cluster): ``local:N`` starts a LocalCluster of N worker
    processes (one thread each), closed on exit; anything else is a scheduler's address
    (``tcp://host:8786``). InputError when it cannot be reached."""
    if address is None:
        yield None
        return
    dd = _dask()
    text = address.strip()
    if text.startswith(_LOCAL):
        count = text[len(_LOCAL) :]
        if not count.isdigit() or int(count) < 1:
            raise InputError(f"{option('dask')} local:N needs N >= 1 workers; got {address!r}")
        with (
            dd.LocalCluster(
                n_workers=int(count),
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
            ) as lc,
            dd.Client(lc) as client,
        ):
            yield client
        return
    try:
        client = dd.Client(text, timeout=CONNECT_TIMEOUT)
    except (OSError, ValueError, TypeError) as exc:
        why = " ".join(str(exc).split()) or type(exc).__name__
        raise InputError(
            f"cannot reach the Dask scheduler at {address!r} ({why}); give a running "
            f"scheduler's address (tcp://HOST:8786) or local:N"
        ) from None
    with client:
        yield client


def spans(total: int, size: int) -> list[tuple[int, int]]:
    """[start, stop) index ranges of ``size`` covering range(total), in order."""
    return [(a, min(a + size, total)) for a in range(0, total, size)]


def _ordered(client: Any, fn: Callable[..., Any], jobs: Iterable[tuple[Any, ...]]) -> Iterator[Any]:
    """fn(*job) for each job, in order: in this process without a client, else on the workers
    with at most IN_FLIGHT chunks per worker submitted and not yet consumed."""
    if client is None:
        for job in jobs:
            yield fn(*job)
        return
    limit = IN_FLIGHT * max(1, len(client.scheduler_info().get("workers", {})))
    pending: deque[Any] = deque()
    it = iter(jobs)
    try:
        for job in it:
            pending.append(client.submit(fn, *job, pure=False))
            if len(pending) >= limit:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    finally:
        for f in pending:
            f.cancel()


# --- the cells of a robust certificate ------------------------------------------------------------
def cell_slice(grid: Array, box: UncertainBox, start: int, stop: int) -> list[Cell]:
    """Cells start..stop-1 of ``make_cells(grid, box)`` (interval-major), built from indices
    alone (no list of every cell)."""
    from .robust import Cell

    splits = box.splits
    nb = math.prod(splits)
    edges = [np.linspace(a, b, s + 1) for a, b, s in zip(box.lo, box.hi, splits, strict=True)]
    for e, a, b in zip(edges, box.lo, box.hi, strict=True):
        e[0], e[-1] = a, b  # the ends exactly, as UncertainBox.sub_boxes
    out = []
    for k in range(start, stop):
        i, b = divmod(k, nb)
        idx = np.unravel_index(b, splits)
        lo = np.array([edges[j][idx[j]] for j in range(len(splits))])
        hi = np.array([edges[j][idx[j] + 1] for j in range(len(splits))])
        out.append(Cell(float(grid[i]), float(grid[i + 1]), lo, hi))
    return out


def _certify_span(problem: RobustProblem, box: UncertainBox, start: int, stop: int) -> list[Any]:
    """The work of one chunk (on a worker): certify cells start..stop-1."""
    from .robust import certify_cells

    return certify_cells(problem, cell_slice(problem.grid, box, start, stop))


def _cell_count(problem: RobustProblem, box: UncertainBox) -> int:
    return (problem.grid.size - 1) * math.prod(box.splits)


def _chunks(problem: RobustProblem, box: UncertainBox, chunk: int | None, client: Any) -> Any:
    size = chunk or DEFAULT_CELL_CHUNK
    jobs = ((problem, box, a, b) for a, b in spans(_cell_count(problem, box), size))
    return _ordered(client, _certify_span, jobs)


def certify_box(
    problem: RobustProblem,
    box: UncertainBox,
    *,
    client: Any = None,
    chunk: int | None = None,
    stream: Stream | None = None,
) -> RobustCertificate:
    """The robust certificate of ``problem`` over ``box``, its cells certified in chunks (on
    ``client``'s workers when given); with ``stream`` the cells go to a Parquet file and the
    certificate keeps the summaries only (see the module docstring)."""
    from .robust import robust_certificate

    if stream is not None:
        from ._stream import streamed_certificate

        return streamed_certificate(problem, box, _chunks(problem, box, chunk, client), stream)

    def run(p: RobustProblem, cells: Sequence[Cell]) -> list[BoxCertificate]:
        return [r for part in _chunks(p, box, chunk, client) for r in part]

    return robust_certificate(problem, box, run=run)


# --- the grid points of a schedule ---------------------------------------------------------------
def _stacked(parts: Sequence[Any]) -> Any:
    """Per-point results of consecutive runs of grid points joined in grid order: arrays
    concatenated along their first axis, tuples joined, dataclasses field by field."""
    first = parts[0]
    if isinstance(first, np.ndarray):
        return np.concatenate(parts)
    if isinstance(first, tuple):
        return tuple(x for p in parts for x in p)
    fields = first.__dataclass_fields__
    return replace(first, **{k: _stacked([getattr(p, k) for p in parts]) for k in fields})


def _points_span(points: Any) -> tuple[Array, Array, Any]:
    """The work of one chunk of speeds (on a worker): K, L and the certificates there."""
    from .schedule.grid import certify_points

    return certify_points(points)


def chunked_points(
    points: Any, *, client: Any, chunk: int, progress: Callable[[float], None]
) -> tuple[Array, Array, Any]:
    """K, L and the certificates of every grid point of a schedule, in chunks of ``chunk``
    consecutive speeds (on ``client``'s workers when given), each chunk its own joint problem
    (its LMIs one block-diagonal Clarabel problem): the same chunks in this process and on a
    cluster, so the same results to the last bit. A constant observer gain (one L for the whole
    grid) is designed here from every chunk's K before the chunks are certified.
    ``progress(fraction of the chunks done)``."""
    runs = spans(points.A.shape[0], chunk)
    if points.observer == "constant":
        from .schedule.grid import _observer_gains

        K = np.concatenate([points.take(a, b).feedback() for a, b in runs])
        L = _observer_gains(points.A, points.B, points.Bw, K, "constant", points.opts)
        points = replace(points, K=K, L=L)
    parts = []
    for part in _ordered(client, _points_span, ((points.take(a, b),) for a, b in runs)):
        parts.append(part)
        progress(len(parts) / len(runs))
    return (
        _stacked([p[0] for p in parts]),
        _stacked([p[1] for p in parts]),
        _stacked([p[2] for p in parts]),
    )


# --- batches of simulations -----------------------------------------------------------------------
@lru_cache(maxsize=8)
def _model(source: str, sha256: str, values: tuple[tuple[str, float], ...]) -> Any:
    """The model of a schedule, rebuilt once per process from its name or file."""
    from .symbolic import load_model

    model = load_model(source, **dict(values))
    if sha256 and model.source_sha256 != sha256:
        raise ModelError(
            f"model {source} has changed since the schedule was made (its hash differs); "
            f"schedule it again"
        )
    return model


@dataclass(frozen=True, eq=False)
class _Portable:
    """A schedule without its CasADi model, and how to rebuild that model."""

    schedule: Any
    source: str
    sha256: str
    values: tuple[tuple[str, float], ...]

    @staticmethod
    def of(s: Schedule) -> _Portable:
        if not s.model.source:
            raise InputError(
                "a cluster rebuilds the model from its built-in name or file; this schedule's "
                "model has neither (load it with load_model(NAME_OR_FILE))"
            )
        values = tuple((k, float(v)) for k, v in s.model.values.items())
        bare = replace(s, model=None)  # type: ignore[arg-type]
        return _Portable(bare, s.model.source, s.model.source_sha256, values)

    def restore(self) -> Schedule:
        s: Schedule = replace(self.schedule, model=_model(self.source, self.sha256, self.values))
        return s


def _simulate_span(portable: _Portable, kwargs: dict[str, Any]) -> BatchTrajectory | BatchPeaks:
    """The work of one chunk of speeds (on a worker)."""
    from .sweep import simulate_batch as run

    out: BatchTrajectory | BatchPeaks = run(portable.restore(), **kwargs)
    return out


def _split_kwargs(kwargs: dict[str, Any], v: Array, a: int, b: int) -> dict[str, Any]:
    """The keyword arguments of speeds a..b-1: v, x0 and w_hat0 rows, a list of w sliced."""
    out = {**kwargs, "v": v[a:b]}
    for key in ("x0", "w_hat0"):
        val = kwargs.get(key)
        if val is not None and np.ndim(val) == 2:
            out[key] = np.asarray(val)[a:b]
    w = kwargs.get("w")
    if isinstance(w, list | tuple):
        out["w"] = list(w[a:b])
    return out


def _joined_trajectories(parts: Sequence[BatchTrajectory]) -> BatchTrajectory:
    """The chunks' trajectories as one batch (field by field, in speed order)."""
    from .sweep import BatchTrajectory

    first = parts[0]
    stacked = {
        k: np.concatenate([getattr(p, k) for p in parts])
        for k in ("v", "x", "w", "w_hat", "e", "u")
    }
    return BatchTrajectory(
        t=first.t,
        compensate=first.compensate,
        method=first.method,
        disturbances=tuple(d for p in parts for d in p.disturbances),
        **stacked,
    )


def _joined_peaks(parts: Sequence[BatchPeaks], size: int) -> BatchPeaks:
    """The chunks' peaks as one result (per-speed columns concatenated in speed order);
    ``chunk`` is the speeds simulated together: at most ``size``, the speeds of one task."""

    first = parts[0]
    columns = (
        "v", "peak_x", "peak_e", "error_ratio", "state_envelope_ratio", "state_ratio",
        "alpha_disturbance",
    )  # fmt: skip
    return replace(
        first,
        chunk=min(size, max(p.chunk for p in parts)),
        **{k: np.concatenate([getattr(p, k) for p in parts]) for k in columns},  # type: ignore[arg-type]
    )


def simulate_batch(
    schedule: Schedule,
    *,
    client: Any = None,
    chunk: int | None = None,
    keep: str = "all",
    **kwargs: Any,
) -> BatchTrajectory | BatchPeaks:
    """:func:`qfi_opt.simulate_batch` in chunks of ``chunk`` speeds (on ``client``'s workers
    when given): every speed is simulated on its own, so the result is that of one call. With
    keep="peaks" each worker returns only its chunk's per-speed peaks and envelope ratios, so
    neither the workers nor the client hold a trajectory of more than one chunk. The other
    inputs are those of :func:`qfi_opt.simulate_batch`, which checks them before calling this."""
    check_bulk(client, chunk)
    v = np.atleast_1d(np.asarray(kwargs["v"], dtype=np.float64))
    portable = _Portable.of(schedule)
    size = chunk or DEFAULT_SPEED_CHUNK
    jobs = (
        (portable, {**_split_kwargs(kwargs, v, a, b), "keep": keep}) for a, b in spans(v.size, size)
    )
    parts = list(_ordered(client, _simulate_span, jobs))
    if keep == "peaks":
        return _joined_peaks(parts, size)
    return _joined_trajectories(parts)


def temporary_beside(path: Path) -> Path:
    """A new temporary file name in ``path``'s folder (for an atomic rename onto ``path``)."""
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    return Path(name)
