"""Re-plans on a map with zones stay feasible (issue 33 item 4). With the look-ahead on, the team dwells
longer than the plan said, so at a departure Ω1 holds far less than its share (a = ∫_{Ω2} ρ ≈ 0.85) and
Theorem 1 asks each visit for a dwell of several transits: the previous plan's count of visits less
one, the re-plan's guess, no longer fits the horizon, and neither do its neighbours. The visit search
must then look lower. The state below is the one ``problems/sar_map.toml``'s planned run (look-ahead
on, K = 3,000) re-planned from at its second departure (step 158). Oracle: Theorem 1 (eq. 9)
recomputed visit by visit from the plan's own events, and the visits fitting the horizon."""
from __future__ import annotations

import numpy as np

from ergoplan.schedule.plan.model import PlanInputs
from ergoplan.schedule.plan.settings import PlanSettings
from ergoplan.schedule.plan.solver import PlanSolver, search_visits


def _departure_state() -> PlanInputs:
    return PlanInputs(
        targets=np.array([0.19999861679440945, 0.32515149897213413, 0.20180503050955634, 0.1623834137192181,
                          0.11066144000462315]),
        Z0=np.array([23.64227353475455, 0.0, 0.0, 68.61442765795384, 66.74329880729155]),
        k0=158, horizon=3000, tour=(2, 1, 3, 4), transit_first=14.0, leaving=4,
        transit=np.array([[0.0, 16.0, 13.0, 27.0], [16.0, 0.0, 21.0, 20.0], [11.0, 25.0, 0.0, 17.666666666666668],
                          [24.0, 14.0, 11.0, 0.0]]),
        eta=np.array([0.9974180010778648, 0.9953774611286754, 0.9729185173755737, 0.9922309289097739]),
        zeta=0.5, theorem1=True, margin=1.0, overfill_share=0.05, overfill_weight=0.0)


def test_the_departure_state_is_far_from_its_plan():
    inp = _departure_state()
    a = inp.Z0[1:].sum() / (inp.k0 + 1)
    assert 0.84 < a < 0.86                            # Theorem 1: h′ > a/(1−a)·h ≈ 5.7 transits


def test_a_replan_from_a_count_that_no_longer_fits_finds_a_feasible_plan():
    inp = _departure_state()
    solver = PlanSolver(inp.n_holes, PlanSettings())
    out = search_visits(solver, inp, 23, step=1)      # the previous plan's 24 visits, less the one made
    dec = out.decoded
    assert dec is not None and dec.feasible
    assert 1 <= out.n_visits < 23
    # Theorem 1 recomputed from the plan's events: a = Ω2's team-step mass at each visit's start over
    # (start + 1), the mass the model adds per transit/dwell step summed along the plan
    starts = np.concatenate([[inp.k0], dec.depart[:-1]])
    Z = inp.Z0.astype(float).copy()
    prev = inp.leaving
    for n, hole in enumerate(dec.holes):
        a = Z[1:].sum() / (starts[n] + 1.0)
        h, dwell = dec.transit[n], dec.depart[n] - starts[n] - dec.transit[n]
        assert dwell >= 1.0 - 1e-9
        assert dwell > a / (1.0 - a) * h, (n, dwell, a, h)
        transit_rate = np.zeros(inp.n_holes + 1)
        transit_rate[0] = 1.0
        if prev > 0:
            transit_rate[prev] += inp.zeta
            transit_rate[0] -= inp.zeta
        dwell_rate = np.zeros(inp.n_holes + 1)
        dwell_rate[hole] = inp.eta[hole - 1]
        dwell_rate[0] = 1.0 - inp.eta[hole - 1]
        Z += h * transit_rate + dwell * dwell_rate
        prev = hole
    assert dec.depart[-1] == inp.horizon and np.all(np.diff(dec.depart) > 0)


def _near_the_horizon(k0: int, transit_first: float) -> PlanInputs:
    """The departure state above moved to step ``k0`` of 3,000, Ω's masses scaled with it (a unchanged)."""
    inp = _departure_state()
    return PlanInputs(**{**inp.__dict__, "k0": k0, "Z0": inp.Z0 * (k0 + 1) / (inp.k0 + 1),
                         "transit_first": transit_first})


def test_a_replan_with_no_room_for_a_departure_plans_the_horizon_visit():
    """``problems/sar_map.toml``'s planned run (look-ahead on, K = 3,000) leaves a hole at step 2,958: 42
    steps are left, a transit of 14 and the dwell Theorem 1 asks of it (a/(1−a)·14 ≈ 80 steps) do not fit,
    so no plan of any count is feasible — once an "infeasible re-plan". The re-plan is now the visit the
    horizon ends: tour[0] until K, its dwell the steps left after the transit (0 when the transit outlasts
    them: the run ends in transit)."""
    from ergoplan.schedule.plan.planner import horizon_visit

    for transit, dwell in ((14.0, 28.0), (50.0, 0.0)):
        inp = _near_the_horizon(2958, transit)
        a = inp.Z0[1:].sum() / (inp.k0 + 1)
        assert 0.84 < a < 0.86 and a / (1 - a) * transit > inp.remaining - transit   # no room, by eq. 9
        found = search_visits(PlanSolver(inp.n_holes, PlanSettings()), inp, 3, step=1)
        assert found.score == np.inf                                  # the state the fallback is for
        out = horizon_visit(inp)
        dec = out.decoded
        assert out.status == "horizon" and out.n_visits == 1 and dec.feasible
        assert dec.holes.tolist() == [inp.tour[0]] and dec.depart.tolist() == [3000]
        assert dec.dwell.tolist() == [dwell] and np.isfinite(out.score)
