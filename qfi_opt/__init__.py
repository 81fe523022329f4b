"""qfi_opt: quasi full information feedback control of linear systems.

Design, certify and simulate the disturbance-observer-based law of the paper "Quasi full
information feedback control law of linear systems".

Notation (the paper's):

=========  ===========================================================================
symbol     meaning
=========  ===========================================================================
x, u, w    state (n), control input (m), disturbance (nw)
A, B, Bw   plant x' = A x + B u + Bw w, eq. (1)
p, w_hat   observer p' = -L Bw (p + L x) - L (A x + B u), w_hat = p + L x, eq. (2)
K, Kw      law u = K x + Kw w_hat, eq. (3); matching B Kw + Bw = 0 (Theorem 2)
L          observer gain; -L Bw Hurwitz (Theorem 1)
e          estimation error e = w_hat - w, e' = -L Bw e - dw/dt, eqs. (4)-(5)
alpha      bound on ||dw/dt|| (Assumption 1)
M, beta    ||exp(-L Bw t)|| <= M exp(beta t), M >= 1, beta < 0; error bound alpha M / |beta|
=========  ===========================================================================

The data flow: ``load_model(...) -> SymbolicPlant``, ``.linearize(**p) -> LinearPlant``,
``design(plant, ...) -> Design``, ``certify(design, alpha=...) -> Certificate``,
``simulate(design, x0=..., w=..., t_final=..., dt=...) -> Trajectory`` (``qfi_opt.disturbances``
holds the disturbance library), ``reproduce(out)`` for the paper's figures and numbers;
``schedule(model, "v", grid) -> Schedule`` (gains and certificates over a speed range, proven
between grid points; with ``uncertain={"m": (lo, hi), ...}`` also for every car in a box of
parameters, ``Schedule.uncertain``, see :mod:`qfi_opt.robust`), ``simulate_batch(schedule,
v=...)`` for whole sweeps and
``simulate_scheduled(schedule, speed=SpeedProfile(...))`` for a time-varying speed;
``worst_case_disturbance(design, alpha=..., t_final=...)`` the disturbance that drives the error
(or the state) to its sup, to see how tight a certificate is.
Sampled-data implementation: ``discretize(design_or_schedule, dt=...)`` (the observer and law
under zero-order hold), ``certify(...)`` of it (its certificate on the continuous plant, between
samples too), ``simulate_sampled(...)``, actuator ``Limits`` and ``input_region(...)``, and
``codegen(...)`` (the C controller).
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING, Any

__all__ = [
    "AssumptionError",
    "BatchPeaks",
    "BatchTrajectory",
    "BoxCertificate",
    "Certificate",
    "DecayBound",
    "Design",
    "DiscreteCertificate",
    "DiscreteDesign",
    "DiscreteSchedule",
    "EnvelopeCheck",
    "InfeasibleError",
    "InputError",
    "InputRegion",
    "IntervalCertificate",
    "Limits",
    "LinearPlant",
    "ModelError",
    "QfiError",
    "RobustCertificate",
    "SampledTrajectory",
    "Schedule",
    "ScheduledTrajectory",
    "SolverError",
    "SpeedProfile",
    "SymbolicPlant",
    "TimeVaryingCertificate",
    "Trajectory",
    "WorstCase",
    "builtin_models",
    "certificate_schema",
    "certify",
    "codegen",
    "design",
    "discretize",
    "disturbances",
    "input_region",
    "load_model",
    "report",
    "reproduce",
    "schedule",
    "simulate",
    "simulate_batch",
    "simulate_chunks",
    "simulate_sampled",
    "simulate_scheduled",
    "validate_certificate",
    "worst_case_disturbance",
    "worst_case_disturbances",
]

__version__ = "0.1.0"

#: public name -> (module, attribute; None for the module itself), imported on first use so
#: that ``import qfi_opt`` (and ``qfi-opt --help``) does not load CasADi, cvxpy or SciPy
_LAZY: dict[str, tuple[str, str | None]] = {
    "disturbances": (".disturbances", None),
    "Certificate": (".certify", "Certificate"),
    "DecayBound": (".certify", "DecayBound"),
    "certify": (".certify", "certify"),
    "codegen": (".codegen", "codegen"),
    "Design": (".design", "Design"),
    "design": (".design", "design"),
    "DiscreteCertificate": (".discrete", "DiscreteCertificate"),
    "DiscreteDesign": (".discrete", "DiscreteDesign"),
    "DiscreteSchedule": (".discrete", "DiscreteSchedule"),
    "InputRegion": (".discrete", "InputRegion"),
    "discretize": (".discrete", "discretize"),
    "input_region": (".discrete.region", "input_region"),
    "SampledTrajectory": (".discrete.simulate", "SampledTrajectory"),
    "simulate_sampled": (".discrete.simulate", "simulate_sampled"),
    "AssumptionError": (".errors", "AssumptionError"),
    "InfeasibleError": (".errors", "InfeasibleError"),
    "InputError": (".errors", "InputError"),
    "ModelError": (".errors", "ModelError"),
    "QfiError": (".errors", "QfiError"),
    "SolverError": (".errors", "SolverError"),
    "Limits": (".limits", "Limits"),
    "LinearPlant": (".plant", "LinearPlant"),
    "certificate_schema": (".report", "certificate_schema"),
    "report": (".report", "report"),
    "validate_certificate": (".report", "validate_certificate"),
    "reproduce": (".reproduce", "reproduce"),
    "BoxCertificate": (".robust", "BoxCertificate"),
    "RobustCertificate": (".robust", "RobustCertificate"),
    "IntervalCertificate": (".schedule", "IntervalCertificate"),
    "Schedule": (".schedule", "Schedule"),
    "TimeVaryingCertificate": (".schedule", "TimeVaryingCertificate"),
    "schedule": (".schedule", "schedule"),
    "EnvelopeCheck": (".simulate", "EnvelopeCheck"),
    "Trajectory": (".simulate", "Trajectory"),
    "simulate": (".simulate", "simulate"),
    "BatchPeaks": (".sweep", "BatchPeaks"),
    "BatchTrajectory": (".sweep", "BatchTrajectory"),
    "ScheduledTrajectory": (".sweep", "ScheduledTrajectory"),
    "SpeedProfile": (".sweep", "SpeedProfile"),
    "simulate_batch": (".sweep", "simulate_batch"),
    "simulate_chunks": (".sweep", "simulate_chunks"),
    "simulate_scheduled": (".sweep", "simulate_scheduled"),
    "SymbolicPlant": (".symbolic", "SymbolicPlant"),
    "builtin_models": (".symbolic", "builtin_models"),
    "load_model": (".symbolic", "load_model"),
    "WorstCase": (".worst_case", "WorstCase"),
    "worst_case_disturbance": (".worst_case", "worst_case_disturbance"),
    "worst_case_disturbances": (".worst_case", "worst_case_disturbances"),
}

__all__ = sorted([*_LAZY, "__version__"])


def __getattr__(name: str) -> Any:
    """The public names, imported from their modules on first use (PEP 562)."""
    try:
        module, attr = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'qfi_opt' has no attribute {name!r}") from None
    mod = importlib.import_module(module, __name__)
    value = mod if attr is None else getattr(mod, attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})


class _Package(types.ModuleType):
    """The package, whose public functions keep their names when a submodule of the same name
    (``qfi_opt.report``, ``qfi_opt.schedule``, ...) is imported."""

    def __setattr__(self, name: str, value: Any) -> None:
        if isinstance(value, types.ModuleType) and _LAZY.get(name, ("", None))[1] is not None:
            return  # the import system binding the submodule: the function stays the name
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package


if TYPE_CHECKING:
    from . import disturbances as disturbances
    from .certify import Certificate as Certificate
    from .certify import DecayBound as DecayBound
    from .certify import certify as certify
    from .codegen import codegen as codegen
    from .design import Design as Design
    from .design import design as design
    from .discrete import DiscreteCertificate as DiscreteCertificate
    from .discrete import DiscreteDesign as DiscreteDesign
    from .discrete import DiscreteSchedule as DiscreteSchedule
    from .discrete import InputRegion as InputRegion
    from .discrete import discretize as discretize
    from .discrete.region import input_region as input_region
    from .discrete.simulate import SampledTrajectory as SampledTrajectory
    from .discrete.simulate import simulate_sampled as simulate_sampled
    from .errors import AssumptionError as AssumptionError
    from .errors import InfeasibleError as InfeasibleError
    from .errors import InputError as InputError
    from .errors import ModelError as ModelError
    from .errors import QfiError as QfiError
    from .errors import SolverError as SolverError
    from .limits import Limits as Limits
    from .plant import LinearPlant as LinearPlant
    from .report import certificate_schema as certificate_schema
    from .report import report as report
    from .report import validate_certificate as validate_certificate
    from .reproduce import reproduce as reproduce
    from .robust import BoxCertificate as BoxCertificate
    from .robust import RobustCertificate as RobustCertificate
    from .schedule import IntervalCertificate as IntervalCertificate
    from .schedule import Schedule as Schedule
    from .schedule import TimeVaryingCertificate as TimeVaryingCertificate
    from .schedule import schedule as schedule
    from .simulate import EnvelopeCheck as EnvelopeCheck
    from .simulate import Trajectory as Trajectory
    from .simulate import simulate as simulate
    from .sweep import BatchPeaks as BatchPeaks
    from .sweep import BatchTrajectory as BatchTrajectory
    from .sweep import ScheduledTrajectory as ScheduledTrajectory
    from .sweep import SpeedProfile as SpeedProfile
    from .sweep import simulate_batch as simulate_batch
    from .sweep import simulate_chunks as simulate_chunks
    from .sweep import simulate_scheduled as simulate_scheduled
    from .symbolic import SymbolicPlant as SymbolicPlant
    from .symbolic import builtin_models as builtin_models
    from .symbolic import load_model as load_model
    from .worst_case import WorstCase as WorstCase
    from .worst_case import worst_case_disturbance as worst_case_disturbance
    from .worst_case import worst_case_disturbances as worst_case_disturbances
