"""LQR on large plants: the Riccati solution is refined (Newton-Kleinman) and its residual is
judged against what rounding explains at the problem's size and conditioning.

A random 30-state plant with Q = I, R = I is well posed (python-control's lqr solves it, the
closed loop is stable) but scipy's solution has a relative residual of ~2e-8: it used to be
refused. A 30-state single-input plant whose P has cond ~1e15 is still refused.
"""

from __future__ import annotations

import control
import numpy as np
import pytest

import qfi_opt
from qfi_opt.design import RICCATI_MAX, lqr, riccati_residual
from qfi_opt.errors import InfeasibleError

N_STATES = 30
#: K against python-control's lqr (u = -K x there): both are rounded solutions of a Riccati
#: equation whose P has cond ~1e9.
K_RTOL = 1e-6


def _plant(seed: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.standard_normal((N_STATES, N_STATES)), rng.standard_normal((N_STATES, m))


@pytest.mark.parametrize("seed", [1, 3, 4, 6])
def test_well_posed_30_state_design_passes(seed: int) -> None:
    A, B = _plant(seed, 2)
    Q, R = np.eye(N_STATES), np.eye(2)
    K_ctrl = control.lqr(A, B, Q, R)[0]  # python-control: u = -K x
    d = qfi_opt.design(qfi_opt.LinearPlant(A, B, B[:, :1]), Q=Q, R=R)
    assert np.linalg.norm(d.K + K_ctrl) <= K_RTOL * np.linalg.norm(K_ctrl)
    assert np.linalg.eigvals(A + B @ d.K).real.max() < 0
    K, P = lqr(A, B, Q, R)
    assert riccati_residual(A, B @ B.T, Q, P) <= RICCATI_MAX
    np.testing.assert_array_equal(K, d.K)


def test_newton_refinement_reduces_the_residual() -> None:
    import scipy.linalg

    A, B = _plant(4, 2)
    Q = np.eye(N_STATES)
    P0 = scipy.linalg.solve_continuous_are(A, B, Q, np.eye(2))
    _, P = lqr(A, B, Q, np.eye(2))
    S = B @ B.T
    assert riccati_residual(A, S, Q, P) < 0.1 * riccati_residual(A, S, Q, 0.5 * (P0 + P0.T))


@pytest.mark.parametrize("seed", [1, 3])
def test_unverifiable_riccati_solution_is_refused(seed: int) -> None:
    """One input for 30 random states: cond(P) ~ 1e15, the refined residual stays ~1e-3 and the
    gain disagrees with python-control's in the second digit: not a verified LQR gain."""
    A, B = _plant(seed, 1)
    with pytest.raises(InfeasibleError, match=r"the LQR Riccati solution does not verify"):
        lqr(A, B, np.eye(N_STATES), np.eye(1))
