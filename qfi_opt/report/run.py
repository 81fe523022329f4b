"""The entry function :func:`report`: inputs checked, the schedule, the simulated check at every
grid speed, the verdict, then certificate.json, report.html and the figures written atomically."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..arguments import checked, grid, instance, integer, matrix, one_of, optional, path, real
from ..disturbances import (
    AnyDisturbance,
    Disturbance,
    Function_,
    RateSamples,
    Samples,
    as_disturbance,
    parse_disturbance,
)
from ..errors import InputError, option
from ..output import atomic_dir, check_target, jsonable
from ..schedule import Schedule, schedule
from ..simulate import Trajectory, output_grid
from ..sweep import simulate_batch, simulate_chunks
from ..symbolic import SymbolicPlant, load_model
from .check import envelopes, speed_check
from .data import RunSettings, SpeedCheck, Verdict, certificate_data, validate_certificate
from .render import FIGURES
from .sampled import FIGURE as SAMPLED_FIGURE
from .sampled import SampledSection, check_dt_controller, sampled_data, sampled_section
from .tightness import WorstCaseRow, WorstCaseRuns, worst_case_runs

__all__ = ["DEFAULT_DISTURBANCE", "ReportResult", "report"]

Array = NDArray[np.float64]

#: The disturbance simulated by default: the paper's 10 m/s crosswind (sec. 5.2) as a 1-cosine
#: gust of 2 s starting at t = 1 s (a finite alpha, and e(0) = 0).
DEFAULT_DISTURBANCE = "crosswind:vw=10,gust=2,t0=1"
#: Grids with more speeds x output samples than this are simulated chunk by chunk (bounded
#: memory: only the runs the figures show are kept); smaller ones in one simulate_batch call.
CHUNKED_SAMPLES = 5_000_000


@dataclass(frozen=True, eq=False)
class ReportResult:
    """What :func:`report` wrote and found.

    ``certified``: every grid point and every interval between them is proven
    (:attr:`Schedule.certified`); ``consistent``: no simulation leaves a bound that covers it;
    ``ok`` both (and, with ``dt_controller``, the sampled controller's certificate verified and
    not contradicted: ``sampled``). ``files``: the written files relative to ``out``; ``data``:
    the contents of certificate.json (non-finite numbers as "inf"/"-inf", nan as None).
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
    sampled: SampledSection | None = None

    @property
    def ok(self) -> bool:
        return self.certified and self.consistent and (self.sampled is None or self.sampled.ok)


@dataclass(frozen=True, eq=False)
class _Inputs:
    """The checked inputs: the model with its overrides, the grid, and the simulated check's
    initial state, disturbance (``spec`` its description, ``w`` what is simulated) and times."""

    plant: SymbolicPlant
    presets: dict[str, str]
    user_set: tuple[str, ...]
    parameter: str
    unit: str
    grid: Array
    alpha: float
    x0: Array
    spec: str
    w: str | AnyDisturbance
    t_final: float
    dt: float


@dataclass(frozen=True, eq=False)
class _Runs:
    """The simulations: the QFI law at every grid speed, each checked, and against LQR at the
    three response speeds (``three``: their grid indices)."""

    method: str
    disturbances: tuple[AnyDisturbance, ...]
    runs: Mapping[int, Trajectory]  # every grid speed, or the three shown (chunked grids)
    checks: tuple[SpeedCheck, ...]
    three: list[int]
    pairs: list[tuple[Trajectory, Trajectory]]
    worst: WorstCaseRuns


# --- the steps -----------------------------------------------------------------------------------
def _check_alpha(alpha: Any) -> float:
    try:
        alpha = float(alpha)
    except (TypeError, ValueError):
        raise InputError(f"{option('alpha')} must be a number; got {alpha!r}") from None
    if not (math.isfinite(alpha) and alpha >= 0):
        raise InputError(
            f"{option('alpha')} (the bound on ||dw/dt||) must be finite and >= 0; got {alpha}"
        )
    return alpha


def _check_inputs(
    model: SymbolicPlant | str | Path,
    speeds: ArrayLike,
    alpha: Any,
    parameter: str,
    parameters: Mapping[str, float] | None,
    disturbance: str | AnyDisturbance,
    t_final: float,
    dt: float,
    x0: ArrayLike | None,
) -> _Inputs:
    """Every input of :func:`report` checked, in this order, before any work."""
    a = _check_alpha(alpha)
    times = output_grid(t_final, dt, whole_steps=True)
    overrides = dict(parameters or {})
    if isinstance(model, SymbolicPlant):
        plant = model.with_values(**overrides)
    else:
        plant = load_model(model, **overrides)
    plant, presets = _with_presets(plant, set(overrides) | {parameter})
    info = plant.parameter(parameter)
    grid = np.asarray(speeds, dtype=np.float64)
    if grid.ndim != 1 or grid.size < 2:
        raise InputError(
            f"the grid of {parameter} must be 1-D with at least 2 values; got shape {grid.shape}"
        )
    x0v = np.zeros(plant.n) if x0 is None else np.asarray(x0, dtype=np.float64)
    if x0v.shape != (plant.n,) or not np.all(np.isfinite(x0v)):
        raise InputError(f"x0 must be {plant.n} finite numbers; got shape {x0v.shape}")
    w: str | AnyDisturbance
    if isinstance(disturbance, str):
        spec = w = disturbance
        parse_disturbance(spec, plant.linearize(**{parameter: float(grid[0])}))  # fail early
    else:
        w = as_disturbance(disturbance, plant.nw)
        spec = w.describe()
    tf, h = float(times[-1]), float(times[1] - times[0])
    given = tuple(sorted(overrides))
    return _Inputs(plant, presets, given, parameter, info.unit, grid, a, x0v, spec, w, tf, h)


def _with_presets(plant: SymbolicPlant, given: set[str]) -> tuple[SymbolicPlant, dict[str, str]]:
    """The model with its report presets (a model's ``REPORT_PARAMETERS``: name -> (value,
    source), e.g. the 4WS car's real wind area) where the user left the model's default, and
    {name: source} of the presets applied."""
    table = getattr(plant.module, "REPORT_PARAMETERS", None) or {}
    use = {
        name: (float(value), str(source))
        for name, (value, source) in table.items()
        if name not in given and plant.values.get(name) == plant.defaults.get(name)
    }
    if not use:
        return plant, {}
    out = plant.with_values(**{name: value for name, (value, _) in use.items()})
    return out, {name: source for name, (_, source) in use.items()}


def _batches(s: Schedule, sim: dict[str, Any], samples: int, bulk: Mapping[str, Any]) -> Any:
    """(index of the first speed, BatchTrajectory) of the grid's QFI runs: one batch, or chunks
    of at most CHUNKED_SAMPLES speed-samples; with ``bulk`` (a client and/or chunk,
    :mod:`qfi_opt.distributed`) each batch is simulated in chunks on the cluster."""
    N = s.grid.size
    if samples <= CHUNKED_SAMPLES:
        return [(0, simulate_batch(s, v=s.grid, **sim, **bulk))]
    if not bulk:
        return simulate_chunks(s, v=s.grid, **sim)
    per = max(1, CHUNKED_SAMPLES // (samples // N))
    return ((a, simulate_batch(s, v=s.grid[a : a + per], **sim, **bulk)) for a in range(0, N, per))


def _simulate(s: Schedule, inp: _Inputs, bulk: Mapping[str, Any]) -> _Runs:
    """The QFI law at every grid speed (checked against its certificate), and LQR at three;
    ``bulk``: the client and chunk of the grid's simulations (:mod:`qfi_opt.distributed`).

    Grids of more than CHUNKED_SAMPLES speed-samples are simulated chunk by chunk
    (:func:`qfi_opt.sweep.simulate_chunks`): each run is checked as its chunk is done and only
    the three shown in the figures are kept."""
    N = s.grid.size
    sim: dict[str, Any] = {"x0": inp.x0, "w": inp.w, "t_final": inp.t_final, "dt": inp.dt}
    linear = inp.plant.is_linear
    three = sorted({0, (N - 1) // 2, N - 1})
    samples = N * (round(inp.t_final / inp.dt) + 1)
    chunks = _batches(s, sim, samples, bulk)  # exact discretisation for a linear model
    dists: list[AnyDisturbance] = []
    runs: dict[int, Trajectory] = {}
    checks_: list[SpeedCheck] = []
    method = "exact"
    for a, batch in chunks:
        method = batch.method
        for j in range(batch.v.size):
            run, k = batch.at(j, s), a + j
            dists.append(batch.disturbances[j])
            checks_.append(speed_check(s, k, run, inp.alpha, dists[k], linear))
            if samples <= CHUNKED_SAMPLES or k in three:
                runs[k] = run
    checks = tuple(checks_)
    lqr = simulate_batch(s, v=s.grid[three], **sim, compensate=False)
    pairs = [(runs[k], lqr.at(j, s)) for j, k in enumerate(three)]
    worst = worst_case_runs(s, inp.alpha, inp.t_final, inp.dt)
    return _Runs(method, tuple(dists), runs, checks, three, pairs, worst)


def _verdict(s: Schedule, r: _Runs, inp: _Inputs) -> Verdict:
    certified = s.certified
    runs: list[SpeedCheck | WorstCaseRow] = [*r.checks, *r.worst.rows]
    contradicted = [c for c in runs if c.contradicts]
    consistent = not contradicted
    lo, hi = float(s.grid[0]), float(s.grid[-1])
    unit = f" {inp.unit}" if inp.unit else ""
    if not certified:
        return Verdict(certified, consistent, "Not certified", s.why_not() or "not proven")
    if not consistent:
        where = sorted({c.v for c in contradicted})
        reason = "simulated runs leave a certified bound at " + ", ".join(
            f"{inp.parameter} = {v:g}" for v in where[:5]
        )
        return Verdict(certified, consistent, "Certificate contradicted by simulation", reason)
    text = f"Certified for every {inp.parameter} in [{lo:g}, {hi:g}]{unit}"
    if s.uncertain is not None:  # and every car of the box
        units = {k: inp.plant.parameter(k).unit for k in s.uncertain.box.names}
        text += " and every " + s.uncertain.box_text(units)
    return Verdict(certified, consistent, text, "")


def _envelope_data(s: Schedule, inp: _Inputs, r: _Runs) -> Any:
    """What the envelope figure draws: the bounds, the worst cases' and the stated
    disturbance's peaks at every grid speed, and three runs in time."""
    from ..figures import EnvelopeData, TimePanel
    from ..units import norm_unit

    unit = f" {inp.unit}" if inp.unit else ""
    checks, rows = r.checks, r.worst.rows

    def col(items: Sequence[Any], key: str) -> Array:
        return np.array([getattr(c, key) for c in items], dtype=np.float64)

    panels = []
    for k in r.three:
        env, sharp = envelopes(s, k, r.runs[k], inp.alpha, checks[k].alpha_disturbance)
        worst = np.linalg.norm(r.worst.error_runs.e[k], axis=1)
        stated = np.linalg.norm(r.runs[k].e, axis=1)
        title = f"{inp.parameter} = {s.grid[k]:g}{unit}"
        panels.append(TimePanel(r.runs[k].t, worst, stated, env, sharp, title))
    return EnvelopeData(
        v=s.grid,
        xlabel=f"{inp.parameter} [{inp.unit}]" if inp.unit else inp.parameter,
        alpha=inp.alpha,
        error_unit=norm_unit([x.unit for x in inp.plant.disturbances]),
        state_unit=norm_unit([x.unit for x in inp.plant.states]),
        stated=r.disturbances[r.three[0]].describe().split(",")[0],
        error_bound=col(checks, "error_bound"),
        state_bound=col(checks, "state_bound"),
        worst_error=col(rows, "error_peak"),
        worst_state=col(rows, "state_peak"),
        stated_error=col(checks, "max_error"),
        stated_state=col(checks, "max_state"),
        sharp_error_bound=col(checks, "sharp_error_bound"),
        sharp_state_bound=col(checks, "sharp_state_bound"),
        runs=panels,
    )


def _plot(fig: Path, s: Schedule, inp: _Inputs, r: _Runs) -> None:
    """The figures of FIGURES into the folder ``fig``."""
    from .. import figures

    unit = f" {inp.unit}" if inp.unit else ""
    figures.plot_gains(s, fig / "gains.png")
    figures.plot_bounds(s, fig / "bounds.png")
    figures.plot_responses(
        r.pairs,
        fig / "responses.png",
        titles=[f"{inp.parameter} = {s.grid[k]:g}{unit}" for k in r.three],
        suptitle=f"{inp.plant.name}: {r.disturbances[r.three[0]].describe()}",
    )
    figures.plot_envelope_check(_envelope_data(s, inp, r), fig / "envelope.png")


def _write(
    tmp: Path,
    s: Schedule,
    inp: _Inputs,
    r: _Runs,
    data: dict[str, Any],
    sec: SampledSection | None = None,
) -> None:
    """certificate.json, the figures and report.html into the (temporary) folder ``tmp``."""
    from . import sampled
    from .render import render_html

    fig = tmp / "figures"
    fig.mkdir()
    _plot(fig, s, inp, r)
    names = [name for name, _ in FIGURES]
    if sec is not None:
        sampled.plot(sec, fig / SAMPLED_FIGURE[0], inp.unit, inp.parameter)
        names.append(SAMPLED_FIGURE[0])
    text = json.dumps(data, indent=1, sort_keys=True, allow_nan=False) + "\n"
    (tmp / "certificate.json").write_text(text, encoding="utf-8")
    images = {name: (fig / name).read_bytes() for name in names}
    (tmp / "report.html").write_text(render_html(data, images), encoding="utf-8")


def _settings(
    inp: _Inputs,
    r: _Runs,
    depth: int,
    search: str,
    rate_bound: float | None,
    observer_decay: float | None,
) -> RunSettings:
    return RunSettings(
        alpha=inp.alpha,
        depth=depth,
        search=search,
        rate_bound=rate_bound,
        observer_decay=observer_decay,
        disturbance=inp.spec,
        t_final=inp.t_final,
        dt=inp.dt,
        x0=inp.x0,
        method=r.method,
        response_speeds=tuple(r.three),
        presets=inp.presets,
        user_set=frozenset(inp.user_set),
    )


def _finish(
    target: Path,
    force: bool,
    s: Schedule,
    inp: _Inputs,
    r: _Runs,
    settings: RunSettings,
    sec: SampledSection | None = None,
) -> ReportResult:
    """The verdict and certificate.json's data (validated against the schema), then every file
    written into ``target`` at once."""
    verdict = _verdict(s, r, inp)
    data: dict[str, Any] = jsonable(
        certificate_data(s, inp.plant, r.checks, verdict, settings, r.worst.rows)
    )
    files = ["certificate.json", "report.html", *(f"figures/{name}" for name, _ in FIGURES)]
    if sec is not None:
        data["sampled"] = jsonable(sampled_data(sec))
        files.append(f"figures/{SAMPLED_FIGURE[0]}")
    validate_certificate(data)
    with atomic_dir(target, force=force) as tmp:
        _write(tmp, s, inp, r, data, sec)
    return ReportResult(
        out=target,
        files=tuple(files),
        schedule=s,
        checks=r.checks,
        certified=verdict.certified,
        consistent=verdict.consistent,
        verdict=verdict.text,
        reason=verdict.reason,
        data=data,
        sampled=sec,
    )


# --- the entry function ---------------------------------------------------------------------------
#: What a report's disturbance may be.
DISTURBANCE_KINDS = (
    "a disturbance spec such as 'gust:amp=1,duration=2', a qfi_opt.disturbances object or a "
    "list of them"
)


def _run_setup(
    inp: _Inputs,
    nominal: Mapping[str, float] | None,
    dt_controller: float | None,
    client: Any,
    chunk: int | None,
    progress: Callable[[float, str], None] | None,
) -> tuple[_Inputs, float | None, dict[str, Any], Callable[[float, str], None]]:
    """The inputs at the nominal car (when ``nominal``), the checked controller period, the
    bulk options (client, chunk) and the progress callback of :func:`report`."""
    if nominal:  # the nominal car is the model's: its parameters, simulations and gains
        inp = dataclasses.replace(inp, plant=inp.plant.with_values(**nominal))
    h = check_dt_controller(dt_controller, inp.t_final)
    bulk = {k: v for k, v in (("client", client), ("chunk", chunk)) if v is not None}
    step = progress or (lambda fraction, stage: None)
    return inp, h, bulk, step


def _simulate_and_write(
    target: Path,
    force: bool,
    s: Schedule,
    inp: _Inputs,
    bulk: Mapping[str, Any],
    h: float | None,
    step: Callable[[float, str], None],
    opts: tuple[int, str, float | None, float | None],
) -> ReportResult:
    """The simulations, the sampled controller's section (period ``h``) and the files;
    ``opts``: depth, search, rate_bound, observer_decay as :func:`report` took them."""
    r = _simulate(s, inp, bulk)
    step(0.9, "simulated")
    sec = None
    if h is not None:
        sec = sampled_section(
            s, h, inp.alpha, r.disturbances, r.three, inp.x0, inp.t_final, inp.plant.is_linear
        )
        step(0.95, "sampled controller")
    settings = _settings(inp, r, *opts)
    result = _finish(target, force, s, inp, r, settings, sec)
    step(1.0, "written")
    return result


@checked(
    speeds=grid,
    alpha=real,
    out=path,
    disturbance=instance(
        str, Disturbance, Samples, RateSamples, Function_, list, tuple, what=DISTURBANCE_KINDS
    ),
    parameter=instance(str, what="the name of a parameter"),
    t_final=real,
    dt=real,
    x0=optional(matrix),
    Q=optional(matrix),
    R=optional(matrix),
    observer=one_of("scheduled", "constant"),
    observer_decay=optional(real),
    K_method=one_of("lqr", "lmi"),
    state_decay=optional(real),
    max_observer_gain=optional(real),
    depth=integer,
    search=one_of("coarse", "full"),
    rate_bound=optional(real),
    w_max=optional(real),
    refine=optional(integer),
    dt_controller=optional(real),
)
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
    K_method: Literal["lqr", "lmi"] = "lqr",
    state_decay: float | None = None,
    max_observer_gain: float | None = None,
    depth: int = 8,
    search: Literal["coarse", "full"] = "coarse",
    rate_bound: float | None = None,
    progress: Callable[[float, str], None] | None = None,
    uncertain: Mapping[str, tuple[float, float]] | None = None,
    nominal: Mapping[str, float] | None = None,
    w_max: float | None = None,
    splits: Mapping[str, int] | None = None,
    refine: int | None = None,
    dt_controller: float | None = None,
    client: Any = None,
    chunk: int | None = None,
    stream: Any = None,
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
        The simulated check's disturbance: a spec such as the default
        ``"crosswind:vw=10,gust=2,t0=1"`` (built at each speed's plant), or one object for all.
    t_final, dt : float
        Simulated time and output interval [s] (t_final a whole number of steps).
    x0 : (n,) array, optional
        Initial state of the simulations (default 0).
    Q, R, observer, observer_decay, K_method, state_decay, max_observer_gain, depth, search, rate_bound
        Passed to :func:`qfi_opt.schedule` (the design options as :func:`qfi_opt.design` takes
        them; certificate.json records them under ``metadata.design``).
    progress : callable, optional
        progress(fraction, stage), as for :func:`qfi_opt.schedule`.
    uncertain, nominal, w_max, splits, refine
        A box of uncertain parameters (``--uncertain NAME=LO:HI``), as :func:`qfi_opt.schedule`
        takes it: the gains are designed, and the cars simulated, at the nominal values, and the
        report certifies every car in the box (certificate.json's section ``uncertain``).
    dt_controller : float, optional
        Also the sampled controller with this period [s] (:mod:`qfi_opt.report.sampled`): its
        certificate at every grid speed and its simulation at the three response speeds on the
        model's own f (t_final a whole number of periods).
    client, chunk, stream
        A dask.distributed.Client for the bulk work (cells or grid points, and the
        simulations), ``chunk`` cells or speeds per task and a Parquet file for the cells, as
        :func:`qfi_opt.schedule` takes them; the same report with or without a cluster.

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
    inp = _check_inputs(model, speeds, alpha, parameter, parameters, disturbance, t_final, dt, x0)
    inp, h, bulk, step = _run_setup(inp, nominal, dt_controller, client, chunk, progress)
    s = schedule(
        inp.plant, parameter, inp.grid, Q=Q, R=R, alpha=inp.alpha, observer=observer,
        observer_decay=observer_decay, K_method=K_method, state_decay=state_decay,
        max_observer_gain=max_observer_gain, depth=depth, search=search, rate_bound=rate_bound,
        progress=lambda fraction, stage: step(0.8 * fraction, stage),
        uncertain=uncertain, nominal=nominal, w_max=w_max, splits=splits, refine=refine,
        **bulk, stream=stream,
    )  # fmt: skip
    opts = (depth, search, rate_bound, observer_decay)
    return _simulate_and_write(target, force, s, inp, bulk, h, step, opts)
