"""Bounded memory for :func:`qfi_opt.simulate_batch`: the per-speed peaks result and the memory
arithmetic (what keep="all" needs, how many speeds one chunk of keep="peaks" takes).

``keep="all"`` returns every trajectory: N T (n + 3 nw + m) float64 numbers (x, w, w_hat, e, u)
plus dw/dt while they are computed; it is refused (InputError, before any work) when that
exceeds :data:`KEEP_ALL_FRACTION` of the available memory. ``keep="peaks"`` simulates chunks of
speeds whose work arrays take about :data:`CHUNK_BYTES`, keeping per speed only max_t ||x(t)||,
max_t ||e(t)|| (e = w_hat - w, eq. (4)) and the envelope ratios, so its memory is bounded
whatever N (a few arrays of N numbers).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import InputError

__all__ = ["CHUNK_BYTES", "KEEP_ALL_FRACTION", "BatchPeaks", "available_memory"]

Array = NDArray[np.float64]
GiB = float(2**30)

#: keep="all" is refused when it needs more than this fraction of the available memory.
KEEP_ALL_FRACTION = 0.5
#: keep="peaks": the work arrays of one chunk of speeds take about this many bytes.
CHUNK_BYTES = 64 * 2**20


@dataclass(frozen=True, eq=False)
class BatchPeaks:
    """Per-speed peaks of N simulated closed loops (``simulate_batch(..., keep="peaks")``).

    ``v`` (N,); ``peak_x`` and ``peak_e`` (N,): max over the output grid of ||x(t)|| and of
    ||e(t)||; ``error_ratio``: max_t ||e(t)|| / the envelope of eq. (8), ``state_envelope_ratio``:
    max_t ||x(t)|| / the certificate's state envelope, ``state_ratio``: max ||x|| after the
    transient / state_bound (as :meth:`qfi_opt.Trajectory.check`, against the certificate at
    ``alpha`` of the grid point the speed is on; nan for a speed between grid points or without
    an alpha); ``alpha_disturbance`` (N,): the disturbance's own alpha (nan when unknown).
    ``chunk``: speeds simulated per chunk; ``backend``: the time loop used (:mod:`qfi_opt.scan`).
    """

    t_final: float
    dt: float
    samples: int
    v: Array
    peak_x: Array
    peak_e: Array
    error_ratio: Array
    state_envelope_ratio: Array
    state_ratio: Array
    alpha_disturbance: Array
    alpha: float | None
    compensate: bool
    method: str
    chunk: int
    backend: str

    def as_columns(self) -> dict[str, Any]:
        """The per-speed columns as plain lists (for CSV/JSON output)."""
        names = ("v", "peak_x", "peak_e", "error_ratio", "state_envelope_ratio", "state_ratio")
        return {k: np.asarray(getattr(self, k)).tolist() for k in names}


def available_memory() -> int:
    """MemAvailable of /proc/meminfo in bytes (else the physical memory; else 4 GiB)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 4 * 2**30


def _per_sample(n: int, nw: int, m: int, method: str) -> int:
    """float64 numbers per speed and sample while keep="all" runs: the outputs x, w, w_hat, e, u,
    dw/dt, and (numpy time loop, integrator) the stacked states and inputs of the recursion."""
    nz = n + nw
    return n + 4 * nw + m + (2 * nz + 4 * nw if method != "exact-c" else 0)


def keep_all_bytes(N: int, T: int, n: int, nw: int, m: int, method: str) -> int:
    """Bytes keep="all" needs for N speeds and T samples (an estimate from above): the samples,
    and per speed the matrix exponential's temporaries (eight of the augmented generator)."""
    aug = n + 5 * nw
    return 8 * N * (T * _per_sample(n, nw, m, method) + 8 * aug * aug)


def check_fits(N: int, T: int, n: int, nw: int, m: int, method: str) -> None:
    """InputError, stating the memory needed, when keep="all" would not fit."""
    need = keep_all_bytes(N, T, n, nw, m, method)
    avail = available_memory()
    if need > KEEP_ALL_FRACTION * avail:
        raise InputError(
            f"keep='all' would need about {need / GiB:.3g} GiB for {N} speeds x {T} samples "
            f"(x, w, w_hat, e, u in float64), more than {KEEP_ALL_FRACTION:.0%} of the "
            f"{avail / GiB:.3g} GiB available; use keep='peaks' (per-speed peaks of ||x|| and "
            "||e||, computed chunk by chunk) or fewer speeds or samples"
        )


def chunk_speeds(T: int, n: int, nw: int, m: int) -> int:
    """Speeds per chunk of keep="peaks" so that its work arrays take about CHUNK_BYTES."""
    per_speed = 8 * T * (_per_sample(n, nw, m, "numpy") + 2)  # + the two norms
    return max(1, CHUNK_BYTES // per_speed)
