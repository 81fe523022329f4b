"""The interval certificates of qfi_opt.schedule assembled from their pieces, checked exactly.

What an interval [v_i, v_i+1] claims rests on its pieces: each verified piece proves -L Bw and
A + B K with (M, beta) and (M0, beta0); the interval's figures are the worst over the pieces,
its error gain max M / |beta| and its state gain max min(M0 ||B Kw|| / |beta0| * M / |beta|,
the piece's invariant ellipsoid), with ||B Kw|| <= ||Bw|| (1 + MATCH_RTOL). Here the gains are
compared with those figures in exact arithmetic (Fractions), the verified pieces must tile the
interval, and gains that do not stabilize must be refused, with the matrix that fails named.
"""

from __future__ import annotations

import dataclasses
import importlib
import itertools
import math
from fractions import Fraction

import numpy as np
import pytest
from _schedule import record_levels

from qfi_opt import load_model, schedule
from qfi_opt.plant import MATCH_RTOL
from qfi_opt.schedule import _PlantIntervals

cm = importlib.import_module("qfi_opt.certify")
iv = importlib.import_module("qfi_opt.schedule.intervals")
core = importlib.import_module("qfi_opt.schedule.core")
verify = importlib.import_module("qfi_opt.verify")
enc = importlib.import_module("qfi_opt.schedule.enclosure")

GRID = np.linspace(5.0, 60.0, 5)  # coarse: the proofs need bisection


@pytest.fixture(scope="module")
def fws():
    return load_model("four_wheel_steering")


def _bounds(M, beta, verified) -> cm.DecayBounds:
    k = M.size
    return cm.DecayBounds(
        M, beta, np.broadcast_to(np.eye(1), (k, 1, 1)).copy(), np.ones(k), np.ones(k),
        verified, ("test",) * k,
    )  # fmt: skip


def _pieces(seg: np.ndarray) -> enc._Pieces:
    z = verify.Enclosure(np.zeros((seg.size, 1, 1)), np.zeros((seg.size, 1, 1)))
    lo = seg.astype(float)
    return enc._Pieces(seg, lo, lo + 1.0, z, z, z, z)


def _exact_ratio(M: float, beta: float) -> Fraction:
    return Fraction(M) / abs(Fraction(beta))


# --- one piece's figures ----------------------------------------------------------------------------
def test_piece_gains_are_rounded_up_exactly():
    # random (M, beta, M0, beta0, ||Bw||): about half the float quotients round down, so a gain
    # taken as the float M / |beta| is below the proven one; every recorded gain must be at or
    # above the exact figure, and within 1e-14 of it
    rng = np.random.default_rng(1)
    k = 200
    M, M0 = 1.0 + rng.exponential(3.0, k), 1.0 + rng.exponential(3.0, k)
    beta, beta0 = -rng.uniform(1e-3, 10.0, k), -rng.uniform(1e-3, 10.0, k)
    nbw = rng.uniform(0.1, 100.0, k)
    ell = np.where(np.arange(k) % 3 == 0, 1e-3, np.inf)  # a third: the ellipsoid is smaller
    ok = np.arange(k) % 7 != 0
    seg = np.arange(k) % 4
    level = iv._Level(
        _pieces(seg), _bounds(M, beta, ok), _bounds(M0, beta0, ok), nbw, ell, ok.copy()
    )
    results: dict[int, list] = {i: [] for i in range(4)}
    iv._record(level, results)
    want = [j for j in range(k) if ok[j]]
    got = [r for i in range(4) for r in results[i]]
    assert len(got) == len(want)
    rows = {i: [j for j in want if seg[j] == i] for i in range(4)}
    down = 0
    for i in range(4):
        for j, (b, b0, eg, sg) in zip(rows[i], results[i], strict=True):
            assert (b, b0) == (beta[j], beta0[j])
            ratio = _exact_ratio(M[j], beta[j])
            assert ratio <= Fraction(eg) <= ratio * (1 + Fraction(1, 10**14)), j
            down += Fraction(float(M[j] / abs(beta[j]))) < ratio
            cascade = _exact_ratio(M0[j], beta0[j]) * Fraction(nbw[j]) * ratio
            if ell[j] < cascade:
                assert sg == ell[j]
            else:
                assert cascade <= Fraction(sg) <= cascade * (1 + Fraction(1, 10**14)), j
    assert down > 20  # the inputs do exercise the rounding


def test_an_interval_takes_the_worst_of_its_pieces():
    grid = np.array([1.0, 2.0, 4.0])
    res = [(-3.0, -2.0, 1.5, 7.0), (-0.5, -4.0, 0.25, 9.0), (-1.0, -0.75, 2.5, 1.0)]
    c = iv._interval_certificate(grid, 1, res, {})
    assert c.verified and (c.lo, c.hi, c.pieces) == (2.0, 4.0, 3)
    assert (c.beta, c.beta0, c.error_gain, c.state_gain) == (-0.5, -0.75, 2.5, 9.0)
    assert c.reason == "" and c.as_dict()["error_gain"] == 2.5
    assert set(c.as_dict()) == set(iv.IntervalCertificate.__dataclass_fields__)
    # a piece that failed refuses the interval, whatever the others proved
    c = iv._interval_certificate(grid, 1, res, {1: "why"})
    assert c.verified is False and c.reason == "why" and (c.lo, c.hi, c.pieces) == (2.0, 4.0, 3)
    assert math.isinf(c.error_gain) and math.isinf(c.state_gain)
    assert math.isnan(c.beta) and math.isnan(c.beta0)
    c = iv._interval_certificate(grid, 0, [], {})
    assert c.verified is False and c.reason == "not proven" and c.pieces == 0
    assert math.isinf(c.error_gain) and math.isinf(c.state_gain) and (c.lo, c.hi) == (1.0, 2.0)


# --- the intervals of a real schedule ---------------------------------------------------------------
def _bw_norm_covers(level) -> None:
    """||B Kw|| <= ||Bw|| (1 + MATCH_RTOL) for every Bw of the piece's enclosure, exactly (the
    4WS Bw is one column: its 2-norm is largest at the corner of largest magnitudes)."""
    for k in range(level.ok.size):
        col = np.abs(level.pieces.Bw.mid[k]) + level.pieces.Bw.rad[k]
        sq = sum(Fraction(float(x)) ** 2 for x in col.ravel())
        assert Fraction(float(level.Bw_norm[k])) ** 2 >= sq * (1 + Fraction(MATCH_RTOL)) ** 2


@pytest.mark.parametrize("depth", [0, 8])
def test_interval_claims_are_the_worst_of_pieces_that_tile_it(monkeypatch, fws, depth):
    levels = record_levels(monkeypatch)
    s = schedule(fws, "v", GRID, alpha=0.1, depth=depth)
    assert 1 <= len(levels) <= depth + 1
    for i, c in enumerate(s.intervals):
        ok = [(lv, k) for lv in levels for k in np.flatnonzero(lv.ok) if lv.pieces.seg[k] == i]
        if not c.verified:
            assert "bisections" in c.reason and math.isinf(c.error_gain), c
            continue
        spans = sorted((float(lv.pieces.lo[k]), float(lv.pieces.hi[k])) for lv, k in ok)
        assert c.pieces == len(ok) and spans[0][0] == GRID[i] and spans[-1][1] == GRID[i + 1]
        assert all(a[1] == b[0] for a, b in itertools.pairwise(spans)), spans
        obs = [_exact_ratio(lv.observer.M[k], lv.observer.beta[k]) for lv, k in ok]
        assert Fraction(c.error_gain) >= max(obs)
        assert c.beta == max(lv.observer.beta[k] for lv, k in ok) < 0
        assert c.beta0 == max(lv.closed_loop.beta[k] for lv, k in ok) < 0
        for (lv, k), r in zip(ok, obs, strict=True):
            cascade = _exact_ratio(lv.closed_loop.M[k], lv.closed_loop.beta[k])
            cascade *= Fraction(float(lv.Bw_norm[k])) * r
            ell = float(lv.ellipsoid_gain[k])
            bound = min(cascade, Fraction(ell)) if math.isfinite(ell) else cascade
            assert Fraction(c.state_gain) >= bound
    for lv in levels:
        _bw_norm_covers(lv)
        assert not (lv.ok & ~(lv.observer.verified & lv.closed_loop.verified)).any()
        assert np.isinf(lv.ellipsoid_gain[~lv.ok]).all()
    if depth == 0:  # the coarse grid needs bisection somewhere
        assert not all(c.verified for c in s.intervals)
        assert math.isinf(s.interval_error_gain) and not s.certified
    else:
        assert s.certified
        whole = max(float(s.points.error_gain.max()), max(c.error_gain for c in s.intervals))
        assert s.interval_error_gain == whole


@pytest.mark.parametrize("which", ["L", "K"])
def test_gains_that_do_not_stabilize_are_refused(fws, which):
    # the gains of a certified schedule made destabilizing (-L or -10 K): unstable at every grid
    # point (checked), so no interval may be certified, and the reason names the failing matrix
    s = schedule(fws, "v", GRID, alpha=0.1, depth=2)
    K, L = s.K, s.L
    if which == "L":
        L = -L
        bad = [-L[k] @ s.Bw[k] for k in range(GRID.size)]
    else:
        K = -10.0 * K
        bad = [s.A[k] + s.B[k] @ K[k] for k in range(GRID.size)]
    assert all(np.linalg.eigvals(X).real.max() > 0 for X in bad)
    draft = core._Draft(GRID, K, L, s.points, s.observer, s.A.shape[1], s.Bw.shape[2])
    pi = _PlantIntervals.build(fws, "v")
    certs, pieces = iv._certify_intervals(pi, draft, 2)
    assert pieces is None or pieces.seg.size == 0
    name = "-L Bw" if which == "L" else "A + B K"
    for c in certs:
        assert not c.verified and math.isinf(c.error_gain) and math.isinf(c.state_gain)
        assert f"no Lyapunov matrix proves {name} Hurwitz" in c.reason, c.reason
        assert "after 2 bisections" in c.reason


def test_the_time_varying_bound_gain_is_rounded_up_exactly():
    tv_module = importlib.import_module("qfi_opt.schedule.time_varying")
    rng = np.random.default_rng(2)
    down = 0
    for M, beta in zip(1.0 + rng.exponential(3.0, 100), -rng.uniform(1e-3, 10.0, 100), strict=True):
        tv = tv_module.TimeVaryingCertificate(True, float(M), float(beta), np.eye(3), None, "x")
        ratio = _exact_ratio(M, beta)
        assert ratio <= Fraction(tv.bound_gain) <= ratio * (1 + Fraction(1, 10**14))
        down += Fraction(float(M / abs(beta))) < ratio
        refused = tv_module.TimeVaryingCertificate(
            False, float(M), float(beta), np.eye(3), None, ""
        )
        assert math.isinf(refused.bound_gain)
    assert down > 20
    for beta in (0.0, 0.5):  # verified, but not decaying: no gain
        flat = tv_module.TimeVaryingCertificate(True, 2.0, beta, np.eye(3), None, "x")
        assert math.isinf(flat.bound_gain)


def test_the_range_is_certified_only_when_every_point_interval_and_car_is(fws):
    s = schedule(fws, "v", GRID[:3], alpha=0.1, uncertain={"m": (1450.0, 1550.0)}, depth=8)
    assert s.certified and s.uncertain is not None and s.uncertain.certified
    pts, ivs = s.points.error_gain, [c.error_gain for c in s.intervals]
    assert s.interval_error_gain == max(float(pts.max()), *ivs)
    assert s.interval_state_gain == max(
        float(s.points.state_gain.max()), *(c.state_gain for c in s.intervals)
    )
    # the largest figure taken from the points, then from an interval
    for big in (True, False):
        g = 10.0 * max(float(pts.max()), *ivs)
        if big:
            e, c, ell = (x.copy() for x in (pts, s.points.cascade_gain, s.points.ellipsoid.gain))
            e[1] = c[1] = ell[1] = g
            ellipsoid = dataclasses.replace(s.points.ellipsoid, gain=ell)
            points = dataclasses.replace(
                s.points, error_gain=e, cascade_gain=c, ellipsoid=ellipsoid
            )
            t = dataclasses.replace(s, points=points)
        else:
            c0 = dataclasses.replace(s.intervals[0], error_gain=g, state_gain=g)
            t = dataclasses.replace(s, intervals=(c0, *s.intervals[1:]))
        assert t.certified and t.interval_error_gain == g and t.interval_state_gain == g
    # one grid point, one interval or the uncertain cars not proven
    v = s.points.verified.copy()
    v[-1] = False
    spoiled = [
        dataclasses.replace(s, points=dataclasses.replace(s.points, verified=v)),
        dataclasses.replace(
            s, intervals=(s.intervals[0], dataclasses.replace(s.intervals[1], verified=False))
        ),
    ]
    for t in spoiled:
        assert t.certified is False and t.why_not() != ""
        assert math.isinf(t.interval_error_gain) and math.isinf(t.interval_state_gain)
    t = dataclasses.replace(s, uncertain=dataclasses.replace(s.uncertain, kw_covered=False))
    assert t.certified is False and "uncertain cars" in t.why_not()
    assert t.interval_error_gain == s.interval_error_gain  # the nominal car's figure stands
    assert dataclasses.replace(s, uncertain=None).certified
