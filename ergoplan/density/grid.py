"""The discretisation of DESIGN.md, fixed so that every number can be checked independently.

- The domain [lower, upper] is a uniform cell-centred grid of cell side ``resolution``; arrays are
  indexed ``[ix, iy]`` and flattened row-major (``c = ix·ny + iy``).
- ρ* is the mixture (eq. 1) at the cell centres, normalised so that Σ ρ*·dA = 1.
- Hole X_i is the Mahalanobis ellipse (x−μ_i)ᵀΣ_i⁻¹(x−μ_i) ≤ r², clipped to the grid; Ω_2 = ∪X_i,
  Ω_1 the rest. Membership is a bit mask per cell (bit i−1 for hole i).
- A deposit f (eq. 2) is N(μ, Σ^R) at the centres of the cells within ``window`` cells of the cell that
  holds μ, normalised to unit mass on the grid (Σ f·dA = 1). ``window`` = ceil(4σ/resolution + 0.5) per
  axis, so every cell centre within ±4 standard deviations is kept.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ProblemError
from ..problem import Problem


def gaussian_at(points: np.ndarray, mean, cov) -> np.ndarray:
    """N(mean, cov) density at ``points`` (..., 2)."""
    cov = np.asarray(cov, dtype=float)
    inv = np.linalg.inv(cov)
    d = points - np.asarray(mean, dtype=float)
    q = np.einsum("...i,ij,...j->...", d, inv, d)
    return np.exp(-0.5 * q) / (2.0 * math.pi * math.sqrt(np.linalg.det(cov)))


def mahalanobis2(points: np.ndarray, mean, cov) -> np.ndarray:
    """(x−μ)ᵀΣ⁻¹(x−μ) at ``points`` (..., 2)."""
    inv = np.linalg.inv(np.asarray(cov, dtype=float))
    d = points - np.asarray(mean, dtype=float)
    return np.einsum("...i,ij,...j->...", d, inv, d)


@dataclass(frozen=True, eq=False)
class Grid:
    """Everything about the domain that never changes during a run (arrays are read-only)."""

    lower: np.ndarray          # (2,) grid units
    resolution: float          # grid units
    shape: tuple[int, int]     # (nx, ny) cells
    rho_star: np.ndarray       # (nx, ny) ρ* at cell centres, Σ ρ*·dA = 1
    hole_mask: np.ndarray      # (nx·ny,) uint64 bit mask of hole membership
    hole_ptr: np.ndarray       # (m+1,) CSR offsets into hole_cells
    hole_cells: np.ndarray     # flat indices of each hole's cells, hole by hole
    hole_target: np.ndarray    # (m,) ∫_{X_i} ρ* (mass)
    omega2_target: float       # ∫_{Ω2} ρ* (mass)
    means: np.ndarray          # (m, 2) hole centres
    hole_inv_cov: np.ndarray   # (m, 2, 2) Σ_i⁻¹
    radius: float              # Mahalanobis radius r of the holes
    mass_inv_cov: np.ndarray   # (2, 2) (Σ^R)⁻¹
    window: tuple[int, int]    # deposit half-window, cells per axis
    upper: np.ndarray          # (2,) grid units

    @classmethod
    def from_problem(cls, problem: Problem) -> "Grid":
        dom = problem.domain
        nx, ny = dom.shape
        res = dom.resolution
        lower = np.array(dom.lower, dtype=float)
        xs = lower[0] + (np.arange(nx) + 0.5) * res
        ys = lower[1] + (np.arange(ny) + 0.5) * res
        centres = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)

        rho_star = np.zeros((nx, ny))
        for i, comp in enumerate(problem.components):
            density = gaussian_at(centres, comp.mean, comp.cov)
            mass = float(density.sum() * dom.cell_area)
            if not (np.isfinite(mass) and mass >= 1e-3):
                raise ProblemError(problem.source, f"components[{i + 1}].cov",
                                   f"the Gaussian holds {mass:.3g} of its mass on the grid's cell centres, "
                                   f"expected at least 1e-3 (is it narrower than the resolution "
                                   f"{dom.resolution:g}, or outside the domain?)")
            rho_star += comp.weight * density
        rho_star /= rho_star.sum() * dom.cell_area

        r2 = problem.holes.radius ** 2
        mask = np.zeros(nx * ny, dtype=np.uint64)
        ptr, cells = [0], []
        for i, comp in enumerate(problem.components):
            inside = np.flatnonzero((mahalanobis2(centres, comp.mean, comp.cov) <= r2).ravel())
            if inside.size == 0:   # no cell can hold it: the team could never deposit in it
                raise ProblemError(problem.source, f"components[{i + 1}]",
                                   f"its hole (Mahalanobis radius {problem.holes.radius:g} around "
                                   f"{list(comp.mean)}) contains no cell centre of the grid (resolution "
                                   f"{dom.resolution:g}), expected at least one: refine domain.resolution "
                                   f"or widen holes.radius / the cov")
            mask[inside] |= np.uint64(1) << np.uint64(i)
            cells.append(inside)
            ptr.append(ptr[-1] + inside.size)
        hole_cells = np.concatenate(cells).astype(np.int64)
        flat_rho = rho_star.ravel()
        hole_target = np.array([flat_rho[c].sum() * dom.cell_area for c in cells])
        omega2_target = float(flat_rho[mask != 0].sum() * dom.cell_area)

        mass_cov = np.array(problem.agents.mass_cov, dtype=float)
        # ±4σ, and never wider than the grid itself
        window = tuple(int(min(math.ceil(4.0 * math.sqrt(mass_cov[a, a]) / res + 0.5), (nx, ny)[a]))
                       for a in (0, 1))
        grid = cls(
            lower=lower, resolution=float(res), shape=(nx, ny), rho_star=rho_star, hole_mask=mask,
            hole_ptr=np.array(ptr, dtype=np.int64), hole_cells=hole_cells, hole_target=hole_target,
            omega2_target=omega2_target, means=problem.means, hole_inv_cov=np.linalg.inv(problem.covs),
            radius=float(problem.holes.radius), mass_inv_cov=np.linalg.inv(mass_cov), window=window,
            upper=lower + np.array([nx, ny]) * res,
        )
        for arr in (grid.lower, grid.rho_star, grid.hole_mask, grid.hole_ptr, grid.hole_cells,
                    grid.hole_target, grid.means, grid.hole_inv_cov, grid.mass_inv_cov, grid.upper):
            arr.setflags(write=False)
        return grid

    # -- geometry -------------------------------------------------------------------------------
    @property
    def n_cells(self) -> int:
        return self.shape[0] * self.shape[1]

    @property
    def cell_area(self) -> float:
        return self.resolution * self.resolution

    @property
    def n_holes(self) -> int:
        return len(self.hole_target)

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Cell-centre coordinates along x (nx,) and y (ny,)."""
        xs = self.lower[0] + (np.arange(self.shape[0]) + 0.5) * self.resolution
        ys = self.lower[1] + (np.arange(self.shape[1]) + 0.5) * self.resolution
        return xs, ys

    def hole_cell_indices(self, hole: int) -> np.ndarray:
        """Flat cell indices of hole ``hole`` (1-based)."""
        return self.hole_cells[self.hole_ptr[hole - 1]:self.hole_ptr[hole]]

    def in_hole(self, points: np.ndarray, hole: int) -> np.ndarray:
        """Whether each point (..., 2) lies in the (continuous) ellipse of hole ``hole`` (1-based)."""
        p = np.asarray(points, dtype=float)
        d = p - self.means[hole - 1]
        q = (d @ self.hole_inv_cov[hole - 1]) * d
        return q.sum(axis=-1) <= self.radius * self.radius

    def region_labels(self) -> np.ndarray:
        """(nx·ny,) disjoint region label per cell: 0 for Ω_1, else the lowest hole holding it."""
        labels = np.zeros(self.n_cells, dtype=np.int64)
        for i in range(self.n_holes, 0, -1):
            labels[self.hole_cell_indices(i)] = i
        return labels

    def clipped_holes(self) -> list[int]:
        """Holes (1-based) whose ellipse crosses the domain boundary (and is clipped to the grid)."""
        out = []
        for i in range(self.n_holes):
            half = self.radius * np.sqrt(np.diag(np.linalg.inv(self.hole_inv_cov[i])))  # bounding box
            if np.any(self.means[i] - half < self.lower) or np.any(self.means[i] + half > self.upper):
                out.append(i + 1)
        return out
