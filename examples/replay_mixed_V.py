"""V_k of a run folder recomputed from scratch, with each agent's own deposit kernel (a mixed team), against
the run's trace.npz: agent j deposits N(p, Σ_j) (Σ_j from problem.json's agents.mass_cov) at the cell centres
within ⌈4σ/res + ½⌉ cells of the cell holding p, of unit mass on the grid; only airborne agents (agent_phase
≠ 3) deposit; ρ_k = S_k / (the deposits made up to k). ρ* is the problem's grid, built from the problem file
problem.json names. Prints the largest |ΔV_k| per folder; exit 1 if one exceeds 1e-9.

    PYTHONPATH=. .venv/bin/python examples/replay_mixed_V.py out/run1 [out/run2 ...]

The recomputation is the test suite's own oracle (``tests/test_mixed_team.py replay_V``), written from the
discretisation alone (numpy, no ergoplan code).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from test_mixed_team import replay_V  # noqa: E402  (the suite's independent oracle)


def main(folders) -> int:
    from ergoplan.density import Grid
    from ergoplan.problem import load_problem

    worst_all = 0.0
    grids = {}
    for folder in map(Path, folders):
        record = json.loads((folder / "problem.json").read_text())
        if record["source"] not in grids:
            grids[record["source"]] = Grid.from_problem(load_problem(record["source"]))
        g = grids[record["source"]]
        tr = np.load(folder / "trace.npz")
        V = replay_V(g.rho_star, g.lower, g.resolution, tr["positions"], tr["agent_phase"] != 3,
                     record["agents"]["mass_cov"])
        worst = float(np.abs(V - tr["V"]).max())
        steps = np.linalg.norm(np.diff(tr["positions"], axis=0), axis=2).max(axis=0)
        print(f"{folder}: max |V_k - replay| = {worst:.3g}; largest step per agent {np.round(steps, 6).tolist()} "
              f"(v_max {record['agents']['v_max']})")
        worst_all = max(worst_all, worst)
    return 0 if worst_all <= 1e-9 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
