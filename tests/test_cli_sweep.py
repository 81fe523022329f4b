"""The ``sweep`` subcommand of the command line (qfi_opt.cli): gains and bounds per speed in CSV and
JSON, plots of both against speed, a progress bar on long sweeps, and its failure paths."""

from __future__ import annotations

import csv
import fcntl
import json
import math
import os
import re
import struct
import subprocess
import sys
import termios
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from qfi_opt import load_model, schedule
from qfi_opt.cli import main

#: exit status of every user mistake (qfi_opt.cli.EXIT_USAGE); 1 is "ran, but not certified".
USAGE = 2
NOT_CERTIFIED = 1
#: The CSV holds %.17g numbers, which round-trip float64 exactly; the schedule is recomputed here,
#: so this only allows for a (not observed) difference between two runs of the same computation.
CSV_RTOL = 1e-12
#: The sweep of the brief: 12 speeds 5..60 m/s, alpha = 0.1.
SPEEDS = "5:60:12"
GRID = np.linspace(5.0, 60.0, 12)
ALPHA = 0.1
#: Columns of sweep.csv for the 4WS (m = n = 2, nw = 1): v, K, Kw, L row by row, then the bounds.
HEADER = [
    "v",
    "K11",
    "K12",
    "K21",
    "K22",
    "Kw11",
    "Kw21",
    "L11",
    "L12",
    "M",
    "beta",
    "M0",
    "beta0",
    "error_gain",
    "state_gain",
    "error_bound",
    "state_bound",
    "verified",
]
#: A plot is "non-trivial" when it is a real image with visible content (pixel spread).
MIN_PIXELS, MIN_PIXEL_STD = 200, 0.02


def _sweep(out: Path, *extra: str, model: str = "four_wheel_steering", speeds: str = SPEEDS):
    return main(["sweep", model, "--speeds", speeds, *extra, "--out", str(out)])


def _one_error_line(err: str, match: str) -> None:
    assert err.endswith("\n")
    assert err.count("\n") == 1, err
    assert err.startswith("qfi-opt: error: ")
    assert match in err, err


def _read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    with path.open(encoding="utf-8", newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def _check_png(path: Path) -> np.ndarray:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and min(img.shape[:2]) >= MIN_PIXELS
    assert float(img[..., :3].std()) > MIN_PIXEL_STD  # not a blank canvas
    return img


@pytest.fixture(scope="module")
def reference():
    return schedule(load_model("four_wheel_steering"), "v", GRID, alpha=ALPHA)


def test_sweep_writes_csv_json_and_plots(tmp_path, capsys, reference):
    out = tmp_path / "sweep"
    assert _sweep(out, "--alpha", str(ALPHA)) == 0
    cap = capsys.readouterr()
    assert "four_wheel_steering: 12 speeds, certified over [5, 60]" in cap.out
    assert f"wrote {out}/sweep.csv, sweep.json, gains.png, bounds.png" in cap.out
    assert cap.err == ""  # no progress bar: 12 speeds and stderr is not a terminal
    assert sorted(p.name for p in out.iterdir()) == [
        "bounds.png",
        "gains.png",
        "sweep.csv",
        "sweep.json",
    ]

    header, rows = _read_csv(out / "sweep.csv")
    assert header == HEADER
    assert len(rows) == 12
    s = reference
    for k, row in enumerate(rows):
        assert len(row) == len(HEADER)
        vals = [float(x) for x in row[:-1]]
        assert vals[0] == GRID[k]
        expect = [
            *s.K[k].ravel(),
            *s.Kw[k].ravel(),
            *s.L[k].ravel(),
            s.M[k],
            s.beta[k],
            s.points.closed_loop.M[k],
            s.points.closed_loop.beta[k],
            s.error_gain[k],
            s.state_gain[k],
            s.error_bound[k],
            s.state_bound[k],
        ]
        np.testing.assert_allclose(vals[1:], expect, rtol=CSV_RTOL, atol=0)
        assert row[-1] == "true"
        # error_bound = alpha M / |beta| (Theorem 1), from the file's own columns
        M, beta, eb = vals[9], vals[10], vals[15]
        assert eb == pytest.approx(ALPHA * M / abs(beta), rel=1e-12)

    data = json.loads((out / "sweep.json").read_text(encoding="utf-8"))
    assert data["model"] == "four_wheel_steering"
    assert data["parameter"] == "v" and data["alpha"] == ALPHA
    assert data["certified"] is True and data["why_not"] == ""
    assert [r["v"] for r in data["speeds"]] == GRID.tolist()
    assert all(r["verified"] for r in data["speeds"])
    np.testing.assert_allclose(
        [r["error_bound"] for r in data["speeds"]], s.error_bound, rtol=CSV_RTOL
    )
    np.testing.assert_allclose(data["speeds"][5]["K"], s.K[5], rtol=CSV_RTOL)
    assert len(data["intervals"]) == 11
    assert all(c["verified"] for c in data["intervals"])
    assert [c["lo"] for c in data["intervals"]] == GRID[:-1].tolist()
    assert data["interval_error_gain"] == pytest.approx(s.interval_error_gain, rel=CSV_RTOL)
    assert data["time_varying"]["verified"] is True

    gains = _check_png(out / "gains.png")
    bounds = _check_png(out / "bounds.png")
    assert gains.shape != bounds.shape or not np.array_equal(gains, bounds)


def test_sweep_that_is_not_certified_says_so(tmp_path, capsys, dip_model_file):
    model = dip_model_file
    out = tmp_path / "sweep"
    assert _sweep(out, model=str(model), speeds="1:5:2") == NOT_CERTIFIED
    cap = capsys.readouterr()
    assert "dip: 2 speeds, NOT certified: [1, 5]: no Lyapunov matrix proves A + B K Hurwitz" in (
        cap.out
    )
    data = json.loads((out / "sweep.json").read_text(encoding="utf-8"))
    assert data["certified"] is False
    assert "[1, 5]" in data["why_not"]
    assert data["intervals"][0]["verified"] is False
    assert data["intervals"][0]["error_gain"] == "inf"
    assert data["interval_error_gain"] == "inf"
    assert data["time_varying"]["verified"] is False
    # the grid points themselves are fine: only the interval between them fails
    header, rows = _read_csv(out / "sweep.csv")
    assert header[:4] == ["v", "K11", "Kw11", "L11"]  # n = m = nw = 1
    assert [r[-1] for r in rows] == ["true", "true"]
    assert math.isnan(float(rows[0][header.index("error_bound")]))  # no --alpha: per unit alpha
    assert float(rows[0][header.index("error_gain")]) > 0


@pytest.mark.parametrize(
    ("speeds", "match"),
    [
        ("5:60", "--speeds expects START:STOP:N"),
        ("5:60:12:3", "--speeds expects START:STOP:N"),
        ("a:60:12", "--speeds expects START:STOP:N"),
        ("5:60:x", "--speeds expects START:STOP:N"),
        ("5:60:2.5", "--speeds expects START:STOP:N"),
        ("60:5:12", "--speeds needs STOP > START and N >= 2"),
        ("5:60:1", "--speeds needs STOP > START and N >= 2"),
        ("0:60:12", "parameter v = 0 m/s"),
    ],
)
def test_bad_speeds(tmp_path, capsys, speeds, match):
    out = tmp_path / "sweep"
    assert _sweep(out, speeds=speeds) == USAGE
    cap = capsys.readouterr()
    _one_error_line(cap.err, match)
    assert cap.out == ""
    assert not out.exists()


def test_unknown_parameter(tmp_path, capsys):
    assert _sweep(tmp_path / "sweep", "--parameter", "speed") == USAGE
    _one_error_line(capsys.readouterr().err, "has no parameter 'speed'")


def test_existing_out_needs_force(tmp_path, capsys):
    out = tmp_path / "sweep"
    out.mkdir()
    (out / "keep.txt").write_text("old")
    assert _sweep(out) == USAGE
    cap = capsys.readouterr()
    _one_error_line(cap.err, f"output folder {out} already exists; pass --force to replace it")
    assert [p.name for p in out.iterdir()] == ["keep.txt"]  # untouched
    assert _sweep(out, "--force", speeds="5:60:3") == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "bounds.png",
        "gains.png",
        "sweep.csv",
        "sweep.json",
    ]


def _on_a_terminal(tmp_path: Path, *extra: str) -> str:
    """Run a sweep in a subprocess whose stderr is a terminal (a pty); what it showed there."""
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))  # 120 columns
    argv = [sys.executable, "-m", "qfi_opt", "sweep", "four_wheel_steering", "--speeds",
            "5:60:3", *extra, "--out", str(tmp_path / f"s{len(extra)}")]  # fmt: skip
    try:
        done = subprocess.run(argv, stderr=slave, stdout=subprocess.PIPE, timeout=600)
    finally:
        os.close(slave)
    assert done.returncode == 0
    shown = b""
    while True:
        try:
            chunk = os.read(master, 65536)
        except OSError:  # EIO: the terminal's other side is closed and drained
            break
        if not chunk:
            break
        shown += chunk
    os.close(master)
    return shown.decode(errors="replace")


def test_progress_bar_only_on_a_terminal(tmp_path, capsys):
    """A tqdm bar with the rate and the time left on a terminal; nothing on a pipe or with
    --quiet (issue 12)."""
    out = tmp_path / "sweep"
    assert _sweep(out, "--alpha", str(ALPHA), speeds="5:60:3") == 0
    cap = capsys.readouterr()
    assert "3 speeds, certified over [5, 60]" in cap.out
    assert cap.err == ""  # stderr is not a terminal here
    shown = _on_a_terminal(tmp_path)
    assert re.search(r"sweep: +100%\|", shown), shown
    assert re.search(r"100/100 \[\d\d:\d\d<\d\d:\d\d, +[\d.]+(%/s|s/%)", shown), shown
    assert _on_a_terminal(tmp_path, "--quiet") == ""


def test_sweep_simulate_writes_the_peaks_of_every_grid_speed(tmp_path, capsys):
    """--simulate: peaks.csv holds max_t ||x|| and max_t ||e|| of each grid speed's run from rest
    (the maxima of simulate_batch's keep="all" trajectories) and the envelope ratios (<= 1 for a
    certified schedule and a disturbance within alpha)."""
    spec, out = "crosswind:vw=10,gust=2,t0=1", tmp_path / "sw"
    rc = main(["sweep", "four_wheel_steering", "--speeds", SPEEDS, "--alpha", str(ALPHA),
               "--out", str(out), "--simulate", spec, "--t-final", "5"])  # fmt: skip
    assert rc == 0
    assert "peaks.csv" in capsys.readouterr().out
    with open(out / "peaks.csv", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    s = schedule(load_model("four_wheel_steering"), "v", GRID, alpha=ALPHA)
    from qfi_opt import simulate_batch

    tr = simulate_batch(s, v=GRID, x0=np.zeros(2), w=spec, t_final=5.0, dt=0.01)
    np.testing.assert_array_equal([float(r["v"]) for r in rows], GRID)
    got_x = np.array([float(r["peak_x"]) for r in rows])
    got_e = np.array([float(r["peak_e"]) for r in rows])
    np.testing.assert_allclose(got_x, np.linalg.norm(tr.x, axis=2).max(axis=1), rtol=1e-12)
    np.testing.assert_allclose(got_e, np.linalg.norm(tr.e, axis=2).max(axis=1), rtol=1e-12)
    ratios = np.array([float(r["error_ratio"]) for r in rows])
    assert np.all((ratios > 0) & (ratios <= 1.0))


def test_sweep_simulate_bad_spec_fails_before_the_sweep(tmp_path, capsys):
    out = tmp_path / "sw"
    rc = main(["sweep", "four_wheel_steering", "--speeds", SPEEDS, "--out", str(out),
               "--simulate", "crosswind:speed=3"])  # fmt: skip
    assert rc == USAGE and not out.exists()
    assert "does not take speed" in capsys.readouterr().err
