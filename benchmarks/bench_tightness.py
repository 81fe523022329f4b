"""Tightness: certified bound / reachable worst case, per bound, for the 4WS over 5-60 m/s.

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
import _common  # noqa: F401

# isort: split

import argparse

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
    parser.add_argument("--quick", action="store_true", help="4 speeds instead of 12")
    args = parser.parse_args()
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


if __name__ == "__main__":
    main()
