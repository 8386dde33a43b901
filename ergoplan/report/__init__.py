"""The report PDF: the paper's figures reproduced, planned vs greedy, Theorem 1 per visit, the claims.

    problem file ─► plan_runs (which runs) ─► run_all (parallel processes; runs folder of
    summary.json + trace.npz) ─► pages (figures.py, claims.py) ─► PDF (temp file, then rename)

Every number in the PDF comes from the runs this call makes; the Fig. 3 fields are recomputed by
replaying the trace's positions through a fresh DensityLedger. A failed or interrupted report leaves
neither the PDF nor the runs folder behind (both are built under temporary names).
"""
from __future__ import annotations

import os
import platform
import subprocess
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path


from ..density import Grid
from ..problem import Problem, load_problem
from ..io import atomic_path, check_report_out, report_runs_dir, staged_folder
from ..resources import check_runs, resolve_steps
from . import figures as F
from .geo import MapFrame, step_seconds, title_lines
from ..compare import check_ensemble_runs, draw_ensemble
from .claims import evaluate_claims, is_paper_problem
from .ensemble import (ensemble_claim, ensemble_lawnmower_claim, ensemble_page, ensemble_split_claim,
                       report_ensemble_specs, run_report_ensemble)
from .runs import METHODS, PAPER_K, ReportPlan, RunResult, default_budgets, plan_runs, replay, run_all

__all__ = ["build_report", "check_report_out", "ReportInfo", "METHODS", "plan_runs", "run_all"]

#: rcParams of every page: TrueType fonts embedded (not Type 3), rasters at 150 dpi.
RC = {"pdf.fonttype": 42, "ps.fonttype": 42, "pdf.compression": 9, "savefig.dpi": 150,
      "font.family": "DejaVu Sans", "axes.titlesize": 9, "axes.labelsize": 8}


@dataclass(frozen=True)
class ReportInfo:
    path: Path             # the PDF
    runs_dir: Path         # summary.json + trace.npz of every run
    pages: int
    runs_seconds: float    # wall time of the runs (parallel)
    total_seconds: float


def build_report(problem_path: str | Path, out_pdf: str | Path, steps: int | None = None,
                 workers: int | None = None, command: str | None = None, *, runs_dir: str | Path | None = None,
                 methods=None, run_budget: float | None = None,
                 total_budget: float | None = None, log=None, ensemble: int | None = None,
                 seed: int | None = None, split: bool = False) -> ReportInfo:
    """Run what the report needs and write the PDF ``out_pdf`` (atomically).

    ``steps``: horizon K of every run (default: the problem's run.steps); Fig. 3's snapshot steps are
    scaled by K/10000. ``workers``: runs going at once, each in its own process (default: the cores).
    ``runs_dir``: where the runs' summary.json / trace.npz go (default: ``<out stem>_runs`` beside the PDF).
    ``methods``: names of ``runs.METHODS`` to compare (default: all of them). ``run_budget`` / ``total_budget``:
    seconds one run / all runs may take before they are ended and shown as not available (default
    ``runs.default_budgets(K)``: 450 s / 480 s at K = 10000; the budget for all runs never cuts the runs
    of seconds, ``runs.is_quick``). ``log``: a callable told about progress
    (default: none; the CLI passes one writing to stderr when it is a terminal). ``ensemble``: also run the
    comparison's methods (with ``split``, greedy split too: ``report.ensemble.report_ensemble_specs``) on that many
    start sets drawn from ``seed`` (default run.seed) and add the ensemble page (``report.ensemble``).
    ``split``: Fig. 4's team sizes also as split teams (``runs.SPLIT_SERIES``): Σ V against N whole vs split,
    the schedule per agent, and the claim for split teams; the budget for all runs grows by four per-run
    budgets (its four split + MPC runs)."""
    t0 = time.perf_counter()
    out_pdf = Path(out_pdf)
    runs_dir = Path(runs_dir) if runs_dir is not None else report_runs_dir(out_pdf)
    check_report_out(out_pdf, runs_dir)
    problem = load_problem(problem_path)
    K = resolve_steps(problem, steps)
    plan = plan_runs(problem, K, methods=methods, split=split)
    # every run alone, `workers` of them at once, and every trace read back for the pages
    check_runs(problem, plan.specs, workers or os.cpu_count() or 1, what="the report's runs")
    grid = Grid.from_problem(problem)
    seed = problem.run.seed if seed is None else seed
    if ensemble is not None:
        check_ensemble_runs(ensemble, len(report_ensemble_specs(plan)))
    start_sets = draw_ensemble(problem, ensemble, seed, plan.team) if ensemble is not None else None
    command = command or f"build_report({str(problem_path)!r}, {str(out_pdf)!r}, steps={steps}, workers={workers})"

    # the PDF and the runs folder are staged under temporary names and renamed at the end (the runs
    # folder first); any exception, an interrupt included, removes both stages
    with atomic_path(out_pdf) as tmp_pdf, staged_folder(runs_dir) as tmp_runs:
        if log:
            log(f"report: {len(plan.specs)} runs of K = {K} on {workers or os.cpu_count()} workers")
        t_runs = time.perf_counter()
        per_run, all_runs = default_budgets(K)
        if split:   # four split + MPC runs, minutes each: four run budgets more
            all_runs += 4 * per_run
        results = run_all(problem, plan.specs, tmp_runs, workers=workers, log=log,
                          run_budget=per_run if run_budget is None else run_budget,
                          total_budget=all_runs if total_budget is None else total_budget)
        runs_seconds = time.perf_counter() - t_runs
        if log:
            log(f"report: runs done in {runs_seconds:.1f} s; drawing the pages")
        ens = None if start_sets is None else run_report_ensemble(problem, plan, start_sets, seed, tmp_runs,
                                                                  workers=workers, log=log)
        pages = write_pdf(tmp_pdf, problem, grid, plan, results, command=command, workers=workers,
                          runs_seconds=runs_seconds, runs_dir=runs_dir, ensemble=ens)
    return ReportInfo(out_pdf, runs_dir, pages, runs_seconds, time.perf_counter() - t0)


# ---------------------------------------------------------------------------------------------
def write_pdf(path: Path, problem: Problem, grid: Grid, plan: ReportPlan, results: dict[str, RunResult], *,
              command: str, workers: int | None, runs_seconds: float, runs_dir: Path, ensemble=None) -> int:
    """Assemble every page into the PDF at ``path``; returns the page count."""
    import matplotlib
    from matplotlib.backends.backend_pdf import PdfPages

    with matplotlib.rc_context(RC):
        pages = list(make_pages(problem, grid, plan, results, command=command, workers=workers,
                                runs_seconds=runs_seconds, runs_dir=runs_dir, ensemble=ensemble))
        step_s = step_seconds(problem)
        footer = f"ergoplan report - {problem.name} - K = {plan.steps}" + (
            "" if step_s is None else f" ({plan.steps * step_s / 60:g} min)")
        meta = {"Title": f"ergoplan report: {problem.name}", "Author": "ergoplan",
                "Subject": "Ergodic multi-agent exploration: the paper's figures, planned vs greedy",
                "Creator": f"ergoplan {_version('ergoplan')} (matplotlib {matplotlib.__version__})"}
        with PdfPages(path, metadata=meta) as pdf:
            for n, fig in enumerate(pages, start=1):
                F.page_footer(fig, f"{footer} - page {n} of {len(pages)}")
                F.spell_missing_glyphs(fig)
                pdf.savefig(fig)
            count = pdf.get_pagecount()
    return count


def make_pages(problem, grid, plan, results, *, command, workers, runs_seconds, runs_dir, ensemble=None):
    compare = [results[k] for k in plan.compare]
    fig4 = plan.fig4_results(results)
    greedy = results[plan.compare[0]]
    step_s = step_seconds(problem)   # None: times in steps
    yield title_page(problem, grid, plan, results, command=command, workers=workers,
                     runs_seconds=runs_seconds, runs_dir=runs_dir)
    yield fig3_page(problem, grid, plan, results[plan.fig3])
    note = "" if plan.steps == PAPER_K else f"K = {plan.steps} (the paper's is {PAPER_K})."
    yield F.figure4_page(fig4, plan.skipped, note, step_s=step_s)
    if plan.split:
        series = [(label, [results[k] for k in keys]) for label, keys in plan.split]
        yield F.split_page(series, plan.split_teams, step_s=step_s)
    yield F.compare_page(compare, greedy, step_s=step_s)
    yield F.search_page(compare, step_s=step_s)
    if MapFrame.from_problem(problem, grid) is not None:   # lengths in metres: each agent's flight
        speeds = problem.units.speed if problem.units is not None else None
        yield from F.flight_pages(compare, step_s, speeds)
    sorties = getattr(problem, "sorties", None)
    if sorties is not None:   # each agent's sorties and ground time, each sortie's airborne minutes and reserve
        budget = [e - r for e, r in zip(sorties.endurance, sorties.reserve)]
        keys = list(dict.fromkeys([*plan.compare, *(k for _, ks in plan.split for k in ks)]))
        yield from F.sortie_pages([results[k] for k in keys], step_s, budget)
    if ensemble is not None:
        yield ensemble_page(ensemble)
    yield F.timelines_page(compare, grid.n_holes, problem.weights, step_s=step_s)
    if plan.split:
        planned = dict(plan.split)["planned theorem1 split + MPC"]
        team = plan.split_teams.index(plan.team) if plan.team in plan.split_teams else -1
        yield F.agent_timelines_page(results[planned[team]], grid.n_holes, step_s=step_s)
    yield from F.theorem1_pages(compare, step_s=step_s)
    claims = evaluate_claims(plan, results, problem)
    if ensemble:
        claims += [c for c in (ensemble_claim(ensemble), ensemble_split_claim(ensemble),
                               ensemble_lawnmower_claim(ensemble)) if c is not None]
    note = "" if is_paper_problem(problem) else \
        "This problem is not the paper's Section VI set-up; the claims are checked on it as stated. "
    if plan.steps != PAPER_K:
        note += f"K = {plan.steps}, not the paper's {PAPER_K}."
    yield from F.claims_pages(claims, note)


def fig3_page(problem, grid, plan, result: RunResult):
    starts = problem.starts(plan.team)
    extra = problem.starts()[plan.team:]
    frame = MapFrame.from_problem(problem, grid)
    if not result.ok:
        fig = F.new_figure()
        F.page_heading(fig, "Fig. 3 - snapshots of the exploration",
                       f"{result.label}: not available: {result.error}")
        F.plot_reference(grid, starts, extra, ax=fig.add_axes((0.1, 0.1, 0.5, 0.7)), frame=frame)
        return fig
    phis, Vs = replay(grid, result.positions, plan.snapshots, result.agent_phase)
    diff = max(abs(Vs[k] - float(result.V[k])) for k in Vs)
    check = (f"Fields replayed from the trace's positions; their V_k match the trace's (max |diff| {diff:.1e})."
             if diff <= 1e-9 else f"WARNING: replayed V_k differ from the trace's by {diff:.3e}.")
    label = (f"{result.label}, paper law (nearest + grad), N = {plan.team}, K = {plan.steps}"
             + ("" if plan.steps == PAPER_K else f" (snapshot steps scaled by K/{PAPER_K})"))
    return F.figure3_page(grid, starts, extra, phis, result.positions, label, check, frame=frame,
                          step_s=step_seconds(problem))


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def _git_commit() -> str:
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "-C", str(here), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=5)
        if rev.returncode != 0:
            return "unknown (not a git checkout)"
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return rev.stdout.strip() + (" with uncommitted changes" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown (git not available)"


def title_page(problem: Problem, grid: Grid, plan: ReportPlan, results, *, command, workers, runs_seconds,
               runs_dir):
    nx, ny = grid.shape
    frame_lines = title_lines(problem, plan.steps)   # none without units or [geo]
    prob = [f"name      {problem.name}", f"file      {problem.source}"]
    for i, c in enumerate(problem.components, start=1):
        prob.append(f"hole {i}    α {c.weight:g}  μ {list(c.mean)}  Σ {[list(r) for r in c.cov]}")
    starts = problem.starts()
    a = problem.agents
    v_max = f"{a.v_max:g}" if a.v_maxes is None else "[" + ", ".join(f"{v:g}" for v in a.v_maxes) + "]"
    covs = [list(r) for r in a.mass_cov] if a.mass_covs is None else [[list(r) for r in c] for c in a.mass_covs]
    prob.append(f"agents    v_max {v_max}, Σ^R {covs}, {len(starts)} starts")
    per_line = 2 if frame_lines else 4   # metres of a frame: seven-digit coordinates
    for j in range(0, len(starts), per_line):
        prob.append("          " + "  ".join((f"{j + i + 1}: ({x:.1f}, {y:.1f})" if frame_lines else
                                             f"{j + i + 1}: ({x:g}, {y:g})") for i, (x, y) in
                                            enumerate(starts[j:j + per_line])))
    g = problem.greedy
    prob += [f"holes     Mahalanobis radius {problem.holes.radius:g}",
             f"greedy    β {g.beta:g}, γ {g.gamma:g}, max dwell {g.max_dwell} steps",
             f"horizon   K = {plan.steps} steps (file: " + (
                 f"run.duration = {problem.units.duration:g} min" if getattr(problem.units, "duration", None)
                 else f"run.steps = {problem.run.steps}") + "); "
             f"team N = {plan.team}",
             f"mpc       horizon {problem.mpc.horizon}, separation {problem.mpc.separation:g}, "
             f"control weight {problem.mpc.control_weight:g}"
             + ("" if problem.mpc.objective == "ergodic" else f", objective {problem.mpc.objective}"),
             f"smc       {problem.smc.modes} modes per axis"]
    grid_lines = [f"cells     {nx} x {ny} = {nx * ny:,}, resolution {grid.resolution:g}",
                  f"domain    {list(map(float, grid.lower))} .. {list(map(float, grid.upper))}",
                  f"Ω2 mass   {grid.omega2_target:.4f} of ρ*; per hole "
                  + ", ".join(f"{m:.4f}" for m in grid.hole_target),
                  f"deposit   window ±{grid.window[0]} x ±{grid.window[1]} cells"]
    runs = []
    for spec in sorted(plan.specs, key=lambda s: s.key):
        r = results[spec.key]
        if r.ok:
            s = r.summary
            runs.append(f"{spec.key:<36} V_final {s['V_final']:.4f}  V_integral {s['V_integral']:.1f}  "
                        f"{s['wall_seconds']:.1f} s")
        else:
            runs.append(f"{spec.key:<36} not available: {r.error}"[:125])
    if frame_lines:   # the runs go to the right-hand column: wrapped to its width
        runs = [(line[:37] if i == 0 else " " * 37) + part for line in runs
                for i, part in enumerate(F.wrap(line[37:], 48))]
    runs += [f"runs took {runs_seconds:.1f} s on {workers or os.cpu_count()} worker processes",
             f"traces:   {runs_dir}/<run>/summary.json, trace.npz"]
    soft = [f"ergoplan {_version('ergoplan')} (git {_git_commit()})",
            f"python {platform.python_version()} on {platform.system()} {platform.machine()}",
            "  ".join(f"{d} {_version(d)}" for d in ("numpy", "scipy", "numba", "matplotlib")),
            "  ".join(f"{d} {_version(d)}" for d in ("casadi", "osqp", "pillow"))]
    if frame_lines:
        nx_m, ny_m = (float(u - l) for u, l in zip(grid.upper, grid.lower))
        grid_lines.append(f"size      {nx_m / 1000:.2f} km x {ny_m / 1000:.2f} km, cells {grid.resolution:g} m")
    made = [f"date      {datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M:%S UTC')}"]
    made += [("command   " if i == 0 else "          ") + part
             for i, part in enumerate(F.wrap(command, 100))]
    return F.text_page(
        f"ergoplan report - {problem.name}",
        [("Problem", prob)] + ([("Frame and units", frame_lines)] if frame_lines else [])
        + [("Grid", grid_lines), ("Made", made), ("Software", soft), ("Runs", runs)],
        fontsize=7.5,
        subtitle="Ergodic control for multi-agent exploration (Kabir, Lee, Macias): the paper's Fig. 3 and "
                 "Fig. 4 reproduced, planned vs greedy, Theorem 1 per visit, and the paper's claims checked.")
