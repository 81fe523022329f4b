"""The matching condition between grid points attacked directly (Assumption 3).

"proven" on a grid interval must mean that Bw(v) lies in the range of B(v) at every v of it:
the enclosure of B(v) the proof uses must contain the exact B(v) (also across a jump of the
model), the bisection of an interval into pieces must cover the whole interval, and an interval
where the condition fails at one speed must never be proven, while intervals away from it are
(no false refusal). Where matching is only sampled, the state bound is withdrawn, and where a
sample fails the interval is refused.
"""

from __future__ import annotations

import dataclasses
import importlib
import itertools
import math
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from _exact import frac
from _models import two_state_model

import qfi_opt
from qfi_opt import load_model, schedule
from qfi_opt.schedule import _PlantIntervals
from qfi_opt.verify import Enclosure

mm = importlib.import_module("qfi_opt.schedule.matching")
iv = importlib.import_module("qfi_opt.schedule.intervals")


def _model(tmp_path: Path, name: str, f1: str, f2: str, m: int) -> qfi_opt.SymbolicPlant:
    return two_state_model(tmp_path, name, f"-x[0] + x[1] + {f1}", f"-x[0] - x[1] + {f2}", m)


@pytest.fixture
def vanish(tmp_path):
    """B = diag(1, v - 0.5), Bw = [0; 1]: matched exactly where v != 0.5."""
    return _model(tmp_path, "vanish", "u[0]", "(v - 0.5) * u[1] + w[0]", 2)


@pytest.fixture
def jump(tmp_path):
    """B = diag(1, b(v)), b = 1 below v = 0.5 and 0 from it on, Bw = [0; 1]: matched below."""
    return _model(tmp_path, "jump", "u[0]", "ca.if_else(v < 0.5, 1.0, 0.0) * u[1] + w[0]", 2)


def _contains(mid, rad, X) -> bool:
    m, r = frac(mid), frac(rad)
    return all(
        m[i][j] - r[i][j] <= X[i][j] <= m[i][j] + r[i][j]
        for i in range(len(X))
        for j in range(len(X[0]))
    )


@pytest.mark.parametrize("which", ["vanish", "jump"])
def test_the_enclosure_of_B_contains_the_exact_B(request, which):
    # the proof reasons about every B(v) of the piece through this enclosure; across the jump
    # the mean-value form (derivative 0) would hold B(c) only
    model = request.getfixturevalue(which)
    pi = _PlantIntervals.build(model, "v")
    rng = np.random.default_rng(1)
    lo = np.concatenate([[0.4, 0.45, 0.49, 0.5, 0.0], rng.uniform(0.0, 1.0, 20)])
    hi = np.concatenate([[0.6, 0.5, 0.51, 0.7, 1.0], lo[5:] + rng.uniform(1e-9, 0.3, 20)])
    S = mm._B_enclosure(pi, lo, hi)
    for k in range(lo.size):
        for v in [lo[k], hi[k], 0.5 * (lo[k] + hi[k]), float(np.nextafter(hi[k], lo[k])), 0.5]:
            if not lo[k] <= v <= hi[k]:
                continue
            V = Fraction(v)
            if which == "vanish":
                B = [[Fraction(1), Fraction(0)], [Fraction(0), V - Fraction(1, 2)]]
            else:
                B = [[Fraction(1), Fraction(0)], [Fraction(0), Fraction(int(V < Fraction(1, 2)))]]
            assert _contains(S.mid[k], S.rad[k], B), (which, lo[k], hi[k], v)


def test_matching_across_a_jump_is_proven_only_below_it(jump):
    # on [0.3, 0.6] the centre 0.45 has b = 1 and CasADi's derivative of the jump is 0: the
    # mean-value form would prove the piece; b = 0 from 0.5 on, where Bw is not in B's range
    pi = _PlantIntervals.build(jump, "v")
    lo = np.array([0.0, 0.3, 0.49, 0.3, 0.5, 0.7, 0.2])
    hi = np.array([0.2, 0.49, 0.51, 0.6, 0.6, 0.9, 0.3])
    assert mm._matching_proven(pi, lo, hi).tolist() == [
        True,
        True,
        False,
        False,
        False,
        False,
        True,
    ]


def test_an_interval_through_the_failing_speed_is_never_proven(vanish):
    # B(0.5) has rank 1 and Bw(0.5) is not in its range: an interval holding 0.5 must not be
    # proven whatever its bisection, also with negative ends (where lo + (hi - lo) t differs
    # from lo + (hi + lo) t); the intervals away from 0.5 are proven in the same call (no
    # false refusal)
    pi = _PlantIntervals.build(vanish, "v")
    grid = np.array([-0.2, 0.0, 0.2, 0.45, 0.7, 1.0, 1.5])
    proven = mm._proven_on_intervals(pi, grid)
    assert proven.tolist() == [True, True, True, False, True, True]
    grid = np.array([-1.0, -0.5, 0.55, 0.6])  # [-0.5, 0.55] holds 0.5
    assert mm._proven_on_intervals(pi, grid).tolist() == [True, False, True]


def _certs(grid: np.ndarray) -> list:
    return [
        iv.IntervalCertificate(float(a), float(b), True, 1, -1.0, -2.0, 3.0, 5.0)
        for a, b in itertools.pairwise(grid)
    ]


def test_sampled_matching_withdraws_the_state_bound_and_a_failed_sample_the_interval(
    tmp_path, vanish
):
    # B = [0; 1], Bw = [e(v); 1000]: never proven (Bw has a nonzero entry where B's row is 0);
    # e = 1e-8 sin(..): every sample passes (relative residual ~1e-11 < MATCH_RTOL, not with
    # MATCH_RTOL / ||Bw||): the stability proof stays, the state bound goes; e = 0.1 sin(..):
    # samples fail: the interval is refused
    grid = np.array([0.1, 0.4, 0.9])
    for e, refused in [("1e-8", False), ("0.1", True)]:
        f1 = f"({e}) * ca.sin(3.0 * v) * w[0]"
        model = _model(tmp_path, f"e{len(e)}", f1, "u[0] + 1000.0 * w[0]", 1)
        pi = _PlantIntervals.build(model, "v")
        out = mm._check_matching_between(pi, model, "v", grid, _certs(grid))
        for c in out:
            assert c.matching == "sampled" and math.isinf(c.state_gain)
            assert c.verified is (not refused) and c.error_gain == 3.0 and c.beta == -1.0
            if refused:
                assert "not matched" in c.reason and "Assumption 3" in c.reason
            else:
                assert c.reason == ""
    # proven: nothing withdrawn
    pi = _PlantIntervals.build(vanish, "v")
    grid = np.array([0.6, 0.8, 1.0])
    out = mm._check_matching_between(pi, vanish, "v", grid, _certs(grid))
    assert [dataclasses.astuple(c) for c in out] == [
        dataclasses.astuple(dataclasses.replace(c, matching="proven")) for c in _certs(grid)
    ]


@pytest.mark.parametrize("side", ["right", "left"])
def test_the_samples_lie_inside_their_interval(tmp_path, side):
    # Bw = [e(v); 1000] with e = max(0, v - 0.97) (right) or max(0, 0.53 - v) (left):
    # on [0.5, 1] only the last (first) of the MATCH_SAMPLES samples v = 0.5 + 0.5 (j + 1/2) / 16
    # sees the mismatch, 0.984375 (0.515625); on [0, 0.5] e is 0 (right: proven) or not (left)
    e = "ca.fmax(0.0, v - 0.97)" if side == "right" else "ca.fmax(0.0, 0.53 - v)"
    model = _model(tmp_path, side, f"{e} * w[0]", "u[0] + 1000.0 * w[0]", 1)
    pi = _PlantIntervals.build(model, "v")
    grid = np.array([0.0, 0.5, 1.0])
    first, second = mm._check_matching_between(pi, model, "v", grid, _certs(grid))
    v = 0.984375 if side == "right" else 0.515625
    x = v - 0.97 if side == "right" else 0.53 - v
    assert second.verified is False and second.matching == "sampled"
    assert f"v = {v:.6g} " in second.reason
    assert f"= {x / np.hypot(x, 1000.0):.3g}," in second.reason  # the relative residual
    if side == "right":
        assert first.verified and first.matching == "proven" and first.state_gain == 5.0
    else:
        assert first.verified is False and "v = 0.015625 " in first.reason


def _structural(tmp_path, name: str, f1: str, f2: str):
    return _PlantIntervals.build(_model(tmp_path, name, f1, f2, 1), "v")


def test_zero_rows_of_B_are_zero_only_where_they_vanish_on_the_whole_piece(tmp_path):
    # n = 2 > m = 1: matched only where a row of B is exactly 0 on the piece with the same row
    # of Bw, and the other row of B nonzero (rank 1). Pieces: [0, 0.1], [-0.1, 0],
    # [-0.1, 0.1], [0.2, 0.3], [0, 0], [0.5, 0.52]
    lo = np.array([0.0, -0.1, -0.1, 0.2, 0.0, 0.5])
    hi = np.array([0.1, 0.0, 0.1, 0.3, 0.0, 0.52])

    def proven(name, f1, f2):
        out = mm._matching_proven(_structural(tmp_path, name, f1, f2), lo, hi)
        assert out.dtype == bool
        return out.tolist()

    # B = [v; 1], Bw = [0; 1]: matched at v = 0 only
    assert proven("rowv", "v * u[0]", "u[0] + w[0]") == [False] * 4 + [True, False]
    # B = [0; 1 + v^2], Bw = [0; 1]: matched everywhere (no false refusal)
    assert proven("zero", "0.0", "(1.0 + v * v) * u[0] + w[0]") == [True] * 6
    # B = [0; 1 + v^2], Bw = [v; 1]: matched at v = 0 only
    assert proven("bwv", "v * w[0]", "(1.0 + v * v) * u[0] + w[0]") == [False] * 4 + [True, False]
    # B = [0; v - 0.25], Bw = [0; 1]: B's row vanishes at 0.25 (no rank there)
    pr = proven("rank", "0.0", "(v - 0.25) * u[0] + w[0]")
    assert pr == [True, True, True, False, True, True]
    # B = [0; v], Bw = [0; v]: both 0 at v = 0 (nothing to match), else Kw = -1
    assert proven("both", "0.0", "v * u[0] + v * w[0]") == [False, False, False, True, True, True]
    # a row of B (of Bw) that is 0 at one end only, c(v) = min(max(64 (v - 0.25), 0), 1) in
    # [0, 1] exactly on [0.2, 0.3]: not a zero row
    c = "ca.fmin(ca.fmax(64.0 * (v - 0.25), 0.0), 1.0)"
    assert proven("clipb", f"{c} * u[0]", "(1.0 + v * v) * u[0] + w[0]")[3] is False
    assert proven("clipw", f"{c} * w[0]", "(1.0 + v * v) * u[0] + w[0]")[3] is False


def test_pieces_of_different_zero_patterns_in_one_call(tmp_path):
    # B = [0; v] on [0, 0] is all zero, elsewhere only row 0 is; Bw = [w0(v); 1 + v] with
    # w0 = 0 for v <= 0.5, v - 0.5 above: [0.6, 0.7] shares [0.2, 0.3]'s zero pattern but is
    # not matched; each piece is decided on its own, in any order
    pi = _structural(
        tmp_path, "mixed", "ca.fmax(0.0, v - 0.5) * w[0]", "v * u[0] + (1.0 + v) * w[0]"
    )
    lo = np.array([0.6, 0.0, 0.2, 0.0, 0.35])
    hi = np.array([0.7, 0.0, 0.3, 0.1, 0.45])
    want = [False, False, True, False, True]  # [0, 0]: B = 0 but Bw = [0; 1]
    for order in ([0, 1, 2, 3, 4], [4, 3, 2, 1, 0], [1, 0, 2, 4, 3]):
        out = mm._matching_proven(pi, lo[order], hi[order])
        assert out.tolist() == [want[k] for k in order], order


def test_a_grid_point_whose_gain_is_not_matched_loses_its_state_bound(fws_schedule):
    s = fws_schedule
    Kw = s.Kw.copy()
    Kw[2] *= 1.0 + 1e-12  # a genuine mismatch ~1e-12 ||Bw||: below MATCH_RTOL, above rounding
    N = s.grid.size  # with L1 state bounds (schedules leave them inf), to see them withdrawn
    given = dataclasses.replace(s.points, state_l1_gain=np.ones(N), state_dir_gain=np.full(N, 2.0))
    pts, bad = mm.withdraw_unmatched_points(given, s.B, Kw, s.Bw)
    assert bad.tolist() == [k == 2 for k in range(s.grid.size)]
    for name in ("cascade_gain", "state_l1_gain", "state_dir_gain"):
        got, old = getattr(pts, name), getattr(given, name)
        assert math.isinf(got[2]) and np.array_equal(np.delete(got, 2), np.delete(old, 2)), name
    assert math.isinf(pts.ellipsoid.gain[2])
    assert np.array_equal(np.delete(pts.ellipsoid.gain, 2), np.delete(s.points.ellipsoid.gain, 2))
    assert math.isinf(pts.state_gain[2]) and np.isfinite(np.delete(pts.state_gain, 2)).all()
    same, none = mm.withdraw_unmatched_points(s.points, s.B, s.Kw, s.Bw)
    assert same is s.points and not none.any()


@pytest.fixture
def fws_schedule():
    return schedule(load_model("four_wheel_steering"), "v", np.linspace(5.0, 60.0, 5), alpha=0.1)


def _box(mid, rad) -> Enclosure:
    return Enclosure(np.asarray(mid, dtype=np.float64), np.asarray(rad, dtype=np.float64))


@pytest.mark.parametrize("r", [1.0, 1.5, 1.99])
def test_a_box_holding_a_singular_matrix_is_never_proven_nonsingular(r):
    # W = diag(1, [1 - r, 1 + r]) holds diag(1, 0) for r >= 1; C = mid(W)^-1 = I gives
    # ||C W - I|| = r exactly (the Neumann test's threshold is 1, whatever the overestimate)
    W = _box(np.eye(2), np.diag([0.0, r]))
    assert bool(mm._nonsingular(W)) is False


def test_a_box_just_inside_the_threshold_is_proven_nonsingular():
    # r = 0.999: every W in the box has its diagonal in [0.001, 1.999], ||C W - I|| = 0.999 < 1
    assert bool(mm._nonsingular(_box(np.eye(2), np.diag([0.0, 0.999])))) is True


def test_nonsingular_decides_each_matrix_of_a_stack_alone():
    # 4 x 4 boxes, n x n blocks (n = 2, 3, 4) beside an exact identity: every other one around
    # a rank-deficient W0 (its last column a mix of the others, W0 inside the box), the rest
    # diagonally dominant; each decided alone, in one stack
    rng = np.random.default_rng(11)
    mid, rad = np.tile(np.eye(4), (60, 1, 1)), np.zeros((60, 4, 4))
    for k in range(60):
        n = 2 + k % 3
        W0 = rng.normal(size=(n, n))
        if k % 2:
            W0[:, -1] = W0[:, :-1] @ rng.normal(size=n - 1)
        else:
            W0 += 3.0 * n * np.eye(n)
        rad[k, :n, :n] = 1e-3
        mid[k, :n, :n] = W0 + rng.uniform(-1.0, 1.0, size=(n, n)) * 1e-3
    got = np.asarray(mm._nonsingular(_box(mid, rad)))
    assert got.tolist() == [k % 2 == 0 for k in range(60)]
    singular_mid = _box(np.stack([np.zeros((2, 2)), np.eye(2)]), np.zeros((2, 2, 2)))
    assert np.asarray(mm._nonsingular(singular_mid)).tolist() == [False, True]
