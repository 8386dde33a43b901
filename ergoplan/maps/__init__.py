"""Real maps (ergoplan's extension): ρ* from a priority raster, its holes, and no-go zones.

The flow, all pure functions on plain arrays (world units; grid arrays indexed [ix, iy])::

    raster file ─► read_raster ─► Raster (rows, cols; row 0 = top edge)
                         │
                         ▼  resample(raster, lower, upper, (nx, ny), smooth=σ): exact area rebinning
                   ρ* (nx, ny), Σ ρ*·dA = 1
                         │  NoGo.from_points(polygons) ─► cell_mask ─► mask_density: ρ* = 0 inside
                         ▼
                   find_holes(ρ*, lower, upper, mass=0.8 | threshold=…, min_mass=0.01) ─► MapHoles
                         │
                         ▼  FreeSpace(blocked, lower, upper, nogo): shortest free paths to a hole
                   path(start, hole.mask) ─► waypoints(path, v_max, nogo): steps ≤ v_max, none crossing a zone
"""
from .holes import Hole, MapHoles, find_holes
from .nogo import (FreePath, FreeSpace, NoGo, cells_from_raster_mask, check_nogo, mask_density, string_pull,
                   validate_polygon, waypoints)
from .raster import Raster, check_aspect, read_raster, resample, validate_values

__all__ = [
    "FreePath", "FreeSpace", "Hole", "MapHoles", "NoGo", "Raster", "cells_from_raster_mask", "check_aspect",
    "check_nogo", "find_holes", "mask_density", "read_raster", "resample", "string_pull", "validate_polygon",
    "validate_values", "waypoints",
]
