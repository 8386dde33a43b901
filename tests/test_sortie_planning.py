"""The planners with sorties (issue 32, item 2): the forecast of who is in the air when, the whole team's
model on the airborne clock, the choice at a return (resume the hole left or go on), the split's allocation
over the forecast agent-time. Oracles: hand counts of the sortie timeline, the model's own mass balance,
runs with the choice forced."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ergoplan.density import Grid
from ergoplan.problem import parse_problem
from ergoplan.sim import simulate
from ergoplan.sim.sorties import make_state
from test_sorties import ONE

# a heavy hole near the landing points and a light one far off: after a sortie in the heavy hole, the
# way out to the light one costs most of the next sortie
NEAR_FAR = """
name = "near-far"
[domain]
lower = [0.0, 0.0]
upper = [30.0, 30.0]
resolution = 1.0
[[components]]
weight = 0.8
mean = [6.0, 15.0]
cov = [[3.0, 0.0], [0.0, 3.0]]
[[components]]
weight = 0.2
mean = [26.0, 26.0]
cov = [[2.0, 0.0], [0.0, 2.0]]
[agents]
start = [[2.0, 15.0], [2.0, 14.0]]
v_max = 1.0
endurance = 2.0
turnaround = 0.2
[run]
step_seconds = 2.0
steps = 300
"""


def test_forecast_counts_the_sortie_timeline_by_hand():
    # endurance 1 min at 2 s: B = 30 airborne steps; turnaround 0.2 min: G = 6 steps; K = 100
    p = parse_problem(ONE.format(extra="endurance = 1.0\nturnaround = 0.2", start="[[2.0, 10.0]]", steps=100),
                      "one.toml")
    grid = Grid.from_problem(p)
    st = make_state(p, grid, 1, 100, split=False)
    plan = st.plan
    # the leg: the free (here straight) path from the landing point to the hole's nearest cell, at v = 1
    xs, ys = grid.centres()
    ix, iy = np.nonzero(grid.hole_mask_2d(1))
    d = float(np.min(np.hypot(xs[ix] - 2.0, ys[iy] - 10.0)))
    leg = math.ceil(d / 1.0 - 1e-9)
    assert plan.leg[0] == leg
    # by hand: sortie 1 takes off at 0, lands at 30 (deposits 1 … 29 after k = 0); sortie 2 at 36 … 65;
    # sortie 3 at 72, cut by the horizon at 100 (deposits 72 … 99) if a useful sortie still fits
    assert 100 - 72 >= plan.need[0]
    air, over = st.forecast(0)
    assert air[0] == 29 + 30 + 28
    assert over[0] == min(leg, 29) + min(2 * leg, 30) + min(2 * leg, 28)
    # a window: the steps 1 … 50 hold 29 of sortie 1 and 15 of sortie 2 (36 … 50)
    air, over = st.forecast(0, 50)
    assert air[0] == 29 + 15 and over[0] == min(leg, 29) + min(2 * leg, 15)
    # on the ground after a landing at 30: the next takeoff at 36
    st.mode[0], st.landed[0] = 3, 30
    air, _ = st.forecast(31)
    assert air[0] == 30 + 28
    assert st.left_in_sortie(31)[0] == 0


def test_the_team_model_runs_on_the_airborne_clock(monkeypatch):
    # every plan the whole team makes balances its masses: Σ_r Z_r = k0 + 1 (team deposits, the ways out and
    # home counted in Ω_1), and its horizon is no later than the forecast airborne steps allow
    import ergoplan.schedule.plan.planner as planner_module

    made = []
    original = planner_module.Planner.inputs

    def spy(self, k0, Z0, *args, **kw):
        inp = original(self, k0, Z0, *args, **kw)
        air, over = self.sorties.forecast(int(k0))
        made.append((int(k0), np.array(Z0, dtype=float), inp, float(np.mean(air))))
        return inp

    monkeypatch.setattr(planner_module.Planner, "inputs", spy)
    p = parse_problem(NEAR_FAR, "nf.toml")
    simulate(p, schedule="planned", motion="paper", schedule_options={"rollout": False})
    assert any(k > 0 for k, *_ in made)
    for k, measured, inp, air in made:
        assert float(inp.Z0.sum()) == pytest.approx(inp.k0 + 1, abs=1e-6)
        assert np.array_equal(inp.Z0[1:], measured[1:])        # the holes' masses as measured
        assert inp.Z0[0] > measured[0] - 1.0                    # Ω_1: raised by the legs to come (less a fraction)
        assert inp.horizon - inp.k0 <= air + 1e-9            # only airborne steps are planned


@pytest.mark.early
def test_a_return_resumes_the_near_heavy_hole_when_that_is_lower():
    import ergoplan.schedule.rollout as rollout

    p = parse_problem(NEAR_FAR, "nf.toml")
    t = simulate(p, schedule="planned", motion="paper")
    s = t.summary()
    choices = s["plan_sortie_choices"]
    assert choices[0][1] == "resume"
    hole_visits = [v for v in t.visits if v.kind == "hole"]
    assert hole_visits[0].hole == hole_visits[1].hole == 1
    # the simulation that chose it is the run: the run ends on its last prediction
    assert s["V_integral"] == pytest.approx(s["plan_rollout_predicted"][-1], rel=1e-12)
    # against the same run with every return going on to the tour's next hole (the rule before the choice)
    mp = pytest.MonkeyPatch()
    mp.setattr(rollout.LookAhead, "choose_after_return", lambda self, continuations, on: False)
    try:
        forced = simulate(p, schedule="planned", motion="paper").summary()
    finally:
        mp.undo()
    assert [c for _, c in forced["plan_sortie_choices"]] == ["on"] * len(forced["plan_sortie_choices"])
    assert s["V_integral"] < forced["V_integral"]


def test_the_model_chooses_at_a_return_without_the_look_ahead():
    p = parse_problem(NEAR_FAR, "nf.toml")
    s = simulate(p, schedule="planned", motion="paper", schedule_options={"rollout": False}).summary()
    assert s["plan_sortie_choices"][0][1] == "resume"
    assert all(c in ("resume", "on") for _, c in s["plan_sortie_choices"])


def test_the_split_allocation_sees_the_forecast_agent_time():
    # an agent on the ground for most of the window brings fewer deposits: the allocation QP is given the
    # forecast airborne steps (less the legs) and the deposit count made so far plus the forecast ones
    p = parse_problem(NEAR_FAR, "nf.toml")
    grid = Grid.from_problem(p)
    from ergoplan.schedule.split import PlannedSplitSchedule

    sched = PlannedSplitSchedule.from_problem(p, grid, 2, 300)
    seen = []
    sched.qp.solve = lambda Z, T, M_T: seen.append((T, M_T)) or np.array([1.0, 1.0])
    st = make_state(p, grid, 2, 300, split=True)
    sched.use_sorties(st)
    sched.allocation(np.zeros(2), 10, T=100, M=22.0)
    air, over = st.forecast(10, 110)
    assert seen[-1] == (pytest.approx(float(np.mean(air - over))), pytest.approx(22.0 + float(air.sum())))
    assert air.sum() < 2 * 100                                  # the window holds a landing
    sched.use_sorties(None)
    sched.allocation(np.zeros(2), 10, T=100)
    assert seen[-1] == (100, 2 * (10 + 100 + 1))                # without sorties: the mission's clock


def test_ergoplan_plan_with_sorties_is_on_the_airborne_clock():
    from ergoplan.schedule.plan import solve_plan

    p = parse_problem(NEAR_FAR, "nf.toml")
    state = lambda grid, n, K: make_state(p, grid, n, K, split=False)
    out = solve_plan(p, sortie_state=state).to_json()
    assert out["status"] == "solved" and out["clock"] == "airborne" and "airborne clock" in out["model"]
    # the plan ends when the team's forecast airborne steps from step 0 run out (its step 0 included)
    st = make_state(p, Grid.from_problem(p), 2, 300, split=False)
    air, _ = st.forecast(0)
    assert out["visits"][-1]["depart"] == round(float(np.mean(air)))
    assert out["visits"][-1]["depart"] < 300
    plain = solve_plan(parse_problem(NEAR_FAR.replace("endurance = 2.0\nturnaround = 0.2\n", ""), "nf.toml"))
    with pytest.raises(ValueError, match="sortie_state"):
        solve_plan(p)
    assert plain.to_json()["clock"] == "mission" and plain.to_json()["visits"][-1]["depart"] == 300
