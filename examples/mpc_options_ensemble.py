"""Paired ensemble of MPC or look-ahead options: the same start sets run with MPCMotion's own defaults (a solve at
every step, the best single step at every solve, one SQP iteration after a warm start — also where the loop would
choose otherwise, as it does for the whole team of the planned schedule and of greedy) and with given
``motion_options`` (``solve_every``, ``best_every_step``, ``warm_iter``, …) over them (``--base``: options of both arms, e.g. a schedule's setting that the second arm changes); per method the paired
ratio of V_integral (option / default) with its bootstrap interval, the Wilcoxon p and the runs' summed wall
time. ``--schedule-option`` / ``--schedule-base`` do the same for ``schedule_options`` (the planner's and its
look-ahead's, ``schedule.rollout.LookAheadSettings``); without ``--option`` or ``--base`` no motion options are
passed, so the paper's laws can be measured too.

    .venv/bin/python examples/mpc_options_ensemble.py [--problem problems/paper_4holes.toml] [--steps 3000]
        [--sets 20] [--methods greedy-mpc,planned-theorem1-mpc] [--workers 2] --option solve_every=2
        [--option best_every_step=False ...] [--base solve_every=2 --base warm_iter=3 ...]
    .venv/bin/python examples/mpc_options_ensemble.py --steps 10000 --methods planned-theorem1
        --schedule-base rollout_workers=1 --schedule-option "rollout_offsets=(0, 60, 150, 320)"

The start sets are the ensemble's (``compare.draw_ensemble``: the problem's [ensemble] table and run.seed),
so ``ergoplan compare … --ensemble M`` draws the same ones. Each run is one forked process's job, two at a
time by default (a look-ahead inside it: ``rollout_workers=1`` keeps it to its core; the numbers are the same).
Printed: one line per method (docs/results.md, "Issue 33: a solve every other step").
"""
from __future__ import annotations

import argparse
import ast
import inspect
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ergoplan.compare import draw_ensemble, method_specs, with_starts  # noqa: E402
from ergoplan.ensemble import paired_ratio  # noqa: E402
from ergoplan.problem import load_problem  # noqa: E402
from ergoplan.motion.mpc.motion import MPCMotion  # noqa: E402
from ergoplan.sim import run  # noqa: E402
from ergoplan.sim.loop import GREEDY_WHOLE_TEAM_MPC, PLANNED_WHOLE_TEAM_MPC  # noqa: E402

_MOTION_DEFAULTS = {name: p.default for name, p in inspect.signature(MPCMotion).parameters.items()}

_JOB: dict = {}   # the forked workers' problem, start sets, specs and the two option sets


def _option(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected key=value, got {text!r}")
    try:
        return key, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        raise argparse.ArgumentTypeError(f"{key}: expected a Python literal, got {value!r}") from None


def _run(job: tuple[int, int, int]) -> tuple[int, int, int, float, float]:
    variant, index, method = job
    t0 = time.perf_counter()
    trace = run(with_starts(_JOB["problem"], _JOB["sets"][index]), _JOB["specs"][method],
                motion_options=_JOB["options"][variant], schedule_options=_JOB["schedule_options"][variant])
    return variant, index, method, float(trace.V.sum()), time.perf_counter() - t0


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default=str(ROOT / "problems" / "paper_4holes.toml"))
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--sets", type=int, default=20)
    ap.add_argument("--methods", default="greedy-mpc,planned-theorem1-mpc")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--option", type=_option, action="append", default=[], metavar="KEY=VALUE",
                    help="an MPCMotion option of the second arm (repeatable)")
    ap.add_argument("--base", type=_option, action="append", default=[], metavar="KEY=VALUE",
                    help="an MPCMotion option of both arms, over the defaults (repeatable): e.g. the loop's "
                         "setting of a schedule, to measure a change from it")
    ap.add_argument("--schedule-option", type=_option, action="append", default=[], metavar="KEY=VALUE",
                    help="a schedule option (PlanSettings, LookAheadSettings) of the second arm (repeatable)")
    ap.add_argument("--schedule-base", type=_option, action="append", default=[], metavar="KEY=VALUE",
                    help="a schedule option of both arms (repeatable)")
    args = ap.parse_args(argv)
    if not args.option and not args.schedule_option:
        ap.error("give the second arm's options: --option or --schedule-option")
    problem = load_problem(args.problem)
    sets = draw_ensemble(problem, args.sets)
    known = method_specs()
    specs = [known[name].with_team(sets.shape[1], args.steps) for name in args.methods.split(",")]
    # both arms name every option the loop may set for a schedule (``sim.loop.PLANNED_WHOLE_TEAM_MPC``,
    # ``GREEDY_WHOLE_TEAM_MPC``): the first at MPCMotion's own defaults, the second with the given options over them
    if args.option or args.base:
        base = {key: _MOTION_DEFAULTS[key] for key in {**PLANNED_WHOLE_TEAM_MPC, **GREEDY_WHOLE_TEAM_MPC}}
        base.update(dict(args.base))
        options = (base, {**base, **dict(args.option)})
    else:   # no motion options at all (the paper's laws take none)
        options = (None, None)
    schedule_base = dict(args.schedule_base)
    schedule_options = (schedule_base or None, {**schedule_base, **dict(args.schedule_option)} or None)
    _JOB.update(problem=problem, sets=sets, specs=specs, options=options, schedule_options=schedule_options)
    jobs = [(v, i, m) for i in range(len(sets)) for m in range(len(specs)) for v in (0, 1)]
    with multiprocessing.get_context("fork").Pool(args.workers) as pool:
        results = {(v, i, m): (V, wall) for v, i, m, V, wall in pool.map(_run, jobs, chunksize=1)}
    print(f"{args.problem}: K = {args.steps}, {len(sets)} start sets, options {options[1]} against {options[0]}, "
          f"schedule options {schedule_options[1]} against {schedule_options[0]}")
    for m, spec in enumerate(specs):
        before = np.array([results[(0, i, m)][0] for i in range(len(sets))])
        after = np.array([results[(1, i, m)][0] for i in range(len(sets))])
        wall = [sum(results[(v, i, m)][1] for i in range(len(sets))) for v in (0, 1)]
        r = paired_ratio(after, before, baseline="default")
        print(f"  {spec.method}: Σ V mean {before.mean():,.1f} -> {after.mean():,.1f}; ratio {r['mean']:.4f} "
              f"[{_shown(r['ci_low'], '.4f')}, {_shown(r['ci_high'], '.4f')}] ({r['ci_method']}); lower on "
              f"{r['n_beats']} of {len(sets)}; Wilcoxon p {_shown(r['wilcoxon_p'], '.2g')}; the runs' wall "
              f"{wall[0]:.0f} -> {wall[1]:.0f} s")


def _shown(value, spec: str) -> str:
    """``value`` in format ``spec``; "n/a" where the ensemble gives none (too few sets, or every pair equal)."""
    return "n/a" if value is None else format(value, spec)


if __name__ == "__main__":
    main()
