"""Shared tools of the schedule proof tests."""

from __future__ import annotations

import importlib
from typing import Any

intervals_module = importlib.import_module("qfi_opt.schedule.intervals")


def record_levels(monkeypatch: Any) -> list:
    """Every level of pieces ``_prove_level`` returns while the test runs, in order (the
    function itself unchanged: the levels are recorded, then checked by the test)."""
    levels = []
    original = intervals_module._prove_level

    def recording(*args: Any, **kwargs: Any) -> Any:
        level = original(*args, **kwargs)
        levels.append(level)
        return level

    monkeypatch.setattr(intervals_module, "_prove_level", recording)
    return levels
