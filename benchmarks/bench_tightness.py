"""Tightness: certified bound / reachable worst case, over random matched plants (and the 4WS).

Default: 30 random matched plants of n = 2..6 (seeded): a third plain random, a third strongly
non-normal (a large strictly upper part added to A), a third with a user-given L that makes
-L Bw a Jordan block (when nw >= 2). Per plant, the reachable worst case comes from
:func:`qfi_opt.worst_case_disturbance` (its ``reachable``), and the ratios printed are
"before": the bounds with the L1 bound of entrywise interval powers (``method="entrywise"``,
the closed loop's decay certificate by the Lyapunov equation alone, as before), and "after":
``certify(..., tight=True)`` (the L1 bound in the Lyapunov norm, :mod:`qfi_opt.l1_bound`, and
its direction-wise refinement, :mod:`qfi_opt.direction_bound`). The error bound is
min(Theorem 1, L1), the state bound min(cascade, ellipsoid, L1, L1 by direction); "x: no dir"
is the state bound without the direction-wise one (the previous ``tight=True``). The time of
``certify(..., tight=True)`` per plant is printed at the end.

``--4ws``: the table below for the 4WS over 5-60 m/s.

For z' = F z + G d with ||d|| <= alpha, the reachable worst case of ||C z|| is
alpha sup_{||c|| = 1} int_0^inf ||G' exp(F' s) C' c|| ds (reached by the input
d = alpha G' exp(F'(T - t)) C' c / ||.||). It is computed here independently of qfi_opt (scipy
expm, trapezoid quadrature, c scanned over 720 directions of the unit circle), for

* the estimation error e (F = -L Bw, G = -I, eq. (5)): Theorem 1's alpha M / |beta| (the paper's
  LMI bound) and the rigorous L1 bound (certify(..., tight=True));
* the state x of the closed loop (15): the paper's cascade (proof of Corollary 2), the invariant
  ellipsoid and the rigorous L1 bound.

A ratio of 1.0 is a bound that is reached; every ratio must be >= 1 (soundness). Run:
``python benchmarks/bench_tightness.py [--quick]``.
"""

from __future__ import annotations

import os
import sys

# This script's folder first on sys.path, so that `_common` is found however the script is started.
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

# Before numpy: importing _common sets OPENBLAS_NUM_THREADS / OMP_NUM_THREADS unless they are set.
import _common

# isort: split

import argparse
import math
import time

import numpy as np
import scipy.integrate
import scipy.linalg

import qfi_opt

ALPHA = 1.0


def reachable(F: np.ndarray, G: np.ndarray, C: np.ndarray, points: int = 4001) -> float:
    """sup over unit c (720 directions for 2-D C z, exact for 1-D) of int ||G' exp(F' s) C' c|| ds."""
    s_max = -np.linalg.eigvals(F).real.max()
    s = np.linspace(0.0, 40.0 / s_max, points)
    step = scipy.linalg.expm(F.T * (s[1] - s[0]))
    p = C.shape[0]
    if p == 1:
        dirs = np.array([[1.0]])
    else:
        th = np.linspace(0.0, np.pi, 720, endpoint=False)
        dirs = np.stack([np.cos(th), np.sin(th)], axis=1)
    Y = (C.T @ dirs.T).T  # (K, nz)
    vals = np.empty((points, dirs.shape[0]))
    for k in range(points):
        vals[k] = np.linalg.norm(Y @ G, axis=1)
        Y = Y @ step.T
    return float(scipy.integrate.trapezoid(vals, s, axis=0).max())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer plants (8) or speeds (4)")
    parser.add_argument("--4ws", dest="fws", action="store_true", help="the 4WS table instead")
    parser.add_argument("--plants", type=int, default=30, help="random plants (default 30)")
    args = parser.parse_args()
    _common.print_machine()
    if not args.fws:
        random_plants(8 if args.quick else args.plants)
        return
    speeds = np.linspace(5.0, 60.0, 4 if args.quick else 12)
    model = qfi_opt.load_model("four_wheel_steering")
    head = (
        f"{'v':>5} | {'err: Thm 1':>10} {'err: L1':>8} | {'x: cascade':>10} {'x: ellipsoid':>12} "
        f"{'x: L1':>7} | {'reach e':>9} {'reach x':>9}"
    )
    print(
        "certified bound / reachable worst case (alpha = 1); reachable values in the last columns"
    )
    print(head)
    print("-" * len(head))
    rows = []
    for v in speeds:
        d = qfi_opt.design(model.linearize(v=float(v)))
        c = qfi_opt.certify(d, alpha=ALPHA, tight=True)
        p = d.plant
        n, nw = p.n, p.nw
        F = -d.L @ p.Bw
        re = ALPHA * reachable(F, -np.eye(nw), np.eye(nw))
        Acl = np.block([[p.A + p.B @ d.K, p.B @ d.Kw], [np.zeros((nw, n)), F]])
        G = np.vstack([np.zeros((n, nw)), -np.eye(nw)])
        C = np.hstack([np.eye(n), np.zeros((n, nw))])
        rx = ALPHA * reachable(Acl, G, C)
        sb = c.state_bounds
        assert c.error_bound_l1 is not None
        row = (
            c.error_bound / re,
            c.error_bound_l1 / re,
            sb["cascade"] / rx,
            sb["ellipsoid"] / rx,
            sb["l1"] / rx,
        )
        rows.append(row)
        print(
            f"{v:5.1f} | {row[0]:10.4f} {row[1]:8.4f} | {row[2]:10.3f} {row[3]:12.3f} {row[4]:7.3f} | "
            f"{re:9.4g} {rx:9.4g}"
        )
    arr = np.array(rows)
    print("-" * len(head))
    print(
        f"{'max':>5} | {arr[:, 0].max():10.4f} {arr[:, 1].max():8.4f} | {arr[:, 2].max():10.3f} "
        f"{arr[:, 3].max():12.3f} {arr[:, 4].max():7.3f} |"
    )
    print(
        f"{'min':>5} | {arr[:, 0].min():10.4f} {arr[:, 1].min():8.4f} | {arr[:, 2].min():10.3f} "
        f"{arr[:, 3].min():12.3f} {arr[:, 4].min():7.3f} |"
    )
    if (arr < 1.0 - 2e-3).any():
        raise SystemExit("a certified bound is below the reachable worst case: UNSOUND")


def _plants(count: int, seed: int = 1) -> list[qfi_opt.Design]:
    """The seeded random matched designs described in the module docstring."""
    from qfi_opt.plant import check_stabilizable

    rng = np.random.default_rng(seed)
    out: list[qfi_opt.Design] = []
    while len(out) < count:
        n, m = int(rng.integers(2, 7)), int(rng.integers(1, 4))
        nw = int(rng.integers(1, min(m, n) + 1))
        A = rng.normal(size=(n, n)) + rng.uniform(-1.5, 1.0) * np.eye(n)
        if len(out) % 3 == 1:
            A = A + np.triu(rng.normal(size=(n, n)) * 4.0, 1)
        B = rng.normal(size=(n, m))
        Bw = B @ rng.normal(size=(m, nw))
        p = qfi_opt.LinearPlant(A, B, Bw)
        if check_stabilizable(p, raise_error=False).value < 0.05:
            continue
        if np.linalg.svd(Bw, compute_uv=False)[-1] < 0.05:
            continue
        L = None
        if len(out) % 3 == 2 and nw >= 2:
            J = -rng.uniform(0.5, 3.0) * np.eye(nw) + np.diag(np.full(nw - 1, rng.uniform(1, 5)), 1)
            L = -J @ np.linalg.pinv(Bw)  # -L Bw = J
        out.append(qfi_opt.design(p, Q=np.eye(n), R=np.eye(m), L=L))
    return out


def _before(d: qfi_opt.Design, c: qfi_opt.Certificate) -> tuple[float, float, float]:
    """Error and state bound with the entrywise L1 bounds (the closed loop's decay certificate
    by the Lyapunov equation, as before the Lyapunov-norm bound), and that state L1 bound."""
    from qfi_opt.verify import Enclosure, exact

    cm = sys.modules["qfi_opt.certify"]
    p = d.plant
    n, nw = p.n, p.nw
    F = -d.L @ p.Bw
    Acl = np.block([[p.A + p.B @ d.K, p.B @ d.Kw], [np.zeros((nw, n)), F]])
    eye = np.eye(nw)
    Fe = -(exact(d.L) @ exact(p.Bw))
    Fs = Enclosure(Fe.mid[None], Fe.rad[None])
    e_l1 = float(cm.l1_gains(Fs, -eye, eye, cm.decay_bounds(Fs), method="entrywise")[0])
    Ae = exact(Acl[None])
    G = np.vstack([np.zeros((n, nw)), -eye])
    C = np.hstack([np.eye(n), np.zeros((n, nw))])
    dz = cm.decay_bounds(Ae, search="none")
    x_l1 = float(cm.l1_gains(Ae, G, C, dz, method="entrywise")[0])
    sb = c.state_bounds
    state = min(sb["cascade"], sb["ellipsoid"], ALPHA * x_l1)
    return min(c.error_bound, ALPHA * e_l1), state, x_l1


def random_plants(count: int) -> None:
    """Print per plant and summary ratios before / after (see the module docstring)."""
    head = (
        f"{'n':>2} {'nw':>2} {'kind':>9} | {'err before':>10} {'after':>7} | {'x before':>9} "
        f"{'after':>7} | {'Thm 1':>7} {'x: ell':>7} {'x: L1':>7} {'no dir':>7} {'x: dir':>7}"
    )
    print(f"certified bound / reachable worst case (alpha = 1), {count} random matched plants")
    print(head)
    print("-" * len(head))
    kinds = ("random", "nonnormal", "jordan L")
    rows = []
    wrapped = [0, 0]  # state L1 bounds inf or above 1e3 x the worst case: before, after
    seconds = []
    for k, d in enumerate(_plants(count)):
        t0 = time.perf_counter()
        c = qfi_opt.certify(d, alpha=ALPHA, tight=True)
        seconds.append(time.perf_counter() - t0)
        p = d.plant
        s = -max(
            np.linalg.eigvals(-d.L @ p.Bw).real.max(), np.linalg.eigvals(p.A + p.B @ d.K).real.max()
        )
        T = 40.0 / s
        re = qfi_opt.worst_case_disturbance(d, alpha=ALPHA, t_final=T, target="error").reachable
        rx = qfi_opt.worst_case_disturbance(d, alpha=ALPHA, t_final=T, target="state").reachable
        e_old, x_old, l1_old = _before(d, c)
        wrapped[0] += not (math.isfinite(l1_old) and l1_old < 1e3 * rx)
        wrapped[1] += not (math.isfinite(c.state_bounds["l1"]) and c.state_bounds["l1"] < 1e3 * rx)
        assert c.error_bound_l1 is not None
        e_new = min(c.error_bound, c.error_bound_l1)
        row = (
            e_old / re,
            e_new / re,
            x_old / rx,
            c.state_bound / rx,
            c.error_bound / re,
            c.state_bounds["ellipsoid"] / rx,
            c.state_bounds["l1"] / rx,
            min(v for key, v in c.state_bounds.items() if key != "l1_direction") / rx,
            c.state_bounds["l1_direction"] / rx,
        )
        rows.append(row)
        kind = kinds[k % 3] if not (k % 3 == 2 and p.nw < 2) else "random"
        print(
            f"{p.n:2d} {p.nw:2d} {kind:>9} | {row[0]:10.4f} {row[1]:7.4f} | {row[2]:9.4f} "
            f"{row[3]:7.4f} | {row[4]:7.4f} {row[5]:7.4f} {row[6]:7.4f} {row[7]:7.4f} {row[8]:7.4f}"
        )
    arr = np.array(rows)
    print("-" * len(head))
    for name, f in (("median", np.median), ("max", np.max), ("min", np.min)):
        v = f(arr, axis=0)
        print(
            f"{name:>15} | {v[0]:10.4f} {v[1]:7.4f} | {v[2]:9.4f} {v[3]:7.4f} | {v[4]:7.4f} "
            f"{v[5]:7.4f} {v[6]:7.4f} {v[7]:7.4f} {v[8]:7.4f}"
        )
    print(f"state L1 bound inf or > 1e3 x the worst case: before {wrapped[0]}, after {wrapped[1]}")
    sec = np.array(seconds)
    print(f"certify(tight=True) per plant: median {np.median(sec):.2f} s, max {sec.max():.2f} s")
    print("targets: state median <= 1.10, max <= 1.30; error max <= 1.30; every ratio >= 1")
    if (arr < 1.0 - 2e-3).any():
        raise SystemExit("a certified bound is below the reachable worst case: UNSOUND")


if __name__ == "__main__":
    main()
