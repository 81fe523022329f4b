"""Shared tools of the direction-wise L1 bound's tests."""

from __future__ import annotations

import importlib
from typing import Any

import numpy as np

from qfi_opt import direction_bound as db
from qfi_opt.verify import Enclosure

cm = importlib.import_module("qfi_opt.certify")


def steps(
    A: Any, G: Any, C: Any, rad: float = 0.0, max_steps: int = cm.L1_MAX_STEPS, Q: Any = None
) -> db.Steps:
    """The step enclosures of C exp(A s) G for A +- rad (entrywise), with A's decay proven (as
    certify does), at the horizon where M e^{beta T} = 1e-4."""
    Ae = Enclosure(np.asarray(A, float)[None], np.full((1, *np.shape(A)), rad))
    dec = cm.verify_decay(Ae, cm.decay_bounds(Ae).P)
    assert dec.verified[0]
    T = float(np.log(1e4 * dec.M[0]) / abs(dec.beta[0]))
    st = db.step_enclosures(
        Ae, np.asarray(C, float), np.asarray(G, float), float(dec.M[0]), float(dec.beta[0]),
        dec.P[0], T, steps=cm.L1_STEPS, max_steps=max_steps, Q=Q,
    )  # fmt: skip
    assert st is not None
    return st
