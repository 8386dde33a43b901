"""Parameter sweeps: many runs of the one flow, serially or on a Dask cluster.

A sweep file (TOML) names a problem, a horizon and one or more grids whose lists are crossed into runs::

    problem = "paper_4holes.toml"     # path relative to the sweep file
    steps = 10000                     # optional; default: each problem's run.steps

    [grid]                            # or several [[grid]] blocks (their runs are concatenated)
    agents = [1, 3, 5, 8]             # default: the problem's team (agents.team, else every start)
    schedule = ["greedy", "planned"]  # default ["greedy"]
    motion = ["paper", "smc"]         # default ["paper"]; also "mpc", "lawnmower"
    law = ["combined", "nearest"]     # default ["combined"]
    mode = ["theorem1", "free"]       # planned schedule only; default ["theorem1"]
    split = ["off", "on"]             # each agent its own hole schedule; default ["off"] (the whole team)
    problem = ["other.toml"]          # optional: cross problems too (overrides the top-level problem)

Every key of a grid block is optional and takes a non-empty list without repeats. A set of runs that is
not a full cross product (the paper's Fig. 4: N = 1 with two laws, N = 3, 5, 8 with one) is written as
several ``[[grid]]`` blocks; a run that two blocks both produce is kept once, where it first appears.

Meaningless combinations are collapsed, not run twice: the peers (motion "smc", "lawnmower") have no schedule and no in-hole law,
so it gives one run per (problem, agents) with schedule "none", law None and mode None, whatever the
block's schedule/law/mode lists hold; ``mode`` only applies to schedule "planned" (greedy runs carry
mode None).

Execution: ``workers=N`` starts a local Dask cluster on loopback (N single-threaded worker processes, no
dashboard); ``scheduler=ADDRESS`` connects to an existing cluster; neither runs serially in-process. The
client loads and validates every problem file and sends the Problem itself, and the workers send each
Trace back: run outputs are written by the client, so workers need ergoplan but not the files. Each run
is exactly ``ergoplan run PROBLEM --schedule … --motion … --law … --agents N --steps K [--mode …]``
(same call to ``simulate``, so the V arrays are bit-identical; only ``wall_seconds`` differs).

Outputs in DIR: ``runs/<name>/`` (summary.json, trace.npz, waypoints.csv via ``write_run``), and
``sweep.json`` = ``{"runs": [row, …], …}`` and ``sweep.csv`` (the rows' scalar columns). The run folders
are staged beside ``runs/`` and replace it (an earlier sweep's, recognised by its ``.ergoplan`` marker)
once every run has finished, then the two tables are renamed together: an interrupted or failed sweep
leaves DIR as it was. ``--out`` is checked before the first run, and a sweep whose runs cannot fit in
memory (its ``steps``, its team sizes) is refused before the first run too. A row holds the run's identity (name, problem_file, agents,
schedule, motion, law, mode, steps) and its summary fields, except the visit list (kept in the run's
own summary.json; the row has ``n_visits``). A run that fails has ``error`` (one line) and
``error_type`` in its row, no run folder, and does not stop the others.
"""
from __future__ import annotations

import csv
import io
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ProblemError, ResourceError, one_line
from .io import (check_folder_replaceable, check_writable, json_bytes, progress_bar, staged_folder,
                 write_files_atomic)
from .options import LAWS, MODES, MOTIONS, PEERS, SCHEDULES, RunSpec
from .parallel import Job, run_jobs
from .checks import Checker, clip, read_file, show, toml_document
from .problem import Problem, load_problem
from .resources import MAX_SWEEP_RUNS, check_runs

GRID_CHOICES = {"schedule": SCHEDULES[:2], "motion": MOTIONS, "law": LAWS, "mode": MODES, "split": ("off", "on")}
GRID_DEFAULTS = {"schedule": ("greedy",), "motion": ("paper",), "law": ("combined",), "mode": ("theorem1",),
                 "split": ("off",)}
#: The keys a sweep file accepts at its top and in a [grid] / [[grid]] block (any other key is an error).
SWEEP_KEYS = frozenset({"problem", "steps", "grid"})
GRID_KEYS = frozenset({"problem", "agents", *GRID_CHOICES})
#: Identity columns, first in every row.
RUN_FIELDS = ("name", "problem_file", "agents", "schedule", "motion", "law", "mode", "steps", "split")


@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: a problem file and the run's arguments."""

    problem_file: str        # as written in the sweep file (resolved against it in Sweep.problems)
    spec: RunSpec

    @property
    def name(self) -> str:
        """Folder name under DIR/runs/: ``<problem stem>-N<agents>-<schedule>[-<mode>]-<motion>[-<law>]``."""
        stem, spec = Path(self.problem_file).stem, self.spec
        if spec.motion in PEERS:
            return f"{stem}-N{spec.agents}-{spec.motion}"
        return f"{stem}-N{spec.agents}-{spec.schedule_method}-{spec.motion}-{spec.law}"

    def identity(self) -> dict:
        spec = self.spec
        return {"name": self.name, "problem_file": self.problem_file, "agents": spec.agents,
                "schedule": spec.schedule, "motion": spec.motion, "law": spec.law, "mode": spec.mode,
                "steps": spec.steps, "split": spec.split}


@dataclass(frozen=True)
class Sweep:
    """A validated sweep file: the runs in order, and the Problem of every problem file they use."""

    source: str
    runs: tuple[SweepRun, ...]
    problems: dict[str, Problem] = field(default_factory=dict)   # keyed by SweepRun.problem_file
    steps: int | None = None   # the sweep file's own ``steps`` (None: each problem's run.steps)


# ---------------------------------------------------------------------------------------------
# loading and validation
# ---------------------------------------------------------------------------------------------
def load_sweep(path: str | Path) -> Sweep:
    """Read, validate and expand a sweep file; ProblemError(sweep file, field, message) on any fault."""
    path = Path(path)
    source = str(path)
    doc = toml_document(read_file(path, "TOML sweep file"), source, "a TOML sweep with problem and [grid]")
    return sweep_from_dict(doc, source, path.parent)


def sweep_from_dict(doc: dict, source: str, base: str | Path = ".") -> Sweep:
    """Validate a sweep document and expand its grids into runs (problem paths relative to ``base``)."""
    ck = Checker(source)
    ck.known(doc, SWEEP_KEYS, "")
    base = Path(base)
    problems: dict[str, Problem] = {}

    def problem_at(value: Any, name: str) -> str:
        if not isinstance(value, str) or not value.strip():
            raise ck.fail(name, f"found {show(value)}, expected the path of a problem file (relative to the sweep file)")
        value = os.path.normpath(value)
        if value not in problems:
            resolved = base / value
            if not resolved.exists():
                raise ck.fail(name, f"found {clip(repr(value))}: no such file")
            if not resolved.is_file():
                raise ck.fail(name, f"found {clip(repr(value))}: {clip(str(resolved))!r} is not a regular file")
            problems[value] = load_problem(resolved)   # its own errors name the problem file and field
        return value

    if "problem" not in doc:
        raise ck.fail("problem", "missing, expected the path of a problem file (relative to the sweep file)")
    top_problem = problem_at(doc["problem"], "problem")
    steps = ck.integer(doc["steps"], "steps", 1) if "steps" in doc else None

    if "grid" not in doc:
        raise ck.fail("grid", "missing, expected a [grid] table or [[grid]] tables of lists to cross")
    grid = doc["grid"]
    if isinstance(grid, dict):
        blocks = [("grid", grid)]
    elif isinstance(grid, list) and grid and all(isinstance(b, dict) for b in grid):
        blocks = [(f"grid[{i}]", b) for i, b in enumerate(grid, start=1)]
    else:
        raise ck.fail("grid", f"found {show(grid)}, expected a [grid] table or [[grid]] tables of lists to cross")

    runs: dict[tuple, SweepRun] = {}
    for where, block in blocks:
        ck.known(block, GRID_KEYS, where)
        files = ([problem_at(v, f"{where}.problem[{i}]") for i, v in
                  enumerate(_list(ck, block["problem"], f"{where}.problem"), start=1)]
                 if "problem" in block else [top_problem])
        if "agents" in block:
            agents = []
            for i, v in enumerate(_list(ck, block["agents"], f"{where}.agents"), start=1):
                n = ck.integer(v, f"{where}.agents[{i}]", 1)
                for f in files:
                    if n > len(problems[f].agents.start):
                        raise ck.fail(f"{where}.agents[{i}]", f"found {n}, but {f} lists only "
                                                              f"{len(problems[f].agents.start)} starts in agents.start")
                agents.append(n)
        else:
            agents = None   # every start of each problem
        lists = {}
        for key, choices in GRID_CHOICES.items():
            if key not in block:
                lists[key] = GRID_DEFAULTS[key]
                continue
            values = _list(ck, block[key], f"{where}.{key}")
            for i, v in enumerate(values, start=1):
                if v not in choices:
                    raise ck.fail(f"{where}.{key}[{i}]", f"found {show(v)}, expected one of {', '.join(choices)}")
            lists[key] = tuple(values)
        count = len(files) * len(agents or [None]) * math.prod(len(v) for v in lists.values())
        if len(runs) + count > MAX_SWEEP_RUNS:
            raise ck.fail(where, f"expands to {len(runs) + count:,} runs (with the blocks before it), expected "
                                 f"at most {MAX_SWEEP_RUNS:,}")
        for f in files:
            problem = problems[f]
            k = problem.run.steps if steps is None else steps
            for n in (agents or [problem.team_size]):
                for run in _cross(f, n, k, lists):
                    runs.setdefault((run.problem_file, run.spec), run)
    stems: dict[str, str] = {}
    for f in problems:   # the stem names the run folders, so two files may not share one
        other = stems.setdefault(Path(f).stem, f)
        if other != f:
            raise ck.fail("grid.problem", f"found {other!r} and {f!r}, which share the name {Path(f).stem!r} "
                                          f"that names their run folders; expected problem files with distinct names")
    sweep = Sweep(source, tuple(runs.values()), problems, steps)
    check_sweep_resources(sweep, 1)
    return sweep


def check_sweep_resources(sweep: Sweep, workers: int, memory: int | None = None) -> None:
    """Refuse (ProblemError naming the sweep file's ``steps``), before the first run, a sweep whose
    own ``steps`` makes its runs too large for memory (each run alone, and ``workers`` of them at once).
    A problem file too large by itself (its grid, its run.steps, its smc.modes) is that run's fault:
    its row fails with the guard's message and the other runs go on."""
    if sweep.steps is None:
        return
    for f, problem in sweep.problems.items():
        specs = [run.spec for run in sweep.runs if run.problem_file == f]
        try:
            check_runs(problem, specs, workers, memory=memory, kept=1, what="the sweep's runs")
        except ResourceError as exc:
            text = str(exc)
            prefix = f"{problem.source}: run.steps: "
            if text.startswith(prefix):
                raise ProblemError(sweep.source, "steps", f"found {sweep.steps:,}: {text[len(prefix):]} "
                                                          f"(problem {f})") from None


def _list(ck: Checker, value: Any, name: str) -> list:
    if not isinstance(value, list) or not value:
        raise ck.fail(name, f"found {show(value)}, expected a non-empty list")
    seen = set()
    for i, v in enumerate(value, start=1):
        if isinstance(v, (dict, list)):
            raise ck.fail(f"{name}[{i}]", f"found {show(v)}, expected a single value")
        if (type(v), v) in seen:
            raise ck.fail(f"{name}[{i}]", f"found {show(v)} a second time, expected each value once")
        seen.add((type(v), v))
    return value


def _cross(problem_file: str, agents: int, steps: int, lists: dict) -> list[SweepRun]:
    """The runs of one (problem, agents) cell of a block; RunSpec collapses meaningless combinations
    (the SMC peer has no schedule, law, mode or split; greedy no mode), repeats are dropped by the caller."""
    return [SweepRun(problem_file, RunSpec(schedule, motion, law, mode, True, agents, steps,
                                           split=split == "on" and motion not in PEERS))
            for motion in lists["motion"] for schedule in lists["schedule"] for law in lists["law"]
            for mode in (lists["mode"] if schedule == "planned" else (None,)) for split in lists["split"]]


# ---------------------------------------------------------------------------------------------
# one run (executed in a worker, or in-process)
# ---------------------------------------------------------------------------------------------
def execute_run(problem: Problem, spec: RunSpec):
    """Simulate one run as ``ergoplan run`` would. Returns (Trace, None), or (None, error dict) on failure:
    the failure never propagates, so one bad run cannot stop a sweep."""
    from .sim import run   # the mission's modules (numba's kernels) in the process that runs it

    try:
        return run(problem, spec), None
    except Exception as exc:  # noqa: BLE001 - reported in the run's row
        return None, _error(exc)


def _error(exc: BaseException) -> dict:
    return {"error": one_line(exc, kind=True), "error_type": type(exc).__name__}


def _row(run: SweepRun, summary: dict | None, error: dict | None) -> dict:
    row = run.identity()
    if summary is not None:
        for key, value in summary.items():
            if key == "visits":
                row["n_visits"] = len(value)
            elif key not in row:
                row[key] = value
    if error is not None:
        row.update(error)
    return row


# ---------------------------------------------------------------------------------------------
# the sweep
# ---------------------------------------------------------------------------------------------
def run_sweep(sweep_path: str | Path, out_dir: str | Path, workers: int | None = None,
              scheduler: str | None = None, progress: bool | None = None) -> dict:
    """Run every run of the sweep file and write DIR/runs/*, DIR/sweep.json and DIR/sweep.csv.

    ``workers``: start a local Dask cluster with that many single-threaded worker processes (loopback
    only); ``scheduler``: address of an existing Dask scheduler; neither: serial, in-process.
    ``progress``: a bar counting finished runs on stderr (default: when stderr is a terminal).
    Returns the sweep.json document.
    """
    sweep = load_sweep(sweep_path)
    out_dir = Path(out_dir)
    check_sweep_out(out_dir)
    check_sweep_resources(sweep, workers or 1)
    from .trace import write_run   # once the sweep is good

    t0 = time.perf_counter()
    rows: list[dict | None] = [None] * len(sweep.runs)
    # a redraw per finished run (runs are seconds apart, so no throttling is needed)
    bar = progress_bar(len(sweep.runs), progress, unit="run", mininterval=0, miniters=1)
    jobs = [Job((sweep.problems[run.problem_file], run.spec), run.name,
                priority=run.spec.agents * run.spec.steps)   # larger teams first: a shorter tail
            for run in sweep.runs]
    try:
        # the run folders are staged beside DIR/runs and replace it only once every run has finished
        with staged_folder(out_dir / "runs") as staged:
            def done(i: int, result) -> None:
                trace, error = (None, _error(result)) if isinstance(result, BaseException) else result
                run = sweep.runs[i]
                summary = write_run(trace, staged / run.name) if trace is not None else None
                rows[i] = _row(run, summary, error)
                if bar is not None:
                    bar.update(1)

            run_jobs(execute_run, jobs, done, workers=workers, scheduler=scheduler)
            result = {"sweep": sweep.source, "workers": workers, "scheduler": scheduler,
                      "wall_seconds": time.perf_counter() - t0, "runs": rows}
            table = {"sweep.json": json_bytes(result), "sweep.csv": sweep_csv(rows)}
        write_files_atomic(out_dir, table)   # the table in both forms, renamed together
    finally:
        if bar is not None:
            bar.close()
    return result


def check_sweep_out(out_dir: str | Path) -> None:
    """``--out`` of a sweep, before any run: a folder (or nothing) whose sweep.json and sweep.csv are
    regular files or absent, and whose runs/ is absent or a folder an earlier sweep wrote."""
    check_writable(out_dir, folder=True, names=("sweep.json", "sweep.csv"))   # before Path(): Path('') is '.'
    out_dir = Path(out_dir)
    if (out_dir / "runs").exists() or (out_dir / "runs").is_symlink():
        check_folder_replaceable(out_dir / "runs")


def sweep_csv(rows: list[dict]) -> bytes:
    """The rows as CSV: every column whose values are scalars (None → empty; floats round-trip exactly)."""
    columns: list[str] = []
    for row in rows:
        for key, value in row.items():
            if key not in columns and (value is None or isinstance(value, (bool, int, float, str))):
                columns.append(key)
    nonscalar = {key for row in rows for key, value in row.items()
                 if not (value is None or isinstance(value, (bool, int, float, str)))}
    columns = [c for c in columns if c not in nonscalar]
    columns = [c for c in columns if c not in ("error", "error_type")] + [c for c in ("error", "error_type") if c in columns]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for row in rows:
        w.writerow([_cell(row.get(c)) for c in columns])
    return buf.getvalue().encode()


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)
