"""Soundness audit of the robust certificate over a box of cars (qfi_opt.robust).

Each test of the first part builds a case where a matrix, a figure or a claim of the robust code
was false, and checks the truth independently: the closed loop of the true car under the
nominal observer (2) and law (3) built here as a CasADi right-hand side in the plant and
observer states (x, p) and differentiated by CasADi, eigenvalues of sampled cars, and the
steady states of sampled cars under admissible disturbances. The second part guards what was
checked and found sound.

Holes found (each fixed, the test failing before the fix):

* the observer rows of the true closed loop: the error's w term was L D = L (B Kw + Bw), but the
  observer (2) subtracts the nominal L (B0 u + Bw0 w_hat) only, so the term is
  L (dB Kw + dBw); the two differ by L (B0 Kw + Bw0), which is not 0 for the deployed Kw
  (within KW_RTOL of -B0^+ Bw0) nor for a disturbance matched only to MATCH_RTOL;
* a finite, admissible box whose enclosure overflows (Iz down to 1e-320) crashed certify_cells
  with LinAlgError (LAPACK on the overflowed hull) instead of "not proven"; a NaN nominal value
  was refused as "outside its uncertain range" instead of as not finite;
* a counterexample was a float eigenvalue with Re >= 0 and nothing more: m down to 1e-300 named
  a car where F's entries are ~1e304 (now proven by the inertia theorem, or no car is named);
* the box bounds were loose: 0.352 over the README's box (5-60 m/s) against 0.047 for its
  cars one by one (now 0.056: second-order slopes, and proven pieces bisected while their
  bounds are far above their cell's floor);
* the deployed Kw's allowance KW_RTOL was stated in the notes but never checked (a plant with
  cond(B0) = 1e5 was certified); the notes did not say the certificate is for constant speeds;
* certificate.json's regions could say "certified" with a car, or "counterexample" without one,
  and still follow the schema.

Checked and found sound: the failing sub-box contains its car and lies in its cell; random
boxes far from the nominal car keep their claims at samples; a corner car's loop simulated by
cvodes follows the steady state F and G1 predict and stays inside the box's bounds.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import qfi_opt
from qfi_opt import InputError, Schedule, load_model, schedule
from qfi_opt.interval import BoxFunction
from qfi_opt.output import jsonable
from qfi_opt.report.data import _uncertain_data, validate_certificate
from qfi_opt.robust import Cell, RobustOptions, certify_cells, check_uncertain, robust_problem
from qfi_opt.robust.cells import _q_boxes, point_matrices, proven_unstable
from qfi_opt.robust.closed_loop import functions

GRID = np.array([20.0, 25.0, 30.0])
#: F and G1 against CasADi's Jacobian of the (x, p) loop: sums of a few products of entries of
#: size ~10^2 (a few ulps of that).
JAC_RTOL = 1e-11
#: The deployed Kw's offset in the derivation test: far beyond KW_RTOL, so that a term in
#: B0 Kw + Bw0 is seen (the closed loop is an algebraic identity in Kw).
EPS = 1e-3


@pytest.fixture(scope="module")
def nominal() -> Schedule:
    return schedule(load_model("four_wheel_steering"), "v", GRID, depth=1)


def _problem(s: Schedule, uncertain: dict[str, tuple[float, float]], **opts: float):  # type: ignore[no-untyped-def]
    box = check_uncertain(s.model, s.parameter, uncertain)
    pts = s.points
    return robust_problem(
        s.model,
        s.parameter,
        s.grid,
        (s.K, s.L),
        (pts.closed_loop.P, pts.observer.P),
        box,
        RobustOptions(**opts),  # type: ignore[arg-type]
    )


def _xp_jacobian(
    s: Schedule, point: dict[str, float], Kw: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """CasADi's Jacobians of the right-hand side of the true car (the model's own f at
    ``point``) with the observer (2) built on the nominal model and the law (3) with the
    deployed K, L and the given Kw: d(x', p')/d(x, p) and d(x', p')/dw at the origin."""
    model = s.model
    v = point[s.parameter]
    A0, B0, Bw0 = (M[0] for M in model.linearize_many(**{s.parameter: v}))
    K, _, L = s.gains_at(v)
    n, nw = model.n, model.nw
    x, p, w = ca.SX.sym("x", n), ca.SX.sym("p", nw), ca.SX.sym("w", nw)
    w_hat = p + ca.mtimes(ca.DM(L), x)
    u = ca.mtimes(ca.DM(K), x) + ca.mtimes(ca.DM(Kw), w_hat)
    values = model.resolve(**point)
    xdot = model.f(x, u, w, ca.DM(model.parameter_vector(values)))
    pdot = -ca.mtimes(ca.DM(L @ Bw0), w_hat) - ca.mtimes(
        ca.DM(L), ca.mtimes(ca.DM(A0), x) + ca.mtimes(ca.DM(B0), u)
    )
    rhs = ca.vertcat(xdot, pdot)
    zp = ca.vertcat(x, p)
    jac = ca.Function("j", [zp, w], [ca.jacobian(rhs, zp), ca.jacobian(rhs, w)])
    Axp, Bxp = jac(np.zeros(n + nw), np.zeros(nw))
    return np.array(Axp), np.array(Bxp)


# --- holes found ----------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(4))
def test_closed_loop_is_the_jacobian_of_the_simulated_loop(nominal: Schedule, seed: int) -> None:
    """F and G1 of robust/closed_loop.py, at random off-nominal cars and a deployed Kw off its
    exact value, are T A_xp T^-1 and F [0; I] + T B_xp of CasADi's Jacobian of the simulated
    loop (T = [[I, 0], [L, I]], z = [x; w_hat - w] = T (x, p) - [0; w]).

    Before the fix the error row of G1 was L (B Kw + Bw): off by L (B0 Kw + Bw0)."""
    rng = np.random.default_rng(seed)
    names = ("m", "kf", "Iz", "kr")
    ranges = {"m": (900, 2500), "kf": (2e4, 1e5), "Iz": (4e3, 8e3), "kr": (3e4, 8e4)}
    prob = _problem(nominal, ranges)
    fns = functions(prob)
    lay = fns.layout
    lo = np.array([20.0] + [ranges[k][0] for k in names])
    hi = np.array([30.0] + [ranges[k][1] for k in names])
    pt = rng.uniform(lo, hi)
    seg = np.array([int(pt[0] >= 25.0)])
    q, _ = _q_boxes(prob, fns, seg, pt[None], pt[None], exact=True)
    eps = rng.uniform(-EPS, EPS, (lay.m, lay.nw))
    q[0, lay.slice("eps")] = eps.T.ravel()  # column-major, as the layout reads it
    F, G1 = (np.array(o) for o in fns.box.fun(q[0]))
    nz = lay.nz
    F, G1 = F.reshape(nz, nz, order="F"), G1.reshape(nz, lay.nw, order="F")
    point = dict(zip(("v", *names), map(float, pt), strict=True))
    _, Kw0, L = nominal.gains_at(point["v"])
    Kw = Kw0 + eps * np.linalg.norm(Kw0)
    Axp, Bxp = _xp_jacobian(nominal, point, Kw)
    n = lay.n
    T = np.block([[np.eye(n), np.zeros((n, lay.nw))], [L, np.eye(lay.nw)]])
    F_ref = T @ Axp @ np.linalg.inv(T)
    G1_ref = F_ref[:, n:] + T @ Bxp
    tol = JAC_RTOL * np.abs(F_ref).max()
    np.testing.assert_allclose(F, F_ref, rtol=0, atol=tol)
    np.testing.assert_allclose(G1, G1_ref, rtol=0, atol=tol)


def test_a_box_whose_enclosure_overflows_is_not_proven_not_a_crash(nominal: Schedule) -> None:
    """Iz down to 1e-320 (finite, admissible): 1 / Iz overflows, the enclosures are [-inf, inf]
    and huge. Before the fix the elementwise decay check ran LAPACK on them and certify_cells
    raised LinAlgError; now the cell is simply not certified (and no car is named)."""
    prob = _problem(nominal, {"Iz": (1e-320, 6000.0)}, alpha=0.1, w_max=1e-3, depth=2)
    (res,) = certify_cells(prob, [Cell(20.0, 25.0, np.array([1e-320]), np.array([6000.0]))])
    assert not res.verified and res.status == "not proven"
    assert math.isinf(res.state_bound) and math.isinf(res.error_bound)


@pytest.mark.parametrize(
    "box",
    [{"m": (1500.0, 1.7e308)}, {"m": (1e-300, 1e300)}, {"kf": (64000.0, 1e308)}],
)
def test_huge_boxes_are_never_certified(
    nominal: Schedule, box: dict[str, tuple[float, float]]
) -> None:
    """Finite boxes near the end of the float range (midpoints that would overflow as
    (lo + hi) / 2): never certified; a car they name lies inside the box and is unstable."""
    prob = _problem(nominal, box, alpha=0.1, w_max=1e-3, depth=2)
    (name,) = box
    lo, hi = (np.array([x]) for x in box[name])
    (res,) = certify_cells(prob, [Cell(20.0, 25.0, lo, hi)])
    assert not res.verified
    if res.car is not None:
        assert np.all(np.isfinite(res.car))
        assert lo[0] <= res.car[1] <= hi[0] and 20.0 <= res.car[0] <= 25.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"uncertain": {"m": (math.nan, 1800.0)}}, "not finite"),
        ({"uncertain": {"m": (1300.0, math.inf)}}, "not finite"),
        ({"uncertain": {"m": (1300.0, 1800.0)}, "nominal": {"m": math.nan}}, "not finite"),
        ({"uncertain": {"m": (1300.0, 1800.0)}, "w_max": math.inf}, "w_max"),
        ({"uncertain": {"m": (1300.0, 1800.0)}, "w_max": math.nan}, "w_max"),
    ],
)
def test_non_finite_input_is_refused_before_any_work(
    kwargs: dict[str, object], message: str
) -> None:
    """Before the fix a NaN nominal value was refused as 'outside its uncertain range'."""
    with pytest.raises(InputError, match=message):
        schedule(load_model("four_wheel_steering"), "v", GRID, alpha=0.1, **kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("lo", "hi", "v"),
    [([1400.0], [math.inf], (20.0, 25.0)), ([math.nan], [1600.0], (20.0, 25.0)),
     ([1400.0], [1600.0], (20.0, math.inf)), ([1400.0], [1600.0], (math.nan, 25.0))],
)  # fmt: skip
def test_non_finite_cells_are_refused(
    nominal: Schedule, lo: list[float], hi: list[float], v: tuple[float, float]
) -> None:
    prob = _problem(nominal, {"m": (1400.0, 1600.0)})
    with pytest.raises(InputError):
        certify_cells(prob, [Cell(v[0], v[1], np.array(lo), np.array(hi))])


# --- the box bounds: tighter, and never below a sampled car's --------------------------------------
#: The 4WS box of the README (m in [1300, 1800] kg, kf in [51200, 70400] N/rad) on the fastest
#: grid interval of 5:60:56, where its bound was loosest relative to its cars.
WIDE = {"m": (1300.0, 1800.0), "kf": (51200.0, 70400.0)}
FAST = (59.0, 60.0)
#: The box bound may exceed the largest per-car bound of the same proof (a cell of one car) at
#: the cell's corners and centre by at most this factor (it was 5.0 before the box bounds were
#: tightened: 0.2145 against 0.0432).
BOX_OVER_CARS = 1.6
ALPHA, W_MAX = 0.1, 1e-3


@pytest.fixture(scope="module")
def fast() -> Schedule:
    return schedule(load_model("four_wheel_steering"), "v", np.array([58.0, 59.0, 60.0]), depth=1)


def _corner_cars(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    axes = [np.array([a, 0.5 * (a + b), b]) for a, b in zip(lo, hi, strict=True)]
    return np.array(np.meshgrid(*axes, indexing="ij")).reshape(len(axes), -1).T


def _sinusoid_peaks(F: np.ndarray, G1: np.ndarray, n: int) -> tuple[float, float]:
    """Lower bounds of the true limsup ||x|| and ||e|| of one car: the steady states under
    w = a sin(omega t) with a = min(w_max, alpha / omega) (so |w| <= w_max, |dw/dt| <= alpha),
    over a range of omega, and under the constant w = +-w_max."""
    nz, nw = F.shape[0], G1.shape[1]
    G2 = np.vstack([np.zeros((n, nw)), -np.eye(nw)])
    z = np.linalg.solve(F, G1 @ np.full(nw, W_MAX))
    px, pe = float(np.linalg.norm(z[:n])), float(np.linalg.norm(z[n:]))
    t = np.linspace(0.0, 2 * np.pi, 64, endpoint=False)
    for omega in np.geomspace(1e-2, 1e3, 60):
        a = min(W_MAX, ALPHA / omega)
        phasor = np.linalg.solve(
            1j * omega * np.eye(nz) - F, (G1 + 1j * omega * G2) @ np.full(nw, a)
        )
        Z = np.imag(phasor[None, :] * np.exp(1j * t)[:, None])
        px = max(px, float(np.linalg.norm(Z[:, :n], axis=1).max()))
        pe = max(pe, float(np.linalg.norm(Z[:, n:], axis=1).max()))
    return px, pe


def test_box_bound_is_close_to_its_cars_and_above_each(fast: Schedule) -> None:
    """The state bound over the whole box on 59-60 m/s: at most BOX_OVER_CARS times the largest
    bound the same proof gives each car alone (corners and centre, and mid-edges), and never
    below any sampled car's reachable steady state (sinusoids and constants within w_max and
    alpha). Before the box bounds were tightened (a proven piece was bisected only where the
    Lyapunov route alone gave its bound) the ratio was 5.0."""
    prob = _problem(fast, WIDE, alpha=ALPHA, w_max=W_MAX)
    lo = np.array([WIDE["m"][0], WIDE["kf"][0]])
    hi = np.array([WIDE["m"][1], WIDE["kf"][1]])
    (box,) = certify_cells(prob, [Cell(*FAST, lo, hi)])
    assert box.verified
    cars = _corner_cars(np.array([FAST[0], *lo]), np.array([FAST[1], *hi]))
    each = certify_cells(prob, [Cell(c[0], c[0], c[1:], c[1:]) for c in cars])
    assert all(r.verified for r in each)
    per_car = max(r.state_bound for r in each)
    assert box.state_bound <= BOX_OVER_CARS * per_car, (box.state_bound, per_car)
    F, G1 = point_matrices(prob, cars)
    for k, r in enumerate(each):
        px, pe = _sinusoid_peaks(F[k], G1[k], fast.model.n)
        assert px <= r.state_bound and pe <= r.error_bound
        assert px <= box.state_bound and pe <= box.error_bound


@pytest.mark.parametrize("seed", range(3))
def test_second_order_slopes_hold_at_dense_samples(nominal: Schedule, seed: int) -> None:
    """The slopes of the mean-value form, now intersected with their second-order enclosures
    df/dq_j(c) +- sum_k max|d2f/dq_j dq_k| r_k / 2: for samples q of random boxes (speeds,
    four uncertain parameters, the deployed gains' rounding), f(q) lies in
    f(c) + sum_j (q_j - c_j) [J_lo_j, J_hi_j] (the family every proof rests on), and the slopes
    are no wider than the first-order ones."""
    rng = np.random.default_rng(100 + seed)
    names = ("m", "kf", "Iz", "kr")
    ranges = {"m": (900, 2500), "kf": (2e4, 1e5), "Iz": (4e3, 8e3), "kr": (3e4, 8e4)}
    prob = _problem(nominal, ranges)
    fns = functions(prob)
    lay = fns.layout
    first = BoxFunction(fns.box.fun, vary=fns.box.vary)
    full_lo = np.array([20.0] + [ranges[k][0] for k in names])
    full_hi = np.array([25.0] + [ranges[k][1] for k in names])
    a = rng.uniform(full_lo, full_hi)
    b = np.minimum(a + rng.uniform(0.02, 0.3) * (full_hi - full_lo), full_hi)
    qlo, qhi = _q_boxes(prob, fns, np.array([0]), a[None], b[None], exact=False)
    enc, enc1 = fns.box.enclose(qlo, qhi), first.enclose(qlo, qhi)
    assert enc.mean_value[0]
    nv = len(fns.box.vary or ())
    c = 0.5 * (qlo[0] + qhi[0])
    fc = np.concatenate([np.ravel(np.array(o)) for o in fns.box.fun(c)])
    J_lo = np.concatenate([j[0][0] for j in enc.jacobian])  # (nnz, nv)
    J_hi = np.concatenate([j[1][0] for j in enc.jacobian])
    J1_lo = np.concatenate([j[0][0] for j in enc1.jacobian])
    J1_hi = np.concatenate([j[1][0] for j in enc1.jacobian])
    assert np.all(J_hi - J_lo <= J1_hi - J1_lo)
    assert np.any(J_hi - J_lo < 0.9 * (J1_hi - J1_lo))
    for _ in range(200):
        q = qlo[0] + rng.uniform(0, 1, qlo.shape[1]) * (qhi[0] - qlo[0])
        fq = np.concatenate([np.ravel(np.array(o)) for o in fns.box.fun(q)])
        d = (q - c)[:nv]
        lo_sum = np.where(d >= 0, J_lo * d, J_hi * d).sum(axis=1)
        hi_sum = np.where(d >= 0, J_hi * d, J_lo * d).sum(axis=1)
        slack = 1e-12 * (np.abs(fc) + np.abs(J_hi * d).sum(axis=1) + 1.0)
        assert np.all(fq >= fc + lo_sum - slack) and np.all(fq <= fc + hi_sum + slack)
    assert lay.nz == 3


# --- counterexamples: proven, named, and in certificate.json --------------------------------------
def _region_schema() -> dict[str, object]:
    schema = json.loads(Path(qfi_opt.__file__).with_name("certificate.schema.json").read_text())
    return {"$schema": schema["$schema"], "$defs": schema["$defs"], "$ref": "#/$defs/uncertain"}


def test_light_front_tyres_counterexample_is_proven_and_validates() -> None:
    """kf down to 15000 N/rad (split in 4): the failing sub-box and car are named, the car lies
    in the sub-box, the sub-box in its cell, the car is proven unstable (inertia theorem) and
    independently unstable (CasADi's Jacobian of the simulated (x, p) loop); the sub-box of the
    nominal car is certified; certificate.json's section validates, and a region that says
    'certified' with a car, or 'counterexample' without one, does not."""
    plant = load_model("four_wheel_steering")
    s = schedule(plant, "v", np.array([25.0, 30.0, 35.0]), uncertain={"kf": (15000.0, 64000.0)},
                 splits={"kf": 4})  # fmt: skip
    rob = s.uncertain
    assert rob is not None and not rob.certified and not s.certified
    bad = rob.counterexample
    assert bad is not None and bad.car is not None
    assert np.all(bad.failed_lo <= bad.car) and np.all(bad.car <= bad.failed_hi)
    assert bad.v_lo <= bad.failed_lo[0] and bad.failed_hi[0] <= bad.v_hi
    assert bad.lo[0] <= bad.failed_lo[1] and bad.failed_hi[1] <= bad.hi[0]
    prob = _problem(s, {"kf": (15000.0, 64000.0)})
    assert proven_unstable(prob, bad.car[None])[0]
    car = {"v": float(bad.car[0]), "kf": float(bad.car[1])}
    _, Kw, _ = s.gains_at(car["v"])
    Axp, _ = _xp_jacobian(s, car, Kw)
    assert np.linalg.eigvals(Axp).real.max() > 0
    assert "kf = " in rob.why_not() and "proven" in bad.reason
    assert rob.boxes[-1].verified  # kf in [51750, 64000]: certified at every speed
    data = jsonable(_uncertain_data(rob, s.model))
    validate_certificate(data, _region_schema())
    broken = json.loads(json.dumps(data))
    broken["cells"][-1]["car"] = broken["cells"][0]["car"] or {"v": 25.0, "kf": 2e4}
    with pytest.raises(InputError, match="schema"):
        validate_certificate(broken, _region_schema())
    broken = json.loads(json.dumps(data))
    first_bad = next(c for c in broken["cells"] if c["status"] == "counterexample")
    first_bad["car"] = None
    with pytest.raises(InputError, match="schema"):
        validate_certificate(broken, _region_schema())


def test_a_float_eigenvalue_alone_names_no_car(nominal: Schedule) -> None:
    """m down to 1e-300 kg: F's entries reach ~1e304, where a float eigenvalue says nothing.
    Before the fix the cell was a 'counterexample' naming the car m = 1e-300 on the strength of
    np.linalg.eigvals alone; the inertia theorem proves no such car, so it is 'not proven'."""
    prob = _problem(nominal, {"m": (1e-300, 1500.0)}, depth=3)
    (res,) = certify_cells(prob, [Cell(20.0, 25.0, np.array([1e-300]), np.array([1500.0]))])
    assert res.status == "not proven" and res.car is None


# --- the certificate's assumptions ----------------------------------------------------------------
ILL_CONDITIONED = '''
"""x' = -c x1 + x2 / v + u1 + w, x2' = -x2 + c u2 + w / 2: B = diag(1, c), cond(B) = 1 / c."""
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
    v: float = parameter(10.0, "m/s", "speed", lower=0.0)
    c: float = parameter(2.0, "1", "input gain", lower=0.0)


def f(x: Any, u: Any, w: Any, p: Parameters) -> Any:
    return ca.vertcat(-p.c * x[0] + x[1] / p.v + u[0] + w[0], -x[1] + p.c * u[1] + 0.5 * w[0])
'''


def test_the_kw_allowance_is_checked_not_assumed(tmp_path: Path) -> None:
    """KW_RTOL, the allowance for the deployed float Kw = -pinv(B0) Bw0, was stated in the notes
    but never checked: with cond(B0) = 1e5 the float pinv's error (~cond(B0) u) can exceed it,
    and the box was certified all the same. Now the certificate says which cond(B0) it found
    and is not certified where the allowance does not cover it."""
    path = tmp_path / "ill_conditioned.py"
    path.write_text(ILL_CONDITIONED, encoding="utf-8")
    grid = np.array([8.0, 12.0])
    good = schedule(load_model(str(path)), "v", grid, uncertain={"c": (1.5, 2.5)}, depth=4)
    assert good.uncertain is not None and good.uncertain.certified
    note = next(n for n in good.uncertain.notes if "KW_RTOL" in n)
    assert "cond(B0) <= 2" in note and "is within" in note
    bad = schedule(
        load_model(str(path), c=1e-5), "v", grid, uncertain={"c": (0.9e-5, 1.1e-5)}, depth=4
    )
    rob = bad.uncertain
    assert rob is not None and not rob.certified and not bad.certified
    assert all(c.verified for c in rob.cells)  # the cells alone would certify
    assert "NOT within KW_RTOL" in rob.why_not() and "1e+05" in rob.why_not()
    assert rob.as_dict()["certified"] is False


def test_notes_state_what_the_bounds_need(nominal: Schedule) -> None:
    """The notes name w_max and alpha when the bounds are given, say 'stability only' when not,
    and say the certificate is for constant speeds and cars."""
    s = schedule(load_model("four_wheel_steering"), "v", GRID[:2], alpha=ALPHA, w_max=W_MAX,
                 uncertain={"m": (1450.0, 1550.0)}, depth=1)  # fmt: skip
    assert s.uncertain is not None
    notes = " ".join(s.uncertain.notes)
    assert f"w_max = {W_MAX:g}" in notes and f"alpha = {ALPHA:g}" in notes
    assert "constant in time" in notes
    s = schedule(load_model("four_wheel_steering"), "v", GRID[:2], alpha=ALPHA,
                 uncertain={"m": (1450.0, 1550.0)}, depth=1)  # fmt: skip
    assert s.uncertain is not None and "stability only" in " ".join(s.uncertain.notes)
    assert math.isinf(s.uncertain.state_bound)


@pytest.mark.parametrize("seed", range(4))
def test_random_boxes_claims_hold_at_samples(nominal: Schedule, seed: int) -> None:
    """Random boxes of mass and front stiffness (2-10 % half-widths about random cars, mostly far
    from the nominal one), certified: the cell's beta is above the spectral abscissa and its
    bounds above the steady states of every car sampled in it (4 x 4 x 4 samples)."""
    rng = np.random.default_rng(200 + seed)
    c = rng.uniform([1000.0, 15000.0], [2200.0, 90000.0])
    h = c * rng.uniform(0.02, 0.1, 2)
    a, b = c - h, c + h
    wide = {"m": (1000.0, 2400.0), "kf": (15000.0, 1e5)}  # the names; the cell is the box
    prob = _problem(nominal, wide, alpha=ALPHA, w_max=W_MAX, depth=4, refine=2)
    (res,) = certify_cells(prob, [Cell(20.0, 25.0, a, b)])
    assert res.verified, res.reason
    axes = [np.linspace(20.0, 25.0, 4), np.linspace(a[0], b[0], 4), np.linspace(a[1], b[1], 4)]
    cars = np.array(np.meshgrid(*axes, indexing="ij")).reshape(3, -1).T
    F, G1 = point_matrices(prob, cars)
    for k in range(len(cars)):
        assert np.linalg.eigvals(F[k]).real.max() <= res.beta
        px, pe = _sinusoid_peaks(F[k], G1[k], nominal.model.n)
        assert px <= res.state_bound and pe <= res.error_bound


def test_simulated_loop_of_a_corner_car_stays_inside_the_box_bounds(nominal: Schedule) -> None:
    """The true car at a corner of a certified box, its nominal observer and law, simulated by
    CasADi's cvodes from rest under w = w_max sin(omega t) (|dw/dt| <= alpha): after the
    transient ||x(t)|| and ||w_hat - w|| follow the steady state predicted from F and G1 (the
    derivation in the time domain) and stay inside the box's proven bounds."""
    a, b = np.array([1700.0, 60000.0]), np.array([1800.0, 66000.0])
    prob = _problem(nominal, {"m": (1000.0, 2400.0), "kf": (15000.0, 1e5)},
                    alpha=ALPHA, w_max=W_MAX, depth=4, refine=2)  # fmt: skip
    (res,) = certify_cells(prob, [Cell(20.0, 25.0, a, b)])
    assert res.verified
    car = {"v": 25.0, "m": 1800.0, "kf": 60000.0}
    model, n, nw = nominal.model, nominal.model.n, nominal.model.nw
    omega = ALPHA / W_MAX
    A0, B0, Bw0 = (M[0] for M in model.linearize_many(v=car["v"]))
    K, Kw, L = nominal.gains_at(car["v"])
    x, p, t = ca.SX.sym("x", n), ca.SX.sym("p", nw), ca.SX.sym("t")
    w = W_MAX * ca.sin(omega * t) * ca.DM.ones(nw)
    w_hat = p + ca.mtimes(ca.DM(L), x)
    u = ca.mtimes(ca.DM(K), x) + ca.mtimes(ca.DM(Kw), w_hat)
    xdot = model.f(x, u, w, ca.DM(model.parameter_vector(model.resolve(**car))))
    pdot = -ca.mtimes(ca.DM(L @ Bw0), w_hat) - ca.mtimes(
        ca.DM(L), ca.mtimes(ca.DM(A0), x) + ca.mtimes(ca.DM(B0), u)
    )
    T_end, N = 60.0, 400
    times = np.linspace(T_end - 2 * np.pi / omega, T_end, N)
    dae = {"x": ca.vertcat(x, p), "t": t, "ode": ca.vertcat(xdot, pdot)}
    sim = ca.integrator(
        "loop",
        "cvodes",
        dae,
        0.0,
        list(times),
        {"abstol": 1e-13, "reltol": 1e-9, "max_num_steps": 10**6},
    )
    Z = np.array(sim(x0=np.zeros(n + nw))["xf"]).T
    X = Z[:, :n]
    E = Z[:, n:] + X @ L.T - (W_MAX * np.sin(omega * times))[:, None]
    F, G1 = point_matrices(prob, np.array([[car["v"], car["m"], car["kf"]]]))
    G2 = np.vstack([np.zeros((n, nw)), -np.eye(nw)])
    phasor = np.linalg.solve(
        1j * omega * np.eye(n + nw) - F[0], (G1[0] + 1j * omega * G2) @ np.full(nw, W_MAX)
    )
    pred = np.imag(phasor[None, :] * np.exp(1j * omega * times)[:, None])
    scale = np.abs(pred).max()
    np.testing.assert_allclose(np.hstack([X, E]), pred, rtol=0, atol=1e-5 * scale)
    assert np.linalg.norm(X, axis=1).max() <= res.state_bound
    assert np.linalg.norm(E, axis=1).max() <= res.error_bound
