"""BatchSDP (qfi_opt.sdp) against cvxpy's own data and solves.

The LMI templates of qfi_opt.lmi are built once per process; these tests build their own
BatchSDP objects, so every step of the data map (read off cvxpy's tensor, checked, probed, the
2 x 2 cones passed as second-order cones) and of the unpacking runs in the test. The reference
for each answer is cvxpy itself: its problem data at the same parameter values, its unpacking,
and its own solve through Clarabel (``problem.solve``), none of which goes through qfi_opt.sdp.
"""

from __future__ import annotations

import math

import clarabel
import cvxpy as cp
import numpy as np
import pytest
import scipy.sparse as sp
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import dims_to_solver_cones

from qfi_opt import sdp

#: Two Clarabel solves of the same problem (cvxpy's and the batched one) agree to this
#: (Clarabel's tolerances are 1e-8; the minimisers to ~sqrt of that where the optimum is flat).
SOLVE_RTOL = 1e-6
VALUE_ATOL = 1e-4


def _problem(n: int):
    """min t + w'z s.t. P >= I, P <= t I, F'P + PF - 2 beta P <= -delta I, ||z|| <= 1, z >= -g,
    Y = H: matrix, vector and scalar parameters in A, b and c; a symmetric, a vector, a scalar
    and a non-square variable, and an affine expression of them as an output (not a selection
    of x)."""
    F, beta, delta = cp.Parameter((n, n)), cp.Parameter(), cp.Parameter()
    w, g, H = cp.Parameter(n), cp.Parameter(n), cp.Parameter((n, 2))
    P, t, z = cp.Variable((n, n), symmetric=True), cp.Variable(), cp.Variable(n)
    Y = cp.Variable((n, 2))
    G = F.T @ P + P @ F - 2 * beta * P
    cons = [
        P >> np.eye(n),
        P << t * np.eye(n),
        0.5 * (G + G.T) << -delta * np.eye(n),
        cp.norm(z, 2) <= 1,
        z >= -g,
        Y == H,
    ]
    prob = cp.Problem(cp.Minimize(t + w @ z), cons)
    params = [F, beta, delta, w, g, H]
    outputs = {"P": P, "t": t, "z": z, "Y": Y, "u": 2 * t - z[0] + 1.0}
    return prob, params, outputs


def _instances(n: int, N: int, seed: int = 0):
    """N triangular (non-normal) F, their rates, w, g and H, with delta shared."""
    rng = np.random.default_rng(seed)
    F = np.stack([np.triu(rng.uniform(-3, 3, (n, n)), 1) for _ in range(N)])
    diag = rng.uniform(1.0, 2.0, (N, n))
    F[:, np.arange(n), np.arange(n)] = -diag
    beta = -0.5 * diag.min(axis=1)
    w, g = rng.standard_normal((N, n)), np.full((N, n), 2.0)
    return F, beta, 1e-3, w, g, rng.standard_normal((N, n, 2))


def _reference(prob, params, outputs, values):
    """cvxpy's own solve of one instance (its Clarabel interface)."""
    for prm, v in zip(params, values, strict=True):
        prm.value = v
    prob.solve(solver=cp.CLARABEL)
    return prob.status, prob.value, {k: np.asarray(v.value) for k, v in outputs.items()}


@pytest.mark.parametrize(("n", "soc"), [(2, False), (2, True), (3, False)])
def test_batched_solve_is_cvxpys_solve_of_each_instance(n, soc):
    prob, params, outputs = _problem(n)
    tpl = sdp.BatchSDP(prob, params, outputs, soc=soc)
    assert any(isinstance(c, clarabel.PSDTriangleConeT) and c.dim == 2 for c in tpl.cones) == (
        n == 2 and not soc
    )
    F, beta, delta, w, g, H = _instances(n, 3)
    res = tpl.solve(F, beta, delta, w, g, H)
    assert res.status == ["Solved"] * 3 and res.ok.all()
    assert res.values["P"].shape == (3, n, n) and res.values["z"].shape == (3, n)
    assert res.values["t"].shape == (3,) and res.values["u"].shape == (3,)
    for k in range(3):
        values = (F[k], beta[k], delta, w[k], g[k], H[k])
        status, value, ref = _reference(prob, params, outputs, values)
        assert status == "optimal"
        got = res.values["t"][k] + w[k] @ res.values["z"][k]
        assert got == pytest.approx(value, rel=SOLVE_RTOL)
        # t and z are unique (the objective separates), P need not be: it is feasible
        for key in ("t", "z", "u"):
            np.testing.assert_allclose(res.values[key][k], ref[key], rtol=0, atol=VALUE_ATOL)
        np.testing.assert_allclose(res.values["Y"][k], H[k], rtol=0, atol=1e-7)
        P, Fk = res.values["P"][k], F[k]
        assert np.linalg.eigvalsh(P)[0] >= 1 - 1e-7
        assert np.linalg.eigvalsh(P)[-1] <= res.values["t"][k] + 1e-7
        S = Fk.T @ P + P @ Fk - 2 * beta[k] * P
        assert np.linalg.eigvalsh(S)[-1] <= -delta + 1e-7
        u = 2 * res.values["t"][k] - res.values["z"][k][0] + 1.0
        assert res.values["u"][k] == pytest.approx(u, abs=1e-9)
        np.testing.assert_array_equal(res.values["P"][k], res.values["P"][k].T)


#: Orders of _problem's parameters [F, beta, delta, w, g, H]: as built (the first one in A
#: only), w first (in c) and g first (in b), so that each part of the map has a first entry.
ORDERS = [(0, 1, 2, 3, 4, 5), (3, 5, 0, 1, 2, 4), (4, 3, 5, 2, 1, 0)]


@pytest.mark.parametrize("order", ORDERS)
def test_the_data_map_is_cvxpys_data_at_any_parameter_value(order):
    # the map read off the tensor, and the one probed at the unit vectors, give cvxpy's A, b, c
    # at random parameter values; a wrong map or reference of the wrong shape does not match
    prob, params, outputs = _problem(3)
    params = [params[k] for k in order]
    tpl = sdp.BatchSDP(prob, params, outputs)
    p = sum(tpl._sizes)
    assert p == 9 + 1 + 1 + 3 + 3 + 6
    rng = np.random.default_rng(3)
    maps = {"read": _map_of(tpl)}
    base, _, _ = tpl._data_at(np.zeros(p))
    # the map is read off the tensor (the fast path), not probed
    assert tpl._read_tensor(base) and tpl._check_map(base)
    np.testing.assert_array_equal(tpl._Ak, maps["read"][1])
    tpl._probe_map(base)
    maps["probed"] = _map_of(tpl)
    for _ in range(3):
        theta = rng.standard_normal(p)
        data, _, _ = tpl._data_at(theta)
        for name, (A0, Ak, rows, cols, b0, bk, c0, ck) in maps.items():
            A = sp.csc_matrix((A0 + theta @ Ak, (rows, cols)), shape=(tpl.m, tpl.nx))
            assert abs(A - data["A"]).max() <= 1e-12, name
            np.testing.assert_allclose(b0 + theta @ bk, data["b"], rtol=0, atol=1e-12)
            np.testing.assert_allclose(c0 + theta @ ck, data["c"], rtol=0, atol=1e-12)
        assert tpl._matches(theta, data["A"], data["b"], data["c"])
        assert not tpl._matches(theta, data["A"], data["b"][:-1], data["c"])
        assert not tpl._matches(theta, data["A"], data["b"], data["c"][:-1])
        assert not tpl._matches(theta, data["A"][:-1], data["b"], data["c"])
        for key in ("b", "c"):
            moved = {**data, key: data[key] + 1e-6 * (np.arange(data[key].size) == 0)}
            assert not tpl._matches(theta, moved["A"], moved["b"], moved["c"])
        A = sp.csc_matrix(data["A"], copy=True)
        A.data[0] += 1e-6
        assert not tpl._matches(theta, A, data["b"], data["c"])
    # layouts the reader does not know are refused (the map is then probed)
    assert not tpl._read_tensor({})
    assert not tpl._check_map({**base, "param_prob": None})


def _map_of(tpl: sdp.BatchSDP):
    return tuple(
        np.array(getattr(tpl, a), copy=True)
        for a in ("_A0", "_Ak", "_rows", "_cols", "_b0", "_bk", "_c0", "_ck")
    )


def test_the_soc_map_is_cvxpys_data_with_the_small_cones_passed():
    prob, params, outputs = _problem(2)
    tpl = sdp.BatchSDP(prob, params, outputs, soc=True)
    p = sum(tpl._sizes)
    theta = np.random.default_rng(4).standard_normal(p)
    data, _, _ = tpl._data_at(theta)
    A2, b2, cones2 = sdp.small_psd_as_soc(data["A"], data["b"], dims_to_solver_cones(data["dims"]))
    assert [type(c) for c in cones2] == [type(c) for c in tpl.cones]
    assert [c.dim for c in cones2] == [c.dim for c in tpl.cones]
    A = sp.csc_matrix((tpl._A0 + theta @ tpl._Ak, (tpl._rows, tpl._cols)), shape=(tpl.m, tpl.nx))
    assert abs(A - A2).max() <= 1e-12
    np.testing.assert_allclose(tpl._b0 + theta @ tpl._bk, b2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(tpl._c0 + theta @ tpl._ck, data["c"], rtol=0, atol=1e-12)


def test_unpacking_is_cvxpys_unpacking():
    # the selection maps (P, t, z) and the calibrated one (u, an affine expression) reproduce
    # cvxpy's unpack_results at random x
    prob, params, outputs = _problem(3)
    tpl = sdp.BatchSDP(prob, params, outputs)
    assert all(sp.issparse(tpl._out_map[k]) for k in ("P", "t", "z"))
    assert not sp.issparse(tpl._out_map["u"])
    rng = np.random.default_rng(5)
    for _ in range(3):
        x = rng.standard_normal(tpl.nx)
        ref = tpl._unpack(x)
        for k, M in tpl._out_map.items():
            np.testing.assert_allclose(M @ x + tpl._out_off[k], ref[k], rtol=0, atol=1e-12)
        z = ref["z"]
        assert ref["u"][0] == pytest.approx(2 * ref["t"][0] - z[0] + 1.0, abs=1e-12)


def test_an_unsolved_instance_is_solved_alone_and_keeps_its_status():
    # the joint solve fails on the infeasible middle instance: each is then solved on its own,
    # the others keep cvxpy's optimum, and the iterations and times add up
    prob, params, outputs = _problem(2)
    tpl = sdp.BatchSDP(prob, params, outputs)
    assert any(isinstance(c, clarabel.PSDTriangleConeT) and c.dim == 2 for c in tpl.cones)
    F, beta, delta, w, g, H = _instances(2, 3, seed=1)
    alone = [tpl.solve(F[k], beta[k], delta, w[k], g[k], H[k]) for k in range(3)]
    # all solvable: one joint solve, fewer iterations than the three alone
    joint = tpl.solve(F, beta, delta, w, g, H)
    assert joint.status == ["Solved"] * 3
    assert joint.iterations < sum(a.iterations for a in alone)
    beta[1] = -5.0  # faster than F[1]'s eigenvalues (>= -2): infeasible
    res = tpl.solve(F, beta, delta, w, g, H)
    assert res.status == ["Solved", "PrimalInfeasible", "Solved"]
    assert res.ok.tolist() == [True, False, True]
    alone = [tpl.solve(F[k], beta[k], delta, w[k], g[k], H[k]) for k in range(3)]
    assert [a.status[0] for a in alone] == res.status
    assert res.iterations > sum(a.iterations for a in alone)
    assert res.solve_time > 0 and all(a.solve_time > 0 for a in alone)
    for k in (0, 2):
        _, value, _ = _reference(prob, params, outputs, (F[k], beta[k], delta, w[k], g[k], H[k]))
        got = res.values["t"][k] + w[k] @ res.values["z"][k]
        assert got == pytest.approx(value, rel=SOLVE_RTOL)
        np.testing.assert_allclose(res.values["z"][k], alone[k].values["z"][0], atol=VALUE_ATOL)


def test_overrides_apply_to_their_solve_only():
    prob, params, outputs = _problem(2)
    tpl = sdp.BatchSDP(prob, params, outputs)
    F, beta, delta, w, g, H = _instances(2, 2)
    cut = tpl.solve(F, beta, delta, w, g, H, overrides={"max_iter": 2})
    assert cut.status == ["MaxIterations"] * 2 and cut.iterations <= 3 * 2
    assert tpl.solve(F, beta, delta, w, g, H).status == ["Solved"] * 2
    loose = tpl.solve(F, beta, delta, w, g, H, overrides=sdp.SEARCH_SETTINGS)
    assert loose.status == ["Solved"] * 2


def test_run_clarabel_reports_an_exception_as_a_status(capfd):
    A = sp.csc_matrix(np.array([[1.0, 0.0], [0.0, 1.0]]))
    b = np.array([np.nan, 1.0])
    sol = sdp.run_clarabel(np.ones(2), A, b, [clarabel.NonnegativeConeT(3)])
    assert str(sol.status).startswith("SolverException (")
    assert sol.x.shape == (2,) and np.isnan(sol.x).all() and sol.iterations == 0
    assert sol.solve_time == 0.0
    ok = sdp.run_clarabel(np.ones(2), -A, np.zeros(2), [clarabel.NonnegativeConeT(2)])
    assert str(ok.status) == "Solved"  # min x1 + x2 s.t. x >= 0
    np.testing.assert_allclose(ok.x, 0.0, atol=1e-8)
    assert capfd.readouterr().out == ""  # Clarabel is silent


def test_a_problem_that_is_not_dpp_is_refused():
    p, q, x = cp.Parameter(), cp.Parameter(), cp.Variable()
    prob = cp.Problem(cp.Minimize(x), [p * q * x >= 1])
    with pytest.raises(ValueError, match=r"^the problem must be DPP$"):
        sdp.BatchSDP(prob, [p, q], {"x": x})


def test_cone_rows_and_the_soc_transform():
    psd, nn = clarabel.PSDTriangleConeT, clarabel.NonnegativeConeT
    soc, zero = clarabel.SecondOrderConeT, clarabel.ZeroConeT
    assert sdp._cone_rows(psd(3)) == 6 and sdp._cone_rows(psd(2)) == 3
    assert type(sdp._cone_rows(psd(4))) is int
    assert sdp._cone_rows(zero(4)) == 4 and sdp._cone_rows(nn(2)) == 2
    assert sdp._cone_rows(soc(5)) == 5 and sdp._cone_rows(clarabel.ExponentialConeT()) is None
    # nothing to pass, or a cone type not handled: None (and the data unchanged)
    assert sdp.soc_transform([psd(3), nn(2)]) is None
    assert sdp.soc_transform([psd(2), clarabel.ExponentialConeT()]) is None
    A, b = sp.csc_matrix(np.ones((8, 1))), np.arange(8.0)
    same = sdp.small_psd_as_soc(A, b, [psd(3), nn(2)])
    assert same[0] is A and same[1] is b
    # only 1 x 1 PSD cones: nonnegative ones, the rows unchanged
    tr = sdp.soc_transform([psd(1), nn(2), psd(1)])
    assert tr is not None
    assert [(type(c), int(c.dim)) for c in tr[1]] == [(nn, 1), (nn, 2), (nn, 1)]
    np.testing.assert_array_equal(tr[0].toarray(), np.eye(4))
    cones = [zero(1), psd(2), nn(2), psd(1), soc(3), psd(3), psd(2)]
    tr = sdp.soc_transform(cones)
    assert tr is not None
    T, new = tr
    kinds = [(type(c), int(c.dim)) for c in new]
    assert kinds == [
        (zero, 1), (soc, 3), (nn, 2), (nn, 1), (soc, 3), (psd, 3), (soc, 3)
    ]  # fmt: skip
    m = 1 + 3 + 2 + 1 + 3 + 6 + 3
    assert T.shape == (m, m)
    s = np.random.default_rng(6).standard_normal(m)
    want = s.copy()
    for r0 in (1, m - 3):  # Clarabel's rows (a, sqrt(2) c, d) -> (a + d, a - d, 2 c)
        a, c, d = s[r0], s[r0 + 1] / math.sqrt(2.0), s[r0 + 2]
        want[r0 : r0 + 3] = (a + d, a - d, 2 * c)
    np.testing.assert_allclose(T @ s, want, rtol=0, atol=1e-15)
    A2, b2, cones2 = sdp.small_psd_as_soc(sp.csc_matrix(np.eye(m)), s, cones)
    np.testing.assert_allclose(b2, want, rtol=0, atol=1e-15)
    np.testing.assert_allclose(A2.toarray(), T.toarray(), rtol=0, atol=0)
    assert [(type(c), int(c.dim)) for c in cones2] == kinds


def test_shared_and_per_instance_values_broadcast():
    # a value of the parameter's own shape is shared by every instance; scalars and matrices
    # stacked (N, ...) are per instance; matrices are flattened column-major (F not symmetric)
    prob, params, outputs = _problem(2)
    tpl = sdp.BatchSDP(prob, params, outputs)
    F, beta, delta, w, g, H = _instances(2, 3, seed=2)
    theta = tpl._theta([F, beta, delta, w[0], g, H])
    assert theta.shape == (3, 4 + 1 + 1 + 2 + 2 + 4)
    for k in range(3):
        np.testing.assert_array_equal(theta[k, :4], F[k].ravel(order="F"))
        assert theta[k, 4] == beta[k] and theta[k, 5] == delta
        np.testing.assert_array_equal(theta[k, 6:8], w[0])
        np.testing.assert_array_equal(theta[k, 10:], H[k].ravel(order="F"))
    one = tpl._theta([F[0], beta[0], delta, w[0], g[0], H[0]])
    assert one.shape == (1, 14)
    np.testing.assert_array_equal(one[0], theta[0])
    tpl._set(theta[1])
    np.testing.assert_array_equal(params[0].value, F[1])
    np.testing.assert_array_equal(params[5].value, H[1])
    assert params[1].value == beta[1] and isinstance(params[1].value, float)


class _WrongRead(sdp.BatchSDP):
    """A BatchSDP whose tensor reading goes wrong in one part of the map (after reading)."""

    part = "_Ak"

    def _read_tensor(self, data):
        ok = super()._read_tensor(data)
        if ok:
            wrong = np.array(getattr(self, self.part), copy=True)
            wrong[-1] += 1.0
            setattr(self, self.part, wrong)
        return ok


@pytest.mark.parametrize("part", ["_Ak", "_bk", "_ck", "_A0", "_b0"])
def test_a_wrongly_read_map_is_caught_and_probed(part):
    # the check against cvxpy's data (at zero and at a random value) refuses the wrong map, and
    # the map is then probed: the answers are cvxpy's
    prob, params, outputs = _problem(2)
    params = [params[k] for k in ORDERS[2]] if part in ("_bk", "_b0") else params
    params = [params[k] for k in ORDERS[1]] if part == "_ck" else params
    tpl = type("Wrong", (_WrongRead,), {"part": part})(prob, params, outputs)
    p = sum(tpl._sizes)
    theta = np.random.default_rng(8).standard_normal(p)
    data, _, _ = tpl._data_at(theta)
    assert tpl._matches(theta, data["A"], data["b"], data["c"])
