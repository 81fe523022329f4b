"""The bound certification report: ``report.html`` for people, ``certificate.json`` for machines.

:func:`report` schedules and certifies the QFI law over a speed grid (:func:`qfi_opt.schedule`),
simulates it at every grid speed under a stated disturbance (:func:`qfi_opt.simulate_batch`),
checks each simulation against that speed's certificate (:meth:`qfi_opt.Trajectory.check`) and
writes, atomically,

* ``certificate.json``: metadata, one row per grid speed, the interval and time-varying
  certificates and the simulated check; it follows ``qfi_opt/certificate.schema.json``
  (:func:`certificate_schema`, :func:`validate_certificate`);
* ``report.html``: one self-contained page (figures embedded as PNG data URIs, inline CSS, no
  script, no network) with the verdict first;
* ``figures/``: the same figures as PNG files.

This module formats only: every number comes from the schedule, the simulations and the
certificates. The run's time stamp is kept in one field, ``metadata.created`` (set it with
the ``SOURCE_DATE_EPOCH`` environment variable for reproducible builds); apart from it, the same
input gives a byte-identical ``certificate.json``.
"""

from __future__ import annotations

import base64
import dataclasses
import datetime as _dt
import html
import importlib.metadata
import importlib.resources
import json
import math
import os
import platform
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .disturbances import AnyDisturbance, as_disturbance, parse_disturbance
from .errors import InputError
from .lmi import DELTA
from .output import atomic_dir, check_target, jsonable
from .schedule import Schedule, schedule
from .sdp import CLARABEL_SETTINGS
from .simulate import ATOL, CHECK_RTOL, RTOL, Trajectory, output_grid
from .sweep import simulate_batch
from .symbolic import SymbolicPlant, load_model

__all__ = [
    "DEFAULT_DISTURBANCE",
    "SCHEMA_VERSION",
    "ReportResult",
    "SpeedCheck",
    "certificate_schema",
    "report",
    "validate_certificate",
]

Array = NDArray[np.float64]

#: The disturbance simulated by default: the paper's 10 m/s crosswind (sec. 5.2) as a 1-cosine
#: gust of 2 s starting at t = 1 s (a finite alpha, and e(0) = 0).
DEFAULT_DISTURBANCE = "crosswind:vw=10,gust=2,t0=1"
#: The version of certificate.json's layout (``schema_version`` in the file).
SCHEMA_VERSION = 1
#: Packages whose versions the certificate records.
PACKAGES = ("qfi_opt", "numpy", "scipy", "casadi", "cvxpy", "clarabel", "matplotlib")
#: Above this many rows, the HTML tables show a subsample (every row is in certificate.json).
MAX_HTML_ROWS = 120
#: The keys of a row of ``speeds`` in certificate.json (from :meth:`Schedule.table`).
SPEED_KEYS = (
    "v",
    "K",
    "Kw",
    "L",
    "eig_A_BK",
    "eig_minus_L_Bw",
    "M",
    "beta",
    "M0",
    "beta0",
    "error_bound",
    "state_bound",
    "error_gain",
    "state_gain",
    "margin_observer",
    "margin_closed_loop",
    "residual_gain",
    "verified",
)
#: The keys of an interval certificate in certificate.json (besides matching and the bounds).
INTERVAL_KEYS = (
    "lo",
    "hi",
    "verified",
    "pieces",
    "beta",
    "beta0",
    "error_gain",
    "state_gain",
    "reason",
)
#: Figure files, in the order the HTML shows them.
FIGURES = (
    ("gains.png", "Scheduled gains against speed"),
    ("bounds.png", "Certified bounds and decay rates against speed"),
    ("responses.png", "Responses at three speeds: QFI against LQR"),
    ("envelope.png", "Certified envelope against the simulated error"),
)


# --- results ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SpeedCheck:
    """The simulation at one grid speed against that speed's certificate.

    ``error_ratio``, ``state_ratio``, ``state_envelope_ratio``: from
    :meth:`Trajectory.check` against the certificate at the report's alpha (<= 1 inside);
    ``sharp_error_ratio``, ``sharp_state_ratio``: ||e|| against the envelope of eq. (8) and
    ||x|| against the state envelope (all t), both at the disturbance's own alpha (a tighter
    test of the same theorem; nan when that alpha is unknown). ``applies``: the model is linear
    and the disturbance's alpha is known and at most the report's, so the certified bounds
    cover this run.
    ``contradicts``: a bound that covers this run (a verified grid point) is exceeded.
    """

    v: float
    disturbance: str
    alpha_disturbance: float | None
    applies: bool
    max_error: float
    error_bound: float
    error_ratio: float
    max_state: float
    state_bound: float
    state_ratio: float
    state_envelope_ratio: float
    transient: float
    sharp_error_bound: float
    sharp_state_bound: float
    sharp_error_ratio: float
    sharp_state_ratio: float
    ok: bool
    contradicts: bool
    reason: str

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


@dataclass(frozen=True, eq=False)
class ReportResult:
    """What :func:`report` wrote and found.

    ``certified``: every grid point and every interval between them is proven
    (:attr:`Schedule.certified`); ``consistent``: no simulation leaves a bound that covers it;
    ``ok`` both. ``files``: the written files relative to ``out``; ``data``: the contents of
    certificate.json (non-finite numbers as "inf"/"-inf", nan as None).
    """

    out: Path
    files: tuple[str, ...]
    schedule: Schedule
    checks: tuple[SpeedCheck, ...]
    certified: bool
    consistent: bool
    verdict: str
    reason: str
    data: dict[str, Any]

    @property
    def ok(self) -> bool:
        return self.certified and self.consistent


# --- the schema ---------------------------------------------------------------------------------
def certificate_schema() -> dict[str, Any]:
    """The JSON Schema of certificate.json (shipped as ``qfi_opt/certificate.schema.json``)."""
    text = (importlib.resources.files("qfi_opt") / "certificate.schema.json").read_text("utf-8")
    out: dict[str, Any] = json.loads(text)
    return out


#: The JSON Schema keywords :func:`validate_certificate` understands (the schema uses no others).
SCHEMA_KEYWORDS = frozenset(
    {
        "$schema",
        "$id",
        "$defs",
        "$ref",
        "title",
        "description",
        "type",
        "properties",
        "required",
        "additionalProperties",
        "items",
        "minItems",
        "maxItems",
        "enum",
        "const",
        "minimum",
        "maximum",
        "pattern",
        "anyOf",
    }
)


def _type_ok(value: Any, kind: str) -> bool:
    if kind == "null":
        return value is None
    if kind == "boolean":
        return isinstance(value, bool)
    if kind == "string":
        return isinstance(value, str)
    if kind == "array":
        return isinstance(value, list)
    if kind == "object":
        return isinstance(value, dict)
    if isinstance(value, bool):
        return False
    if kind == "integer":
        return isinstance(value, int) or (isinstance(value, float) and value.is_integer())
    if kind == "number":
        return isinstance(value, int | float)
    raise InputError(f"the certificate schema uses an unknown type {kind!r}")


def _errors(value: Any, sch: Any, root: dict[str, Any], where: str) -> list[str]:
    """The schema violations of ``value`` (a small JSON Schema subset: SCHEMA_KEYWORDS)."""
    if sch is True or sch == {}:
        return []
    if sch is False:
        return [f"{where}: not allowed"]
    if "$ref" in sch:
        ref = sch["$ref"]
        if not ref.startswith("#/"):
            raise InputError(f"the certificate schema has a non-local $ref {ref!r}")
        target: Any = root
        for part in ref[2:].split("/"):
            target = target[part]
        return _errors(value, target, root, where)
    if "anyOf" in sch:
        alternatives = [_errors(value, s, root, where) for s in sch["anyOf"]]
        if all(alternatives):
            return [min(alternatives, key=len)[0] + " (and no other alternative fits)"]
    out: list[str] = []
    if "type" in sch:
        kinds = sch["type"] if isinstance(sch["type"], list) else [sch["type"]]
        if not any(_type_ok(value, k) for k in kinds):
            return [f"{where}: expected {' or '.join(kinds)}, got {type(value).__name__}"]
    if "const" in sch and value != sch["const"]:
        out.append(f"{where}: expected {sch['const']!r}, got {value!r}")
    if "enum" in sch and value not in sch["enum"]:
        out.append(f"{where}: {value!r} is not one of {sch['enum']!r}")
    if isinstance(value, int | float) and not isinstance(value, bool):
        if "minimum" in sch and value < sch["minimum"]:
            out.append(f"{where}: {value!r} < minimum {sch['minimum']!r}")
        if "maximum" in sch and value > sch["maximum"]:
            out.append(f"{where}: {value!r} > maximum {sch['maximum']!r}")
    if isinstance(value, str) and "pattern" in sch and not re.search(sch["pattern"], value):
        out.append(f"{where}: {value!r} does not match {sch['pattern']!r}")
    if isinstance(value, list):
        if "minItems" in sch and len(value) < sch["minItems"]:
            out.append(f"{where}: {len(value)} items, fewer than {sch['minItems']}")
        if "maxItems" in sch and len(value) > sch["maxItems"]:
            out.append(f"{where}: {len(value)} items, more than {sch['maxItems']}")
        if "items" in sch:
            for i, item in enumerate(value):
                out += _errors(item, sch["items"], root, f"{where}[{i}]")
    if isinstance(value, dict):
        props = sch.get("properties", {})
        for key in sch.get("required", []):
            if key not in value:
                out.append(f"{where}: missing required {key!r}")
        extra = sch.get("additionalProperties", True)
        for key, item in value.items():
            if key in props:
                out += _errors(item, props[key], root, f"{where}.{key}")
            elif extra is False:
                out.append(f"{where}: unexpected key {key!r}")
            else:
                out += _errors(item, extra, root, f"{where}.{key}")
    return out


def validate_certificate(data: Any, schema: Mapping[str, Any] | None = None) -> None:
    """Check certificate.json's contents against its JSON Schema; raise InputError if it fails.

    Needs no third-party package: the schema keeps to the keywords in ``SCHEMA_KEYWORDS``,
    which this function implements (the tests check it agrees with the ``jsonschema``
    package).
    """
    root = dict(certificate_schema() if schema is None else schema)
    errors = _errors(data, root, root, "$")
    if errors:
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise InputError(f"certificate does not follow its schema: {errors[0]}{more}")


# --- helpers: inputs ----------------------------------------------------------------------------
def _now() -> str:
    """The run's time stamp (UTC, seconds); SOURCE_DATE_EPOCH fixes it for reproducible runs."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    if epoch is not None:
        try:
            when = _dt.datetime.fromtimestamp(int(epoch), tz=_dt.UTC)
        except (ValueError, OverflowError, OSError):
            raise InputError(
                f"SOURCE_DATE_EPOCH must be an integer number of seconds; got {epoch!r}"
            ) from None
    else:
        when = _dt.datetime.now(tz=_dt.UTC)
    return when.replace(microsecond=0).isoformat().replace("+00:00", "Z")


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def _model_source(model: SymbolicPlant) -> tuple[str, str]:
    """(kind, name) of where the model came from, without this machine's paths."""
    src = model.source
    if "/" in src or "\\" in src or Path(src).suffix.lower() in (".py", ".json", ".toml"):
        return "file", Path(src.replace("\\", "/")).name
    return "builtin", src


# --- helpers: assembling results from the public pieces ------------------------------------------
def _speed_check(
    s: Schedule,
    k: int,
    tr: Trajectory,
    alpha: float,
    dist: AnyDisturbance,
    linear: bool,
) -> SpeedCheck:
    cert = s.certificate_at(k, alpha)
    chk = tr.check(cert)
    a_w = chk.alpha_used
    # the certificate is about the linear plant (1): a nonlinear model's run is not covered
    applies = linear and a_w is not None and a_w <= alpha * (1 + 1e-12)
    sharp_ratio_e, sharp_ratio_x = math.nan, math.nan
    sharp_bound, sharp_state = math.nan, math.nan
    sharp_bad = False
    if a_w is not None:
        sharp_cert = s.certificate_at(k, float(a_w))
        sharp = tr.check(sharp_cert, transient=chk.transient)
        sharp_ratio_e, sharp_ratio_x = sharp.error_ratio, sharp.state_envelope_ratio
        sharp_bound, sharp_state = sharp_cert.error_bound, sharp_cert.state_bound
        sharp_bad = linear and (sharp_ratio_e > 1.0 or sharp_ratio_x > 1.0)
    verified = bool(s.verified[k])
    certified_bad = chk.error_ratio > 1.0 or chk.state_envelope_ratio > 1.0 or chk.state_ratio > 1.0
    contradicts = verified and ((applies and certified_bad) or sharp_bad)
    e_norm = np.linalg.norm(tr.e, axis=1)
    x_norm = np.linalg.norm(tr.x, axis=1)
    late = tr.t >= chk.transient
    reason = chk.reason
    if not linear:
        reason = (
            "the model is nonlinear: the certificate is about its linearization at the "
            "origin; " + reason
        )
    if not verified:
        reason = "the grid point is not verified; " + reason
    if sharp_bad:
        reason += "; the run leaves the envelope at the disturbance's own alpha"
    return SpeedCheck(
        v=float(s.grid[k]),
        disturbance=dist.describe(),
        alpha_disturbance=None if a_w is None else float(a_w),
        applies=applies,
        max_error=float(e_norm.max()),
        error_bound=cert.error_bound,
        error_ratio=chk.error_ratio,
        max_state=float(x_norm[late].max()) if late.any() else math.nan,
        state_bound=cert.state_bound,
        state_ratio=chk.state_ratio,
        state_envelope_ratio=chk.state_envelope_ratio,
        transient=chk.transient,
        sharp_error_bound=sharp_bound,
        sharp_state_bound=sharp_state,
        sharp_error_ratio=sharp_ratio_e,
        sharp_state_ratio=sharp_ratio_x,
        ok=chk.ok and not sharp_bad and verified and linear,
        contradicts=contradicts,
        reason=reason,
    )


def _envelopes(
    s: Schedule, k: int, tr: Trajectory, alpha: float, alpha_w: float | None
) -> tuple[Array, Array | None]:
    """The envelopes of eq. (8) at the report's alpha and at the disturbance's own alpha."""
    e0 = float(np.linalg.norm(tr.e[0]))
    env = s.certificate_at(k, alpha).error_envelope(tr.t, e0)
    if alpha_w is None:
        return env, None
    return env, s.certificate_at(k, alpha_w).error_envelope(tr.t, e0)


def _nanmax(values: Sequence[float]) -> float:
    arr = np.asarray([v for v in values if not math.isnan(v)], dtype=np.float64)
    return float(arr.max()) if arr.size else math.nan


# --- the entry function ---------------------------------------------------------------------------
def report(
    model: SymbolicPlant | str | Path,
    speeds: ArrayLike,
    *,
    alpha: float,
    out: str | Path,
    force: bool = False,
    parameter: str = "v",
    parameters: Mapping[str, float] | None = None,
    disturbance: str | AnyDisturbance = DEFAULT_DISTURBANCE,
    t_final: float = 10.0,
    dt: float = 0.01,
    x0: ArrayLike | None = None,
    Q: ArrayLike | None = None,
    R: ArrayLike | None = None,
    observer: Literal["scheduled", "constant"] = "scheduled",
    observer_decay: float | None = None,
    depth: int = 8,
    search: Literal["coarse", "full"] = "coarse",
    rate_bound: float | None = None,
    progress: Callable[[float, str], None] | None = None,
) -> ReportResult:
    """Write the bound certification report of a model over a speed grid.

    Parameters
    ----------
    model : SymbolicPlant, str or Path
        A loaded model, a built-in model's name or a model file (as :func:`load_model` takes).
    speeds : (N,) array
        The grid of the scheduling parameter, strictly increasing, N >= 2.
    alpha : float
        The bound on ||dw/dt|| (Assumption 1) the certificate is for.
    out : str or Path
        The output folder; it receives report.html, certificate.json and figures/.
    force : bool
        Replace an existing ``out`` (refused otherwise, before any work).
    parameter : str
        The scheduling parameter (default "v").
    parameters : mapping, optional
        Overrides of the model's other parameters (``--set NAME=VALUE``).
    disturbance : str or disturbance
        The disturbance of the simulated check: a spec such as the default
        ``"crosswind:vw=10,gust=2,t0=1"`` (built at each speed's plant) or one disturbance
        object shared by every speed.
    t_final, dt : float
        Simulated time and output interval [s] (t_final a whole number of steps).
    x0 : (n,) array, optional
        Initial state of the simulations (default 0).
    Q, R, observer, observer_decay, depth, search, rate_bound
        Passed to :func:`qfi_opt.schedule`.
    progress : callable, optional
        progress(fraction, stage), as for :func:`qfi_opt.schedule`.

    Returns
    -------
    ReportResult

    Raises
    ------
    InputError
        Bad input (checked before any work), including an existing ``out`` without ``force``.
        Nothing is written when any error occurs.
    """
    target = check_target(out, force=force)
    try:
        alpha = float(alpha)
    except (TypeError, ValueError):
        raise InputError(f"alpha must be a number; got {alpha!r}") from None
    if not (math.isfinite(alpha) and alpha >= 0):
        raise InputError(f"alpha (the bound on ||dw/dt||) must be finite and >= 0; got {alpha}")
    times = output_grid(t_final, dt, whole_steps=True)
    tf, h = float(times[-1]), float(times[1] - times[0])
    overrides = dict(parameters or {})
    if isinstance(model, SymbolicPlant):
        plant = model.with_values(**overrides)
    else:
        plant = load_model(model, **overrides)
    info = plant.parameter(parameter)
    grid = np.asarray(speeds, dtype=np.float64)
    if grid.ndim != 1 or grid.size < 2:
        raise InputError(
            f"the grid of {parameter} must be 1-D with at least 2 values; got shape {grid.shape}"
        )
    x0v = np.zeros(plant.n) if x0 is None else np.asarray(x0, dtype=np.float64)
    if x0v.shape != (plant.n,) or not np.all(np.isfinite(x0v)):
        raise InputError(f"x0 must be {plant.n} finite numbers; got shape {x0v.shape}")
    if isinstance(disturbance, str):
        spec = disturbance
        parse_disturbance(spec, plant.linearize(**{parameter: float(grid[0])}))  # fail early
    else:
        spec = as_disturbance(disturbance, plant.nw).describe()
    step = progress or (lambda fraction, stage: None)
    s = schedule(
        plant,
        parameter,
        grid,
        Q=Q,
        R=R,
        alpha=alpha,
        observer=observer,
        observer_decay=observer_decay,
        depth=depth,
        search=search,
        rate_bound=rate_bound,
        progress=lambda fraction, stage: step(0.8 * fraction, stage),
    )
    N = s.grid.size
    w_arg: Any = spec if isinstance(disturbance, str) else as_disturbance(disturbance, plant.nw)
    sim = {"x0": x0v, "w": w_arg, "t_final": tf, "dt": h}
    qfi = simulate_batch(s, v=s.grid, **sim)  # exact discretisation for a linear model
    dists = qfi.disturbances
    runs = [qfi.at(k, s) for k in range(N)]
    linear = plant.is_linear
    checks = tuple(_speed_check(s, k, runs[k], alpha, dists[k], linear) for k in range(N))
    three = sorted({0, (N - 1) // 2, N - 1})
    lqr = simulate_batch(s, v=s.grid[three], **sim, compensate=False)
    pairs = [(runs[k], lqr.at(j, s)) for j, k in enumerate(three)]
    step(0.9, "simulated")
    certified = s.certified
    contradicted = [c for c in checks if c.contradicts]
    consistent = not contradicted
    lo, hi = float(s.grid[0]), float(s.grid[-1])
    unit = f" {info.unit}" if info.unit else ""
    rng = f"[{lo:g}, {hi:g}]{unit}"
    if not certified:
        verdict, reason = "Not certified", s.why_not() or "not proven"
    elif not consistent:
        verdict = "Certificate contradicted by simulation"
        reason = "simulated runs leave a certified bound at " + ", ".join(
            f"{parameter} = {c.v:g}" for c in contradicted[:5]
        )
    else:
        verdict = f"Certified for every {parameter} in {rng}"
        reason = ""
    data: dict[str, Any] = jsonable(
        _certificate_data(
            s,
            plant,
            checks,
            alpha=alpha,
            spec=spec,
            tf=tf,
            dt=h,
            x0=x0v,
            method=qfi.method,
            depth=depth,
            search=search,
            rate_bound=rate_bound,
            observer_decay=observer_decay,
            verdict=verdict,
            reason=reason,
            consistent=consistent,
            three=three,
        )
    )
    validate_certificate(data)
    files = ["certificate.json", "report.html", *(f"figures/{name}" for name, _ in FIGURES)]
    from . import figures

    with atomic_dir(target, force=force) as tmp:
        fig = tmp / "figures"
        fig.mkdir()
        figures.plot_gains(s, fig / "gains.png")
        figures.plot_bounds(s, fig / "bounds.png")
        figures.plot_responses(
            pairs,
            fig / "responses.png",
            titles=[f"{parameter} = {s.grid[k]:g}{unit}" for k in three],
            suptitle=f"{plant.name}: {dists[three[0]].describe()}",
        )
        figures.plot_envelope_check(
            s.grid,
            max_error=np.array([c.max_error for c in checks]),
            error_bound=np.array([c.error_bound for c in checks]),
            sharp_error_bound=np.array([c.sharp_error_bound for c in checks]),
            max_state=np.array([c.max_state for c in checks]),
            state_bound=np.array([c.state_bound for c in checks]),
            sharp_state_bound=np.array([c.sharp_state_bound for c in checks]),
            runs=[
                (
                    runs[k],
                    *_envelopes(s, k, runs[k], alpha, checks[k].alpha_disturbance),
                    f"{parameter} = {s.grid[k]:g}{unit}",
                )
                for k in three
            ],
            path=fig / "envelope.png",
            xlabel=f"{parameter} [{info.unit}]" if info.unit else parameter,
            alpha=alpha,
        )
        text = json.dumps(data, indent=1, sort_keys=True, allow_nan=False) + "\n"
        (tmp / "certificate.json").write_text(text, encoding="utf-8")
        images = {name: (fig / name).read_bytes() for name, _ in FIGURES}
        (tmp / "report.html").write_text(_html(data, images), encoding="utf-8")
    step(1.0, "written")
    return ReportResult(
        out=target,
        files=tuple(files),
        schedule=s,
        checks=checks,
        certified=certified,
        consistent=consistent,
        verdict=verdict,
        reason=reason,
        data=data,
    )


# --- certificate.json -----------------------------------------------------------------------------
def _matrix(M: Array | None) -> Any:
    return None if M is None else np.asarray(M, dtype=np.float64).tolist()


def _certificate_data(
    s: Schedule,
    plant: SymbolicPlant,
    checks: Sequence[SpeedCheck],
    *,
    alpha: float,
    spec: str,
    tf: float,
    dt: float,
    x0: Array,
    method: str,
    depth: int,
    search: str,
    rate_bound: float | None,
    observer_decay: float | None,
    verdict: str,
    reason: str,
    consistent: bool,
    three: Sequence[int],
) -> dict[str, Any]:
    kind, source = _model_source(plant)
    par = s.parameter
    parameters = [
        {
            "name": p.name,
            "value": None if p.name == par else float(plant.values[p.name]),
            "default": p.default,
            "unit": p.unit,
            "doc": p.doc,
            "source": p.source,
            "scheduled": p.name == par,
        }
        for p in plant.parameter_info
    ]

    def signals(sigs: Sequence[Any]) -> list[dict[str, str]]:
        return [{"name": x.name, "unit": x.unit, "doc": x.doc} for x in sigs]

    grid = s.grid
    step = np.diff(grid)
    uniform = bool(np.allclose(step, step[0], rtol=1e-9, atol=0.0))
    # certificate.json has its own layout (versioned by SCHEMA_VERSION): the keys below, picked
    # from the schedule's plain data, so that a field added to the schedule changes nothing here
    rows = [{key: r[key] for key in SPEED_KEYS} for r in s.table()]
    intervals = []
    for c in s.intervals:
        d = {key: getattr(c, key) for key in INTERVAL_KEYS}
        d["matching"] = str(getattr(c, "matching", "") or "")
        d["error_bound"] = alpha * c.error_gain if c.verified else math.inf
        d["state_bound"] = alpha * c.state_gain if c.verified else math.inf
        intervals.append(d)
    tv: dict[str, Any] | None = None
    if s.time_varying is not None:
        t = s.time_varying
        tv = {
            "verified": t.verified,
            "M": t.M,
            "beta": t.beta,
            "P": _matrix(t.P),
            "rate_bound": t.rate_bound,
            "observer": t.observer,
            "bound_gain": t.bound_gain,
            "bound": alpha * t.bound_gain,
            "reason": t.reason,
        }
    sim_rows = [c.as_dict() for c in checks]
    not_applicable = [c.v for c in checks if not c.applies]
    return {
        "schema_version": SCHEMA_VERSION,
        "metadata": {
            "created": _now(),
            "generator": "qfi_opt.report",
            "model": {
                "name": plant.name,
                "source_kind": kind,
                "source": source,
                "sha256": plant.source_sha256,
                "states": signals(plant.states),
                "inputs": signals(plant.inputs),
                "disturbances": signals(plant.disturbances),
                "parameters": parameters,
            },
            "parameter": par,
            "unit": plant.parameter(par).unit,
            "grid": {
                "start": float(grid[0]),
                "stop": float(grid[-1]),
                "count": int(grid.size),
                "uniform": uniform,
            },
            "alpha": alpha,
            "weights": {"Q": _matrix(s.Q), "R": _matrix(s.R)},
            "design": {
                "K": "LQR at each grid point, linear interpolation in between",
                "Kw": "-B(v)^+ Bw(v), exact at every speed",
                "L": "observer LMI at each grid point, linear interpolation in between"
                if s.observer == "scheduled"
                else "one L for the whole range",
                "observer": s.observer,
                "observer_decay": observer_decay,
            },
            "certification": {
                "depth": depth,
                "search": search,
                "rate_bound": rate_bound,
                "solver": "clarabel",
                "solver_settings": dict(sorted(CLARABEL_SETTINGS.items())),
                "lmi_margin": DELTA,
                "verification": "every figure re-verified from the solver's matrices in float64 "
                "with proven rounding margins; the matrices between grid points enclosed by "
                "interval arithmetic on the model's CasADi expressions",
            },
            "simulation": {
                "disturbance": spec,
                "t_final": tf,
                "dt": dt,
                "x0": x0.tolist(),
                "method": method,
                "integrator_rtol": RTOL,
                "integrator_atol": ATOL,
                "check_rtol": CHECK_RTOL,
                "response_speeds": [float(grid[k]) for k in three],
            },
            "versions": _versions(),
        },
        "verdict": {
            "certified": s.certified,
            "consistent": consistent,
            "ok": s.certified and consistent,
            "text": verdict,
            "reason": reason,
            "range": [float(grid[0]), float(grid[-1])],
            "error_bound": alpha * s.interval_error_gain,
            "state_bound": alpha * s.interval_state_gain,
            "time_varying": bool(s.time_varying is not None and s.time_varying.verified),
        },
        "speeds": rows,
        "intervals": intervals,
        "time_varying": tv,
        "simulation": {
            "disturbance": spec,
            "rows": sim_rows,
            "all_ok": all(c.ok for c in checks),
            "worst_error_ratio": _nanmax([c.error_ratio for c in checks]),
            "worst_state_ratio": _nanmax([c.state_ratio for c in checks]),
            "worst_sharp_error_ratio": _nanmax([c.sharp_error_ratio for c in checks]),
            "not_covered": not_applicable,
        },
    }


# --- report.html ----------------------------------------------------------------------------------
def _num(x: Any, digits: int = 4) -> str:
    """A compact number: 4 significant digits, "∞" for inf, "–" for none/nan."""
    if x is None:
        return "–"
    if isinstance(x, str):
        return {"inf": "∞", "-inf": "−∞"}.get(x, x)
    v = float(x)
    if math.isnan(v):
        return "–"
    if math.isinf(v):
        return "∞" if v > 0 else "−∞"
    if v == 0:
        return "0"
    text = f"{v:.{digits}g}"
    if "e" in text:
        mant, exp = text.split("e")
        return f"{mant}·10<sup>{int(exp)}</sup>"
    return text.replace("-", "−")


def _mat(M: Any) -> str:
    rows = np.atleast_2d(np.asarray(M, dtype=np.float64))
    body = "".join(
        "<tr>" + "".join(f"<td>{_num(v, 3)}</td>" for v in row) + "</tr>" for row in rows
    )
    return f'<table class="mat">{body}</table>'


def _eigs(pairs: Sequence[Sequence[float]]) -> str:
    out = []
    for re_, im in pairs:
        if im == 0:
            out.append(_num(re_))
        elif im > 0:
            out.append(f"{_num(re_)} ± {_num(im)}i")
    return "<br>".join(out)


def _e(text: Any) -> str:
    return html.escape(str(text), quote=True)


def _subsample(n: int) -> list[int]:
    if n <= MAX_HTML_ROWS:
        return list(range(n))
    return sorted({round(x) for x in np.linspace(0, n - 1, MAX_HTML_ROWS)})


_CSS = """
:root { --ink:#1d2330; --muted:#5b6475; --line:#d9dee7; --soft:#f5f7fa; --ok:#1e7d3a;
  --okbg:#e8f5ec; --bad:#b3261e; --badbg:#fbeaea; --warn:#8a5a00; --warnbg:#fff6e0; }
* { box-sizing: border-box; }
html { font-size: 15px; }
body { margin: 0; color: var(--ink); background: #fff;
  font-family: system-ui, -apple-system, "Segoe UI", Roboto, "DejaVu Sans", Arial, sans-serif;
  line-height: 1.45; }
main { max-width: 1200px; margin: 0 auto; padding: 24px 28px 40px; }
h1 { font-size: 1.55rem; margin: 0 0 4px; }
h2 { font-size: 1.2rem; margin: 30px 0 10px; padding-bottom: 4px;
  border-bottom: 2px solid var(--line); }
h3 { font-size: 1rem; margin: 18px 0 6px; }
p { margin: 6px 0; }
.sub { color: var(--muted); margin: 0 0 18px; }
.verdict { border-radius: 8px; padding: 16px 20px; margin: 10px 0 18px; border: 2px solid; }
.verdict h2 { border: 0; margin: 0 0 6px; padding: 0; font-size: 1.45rem; }
.verdict.ok { background: var(--okbg); border-color: var(--ok); }
.verdict.ok h2 { color: var(--ok); }
.verdict.bad { background: var(--badbg); border-color: var(--bad); }
.verdict.bad h2 { color: var(--bad); }
.note { background: var(--warnbg); border-left: 4px solid var(--warn); padding: 8px 12px;
  margin: 10px 0; }
.cards { display: grid; grid-template-columns: repeat(auto-fit, minmax(160px, 1fr));
  gap: 10px; margin: 12px 0 4px; }
.card { background: var(--soft); border: 1px solid var(--line); border-radius: 6px;
  padding: 10px 12px; }
.card .k { color: var(--muted); font-size: .82rem; }
.card .v { font-size: 1.25rem; font-weight: 600; font-variant-numeric: tabular-nums; }
.grid2 { display: grid; grid-template-columns: 1fr 1fr; gap: 18px; }
table.data { border-collapse: collapse; width: 100%; font-size: .8rem;
  font-variant-numeric: tabular-nums; }
table.data th, table.data td { border-bottom: 1px solid var(--line); padding: 3px 6px;
  text-align: right; vertical-align: top; white-space: nowrap; }
table.data th { background: var(--soft); position: sticky; top: 0; font-weight: 600; }
table.data td.l, table.data th.l { text-align: left; white-space: normal; }
table.data tbody tr:nth-child(even) { background: #fafbfc; }
table.kv { border-collapse: collapse; font-size: .88rem; }
table.kv th { text-align: left; color: var(--muted); font-weight: 500; padding: 3px 12px 3px 0;
  vertical-align: top; white-space: nowrap; }
table.kv td { padding: 3px 0; }
table.mat { border-collapse: collapse; display: inline-table; vertical-align: middle;
  border-left: 1px solid #8a93a3; border-right: 1px solid #8a93a3; margin: 1px 0; }
table.data table.mat td, table.mat td { padding: 0 4px; border: 0; text-align: right;
  background: transparent; }
.yes { color: var(--ok); font-weight: 600; }
.no { color: var(--bad); font-weight: 600; }
.mono, code { font-family: ui-monospace, "DejaVu Sans Mono", Menlo, Consolas, monospace;
  font-size: .85em; }
.scroll { overflow-x: auto; }
figure { margin: 14px 0 22px; break-inside: avoid; page-break-inside: avoid; }
figure img { max-width: 100%; height: auto; display: block; border: 1px solid var(--line); }
figcaption { color: var(--muted); font-size: .85rem; margin-top: 4px; }
footer { margin-top: 30px; color: var(--muted); font-size: .8rem; border-top: 1px solid var(--line);
  padding-top: 10px; }
@media (max-width: 820px) { .grid2 { grid-template-columns: 1fr; } }
@media print {
  @page { size: A4; margin: 12mm; }
  html { font-size: 10pt; }
  main { max-width: none; padding: 0; }
  .scroll { overflow: visible; }
  table.data { font-size: 7pt; }
  table.data th { position: static; }
  thead { display: table-header-group; }
  tr, .card, .verdict { break-inside: avoid; page-break-inside: avoid; }
  h2 { break-after: avoid; page-break-after: avoid; }
  .verdict, .card, table.data th { -webkit-print-color-adjust: exact; print-color-adjust: exact; }
  section.figs { break-before: page; page-break-before: always; }
}
"""


def _html(data: dict[str, Any], images: Mapping[str, bytes]) -> str:
    d = jsonable(data)
    md, vd, sim = d["metadata"], d["verdict"], d["simulation"]
    model = md["model"]
    par, unit = md["parameter"], md["unit"]
    u = f" {unit}" if unit else ""
    alpha = md["alpha"]
    lo, hi = vd["range"]
    ok = vd["ok"]
    parts: list[str] = []
    add = parts.append
    title = f"{model['name']}: QFI bound certificate over {par} in [{lo:g}, {hi:g}]{u}"
    add("<!DOCTYPE html>")
    add('<html lang="en"><head><meta charset="utf-8">')
    add('<meta name="viewport" content="width=device-width, initial-scale=1">')
    add(f"<title>{_e(title)}</title><style>{_CSS}</style></head><body><main>")
    add(f"<h1>{_e(title)}</h1>")
    add(
        f'<p class="sub">Quasi full information control: design, proof and simulation · '
        f"alpha = {_e(_num(alpha))} (bound on ||dw/dt||) · {md['grid']['count']} grid speeds · "
        f"created {_e(md['created'])}</p>"
    )
    # --- verdict ---
    add(f'<div class="verdict {"ok" if ok else "bad"}" id="verdict">')
    add(f"<h2>{_e(vd['text'])}</h2>")
    if vd["certified"]:
        add(
            "<p>Proven for every frozen speed in the range, with the interpolated gains that are "
            "deployed: A(v) + B(v) K(v) and −L(v) Bw(v) are Hurwitz, and under ||dw/dt|| ≤ "
            f"{_e(_num(alpha))} the estimation error ||ŵ − w|| ultimately stays below "
            f"<b>{_num(vd['error_bound'])}</b> and the state ||x|| below "
            f"<b>{_num(vd['state_bound'])}</b>.</p>"
        )
    else:
        add(f"<p><b>Why:</b> {_e(vd['reason'])}</p>")
    tv = d["time_varying"]
    if tv is not None and tv["verified"]:
        rate = (
            "arbitrarily fast speed changes (observer with the rate correction −dL/dt x)"
            if tv["rate_bound"] is None
            else f"|d{par}/dt| ≤ {_num(tv['rate_bound'])}"
        )
        add(
            f"<p>Time-varying speed: a common Lyapunov function of the closed loop proves "
            f"||[x; e]|| ultimately ≤ <b>{_num(tv['bound'])}</b> for {_e(rate)}.</p>"
        )
    elif tv is not None:
        add(f"<p>Time-varying speed: not certified ({_e(tv['reason'])}).</p>")
    if not vd["consistent"]:
        add(f"<p><b>Simulation:</b> {_e(vd['reason'])}.</p>")
    else:
        add(
            f"<p>Simulation ({_e(sim['disturbance'])}, every grid speed): the worst ||e|| "
            f"reaches {_num(sim['worst_error_ratio'], 3)} of its certified envelope"
            + (
                f", the worst ||x|| {_num(sim['worst_state_ratio'], 3)} of its bound"
                if sim["worst_state_ratio"] is not None
                else ""
            )
            + (
                f"; against the envelope at the disturbance's own alpha, "
                f"{_num(sim['worst_sharp_error_ratio'], 3)}"
                if sim["worst_sharp_error_ratio"] is not None
                else ""
            )
            + ".</p>"
        )
    add("</div>")
    if sim["not_covered"]:
        vs = ", ".join(f"{v:g}" for v in sim["not_covered"][:8])
        add(
            f'<p class="note">At {par} = {_e(vs)}{" …" if len(sim["not_covered"]) > 8 else ""} '
            f"the simulated disturbance's alpha is unknown or exceeds alpha = {_num(alpha)}: the "
            f"certified bounds do not cover those runs (their check at the disturbance's own "
            f"alpha is still shown).</p>"
        )
    sampled = [c for c in d["intervals"] if c["matching"] == "sampled"]
    if sampled:
        add(
            f'<p class="note">On {len(sampled)} of {len(d["intervals"])} intervals the matching '
            f"condition B(v) Kw(v) + Bw(v) = 0 between grid points is checked at sampled values, "
            f"not proven (column “B Kw + Bw = 0” below).</p>"
        )
    residual = [
        r["residual_gain"] for r in d["speeds"] if isinstance(r["residual_gain"], int | float)
    ]
    if residual and max(residual) > 0:
        add(
            f'<p class="note">The state bounds hold up to {_num(max(residual), 2)} × sup ||w|| '
            f"(at most, over the grid): the deployed float gains meet B Kw + Bw = 0 only to "
            f"rounding, and that residual couples w itself into x (column residual_gain of "
            f"certificate.json).</p>"
        )
    # --- key figures ---
    rows = d["speeds"]

    def worst(key: str, fn: Callable[..., Any]) -> Any:
        vals = [r[key] for r in rows if isinstance(r[key], int | float)]
        return fn(vals) if vals else None

    cards = [
        ("error bound over the range", _num(vd["error_bound"])),
        ("state bound over the range", _num(vd["state_bound"])),
        ("slowest certified beta of −L Bw", _num(worst("beta", max)) + " s<sup>−1</sup>"),
        ("slowest certified beta0 of A + B K", _num(worst("beta0", max)) + " s<sup>−1</sup>"),
        ("grid points verified", f"{sum(bool(r['verified']) for r in rows)} / {len(rows)}"),
        (
            "intervals verified",
            f"{sum(bool(c['verified']) for c in d['intervals'])} / {len(d['intervals'])}",
        ),
    ]
    add('<div class="cards">')
    for k, v in cards:
        add(f'<div class="card"><div class="k">{_e(k)}</div><div class="v">{v}</div></div>')
    add("</div>")
    # --- summary ---
    add('<h2 id="summary">Summary</h2><div class="grid2"><div>')
    add('<table class="kv">')
    kv = [
        ("model", f"{_e(model['name'])} ({_e(model['source_kind'])}: {_e(model['source'])})"),
        ("model file SHA-256", f'<span class="mono">{_e(model["sha256"] or "–")}</span>'),
        (
            "x, u, w",
            "; ".join(
                ", ".join(
                    _e(f"{s['name']} [{s['unit']}]" if s["unit"] else s["name"]) for s in model[key]
                )
                for key in ("states", "inputs", "disturbances")
            ),
        ),
        ("scheduling", f"{_e(par)} ∈ [{lo:g}, {hi:g}]{_e(u)}, {md['grid']['count']} points"),
        ("alpha", f"{_num(alpha)} (||dw/dt|| ≤ alpha, Assumption 1)"),
        ("weights", f"Q = {_mat(md['weights']['Q'])} &nbsp; R = {_mat(md['weights']['R'])}"),
        ("K", _e(md["design"]["K"])),
        ("Kw", _e(md["design"]["Kw"])),
        ("L", _e(md["design"]["L"])),
        (
            "solver",
            _e(
                "Clarabel ("
                + ", ".join(f"{k} {v}" for k, v in md["certification"]["solver_settings"].items())
                + f"); LMI margin {md['certification']['lmi_margin']:g}"
            ),
        ),
        (
            "proofs",
            _e(
                f"{md['certification']['verification']}; up to {md['certification']['depth']} "
                f"bisections per interval"
            ),
        ),
        (
            "simulation",
            _e(
                f"{md['simulation']['disturbance']}, t = 0…{md['simulation']['t_final']:g} s, "
                f"dt = {md['simulation']['dt']:g} s, x0 = {md['simulation']['x0']}, "
                f"{md['simulation']['method']} method"
            ),
        ),
        (
            "versions",
            _e(", ".join(f"{k} {v}" for k, v in md["versions"].items())),
        ),
    ]
    for k, v in kv:
        add(f"<tr><th>{_e(k)}</th><td>{v}</td></tr>")
    add("</table></div><div>")
    add('<table class="data"><thead><tr><th class="l">parameter</th><th>value</th>')
    add('<th class="l">unit</th><th class="l">meaning</th><th class="l">source</th></tr></thead>')
    add("<tbody>")
    for p in model["parameters"]:
        value = "scheduled" if p["scheduled"] else _num(p["value"], 6)
        add(
            f'<tr><td class="l"><b>{_e(p["name"])}</b></td><td>{value}</td>'
            f'<td class="l">{_e(p["unit"])}</td><td class="l">{_e(p["doc"])}</td>'
            f'<td class="l">{_e(p["source"])}</td></tr>'
        )
    add("</tbody></table></div></div>")
    # --- per-speed table ---
    add(f'<h2 id="speeds">Design and certificate at each grid speed ({len(rows)})</h2>')
    add(
        "<p>u = K x + Kw ŵ; ||exp(−L Bw t)|| ≤ M e<sup>beta t</sup> and ||exp((A + B K) t)|| ≤ "
        "M0 e<sup>beta0 t</sup>, proven; error bound = alpha M / |beta| (Theorem 1); state bound "
        "the smallest proven ultimate bound on ||x||; margins: how strictly the Lyapunov "
        "inequalities hold.</p>"
    )
    pick = _subsample(len(rows))
    if len(pick) < len(rows):
        add(
            f'<p class="note">{len(pick)} of {len(rows)} rows shown; every row is in '
            f"certificate.json.</p>"
        )
    add('<div class="scroll"><table class="data"><thead><tr>')
    heads = [
        f"{_e(par)}{_e(u)}",
        "K",
        "Kw",
        "L",
        "eig(A + B K)",
        "eig(−L Bw)",
        "M",
        "beta",
        "M0",
        "beta0",
        "error bound",
        "state bound",
        "margins",
        "verified",
    ]
    add("".join(f"<th>{h}</th>" for h in heads) + "</tr></thead><tbody>")
    for i in pick:
        r = rows[i]
        add(
            f"<tr><td><b>{_num(r['v'], 6)}</b></td><td>{_mat(r['K'])}</td><td>{_mat(r['Kw'])}</td>"
            f"<td>{_mat(r['L'])}</td><td>{_eigs(r['eig_A_BK'])}</td>"
            f"<td>{_eigs(r['eig_minus_L_Bw'])}</td><td>{_num(r['M'])}</td>"
            f"<td>{_num(r['beta'])}</td><td>{_num(r['M0'])}</td><td>{_num(r['beta0'])}</td>"
            f"<td>{_num(r['error_bound'])}</td><td>{_num(r['state_bound'])}</td>"
            f"<td>{_num(r['margin_observer'], 2)}<br>{_num(r['margin_closed_loop'], 2)}</td>"
            f"<td>{_yes(r['verified'])}</td></tr>"
        )
    add("</tbody></table></div>")
    # --- intervals and the time-varying certificate ---
    add('<h2 id="intervals">Between grid points</h2>')
    add(
        f"<p>For every interval, A(v) + B(v) K(v) and −L(v) Bw(v) are proven Hurwitz for "
        f"<i>every</i> v in it with the interpolated gains (interval enclosures of the model's "
        f"matrices, bisected where needed); the bounds hold on the whole interval at alpha = "
        f"{_num(alpha)}.</p>"
    )
    ints = d["intervals"]
    pick = _subsample(len(ints))
    if len(pick) < len(ints):
        add(
            f'<p class="note">{len(pick)} of {len(ints)} intervals shown; every one is in '
            f"certificate.json.</p>"
        )
    add('<div class="scroll"><table class="data"><thead><tr>')
    for h in (
        f"interval{_e(u)}",
        "pieces",
        "worst beta",
        "worst beta0",
        "error bound",
        "state bound",
        "B Kw + Bw = 0",
        "verified",
    ):
        add(f"<th>{h}</th>")
    add('<th class="l">reason</th></tr></thead><tbody>')
    for i in pick:
        c = ints[i]
        add(
            f"<tr><td>[{_num(c['lo'], 6)}, {_num(c['hi'], 6)}]</td><td>{c['pieces']}</td>"
            f"<td>{_num(c['beta'])}</td><td>{_num(c['beta0'])}</td>"
            f"<td>{_num(c['error_bound'])}</td><td>{_num(c['state_bound'])}</td>"
            f"<td>{_e(c['matching'] or '–')}</td>"
            f'<td>{_yes(c["verified"])}</td><td class="l">{_e(c["reason"])}</td></tr>'
        )
    add("</tbody></table></div>")
    add("<h3>Time-varying speed</h3>")
    if tv is None:
        add("<p>No time-varying certificate was computed.</p>")
    else:
        add('<table class="kv">')
        for k, v in (
            ("verified", _yes(tv["verified"])),
            ("observer", _e(tv["observer"])),
            (
                "rate of the speed",
                "any (rate-corrected observer)"
                if tv["rate_bound"] is None
                else f"|d{_e(par)}/dt| ≤ {_num(tv['rate_bound'])}",
            ),
            ("M, beta", f"{_num(tv['M'])}, {_num(tv['beta'])} s<sup>−1</sup>"),
            ("ultimate bound on ||[x; e]||", _num(tv["bound"])),
            ("reason", _e(tv["reason"] or "–")),
        ):
            add(f"<tr><th>{_e(k)}</th><td>{v}</td></tr>")
        add("</table>")
    # --- simulation ---
    add('<h2 id="simulation">Simulated check</h2>')
    add(
        f"<p>The QFI law simulated at every grid speed under {_e(sim['disturbance'])}; the "
        f"worst ||e(t)|| against the certified envelope of eq. (8) and the worst ||x(t)|| after "
        f"the transient against the state bound (ratios ≤ 1 inside). “sharp”: the envelope at "
        f"the disturbance's own alpha, a tighter test of the same theorem.</p>"
    )
    srows = sim["rows"]
    pick = _subsample(len(srows))
    if len(pick) < len(srows):
        add(
            f'<p class="note">{len(pick)} of {len(srows)} speeds shown; every one is in '
            f"certificate.json.</p>"
        )
    add('<div class="scroll"><table class="data"><thead><tr>')
    for h in (
        f"{_e(par)}{_e(u)}",
        "alpha of w",
        "max ||e||",
        "error bound",
        "ratio",
        "sharp",
        "max ||x||",
        "state bound",
        "ratio",
        "sharp",
        "inside",
    ):
        add(f"<th>{h}</th>")
    add("</tr></thead><tbody>")
    for i in pick:
        c = srows[i]
        add(
            f"<tr><td><b>{_num(c['v'], 6)}</b></td><td>{_num(c['alpha_disturbance'])}</td>"
            f"<td>{_num(c['max_error'])}</td><td>{_num(c['error_bound'])}</td>"
            f"<td>{_num(c['error_ratio'], 3)}</td><td>{_num(c['sharp_error_ratio'], 3)}</td>"
            f"<td>{_num(c['max_state'])}</td><td>{_num(c['state_bound'])}</td>"
            f"<td>{_num(c['state_ratio'], 3)}</td><td>{_num(c['sharp_state_ratio'], 3)}</td>"
            f"<td>{_yes(c['ok'])}</td></tr>"
        )
    add("</tbody></table></div>")
    # --- figures ---
    add('<section class="figs"><h2 id="figures">Figures</h2>')
    for name, caption in FIGURES:
        b64 = base64.b64encode(images[name]).decode("ascii")
        add(
            f'<figure><img alt="{_e(caption)}" src="data:image/png;base64,{b64}">'
            f"<figcaption>{_e(caption)} (figures/{_e(name)})</figcaption></figure>"
        )
    add("</section>")
    cmd = ""
    if md["grid"]["uniform"] and model["source_kind"] == "builtin":
        sets = "".join(
            f" --set {p['name']}={p['value']:g}"
            for p in model["parameters"]
            if not p["scheduled"] and p["value"] != p["default"]
        )
        cmd = (
            f"qfi-opt report {model['name']}{sets} --speeds {lo:g}:{hi:g}:{md['grid']['count']} "
            f"--alpha {alpha:g} --disturbance {md['simulation']['disturbance']} --out DIR"
        )
    add(
        "<footer>Written by qfi_opt.report. All figures are in certificate.json "
        "(schema qfi_opt/certificate.schema.json)."
        + (f' Re-run: <span class="mono">{_e(cmd)}</span>' if cmd else "")
        + "</footer>"
    )
    add("</main></body></html>")
    return "\n".join(parts) + "\n"


def _yes(flag: Any) -> str:
    return '<span class="yes">yes</span>' if flag else '<span class="no">no</span>'
