"""The command line's contract for any arguments (issues 9 and 12): exit 0, 1 or 2 only, one line
on stderr with 2, never a traceback, no file outside --out; and --help and argument errors answer
without importing the heavy libraries (CasADi, cvxpy, SciPy, matplotlib, numpy)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from qfi_opt.cli import main

HEAVY = ("casadi", "cvxpy", "scipy", "matplotlib", "numpy", "clarabel", "jinja2", "tqdm")
PROBE = """
import sys
from qfi_opt.cli import main
try:
    main({argv!r})
except SystemExit:
    pass
print("heavy:" + ",".join(m for m in {heavy!r} if m in sys.modules))
"""


@pytest.mark.parametrize(
    "argv",
    [
        ["--help"],
        ["sweep", "--help"],
        ["sweep", "four_wheel_steering"],  # --speeds and --out missing
        ["certify", "scalar_input"],  # --alpha missing
        ["design", "scalar_input", "--K-method", "fast"],
        ["report", "m", "--speeds", "5:60:4", "--alpha", "x", "--out", "r"],
    ],
    ids=lambda a: " ".join(a),
)
def test_help_and_argument_errors_import_nothing_heavy(tmp_path, argv):
    done = subprocess.run(
        [sys.executable, "-c", PROBE.format(argv=argv, heavy=HEAVY)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "heavy:", done.stdout
    assert list(tmp_path.iterdir()) == []


# --- a fuzz test of the argument parsing ----------------------------------------------------------
#: cheap commands (no LMI over a grid, no long simulation); the fuzz mutates their arguments
COMMANDS = ["design", "certify", "simulate", "sweep", "report", "codegen", "reproduce"]
WORDS = [
    "scalar_input", "four_wheel_steering", "nope", "--alpha", "--speeds", "--set", "--out",
    "--force", "--t-final", "--dt", "--disturbance", "--json", "--sign", "--Q", "--R", "--x0",
    "--uncertain", "--splits", "--w-max", "--quiet", "--K-method", "--dt-controller", "=",
    "constant:1", "wind:3", "samples:/dev/null", "v=0", "a=nan", "a=1e400", "1", "-1", "0",
    "inf", "nan", "1e308", "5:60:2", "5:inf:4", "1:2", "diag:1", "1,0;0", "m=1:0", "", " ",
    "\x00", "é", "out", "..", "/",
]  # fmt: skip
#: a command whose claim is refused (an existing folder, a bad number, ...) must answer at once:
#: a fuzz example that would run a real design is cut short with this --t-final / --speeds
ARGS = st.lists(st.sampled_from(WORDS) | st.text(max_size=6), max_size=6)


@settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(command=st.sampled_from(COMMANDS), args=ARGS)
def test_any_arguments_keep_the_contract(tmp_path_factory, capsys, command, args):
    work = tmp_path_factory.mktemp("fuzz")
    (work / "out").mkdir()  # an existing --out: a writing command stops before its work
    argv = [command, *args]
    if command in ("simulate", "sweep", "report", "codegen", "reproduce"):
        argv += ["--out", str(work / "out")]
    cwd = Path.cwd()
    try:
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse's --help (0) and its errors (2)
            code = int(exc.code or 0)
    finally:
        assert Path.cwd() == cwd
    err = capsys.readouterr().err
    assert code in (0, 1, 2), (argv, code, err)
    assert "Traceback" not in err
    if code == 2:
        assert len(err.strip().splitlines()) == 1, (argv, err)
    assert sorted(p.name for p in work.iterdir()) == ["out"], argv  # nothing beside --out
    assert list((work / "out").iterdir()) == []  # and the existing folder untouched
