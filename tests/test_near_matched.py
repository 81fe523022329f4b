"""Near-matched plants: a state bound without sup ||w|| only when B Kw + Bw is proven rounding.

MATCH_RTOL = 1e-9 is the least-squares test of Assumption 3; a genuine mismatch of 9e-10 passes
it, and the state bound used to say verified with a note blaming rounding, although a ramp w with
no end then drives x without limit (x' = (A + B K) x + B Kw e + r w, r = B Kw + Bw != 0).
"""

from __future__ import annotations

import math
import textwrap
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

import qfi_opt
from qfi_opt.exact_matching import in_range_exactly, residual_is_rounding, residual_is_zero

#: A genuine mismatch below MATCH_RTOL (the issue's figure).
GAP = 9e-10
A2 = [[0.0, 1.0], [1.0, 0.0]]
B2 = [[0.0], [1.0]]


def _design(bw0: float) -> qfi_opt.Design:
    plant = qfi_opt.LinearPlant(A2, B2, [[bw0], [1.0]])
    return qfi_opt.design(plant, Q=np.eye(2), R=np.eye(1))


def test_exact_range_membership() -> None:
    B = np.array([[1.0], [3.0], [0.1]])
    assert in_range_exactly(B, 2.0 * B)  # exact: 2 x is exact in binary
    assert not in_range_exactly(B, B + np.array([[0.0], [0.0], [1e-17]]))
    assert in_range_exactly(np.eye(2), np.array([[1e-300], [5.0]]))  # B invertible
    # 0.1 * 3 is not exactly 0.3 in binary: [0.1; 0.3] is not exactly in span([1; 3])
    assert Fraction(0.1) * 3 != Fraction(0.3)
    assert not in_range_exactly(B[:2], np.array([[0.1], [0.3]]))


def test_genuine_mismatch_needs_w_max() -> None:
    d = _design(GAP)
    assert d.matched  # below MATCH_RTOL: the least-squares test lets it through
    assert not residual_is_rounding(d.plant.B, d.Kw, d.plant.Bw)
    c = qfi_opt.certify(d, alpha=1.0)
    assert math.isinf(c.state_bound)
    assert any("needs w_max" in n and "more than rounding" in n for n in c.notes), c.notes
    with_w = qfi_opt.certify(d, alpha=1.0, w_max=2.0)
    assert math.isfinite(with_w.state_bound)
    assert with_w.state_bound > qfi_opt.certify(_design(0.0), alpha=1.0).state_bound


def test_exact_and_rounding_matches_keep_their_bound() -> None:
    d = _design(0.0)
    assert residual_is_zero(d.plant.B, d.Kw, d.plant.Bw)
    c = qfi_opt.certify(d, alpha=1.0)
    assert math.isfinite(c.state_bound) and c.residual_gain == 0.0
    # 4WS: B invertible, the float Kw meets matching to rounding only
    d = qfi_opt.design(qfi_opt.load_model("four_wheel_steering", v=30.0).linearize())
    c = qfi_opt.certify(d, alpha=0.1)
    assert c.residual_gain > 0 and math.isfinite(c.state_bound)
    assert any("an exact Kw exists" in n for n in c.notes), c.notes


NEAR_MATCHED_MODEL = textwrap.dedent(
    f'''
    """x1' = x2 + {GAP!r} w, x2' = a x1 + u + w: matched only to {GAP!r}."""
    from dataclasses import dataclass
    from typing import Any

    import casadi as ca

    from qfi_opt.symbolic import parameter

    STATES = ("x1", "x2")
    INPUTS = ("u",)
    DISTURBANCES = ("w",)


    @dataclass(frozen=True)
    class Parameters:
        a: float = parameter(1.0, "1/s^2", "coupling", source="test", lower=0.0)


    def f(x: Any, u: Any, w: Any, p: Parameters) -> Any:
        return ca.vertcat(x[1] + {GAP!r} * w[0], p.a * x[0] + u[0] + w[0])
    '''
)


def test_schedule_withdraws_the_state_bound(tmp_path: Path) -> None:
    path = tmp_path / "near_matched.py"
    path.write_text(NEAR_MATCHED_MODEL)
    s = qfi_opt.schedule(qfi_opt.load_model(path), "a", np.array([1.0, 2.0, 3.0]), alpha=1.0)
    assert np.all(np.isinf(s.points.state_gain))
    assert all(math.isinf(c.state_gain) for c in s.intervals)
    assert math.isinf(s.certificate_at(1, 1.0).state_bound)
    assert np.all(np.isfinite(s.points.error_gain))  # the observer's certificate stands


@pytest.mark.parametrize("scale", [1.0, 1e-200, 1e200])
def test_rounding_test_is_scale_free(scale: float) -> None:
    d = qfi_opt.design(qfi_opt.load_model("four_wheel_steering", v=20.0).linearize())
    B, Kw, Bw = d.plant.B * scale, d.Kw, d.plant.Bw * scale
    assert residual_is_rounding(B, Kw, Bw)
    assert not residual_is_rounding(B, Kw * (1 + 1e-9), Bw)
