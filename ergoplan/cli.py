"""The ``ergoplan`` command line (DESIGN.md's contract).

Exit codes: 0 success, 2 bad input (problem file, flags, resources), 1 internal failure, 130 when
interrupted. Errors are one line on stderr, without a traceback, naming the file and the field.
"""
from __future__ import annotations

import argparse
import shlex
import sys

from .errors import ErgoplanError, FlagError


class _Parser(argparse.ArgumentParser):
    """argparse that reports bad flags as one line and exit code 2 (its own convention too)."""

    def error(self, message: str):  # noqa: D401 - argparse API
        raise FlagError(self.prog, message)


def _positive_int(flag: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise FlagError(flag, f"found {text!r}, expected an integer >= 1") from None
        if value < 1:
            raise FlagError(flag, f"found {value}, expected an integer >= 1")
        return value
    return parse


def _run_flags(p: argparse.ArgumentParser, *, schedule: bool = True) -> None:
    if schedule:
        p.add_argument("--schedule", choices=("greedy", "planned"), default="greedy",
                       help="greedy Algorithm 1 (default) or the planned schedule")
        p.add_argument("--mode", choices=("theorem1", "free"), default="theorem1",
                       help="planned schedule: enforce Theorem 1 (default) or not")
    p.add_argument("--motion", choices=("paper", "mpc", "smc"), default="paper",
                   help="paper laws (default), CasADi MPC, or the SMC peer (no schedule)")
    p.add_argument("--law", choices=("nearest", "gradient", "combined"), default="combined",
                   help="in-hole law of the paper (default combined, eqs. 13-14)")
    p.add_argument("--steps", type=_positive_int("--steps"), help="horizon K (default: the problem's run.steps)")
    p.add_argument("--agents", type=_positive_int("--agents"), help="team size N: the first N starts (default: the problem's agents.team, else all)")
    p.add_argument("--max-cells", type=_positive_int("--max-cells"), default=None,
                   help="refuse grids above this many cells (default 2e7)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ergoplan", description="Offline planning of multi-agent ergodic exploration missions.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("check", help="validate a problem file and summarise it")
    p.add_argument("problem")

    p = sub.add_parser("run", help="simulate one mission; writes summary.json, trace.npz, waypoints.csv")
    p.add_argument("problem")
    _run_flags(p)
    p.add_argument("--look-ahead", choices=("on", "off"), default="on",
                   help="planned schedule with the paper's laws: choose the order and each departure by "
                        "simulating candidates (default on; off follows the plan's dwell times, ~25x faster)")
    p.add_argument("--out", default="out", help="output folder (default ./out)")

    p = sub.add_parser("plan", help="solve the planned schedule up front; writes schedule.json")
    p.add_argument("problem")
    p.add_argument("--steps", type=_positive_int("--steps"))
    p.add_argument("--agents", type=_positive_int("--agents"))
    p.add_argument("--mode", choices=("theorem1", "free"), default="theorem1")
    p.add_argument("--out", required=True, help="schedule.json path")

    p = sub.add_parser("compare", help="planned vs greedy (and peers) on the same ledger; writes comparison.json")
    p.add_argument("problem")
    p.add_argument("--steps", type=_positive_int("--steps"))
    p.add_argument("--agents", type=_positive_int("--agents"))
    p.add_argument("--motion", choices=("paper", "mpc"), default="paper")
    p.add_argument("--law", choices=("nearest", "gradient", "combined"), default="combined")
    p.add_argument("--peers", action="store_true", help="also run the SMC peer")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--out", default="out", help="output folder (default ./out)")

    p = sub.add_parser("report", help="the paper report PDF")
    p.add_argument("problem")
    p.add_argument("--steps", type=_positive_int("--steps"))
    p.add_argument("--workers", type=_positive_int("--workers"), default=None,
                   help="parallel processes for the report's runs (default: the cores)")
    p.add_argument("--out", required=True, help="PDF path")

    p = sub.add_parser("animate", help="an animated GIF of ρ_k − ρ* and the agents")
    p.add_argument("problem")
    _run_flags(p)
    p.add_argument("--out", required=True, help="GIF path")

    p = sub.add_parser("sweep", help="a parameter sweep on Dask")
    p.add_argument("sweep")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=_positive_int("--workers"), help="start a local cluster of N workers")
    g.add_argument("--scheduler", help="address of an existing Dask scheduler")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--out", required=True, help="output folder")
    return parser


# ---------------------------------------------------------------------------------------------
def cmd_check(args) -> int:
    from .density import Grid
    from .problem import load_problem
    from .resources import check_resources

    problem = load_problem(args.problem)
    nx, ny = problem.domain.shape
    check_resources(problem, 1, 1)
    grid = Grid.from_problem(problem)
    print(f"{args.problem}: problem {problem.name!r} is valid")
    print(f"  domain   {list(problem.domain.lower)} .. {list(problem.domain.upper)}, resolution "
          f"{problem.domain.resolution:g} -> grid {nx} x {ny} = {nx * ny:,} cells")
    for i, c in enumerate(problem.components, start=1):
        print(f"  hole {i}   weight {c.weight:g}  mean {list(c.mean)}  cov {[list(r) for r in c.cov]}  "
              f"cells {len(grid.hole_cell_indices(i))}  rho* mass {grid.hole_target[i - 1]:.4f}")
    print(f"  agents   {len(problem.agents.start)} starts (team {problem.team_size}), v_max {problem.agents.v_max:g}, "
          f"mass_cov {[list(r) for r in problem.agents.mass_cov]}")
    print(f"  holes    radius {problem.holes.radius:g} (Mahalanobis); Omega_2 holds "
          f"{grid.omega2_target:.4f} of rho*; run.steps {problem.run.steps}")
    for i in grid.clipped_holes():
        print(f"  note: hole {i} crosses the domain boundary and is clipped to the grid")
    return 0


def cmd_run(args) -> int:
    from .problem import load_problem
    from .io import check_writable
    from .resources import MAX_CELLS
    from .sim import simulate
    from .trace import write_run

    problem = load_problem(args.problem)
    check_writable(args.out, folder=True)
    trace = simulate(problem, schedule=args.schedule, motion=args.motion, law=args.law, steps=args.steps,
                     agents=args.agents, progress=False if args.quiet else None,
                     schedule_options={"mode": args.mode, "rollout": args.look_ahead == "on"}
                     if args.schedule == "planned" else None,
                     max_cells=args.max_cells or MAX_CELLS)
    s = write_run(trace, args.out)
    print(f"{s['schedule']}/{s['motion']}/{s['law']}: N={s['agents']} K={s['steps']} "
          f"V_final={s['V_final']:.4f} V_integral={s['V_integral']:.1f} first_hole={s['first_hole']} "
          f"wall={s['wall_seconds']:.2f}s -> {args.out}")
    return 0


def cmd_plan(args) -> int:
    from .problem import load_problem
    from .schedule.planned import plan_command

    return plan_command(load_problem(args.problem), steps=args.steps, agents=args.agents, mode=args.mode,
                        out=args.out)


def cmd_compare(args) -> int:
    from .compare import compare_command
    from .problem import load_problem

    return compare_command(load_problem(args.problem), steps=args.steps, agents=args.agents,
                           motion=args.motion, law=args.law, peers=args.peers, out=args.out,
                           progress=False if args.quiet else None)


def cmd_report(args) -> int:
    from .report import build_report

    build_report(args.problem, args.out, steps=args.steps, workers=args.workers, command=_command_line())
    print(f"report -> {args.out}")
    return 0


def cmd_animate(args) -> int:
    from .problem import load_problem
    from .report.animate import animate_command

    return animate_command(load_problem(args.problem), out=args.out, schedule=args.schedule, mode=args.mode,
                           motion=args.motion, law=args.law, steps=args.steps, agents=args.agents,
                           progress=False if args.quiet else None)


def cmd_sweep(args) -> int:
    from .sweep import run_sweep

    result = run_sweep(args.sweep, args.out, workers=args.workers, scheduler=args.scheduler,
                       progress=False if args.quiet else None)
    failed = sum(1 for r in result["runs"] if r.get("error"))
    print(f"sweep: {len(result['runs'])} runs, {failed} failed -> {args.out}")
    return 0


COMMANDS = {"check": cmd_check, "run": cmd_run, "plan": cmd_plan, "compare": cmd_compare,
            "report": cmd_report, "animate": cmd_animate, "sweep": cmd_sweep}


def _command_line() -> str:
    return "ergoplan " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        return COMMANDS[args.command](args)
    except ErgoplanError as exc:
        print(f"ergoplan: {_one_line(exc)}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("ergoplan: interrupted; no partial output was kept", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 1
    except Exception as exc:
        if isinstance(exc.__cause__ or exc.__context__, KeyboardInterrupt):  # Ctrl-C inside a C call
            print("ergoplan: interrupted; no partial output was kept", file=sys.stderr)
            return 130
        # an internal failure: still one line, with the kind of error
        print(f"ergoplan: internal error: {type(exc).__name__}: {_one_line(exc)}", file=sys.stderr)
        return 1


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
