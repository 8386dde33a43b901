"""Benchmark the split team's MPC two ways: one NLP per group of agents sharing a hole (what
``--split on --motion mpc`` runs, ``SplitMPCMotion``) against one centralised NLP for all of them, each
agent with its own hole (``TeamNLP(..., agent_holes=True)``).

    .venv/bin/python examples/bench_split_central.py [--steps 3000] [--agents 8,5]
                                                     [--problem problems/paper_4holes.toml] [--check-trace]

For each team size it runs ``--split on --schedule planned --motion mpc`` through ``ergoplan.sim.run``
with the groups stepped one after the other in this process (``workers=1``), and records every group
solve (``TeamNLP.solve`` wrapped for the run): the group's agents, its inputs (p, w0, lam_x0, lam_g0), its
outputs and its solve wall time. The run itself is untouched (``--check-trace`` runs it again without the
recording and compares the traces bit for bit). Then, for every step at which two or more groups solved,
it gathers those groups' problems into one centralised problem for the union of their agents
(``TeamNLP.gather``: each agent's x_0, models, hole and warm start interleaved per stage; separation
multipliers across groups 0), built once per union size, and solves it the way ``MPCMotion`` does (one
solve, and one more from its answer when its first step breaks the limits by more than the accepted
violation). Both ways start from the same warm starts, the groups'.

Prints per team size: the run's wall time; the NLP sizes (n_w, n_g) and fresh build times of the group
sizes and the union sizes; over the steps with two or more solving groups, the solve time (total and
per-step median) of the groups (summed: one process) and of the centralised NLP; how far the centralised
first step is from the groups' (max over agents of |Δu_1|, relative to v_max); and the objectives: the
centralised NLP's J at its own answer against the sum of the groups' J at theirs (``score``), and, as a
check of the gathering, the centralised J at the groups' answers against that sum. Timings on a shared
machine vary: run it twice.
"""
from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ergoplan.motion.mpc.motion import _VIOLATION_TOL, MPCMotion  # noqa: E402
from ergoplan.motion.mpc.nlp import TeamNLP  # noqa: E402
from ergoplan.motion.mpc.split import SplitMPCMotion  # noqa: E402
from ergoplan.options import RunSpec  # noqa: E402
from ergoplan.problem import load_problem  # noqa: E402
from ergoplan.sim import run  # noqa: E402


class SolveRecorder:
    """While entered: every ``TeamNLP.solve`` made by a split group's ``MPCMotion`` is recorded (copies of
    its inputs and outputs, its wall time, the step and the group's agents); the calls themselves are
    passed through unchanged."""

    def __init__(self):
        self.solves: list[dict] = []
        self._local = threading.local()

    def __enter__(self):
        local, solves = self._local, self.solves
        self._orig = (SplitMPCMotion.step, MPCMotion.step, TeamNLP.solve)
        split_step, group_step, solve = self._orig

        def split_step_rec(mover, ledger, positions, in_hole, target):
            if mover.workers != 1:
                raise RuntimeError("the recorder needs the groups stepped one after the other, in this process")
            local.k = ledger.k
            local.target = np.broadcast_to(np.asarray(target), (len(positions),)).copy()
            try:
                return split_step(mover, ledger, positions, in_hole, target)
            finally:
                local.target = None

        def group_step_rec(mover, ledger, positions, in_hole, target):
            split_target = getattr(local, "target", None)
            local.group = None if split_target is None else (
                local.k, int(target), tuple(int(i) for i in np.flatnonzero(split_target == target)))
            try:
                return group_step(mover, ledger, positions, in_hole, target)
            finally:
                local.group = None

        def solve_rec(nlp, p, w0, lam_x0, lam_g0):
            group = getattr(local, "group", None)
            inputs = [np.array(a, dtype=float, copy=True) for a in (p, w0, lam_x0, lam_g0)]
            t0 = time.perf_counter()
            out = solve(nlp, p, w0, lam_x0, lam_g0)
            seconds = time.perf_counter() - t0
            if group is not None:
                k, hole, agents = group
                w, lam_x, lam_g, ok, status = out
                solves.append({"k": k, "hole": hole, "agents": agents, "nlp": nlp, "inputs": inputs,
                               "out": [np.array(a, dtype=float, copy=True) for a in (w, lam_x, lam_g)],
                               "ok": ok, "status": status, "seconds": seconds})
            return out

        SplitMPCMotion.step, MPCMotion.step, TeamNLP.solve = split_step_rec, group_step_rec, solve_rec
        return self

    def __exit__(self, *exc):
        SplitMPCMotion.step, MPCMotion.step, TeamNLP.solve = self._orig
        return False

    def steps(self) -> dict[int, list[dict]]:
        """Per step k, one entry per group that solved: its agents, the NLP, the first solve's inputs, the
        last solve's outputs, its solve calls and their summed wall time."""
        by_step: dict[int, dict[tuple, dict]] = defaultdict(dict)
        for s in self.solves:
            g = by_step[s["k"]].get(s["agents"])
            if g is None:
                by_step[s["k"]][s["agents"]] = {"agents": s["agents"], "hole": s["hole"], "nlp": s["nlp"],
                                                "inputs": s["inputs"], "out": s["out"], "ok": s["ok"],
                                                "calls": 1, "seconds": s["seconds"]}
            else:   # the resolve from the first solve's answer
                g.update(out=s["out"], ok=s["ok"], calls=g["calls"] + 1, seconds=g["seconds"] + s["seconds"])
        return {k: list(groups.values()) for k, groups in sorted(by_step.items())}


def _build(cfg, n, like: TeamNLP, mass_cov, agent_holes: bool):
    t0 = time.perf_counter()
    nlp = TeamNLP(cfg, n, like.v_max, like.res, like.lower, like.upper, mass_cov, agent_holes=agent_holes)
    return nlp, time.perf_counter() - t0


def _solve_like_mpcmotion(nlp: TeamNLP, p, w, lam_x, lam_g, x0):
    """One solve, and a second from its answer when its first step breaks the limits (MPCMotion._step)."""
    t0 = time.perf_counter()
    w, lam_x, lam_g, ok, status = nlp.solve(p, w, lam_x, lam_g)
    calls = 1
    good = ok and bool(np.all(np.isfinite(w)))
    violation = nlp.violation(w, x0, p) if good else math.inf
    if good and violation > _VIOLATION_TOL:
        calls = 2
        w, lam_x, lam_g, ok, status = nlp.solve(p, w, lam_x, lam_g)
        good = ok and bool(np.all(np.isfinite(w)))
        violation = nlp.violation(w, x0, p) if good else math.inf
    return w, good and violation <= _VIOLATION_TOL, calls, time.perf_counter() - t0


def bench(problem, agents: int, steps: int, check_trace: bool, converged: int = 0) -> None:
    spec = RunSpec(schedule="planned", motion="mpc", agents=agents, steps=steps, split=True)
    options = {"motion_options": {"workers": 1}}     # the groups one after the other, in this process
    with SolveRecorder() as rec:
        t0 = time.perf_counter()
        trace = run(problem, spec, **options)
        wall = time.perf_counter() - t0
    print(f"N={agents} K={steps}: run (recorded, groups one after the other, workers=1) wall {wall:.1f} s, "
          f"V_integral {trace.summary()['V_integral']:.1f}, group solve calls {len(rec.solves)}", flush=True)
    if check_trace:
        plain = run(problem, spec, **options)
        same = (np.array_equal(plain.positions, trace.positions) and np.array_equal(plain.V, trace.V)
                and np.array_equal(plain.agent_target, trace.agent_target))
        print(f"  trace without the recording: {'identical' if same else 'DIFFERENT'} "
              f"(positions, V, agent targets)", flush=True)

    by_step = rec.steps()
    if not by_step:
        print("  no group solved: nothing to compare")
        return
    mass_cov = np.array(problem.agents.mass_cov, dtype=float)
    like = by_step[next(iter(by_step))][0]["nlp"]
    cfg = like.cfg
    v_max = like.v_max

    multi = {k: g for k, g in by_step.items() if len(g) >= 2}
    single_seconds = sum(g[0]["seconds"] for k, g in by_step.items() if len(g) == 1)
    print(f"  steps with a group solve: {len(by_step)}; with two or more: {len(multi)} "
          f"(first at k={min(multi) if multi else '-'}); one-group steps' solve time {single_seconds:.2f} s")

    group_sizes = sorted({len(g["agents"]) for groups in by_step.values() for g in groups})
    for n in group_sizes:                                 # fresh builds, timed here (the run's are in its wall)
        nlp, seconds = _build(cfg, n, like, mass_cov, agent_holes=False)
        print(f"  group NLP n={n}: n_w {nlp.n_w}, n_g {nlp.n_g}, n_p {nlp.n_p}, build {seconds:.2f} s")
    central: dict[int, TeamNLP] = {}
    for n in sorted({sum(len(g["agents"]) for g in groups) for groups in multi.values()}):
        central[n], seconds = _build(cfg, n, like, mass_cov, agent_holes=True)
        c = central[n]
        print(f"  centralised NLP n={n}: n_w {c.n_w}, n_g {c.n_g}, n_p {c.n_p}, build {seconds:.2f} s")
    if not multi:
        return

    t_groups, t_max, t_central, du, dJ, dJ_check = [], [], [], [], [], []
    calls_groups = calls_central = bad_groups = bad_central = both_taken = n_group_solves = 0
    sizes: dict[int, int] = defaultdict(int)
    for k, groups in multi.items():
        union = np.array(sorted(a for g in groups for a in g["agents"]))
        nlp = central[len(union)]
        sizes[len(union)] += 1
        places = [np.searchsorted(union, g["agents"]) for g in groups]
        p, w0, lx0, lg0 = nlp.gather([(g["nlp"], pl, *g["inputs"]) for g, pl in zip(groups, places)])
        x0 = p[:2 * nlp.N].reshape(nlp.N, 2)
        w, good, calls, seconds = _solve_like_mpcmotion(nlp, p, w0, lx0, lg0, x0)
        t_central.append(seconds)
        calls_central += calls
        bad_central += not good
        t_groups.append(sum(g["seconds"] for g in groups))
        t_max.append(max(g["seconds"] for g in groups))
        calls_groups += sum(g["calls"] for g in groups)
        n_group_solves += len(groups)
        bad_groups += sum(not g["ok"] for g in groups)
        u1 = nlp.decode(w)[0][0]
        worst = 0.0
        J_groups = 0.0
        taken = good
        for g, pl in zip(groups, places):
            gw, gp = g["out"][0], g["inputs"][0]
            g_x0 = gp[:2 * g["nlp"].N].reshape(-1, 2)
            taken &= g["ok"] and bool(np.all(np.isfinite(gw))) and g["nlp"].violation(gw, g_x0, gp) <= _VIOLATION_TOL
            worst = max(worst, float(np.linalg.norm(u1[pl] - g["nlp"].decode(gw)[0][0], axis=1).max()))
            J_groups += g["nlp"].score(gw, gp)
        both_taken += taken
        du.append(worst / v_max if taken else np.nan)
        J_c = nlp.score(w, p)
        _, w_groups, _, _ = nlp.gather([(g["nlp"], pl, g["inputs"][0], g["out"][0], g["out"][1], g["out"][2])
                                        for g, pl in zip(groups, places)])
        scale = max(1.0, abs(J_groups))
        dJ.append((J_c - J_groups) / scale)
        dJ_check.append(abs(nlp.score(w_groups, p) - J_groups) / scale)
    t_groups, t_max, t_central = np.array(t_groups), np.array(t_max), np.array(t_central)
    du, dJ, dJ_check = np.array(du), np.array(dJ), np.array(dJ_check)
    n_multi = len(multi)
    print(f"  over the {n_multi} steps with two or more solving groups (union sizes "
          + ", ".join(f"{n}: {c} steps" for n, c in sorted(sizes.items())) + "):")
    print(f"    solve time, groups (summed, one thread): total {t_groups.sum():7.2f} s, "
          f"median per step {1e3 * np.median(t_groups):7.2f} ms, p95 {1e3 * np.percentile(t_groups, 95):7.2f} ms"
          f"  ({n_group_solves} group solves in {calls_groups} solver calls, {bad_groups} not ok)")
    print(f"    solve time, centralised:                total {t_central.sum():7.2f} s, "
          f"median per step {1e3 * np.median(t_central):7.2f} ms, p95 {1e3 * np.percentile(t_central, 95):7.2f} ms"
          f"  ({n_multi} solves in {calls_central} solver calls, {bad_central} not taken: not ok or over the "
          f"violation tolerance)")
    print(f"    centralised / groups: total {t_central.sum() / t_groups.sum():.2f}x, "
          f"median of per-step ratios {np.median(t_central / t_groups):.2f}x; "
          f"(groups' per-step max, the bound for ideal workers: total {t_max.sum():.2f} s)")
    d = du[np.isfinite(du)]
    print(f"    first step, max over agents |Δu_1| / v_max, at the {both_taken} steps where both answers would be "
          f"taken: median {np.median(d):.2e}, p95 {np.percentile(d, 95):.2e}, max {d.max():.2e}; "
          f"steps with > 1e-6: {int((d > 1e-6).sum())}, > 1e-3: {int((d > 1e-3).sum())}, "
          f"> 1e-1: {int((d > 1e-1).sum())}")
    print(f"    J_centralised − Σ J_groups, relative to max(1, |Σ J_groups|): median {np.median(dJ):+.2e}, "
          f"min {dJ.min():+.2e}, max {dJ.max():+.2e}; centralised lower at {int((dJ < -1e-9).sum())}, "
          f"higher at {int((dJ > 1e-9).sum())} of {n_multi} steps")
    print(f"    check, centralised J at the groups' answers vs Σ J_groups: max relative |Δ| {dJ_check.max():.1e}",
          flush=True)
    if converged:
        _converged(problem, multi, cfg, like, mass_cov, converged)


def _converged(problem, multi: dict, cfg, like: TeamNLP, mass_cov, samples: int, solver: str = "ipopt",
               max_iter: int = 200) -> None:
    """Both ways solved much further (``solver`` with ``max_iter`` iterations) from the recorded starts of
    ``samples`` evenly spaced multi-group steps: do the answers agree once converged?"""
    import dataclasses

    deep = dataclasses.replace(cfg, solver=solver, max_iter=max_iter)
    keys = list(multi)
    keys = [keys[i] for i in np.unique(np.linspace(0, len(keys) - 1, samples).round().astype(int))]
    built: dict[tuple[int, bool], TeamNLP] = {}

    def nlp_for(n, agent_holes):
        if (n, agent_holes) not in built:
            built[n, agent_holes] = _build(deep, n, like, mass_cov, agent_holes)[0]
        return built[n, agent_holes].fork()      # a fresh memory per solve: no history on either side

    du, dJ, converged, statuses = [], [], [], defaultdict(int)
    done = ("Solve_Succeeded", "Solved_To_Acceptable_Level", "sqp:Solve_Succeeded")
    for k in keys:
        groups = multi[k]
        union = np.array(sorted(a for g in groups for a in g["agents"]))
        places = [np.searchsorted(union, g["agents"]) for g in groups]
        central = nlp_for(len(union), True)
        mine = [(nlp_for(g["nlp"].N, False), pl, *g["inputs"]) for g, pl in zip(groups, places)]
        p, w0, lx0, lg0 = central.gather(mine)
        w, _, _, ok, status = central.solve(p, w0, lx0, lg0)
        statuses["centralised " + status] += 1
        u1 = central.decode(w)[0][0]
        worst, J_groups, all_done = 0.0, 0.0, ok and status in done
        for nlp, pl, gp, gw0, glx0, glg0 in mine:
            gw, _, _, gok, gstatus = nlp.solve(gp, gw0, glx0, glg0)
            statuses["group " + gstatus] += 1
            all_done &= gok and gstatus in done
            worst = max(worst, float(np.linalg.norm(u1[pl] - nlp.decode(gw)[0][0], axis=1).max()))
            J_groups += nlp.score(gw, gp)
        du.append(worst / like.v_max)
        dJ.append((central.score(w, p) - J_groups) / max(1.0, abs(J_groups)))
        converged.append(all_done)
    du, dJ, converged = np.array(du), np.array(dJ), np.array(converged, dtype=bool)
    print(f"  solved further ({solver} max_iter {max_iter}, fresh memories) at {len(keys)} of those steps: "
          f"|Δu_1| / v_max median {np.median(du):.2e}, max {du.max():.2e}; relative J_c − Σ J_g median "
          f"{np.median(dJ):+.2e}, min {dJ.min():+.2e}, max {dJ.max():+.2e}; statuses "
          + ", ".join(f"{k} {v}" for k, v in sorted(statuses.items())), flush=True)
    if converged.any():
        print(f"    at the {int(converged.sum())} of them where every solve converged: |Δu_1| / v_max median "
              f"{np.median(du[converged]):.2e}, max {du[converged].max():.2e}; relative J_c − Σ J_g median "
              f"{np.median(dJ[converged]):+.2e}, min {dJ[converged].min():+.2e}, max {dJ[converged].max():+.2e}",
              flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default=str(ROOT / "problems" / "paper_4holes.toml"))
    ap.add_argument("--steps", type=int, default=3000, help="steps per run (the first ~1000 are mostly transit)")
    ap.add_argument("--agents", default="8,5", help="team sizes, comma-separated")
    ap.add_argument("--check-trace", action="store_true",
                    help="run each team again without the recording and compare the traces")
    ap.add_argument("--converged", type=int, default=40, metavar="S",
                    help="also solve both ways much further at S sampled steps (0: not)")
    args = ap.parse_args(argv)
    problem = load_problem(args.problem)
    for n in [int(a) for a in args.agents.split(",") if a]:
        bench(problem, n, args.steps, args.check_trace, args.converged)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
