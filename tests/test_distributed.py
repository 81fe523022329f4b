"""Scale-out on a real Dask LocalCluster (2 worker processes; no mocks): the results with a
cluster equal those without one to the last bit; streaming of the cells to Parquet."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

import qfi_opt
from qfi_opt import distributed
from qfi_opt.disturbances import Constant
from qfi_opt.errors import InputError
from qfi_opt.robust import make_cells

dd = pytest.importorskip("dask.distributed")
pq = pytest.importorskip("pyarrow.parquet")

MODEL = "four_wheel_steering"
GRID = np.linspace(10.0, 40.0, 3)
#: A small box, cut in two up front: 2 intervals x 2 sub-boxes = 4 cells.
UNCERTAIN = {"m": (1400.0, 1600.0)}
SPLITS = {"m": 2}
#: Few bisections keep the cells cheap; the proofs are the same code at any depth.
DEPTH = 2


@pytest.fixture(scope="module")
def client():
    with (
        dd.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        ) as lc,
        dd.Client(lc) as c,
    ):
        yield c


@pytest.fixture(scope="module")
def model():
    return qfi_opt.load_model(MODEL)


def _robust(model, **kw):
    return qfi_opt.schedule(
        model, "v", GRID, alpha=0.1, uncertain=UNCERTAIN, w_max=1e-3, splits=SPLITS,
        depth=DEPTH, **kw,
    )  # fmt: skip


@pytest.fixture(scope="module")
def robust_here(model):
    return _robust(model)


def _bits(x):
    """A canonical form to the last bit: floats by their hex form (nan, -0.0 told apart), arrays
    by dtype, shape and bytes, dataclasses and containers element by element."""
    if isinstance(x, float):
        return x.hex()
    if isinstance(x, np.ndarray):
        return (x.dtype.str, x.shape, np.ascontiguousarray(x).tobytes())
    if dataclasses.is_dataclass(x):
        return (type(x).__name__, *(_bits(getattr(x, f.name)) for f in dataclasses.fields(x)))
    if isinstance(x, list | tuple):
        return tuple(_bits(y) for y in x)
    if isinstance(x, dict):
        return tuple((k, _bits(v)) for k, v in sorted(x.items()))
    return x


def _same(a, b) -> bool:
    """Equal to the last bit."""
    return _bits(a) == _bits(b)


def _schedule_arrays(s) -> dict[str, np.ndarray]:
    return {k: getattr(s, k) for k in ("K", "Kw", "L", "M", "beta", "error_gain", "state_gain")}


def test_schedule_on_a_cluster_equals_in_process(model, client):
    here = qfi_opt.schedule(model, "v", GRID, alpha=0.1)
    there = qfi_opt.schedule(model, "v", GRID, alpha=0.1, client=client)
    for key, arr in _schedule_arrays(here).items():
        np.testing.assert_array_equal(getattr(there, key), arr, err_msg=key)
    assert [c.as_dict() for c in there.intervals] == [c.as_dict() for c in here.intervals]


#: Five speeds in chunks of two: runs {0, 1}, {2, 3}, {4}, so grid intervals 1 and 3 have their
#: ends in two chunks.
PLAIN_GRID = np.linspace(10.0, 40.0, 5)
PLAIN_CHUNK = 2


def _plain(model, **kw):
    return qfi_opt.schedule(model, "v", PLAIN_GRID, alpha=0.1, **kw)


@pytest.fixture(scope="module")
def plain_chunked(model):
    return _plain(model, chunk=PLAIN_CHUNK)


def _schedule_bits(s):
    """Every field of a schedule to the last bit, apart from its model (the same object)."""
    return tuple(_bits(getattr(s, f.name)) for f in dataclasses.fields(s) if f.name != "model")


def test_plain_schedule_in_chunks_on_a_cluster_equals_in_process(model, client, plain_chunked):
    """Without uncertain cars, chunk cuts the grid into runs of speeds, each designed and
    certified as its own joint problem on a worker (both workers used): every gain, figure and
    interval and the time-varying certificate equal those of the same chunks in this process."""
    with dd.get_task_stream(client) as ts:
        there = _plain(model, client=client, chunk=PLAIN_CHUNK)
    tasks = [t for t in ts.data if "points_span" in t["key"]]
    assert len(tasks) == 3 and len({t["worker"] for t in tasks}) == 2
    assert _schedule_bits(there) == _schedule_bits(plain_chunked)
    # a constant observer gain (one L for the whole grid, designed from every chunk's K)
    here = _plain(model, chunk=PLAIN_CHUNK, observer="constant")
    there = _plain(model, client=client, chunk=PLAIN_CHUNK, observer="constant")
    assert _schedule_bits(there) == _schedule_bits(here)
    assert (here.L == here.L[0]).all() and here.certified


def test_plain_schedule_in_chunks_is_the_whole_grid_one_to_rounding(model, plain_chunked):
    """The chunks' LMIs are solved apart, so the figures move in their last bits only; both
    schedules are certified at every grid point, between them and for a time-varying speed.
    Each chunk is the joint problem of its own speeds: chunk {2, 3} is the schedule over those
    two speeds alone, to the last bit."""
    whole = _plain(model)
    for s in (whole, plain_chunked):
        assert s.certified and s.verified.all() and s.time_varying is not None
        assert s.time_varying.verified
    for key, arr in _schedule_arrays(whole).items():
        np.testing.assert_allclose(getattr(plain_chunked, key), arr, rtol=1e-6, err_msg=key)
    for a, b in zip(whole.intervals, plain_chunked.intervals, strict=True):
        assert (a.lo, a.hi, a.verified, a.matching) == (b.lo, b.hi, b.verified, b.matching)
        np.testing.assert_allclose([b.error_gain, b.state_gain], [a.error_gain, a.state_gain],
                                   rtol=1e-6)  # fmt: skip
    alone = qfi_opt.schedule(model, "v", PLAIN_GRID[2:4], alpha=0.1)
    for key, arr in _schedule_arrays(alone).items():
        np.testing.assert_array_equal(getattr(plain_chunked, key)[2:4], arr, err_msg=key)


def _rows(x, a: int, b: int):
    """Per-point results (arrays, tuples, dataclasses of them) at points a..b-1."""
    if isinstance(x, np.ndarray | tuple):
        return x[a:b]
    return dataclasses.replace(x, **{f.name: _rows(getattr(x, f.name), a, b)
                                     for f in dataclasses.fields(x)})  # fmt: skip


def test_an_interval_across_a_chunk_boundary_is_proven_with_both_ends(model, plain_chunked):
    """Grid interval 1 has its left end in chunk {0, 1} and its right end in chunk {2, 3}: it is
    proven on the client from both ends' gains and Lyapunov matrices (its certificate is the one
    of that two-point grid with those two designs), the deployed gains in it interpolate the two
    chunks' gains, and at every sampled speed in it the deployed loops decay at least as fast
    as certified (spectral abscissa <= the certified beta)."""
    from qfi_opt.schedule import _PlantIntervals
    from qfi_opt.schedule.core import _Draft
    from qfi_opt.schedule.intervals import _certify_intervals

    s = plain_chunked
    cert = s.intervals[1]
    assert (cert.lo, cert.hi) == (PLAIN_GRID[1], PLAIN_GRID[2]) and cert.verified
    two = _Draft(PLAIN_GRID[1:3], s.K[1:3], s.L[1:3], _rows(s.points, 1, 3), "scheduled",
                 model.n, model.nw)  # fmt: skip
    alone, _ = _certify_intervals(_PlantIntervals.build(model, "v"), two, 8)
    assert {**alone[0].as_dict(), "matching": cert.matching} == cert.as_dict()
    mid = 0.5 * (PLAIN_GRID[1] + PLAIN_GRID[2])
    K, _, L = s.gains_at(mid)
    np.testing.assert_allclose(K, 0.5 * (s.K[1] + s.K[2]), rtol=1e-12)
    np.testing.assert_allclose(L, 0.5 * (s.L[1] + s.L[2]), rtol=1e-12)
    for v in np.linspace(cert.lo, cert.hi, 9):
        K, _, L = s.gains_at(v)
        p = s.plant_at(v)
        assert np.linalg.eigvals(p.A + p.B @ K).real.max() <= cert.beta0
        assert np.linalg.eigvals(-L @ p.Bw).real.max() <= cert.beta


def test_uncertain_schedule_on_a_cluster_equals_in_process(model, client, robust_here):
    """Every cell, interval and sub-box summary is the same to the last bit, with one cell per
    chunk on two workers (so the cells really are spread)."""
    with dd.get_task_stream(client) as ts:
        there = _robust(model, client=client, chunk=1)
    workers = {t["worker"] for t in ts.data if "certify_span" in t["key"]}
    assert len(workers) == 2, workers
    a, b = robust_here.uncertain, there.uncertain
    assert len(a.cells) == (GRID.size - 1) * 2
    assert _same(a.cells, b.cells)
    assert _same(a.intervals, b.intervals)
    assert _same(a.boxes, b.boxes)
    assert json.dumps(a.as_dict(), sort_keys=True) == json.dumps(b.as_dict(), sort_keys=True)
    for key, arr in _schedule_arrays(robust_here).items():
        np.testing.assert_array_equal(getattr(there, key), arr, err_msg=key)


def test_cell_slice_is_make_cells(robust_here):
    """The cells a worker builds from indices are those of make_cells, in order."""
    box = robust_here.uncertain.box
    box = type(box)(box.names, box.lo, box.hi, box.nominal, (3,))
    grid = np.linspace(5.0, 60.0, 5)
    full = make_cells(grid, box)
    parts = [
        c
        for a, b in distributed.spans(len(full), 5)
        for c in distributed.cell_slice(grid, box, a, b)
    ]
    assert _same(full, parts)


def test_simulate_batch_on_a_cluster_equals_in_process(model, client):
    s = qfi_opt.schedule(model, "v", GRID, alpha=0.1)
    v = np.linspace(10.0, 40.0, 7)
    kw = {
        "v": v,
        "x0": np.zeros(2),
        "w": "crosswind:vw=10,gust=2,t0=0.5",
        "t_final": 2.0,
        "dt": 0.05,
    }
    here = qfi_opt.simulate_batch(s, **kw)
    there = qfi_opt.simulate_batch(s, **kw, client=client, chunk=3)
    for key in ("t", "v", "x", "w", "w_hat", "e", "u"):
        np.testing.assert_array_equal(getattr(there, key), getattr(here, key), err_msg=key)
    assert there.method == here.method and len(there.disturbances) == v.size
    # the integrator path too (one speed a chunk), and per-speed initial states
    x0 = np.outer(np.arange(1, 4), [1e-3, -1e-3])
    kw = {"v": v[:3], "x0": x0, "w": 0.01, "t_final": 1.0, "dt": 0.1, "method": "integrator"}
    here = qfi_opt.simulate_batch(s, **kw)
    there = qfi_opt.simulate_batch(s, **kw, client=client, chunk=1)
    np.testing.assert_array_equal(there.x, here.x)
    np.testing.assert_array_equal(there.u, here.u)


_PEAK_COLUMNS = (
    "v", "peak_x", "peak_e", "error_ratio", "state_envelope_ratio", "state_ratio",
    "alpha_disturbance",
)  # fmt: skip


def test_simulate_batch_peaks_on_a_cluster_equals_in_process(model, client):
    """keep="peaks" with a client: each worker returns its chunk's peaks (one speed a chunk, so
    both workers run some); every column is the in-process one to the last bit, the envelope
    ratios at the grid speeds included (finite there, nan between grid points)."""
    s = qfi_opt.schedule(model, "v", GRID, alpha=0.1)
    v = np.linspace(10.0, 40.0, 7)  # grid speeds at 0, 3 and 6
    kw = {"v": v, "x0": np.zeros(2), "w": "crosswind:vw=10,gust=2,t0=0.5", "t_final": 2.0,
          "dt": 0.05, "keep": "peaks", "alpha": 0.1}  # fmt: skip
    here = qfi_opt.simulate_batch(s, **kw)
    with dd.get_task_stream(client) as ts:
        there = qfi_opt.simulate_batch(s, **kw, client=client, chunk=1)
    assert len({t["worker"] for t in ts.data if "simulate_span" in t["key"]}) == 2
    assert isinstance(there, qfi_opt.BatchPeaks)
    for key in _PEAK_COLUMNS:
        np.testing.assert_array_equal(getattr(there, key), getattr(here, key), err_msg=key)
    assert np.isfinite(here.error_ratio[[0, 3, 6]]).all() and np.isnan(here.error_ratio[1])
    assert (here.peak_x > 0).all() and (here.error_ratio[[0, 3, 6]] <= 1.0).all()
    for key in ("t_final", "dt", "samples", "alpha", "compensate", "method", "backend"):
        assert getattr(there, key) == getattr(here, key), key
    assert there.chunk == 1
    # in chunks in this process (no client): the same again
    alone = qfi_opt.simulate_batch(s, **kw, chunk=2)
    for key in _PEAK_COLUMNS:
        np.testing.assert_array_equal(getattr(alone, key), getattr(here, key), err_msg=key)


def test_simulate_batch_with_a_client_checks_its_inputs_first(model, client):
    """The boundary checks of simulate_batch hold with a client too, before any task is sent."""
    s = qfi_opt.schedule(model, "v", GRID, alpha=0.1)
    kw = {"v": GRID, "x0": np.zeros(2), "w": 0.01, "t_final": 1.0, "dt": 0.1}
    design = s.design_at(20.0)
    with pytest.raises(InputError, match="simulate_batch needs a Schedule; got Design"):
        qfi_opt.simulate_batch(design, **kw, client=client)  # type: ignore[call-overload]
    with pytest.raises(InputError, match="keep must be 'all' or 'peaks'"):
        qfi_opt.simulate_batch(s, **{**kw, "keep": "most"}, client=client)  # type: ignore[call-overload]
    with pytest.raises(InputError, match=r"x0 has shape \(3, 1\)"):
        qfi_opt.simulate_batch(s, **{**kw, "x0": np.zeros(3)}, client=client)
    with pytest.raises(InputError, match="chunk must be a positive whole number"):
        qfi_opt.simulate_batch(s, **kw, client=client, chunk=0)
    with pytest.raises(InputError, match="2 disturbances given for 3 speeds"):
        two = [Constant(np.array([0.01])), Constant(np.array([0.02]))]
        qfi_opt.simulate_batch(s, **{**kw, "w": two}, client=client)
    with pytest.raises(InputError):  # outside the scheduled range
        qfi_opt.simulate_batch(s, **{**kw, "v": [5.0]}, client=client)
    with pytest.raises(InputError):  # a bad disturbance spec, on the client
        qfi_opt.simulate_batch(s, **{**kw, "w": "crosswind:speed=3"}, client=client)


def test_stream_writes_every_cell_in_row_groups(model, robust_here, tmp_path: Path):
    """Streamed in chunks of one cell: the rows equal the in-memory
    cells, the summaries and the verdict equal those held in memory, no temporary file left."""
    path = tmp_path / "cells.parquet"
    s = _robust(model, chunk=1, stream=path)
    rob, ref = s.uncertain, robust_here.uncertain
    assert rob.cells == () and rob.cells_file == str(path)
    assert rob.cell_count == len(ref.cells)
    assert _same(rob.intervals, ref.intervals) and _same(rob.boxes, ref.boxes)
    assert (rob.certified, rob.state_bound, rob.error_bound) == (
        ref.certified, ref.state_bound, ref.error_bound
    )  # fmt: skip
    first = ref.counterexample or next(c for c in ref.cells if not c.verified)
    assert rob.why_not() == f"{ref.describe(first)} (every cell's result is in {path})"
    f = pq.ParquetFile(path)
    assert f.metadata.num_row_groups == 1  # chunks gathered into row groups of ROW_GROUP rows
    assert f.metadata.num_rows == len(ref.cells)
    t = f.read().to_pydict()
    assert t["cell"] == list(range(len(ref.cells)))
    for k, c in enumerate(ref.cells):
        assert (t["v_lo"][k], t["v_hi"][k], t["m_lo"][k], t["m_hi"][k]) == (
            c.v_lo, c.v_hi, c.lo[0], c.hi[0]
        )  # fmt: skip
        assert t["status"][k] == c.status and t["verified"][k] == c.verified
        for col, val in (("sigma", c.beta), ("M", c.M), ("state_bound", c.state_bound)):
            assert t[col][k] == val or (math.isnan(t[col][k]) and math.isnan(val))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cells.parquet"]
    d = rob.as_dict()
    assert d["cells"] == [] and d["cell_count"] == len(ref.cells)


def test_stream_writes_each_chunk_before_the_next_is_taken(robust_here, tmp_path: Path):
    """Rows arrive incrementally: when the writer takes chunk k, chunks 0..k-1 are already in
    the temporary file (it has grown at every step), and the target appears only at the end.
    The chunks come from a generator, so the client holds one chunk at a time."""
    from qfi_opt._stream import streamed_certificate
    from qfi_opt.robust import RobustOptions, robust_problem

    s, ref = robust_here, robust_here.uncertain
    lyap = (s.points.closed_loop.P, s.points.observer.P)
    options = RobustOptions(alpha=0.1, w_max=1e-3, depth=DEPTH)
    problem = robust_problem(s.model, "v", s.grid, (s.K, s.L), lyap, ref.box, options)
    path = tmp_path / "cells.parquet"
    sizes: list[int] = []

    def chunks():
        for c in ref.cells:
            tmp = list(tmp_path.glob(".cells.parquet.*.tmp"))
            assert len(tmp) == 1 and not path.exists()
            sizes.append(tmp[0].stat().st_size)
            yield [c]

    rob = streamed_certificate(problem, ref.box, chunks(), distributed.Stream(path), row_group=1)
    assert len(sizes) == len(ref.cells)
    assert all(b > a for a, b in itertools.pairwise(sizes)), sizes
    assert pq.ParquetFile(path).metadata.num_row_groups == len(ref.cells)
    assert _same(rob.intervals, ref.intervals)


def test_stream_refuses_an_existing_file_and_needs_uncertain(model, tmp_path: Path):
    path = tmp_path / "cells.parquet"
    path.write_text("mine")
    with pytest.raises(InputError, match="already exists"):
        _robust(model, stream=path)
    assert path.read_text() == "mine"
    with pytest.raises(InputError, match="give uncertain"):
        qfi_opt.schedule(model, "v", GRID, stream=tmp_path / "new.parquet")
    with pytest.raises(InputError, match=r"\.parquet"):
        _robust(model, stream=tmp_path / "cells.csv")
    with pytest.raises(InputError, match="chunk must be a positive whole number"):
        _robust(model, chunk=0)
    with pytest.raises(InputError, match=r"dask\.distributed\.Client"):
        qfi_opt.schedule(model, "v", GRID, client="tcp://127.0.0.1:1")


def test_bad_address_is_an_input_error():
    with pytest.raises(InputError, match="cannot reach the Dask scheduler"):
        with distributed.cluster("tcp://127.0.0.1:9"):
            pass
    with pytest.raises(InputError, match="local:N needs N >= 1"):
        with distributed.cluster("local:0"):
            pass


def _sweep_args(out: Path) -> list[str]:
    return [
        "sweep", MODEL, "--speeds", f"{GRID[0]:g}:{GRID[-1]:g}:{GRID.size}", "--alpha", "0.1",
        "--uncertain", "m=1400:1600", "--splits", "m=2", "--w-max", "1e-3",
        "--depth", str(DEPTH), "--out", str(out),
    ]  # fmt: skip


def test_cli_sweep_on_a_local_cluster(robust_here, tmp_path: Path, capsys):
    """--dask local:2 starts (and closes) a LocalCluster of two processes: sweep.json's robust
    certificate is exactly the in-process one; --stream writes the cells beside it."""
    from qfi_opt.cli import main
    from qfi_opt.output import jsonable

    out, cells = tmp_path / "sweep", tmp_path / "cells.parquet"
    spec = "crosswind:vw=10,gust=2,t0=0.5"
    args = [*_sweep_args(out), "--dask", "local:2", "--chunk", "1", "--stream", str(cells),
            "--simulate", spec, "--t-final", "1", "--dt", "0.05"]  # fmt: skip
    assert main(args) == (0 if robust_here.certified else 1)
    # peaks.csv (keep="peaks" on the cluster, one speed a task) is the in-process one
    pk = qfi_opt.simulate_batch(robust_here, v=GRID, x0=np.zeros(2), w=spec, t_final=1.0,
                                dt=0.05, keep="peaks", alpha=0.1)  # fmt: skip
    rows = (out / "peaks.csv").read_text().splitlines()
    cols = pk.as_columns()
    assert rows[0].split(",") == list(cols)
    assert [r.split(",") for r in rows[1:]] == [
        [f"{x:.17g}" for x in row] for row in zip(*cols.values(), strict=True)
    ]
    data = json.loads((out / "sweep.json").read_text())
    ref = jsonable(robust_here.uncertain.as_dict())
    got = data["uncertain"]
    assert got["cells"] == [] and got["cells_file"] == str(cells)
    for key in ("intervals", "boxes", "certified", "state_bound", "error_bound"):
        assert got[key] == ref[key], key
    assert pq.ParquetFile(cells).metadata.num_rows == len(robust_here.uncertain.cells)
    capsys.readouterr()
    # the stream file is never overwritten without --force (refused before any work)
    assert main([*_sweep_args(tmp_path / "again"), "--stream", str(cells)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("qfi-opt: error: --stream") and "pass --force" in err
    assert not (tmp_path / "again").exists()


def test_cli_bad_address_is_one_line_and_exit_2(tmp_path: Path, capsys):
    from qfi_opt.cli import main

    out = tmp_path / "sweep"
    assert main([*_sweep_args(out), "--dask", "tcp://127.0.0.1:9"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("qfi-opt: error: cannot reach the Dask scheduler at 'tcp://127.0.0.1:9'")
    assert err.count("\n") == 1 and not out.exists()
    assert main([*_sweep_args(out), "--dask", "local:x"]) == 2
    assert "local:N needs N >= 1" in capsys.readouterr().err


def test_report_on_a_cluster_equals_in_process(model, client, tmp_path: Path):
    """The report's schedule over uncertain cars, its cells on the workers and streamed, and its
    simulations at every grid speed (two speeds a chunk): certificate.json is the in-process
    one apart from its metadata and the cells, which are in the Parquet file instead."""
    kw = {"alpha": 0.1, "t_final": 1.0, "dt": 0.05, "uncertain": UNCERTAIN, "splits": SPLITS,
          "w_max": 1e-3, "depth": DEPTH}  # fmt: skip
    cells = tmp_path / "cells.parquet"
    here = qfi_opt.report(MODEL, GRID, out=tmp_path / "here", **kw)
    there = qfi_opt.report(
        MODEL, GRID, out=tmp_path / "there", client=client, chunk=2, stream=cells, **kw
    )
    a, b = (json.loads((tmp_path / r / "certificate.json").read_text()) for r in ("here", "there"))
    for data in (a, b):
        qfi_opt.validate_certificate(data)
    # the schema ties cells_file, cell_count and an empty cells list together
    for broken in ({"cell_count": None}, {"cells": a["uncertain"]["cells"]}):
        bad = {**b, "uncertain": {**b["uncertain"], **broken}}
        bad["uncertain"] = {k: v for k, v in bad["uncertain"].items() if v is not None}
        with pytest.raises(InputError, match="does not follow its schema"):
            qfi_opt.validate_certificate(bad)
    with pytest.raises(InputError, match="does not follow its schema"):  # cells, none streamed
        qfi_opt.validate_certificate({**a, "uncertain": {**a["uncertain"], "cells": []}})
    a.pop("metadata"), b.pop("metadata")
    ua, ub = a.pop("uncertain"), b.pop("uncertain")
    va, vb = a.pop("verdict"), b.pop("verdict")
    assert a == b
    assert va.keys() == vb.keys()
    for key, val in va.items():  # the reason names the cells' file where it lists a failure
        assert vb[key] == val or (isinstance(val, str) and vb[key].startswith(val[:60])), key
    assert ub.pop("cells") == [] and ub.pop("cells_file") == str(cells)
    assert ub.pop("cell_count") == len(ua.pop("cells")) == pq.ParquetFile(cells).metadata.num_rows
    why = re.sub(r" \(\d+ of \d+ cells fail\)$", "", ua.pop("why_not"))
    streamed_why = f"{why} (every cell's result is in {cells})" if why else ""  # "" if certified
    assert ub.pop("why_not") == streamed_why
    assert ua == ub
    assert here.verdict == there.verdict
    html = (tmp_path / "there" / "report.html").read_text()
    assert f"every cell's row in {cells}" in html


def test_plain_report_and_sweep_in_chunks(model, client, plain_chunked, tmp_path: Path, capsys):
    """report(..., client=, chunk=) and ``sweep --chunk`` without uncertain cars design the grid
    in the same chunks of speeds as schedule(..., chunk=) in this process: certificate.json and
    sweep.json hold that schedule's figures to the last bit."""
    from qfi_opt.cli import main
    from qfi_opt.output import jsonable

    kw = {"alpha": 0.1, "t_final": 1.0, "dt": 0.05, "chunk": PLAIN_CHUNK}
    # the model's own values, not the report's presets (the real car's wind area and centre)
    same = {k: model.values[k] for k in model.module.REPORT_PARAMETERS}
    qfi_opt.report(MODEL, PLAIN_GRID, out=tmp_path / "report", client=client, parameters=same,
                   **kw)  # fmt: skip
    data = json.loads((tmp_path / "report" / "certificate.json").read_text())
    rows = plain_chunked.table()
    keys = ("K", "L", "M", "error_gain", "state_gain")
    assert [[r[k] for k in keys] for r in data["speeds"]] == [[r[k] for k in keys] for r in rows]
    want = [[c.error_gain, c.state_gain, c.pieces] for c in plain_chunked.intervals]
    assert [[c["error_gain"], c["state_gain"], c["pieces"]] for c in data["intervals"]] == want
    speeds = f"{PLAIN_GRID[0]:g}:{PLAIN_GRID[-1]:g}:{PLAIN_GRID.size}"
    out = tmp_path / "sweep"
    args = ["sweep", MODEL, "--speeds", speeds, "--alpha", "0.1", "--chunk", str(PLAIN_CHUNK)]
    assert main([*args, "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    data = json.loads((out / "sweep.json").read_text())
    assert data["intervals"] == jsonable([c.as_dict() for c in plain_chunked.intervals])
    assert [[r[k] for k in keys[1:]] for r in data["speeds"]] == [
        [r[k] for k in keys[1:]] for r in rows
    ]
