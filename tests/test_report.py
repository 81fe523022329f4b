"""The bound certification report (qfi_opt.report): certificate.json against its schema and
against recomputed values, determinism, atomic writing, the ``report`` subcommand, and the page
in a real headless browser."""

from __future__ import annotations

import base64
import copy
import dataclasses
import importlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import qfi_opt
from qfi_opt import figures, load_model, schedule, simulate
from qfi_opt.cli import main
from qfi_opt.disturbances import parse_disturbance
from qfi_opt.errors import InputError

report_module = importlib.import_module("qfi_opt.report")  # qfi_opt.report is the function
run_module = importlib.import_module("qfi_opt.report.run")
render_module = importlib.import_module("qfi_opt.report.render")

#: A short grid and horizon keep the suite fast (the README's run is 5:60:56 over 10 s).
GRID = np.linspace(5.0, 60.0, 6)
ALPHA = 0.1
T_FINAL, DT = 5.0, 0.01
SPEC = report_module.DEFAULT_DISTURBANCE
#: exit status of every user mistake (qfi_opt.cli.EXIT_USAGE).
USAGE = 2
#: error_bound = alpha M / |beta| holds up to the upward rounding of the certified product.
BOUND_RTOL = 1e-12
#: eigenvalues from the JSON against numpy's of the same matrices (printed with repr: exact).
EIG_RTOL = 1e-12
#: the exact discretisation (cubic Hermite w) against CVODES at rtol 1e-10, dt = 0.01.
SIM_RTOL = 1e-4
#: seconds the headless browser may take for one page.
BROWSER_TIMEOUT = 120
#: the verdict box's background colour (templates/report.css: --okbg), as RGB in [0, 1].
OK_BG = np.array([0xE8, 0xF5, 0xEC]) / 255.0


def _run(out: Path, **kw: Any) -> Any:
    opts: dict[str, Any] = {"alpha": ALPHA, "t_final": T_FINAL, "dt": DT}
    opts.update(kw)
    return qfi_opt.report("four_wheel_steering", opts.pop("speeds", GRID), out=out, **opts)


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any]:
    out = tmp_path_factory.mktemp("report") / "fws"
    return out, _run(out)


@pytest.fixture(scope="module")
def data(written: tuple[Path, Any]) -> dict[str, Any]:
    return json.loads((written[0] / "certificate.json").read_text(encoding="utf-8"))


def _one_error_line(err: str, match: str) -> None:
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert err.startswith("qfi-opt: error: "), err
    assert match in err, err


# --- the files and the schema ---------------------------------------------------------------------
def test_files_written(written):
    out, res = written
    names = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert names == sorted(res.files)
    assert set(names) == {
        "certificate.json",
        "report.html",
        "figures/gains.png",
        "figures/bounds.png",
        "figures/responses.png",
        "figures/envelope.png",
    }
    assert res.ok and res.certified and res.consistent
    assert res.verdict == "Certified for every v in [5, 60] m/s"
    assert res.data == json.loads((out / "certificate.json").read_text(encoding="utf-8"))


def test_schema_ships_with_the_package():
    import importlib.resources

    text = (importlib.resources.files("qfi_opt") / "certificate.schema.json").read_text("utf-8")
    assert json.loads(text) == report_module.certificate_schema()


def test_certificate_follows_its_schema(data):
    import jsonschema

    schema = report_module.certificate_schema()
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.Draft202012Validator(schema).validate(data)
    report_module.validate_certificate(data)  # raises nothing


def _broken(data: dict[str, Any]) -> list[tuple[str, dict[str, Any], str]]:
    """(what, a broken copy of ``data``, what the error message must say)."""
    cases = []
    d = copy.deepcopy(data)
    del d["metadata"]["created"]
    cases.append(("missing created", d, "$.metadata: 'created' is a required property"))
    d = copy.deepcopy(data)
    d["speeds"][0]["K"] = "not a matrix"
    cases.append(("K not a matrix", d, "$.speeds[0].K: 'not a matrix' is not of type 'array'"))
    d = copy.deepcopy(data)
    d["speeds"][1]["surprise"] = 1
    cases.append(("unexpected key", d, "$.speeds[1]: Additional properties are not allowed"))
    d = copy.deepcopy(data)
    d["metadata"]["model"]["source"] = "/home/someone/model.py"
    cases.append(("a path with folders", d, "$.metadata.model.source: '/home/someone/model.py'"))
    d = copy.deepcopy(data)
    d["verdict"]["error_bound"] = "large"
    cases.append(("bound neither number nor inf", d, "$.verdict.error_bound: 'large'"))
    d = copy.deepcopy(data)
    d["schema_version"] = 1
    cases.append(("another version", d, "$.schema_version: 2 was expected"))
    d = copy.deepcopy(data)
    d["speeds"][0]["beta"] = d["speeds"][0].pop("sigma")
    cases.append(
        ("the old name of sigma", d, "$.speeds[0]: Additional properties are not allowed ('beta'")
    )
    d = copy.deepcopy(data)
    d["simulation"]["rows"][0]["ok"] = "yes"
    cases.append(("ok not a boolean", d, "$.simulation.rows[0].ok: 'yes' is not of type 'boolean'"))
    return cases


def test_schema_rejects_broken_certificates(data):
    """Each broken certificate is refused in one line naming the violation's JSON path."""
    for what, doc, message in _broken(data):
        with pytest.raises(InputError) as exc:
            report_module.validate_certificate(doc)
        text = str(exc.value)
        assert text.startswith("certificate does not follow its schema: "), (what, text)
        assert message in text, (what, text)
        assert "\n" not in text, (what, text)


def test_schema_errors_are_counted_and_one_line(data):
    d = copy.deepcopy(data)
    del d["metadata"]["created"]
    d["speeds"][0]["K"] = "not\na matrix"  # a newline in the data stays out of the message
    with pytest.raises(InputError, match=r"schema: .* \(and 1 more\)$") as exc:
        report_module.validate_certificate(d)
    assert "\n" not in str(exc.value)


def test_an_invalid_schema_is_refused(data):
    with pytest.raises(InputError, match="the certificate schema is not a valid JSON Schema"):
        report_module.validate_certificate(data, schema={"type": 5})


# --- the page's number formatting (the template's filters) ---------------------------------------
@pytest.mark.parametrize(
    ("value", "digits", "html"),
    [
        (None, 4, "–"),
        (float("nan"), 4, "–"),
        ("inf", 4, "∞"),
        ("-inf", 4, "−∞"),
        (float("inf"), 4, "∞"),
        (0.0, 4, "0"),
        (-0.123456, 4, "−0.1235"),
        (0.123456, 3, "0.123"),
        (1e-7, 4, "1·10<sup>-7</sup>"),
        (-2.5e12, 4, "-2.5·10<sup>12</sup>"),
        ("<b>", 4, "&lt;b&gt;"),  # a string is text, escaped
    ],
)
def test_number_filter(value, digits, html):
    assert str(render_module.num(value, digits)) == html


def test_matrix_and_eigenvalue_filters():
    # a matrix in brackets: span.mat draws them (templates/report.css: ::before and ::after)
    assert str(render_module.mat([[1.0, -2.0], [0.5, 1e-9]])) == (
        '<span class="mat"><table><tr><td>1</td><td>−2</td></tr>'
        "<tr><td>0.5</td><td>1·10<sup>-9</sup></td></tr></table></span>"
    )
    assert (
        str(render_module.mat([3.0]))
        == '<span class="mat"><table><tr><td>3</td></tr></table></span>'
    )
    assert str(render_module.umat([["1", "rad s"]])) == (
        '<span class="mat"><table><tr><td>1</td><td>rad s</td></tr></table></span>'
    )
    assert str(render_module.unit("1/s^2")) == ' <span class="unit">[1/s<sup>2</sup>]</span>'
    assert str(render_module.unit("1")) == "" and str(render_module.unit("")) == ""
    # a complex pair is shown once, as ±
    assert str(render_module.eigs([[-1.0, 0.0], [-2.0, 3.0], [-2.0, -3.0]])) == "−1<br>−2 ± 3i"


# --- values against recomputed ones ---------------------------------------------------------------
#: The report's presets of the 4WS model (a saloon car's crosswind: models/four_wheel_steering.py).
PRESETS = {k: v for k, (v, _) in load_model("four_wheel_steering").module.REPORT_PARAMETERS.items()}


@pytest.fixture(scope="module")
def recomputed() -> Any:
    """The same schedule, computed here: the model with the report's presets."""
    return schedule(load_model("four_wheel_steering", **PRESETS), "v", GRID, alpha=ALPHA)


def test_rows_equal_the_schedule(data, recomputed):
    s = recomputed
    rows = data["speeds"]
    assert [r["v"] for r in rows] == GRID.tolist()
    for k, r in enumerate(rows):
        # the same computation: equal to the last bit
        assert np.array_equal(r["K"], s.K[k])
        assert np.array_equal(r["Kw"], s.Kw[k])
        assert np.array_equal(r["L"], s.L[k])
        assert r["M"] == s.M[k] and r["sigma"] == s.beta[k]  # sigma: the paper's beta
        assert r["sigma0"] == s.points.closed_loop.beta[k]
        assert r["verified"] is True
        # Theorem 1: error_bound = alpha M / |sigma|
        assert r["error_bound"] == pytest.approx(ALPHA * r["M"] / abs(r["sigma"]), rel=BOUND_RTOL)
        assert r["state_bound"] == pytest.approx(ALPHA * r["state_gain"], rel=BOUND_RTOL)
        for key, mat in (
            ("eig_A_BK", s.A[k] + s.B[k] @ s.K[k]),
            ("eig_minus_L_Bw", -s.L[k] @ s.Bw[k]),
        ):
            got = np.sort_complex(np.array([complex(a, b) for a, b in r[key]]))
            want = np.sort_complex(np.linalg.eigvals(mat))
            np.testing.assert_allclose(got, want, rtol=EIG_RTOL)
            assert np.all(got.real < 0)  # Hurwitz, as the certificate says


def test_intervals_and_time_varying_equal_the_schedule(data, recomputed):
    s = recomputed
    assert len(data["intervals"]) == GRID.size - 1
    for got, c in zip(data["intervals"], s.intervals, strict=True):
        assert (got["lo"], got["hi"], got["verified"]) == (c.lo, c.hi, c.verified)
        assert got["error_gain"] == c.error_gain
        assert got["matching"] == getattr(c, "matching", "")
        assert got["error_bound"] == pytest.approx(ALPHA * c.error_gain, rel=BOUND_RTOL)
    assert data["verdict"]["certified"] is s.certified is True
    assert data["verdict"]["error_bound"] == pytest.approx(
        ALPHA * s.interval_error_gain, rel=BOUND_RTOL
    )
    tv = data["time_varying"]
    assert tv["verified"] is s.time_varying.verified
    assert tv["bound"] == pytest.approx(ALPHA * s.time_varying.bound_gain, rel=BOUND_RTOL)


def test_metadata(data):
    md = data["metadata"]
    assert md["alpha"] == ALPHA
    assert md["model"]["name"] == "four_wheel_steering"
    assert md["model"]["source_kind"] == "builtin"
    assert md["model"]["sha256"] == load_model("four_wheel_steering").source_sha256
    assert md["weights"] == {"Q": [[1.0, 0.0], [0.0, 1.0]], "R": [[2.0, 0.0], [0.0, 2.0]]}
    params = {p["name"]: p for p in md["model"]["parameters"]}
    assert params["v"]["scheduled"] is True and params["v"]["value"] is None
    assert params["m"]["value"] == 1500.0 and params["m"]["unit"] == "kg"
    assert params["m"]["source"].startswith("paper sec. 5.2")
    assert params["m"]["preset"] == "" and params["m"]["user_set"] is False
    # the crosswind of a real saloon car, stated with its sources; the paper's values the defaults
    assert params["Ac"]["value"] == 2.2 and params["Ac"]["default"] == 0.001
    assert "frontal area" in params["Ac"]["preset"] and "Hucho" in params["Ac"]["preset"]
    assert params["lw"]["value"] == 0.475 and params["lw"]["default"] == 0.2
    assert "Hucho" in params["lw"]["preset"] and "Gillespie" in params["lw"]["preset"]
    paper = load_model("four_wheel_steering").values  # what reproduce uses: the paper's
    assert (paper["Ac"], paper["lw"]) == (0.001, 0.2)
    # units from the model's signals: x = [beta rad, r rad/s], u in rad, w in 1/s
    units = md["units"]
    assert units["error"] == "1/s" and units["alpha"] == "1/s^2"
    assert units["state"] == "rad, rad/s" and units["decay_rate"] == "1/s"
    assert units["K"] == [["1", "s"], ["1", "s"]]  # rad per rad, rad per rad/s
    assert units["Kw"] == [["rad s"], ["rad s"]]  # rad per 1/s
    assert units["L"] == [["1/(s rad)", "1/rad"]]  # 1/s per rad, 1/s per rad/s
    assert md["certification"]["solver_settings"] == dict(
        sorted(qfi_opt.sdp.CLARABEL_SETTINGS.items())
    )
    assert md["versions"]["qfi_opt"] == qfi_opt.__version__
    assert md["simulation"]["method"] == "exact"
    assert md["simulation"]["response_speeds"] == [5.0, 27.0, 60.0]


#: Where a bound is tight the worst case reaches it to within this (beyond 1 - e^{sigma T}).
TIGHT_RTOL = 1e-6


def test_worst_case_reaches_the_error_bound(data, recomputed):
    """One disturbance channel (the 4WS's crosswind): exp(-L Bw t) = e^{sigma t}, M = 1, so the
    ramp dw/dt = -alpha drives e(T) = alpha (1 - e^{sigma T}) / |sigma|: the bound alpha M /
    |sigma| is reached up to e^{sigma T}, at every grid speed. The state's worst case stays below
    its bound. One speed is simulated again here by CVODES."""
    wc = data["worst_case"]
    assert wc["horizon"] == T_FINAL and wc["dt"] == DT and wc["contradicted"] == []
    rows = wc["rows"]
    assert [r["v"] for r in rows] == GRID.tolist()
    for k, r in enumerate(rows):
        point = data["speeds"][k]
        assert r["error_bound"] == point["error_bound"] and r["state_bound"] == point["state_bound"]
        assert r["error_alpha"] == ALPHA and r["state_alpha"] == ALPHA  # bang-bang: +-alpha
        floor = (1.0 - math.exp(point["sigma"] * T_FINAL)) * (1.0 - TIGHT_RTOL)
        assert floor <= r["error_ratio"] <= 1.0, r
        assert 0.5 < r["state_ratio"] <= 1.0, r
        assert r["applies"] and not r["contradicts"]
    assert wc["error_ratio"] == {
        "min": min(r["error_ratio"] for r in rows),
        "max": max(r["error_ratio"] for r in rows),
    }
    k = 2
    cert = recomputed.certificate_at(k, ALPHA)
    w = qfi_opt.worst_case_disturbance(cert, t_final=T_FINAL, dt=DT, target="state")
    tr = simulate(cert.design, x0=[0.0, 0.0], w=w, t_final=T_FINAL, dt=DT)
    peak = float(np.linalg.norm(tr.x, axis=1).max())
    assert rows[k]["state_peak"] == pytest.approx(peak, rel=SIM_RTOL)
    assert rows[k]["state_direction"] == pytest.approx(w.direction.tolist(), rel=1e-12)


def test_a_bound_the_worst_case_exceeds_contradicts_the_certificate(tmp_path, monkeypatch):
    """A certificate claiming half its error bound is caught by the worst case (ratio ~2)."""
    real = qfi_opt.Schedule.certificate_at

    def halved(self: Any, k: int, alpha: float) -> Any:
        c = real(self, k, alpha)
        return dataclasses.replace(c, error_bound=c.error_bound / 2)

    monkeypatch.setattr(qfi_opt.Schedule, "certificate_at", halved)
    res = _run(tmp_path / "r", speeds=GRID[:2], t_final=2.0)
    assert res.certified and not res.consistent and not res.ok
    assert res.verdict == "Certificate contradicted by simulation"
    assert res.reason == "simulated runs leave a certified bound at v = 5, v = 16"
    wc = res.data["worst_case"]
    assert wc["contradicted"] == [5.0, 16.0]
    assert all(1.9 < r["error_ratio"] <= 2.0 for r in wc["rows"])


def test_simulated_check_against_an_independent_simulation(data, recomputed):
    """The report simulates by the exact discretisation; CVODES gives the same worst ||e||."""
    s = recomputed
    rows = data["simulation"]["rows"]
    assert data["simulation"]["all_ok"] is True
    for k in (0, 3):
        v = float(GRID[k])
        dist = parse_disturbance(SPEC, s.plant_at(v))
        tr = simulate(s.design_at(v), x0=[0.0, 0.0], w=dist, t_final=T_FINAL, dt=DT)
        row = rows[k]
        assert row["v"] == v and row["applies"] is True and row["ok"] is True
        assert row["alpha_disturbance"] == pytest.approx(dist.alpha, rel=1e-12)
        e_max = float(np.max(np.linalg.norm(tr.e, axis=1)))
        assert row["max_error"] == pytest.approx(e_max, rel=SIM_RTOL)
        assert row["error_bound"] == data["speeds"][k]["error_bound"]
        assert 0 < row["error_ratio"] <= 1.0
        # at the gust's own alpha the envelope of eq. (8) is nearly reached: a sharp test
        assert 0.5 < row["sharp_error_ratio"] <= 1.0
        assert row["sharp_state_ratio"] <= 1.0


def test_disturbance_beyond_alpha_is_said(tmp_path, capsys):
    """With alpha below the gust's own rate the certified bounds do not cover the runs, and the
    CLI's line and the page say which alpha is exceeded and by how much."""
    out = tmp_path / "r"
    argv = ["report", "four_wheel_steering", "--speeds", "5:27:3", "--alpha", "1e-7",
            "--t-final", "4", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0  # not covered is not a contradiction: the certificate stands
    stdout = capsys.readouterr().out
    data = json.loads((out / "certificate.json").read_text(encoding="utf-8"))
    sim = data["simulation"]
    assert sim["not_covered"] == [5.0, 16.0, 27.0]
    assert all(not r["applies"] and not r["ok"] for r in sim["rows"])
    assert all("exceeds the certified" in r["reason"] for r in sim["rows"])
    # the 1-cos gust of 2 s: alpha = pi/2 * F_w / (m v), F_w = 1/2 rho CF Ac v_w^2 (paper sec.
    # 5.2, with the report's Ac = 2.2 m^2), largest at the lowest speed v = 5 m/s
    top = math.pi / 2.0 * 0.5 * 1.2258 * 0.7 * 2.2 * 10.0**2 / (1500.0 * 5.0)
    excess = sim["alpha_excess"]
    assert excess["max_alpha"] == pytest.approx(top, rel=1e-12) and excess["max_at"] == 5.0
    assert excess["count"] == 3 and excess["factor"] == pytest.approx(top / 1e-7, rel=1e-12)
    text = (
        f"exceeds the certified alpha = 1e-07 1/s^2 at 3 of 3 speeds: by up to "
        f"{top - 1e-7:.4g} 1/s^2 (alpha of w = {top:.4g} 1/s^2 at v = 5 m/s, "
        f"{top / 1e-7:.3g} times alpha)"
    )
    assert text in sim["coverage"]
    assert f"3 of 3 runs not covered: the disturbance's alpha (sup ||dw/dt||) {text}" in stdout
    page = (out / "report.html").read_text(encoding="utf-8")
    assert "The certified bounds do not cover those runs" in page
    assert f"{top / 1e-7:.3g} times alpha" in page


NONLINEAR_MODEL = """
from dataclasses import dataclass
from typing import Any

from qfi_opt.symbolic import Signal, parameter

NAME = "cubic"
STATES = (Signal("x", "1", "state"),)
INPUTS = (Signal("u", "1", "input"),)
DISTURBANCES = (Signal("w", "1", "disturbance"),)
WEIGHTS = {"Q": [[1.0]], "R": [[1.0]]}


@dataclass(frozen=True)
class Parameters:
    v: float = parameter(1.0, "1/s", "drift", source="test", lower=0.0)


def f(x: Any, u: Any, w: Any, p: Parameters) -> Any:
    return p.v * x[0] - 0.1 * x[0] ** 3 + u[0] + w[0]
"""


def test_nonlinear_model_is_simulated_but_not_covered(tmp_path):
    """A nonlinear f is simulated by the integrator; its certificate is the linearization's."""
    path = tmp_path / "cubic.py"
    path.write_text(NONLINEAR_MODEL, encoding="utf-8")
    res = qfi_opt.report(
        path, [0.5, 1.0, 2.0], alpha=1.0, out=tmp_path / "r", disturbance="sin:amp=0.5",
        t_final=3.0, dt=0.01,
    )  # fmt: skip
    assert res.certified and res.consistent
    assert res.data["metadata"]["simulation"]["method"] == "integrator"
    rows = res.data["simulation"]["rows"]
    assert all(not r["applies"] and not r["ok"] and not r["contradicts"] for r in rows)
    assert all(r["reason"].startswith("the model is nonlinear") for r in rows)
    # the worst case is built on the linearization: run, shown, but not covered either
    worst = res.data["worst_case"]["rows"]
    assert len(worst) == 3 and all(not r["applies"] and not r["contradicts"] for r in worst)


# --- determinism ------------------------------------------------------------------------------
_CREATED = re.compile(r'"created": "[^"]*"')


def test_same_input_gives_the_same_certificate(written, tmp_path, monkeypatch):
    first = (written[0] / "certificate.json").read_text(encoding="utf-8")
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "86400")
    _run(tmp_path / "again")
    second = (tmp_path / "again" / "certificate.json").read_text(encoding="utf-8")
    assert '"created": "1970-01-02T00:00:00Z"' in second
    assert len(_CREATED.findall(first)) == 1  # the time of the run is kept in one field
    assert _CREATED.sub('"created": ""', first) == _CREATED.sub('"created": ""', second)
    # ... and no other field holds a time or this machine's paths
    assert not re.search(r"\d{4}-\d\d-\d\dT\d\d:\d\d", _CREATED.sub("", first))
    for root in {str(Path.home()), str(tmp_path), str(written[0]), os.getcwd()}:
        assert root not in first


def test_source_date_epoch_is_checked(tmp_path, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "yesterday")
    with pytest.raises(InputError, match="SOURCE_DATE_EPOCH"):
        _run(tmp_path / "r", speeds=GRID[:2])
    assert not (tmp_path / "r").exists()


# --- atomic writing -------------------------------------------------------------------------------
def test_existing_folder_refused_before_any_work(tmp_path, monkeypatch):
    out = tmp_path / "r"
    out.mkdir()
    (out / "mine.txt").write_text("keep")

    def no_work(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("work started before the output folder was checked")

    monkeypatch.setattr(run_module, "schedule", no_work)
    with pytest.raises(InputError, match="already exists; pass force=True"):
        _run(out)
    assert [p.name for p in out.iterdir()] == ["mine.txt"]


def test_failure_mid_run_leaves_nothing(tmp_path, monkeypatch):
    def broken(*args: Any, **kwargs: Any) -> None:
        raise RuntimeError("injected failure while plotting")

    monkeypatch.setattr(figures, "plot_responses", broken)
    with pytest.raises(RuntimeError, match="injected"):
        _run(tmp_path / "sub" / "r", speeds=GRID[:2])
    assert list(tmp_path.iterdir()) == []  # no report, no temporary folder, no parent made


def test_interrupt_leaves_nothing(tmp_path, monkeypatch):
    def interrupted(*args: Any, **kwargs: Any) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(figures, "plot_envelope_check", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path / "r", speeds=GRID[:2])
    assert list(tmp_path.iterdir()) == []


def test_sigterm_during_the_cli_run_leaves_nothing(tmp_path, monkeypatch, capsys):
    """SIGTERM unwinds the CLI run: the temporary folder is removed, one line, exit 143."""

    def terminated(*args: Any, **kwargs: Any) -> None:
        os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(figures, "plot_gains", terminated)
    before = signal.getsignal(signal.SIGTERM)
    out = tmp_path / "r"
    code = main(["report", "four_wheel_steering", "--speeds", "5:60:2", "--alpha", "0.1",
                 "--t-final", "2", "--out", str(out)])  # fmt: skip
    assert code == 128 + signal.SIGTERM
    err = capsys.readouterr().err
    assert err == "qfi-opt: interrupted by SIGTERM during report; nothing was written\n"
    assert list(tmp_path.iterdir()) == []
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is restored


def test_force_replaces(tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    (out / "old.txt").write_text("old")
    _run(out, speeds=GRID[:2], t_final=2.0, force=True)
    assert not (out / "old.txt").exists()
    assert (out / "certificate.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]


# --- the command line -----------------------------------------------------------------------------
def test_cli_report(tmp_path, capsys):
    out = tmp_path / "r"
    argv = ["report", "four_wheel_steering", "--speeds", "5:60:3", "--alpha", "0.1",
            "--t-final", "4", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    stdout = capsys.readouterr().out
    assert "four_wheel_steering: 3 speeds, Certified for every v in [5, 60] m/s" in stdout
    assert f"wrote {out}/certificate.json, {out}/report.html" in stdout
    data = json.loads((out / "certificate.json").read_text(encoding="utf-8"))
    assert [r["v"] for r in data["speeds"]] == [5.0, 32.5, 60.0]
    assert data["metadata"]["simulation"]["disturbance"] == SPEC
    # an existing folder: one line, exit 2, nothing changed
    before = (out / "certificate.json").read_bytes()
    assert main(argv) == USAGE
    _one_error_line(capsys.readouterr().err, "already exists; pass --force")
    assert (out / "certificate.json").read_bytes() == before


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--speeds", "5:60", "--alpha", "0.1"], "--speeds expects START:STOP:N"),
        (["--speeds", "60:5:4", "--alpha", "0.1"], "STOP > START"),
        (["--speeds", "0:60:4", "--alpha", "0.1"], "must be > 0"),
        (["--speeds", "5:60:4", "--alpha", "-1"], "alpha"),
        (["--speeds", "5:60:4", "--alpha", "0.1", "--set", "m=-3"], "parameter m"),
        (
            ["--speeds", "5:60:4", "--alpha", "0.1", "--disturbance", "hail:3"],
            "unknown disturbance",
        ),
        (["--speeds", "5:60:4", "--alpha", "0.1", "--t-final", "1", "--dt", "0.3"], "whole number"),
        (["--speeds", "5:60:4", "--alpha", "0.1", "--parameter", "speed"], "no parameter 'speed'"),
    ],
)
def test_cli_errors_are_one_line(tmp_path, capsys, args, match):
    out = tmp_path / "r"
    assert main(["report", "four_wheel_steering", *args, "--out", str(out)]) == USAGE
    _one_error_line(capsys.readouterr().err, match)
    assert not out.exists()


def test_cli_model_without_the_default_disturbance(tmp_path, capsys, user_model_file):
    # a model without a speed parameter, then a scheduled one without a crosswind
    assert main(["report", "scalar_input", "--speeds", "1:2:2", "--alpha", "1", "--out",
                 str(tmp_path / "a")]) == USAGE  # fmt: skip
    _one_error_line(capsys.readouterr().err, "has no parameter 'v'")
    assert main(["report", str(user_model_file), "--parameter", "b", "--speeds", "1:2:2",
                 "--alpha", "1", "--out", str(tmp_path / "b")]) == USAGE  # fmt: skip
    _one_error_line(capsys.readouterr().err, "crosswind")
    assert list(tmp_path.glob("*")) == [user_model_file]


def test_cli_user_model_with_its_own_disturbance(tmp_path, capsys, user_model_file):
    out = tmp_path / "r"
    argv = ["report", str(user_model_file), "--parameter", "b", "--speeds", "1:3:3",
            "--alpha", "1", "--disturbance", "sin:amp=0.5,omega=1", "--t-final", "4",
            "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    data = json.loads((out / "certificate.json").read_text(encoding="utf-8"))
    assert data["metadata"]["model"]["source_kind"] == "file"
    assert data["metadata"]["model"]["source"] == user_model_file.name  # no folders
    assert str(tmp_path) not in (out / "certificate.json").read_text(encoding="utf-8")
    assert data["simulation"]["all_ok"] is True
    capsys.readouterr()


def test_cli_missing_alpha_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["report", "four_wheel_steering", "--speeds", "5:60:4", "--out", str(tmp_path / "r")])
    assert exc.value.code == USAGE
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("qfi-opt report: error: "), err
    assert "--alpha" in err


def test_cli_not_certified_exits_1(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(qfi_opt.Schedule, "certified", property(lambda self: False))
    monkeypatch.setattr(qfi_opt.Schedule, "why_not", lambda self: "[5, 60]: injected reason")
    out = tmp_path / "r"
    argv = ["report", "four_wheel_steering", "--speeds", "5:60:2", "--alpha", "0.1",
            "--t-final", "2", "--out", str(out)]  # fmt: skip
    assert main(argv) == 1
    assert "Not certified: [5, 60]: injected reason" in capsys.readouterr().out
    page = (out / "report.html").read_text(encoding="utf-8")
    assert 'class="verdict bad"' in page and "injected reason" in page
    data = json.loads((out / "certificate.json").read_text(encoding="utf-8"))
    assert data["verdict"]["certified"] is False and data["verdict"]["ok"] is False


# --- the page -------------------------------------------------------------------------------------
def test_html_is_self_contained_and_escaped(written, tmp_path):
    page = (written[0] / "report.html").read_text(encoding="utf-8")
    assert page.index('id="verdict"') < page.index('id="speeds"') < page.index('id="figures"')
    assert "Certified for every v in [5, 60] m/s" in page
    assert "<script" not in page.lower() and "<link" not in page.lower()
    assert "@import" not in page and "url(" not in page
    for attr in re.findall(r'(?:src|href)="([^"]*)"', page):
        assert attr.startswith(("data:image/png;base64,", "#")), attr[:60]
    assert page.count("data:image/png;base64,") == len(report_module.FIGURES)
    assert "@media print" in page
    # text from the model is escaped: a parameter's doc with markup stays text
    model = load_model("four_wheel_steering")
    info = tuple(
        dataclasses.replace(p, doc="<b>mass</b> & more") if p.name == "m" else p
        for p in model.parameter_info
    )
    odd = dataclasses.replace(model, parameter_info=info)
    res = qfi_opt.report(odd, GRID[:2], alpha=ALPHA, out=tmp_path / "odd", t_final=2.0)
    text = (res.out / "report.html").read_text(encoding="utf-8")
    assert "&lt;b&gt;mass&lt;/b&gt; &amp; more" in text and "<b>mass</b>" not in text


class _Page(HTMLParser):
    """What a reader sees of report.html: the data tables (header cells, whether each holds a
    unit matrix, the rows' cells, whether the table is in a <details>, its section), the
    headline cards (label -> value) and the visible text (no CSS)."""

    def __init__(self, page: str) -> None:
        super().__init__()
        self.tables: list[dict[str, Any]] = []
        self.cards: dict[str, str] = {}
        self.text: list[str] = []
        self._tags: list[str] = []
        self._table: dict[str, Any] | None = None
        self._nested = 0  # tables (matrices) inside the current data table
        self._cell: list[str] | None = None
        self._row: list[str] | None = None
        self._card: list[list[str]] | None = None
        self._section = ""
        self.feed(page)

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        cls = (dict(attrs).get("class") or "").split()
        self._tags.append(tag)
        if tag == "h2" and dict(attrs).get("id"):
            self._section = str(dict(attrs)["id"])
        top = self._table is not None and not self._nested
        if tag == "table" and self._table is None and "data" in cls:
            self._table = {"headers": [], "mats": [], "rows": [], "section": self._section,
                           "details": "details" in self._tags}  # fmt: skip
        elif tag == "table" and self._table is not None:
            self._nested += 1
        elif top and tag == "tr" and "tbody" in self._tags:
            self._row = []
        elif top and tag in ("th", "td"):
            self._cell = []
        elif tag == "span" and "mat" in cls and self._cell is not None:
            self._cell.append("\0")  # a unit matrix in a header
        elif tag == "div" and "card" in cls:
            self._card = []
        elif tag == "div" and self._card is not None:
            self._card.append([])

    def handle_endtag(self, tag: str) -> None:
        if tag in self._tags:
            del self._tags[len(self._tags) - 1 - self._tags[::-1].index(tag) :]
        table = self._table
        if tag == "table" and table is not None:
            if self._nested:
                self._nested -= 1
            else:
                self.tables.append(table)
                self._table = None
        elif tag in ("th", "td") and self._cell is not None and table and not self._nested:
            raw = "".join(self._cell)
            text = " ".join(raw.replace("\0", "").split())
            if tag == "th" and self._row is None:
                table["headers"].append(text)
                table["mats"].append("\0" in raw)
            elif self._row is not None:
                self._row.append(text)
            self._cell = None
        elif tag == "tr" and self._row is not None and table is not None and not self._nested:
            table["rows"].append(self._row)
            self._row = None
        elif tag == "div" and self._card is not None and len(self._card) == 2:
            k, v = (" ".join("".join(part).split()) for part in self._card)
            self.cards[k] = v
            self._card = None

    def handle_data(self, data: str) -> None:
        if "style" in self._tags:
            return
        self.text.append(data)
        if self._cell is not None:
            self._cell.append(data)
        if self._card is not None and self._card:
            self._card[-1].append(data)


@pytest.fixture(scope="module")
def page(written: tuple[Path, Any]) -> _Page:
    return _Page((written[0] / "report.html").read_text(encoding="utf-8"))


def test_headline_cards_are_for_the_whole_range(page, data):
    """The cards summarise what is certified on the whole range: the grid points and every
    interval between them (an interval's slowest decay rate is slower than the grid's)."""
    vd = data["verdict"]
    speeds, intervals = data["speeds"], data["intervals"]
    sigma = max(max(r["sigma"] for r in speeds), max(c["sigma"] for c in intervals))
    sigma0 = max(max(r["sigma0"] for r in speeds), max(c["sigma0"] for c in intervals))
    assert vd["sigma"] == sigma and vd["sigma0"] == sigma0
    assert sigma > max(r["sigma"] for r in speeds)  # this grid: an interval is the slowest
    error = max(max(r["error_bound"] for r in speeds), max(c["error_bound"] for c in intervals))
    assert vd["error_bound"] == pytest.approx(error, rel=BOUND_RTOL)
    text = {k: v for k, v in page.cards.items()}

    def shown(x: float, digits: int = 4) -> str:
        return str(render_module.num(x, digits)).replace("<sup>", "").replace("</sup>", "")

    assert text["slowest σ of −L Bw, whole range"] == f"{shown(sigma)} [1/s]"
    assert text["slowest σ0 of A + B K, whole range"] == f"{shown(sigma0)} [1/s]"
    assert text["error bound, whole range"] == f"{shown(vd['error_bound'])} [1/s]"
    assert text["state bound, whole range"] == f"{shown(vd['state_bound'])} [rad, rad/s]"
    wc = data["worst_case"]["error_ratio"]
    assert text["worst case / error bound, every grid speed"] == (
        f"{shown(wc['min'], 8)} – {shown(wc['max'], 8)}"
    )


#: Columns that hold names, flags or text, not quantities (no unit).
UNITLESS = {"parameter", "value", "unit", "meaning", "source", "pieces", "B Kw + Bw = 0",
            "verified", "reason", "inside"}  # fmt: skip


def test_every_column_has_its_unit(page):
    """A quantity's header names its unit ("[1/s]", "[1]" for a ratio) or, for a gain, holds
    the matrix of its entries' units; the margins are two labelled columns."""
    assert {t["section"] for t in page.tables} == {
        "summary",
        "speeds",
        "intervals",
        "tightness",
        "simulation",
    }
    for t in page.tables:
        for head, mat in zip(t["headers"], t["mats"], strict=True):
            if head not in UNITLESS:
                assert mat or re.search(r"\[[^\]]+\]$", head), (t["section"], head)
    speeds = next(t for t in page.tables if t["section"] == "speeds")
    assert "margin of −L Bw [1/s]" in speeds["headers"]
    assert "margin of A + B K [1/s]" in speeds["headers"]
    assert [h for h, m in zip(speeds["headers"], speeds["mats"], strict=True) if m] == [
        "K1s1s", "Kwrad srad s", "L1/(s rad)1/rad"
    ]  # fmt: skip
    # the parameter table states each parameter's unit
    params = next(t for t in page.tables if t["section"] == "summary")
    assert {r[0]: r[2] for r in params["rows"]}["Ac"] == "m2"  # m<sup>2</sup>


def test_long_tables_are_collapsed_worst_rows_first(page, data):
    """Every table of the grid is in a <details>; the grid table's rows run from the largest
    error bound down (all verified), the simulated check's from the largest ratio down."""
    for name in ("speeds", "intervals", "tightness", "simulation"):
        assert next(t for t in page.tables if t["section"] == name)["details"], name
    speeds = next(t for t in page.tables if t["section"] == "speeds")
    order = [float(r[0]) for r in speeds["rows"]]
    want = [r["v"] for r in sorted(data["speeds"], key=lambda r: -r["error_bound"])]
    assert order == want and order != sorted(order)
    sim = next(t for t in page.tables if t["section"] == "simulation")
    want = [r["v"] for r in sorted(data["simulation"]["rows"], key=lambda r: -r["error_ratio"])]
    assert [float(r[0]) for r in sim["rows"]] == want
    assert "All 6 grid speeds: not verified first, then the largest error bound first" in "".join(
        page.text
    )


def _keys(obj: Any) -> set[str]:
    if isinstance(obj, dict):
        return set(obj) | set().union(*(_keys(v) for v in obj.values()))
    if isinstance(obj, list):
        return set().union(*(_keys(v) for v in obj)) if obj else set()
    return set()


def test_the_decay_rate_is_sigma_not_beta(page, data):
    """beta is the sideslip angle of the 4WS; the decay rate is sigma in the page and the
    JSON, the paper's symbol beta noted once."""
    assert not {"beta", "beta0"} & _keys(data)
    assert {"sigma", "sigma0"} <= _keys(data)
    text = " ".join(" ".join(page.text).split())
    assert text.count("β") == 2  # "the paper's β in Theorem 1: renamed here because β is ..."
    assert "σ is the certified decay rate, the paper's β in Theorem 1" in text
    # "beta" only as the name of the state (the sideslip angle, in the list of signals)
    assert re.findall(r"\bbeta\b\s*\S*", text) == ["beta [rad]"]


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name)
        if found:
            return found
    return "/usr/bin/chromium" if os.access("/usr/bin/chromium", os.X_OK) else None


def _browser() -> str:
    exe = _chromium()
    if exe is None:
        reason = "no chromium found (apt-get install chromium; .ci/run installs it)"
        if os.environ.get("QFI_REQUIRE_BROWSER") == "1":
            pytest.fail(f"QFI_REQUIRE_BROWSER=1 but {reason}")
        pytest.skip(reason)
    return exe


#: Runs a program with two file descriptors (given by number) as its fds 3 and 4, where
#: chromium's --remote-debugging-pipe expects its command and answer pipes.
_ON_FDS_3_4 = (
    "import os, sys; fds = [os.dup(int(x)) for x in sys.argv[1:3]]; "
    "[os.dup2(fd, k) for fd, k in zip(fds, (3, 4))]; "
    "[os.set_inheritable(k, True) for k in (3, 4)]; os.execv(sys.argv[3], sys.argv[3:])"
)


class _DevTools:
    """Headless chromium driven through its DevTools protocol over a pipe
    (``--remote-debugging-pipe``: commands on the browser's fd 3, answers and events on fd 4, JSON
    messages separated by NUL bytes), with one page attached."""

    def __init__(self, exe: str, profile: Path) -> None:
        cmd_r, self._cmd = os.pipe()
        self._out, out_w = os.pipe()
        flags = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--remote-debugging-pipe", f"--user-data-dir={profile}"]  # fmt: skip
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _ON_FDS_3_4, str(cmd_r), str(out_w), exe, *flags, "about:blank"],
            pass_fds=(cmd_r, out_w),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        os.close(cmd_r)
        os.close(out_w)
        self._buf, self._id, self.events = b"", 0, []
        self._session: str | None = None
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        self._session = self.call("Target.attachToTarget", targetId=target, flatten=True)[
            "sessionId"
        ]
        for domain in ("Page", "Runtime", "Log"):
            self.call(f"{domain}.enable")
        self.call("Emulation.setScrollbarsHidden", hidden=True)

    def _message(self) -> dict[str, Any]:
        import select

        while b"\0" not in self._buf:
            ready, _, _ = select.select([self._out], [], [], BROWSER_TIMEOUT)
            chunk = os.read(self._out, 1 << 20) if ready else b""
            if not chunk:
                raise AssertionError("chromium did not answer (closed or timed out)")
            self._buf += chunk
        msg, _, self._buf = self._buf.partition(b"\0")
        out: dict[str, Any] = json.loads(msg)
        return out

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self._id += 1
        msg: dict[str, Any] = {"id": self._id, "method": method, "params": params}
        if self._session is not None:
            msg["sessionId"] = self._session
        os.write(self._cmd, json.dumps(msg).encode() + b"\0")
        while True:
            got = self._message()
            if got.get("id") == self._id:
                assert "error" not in got, (method, got["error"])
                result: dict[str, Any] = got["result"]
                return result
            self.events.append(got)

    def open(self, url: str, width: int, height: int = 900) -> None:
        """Load ``url`` in a viewport ``width`` CSS pixels wide; returns after its load event."""
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height,
                  deviceScaleFactor=1, mobile=False)  # fmt: skip
        self.events.clear()
        self.call("Page.navigate", url=url)
        while not any(e.get("method") == "Page.loadEventFired" for e in self.events):
            self.events.append(self._message())

    def console(self) -> list[str]:
        """The page's console messages, uncaught exceptions and log entries since it opened."""
        out = []
        for e in self.events:
            p = e.get("params", {})
            if e.get("method") == "Runtime.consoleAPICalled":
                out.append(" ".join(str(a.get("value", a.get("description"))) for a in p["args"]))
            elif e.get("method") == "Runtime.exceptionThrown":
                d = p["exceptionDetails"]
                out.append(f"{d.get('text')} {d.get('exception', {}).get('description', '')}")
            elif e.get("method") == "Log.entryAdded":
                out.append(f"{p['entry']['level']}: {p['entry']['text']}")
        return out

    def evaluate(self, expression: str) -> Any:
        res = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        assert "exceptionDetails" not in res, res
        return res["result"].get("value")

    def screenshot(self, png: Path) -> None:
        """The whole page (not only the viewport) as a PNG file."""
        size = self.call("Page.getLayoutMetrics")["cssContentSize"]
        clip = {"x": 0, "y": 0, "width": size["width"], "height": size["height"], "scale": 1}
        shot = self.call("Page.captureScreenshot", format="png", captureBeyondViewport=True,
                         clip=clip)  # fmt: skip
        png.write_bytes(base64.b64decode(shot["data"]))

    def close(self) -> None:
        try:
            self.call("Browser.close")
        except AssertionError:
            pass
        try:
            self.proc.wait(timeout=BROWSER_TIMEOUT)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._cmd)
        os.close(self._out)


#: The page's layout as the browser computes it (evaluated in the page): the document's width
#: against the viewport's, each figure (loaded, drawn, inside the viewport) and the brackets of
#: the first matrix (its ::before draws the left bracket: top, left and bottom rules, no right).
_LAYOUT = """JSON.stringify({
  scrollWidth: document.documentElement.scrollWidth,
  innerWidth: window.innerWidth,
  figures: [...document.querySelectorAll("figure img")].map(img => ({
    alt: img.alt, loaded: img.complete && img.naturalWidth > 0,
    width: img.getBoundingClientRect().width, right: img.getBoundingClientRect().right})),
  bracket: (() => { const s = getComputedStyle(document.querySelector(".mat"), "::before");
    return [s.borderTopWidth, s.borderLeftWidth, s.borderBottomWidth, s.borderRightWidth]; })(),
})"""
#: The viewport widths the page is checked at: a desktop and a phone.
WIDTHS = (1280, 400)


def _pdf_pages(b: _DevTools) -> int:
    """Pages of the page printed to PDF (counted in the PDF's page objects)."""
    data = base64.b64decode(b.call("Page.printToPDF", displayHeaderFooter=False)["data"])
    return len(re.findall(rb"/Type\s*/Page[^s]", data))


def _check_layout(b: _DevTools, width: int) -> None:
    """No horizontal overflow (with the tables collapsed and open), every figure drawn."""
    layout = json.loads(b.evaluate(_LAYOUT))
    assert layout["innerWidth"] == width
    assert layout["scrollWidth"] <= width, layout
    assert [f["alt"] for f in layout["figures"]] == [c for _, c in report_module.FIGURES]
    for fig in layout["figures"]:
        assert fig["loaded"] and 0.5 * width < fig["width"] and fig["right"] <= width, fig
    assert layout["bracket"] == ["1px", "1px", "1px", "0px"], layout["bracket"]
    b.evaluate("document.querySelectorAll('details').forEach(d => { d.open = true; })")
    opened = json.loads(b.evaluate(_LAYOUT))
    assert opened["scrollWidth"] <= width, opened  # wide tables scroll inside their box


def _check_screenshot(png: Path, width: int) -> None:
    import matplotlib.image

    img = matplotlib.image.imread(png)[..., :3]
    assert img.shape[1] == width and img.shape[0] > 2000, img.shape
    assert img.std() > 0.05  # not blank
    colours = np.unique((img.reshape(-1, 3) * 255).round().astype(np.uint8), axis=0)
    assert len(colours) > 500  # text, tables and figures, not a flat page
    # the verdict's green box is drawn near the top of the page
    top = img[: 450 if width > 800 else 900]
    green = np.all(np.abs(top - OK_BG) < 0.02, axis=2)
    assert green.mean() > 0.05, green.mean()


def test_page_in_a_headless_browser(written, tmp_path):
    """report.html in Debian's chromium at a desktop and a phone width (DevTools protocol):
    no console message, no horizontal overflow, every figure drawn, the matrices in brackets,
    the collapsed tables printed open, and a screenshot of the whole page at each width (kept
    in $QFI_SCREENSHOTS when set).

    The console check is first run on a page with a known console error and an uncaught
    exception, which must be found; that the page loads nothing from the network is checked
    on its source (test_html_is_self_contained_and_escaped).
    """
    exe = _browser()
    probe = tmp_path / "probe.html"
    probe.write_text(
        '<!DOCTYPE html><html><body><p>probe</p><script>console.error("probe-error");'
        "no_such_function();</script></body></html>",
        encoding="utf-8",
    )
    keep = os.environ.get("QFI_SCREENSHOTS")
    b = _DevTools(exe, tmp_path / "profile")
    try:
        b.open(probe.as_uri(), width=800)
        found = b.console()
        assert any("probe-error" in m for m in found), found
        assert any("no_such_function" in m for m in found), found
        # printed, the collapsed tables are open (report.css: details::details-content)
        b.open((written[0] / "report.html").resolve().as_uri(), width=WIDTHS[0])
        collapsed = _pdf_pages(b)
        b.evaluate("document.querySelectorAll('details').forEach(d => { d.open = true; })")
        assert collapsed == _pdf_pages(b) and collapsed >= 3
        for width in WIDTHS:
            b.open((written[0] / "report.html").resolve().as_uri(), width=width)
            assert b.console() == []
            png = tmp_path / f"report-{width}.png"
            b.screenshot(png)
            _check_screenshot(png, width)
            _check_layout(b, width)
            if keep:
                Path(keep).mkdir(parents=True, exist_ok=True)
                shutil.copy(png, Path(keep) / png.name)
    finally:
        b.close()
