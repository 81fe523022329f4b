"""Helpers shared by the benchmark scripts in this folder (not a benchmark itself).

Importing this module sets ``OPENBLAS_NUM_THREADS=1`` and ``OMP_NUM_THREADS=1`` unless the caller
has set them, so a script must import it before numpy (or anything that imports numpy). The
scripts are run as ``python benchmarks/<script>.py``; each puts its own folder on ``sys.path``
first, so ``import _common`` works from any working directory. This module imports no numpy.
"""

from __future__ import annotations

import os

# Single-threaded BLAS unless the caller says otherwise: the matrices here are tiny, and on a
# busy 2-core machine OpenBLAS worker threads waiting for a core made a 0.3 ms lqr take 16 ms.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import cProfile
import importlib.metadata
import io
import json
import platform
import pstats
import subprocess
import sys
import sysconfig
import time
from collections.abc import Callable
from typing import Any

GiB = 2**30

# the distributions whose versions print_machine reports by default
DISTS = ("numpy", "scipy", "cvxpy", "clarabel", "casadi", "control", "qfi_opt")


# --- machine and packages -----------------------------------------------------------------------


def print_machine(
    dists: tuple[str, ...] = DISTS, *, lqr_backend: bool = True, memory: bool = False
) -> None:
    """Print the Python version and platform, the BLAS thread settings and the CPU count (with
    ``memory``: MemTotal and MemAvailable), the versions of ``dists`` and (with ``lqr_backend``)
    the backend of ``control.lqr``."""
    print(f"python {platform.python_version()} on {platform.machine()}, {platform.system()}")
    env = (
        f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}, "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, os.cpu_count()={os.cpu_count()}"
    )
    if memory:
        env += (
            f", MemTotal {os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES') / GiB:.1f} GiB, "
            f"MemAvailable {mem_available() / GiB:.1f} GiB"
        )
    print(env)
    print(", ".join(f"{d} {importlib.metadata.version(d)}" for d in dists))
    if lqr_backend:
        try:
            import slycot  # noqa: F401

            backend = "slycot"
        except ImportError:
            backend = "scipy (no slycot)"
        print(f"control.lqr backend: {backend}")


# --- timing -------------------------------------------------------------------------------------


def interleaved(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, list[float]]:
    """Wall times [s] of each fn over ``repeats`` rounds (one call of each per round), after one
    untimed call of each."""
    for fn in fns.values():
        fn()
    out: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            out[name].append(time.perf_counter() - t0)
    return out


# --- cProfile -----------------------------------------------------------------------------------


def print_top_entries(
    pr: cProfile.Profile, top: int, *, width: int = 150, strip_cwd: bool = True
) -> None:
    """Print the header and the first ``top`` rows of pstats' table sorted by own time, indented
    by two spaces, with the site-packages prefix (and with ``strip_cwd`` the current directory)
    removed from the paths, each line cut at ``width`` characters."""
    buf = io.StringIO()
    pstats.Stats(pr, stream=buf).sort_stats("tottime").print_stats(top)
    lines = buf.getvalue().splitlines()
    start = next(i for i, line in enumerate(lines) if "ncalls" in line)
    purelib = sysconfig.get_paths()["purelib"] + "/"
    for line in lines[start : start + top + 1]:
        line = line.replace(purelib, "")
        if strip_cwd:
            line = line.replace(os.getcwd() + "/", "")
        print("  " + line[:width])


# --- memory: /proc and one subprocess per N -----------------------------------------------------


def proc_status_mib(*keys: str) -> dict[str, float]:
    """Fields of /proc/self/status in MiB (VmRSS: resident now; VmHWM: its peak)."""
    out = {}
    with open("/proc/self/status") as fh:
        for line in fh:
            key = line.split(":")[0]
            if key in keys:
                out[key] = int(line.split()[1]) / 1024
    return out


def reset_peak_rss() -> bool:
    """Reset VmHWM to the current RSS (Linux >= 4.0); False when not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def mem_available() -> int:
    """MemAvailable of /proc/meminfo in bytes; 0 when it is not there."""
    with open("/proc/meminfo") as fh:
        for line in fh:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return 0


def run_child(script: str, N: int, timeout: float) -> dict[str, Any] | None:
    """Run ``script --child N`` in a fresh interpreter and return its last stdout line (a JSON
    object) as a dict, with "wall" added (the subprocess's wall time, s). On a timeout or a
    failure, print a line saying so and return None."""
    cmd = [sys.executable, os.path.abspath(script), "--child", str(N)]
    t0 = time.perf_counter()
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        print(f"  N = {N}: killed after {timeout:.0f} s (no figure)")
        return None
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        print(f"  N = {N}: subprocess failed (rc {out.returncode}): {out.stderr.strip()[-400:]}")
        return None
    res: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    res["wall"] = wall
    return res
