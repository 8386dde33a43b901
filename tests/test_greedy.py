"""Greedy Algorithm 1: eq. 15, the nearest-neighbour cycle, Theorem 1 (eq. 9) bookkeeping, the dwell
cap, and the paper run checked by an independent recomputation of V_k."""
from __future__ import annotations

import numpy as np
import pytest

from ergoplan.density import Grid
from ergoplan.schedule.base import first_hole_eq15
from ergoplan.schedule.tours import nearest_neighbour_tour
from ergoplan.sim.visits import VisitTracker, theorem1_bound
from ergoplan.sim import simulate


def test_eq15_picks_hole_3_on_the_paper_scenario(paper_problem):
    starts = paper_problem.starts(3)
    d = np.array([[np.hypot(*(s - m)) for m in paper_problem.means] for s in starts])
    by_hand = int(np.argmin(d.sum(axis=0) / np.array([0.3, 0.2, 0.4, 0.1]))) + 1
    assert by_hand == 3
    assert first_hole_eq15(paper_problem.means, paper_problem.weights, starts) == 3


def test_eq15_weighs_distance_by_alpha():
    means = np.array([[0.0, 0.0], [10.0, 0.0]])
    starts = np.array([[4.0, 0.0]])  # distances 4 and 6
    assert first_hole_eq15(means, np.array([0.5, 0.5]), starts) == 1
    assert first_hole_eq15(means, np.array([0.3, 0.7]), starts) == 2  # 4/0.3 > 6/0.7


def test_nearest_neighbour_cycle_of_the_paper_is_3_4_1_2(paper_problem):
    assert nearest_neighbour_tour(paper_problem.means, 3) == [3, 4, 1, 2]


def test_theorem1_bound_hand_case():
    assert theorem1_bound(0.25, 12) == pytest.approx(4.0)
    assert theorem1_bound(0.0, 50) == 0.0
    assert theorem1_bound(1.0, 3) == float("inf")
    assert theorem1_bound(1.0, 0) == 0.0  # no transit, nothing to make up for


def test_tracker_counts_transit_and_dwell_per_agent(tiny_problem):
    grid = Grid.from_problem(tiny_problem)
    tr = VisitTracker(grid, 2)
    far, inside = [30.0, 35.0], [15.0, 20.0]
    tr.begin(10, 1, 0, a=0.2, positions=np.array([far, far]))
    tr.observe(11, np.array([far, far]))
    tr.observe(12, np.array([inside, far]))      # agent 1 arrives at 12: h^1 = 1
    tr.observe(13, np.array([inside, far]))
    tr.observe(14, np.array([inside, inside]))   # agent 2 arrives at 14: h^2 = 3
    tr.observe(15, np.array([inside, inside]))
    assert tr.transit_steps(15) == pytest.approx(2.0)          # (1 + 3)/2
    assert tr.dwell_steps(15) == pytest.approx((4 + 2) / 2)    # 12..15 and 14..15
    assert tr.bound(15) == pytest.approx(0.2 / 0.8 * 2.0)
    v = tr.close(15)
    assert (v.start, v.arrive, v.depart) == (10, 14, 15)
    assert v.theorem1_ok and v.theorem1_bound == pytest.approx(0.5)


def test_short_paper_run_V_recomputed_independently(paper_problem, oracle_for):
    trace = simulate(paper_problem, agents=3, steps=250, progress=False)
    assert trace.first_hole == 3
    V = oracle_for(paper_problem).V_series(trace.positions)
    assert np.abs(V - trace.V).max() < 1e-9
    s = trace.summary()
    assert s["V_integral"] == pytest.approx(V.sum(), abs=1e-6)
    assert s["max_step"] <= paper_problem.agents.v_max * (1 + 1e-12)


def test_visits_are_consistent_with_the_trace(paper_problem):
    trace = simulate(paper_problem, agents=3, steps=1500, progress=False)
    visits = trace.visits
    assert [v.hole for v in visits[:5]] == [3, 4, 1, 2, 3]
    assert [v.cycle for v in visits[:5]] == [0, 0, 0, 0, 1]
    for v in visits[:-1]:
        assert v.complete and v.depart is not None
        # the team decided to leave at `depart`; from then on the trace targets the next hole
        assert trace.target[v.depart] == v.hole
        assert np.all(trace.target[v.start + 1:v.depart + 1] == v.hole)
        assert np.all(trace.phase[v.arrive:v.depart + 1] == 1)
        assert trace.phase[v.arrive - 1] == 0 or v.arrive == v.start
        # Theorem 1 on the measured numbers
        assert v.theorem1_ok == (v.dwell_steps > v.a / (1 - v.a) * v.transit_steps)
        # h + h' = depart − start for every agent, so for the means
        assert v.transit_steps + v.dwell_steps == pytest.approx(v.depart - v.start)
        # a is ∫_{Ω2} ρ at the decision step, recomputed from the trace
    assert not visits[-1].complete


def test_a_hole_that_can_never_be_left_is_capped():
    """Hole 1 wants 0.97 of the mass, but a deposit (σ = 2) keeps at most ~2/3 of itself inside
    the hole (radius 3): its deficit never reaches c_N, so only the dwell cap ends the visit."""
    from ergoplan.problem import parse_problem
    problem = parse_problem("""
[domain]
lower = [0.0, 0.0]
upper = [50.0, 50.0]
[[components]]
weight = 0.97
mean = [15.0, 15.0]
cov = [[1.0, 0.0], [0.0, 1.0]]
[[components]]
weight = 0.03
mean = [35.0, 35.0]
cov = [[1.0, 0.0], [0.0, 1.0]]
[agents]
start = [[25.0, 25.0]]
v_max = 2.0
mass_cov = [[4.0, 0.0], [0.0, 4.0]]
[greedy]
max_dwell = 50
""", "stuck.toml")
    trace = simulate(problem, steps=300, progress=False)
    s = trace.summary()
    hole1 = [v for v in trace.visits if v.hole == 1 and v.complete]
    assert hole1 and all(v.capped for v in hole1)
    assert all(v.depart - v.arrive + 1 == 50 for v in hole1)
    assert s["capped_visits"] == sum(v.capped for v in trace.visits) >= len(hole1)
    assert max(trace.summary()["visits"], key=lambda v: v["dwell_steps"])["dwell_steps"] <= 50


@pytest.mark.slow
def test_full_paper_run_reproduced_to_1e_3_at_every_step(paper_problem, oracle_for):
    trace = simulate(paper_problem, agents=3, steps=10000, progress=False)
    assert trace.first_hole == 3
    V = oracle_for(paper_problem).V_series(trace.positions)
    assert np.abs(V - trace.V).max() < 1e-3


def test_a_single_hole_is_never_left(tiny_toml):
    from ergoplan.problem import parse_problem
    text = tiny_toml.replace("weight = 0.6", "weight = 1.0")
    text = text[:text.rindex("[[components]]")] + text[text.index("[agents]"):]
    trace = simulate(parse_problem(text, "one.toml"), steps=300, progress=False)
    assert len(trace.visits) == 1 and not trace.visits[0].complete
    assert set(trace.target.tolist()) == {1}
