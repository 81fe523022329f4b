"""Two-state test models, written to a file and loaded as a user's model is (the matching
condition tests of the schedule): x' = f(x, u, w, v) with the right-hand sides given as text."""

from __future__ import annotations

import textwrap
from pathlib import Path

import qfi_opt
from qfi_opt import load_model

_TEMPLATE = textwrap.dedent(
    '''
    """A two-state test model."""

    from __future__ import annotations

    from dataclasses import dataclass
    from typing import Any

    import casadi as ca

    from qfi_opt.symbolic import parameter

    NAME = "{name}"
    STATES = ("x1", "x2")
    INPUTS = {inputs}
    DISTURBANCES = ("w",)
    WEIGHTS = {{"Q": [[1.0, 0.0], [0.0, 1.0]], "R": {R}}}


    @dataclass(frozen=True)
    class Parameters:
        v: float = parameter(0.0, "1", "parameter")


    def f(x: Any, u: Any, w: Any, p: Parameters) -> Any:
        v = p.v
        return ca.vertcat({f1}, {f2})
    '''
)


def two_state_model(tmp_path: Path, name: str, f1: str, f2: str, m: int) -> qfi_opt.SymbolicPlant:
    """The model x1' = f1, x2' = f2 (text in x, u, w, v = p.v and ca) with m inputs (1 or 2)."""
    src = _TEMPLATE.format(
        name=name,
        inputs='("u1", "u2")' if m == 2 else '("u",)',
        R="[[1.0, 0.0], [0.0, 1.0]]" if m == 2 else "[[1.0]]",
        f1=f1,
        f2=f2,
    )
    path = tmp_path / f"{name}.py"
    path.write_text(src)
    return load_model(path)
