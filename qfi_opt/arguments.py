"""Strict reading of numbers, arrays and option values at the public boundary.

numpy reads ``True`` as 1, ``"1"`` as 1 and a complex number as its real part (with a warning);
a ragged list or an object array fails deep inside with a bare TypeError or ValueError. Every
public function reads its numeric arguments through :func:`real_array` / :func:`real_number`
and its option values through :func:`choice`, so that each of these is an
:class:`~qfi_opt.errors.InputError` naming the argument, raised before any work starts.
"""

from __future__ import annotations

import functools
import inspect
import math
import numbers
import os
import warnings
from collections.abc import Callable, Iterable
from typing import Any, ParamSpec, TypeVar

import numpy as np
from numpy.typing import NDArray

from .errors import InputError, option

__all__ = ["checked", "choice", "real_array", "real_number"]

Array = NDArray[np.float64]


def _is_real_scalar(x: Any) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool | np.bool_)


def _kind(value: Any) -> str:
    if isinstance(value, bool | np.bool_):
        return "a boolean"
    if isinstance(value, str | bytes):
        return repr(value)
    if value is None:
        return "None"
    if isinstance(value, numbers.Real):  # every Real is also a numbers.Complex
        return repr(value)
    if isinstance(value, numbers.Complex):
        return f"the complex number {value!r}"
    return f"a {type(value).__name__}"


def real_array(value: Any, name: str) -> Array:
    """``value`` as a float64 array of real numbers (any shape), or InputError.

    Refused: booleans, text, None, complex numbers (also with a zero imaginary part), ragged
    nestings and objects that are not real numbers. Finiteness is the caller's check.
    """
    if isinstance(value, str | bytes):
        raise InputError(
            f"{name} must be a matrix of numbers; got the text {value!r} (write numbers unquoted)"
        )
    if isinstance(value, bool | np.bool_) or value is None:
        raise InputError(f"{name} must be a matrix of numbers; got {_kind(value)}")
    if isinstance(value, dict | set | frozenset):
        raise InputError(f"{name} must be a matrix of numbers; got a {type(value).__name__}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            arr = np.asarray(value)
    except (TypeError, ValueError, OverflowError, RecursionError):
        raise InputError(
            f"{name} must be a matrix of numbers; its rows have different lengths or it holds "
            f"something that is not a number"
        ) from None
    kind = arr.dtype.kind
    if kind in "iuf":
        return arr.astype(np.float64)
    if kind == "c":
        raise InputError(
            f"{name} must be a matrix of numbers; it has complex entries (give real ones)"
        )
    if kind == "b":
        raise InputError(f"{name} must be a matrix of numbers; it has boolean entries (true/false)")
    if kind in "USa":
        raise InputError(
            f"{name} must be a matrix of numbers; it has text entries (write numbers unquoted)"
        )
    if kind == "O":
        flat = arr.ravel().tolist() if arr.ndim else [arr.item()]
        bad = next((x for x in flat if not _is_real_scalar(x)), None)
        if bad is not None:
            raise InputError(
                f"{name} must be a matrix of numbers; it holds {_kind(bad)} (or rows of "
                f"different lengths)"
            )
        try:
            return np.array([float(x) for x in flat], dtype=np.float64).reshape(arr.shape)
        except OverflowError:
            raise InputError(f"{name} has an entry too large for a float64") from None
    raise InputError(f"{name} must be a matrix of numbers; got an array of {arr.dtype}")


def real_number(
    value: Any,
    name: str,
    *,
    finite: bool = True,
    positive: bool = False,
    nonnegative: bool = False,
) -> float:
    """``value`` as one real float (a Python or numpy real, or a 0-d/size-1 array of one), or
    InputError; ``finite``, ``positive``, ``nonnegative`` are checked."""
    if isinstance(value, str | bytes | bool | np.bool_ | numbers.Complex) or value is None:
        if not _is_real_scalar(value):
            raise InputError(f"{name} must be a number; got {_kind(value)}")
    if not _is_real_scalar(value):
        arr = real_array(value, name) if not isinstance(value, numbers.Number) else None
        if arr is None or arr.size != 1 or arr.ndim > 1:
            raise InputError(f"{name} must be a number; got {_kind(value)}")
        value = float(arr.reshape(()))
    try:
        v = float(value)
    except OverflowError:
        raise InputError(f"{name} = {value} is too large for a float64") from None
    if finite and not math.isfinite(v):
        raise InputError(f"{name} must be finite; got {v}")
    if positive and not v > 0:
        raise InputError(f"{name} must be > 0; got {v:g}")
    if nonnegative and not v >= 0:
        raise InputError(f"{name} must be >= 0; got {v:g}")
    return v


def choice(value: Any, name: str, allowed: Iterable[str]) -> str:
    """``value`` if it is one of ``allowed`` (text), or InputError listing them."""
    options = [repr(o) for o in allowed]
    if not isinstance(value, str) or repr(value) not in options:
        listed = (
            " or ".join(options)
            if len(options) <= 2
            else (", ".join(options[:-1]) + " or " + options[-1])
        )
        raise InputError(f"{option(name)} must be {listed}; got {value!r}")
    return value


# --- rules for :func:`checked` ------------------------------------------------------------------
Rule = Callable[[Any, str], Any]


def real(value: Any, name: str) -> float:
    """A real number as a float (nan and inf pass: the function's own range check names them)."""
    return real_number(value, option(name), finite=False)


def tolerance(value: Any, name: str) -> float:
    """A positive finite number (an integrator's tolerance)."""
    return real_number(value, option(name), positive=True)


def optional(rule: Rule) -> Rule:
    """``rule``, or None."""

    def check(value: Any, name: str) -> Any:
        return None if value is None else rule(value, name)

    return check


def matrix(value: Any, name: str) -> Any:
    """A number, vector or matrix of real numbers (its shape is the function's check)."""
    real_array(value, option(name))
    return value


def integer(value: Any, name: str) -> int:
    """A whole number (not a boolean), as an int."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Integral):
        if not (isinstance(value, float) and value.is_integer()):
            raise InputError(f"{option(name)} must be an integer; got {_kind(value)}")
    return int(value)


def one_of(*allowed: str) -> Rule:
    """One of the option values ``allowed``."""

    def check(value: Any, name: str) -> str:
        return choice(value, name, allowed)

    return check


def path(value: Any, name: str) -> Any:
    """A file or folder name: text or an os.PathLike."""
    if not isinstance(value, str | os.PathLike) or (isinstance(value, str) and not value):
        raise InputError(f"{option(name)} must be a file or folder name; got {_kind(value)}")
    return value


def instance(*types: type, what: str) -> Rule:
    """An instance of one of ``types`` (``what`` names them in the message)."""

    def check(value: Any, name: str) -> Any:
        if not isinstance(value, types):
            raise InputError(f"{option(name)} must be {what}; got {_kind(value)}")
        return value

    return check


def grid(value: Any, name: str) -> Any:
    """A grid of real numbers (its shape, 1-D with enough points, is the function's check)."""
    real_array(value, option(name))
    return value


P = ParamSpec("P")
T = TypeVar("T")


def checked(**rules: Rule) -> Callable[[Callable[P, T]], Callable[P, T]]:
    """Check (and convert) the named arguments of a public function by ``rules`` before it runs;
    each failure is an InputError naming the argument as the interface in use spells it."""

    def decorate(fn: Callable[P, T]) -> Callable[P, T]:
        sig = inspect.signature(fn)
        unknown = set(rules) - set(sig.parameters)
        if unknown:  # pragma: no cover - a programming error
            raise TypeError(f"{fn.__name__} has no arguments {sorted(unknown)}")

        @functools.wraps(fn)
        def wrapper(*args: P.args, **kwargs: P.kwargs) -> T:
            try:
                bound = sig.bind(*args, **kwargs)
            except TypeError as exc:
                raise InputError(f"{fn.__name__}(): {exc}") from None
            for name, rule in rules.items():
                if name in bound.arguments:
                    bound.arguments[name] = rule(bound.arguments[name], name)
            return fn(*bound.args, **bound.kwargs)

        return wrapper

    return decorate


#: The CasADi integrator plugins a simulation may use.
PLUGINS = ("cvodes", "idas", "rk", "collocation")


def function(value: Any, name: str) -> Any:
    """A function of time (a SpeedProfile or any callable)."""
    if not callable(value):
        raise InputError(
            f"{option(name)} must be a function of t (e.g. a SpeedProfile); got {_kind(value)}"
        )
    return value


def sequence(value: Any, name: str) -> Any:
    """A list or tuple."""
    if not isinstance(value, list | tuple):
        raise InputError(f"{option(name)} must be a list; got {_kind(value)}")
    return value
