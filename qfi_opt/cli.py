"""The ``qfi-opt`` command line; it calls only the public API.

Every user mistake ends as one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from . import __version__, resources
from .cli_run import EXIT_USAGE
from .errors import InputError, QfiError

if TYPE_CHECKING:  # the heavy modules are imported by the commands that use them
    import numpy as np

    from .certify import Certificate
    from .design import Design


def builtin_models() -> list[str]:
    """The built-in models' names, read without loading CasADi (for --help)."""
    import importlib
    import pkgutil

    try:
        package = importlib.import_module("qfi_opt.models")
    except ImportError:
        from .symbolic import builtin_models as names

        return names()
    return sorted(m.name for m in pkgutil.iter_modules(package.__path__) if m.name[0] != "_")


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr and exit status 2."""

    def error(self, message: str) -> NoReturn:
        from .cli_run import one_line

        self.exit(EXIT_USAGE, one_line(f"{self.prog}: error: {message} (see --help)") + "\n")


def _parse_set(items: Sequence[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise QfiError(f"--set expects NAME=VALUE; got {item!r}")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise QfiError(f"--set {name.strip()}: {value!r} is not a number") from None
    return out


def _parse_matrix(text: str, name: str) -> list[list[float]]:
    """A matrix option: rows split by ';', entries by ',' ("1,0;0,2"), or "diag:1,2"."""
    import numpy as np

    form = "write a matrix as 1,0;0,2 (rows split by ';') or a diagonal as diag:1,2"
    body = text.strip()
    diagonal = body.lower().startswith("diag:")
    rows = [body[5:]] if diagonal else body.split(";")
    try:
        values = [[float(v) for v in row.split(",")] for row in rows]
    except ValueError:
        raise InputError(f"{name}: cannot read {text!r}; {form}") from None
    if diagonal:
        return np.diag(values[0]).tolist()
    if len({len(row) for row in values}) != 1:
        sizes = ", ".join(str(len(row)) for row in values)
        raise InputError(f"{name}: the rows of {text!r} have {sizes} entries; {form}")
    return values


def _matrix_options(args: argparse.Namespace, *names: str) -> dict[str, Any]:
    """The matrix options among ``names`` that were given, parsed (the K in --sign's convention)."""
    import numpy as np

    from .design import signed_gain

    out: dict[str, Any] = {}
    for name in names:
        text = getattr(args, name, None)
        if text is not None:
            out[name] = _parse_matrix(text, f"--{name}")
    if "K" in out:
        out["K"] = signed_gain(np.array(out["K"]), args.sign)  # -K of -K is K
    return out


def _add_design_args(p: argparse.ArgumentParser, *, single: bool) -> None:
    """The design options: weights and LMI settings; given gains only for a single design."""
    g = p.add_argument_group("design options")
    mat = "a matrix as 1,0;0,2 or a diagonal as diag:1,2"
    g.add_argument(
        "--Q", metavar="MATRIX", help=f"LQR state weight, {mat} (default: the model's, or I)"
    )
    g.add_argument(
        "--R", metavar="MATRIX", help=f"LQR input weight, {mat} (default: the model's, or I)"
    )
    if single:
        g.add_argument(
            "--K", metavar="MATRIX", help="use this state feedback (in --sign's convention)"
        )
        g.add_argument("--L", metavar="MATRIX", help="use this observer gain")
    g.add_argument("--K-method", choices=("lqr", "lmi"), default="lqr", help="how K is designed")
    g.add_argument(
        "--state-decay", type=float, help="decay rate [1/s] of A + B K for --K-method lmi"
    )
    g.add_argument(
        "--observer-decay", type=float, help="decay rate [1/s] of -L Bw for the observer LMI"
    )
    g.add_argument("--max-observer-gain", type=float, help="bound on ||L|| in the observer LMI")
    if single:
        g.add_argument(
            "--allow-mismatch",
            action="store_true",
            help="accept a disturbance outside range(B) (least-squares Kw)",
        )


def _schedule_options(args: argparse.Namespace) -> dict[str, Any]:
    """The design options of ``schedule(...)`` / ``report(...)`` from the range commands."""
    return {
        **_matrix_options(args, "Q", "R"),
        "K_method": args.K_method,
        "state_decay": args.state_decay,
        "observer_decay": args.observer_decay,
        "max_observer_gain": args.max_observer_gain,
    }


def _parse_uncertain(items: Sequence[str]) -> dict[str, tuple[float, float]]:
    """--uncertain NAME=LO:HI (repeatable) as {NAME: (LO, HI)}; the ranges are checked by
    :func:`qfi_opt.schedule` (known names, LO < HI, finite, the nominal inside)."""
    out: dict[str, tuple[float, float]] = {}
    for item in items:
        name, sep, rng = item.partition("=")
        name = name.strip()
        parts = rng.split(":")
        if not sep or not name or len(parts) != 2:
            raise QfiError(f"--uncertain expects NAME=LO:HI, e.g. m=1300:1800; got {item!r}")
        try:
            lo, hi = float(parts[0]), float(parts[1])
        except ValueError:
            raise QfiError(f"--uncertain {name}: {rng!r} is not LO:HI with two numbers") from None
        if name in out:
            raise QfiError(f"--uncertain {name} is given twice; give each parameter once")
        out[name] = (lo, hi)
    return out


def _parse_splits(items: Sequence[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            out[name.strip()] = int(value)
        except ValueError:
            raise QfiError(f"--splits expects NAME=K with K a whole number; got {item!r}") from None
        if not sep or not name.strip():
            raise QfiError(f"--splits expects NAME=K, e.g. kf=4; got {item!r}")
    return out


def _robust_options(args: argparse.Namespace) -> dict[str, Any]:
    """``uncertain``, ``w_max``, ``splits`` and ``refine`` of ``schedule(...)`` / ``report(...)``
    (only those given, so that a run without --uncertain is the run of today)."""
    out: dict[str, Any] = {}
    if args.uncertain:
        out["uncertain"] = _parse_uncertain(args.uncertain)
    if args.w_max is not None:
        out["w_max"] = args.w_max
    if args.splits:
        out["splits"] = _parse_splits(args.splits)
    if args.refine is not None:
        out["refine"] = args.refine
    return out


def _add_robust_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("uncertain parameters")
    g.add_argument(
        "--uncertain",
        action="append",
        default=[],
        metavar="NAME=LO:HI",
        help="a parameter known only to lie in [LO, HI] (repeatable), e.g. --uncertain m=1300:1800: "
        "the gains are designed at its nominal value (the model's, or --set NAME=VALUE) and "
        "certified for every car in the box",
    )
    g.add_argument(
        "--w-max",
        type=float,
        help="bound on ||w||: with --alpha, the uncertain cars' state and error bounds need it",
    )
    g.add_argument(
        "--splits",
        action="append",
        default=[],
        metavar="NAME=K",
        help="cut an uncertain range into K parts up front (per-box results; repeatable)",
    )
    g.add_argument(
        "--refine",
        type=int,
        metavar="N",
        help="bisections a proven piece may still take (within --depth) to tighten its state and "
        "error bounds (default 8; 0: the bounds of the first proof)",
    )


def _add_bulk_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("scale-out and streaming (qfi_opt.distributed)")
    g.add_argument(
        "--dask",
        metavar="ADDRESS",
        help="run the bulk work on a Dask cluster: a scheduler's address (tcp://HOST:8786) or "
        "local:N (a LocalCluster of N worker processes, closed at the end)",
    )
    g.add_argument(
        "--chunk",
        type=int,
        metavar="N",
        help="work per task: uncertain cells with --uncertain, else grid speeds (each run of N "
        "speeds its own joint problem: results change in their last bits); speeds for "
        "simulations",
    )
    g.add_argument(
        "--stream",
        metavar="FILE.parquet",
        help="write every uncertain cell (speed interval x sub-box) to this Parquet file as the "
        "chunks finish; the summaries stay in the JSON (replaced only with --force)",
    )


def _bulk(args: argparse.Namespace) -> dict[str, Any]:
    """``chunk`` and ``stream`` of the bulk entry points (only those given); ``client`` is
    added inside ``qfi_opt.distributed.cluster(args.dask)``."""
    from .distributed import Stream

    out: dict[str, Any] = {}
    if args.chunk is not None:
        out["chunk"] = args.chunk
    if args.stream is not None:
        out["stream"] = Stream.of(Stream(Path(args.stream), force=args.force))
    return out


def _add_sign_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--sign",
        choices=("paper", "matlab"),
        default="paper",
        help="sign of every K given and printed: paper, u = K x + Kw w_hat (default); matlab, "
        "u = -K x + Kw w_hat (MATLAB's and control.lqr's)",
    )


def _add_model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "model",
        metavar="MODEL",
        help=f"built-in model ({', '.join(builtin_models())}), a model .py file, or a .json/.toml "
        "plant file with A, B, Bw (and optional Q, R, K, L)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a model parameter (repeatable), e.g. --set v=20",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a summary")
    _add_sign_arg(p)
    _add_design_args(p, single=True)


def _add_range_args(p: argparse.ArgumentParser) -> None:
    """MODEL, --set, --speeds, --parameter and --observer of the commands over a speed range."""
    p.add_argument("model", metavar="MODEL", help="built-in model, model .py file or plant file")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a model parameter (repeatable)",
    )
    p.add_argument("--speeds", required=True, metavar="START:STOP:N", help="the grid, e.g. 5:60:56")
    p.add_argument("--parameter", default="v", help="the scheduling parameter (default v)")
    p.add_argument(
        "--observer",
        choices=("scheduled", "constant"),
        default="scheduled",
        help="L scheduled with the speed, or one L for the whole range",
    )


def _add_simulate_args(p: argparse.ArgumentParser) -> None:
    """--simulate, --t-final and --dt of ``sweep``."""
    p.add_argument(
        "--simulate",
        metavar="SPEC",
        help="also simulate every grid speed under this disturbance (the forms of `simulate "
        "--disturbance`, e.g. crosswind:vw=10,gust=2,t0=1) and write peaks.csv: per speed "
        "max ||x||, max ||e|| and the envelope ratios (bounded memory at any grid size)",
    )
    p.add_argument("--t-final", type=float, default=10.0, help="with --simulate: time [s] (10)")
    p.add_argument("--dt", type=float, default=0.01, help="with --simulate: output interval (0.01)")


def _add_out_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output folder (must not exist unless --force)")
    p.add_argument("--force", action="store_true", help="replace an existing output folder")


def _add_quiet_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--quiet",
        action="store_true",
        help="no progress bar (there is none unless stderr is a terminal)",
    )


def _plant(args: argparse.Namespace) -> Any:
    """The linear plant of MODEL and --set."""
    from .symbolic import load_model

    return load_model(args.model, **_parse_set(args.set)).linearize()


def _design(args: argparse.Namespace, plant: Any = None) -> Design:
    from .design import design

    plant = _plant(args) if plant is None else plant
    return design(
        plant,
        **_matrix_options(args, "Q", "R", "K", "L"),
        K_method=args.K_method,
        state_decay=args.state_decay,
        observer_decay=args.observer_decay,
        max_observer_gain=args.max_observer_gain,
        allow_mismatch=args.allow_mismatch,
    )


def _fmt(M: Any) -> str:
    import numpy as np

    arr = np.atleast_2d(np.asarray(M, dtype=float))
    rows = ["[" + ", ".join(f"{v: .6g}" for v in row) + "]" for row in arr]
    return "[" + ", ".join(rows) + "]"


def _signed(data: dict[str, Any], sign: str) -> dict[str, Any]:
    """A summary's K in convention ``sign``, with the convention beside it."""
    import numpy as np

    from .design import sign_convention, signed_gain

    out = dict(data)
    out["K"] = signed_gain(np.array(data["K"]), sign).tolist()
    out["K_convention"] = sign_convention(sign)
    return out


def _design_text(d: Design, sign: str = "paper") -> list[str]:
    from .design import sign_convention, signed_gain

    p = d.plant
    params = ", ".join(f"{k}={v:g}" for k, v in p.parameters.items())
    lines = [f"model      {p.name}" + (f" ({params})" if params else "")]
    lines += [f"A          {_fmt(p.A)}", f"B          {_fmt(p.B)}", f"Bw         {_fmt(p.Bw)}"]
    for a in d.assumptions:
        lines.append(f"{'holds' if a.holds else 'FAILS':10} {a.name}: {a.detail}")
    lines.append(
        f"K          {_fmt(signed_gain(d.K, sign))}   ({d.K_method}; {sign} sign: {sign_convention(sign)})"
    )
    lines.append(f"Kw         {_fmt(d.Kw)}   (B Kw + Bw residual {d.matching_residual:.2g})")
    lines.append(f"L          {_fmt(d.L)}   ({d.L_method})")
    eig_k = ", ".join(f"{z:.4g}" for z in d.eig_closed_loop)
    eig_l = ", ".join(f"{z:.4g}" for z in d.eig_observer)
    lines.append(f"eig(A+BK)  {eig_k}")
    lines.append(f"eig(-LBw)  {eig_l}")
    return lines


def _certificate_text(c: Certificate, sign: str = "paper") -> list[str]:
    lines = _design_text(c.design, sign)
    lines.append(f"alpha      {c.alpha:g}   (bound on ||dw/dt||)")
    lines.append(f"M, beta    {c.M:.6g}, {c.beta:.6g}   (||exp(-L Bw t)|| <= M exp(beta t))")
    lines.append(
        f"error      ||w_hat - w|| -> <= {c.error_bound:.6g}   (Theorem 1: alpha M / |beta|)"
    )
    if c.error_bound_l1 is not None:
        lines.append(f"error      ||w_hat - w|| -> <= {c.error_bound_l1:.6g}   (L1, Theorem 2 (b))")
    for k, v in c.state_bounds.items():
        lines.append(f"state      ||x|| -> <= {v:.6g}   ({k})")
    lines.append(f"verified   {'yes' if c.verified else 'NO'}")
    lines += [f"note       {n}" for n in c.notes]
    return lines


def _cmd_design(args: argparse.Namespace) -> int:
    from .output import jsonable

    d = _design(args)
    if args.json:
        print(json.dumps(jsonable(_signed(d.summary(), args.sign)), indent=1))
    else:
        print("\n".join(_design_text(d, args.sign)))
    return 0


def _cmd_certify(args: argparse.Namespace) -> int:
    from .certify import certify
    from .output import jsonable

    _check_lmi_size(args.model)  # before the plant file is loaded
    plant = _plant(args)
    _check_lmi_size(plant)
    d = _design(args, plant)
    if args.dt_controller is not None:
        if args.tight:
            raise QfiError("--tight is for the continuous-time law; drop it with --dt-controller")
        return _certify_sampled(args, d)
    c = certify(d, alpha=args.alpha, w_max=args.w_max, tight=args.tight)
    if args.json:
        print(json.dumps(jsonable(_signed(c.summary(), args.sign)), indent=1))
    else:
        print("\n".join(_certificate_text(c, args.sign)))
    return 0 if c.verified else 1


def _parse_vector(text: str, name: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise QfiError(f"{name} must be comma-separated numbers, e.g. 0,0; got {text!r}") from None


def _trajectory_csv(runs: dict[str, Any], plant: Any) -> str:
    """trajectory.csv of simulate: one row per law and time, %.17g numbers."""
    import numpy as np

    names_w = list(plant.disturbance_names)
    header = ["law", "t", *plant.state_names, *plant.input_names, *names_w]
    header += [f"{w}_hat" for w in names_w] + [f"e_{w}" for w in names_w]
    lines = [",".join(header)]
    for law, tr in runs.items():
        data = np.hstack([tr.t[:, None], tr.x, tr.u, tr.w, tr.w_hat, tr.e])
        lines += [law + "," + ",".join(f"{v:.17g}" for v in row) for row in data]
    return "\n".join(lines) + "\n"


def _cmd_simulate(args: argparse.Namespace) -> int:
    _check_samples_file(args.disturbance)  # these two before the heavy imports
    if args.dt_controller is None:
        dt = args.dt if args.dt is not None else args.t_final / 1000.0
        _check_simulation_size(args.t_final, dt, _SMALLEST, 2, "shorten --t-final or raise --dt")
    from .certify import certify
    from .design import sign_convention, signed_gain
    from .disturbances import parse_disturbance
    from .figures import plot_responses
    from .output import atomic_dir, check_target, write_json
    from .simulate import simulate

    check_target(args.out, force=args.force)
    plant = _plant(args)
    if args.dt_controller is None:
        dt = args.dt if args.dt is not None else args.t_final / 1000.0
        _check_simulation_size(args.t_final, dt, plant, 2, "shorten --t-final or raise --dt")
    dist = parse_disturbance(args.disturbance, plant)
    if getattr(dist, "alpha", None) is not None:  # the check certifies the design
        _check_lmi_size(plant)
    d = _design(args, plant)
    x0 = _parse_vector(args.x0, "--x0") if args.x0 else [0.0] * plant.n
    if args.dt_controller is not None:
        return _simulate_sampled(args, d, dist, x0)
    dt = args.dt if args.dt is not None else args.t_final / 1000.0
    lim = _limits(args)
    with atomic_dir(args.out, force=args.force) as tmp:
        runs = {
            "qfi": simulate(d, x0=x0, w=dist, t_final=args.t_final, dt=dt, limits=lim),
            "baseline": simulate(
                d, x0=x0, w=dist, t_final=args.t_final, dt=dt, compensate=False, limits=lim
            ),
        }
        alpha = getattr(dist, "alpha", None)
        check = None
        if alpha is not None:
            check = runs["qfi"].check(certify(d, alpha=alpha, w_max=args.w_max)).as_dict()
        names_x, names_u = list(plant.state_names), list(plant.input_names)
        names_w = list(plant.disturbance_names)
        (tmp / "trajectory.csv").write_text(_trajectory_csv(runs, plant), encoding="utf-8")
        write_json(
            tmp / "trajectory.json",
            {
                "model": plant.name,
                "parameters": plant.parameters,
                "disturbance": dist.describe(),
                "alpha": alpha,
                "x0": x0,
                "dt": dt,
                "t_final": args.t_final,
                "K": signed_gain(d.K, args.sign),
                "K_convention": sign_convention(args.sign),
                "Kw": d.Kw,
                "L": d.L,
                "check": check,
                "states": names_x,
                "inputs": names_u,
                "disturbances": names_w,
                **{
                    law: {"t": tr.t, "x": tr.x, "u": tr.u, "w": tr.w, "w_hat": tr.w_hat, "e": tr.e}
                    for law, tr in runs.items()
                },
            },
        )
        plot_responses(
            [(runs["qfi"], runs["baseline"])],
            tmp / "trajectory.png",
            titles=[f"{plant.name}: {dist.describe()}"],
        )
    print(f"wrote {args.out}/trajectory.csv, trajectory.json, trajectory.png")
    if check is not None:
        print(f"check against the certificate (alpha = {alpha:.4g}): {check['reason']}")
    return 0


def _certify_sampled(args: argparse.Namespace, d: Design) -> int:
    """certify --dt-controller: the sampled controller's certificate on the continuous plant."""
    from .certify import certify
    from .discrete import discretize
    from .output import jsonable

    c = certify(discretize(d, dt=args.dt_controller), alpha=args.alpha, w_max=args.w_max)
    if args.json:
        print(json.dumps(jsonable(_signed(c.summary(), args.sign)), indent=1))
        return 0 if c.verified else 1
    lines = _design_text(d, args.sign)
    lines.append(f"dt         {c.dt:g} s   (sampled controller, zero-order hold)")
    lines.append(f"Ld         {_fmt(c.discrete.Ld)}   (sampled observer gain)")
    lines.append(f"alpha      {c.alpha:g}   (bound on ||dw/dt||)")
    lines.append(f"M, rho     {c.M:.6g}, {c.rho:.6g}   (||(I - Ld Bwd)^k|| <= M rho^k)")
    lines.append(f"error      ||w_hat[k] - w(k dt)|| -> <= {c.error_bound:.6g}")
    for k, v in c.state_bounds.items():
        lines.append(f"state      ||x(t)|| -> <= {v:.6g}   ({k}; all t, between samples too)")
    lines.append(f"samples    ||x[k]|| -> <= {c.state_bound_samples:.6g}")
    lines.append(f"verified   {'yes' if c.verified else 'NO'}")
    lines += [f"note       {n}" for n in c.notes]
    print("\n".join(lines))
    return 0 if c.verified else 1


def _limits(args: argparse.Namespace) -> Any:
    """--u-max / --rate-max as qfi_opt.Limits (None without either)."""
    import numpy as np

    from .limits import Limits

    if args.u_max is None and args.rate_max is None:
        return None
    return Limits(
        u_max=None if args.u_max is None else np.array(_parse_vector(args.u_max, "--u-max")),
        rate_max=None
        if args.rate_max is None
        else np.array(_parse_vector(args.rate_max, "--rate-max")),
    )


def _add_limit_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("actuator limits")
    g.add_argument(
        "--u-max", metavar="U", help="|u_i| <= U (one number, or one per input: 0.5,0.5)"
    )
    g.add_argument("--rate-max", metavar="R", help="|du_i/dt| <= R per second (one, or per input)")


def _simulate_sampled(args: argparse.Namespace, d: Design, dist: Any, x0: list[float]) -> int:
    """simulate --dt-controller: the sampled controller on the model's own (nonlinear) f."""
    import numpy as np

    from .certify import certify
    from .discrete import discretize
    from .discrete.figures import plot_sampled
    from .discrete.simulate import simulate_sampled
    from .output import atomic_dir, write_json

    h = args.dt_controller
    substeps = max(1, round(h / args.dt)) if args.dt is not None else 10
    if h > 0 and args.t_final > 0:
        how = f"--t-final {args.t_final:g}, {substeps} steps per --dt-controller {h:g}"
        _check_simulation_size(args.t_final, h / substeps, d.plant, 1, "shorten --t-final", how)
    dd = discretize(d, dt=h, limits=_limits(args))
    tr = simulate_sampled(dd, x0=x0, w=dist, t_final=args.t_final, substeps=substeps)
    alpha = getattr(dist, "alpha", None)
    cert = certify(dd, alpha=alpha, w_max=args.w_max) if alpha is not None else None
    check = None if cert is None else tr.check(cert).as_dict()
    with atomic_dir(args.out, force=args.force) as tmp:
        fine = np.hstack([tr.t[:, None], tr.x, tr.u, tr.w])
        lines = [
            "t,"
            + ",".join(f"x{i + 1}" for i in range(dd.n))
            + ","
            + ",".join(f"u{i + 1}" for i in range(dd.m))
            + ","
            + ",".join(f"w{i + 1}" for i in range(dd.nw))
        ]
        lines += [",".join(f"{v:.17g}" for v in row) for row in fine]
        (tmp / "trajectory.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
        write_json(
            tmp / "trajectory.json",
            {
                "model": d.plant.name,
                "parameters": d.plant.parameters,
                "disturbance": dist.describe(),
                "alpha": alpha,
                "dt_controller": h,
                "limits": None if dd.limits is None else dd.limits.as_dict(),
                "certificate": None if cert is None else cert.summary(),
                "check": check,
                "fine": {"t": tr.t, "x": tr.x, "u": tr.u, "w": tr.w},
                "samples": {
                    "t": tr.t_k,
                    "x": tr.x_k,
                    "u": tr.u_k,
                    "w": tr.w_k,
                    "w_hat": tr.w_hat_k,
                    "e": tr.e_k,
                    "limited": tr.limited,
                },
            },
        )
        plot_sampled(tr, cert, tmp / "trajectory.png", title=f"{d.plant.name}: {dist.describe()}")
    print(f"wrote {args.out}/trajectory.csv, trajectory.json, trajectory.png (dt = {h:g} s)")
    if check is not None:
        print(f"check against the sampled certificate (alpha = {alpha:.4g}): {check['reason']}")
    return 0


def _cmd_codegen(args: argparse.Namespace) -> int:
    from .codegen import codegen
    from .discrete import discretize
    from .output import check_target, jsonable
    from .symbolic import load_model

    check_target(args.out, force=args.force)
    if args.speeds is not None:
        from .schedule import schedule

        model = load_model(args.model, **_parse_set(args.set))
        s = schedule(
            model,
            args.parameter,
            _parse_speeds(args.speeds),
            alpha=args.alpha,
            observer=args.observer,
            **_schedule_options(args),
        )
        ctrl: Any = discretize(s, dt=args.dt, limits=_limits(args))
    else:
        ctrl = discretize(_design(args), dt=args.dt, limits=_limits(args))
    r = codegen(ctrl, args.out, alpha=args.alpha, w_max=args.w_max, force=args.force)
    if args.json:
        summary = r.certificate.summary()
        print(
            json.dumps(
                jsonable(_signed(summary, args.sign) if "K" in summary else summary), indent=1
            )
        )
    verdict = "verified" if r.verified else "NOT verified"
    print(f"sampled controller, dt = {args.dt:g} s: certificate {verdict} (alpha = {args.alpha:g})")
    for note in getattr(r.certificate, "notes", ()):
        print(f"note: {note}")
    print(f"wrote {args.out}/" + f", {args.out}/".join(r.files))
    return 0 if r.verified else 1


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from .output import check_target
    from .reproduce import reproduce

    check_target(args.out, force=args.force)
    rows = reproduce(args.out, dt=args.dt, force=args.force)
    width = max(len(r.id) for r in rows)
    for r in rows:
        print(f"{r.id:<{width}}  {r.verdict:<15} {r.quantity}")
    print(f"wrote {args.out}/fig2.png, fig3.png, fig5.png, table.json, table.md")
    return 0


def _parse_speeds(text: str) -> np.ndarray:
    parts = text.split(":")
    try:
        if len(parts) != 3:
            raise ValueError
        start, stop, count = float(parts[0]), float(parts[1]), int(parts[2])
    except ValueError:
        raise QfiError(f"--speeds expects START:STOP:N, e.g. 5:60:56; got {text!r}") from None
    if not (math.isfinite(start) and math.isfinite(stop)):
        raise QfiError(f"--speeds needs a finite START and STOP; got {text!r}")
    if count < 2 or not stop > start:
        raise QfiError(f"--speeds needs STOP > START and N >= 2; got {text!r}")
    resources.require(
        resources.sweep_bytes(count),
        f"--speeds {text} ({count} speeds)",
        f"ask for at most {resources.most_speeds()} speeds",
    )
    import numpy as np

    return np.linspace(start, stop, count)


def _check_samples_file(spec: str) -> None:
    """--disturbance samples:FILE: a regular file of a size that fits (not /dev/zero, a FIFO)."""
    kind, _, rest = spec.partition(":")
    if kind.strip().lower() != "samples" or not rest.strip():
        return
    path = Path(rest.strip())
    if path.exists() and not path.is_file():
        raise InputError(
            f"--disturbance samples:{rest.strip()}: {path} is not a regular file; give a CSV "
            "file of samples (columns t, w1, ...)"
        )
    if path.is_file():
        size = path.stat().st_size
        resources.require(
            resources.file_bytes(size),
            f"the samples file {path} ({resources.format_bytes(size)})",
            "give fewer samples",
        )


def _check_lmi_size(plant: Any) -> None:
    """Refuse a plant whose state LMIs (the certificate's (M0, beta0)) cannot fit in memory;
    ``plant`` is a plant or a model (with ``n``), or a plant file's path (peeked at)."""
    n = plant.n if hasattr(plant, "n") else _states_of_file(plant)
    if n is None:
        return
    resources.require(
        resources.state_lmi_bytes(n),
        f"certifying a {n}-state plant (an LMI in its {n} x {n} matrix P)",
        "reduce the model (e.g. a balanced truncation) before certifying it",
    )


def _states_of_file(model: str) -> int | None:
    """The number of rows of A in a .json/.toml plant file (None for anything else: the
    loader names what is wrong), read before the file is loaded as a model."""
    import tomllib

    path = Path(model)
    if path.suffix.lower() not in (".json", ".toml") or not path.is_file():
        return None
    try:
        text = path.read_text(encoding="utf-8")
        data = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (OSError, ValueError, RecursionError):
        return None
    rows = data.get("A") if isinstance(data, dict) else None
    return len(rows) if isinstance(rows, list) and rows else None


#: the sizes of the smallest plant (n = m = nw = 1), for a bound before the model is loaded
_SMALLEST = argparse.Namespace(n=1, m=1, nw=1)


def _check_simulation_size(
    t_final: Any, dt: Any, plant: Any, runs: int, fix: str, how: str | None = None
) -> None:
    """Refuse a simulation whose trajectories cannot fit in memory (before it starts)."""
    try:
        samples = float(t_final) / float(dt) + 1.0
    except (TypeError, ValueError, ZeroDivisionError):
        return  # the simulation's own checks name what is wrong
    if not (math.isfinite(samples) and samples > 0):
        return
    values = 1 + plant.n + plant.m + 3 * plant.nw
    resources.require(
        resources.simulation_bytes(samples, values, runs),
        f"a simulation of {samples:.3g} samples ({how or f'--t-final {t_final:g} / --dt {dt:g}'})"
        + (f" at {runs} speeds" if runs > 2 else ""),
        fix,
    )


def _schedule_for_sweep(
    args: argparse.Namespace, model: Any, speeds: Any, progress: Any, bulk: dict[str, Any]
) -> Any:
    """The sweep's schedule; ``bulk``: --chunk, --stream and the --dask client (when given)."""
    from .schedule import schedule

    return schedule(
        model,
        args.parameter,
        speeds,
        alpha=args.alpha,
        observer=args.observer,
        depth=args.depth,
        rate_bound=args.rate_bound,
        progress=progress,
        **_schedule_options(args),
        **_robust_options(args),
        **bulk,
    )


def _cmd_sweep(args: argparse.Namespace) -> int:
    speeds = _parse_speeds(args.speeds)  # refused before the heavy imports when too large

    from .distributed import cluster
    from .interop import check_file_target
    from .output import check_target
    from .progress import Progress
    from .symbolic import load_model

    check_target(args.out, force=args.force)
    mat_inside = (
        args.mat is not None and Path(args.mat).resolve().parent == Path(args.out).resolve()
    )
    if args.mat is not None and not mat_inside:
        check_file_target(args.mat, force=args.force)
    bulk = _bulk(args)  # --chunk and --stream checked before any work
    _check_lmi_size(args.model)  # before the plant file is loaded
    model = load_model(args.model, **_parse_set(args.set))
    _check_lmi_size(model)
    if args.simulate is not None:
        _check_simulate(model, args, speeds)
    with cluster(args.dask) as client:
        if client is not None:
            bulk["client"] = client
        with Progress("sweep", quiet=args.quiet) as progress:
            s = _schedule_for_sweep(args, model, speeds, progress, bulk)
        sim_note = _write_sweep(s, args, model, mat_inside, bulk)
    box = "" if s.uncertain is None else f" and every {s.uncertain.box_text()}"
    verdict = (
        f"certified over [{speeds[0]:g}, {speeds[-1]:g}]{box}"
        if s.certified
        else f"NOT certified: {s.why_not()}"
    )
    print(f"{model.name}: {speeds.size} speeds, {verdict}")
    mat_note = "" if args.mat is None else f", {args.mat} (gains for MATLAB, K in {args.sign} sign)"
    peaks_file = "" if args.simulate is None else ", peaks.csv"
    print(f"wrote {args.out}/sweep.csv, sweep.json, gains.png, bounds.png{peaks_file}{mat_note}")
    if sim_note:
        print(sim_note)
    return 0 if s.certified else 1


def _write_sweep(
    s: Any, args: argparse.Namespace, model: Any, mat_inside: bool, bulk: dict[str, Any]
) -> str:
    """sweep.csv, sweep.json, the figures, peaks.csv (--simulate) and the .mat file, written
    atomically into --out; the --simulate summary line ("" without it)."""
    import numpy as np

    from .design import sign_convention, signed_gain
    from .figures import plot_bounds, plot_gains
    from .interop import schedule_csv_text, schedule_to_mat
    from .output import atomic_dir, write_json

    rows = s.table()
    with atomic_dir(args.out, force=args.force) as tmp:
        text = schedule_csv_text(s, sign=args.sign)
        (tmp / "sweep.csv").write_text(text, encoding="utf-8")
        write_json(
            tmp / "sweep.json",
            {
                "model": model.name,
                "parameters": model.parameters,
                "parameter": args.parameter,
                "alpha": args.alpha,
                "observer": args.observer,
                "Q": s.Q,
                "R": s.R,
                "K_method": s.K_method,
                "state_decay": s.state_decay,
                "observer_decay": s.observer_decay,
                "max_observer_gain": s.max_observer_gain,
                "K_convention": sign_convention(args.sign),
                "certified": s.certified,
                "why_not": s.why_not(),
                "interval_error_gain": s.interval_error_gain,
                "interval_state_gain": s.interval_state_gain,
                "speeds": [{**r, "K": signed_gain(np.array(r["K"]), args.sign)} for r in rows],
                "intervals": [c.as_dict() for c in s.intervals],
                "time_varying": None if s.time_varying is None else s.time_varying.as_dict(),
                **({} if s.uncertain is None else {"uncertain": s.uncertain.as_dict()}),
            },
        )
        plot_gains(s, tmp / "gains.png")
        plot_bounds(s, tmp / "bounds.png")
        sim_note = "" if args.simulate is None else _write_peaks(s, args, tmp, bulk)
        if args.mat is not None:
            mat = tmp / Path(args.mat).name if mat_inside else args.mat
            schedule_to_mat(s, mat, sign=args.sign, force=args.force)
    return sim_note


def _check_simulate(model: Any, args: argparse.Namespace, speeds: np.ndarray) -> None:
    """--simulate: the spec and the time grid checked before the sweep starts."""
    from .disturbances import parse_disturbance
    from .simulate import output_grid

    output_grid(args.t_final, args.dt, whole_steps=True)
    parse_disturbance(args.simulate, model.linearize(**{args.parameter: float(speeds[0])}))


def _write_peaks(s: Any, args: argparse.Namespace, tmp: Path, bulk: dict[str, Any]) -> str:
    """--simulate: keep="peaks" at every grid speed into peaks.csv (on the --dask cluster, in
    chunks of --chunk speeds, when given); the summary line."""
    import csv

    import numpy as np

    from .sweep import simulate_batch

    pk = simulate_batch(
        s, v=s.grid, x0=np.zeros(s.model.n), w=args.simulate, t_final=args.t_final,
        dt=args.dt, keep="peaks", alpha=args.alpha,
        **{k: v for k, v in bulk.items() if k in ("client", "chunk")},
    )  # fmt: skip
    cols = pk.as_columns()
    with open(tmp / "peaks.csv", "w", encoding="utf-8", newline="") as fh:
        out = csv.writer(fh, lineterminator="\n")
        out.writerow(list(cols))
        out.writerows([[f"{x:.17g}" for x in row] for row in zip(*cols.values(), strict=True)])
    worst = float(np.nanmax(pk.error_ratio)) if np.isfinite(pk.error_ratio).any() else math.nan
    return (
        f"simulated ({args.simulate}, x0 = 0, {pk.samples} samples): max ||x|| "
        f"{pk.peak_x.max():.4g}, max ||e|| {pk.peak_e.max():.4g}, worst ||e|| / envelope "
        f"{worst:.3g}"
    )


def _cmd_report(args: argparse.Namespace) -> int:
    speeds = _parse_speeds(args.speeds)  # refused before the heavy imports when too large
    _check_samples_file(args.disturbance)
    fix = "shorten --t-final, raise --dt or use fewer speeds"
    _check_simulation_size(args.t_final, args.dt, _SMALLEST, speeds.size + 3, fix)
    from .distributed import cluster
    from .output import check_target
    from .progress import Progress
    from .report import report
    from .symbolic import load_model

    check_target(args.out, force=args.force)
    _check_lmi_size(args.model)  # before the plant file is loaded
    model = load_model(args.model, **_parse_set(args.set))
    _check_lmi_size(model)
    _check_simulation_size(args.t_final, args.dt, model, speeds.size + 3, fix)
    bulk = _bulk(args)  # --chunk and --stream checked before any work
    with cluster(args.dask) as client, Progress("report", quiet=args.quiet) as progress:
        r = report(
            args.model,
            speeds,
            alpha=args.alpha,
            out=args.out,
            force=args.force,
            parameter=args.parameter,
            parameters=_parse_set(args.set),
            disturbance=args.disturbance,
            t_final=args.t_final,
            dt=args.dt,
            observer=args.observer,
            progress=progress,
            dt_controller=args.dt_controller,
            **_schedule_options(args),
            **_robust_options(args),
            **bulk,
            **({} if client is None else {"client": client}),
        )
    line = r.verdict + (f": {r.reason}" if r.reason else "")
    print(f"{r.data['metadata']['model']['name']}: {speeds.size} speeds, {line}")
    sim = r.data["simulation"]
    if sim["all_ok"]:
        how = "inside every certified bound"
    elif not r.consistent:
        how = "a run LEAVES a certified bound (see the report)"
    else:
        how = f"{len(sim['not_covered'])} of {speeds.size} runs not covered: {sim['coverage']}"
    ratio = sim["worst_error_ratio"]
    print(
        f"simulated check ({sim['disturbance']}): worst ||e|| / envelope "
        f"{format(ratio, '.3g') if isinstance(ratio, float) else ratio}, {how}"
    )
    wc = r.data["worst_case"]
    print(
        "worst case (||dw/dt|| = alpha): peak / bound "
        + "; ".join(
            f"{what} {format(x['min'], '.8g')} to {format(x['max'], '.8g')}"
            for what, x in (("||e||", wc["error_ratio"]), ("||x||", wc["state_ratio"]))
            if isinstance(x["min"], float)
        )
    )
    if r.sampled is not None:
        smp = r.data["sampled"]
        inside = sum(run["ok"] for run in smp["runs"])
        print(
            f"sampled controller (dt = {smp['dt']:g} s): certificate "
            f"{'verified' if smp['verified'] else 'NOT verified'} at every grid speed; "
            f"{inside} of {len(smp['runs'])} simulated runs inside it"
            + ("" if smp["model_linear"] else " (nonlinear model: evidence, not covered)")
        )
    print(f"wrote {args.out}/" + f", {args.out}/".join(r.files))
    return 0 if r.ok else 1


def _add_certify_parser_args(p: argparse.ArgumentParser) -> None:
    """The options of `qfi-opt certify`."""
    _add_model_args(p)
    p.add_argument("--alpha", type=float, required=True, help="bound on ||dw/dt|| (Assumption 1)")
    p.add_argument(
        "--w-max", type=float, help="bound on ||w|| (for a mismatched design's state bound)"
    )
    p.add_argument(
        "--dt-controller",
        type=float,
        metavar="DT",
        help="certify the sampled controller (period DT [s], zero-order hold) instead",
    )
    p.add_argument(
        "--tight",
        action="store_true",
        help="add the rigorous L1 bounds (operator norm and direction-wise; seconds per plant)",
    )


def _add_simulate_parser_args(p: argparse.ArgumentParser) -> None:
    """The options of `qfi-opt simulate`."""
    _add_model_args(p)
    p.add_argument(
        "--disturbance",
        required=True,
        metavar="SPEC",
        help="constant:5 | step:amp=1,t0=1,rise=0.5 | ramp:slope=0.1 | sin:amp=1,omega=2 | "
        "gust:amp=1,t0=1,duration=2 | crosswind:vw=10[,rise=1][,gust=2] | samples:FILE.csv",
    )
    p.add_argument("--t-final", type=float, required=True, help="simulated time [s]")
    p.add_argument("--dt", type=float, help="output interval [s] (default t_final / 1000)")
    p.add_argument("--x0", help="initial state, comma-separated (default 0)")
    p.add_argument("--w-max", type=float, help="bound on ||w|| (for a mismatched design's check)")
    p.add_argument(
        "--dt-controller",
        type=float,
        metavar="DT",
        help="simulate the sampled controller (period DT [s], zero-order hold) instead",
    )
    _add_limit_args(p)
    _add_out_args(p)


def _add_codegen_parser_args(p: argparse.ArgumentParser) -> None:
    """The options of `qfi-opt codegen`."""
    _add_model_args(p)
    p.add_argument("--speeds", metavar="START:STOP:N", help="schedule the gains over this grid")
    p.add_argument("--parameter", default="v", help="the scheduling parameter (default v)")
    p.add_argument(
        "--observer",
        choices=("scheduled", "constant"),
        default="scheduled",
        help="L scheduled with the speed, or one L for the whole range",
    )
    p.add_argument("--dt", type=float, required=True, help="sampling period [s]")
    p.add_argument("--alpha", type=float, required=True, help="bound on ||dw/dt|| (Assumption 1)")
    p.add_argument("--w-max", type=float, help="bound on ||w|| (the residual terms; limits region)")
    _add_limit_args(p)
    _add_out_args(p)


def _add_sweep_parser_args(p: argparse.ArgumentParser) -> None:
    """The options of `qfi-opt sweep`."""
    _add_range_args(p)
    p.add_argument(
        "--alpha", type=float, help="bound on ||dw/dt|| (default: bounds per unit alpha)"
    )
    p.add_argument("--depth", type=int, default=8, help="bisections allowed per grid interval")
    p.add_argument(
        "--rate-bound",
        type=float,
        help="bound on |dv/dt| for an observer without the rate correction",
    )
    p.add_argument(
        "--mat",
        metavar="FILE",
        help="also write v, K, Kw, L and the certified figures as a MATLAB .mat file (replaced "
        "only with --force; K in --sign's convention)",
    )
    _add_simulate_args(p)
    _add_sign_arg(p)
    _add_design_args(p, single=False)
    _add_robust_args(p)
    _add_bulk_args(p)
    _add_out_args(p)
    _add_quiet_arg(p)


def _add_report_parser_args(p: argparse.ArgumentParser) -> None:
    """The options of `qfi-opt report`."""
    _add_range_args(p)
    p.add_argument("--alpha", type=float, required=True, help="bound on ||dw/dt|| (Assumption 1)")
    p.add_argument(
        "--disturbance",
        default="crosswind:vw=10,gust=2,t0=1",
        metavar="SPEC",
        help="disturbance of the simulated check (default crosswind:vw=10,gust=2,t0=1; "
        "the forms of `simulate --disturbance`)",
    )
    p.add_argument("--t-final", type=float, default=10.0, help="simulated time [s] (default 10)")
    p.add_argument("--dt", type=float, default=0.01, help="output interval [s] (default 0.01)")
    p.add_argument(
        "--dt-controller",
        type=float,
        metavar="DT",
        help="also the sampled controller (period DT [s]): its certificate and simulation",
    )
    _add_design_args(p, single=False)
    _add_robust_args(p)
    _add_bulk_args(p)
    _add_out_args(p)
    _add_quiet_arg(p)


def _add_reproduce_parser_args(p: argparse.ArgumentParser) -> None:
    """The options of `qfi-opt reproduce`."""
    p.add_argument("--dt", type=float, default=0.01, help="output interval of the simulations [s]")
    _add_out_args(p)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="qfi-opt", description="Quasi full information control: design, certify, simulate."
    )
    parser.add_argument("--version", action="version", version=f"qfi-opt {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    p = sub.add_parser("design", help="design K, Kw and L for a model")
    _add_model_args(p)
    p.set_defaults(func=_cmd_design)
    p = sub.add_parser("certify", help="design and certify M, beta, the error and the state bound")
    _add_certify_parser_args(p)
    p.set_defaults(func=_cmd_certify)
    p = sub.add_parser("simulate", help="simulate the QFI law and the baseline LQR loop")
    _add_simulate_parser_args(p)
    p.set_defaults(func=_cmd_simulate)
    p = sub.add_parser("codegen", help="C code of the sampled controller, with its certificate")
    _add_codegen_parser_args(p)
    p.set_defaults(func=_cmd_codegen)
    p = sub.add_parser("sweep", help="schedule and certify the law over a range of speeds")
    _add_sweep_parser_args(p)
    p.set_defaults(func=_cmd_sweep)
    p = sub.add_parser(
        "report", help="certification report over a speed range: report.html, certificate.json"
    )
    _add_report_parser_args(p)
    p.set_defaults(func=_cmd_report)
    p = sub.add_parser("reproduce", help="reproduce the paper's Figs. 2, 3, 5 and its numbers")
    _add_reproduce_parser_args(p)
    p.set_defaults(func=_cmd_reproduce)
    return parser


#: the largest magnitude of a number on the command line: its square (alpha^2 in the state
#: envelope, v^2 in a model) must stay finite in double precision (about 1.8e308)
LARGEST = 1e150


def _number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None  # not a number: the option's own check names it


def _check_magnitudes(args: argparse.Namespace) -> None:
    """Refuse numbers whose squares overflow (--alpha 1e160, --set v=1e300) before any work."""
    given = [(f"--{k.replace('_', '-')}", getattr(args, k, None)) for k in ("alpha", "w_max")]
    given += [(f"--set {k}", v) for k, v in _parse_set(getattr(args, "set", None) or []).items()]
    given += [(f"--x0 {v}", _number(v)) for v in (getattr(args, "x0", None) or "").split(",")]
    spec = getattr(args, "disturbance", None) or ""
    if not spec.lower().startswith("samples:"):  # a spec's numbers, e.g. ramp:slope=1e308
        parts = spec.partition(":")[2].split(",")
        given += [(f"--disturbance {spec}", _number(p.partition("=")[2] or p)) for p in parts]
    for name, value in given:
        if isinstance(value, float) and math.isfinite(value) and abs(value) > LARGEST:
            raise InputError(
                f"{name}: {value:g} is too large to compute with (its square overflows double "
                f"precision); give a magnitude of at most {LARGEST:g}, or change the units"
            )


def _run(args: argparse.Namespace) -> int:
    """The command; a writing one inside the claim of its --out (a second run for it fails)."""
    _check_magnitudes(args)
    if getattr(args, "out", None) is None:
        return int(args.func(args))
    from .output import claimed

    with claimed(args.out, force=args.force) as claim:
        args.claim = claim
        return int(args.func(args))


def _written(args: argparse.Namespace) -> str | None:
    claim = getattr(args, "claim", None)
    return args.out if claim is not None and claim.committed else None


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status (0, 1 a claim did not verify, 2 an error,
    130/143 interrupted)."""
    from .cli_run import run_command

    args = argparse.Namespace(command="qfi-opt")

    def parse() -> int:
        nonlocal args
        args = build_parser().parse_args(argv)
        return 0

    code = run_command("qfi-opt", parse, swallow=False)  # --help into a closed pipe is one line too
    if code != 0 or not hasattr(args, "func"):
        return code
    return run_command(args.command, lambda: _run(args), lambda: _written(args))


def run() -> NoReturn:
    """The ``qfi-opt`` program: :func:`main`, then exit with its status.

    An interrupted run ends with ``os._exit(128 + signal)`` once its line is out: an interrupt
    that landed inside a C extension's module initialisation makes the interpreter re-raise
    SIGINT at exit (status -2 instead of 130) although the run handled it.
    """
    code = main()
    # the run is over (its output complete or refused): a signal from now on is too late to
    # interrupt anything, and must not turn the status into a kill by the default handler
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)
    if code >= 128:
        try:
            sys.stdout.flush()
        except (OSError, ValueError):
            pass
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    run()
