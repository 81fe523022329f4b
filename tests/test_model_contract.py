"""Model files that break the model contract are ModelErrors that name the user's file and the
rule broken, on the command line one line with exit status 2 (never a bare TypeError, a silent
exit, or an IndexError from the interval evaluator)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import qfi_opt
from qfi_opt.errors import ModelError

BASE = """
import sys
from dataclasses import dataclass
from typing import Any

import casadi as ca

from qfi_opt.symbolic import parameter

STATES = ("x",)
INPUTS = ("u",)
DISTURBANCES = ("w",)


@dataclass(frozen=True)
class Parameters:
    a: float = parameter(1.0, "1/s", "drift", source="test")


def f(x: Any, u: Any, w: Any, p: Any) -> Any:
    return p.a * x[0] + u[0] + w[0]
"""

BROKEN = {
    "states_int": (
        BASE.replace('STATES = ("x",)', "STATES = 3"),
        r"STATES of model file .*states_int\.py must be a tuple",
    ),
    "weights_list": (
        BASE + "\nWEIGHTS = [1, 2]\n",
        r"WEIGHTS of model file .*weights_list\.py must be a dict",
    ),
    "default_text": (
        BASE.replace("parameter(1.0,", 'parameter("fast",'),
        r"model file .*default_text\.py: the default of parameter\('fast'.* must be a number",
    ),
    "plain_default": (
        BASE.replace('parameter(1.0, "1/s", "drift", source="test")', '"fast"'),
        r"parameter a of model file .*plain_default\.py has the default 'fast'",
    ),
    "exit_on_import": (
        BASE + "\nsys.exit(3)\n",
        r"model file .*exit_on_import\.py failed to import: it called sys\.exit\(3\)",
    ),
    "exit_in_f": (
        BASE.replace("    return p.a", "    sys.exit(0)\n    return p.a"),
        r"f\(x, u, w, p\) of model file .*exit_in_f\.py failed .*sys\.exit\(0\)",
    ),
    "weights_shape": (
        BASE + '\nWEIGHTS = {"Q": [[1.0, 2.0]]}\n',
        r"Q of model file .*weights_shape\.py has shape \(1, 2\)",
    ),
}


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_broken_model_is_a_model_error(tmp_path: Path, name: str) -> None:
    source, match = BROKEN[name]
    path = tmp_path / f"{name}.py"
    path.write_text(source)
    with pytest.raises(ModelError, match=match) as info:
        qfi_opt.load_model(path)
    assert "qfi_opt_user_model" not in str(info.value)  # the file, not an internal module name


@pytest.mark.parametrize("name", ["states_int", "exit_on_import", "exit_in_f"])
def test_broken_model_on_the_command_line(tmp_path: Path, name: str) -> None:
    source, _ = BROKEN[name]
    path = tmp_path / f"{name}.py"
    path.write_text(source)
    run = subprocess.run(
        [sys.executable, "-m", "qfi_opt", "design", str(path)],
        capture_output=True,
        text=True,
        check=False,
        cwd=tmp_path,
    )
    assert run.returncode == 2, (run.stdout, run.stderr)
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("qfi-opt: error: "), run.stderr
    assert name in lines[0] and "Traceback" not in run.stderr


def test_if_else_model_is_scheduled(tmp_path: Path) -> None:
    """ca.if_else builds OP_NOT, which the interval evaluator did not know (IndexError); across
    the switch the gains jump and no certificate is claimed, elsewhere it is proven."""
    path = tmp_path / "switch.py"
    path.write_text(
        BASE.replace("return p.a * x[0]", "return ca.if_else(p.a > 1.5, p.a, 2 * p.a) * x[0]")
    )
    s = qfi_opt.schedule(qfi_opt.load_model(path), "a", np.array([1.0, 2.0, 3.0]))
    assert s.verified.all()
    assert not s.intervals[0].verified  # [1, 2] holds the switch at 1.5
    assert s.intervals[1].verified


def test_interval_logical_not() -> None:
    import casadi as ca

    from qfi_opt.interval import IntervalFunction

    v = ca.SX.sym("v")
    fun = IntervalFunction(ca.Function("g", [v], [ca.logic_not(v)]))
    lo, hi = fun.natural(np.array([-1.0, 0.0, 0.5]), np.array([1.0, 0.0, 2.0]))[0]
    np.testing.assert_array_equal(lo[:, 0], [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(hi[:, 0], [1.0, 1.0, 0.0])
    assert fun.may_jump(np.array([-1.0, 0.5]), np.array([1.0, 2.0])).tolist() == [True, False]
