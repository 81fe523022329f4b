"""Ambiguous inputs are refused, not guessed: repeated or extra disturbance settings, and JSON or
TOML values that are not numbers (``true``, ``"1"``), which numpy would read as 1."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import qfi_opt
from qfi_opt.disturbances import parse_disturbance
from qfi_opt.errors import InputError

PLANT = qfi_opt.LinearPlant([[1.0]], [[4.0]], [[1.0]])


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("constant:1,2,3", r"gives the amplitude 3 times"),
        ("constant:1,amp=2", r"gives the amplitude 2 times"),
        ("constant:amp=1,amp=2", r"gives amp twice"),
        ("gust:amp=1,duration=2,duration=3", r"gives duration twice"),
        ("sin:amp=1,OMEGA=2,omega=3", r"gives omega twice"),
    ],
)
def test_ambiguous_disturbance_is_refused(spec: str, match: str) -> None:
    with pytest.raises(InputError, match=match):
        parse_disturbance(spec, PLANT)


def test_unambiguous_disturbances_still_parse() -> None:
    assert parse_disturbance("constant:2", PLANT).amplitude.tolist() == [2.0]
    assert parse_disturbance("constant:amp=2", PLANT).amplitude.tolist() == [2.0]
    g = parse_disturbance("gust:amp=1,duration=2", PLANT)
    assert g.alpha == pytest.approx(np.pi / 2)


@pytest.mark.parametrize(
    ("value", "match"),
    [
        (True, "boolean"),
        ("1", "text"),
        ([[True]], "boolean"),
        ([["1"]], "text"),
        ([[1.0, "2"]], "text"),
        ({"re": 1.0}, "got a dict"),
    ],
)
@pytest.mark.parametrize("fmt", ["json", "toml"])
def test_non_numbers_in_a_plant_file_are_refused(
    tmp_path: Path, value: object, match: str, fmt: str
) -> None:
    data = {"A": [[1.0]], "B": [[4.0]], "Bw": value}
    path = tmp_path / f"plant.{fmt}"
    if fmt == "json":
        path.write_text(json.dumps(data))
    else:
        if isinstance(value, dict):
            pytest.skip("a TOML table is not a value of Bw here")
        path.write_text(
            "A = [[1.0]]\nB = [[4.0]]\nBw = " + json.dumps(value).replace("true", "true") + "\n"
        )
    with pytest.raises(InputError, match=rf"Bw must be a matrix of numbers.*{match}"):
        qfi_opt.design(qfi_opt.load_model(path).linearize())


def test_complex_matrix_is_refused_not_truncated() -> None:
    """numpy would keep the real part (a ComplexWarning) and the plant would "verify"."""
    with pytest.raises(InputError, match="complex entries"):
        qfi_opt.LinearPlant([[1.0 + 1e-3j]], [[4.0]], [[1.0]])
    with pytest.raises(InputError, match="complex entries"):
        qfi_opt.LinearPlant(np.array([[1.0 + 0j]]), [[4.0]], [[1.0]])
