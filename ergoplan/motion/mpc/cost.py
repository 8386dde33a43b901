"""The ledger's cost maps for the team MPC (``docs/mpc.md``): c̃, the exact change of V one deposit at x
causes, and W, the weight of the horizon's overlapping deposits on deep deficits — their values, gradients
and Hessians at points as exact Gaussian sums over the ledger's cells (numba), the deficit seed's choice
among its lattice cells (compiled), and the first-order convolution map around a hole used by the
benchmark's deficit-seeking motion."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from ... import libm
from ...density.grid import read_only


def deposit_peak(grid) -> float:
    """f_max: the ledger's deposit f at its own centre cell (grid units⁻²), Σ f·dA = 1."""
    wx, wy = grid.window
    res = grid.resolution
    ox, oy = np.meshgrid(np.arange(-wx, wx + 1) * res, np.arange(-wy, wy + 1) * res, indexing="ij")
    inv = grid.mass_inv_cov
    q = inv[0, 0] * ox * ox + (inv[0, 1] + inv[1, 0]) * ox * oy + inv[1, 1] * oy * oy
    return float(1.0 / (libm.exp(-0.5 * q).sum() * grid.cell_area))


def classify(S: np.ndarray, rho_star: np.ndarray, M: float, f_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Step 2 of ``docs/mpc.md`` per cell: s = −1 on deep deficits (M|φ| ≥ f_max/4, φ < 0), else +1;
    w = 1/(2M|φ|) on deep deficits (grid units²), else 0."""
    e = S - M * rho_star
    deep = -e >= 0.25 * f_max
    s = np.where(deep, -1.0, 1.0)
    w = np.zeros_like(e)
    w[deep] = 0.5 / (-e[deep])
    return s, w


@njit(cache=True, nogil=True)
def _local_models(S, rs, Ms, weights, f_max, pts, lx, ly, res, nx, ny, wx, wy, inv_c, norm_c, inv_w, norm_w,
                  out):
    """Kernel of LocalModels: per point, sums over the cells within the deposit window of the exact
    one-deposit change (averaged over the counts ``Ms[n, :]`` with ``weights``) and of w·N(x_c − x; Σ^R/2)
    (times dA, w at the first count), with gradients and Hessians in x.

    Each point's window is read once (its cells' S, ρ*, deposit and derivative factors) and the point's
    rows sum over it: points that repeat (a guess holding its position over the horizon, valued at other
    counts) share their window, evaluated once; each row's sums are its own, in the same order."""
    n_pts = pts.shape[0]
    # each row's first equal point (equal value and sign bits, so the same dx, dy below)
    rep = np.empty(n_pts, np.int64)
    for n in range(n_pts):
        rep[n] = n
        for m in range(n):
            if (rep[m] == m and pts[m, 0] == pts[n, 0] and pts[m, 1] == pts[n, 1]
                    and math.copysign(1.0, pts[m, 0]) == math.copysign(1.0, pts[n, 0])
                    and math.copysign(1.0, pts[m, 1]) == math.copysign(1.0, pts[n, 1])):
                rep[n] = m
                break
    area = res * res
    inv_area = 1.0 / area
    scaled = area != 1.0          # else x·dA is x exactly: the multiplication is skipped
    a, b, d = inv_c[0, 0], inv_c[0, 1], inv_c[1, 1]
    aw, bw, dw = inv_w[0, 0], inv_w[0, 1], inv_w[1, 1]
    n_counts = Ms.shape[1]
    size = (2 * wx + 1) * (2 * wy + 1)
    # per point, its window's on-grid cells in order: S, ρ*, the deposit and its derivative factors
    win = np.empty((12, size))
    q_S, q_r, q_n, q_dep, q_x, q_y = win[0], win[1], win[2], win[3], win[4], win[5]
    q_xx, q_xy, q_yy, q_dx, q_dy, q_w = win[6], win[7], win[8], win[9], win[10], win[11]
    has_w = np.empty(size, np.bool_)
    for u in range(n_pts):
        if rep[u] != u:
            continue
        px, py = pts[u, 0], pts[u, 1]
        cx = int(math.floor((px - lx) / res))
        cy = int(math.floor((py - ly) / res))
        nq = 0
        for ix in range(cx - wx, cx + wx + 1):
            if ix < 0 or ix >= nx:
                continue
            dx = lx + (ix + 0.5) * res - px
            for iy in range(cy - wy, cy + wy + 1):
                if iy < 0 or iy >= ny:
                    continue
                dy = ly + (iy + 0.5) * res - py
                ax = a * dx + b * dy
                ay = b * dx + d * dy
                n_c = norm_c * math.exp(-0.5 * (ax * dx + ay * dy))
                c = ix * ny + iy
                q_S[nq], q_r[nq], q_n[nq], q_dep[nq] = S[c], rs[c], n_c, n_c * inv_area
                q_x[nq], q_y[nq] = ax, ay
                q_xx[nq], q_xy[nq], q_yy[nq] = ax * ax - a, ax * ay - b, ay * ay - d
                q_dx[nq], q_dy[nq] = dx, dy
                has_w[nq] = False
                nq += 1
        for n in range(u, n_pts):
            if rep[n] != u:
                continue
            M0 = Ms[n, 0]
            s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = s8 = s9 = s10 = s11 = 0.0
            for q in range(nq):
                Sc, rc = q_S[q], q_r[q]
                n_c = q_n[q]
                dep = q_dep[q]
                k = 0.0                                             # Σ_i w_i sign(e_i + n)·n, times dA
                for i in range(n_counts):
                    # block 0: the exact change of one deposit, Σ_c (|e + n| − |e|)·dA, n = N(x_c − x; Σ^R)
                    e = Sc - Ms[n, i] * rc
                    t = weights[i] * (abs(e + dep) - abs(e))
                    s0 += t * area if scaled else t
                    k += weights[i] * (n_c if e + dep >= 0.0 else -n_c)
                e = Sc - M0 * rc
                deep = -e >= 0.25 * f_max
                s1 += k * q_x[q]                                    # ∇_x N = N Σ⁻¹(x_c − x)
                s2 += k * q_y[q]
                s3 += k * q_xx[q]                                   # N(Σ⁻¹d dᵀΣ⁻¹ − Σ⁻¹)
                s4 += k * q_xy[q]
                s5 += k * q_yy[q]
                if not deep:
                    continue
                # block 1: W = Σ_c w_c N(x_c − x; Σ^R/2)·dA, w = 1/(2|e|) on deep deficits
                dx, dy = q_dx[q], q_dy[q]
                ax = aw * dx + bw * dy
                ay = bw * dx + dw * dy
                if not has_w[q]:
                    q_w[q] = math.exp(-0.5 * (ax * dx + ay * dy))
                    has_w[q] = True
                k = 0.5 / (-e) * norm_w * q_w[q]
                s6 += k
                s7 += k * ax
                s8 += k * ay
                s9 += k * (ax * ax - aw)
                s10 += k * (ax * ay - bw)
                s11 += k * (ay * ay - dw)
            out[n, 0], out[n, 1], out[n, 2], out[n, 3], out[n, 4], out[n, 5] = s0, s1, s2, s3, s4, s5
            out[n, 6], out[n, 7], out[n, 8], out[n, 9], out[n, 10], out[n, 11] = s6, s7, s8, s9, s10, s11
    return out


@njit(cache=True, nogil=True)
def _cell_values(S, rs, Ms, weights, f_max, cells, ny, nx, wx, wy, kernel_c, kernel_w, area, out):
    """c̃ and W (no derivatives) at the centres of ``cells`` (flat indices) with the window kernels;
    c̃ averaged over the counts ``Ms`` with ``weights``, W at the first count."""
    inv_area = 1.0 / area
    scaled = area != 1.0          # else x·dA and x/dA are x exactly: the multiplications are skipped
    n_cells = cells.shape[0]
    n_counts = Ms.shape[0]
    if n_cells == 0:
        return out
    # the box of cells the windows cover, clipped to the grid, with e = S − M·ρ*, |e| per count and
    # the deep deficits' 1/(2|e|) (0 elsewhere) tabulated once: the windows overlap
    x0, x1, y0, y1 = nx, -1, ny, -1
    for n in range(n_cells):
        cx, cy = cells[n] // ny, cells[n] % ny
        x0, x1 = min(x0, cx - wx), max(x1, cx + wx)
        y0, y1 = min(y0, cy - wy), max(y1, cy + wy)
    x0, x1, y0, y1 = max(x0, 0), min(x1, nx - 1), max(y0, 0), min(y1, ny - 1)
    bx, by = x1 - x0 + 1, y1 - y0 + 1
    E = np.empty((n_counts, bx * by))
    A = np.empty((n_counts, bx * by))
    D = np.zeros(bx * by)
    for ix in range(x0, x1 + 1):
        for iy in range(y0, y1 + 1):
            c = ix * ny + iy
            b = (ix - x0) * by + (iy - y0)
            for m in range(n_counts):
                e = S[c] - Ms[m] * rs[c]
                E[m, b] = e
                A[m, b] = abs(e)
            e = S[c] - Ms[0] * rs[c]
            if -e >= 0.25 * f_max:
                D[b] = 0.5 / (-e)
    n = 0
    while n < n_cells:
        cx, cy = cells[n] // ny, cells[n] % ny
        full = (n + 4 <= n_cells)
        if full:
            for q in range(4):
                qx, qy = cells[n + q] // ny, cells[n + q] % ny
                if qx - wx < 0 or qx + wx >= nx or qy - wy < 0 or qy + wy >= ny:
                    full = False
        if full:
            # four cells side by side: four independent chains of additions, each in its cell's order
            b0, b1, b2, b3 = 0, 0, 0, 0
            cs0 = cs1 = cs2 = cs3 = 0.0
            ws0 = ws1 = ws2 = ws3 = 0.0
            qx, qy = cells[n] // ny - wx - x0, cells[n] % ny - wy - y0
            b0 = qx * by + qy
            qx, qy = cells[n + 1] // ny - wx - x0, cells[n + 1] % ny - wy - y0
            b1 = qx * by + qy
            qx, qy = cells[n + 2] // ny - wx - x0, cells[n + 2] % ny - wy - y0
            b2 = qx * by + qy
            qx, qy = cells[n + 3] // ny - wx - x0, cells[n + 3] % ny - wy - y0
            b3 = qx * by + qy
            for i in range(2 * wx + 1):
                for j in range(2 * wy + 1):
                    o = i * by + j
                    dep = kernel_c[i, j] * inv_area
                    for m in range(n_counts):
                        wm = weights[m]
                        e0, e1, e2, e3 = E[m, b0 + o], E[m, b1 + o], E[m, b2 + o], E[m, b3 + o]
                        t0 = wm * (abs(e0 + dep) - A[m, b0 + o])
                        cs0 += t0 * area if scaled else t0
                        t1 = wm * (abs(e1 + dep) - A[m, b1 + o])
                        cs1 += t1 * area if scaled else t1
                        t2 = wm * (abs(e2 + dep) - A[m, b2 + o])
                        cs2 += t2 * area if scaled else t2
                        t3 = wm * (abs(e3 + dep) - A[m, b3 + o])
                        cs3 += t3 * area if scaled else t3
                    # W's terms are positive: adding 0·k where a cell is not deep leaves the sum as is
                    kw = kernel_w[i, j]
                    ws0 += D[b0 + o] * kw
                    ws1 += D[b1 + o] * kw
                    ws2 += D[b2 + o] * kw
                    ws3 += D[b3 + o] * kw
            out[n, 0], out[n + 1, 0], out[n + 2, 0], out[n + 3, 0] = cs0, cs1, cs2, cs3
            out[n, 1], out[n + 1, 1], out[n + 2, 1], out[n + 3, 1] = ws0, ws1, ws2, ws3
            n += 4
            continue
        c_sum, w_sum = 0.0, 0.0
        for i in range(-wx, wx + 1):
            ix = cx + i
            if ix < 0 or ix >= nx:
                continue
            for j in range(-wy, wy + 1):
                iy = cy + j
                if iy < 0 or iy >= ny:
                    continue
                b = (ix - x0) * by + (iy - y0)
                dep = kernel_c[i + wx, j + wy] * inv_area
                for m in range(n_counts):
                    t = weights[m] * (abs(E[m, b] + dep) - A[m, b])
                    c_sum += t * area if scaled else t
                if D[b] != 0.0:
                    w_sum += D[b] * kernel_w[i + wx, j + wy]
        out[n, 0] = c_sum
        out[n, 1] = w_sum
        n += 1
    return out


@njit(cache=True, nogil=True)
def _disc_values(S, rs, Ms, weights, f_max, centres, disc, lx, ly, res, nx, ny, reach, wx, wy, kernel_c,
                 kernel_w, area):
    """Per centre r, the cells at ``disc`` offsets from its cell that are on the grid with their centre
    within ``reach`` of it, in ``disc`` order: their count, centres (n, D, 2) and [c̃, W] (n, D, 2) by
    ``_cell_values`` — each cell once, however many discs hold it (a cell's values do not depend on
    which others are evaluated with it)."""
    n, D = centres.shape[0], disc.shape[0]
    count = np.zeros(n, np.int64)
    pts = np.empty((n, D, 2))
    flat = np.empty((n, D), np.int64)
    for r in range(n):
        cx = np.int64(math.floor((centres[r, 0] - lx) / res))
        cy = np.int64(math.floor((centres[r, 1] - ly) / res))
        for q in range(D):
            ix, iy = cx + disc[q, 0], cy + disc[q, 1]
            if ix < 0 or ix >= nx or iy < 0 or iy >= ny:
                continue
            px, py = lx + (ix + 0.5) * res, ly + (iy + 0.5) * res
            dx, dy = px - centres[r, 0], py - centres[r, 1]
            if math.sqrt(dx * dx + dy * dy) <= reach:
                m = count[r]
                pts[r, m, 0], pts[r, m, 1] = px, py
                flat[r, m] = ix * ny + iy
                count[r] = m + 1
    # every disc's cells, sorted, each once (element by element, not np.unique and a slice assignment:
    # each would add seconds to a fresh cache's compile, numba's shape-error message among them)
    held = np.empty(count.sum(), np.int64)
    i = 0
    for r in range(n):
        for m in range(count[r]):
            held[i] = flat[r, m]
            i += 1
    held.sort()
    n_unique = 0
    for t in range(held.shape[0]):
        if n_unique == 0 or held[t] != held[n_unique - 1]:
            held[n_unique] = held[t]
            n_unique += 1
    unique = held[:n_unique]
    vals = _cell_values(S, rs, Ms, weights, f_max, unique, ny, nx, wx, wy, kernel_c, kernel_w, area,
                        np.empty((len(unique), 2)))
    out = np.empty((n, D, 2))
    for r in range(n):
        where = np.searchsorted(unique, flat[r, :count[r]])
        for m in range(count[r]):
            out[r, m, 0], out[r, m, 1] = vals[where[m], 0], vals[where[m], 1]
    return count, pts, out


class LocalModels:
    """Value, gradient and Hessian of c̃ and W at points, as exact Gaussian sums over the ledger's cells
    within the deposit window (cells outside the grid contribute nothing)."""

    def __init__(self, grid, mass_cov: np.ndarray):
        self.grid = grid
        self.f_max = deposit_peak(grid)
        self.inv_c = np.linalg.inv(mass_cov)
        self.inv_w = np.linalg.inv(0.5 * mass_cov)
        self.norm_c = grid.cell_area / (2 * math.pi * math.sqrt(np.linalg.det(mass_cov)))
        self.norm_w = grid.cell_area / (2 * math.pi * math.sqrt(np.linalg.det(0.5 * mass_cov)))
        wx, wy = grid.window
        ox, oy = np.meshgrid(np.arange(-wx, wx + 1) * grid.resolution, np.arange(-wy, wy + 1) * grid.resolution,
                             indexing="ij")
        d = np.stack([ox, oy], axis=-1)
        #: the two kernels on the deposit window's offsets, times dA (for convolutions on cell centres)
        self.kernel_c = self.norm_c * libm.exp(-0.5 * np.einsum("...i,ij,...j->...", d, self.inv_c, d))
        self.kernel_w = self.norm_w * libm.exp(-0.5 * np.einsum("...i,ij,...j->...", d, self.inv_w, d))
        self._kernel_mass = float(self.kernel_c.sum())   # one deposit's mass on its window (``floor``)

    def __call__(self, ledger, points: np.ndarray, counts=None, weights=None) -> np.ndarray:
        """(n, 12) rows [c̃, c̃_x, c̃_y, c̃_xx, c̃_xy, c̃_yy, W, W_x, …, W_yy] at ``points`` (n, 2).

        ``counts`` (n,) or (n, K): the deposit count(s) at which each point's deposit is valued (default
        M + N, the next step's; e = S − count·ρ*); c̃ is the ``weights`` (K,) average over them, W is taken
        at the first."""
        g = self.grid
        pts = np.ascontiguousarray(np.asarray(points, dtype=float).reshape(-1, 2))
        counts, weights = self._counts(ledger, counts, weights, len(pts))
        out = np.empty((len(pts), 12))
        view = ledger.kernel_view()
        return _local_models(view.S, view.rho_star, counts, weights, self.f_max, pts,
                             g.lower[0], g.lower[1], g.resolution, g.shape[0], g.shape[1],
                             g.window[0], g.window[1], self.inv_c, self.norm_c, self.inv_w, self.norm_w, out)

    def at_cells(self, ledger, cells: np.ndarray, counts=None, weights=None) -> np.ndarray:
        """(n, 2) [c̃, W] at the centres of ``cells`` (flat indices) — the same sums as ``__call__`` with the
        kernels tabulated once (no exp per cell); ``counts`` (K,) shared by all cells."""
        g = self.grid
        _, S, rs, Ms, weights, f_max, kernel_c, kernel_w = self.valuation(ledger, counts, weights)
        cells = np.ascontiguousarray(cells, dtype=np.int64)
        out = np.empty((len(cells), 2))
        return _cell_values(S, rs, Ms, weights, f_max, cells, g.shape[1], g.shape[0], g.window[0], g.window[1],
                            kernel_c, kernel_w, g.cell_area, out)

    def valuation(self, ledger, counts=None, weights=None) -> tuple:
        """What the cell-valuing kernels read, for ``at_cells`` and the compiled seed (``seed_value_at``):
        (search = False, S, ρ*, counts (K,), weights (K,), f_max, kernel_c, kernel_w)."""
        counts, weights = self._counts(ledger, counts, weights, 1)
        view = ledger.kernel_view()
        return False, view.S, view.rho_star, counts[0], weights, self.f_max, self.kernel_c, self.kernel_w

    def floor(self, weights) -> float:
        """A lower bound of c̃ at every cell centre (``at_cells``) for the count ``weights``: one deposit
        lowers Σ|e|·dA by at most its mass on the grid, Σ_c w·N(x_c − x)·dA ≤ Σ weights · Σ ``kernel_c``;
        shaved by 0.1 % for the sums' rounding."""
        return -1.001 * float(np.sum(weights)) * self._kernel_mass

    def on_discs(self, ledger, centres: np.ndarray, disc: np.ndarray, reach: float, counts, weights):
        """[c̃, W] at the cell centres within ``reach`` (grid units) of each of ``centres`` (n, 2), among
        the cells at the integer offsets ``disc`` (D, 2) from the centre's cell, in ``disc`` order: (count
        (n,), cell centres (n, D, 2), values (n, D, 2)) — row r's first count[r] entries; ``counts`` (K,)
        shared by all cells."""
        g = self.grid
        counts, weights = self._counts(ledger, counts, weights, 1)
        view = ledger.kernel_view()
        return _disc_values(view.S, view.rho_star, counts[0], weights, self.f_max,
                            np.ascontiguousarray(centres, dtype=float), disc, float(g.lower[0]),
                            float(g.lower[1]), float(g.resolution), int(g.shape[0]), int(g.shape[1]),
                            float(reach), int(g.window[0]), int(g.window[1]), self.kernel_c, self.kernel_w,
                            float(g.cell_area))

    @staticmethod
    def _counts(ledger, counts, weights, n):
        if (type(counts) is np.ndarray and counts.dtype == np.float64 and counts.shape[:1] == (n,)
                and counts.ndim == 2 and counts.flags.c_contiguous and counts.flags.writeable
                and type(weights) is np.ndarray and weights.dtype == np.float64 and weights.shape == counts.shape[1:]
                and weights.flags.c_contiguous):
            return counts, weights                        # already as the kernels take them
        if counts is None:
            counts = ledger.M + ledger.n_agents
        counts = np.asarray(counts, dtype=float)
        counts = counts.reshape(-1, 1) if counts.ndim == 1 and n > 1 else np.atleast_2d(counts)
        # a writable copy: a read-only counts (a broadcast view) would be a second numba specialisation
        counts = np.array(np.broadcast_to(counts, (n, counts.shape[1])), order="C")
        k = counts.shape[1]
        weights = np.full(k, 1.0 / k) if weights is None else np.asarray(weights, float)
        if weights.shape != (counts.shape[1],):
            raise ValueError(f"weights must have shape ({counts.shape[1]},), got {weights.shape}")
        return counts, np.ascontiguousarray(weights)


@dataclass(frozen=True)
class CostWindow:
    """The first-order map c and W at the cell centres of the (2hx+1) × (2hy+1) cells around a hole.

    origin: centre of window cell [0, 0] (grid units); inside: window cells on the grid.
    """

    origin: np.ndarray
    c: np.ndarray
    W: np.ndarray
    inside: np.ndarray


def cost_window(ledger, hole: int, half_cells: tuple[int, int], models: LocalModels,
                count: float | None = None) -> CostWindow:
    """The first-order map (sign φ ∗ N(0, Σ^R), shallow deficits counted +1: step 2 of ``docs/mpc.md``)
    and W on the cell centres around ``hole`` (1-based), by convolution, for deposits landing at
    ``count`` (default M + N). For the benchmark's deficit-seeking motion."""
    from scipy.signal import fftconvolve          # here: importing scipy.signal is slow
    count = ledger.M + ledger.n_agents if count is None else float(count)
    g = ledger.grid
    nx, ny = g.shape
    wx, wy = g.window
    hx, hy = half_cells
    mean_cell = np.floor((g.means[hole - 1] - g.lower) / g.resolution).astype(int)
    ix0, iy0 = int(mean_cell[0]) - hx, int(mean_cell[1]) - hy
    ex0, ey0, ex1, ey1 = ix0 - wx, iy0 - wy, ix0 + 2 * hx + 1 + wx, iy0 + 2 * hy + 1 + wy
    s = np.zeros((ex1 - ex0, ey1 - ey0))
    w = np.zeros_like(s)
    inside = np.zeros(s.shape, dtype=bool)
    cx0, cx1, cy0, cy1 = max(ex0, 0), min(ex1, nx), max(ey0, 0), min(ey1, ny)
    if cx1 > cx0 and cy1 > cy0:
        sl = (slice(cx0 - ex0, cx1 - ex0), slice(cy0 - ey0, cy1 - ey0))
        s[sl], w[sl] = classify(ledger.deposits[cx0:cx1, cy0:cy1], g.rho_star[cx0:cx1, cy0:cy1],
                                count, models.f_max)
        inside[sl] = True
    core = (slice(wx, wx + 2 * hx + 1), slice(wy, wy + 2 * hy + 1))
    return CostWindow(origin=g.lower + (np.array([ix0, iy0]) + 0.5) * g.resolution,
                      c=np.clip(fftconvolve(s, models.kernel_c, mode="valid"), -1.0, 1.0),
                      W=np.maximum(fftconvolve(w, models.kernel_w, mode="valid"), 0.0), inside=inside[core])


# -- the deficit seed's choice (``MPCMotion._seed``) ------------------------------------------------
@njit(cache=True, nogil=True)
def lattice_steps(pts, px, py, v, out):
    """out[c]: the whole steps at ``v`` from (px, py) to ``pts[c]``, ⌈‖pts[c] − p‖/v − 1e-9⌉ — numpy's
    ``np.ceil(np.linalg.norm(pts − p, axis=1)/v − 1e-9)`` operation for operation."""
    for c in range(pts.shape[0]):
        dx, dy = pts[c, 0] - px, pts[c, 1] - py
        out[c] = np.ceil(math.sqrt(dx * dx + dy * dy) / v - 1e-9)


@njit(cache=True, nogil=True, inline="always")
def _seed_bound(nc, travel, H, floor):
    """An unvalued lattice cell's least score n·travel + (H − n)·floor (n < H), else its distance's."""
    return nc * travel + (H - nc) * floor if nc < H else H * travel + 2.0 * (nc - H)


@njit(cache=True, nogil=True)
def seed_pick(n, travel, H, floor, per_step, known, useless, want):
    """``MPCMotion._seed``'s choice for one agent among its lattice cells, ``n`` steps away: the least score,
    lowest index first — n·travel + (H − n)·c̃ per step for n < H (+inf where useless), H·travel + 2(n − H)
    beyond (+inf where useless and valued) — where an unvalued near cell counts at its bound
    n·travel + (H − n)·floor.
    Returns (i, its score, 0) once the least belongs to a valued cell (no unvalued one can then beat or tie
    it); else (−1, nan, m) with ``want[:m]`` the unvalued cells to value before asking again: those whose
    bound is within one step's worth (1.0) of the least and at most the least valued score (a shell at a
    time, and only cells that may beat or tie a valued one)."""
    P = n.shape[0]
    best, at = np.inf, 0
    best_known = np.inf
    for c in range(P):
        nc = n[c]
        if not known[c]:
            s = _seed_bound(nc, travel, H, floor)
        elif per_step[c] >= useless:
            s = np.inf
        else:
            s = nc * travel + (H - nc) * per_step[c] if nc < H else H * travel + 2.0 * (nc - H)
        if s < best:
            best, at = s, c
        if known[c] and s < best_known:
            best_known = s
    if known[at]:
        return at, best, 0
    limit = min(best_known, best + 1.0)
    m = 0
    for c in range(P):
        if not known[c] and _seed_bound(n[c], travel, H, floor) <= limit:
            want[m] = c
            m += 1
    return -1, np.nan, m


@njit(cache=True, nogil=True, inline="always")
def overlap_quad(dx, dy, A, rows):
    """dᵀA d of d = (dx, dy) in the order numpy's ``einsum("pi,ij,pj->p", d, A, d)`` takes on ``rows`` rows:
    the terms (d_i·A_ij)·d_j, summed pairwise on one or two rows, one after another (i major) on more."""
    t00 = (dx * A[0, 0]) * dx
    t01 = (dx * A[0, 1]) * dy
    t10 = (dy * A[1, 0]) * dx
    t11 = (dy * A[1, 1]) * dy
    if rows <= 2:
        return (t00 + t01) + (t10 + t11)
    return ((t00 + t01) + t10) + t11


@njit(cache=True, nogil=True, inline="always")
def stay_overlap(dx, dy, steps, w, Wi, n2_inv, n2_0, rows):
    """The overlap term a stay of ``steps`` steps at offset d = (dx, dy) adds to a point's c̃ per step:
    steps·N(d; 0, 2Σ^R)·(W + W_i), in the old numpy loops' order ((steps·n2_0)·e^{−dᵀA d/2})·(W + W_i),
    dᵀA d summed as ``overlap_quad`` sums it on ``rows`` rows (steps = 1.0 leaves n2_0 as it is)."""
    return ((steps * n2_0) * math.exp(-0.5 * overlap_quad(dx, dy, n2_inv, rows))) * (w + Wi)


@njit(cache=True, nogil=True)
def best_steps(x0, inside, here, count, pts, vals, n2_inv, n2_0, pos, v2, first):
    """``MPCMotion._best_step``'s choice for the agents ``inside`` the hole, in order: agent j = inside[r] takes,
    among its position (c̃ and W of ``here[r]``) and its disc's ``count[r]`` cells (``pts``, ``vals``), the
    point of least c̃ (times the stage's ‖u‖²/v_max², ``v2`` = v_max², under the POS objective) plus its
    overlap with the earlier agents' choices; ``first[j]`` gets it. numpy's arithmetic operation for
    operation (its argmin: the first least, the first NaN if any)."""
    n_in = inside.shape[0]
    chosen = np.empty((n_in, 3))
    for r in range(n_in):
        j = inside[r]
        m = count[r]
        rows = m + 1
        best = np.inf
        bx = by = bw = 0.0
        for c in range(rows):
            if c == 0:
                px, py, score, w = x0[j, 0], x0[j, 1], here[r, 0], here[r, 6]
            else:
                px, py, score, w = pts[r, c - 1, 0], pts[r, c - 1, 1], vals[r, c - 1, 0], vals[r, c - 1, 1]
            if pos:
                ex, ey = px - x0[j, 0], py - x0[j, 1]
                score *= (ex * ex + ey * ey) / v2
            for s in range(r):
                score += stay_overlap(px - chosen[s, 0], py - chosen[s, 1], 1.0, w, chosen[s, 2], n2_inv, n2_0,
                                      rows)
            if c == 0 or score < best or (score != score and best == best):
                best, bx, by, bw = score, px, py, w
                if score != score:
                    break
        first[j, 0], first[j, 1] = bx, by
        chosen[r, 0], chosen[r, 1], chosen[r, 2] = bx, by, bw
    return first


@njit(cache=True, nogil=True)
def seed_value_at(idx, m, cells, pts, per_step, W, known, stays, n_stays, n2_inv, n2_0, search,
                  S, rs, Ms, weights, f_max, ny, nx, wx, wy, kernel_c, kernel_w, area):
    """Value the seed's lattice cells at positions ``idx[:m]`` (none valued yet): c̃ per step and W by the
    models' ``at_cells`` kernel (``search``: the POS objective's, with S its remaining targets m_c), plus
    the overlap terms of the first ``n_stays`` agents' stays ``stays`` (rows [x, y, steps, W_i]) in the
    order they came — ``MPCMotion._seed``'s valuation, operation for operation."""
    sub = np.empty(m, np.int64)
    for t in range(m):
        sub[t] = cells[idx[t]]
    out = np.empty((m, 2))
    if search:
        _search_cell_values(S, sub, ny, nx, wx, wy, kernel_c, kernel_w, out)
    else:
        _cell_values(S, rs, Ms, weights, f_max, sub, ny, nx, wx, wy, kernel_c, kernel_w, area, out)
    for t in range(m):
        c = idx[t]
        value, w = out[t, 0], out[t, 1]
        for s in range(n_stays):
            value += stay_overlap(pts[c, 0] - stays[s, 0], pts[c, 1] - stays[s, 1], stays[s, 2], w, stays[s, 3],
                                  n2_inv, n2_0, m)
        per_step[c], W[c] = value, w
        known[c] = True


@njit(cache=True, nogil=True)
def seed_stay(tx, ty, steps, Wi, pts, per_step, W, known, n2_inv, n2_0):
    """An agent stays ``steps`` steps at (tx, ty): its overlap term on every valued cell's c̃ per step."""
    rows = 0
    for c in range(known.shape[0]):
        rows += known[c]
    for c in range(known.shape[0]):
        if known[c]:
            per_step[c] += stay_overlap(pts[c, 0] - tx, pts[c, 1] - ty, steps, W[c], Wi, n2_inv, n2_0, rows)


@njit(cache=True, nogil=True)
def seed_plan(x0, in_hole, v, H, mean, cells, pts, floor, useless, n2_inv, n2_0, search,
              S, rs, Ms, weights, f_max, ny, nx, wx, wy, kernel_c, kernel_w, area, x, tally):
    """``MPCMotion._seed`` in one call: each agent j (speed ``v[j]``) heads for its lattice cell of least
    horizon cost and stays there, the cells valued on demand (``seed_pick``, ``seed_value_at``) and each
    stay's overlap added (``seed_stay``); ``x`` (H, N, 2) gets the positions and ``tally`` (2,) int64 the
    cells valued and the valuations made (each adds to it). The numbers of the
    interpreted loop it replaces, operation for operation (numpy's norm of a 2-vector is
    √(d_x² + d_y²), its ``outer`` and broadcasts elementwise products)."""
    P, N = cells.shape[0], x0.shape[0]
    per_step = np.zeros(P)
    W = np.zeros(P)
    known = np.zeros(P, np.bool_)
    stays = np.zeros((N, 4))
    n_stays = 0
    n = np.empty(P)
    want = np.empty(P, np.int64)
    for j in range(N):
        lattice_steps(pts, x0[j, 0], x0[j, 1], v[j], n)
        travel = 0.0 if in_hole[j] else 1.0
        while True:
            i, score, m = seed_pick(n, travel, H, floor, per_step, known, useless, want)
            if m == 0:
                break
            seed_value_at(want, m, cells, pts, per_step, W, known, stays, n_stays, n2_inv, n2_0, search,
                          S, rs, Ms, weights, f_max, ny, nx, wx, wy, kernel_c, kernel_w, area)
            tally[0] += m
            tally[1] += 1
        if math.isinf(score):
            tx, ty = (x0[j, 0], x0[j, 1]) if in_hole[j] else (mean[0], mean[1])
            stay = 0
        else:
            tx, ty = pts[i, 0], pts[i, 1]
            stay = max(H - int(n[i]), 0)
        dx, dy = tx - x0[j, 0], ty - x0[j, 1]
        L = math.sqrt(dx * dx + dy * dy)
        for t in range(H):
            if L > 0:
                f = min(v[j] * (t + 1), L) / L
                x[t, j, 0] = x0[j, 0] + f * dx
                x[t, j, 1] = x0[j, 1] + f * dy
            else:   # numpy's x0 + 0.0 (−0.0 becomes +0.0)
                x[t, j, 0] = x0[j, 0] + 0.0
                x[t, j, 1] = x0[j, 1] + 0.0
        if stay:
            Wi = W[i]
            stays[n_stays, 0], stays[n_stays, 1], stays[n_stays, 2], stays[n_stays, 3] = tx, ty, stay, Wi
            n_stays += 1
            seed_stay(tx, ty, float(stay), Wi, pts, per_step, W, known, n2_inv, n2_0)
    return x


# -- the POS objective ([mpc] objective = "pos") -------------------------------------------------------
@njit(cache=True, nogil=True)
def _search_models(m, pts, lx, ly, res, nx, ny, wx, wy, inv_c, norm_c, inv_w, norm_w, a, value_scale,
                   w_scale, out):
    """Kernel of SearchModels: per point x, over the cells c within the deposit window, with
    m_c = ρ*_c·q_c and f_c = N(x_c − x; Σ^R), the exact detection of one sweep of area ``a`` at x,
    G(x) = Σ_c m_c (1 − e^{−a f_c})·dA, as −value_scale·G with its gradient and Hessian in x, and
    w_scale·Σ_c m_c N(x_c − x; Σ^R/2)·dA with its derivatives (the overlap weight)."""
    n_pts = pts.shape[0]
    area = res * res
    inv_area = 1.0 / area
    ac, bc, dc = inv_c[0, 0], inv_c[0, 1], inv_c[1, 1]
    aw, bw, dw = inv_w[0, 0], inv_w[0, 1], inv_w[1, 1]
    for n in range(n_pts):
        px, py = pts[n, 0], pts[n, 1]
        cx = int(math.floor((px - lx) / res))
        cy = int(math.floor((py - ly) / res))
        s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = s8 = s9 = s10 = s11 = 0.0
        for ix in range(cx - wx, cx + wx + 1):
            if ix < 0 or ix >= nx:
                continue
            dx = lx + (ix + 0.5) * res - px
            for iy in range(cy - wy, cy + wy + 1):
                if iy < 0 or iy >= ny:
                    continue
                mc = m[ix * ny + iy]
                if mc == 0.0:
                    continue
                dy = ly + (iy + 0.5) * res - py
                gx = ac * dx + bc * dy                              # ∇_x f = f Σ⁻¹(x_c − x)
                gy = bc * dx + dc * dy
                n_c = norm_c * math.exp(-0.5 * (gx * dx + gy * dy))    # f·dA
                af = a * n_c * inv_area
                miss = math.exp(-af)
                s0 += mc * (1.0 - miss) * area
                k = mc * a * miss * n_c                             # m·a·e^{−af}·f·dA
                s1 += k * gx
                s2 += k * gy
                h = 1.0 - af                                        # ∇²(1 − e^{−af}) = a e^{−af} f ((1 − af) g gᵀ − Σ⁻¹)
                s3 += k * (h * gx * gx - ac)
                s4 += k * (h * gx * gy - bc)
                s5 += k * (h * gy * gy - dc)
                hx = aw * dx + bw * dy
                hy = bw * dx + dw * dy
                k = mc * norm_w * math.exp(-0.5 * (hx * dx + hy * dy))
                s6 += k
                s7 += k * hx
                s8 += k * hy
                s9 += k * (hx * hx - aw)
                s10 += k * (hx * hy - bw)
                s11 += k * (hy * hy - dw)
        out[n, 0], out[n, 1], out[n, 2] = -value_scale * s0, -value_scale * s1, -value_scale * s2
        out[n, 3], out[n, 4], out[n, 5] = -value_scale * s3, -value_scale * s4, -value_scale * s5
        out[n, 6], out[n, 7], out[n, 8] = w_scale * s6, w_scale * s7, w_scale * s8
        out[n, 9], out[n, 10], out[n, 11] = w_scale * s9, w_scale * s10, w_scale * s11
    return out


@njit(cache=True, nogil=True)
def _search_cell_values(m, cells, ny, nx, wx, wy, kernel_g, kernel_w, out):
    """[−value_scale·G, overlap weight] at the centres of ``cells`` (flat indices): Σ over the window of
    m_c times the tabulated ``kernel_g`` (value_scale·(1 − e^{−a f})·dA) and ``kernel_w`` (w_scale·N(·; Σ^R/2)·dA)."""
    for n in range(cells.shape[0]):
        cx, cy = cells[n] // ny, cells[n] % ny
        g_sum, w_sum = 0.0, 0.0
        for i in range(-wx, wx + 1):
            ix = cx + i
            if ix < 0 or ix >= nx:
                continue
            for j in range(-wy, wy + 1):
                iy = cy + j
                if iy < 0 or iy >= ny:
                    continue
                mc = m[ix * ny + iy]
                g_sum += mc * kernel_g[i + wx, j + wy]
                w_sum += mc * kernel_w[i + wx, j + wy]
        out[n, 0] = -g_sum
        out[n, 1] = w_sum
    return out


_NO_COUNTS = np.ones(1)   # the POS objective's valuation: no deposit counts (its law has no memory)


class SearchModels:
    """The POS objective's cost maps, in LocalModels' layout (``__call__`` (n, 12), ``at_cells`` and
    ``on_discs`` (·, 2)): under the random-search law a target in cell c is still missed with
    q_c = e^{−z_c} (the ledger's search, ``DensityLedger.search_miss``; 1 everywhere when it tracks none),
    and new effort Δz there finds p_c·q_c·(1 − e^{−Δz}), p_c = ρ*_c·dA. One full-speed sweep (area
    a = W·v_max, spread by the deposit kernel f at x) finds G(x) = Σ_c ρ*_c q_c (1 − e^{−a f_c})·dA, so

    - the value is c̃_pos(x) = −G(x)/(a·ρ*_max) ∈ [−1, 0]: minus the detection relative to a sweep of
      fresh ground at the grid's peak density, the ergodic c̃'s range and sign (−1 the best a deposit
      can do) — the MPC prefers the cells where p_c·e^{−z_c} is largest;
    - the overlap weight is W_pos(x) = (a/(2ρ*_max))·Σ_c ρ*_c q_c N(x_c − x; Σ^R/2)·dA: the NLP's overlap
      term N(d; 0, 2Σ^R)(W_a + W_b) is then the second-order loss a²Σ_c ρ*_c q_c f_a f_b·dA/(a·ρ*_max)
      of two sweeps on the same ground (f_a f_b = N(d; 0, 2Σ^R) N(x_c − midpoint; Σ^R/2)).

    ``counts`` and ``weights`` (the ergodic look-ahead's deposit counts) are accepted and ignored: the
    detection law has no memory to look ahead over. The NLP multiplies a stage's value by ‖u_t‖²/v_max²
    (the sweep's area is W·‖u‖: a parked agent finds nothing); see ``TeamNLP``."""

    def __init__(self, grid, mass_cov: np.ndarray, sweep_area: float):
        if not sweep_area > 0:
            raise ValueError(f"sweep_area must be > 0, got {sweep_area}")
        self.grid = grid
        self.sweep_area = float(sweep_area)
        self.inv_c = np.linalg.inv(mass_cov)
        self.inv_w = np.linalg.inv(0.5 * mass_cov)
        self.norm_c = grid.cell_area / (2 * math.pi * math.sqrt(np.linalg.det(mass_cov)))
        self.norm_w = grid.cell_area / (2 * math.pi * math.sqrt(np.linalg.det(0.5 * mass_cov)))
        peak = float(grid.rho_star.max())
        if not peak > 0:
            raise ValueError("the POS objective needs a reference with positive mass")
        self.value_scale = 1.0 / (self.sweep_area * peak)
        self.w_scale = self.sweep_area / (2.0 * peak)
        wx, wy = grid.window
        ox, oy = np.meshgrid(np.arange(-wx, wx + 1) * grid.resolution, np.arange(-wy, wy + 1) * grid.resolution,
                             indexing="ij")
        d = np.stack([ox, oy], axis=-1)
        kernel_c = self.norm_c * libm.exp(-0.5 * np.einsum("...i,ij,...j->...", d, self.inv_c, d))   # f·dA
        kernel_w = self.norm_w * libm.exp(-0.5 * np.einsum("...i,ij,...j->...", d, self.inv_w, d))
        #: the window's tabulated sums on cell centres: value_scale·(1 − e^{−a f})·dA and w_scale·N(·; Σ^R/2)·dA
        self.kernel_g = self.value_scale * (1.0 - libm.exp(-self.sweep_area * kernel_c / grid.cell_area)) \
            * grid.cell_area
        self.kernel_w = self.w_scale * kernel_w
        self._floor = -1.001 * peak * float(self.kernel_g.sum())   # see ``floor``
        self._remaining = None

    def remaining(self, ledger) -> np.ndarray:
        """(cells,) m_c = ρ*_c·q_c, the density of targets not yet found (flat), made once per ledger step."""
        key = (id(ledger), ledger.k, ledger.M)
        if self._remaining is None or self._remaining[0] != key:
            rs = ledger.kernel_view().rho_star
            miss = getattr(ledger, "search_miss", lambda: None)()
            # read only like ρ*, with or without a search: the kernels compile for one array type
            self._remaining = (key, read_only(rs if miss is None else rs * miss))
        return self._remaining[1]

    def __call__(self, ledger, points: np.ndarray, counts=None, weights=None) -> np.ndarray:
        """(n, 12) rows [c̃_pos, its gradient (2) and Hessian (xx, xy, yy), W_pos, …] at ``points`` (n, 2)."""
        g = self.grid
        pts = np.ascontiguousarray(np.asarray(points, dtype=float).reshape(-1, 2))
        out = np.empty((len(pts), 12))
        return _search_models(self.remaining(ledger), pts, float(g.lower[0]), float(g.lower[1]),
                              float(g.resolution), int(g.shape[0]), int(g.shape[1]), int(g.window[0]),
                              int(g.window[1]), self.inv_c, self.norm_c, self.inv_w, self.norm_w,
                              self.sweep_area, self.value_scale, self.w_scale, out)

    def at_cells(self, ledger, cells: np.ndarray, counts=None, weights=None) -> np.ndarray:
        """(n, 2) [c̃_pos, W_pos] at the centres of ``cells`` (flat indices)."""
        g = self.grid
        _, m, _, _, _, _, kernel_g, kernel_w = self.valuation(ledger)
        cells = np.ascontiguousarray(cells, dtype=np.int64)
        return _search_cell_values(m, cells, int(g.shape[1]), int(g.shape[0]), int(g.window[0]), int(g.window[1]),
                                   kernel_g, kernel_w, np.empty((len(cells), 2)))

    def valuation(self, ledger, counts=None, weights=None) -> tuple:
        """``LocalModels.valuation``'s tuple for the POS objective: (search = True, m_c, m_c, and unused counts,
        weights and f_max, kernel_g, kernel_w) — m_c (``remaining``) in both of the ergodic kernel's S and ρ*
        places, so both objectives pass arrays of one type."""
        m = self.remaining(ledger)
        return True, m, m, _NO_COUNTS, _NO_COUNTS, 0.0, self.kernel_g, self.kernel_w

    def floor(self, weights=None) -> float:
        """A lower bound of c̃_pos at every cell centre (``at_cells``): −Σ m_c·``kernel_g`` with m_c ≤ the grid's
        peak ρ*, shaved by 0.1 % for the sums' rounding."""
        return self._floor

    def on_discs(self, ledger, centres: np.ndarray, disc: np.ndarray, reach: float, counts=None, weights=None):
        """As ``LocalModels.on_discs``: (count (n,), cell centres (n, D, 2), [c̃_pos, W_pos] (n, D, 2)) of the
        cells at the offsets ``disc`` (D, 2) from each centre's cell, on the grid and within ``reach``."""
        g = self.grid
        centres = np.asarray(centres, dtype=float).reshape(-1, 2)
        n, D = len(centres), len(disc)
        cell = np.floor((centres - g.lower) / g.resolution).astype(np.int64)
        ij = cell[:, None, :] + np.asarray(disc, dtype=np.int64)[None]                 # (n, D, 2)
        pts = g.lower + (ij + 0.5) * g.resolution
        ok = ((ij[..., 0] >= 0) & (ij[..., 0] < g.shape[0]) & (ij[..., 1] >= 0) & (ij[..., 1] < g.shape[1])
              & (np.sqrt(((pts - centres[:, None]) ** 2).sum(axis=-1)) <= reach))
        count = ok.sum(axis=1)
        out_pts, out = np.empty((n, D, 2)), np.empty((n, D, 2))
        for r in range(n):
            keep = np.flatnonzero(ok[r])
            out_pts[r, :len(keep)] = pts[r, keep]
            out[r, :len(keep)] = self.at_cells(ledger, ij[r, keep, 0] * g.shape[1] + ij[r, keep, 1])
        return count, out_pts, out
