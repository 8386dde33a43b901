"""Sorties (DESIGN "Round 3 → Endurance, sorties and landing"): endurance, the planned return, the ground,
the ledger's normalisation by the deposits made, and the bad input. Oracles: hand counts, an independent
numpy replay of the deposits, the budget recomputed from trace.npz."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from ergoplan.cli import main
from ergoplan.problem import parse_problem
from ergoplan.sim import simulate
from test_mixed_team import replay_V

ROOT = Path(__file__).resolve().parents[1]

ONE = """
name = "one"
[domain]
lower = [0.0, 0.0]
upper = [20.0, 20.0]
resolution = 1.0
[[components]]
weight = 1.0
mean = [10.0, 10.0]
cov = [[2.0, 0.0], [0.0, 2.0]]
[agents]
start = {start}
v_max = 1.0
{extra}
[run]
step_seconds = 2.0
steps = {steps}
"""


def problem(extra="endurance = 1.0", start="[[2.0, 10.0]]", steps=100):
    return parse_problem(ONE.format(extra=extra, start=start, steps=steps), "one.toml")


def test_one_agent_one_hole_return_starts_on_the_right_step():
    # endurance 1 minute at 2 s a step: B = 30 airborne steps; no reserve, no turnaround (G = 1 step)
    p = problem()
    t = simulate(p, schedule="greedy", motion="paper", steps=100)
    ph = t.agent_phase[:, 0]
    L = np.array([2.0, 10.0])
    first = t.sorties[0]
    assert first["takeoff"] == 0
    # by hand: R(p) = ⌈|p − L|/v⌉ steps home; the return starts before the step k → k+1 at the first k with
    # min(0 + 30 − k, 100 − k) − R(p_k) ≤ 1
    R = [math.ceil(np.hypot(*(t.positions[k, 0] - L)) / 1.0 - 1e-12) for k in range(31)]
    k_ret = next(k for k in range(31) if (30 - k) - R[k] <= 1)
    assert ph[k_ret] in (0, 1) and ph[k_ret + 1] == 2
    assert (ph[:k_ret + 1] != 2).all()
    assert first["land"] == k_ret + R[k_ret]          # the straight walk home, v_max a step
    assert ph[first["land"]] == 3 and np.allclose(t.positions[first["land"], 0], L)
    assert first["land"] - first["takeoff"] <= 30
    # the next sortie takes off one step later (G = 1), from the landing point
    second = t.sorties[1]
    assert second["takeoff"] == first["land"] + 1 and ph[second["takeoff"]] == 0
    # the return is a visit of kind "return"; Theorem 1 is counted on hole visits only
    kinds = [v.kind for v in t.visits]
    assert "return" in kinds
    s = t.summary()
    assert s["theorem1_checked"] == sum(v.complete for v in t.visits if v.kind == "hole")
    assert s["sorties"][0]["airborne_minutes"] == pytest.approx((first["land"] - first["takeoff"]) * 2 / 60)


@pytest.mark.parametrize("split", [False, True])
def test_ledger_normalises_by_the_deposits_made(split):
    from ergoplan.density import Grid
    p = problem(extra="endurance = 1.0\nturnaround = 0.2", start="[[2.0, 10.0], [18.0, 10.0], [10.0, 3.0]]",
                steps=90)
    t = simulate(p, schedule="greedy", motion="paper", split=split)
    airborne = t.agent_phase != 3
    assert (~airborne).any()                           # some steps on the ground
    g = Grid.from_problem(p)
    V = replay_V(g.rho_star, g.lower, g.resolution, t.positions, airborne, [p.agents.mass_cov] * t.agents)
    np.testing.assert_allclose(t.V, V, rtol=0, atol=1e-9)


def test_whole_team_turns_for_home_together_and_takes_off_together():
    p = problem(extra="endurance = 1.0\nturnaround = 0.1", start="[[2.0, 10.0], [4.0, 10.0]]", steps=100)
    t = simulate(p, schedule="greedy", motion="paper")
    ph = t.agent_phase
    home = [np.flatnonzero((ph[1:, j] == 2) & (ph[:-1, j] != 2)) + 1 for j in range(2)]
    assert len(home[0]) >= 2 and np.array_equal(home[0], home[1])      # the same steps, every sortie
    ups = [[r["takeoff"] for r in t.sorties if r["agent"] == j] for j in range(2)]
    assert ups[0] == ups[1]
    for r in t.sorties:   # turnaround 0.1 min = 3 steps on the ground at least; within B = 30
        assert r["land"] - r["takeoff"] <= 30
    by = {(r["agent"], r["sortie"]): r for r in t.sorties}
    for (j, s), r in by.items():
        if (j, s + 1) in by:
            assert by[(j, s + 1)]["takeoff"] - r["land"] >= 3


def test_split_agents_fly_their_own_sorties():
    p = problem(extra="endurance = [1.0, 1.4]", start="[[2.0, 10.0], [18.0, 10.0]]", steps=120)
    t = simulate(p, schedule="greedy", motion="paper", split=True)
    for r in t.sorties:
        assert r["land"] - r["takeoff"] <= (30 if r["agent"] == 0 else 42)
    assert {r["agent"] for r in t.sorties} == {0, 1}


def test_a_sortie_boundary_inside_the_planned_look_ahead():
    # the look-ahead simulates clones of the mission to the horizon: with sorties they fly the same returns
    src = ONE.format(extra="endurance = 1.0", start="[[2.0, 10.0], [4.0, 10.0]]", steps=80).replace(
        "[[components]]\nweight = 1.0\nmean = [10.0, 10.0]",
        "[[components]]\nweight = 0.5\nmean = [10.0, 10.0]") + \
        "[[components]]\nweight = 0.5\nmean = [10.0, 16.0]\ncov = [[2.0, 0.0], [0.0, 2.0]]\n"
    p = parse_problem(src, "two.toml")
    t = simulate(p, schedule="planned", motion="paper")
    assert t.extra["plan_replans"] >= 1
    ph = t.agent_phase
    assert (ph == 2).any() and (ph == 3).any()
    for r in t.sorties:
        assert r["land"] is not None and r["land"] - r["takeoff"] <= 30


def _bad(tmp_path, capsys, text, field, *extra):
    src = tmp_path / "bad.toml"
    src.write_text(text)
    code = main(["run", str(src), "--quiet", "--out", str(tmp_path / "out"), *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and field in err[0] and "Traceback" not in err[0], err
    return err[0]


@pytest.mark.parametrize("extra, field", [
    ("endurance = 0.2", "agents.endurance[1]"),                 # 6 steps: the hole is ~6 away
    ("endurance = 1.0\nreserve = 1.0", "agents.reserve"),
    ("endurance = 1.0\nturnaround = -1.0", "agents.turnaround"),
    ("endurance = [1.0, 1.0]", "agents.endurance"),
    ("endurance = 1.0\nland = [[2.0, 10.0], [3.0, 10.0]]", "agents.land"),
    ("reserve = 1.0", "agents.reserve"),
])
def test_bad_input_exits_2_naming_the_field(tmp_path, capsys, extra, field):
    line = _bad(tmp_path, capsys, ONE.format(extra=extra, start="[[2.0, 10.0]]", steps=50), field)
    if field == "agents.endurance[1]":
        assert "need" in line and "minutes" in line


def test_endurance_needs_step_seconds(tmp_path, capsys):
    text = ONE.format(extra="endurance = 1.0", start="[[2.0, 10.0]]", steps=50).replace("step_seconds = 2.0\n", "")
    _bad(tmp_path, capsys, text, "agents.endurance")


def test_landing_point_in_a_zone_or_cut_off(tmp_path, capsys):
    zone = '\n[[nogo]]\npoints = [[0.0, 0.0], [6.0, 0.0], [6.0, 6.0], [0.0, 6.0]]\n'
    text = ONE.format(extra="endurance = 1.0\nland = [3.0, 3.0]", start="[[2.0, 10.0]]", steps=50) + zone
    _bad(tmp_path, capsys, text, "agents.land[1]")
    # a ring of zone round the landing point (1, 1): free inside, cut off from the hole
    ring = ('\n[[nogo]]\npoints = [[0.0, 3.0], [4.0, 3.0], [4.0, 4.0], [0.0, 4.0]]\n'
            '[[nogo]]\npoints = [[3.0, 0.0], [4.0, 0.0], [4.0, 4.0], [3.0, 4.0]]\n')
    text = ONE.format(extra="endurance = 1.0\nland = [1.0, 1.0]", start="[[2.0, 10.0]]", steps=50) + ring
    _bad(tmp_path, capsys, text, "agents.land[1]")


@pytest.mark.parametrize("motion", ["smc", "lawnmower"])
def test_peers_fly_sorties_within_the_budget(motion):
    p = problem(extra="endurance = 1.0", start="[[2.0, 10.0], [4.0, 10.0]]", steps=100)
    t = simulate(p, motion=motion)
    assert len(t.sorties) >= 4
    steps = np.linalg.norm(np.diff(t.positions, axis=0), axis=2)
    assert steps.max() <= 1.0 + 1e-9
    for r in t.sorties:
        assert r["land"] - r["takeoff"] <= 30
        ph = t.agent_phase[:, r["agent"]]
        assert ph[r["land"]] == 3 and (ph[r["takeoff"]:r["land"]] != 3).all()


def test_sar_geo_sorties_within_budget_and_exported(tmp_path, capsys):
    """problems/sar_geo/sorties.toml (20 min endurance, 3 reserve, 5 turnaround, 90 min): from trace.npz every
    sortie (a maximal run of phase ≠ 3) lasts at most B = (20 − 3)·60/2 = 510 steps, each agent flies ≥ 3, the
    ground lasts ≥ 150 steps; ``export`` writes one .plan per sortie."""
    out = tmp_path / "run"
    assert main(["run", str(ROOT / "problems/sar_geo/sorties.toml"), "--quiet", "--out", str(out)]) == 0
    ph = np.load(out / "trace.npz")["agent_phase"]
    plans = 0
    for j in range(ph.shape[1]):
        air = np.concatenate([[False], ph[:, j] != 3, [False]]).astype(int)
        starts, ends = np.flatnonzero(np.diff(air) == 1), np.flatnonzero(np.diff(air) == -1)
        assert len(starts) >= 3
        assert ((ends - starts) <= 510).all() and ends[-1] < len(ph)      # landed by the horizon
        assert ((starts[1:] - ends[:-1]) >= 150).all()
        plans += len(starts)
    assert main(["export", str(out), "--out", str(tmp_path / "plans")]) == 0
    assert len(list((tmp_path / "plans").glob("*.plan"))) == plans
    # examples/check_sorties.py (the closing note's table) reads the same sorties, and finds none over budget
    import importlib.util
    spec = importlib.util.spec_from_file_location("check_sorties", ROOT / "examples/check_sorties.py")
    check = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check)
    assert check.main([str(ROOT / "problems/sar_geo/sorties.toml"), str(out)]) == 0
    flights = [check.sorties_of(ph[:, j]) for j in range(ph.shape[1])]
    assert sum(map(len, flights)) == plans


def test_report_and_animate_replay_deposit_only_the_airborne():
    # the report's Fig. 3 fields and animate's frames are replayed from the trace: with sorties an agent on
    # the ground deposits nothing there too, so the replayed V_k are the run's (an all-agents replay is not)
    from ergoplan.density import DensityLedger, Grid
    from ergoplan.report.runs import replay, trace_deposits
    p = problem(extra="endurance = 1.0\nturnaround = 0.2", start="[[2.0, 10.0], [18.0, 10.0]]", steps=90)
    t = simulate(p, schedule="greedy", motion="paper")
    assert (t.agent_phase == 3).any()
    grid = Grid.from_problem(p)
    ks = list(range(0, 91, 10))
    _, Vs = replay(grid, t.positions, ks, t.agent_phase)
    assert all(Vs[k] == t.V[k] for k in ks)
    _, all_agents = replay(grid, t.positions, ks)
    assert max(abs(all_agents[k] - t.V[k]) for k in ks) > 1e-3
    ledger = DensityLedger(grid, 2, max_steps=90)
    deposit = trace_deposits(ledger, t.positions, t.agent_phase)
    for k in range(91):
        deposit(k)
        assert ledger.V == t.V[k]


def test_report_sortie_pages_from_the_summary_and_the_phases():
    # the report's sortie table: one row per summary.json sortie, minutes = steps × 2 s / 60, airborne =
    # land − takeoff, "within" against endurance − reserve; the lanes' ground minutes from agent_phase
    from ergoplan.options import RunSpec
    from ergoplan.report import figures as F
    from ergoplan.report.runs import RunResult
    p = problem(extra="endurance = 1.0\nreserve = 0.1\nturnaround = 0.2", start="[[2.0, 10.0], [18.0, 10.0]]",
                steps=90)
    t = simulate(p, schedule="greedy", motion="paper")
    r = RunResult(RunSpec(schedule="greedy", motion="paper", law="combined", agents=2, steps=90),
                  summary=t.summary(), V=t.V, agent_phase=t.agent_phase)
    rows = F.sortie_rows([r], 2.0, [0.9, 0.9])
    sorties = t.summary()["sorties"]
    assert rows[0] == r.label and len(rows) == 1 + len(sorties) >= 4
    for row, s in zip(rows[1:], sorties):
        assert row[1:3] == [str(s["agent"]), str(s["sortie"])]
        assert float(row[3]) == pytest.approx(s["takeoff"] * 2.0 / 60, abs=0.05)
        assert float(row[5]) == pytest.approx((s["land"] - s["takeoff"]) * 2.0 / 60, abs=0.005)
        assert row[7] == "yes"                      # every sortie within 0.9 minutes
    assert F.sortie_rows([r], 2.0, [0.5, 0.5])[1][7] == "NO"
    figs = F.sortie_pages([r], 2.0, [0.9, 0.9])
    assert len(figs) == 2
    title = figs[0].axes[0].get_title(loc="left")
    ground = [np.sum(t.agent_phase[1:, j] == 3) * 2.0 / 60 for j in range(2)]
    assert title.endswith(", ".join(f"{g:.1f}" for g in ground) + " min") and min(ground) > 0
