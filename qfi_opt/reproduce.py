"""Reproduce the paper's figures and numbers (sec. 5) from its stated models and weights.

Every "computed" value below is derived from the models in ``models/`` and the weights the paper
states; the paper's printed values are quoted only to be compared with. Where they differ the
table says so and shows both; nothing is fitted to the paper's numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .arguments import checked, path, real
from .design import Design, design
from .disturbances import Constant, crosswind
from .figures import plot_responses
from .output import atomic_dir, write_json
from .simulate import Trajectory, simulate
from .symbolic import load_model

__all__ = ["PAPER", "Row", "reproduce", "reproduction_table"]

Array = NDArray[np.float64]

#: The values the paper prints (sec. 5), quoted for comparison only.
PAPER: dict[str, Any] = {
    "5.1 K": -1.2808,  # sec. 5.1
    "5.1 P": 0.3202,  # sec. 5.1
    "5.1 Kw": -0.25,  # sec. 5.1
    "5.1 L": 0.25,  # sec. 5.1 (a choice: "not aggressive")
    "5.1 w text": 5.0,  # sec. 5.1 text: w(t) = 5
    "5.1 w caption": 0.5,  # Fig. 2 caption: w(t) = 0.5
    "5.2 K": [[-0.0186, 0.4751], [0.2397, -0.5067]],  # sec. 5.2
    "5.2 L": [[0.5000, 0.1667]],  # sec. 5.2 (a choice)
    "5.2 Kw": [[-0.9000], [-0.6231]],  # sec. 5.2
    "5.2 v": 30.0,  # sec. 5.2, m/s
    "5.2 v_w": 10.0,  # sec. 5.2, wind speed m/s
    "5.2 LQR sideslip": 7.0,  # sec. 5.2: "greater than 7 degrees sometime"
    "5.2 QFI sideslip": 2.0,  # sec. 5.2: "stays in the interval [-2, 2] degrees"
}

#: A printed value with 4 decimals matches when the computed one rounds to it.
PRINT_TOL = 0.5e-4 + 1e-12


@dataclass(frozen=True)
class Row:
    """One number or claim of the paper beside what the stated model gives here."""

    id: str
    quantity: str
    source: str
    paper: Any
    computed: Any
    verdict: str
    note: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _num(x: Any) -> Any:
    arr = np.asarray(x, dtype=float)
    return float(arr.reshape(-1)[0]) if arr.size == 1 else arr.round(6).tolist()


def _match(computed: Any, paper: Any) -> tuple[bool, float]:
    diff = float(np.max(np.abs(np.asarray(computed, dtype=float) - np.asarray(paper, dtype=float))))
    return diff <= PRINT_TOL, diff


def _peak_deg(tr: Trajectory) -> float:
    return float(np.degrees(np.max(np.abs(tr.x[:, 0]))))


@dataclass(frozen=True)
class _Runs:
    d51: Design
    fig2: list[tuple[float, Trajectory, Trajectory]]
    fig3: tuple[Trajectory, Trajectory]
    d52: Design
    fig5: tuple[Trajectory, Trajectory]


def _simulate_all(dt: float) -> _Runs:
    d51 = design(load_model("scalar_input").linearize())
    fig2 = []
    for w in (PAPER["5.1 w text"], PAPER["5.1 w caption"]):
        q = simulate(d51, x0=[3.0], w=Constant(np.array([w])), t_final=20.0, dt=dt)
        b = simulate(
            d51, x0=[3.0], w=Constant(np.array([w])), t_final=20.0, dt=dt, compensate=False
        )
        fig2.append((w, q, b))
    fig3 = (
        simulate(d51, x0=[3.0], w=0.0, t_final=20.0, dt=dt),
        simulate(d51, x0=[3.0], w=0.0, t_final=20.0, dt=dt, compensate=False),
    )
    plant = load_model("four_wheel_steering", v=PAPER["5.2 v"]).linearize()
    d52 = design(plant, L=PAPER["5.2 L"])  # stated weights Q = I, R = 2I; the paper's L
    wind = crosswind(plant, PAPER["5.2 v_w"])
    fig5 = (
        simulate(d52, x0=[0.0, 0.0], w=wind, t_final=10.0, dt=dt),
        simulate(d52, x0=[0.0, 0.0], w=wind, t_final=10.0, dt=dt, compensate=False),
    )
    return _Runs(d51, fig2, fig3, d52, fig5)


def _rows_51_gains(d: Design) -> list[Row]:
    """Sec. 5.1: K, P and Kw against the printed values; L (a choice) makes -L Bw Hurwitz."""
    assert d.P is not None
    rows: list[Row] = []
    for key, val, what in (
        ("5.1 K", d.K, "LQR gain K (Q = R = 1)"),
        ("5.1 P", d.P, "Riccati solution P"),
        ("5.1 Kw", d.Kw, "compensation gain Kw (B Kw + Bw = 0)"),
    ):
        ok, diff = _match(val, PAPER[key])
        rows.append(
            Row(
                key,
                what,
                "sec. 5.1",
                PAPER[key],
                _num(val),
                "matches" if ok else "differs",
                f"max |difference| {diff:.2g}",
            )
        )
    obs = float(-(d.L @ d.plant.Bw)[0, 0])
    rows.append(
        Row(
            "5.1 L",
            "observer gain L (a choice); -L Bw Hurwitz",
            "sec. 5.1",
            PAPER["5.1 L"],
            {"L": _num(d.L), "-L Bw": obs},
            "holds" if obs < 0 else "fails",
        )
    )
    return rows


def _rows_51_figures(r: _Runs) -> list[Row]:
    """Figs. 2 and 3: a constant w offsets LQR but not QFI; with w = 0 both laws agree."""
    d = r.d51
    rows: list[Row] = []
    for w, q, b in r.fig2:
        offset = float(b.x[-1, 0])
        closed = float(-(w * d.plant.Bw[0, 0]) / (d.plant.A + d.plant.B @ d.K)[0, 0])
        rows.append(
            Row(
                f"fig2 w={w:g}",
                f"w = {w:g}: LQR ultimately offset, QFI drives x to 0",
                "sec. 5.1, Fig. 2",
                "LQR bounded away from 0, QFI -> 0",
                {
                    "LQR x(20)": offset,
                    "LQR offset, closed form -w/(a + bK)": closed,
                    "QFI x(20)": float(q.x[-1, 0]),
                },
                "holds" if abs(q.x[-1, 0]) < 0.05 * abs(offset) else "fails",
                f"offset is {abs(offset) / 3.0:.0%} of x(0) = 3"
                + (" (text: w = 5)" if w == PAPER["5.1 w text"] else " (Fig. 2 caption: w = 0.5)"),
            )
        )
    q3, b3 = r.fig3
    gap = float(np.max(np.abs(q3.x - b3.x)))
    rows.append(
        Row(
            "fig3",
            "w = 0: the two laws give the same response",
            "sec. 5.1, Fig. 3",
            "identical",
            {"max |x_QFI - x_LQR|": gap},
            "holds" if gap < 1e-8 else "fails",
        )
    )
    return rows


def _row_52_K(d: Design) -> Row:
    """Sec. 5.2's printed K against the LQR gain, in both sign conventions."""
    p = d.plant
    Kp = np.asarray(PAPER["5.2 K"])
    ok, diff = _match(d.K, Kp)
    _, diff_neg = _match(-d.K, Kp)
    eig_plus = np.linalg.eigvals(p.A + p.B @ Kp).real.max()
    return Row(
        "5.2 K",
        "LQR gain K (Q = I, R = 2I, v = 30 m/s)",
        "sec. 5.2",
        Kp.tolist(),
        _num(d.K),
        "matches" if ok else "differs",
        f"max |difference| {diff:.3g} in u = Kx, {diff_neg:.3g} against -K (u = -Kx); the printed K "
        f"gives max Re eig(A + B K) = {eig_plus:.3g} in the paper's own convention u = Kx",
    )


def _rows_52_L_Kw(d: Design) -> list[Row]:
    """Sec. 5.2's L (-L Bw Hurwitz) and its printed Kw against B Kw + Bw = 0."""
    p = d.plant
    Lp = np.asarray(PAPER["5.2 L"])
    obs = float(-(Lp @ p.Bw)[0, 0])
    Kwp = np.asarray(PAPER["5.2 Kw"])
    ok, _ = _match(d.Kw, Kwp)
    resid = (p.B @ Kwp + p.Bw).ravel()
    return [
        Row(
            "5.2 L",
            "observer gain L (a choice); -L Bw Hurwitz",
            "sec. 5.2",
            Lp.tolist(),
            {"-L Bw": obs},
            "holds" if obs < 0 else "fails",
        ),
        Row(
            "5.2 Kw",
            "compensation gain Kw with B Kw + Bw = 0",
            "sec. 5.2",
            Kwp.tolist(),
            _num(d.Kw),
            "matches" if ok else "differs",
            f"the printed Kw is {float(np.mean(Kwp / d.Kw)):.4g} times the computed one; with it "
            f"B Kw + Bw = {np.round(resid, 4).tolist()} (Bw = {p.Bw.ravel().tolist()})",
        ),
    ]


def _asymmetry(B: Array, Kp: Array, r: float) -> tuple[float, float]:
    """|P12 - P21| of P = r B^-T Kp (symmetric for an LQR gain with R = rI), and the most the
    printed 4-digit rounding of Kp can move it."""
    Binv_T = np.linalg.inv(B.T)
    Pimp = r * Binv_T @ Kp  # u = -Kp x with Kp = R^-1 B'P
    # P12 - P21 is linear in K: its largest change when K moves within the printed rounding
    coeff = r * (np.outer(Binv_T[0], [0.0, 1.0]) - np.outer(Binv_T[1], [1.0, 0.0]))
    return float(abs(Pimp[0, 1] - Pimp[1, 0])), float(np.abs(coeff).sum() * 0.5e-4)


def _row_52_v60(d: Design) -> Row:
    """Analysis: the printed K and Kw against the same model and weights at v = 60 m/s (a check
    of a hypothesis, no fit)."""
    Kp, Kwp = np.asarray(PAPER["5.2 K"]), np.asarray(PAPER["5.2 Kw"])
    plant60 = load_model("four_wheel_steering", v=60.0).linearize()
    d60 = design(plant60, L=PAPER["5.2 L"])
    okK, dK = _match(-d60.K, Kp)
    okW, dW = _match(d60.Kw, Kwp)
    Rr = float(d.R[0, 0]) if d.R is not None else 2.0
    asym = {v: _asymmetry(pl.B, Kp, Rr) for v, pl in ((30.0, d.plant), (60.0, plant60))}
    return Row(
        "5.2 v=60",
        "the printed K (as u = -Kx) and Kw computed at v = 60 m/s instead of 30",
        "analysis",
        {"K": Kp.tolist(), "Kw": Kwp.tolist()},
        {"-K(60)": _num(-d60.K), "Kw(60)": _num(d60.Kw)},
        "matches" if okK and okW else "differs",
        f"max |difference| K {dK:.2g}, Kw {dW:.2g}. An LQR gain with R = rI has B'P = r K_lqr, so "
        f"P = r B^-T K must be symmetric: |P12 - P21| = {asym[30.0][0]:.3g} at v = 30 (the 4-digit "
        f"rounding of K moves it by at most {asym[30.0][1]:.2g}) and {asym[60.0][0]:.2g} at v = 60 "
        f"(rounding: up to {asym[60.0][1]:.2g})",
    )


def _rows_52_sideslip(r: _Runs) -> list[Row]:
    """Fig. 5: the peak sideslip of LQR and QFI in the stated crosswind, and their ratio."""
    q5, b5 = r.fig5
    lqr_peak, qfi_peak = _peak_deg(b5), _peak_deg(q5)
    scale_needed = PAPER["5.2 LQR sideslip"] / lqr_peak
    ratio = qfi_peak / lqr_peak
    return [
        Row(
            "5.2 LQR sideslip",
            "peak |sideslip| with LQR, v_w = 10 m/s (deg)",
            "sec. 5.2, Fig. 5",
            f"> {PAPER['5.2 LQR sideslip']:g}",
            lqr_peak,
            "holds" if lqr_peak > PAPER["5.2 LQR sideslip"] else "not reproduced",
            f"w = F_w/(m v) = {float(r.fig5[0].w[0, 0]):.3g} with Ac = 0.001 m^2; a {scale_needed:.3g} times "
            f"larger crosswind force would be needed for 7 deg",
        ),
        Row(
            "5.2 QFI sideslip",
            "peak |sideslip| with QFI (deg)",
            "sec. 5.2, Fig. 5",
            f"within +-{PAPER['5.2 QFI sideslip']:g}",
            qfi_peak,
            "holds" if qfi_peak <= PAPER["5.2 QFI sideslip"] else "fails",
            "holds only because the stated wind is tiny",
        ),
        Row(
            "5.2 contrast",
            "QFI peak when the wind is scaled so that LQR peaks at 7 deg (the model is linear)",
            "sec. 5.2, Fig. 5",
            f"within +-{PAPER['5.2 QFI sideslip']:g}",
            7.0 * ratio,
            "holds" if 7.0 * ratio <= PAPER["5.2 QFI sideslip"] else "not reproduced",
            f"QFI/LQR peak ratio {ratio:.3g} with the paper's L; +-2 deg would need <= {2 / 7:.3g}",
        ),
    ]


def _rows(r: _Runs) -> list[Row]:
    """Every row of the table, in the paper's order."""
    return [
        *_rows_51_gains(r.d51),
        *_rows_51_figures(r),
        _row_52_K(r.d52),
        *_rows_52_L_Kw(r.d52),
        _row_52_v60(r.d52),
        *_rows_52_sideslip(r),
    ]


def reproduction_table(dt: float = 0.01) -> list[Row]:
    """The table of the paper's numbers and claims against the stated models (no files)."""
    return _rows(_simulate_all(dt))


def _text(v: Any) -> str:
    """A table cell's value as text: numbers to 6 significant digits, a matrix as
    [[a, b], [c, d]], named values as "name = value; ..." (never a Python repr)."""
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, float | int):
        return f"{v:.6g}"
    if isinstance(v, dict):
        return "; ".join(f"{k} = {_text(x)}" for k, x in v.items())
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_text(x) for x in v) + "]"
    return str(v)


def _markdown(rows: list[Row]) -> str:
    def cell(v: Any) -> str:
        return _text(v).replace("|", "\\|")

    lines = [
        "# The paper's numbers against its stated models",
        "",
        "Computed by `qfi-opt reproduce` from the models in `models/` and the weights the paper",
        "states; nothing is fitted to the printed values.",
        "",
        "| id | quantity | source | paper | computed here | verdict | note |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            "| "
            + " | ".join(
                cell(x)
                for x in (r.id, r.quantity, r.source, r.paper, r.computed, r.verdict, r.note)
            )
            + " |"
        )
    return "\n".join(lines) + "\n"


@checked(out=path, dt=real)
def reproduce(out: str | Path, *, dt: float = 0.01, force: bool = False) -> list[Row]:
    """Write Figs. 2, 3 and 5 (PNG) and the table (``table.json``, ``table.md``) to ``out``."""
    with atomic_dir(out, force=force) as tmp:
        runs = _simulate_all(dt)
        rows = _rows(runs)
        plot_responses(
            [(q, b) for _, q, b in runs.fig2],
            tmp / "fig2.png",
            titles=[
                f"w = {w:g} ({'text' if w == PAPER['5.1 w text'] else 'caption'})"
                for w, _, _ in runs.fig2
            ],
            suptitle="Fig. 2: x(0) = 3, constant w; solid QFI, dashed LQR",
        )
        plot_responses(
            [runs.fig3],
            tmp / "fig3.png",
            titles=["w = 0"],
            suptitle="Fig. 3: x(0) = 3, w = 0; solid QFI, dashed LQR",
        )
        plot_responses(
            [runs.fig5],
            tmp / "fig5.png",
            titles=["v = 30 m/s, v_w = 10 m/s, x(0) = 0"],
            inputs=False,
            baseline_style="-.",
            suptitle="Fig. 5: 4WS in a crosswind; solid QFI, dash-dotted LQR",
        )
        write_json(tmp / "table.json", {"rows": [r.as_dict() for r in rows], "dt": dt})
        (tmp / "table.md").write_text(_markdown(rows), encoding="utf-8")
    return rows
