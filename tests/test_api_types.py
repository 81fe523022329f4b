"""Every public function of qfi_opt validates its arguments at the boundary (issue: API types).

Each function of ``qfi_opt.__all__`` is called with valid arguments but for one, which is hostile:
text, a boolean, a complex number, None, a list where a number goes, a ragged list, an object
array, an empty or 2-D grid, an unknown option value. Each call must raise InputError (never a
bare TypeError/ValueError/OverflowError, never a silently truncated input), before any work.
"""

from __future__ import annotations

import inspect
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import qfi_opt
from qfi_opt.disturbances import Constant
from qfi_opt.errors import InputError

#: Hostile values where a required number goes (None too), and where an optional one goes.
NUMBER = ["x", True, 1j, [1.0, 2.0], object(), float("nan"), {"a": 1}]
REQUIRED_NUMBER = [*NUMBER, None]
#: Hostile values where a matrix or vector goes.
MATRIX = [
    "x",
    [[1j]],
    [[1.0], [1.0, 2.0]],
    np.array([[object()]]),
    True,
    [["1"]],
    np.array([[1 + 0j]]),
]
#: Hostile values where an option's name goes.
OPTION = ["x", 1, None]
GRID = [[], [[1.0, 2.0], [3.0, 4.0]], "1:3", [1j, 2.0], [1.0, "x"], None, [[1.0], [1.0, 2.0]]]


class World:
    """The valid objects the calls are built from (scalar_input, a grid in its parameter a)."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.model = qfi_opt.load_model("scalar_input")
        self.lin = self.model.linearize()
        self.d = qfi_opt.design(self.lin)
        self.cert = qfi_opt.certify(self.d, alpha=1.0)
        self.sched = qfi_opt.schedule(self.model, "a", [1.0, 2.0])
        self.dd = qfi_opt.discretize(self.d, dt=0.01)


#: function name -> (a function of the world giving the valid keyword arguments, hostile cases)
CALLS: dict[str, tuple[Callable[[World], dict[str, Any]], dict[str, list[Any]]]] = {
    "load_model": (
        lambda w: {"name_or_path": "scalar_input", "a": 1.0},
        {"name_or_path": [None, 1.5, ["x"], b"x"], "a": REQUIRED_NUMBER},
    ),
    "design": (
        lambda w: {"plant": w.lin, "Q": [[1.0]], "R": [[1.0]]},
        {
            "plant": [None, "x", 42],
            "Q": MATRIX,
            "R": MATRIX,
            "K": MATRIX,
            "L": MATRIX,
            "K_method": OPTION,
            "state_decay": NUMBER,
            "observer_decay": NUMBER,
            "max_observer_gain": NUMBER,
        },
    ),
    "certify": (
        lambda w: {"design": w.d, "alpha": 1.0},
        {"design": [None, "x"], "alpha": REQUIRED_NUMBER, "w_max": NUMBER},
    ),
    "simulate": (
        lambda w: {"design": w.d, "x0": [0.0], "w": Constant([1.0]), "t_final": 1.0, "dt": 0.1},
        {
            "design": [None, "x"],
            "x0": MATRIX,
            "w_hat0": MATRIX,
            "t_final": REQUIRED_NUMBER,
            "dt": REQUIRED_NUMBER,
            "rtol": REQUIRED_NUMBER,
            "atol": NUMBER,
            "plugin": OPTION,
            "w": ["x", [1j], None],
        },
    ),
    "schedule": (
        lambda w: {"plant": w.model, "parameter": "a", "grid": [1.0, 2.0]},
        {
            "plant": [None, "x"],
            "parameter": [1, None, "no_such"],
            "grid": GRID,
            "alpha": NUMBER,
            "observer": OPTION,
            "K_method": OPTION,
            "search": OPTION,
            "depth": ["x", 2.5, True, -1, None],
            "Q": MATRIX,
            "rate_bound": NUMBER,
        },
    ),
    "report": (
        lambda w: {
            "model": "scalar_input",
            "speeds": [1.0, 2.0],
            "alpha": 1.0,
            "out": w.tmp / "r",
            "parameter": "a",
        },
        {
            "model": [None, 1.5],
            "speeds": GRID,
            "alpha": REQUIRED_NUMBER,
            "out": [None, 5, 1.5],
            "t_final": REQUIRED_NUMBER,
            "dt": REQUIRED_NUMBER,
            "search": OPTION,
            "observer": OPTION,
            "K_method": OPTION,
            "x0": MATRIX,
            "disturbance": [None, 5, "constant:1,2,3"],
        },
    ),
    "simulate_batch": (
        lambda w: {
            "schedule": w.sched,
            "v": [1.0],
            "x0": [0.0],
            "w": Constant([1.0]),
            "t_final": 1.0,
            "dt": 0.1,
        },
        {
            "schedule": [None],
            "v": GRID,
            "x0": MATRIX,
            "t_final": REQUIRED_NUMBER,
            "dt": REQUIRED_NUMBER,
            "method": OPTION,
        },
    ),
    "simulate_chunks": (
        lambda w: {
            "schedule": w.sched,
            "v": [1.0],
            "x0": [0.0],
            "w": Constant([1.0]),
            "t_final": 1.0,
            "dt": 0.1,
        },
        {
            "schedule": [None],
            "v": GRID,
            "x0": MATRIX,
            "t_final": REQUIRED_NUMBER,
            "dt": REQUIRED_NUMBER,
            "method": OPTION,
        },
    ),
    "simulate_scheduled": (
        lambda w: {
            "schedule": w.sched,
            "speed": qfi_opt.SpeedProfile(1.0, 2.0),
            "x0": [0.0],
            "w": Constant([1.0]),
            "t_final": 1.0,
            "dt": 0.1,
        },
        {
            "schedule": [None],
            "speed": ["x", None, 1j],
            "x0": MATRIX,
            "t_final": REQUIRED_NUMBER,
            "dt": REQUIRED_NUMBER,
            "wind_speed": NUMBER,
        },
    ),
    "discretize": (
        lambda w: {"design_or_schedule": w.d, "dt": 0.01},
        {"design_or_schedule": [None, "x"], "dt": REQUIRED_NUMBER, "method": OPTION},
    ),
    "simulate_sampled": (
        lambda w: {"controller": w.dd, "x0": [0.0], "w": Constant([1.0]), "t_final": 0.1},
        {
            "controller": [None, "x"],
            "x0": MATRIX,
            "t_final": REQUIRED_NUMBER,
            "substeps": ["x", 2.5, True, 0, None],
            "rtol": REQUIRED_NUMBER,
            "plugin": OPTION,
        },
    ),
    "codegen": (
        lambda w: {"controller": w.dd, "out": w.tmp / "c", "alpha": 1.0},
        {"controller": [None, "x"], "out": [None, 5], "alpha": REQUIRED_NUMBER, "w_max": NUMBER},
    ),
    "input_region": (
        lambda w: {"certificate": w.cert, "limits": qfi_opt.Limits(u_max=[1.0]), "w_max": 0.1},
        {"certificate": [None, "x"], "limits": [None, "x"], "w_max": REQUIRED_NUMBER},
    ),
    "worst_case_disturbance": (
        lambda w: {"design_or_certificate": w.d, "alpha": 1.0, "t_final": 1.0},
        {
            "design_or_certificate": [None, "x"],
            "alpha": NUMBER,
            "t_final": REQUIRED_NUMBER,
            "target": OPTION,
            "dt": NUMBER,
        },
    ),
    "worst_case_disturbances": (
        lambda w: {"designs_or_certificates": [w.d], "alpha": 1.0, "t_final": 1.0},
        {
            "designs_or_certificates": [None, "x", [None]],
            "alpha": NUMBER,
            "t_final": REQUIRED_NUMBER,
            "target": OPTION,
        },
    ),
    "reproduce": (
        lambda w: {"out": w.tmp / "p"},
        {"out": [None, 5], "dt": REQUIRED_NUMBER},
    ),
    "validate_certificate": (
        lambda w: {"data": {}},
        {"data": [None, "x", 5, []]},
    ),
}
#: Functions without arguments.
NO_ARGUMENTS = {"builtin_models", "certificate_schema"}


def _cases() -> list[Any]:
    out = []
    for fname, (_, hostile) in CALLS.items():
        for arg, values in hostile.items():
            for i, val in enumerate(values):
                out.append(pytest.param(fname, arg, val, id=f"{fname}-{arg}-{i}"))
    return out


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> World:
    return World(tmp_path_factory.mktemp("api"))


def test_every_public_function_is_covered() -> None:
    functions = {n for n in qfi_opt.__all__ if inspect.isfunction(getattr(qfi_opt, n))}
    assert functions == set(CALLS) | NO_ARGUMENTS
    for fname, (_, hostile) in CALLS.items():
        params = inspect.signature(getattr(qfi_opt, fname)).parameters
        assert set(hostile) <= set(params) | {"a"}, fname


@pytest.mark.filterwarnings("error")  # a warning (e.g. ComplexWarning) is a defect too
@pytest.mark.parametrize(("fname", "arg", "value"), _cases())
def test_hostile_argument_is_an_input_error(world: World, fname: str, arg: str, value: Any) -> None:
    build, _ = CALLS[fname]
    kwargs = build(world)
    kwargs[arg] = value
    try:
        with pytest.raises(InputError) as info:
            getattr(qfi_opt, fname)(**kwargs)
        assert "\n" not in str(info.value)
        assert not list(world.tmp.iterdir())  # nothing written
    finally:
        for p in world.tmp.iterdir():
            shutil.rmtree(p) if p.is_dir() else p.unlink()
