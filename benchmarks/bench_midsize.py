"""design + certify of mid-size random plants against ONE cvxpy + Clarabel solve of the decay LMI.

For each n, in a fresh subprocess (so its peak memory is its own): a seeded random matched plant
(A n x n standard normal divided by sqrt(n), so its spectrum stays O(1) as n grows; B n x m
standard normal with m = max(2, n // 4) inputs; Bw = B T, T m x 2), ``qfi_opt.design(plant, Q=I, R=I)`` then
``qfi_opt.certify(design, alpha=0.1)``, timed together; then the peer, timed in the same process:
one cvxpy problem of the n x n decay-rate LMI of the same closed loop F = A + B K (P >= I,
P <= t I, F'P + PF - 2 beta P <= -1e-6 I, minimise t, beta = s / 2 with s the spectral abscissa
of F), built and solved by cvxpy with Clarabel (its default settings). The ratio is
(design + certify) / peer; the target is <= 5. Peak memory is VmHWM of the subprocess.

    python benchmarks/bench_midsize.py            # n = 12, 20, 30, 40, 60
    python benchmarks/bench_midsize.py --quick    # n = 12, 20
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # sets single-threaded BLAS before numpy is imported

SEED = 20240611
ALPHA = 0.1
TARGET = 5.0
TIMEOUT = 3600.0


def inputs(n: int) -> int:
    """Inputs of the random plant of size n (with 2 inputs, random plants of n >= 40 states are
    so nearly uncontrollable that their LQR solution does not verify)."""
    return max(2, n // 4)


def plant(n: int, k: int = 0):  # type: ignore[no-untyped-def]
    import numpy as np

    import qfi_opt

    rng = np.random.default_rng([SEED, n, k])
    A = rng.standard_normal((n, n)) / math.sqrt(n)  # spectral radius ~1 at every n
    m = inputs(n)
    B = rng.standard_normal((n, m))
    T = rng.standard_normal((m, 2))
    return qfi_opt.LinearPlant(A, B, B @ T, name=f"random n={n} #{k}")


def peer_solve(F):  # type: ignore[no-untyped-def]
    """One cvxpy + Clarabel solve of the decay LMI of F; returns (seconds, cvxpy status)."""
    import cvxpy as cp
    import numpy as np

    n = F.shape[0]
    beta = 0.5 * float(np.linalg.eigvals(F).real.max())
    t0 = time.perf_counter()
    P, t = cp.Variable((n, n), symmetric=True), cp.Variable()
    eye = np.eye(n)
    G = F.T @ P + P @ F - 2 * beta * P
    cons = [P >> eye, P << t * eye, 0.5 * (G + G.T) << -1e-6 * eye]
    prob = cp.Problem(cp.Minimize(t), cons)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            prob.solve(solver=cp.CLARABEL)
            status = str(prob.status)
        except cp.error.SolverError:
            status = "solver error"
    return time.perf_counter() - t0, status


def child(n: int) -> int:
    """design + certify, then the peer, at size n; print one JSON line."""
    import qfi_opt

    p = plant(n)
    import numpy as np

    _common.reset_peak_rss()
    t0 = time.perf_counter()
    d = qfi_opt.design(p, Q=np.eye(n), R=np.eye(inputs(n)))
    t1 = time.perf_counter()
    c = qfi_opt.certify(d, alpha=ALPHA)
    t2 = time.perf_counter()
    peak = _common.proc_status_mib("VmHWM")["VmHWM"]
    peer, status = peer_solve(p.A + p.B @ d.K)
    out = {
        "n": n,
        "design": t1 - t0,
        "certify": t2 - t1,
        "peer": peer,
        "peer_status": status,
        "verified": bool(c.verified),
        "peak_MiB": peak,
        "closed_loop_method": c.closed_loop.method,
        "M0_over_beta0": c.closed_loop.M / abs(c.closed_loop.beta),
        "state_bound": c.state_bound,
        "error_bound": c.error_bound,
    }
    print(json.dumps(out))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="n = 12 and 20 only")
    ap.add_argument("--n", type=int, nargs="*", default=None, help="sizes to run")
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        return child(args.child)
    sizes = args.n or ([12, 20] if args.quick else [12, 20, 30, 40, 60])
    _common.print_machine(lqr_backend=False, memory=True)
    print(
        f"random matched plants (seed [{SEED}, n, 0]; A / sqrt(n), m = max(2, n // 4) inputs, "
        f"nw = 2), Q = I, R = I, alpha = {ALPHA}; one fresh "
        "subprocess per n; peer = one cvxpy + Clarabel solve of the n x n decay LMI"
    )
    hdr = (
        f"{'n':>3} {'design s':>9} {'certify s':>9} {'peer s':>8} {'ratio':>6} {'target':>6} "
        f"{'verified':>8} {'peak MiB':>8}  {'M0/|beta0|':>10}  closed-loop certificate; peer status"
    )
    print(hdr)
    print("-" * len(hdr))
    rows = []
    for n in sizes:
        r = _common.run_child(__file__, n, TIMEOUT)
        if r is None:
            continue
        rows.append(r)
        ours = r["design"] + r["certify"]
        ratio = ours / r["peer"]
        verdict = "met" if ratio <= TARGET else "MISSED"
        print(
            f"{n:>3} {r['design']:9.2f} {r['certify']:9.2f} {r['peer']:8.2f} {ratio:6.2f} "
            f"{verdict:>6} {r['verified']!s:>8} {r['peak_MiB']:8.0f}  {r['M0_over_beta0']:10.4g}  "
            f"{r['closed_loop_method']}; {r['peer_status']}"
        )
    if len(rows) >= 2:
        a, b = rows[0], rows[-1]
        ta, tb = a["design"] + a["certify"], b["design"] + b["certify"]
        expo = math.log(tb / ta) / math.log(b["n"] / a["n"])
        pexpo = math.log(b["peer"] / a["peer"]) / math.log(b["n"] / a["n"])
        print(
            f"growth n = {a['n']} -> {b['n']}: design + certify ~ n^{expo:.1f}, "
            f"peer solve ~ n^{pexpo:.1f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
