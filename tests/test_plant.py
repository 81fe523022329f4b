"""LinearPlant validation and the checks of Assumptions 2 (PBH) and 3 (matching)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from qfi_opt import AssumptionError, InputError, LinearPlant
from qfi_opt.plant import (
    MATCH_RTOL,
    RANK_RTOL,
    check_matching,
    check_stabilizable,
    matching_gain,
)

#: B Kw + Bw of the least-squares Kw of a matched plant: zero up to a few roundings of ||Bw||.
MATCHING_ATOL = 1e-13
#: Two float evaluations of one closed-form expression.
CLOSED_FORM_RTOL = 1e-12


def test_plant_is_float64_and_frozen():
    p = LinearPlant(1, 4, 1)  # paper eq. (20): numbers are read as 1 x 1 matrices
    assert p.A.dtype == np.float64 and p.A.shape == (1, 1)
    assert (p.n, p.m, p.nw) == (1, 1, 1)
    with pytest.raises(ValueError, match="read-only"):
        p.A[0, 0] = 2.0
    with pytest.raises(AttributeError):
        p.A = np.eye(1)  # type: ignore[misc]


def test_flat_columns_are_accepted():
    p = LinearPlant([[1.0, 0.0], [0.0, 2.0]], [[1.0], [1.0]], [[0.5], [0.5]])
    assert (p.n, p.m, p.nw) == (2, 1, 1)


@pytest.mark.parametrize(
    ("A", "B", "Bw", "pattern"),
    [
        ([[1.0, 2.0]], [[1.0]], [[1.0]], r"A must be square; got shape \(1, 2\)"),
        (np.eye(2), [[1.0]], [[1.0], [1.0]], r"B has shape \(1, 1\); expected \(2, any\)"),
        (np.eye(2), np.eye(2), [[1.0, 1.0, 1.0]], r"Bw has shape \(1, 3\); expected \(2, any\)"),
        (np.zeros((2, 2, 2)), np.eye(2), np.eye(2), r"A must be a 2-D matrix"),
        (np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((0, 1)), r"A is empty"),
        ([["a"]], [[1.0]], [[1.0]], r"A must be a matrix of numbers"),
        ([[1.0, 2.0], [3.0]], [[1.0]], [[1.0]], r"A must be a matrix of numbers"),
    ],
)
def test_bad_shapes(A, B, Bw, pattern):
    with pytest.raises(InputError, match=pattern):
        LinearPlant(A, B, Bw)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("which", ["A", "B", "Bw"])
def test_nonfinite_entries(which, bad):
    mats = {"A": np.eye(2), "B": np.eye(2), "Bw": np.ones((2, 1))}
    mats[which] = mats[which].copy()
    mats[which][1, 0] = bad
    with pytest.raises(InputError, match=rf"{which} has a non-finite entry .* at index \(1, 0\)"):
        LinearPlant(**mats)


# --- Assumption 2 --------------------------------------------------------------------------


def test_unstabilizable_mode_is_named():
    # x1' = x1 is unstable and u acts only on x2: the mode with eigenvalue 1 cannot be moved
    p = LinearPlant(np.diag([1.0, -1.0]), [[0.0], [1.0]], [[0.0], [1.0]])
    with pytest.raises(
        AssumptionError, match=r"not stabilizable .* eigenvalue 1 and left eigenvector \[1, 0\]"
    ):
        check_stabilizable(p)
    check = check_stabilizable(p, raise_error=False)
    assert not check.holds and check.value < RANK_RTOL and check.tolerance == RANK_RTOL


def test_complex_unstabilizable_mode():
    # an unstable oscillation 1 +- 2j that u does not reach, plus a controlled stable state
    A = np.array([[1.0, 2.0, 0.0], [-2.0, 1.0, 0.0], [0.0, 0.0, -3.0]])
    p = LinearPlant(A, [[0.0], [0.0], [1.0]], [[0.0], [0.0], [1.0]])
    with pytest.raises(AssumptionError, match=r"eigenvalue 1[+-]2j"):
        check_stabilizable(p)


def test_uncontrollable_mode_on_the_imaginary_axis_is_not_stabilizable():
    p = LinearPlant(np.diag([0.0, -1.0]), [[0.0], [1.0]], [[0.0], [1.0]])
    with pytest.raises(AssumptionError, match=r"eigenvalue 0 "):
        check_stabilizable(p)


def test_uncontrollable_stable_mode_is_stabilizable():
    # the mode -1 cannot be moved but decays by itself (Assumption 2 only asks stabilizability)
    p = LinearPlant(np.diag([-1.0, 1.0]), [[0.0], [1.0]], [[0.0], [1.0]])
    check = check_stabilizable(p)
    assert check.holds and check.value >= RANK_RTOL


def test_repeated_eigenvalue_needs_two_inputs():
    # A = I: rank [A - I, B] = rank B, so one input cannot stabilize two unstable states
    with pytest.raises(AssumptionError, match=r"eigenvalue 1 "):
        check_stabilizable(LinearPlant(np.eye(2), [[1.0], [0.0]], [[1.0], [0.0]]))
    assert check_stabilizable(LinearPlant(np.eye(2), np.eye(2), [[1.0], [0.0]])).holds


def test_stable_plant_is_stabilizable_without_input_action():
    check = check_stabilizable(LinearPlant(-np.eye(2), np.zeros((2, 1)), np.ones((2, 1))))
    assert check.holds and check.value == math.inf


# --- Assumption 3 --------------------------------------------------------------------------


def test_matched_disturbance():
    rng = np.random.default_rng(3)
    B = rng.normal(size=(4, 2))
    Bw = B @ np.array([[1.0], [-2.0]])
    p = LinearPlant(rng.normal(size=(4, 4)), B, Bw)
    check = check_matching(p)
    assert check.holds and check.value <= MATCH_RTOL and check.tolerance == MATCH_RTOL
    Kw, residual = matching_gain(p)
    np.testing.assert_allclose(Kw, [[-1.0], [2.0]], rtol=CLOSED_FORM_RTOL)
    np.testing.assert_allclose(B @ Kw + Bw, 0.0, atol=MATCHING_ATOL * np.linalg.norm(Bw, 2))
    assert residual <= MATCH_RTOL


def test_mismatched_disturbance_names_the_residual_and_the_way_out():
    # Bw = [0, 1]' is not in range(B) = span [1, 1]': residual ||B Kw + Bw|| / ||Bw|| = 1/sqrt(2)
    p = LinearPlant(np.diag([1.0, -1.0]), [[1.0], [1.0]], [[0.0], [1.0]])
    with pytest.raises(
        AssumptionError, match=r"not matched.*residual is 0\.707.*allow_mismatch=True"
    ):
        check_matching(p)
    check = check_matching(p, raise_error=False)
    assert not check.holds
    assert math.isclose(check.value, 1.0 / math.sqrt(2.0), rel_tol=CLOSED_FORM_RTOL)


def test_dependent_disturbance_channels():
    p = LinearPlant(np.eye(2), np.eye(2), [[1.0, 2.0], [1.0, 2.0]])
    with pytest.raises(AssumptionError, match=r"columns of Bw are linearly dependent"):
        check_matching(p)


def test_more_disturbances_than_states():
    p = LinearPlant(np.eye(1), np.eye(1), [[1.0, 2.0]])
    with pytest.raises(AssumptionError, match=r"columns of Bw are linearly dependent"):
        check_matching(p)


def test_zero_disturbance_input():
    with pytest.raises(InputError, match=r"Bw is zero"):
        check_matching(LinearPlant(np.eye(2), np.eye(2), np.zeros((2, 1))))


def test_flat_B_and_Bw_of_one_input_are_columns():
    # python-control and MATLAB users write a single input's column as a flat list
    p = LinearPlant([[0.0, 1.0], [2.0, -1.0]], [0.0, 1.0], [0.5, 1.0])
    np.testing.assert_array_equal(p.B, [[0.0], [1.0]])
    np.testing.assert_array_equal(p.Bw, [[0.5], [1.0]])
    # one state: a flat list is its row (several inputs), as before
    assert LinearPlant([[1.0]], [4.0, 1.0], [1.0]).B.shape == (1, 2)


@pytest.mark.parametrize(
    ("B", "Bw", "pattern"),
    [
        ([0.0, 1.0, 2.0], [0.0, 1.0], r"B is a flat list of 3 numbers; .* needs n = 2 entries"),
        (
            [0.0, 1.0],
            [1.0],
            r"Bw is a flat list of 1 numbers; .* single disturbance and needs n = 2",
        ),
        ([[0.0, 1.0]], [0.0, 1.0], r"B has shape \(1, 2\); expected \(2, any\)"),
    ],
)
def test_other_flat_or_misshaped_B_stays_an_error(B, Bw, pattern):
    with pytest.raises(InputError, match=pattern):
        LinearPlant([[0.0, 1.0], [2.0, -1.0]], B, Bw)


def test_signal_names_default_and_checked():
    p = LinearPlant(-np.eye(2), [[1.0], [0.0]], [[1.0], [0.0]])
    assert (p.state_names, p.input_names, p.disturbance_names) == (("x1", "x2"), ("u1",), ("w1",))
    named = LinearPlant(-np.eye(2), [[1.0], [0.0]], [[1.0], [0.0]], state_names=("a", "b"))
    assert named.state_names == ("a", "b")
    with pytest.raises(InputError, match=r"state_names has 1 names; the plant has 2 states"):
        LinearPlant(-np.eye(2), [[1.0], [0.0]], [[1.0], [0.0]], state_names=("a",))
    with pytest.raises(InputError, match=r"input_names must be distinct"):
        LinearPlant(-np.eye(2), np.eye(2), [[1.0], [0.0]], input_names=("u", "u"))


def test_as_matrix_reads_numbers_columns_and_rows():
    from qfi_opt.plant import as_matrix

    assert as_matrix(2, "x", (1, 1)).tolist() == [[2.0]]
    assert as_matrix([1, 2, 3], "x0", (3, 1)).tolist() == [[1.0], [2.0], [3.0]]  # a column
    assert as_matrix([1, 2, 3], "x0", (None, 1)).tolist() == [[1.0], [2.0], [3.0]]
    assert as_matrix([1, 2, 3], "K", (1, 3)).tolist() == [[1.0, 2.0, 3.0]]  # a row
    assert as_matrix([[1, 2]], "K", (1, None)).dtype == np.float64
    with pytest.raises(InputError, match=r"^K must be a 2-D matrix; got an array of shape \(3,\)"):
        as_matrix([1, 2, 3], "K", (3, 3))  # a flat list is neither a column nor a row here
    with pytest.raises(InputError, match=r"^K has shape \(1, 3\); expected \(3, any\)"):
        as_matrix([[1, 2, 3]], "K", (3, None))


def test_plant_keeps_its_own_copy_of_the_parameters_and_names_each_input_in_errors():
    params = {"v": 30.0}
    p = LinearPlant(-np.eye(2), np.eye(2), np.eye(2), parameters=params)
    params["v"] = 5.0
    assert p.parameters == {"v": 30.0} and isinstance(p.parameters, dict)
    with pytest.raises(InputError, match=r"^B must be a matrix of numbers; got the text"):
        LinearPlant(-np.eye(2), "1 0", [1, 0])
    with pytest.raises(InputError, match=r"^B is a flat list of 3 numbers; .* single input and"):
        LinearPlant(-np.eye(2), [1, 2, 3], [1, 0])


def test_matching_residual_is_relative_to_the_spectral_norm_of_bw():
    # B = e1, Bw = [[1, 0], [2, 0], [0, 2]]: Kw = -(1, 0), B Kw + Bw = [[0, 0], [2, 0], [0, 2]]
    # with ||.||_2 = 2 (Frobenius 2 sqrt 2), ||Bw||_2 = sqrt 5 (Frobenius 3): residual 2 / sqrt 5
    B = np.array([[1.0], [0.0], [0.0]])
    Bw = np.array([[1.0, 0.0], [2.0, 0.0], [0.0, 2.0]])
    Kw, residual = matching_gain(LinearPlant(-np.eye(3), B, Bw))
    np.testing.assert_allclose(Kw, [[-1.0, 0.0]], rtol=CLOSED_FORM_RTOL)
    assert residual == pytest.approx(2 / math.sqrt(5), rel=CLOSED_FORM_RTOL)
