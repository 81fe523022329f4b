"""Time qfi_opt.schedule (synthesis plus certificates over a speed grid) against control.lqr.

Run from the repository root::

    python benchmarks/bench_schedule.py           # full run (a few minutes; N = 10^5 included)
    python benchmarks/bench_schedule.py --quick   # small N, fewer repeats (under 30 s)

Model: ``four_wheel_steering`` (n = 2, m = 2, nw = 1) over N speeds ``np.linspace(5, 60, N)``,
Q = I, R = 2 I. In one process and one run:

(a) ``qfi_opt.schedule(model, "v", speeds, Q=I, R=2I, alpha=0.1)``: Assumption checks, K by one
    batched LQR, L by the observer LMI, (M, beta) and state bounds at every grid point
    (``certify_arrays``), the interval certificates between grid points and the time-varying
    (common Lyapunov) certificate;
(b) the peer: ``model.linearize_many(v=speeds)`` then ``control.lqr(A[k], B[k], Q, R)`` for
    every speed (K only, nothing certified).

Each is called once untimed, then (a) and (b) are timed alternately (so that a noisy neighbour
hits both alike) with ``time.perf_counter``; the medians are compared.

Then: the stages of ``schedule`` (progress-callback timestamps, plus wrappers around its internal
functions; an instrumented pass, not part of the timings), a cProfile of one schedule, the cost
over N = 250 ... 4000, and the peak memory for N = 10^4 and 10^5: a fresh subprocess per N,
VmHWM of /proc/self/status reset just before the call (``ru_maxrss`` is not used: a spawned
child inherits its parent's high-water mark on Linux).
"""

from __future__ import annotations

import os
import sys

# This script's folder first on sys.path, so that `_common` is found however the script is started.
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

# Before numpy: importing _common sets OPENBLAS_NUM_THREADS / OMP_NUM_THREADS unless they are set.
from _common import (
    interleaved,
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
import json
import pstats
import statistics
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import control
import numpy as np

import qfi_opt

# `qfi_opt.schedule` is the function; the modules are reached by name. A function is wrapped
# in the module that calls it (the name its callers look up).
grid_mod: Any = importlib.import_module("qfi_opt.schedule.grid")
enclosure_mod: Any = importlib.import_module("qfi_opt.schedule.enclosure")
intervals_mod: Any = importlib.import_module("qfi_opt.schedule.intervals")
matching_mod: Any = importlib.import_module("qfi_opt.schedule.matching")
time_varying_mod: Any = importlib.import_module("qfi_opt.schedule.time_varying")
certify_mod: Any = importlib.import_module("qfi_opt.certify")
lmi_mod: Any = importlib.import_module("qfi_opt.lmi")
sdp_mod: Any = importlib.import_module("qfi_opt.sdp")

MODEL = "four_wheel_steering"
V_LO, V_HI = 5.0, 60.0
ALPHA = 0.1
MEM_TIMEOUT = 900.0  # seconds allowed for one memory subprocess


def speeds(N: int) -> np.ndarray:
    return np.linspace(V_LO, V_HI, N)


def weights(model: qfi_opt.SymbolicPlant) -> tuple[np.ndarray, np.ndarray]:
    return np.eye(model.n), 2.0 * np.eye(model.m)


def run_schedule(
    model: qfi_opt.SymbolicPlant,
    v: np.ndarray,
    progress: Callable[[float, str], None] | None = None,
) -> Any:
    Q, R = weights(model)
    return qfi_opt.schedule(model, "v", v, Q=Q, R=R, alpha=ALPHA, progress=progress)


def run_lqr_loop(model: qfi_opt.SymbolicPlant, v: np.ndarray) -> list[np.ndarray]:
    Q, R = weights(model)
    A, B, _ = model.linearize_many(v=v)
    return [control.lqr(A[k], B[k], Q, R)[0] for k in range(v.size)]


def ms(x: float, width: int = 8) -> str:
    return f"{1e3 * x:{width}.2f}"


# --- stages -----------------------------------------------------------------------------------

# progress-callback stage names -> label of the part that ends there
MARKS = (
    ("linearized", "linearize_many"),
    ("gains designed", "gains (checks, Kw, lqr_many, observer LMI)"),
    ("grid points certified", "certify_arrays (grid points)"),
    ("intervals certified", "interval certificates"),
    ("time-varying certificate", "time-varying certificate"),
)

# (module, attribute, label); a label may be set twice (alternating calls get ``label[i % 2]``)
WRAPS: tuple[tuple[Any, str, str | tuple[str, str]], ...] = (
    (grid_mod, "LinearPlant", "LinearPlant(...) per point"),
    (grid_mod, "check_stabilizable", "check_stabilizable per point"),
    (grid_mod, "lqr_many", "lqr_many"),
    (grid_mod, "_observer_gains", "observer LMI (_observer_gains)"),
    (certify_mod, "decay_bounds", ("decay_bounds -L Bw", "decay_bounds A+BK")),
    (certify_mod, "ellipsoid_bounds", "ellipsoid_bounds"),
    (grid_mod, "_certify_intervals", "_certify_intervals"),
    # _enclose is called by the interval proofs and by the time-varying refinement
    (intervals_mod, "_enclose", "_enclose (interval enclosures)"),
    (enclosure_mod, "_enclose", "_enclose (interval enclosures)"),
    (intervals_mod, "_lyapunov_candidates", "_lyapunov_candidates (scipy loop)"),
    (intervals_mod, "_best", "_best (verify_decay on candidates)"),
    (grid_mod, "_check_matching_between", "matching between grid points"),
    (time_varying_mod, "_time_varying", "_time_varying"),
    (lmi_mod, "common_lyapunov", "lmi.common_lyapunov (cvxpy build + 4 solves)"),
    (sdp_mod, "run_clarabel", "Clarabel calls (run_clarabel)"),
)


class Stages:
    """Times of the stages of one schedule call: progress marks plus wrapped internals."""

    def __init__(self) -> None:
        self.acc: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.marks: list[tuple[float, str]] = []
        self.t0 = 0.0
        self.stage = ""
        self.clarabel_by_stage: dict[str, float] = defaultdict(float)
        self.clarabel_calls_by_stage: dict[str, int] = defaultdict(int)

    @contextmanager
    def installed(self) -> Iterator[None]:
        present = [w for w in WRAPS if hasattr(w[0], w[1])]  # the code may not have them all
        saved = [(mod, name, getattr(mod, name)) for mod, name, _ in present]
        counters: dict[str, int] = defaultdict(int)
        for mod, name, label in present:
            orig = getattr(mod, name)

            def wrapper(
                *a: Any, _orig: Any = orig, _label: Any = label, _name: str = name, **kw: Any
            ) -> Any:
                if isinstance(_label, tuple):
                    lab = _label[counters[_name] % 2]
                    counters[_name] += 1
                else:
                    lab = _label
                t = time.perf_counter()
                try:
                    return _orig(*a, **kw)
                finally:
                    dt = time.perf_counter() - t
                    self.acc[lab] += dt
                    self.calls[lab] += 1
                    if _name == "run_clarabel":
                        self.clarabel_by_stage[self.current_stage()] += dt
                        self.clarabel_calls_by_stage[self.current_stage()] += 1

            setattr(mod, name, wrapper)
        try:
            yield
        finally:
            for mod, name, orig in saved:
                setattr(mod, name, orig)

    def current_stage(self) -> str:
        done = {st for _, st in self.marks}
        for st, label in MARKS:
            if st not in done:
                return label
        return "after"

    def progress(self, fraction: float, stage: str) -> None:
        self.marks.append((time.perf_counter() - self.t0, stage))

    def run(self, model: qfi_opt.SymbolicPlant, v: np.ndarray) -> float:
        self.t0 = time.perf_counter()
        run_schedule(model, v, self.progress)
        return time.perf_counter() - self.t0

    def stage_times(self) -> dict[str, float]:
        at = dict((st, t) for t, st in self.marks)
        out, prev = {}, 0.0
        for st, label in MARKS:
            out[label] = at[st] - prev
            prev = at[st]
        return out


def print_stages(model: qfi_opt.SymbolicPlant, N: int, runs: int) -> None:
    v = speeds(N)
    results = []
    for _ in range(runs):
        st = Stages()
        with st.installed():
            total = st.run(model, v)
        results.append((total, st))
    results.sort(key=lambda r: r[0])
    total, st = results[len(results) // 2]
    stage = st.stage_times()
    a = st.acc
    print()
    print(
        f"Stages of schedule at N = {N} (instrumented, {runs} runs, the run with the median total;"
    )
    print("wrappers cost ~1 us a call; not part of the timings above). ms, and share of the total:")

    def row(label: str, sec: float, indent: int = 0, calls: int | None = None) -> None:
        c = f"{calls:>6}" if calls is not None else " " * 6
        print(f"{'  ' * indent + label:<52} {c} {ms(sec, 9)} {100 * sec / total:6.1f}%")

    print(f"{'stage / function':<52} {'calls':>6} {'ms':>9} {'share':>7}")
    print("-" * 77)
    lin = stage["linearize_many"]
    gains = stage["gains (checks, Kw, lqr_many, observer LMI)"]
    pts = stage["certify_arrays (grid points)"]
    row("linearize_many", lin)
    row("gains", gains)
    lpc = a["LinearPlant(...) per point"]
    chk = a["check_stabilizable per point"]
    lq = a["lqr_many"]
    obs = a["observer LMI (_observer_gains)"]
    row("Assumption 2: LinearPlant(...) per point", lpc, 1, st.calls["LinearPlant(...) per point"])
    row(
        "Assumption 2: check_stabilizable per point (PBH)",
        chk,
        1,
        st.calls["check_stabilizable per point"],
    )
    row("lqr_many (batched Riccati)", lq, 1)
    row("observer LMI (_observer_gains)", obs, 1)
    row("other (pinv Kw, matching residual)", gains - lpc - chk - lq - obs, 1)
    row("certify_arrays (grid points)", pts)
    d1, d2, el = a["decay_bounds -L Bw"], a["decay_bounds A+BK"], a["ellipsoid_bounds"]
    row("decay_bounds -L Bw", d1, 1)
    row("decay_bounds A + B K", d2, 1)
    row("ellipsoid_bounds", el, 1)
    row("other", pts - d1 - d2 - el, 1)
    point = lin + gains + pts
    row("= pointwise part (linearize..certify_arrays)", point)
    iv = stage["interval certificates"]
    ci = a["_certify_intervals"]
    row("interval certificates", iv)
    um = a["matching between grid points"]
    row("_PlantIntervals.build (CasADi functions)", iv - ci - um, 1)
    row("_certify_intervals", ci, 1)
    en, ly, be = (
        a["_enclose (interval enclosures)"],
        a["_lyapunov_candidates (scipy loop)"],
        a["_best (verify_decay on candidates)"],
    )
    row("_enclose (interval enclosures)", en, 2, st.calls["_enclose (interval enclosures)"])
    row(
        "_lyapunov_candidates (scipy loop per piece)",
        ly,
        2,
        st.calls["_lyapunov_candidates (scipy loop)"],
    )
    row("_best (verify_decay on candidates)", be, 2, st.calls["_best (verify_decay on candidates)"])
    row("other (bookkeeping, per-interval results)", ci - en - ly - be, 2)
    row(f"_check_matching_between ({matching_mod.MATCH_SAMPLES} v per interval)", um, 1)
    tv = stage["time-varying certificate"]
    cl = a["lmi.common_lyapunov (cvxpy build + 4 solves)"]
    row("time-varying certificate (_time_varying)", tv)
    row("lmi.common_lyapunov (cvxpy build + 4 solves)", cl, 1)
    row("other (enclosure, verify_decay on all pieces)", tv - cl, 1)
    row("total", total)
    print("Clarabel's time (inside run_clarabel) per stage:")
    for label, sec in st.clarabel_by_stage.items():
        print(f"  {label:<50} {st.clarabel_calls_by_stage[label]:>6} {ms(sec, 9)}")
    share = point / total
    print(
        f"pointwise part {ms(point).strip()} ms ({100 * share:.0f} %), interval certificates "
        f"{ms(iv).strip()} ms ({100 * iv / total:.0f} %), time-varying {ms(tv).strip()} ms "
        f"({100 * tv / total:.0f} %)"
    )


def print_profile(model: qfi_opt.SymbolicPlant, N: int, top: int) -> None:
    v = speeds(N)
    run_schedule(model, v)
    pr = cProfile.Profile()
    pr.enable()
    run_schedule(model, v)
    pr.disable()
    raw: dict[Any, Any] = pstats.Stats(pr).stats  # type: ignore[attr-defined]
    total = max(v[3] for k, v in raw.items() if k[2] == "schedule")
    print()
    print(
        f"cProfile of one schedule at N = {N} (profiler overhead inflates the times; "
        f"{1e3 * total:.0f} ms under the profiler). Top {top} by own time:"
    )
    print_top_entries(pr, top)


# --- memory: one subprocess per N ---------------------------------------------------------------


def child(N: int) -> int:
    """Run one schedule at N speeds; print a JSON line with the time and the peak RSS."""
    model = qfi_opt.load_model(MODEL)
    v = speeds(N)
    before = proc_status_mib("VmRSS")["VmRSS"]
    reset = reset_peak_rss()
    marks: list[tuple[float, str]] = []
    t0 = time.perf_counter()
    s = run_schedule(model, v, lambda f, st: marks.append((time.perf_counter() - t0, st)))
    seconds = time.perf_counter() - t0
    peak = proc_status_mib("VmHWM")["VmHWM"]
    print(
        json.dumps(
            {
                "N": N,
                "seconds": seconds,
                "marks": marks,
                "rss_before_MiB": before,
                "peak_MiB": peak,
                "peak_reset": reset,
                "certified": bool(s.certified),
            }
        )
    )
    return 0


# --- main ---------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small N, fewer repeats (< 30 s)")
    ap.add_argument(
        "--ratio-only", action="store_true", help="only the schedule / lqr loop ratio at N = 1000"
    )
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        return child(args.child)
    quick: bool = args.quick
    n_main = 200 if quick else 1000
    rep_main = 3 if quick else 7
    n_scale = (100, 200, 400) if quick else (250, 500, 1000, 2000, 4000)
    rep_scale = 1 if quick else 3
    n_mem = (1000, 10_000) if quick else (10_000, 100_000)
    stage_runs = 3 if quick else 5

    t_start = time.perf_counter()
    print_machine()
    model = qfi_opt.load_model(MODEL)
    print(
        f"model {MODEL}: n = {model.n}, m = {model.m}, nw = {model.nw}; speeds linspace({V_LO:g}, "
        f"{V_HI:g}, N); Q = I, R = 2 I; alpha = {ALPHA}"
    )

    # cold: the first schedule of the process (imports done, no CasADi/cvxpy object built yet)
    v = speeds(n_main)
    t0 = time.perf_counter()
    s = run_schedule(model, v)
    cold = time.perf_counter() - t0
    K_ctrl = np.stack(run_lqr_loop(model, v))
    dK = float(np.abs(s.K + K_ctrl).max())  # control uses u = -K x, qfi_opt u = K x
    print(
        f"first schedule in the process (N = {n_main}): {ms(cold).strip()} ms; certified = "
        f"{s.certified}; max |K_qfi + K_control| = {dK:.1e}"
    )

    # --- (a) vs (b) at N = n_main --------------------------------------------------------------
    times = interleaved(
        {
            "schedule": lambda: run_schedule(model, v),
            "lqr loop": lambda: run_lqr_loop(model, v),
        },
        rep_main,
    )
    med = {k: statistics.median(t) for k, t in times.items()}
    ratio = med["schedule"] / med["lqr loop"]
    print()
    print(f"N = {n_main} speeds, {rep_main} alternating repeats after one warm-up call; wall ms")
    print(f"{'':<44} {'median':>9} {'min':>9} {'max':>9} {'us/speed':>9}")
    for name, label in (
        ("schedule", "qfi_opt.schedule (synthesis + certificates)"),
        ("lqr loop", "linearize_many + control.lqr loop (K only)"),
    ):
        t = times[name]
        print(
            f"{label:<44} {ms(med[name], 9)} {ms(min(t), 9)} {ms(max(t), 9)} "
            f"{1e6 * med[name] / n_main:9.1f}"
        )
    per_repeat = [a / b for a, b in zip(times["schedule"], times["lqr loop"], strict=True)]
    verdict = "met" if ratio <= 0.4 else "MISSED"
    print(
        f"ratio schedule / lqr loop = {ratio:.2f} (median of per-round ratios "
        f"{statistics.median(per_repeat):.2f}; target <= 0.4: {verdict}; goal 0.25)"
    )

    if args.ratio_only:
        return 0

    # --- stages ----------------------------------------------------------------------------------
    print_stages(model, n_main, stage_runs)

    # --- scaling in N ----------------------------------------------------------------------------
    print()
    print(
        f"Cost over N ({rep_scale} alternating repeats each, medians; stage split from the "
        "progress callback of the timed calls):"
    )
    hdr = (
        f"{'N':>6} {'schedule ms':>11} {'us/speed':>9} {'pointwise':>9} {'intervals':>9} "
        f"{'time-var':>9} {'lqr ms':>9} {'us/speed':>9} {'ratio':>6}"
    )
    print(hdr)
    print("-" * len(hdr))
    for N in n_scale:
        vN = speeds(N)
        stage_runs_N: list[dict[str, float]] = []

        def timed_schedule(vN: np.ndarray = vN, acc: list[dict[str, float]] = stage_runs_N) -> None:
            st = Stages()
            st.run(model, vN)
            acc.append(st.stage_times())

        tN = interleaved(
            {"schedule": timed_schedule, "lqr": lambda vN=vN: run_lqr_loop(model, vN)}, rep_scale
        )
        stage_runs_N.pop(0)  # the warm-up call
        sch, lq = statistics.median(tN["schedule"]), statistics.median(tN["lqr"])
        pw = statistics.median(
            r["linearize_many"]
            + r["gains (checks, Kw, lqr_many, observer LMI)"]
            + r["certify_arrays (grid points)"]
            for r in stage_runs_N
        )
        iv = statistics.median(r["interval certificates"] for r in stage_runs_N)
        tv = statistics.median(r["time-varying certificate"] for r in stage_runs_N)
        print(
            f"{N:>6} {ms(sch, 11)} {1e6 * sch / N:9.1f} {ms(pw, 9)} {ms(iv, 9)} {ms(tv, 9)} "
            f"{ms(lq, 9)} {1e6 * lq / N:9.1f} {sch / lq:6.2f}"
        )

    # --- cProfile ----------------------------------------------------------------------------------
    print_profile(model, n_main, 18)

    # --- memory: subprocess per N ----------------------------------------------------------------
    print()
    print(
        "Peak memory of schedule, one fresh subprocess per N: 'before' = VmRSS just before the "
        "call (Python, imports, the model); 'peak' = VmHWM during the call (reset just before it "
        "through /proc/self/clear_refs), so peak includes 'before':"
    )
    hdr = (
        f"{'N':>7} {'schedule s':>10} {'us/speed':>9} {'pointwise s':>11} {'intervals s':>11} "
        f"{'time-var s':>10} {'before MiB':>10} {'peak MiB':>9} {'KiB/speed':>9} {'certified':>9}"
    )
    print(hdr)
    print("-" * len(hdr))
    for N in n_mem:
        res = run_child(__file__, N, MEM_TIMEOUT)
        if res is None:
            continue
        at = {st: t for t, st in res["marks"]}
        pw = at["grid points certified"]
        iv = at["intervals certified"] - pw
        tv = at["time-varying certificate"] - at["intervals certified"]
        per = 1024 * (res["peak_MiB"] - res["rss_before_MiB"]) / N
        print(
            f"{N:>7} {res['seconds']:10.2f} {1e6 * res['seconds'] / N:9.1f} {pw:11.2f} {iv:11.2f} "
            f"{tv:10.2f} {res['rss_before_MiB']:10.0f} {res['peak_MiB']:9.0f} {per:9.2f} "
            f"{res['certified']!s:>9}"
        )
        if not res["peak_reset"]:
            print("  (VmHWM could not be reset: 'peak' is the process's peak since its start)")
        if res["seconds"] > 180:
            print(f"  (N = {N} took more than 3 minutes: {res['seconds']:.0f} s)")

    print()
    print(f"total run time {time.perf_counter() - t_start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
