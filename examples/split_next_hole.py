"""Readings of the greedy split's next hole, paired over random start sets: does "the largest deficit per
agent, discounted by the transit time" matter in how it is read?

    .venv/bin/python examples/split_next_hole.py [--problem problems/paper_4holes.toml] [--agents 2,5,8]
                                                 [--sets 100] [--seed 1] [--workers 2] [--out readings.json]

Each reading scores the holes an agent leaving hole ``leaving`` may go to (D the holes' signed deficits,
mass; M = N(k+1) the deposits so far; n the other agents there or on the way; t the transit steps):

- ``rule``: D·M/(1 + n) − t, the schedule's own (``ergoplan.schedule.split.next_hole``): the deposits the
  hole still lacks per agent, less the steps spent getting there;
- ``twice``: D·M/(1 + n) − 2t, the transit counted there and back;
- ``rate``: f/(f + t) with f = D·M/(1 + n) (D itself where f ≤ 0): the share of the trip spent filling;
- ``plain``: D/(1 + n), no discount.

Every reading runs greedy split with the paper's law on the same start sets (drawn as ``compare --ensemble``
draws them, from ``--seed``) and on the problem's own starts; a reading replaces ``next_hole`` in the forked
worker that runs it. Printed per team size: each reading's mean V_integral and its paired difference to
``rule`` with a 95 % t-interval, and the problem's starts.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import ergoplan.schedule.split as split  # noqa: E402
from ergoplan.compare import draw_ensemble, with_starts  # noqa: E402
from ergoplan.problem import load_problem  # noqa: E402
from ergoplan.sim import simulate  # noqa: E402


def _rule(D, M, n, t):
    return D * M / (1.0 + n) - t


def _twice(D, M, n, t):
    return D * M / (1.0 + n) - 2.0 * t


def _rate(D, M, n, t):
    f = D * M / (1.0 + n)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(f > 0.0, f / (f + t), D)


def _plain(D, M, n, t):
    return D / (1.0 + n)


READINGS = {"rule": _rule, "twice": _twice, "rate": _rate, "plain": _plain}


def _next_hole(value):
    def next_hole(deficits, M, others, transit, leaving):
        v = np.array(value(deficits, M, others, transit), dtype=float)
        v[leaving - 1] = -np.inf
        return int(np.argmax(v)) + 1
    return next_hole


def _run(task) -> tuple[str, int, int, float]:
    problem, reading, N, index, starts = task
    split.next_hole = _next_hole(READINGS[reading])   # this worker's reading
    trace = simulate(with_starts(problem, starts), schedule="greedy", split=True, progress=False)
    return reading, N, index, float(trace.V.sum())


def main() -> None:
    from scipy import stats

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--problem", default="problems/paper_4holes.toml")
    p.add_argument("--agents", default="2,5,8")
    p.add_argument("--sets", type=int, default=100)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    problem = load_problem(args.problem)
    teams = [int(n) for n in args.agents.split(",")]
    tasks = []
    for N in teams:
        sets = draw_ensemble(problem, args.sets, args.seed, N)
        own = np.asarray(problem.starts()[:N])
        tasks += [(problem, r, N, i, s) for r in READINGS for i, s in [(-1, own), *enumerate(sets)]]
    with multiprocessing.get_context("fork").Pool(args.workers) as pool:
        results = pool.map(_run, tasks, chunksize=4)
    V = {(r, N, i): v for r, N, i, v in results}
    for N in teams:
        base = np.array([V["rule", N, i] for i in range(args.sets)])
        print(f"N = {N}, {args.sets} start sets (seed {args.seed}); the problem's starts: "
              + ", ".join(f"{r} {V[r, N, -1]:.1f}" for r in READINGS))
        for r in READINGS:
            d = np.array([V[r, N, i] for i in range(args.sets)]) - base
            half = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float("nan")
            print(f"  {r:<6} mean {base.mean() + d.mean():8.1f}   − rule {d.mean():+7.1f} ± {half:5.1f}   "
                  f"lower in {int((d < 0).sum())} of {len(d)}")
    if args.out:
        Path(args.out).write_text(json.dumps([list(k) + [v] for k, v in V.items()]))


if __name__ == "__main__":
    main()
