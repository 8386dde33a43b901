"""The compiled steps (``Mission.advance_decided`` → ``PaperMotion.steps``) against the step-by-step path
(``Mission.advance(decide(...))`` every step, the path the compiled one replaces): the same V_k,
positions, targets and visits to the last bit, for every whole-team decider that promises to stay.
And the promises themselves: ``steps_until_dwell``/``steps_until_theorem1`` against stepping the
tracker's own conditions one step at a time, and the kernel's "surely outside" against ``Grid.in_hole``."""
from __future__ import annotations

import inspect
import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import PROBLEMS
from test_maps_problem import _blobs, _write
from ergoplan.density import DensityLedger, Grid
from ergoplan.motion.paper import PaperMotion, _surely_outside, paper_steps
from ergoplan.options import FOREVER
from ergoplan.problem import load_problem
from ergoplan.schedule.greedy import GreedySchedule
from ergoplan.schedule.planned import PlannedSchedule
from ergoplan.schedule.rollout import Continuations, DwellPolicy
from ergoplan.sim.mission import Mission
from ergoplan.sim.visits import VisitTracker


def _mission(problem, grid, sched, law="combined", max_steps=None, steps=None):
    n = problem.agents.team or len(problem.agents.start)
    K = steps or problem.run.steps
    ledger = DensityLedger(grid, n, K if max_steps is None else max_steps)
    return Mission.begin(problem, grid, ledger, sched, PaperMotion(grid, problem.agents.v_max, law), n)


def _run(mission, decider, K: int, compiled: bool):
    """(V, positions, target) of steps 0..K and the visits, stepping one step at a time or by promises."""
    V = np.full(K + 1, np.nan)
    pos = np.full((K + 1,) + mission.pos.shape, np.nan)
    target = np.zeros(K + 1, dtype=np.int64)
    V[0], pos[0], target[0] = mission.V, mission.pos, mission.tracker.target
    calls = 0
    mission.compiled = compiled and mission.compiled
    while mission.k < K:
        k = mission.k
        if compiled:
            mission.advance_decided(decider, K, (V, pos))
        else:
            V[k + 1] = mission.advance(decider.decide(k, mission.ledger, mission.tracker))
            pos[k + 1] = mission.pos
        target[k + 1:mission.k + 1] = mission.tracker.target
        calls += 1
    mission.tracker.close(K, complete=False)
    visits = [(v.hole, v.start, v.arrive, v.depart, v.transit_steps, v.dwell_steps, v.capped)
              for v in mission.tracker.visits]
    return V, pos, target, visits, mission.V_sum, calls


def _assert_same(problem, grid, make, K, **mission_kw):
    """The two paths from two fresh missions with fresh deciders from ``make()``."""
    results = []
    for compiled in (False, True):
        sched, decider = make()
        mission = _mission(problem, grid, sched, steps=K, **mission_kw)
        if hasattr(sched, "attach"):
            sched.attach(mission)
        results.append(_run(mission, decider, K, compiled))
    (V0, P0, T0, vis0, S0, calls0), (V1, P1, T1, vis1, S1, calls1) = results
    assert np.array_equal(V0, V1) and np.array_equal(P0, P1) and np.array_equal(T0, T1)
    assert vis0 == vis1 and S0 == S1
    assert len(vis0) >= 2                         # the run left a hole at least once
    assert calls1 < calls0 / 5                    # the compiled path made many steps per call
    return vis0


@pytest.fixture(scope="module")
def paper():
    problem = load_problem(PROBLEMS / "paper_4holes.toml")
    return problem, Grid.from_problem(problem)


@pytest.mark.parametrize("law", ["combined", "nearest", "gradient"])
def test_greedy_compiled_equals_step_by_step(paper, law):
    problem, grid = paper

    def make():
        g = GreedySchedule.from_problem(problem, grid)
        return g, g
    results = []
    for compiled in (False, True):
        g, _ = make()
        mission = _mission(problem, grid, g, law=law, steps=2500)
        results.append(_run(mission, g, 2500, compiled))
    assert all(np.array_equal(a, b) for a, b in zip(results[0][:3], results[1][:3]))
    assert results[0][3] == results[1][3] and results[0][4] == results[1][4] and len(results[0][3]) >= 3


def test_greedy_dwell_cap_and_the_horizon_of_the_ledger(tiny_problem):
    """A dwell cap short enough to end visits (``capped``), and a ledger whose announced horizon is
    passed (the compiled path leaves those steps to ``deposit``, which lifts the bound)."""
    grid = Grid.from_problem(tiny_problem)

    def make():
        g = GreedySchedule(grid, tiny_problem.weights, beta=1e-6, gamma=0.3, max_dwell=40)
        return g, g
    visits = _assert_same(tiny_problem, grid, make, 400, max_steps=250)
    assert any(v[-1] for v in visits)             # some visit left at the cap


@pytest.mark.parametrize("mode", ["theorem1", "free"])
def test_dwell_deciders_compiled_equal_step_by_step(paper, mode):
    """``DwellPolicy`` (``LeaveAt`` per visit, then the rule); in free mode a dwell of 0 and dwells
    reached before the last agent arrives."""
    problem, grid = paper
    first = [1, 3, 4, 2]

    def make():
        cont = Continuations(problem, grid, mode, first)
        g = GreedySchedule.from_problem(problem, grid, tour=first)
        return g, cont.decider(DwellPolicy((0.0, 40.0, 3.0, 120.0, 25.0, 0.0, 60.0)))
    _assert_same(problem, grid, make, 3000)


@pytest.mark.parametrize("mode", ["theorem1", "free"])
def test_planned_without_look_ahead_compiled_equals_step_by_step(tiny_problem, mode):
    grid = Grid.from_problem(tiny_problem)

    def make():
        s = PlannedSchedule.from_problem(tiny_problem, grid, 3, 400, mode=mode, rollout=False)
        return s, s
    _assert_same(tiny_problem, grid, make, 400)


def test_map_holes_without_zones_compiled_equals_step_by_step(tmp_path):
    """Holes that are sets of cells (``Grid.in_hole`` by cell), not ellipses."""
    problem = load_problem(_write(tmp_path, _blobs(), nogo="", starts="[[10.0, 70.0], [70.0, 10.0], [40.0, 40.0]]"))
    grid = Grid.from_problem(problem)
    assert grid.hole_kind == "mask" and getattr(grid, "zones", None) is None

    def make():
        g = GreedySchedule.from_problem(problem, grid)
        return g, g
    _assert_same(problem, grid, make, 600)


# ---------------------------------------------------------------------------------------------
# the promises, against one step at a time
# ---------------------------------------------------------------------------------------------
def _first_by_stepping(holds, k: int, limit: int = 5000) -> int | None:
    """The first n < ``limit`` with holds(k + n); None if there is none so soon."""
    for n in range(limit):
        if holds(k + n):
            return n
    return None


def _assert_first(got: int, holds, k: int, limit: int = 5000) -> None:
    """``got`` is the first n at which holds(k + n) (FOREVER: never): by stepping up to ``limit``, and
    beyond it (a bound of a/(1−a)·h steps with a near 1) by testing the step given and the one before."""
    expect = _first_by_stepping(holds, k, limit)
    if expect is not None:
        assert got == expect
    elif got == FOREVER:
        assert not holds(k + 10 ** 7)                 # a monotone condition: false this far on, false so far
    else:
        assert got >= limit and holds(k + got) and not holds(k + got - 1)


@settings(max_examples=200, deadline=None)
@given(n=st.integers(1, 5), start=st.integers(1, 50), data=st.data())
def test_steps_until_dwell_and_theorem1_by_stepping(n, start, data):
    """Random arrivals, a and dwells: the closed-form guess corrected by the conditions themselves
    gives the first step at which ``dwell_steps(k) ≥ d`` and ``theorem1_holds(k)`` hold."""
    grid = Grid.__new__(Grid)   # observe is not used (the visit starts after step 0): arrivals set by hand
    t = VisitTracker(grid, n)
    t.begin(start, 1, 0, data.draw(st.floats(0.0, 0.999)), np.zeros((n, 2)))
    arrivals = data.draw(st.lists(st.one_of(st.none(), st.integers(start + 1, start + 60)), min_size=n, max_size=n))
    for j, a in enumerate(arrivals):
        if a is not None:
            t.in_hole[j], t.arrive_j[j] = True, a
    k = max([start + 1] + [a for a in arrivals if a is not None])
    if t.in_hole.all():
        t._h = t.transit_steps(k)
        t._arrived_sum, t._team_arrive, t._all = int(t.arrive_j.sum()), int(t.arrive_j.max()), True
    k += data.draw(st.integers(0, 30))
    for dwell in (0.0, 1.0, data.draw(st.floats(0.0, 400.0))):
        _assert_first(t.steps_until_dwell(k, dwell), lambda s: t.dwell_steps(s) >= dwell, k)
    # an endless dwell is never reached: FOREVER, and false at every step (50 stepped, then 10^7 on)
    endless = t.steps_until_dwell(k, math.inf)
    assert endless == FOREVER
    _assert_first(endless, lambda s: t.dwell_steps(s) >= math.inf, k, limit=50)
    _assert_first(t.steps_until_theorem1(k), t.theorem1_holds, k)


def test_steps_until_theorem1_past_the_stepping_limit():
    # a = 0.999: the bound a/(1−a)·h is ~1,000 times the transit; the answer lies past 5,000 steps of
    # stepping (found by hypothesis: the stepping oracle once took that for "never")
    t = VisitTracker(Grid.__new__(Grid), 1)
    t.begin(1, 1, 0, 0.999, np.zeros((1, 2)))
    t.in_hole[0], t.arrive_j[0] = True, 8
    t._h = t.transit_steps(8)
    t._arrived_sum, t._team_arrive, t._all = 8, 8, True
    got = t.steps_until_theorem1(8)
    assert 5000 < got < FOREVER
    assert t.theorem1_holds(8 + got) and not t.theorem1_holds(8 + got - 1)
    assert abs(t.dwell_steps(8 + got) - 999 * t.transit_steps(8)) <= 1   # h′ ≈ 999·h at the first step


@settings(max_examples=300, deadline=None)
@given(hole=st.integers(1, 4), angle=st.floats(0.0, 2 * math.pi), scale=st.floats(0.9, 1.1))
def test_surely_outside_never_contradicts_grid_in_hole(paper, hole, angle, scale):
    """Points around the rim of a hole's ellipse: "surely outside" implies ``Grid.in_hole`` says outside."""
    problem, grid = paper
    mean, inv_cov = grid.means[hole - 1], grid.hole_inv_cov[hole - 1]
    u = np.array([math.cos(angle), math.sin(angle)])
    p = mean + scale * grid.radius * u / math.sqrt(u @ inv_cov @ u)   # on the rim for scale = 1
    lx, ly, ux, uy, res, nx, ny = PaperMotion(grid, 1.0)._geometry
    outside = _surely_outside(p[0], p[1], 0, mean, inv_cov, grid.radius, grid.hole_mask, np.uint64(hole - 1),
                              lx, ly, ux, uy, res, nx, ny)
    if outside:
        assert not grid.in_hole(p[None, :], hole)[0]
    if scale < 0.999999 or scale > 1.000001:     # away from the rim the answer is certain either way
        assert outside == (scale > 1.0)


_FIRST_IN_A_FRESH_CACHE = """
import sys
import numpy as np
from ergoplan.density import DensityLedger, Grid
from ergoplan.motion.paper import PaperMotion
from ergoplan.problem import load_problem


def line(path):
    grid = Grid.from_problem(load_problem(path))
    ledger = DensityLedger(grid, 3, 400)
    start = np.array([[100.0, 100.0], [150.0, 150.0], [300.0, 120.0]])
    pos, made, why, V_sum = PaperMotion(grid, 1.0).steps(ledger, start, np.zeros(3, dtype=bool), 1, 300, None, 0.0)
    return f"{pos.tobytes().hex()} {made} {why} {V_sum!r} {ledger.kernel_view().S.tobytes().hex()}"


if __name__ == "__main__":
    print(line(sys.argv[1]))
"""


#: what allocates in a numba kernel's body: numpy's constructors, copies, sorts, lists and dicts
_ALLOCATES = re.compile(r"np\.(empty|zeros|ones|full)(_like)?\b|np\.(array|asarray|concatenate|arange|copy|sort)\b"
                        r"|\.copy\(\)|\.sort\(\)|\[\s*\]|\blist\(|\bdict\(")


def _kernels_called(root) -> dict:
    """Every numba kernel ``root`` calls, directly or through others (by the names in their code), with
    its source."""
    from numba.core.registry import CPUDispatcher

    found, todo = {}, [root]
    while todo:
        kernel = todo.pop()
        if kernel in found:
            continue
        found[kernel] = inspect.getsource(kernel.py_func)
        names = kernel.py_func.__globals__
        todo += [names[n] for n in kernel.py_func.__code__.co_names if isinstance(names.get(n), CPUDispatcher)]
    return found


@pytest.mark.parametrize("loop", ["paper_steps", "zone_steps"])
def test_a_loop_without_reference_counts_calls_no_kernel_that_allocates_unless_it_says_so(loop):
    """The loops compiled without numba's reference counts allocate nothing, and every kernel they reach
    either allocates nothing either (its body read for numpy's constructors, copies, sorts, lists and dicts,
    the docstring left out) or states ``_nrt=True``, so that it never inherits the loop's setting (the
    slow case below compiles it so in a fresh cache)."""
    from ergoplan.sim import zone_kernels

    root = {"paper_steps": paper_steps, "zone_steps": zone_kernels.zone_steps}[loop]
    kernels = _kernels_called(root)
    assert root.targetoptions.get("_nrt") is False
    assert len(kernels) > 10                      # the walk reached the law's and the deposit's kernels
    stated = {k.py_func.__name__ for k in kernels if k.targetoptions.get("_nrt") is True}
    assert "deposit_step" in stated
    for kernel, source in kernels.items():
        body = source.split('"""')[2] if source.count('"""') >= 2 else source
        if kernel.targetoptions.get("_nrt") is not True:
            assert not _ALLOCATES.search(body), f"{kernel.py_func.__name__} allocates: state _nrt=True"
    assert _ALLOCATES.search("    new = np.empty_like(positions)")   # the pattern sees what it is for


@pytest.mark.slow   # ~30 s: the child compiles the loop's kernels afresh
def test_the_loop_without_reference_counts_compiles_first_in_a_fresh_cache(tmp_path):
    """``paper_steps`` is compiled without numba's reference counts, and a kernel it calls inherits that
    setting when compiled from it first, unless the kernel states its own: ``deposit_step`` sorts (numba's
    sort allocates), so it states ``_nrt=True``. A fresh cache with the loop as the first thing compiled —
    before the ledger's own deposit ever runs — must compile and make this process's steps to the bit."""
    import os
    import subprocess
    import sys

    script = tmp_path / "first.py"
    script.write_text(_FIRST_IN_A_FRESH_CACHE)
    path = str(PROBLEMS / "paper_4holes.toml")
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    child = subprocess.run([sys.executable, str(script), path], env=env, capture_output=True, text=True,
                           timeout=600)
    assert child.returncode == 0, child.stderr[-2000:]
    here = {"__name__": "here"}
    exec(_FIRST_IN_A_FRESH_CACHE, here)
    expected = here["line"](path)
    assert child.stdout.strip() == expected
    made = int(expected.split()[1])
    assert made > 0                              # the loop itself made steps
