"""The few exception types of qfi_opt.

Every error a user can cause is one of these; each message names the cause and what to try next.
The command line prints the message on one line and exits with status 2.
"""

from __future__ import annotations

__all__ = [
    "AssumptionError",
    "InfeasibleError",
    "InputError",
    "ModelError",
    "QfiError",
    "SolverError",
]


class QfiError(Exception):
    """Base class of every error qfi_opt raises on purpose."""


class InputError(QfiError, ValueError):
    """Bad input: wrong shape, non-finite number, unknown name, out-of-range value, bad file."""


class ModelError(InputError):
    """A model file or name that cannot be loaded or does not follow the model contract."""


class AssumptionError(QfiError, ValueError):
    """The plant violates one of the paper's assumptions (2: stabilizability, 3: matching)."""


class InfeasibleError(QfiError, ValueError):
    """An LMI the design or the certificate needs has no solution for the given data."""


class SolverError(QfiError, RuntimeError):
    """The SDP solver failed, stopped early, or returned an answer that does not verify."""
