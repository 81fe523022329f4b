"""The time-varying certificate of qfi_opt.schedule attacked directly.

One P must hold on every piece's enclosure of the closed loop (15), with the rate term L'(v)
dv/dt for |dv/dt| <= rate_bound: a P that fails on one piece is never kept, the (M, beta)
reported are the worst over the pieces (checked exactly where the enclosures are single
matrices), a rate bound at which a frozen closed loop is unstable is refused, and nothing is
attempted unless every interval is certified with the matching condition proven.
"""

from __future__ import annotations

import dataclasses
import importlib
import math

import numpy as np
import pytest
from _exact import cond_at_most, decay_holds, frac

from qfi_opt import load_model, schedule
from qfi_opt.schedule import _PlantIntervals

tv = importlib.import_module("qfi_opt.schedule.time_varying")
iv = importlib.import_module("qfi_opt.schedule.intervals")
core = importlib.import_module("qfi_opt.schedule.core")
verify = importlib.import_module("qfi_opt.verify")

GRID = np.linspace(5.0, 60.0, 5)
Z1 = np.array([[-1.0, 2.0, 0.0], [0.0, -2.0, 0.5], [0.1, 0.0, -3.0]])


@pytest.fixture(scope="module")
def fws():
    return load_model("four_wheel_steering")


def _point_stack(*mats: np.ndarray) -> verify.Enclosure:
    Z = np.stack(mats)
    return verify.Enclosure(Z, np.zeros_like(Z))


def _abscissa(mats) -> float:
    return max(float(np.linalg.eigvals(M).real.max()) for M in mats)


def test_a_common_matrix_failing_on_one_piece_is_never_kept():
    # the LMI sees only the stable vertex; the second piece is unstable, so no P can hold there
    Z = _point_stack(Z1, Z1 + 3.5 * np.eye(3))
    found = tv._search_round(Z, [Z1], _abscissa([Z1]), "start")
    assert found.best is None
    assert found.worst_bad is not None and found.worst_bad.tolist() == [False, True]
    assert "fails on some interval's enclosure" in found.reason


def test_the_common_decay_bound_is_the_worst_over_the_pieces():
    # pieces decaying at different rates: the reported (M, beta) must hold exactly on each
    mats = [Z1, 0.3 * Z1, Z1 + np.diag([0.6, 0.0, 0.0])]
    found = tv._search_round(_point_stack(*mats), mats, _abscissa(mats), "start")
    assert found.best is not None
    M, beta, P = found.best
    assert beta < 0 and cond_at_most(P, M)
    for X in mats:
        assert decay_holds(frac(X), P, beta)
    assert beta >= _abscissa(mats)  # no decay faster than the slowest piece's


def _parts(fws):
    s = schedule(fws, "v", GRID, alpha=0.1)
    draft = core._Draft(s.grid, s.K, s.L, s.points, s.observer, 2, 1)
    pi = _PlantIntervals.build(fws, "v")
    certs, pieces = iv._certify_intervals(pi, draft, 8)
    certs = [dataclasses.replace(c, matching="proven") for c in certs]
    return pi, draft, certs, pieces


@pytest.mark.parametrize("spoil", ["none", "unverified", "sampled"])
def test_the_time_varying_certificate_needs_every_interval_proven(fws, spoil):
    pi, draft, certs, pieces = _parts(fws)
    if spoil == "unverified":
        certs[2] = dataclasses.replace(certs[2], verified=False)
    elif spoil == "sampled":
        certs[1] = dataclasses.replace(certs[1], matching="sampled")
    out = tv.time_varying_certificate(pi, draft, certs, pieces, 0.5)
    assert out.rate_bound == 0.5 and out.observer == draft.observer
    if spoil == "none":
        assert out.verified and out.beta < 0 and math.isfinite(out.bound_gain)
        assert out.reason == "" and out.P.shape == (3, 3) and cond_at_most(out.P, out.M)
    else:
        assert out.verified is False and math.isinf(out.M) and math.isnan(out.beta)
        assert math.isinf(out.bound_gain) and "not every grid interval" in out.reason
        assert np.array_equal(out.P, np.eye(3))
    d = out.as_dict()
    assert d["verified"] == out.verified and d["rate_bound"] == 0.5 and d["reason"] == out.reason
    assert d["bound_gain"] == out.bound_gain and np.array_equal(np.array(d["P"]), out.P)
    assert (d["M"], d["observer"]) == (out.M, out.observer)
    assert d["beta"] == out.beta or math.isnan(d["beta"])


def test_no_pieces_no_certificate(fws):
    pi, draft, _, _ = _parts(fws)
    out = tv._time_varying(pi, draft, None, None)
    assert out.verified is False and "no interval is certified" in out.reason


def _worst_frozen_abscissa(s, rate: float, per: int) -> float:
    """The largest real part of an eigenvalue of the frozen closed loop (15) [[A + B K, B Kw],
    [L' dv/dt, -L Bw]] at ``per`` speeds of each grid interval and dv/dt = +-rate."""
    worst = -math.inf
    for i in range(GRID.size - 1):
        dL = (s.L[i + 1] - s.L[i]) / (GRID[i + 1] - GRID[i])
        for v in np.linspace(GRID[i], GRID[i + 1], per + 1)[:-1]:
            K, Kw, L = s.gains_at(v)
            p = s.plant_at(v)
            for rho in (rate, -rate):
                Z = np.block([[p.A + p.B @ K, p.B @ Kw], [dL * rho, -L @ p.Bw]])
                worst = max(worst, float(np.linalg.eigvals(Z).real.max()))
    return worst


@pytest.mark.parametrize("rate", [40.0, 100.0])
def test_a_rate_bound_at_which_a_frozen_loop_is_unstable_is_refused(fws, rate):
    # with |dv/dt| = 40 or 100 a frozen closed loop (15) has an eigenvalue in the right
    # half-plane somewhere in the range (computed here): no quadratic Lyapunov function exists,
    # so the certificate must be refused. At 100 the LMI's own vertices are unstable; at 40
    # they are not, and the refusal comes after the search (the LMI has no solution)
    s = schedule(fws, "v", GRID, alpha=0.1, rate_bound=rate)
    assert _worst_frozen_abscissa(s, rate, 32) > 0.1
    tv_cert = s.time_varying
    assert tv_cert.verified is False and tv_cert.rate_bound == rate
    assert math.isinf(tv_cert.M) and math.isinf(tv_cert.bound_gain)
    assert np.array_equal(tv_cert.P, np.eye(3)) and tv_cert.observer == s.observer
    if rate == 40.0:
        assert tv_cert.reason == "the common Lyapunov LMI was not solved"
    else:
        assert tv_cert.reason == "a frozen closed loop is not Hurwitz"


def test_a_rate_bound_with_stable_frozen_loops_is_certified(fws):
    s = schedule(fws, "v", GRID, alpha=0.1, rate_bound=5.0)
    assert _worst_frozen_abscissa(s, 5.0, 8) < 0
    ok = s.time_varying
    assert ok.verified and ok.rate_bound == 5.0 and ok.reason == ""
