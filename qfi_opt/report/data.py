"""The data model of certificate.json: its contents built from a schedule and its simulated
checks, its JSON Schema (``qfi_opt/certificate.schema.json``) and the check against it.

Everything here is plain data taken from the schedule, the simulations and the certificates;
no figure is computed here. The run's time stamp is kept in one field, ``metadata.created``
(``SOURCE_DATE_EPOCH`` fixes it); apart from it, the same input gives the same data.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import functools
import importlib.metadata
import importlib.resources
import json
import math
import os
import platform
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..arguments import checked, instance
from ..design import SIGNS
from ..errors import InputError
from ..lmi import DELTA
from ..robust import RobustCertificate
from ..schedule import Schedule
from ..sdp import CLARABEL_SETTINGS
from ..simulate import ATOL, CHECK_RTOL, RTOL
from ..symbolic import SymbolicPlant
from ..units import units_data
from .tightness import WorstCaseRow

Array = NDArray[np.float64]

#: The version of certificate.json's layout (``schema_version`` in the file). 2: the decay
#: rates are named sigma (the paper's beta; beta is the 4WS sideslip angle), metadata.units,
#: the report's parameter presets, the worst-case block and the coverage of the simulated check.
SCHEMA_VERSION = 2
#: The decay rates' names in certificate.json (sigma) for the schedule's (the paper's beta).
RENAMED = {"beta": "sigma", "beta0": "sigma0"}
#: Packages whose versions the certificate records.
PACKAGES = ("qfi_opt", "numpy", "scipy", "casadi", "cvxpy", "clarabel", "matplotlib")
#: The keys of a row of ``speeds`` in certificate.json (from :meth:`Schedule.table`, with the
#: decay rates renamed by RENAMED).
SPEED_KEYS = (
    "v",
    "K",
    "Kw",
    "L",
    "eig_A_BK",
    "eig_minus_L_Bw",
    "M",
    "sigma",
    "M0",
    "sigma0",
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
    "sigma",
    "sigma0",
    "error_gain",
    "state_gain",
    "reason",
)
#: Longest violation message :func:`validate_certificate` quotes (the rest is cut).
_MAX_MESSAGE = 300


# --- the records ---------------------------------------------------------------------------------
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


@dataclass(frozen=True)
class Verdict:
    """The report's verdict: ``text`` ("Certified for every v in [5, 60] m/s", ...) and why not.

    ``certified``: every grid point and interval is proven; ``consistent``: no simulation leaves
    a bound that covers it.
    """

    certified: bool
    consistent: bool
    text: str
    reason: str

    @property
    def ok(self) -> bool:
        return self.certified and self.consistent


@dataclass(frozen=True, eq=False)
class RunSettings:
    """How the report was run: alpha, the schedule's options and the simulated check's."""

    alpha: float
    depth: int
    search: str
    rate_bound: float | None
    observer_decay: float | None
    disturbance: str
    t_final: float
    dt: float
    x0: Array
    method: str
    response_speeds: tuple[int, ...]
    presets: Mapping[str, str] = dataclasses.field(default_factory=dict)
    user_set: frozenset[str] = frozenset()


# --- the schema ---------------------------------------------------------------------------------
def certificate_schema() -> dict[str, Any]:
    """The JSON Schema of certificate.json (shipped as ``qfi_opt/certificate.schema.json``)."""
    text = (importlib.resources.files("qfi_opt") / "certificate.schema.json").read_text("utf-8")
    out: dict[str, Any] = json.loads(text)
    return out


def _validator(schema: Mapping[str, Any]) -> Any:
    """The ``jsonschema`` validator of the schema's ``$schema`` draft, the schema checked first."""
    import jsonschema

    root = dict(schema)
    cls = jsonschema.validators.validator_for(root)
    try:
        cls.check_schema(root)
    except jsonschema.SchemaError as exc:
        raise InputError(
            f"the certificate schema is not a valid JSON Schema: {exc.message}"
        ) from None
    return cls(root)


@functools.cache
def _shipped_validator() -> Any:
    return _validator(certificate_schema())


@checked(data=instance(dict, what="a certificate (a dict, as read from certificate.json)"))
def validate_certificate(data: Any, schema: Mapping[str, Any] | None = None) -> None:
    """Check certificate.json's contents against its JSON Schema; raise InputError if it fails.

    The check is the ``jsonschema`` package's validator for the schema's ``$schema`` draft
    (2020-12). The message names the most relevant violation (``jsonschema``'s best match) with
    its JSON path, on one line, and how many more there are.
    """
    import jsonschema

    validator = _shipped_validator() if schema is None else _validator(schema)
    errors = list(validator.iter_errors(data))
    if errors:
        first = jsonschema.exceptions.best_match(errors)
        assert first is not None
        message = " ".join(first.message.split())
        if len(message) > _MAX_MESSAGE:
            message = message[: _MAX_MESSAGE - 1] + "…"
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise InputError(
            f"certificate does not follow its schema: {first.json_path}: {message}{more}"
        )


# --- metadata ----------------------------------------------------------------------------------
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


def _matrix(M: Array | None) -> Any:
    return None if M is None else np.asarray(M, dtype=np.float64).tolist()


def _signals(sigs: Sequence[Any]) -> list[dict[str, str]]:
    return [{"name": x.name, "unit": x.unit, "doc": x.doc} for x in sigs]


def _model_data(plant: SymbolicPlant, parameter: str, run: RunSettings) -> dict[str, Any]:
    """metadata.model: the model, its signals and its parameters (the scheduled one marked,
    ``preset`` the source of a report preset that replaced the model's default, else "";
    ``user_set`` whether the user gave the value)."""
    kind, source = _model_source(plant)
    parameters = [
        {
            "name": p.name,
            "value": None if p.name == parameter else float(plant.values[p.name]),
            "default": p.default,
            "unit": p.unit,
            "doc": p.doc,
            "source": p.source,
            "scheduled": p.name == parameter,
            "preset": run.presets.get(p.name, ""),
            "user_set": p.name in run.user_set,
        }
        for p in plant.parameter_info
    ]
    return {
        "name": plant.name,
        "source_kind": kind,
        "source": source,
        "sha256": plant.source_sha256,
        "states": _signals(plant.states),
        "inputs": _signals(plant.inputs),
        "disturbances": _signals(plant.disturbances),
        "parameters": parameters,
    }


def _grid_data(grid: Array) -> dict[str, Any]:
    step = np.diff(grid)
    uniform = bool(np.allclose(step, step[0], rtol=1e-9, atol=0.0))
    return {
        "start": float(grid[0]),
        "stop": float(grid[-1]),
        "count": int(grid.size),
        "uniform": uniform,
    }


def _design_data(s: Schedule, observer_decay: float | None) -> dict[str, Any]:
    how_k = "LQR" if s.K_method == "lqr" else "decay-rate LMI"
    if s.K_method == "lmi":
        how_k += f" (decay {s.state_decay:g} 1/s)" if s.state_decay else " (the LQR loop's decay)"
    asked = [f"decay {observer_decay:g} 1/s"] if observer_decay is not None else []
    if s.max_observer_gain is not None:
        asked.append(f"||L|| <= {s.max_observer_gain:g}")
    how_l = "observer LMI at each grid point" if s.observer == "scheduled" else "one L"
    how_l += f" ({', '.join(asked)})" if asked else ""
    return {
        "K": f"{how_k} at each grid point, linear interpolation in between",
        "Kw": "-B(v)^+ Bw(v), exact at every speed",
        "L": how_l
        + (
            ", linear interpolation in between"
            if s.observer == "scheduled"
            else " for the whole range"
        ),
        "observer": s.observer,
        "observer_decay": observer_decay,
        "K_method": s.K_method,
        "state_decay": s.state_decay,
        "max_observer_gain": s.max_observer_gain,
        "K_convention": SIGNS["paper"],
    }


def _certification_data(run: RunSettings) -> dict[str, Any]:
    return {
        "depth": run.depth,
        "search": run.search,
        "rate_bound": run.rate_bound,
        "solver": "clarabel",
        "solver_settings": dict(sorted(CLARABEL_SETTINGS.items())),
        "lmi_margin": DELTA,
        "verification": "every figure re-verified from the solver's matrices in float64 "
        "with proven rounding margins; the matrices between grid points enclosed by "
        "interval arithmetic on the model's CasADi expressions",
    }


def _simulation_settings(run: RunSettings, grid: Array) -> dict[str, Any]:
    return {
        "disturbance": run.disturbance,
        "t_final": run.t_final,
        "dt": run.dt,
        "x0": run.x0.tolist(),
        "method": run.method,
        "integrator_rtol": RTOL,
        "integrator_atol": ATOL,
        "check_rtol": CHECK_RTOL,
        "response_speeds": [float(grid[k]) for k in run.response_speeds],
    }


def _metadata(s: Schedule, plant: SymbolicPlant, run: RunSettings) -> dict[str, Any]:
    """The ``metadata`` block: what was run, with which model, options and packages."""
    return {
        "created": _now(),
        "generator": "qfi_opt.report",
        "model": _model_data(plant, s.parameter, run),
        "parameter": s.parameter,
        "unit": plant.parameter(s.parameter).unit,
        "grid": _grid_data(s.grid),
        "units": units_data(plant.states, plant.inputs, plant.disturbances),
        "alpha": run.alpha,
        "weights": {"Q": _matrix(s.Q), "R": _matrix(s.R)},
        "design": _design_data(s, run.observer_decay),
        "certification": _certification_data(run),
        "simulation": _simulation_settings(run, s.grid),
        "versions": _versions(),
    }


# --- what is certified and what the simulation shows -----------------------------------------------
def _slowest(s: Schedule) -> tuple[float, float]:
    """The slowest certified decay rates (sigma of -L Bw, sigma0 of A + B K) over the whole
    range: the largest over the grid points and every interval's pieces (inf if not proven)."""
    if not s.certified:
        return math.inf, math.inf
    pts = s.points
    sigma = max(float(pts.observer.beta.max()), *(c.beta for c in s.intervals))
    sigma0 = max(float(pts.closed_loop.beta.max()), *(c.beta0 for c in s.intervals))
    return sigma, sigma0


def _verdict_data(s: Schedule, verdict: Verdict, alpha: float) -> dict[str, Any]:
    sigma, sigma0 = _slowest(s)
    return {
        "certified": s.certified,
        "consistent": verdict.consistent,
        "ok": s.certified and verdict.consistent,
        "text": verdict.text,
        "reason": verdict.reason,
        "range": [float(s.grid[0]), float(s.grid[-1])],
        "error_bound": alpha * s.interval_error_gain,
        "state_bound": alpha * s.interval_state_gain,
        "sigma": sigma,
        "sigma0": sigma0,
        "time_varying": bool(s.time_varying is not None and s.time_varying.verified),
    }


def _intervals_data(s: Schedule, alpha: float) -> list[dict[str, Any]]:
    intervals = []
    back = {new: old for old, new in RENAMED.items()}
    for c in s.intervals:
        d = {key: getattr(c, back.get(key, key)) for key in INTERVAL_KEYS}
        d["matching"] = str(getattr(c, "matching", "") or "")
        d["error_bound"] = alpha * c.error_gain if c.verified else math.inf
        d["state_bound"] = alpha * c.state_gain if c.verified else math.inf
        intervals.append(d)
    return intervals


def _time_varying_data(s: Schedule, alpha: float) -> dict[str, Any] | None:
    if s.time_varying is None:
        return None
    t = s.time_varying
    return {
        "verified": t.verified,
        "M": t.M,
        "sigma": t.beta,
        "P": _matrix(t.P),
        "rate_bound": t.rate_bound,
        "observer": t.observer,
        "bound_gain": t.bound_gain,
        "bound": alpha * t.bound_gain,
        "reason": t.reason,
    }


def _nanmax(values: Sequence[float]) -> float:
    arr = np.asarray([v for v in values if not math.isnan(v)], dtype=np.float64)
    return float(arr.max()) if arr.size else math.nan


def _alpha_excess(checks: Sequence[SpeedCheck], alpha: float) -> dict[str, Any] | None:
    """Where the simulated disturbance's own alpha exceeds the certified one, and by how much
    (None when it never does)."""
    over = [
        c
        for c in checks
        if c.alpha_disturbance is not None and c.alpha_disturbance > alpha * (1 + 1e-12)
    ]
    if not over:
        return None
    worst = max(over, key=lambda c: float(c.alpha_disturbance or 0.0))
    top = float(worst.alpha_disturbance or 0.0)
    return {
        "count": len(over),
        "at": [c.v for c in over],
        "max_alpha": top,
        "max_at": worst.v,
        "excess": top - alpha,
        "factor": top / alpha if alpha > 0 else math.inf,
    }


def coverage_text(
    excess: Mapping[str, Any] | None,
    unknown: int,
    total: int,
    alpha: float,
    units: Mapping[str, str],
) -> str:
    """One line: which runs the certified bounds do not cover and why ("" when they cover all)."""
    parts = []
    ua = f" {units['alpha']}" if units.get("alpha", "1") != "1" else ""
    if excess is not None:
        factor = (
            f"{excess['factor']:.3g} times alpha"
            if math.isfinite(excess["factor"])
            else "alpha is 0"
        )
        parts.append(
            f"the disturbance's alpha (sup ||dw/dt||) exceeds the certified alpha = {alpha:.4g}{ua} "
            f"at {excess['count']} of {total} speeds: by up to {excess['excess']:.4g}{ua} "
            f"(alpha of w = {excess['max_alpha']:.4g}{ua} at {units['parameter']} = "
            f"{excess['max_at']:g}{units['parameter_unit']}, {factor})"
        )
    if unknown:
        parts.append(f"the disturbance's alpha is unknown at {unknown} of {total} speeds")
    return "; ".join(parts)


def _simulation_data(
    spec: str, checks: Sequence[SpeedCheck], alpha: float, units: Mapping[str, str]
) -> dict[str, Any]:
    excess = _alpha_excess(checks, alpha)
    unknown = sum(c.alpha_disturbance is None for c in checks)
    return {
        "disturbance": spec,
        "rows": [c.as_dict() for c in checks],
        "all_ok": all(c.ok for c in checks),
        "worst_error_ratio": _nanmax([c.error_ratio for c in checks]),
        "worst_state_ratio": _nanmax([c.state_ratio for c in checks]),
        "worst_sharp_error_ratio": _nanmax([c.sharp_error_ratio for c in checks]),
        "not_covered": [c.v for c in checks if not c.applies],
        "alpha_excess": excess,
        "coverage": coverage_text(excess, unknown, len(checks), alpha, units),
    }


def _extremes(values: Sequence[float]) -> dict[str, float]:
    arr = np.asarray([v for v in values if not math.isnan(v)], dtype=np.float64)
    if not arr.size:
        return {"min": math.nan, "max": math.nan}
    return {"min": float(arr.min()), "max": float(arr.max())}


def _worst_case_data(rows: Sequence[WorstCaseRow], run: RunSettings) -> dict[str, Any]:
    """The ``worst_case`` block: the worst-case disturbances' peaks against the bounds."""
    return {
        "description": "at every grid speed, the disturbance with ||dw/dt|| <= alpha that drives "
        "||w_hat - w|| (error) or ||x|| (state) furthest at t = T, from rest (x(0) = 0, "
        "w(0) = 0, w_hat(0) = 0): dw/dt = alpha G' exp(F'(T - t)) C' c / ||.||, bang-bang for "
        "one disturbance channel, c searched for several outputs (qfi_opt.worst_case_disturbance)",
        "horizon": run.t_final,
        "dt": run.dt,
        "rows": [r.as_dict() for r in rows],
        "error_ratio": _extremes([r.error_ratio for r in rows]),
        "state_ratio": _extremes([r.state_ratio for r in rows]),
        "contradicted": [r.v for r in rows if r.contradicts],
    }


def _uncertain_data(rob: RobustCertificate, plant: SymbolicPlant) -> dict[str, Any]:
    """The ``uncertain`` block: the robust certificate over the box (its
    :meth:`RobustCertificate.as_dict`, the regions' decay rates renamed by RENAMED) and the units
    of the scheduling and the uncertain parameters."""
    d = rob.as_dict()

    def regions(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
        return [{RENAMED.get(k, k): x for k, x in r.items()} for r in rows]

    units = {k: plant.parameter(k).unit for k in (rob.parameter, *rob.box.names)}
    return {**d, "units": units, **{k: regions(d[k]) for k in ("intervals", "boxes", "cells")}}


def certificate_data(
    s: Schedule,
    plant: SymbolicPlant,
    checks: Sequence[SpeedCheck],
    verdict: Verdict,
    run: RunSettings,
    worst: Sequence[WorstCaseRow] = (),
) -> dict[str, Any]:
    """The contents of certificate.json (before :func:`qfi_opt.output.jsonable`).

    Its blocks in order; a new section of the report adds its own block (and its definition in
    certificate.schema.json) after these.
    """
    # certificate.json has its own layout (versioned by SCHEMA_VERSION): the keys below, picked
    # from the schedule's plain data, so that a field added to the schedule changes nothing here
    back = {new: old for old, new in RENAMED.items()}
    rows = [{key: r[back.get(key, key)] for key in SPEED_KEYS} for r in s.table()]
    md = _metadata(s, plant, run)
    units = {
        "alpha": md["units"]["alpha"],
        "parameter": s.parameter,
        "parameter_unit": f" {md['unit']}" if md["unit"] else "",
    }
    out = {
        "schema_version": SCHEMA_VERSION,
        "metadata": md,
        "verdict": _verdict_data(s, verdict, run.alpha),
        "speeds": rows,
        "intervals": _intervals_data(s, run.alpha),
        "time_varying": _time_varying_data(s, run.alpha),
        "simulation": _simulation_data(run.disturbance, checks, run.alpha, units),
        "worst_case": _worst_case_data(worst, run),
    }
    if s.uncertain is not None:  # an optional section: the robust certificate over a box
        out["uncertain"] = _uncertain_data(s.uncertain, plant)
    return out
