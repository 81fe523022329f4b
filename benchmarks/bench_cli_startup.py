"""How fast ``qfi-opt --help`` and an argument error answer, against the interpreter's own start.

The command line imports CasADi, cvxpy, SciPy and matplotlib only inside the commands that need
them, so ``--help`` and a mistyped option cost about what starting Python does. Each case runs as
a fresh process (``python -m qfi_opt ...``), ``--repeats`` times; the table gives the median
wall time and its ratio to ``python -c pass`` and to ``python -c "import qfi_opt.design"`` (what
every command paid before), measured in the same run.

    python benchmarks/bench_cli_startup.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

CASES = {
    "python -c pass": ["-c", "pass"],
    "qfi-opt --help": ["-m", "qfi_opt", "--help"],
    "qfi-opt sweep (argument error)": ["-m", "qfi_opt", "sweep", "four_wheel_steering"],
    "import qfi_opt.design (the old start)": ["-c", "import qfi_opt.design, qfi_opt.symbolic"],
}


def _median_seconds(args: list[str], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run([sys.executable, *args], capture_output=True, check=False)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    repeats = parser.parse_args().repeats
    medians = {name: _median_seconds(args, repeats) for name, args in CASES.items()}
    base = medians["python -c pass"]
    heavy = medians["import qfi_opt.design (the old start)"]
    print(f"{'case':<40} {'median s':>9} {'/ python':>9} {'/ old start':>11}")
    for name, seconds in medians.items():
        print(f"{name:<40} {seconds:9.3f} {seconds / base:9.2f} {seconds / heavy:11.2f}")


if __name__ == "__main__":
    main()
