"""Packaging: the built-in models ship as the subpackage qfi_opt.models, never as a top-level
package ``models`` (which would clash with every other project's ``models``)."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BUILD_TIMEOUT = 60  # s; a pure-Python build of this size takes a few seconds
MODEL_FILES = (
    "qfi_opt/models/__init__.py",
    "qfi_opt/models/four_wheel_steering.py",
    "qfi_opt/models/scalar_input.py",
)
REPORT_TEMPLATES = (
    "qfi_opt/report/templates/report.html.j2",
    "qfi_opt/report/templates/report.css",
)


def _can_build_wheels() -> str | None:
    """None when pip can build a wheel without build isolation, else the reason it cannot."""
    if importlib.util.find_spec("setuptools") is None:
        return "setuptools is not installed in the test environment"
    import setuptools

    major_minor = tuple(int(p) for p in setuptools.__version__.split(".")[:2])
    # setuptools >= 70.1 has bdist_wheel built in; older ones need the `wheel` package
    if major_minor < (70, 1) and importlib.util.find_spec("wheel") is None:
        return (
            f"setuptools {setuptools.__version__} needs the 'wheel' package for bdist_wheel, "
            f"and it is not installed (pip install wheel, or setuptools >= 70.1)"
        )
    return None


def _copy_sources(dest: Path) -> Path:
    """The files a build reads, copied so that the build writes nothing into the checkout."""
    dest.mkdir()
    for item in ("pyproject.toml", "README.md", "qfi_opt", "models"):
        if (REPO / item).is_dir():
            shutil.copytree(
                REPO / item, dest / item, ignore=shutil.ignore_patterns("__pycache__", "*.pyc")
            )
        elif (REPO / item).exists():
            shutil.copy2(REPO / item, dest / item)
    return dest


def _check_layout(names: set[str]) -> None:
    for f in MODEL_FILES:
        assert f in names, f"{f} missing from the package: {sorted(names)}"
    top_level = {n.split("/")[0] for n in names}
    assert "models" not in top_level, "a top-level package 'models' is installed"
    assert "tests" not in top_level and "benchmarks" not in top_level
    assert "qfi_opt/py.typed" in names
    assert "qfi_opt/certificate.schema.json" in names  # the report's JSON Schema is package data
    for f in REPORT_TEMPLATES:  # the page's template and style sheet, package data too
        assert f in names, f"{f} missing from the package"


@pytest.mark.skipif(_can_build_wheels() is not None, reason=str(_can_build_wheels()))
def test_wheel_contents(tmp_path):
    # build from a copy of the checkout: an in-tree build would leave build/ and *.egg-info there
    src = _copy_sources(tmp_path / "src")
    dist = tmp_path / "dist"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "--no-cache-dir",
            "-q",
            "-w",
            str(dist),
            str(src),
        ],
        capture_output=True,
        text=True,
        timeout=BUILD_TIMEOUT,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    wheels = list(dist.glob("qfi_opt-*.whl"))
    assert len(wheels) == 1
    with zipfile.ZipFile(wheels[0]) as zf:
        names = set(zf.namelist())
        dist_info = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
        assert dist_info and "qfi-opt = qfi_opt.cli:run" in zf.read(dist_info[0]).decode()
    _check_layout({n for n in names if ".dist-info/" not in n})


def test_built_tree_layout_and_import(tmp_path):
    """What setuptools puts in the wheel, by its build_py step on a copy of the sources (needs no
    `wheel` package), and that the built tree finds its models without the source checkout."""
    src = _copy_sources(tmp_path / "src")
    out = tmp_path / "lib"
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            "from setuptools import setup; setup()",
            "-q",
            "build_py",
            "--build-lib",
            str(out),
        ],
        cwd=src,
        capture_output=True,
        text=True,
        timeout=BUILD_TIMEOUT,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    names = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()}
    _check_layout(names)
    # import the built tree (not the editable checkout) from an unrelated directory
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); import qfi_opt, qfi_opt.models;"
        "assert qfi_opt.__file__.startswith(sys.argv[1]), qfi_opt.__file__;"
        "assert qfi_opt.models.__file__.startswith(sys.argv[1]), qfi_opt.models.__file__;"
        "print(','.join(qfi_opt.builtin_models()));"
        "p = qfi_opt.load_model('four_wheel_steering', v=20.0).linearize(); print(p.Bw[1, 0]);"
        # the report's page renders from the templates in the built tree
        "r = qfi_opt.report('four_wheel_steering', [5.0, 60.0], alpha=0.1, out='r', t_final=1.0);"
        "page = (r.out / 'report.html').read_text(encoding='utf-8');"
        "assert page.count('data:image/png;base64,') == 4 and 'id=\"verdict\"' in page"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    run = subprocess.run(
        [sys.executable, "-c", code, str(out)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=BUILD_TIMEOUT,
        check=False,
        env=env,
    )
    assert run.returncode == 0, run.stderr
    models, bw = run.stdout.split()
    assert set(models.split(",")) >= {"four_wheel_steering", "scalar_input"}
    assert float(bw) == pytest.approx(1500 * 20.0 * 0.2 / 6000)  # eq. (26): m v lw / Iz


def test_pyproject_declares_the_layout():
    cfg = tomllib.loads((REPO / "pyproject.toml").read_text())
    tool = cfg["tool"]["setuptools"]
    assert "models" not in tool["packages"]
    assert tool["package-dir"]["qfi_opt.models"] == "models"
    assert cfg["project"]["scripts"]["qfi-opt"] == "qfi_opt.cli:run"
