"""Time qfi_opt.simulate_batch against a python-control forced_response loop; check accuracy.

Run from the repository root::

    python benchmarks/bench_batch_sim.py           # full run (a few minutes; N = 10^5 included)
    python benchmarks/bench_batch_sim.py --quick   # small N, fewer repeats (under 30 s)

Model ``four_wheel_steering`` (n = 2, m = 2, nw = 1); a schedule over 56 speeds (1 m/s apart,
5..60 m/s, Q = I, R = 2 I, alpha = 0.1), simulated at N speeds ``np.linspace(5, 60, N)`` (most of
them between grid points, so the interpolated gains are used) with x0 = [0.01, 0], w_hat(0) = 0,
the disturbance ``crosswind:vw=10,gust=2,t0=1`` built at each speed's plant, t = 0, 0.01, ..., 10
(1001 samples). In one process and one run:

(a) ``qfi_opt.simulate_batch(schedule, v=speeds, x0=..., w=SPEC, t_final=10, dt=0.01)``,
    method "exact" (everything: the disturbance per speed, its samples, the discretisation, the
    outputs x, w, w_hat, e, u);
(b) the peer: the closed loops z' = Acl z + Bcl w, z = [x; p], assembled exactly as
    ``qfi_opt.sweep._discretise`` does (A, B, Bw from ``linearize_many``, K, Kw, L from
    ``schedule.gains_at``), then per speed ``control.ss(Acl, Bcl, I, 0)`` and
    ``control.forced_response(sys, T=t, U=w samples, X0=z0)``. The w samples are given to the peer
    precomputed (not timed), which favours the peer slightly.

(c) the bare numpy recursion z_{i+1} = Phi z_i + U_i over all speeds at once, with the batched
    exact discretisation (Phi, the Hermite input terms U) precomputed and not timed.

All are called once untimed, then timed alternately; the medians are compared (targets:
(a) / (b) <= 0.01, (a) / (c) <= 1). Then the options for the time loop alone (numpy, the C scan
of qfi_opt.scan, CasADi mapaccum as VM and as generated C, a modal FFT convolution).

Accuracy, at a handful of speeds: against scipy's ``solve_ivp`` (DOP853, rtol 1e-12, atol 1e-14
times each component's peak, integrated piecewise between the gust's kinks at t = 1 and 3 s,
w(t) evaluated exactly by the disturbance object), the max error of x relative to max |x| (and
of the estimation error e relative to max |e|) for qfi_opt exact, qfi_opt method="integrator"
and python-control. A second case with x0 = 0 (x driven by w alone) is included because with
x0 = [0.01, 0] the response to the (small) wind is invisible next to the initial transient.

Then the stages of simulate_batch (an instrumented pass, not part of the timings: wrappers
around ``sweep._per_speed``, ``_samples``, ``_exact``, ``expm_many``, ``Schedule.gains_at``,
``Schedule.plant_at`` and the ``SymbolicPlant.is_linear`` property; a target this version of
qfi_opt lacks is skipped and reported), a cProfile, the time per speed over N, and the peak memory for N = 10^4 and 10^5: a
fresh subprocess per N, VmHWM of /proc/self/status reset just before the call (``ru_maxrss`` is
not used: a spawned child inherits its parent's high-water mark on Linux).
"""

from __future__ import annotations

import os
import sys

# This script's folder first on sys.path, so that `_common` is found however the script is started.
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

# Before numpy: importing _common sets OPENBLAS_NUM_THREADS / OMP_NUM_THREADS unless they are set.
from _common import (
    GiB,
    interleaved,
    mem_available,
    print_machine,
    print_top_entries,
    proc_status_mib,
    reset_peak_rss,
    run_child,
)

# isort: split

import argparse
import cProfile
import importlib
import itertools
import json
import pstats
import resource
import statistics
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import control
import numpy as np
import scipy.integrate

import qfi_opt
from qfi_opt import scan as scan_mod
from qfi_opt.disturbances import parse_disturbance

sweep_mod: Any = importlib.import_module("qfi_opt.sweep")

MODEL = "four_wheel_steering"
V_LO, V_HI = 5.0, 60.0
GRID_N = 56  # schedule grid: 1 m/s apart
ALPHA = 0.1
SPEC = "crosswind:vw=10,gust=2,t0=1"
X0 = np.array([0.01, 0.0])
T_FINAL, DT = 10.0, 0.01
REF_RTOL, REF_ATOL_REL = 1e-12, 1e-14
MEM_TIMEOUT = 1200.0  # seconds allowed for one memory subprocess


def speeds(N: int) -> np.ndarray:
    return np.linspace(V_LO, V_HI, N)


def time_grid() -> np.ndarray:
    return np.linspace(0.0, T_FINAL, round(T_FINAL / DT) + 1)


def make_schedule() -> Any:
    model = qfi_opt.load_model(MODEL)
    return qfi_opt.schedule(
        model, "v", speeds(GRID_N), Q=np.eye(model.n), R=2.0 * np.eye(model.m), alpha=ALPHA
    )


def run_qfi(s: Any, v: np.ndarray, x0: np.ndarray = X0, method: str = "exact") -> Any:
    return qfi_opt.simulate_batch(s, v=v, x0=x0, w=SPEC, t_final=T_FINAL, dt=DT, method=method)


# --- the peer -------------------------------------------------------------------------------------


def closed_loops(s: Any, v: np.ndarray, x0: np.ndarray = X0) -> tuple[np.ndarray, ...]:
    """Acl (N, nz, nz), Bcl (N, nz, nw), z0 (N, nz) of z' = Acl z + Bcl w, z = [x; p], built as
    qfi_opt.sweep._discretise builds them (compensate=True, w_hat(0) = 0 so p(0) = -L x0)."""
    model = s.model
    n, nw = model.n, model.nw
    N = v.size
    A, B, Bw = model.linearize_many(v=v)
    K, Kw, L = s.gains_at(v)
    Ku = K + Kw @ L  # u = Ku x + Kw p
    Acl = np.zeros((N, n + nw, n + nw))
    Acl[:, :n, :n] = A + B @ Ku
    Acl[:, :n, n:] = B @ Kw
    Acl[:, n:, :n] = -L @ Bw @ L - L @ A - L @ B @ Ku
    Acl[:, n:, n:] = -L @ Bw - L @ B @ Kw
    Bcl = np.zeros((N, n + nw, nw))
    Bcl[:, :n] = Bw
    z0 = np.zeros((N, n + nw))
    z0[:, :n] = x0
    z0[:, n:] = -np.einsum("nij,j->ni", L, x0)
    return Acl, Bcl, z0, L


def w_samples(s: Any, v: np.ndarray, t: np.ndarray) -> np.ndarray:
    """w(t) at the samples for each speed, from the disturbance objects: (N, T, nw)."""
    return np.stack([parse_disturbance(SPEC, s.plant_at(float(vk)))(t) for vk in v])


class Peer:
    """The python-control loop; accumulates the time in control.ss and in forced_response."""

    def __init__(self) -> None:
        self.t_ss = 0.0
        self.t_fr = 0.0

    def __call__(self, s: Any, v: np.ndarray, W: np.ndarray, t: np.ndarray) -> np.ndarray:
        Acl, Bcl, z0, _ = closed_loops(s, v)
        nz, nw = Acl.shape[1], Bcl.shape[2]
        C, D = np.eye(nz), np.zeros((nz, nw))
        out = np.empty((v.size, t.size, nz))
        for k in range(v.size):
            t0 = time.perf_counter()
            sys_k = control.ss(Acl[k], Bcl[k], C, D)
            t1 = time.perf_counter()
            r = control.forced_response(sys_k, T=t, U=W[k].T, X0=z0[k])
            self.t_fr += time.perf_counter() - t1
            self.t_ss += t1 - t0
            out[k] = np.asarray(r.states).T
        return out


# --- the reference ------------------------------------------------------------------------------


def _breaks(dist: Any) -> list[float]:
    pts = {0.0, T_FINAL}
    t0, dur = getattr(dist, "t0", None), getattr(dist, "duration", None)
    for b in (t0, None if t0 is None or dur is None else t0 + dur):
        if b is not None and 0.0 < b < T_FINAL:
            pts.add(float(b))
    return sorted(pts)


def _integrate(
    Acl: np.ndarray,
    Bcl: np.ndarray,
    z0: np.ndarray,
    dist: Any,
    t: np.ndarray,
    rtol: float,
    atol: Any,
) -> np.ndarray:
    def f(tt: float, z: np.ndarray) -> np.ndarray:
        return Acl @ z + Bcl @ np.asarray(dist(tt), dtype=np.float64)

    Z = np.empty((t.size, z0.size))
    Z[0] = z0
    y = z0.copy()
    br = _breaks(dist)
    for a, b in itertools.pairwise(br):
        sol = scipy.integrate.solve_ivp(
            f, (a, b), y, method="DOP853", rtol=rtol, atol=atol, dense_output=True
        )
        if not sol.success:
            raise RuntimeError(f"reference integration failed on [{a}, {b}]: {sol.message}")
        sel = (t > a) & (t <= b)
        Z[sel] = sol.sol(np.clip(t[sel], a, b)).T
        y = sol.y[:, -1]
    return Z


def reference(s: Any, vk: float, x0: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """z(t) by DOP853 (rtol 1e-12, atol 1e-14 x each component's peak), the exact w(t), and the
    same run at rtol 1e-10 (atol 100x larger) as a convergence check."""
    Acl, Bcl, z0, L = closed_loops(s, np.array([vk]), x0)
    dist = parse_disturbance(SPEC, s.plant_at(vk))
    w = np.asarray(dist(t), dtype=np.float64)
    scale0 = max(float(np.abs(z0).max()), float(np.abs(w).max()), 1e-300)
    loose0 = _integrate(Acl[0], Bcl[0], z0[0], dist, t, 1e-10, 1e-12 * scale0)
    peak = np.maximum(np.abs(loose0).max(axis=0), 1e-300)
    tight = _integrate(Acl[0], Bcl[0], z0[0], dist, t, REF_RTOL, REF_ATOL_REL * peak)
    loose = _integrate(Acl[0], Bcl[0], z0[0], dist, t, 1e-10, 100 * REF_ATOL_REL * peak)
    return tight, loose, w, L[0]


def rel_err(a: np.ndarray, ref: np.ndarray) -> float:
    return float(np.abs(a - ref).max() / np.abs(ref).max())


# --- instrumentation ------------------------------------------------------------------------------

_MISSING = object()

# (owner, attribute, key): the internals of simulate_batch that are timed. A target this version
# of qfi_opt does not have is skipped (and reported).
STAGE_TARGETS: tuple[tuple[Any, str, str], ...] = (
    (sweep_mod, "_per_speed", "_per_speed"),
    (sweep_mod, "_samples", "_samples"),
    (sweep_mod, "_exact", "_exact"),
    (sweep_mod, "expm_many", "expm_many"),
    (qfi_opt.Schedule, "gains_at", "Schedule.gains_at"),
    (qfi_opt.Schedule, "plant_at", "Schedule.plant_at"),
    (qfi_opt.SymbolicPlant, "is_linear", "SymbolicPlant.is_linear"),
)


class Stages:
    """Time of each wrapped internal: in total, and by the wrapped function it was called from."""

    def __init__(self) -> None:
        self.acc: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.nested: dict[tuple[str | None, str], float] = defaultdict(float)
        self.present: set[str] = set()
        self.skipped: list[str] = []
        self._stack: list[str] = []

    def top(self, key: str) -> float:
        """Time of ``key`` not inside another wrapped function."""
        return self.nested[(None, key)]

    def inside(self, parent: str, key: str) -> float:
        return self.nested[(parent, key)]

    def _wrap(self, fn: Any, key: str) -> Any:
        def wrapper(*a: Any, **kw: Any) -> Any:
            parent = self._stack[-1] if self._stack else None
            self._stack.append(key)
            t = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                dt = time.perf_counter() - t
                self._stack.pop()
                self.acc[key] += dt
                self.calls[key] += 1
                self.nested[(parent, key)] += dt

        return wrapper

    @contextmanager
    def installed(self) -> Iterator[None]:
        saved: list[tuple[Any, str, Any]] = []
        for owner, name, key in STAGE_TARGETS:
            if not hasattr(owner, name):
                self.skipped.append(f"{owner.__name__}.{name}")
                continue
            own = vars(owner).get(name, _MISSING)
            saved.append((owner, name, own))
            if isinstance(own, property) and own.fget is not None:
                setattr(owner, name, property(self._wrap(own.fget, key)))
            else:
                setattr(owner, name, self._wrap(getattr(owner, name), key))
            self.present.add(key)
        try:
            yield
        finally:
            for owner, name, own in reversed(saved):
                if own is _MISSING:
                    delattr(owner, name)
                else:
                    setattr(owner, name, own)


def print_stages(s: Any, v: np.ndarray, runs: int) -> None:
    results = []
    for _ in range(runs):
        st = Stages()
        with st.installed():
            t0 = time.perf_counter()
            run_qfi(s, v)
            total = time.perf_counter() - t0
        results.append((total, st))
    results.sort(key=lambda r: r[0])
    total, st = results[len(results) // 2]
    c = st.calls
    print()
    print(
        f"Stages of simulate_batch at N = {v.size} (instrumented, {runs} runs, the run with the "
        "median total; not part of the timings). ms and share:"
    )
    if st.skipped:
        print("  SKIPPED (not in this qfi_opt, so not timed; rows built on them omitted):")
        print("    " + ", ".join(st.skipped))

    def row(label: str, sec: float, indent: int = 0, calls: int | None = None) -> None:
        cc = f"{calls:>6}" if calls is not None else " " * 6
        print(f"{'  ' * indent + label:<56} {cc} {1e3 * sec:9.2f} {100 * sec / total:6.1f}%")

    def have(*keys: str) -> bool:
        return all(k in st.present for k in keys)

    print(f"{'stage':<56} {'calls':>6} {'ms':>9} {'share':>7}")
    print("-" * 80)
    accounted = 0.0
    if have("_per_speed"):
        ps = st.top("_per_speed")
        accounted += ps
        row("_per_speed (the disturbance at each speed)", ps)
        if have("Schedule.plant_at"):
            pa = st.inside("_per_speed", "Schedule.plant_at")
            row("Schedule.plant_at (model.linearize per speed)", pa, 1, c["Schedule.plant_at"])
            row("parse_disturbance, crosswind amplitudes etc.", ps - pa, 1)
    if have("_samples"):
        sa = st.top("_samples")
        accounted += sa
        row("_samples (w, dw/dt by one CasADi map; keys, stack)", sa)
    if have("_exact"):
        ex = st.top("_exact")
        accounted += ex
        row("_exact", ex)
        if have("expm_many"):
            em = st.inside("_exact", "expm_many")
            row("expm_many (augmented generator, all speeds)", em, 1, c["expm_many"])
            row("rest: closed loop, Hermite map, the time loop (qfi_opt.scan)", ex - em, 1)
    if have("SymbolicPlant.is_linear"):
        il = st.top("SymbolicPlant.is_linear")
        accounted += il
        row("SymbolicPlant.is_linear (CasADi Jacobian check)", il, 0, c["SymbolicPlant.is_linear"])
    row("rest: range check, outputs w_hat, u, e", total - accounted)
    row("total", total)
    if have("Schedule.gains_at"):
        row(
            "(Schedule.gains_at, all calls, inside the rows above)",
            st.acc["Schedule.gains_at"],
            0,
            c["Schedule.gains_at"],
        )


def print_profile(s: Any, v: np.ndarray, top: int) -> None:
    run_qfi(s, v)
    pr = cProfile.Profile()
    pr.enable()
    run_qfi(s, v)
    pr.disable()
    raw: dict[Any, Any] = pstats.Stats(pr).stats  # type: ignore[attr-defined]
    total = max(val[3] for key, val in raw.items() if key[2] == "simulate_batch")
    print()
    print(
        f"cProfile of one simulate_batch at N = {v.size} ({1e3 * total:.0f} ms under the "
        f"profiler). Top {top} by own time:"
    )
    print_top_entries(pr, top)


# --- memory: one subprocess per N ---------------------------------------------------------------


def vm_size() -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


def child(N: int) -> int:
    """One simulate_batch at N speeds; print a JSON line with the time and the peak RSS.

    The address space is capped at (current size + 85 % of the available memory), so a run that
    does not fit fails with MemoryError instead of waking the OOM killer.
    """
    cap = vm_size() + int(0.85 * mem_available())
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
    s = make_schedule()
    v = speeds(N)
    before = proc_status_mib("VmRSS")["VmRSS"]
    reset = reset_peak_rss()
    t0 = time.perf_counter()
    try:
        tr = run_qfi(s, v)
    except MemoryError:
        print(json.dumps({"N": N, "error": "MemoryError", "cap_GiB": cap / GiB}))
        return 0
    seconds = time.perf_counter() - t0
    peak = proc_status_mib("VmHWM")["VmHWM"]
    out_bytes = sum(getattr(tr, k).nbytes for k in ("x", "w", "w_hat", "e", "u"))
    print(
        json.dumps(
            {
                "N": N,
                "seconds": seconds,
                "rss_before_MiB": before,
                "peak_MiB": peak,
                "peak_reset": reset,
                "result_MiB": out_bytes / 2**20,
                "cap_GiB": cap / GiB,
            }
        )
    )
    return 0


# --- the bare numpy recursion (the issue's second peer) and the options for the time loop ------


def discretised(s: Any, v: np.ndarray) -> dict[str, Any]:
    """Everything the time loop needs, precomputed (not timed): Phi, Gam, the Hermite terms
    U = Gam d (for the recursion), w, dw/dt, the gains and z0, exactly as simulate_batch has them."""
    t = time_grid()
    h = float(t[1] - t[0])
    gains = s.gains_at(v)
    K, Kw, L = gains
    W, D = sweep_mod._samples(sweep_mod._per_speed(SPEC, s, v), t)
    Phi, Gam = sweep_mod._discretise(s, v, h, True, gains)
    n = s.model.n
    z0 = np.zeros((v.size, Phi.shape[1]))
    z0[:, :n] = X0
    z0[:, n:] = -np.einsum("nij,j->ni", L, X0)
    U = scan_mod.hermite(W, D, h) @ Gam.transpose(0, 2, 1)
    return {
        "Phi": Phi,
        "Gam": Gam,
        "U": U,
        "W": W,
        "D": D,
        "z0": z0,
        "K": K,
        "Kw": Kw,
        "L": L,
        "h": h,
    }


def numpy_recursion(p: dict[str, Any]) -> np.ndarray:
    """z_{i+1} = Phi z_i + U_i for all speeds at once, one numpy step per sample: Z (N, T, nz)."""
    Phi, U = p["Phi"], p["U"]
    N, nz = Phi.shape[0], Phi.shape[1]
    Z = np.empty((N, U.shape[1] + 1, nz))
    z = Z[:, 0] = p["z0"]
    for i in range(U.shape[1]):
        z = sum(Phi[:, :, j] * z[:, j, None] for j in range(nz)) + U[:, i]
        Z[:, i + 1] = z
    return Z


def c_scan(p: dict[str, Any], norms: bool = False) -> Any:
    return scan_mod.scan(
        p["Phi"], p["Gam"], p["L"], p["K"], p["Kw"], p["W"], p["D"], p["z0"], p["h"], True,
        signals=not norms, norms=norms,
    )  # fmt: skip


def casadi_mapaccum(p: dict[str, Any], codegen: bool) -> tuple[Any, float]:
    """z_{i+1} = Phi z_i + U_i as CasADi's mapaccum over time, mapped over the speeds (MX), as
    CasADi's virtual machine or generated C compiled with cc -O3; returns (call, build seconds)."""
    import subprocess
    import tempfile

    import casadi as ca

    N, Tm1, nz = p["U"].shape
    z, u, P = ca.SX.sym("z", nz), ca.SX.sym("u", nz), ca.SX.sym("P", nz, nz)
    acc = ca.Function("step", [z, u, P], [ca.mtimes(P, z) + u]).mapaccum("acc", Tm1)
    zz, UU, PP = ca.MX.sym("z", nz), ca.MX.sym("U", nz, Tm1), ca.MX.sym("P", nz, nz)
    one = ca.Function("one", [zz, UU, PP], [acc(zz, UU, ca.repmat(PP, 1, Tm1))])
    f = one.map(N)
    t0 = time.perf_counter()
    if codegen:
        folder = tempfile.mkdtemp()
        cg = ca.CodeGenerator("scanf.c")
        cg.add(f)
        cg.generate(folder + "/")
        lib = folder + "/scanf.so"
        subprocess.run(
            ["cc", "-O3", "-shared", "-fPIC", "-o", lib, folder + "/scanf.c"], check=True
        )
        f = ca.external(f.name(), lib)
    build = time.perf_counter() - t0
    Pin = np.hstack(list(p["Phi"]))
    Uin = p["U"].transpose(2, 0, 1).reshape(nz, N * Tm1)
    z0 = p["z0"].T

    def call() -> np.ndarray:
        return np.array(f(z0, Uin, Pin))

    return call, build


def fft_convolution(p: dict[str, Any]) -> np.ndarray:
    """The closed form z_k = Phi^k z0 + sum_j Phi^(k-1-j) U_j in the modal coordinates of each
    Phi (eigendecomposition), the sums as FFT convolutions (scipy.signal.fftconvolve)."""
    import scipy.signal

    Phi, U, z0 = p["Phi"], p["U"], p["z0"]
    lam, V = np.linalg.eig(Phi)  # (N, nz), (N, nz, nz)
    Vi = np.linalg.inv(V)
    T = U.shape[1] + 1
    powers = lam[:, :, None] ** np.arange(T)  # (N, nz, T)
    y0 = np.einsum("nij,nj->ni", Vi, z0)
    Uy = np.einsum("nij,ntj->nit", Vi, U)  # (N, nz, T-1)
    conv = scipy.signal.fftconvolve(Uy, powers[:, :, : T - 1], axes=2)[:, :, : T - 1]
    Y = powers * y0[:, :, None]
    Y[:, :, 1:] += conv
    return np.einsum("nij,njt->nti", V, Y).real


def print_scan_options(s: Any, v: np.ndarray, rounds: int) -> None:
    p = discretised(s, v)
    ref = numpy_recursion(p)
    n = s.model.n
    print()
    print(
        f"The time loop alone at N = {v.size} (discretisation precomputed, not timed), median of "
        f"{rounds} alternating rounds; error = max |x - x_recursion| / max |x_recursion|:"
    )
    mx_vm, _ = casadi_mapaccum(p, codegen=False)
    mx_cg, build = casadi_mapaccum(p, codegen=True)
    fns = {
        "numpy recursion (one numpy step per sample)": lambda: numpy_recursion(p),
        "qfi_opt.scan, C (outputs x, w_hat, e, u)": lambda: c_scan(p),
        "qfi_opt.scan, C (norms only, keep='peaks')": lambda: c_scan(p, norms=True),
        "CasADi mapaccum + map, virtual machine": mx_vm,
        f"CasADi mapaccum + map, generated C (-O3; build {build:.1f} s)": mx_cg,
        "closed form: modal FFT convolution": lambda: fft_convolution(p),
    }
    times = interleaved(fns, rounds)
    base = statistics.median(times["numpy recursion (one numpy step per sample)"])
    print(f"{'':<64} {'median ms':>10} {'/ numpy':>8} {'error':>9}")
    for name, fn in fns.items():
        out = fn()
        if isinstance(out, np.ndarray) and out.ndim == 2:  # CasADi: (nz, N (T-1))
            N, Tm1, nz = p["U"].shape
            out = out.reshape(nz, N, Tm1).transpose(1, 2, 0)[:, :, :n]
            err = rel_err(out, ref[:, 1:, :n])
        elif isinstance(out, np.ndarray):
            err = rel_err(out[:, :, :n], ref[:, :, :n])
        elif out.x is not None:
            err = rel_err(out.x, ref[:, :, :n])
        else:
            err = float(
                np.abs(out.x_norm - np.linalg.norm(ref[:, :, :n], axis=2)).max()
                / np.abs(ref[:, :, :n]).max()
            )
        med = statistics.median(times[name])
        print(f"{name:<64} {1e3 * med:10.1f} {med / base:8.3f} {err:9.1e}")


def child_peaks(N: int) -> int:
    """simulate_batch(..., keep="peaks") at N speeds in this fresh process: a JSON line with the
    time, VmHWM (peak RSS since the process started, not reset) and ru_maxrss."""
    s = make_schedule()
    v = speeds(N)
    before = proc_status_mib("VmRSS")["VmRSS"]
    t0 = time.perf_counter()
    pk = qfi_opt.simulate_batch(s, v=v, x0=X0, w=SPEC, t_final=T_FINAL, dt=DT, keep="peaks")
    seconds = time.perf_counter() - t0
    print(
        json.dumps(
            {
                "N": N,
                "seconds": seconds,
                "rss_before_MiB": before,
                "peak_MiB": proc_status_mib("VmHWM")["VmHWM"],
                "ru_maxrss_MiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "chunk": pk.chunk,
                "backend": pk.backend,
                "max_peak_x": float(pk.peak_x.max()),
                "max_peak_e": float(pk.peak_e.max()),
                "ratios_at": int(np.isfinite(pk.error_ratio).sum()),
                "max_error_ratio": float(np.nanmax(pk.error_ratio)),
            }
        )
    )
    return 0


def print_peaks_memory(N: int) -> None:
    import subprocess

    cmd = [sys.executable, os.path.abspath(__file__), "--child-peaks", str(N)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=MEM_TIMEOUT, check=False)
    print()
    if out.returncode != 0:
        print(f"keep='peaks' at N = {N}: subprocess failed: {out.stderr.strip()[-400:]}")
        return
    r = json.loads(out.stdout.strip().splitlines()[-1])
    verdict = "met" if r["peak_MiB"] <= 1.5 * 1024 else "MISSED"
    print(
        f"keep='peaks' at N = {N} speeds x {time_grid().size} samples (fresh subprocess, "
        f"{r['backend']}, {r['chunk']} speeds a chunk): {r['seconds']:.1f} s, peak RSS "
        f"(VmHWM since start) {r['peak_MiB']:.0f} MiB, ru_maxrss {r['ru_maxrss_MiB']:.0f} MiB, "
        f"before the call {r['rss_before_MiB']:.0f} MiB; target <= 1536 MiB: {verdict}"
    )
    print(
        f"  max peak ||x|| {r['max_peak_x']:.3e}, max peak ||e|| {r['max_peak_e']:.3e}; envelope "
        f"ratios at the {r['ratios_at']} speeds on the grid, largest {r['max_error_ratio']:.3g}"
    )


# --- main ---------------------------------------------------------------------------------------


def accuracy(s: Any, acc_speeds: list[float], t: np.ndarray) -> None:
    print()
    print(
        "Accuracy against solve_ivp DOP853 (rtol 1e-12, atol 1e-14 x component peak, piecewise "
        "at the gust's kinks):"
    )
    print(
        "  err x = max |x - x_ref| / max |x_ref|; err e likewise for e = w_hat - w; "
        "'ref 1e-10' = the same reference at rtol 1e-10 (its distance to the tight one)"
    )
    n = s.model.n
    for label, x0 in (("x0 = [0.01, 0]", X0), ("x0 = 0 (x driven by w alone)", np.zeros(n))):
        v = np.asarray(acc_speeds)
        tr_ex = run_qfi(s, v, x0)
        tr_in = run_qfi(s, v, x0, "integrator")
        W = w_samples(s, v, t)
        Acl, Bcl, z0, _ = closed_loops(s, v, x0)
        print()
        print(f"{label}:")
        hdr = (
            f"{'v m/s':>6} {'max|x|':>9} {'max|e|':>9} {'ref 1e-10':>9} | {'exact x':>9} "
            f"{'integr x':>9} {'p-ctrl x':>9} | {'exact e':>9} {'integr e':>9} {'p-ctrl e':>9}"
        )
        print(hdr)
        print("-" * len(hdr))
        worst: dict[str, float] = defaultdict(float)
        for k, vk in enumerate(v):
            ref, loose, w, Lk = reference(s, float(vk), x0, t)
            sys_k = control.ss(Acl[k], Bcl[k], np.eye(Acl.shape[1]), np.zeros(Bcl.shape[1:]))
            pc = np.asarray(control.forced_response(sys_k, T=t, U=W[k].T, X0=z0[k]).states).T
            x_ref = ref[:, :n]
            e_ref = ref[:, n:] + x_ref @ Lk.T - w

            def e_of(z: np.ndarray, Lk: np.ndarray = Lk, w: np.ndarray = w) -> np.ndarray:
                return z[:, n:] + z[:, :n] @ Lk.T - w

            errs = {
                "ref": rel_err(loose[:, :n], x_ref),
                "exact x": rel_err(tr_ex.x[k], x_ref),
                "integr x": rel_err(tr_in.x[k], x_ref),
                "p-ctrl x": rel_err(pc[:, :n], x_ref),
                "exact e": rel_err(tr_ex.e[k], e_ref),
                "integr e": rel_err(tr_in.e[k], e_ref),
                "p-ctrl e": rel_err(e_of(pc), e_ref),
            }
            for key, val in errs.items():
                worst[key] = max(worst[key], val)
            print(
                f"{vk:6.2f} {np.abs(x_ref).max():9.2e} {np.abs(e_ref).max():9.2e} "
                f"{errs['ref']:9.1e} | {errs['exact x']:9.1e} {errs['integr x']:9.1e} "
                f"{errs['p-ctrl x']:9.1e} | {errs['exact e']:9.1e} {errs['integr e']:9.1e} "
                f"{errs['p-ctrl e']:9.1e}"
            )
        print(
            f"{'max':>6} {'':>9} {'':>9} {worst['ref']:9.1e} | {worst['exact x']:9.1e} "
            f"{worst['integr x']:9.1e} {worst['p-ctrl x']:9.1e} | {worst['exact e']:9.1e} "
            f"{worst['integr e']:9.1e} {worst['p-ctrl e']:9.1e}"
        )
        verdict = "met" if worst["exact x"] <= 1e-6 else "MISSED"
        print(f"qfi_opt exact, max err x {worst['exact x']:.1e}: target <= 1e-6 {verdict}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small N, fewer repeats (< 30 s)")
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-peaks", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        return child(args.child)
    if args.child_peaks is not None:
        return child_peaks(args.child_peaks)
    quick: bool = args.quick
    n_main = 100 if quick else 1000
    rounds = 3 if quick else 5
    acc_speeds = [5.0, 30.0, 60.0] if quick else [5.0, 12.3, 30.0, 47.7, 60.0]
    n_scale = (100, 200, 400) if quick else (250, 500, 1000, 2000, 4000)
    rep_scale = 1 if quick else 3
    n_mem = (1000, 10_000) if quick else (10_000, 100_000)
    n_peaks = 20_000 if quick else 200_000
    stage_runs = 3 if quick else 5

    t_start = time.perf_counter()
    print_machine(
        ("numpy", "scipy", "casadi", "control", "qfi_opt"), lqr_backend=False, memory=True
    )
    s = make_schedule()
    t = time_grid()
    print(
        f"model {MODEL}: n = {s.model.n}, m = {s.model.m}, nw = {s.model.nw}; schedule over "
        f"{GRID_N} speeds {V_LO:g}..{V_HI:g} m/s (certified = {s.certified}); w = {SPEC!r}; "
        f"x0 = {X0.tolist()}; t = 0..{T_FINAL:g} s, dt = {DT:g} ({t.size} samples)"
    )

    # --- (a) vs (b) at N = n_main --------------------------------------------------------------
    v = speeds(n_main)
    W = w_samples(s, v, t)
    peer = Peer()
    pre = discretised(s, v)
    labels = {
        "qfi": "qfi_opt.simulate_batch (exact, everything)",
        "peer": "python-control loop (ss + forced_response)",
        "rec": "numpy recursion (discretisation precomputed)",
    }
    times = interleaved(
        {
            "qfi": lambda: run_qfi(s, v),
            "peer": lambda: peer(s, v, W, t),
            "rec": lambda: numpy_recursion(pre),
        },
        rounds,
    )
    n_peer_calls = rounds + 1
    med = {k: statistics.median(x) for k, x in times.items()}
    print()
    print(
        f"N = {n_main} speeds x {t.size} samples; {rounds} alternating rounds after one warm-up; "
        f"time loop: {scan_mod.backend(s.model.n, s.model.nw, s.model.m)}"
    )
    print(f"{'':<48} {'median ms':>10} {'min ms':>9} {'max ms':>9} {'ms/speed':>9}")
    for key, label in labels.items():
        x = times[key]
        print(
            f"{label:<48} {1e3 * med[key]:10.1f} {1e3 * min(x):9.1f} {1e3 * max(x):9.1f} "
            f"{1e3 * med[key] / n_main:9.3f}"
        )
    per_speed_ss = peer.t_ss / (n_peer_calls * n_main)
    per_speed_fr = peer.t_fr / (n_peer_calls * n_main)
    print(
        f"  peer, mean per speed: control.ss {1e3 * per_speed_ss:.3f} ms, forced_response "
        f"{1e3 * per_speed_fr:.3f} ms"
    )
    r_peer = med["qfi"] / med["peer"]
    r_rec = med["qfi"] / med["rec"]
    per_round = statistics.median(q / p for q, p in zip(times["qfi"], times["peer"], strict=True))
    print(
        f"qfi_opt / python-control loop = {r_peer:.4f} (median of per-round ratios "
        f"{per_round:.4f}; target <= 0.01 at N = 1000: "
        f"{('met' if r_peer <= 0.01 else 'MISSED') if n_main == 1000 else 'not this N'})"
    )
    print(
        f"qfi_opt / numpy recursion = {r_rec:.3f} (target <= 1: "
        f"{'met' if r_rec <= 1.0 else 'MISSED'})"
    )
    tr = run_qfi(s, v)
    pc = peer(s, v, W, t)
    n = s.model.n
    agree = float(np.abs(tr.x - pc[:, :, :n]).max() / np.abs(pc[:, :, :n]).max())
    print(
        f"qfi_opt exact vs python-control over all {n_main} speeds: max |dx| / max |x| = {agree:.1e}"
    )
    print(
        f"signal sizes: max |x| {np.abs(tr.x).max():.2e}, max |w| {np.abs(tr.w).max():.2e}, "
        f"max |e| {np.abs(tr.e).max():.2e}"
    )

    print_scan_options(s, v, rounds)
    print_stages(s, v, stage_runs)
    print_profile(s, v, 14)
    accuracy(s, acc_speeds, t)

    # --- scaling in N ----------------------------------------------------------------------------
    print()
    print(f"Time per speed over N (simulate_batch exact, median of {rep_scale} after a warm-up):")
    print(f"{'N':>7} {'ms':>10} {'ms/speed':>9}")
    print("-" * 28)
    for N in n_scale:
        vN = speeds(N)
        tN = interleaved({"qfi": lambda vN=vN: run_qfi(s, vN)}, rep_scale)["qfi"]
        m = statistics.median(tN)
        print(f"{N:>7} {1e3 * m:10.1f} {1e3 * m / N:9.3f}")

    # --- memory: subprocess per N ----------------------------------------------------------------
    print()
    print(
        "Peak memory of simulate_batch, one fresh subprocess per N: 'before' = VmRSS just "
        "before the call (Python, imports, the schedule); 'peak' = VmHWM during the call (reset "
        "just before it through /proc/self/clear_refs), so peak includes 'before'; 'result' = "
        "the returned x, w, w_hat, e, u:"
    )
    hdr = (
        f"{'N':>7} {'seconds':>8} {'ms/speed':>9} {'before MiB':>10} {'peak MiB':>9} "
        f"{'peak-before':>11} {'KiB/speed':>9} {'result MiB':>10}"
    )
    print(hdr)
    print("-" * len(hdr))
    measured: list[dict[str, Any]] = []
    for N in n_mem:
        if measured:
            last = measured[-1]
            est = last["rss_before_MiB"] + (last["peak_MiB"] - last["rss_before_MiB"]) * (
                N / last["N"]
            )
            avail = mem_available() / 2**20
            if est > 0.85 * avail:
                print(
                    f"{N:>7}  not run: EXTRAPOLATED peak {est:.0f} MiB (linear from N = "
                    f"{last['N']}) exceeds 85 % of the {avail:.0f} MiB available"
                )
                continue
        res = run_child(__file__, N, MEM_TIMEOUT)
        if res is None:
            continue
        if "error" in res:
            print(f"{N:>7}  MemoryError under an address-space cap of {res['cap_GiB']:.1f} GiB")
            continue
        measured.append(res)
        d = res["peak_MiB"] - res["rss_before_MiB"]
        print(
            f"{N:>7} {res['seconds']:8.2f} {1e3 * res['seconds'] / N:9.3f} "
            f"{res['rss_before_MiB']:10.0f} {res['peak_MiB']:9.0f} {d:11.0f} "
            f"{1024 * d / N:9.1f} {res['result_MiB']:10.0f}"
        )
        if not res["peak_reset"]:
            print("  (VmHWM could not be reset: 'peak' is the process's peak since its start)")

    print_peaks_memory(n_peaks)
    print()
    print(f"total run time {time.perf_counter() - t_start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
