"""Wall time of a sweep, serial vs a local Dask cluster, and its V table (default: the paper's Fig. 4).

    .venv/bin/python examples/bench_sweep.py [--sweep problems/paper_fig4.sweep.toml] [--workers 2]
                                              [--repeat 2] [--out /tmp/bench_sweep]

Each repetition runs the whole sweep serially (in-process) and then on ``--workers`` worker processes
(cluster start-up included), checks that every run's V array is bit-identical between the two, and
prints both wall times; then the table of V_final and V_integral (Σ_{k=0..K} V_k) per run.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from ergoplan.sweep import run_sweep

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweep", default=str(ROOT / "problems" / "paper_fig4.sweep.toml"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--out", default="/tmp/bench_sweep")
    args = ap.parse_args()
    out = Path(args.out)

    timings = []
    for rep in range(1, args.repeat + 1):
        t = time.perf_counter()
        serial = run_sweep(args.sweep, out / f"serial{rep}", progress=False)
        t_serial = time.perf_counter() - t
        t = time.perf_counter()
        dask = run_sweep(args.sweep, out / f"workers{rep}", workers=args.workers, progress=False)
        t_dask = time.perf_counter() - t
        same = all(_V(out / f"serial{rep}", a) == _V(out / f"workers{rep}", b)
                   for a, b in zip(serial["runs"], dask["runs"]))
        timings.append((t_serial, t_dask))
        runs_s = sum(r.get("wall_seconds", 0.0) for r in serial["runs"])
        runs_d = sum(r.get("wall_seconds", 0.0) for r in dask["runs"])
        print(f"repeat {rep}: serial {t_serial:6.1f} s   {args.workers} workers {t_dask:6.1f} s   "
              f"(speed-up {t_serial / t_dask:.2f}x)   V bit-identical: {same}   "
              f"[sum of run walls {runs_s:.1f} s / {runs_d:.1f} s; load average {os.getloadavg()[0]:.1f} "
              f"on {os.cpu_count()} cores]")
        if not same:
            print("MISMATCH between serial and distributed runs", file=sys.stderr)
            return 1

    print()
    print(f"{'run':<48} {'N':>2} {'schedule':<9} {'motion':<6} {'law':<9} {'V_final':>8} {'V_integral':>11}")
    for row in serial["runs"]:
        head = (f"{row['name']:<48} {row['agents']:>2} {row['schedule']:<9} {row['motion']:<6} "
                f"{str(row['law'] or '-'):<9}")
        if "error" in row:
            print(f"{head} error: {row['error'][:70]}")
        else:
            print(f"{head} {row['V_final']:8.4f} {row['V_integral']:11.1f}")
    return 0


def _V(folder: Path, row: dict):
    if "error" in row:
        return ("error", row["error"])
    return np.load(folder / "runs" / row["name"] / "trace.npz")["V"].tobytes()


if __name__ == "__main__":  # the guard lets Dask's worker processes import this file
    sys.exit(main())
