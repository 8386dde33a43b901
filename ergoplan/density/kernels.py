"""Compiled kernels of the density core (numba, cached on disk).

The ledger keeps S = Σ_{i≤k} Σ_j f_i^j (each agent j its own kernel f^j) and M = N(k+1) (the deposits
made: agents on the ground make none), so that
ρ_k = S/M (eq. 4) and φ_k = S/M − ρ* (eq. 5). V_k (eq. 6) is kept *incrementally* and exactly:

    M·V_k/dA = Σ_P (S − M ρ*) + Σ_N (M ρ* − S),   P = {S ≥ M ρ*}, N = the rest,

so with the four sums S_P, R_P = Σ_P ρ*, S_N, R_N the value is (S_P − M R_P + M R_N − S_N)·dA/M.
A deposit changes S only in its window, where the cells are re-classified directly. Between
deposits a cell of P with ρ* > 0 leaves P exactly when M exceeds its threshold S/ρ*; those thresholds
live in a calendar of buckets by their integer part (M only grows), so each step costs
O(window·N + crossings), not O(grid).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

# sums[] slots
SP, RP, SN, RN, OMEGA2 = 0, 1, 2, 3, 4


# ---------------------------------------------------------------------------------------------
# the thresholds' calendar: the cells of P that may leave it, bucketed by their threshold's integer part
# ---------------------------------------------------------------------------------------------
# A tracked cell c has a key (``key[c]``, a lower bound of its threshold S_c/ρ*_c while it is in P; a
# cell that left P may stay tracked until its key comes due) and sits in a singly linked list (``nxt``) at
# ``slot[c]`` (−1: not tracked). Slot ⌊key⌋ mod R of a ring of R buckets holds the keys with ⌊key⌋ in
# [cursor, cursor + R) (R = len(head) − 1, a power of two), slot R (the spill) the keys beyond; ``head[s]``
# is the first cell of slot s (−1: none). ``cal`` holds the cursor (every key below it has been taken) and
# ⌊the least key⌋ in the spill (``_NO_SPILL``: none). M only grows, so a step takes the buckets from the
# cursor up to ⌊M⌋, each list whole: an insertion and a taking are O(1), where a binary heap's were
# O(log cells) and missed the cache on a large grid, and no cell is ever unlinked from the middle of a list.
CAL_CURSOR, CAL_SPILL = 0, 1
_NO_SPILL = 2**62


def calendar_arrays(n_cells: int, buckets: int = 4096):
    """A fresh, empty calendar over ``n_cells`` cells with a ring of ``buckets`` (a power of two):
    (key, nxt, slot, head, cal)."""
    if buckets < 2 or buckets & (buckets - 1):
        raise ValueError(f"buckets must be a power of two >= 2, got {buckets}")
    cal = np.array([0, _NO_SPILL], dtype=np.int64)
    # cells and slots fit int32 (options.MAX_CELLS): less memory for a clone to copy and the cache to hold.
    # key and nxt are read only at tracked cells, which wrote them: left unwritten (a large grid's pages
    # are then not resident until used)
    cell = np.int32 if n_cells < 2**31 else np.int64
    return (np.empty(n_cells), np.empty(n_cells, dtype=cell), np.full(n_cells, -1, dtype=np.int32),
            np.full(buckets + 1, -1, dtype=cell), cal)


@njit(cache=True, nogil=True, inline="always")
def _cal_link(nxt, slot, head, c, s):
    nxt[c] = head[s]
    head[s] = c
    slot[c] = s


@njit(cache=True, nogil=True)
def _cal_insert(key, nxt, slot, head, cal, c, value):
    """Track cell c (untracked) with key ``value``, at its bucket or (beyond the ring) in the spill."""
    key[c] = value
    R = head.shape[0] - 1
    cursor = cal[CAL_CURSOR]
    if value < cursor + R:
        _cal_link(nxt, slot, head, c, max(int(value), cursor) & (R - 1))
    else:
        _cal_link(nxt, slot, head, c, R)
        least = int(min(value, 4e18))
        if least < cal[CAL_SPILL]:
            cal[CAL_SPILL] = least


@njit(cache=True, nogil=True)
def _cal_spill_in(key, nxt, slot, head, cal):
    """Track the spill's cells again at their keys: those below cursor + R go into the ring, the rest back
    into the spill, whose least key is found anew."""
    R = head.shape[0] - 1
    c = head[R]
    head[R] = -1
    cal[CAL_SPILL] = _NO_SPILL
    while c >= 0:
        after = nxt[c]
        _cal_insert(key, nxt, slot, head, cal, c, key[c])
        c = after


@njit(cache=True, nogil=True)
def _cal_due(S, rs, positive, key, nxt, slot, head, cal, M, M_last, popped):
    """Take every tracked cell whose key is below M. A cell no longer in P (``positive``) is dropped; one
    whose threshold S/ρ* is still ≥ M (its key a stale lower bound) is tracked again at its threshold, or
    dropped past the horizon ``M_last``; the others leave P now: they are written to ``popped``, in no
    particular order. Returns their count."""
    R = head.shape[0] - 1
    n_out = 0
    while True:
        cursor = cal[CAL_CURSOR]
        if cal[CAL_SPILL] < cursor + R // 2:   # the spill's least bucket is near: into the ring
            _cal_spill_in(key, nxt, slot, head, cal)
        if cursor >= M:
            break
        s = cursor & (R - 1)
        c = head[s]
        head[s] = -1
        while c >= 0:
            after = nxt[c]
            slot[c] = -1
            if key[c] >= M:   # bucket ⌊M⌋ itself: a key in [⌊M⌋, M) is due, the rest stays
                _cal_link(nxt, slot, head, c, s)
            elif positive[c]:   # (a cell that left P in a deposit's window is dropped: nothing to take)
                threshold = S[c] / rs[c]
                if threshold >= M:   # a stale lower bound: raise it (or drop it past the horizon)
                    if threshold < M_last:
                        _cal_insert(key, nxt, slot, head, cal, c, threshold)
                else:
                    popped[n_out] = c
                    n_out += 1
            c = after
        if cursor + 1 > M:
            break
        cal[CAL_CURSOR] = cursor + 1
    return n_out


@njit(cache=True, nogil=True)
def calendar_track_all(key, nxt, slot, head, cal, cells, S, rs):
    """Track each of ``cells`` (untracked, ρ* > 0) at its threshold S/ρ*."""
    for c in cells:
        _cal_insert(key, nxt, slot, head, cal, c, S[c] / rs[c])


# ---------------------------------------------------------------------------------------------
# the deposit kernel f (eq. 2), windowed and normalised to unit mass on the grid
# ---------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def deposit_window(px, py, lx, ly, res, nx, ny, inv, wx, wy, out):
    """Fill ``out[:, :]`` with f at the window's cells up to a constant factor; return
    (ix0, iy0, nwx, nwy, scale): f = out·scale, each f with unit mass on the grid."""
    cx = int(math.floor((px - lx) / res))
    cy = int(math.floor((py - ly) / res))
    cx = min(max(cx, 0), nx - 1)
    cy = min(max(cy, 0), ny - 1)
    ix0, ix1 = max(cx - wx, 0), min(cx + wx, nx - 1)
    iy0, iy1 = max(cy - wy, 0), min(cy + wy, ny - 1)
    nwx, nwy = ix1 - ix0 + 1, iy1 - iy0 + 1
    a, b, d = inv[0, 0], inv[0, 1] + inv[1, 0], inv[1, 1]
    qmin = np.inf
    for i in range(nwx):
        dx = lx + (ix0 + i + 0.5) * res - px
        for j in range(nwy):
            dy = ly + (iy0 + j + 0.5) * res - py
            q = a * dx * dx + b * dx * dy + d * dy * dy
            out[i, j] = q
            if q < qmin:
                qmin = q
    total = 0.0
    for i in range(nwx):
        for j in range(nwy):
            v = math.exp(-0.5 * (out[i, j] - qmin))  # shifted: the largest value is 1, never 0
            out[i, j] = v
            total += v
    return ix0, iy0, nwx, nwy, 1.0 / (total * res * res)


@njit(cache=True, nogil=True)
def copy_points(dst, src):
    """dst[j, :] = src[j, :] for (N, 2) points, element by element: a slice assignment makes numba compile its
    shape-mismatch message, string formatting included — seconds of a fresh cache's compile for each kernel
    family that holds one."""
    for j in range(src.shape[0]):
        dst[j, 0] = src[j, 0]
        dst[j, 1] = src[j, 1]


@njit(cache=True, nogil=True)
def _sweep_window(miss, rs, a_scale, work, ix0, iy0, nwx, nwy, ny):
    """One agent's sweep of area a over its deposit window (``deposit_window``'s ``work``, f = work·scale,
    ``a_scale`` = a·scale): q_c ← q_c·e^{−a f_c}; returns Σ ρ*_c q_c (1 − e^{−a f_c}), the probability
    found over dA."""
    found = 0.0
    for i in range(nwx):
        base = (ix0 + i) * ny + iy0
        for jj in range(nwy):
            c = base + jj
            if rs[c] > 0.0:
                q = miss[c]
                q_new = q * math.exp(-a_scale * work[i, jj])
                miss[c] = q_new
                found += rs[c] * (q - q_new)   # exact difference: Σ found telescopes to Σ ρ*_c (1 − q_c)
    return found


# ``_nrt=True`` stated: it sorts (numba's sort allocates), and compiled first from a loop without reference
# counts (``motion.paper.paper_steps``) it would otherwise inherit their absence and fail to compile
@njit(cache=True, nogil=True, _nrt=True)
def deposit_step(S, rs, positive, key, nxt, slot, head, cal, sums, hole_S, mask,
                 positions, active, step, lx, ly, res, nx, ny, inv, wx, wy, kernel, M, M_last, work, popped, sweep):
    """Add one step's deposits of the agents with ``active[j]`` (all of them but those on the ground, DESIGN
    "Endurance, sorties and landing"; M is the count of deposits *after* this step, ``step`` the step k they
    make) and restore the P/N split for the new M. Returns M·V_k/dA's numerator (S_P − M R_P + M R_N − S_N).

    ``M_last`` is the largest M the run will reach: a cell whose threshold exceeds it can never
    leave P (until its next deposit re-classifies it), so it is kept out of the calendar.
    ``sweep`` (``density.search.SweepState``; zero-length ``width``: none) gets the step's search effort
    on the same windows: agent j, if airborne, sweeps W_j·|p_{k+1} − p_k| (nothing on the first deposit),
    and POS_k, Z_k are recorded at ``step``. V_k does not depend on it.
    Agent j deposits its own kernel: ``inv[kernel[j]]`` ((Σ^R)⁻¹, a stack (n_kernels, 2, 2)) within its
    half-window ``wx[kernel[j]]``, ``wy[kernel[j]]`` (``work`` holds the widest); one kernel for a team
    whose agents share Σ^R (``Grid.kernels_of``).
    Returns NaN, depositing nothing, if an active agent's position is not finite."""
    for j in range(positions.shape[0]):
        if active[j] and not (math.isfinite(positions[j, 0]) and math.isfinite(positions[j, 1])):
            return np.nan
    tracking = sweep.width.shape[0] > 0
    sweeping = tracking and sweep.acc[2] > 0.0
    found, swept = 0.0, 0.0
    # the sums in locals (registers) for the loop, updated in the same order as cell by cell
    sp, rp, sn, rn, omega2 = sums[SP], sums[RP], sums[SN], sums[RN], sums[OMEGA2]
    for j in range(positions.shape[0]):
        if not active[j]:
            continue
        kj = kernel[j]
        ix0, iy0, nwx, nwy, scale = deposit_window(positions[j, 0], positions[j, 1], lx, ly, res, nx, ny,
                                                   inv[kj], wx[kj], wy[kj], work)
        if sweeping and sweep.airborne[j]:
            dx, dy = positions[j, 0] - sweep.last[j, 0], positions[j, 1] - sweep.last[j, 1]
            a = sweep.width[j] * math.sqrt(dx * dx + dy * dy)
            if a > 0.0:
                found += _sweep_window(sweep.miss, sweep.rho_star, a * scale, work, ix0, iy0, nwx, nwy, ny)
                swept += a
        for i in range(nwx):
            base = (ix0 + i) * ny + iy0
            for jj in range(nwy):
                c = base + jj
                f = work[i, jj] * scale
                s_old = S[c]
                r = rs[c]
                if positive[c]:
                    sp -= s_old
                    rp -= r
                else:
                    sn -= s_old
                    rn -= r
                s_new = s_old + f
                S[c] = s_new
                bits = mask[c]
                if bits != 0:
                    omega2 += f
                    h = 0
                    while bits != 0:
                        if bits & np.uint64(1):
                            hole_S[h] += f
                        bits >>= np.uint64(1)
                        h += 1
                if s_new >= M * r:
                    positive[c] = True
                    sp += s_new
                    rp += r
                    # a deposit only raises the threshold: a key already tracked stays as a lower
                    # bound and is corrected lazily when its bucket comes due
                    if slot[c] < 0 and s_new < M_last * r:
                        _cal_insert(key, nxt, slot, head, cal, c, s_new / r)
                else:
                    # a cell leaving P stays tracked: dropped when its bucket comes due, or still
                    # tracked, its key a lower bound, if it comes back first
                    positive[c] = False
                    sn += s_new
                    rn += r
    # cells whose threshold S/ρ* has been passed by M move from P to N; applied in cell order so
    # that the sums (and so V_k to the last bit) do not depend on the calendar's layout
    n_out = _cal_due(S, rs, positive, key, nxt, slot, head, cal, M, M_last, popped)
    if n_out > 1:
        popped[:n_out].sort()
    for t in range(n_out):
        c = popped[t]
        positive[c] = False
        sp -= S[c]
        rp -= rs[c]
        sn += S[c]
        rn += rs[c]
    sums[SP], sums[RP], sums[SN], sums[RN], sums[OMEGA2] = sp, rp, sn, rn, omega2
    if tracking:
        acc = sweep.acc
        acc[0] += found * sweep.cell_area
        acc[1] += swept
        acc[2] = 1.0
        copy_points(sweep.last, positions)
        k = step
        if k < sweep.POS.shape[0]:
            sweep.POS[k] = acc[0]
            sweep.Z[k] = acc[1]
    return sp - M * rp + M * rn - sn


@njit(cache=True, nogil=True)
def ergodic_series(cx, cy, weight, inv_h, Lambda, phi, C, count, out):
    """The spectral ergodic metric after each step t: C_k += Σ_j w_j^t cx[t, j, k_1]·cy[t, j, k_2] (the
    trajectory's cosine sums, f_k = cx·cy/h_k), then out[t] = Σ_k Λ_k (C_k/(h_k·count) − φ_k)² with count
    the samples so far (c_k = 0 before the first). ``cx``, ``cy`` (T, N, K), ``weight`` (T, N); ``C``
    (K, K) and ``count`` (1,) carry over between calls. Returns nothing."""
    T, n, K = cx.shape
    for t in range(T):
        for j in range(n):
            w = weight[t, j]
            if w != 0.0:
                count[0] += w
                for a in range(K):
                    wa = w * cx[t, j, a]
                    for b in range(K):
                        C[a, b] += wa * cy[t, j, b]
        inv = 1.0 / count[0] if count[0] > 0.0 else 0.0
        total = 0.0
        for a in range(K):
            for b in range(K):
                d = C[a, b] * inv_h[a, b] * inv - phi[a, b]
                total += Lambda[a, b] * d * d
        out[t] = total


# ---------------------------------------------------------------------------------------------
# point values: bilinear on the cell-centre lattice, gradient from central differences
# ---------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _lattice(p, l, res, n):
    u = (p - l) / res - 0.5
    if n == 1:
        return 0, 0, 0.0
    i0 = int(math.floor(u))
    i0 = min(max(i0, 0), n - 2)
    t = min(max(u - i0, 0.0), 1.0)
    return i0, i0 + 1, t


@njit(cache=True, nogil=True)
def _cell_value(S, rs, M, c, which):
    # which: 0 → ρ_k, 1 → ρ*, 2 → φ_k
    if which == 0:
        return S[c] / M
    if which == 1:
        return rs[c]
    return S[c] / M - rs[c]


@njit(cache=True, nogil=True)
def value_at(S, rs, M, px, py, lx, ly, res, nx, ny, which):
    i0, i1, tx = _lattice(px, lx, res, nx)
    j0, j1, ty = _lattice(py, ly, res, ny)
    v00 = _cell_value(S, rs, M, i0 * ny + j0, which)
    v01 = _cell_value(S, rs, M, i0 * ny + j1, which)
    v10 = _cell_value(S, rs, M, i1 * ny + j0, which)
    v11 = _cell_value(S, rs, M, i1 * ny + j1, which)
    return (1 - tx) * ((1 - ty) * v00 + ty * v01) + tx * ((1 - ty) * v10 + ty * v11)


@njit(cache=True, nogil=True)
def _grad_cell(S, rs, M, i, j, res, nx, ny):
    im, ip = max(i - 1, 0), min(i + 1, nx - 1)
    jm, jp = max(j - 1, 0), min(j + 1, ny - 1)
    gx = 0.0
    gy = 0.0
    if ip > im:
        gx = (_cell_value(S, rs, M, ip * ny + j, 2) - _cell_value(S, rs, M, im * ny + j, 2)) / ((ip - im) * res)
    if jp > jm:
        gy = (_cell_value(S, rs, M, i * ny + jp, 2) - _cell_value(S, rs, M, i * ny + jm, 2)) / ((jp - jm) * res)
    return gx, gy


@njit(cache=True, nogil=True)
def grad_phi_at(S, rs, M, px, py, lx, ly, res, nx, ny):
    """∇φ_k at a point: central differences at the four surrounding centres, blended bilinearly."""
    i0, i1, tx = _lattice(px, lx, res, nx)
    j0, j1, ty = _lattice(py, ly, res, ny)
    g00 = _grad_cell(S, rs, M, i0, j0, res, nx, ny)
    g01 = _grad_cell(S, rs, M, i0, j1, res, nx, ny)
    g10 = _grad_cell(S, rs, M, i1, j0, res, nx, ny)
    g11 = _grad_cell(S, rs, M, i1, j1, res, nx, ny)
    gx = (1 - tx) * ((1 - ty) * g00[0] + ty * g01[0]) + tx * ((1 - ty) * g10[0] + ty * g11[0])
    gy = (1 - tx) * ((1 - ty) * g00[1] + ty * g01[1]) + tx * ((1 - ty) * g10[1] + ty * g11[1])
    return gx, gy


@njit(cache=True, nogil=True, inline="always")
def _first_at_least(cells, lo, value):
    """Binary search: the first position from ``lo`` on where the ascending ``cells`` reach ``value``."""
    hi = cells.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if cells[mid] < value:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True, nogil=True, inline="always")
def _nearest_in_range(S, rs, M, cells, lo, hi, px, py, lx, ly, res, ny, best, bc):
    """The least (distance², flat index) with S < M·ρ* among ``cells[lo:hi]`` and (``best``, ``bc``)."""
    for t in range(lo, hi):
        c = cells[t]
        if S[c] < M * rs[c]:
            cx = lx + (c // ny + 0.5) * res
            cy = ly + (c % ny + 0.5) * res
            d2 = (cx - px) ** 2 + (cy - py) ** 2
            if d2 < best or (d2 == best and c < bc):
                best = d2
                bc = c
    return best, bc


@njit(cache=True, nogil=True, inline="always")
def _nearest_in_rows(S, rs, M, cells, lo, ix, ra, rb, px, py, lx, ly, res, ny, best, bc):
    """``_nearest_in_range`` over the cells of column ``ix`` in rows [ra, rb] (found from position ``lo`` of
    the ascending ``cells``). Returns (best, bc, the position after the column's rows)."""
    lo = _first_at_least(cells, lo, ix * ny + ra)
    hi = _first_at_least(cells, lo, ix * ny + rb + 1)
    best, bc = _nearest_in_range(S, rs, M, cells, lo, hi, px, py, lx, ly, res, ny, best, bc)
    return best, bc, hi


@njit(cache=True, nogil=True)
def nearest_deficit(S, rs, M, cells, px, py, lx, ly, res, ny):
    """Nearest cell centre among ``cells`` with φ_k < 0 (eq. 11); (nan, nan) if there is none. Among
    cells at the same distance the lowest flat index wins. ``cells`` are flat indices ``ix·ny + iy``,
    strictly ascending (as Grid builds them).

    The result is that of scanning every cell — the least (distance², flat index), which does not depend
    on the order cells are met in — found in growing windows of the cells around the agent's: in a window
    of columns [a, b] × rows [r0, r1] each column's hole cells are one contiguous run of ``cells`` (binary
    search). A cell outside the window lies beyond one of its sides, whose centre line is at least ``gap``
    away (e.g. columns < a: centre x ≤ lx + (a − ½)·res), so once the best found is nearer than the least
    gap (less a rounding margin) no cell outside can beat or tie it. Each window scans only the cells the
    last one did not, and is the last one's doubled while nothing is found, else just wide enough for the
    best found to be proven (one cell more than its distance). The search ends with a plain scan once the
    window spans all of the hole's columns."""
    n = cells.shape[0]
    if n == 0:
        return np.nan, np.nan
    ux = (px - lx) / res
    uy = (py - ly) / res
    full = not (math.isfinite(ux) and math.isfinite(uy))
    ix_lo = cells[0] // ny
    ix_hi = cells[n - 1] // ny
    ax = ay = 0
    if not full:   # the agent's cell, clamped to the hole's columns and the grid's rows (ux may be huge)
        ax = int(math.floor(min(max(ux, float(ix_lo)), float(ix_hi))))
        ay = int(math.floor(min(max(uy, 0.0), float(ny - 1))))
    # absolute rounding margin on coordinates (grid units): far above the few ulps of the centres
    err = 1e-12 * (abs(lx) + abs(ly) + abs(px) + abs(py) + (ix_hi + ny + 2) * res)
    best, bc = np.inf, -1
    pa, pb, p0, p1 = 1, 0, 1, 0   # the window scanned before (none yet: empty)
    w = 4
    while True:
        a, b = max(ax - w, ix_lo), min(ax + w, ix_hi)
        r0, r1 = max(ay - w, 0), min(ay + w, ny - 1)
        full = full or (a == ix_lo and b == ix_hi)
        if full:   # every cell (those scanned before again: the least pair does not change)
            best, bc = _nearest_in_range(S, rs, M, cells, 0, n, px, py, lx, ly, res, ny, best, bc)
            break
        lo = 0
        for ix in range(a, b + 1):
            if pa <= ix <= pb:   # this column's rows [p0, p1] were scanned: the rows below and above them
                if r0 < p0:
                    best, bc, lo = _nearest_in_rows(S, rs, M, cells, lo, ix, r0, p0 - 1, px, py, lx, ly, res, ny,
                                                    best, bc)
                if p1 < r1:
                    best, bc, lo = _nearest_in_rows(S, rs, M, cells, lo, ix, p1 + 1, r1, px, py, lx, ly, res, ny,
                                                    best, bc)
            else:
                best, bc, lo = _nearest_in_rows(S, rs, M, cells, lo, ix, r0, r1, px, py, lx, ly, res, ny, best, bc)
        pa, pb, p0, p1 = a, b, r0, r1
        if best < np.inf:
            gap = np.inf   # the least distance from the agent to a cell centre outside the window
            if a > ix_lo:
                gap = min(gap, px - (lx + (a - 0.5) * res))
            if b < ix_hi:
                gap = min(gap, lx + (b + 1.5) * res - px)
            if r0 > 0:
                gap = min(gap, py - (ly + (r0 - 0.5) * res))
            if r1 < ny - 1:
                gap = min(gap, ly + (r1 + 1.5) * res - py)
            gap -= err
            if gap > 0.0 and best < gap * gap * (1.0 - 1e-9):
                break
            # wide enough that the centre lines lie past the best distance: one cell more than it
            w = max(w + 1, int(math.ceil(math.sqrt(best) / res)) + 2)
        else:
            w *= 2
    if bc < 0:
        return np.nan, np.nan
    return lx + (bc // ny + 0.5) * res, ly + (bc % ny + 0.5) * res
