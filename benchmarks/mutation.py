"""Mutation testing of the proof layer: do the tests notice when a proof step is broken?

Two passes per target module (not run in CI: a full run takes hours on 2 cores):

1. **mutmut** (the ``dev`` extra) mutates every statement of the target's proof functions
   (operators swapped, numbers changed, comparisons flipped, arguments dropped, ...) and runs
   the target's tests against each mutant (forked, only the tests that reach the mutated
   function). A mutant that no test kills *survives*.
2. **constants**: mutmut leaves module-level constants alone, so each rounding constant of the
   target (``U``, ``TINY``, ``_REL``, ``_UP``, ...) is set to 0, then to 1/2, 1/4, ... of its
   value (``SHRINKS``) until a test fails, and the target's tests are run on each copy (one
   pytest process each): how far a constant can shrink before the tests notice.

The work happens in a copy of the repository (``--workdir``, default in the system temp
folder; kept between runs, so a re-run only redoes what changed). Survivors are printed with
their diff and written to ``<workdir>/<target>/survivors.txt``; benchmarks/README.md lists the
survivors of the last full run with why each is equivalent or harmless.

Usage (from the repository root)::

    python benchmarks/mutation.py                    # every target, both passes
    python benchmarks/mutation.py verify certify     # some targets
    python benchmarks/mutation.py --constants-only interval
    python benchmarks/mutation.py --list             # the targets and their tests
    python benchmarks/mutation.py certify --mutants 'qfi_opt.certify.x_verify_decay*'
                                                     # some of a target's mutants (mutmut names)

Runs under ``nice`` with one mutant at a time (the machine is shared).
"""

from __future__ import annotations

import os
import sys

# This script's folder first on sys.path, so that `_common` is found however the script is started.
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

# Before numpy (in the pytest runs too, which inherit the environment): single-threaded BLAS.
from _common import print_machine  # noqa: I001

import argparse
import fnmatch
import re
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Target:
    """Proof modules, the mutants of them to run and the tests that guard them.

    ``mutants``: mutmut's names of the functions to mutate (fnmatch patterns, e.g.
    ``qfi_opt.certify.x_verify_decay*``; empty: every function of ``sources``); ``constants``:
    (file, name) of the module-level rounding constants.
    """

    sources: tuple[str, ...]
    tests: tuple[str, ...]
    mutants: tuple[str, ...] = field(default=())
    constants: tuple[tuple[str, str], ...] = field(default=())


_CERTIFY_FUNCTIONS = (
    # the decay proof and its balanced coordinates
    "verify_decay",
    "_estimate",
    "_balance",
    "_similar",
    "_unbalance",
    # the decay search (candidates only: each is proven by verify_decay afterwards)
    "decay_bounds",
    "_decay_bounds",
    "decay_bound",
    "lyapunov_many",
    "_abscissa",
    "_search",
    "_shifted_lyapunov",
    "_refine",
    "_lmi_search",
    "_balancing",
    # the invariant ellipsoid
    "ellipsoid_Q",
    "ellipsoid_bounds",
    "_ellipsoid_bounds",
    "verify_ellipsoid",
    # the L1 bounds
    "_inf_norm_upper",
    "_expm_step",
    "l1_gains",
    "_l1_entrywise",
    # the certificate
    "certify_arrays",
    "_tight_gains",
    "_residual_is_zero",
    "_residual_bounds",
    "_error_l1",
    "_times",
    "_checked_alpha",
    "_state_bounds",
    "certify",
)
_CERTIFY_METHODS = (
    ("DecayBound", "ratio"),
    ("DecayBound", "envelope"),
    ("DecayBound", "as_dict"),
    ("CertificateArrays", "state_gain"),
    ("DecayBounds", "ratio"),
    ("DecayBounds", "at"),
    ("DecayBounds", "better"),
    ("DecayBounds", "merge"),
    ("DecayBounds", "single"),
    ("_DecaySearch", "__init__"),
    ("_DecaySearch", "__call__"),
    ("Certificate", "error_envelope"),
    ("Certificate", "state_envelope"),
    ("Certificate", "summary"),
)
#: How mutmut joins a class and its method in a mutant's name.
SEP = "\u01c1"

_LMI_FUNCTIONS = (
    "raise_for_status",
    "_scale",
    "_sym",
    "decay_lmi",
    "observer_gains",
    "observer_gain_lmi",
    "state_feedback_gains",
    "state_feedback_lmi",
    "ellipsoid_lmi",
    "common_lyapunov",
    "common_observer_gain",
    "_solve_plain",
    "vertex_decay_lmi",
    "vertex_ellipsoid_lmi",
)
_PLANT_FUNCTIONS = (
    # the assumption checks, then the input checks
    "check_stabilizable",
    "_balanced_pair",
    "_unit_columns",
    "check_matching",
    "as_matrix",
    "_flat_column",
    "matching_gain",
)
_SDP_FUNCTIONS = ("_cone_rows", "soc_transform", "small_psd_as_soc", "run_clarabel")
_SDP_METHODS = tuple(
    ("BatchSDP", m)
    for m in (
        "__init__",
        "_read_tensor",
        "_check_map",
        "_matches",
        "_pass_small_psd_as_soc",
        "_probe_map",
        "_unpack_map",
        "_set",
        "_data_at",
        "_unpack",
        "_theta",
        "solve",
        "_solve_blocks",
    )
)

TARGETS: dict[str, Target] = {
    "verify": Target(
        ("qfi_opt/verify.py",),
        ("tests/test_proof_verify.py", "tests/test_verify.py"),
        constants=(("qfi_opt/verify.py", "U"), ("qfi_opt/verify.py", "TINY")),
    ),
    "certify": Target(
        ("qfi_opt/certify.py",),
        (
            "tests/test_proof_certify.py",
            "tests/test_proof_envelopes.py",
            "tests/test_proof_lmi.py",
            "tests/test_proof_l1.py",
            "tests/test_proof_decay_search.py",
        ),
        mutants=tuple(f"qfi_opt.certify.x_{f}__mutmut_*" for f in _CERTIFY_FUNCTIONS)
        + tuple(f"qfi_opt.certify.x{SEP}{c}{SEP}{m}__mutmut_*" for c, m in _CERTIFY_METHODS),
        constants=(("qfi_opt/verify.py", "UP"),),
    ),
    "interval": Target(
        ("qfi_opt/interval.py",),
        # test_robust_interval: the only tests that reach BoxFunction (the box path)
        (
            "tests/test_proof_interval.py",
            "tests/test_proof_interval_ops.py",
            "tests/test_proof_interval_margins.py",
            "tests/test_robust_interval.py",
            "tests/test_audit.py",
        ),
        constants=(
            ("qfi_opt/interval.py", "_REL"),
            ("qfi_opt/interval.py", "_ABS"),
            ("qfi_opt/interval.py", "_U"),
        ),
    ),
    "schedule": Target(
        (
            "qfi_opt/schedule/enclosure.py",
            "qfi_opt/schedule/intervals.py",
            "qfi_opt/schedule/matching.py",
            "qfi_opt/schedule/time_varying.py",
            "qfi_opt/schedule/core.py",
        ),
        (
            "tests/test_proof_schedule.py",
            "tests/test_proof_schedule_enclosure.py",
            "tests/test_proof_schedule_intervals.py",
            "tests/test_proof_schedule_matching.py",
            "tests/test_proof_schedule_time_varying.py",
            "tests/test_audit.py",
        ),
        mutants=(
            "qfi_opt.schedule.enclosure.*",
            "qfi_opt.schedule.intervals.*",
            "qfi_opt.schedule.matching.*",
            "qfi_opt.schedule.time_varying.*",
            f"qfi_opt.schedule.core.x{SEP}Schedule{SEP}certified__mutmut_*",
            f"qfi_opt.schedule.core.x{SEP}Schedule{SEP}interval_*",
        ),
        constants=(("qfi_opt/schedule/enclosure.py", "_U"),),
    ),
    "lmi": Target(
        ("qfi_opt/lmi.py", "qfi_opt/sdp.py"),
        # test_proof_sdp and test_midsize build BatchSDPs of their own: the templates of the LMIs
        # are cached before a mutant is switched on, so only these reach BatchSDP.__init__'s steps
        ("tests/test_proof_lmi.py", "tests/test_proof_sdp.py", "tests/test_midsize.py"),
        mutants=(
            *(f"qfi_opt.lmi.x_{f}__mutmut_*" for f in _LMI_FUNCTIONS),
            f"qfi_opt.lmi.x{SEP}SolveStats{SEP}as_dict__mutmut_*",
            *(f"qfi_opt.sdp.x_{f}__mutmut_*" for f in _SDP_FUNCTIONS),
            *(f"qfi_opt.sdp.x{SEP}{c}{SEP}{m}__mutmut_*" for c, m in _SDP_METHODS),
            f"qfi_opt.sdp.x{SEP}BatchResult{SEP}ok__mutmut_*",
        ),
        constants=(("qfi_opt/lmi.py", "DELTA"),),
    ),
    "l1_bound": Target(
        ("qfi_opt/l1_bound.py",),
        ("tests/test_proof_l1.py", "tests/test_proof_l1_rounding.py"),
        constants=(("qfi_opt/verify.py", "UP"),),
    ),
    "direction_bound": Target(
        ("qfi_opt/direction_bound.py",),
        # test_direction_bound: the rotating response, random plants and certify(tight=True)
        ("tests/test_proof_direction_bound.py", "tests/test_direction_bound.py"),
    ),
    "plant": Target(
        ("qfi_opt/plant.py",),
        ("tests/test_proof_plant.py", "tests/test_plant.py"),
        mutants=(
            *(f"qfi_opt.plant.x_{f}__mutmut_*" for f in _PLANT_FUNCTIONS),
            f"qfi_opt.plant.x{SEP}LinearPlant{SEP}__post_init____mutmut_*",
        ),
        constants=(("qfi_opt/plant.py", "BALANCE_SWEEPS"),),
    ),
}


def copy_repo(dest: Path) -> None:
    """The repository's files (tracked and untracked, not ignored) copied into ``dest``."""
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard"],
        cwd=ROOT,
        check=True,
        capture_output=True,
        text=True,
    ).stdout.split()
    for name in files:
        src, dst = ROOT / name, dest / name
        if not src.is_file():
            continue
        dst.parent.mkdir(parents=True, exist_ok=True)
        if not dst.exists() or dst.read_bytes() != src.read_bytes():
            shutil.copy2(src, dst)


def _toml_list(items: tuple[str, ...]) -> str:
    return "[" + ", ".join(f'"{x}"' for x in items) + "]"


def mutmut_config(target: Target) -> str:
    return (
        "\n[tool.mutmut]\n"
        'source_paths = ["qfi_opt/"]\n'
        f"only_mutate = {_toml_list(target.sources)}\n"
        f"pytest_add_cli_args_test_selection = {_toml_list(target.tests)}\n"
        'pytest_add_cli_args = ["-p", "no:cacheprovider", "-q", "-x"]\n'
        "timeout_multiplier = 30.0\n"
    )


def nice(cmd: list[str]) -> list[str]:
    return ["nice", "-n", "19", *cmd] if shutil.which("nice") else cmd


def run_mutmut(name: str, target: Target, work: Path, only: list[str] | None = None) -> list[str]:
    """Run mutmut on the target (``only``: just the mutants matching these names); return the
    survivors' names."""
    pyproject = work / "pyproject.toml"
    text = pyproject.read_text().split("\n[tool.mutmut]\n")[0]
    pyproject.write_text(text + mutmut_config(target))
    patterns = list(only or target.mutants)
    t0 = time.perf_counter()
    log = work / "mutmut.log"
    with log.open("w") as out:
        subprocess.run(
            nice([sys.executable, "-m", "mutmut", "run", "--max-children", "1", *patterns]),
            cwd=work,
            stdout=out,
            stderr=subprocess.STDOUT,
            check=False,
        )
    print(f"[{name}] mutmut run: {time.perf_counter() - t0:.0f} s (log: {log})")
    progress = re.findall(
        r"(\d+)/(\d+)\s+\S+ (\d+) \S+ (\d+)\s+\S+ (\d+)\s+\S+ (\d+)\s+\S+ (\d+)", log.read_text()
    )
    if progress:
        done, total, killed, no_tests, timeout, suspicious, survived = progress[-1]
        print(
            f"[{name}] {done}/{total} mutants: {killed} killed, {survived} survived, "
            f"{no_tests} without tests, {timeout} timeouts, {suspicious} suspicious"
        )
    res = subprocess.run(
        [sys.executable, "-m", "mutmut", "results"],
        cwd=work,
        capture_output=True,
        text=True,
        check=False,
    ).stdout
    modules = [src.removesuffix(".py").replace("/", ".") + "." for src in target.sources]
    survivors, counts = [], {}
    for line in res.splitlines():
        m = re.match(r"\s*(\S+): (.+)$", line)
        if not m:
            continue
        mutant = m.group(1)
        if patterns:
            if not any(fnmatch.fnmatch(mutant, p) for p in patterns):
                continue
        elif not mutant.startswith(tuple(modules)):
            continue
        counts[m.group(2)] = counts.get(m.group(2), 0) + 1
        if m.group(2) in ("survived", "no tests", "timeout", "suspicious"):
            survivors.append(m.group(1))
    print(f"[{name}] not killed: {counts}")
    return survivors


def describe(work: Path, mutant: str) -> str:
    diff = subprocess.run(
        [sys.executable, "-m", "mutmut", "show", mutant],
        cwd=work,
        capture_output=True,
        text=True,
        check=False,
    ).stdout
    lines = [ln for ln in diff.splitlines() if ln[:2] in ("- ", "+ ")]
    return "\n".join(["  " + ln for ln in lines])


#: The shrink factors tried on a rounding constant, in order, until a test fails.
SHRINKS = (2, 4, 8, 16, 64, 256)


def constant_variants(source: str, const: str) -> list[tuple[str, str]]:
    """(label, patched source): ``const`` removed, then shrunk by each of SHRINKS in turn.

    An inflation factor written ``1.0 + e`` is removed as 1.0 and shrunk as 1.0 + e / k; any
    other constant is removed as 0 and shrunk as its value / k (an integer count: // k).
    """
    pat = re.compile(rf"^({re.escape(const)}(?:: [^=]+)? = )(.+?)(\s*#.*)?$", re.M)
    m = pat.search(source)
    if m is None:
        raise SystemExit(f"constant {const} not found")
    expr = m.group(2)
    if expr.replace(" ", "").startswith("1.0+"):
        variants = [("= 1 (no inflation)", "1.0")]
        variants += [(f"inflation / {k}", f"1.0 + (({expr}) - 1.0) / {k}") for k in SHRINKS]
    elif re.fullmatch(r"\d+", expr):
        variants = [("= 0", "0")] + [(f"// {k}", f"({expr}) // {k}") for k in SHRINKS]
    else:
        variants = [("= 0", "0")] + [(f"/ {k}", f"({expr}) / {k}") for k in SHRINKS]
    return [
        (f"{const} {label}", source[: m.start(2)] + new + source[m.end(2) :])
        for label, new in variants
    ]


def run_tests(target: Target, work: Path) -> bool:
    """Whether the target's tests pass on the copy in ``work`` (one pytest process)."""
    pytest = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider"]
    proc = subprocess.run(
        nice([*pytest, *target.tests]),
        cwd=work,
        capture_output=True,
        text=True,
        check=False,
        env={**os.environ, "PYTHONPATH": str(work)},
    )
    return proc.returncode == 0


def run_constants(name: str, target: Target, work: Path) -> list[str]:
    """Each rounding constant removed, then shrunk further and further until a test fails (how
    much room the tests leave it); return the variants no test noticed."""
    survived = []
    for source, const in target.constants:
        path = work / source
        original = path.read_text()
        removed, *shrunk = constant_variants(original, const)
        try:
            for i, (label, patched) in enumerate([removed, *shrunk]):
                path.write_text(patched)
                t0 = time.perf_counter()
                passed = run_tests(target, work)
                verdict = "SURVIVED" if passed else "killed"
                print(f"[{name}] {label}: {verdict} ({time.perf_counter() - t0:.0f} s)")
                if passed:
                    survived.append(label)
                elif i > 0:
                    break  # the first shrink that a test notices: smaller ones are not tried
        finally:
            path.write_text(original)
    return survived


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("targets", nargs="*", help=f"of {', '.join(TARGETS)} (default: all)")
    ap.add_argument(
        "--workdir", type=Path, default=Path(tempfile.gettempdir()) / "qfi_opt_mutation"
    )
    ap.add_argument("--constants-only", action="store_true")
    ap.add_argument("--mutmut-only", action="store_true")
    ap.add_argument("--list", action="store_true")
    ap.add_argument(
        "--mutants", nargs="+", metavar="PATTERN", help="only these mutants (mutmut's names)"
    )
    args = ap.parse_args(argv)
    if args.list:
        for name, t in TARGETS.items():
            consts = ", ".join(c for _, c in t.constants)
            print(f"{name}: {', '.join(t.sources)}; tests {', '.join(t.tests)}; constants {consts}")
        return 0
    names = args.targets or list(TARGETS)
    unknown = [n for n in names if n not in TARGETS]
    if unknown:
        ap.error(f"unknown targets {unknown}; choose from {list(TARGETS)}")
    print_machine(("mutmut", "numpy", "scipy"), lqr_backend=False)
    print(f"load: {os.getloadavg()}")
    for name in names:
        target = TARGETS[name]
        work = args.workdir / name
        work.mkdir(parents=True, exist_ok=True)
        copy_repo(work)
        report = []
        if not args.constants_only:
            for mutant in run_mutmut(name, target, work, args.mutants):
                report.append(f"{mutant}\n{describe(work, mutant)}")
        if not args.mutmut_only:
            report += [f"constant {label}" for label in run_constants(name, target, work)]
        (work / "survivors.txt").write_text("\n".join(report) + "\n")
        print(f"[{name}] {len(report)} survivors ({work / 'survivors.txt'}):")
        print("\n".join(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
