"""The alpha of a scheduled simulation in a crosswind is proven for the wind profile as given.

``ScheduledTrajectory.alpha`` bounds ||dw/dt|| along the run; it used to ignore the amplitude of
``wind_profile`` (a gust of amplitude 100 gave an alpha 94 times too small, and ``check()`` then
reported a violation of a certificate that holds). Checked here against the finite differences of
the simulated w and against the closed form of the profile's scaling.
"""

from __future__ import annotations

import numpy as np
import pytest

from qfi_opt import load_model, schedule
from qfi_opt.disturbances import Gust, Samples
from qfi_opt.errors import InputError
from qfi_opt.sweep import SpeedProfile, simulate_scheduled

GRID = np.linspace(10.0, 40.0, 4)
BRAKE = SpeedProfile(40.0, 10.0, t0=1.0, duration=4.0)
T_FINAL, DT = 6.0, 0.005
V_WIND = 10.0


@pytest.fixture(scope="module")
def sched():
    return schedule(load_model("four_wheel_steering"), "v", GRID, alpha=0.1)


def _run(sched, profile):
    return simulate_scheduled(
        sched,
        speed=BRAKE,
        x0=[0.0, 0.0],
        t_final=T_FINAL,
        dt=DT,
        wind_speed=V_WIND,
        wind_profile=profile,
    )


@pytest.mark.parametrize("amp", [1.0, 100.0, -3.0])
def test_alpha_bounds_the_simulated_rate(sched, amp):
    tr = _run(sched, Gust([amp], t0=1.0, duration=2.0))
    rate = np.linalg.norm(np.diff(tr.w, axis=0), axis=1) / DT  # a mean of dw/dt: <= sup
    assert tr.alpha is not None and rate.max() <= tr.alpha
    assert rate.max() >= 0.1 * tr.alpha  # and of its size (the sups are taken separately)


def test_alpha_scales_with_the_amplitude(sched):
    one = _run(sched, Gust([1.0], t0=1.0, duration=2.0))
    big = _run(sched, Gust([100.0], t0=1.0, duration=2.0))
    np.testing.assert_allclose(big.w, 100.0 * one.w, rtol=1e-12, atol=0)
    assert big.alpha == pytest.approx(100.0 * one.alpha, rel=1e-12)


def test_check_of_a_large_gust(sched):
    """The certificate is linear in alpha: a gust 100 times larger stays in its envelope."""
    tr = _run(sched, Gust([100.0], t0=1.0, duration=2.0))
    chk = tr.check(sched)
    assert chk["ok"], chk["reason"]


def test_wind_profile_must_be_a_library_profile(sched):
    with pytest.raises(InputError, match=r"wind_profile must be a qfi_opt\.disturbances profile"):
        _run(sched, Samples(np.array([0.0, 1.0]), np.array([[0.0], [1.0]])))
    with pytest.raises(InputError, match="wind_profile has 2 channels; the plant has nw = 1"):
        _run(sched, Gust([1.0, 1.0]))
