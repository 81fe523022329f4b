"""Many instances of one parametrised cvxpy problem solved in a single Clarabel call.

A problem is formulated once in cvxpy with ``Parameter`` data (DPP). Its Clarabel data (A, b, c)
are affine in the parameter values, so the affine map is read once per problem shape off the
parametrised cone program cvxpy compiles (``get_problem_data(...)[0]["param_prob"]``) and
checked against cvxpy's own data at a random parameter value (probing cvxpy at the zero and
unit parameter vectors is the fallback). N instances then become one block-diagonal conic
problem, solved by one Clarabel call; the solution of each block is mapped back to the cvxpy
variables by a linear map read off cvxpy's ``unpack_results`` (a selection of entries,
confirmed at a random point; calibrated column by column otherwise). When the joint solve does not end as ``Solved``, every block is solved on
its own, so each instance gets its own status.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from contextvars import ContextVar
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import clarabel
import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from cvxpy.lin_ops.lin_op import CONSTANT_ID
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import dims_to_solver_cones
from numpy.typing import NDArray

__all__ = ["BatchResult", "BatchSDP", "run_clarabel"]

Array = NDArray[np.float64]

#: Clarabel settings used for every solve (its defaults, written out so reports can show them).
CLARABEL_SETTINGS: dict[str, Any] = {
    "tol_gap_abs": 1e-8,
    "tol_gap_rel": 1e-8,
    "tol_feas": 1e-8,
    "max_iter": 200,
}
#: Overrides for solves whose answer is only a candidate that is verified afterwards and whose
#: optimality matters little (the decay-rate search of mid-size matrices): a looser tolerance
#: saves a third of the iterations; soundness rests on the verification, not on the solver.
SEARCH_SETTINGS: dict[str, Any] = {"tol_gap_abs": 1e-6, "tol_gap_rel": 1e-6, "tol_feas": 1e-6}
#: The settings overrides of the solve in progress (set by :meth:`BatchSDP.solve`).
_OVERRIDES: ContextVar[dict[str, Any] | None] = ContextVar("clarabel_overrides", default=None)


def _cone_rows(cone: Any) -> int | None:
    """Rows of a cone in Clarabel's data (None for a cone type not handled here)."""
    if isinstance(cone, clarabel.PSDTriangleConeT):
        return int(cone.dim) * (int(cone.dim) + 1) // 2
    if isinstance(cone, clarabel.ZeroConeT | clarabel.NonnegativeConeT | clarabel.SecondOrderConeT):
        return int(cone.dim)
    return None


def soc_transform(cones: list[Any]) -> tuple[sp.csc_matrix, list[Any]] | None:
    """T and the new cones that pass every 2 x 2 (and 1 x 1) PSD cone as a second-order
    (nonnegative) cone, or None when there is no such cone or a cone type not handled here.

    [[a, c], [c, d]] >= 0 if and only if (a + d, a - d, 2 c) is in the second-order cone
    (a + d >= ||(a - d, 2 c)||, i.e. a, d >= 0 and a d >= c^2); Clarabel's rows of the PSD cone
    are (a, sqrt(2) c, d), so the rows s of each such cone become T s with T = [[1, 0, 1],
    [1, 0, -1], [0, sqrt(2), 0]] (s = b - A x in K becomes T s = T b - T A x in K'); a 1 x 1 PSD
    cone is a nonnegative one. x is unchanged.
    """
    if not any(isinstance(c, clarabel.PSDTriangleConeT) and c.dim <= 2 for c in cones):
        return None
    rows = [_cone_rows(c) for c in cones]
    if any(r is None for r in rows):
        return None
    starts = np.cumsum([0, *rows[:-1]])
    new: list[Any] = []
    blocks = []
    for cone, r0 in zip(cones, starts, strict=True):
        if isinstance(cone, clarabel.PSDTriangleConeT) and cone.dim == 2:
            new.append(clarabel.SecondOrderConeT(3))
            blocks.append(r0)
        elif isinstance(cone, clarabel.PSDTriangleConeT) and cone.dim == 1:
            new.append(clarabel.NonnegativeConeT(1))
        else:
            new.append(cone)
    m = int(sum(r for r in rows if r is not None))
    r0 = np.asarray(blocks, dtype=np.int64)
    keep = np.ones(m, dtype=bool)
    keep[np.concatenate([r0, r0 + 1, r0 + 2])] = False
    ident = np.flatnonzero(keep)
    one = np.ones(r0.size)
    ti = np.concatenate([ident, r0, r0, r0 + 1, r0 + 1, r0 + 2])
    tj = np.concatenate([ident, r0, r0 + 2, r0, r0 + 2, r0 + 1])
    tv = np.concatenate([np.ones(ident.size), one, one, one, -one, math.sqrt(2.0) * one])
    return sp.csc_matrix((tv, (ti, tj)), shape=(m, m)), new


def small_psd_as_soc(A: sp.csc_matrix, b: Array, cones: list[Any]) -> tuple[Any, Array, list[Any]]:
    """The same conic constraints with every 2 x 2 PSD cone as a second-order cone (exact; see
    :func:`soc_transform`). Clarabel's second-order cones need no eigendecompositions: a stack of
    2 x 2 LMIs solves about 3 times faster. Returned unchanged when there is nothing to pass."""
    tr = soc_transform(cones)
    if tr is None:
        return A, b, cones
    T, new = tr
    return sp.csc_matrix(T @ A), np.asarray(T @ b, dtype=np.float64), new


def run_clarabel(q: Array, A: sp.csc_matrix, b: Array, cones: list[Any]) -> Any:
    """One Clarabel solve of min q'x s.t. b - A x in cones (the single seam to the solver).

    ``CLARABEL_SETTINGS``, with the overrides of the :class:`BatchSDP` solve in progress on top
    (``_OVERRIDES``, e.g. ``SEARCH_SETTINGS``).
    """
    overrides = _OVERRIDES.get()
    options = clarabel.DefaultSettings()
    options.verbose = False
    for key, val in {**CLARABEL_SETTINGS, **(overrides or {})}.items():
        setattr(options, key, val)
    n = A.shape[1]
    try:
        solver = clarabel.DefaultSolver(sp.csc_matrix((n, n)), q, A, b, cones, options)
        return solver.solve()
    except Exception as exc:  # Clarabel raises on malformed or non-finite data
        return SimpleNamespace(
            status=f"SolverException ({exc})", x=np.full(n, np.nan), iterations=0, solve_time=0.0
        )


@dataclass(frozen=True)
class BatchResult:
    """Per-instance statuses, the solved variables (stacked), and Clarabel's iteration counts."""

    status: list[str]
    values: dict[str, Array]
    iterations: int
    solve_time: float

    @property
    def ok(self) -> NDArray[np.bool_]:
        return np.array([s == "Solved" for s in self.status], dtype=bool)


class BatchSDP:
    """A cvxpy problem with Parameters, solvable for a stack of parameter values at once.

    Parameters
    ----------
    problem : cvxpy.Problem
        DPP-compliant, parameters without sign attributes.
    params : sequence of cvxpy.Parameter
        The data, in the order ``solve`` takes them.
    outputs : mapping name -> cvxpy.Variable
        The variables to return.
    soc : bool
        Pass 2 x 2 PSD cones to Clarabel as second-order cones (:func:`soc_transform`: the same
        set, ~3x faster for stacks of 2 x 2 LMIs). Only for problems whose optimum is unique
        (e.g. the decay-rate LMI): where it is not, another solver path may end at another
        optimal point.
    """

    def __init__(
        self,
        problem: cp.Problem,
        params: Sequence[cp.Parameter],
        outputs: dict[str, cp.Variable],
        *,
        soc: bool = False,
    ):
        if not problem.is_dpp():
            raise ValueError("the problem must be DPP")
        self.problem = problem
        self.params = list(params)
        self.outputs = dict(outputs)
        self._sizes = [int(p.size) for p in self.params]
        data, self._chain, self._inverse = self._data_at(np.zeros(sum(self._sizes)))
        self.cones = dims_to_solver_cones(data["dims"])
        self.m, self.nx = data["A"].shape
        if not self._read_tensor(data) or not self._check_map(data):
            self._probe_map(data)
        if soc:
            self._pass_small_psd_as_soc()
        # x -> variables: affine, calibrated through cvxpy's own unpacking
        self._inverse[-1].solver_options = {}
        self._out_off, self._out_map = self._unpack_map()

    def _read_tensor(self, data: dict[str, Any]) -> bool:
        """Read the affine map theta -> (A, b, c) off cvxpy's parametrised cone program.

        ``data["param_prob"]`` holds the Clarabel-formatted tensors: ``A`` (m (nx + 1), p + 1),
        each column the flattened (column-major) [A | b] of one parameter entry (the last one
        the constant), with Clarabel's A the negative of its first nx columns; ``q``
        (nx + 1, p + 1) likewise for c. Returns False when the layout is not the one expected
        (the map is then probed instead).
        """
        pp = data.get("param_prob")
        try:
            id_col = dict(pp.param_id_to_col)  # type: ignore[union-attr]
            T, q = sp.csc_matrix(pp.A), sp.csc_matrix(pp.q)  # type: ignore[union-attr]
            cols = [
                c
                for prm, k in zip(self.params, self._sizes, strict=True)
                for c in range(id_col[prm.id], id_col[prm.id] + k)
            ]
            cols.append(id_col[CONSTANT_ID])
        except (AttributeError, KeyError, TypeError, ValueError):
            return False
        m, nx = self.m, self.nx
        if T.shape[0] != m * (nx + 1) or q.shape[0] != nx + 1 or len(set(cols)) != len(cols):
            return False
        T = sp.coo_matrix(T[:, cols])
        row, col = T.row % m, T.row // m
        in_A = col < nx
        key = row[in_A] * nx + col[in_A]
        uniq, pos = np.unique(key, return_inverse=True)
        self._rows, self._cols = (uniq // nx).astype(np.int64), (uniq % nx).astype(np.int64)
        vals = np.zeros((len(cols), uniq.size))
        np.add.at(vals, (T.col[in_A], pos), -T.data[in_A])
        bs = np.zeros((len(cols), m))
        np.add.at(bs, (T.col[~in_A], row[~in_A]), T.data[~in_A])
        cs = q[:nx, cols].T.toarray()
        self._A0, self._Ak = vals[-1], vals[:-1]
        self._b0, self._bk = bs[-1], bs[:-1]
        self._c0, self._ck = cs[-1], cs[:-1]
        return True

    def _check_map(self, data: dict[str, Any]) -> bool:
        """The map read off the tensor reproduces cvxpy's data at theta = 0 (``data``, from
        ``get_problem_data``) and cvxpy's own application of its tensor at a random theta."""
        p = sum(self._sizes)
        theta = np.random.default_rng(0).uniform(0.5, 2.0, p)
        self._set(theta)
        try:
            c, _, A, b = data["param_prob"].apply_parameters()
        except (AttributeError, KeyError, TypeError, ValueError):
            return False
        self._set(np.zeros(p))
        return self._matches(np.zeros(p), data["A"], data["b"], data["c"]) and self._matches(
            theta, -sp.csc_matrix(A), b, c
        )

    def _matches(self, theta: Array, A_ref: Any, b_ref: Array, c_ref: Array) -> bool:
        A = sp.csc_matrix(
            (self._A0 + theta @ self._Ak, (self._rows, self._cols)), shape=(self.m, self.nx)
        )
        ref = sp.csc_matrix(A_ref)
        if ref.shape != A.shape or np.shape(b_ref) != (self.m,) or np.shape(c_ref) != (self.nx,):
            return False
        tol = 1e-12 * max(1.0, float(abs(ref).max()) if ref.nnz else 1.0)
        return bool(
            (abs(A - ref).max() if (A - ref).nnz else 0.0) <= tol
            and np.abs(self._b0 + theta @ self._bk - b_ref).max(initial=0.0) <= tol
            and np.abs(self._c0 + theta @ self._ck - c_ref).max(initial=0.0) <= tol
        )

    def _pass_small_psd_as_soc(self) -> None:
        """Apply :func:`soc_transform` to the map once, so each solve's data has no 2 x 2 PSD cone."""
        tr = soc_transform(self.cones)
        if tr is None:
            return
        T, self.cones = tr
        p = self._Ak.shape[0]
        vals = np.vstack([self._A0[None], self._Ak])  # (p + 1, nnz)
        big = sp.csc_matrix(
            (
                vals.ravel(),
                (
                    np.tile(self._rows, p + 1),
                    (self._cols[None] + self.nx * np.arange(p + 1)[:, None]).ravel(),
                ),
            ),
            shape=(self.m, self.nx * (p + 1)),
        )
        out = sp.coo_matrix(T @ big)
        key = out.row * self.nx + out.col % self.nx
        uniq, pos = np.unique(key, return_inverse=True)
        new = np.zeros((p + 1, uniq.size))
        np.add.at(new, (out.col // self.nx, pos), out.data)
        self._rows, self._cols = (
            (uniq // self.nx).astype(np.int64),
            (uniq % self.nx).astype(np.int64),
        )
        self._A0, self._Ak = new[0], new[1:]
        self._b0, self._bk = np.asarray(T @ self._b0), np.asarray((T @ self._bk.T).T)

    def _probe_map(self, base: dict[str, Any]) -> None:
        """The map theta -> (A, b, c) by probing cvxpy at theta = 0 and at every unit vector."""
        p = sum(self._sizes)
        datas = [base] + [self._data_at(np.eye(p)[k])[0] for k in range(p)]
        entries: dict[tuple[int, int], int] = {}
        coo = [sp.coo_matrix(d["A"]) for d in datas]
        for M in coo:
            for r, c in zip(M.row.tolist(), M.col.tolist(), strict=True):
                entries.setdefault((r, c), len(entries))
        self._rows = np.array([k[0] for k in entries], dtype=np.int64)
        self._cols = np.array([k[1] for k in entries], dtype=np.int64)
        vals = np.zeros((p + 1, len(entries)))
        for j, M in enumerate(coo):
            idx = [entries[(r, c)] for r, c in zip(M.row.tolist(), M.col.tolist(), strict=True)]
            np.add.at(vals[j], idx, M.data)
        self._A0, self._Ak = vals[0], vals[1:] - vals[0]
        bs = np.array([d["b"] for d in datas])
        cs = np.array([d["c"] for d in datas])
        self._b0, self._bk = bs[0], bs[1:] - bs[0]
        self._c0, self._ck = cs[0], cs[1:] - cs[0]

    def _unpack_map(self) -> tuple[dict[str, Array], dict[str, Any]]:
        """The affine map x -> output variables, as offsets and (sparse) matrices.

        cvxpy's unpacking of a variable is a selection of entries of x (a symmetric matrix
        repeats its triangle): that is tried first, from two unpackings, and confirmed at a
        random x; otherwise the map is calibrated column by column.
        """
        off = self._unpack(np.zeros(self.nx))
        ramp = self._unpack(np.arange(1.0, self.nx + 1.0))
        x = np.random.default_rng(1).uniform(1.0, 2.0, self.nx)
        trial = self._unpack(x)
        maps: dict[str, Any] = {}
        for k, r in ramp.items():
            idx = np.rint(r).astype(np.int64) - 1
            sel = (off[k] == 0) & (r == idx + 1.0) & (idx >= 0) & (idx < self.nx)
            if sel.all() and np.array_equal(trial[k], x[idx]):
                maps[k] = sp.csr_matrix(
                    (np.ones(idx.size), (np.arange(idx.size), idx)), shape=(idx.size, self.nx)
                )
        if len(maps) < len(off):
            cols = [self._unpack(np.eye(self.nx)[j]) for j in range(self.nx)]
            for k in off:
                if k not in maps:
                    maps[k] = np.stack([c[k] - off[k] for c in cols], axis=-1)
        return off, maps

    def _set(self, theta: Array) -> None:
        k = 0
        for prm, size in zip(self.params, self._sizes, strict=True):
            chunk = theta[k : k + size]
            prm.value = float(chunk[0]) if prm.shape == () else chunk.reshape(prm.shape, order="F")
            k += size

    def _data_at(self, theta: Array) -> tuple[dict[str, Any], Any, Any]:
        self._set(theta)
        data, chain, inverse = self.problem.get_problem_data(cp.CLARABEL)
        return data, chain, inverse

    def _unpack(self, x: Array) -> dict[str, Array]:
        sol = SimpleNamespace(
            x=x,
            z=np.zeros(self.m),
            s=np.zeros(self.m),
            status="Solved",
            obj_val=0.0,
            solve_time=0.0,
            iterations=0,
        )
        self.problem.unpack_results(sol, self._chain, self._inverse)
        return {
            k: np.ravel(np.asarray(v.value, dtype=np.float64), order="F")
            for k, v in self.outputs.items()
        }

    def _theta(self, values: Sequence[Any]) -> Array:
        """Stack the instances' parameter values as rows, each flattened column-major."""
        arrays = [np.asarray(v, dtype=np.float64) for v in values]
        N = max(
            (
                a.shape[0]
                for a, prm in zip(arrays, self.params, strict=True)
                if a.ndim > len(prm.shape)
            ),
            default=1,
        )
        rows = []
        for arr, prm in zip(arrays, self.params, strict=True):
            nd = len(prm.shape)
            arr = np.broadcast_to(arr if arr.ndim > nd else arr[None], (N, *prm.shape))
            rows.append(arr.transpose(0, *range(nd, 0, -1)).reshape(N, -1))
        return np.hstack(rows)

    def solve(self, *values: Any, overrides: dict[str, Any] | None = None) -> BatchResult:
        """Solve one instance per row of the stacked parameter values (same order as ``params``).

        Each value has shape (N, *param.shape) or param.shape (shared by all instances);
        ``overrides``: Clarabel settings on top of ``CLARABEL_SETTINGS``.
        """

        theta = self._theta(values)
        N = theta.shape[0]
        Av = self._A0[None, :] + theta @ self._Ak
        bv = self._b0[None, :] + theta @ self._bk
        cv = self._c0[None, :] + theta @ self._ck
        token = _OVERRIDES.set(overrides)
        try:
            X, status, iters, time = self._solve_blocks(Av, bv, cv)
        finally:
            _OVERRIDES.reset(token)
        values_out = {
            k: np.asarray((M @ X.T).T + self._out_off[k]).reshape(
                N, *self.outputs[k].shape, order="F"
            )
            for k, M in self._out_map.items()
        }
        return BatchResult(status, values_out, iters, time)

    def _solve_blocks(self, Av: Array, bv: Array, cv: Array) -> tuple[Array, list[str], int, float]:
        N = Av.shape[0]
        rows = (self._rows[None, :] + self.m * np.arange(N)[:, None]).ravel()
        cols = (self._cols[None, :] + self.nx * np.arange(N)[:, None]).ravel()
        A = sp.csc_matrix((Av.ravel(), (rows, cols)), shape=(self.m * N, self.nx * N))
        sol = run_clarabel(cv.ravel(), A, bv.ravel(), self.cones * N)
        status = str(sol.status)
        if status == "Solved" or N == 1:
            X = np.asarray(sol.x, dtype=np.float64).reshape(N, self.nx)
            return X, [status] * N, int(sol.iterations), float(sol.solve_time)
        X = np.zeros((N, self.nx))
        statuses = []
        iters, time = int(sol.iterations), float(sol.solve_time)
        for i in range(N):
            Xi, st, it, tm = self._solve_blocks(Av[i : i + 1], bv[i : i + 1], cv[i : i + 1])
            X[i] = Xi[0]
            statuses.append(st[0])
            iters += it
            time += tm
        return X, statuses, iters, time
