"""Benchmark the team MPC (``--motion mpc``) on the paper scenario against the paper's combined law and a
cheap deficit-seeking motion (no solver), with the greedy and the planned schedules.

    .venv/bin/python examples/bench_mpc.py [--steps 10000] [--agents 3] [--schedules greedy,planned]
                                           [--methods paper,deficit,mpc] [--problem problems/paper_4holes.toml]
                                           [--mpc-option key=value ...] [--out bench.json]

Prints one line per run: V_integral, V_final, wall seconds, max step, and for the MPC the median and p95
solve times (ms), solves, fallbacks and builds. Timings on a shared machine vary: run it twice.
"""
from __future__ import annotations

import argparse
import ast
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ergoplan.sim import loop as simulator  # noqa: E402
from ergoplan.motion.mpc.cost import LocalModels, cost_window  # noqa: E402
from ergoplan.problem import load_problem  # noqa: E402


class DeficitSeekingMotion:
    """Comparison motion, no solver: in transit straight at v_max; in the hole each agent steps (≤ v_max)
    to the hole cell, within reach, of most negative c̃ = sign(φ_k) ∗ N(0, Σ^R) (ties: the nearest cell);
    an agent's choice raises the map for the next agent by its pair term (so two agents do not share a cell).
    """

    name = "deficit"
    stateful = False

    def __init__(self, problem, grid, n_agents: int):
        self.grid = grid
        self.v_max = float(problem.agents.v_max)
        self.mass_cov = np.array(problem.agents.mass_cov, dtype=float)
        self.models = LocalModels(grid, self.mass_cov)
        covs = np.linalg.inv(grid.hole_inv_cov)
        enclosing = grid.radius * math.sqrt(max(np.linalg.eigvalsh(c).max() for c in covs))
        half = enclosing + max(grid.window) * grid.resolution + self.v_max
        self.half_cells = (int(math.ceil(half / grid.resolution)),) * 2


    def stats(self) -> dict:
        return {}
    def step(self, ledger, positions, in_hole, target):
        g = self.grid
        x0 = np.asarray(positions, float)
        new = x0.copy()
        mean = g.means[target - 1]
        if not in_hole.any():
            d = mean - x0
            dist = np.linalg.norm(d, axis=1, keepdims=True)
            return x0 + np.minimum(self.v_max, dist) * d / np.maximum(dist, 1e-300)
        win = cost_window(ledger, target, self.half_cells, self.models)
        nwx, nwy = win.c.shape
        CX, CY = np.meshgrid(win.origin[0] + np.arange(nwx) * g.resolution,
                             win.origin[1] + np.arange(nwy) * g.resolution, indexing="ij")
        hole = g.in_hole(np.stack([CX, CY], axis=-1), target) & win.inside
        score = win.c.copy()
        n2_inv = np.linalg.inv(2.0 * self.mass_cov)
        for j in range(len(x0)):
            if not in_hole[j]:
                d = mean - x0[j]
                dist = np.linalg.norm(d)
                new[j] = x0[j] + min(self.v_max, dist) * d / max(dist, 1e-300)
                continue
            dist = np.hypot(CX - x0[j, 0], CY - x0[j, 1])
            ok = hole & (dist <= self.v_max)
            if not ok.any():
                continue
            key = np.where(ok, score + 1e-9 * dist, np.inf)
            i = np.unravel_index(np.argmin(key), key.shape)
            new[j] = (CX[i], CY[i])
            dd = np.stack([CX - CX[i], CY - CY[i]], axis=-1)
            score = score + 2.0 * np.exp(-0.5 * np.einsum("...i,ij,...j->...", dd, n2_inv, dd))
        return new


def run(problem, schedule: str, method: str, steps: int, agents: int, mpc_options: dict) -> dict:
    t0 = time.perf_counter()
    if method == "deficit":
        original = simulator.make_motion
        simulator.make_motion = lambda name, pr, grid, n, law, **o: DeficitSeekingMotion(pr, grid, n)
        try:
            trace = simulator.simulate(problem, schedule=schedule, motion="paper", steps=steps, agents=agents,
                                       progress=False)
        finally:
            simulator.make_motion = original
        trace.motion = "deficit"
    else:
        trace = simulator.simulate(problem, schedule=schedule, motion=method, steps=steps, agents=agents,
                                   progress=False, motion_options=mpc_options if method == "mpc" else None)
    s = trace.summary()
    s["bench_seconds"] = time.perf_counter() - t0
    return s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default=str(ROOT / "problems" / "paper_4holes.toml"))
    ap.add_argument("--steps", type=int, default=10000)
    ap.add_argument("--agents", type=int, default=3)
    ap.add_argument("--schedules", default="greedy,planned")
    ap.add_argument("--methods", default="paper,deficit,mpc")
    ap.add_argument("--mpc-option", action="append", default=[], metavar="KEY=VALUE",
                    help="MPCMotion option, e.g. solver=ipopt or max_iter=5")
    ap.add_argument("--out", default=None, help="write all summaries (without visits) to this JSON file")
    args = ap.parse_args(argv)
    problem = load_problem(args.problem)
    mpc_options = {}
    for item in args.mpc_option:
        key, _, value = item.partition("=")
        try:
            mpc_options[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            mpc_options[key] = value
    schedules = [s for s in args.schedules.split(",") if s]
    results = []
    for schedule in schedules:
        for method in [m for m in args.methods.split(",") if m]:
            s = run(problem, schedule, method, args.steps, args.agents, mpc_options)
            line = (f"{schedule:>8} + {method:<8} K={s['steps']} N={s['agents']}: "
                    f"V_integral {s['V_integral']:9.1f}  V_final {s['V_final']:.4f}  "
                    f"wall {s['wall_seconds']:6.1f} s  max_step {s['max_step']:.6f}")
            if method == "mpc":
                line += (f"  solve ms median {s['mpc_solve_ms_median']:.2f} p95 {s['mpc_solve_ms_p95']:.2f}"
                         f"  solves {s['mpc_solves']}  fallbacks {s['mpc_fallbacks']}  builds {s['mpc_builds']}")
            print(line, flush=True)
            results.append({k: v for k, v in s.items() if k != "visits"})
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
