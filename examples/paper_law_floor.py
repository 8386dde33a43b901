"""Where the paper's in-hole law puts a floor under any schedule (paper scenario by default): what a
schedule can still change, measured on the ledger.

    .venv/bin/python examples/paper_law_floor.py [--problem problems/paper_4holes.toml] [--agents 3]
                                                 [--skip-local] [--out floor.json]

1. Greedy and planned (theorem1) with the combined law: V_integral, the late mean of V_k (k ≥ 3000) that
   0.80 × greedy would need given the planned run's first 3000 steps, and the late V_k split (a trace
   replayed through a fresh ledger, every 100 steps) into Ω₁'s excess mass, the holes' mass mismatch and
   the in-hole shape error — Σ over regions of |mass(ρ_k) − mass(ρ*)| is the part a schedule moves.
2. Periodic schedules (fixed dwell per hole, the planned order, no Theorem 1): a coordinate search over
   the four dwells, scored by the late mean of V_k — the stationary level a repeated pattern reaches.
3. Local search on the planned run's executed schedule (unless --skip-local): each visit's dwell moved by
   ±15…60 steps with the other visits' dwells kept, each candidate simulated from that visit on.
"""
from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "examples"))

from shape_and_mass import shape_and_mass  # noqa: E402
from ergoplan.density.grid import Grid  # noqa: E402
from ergoplan.density.ledger import DensityLedger  # noqa: E402
from ergoplan.problem import load_problem  # noqa: E402
from ergoplan.schedule.rollout import Continuations, DwellPolicy, run_to_horizon  # noqa: E402
from ergoplan.parallel import fork_workers, run_tasks  # noqa: E402
from ergoplan.sim import simulate  # noqa: E402
from ergoplan.sim.loop import make_motion  # noqa: E402
from ergoplan.sim.mission import Mission  # noqa: E402

LATE = 3000          # steps: where the late mean starts
EVERY = 100          # steps between the replayed splits


def split_late(problem, grid, trace) -> dict:
    """Mean over k ≥ LATE (every EVERY steps) of Ω₁'s |mass error|, the holes' Σ |mass error| and the
    in-hole shape error Σ_i (∫_{X_i} |φ_k| − |∫_{X_i} φ_k|), from the trace's positions alone
    (``shape_and_mass``)."""
    ks = [k for k in range(LATE, len(trace.positions)) if k % EVERY == 0]
    rows = [(r["mass_by_region"][0], r["mass_by_region"][1:].sum(), r["shape_by_region"][1:].sum(),
             r["shape_by_region"][0]) for r in shape_and_mass(grid, trace.positions, ks)]
    r = np.mean(rows, axis=0)
    return {"omega1_excess": r[0], "hole_mass_mismatch": r[1], "hole_shape_error": r[2], "omega1_shape": r[3]}


def dwells_decider(continuations: Continuations, dwells):
    """A fresh decider of the look-ahead's ``DwellPolicy(dwells)``: the n-th visit it is handed lasts
    dwells[n] team-mean steps (Theorem 1 kept in theorem1 mode), then Algorithm 1's rule — the very
    policy the look-ahead simulates."""
    return continuations.decider(DwellPolicy(tuple(dwells)))


def _until_visit(mission, decide, visit: int, steps: int):
    """Advance ``mission`` by the decider ``decide`` until visit ``visit`` (0-based) begins, or to the horizon."""
    while mission.k < steps and len(mission.tracker.visits) < visit:
        mission.advance(decide(mission.k, mission.ledger, mission.tracker))
    return mission


def start(problem, grid, n_agents, steps, tour) -> Mission:
    mover = make_motion("paper", problem, grid, n_agents, "combined")
    mission = Mission.begin(problem, grid, DensityLedger(grid, n_agents, max_steps=steps), None, mover, n_agents)
    mission.scheduled = True
    mission.first_visit(tour[0])
    return mission


def periodic_search(problem, grid, n_agents, steps, tour, workers) -> dict:
    """Coordinate search over a fixed dwell per hole (no Theorem 1), scored by the late mean of V_k."""
    base = start(problem, grid, n_agents, steps, tour)
    continuations = Continuations(problem, grid, "free", tour)

    def late_mean(pattern):
        m = base.clone()
        V = [m.V]
        decide = dwells_decider(continuations, (pattern[tour[n % len(tour)] - 1] for n in range(steps)))
        while m.k < steps:
            V.append(m.advance(decide(m.k, m.ledger, m.tracker)))
        return float(np.mean(V[LATE:]))

    w = np.asarray(problem.weights)
    best_pattern = tuple(float(round(300.0 * len(w) * x)) for x in w)
    best = late_mean(best_pattern)
    tried = 1
    for _ in range(2):
        for i in range(len(w)):
            cands = [best_pattern[:i] + (float(round(best_pattern[i] * f)),) + best_pattern[i + 1:]
                     for f in (0.6, 0.8, 1.25, 1.6)]
            values = run_tasks([functools.partial(late_mean, c) for c in cands], workers)
            tried += len(cands)
            j = int(np.argmin(values))
            if values[j] < best:
                best, best_pattern = values[j], cands[j]
    return {"best_late_mean": best, "dwells_by_hole": list(best_pattern), "patterns_tried": tried}


def local_search(problem, grid, n_agents, steps, tour, dwells, workers) -> dict:
    """One forward pass: each visit's dwell ± 15…60 steps, the others kept; accept what lowers Σ V_k."""
    dwells = tuple(dwells)
    continuations = Continuations(problem, grid, "theorem1", tour)

    def total(mission, rest):
        """Σ_{k=0..K} V_k from ``mission`` (at a visit's start) with the dwells ``rest`` for it and the next."""
        decide = dwells_decider(continuations, rest)
        return run_to_horizon(mission.clone(), decide, decide, steps)[0]

    state = start(problem, grid, n_agents, steps, tour)
    best = total(state, dwells)
    replay, accepted, tried = best, 0, 0
    for n in range(len(dwells)):
        cands = [dwells[:n] + (dwells[n] + d,) + dwells[n + 1:] for d in (-60, -30, -15, 15, 30, 60)
                 if dwells[n] + d >= 0]
        values = run_tasks([functools.partial(total, state, c[n:]) for c in cands], workers)
        tried += len(cands)
        j = int(np.argmin(values))
        if values[j] < best - 1e-9:
            best, dwells, accepted = values[j], cands[j], accepted + 1
        state = _until_visit(state, dwells_decider(continuations, dwells[n:]), n + 1, steps)
        if state.k >= steps:
            break
    return {"replayed_V_integral": replay, "best_V_integral": best, "moves_tried": tried, "moves_accepted": accepted}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default="problems/paper_4holes.toml")
    ap.add_argument("--agents", type=int, default=3)
    ap.add_argument("--skip-local", action="store_true", help="no local search on the executed schedule")
    ap.add_argument("--out", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args()
    problem = load_problem(ROOT / args.problem)
    grid = Grid.from_problem(problem)
    workers = fork_workers(None)
    out = {"problem": problem.name, "agents": args.agents}

    greedy = simulate(problem, schedule="greedy", agents=args.agents, progress=False)
    planned = simulate(problem, schedule="planned", agents=args.agents, progress=False)
    steps = len(greedy.V) - 1
    G, Pn = float(greedy.V.sum()), float(planned.V.sum())
    need = (0.8 * G - planned.V[:LATE].sum()) / (steps + 1 - LATE)
    print(f"greedy V_integral {G:.1f}; planned (theorem1) {Pn:.1f} = {Pn / G:.3f} x greedy; 0.80 x greedy = "
          f"{0.8 * G:.1f} needs the late mean (k >= {LATE}) <= {need:.3f} after the planned run's first {LATE} steps")
    out.update(greedy_V_integral=G, planned_V_integral=Pn, late_mean_needed=need)
    print(f"{'run':<10} {'late mean V':>11} {'Omega1 excess':>13} {'hole mass':>9} {'hole shape':>10} "
          f"{'min V_k (k>=1000)':>17}")
    for name, tr in (("greedy", greedy), ("planned", planned)):
        s = split_late(problem, grid, tr)
        late = float(tr.V[LATE:].mean())
        print(f"{name:<10} {late:>11.3f} {s['omega1_excess']:>13.3f} {s['hole_mass_mismatch']:>9.3f} "
              f"{s['hole_shape_error']:>10.3f} {tr.V[1000:].min():>17.3f}")
        out[name] = {"late_mean": late, "min_V_after_1000": float(tr.V[1000:].min()), **s}

    tour = tuple(planned.extra["plan_order"])
    per = periodic_search(problem, grid, args.agents, steps, tour, workers)
    print(f"periodic fixed dwells (order {'-'.join(map(str, tour))}, {per['patterns_tried']} patterns): best late "
          f"mean {per['best_late_mean']:.3f} with dwells by hole {per['dwells_by_hole']}")
    out["periodic"] = per
    if not args.skip_local:
        loc = local_search(problem, grid, args.agents, steps, tour, [float(v.dwell_steps) for v in planned.visits],
                           workers)
        print(f"local search on the executed schedule: replayed {loc['replayed_V_integral']:.1f}, best "
              f"{loc['best_V_integral']:.1f} ({loc['moves_accepted']} of {loc['moves_tried']} moves accepted)")
        out["local"] = loc
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
