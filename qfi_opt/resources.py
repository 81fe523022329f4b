"""The memory a request will need, estimated before any work, and refused when the machine lacks it.

A request that cannot fit (a grid of a billion speeds, a simulation of ten million samples, a
file of endless samples) should not allocate for a minute and then die: its size is known from the
arguments alone, so :func:`require` compares an estimate with the memory available and raises
:class:`~qfi_opt.errors.InputError` at once, saying how much it would need and what to change.

The estimates are deliberately simple products of the request's size and a cost per unit
measured on this implementation (see the constants); they only need to be right within a small
factor, since they guard against requests thousands of times too large. The memory available is
``MemAvailable`` of ``/proc/meminfo`` (elsewhere the physical memory), or the environment variable
``QFI_OPT_MEMORY_LIMIT`` (bytes, or with a suffix: ``512M``, ``4G``) when it is set.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from .errors import InputError

__all__ = [
    "BYTES_PER_SAMPLE_VALUE",
    "BYTES_PER_SPEED",
    "BYTES_PER_STATE4",
    "ENV_LIMIT",
    "available_bytes",
    "format_bytes",
    "require",
    "simulation_bytes",
    "state_lmi_bytes",
    "sweep_bytes",
]

#: the environment variable that sets the memory limit (bytes, or 512M, 4G, ...)
ENV_LIMIT = "QFI_OPT_MEMORY_LIMIT"
#: memory of one grid speed of a sweep (its design, certificates, rows and figures' data):
#: measured ~73 kB per speed for the 2-state four_wheel_steering (RSS of 20 vs 320 speeds)
BYTES_PER_SPEED = 64 * 1024
#: memory of one number of a simulated trajectory as ``simulate`` keeps and writes it (arrays,
#: the CSV and JSON text): measured ~280 bytes (RSS of 10^2 vs 10^5 samples, four_wheel_steering)
BYTES_PER_SAMPLE_VALUE = 256
#: memory per byte of a samples file read as numbers (text, lines, the parsed array)
BYTES_PER_FILE_BYTE = 16
#: memory of certifying an n-state plant per n^4 (the LMIs' variables grow as n^2, their dense
#: KKT systems as n^4): measured for random stable plants, peak RSS 0.15 GB at n = 10, 0.37 GB at
#: n = 20, 1.98 GB at n = 30, beyond 4.9 GB and growing by 50 MB/s at n = 60
BYTES_PER_STATE4 = 2300
_UNITS = {"": 1, "K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}


def _parse_size(text: str) -> int:
    body = text.strip().upper().removesuffix("B").removesuffix("I")
    unit = body[-1:] if body[-1:] in _UNITS and body[-1:] else ""
    try:
        value = float(body[: len(body) - len(unit)])
    except ValueError:
        raise InputError(
            f"{ENV_LIMIT}={text!r} is not a memory size; give bytes or e.g. 512M, 4G"
        ) from None
    if not (math.isfinite(value) and value > 0):
        raise InputError(f"{ENV_LIMIT}={text!r} must be a positive size, e.g. 4G")
    return int(value * _UNITS[unit])


def available_bytes() -> int:
    """Memory a run may use: ``QFI_OPT_MEMORY_LIMIT`` if set, else MemAvailable of the system."""
    limit = os.environ.get(ENV_LIMIT)
    if limit:
        return _parse_size(limit)
    try:
        for line in Path("/proc/meminfo").read_text(encoding="ascii").splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 2**62  # unknown: refuse nothing


def format_bytes(size: float) -> str:
    """``size`` in the largest unit below it: '64 kB', '3.2 GB', '1.1e+06 TB'."""
    for unit, scale in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if size >= scale:
            return f"{size / scale:.3g} {unit}"
    return f"{size:.0f} bytes"


def require(need: float, what: str, fix: str) -> None:
    """Raise InputError when ``need`` bytes exceed what is available.

    The message: "<what> needs about <need> of memory, more than the <available> available;
    <fix>".
    """
    have = available_bytes()
    if need > have:
        raise InputError(
            f"{what} needs about {format_bytes(need)} of memory, more than the "
            f"{format_bytes(have)} available; {fix}"
        )


def sweep_bytes(speeds: float) -> float:
    """Estimated memory of a sweep (or report) over ``speeds`` grid speeds."""
    return float(speeds) * BYTES_PER_SPEED


def most_speeds() -> int:
    """The largest grid a sweep may ask for on this machine."""
    return max(2, int(available_bytes() // BYTES_PER_SPEED))


def simulation_bytes(samples: float, values_per_sample: float, runs: float = 1.0) -> float:
    """Estimated memory of ``runs`` simulations of ``samples`` output times each."""
    return float(samples) * float(values_per_sample) * float(runs) * BYTES_PER_SAMPLE_VALUE


def state_lmi_bytes(n: int) -> float:
    """Estimated memory of certifying an n-state plant (the LMIs in the n x n matrix P of the
    closed loop and the bounds built on them): :data:`BYTES_PER_STATE4` n^4."""
    return BYTES_PER_STATE4 * float(n) ** 4


def file_bytes(size: float) -> float:
    """Estimated memory of reading a numeric text file of ``size`` bytes."""
    return float(size) * BYTES_PER_FILE_BYTE
