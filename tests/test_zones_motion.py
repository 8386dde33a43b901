"""Every motion steers round no-go zones itself (issue 16), the simulator's clip only a guard behind it:
the zones' geometry the motions read (first contact and normal, convex pieces, the MPC's half-planes),
SMC folding its steps off a zone, the MPC's own steps staying out, and the planner's transit times
along the free path. Oracles: hand-computed contacts, normals and detours, areas and point samples
(matplotlib's point-in-polygon), an independent segment–polygon clearance, and the simulator's own
clip counted from outside (``Zones.constrain`` wrapped)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from matplotlib.path import Path as MplPath

from ergoplan.density import DensityLedger, Grid
from ergoplan.maps.nogo import NoGo
from ergoplan.maps.zones import Zones, convex_pieces
from ergoplan.motion.mpc import motion as mpc_motion
from ergoplan.motion.mpc.motion import MPCMotion
from ergoplan.motion.mpc.nlp import ZonePieces, zone_planes
from ergoplan.problem import load_problem
from ergoplan.schedule.plan.planner import Planner
from ergoplan.sim import simulate


# -- an independent clearance: distance from each segment to a polygon (0 if they meet) ---------------
def _point_segment_distance(p, a, b):
    """Distance from points p (M, 2) to segments a–b (E, 2): (M, E)."""
    ab = b - a
    t = np.clip(np.einsum("mei,ei->me", p[:, None] - a[None], ab) / np.einsum("ei,ei->e", ab, ab), 0, 1)
    return np.linalg.norm(p[:, None] - (a[None] + t[..., None] * ab[None]), axis=2)


def clearance(p0, p1, polygon) -> np.ndarray:
    """(M,) distance from segment p0[m]–p1[m] to the closed polygon: 0 when an end lies inside or the
    segment crosses an edge (solved as the 2×2 system p0 + t·d = a + u·e, t, u ∈ [0, 1]), else the
    least of the end-to-edge and vertex-to-segment distances."""
    poly = np.asarray(polygon, float)
    a, b = poly, np.roll(poly, -1, axis=0)
    inside = MplPath(poly).contains_points(p0) | MplPath(poly).contains_points(p1)
    d, e = p1 - p0, b - a
    den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    w = a[None] - p0[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * e[None, :, 1] - w[..., 1] * e[None, :, 0]) / den
        u = (w[..., 0] * d[:, None, 1] - w[..., 1] * d[:, None, 0]) / den
    cross = ((den != 0) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)).any(axis=1)
    dist = np.minimum(_point_segment_distance(p0, a, b).min(axis=1), _point_segment_distance(p1, a, b).min(axis=1))
    for v in poly:   # vertices to the segments
        dv = np.linalg.norm(v - (p0 + np.clip(np.einsum("mi,mi->m", v - p0, d) / np.maximum(
            np.einsum("mi,mi->m", d, d), 1e-300), 0, 1)[:, None] * d), axis=1)
        dist = np.minimum(dist, dv)
    return np.where(inside | cross, 0.0, dist)


def assert_clear_of(positions, polygons) -> float:
    """No step of ``positions`` (K+1, N, 2) ends in or crosses a polygon; returns the least clearance."""
    P = np.asarray(positions, float)
    p0, p1 = P[:-1].reshape(-1, 2), P[1:].reshape(-1, 2)
    least = math.inf
    for poly in polygons:
        c = clearance(p0, p1, poly)
        assert (c > 0).all(), f"{int((c == 0).sum())} steps end in or cross zone {np.asarray(poly).tolist()}"
        least = min(least, float(c.min()))
    return least


@pytest.fixture
def count_clips(monkeypatch):
    """The simulator's clip, counted from outside: agent-steps ``Zones.constrain`` changed."""
    count = [0]
    original = Zones.constrain

    def constrain(self, pos, proposed):
        out = original(self, pos, proposed)
        count[0] += int(np.any(out != proposed, axis=1).sum())
        return out

    monkeypatch.setattr(Zones, "constrain", constrain)
    return count


def test_the_clearance_oracle_sees_crossings_touches_and_ends_inside():
    sq = [[0, 0], [2, 0], [2, 2], [0, 2]]
    p0 = np.array([[-1.0, 1.0], [-1.0, 3.0], [-1.0, 1.0], [-1.0, 2.0], [3.0, 3.0]])
    p1 = np.array([[3.0, 1.0], [3.0, 3.0], [1.0, 1.0], [3.0, 2.0], [4.0, 4.0]])
    np.testing.assert_allclose(clearance(p0, p1, sq), [0.0, 1.0, 0.0, 0.0, math.sqrt(2.0)])


# -- geometry the motions read -----------------------------------------------------------------------
def _square_zones(raster: bool) -> Zones:
    """The square [4, 6] × [2, 8] on a 10 × 10 grid of unit cells, as a polygon or as raster cells."""
    shape, lower, upper = (10, 10), (0.0, 0.0), (10.0, 10.0)
    if raster:
        cells = np.zeros(shape, dtype=bool)
        cells[4:6, 2:8] = True
        return Zones.build(None, cells, lower, upper, shape)
    return Zones.build(NoGo.from_points([[[4, 2], [6, 2], [6, 8], [4, 8]]]), None, lower, upper, shape)


@pytest.mark.parametrize("raster", [False, True])
def test_first_contact_is_where_a_step_meets_the_zone_with_the_face_normal(raster):
    zones = _square_zones(raster)
    assert zones.first_contact((1.0, 5.0), (3.5, 5.0)) is None                       # free
    t, n = zones.first_contact((1.0, 5.0), (5.0, 6.0))      # meets the left face x = 4 at t = 3/4
    assert t == pytest.approx(0.75, abs=1e-9)
    np.testing.assert_allclose(n, [-1.0, 0.0], atol=1e-12)
    t, n = zones.first_contact((5.5, 9.0), (5.0, 7.0))      # the top face y = 8 at t = 1/2
    assert t == pytest.approx(0.5, abs=1e-9)
    np.testing.assert_allclose(n, [0.0, 1.0], atol=1e-12)


def test_convex_pieces_of_a_concave_polygon_tile_it():
    """An L (concave) and a U (two reflex vertices): convex pieces whose areas sum to the polygon's and
    whose union holds exactly the polygon's points (matplotlib's point-in-polygon as the oracle)."""
    L = [[0, 0], [6, 0], [6, 2], [2, 2], [2, 6], [0, 6]]
    U = [[10, 0], [16, 0], [16, 6], [14, 6], [14, 2], [12, 2], [12, 6], [10, 6]]
    zones = Zones.build(NoGo.from_points([L, U]), None, (0, 0), (20, 10), (20, 10))
    pieces = convex_pieces(zones)
    area = lambda q: 0.5 * abs(float(np.sum(q[:, 0] * np.roll(q[:, 1], -1) - np.roll(q[:, 0], -1) * q[:, 1])))
    for q in pieces:   # counter-clockwise and convex: every turn left
        d = np.roll(q, -1, axis=0) - q
        assert np.all(d[:, 0] * np.roll(d, -1, axis=0)[:, 1] - d[:, 1] * np.roll(d, -1, axis=0)[:, 0] >= -1e-12)
    assert sum(area(q) for q in pieces) == pytest.approx(20.0 + 28.0)
    assert len(pieces) <= 2 + 3                       # L: 2 pieces at best, U: 3 (Hertel–Mehlhorn ≤ 4×)
    pts = np.random.default_rng(3).uniform([0, 0], [20, 10], (4000, 2))
    in_any = np.zeros(len(pts), bool)
    for q in pieces:
        in_any |= MplPath(q).contains_points(pts)
    in_zone = MplPath(np.array(L, float)).contains_points(pts) | MplPath(np.array(U, float)).contains_points(pts)
    assert np.array_equal(in_any, in_zone)


def test_convex_pieces_of_a_raster_mask_are_rectangles_covering_its_cells():
    cells = np.zeros((12, 9), dtype=bool)
    cells[2:5, 1:7] = True
    cells[7:10, 3:5] = True
    cells[4, 7] = True
    zones = Zones.build(None, cells, (0.0, 0.0), (24.0, 18.0), (12, 9))   # cells of side 2
    covered = np.zeros_like(cells)
    for q in convex_pieces(zones):
        lo, hi = q.min(axis=0) / 2.0, q.max(axis=0) / 2.0
        assert len(q) == 4 and np.allclose(lo, np.round(lo)) and np.allclose(hi, np.round(hi))
        region = covered[int(lo[0]):int(hi[0]), int(lo[1]):int(hi[1])]
        assert not region.any()                       # disjoint
        region[...] = True
    assert np.array_equal(covered, cells)


def test_zone_planes_hold_the_piece_behind_and_the_guess_in_front():
    """The MPC's half-planes: each holds its piece's vertices behind n·x ≤ c − margin, is a unit
    normal, leaves the (free) guess's step in front, and off a square's corner it is the
    maximum-margin line (normal along the diagonal, by hand)."""
    square = np.array([[4.0, 2.0], [6.0, 2.0], [6.0, 8.0], [4.0, 8.0]])
    pieces = ZonePieces([square])
    x0 = np.array([[8.0, 10.0], [1.0, 5.0]])
    x = np.array([[[7.0, 9.0], [2.0, 5.0]], [[6.6, 8.6], [3.0, 5.5]], [[6.5, 8.5], [3.5, 5.5]]])   # (H, N, 2)
    margin = 0.05
    planes = zone_planes(x0, x, pieces, slots=2, reach=3.0, margin=margin)
    assert planes.shape == (3, 2, 2, 3)
    steps = [(x0, x[0])] + [(x[t - 1], x[t]) for t in range(1, 3)]
    for t, (a, b) in enumerate(steps):
        for j in range(2):
            n, c = planes[t, j, 0, :2], planes[t, j, 0, 2]
            if not n.any():
                continue
            assert np.linalg.norm(n) == pytest.approx(1.0)
            assert np.all(square @ n <= c - margin + 1e-12)
            assert n @ a[j] > c - margin and n @ b[j] > c - margin
            assert not planes[t, j, 1, :2].any()      # one piece: the second slot is unused (0, 0, −1)
    # agent 0 at stage 0 steps (8, 10) → (7, 9) toward the corner (6, 8): the diagonal separator
    np.testing.assert_allclose(planes[0, 0, 0, :2], [1 / math.sqrt(2), 1 / math.sqrt(2)], atol=1e-12)
    # agent 1 at stage 2, (3, 5.5) → (3.5, 5.5), faces x = 4: normal (−1, 0), c = −4 + margin
    np.testing.assert_allclose(planes[2, 1, 0], [-1.0, 0.0, -4.0 + margin], atol=1e-12)
    # a piece further than the reach from the guess gets no plane
    far = zone_planes(x0, x, ZonePieces([square + 20.0]), slots=2, reach=3.0, margin=margin)
    assert not far[..., :2].any() and np.all(far[..., 2] == -1.0)


# -- the motions -------------------------------------------------------------------------------------
SMALL = """
name = "zones-small"
[domain]
lower = [0.0, 0.0]
upper = [80.0, 80.0]
resolution = 1.0
[[components]]
weight = 0.5
mean = [{hx}, 40.0]
cov = [[16.0, 0.0], [0.0, 16.0]]
[[components]]
weight = 0.5
mean = [62.0, 20.0]
cov = [[9.0, 0.0], [0.0, 9.0]]
[[nogo]]
points = {wall}
[agents]
start = [[15.0, 70.0], [70.0, 70.0]]
v_max = 3.0
mass_cov = [[2.0, 0.0], [0.0, 2.0]]
[smc]
modes = 12
[run]
steps = 300
"""
WALL = [[36.0, 10.0], [44.0, 10.0], [44.0, 80.0], [36.0, 80.0]]


def _small(tmp_path, hx=20.0, wall=WALL):
    path = tmp_path / "zones.toml"
    path.write_text(SMALL.format(hx=hx, wall=wall))
    return load_problem(path)


def test_smc_folds_off_a_zone_and_keeps_moving(tmp_path, count_clips):
    """SMC on a map with a wall across its middle: its steps fold off the wall (reflections happen),
    none ends in or crosses it, the simulator's clip never shortens one, and the agents keep moving
    (nearly every step is v_max long: none stuck at the wall)."""
    problem = _small(tmp_path)
    trace = simulate(problem, motion="smc", steps=600)
    assert assert_clear_of(trace.positions, [WALL]) > 0
    assert trace.extra["smc_zone_reflections"] > 0
    assert trace.extra["smc_zone_clips"] == 0 and count_clips[0] == 0
    d = np.linalg.norm(np.diff(trace.positions, axis=0), axis=2)
    assert np.mean(d < 0.5 * problem.agents.v_max) < 0.05


def _mpc_walk(problem, steps: int, positions, hole: int) -> tuple[list, object]:
    """Drive MPCMotion by hand (no simulator, so no transit guide and no clip): the agents in transit
    to ``hole`` from ``positions``; returns the steps it proposed and the grid."""
    grid = Grid.from_problem(problem)
    ledger = DensityLedger(grid, len(positions), max_steps=steps)
    mover = MPCMotion(problem, grid, len(positions), shortcut=False)
    pos = np.array(positions, float)
    ledger.deposit(pos)
    out = []
    for _ in range(steps):
        new = mover.step(ledger, pos, np.zeros(len(pos), bool), hole)
        out.append((pos, new))
        pos = new
        ledger.deposit(pos)
    return out, grid


def test_mpc_plans_its_own_steps_round_a_zone(tmp_path, monkeypatch):
    """An agent in transit with the wall between it and its hole, the MPC driven by hand (no guide,
    no clip): its transit cost pulls it straight at the hole, yet none of its own steps meets the wall
    — and without the half-planes (zone slots 0) the same run steps into it, so the constraints, not
    luck, keep it out."""
    wall = [[36.0, 0.0], [44.0, 0.0], [44.0, 76.0], [36.0, 76.0]]   # the way round it, over the top, is long
    problem = _small(tmp_path, hx=55.0, wall=wall)
    steps, grid = _mpc_walk(problem, 12, [[30.0, 40.0]], 1)
    p0 = np.array([s[0][0] for s in steps])
    p1 = np.array([s[1][0] for s in steps])
    assert (clearance(p0, p1, wall) > 0).all()
    assert p1[-1, 0] > 35.0                            # it went up to the wall, not off elsewhere
    monkeypatch.setattr(mpc_motion, "_ZONE_SLOTS", 0)
    free, _ = _mpc_walk(problem, 12, [[30.0, 40.0]], 1)
    f0, f1 = np.array([s[0][0] for s in free]), np.array([s[1][0] for s in free])
    assert grid.zones.segments_blocked(f0, f1).any()


def test_mpc_run_never_steps_in_or_across_and_counts_the_clip(tmp_path, count_clips):
    """A whole MPC run (greedy schedule) on a map whose first hole touches the wall: no step ends in
    or crosses it, and ``mpc_zone_clips`` is the simulator's clip count measured from outside (0)."""
    problem = _small(tmp_path, hx=30.0)
    trace = simulate(problem, motion="mpc", steps=150)
    assert assert_clear_of(trace.positions, [WALL]) > 0
    assert trace.extra["mpc_zone_clips"] == count_clips[0] == 0


# -- the planner's transit times -----------------------------------------------------------------------
WALL_TWO_HOLES = """
name = "wall-two-holes"
[domain]
lower = [0.0, 0.0]
upper = [80.0, 80.0]
resolution = 1.0
[[components]]
weight = 0.5
mean = [20.0, 20.0]
cov = [[4.0, 0.0], [0.0, 4.0]]
[[components]]
weight = 0.5
mean = [60.0, 20.0]
cov = [[4.0, 0.0], [0.0, 4.0]]
[[nogo]]
points = [[36.0, 0.0], [44.0, 0.0], [44.0, 60.0], [36.0, 60.0]]
[agents]
start = [[28.0, 45.0]]
v_max = 2.0
[run]
steps = 400
"""


def test_planner_transit_goes_round_the_wall(tmp_path):
    """Two holes either side of a wall open only at the top: the planner's transit steps are the
    detour's length / v_max (by hand: over the corners (36, 60), (44, 60) to the hole's rim, radius
    3·2 = 6; h = the deposits before the first step inside = ⌈L/v_max⌉ − 1), far above the straight
    line's, and the first transit is exactly the one the mission then walks."""
    path = tmp_path / "wall2.toml"
    path.write_text(WALL_TWO_HOLES)
    problem = load_problem(path)
    grid = Grid.from_problem(problem)
    planner = Planner(problem, grid, 1, 400)
    T = planner.calibration.transit_geometry
    m1, m2 = grid.means
    c1, c2 = np.array([36.0, 60.0]), np.array([44.0, 60.0])
    detour = np.hypot(*(c1 - m1)) + 8.0 + np.hypot(*(m2 - c2)) - 6.0     # hole 1's centre → hole 2's rim
    assert T[0, 1] == T[1, 0] == math.ceil(detour / 2.0) - 1 == 44
    assert T[0, 1] > (np.hypot(*(m2 - m1)) - 6.0) / 2.0 + 25               # the straight line: 17 steps
    s = problem.starts()[0]
    to_2 = np.hypot(*(c1 - s)) + 8.0 + np.hypot(*(m2 - c2)) - 6.0
    to_1 = np.hypot(*(m1 - s)) - 6.0
    first = [planner._first_transit(problem.starts(), i) for i in (1, 2)]
    assert first == [math.ceil(to_1 / 2.0) - 1, math.ceil(to_2 / 2.0) - 1] == [10, 31]
    trace = simulate(problem, schedule="planned", steps=400, look_ahead=False)
    v = trace.visits[0]
    assert v.transit_steps == first[v.hole - 1]
    assert trace.visits[1].transit_steps == pytest.approx(T[0, 1], abs=1)   # from where the team left hole 1


def _mpc_in_hole(problem, steps: int, positions, hole: int, leash: bool = True):
    """Drive MPCMotion by hand with the agents already in their hole (arrived): (K+1, N, 2) positions."""
    grid = Grid.from_problem(problem)
    ledger = DensityLedger(grid, len(positions), max_steps=steps)
    mover = MPCMotion(problem, grid, len(positions), shortcut=False)
    if not leash:
        mover.leash = None
    pos = np.array(positions, float)
    ledger.deposit(pos)
    out = [pos]
    for _ in range(steps):
        pos = mover.step(ledger, pos, np.ones(len(pos), bool), hole)
        ledger.deposit(pos)
        out.append(pos)
    return np.array(out), grid, mover


def test_an_arrived_agent_cut_off_by_a_zone_walks_back_round_it(tmp_path):
    """Issue 36's stall on sar_map, by hand: an agent counted in its hole (arrived) but behind a wall from
    it — the MPC's pull to the hole is a straight line, into the wall, and without the leash the agent
    stays on the wall's far side (there it stood for 3,300 of 5,000 steps on sar_map). With the leash it
    walks the free path round the wall's open end into the hole, every step within v_max and clear of
    the wall, and the MPC steers it there again."""
    wall = [[36.0, 0.0], [44.0, 0.0], [44.0, 76.0], [36.0, 76.0]]
    problem = _small(tmp_path, hx=55.0, wall=wall)
    stuck, grid, _ = _mpc_in_hole(problem, 60, [[34.0, 40.0]], 1, leash=False)
    assert stuck[-1, 0, 0] < 36.0 and not grid.in_hole(stuck[20:, 0], 1).any()   # the cause: it never gets back
    walked, grid, mover = _mpc_in_hole(problem, 60, [[34.0, 40.0]], 1)
    assert mover.leash.walks >= 1 and mover.leash.steps > 0
    back = grid.in_hole(walked[:, 0], 1)
    assert back.any() and (walked[np.argmax(back):, 0, 0] > 44.0).all()   # round the wall and in, to stay
    steps = np.linalg.norm(np.diff(walked, axis=0), axis=2)
    assert steps.max() <= problem.agents.v_max
    assert assert_clear_of(walked, [wall]) > 0


def test_the_leash_holds_only_agents_a_zone_cuts_off(tmp_path):
    """``Leash.astray``: behind the wall (the free path round its end far longer than the straight gap)
    yes; beside the hole in the open, or in it, no; with the wall's gap in front of the agent, no."""
    from ergoplan.maps.zones import Leash

    wall = [[36.0, 0.0], [44.0, 0.0], [44.0, 76.0], [36.0, 76.0]]
    grid = Grid.from_problem(_small(tmp_path, hx=55.0, wall=wall))
    leash = Leash(grid.zones, grid, 3.0)
    assert leash.astray(np.array([30.0, 40.0]), 1)
    assert not leash.astray(np.array([50.0, 55.0]), 1) and not leash.astray(np.array([55.0, 40.0]), 1)
    assert not leash.astray(np.array([40.0, 79.0]), 1)    # above the wall's end: the way is straight


def test_with_zones_every_mpc_solve_runs_its_full_iterations_polished(tmp_path):
    """The iteration schedule's one warm iteration is for maps without zones: with them (half-planes
    re-linearised at each guess) the default is max_iter iterations for every solve, polished — the
    schedule the zone maps' figures were measured with — and a map without zones gets one, unpolished."""
    problem = _small(tmp_path)
    grid = Grid.from_problem(problem)
    cfg = MPCMotion(problem, grid, 1).cfg
    assert (cfg.warm_iter, cfg.max_iter, cfg.polish) == (3, 3, True)
    bare = dataclasses.replace(problem, nogo=())
    assert Grid.from_problem(bare).zones is None
    cfg = MPCMotion(bare, Grid.from_problem(bare), 1).cfg
    assert (cfg.warm_iter, cfg.max_iter, cfg.polish) == (1, 3, False)
    cfg = MPCMotion(problem, grid, 1, warm_iter=1, polish=False).cfg     # asked for: as asked
    assert (cfg.warm_iter, cfg.polish) == (1, False)
