"""The paper's three independent design steps (sec. 4): Kw, then L, then K.

1. Kw with B Kw + Bw = 0 (matching condition (2) of Theorem 2, Assumption 3);
2. L with -L Bw Hurwitz (Theorem 1), by an LMI with a chosen decay rate and the smallest ||L||;
3. K with A + B K Hurwitz, by LQR (Q, R) or by a decay-rate LMI.

The law is u = K x + Kw w_hat (eq. (3)) with w_hat from the observer (2).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from . import lmi
from .arguments import checked, matrix, one_of, optional, real
from .errors import InfeasibleError, InputError, option
from .plant import (
    AssumptionCheck,
    LinearPlant,
    as_matrix,
    check_matching,
    check_stabilizable,
    matching_gain,
)

__all__ = ["SIGNS", "Design", "design", "lqr", "lqr_many", "sign_convention", "signed_gain"]

Array = NDArray[np.float64]

Sign = Literal["paper", "matlab"]

#: The two sign conventions of the state feedback; see :meth:`Design.gain`.
SIGNS: dict[str, str] = {"paper": "u = K x + Kw w_hat", "matlab": "u = -K x + Kw w_hat"}


def sign_convention(sign: str) -> str:
    """The law a K of convention ``sign`` ("paper" or "matlab") enters, e.g. "u = K x + Kw w_hat"."""
    if sign not in SIGNS:
        raise InputError(f"{option('sign')} must be 'paper' or 'matlab'; got {sign!r}")
    return SIGNS[sign]


def signed_gain(K: Array, sign: str) -> Array:
    """K (or a stack of K) in convention ``sign``: K itself for "paper", -K for "matlab"."""
    sign_convention(sign)
    return np.array(K if sign == "paper" else -np.asarray(K), dtype=np.float64)


#: The Riccati residual ||A'P + PA - P B R^-1 B'P + Q|| / (1 + ||Q|| + ||A'P||) must be below this
#: (the batched fast path; a plant that fails it is recomputed by :func:`lqr`).
RICCATI_RTOL = 1e-8
#: :func:`lqr`: after Newton-Kleinman refinement, the normalised residual (see
#: :func:`riccati_residual`) may exceed RICCATI_RTOL by what rounding explains on a problem of
#: this size and conditioning, RICCATI_ROUNDING n u cond(P) (u the unit roundoff; measured: the
#: refined residual of random plants of 30 states is 1-4 u cond(P)), but never RICCATI_MAX.
RICCATI_ROUNDING = 8.0
RICCATI_MAX = 1e-6
#: At most this many Newton-Kleinman steps refine the Riccati solution of scipy.
NEWTON_STEPS = 4


@dataclass(frozen=True, eq=False)
class Design:
    """K, Kw and L of the law u = K x + Kw w_hat (eq. (3)) for a plant.

    Attributes
    ----------
    plant : LinearPlant
    K : (m, n) array
        State feedback; A + B K is Hurwitz.
    Kw : (m, nw) array
        Disturbance compensation; B Kw + Bw = 0 when matched.
    L : (nw, n) array
        Observer gain of eq. (2); -L Bw is Hurwitz.
    Q, R : arrays or None
        LQR weights (None when K was given or designed by LMI).
    P : (n, n) array or None
        The Riccati solution of the LQR design (paper 5.1: P = 0.3202).
    K_method, L_method : str
        How K and L were obtained ("lqr", "lmi", "given").
    state_decay, observer_decay : float or None
        The decay rates asked of the LMIs.
    matching_residual : float
        ||B Kw + Bw|| / ||Bw||; 0 up to rounding when Assumption 3 holds.
    matched : bool
        False only when least-squares compensation was asked for a mismatched disturbance.
    assumptions : tuple of AssumptionCheck
    solver_stats : tuple of lmi.SolveStats
    """

    plant: LinearPlant
    K: Array
    Kw: Array
    L: Array
    Q: Array | None
    R: Array | None
    P: Array | None
    K_method: str
    L_method: str
    state_decay: float | None
    observer_decay: float | None
    matching_residual: float
    matched: bool
    assumptions: tuple[AssumptionCheck, ...]
    solver_stats: tuple[lmi.SolveStats, ...] = field(default=())

    def gain(self, sign: Sign = "paper") -> Array:
        """The state feedback gain in the sign convention ``sign``.

        This is the one place the convention is defined (the README's section "Sign of K" says
        the same):

        * ``"paper"`` (qfi_opt's own, eq. (3)): u = K x + Kw w_hat, so A + B K is Hurwitz and the
          LQR gain is K = -R^-1 B'P. Every K qfi_opt stores, prints or writes is in this sign
          unless it says otherwise.
        * ``"matlab"``: u = -K x + Kw w_hat, the sign of MATLAB's ``lqr`` and python-control's
          ``control.lqr``, whose K = R^-1 B'P is ``gain("matlab")`` of an LQR design.

        Returns
        -------
        (m, n) array
            K for "paper", -K for "matlab" (a copy).
        """
        return signed_gain(self.K, sign)

    def to_control(self) -> Any:
        """The controller (observer (2) + law (3)) as a ``control.StateSpace``: input x, output
        u, state p (needs python-control; see :func:`qfi_opt.interop.controller_system`)."""
        from .interop import controller_system

        return controller_system(self)

    def closed_loop_system(self) -> Any:
        """Plant (1) + observer (2) + law (3) as a ``control.StateSpace``: input w, outputs
        [x; e; u] (see :func:`qfi_opt.interop.closed_loop_system`)."""
        from .interop import closed_loop_system

        return closed_loop_system(self)

    @property
    def closed_loop(self) -> Array:
        """A + B K."""
        return self.plant.A + self.plant.B @ self.K

    @property
    def observer_matrix(self) -> Array:
        """-L Bw, the matrix of the error dynamics (5)."""
        return -self.L @ self.plant.Bw

    @property
    def eig_closed_loop(self) -> NDArray[np.complex128]:
        return np.asarray(np.linalg.eigvals(self.closed_loop), dtype=np.complex128)

    @property
    def eig_observer(self) -> NDArray[np.complex128]:
        return np.asarray(np.linalg.eigvals(self.observer_matrix), dtype=np.complex128)

    def summary(self) -> dict[str, Any]:
        """Plain data for JSON output."""

        def c(z: NDArray[np.complex128]) -> list[list[float]]:
            return [[float(v.real), float(v.imag)] for v in z]

        return {
            "model": self.plant.name,
            "parameters": dict(self.plant.parameters),
            "A": self.plant.A.tolist(),
            "B": self.plant.B.tolist(),
            "Bw": self.plant.Bw.tolist(),
            "K": self.K.tolist(),
            "K_convention": SIGNS["paper"],
            "Kw": self.Kw.tolist(),
            "L": self.L.tolist(),
            "Q": None if self.Q is None else self.Q.tolist(),
            "R": None if self.R is None else self.R.tolist(),
            "P": None if self.P is None else self.P.tolist(),
            "K_method": self.K_method,
            "L_method": self.L_method,
            "state_decay": self.state_decay,
            "observer_decay": self.observer_decay,
            "matched": self.matched,
            "matching_residual": self.matching_residual,
            "eig_A_BK": c(self.eig_closed_loop),
            "eig_minus_L_Bw": c(self.eig_observer),
            "assumptions": [a.as_dict() for a in self.assumptions],
            "solver_stats": [s.as_dict() for s in self.solver_stats],
        }


def check_weight(value: ArrayLike, name: str, size: int, *, definite: bool) -> Array:
    M = as_matrix(value, name, (size, size))
    if not np.allclose(M, M.T, rtol=1e-12, atol=1e-14 * max(1.0, float(np.abs(M).max()))):
        raise InputError(f"{name} must be symmetric; got {M.tolist()}")
    M = 0.5 * (M + M.T)
    lam = float(np.linalg.eigvalsh(M)[0])
    tol = 1e-12 * max(1.0, float(np.abs(M).max()))
    if definite and lam <= tol:
        raise InputError(f"{name} must be positive definite; its smallest eigenvalue is {lam:.3g}")
    if not definite and lam < -tol:
        raise InputError(
            f"{name} must be positive semidefinite; its smallest eigenvalue is {lam:.3g}"
        )
    return M


def _max_real(M: Array) -> float:
    return float(np.max(np.linalg.eigvals(M).real))


def riccati_residual(A: Array, S: Array, Q: Array, P: Array) -> float:
    """The normalised residual of the Riccati equation A'P + PA - P S P + Q = 0 (S = B R^-1 B'):
    ||A'P + PA - P S P + Q||_F / (||Q||_F + 2 ||A'P||_F + ||P S P||_F), a backward error that
    does not depend on the scaling of the plant (inf when P is not finite)."""
    if not np.all(np.isfinite(P)):
        return float("inf")
    AtP, PSP = A.T @ P, P @ S @ P
    scale = np.linalg.norm(Q) + 2.0 * np.linalg.norm(AtP) + np.linalg.norm(PSP)
    res = float(np.linalg.norm(AtP + AtP.T - PSP + Q))
    return res / scale if scale > 0 else res


def _newton_kleinman(A: Array, B: Array, Q: Array, R: Array, P: Array) -> tuple[Array, float]:
    """Refine a Riccati solution by Newton-Kleinman steps (Kleinman, IEEE TAC 13, 1968):
    P+ solves (A - B K)'P+ + P+ (A - B K) = -(Q + K'R K), K = R^-1 B'P, while A - B K is
    Hurwitz and the residual decreases. Returns P and its normalised residual."""
    S = B @ np.linalg.solve(R, B.T)
    best = riccati_residual(A, S, Q, P)
    for _ in range(NEWTON_STEPS):
        K = np.linalg.solve(R, B.T @ P)
        Acl = A - B @ K
        if not (np.isfinite(best) and _max_real(Acl) < 0):
            break
        with np.errstate(all="ignore"):
            X = scipy.linalg.solve_continuous_lyapunov(Acl.T, -(Q + K.T @ R @ K))
        X = np.asarray(0.5 * (X + X.T), dtype=np.float64)
        r = riccati_residual(A, S, Q, X)
        if not r < best:
            break
        P, best = X, r
    return P, best


def lqr(A: Array, B: Array, Q: Array, R: Array) -> tuple[Array, Array]:
    """LQR gain in the paper's convention u = K x: K = -R^-1 B'P with P from the Riccati equation.

    scipy's solution is refined by Newton-Kleinman steps, then checked: the normalised residual
    (:func:`riccati_residual`) within what rounding explains (:data:`RICCATI_RTOL`, or
    :data:`RICCATI_ROUNDING` n u cond(P) on an ill-conditioned problem, never above
    :data:`RICCATI_MAX`), A + B K Hurwitz.
    """
    try:
        with np.errstate(all="ignore"):
            P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise InfeasibleError(
            f"the LQR Riccati equation has no stabilizing solution ({exc}); (Q, A) may have "
            f"unobservable modes on the imaginary axis: make Q positive definite"
        ) from None
    P, res = _newton_kleinman(A, B, Q, R, np.asarray(0.5 * (P + P.T), dtype=np.float64))
    cond = float(np.linalg.cond(P)) if np.all(np.isfinite(P)) else float("inf")
    unit = float(np.finfo(np.float64).eps) / 2
    tol = min(RICCATI_MAX, max(RICCATI_RTOL, RICCATI_ROUNDING * A.shape[0] * unit * cond))
    if not res <= tol:
        raise InfeasibleError(
            f"the LQR Riccati solution does not verify (relative residual {res:.2g} after "
            f"Newton refinement, above {tol:.2g} for cond(P) = {cond:.2g}); make Q positive "
            f"definite or rescale the plant"
        )
    K = np.asarray(-np.linalg.solve(R, B.T @ P), dtype=np.float64)
    if _max_real(A + B @ K) >= 0:
        raise InfeasibleError(
            "the LQR gain does not stabilize A + B K; (Q, A) has unobservable unstable modes: "
            "make Q positive definite"
        )
    return K, P


def lqr_many(A: Array, B: Array, Q: Array, R: Array) -> tuple[Array, Array]:
    """LQR gains K = -R^-1 B'P (u = K x) for a stack of plants, in one batched computation.

    P from the stable invariant subspace of the Hamiltonian [[A, -B R^-1 B'], [-Q, -A']]
    (numpy's batched eigen-decomposition), refined by two Newton-Kleinman steps (batched
    Lyapunov solves). Returns K (N, m, n) and P (N, n, n). Every answer passes the checks of
    :func:`lqr`; a plant whose batched answer does not is recomputed by :func:`lqr` (which raises
    with its own message).
    """
    N, n, _ = B.shape
    Rinv = np.linalg.inv(R)
    Bt = B.transpose(0, 2, 1)
    S = B @ Rinv @ Bt
    Qb = np.broadcast_to(Q, (N, n, n))
    H = np.block([[A, -S], [-Qb, -A.transpose(0, 2, 1)]])
    eye = np.eye(n)
    with np.errstate(all="ignore"):
        w, V = np.linalg.eig(H)
        idx = np.argsort(w.real, axis=1)[:, :n]
        U = np.take_along_axis(V, idx[:, None, :], axis=2)
        U1, U2 = U[:, :n], U[:, n:]
        P = np.real(
            np.linalg.solve(U1.transpose(0, 2, 1), U2.transpose(0, 2, 1)).transpose(0, 2, 1)
        )
        P = 0.5 * (P + P.transpose(0, 2, 1))
        for _ in range(2):
            K = Rinv @ Bt @ P
            AKt = (A - B @ K).transpose(0, 2, 1)
            rhs = -(Qb + K.transpose(0, 2, 1) @ R @ K)
            # AK'X + X AK = rhs, column-major vec: (I kron AK' + AK' kron I) vec(X)
            lyap = np.einsum("ij,nkl->nikjl", eye, AKt) + np.einsum("nij,kl->nikjl", AKt, eye)
            X = np.linalg.solve(
                lyap.reshape(N, n * n, n * n), rhs.transpose(0, 2, 1).reshape(N, n * n, 1)
            )
            X = X.reshape(N, n, n).transpose(0, 2, 1)
            P = 0.5 * (X + X.transpose(0, 2, 1))
        K = -(Rinv @ Bt @ P)
        res = A.transpose(0, 2, 1) @ P + P @ A - P @ S @ P + Qb
        scale = (
            1.0
            + np.linalg.norm(Qb, axis=(1, 2))
            + np.linalg.norm(A.transpose(0, 2, 1) @ P, axis=(1, 2))
        )
        ok = np.isfinite(P).all(axis=(1, 2)) & (
            np.linalg.norm(res, axis=(1, 2)) <= RICCATI_RTOL * scale
        )
        ok &= np.linalg.eigvals(A + B @ K).real.max(axis=1) < 0
    for k in np.flatnonzero(~ok):
        K[k], P[k] = lqr(A[k], B[k], Q, R)
    return K, P


def _slowest_rate(M: Array) -> float:
    return -_max_real(M)


def _as_plant(plant: Any, disturbance_inputs: Any) -> LinearPlant:
    """The LinearPlant to design for: ``plant`` itself, or a control.StateSpace converted."""
    is_control = type(plant).__module__.split(".")[0] == "control"
    if is_control:
        if disturbance_inputs is None:
            raise InputError(
                f"a python-control system needs {option('disturbance_inputs')}: the names or "
                f"indices of its inputs that are the disturbance w"
            )
        from .interop import plant_from_control

        return plant_from_control(plant, disturbance_inputs=disturbance_inputs)
    if not isinstance(plant, LinearPlant):
        raise InputError(
            f"design needs a LinearPlant; got {type(plant).__name__} (use load_model(...).linearize())"
        )
    if disturbance_inputs is not None:
        raise InputError(
            f"{option('disturbance_inputs')} is for a control.StateSpace plant; a LinearPlant "
            f"has its disturbance inputs in Bw already"
        )
    return plant


def _model_defaults(
    plant: LinearPlant, given: dict[str, Any], lqr_only: bool, lmi_observer: bool
) -> dict[str, Any]:
    """Q, R, K, L: the caller's, else the model's WEIGHTS; a model's K (L) only when nothing
    was asked of K (of L): an explicit design option always wins over a model default."""
    weights: dict[str, Any] = dict(plant.model.weights) if plant.model is not None else {}
    if not lqr_only or any(given[k] is not None for k in ("K", "Q", "R")):
        weights.pop("K", None)
    if lmi_observer:
        weights.pop("L", None)
    return {k: weights.get(k) if v is None else v for k, v in given.items()}


def _state_feedback(
    plant: LinearPlant,
    Qm: Array | None,
    Rm: Array | None,
    K_method: str,
    state_decay: float | None,
    stats: list[lmi.SolveStats],
) -> tuple[Array, Array | None, str, float | None]:
    """Step 3: K by LQR or by the decay-rate LMI; returns K, P, the method, the decay used."""
    K_lqr, P = (None, None) if Qm is None or Rm is None else lqr(plant.A, plant.B, Qm, Rm)
    if K_method == "lqr":
        assert K_lqr is not None
        return K_lqr, P, "lqr", None
    if state_decay is None:
        assert K_lqr is not None
        state_decay = _slowest_rate(plant.A + plant.B @ K_lqr)
    K, st = lmi.state_feedback_lmi(plant.A, plant.B, state_decay)
    stats.append(st)
    if _max_real(plant.A + plant.B @ K) >= 0:
        raise InfeasibleError("the state-feedback LMI returned a K that does not stabilize A + B K")
    return K, None, "lmi", state_decay


def _observer(
    plant: LinearPlant,
    K: Array,
    observer_decay: float | None,
    max_observer_gain: float | None,
    stats: list[lmi.SolveStats],
) -> tuple[Array, float]:
    """Step 2: L by the observer LMI at ``observer_decay`` (default: that of A + B K)."""
    if observer_decay is None:
        observer_decay = _slowest_rate(plant.A + plant.B @ K)
    L, st = lmi.observer_gain_lmi(plant.Bw, observer_decay, max_observer_gain)
    stats.append(st)
    if _max_real(-L @ plant.Bw) >= 0:
        raise InfeasibleError("the observer LMI returned an L that does not make -L Bw Hurwitz")
    return L, observer_decay


def _check_given(plant: LinearPlant, K: Array | None, L: Array | None) -> None:
    if K is not None and _max_real(plant.A + plant.B @ K) >= 0:
        raise InputError(
            f"the given K does not make A + B K Hurwitz (eigenvalues "
            f"{np.round(np.linalg.eigvals(plant.A + plant.B @ K), 6).tolist()}); note the "
            f"convention u = K x (not u = -K x): negate a K from MATLAB's or control.lqr"
        )
    if L is not None and _max_real(-L @ plant.Bw) >= 0:
        raise InputError(
            f"the given L does not make -L Bw Hurwitz (eigenvalues "
            f"{np.round(np.linalg.eigvals(-L @ plant.Bw), 6).tolist()})"
        )


@checked(
    Q=optional(matrix),
    R=optional(matrix),
    K=optional(matrix),
    L=optional(matrix),
    K_method=one_of("lqr", "lmi"),
    state_decay=optional(real),
    observer_decay=optional(real),
    max_observer_gain=optional(real),
)
def design(
    plant: LinearPlant | Any,
    *,
    Q: ArrayLike | None = None,
    R: ArrayLike | None = None,
    K: ArrayLike | None = None,
    L: ArrayLike | None = None,
    K_method: Literal["lqr", "lmi"] = "lqr",
    state_decay: float | None = None,
    observer_decay: float | None = None,
    max_observer_gain: float | None = None,
    allow_mismatch: bool = False,
    disturbance_inputs: Any = None,
) -> Design:
    """Design K, Kw and L for ``plant`` (the paper's three steps, sec. 4).

    Parameters
    ----------
    plant : LinearPlant or control.StateSpace
        A python-control system needs ``disturbance_inputs`` (see
        :meth:`qfi_opt.LinearPlant.from_control`).
    Q : (n, n) array, optional
        LQR state weight (positive semidefinite); default: the model's ``WEIGHTS["Q"]`` (a
        model without one, and a plant file, get Q = I).
    R : (m, m) array, optional
        LQR input weight (positive definite); default: the model's ``WEIGHTS["R"]`` (or I).
    K : (m, n) array, optional
        Use this state feedback as it is (checked: A + B K must be Hurwitz), in the paper's
        sign u = K x (see :meth:`Design.gain`). Default: the model's ``WEIGHTS["K"]`` when none
        of Q, R, ``K_method="lmi"``, ``state_decay`` is given; else designed by ``K_method``.
    L : (nw, n) array, optional
        Use this observer gain as it is (checked: -L Bw must be Hurwitz). Default: the model's
        ``WEIGHTS["L"]`` when neither ``observer_decay`` nor ``max_observer_gain`` is given;
        else the LMI of :func:`qfi_opt.lmi.observer_gain_lmi`.
    K_method : {"lqr", "lmi"}
        "lqr": K = -R^-1 B'P (LQR of the nominal system, as in sec. 5); "lmi": the decay-rate
        LMI of :func:`qfi_opt.lmi.state_feedback_lmi` with the smallest ||K||.
    state_decay : float, optional
        Decay rate [1/s] of A + B K for ``K_method="lmi"``; default: that of the LQR loop.
    observer_decay : float, optional
        Decay rate [1/s] of -L Bw for the observer LMI; default: the slowest decay rate of
        A + B K, so that the estimate settles as fast as the state loop.
    max_observer_gain : float, optional
        Bound on ||L|| in the observer LMI (the law should be "not aggressive").
    allow_mismatch : bool
        Accept a disturbance that violates Assumption 3 and compensate it in the least-squares
        sense; the residual is reported and the state bound then needs a bound on ||w||.
    disturbance_inputs : str, int or sequence, optional
        For a control.StateSpace plant only: the inputs that are w (names or indices).

    Raises
    ------
    InputError, AssumptionError, InfeasibleError, SolverError
    """
    plant = _as_plant(plant, disturbance_inputs)
    n, m, nw = plant.n, plant.m, plant.nw
    if K_method not in ("lqr", "lmi"):
        raise InputError(f"{option('K_method')} must be 'lqr' or 'lmi'; got {K_method!r}")
    for name, val in (
        ("state_decay", state_decay),
        ("observer_decay", observer_decay),
        ("max_observer_gain", max_observer_gain),
    ):
        if val is not None and not (np.isfinite(val) and val > 0):
            raise InputError(f"{option(name)} must be a positive finite number; got {val}")
    chosen = _model_defaults(
        plant,
        {"Q": Q, "R": R, "K": K, "L": L},
        lqr_only=K_method == "lqr" and state_decay is None,
        lmi_observer=observer_decay is not None or max_observer_gain is not None,
    )
    Qm = None if chosen["Q"] is None else check_weight(chosen["Q"], "Q", n, definite=False)
    Rm = None if chosen["R"] is None else check_weight(chosen["R"], "R", m, definite=True)
    Km = None if chosen["K"] is None else as_matrix(chosen["K"], "K", (m, n))
    Lm = None if chosen["L"] is None else as_matrix(chosen["L"], "L", (nw, n))
    if Km is None and (K_method == "lqr" or state_decay is None) and (Qm is None or Rm is None):
        raise InputError(
            f"give the LQR weights {option('Q')} and {option('R')} (or a gain {option('K')}, or "
            f"{option('K_method', 'lmi')} with {option('state_decay')})"
        )
    _check_given(plant, Km, Lm)

    # Assumptions 2 and 3, before any work.
    checks = [check_stabilizable(plant), check_matching(plant, raise_error=not allow_mismatch)]
    stats: list[lmi.SolveStats] = []
    # Step 1: Kw with B Kw + Bw = 0.
    Kw, residual = matching_gain(plant)
    # Step 3 (independent of steps 1 and 2): K.
    P, K_used, decay = None, "given", None
    if Km is None:
        Km, P, K_used, decay = _state_feedback(plant, Qm, Rm, K_method, state_decay, stats)
    # Step 2: L with -L Bw Hurwitz.
    L_used, obs_decay = "given", None
    if Lm is None:
        Lm, obs_decay = _observer(plant, Km, observer_decay, max_observer_gain, stats)
        L_used = "lmi"
    return Design(
        plant=plant,
        K=Km,
        Kw=Kw,
        L=Lm,
        Q=Qm,
        R=Rm,
        P=P,
        K_method=K_used,
        L_method=L_used,
        state_decay=decay,
        observer_decay=obs_decay,
        matching_residual=residual,
        matched=checks[1].holds,
        assumptions=tuple(checks),
        solver_stats=tuple(stats),
    )
