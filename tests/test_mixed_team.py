"""A mixed team (issue 32, item 4): each agent its own speed limit and deposit kernel. Oracles: V_k replayed
from the trace with numpy (each agent's own Gaussian kernel, built here from the problem file's Σ^R_j, only
the airborne agents' deposits, divided by the number of deposits made); each step's displacement against
that agent's own v_max; Theorem 1's transit h and bound a/(1−a)·h computed by hand from the geometry at each
agent's own speed; bad input naming the field."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from ergoplan.cli import main
from ergoplan.errors import ProblemError
from ergoplan.problem import parse_problem
from ergoplan.sim import simulate

ROOT = Path(__file__).resolve().parents[1]

TWO = """
name = "mixed"
[domain]
lower = [0.0, 0.0]
upper = [40.0, 20.0]
resolution = 1.0
[[components]]
weight = 0.6
mean = [10.0, 10.0]
cov = [[3.0, 0.0], [0.0, 3.0]]
[[components]]
weight = 0.4
mean = [30.0, 10.0]
cov = [[3.0, 0.5], [0.5, 2.0]]
[agents]
start = {start}
v_max = {v_max}
mass_cov = {mass_cov}
{extra}
[run]
step_seconds = 2.0
steps = {steps}
"""

V_MAX = [2.0, 1.0, 0.7]
MASS_COV = [[[4.0, 0.0], [0.0, 4.0]], [[1.0, 0.0], [0.0, 1.0]], [[2.0, 0.5], [0.5, 1.5]]]
STARTS = [[6.0, 4.0], [34.0, 16.0], [20.0, 10.0]]


#: the same with hole 1 only
ONE = TWO.replace("weight = 0.6", "weight = 1.0").replace(
    "[[components]]\nweight = 0.4\nmean = [30.0, 10.0]\ncov = [[3.0, 0.5], [0.5, 2.0]]\n", "")


def problem(v_max=V_MAX, mass_cov=MASS_COV, start=STARTS, extra="", steps=120, text=TWO):
    return parse_problem(text.format(v_max=v_max, mass_cov=mass_cov, start=start, extra=extra, steps=steps),
                         "mixed.toml")


def replay_V(rho_star, lower, res, positions, airborne, covs):
    """V_k from scratch: agent j's deposit is N(p, Σ_j) at the cell centres within ⌈4σ/res + ½⌉ cells (per axis,
    σ² the diagonal of Σ_j) of the cell holding p, of unit mass on the grid; only airborne agents deposit;
    ρ_k = S_k / (deposits made up to k)."""
    nx, ny = rho_star.shape
    dA = res * res
    xs = lower[0] + (np.arange(nx) + 0.5) * res
    ys = lower[1] + (np.arange(ny) + 0.5) * res
    kernels = []
    for c in covs:
        c = np.asarray(c, dtype=float)
        w = [int(min(math.ceil(4.0 * math.sqrt(c[a, a]) / res + 0.5), (nx, ny)[a])) for a in (0, 1)]
        kernels.append((np.linalg.inv(c), w))
    S = np.zeros((nx, ny))
    M = 0
    out = []
    for k in range(len(positions)):
        for j, (px, py) in enumerate(positions[k]):
            if not airborne[k, j]:
                continue
            inv, (wx, wy) = kernels[j]
            cx = min(max(int(np.floor((px - lower[0]) / res)), 0), nx - 1)
            cy = min(max(int(np.floor((py - lower[1]) / res)), 0), ny - 1)
            ix = slice(max(cx - wx, 0), min(cx + wx, nx - 1) + 1)
            iy = slice(max(cy - wy, 0), min(cy + wy, ny - 1) + 1)
            dx = xs[ix][:, None] - px
            dy = ys[iy][None, :] - py
            q = inv[0, 0] * dx * dx + (inv[0, 1] + inv[1, 0]) * dx * dy + inv[1, 1] * dy * dy
            f = np.exp(-0.5 * (q - q.min()))
            S[ix, iy] += f / (f.sum() * dA)
            M += 1
        out.append(np.abs(S / M - rho_star).sum() * dA)
    return np.array(out)


def _rho_star(p):
    from ergoplan.density import Grid
    g = Grid.from_problem(p)
    return g.rho_star, g.lower, g.resolution


@pytest.mark.parametrize("split", [False, True])
def test_V_is_the_replay_with_each_agents_own_kernel(split):
    p = problem()
    t = simulate(p, schedule="greedy", motion="paper", split=split)
    V = replay_V(*_rho_star(p), t.positions, np.ones(t.agent_phase.shape, dtype=bool), MASS_COV)
    np.testing.assert_allclose(t.V, V, rtol=0, atol=1e-9)
    # the oracle tells the kernels apart: one kernel for all three would give other values
    wrong = replay_V(*_rho_star(p), t.positions, np.ones(t.agent_phase.shape, dtype=bool), [MASS_COV[0]] * 3)
    assert np.abs(wrong - t.V).max() > 1e-3


def test_V_with_sorties_counts_only_the_airborne_deposits():
    p = problem(extra="endurance = 1.0\nturnaround = 0.2", steps=100)
    t = simulate(p, schedule="greedy", motion="paper", split=True)
    airborne = t.agent_phase != 3
    assert (~airborne).any()                      # some steps on the ground
    V = replay_V(*_rho_star(p), t.positions, airborne, MASS_COV)
    np.testing.assert_allclose(t.V, V, rtol=0, atol=1e-9)


@pytest.mark.parametrize("motion, split", [("paper", False), ("paper", True), ("mpc", False), ("mpc", True),
                                           ("smc", False), ("lawnmower", False)])
def test_two_agents_of_different_speeds_and_kernels_in_one_hole(motion, split):
    # both start beside the one hole; the fast one has the wide kernel
    p = problem(v_max=[2.0, 0.5], mass_cov=MASS_COV[:2], start=[[2.0, 10.0], [18.0, 10.0]], steps=60, text=ONE)
    assert len(p.components) == 1
    t = simulate(p, schedule="greedy", motion=motion, split=split)
    step = np.linalg.norm(np.diff(t.positions, axis=0), axis=2)      # (K, 2)
    assert (step[:, 0] <= 2.0).all() and (step[:, 1] <= 0.5).all()   # each within its own v_max
    assert step[:, 0].max() > 0.5 * 1.5                               # the fast one is not held to the slow one's
    if motion in ("paper", "mpc"):   # both reach the hole, the fast one first
        inside = Grid_in_hole(p, t.positions)
        assert inside[:, 0].any() and inside[:, 1].any()
        assert np.argmax(inside[:, 0]) < np.argmax(inside[:, 1])
    V = replay_V(*_rho_star(p), t.positions, np.ones(t.agent_phase.shape, dtype=bool), MASS_COV[:2])
    np.testing.assert_allclose(t.V, V, rtol=0, atol=1e-9)


def Grid_in_hole(p, positions):
    """(K+1, N) bool: each position inside hole 1's ellipse (x−μ)ᵀΣ⁻¹(x−μ) ≤ r², by hand."""
    c = p.components[0]
    d = positions - np.asarray(c.mean)
    return np.einsum("...i,ij,...j->...", d, np.linalg.inv(np.asarray(c.cov)), d) <= p.holes.radius ** 2


def _transit_by_hand(p0, mean, cov, radius, v):
    """Deposits before arriving, straight at ``mean`` at ``v`` per step: the first n with the point
    p0 + min(n v, d)·u inside (x−μ)ᵀΣ⁻¹(x−μ) ≤ r², less one (the step that arrives deposits inside)."""
    p0, mean = np.asarray(p0, float), np.asarray(mean, float)
    inv = np.linalg.inv(np.asarray(cov, float))
    d = float(np.hypot(*(mean - p0)))
    u = (mean - p0) / d
    n = 0
    while True:
        x = p0 + min(n * v, d) * u
        if (x - mean) @ inv @ (x - mean) <= radius * radius:
            return max(n - 1, 0)
        n += 1


def test_theorem1_per_agent_with_unlike_speeds():
    """The planned split's model (``solve_split_plan``): each visit's h is its agent's own transit at its own
    v_max, from its start or the mean of the hole it leaves; Theorem 1's bound is a/(1−a)·h in that agent's
    steps, and a visit ends only once its dwell exceeds it."""
    from ergoplan.schedule.split import solve_split_plan
    from ergoplan.density import Grid

    v = [2.0, 0.5]
    starts = [[2.0, 2.0], [38.0, 18.0]]
    p = problem(v_max=v, mass_cov=MASS_COV[:2], start=starts, steps=600)
    grid = Grid.from_problem(p)
    plan = solve_split_plan(p, grid, 2, 600)
    covs = [c.cov for c in p.components]
    means = [c.mean for c in p.components]
    r = p.holes.radius
    seen = {0: [], 1: []}
    for visit in plan["visits"]:
        seen[visit["agent"]].append(visit)
    moved = 0
    for j, visits in seen.items():
        visits.sort(key=lambda x: x["start"])
        frm = starts[j]
        for n, visit in enumerate(visits):
            hole = visit["hole"]
            if n > 0:
                frm = means[visits[n - 1]["hole"] - 1]
                moved += 1
            h = _transit_by_hand(frm, means[hole - 1], covs[hole - 1], r, v[j])
            assert visit["transit_steps"] == h, (j, n, visit)
            a = visit["a"]
            bound = 0.0 if h == 0 else a / (1 - a) * h
            assert (visit["theorem1_bound"] or 0.0) == pytest.approx(bound, rel=1e-12, abs=1e-12)
            if visit["complete"]:
                assert visit["dwell_steps"] > bound and visit["theorem1_ok"]
    assert moved >= 1                                      # some agent left its first hole
    # the slow agent's transits take longer than the fast one's over the same distance
    d = float(np.hypot(*(np.subtract(means[0], means[1]))))
    assert _transit_by_hand(means[0], means[1], covs[1], r, 0.5) > _transit_by_hand(means[0], means[1], covs[1], r, 2.0)
    assert d > 0


def test_executed_split_first_transits_at_each_agents_speed():
    """The executed greedy split: each agent's first visit's h (the tracker's count) is its straight walk at
    its own v_max, by hand; every bound a/(1−a)·h is in the agent's own steps."""
    v = [2.0, 0.5]
    starts = [[2.0, 2.0], [38.0, 18.0]]
    p = problem(v_max=v, mass_cov=MASS_COV[:2], start=starts, steps=300)
    t = simulate(p, schedule="greedy", motion="paper", split=True)
    covs = [c.cov for c in p.components]
    means = [c.mean for c in p.components]
    for j in range(2):
        first = min((x for x in t.visits if x.agent == j and x.kind == "hole"), key=lambda x: x.start)
        assert first.transit_steps == _transit_by_hand(starts[j], means[first.hole - 1], covs[first.hole - 1],
                                                        p.holes.radius, v[j])
    for x in t.visits:
        if x.kind == "hole" and x.transit_steps > 0 and x.a < 1:
            assert x.theorem1_bound == pytest.approx(x.a / (1 - x.a) * x.transit_steps, rel=1e-12)


def test_problem_json_and_records_carry_per_agent_values(tmp_path):
    src = tmp_path / "m.toml"
    src.write_text(TWO.format(v_max=V_MAX, mass_cov=MASS_COV, start=STARTS, extra="", steps=20))
    out = tmp_path / "out"
    assert main(["run", str(src), "--quiet", "--out", str(out)]) == 0
    import json
    agents = json.loads((out / "problem.json").read_text())["agents"]
    assert agents["v_max"] == V_MAX
    assert agents["mass_cov"] == MASS_COV
    assert agents["sweep_width_m"] == pytest.approx([4 * math.sqrt(max(np.linalg.eigvalsh(c))) for c in MASS_COV])


def test_uniform_lists_are_the_scalar_problem():
    a = problem(v_max=[1.5, 1.5, 1.5], mass_cov=[MASS_COV[0]] * 3).agents
    assert a.v_maxes is None and a.mass_covs is None and a.v_max == 1.5
    m = problem().agents
    assert m.v_max == 0.7 and m.mixed_speed(3) and m.mixed_kernel(3) and not m.mixed_speed(1)


@pytest.mark.parametrize("v_max, mass_cov, field", [
    ("[2.0, 1.0]", MASS_COV, "agents.v_max"),                         # 2 values for 3 starts
    ("[2.0, 1e9, 0.7]", MASS_COV, "agents.v_max[2]"),                 # beyond the domain's diagonal
    (V_MAX, [[[4.0, 0.0], [0.0, 4.0]], [[1.0, 0.0], [0.0, -1.0]], MASS_COV[2]], "agents.mass_cov[2]"),   # not SPD
    (V_MAX, [MASS_COV[0], MASS_COV[1], [[2000.0, 0.0], [0.0, 2000.0]]], "agents.mass_cov[3]"),        # σ > side
])
def test_bad_input_names_the_field(v_max, mass_cov, field):
    with pytest.raises(ProblemError) as err:
        problem(v_max=v_max, mass_cov=mass_cov)
    assert err.value.field == field, str(err.value)
    assert "\n" not in str(err.value)


def test_bad_sweep_width_exits_2_naming_the_entry(tmp_path, capsys):
    text = TWO.format(v_max=V_MAX, mass_cov=MASS_COV, start=STARTS, extra="", steps=20)
    text = text.replace(f"v_max = {V_MAX}\nmass_cov = {MASS_COV}\n", "speed = [1.0, 0.5, 0.35]\n"
                        "sweep_width = [8.0, -4.0, 4.0]\n")
    src = tmp_path / "bad.toml"
    src.write_text(text)
    code = main(["run", str(src), "--quiet", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "agents.sweep_width[2]" in err[0] and "bad.toml" in err[0], err


@pytest.mark.slow
def test_sar_geo_mixed_V_is_the_replay(tmp_path):
    """problems/sar_geo/mixed.toml (one 20 m/s drone with an 80 m sweep, two 8 m/s with 40 m): V_k of the
    greedy run from trace.npz, each agent's own kernel Σ_j = (W_j/4)²·I."""
    import json
    out = tmp_path / "run"
    assert main(["run", str(ROOT / "problems/sar_geo/mixed.toml"), "--quiet", "--out", str(out)]) == 0
    tr = np.load(out / "trace.npz")
    widths = [80.0, 40.0, 40.0]
    covs = [[[(w / 4) ** 2, 0.0], [0.0, (w / 4) ** 2]] for w in widths]
    from ergoplan.problem import load_problem
    p = load_problem(str(ROOT / "problems/sar_geo/mixed.toml"))
    V = replay_V(*_rho_star(p), tr["positions"], tr["agent_phase"] != 3, covs)
    np.testing.assert_allclose(tr["V"], V, rtol=0, atol=1e-9)
    step = np.linalg.norm(np.diff(tr["positions"], axis=0), axis=2)
    assert (step <= np.array([40.0, 16.0, 16.0]) * (1 + 1e-12)).all()   # speed × 2 s
    assert json.loads((out / "problem.json").read_text())["agents"]["speed_mps"] == [20.0, 8.0, 8.0]
    # each agent's flight plan flies its own speed, its default tolerance its own W_j/4
    plans = tmp_path / "plans"
    assert main(["export", str(out), "--out", str(plans)]) == 0
    cruise = [json.loads((plans / f"agent{j}.plan").read_text())["mission"]["cruiseSpeed"] for j in (1, 2, 3)]
    assert cruise == [20.0, 8.0, 8.0]
    files = json.loads((plans / "export.json").read_text())["files"]
    assert [f["tolerance_m"] for f in sorted(files, key=lambda f: f["agent"])][0] >= 20.0
