"""Benchmark of the density core: steps/s of the paper run (N = 3, K = 10,000, 400×400 grid, V_k at
every step, combined law, greedy schedule) with the incremental ledger beside a straightforward
numpy ledger that re-evaluates V_k on the whole grid every step — both in this process, on the same
loop, and the two V_k series compared.

    python -m ergoplan.bench [--problem PROBLEM.toml] [--steps K] [--baseline-steps K0] [--repeat R]

``--problem`` defaults to problems/paper_4holes.toml relative to the working folder (the repository
root, where ``make bench`` runs it).
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from .density.grid import Grid
from .density.ledger import KernelView
from .problem import load_problem
from .sim import simulate

PAPER = "problems/paper_4holes.toml"


class NumpyLedger:
    """Numpy with windowed deposits (the same discretisation as the ledger), V_k = Σ|S/M − ρ*|·dA
    over the whole grid every step."""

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
            S[ix, iy] += f / (f.sum() * g.cell_area)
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


def _timed_run(problem, steps, ledger_class=None):
    kw = {} if ledger_class is None else {"ledger_class": ledger_class}
    t = time.perf_counter()
    trace = simulate(problem, agents=3, steps=steps, progress=False, **kw)
    return trace, time.perf_counter() - t


def _replay(ledger_class, grid, positions) -> np.ndarray:
    ledger = ledger_class(grid, positions.shape[1])
    return np.array([ledger.deposit(p) for p in positions])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m ergoplan.bench", description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10000)
    ap.add_argument("--baseline-steps", type=int, default=2000, help="steps for the (slow) numpy baseline")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--problem", default=PAPER, help=f"problem file (default {PAPER}, relative to the working folder)")
    args = ap.parse_args(argv)
    problem = load_problem(args.problem)
    simulate(problem, agents=3, steps=50, progress=False)  # load the compiled kernels

    runs = [_timed_run(problem, args.steps) for _ in range(args.repeat)]
    trace, best = runs[0][0], min(t for _, t in runs)
    K0 = args.baseline_steps
    _, t_window = _timed_run(problem, K0, NumpyLedger)
    _, t_naive = _timed_run(problem, K0, NaiveLedger)
    grid = Grid.from_problem(problem)
    head = trace.positions[:K0 + 1]
    d_window = float(np.abs(_replay(NumpyLedger, grid, head) - trace.V[:K0 + 1]).max())
    d_naive = float(np.abs(_replay(NaiveLedger, grid, head) - trace.V[:K0 + 1]).max())

    rate = args.steps / best
    r_window, r_naive = K0 / t_window, K0 / t_naive
    s = trace.summary()
    print(f"paper run: N=3, K={args.steps}, grid {s['grid']['shape'][0]}x{s['grid']['shape'][1]}, "
          f"V_k every step, combined law, greedy schedule")
    print(f"  ledger (incremental exact V_k, numba): best {best:.3f} s of {args.repeat} "
          f"({', '.join(f'{t:.3f}' for _, t in runs)}) -> {rate:,.0f} steps/s, whole run incl. set-up")
    print(f"  numpy, full-grid f and V_k every step: {K0} steps in {t_naive:.2f} s -> {r_naive:,.0f} steps/s"
          f"   speed-up {rate / r_naive:.1f}x")
    print(f"  numpy, windowed f, full-grid V_k:      {K0} steps in {t_window:.2f} s -> {r_window:,.0f} steps/s"
          f"   speed-up {rate / r_window:.1f}x")
    print(f"  same positions replayed (k <= {K0}): max |dV| vs windowed numpy {d_window:.1e}, "
          f"vs full-grid numpy {d_naive:.1e}")
    print(f"  V_final {s['V_final']:.4f}  V_integral {s['V_integral']:.1f}  first_hole {s['first_hole']}")


if __name__ == "__main__":
    main()
