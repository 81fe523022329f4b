"""The error contract of the README ("Errors"): every row of its table is run here.

Each row gives a command, its exit status and how its one line on stderr begins; the plant files
the table names are written below. A change of a message or of an exit status must change the
README too.
"""

from __future__ import annotations

import re
import shlex
import types
from pathlib import Path

import pytest

from qfi_opt import sdp
from qfi_opt.cli import main

README = Path(__file__).resolve().parent.parent / "README.md"

#: The plant files the table refers to (JSON; Python's json reads NaN).
FILES = {
    "wrong_shape.json": '{"A": [[0, 1], [-1, 0]], "B": [[0], [1], [2]], "Bw": [[0], [1]]}',
    "nan.json": '{"A": [[NaN]], "B": [[4]], "Bw": [[1]]}',
    "r_not_pd.json": '{"A": [[1]], "B": [[4]], "Bw": [[1]], "R": [[-1]]}',
    "unstabilizable.json": '{"A": [[1, 0], [0, -1]], "B": [[0], [1]], "Bw": [[0], [1]]}',
    "mismatched.json": '{"A": [[0, 1], [0, 0]], "B": [[0], [1]], "Bw": [[1], [0]]}',
    "bad_k.json": '{"A": [[1]], "B": [[4]], "Bw": [[1]], "K": [[1]]}',
    "bad_l.json": '{"A": [[1]], "B": [[4]], "Bw": [[1]], "L": [[-1]]}',
    "broken.json": "{not json",
    "flat_b.json": '{"A": [[0, 1], [-1, 0]], "B": [0, 1, 2], "Bw": [0, 1]}',
    "huge_a.json": '{"A": [[1e308, 1], [0, 1e308]], "B": [[0], [1]], "Bw": [[0], [1]]}',
    "deep.json": '{"A": ' + "[" * 5000 + "]" * 5000 + "}",
}

#: The model files and plant files of the rows on types and the model contract.
_MODEL = """
import sys
from dataclasses import dataclass
from typing import Any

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
FILES.update(
    {
        "bool.json": '{"A": [[1]], "B": [[4]], "Bw": [[true]]}',
        "text_number.json": '{"A": [[1]], "B": [["4"]], "Bw": [[1]]}',
        "model_states.py": _MODEL.replace('STATES = ("x",)', "STATES = 3"),
        "model_weights.py": _MODEL + "WEIGHTS = [1, 2]\n",
        "model_default.py": _MODEL.replace("parameter(1.0,", 'parameter("fast",'),
        "model_exit.py": _MODEL + "sys.exit(3)\n",
    }
)


def _cell(text: str) -> str:
    text = text.strip().replace("\\|", "|")
    return text[1:-1] if text.startswith("`") and text.endswith("`") else text


def _rows() -> list[tuple[str, str, int, str]]:
    text = README.read_text(encoding="utf-8")
    section = text.split("## Errors", 1)[1]
    rows = []
    for line in section.splitlines():
        if not line.startswith("| ") or "qfi-opt" not in line:
            continue
        cells = re.split(r"(?<!\\)\|", line)[1:-1]
        if len(cells) != 4:
            continue
        what, command, status, message = (_cell(c) for c in cells)
        rows.append((what, command, int(status), message))
    return rows


ROWS = _rows()


def test_the_table_is_there():
    assert len(ROWS) >= 20  # the README lists every bad input of the issues


@pytest.mark.parametrize(("what", "command", "status", "message"), ROWS, ids=[r[0] for r in ROWS])
def test_error_row(tmp_path, monkeypatch, capsys, what, command, status, message):
    for name, content in FILES.items():
        (tmp_path / name).write_text(content, encoding="utf-8")
    (tmp_path / "existing").mkdir()
    monkeypatch.chdir(tmp_path)
    if "forced in the test" in what:
        forced = re.search(r"Clarabel `(\w+)`", what)
        assert forced is not None
        original = sdp.run_clarabel

        def run(q, A, b, cones):
            sol = original(q, A, b, cones)
            return types.SimpleNamespace(
                x=sol.x, status=forced.group(1), iterations=0, solve_time=0.0
            )

        monkeypatch.setattr(sdp, "run_clarabel", run)
    argv = shlex.split(command)
    assert argv[0] == "qfi-opt"
    try:
        code = main(argv[1:])
    except SystemExit as exc:  # argparse's own errors
        code = int(exc.code or 0)
    err = capsys.readouterr().err
    assert code == status
    lines = err.strip().splitlines()
    assert len(lines) == 1, err  # one line, no traceback
    assert lines[0].startswith(message), (lines[0], message)
    # nothing was written for a failed command
    assert not (tmp_path / "new").exists()
