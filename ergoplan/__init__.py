"""ergoplan — offline planning of multi-agent ergodic exploration (Kabir, Lee, Macias).

The one flow::

    problem file ─► Problem ─► Schedule (greedy Algorithm 1 | planned, OSQP)
                                   │  target hole, stay / leave
                                   ▼
                   Motion (paper laws eqs. 10–14 | CasADi MPC | SMC peer) ─► positions, |step| ≤ v_max
                                   │
                                   ▼
                   DensityLedger (the one place mass is deposited: ρ_k, φ_k, V_k, hole masses)
                                   │
                                   ▼
                   Trace ─► summary.json / trace.npz / waypoints.csv / report PDF

The package in that order: problem (+ maps) → density → schedule → motion → sim (the mission loop) →
trace → compare / ensemble / sweep / report → cli; options.RunSpec names one run, sim.run runs it.

Python use::

    import ergoplan
    problem = ergoplan.load_problem("problems/paper_4holes.toml")
    trace = ergoplan.simulate(problem, schedule="greedy", motion="paper", law="combined", agents=3)
    trace.summary()["V_integral"]
    ergoplan.run(problem, ergoplan.RunSpec("planned", "mpc", split=True, agents=5))
"""
from .density import DensityLedger, Grid
from .errors import ErgoplanError, FlagError, ProblemError, ResourceError, SolverError
from .problem import Problem, load_problem, parse_problem
from .options import RunSpec
from .sim import run, simulate
from .trace import Trace, summarize, write_run

__all__ = [
    "DensityLedger", "Grid", "Problem", "RunSpec", "Trace", "load_problem", "parse_problem", "run", "simulate",
    "summarize",
    "write_run", "ErgoplanError", "FlagError", "ProblemError", "ResourceError", "SolverError",
]
__version__ = "0.1.0"
