"""Assumption 2 (the PBH test of qfi_opt.plant.check_stabilizable) does not depend on the units.

A diagonal change of the state's units x -> T x gives the same system: (T A T^-1, T B) is
stabilizable exactly when (A, B) is. The test therefore runs in balanced coordinates, and only
on eigenvalues that are not clearly stable (a Hurwitz A is stabilizable with any B). The truth
here is decided independently: by construction (a mode whose left eigenvector annihilates B
exactly, A Hurwitz by construction) and by the unscaled pair.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

import qfi_opt
from qfi_opt import AssumptionError, LinearPlant
from qfi_opt.plant import RANK_RTOL, check_stabilizable

#: The PBH figure (smallest relative singular value) of one pair in different units: equal up
#: to rounding, amplified by the eigenvalue's condition (observed <= 2e-6 over 240 scalings of
#: 1e+-8; LAPACK's balancing alone left factors up to 25).
UNITS_RTOL = 1e-4
#: An eigenvalue printed by the error message (4 digits), and 0 computed as ~1e-15.
EIG_ATOL = 1e-9
#: The reported left eigenvector is printed with 4 significant digits.
PRINTED_ATOL = 1e-3


def in_units(A: np.ndarray, B: np.ndarray, exponents) -> tuple[np.ndarray, np.ndarray]:
    T = np.diag([10.0**k for k in exponents])
    Ti = np.diag([10.0**-k for k in exponents])
    return T @ A @ Ti, T @ B


def test_pbh_figure_does_not_depend_on_the_state_units():
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(60):
        n, m = int(rng.integers(2, 6)), int(rng.integers(1, 3))
        A = rng.normal(size=(n, n)) + np.eye(n)  # usually some eigenvalues with Re >= 0
        B = rng.normal(size=(n, m))
        ref = check_stabilizable(LinearPlant(A, B, B), raise_error=False)
        if not math.isfinite(ref.value):
            continue
        for _ in range(4):
            As, Bs = in_units(A, B, rng.integers(-8, 9, size=n))
            got = check_stabilizable(LinearPlant(As, Bs, Bs), raise_error=False)
            assert got.holds == ref.holds
            assert math.isclose(got.value, ref.value, rel_tol=UNITS_RTOL), (got.value, ref.value)
            checked += 1
    assert checked >= 100


@pytest.mark.parametrize("exponents", [[0, 0], [-6, 6], [6, -6], [12, -12], [-150, 150]])
def test_a_hurwitz_a_is_stabilizable_with_any_b(exponents):
    # the 4WS A (paper eq. (24), v = 30 m/s) has eigenvalues -2.26 and -1.31: with any B, even
    # a zero one, (A, B) is stabilizable; the unbalanced test once counted these eigenvalues as
    # "not clearly stable" (relative to ||[A, B]|| ~ 1e12) and refused diag(1e-6, 1e6)
    plant = qfi_opt.load_model("four_wheel_steering").linearize()
    assert np.linalg.eigvals(plant.A).real.max() < 0
    for B in (plant.B, np.zeros((2, 1)), np.array([[1.0], [0.0]])):
        A, Bs = in_units(plant.A, B, exponents)
        check = check_stabilizable(LinearPlant(A, Bs, np.ones((2, 1))))
        assert check.holds and check.value == math.inf


def _hidden_mode(eigenvalue: float) -> tuple[LinearPlant, np.ndarray]:
    """A = S diag(eigenvalue, -1, -2) S^-1, B = S [0; 1; 1]: the mode at ``eigenvalue`` has the
    left eigenvector y = e1' S^-1 and y B = 0 exactly, so u cannot move it."""
    S = np.array([[1.0, 0.5, -0.25], [0.5, 1.0, 0.5], [-0.25, 0.5, 1.0]])
    Si = np.linalg.inv(S)
    B = S @ np.array([[0.0], [1.0], [1.0]])
    return LinearPlant(S @ np.diag([eigenvalue, -1.0, -2.0]) @ Si, B, B), Si[0]


def _printed_vector(message: str) -> np.ndarray:
    found = re.search(r"left eigenvector \[([^\]]*)\]", message)
    assert found is not None, message
    return np.array([float(x) for x in found.group(1).split(",")])


@pytest.mark.parametrize("eigenvalue", [1.0, 0.0])
@pytest.mark.parametrize("exponents", [[0, 0, 0], [-6, 0, 6], [6, -6, 0], [3, 3, -3]])
def test_a_hidden_unstabilizable_mode_is_refused_in_any_units(eigenvalue, exponents):
    plant, y = _hidden_mode(eigenvalue)
    A, B = in_units(plant.A, plant.B, exponents)
    scaled = LinearPlant(A, B, B)
    check = check_stabilizable(scaled, raise_error=False)
    assert not check.holds and check.value < RANK_RTOL
    with pytest.raises(
        AssumptionError, match=r"not stabilizable .* the mode with eigenvalue"
    ) as info:
        check_stabilizable(scaled)
    named = re.search(r"eigenvalue (\S+) and", str(info.value))
    assert named is not None and abs(float(named.group(1)) - eigenvalue) <= EIG_ATOL
    # the mode is named in the plant's own coordinates: y T^-1 (normalised, up to sign)
    want = y / np.array([10.0**k for k in exponents])
    want = want / np.linalg.norm(want)
    got = _printed_vector(str(info.value))
    assert min(np.abs(got - want).max(), np.abs(got + want).max()) <= PRINTED_ATOL, (got, want)


def test_a_reachable_unstable_mode_is_accepted_in_any_units():
    # the same construction with B = S [1; 1; 1]: every mode is reached
    S = np.array([[1.0, 0.5, -0.25], [0.5, 1.0, 0.5], [-0.25, 0.5, 1.0]])
    A0 = S @ np.diag([1.0, -1.0, -2.0]) @ np.linalg.inv(S)
    B0 = S @ np.ones((3, 1))
    for exponents in ([0, 0, 0], [-6, 0, 6], [6, -6, 0], [9, -9, 9]):
        A, B = in_units(A0, B0, exponents)
        check = check_stabilizable(LinearPlant(A, B, B))
        assert check.holds and check.value > 1e-3


@pytest.mark.parametrize("order", [[-1.0, -3.0, 2.0], [2.0, -1.0, -3.0], [-1.0, 2.0, -3.0]])
def test_every_eigenvalue_is_examined_whatever_its_place(order):
    # A diagonal (eigvals returns its diagonal in order), B reaching every mode but the one at 2:
    # stable eigenvalues before or after it must not end the search, and the one mode that
    # cannot be moved is the one named (truth by construction: e_k' B = 0 for that mode)
    A = np.diag(order)
    k = order.index(2.0)
    B = np.ones((3, 1))
    B[k, 0] = 0.0
    check = check_stabilizable(LinearPlant(A, B, B), raise_error=False)
    assert not check.holds and check.value < RANK_RTOL
    assert "eigenvalue 2" in check.detail
    # the same plant with the mode reached is stabilizable (the stable ones need nothing)
    assert check_stabilizable(LinearPlant(A, np.ones((3, 1)), np.ones((3, 1)))).holds
