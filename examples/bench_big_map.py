"""Benchmark a large raster map end to end: a smooth 2000×2000 priority raster (4·10⁶ cells at
resolution 1) is loaded, its holes found and a greedy mission run, all through the command line, so that
the wall time includes start-up, loading and writing.

    .venv/bin/python examples/bench_big_map.py [--n 2000] [--steps 10000] [--zones] [--keep DIR]

The raster is examples/make_sar_map.py's map drawn at n×n cells over an n×n domain (the SAR problem
scaled by n/400); ``--zones`` adds its two no-go zones, scaled. Phases: ``ergoplan check`` and
``ergoplan run --schedule greedy``, each a fresh process; for each the wall time and the peak RSS of that
process (its own rusage, MiB), next to the memory guard's planned size (ergoplan.resources.run_bytes).

Budget from issue 16: load, find the holes and run 10,000 greedy steps within 60 s, and within the
memory guard's budget.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "examples"))

from make_sar_map import sar_map  # noqa: E402
from ergoplan.problem import load_problem  # noqa: E402
from ergoplan.resources import run_bytes  # noqa: E402

ERGOPLAN = [sys.executable, "-m", "ergoplan"]
# the SAR problem's starts and zones on its 400×400 domain (problems/sar_map.toml), scaled by n/400
STARTS = [[180.0, 175.0], [230.0, 300.0], [300.0, 250.0]]
ZONES = [[[190.0, 150.0], [215.0, 150.0], [215.0, 360.0], [190.0, 360.0]],
         [[270.0, 180.0], [380.0, 180.0], [380.0, 200.0], [300.0, 215.0]]]


def write_problem(folder: Path, n: int, steps: int, zones: bool) -> Path:
    np.save(folder / "big_map.npy", sar_map(n))
    s = n / 400.0
    scale = lambda pts: [[round(x * s, 6), round(y * s, 6)] for x, y in pts]  # noqa: E731
    nogo = "".join(f"\n[[nogo]]\npoints = {scale(z)}\n" for z in ZONES) if zones else ""
    path = folder / "big_map.toml"
    path.write_text(f"""name = "big-map-{n}"
[domain]
lower = [0.0, 0.0]
upper = [{float(n)}, {float(n)}]
resolution = 1.0
[reference]
file = "big_map.npy"
smooth = {2.0 * s}
[holes]
mass = 0.8
min_mass = 0.01
{nogo}
[agents]
start = {scale(STARTS)}
v_max = 10.0
mass_cov = [[3.0, 0.0], [0.0, 3.0]]
[greedy]
beta = 0.05
gamma = 0.3
[run]
steps = {steps}
""")
    return path


def timed(cmd: list[str]) -> tuple[float, float, int, str]:
    """Run ``cmd``; return (wall s, peak RSS MiB of that process, exit code, stderr)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    err = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    return wall, usage.ru_maxrss / 1024.0, proc.returncode, err   # ru_maxrss: KiB on Linux


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="raster and grid cells per side")
    ap.add_argument("--steps", type=int, default=10_000, help="greedy steps")
    ap.add_argument("--zones", action="store_true", help="add the SAR problem's two no-go zones, scaled")
    ap.add_argument("--keep", default=None, help="work in this folder and keep it (default: a temp folder)")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(args.keep or tmp)
        folder.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        problem_file = write_problem(folder, args.n, args.steps, args.zones)
        print(f"raster {args.n}x{args.n} ({args.n * args.n:,} cells) and problem written in "
              f"{time.perf_counter() - t0:.1f} s: {problem_file}")
        guard = run_bytes(load_problem(problem_file), args.steps, len(STARTS)) / 2**20
        out = folder / "run"
        phases = [("check", ERGOPLAN + ["check", str(problem_file)]),
                  ("run greedy", ERGOPLAN + ["run", str(problem_file), "--steps", str(args.steps),
                                             "--schedule", "greedy", "--quiet", "--out", str(out)])]
        failed = 0
        print(f"{'phase':<12} {'wall s':>8} {'peak RSS MiB':>13} {'guard MiB':>10}")
        for name, cmd in phases:
            wall, rss, code, err = timed(cmd)
            print(f"{name:<12} {wall:8.1f} {rss:13.0f} {guard:10.0f}" + (f"  exit {code}: {err.strip()}" if code else ""))
            failed |= code != 0
        if not failed:
            summary = json.loads((out / "summary.json").read_text())
            print(f"run: wall_seconds {summary['wall_seconds']:.1f} (summary.json), V_integral "
                  f"{summary['V_integral']!r}, visits {len(summary['visits'])}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
