"""How a command of ``qfi-opt`` ends: one line for every fault, never a traceback.

The command line promises (README, "Errors"): a user's mistake is one line on stderr and exit
status 2; an interruption (SIGINT, SIGTERM) leaves no temporary folder behind, says in one line
what was interrupted and exits with 128 + the signal's number (130, 143); a closed output pipe
(``qfi-opt ... | head -1``) or a full disk is one line and exit status 2. Warnings of numpy, SciPy
and CasADi about the numbers of a run never reach the terminal: what they warn of either ends in
one of these errors or does not change the result.
"""

from __future__ import annotations

import io
import os
import signal
import sys
import threading
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from typing import Any, TextIO

from .errors import QfiError, interface

__all__ = ["EXIT_USAGE", "Terminated", "run_command", "terminal"]

EXIT_USAGE = 2
_NAMES: dict[int, str] = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}


#: the user's stderr while a command runs (sys.stderr then swallows what libraries print)
_TERMINAL: list[TextIO] = []


class _Sink(io.StringIO):
    """Where CasADi's and SUNDIALS' messages (written to sys.stderr) go while a command runs."""

    def write(self, text: str) -> int:
        return len(text)


def terminal() -> TextIO:
    """The stream for what the user should see on stderr (a progress bar)."""
    return _TERMINAL[-1] if _TERMINAL else sys.stderr


@contextmanager
def _library_output_swallowed() -> Iterator[None]:
    _TERMINAL.append(sys.stderr)
    sys.stderr = _Sink()
    try:
        yield
    finally:
        sys.stderr = _TERMINAL.pop()


class Terminated(BaseException):
    """SIGTERM, raised where the run is, so that it unwinds as KeyboardInterrupt does."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _terminate(signum: int, frame: Any) -> None:
    raise Terminated(signum)


@contextmanager
def signals_as_exceptions() -> Iterator[None]:
    """SIGINT as KeyboardInterrupt and SIGTERM as :class:`Terminated` for the block."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _terminate)
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def one_line(text: str) -> str:
    """``text`` as one printable line: what cannot be printed (line breaks of any kind, control
    characters a user's argument may hold) shown as its escape."""
    return "".join(c if c.isprintable() else ascii(c)[1:-1] for c in text)


def say(line: str) -> None:
    """One line on stderr (nothing if stderr itself is closed)."""
    try:
        print(one_line(line), file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's last flush cannot fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


def _numeric_failure(exc: BaseException) -> bool:
    """An arithmetic failure of the numbers a user gave (too large, too badly scaled)."""
    linalg = sys.modules.get("numpy.linalg")
    kinds: tuple[type[BaseException], ...] = (ArithmeticError, RecursionError)
    if linalg is not None:
        kinds += (linalg.LinAlgError,)
    return isinstance(exc, kinds)


def _interrupted(signum: int, command: str, written: str | None) -> int:
    what = "nothing was written" if written is None else f"{written} is complete"
    say(f"qfi-opt: interrupted by {_NAMES.get(signum, str(signum))} during {command}; {what}")
    return 128 + signum


def run_command(
    command: str,
    run: Callable[[], int],
    written: Callable[[], str | None] = lambda: None,
    *,
    swallow: bool = True,
) -> int:
    """Run one command under the contract above; ``written()`` names its complete output.

    With ``swallow``, what libraries write to sys.stderr while it runs is dropped (argument
    parsing runs without it: its errors are the user's line).
    """
    try:
        with (
            signals_as_exceptions(),
            warnings.catch_warnings(),
            _library_output_swallowed() if swallow else nullcontext(),
        ):
            warnings.simplefilter("ignore")
            with interface("cli"):  # messages name --options, not Python keywords
                code = int(run())
            sys.stdout.flush()  # a closed pipe or a full disk shows here, not at exit
            return code
    except KeyboardInterrupt:
        return _interrupted(signal.SIGINT, command, written())
    except Terminated as exc:
        return _interrupted(exc.signum, command, written())
    except QfiError as exc:
        say("qfi-opt: error: " + " ".join(str(exc).split()))
    except BrokenPipeError:
        _silence_stdout()
        say(f"qfi-opt: error: the output of {command} was cut off: the pipe it wrote to closed")
    except MemoryError:
        say(f"qfi-opt: error: {command} ran out of memory; ask for a smaller grid or a shorter run")
    except OSError as exc:
        if exc.filename is None:  # stdout itself (a full disk, a closed terminal)
            _silence_stdout()
        where = exc.filename or "the output"
        say(
            f"qfi-opt: error: {exc.strerror or exc}: {where}; {command} stopped, nothing was written"
        )
    except RecursionError:
        say(f"qfi-opt: error: an input of this {command} is nested too deeply to read; flatten it")
    except Exception as exc:
        if not _numeric_failure(exc):
            raise
        say(
            f"qfi-opt: error: the numbers of this {command} are beyond what double precision "
            f"handles ({type(exc).__name__}: {' '.join(str(exc).split())[:120]}); scale the "
            "model's entries or the options down"
        )
    return EXIT_USAGE
