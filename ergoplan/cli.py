"""The ``ergoplan`` command line (DESIGN.md's contract).

Exit codes: 0 success, 2 bad input (problem file, flags, resources), 1 internal failure, 130 when
interrupted. Errors are one line on stderr, without a traceback, naming the file and the field.
"""
from __future__ import annotations

import argparse
import gc
import math
import os
import re
import shlex
import sys
from pathlib import Path

from .errors import ErgoplanError, FlagError, one_line
from .options import LAWS, MAX_CELLS, MODES, MOTIONS, PEERS, SCHEDULES, RunSpec


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are FlagErrors: one line naming the flag, exit code 2."""

    def error(self, message: str):  # noqa: D401 - argparse API
        match = re.match(r"argument (\S+?)(?:/\S+)?: (.*)", message)
        if match:
            flag, text = match.groups()
            choice = re.match(r"invalid choice: (.*) \(choose from (.*)\)", text)
            if choice:
                text = f"found {choice.group(1)}, expected one of {choice.group(2).replace(chr(39), '')}"
            raise FlagError(flag, text)
        match = re.match(r"the following arguments are required: (.*)", message)
        if match:
            raise FlagError(match.group(1).split(", ")[0], "missing, it is required")
        raise FlagError(self.prog.split()[-1], message)


def _int_at_least(minimum: int):
    """An argparse type: an integer ≥ ``minimum``, errors in the one-line form."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"found {text!r}, expected an integer ≥ {minimum}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"found {value}, expected an integer ≥ {minimum}")
        return value
    return parse


_positive_int = _int_at_least(1)
_nonnegative_int = _int_at_least(0)

#: Worker processes a local cluster may have per core: more only compete for the cores, and each
#: holds a run's grid and ledger (``--workers 1000`` on two cores started a thousand interpreters).
WORKERS_PER_CORE = 4


def _workers(text: str) -> int:
    """--workers N: an integer from 1 to WORKERS_PER_CORE per core of this machine (at least 8)."""
    value = _positive_int(text)
    most = max(8, WORKERS_PER_CORE * (os.cpu_count() or 1))
    if value > most:
        raise argparse.ArgumentTypeError(f"found {value}, expected at most {most} on this machine's "
                                         f"{os.cpu_count() or 1} cores (a request too large: more worker "
                                         f"processes only compete for the cores)")
    return value


def _choice(choices):
    def parse(text: str) -> str:
        if text not in choices:
            raise argparse.ArgumentTypeError(f"found {text!r}, expected one of {', '.join(choices)}")
        return text
    return parse


def _add_choice(p, flag: str, choices, default: str, help: str) -> None:
    p.add_argument(flag, type=_choice(choices), default=default, metavar="|".join(choices), help=help)


def _team_flags(p) -> None:
    p.add_argument("--steps", type=_positive_int, metavar="K", help="horizon K (default: the problem's run.steps)")
    p.add_argument("--agents", type=_positive_int, metavar="N",
                   help="team size N: the first N starts (default: the problem's agents.team, else all)")


#: The run flags that apply only to some runs, with their defaults (None in the parser: given or not).
RUN_DEFAULTS = {"schedule": "greedy", "mode": "theorem1", "law": "combined", "look_ahead": "on"}


def _run_flags(p: argparse.ArgumentParser) -> None:
    _add_choice(p, "--schedule", SCHEDULES[:2], None, "greedy Algorithm 1 (default) or the planned schedule")
    _add_choice(p, "--mode", MODES, None, "planned schedule: enforce Theorem 1 (default) or not")
    _add_choice(p, "--motion", MOTIONS, "paper", "paper laws (default), CasADi MPC, or a peer with no schedule: the SMC "
                "or the lawnmower (boustrophedon strips over the holes)")
    _add_choice(p, "--law", LAWS, None, "in-hole law of the paper (default combined, eqs. 13-14)")
    _add_choice(p, "--look-ahead", ("on", "off"), None,
                "planned schedule with the paper's laws: choose the order and each departure by simulating "
                "candidates (with --split on: whether each planned move is made now or held); default on, "
                "off follows the plan")
    _split_flag(p)
    _team_flags(p)
    p.add_argument("--max-cells", type=_positive_int, default=None, metavar="C",
                   help=f"refuse grids above this many cells (default {MAX_CELLS:.0e})")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _split_flag(p) -> None:
    _add_choice(p, "--split", ("on", "off"), "off",
                "on: each agent its own hole schedule, Theorem 1 per agent; off (default): the paper's whole team")


def _spec(args) -> RunSpec:
    """The run the flags ask for. A flag given for a run it does not apply to is a FlagError, not ignored:
    the SMC peer has no schedule and no in-hole law, ``--mode`` and ``--look-ahead`` are the planned
    schedule's, and the look-ahead runs only with the paper's laws (with the MPC, ``--law`` is its
    fallback's)."""
    given = {flag for flag in RUN_DEFAULTS if getattr(args, flag) is not None}
    value = {flag: getattr(args, flag) or default for flag, default in RUN_DEFAULTS.items()}
    if args.motion in PEERS and given:
        flag = "--" + sorted(given)[0].replace("_", "-")
        peer = "the SMC peer" if args.motion == "smc" else "the lawnmower peer"
        raise FlagError(flag, f"applies only to the schedules' motions (paper | mpc): {peer} (--motion "
                              f"{args.motion}) has no schedule and no in-hole law")
    if value["schedule"] != "planned":
        for flag in ("mode", "look_ahead"):
            if flag in given:
                raise FlagError("--" + flag.replace("_", "-"), "applies only with --schedule planned")
    if args.motion == "mpc" and args.look_ahead == "on":
        raise FlagError("--look-ahead", "found 'on' with --motion mpc, expected off: the planned schedule looks "
                                        "ahead by simulating the paper's laws, and the MPC's warm starts cannot "
                                        "be cloned")
    return RunSpec(value["schedule"], args.motion, value["law"], value["mode"], value["look_ahead"] == "on",
                   args.agents, args.steps, split=args.split == "on")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = _Parser(prog="ergoplan", description="Offline planning of multi-agent ergodic exploration missions.")
    parser.add_argument("--version", action="version", version=f"ergoplan {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("check", help="validate a problem file and summarise it; with --out, write the map "
                                     "on the grid (reference.npy, holes.npy; reference.tif, areas.geojson for [geo])")
    p.add_argument("problem")
    p.add_argument("--out", metavar="DIR", help="also write reference.npy (rho*·dA per cell) and holes.npy "
                                                "(hole 1..m per cell, 0 none, -1 no-go), row 0 the top edge; for a "
                                                "[geo] problem also reference.tif and areas.geojson (QGIS)")

    p = sub.add_parser("run", help="simulate one mission; writes summary.json, trace.npz, waypoints.csv")
    p.add_argument("problem")
    _run_flags(p)
    p.add_argument("--out", default="out", help="output folder (default ./out)")

    p = sub.add_parser("plan", help="solve the planned schedule up front; writes schedule.json")
    p.add_argument("problem")
    _team_flags(p)
    _add_choice(p, "--mode", MODES, "theorem1", "enforce Theorem 1 (default) or not")
    _split_flag(p)
    p.add_argument("--out", required=True, help="schedule.json path")

    p = sub.add_parser("compare", help="planned vs greedy (and peers) on the same ledger; writes comparison.json "
                                       "(with --ensemble M: ensemble.json and ensemble.csv)")
    p.add_argument("problem")
    _team_flags(p)
    _add_choice(p, "--motion", MOTIONS[:2], None, "motion of every schedule method (default paper)")
    _add_choice(p, "--law", LAWS, "combined", "in-hole law of the paper (default combined)")
    _split_flag(p)
    p.add_argument("--peers", action="store_true", help="also run the peers: the SMC and the lawnmower")
    p.add_argument("--ensemble", type=_positive_int, metavar="M",
                   help="run every method on M start sets instead of the problem's starts: each set is the "
                        "team's N starts drawn uniformly over the domain outside every hole and no-go "
                        "zone (the problem's [ensemble] starts = \"jitter\" with radius R: its listed starts, "
                        "each moved within R), reproducibly from run.seed; writes ensemble.json and ensemble.csv and prints the "
                        "paired statistics against greedy")
    p.add_argument("--seed", type=_nonnegative_int, metavar="S", help="with --ensemble: seed of the start sets "
                                                                       "(default: the problem's run.seed)")
    p.add_argument("--methods", metavar="LIST",
                   help="with --ensemble: comma-separated methods across motions instead of --motion/--peers, "
                        "from greedy, planned-theorem1, planned-free, greedy-mpc, planned-theorem1-mpc, "
                        "planned-free-mpc, smc, lawnmower and the split teams' greedy-split, planned-theorem1-split, "
                        "planned-free-split, greedy-split-mpc, ... (the first greedy one named is the baseline)")
    _add_choice(p, "--look-ahead", ("on", "off"), None,
                "with --ensemble: the planned schedule with the paper's laws chooses each departure by "
                "simulating candidates (default on; off follows the plan, far faster)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=_workers, metavar="N",
                   help="with --ensemble: run on a local Dask cluster of N worker processes (default: serially)")
    g.add_argument("--scheduler", metavar="ADDRESS", help="with --ensemble: address of an existing Dask scheduler")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--out", default="out", help="output folder (default ./out)")

    p = sub.add_parser("report", help="the paper report PDF")
    p.add_argument("problem")
    p.add_argument("--steps", type=_positive_int, metavar="K", help="horizon K (default: the problem's run.steps)")
    p.add_argument("--workers", type=_workers, default=None, metavar="N",
                   help="parallel processes for the report's runs (default: the cores)")
    _add_choice(p, "--split", ("on", "off"), "off",
                "on: Fig. 4 also shows split teams (each agent its own hole schedule) against the whole team; "
                "off (default): the paper's whole team only")
    p.add_argument("--ensemble", type=_positive_int, metavar="M",
                   help="add the ensemble page: the comparison's methods (with --split on, greedy split "
                        "too) on M start sets drawn as by 'compare --ensemble' (box plots of the paired "
                        "ratios to greedy, the table), and each comparison claim's verdict with its interval")
    p.add_argument("--seed", type=_nonnegative_int, metavar="S",
                   help="with --ensemble: seed of the start sets (default: the problem's run.seed)")
    p.add_argument("--out", required=True, help="PDF path")

    p = sub.add_parser("animate", help="an animated GIF of ρ_k − ρ* and the agents")
    p.add_argument("problem")
    _run_flags(p)
    p.add_argument("--out", required=True, help="GIF path")

    p = sub.add_parser("export", help="flight plans of a run of a [geo] problem: per agent a QGroundControl "
                                      ".plan and a WPL 110 .waypoints, mission.geojson and mission.kml")
    p.add_argument("run_dir", metavar="RUN_DIR", help="the folder 'ergoplan run' wrote")
    p.add_argument("--tolerance", type=float, metavar="M",
                   help="metres: every planned position within this of the exported track (default: each "
                        "agent's sweep width / 4; raised x1.5 at a time where --max-items needs it)")
    p.add_argument("--max-items", type=_int_at_least(3), default=2000, metavar="N",
                   help="most mission items in one plan (default 2000)")
    _add_choice(p, "--firmware", ("px4", "ardupilot"), "px4", "the .plan's firmwareType: px4 (default, 12) or "
                                                             "ardupilot (3)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created or reused; only the files "
                                                               "export writes are replaced)")

    p = sub.add_parser("sweep", help="a parameter sweep on Dask")
    p.add_argument("sweep")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=_workers, metavar="N", help="start a local cluster of N workers")
    g.add_argument("--scheduler", help="address of an existing Dask scheduler")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--out", required=True, help="output folder")
    return parser


def _progress(args) -> bool | None:
    return False if getattr(args, "quiet", False) else None


# ---------------------------------------------------------------------------------------------
def cmd_check(args) -> int:
    from .problem import load_problem

    if args.out is not None:
        from .io import check_writable
        from .records import CHECK_FILES, GEO_CHECK_FILES
        check_writable(args.out, folder=True, names=CHECK_FILES + GEO_CHECK_FILES)
    problem = load_problem(args.problem)
    import numpy as np   # the grid's modules (numba's kernels) once the input is good

    from .density import Grid
    from .resources import check_resources

    nx, ny = problem.domain.shape
    for motion in ("paper", "smc", "mpc"):   # the guard `run` applies, with the file's run.steps and team
        check_resources(problem, problem.run.steps, problem.team_size, motion=motion)
    grid = Grid.from_problem(problem)
    written = ""
    if args.out is not None:
        from .io import write_files_atomic
        from .records import check_files
        files = check_files(problem, grid)
        write_files_atomic(args.out, files)
        written = f" -> {args.out} ({', '.join(files)})"
    print(f"{args.problem}: problem {problem.name!r} is valid{written}")
    if problem.geo is not None:
        _print_geo(problem)
    print(f"  domain   {list(problem.domain.lower)} .. {list(problem.domain.upper)}, resolution "
          f"{problem.domain.resolution:g} -> grid {nx} x {ny} = {nx * ny:,} cells "
          f"(the resolution divides the domain, so the grid covers it exactly)")
    for i, c in enumerate(problem.components, start=1):
        print(f"  hole {i}   weight {c.weight:g}  mean {list(c.mean)}  cov {[list(r) for r in c.cov]}  "
              f"cells {len(grid.hole_cell_indices(i))}  rho* mass {grid.hole_target[i - 1]:.4f}")
    if problem.map is not None:
        m, h = problem.map, problem.map.holes
        rows, cols = m.raster_shape
        what = "warped onto the grid" if problem.geo is not None and problem.geo.map_crs else "a raster of"
        print(f"  map      {problem.reference.file}: {what} {rows} rows x {cols} columns over x {m.extent[0]:g}..{m.extent[2]:g}, "
              f"y {m.extent[1]:g}..{m.extent[3]:g}, raster mass {m.raster_mass:.6g}, smooth {problem.reference.smooth:g}")
        rule = (f"threshold {problem.holes.threshold:g} x peak" if problem.holes.threshold is not None
                else f"mass {problem.holes.mass:g}")
        print(f"  holes    {len(h)} found ({rule}, tau {h.threshold:.4g}, min_mass {problem.holes.min_mass:g}, "
              f"{h.dropped} smaller dropped), holding {h.held:.4f} of rho*")
        for i, hole in enumerate(h.holes, start=1):
            print(f"  hole {i}   mass {hole.mass:.4f}  centre [{hole.centre[0]:.1f}, {hole.centre[1]:.1f}]  cells {hole.cells}")
    if grid.zones is not None:
        for i, z in enumerate(problem.nogo, start=1):
            what = (f"polygon of {len(z.points)} points" if z.points else f"raster mask {z.file}" if z.is_raster
                    else f"zone file {z.file}: {len(z.pieces)} polygons (a {z.buffer:g} m buffer)")
            print(f"  nogo {i}   {what}")
        masks = [grid.hole_mask_2d(i) for i in range(1, grid.n_holes + 1)]
        reach = grid.zones.reachable(problem.starts(), masks)
        cut = [(j, [i + 1 for i in np.flatnonzero(~row)]) for j, row in enumerate(reach, start=1) if not row.all()]
        print(f"  nogo     {int(grid.zones.blocked.sum()):,} cells blocked (rho* = 0 there); "
              + ("every hole reachable from every start" if not cut else "every hole reachable from some start"))
        for j, holes in cut:
            print(f"  note: start {j} is cut off from hole{'s' if len(holes) > 1 else ''} "
                  f"{', '.join(map(str, holes))} by the zones: that agent never visits "
                  f"{'them' if len(holes) > 1 else 'it'} (a whole team tours only the holes every agent reaches)")
    a, n = problem.agents, len(problem.agents.start)
    v_max = f"{a.v_max:g}" if a.v_maxes is None else "[" + ", ".join(f"{v:g}" for v in a.v_maxes) + "] (one per start)"
    covs = [list(r) for r in a.mass_cov] if a.mass_covs is None else \
        [[list(r) for r in c] for c in a.mass_covs]
    print(f"  agents   {n} starts (team {problem.team_size}), v_max {v_max}, "
          f"mass_cov {covs}" + (" (one per start)" if a.mass_covs is not None else ""))
    holes = f"radius {problem.holes.radius:g} (Mahalanobis)" if problem.map is None else "from the map"
    print(f"  holes    {holes}; Omega_2 holds "
          f"{grid.omega2_target:.4f} of rho*; run.steps {problem.run.steps}")
    for i in grid.clipped_holes():
        print(f"  note: hole {i} crosses the domain boundary and is clipped to the grid")
    return 0


def _print_geo(problem) -> None:
    """check's lines for a [geo] problem: the frame, the map's own CRS, the launches and zone files."""
    g = problem.geo
    print(f"  frame    {g.frame.name}" + (f" (EPSG:{g.frame.epsg})" if g.frame.epsg else "")
          + f", from geo.crs = {g.crs!r}; lengths in metres")
    if g.map_crs is not None:
        rows, cols = g.map_shape
        print(f"  geotiff  {problem.reference.file}: {rows} x {cols} pixels in {g.map_crs}, warped into the frame "
              f"conserving mass (values = {problem.reference.values})")
    if problem.agents.launch is not None:
        for j, ((lon, lat), (x, y)) in enumerate(zip(problem.agents.launch, problem.agents.start), start=1):
            print(f"  launch {j} lon {lon:.6f} lat {lat:.6f} -> x {x:.1f} y {y:.1f}")
    for i, count in g.ignored:
        print(f"  nogo {i}   {problem.nogo[i - 1].file}: {count} geometries that are not polygons ignored")
    u = problem.units
    if u is not None:
        print(f"  units    step {u.step_seconds:g} s, horizon {problem.run.steps} steps = "
              f"{u.minutes(problem.run.steps):g} min" + (f", speed {_per_start(u.speed)} m/s" if u.speed else "")
              + (f", sweep width {_per_start(u.sweep_width)} m" if u.sweep_width else ""))


def _per_start(values) -> str:
    """One value, or the list of a mixed team's (one per start)."""
    return f"{values[0]:g}" if len(set(values)) == 1 else "[" + ", ".join(f"{v:g}" for v in values) + "]"


def cmd_export(args) -> int:
    from .export import check_export_args, export_run
    from .io import check_writable

    check_export_args(args.run_dir, args.tolerance, args.max_items, args.firmware)
    check_writable(args.out, folder=True)
    doc = export_run(args.run_dir, args.out, tolerance=args.tolerance, max_items=args.max_items,
                     firmware=args.firmware)
    files = doc["files"]
    print(f"export: {len(files)} plans of {len({f['agent'] for f in files})} agents "
          f"({args.firmware}), items {min(f['items'] for f in files)}..{max(f['items'] for f in files)}, "
          f"tolerance {min(f['tolerance_m'] for f in files):g}..{max(f['tolerance_m'] for f in files):g} m "
          f"-> {args.out}")
    return 0


def cmd_run(args) -> int:
    from .io import check_writable
    from .problem import load_problem

    problem = load_problem(args.problem, max_cells=args.max_cells or MAX_CELLS)
    spec = _spec(args)
    check_writable(args.out, folder=True, names=("summary.json", "trace.npz", "waypoints.csv", "problem.json"))
    from .records import problem_record    # the mission's modules (numba's kernels) once the input is good
    from .sim import run
    from .trace import write_run

    trace = run(problem, spec, progress=_progress(args), max_cells=args.max_cells or MAX_CELLS)
    s = write_run(trace, args.out, problem=problem_record(problem, trace.agents))
    if str(s.get("mpc_jit") or "").startswith("interpreted:") and "requested" in s["mpc_jit"]:
        # once: the compiled MPC was asked for (ERGOPLAN_JIT=1) and could not be had
        print(f"ergoplan: note: the MPC's CasADi functions were {s['mpc_jit']}", file=sys.stderr)
    print(f"{spec.label}, law {s['law'] or '-'}: N={s['agents']} K={s['steps']} "
          f"V_final={s['V_final']:.4f} V_integral={s['V_integral']:.1f} first_hole={s['first_hole']} "
          f"wall={s['wall_seconds']:.2f}s -> {args.out}")
    return 0


def cmd_plan(args) -> int:
    from .io import check_writable, write_json_atomic
    from .problem import load_problem

    problem = load_problem(args.problem)
    check_writable(args.out, folder=False)
    if args.split == "on":
        return _plan_split(args, problem)
    from .schedule.plan import solve_plan
    from .sim.sorties import make_state
    result = solve_plan(problem, args.steps, args.agents, args.mode,
                        sortie_state=lambda grid, n, K: make_state(problem, grid, n, K, split=False))
    if not result.feasible:   # nothing written
        where = f"--steps {args.steps}" if args.steps is not None else f"{problem.source}: run.steps"
        print(f"ergoplan: {where}: {result.message} (problem {problem.source}, N={result.agents})",
              file=sys.stderr)
        return 2
    write_json_atomic(args.out, result.to_json())
    s = result.solver
    print(f"plan/{args.mode}: N={result.agents} K={result.steps} order={'-'.join(map(str, result.order))} "
          f"visits={len(result.visits)} predicted V_integral={result.predicted_V_integral:.1f} "
          f"solver={s['name']} {s['status']} in {s['solve_seconds']:.2f}s -> {args.out}")
    return 0


def _plan_split(args, problem) -> int:
    """``plan --split on``: the per-agent plan of the planned split, decided on the region-mass model."""
    from .density import Grid
    from .io import write_json_atomic
    from .resources import check_resources, resolve_agents, resolve_steps
    from .schedule.split import solve_split_plan

    K, N = resolve_steps(problem, args.steps), resolve_agents(problem, args.agents)
    check_resources(problem, K, N)
    plan = solve_split_plan(problem, Grid.from_problem(problem), N, K, args.mode)
    write_json_atomic(args.out, {"problem": problem.name, **plan})
    per_agent = [sum(v["agent"] == j for v in plan["visits"]) for j in range(N)]
    print(f"plan/{args.mode}/split: N={N} K={K} first holes {plan['first_holes']} visits per agent {per_agent} "
          f"predicted V_integral={plan['predicted_V_integral']:.1f} solver=osqp ({plan['solver']['solves']} solves) "
          f"-> {args.out}")
    return 0


def cmd_compare(args) -> int:
    from .io import check_writable, write_json_atomic
    from .problem import load_problem

    problem = load_problem(args.problem)
    out = Path(args.out)
    if args.ensemble is not None:
        return _compare_ensemble(args, problem, out)
    for flag in ("seed", "methods", "look_ahead", "workers", "scheduler"):
        if getattr(args, flag) is not None:
            raise FlagError("--" + flag.replace("_", "-"), "applies only with --ensemble M")
    check_writable(args.out, folder=True)   # the string given: Path('') would be '.'
    from .compare import compare, format_table
    from .trace import write_run

    comparison = compare(problem, args.steps, args.agents, motion=args.motion or "paper", law=args.law, peers=args.peers,
                         split=args.split == "on", progress=_progress(args),
                         on_trace=lambda method, trace: write_run(trace, out / method))
    write_json_atomic(out / "comparison.json", comparison)
    print(format_table(comparison))
    planned = next(m for m in comparison["methods"] if m["method"].startswith("planned-theorem1"))
    if planned["ratio_to_greedy"] is not None and math.isfinite(planned["ratio_to_greedy"]):
        print(f"planned (theorem1) / greedy V_integral = {planned['ratio_to_greedy']:.3f} -> "
              f"{out / 'comparison.json'}")
    return 0


def _compare_ensemble(args, problem, out: Path) -> int:
    """``compare --ensemble M``: every method on M start sets; ensemble.json, ensemble.csv, the table."""
    from .compare import (ENSEMBLE_FILES, check_ensemble_runs, draw_ensemble, ensemble_files, ensemble_specs,
                          run_ensemble)
    from .ensemble import format_ensemble_table
    from .io import check_writable, write_files_atomic

    if args.methods is not None:
        for flag, given in (("--motion", args.motion is not None), ("--peers", args.peers)):
            if given:
                raise FlagError(flag, "cannot be combined with --methods (name the methods there)")
        methods = [m.strip() for m in args.methods.split(",")]
    else:
        methods = None
    specs = ensemble_specs(methods, motion=args.motion or "paper", law=args.law, peers=args.peers,
                           look_ahead=args.look_ahead != "off", split=args.split == "on")
    check_writable(args.out, folder=True, names=ENSEMBLE_FILES)
    check_ensemble_runs(args.ensemble, len(specs))
    seed = problem.run.seed if args.seed is None else args.seed
    start_sets = draw_ensemble(problem, args.ensemble, seed, args.agents)
    doc, rows = run_ensemble(problem, specs, start_sets, steps=args.steps, seed=seed, workers=args.workers,
                             scheduler=args.scheduler, progress=_progress(args))
    write_files_atomic(out, ensemble_files(doc, rows))
    print(f"{problem.name}: ensemble of {doc['count']} start sets ({doc['starts']}, seed {seed}), "
          f"N={doc['agents']} K={doc['steps']}, {len(rows)} runs in {doc['wall_seconds']:.1f} s")
    print(format_ensemble_table(doc["summary"]))
    print(f"-> {out / 'ensemble.json'}, {out / 'ensemble.csv'}")
    return 0


def cmd_report(args) -> int:
    from .io import check_report_out

    check_report_out(args.out)
    if args.seed is not None and args.ensemble is None:
        raise FlagError("--seed", "applies only with --ensemble M")
    from .report import build_report   # matplotlib and the mission's modules once the flags are good

    build_report(args.problem, args.out, steps=args.steps, workers=args.workers, command=_command_line(),
                 ensemble=args.ensemble, seed=args.seed, split=args.split == "on",
                 log=_stderr_line if sys.stderr.isatty() else None)
    print(f"report -> {args.out}")
    return 0


def _stderr_line(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def cmd_animate(args) -> int:
    from .io import check_file_out
    from .problem import load_problem

    spec = _spec(args)
    problem = load_problem(args.problem, max_cells=args.max_cells or MAX_CELLS)
    check_file_out(args.out, ".gif")
    from .report.animate import animate   # matplotlib and the mission's modules once the input is good

    gif, trace = animate(problem, spec, args.out, progress=_progress(args), max_cells=args.max_cells or MAX_CELLS)
    print(f"animate: {gif.frames} frames, one every {gif.stride} steps, of {spec.label}, law "
          f"{trace.law or '-'} N={trace.agents} K={trace.steps} -> {gif.path} ({gif.bytes / 1e6:.2f} MB)")
    return 0


def cmd_sweep(args) -> int:
    from .sweep import check_sweep_out, run_sweep

    check_sweep_out(args.out)
    result = run_sweep(args.sweep, args.out, workers=args.workers, scheduler=args.scheduler,
                       progress=_progress(args))
    failed = sum(1 for r in result["runs"] if r.get("error"))
    print(f"sweep: {len(result['runs'])} runs, {failed} failed -> {args.out}")
    return 0


COMMANDS = {"check": cmd_check, "run": cmd_run, "plan": cmd_plan, "compare": cmd_compare,
            "report": cmd_report, "animate": cmd_animate, "sweep": cmd_sweep, "export": cmd_export}


def _command_line() -> str:
    return "ergoplan " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def main(argv: list[str] | None = None, final: bool = False) -> int:
    """Run one command. Every file it writes goes through ``io``'s output log, so a failure or an
    interrupt (SIGINT, SIGTERM or SIGHUP: exit 130) takes back what this invocation wrote. ``final``: this is the
    process's last act (``console``), and a signal after the command ends is ignored
    (``io.interrupt_policy``)."""
    from .io import guarded_stdout, interrupt_policy, interrupted, output_transaction

    args = None
    try:
        with interrupt_policy(final), output_transaction(), guarded_stdout():
            # numpy and the rest are imported from here on, under the policy: a Ctrl-C during them is exit 130
            from .resources import map_large_allocations
            map_large_allocations()   # a grid's arrays: returned when freed, resident only where written
            args, unknown = build_parser().parse_known_args(argv)
            if unknown:
                raise FlagError(_clip(unknown[0]), f"unknown for 'ergoplan {args.command}' "
                                                   f"(see ergoplan {args.command} --help)")
            code = COMMANDS[args.command](args)
            if interrupted():   # a signal the policy took that a library swallowed on the way: still an interrupt
                raise KeyboardInterrupt
            return code
    except KeyboardInterrupt:
        return _interrupted()
    except ErgoplanError as exc:
        if interrupted():
            return _interrupted()
        print(f"ergoplan: {one_line(_steps_named(args, exc))}", file=sys.stderr)
        return exc.exit_code
    except BrokenPipeError:
        return 1
    except Exception as exc:
        # Ctrl-C inside a C call, or a library's own error type on the way out of an interrupt
        if interrupted() or isinstance(exc.__cause__ or exc.__context__, KeyboardInterrupt):
            return _interrupted()
        # an internal failure: still one line, with the kind of error
        print(f"ergoplan: internal error: {type(exc).__name__}: {one_line(exc)}", file=sys.stderr)
        return 1


def console() -> int:
    """The ``ergoplan`` executable and ``python -m ergoplan``: ``main`` as the process's last act.

    Its BLAS (numpy's and CasADi's OpenBLAS) runs in the calling thread only, unless
    OPENBLAS_NUM_THREADS is set. While a solve holds SIGINT (``io.sigint_held``), a BLAS worker thread
    that does not hold it could take a Ctrl-C into OSQP's own handler, and in CasADi's sqpmethod the
    solve would then fail over to Ipopt with the Ctrl-C lost. The matrices here are small, and Dask's
    workers already run with one BLAS thread.

    Once ``main`` has returned (its files written and closed), every object is frozen out of the cyclic
    garbage collector (``gc.freeze``): the interpreter's exit then skips a full collection over the
    hundreds of thousands of objects numba, CasADi and scipy made at import, 0.2–0.3 s of each process
    (docs/results.md, session 38). Objects are still freed by their reference counts; only cycles are
    left to the process's end."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # read when numpy or CasADi loads OpenBLAS: not yet
    code = main(final=True)
    gc.freeze()
    return code


def _steps_named(args, exc: Exception) -> Exception:
    """A run too large for memory because of ``--steps``: the guard names the problem file's run.steps,
    the horizon it checks; the user gave the flag, so the message names the flag."""
    from .errors import ResourceError

    steps = getattr(args, "steps", None)
    if steps is None or not isinstance(exc, ResourceError) or exc.field != "run.steps":
        return exc
    return ResourceError(f"--steps (the horizon, run.steps in the file): found {steps:,}: {exc.detail}")


def _interrupted() -> int:
    print("ergoplan: interrupted; no partial output was kept", file=sys.stderr)
    return 130


def _clip(text: str, width: int = 60) -> str:
    return text if len(text) <= width else text[:width - 1] + "…"


if __name__ == "__main__":  # pragma: no cover
    sys.exit(console())
