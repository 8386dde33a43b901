"""Benchmark of the density core: steps/s of the paper run (N = 3, K = 10,000, 400×400 grid, V_k at
every step, combined law, greedy schedule) with the incremental ledger beside a straightforward
numpy ledger that re-evaluates V_k on the whole grid every step — both in this process, on the same
loop, and the two V_k series compared. Like for like: a run's ledger also keeps the search metrics
(POS_k and Z_k in the deposit's pass, DESIGN "Search metrics"), and so do the numpy ledgers, in
numpy; the ledger and the windowed numpy ledger are timed without them too (V_k only), and the POS_k
series compared.

    python -m ergoplan.bench [--problem PROBLEM.toml] [--steps K] [--baseline-steps K0] [--repeat R]

``--problem`` defaults to problems/paper_4holes.toml relative to the working folder (the repository
root, where ``make bench`` runs it).
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from .density.grid import Grid
from .density.ledger import DensityLedger, KernelView
from .density.search import sweep_widths
from .problem import load_problem
from .sim import simulate

PAPER = "problems/paper_4holes.toml"


class NumpySearch:
    """POS_k and Z_k the straightforward way (DESIGN "Search metrics"): from the second deposit on, agent j
    sweeps a = W_j·|p_{k+1} − p_k| over its deposit f: q_c ← q_c·e^{−a f_c} where ρ*_c > 0, POS_k =
    Σ_c ρ*_c·dA·(1 − q_c) summed over each window's change, Z_k = Σ a. Numpy's sums: equal to the
    ledger's to rounding, not to the bit."""

    def __init__(self, grid: Grid, widths):
        self.widths = np.asarray(widths, dtype=float)
        self.miss = np.ones(grid.shape)
        self.rho_star = grid.rho_star
        self.cell_area = grid.cell_area
        self.last = None
        self.found, self.swept = 0.0, 0.0
        self._POS: list[float] = []
        self._Z: list[float] = []

    def sweep(self, j: int, ix: slice, iy: slice, f: np.ndarray, p) -> None:
        """Agent j's sweep over the window (ix, iy) of its deposit f at p, on every deposit but the first."""
        if self.last is None:
            return
        a = self.widths[j] * float(np.hypot(*(np.asarray(p) - self.last[j])))
        if a > 0.0:
            rs, q = self.rho_star[ix, iy], self.miss[ix, iy]
            q_new = np.where(rs > 0.0, q * np.exp(-a * f), q)
            self.found += float((rs * (q - q_new)).sum()) * self.cell_area
            self.miss[ix, iy] = q_new
            self.swept += a

    def deposited(self, positions) -> None:
        """The step's POS_k and Z_k, once every agent swept."""
        self.last = np.array(positions, dtype=float)
        self._POS.append(self.found)
        self._Z.append(self.swept)

    def POS(self, steps: int) -> np.ndarray:
        return np.array(self._POS[:steps])

    def Z(self, steps: int) -> np.ndarray:
        return np.array(self._Z[:steps])


class NumpyLedger:
    """Numpy with windowed deposits (the same discretisation as the ledger), V_k = Σ|S/M − ρ*|·dA
    over the whole grid every step; the search metrics in numpy once ``track_search`` is called."""

    full_grid_deposit = False

    def __init__(self, grid: Grid, n_agents: int, max_steps: int | None = None):
        self.grid, self.n_agents = grid, n_agents
        self._rs = grid.rho_star.ravel()
        self._S = np.zeros(grid.n_cells)
        self._M = 0.0
        self.k = -1
        self.V = float("nan")
        self._omega2 = grid.hole_mask != 0
        xs, ys = grid.centres()
        self._xs, self._ys = xs, ys
        inv, wxs, wys, kernel = grid.kernels_of(n_agents)   # a mixed team: each agent its own kernel
        self._kernels = [(inv[c], int(wxs[c]), int(wys[c])) for c in kernel]
        self.search: NumpySearch | None = None

    def track_search(self, widths) -> NumpySearch:
        """Keep POS_k and Z_k from the first deposit on (``sim.simulate`` calls this, as for the ledger)."""
        self.search = NumpySearch(self.grid, widths)
        return self.search

    @property
    def M(self) -> float:
        return self._M

    def kernel_view(self) -> KernelView:
        return KernelView(self._S, self._rs, self._M)

    def deposit(self, positions: np.ndarray) -> float:
        g = self.grid
        nx, ny = g.shape
        S = self._S.reshape(g.shape)
        for j, (px, py) in enumerate(positions):
            inv, wx, wy = self._kernels[j]
            if self.full_grid_deposit:
                wx, wy = nx, ny
            cx = min(max(int(np.floor((px - g.lower[0]) / g.resolution)), 0), nx - 1)
            cy = min(max(int(np.floor((py - g.lower[1]) / g.resolution)), 0), ny - 1)
            ix = slice(max(cx - wx, 0), min(cx + wx, nx - 1) + 1)
            iy = slice(max(cy - wy, 0), min(cy + wy, ny - 1) + 1)
            dx = self._xs[ix][:, None] - px
            dy = self._ys[iy][None, :] - py
            q = inv[0, 0] * dx * dx + (inv[0, 1] + inv[1, 0]) * dx * dy + inv[1, 1] * dy * dy
            f = np.exp(-0.5 * (q - q.min()))
            f /= f.sum() * g.cell_area
            S[ix, iy] += f
            if self.search is not None:
                self.search.sweep(j, ix, iy, f, (px, py))
        if self.search is not None:
            self.search.deposited(positions)
        self._M += self.n_agents
        self.k += 1
        self.V = float(np.abs(self._S / self._M - self._rs).sum() * g.cell_area)
        return self.V

    def omega2_mass(self) -> float:
        return float(self._S[self._omega2].sum() * self.grid.cell_area / self._M)

    def hole_masses(self) -> np.ndarray:
        g = self.grid
        return np.array([self._S[g.hole_cell_indices(i)].sum() for i in range(1, g.n_holes + 1)]) * g.cell_area / self._M

    def hole_deficits(self) -> np.ndarray:
        return self.grid.hole_target - self.hole_masses()

    def hole_deficit(self, hole: int) -> float:
        g = self.grid
        return float(g.hole_target[hole - 1] - self._S[g.hole_cell_indices(hole)].sum() * g.cell_area / self._M)


class NaiveLedger(NumpyLedger):
    """The straightforward version: each deposit f (eq. 2) evaluated on the whole grid, V_k on the
    whole grid. (No ±4σ window, so its V_k differ from the ledger's by the dropped tails, ~1e-4.)"""

    full_grid_deposit = True


class _VOnly:
    """A ledger class of the same deposits that keeps no search (``sim.simulate`` then tracks none): the
    V_k-only rows."""

    track_search = None


class LedgerVOnly(_VOnly, DensityLedger):
    pass


class NumpyLedgerVOnly(_VOnly, NumpyLedger):
    pass


def _timed_run(problem, steps, ledger_class=None):
    kw = {} if ledger_class is None else {"ledger_class": ledger_class}
    t = time.perf_counter()
    trace = simulate(problem, agents=3, steps=steps, progress=False, **kw)
    return trace, time.perf_counter() - t


def _replay(ledger_class, grid, positions, widths) -> tuple[np.ndarray, np.ndarray]:
    """(V_k, POS_k) of ``positions`` (K+1, N, 2) replayed through a ledger of ``ledger_class``."""
    ledger = ledger_class(grid, positions.shape[1])
    search = ledger.track_search(widths)
    V = np.array([ledger.deposit(p) for p in positions])
    return V, search.POS(len(positions))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m ergoplan.bench", description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10000)
    ap.add_argument("--baseline-steps", type=int, default=2000, help="steps for the (slow) numpy baseline")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--problem", default=PAPER, help=f"problem file (default {PAPER}, relative to the working folder)")
    args = ap.parse_args(argv)
    problem = load_problem(args.problem)
    simulate(problem, agents=3, steps=50, progress=False)  # load the compiled kernels

    # the ledger's two rows in turn, so that a drift of the machine's speed reaches both alike
    runs, bare = [], []
    for _ in range(args.repeat):
        runs.append(_timed_run(problem, args.steps))
        bare.append(_timed_run(problem, args.steps, LedgerVOnly))
    trace, best = runs[0][0], min(t for _, t in runs)
    best_bare = min(t for _, t in bare)
    K0 = args.baseline_steps
    _, t_window = _timed_run(problem, K0, NumpyLedger)
    _, t_window_bare = _timed_run(problem, K0, NumpyLedgerVOnly)
    _, t_naive = _timed_run(problem, K0, NaiveLedger)
    grid = Grid.from_problem(problem)
    head = trace.positions[:K0 + 1]
    widths = sweep_widths(problem, head.shape[1])
    (V_window, POS_window), (V_naive, POS_naive) = (_replay(c, grid, head, widths) for c in (NumpyLedger, NaiveLedger))
    d_window = float(np.abs(V_window - trace.V[:K0 + 1]).max())
    d_naive = float(np.abs(V_naive - trace.V[:K0 + 1]).max())
    p_window = float(np.abs(POS_window - trace.POS[:K0 + 1]).max())
    p_naive = float(np.abs(POS_naive - trace.POS[:K0 + 1]).max())

    rate, rate_bare = args.steps / best, args.steps / best_bare
    r_window, r_naive, r_window_bare = K0 / t_window, K0 / t_naive, K0 / t_window_bare
    s = trace.summary()
    print(f"paper run: N=3, K={args.steps}, grid {s['grid']['shape'][0]}x{s['grid']['shape'][1]}, "
          f"V_k every step, combined law, greedy schedule")
    print(f"  ledger (incremental exact V_k, numba), with POS_k and Z_k as every run keeps them: best {best:.3f} s "
          f"of {args.repeat} ({', '.join(f'{t:.3f}' for _, t in runs)}) -> {rate:,.0f} steps/s, whole run incl. set-up")
    print(f"  numpy, full-grid f and V_k every step, POS_k:  {K0} steps in {t_naive:.2f} s -> {r_naive:,.0f} steps/s"
          f"   speed-up {rate / r_naive:.1f}x")
    print(f"  numpy, windowed f, full-grid V_k, POS_k:       {K0} steps in {t_window:.2f} s -> {r_window:,.0f} steps/s"
          f"   speed-up {rate / r_window:.1f}x")
    print(f"  V_k only (no search metrics): ledger best {best_bare:.3f} s of {args.repeat} -> {rate_bare:,.0f} steps/s;"
          f" windowed numpy {K0} steps in {t_window_bare:.2f} s -> {r_window_bare:,.0f} steps/s"
          f"   speed-up {rate_bare / r_window_bare:.1f}x")
    print(f"  same positions replayed (k <= {K0}): max |dV| vs windowed numpy {d_window:.1e}, "
          f"vs full-grid numpy {d_naive:.1e}; max |dPOS| {p_window:.1e} and {p_naive:.1e}")
    print(f"  V_final {s['V_final']:.4f}  V_integral {s['V_integral']:.1f}  first_hole {s['first_hole']}")


if __name__ == "__main__":
    main()
