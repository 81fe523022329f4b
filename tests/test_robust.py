"""Robust certificates over a box of uncertain parameters (qfi_opt.robust).

The truth is computed independently of the robust code: the closed loop of the true car with
the nominal observer (2) and law (3) is assembled here in the plant and observer states (x, p)
from the model's own linearization (numpy, no interval arithmetic), and for the scalar plant
x' = a x + b u + w in closed form. Against it:

* the derivation: F and G1 are that loop in the coordinates z = [x; w_hat - w];
* at the nominal car the certificate is today's (the error bound of eq. (9), the state bound);
* a certified box: at dense samples inside every cell, the spectral abscissa is at most the
  certified beta, and the steady states under a constant w (|w| = w_max) and under a sinusoid
  with |w| <= w_max, |dw/dt| <= alpha stay inside the certified bounds;
* a box with a destabilising car is never certified, and the car it names is unstable;
* a box that is stable at every sample but not provable at depth 0 is "not proven";
* chunks of cells (also in another process) give the results of one run, bit for bit.
"""

from __future__ import annotations

import concurrent.futures
import json
import math
import multiprocessing
import textwrap
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from qfi_opt import InputError, ModelError, Schedule, SymbolicPlant, load_model, schedule
from qfi_opt.output import jsonable
from qfi_opt.robust import (
    BoxCertificate,
    Cell,
    RobustOptions,
    RobustProblem,
    certify_cells,
    check_uncertain,
    closed_loop,
    make_cells,
    robust_problem,
)
from qfi_opt.robust.cells import point_matrices

#: F and G1 against the (x, p) loop assembled here: both are sums of a few products of entries
#: of size ~10^2, so they agree to a few ulps of that.
CLOSED_LOOP_RTOL = 1e-10
#: At the nominal car the robust bounds equal today's up to the deployed-Kw allowance (KW_RTOL
#: times w_max) and the ellipsoid's share s kept inside [1e-6, 1 - 1e-6].
REDUCE_RTOL = 1e-5
#: Samples per coordinate of a cell when its claims are checked.
SAMPLES = 5
#: Time samples of one period of the sinusoidal steady state.
PERIOD_SAMPLES = 64

GRID = np.array([20.0, 25.0, 30.0])
ALPHA = 0.1
W_MAX = 1e-3
BOX = {"m": (1400.0, 1600.0), "kf": (60000.0, 68000.0)}


# --- the independent truth ------------------------------------------------------------------------
def xp_loop(s: Schedule, point: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
    """The true car (parameters ``point``) with the nominal observer (2) and law (3), in the
    states (x, p): (x, p)' = A_xp (x, p) + B_xp w."""
    v = point[s.parameter]
    plant = s.model
    A0, B0, Bw0 = (M[0] for M in plant.linearize_many(**{s.parameter: v}))
    A, B, Bw = (M[0] for M in plant.linearize_many(**point))
    K, Kw, L = s.gains_at(v)
    Ux = K + Kw @ L  # u = K x + Kw (p + L x) = Ux x + Kw p
    Axp = np.block(
        [
            [A + B @ Ux, B @ Kw],
            [-L @ Bw0 @ L - L @ (A0 + B0 @ Ux), -L @ Bw0 - L @ B0 @ Kw],
        ]
    )
    Bxp = np.vstack([Bw, np.zeros((L.shape[0], Bw.shape[1]))])
    return Axp, Bxp


def z_loop(s: Schedule, point: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
    """F and G1 of z = [x; w_hat - w] = T (x, p) - [0; w], T = [[I, 0], [L, I]]:
    F = T A_xp T^-1, G1 = F [0; I] + T B_xp."""
    Axp, Bxp = xp_loop(s, point)
    _, _, L = s.gains_at(point[s.parameter])
    n, nw = L.shape[1], L.shape[0]
    T = np.block([[np.eye(n), np.zeros((n, nw))], [L, np.eye(nw)]])
    F = T @ Axp @ np.linalg.inv(T)
    return F, F[:, n:] + T @ Bxp


def abscissa(M: np.ndarray) -> float:
    return float(np.linalg.eigvals(M).real.max())


def steady_states(F: np.ndarray, G1: np.ndarray, n: int) -> list[tuple[float, float]]:
    """(max ||x||, max ||e||) of the steady states under w = w_max (dw/dt = 0) and under
    w = w_max sin(omega t), omega = alpha / w_max (so |dw/dt| <= alpha): values every admissible
    bound must cover."""
    nz, nw = F.shape[0], G1.shape[1]
    G2 = np.vstack([np.zeros((n, nw)), -np.eye(nw)])
    out = []
    for sign in (1.0, -1.0):
        z = -np.linalg.solve(F, G1 @ np.full(nw, sign * W_MAX))
        out.append((float(np.linalg.norm(z[:n])), float(np.linalg.norm(z[n:]))))
    omega = ALPHA / W_MAX
    # w = W Im(e^{jwt}), dw/dt = W omega Re(e^{jwt}) = W Im(j omega e^{jwt})
    phasor = np.linalg.solve(
        1j * omega * np.eye(nz) - F, (G1 + 1j * omega * G2) @ np.full(nw, W_MAX)
    )
    t = np.linspace(0.0, 2 * np.pi / omega, PERIOD_SAMPLES, endpoint=False)
    Z = np.imag(phasor[None, :] * np.exp(1j * omega * t)[:, None])
    out.append(
        (
            float(np.linalg.norm(Z[:, :n], axis=1).max()),
            float(np.linalg.norm(Z[:, n:], axis=1).max()),
        )
    )
    return out


def cell_points(s: Schedule, c: BoxCertificate) -> list[dict[str, float]]:
    names = s.uncertain.box.names if s.uncertain else ()
    axes = [np.linspace(c.v_lo, c.v_hi, SAMPLES)]
    axes += [np.linspace(a, b, SAMPLES) for a, b in zip(c.lo, c.hi, strict=True)]
    grid = np.array(np.meshgrid(*axes, indexing="ij")).reshape(len(axes), -1).T
    return [dict(zip((s.parameter, *names), map(float, p), strict=True)) for p in grid]


@pytest.fixture(scope="module")
def certified() -> Schedule:
    plant = load_model("four_wheel_steering")
    return schedule(plant, "v", GRID, alpha=ALPHA, uncertain=BOX, w_max=W_MAX, splits={"kf": 2})


def _problem(s: Schedule, box: Any, options: RobustOptions) -> RobustProblem:
    pts = s.points
    return robust_problem(
        s.model, s.parameter, s.grid, (s.K, s.L), (pts.closed_loop.P, pts.observer.P), box, options
    )


# --- the derivation -------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(4))
def test_closed_loop_is_the_plant_and_observer_of_the_true_car(
    certified: Schedule, seed: int
) -> None:
    """F and G1 of the robust module equal T A_xp T^-1 and F [0; I] + T B_xp of the loop
    assembled from eqs. (1)-(3) with the true plant and the nominal observer."""
    rng = np.random.default_rng(seed)
    names = ("m", "kf", "Iz")
    box = check_uncertain(
        certified.model, "v", {"m": (900, 2500), "kf": (2e4, 1e5), "Iz": (4e3, 8e3)}
    )
    prob = _problem(certified, box, RobustOptions())
    pt = rng.uniform([20.0, 900, 2e4, 4e3], [30.0, 2500, 1e5, 8e3])
    F, G1 = point_matrices(prob, pt[None])
    F_ref, G1_ref = z_loop(certified, dict(zip(("v", *names), pt, strict=True)))
    scale = np.abs(F_ref).max()
    np.testing.assert_allclose(F[0], F_ref, rtol=0, atol=CLOSED_LOOP_RTOL * scale)
    np.testing.assert_allclose(G1[0], G1_ref, rtol=0, atol=CLOSED_LOOP_RTOL * scale)
    # and the (x, p) loop has F's eigenvalues (a change of coordinates)
    Axp, _ = xp_loop(certified, dict(zip(("v", *names), pt, strict=True)))
    assert abscissa(Axp) == pytest.approx(abscissa(F[0]), rel=1e-8, abs=1e-10)


def test_nominal_car_reduces_to_todays_certificate(certified: Schedule) -> None:
    """A cell that is one grid point at the nominal car: G1 vanishes (up to the Kw allowance),
    F is the matrix of eq. (15), and the bounds are today's: alpha M / |beta| (eq. (9)) and the
    pointwise state bound."""
    box = certified.uncertain.box
    prob = _problem(certified, box, RobustOptions(alpha=ALPHA, w_max=W_MAX))
    cells = [Cell(float(v), float(v), box.nominal, box.nominal) for v in GRID]
    res = certify_cells(prob, cells)
    for k, r in enumerate(res):
        assert r.status == "certified", r.reason
        assert r.error_bound == pytest.approx(certified.error_bound[k], rel=REDUCE_RTOL)
        assert r.state_bound == pytest.approx(certified.state_bound[k], rel=REDUCE_RTOL)
    F, G1 = point_matrices(prob, np.column_stack([GRID, np.tile(box.nominal, (GRID.size, 1))]))
    for k in range(GRID.size):
        A, B, Bw = certified.A[k], certified.B[k], certified.Bw[k]
        K, Kw, L = certified.K[k], certified.Kw[k], certified.L[k]
        F15 = np.block([[A + B @ K, B @ Kw], [np.zeros((1, 2)), -L @ Bw]])
        np.testing.assert_allclose(F[k], F15, rtol=0, atol=CLOSED_LOOP_RTOL * np.abs(F15).max())
        assert np.abs(G1[k]).max() < 1e-12


# --- a box that certifies -------------------------------------------------------------------------
def test_box_certifies_and_its_claims_hold_at_samples(certified: Schedule) -> None:
    rob = certified.uncertain
    assert rob is not None and rob.certified and certified.certified
    assert len(rob.cells) == (GRID.size - 1) * 2
    n = certified.model.n
    for c in rob.cells:
        assert c.status == "certified" and c.pieces >= 1
        assert c.beta < 0 and math.isfinite(c.state_bound) and math.isfinite(c.error_bound)
        for point in cell_points(certified, c):
            F, G1 = z_loop(certified, point)
            assert abscissa(F) <= c.beta, (point, abscissa(F), c.beta)
            for x_norm, e_norm in steady_states(F, G1, n):
                assert x_norm <= c.state_bound and e_norm <= c.error_bound, point
    assert rob.state_bound == max(c.state_bound for c in rob.cells)


def test_summaries_per_interval_and_per_box(certified: Schedule) -> None:
    rob = certified.uncertain
    assert [(c.v_lo, c.v_hi) for c in rob.intervals] == [(20.0, 25.0), (25.0, 30.0)]
    assert [c.cells for c in rob.intervals] == [2, 2]
    assert [(c.lo[1], c.hi[1]) for c in rob.boxes] == [(60000.0, 64000.0), (64000.0, 68000.0)]
    assert all(b.v_lo == 20.0 and b.v_hi == 30.0 for b in rob.boxes)
    assert rob.intervals[0].state_bound == max(rob.cells[0].state_bound, rob.cells[1].state_bound)
    assert rob.boxes[1].error_bound == max(rob.cells[1].error_bound, rob.cells[3].error_bound)
    data = json.loads(json.dumps(jsonable(rob.as_dict())))
    assert data["certified"] is True and data["nominal"] == {"m": 1500.0, "kf": 64000.0}
    assert len(data["cells"]) == 4 and data["cells"][0]["lo"] == {"m": 1400.0, "kf": 60000.0}
    assert any("w_max" in note for note in data["notes"])


def test_gains_are_designed_at_the_nominal_car() -> None:
    """The schedule with an uncertain box has the gains of the nominal car's own schedule (bit
    for bit), whichever nominal is chosen."""
    plant = load_model("four_wheel_steering")
    s = schedule(plant, "v", GRID, uncertain={"m": (1400, 1700)}, nominal={"m": 1650}, depth=2)
    ref = schedule(plant.with_values(m=1650), "v", GRID, depth=2)
    assert s.model.values["m"] == 1650.0
    assert np.array_equal(s.K, ref.K) and np.array_equal(s.L, ref.L)
    assert [c.as_dict() for c in s.intervals] == [c.as_dict() for c in ref.intervals]
    assert ref.uncertain is None


# --- a box with a destabilising car ---------------------------------------------------------------
def test_light_front_tyres_give_a_counterexample() -> None:
    """kf down to 15000 N/rad: the loop designed for 64000 N/rad is unstable at some speeds."""
    plant = load_model("four_wheel_steering")
    s = schedule(plant, "v", np.array([25.0, 30.0, 35.0]), uncertain={"kf": (15000, 64000)})
    rob = s.uncertain
    assert not rob.certified and not s.certified
    bad = rob.counterexample
    assert bad is not None and bad.status == "counterexample"
    car = dict(zip(("v", "kf"), map(float, bad.car), strict=True))
    assert bad.failed_lo is not None and bad.failed_hi is not None
    assert np.all(bad.failed_lo <= bad.car) and np.all(bad.car <= bad.failed_hi)
    assert bad.v_lo <= car["v"] <= bad.v_hi and 15000 <= car["kf"] <= 64000
    Axp, _ = xp_loop(s, car)  # independently: the plant and observer states
    assert abscissa(Axp) >= 0
    assert abscissa(Axp) == pytest.approx(bad.car_abscissa, rel=1e-6)
    assert "counterexample" in s.why_not() and "kf = " in s.why_not()
    assert rob.intervals[0].status == "counterexample"


def _scalar_abscissa(s: Schedule, a: float, b: float) -> float:
    """Closed form for x' = a x + b u + w under the nominal (b0) design: F is 2 x 2 with
    F = [[a + b K, b Kw], [L (b - b0) K, -L + L (b - b0) Kw]] (dA = 0: a is the scheduling
    parameter), eigenvalues tr / 2 +- sqrt(tr^2 / 4 - det)."""
    K, Kw, L = (float(np.ravel(g)[0]) for g in s.gains_at(a))
    db = b - s.model.values["b"]
    f11, f12 = a + b * K, b * Kw
    f21, f22 = L * db * K, -L + L * db * Kw
    tr, det = f11 + f22, f11 * f22 - f12 * f21
    disc = tr * tr / 4.0 - det
    return tr / 2.0 + math.sqrt(disc) if disc >= 0 else tr / 2.0


def test_scalar_plant_closed_form() -> None:
    """The paper's example 5.1 scheduled on a, with b uncertain: b in [3.5, 4.5] certifies
    (the closed-form abscissa is below the certified beta), b down to 0.2 does not (the car
    named is unstable by the closed form)."""
    plant = load_model("scalar_input")
    grid = np.array([0.9, 1.0, 1.1])
    good = schedule(plant, "a", grid, alpha=1.0, w_max=0.1, uncertain={"b": (3.5, 4.5)})
    assert good.uncertain.certified
    for c in good.uncertain.cells:
        for a in np.linspace(c.v_lo, c.v_hi, 7):
            for b in np.linspace(3.5, 4.5, 7):
                assert _scalar_abscissa(good, float(a), float(b)) <= c.beta
    bad = schedule(plant, "a", grid, uncertain={"b": (0.2, 4.5)})
    cex = bad.uncertain.counterexample
    assert cex is not None
    a, b = map(float, cex.car)
    assert _scalar_abscissa(bad, a, b) >= 0
    assert _scalar_abscissa(bad, a, b) == pytest.approx(cex.car_abscissa, rel=1e-9)


# --- refine: proven pieces bisected further for tighter bounds ---------------------------------
REFINE_GRID = np.array([10.0, 25.0, 40.0])
REFINE_BOX = {"m": (1400.0, 1600.0), "kf": (60000.0, 68000.0)}


def test_refine_never_loosens_a_bound_and_zero_is_the_unrefined_one() -> None:
    """More refinement tightens (here by several times) and never loosens a cell's state or
    error bound; refine=0 bisects no proven piece for its bounds: its pieces are those of the
    stability proof alone (no alpha and w_max: nothing to tighten), each bounded once."""
    plant = load_model("four_wheel_steering")

    def run(**kw: Any) -> Any:
        return schedule(plant, "v", REFINE_GRID, uncertain=REFINE_BOX, depth=4, **kw).uncertain

    coarse, fine = (run(alpha=ALPHA, w_max=W_MAX, refine=r) for r in (0, 2))
    assert coarse.certified and fine.certified
    assert (coarse.options.refine, fine.options.refine) == (0, 2)
    for a, b in zip(coarse.cells, fine.cells, strict=True):
        assert b.state_bound <= a.state_bound and b.error_bound <= a.error_bound
        assert b.pieces >= a.pieces
    assert fine.state_bound < 0.5 * coarse.state_bound
    stability = run()
    assert [c.pieces for c in coarse.cells] == [c.pieces for c in stability.cells]
    assert all(math.isinf(c.state_bound) for c in stability.cells)


# --- a box that cannot be proven ------------------------------------------------------------------
def test_stable_box_without_enough_depth_is_not_proven() -> None:
    """Every sample is stable, so there is no counterexample, but one enclosure of the whole
    cell is too wide (depth 0): "not proven", with the sub-box, and not a counterexample."""
    plant = load_model("four_wheel_steering")
    grid = np.array([25.0, 30.0])
    box = {"kf": (40000.0, 64000.0), "m": (1400.0, 1600.0)}
    s = schedule(plant, "v", grid, uncertain=box, depth=0)
    (cell,) = s.uncertain.cells
    assert cell.status == "not proven" and cell.car is None
    assert np.array_equal(cell.failed_lo, [25.0, 40000.0, 1400.0])
    assert "not proven" in s.why_not() and "0 bisections" in cell.reason
    for point in cell_points(s, cell):
        assert abscissa(z_loop(s, point)[0]) < 0  # stable everywhere sampled


# --- chunks and processes -------------------------------------------------------------------------
def _same(a: Sequence[BoxCertificate], b: Sequence[BoxCertificate]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        for f in fields(BoxCertificate):
            u, w = getattr(x, f.name), getattr(y, f.name)
            if isinstance(u, np.ndarray) or isinstance(w, np.ndarray):
                assert np.array_equal(u, w, equal_nan=True), f.name
            elif isinstance(u, float) and math.isnan(u):
                assert isinstance(w, float) and math.isnan(w), f.name
            else:
                assert u == w, f.name


def test_chunks_give_the_results_of_one_run() -> None:
    """Cells are independent: any split into chunks, and a chunk run in another process (only
    plain data crosses), give the results of one call, bit for bit; counterexample cells too."""
    plant = load_model("four_wheel_steering")
    grid = np.array([25.0, 30.0, 35.0])
    s = schedule(plant, "v", grid, depth=1)
    box = check_uncertain(plant, "v", {"kf": (20000, 64000), "m": (1400, 1600)}, splits={"kf": 3})
    prob = _problem(s, box, RobustOptions(alpha=ALPHA, w_max=W_MAX, depth=3))
    cells = make_cells(grid, box)
    whole = certify_cells(prob, cells)
    assert {r.status for r in whole} >= {"certified", "counterexample"}
    parts = (
        certify_cells(prob, cells[:1])
        + certify_cells(prob, cells[1:4])
        + certify_cells(prob, cells[4:])
    )
    _same(whole, parts)
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=ctx) as pool:
        remote = pool.submit(certify_cells, prob, cells[2:5]).result(timeout=600)
    _same(whole[2:5], remote)


USER_CAR = textwrap.dedent(
    '''
    """A bicycle car with a speed: x' = A(v, c) x + B u + Bw w."""
    from dataclasses import dataclass
    from typing import Any

    import casadi as ca

    from qfi_opt.symbolic import parameter

    NAME = "user_car"
    STATES = ("x1", "x2")
    INPUTS = ("u1", "u2")
    DISTURBANCES = ("w",)
    WEIGHTS = {"Q": [[1.0, 0.0], [0.0, 1.0]], "R": [[1.0, 0.0], [0.0, 1.0]]}


    @dataclass(frozen=True)
    class Parameters:
        v: float = parameter(10.0, "m/s", "speed", lower=0.0)
        c: float = parameter(2.0, "1", "damping", lower=0.0)


    def f(x: Any, u: Any, w: Any, p: Parameters) -> Any:
        return ca.vertcat(-p.c * x[0] + x[1] / p.v + u[0] + w[0], -x[1] + p.c * u[1] + 0.5 * w[0])
    '''
)


def test_model_file_is_rebuilt_from_its_path_and_hash(tmp_path: Path) -> None:
    path = tmp_path / "user_car.py"
    path.write_text(USER_CAR, encoding="utf-8")
    plant = load_model(str(path))
    s = schedule(plant, "v", np.array([8.0, 12.0]), uncertain={"c": (1.5, 2.5)}, depth=4)
    assert s.uncertain.certified
    box = s.uncertain.box
    prob = _problem(s, box, RobustOptions(depth=4))
    assert prob.source == str(path)
    # a worker (a fresh cache) loading a file that changed since refuses it
    path.write_text(USER_CAR.replace("0.5 * w[0]", "0.25 * w[0]"), encoding="utf-8")
    closed_loop._functions.cache_clear()
    with pytest.raises(ModelError, match="has changed since the schedule was made"):
        certify_cells(prob, make_cells(s.grid, box))


# --- bad input ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("uncertain", "extra", "match"),
    [
        ({"mass": (1, 2)}, {}, "has no parameter 'mass'; its parameters are"),
        ({"m": (1600, 1400)}, {}, r"needs LO < HI"),
        ({"m": (1500, 1500)}, {}, r"needs LO < HI"),
        ({"m": (1600, 1800)}, {}, r"the nominal m = 1500 is outside its uncertain range"),
        ({"m": (1400, 1600)}, {"nominal": {"m": 1700}}, r"nominal m = 1700 is outside"),
        ({"v": (10, 20)}, {}, "v is the scheduling parameter"),
        ({"m": (1400, float("inf"))}, {}, "is not finite"),
        ({"m": (float("nan"), 1600)}, {}, "is not finite"),
        ({"m": (-100, 1600)}, {}, r"parameter m = -100 kg \(vehicle mass\) must be > 0"),
        ({"m": "heavy"}, {}, r"must be a pair \(LO, HI\)"),
        ({"m": (1400, 1600)}, {"nominal": {"kf": 1}}, "nominal names 'kf', which is not uncertain"),
        ({"m": (1400, 1600)}, {"splits": {"m": 0}}, "splits of m must be a positive integer"),
        ({"m": (1400, 1600)}, {"w_max": -1.0}, r"w_max \(the bound on \|\|w\|\|\) must be"),
        ({}, {}, r"uncertain must give at least one NAME with its \(LO, HI\)"),
        (
            {"m": (1400, 1600)},
            {"refine": -1},
            r"refine \(bisections of a proven piece to tighten "
            r"its bounds\) must be an integer in \[0, 30\]; got -1",
        ),
        ({"m": (1400, 1600)}, {"refine": 31}, r"must be an integer in \[0, 30\]; got 31"),
        ({"m": (1400, 1600)}, {"refine": 2.5}, "refine must be an integer; got 2.5"),
        ({"m": (1400, 1600)}, {"refine": True}, "refine must be an integer; got a boolean"),
    ],
)
def test_bad_boxes_are_refused_before_any_work(
    uncertain: dict[str, Any], extra: dict[str, Any], match: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    plant = load_model("four_wheel_steering")

    def no_work(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("work started before the input was checked")

    monkeypatch.setattr(SymbolicPlant, "linearize_many", no_work)
    with pytest.raises(InputError, match=match):
        schedule(plant, "v", GRID, uncertain=uncertain, **extra)


def test_options_without_a_box_are_refused() -> None:
    plant = load_model("four_wheel_steering")
    for extra in ({"nominal": {"m": 1500}}, {"w_max": 1.0}, {"splits": {"m": 2}}, {"refine": 2}):
        with pytest.raises(InputError, match=r"needs? uncertain \(a box of uncertain parameters"):
            schedule(plant, "v", GRID, **extra)  # type: ignore[arg-type]


# --- the bounds against the reachable worst case --------------------------------------------------
#: The quadrature of the reachable worst case is shrunk by this much before it is compared with
#: a bound (as in test_soundness).
QUAD_RTOL = 2e-3


def reachable_two_inputs(
    F: np.ndarray, G1: np.ndarray, G2: np.ndarray, C: np.ndarray, w1: float, w2: float
) -> float:
    """A lower bound on sup limsup ||C z|| for z' = F z + G1 d1 + G2 d2, ||d1|| <= w1,
    ||d2|| <= w2 independent: d_i(t) = w_i G_i' y / ||G_i' y|| with y = exp(F'(T - t)) C'c
    drives c'C z(T) to int_0^T (w1 ||G1' y|| + w2 ||G2' y||) ds (scipy expm, trapezoid)."""
    import scipy.integrate
    import scipy.linalg

    T = 40.0 / -abscissa(F)
    s = np.linspace(0.0, T, 3001)
    step = scipy.linalg.expm(F.T * (s[1] - s[0]))
    rng = np.random.default_rng(0)
    p = C.shape[0]
    dirs = [np.eye(p)[i] for i in range(p)] + [
        v / np.linalg.norm(v) for v in rng.normal(size=(16, p))
    ]
    best = 0.0
    for c in dirs:
        y = C.T @ c
        vals = np.empty(s.size)
        for k in range(s.size):
            vals[k] = w1 * np.linalg.norm(G1.T @ y) + w2 * np.linalg.norm(G2.T @ y)
            y = step @ y
        best = max(best, float(scipy.integrate.trapezoid(vals, s)))
    return best * (1.0 - QUAD_RTOL)


@pytest.mark.parametrize("seed", range(5))
def test_every_route_covers_the_reachable_worst_case(seed: int) -> None:
    """Random stable z' = F z + G1 w + G2 dw/dt (n = 2, nw = 1) as a one-point family: each
    route's bounds on ||x|| and ||e|| are at least what independent inputs |w| <= w_max,
    |dw/dt| <= alpha reach (so no route drops a term), and the best is within a factor 3."""
    from qfi_opt.robust.bounds import all_bounds, best_decay, decay_candidates
    from qfi_opt.robust.family import Family
    from qfi_opt.verify import exact

    rng = np.random.default_rng(seed)
    n, nw = 2, 1
    while True:
        F = rng.normal(size=(3, 3))
        F -= (abscissa(F) + rng.uniform(0.5, 2.0)) * np.eye(3)
        if np.linalg.cond(np.linalg.eig(F)[1]) < 30:
            break
    G1 = rng.normal(size=(3, nw))
    G2 = np.vstack([np.zeros((n, nw)), -np.eye(nw)])
    w_max, alpha = rng.uniform(0.2, 2.0), rng.uniform(0.2, 2.0)
    Z = np.hstack([F, G1])[None]
    fam = Family.build(
        exact(Z),
        exact(Z),
        np.zeros((1, 1, 3, 4)),
        np.zeros((1, 1, 3, 4)),
        np.zeros((1, 1)),
        np.ones(1, bool),
        1,
    )
    Ffam = fam.block(slice(None), slice(0, 3))
    decay = best_decay(Ffam, [decay_candidates(F[None]), np.eye(3)[None]])
    b = all_bounds(fam, decay, n, w_max, alpha)
    for rows, bounds, best in ((slice(0, n), b.x, b.state), (slice(n, None), b.e, b.error)):
        C = np.eye(3)[rows]
        truth = reachable_two_inputs(F, G1, G2, C, w_max, alpha)
        for route, value in bounds.items():
            assert value[0] >= truth, (route, value[0], truth)
        assert math.isfinite(best[0]) and best[0] <= 3.0 * truth / (1.0 - QUAD_RTOL)


REDUNDANT_INPUTS = textwrap.dedent(
    '''
    """Two inputs acting through one channel: B = [[1, 1], [1, 1]] (rank 1), matched Bw."""
    from dataclasses import dataclass
    from typing import Any

    import casadi as ca

    from qfi_opt.symbolic import parameter

    STATES = ("x1", "x2")
    INPUTS = ("u1", "u2")
    DISTURBANCES = ("w",)
    WEIGHTS = {"Q": [[1.0, 0.0], [0.0, 1.0]], "R": [[1.0, 0.0], [0.0, 1.0]]}


    @dataclass(frozen=True)
    class Parameters:
        v: float = parameter(1.0, "1", "speed", lower=0.0)
        c: float = parameter(1.0, "1", "gain", lower=0.0)


    def f(x: Any, u: Any, w: Any, p: Parameters) -> Any:
        s = p.c * (u[0] + u[1]) + w[0]
        return ca.vertcat(-p.v * x[0] + s, -2.0 * x[1] + s)
    '''
)


def test_a_rank_deficient_nominal_b_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "redundant.py"
    path.write_text(REDUNDANT_INPUTS, encoding="utf-8")
    plant = load_model(str(path))
    schedule(plant, "v", np.array([1.0, 2.0]), depth=1)  # the nominal schedule is fine
    with pytest.raises(InputError, match=r"need the nominal B of full rank; at v = 1"):
        schedule(plant, "v", np.array([1.0, 2.0]), uncertain={"c": (0.5, 1.5)})
