"""The end of the transient in every simulated check (qfi_opt.envelope), from x(0) = 0.

From rest with e(0) != 0 (a constant w, w_hat(0) = 0) the cascade envelope of the state starts
*at* the ultimate bound and rises above it while e decays: taking the first time the envelope is
close to the bound as the end of the transient (t = 0) made a run that stays inside its
envelope "contradict" the certificate. Each entry point that compares a simulation with a
certificate is run from x(0) = 0.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import qfi_opt
from qfi_opt.cli import main
from qfi_opt.disturbances import Constant, Sinusoid
from qfi_opt.envelope import TRANSIENT_RTOL, late_state_ratio, transient_end

#: The observer gain of the scalar_input schedule at a = 1 (sqrt(17), the decay rate search).
L_SCHEDULE = 4.1231
T_FINAL, DT = 10.0, 0.01
#: A cosine (sin with phase pi/2): w(0) = 1, so e(0) = -1 from w_hat(0) = 0; alpha = 1.
COSINE = Sinusoid([1.0], omega=1.0, phase=math.pi / 2)


def _assert_transient_rule(t: np.ndarray, env: np.ndarray, bound: float, tr_end: float) -> None:
    """The transient ends at the first time from which the envelope stays close to the bound."""
    close = env <= (1 + TRANSIENT_RTOL) * bound
    if math.isinf(tr_end):
        assert not close[-1]
        return
    k = int(np.searchsorted(t, tr_end))
    assert close[k:].all()
    assert k == 0 or not close[k - 1]


def test_transient_end_waits_until_the_envelope_stays_close() -> None:
    t = np.linspace(0.0, 10.0, 1001)
    bound = 1.0
    env = bound + 5.0 * t * np.exp(-t)  # at the bound at t = 0, above it, back to it
    end = transient_end(t, env, bound)
    assert end > 5.0  # 5 t e^-t <= 0.01 only for t > ~8.3 (not t = 0)
    _assert_transient_rule(t, env, bound, end)
    # a state at the envelope before the transient ends, at the bound after it: no violation
    x = np.where(t < end, env, bound)
    assert late_state_ratio(t, x, env, bound, end, 0.0) <= 1.0
    assert late_state_ratio(t, np.maximum(x, env), env, bound, end, 0.0) == pytest.approx(1.0)
    assert late_state_ratio(t, (1 + 2 * TRANSIENT_RTOL) * x, env, bound, end, 0.0) > 1.0
    assert math.isinf(transient_end(t, 2.0 + 0 * t, bound))  # never close
    assert math.isinf(transient_end(t, env, 0.0))  # alpha = 0: nothing ultimate to check
    assert transient_end(t, 0.5 + 0 * t, bound) == 0.0  # from below: close from the start


@pytest.fixture(scope="module")
def sched() -> qfi_opt.Schedule:
    return qfi_opt.schedule(qfi_opt.load_model("scalar_input"), "a", np.array([1.0, 2.0]))


def test_trajectory_check_from_rest(sched: qfi_opt.Schedule) -> None:
    d = sched.design_at(1.0)
    cert = sched.certificate_at(0, 1.0)
    tr = qfi_opt.simulate(d, x0=[0.0], w=Constant([1.0]), t_final=T_FINAL, dt=DT)
    chk = tr.check(cert)
    assert chk.ok, chk.reason
    assert 0.0 < chk.transient < T_FINAL and chk.state_ratio <= 1.0
    env = cert.state_envelope(tr.t, tr.x[0], tr.e[0])
    _assert_transient_rule(tr.t, env, cert.state_bound, chk.transient)
    # the run does exceed the ultimate bound early on, inside its envelope: the old rule's failure
    assert np.linalg.norm(tr.x, axis=1).max() > cert.state_bound
    # a given transient of 0 still compares with what is proven at each time (the envelope)
    assert tr.check(cert, transient=0.0).ok


def test_batch_item_check_from_rest(sched: qfi_opt.Schedule) -> None:
    b = qfi_opt.simulate_batch(
        sched, v=[1.0, 2.0], w=Constant([1.0]), t_final=T_FINAL, dt=DT, x0=[0.0]
    )
    for k in range(2):
        chk = b.at(k, sched).check(sched.certificate_at(k, 1.0))
        assert chk.ok, chk.reason


def test_sampled_check_from_rest(sched: qfi_opt.Schedule) -> None:
    dd = qfi_opt.discretize(sched.design_at(1.0), dt=DT)
    cert = qfi_opt.certify(dd, alpha=1.0)
    tr = qfi_opt.simulate_sampled(dd, x0=[0.0], w=COSINE, t_final=T_FINAL)
    chk = tr.check(cert)
    assert chk.ok, chk.reason
    env = cert.state_envelope(tr.t, tr.x_k[0], tr.e_k[0])
    _assert_transient_rule(tr.t, env, cert.state_bound, chk.transient)


def test_cli_simulate_check_from_rest(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    argv = ["simulate", "scalar_input", "--disturbance", "sin:amp=1,omega=1,phase=1.5707963"]
    argv += ["--t-final", str(T_FINAL), "--L", str(L_SCHEDULE), "--x0", "0", "--out", "run"]
    assert main(argv) == 0
    check = json.loads(Path("run/trajectory.json").read_text())["check"]
    assert check["ok"], check["reason"]
    assert 0.0 < check["transient"] < T_FINAL


def test_report_from_rest_is_certified(tmp_path: Path) -> None:
    """The issue's case: report scalar_input --parameter a --speeds 1:3:3 --alpha 1
    --disturbance constant:1 said "Certificate contradicted by simulation"."""
    r = qfi_opt.report(
        "scalar_input",
        [1.0, 3.0],
        alpha=1.0,
        parameter="a",
        disturbance="constant:1",
        out=tmp_path / "c",
    )
    rows = r.data["simulation"]["rows"]
    assert not any(row["contradicts"] for row in rows)
    assert r.ok and r.data["simulation"]["all_ok"], [row["reason"] for row in rows]
    assert all(row["transient"] > 0.0 for row in rows)
