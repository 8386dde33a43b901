"""Benchmark the planned schedule: plan solve time for 4 and 8 holes (twice each: the machine is
shared), the model's predicted V_integral, and — unless ``--quick`` — the executed V_integral of greedy,
planned (theorem1) and planned (free) with the paper's combined law on every benchmark problem.

    .venv/bin/python examples/bench_planner.py [--quick] [--steps 10000] [--motion paper|mpc]
                                               [--problems paper,fig2,...] [--out bench_planner.json]

Budgets from the issue: plan solve ≤ 1 s for 4 holes, ≤ 10 s for 8 holes; planned (theorem1)
V_integral ≤ 0.80 × greedy.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ergoplan.compare import compare  # noqa: E402
from ergoplan.problem import load_problem  # noqa: E402
from ergoplan.schedule.plan import solve_plan  # noqa: E402

SOLVE_CASES = [("problems/paper_4holes.toml", 3, 1.0), ("problems/eight_holes.toml", 3, 10.0)]
RUN_CASES = [("problems/paper_4holes.toml", 3, None), ("problems/fig2_3holes.toml", None, None),
             ("problems/rotated_6holes.toml", 3, None), ("problems/eight_holes.toml", 3, None)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="plan solve times only, no simulated runs")
    ap.add_argument("--steps", type=int, default=None, help="horizon K (default: each problem's run.steps)")
    ap.add_argument("--motion", default="paper", choices=("paper", "mpc"), help="motion of the executed runs")
    ap.add_argument("--problems", default=None,
                    help="comma-separated subset of the executed problems (paper, fig2, rotated, eight)")
    ap.add_argument("--out", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args()
    report = {"solve": [], "runs": []}

    print("plan solve (OSQP, order search + visit count + dwell times), two measurements each")
    print(f"{'problem':<22} {'holes':>5} {'mode':<9} {'solve s':>15} {'budget':>7} {'visits':>6} "
          f"{'predicted V_int':>15} order")
    for path, N, budget in SOLVE_CASES:
        problem = load_problem(ROOT / path)
        for mode in ("theorem1", "free"):
            times = []
            for _ in range(2):
                r = solve_plan(problem, args.steps, N, mode)
                times.append(r.solver["solve_seconds"])
            print(f"{Path(path).name:<22} {problem.n_holes:>5} {mode:<9} {times[0]:>7.2f} {times[1]:>7.2f} "
                  f"{budget:>6.0f}s {len(r.visits):>6} {r.predicted_V_integral:>15.1f} "
                  f"{'-'.join(map(str, r.order))}")
            report["solve"].append({"problem": problem.name, "holes": problem.n_holes, "mode": mode,
                                    "solve_seconds": times, "budget_seconds": budget,
                                    "qp_solves": r.solver["qp_solves"], "visits": len(r.visits),
                                    "predicted_V_integral": r.predicted_V_integral, "order": list(r.order)})
    if not args.quick:
        print(f"\nexecuted on the ledger ({args.motion} motion, combined law)")
        print(f"{'problem':<22} {'N':>2} {'K':>6} {'greedy':>8} {'planned-th1':>11} {'ratio':>6} "
              f"{'planned-free':>12} {'ratio':>6} {'theorem1 held':>13}")
        keys = args.problems.split(",") if args.problems else None
        for path, N, _ in RUN_CASES:
            if keys and not any(Path(path).name.startswith(k) for k in keys):
                continue
            problem = load_problem(ROOT / path)
            t0 = time.perf_counter()
            doc = compare(problem, args.steps, N, motion=args.motion, progress=False)
            rows = {m["method"]: m for m in doc["methods"]}
            g, t1, fr = rows["greedy"], rows["planned-theorem1"], rows["planned-free"]
            print(f"{Path(path).name:<22} {doc['agents']:>2} {doc['steps']:>6} {g['V_integral']:>8.1f} "
                  f"{t1['V_integral']:>11.1f} {t1['ratio_to_greedy']:>6.3f} {fr['V_integral']:>12.1f} "
                  f"{fr['ratio_to_greedy']:>6.3f} {t1['theorem1_held']:>6}/{t1['theorem1_checked']:<6}"
                  f"  ({time.perf_counter() - t0:.0f}s)")
            report["runs"].append({"problem": doc["problem"], "agents": doc["agents"], "steps": doc["steps"],
                                   **{m: {"V_integral": rows[m]["V_integral"], "ratio_to_greedy":
                                          rows[m]["ratio_to_greedy"], "V_final": rows[m]["V_final"]}
                                      for m in rows}})
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
