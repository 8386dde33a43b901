"""Split teams (``--split on``): each agent its own target hole and visits, Theorem 1 per agent, every
figure recomputed from the trace with the plain-numpy oracle of conftest."""
from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import ROOT, TINY_TOML as TINY, Oracle, assert_one_line_error, small_problem_text
from ergoplan.cli import main
from ergoplan.problem import parse_problem
from ergoplan.schedule.split import AllocationQP, PlannedSplitSchedule, assign_first_holes, next_hole, time_share
from ergoplan.schedule.split_rollout import SplitLookAhead, SplitLookAheadSettings
from ergoplan.sim import simulate

# two holes far apart, one agent starting in each: both are in their own hole from step 0
TWO = small_problem_text(edits={"start = [[30.0, 35.0], [5.0, 5.0], [55.0, 35.0]]":
                                "start = [[15.0, 20.0], [45.0, 15.0], [30.0, 35.0]]"})


#: the planned split's look-ahead over a short window (schedule.split_rollout), for tests
LOOK = {"rollout_window": 400, "rollout_holds": (30, 120)}


@pytest.fixture(scope="module")
def two():
    return parse_problem(TWO, "two.toml")


@pytest.fixture(scope="module")
def split_run(two):
    return simulate(two, schedule="greedy", split=True, agents=2, steps=300, progress=False)


def test_two_agents_in_two_holes_at_once(two, split_run):
    tr = split_run
    assert tr.split and tr.agent_target.shape == tr.agent_phase.shape == (301, 2)
    both_in = (tr.agent_phase[:, 0] == 1) & (tr.agent_phase[:, 1] == 1) & (tr.agent_target[:, 0] != tr.agent_target[:, 1])
    assert both_in[0] and both_in.sum() > 50           # at step 0 already, and for long stretches
    oracle = Oracle(two)                               # each deposit where its agent is: V from positions alone
    np.testing.assert_allclose(tr.V, oracle.V_series(tr.positions), rtol=0, atol=1e-10)
    for k in np.flatnonzero(both_in)[:20]:             # agent j inside its own target hole's ellipse
        for j in range(2):
            mask = oracle.hole_masks[tr.agent_target[k, j] - 1]
            p = tr.positions[k, j]
            ix, iy = int(p[0]), int(p[1])
            assert mask[max(ix - 2, 0):ix + 3, max(iy - 2, 0):iy + 3].any()


def test_each_visit_recorded_once_per_agent(split_run):
    visits = split_run.visits
    assert {v.agent for v in visits} == {0, 1}
    for j in (0, 1):
        mine = [v for v in visits if v.agent == j]
        assert mine[0].start == 0
        for a, b in zip(mine, mine[1:]):               # back to back: one visit ends where the next starts
            assert a.complete and a.depart == b.start and b.start >= a.start
        assert not mine[-1].complete


def _omega2_mass(oracle, positions, k):
    """∫_{Ω2} ρ_k dx recomputed from positions[0..k] (eq. 4) and the oracle's hole masks."""
    S = sum(oracle.deposit(p) for step in positions[:k + 1] for p in step)
    omega2 = np.zeros_like(S, dtype=bool)
    for m in oracle.hole_masks:
        omega2 |= m
    return float((S / (positions.shape[1] * (k + 1)))[omega2].sum() * oracle.dA)


def test_per_agent_theorem1_recomputed_from_the_trace(tiny_problem):
    """h = the agent's own transit steps, h' its own dwell, a = ∫_{Ω2} ρ at the start of its transit."""
    tr = simulate(tiny_problem, schedule="greedy", split=True, agents=3, steps=250, progress=False)
    oracle = Oracle(tiny_problem)
    checked = 0
    for v in tr.visits:
        if not v.complete or v.start == 0:
            continue
        j = v.agent
        inside = np.flatnonzero((tr.agent_phase[v.start + 1:, j] == 1)) + v.start + 1
        arrive = int(inside[0])
        assert tr.agent_target[arrive, j] == v.hole and v.arrive == arrive
        h, hp = arrive - v.start - 1, v.depart - arrive + 1
        a = _omega2_mass(oracle, tr.positions, v.start)
        bound = a / (1 - a) * h if h > 0 else 0.0
        assert (v.transit_steps, v.dwell_steps) == (h, hp)
        assert v.a == pytest.approx(a, abs=1e-9) and v.theorem1_bound == pytest.approx(bound, rel=1e-9, abs=1e-9)
        assert v.theorem1_ok == (hp > bound)
        checked += 1
        if checked == 4:
            break
    assert checked == 4


def test_one_agent_split_runs_to_completion(tiny_problem):
    tr = simulate(tiny_problem, schedule="greedy", split=True, agents=1, steps=400, progress=False)
    assert len(tr.V) == 401 and len(tr.visits) >= 3 and all(v.agent == 0 for v in tr.visits)
    assert tr.summary()["max_step"] <= 3.0


@pytest.mark.parametrize("mode", ["theorem1", "free"])
def test_planned_split_meets_theorem1_per_agent(tiny_problem, mode):
    # three agents over two holes (r ≈ 1.8 / 1.2: one stays in each, one floats)
    # theorem1 with the look-ahead on, over a short window: its holds only ever delay a move, and the
    # carrier is checked as ever when the move is made
    look = mode == "theorem1"
    tr = simulate(tiny_problem, schedule="planned", mode=mode, split=True, agents=3, steps=3000, progress=False,
                  schedule_options=LOOK if look else {"rollout": False})
    assert (tr.summary()["plan_split_rollout_decisions"] > 0) == look
    done = [v for v in tr.visits if v.complete]
    assert len([v for v in done if v.start > 0]) >= 3          # moves after the first holes
    assert all(v.theorem1_ok or v.capped for v in done)        # the carriers have dwelt for long
    assert tr.summary()["max_step"] <= 3.0 + 1e-12


def test_theorem1_holds_a_lone_floater_that_free_mode_moves():
    # one agent, a band so narrow that it would leave before its own bound: theorem1 mode waits
    opts = {"hysteresis": 0.05, "rollout": False}   # the plan's own band, no look-ahead to hold it
    held = simulate(parse_problem(TINY, "tiny.toml"), schedule="planned", mode="theorem1", split=True, agents=1,
                    steps=800, progress=False, schedule_options=opts)
    free = simulate(parse_problem(TINY, "tiny.toml"), schedule="planned", mode="free", split=True, agents=1,
                    steps=800, progress=False, schedule_options=opts)
    moved = [v for v in held.visits if v.complete and v.start > 0]
    assert len(moved) >= 5 and all(v.theorem1_ok for v in moved)
    assert any(not v.theorem1_ok for v in free.visits if v.complete and v.start > 0)


def test_allocation_qp_by_hand():
    qp = AllocationQP(np.array([0.5, 0.5]), np.array([1.0, 1.0]), 2)
    np.testing.assert_allclose(qp.solve(np.zeros(2), 100, 2 * 101), [1.0, 1.0], atol=1e-5)
    # hole 1 already holds its share at the window's end: the whole team goes to hole 2
    r = qp.solve(np.array([101.0, 0.0]), 50, 2 * 101)
    np.testing.assert_allclose(r, [0.0, 2.0], atol=1e-4)
    qp3 = AllocationQP(np.array([0.3, 0.3, 0.4]), np.ones(3), 4)
    r = qp3.solve(np.zeros(3), 200, 4 * 201)        # Σ r = N and 0 ≤ r ≤ N; r ∝ t without history
    assert r.sum() == pytest.approx(4, abs=1e-6) and np.all(r >= -1e-9)
    np.testing.assert_allclose(r, [1.2, 1.2, 1.6], atol=1e-4)


def test_first_holes_are_an_assignment():
    means = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    weights = np.array([0.2, 0.3, 0.5])
    starts = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])   # all nearest hole 1
    holes = assign_first_holes(means, weights, starts)
    assert sorted(holes) == [1, 2, 3]                          # no hole twice while one has none
    holes = assign_first_holes(means, weights, np.vstack([starts, [[19.0, 0.0]]]))
    assert sorted(holes) == [1, 2, 3, 3] or sorted(holes).count(3) + sorted(holes).count(1) == 3
    assert len(set(holes)) == 3


def test_next_hole_by_deficit_per_agent():
    # hole 2 lacks most but already has two agents; hole 3 lacks half as much with none: hole 3
    assert next_hole(np.array([0.0, 0.2, 0.1]), 1000.0, np.array([0, 2, 0]), np.zeros(3), leaving=1) == 3
    # the same, but hole 3 is 80 steps away and hole 2 close: 0.2·1000/3 − 0 > 0.1·1000 − 80
    assert next_hole(np.array([0.0, 0.2, 0.1]), 1000.0, np.array([0, 2, 0]), np.array([0, 0, 80.0]), leaving=1) == 2
    assert next_hole(np.array([0.9, 0.0, 0.0]), 1000.0, np.zeros(3), np.zeros(3), leaving=1) != 1


def test_split_with_smc_is_a_flag_error(problem_file, capsys):
    code = main(["run", str(problem_file()), "--motion", "smc", "--split", "on", "--steps", "5", "--out",
                 str(problem_file().parent / "o")])
    assert_one_line_error(code, capsys.readouterr().err, "--split")
    assert not (problem_file().parent / "o").exists()


def test_whole_team_unchanged_and_outputs_repeat_its_target(tiny_problem, oracle_for):
    """The whole team's run (the default) is the one ``split=False`` names, its V_k the oracle's of its
    positions, and its per-agent outputs repeat the team's target and phase."""
    tr = simulate(tiny_problem, schedule="greedy", steps=400, progress=False)
    off = simulate(tiny_problem, schedule="greedy", steps=400, split=False, progress=False)
    assert not tr.split and tr.V.tobytes() == off.V.tobytes() and tr.positions.tobytes() == off.positions.tobytes()
    np.testing.assert_allclose(tr.V, oracle_for(tiny_problem).V_series(tr.positions), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(tr.agent_target, np.repeat(tr.target[:, None], tr.agents, axis=1))
    np.testing.assert_array_equal(tr.agent_phase, np.repeat(tr.phase[:, None], tr.agents, axis=1))
    assert all(v.agent == list(range(tr.agents)) for v in tr.visits)


def test_outputs_are_per_agent(split_run, tmp_path):
    from ergoplan.trace import write_run
    write_run(split_run, tmp_path)
    z = np.load(tmp_path / "trace.npz")
    np.testing.assert_array_equal(z["agent_target"], split_run.agent_target)
    rows = (tmp_path / "waypoints.csv").read_text().splitlines()
    assert rows[0] == "k,agent,x,y,target,phase"
    k, agent, _, _, target, phase = rows[1 + 2 * 10 + 1].split(",")   # step 10, agent 2 (1-based)
    assert (int(k), int(agent)) == (10, 2)
    assert (int(target), int(phase)) == (split_run.agent_target[10, 1], split_run.agent_phase[10, 1])
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["split"] is True and all(isinstance(v["agent"], int) for v in s["visits"])


@pytest.mark.parametrize("mode", ["theorem1", "free"])
def test_split_plan_is_feasible_and_meets_theorem1(problem_file, tmp_path, mode, capsys):
    """``plan --split on`` on the tiny problem: every agent's visits chain (each starts where the last
    departed), transit/dwell agree with start/arrive/depart, and in theorem1 mode every complete visit's
    dwell exceeds a/(1−a)·h, recomputed here from its own fields."""
    out = tmp_path / "plan.json"
    assert main(["plan", str(problem_file(steps=600)), "--split", "on", "--mode", mode, "--out", str(out)]) == 0
    plan = json.loads(out.read_text())
    assert plan["split"] and plan["agents"] == 3 and plan["steps"] == 600
    for j in range(3):
        mine = [v for v in plan["visits"] if v["agent"] == j]
        assert mine[0]["start"] == 0 and mine[0]["hole"] == plan["first_holes"][j]
        for a, b in zip(mine, mine[1:]):
            assert a["complete"] and a["depart"] == b["start"] and a["hole"] != b["hole"]
        for v in mine:
            first = v["start"] == 0
            assert v["arrive"] == v["start"] + v["transit_steps"] + (0 if first else 1)
            if v["complete"]:
                assert v["dwell_steps"] == v["depart"] - v["arrive"] + 1
                h, a = v["transit_steps"], v["a"]
                bound = a / (1 - a) * h if h > 0 else 0.0
                assert v["theorem1_ok"] == (v["dwell_steps"] > bound)
                if mode == "theorem1":
                    assert v["theorem1_ok"]
    assert 0 < plan["predicted_V_integral"] < 2 * 601


# four holes on a line, 10 apart: hole 1 at 0, 2 at 10, 3 at 20, 4 at 30
LINE = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0]])


def test_time_share_wraps_the_fractional_parts_by_hand():
    # eight agents, r = (2.4, 1.6, 3.2, 0.8): 2 + 1 + 3 + 0 stay; the parts 0.4 + 0.6 and 0.2 + 0.8 make two
    # floaters, and laid as 1, 2, 3, 4 each serves two neighbours (cycles 20 + 20; any other order is longer)
    base, floaters = time_share(np.array([2.4, 1.6, 3.2, 0.8]), LINE)
    assert list(base) == [2, 1, 3, 0] and floaters == [[1, 2], [3, 4]]
    # holes 2 and 3 swapped in space (1 at 0, 3 at 10, 2 at 20, 4 at 30): laid 1, 3, 2, 4 the cycles are
    # shorter (40 + 20) but a floater serves three holes; two holes each (40 + 40) is the plan
    assert time_share(np.array([2.4, 1.6, 3.2, 0.8]), LINE[[0, 2, 1, 3]])[1] == [[1, 2], [3, 4]]
    # fractional parts that pair two ways: the shorter cycles win ((1, 4) 10 apart, (2, 3) 10 apart)
    near = np.array([[0.0, 0.0], [50.0, 0.0], [60.0, 0.0], [10.0, 0.0]])
    assert time_share(np.array([1.5, 1.5, 1.5, 1.5]), near)[1] == [[1, 4], [2, 3]]
    # one agent over four holes: one floater serving them all
    base, floaters = time_share(np.array([0.3, 0.2, 0.4, 0.1]), LINE)
    assert list(base) == [0, 0, 0, 0] and len(floaters) == 1 and sorted(floaters[0]) == [1, 2, 3, 4]
    # a part within snap (0.05) of a whole agent is rounded to it: no floater for 0.001 of an agent
    base, floaters = time_share(np.array([1.499, 1.001, 1.998, 0.502]), LINE)
    assert list(base) == [1, 1, 2, 0] and floaters == [[1, 4]]
    # integers: nobody floats
    assert time_share(np.array([1.0, 2.0, 0.0, 1.0]), LINE)[1] == []
    # a cut leaving a floater only a sliver (0.999 + 0.001) of a hole does not list that hole for it
    base, floaters = time_share(np.array([0.4, 0.599, 0.201, 0.8]), LINE)
    assert floaters == [[1, 2], [3, 4]]


class _Agent:
    def __init__(self, hole, arrive, ok=True):
        self.target, self.team_arrive, self.all_arrived, self._ok = hole, arrive, True, ok

    def theorem1_holds(self, k):
        return self._ok


class _Tracker:
    def __init__(self, agents):
        self.agents = agents
        self.target = np.array([a.target for a in agents])
        self.in_hole = np.ones(len(agents), dtype=bool)


class _Ledger:
    def __init__(self, masses, M):
        self._m, self.M = np.asarray(masses, float), float(M)

    def hole_masses(self):
        return self._m


class _Grid:
    n_holes = 2
    means = np.array([[0.0, 0.0], [10.0, 0.0]])
    hole_target = np.array([0.25, 0.75])
    radius = 1.0


def _two_hole_schedule(mode="theorem1"):
    import ergoplan.schedule.split as split

    sched = object.__new__(PlannedSplitSchedule)   # the rule alone: a two-hole line, no grid to build
    sched.grid, sched.N, sched.K, sched.mode, sched.max_dwell = _Grid(), 2, 1000, mode, 2000
    sched.window, sched.window_fraction, sched.replan_every, sched.hysteresis = 400, 0.5, 10, 2.0
    sched.qp = split.AllocationQP(_Grid.hole_target, np.ones(2), 2)
    sched.base, sched.floaters, sched.at = np.array([0, 1]), [[1, 2]], [1]
    sched.passes, sched._events, sched._last, sched.allocations = [1, 1], None, -1, []
    sched.look_ahead = SplitLookAhead(SplitLookAheadSettings(rollout=False), sched.K)   # never attached
    return sched


def test_a_floater_leaves_once_its_hole_is_a_band_over_its_share():
    # M = 200 deposits at k = 100: the band is 2·√100 = 20 deposits. Hole 1 (share 0.25 → 50) holds 65:
    # 15 over, the floater stays; at 75 (25 over) it leaves for hole 2, which holds less than its share
    sched = _two_hole_schedule()
    agents = [_Agent(1, 10), _Agent(2, 0)]
    assert sched.decide(100, _Ledger([65 / 200, 120 / 200], 200), _Tracker(agents)) == {}
    sched._events = None
    moves = sched.decide(100, _Ledger([75 / 200, 120 / 200], 200), _Tracker(agents))
    assert list(moves) == [0] and moves[0].hole == 2 and sched.at == [2]
    # hole 2 not short of its share: the floater has nowhere to go
    sched = _two_hole_schedule()
    sched.decide(100, _Ledger([75 / 200, 150 / 200], 200), _Tracker(agents)) == {}


def test_any_agent_that_may_leave_carries_the_floaters_move():
    # the floater's own agent (arrived last, its Theorem 1 bound not yet met) stays; the agent there
    # longest goes instead; with nobody free to leave, nobody moves (the move waits)
    sched = _two_hole_schedule()
    sched.at = [2]
    agents = [_Agent(1, 0), _Agent(2, 0), _Agent(2, 90, ok=False)]
    moves = sched.decide(100, _Ledger([20 / 200, 175 / 200], 200), _Tracker(agents))
    assert list(moves) == [1] and moves[1].hole == 1
    sched = _two_hole_schedule()
    sched.at = [2]
    agents = [_Agent(1, 0), _Agent(2, 90, ok=False)]
    assert sched.decide(100, _Ledger([20 / 200, 175 / 200], 200), _Tracker(agents)) == {}
    sched = _two_hole_schedule(mode="free")        # free mode: Theorem 1 does not hold anyone
    sched.at = [2]
    assert list(sched.decide(100, _Ledger([20 / 200, 175 / 200], 200), _Tracker(agents))) == [1]


def test_split_mpc_groups_in_worker_processes_move_as_in_series(tmp_path):
    # two agents, each in its own hole from step 0: two groups every step, one steered here and one in a
    # forked worker, or both here — the same positions and MPC figures to the last bit, and the worker
    # ends with the run. In a fresh process: this one may have threads alive (then nothing is forked).
    import subprocess
    import sys
    import textwrap

    (tmp_path / "two.toml").write_text(TWO)
    code = textwrap.dedent("""
        import json, sys
        import multiprocessing as mp
        import numpy as np
        from ergoplan.problem import load_problem
        from ergoplan.sim import simulate

        two = load_problem(sys.argv[1])
        runs = [simulate(two, schedule="greedy", motion="mpc", split=True, agents=2, steps=12, progress=False,
                         motion_options={"workers": n}) for n in (1, 2)]
        left = [p.name for p in mp.active_children()]
        np.savez(sys.argv[2], *[r.positions for r in runs])
        print(json.dumps({"extra": [r.extra for r in runs], "left": left}, default=str))
    """)
    done = subprocess.run([sys.executable, "-c", code, str(tmp_path / "two.toml"), str(tmp_path / "pos.npz")],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.strip().splitlines()[-1])
    serial, forked = out["extra"]
    with np.load(tmp_path / "pos.npz") as z:
        assert np.array_equal(z["arr_0"], z["arr_1"])
    assert serial["mpc_solves"] == forked["mpc_solves"] > 12   # some steps solved both groups
    for key in ("mpc_groups", "mpc_statuses", "mpc_fallbacks", "mpc_resolves", "mpc_transit_steps"):
        assert serial[key] == forked[key], key
    # both start in hole 1 (one build, size 2), then split (size 1): built again in the worker
    assert (serial["mpc_builds"], forked["mpc_builds"]) == (2, 3)
    assert "ergoplan-split-mpc" not in out["left"]


# ---------------------------------------------------------------------------------------------
# the planned split's look-ahead (schedule.split_rollout)
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def looked(two):
    return simulate(two, schedule="planned", split=True, agents=3, steps=1500, progress=False,
                    schedule_options={**LOOK, "rollout_workers": 1})


def test_split_look_ahead_is_the_same_serial_and_forked(looked, tmp_path):
    # forked in a fresh process: this one may have threads alive (then nothing is forked)
    import subprocess
    import sys
    import textwrap

    (tmp_path / "two.toml").write_text(TWO)
    code = textwrap.dedent(f"""
        import json, numpy as np
        from ergoplan.problem import load_problem
        from ergoplan.sim import simulate
        tr = simulate(load_problem({str(tmp_path / "two.toml")!r}), schedule="planned", split=True, agents=3,
                      steps=1500, progress=False, schedule_options={{**{LOOK!r}, "rollout_workers": 2}})
        np.save({str(tmp_path / "positions.npy")!r}, tr.positions)
        s = tr.summary()
        print(json.dumps([s["plan_split_rollout_workers"], s["plan_split_rollout_choices"]]))
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    workers, choices = json.loads(done.stdout)
    s = looked.summary()
    assert s["plan_split_rollout"] and s["plan_split_rollout_decisions"] >= 3 and s["plan_split_rollout_held"] >= 1
    assert workers == 2 and s["plan_split_rollout_workers"] == 1
    assert choices == json.loads(json.dumps(s["plan_split_rollout_choices"]))
    np.testing.assert_array_equal(np.load(tmp_path / "positions.npy"), looked.positions)


def test_split_look_ahead_values_are_independent_runs_and_the_lowest_is_taken(two, looked, monkeypatch):
    """The first decision's candidates, re-run from step 0 as whole runs without the look-ahead: "now" is
    the plain plan, "hold d" the plain plan with no one leaving for d steps from the decision's step —
    each run's Σ_{0..end} V_k is the value the look-ahead simulated on its clone, and it took the lowest."""
    first = looked.summary()["plan_split_rollout_choices"][0]
    k0, end, values = first["k"], first["window_end"], first["values"]
    assert first["hold"] == min(map(int, values), key=lambda d: (values[str(d)], d != 0))
    plain = PlannedSplitSchedule.plan

    def run(hold: int) -> float:
        def held(self, k, ledger, tracker):
            return {} if k0 <= k < k0 + hold else plain(self, k, ledger, tracker)

        monkeypatch.setattr(PlannedSplitSchedule, "decide", held)
        tr = simulate(two, schedule="planned", split=True, agents=3, steps=end, progress=False, look_ahead=False)
        return float(tr.V.sum())

    for d, value in values.items():
        assert run(int(d)) == pytest.approx(value, rel=1e-12, abs=0), d
    # before the first decision the look-ahead's run is the plain plan's
    monkeypatch.undo()
    off = simulate(two, schedule="planned", split=True, agents=3, steps=1500, progress=False, look_ahead=False)
    np.testing.assert_array_equal(off.positions[:k0 + 1], looked.positions[:k0 + 1])
    assert off.summary()["plan_split_rollout"] is False


def test_split_look_ahead_needs_a_motion_without_state(two):
    tr = simulate(two, schedule="planned", motion="mpc", split=True, agents=3, steps=20, progress=False)
    s = tr.summary()
    assert s["plan_split_rollout"] is False and s["plan_split_rollout_runs"] == 0
