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
import textwrap
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from _exact import frac

import qfi_opt
from qfi_opt import load_model, schedule
from qfi_opt.schedule import _PlantIntervals

mm = importlib.import_module("qfi_opt.schedule.matching")
iv = importlib.import_module("qfi_opt.schedule.intervals")

_MODEL = textwrap.dedent(
    '''
    """A two-state test model for the matching condition."""

    from __future__ import annotations

    from dataclasses import dataclass
    from typing import Any

    import casadi as ca

    from qfi_opt.symbolic import parameter

    NAME = "{name}"
    STATES = ("x1", "x2")
    INPUTS = {inputs}
    DISTURBANCES = ("w",)
    WEIGHTS = {{"Q": [[1.0, 0.0], [0.0, 1.0]], "R": {R}}}


    @dataclass(frozen=True)
    class Parameters:
        v: float = parameter(0.0, "1", "parameter")


    def f(x: Any, u: Any, w: Any, p: Parameters) -> Any:
        v = p.v
        return ca.vertcat(-x[0] + x[1] + {f1}, -x[0] - x[1] + {f2})
    '''
)


def _model(tmp_path: Path, name: str, f1: str, f2: str, m: int) -> qfi_opt.SymbolicPlant:
    src = _MODEL.format(
        name=name,
        inputs='("u1", "u2")' if m == 2 else '("u",)',
        R="[[1.0, 0.0], [0.0, 1.0]]" if m == 2 else "[[1.0]]",
        f1=f1,
        f2=f2,
    )
    path = tmp_path / f"{name}.py"
    path.write_text(src)
    return load_model(path)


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
    # B = [0; 1], Bw = [e(v); 1]: never proven (Bw has a nonzero entry where B's row is 0);
    # e = 1e-13 sin(..): every sample passes (relative residual below MATCH_RTOL): the stability
    # proof stays, the state bound goes; e = 0.1 sin(..): samples fail: the interval is refused
    grid = np.array([0.1, 0.4, 0.9])
    for e, refused in [("1e-13", False), ("0.1", True)]:
        model = _model(tmp_path, f"e{len(e)}", f"({e}) * ca.sin(3.0 * v) * w[0]", "u[0] + w[0]", 1)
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


def test_a_grid_point_whose_gain_is_not_matched_loses_its_state_bound(fws_schedule):
    s = fws_schedule
    Kw = s.Kw.copy()
    Kw[2] *= 1.0 + 1e-12  # a genuine mismatch ~1e-12 ||Bw||: below MATCH_RTOL, above rounding
    pts, bad = mm.withdraw_unmatched_points(s.points, s.B, Kw, s.Bw)
    assert bad.tolist() == [k == 2 for k in range(s.grid.size)]
    for name in ("cascade_gain", "state_l1_gain", "state_dir_gain"):
        got, old = getattr(pts, name), getattr(s.points, name)
        assert math.isinf(got[2]) and np.array_equal(np.delete(got, 2), np.delete(old, 2)), name
    assert math.isinf(pts.ellipsoid.gain[2])
    assert np.array_equal(np.delete(pts.ellipsoid.gain, 2), np.delete(s.points.ellipsoid.gain, 2))
    assert math.isinf(pts.state_gain[2]) and np.isfinite(np.delete(pts.state_gain, 2)).all()
    same, none = mm.withdraw_unmatched_points(s.points, s.B, s.Kw, s.Bw)
    assert same is s.points and not none.any()


@pytest.fixture
def fws_schedule():
    return schedule(load_model("four_wheel_steering"), "v", np.linspace(5.0, 60.0, 5), alpha=0.1)
