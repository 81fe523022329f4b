"""Shared fixtures of the qfi_opt test suite.

Reference values carry their source beside them; tolerances are named constants.
"""

from __future__ import annotations

import os
import textwrap
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
from hypothesis import HealthCheck, assume, settings
from hypothesis import strategies as st

import qfi_opt
from qfi_opt.plant import check_stabilizable

# Property tests are deterministic by default, so that CI runs the same examples every time;
# HYPOTHESIS_PROFILE=explore draws new random examples (a local search for counterexamples).
settings.register_profile("default", derandomize=True, deadline=None, print_blob=True)
settings.register_profile(
    "explore",
    derandomize=False,
    deadline=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

#: Number of points of the dense time grid on which envelopes are checked.
ENVELOPE_POINTS = 400
#: The grid covers [0, ENVELOPE_HORIZON / |beta|]: far beyond the transient.
ENVELOPE_HORIZON = 25.0

#: Random plants are kept when every unstable mode is reachable with a relative PBH singular value
#: of at least this (Assumption 2 with room to spare). Below it, LQR gains reach ||K|| ~ 1e3 and
#: the closed loop's eigenvector condition ~ 1e5; Clarabel then fails on the decay-rate LMI and
#: certify() raises SolverError (1.7 % of 1000 random plants, all single-input; none above 0.1).
PBH_MARGIN = 0.1
#: ... and when the disturbance channels are this far from dependent (sigma_min / sigma_max of Bw).
BW_MARGIN = 1e-2

# The paper's example 5.1 (sec. 5.1, eq. (20)) written in the form of models/scalar_input.py,
# with other numbers (x' = 2 x + 3 u + 1.5 w) so that a test can tell it from the built-in one.
USER_MODEL_SOURCE = textwrap.dedent(
    '''
    """A user model in the form of models/scalar_input.py: x' = a x + b u + bw w."""

    from __future__ import annotations

    from dataclasses import dataclass
    from typing import Any

    from qfi_opt.symbolic import Signal, parameter

    NAME = "user_scalar"
    STATES = (Signal("x", "1", "state"),)
    INPUTS = (Signal("u", "1", "control input"),)
    DISTURBANCES = (Signal("w", "1", "input perturbation"),)
    WEIGHTS = {"Q": [[1.0]], "R": [[1.0]], "L": [[0.5]]}


    @dataclass(frozen=True)
    class Parameters:
        a: float = parameter(2.0, "1/s", "drift coefficient", source="test")
        b: float = parameter(3.0, "1/s", "input gain", source="test", lower=0.0)
        bw: float = parameter(1.5, "1/s", "disturbance gain", source="test")


    def f(x: Any, u: Any, w: Any, p: Parameters) -> Any:
        return p.a * x[0] + p.b * u[0] + p.bw * w[0]
    '''
)


def envelope_ratio(F: np.ndarray, M: float, beta: float, points: int = ENVELOPE_POINTS) -> float:
    """max over a dense grid of ||exp(F t)||_2 / (M exp(beta t)); <= 1 when the envelope holds."""
    assert beta < 0
    ts = np.linspace(0.0, ENVELOPE_HORIZON / abs(beta), points)
    return max(
        float(np.linalg.norm(scipy.linalg.expm(F * t), 2)) / (M * np.exp(beta * t)) for t in ts
    )


@st.composite
def _matched_plants(draw: st.DrawFn) -> qfi_opt.LinearPlant:
    """A random plant with a matched disturbance: A possibly unstable, Bw = B T (Assumption 3)."""
    n = draw(st.integers(1, 5))
    m = draw(st.integers(1, 3))
    nw = draw(st.integers(1, min(n, m)))
    seed = draw(st.integers(0, 2**32 - 1))
    shift = draw(st.floats(-1.0, 2.0))  # A + shift I: from mostly stable to mostly unstable
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n)) + shift * np.eye(n)
    B = rng.normal(size=(n, m))
    Bw = B @ rng.normal(size=(m, nw))
    sv = np.linalg.svd(Bw, compute_uv=False)
    assume(sv[-1] >= BW_MARGIN * sv[0])
    plant = qfi_opt.LinearPlant(A, B, Bw, name=f"random-{seed}")
    assume(check_stabilizable(plant, raise_error=False).value >= PBH_MARGIN)
    return plant


@pytest.fixture(scope="session")
def matched_plants() -> st.SearchStrategy[qfi_opt.LinearPlant]:
    return _matched_plants()


@pytest.fixture(scope="session")
def scalar_plant() -> qfi_opt.LinearPlant:
    """The paper's example 5.1: x' = x + 4 u + w (eq. (20))."""
    return qfi_opt.load_model("scalar_input").linearize()


@pytest.fixture(scope="session")
def scalar_design(scalar_plant: qfi_opt.LinearPlant) -> qfi_opt.Design:
    return qfi_opt.design(scalar_plant)


@pytest.fixture(scope="session")
def scalar_certificate(scalar_design: qfi_opt.Design) -> qfi_opt.Certificate:
    return qfi_opt.certify(scalar_design, alpha=1.0)


@pytest.fixture(scope="session")
def fws_design() -> qfi_opt.Design:
    """The 4WS vehicle at the paper's speed v = 30 m/s with its weights Q = I, R = 2 I."""
    return qfi_opt.design(qfi_opt.load_model("four_wheel_steering", v=30.0).linearize())


@pytest.fixture(scope="session")
def fws_certificate(fws_design: qfi_opt.Design) -> qfi_opt.Certificate:
    return qfi_opt.certify(fws_design, alpha=0.05)


@pytest.fixture
def user_model_file(tmp_path: Path) -> Path:
    path = tmp_path / "user_scalar.py"
    path.write_text(USER_MODEL_SOURCE)
    return path


@pytest.fixture(scope="session")
def check_envelope() -> Callable[..., float]:
    return envelope_ratio


# x' = a x + b(v) (u + w), b(v) = 0.1 + (v - 3)^2: the input gain dips between grid points. On
# the grid {1, 5}, b = 4.1 at both ends, so the interpolated K is constant, and at v = 3
# (b = 0.1) a + b K > 0: the interpolated loop is unstable there (tests/test_schedule.py), and a
# schedule or sweep over that grid must say "not certified".
_DIP_MODEL = textwrap.dedent(
    '''
    """x' = a x + b(v) (u + w), b(v) = 0.1 + (v - 3)^2: the input gain dips between grid points."""

    from __future__ import annotations

    from dataclasses import dataclass
    from typing import Any

    from qfi_opt.symbolic import Signal, parameter

    NAME = "dip"
    STATES = (Signal("x", "1", "state"),)
    INPUTS = (Signal("u", "1", "control input"),)
    DISTURBANCES = (Signal("w", "1", "input perturbation"),)
    WEIGHTS = {"Q": [[1.0]], "R": [[1.0]]}


    @dataclass(frozen=True)
    class Parameters:
        a: float = parameter(1.0, "1/s", "drift coefficient", source="test")
        v: float = parameter(3.0, "1", "scheduling parameter", source="test", lower=0.0)


    def f(x: Any, u: Any, w: Any, p: Parameters) -> Any:
        b = 0.1 + (p.v - 3.0) ** 2
        return p.a * x[0] + b * (u[0] + w[0])
    '''
)


@pytest.fixture
def dip_model_file(tmp_path: Path) -> Path:
    """The "dip" model written as a model file."""
    path = tmp_path / "dip.py"
    path.write_text(_DIP_MODEL)
    return path
