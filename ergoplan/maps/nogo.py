"""No-go zones: polygons no step may end inside or cross, their cell masks, and shortest free paths.

A zone is a simple polygon in world coordinates, taken as a CLOSED set: a segment that touches its
boundary is blocked, so every position the motions produce (``clip_step``, ``waypoints``) is strictly
outside. A grid cell is blocked when its centre lies inside a zone (even-odd rule, half-open on the
boundary), so ρ* = 0 there.

The predicates are shapely's (GEOS, exact orientation tests): validity (``is_valid_reason``), point in
zone (``intersects_xy``: the closed zone) and segment meets zone (``intersects`` on prepared polygons).
Hand-written, because shapely has no equivalent with the same answers: the cell mask's half-open rule
(``_even_odd``: a centre on an edge shared by two zones belongs to exactly one; shapely's point tests are
open or closed), a repeated consecutive vertex (shapely drops it silently), the area floor, and the first
contact of a step with a zone (``_first_contact``, the clip's parameter t along the step).

Transit follows the shortest free path (DESIGN.md): ``FreeSpace`` is an 8-connected graph over the
free cells (edge cost = Euclidean length, grid units), built once; a graph edge exists only if the
segment between the two cell centres is free of every polygon (exact test), so the polyline it returns
is free too. ``waypoints`` string-pulls that polyline against the exact polygons (an 8-grid path is up
to 8 % longer than the straight line) and cuts it into steps of at most v_max; their count is
Theorem 1's h.
"""
from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import shapely

if TYPE_CHECKING:   # annotations only: scipy.sparse is imported where a graph is built
    from scipy import sparse

from ..errors import ProblemError
from ..options import SHAVES_BEFORE_DOUBLING

#: Largest free-space graph built at full resolution (nodes); larger grids are coarsened (see FreeSpace).
MAX_GRAPH_NODES = 1 << 20
#: Largest |coordinate| of a zone's vertex (grid units): the geometry's products of coordinates stay finite.
MAX_COORDINATE = 1e12
_CHUNK = 1 << 20                                     # segment × edge pairs per vectorised block
#: Most segments ``NoGo.segments_blocked`` hands to shapely at once (beyond, the vectorised edge test).
SHAPELY_SEGMENTS = 512


# ---------------------------------------------------------------------------------------------
# validation
# ---------------------------------------------------------------------------------------------
def _cross(ax, ay, bx, by):
    return ax * by - ay * bx


def _orient(ax, ay, bx, by, cx, cy):
    """Sign-carrying orientation of c relative to the line a→b (twice the signed triangle area)."""
    return (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)


def _on_segment(ax, ay, bx, by, px, py):
    """p within the bounding box of a–b (used where p is collinear with a–b)."""
    return ((np.minimum(ax, bx) <= px) & (px <= np.maximum(ax, bx))
            & (np.minimum(ay, by) <= py) & (py <= np.maximum(ay, by)))


def segments_intersect(p0, p1, a, b) -> np.ndarray:
    """Closed segment intersection, broadcast: does p0–p1 meet a–b (crossing, touching or overlapping)?"""
    p0, p1, a, b = (np.asarray(v, dtype=float) for v in (p0, p1, a, b))
    d1 = _orient(a[..., 0], a[..., 1], b[..., 0], b[..., 1], p0[..., 0], p0[..., 1])
    d2 = _orient(a[..., 0], a[..., 1], b[..., 0], b[..., 1], p1[..., 0], p1[..., 1])
    d3 = _orient(p0[..., 0], p0[..., 1], p1[..., 0], p1[..., 1], a[..., 0], a[..., 1])
    d4 = _orient(p0[..., 0], p0[..., 1], p1[..., 0], p1[..., 1], b[..., 0], b[..., 1])
    proper = (((d1 > 0) & (d2 < 0)) | ((d1 < 0) & (d2 > 0))) & (((d3 > 0) & (d4 < 0)) | ((d3 < 0) & (d4 > 0)))
    touch = ((d1 == 0) & _on_segment(a[..., 0], a[..., 1], b[..., 0], b[..., 1], p0[..., 0], p0[..., 1]))
    touch |= (d2 == 0) & _on_segment(a[..., 0], a[..., 1], b[..., 0], b[..., 1], p1[..., 0], p1[..., 1])
    touch |= (d3 == 0) & _on_segment(p0[..., 0], p0[..., 1], p1[..., 0], p1[..., 1], a[..., 0], a[..., 1])
    touch |= (d4 == 0) & _on_segment(p0[..., 0], p0[..., 1], p1[..., 0], p1[..., 1], b[..., 0], b[..., 1])
    return proper | touch


def validate_polygon(points, source: str = "", field: str = "nogo[1].points") -> np.ndarray:
    """(n, 2) float array of a simple polygon: ≥ 3 distinct vertices, finite, no repeated consecutive
    vertex, valid for shapely (no two non-adjacent edges meeting, touching counts, and no edge folding
    back on its neighbour: ``is_valid_reason``), and non-zero area. Either orientation. A closing vertex
    equal to the first is dropped."""
    def fail(message: str) -> ProblemError:
        return ProblemError(source, field, message)

    try:
        pts = np.asarray(points, dtype=float)
    except (TypeError, ValueError):
        raise fail("found a value that is not a list of [x, y] points, expected [[x, y], ...]") from None
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise fail(f"found an array of shape {pts.shape}, expected a list of [x, y] points")
    if not np.all(np.isfinite(pts)):
        raise fail(f"found a non-finite coordinate at point {int(np.argwhere(~np.isfinite(pts))[0, 0]) + 1}, "
                   f"expected finite [x, y]")
    size = np.abs(pts).max(axis=1)
    if size.max() > MAX_COORDINATE:
        raise fail(f"found a coordinate of {size.max():g} at point {int(np.argmax(size)) + 1}, "
                   f"expected at most {MAX_COORDINATE:g} in size (grid units)")
    if len(pts) >= 2 and np.array_equal(pts[0], pts[-1]):
        pts = pts[:-1]
    if len(pts) < 3:
        raise fail(f"found {len(pts)} distinct points, expected at least 3 (a polygon)")
    nxt = np.roll(pts, -1, axis=0)
    same = np.all(pts == nxt, axis=1)
    if same.any():   # shapely would drop it silently: a typo in a problem file, most likely
        i = int(np.flatnonzero(same)[0])
        raise fail(f"found point {i + 1} repeated as point {(i + 1) % len(pts) + 1}, expected distinct consecutive points")
    polygon = shapely.Polygon(pts)
    reason = shapely.is_valid_reason(polygon)
    if reason != "Valid Geometry":
        raise fail(f"found the polygon meeting or folding back on itself{_where(reason, pts)}, expected a "
                   f"simple polygon (not self-intersecting: no two edges meeting but neighbours at their "
                   f"shared point)")
    area = float(shapely.area(polygon))
    span = float(np.ptp(pts, axis=0).max())
    if not area > 1e-12 * max(span, 1.0) ** 2:
        raise fail(f"found a polygon of area {area:.3g}, expected a non-zero area")
    return pts


def _where(reason: str, pts: np.ndarray) -> str:
    """" at point k (x, y)" or " at (x, y)" from shapely's reason "Self-intersection[x y]"."""
    try:
        x, y = (float(v) for v in reason[reason.index("[") + 1:reason.index("]")].split())
    except ValueError:
        return f" ({reason})"
    at = np.flatnonzero((pts[:, 0] == x) & (pts[:, 1] == y))
    return f" at point {int(at[0]) + 1} ({x:g}, {y:g})" if at.size else f" at ({x:g}, {y:g})"


# ---------------------------------------------------------------------------------------------
# the zones
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class NoGo:
    """Validated no-go polygons (world units) and the exact geometry the motions need.

    Build with :meth:`from_points`. Arrays are read-only; ``a``, ``b`` are every edge's ends (E, 2),
    ``owner`` the polygon of each edge, ``bbox`` (Z, 4) each polygon's xmin, ymin, xmax, ymax,
    ``shapes`` the polygons as prepared shapely Polygons (the point and segment predicates).
    """

    polygons: tuple[np.ndarray, ...]
    a: np.ndarray
    b: np.ndarray
    owner: np.ndarray
    bbox: np.ndarray
    margin: float                                   # world units: how far outside clip_step stops
    shapes: tuple = ()

    @classmethod
    def from_points(cls, zones, source: str = "", field: str = "nogo") -> "NoGo":
        """``zones``: a list of polygons, each a list of (x, y) world points. Errors name
        ``{field}[i].points`` (1-based, like the problem file's tables)."""
        polys = tuple(validate_polygon(z, source, f"{field}[{i + 1}].points") for i, z in enumerate(zones))
        if polys:
            a = np.concatenate(polys)
            b = np.concatenate([np.roll(p, -1, axis=0) for p in polys])
            owner = np.concatenate([np.full(len(p), i) for i, p in enumerate(polys)])
            bbox = np.array([[*p.min(axis=0), *p.max(axis=0)] for p in polys])
            scale = float(np.abs(a).max())
        else:
            a = b = np.zeros((0, 2))
            owner = np.zeros(0, dtype=int)
            bbox = np.zeros((0, 4))
            scale = 0.0
        for arr in (*polys, a, b, owner, bbox):
            arr.setflags(write=False)
        shapes = tuple(shapely.Polygon(p) for p in polys)
        shapely.prepare(shapes)
        return cls(polys, a, b, owner, bbox, margin=1e-7 * (1.0 + scale), shapes=shapes)

    def __len__(self) -> int:
        return len(self.polygons)

    # -- points ---------------------------------------------------------------------------------
    def contains(self, points) -> np.ndarray:
        """Whether each point (..., 2) lies in some zone, boundary included (the closed zone, as the
        segment tests: ``contains(p)`` is ``segments_blocked(p, p)``)."""
        p = np.asarray(points, dtype=float)
        flat = p.reshape(-1, 2)
        inside = np.zeros(len(flat), dtype=bool)
        for shape in self.shapes:
            inside |= shapely.intersects_xy(shape, flat[:, 0], flat[:, 1])
        return inside.reshape(p.shape[:-1])

    # -- segments -------------------------------------------------------------------------------
    def segments_blocked(self, p0, p1) -> np.ndarray:
        """(M,) bool: does segment p0[m]→p1[m] end inside, or meet the boundary of, any zone (the
        closed segment meets the closed polygon: shapely ``intersects``; a zero-length segment is its
        point). Up to ``SHAPELY_SEGMENTS`` segments at once (the simulator's step check); more (the
        free-space graph's edges, a string-pull's sight lines) go to the vectorised edge test, faster
        there with the same answers on today's problems (``_segments_blocked_edges``)."""
        p0 = np.atleast_2d(np.asarray(p0, dtype=float))
        p1 = np.atleast_2d(np.asarray(p1, dtype=float))
        m = len(p0)
        if not len(self.polygons) or m == 0:
            return np.zeros(m, dtype=bool)
        if m > SHAPELY_SEGMENTS:
            return self._segments_blocked_edges(p0, p1)
        lines = shapely.linestrings(np.stack([p0, p1], axis=1))
        out = np.zeros(m, dtype=bool)
        for shape in self.shapes:
            out |= shapely.intersects(shape, lines)
        return out

    def _segments_blocked_edges(self, p0, p1) -> np.ndarray:
        """``segments_blocked`` by hand: bounding boxes, then every zone edge (closed segment
        intersection, ``segments_intersect``), then the ends of the segments that met no edge."""
        m = len(p0)
        out = np.zeros(m, dtype=bool)
        lo, hi = np.minimum(p0, p1), np.maximum(p0, p1)
        near = np.zeros(m, dtype=bool)
        for box in self.bbox:
            near |= (hi[:, 0] >= box[0]) & (lo[:, 0] <= box[2]) & (hi[:, 1] >= box[1]) & (lo[:, 1] <= box[3])
        idx = np.flatnonzero(near)
        if idx.size == 0:
            return out
        step = max(1, _CHUNK // len(self.a))
        for s in range(0, idx.size, step):
            sel = idx[s:s + step]
            hit = segments_intersect(p0[sel, None, :], p1[sel, None, :], self.a[None], self.b[None]).any(axis=1)
            out[sel] = hit
        rest = idx[~out[idx]]
        if rest.size:   # met no edge: blocked only if wholly inside, so any point of it tells (its end)
            out[rest] = self.contains(p1[rest])
        return out

    def segment_blocked(self, p, q) -> bool:
        """Does the segment p→q end inside or meet any zone (boundary included)."""
        return bool(self.segments_blocked(np.asarray(p, float)[None], np.asarray(q, float)[None])[0])

    def clip_step(self, p, q) -> np.ndarray:
        """The farthest point along p→q whose segment from p is free: q itself if p→q is free, else a
        point ``margin`` (world units) before the first contact with a zone; p if p is already blocked."""
        p, q = np.asarray(p, dtype=float), np.asarray(q, dtype=float)
        if not self.segment_blocked(p, q):
            return q.copy()
        if self.segment_blocked(p, p) or len(self.a) == 0:
            return p.copy()
        r = q - p
        length = float(np.hypot(*r))
        t = _first_contact(p, r, self.a, self.b)
        t = max(0.0, t - self.margin / length)
        for _ in range(60):                          # numerics: back off until the segment is free
            point = p + t * r
            if not self.segment_blocked(p, point):
                return point
            t *= 0.5
        return p.copy()

    # -- masks ----------------------------------------------------------------------------------
    def cell_mask(self, lower, upper, shape) -> np.ndarray:
        """(nx, ny) bool, [ix, iy]: the cells of the grid tiling [lower, upper] whose centre is inside a zone."""
        nx, ny = int(shape[0]), int(shape[1])
        lo, hi = np.asarray(lower, float), np.asarray(upper, float)
        xs = lo[0] + (np.arange(nx) + 0.5) * (hi[0] - lo[0]) / nx
        ys = lo[1] + (np.arange(ny) + 0.5) * (hi[1] - lo[1]) / ny
        mask = np.zeros((nx, ny), dtype=bool)
        for poly, box in zip(self.polygons, self.bbox):
            ix = np.flatnonzero((xs >= box[0]) & (xs <= box[2]))
            iy = np.flatnonzero((ys >= box[1]) & (ys <= box[3]))
            if ix.size and iy.size:
                gx, gy = np.meshgrid(xs[ix], ys[iy], indexing="ij")
                mask[ix[0]:ix[-1] + 1, iy[0]:iy[-1] + 1] |= _even_odd(poly, gx, gy)
        return mask

    def raster_mask(self, rows: int, cols: int, lower, upper) -> np.ndarray:
        """(rows, cols) bool in the raster convention (row 0 = top edge), for a raster over [lower, upper]."""
        return self.cell_mask(lower, upper, (cols, rows))[:, ::-1].T.copy()


def _even_odd(poly: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon, vectorised over the points, looping over the (few) edges."""
    inside = np.zeros(np.shape(x), dtype=bool)
    xa, ya = poly[:, 0], poly[:, 1]
    xb, yb = np.roll(xa, -1), np.roll(ya, -1)
    for x0, y0, x1, y1 in zip(xa, ya, xb, yb):
        if y0 == y1:
            continue                                  # horizontal edges never cross a horizontal ray
        straddle = (y0 > y) != (y1 > y)               # half-open: each crossing counted once
        xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= straddle & (x < xc)
    return inside


def _first_contact(p: np.ndarray, r: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Smallest t ∈ [0, 1] at which p + t·r meets an edge a–b (1 if none)."""
    s = b - a
    denom = _cross(r[0], r[1], s[:, 0], s[:, 1])
    ap = a - p
    t_best = 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = _cross(ap[:, 0], ap[:, 1], s[:, 0], s[:, 1]) / denom
        u = _cross(ap[:, 0], ap[:, 1], r[0], r[1]) / denom
    ok = (denom != 0) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    if ok.any():
        t_best = min(t_best, float(t[ok].min()))
    par = denom == 0
    if par.any():                                    # collinear overlaps: the nearer end
        rr = float(r @ r)
        colinear = par & (_cross(ap[:, 0], ap[:, 1], r[0], r[1]) == 0)
        for k in np.flatnonzero(colinear):
            ta = float(ap[k] @ r) / rr
            tb = float((b[k] - p) @ r) / rr
            lo, hi = min(ta, tb), max(ta, tb)
            if hi >= 0 and lo <= 1:
                t_best = min(t_best, max(lo, 0.0))
    return t_best


def cells_from_raster_mask(mask, lower, upper, shape, cover: float = 0.5) -> np.ndarray:
    """(nx, ny) bool cell mask from a no-go raster (rows, cols) in the raster convention (row 0 = top):
    a grid cell is blocked when at least ``cover`` of its area is no-go (exact area overlap, as
    :func:`raster.resample`); ``cover`` → 0 blocks every cell the raster's no-go touches."""
    from .raster import rebin_mass, uniform_overlap

    m = np.asarray(mask, dtype=float)
    rows, cols = m.shape
    nx, ny = int(shape[0]), int(shape[1])
    # share of each grid cell covered: rebin the indicator's mass, divide by the grid cell's area in raster cells
    frac = rebin_mass(m[::-1, :].T, uniform_overlap(cols, nx), uniform_overlap(rows, ny)) * (nx * ny) / (rows * cols)
    return frac >= cover - 1e-12 if cover > 0 else frac > 0


def mask_density(rho, blocked, cell_area: float, source: str = "", field: str = "nogo") -> np.ndarray:
    """ρ* with every blocked cell set to 0, renormalised so that Σ ρ*·dA = 1 (DESIGN.md: ρ* = 0 inside)."""
    out = np.where(blocked, 0.0, np.asarray(rho, dtype=float))
    total = float(out.sum()) * cell_area
    if not total > 0:
        raise ProblemError(source, field, f"found the no-go zones covering all of ρ*'s mass "
                                          f"({int(np.count_nonzero(blocked))} cells blocked), expected some mass outside")
    out /= total
    return out


# ---------------------------------------------------------------------------------------------
# shortest free paths
# ---------------------------------------------------------------------------------------------
def _close(a, b) -> bool:
    """``np.allclose(a, b)`` of two finite points (2,), in Python floats: |a − b| ≤ 1e-8 + 1e-5·|b| for
    both coordinates, numpy's arithmetic, without its ~30 µs a call."""
    (ax, ay), (bx, by) = a.tolist(), b.tolist()
    if not (math.isfinite(ax) and math.isfinite(ay) and math.isfinite(bx) and math.isfinite(by)):
        return bool(np.allclose(a, b))
    return abs(ax - bx) <= 1e-8 + 1e-5 * abs(bx) and abs(ay - by) <= 1e-8 + 1e-5 * abs(by)


@dataclass(frozen=True)
class FreePath:
    """A free polyline ``points`` (n, 2) world units from the start point to a target cell centre, and
    its ``length`` (world units). Empty target reachable at the start: one point, length 0."""

    points: np.ndarray
    length: float


_DIRS = ((1, 0), (0, 1), (1, 1), (1, -1))


class FreeSpace:
    """Shortest free paths on the grid, built once from the blocked-cell mask.

    ``blocked`` (nx, ny) bool over the grid tiling [lower, upper]; ``nogo`` the exact zones (optional:
    without them, e.g. for a raster no-go mask, the blocked cells' squares are the obstacles and a
    diagonal move may not cut the corner of a blocked cell). Graphs larger than ``max_nodes`` are built
    on cells coarsened by ``factor`` = ceil(√(cells / max_nodes)) per axis (a coarse cell is free only if
    all its cells are), or by an explicit ``coarsen``: paths are then polylines through coarse cell
    centres, ending at a target cell's centre, and lengths are those polylines' lengths.

    One multi-source Dijkstra per target (from the target's cells, graph undirected) serves every start;
    its distances and predecessors are cached per target key.
    """

    def __init__(self, blocked, lower, upper, nogo: NoGo | None = None, *, coarsen: int | None = None,
                 max_nodes: int = MAX_GRAPH_NODES):
        blocked = np.asarray(blocked, dtype=bool)
        self.fine_shape = blocked.shape
        self.lower = np.asarray(lower, dtype=float)
        self.upper = np.asarray(upper, dtype=float)
        self.fine_cell = (self.upper - self.lower) / np.array(blocked.shape)
        self.fine_blocked = blocked
        self.nogo = nogo if nogo is not None and len(nogo) else None
        nx, ny = blocked.shape
        f = coarsen if coarsen is not None else max(1, math.ceil(math.sqrt(nx * ny / max_nodes)))
        self.factor = int(f)
        cx, cy = -(-nx // f), -(-ny // f)
        if f > 1:
            pad = np.ones((cx * f, cy * f), dtype=bool)
            pad[:nx, :ny] = blocked
            coarse = pad.reshape(cx, f, cy, f).any(axis=(1, 3))
        else:
            coarse = blocked
        self.shape = (cx, cy)
        self.blocked = coarse
        self.cell = self.fine_cell * f
        self.graph = self._build()
        self._cache: dict = {}
        self._tails: dict = {}   # (target key, entry cell) → the path's cell centres from that cell on
        self._all_centres = None

    # -- geometry -------------------------------------------------------------------------------
    def centre(self, ix, iy) -> np.ndarray:
        """World centre of coarse cell(s) (ix, iy)."""
        ix, iy = np.asarray(ix), np.asarray(iy)
        c = np.stack([self.lower[0] + (ix + 0.5) * self.cell[0], self.lower[1] + (iy + 0.5) * self.cell[1]], -1)
        return np.minimum(c, self.upper)             # the last coarse cell may overhang the domain

    def cell_of(self, point) -> tuple[int, int]:
        """Coarse cell holding ``point`` (clamped to the grid)."""
        q = (np.asarray(point, float) - self.lower) / self.cell
        return (int(min(max(math.floor(q[0]), 0), self.shape[0] - 1)),
                int(min(max(math.floor(q[1]), 0), self.shape[1] - 1)))

    def _build(self) -> sparse.csr_matrix:
        """The symmetric 8-neighbour graph, assembled straight into CSR (each row's neighbours come
        in increasing flat index, so no sort is needed)."""
        cx, cy = self.shape
        n = cx * cy
        free = ~self.blocked
        band = self._near_zone_edges() if self.nogo is not None else None
        # the 8 neighbour slots in increasing flat-index offset: (dx, dy) → dx·cy + dy
        slots = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]
        valid = np.zeros((cx, cy, 8), dtype=bool)
        for a, b in _DIRS:
            sx, tx = slice(0, cx - a), slice(a, cx)
            sy, ty = (slice(0, cy - b), slice(b, cy)) if b >= 0 else (slice(-b, cy), slice(0, cy + b))
            ok = free[sx, sy] & free[tx, ty]
            if a and b and self.nogo is None:         # no corner cutting past a blocked square
                ok &= free[tx, sy] & free[sx, ty]
            if band is not None:
                # both centres are outside every zone, so only an edge near a zone's boundary can meet it
                ix, iy = np.nonzero(ok & (band[sx, sy] | band[tx, ty]))
                if ix.size:
                    x0 = ix + sx.start
                    y0 = iy + sy.start
                    hit = self.nogo.segments_blocked(self.centre(x0, y0), self.centre(x0 + a, y0 + b))
                    ok[ix[hit], iy[hit]] = False
            valid[sx, sy, slots.index((a, b))] = ok
            valid[tx, ty, slots.index((-a, -b))] = ok
        valid = valid.reshape(n, 8)
        offsets = np.array([dx * cy + dy for dx, dy in slots], dtype=np.int64)
        lengths = np.array([math.hypot(dx * self.cell[0], dy * self.cell[1]) for dx, dy in slots])
        itype = np.int32 if n < 2**31 - cy - 2 else np.int64
        rows, slot = np.nonzero(valid)
        indices = (rows + offsets[slot]).astype(itype)
        indptr = np.zeros(n + 1, dtype=itype)
        np.cumsum(valid.sum(axis=1), out=indptr[1:])
        from scipy import sparse         # here: scipy.sparse (and its csgraph) take ~0.1 s to import
        return sparse.csr_matrix((lengths[slot], indices, indptr), shape=(n, n))

    def _near_zone_edges(self) -> np.ndarray:
        """(cx, cy) bool: cells within 2 cells of a zone edge (edges sampled every quarter cell), the
        only cells whose graph edges (≤ √2 cells long) can meet a zone's boundary."""
        band = np.zeros(self.shape, dtype=bool)
        for a, b in zip(self.nogo.a, self.nogo.b):
            n = int(np.ceil(np.max(np.abs(b - a) / self.cell) * 4)) + 1
            t = np.linspace(0.0, 1.0, n + 1)[:, None]
            q = np.floor((a + t * (b - a) - self.lower) / self.cell).astype(np.int64)
            for dx in range(-2, 3):
                for dy in range(-2, 3):
                    ix, iy = q[:, 0] + dx, q[:, 1] + dy
                    ok = (ix >= 0) & (ix < self.shape[0]) & (iy >= 0) & (iy < self.shape[1])
                    band[ix[ok], iy[ok]] = True
        return band

    # -- queries --------------------------------------------------------------------------------
    def _targets(self, target_mask) -> np.ndarray:
        """Coarse free cells holding at least one free target cell."""
        t = np.asarray(target_mask, dtype=bool) & ~self.fine_blocked
        f = self.factor
        if f > 1:
            nx, ny = self.fine_shape
            pad = np.zeros((self.shape[0] * f, self.shape[1] * f), dtype=bool)
            pad[:nx, :ny] = t
            t = pad.reshape(self.shape[0], f, self.shape[1], f).any(axis=(1, 3))
        return np.flatnonzero((t & ~self.blocked).ravel())

    def distances(self, target_mask, key=None):
        """(dist, pred) over the coarse cells: graph distance (world units) to the nearest target cell
        and the next cell toward it (-9999 at targets and unreachable cells). Cached per ``key``
        (default: the mask's bytes)."""
        key = np.packbits(np.asarray(target_mask, bool)).tobytes() if key is None else key
        hit = self._cache.get(key)
        if hit is None:
            cells = self._targets(target_mask)
            if cells.size == 0:
                n = self.shape[0] * self.shape[1]
                hit = (np.full(n, np.inf), np.full(n, -9999, dtype=np.int32))
            else:
                from scipy.sparse.csgraph import dijkstra
                dist, pred, _ = dijkstra(self.graph, directed=True, indices=cells, min_only=True,
                                         return_predecessors=True)
                hit = (dist, pred.astype(np.int32))
            self._cache[key] = hit
        return hit

    def path(self, point, target_mask, key=None) -> FreePath | None:
        """Shortest free path from ``point`` (world) to the target cells, or None if none reaches them.

        The path starts at ``point``, enters the graph at the nearest free cell centre it can see
        (its own cell if free), follows the cell centres and ends at a free target cell centre."""
        point = np.asarray(point, dtype=float)
        q = np.floor((point - self.lower) / self.fine_cell).astype(int)
        if (0 <= q[0] < self.fine_shape[0] and 0 <= q[1] < self.fine_shape[1]
                and np.asarray(target_mask, bool)[q[0], q[1]] and not self.fine_blocked[q[0], q[1]]):
            return FreePath(points=point[None].copy(), length=0.0)     # already in a target cell
        key = np.packbits(np.asarray(target_mask, bool)).tobytes() if key is None else key
        dist, pred = self.distances(target_mask, key)
        start = self._entry(point, dist)
        if start is None:
            return None
        tail = self._tails.get((key, start))
        if tail is None:   # the walk down the predecessors from the entry cell: the same for every point
            nxt = memoryview(pred)   # its items are Python ints: a read costs a fraction of an array's
            chain = [start]
            while nxt[chain[-1]] >= 0:
                chain.append(nxt[chain[-1]])
            chain = np.array(chain)
            tail = self._centres()[chain]
            if self.factor > 1:
                tail = np.vstack([tail, self._fine_target(tail[-1], chain[-1], target_mask)])
            tail.setflags(write=False)
            if len(self._tails) >= 4096:
                self._tails.clear()
            self._tails[(key, start)] = tail
        pts = np.vstack([point[None], tail])
        if _close(pts[0], pts[1]):
            pts = pts[1:]
        length = float(np.hypot(*np.diff(pts, axis=0).T).sum()) if len(pts) > 1 else 0.0
        return FreePath(points=pts, length=length)

    def _entry(self, point, dist) -> int | None:
        """The coarse cell to enter the graph at from ``point``: of the cells within one cell of the
        point's that reach the target and that the point sees, the one of least |point − centre| + dist
        (ties: the point's own cell, then the first in x-major order); if there is none, the same within
        two cells; None if none there either. On a raster map: ``_entry_squares``."""
        ix, iy = self.cell_of(point)
        if self.nogo is None:
            return self._entry_squares(point, dist, ix, iy)
        # one test of the 3×3 box (its own cell's cost and sight line among them), not the own cell and
        # then the box: the same choice, one shapely call instead of two
        own = ix * self.shape[1] + iy
        c, cost = self._visible(point, dist, self._box(ix, iy, 1))
        if c.size:
            k = int(np.argmin(cost))
            at = np.flatnonzero(c == own)
            if at.size and not cost[k] < cost[at[0]]:
                return own
            return int(c[k])
        c, cost = self._visible(point, dist, self._box(ix, iy, 2))
        return int(c[int(np.argmin(cost))]) if c.size else None

    def _box(self, ix: int, iy: int, r: int) -> np.ndarray:
        """Flat indices of the coarse cells within ``r`` of (ix, iy) (clamped to the grid), x-major."""
        cx, cy = self.shape
        xs = range(max(ix - r, 0), min(ix + r, cx - 1) + 1)
        ys = range(max(iy - r, 0), min(iy + r, cy - 1) + 1)
        return np.array([x * cy + y for x in xs for y in ys], dtype=np.int64)

    def _visible(self, point, dist, c):
        """The cells of ``c`` that reach a target and that ``point`` sees, and their costs
        |point − centre| + dist."""
        c = c[np.isfinite(dist[c])]
        if not c.size:
            return c, np.zeros(0)
        centres = self._centres()[c]
        cost = np.hypot(*(centres - point).T) + dist[c]
        free = ~self.nogo.segments_blocked(np.repeat(point[None], len(c), 0), centres)
        return c[free], cost[free]

    def _centres(self) -> np.ndarray:
        """(cx·cy, 2) every coarse cell's ``centre``, by flat index (computed once)."""
        if self._all_centres is None:
            n = np.arange(self.shape[0] * self.shape[1])
            self._all_centres = self.centre(n // self.shape[1], n % self.shape[1])
            self._all_centres.setflags(write=False)
        return self._all_centres

    def _entry_squares(self, point, dist, ix: int, iy: int) -> int | None:
        """``_entry`` on a raster map (blocked cells' squares as obstacles, no exact zones): the point's own
        cell if it reaches the target; else, from a blocked cell (a point just outside a zone's cells), the
        cheapest of its 4-neighbours that reach it; else None."""
        cy = self.shape[1]
        best, best_cost = None, np.inf
        for r in (0, 1, 2):
            c = self._box(ix, iy, r)
            ok = np.isfinite(dist[c])
            if not ok.any():
                continue
            c = c[ok]
            if r > 0:
                # squares as obstacles: from a free cell only its own centre; from a blocked one
                # (a point just outside a zone's cells) only the 4-neighbours, no corner cutting
                if not self.blocked[ix, iy]:
                    break
                c = c[np.abs(c // cy - ix) + np.abs(c % cy - iy) == 1]
                if c.size == 0:
                    break
            cost = np.hypot(*(self._centres()[c] - point).T) + dist[c]
            if c.size:
                k = int(np.argmin(cost))
                if cost[k] < best_cost:
                    best, best_cost = int(c[k]), float(cost[k])
            if best is not None and r >= 1:
                break
        return best

    def _fine_target(self, at, coarse, target_mask) -> np.ndarray:
        """Nearest free target fine cell centre inside coarse cell ``coarse`` (straight leg within it)."""
        f, cy = self.factor, self.shape[1]
        ix, iy = coarse // cy * f, coarse % cy * f
        t = np.asarray(target_mask, bool)[ix:ix + f, iy:iy + f] & ~self.fine_blocked[ix:ix + f, iy:iy + f]
        jx, jy = np.nonzero(t)
        c = np.stack([self.lower[0] + (ix + jx + 0.5) * self.fine_cell[0],
                      self.lower[1] + (iy + jy + 0.5) * self.fine_cell[1]], -1)
        return c[np.argmin(np.hypot(*(c - at).T))][None]

    def reachable(self, point, target_mask, key=None) -> bool:
        return self.path(point, target_mask, key) is not None

    def segments_blocked(self, p0, p1) -> np.ndarray:
        """(M,) bool line of sight: the exact zones if given, else the blocked cells' squares sampled
        every quarter cell along each segment (approximate: a sliver of a corner can be missed)."""
        if self.nogo is not None:
            return self.nogo.segments_blocked(p0, p1)
        p0 = np.atleast_2d(np.asarray(p0, float))
        p1 = np.atleast_2d(np.asarray(p1, float))
        out = np.zeros(len(p0), dtype=bool)
        if not self.fine_blocked.any():
            return out
        n = int(np.ceil(np.max(np.abs(p1 - p0) / self.fine_cell, initial=0) * 4)) + 1
        for k in range(n + 1):
            q = np.floor((p0 + (p1 - p0) * (k / n) - self.lower) / self.fine_cell).astype(int)
            ix = np.clip(q[:, 0], 0, self.fine_shape[0] - 1)
            iy = np.clip(q[:, 1], 0, self.fine_shape[1] - 1)
            out |= self.fine_blocked[ix, iy]
        return out


# ---------------------------------------------------------------------------------------------
# paths → steps
# ---------------------------------------------------------------------------------------------
def string_pull(points, obstacles=None) -> np.ndarray:
    """Shortcut a free polyline: from each anchor, jump to the farthest later vertex it sees.
    ``obstacles``: anything with ``segments_blocked(P0, P1)`` (a NoGo, or a FreeSpace for raster
    no-go masks); None means open space, and the result is the straight segment first → last."""
    pts = np.asarray(points, dtype=float)
    nogo = obstacles
    if len(pts) <= 2:
        return pts.copy()
    if nogo is None or (isinstance(nogo, NoGo) and not len(nogo)):
        return pts[[0, -1]].copy()
    out = [0]
    i = 0
    while i < len(pts) - 1:
        later = np.arange(i + 1, len(pts))
        free = ~nogo.segments_blocked(np.repeat(pts[i][None], later.size, 0), pts[later])
        free[0] = True                               # consecutive vertices of a free polyline
        i = int(later[np.flatnonzero(free)[-1]])
        out.append(i)
    return pts[out]


def within_v_max_xy(px: float, py: float, qx: float, qy: float, v_max: float) -> tuple[float, float]:
    """The waypoint (qx, qy) from (px, py), shortened along the segment by a relative 1e-15 (then by
    doubling sizes) until the step is at most ``v_max`` as rounding measures it: (x, y), in Python floats
    (``maps.zones.TransitGuide``'s transit steps: waypoints are v_max apart only up to rounding)."""
    dx, dy = qx - px, qy - py
    ox, oy = px + dx, py + dy
    shave, shaves = 1e-15, 0
    while True:   # the step's length: the larger of hypot's and the summary's norm's rounding (inline)
        ex, ey = ox - px, oy - py
        if not (math.hypot(ex, ey) > v_max or math.sqrt(ex * ex + ey * ey) > v_max):
            break
        dx, dy = dx * (1.0 - shave), dy * (1.0 - shave)
        ox, oy = px + dx, py + dy
        shaves += 1
        if shaves >= SHAVES_BEFORE_DOUBLING:   # an ulp of p may be a large share of a tiny v_max
            shave = min(2.0 * shave, 0.5)
    return ox, oy


def waypoints(path, v_max: float, obstacles=None, pull: bool = True) -> np.ndarray:
    """Positions after each step (h, 2) walking ``path`` (a FreePath or (n, 2) free polyline) at most
    ``v_max`` per step; h is the transit's step count. Steps advance ``v_max`` along the (string-pulled)
    polyline; a step straddling a corner takes the chord if it is free, else stops at the corner, so no
    step crosses a zone. The last position is the path's end. ``obstacles`` as in :func:`string_pull`."""
    nogo = obstacles
    pts = np.asarray(path.points if isinstance(path, FreePath) else path, dtype=float)
    if not (v_max > 0 and math.isfinite(v_max)):
        raise ValueError(f"v_max must be > 0, got {v_max!r}")
    if pull:
        pts = string_pull(pts, obstacles)
    if len(pts) < 2:
        return np.zeros((0, 2))
    seg = np.hypot(*np.diff(pts, axis=0).T)
    keep = np.concatenate([[True], seg > 0])
    pts = pts[keep]
    seg = seg[seg > 0]
    if seg.size == 0:
        return np.zeros((0, 2))
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(arc[-1])
    # the walk in Python floats (numpy's scalar and 2-vector calls cost more than the arithmetic): the
    # same operations in the same order as pts[k] + (s − arc[k]) / seg[k] · (pts[k+1] − pts[k]), and
    # bisect_right for searchsorted(side="right")
    arc_, seg_, pts_ = arc.tolist(), seg.tolist(), [tuple(p) for p in pts.tolist()]
    last = len(seg_) - 1

    def at(s: float) -> tuple:
        k = min(bisect_right(arc_, s) - 1, last)
        f = (s - arc_[k]) / seg_[k]
        (x0, y0), (x1, y1) = pts_[k], pts_[k + 1]
        return (x0 + f * (x1 - x0), y0 + f * (y1 - y0))

    out = []
    pos, s = pts_[0], 0.0
    while s < total - 1e-12 * max(total, 1.0):
        s_next = min(s + v_max, total)
        nxt = at(s_next)
        corner = bisect_right(arc_, s)              # the first vertex after pos
        if (arc_[corner] < s_next - 1e-12 and nogo is not None
                and bool(nogo.segments_blocked(np.array([pos]), np.array([nxt]))[0])):
            s_next, nxt = arc_[corner], pts_[corner]
        out.append(nxt)
        pos, s = nxt, s_next
    return np.array(out, dtype=float).reshape(-1, 2)


# ---------------------------------------------------------------------------------------------
# problem-level checks
# ---------------------------------------------------------------------------------------------
def check_starts_free(starts: np.ndarray, inside: np.ndarray, source: str) -> None:
    """ProblemError naming ``agents.start[j]`` for the first start ``inside`` a zone."""
    if inside.any():
        j = int(np.flatnonzero(inside)[0])
        raise ProblemError(source, f"agents.start[{j + 1}]",
                           f"found the start ({starts[j, 0]:g}, {starts[j, 1]:g}) inside a no-go zone, "
                           f"expected a start outside every zone")


def check_nogo(space: FreeSpace, hole_masks, starts, nogo: NoGo | None = None, source: str = "",
               field: str = "nogo") -> np.ndarray:
    """Which hole each start reaches: (N, m) bool, ``[j, i]`` True when a free path leads from start j
    to a free cell of hole i+1. ProblemError if a start lies in a zone (``agents.start[j]``), a zone
    covers every cell of a hole or cuts it off from every start (``field``), or a start is cut off
    from every hole (``agents.start[j]``). A start cut off from some holes only is accepted: those
    holes are unreachable for that agent, and the schedules never send it there."""
    starts = np.asarray(starts, dtype=float).reshape(-1, 2)
    if nogo is not None and len(nogo):
        check_starts_free(starts, nogo.contains(starts), source)
    reach = np.zeros((len(starts), len(hole_masks)), dtype=bool)
    for i, mask in enumerate(hole_masks, start=1):
        mask = np.asarray(mask, dtype=bool)
        if not (mask & ~space.fine_blocked).any():
            raise ProblemError(source, field, f"found the no-go zones covering every cell of hole {i} "
                                              f"({int(mask.sum())} cells), expected part of it free")
        reach[:, i - 1] = [space.reachable(s, mask, key=("hole", i)) for s in starts]
        if not reach[:, i - 1].any():
            raise ProblemError(source, field, f"found hole {i} cut off from every start by the no-go zones, "
                                              f"expected a free path from at least one start")
    if reach.shape[1] and not reach.any(axis=1).all():
        j = int(np.flatnonzero(~reach.any(axis=1))[0])
        raise ProblemError(source, f"agents.start[{j + 1}]",
                           f"found the start ({starts[j, 0]:g}, {starts[j, 1]:g}) cut off from every hole by the "
                           f"no-go zones, expected a free path to at least one hole")
    return reach
