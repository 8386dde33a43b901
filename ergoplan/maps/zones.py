"""No-go zones on a problem's grid: the blocked cells, the exact obstacles, the free space, the hard
step check every step passes through (``Zones.constrain``), the free-path transit lengths, and what
the motions that steer round zones themselves read: a step's first contact and the boundary's normal
there (``Zones.first_contact``, the SMC's reflection) and the zones as convex pieces
(``convex_pieces``, the MPC's half-plane constraints).

Obstacles are the ``[[nogo]]`` polygons (exact, closed sets) and the cells a no-go raster mask blocks
(their squares; each segment sampled every 1/8 cell). A step is
blocked when it ends inside or meets either; ``clip`` shortens it to just before the first contact.

Units: world (grid) units; steps are the unit of time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import compiled
from .nogo import FreeSpace, NoGo, check_nogo, check_starts_free, string_pull, waypoints, within_v_max_xy

#: Walks ``Zones.transit_waypoints`` keeps (a few kB each); the cache starts over when full.
LEG_CACHE_SIZE = 4096


@dataclass(frozen=True, eq=False)
class Zones:
    """The no-go zones of one grid.

    ``nogo``: the exact polygons (None without any); ``raster_blocked``: (nx, ny) cells blocked by a
    no-go raster mask (None without one); ``blocked``: every blocked cell (ρ* = 0 there); ``space``:
    shortest free paths over the free cells (built once, Dijkstra cached per target hole).
    A start the zones cut off from some holes (not all) is valid: ``reachable`` says which holes
    each point reaches, and the schedules send an agent only to the holes its start reaches.
    """

    nogo: NoGo | None
    raster_blocked: np.ndarray | None
    blocked: np.ndarray
    space: FreeSpace
    _reach: dict = field(default_factory=dict, repr=False)   # points' bytes → (P, m) reachable
    _legs: dict = field(default_factory=dict, repr=False)    # (point's bytes, hole, v_max) → waypoints

    @classmethod
    def build(cls, nogo: NoGo | None, raster_blocked, lower, upper, shape) -> "Zones":
        nogo = nogo if nogo is not None and len(nogo) else None
        blocked = np.zeros(tuple(int(s) for s in shape), dtype=bool)
        if nogo is not None:
            blocked |= nogo.cell_mask(lower, upper, shape)
        if raster_blocked is not None:
            raster_blocked = np.asarray(raster_blocked, dtype=bool)
            blocked |= raster_blocked
            raster_blocked.setflags(write=False)
        blocked.setflags(write=False)
        space = FreeSpace(blocked, lower, upper, nogo)
        return cls(nogo, raster_blocked, blocked, space)

    # -- the exact test ---------------------------------------------------------------------------
    def segments_blocked(self, p0, p1) -> np.ndarray:
        """(M,) bool: segment p0[m]→p1[m] ends inside or meets a zone (polygon or raster-blocked cell)."""
        p0 = np.atleast_2d(np.asarray(p0, dtype=float))
        p1 = np.atleast_2d(np.asarray(p1, dtype=float))
        if compiled.supports(self):   # exact polygons only: the same test, compiled
            return compiled.blocked(self, p0, p1)
        out = np.zeros(len(p0), dtype=bool)
        if self.nogo is not None:
            out |= self.nogo.segments_blocked(p0, p1)
        if self.raster_blocked is not None and self.raster_blocked.any():
            rest = np.flatnonzero(~out)
            if rest.size:
                out[rest] = _squares_blocked(self.space, self.raster_blocked, p0[rest], p1[rest])
        return out

    def contains(self, points) -> np.ndarray:
        """Whether each point (..., 2) lies in a zone."""
        p = np.asarray(points, dtype=float)
        flat = p.reshape(-1, 2)
        inside = np.zeros(len(flat), dtype=bool)
        if self.nogo is not None:
            inside |= self.nogo.contains(flat)
        if self.raster_blocked is not None:
            inside |= _squares_blocked(self.space, self.raster_blocked, flat, flat)
        return inside.reshape(p.shape[:-1])

    def clip(self, p, q) -> np.ndarray:
        """The farthest point along p→q reachable without meeting a zone: q if the step is free."""
        p, q = np.asarray(p, dtype=float), np.asarray(q, dtype=float)
        if not self.segments_blocked(p[None], q[None])[0]:
            return q.copy()
        if compiled.supports(self):   # the same clip, compiled (None: a collinear contact, below)
            out = compiled.clip_step(self, p, q)
            if out is not None:
                return out
        if self.nogo is not None:
            q = self.nogo.clip_step(p, q)            # exact contact with the polygons
            if not self.segments_blocked(p[None], q[None])[0]:
                return q
        lo, hi = 0.0, 1.0                             # raster squares: bisect on the step's fraction
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if self.segments_blocked(p[None], (p + mid * (q - p))[None])[0]:
                hi = mid
            else:
                lo = mid
        return p + lo * (q - p)

    def first_contact(self, p, q):
        """Where the step p→q first meets a zone: ``(t, n)``, the contact p + t·(q − p) (t ∈ [0, 1]) and
        the boundary's unit normal there pointing back to p's side; None if the step is free. A
        polygon edge gives its own normal; a raster-blocked square the normal of the face crossed
        (the step's fraction bisected on the sampled test). A step that meets a zone only along an
        edge (collinear) or at a sampled corner sliver gets n = −(q − p)/|q − p| (straight back)."""
        p, q = np.asarray(p, dtype=float), np.asarray(q, dtype=float)
        if not self.segments_blocked(p[None], q[None])[0]:
            return None
        r = q - p
        best = None
        if self.nogo is not None and len(self.nogo.a):
            best = _edge_contact(p, r, self.nogo.a, self.nogo.b)
        if self.raster_blocked is not None and self.raster_blocked.any() and \
                _squares_blocked(self.space, self.raster_blocked, p[None], q[None])[0]:
            hit = _square_contact(self.space, self.raster_blocked, p, r)
            if best is None or hit[0] < best[0]:
                best = hit
        if best is None:
            length = float(np.hypot(*r))
            return 0.0, (-r / length if length > 0 else np.zeros(2))
        return best

    def constrain(self, pos: np.ndarray, proposed: np.ndarray) -> np.ndarray:
        """``proposed`` (N, 2) with every blocked step p→q shortened to just before the zone."""
        hit = self.segments_blocked(pos, proposed)
        if not hit.any():
            return proposed
        out = np.array(proposed, dtype=float, copy=True)
        for j in np.flatnonzero(hit):
            out[j] = self.clip(pos[j], proposed[j])
        return out

    # -- transit ----------------------------------------------------------------------------------
    def free_path(self, point, hole_mask, hole: int):
        """Shortest free path from ``point`` to hole ``hole`` (1-based; its (nx, ny) mask), or None."""
        return self.space.path(point, hole_mask, key=("hole", hole))

    def transit_waypoints(self, point, hole_mask, hole: int, v_max: float) -> np.ndarray | None:
        """Positions after each transit step (h, 2) along the free path at ``v_max``; None if unreachable.
        ``hole_mask``: hole ``hole``'s (nx, ny) mask, or a function giving it (called only when the walk
        is not cached). A pure function of (point, hole, v_max), kept per Zones (read-only arrays): a
        look-ahead's clones start the same walks from the same points again and again."""
        key = (np.asarray(point, dtype=float).tobytes(), int(hole), float(v_max))
        if key in self._legs:
            return self._legs[key]
        path = self.free_path(point, hole_mask() if callable(hole_mask) else hole_mask, hole)
        if path is None:
            wps = None
        else:
            # string-pulling tests every later vertex from every anchor: cheap against the exact polygons
            # (bounding boxes first), slow against sampled raster cells, so a raster-only map walks the
            # 8-grid path (at most 8 % longer than the pulled one)
            wps = waypoints(path, v_max, self, pull=self.nogo is not None and self.raster_blocked is None)
            wps.setflags(write=False)
        if len(self._legs) >= LEG_CACHE_SIZE:
            self._legs.clear()
        self._legs[key] = wps
        return wps

    def reachable(self, points, hole_masks) -> np.ndarray:
        """(P, m) bool: ``[j, i]`` whether a free path leads from ``points[j]`` to a free cell of hole
        i+1 (``hole_masks`` the m (nx, ny) masks). From the free space's cached Dijkstra per hole;
        cached per points. An agent never leaves its start's part of the free space, so the holes
        its start reaches are the holes it can ever reach."""
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        key = (points.tobytes(), len(hole_masks))
        hit = self._reach.get(key)
        if hit is None:
            hit = np.array([[self.space.reachable(p, mask, key=("hole", i))
                             for i, mask in enumerate(hole_masks, start=1)] for p in points],
                           dtype=bool).reshape(len(points), len(hole_masks))
            hit.setflags(write=False)
            self._reach[key] = hit
        return hit

    def check(self, hole_masks, starts, source: str, field: str = "nogo") -> np.ndarray:
        """ProblemError if a start is in a zone, a zone covers a hole or cuts it off from every start,
        or a start is cut off from every hole; else which holes each start reaches, (N, m) bool
        (``check_nogo``, kept for ``reachable``)."""
        starts = np.asarray(starts, dtype=float).reshape(-1, 2)
        if self.raster_blocked is not None:
            check_starts_free(starts, self.contains(starts), source)
        reach = check_nogo(self.space, hole_masks, starts, self.nogo, source, field)
        reach.setflags(write=False)
        self._reach[(starts.tobytes(), len(hole_masks))] = reach
        return reach


def _squares_blocked(space: FreeSpace, raster_blocked, p0, p1) -> np.ndarray:
    """Segments meeting a raster-blocked cell's square, sampled every 1/8 cell (ends included): a
    segment may cut a sliver under 1/8 cell off a blocked cell's corner. Each segment gets its own
    samples, so the answer never depends on the batch it comes in."""
    m = len(p0)
    if m == 0:
        return np.zeros(0, dtype=bool)
    d = p1 - p0
    n_j = np.ceil(np.max(np.abs(d) / space.fine_cell, axis=1) * 8).astype(np.int64) + 1
    start = np.concatenate([[0], np.cumsum(n_j + 1)[:-1]])
    seg = np.repeat(np.arange(m), n_j + 1)
    t = (np.arange(int((n_j + 1).sum())) - start[seg]) / n_j[seg]
    q = np.floor((p0[seg] + d[seg] * t[:, None] - space.lower) / space.fine_cell).astype(np.int64)
    ix = np.minimum(np.maximum(q[:, 0], 0), space.fine_shape[0] - 1)
    iy = np.minimum(np.maximum(q[:, 1], 0), space.fine_shape[1] - 1)
    return np.bincount(seg, weights=raster_blocked[ix, iy], minlength=m) > 0


def _edge_contact(p, r, a, b):
    """First crossing of p + t·r (t ∈ [0, 1]) with an edge a–b, not parallel to it: (t, unit normal
    of that edge toward p), or None."""
    s = b - a
    denom = r[0] * s[:, 1] - r[1] * s[:, 0]
    ap = a - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ap[:, 0] * s[:, 1] - ap[:, 1] * s[:, 0]) / denom
        u = (ap[:, 0] * r[1] - ap[:, 1] * r[0]) / denom
    ok = (denom != 0) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    if not ok.any():
        return None
    k = int(np.flatnonzero(ok)[np.argmin(t[ok])])
    n = np.array([-s[k, 1], s[k, 0]]) / math.hypot(s[k, 0], s[k, 1])
    if float(n @ (p - a[k])) < 0:
        n = -n
    return float(t[k]), n


def _square_contact(space: FreeSpace, raster_blocked, p, r):
    """First contact of p + t·r with the raster-blocked squares (bisection on the sampled test) and
    the normal of the face crossed there: (t, n)."""
    lo, hi = 0.0, 1.0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if _squares_blocked(space, raster_blocked, p[None], (p + mid * r)[None])[0]:
            hi = mid
        else:
            lo = mid
    before = np.floor((p + lo * r - space.lower) / space.fine_cell)
    after = np.floor((p + hi * r - space.lower) / space.fine_cell)
    n = np.where(before != after, -np.sign(r), 0.0)
    norm = float(np.hypot(*n))
    if norm == 0:                                    # a sampled corner sliver: straight back
        return lo, -r / float(np.hypot(*r))
    return lo, n / norm


def convex_pieces(zones: Zones) -> list[np.ndarray]:
    """Convex polygons, each (n, 2) counter-clockwise, whose union is every zone: a convex [[nogo]]
    polygon as it is, a concave one as its ear-clipping triangles merged across their diagonals while
    the union stays convex (Hertel–Mehlhorn: at most four times the fewest pieces); a raster mask's
    blocked cells as rectangles (runs of cells along x, merged with the same run in the next rows)."""
    out: list[np.ndarray] = []
    if zones.nogo is not None:
        for poly in zones.nogo.polygons:
            out.extend(_convex_decomposition(poly))
    if zones.raster_blocked is not None and zones.raster_blocked.any():
        cell, lower = zones.space.fine_cell, zones.space.lower
        for x0, x1, y0, y1 in _rectangles(zones.raster_blocked):
            lo = lower + np.array([x0, y0]) * cell
            hi = lower + np.array([x1, y1]) * cell
            out.append(np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]]))
    return out


def _signed_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _is_convex(poly: np.ndarray) -> bool:
    """Counter-clockwise polygon with no reflex vertex (collinear vertices allowed)."""
    d = np.roll(poly, -1, axis=0) - poly
    turn = d[:, 0] * np.roll(d, -1, axis=0)[:, 1] - d[:, 1] * np.roll(d, -1, axis=0)[:, 0]
    return bool(np.all(turn >= -1e-12 * max(float(np.abs(poly).max()), 1.0) ** 2))


def _convex_decomposition(poly: np.ndarray) -> list[np.ndarray]:
    pts = np.asarray(poly, dtype=float)
    if _signed_area(pts) < 0:
        pts = pts[::-1]
    if _is_convex(pts):
        return [pts.copy()]
    # ear clipping on vertex indices (a simple polygon always has an ear)
    idx = list(range(len(pts)))
    triangles = []
    while len(idx) > 3:
        for k in range(len(idx)):
            i, j, l = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            a, b, c = pts[i], pts[j], pts[l]
            if (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]) <= 0:
                continue                              # reflex or flat: not an ear
            others = [m for m in idx if m not in (i, j, l)]
            if others and _in_triangle(pts[others], a, b, c).any():
                continue
            triangles.append([i, j, l])
            del idx[k]
            break
        else:                                         # numerically degenerate: cut anyway
            triangles.append(idx[-1:] + idx[:2])
            del idx[0]
    triangles.append(idx)
    # Hertel–Mehlhorn: drop a diagonal while the two pieces it separates form a convex polygon
    pieces = [list(t) for t in triangles]
    merged = True
    while merged:
        merged = False
        for u in range(len(pieces)):
            for v in range(u + 1, len(pieces)):
                joined = _join(pieces[u], pieces[v])
                if joined is not None and _is_convex(pts[joined]):
                    pieces[u] = joined
                    del pieces[v]
                    merged = True
                    break
            if merged:
                break
    return [pts[p].copy() for p in pieces]


def _in_triangle(q: np.ndarray, a, b, c) -> np.ndarray:
    """Points q (n, 2) inside or on the counter-clockwise triangle a, b, c."""
    def side(p0, p1):
        return (p1[0] - p0[0]) * (q[:, 1] - p0[1]) - (p1[1] - p0[1]) * (q[:, 0] - p0[0])
    return (side(a, b) >= 0) & (side(b, c) >= 0) & (side(c, a) >= 0)


def _join(u: list, v: list):
    """Two counter-clockwise index cycles sharing one edge (i→j in u, j→i in v) as one cycle, or None."""
    for k in range(len(u)):
        i, j = u[k], u[(k + 1) % len(u)]
        for m in range(len(v)):
            if v[m] == j and v[(m + 1) % len(v)] == i:
                # u from j round to i, then v's vertices strictly between i and j
                ru = u[k + 1:] + u[:k + 1]                   # starts at j, ends at i
                rv = v[m + 1:] + v[:m + 1]                   # starts at i, ends at j
                return ru + rv[1:-1]
    return None


def _rectangles(blocked: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Blocked cells [ix, iy] as rectangles (x0, x1, y0, y1) of cell indices, x1/y1 exclusive."""
    out = []
    open_runs: dict[tuple[int, int], int] = {}        # (x0, x1) → first row
    ny = blocked.shape[1]
    for iy in range(ny + 1):
        runs = set()
        if iy < ny:
            col = np.concatenate([[False], blocked[:, iy], [False]])
            edges = np.flatnonzero(col[1:] != col[:-1])
            runs = {(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])}
        for run in list(open_runs):
            if run not in runs:
                out.append((run[0], run[1], open_runs.pop(run), iy))
        for run in runs:
            open_runs.setdefault(run, iy)
    return out


class TransitGuide:
    """Per-agent transit along the free path (the mission's state; copied with it).

    While agent j is in transit to hole t, its step is the next waypoint of the free path from where
    its transit began, at its own v_max; so its transit takes len(waypoints) steps, Theorem 1's h. Waypoints
    are computed once per (agent, visit) from the cached Dijkstra of hole t. ``v_max``: one value for
    every agent, or (N,) each agent's (a mixed team).
    """

    __slots__ = ("zones", "grid", "v_max", "legs")

    def __init__(self, zones: Zones, grid, v_max, legs=None):
        self.zones, self.grid = zones, grid
        self.v_max = float(v_max) if np.ndim(v_max) == 0 else tuple(float(v) for v in v_max)
        self.legs: dict = {} if legs is None else legs   # agent → (visit key, waypoints, next index)

    def copy(self) -> "TransitGuide":
        return TransitGuide(self.zones, self.grid, self.v_max, dict(self.legs))

    def v_of(self, j: int) -> float:
        """Agent j's v_max (grid units / step)."""
        return self.v_max if isinstance(self.v_max, float) else self.v_max[j]

    def step(self, pos: np.ndarray, proposed: np.ndarray, in_hole: np.ndarray, target, visit) -> np.ndarray:
        """``proposed`` with each agent in transit moved to its next free-path waypoint instead.
        ``target`` and ``visit`` (the visit's start step) are the team's, or (N,) per agent (split team)."""
        out = proposed
        whole = np.ndim(target) == 0   # the team's target and visit start, else one per agent
        for j in range(len(pos)):
            t = int(target) if whole else int(target[j])
            if in_hole[j] or t < 1:
                self.legs.pop(j, None)
                continue
            key = (t, int(visit) if whole else int(visit[j]))
            leg = self.legs.get(j)
            if leg is None or leg[0] != key:
                wps = self.zones.transit_waypoints(pos[j], lambda t=t: self.grid.hole_mask_2d(t), t, self.v_of(j))
                leg = (key, wps, 0)
            _, wps, i = leg
            if wps is None or i >= len(wps):
                self.legs[j] = leg
                continue                              # unreachable or path used up: the motion's step, clipped
            if out is proposed:
                out = np.array(proposed, dtype=float, copy=True)
            out[j] = self._within_v_max(pos[j], wps[i], j)
            self.legs[j] = (key, wps, i + 1)
        return out


    def _within_v_max(self, p: np.ndarray, q: np.ndarray, j: int = 0) -> np.ndarray:
        """The waypoint ``q`` from ``p``, shortened along the (free) segment by a relative 1e-15 until the step
        is at most agent j's v_max: the waypoints are v_max apart along the path only up to rounding."""
        v_max = self.v_max if isinstance(self.v_max, float) else self.v_max[j]
        return np.array(within_v_max_xy(float(p[0]), float(p[1]), float(q[0]), float(q[1]), v_max))


def transit_lengths(zones: Zones, hole_masks, starts):
    """Free-path lengths (world units) the planner needs as transit times.

    Returns ``(from_start, between)``: ``from_start[j, i]`` the shortest free path from start j to
    hole i+1 (inf if cut off), ``between[i, k]`` the shortest free path from the nearest cell of hole
    i+1 to hole k+1 (0 on the diagonal). Without zones the paths are straight: from_start is the
    distance to the nearest hole cell centre, between the gap between the two holes' cell centres.
    Steps at v_max: ``ceil(length / v_max)`` — the mission's transit takes that many (± one for the
    last partial step and the string-pulling of the 8-grid path).
    """
    masks = [np.asarray(m, dtype=bool) for m in hole_masks]
    starts = np.asarray(starts, dtype=float).reshape(-1, 2)
    m = len(masks)
    from_start = np.full((len(starts), m), np.inf)
    between = np.zeros((m, m))
    space = zones.space
    cy = space.shape[1]
    for i, mask in enumerate(masks, start=1):
        dist, _ = space.distances(mask, key=("hole", i))
        for j, s in enumerate(starts):
            from_start[j, i - 1] = _pulled_length(zones, s, mask, i)
        for k, other in enumerate(masks, start=1):
            if k == i:
                continue
            cells = space._targets(other)
            if not cells.size or not np.isfinite(dist[cells]).any():
                between[k - 1, i - 1] = math.inf
                continue
            c = int(cells[np.argmin(dist[cells])])   # hole k's cell nearest to hole i on the graph
            between[k - 1, i - 1] = _pulled_length(zones, space.centre(c // cy, c % cy), mask, i)
    return from_start, between


def _pulled_length(zones: Zones, point, mask, hole: int) -> float:
    """Length of the string-pulled free path (what the mission walks), inf if cut off."""
    path = zones.free_path(point, mask, hole)
    if path is None:
        return math.inf
    pts = string_pull(path.points, zones)
    return float(np.hypot(*np.diff(pts, axis=0).T).sum()) if len(pts) > 1 else 0.0


class Leash:
    """The way back for an agent that has arrived in its hole and strayed behind a zone.

    An in-hole motion that follows the local deficit (the MPC's) may leave its hole for the deficits
    around it and, beyond a zone, be pulled back along the straight line into the zone's wall, where it
    stays: its plan sees only a straight-line distance to the hole. Such an agent is *astray* when its
    free-path distance to the hole exceeds its straight distance to the hole's nearest cell by more than
    ``slack`` (world units, default 2·v_max: a zone lies between them); it then walks the free
    path back (``Zones.transit_waypoints``, at its own v_max) until the walk ends in the hole, and the
    motion steers it again. Per-agent state; ``step`` keeps it only while the agent is where the walk
    left it (a split group's rows may be other agents next time)."""

    def __init__(self, zones: Zones, grid, v_max, slack: float | None = None):
        self.zones, self.grid = zones, grid
        self.v_max = float(v_max) if np.ndim(v_max) == 0 else tuple(float(v) for v in v_max)
        self.slack = 2.0 * float(np.max(v_max)) if slack is None else float(slack)
        self._fields: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._walks: dict[int, tuple] = {}   # row → (waypoints, next index, where the last step left it)
        self.steps = 0        # agent-steps walked back
        self.walks = 0        # walks begun

    def _field(self, hole: int) -> tuple[np.ndarray, np.ndarray]:
        """(free-path distance per coarse cell of the free space, straight distance per grid cell) to hole."""
        got = self._fields.get(hole)
        if got is None:
            from scipy.ndimage import distance_transform_edt

            mask = self.grid.hole_mask_2d(hole) & ~self.zones.blocked
            dist, _ = self.zones.space.distances(mask, key=("hole", hole))
            straight = distance_transform_edt(~mask, sampling=self.grid.resolution) if mask.any() else \
                np.full(mask.shape, np.inf)
            got = self._fields[hole] = (dist, straight)
        return got

    def astray(self, point: np.ndarray, hole: int) -> bool:
        """Whether an agent at ``point`` is cut off from hole ``hole`` by a zone (see the class docstring)."""
        free_dist, straight = self._field(hole)
        space = self.zones.space
        cx, cy = space.cell_of(point)
        free = float(free_dist[cx * space.shape[1] + cy])
        q = self.grid.cell_index(point)
        d = float(straight[q[0], q[1]])
        return math.isfinite(free) and free > d + self.slack

    def step(self, pos: np.ndarray, proposed: np.ndarray, in_hole, hole: int) -> np.ndarray:
        """``proposed`` (n, 2) with each in-hole agent that is astray moved along its way back instead."""
        out = proposed
        for j in range(len(pos)):
            if not in_hole[j]:
                self._walks.pop(j, None)
                continue
            walk = self._walks.get(j)
            if walk is not None and not np.array_equal(walk[2], pos[j]):
                walk = None
            if walk is None:
                if not self.astray(pos[j], hole):
                    self._walks.pop(j, None)
                    continue
                v = self.v_max if isinstance(self.v_max, float) else self.v_max[j]
                wps = self.zones.transit_waypoints(pos[j], lambda: self.grid.hole_mask_2d(hole), hole, v)
                if wps is None or not len(wps):
                    continue
                walk = (wps, 0, pos[j])
                self.walks += 1
            wps, i, _ = walk
            if out is proposed:
                out = np.array(proposed, dtype=float, copy=True)
            out[j] = wps[i]
            self.steps += 1
            if i + 1 < len(wps):
                self._walks[j] = (wps, i + 1, out[j].copy())
            else:
                self._walks.pop(j, None)
        return out
