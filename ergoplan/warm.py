"""Compile numba's kernels once, into their on-disk cache, so that no later run pays for it.

    python -m ergoplan.warm [--problems DIR] [--if-needed]

``make install`` runs this once after installing. On a fresh clone the kernels take about 40 s to
compile on this machine's two cores. Without the warm-up, that time lands on the first run. There it
shows in the run's wall time, in the first worker processes of a report (each compiles the same kernels
side by side), and as a process that cannot take Ctrl-C until numba is done. This runs a few short
missions in this process, one per motion and schedule kind, and draws one matplotlib page (its font
cache). With ``ERGOPLAN_JIT=1`` the MPC missions also compile the team MPC's CasADi functions into their
cache (``motion.mpc.jit``: tens of seconds for the paper's team). Runs on the repository's problems
(``--problems``, default ``problems/`` beside the package). Nothing is written but the caches and, once the
warm-up is complete, its record ``warm.json`` in numba's cache folder (``stamp``: the versions, the missions,
each kernel module's mtime and size); ``--if-needed`` does nothing when that matches (the test suite's first
step, after ``make install``'s).
"""
from __future__ import annotations

import argparse
import dataclasses
import io
import json
import os
import time
from pathlib import Path

#: (problem file, simulate's arguments): every kernel family a run or report uses — the paper laws and
#: the ledger (greedy, planned with its look-ahead's compiled stretches), the MPC's cost kernels for one
#: group and for a split team's groups (25 steps: far enough for agents to reach their holes, whose best
#: step reads the cost models on discs) and with the POS objective (``"mpc"``: MPCSettings fields replaced),
#: the SMC peer, and a raster map with no-go zones. A report adds no kernel to these (tests/test_warm.py).
MISSIONS = (
    # the look-ahead's simulations in this process: forked workers would each compile the same kernels
    ("paper_4holes.toml", dict(schedule="planned", steps=300, schedule_options={"rollout_workers": 1})),
    ("paper_4holes.toml", dict(motion="mpc", steps=25)),
    ("paper_4holes.toml", dict(motion="mpc", steps=25, mpc={"objective": "pos"})),
    ("paper_4holes.toml", dict(schedule="planned", motion="mpc", split=True, steps=25)),
    ("paper_4holes.toml", dict(motion="smc", steps=3)),
    ("paper_4holes.toml", dict(split=True, steps=50)),
    ("sar_map.toml", dict(steps=50)),
    ("sar_geo/problem.toml", dict(steps=50)),      # the GeoTIFF warp's kernels
)


def warm(problems: Path, log=print) -> float:
    """Run ``MISSIONS`` on the problems in ``problems`` and draw a page; returns the seconds taken."""
    from .problem import load_problem
    from .sim import simulate

    t0 = time.perf_counter()
    for name, options in MISSIONS:
        t = time.perf_counter()
        problem, kw = load_problem(problems / name), dict(options)
        if "mpc" in kw:
            problem = dataclasses.replace(problem, mpc=dataclasses.replace(problem.mpc, **kw.pop("mpc")))
        simulate(problem, progress=False, **kw)
        log(f"warm: {name} {options}: {time.perf_counter() - t:.1f} s")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure()
    fig.text(0.5, 0.5, "ρ_k")
    fig.savefig(io.BytesIO(), format="pdf")
    plt.close(fig)
    return time.perf_counter() - t0


def stamp() -> dict:
    """What a warm-up compiled for: the Python and numba versions, the missions, and each kernel module's
    (mtime, size) — numba keys its cache on them, so a module touched, even unchanged, is compiled again."""
    import platform
    from importlib import metadata

    from . import KERNEL_SOURCES
    here = Path(__file__).resolve().parent
    stats = {name: (here / name).stat() for name in KERNEL_SOURCES}
    return {"python": platform.python_version(), "numba": metadata.version("numba"), "missions": repr(MISSIONS),
            "jit": os.environ.get("ERGOPLAN_JIT", ""),        # with it, the CasADi functions' cache too
            "sources": {name: [st.st_mtime_ns, st.st_size] for name, st in stats.items()}}


def marker() -> Path:
    """The record of the last complete warm-up, in numba's cache folder (one per kernel source hash)."""
    return Path(os.environ["NUMBA_CACHE_DIR"]) / "warm.json"


def is_warm() -> bool:
    """Whether a warm-up of these sources, missions and versions completed into this cache folder."""
    try:
        return json.loads(marker().read_text(encoding="utf-8")) == stamp()
    except (OSError, ValueError):
        return False


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ergoplan.warm", description=__doc__.splitlines()[0])
    ap.add_argument("--problems", type=Path, default=Path(__file__).resolve().parents[1] / "problems",
                    help="folder holding paper_4holes.toml and sar_map.toml (default: the repository's)")
    ap.add_argument("--if-needed", action="store_true",
                    help="do nothing if a warm-up of these kernel sources completed into this cache already")
    args = ap.parse_args(argv)
    if args.if_needed and is_warm():
        print(f"warm: the kernels' caches are warm ({marker()}): nothing to do")
        return 0
    seconds = warm(args.problems)
    from .io import write_json_atomic
    write_json_atomic(marker(), stamp())
    print(f"warm: numba's kernels compiled or loaded in {seconds:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
