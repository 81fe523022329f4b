"""Closed forms typed from the paper into the tests, checked against a second source.

Several test modules type the 4WS matrices of eq. (24) and (26), the vehicle's parameters and
the numbers of example 5.1 from the paper. A typo shared by a test and the model would pass
every test that compares them, so here each copy is checked against

* a derivation from the paper's *equations* (21), (23), (25) and w = F_w / (m v) (sec. 5.2),
  in exact rational arithmetic: the right-hand side written out as the paper states it and its
  linear map read off at unit vectors (no use of the closed form (24));
* the paper's printed numbers: K and Kw of sec. 5.2 (which the reproduction finds to be those
  of v = 60 m/s, u = -K x, rounded to 4 decimals), K = -1.2808 and P = 0.3202 of sec. 5.1
  (rounded to 4 decimals), the parameters listed in sec. 5.2;
* for example 5.1, the Riccati equation 2 a P - b^2 P^2 / R + Q = 0 solved by hand.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import scipy.linalg
import test_models
import test_reproduce
import test_sweep
from _models import fws_exact

import qfi_opt

#: The paper's parameters of sec. 5.2 as printed: m = 1500 kg, I_z = 6000 kg m^2, l_w = 0.2 m,
#: a = 1.1 m, b = 1.4 m, k_f = 64000 N/rad, k_r = 52000 N/rad; rho = 1.2258 kg/m^3, C_F = 0.7,
#: A_c = 0.001 m^2; v = 30 m/s, v_w = 10 m/s.
PRINTED = {
    "m": "1500",
    "Iz": "6000",
    "lw": "0.2",
    "a": "1.1",
    "b": "1.4",
    "kf": "64000",
    "kr": "52000",
}
PRINTED_AIR = {"rho": "1.2258", "CF": "0.7", "Ac": "0.001"}
#: The gains printed in sec. 5.2 (u = K x there, with the signs as printed) and its L.
PRINTED_K = [[-0.0186, 0.4751], [0.2397, -0.5067]]
PRINTED_KW = [[-0.9000], [-0.6231]]
PRINTED_L = [[0.5000, 0.1667]]
#: Printed to 4 decimals: half a unit of the last digit.
PRINTED_ATOL = 0.5e-4
#: A float evaluation of a closed form against its exact value.
FLOAT_RTOL = 1e-14


def exact_parameters() -> dict[str, Fraction]:
    return {k: Fraction(v) for k, v in PRINTED.items()}


def from_equations(v, p: dict[str, Fraction] | None = None) -> tuple[list, list, list]:
    """A, B, Bw of x' = A x + B u + Bw w, read off the paper's equations at unit vectors.

    (21) alpha_f = -beta - a r / v + delta_f, alpha_r = -beta + b r / v + delta_r;
    (23) F_f = k_f alpha_f, F_r = k_r alpha_r;
    (25) m v (beta' + r) = F_f + F_r + F_w, I_z r' = a F_f - b F_r + F_w l_w;
    (26) w = F_w / (m v).

    ``p``: the parameters (default: the printed decimals, exactly).
    """
    p = exact_parameters() if p is None else p
    V = Fraction(v)

    def rhs(beta, r, delta_f, delta_r, w):
        alpha_f = -beta - p["a"] * r / V + delta_f
        alpha_r = -beta + p["b"] * r / V + delta_r
        F_f, F_r = p["kf"] * alpha_f, p["kr"] * alpha_r
        F_w = w * p["m"] * V
        beta_dot = (F_f + F_r + F_w) / (p["m"] * V) - r
        r_dot = (p["a"] * F_f - p["b"] * F_r + F_w * p["lw"]) / p["Iz"]
        return [beta_dot, r_dot]

    def column(*args):
        return rhs(*[Fraction(x) for x in args])

    A = [list(c) for c in zip(column(1, 0, 0, 0, 0), column(0, 1, 0, 0, 0), strict=True)]
    B = [list(c) for c in zip(column(0, 0, 1, 0, 0), column(0, 0, 0, 1, 0), strict=True)]
    Bw = [[c] for c in column(0, 0, 0, 0, 1)]
    return A, B, Bw


def as_float(X) -> np.ndarray:
    return np.array([[float(x) for x in row] for row in X])


@pytest.mark.parametrize("v", [5.0, 12.5, 30.0, 47.9, 60.0])
def test_every_typed_4ws_closed_form_matches_the_equations(v):
    A, B, Bw = (as_float(X) for X in from_equations(v))
    copies = {
        "test_models.fws_closed_form": test_models.fws_closed_form(
            **test_models.PAPER_VEHICLE, v=v
        ),
        "test_reproduce._paper_plant": test_reproduce._paper_plant(v),
        "test_sweep.paper_plant": test_sweep.paper_plant(v),
        "the model (CasADi)": (lambda p: (p.A, p.B, p.Bw))(
            qfi_opt.load_model("four_wheel_steering").linearize(v=v)
        ),
    }
    for where, (A2, B2, Bw2) in copies.items():
        for name, X, Y in (("A", A2, A), ("B", B2, B), ("Bw", Bw2, Bw)):
            np.testing.assert_allclose(X, Y, rtol=FLOAT_RTOL, atol=0, err_msg=f"{where}: {name}")


def test_the_exact_4ws_of_the_proof_tests_matches_the_equations():
    # both exact, from the model's float parameters: equal as rationals
    floats = qfi_opt.load_model("four_wheel_steering").parameters
    p = {k: Fraction(floats[k]) for k in PRINTED}
    for v in (5.0, 30.0, 60.0, 17.3):
        assert fws_exact(v) == from_equations(v, p)


def test_typed_parameters_are_the_printed_ones():
    want = {k: float(x) for k, x in PRINTED.items()}
    model = qfi_opt.load_model("four_wheel_steering").parameters
    assert {k: model[k] for k in want} == want
    assert test_models.PAPER_VEHICLE == want
    rep = test_reproduce
    assert (rep.M_KG, rep.IZ, rep.A_CG, rep.B_CG, rep.KF, rep.KR, rep.LW) == tuple(
        want[k] for k in ("m", "Iz", "a", "b", "kf", "kr", "lw")
    )
    sw = test_sweep
    assert (sw.MASS, sw.IZ, sw.A_CG, sw.B_CG, sw.KF, sw.KR, sw.LW) == tuple(
        want[k] for k in ("m", "Iz", "a", "b", "kf", "kr", "lw")
    )
    air = {k: float(x) for k, x in PRINTED_AIR.items()}
    assert {k: model[k] for k in air} == air
    assert (rep.RHO, rep.CF, rep.AC, rep.V_W) == (air["rho"], air["CF"], air["Ac"], 10.0)
    assert (sw.RHO, sw.CF, sw.AC, sw.V_WIND) == (air["rho"], air["CF"], air["Ac"], 10.0)
    np.testing.assert_array_equal(rep.L_PAPER, PRINTED_L)


def test_the_printed_gains_follow_from_the_equations_at_60():
    # Kw = -B^-1 Bw and the LQR K (Q = I, R = 2 I) of the matrices derived from the equations
    # round to the printed Kw and -K (the paper's K is that of v = 60 m/s with u = -K x; see
    # tests/test_reproduce.py): a typo in A, B, Bw or a parameter would change them
    A, B, Bw = from_equations(60.0)
    Af, Bf = as_float(A), as_float(B)
    det = B[0][0] * B[1][1] - B[0][1] * B[1][0]
    Binv = [[B[1][1] / det, -B[0][1] / det], [-B[1][0] / det, B[0][0] / det]]
    Kw = [[-(Binv[i][0] * Bw[0][0] + Binv[i][1] * Bw[1][0])] for i in range(2)]
    assert np.abs(as_float(Kw) - np.array(PRINTED_KW)).max() <= PRINTED_ATOL
    P = scipy.linalg.solve_continuous_are(Af, Bf, np.eye(2), 2.0 * np.eye(2))
    K = -(Bf.T @ P) / 2.0  # u = K x
    assert np.abs(-K - np.array(PRINTED_K)).max() <= PRINTED_ATOL
    # ... and at the paper's own speed 30 m/s they do not (what the reproduction reports)
    A30, B30, _ = (as_float(X) for X in from_equations(30.0))
    P30 = scipy.linalg.solve_continuous_are(A30, B30, np.eye(2), 2.0 * np.eye(2))
    assert np.abs(-(B30.T @ P30) / 2.0 - np.array(PRINTED_K)).max() > 0.1


def test_bw_at_30_and_the_crosswind():
    # eq. (26): Bw = [1, m v l_w / I_z]' = [1, 1500 * 30 * 0.2 / 6000]' = [1, 3/2]' exactly
    _, _, Bw = from_equations(30.0)
    assert Bw == [[Fraction(1)], [Fraction(3, 2)]]
    # w = F_w / (m v), F_w = rho C_F A_c v_w^2 / 2 (sec. 5.2): the typed values in the tests
    air = {k: Fraction(x) for k, x in PRINTED_AIR.items()}
    w = air["rho"] * air["CF"] * air["Ac"] * 100 / 2 / (Fraction(1500) * 30)
    import test_cli_simulate
    import test_disturbances

    for typed in (test_disturbances.W_PAPER, test_cli_simulate.W_PAPER):
        assert typed == pytest.approx(float(w), rel=FLOAT_RTOL)
    assert f"{float(w):.4e}" == "9.5340e-07"  # the value quoted in tests/test_disturbances.py


def test_example_5_1_by_hand():
    # x' = x + 4 u + w (eq. (20)), Q = R = 1: the Riccati equation 2 P - 16 P^2 + 1 = 0 has the
    # positive root P = (1 + sqrt 17) / 16, K = -b P / R = -(1 + sqrt 17) / 4, a + b K = -sqrt 17;
    # Kw = -Bw / B = -1/4 and -L Bw = -1/4 for L = 1/4
    P = (1 + math.sqrt(17)) / 16
    assert 2 * P - 16 * P * P + 1 == pytest.approx(0.0, abs=1e-15)
    K = -4 * P
    assert round(K, 4) == -1.2808 and round(P, 4) == 0.3202  # the printed values (sec. 5.1)
    assert 1 + 4 * K == pytest.approx(-math.sqrt(17), rel=FLOAT_RTOL)
    import test_certify
    import test_design
    import test_simulate

    assert test_certify.SQRT17 == math.sqrt(17) == test_simulate.S17 == test_reproduce.S17
    assert test_design.P_CLOSED == pytest.approx(P, rel=FLOAT_RTOL)
    assert test_design.K_CLOSED == pytest.approx(K, rel=FLOAT_RTOL)
    assert test_simulate.LBW == 0.25
    d = qfi_opt.design(qfi_opt.load_model("scalar_input").linearize())
    assert d.K[0, 0] == pytest.approx(K, rel=1e-9)
    assert d.Kw[0, 0] == -0.25 and d.L[0, 0] == 0.25


def test_the_typed_copies_of_example_5_1_match_eq_20():
    # eq. (20) as printed: x' = x + 4 u + w; L = 0.25 and the 4WS L = [0.5, 0.1667] (sec. 5.2)
    import test_interop
    import test_simulate

    plant = qfi_opt.load_model("scalar_input").linearize()
    assert (test_interop.SCALAR_A, test_interop.SCALAR_B, test_interop.SCALAR_BW) == (1.0, 4.0, 1.0)
    assert (plant.A[0, 0], plant.B[0, 0], plant.Bw[0, 0]) == (1.0, 4.0, 1.0)
    assert test_interop.SCALAR_P == pytest.approx((1 + math.sqrt(17)) / 16, rel=FLOAT_RTOL)
    assert test_simulate.L_PAPER_52 == PRINTED_L


def test_the_sampled_stability_limit_of_example_5_1_by_zero_order_hold():
    # test_discrete's closed form h < ln(1 + 2 / sqrt 17) checked against the zero-order hold
    # computed by scipy: [[Ad, Bd], [0, 1]] = expm([[a, b], [0, 0]] h), then |Ad + Bd K| = 1
    import test_discrete

    K = -(1 + math.sqrt(17)) / 4

    def closed_loop(h: float) -> float:
        E = scipy.linalg.expm(np.array([[1.0, 4.0], [0.0, 0.0]]) * h)
        return E[0, 0] + E[0, 1] * K

    h = test_discrete.H_MAX_51
    assert abs(closed_loop(h)) == pytest.approx(1.0, rel=1e-12)
    assert abs(closed_loop(h * (1 - 1e-6))) < 1.0 < abs(closed_loop(h * (1 + 1e-6)))
    # eq. (D5): the sampled observer gain (1 - e^{-h/4}) / (e^h - 1), against the ZOH of w
    for h in (0.01, 0.1, 0.3):
        Bwd = scipy.linalg.expm(np.array([[1.0, 1.0], [0.0, 0.0]]) * h)[0, 1]  # e^h - 1
        assert test_discrete._ld_51(h) == pytest.approx((1 - math.exp(-h / 4)) / Bwd, rel=1e-12)
