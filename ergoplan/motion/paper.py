"""The paper's motion laws (Section V) for the whole team, one compiled step.

- transit: straight at the target hole's mean, step min(v_max, distance) — never past it;
- in the hole: nearest point (eqs. 10–11, g = nearest centre of a target-hole cell with φ_k < 0),
  gradient (eq. 12, descent direction −∇φ_k) or combined (eqs. 13–14, r = ρ_k/(ρ_k + ρ*) at the agent),
  always at v_max as the paper writes them.
Positions are clipped to the domain, which only shortens a step.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..density.kernels import grad_phi_at, nearest_deficit, value_at

LAWS = {"nearest": 0, "gradient": 1, "combined": 2}
LAW_NEAREST, LAW_GRADIENT, LAW_COMBINED = 0, 1, 2


# ---------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def paper_step(S, rs, M, positions, in_hole, target_mean, cells, law, v_max,
               lx, ly, ux, uy, res, nx, ny, out):
    """Next positions of all agents. In transit: straight at the target mean, step min(v_max, dist).
    In the hole: the nearest (10–11), gradient (12, descent −∇φ) or combined (13–14) law at v_max."""
    for j in range(positions.shape[0]):
        px, py = positions[j, 0], positions[j, 1]
        sx, sy = 0.0, 0.0
        if not in_hole[j]:
            dx, dy = target_mean[0] - px, target_mean[1] - py
            dist = math.sqrt(dx * dx + dy * dy)
            if dist > 0.0:
                step = min(v_max, dist)
                sx, sy = step * dx / dist, step * dy / dist
        else:
            nxd, nyd = 0.0, 0.0
            if law != LAW_GRADIENT:
                gx, gy = nearest_deficit(S, rs, M, cells, px, py, lx, ly, res, ny)
                if math.isnan(gx):  # hole has no deficit left: hold at its centre
                    gx, gy = target_mean[0], target_mean[1]
                dx, dy = gx - px, gy - py
                dist = math.sqrt(dx * dx + dy * dy)
                if dist > 0.0:
                    nxd, nyd = dx / dist, dy / dist
            gxd, gyd = 0.0, 0.0
            if law != LAW_NEAREST:
                gx, gy = grad_phi_at(S, rs, M, px, py, lx, ly, res, nx, ny)
                gn = math.sqrt(gx * gx + gy * gy)
                if gn > 0.0:
                    gxd, gyd = -gx / gn, -gy / gn
            if law == LAW_NEAREST:
                r = 1.0
            elif law == LAW_GRADIENT:
                r = 0.0
            else:  # eq. 14
                rho = value_at(S, rs, M, px, py, lx, ly, res, nx, ny, 0)
                rho_star = value_at(S, rs, M, px, py, lx, ly, res, nx, ny, 1)
                r = rho / (rho + rho_star) if rho + rho_star > 0.0 else 1.0
            sx = v_max * (r * nxd + (1.0 - r) * gxd)
            sy = v_max * (r * nyd + (1.0 - r) * gyd)
            norm = math.sqrt(sx * sx + sy * sy)
            if norm > v_max:  # rounding guard: a convex blend of unit vectors
                sx, sy = sx * v_max / norm, sy * v_max / norm
        ox, oy = min(max(px + sx, lx), ux), min(max(py + sy, ly), uy)
        # p + s rounds to the nearest float: the move made may exceed v_max by an ulp; shorten it until not
        while math.sqrt((ox - px) * (ox - px) + (oy - py) * (oy - py)) > v_max:
            sx, sy = sx * (1.0 - 1e-15), sy * (1.0 - 1e-15)
            ox, oy = min(max(px + sx, lx), ux), min(max(py + sy, ly), uy)
        out[j, 0] = ox
        out[j, 1] = oy
    return out


class PaperMotion:
    """The paper's laws as a motion model: ``step(ledger, positions, in_hole, target)``."""

    name = "paper"
    stateful = False   # each step reads only the ledger and the positions: a mission with it can be cloned

    def __init__(self, grid, v_max: float, law: str = "combined"):
        if law not in LAWS:
            raise ValueError(f"law must be one of {', '.join(LAWS)}, got {law!r}")
        self.grid = grid
        self.v_max = float(v_max)
        self.law = law
        self._law = LAWS[law]
        self._geometry = (float(grid.lower[0]), float(grid.lower[1]), float(grid.upper[0]), float(grid.upper[1]),
                          float(grid.resolution), int(grid.shape[0]), int(grid.shape[1]))
        self._holes = {}   # target → (mean, cells), read once

    def stats(self) -> dict:
        return {}

    def _hole(self, target: int):
        hole = self._holes.get(target)
        if hole is None:
            g = self.grid
            hole = self._holes[target] = (g.means[target - 1], g.hole_cell_indices(target))
        return hole

    def step(self, ledger, positions: np.ndarray, in_hole: np.ndarray, target) -> np.ndarray:
        """Next (N, 2) positions; ``in_hole[j]`` says agent j has reached its target hole: ``target``
        (1-based), the team's, or an (N,) array of each agent's (a split team; agents move independently,
        so each group sharing a hole takes the same compiled step)."""
        lx, ly, ux, uy, res, nx, ny = self._geometry
        S, rho_star, M = ledger.kernel_view()
        if np.ndim(target) == 0:
            mean, cells = self._hole(int(target))
            return paper_step(S, rho_star, M, positions, in_hole, mean, cells, self._law,
                              self.v_max, lx, ly, ux, uy, res, nx, ny, np.empty_like(positions))
        out = np.empty_like(positions)
        for hole in np.unique(target):
            group = np.flatnonzero(target == hole)
            mean, cells = self._hole(int(hole))
            out[group] = paper_step(S, rho_star, M, np.ascontiguousarray(positions[group]), in_hole[group], mean,
                                    cells, self._law, self.v_max, lx, ly, ux, uy, res, nx, ny,
                                    np.empty((len(group), 2)))
        return out
