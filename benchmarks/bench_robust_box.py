"""Robust box bounds: the state and error bounds over a box of cars against each car's own.

The 4WS over 5-60 m/s (56 grid points), alpha = 0.1 (||dw/dt||), w_max = 1e-3 (||w||), the box
m in [1300, 1800] kg x kf in [51200, 70400] N/rad (the README's). Per grid interval:

* ``box``: the proven limsup ||x|| (and ||e||) over the interval times the whole box
  (``qfi_opt.schedule(..., uncertain=...)``);
* ``per car``: the largest bound the same proof gives single cars (cells of one point) at the
  interval's ends and midpoint times the box's corners, edge midpoints and centre: what the box
  bound can at best approach;
* ``reached``: the largest steady state of those cars under admissible disturbances
  (w = a sin(omega t), a = min(w_max, alpha / omega), 60 omegas in [1e-2, 1e3], and
  w = +-w_max), computed here from the true car's closed loop (numpy): a lower bound of the true
  limsup, which every bound must cover (checked).

Prints the whole-range figures, the worst intervals, pieces and CPU time. Run:
``python benchmarks/bench_robust_box.py [--quick]`` (``--quick``: 5-20 m/s).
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
import time
import warnings

import numpy as np

import qfi_opt
from qfi_opt.robust import Cell, RobustOptions, certify_cells, check_uncertain, robust_problem
from qfi_opt.robust.cells import point_matrices

ALPHA, W_MAX = 0.1, 1e-3
BOX = {"m": (1300.0, 1800.0), "kf": (51200.0, 70400.0)}


def reached(F: np.ndarray, G1: np.ndarray, n: int) -> tuple[float, float]:
    """The largest steady-state ||x|| and ||e|| under the admissible disturbances above."""
    nz, nw = F.shape[0], G1.shape[1]
    G2 = np.vstack([np.zeros((n, nw)), -np.eye(nw)])
    z = np.linalg.solve(F, G1 @ np.full(nw, W_MAX))
    px, pe = float(np.linalg.norm(z[:n])), float(np.linalg.norm(z[n:]))
    t = np.linspace(0.0, 2 * np.pi, 64, endpoint=False)
    for omega in np.geomspace(1e-2, 1e3, 60):
        a = min(W_MAX, ALPHA / omega)
        ph = np.linalg.solve(1j * omega * np.eye(nz) - F, (G1 + 1j * omega * G2) @ np.full(nw, a))
        Z = np.imag(ph[None, :] * np.exp(1j * t)[:, None])
        px = max(px, float(np.linalg.norm(Z[:, :n], axis=1).max()))
        pe = max(pe, float(np.linalg.norm(Z[:, n:], axis=1).max()))
    return px, pe


def cars_of(v_lo: float, v_hi: float) -> np.ndarray:
    (m0, m1), (k0, k1) = BOX["m"], BOX["kf"]
    axes = [
        np.array([v_lo, 0.5 * (v_lo + v_hi), v_hi]),
        np.array([m0, 0.5 * (m0 + m1), m1]),
        np.array([k0, 0.5 * (k0 + k1), k1]),
    ]
    return np.array(np.meshgrid(*axes, indexing="ij")).reshape(3, -1).T


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="5-20 m/s only")
    args = ap.parse_args()
    grid = np.linspace(5.0, 20.0, 16) if args.quick else np.linspace(5.0, 60.0, 56)
    plant = qfi_opt.load_model("four_wheel_steering")
    warnings.simplefilter("ignore", RuntimeWarning)
    cpu = time.process_time()
    s = qfi_opt.schedule(plant, "v", grid, alpha=ALPHA, uncertain=BOX, w_max=W_MAX)
    cpu = time.process_time() - cpu
    rob = s.uncertain
    assert rob is not None
    box = check_uncertain(s.model, "v", BOX)
    pts = s.points
    prob = robust_problem(
        s.model, "v", s.grid, (s.K, s.L), (pts.closed_loop.P, pts.observer.P), box,
        RobustOptions(alpha=ALPHA, w_max=W_MAX),
    )  # fmt: skip
    rows = []
    for c in rob.intervals:
        cars = cars_of(c.v_lo, c.v_hi)
        each = certify_cells(prob, [Cell(p[0], p[0], p[1:], p[1:]) for p in cars])
        F, G1 = point_matrices(prob, cars)
        tr = np.array([reached(F[k], G1[k], s.model.n) for k in range(len(cars))])
        px, pe = max(r.state_bound for r in each), max(r.error_bound for r in each)
        assert np.all(tr[:, 0] <= c.state_bound) and np.all(tr[:, 1] <= c.error_bound), c
        assert np.all(tr[:, 0] <= [r.state_bound for r in each]), c
        rows.append((c.v_lo, c.v_hi, c.state_bound, px, tr[:, 0].max(), c.error_bound, pe,
                     tr[:, 1].max(), c.pieces))  # fmt: skip
    R = np.array(rows)
    print(
        f"certified {rob.certified}; CPU {cpu:.1f} s for the schedule; {int(R[:, 8].sum())} pieces"
    )
    print("| | box | per car | reached | box / per car |")
    print("|---|---|---|---|---|")
    for name, (b, p, t) in (("limsup ||x||", (2, 3, 4)), ("limsup ||e||", (5, 6, 7))):
        print(f"| {name} | {R[:, b].max():.4g} | {R[:, p].max():.4g} | {R[:, t].max():.3g} | "
              f"{R[:, b].max() / R[:, p].max():.2f} |")  # fmt: skip
    ratio = R[:, 2] / R[:, 3]
    k = int(np.argmax(ratio))
    print(f"worst interval (box / per car, ||x||): [{R[k, 0]:g}, {R[k, 1]:g}] m/s, {ratio[k]:.2f} "
          f"({R[k, 2]:.4g} vs {R[k, 3]:.4g}); median {np.median(ratio):.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
