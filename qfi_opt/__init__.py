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

__version__ = "0.1.0"
