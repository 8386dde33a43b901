"""The README's picture, docs/sar_geo_plan.png, from real runs: the lost-hiker search of
`problems/sar_geo/problem.toml` (three drones, 30 minutes) planned by the planned split + MPC — its tracks
over ρ* with the holes and the no-fly zones — beside V_k (the ergodic function, eq. 6) and the probability of
success of that plan, greedy Algorithm 1 and the lawnmower peer.

    .venv/bin/python examples/make_readme_figure.py [--out docs/sar_geo_plan.png]

Takes about two minutes on one core (the MPC run is most of it). Every value drawn is read from the runs'
traces; the legend's Σ V is each trace's V_integral.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import ergoplan  # noqa: E402
from ergoplan.density import Grid  # noqa: E402
from ergoplan.report import figures as F  # noqa: E402
from ergoplan.report.geo import MapFrame  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PROBLEM = ROOT / "problems" / "sar_geo" / "problem.toml"
RUNS = (  # label, simulate() arguments
    ("planned split + MPC", dict(schedule="planned", motion="mpc", split=True)),
    ("greedy (Algorithm 1)", dict(schedule="greedy", motion="paper")),
    ("lawnmower", dict(motion="lawnmower")),
)
COLOURS = ("tab:blue", "tab:orange", "tab:green")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "sar_geo_plan.png")
    args = ap.parse_args()

    problem = ergoplan.load_problem(PROBLEM)
    grid = Grid.from_problem(problem)
    frame = MapFrame.from_problem(problem, grid)
    step_s = problem.units.step_seconds
    traces = [(label, ergoplan.simulate(problem, progress=False, **kw)) for label, kw in RUNS]

    fig = plt.figure(figsize=(11.0, 4.6), dpi=110)
    ax = fig.add_axes((0.04, 0.11, 0.42, 0.80))
    x0, y0 = grid.lower
    x1, y1 = grid.upper
    ax.imshow(grid.rho_star.T, origin="lower", extent=(x0, x1, y0, y1), cmap="Blues",
              vmax=float(np.quantile(grid.rho_star, 0.995)), interpolation="nearest")
    F.hole_outlines(ax, grid, numbers=True, frame=frame)
    best = traces[0][1]
    for j in range(best.positions.shape[1]):
        xy = best.positions[:, j]
        ax.plot(xy[:, 0], xy[:, 1], "-", lw=0.6, color=F.AGENT_COLOURS[j % len(F.AGENT_COLOURS)], alpha=0.8)
        ax.plot(*xy[0], "^", color="red", ms=6, mec="k", mew=0.5)
    ax.set_title(f"{traces[0][0]}: tracks over ρ* (darker: likelier), holes dashed, no-fly zones hatched",
                 fontsize=8)
    frame.decorate(ax)

    minutes = np.arange(best.V.shape[0]) * step_s / 60.0
    ax_v = fig.add_axes((0.55, 0.11, 0.19, 0.80))
    ax_p = fig.add_axes((0.80, 0.11, 0.19, 0.80))
    for (label, trace), c in zip(traces, COLOURS):
        s = trace.summary()
        ax_v.plot(minutes, trace.V, color=c, lw=1.0, label=f"{label}: Σ V {s['V_integral']:,.0f}")
        ax_p.plot(minutes, trace.POS, color=c, lw=1.0, label=f"{label}: {s['POS_final']:.2f}")
    ax_v.set(xlabel="minutes", ylabel="V_k = ∫|ρ_k − ρ*|", ylim=(0, 2), title="the ergodic function (lower is better)")
    ax_p.set(xlabel="minutes", ylabel="probability of success", ylim=(0, 1), title="POS (higher is better)")
    for a in (ax_v, ax_p):
        a.title.set_fontsize(8)
        a.tick_params(labelsize=7)
        a.xaxis.label.set_fontsize(8)
        a.yaxis.label.set_fontsize(8)
        a.legend(fontsize=6, loc="upper right" if a is ax_v else "lower right")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
