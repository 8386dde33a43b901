"""Generate problems/sar_map.npy: a deterministic 200×200 search-and-rescue priority raster.

Run:  .venv/bin/python examples/make_sar_map.py

The map is a few irregular high-priority blobs (sums of anisotropic, rotated Gaussians), a ridge along a
curved line (a river bank, say) and a faint uniform background, stored as float32 in the raster
convention of ``ergoplan.maps``: row 0 is the TOP edge (largest y), column 0 the LEFT edge (smallest x).
Stretched over a 400×400 domain, one raster cell is 2×2 grid units.

From a GIS heat map to a problem file
-------------------------------------
1. Export the priority layer from the GIS (QGIS: Raster ▸ Export ▸ Save As, or the heat-map plugin's
   output) as a single-band GeoTIFF (float32, north-up) or as a greyscale / RGB PNG. No-data pixels
   should be 0 (in a PNG, transparent pixels count as 0: alpha multiplies the value).
2. A GeoTIFF read with the optional ``rasterio`` extra keeps its extent: set the problem's
   ``[domain] lower/upper`` in the raster's CRS units (e.g. UTM metres) and ``resolution`` to the cell
   size you want to plan on; the raster is placed by its bounds. Without rasterio (plain TIFF, PNG, CSV,
   NPY) the raster is stretched over the domain box, whose aspect ratio must match the raster's (1 % or
   one raster cell).
3. Reference it from the problem file (path relative to the problem file)::

       [reference]
       file = "sar_map.tif"
       smooth = 2.0          # optional Gaussian σ, world units, to merge speckle into holes

4. Draw the no-go zones (restricted airspace, terrain) as polygons in the same coordinates and list
   them as ``[[nogo]] points = [[x, y], ...]``; ``ergoplan check`` validates them.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parent.parent / "problems" / "sar_map.npy"
N = 200                                              # raster cells per side


def blob(x, y, cx, cy, sx, sy, angle_deg, weight):
    """Anisotropic Gaussian bump centred (cx, cy), std devs (sx, sy), rotated by angle (map units [0, 1])."""
    a = np.deg2rad(angle_deg)
    u = (x - cx) * np.cos(a) + (y - cy) * np.sin(a)
    v = -(x - cx) * np.sin(a) + (y - cy) * np.cos(a)
    return weight * np.exp(-0.5 * ((u / sx) ** 2 + (v / sy) ** 2))


def sar_map(n: int = N) -> np.ndarray:
    """(n, n) float32 priority raster, row 0 = top edge. Coordinates: x, y ∈ [0, 1] at cell centres."""
    c = (np.arange(n) + 0.5) / n
    x = c[None, :]                                   # column → x
    y = c[::-1, None]                                # row 0 → top → largest y
    rho = np.zeros((n, n))
    # north-west: a last-known-position cluster (two overlapping bumps, an irregular blob)
    rho += blob(x, y, 0.22, 0.75, 0.07, 0.035, 30, 1.0)
    rho += blob(x, y, 0.30, 0.68, 0.04, 0.03, -20, 0.7)
    # north-east: a long narrow valley
    rho += blob(x, y, 0.78, 0.78, 0.10, 0.025, -50, 0.8)
    # south-east: a small hot spot
    rho += blob(x, y, 0.80, 0.22, 0.035, 0.035, 0, 0.9)
    # south-west: a ridge along a curved bank y = 0.25 + 0.08·sin(2π x), from x = 0.05 to 0.5
    bank = 0.25 + 0.08 * np.sin(2 * np.pi * x)
    rho += 0.45 * np.exp(-0.5 * ((y - bank) / 0.02) ** 2) * ((x > 0.05) & (x < 0.5))
    rho += 0.02                                      # faint background: nowhere is priority-free
    return rho.astype(np.float32)


def main() -> None:
    arr = sar_map()
    OUT.parent.mkdir(parents=True, exist_ok=True)
    np.save(OUT, arr)
    print(f"wrote {OUT} ({arr.shape[0]}x{arr.shape[1]} float32, {OUT.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
