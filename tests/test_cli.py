"""The qfi-opt command line: design and certify, and every bad input as one line + exit status 2."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from qfi_opt.cli import main

EXIT_USAGE = 2  # the CLI's status for every user mistake (issue 2)
#: Figures printed in the JSON output are the certificate's own floats: compare them loosely.
JSON_RTOL = 1e-6
#: Two float evaluations of one closed-form expression.
CLOSED_FORM_RTOL = 1e-12

REQUIRED_KEYS = {
    "A",
    "B",
    "Bw",
    "K",
    "Kw",
    "L",
    "M",
    "beta",
    "error_bound",
    "state_bound",
    "verified",
    "assumptions",
}

SCALAR = {"A": [[1.0]], "B": [[4.0]], "Bw": [[1.0]], "Q": [[1.0]], "R": [[1.0]], "L": [[0.25]]}


def write_json(path: Path, data) -> Path:
    path.write_text(json.dumps(data))
    return path


def strict_json(text: str):
    """json.loads that refuses NaN / Infinity (not JSON)."""

    def refuse(token):
        raise ValueError(f"non-standard JSON token {token}")

    return json.loads(text, parse_constant=refuse)


def run_ok(capsys, *argv: str) -> str:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert err == ""
    return out


def run_bad(capsys, *argv: str) -> str:
    """Run a bad command line: status 2, nothing on stdout, exactly one line on stderr."""
    try:
        rc = main(list(argv))
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    out, err = capsys.readouterr()
    assert rc == EXIT_USAGE, (rc, out, err)
    assert out == ""
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert "Traceback" not in err
    assert "error:" in err
    return err


# --- what works ----------------------------------------------------------------------------


def test_design_text(capsys):
    out = run_ok(capsys, "design", "scalar_input")
    assert "K          [[-1.28078]]" in out  # paper sec. 5.1: K = -1.2808
    assert "Kw         [[-0.25]]" in out  # paper sec. 5.1: Kw = -0.25
    assert "L          [[ 0.25]]" in out  # paper sec. 5.1: L = 0.25


def test_design_json(capsys):
    data = strict_json(run_ok(capsys, "design", "scalar_input", "--json"))
    assert round(data["K"][0][0], 4) == -1.2808  # paper sec. 5.1
    assert round(data["P"][0][0], 4) == 0.3202  # paper sec. 5.1
    assert data["Kw"] == [[-0.25]] and data["L"] == [[0.25]]  # paper sec. 5.1
    assert {"A", "B", "Bw", "K", "Kw", "L", "assumptions"} <= set(data)


def test_certify_json(capsys):
    data = strict_json(run_ok(capsys, "certify", "scalar_input", "--alpha", "1", "--json"))
    assert REQUIRED_KEYS <= set(data)
    # paper sec. 5.1 / Theorem 1: M = 1, beta = -0.25, error bound alpha M / |beta| = 4
    assert math.isclose(data["M"], 1.0, rel_tol=JSON_RTOL)
    assert math.isclose(data["beta"], -0.25, rel_tol=JSON_RTOL)
    assert math.isclose(data["error_bound"], 4.0, rel_tol=JSON_RTOL)
    # cascade bound 4 / sqrt(17) (see test_certify.py)
    assert math.isclose(data["state_bounds"]["cascade"], 4.0 / math.sqrt(17.0), rel_tol=JSON_RTOL)
    assert data["verified"] is True
    assert [a["holds"] for a in data["assumptions"]] == [True, True]


def test_certify_tight_adds_the_l1_bounds(capsys):
    """--tight: the L1 bounds of Theorem 2 (b). For the scalar example (paper sec. 5.1) the
    impulse responses are non-negative, so the L1 norms are the DC gains: 1 / 0.25 = 4 for the
    error and 4 / sqrt(17) for the state (the cascade's value, reached); sound and within 0.1 %."""
    argv = ["certify", "scalar_input", "--alpha", "1", "--json"]
    plain = strict_json(run_ok(capsys, *argv))
    data = strict_json(run_ok(capsys, *argv, "--tight"))
    assert plain["error_bound_l1"] is None and "l1" not in plain["state_bounds"]
    assert 4.0 <= data["error_bound_l1"] <= 4.0 * 1.001
    exact = 4.0 / math.sqrt(17.0)
    for key in ("l1", "l1_direction"):
        assert exact <= data["state_bounds"][key] <= exact * 1.001, key
    assert data["verified"] is True
    text = run_ok(capsys, "certify", "scalar_input", "--alpha", "1", "--tight")
    assert "(L1, Theorem 2 (b))" in text and "(l1_direction)" in text


def test_certify_tight_refuses_a_sampled_controller(capsys):
    err = run_bad(
        capsys, "certify", "scalar_input", "--alpha", "1", "--tight", "--dt-controller", "0.1"
    )
    assert "--tight" in err and "--dt-controller" in err


def test_certify_text(capsys):
    out = run_ok(capsys, "certify", "scalar_input", "--alpha", "2")
    assert "verified   yes" in out
    assert "||w_hat - w|| -> <= 8" in out  # alpha M / |beta| = 2 * 1 / 0.25


def test_certify_fws_with_parameters(capsys):
    data = strict_json(
        run_ok(
            capsys,
            "certify",
            "four_wheel_steering",
            "--set",
            "v=12.5",
            "--set",
            "m=1200",
            "--alpha",
            "0.1",
            "--json",
        )
    )
    assert data["parameters"]["v"] == 12.5 and data["parameters"]["m"] == 1200.0
    # eq. (26): Bw = [1, m v lw / Iz]' = [1, 1200 * 12.5 * 0.2 / 6000]'
    assert math.isclose(data["Bw"][1][0], 1200 * 12.5 * 0.2 / 6000, rel_tol=CLOSED_FORM_RTOL)
    assert data["verified"] is True


def test_toml_plant_file(capsys, tmp_path):
    path = tmp_path / "scalar.toml"
    path.write_text("A = [[1.0]]\nB = [[4.0]]\nBw = [[1.0]]\nQ = [[1.0]]\nR = [[1.0]]\n")
    data = strict_json(run_ok(capsys, "design", str(path), "--json"))
    assert round(data["K"][0][0], 4) == -1.2808  # paper sec. 5.1 (same plant and weights)
    assert data["L_method"] == "lmi"  # no L in the file: the observer LMI
    data = strict_json(run_ok(capsys, "certify", str(path), "--alpha", "1", "--json"))
    assert data["verified"] is True


def test_json_plant_file_with_gains(capsys, tmp_path):
    path = write_json(tmp_path / "scalar.json", {**SCALAR, "K": [[-2.0]], "name": "mine"})
    data = strict_json(run_ok(capsys, "certify", str(path), "--alpha", "1", "--json"))
    assert data["model"] == "mine"
    assert data["K"] == [[-2.0]] and data["K_method"] == "given"
    assert math.isclose(data["error_bound"], 4.0, rel_tol=JSON_RTOL)  # L = 0.25 given


def test_user_model_file(capsys, user_model_file):
    # a model .py file works wherever a built-in name does
    data = strict_json(run_ok(capsys, "design", str(user_model_file), "--json"))
    assert data["model"] == "user_scalar"
    assert data["A"] == [[2.0]] and data["B"] == [[3.0]] and data["Bw"] == [[1.5]]
    data = strict_json(
        run_ok(capsys, "certify", str(user_model_file), "--set", "a=-1", "--alpha", "1", "--json")
    )
    assert data["A"] == [[-1.0]] and data["verified"] is True
    # -L Bw = -0.5 * 1.5: error bound alpha / 0.75
    assert math.isclose(data["error_bound"], 1.0 / 0.75, rel_tol=JSON_RTOL)
    run_bad(capsys, "design", str(user_model_file), "--set", "b=0")  # its own range check


def test_mismatched_plant_with_allow_mismatch(capsys, tmp_path):
    path = write_json(
        tmp_path / "mismatched.json",
        {
            "A": [[1.0, 0.0], [0.0, -1.0]],
            "B": [[1.0], [1.0]],
            "Bw": [[0.0], [1.0]],
            "Q": [[1.0, 0.0], [0.0, 1.0]],
            "R": [[1.0]],
        },
    )
    err = run_bad(capsys, "certify", str(path), "--alpha", "1")
    assert "not matched" in err and "--allow-mismatch" in err
    data = strict_json(
        run_ok(capsys, "certify", str(path), "--alpha", "1", "--allow-mismatch", "--json")
    )
    assert data["matched"] is False
    assert math.isclose(data["matching_residual"], 1.0 / math.sqrt(2.0), rel_tol=CLOSED_FORM_RTOL)
    assert data["state_bound"] == "inf"  # no claim on x without a bound on ||w||
    assert any("needs --w-max" in n for n in data["notes"])  # the CLI's option name
    data = strict_json(
        run_ok(
            capsys,
            "certify",
            str(path),
            "--alpha",
            "1",
            "--allow-mismatch",
            "--w-max",
            "2",
            "--json",
        )
    )
    assert isinstance(data["state_bound"], float) and math.isfinite(data["state_bound"])
    assert any("w_max = 2" in n for n in data["notes"])


# --- bad input, in process ------------------------------------------------------------------


def test_missing_file(capsys, tmp_path):
    err = run_bad(capsys, "design", str(tmp_path / "missing.json"))
    assert "missing.json does not exist" in err


def test_invalid_json(capsys, tmp_path):
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    assert "is not valid JSON" in run_bad(capsys, "design", str(path))


def test_unreadable_json(capsys, tmp_path):
    path = tmp_path / "binary.json"
    path.write_bytes(b"\xff\xfe\x00garbage")
    assert "is not valid JSON" in run_bad(capsys, "design", str(path))
    (tmp_path / "folder.json").mkdir()
    assert "is not a file" in run_bad(capsys, "design", str(tmp_path / "folder.json"))


def test_json_wrong_shapes(capsys, tmp_path):
    path = write_json(tmp_path / "shapes.json", {**SCALAR, "B": [[4.0], [1.0]]})
    assert "B has shape (2, 1); expected (1, any)" in run_bad(capsys, "design", str(path))
    path = write_json(tmp_path / "shapes_q.json", {**SCALAR, "Q": [[1.0, 0.0], [0.0, 1.0]]})
    assert "Q of model" in run_bad(capsys, "design", str(path))


def test_json_nan(capsys, tmp_path):
    path = tmp_path / "nan.json"
    path.write_text('{"A": [[NaN]], "B": [[4.0]], "Bw": [[1.0]], "Q": [[1.0]], "R": [[1.0]]}')
    assert "A has a non-finite entry nan" in run_bad(capsys, "design", str(path))
    path.write_text('{"A": [[1.0]], "B": [[4.0]], "Bw": [[1.0]], "Q": [[1.0]], "R": [[Infinity]]}')
    assert "non-finite entry inf" in run_bad(capsys, "certify", str(path), "--alpha", "1")


def test_unknown_model(capsys):
    err = run_bad(capsys, "design", "no_such_model")
    assert "unknown model 'no_such_model'" in err and "four_wheel_steering" in err


def test_unknown_parameter(capsys):
    err = run_bad(capsys, "design", "four_wheel_steering", "--set", "foo=1")
    assert "has no parameter 'foo'" in err


@pytest.mark.parametrize("v", ["0", "-5"])
def test_nonpositive_speed(capsys, v):
    err = run_bad(capsys, "certify", "four_wheel_steering", "--set", f"v={v}", "--alpha", "1")
    assert f"parameter v = {v} m/s" in err and "must be > 0" in err


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_nonfinite_parameter(capsys, value):
    assert "is not finite" in run_bad(
        capsys, "design", "four_wheel_steering", "--set", f"v={value}"
    )


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("v", "--set expects NAME=VALUE; got 'v'"),
        ("=3", "--set expects NAME=VALUE; got '=3'"),
        ("v=fast", "--set v: 'fast' is not a number"),
        ("v=", "--set v: '' is not a number"),
    ],
)
def test_bad_set_syntax(capsys, item, message):
    assert message in run_bad(capsys, "design", "four_wheel_steering", "--set", item)


@pytest.mark.parametrize("alpha", ["-1", "nan", "inf"])
def test_bad_alpha(capsys, alpha):
    err = run_bad(capsys, "certify", "scalar_input", "--alpha", alpha)
    assert "--alpha (the bound on ||dw/dt||) must be finite and >= 0" in err


def test_bad_w_max(capsys):
    err = run_bad(capsys, "certify", "scalar_input", "--alpha", "1", "--w-max", "-1")
    assert "--w-max (the bound on ||w||) must be finite" in err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["certify", "scalar_input"], "the following arguments are required: --alpha"),
        (["certify", "scalar_input", "--alpha", "x"], "invalid float value: 'x'"),
        (["design"], "the following arguments are required: MODEL"),
        (["design", "scalar_input", "--K-method", "pole"], "invalid choice: 'pole'"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
        ([], "the following arguments are required: command"),
    ],
)
def test_argparse_errors_are_one_line(capsys, argv, message):
    assert message in run_bad(capsys, *argv)


def test_non_stabilizable_plant(capsys, tmp_path):
    path = write_json(
        tmp_path / "unstabilizable.json",
        {
            "A": [[1.0, 0.0], [0.0, -1.0]],
            "B": [[0.0], [1.0]],
            "Bw": [[0.0], [1.0]],
            "Q": [[1.0, 0.0], [0.0, 1.0]],
            "R": [[1.0]],
        },
    )
    err = run_bad(capsys, "design", str(path))
    assert "not stabilizable" in err and "eigenvalue 1 and left eigenvector [1, 0]" in err


def test_plant_file_without_weights_gets_identity_weights(capsys, tmp_path):
    path = write_json(tmp_path / "bare.json", {"A": [[1.0]], "B": [[4.0]], "Bw": [[1.0]]})
    assert main(["design", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    # Q = R = 1 on x' = x + 4u + w is the paper's example 5.1: K = -1.2808 (sec. 5.1)
    assert out["Q"] == [[1.0]] and out["R"] == [[1.0]]
    assert abs(out["K"][0][0] - (-1.2808)) < 1e-4


def test_bad_weights_and_gains_in_a_plant_file(capsys, tmp_path):
    cases = {
        "r_not_pd.json": ({**SCALAR, "R": [[0.0]]}, "R must be positive definite"),
        "q_not_sym.json": (
            {
                "A": [[1.0, 0.0], [0.0, -1.0]],
                "B": [[1.0], [1.0]],
                "Bw": [[1.0], [1.0]],
                "Q": [[1.0, 1.0], [0.0, 1.0]],
                "R": [[1.0]],
            },
            "Q must be symmetric",
        ),
        "k_bad.json": ({**SCALAR, "K": [[1.2808]]}, "the given K does not make A + B K Hurwitz"),
        "l_bad.json": ({**SCALAR, "L": [[-0.25]]}, "the given L does not make -L Bw Hurwitz"),
        "unknown_key.json": ({**SCALAR, "C": [[1.0]]}, "unknown keys ['C']"),
    }
    for name, (data, message) in cases.items():
        assert message in run_bad(capsys, "design", str(write_json(tmp_path / name, data)))


def test_infeasible_and_bad_design_options(capsys):
    err = run_bad(capsys, "design", "four_wheel_steering", "--max-observer-gain", "1")
    assert "observer-gain LMI" in err and "infeasible" in err
    err = run_bad(capsys, "design", "four_wheel_steering", "--observer-decay", "-1")
    assert "--observer-decay must be a positive finite number" in err  # the CLI's option name


# --- through a real process ----------------------------------------------------------------


def run_process(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "qfi_opt", *argv],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


@pytest.fixture(scope="module")
def nan_plant(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cli") / "nan.json"
    path.write_text('{"A": [[NaN]], "B": [[4.0]], "Bw": [[1.0]], "Q": [[1.0]], "R": [[1.0]]}')
    return path


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["design", "no_such_model"], "unknown model 'no_such_model'"),
        (["certify", "four_wheel_steering", "--set", "v=0", "--alpha", "1"], "must be > 0"),
        (["certify", "scalar_input", "--alpha", "-1"], "must be finite and >= 0"),
        (["design", "NAN_PLANT"], "non-finite entry nan"),
        (["certify", "scalar_input"], "required: --alpha"),
    ],
)
def test_process_bad_input(nan_plant, argv, message):
    argv = [str(nan_plant) if a == "NAN_PLANT" else a for a in argv]
    proc = run_process(*argv)
    assert proc.returncode == EXIT_USAGE
    assert proc.stdout == ""
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("qfi-opt"), proc.stderr
    assert message in lines[0]


def test_process_certify_json():
    proc = run_process("certify", "scalar_input", "--alpha", "1", "--json")
    assert proc.returncode == 0, proc.stderr
    data = strict_json(proc.stdout)
    assert REQUIRED_KEYS <= set(data) and data["verified"] is True
