"""The certificate parts of qfi_opt.schedule attacked directly, decided in exact arithmetic.

For the 4WS vehicle (paper sec. 5.2) A(v), B(v), Bw(v) are rational functions of v (eqs. (24),
(26)), so at any float speed v they are computed exactly in Fractions from the model's float
parameters; the deployed gains are the floats ``Schedule.gains_at(v)`` returns. Then:

* every piece's enclosure of A + B K and -L Bw contains the exact matrices at speeds sampled
  in it (its ends, the floats next to them, inside);
* every piece's decay certificate holds exactly at those speeds (P > 0, 2 beta P - F'P - PF > 0,
  M^2 >= cond P), also when the certificates are fed optimistic estimates and wrong Lyapunov
  candidates;
* the time-varying certificate's common P, also when the common-Lyapunov LMI hands back a wrong
  one, satisfies the decay inequality exactly for the closed loop (15) at sampled speeds (and
  rates dv/dt);
* the matching condition is "proven" only where it holds at every speed of a piece.
"""

from __future__ import annotations

import importlib
import itertools
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from _exact import add, cond_at_most, decay_holds, frac, matmul, neg, scale
from _models import fws_exact, two_state_model
from _schedule import record_levels

import qfi_opt
from qfi_opt import load_model, schedule
from qfi_opt.schedule import _enclose, _PlantIntervals

cm = importlib.import_module("qfi_opt.certify")
intervals_module = importlib.import_module("qfi_opt.schedule.intervals")
tv_module = importlib.import_module("qfi_opt.schedule.time_varying")
matching_module = importlib.import_module("qfi_opt.schedule.matching")
enclosure_module = importlib.import_module("qfi_opt.schedule.enclosure")

GRID = np.linspace(5.0, 60.0, 5)  # coarse: the proofs need bisection


def speeds_in(lo: float, hi: float, rng: np.random.Generator) -> list[float]:
    inside = list(rng.uniform(lo, hi, size=2)) if hi > lo else []
    return [lo, hi, float(np.nextafter(lo, hi)), float(np.nextafter(hi, lo)), *inside]


def exact_loop(sched, v: float):
    """Exact A + B K, -L Bw and B Kw at v with the deployed float gains."""
    A, B, Bw = fws_exact(v)
    K, Kw, L = sched.gains_at(v)
    AK = add(A, matmul(B, frac(K)))
    F = neg(matmul(frac(L), Bw))
    return AK, F, matmul(B, frac(Kw))


def contains(enc_mid: np.ndarray, enc_rad: np.ndarray, X: list) -> bool:
    mid, rad = frac(enc_mid), frac(enc_rad)
    return all(
        mid[i][j] - rad[i][j] <= X[i][j] <= mid[i][j] + rad[i][j]
        for i in range(len(X))
        for j in range(len(X[0]))
    )


@pytest.fixture(scope="module")
def fws() -> qfi_opt.SymbolicPlant:
    return load_model("four_wheel_steering")


@pytest.fixture
def sched(fws):
    # computed in each test that uses it (not shared): mutation testing then knows which tests
    # rest on the schedule's certificate functions
    return schedule(fws, "v", GRID, alpha=0.1)


# --- the enclosures of the pieces ------------------------------------------------------------------
def test_piece_enclosures_contain_the_exact_deployed_loop(fws, sched):
    pi = _PlantIntervals.build(fws, "v")
    rng = np.random.default_rng(1)
    seg, lo, hi = [], [], []
    for i in range(GRID.size - 1):
        a, b = GRID[i], GRID[i + 1]
        cuts = np.sort(rng.uniform(a, b, size=3))
        edges = [a, *cuts, b]
        for x, y in itertools.pairwise(edges):
            seg.append(i), lo.append(x), hi.append(y)
        seg.append(i), lo.append(a), hi.append(b)  # the whole interval
        w = float(rng.uniform(a, b))
        seg.append(i), lo.append(w), hi.append(float(np.nextafter(w, b)))  # one ulp wide
    p = _enclose(pi, sched, np.array(seg), np.array(lo), np.array(hi))
    for k in range(len(seg)):
        for v in speeds_in(lo[k], hi[k], rng):
            AK, F, _ = exact_loop(sched, v)
            assert contains(p.AK.mid[k], p.AK.rad[k], AK), ("A + B K", lo[k], hi[k], v)
            assert contains(p.F.mid[k], p.F.rad[k], F), ("-L Bw", lo[k], hi[k], v)
            _, _, Bw = fws_exact(v)
            assert contains(p.Bw.mid[k], p.Bw.rad[k], Bw)


def test_the_radius_covers_the_rounded_centre():
    # c = fl((lo + hi) / 2) is off by up to u |c|: |v - c| for v at either end must be covered
    rng = np.random.default_rng(2)
    lo = rng.uniform(1.0, 100.0, size=200)
    hi = lo + np.abs(rng.normal(size=200)) * 10.0 ** rng.integers(-15, 0, size=200) * lo
    hi[:20] = np.nextafter(lo[:20], np.inf)
    c = 0.5 * (lo + hi)
    r = enclosure_module._radius(lo, hi, c)
    for k in range(lo.size):
        for v in (lo[k], hi[k]):
            assert abs(Fraction(v) - Fraction(c[k])) <= Fraction(r[k])


def test_gain_enclosure_contains_the_deployed_interpolation(sched):
    # K(v) = K_i + s (K_{i+1} - K_i), s = (v - v_i) / h, computed in floats as gains_at does
    rng = np.random.default_rng(3)
    G = sched.K
    for i in range(GRID.size - 1):
        v0, v1 = GRID[i], GRID[i + 1]
        for _ in range(6):
            a, b = np.sort(rng.uniform(v0, v1, size=2))
            Gc, dG, r = enclosure_module._gain_enclosure(
                G[[i]], G[[i + 1]], np.array([a]), np.array([b]), np.array([v0]), np.array([v1])
            )
            GS = enclosure_module._widen(Gc, dG, r)
            for v in speeds_in(a, b, rng):
                K, _, _ = sched.gains_at(v)
                if not (v0 <= v < v1):
                    continue  # deployed from the next interval (the same value at its end)
                assert contains(GS.mid[0], GS.rad[0], frac(K)), (i, a, b, v)


# --- the decay certificates of the pieces ---------------------------------------------------------
def _check_levels(sched, levels, rng, per_piece: int = 2) -> int:
    checked = 0
    for level in levels:
        p = level.pieces
        for k in np.flatnonzero(level.ok):
            obs, cl = level.observer.at(int(k)), level.closed_loop.at(int(k))
            for v in speeds_in(float(p.lo[k]), float(p.hi[k]), rng)[: 2 + per_piece]:
                AK, F, _ = exact_loop(sched, v)
                assert decay_holds(F, obs.P, obs.beta), ("-L Bw", p.lo[k], p.hi[k], v)
                assert decay_holds(AK, cl.P, cl.beta), ("A + B K", p.lo[k], p.hi[k], v)
            assert cond_at_most(obs.P, obs.M) and cond_at_most(cl.P, cl.M)
            checked += 1
    return checked


def test_piece_certificates_hold_exactly(monkeypatch, fws):
    levels = record_levels(monkeypatch)
    s = schedule(fws, "v", GRID, alpha=0.1)
    assert s.certified
    assert _check_levels(s, levels, np.random.default_rng(4)) >= GRID.size - 1


@pytest.mark.parametrize("factor", [1e-6, 0.05, 0.5])
def test_piece_certificates_with_optimistic_estimates_hold_exactly(monkeypatch, fws, factor):
    estimate = cm._estimate

    def optimistic(F, P):
        beta, M = estimate(F, P)
        return beta - factor * np.abs(beta), M

    monkeypatch.setattr(cm, "_estimate", optimistic)
    levels = record_levels(monkeypatch)
    s = schedule(fws, "v", GRID, alpha=0.1, depth=3)
    _check_levels(s, levels, np.random.default_rng(5))
    for c in s.intervals:  # what an interval claims rests on its pieces' proofs
        if c.verified:
            assert c.beta < 0 and c.beta0 < 0


def test_piece_certificates_with_wrong_lyapunov_candidates_hold_exactly(monkeypatch, fws):
    # every candidate P of the pieces replaced by the Lyapunov matrix of the transposed (a
    # different) matrix, scaled badly: what verifies must still be true
    original = intervals_module._lyapunov_candidates

    def wrong(M):
        P = original(np.swapaxes(M, 1, 2) + 0.3 * np.eye(M.shape[1]))
        d = np.geomspace(1.0, 1e-3, M.shape[1])
        return d[None, :, None] * P * d[None, None, :]

    monkeypatch.setattr(intervals_module, "_lyapunov_candidates", wrong)
    levels = record_levels(monkeypatch)
    s = schedule(fws, "v", GRID, alpha=0.1, depth=3)
    _check_levels(s, levels, np.random.default_rng(6))


# --- the time-varying certificate -----------------------------------------------------------------
def _check_time_varying(s, rate: float, rng) -> None:
    tv = s.time_varying
    assert tv.verified
    assert cond_at_most(tv.P, tv.M)
    n = 2
    for i in range(GRID.size - 1):
        v0, v1 = GRID[i], GRID[i + 1]
        dL = [
            [
                (Fraction(x) - Fraction(y)) / (Fraction(v1) - Fraction(v0))
                for x, y in zip(r1, r0, strict=True)
            ]
            for r1, r0 in zip(s.L[i + 1].tolist(), s.L[i].tolist(), strict=True)
        ]
        for v in speeds_in(v0, v1, rng)[1:]:
            if v >= v1:
                continue
            AK, F, BKw = exact_loop(s, v)
            for rho in {-rate, 0.0, rate}:
                coupling = scale(dL, Fraction(rho))  # L'(v) dv/dt
                Z = [AK[j] + BKw[j] for j in range(n)] + [coupling[0] + F[0]]
                assert decay_holds(Z, tv.P, tv.beta), (v, rho)


def test_time_varying_certificate_holds_exactly(sched):
    _check_time_varying(sched, 0.0, np.random.default_rng(7))


def test_time_varying_certificate_with_a_rate_bound_holds_exactly(fws):
    s = schedule(fws, "v", GRID, alpha=0.1, rate_bound=0.5)
    if s.time_varying.verified:
        _check_time_varying(s, 0.5, np.random.default_rng(8))


@pytest.mark.parametrize("corruption", ["perturbed", "one vertex", "scaled rate"])
def test_a_wrong_common_lyapunov_matrix_never_verifies_a_wrong_claim(monkeypatch, fws, corruption):
    original = tv_module.lmi.common_lyapunov
    rng = np.random.default_rng(9)

    def corrupt(mats, betas):
        if corruption == "one vertex":  # valid at the first vertex only
            out = original(mats[:1], betas)
        elif corruption == "scaled rate":  # P of a faster rate than asked (often infeasible)
            out = original(mats, [1.8 * b for b in betas])
        else:
            out = original(mats, betas)
        if corruption == "perturbed":
            out = [
                None
                if P is None
                else P + 1e-3 * np.abs(P).max() * (lambda E: E + E.T)(rng.normal(size=P.shape))
                for P in out
            ]
        return out

    monkeypatch.setattr(tv_module.lmi, "common_lyapunov", corrupt)
    s = schedule(fws, "v", GRID, alpha=0.1)
    if s.time_varying.verified:
        _check_time_varying(s, 0.0, np.random.default_rng(10))


# --- the matching condition between grid points -------------------------------------------------------
def _model(tmp_path: Path, name: str, b: str, e: str, two_inputs: bool) -> qfi_opt.SymbolicPlant:
    """B(v) = [0; b(v)] (one input) or [[1, 0], [0, b(v)]] (two), Bw(v) = [e(v); 1]."""
    f1 = f"x[1] + ({e}) * w[0]" + (" + u[0]" if two_inputs else "")
    f2 = f"-x[0] - x[1] + ({b}) * u[{1 if two_inputs else 0}] + w[0]"
    return two_state_model(tmp_path, name, f1, f2, 2 if two_inputs else 1)


def test_matching_is_proven_only_where_it_holds(tmp_path):
    # B = [0; b(v)], Bw = [0.1 sin(32 pi v); 1]: Bw(v) in the range of B(v) only where the sine
    # is 0 (v = j / 32); a piece of positive width always contains speeds where it is not
    model = _model(tmp_path, "sine", "1.0", "0.1 * ca.sin(32.0 * ca.pi * p.v)", False)
    pi = _PlantIntervals.build(model, "v")
    rng = np.random.default_rng(11)
    lo = rng.uniform(0.0, 1.0, size=50)
    hi = lo + 10.0 ** rng.uniform(-12, -1, size=50)
    assert not matching_module._matching_proven(pi, lo, hi).any()


def test_matching_through_a_vanishing_input_gain(tmp_path):
    # B = [[1, 0], [0, v - 0.5]], Bw = [0; 1]: matched exactly where v != 0.5; a piece holding
    # 0.5 must not be proven (B(0.5) has rank 1 and Bw is not in its range); pieces away from it
    # are proven (no false refusal), also in one batch with the singular piece [0.5, 0.5] (a
    # singular mid(W) in the stack once made every piece of it unproven)
    model = _model(tmp_path, "vanish", "p.v - 0.5", "0.0", True)
    pi = _PlantIntervals.build(model, "v")
    lo = np.array([0.4, 0.49, 0.5, 0.5 - 1e-12, 0.0, 0.6, 0.25, 0.51, 0.8, 0.2, 0.47])
    hi = np.array([0.6, 0.5, 0.5, 0.5 + 1e-12, 0.05, 0.62, 0.26, 0.9, 0.85, 0.21, 0.48])
    proven = matching_module._matching_proven(pi, lo, hi)
    for k in range(lo.size):
        holds_everywhere = not (Fraction(lo[k]) <= Fraction(1, 2) <= Fraction(hi[k]))
        if proven[k]:
            assert holds_everywhere, (lo[k], hi[k])
        distance = min(abs(lo[k] - 0.5), abs(hi[k] - 0.5))
        if holds_everywhere and hi[k] - lo[k] <= 0.1 * distance:  # narrow and away from 0.5
            assert proven[k], f"false refusal on [{lo[k]}, {hi[k]}]"
    assert proven.sum() >= 5
