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

A second, instrumented pass (not part of the timings) wraps ``qfi_opt.sdp.run_clarabel`` (the
single seam to the solver: every LMI is one Clarabel call there) and the phases of ``certify``
(``certify.decay_bounds`` for -L Bw and for A + B K, ``certify.ellipsoid_bounds``) to count SDP
solves and show where the time of a certificate goes; a target this version of qfi_opt lacks is
skipped and reported. cProfiles of ``certify`` on two plants (4WS near 30 m/s, the first random
n = 6 plant) follow.
"""

from __future__ import annotations

import os
import sys

# This script's folder first on sys.path, so that `_common` is found however the script is started.
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

# Before numpy: importing _common sets OPENBLAS_NUM_THREADS / OMP_NUM_THREADS unless they are set.
from _common import print_machine, print_top_entries

# isort: split

import argparse
import cProfile
import importlib
import inspect
import math
import pstats
import statistics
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
sdp_mod: Any = importlib.import_module("qfi_opt.sdp")
verify_mod: Any = importlib.import_module("qfi_opt.verify")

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
    kind: str  # the conic problem's size: rows x columns of A
    wall: float  # time inside qfi_opt.sdp.run_clarabel (Clarabel's setup + solve)
    clarabel: float  # Clarabel's own reported solve time
    first: bool  # the run's first solve of a problem of this size and sparsity
    repeat: bool  # same size and sparsity, data (q, A, b) within 1e-12 (relative) of an earlier one
    ok: bool  # Clarabel's status is "Solved"


# (module, attribute, phase): certify's phases. A tuple of phases alternates within one certify
# call: certify_arrays calls decay_bounds for -L Bw first, then for A + B K.
PHASE_WRAPS: tuple[tuple[Any, str, str | tuple[str, ...]], ...] = (
    (certify_mod, "decay_bounds", ("decay -L Bw", "decay A+BK")),
    (certify_mod, "ellipsoid_bounds", "ellipsoid search"),
)
ALL_PHASES = ("decay -L Bw", "decay A+BK", "ellipsoid search")


class Instrument:
    """Wraps qfi_opt.sdp.run_clarabel and certify's phases; records solves and phase times.

    A target that this version of qfi_opt does not have is skipped (listed in ``skipped``).
    """

    def __init__(self) -> None:
        self.phase = "design"
        self.solves: list[SolveRecord] = []
        self.phase_time: dict[str, float] = defaultdict(float)
        self._seen: dict[tuple[Any, ...], list[np.ndarray]] = {}
        self._calls: dict[str, int] = defaultdict(int)
        self.skipped: list[str] = [
            f"{mod.__name__}.{name}" for mod, name, _ in PHASE_WRAPS if not hasattr(mod, name)
        ]
        if not hasattr(sdp_mod, "run_clarabel"):
            self.skipped.append("qfi_opt.sdp.run_clarabel")
        self.phases = tuple(
            p
            for p in ALL_PHASES
            if any(
                hasattr(mod, name) and p in ((ph,) if isinstance(ph, str) else ph)
                for mod, name, ph in PHASE_WRAPS
            )
        )
        self.counts_solves = hasattr(sdp_mod, "run_clarabel")

    def reset(self) -> None:
        self.solves.clear()
        self.phase_time.clear()
        self._seen.clear()
        self._calls.clear()
        self.phase = "design"

    def begin_certify(self) -> None:
        """Start of a certify call: the alternating phases start again at their first label."""
        self._calls.clear()
        self.phase = "certify (other)"

    @contextmanager
    def timed(self, phase: str) -> Iterator[None]:
        prev, self.phase = self.phase, phase
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.phase_time[phase] += time.perf_counter() - t0
            self.phase = prev

    def _record(self, q: Any, A: Any, b: Any, sol: Any, wall: float) -> None:
        A = A.tocsc()
        key = (A.shape, A.indptr.tobytes(), A.indices.tobytes())
        data = np.concatenate([np.ravel(q), A.data, np.ravel(b)]).astype(np.float64)
        seen = self._seen.setdefault(key, [])
        first = not seen
        repeat = any(np.allclose(data, d, rtol=1e-12, atol=0.0) for d in seen)
        seen.append(data)
        clar = float(getattr(sol, "solve_time", 0.0) or 0.0)
        ok = str(getattr(sol, "status", "")) == "Solved"
        kind = f"{A.shape[0]}x{A.shape[1]}"
        self.solves.append(SolveRecord(self.phase, kind, wall, clar, first, repeat, ok))

    @contextmanager
    def installed(self) -> Iterator[None]:
        inst = self
        saved: list[tuple[Any, str, Any]] = []

        def phase_wrapper(orig: Any, name: str, phase: str | tuple[str, ...]) -> Any:
            def wrapper(*a: Any, **kw: Any) -> Any:
                if isinstance(phase, str):
                    label = phase
                else:
                    label = phase[inst._calls[name] % len(phase)]
                    inst._calls[name] += 1
                with inst.timed(label):
                    return orig(*a, **kw)

            return wrapper

        for mod, name, phase in PHASE_WRAPS:
            if hasattr(mod, name):
                orig = getattr(mod, name)
                saved.append((mod, name, orig))
                setattr(mod, name, phase_wrapper(orig, name, phase))

        if self.counts_solves:
            orig_run = sdp_mod.run_clarabel
            saved.append((sdp_mod, "run_clarabel", orig_run))

            def run_clarabel(q: Any, A: Any, b: Any, cones: Any) -> Any:
                t0 = time.perf_counter()
                sol = orig_run(q, A, b, cones)
                inst._record(q, A, b, sol, time.perf_counter() - t0)
                return sol

            sdp_mod.run_clarabel = run_clarabel
        try:
            yield
        finally:
            for mod, name, orig in reversed(saved):
                setattr(mod, name, orig)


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
        inst.begin_certify()
        c = qfi_opt.certify(d, alpha=ALPHA)
        t2 = time.perf_counter()
    phases = dict(inst.phase_time)
    phases["certify (other)"] = (t2 - t1) - sum(phases.get(p, 0.0) for p in inst.phases)
    return Profiled(
        t1 - t0, t2 - t1, phases, list(inst.solves), c.observer.method, c.closed_loop.method
    )


# --- reporting ----------------------------------------------------------------------------


def ms(x: float) -> str:
    return f"{1e3 * x:8.2f}"


# (module, attribute path, label) -> a row; cumulative times, nested (not additive). A function
# is found in the profile by its code object (file, first line, name); one this version of
# qfi_opt does not have is listed as skipped. Module None: a builtin, matched by its name.
PROFILE_ROWS: tuple[tuple[Any, str, str], ...] = (
    (certify_mod, "certify", "certify (total)"),
    (certify_mod, "certify_arrays", "  certify_arrays"),
    (certify_mod, "decay_bounds", "    decay_bounds (-L Bw, A+BK)"),
    (certify_mod, "verify_decay", "      verify_decay (decay candidates)"),
    (lmi_mod, "decay_lmi", "      lmi.decay_lmi (decay-rate LMIs)"),
    (certify_mod, "ellipsoid_bounds", "    ellipsoid_bounds"),
    (certify_mod, "ellipsoid_Q", "      ellipsoid_Q (Lyapunov eq. per rate)"),
    (sdp_mod, "BatchSDP.solve", "  sdp.BatchSDP.solve (all SDP solves)"),
    (sdp_mod, "run_clarabel", "    sdp.run_clarabel"),
    (None, "<method 'solve' of 'builtins.DefaultSolver' objects>", "      Clarabel's own solve"),
    (verify_mod, "min_eig_lower", "  verify.min_eig_lower (all calls)"),
    (verify_mod, "is_positive_definite", "  verify.is_positive_definite"),
)


def _profile_key(mod: Any, path: str) -> tuple[str, int, str] | None:
    """The pstats key (file, line, name) of ``mod.path``; None when it does not exist."""
    obj = mod
    for part in path.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            return None
    code = getattr(inspect.unwrap(obj), "__code__", None)
    if code is None:
        return None
    return (code.co_filename, code.co_firstlineno, code.co_name)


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
    keys = {
        label: (_profile_key(mod, path) if mod is not None else path)
        for mod, path, label in PROFILE_ROWS
    }
    total_key = keys[PROFILE_ROWS[0][2]]
    total = raw[total_key][3] if total_key in raw else 0.0
    print()
    print(f"cProfile of {reps} x certify({case.name}) (profiler overhead inflates the times;")
    print("compare the shares). Cumulative, nested, not additive; per certify call:")
    print(f"{'':<42} {'calls':>7} {'ms':>8} {'share':>6}")
    skipped = []
    for mod, path, label in PROFILE_ROWS:
        key = keys[label]
        if key is None:
            skipped.append(f"{mod.__name__}.{path}")
            print(f"{label:<42} {'skipped: not in this qfi_opt':>23}")
            continue
        if isinstance(key, str):  # a builtin: every entry of that name
            hits = [v for (f, _ln, name), v in raw.items() if f == "~" and name == key]
        else:
            hits = [raw[key]] if key in raw else []
        nc = sum(v[1] for v in hits)
        ct = sum(v[3] for v in hits)
        share = ct / total if total else math.nan
        print(f"{label:<42} {nc / reps:7.1f} {1e3 * ct / reps:8.2f} {100 * share:5.1f}%")
    if skipped:
        print("  profile rows skipped (not found): " + ", ".join(skipped))
    print("top entries by own time (all calls):")
    print_top_entries(pr, 8, width=140, strip_cwd=False)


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
    wrapped = [f"{m.__name__}.{n}" for m, n, _ in PHASE_WRAPS if hasattr(m, n)]
    if inst.counts_solves:
        wrapped.append("qfi_opt.sdp.run_clarabel")
    print("  wrapped: " + ", ".join(wrapped))
    if inst.skipped:
        print("  SKIPPED (not in this qfi_opt, so not timed): " + ", ".join(inst.skipped))
    cols = ("design", *inst.phases, "certify (other)")
    hdr = f"{'group':<13} " + " ".join(f"{c[:11]:>11}" for c in cols) + f" {'certify':>9}"
    print(hdr)
    print("-" * len(hdr))
    for g, ps in prof.items():
        vals = [statistics.fmean(p.design_s for p in ps)]
        vals += [statistics.fmean(p.phases.get(c, 0.0) for p in ps) for c in cols[1:]]
        cert = statistics.fmean(p.certify_s for p in ps)
        print(f"{g:<13} " + " ".join(f"{1e3 * v:11.2f}" for v in vals) + f" {1e3 * cert:9.2f}")

    print()
    if not inst.counts_solves:
        print("SDP solves: not counted (qfi_opt.sdp.run_clarabel not found).")
    print("SDP solves per plant (mean) by phase, and the time inside qfi_opt.sdp.run_clarabel:")
    print("  wall = Clarabel's setup + solve; clarabel = Clarabel's reported solve time; first =")
    print("  the run's first solve of a conic problem of its size (the cvxpy compile is not in it:")
    print("  BatchSDP templates are built once per size and cached); dup = re-solve of data (q, A,")
    print("  b) already solved (equal to 1e-12 relative); failed = status not Solved; other = the")
    print(
        "  phase's time outside run_clarabel (stacking the data, unpacking, verifying candidates)."
    )
    hdr = (
        f"{'group':<13} {'phase':<17} {'solves':>6} {'failed':>6} {'dup':>5} {'wall ms':>8} "
        f"{'clarabel':>8} {'ms/first':>8} {'ms/later':>8} {'other ms':>8}"
    )
    print(hdr)
    print("-" * len(hdr))
    for g, ps in prof.items():
        nplants = len(ps)
        for phase in ("design", *inst.phases):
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
