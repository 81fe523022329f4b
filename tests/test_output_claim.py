"""Output folders are claimed when a run starts and never replace what the run did not create
(qfi_opt.output; the README's "Errors": nothing a user wrote is overwritten)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from qfi_opt import figures, output
from qfi_opt.cli import main
from qfi_opt.errors import InputError

USAGE = 2
#: a process id that is not running: above the kernel's pid_max (4194304 at most)
DEAD_PID = 4_194_305


def _listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


@pytest.mark.parametrize("renameat2", [True, False], ids=["renameat2", "fallback"])
def test_a_folder_that_appears_while_writing_is_kept(tmp_path, monkeypatch, renameat2):
    if not renameat2:  # the path of systems without renameat2 (mkdir + rename onto it)
        monkeypatch.setattr(output, "_renameat2", lambda src, dst, flags: False)
    target = tmp_path / "race"
    with pytest.raises(InputError, match="appeared while this run was writing it"):
        with output.atomic_dir(target) as tmp:
            (tmp / "result.txt").write_text("ours")
            target.mkdir()
            (target / "mine.txt").write_text("the user's")
    assert (target / "mine.txt").read_text() == "the user's"
    assert _listing(target) == ["mine.txt"]
    assert _listing(tmp_path) == ["race"]  # no temporary folder left


@pytest.mark.parametrize("renameat2", [True, False], ids=["renameat2", "fallback"])
def test_an_empty_folder_that_appears_is_not_replaced(tmp_path, monkeypatch, renameat2):
    """rename(2) replaces an empty folder; the final move must not."""
    if not renameat2:
        monkeypatch.setattr(output, "_renameat2", lambda src, dst, flags: False)
    target = tmp_path / "race"
    with pytest.raises(InputError, match="appeared"):
        with output.atomic_dir(target) as tmp:
            (tmp / "result.txt").write_text("ours")
            target.mkdir()
    assert target.is_dir()
    assert _listing(target) == []
    assert _listing(tmp_path) == ["race"]


@pytest.mark.parametrize("renameat2", [True, False], ids=["renameat2", "fallback"])
def test_force_replaces_only_the_folder_it_was_given(tmp_path, monkeypatch, renameat2):
    if not renameat2:
        monkeypatch.setattr(output, "_renameat2", lambda src, dst, flags: False)
    target = tmp_path / "out"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with output.atomic_dir(target, force=True) as tmp:
        (tmp / "new.txt").write_text("new")
    assert _listing(target) == ["new.txt"]
    assert _listing(tmp_path) == ["out"]
    # a different folder put in its place while the run works is not replaced
    with pytest.raises(InputError, match="appeared"):
        with output.atomic_dir(target, force=True) as tmp:
            (tmp / "newer.txt").write_text("newer")
            os.rename(target, tmp_path / "moved")
            target.mkdir()
            (target / "mine.txt").write_text("the user's")
    assert _listing(target) == ["mine.txt"]
    assert _listing(tmp_path) == ["moved", "out"]


def test_a_second_run_fails_at_once(tmp_path):
    target = tmp_path / "out"
    with output.claimed(target):
        with pytest.raises(InputError, match=r"is being written by another run \(process"):
            with output.claimed(target):
                pass
        assert _listing(tmp_path) == [".out.qfi-claim"]
    assert _listing(tmp_path) == []


def test_the_claim_of_a_killed_run(tmp_path):
    target = tmp_path / "out"
    stale = tmp_path / ".out.qfi-claim"
    stale.mkdir()
    (stale / "owner").write_text(f"{DEAD_PID}\n")
    with pytest.raises(InputError, match=r"left from an interrupted run .* pass force=True"):
        output.check_target(target)
    with output.atomic_dir(target, force=True) as tmp:
        (tmp / "a.txt").write_text("a")
    assert _listing(tmp_path) == ["out"]


def test_the_race_of_the_issue_keeps_the_users_file(tmp_path, monkeypatch, capsys):
    """A folder --out appears (with a user's file) while a sweep runs: it is kept, exit 2."""
    target = tmp_path / "race"
    plot = figures.plot_gains

    def user_creates_the_folder(*args, **kwargs):
        target.mkdir()
        (target / "notes.txt").write_text("mine")
        return plot(*args, **kwargs)

    monkeypatch.setattr(figures, "plot_gains", user_creates_the_folder)
    code = main(["sweep", "four_wheel_steering", "--speeds", "5:60:2", "--out", str(target)])
    err = capsys.readouterr().err
    assert code == USAGE
    assert err.count("\n") == 1 and "appeared while this run was writing it" in err, err
    assert _listing(target) == ["notes.txt"]
    assert (target / "notes.txt").read_text() == "mine"
    assert _listing(tmp_path) == ["race"]


def test_out_dot_with_force_is_refused_without_debris(tmp_path, monkeypatch, capsys):
    work = tmp_path / "work"
    work.mkdir()
    (work / "mine.txt").write_text("mine")
    monkeypatch.chdir(work)
    code = main(["sweep", "four_wheel_steering", "--speeds", "5:60:2", "--out", ".", "--force"])
    err = capsys.readouterr().err
    assert code == USAGE
    assert err.startswith("qfi-opt: error: output folder . is the current folder"), err
    assert _listing(work) == ["mine.txt"]
    assert _listing(tmp_path) == ["work"]  # no ..*.old beside it


def test_three_concurrent_reports_one_wins(tmp_path):
    argv = [sys.executable, "-m", "qfi_opt", "report", "four_wheel_steering", "--speeds",
            "5:60:2", "--alpha", "0.1", "--t-final", "1", "--dt", "0.05", "--out", "r"]  # fmt: skip
    runs = [
        subprocess.Popen(argv, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        for _ in range(3)
    ]
    results = [(p.wait(timeout=600), p.stderr.read().decode()) for p in runs]  # type: ignore[union-attr]
    codes = sorted(code for code, _ in results)
    assert codes[0] in (0, 1) and codes[1:] == [USAGE, USAGE], results
    for code, err in results:
        if code == USAGE:
            assert err.count("\n") == 1, err
            assert "being written by another run" in err or "already exists" in err, err
    assert _listing(tmp_path) == ["r"]
    assert (tmp_path / "r" / "certificate.json").is_file()
