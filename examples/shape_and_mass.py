"""V_k of finished runs split into the region-mass mismatch and the shape error, from their traces alone.

    .venv/bin/python examples/shape_and_mass.py PROBLEM.toml RUN_DIR [RUN_DIR ...] [--at 500,10000]

Each RUN_DIR is an ``ergoplan run --out`` folder of PROBLEM; its trace's positions are replayed through a
fresh ledger. At each step k of ``--at`` (default: the last) it prints V_k, the mass part
``DensityLedger.region_bound()`` — Σ over Ω₁ and each (disjointly labelled) hole of |∫ρ_k − ∫ρ*|, what a
schedule's allocation of time moves — and the shape part V_k − mass part, the error within the regions
that the in-hole motion leaves, also per region (Ω₁ first, then the holes). The README's split-team
section reads these for whole against split runs.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ergoplan.density.grid import Grid  # noqa: E402
from ergoplan.density.ledger import DensityLedger  # noqa: E402
from ergoplan.problem import load_problem  # noqa: E402


def shape_and_mass(grid: Grid, positions: np.ndarray, ks) -> list[dict]:
    """At each k of ``ks``: V_k, the mass part (the sum is ``DensityLedger.region_bound()``) and the shape
    part, in total and per region (Ω₁ first), of the run whose positions (K+1, N, 2) are given."""
    ks = sorted(set(int(k) for k in ks))
    wanted = set(ks)
    ledger = DensityLedger(grid, positions.shape[1], max_steps=len(positions) - 1)
    labels, m = grid.region_labels(), grid.n_holes + 1
    rows = []
    for k, pos in enumerate(positions[: ks[-1] + 1]):
        ledger.deposit(pos)
        if k in wanted:
            phi = ledger.phi().ravel() * grid.cell_area
            mass = np.abs(np.bincount(labels, phi, m))          # |∫_r ρ_k − ∫_r ρ*| per region
            shape = np.bincount(labels, np.abs(phi), m) - mass
            rows.append({"k": k, "V": ledger.V, "mass": float(mass.sum()), "shape": float(shape.sum()),
                         "mass_by_region": mass, "shape_by_region": shape})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("problem")
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--at", default=None, help="comma-separated steps k (default: the last step)")
    args = ap.parse_args()
    grid = Grid.from_problem(load_problem(args.problem))
    for run in args.runs:
        with np.load(Path(run) / "trace.npz") as z:
            positions = z["positions"]
        ks = [len(positions) - 1] if args.at is None else [int(k) for k in args.at.split(",")]
        for row in shape_and_mass(grid, positions, ks):
            print(f"{run}  k = {row['k']}:  V {row['V']:.3f} = mass {row['mass']:.3f} + shape {row['shape']:.3f}"
                  f"  (shape by region {np.round(row['shape_by_region'], 3).tolist()})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
