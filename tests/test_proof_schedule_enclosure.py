"""The enclosures of the closed loop between grid points (schedule/enclosure.py), step by step.

Each operation of the between-grid-point proof is checked against its exact specification in
rational arithmetic (every float is a dyadic rational), with inputs where the enclosure is
tight, so that a shrunk radius, a dropped rounding factor or a flipped sign fails:

* ``_widen``: center + slope [-r, r] contains the exact hull (also for exact zeros);
* ``_gain_enclosure``: the interpolated gain at the centre and its slope contain the exact ones;
* ``_closed_loop_enclosure``: the blocks [[A + B K, B Kw], [L' dv/dt, -L Bw]] contain the exact
  hull with B Kw = -Bw + r, |r_ij| <= MATCH_RTOL ||Bw|| and |dv/dt| <= rate;
* ``_enclose``: over narrow pieces of the 4WS vehicle (paper sec. 5.2, eqs. (24), (26)) with
  gains whose observer rows -L(v) Bw(v) grow steeply, the enclosures contain the exact loop at
  the piece's ends, and across a jump of B(v) inside a piece (natural extension) too.
"""

from __future__ import annotations

import importlib
from fractions import Fraction
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from _exact import add, frac, matmul, neg
from _models import fws_exact, two_state_model

from qfi_opt import load_model
from qfi_opt.plant import MATCH_RTOL
from qfi_opt.schedule import _enclose, _PlantIntervals
from qfi_opt.verify import Enclosure

enc_module = importlib.import_module("qfi_opt.schedule.enclosure")
core = importlib.import_module("qfi_opt.schedule.core")


def _random_entries(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Random floats of mixed magnitudes and signs, about a quarter of them exact zeros."""
    x = rng.normal(size=shape) * 10.0 ** rng.integers(-3, 4, size=shape)
    x[rng.random(size=shape) < 0.25] = 0.0
    return x


def _covers(mid: float, rad: float, x: Fraction) -> bool:
    return Fraction(mid) - Fraction(rad) <= x <= Fraction(mid) + Fraction(rad)


def _deployed(G: np.ndarray, grid: np.ndarray, v: float) -> np.ndarray:
    """The gain deployed at v, by the schedule's own interpolation (Schedule.gains_at)."""
    _, i, s = core._locate(grid, "v", v)
    return core._interpolate(G, i, s)[0]


# --- _widen and _gain_enclosure ---------------------------------------------------------------
def test_widen_contains_the_exact_mean_value_hull():
    rng = np.random.default_rng(20)
    shape = (40, 3, 2)
    c = Enclosure(_random_entries(rng, shape), np.abs(_random_entries(rng, shape)) * 1e-3)
    s = Enclosure(_random_entries(rng, shape), np.abs(_random_entries(rng, shape)) * 1e-2)
    r = 10.0 ** rng.uniform(-8, 0, size=shape[0])
    r[:5] = 0.0
    out = enc_module._widen(c, s, r)
    assert np.array_equal(out.mid, c.mid)
    for k, i, j in np.ndindex(*shape):
        reach = Fraction(c.rad[k, i, j]) + (
            abs(Fraction(s.mid[k, i, j])) + Fraction(s.rad[k, i, j])
        ) * Fraction(r[k])
        for x in (Fraction(c.mid[k, i, j]) - reach, Fraction(c.mid[k, i, j]) + reach):
            assert _covers(out.mid[k, i, j], out.rad[k, i, j], x), (k, i, j)


def test_gain_enclosure_contains_the_exact_gain_and_slope():
    rng = np.random.default_rng(21)
    N = 30
    G0, G1 = _random_entries(rng, (N, 2, 3)), _random_entries(rng, (N, 2, 3))
    G1[:, 0, 0] = G0[:, 0, 0] = 0.0  # an entry that is 0 on the whole interval
    G1[:, 1, 1] = G0[:, 1, 1]  # and one that is constant
    v0 = rng.uniform(1.0, 50.0, size=N)
    v1 = v0 + rng.uniform(0.1, 10.0, size=N)
    a, b = v0 + (v1 - v0) * rng.uniform(0, 0.5, size=N), v0 + (v1 - v0) * rng.uniform(0.5, 1, N)
    Gc, dG, _ = enc_module._gain_enclosure(G0, G1, a, b, v0, v1)
    c = 0.5 * (a + b)
    for k in range(N):
        h = Fraction(v1[k]) - Fraction(v0[k])
        s = (Fraction(c[k]) - Fraction(v0[k])) / h
        deployed = G0[k] + ((c[k] - v0[k]) / (v1[k] - v0[k])) * (G1[k] - G0[k])
        for i, j in np.ndindex(2, 3):
            g0, g1 = Fraction(G0[k, i, j]), Fraction(G1[k, i, j])
            assert _covers(Gc.mid[k, i, j], Gc.rad[k, i, j], g0 + s * (g1 - g0)), (k, i, j)
            assert _covers(Gc.mid[k, i, j], Gc.rad[k, i, j], Fraction(deployed[i, j]))
            assert _covers(dG.mid[k, i, j], dG.rad[k, i, j], (g1 - g0) / h), (k, i, j)
    # and no needless width: the slope's radius is its rounding, 0 where the gain is constant
    assert np.all(dG.rad <= 2.0**-48 * np.abs(dG.mid) + 1e-290)


# --- _closed_loop_enclosure --------------------------------------------------------------------
def _pieces(rng: np.random.Generator, K: int, n: int) -> enc_module._Pieces:
    def enc(shape, rel):
        mid = _random_entries(rng, shape)
        return Enclosure(mid, np.abs(mid) * rel * rng.random(size=shape))

    Bw = enc((K, n, 1), 1e-3)
    Bw.mid[:, 0, 0] = rng.uniform(10.0, 1000.0, size=K)  # ||Bw|| well away from 1
    Bw.rad[: K // 2] = 0.0  # point matrices: the matching allowance alone
    lo = rng.uniform(0.0, 1.0, size=K)
    return enc_module._Pieces(
        np.zeros(K, dtype=np.intp),
        lo,
        lo + 0.1,
        enc((K, n, n), 1e-3),
        enc((K, 1, 1), 1e-3),
        Bw,
        Enclosure(_random_entries(rng, (K, 1, n)), np.abs(rng.normal(size=(K, 1, n)))),
    )


def test_closed_loop_enclosure_contains_every_block_exactly():
    rng = np.random.default_rng(22)
    n, K = 3, 24
    p = _pieces(rng, K, n)
    for rate in (0.0, 0.37, 3.0, 250.0):
        E = enc_module._closed_loop_enclosure(p, rate)
        assert np.array_equal(E.mid[:, :n, :n], p.AK.mid)
        assert np.array_equal(E.rad[:, :n, :n], p.AK.rad)
        assert np.array_equal(E.mid[:, n:, n:], p.F.mid)
        assert np.array_equal(E.rad[:, n:, n:], p.F.rad)
        for k in range(K):
            # B Kw = -Bw + r, |r_ij| <= MATCH_RTOL ||Bw||_2 for every Bw of the enclosure; one
            # column, so ||Bw||_2 <= ||(|mid| + rad)||_2, attained at a corner
            corner = sum(
                (abs(Fraction(p.Bw.mid[k, i, 0])) + Fraction(p.Bw.rad[k, i, 0])) ** 2
                for i in range(n)
            )
            for i in range(n):
                assert E.mid[k, i, n] == -p.Bw.mid[k, i, 0]
                room = (Fraction(E.rad[k, i, n]) - Fraction(p.Bw.rad[k, i, 0])) / Fraction(
                    MATCH_RTOL
                )
                assert room >= 0 and room * room >= corner, (k, i)
                assert room * room <= (1 + Fraction(1, 1000)) * corner + 1  # no needless width
            # L'(v) dv/dt with |dv/dt| <= rate, L' in dL
            for j in range(n):
                reach = Fraction(rate) * (
                    abs(Fraction(p.dL.mid[k, 0, j])) + Fraction(p.dL.rad[k, 0, j])
                )
                assert E.mid[k, n, j] == 0.0
                assert Fraction(E.rad[k, n, j]) >= reach, (rate, k, j)
                assert Fraction(E.rad[k, n, j]) <= (1 + Fraction(1, 1000)) * reach


# --- _enclose over pieces of the 4WS vehicle -------------------------------------------------------
def _contains(E: Enclosure, k: int, X: list) -> bool:
    return all(
        _covers(E.mid[k, i, j], E.rad[k, i, j], X[i][j])
        for i in range(len(X))
        for j in range(len(X[0]))
    )


def _ends(lo: float, hi: float) -> list[float]:
    return [lo, hi, float(np.nextafter(lo, hi)), float(np.nextafter(hi, lo)), 0.5 * (lo + hi)]


def test_observer_rows_grow_steeply_within_narrow_pieces():
    # -L(v) Bw(v) with L and Bw both increasing in v (L' Bw and L Bw' of one sign): over a
    # narrow piece the enclosure is tight at its ends, and the slope's both terms are needed
    fws = load_model("four_wheel_steering")
    pi = _PlantIntervals.build(fws, "v")
    grid = np.array([10.0, 12.0, 15.0])
    K = np.array([[[-1.0, 0.5], [0.3, -2.0]], [[-3.0, 1.5], [0.1, -1.0]], [[-2.0, 0.0], [0, -4]]])
    L = np.array([[[0.2, 1.0]], [[0.9, 3.0]], [[1.5, 8.0]]])
    sched = SimpleNamespace(grid=grid, K=K, L=L)
    rng = np.random.default_rng(23)
    seg = np.array([0, 0, 0, 1, 1, 1])
    lo = grid[seg] + rng.uniform(0.0, 1.5, size=seg.size)
    hi = lo + 10.0 ** rng.uniform(-3, -1, size=seg.size)
    p = _enclose(pi, sched, seg, lo, hi)
    for k in range(seg.size):
        for v in _ends(lo[k], hi[k]):
            A, B, Bw = fws_exact(v)
            Lv = frac(_deployed(L, grid, v))
            assert _contains(p.F, k, neg(matmul(Lv, Bw))), ("-L Bw", lo[k], hi[k], v)
            AK = add(A, matmul(B, frac(_deployed(K, grid, v))))
            assert _contains(p.AK, k, AK), ("A + B K", lo[k], hi[k], v)
            assert _contains(p.Bw, k, Bw)


@pytest.fixture(scope="module")
def jump_model(tmp_path_factory: pytest.TempPathFactory):
    """Two states, B(v) = [0; 1 + 2 (v > 0.5)] (a jump at v = 0.5), Bw(v) = [v (1 - v); 1]."""
    return two_state_model(
        Path(tmp_path_factory.mktemp("jump")),
        "jump",
        "x[1] + v * (1.0 - v) * w[0]",
        "-x[0] - x[1] + (1.0 + 2.0 * (v > 0.5)) * u[0] + w[0]",
        1,
    )


def test_a_jump_inside_a_piece_is_enclosed_on_both_sides(jump_model):
    # the mean-value form is wrong across the jump (CasADi's derivative of v > 0.5 is 0): the
    # natural extension must hold A + B(v) K(v) on both sides, with the deployed gains
    pi = _PlantIntervals.build(jump_model, "v")
    grid = np.array([0.0, 0.45, 1.0])
    K = np.array([[[-2.0, -3.0]], [[-1.0, -4.0]], [[-5.0, -0.5]]])
    L = np.array([[[0.5, 1.0]], [[1.0, 2.0]], [[0.2, 3.0]]])
    sched = SimpleNamespace(grid=grid, K=K, L=L)
    seg = np.array([1, 1, 1, 1, 0])
    lo = np.array([0.45, 0.49, 0.5 - 1e-9, 0.5, 0.1])
    hi = np.array([1.0, 0.52, 0.5 + 1e-9, 0.6, 0.2])
    p = _enclose(pi, sched, seg, lo, hi)
    A = [[Fraction(0), Fraction(1)], [Fraction(-1), Fraction(-1)]]
    for k in range(seg.size):
        vs = [*_ends(lo[k], hi[k])]
        if lo[k] < 0.5 < hi[k]:
            vs += [0.5, float(np.nextafter(0.5, 1.0))]
        for v in vs:
            B = [[Fraction(0)], [Fraction(3 if v > 0.5 else 1)]]
            Bw = [[Fraction(v) * (1 - Fraction(v))], [Fraction(1)]]
            AK = add(A, matmul(B, frac(_deployed(K, grid, v))))
            assert _contains(p.AK, k, AK), ("A + B K", lo[k], hi[k], v)
            assert _contains(p.F, k, neg(matmul(frac(_deployed(L, grid, v)), Bw)))
            assert _contains(p.Bw, k, Bw)


def test_the_mean_value_form_is_kept_away_from_the_jump(jump_model):
    # a piece that holds no jump keeps the mean-value form (no needless loss to the natural
    # extension): on [0.30, 0.31] v (1 - v) has slope in [0.38, 0.40], so the mean-value
    # radius is 0.40 * 0.005 = 0.002, the natural extension's [0.30 * 0.69, 0.31 * 0.70] ~0.005
    pi = _PlantIntervals.build(jump_model, "v")
    grid = np.array([0.0, 0.45, 1.0])
    K = np.array([[[-2.0, -3.0]], [[-1.0, -4.0]], [[-5.0, -0.5]]])
    L = np.array([[[0.5, 1.0]], [[1.0, 2.0]], [[0.2, 3.0]]])
    sched = SimpleNamespace(grid=grid, K=K, L=L)
    lo, hi = np.array([0.30, 0.7]), np.array([0.31, 0.71])
    p = _enclose(pi, sched, np.array([0, 1]), lo, hi)
    for k in range(2):
        slope = max(abs(1 - 2 * lo[k]), abs(1 - 2 * hi[k]))
        assert p.Bw.rad[k, 0, 0] <= 1.01 * slope * 0.5 * (hi[k] - lo[k]), k


def test_widen_in_the_worst_case_of_its_roundings():
    # (c.rad + (|s.mid| + s.rad) r) (1 + 4u) takes four roundings to nearest; inputs where the
    # first three each lose nearly their most (the last loses 0.4 ulp): the factor must cover
    # them (1 + 2u does not)
    u = Fraction(1, 2**53)
    a, b = 1.0 + 2.0**-52 * 12345, 2.0**-53 * (1 - 2.0**-10)  # a + b rounds down by ~u
    t = float.fromhex("0x1.333b29b760ffap+0")  # (a + b) r rounds down by ~0.83u
    S = a + b
    P = S * t
    cr = float(np.spacing(P)) * 0.5 * (1 - 2.0**-10)  # cr + P rounds down by ~0.83u
    losses = [
        (Fraction(a) + Fraction(b) - Fraction(S)) / Fraction(S),
        (Fraction(S) * Fraction(t) - Fraction(P)) / Fraction(P),
        Fraction(cr) / Fraction(P),
    ]
    assert all(x > u * Fraction(8, 10) for x in losses) and cr + P == P
    one = np.ones((1, 1, 1))
    out = enc_module._widen(
        Enclosure(0 * one, cr * one), Enclosure(a * one, b * one), np.array([t])
    )
    reach = Fraction(cr) + (Fraction(a) + Fraction(b)) * Fraction(t)
    assert Fraction(out.rad[0, 0, 0]) >= reach
