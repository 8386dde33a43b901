"""Where ΣV goes in a run: the per-hole accounting of a run folder (issue 36).

``account(grid, positions, agent_target, agent_phase)`` replays the trace's deposits into a fresh
``DensityLedger`` (as the report does, ``report.runs.replay``) and splits V_k, step by step, into

- Ω_1: Σ over the cells of no hole of |φ_k|·dA;
- per hole i, the *region* part |m_i(k) − t_i| (m_i = ∫_{X_i} ρ_k, t_i = ∫_{X_i} ρ*: the mass the hole
  has received against its share; the plan's region-mass model sees only this part) and the *shape* part
  Σ_{X_i} |φ_k|·dA − |m_i − t_i| ≥ 0 (the mass is in the hole but not where ρ* wants it);

and records, per hole over time, the share of its cells *swept* — ρ_k(c) ≥ ``swept_fraction``·ρ*(c), the
cell has at least that fraction of what it is owed — and per agent the steps in transit (its phase 0),
in each hole (phase 1; of those, how many with the agent outside the hole's cells), near a no-go zone
(within ``edge_distance`` of a blocked cell centre), short steps in a hole (under half of v_max: the law
turning back on itself), and the share of its in-hole deposits that landed on cells already at or over
ρ* (``waste``: a deposit there raises V).

The holes are the disjoint regions of ``Grid.region_labels`` (a map's holes do not overlap). Everything
is returned as plain numpy arrays and floats in a dict; ``diagnose(folder)`` reads a run folder
(trace.npz and its problem), ``tables`` prints the summary. Nothing here changes a run.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import libm
from .density import DensityLedger, Grid


def load_trace(folder: str | Path) -> dict[str, np.ndarray]:
    """positions (K+1, N, 2), agent_target, agent_phase (K+1, N) and V (K+1,) of a run folder."""
    with np.load(Path(folder) / "trace.npz") as z:
        return {name: z[name] for name in ("positions", "agent_target", "agent_phase", "V")}


def _window(grid: Grid, p: np.ndarray, j: int = 0):
    """Agent j's deposit kernel's window at ``p`` as ``kernels.deposit_window`` builds it: (ix, iy) slices and
    f (unit mass on the grid, 1/area)."""
    res, (nx, ny) = grid.resolution, grid.shape
    kernel = 0 if grid.agent_kernel is None or j >= len(grid.agent_kernel) else int(grid.agent_kernel[j])
    wx, wy = (grid.window if grid.kernel_window is None else (int(w) for w in grid.kernel_window[kernel]))
    cx = min(max(int(np.floor((p[0] - grid.lower[0]) / res)), 0), nx - 1)
    cy = min(max(int(np.floor((p[1] - grid.lower[1]) / res)), 0), ny - 1)
    ix = np.arange(max(cx - wx, 0), min(cx + wx, nx - 1) + 1)
    iy = np.arange(max(cy - wy, 0), min(cy + wy, ny - 1) + 1)
    dx = grid.lower[0] + (ix + 0.5) * res - p[0]
    dy = grid.lower[1] + (iy + 0.5) * res - p[1]
    inv = grid.mass_inv_cov if grid.kernel_inv_cov is None else grid.kernel_inv_cov[kernel]
    q = inv[0, 0] * dx[:, None] ** 2 + (inv[0, 1] + inv[1, 0]) * dx[:, None] * dy[None, :] + inv[1, 1] * dy[None, :] ** 2
    w = libm.exp(-0.5 * (q - q.min()))   # the C library's exp, the same on every CPU (ergoplan.libm)
    return slice(ix[0], ix[-1] + 1), slice(iy[0], iy[-1] + 1), w / (w.sum() * res * res)


def account(grid: Grid, positions: np.ndarray, agent_target: np.ndarray, agent_phase: np.ndarray, *,
            v_max: float | None = None, swept_fraction: float = 0.5, edge_distance: float | None = None,
            every: int = 1) -> dict:
    """The per-hole accounting of one trace (see the module docstring). ``every``: the V split and the
    swept shares are taken every that many steps (and at K), ΣV's parts summed as Σ_k over those steps
    times ``every``; the per-agent counts are over every step. ``v_max``: for the short-step count and the
    default ``edge_distance`` (= v_max; a mixed team's (N,) each agent's, the slowest for the edge), by
    default the trace's largest step."""
    positions = np.asarray(positions, dtype=float)
    K1, N = positions.shape[:2]
    K = K1 - 1
    m = grid.n_holes
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=2)        # (K, N)
    if v_max is None:
        v_max = float(steps.max()) if steps.size else 1.0
    if edge_distance is None:
        edge_distance = float(np.min(v_max))
    labels = grid.region_labels()
    rs = grid.rho_star.ravel()
    dA = grid.cell_area
    t = np.bincount(labels, rs * dA, m + 1)                             # ρ* mass per region
    n_cells = np.bincount(labels, minlength=m + 1)
    ks = np.unique(np.r_[np.arange(0, K1, max(1, int(every))), K])

    ledger = DensityLedger(grid, N, max_steps=K)
    mass = np.zeros((len(ks), m + 1))
    V_abs = np.zeros((len(ks), m + 1))
    swept = np.zeros((len(ks), m + 1))
    swept_w = np.zeros((len(ks), m + 1))
    V = np.zeros(len(ks))
    # per agent: in-hole deposits, and the share of them on cells already at or over ρ*
    waste = np.zeros((N, m + 1))
    dep_in = np.zeros((N, m + 1))
    ci = 0
    owed = rs > 0
    for k in range(K1):
        if k > 0:   # the deposits of step k, against ρ_{k-1}, before they are made
            S = ledger.deposits
            M = ledger.M
            for j in range(N):
                h = int(agent_target[k, j])
                if agent_phase[k, j] != 1 or h < 1:
                    continue
                sx, sy, f = _window(grid, positions[k, j], j)
                over = S[sx, sy] >= M * grid.rho_star[sx, sy]
                waste[j, h] += float((f * over).sum() * dA)
                dep_in[j, h] += 1.0
        ledger.deposit(positions[k])
        if ci < len(ks) and ks[ci] == k:
            rho = ledger.deposits.ravel() / ledger.M
            phi = np.abs(rho - rs) * dA
            mass[ci] = np.bincount(labels, rho * dA, m + 1)
            V_abs[ci] = np.bincount(labels, phi, m + 1)
            ok = (rho >= swept_fraction * rs) & owed
            swept[ci] = np.bincount(labels, ok, m + 1) / np.maximum(np.bincount(labels, owed, m + 1), 1)
            swept_w[ci] = np.bincount(labels, ok * rs, m + 1) / np.maximum(np.bincount(labels, rs, m + 1), 1e-300)
            V[ci] = ledger.V
            ci += 1
    region = np.abs(mass - t[None, :])
    shape = V_abs - region
    shape[:, 0] = 0.0            # Ω_1 is not split: its whole |φ| is its own part
    w = np.full(len(ks), float(every))   # each checkpoint stands for ``every`` steps (the last one for the rest)
    if len(ks) > 1:
        w = np.diff(np.r_[ks, K + 1]).astype(float)

    # per agent, over every step: transit, in each hole, outside the hole's cells while in it, near zones
    ph = np.asarray(agent_phase)
    tg = np.asarray(agent_target)
    in_steps = np.zeros((N, m + 1))
    outside = np.zeros((N, m + 1))
    short = np.zeros((N, m + 1))
    for h in range(1, m + 1):
        here = (ph == 1) & (tg == h)                                        # (K+1, N)
        in_steps[:, h] = here.sum(axis=0)
        inside = grid.in_hole(positions, h)
        outside[:, h] = (here & ~inside).sum(axis=0)
        short[:, h] = (here[1:] & (steps < 0.5 * v_max)).sum(axis=0)
    transit = (ph != 1).sum(axis=0).astype(float)
    near_zone = np.zeros(N)
    if grid.zones is not None and np.any(grid.zones.blocked):
        from scipy.ndimage import distance_transform_edt
        dist = distance_transform_edt(~np.asarray(grid.zones.blocked)) * grid.resolution
        q = grid.cell_index(positions)
        near_zone = (dist[q[..., 0], q[..., 1]] <= edge_distance).sum(axis=0).astype(float)

    holes = slice(1, m + 1)
    return {
        "k": ks, "V": V, "weights": w, "K": K, "N": N,
        "target": t[holes], "omega1_target": float(t[0]), "cells": n_cells[holes],
        "mass": mass[:, holes], "omega1_mass": mass[:, 0],
        "V_region": region[:, holes], "V_shape": shape[:, holes], "V_omega1": V_abs[:, 0],
        "swept": swept[:, holes], "swept_rho": swept_w[:, holes],
        "sum_V": float((V * w).sum()), "sum_V_omega1": float((V_abs[:, 0] * w).sum()),
        "sum_V_region": (region[:, holes] * w[:, None]).sum(axis=0),
        "sum_V_shape": (shape[:, holes] * w[:, None]).sum(axis=0),
        "agent_transit": transit, "agent_in_hole": in_steps[:, holes], "agent_outside": outside[:, holes],
        "agent_short": short[:, holes], "agent_near_zone": near_zone,
        "agent_waste": np.divide(waste, np.maximum(dep_in, 1))[:, holes], "agent_deposits_in": dep_in[:, holes],
        "swept_fraction": float(swept_fraction), "edge_distance": float(edge_distance),
        "v_max": float(v_max) if np.ndim(v_max) == 0 else [float(v) for v in v_max],
    }


def diagnose(folder: str | Path, problem=None, **options) -> dict:
    """``account`` of the run in ``folder`` (trace.npz); ``problem`` a Problem or a problem file (default:
    the folder's problem.json ``source``, resolved against the working directory)."""
    from .problem import Problem, load_problem

    folder = Path(folder)
    if problem is None:
        problem = json.loads((folder / "problem.json").read_text())["source"]
    if not isinstance(problem, Problem):
        problem = load_problem(problem)
    grid = Grid.from_problem(problem)
    tr = load_trace(folder)
    n = tr["positions"].shape[1]
    v_max = problem.agents.v_max_of(n) if problem.agents.mixed_speed(n) else problem.agents.v_max
    out = account(grid, tr["positions"], tr["agent_target"], tr["agent_phase"], v_max=v_max, **options)
    out["V_trace"] = tr["V"]
    return out


def tables(acc: dict, label: str = "") -> str:
    """The accounting as text: ΣV's parts, per hole (share, mass received, swept, agent-time) and per agent."""
    m = len(acc["target"])
    K, N = acc["K"], acc["N"]
    lines = [f"{label}  K={K} N={N}  ΣV={acc['sum_V']:.1f}  V_K={acc['V'][-1]:.3f}  "
             f"ΣV Ω1={acc['sum_V_omega1']:.1f}  region={acc['sum_V_region'].sum():.1f}  "
             f"shape={acc['sum_V_shape'].sum():.1f}"]
    agent_time = acc["agent_in_hole"].sum(axis=0)
    share = agent_time / max(agent_time.sum(), 1)
    lines.append("hole  cells  t_i    agent-time  m_i/t_i@K  swept@K  ΣV region  ΣV shape  waste")
    dep = acc["agent_deposits_in"].sum(axis=0)
    waste = (acc["agent_waste"] * acc["agent_deposits_in"]).sum(axis=0) / np.maximum(dep, 1)
    for i in range(m):
        lines.append(f"{i + 1:>4}  {acc['cells'][i]:>5}  {acc['target'][i]:.3f}  {share[i]:10.3f}  "
                     f"{acc['mass'][-1, i] / acc['target'][i]:9.3f}  {acc['swept'][-1, i]:7.3f}  "
                     f"{acc['sum_V_region'][i]:9.1f}  {acc['sum_V_shape'][i]:8.1f}  {waste[i]:5.2f}")
    lines.append("agent  transit  in-hole(outside cells)  short  near-zone")
    for j in range(N):
        lines.append(f"{j:>5}  {acc['agent_transit'][j]:7.0f}  {acc['agent_in_hole'][j].sum():7.0f}"
                     f"({acc['agent_outside'][j].sum():5.0f})  {acc['agent_short'][j].sum():5.0f}  "
                     f"{acc['agent_near_zone'][j]:5.0f}")
    return "\n".join(lines)
