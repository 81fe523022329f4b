"""Certify a grid of speed x mass x cornering stiffness cells on a Dask LocalCluster against one
process: time, peak memory per process, and the projected cost per cell on a large cluster.

Run from the repository root::

    python benchmarks/bench_distributed.py                      # 10 intervals x 100 x 100 = 10^5 cells
    python benchmarks/bench_distributed.py --speeds 3 --splits 4 3   # 2 x 4 x 3 = 24 cells
    # 100 intervals x 32 x 32 = 102 400 small cells, 2 bisections, no refinement, 256 a chunk;
    # --probe 9 first certifies 9 chunks spread over the grid and projects the full run's time
    python benchmarks/bench_distributed.py --speeds 101 --splits 32 32 --depth 2 --refine 0 \
        --chunk 256 --probe 9
    # the same probe alone (a few seconds): is the full run affordable here?
    python benchmarks/bench_distributed.py --speeds 101 --splits 32 32 --depth 2 --refine 0 \
        --chunk 256 --probe 9 --probe-only

Model: ``four_wheel_steering``, the nominal schedule over ``--speeds`` speeds in [5, 60] m/s
(alpha = 0.1), uncertain m in [1300, 1800] kg and kf in [51200, 70400] N/rad cut into
``--splits`` sub-boxes, w_max = 1e-3, ``--depth`` bisections per cell (``--refine`` of them for
tighter bounds of proven pieces; default that of :class:`qfi_opt.robust.RobustOptions`). With
``--probe K``, K chunks spread evenly over the grid (cells of low and high speeds cost
differently) are certified first, in this process, for the CPU time per cell and the projected
time of the full run in one process and on the workers. The nominal schedule is
made once; then the cells (intervals x sub-boxes) are certified by
``qfi_opt.distributed.certify_box`` with ``--chunk`` cells per chunk, streamed to a Parquet file:

(a) in this process (no client), the model's functions built afresh first;
(b) on a LocalCluster of ``--workers`` worker processes (one thread each), started before the
    clock starts; the workers build the model's functions themselves (counted in the time).

Reported: wall time of each, the ratio, the workers' compute time per cell (from the task
stream), the client's CPU time per cell (its share: folding the summaries, writing the rows),
peak resident memory (VmHWM, reset just before) of this process in (a), of the client and of
each worker in (b); and the projection: on W workers the cells cost about
cells x (compute per cell) / W + one warm-up, until the client's CPU per cell is the bottleneck
(at W ~ compute per cell / client CPU per cell). The certificates of (a) and (b) are compared:
they must be identical. The machine is shared: compare within one run.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

# Before numpy: importing _common sets OPENBLAS_NUM_THREADS / OMP_NUM_THREADS unless they are set.
from _common import print_machine, proc_status_mib, reset_peak_rss

# isort: split

import argparse
import math
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

import qfi_opt
from qfi_opt import distributed
from qfi_opt.robust import RobustOptions, check_uncertain, robust_problem
from qfi_opt.robust.closed_loop import _functions

BOX = {"m": (1300.0, 1800.0), "kf": (51200.0, 70400.0)}


def _worker_reset() -> None:
    """reset_peak_rss on a worker (defined here: sent by value, _common is not on its path)."""
    with open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")


def _worker_peak() -> float:
    """VmHWM of a worker in MiB."""
    with open("/proc/self/status") as fh:
        return next(int(x.split()[1]) / 1024 for x in fh if x.startswith("VmHWM:"))


def _problem(args: argparse.Namespace) -> tuple[Any, Any]:
    model = qfi_opt.load_model("four_wheel_steering")
    grid = np.linspace(5.0, 60.0, args.speeds)
    s = qfi_opt.schedule(model, "v", grid, alpha=0.1)
    box = check_uncertain(model, "v", BOX, None, dict(zip(BOX, args.splits, strict=True)))
    more = {} if args.refine is None else {"refine": args.refine}
    options = RobustOptions(alpha=0.1, w_max=1e-3, depth=args.depth, **more)
    lyap = (s.points.closed_loop.P, s.points.observer.P)
    return robust_problem(s.model, "v", grid, (s.K, s.L), lyap, box, options), box


def _run(problem: Any, box: Any, client: Any, chunk: int, out: Path) -> tuple[Any, float, float]:
    """(certificate, wall s, client CPU s) of one streamed run."""
    path = out / f"cells-{'cluster' if client else 'here'}.parquet"
    t0, c0 = time.perf_counter(), time.process_time()
    rob = distributed.certify_box(
        problem, box, client=client, chunk=chunk, stream=distributed.Stream(path)
    )
    return rob, time.perf_counter() - t0, time.process_time() - c0


def _in_process(problem: Any, box: Any, chunk: int, out: Path) -> dict[str, Any]:
    _functions.cache_clear()  # the model's functions built afresh, as on a fresh worker
    reset_peak_rss()
    base = proc_status_mib("VmRSS")["VmRSS"]
    rob, wall, cpu = _run(problem, box, None, chunk, out)
    peak = proc_status_mib("VmHWM")["VmHWM"]
    return {"rob": rob, "wall": wall, "cpu": cpu, "peak": peak, "base": base}


def _on_cluster(problem: Any, box: Any, args: argparse.Namespace, out: Path) -> dict[str, Any]:
    import dask.distributed as dd

    with (
        dd.LocalCluster(
            n_workers=args.workers, threads_per_worker=1, processes=True, dashboard_address=None
        ) as lc,
        dd.Client(lc) as client,
    ):
        client.run(_worker_reset)
        cpu0 = client.run(time.process_time)
        reset_peak_rss()
        base = proc_status_mib("VmRSS")["VmRSS"]
        with dd.get_task_stream(client) as ts:
            rob, wall, cpu = _run(problem, box, client, args.chunk, out)
        peak = proc_status_mib("VmHWM")["VmHWM"]
        workers = client.run(_worker_peak)
        cpu1 = client.run(time.process_time)
    compute = sum(
        s["stop"] - s["start"]
        for t in ts.data
        if "certify_span" in str(t["key"])
        for s in t["startstops"]
        if s["action"] == "compute"
    )
    return {
        "rob": rob, "wall": wall, "cpu": cpu, "peak": peak, "base": base,
        "workers": sorted(workers.values()), "compute": compute,
        "worker_cpu": sum(cpu1[w] - cpu0[w] for w in cpu1),
    }  # fmt: skip


def _client_share(rob: Any, problem: Any, box: Any, chunk: int, out: Path) -> tuple[float, float]:
    """The client's own cost per cell, apart from any certification: 10^5 rows (copies of one
    summary) folded and streamed in chunks; (CPU s per cell, peak RSS MiB above the start)."""
    from dataclasses import replace

    from qfi_opt._stream import streamed_certificate

    big = replace(box, splits=(100, 100))
    grid = np.linspace(problem.grid[0], problem.grid[-1], 11)
    cells = 10 * 100 * 100
    row = rob.intervals[0]
    parts = ([row] * (min(a + chunk, cells) - a) for a in range(0, cells, chunk))
    reset_peak_rss()
    base = proc_status_mib("VmRSS")["VmRSS"]
    c0 = time.process_time()
    streamed_certificate(
        replace(problem, grid=grid), big, parts, distributed.Stream(out / "big.parquet")
    )
    cpu = (time.process_time() - c0) / cells
    return cpu, proc_status_mib("VmHWM")["VmHWM"] - base


def _probe(problem: Any, box: Any, args: argparse.Namespace, cells: int) -> float:
    """CPU seconds per cell over ``args.probe`` chunks spread evenly over the cells (after one
    untimed chunk that builds the model's functions); prints the projection of the full run."""
    from qfi_opt.robust import certify_cells

    certify_cells(problem, distributed.cell_slice(problem.grid, box, 0, 1))
    starts = np.linspace(0, max(0, cells - args.chunk), args.probe).round().astype(int)
    done, cpu, statuses = 0, 0.0, {}
    for a in starts:
        part = distributed.cell_slice(problem.grid, box, int(a), min(int(a) + args.chunk, cells))
        c0 = time.process_time()
        for r in certify_cells(problem, part):
            statuses[r.status] = statuses.get(r.status, 0) + 1
        cpu += time.process_time() - c0
        done += len(part)
    per = cpu / done
    print(f"probe: {done} cells in {args.probe} chunks of {args.chunk}: {per * 1e3:.2f} ms CPU per "
          f"cell ({', '.join(f'{n} {k}' for k, n in sorted(statuses.items()))}); the full "
          f"{cells} cells: ~{cells * per:.0f} s CPU in one process, ~{cells * per / args.workers:.0f}"
          f" s on {args.workers} workers with a core each")  # fmt: skip
    return per


def _same(a: Any, b: Any) -> bool:
    """The two certificates' plain data equal, but for the names of their files."""
    da, db = a.as_dict(), b.as_dict()
    for d in (da, db):
        d["why_not"] = d["why_not"].replace(d.pop("cells_file"), "FILE")
    return repr(da) == repr(db)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--speeds", type=int, default=11, help="grid speeds (intervals + 1)")
    p.add_argument("--splits", type=int, nargs=2, default=[100, 100], metavar=("M", "KF"))
    p.add_argument("--depth", type=int, default=8)
    p.add_argument("--refine", type=int, default=None, help="default RobustOptions' (8)")
    p.add_argument("--probe", type=int, default=0, metavar="K", help="probe K chunks first")
    p.add_argument("--probe-only", action="store_true", help="stop after the probe")
    p.add_argument("--chunk", type=int, default=distributed.DEFAULT_CELL_CHUNK)
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args()
    print_machine(("numpy", "casadi", "clarabel", "dask", "distributed", "pyarrow"),
                  lqr_backend=False, memory=True)  # fmt: skip
    print(f"load average {os.getloadavg()[0]:.1f} at start; {time.strftime('%Y-%m-%d %H:%M %Z')}")
    problem, box = _problem(args)
    cells = (args.speeds - 1) * math.prod(args.splits)
    print(f"{cells} cells = {args.speeds - 1} intervals x {args.splits[0]} x {args.splits[1]} "
          f"sub-boxes, depth {args.depth}, refine {problem.options.refine}, "
          f"chunk {args.chunk}")  # fmt: skip
    if args.probe:
        _probe(problem, box, args, cells)
    if args.probe_only:
        return
    with tempfile.TemporaryDirectory() as tmp:
        here = _in_process(problem, box, args.chunk, Path(tmp))
        there = _on_cluster(problem, box, args, Path(tmp))
        share, mem = _client_share(here["rob"], problem, box, args.chunk, Path(tmp))
    print(f"identical certificates: {_same(here['rob'], there['rob'])}; "
          f"certified {here['rob'].certified}")  # fmt: skip
    wall_cell = there["compute"] / cells
    cpu_cell = there["worker_cpu"] / cells
    print(f"(a) in-process: {here['wall']:.1f} s ({here['wall'] / cells * 1e3:.0f} ms/cell), "
          f"peak RSS {here['peak']:.0f} MiB (from {here['base']:.0f} MiB)")  # fmt: skip
    print(
        f"(b) LocalCluster x {args.workers}: {there['wall']:.1f} s "
        f"({there['wall'] / cells * 1e3:.0f} ms/cell); (a) / (b) = "
        f"{here['wall'] / there['wall']:.2f}; client peak RSS {there['peak']:.0f} MiB (from "
        f"{there['base']:.0f} MiB), workers {', '.join(f'{w:.0f}' for w in there['workers'])} MiB"
    )
    print(
        f"    per cell on a worker: {wall_cell * 1e3:.0f} ms wall in its tasks, "
        f"{cpu_cell * 1e3:.0f} ms CPU"
    )
    print(
        f"client share (10^5 rows folded and streamed, chunk {args.chunk}): "
        f"{share * 1e3:.3f} ms CPU/cell, peak RSS +{mem:.0f} MiB"
    )
    for W in (16, 128, 1024):
        t5 = 1e5 * cpu_cell / W
        print(f"    projected on {W} dedicated cores: 10^5 cells {t5:.0f} s, 10^6 cells "
              f"{10 * t5:.0f} s (+ one warm-up per worker)")  # fmt: skip
    print(f"    the client (one core) keeps up with about {cpu_cell / share:.0f} workers")


if __name__ == "__main__":
    main()
