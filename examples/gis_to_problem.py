"""Turn a GIS heat map into an ergoplan problem file, then check it.

Run:  .venv/bin/python examples/gis_to_problem.py HEATMAP.(png|tif|npy|csv) OUT.toml \
          --extent XMIN YMIN XMAX YMAX [--resolution R] [--nogo MASK.png] [--starts X,Y X,Y ...]

What it does, in the order a planner would:
1. The heat map is the priority layer exported from the GIS (QGIS: Raster ▸ Export ▸ Save As; a
   heat-map plugin's output), single band or RGB; transparent / no-data pixels count as 0. It uses the
   image convention: row 0 is the TOP edge (largest y), column 0 the LEFT edge (smallest x).
2. ``--extent`` is the map's box in world units (e.g. UTM metres) and becomes ``[domain]``; the
   raster is stretched over it, so its aspect ratio must match the raster's (1 % or one raster cell).
   (A geo-referenced GeoTIFF read with ``pip install ergoplan[geo]`` carries its own extent.)
3. ``--resolution`` is the planning cell (world units): the raster is rebinned onto it by exact area
   overlap, so its mass is preserved.
4. ``--nogo`` is an optional mask raster over the same box (any value > 0 is no-go: buildings, water,
   restricted airspace) referenced as ``[[nogo]] file``; polygons drawn in the GIS can be pasted as
   ``[[nogo]] points = [[x, y], ...]`` instead.
5. ``ergoplan check OUT.toml`` prints the map's size, extent and mass, the holes found (connected
   components of {ρ* ≥ τ} holding 80 % of ρ*) and the zones, or one line naming what is wrong.

Without arguments it builds a demo: a synthetic heat map PNG with a river mask in /tmp/ergoplan_gis.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import numpy as np


def demo(folder: Path) -> list[str]:
    """A 300 × 300 heat map PNG (three hot spots) and a river mask PNG: the example's own input."""
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    r, c = np.mgrid[0:300, 0:300]
    heat = sum(np.exp(-((c - cx) ** 2 + (r - cy) ** 2) / (2 * s * s)) for cx, cy, s in
               ((70, 80, 25), (220, 60, 30), (150, 230, 35))) + 0.02
    Image.fromarray((255 * heat / heat.max()).astype(np.uint8), mode="L").save(folder / "heat.png")
    river = np.abs(c - (150 + 30 * np.sin(r / 40.0))) < 6
    river[130:150] = False                                # a bridge
    Image.fromarray((255 * river).astype(np.uint8), mode="L").save(folder / "river.png")
    return [str(folder / "heat.png"), str(folder / "demo.toml"), "--extent", "0", "0", "3000", "3000",
            "--resolution", "10", "--nogo", str(folder / "river.png"),
            "--starts", "300,1500", "2700,1500", "1500,300"]


def problem_text(heat: Path, out: Path, extent, resolution: float, nogo: Path | None, starts, v_max: float) -> str:
    rel = os.path.relpath(heat, out.parent)
    lines = [f'name = "{out.stem}"', "", "[domain]", f"lower = [{extent[0]!r}, {extent[1]!r}]",
             f"upper = [{extent[2]!r}, {extent[3]!r}]", f"resolution = {resolution!r}", "",
             "[reference]", f'file = "{rel}"', f"smooth = {2 * resolution!r}", "",
             "[holes]", "mass = 0.8", "min_mass = 0.01", ""]
    if nogo is not None:
        lines += ["[[nogo]]", f'file = "{os.path.relpath(nogo, out.parent)}"', ""]
    lines += ["[agents]", "start = [" + ", ".join(f"[{x!r}, {y!r}]" for x, y in starts) + "]",
              f"v_max = {v_max!r}", f"mass_cov = [[{3 * resolution ** 2!r}, 0.0], [0.0, {3 * resolution ** 2!r}]]",
              "", "[run]", "steps = 10000", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        argv = demo(Path("/tmp/ergoplan_gis"))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("heat", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--extent", type=float, nargs=4, required=True, metavar=("XMIN", "YMIN", "XMAX", "YMAX"))
    ap.add_argument("--resolution", type=float, default=None, help="planning cell, world units (default: extent/400)")
    ap.add_argument("--nogo", type=Path, default=None)
    ap.add_argument("--starts", nargs="+", default=None, help="x,y per agent (default: three corners)")
    ap.add_argument("--v-max", type=float, default=None, help="world units per step (default: 2.5 cells)")
    a = ap.parse_args(argv)
    x0, y0, x1, y1 = a.extent
    res = a.resolution or (x1 - x0) / 400
    starts = ([tuple(float(v) for v in s.split(",")) for s in a.starts] if a.starts else
              [(x0 + 0.05 * (x1 - x0), y0 + 0.05 * (y1 - y0)), (x1 - 0.05 * (x1 - x0), y0 + 0.05 * (y1 - y0)),
               (x0 + 0.05 * (x1 - x0), y1 - 0.05 * (y1 - y0))])
    a.out.write_text(problem_text(a.heat.resolve(), a.out.resolve(), a.extent, res, a.nogo and a.nogo.resolve(),
                                  starts, a.v_max or 2.5 * res))
    print(f"wrote {a.out}")
    exe = Path(sys.executable).with_name("ergoplan")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "ergoplan"]
    return subprocess.call(cmd + ["check", str(a.out)])


if __name__ == "__main__":
    sys.exit(main())
