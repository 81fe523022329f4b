"""C code generation of the sampled controller: :func:`codegen`.

The files written into the output folder:

* ``qfi_controller.h``: the interface (QFI_NX, QFI_NU, QFI_NW, QFI_NSTATE, qfi_init, qfi_step);
* ``qfi_controller.c``: the gain table (static const arrays) of a schedule and its linear
  interpolation in v, or the fixed gains; the step, whose numeric kernel is CasADi's code
  generation of :func:`~qfi_opt.codegen.kernel.kernel_function` made clean C99
  (:func:`~qfi_opt.codegen.kernel.kernel_c`);
* ``README.md``: the interface, the law and the certificate it implements;
* ``certificate.json``: the certificate as data.

The C step does what :meth:`qfi_opt.discrete.DiscreteDesign.step` does (the tests compile the
code with the system C compiler and compare it with that step). The templates (Jinja2) are
package data in ``qfi_opt/codegen/templates``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jinja2
import numpy as np

from ..arguments import checked, optional, path, real
from ..discrete import DiscreteCertificate, DiscreteDesign, DiscreteSchedule
from ..discrete.scheduled import DiscreteScheduleCertificate
from ..errors import InputError
from ..output import atomic_dir, check_target, write_json
from .kernel import kernel_c, kernel_function

__all__ = ["FILES", "CodegenResult", "codegen", "generate_sources"]

FILES = ("qfi_controller.h", "qfi_controller.c", "README.md", "certificate.json")

AnyCertificate = DiscreteCertificate | DiscreteScheduleCertificate


@dataclass(frozen=True)
class CodegenResult:
    """What :func:`codegen` wrote: the folder, its files and the certificate they implement."""

    out: Path
    files: tuple[str, ...]
    certificate: AnyCertificate

    @property
    def verified(self) -> bool:
        return bool(self.certificate.verified)


def _env() -> jinja2.Environment:
    return jinja2.Environment(
        loader=jinja2.PackageLoader("qfi_opt.codegen", "templates"),
        undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True,
        trim_blocks=True,
        lstrip_blocks=True,
        autoescape=False,  # C and Markdown, not HTML
    )


def c_number(x: float) -> str:
    """A C double literal that reads back as exactly x (Python's shortest round-trip repr)."""
    if not math.isfinite(x):
        raise InputError(f"cannot emit the non-finite number {x} into C")
    text = repr(float(x))
    return text if any(c in text for c in ".eE") else text + ".0"


def _rows(values: np.ndarray, indent: str = "    ", per_line: int = 4) -> str:
    nums = [c_number(v) for v in np.ravel(values)]
    lines = [", ".join(nums[i : i + per_line]) for i in range(0, len(nums), per_line)]
    return ",\n".join(indent + line for line in lines)


def _names(signals: Any, prefix: str, count: int) -> str:
    if signals is None:
        return ", ".join(f"{prefix}{i + 1}" for i in range(count))
    return ", ".join(f"{s.name} [{s.unit}]" if s.unit else s.name for s in signals)


def _context_model(controller: DiscreteDesign | DiscreteSchedule) -> dict[str, Any]:
    model: Any
    if isinstance(controller, DiscreteSchedule):
        model = controller.schedule.model
        params = {k: v for k, v in model.values.items() if k != controller.parameter}
    else:
        model = controller.plant.model
        params = dict(controller.plant.parameters)
    text = ", ".join(f"{k} = {v:g}" for k, v in params.items()) or "no parameters"
    return {
        "model": controller.points[0].plant.name
        if isinstance(controller, DiscreteSchedule)
        else controller.plant.name,
        "model_sha": getattr(model, "source_sha256", "") or "",
        "parameters": text,
        "state_names": _names(getattr(model, "states", None), "x", controller.n),
        "input_names": _names(getattr(model, "inputs", None), "u", controller.m),
        "disturbance_names": _names(getattr(model, "disturbances", None), "w", controller.nw),
    }


def _limits_text(controller: DiscreteDesign | DiscreteSchedule) -> str:
    lim = controller.limits
    if lim is None:
        return ""
    parts = []
    if lim.u_max is not None:
        parts.append("|u_i| <= " + ", ".join(f"{v:g}" for v in lim.u_max))
    if lim.rate_max is not None:
        parts.append(
            "|u_i[k] - u_i[k-1]| <= dt * ("
            + ", ".join(f"{v:g}" for v in lim.rate_max)
            + ") (rate limits per second)"
        )
    return "The output is clipped to " + " and ".join(parts) + " (inf: unlimited)."


def _certificate_rows(cert: AnyCertificate) -> tuple[str, list[str], str]:
    """The Markdown table of the certificate, its notes, and the midpoint verdict."""
    head = "| {p} | verified | M | rho | error bound | state bound (all t) | at samples |\n|---|---|---|---|---|---|---|"
    if isinstance(cert, DiscreteScheduleCertificate):
        p = cert.discrete.parameter
        rows = [
            f"| {v:g} | {'yes' if c.verified else 'NO'} | {c.M:.6g} | {c.rho:.6g} | {c.error_bound:.4g} | "
            f"{c.state_bound:.4g} | {c.state_bound_samples:.4g} |"
            for v, c in zip(cert.grid, cert.points, strict=True)
        ]
        notes = list(cert.notes)
        why = cert.why_not()
        if why:
            notes.insert(0, why)
        mids = "all" if all(c.verified for c in cert.midpoints) else "NOT all: " + why
        return head.format(p=p) + "\n" + "\n".join(rows), notes, mids
    c = cert
    row = (
        f"| (fixed) | {'yes' if c.verified else 'NO'} | {c.M:.6g} | {c.rho:.6g} | {c.error_bound:.4g} | "
        f"{c.state_bound:.4g} | {c.state_bound_samples:.4g} |"
    )
    return head.format(p="gains") + "\n" + row, list(c.notes), ""


def _region_text(cert: AnyCertificate) -> str:
    regions = (
        [c.region for c in cert.points]
        if isinstance(cert, DiscreteScheduleCertificate)
        else [cert.region]
    )
    if any(r is None for r in regions):
        return (
            "No region where the limits are never reached is stated (it needs w_max, since the law "
            "u = K x + Kw (w + e) involves w itself, and a verified invariant ellipsoid): the bounds "
            "below are those of the unsaturated loop, not proven for this saturating controller."
        )
    ok = all(r.holds for r in regions if r is not None)
    amax = min(r.alpha_max for r in regions if r is not None)
    return (
        f"Region where no limit is ever reached (given ||w|| <= w_max): {'it contains the ultimate ellipsoid' if ok else 'it does NOT contain the ultimate ellipsoid'} "
        f"at every certified point; the largest alpha for which it does is {amax:.4g}. "
        "Outside it the loop saturates and the linear bounds above do not apply."
    )


def generate_sources(
    controller: DiscreteDesign | DiscreteSchedule, certificate: AnyCertificate
) -> dict[str, str]:
    """The text of qfi_controller.h, qfi_controller.c and README.md (no files written)."""
    from .. import __version__

    lo, hi, rate = controller.bounds()
    kernel = kernel_c(kernel_function(controller.layout, lo, hi, rate))
    scheduled = isinstance(controller, DiscreteSchedule)
    layout = controller.layout
    state_layout = "w_hat[k-1] (QFI_NW), pred[k-1] (QFI_NX)" + (
        ", u[k-1] (QFI_NU), a flag" if layout.rate_limited else ""
    )
    table, notes, mids = _certificate_rows(certificate)
    ctx: dict[str, Any] = {
        **_context_model(controller),
        "version": __version__,
        "n": controller.n,
        "m": controller.m,
        "nw": controller.nw,
        "nstate": layout.nstate,
        "ntheta": layout.ntheta,
        "state_layout": state_layout,
        "dt": c_number(controller.dt),
        "scheduled": scheduled,
        "limited": controller.limits is not None,
        "rate_limited": layout.rate_limited,
        "kernel": kernel,
        "parameter": controller.parameter if isinstance(controller, DiscreteSchedule) else "v",
        "parameter_unit": "",
        "alpha": f"{certificate.alpha:g}",
        "w_max": None if certificate.w_max is None else f"{certificate.w_max:g}",
        "verdict": "verified" if certificate.verified else "NOT verified",
        "certificate_table": table,
        "notes": notes,
        "midpoints_ok": mids,
        "limits_text": _limits_text(controller),
        "region_text": _region_text(certificate) if controller.limits is not None else "",
    }
    if isinstance(controller, DiscreteSchedule):
        info = controller.schedule.model.parameter(controller.parameter)
        g = controller.grid
        ctx.update(
            parameter_unit=info.unit,
            v_min=c_number(float(g[0])),
            v_max=c_number(float(g[-1])),
            grid_size=g.size,
            grid=_rows(g),
            grid_text=f"{g[0]:g} ... {g[-1]:g}",
            table=",\n".join(
                "    {\n" + _rows(row, "        ") + "\n    }" for row in controller.table
            ),
        )
    else:
        ctx["theta"] = _rows(controller.theta)
    env = _env()
    header = env.get_template("qfi_controller.h.j2").render(ctx)
    api = header[
        header.index("void qfi_init") : header.index(");", header.index("int qfi_step")) + 2
    ]
    return {
        "qfi_controller.h": header,
        "qfi_controller.c": env.get_template("qfi_controller.c.j2").render(ctx),
        "README.md": env.get_template("README.md.j2").render(ctx, header_api=api),
    }


def _check_certificate(
    controller: DiscreteDesign | DiscreteSchedule, cert: Any, alpha: float, w_max: float | None
) -> None:
    """InputError unless ``cert`` is the certificate of this very controller at alpha and w_max:
    README.md and certificate.json must never state another controller's (or alpha's) claims."""
    from ..discrete.certificate import check_alpha

    if not isinstance(cert, DiscreteCertificate | DiscreteScheduleCertificate):
        raise InputError(
            f"certificate must be qfi_opt.certify(controller, ...)'s; got {type(cert).__name__}"
        )
    if cert.discrete is not controller:
        raise InputError(
            "the certificate given is not that of this controller (certify(controller, ...)); "
            "leave certificate out to have it computed"
        )
    a, w = check_alpha(alpha, w_max)
    if (cert.alpha, cert.w_max) != (a, w):
        raise InputError(
            f"the certificate given is for alpha = {cert.alpha:g}, w_max = {cert.w_max}, not "
            f"alpha = {a:g}, w_max = {w}: pass the same alpha and w_max, or leave certificate out"
        )


@checked(out=path, alpha=real, w_max=optional(real))
def codegen(
    controller: DiscreteDesign | DiscreteSchedule,
    out: str | Path,
    *,
    alpha: float,
    w_max: float | None = None,
    force: bool = False,
    certificate: AnyCertificate | None = None,
) -> CodegenResult:
    """Write the C controller, its header, README.md and certificate.json into the folder ``out``.

    Parameters
    ----------
    controller : DiscreteDesign or DiscreteSchedule
        From :func:`qfi_opt.discretize` (with its actuator limits, if any, compiled in).
    out : path
        The output folder, written atomically; an existing one is refused unless ``force``.
    alpha, w_max : float
        The certificate's bounds on ||dw/dt|| and ||w|| (w_max optional).
    certificate : optional
        A certificate already computed for this controller at these alpha and w_max (else
        :func:`qfi_opt.certify`); one of another controller or alpha is an InputError.
    """
    from ..certify import certify

    if not isinstance(controller, DiscreteDesign | DiscreteSchedule):
        raise InputError(
            f"codegen needs a DiscreteDesign or DiscreteSchedule (qfi_opt.discretize); got {type(controller).__name__}"
        )
    if certificate is not None:
        _check_certificate(controller, certificate, alpha, w_max)
    target = check_target(out, force=force)
    cert = certificate if certificate is not None else certify(controller, alpha=alpha, w_max=w_max)
    sources = generate_sources(controller, cert)
    with atomic_dir(target, force=force) as tmp:
        for name, text in sources.items():
            (tmp / name).write_text(text, encoding="utf-8")
        write_json(tmp / "certificate.json", cert.summary())
    return CodegenResult(target, FILES, cert)
