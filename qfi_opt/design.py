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
from .errors import InfeasibleError, InputError
from .plant import (
    AssumptionCheck,
    LinearPlant,
    as_matrix,
    check_matching,
    check_stabilizable,
    matching_gain,
)

__all__ = ["Design", "design", "lqr", "lqr_many"]

Array = NDArray[np.float64]

#: The Riccati residual ||A'P + PA - P B R^-1 B'P + Q|| / (1 + ||Q|| + ||A'P||) must be below this.
RICCATI_RTOL = 1e-8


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


def lqr(A: Array, B: Array, Q: Array, R: Array) -> tuple[Array, Array]:
    """LQR gain in the paper's convention u = K x: K = -R^-1 B'P with P from the Riccati equation.

    The answer is checked: P symmetric positive semidefinite, Riccati residual below
    :data:`RICCATI_RTOL`, A + B K Hurwitz.
    """
    try:
        P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise InfeasibleError(
            f"the LQR Riccati equation has no stabilizing solution ({exc}); (Q, A) may have "
            f"unobservable modes on the imaginary axis: make Q positive definite"
        ) from None
    P = 0.5 * (P + P.T)
    K = -np.linalg.solve(R, B.T @ P)
    res = A.T @ P + P @ A - P @ B @ np.linalg.solve(R, B.T @ P) + Q
    scale = 1.0 + np.linalg.norm(Q) + np.linalg.norm(A.T @ P)
    if not np.all(np.isfinite(P)) or np.linalg.norm(res) > RICCATI_RTOL * scale:
        raise InfeasibleError(
            f"the LQR Riccati solution does not verify (relative residual "
            f"{np.linalg.norm(res) / scale:.2g}); make Q positive definite or rescale the plant"
        )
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


def design(
    plant: LinearPlant,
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
) -> Design:
    """Design K, Kw and L for ``plant`` (the paper's three steps, sec. 4).

    Parameters
    ----------
    plant : LinearPlant
    Q : (n, n) array, optional
        LQR state weight (positive semidefinite); default: the model's ``WEIGHTS["Q"]``.
    R : (m, m) array, optional
        LQR input weight (positive definite); default: the model's ``WEIGHTS["R"]``.
    K : (m, n) array, optional
        Use this state feedback as it is (checked: A + B K must be Hurwitz). Default: the
        model's ``WEIGHTS["K"]`` if any, else designed by ``K_method``.
    L : (nw, n) array, optional
        Use this observer gain as it is (checked: -L Bw must be Hurwitz). Default: the model's
        ``WEIGHTS["L"]`` if any, else the LMI of :func:`qfi_opt.lmi.observer_gain_lmi`.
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

    Raises
    ------
    InputError, AssumptionError, InfeasibleError, SolverError
    """
    if not isinstance(plant, LinearPlant):
        raise InputError(
            f"design needs a LinearPlant; got {type(plant).__name__} (use load_model(...).linearize())"
        )
    n, m, nw = plant.n, plant.m, plant.nw
    defaults: dict[str, Array] = dict(plant.model.weights) if plant.model is not None else {}
    Q = defaults.get("Q") if Q is None else Q
    R = defaults.get("R") if R is None else R
    K = defaults.get("K") if K is None else K
    L = defaults.get("L") if L is None else L
    if K_method not in ("lqr", "lmi"):
        raise InputError(f"K_method must be 'lqr' or 'lmi'; got {K_method!r}")
    for name, val in (
        ("state_decay", state_decay),
        ("observer_decay", observer_decay),
        ("max_observer_gain", max_observer_gain),
    ):
        if val is not None and not (np.isfinite(val) and val > 0):
            raise InputError(f"{name} must be a positive finite number; got {val}")
    Qm = None if Q is None else check_weight(Q, "Q", n, definite=False)
    Rm = None if R is None else check_weight(R, "R", m, definite=True)
    Km = None if K is None else as_matrix(K, "K", (m, n))
    Lm = None if L is None else as_matrix(L, "L", (nw, n))
    if Km is None and (K_method == "lqr" or state_decay is None) and (Qm is None or Rm is None):
        raise InputError(
            "give the LQR weights Q and R (or a gain K, or K_method='lmi' with state_decay)"
        )

    # Assumptions 2 and 3, before any work.
    checks = [check_stabilizable(plant), check_matching(plant, raise_error=not allow_mismatch)]
    stats: list[lmi.SolveStats] = []

    # Step 1: Kw with B Kw + Bw = 0.
    Kw, residual = matching_gain(plant)
    matched = checks[1].holds

    # Step 3 (independent of steps 1 and 2): K.
    P = None
    if Km is not None:
        K_method_used = "given"
        if _max_real(plant.A + plant.B @ Km) >= 0:
            raise InputError(
                f"the given K does not make A + B K Hurwitz (eigenvalues "
                f"{np.round(np.linalg.eigvals(plant.A + plant.B @ Km), 6).tolist()}); note the "
                f"convention u = K x (not u = -K x)"
            )
    else:
        K_lqr = None
        if Qm is not None and Rm is not None:
            K_lqr, P = lqr(plant.A, plant.B, Qm, Rm)
        if K_method == "lqr":
            assert K_lqr is not None
            Km, K_method_used = K_lqr, "lqr"
        else:
            if state_decay is None:
                assert K_lqr is not None
                state_decay = _slowest_rate(plant.A + plant.B @ K_lqr)
            Km, st = lmi.state_feedback_lmi(plant.A, plant.B, state_decay)
            stats.append(st)
            K_method_used, P = "lmi", None
            if _max_real(plant.A + plant.B @ Km) >= 0:
                raise InfeasibleError(
                    "the state-feedback LMI returned a K that does not stabilize A + B K"
                )

    # Step 2: L with -L Bw Hurwitz.
    if Lm is not None:
        L_method = "given"
        if _max_real(-Lm @ plant.Bw) >= 0:
            raise InputError(
                f"the given L does not make -L Bw Hurwitz (eigenvalues "
                f"{np.round(np.linalg.eigvals(-Lm @ plant.Bw), 6).tolist()})"
            )
    else:
        if observer_decay is None:
            observer_decay = _slowest_rate(plant.A + plant.B @ Km)
        Lm, st = lmi.observer_gain_lmi(plant.Bw, observer_decay, max_observer_gain)
        stats.append(st)
        L_method = "lmi"
        if _max_real(-Lm @ plant.Bw) >= 0:
            raise InfeasibleError("the observer LMI returned an L that does not make -L Bw Hurwitz")

    return Design(
        plant=plant,
        K=Km,
        Kw=Kw,
        L=Lm,
        Q=Qm,
        R=Rm,
        P=P,
        K_method=K_method_used,
        L_method=L_method,
        state_decay=state_decay if K_method_used == "lmi" else None,
        observer_decay=observer_decay if L_method == "lmi" else None,
        matching_residual=residual,
        matched=matched,
        assumptions=tuple(checks),
        solver_stats=tuple(stats),
    )
