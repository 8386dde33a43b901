"""The paper's motion laws (Section V) for the whole team, one compiled step.

- transit: straight at the target hole's mean, step min(v_max, distance) — never past it;
- in the hole: nearest point (eqs. 10–11, g = nearest centre of a target-hole cell with φ_k < 0),
  gradient (eq. 12, descent direction −∇φ_k) or combined (eqs. 13–14, r = ρ_k/(ρ_k + ρ*) at the agent),
  always at v_max as the paper writes them.
Each agent moves at its own v_max (``v_max[j]``: a mixed team's speeds; the same value for every agent of
a uniform team). Positions are clipped to the domain, which only shortens a step.

``paper_steps`` runs several whole-team steps (the law, then the ledger's deposit) in one compiled call
while the schedule has promised to stay (``Mission.advance_decided``): the same kernels in the same
order as one ``paper_step`` and one ``DensityLedger.deposit`` per step.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..density.kernels import copy_points, deposit_step, grad_phi_at, nearest_deficit, value_at
from ..options import SHAVES_BEFORE_DOUBLING

LAWS = {"nearest": 0, "gradient": 1, "combined": 2}
LAW_NEAREST, LAW_GRADIENT, LAW_COMBINED = 0, 1, 2


# ---------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def paper_step(S, rs, M, positions, in_hole, target_mean, cells, law, v_max,
               lx, ly, ux, uy, res, nx, ny, out):
    """Next positions of all agents. In transit: straight at the target mean, step min(v_max, dist).
    In the hole: the nearest (10–11), gradient (12, descent −∇φ) or combined (13–14) law at v_max.
    ``v_max`` (N,): agent j's own limit v_max[j] (grid units / step)."""
    for j in range(positions.shape[0]):
        vm = v_max[j]
        px, py = positions[j, 0], positions[j, 1]
        sx, sy = 0.0, 0.0
        if not in_hole[j]:
            dx, dy = target_mean[0] - px, target_mean[1] - py
            dist = math.sqrt(dx * dx + dy * dy)
            if dist > 0.0:
                step = min(vm, dist)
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
            sx = vm * (r * nxd + (1.0 - r) * gxd)
            sy = vm * (r * nyd + (1.0 - r) * gyd)
            norm = math.sqrt(sx * sx + sy * sy)
            if norm > vm:  # rounding guard: a convex blend of unit vectors
                sx, sy = sx * vm / norm, sy * vm / norm
        ox, oy = min(max(px + sx, lx), ux), min(max(py + sy, ly), uy)
        # p + s rounds to the nearest float: the move made may exceed v_max by an ulp; shorten it until not
        # (by 1e-15 at a time, SHAVES_BEFORE_DOUBLING times, then doubling: an ulp of p may be a large share
        # of a tiny v_max)
        shave, shaves = 1e-15, 0
        while math.sqrt((ox - px) * (ox - px) + (oy - py) * (oy - py)) > vm:
            sx, sy = sx * (1.0 - shave), sy * (1.0 - shave)
            ox, oy = min(max(px + sx, lx), ux), min(max(py + sy, ly), uy)
            shaves += 1
            if shaves >= SHAVES_BEFORE_DOUBLING:
                shave = min(2.0 * shave, 0.5)
        out[j, 0] = ox
        out[j, 1] = oy
    return out


# why ``paper_steps`` stopped before its step budget
RAN, DEFICIT_REACHED, MAY_ARRIVE, STEP_BY_STEP = 0, 1, 2, 3


@njit(cache=True, nogil=True)
def _surely_outside(px, py, hole_kind, mean, inv_cov, radius, mask, bit, lx, ly, ux, uy, res, nx, ny):
    """True only if the point is certainly outside the hole as ``Grid.in_hole`` decides it: its
    ellipse (kind 0; a rounding margin on the quadratic form, which numpy may sum differently) or
    its cells (kind 1, the same arithmetic as ``Grid.in_hole``)."""
    if hole_kind == 0:
        dx, dy = px - mean[0], py - mean[1]
        q = (dx * inv_cov[0, 0] + dy * inv_cov[1, 0]) * dx + (dx * inv_cov[0, 1] + dy * inv_cov[1, 1]) * dy
        size = (abs(dx * inv_cov[0, 0] * dx) + abs(dy * inv_cov[1, 0] * dx) + abs(dx * inv_cov[0, 1] * dy)
                + abs(dy * inv_cov[1, 1] * dy))
        return q - 1e-12 * size > radius * radius
    if not (lx <= px <= ux and ly <= py <= uy):
        return True
    ix = min(max(int(math.floor((px - lx) / res)), 0), nx - 1)
    iy = min(max(int(math.floor((py - ly) / res)), 0), ny - 1)
    return ((mask[ix * ny + iy] >> bit) & np.uint64(1)) == 0


@njit(cache=True, nogil=True, _nrt=False)
def paper_steps(n_steps, deficit_above, dep, M, positions, in_hole, hole, mean, cells, law, v_max,
                lx, ly, ux, uy, res, nx, ny, hole_kind, hole_inv_cov, radius, V_sum, V_out, pos_out, new, everyone):
    """Up to ``n_steps`` whole-team steps toward or in hole ``hole`` (1-based; ``mean``, ``cells``): each
    ``paper_step`` at ρ_k then ``deposit_step`` (``dep``: the ledger's ``DepositState``, M the deposits
    so far), ``positions`` (N, 2) updated in place. Stops early, before a step, when the hole's deficit
    ∫_X (ρ* − ρ_k) dx ≤ ``deficit_above`` (mass; NaN: never) or the step would pass the ledger's horizon
    or not deposit (non-finite) or not be recorded (the search record full; all left to the step-by-step path), and after a step in which an agent
    not yet ``in_hole`` may have entered the hole (left to the tracker to classify). ``V_out``/``pos_out``
    (empty: not kept) get V_{k+1} … and positions[k+1] … of the steps made. ``new`` (N, 2) is scratch for
    a step's positions and ``everyone`` (N,) all True, the active mask of a whole team in the air.
    Returns (steps made, why it stopped, M, V_k of the last step, V_sum + Σ of the V_k made).

    Compiled without numba's reference counts (``_nrt=False``): it allocates nothing, and the arrays it
    is given stay its caller's, so the kernels it calls get them uncounted — no atomic count in and out
    of each call, every step, also of ``dep``'s twenty-odd arrays (docs/results.md, session 38). A kernel it
    calls that allocates states ``_nrt=True`` (``deposit_step``), else it would inherit the loop's setting
    when compiled from it."""
    n = positions.shape[0]
    keep = V_out.shape[0] > 0
    bit = np.uint64(hole - 1)
    V = np.nan
    everyone_in = True
    for j in range(n):
        everyone_in = everyone_in and in_hole[j]
    for step in range(n_steps):
        why = step_room(dep, M, n, hole, deficit_above)
        if why != RAN:
            return step, why, M, V, V_sum
        paper_step(dep.S, dep.rs, M, positions, in_hole, mean, cells, law, v_max, lx, ly, ux, uy, res, nx, ny, new)
        V_next = team_deposit(dep, new, everyone, M + n, n)
        if V_next != V_next:   # nothing was deposited
            return step, STEP_BY_STEP, M, V, V_sum
        M, V = M + n, V_next
        V_sum = take_step(positions, new, V, V_sum, step, keep, V_out, pos_out)
        if not everyone_in and may_arrive(new, in_hole, hole_kind, mean, hole_inv_cov, radius, dep.mask, bit,
                                          lx, ly, ux, uy, res, nx, ny):
            return step + 1, MAY_ARRIVE, M, V, V_sum
    return n_steps, RAN, M, V, V_sum


@njit(cache=True, nogil=True)
def step_room(dep, M, n, hole, deficit_above):
    """Before a whole-team step of a compiled run: RAN if it may be made, DEFICIT_REACHED when hole
    ``hole``'s deficit ∫_X (ρ* − ρ_k) dx ≤ ``deficit_above`` (mass; NaN: never), STEP_BY_STEP when it would
    pass the ledger's horizon or the search record is full (the ledger's deposit grows it)."""
    if deficit_above == deficit_above:   # the same arithmetic as DensityLedger.hole_deficit
        if dep.hole_target[hole - 1] - dep.hole_S[hole - 1] * dep.cell_area / M <= deficit_above:
            return DEFICIT_REACHED
    M_next = M + n
    if M_next > dep.M_last:
        return STEP_BY_STEP
    if dep.sweep.width.shape[0] > 0 and int(M_next + 0.5) // n > dep.sweep.POS.shape[0]:
        return STEP_BY_STEP
    return RAN


@njit(cache=True, nogil=True)
def team_deposit(dep, new, everyone, M_next, n):
    """``deposit_step`` of the team at ``new`` (N, 2) bringing the deposits to ``M_next``: V_{k+1} clamped to
    [0, 2] as ``DensityLedger.deposit``'s min(max(V, 0), 2), or NaN when nothing was deposited."""
    num = deposit_step(dep.S, dep.rs, dep.positive, dep.key, dep.nxt, dep.slot, dep.head, dep.cal,
                       dep.sums, dep.hole_S, dep.mask, new, everyone, int(M_next + 0.5) // n - 1,
                       dep.lx, dep.ly, dep.res, dep.nx, dep.ny, dep.inv_cov,
                       dep.wx, dep.wy, dep.kernel, M_next, dep.M_last, dep.work, dep.popped, dep.sweep)
    if num != num:
        return num
    V = num * dep.cell_area / M_next
    if 0.0 > V:
        V = 0.0
    if 2.0 < V:
        V = 2.0
    return V


@njit(cache=True, nogil=True)
def take_step(positions, new, V, V_sum, step, keep, V_out, pos_out):
    """The step made: the positions moved to ``new``, V_k summed and (``keep``) recorded; the new V_sum."""
    copy_points(positions, new)
    if keep:
        V_out[step] = V
        copy_points(pos_out[step], new)
    return V_sum + V


@njit(cache=True, nogil=True)
def may_arrive(new, in_hole, hole_kind, mean, hole_inv_cov, radius, mask, bit, lx, ly, ux, uy, res, nx, ny):
    """Whether an agent not yet ``in_hole`` may have entered the hole at ``new`` (left to the tracker)."""
    for j in range(new.shape[0]):
        if not in_hole[j] and not _surely_outside(new[j, 0], new[j, 1], hole_kind, mean, hole_inv_cov,
                                                  radius, mask, bit, lx, ly, ux, uy, res, nx, ny):
            return True
    return False


class PaperMotion:
    """The paper's laws as a motion model: ``step(ledger, positions, in_hole, target)``."""

    name = "paper"
    stateful = False   # each step reads only the ledger and the positions: a mission with it can be cloned

    def __init__(self, grid, v_max, law: str = "combined"):
        if law not in LAWS:
            raise ValueError(f"law must be one of {', '.join(LAWS)}, got {law!r}")
        self.grid = grid
        #: each agent's v_max (N,) (grid units / step), or one value (1,) for every agent
        self.v_maxes = np.ascontiguousarray(np.atleast_1d(np.asarray(v_max, dtype=float)))
        self.v_max = float(self.v_maxes.min())   # the slowest: what the whole team keeps together
        self.law = law
        self._law = LAWS[law]
        self._geometry = (float(grid.lower[0]), float(grid.lower[1]), float(grid.upper[0]), float(grid.upper[1]),
                          float(grid.resolution), int(grid.shape[0]), int(grid.shape[1]))
        self._holes = {}   # target → (mean, cells), read once
        self._hole_kind = 0 if grid.hole_kind == "ellipse" else 1
        self._no_record = (np.empty(0), np.empty((0, 0, 2)))

    def stats(self) -> dict:
        return {}

    def v_of(self, n: int, group=None) -> np.ndarray:
        """(n,) v_max of the agents (``group``: their indices in the team; None: the first n)."""
        if self.v_maxes.shape[0] == 1:
            return np.full(int(n), self.v_maxes[0])
        return self.v_maxes[:int(n)] if group is None else np.ascontiguousarray(self.v_maxes[group])

    def _hole(self, target: int):
        hole = self._holes.get(target)
        if hole is None:
            g = self.grid
            hole = self._holes[target] = (g.means[target - 1], g.hole_cell_indices(target))
        return hole

    def steps(self, ledger, positions: np.ndarray, in_hole: np.ndarray, target: int, n_steps: int,
              deficit_above: float | None, V_sum: float, record=None):
        """Up to ``n_steps`` whole-team steps of ``step`` and ``ledger.deposit`` in one compiled call
        (``paper_steps``: when and why it stops early). ``record``: (V, positions) arrays for the steps
        made, else None. Returns (new positions, steps made, why it stopped, V_sum + Σ V_k made); the
        ledger is advanced by those steps."""
        lx, ly, ux, uy, res, nx, ny = self._geometry
        g = self.grid
        mean, cells = self._hole(target)
        pos = positions.copy()
        V_out, pos_out = self._no_record if record is None else record
        made, why, M, V, V_sum = paper_steps(
            n_steps, np.nan if deficit_above is None else deficit_above, ledger.deposit_state(), ledger.M, pos,
            in_hole, target, mean, cells, self._law, self.v_of(len(pos)), lx, ly, ux, uy, res, nx, ny,
            self._hole_kind, g.hole_inv_cov[target - 1], g.radius, V_sum, V_out, pos_out, np.empty_like(pos),
            np.ones(len(pos), dtype=np.bool_))
        ledger.deposited(made, V)
        return pos, made, why, V_sum

    def step(self, ledger, positions: np.ndarray, in_hole: np.ndarray, target) -> np.ndarray:
        """Next (N, 2) positions; ``in_hole[j]`` says agent j has reached its target hole: ``target``
        (1-based), the team's, or an (N,) array of each agent's (a split team; agents move independently,
        so each group sharing a hole takes the same compiled step)."""
        lx, ly, ux, uy, res, nx, ny = self._geometry
        S, rho_star, M = ledger.kernel_view()
        if not isinstance(target, np.ndarray) or target.ndim == 0:   # the whole team's hole
            mean, cells = self._hole(int(target))
            return paper_step(S, rho_star, M, positions, in_hole, mean, cells, self._law,
                              self.v_of(len(positions)), lx, ly, ux, uy, res, nx, ny, np.empty(positions.shape))
        out = np.empty_like(positions)
        for hole in np.unique(target):
            group = np.flatnonzero(target == hole)
            mean, cells = self._hole(int(hole))
            out[group] = paper_step(S, rho_star, M, np.ascontiguousarray(positions[group]), in_hole[group], mean,
                                    cells, self._law, self.v_of(len(group), group), lx, ly, ux, uy, res, nx,
                                    ny, np.empty((len(group), 2)))
        return out
