"""Test models: two-state models written to a file and loaded as a user's model is (the schedule's
proof tests): x' = f(x, u, w, v) with the right-hand sides given as text; and the 4WS vehicle
in exact arithmetic."""

from __future__ import annotations

import textwrap
from fractions import Fraction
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


def fws_exact(v: float) -> tuple[list, list, list]:
    """A(v), B(v) of eq. (24) and Bw(v) of eq. (26) in exact arithmetic (the model's floats)."""
    p = {k: Fraction(x) for k, x in load_model("four_wheel_steering").parameters.items()}
    m, Iz, a, b, kf, kr, lw = (p[k] for k in ("m", "Iz", "a", "b", "kf", "kr", "lw"))
    V = Fraction(v)
    A = [
        [-(kf + kr) / (m * V), (b * kr - a * kf) / (m * V * V) - 1],
        [(b * kr - a * kf) / Iz, -(a * a * kf + b * b * kr) / (Iz * V)],
    ]
    B = [[kf / (m * V), kr / (m * V)], [a * kf / Iz, -b * kr / Iz]]
    Bw = [[Fraction(1)], [m * V * lw / Iz]]
    return A, B, Bw
