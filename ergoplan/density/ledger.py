"""The DensityLedger: the one mutable accumulator, and the only place mass is deposited.

Schedules and motions read it (or a ``copy()`` to look ahead); only the simulator loop calls
``deposit``. It never knows who moved.
"""
from __future__ import annotations

import mmap
from typing import NamedTuple

import numpy as np

from . import kernels as K
from .grid import Grid, read_only
from .search import SWEEP_OFF, SearchAccumulator, SweepState


class KernelView(NamedTuple):
    """Read-only arrays of the ledger for compiled motion kernels: S = Σ f and ρ* (flat, cells), M = N(k+1)."""

    S: np.ndarray
    rho_star: np.ndarray
    M: float


class DepositState(NamedTuple):
    """The ledger's arrays and the deposit kernel's fixed arguments, for a compiled loop that deposits
    several steps in one call (``kernels.deposit_step`` takes them in this order, with the positions, the
    active mask, the step and M between ``mask`` and ``lx``; see ``DensityLedger.deposited``). The arrays
    are the ledger's own."""

    S: np.ndarray
    rs: np.ndarray
    positive: np.ndarray
    key: np.ndarray            # the thresholds' calendar (``kernels.calendar_arrays``)
    nxt: np.ndarray
    slot: np.ndarray
    head: np.ndarray
    cal: np.ndarray
    sums: np.ndarray
    hole_S: np.ndarray
    mask: np.ndarray
    lx: float
    ly: float
    res: float
    nx: int
    ny: int
    inv_cov: np.ndarray        # (n_kernels, 2, 2) the team's (Σ^R)⁻¹ (``Grid.kernels_of``)
    wx: np.ndarray             # (n_kernels,) int64 half-windows
    wy: np.ndarray
    kernel: np.ndarray         # (N,) int64 each agent's kernel
    M_last: float
    work: np.ndarray
    popped: np.ndarray
    cell_area: float
    hole_target: np.ndarray
    sweep: SweepState          # the search accumulator (``kernels.deposit_step``'s last argument)


class DensityLedger:
    """ρ_k, φ_k and V_k of a team of ``n_agents`` on ``grid``.

    After ``deposit`` has been called k+1 times (positions[0..k]), the ledger holds step k:
    ρ_k = S/M with M = N(k+1) (eq. 4), φ_k = ρ_k − ρ* (eq. 5), V_k = Σ|φ_k|·dA (eq. 6).
    Memory is O(grid): S, ρ*, the P/N flags and the thresholds' calendar. ``max_steps`` (K, optional)
    lets the ledger skip the calendar's work for cells that cannot change sign within K steps; depositing past
    it is still exact (the bound is then lifted).

    ``track_search(widths)`` before the first deposit also keeps the search metrics in the same pass
    (``density.search``: POS_k, Z_k by step, read from ``search``); a ``copy()`` does not (a look-ahead
    predicts V only).
    """

    def __init__(self, grid: Grid, n_agents: int, max_steps: int | None = None):
        if n_agents < 1:
            raise ValueError(f"n_agents must be >= 1, got {n_agents}")
        self.grid = grid
        self.n_agents = int(n_agents)
        self._everyone = np.ones(self.n_agents, dtype=np.bool_)   # the active mask of a whole-team deposit
        n = grid.n_cells
        self._rs = grid.rho_star.ravel()
        self._S = np.zeros(n)
        self._shared = None          # the mapping S lives in after share_deposits()
        self._shared_miss = None     # the mapping the search's q_c lives in after share_deposits()
        # untouched cells: S = 0 ≥ M ρ* only where ρ* = 0, and those never need the calendar
        self._positive = self._rs <= 0.0
        self._key, self._nxt, self._slot, self._head, self._cal = K.calendar_arrays(n)
        self._popped = np.zeros(n, dtype=np.int64)
        self._sums = np.zeros(5)
        self._sums[K.RN] = self._rs[~self._positive].sum()
        self._hole_S = np.zeros(grid.n_holes)
        inv_covs, wxs, wys, kernel = grid.kernels_of(self.n_agents)
        used = np.unique(kernel)   # the work window holds the widest kernel of the team
        self._work = np.zeros((2 * int(wxs[used].max()) + 1, 2 * int(wys[used].max()) + 1))
        # the kernel's arguments, read once (the grid is read-only)
        self._geometry = (float(grid.lower[0]), float(grid.lower[1]), float(grid.resolution), int(grid.shape[0]),
                          int(grid.shape[1]), inv_covs, wxs, wys, kernel)
        self._M = 0.0
        self._M_last = np.inf if max_steps is None else float(n_agents * (max_steps + 1))
        self.k = -1
        self.V = float("nan")
        self.search: SearchAccumulator | None = None
        self._sweep = SWEEP_OFF
        self._steps = None if max_steps is None else int(max_steps) + 1
        self._views()

    def _views(self) -> None:
        """The read-only views ``kernel_view`` hands out, made once per array."""
        self._S_view, self._rs_view = read_only(self._S), read_only(self._rs)

    def track_search(self, widths) -> SearchAccumulator:
        """Keep the search metrics from the first deposit on, for agents of sweep widths ``widths`` (N,),
        grid units (``search.sweep_widths``). Returns the accumulator (also ``self.search``)."""
        if self.k >= 0:
            raise RuntimeError("track_search must be called before the first deposit")
        widths = np.asarray(widths, dtype=float)
        if widths.shape != (self.n_agents,):
            raise ValueError(f"widths must have shape ({self.n_agents},), got {widths.shape}")
        self.search = SearchAccumulator(self.grid, widths, self._steps or 1024)
        self._sweep = self.search.state
        return self.search

    # -- the one mutator ------------------------------------------------------------------------
    def deposit(self, positions: np.ndarray, airborne=None) -> float:
        """Deposit f_{k+1}^j for all agents at ``positions`` (N, 2); advance k; return V_k.
        ``airborne`` (N,) bool: the agents that sweep this step (search metrics; None: all)."""
        positions = np.ascontiguousarray(positions, dtype=float)
        if positions.shape != (self.n_agents, 2):
            raise ValueError(f"positions must have shape ({self.n_agents}, 2), got {positions.shape}")
        g = self.grid
        if self.search is not None:
            self.search.set_airborne(airborne)
            self.search.grow(self.k + 2)
            self._sweep = self.search.state
        self._M += self.n_agents
        if self._M > self._M_last:
            self._lift_bound()
        lx, ly, res, nx, ny, inv_cov, wx, wy, kernel = self._geometry
        num = K.deposit_step(self._S, self._rs, self._positive, *self._calendar(), self._sums, self._hole_S,
                             g.hole_mask, positions, self._everyone, int(self._M + 0.5) // self.n_agents - 1,
                             lx, ly, res, nx, ny, inv_cov, wx, wy, kernel, self._M, self._M_last,
                             self._work, self._popped, self._sweep)
        if num != num:  # NaN: a non-finite position; nothing was deposited
            self._M -= self.n_agents
            raise FloatingPointError(f"non-finite agent position at step {self.k + 1}: {positions.tolist()}")
        self.k += 1
        # clamp rounding at the ends of the exact range [0, 2]
        self.V = min(max(num * g.cell_area / self._M, 0.0), 2.0)
        return self.V

    def deposit_airborne(self, positions: np.ndarray, airborne) -> float:
        """``deposit`` for the agents with ``airborne[j]`` only (sorties: an agent on the ground deposits
        nothing): M grows by their count, so M is the number of deposits made so far and ρ_k = S/M; the
        search metrics sweep for the same agents. Advances k; returns V_k."""
        positions = np.ascontiguousarray(positions, dtype=float)
        if positions.shape != (self.n_agents, 2):
            raise ValueError(f"positions must have shape ({self.n_agents}, 2), got {positions.shape}")
        active = np.ascontiguousarray(airborne, dtype=np.bool_)
        if active.shape != (self.n_agents,):
            raise ValueError(f"airborne must have shape ({self.n_agents},), got {active.shape}")
        count = int(active.sum())
        if self.k < 0 and count != self.n_agents:
            raise ValueError("the first deposit (the starts) is every agent's")
        g = self.grid
        if self.search is not None:
            self.search.set_airborne(active)
            self.search.grow(self.k + 2)
            self._sweep = self.search.state
        M_before = self._M
        self._M += count
        if self._M > self._M_last:
            self._lift_bound()
        lx, ly, res, nx, ny, inv_cov, wx, wy, kernel = self._geometry
        num = K.deposit_step(self._S, self._rs, self._positive, *self._calendar(), self._sums, self._hole_S,
                             g.hole_mask, positions, active, self.k + 1,
                             lx, ly, res, nx, ny, inv_cov, wx, wy, kernel, self._M, self._M_last,
                             self._work, self._popped, self._sweep)
        if num != num:
            self._M = M_before
            raise FloatingPointError(f"non-finite agent position at step {self.k + 1}: {positions.tolist()}")
        self.k += 1
        self.V = min(max(num * g.cell_area / self._M, 0.0), 2.0)
        return self.V

    def deposit_state(self) -> DepositState:
        """The arrays (the ledger's own) and fixed arguments a compiled loop deposits through, with
        ``kernels.deposit_step`` and the same clamp of V_k as ``deposit``; it must then call
        ``deposited``. The loop must stop before M would pass ``M_last`` (``deposit`` lifts the bound there)."""
        g = self.grid
        return DepositState(self._S, self._rs, self._positive, *self._calendar(), self._sums, self._hole_S,
                            g.hole_mask, *self._geometry, self._M_last, self._work, self._popped,
                            float(g.cell_area), g.hole_target, self._sweep)

    def deposited(self, steps: int, V: float) -> None:
        """Record that a compiled loop deposited ``steps`` steps of all agents through ``deposit_state``
        (M never past the announced horizon), the last with value V_k."""
        if steps:
            self._M += steps * self.n_agents   # integers: the same float as ``steps`` additions
            self.k += steps
            self.V = V

    def _lift_bound(self) -> None:
        """Past the announced horizon: track every positive cell with ρ* > 0 again."""
        self._M_last = np.inf
        cells = np.flatnonzero(self._positive & (self._rs > 0.0) & (self._slot < 0))
        K.calendar_track_all(*self._calendar(), cells, self._S, self._rs)

    def _calendar(self) -> tuple:
        """The thresholds' calendar, in the kernels' order (key, nxt, slot, head, cal)."""
        return self._key, self._nxt, self._slot, self._head, self._cal

    def copy(self) -> "DensityLedger":
        """An independent copy (for look-ahead); the grid is shared (it is read-only)."""
        new = object.__new__(DensityLedger)
        new.__dict__.update(self.__dict__)
        for name in ("_S", "_positive", "_key", "_nxt", "_slot", "_head", "_cal", "_sums", "_hole_S"):
            setattr(new, name, getattr(self, name).copy())
        new._shared = new._shared_miss = None                # a copy's S is its own
        new.search, new._sweep = None, SWEEP_OFF             # a look-ahead predicts V, not the search
        # the kernel's scratch space: written before it is read, within one deposit
        new._work, new._popped = np.empty_like(self._work), np.empty_like(self._popped)
        new._views()
        return new

    def share_deposits(self) -> None:
        """Keep S in an anonymous shared mapping from now on (values unchanged), so that a process forked
        after this call reads, through its ``kernel_view()``, the deposits this ledger makes later — while
        this process is not depositing; with the search tracked, its miss probabilities q_c likewise
        (``search_miss``). (The split MPC's workers: no copy of S per step.)"""
        if self._shared is None:
            shared = mmap.mmap(-1, self._S.nbytes)
            S = np.frombuffer(shared, dtype=np.float64, count=self._S.size)
            S[:] = self._S
            self._shared, self._S = shared, S
            self._views()
        if self.search is not None and self._shared_miss is None:   # the search's q_c too (the POS objective)
            st = self.search.state
            shared = mmap.mmap(-1, st.miss.nbytes)
            miss = np.frombuffer(shared, dtype=np.float64, count=st.miss.size)
            miss[:] = st.miss
            self._shared_miss = shared
            self.search.state = self._sweep = st._replace(miss=miss)

    # -- reading ----------------------------------------------------------------------------------
    @property
    def M(self) -> float:
        """The number of deposits so far: N(k+1), or fewer with agents on the ground (``deposit_airborne``)."""
        return self._M

    @property
    def deposits(self) -> np.ndarray:
        """(nx, ny) read-only view of S = Σ f (each f has unit mass): ρ_k = S/M."""
        return read_only(self._S.reshape(self.grid.shape))

    def kernel_view(self) -> KernelView:
        """The flat arrays a compiled motion kernel reads (read-only views, no copy)."""
        return KernelView(self._S_view, self._rs_view, self._M)

    def search_miss(self) -> np.ndarray | None:
        """(cells,) read-only view of the search's q_c = e^{−z_c} (the probability a target in cell c is
        still missed), flat like ``kernel_view``'s arrays; None when the ledger tracks no search."""
        return None if self.search is None else read_only(self.search.state.miss)

    @property
    def rho_star(self) -> np.ndarray:
        return self.grid.rho_star

    def rho(self) -> np.ndarray:
        """ρ_k on the grid (eq. 4), a new (nx, ny) array."""
        self._require()
        return self._S.reshape(self.grid.shape) / self._M

    def phi(self) -> np.ndarray:
        """φ_k = ρ_k − ρ* on the grid (eq. 5), a new (nx, ny) array."""
        return self.rho() - self.grid.rho_star

    def recompute_V(self) -> float:
        """V_k from the whole grid, O(grid): an independent check of the incremental value."""
        return float(np.abs(self.phi()).sum() * self.grid.cell_area)

    def omega2_mass(self) -> float:
        """∫_{Ω2} ρ_k dx (mass): Theorem 1's a."""
        self._require()
        return self._sums[K.OMEGA2] * self.grid.cell_area / self._M

    def hole_masses(self) -> np.ndarray:
        """(m,) ∫_{X_i} ρ_k dx (mass)."""
        self._require()
        return self._hole_S * self.grid.cell_area / self._M

    def hole_deficits(self) -> np.ndarray:
        """(m,) signed deficit ∫_{X_i} (ρ* − ρ_k) dx (mass); > 0 while the hole wants mass."""
        return self.grid.hole_target - self.hole_masses()

    def hole_deficit(self, hole: int) -> float:
        """∫_{X_hole} (ρ* − ρ_k) dx for one 1-based hole (the same arithmetic as ``hole_deficits``)."""
        self._require()
        i = hole - 1
        return float(self.grid.hole_target[i] - self._hole_S[i] * self.grid.cell_area / self._M)

    def region_team_steps(self) -> np.ndarray:
        """(m+1,) Z_r = (k+1)·∫_r ρ_k dx over Ω_1 (r = 0) and each disjointly labelled hole (team steps), O(grid)."""
        g = self.grid
        return np.bincount(g.region_labels(), self._S * g.cell_area / self.n_agents, g.n_holes + 1)

    def region_bound(self) -> float:
        """Σ over Ω_1 and each (disjointly labelled) hole of |mass(ρ_k) − mass(ρ*)|: a lower bound on V_k."""
        labels = self.grid.region_labels()
        rho = self.rho().ravel() * self.grid.cell_area
        rs = self._rs * self.grid.cell_area
        m = self.grid.n_holes + 1
        return float(np.abs(np.bincount(labels, rho, m) - np.bincount(labels, rs, m)).sum())

    # -- point values -------------------------------------------------------------------------------
    def _points(self, points) -> np.ndarray:
        self._require()
        return np.atleast_2d(np.asarray(points, dtype=float))

    def _values(self, points, which: int) -> np.ndarray:
        g = self.grid
        pts = self._points(points)
        return np.array([K.value_at(self._S, self._rs, self._M, p[0], p[1], g.lower[0], g.lower[1],
                                    g.resolution, g.shape[0], g.shape[1], which) for p in pts])

    def rho_at(self, points) -> np.ndarray:
        """ρ_k at points (n, 2), bilinear on the cell centres."""
        return self._values(points, 0)

    def rho_star_at(self, points) -> np.ndarray:
        """ρ* at points (n, 2), bilinear on the cell centres."""
        return self._values(points, 1)

    def phi_at(self, points) -> np.ndarray:
        """φ_k at points (n, 2), bilinear on the cell centres."""
        return self._values(points, 2)

    def grad_phi_at(self, points) -> np.ndarray:
        """∇φ_k at points (n, 2): central differences on the grid, blended bilinearly (mass/area²)."""
        g = self.grid
        pts = self._points(points)
        return np.array([K.grad_phi_at(self._S, self._rs, self._M, p[0], p[1], g.lower[0], g.lower[1],
                                       g.resolution, g.shape[0], g.shape[1]) for p in pts])

    def _require(self) -> None:
        if self._M == 0:
            raise RuntimeError("the ledger holds no deposit yet: call deposit(positions) for step 0 first")
