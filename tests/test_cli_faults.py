"""Faults around a command (issue 9): numbers at the edge, requests too large for the machine,
closed pipes, a full disk, and signals at random moments. Each ends as one line on stderr, never
a traceback or a warning, and leaves the working folder as it was or with the complete output."""

from __future__ import annotations

import json
import random
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from qfi_opt import resources
from qfi_opt.cli import main

USAGE = 2
#: a fixed memory limit, so that the refusals do not depend on the machine running the tests
LIMIT = "8G"


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and "Warning" not in err and "WARNING" not in err, err
    return lines[0]


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own errors
        code = int(exc.code or 0)
    return code, capsys.readouterr().err


# --- numbers at the edge --------------------------------------------------------------------------
FILES = {
    "big.json": json.dumps({"A": [[1e308, 1], [0, 1e308]], "B": [[0], [1]], "Bw": [[0], [1]]}),
    "deep.json": '{"A": ' + "[" * 5000 + "]" * 5000 + "}",
    "huge_int.json": '{"A": [[1' + "0" * 400 + ']], "B": [[4]], "Bw": [[1]]}',
}
EDGE = [
    (["design", "big.json"], "beyond what double precision handles"),
    (["design", "deep.json"], "nested too deeply"),
    (["design", "huge_int.json"], "A has an entry too large for a float64"),
    (["design", "four_wheel_steering", "--set", "v=1e300"], "--set v: 1e+300 is too large"),
    (
        [
            "report",
            "four_wheel_steering",
            "--speeds",
            "5:60:2",
            "--alpha",
            "1e160",
            "--t-final",
            "1",
            "--dt",
            "0.05",
            "--out",
            "new",
        ],
        "--alpha: 1e+160 is too large to compute with",
    ),
    (
        [
            "simulate",
            "four_wheel_steering",
            "--disturbance",
            "ramp:slope=1e308",
            "--t-final",
            "1",
            "--out",
            "new",
        ],
        "1e+308 is too large to compute with",
    ),
    (["sweep", "four_wheel_steering", "--speeds", "5:inf:4", "--out", "new"], "finite START"),
]


@pytest.mark.parametrize(("argv", "match"), EDGE, ids=[" ".join(a[:3]) for a, _ in EDGE])
def test_numbers_at_the_edge_are_one_line(tmp_path, monkeypatch, capsys, argv, match):
    for name, text in FILES.items():
        (tmp_path / name).write_text(text, encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    code, err = _run(argv, capsys)
    assert code == USAGE
    line = _one_line(err)
    assert line.startswith("qfi-opt: error: ") and match in line, line
    assert not (tmp_path / "new").exists()


# --- requests too large ---------------------------------------------------------------------------
def _plant_file(path: Path, n: int) -> None:
    rng = np.random.default_rng(0)
    B = rng.standard_normal((n, 1))
    A = rng.standard_normal((n, n)) - 2 * n * np.eye(n)
    path.write_text(json.dumps({"A": A.tolist(), "B": B.tolist(), "Bw": B.tolist()}))


HUGE = [
    (["sweep", "four_wheel_steering", "--speeds=5:60:1000000000", "--out", "new"],
     "--speeds 5:60:1000000000 (1000000000 speeds) needs about 65.5 TB of memory, more than the "
     "8.59 GB available; ask for at most 131072 speeds"),
    (["simulate", "four_wheel_steering", "--disturbance", "constant:1", "--t-final", "1e7",
      "--dt", "1", "--out", "new"],
     "a simulation of 1e+07 samples (--t-final 1e+07 / --dt 1) needs about"),
    (["report", "four_wheel_steering", "--speeds", "5:60:3", "--alpha", "0.1", "--t-final",
      "1e6", "--out", "new"],
     "a simulation of 1e+08 samples (--t-final 1e+06 / --dt 0.01) at 6 speeds needs about"),
    (["simulate", "scalar_input", "--disturbance", "constant:1", "--t-final", "1e9",
      "--dt-controller", "0.1", "--out", "new"],
     "a simulation of 1e+11 samples (--t-final 1e+09, 10 steps per --dt-controller 0.1) needs"),
    (["simulate", "scalar_input", "--disturbance", "samples:/dev/zero", "--t-final", "1",
      "--out", "new"],
     "--disturbance samples:/dev/zero: /dev/zero is not a regular file"),
    (["certify", "p200.json", "--alpha", "1"],
     "certifying a 200-state plant (an LMI in its 200 x 200 matrix P) needs about 3.68 TB"),
]  # fmt: skip


@pytest.mark.parametrize(("argv", "message"), HUGE, ids=[" ".join(a[:2]) for a, _ in HUGE])
def test_a_request_too_large_is_refused_before_work(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.setenv(resources.ENV_LIMIT, LIMIT)
    monkeypatch.chdir(tmp_path)
    if "p200.json" in argv:
        _plant_file(tmp_path / "p200.json", 200)
    started = time.process_time()
    code, err = _run(argv, capsys)
    assert code == USAGE
    assert _one_line(err).startswith("qfi-opt: error: " + message), err
    assert time.process_time() - started < 60  # a bound against running the request, not a timing
    assert sorted(p.name for p in tmp_path.iterdir()) == (
        ["p200.json"] if "p200.json" in argv else []
    )


def test_the_figures_are_computed():
    """The figures of the messages above, from the estimates (65.5 TB = 1e9 speeds x 64 KiB)."""
    assert resources.format_bytes(resources.sweep_bytes(1e9)) == "65.5 TB"
    assert resources.format_bytes(resources.state_lmi_bytes(200)) == "3.68 TB"  # 2300 x 200^4
    assert resources._parse_size(LIMIT) == 8 * 2**30


def test_what_fits_still_runs_and_the_limit_is_the_users(tmp_path, monkeypatch, capsys):
    argv = ["simulate", "scalar_input", "--disturbance", "constant:1", "--t-final", "1",
            "--out", str(tmp_path / "s")]  # fmt: skip
    monkeypatch.setenv(resources.ENV_LIMIT, "1K")
    code, err = _run(argv, capsys)
    assert code == USAGE
    need = resources.simulation_bytes(1001, 1 + 1 + 1 + 3, 2)  # t, x, u, w, w_hat, e; 2 laws
    assert (
        f"needs about {resources.format_bytes(need)} of memory, more than the 1.02 kB available"
        in _one_line(err)
    )
    monkeypatch.setenv(resources.ENV_LIMIT, LIMIT)
    assert _run(argv, capsys)[0] == 0
    assert (tmp_path / "s" / "trajectory.csv").is_file()
    monkeypatch.setenv(resources.ENV_LIMIT, "lots")
    code, err = _run([*argv[:-1], str(tmp_path / "t")], capsys)
    assert code == USAGE
    assert "QFI_OPT_MEMORY_LIMIT='lots' is not a memory size" in _one_line(err)


# --- pipes and disks ------------------------------------------------------------------------------
COMMAND = [sys.executable, "-m", "qfi_opt", "design", "four_wheel_steering", "--json"]


@pytest.mark.parametrize("reader", ["head -1", "true"])
def test_a_closed_pipe_is_one_line(tmp_path, reader):
    cmd = (
        " ".join(COMMAND) + f" 2>{tmp_path / 'err'} | {reader} >/dev/null; echo ${{PIPESTATUS[0]}}"
    )
    done = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=600)
    err = (tmp_path / "err").read_text()
    status = int(done.stdout.strip())
    if status == 0:  # the reader took everything before it closed (true may be that slow)
        assert err == ""
        return
    assert status == USAGE
    assert _one_line(err) == (
        "qfi-opt: error: the output of design was cut off: the pipe it wrote to closed"
    )


def test_a_full_disk_is_one_line():
    with open("/dev/full", "w") as full:
        done = subprocess.run(COMMAND, stdout=full, stderr=subprocess.PIPE, text=True, timeout=600)
    assert done.returncode == USAGE
    assert _one_line(done.stderr) == (
        "qfi-opt: error: No space left on device: the output; design stopped, nothing was written"
    )


def _small_files() -> None:
    """In the child: files larger than 2000 bytes cannot be written (EFBIG instead of SIGXFSZ)."""
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (2000, 2000))


def test_a_failed_write_of_an_output_file_is_one_line_and_leaves_nothing(tmp_path):
    (tmp_path / "mine.txt").write_text("mine")
    argv = [sys.executable, "-m", "qfi_opt", "simulate", "scalar_input", "--disturbance",
            "constant:1", "--t-final", "1", "--out", "out"]  # fmt: skip
    done = subprocess.run(
        argv, cwd=tmp_path, capture_output=True, text=True, timeout=600, preexec_fn=_small_files
    )
    assert done.returncode == USAGE, done.stderr
    line = _one_line(done.stderr)
    assert line.startswith("qfi-opt: error: File too large: "), line
    assert line.endswith("; simulate stopped, nothing was written"), line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.txt"]


# --- signals at random moments --------------------------------------------------------------------
RUNS = {
    "simulate": ["simulate", "four_wheel_steering", "--disturbance", "ramp:slope=0.1",
                 "--t-final", "2", "--out", "out"],
    "sweep": ["sweep", "four_wheel_steering", "--speeds", "5:60:4", "--out", "out"],
    "report": ["report", "four_wheel_steering", "--speeds", "5:60:2", "--alpha", "0.1",
               "--t-final", "1", "--dt", "0.05", "--out", "out"],
}  # fmt: skip
COMPLETE = {
    "simulate": ["trajectory.csv", "trajectory.json", "trajectory.png"],
    "sweep": ["bounds.png", "gains.png", "sweep.csv", "sweep.json"],
    "report": ["certificate.json", "figures", "report.html"],
}
CASES = [(cmd, sig) for cmd in RUNS for sig in (signal.SIGINT, signal.SIGTERM)]


@pytest.mark.parametrize(("command", "signum"), CASES, ids=[f"{c}-{s.name}" for c, s in CASES])
def test_a_signal_at_a_random_moment(tmp_path, command, signum):
    """After the signal the folder holds what it held before (a file of the user's) or that and
    the complete output; an interrupted run says so in one line and exits 128 + signal."""
    (tmp_path / "mine.txt").write_text("mine")
    rng = random.Random(f"{command}-{signum}")
    proc = subprocess.Popen(
        [sys.executable, "-m", "qfi_opt", *RUNS[command]],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    claim, deadline = tmp_path / ".out.qfi-claim", time.monotonic() + 30
    while not claim.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)  # the run has started (claimed its --out)
    time.sleep(rng.uniform(0.0, 3.0))
    if proc.poll() is None:
        proc.send_signal(signum)
    out, err = proc.communicate(timeout=600)
    listing = sorted(p.name for p in tmp_path.iterdir())
    if proc.returncode in (0, 1):  # it finished first
        assert listing == ["mine.txt", "out"]
        assert sorted(p.name for p in (tmp_path / "out").iterdir()) == COMPLETE[command]
        return
    assert proc.returncode == 128 + signum, (out, err)
    line = _one_line(err)
    assert line.startswith(f"qfi-opt: interrupted by {signum.name} during {command}; "), line
    if line.endswith("nothing was written"):
        assert listing == ["mine.txt"]
    else:
        assert line.endswith("out is complete")
        assert sorted(p.name for p in (tmp_path / "out").iterdir()) == COMPLETE[command]
