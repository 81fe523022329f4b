"""Property test of the plant-file reader (JSON and TOML): whatever a file holds, reading it gives
a valid plant or an InputError/ModelError with a one-line message, never another exception."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

import qfi_opt
from qfi_opt.errors import InputError

KEYS = ["A", "B", "Bw", "Q", "R", "K", "L", "name"]
NUMBERS = st.one_of(
    st.integers(min_value=-(10**30), max_value=10**30),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, 1.0, -1.0, 1e308, 5e-324, 2.0]),
)
SCALARS = st.one_of(NUMBERS, st.booleans(), st.none(), st.text(max_size=4))


def _matrix(elements: st.SearchStrategy[Any]) -> st.SearchStrategy[Any]:
    row = st.lists(elements, min_size=0, max_size=3)
    return st.one_of(elements, row, st.lists(row, min_size=0, max_size=3))


VALUES = st.recursive(
    SCALARS,
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=3), inner, max_size=2)
    ),
    max_leaves=12,
)
#: Mostly well-formed numeric matrices (so the checks past the parser are reached), some garbage.
ENTRY = st.one_of(_matrix(NUMBERS), _matrix(st.sampled_from([1.0, 0.0, -2.0])), VALUES)
PLANTS = st.dictionaries(
    st.one_of(st.sampled_from(KEYS), st.text(max_size=3)), ENTRY, min_size=0, max_size=7
)


def _check(path: Path) -> None:
    try:
        plant = qfi_opt.load_model(path).linearize()
    except InputError as exc:  # ModelError is an InputError
        assert "\n" not in str(exc), str(exc)
        return
    assert isinstance(plant, qfi_opt.LinearPlant)
    for M in (plant.A, plant.B, plant.Bw):
        assert M.dtype == np.float64 and np.all(np.isfinite(M))


def _toml_value(v: Any) -> str | None:
    """A TOML literal for v (None where TOML has none: null, nested tables in arrays)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return (
            "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
        )
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        parts = [_toml_value(x) for x in v]
        return None if any(p is None for p in parts) else "[" + ", ".join(parts) + "]"  # type: ignore[arg-type]
    return None


@settings(max_examples=150)
@given(data=PLANTS)
def test_json_plant_file(tmp_path_factory: Any, data: dict[str, Any]) -> None:
    path = tmp_path_factory.mktemp("fuzz") / "plant.json"
    path.write_text(json.dumps(data, allow_nan=True))
    _check(path)


@settings(max_examples=150)
@given(data=PLANTS)
def test_toml_plant_file(tmp_path_factory: Any, data: dict[str, Any]) -> None:
    lines = []
    for k, v in data.items():
        lit = _toml_value(v)
        if lit is not None:
            lines.append(f"{json.dumps(k)} = {lit}")
    path = tmp_path_factory.mktemp("fuzz") / "plant.toml"
    path.write_text("\n".join(lines) + "\n")
    _check(path)


@settings(max_examples=100)
@given(raw=st.binary(max_size=64), suffix=st.sampled_from([".json", ".toml"]))
def test_arbitrary_bytes(tmp_path_factory: Any, raw: bytes, suffix: str) -> None:
    path = tmp_path_factory.mktemp("fuzz") / f"plant{suffix}"
    path.write_bytes(raw)
    _check(path)


@settings(max_examples=60)
@given(depth=st.integers(min_value=1, max_value=5000))
def test_deep_nesting(tmp_path_factory: Any, depth: int) -> None:
    path = tmp_path_factory.mktemp("fuzz") / "plant.json"
    path.write_text('{"A": ' + "[" * depth + "1" + "]" * depth + ', "B": [[1]], "Bw": [[1]]}')
    _check(path)
