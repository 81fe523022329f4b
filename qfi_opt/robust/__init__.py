"""Robust certificates: the scheduled QFI law for every speed in the range and every car in a
box of uncertain parameters (mass, yaw inertia, cornering stiffnesses, ...).

**The closed loop of an off-nominal car.** The gains are designed at the nominal parameters:
K(v), L(v) from the nominal A0(v), B0(v), Bw0(v), and Kw0(v) = -B0(v)^+ Bw0(v), so that
B0 Kw0 + Bw0 = 0 (Theorem 2 (2)). The observer (2) is built on the nominal model too:
p' = -L Bw0 (p + L x) - L (A0 x + B0 u), w_hat = p + L x, with the law (3)
u = K x + Kw w_hat (Kw the deployed disturbance gain, within ``KW_RTOL`` of Kw0). The true car is x' = A x + B u + Bw w (eq. (1)) with A, B, Bw at
(v, theta); dA = A - A0, dB = B - B0, dBw = Bw - Bw0. With e = w_hat - w (eq. (4)),
u = K x + Kw (w + e) and

    w_hat' = p' + L x' = -L Bw0 w_hat - L (A0 x + B0 u) + L (A x + B u + Bw w)
           = -L Bw0 (e + w) + L (dA x + dB u + Bw w),

so, substituting u,

    x' = (A + B K) x + B Kw e + (B Kw + Bw) w,
    e' = -L Bw0 e + L (dA + dB K) x + L dB Kw e + L (dB Kw + dBw) w - dw/dt:

z = [x; e] obeys

    z' = F z + G1 w + G2 dw/dt,   F = [[A + B K, B Kw], [L (dA + dB K), -L Bw0 + L dB Kw]],
    G1 = [D; L (dB Kw + dBw)], D = B Kw + Bw,  G2 = [0; -I].

(The error row's w term is not L D: D - (dB Kw + dBw) = B0 Kw + Bw0, which is 0 for the exact
Kw0 of a matched disturbance only, not for the deployed Kw.)

This replaces eq. (5) and eq. (15): the error no longer decouples from x, and w itself (not only
dw/dt) drives the loop through the mismatch D. At the nominal car dA = dB = dBw = 0, so
G1 = [B0 Kw + Bw0; 0] (0 up to the deployed Kw's allowance) and F is the matrix of eq. (15); the certificate below then reduces to that of
:mod:`qfi_opt.certify` (the error bound alpha M / |beta| of eq. (9), the cascade and ellipsoid
state bounds). (x, w_hat) = T (x, p) with T = [[I, 0], [L, I]] is a change of coordinates, so F
Hurwitz is the exponential stability of the true closed loop of plant and observer states
(x, p).

**What is proven.** For every cell (a sub-interval of speeds within one grid interval, times a
sub-box of the parameters) F is enclosed on the cell as an affine family in (v, theta) (the
mean-value form over the model's own CasADi expressions, :class:`qfi_opt.interval.BoxFunction`;
:mod:`~qfi_opt.robust.family`), and a Lyapunov matrix is verified on the whole family
(F Hurwitz at every point of the cell, with ||exp(F t)|| <= M e^{beta t}). The deployed gains are
those of :meth:`qfi_opt.Schedule.gains_at` (K, L interpolated, with their rounding; Kw0 within
``KW_RTOL``). A cell that fails is bisected (along the coordinate that widens F's enclosure
most) up to ``depth`` times; its pieces' centres, and at the end their corners, are checked by
eigenvalues: a car with an eigenvalue of F with real part >= 0 in floats is a candidate, and a
counterexample, reported with the sub-box that contains it, once the inertia theorem proves an
eigenvalue with real part > 0 (:func:`~qfi_opt.robust.cells.proven_unstable`); otherwise a cell
that cannot be proven is "not proven". A proven piece is bisected further (up to ``refine``
times) while its bounds exceed 1 + ``REFINE_RTOL`` times its cell's floor, the largest float
estimate of a piece centre's own ellipsoid bound (the floor only steers the bisection).

**Bounds.** With ||w|| <= w_max and ||dw/dt|| <= alpha (both needed off the nominal car), the
ultimate bounds on ||x|| and ||e|| are the smallest of three proven routes
(:mod:`~qfi_opt.robust.bounds`): the verified Lyapunov function of F, the paper's cascade closed
by a small-gain step, and an invariant ellipsoid with the two bounded inputs (S-procedure).

**Work split.** :func:`certify_cells` is a pure function of plain data (a
:class:`RobustProblem`: the model's name or file, parameter values, the grid gains; and a list of
:class:`Cell`) returning plain :class:`BoxCertificate` results; cells are independent, so chunks
of them may run in other processes, each rebuilding and caching the model's CasADi functions
(:mod:`~qfi_opt.robust.closed_loop`). :func:`robust_certificate` runs them (``run=`` any
function with the signature of :func:`certify_cells`) and summarises per grid interval and per
sub-box; :func:`qfi_opt.schedule` calls it when given ``uncertain=``.
"""

from .cells import BoxCertificate as BoxCertificate
from .cells import certify_cells as certify_cells
from .certificate import RobustCertificate as RobustCertificate
from .certificate import Runner as Runner
from .certificate import robust_certificate as robust_certificate
from .certificate import robust_problem as robust_problem
from .closed_loop import KW_RTOL as KW_RTOL
from .problem import Cell as Cell
from .problem import RobustOptions as RobustOptions
from .problem import RobustProblem as RobustProblem
from .problem import UncertainBox as UncertainBox
from .problem import check_full_rank as check_full_rank
from .problem import check_uncertain as check_uncertain
from .problem import make_cells as make_cells

__all__ = [
    "KW_RTOL",
    "BoxCertificate",
    "Cell",
    "RobustCertificate",
    "RobustOptions",
    "RobustProblem",
    "Runner",
    "UncertainBox",
    "certify_cells",
    "check_full_rank",
    "check_uncertain",
    "make_cells",
    "robust_certificate",
    "robust_problem",
]
