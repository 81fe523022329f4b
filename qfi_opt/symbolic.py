"""Symbolic plants in CasADi: the model contract, loading, linearization and bulk evaluation.

A model is a Python file (built-in ones live in ``models/``) that defines

``Parameters``
    a frozen dataclass of float parameters; declare each with :func:`parameter` so it carries
    its unit, its source and its admissible range;
``STATES``, ``INPUTS``, ``DISTURBANCES``
    tuples of :class:`Signal` (or plain names) for x, u and w;
``f(x, u, w, p)``
    the right-hand side of x' = f(x, u, w; p) as CasADi expressions, where x, u, w are CasADi
    column vectors and p is a ``Parameters`` whose fields are CasADi symbols.

and optionally ``WEIGHTS`` (a dict with any of ``Q``, ``R``, ``L``, ``K``: the model's default
design choices; the LQR weights it does not give are Q = I, R = I) and any helper functions (e.g.
a disturbance model). The plant is linearized at the origin x = 0, u = 0, w = 0, which must be an
equilibrium; A, B and Bw are CasADi Jacobians of f, never typed in a second time.

A plant file (``.json`` or ``.toml``) with ``A``, ``B``, ``Bw`` and optional ``Q``, ``R``, ``K``,
``L`` is read as the linear model f = A x + B u + Bw w with no parameters; without ``Q`` and
``R`` the LQR weights are Q = I, R = I, as for a model file. A single input or disturbance may be
a flat list (``B = [0, 1]``: the column of one input).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util
import json
import math
import numbers
import pkgutil
import sys
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .arguments import checked, path
from .errors import InputError, ModelError, QfiError
from .plant import LinearPlant, as_matrix

__all__ = [
    "ParameterInfo",
    "Signal",
    "SymbolicPlant",
    "builtin_models",
    "load_model",
    "parameter",
]

Array = NDArray[np.float64]

#: |f(0, 0, 0; p)| above this (relative to 1 + the size of the Jacobians) means the origin is not
#: an equilibrium of the model.
EQUILIBRIUM_TOL = 1e-9


def parameter(
    default: float,
    unit: str,
    doc: str,
    *,
    source: str = "",
    lower: float | None = None,
    strict: bool = True,
) -> Any:
    """Declare a model parameter with its unit, meaning, source and admissible range.

    ``lower`` with ``strict=True`` refuses values ``<= lower`` (e.g. ``lower=0`` for a speed);
    with ``strict=False`` values ``< lower``.
    """
    meta = {"unit": unit, "doc": doc, "source": source, "lower": lower, "strict": strict}
    if isinstance(default, bool) or not isinstance(default, numbers.Real):
        raise ModelError(
            f"the default of parameter({default!r}, {unit!r}, {doc!r}) must be a number; "
            f"got {type(default).__name__}"
        )
    return field(default=float(default), metadata=meta)


@dataclass(frozen=True)
class Signal:
    """A named entry of x, u or w with its unit."""

    name: str
    unit: str = ""
    doc: str = ""


@dataclass(frozen=True)
class ParameterInfo:
    """A parameter of a model: name, default value, unit, description and admissible range."""

    name: str
    default: float
    unit: str = ""
    doc: str = ""
    source: str = ""
    lower: float | None = None
    strict: bool = True

    def check(self, value: float) -> None:
        """Raise InputError when ``value`` is not admissible."""
        if not math.isfinite(value):
            raise InputError(f"parameter {self.name} = {value} is not finite; give a finite number")
        if self.lower is None:
            return
        bad = value <= self.lower if self.strict else value < self.lower
        if bad:
            rel = ">" if self.strict else ">="
            what = f" ({self.doc})" if self.doc else ""
            unit = f" {self.unit}" if self.unit else ""
            raise InputError(
                f"parameter {self.name} = {value:g}{unit}{what} must be {rel} {self.lower:g}"
            )


def _signals(module: ModuleType, attr: str, where: str) -> tuple[Signal, ...]:
    raw = getattr(module, attr, None)
    if raw is None:
        raise ModelError(f"{where} does not define {attr} (a tuple of signal names)")
    if not isinstance(raw, list | tuple):
        raise ModelError(
            f"{attr} of {where} must be a tuple of signal names or Signals, e.g. "
            f'{attr} = ("x1", "x2"); got {raw!r}'
        )
    out = []
    for item in raw:
        if isinstance(item, Signal):
            out.append(item)
        elif isinstance(item, str):
            out.append(Signal(item))
        else:
            raise ModelError(f"{attr} of {where} must hold names or Signal, got {item!r}")
    if not out:
        raise ModelError(f"{attr} of {where} is empty")
    return tuple(out)


def _parameter_infos(cls: Any, where: str) -> tuple[ParameterInfo, ...]:
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise ModelError(f"Parameters of {where} must be a dataclass (use @dataclass(frozen=True))")
    infos = []
    for fld in dataclasses.fields(cls):
        if fld.default is dataclasses.MISSING:
            raise ModelError(f"parameter {fld.name} of {where} has no default value")
        if isinstance(fld.default, bool) or not isinstance(fld.default, numbers.Real):
            raise ModelError(
                f"parameter {fld.name} of {where} has the default {fld.default!r}; a parameter's "
                f"default must be a number"
            )
        md = fld.metadata
        infos.append(
            ParameterInfo(
                fld.name,
                float(fld.default),
                md.get("unit", ""),
                md.get("doc", ""),
                md.get("source", ""),
                md.get("lower"),
                md.get("strict", True),
            )
        )
    return tuple(infos)


@dataclass(frozen=True, eq=False)
class SymbolicPlant:
    """A plant x' = f(x, u, w; p) defined symbolically in CasADi, with parameter values bound.

    Attributes
    ----------
    name : str
    states, inputs, disturbances : tuple of Signal
    parameter_info : tuple of ParameterInfo
    values : mapping
        The bound parameter values (defaults, overridden by ``load_model(..., **params)``).
    f : casadi.Function
        ``f(x, u, w, p) -> xdot`` with p the parameter vector in the order of ``parameter_info``.
    weights : mapping
        The model's default design choices (any of Q, R, L, K) as float arrays.
    source : str
        Where the model came from (built-in name or file path); ``source_sha256`` its file's hash.
    module : module or None
        The model's Python module, for its helper functions (e.g. a disturbance model).
    """

    name: str
    states: tuple[Signal, ...]
    inputs: tuple[Signal, ...]
    disturbances: tuple[Signal, ...]
    parameter_info: tuple[ParameterInfo, ...]
    values: Mapping[str, float]
    f: ca.Function
    weights: Mapping[str, Array]
    source: str
    source_sha256: str
    jacobians: ca.Function = field(repr=False)
    module: ModuleType | None = field(default=None, repr=False)
    _maps: dict[int, ca.Function] = field(repr=False, default_factory=dict)

    # --- sizes and parameters -------------------------------------------------------------
    @property
    def n(self) -> int:
        return len(self.states)

    @property
    def m(self) -> int:
        return len(self.inputs)

    @property
    def nw(self) -> int:
        return len(self.disturbances)

    @property
    def parameters(self) -> dict[str, float]:
        """Parameter name -> bound value (the defaults unless overridden)."""
        return dict(self.values)

    @property
    def defaults(self) -> dict[str, float]:
        """Parameter name -> the model's own default value."""
        return {p.name: p.default for p in self.parameter_info}

    @property
    def is_linear(self) -> bool:
        """True when f is linear in (x, u, w) (all second derivatives structurally zero)."""
        x, u, w = ca.SX.sym("x", self.n), ca.SX.sym("u", self.m), ca.SX.sym("w", self.nw)
        p = ca.SX.sym("p", len(self.parameter_info))
        xuw = ca.vertcat(x, u, w)
        return bool(ca.jacobian(ca.jacobian(self.f(x, u, w, p), xuw), xuw).nnz() == 0)

    def parameter(self, name: str) -> ParameterInfo:
        for p in self.parameter_info:
            if p.name == name:
                return p
        raise InputError(self._unknown(name))

    def _unknown(self, name: str) -> str:
        known = ", ".join(p.name for p in self.parameter_info) or "none"
        return f"model {self.name!r} has no parameter {name!r}; its parameters are: {known}"

    def resolve(self, **params: Any) -> dict[str, float]:
        """The bound values overridden by ``params``, each checked (name, finiteness, range)."""
        values = dict(self.values)
        for key, raw in params.items():
            if key not in values:
                raise InputError(self._unknown(key))
            try:
                val = float(raw)
            except (TypeError, ValueError):
                raise InputError(f"parameter {key} must be a number; got {raw!r}") from None
            self.parameter(key).check(val)
            values[key] = val
        return values

    def with_values(self, **params: Any) -> SymbolicPlant:
        """The same model with other bound parameter values."""
        return dataclasses.replace(self, values=self.resolve(**params))

    def parameter_vector(self, values: Mapping[str, float]) -> Array:
        return np.array([values[p.name] for p in self.parameter_info], dtype=np.float64)

    # --- linearization --------------------------------------------------------------------
    def linearize(self, **params: Any) -> LinearPlant:
        """A, B, Bw of eq. (1) at the origin, as CasADi Jacobians of f at the given parameters.

        Raises ModelError when the origin is not an equilibrium or a Jacobian is not finite.
        """
        values = self.resolve(**params)
        A, B, Bw = self._evaluate(self.parameter_vector(values)[:, None])
        return LinearPlant(A[0], B[0], Bw[0], name=self.name, parameters=values, model=self)

    def linearize_many(self, **grids: ArrayLike) -> tuple[Array, Array, Array]:
        """A, B, Bw at many parameter values in one CasADi call.

        Each keyword is a parameter name with a number or a 1-D array; arrays must share one
        length N (numbers are broadcast); other parameters keep their bound values.

        Returns
        -------
        A : (N, n, n) array
        B : (N, n, m) array
        Bw : (N, n, nw) array
        """
        cols = {}
        N = 1
        for key, raw in grids.items():
            if key not in self.values:
                raise InputError(self._unknown(key))
            arr = np.atleast_1d(np.asarray(raw, dtype=np.float64))
            if arr.ndim != 1:
                raise InputError(f"grid for {key} must be 1-D; got shape {arr.shape}")
            if arr.size != 1:
                if N not in (1, arr.size):
                    raise InputError(f"grids have different lengths ({N} and {arr.size} for {key})")
                N = arr.size
            info = self.parameter(key)
            bad = ~np.isfinite(arr)
            if info.lower is not None:
                bad |= (arr <= info.lower) if info.strict else (arr < info.lower)
            if bad.any():
                info.check(float(arr[np.argmax(bad)]))
            cols[key] = arr
        P = np.empty((len(self.parameter_info), N))
        for i, p in enumerate(self.parameter_info):
            P[i] = cols.get(p.name, self.values[p.name])
        return self._evaluate(P)

    def _evaluate(self, P: Array) -> tuple[Array, Array, Array]:
        N = P.shape[1]
        n = self.n
        fun = self.jacobians
        if N > 1:
            if N not in self._maps:
                if len(self._maps) >= 16:  # keep the cache of mapped Functions small
                    self._maps.clear()
                self._maps[N] = self.jacobians.map(N)
            fun = self._maps[N]
        # a mapped Function stacks its N outputs side by side: (rows, N * cols)
        f0, A, B, Bw = (
            np.array(o, dtype=np.float64).reshape(n, N, -1).transpose(1, 0, 2) for o in fun(P)
        )
        f0 = f0[:, :, 0]
        for name, arr in (("A", A), ("B", B), ("Bw", Bw)):
            if not np.all(np.isfinite(arr)):
                k = int(np.argwhere(~np.isfinite(arr).all(axis=(1, 2)))[0, 0])
                raise ModelError(
                    f"model {self.name!r} gives a non-finite {name} at parameters "
                    f"{self._describe(P[:, k])}; check the parameter values"
                )
        scale = (
            1.0
            + np.abs(A).max(axis=(1, 2))
            + np.abs(B).max(axis=(1, 2))
            + np.abs(Bw).max(axis=(1, 2))
        )
        off = np.abs(f0).max(axis=1) > EQUILIBRIUM_TOL * scale
        if off.any():
            k = int(np.argmax(off))
            raise ModelError(
                f"the origin is not an equilibrium of model {self.name!r}: f(0, 0, 0) = "
                f"{f0[k].tolist()} at parameters {self._describe(P[:, k])}; write f in deviation "
                f"coordinates about the operating point"
            )
        return A, B, Bw

    def _describe(self, p: Array) -> str:
        return ", ".join(f"{q.name}={v:g}" for q, v in zip(self.parameter_info, p, strict=True))


def _failure(exc: BaseException) -> str:
    """What a model's code did wrong, in a few words."""
    if isinstance(exc, SystemExit):
        return (
            f"it called sys.exit({exc.code!r}); a model must not exit (raise an exception instead)"
        )
    return f"{type(exc).__name__}: {exc}"


def _build(
    module: ModuleType, name: str, source: str, digest: str, overrides: Mapping[str, Any]
) -> SymbolicPlant:
    where = f"model {name!r}" if source == name else f"model file {source}"
    for attr in ("Parameters", "f"):
        if not hasattr(module, attr):
            raise ModelError(
                f"{where} does not define {attr}; a model defines Parameters, STATES, "
                f"INPUTS, DISTURBANCES and f(x, u, w, p) (see qfi_opt.symbolic)"
            )
    infos = _parameter_infos(module.Parameters, where)
    states = _signals(module, "STATES", where)
    inputs = _signals(module, "INPUTS", where)
    dists = _signals(module, "DISTURBANCES", where)
    n, m, nw = len(states), len(inputs), len(dists)
    x, u, w = ca.SX.sym("x", n), ca.SX.sym("u", m), ca.SX.sym("w", nw)
    p = ca.SX.sym("p", len(infos))
    sym_params = module.Parameters(**{q.name: p[i] for i, q in enumerate(infos)})
    try:
        out = module.f(x, u, w, sym_params)
        # a list or tuple of scalar expressions is as good as a column
        rhs = ca.vertcat(*out) if isinstance(out, list | tuple) else ca.vertcat(out)
    except (Exception, SystemExit) as exc:  # a model's code may call sys.exit()
        raise ModelError(
            f"f(x, u, w, p) of {where} failed on CasADi symbols: {_failure(exc)}"
        ) from None
    if rhs.shape != (n, 1):
        raise ModelError(
            f"f of {where} returns shape {rhs.shape}; expected ({n}, 1) for {n} states"
        )
    f = ca.Function("f", [x, u, w, p], [rhs], ["x", "u", "w", "p"], ["xdot"])
    jac_exprs = [rhs, ca.jacobian(rhs, x), ca.jacobian(rhs, u), ca.jacobian(rhs, w)]
    at0 = ca.substitute(jac_exprs, [x, u, w], [ca.SX.zeros(n), ca.SX.zeros(m), ca.SX.zeros(nw)])
    jac = ca.Function("abw", [p], at0, ["p"], ["f0", "A", "B", "Bw"])
    weights: dict[str, Array] = {}
    raw_weights = getattr(module, "WEIGHTS", None) or {}
    if not isinstance(raw_weights, Mapping):
        raise ModelError(
            f"WEIGHTS of {where} must be a dict with any of the keys Q, R, K, L, e.g. "
            f'WEIGHTS = {{"Q": [[1.0]]}}; got {raw_weights!r}'
        )
    shapes = {"Q": (n, n), "R": (m, m), "K": (m, n), "L": (nw, n)}
    for key, val in dict(raw_weights).items():
        if key not in shapes:
            raise ModelError(f"WEIGHTS of {where} has unknown key {key!r}; use Q, R, K or L")
        try:
            weights[key] = as_matrix(val, f"{key} of {where}", shapes[key])
        except InputError as exc:
            raise ModelError(str(exc)) from None
    # the LQR weights a model (or plant file) does not state are Q = I, R = I (README)
    weights.setdefault("Q", np.eye(n))
    weights.setdefault("R", np.eye(m))
    plant = SymbolicPlant(
        name=name,
        states=states,
        inputs=inputs,
        disturbances=dists,
        parameter_info=infos,
        values={q.name: q.default for q in infos},
        f=f,
        weights=weights,
        source=source,
        source_sha256=digest,
        jacobians=jac,
        module=module,
    )
    return plant.with_values(**overrides)


def _models_package() -> ModuleType:
    """The package ``qfi_opt.models``; in a source checkout, the top-level ``models/`` folder."""
    try:
        return importlib.import_module("qfi_opt.models")
    except ModuleNotFoundError:
        folder = Path(__file__).resolve().parent.parent / "models"
        spec = importlib.util.spec_from_file_location(
            "qfi_opt.models", folder / "__init__.py", submodule_search_locations=[str(folder)]
        )
        if spec is None or spec.loader is None:  # pragma: no cover - broken installation
            raise ModelError("the built-in models are missing from this installation") from None
        package = importlib.util.module_from_spec(spec)
        sys.modules["qfi_opt.models"] = package
        spec.loader.exec_module(package)
        return package


def builtin_models() -> list[str]:
    """Names of the models shipped with qfi_opt."""
    package = _models_package()
    return sorted(
        m.name for m in pkgutil.iter_modules(package.__path__) if not m.name.startswith("_")
    )


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _load_python_file(path: Path) -> ModuleType:
    digest = _sha256(path)
    mod_name = f"qfi_opt_user_model_{digest[:16]}"
    if mod_name in sys.modules:
        return sys.modules[mod_name]
    spec = importlib.util.spec_from_file_location(mod_name, path)
    if spec is None or spec.loader is None:
        raise ModelError(f"cannot import model file {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = module
    try:
        spec.loader.exec_module(module)
    except QfiError as exc:
        del sys.modules[mod_name]
        raise ModelError(f"model file {path}: {exc}") from None
    except (Exception, SystemExit) as exc:  # SystemExit: the model's code called sys.exit()
        del sys.modules[mod_name]
        raise ModelError(f"model file {path} failed to import: {_failure(exc)}") from None
    return module


def _read_plant_file(path: Path) -> dict[str, Any]:
    text = path.read_bytes()
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            data = tomllib.loads(text.decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(
            f"plant file {path} is not valid {path.suffix[1:].upper()}: {exc}"
        ) from None
    except RecursionError:
        raise InputError(
            f"plant file {path} is nested too deeply to read; a plant file holds matrices "
            f"(lists of lists of numbers)"
        ) from None
    if not isinstance(data, dict):
        raise InputError(f"plant file {path} must hold an object with keys A, B, Bw")
    missing = [k for k in ("A", "B", "Bw") if k not in data]
    if missing:
        raise InputError(f"plant file {path} lacks {', '.join(missing)}; it needs A, B and Bw")
    unknown = sorted(set(data) - {"A", "B", "Bw", "Q", "R", "K", "L", "name"})
    if unknown:
        raise InputError(
            f"plant file {path} has unknown keys {unknown}; allowed: A, B, Bw, Q, R, K, L, name"
        )
    return data


def _linear_module(data: Mapping[str, Any], path: Path) -> ModuleType:
    """A model module for the linear plant f = A x + B u + Bw w given by matrices."""
    lp = LinearPlant(data["A"], data["B"], data["Bw"], name=str(data.get("name", path.stem)))
    module = ModuleType(f"qfi_opt_plant_file_{path.stem}")

    @dataclass(frozen=True)
    class Parameters:
        pass

    def f(x: Any, u: Any, w: Any, p: Parameters) -> Any:
        return ca.mtimes(ca.DM(lp.A), x) + ca.mtimes(ca.DM(lp.B), u) + ca.mtimes(ca.DM(lp.Bw), w)

    module.Parameters = Parameters  # type: ignore[attr-defined]
    module.f = f  # type: ignore[attr-defined]
    module.STATES = tuple(f"x{i + 1}" for i in range(lp.n))  # type: ignore[attr-defined]
    module.INPUTS = tuple(f"u{i + 1}" for i in range(lp.m))  # type: ignore[attr-defined]
    module.DISTURBANCES = tuple(f"w{i + 1}" for i in range(lp.nw))  # type: ignore[attr-defined]
    module.WEIGHTS = {k: data[k] for k in ("Q", "R", "K", "L") if k in data}  # type: ignore[attr-defined]
    module.NAME = lp.name  # type: ignore[attr-defined]
    return module


@checked(name_or_path=path)
def load_model(name_or_path: str | Path, **params: Any) -> SymbolicPlant:
    """Load a built-in model by name, a model ``.py`` file, or a ``.json``/``.toml`` plant file.

    Keyword arguments override the model's parameter defaults (each is checked).

    >>> plant = load_model("four_wheel_steering", v=20.0)
    >>> plant.parameters["v"]
    20.0
    """
    for key, val in params.items():  # numpy would read True as 1 and 1+0j as 1
        if isinstance(val, bool | np.bool_ | complex | np.complexfloating) or val is None:
            raise InputError(f"parameter {key} must be a number; got {val!r}")
    text = str(name_or_path)
    path = Path(text)
    is_file_like = path.suffix.lower() in (".py", ".json", ".toml") or "/" in text or "\\" in text
    if is_file_like:
        if not path.is_file():
            raise InputError(f"model file {text} does not exist (or is not a file)")
        try:
            digest = _sha256(path)
        except OSError as exc:
            raise InputError(f"cannot read model file {text}: {exc.strerror}") from None
        suffix = path.suffix.lower()
        if suffix == ".py":
            module = _load_python_file(path)
        elif suffix in (".json", ".toml"):
            module = _linear_module(_read_plant_file(path), path)
        else:
            raise InputError(f"model file {text} must end in .py, .json or .toml")
        name = str(getattr(module, "NAME", path.stem))
        return _build(module, name, str(path), digest, params)
    builtin = builtin_models()
    if text not in builtin:
        raise ModelError(
            f"unknown model {text!r}; built-in models: {', '.join(builtin)}; or give the path of a "
            f"model .py file or a .json/.toml plant file"
        )
    module = importlib.import_module(f"qfi_opt.models.{text}")
    file = Path(module.__file__ or "")
    return _build(module, text, text, _sha256(file) if file.is_file() else "", params)
