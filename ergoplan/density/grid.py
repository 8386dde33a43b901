"""The discretisation of DESIGN.md, fixed so that every number can be checked independently.

- The domain [lower, upper] is a uniform cell-centred grid of cell side ``resolution``; arrays are
  indexed ``[ix, iy]`` and flattened row-major (``c = ix·ny + iy``).
- ρ* is the mixture (eq. 1) at the cell centres, or a raster map rebinned onto the cells (maps.build),
  normalised so that Σ ρ*·dA = 1; no-go zones' cells (``[[nogo]]``) hold ρ* = 0, renormalised.
- A hole is a set of cells (its mask): for a mixture, the cells whose centre lies in the Mahalanobis
  ellipse (x−μ_i)ᵀΣ_i⁻¹(x−μ_i) ≤ r², clipped to the grid; for a map, a component of {ρ* ≥ τ}; zone
  cells never belong to a hole. Ω_2 = ∪X_i, Ω_1 the rest. Membership is a bit mask per cell (bit i−1
  for hole i). ``in_hole`` of a point: the continuous ellipse for a mixture (``hole_kind`` "ellipse"),
  the mask of the cell holding it for a map ("mask").
- A deposit f (eq. 2) is N(μ, Σ^R) at the centres of the cells within ``window`` cells of the cell that
  holds μ, normalised to unit mass on the grid (Σ f·dA = 1). ``window`` = ceil(4σ/resolution + 0.5) per
  axis, so every cell centre within ±4 standard deviations is kept. A mixed team's agents each deposit
  their own kernel: ``kernel_inv_cov`` / ``kernel_window`` stack the team's distinct Σ^R (the first is
  the first start's, ``mass_inv_cov`` / ``window``) and ``agent_kernel[j]`` is listed start j's entry.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import libm
from ..errors import ProblemError
from ..problem import Problem


def gaussian_at(points: np.ndarray, mean, cov) -> np.ndarray:
    """N(mean, cov) density at ``points`` (..., 2)."""
    cov = np.asarray(cov, dtype=float)
    inv = np.linalg.inv(cov)
    d = points - np.asarray(mean, dtype=float)
    q = np.einsum("...i,ij,...j->...", d, inv, d)
    return libm.exp(-0.5 * q) / (2.0 * math.pi * math.sqrt(np.linalg.det(cov)))


def mahalanobis2(points: np.ndarray, mean, cov) -> np.ndarray:
    """(x−μ)ᵀΣ⁻¹(x−μ) at ``points`` (..., 2)."""
    inv = np.linalg.inv(np.asarray(cov, dtype=float))
    d = points - np.asarray(mean, dtype=float)
    return np.einsum("...i,ij,...j->...", d, inv, d)


#: How far above 1 a component's mass, sampled at the cell centres, may lie (clipping to the domain only
#: lowers it; sampling a Gaussian narrower than about half a cell raises it, and its weight with it).
MASS_SAMPLING_TOLERANCE = 0.01


def read_only(a: np.ndarray) -> np.ndarray:
    """A C-contiguous read-only view of ``a`` (of a copy when ``a`` is not contiguous). numba compiles a
    kernel once per argument type, and a read-only array is another type than a writable one: the arrays
    the kernels read keep this one."""
    view = np.ascontiguousarray(a).view()
    view.setflags(write=False)
    return view


#: ``Grid.in_hole`` on a map takes at most this many points (P, 2) in Python numbers, more in numpy.
FEW_POINTS = 16


@dataclass(frozen=True, eq=False)
class Grid:
    """Everything about the domain that never changes during a run (arrays are read-only)."""

    lower: np.ndarray          # (2,) grid units
    resolution: float          # grid units
    shape: tuple[int, int]     # (nx, ny) cells
    rho_star: np.ndarray       # (nx, ny) ρ* at cell centres, Σ ρ*·dA = 1
    hole_mask: np.ndarray      # (nx·ny,) uint64 bit mask of hole membership
    hole_ptr: np.ndarray       # (m+1,) CSR offsets into hole_cells
    hole_cells: np.ndarray     # flat indices of each hole's cells, hole by hole, ascending within a hole
    hole_target: np.ndarray    # (m,) ∫_{X_i} ρ* (mass)
    omega2_target: float       # ∫_{Ω2} ρ* (mass)
    means: np.ndarray          # (m, 2) hole centres
    hole_inv_cov: np.ndarray   # (m, 2, 2) Σ_i⁻¹
    radius: float              # Mahalanobis radius r of the holes
    mass_inv_cov: np.ndarray   # (2, 2) (Σ^R)⁻¹
    window: tuple[int, int]    # deposit half-window, cells per axis
    upper: np.ndarray          # (2,) grid units
    hole_kind: str = "ellipse"  # "ellipse" (mixture) | "mask" (map): what ``in_hole`` tests
    zones: object = None       # maps.zones.Zones (blocked cells, exact obstacles, free space) or None
    kernel_inv_cov: np.ndarray = None   # (n_kernels, 2, 2) the team's distinct (Σ^R_j)⁻¹, [0] = mass_inv_cov
    kernel_window: np.ndarray = None    # (n_kernels, 2) int64 their half-windows, [0] = window
    agent_kernel: np.ndarray = None     # (listed starts,) int64 each start's kernel (0 for every start: one)

    def kernels_of(self, n_agents: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(inv_covs (n_kernels, 2, 2), wx (n_kernels,), wy (n_kernels,), kernel (n_agents,)) for a team
        of the first ``n_agents`` starts: the deposit kernel's arguments (``kernels.deposit_step``), read only.
        Read only whether they are views of the grid's arrays (one kernel) or copies (a mixed team's
        columns): numba compiles the kernels for one array type, so a mixed team adds no compile."""
        kernel = self.agent_kernel[:int(n_agents)]
        if kernel.shape[0] < int(n_agents):   # a grid built for fewer starts than the team: one kernel
            kernel = np.zeros(int(n_agents), dtype=np.int64)
        return (self.kernel_inv_cov, read_only(self.kernel_window[:, 0]),
                read_only(self.kernel_window[:, 1]), read_only(kernel))

    def mass_inv_cov_of(self, n_agents: int) -> np.ndarray:
        """(n_agents, 2, 2) (Σ^R_j)⁻¹ of each agent of the team."""
        inv, _, _, kernel = self.kernels_of(n_agents)
        return inv[kernel]

    @classmethod
    def from_problem(cls, problem: Problem) -> "Grid":
        dom = problem.domain
        nx, ny = dom.shape
        res = dom.resolution
        lower = np.array(dom.lower, dtype=float)
        xs = lower[0] + (np.arange(nx) + 0.5) * res
        ys = lower[1] + (np.arange(ny) + 0.5) * res
        centres = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)

        zones = None
        if problem.map is not None:
            return cls._from_map(problem, lower, res, (nx, ny))
        if problem.nogo:
            from ..maps.build import build_zones
            zones = build_zones(*problem.zone_parts(), dom.lower, dom.upper, (nx, ny), problem.source)

        rho_star = np.zeros((nx, ny))
        for i, comp in enumerate(problem.components):
            density = gaussian_at(centres, comp.mean, comp.cov)
            mass = float(density.sum() * dom.cell_area)
            if not (np.isfinite(mass) and mass >= 1e-3):
                raise ProblemError(problem.source, f"components[{i + 1}].cov",
                                   f"the Gaussian holds {mass:.3g} of its mass on the grid's cell centres, "
                                   f"expected at least 1e-3 (is it narrower than the resolution "
                                   f"{dom.resolution:g}, or outside the domain?)")
            if mass > 1.0 + MASS_SAMPLING_TOLERANCE:   # clipping to the domain only lowers it: this is undersampling
                raise ProblemError(problem.source, f"components[{i + 1}].cov",
                                   f"the Gaussian sampled at the grid's cell centres holds {mass:.3g} of its "
                                   f"mass, expected at most {1.0 + MASS_SAMPLING_TOLERANCE:g}: it is narrower "
                                   f"than the resolution {dom.resolution:g} can represent, and its weight "
                                   f"in rho* would be {mass:.3g} times too large; widen the cov or refine "
                                   f"domain.resolution")
            rho_star += comp.weight * density
        rho_star /= rho_star.sum() * dom.cell_area
        if zones is not None:
            from ..maps.nogo import mask_density
            rho_star = mask_density(rho_star, zones.blocked, dom.cell_area, problem.source)

        r2 = problem.holes.radius ** 2
        cells = []
        for i, comp in enumerate(problem.components):
            inside = np.flatnonzero((mahalanobis2(centres, comp.mean, comp.cov) <= r2).ravel())
            if inside.size == 0:   # no cell can hold it: the team could never deposit in it
                raise ProblemError(problem.source, f"components[{i + 1}]",
                                   f"its hole (Mahalanobis radius {problem.holes.radius:g} around "
                                   f"{list(comp.mean)}) contains no cell centre of the grid (resolution "
                                   f"{dom.resolution:g}), expected at least one: refine domain.resolution "
                                   f"or widen holes.radius / the cov")
            if zones is not None:   # zone cells belong to no hole (zones.check: not all of one)
                inside = inside[~zones.blocked.ravel()[inside]]
            cells.append(inside)
        if zones is not None:
            zones.check([_mask_of(c, (nx, ny)) for c in cells], problem.starts(), problem.source)
        return cls._assemble(problem, lower, res, (nx, ny), rho_star, cells, problem.means, problem.covs,
                             "ellipse", zones)

    @classmethod
    def _from_map(cls, problem: Problem, lower, res, shape) -> "Grid":
        """A raster map's grid: ρ* and the hole masks as the loader built them (maps.build)."""
        m = problem.map
        cells = [np.flatnonzero(h.mask.ravel()) for h in m.holes.holes]
        return cls._assemble(problem, lower, res, shape, np.asarray(m.rho_star, dtype=float), cells,
                             m.means, m.covs, "mask", m.zones)

    @classmethod
    def _assemble(cls, problem: Problem, lower, res, shape, rho_star, cells, means, covs_holes, kind, zones) -> "Grid":
        dom = problem.domain
        nx, ny = shape
        mask = np.zeros(nx * ny, dtype=np.uint64)
        ptr = [0]
        for i, inside in enumerate(cells):
            mask[inside] |= np.uint64(1) << np.uint64(i)
            ptr.append(ptr[-1] + inside.size)
        hole_cells = np.concatenate(cells).astype(np.int64)
        flat_rho = rho_star.ravel()
        hole_target = np.array([flat_rho[c].sum() * dom.cell_area for c in cells])
        omega2_target = float(flat_rho[mask != 0].sum() * dom.cell_area)

        covs = [tuple(map(tuple, c)) for c in problem.agents.mass_cov_of(len(problem.agents.start))]
        distinct = [tuple(map(tuple, np.array(problem.agents.mass_cov, dtype=float)))]
        for c in covs:
            if c not in distinct:
                distinct.append(c)
        agent_kernel = np.array([distinct.index(c) for c in covs], dtype=np.int64)

        def window_of(mass_cov):   # ±4σ, and never wider than the grid itself
            return tuple(int(min(math.ceil(4.0 * math.sqrt(mass_cov[a, a]) / res + 0.5), (nx, ny)[a]))
                         for a in (0, 1))
        stack = np.array(distinct, dtype=float)
        mass_cov = stack[0]
        window = window_of(mass_cov)
        grid = cls(
            lower=lower, resolution=float(res), shape=(nx, ny), rho_star=rho_star, hole_mask=mask,
            hole_ptr=np.array(ptr, dtype=np.int64), hole_cells=hole_cells, hole_target=hole_target,
            omega2_target=omega2_target, means=np.array(means, dtype=float), hole_inv_cov=np.linalg.inv(covs_holes),
            radius=float(problem.holes.radius), mass_inv_cov=np.linalg.inv(mass_cov), window=window,
            upper=lower + np.array([nx, ny]) * res, hole_kind=kind, zones=zones,
            kernel_inv_cov=np.ascontiguousarray([np.linalg.inv(c) for c in stack]),
            kernel_window=np.array([window_of(c) for c in stack], dtype=np.int64), agent_kernel=agent_kernel,
        )
        for arr in (grid.lower, grid.rho_star, grid.hole_mask, grid.hole_ptr, grid.hole_cells,
                    grid.hole_target, grid.means, grid.hole_inv_cov, grid.mass_inv_cov, grid.upper,
                    grid.kernel_inv_cov, grid.kernel_window, grid.agent_kernel):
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

    def hole_mask_2d(self, hole: int) -> np.ndarray:
        """(nx, ny) bool, read-only: the cells of hole ``hole`` (1-based). Made once per grid and hole (a
        look-ahead's clones ask for it at every transit they begin; on a million-cell map it costs ms)."""
        masks = self.__dict__.get("_hole_masks")
        if masks is None:
            masks = {}
            object.__setattr__(self, "_hole_masks", masks)   # a cache, not a field: frozen otherwise
        mask = masks.get(hole)
        if mask is None:
            bit = (self.hole_mask >> np.uint64(hole - 1)) & np.uint64(1)
            mask = masks[hole] = read_only(bit.astype(bool).reshape(self.shape))
        return mask

    def __getstate__(self):
        """Pickled (a sweep's or the report's workers) without the masks' cache: each process makes its own."""
        state = dict(self.__dict__)
        state.pop("_hole_masks", None)
        return state

    def cell_index(self, points: np.ndarray) -> np.ndarray:
        """(..., 2) int64: the (ix, iy) of the cell holding each point (..., 2), clamped to the grid (a point
        on or past an edge counts for the edge cell)."""
        q = np.floor((np.asarray(points, dtype=float) - self.lower) / self.resolution).astype(np.int64)
        return np.clip(q, 0, np.array(self.shape) - 1)

    def in_hole(self, points: np.ndarray, hole: int) -> np.ndarray:
        """Whether each point (..., 2) lies in hole ``hole`` (1-based): in its (continuous) ellipse for
        a mixture, in one of its cells for a map (points on the domain's edge count for the edge cell)."""
        p = np.asarray(points, dtype=float)
        if self.hole_kind == "mask":
            if p.ndim == 2 and len(p) <= FEW_POINTS:
                return self._in_mask_hole_few(p, hole)
            q = np.floor((p - self.lower) / self.resolution).astype(np.int64)
            inside = np.all((p >= self.lower) & (p <= self.upper), axis=-1)
            ix = np.clip(q[..., 0], 0, self.shape[0] - 1)
            iy = np.clip(q[..., 1], 0, self.shape[1] - 1)
            bits = (self.hole_mask[ix * self.shape[1] + iy] >> np.uint64(hole - 1)) & np.uint64(1)
            return inside & bits.astype(bool)
        d = p - self.means[hole - 1]
        q = (d @ self.hole_inv_cov[hole - 1]) * d
        return q.sum(axis=-1) <= self.radius * self.radius

    def _in_mask_hole_few(self, p: np.ndarray, hole: int) -> np.ndarray:
        """``in_hole`` of a map for a few points (P, 2) (a team's positions, at every step of a visit), in
        Python numbers: numpy's calls on a (3, 2) array cost more than the arithmetic. The same operations:
        the cell floor((p − lower) / resolution) clamped to the grid, the hole's bit, and the point within
        [lower, upper] (a point outside, NaN included, is in no hole)."""
        (lx, ly), (ux, uy) = self.lower.tolist(), self.upper.tolist()
        res, (nx, ny), shift = self.resolution, self.shape, hole - 1
        out = np.zeros(len(p), dtype=bool)
        for j, (x, y) in enumerate(p.tolist()):
            if lx <= x <= ux and ly <= y <= uy:
                ix = min(max(math.floor((x - lx) / res), 0), nx - 1)
                iy = min(max(math.floor((y - ly) / res), 0), ny - 1)
                out[j] = (int(self.hole_mask[ix * ny + iy]) >> shift) & 1 == 1
        return out

    def region_labels(self) -> np.ndarray:
        """(nx·ny,) disjoint region label per cell: 0 for Ω_1, else the lowest hole holding it."""
        labels = np.zeros(self.n_cells, dtype=np.int64)
        for i in range(self.n_holes, 0, -1):
            labels[self.hole_cell_indices(i)] = i
        return labels

    def clipped_holes(self) -> list[int]:
        """Holes (1-based) whose ellipse crosses the domain boundary (and is clipped to the grid); a
        map's holes are cells of the grid, never clipped."""
        if self.hole_kind == "mask":
            return []
        out = []
        for i in range(self.n_holes):
            half = self.radius * np.sqrt(np.diag(np.linalg.inv(self.hole_inv_cov[i])))  # bounding box
            if np.any(self.means[i] - half < self.lower) or np.any(self.means[i] + half > self.upper):
                out.append(i + 1)
        return out

    # -- no-go zones ------------------------------------------------------------------------------
    def transit_lengths(self, starts) -> tuple[np.ndarray, np.ndarray]:
        """The planner's transit lengths (grid units): ``(from_start (N, m), between (m, m))``, the
        shortest free path from each start to each hole and from the nearest cell of hole i to hole k
        (``maps.zones.transit_lengths``). Without zones: straight lines between cell centres.
        Transit steps at v_max are ceil(length / v_max)."""
        masks = [self.hole_mask_2d(i) for i in range(1, self.n_holes + 1)]
        if self.zones is not None:
            from ..maps.zones import transit_lengths
            return transit_lengths(self.zones, masks, starts)
        from scipy.spatial import cKDTree
        xs, ys = self.centres()
        pts = [np.stack([xs[ix], ys[iy]], axis=1) for ix, iy in (np.nonzero(m) for m in masks)]
        trees = [cKDTree(p) for p in pts]
        starts = np.asarray(starts, dtype=float).reshape(-1, 2)
        from_start = np.array([[t.query(s)[0] for t in trees] for s in starts])
        between = np.array([[0.0 if i == k else float(trees[k].query(pts[i])[0].min()) for k in range(len(pts))]
                            for i in range(len(pts))])
        return from_start, between


def _mask_of(flat_cells: np.ndarray, shape) -> np.ndarray:
    m = np.zeros(shape[0] * shape[1], dtype=bool)
    m[flat_cells] = True
    return m.reshape(shape)
