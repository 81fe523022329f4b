"""The linear plant (1) and the checks of the paper's Assumptions 2 and 3.

A :class:`LinearPlant` is validated once, when it is made: every later stage may assume float64
arrays of consistent shapes with finite entries.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from .arguments import real_array
from .errors import AssumptionError, InputError, option

if TYPE_CHECKING:
    from .symbolic import SymbolicPlant

__all__ = [
    "MATCH_RTOL",
    "RANK_RTOL",
    "AssumptionCheck",
    "LinearPlant",
    "as_matrix",
    "check_matching",
    "check_stabilizable",
]

Array = NDArray[np.float64]

#: Relative tolerance of the rank tests: a singular value below ``RANK_RTOL * scale`` counts as 0.
RANK_RTOL = 1e-9
#: Relative residual ``||B Kw + Bw|| / ||Bw||`` below which the disturbance counts as matched.
MATCH_RTOL = 1e-9


def as_matrix(value: ArrayLike, name: str, shape: tuple[int | None, int | None]) -> Array:
    """Return ``value`` as a finite float64 matrix of the expected shape, or raise InputError.

    A number is read as a 1 x 1 matrix; a flat list as a column when the expected shape has
    one column. ``None`` in ``shape`` accepts any size along that axis.
    """
    arr = np.array(real_array(value, name), dtype=np.float64)  # complex, text, ragged: refused
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    elif arr.ndim == 1 and shape[1] == 1:
        arr = arr.reshape(-1, 1)
    elif arr.ndim == 1 and shape[0] == 1:
        arr = arr.reshape(1, -1)
    if arr.ndim != 2:
        raise InputError(f"{name} must be a 2-D matrix; got an array of shape {arr.shape}")
    want = tuple("any" if s is None else s for s in shape)
    if any(s is not None and s != g for s, g in zip(shape, arr.shape, strict=True)):
        raise InputError(f"{name} has shape {arr.shape}; expected ({want[0]}, {want[1]})")
    if arr.size == 0:
        raise InputError(f"{name} is empty (shape {arr.shape})")
    if not np.all(np.isfinite(arr)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise InputError(
            f"{name} has a non-finite entry {arr[bad]} at index {bad}; give finite numbers"
        )
    return arr


def _flat_column(value: ArrayLike, name: str, n: int, kind: str) -> ArrayLike:
    """A flat list of n numbers as the (n, 1) column of a single input or disturbance.

    For n = 1 a flat list is the plant's one row (as :func:`as_matrix` reads it).
    """
    arr = real_array(value, name)
    if arr.ndim != 1 or n == 1:
        return value
    if arr.size != n:
        raise InputError(
            f"{name} is a flat list of {arr.size} numbers; a flat {name} is read as the column of "
            f"a single {kind} and needs n = {n} entries (one per state); give a 2-D {name} of "
            f"shape ({n}, number of {kind}s) otherwise"
        )
    return arr.reshape(n, 1)


@dataclass(frozen=True, eq=False)
class LinearPlant:
    """The linear plant x' = A x + B u + Bw w of eq. (1).

    Parameters
    ----------
    A : (n, n) array
    B : (n, m) array
    Bw : (n, nw) array
    name : str
        Used in messages and reports.
    parameters : mapping
        The parameter values the plant was linearized at (empty for a plant given by matrices).
    model : SymbolicPlant, optional
        The symbolic model the matrices came from; simulation uses its nonlinear f(x, u, w; p).
    state_names, input_names, disturbance_names : tuple of str, optional
        Names of x, u and w (default: the model's signals, else x1.., u1.., w1..).

    A single input or disturbance may be given as a flat list of n numbers (as python-control
    and MATLAB users write a column): ``LinearPlant(A, [0, 1], [0, 1])`` reads B and Bw as
    (2, 1) columns. Any other flat list is refused (for n = 1, a flat list is the one row).
    """

    A: Array
    B: Array
    Bw: Array
    name: str = "plant"
    parameters: Mapping[str, float] = field(default_factory=dict)
    model: SymbolicPlant | None = None
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    disturbance_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        A = as_matrix(self.A, "A", (None, None))
        if A.shape[0] != A.shape[1]:
            raise InputError(f"A must be square; got shape {A.shape}")
        n = A.shape[0]
        B = as_matrix(_flat_column(self.B, "B", n, "input"), "B", (n, None))
        Bw = as_matrix(_flat_column(self.Bw, "Bw", n, "disturbance"), "Bw", (n, None))
        for attr, arr in (("A", A), ("B", B), ("Bw", Bw)):
            arr.setflags(write=False)
            object.__setattr__(self, attr, arr)
        object.__setattr__(self, "parameters", dict(self.parameters))
        for attr, size, kind, prefix in (
            ("state_names", n, "states", "x"),
            ("input_names", B.shape[1], "inputs", "u"),
            ("disturbance_names", Bw.shape[1], "disturbances", "w"),
        ):
            object.__setattr__(self, attr, self._names(attr, size, kind, prefix))

    def _names(self, attr: str, size: int, kind: str, prefix: str) -> tuple[str, ...]:
        given = tuple(str(s) for s in getattr(self, attr))
        if not given and self.model is not None:
            given = tuple(s.name for s in getattr(self.model, kind))
        if not given:
            given = tuple(f"{prefix}{i + 1}" for i in range(size))
        if len(given) != size:
            raise InputError(f"{attr} has {len(given)} names; the plant has {size} {kind}")
        if len(set(given)) != size:
            raise InputError(f"{attr} must be distinct; got {list(given)}")
        return given

    @classmethod
    def from_control(
        cls,
        sys: Any,
        *,
        disturbance_inputs: Sequence[str | int] | str | int,
        name: str | None = None,
    ) -> LinearPlant:
        """The plant of a python-control ``StateSpace`` whose inputs are [u; w].

        See :func:`qfi_opt.interop.plant_from_control` (needs ``pip install "qfi_opt[control]"``).
        """
        from .interop import plant_from_control

        return plant_from_control(sys, disturbance_inputs=disturbance_inputs, name=name)

    @property
    def n(self) -> int:
        """Number of states."""
        return int(self.A.shape[0])

    @property
    def m(self) -> int:
        """Number of control inputs."""
        return int(self.B.shape[1])

    @property
    def nw(self) -> int:
        """Number of disturbance inputs."""
        return int(self.Bw.shape[1])

    def __repr__(self) -> str:
        return f"LinearPlant(name={self.name!r}, n={self.n}, m={self.m}, nw={self.nw})"


@dataclass(frozen=True)
class AssumptionCheck:
    """Outcome of one of the paper's assumption checks, with the figure it rests on.

    ``value`` is the smallest relative singular value (Assumption 2, PBH test) or the relative
    matching residual (Assumption 3); ``tolerance`` is what it was compared with.
    """

    name: str
    holds: bool
    value: float
    tolerance: float
    detail: str

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "holds": self.holds,
            "value": self.value,
            "tolerance": self.tolerance,
            "detail": self.detail,
        }


def _fmt_vec(v: NDArray[Any]) -> str:
    parts = []
    for z in np.atleast_1d(v):
        if abs(complex(z).imag) > 1e-12:
            parts.append(f"{complex(z).real:.4g}{complex(z).imag:+.4g}j")
        else:
            parts.append(f"{complex(z).real:.4g}")
    return "[" + ", ".join(parts) + "]"


#: Sweeps of the continuous balancing that refine LAPACK's (radix-2, stopped at 5 % gains)
#: balancing of the pair: after them the PBH figure no longer depends on the state's units
#: (LAPACK's alone left it varying by factors up to ~25 over diagonal scalings of 1e+-8).
BALANCE_SWEEPS = 20


def _unit_columns(A: Array, B: Array) -> Array:
    """B with every nonzero column scaled to the norm of A (input units do not change the rank)."""
    norm_a = float(np.linalg.norm(A, 2)) or 1.0
    cols = np.linalg.norm(B, axis=0)
    return np.asarray(B * np.where(cols > 0, norm_a / np.where(cols > 0, cols, 1.0), 1.0))


def _balanced_pair(A: Array, B: Array) -> tuple[Array, Array, Array]:
    """(A_b, B_b, d): A_b = D^-1 A D, B_b = D^-1 B E with D = diag(d) and E diagonal.

    D balances the pair: for every state, the off-diagonal row of A_b together with its row of
    B_b has the norm of its off-diagonal column of A_b (Osborne's balancing of [[A, B], [0, 0]]:
    LAPACK's gebal through scipy.linalg.matrix_balance, then BALANCE_SWEEPS continuous sweeps);
    E scales each nonzero column of B_b to the norm of A_b. The PBH rank is invariant under the
    similarity and the input scaling, and a diagonal change of the state's units is undone
    (where the state's coupling graph is irreducible the balanced pair is unique).
    """
    n, m = B.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = A, B
    with np.errstate(invalid="ignore"):  # scipy casts the (unused) scale vector to int
        _, (scale, _) = scipy.linalg.matrix_balance(aug, permute=False, separate=True)
    d = np.array(scale[:n], dtype=np.float64)
    A_b = A * (d[None, :] / d[:, None])
    B_b = _unit_columns(A_b, B / d[:, None])
    off = ~np.eye(n, dtype=bool)
    for _ in range(BALANCE_SWEEPS):
        for i in range(n):
            r = math.sqrt(float(A_b[i, off[i]] @ A_b[i, off[i]] + B_b[i] @ B_b[i]))
            c = math.sqrt(float(A_b[off[:, i], i] @ A_b[off[:, i], i]))
            if r > 0 and c > 0:
                f = math.sqrt(r / c)
                A_b[:, i] *= f
                A_b[i, :] /= f
                B_b[i] /= f
                d[i] *= f
        B_b = _unit_columns(A_b, B_b)
    return A_b, B_b, d


def check_stabilizable(plant: LinearPlant, *, raise_error: bool = True) -> AssumptionCheck:
    """Assumption 2 by the PBH test: rank [A - s I, B] = n for every eigenvalue s with Re s >= 0.

    The test runs in balanced coordinates (:func:`_balanced_pair`), so a diagonal change of the
    state's units cannot change its answer. Only eigenvalues with Re s >= -RANK_RTOL * scale are
    examined (numerically indistinguishable from Re s >= 0; a Hurwitz A is stabilizable with any
    B). The rank is judged by the smallest singular value of [A_b - s I, B_b] relative to
    ``scale = max(1, ||[A_b, B_b]||)``, against :data:`RANK_RTOL`. The error names the mode that
    cannot be stabilized (its eigenvalue and left eigenvector, in the plant's own coordinates).
    """
    A, B, d = _balanced_pair(plant.A, plant.B)
    n = plant.n
    scale = max(1.0, float(np.linalg.norm(np.hstack([A, B]), 2)))
    eigs = np.linalg.eigvals(A)
    worst = np.inf
    worst_mode: tuple[complex, NDArray[Any]] | None = None
    for s in eigs:
        if s.real < -RANK_RTOL * scale:
            continue
        pencil = np.hstack([A - s * np.eye(n), B.astype(complex)])
        u, sv, _ = np.linalg.svd(pencil)
        smin = float(sv[-1]) / scale if sv.size == n else 0.0
        if smin < worst:
            worst = smin
            left = u[:, -1].conj() / d  # y' D^-1 (A - sI) = 0: the plant's own coordinates
            worst_mode = (complex(s), left / np.linalg.norm(left))
    holds = worst >= RANK_RTOL
    if worst_mode is None:
        detail = "A has no eigenvalue with Re >= 0: (A, B) is stabilizable"
        value = np.inf
    else:
        s, left = worst_mode
        value = worst
        detail = (
            f"eigenvalue {_fmt_vec(np.array([s]))[1:-1]} of A: smallest relative singular value of "
            f"[A - sI, B] is {worst:.3g} (tolerance {RANK_RTOL:g}); left eigenvector {_fmt_vec(left)}"
        )
    check = AssumptionCheck(
        "Assumption 2 (stabilizable, PBH)", holds, float(value), RANK_RTOL, detail
    )
    if raise_error and not holds:
        assert worst_mode is not None
        raise AssumptionError(
            f"(A, B) is not stabilizable (Assumption 2): the mode with eigenvalue "
            f"{_fmt_vec(np.array([worst_mode[0]]))[1:-1]} and left eigenvector "
            f"{_fmt_vec(worst_mode[1])} cannot be moved by u (relative singular value {worst:.2g} "
            f"< {RANK_RTOL:g}); add an input acting on that mode"
        )
    return check


def matching_gain(plant: LinearPlant) -> tuple[Array, float]:
    """Least-squares Kw with B Kw + Bw ~ 0, and the relative residual ||B Kw + Bw|| / ||Bw||.

    Returns the minimum-norm least-squares solution Kw = -B^+ Bw (step 1 of the design procedure,
    matching condition (2) of Theorem 2); the residual is 0 up to rounding when Assumption 3 holds.
    """
    Kw = np.asarray(-np.linalg.lstsq(plant.B, plant.Bw, rcond=None)[0], dtype=np.float64)
    norm_bw = float(np.linalg.norm(plant.Bw, 2))
    residual = float(np.linalg.norm(plant.B @ Kw + plant.Bw, 2)) / norm_bw
    return Kw, residual


def check_matching(plant: LinearPlant, *, raise_error: bool = True) -> AssumptionCheck:
    """Assumption 3, R(Bw) in R(B), by the least-squares residual of B Kw + Bw = 0.

    Also checks that Bw has independent columns: otherwise L Bw is singular for every L and
    -L Bw cannot be Hurwitz (Theorem 1 needs it).
    """
    Bw = plant.Bw
    if float(np.linalg.norm(Bw, 2)) == 0.0:
        raise InputError("Bw is zero: the plant has no disturbance input; give a nonzero Bw")
    sv = np.linalg.svd(Bw, compute_uv=False)
    if sv.size < plant.nw or sv[-1] < RANK_RTOL * sv[0]:
        raise AssumptionError(
            f"the columns of Bw are linearly dependent (relative singular value "
            f"{(sv[-1] / sv[0]) if sv.size == plant.nw else 0.0:.2g}): -L Bw is singular for every "
            f"L, so no observer gain makes it Hurwitz; merge the dependent disturbance channels"
        )
    _, residual = matching_gain(plant)
    holds = residual <= MATCH_RTOL
    detail = (
        f"relative residual ||B Kw + Bw|| / ||Bw|| = {residual:.3g} of the least-squares Kw "
        f"(tolerance {MATCH_RTOL:g})"
    )
    check = AssumptionCheck(
        "Assumption 3 (matching, R(Bw) in R(B))", holds, residual, MATCH_RTOL, detail
    )
    if raise_error and not holds:
        raise AssumptionError(
            f"the disturbance is not matched (Assumption 3 fails): no Kw gives B Kw + Bw = 0, the "
            f"least-squares residual is {residual:.3g} relative to ||Bw|| (tolerance {MATCH_RTOL:g}); "
            f"pass {option('allow_mismatch', True)} for least-squares compensation"
        )
    return check
