"""design(): Kw, L and K (the paper's three steps, sec. 4) and every bad input of it."""

from __future__ import annotations

import math
import types

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import qfi_opt
from qfi_opt import AssumptionError, InfeasibleError, InputError, LinearPlant, SolverError, design
from qfi_opt import sdp as sdp_module

#: The paper prints its gains with 4 decimals (sec. 5.1).
PAPER_DIGITS = 4
#: Our LQR (scipy's Riccati solver) against python-control's lqr (slycot or scipy): same problem,
#: different algorithms; both are accurate to ~1e-12 relative on these well-scaled plants.
LQR_RTOL = 1e-8
#: ||B Kw + Bw|| / ||Bw|| of a matched plant: zero up to roundings.
MATCHING_RTOL = 1e-12
#: The LMIs are solved with the margin lmi.DELTA = 1e-6 and Clarabel's tolerance 1e-8: a decay rate
#: (or a gain norm) comes out within this relative amount of the closed-form optimum.
LMI_RTOL = 1e-4
#: Two float evaluations of one closed-form expression.
CLOSED_FORM_RTOL = 1e-12
#: "At least the asked decay rate" up to the float evaluation of eigenvalues.
STRICT_RTOL = 1e-9
#: LQR of random plants (gains up to ~100): the two Riccati solvers agree to ~1e-9 relative.
RANDOM_LQR_RTOL = 1e-6

SPEEDS = [5.0, 12.5, 30.0, 60.0]  # m/s
OTHER_VEHICLE = {
    "m": 1200.0,
    "Iz": 2500.0,
    "a": 1.0,
    "b": 1.6,
    "kf": 80000.0,
    "kr": 90000.0,
    "lw": -0.1,
}

# Example 5.1 (paper sec. 5.1) in closed form: the scalar Riccati equation 2 a P - b^2 P^2 / R + Q
# = 0 with a = 1, b = 4, Q = R = 1 reads 2 P - 16 P^2 + 1 = 0, so P = (1 + sqrt(17)) / 16 and
# K = -b P / R = -(1 + sqrt(17)) / 4.
P_CLOSED = (1.0 + math.sqrt(17.0)) / 16.0
K_CLOSED = -4.0 * P_CLOSED


def max_real(M: np.ndarray) -> float:
    return float(np.max(np.linalg.eigvals(M).real))


def scalar_plant_without_weights() -> LinearPlant:
    """x' = x + 4 u + w (paper eq. (20)) given by matrices: no model weights, no given L."""
    return LinearPlant(1.0, 4.0, 1.0)


# --- Example 5.1 ---------------------------------------------------------------------------


def test_example_5_1_gains(scalar_design):
    d = scalar_design
    assert round(float(d.K[0, 0]), PAPER_DIGITS) == -1.2808  # paper sec. 5.1: K = -1.2808
    assert round(float(d.P[0, 0]), PAPER_DIGITS) == 0.3202  # paper sec. 5.1: P = 0.3202
    assert float(d.Kw[0, 0]) == -0.25  # paper sec. 5.1: Kw = -0.25 (B = 4, Bw = 1)
    assert float(d.L[0, 0]) == 0.25  # paper sec. 5.1: L = 0.25
    assert (d.K_method, d.L_method) == ("lqr", "given")
    assert d.matched and d.matching_residual == 0.0


def test_example_5_1_against_the_riccati_closed_form(scalar_design):
    P = float(scalar_design.P[0, 0])
    assert math.isclose(P, P_CLOSED, rel_tol=CLOSED_FORM_RTOL)
    assert abs(2.0 * P - 16.0 * P**2 + 1.0) < CLOSED_FORM_RTOL  # 2P - 16P^2 + 1 = 0
    assert math.isclose(float(scalar_design.K[0, 0]), K_CLOSED, rel_tol=CLOSED_FORM_RTOL)
    # closed loop a + b K = 1 - sqrt(17) - 1 = -sqrt(17)
    assert math.isclose(
        float(scalar_design.closed_loop[0, 0]), -math.sqrt(17.0), rel_tol=CLOSED_FORM_RTOL
    )


def test_example_5_1_against_python_control(scalar_plant, scalar_design):
    K, S, _ = control.lqr(scalar_plant.A, scalar_plant.B, [[1.0]], [[1.0]])
    np.testing.assert_allclose(scalar_design.K, -K, rtol=LQR_RTOL)  # control: u = -K x
    np.testing.assert_allclose(scalar_design.P, S, rtol=LQR_RTOL)


def test_observer_lmi_scalar_closed_form():
    # Bw = 1: Z - decay P >= delta with P >= 1 and ||Z|| minimal gives P = 1 and L = Z = decay
    # (plus the margin lmi.DELTA): -L Bw = -decay, the smallest gain with that decay rate.
    d = design(scalar_plant_without_weights(), Q=1.0, R=1.0, observer_decay=0.7)
    assert d.L_method == "lmi" and d.observer_decay == 0.7
    assert math.isclose(float(d.L[0, 0]), 0.7, rel_tol=LMI_RTOL)
    assert float(d.L[0, 0]) >= 0.7 * (1.0 - STRICT_RTOL)  # never less than asked
    assert [s.status for s in d.solver_stats] == ["Solved"]
    assert d.solver_stats[0].iterations > 0  # what Clarabel reported, not a placeholder


def test_observer_decay_defaults_to_the_state_loop_rate():
    d = design(scalar_plant_without_weights(), Q=1.0, R=1.0)
    # the slowest decay rate of a + b K = -sqrt(17) (closed form above)
    assert math.isclose(d.observer_decay, math.sqrt(17.0), rel_tol=CLOSED_FORM_RTOL)
    assert math.isclose(-max_real(d.observer_matrix), math.sqrt(17.0), rel_tol=LMI_RTOL)


def test_state_feedback_lmi_meets_the_decay_rate():
    rng = np.random.default_rng(7)
    A = rng.normal(size=(3, 3)) + np.eye(3)
    B = rng.normal(size=(3, 2))
    plant = LinearPlant(A, B, B @ np.array([[1.0], [0.5]]))
    d = design(plant, K_method="lmi", state_decay=1.5)
    assert d.K_method == "lmi" and d.state_decay == 1.5 and d.P is None
    assert max_real(d.closed_loop) <= -1.5 * (1.0 - LMI_RTOL)
    # without a decay rate the LMI asks for that of the LQR loop
    d2 = design(plant, Q=np.eye(3), R=np.eye(2), K_method="lmi")
    d_lqr = design(plant, Q=np.eye(3), R=np.eye(2))
    assert math.isclose(d2.state_decay, -max_real(d_lqr.closed_loop), rel_tol=CLOSED_FORM_RTOL)
    assert max_real(d2.closed_loop) <= -d2.state_decay * (1.0 - LMI_RTOL)


def test_state_feedback_lmi_when_a_mode_is_already_fast():
    # found by hypothesis: the open-loop eigenvalue -1.454 already decays faster than 0.5, so
    # min ||K|| alone lets X grow without bound (Clarabel: AlmostSolved -> SolverError) unless
    # the LMI's objective keeps its optimum attained
    A = np.array([[0.34558419, 0.82161814], [0.33043708, -1.30315723]])
    B = np.array([[0.90535587], [0.44637457]])
    plant = LinearPlant(A, B, -0.537 * B)
    for rate in (0.3, 0.5):
        d = design(plant, K_method="lmi", state_decay=rate)
        assert max_real(d.closed_loop) <= -rate * (1.0 - LMI_RTOL)
        # only the unstable mode (0.496) needs moving: a small gain suffices (LQR-like ~1)
        assert np.linalg.norm(d.K, 2) < 5.0


def test_given_gains_are_used_as_they_are(scalar_plant):
    d = design(scalar_plant, K=-2.0, L=3.0)
    assert float(d.K[0, 0]) == -2.0 and float(d.L[0, 0]) == 3.0
    assert (d.K_method, d.L_method) == ("given", "given")
    assert d.P is None and d.solver_stats == ()


def test_design_summary_is_plain_data(fws_design):
    s = fws_design.summary()
    for key in ("A", "B", "Bw", "K", "Kw", "L", "assumptions", "eig_A_BK", "eig_minus_L_Bw"):
        assert key in s
    assert s["K"] == fws_design.K.tolist()
    assert [a["holds"] for a in s["assumptions"]] == [True, True]


# --- the 4WS vehicle -----------------------------------------------------------------------


@pytest.mark.parametrize("v", SPEEDS)
@pytest.mark.parametrize("vehicle", [{}, OTHER_VEHICLE], ids=["paper", "other"])
def test_fws_design(vehicle, v):
    plant = qfi_opt.load_model("four_wheel_steering", **vehicle).linearize(v=v)
    d = design(plant)
    Q, R = np.eye(2), 2.0 * np.eye(2)  # paper sec. 5.2
    np.testing.assert_array_equal(d.Q, Q)
    np.testing.assert_array_equal(d.R, R)
    K, S, E = control.lqr(plant.A, plant.B, Q, R)  # python-control: u = -K x
    np.testing.assert_allclose(d.K, -K, rtol=LQR_RTOL, atol=LQR_RTOL * np.abs(K).max())
    np.testing.assert_allclose(d.P, S, rtol=LQR_RTOL, atol=LQR_RTOL * np.abs(S).max())
    np.testing.assert_allclose(
        np.sort_complex(d.eig_closed_loop), np.sort_complex(E), rtol=LQR_RTOL
    )
    # matching condition (2) of Theorem 2
    residual = np.linalg.norm(plant.B @ d.Kw + plant.Bw, 2) / np.linalg.norm(plant.Bw, 2)
    assert residual <= MATCHING_RTOL and d.matched
    assert max_real(d.closed_loop) < 0 and max_real(d.observer_matrix) < 0
    # observer LMI with nw = 1: the least ||L|| with decay rate `decay` is decay / ||Bw||
    assert d.L_method == "lmi"
    assert math.isclose(
        np.linalg.norm(d.L, 2), d.observer_decay / np.linalg.norm(plant.Bw), rel_tol=LMI_RTOL
    )
    assert -max_real(d.observer_matrix) >= d.observer_decay * (1.0 - STRICT_RTOL)


def test_fws_matching_gain_closed_form():
    # B Kw = -Bw with B of eq. (24) and Bw of eq. (26) at the paper's vehicle, v = 30 m/s:
    # solve [[kf, kr], [a kf, -b kr]] / (m v) ... by hand: Kw = -B^-1 Bw
    d = design(qfi_opt.load_model("four_wheel_steering").linearize())
    m, Iz, a, b, kf, kr, lw, v = 1500.0, 6000.0, 1.1, 1.4, 64000.0, 52000.0, 0.2, 30.0
    B = np.array([[kf / (m * v), kr / (m * v)], [a * kf / Iz, -b * kr / Iz]])
    Bw = np.array([[1.0], [m * v * lw / Iz]])
    np.testing.assert_allclose(d.Kw, -np.linalg.solve(B, Bw), rtol=CLOSED_FORM_RTOL)


# --- invariants over random plants ---------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_random_plants_design_invariants(data, matched_plants):
    plant = data.draw(matched_plants)
    n, m = plant.n, plant.m
    d = design(plant, Q=np.eye(n), R=np.eye(m))
    assert max_real(plant.A + plant.B @ d.K) < 0
    assert max_real(-d.L @ plant.Bw) < 0
    assert np.linalg.norm(plant.B @ d.Kw + plant.Bw, 2) <= MATCHING_RTOL * max(
        1.0, np.linalg.norm(plant.B, 2) * np.linalg.norm(d.Kw, 2)
    )
    K, _, _ = control.lqr(plant.A, plant.B, np.eye(n), np.eye(m))
    np.testing.assert_allclose(
        d.K, -K, rtol=RANDOM_LQR_RTOL, atol=RANDOM_LQR_RTOL * np.abs(K).max()
    )
    # the decay-rate LMI: a K that meets the rate, or an honest SolverError (Clarabel stops with
    # AlmostSolved on ~0.2 % of these plants at rate 0.5, ~2 % at rate 2); never a wrong K
    for rate in (0.5, 2.0):
        try:
            d_lmi = design(plant, K_method="lmi", state_decay=rate)
        except SolverError as exc:
            assert "state-feedback LMI" in str(exc)
            continue
        assert max_real(d_lmi.closed_loop) <= -rate * (1.0 - LMI_RTOL)


# --- bad input -----------------------------------------------------------------------------

FWS = {"A": [[-2.0, -1.0], [0.4, -1.0]], "B": [[1.4, 1.2], [11.7, -12.1]], "Bw": [[1.0], [1.5]]}


def fws_like() -> LinearPlant:
    return LinearPlant(FWS["A"], FWS["B"], FWS["Bw"])


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"Q": np.eye(3)}, r"Q has shape \(3, 3\); expected \(2, 2\)"),
        ({"R": np.eye(1)}, r"R has shape \(1, 1\); expected \(2, 2\)"),
        ({"K": np.zeros((2, 3))}, r"K has shape \(2, 3\); expected \(2, 2\)"),
        ({"L": np.zeros((2, 2))}, r"L has shape \(2, 2\); expected \(1, 2\)"),
        ({"Q": [[1.0, math.nan], [math.nan, 1.0]]}, r"Q has a non-finite entry nan"),
        ({"R": [[math.inf, 0.0], [0.0, 1.0]]}, r"R has a non-finite entry inf"),
        ({"K": [[0.0, 0.0], [0.0, -math.inf]]}, r"K has a non-finite entry -inf"),
        ({"L": [[math.nan, 0.0]]}, r"L has a non-finite entry nan"),
        ({"R": np.zeros((2, 2))}, r"R must be positive definite; its smallest eigenvalue is 0"),
        (
            {"R": np.diag([1.0, -1.0])},
            r"R must be positive definite; its smallest eigenvalue is -1",
        ),
        ({"Q": [[1.0, 1.0], [0.0, 1.0]]}, r"Q must be symmetric"),
        ({"Q": np.diag([1.0, -1.0])}, r"Q must be positive semidefinite"),
        ({"K_method": "pole"}, r"K_method must be 'lqr' or 'lmi'; got 'pole'"),
        ({"state_decay": 0.0, "K_method": "lmi"}, r"state_decay must be a positive finite number"),
        ({"state_decay": math.nan, "K_method": "lmi"}, r"state_decay must be a positive finite"),
        ({"observer_decay": -1.0}, r"observer_decay must be a positive finite number; got -1"),
        ({"observer_decay": math.inf}, r"observer_decay must be a positive finite number"),
        ({"max_observer_gain": 0.0}, r"max_observer_gain must be a positive finite number"),
    ],
)
def test_bad_design_options(kwargs, pattern):
    options = {"Q": np.eye(2), "R": 2.0 * np.eye(2), **kwargs}
    with pytest.raises(InputError, match=pattern):
        design(fws_like(), **options)


def test_design_needs_a_plant():
    with pytest.raises(InputError, match=r"design needs a LinearPlant; got dict"):
        design(FWS)  # type: ignore[arg-type]


def test_design_needs_weights_or_a_gain():
    with pytest.raises(InputError, match=r"give the LQR weights Q and R"):
        design(fws_like())
    with pytest.raises(InputError, match=r"give the LQR weights Q and R"):
        design(fws_like(), Q=np.eye(2))


def test_non_stabilizable_plant():
    plant = LinearPlant(np.diag([1.0, -1.0]), [[0.0], [1.0]], [[0.0], [1.0]])
    with pytest.raises(
        AssumptionError, match=r"not stabilizable .*eigenvalue 1 and left eigenvector \[1, 0\]"
    ):
        design(plant, Q=np.eye(2), R=1.0)


def test_mismatched_disturbance_is_an_error_unless_asked():
    plant = LinearPlant(np.diag([1.0, -1.0]), [[1.0], [1.0]], [[0.0], [1.0]])
    with pytest.raises(AssumptionError, match=r"not matched.*allow_mismatch=True"):
        design(plant, Q=np.eye(2), R=1.0)
    d = design(plant, Q=np.eye(2), R=1.0, allow_mismatch=True)
    assert not d.matched
    # least squares Kw = -B^+ Bw = -1/2; residual ||B Kw + Bw|| / ||Bw|| = ||[-1/2, 1/2]|| = 1/sqrt(2)
    np.testing.assert_allclose(d.Kw, [[-0.5]], rtol=CLOSED_FORM_RTOL)
    assert math.isclose(d.matching_residual, 1.0 / math.sqrt(2.0), rel_tol=CLOSED_FORM_RTOL)
    assert not d.assumptions[1].holds and d.summary()["matched"] is False


def test_given_K_must_stabilize(scalar_plant):
    # python-control's sign (u = -K x) is the wrong one here: a + b * 1.2808 > 0
    with pytest.raises(InputError, match=r"the given K does not make A \+ B K Hurwitz .*u = K x"):
        design(scalar_plant, K=-K_CLOSED)
    with pytest.raises(InputError, match=r"the given K does not make A \+ B K Hurwitz"):
        design(scalar_plant, K=-0.25)  # a + b K = 0: not Hurwitz either


def test_given_L_must_make_the_observer_hurwitz(scalar_plant):
    with pytest.raises(InputError, match=r"the given L does not make -L Bw Hurwitz"):
        design(scalar_plant, L=-0.25)
    with pytest.raises(InputError, match=r"the given L does not make -L Bw Hurwitz"):
        design(scalar_plant, L=0.0)
    plant = LinearPlant(np.eye(2), np.eye(2), np.eye(2))
    # -L Bw = -[[1, 0], [0, -1]] has the eigenvalue +1
    with pytest.raises(InputError, match=r"the given L does not make -L Bw Hurwitz"):
        design(plant, Q=np.eye(2), R=np.eye(2), L=np.diag([1.0, -1.0]))


def test_infeasible_observer_lmi():
    # Bw = 1: decay rate 1 needs L >= 1, but ||L|| <= 0.5 is asked
    with pytest.raises(InfeasibleError, match=r"observer-gain LMI .*\|\|L\|\| <= 0\.5.*infeasible"):
        design(
            scalar_plant_without_weights(), Q=1.0, R=1.0, observer_decay=1.0, max_observer_gain=0.5
        )
    # the 4WS vehicle: its default decay rate (~3.07 1/s) needs ||L|| ~ 3.07 / ||Bw|| ~ 1.7
    plant = qfi_opt.load_model("four_wheel_steering").linearize()
    with pytest.raises(InfeasibleError, match=r"infeasible"):
        design(plant, max_observer_gain=1.0)
    assert np.linalg.norm(design(plant, max_observer_gain=2.0).L, 2) <= 2.0 * (1.0 + LMI_RTOL)


# --- solver failures -----------------------------------------------------------------------


@pytest.fixture
def broken_solver(monkeypatch):
    """Make every Clarabel solve end with a given status (its answer kept), or raise inside."""
    original = sdp_module.run_clarabel

    def install(status: str | None = None, error: bool = False) -> None:
        def run(q, A, b, cones):
            if error:
                return original(q, A, b, [])  # malformed cones: Clarabel raises
            sol = original(q, A, b, cones)
            return types.SimpleNamespace(
                x=sol.x, status=status, iterations=sol.iterations, solve_time=sol.solve_time
            )

        monkeypatch.setattr(sdp_module, "run_clarabel", run)

    return install


@pytest.mark.parametrize(
    ("status", "error", "pattern"),
    [
        ("AlmostSolved", False, r"status 'AlmostSolved', which is not accepted"),
        ("MaxIterations", False, r"status 'MaxIterations', which is not accepted"),
        ("InsufficientProgress", False, r"status 'InsufficientProgress', which is not accepted"),
        (
            "AlmostPrimalInfeasible",
            False,
            r"status 'AlmostPrimalInfeasible', which is not accepted",
        ),
        ("NumericalError", False, r"status 'NumericalError'"),
        (None, True, r"status 'SolverException"),
    ],
)
def test_observer_lmi_solver_failure(broken_solver, status, error, pattern):
    broken_solver(status, error)
    plant = qfi_opt.load_model("four_wheel_steering").linearize()  # L by the observer LMI
    with pytest.raises(SolverError, match=r"observer-gain LMI.*" + pattern):
        design(plant)


def test_state_feedback_lmi_solver_failure(broken_solver):
    broken_solver("AlmostSolved")
    with pytest.raises(SolverError, match=r"state-feedback LMI.*'AlmostSolved'"):
        design(scalar_plant_without_weights(), K_method="lmi", state_decay=1.0, L=1.0)


def test_clarabel_max_iterations_is_a_solver_error(monkeypatch):
    # a real Clarabel run stopped after one iteration (status MaxIterations -> cvxpy user_limit)
    monkeypatch.setitem(sdp_module.CLARABEL_SETTINGS, "max_iter", 1)
    plant = qfi_opt.load_model("four_wheel_steering").linearize()
    with pytest.raises(SolverError, match=r"observer-gain LMI.*'MaxIterations'"):
        design(plant)
