"""V_k of a run folder recomputed from scratch, with each agent's own deposit kernel (a mixed team), against
the run's trace.npz: agent j deposits N(p, Σ_j) (Σ_j from problem.json's agents.mass_cov) at the cell centres
within ⌈4σ/res + ½⌉ cells of the cell holding p, of unit mass on the grid; only airborne agents (agent_phase
≠ 3) deposit; ρ_k = S_k / (the deposits made up to k). ρ* is the problem's grid, built from the problem file
problem.json names. Prints the largest |ΔV_k| per folder; exit 1 if one exceeds 1e-9.

    PYTHONPATH=. .venv/bin/python examples/replay_mixed_V.py out/run1 [out/run2 ...]
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np


def replay_V(rho_star, lower, res, positions, airborne, covs) -> np.ndarray:
    nx, ny = rho_star.shape
    dA = res * res
    xs = lower[0] + (np.arange(nx) + 0.5) * res
    ys = lower[1] + (np.arange(ny) + 0.5) * res
    kernels = []
    for c in covs:
        c = np.asarray(c, dtype=float)
        w = [int(min(math.ceil(4.0 * math.sqrt(c[a, a]) / res + 0.5), (nx, ny)[a])) for a in (0, 1)]
        kernels.append((np.linalg.inv(c), w))
    S = np.zeros((nx, ny))
    M = 0
    out = np.empty(len(positions))
    for k in range(len(positions)):
        for j, (px, py) in enumerate(positions[k]):
            if not airborne[k, j]:
                continue
            inv, (wx, wy) = kernels[j]
            cx = min(max(int(np.floor((px - lower[0]) / res)), 0), nx - 1)
            cy = min(max(int(np.floor((py - lower[1]) / res)), 0), ny - 1)
            ix = slice(max(cx - wx, 0), min(cx + wx, nx - 1) + 1)
            iy = slice(max(cy - wy, 0), min(cy + wy, ny - 1) + 1)
            dx = xs[ix][:, None] - px
            dy = ys[iy][None, :] - py
            q = inv[0, 0] * dx * dx + (inv[0, 1] + inv[1, 0]) * dx * dy + inv[1, 1] * dy * dy
            f = np.exp(-0.5 * (q - q.min()))
            S[ix, iy] += f / (f.sum() * dA)
            M += 1
        out[k] = np.abs(S / M - rho_star).sum() * dA
    return out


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
