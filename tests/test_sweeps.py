"""Sweeps of Ω1 (``schedule.sweeps``, issue 36): the routes against hand-computed lanes, tiles and
deficits; a departure ``via`` a route flown step by step by the mission; and the cause on a small map —
without sweeps Ω1 is served only round the holes' edges and most of it stays empty."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ergoplan.density import DensityLedger, Grid
from ergoplan.motion.paper import PaperMotion
from ergoplan.problem import load_problem
from ergoplan.schedule.base import Departure
from ergoplan.schedule.split import GreedySplitSchedule
from ergoplan.schedule.sweeps import BackgroundSweeps
from ergoplan.sim import simulate
from ergoplan.sim.mission import Mission

from test_diagnose import MAP as DIAG_MAP, _raster

MAP = DIAG_MAP.replace("steps = 250", "steps = 800")   # two agents, a wall, three blobs on a faint background


@pytest.fixture(scope="module")
def problem(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweeps")
    np.save(d / "map.npy", _raster())
    (d / "p.toml").write_text(MAP)
    return load_problem(d / "p.toml")


def _omega1(grid) -> np.ndarray:
    labels = grid.region_labels().reshape(grid.shape)
    return (labels == 0) & ~grid.zones.blocked & (grid.rho_star > 0)


def test_tile_deficits_against_a_cell_by_cell_sum(problem):
    grid = Grid.from_problem(problem)
    ledger = DensityLedger(grid, 2, max_steps=10)
    ledger.deposit(np.array([[20.0, 40.0], [60.0, 40.0]]))
    ledger.deposit(np.array([[22.0, 41.0], [61.0, 60.0]]))
    sw = BackgroundSweeps(grid, 3.0, math.sqrt(2.0), 2 * 801, tile=12.0)
    om, S, M = _omega1(grid), ledger.deposits, ledger.M
    want = []
    for tx, ty in sw._cells:
        total = 0.0
        for ix in range(tx * 12, min(tx * 12 + 12, 80)):
            for iy in range(ty * 12, min(ty * 12 + 12, 80)):
                if om[ix, iy]:
                    total += max(grid.rho_star[ix, iy] * M - S[ix, iy], 0.0)
        want.append(total)
    assert np.allclose(sw.deficits(ledger), want, rtol=1e-12, atol=1e-15)
    # every tile listed holds an Ω1 cell, and every Ω1 cell lies in a listed tile
    covered = np.zeros(grid.shape, bool)
    for tx, ty in sw._cells:
        covered[tx * 12:tx * 12 + 12, ty * 12:ty * 12 + 12] = True
    assert (covered | ~om).all()


def test_a_route_lays_lanes_W_apart_at_v_max_clear_of_the_zone(problem):
    """From an empty ledger: the route's steps are at most v_max from the start on, none meets the wall;
    its lanes run along x at the heights y0 + W/2 + iW of one tile, W = 1/(ρ̄*·M_K·v_max) clipped to
    [2σ, tile] (ρ̄* the mean ρ* over the tile's Ω1 cells); every lane point lies on an Ω1 cell's centre."""
    grid = Grid.from_problem(problem)
    ledger = DensityLedger(grid, 2, max_steps=10)
    ledger.deposit(np.array([[20.0, 40.0], [60.0, 40.0]]))
    sigma, M_K, v = math.sqrt(2.0), 2 * 801, 3.0
    sw = BackgroundSweeps(grid, v, sigma, M_K, tile=16.0)
    start = np.array([30.0, 70.0])
    route = sw.route(ledger, start, grid.means[0], v)
    assert route is not None and len(route) > 10
    path = np.vstack([start[None], route])
    assert np.linalg.norm(np.diff(path, axis=0), axis=1).max() <= v + 1e-12
    assert not grid.zones.segments_blocked(path[:-1], path[1:]).any()
    # the tile its lanes lie in, and W by hand
    om = _omega1(grid)
    t = int(np.argmax([np.all((route[-1] >= grid.lower + np.array(c) * 16) & (route[-1] <= grid.lower
                                                                               + (np.array(c) + 1) * 16))
                       for c in sw._cells]))
    tx, ty = sw._cells[t]
    block = om[tx * 16:tx * 16 + 16, ty * 16:ty * 16 + 16]
    rho = grid.rho_star[tx * 16:tx * 16 + 16, ty * 16:ty * 16 + 16][block].mean()
    W = min(max(1.0 / (rho * M_K * v), 2 * sigma), 16.0)
    assert sw.lane_spacing(t) == pytest.approx(W, rel=1e-12)
    lanes = sw.lanes(t, start)
    heights = np.unique(np.round(lanes[:, 1], 9))
    assert np.allclose(np.diff(np.sort(heights)), W)
    assert heights.min() == pytest.approx(ty * 16 + 0.5 * W)
    ix = np.floor(lanes[:, 0]).astype(int)
    iy = np.floor(lanes[:, 1]).astype(int)
    assert om[ix, iy].all() and np.allclose(lanes[:, 0] % 1.0, 0.5)


def test_the_next_sweep_goes_to_another_tile(problem):
    """Once a route's deposits are in the ledger, the tile it swept is no longer the emptiest."""
    grid = Grid.from_problem(problem)
    ledger = DensityLedger(grid, 1, max_steps=400)
    ledger.deposit(np.array([[30.0, 70.0]]))
    sw = BackgroundSweeps(grid, 3.0, math.sqrt(2.0), 801, tile=16.0)
    first = sw.route(ledger, np.array([30.0, 70.0]), grid.means[0])
    for p in first:
        ledger.deposit(p[None])
    second = sw.route(ledger, first[-1], grid.means[0])
    tile = lambda p: tuple(np.floor((p - grid.lower) / 16.0).astype(int))
    assert tile(second[-1]) != tile(first[-1])


def test_a_departure_via_a_route_flies_it_and_arrives_only_after(problem):
    """Mission.advance: a departure ``via`` a route puts the agent at the route's positions one by one —
    even across its target hole it does not arrive while on the route — and its transit (Theorem 1's h)
    counts the route's steps."""
    grid = Grid.from_problem(problem)
    sched = GreedySplitSchedule.from_problem(problem, grid)
    ledger = DensityLedger(grid, 2, max_steps=200)
    mission = Mission.begin(problem, grid, ledger, sched, PaperMotion(grid, problem.agents.v_max, "combined"), 2,
                            split=True)
    hole = int(mission.tracker.agents[0].target)
    mean = grid.means[hole - 1]
    p = mission.pos[0]
    # a route straight through the target hole's mean and out the other side, 2.5 a step
    d = (mean - p) / np.linalg.norm(mean - p)
    n = int(np.linalg.norm(mean - p) / 2.5) + 6
    route = p + 2.5 * np.arange(1, n + 1)[:, None] * d[None]
    assert grid.in_hole(route, hole).any()
    mission.advance({0: Departure(hole, 0, via=route)})
    for i in range(1, n):
        assert not mission.tracker.agents[0].in_hole.any()
        mission.advance(None)
    seen = [mission.pos[0].copy()]
    assert np.allclose(seen[0], route[-1])
    assert not mission.tracker.agents[0].in_hole.any()
    for _ in range(100):
        mission.advance(None)
        if mission.tracker.agents[0].all_arrived:
            break
    t = mission.tracker.agents[0]
    assert t.all_arrived and t.transit_steps(mission.k) >= n


def test_without_sweeps_omega1_is_served_only_round_the_holes(problem):
    """The cause issue 36's diagnosis found on sar_map, on a small map: the planned split without sweeps
    leaves most of Ω1's ρ* unswept (ρ_K under half of ρ* there) — its deposits outside the holes fall
    next to them; with sweeps a clearly larger share of Ω1 is swept, and Ω1's mass is nearer its share."""
    grid = Grid.from_problem(problem)
    om = _omega1(grid)
    out = {}
    for sweeps in (False, True):
        tr = simulate(problem, schedule="planned", split=True, look_ahead=False, progress=False,
                      schedule_options={"sweeps": sweeps})
        ledger = DensityLedger(grid, 2, max_steps=len(tr.positions))
        for p in np.asarray(tr.positions):
            ledger.deposit(p)
        rho = ledger.deposits / ledger.M
        swept = float(grid.rho_star[om & (rho >= 0.5 * grid.rho_star)].sum() / grid.rho_star[om].sum())
        mass = float(rho[om].sum() * grid.cell_area)
        out[sweeps] = (swept, mass, tr.summary()["plan_split_sweeps"])
    t0 = float(grid.rho_star[om].sum() * grid.cell_area)
    assert out[False][2] == 0 and out[True][2] > 0
    assert out[True][0] > 1.25 * out[False][0], out   # 0.35 -> 0.49 when written
    assert abs(out[True][1] - t0) < abs(out[False][1] - t0), (out, t0)


def test_the_mpc_keeps_to_its_holes_cells_only_where_omega1_is_swept(problem):
    """``hole_edge``: the MPC's transit term reads each agent's nearest hole cell (a brute-force search
    over the hole's cell centres agrees); the loop sets it for the planned split on a map (it sweeps Ω1)
    and leaves it off elsewhere (greedy + MPC roams Ω1 round its hole, the only service Ω1 gets there)."""
    from ergoplan.motion.mpc.motion import MPCMotion
    from ergoplan.sim.loop import make_schedule, motion_options_for, schedule_options_for

    grid = Grid.from_problem(problem)
    mover = MPCMotion(problem, grid, 2, hole_edge=True)
    xs, ys = grid.centres()
    cells = np.argwhere(grid.hole_mask_2d(2))
    centres = np.stack([xs[cells[:, 0]], ys[cells[:, 1]]], axis=1)
    rng = np.random.default_rng(3)
    pts = rng.uniform(grid.lower, grid.upper, size=(40, 2))
    got = mover._nearest_cells(2, pts)
    q = np.floor((pts - grid.lower) / grid.resolution) + 0.5          # the points' own cell centres
    q = grid.lower + q * grid.resolution
    best = np.linalg.norm(q[:, None] - centres[None], axis=2).min(axis=1)
    assert np.allclose(np.linalg.norm(got - q, axis=1), best)
    assert MPCMotion(problem, grid, 2)._nearest is None
    planned = make_schedule("planned", problem, grid, 2, 100, split=True)
    assert planned.sweeper is not None
    assert motion_options_for("mpc", planned, problem) == {"hole_edge": True}
    assert motion_options_for("mpc", planned, problem, {"hole_edge": False}) == {"hole_edge": False}
    for sched in (make_schedule("greedy", problem, grid, 2, 100, split=True),
                  make_schedule("planned", problem, grid, 2, 100, split=True, sweeps=False),
                  make_schedule("greedy", problem, grid, 2, 100)):
        assert motion_options_for("mpc", sched, problem) == {}
    assert motion_options_for("paper", planned, problem) == {}
    # no sweeps for a POS-seeking MPC (a sweep finds next to nothing), nor asked of any other schedule
    import dataclasses
    pos = dataclasses.replace(problem, mpc=dataclasses.replace(problem.mpc, objective="pos"))
    assert schedule_options_for("planned", "mpc", True, pos) == {"sweeps": False}
    assert schedule_options_for("planned", "mpc", True, problem) == {}
    assert schedule_options_for("planned", "paper", True, pos) == {}
    assert schedule_options_for("greedy", "mpc", True, pos) == {}
