"""Sweeps of Ω1, the background outside every hole: routes for the planned split's agents (issue 36).

Where ρ* keeps mass outside the holes (a raster's faint background: ``sar_map``'s holes hold 80 %), an
in-hole motion serves it only at its hole's edge, where the same few cells are filled again and again,
and the rest of Ω1 stays empty. A deposit helps there only on fresh ground: Ω1's density is so low that
one deposit already exceeds it (on ``sar_map`` at K = 5,000 the kernel's peak is twice ρ*). So Ω1 is
served by sweeps: parallel lanes over its least-filled part, at full speed, W apart, W chosen so that
one pass lays about ρ*'s mass at the horizon (one deposit per W·v_max of ground: W = 1/(ρ̄*·M_K·v_max),
at least two σ of the deposit kernel).

Ω1 is cut into square tiles; a tile's worth is its Ω1 deficit Σ_c max(ρ*_c·M − S_c, 0)·dA (deposits) per
step of the excursion (the way there, the lanes, the way back to the hole). The route is the way there
(straight, where free), then the tile's lanes, boustrophedon, each lane's runs of free Ω1 cells joined
where the straight join is free — so no step of the route enters a zone or crosses one — walked at the
agent's own v_max (``maps.nogo.waypoints``). The route ends where the lanes end; the agent's transit back
to its hole is the usual one (the free path with zones).

Units: grid (world) units, steps; masses as deposits (counts)."""
from __future__ import annotations

import math

import numpy as np


class BackgroundSweeps:
    """The tiles of Ω1 of one grid and the sweep routes over them (see the module docstring).

    ``tile``: the tile's side (grid units; default 2·v_max: a short excursion, a few hundred deposits'
    worth at most, so that the sweep goes where Ω1 lacks most and the agent is soon back — on sar_map 1, 2,
    4 and 8·v_max gave ΣV 2,705 / 2,675 / 2,709 / 2,951 at K = 5,000); ``horizon_M``: the deposit count at
    the horizon, M_K = N·(K + 1)."""

    def __init__(self, grid, v_max: float, sigma: float, horizon_M: float, tile: float | None = None):
        self.grid = grid
        self.v_max, self.sigma, self.M_K = float(v_max), float(sigma), float(horizon_M)
        self.tile = 2.0 * self.v_max if tile is None else float(tile)
        res = grid.resolution
        zones = getattr(grid, "zones", None)
        self.zones = zones
        free = np.ones(grid.shape, dtype=bool) if zones is None else ~np.asarray(zones.blocked)
        labels = grid.region_labels().reshape(grid.shape)
        #: Ω1's free cells with ρ* > 0: what a sweep is for
        self.omega1 = (labels == 0) & free & (grid.rho_star > 0)
        n = max(1, int(round(self.tile / res)))             # cells per tile side
        self.n = n
        nx, ny = grid.shape
        self.tiles_x, self.tiles_y = math.ceil(nx / n), math.ceil(ny / n)
        self._cells: list[tuple[int, int]] = []            # (tx, ty) of the tiles holding Ω1 cells
        for tx in range(self.tiles_x):
            for ty in range(self.tiles_y):
                if self.omega1[tx * n:(tx + 1) * n, ty * n:(ty + 1) * n].any():
                    self._cells.append((tx, ty))

    def deficits(self, ledger) -> np.ndarray:
        """(T,) each tile's Ω1 deficit Σ_c max(ρ*_c·M − S_c, 0)·dA, in deposits."""
        S = ledger.deposits
        short = np.where(self.omega1, np.maximum(self.grid.rho_star * ledger.M - S, 0.0), 0.0) * self.grid.cell_area
        n = self.n
        return np.array([short[tx * n:(tx + 1) * n, ty * n:(ty + 1) * n].sum() for tx, ty in self._cells])

    def lane_spacing(self, tile: int) -> float:
        """W (grid units) for tile ``tile``: one pass lays ρ*'s mass at the horizon, at least 2σ apart."""
        tx, ty = self._cells[tile]
        n = self.n
        block = self.omega1[tx * n:(tx + 1) * n, ty * n:(ty + 1) * n]
        rho = float(self.grid.rho_star[tx * n:(tx + 1) * n, ty * n:(ty + 1) * n][block].mean())
        W = 1.0 / max(rho * self.M_K * self.v_max, 1e-300)
        return float(min(max(W, 2.0 * self.sigma), self.tile))

    def lanes(self, tile: int, start: np.ndarray) -> np.ndarray:
        """(P, 2) the tile's lanes as a free polyline from the tile corner nearest ``start``: rows W apart
        (along x), each row's runs of Ω1 cells, boustrophedon; a join that would meet a zone ends the
        route there."""
        g = self.grid
        res = g.resolution
        tx, ty = self._cells[tile]
        n = self.n
        x0, y0 = g.lower[0] + tx * n * res, g.lower[1] + ty * n * res
        x1 = min(x0 + n * res, g.upper[0])
        y1 = min(y0 + n * res, g.upper[1])
        W = self.lane_spacing(tile)
        rows = np.arange(y0 + 0.5 * W, y1, W)
        if start[1] > 0.5 * (y0 + y1):
            rows = rows[::-1]
        east = start[0] <= 0.5 * (x0 + x1)
        pts: list[np.ndarray] = []
        xs = g.lower[0] + (np.arange(tx * n, min((tx + 1) * n, g.shape[0])) + 0.5) * res
        for y in rows:
            iy = min(int((y - g.lower[1]) / res), g.shape[1] - 1)
            col = self.omega1[tx * n:tx * n + len(xs), iy]
            runs = _runs(col)
            segs = [(xs[a], xs[b - 1]) for a, b in runs]
            if not east:
                segs = [(b, a) for a, b in reversed(segs)]
            for a, b in segs:
                for q in (np.array([a, y]), np.array([b, y])):
                    if pts and self._blocked(pts[-1], q):
                        return np.array(pts)
                    pts.append(q)
            east = not east
        return np.array(pts) if pts else np.zeros((0, 2))

    def _blocked(self, p: np.ndarray, q: np.ndarray) -> bool:
        return self.zones is not None and bool(self.zones.segments_blocked(p[None], q[None])[0])

    def route(self, ledger, start: np.ndarray, back_to: np.ndarray, v_max: float | None = None,
              max_steps: int | None = None) -> np.ndarray | None:
        """Positions after each step (L, 2) of the best sweep from ``start``: the way to the tile of largest
        Ω1 deficit per excursion step (the way there straight and free, the lanes, the way from the lanes'
        end to ``back_to``), then its lanes; at most ``max_steps`` steps. None: no tile worth a sweep."""
        from ..maps.nogo import waypoints

        v = self.v_max if v_max is None else float(v_max)
        if not self._cells:
            return None
        D = self.deficits(ledger)
        start = np.asarray(start, dtype=float)
        res = self.grid.resolution
        best, best_score = None, 0.0
        order = np.argsort(-D, kind="stable")
        for t in order[:64]:                                # the 64 emptiest tiles are enough to rank
            if D[t] <= 0.0:
                break
            tx, ty = self._cells[t]
            centre = self.grid.lower + (np.array([tx, ty]) + 0.5) * self.n * res
            there = float(np.linalg.norm(centre - start))
            lane_steps = (self.tile / self.lane_spacing(t)) * self.tile / v
            steps = there / v + lane_steps + float(np.linalg.norm(centre - back_to)) / v
            score = min(float(D[t]), lane_steps) / max(steps, 1.0)   # deposits a pass can lay, per step
            if score > best_score and not self._blocked(start, centre):
                best, best_score = int(t), score
        if best is None:
            return None
        lanes = self.lanes(best, start)
        if len(lanes) == 0 or self._blocked(start, lanes[0]):
            return None
        wps = waypoints(np.vstack([start[None], lanes]), v, self.zones, pull=False)
        if max_steps is not None:
            wps = wps[:max(int(max_steps), 0)]
        if len(wps) == 0:
            return None
        wps.setflags(write=False)
        return wps


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[(a, b)]: the runs of True in ``mask`` (1-D), b exclusive."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))
