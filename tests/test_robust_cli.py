"""Uncertain parameters on the command line (``--uncertain NAME=LO:HI`` on ``sweep`` and
``report``), in certificate.json (the optional section ``uncertain``, validated against the
shipped schema) and in report.html."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from qfi_opt import InputError, load_model, schedule, validate_certificate
from qfi_opt.cli import main
from qfi_opt.output import jsonable

USAGE, NOT_CERTIFIED = 2, 1
SPEEDS = "20:30:3"
GRID = np.linspace(20.0, 30.0, 3)
BOX_ARGS = ["--uncertain", "m=1400:1600", "--uncertain", "kf=60000:68000"]
BOX = {"m": (1400.0, 1600.0), "kf": (60000.0, 68000.0)}
ALPHA, W_MAX = 0.1, 1e-3


def _one_error_line(err: str, match: str) -> None:
    assert err.count("\n") == 1 and err.startswith("qfi-opt: error: "), err
    assert match in err, err


def test_sweep_certifies_a_box_and_writes_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sweep"
    code = main(
        ["sweep", "four_wheel_steering", "--speeds", SPEEDS, "--alpha", str(ALPHA), *BOX_ARGS,
         "--w-max", str(W_MAX), "--splits", "kf=2", "--out", str(out)]
    )  # fmt: skip
    text = capsys.readouterr().out
    assert code == 0, text
    assert "certified over [20, 30] and every m in [1400, 1600], kf in [60000, 68000]" in text
    data = json.loads((out / "sweep.json").read_text())
    s = schedule(
        load_model("four_wheel_steering"), "v", GRID, alpha=ALPHA, uncertain=BOX, w_max=W_MAX,
        splits={"kf": 2},
    )  # fmt: skip
    assert data["uncertain"] == json.loads(json.dumps(jsonable(s.uncertain.as_dict())))
    assert data["certified"] is True and len(data["uncertain"]["cells"]) == 4


def test_sweep_names_the_destabilising_car(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(
        ["sweep", "four_wheel_steering", "--speeds", "25:35:3", "--uncertain", "kf=15000:64000",
         "--out", str(tmp_path / "s")]
    )  # fmt: skip
    text = capsys.readouterr().out
    assert code == NOT_CERTIFIED
    assert "counterexample" in text and "makes the closed loop unstable" in text


def test_without_uncertain_nothing_changes(tmp_path: Path) -> None:
    """A run without --uncertain writes the sweep.json of before (no "uncertain" key)."""
    assert (
        main(["sweep", "four_wheel_steering", "--speeds", SPEEDS, "--out", str(tmp_path / "s")])
        == 0
    )
    assert "uncertain" not in json.loads((tmp_path / "s" / "sweep.json").read_text())


def test_sweep_takes_refine(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--refine N reaches the cells' proofs: sweep.json's box is schedule(..., refine=N)'s."""
    out = tmp_path / "sweep"
    code = main(
        ["sweep", "four_wheel_steering", "--speeds", SPEEDS, "--alpha", str(ALPHA),
         "--uncertain", "m=1400:1600", "--w-max", str(W_MAX), "--depth", "3", "--refine", "0",
         "--out", str(out)]
    )  # fmt: skip
    assert code == 0, capsys.readouterr().out
    data = json.loads((out / "sweep.json").read_text())
    s = schedule(
        load_model("four_wheel_steering"), "v", GRID, alpha=ALPHA, uncertain={"m": BOX["m"]},
        w_max=W_MAX, depth=3, refine=0,
    )  # fmt: skip
    assert data["uncertain"]["refine"] == 0
    assert data["uncertain"] == json.loads(json.dumps(jsonable(s.uncertain.as_dict())))
    # a value that is not a whole number: the parser's one line, status 2, nothing written
    with pytest.raises(SystemExit) as stop:
        main(["sweep", "four_wheel_steering", "--speeds", SPEEDS, "--uncertain", "m=1400:1600",
              "--refine", "x", "--out", str(tmp_path / "never")])  # fmt: skip
    assert stop.value.code == USAGE
    err = capsys.readouterr().err
    assert err == "qfi-opt sweep: error: argument --refine: invalid int value: 'x' (see --help)\n"
    assert not (tmp_path / "never").exists()


@pytest.mark.parametrize("command", ["sweep", "report"])
@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--uncertain", "m=1300"], "--uncertain expects NAME=LO:HI, e.g. m=1300:1800"),
        (["--uncertain", "mass=1:2"], "has no parameter 'mass'; its parameters are"),
        (["--uncertain", "m=1800:1300"], "uncertain m = [1800, 1300] needs LO < HI"),
        (["--uncertain", "m=1600:1800"], "the nominal m = 1500 is outside its uncertain range"),
        (["--uncertain", "m=1300:1800", "--set", "m=2000"], "the nominal m = 2000 is outside"),
        (["--uncertain", "v=10:20"], "v is the scheduling parameter"),
        (["--uncertain", "m=1300:inf"], "uncertain m = [1300, inf] is not finite"),
        (["--uncertain", "m=nan:1800"], "is not finite"),
        (["--uncertain", "m=a:b"], "--uncertain m: 'a:b' is not LO:HI with two numbers"),
        (["--uncertain", "m=1:2", "--uncertain", "m=3:4"], "--uncertain m is given twice"),
        (["--uncertain", "m=-5:1800"], "parameter m = -5 kg (vehicle mass) must be > 0"),
        (["--w-max", "1"], "--w-max needs --uncertain"),
        (["--uncertain", "m=1300:1800", "--splits", "kf=2"], "--splits names 'kf', which is not"),
        (["--uncertain", "m=1300:1800", "--w-max", "-1"], "--w-max (the bound on ||w||) must be"),
        (["--refine", "2"], "--refine needs --uncertain"),
        (
            ["--uncertain", "m=1300:1800", "--refine", "-1"],
            "--refine (bisections of a proven piece to tighten its bounds) must be an integer in "
            "[0, 30]; got -1",
        ),
    ],
)
def test_bad_specs_are_one_line_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str, extra: list[str], match: str
) -> None:
    out = tmp_path / "never"
    args = [command, "four_wheel_steering", "--speeds", SPEEDS, *extra, "--out", str(out)]
    if command == "report":
        args += ["--alpha", "0.1"]
    assert main(args) == USAGE
    _one_error_line(capsys.readouterr().err, match)
    assert not out.exists()


# --- the report ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def robust_report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("robust") / "report"
    code = main(
        ["report", "four_wheel_steering", "--speeds", SPEEDS, "--alpha", str(ALPHA), *BOX_ARGS,
         "--w-max", str(W_MAX), "--splits", "kf=2", "--t-final", "1", "--out", str(out)]
    )  # fmt: skip
    assert code == 0
    return out


def test_report_certificate_has_the_uncertain_section(robust_report: Path) -> None:
    data = json.loads((robust_report / "certificate.json").read_text())
    validate_certificate(data)
    rob = data["uncertain"]
    assert rob["certified"] is True and rob["names"] == ["m", "kf"]
    assert rob["units"] == {"v": "m/s", "m": "kg", "kf": "N/rad"}
    assert rob["w_max"] == W_MAX and rob["alpha"] == ALPHA
    assert data["verdict"]["text"].endswith(
        "and every m in [1400, 1600] kg, kf in [60000, 68000] N/rad"
    )
    # the report's car: the model with the report presets it states (the physical crosswind)
    presets = {
        p["name"]: p["value"] for p in data["metadata"]["model"]["parameters"] if p["preset"]
    }
    plant = load_model("four_wheel_steering").with_values(**presets)
    s = schedule(plant, "v", GRID, alpha=ALPHA, uncertain=BOX, w_max=W_MAX, splits={"kf": 2})
    assert rob["state_bound"] == s.uncertain.state_bound
    assert [c["status"] for c in rob["intervals"]] == ["certified", "certified"]


def test_report_certificate_names_the_decay_rate_sigma(robust_report: Path) -> None:
    """The uncertain block's regions say sigma like the rest of certificate.json (schema 2; the
    robust API's as_dict, written to sweep.json, keeps the paper's beta)."""
    data = json.loads((robust_report / "certificate.json").read_text())
    for key in ("intervals", "boxes", "cells"):
        for region in data["uncertain"][key]:
            assert "sigma" in region and "beta" not in region, key
            assert region["sigma"] < 0  # certified: a proven decay rate


def test_report_page_shows_the_box(robust_report: Path) -> None:
    page = (robust_report / "report.html").read_text()
    assert 'id="uncertain"' in page and "Per grid interval (over the whole box)" in page
    assert '<a href="#uncertain">Uncertain parameters</a>' in page  # in the table of contents
    assert "m ∈ [1400, 1600] kg (nominal 1500)" in page
    assert "Per sub-box (over the whole range)" in page
    # the re-run command, with the options spelled as the CLI defines them
    assert "--uncertain m=1400:1600 --uncertain kf=60000:68000 --splits kf=2 --w-max 0.001" in page


def test_report_robust_tables_have_units_and_worst_rows_first(robust_report: Path) -> None:
    """Like the other sections: a unit on every quantity's column, the tables collapsed, the
    rows from the largest error bound down, sigma (not beta) for the decay rate."""
    from test_report import _Page  # the parser of what a reader sees of report.html

    rob = json.loads((robust_report / "certificate.json").read_text())["uncertain"]
    page = _Page((robust_report / "report.html").read_text())
    tables = [t for t in page.tables if t["section"] == "uncertain"]
    assert len(tables) == 2  # per interval and per sub-box; no cell fails
    for t in tables:
        assert t["details"]
        assert t["headers"][1:] == [
            "status", "cells", "pieces", "slowest σ of F [1/s]", "state bound [rad, rad/s]",
            "error bound [1/s]", "counterexample or failing sub-box",
        ]  # fmt: skip
    assert tables[0]["headers"][0] == "interval [m/s]"
    worst = sorted(rob["intervals"], key=lambda c: -c["error_bound"])
    assert [r[0] for r in tables[0]["rows"]] == [f"[{c['v_lo']:g}, {c['v_hi']:g}]" for c in worst]
    worst = sorted(rob["boxes"], key=lambda c: -c["error_bound"])
    assert [r[0] for r in tables[1]["rows"]] == [
        f"m ∈ [1400, 1600] kg, kf ∈ [{c['lo']['kf']:g}, {c['hi']['kf']:g}] N/rad" for c in worst
    ]
    text = " ".join(" ".join(page.text).split())
    assert text.count("β") == 2  # the speeds section's note on the paper's symbol, as without
    assert re.findall(r"\bbeta\b\s*\S*", text) == ["beta [rad]"]  # only the sideslip angle


def test_report_of_an_unstable_box_says_which_car(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "r"
    # kf down to 5000 N/rad: the report's car (its crosswind presets move lw, so Bw and the
    # design) has destabilising cars there; kf >= 15000 is not proven but shows none
    code = main(
        ["report", "four_wheel_steering", "--speeds", "25:35:3", "--alpha", "0.1", "--uncertain",
         "kf=5000:64000", "--t-final", "1", "--out", str(out)]
    )  # fmt: skip
    assert code == NOT_CERTIFIED
    data = json.loads((out / "certificate.json").read_text())
    validate_certificate(data)
    assert data["verdict"]["certified"] is False
    cex = next(c for c in data["uncertain"]["cells"] if c["status"] == "counterexample")
    assert set(cex["car"]) == {"v", "kf"} and cex["car_abscissa"] >= 0
    page = (out / "report.html").read_text()
    assert "Cells that fail (2)" in page and "car v = " in page
    # the nominal car's own bounds stay those of its schedule (not withdrawn by the box)
    assert data["verdict"]["error_bound"] != "inf"


def test_schema_checks_the_section(robust_report: Path) -> None:
    data = json.loads((robust_report / "certificate.json").read_text())
    cases: list[tuple[str, Any]] = []
    d = copy.deepcopy(data)
    d["uncertain"]["cells"][0]["status"] = "maybe"
    cases.append(("'maybe' is not one of", d))
    d = copy.deepcopy(data)
    del d["uncertain"]["w_max"]
    cases.append(("'w_max' is a required property", d))
    d = copy.deepcopy(data)
    d["uncertain"]["cells"][0]["car"] = [1, 2]
    cases.append(("cells[0].car", d))
    for match, doc in cases:
        with pytest.raises(InputError, match=match.replace("[", r"\[").replace("]", r"\]")):
            validate_certificate(doc)
    plain = copy.deepcopy(data)
    del plain["uncertain"]  # the section is optional
    validate_certificate(plain)
