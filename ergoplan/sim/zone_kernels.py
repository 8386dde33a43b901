"""Several whole-team steps of the paper's laws on a map with zones in one compiled call
(``zone_steps``, what ``motion.paper.paper_steps`` is without zones): the law, the transit along the free
path (``maps.zones.TransitGuide``), the zones' check and clip (``maps.compiled``) and the deposit, in the
interpreted ``Mission.advance``'s order and arithmetic, so that positions are the same to the last bit.
The guide's transit positions are computed by its own code before a call (``_chain``) and replayed in
it, checked against the positions the kernel reaches; a step the kernel cannot make as the interpreted
path would (an agent off its chain, a collinear clip) is left to ``Mission.advance``.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from ..maps.compiled import constrain_team, polygons
from ..maps.nogo import within_v_max_xy
from ..motion.paper import MAY_ARRIVE, RAN, STEP_BY_STEP, take_step, may_arrive, paper_step, step_room, team_deposit


# ---------------------------------------------------------------------------------------------
# several whole-team steps on a map with zones
# ---------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, _nrt=False)
def zone_steps(n_steps, deficit_above, dep, M, positions, in_hole, hole, mean, cells, law, v_max,
               lx, ly, ux, uy, res, nx, ny, hole_kind, hole_inv_cov, radius, V_sum, V_out, pos_out,
               chain, chain_first, chain_steps, a, b, first, bbox, margin, new, everyone):
    """``paper_steps`` with the zones: each step is ``paper_step``, then for agent j in transit its
    next free-path position ``chain[chain_first[j] + s + 1]`` (the guide's, for its first
    ``chain_steps[j]`` steps s from here, where it must stand at ``chain[chain_first[j] + s]``), then
    ``Zones.constrain``, then ``deposit_step``. Stops as ``paper_steps`` does, and also before a step
    the interpreted path must make (a transit agent off its chain, a collinear clip): STEP_BY_STEP.
    Returns (steps made, why it stopped, M, V_k of the last step, V_sum + Σ of the V_k made). ``new`` and
    ``everyone`` are ``paper_steps``'s scratch, and it is compiled without reference counts as that is."""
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
        for j in range(n):   # TransitGuide.step: the free path's next position
            if step < chain_steps[j]:
                c = chain_first[j] + step
                if positions[j, 0] != chain[c, 0] or positions[j, 1] != chain[c, 1]:
                    return step, STEP_BY_STEP, M, V, V_sum
                new[j, 0], new[j, 1] = chain[c + 1, 0], chain[c + 1, 1]
        if not constrain_team(positions, new, a, b, first, bbox, margin):
            return step, STEP_BY_STEP, M, V, V_sum
        V_next = team_deposit(dep, new, everyone, M + n, n)
        if V_next != V_next:   # nothing was deposited
            return step, STEP_BY_STEP, M, V, V_sum
        M, V = M + n, V_next
        V_sum = take_step(positions, new, V, V_sum, step, keep, V_out, pos_out)
        if not everyone_in and may_arrive(new, in_hole, hole_kind, mean, hole_inv_cov, radius, dep.mask, bit,
                                          lx, ly, ux, uy, res, nx, ny):
            return step + 1, MAY_ARRIVE, M, V, V_sum
    return n_steps, RAN, M, V, V_sum


def _chains(guide, pos: np.ndarray, in_hole: np.ndarray, target: int, visit: int):
    """The guide's transit positions from here, per agent: what ``TransitGuide.step`` would set each
    transit step while no clip moves an agent off its path. Starts a leg (its waypoints) where the
    guide would at this step. Returns (chain (C, 2), first (N,), steps (N,))."""
    n = len(pos)
    first = np.zeros(n, dtype=np.int64)
    steps = np.zeros(n, dtype=np.int64)
    rows = []
    size = 0
    for j in range(n):
        first[j] = size
        if guide is None or in_hole[j] or target < 1:
            continue
        key = (int(target), int(visit))
        leg = guide.legs.get(j)
        if leg is None or leg[0] != key:
            wps = guide.zones.transit_waypoints(pos[j], guide.grid.hole_mask_2d(target), target, guide.v_of(j))
            leg = guide.legs[j] = (key, wps, 0)
        _, wps, i = leg
        if wps is None or i >= len(wps):
            continue
        row = _chain(guide, wps, i, pos[j], j)
        rows.append(row)
        steps[j] = len(row) - 1
        size += len(row)
    chain = np.concatenate(rows) if rows else np.zeros((0, 2))
    return chain, first, steps


_CHAINS: dict = {}
_CACHED = 4096   # legs kept (a look-ahead's clones share their legs' waypoint arrays)


def _chain(guide, wps: np.ndarray, i: int, p: np.ndarray, j: int = 0) -> np.ndarray:
    """(len(wps) − i + 1, 2): ``p`` and the guide's positions after each waypoint from ``wps[i]`` on
    (``TransitGuide._within_v_max`` from each to the next). A leg's chain is computed once: a later
    call on it that stands where the chain says reuses its tail."""
    hit = _CHAINS.get(id(wps))
    if hit is not None and hit[0] is wps and hit[1] <= i:
        row = hit[2][i - hit[1]:]
        if row[0].tobytes() == np.asarray(p, dtype=np.float64).tobytes():
            return row
    px, py = np.asarray(p, dtype=np.float64).tolist()
    out = [(px, py)]
    v_max = guide.v_of(j)
    for qx, qy in wps[i:].tolist():   # in Python floats: numpy's 2-vectors cost more than the arithmetic
        px, py = within_v_max_xy(px, py, qx, qy, v_max)
        out.append((px, py))
    row = np.array(out, dtype=np.float64).reshape(-1, 2)
    if len(_CHAINS) >= _CACHED:
        _CHAINS.clear()
    _CHAINS[id(wps)] = (wps, i, row)
    return row


def mission_steps(mover, guide, zones, ledger, positions: np.ndarray, tracker, n_steps: int,
                  deficit_above: float | None, V_sum: float, record=None):
    """``PaperMotion.steps`` on a map with zones (``Mission.advance_decided``): up to ``n_steps``
    whole-team steps of the law, the guide's transit and the zones' check, in one compiled call. The
    guide's legs are advanced by the steps made. Returns (positions, steps made, why, V_sum)."""
    in_hole, target = tracker.in_hole, int(tracker.target)
    chain, first, steps = _chains(guide, positions, in_hole, target, tracker.start)
    lx, ly, ux, uy, res, nx, ny = mover._geometry
    g = mover.grid
    mean, cells = mover._hole(target)
    poly = polygons(zones)
    pos = positions.copy()
    V_out, pos_out = mover._no_record if record is None else record
    made, why, M, V, V_sum = zone_steps(
        n_steps, np.nan if deficit_above is None else deficit_above, ledger.deposit_state(), ledger.M, pos,
        in_hole, target, mean, cells, mover._law, mover.v_of(len(pos)), lx, ly, ux, uy, res, nx, ny,
        mover._hole_kind, g.hole_inv_cov[target - 1], g.radius, V_sum, V_out, pos_out,
        chain, first, steps, poly.a, poly.b, poly.first, poly.bbox, poly.margin, np.empty_like(pos),
        np.ones(len(pos), dtype=np.bool_))
    ledger.deposited(made, V)
    if guide is not None and made:
        for j in range(len(pos)):
            if in_hole[j] or target < 1:
                guide.legs.pop(j, None)
            elif j in guide.legs:
                key, wps, i = guide.legs[j]
                if wps is not None and i < len(wps):
                    guide.legs[j] = (key, wps, i + min(made, int(steps[j])))
    return pos, made, why, V_sum
