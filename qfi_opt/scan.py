"""The time loop of :func:`qfi_opt.simulate_batch` (exact discretisation), compiled.

For N closed loops z' = Acl z + Bw w (z = [x; p], eq. (1)-(3) with w_hat = p + L x) discretised
exactly with w cubic between the samples, one output step is

    z_{i+1} = Phi z_i + Gam d_i,   d_i = [w_i, w'_i, 2 c2_i, 6 c3_i]

(d_i the Taylor coefficients of the cubic Hermite interpolant on step i). The recursion is
sequential in time, so numpy can only vectorise it over the speeds: T Python-level steps. This
module runs it as one C loop (over speeds, then time), fused with the outputs x, w_hat = p + L x,
e = w_hat - w (eq. (4)), u = K x + Kw w_hat (eq. (3)) and, for the bounded-memory path, the norms
||x(t)||, ||e(t)||.

The C source below is compiled once with the system C compiler (``$CC``, else ``cc``) into a
shared library cached under ``$QFI_OPT_CACHE`` (default ``$XDG_CACHE_HOME/qfi_opt``, else
``~/.cache/qfi_opt``), keyed by a hash of the source and the compiler, and loaded with ctypes.
Without a compiler (or with ``QFI_OPT_NO_CC=1``) :func:`scan` runs the same recursion in numpy,
vectorised over the speeds; both give the same results within rounding (the tests compare them).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = ["ScanOutputs", "backend", "scan", "scan_numpy"]

Array = NDArray[np.float64]

_SOURCE = r"""
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* One closed loop per speed k: z_{i+1} = Phi_k z_i + G_k [w_i; w'_i; w_{i+1}; w'_{i+1}]
   (G = Gam H, see qfi_opt/scan.py). */
/* n, nw, m are compile-time constants (-DQFI_N=.. -DQFI_NW=.. -DQFI_M=..): the small loops
   below unroll completely. */
#define n ((int64_t)QFI_N)
#define nw ((int64_t)QFI_NW)
#define m ((int64_t)QFI_M)

int qfi_scan(int64_t N, int64_t T, double c,
             const double *restrict Phi, const double *restrict Gam, const double *restrict L,
             const double *restrict K, const double *restrict Kw, const double *restrict W,
             const double *restrict D, const double *restrict z0,
             double *restrict x, double *restrict wh, double *restrict e, double *restrict u,
             double *restrict xn, double *restrict en)
{
    const int64_t nz = n + nw, nd = 4 * nw;
    const int64_t nloc = nz * nz + nz * nd + nw * n + m * n + m * nw + 2 * nz + nd + nw;
    double *buf = (double *)malloc(sizeof(double) * (size_t)nloc);
    if (buf == NULL) return 1;
    double *restrict P = buf, *restrict G = P + nz * nz, *restrict Lk = G + nz * nd;
    double *restrict Kk = Lk + nw * n, *restrict Kwk = Kk + m * n, *restrict z = Kwk + m * nw;
    double *restrict zn = z + nz, *restrict d = zn + nz, *restrict what = d + nd;
    for (int64_t k = 0; k < N; ++k) {
        memcpy(P, Phi + k * nz * nz, sizeof(double) * (size_t)(nz * nz));
        memcpy(G, Gam + k * nz * nd, sizeof(double) * (size_t)(nz * nd));
        memcpy(Lk, L + k * nw * n, sizeof(double) * (size_t)(nw * n));
        memcpy(Kk, K + k * m * n, sizeof(double) * (size_t)(m * n));
        memcpy(Kwk, Kw + k * m * nw, sizeof(double) * (size_t)(m * nw));
        memcpy(z, z0 + k * nz, sizeof(double) * (size_t)nz);
        const double *restrict Wk = W + k * T * nw, *restrict Dk = D + k * T * nw;
        for (int64_t i = 0; i < T; ++i) {
            if (i > 0) {
                const double *w0 = Wk + (i - 1) * nw, *m0 = Dk + (i - 1) * nw;
                for (int64_t q = 0; q < nw; ++q) {
                    d[q] = w0[q];
                    d[nw + q] = m0[q];
                    d[2 * nw + q] = w0[nw + q];
                    d[3 * nw + q] = m0[nw + q];
                }
                for (int64_t r = 0; r < nz; ++r) {
                    double s = 0.0;  /* the input part first: off the loop-carried chain */
                    for (int64_t j = 0; j < nd; ++j) s += G[r * nd + j] * d[j];
                    for (int64_t j = 0; j < nz; ++j) s += P[r * nz + j] * z[j];
                    zn[r] = s;
                }
                for (int64_t r = 0; r < nz; ++r) z[r] = zn[r];
            }
            const int64_t ki = k * T + i;
            double sx = 0.0, se = 0.0;
            for (int64_t j = 0; j < n; ++j) sx += z[j] * z[j];
            for (int64_t q = 0; q < nw; ++q) {
                double s = z[n + q];
                for (int64_t j = 0; j < n; ++j) s += Lk[q * n + j] * z[j];
                what[q] = s;
                double eq = s - Wk[i * nw + q];
                se += eq * eq;
            }
            if (x) {
                for (int64_t j = 0; j < n; ++j) x[ki * n + j] = z[j];
                for (int64_t q = 0; q < nw; ++q) wh[ki * nw + q] = what[q];
                for (int64_t q = 0; q < nw; ++q) e[ki * nw + q] = what[q] - Wk[i * nw + q];
                for (int64_t r = 0; r < m; ++r) {
                    double s = 0.0;
                    for (int64_t j = 0; j < n; ++j) s += Kk[r * n + j] * z[j];
                    for (int64_t q = 0; q < nw; ++q) s += c * Kwk[r * nw + q] * what[q];
                    u[ki * m + r] = s;
                }
            }
            if (xn) xn[ki] = sqrt(sx);
            if (en) en[ki] = sqrt(se);
        }
    }
    free(buf);
    return 0;
}
"""


@dataclass(frozen=True)
class ScanOutputs:
    """What one scan wrote: each (N, T, .) array, or None when not asked for."""

    x: Array | None
    w_hat: Array | None
    e: Array | None
    u: Array | None
    x_norm: Array | None
    e_norm: Array | None


_LIBS: dict[tuple[int, int, int], object] = {}  # (n, nw, m) -> ctypes function or why not


def _cache_dir() -> Path:
    root = os.environ.get("QFI_OPT_CACHE")
    if root:
        return Path(root)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "qfi_opt"


def _compiler() -> str | None:
    """The C compiler to use, or None (none found, or disabled by QFI_OPT_NO_CC=1)."""
    if os.environ.get("QFI_OPT_NO_CC", "") not in ("", "0"):
        return None
    return shutil.which(os.environ.get("CC") or "cc")


def _build(cc: str, dims: tuple[int, int, int]) -> Path:
    """The cached shared library for (n, nw, m), compiled now if it is not there (OSError on
    failure)."""
    flags = [f"-DQFI_{k}={d}" for k, d in zip(("N", "NW", "M"), dims, strict=True)]
    key = hashlib.sha256("\0".join([_SOURCE, cc, sys.platform, *flags]).encode()).hexdigest()
    folder = _cache_dir()
    lib = folder / f"scan-{dims[0]}-{dims[1]}-{dims[2]}-{key[:16]}.so"
    if lib.exists():
        return lib
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        src = Path(tmp) / "scan.c"
        src.write_text(_SOURCE, encoding="utf-8")
        out = Path(tmp) / "scan.so"
        cmd = [cc, "-std=c99", "-O3", "-shared", "-fPIC", *flags, "-o", str(out), str(src), "-lm"]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
        if res.returncode != 0 or not out.exists():
            raise OSError(f"{cc} failed: {res.stderr.strip()[-300:]}")
        os.replace(out, lib)  # atomic: a concurrent process sees no file or the whole file
    return lib


def _load(dims: tuple[int, int, int]) -> object:
    """The compiled qfi_scan for (n, nw, m), or a string saying why there is none."""
    if dims in _LIBS:
        return _LIBS[dims]
    cc = _compiler()
    result: object
    if cc is None:
        result = "no C compiler (cc not found, or QFI_OPT_NO_CC set)"
    else:
        try:
            fn = ctypes.CDLL(str(_build(cc, dims))).qfi_scan
            fn.restype = ctypes.c_int
            fn.argtypes = [ctypes.c_int64] * 2 + [ctypes.c_double] + [ctypes.c_void_p] * 14
            result = fn
        except (OSError, subprocess.SubprocessError) as exc:
            result = f"the C scan could not be built: {exc}"
    _LIBS[dims] = result
    return result


def backend(n: int = 2, nw: int = 1, m: int = 2) -> str:
    """ "c" when the compiled scan is used for these dimensions, else "numpy: <why>"."""
    lib = _load((n, nw, m))
    return "c" if not isinstance(lib, str) else f"numpy: {lib}"


def _ptr(a: Array | None) -> int | None:
    return None if a is None else a.ctypes.data


def _c(a: Array) -> Array:
    return np.ascontiguousarray(a, dtype=np.float64)


def scan(
    Phi: Array,
    Gam: Array,
    L: Array,
    K: Array,
    Kw: Array,
    W: Array,
    D: Array,
    z0: Array,
    h: float,
    compensate: bool,
    *,
    signals: bool = True,
    norms: bool = False,
) -> ScanOutputs:
    """Run the recursion for N speeds and T samples: Phi (N, nz, nz), Gam (N, nz, 4 nw),
    L (N, nw, n), K (N, m, n), Kw (N, m, nw), W and D (w and dw/dt, (N, T, nw)), z0 (N, nz).

    ``signals``: return x, w_hat, e, u; ``norms``: return ||x(t)||, ||e(t)|| ((N, T) each).
    The compiled loop when available (:func:`backend`), else :func:`scan_numpy`.
    """
    N, T, nw = W.shape
    n, m = L.shape[2], K.shape[1]
    fn = _load((n, nw, m))
    if isinstance(fn, str):
        return scan_numpy(Phi, Gam, L, K, Kw, W, D, z0, h, compensate, signals=signals, norms=norms)

    def out(*shape: int) -> Array:
        return np.empty(shape)

    x, wh, e, u = (
        (out(N, T, n), out(N, T, nw), out(N, T, nw), out(N, T, m)) if signals else (None,) * 4
    )
    xn, en = (out(N, T), out(N, T)) if norms else (None, None)
    ins = [_c(a) for a in (Phi, Gam @ hermite_map(nw, h), L, K, Kw, W, D, z0)]
    rc = fn(  # type: ignore[operator]
        N, T, 1.0 if compensate else 0.0,
        *(_ptr(a) for a in ins), *(_ptr(a) for a in (x, wh, e, u, xn, en)),
    )  # fmt: skip
    if rc != 0:
        raise MemoryError("the compiled scan could not allocate its work space")
    return ScanOutputs(x, wh, e, u, xn, en)


def hermite_map(nw: int, h: float) -> Array:
    """H with d = H [w_i; w'_i; w_{i+1}; w'_{i+1}] (d as in :func:`hermite`): (4 nw, 4 nw)."""
    c = np.array(
        [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [-6.0 / h**2, -4.0 / h, 6.0 / h**2, -2.0 / h],
            [12.0 / h**3, 6.0 / h**2, -12.0 / h**3, 6.0 / h**2],
        ]
    )
    return np.kron(c, np.eye(nw))


def hermite(W: Array, D: Array, h: float) -> Array:
    """d_i = [w_i, w'_i, 2 c2_i, 6 c3_i] of the cubic Hermite interpolant on each step: (N, T-1, 4 nw)."""
    w0, w1, m0, m1 = W[:, :-1], W[:, 1:], D[:, :-1], D[:, 1:]
    c2 = (3.0 * (w1 - w0) / h - 2.0 * m0 - m1) / h
    c3 = (2.0 * (w0 - w1) / h + m0 + m1) / h**2
    return np.concatenate([w0, m0, 2.0 * c2, 6.0 * c3], axis=2)


def scan_numpy(
    Phi: Array,
    Gam: Array,
    L: Array,
    K: Array,
    Kw: Array,
    W: Array,
    D: Array,
    z0: Array,
    h: float,
    compensate: bool,
    *,
    signals: bool = True,
    norms: bool = False,
) -> ScanOutputs:
    """:func:`scan` in numpy: a Python loop over time, vectorised over the speeds."""
    N, T, _ = W.shape
    n, nz = L.shape[2], Phi.shape[1]
    U = hermite(W, D, h) @ Gam.transpose(0, 2, 1)  # (N, T-1, nz)
    Z = np.empty((N, T, nz))
    Z[:, 0] = z0
    z = Z[:, 0]
    for i in range(T - 1):
        z = sum(Phi[:, :, j] * z[:, j, None] for j in range(nz)) + U[:, i]
        Z[:, i + 1] = z
    x = Z[:, :, :n]
    wh = Z[:, :, n:] + x @ L.transpose(0, 2, 1)
    e = wh - W
    xn, en = (np.linalg.norm(x, axis=2), np.linalg.norm(e, axis=2)) if norms else (None, None)
    if not signals:
        return ScanOutputs(None, None, None, None, xn, en)
    u = x @ K.transpose(0, 2, 1) + (wh @ Kw.transpose(0, 2, 1) if compensate else 0.0)
    return ScanOutputs(np.ascontiguousarray(x), wh, e, u, xn, en)
