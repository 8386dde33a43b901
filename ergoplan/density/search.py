"""The search metrics of every run (DESIGN.md "Search metrics"), kept beside the ledger in its pass.

- Search effort: each step k → k+1 an airborne agent j sweeps a_j = W_j·|p_{k+1} − p_k| of area (grid
  units²), spread over the cells by its deposit kernel at p_{k+1}: z_c += a_j·f_{k+1}^j(c). f has unit
  mass on the grid, so z is swept area per cell area and Σ_c z_c·dA = Z_k = Σ_steps Σ_j a_j exactly.
- POD_c = 1 − e^{−z_c} (random search); POS_k = Σ_c p_c·POD_c with p_c = ρ*_c·dA, the probability of
  success so far. The ledger's deposit kernel keeps the miss probability q_c = e^{−z_c} of the cells it
  touches and POS incrementally: POS += p_c·q_c·(1 − e^{−a f}) on the deposit window (``SweepState``).
- Stone's bound POS*(Z): the most any allocation of the swept area Z can find (water-filling over the
  cells sorted by p_c; ``StoneBound``). A function of the scalars Z_k only: evaluated once at the end.
- The spectral ergodic metric of Mathew & Mezić with the SMC peer's basis and weights
  (``ergodic_metric_series``), from the positions.

Sorties (agents on the ground sweep nothing): the state carries an ``airborne`` mask the caller sets
before a deposit (``DensityLedger.deposit(positions, airborne)``); all True unless said otherwise.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .. import libm
from .grid import read_only
from .kernels import ergodic_series

#: The POS levels whose first step summary.json reports (``steps_to_POS``).
POS_LEVELS = (0.5, 0.8)


def sweep_widths(problem, n_agents: int) -> np.ndarray:
    """(N,) sweep width W_j of each agent (the problem's length unit, metres with units): ``agents.sweep_width``
    when the problem gives it, else 4σ of the deposit kernel, σ the square root of the largest eigenvalue of
    ``agents.mass_cov`` (the one place W is read); a mixed team's each agent's own."""
    units = getattr(problem, "units", None)
    if units is not None and units.sweep_width is not None:
        return np.array(units.sweep_width[:int(n_agents)], dtype=float)
    agents = problem.agents
    if getattr(agents, "mass_covs", None) is not None:
        return np.array([4.0 * math.sqrt(float(np.linalg.eigvalsh(c).max())) for c in agents.mass_cov_of(n_agents)])
    cov = np.asarray(agents.mass_cov, dtype=float)
    sigma = math.sqrt(float(np.linalg.eigvalsh(cov).max()))
    return np.full(int(n_agents), 4.0 * sigma)


class SweepState(NamedTuple):
    """The search accumulator's arrays, which the compiled deposit kernel updates in place
    (``kernels.deposit_step``'s last argument). Zero-length ``width``: no search tracked."""

    miss: np.ndarray       # (cells,) q_c = e^{−z_c}, the probability a target in cell c is still missed
    rho_star: np.ndarray   # (cells,) ρ*_c (the grid's own, read only): p_c = ρ*_c·dA
    cell_area: float       # dA (grid units²)
    width: np.ndarray      # (N,) W_j (grid units)
    last: np.ndarray       # (N, 2) the positions of the last deposit (grid units)
    airborne: np.ndarray   # (N,) bool: sweeps on the next deposit
    acc: np.ndarray        # (3,) POS_k, Z_k (grid units²), 1 once a first deposit was made
    POS: np.ndarray        # (steps,) POS_k by step k (written while k < its length)
    Z: np.ndarray          # (steps,) Z_k by step k


def _off() -> SweepState:
    e = np.zeros(0)
    # ρ* read only as in a tracked search's state: numba then compiles deposit_step (and the loops that
    # inline it) for one SweepState type, not one per flag
    return SweepState(e, read_only(e), 1.0, e, np.zeros((0, 2)), np.zeros(0, dtype=np.bool_), np.zeros(3), e, e)


#: The state of a ledger that tracks no search (a look-ahead copy, the benchmark's baseline).
SWEEP_OFF = _off()


class SearchAccumulator:
    """POS_k and Z_k of one run on ``grid`` for agents of sweep widths ``widths`` (N,), recorded by
    step k = 0..``steps``−1 (``grow`` makes room for more). Owned by a DensityLedger
    (``DensityLedger.track_search``), updated by its deposits."""

    def __init__(self, grid, widths, steps: int):
        widths = np.ascontiguousarray(widths, dtype=float)
        if widths.ndim != 1 or widths.size < 1 or not np.all(np.isfinite(widths)) or np.any(widths < 0):
            raise ValueError(f"sweep widths must be finite and >= 0, one per agent, got {widths!r}")
        n = len(widths)
        self.state = SweepState(np.ones(grid.n_cells), read_only(grid.rho_star.ravel()), float(grid.cell_area),
                                widths, np.zeros((n, 2)), np.ones(n, dtype=np.bool_), np.zeros(3),
                                np.full(max(int(steps), 1), np.nan), np.full(max(int(steps), 1), np.nan))

    def grow(self, steps: int) -> None:
        """Room for POS_k, Z_k of at least ``steps`` steps (the values so far kept)."""
        s = self.state
        if steps > len(s.POS):
            size = max(int(steps), 2 * len(s.POS))
            POS, Z = np.full(size, np.nan), np.full(size, np.nan)
            POS[:len(s.POS)], Z[:len(s.Z)] = s.POS, s.Z
            self.state = s._replace(POS=POS, Z=Z)

    def set_airborne(self, airborne) -> None:
        """Which agents sweep on the next deposit (N,) bool; None: all."""
        self.state.airborne[:] = True if airborne is None else np.asarray(airborne, dtype=bool)

    def POS(self, steps: int) -> np.ndarray:
        """(steps,) POS_k for k < ``steps`` (a copy)."""
        return self.state.POS[:steps].copy()

    def Z(self, steps: int) -> np.ndarray:
        """(steps,) Z_k = Σ_c z_c·dA for k < ``steps`` (grid units², a copy)."""
        return self.state.Z[:steps].copy()

    def effort(self) -> np.ndarray:
        """(cells,) z_c = −ln q_c, the swept area per cell area so far."""
        return -libm.log(self.state.miss)   # the C library's log, as every value of a run


class StoneBound:
    """Stone's bound POS*(Z) = max Σ_c p_c(1 − e^{−x_c}) s.t. Σ_c x_c·dA = Z, x ≥ 0, for ``p`` (cells,)
    = ρ*_c·dA (mass) and cell area ``cell_area`` (grid units²).

    Water-filling: x_c = max(0, ln(p_c/μ)), μ = λ·dA. With the n largest p (descending) active,
    Σ_{c≤n} ln(p_c/μ) = Z/dA gives ln μ = (Σ_{c≤n} ln p_c − Z/dA)/n and POS* = Σ_{c≤n} p_c − n·μ; cell
    n is active once Z ≥ B_n = dA·Σ_{c≤n} ln(p_c/p_n). The sort and the prefix sums are made once;
    ``__call__`` finds each Z's n by binary search (exact: no bisection on λ)."""

    def __init__(self, p, cell_area: float):
        p = np.asarray(p, dtype=float).ravel()
        q = np.sort(p[p > 0.0])[::-1]
        self.cell_area = float(cell_area)
        self._n = len(q)
        self._P = np.cumsum(q)                                 # Σ_{c≤n} p_c
        logp = libm.log(q)
        del q
        self._L = np.cumsum(logp)                              # Σ_{c≤n} ln p_c
        logp *= np.arange(1, self._n + 1)                      # n·ln p_n, in place (memory: O(cells) arrays)
        np.subtract(self._L, logp, out=logp)
        logp *= self.cell_area
        self._B = np.maximum.accumulate(logp, out=logp)        # breakpoints B_n (grid units²); rounding never
                                                               # makes them descend

    def __call__(self, Z) -> np.ndarray:
        """POS*(Z) for swept areas ``Z`` (grid units², any shape): an array of that shape."""
        Z = np.asarray(Z, dtype=float)
        if self._n == 0:
            return np.zeros(Z.shape)
        n = np.searchsorted(self._B, Z, side="left")          # B_n < Z for the n active cells
        n = np.clip(n, 1, self._n)
        i = n - 1
        log_mu = (self._L[i] - Z / self.cell_area) / n
        bound = self._P[i] - n * libm.exp(log_mu)
        return np.where(Z > 0.0, np.clip(bound, 0.0, 1.0), 0.0)


def ergodic_metric_series(basis, phi: np.ndarray, positions: np.ndarray, airborne=None,
                          chunk: int = 4096) -> np.ndarray:
    """(K+1,) the spectral ergodic metric Σ_k Λ_k (c_k − φ_k)² after each step, c_k the team- and
    time-averaged f_k of the positions (K+1, N, 2) so far: ``basis`` (motion.smc.CosineBasis: f_k and Λ_k)
    and ``phi`` = ⟨ρ*, f_k⟩. ``airborne`` (K+1, N) bool: only airborne samples count (None: all); a step
    with no sample yet has c_k = 0. Incremental over the steps, in chunks of ``chunk`` (memory O(chunk·N·K))."""
    positions = np.asarray(positions, dtype=float)
    T, n = positions.shape[:2]
    out = np.empty(T)
    C, count = np.zeros_like(phi, dtype=float), np.zeros(1)
    phi = np.ascontiguousarray(phi, dtype=float)
    for t0 in range(0, T, chunk):
        t1 = min(t0 + chunk, T)
        weight = np.ones((t1 - t0, n)) if airborne is None else np.asarray(airborne[t0:t1], dtype=float)
        cx = basis.axis_values(positions[t0:t1, :, 0], 0)
        cy = basis.axis_values(positions[t0:t1, :, 1], 1)
        ergodic_series(cx, cy, np.ascontiguousarray(weight), basis.inv_h, basis.weights, phi, C, count, out[t0:t1])
    return out


def steps_to(POS: np.ndarray, level: float) -> int | None:
    """The first step k with POS_k ≥ ``level``, or None if the run never gets there."""
    hit = np.flatnonzero(np.asarray(POS) >= level)
    return int(hit[0]) if hit.size else None
