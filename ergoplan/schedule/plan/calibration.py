"""What the measured ledger says about the plan's model: the ρ* mass of each region, the geometric
prior of each hole's fill efficiency η_i, and the calibration learnt visit by visit (η_i pooled behind
that prior, the spill ζ of the first transit steps, the measured transit times per hole pair)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ... import libm


def region_targets(grid) -> np.ndarray:
    """(m+1,) ρ* mass of Ω_1 (index 0) and of each hole's disjoint region (``Grid.region_labels``)."""
    return np.bincount(grid.region_labels(), grid.rho_star.ravel() * grid.cell_area, grid.n_holes + 1)


def region_areas(grid) -> np.ndarray:
    """(m+1,) effective area of ρ* over Ω_1 (index 0) and each hole's region, (∫_r ρ*)²/∫_r ρ*² (grid units²):
    the region's area where ρ* is uniform over it, less where ρ* peaks (a Gaussian's: 4π·√det Σ)."""
    labels, rs = grid.region_labels(), grid.rho_star.ravel()
    m = grid.n_holes + 1
    s1, s2 = np.bincount(labels, rs, m), np.bincount(labels, rs * rs, m)
    return np.where(s2 > 0, s1 * s1 / np.maximum(s2, 1e-300), 1.0) * grid.cell_area


def team_kernel_area(agents, n_agents: int) -> float:
    """The team's deposit kernel's effective area 4π·√det Σ^R (grid units²), a mixed team's mean over its
    first ``n_agents``."""
    covs = agents.mass_cov_of(n_agents)
    return float(np.mean([4.0 * np.pi * np.sqrt(np.linalg.det(c)) for c in covs]))


def fill_efficiency_prior(grid, mass_cov) -> np.ndarray:
    """(m,) geometric prior of η_i: the share of a deposit N(x, Σ^R) that lands in X_i when x is drawn
    from ρ* on X_i (the best an in-hole law spreading mass like ρ* could do)."""
    sig = np.sqrt(np.diag(np.asarray(mass_cov, dtype=float))) / grid.resolution
    rs = grid.rho_star.ravel()
    eta = np.zeros(grid.n_holes)
    for i in range(1, grid.n_holes + 1):
        ind = np.zeros(grid.n_cells)
        cells = grid.hole_cell_indices(i)
        ind[cells] = 1.0
        blurred = libm.gaussian_filter(ind.reshape(grid.shape), sig, mode="constant").ravel()
        w = rs[cells]
        eta[i - 1] = float((blurred[cells] * w).sum() / max(w.sum(), 1e-300))
    return np.clip(eta, 0.05, 1.0)


def team_fill_efficiency_prior(grid, agents, n_agents: int) -> np.ndarray:
    """(m,) ``fill_efficiency_prior`` of a team (``problem.Agents``, its first ``n_agents``): of its one
    Σ^R, or for a mixed team's kernels the mean over its agents (each makes one deposit a step)."""
    if not agents.mixed_kernel(n_agents):
        return fill_efficiency_prior(grid, agents.mass_cov)
    return np.mean([fill_efficiency_prior(grid, c) for c in agents.mass_cov_of(n_agents)], axis=0)


@dataclass
class Calibration:
    """The model's calibration: fill efficiency per hole (pooled ratio of hole mass gained to team
    dwell steps, behind ``prior_weight`` steps of the prior), ζ, and the measured transit times per
    hole pair (the geometry's until a pair is measured). Masses in team-step units, times in steps."""

    eta_prior: np.ndarray
    prior_weight: float
    transit_geometry: np.ndarray
    gained: np.ndarray = None      # (m,) Σ hole mass gained in dwell (team-step units)
    dwelt: np.ndarray = None       # (m,) Σ team-mean dwell steps
    left: float = 0.0              # Σ mass the transits left in the hole being left
    transited: float = 0.0         # Σ team-mean transit steps that left a hole
    transit_sum: np.ndarray = None
    transit_n: np.ndarray = None

    def __post_init__(self):
        m = len(self.eta_prior)
        self.gained = np.zeros(m) if self.gained is None else self.gained
        self.dwelt = np.zeros(m) if self.dwelt is None else self.dwelt
        self.transit_sum = np.zeros((m, m)) if self.transit_sum is None else self.transit_sum
        self.transit_n = np.zeros((m, m)) if self.transit_n is None else self.transit_n

    @property
    def eta(self) -> np.ndarray:
        w = self.prior_weight
        return np.clip((self.eta_prior * w + self.gained) / (w + self.dwelt), 0.05, 1.0)

    @property
    def zeta(self) -> float:
        return float(np.clip(self.left / self.transited, 0.0, 0.5)) if self.transited > 0 else 0.0

    @property
    def transit(self) -> np.ndarray:
        measured = self.transit_sum / np.maximum(self.transit_n, 1)
        return np.where(self.transit_n > 0, measured, self.transit_geometry)

    def observe(self, hole: int, previous: int, transit: float, dwell: float, dZ: np.ndarray) -> None:
        """One finished visit to ``hole`` (from ``previous``, 0 = the starts): team-mean transit and
        dwell steps and the change of every region's team-step mass over the visit."""
        if dwell > 0:
            left = self.zeta * transit if previous == hole else 0.0
            self.gained[hole - 1] += max(dZ[hole] - left, 0.0)
            self.dwelt[hole - 1] += dwell
        if previous > 0 and previous != hole and transit > 0:
            self.left += max(dZ[previous], 0.0)
            self.transited += transit
            self.transit_sum[previous - 1, hole - 1] += transit
            self.transit_n[previous - 1, hole - 1] += 1

    def to_json(self) -> dict:
        return {"eta": [float(x) for x in self.eta], "eta_prior": [float(x) for x in self.eta_prior],
                "zeta": self.zeta}
