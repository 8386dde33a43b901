"""What a problem looks like on its grid, as files a user or another command opens:

- ``ergoplan check PROBLEM --out DIR``: ``reference.npy`` (ρ*·dA per cell) and ``holes.npy`` (hole 1..m per
  cell, 0 none, −1 no-go), both (rows, cols) with row 0 the top edge (largest y), as rasters are read; for a
  ``[geo]`` problem also ``reference.tif`` (ρ* density on the planning grid, with the frame's CRS and
  transform) and ``areas.geojson`` (holes and zones as lon/lat polygons) to open in QGIS.
- ``problem.json`` in a run's folder: the problem as read, in the frame (the CRS, the team's starts,
  landing points, speeds, sweep widths and altitudes, the zones as planned and the holes as polygons) —
  everything ``ergoplan export`` needs, so that it reads the run folder and nothing else.
"""
from __future__ import annotations

import os
import tempfile
from typing import TYPE_CHECKING

import numpy as np

from .problem import Problem

if TYPE_CHECKING:   # the density core (numba) is imported where a grid is built: `check` reads CHECK_FILES first
    from .density import Grid

#: The files ``check --out`` writes (the geo ones only for a [geo] problem).
CHECK_FILES = ("reference.npy", "holes.npy")
GEO_CHECK_FILES = ("reference.tif", "areas.geojson")


def _as_raster(xy: np.ndarray) -> np.ndarray:
    """(nx, ny) [ix, iy] → (rows, cols) with row 0 = the top edge (largest y)."""
    return np.ascontiguousarray(np.asarray(xy).T[::-1])


def hole_labels(grid: Grid) -> np.ndarray:
    """(nx, ny) int: the hole (1..m) of each cell, 0 in none, −1 in a no-go zone (overlapping ellipses of
    a mixture: the lowest hole, as ``Grid.region_labels``)."""
    labels = grid.region_labels().reshape(grid.shape).astype(np.int64)
    if grid.zones is not None:
        labels[np.asarray(grid.zones.blocked)] = -1
    return labels


def _npy(array: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def hole_geometries(problem: Problem, grid: Grid | None = None) -> list:
    """[(hole 1..m, ρ* mass, its cells as a shapely geometry in the frame)]: a map's holes from the map
    itself, a mixture's from its grid (built when not given)."""
    from .geo.areas import mask_polygons

    lower, res = np.asarray(problem.domain.lower, dtype=float), problem.domain.resolution
    if problem.map is not None:
        return [(i, float(h.mass), mask_polygons(h.mask, lower, res))
                for i, h in enumerate(problem.map.holes.holes, start=1)]
    if grid is None:
        from .density import Grid
        grid = Grid.from_problem(problem)
    return [(i, float(grid.hole_target[i - 1]), mask_polygons(grid.hole_mask_2d(i), lower, res))
            for i in range(1, grid.n_holes + 1)]


def zone_geometries(problem: Problem) -> list:
    """[(zone 1.., buffer metres, the zone as planned as a shapely geometry in the frame)]: a zone file's
    projected and buffered polygons, a ``points`` polygon, or a raster mask's blocked cells."""
    import shapely

    from .geo.areas import mask_polygons

    out = []
    for i, z in enumerate(problem.nogo, start=1):
        if z.geometry is not None:
            geom = z.geometry
        elif z.points:
            geom = shapely.make_valid(shapely.Polygon(z.points))
        else:
            from .maps.build import build_zones
            one = build_zones([], [(i, z.path)], problem.domain.lower, problem.domain.upper, problem.domain.shape,
                              problem.source)
            geom = mask_polygons(np.asarray(one.blocked), np.asarray(problem.domain.lower, dtype=float),
                                 problem.domain.resolution)
        out.append((i, float(z.buffer), geom))
    return out


def check_files(problem: Problem, grid: Grid) -> dict[str, bytes]:
    """The bytes of every file ``check --out`` writes, by name."""
    files = {"reference.npy": _npy(_as_raster(grid.rho_star * grid.cell_area)),
             "holes.npy": _npy(_as_raster(hole_labels(grid)))}
    if problem.geo is None:
        return files
    import json

    from .geo.areas import areas_geojson, write_geotiff

    frame = problem.geo.frame
    with tempfile.TemporaryDirectory(prefix="ergoplan-check-") as tmp:
        path = os.path.join(tmp, "reference.tif")
        write_geotiff(path, grid.rho_star, tuple(grid.lower), grid.resolution, frame)
        with open(path, "rb") as fh:
            files["reference.tif"] = fh.read()
    doc = areas_geojson(hole_geometries(problem, grid), zone_geometries(problem), frame)
    files["areas.geojson"] = json.dumps(doc, indent=1).encode() + b"\n"
    return files


def _rings(geom) -> list[dict]:
    """A shapely (Multi)Polygon as [{"exterior": [[x, y], …], "interiors": [[[x, y], …], …]}] (frame metres,
    closing vertex dropped)."""
    parts = list(getattr(geom, "geoms", [geom]))
    out = []
    for p in parts:
        if p.is_empty or p.geom_type != "Polygon":
            continue
        out.append({"exterior": [[float(x), float(y)] for x, y in list(p.exterior.coords)[:-1]],
                    "interiors": [[[float(x), float(y)] for x, y in list(r.coords)[:-1]] for r in p.interiors]})
    return out


def problem_record(problem: Problem, n_agents: int, grid: Grid | None = None) -> dict:
    """problem.json of a run with the first ``n_agents`` starts (the schema in DESIGN "Flight plans"):
    every coordinate in the frame (metres with units, else grid units). The zones and holes (as polygons)
    only for a [geo] problem, whose flight plans need them; a mixture's holes need ``grid`` (built when
    not given)."""
    from .density.search import sweep_widths

    u = problem.units
    starts = problem.starts(n_agents)
    land = getattr(problem.agents, "land", None) or problem.agents.start
    geo = None
    if problem.geo is not None:
        f = problem.geo.frame
        geo = {"crs": problem.geo.crs, "crs_wkt": f.wkt(), "epsg": f.epsg, "name": f.name}
    per = lambda values: None if values is None else [float(v) for v in values[:n_agents]]   # noqa: E731
    record = {
        "name": problem.name,
        "source": problem.source,
        "geo": geo,
        "step_seconds": None if u is None else u.step_seconds,
        "domain": {"lower": list(problem.domain.lower), "upper": list(problem.domain.upper),
                   "resolution": problem.domain.resolution},
        "agents": {
            "start": [[float(x), float(y)] for x, y in starts],
            "land": [[float(x), float(y)] for x, y in list(land)[:n_agents]],
            "launch": None if problem.agents.launch is None else [list(p) for p in problem.agents.launch[:n_agents]],
            "v_max": [float(v) for v in problem.agents.v_max_of(n_agents)],
            "mass_cov": [[[float(x) for x in r] for r in c] for c in problem.agents.mass_cov_of(n_agents)],
            "speed_mps": per(None if u is None else u.speed),
            "sweep_width_m": [float(w) for w in sweep_widths(problem, n_agents)],
            "altitude_m": per(None if u is None else u.altitude),
        },
        "zones": [],
        "holes": [],
    }
    if geo is not None:
        record["zones"] = [{"zone": i, "buffer_m": b, "polygons": _rings(g)}
                           for i, b, g in zone_geometries(problem)]
        record["holes"] = [{"hole": i, "mass": m, "polygons": _rings(g)}
                           for i, m, g in hole_geometries(problem, grid)]
    return record
