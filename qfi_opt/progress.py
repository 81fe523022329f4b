"""Progress of long runs (sweep, report, the uncertain cars' boxes) as a tqdm bar on stderr.

A :class:`Progress` is the ``progress(fraction, stage)`` callback that :func:`qfi_opt.schedule`
and :func:`qfi_opt.report` take. It draws a bar with the elapsed time, the estimated time left
and the rate only when its stream is a terminal, and never with ``quiet`` (``--quiet``), so a
log file or a pipe receives nothing but the command's own lines.
"""

from __future__ import annotations

from types import TracebackType
from typing import Any, TextIO

__all__ = ["Progress"]

#: the bar counts percent of the run's stages
_TOTAL = 100


class Progress:
    """A ``progress(fraction, stage)`` callback drawing a tqdm bar named ``what``."""

    def __init__(self, what: str, *, quiet: bool = False, stream: TextIO | None = None):
        self.what = what
        if stream is None:
            from .cli_run import terminal

            stream = terminal()
        self.stream = stream
        isatty = getattr(self.stream, "isatty", None)
        self.enabled = not quiet and bool(isatty is not None and isatty())
        self._bar: Any = None

    def __call__(self, fraction: float, stage: str) -> None:
        if not self.enabled:
            return
        if self._bar is None:
            from tqdm import tqdm

            self._bar = tqdm(
                total=_TOTAL, desc=self.what, unit="%", file=self.stream, dynamic_ncols=True
            )
        self._bar.n = max(0, min(_TOTAL, round(_TOTAL * float(fraction))))
        self._bar.set_postfix_str(stage, refresh=False)
        self._bar.refresh()

    def close(self) -> None:
        """End the bar (its line stays, complete or where the run stopped)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
