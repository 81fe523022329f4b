"""Time qfi_opt.design and qfi_opt.certify against python-control's lqr on the same plants.

Run from the repository root::

    python benchmarks/bench_design.py           # full run (well under 3 minutes)
    python benchmarks/bench_design.py --quick   # fewer plants and repeats (under 30 s)

For every plant, in one process and one run:

(a) ``control.lqr(A, B, Q, R)``, the peer (it computes K only);
(a') ``qfi_opt``'s own LQR step (``qfi_opt.design.lqr``: SciPy's Riccati solver plus checks);
(b) ``qfi_opt.design(plant)``: Kw, the observer LMI for L, and K by LQR, with the checks;
(c) ``qfi_opt.design(plant)`` followed by ``qfi_opt.certify(design, alpha=0.1)``.

Each is called once untimed (warm-up), then timed with ``time.perf_counter`` over repeats; the
median is reported. The plants: the paper's scalar example 5.1, the four-wheel-steering model at
a set of speeds, and seeded random matched plants (A random, B random n x 2, Bw = B T).

A second, instrumented pass (not part of the timings) wraps ``qfi_opt.lmi.solve`` and the phases
of ``certify`` to count SDP solves and show where the time of a certificate goes; cProfiles
of ``certify`` on two plants (4WS near 30 m/s, the first random n = 6 plant) follow.
"""

from __future__ import annotations

import os

# Single-threaded BLAS unless the caller says otherwise: the matrices here are tiny, and on a
# busy 2-core machine OpenBLAS worker threads waiting for a core made a 0.3 ms lqr take 16 ms.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import cProfile
import importlib
import importlib.metadata
import io
import math
import platform
import pstats
import statistics
import sys
import sysconfig
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import control
import numpy as np

import qfi_opt

# `qfi_opt.design` and `qfi_opt.certify` are the functions; the modules are reached by name.
design_mod: Any = importlib.import_module("qfi_opt.design")
certify_mod: Any = importlib.import_module("qfi_opt.certify")
lmi_mod: Any = importlib.import_module("qfi_opt.lmi")

ALPHA = 0.1  # bound on ||dw/dt|| for certify
SEED = 20240611
M_INPUTS = 2  # inputs of the random plants
NW = 2  # disturbances of the random plants (Bw = B T, T is M_INPUTS x NW)


@dataclass
class Case:
    group: str
    name: str
    plant: qfi_opt.LinearPlant
    Q: np.ndarray
    R: np.ndarray
    design_kwargs: dict[str, Any] = field(default_factory=dict)


def make_cases(quick: bool) -> list[Case]:
    cases: list[Case] = []
    scalar = qfi_opt.load_model("scalar_input").linearize()
    w = scalar.model.weights if scalar.model is not None else {}
    cases.append(Case("scalar 5.1", "scalar 5.1", scalar, np.asarray(w["Q"]), np.asarray(w["R"])))

    fws = qfi_opt.load_model("four_wheel_steering")
    speeds = np.linspace(5.0, 60.0, 4 if quick else 20)
    for v in speeds:
        p = fws.linearize(v=float(v))
        wt = fws.weights
        cases.append(Case("4WS", f"4WS v={v:.1f}", p, np.asarray(wt["Q"]), np.asarray(wt["R"])))

    per_n = 1 if quick else 5
    for n in (2, 4, 6):
        for k in range(per_n):
            rng = np.random.default_rng([SEED, n, k])
            A = rng.standard_normal((n, n))
            B = rng.standard_normal((n, M_INPUTS))
            T = rng.standard_normal((M_INPUTS, NW))
            plant = qfi_opt.LinearPlant(A, B, B @ T, name=f"random n={n} #{k}")
            Q, R = np.eye(n), np.eye(M_INPUTS)
            cases.append(Case(f"random n={n}", f"rand n={n} #{k}", plant, Q, R, {"Q": Q, "R": R}))
    return cases


def median_time(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time [s] of ``fn()`` over ``repeats`` calls, after one untimed call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


# --- instrumentation ----------------------------------------------------------------------


@dataclass
class SolveRecord:
    phase: str
    kind: str
    wall: float  # time inside qfi_opt.lmi.solve (cvxpy + Clarabel)
    clarabel: float  # Clarabel's own reported solve time
    first: bool  # first solve of this cvxpy Problem object (includes the cvxpy compile)
    repeat: bool  # same Problem object, parameter value within 1e-12 (relative) of an earlier one
    ok: bool


class Instrument:
    """Wraps qfi_opt.lmi.solve and certify's phases; records solves and phase times."""

    def __init__(self) -> None:
        self.phase = "design"
        self.solves: list[SolveRecord] = []
        self.phase_time: dict[str, float] = defaultdict(float)
        self._seen: dict[int, list[tuple[float, ...]]] = {}
        self._decay_calls = 0

    def reset(self) -> None:
        self.solves.clear()
        self.phase_time.clear()
        self._seen.clear()
        self._decay_calls = 0
        self.phase = "design"

    @contextmanager
    def timed(self, phase: str) -> Iterator[None]:
        prev, self.phase = self.phase, phase
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.phase_time[phase] += time.perf_counter() - t0
            self.phase = prev

    @contextmanager
    def installed(self) -> Iterator[None]:
        orig_solve = lmi_mod.solve
        orig_decay = certify_mod.decay_bound
        orig_ell = certify_mod._ellipsoid_bound
        orig_enc = certify_mod._loop_enclosures
        inst = self

        def solve(problem: Any, what: str) -> Any:
            key = id(problem)
            pvals = tuple(float(p.value) for p in problem.parameters())
            seen = inst._seen.setdefault(key, [])
            first = not seen
            repeat = any(np.allclose(pvals, q, rtol=1e-12, atol=0.0) for q in seen)
            seen.append(pvals)
            kind = what.split(" (")[0]
            t0 = time.perf_counter()
            ok = True
            try:
                return orig_solve(problem, what)
            except qfi_opt.QfiError:
                ok = False
                raise
            finally:
                wall = time.perf_counter() - t0
                st = problem.solver_stats
                clar = float(getattr(st, "solve_time", 0.0) or 0.0) if st is not None else 0.0
                inst.solves.append(SolveRecord(inst.phase, kind, wall, clar, first, repeat, ok))

        def decay_bound(F: Any, **kw: Any) -> Any:
            # certify calls decay_bound for -L Bw first, then for A + B K
            phase = "decay -L Bw" if inst._decay_calls % 2 == 0 else "decay A+BK"
            inst._decay_calls += 1
            with inst.timed(phase):
                return orig_decay(F, **kw)

        def ellipsoid(*a: Any, **kw: Any) -> Any:
            with inst.timed("ellipsoid search"):
                return orig_ell(*a, **kw)

        def enclosures(*a: Any, **kw: Any) -> Any:
            with inst.timed("enclosures"):
                return orig_enc(*a, **kw)

        lmi_mod.solve = solve
        certify_mod.decay_bound = decay_bound
        certify_mod._ellipsoid_bound = ellipsoid
        certify_mod._loop_enclosures = enclosures
        try:
            yield
        finally:
            lmi_mod.solve = orig_solve
            certify_mod.decay_bound = orig_decay
            certify_mod._ellipsoid_bound = orig_ell
            certify_mod._loop_enclosures = orig_enc


PHASES = ("enclosures", "decay -L Bw", "decay A+BK", "ellipsoid search")


@dataclass
class Profiled:
    design_s: float
    certify_s: float
    phases: dict[str, float]
    solves: list[SolveRecord]
    obs_method: str
    cl_method: str


def profile_case(case: Case, inst: Instrument) -> Profiled:
    inst.reset()
    with inst.installed():
        t0 = time.perf_counter()
        d = qfi_opt.design(case.plant, **case.design_kwargs)
        t1 = time.perf_counter()
        inst.phase = "certify (other)"
        c = qfi_opt.certify(d, alpha=ALPHA)
        t2 = time.perf_counter()
    phases = dict(inst.phase_time)
    phases["certify (other)"] = (t2 - t1) - sum(phases.get(p, 0.0) for p in PHASES)
    return Profiled(
        t1 - t0, t2 - t1, phases, list(inst.solves), c.observer.method, c.closed_loop.method
    )


# --- reporting ----------------------------------------------------------------------------


def ms(x: float) -> str:
    return f"{1e3 * x:8.2f}"


def print_machine() -> None:
    try:
        import slycot  # noqa: F401

        lqr_backend = "slycot"
    except ImportError:
        lqr_backend = "scipy (no slycot)"
    print(f"python {platform.python_version()} on {platform.machine()}, {platform.system()}")
    print(
        f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}, "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, os.cpu_count()={os.cpu_count()}"
    )
    dists = ("numpy", "scipy", "cvxpy", "clarabel", "casadi", "control", "qfi_opt")
    print(", ".join(f"{d} {importlib.metadata.version(d)}" for d in dists))
    print(f"control.lqr backend: {lqr_backend}")


# (file suffix, function name) -> label; cumulative times, nested (not additive)
PROFILE_ROWS = (
    ("qfi_opt/certify.py", "certify", "certify (total)"),
    ("qfi_opt/lmi.py", "solve@module", "  qfi_opt.lmi.solve (all SDP solves)"),
    ("cvxpy/problems/problem.py", "get_problem_data", "    cvxpy get_problem_data"),
    ("cvxpy/reductions/chain.py", "apply", "      reduction chain (compile, 1st solve)"),
    ("cone_matrix_stuffing.py", "apply_parameters", "      apply_parameters (every solve)"),
    ("clarabel_conif.py", "solve_via_data", "    cvxpy -> Clarabel call"),
    ("~", "<method 'solve' of 'builtins.DefaultSolver' objects>", "      Clarabel's own solve"),
    ("cvxpy/problems/problem.py", "unpack_results", "    cvxpy unpack_results (incl. duals)"),
    ("qfi_opt/lmi.py", "__post_init__", "  building the cvxpy problems"),
    ("qfi_opt/certify.py", "_verify_decay", "  _verify_decay (decay candidates)"),
    ("qfi_opt/verify.py", "min_eig_lower", "  verify.min_eig_lower (all calls)"),
    ("qfi_opt/verify.py", "is_positive_definite", "  verify.is_positive_definite"),
)


def print_profile(case: Case, reps: int) -> None:
    """cProfile ``reps`` certify calls on one plant; print grouped cumulative times."""
    d = qfi_opt.design(case.plant, **case.design_kwargs)
    qfi_opt.certify(d, alpha=ALPHA)  # warm
    pr = cProfile.Profile()
    pr.enable()
    for _ in range(reps):
        qfi_opt.certify(d, alpha=ALPHA)
    pr.disable()
    raw: dict[Any, Any] = pstats.Stats(pr).stats  # type: ignore[attr-defined]
    solve_line = lmi_mod.solve.__code__.co_firstlineno
    total = 0.0
    found: dict[str, tuple[int, float]] = {}
    for (fname, line, func), (_cc, nc, _tt, ct, _callers) in raw.items():
        for suffix, name, label in PROFILE_ROWS:
            if name == "solve@module":
                hit = fname.endswith(suffix) and func == "solve" and line == solve_line
            else:
                hit = fname.endswith(suffix) and func == name
            if hit:
                n0, c0 = found.get(label, (0, 0.0))
                found[label] = (n0 + nc, c0 + ct)
        if fname.endswith("qfi_opt/certify.py") and func == "certify":
            total = ct
    print()
    print(f"cProfile of {reps} x certify({case.name}) (profiler overhead inflates the times;")
    print("compare the shares). Cumulative, nested, not additive; per certify call:")
    print(f"{'':<42} {'calls':>7} {'ms':>8} {'share':>6}")
    for _suffix, _name, label in PROFILE_ROWS:
        nc, ct = found.get(label, (0, 0.0))
        share = ct / total if total else math.nan
        print(f"{label:<42} {nc / reps:7.1f} {1e3 * ct / reps:8.2f} {100 * share:5.1f}%")
    buf = io.StringIO()
    pstats.Stats(pr, stream=buf).sort_stats("tottime").print_stats(8)
    lines = buf.getvalue().splitlines()
    start = next(i for i, line in enumerate(lines) if "ncalls" in line)
    print("top entries by own time (all calls):")
    for line in lines[start : start + 9]:
        print("  " + line.replace(sysconfig.get_paths()["purelib"] + "/", "")[:140])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer plants and repeats (< 30 s)")
    args = ap.parse_args(argv)
    quick: bool = args.quick
    rep_fast = 20 if quick else 50  # control.lqr and qfi_opt's lqr step
    rep_design = 3 if quick else 7
    rep_cert = 3 if quick else 5
    rep_prof = 1 if quick else 3

    t_start = time.perf_counter()
    print_machine()
    cases = make_cases(quick)
    print(
        f"{len(cases)} plants; alpha = {ALPHA}; repeats: lqr {rep_fast}, design {rep_design}, "
        f"design+certify {rep_cert}; median per plant"
    )

    # cold start: the first design + certify of the process (imports done, nothing compiled)
    t0 = time.perf_counter()
    qfi_opt.certify(qfi_opt.design(cases[1].plant), alpha=ALPHA)
    cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    control.lqr(cases[1].plant.A, cases[1].plant.B, cases[1].Q, cases[1].R)
    cold_lqr = time.perf_counter() - t0
    print(
        f"first call in the process ({cases[1].name}): design+certify {ms(cold)} ms, "
        f"control.lqr {ms(cold_lqr)} ms"
    )

    rows = []
    for case in cases:
        p = case.plant
        K_ctrl, _, _ = control.lqr(p.A, p.B, case.Q, case.R)
        d = qfi_opt.design(p, **case.design_kwargs)
        dK = float(np.abs(d.K + K_ctrl).max())  # control uses u = -K x, qfi_opt u = K x

        def run_ctrl(c: Case = case) -> object:
            return control.lqr(c.plant.A, c.plant.B, c.Q, c.R)

        def run_qlqr(c: Case = case) -> object:
            return design_mod.lqr(c.plant.A, c.plant.B, c.Q, c.R)

        def run_design(c: Case = case) -> object:
            return qfi_opt.design(c.plant, **c.design_kwargs)

        def run_both(c: Case = case) -> object:
            return qfi_opt.certify(qfi_opt.design(c.plant, **c.design_kwargs), alpha=ALPHA)

        t_ctrl = median_time(run_ctrl, rep_fast)
        t_qlqr = median_time(run_qlqr, rep_fast)
        t_des = median_time(run_design, rep_design)
        t_dc = median_time(run_both, rep_cert)
        rows.append((case, t_ctrl, t_qlqr, t_des, t_dc, dK))

    print()
    print("Times in ms (median per plant); ratios are to control.lqr on the same plant.")
    hdr = (
        f"{'plant':<16} {'n':>2} {'ctrl.lqr':>8} {'qfi lqr':>8} {'design':>8} "
        f"{'des+cert':>8} {'des/lqr':>8} {'d+c/lqr':>8} {'|dK|':>8}"
    )
    print(hdr)
    print("-" * len(hdr))
    for case, t_ctrl, t_qlqr, t_des, t_dc, dK in rows:
        print(
            f"{case.name:<16} {case.plant.n:>2} {ms(t_ctrl)} {ms(t_qlqr)} {ms(t_des)} {ms(t_dc)} "
            f"{t_des / t_ctrl:8.1f} {t_dc / t_ctrl:8.1f} {dK:8.1e}"
        )

    # per group: the median over the group's plants of the per-plant medians
    groups: dict[str, list[tuple[Any, ...]]] = defaultdict(list)
    for r in rows:
        groups[r[0].group].append(r)
    print()
    print("Per group: median over the group's plants of the per-plant medians (ms).")
    hdr = (
        f"{'group':<13} {'plants':>6} {'ctrl.lqr':>8} {'qfi lqr':>8} {'design':>8} "
        f"{'des+cert':>8} {'des/lqr':>8} {'d+c/lqr':>8}"
    )
    print(hdr)
    print("-" * len(hdr))
    for g, rs in groups.items():
        med = [statistics.median(r[i] for r in rs) for i in (1, 2, 3, 4)]
        ratio_d = statistics.median(r[3] / r[1] for r in rs)
        ratio_dc = statistics.median(r[4] / r[1] for r in rs)
        print(
            f"{g:<13} {len(rs):>6} {ms(med[0])} {ms(med[1])} {ms(med[2])} {ms(med[3])} "
            f"{ratio_d:8.1f} {ratio_dc:8.1f}"
        )

    # --- where the time goes: one instrumented design + certify per plant ----------------
    inst = Instrument()
    prof: dict[str, list[Profiled]] = defaultdict(list)
    for case in cases:
        runs = sorted(
            (profile_case(case, inst) for _ in range(rep_prof)), key=lambda r: r.certify_s
        )
        prof[case.group].append(runs[len(runs) // 2])  # the run with the median certify time

    print()
    print(
        f"Where the time goes: instrumented design + certify, {rep_prof} runs per plant (the run "
        f"with the median certify time); mean over the group's plants, ms."
    )
    cols = ("design", *PHASES, "certify (other)")
    hdr = f"{'group':<13} " + " ".join(f"{c[:11]:>11}" for c in cols) + f" {'certify':>9}"
    print(hdr)
    print("-" * len(hdr))
    for g, ps in prof.items():
        vals = [statistics.fmean(p.design_s for p in ps)]
        vals += [statistics.fmean(p.phases.get(c, 0.0) for p in ps) for c in cols[1:]]
        cert = statistics.fmean(p.certify_s for p in ps)
        print(f"{g:<13} " + " ".join(f"{1e3 * v:11.2f}" for v in vals) + f" {1e3 * cert:9.2f}")

    print()
    print("SDP solves per plant (mean) by phase, and the time inside qfi_opt.lmi.solve:")
    print("  wall = cvxpy + Clarabel; clarabel = Clarabel's reported solve time; first = first")
    print("  solve of a cvxpy Problem (compiles it); dup = re-solve at a parameter already solved")
    print("  (equal to 1e-12 relative); other = the phase's time outside lmi.solve (building the")
    print("  cvxpy problem, verifying each candidate).")
    hdr = (
        f"{'group':<13} {'phase':<17} {'solves':>6} {'failed':>6} {'dup':>5} {'wall ms':>8} "
        f"{'clarabel':>8} {'ms/first':>8} {'ms/later':>8} {'other ms':>8}"
    )
    print(hdr)
    print("-" * len(hdr))
    for g, ps in prof.items():
        nplants = len(ps)
        for phase in ("design", "decay -L Bw", "decay A+BK", "ellipsoid search"):
            recs = [s for p in ps for s in p.solves if s.phase == phase]
            if phase == "design":
                total = sum(p.design_s for p in ps)
            else:
                total = sum(p.phases.get(phase, 0.0) for p in ps)
            wall = sum(s.wall for s in recs)
            first = [s.wall for s in recs if s.first]
            later = [s.wall for s in recs if not s.first]
            print(
                f"{g:<13} {phase:<17} {len(recs) / nplants:6.1f} "
                f"{sum(not s.ok for s in recs) / nplants:6.1f} "
                f"{sum(s.repeat for s in recs) / nplants:5.1f} "
                f"{1e3 * wall / nplants:8.2f} "
                f"{1e3 * sum(s.clarabel for s in recs) / nplants:8.2f} "
                f"{1e3 * statistics.fmean(first) if first else math.nan:8.2f} "
                f"{1e3 * statistics.fmean(later) if later else math.nan:8.2f} "
                f"{1e3 * (total - wall) / nplants:8.2f}"
            )
        meth: dict[str, int] = defaultdict(int)
        for run in ps:
            meth[f"-L Bw: {run.obs_method}; A+BK: {run.cl_method}"] += 1
        print(f"{'':<13} certificates: " + "; ".join(f"{v}x [{k}]" for k, v in meth.items()))

    # --- cProfile of certify on two plants -------------------------------------------------
    fws = [c for c in cases if c.group == "4WS"]
    targets = [
        min(fws, key=lambda c: abs(c.plant.parameters["v"] - 30.0)),
        next(c for c in cases if c.group == "random n=6"),
    ]
    for target in targets:
        print_profile(target, 3)

    print()
    print(f"total run time {time.perf_counter() - t_start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
