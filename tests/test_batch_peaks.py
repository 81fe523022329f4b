"""The compiled time loop of simulate_batch (qfi_opt.scan) and its bounded-memory path
(keep="peaks", qfi_opt.peaks), for the 4WS vehicle of the paper's sec. 5.2.

References: the numpy recursion of the same exact discretisation (qfi_opt.scan.scan_numpy), the
trajectories of keep="all" (the peaks are their maxima), Trajectory.check (the envelope ratios),
scipy's solve_ivp (DOP853, rtol 1e-12) of the closed loop z' = Acl z + Bcl w built from the
model's A, B, Bw and the schedule's gains, and the per-speed parse of the crosswind (sec. 5.2:
w = F_w / (m v)). The no-compiler fallback runs in a subprocess with QFI_OPT_NO_CC=1 and with no
compiler on PATH.
"""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import scipy.integrate

from qfi_opt import BatchPeaks, InputError, load_model, schedule, simulate_batch
from qfi_opt import peaks as peaks_mod
from qfi_opt import scan as scan_mod
from qfi_opt.disturbances import parse_disturbance

GRID = np.linspace(5.0, 60.0, 12)
SPEC = "crosswind:vw=10,gust=2,t0=1"
T_FINAL, DT = 5.0, 0.01
X0 = np.array([0.01, -0.02])
#: compiled loop against the numpy recursion (the same arithmetic in another order), relative
#: to the signal's largest entry
SAME_RTOL = 1e-12
#: e = w_hat - w cancels: relative to max |w_hat| rather than max |e|
E_RTOL = 1e-11
#: against solve_ivp (the issue's target)
IVP_RTOL = 1e-6


@pytest.fixture(scope="module")
def sched():
    return schedule(load_model("four_wheel_steering"), "v", GRID, alpha=0.1)


def _run(sched, v, **kw):
    args = {"v": v, "x0": X0, "w": SPEC, "t_final": T_FINAL, "dt": DT, **kw}
    return simulate_batch(sched, **args)


def _rel(a: np.ndarray, ref: np.ndarray) -> float:
    return float(np.abs(a - ref).max() / np.abs(ref).max())


@pytest.fixture
def numpy_loop(monkeypatch):
    """The numpy recursion in this process (QFI_OPT_NO_CC, the loaded libraries forgotten)."""
    monkeypatch.setenv("QFI_OPT_NO_CC", "1")
    monkeypatch.setattr(scan_mod, "_LIBS", {})
    yield
    scan_mod._LIBS.clear()


@pytest.mark.parametrize(("n", "nw", "m"), [(2, 1, 2), (3, 2, 1), (1, 1, 1)])
def test_compiled_scan_equals_the_numpy_recursion(n, nw, m):
    assert scan_mod.backend(n, nw, m) == "c"  # the system cc is there (CI installs gcc)
    rng = np.random.default_rng([n, nw, m])
    N, T, nz = 5, 40, n + nw
    Phi = rng.normal(size=(N, nz, nz)) * 0.9 / nz  # a stable recursion
    Gam = rng.normal(size=(N, nz, 4 * nw)) * 1e-2
    L, K, Kw = (rng.normal(size=s) for s in ((N, nw, n), (N, m, n), (N, m, nw)))
    W, D = rng.normal(size=(N, T, nw)), rng.normal(size=(N, T, nw))
    z0 = rng.normal(size=(N, nz))
    for compensate in (True, False):
        args = (Phi, Gam, L, K, Kw, W, D, z0, 0.01, compensate)
        c = scan_mod.scan(*args, norms=True)
        ref = scan_mod.scan_numpy(*args, norms=True)
        for name in ("x", "w_hat", "e", "u", "x_norm", "e_norm"):
            assert _rel(getattr(c, name), getattr(ref, name)) <= SAME_RTOL, name
        only = scan_mod.scan(*args, signals=False, norms=True)
        assert only.x is None and only.u is None
        np.testing.assert_array_equal(only.x_norm, c.x_norm)


def _reference(sched, v: float, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, e by solve_ivp of z' = Acl z + Bcl w(t), piecewise between the gust's kinks."""
    A, B, Bw = sched.model.linearize_many(v=np.array([v]))
    K, Kw, L = (G[0] for G in sched.gains_at(np.array([v])))
    A, B, Bw = A[0], B[0], Bw[0]
    dist = parse_disturbance(SPEC, sched.plant_at(v))

    def rhs(t, z):
        x, p = z[:2], z[2:]
        w_hat = p + L @ x
        u = K @ x + Kw @ w_hat
        w = np.asarray(dist(t), dtype=np.float64)
        return np.concatenate([A @ x + B @ u + Bw @ w, -L @ Bw @ w_hat - L @ (A @ x + B @ u)])

    t = np.linspace(0.0, T_FINAL, round(T_FINAL / DT) + 1)
    Z = np.empty((t.size, 3))
    Z[0] = z = np.concatenate([x0, -L @ x0])
    for a, b in itertools.pairwise([0.0, 1.0, 3.0, T_FINAL]):
        sel = (t > a) & (t <= b)
        sol = scipy.integrate.solve_ivp(
            rhs, (a, b), z, method="DOP853", rtol=1e-12, atol=1e-22, t_eval=t[sel]
        )
        assert sol.success, sol.message
        Z[sel], z = sol.y.T, sol.y[:, -1]
    x = Z[:, :2]
    e = Z[:, 2:] + x @ L.T - np.asarray(dist(t), dtype=np.float64)
    return x, e, t


@pytest.mark.parametrize("x0", [X0, np.zeros(2)], ids=["x0", "wind only"])
def test_compiled_and_numpy_loops_against_solve_ivp(sched, numpy_loop, x0, request):
    v = np.array([5.0, 23.7, 60.0])
    ref = [_reference(sched, float(vk), x0) for vk in v]
    slow = _run(sched, v, x0=x0)  # numpy: QFI_OPT_NO_CC is set by the fixture
    os.environ.pop("QFI_OPT_NO_CC")
    scan_mod._LIBS.clear()
    fast = _run(sched, v, x0=x0)
    assert scan_mod.backend() == "c"
    for k in range(v.size):
        x, e, _ = ref[k]
        for tr in (fast, slow):
            assert _rel(tr.x[k], x) <= IVP_RTOL
            assert _rel(tr.e[k], e) <= IVP_RTOL
    assert _rel(fast.x, slow.x) <= SAME_RTOL
    assert _rel(fast.u, slow.u) <= SAME_RTOL
    assert float(np.abs(fast.e - slow.e).max()) <= E_RTOL * float(np.abs(fast.w_hat).max())
    np.testing.assert_array_equal(fast.w, slow.w)


def test_peaks_are_the_maxima_of_the_trajectories(sched, monkeypatch):
    v = np.concatenate([GRID[[0, 3, 11]], [7.7, 33.3, 59.9], GRID[[5, 6]]])
    full = _run(sched, v)
    monkeypatch.setattr(peaks_mod, "CHUNK_BYTES", 1)  # one speed a chunk: 8 chunks
    pk = _run(sched, v, keep="peaks")
    assert isinstance(pk, BatchPeaks) and pk.chunk == 1 and pk.backend == "c"
    np.testing.assert_allclose(pk.peak_x, np.linalg.norm(full.x, axis=2).max(axis=1), rtol=1e-14)
    np.testing.assert_allclose(pk.peak_e, np.linalg.norm(full.e, axis=2).max(axis=1), rtol=1e-14)
    on_grid = np.isin(v, GRID)
    for k in range(v.size):
        if not on_grid[k]:  # no pointwise certificate between grid points
            assert np.isnan([pk.error_ratio[k], pk.state_envelope_ratio[k]]).all()
            continue
        cert = sched.certificate_at(int(np.flatnonzero(GRID == v[k])[0]), 0.1)
        chk = full.at(k, sched).check(cert)
        assert pk.error_ratio[k] == pytest.approx(chk.error_ratio, rel=1e-12)
        assert pk.state_envelope_ratio[k] == pytest.approx(chk.state_envelope_ratio, rel=1e-12)
        assert 0.0 < pk.error_ratio[k] <= 1.0 and 0.0 < pk.state_envelope_ratio[k] <= 1.0
    assert pk.alpha == 0.1 and pk.samples == full.t.size
    np.testing.assert_array_equal(pk.alpha_disturbance, [d.alpha for d in full.disturbances])
    monkeypatch.undo()
    one_chunk = _run(sched, v, keep="peaks")
    assert one_chunk.chunk >= v.size
    np.testing.assert_array_equal(one_chunk.peak_x, pk.peak_x)


def test_peaks_of_the_integrator_path(sched):
    v = np.array([GRID[2], 31.0])
    exact = _run(sched, v, keep="peaks")
    integ = _run(sched, v, keep="peaks", method="integrator")
    assert integ.backend == "integrator"
    np.testing.assert_allclose(integ.peak_x, exact.peak_x, rtol=IVP_RTOL)
    np.testing.assert_allclose(integ.peak_e, exact.peak_e, rtol=IVP_RTOL)
    assert integ.error_ratio[0] == pytest.approx(exact.error_ratio[0], rel=IVP_RTOL)


def test_keep_all_refuses_what_does_not_fit_and_peaks_do_not(sched):
    N, dt, tf = 20_000, 1e-3, 1e4  # 10^7 samples a speed
    with pytest.raises(InputError, match=r"keep='all' would need about [0-9.e+]+ GiB") as exc:
        simulate_batch(sched, v=np.linspace(5, 60, N), x0=X0, w=SPEC, t_final=tf, dt=dt)
    need = float(str(exc.value).split("about ")[1].split(" GiB")[0])
    returned = 8.0 * N * (round(tf / dt) + 1) * (2 + 3 + 2) / 2**30  # x, w, w_hat, e, u
    assert need >= returned
    assert "keep='peaks'" in str(exc.value) and f"{N} speeds x" in str(exc.value)
    with pytest.raises(InputError, match="keep must be 'all' or 'peaks'"):
        _run(sched, [30.0], keep="max")


@pytest.mark.parametrize("keep", ["all", "peaks"])
def test_one_speed_and_two_samples(sched, keep, numpy_loop):
    args = {"v": [GRID[4]], "x0": X0, "w": SPEC, "t_final": DT, "dt": DT, "keep": keep}
    slow = simulate_batch(sched, **args)
    os.environ.pop("QFI_OPT_NO_CC")
    scan_mod._LIBS.clear()
    fast = simulate_batch(sched, **args)
    if keep == "all":
        assert fast.x.shape == (1, 2, 2)
        np.testing.assert_array_equal(fast.x[0, 0], X0)
        assert _rel(fast.x, slow.x) <= SAME_RTOL
    else:
        assert fast.peak_x.shape == (1,) and fast.samples == 2
        assert fast.peak_x[0] >= np.linalg.norm(X0)
        np.testing.assert_allclose(fast.peak_x, slow.peak_x, rtol=SAME_RTOL)
        # e is rounding noise (~1e-17) at t = 0 and dt: an absolute floor far below any bound
        np.testing.assert_allclose(fast.peak_e, slow.peak_e, rtol=E_RTOL, atol=1e-15)
        assert fast.backend == "c" and slow.backend.startswith("numpy")


def test_crosswind_built_at_each_speed(sched):
    v = np.array([5.0, 12.3, 47.9, 60.0])
    dists = _run(sched, v).disturbances
    for k, vk in enumerate(v):
        ref = parse_disturbance(SPEC, sched.plant_at(float(vk)))  # F_w / (m v), sec. 5.2
        np.testing.assert_allclose(dists[k].amplitude, ref.amplitude, rtol=1e-15)
        assert dists[k].describe() == ref.describe() and dists[k].alpha == pytest.approx(
            ref.alpha, rel=1e-15
        )


_CHILD = textwrap.dedent(
    """
    import json, numpy as np
    from qfi_opt import load_model, schedule, simulate_batch, scan
    s = schedule(load_model("four_wheel_steering"), "v", np.linspace(5, 60, 12), alpha=0.1)
    args = dict(v=[5.0, 23.7], x0=[0.01, -0.02], w="crosswind:vw=10,gust=2,t0=1",
                t_final=5.0, dt=0.01)
    tr = simulate_batch(s, **args)
    pk = simulate_batch(s, **args, keep="peaks")
    print(json.dumps({"backend": scan.backend(), "x": tr.x.tolist(), "peak_e": pk.peak_e.tolist(),
                      "peaks_backend": pk.backend}))
    """
)


def _child(env: dict[str, str]) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", _CHILD], capture_output=True, text=True, env=env, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_without_a_compiler_the_numpy_loop_gives_the_same_results(sched, tmp_path):
    base = {k: val for k, val in os.environ.items() if k not in ("CC", "QFI_OPT_NO_CC")}
    cache = tmp_path / "cache"
    compiled = _child({**base, "QFI_OPT_CACHE": str(cache)})
    assert compiled["backend"] == "c" and compiled["peaks_backend"] == "c"
    assert list(cache.glob("scan-2-1-2-*.so"))  # built into the given cache folder
    disabled = _child({**base, "QFI_OPT_CACHE": str(cache), "QFI_OPT_NO_CC": "1"})
    no_path = tmp_path / "empty"
    no_path.mkdir()
    no_cc = _child({**base, "QFI_OPT_CACHE": str(tmp_path / "other"), "PATH": str(no_path)})
    x = np.array(compiled["x"])
    for run in (disabled, no_cc):
        assert run["backend"].startswith("numpy: no C compiler")
        assert run["peaks_backend"].startswith("numpy")
        assert _rel(np.array(run["x"]), x) <= SAME_RTOL
        np.testing.assert_allclose(run["peak_e"], compiled["peak_e"], rtol=E_RTOL)
    assert not (tmp_path / "other").exists()  # nothing is built without a compiler


def test_report_simulates_a_large_grid_chunk_by_chunk(tmp_path, monkeypatch):
    """The report's simulated check of a grid above CHUNKED_SAMPLES (here forced: every grid
    speed its own chunk) equals the one of the whole batch, figure runs included."""
    import qfi_opt
    from qfi_opt.report import run as run_mod

    grid = np.linspace(5.0, 60.0, 3)
    opts = {"alpha": 0.1, "t_final": 1.0}
    whole = qfi_opt.report("four_wheel_steering", grid, out=tmp_path / "whole", **opts)
    monkeypatch.setattr(run_mod, "CHUNKED_SAMPLES", 0)
    monkeypatch.setattr(peaks_mod, "CHUNK_BYTES", 1)
    chunked = qfi_opt.report("four_wheel_steering", grid, out=tmp_path / "chunked", **opts)
    assert chunked.data["simulation"] == whole.data["simulation"]
    assert chunked.verdict == whole.verdict and chunked.ok == whole.ok
    for name in ("envelope.png", "responses.png"):
        assert (tmp_path / "chunked" / "figures" / name).stat().st_size > 0


def test_chunks_are_the_batch_in_pieces(sched, monkeypatch):
    from qfi_opt import simulate_chunks

    v = np.array([5.0, 7.7, 30.0, 59.9, 60.0])
    full = _run(sched, v)
    monkeypatch.setattr(peaks_mod, "CHUNK_BYTES", 1)
    args = {"v": v, "x0": X0, "w": SPEC, "t_final": T_FINAL, "dt": DT}
    pieces = list(simulate_chunks(sched, **args))
    assert [a for a, _ in pieces] == list(range(v.size))  # one speed a chunk
    for name in ("x", "w", "w_hat", "e", "u"):
        got = np.concatenate([getattr(tr, name) for _, tr in pieces])
        np.testing.assert_array_equal(got, getattr(full, name))
    with pytest.raises(InputError, match="does not take speed"):  # before the first chunk
        simulate_chunks(sched, **{**args, "w": "crosswind:speed=3"})
