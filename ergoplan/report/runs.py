"""The runs a report needs, run in parallel processes, and the snapshot fields replayed from them.

Every number of the report comes from these runs: each one is an ordinary ``ergoplan.simulate`` call
whose summary.json and trace.npz are written into the report's runs folder. A method that raises
(a solver failure, too few starts) is kept as a ``RunResult`` with an
``error`` — the report shows it as "not available: <reason>" instead of failing.

Each run is its own process (at most ``workers`` at a time), which writes its folder and
is read back from it, so the report's numbers are literally those of the runs' summary.json. A run
over its time budget is ended and shown as not available, so one slow method cannot stall the report.
Workers ignore SIGINT and SIGHUP and die of SIGTERM, and of their parent's death (PR_SET_PDEATHSIG): an
interrupt (SIGINT, SIGTERM or SIGHUP) reaches the parent, which ends the processes it started.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import time
from multiprocessing.connection import wait as mp_wait
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..density import DensityLedger, Grid
from ..errors import OutputError, one_line
from ..options import PEERS, RunSpec
from ..problem import Problem
from ..io import child_signals, signals_deferred, write_json_atomic

#: The paper's horizon and its Fig. 3 snapshot steps (Section VI).
PAPER_K = 10_000
#: A run's process that the file system refused a write ends with this code, after sending the
#: OutputError's path and reason to the parent, which ends the report with it.
OUTPUT_REFUSED = 3
PAPER_SNAPSHOTS = (20, 2000, 5000, 7500, 10_000)
#: The team sizes of the paper's Fig. 4 (its Section VI team, 3, is paper_4holes.toml's agents.team).
FIG4_TEAMS = (1, 3, 5, 8)


def make_spec(schedule: str, motion: str, law: str | None, agents: int, steps: int,
              mode: str | None = None, label: str | None = None) -> RunSpec:
    """One run of the report (``label``: its legend label, default the method's)."""
    return RunSpec(schedule, motion, law if motion not in PEERS else None, mode, True, agents, steps, label=label or "")


def run_cost(spec: RunSpec) -> float:
    """Rough relative cost, to start the long runs first."""
    base = {"mpc": 100.0, "smc": 10.0, "lawnmower": 5.0}.get(spec.motion, 1.0)
    if spec.schedule == "planned" and spec.motion == "paper":
        base = 50.0   # the look-ahead simulates the rest of the run many times
    if spec.split and spec.motion == "mpc":
        base = 140.0  # one MPC per hole's group: a split team's MPC run is longer than the whole team's
    return base * spec.agents * spec.steps


@dataclass(frozen=True)
class ReportPlan:
    """What the report runs, and which of those runs each page reads."""

    steps: int                         # K
    team: int                          # N of Fig. 3 and of the comparison
    snapshots: tuple[int, ...]         # Fig. 3's k, scaled to K
    specs: tuple[RunSpec, ...]         # every distinct run
    fig4: tuple[str, ...]              # keys, in Fig. 4's legend order
    fig4_labels: tuple[str, ...]       # Fig. 4's legend labels, one per key
    compare: tuple[str, ...]           # keys, greedy first
    skipped: tuple[tuple[str, str], ...] = ()  # (label, reason) of Fig. 4 runs that cannot be made
    split: tuple[tuple[str, tuple[str, ...]], ...] = ()   # (series label, keys by team size) of split teams
    split_teams: tuple[int, ...] = ()                      # N of each key of a split series

    @property
    def by_key(self) -> dict[str, RunSpec]:
        return {s.key: s for s in self.specs}

    @property
    def fig3(self) -> str:
        return self.compare[0]

    def fig4_results(self, results: dict) -> list:
        """Fig. 4's runs, labelled as in its legend (a run shared with the comparison keeps one key)."""
        return [replace(results[k], spec=replace(results[k].spec, label=lab))
                for k, lab in zip(self.fig4, self.fig4_labels)]


def scaled_snapshots(steps: int) -> tuple[int, ...]:
    """The paper's k = 20, 2000, 5000, 7500, 10000, scaled by K/10000 (at least 1, at most K)."""
    if steps == PAPER_K:
        return PAPER_SNAPSHOTS
    return tuple(min(steps, max(1, int(round(k * steps / PAPER_K)))) for k in PAPER_SNAPSHOTS)


#: The comparison's methods, by ``RunSpec.method``. Greedy is the baseline.
METHODS = {spec.method: spec for spec in (
    RunSpec("greedy"), RunSpec("planned", mode="theorem1"), RunSpec("planned", mode="free"),
    RunSpec("greedy", "mpc"), RunSpec("planned", "mpc", mode="theorem1"), RunSpec("planned", "mpc", mode="free"),
    RunSpec(motion="smc"), RunSpec(motion="lawnmower"))}


#: The split-team series of Fig. 4 (``split``): label → (schedule, motion, mode, split). Greedy split with the
#: paper's law against Fig. 4's own whole-team greedy runs, and planned split + MPC. (Greedy split + MPC,
#: four more MPC runs, is left to ``ergoplan run``: with it ``make report`` would pass its 10 minutes.)
SPLIT_SERIES = (("greedy, whole team (paper law)", ("greedy", "paper", None, False)),
                ("greedy split (paper law)", ("greedy", "paper", None, True)),
                ("planned theorem1 split + MPC", ("planned", "mpc", "theorem1", True)))


def plan_runs(problem: Problem, steps: int | None = None, *, methods=None, split: bool = False) -> ReportPlan:
    """The report's runs on ``problem`` at horizon ``steps`` (default: the problem's run.steps).
    ``methods``: names of ``METHODS`` to compare (default: all); greedy is always first. ``split``: Fig. 4's
    team sizes also as split teams (``SPLIT_SERIES``), for ΣV against N whole vs split."""
    K = problem.run.steps if steps is None else int(steps)
    n_starts = len(problem.agents.start)
    team = problem.team_size
    specs: dict[str, RunSpec] = {}
    names = list(METHODS) if methods is None else ["greedy"] + [m for m in methods if m != "greedy"]
    unknown = [m for m in names if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown report method(s) {unknown}, expected some of {list(METHODS)}")

    def add(spec: RunSpec) -> str:
        specs.setdefault(spec.key, spec)
        return spec.key

    compare = []
    for name in names:
        compare.append(add(METHODS[name].with_team(team, K)))

    fig4, labels, skipped = [], [], []
    teams = sorted(set(FIG4_TEAMS) | {team})  # the comparison's team too, when it is not the paper's 3
    wanted = [(1, "nearest")] + [(n, "combined") for n in teams]
    for n, law in wanted:
        label = f"N = {n}, " + ("nearest" if law == "nearest" else "nearest + grad")
        if n > n_starts:
            skipped.append((label, f"{problem.source} lists only {n_starts} starts in agents.start"))
            continue
        fig4.append(add(make_spec("greedy", "paper", law, n, K, label=label)))
        labels.append(label)
    series, split_teams = [], tuple(n for n in teams if n <= n_starts)
    if split:
        for label, (schedule, motion, mode, on) in SPLIT_SERIES:
            series.append((label, tuple(add(RunSpec(schedule, motion, "combined", mode, agents=n, steps=K,
                                                    split=on, label=f"{label}, N = {n}"))
                                        for n in split_teams)))
    return ReportPlan(steps=K, team=team, snapshots=scaled_snapshots(K), specs=tuple(specs.values()),
                      fig4=tuple(fig4), fig4_labels=tuple(labels), compare=tuple(compare),
                      skipped=tuple(skipped), split=tuple(series), split_teams=split_teams if split else ())



# ---------------------------------------------------------------------------------------------
@dataclass
class RunResult:
    """What one run produced (``error`` set and the rest None when it raised)."""

    spec: RunSpec
    summary: dict | None = None
    V: np.ndarray | None = None            # (K+1,)
    positions: np.ndarray | None = None    # (K+1, N, 2)
    target: np.ndarray | None = None       # (K+1,)
    phase: np.ndarray | None = None        # (K+1,)
    agent_target: np.ndarray | None = None  # (K+1, N)
    agent_phase: np.ndarray | None = None   # (K+1, N)
    POS: np.ndarray | None = None           # (K+1,) probability of success so far (density.search)
    POS_bound: np.ndarray | None = None     # (K+1,) Stone's bound for the same swept area
    ergodic_metric: np.ndarray | None = None  # (K+1,) the spectral ergodic metric
    error: str | None = None
    elapsed: float = 0.0                   # seconds of the run's process, writing included

    @property
    def ok(self) -> bool:
        return self.error is None

    @property
    def label(self) -> str:
        return self.spec.label


def run_one(problem: Problem, spec: RunSpec, runs_dir: str | Path) -> None:
    """Run ``spec`` and write ``runs_dir/spec.key/``: summary.json and trace.npz, or error.json
    when the method raises (shown in the report as "not available: <reason>")."""
    from ..sim import run
    from ..trace import write_run

    t0 = time.perf_counter()
    folder = Path(runs_dir) / spec.key
    try:
        trace = run(problem, spec)
    except Exception as exc:
        reason = f"{type(exc).__name__}: {one_line(exc)}"
        write_json_atomic(folder / "error.json", {"key": spec.key, "error": reason,
                                                  "elapsed": time.perf_counter() - t0})
        return
    write_run(trace, folder, waypoints=False)


def load_result(spec: RunSpec, runs_dir: str | Path, elapsed: float = 0.0, exitcode: int = 0) -> RunResult:
    """Read one run back from its folder (summary.json + trace.npz, or error.json)."""
    folder = Path(runs_dir) / spec.key
    if (folder / "summary.json").exists():
        summary = json.loads((folder / "summary.json").read_text())
        with np.load(folder / "trace.npz") as z:
            arrays = {name: z[name] for name in ("V", "positions", "target", "phase", "agent_target", "agent_phase")}
            arrays.update({name: z[name] for name in ("POS", "POS_bound", "ergodic_metric") if name in z.files})
        return RunResult(spec, summary=summary, elapsed=elapsed, **arrays)
    if (folder / "error.json").exists():
        return RunResult(spec, error=json.loads((folder / "error.json").read_text())["error"], elapsed=elapsed)
    return RunResult(spec, error=f"the run's process ended (exit code {exitcode}) without writing a result",
                     elapsed=elapsed)


def _worker(problem: Problem, spec: RunSpec, runs_dir: str, parent: int, refused) -> None:
    # The parent takes SIGINT and SIGTERM and ends this process with SIGTERM, which kills it at once
    # (default action; simulate() leaves a default SIGTERM alone); it dies with the parent too.
    child_signals(parent)
    try:
        run_one(problem, spec, runs_dir)
    except KeyboardInterrupt:
        os._exit(130)
    except OutputError as exc:   # not the run's failure but the report's: the parent stops it
        refused.put((exc.path, exc.reason))
        os._exit(OUTPUT_REFUSED)


def default_budgets(steps: int) -> tuple[float, float]:
    """(seconds per run, seconds for all runs), scaled to K: 450 s and 480 s at the paper's K = 10000,
    so that ``make report`` stays under 10 minutes even when a method is slow."""
    scale = steps / PAPER_K
    return 30.0 + 420.0 * scale, 60.0 + 420.0 * scale


def is_quick(spec: RunSpec) -> bool:
    """A run of seconds: the paper's laws without a look-ahead (greedy, greedy split) and the SMC peer."""
    return spec.motion != "mpc" and not (spec.schedule == "planned" and spec.look_ahead)


def run_order(spec: RunSpec) -> tuple:
    """The long runs longest first — the planned look-ahead runs of the paper's laws (minutes each; the
    schedule pages need them), then the MPC runs by ``run_cost`` — and the quick runs (``is_quick``) last:
    a run of seconds going alone at the end leaves the other worker idle for seconds, not the minute of
    an MPC run. The budget for all runs never cuts a quick run (``run_all``), so Figs. 3-4 are there
    whatever it cuts."""
    return (2 if is_quick(spec) else int(spec.motion == "mpc"), -run_cost(spec))


def run_all(problem: Problem, specs, runs_dir: str | Path, *, workers: int | None = None,
            run_budget: float | None = None, total_budget: float | None = None,
            log=None) -> dict[str, RunResult]:
    """Run every spec in its own process, at most ``workers`` at a time (default: the cores), in
    ``run_order``; each writes its folder under ``runs_dir`` and is read back from there. A run still going
    after ``run_budget`` seconds, or a long one (not ``is_quick``) when ``total_budget`` seconds have
    passed, is ended and reported as not available; a long run not started by then is not started. On
    any exception (KeyboardInterrupt included) the processes started here are ended before it
    propagates. Returns key → RunResult."""
    specs = sorted(specs, key=run_order)
    n = max(1, min(workers or os.cpu_count() or 1, len(specs)))
    runs_dir = Path(runs_dir)
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    t_all = time.monotonic()
    queue = list(specs)
    running: dict = {}   # sentinel -> (process, spec, start time)
    results: dict[str, RunResult] = {}
    refused = ctx.SimpleQueue()   # a worker's OutputError, (path, reason)

    def finish(spec: RunSpec, result: RunResult) -> None:
        results[spec.key] = result
        if log is not None:
            what = "not available: " + result.error if result.error else \
                f"V_integral {result.summary['V_integral']:.1f}, {result.summary['wall_seconds']:.1f} s"
            log(f"  run {len(results)}/{len(specs)} {spec.key}: {what}")

    try:
        while queue or running:
            while queue and len(running) < n:
                spec = queue.pop(0)
                if total_budget is not None and time.monotonic() - t_all > total_budget and not is_quick(spec):
                    finish(spec, RunResult(spec, error=f"not started: the report's budget of "
                                                        f"{total_budget:.0f} s for all runs ran out"))
                    continue
                proc = ctx.Process(target=_worker, args=(problem, spec, str(runs_dir), os.getpid(), refused),
                                   daemon=True, name=f"ergoplan-report-{spec.key}")
                with signals_deferred():   # held in the worker until its child_signals; here until it is listed
                    proc.start()
                    running[proc.sentinel] = (proc, spec, time.monotonic())
            if not running:
                break
            ready = mp_wait(list(running), timeout=0.5)
            now = time.monotonic()
            for sentinel in list(running):
                proc, spec, t0 = running[sentinel]
                if sentinel in ready:
                    proc.join()
                    del running[sentinel]
                    if proc.exitcode == OUTPUT_REFUSED and not refused.empty():
                        raise OutputError(*refused.get())
                    finish(spec, load_result(spec, runs_dir, now - t0, proc.exitcode))
                    continue
                over_run = run_budget is not None and now - t0 > run_budget
                over_all = total_budget is not None and now - t_all > total_budget and not is_quick(spec)
                if over_run or over_all:
                    _end(proc)
                    del running[sentinel]
                    budget = (f"{run_budget:.0f} s per run" if over_run else
                              f"{total_budget:.0f} s for all runs")
                    reason = f"stopped after {now - t0:.0f} s: over the report's time budget of {budget}"
                    shutil.rmtree(runs_dir / spec.key, ignore_errors=True)  # drop its half-written files
                    write_json_atomic(runs_dir / spec.key / "error.json", {"key": spec.key, "error": reason})
                    finish(spec, RunResult(spec, error=reason, elapsed=now - t0))
    except BaseException:
        for proc, _, _ in running.values():
            _end(proc)
        raise
    return results


def _end(proc) -> None:
    """End one process this module started: terminate, then kill if it lingers."""
    if proc.is_alive():
        proc.terminate()
        proc.join(timeout=5)
        if proc.is_alive():
            proc.kill()
    proc.join()




# ---------------------------------------------------------------------------------------------
def replay(grid: Grid, positions: np.ndarray, ks, agent_phase: np.ndarray | None = None
           ) -> tuple[dict[int, np.ndarray], dict[int, float]]:
    """φ_k = ρ_k − ρ* (eq. 5) and V_k at each k in ``ks``, by depositing ``positions[0..k]`` into a
    fresh DensityLedger: the snapshot fields come from the trace's positions, not from a stored field.
    ``agent_phase`` (K+1, N): with sorties an agent on the ground (phase 3) deposits nothing."""
    ks = sorted(set(int(k) for k in ks))
    ledger = DensityLedger(grid, positions.shape[1], max_steps=ks[-1])
    deposit = trace_deposits(ledger, positions, agent_phase)
    phis, Vs = {}, {}
    want = set(ks)
    for k in range(ks[-1] + 1):
        deposit(k)
        if k in want:
            phis[k] = ledger.phi()
            Vs[k] = ledger.V
    return phis, Vs


def trace_deposits(ledger: DensityLedger, positions: np.ndarray, agent_phase: np.ndarray | None):
    """``deposit(k)``: step k of a trace into ``ledger`` as the run made it — every agent's deposit, or,
    in a run with sorties (an ``agent_phase`` of 3, on the ground, anywhere), the airborne agents' only
    (``DensityLedger.deposit_airborne``, as ``sim.mission`` does every step of such a run)."""
    from ..sim.sorties import GROUND
    if agent_phase is None or not (np.asarray(agent_phase) == GROUND).any():
        return lambda k: ledger.deposit(positions[k])
    airborne = np.asarray(agent_phase) != GROUND
    return lambda k: ledger.deposit_airborne(positions[k], airborne[k])


def downsample(field: np.ndarray, max_cells: int = 400) -> tuple[np.ndarray, int]:
    """Block-mean ``field`` (nx, ny) so that neither axis exceeds ``max_cells``; returns (field, block)."""
    block = max(1, int(np.ceil(max(field.shape) / max_cells)))
    if block == 1:
        return field, 1
    nx, ny = (field.shape[0] // block) * block, (field.shape[1] // block) * block
    f = field[:nx, :ny].reshape(nx // block, block, ny // block, block)
    return f.mean(axis=(1, 3)), block
