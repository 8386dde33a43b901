"""Every sortie of a run recomputed from its trace.npz, against the problem's endurance − reserve.

    python examples/check_sorties.py PROBLEM.toml RUN_DIR [RUN_DIR ...]

A sortie is a maximal run of steps in which the agent is not on the ground (agent_phase ≠ 3): its
deposits, from its takeoff to the step before it lands, so its airborne time is the run's length times
run.step_seconds. The budget is ⌊(endurance − reserve)·60 / step_seconds⌋ steps per agent, computed here
from the problem's values (not the simulator's). Prints per run the sorties per agent, the longest
sortie and the least reserve left (minutes), Σ V and V_K; exits 1 if a sortie is over its budget.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from ergoplan.problem import load_problem


def sorties_of(phase: np.ndarray) -> list[tuple[int, int]]:
    """(takeoff, land) of each run of steps not on the ground in one agent's phases (land: K+1 if never)."""
    air = np.concatenate([[0], (phase != 3).astype(np.int8), [0]])
    edges = np.diff(air)
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    s = load_problem(argv[0]).sorties
    if s is None:
        print(f"{argv[0]}: agents.endurance is not set: no sorties to check", file=sys.stderr)
        return 2
    step = float(s.step_seconds)
    over = False
    for run in argv[1:]:
        phase = np.load(Path(run) / "trace.npz")["agent_phase"]
        summary = json.loads((Path(run) / "summary.json").read_text())
        counts, longest, least = [], 0.0, math.inf
        for j in range(phase.shape[1]):
            budget = math.floor((float(s.endurance[j]) - float(s.reserve[j])) * 60.0 / step + 1e-9)
            flights = sorties_of(phase[:, j])
            counts.append(len(flights))
            for t0, t1 in flights:
                minutes = (t1 - t0) * step / 60.0
                longest = max(longest, minutes)
                least = min(least, float(s.endurance[j]) - minutes)
                over |= (t1 - t0) > budget
        print(f"{run}: sorties per agent {counts}, longest {longest:.2f} min, least reserve {least:.2f} min, "
              f"V_integral {summary['V_integral']:.1f}, V_final {summary['V_final']:.3f}"
              + ("" if not over else "  OVER BUDGET"))
    return 1 if over else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
