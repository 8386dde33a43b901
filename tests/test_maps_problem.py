"""Real maps wired into the problem, the grid and the mission (issue 16): loading a raster problem,
bad input through ``ergoplan check``, no step in or across a zone, transit along the free path, and
Gaussian-mixture problems unchanged."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from conftest import PROBLEMS, TINY_TOML, Oracle, assert_one_line_error
from test_zones_motion import assert_clear_of
from ergoplan import cli, libm
from ergoplan.density import Grid
from ergoplan.errors import ProblemError
from ergoplan.problem import load_problem, parse_problem
from ergoplan.sim import simulate
from ergoplan.trace import max_step


def _blobs(rows=40, cols=40, centres=((10, 10), (30, 28)), sigma=3.0) -> np.ndarray:
    """A raster (row 0 = top) with Gaussian blobs at (col, row_from_bottom) raster cells."""
    r, c = np.mgrid[0:rows, 0:cols]
    y = rows - 1 - r                                  # row 0 is the top edge
    out = np.zeros((rows, cols))
    for cx, cy in centres:
        out += libm.exp(-0.5 * ((c - cx) ** 2 + (y - cy) ** 2) / sigma ** 2)
    return out


MAP_TOML = """
name = "small-map"
[domain]
lower = [0.0, 0.0]
upper = [80.0, 80.0]
resolution = 2.0
[reference]
file = "map.npy"
[holes]
{holes}
{nogo}
[agents]
start = {starts}
v_max = 3.0
mass_cov = [[2.0, 0.0], [0.0, 2.0]]
[run]
steps = 200
"""
WALL = "[[nogo]]\npoints = [[36.0, 10.0], [44.0, 10.0], [44.0, 80.0], [36.0, 80.0]]"


def _write(tmp_path, raster=None, holes="mass = 0.8", nogo=WALL, starts="[[10.0, 70.0], [70.0, 10.0]]",
           name="map.npy") -> Path:
    if raster is not None:
        if isinstance(raster, bytes):
            (tmp_path / name).write_bytes(raster)
        else:
            np.save(tmp_path / name, raster)
    path = tmp_path / "p.toml"
    path.write_text(MAP_TOML.format(holes=holes, nogo=nogo, starts=starts).replace("map.npy", name))
    return path


def _check(path, capsys) -> tuple[int, str, str]:
    before = sorted(p.name for p in path.parent.iterdir())
    code = cli.main(["check", str(path)])
    out, err = capsys.readouterr()
    assert sorted(p.name for p in path.parent.iterdir()) == before      # nothing written
    return code, out, err


# ---------------------------------------------------------------------------------------------
def test_sar_map_loads_holes_masses_and_zero_density_in_zones():
    problem = load_problem(PROBLEMS / "sar_map.toml")
    grid = Grid.from_problem(problem)
    assert grid.hole_kind == "mask" and grid.n_holes >= 2
    # the holes hold holes.mass of rho* (ties can add a little), and their weights are those masses
    assert 0.8 <= grid.omega2_target <= 0.8 + 1e-3
    np.testing.assert_allclose(problem.weights, grid.hole_target, rtol=1e-12)
    # every zone cell (independently: the polygons' own even-odd test at the cell centres) holds rho* = 0
    xs, ys = grid.centres()
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    pts = np.stack([X, Y], -1).reshape(-1, 2)
    inside = grid.zones.nogo.contains(pts).reshape(grid.shape)
    assert inside.sum() > 1000
    assert np.all(grid.rho_star[inside] == 0.0)
    assert math.isclose(grid.rho_star.sum() * grid.cell_area, 1.0, rel_tol=1e-12)
    # no zone cell is in a hole, and in_hole agrees with the hole's cells at their centres
    assert not np.any((grid.hole_mask.reshape(grid.shape) != 0) & inside)
    for i in range(1, grid.n_holes + 1):
        mask = grid.hole_mask_2d(i)
        assert np.array_equal(grid.in_hole(pts, i).reshape(grid.shape), mask)
        assert np.all(grid.rho_star[mask] >= grid.rho_star[~(grid.hole_mask.reshape(grid.shape) != 0)].max() - 1e-15)


@pytest.mark.parametrize("size", [1, 3, 16, 17])
def test_in_hole_on_a_map_is_the_cell_s_bit_for_few_points_and_many(size):
    """A team's few positions take a path of their own (Python numbers); with more points numpy's. Both
    against the definition, by hand: a point within [lower, upper] is in the hole whose mask holds its
    cell (edges clamped to the edge cell); one outside, NaN or infinite, in none."""
    grid = Grid.from_problem(load_problem(PROBLEMS / "sar_map.toml"))
    rng = np.random.default_rng(7)
    lo, hi, res = grid.lower, grid.upper, grid.resolution
    special = np.array([[hi[0], hi[1]], [lo[0], lo[1]], [np.nan, lo[1]], [np.inf, 1.0], [-np.inf, 1.0],
                        [hi[0], np.nextafter(hi[1], np.inf)], [np.nextafter(lo[0], -np.inf), lo[1]]])
    for hole in range(1, grid.n_holes + 1):
        mask = grid.hole_mask_2d(hole)
        cells = grid.hole_cell_indices(hole)
        for _ in range(60):
            c = cells[rng.integers(0, len(cells), size)]
            # corners, edges and centres of the hole's cells, points anywhere (some outside), the specials
            offset = rng.choice([0.0, 0.5, 1.0, 0.999999], (size, 2))
            pts = np.stack([lo[0] + (c // grid.shape[1] + offset[:, 0]) * res,
                            lo[1] + (c % grid.shape[1] + offset[:, 1]) * res], -1)
            anywhere = lo - 0.05 * (hi - lo) + rng.random((size, 2)) * 1.1 * (hi - lo)
            pts = np.where(rng.random((size, 1)) < 0.5, pts, anywhere)
            pts[rng.random(size) < 0.2] = special[rng.integers(0, len(special))]
            want = np.zeros(size, dtype=bool)
            for j, (x, y) in enumerate(pts):
                if lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1]:
                    ix = min(int(math.floor((x - lo[0]) / res)), grid.shape[0] - 1)
                    iy = min(int(math.floor((y - lo[1]) / res)), grid.shape[1] - 1)
                    want[j] = mask[ix, iy]
            with np.errstate(invalid="ignore"):            # numpy's cast of a NaN cell
                got = grid.in_hole(pts, hole)
            assert got.dtype == bool and got.shape == (size,) and np.array_equal(got, want)


def test_check_prints_the_map_the_holes_and_the_zones(capsys):
    code, out, _ = _check(PROBLEMS / "sar_map.toml", capsys)
    assert code == 0
    assert "200 rows x 200 columns" in out and "4 found" in out and "nogo 2   polygon of 4 points" in out


# ---------------------------------------------------------------------------------------------
def _bad(kind, tmp_path):
    good = _blobs()
    if kind == "missing":
        return _write(tmp_path), "reference.file", "no file"
    if kind == "unreadable":
        return _write(tmp_path, b"\x89PNG not really", name="map.png"), "reference.file", "could not read"
    if kind == "negative":
        r = good.copy(); r[3, 4] = -1.0
        return _write(tmp_path, r), "reference.file", "negative"
    if kind == "nan":
        r = good.copy(); r[5, 5] = np.nan
        return _write(tmp_path, r), "reference.file", "NaN"
    if kind == "zero":
        return _write(tmp_path, np.zeros((40, 40))), "reference.file", "all zero"
    if kind == "aspect":
        return _write(tmp_path, _blobs(rows=20, cols=40)), "reference.file", "aspect width/height 2"
    if kind == "threshold":
        return _write(tmp_path, good, holes="threshold = 1.0\nmin_mass = 0.2"), "holes.threshold", "min_mass"
    if kind == "two_points":
        return (_write(tmp_path, good, nogo="[[nogo]]\npoints = [[1.0, 1.0], [5.0, 5.0]]"), "nogo[1].points",
                "at least 3")
    if kind == "bowtie":
        return (_write(tmp_path, good, nogo=WALL + "\n[[nogo]]\npoints = [[50.0, 50.0], [60.0, 60.0], [60.0, 50.0], "
                                              "[50.0, 60.0]]"), "nogo[2].points", "self-intersecting")
    if kind == "cut_off":   # a closed ring of four walls around the second blob (grid x, y 60, 56)
        ring = "\n".join(f"[[nogo]]\npoints = {p}" for p in (
            "[[46.0, 40.0], [76.0, 40.0], [76.0, 44.0], [46.0, 44.0]]",
            "[[46.0, 72.0], [76.0, 72.0], [76.0, 76.0], [46.0, 76.0]]",
            "[[46.0, 40.0], [50.0, 40.0], [50.0, 76.0], [46.0, 76.0]]",
            "[[72.0, 40.0], [76.0, 40.0], [76.0, 76.0], [72.0, 76.0]]"))
        return _write(tmp_path, good, nogo=ring), "nogo", "cut off from every start"
    if kind == "start_inside":
        return _write(tmp_path, good, starts="[[10.0, 70.0], [40.0, 40.0]]"), "agents.start[2]", "inside no-go zone 1"
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["missing", "unreadable", "negative", "nan", "zero", "aspect", "threshold",
                                  "two_points", "bowtie", "cut_off", "start_inside"])
def test_bad_map_input_is_one_line_exit_2(kind, tmp_path, capsys):
    path, field, words = _bad(kind, tmp_path)
    code, out, err = _check(path, capsys)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1, err
    assert str(path) in err and field in err and words in err, err
    if kind == "aspect":
        assert "40/40" in err or "80/80" in err          # the domain's aspect too


def test_zone_covering_every_cell_of_a_hole_is_bad_input(tmp_path, capsys):
    # a mixture with a zone over the whole ellipse of component 2 (mean 45, 15; radius 3 on cov 6, 8)
    toml = TINY_TOML + "[[nogo]]\npoints = [[35.0, 3.0], [55.0, 3.0], [55.0, 28.0], [35.0, 28.0]]\n"
    path = tmp_path / "cover.toml"
    path.write_text(toml)
    code, out, err = _check(path, capsys)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert str(path) in err and "nogo" in err and "every cell of hole 2" in err


def test_both_reference_and_components_is_bad_input(tmp_path):
    np.save(tmp_path / "map.npy", _blobs())
    with pytest.raises(ProblemError, match="exactly one"):
        parse_problem(TINY_TOML + '[reference]\nfile = "map.npy"\n', str(tmp_path / "x.toml"))
    with pytest.raises(ProblemError, match="only with a \\[reference\\]"):
        parse_problem(TINY_TOML + "[holes]\nmass = 0.5\n", "x.toml")


# ---------------------------------------------------------------------------------------------
def _assert_no_step_in_or_across(trace, zones):
    P = trace.positions
    p0, p1 = P[:-1].reshape(-1, 2), P[1:].reshape(-1, 2)
    assert not zones.segments_blocked(p0, p1).any()
    assert not zones.contains(P.reshape(-1, 2)).any()
    if zones.nogo is not None:   # and by an independent segment–polygon clearance (tests/test_zones_motion.py)
        assert assert_clear_of(P, zones.nogo.polygons) > 0


@pytest.mark.parametrize("schedule,motion", [("greedy", "paper"), ("planned", "paper"), ("greedy", "smc"),
                                             ("greedy", "mpc"), ("planned", "mpc")])
def test_small_map_runs_never_step_in_or_across_a_zone(schedule, motion, tmp_path):
    problem = load_problem(_write(tmp_path, _blobs()))
    trace = simulate(problem, schedule=schedule, motion=motion, look_ahead=False,
                     steps=150 if motion == "mpc" else 300)
    zones = Grid.from_problem(problem).zones
    _assert_no_step_in_or_across(trace, zones)
    assert max_step(trace.positions) <= problem.agents.v_max        # as summary.json measures it


def test_sar_map_greedy_never_steps_in_or_across_a_zone():
    problem = load_problem(PROBLEMS / "sar_map.toml")
    trace = simulate(problem, schedule="greedy", steps=600)
    _assert_no_step_in_or_across(trace, Grid.from_problem(problem).zones)
    # the free path's waypoints are v_max apart only up to rounding; no step may come out longer
    assert max_step(trace.positions) <= problem.agents.v_max        # as summary.json measures it
    assert len(trace.visits) >= 4                      # the tour went round the walls


def test_transit_around_a_wall_takes_the_free_path_length_in_steps(tmp_path):
    """One agent, one hole behind a wall: the straight line is blocked, the transit goes round the
    wall's top corner (36, 60) and takes as many steps as the free path at v_max (Theorem 1's h)."""
    toml = """
name = "wall"
[domain]
lower = [0.0, 0.0]
upper = [80.0, 80.0]
resolution = 1.0
[[components]]
weight = 1.0
mean = [60.0, 20.0]
cov = [[4.0, 0.0], [0.0, 4.0]]
[[nogo]]
points = [[36.0, 0.0], [44.0, 0.0], [44.0, 60.0], [36.0, 60.0]]
[agents]
start = [[20.0, 20.0]]
v_max = 2.0
[run]
steps = 200
"""
    path = tmp_path / "wall.toml"
    path.write_text(toml)
    problem = load_problem(path)
    grid = Grid.from_problem(problem)
    trace = simulate(problem, schedule="greedy", steps=120)
    _assert_no_step_in_or_across(trace, grid.zones)
    h = int(trace.visits[0].transit_steps)   # one agent: an integer
    # by hand: start → corner (36, 60) → corner (44, 60) → the hole's rim (radius 3·2 = 6 around (60, 20))
    a, b, mu = np.array([36.0, 60.0]), np.array([44.0, 60.0]), np.array([60.0, 20.0])
    around = np.hypot(*(a - [20.0, 20.0])) + 8.0 + (np.hypot(*(mu - b)) - 6.0)
    straight = np.hypot(*(mu - [20.0, 20.0])) - 6.0
    assert h >= math.ceil(around / 2.0) - 1 > math.ceil(straight / 2.0) + 10
    assert h <= math.ceil(around / 2.0) + 2                # 8-grid path, string-pulled: within a cell or two
    wps = grid.zones.transit_waypoints(problem.starts()[0], grid.hole_mask_2d(1), 1, 2.0)
    # the mission walks the free path: h = the waypoints before the first inside the ellipse (by hand)
    q = np.sum((wps - mu) ** 2, axis=1) / 4.0
    assert h == int(np.flatnonzero(q <= 9.0)[0]) and h >= len(wps) - 2
    np.testing.assert_allclose(trace.positions[1:h + 2, 0], wps[:h + 1], rtol=0, atol=1e-9)
    from_start, _ = grid.transit_lengths(problem.starts())
    assert abs(from_start[0, 0] - around) < 2.0     # the pulled path: the two corners, then the rim


# ---------------------------------------------------------------------------------------------
def test_mixture_problems_unchanged_by_masks():
    """Holes of a mixture are still the ellipses (independent oracle), and a run's V_k is the oracle's V_k of
    its positions. (The run's V was once pinned to the code's value before hole masks, but that pin held
    only on the machine that recorded it: the same code gives another chaotic trajectory on another CPU.)"""
    problem = parse_problem(TINY_TOML, "tiny.toml")
    grid = Grid.from_problem(problem)
    oracle = Oracle(problem)
    assert grid.hole_kind == "ellipse" and grid.zones is None
    for i, mask in enumerate(oracle.hole_masks, start=1):
        assert np.array_equal(grid.hole_mask_2d(i), mask)
    pts = np.random.default_rng(7).uniform([0, 0], [60, 40], (5000, 2))
    for i, c in enumerate(problem.components, start=1):
        d = pts - np.array(c.mean)
        q = np.einsum("ni,ij,nj->n", d, np.linalg.inv(np.array(c.cov)), d)
        assert np.array_equal(grid.in_hole(pts, i), q <= 9.0)
    for schedule in ("greedy", "planned"):
        trace = simulate(problem, schedule=schedule, look_ahead=False, steps=400)
        np.testing.assert_allclose(trace.V, oracle.V_series(trace.positions), rtol=0, atol=1e-9, err_msg=schedule)


def test_too_fine_a_map_grid_is_refused_before_the_raster_is_read(tmp_path, capsys):
    """A grid of more than --max-cells cells is refused naming domain.resolution before the raster is read
    (here it does not even exist: a read would have failed naming reference.file instead)."""
    path = _write(tmp_path)                             # no map.npy
    path.write_text(path.read_text().replace("resolution = 2.0", "resolution = 0.01"))   # 8000 x 8000 cells
    out = tmp_path / "run"
    code = cli.main(["run", str(path), "--max-cells", "1000000", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and not out.exists()
    assert "domain.resolution" in err and "64,000,000 cells" in err and "1,000,000" in err, err
    code, _, err = _check(path, capsys)                # the default limit, 2·10⁷ cells, refuses it too
    assert code == 2 and "domain.resolution" in err and "reference.file" not in err, err


@pytest.mark.early
def test_every_run_of_a_map_report_stays_clear_of_the_zones(tmp_path):
    """The report on a map with a wall (every method it runs: greedy, planned, MPC, SMC, lawnmower, Fig. 4's teams):
    each run's trace, read back from the report's runs folder, has no step ending in or crossing a zone."""
    from types import SimpleNamespace

    from ergoplan.report import build_report

    path = _write(tmp_path, _blobs(), starts="[[10.0, 70.0], [70.0, 10.0], [12.0, 60.0]]")
    info = build_report(path, tmp_path / "map.pdf", steps=60, workers=2)
    zones = Grid.from_problem(load_problem(path)).zones
    traces = sorted(info.runs_dir.glob("*/trace.npz"))
    motions = {json.loads((t.parent / "summary.json").read_text())["motion"] for t in traces}
    assert len(traces) >= 9 and motions == {"paper", "mpc", "smc", "lawnmower"}, (len(traces), motions)
    for t in traces:
        _assert_no_step_in_or_across(SimpleNamespace(positions=np.load(t)["positions"]), zones)


def test_an_output_never_replaces_the_raster_map_it_read(tmp_path, capsys):
    """``plan --out map.npy`` names the problem's own map: refused (exit 2 naming --out), the map as it was."""
    path = _write(tmp_path, _blobs())
    before = (tmp_path / "map.npy").read_bytes()
    code = cli.main(["plan", str(path), "--steps", "20", "--out", str(tmp_path / "map.npy")])
    assert_one_line_error(code, capsys.readouterr().err, "--out", "input raster map map.npy")
    assert (tmp_path / "map.npy").read_bytes() == before


def test_a_pickle_named_npy_is_said_to_be_no_npy_array(tmp_path, capsys):
    """numpy's word for a file that is no .npy array is "pickled data … allow_pickle": the message says
    what the file is not, not how to load it unsafely."""
    import pickle
    path = _write(tmp_path, pickle.dumps({"not": "an array"}))
    code, out, err = _check(path, capsys)
    line = assert_one_line_error(code, err, "reference.file", "not a numeric .npy array")
    assert "allow_pickle" not in line
