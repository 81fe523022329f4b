"""Figures (matplotlib, Agg): responses of the QFI law against the baseline LQR loop.

Plotting only: every number drawn comes from a Trajectory or a Certificate. Angles in rad and
rad/s are drawn in degrees and deg/s.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .simulate import Trajectory

__all__ = ["display_unit", "plot_error_envelope", "plot_responses"]

Array = NDArray[np.float64]


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def display_unit(unit: str) -> tuple[str, float]:
    """The unit a signal is drawn in and the factor from its model unit (rad -> deg)."""
    if unit == "rad":
        return "deg", float(np.degrees(1.0))
    if unit == "rad/s":
        return "deg/s", float(np.degrees(1.0))
    return ("" if unit == "1" else unit), 1.0


def _signals(traj: Trajectory, kind: str) -> list[tuple[str, str]]:
    model = traj.design.plant.model
    n = traj.x.shape[1] if kind == "x" else traj.u.shape[1]
    if model is not None:
        sigs = model.states if kind == "x" else model.inputs
        return [(s.name, s.unit) for s in sigs]
    return [(f"{kind}{i + 1}", "") for i in range(n)]


def plot_responses(
    runs: Sequence[tuple[Trajectory, Trajectory]],
    path: Path,
    *,
    titles: Sequence[str],
    inputs: bool = True,
    baseline_style: str = "--",
    suptitle: str = "",
) -> None:
    """One column per (QFI, baseline) pair: states (and inputs) against time.

    QFI is drawn solid, the baseline u = K x with ``baseline_style`` (the paper: dashed in
    Figs. 2-3, dash-dotted in Fig. 5).
    """
    plt = _pyplot()
    first = runs[0][0]
    rows = _signals(first, "x") + (_signals(first, "u") if inputs else [])
    ncol = len(runs)
    fig, axes = plt.subplots(
        len(rows), ncol, figsize=(4.6 * ncol, 2.3 * len(rows) + 0.6), sharex="col", squeeze=False
    )
    nx = first.x.shape[1]
    for j, (qfi, base) in enumerate(runs):
        for i, (name, unit) in enumerate(rows):
            ax = axes[i][j]
            shown, factor = display_unit(unit)
            get = (lambda tr, i=i: tr.x[:, i]) if i < nx else (lambda tr, i=i: tr.u[:, i - nx])
            ax.plot(
                qfi.t, factor * get(qfi), "-", color="C0", lw=1.6, label="QFI, u = Kx + Kw w_hat"
            )
            ax.plot(
                base.t, factor * get(base), baseline_style, color="C3", lw=1.4, label="LQR, u = Kx"
            )
            ax.set_ylabel(f"{name} [{shown}]" if shown else name)
            ax.grid(True, alpha=0.3)
            if i == 0:
                ax.set_title(titles[j], fontsize=10)
        axes[-1][j].set_xlabel("time [s]")
    axes[0][0].legend(loc="best", fontsize=8)
    if suptitle:
        fig.suptitle(suptitle, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_error_envelope(traj: Trajectory, envelope: Array, path: Path, *, title: str = "") -> None:
    """||e(t)|| simulated against the certified envelope of eq. (8)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 3.2))
    ax.plot(traj.t, np.linalg.norm(traj.e, axis=1), "-", color="C0", label="simulated ||e(t)||")
    ax.plot(traj.t, envelope, "--", color="k", label="certified envelope, eq. (8)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("||w_hat - w||")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
