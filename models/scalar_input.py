"""The paper's example 5.1: the open-loop unstable scalar plant x' = x + 4 u + w, eq. (20).

Default design (paper, sec. 5.1): LQR weights Q = R = 1, observer gain L = 0.25.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from qfi_opt.symbolic import Signal, parameter

NAME = "scalar_input"
STATES = (Signal("x", "1", "state"),)
INPUTS = (Signal("u", "1", "control input"),)
DISTURBANCES = (Signal("w", "1", "input perturbation"),)
WEIGHTS = {"Q": [[1.0]], "R": [[1.0]], "L": [[0.25]]}  # paper, sec. 5.1


@dataclass(frozen=True)
class Parameters:
    a: float = parameter(1.0, "1/s", "drift coefficient", source="paper eq. (20)")
    b: float = parameter(4.0, "1/s", "input gain", source="paper eq. (20)")
    bw: float = parameter(1.0, "1/s", "disturbance gain", source="paper sec. 5.1 (Bw = 1)")


def f(x: Any, u: Any, w: Any, p: Parameters) -> Any:
    """x' = a x + b u + bw w (eq. (20) with a = 1, b = 4, bw = 1)."""
    return p.a * x[0] + p.b * u[0] + p.bw * w[0]
