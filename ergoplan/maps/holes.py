"""Holes of a map: hole X_i is a connected component of the super-level set {ρ* ≥ τ}.

τ is chosen so that the kept holes hold ``mass`` (default 0.8) of ρ*, or given as ``threshold`` (a
share of ρ*'s peak); components holding under ``min_mass`` (default 0.01) are dropped. A hole's weight
is its mass ∫_X ρ* dA, its "mean" the mass centre (world units), its cells a boolean (nx, ny) mask.

Connectivity is 8 by default: a hole is a region an agent can stay in, and agents move continuously,
so two cells touching at a corner are one region; 4-connectivity would cut a one-cell-wide diagonal
ridge into a staircase of single-cell fragments (which min_mass would then drop). It also matches the
8-connected free-space graph of ``nogo.FreeSpace``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ProblemError

#: Default share of ρ* the holes hold, and the smallest hole kept (mass).
DEFAULT_MASS = 0.8
DEFAULT_MIN_MASS = 0.01
#: Most holes (the grid keeps hole membership as a 64-bit mask per cell; problem.MAX_HOLES).
MAX_HOLES = 62


@dataclass(frozen=True, eq=False)
class Hole:
    """One hole: ``mask`` (nx, ny) bool cells, ``mass`` ∫_X ρ* dA (its weight), ``centre`` (2,) its mass
    centre in world units (its "mean"), ``cells`` the number of cells."""

    mask: np.ndarray
    mass: float
    centre: np.ndarray
    cells: int


@dataclass(frozen=True, eq=False)
class MapHoles:
    """The holes of a map, ordered by decreasing mass (ties: smaller centre x, then y).

    ``labels`` (nx, ny) int32: 0 outside every hole, i for hole i (1-based, the order of ``holes``).
    ``threshold``: τ in the units of the ρ* given (mass / world unit² for a normalised ρ*). ``held``: Σ hole masses. ``dropped``: the number
    of components of {ρ* ≥ τ} dropped for holding under ``min_mass``.
    """

    holes: tuple[Hole, ...]
    labels: np.ndarray
    threshold: float
    held: float
    dropped: int

    def __len__(self) -> int:
        return len(self.holes)

    @property
    def weights(self) -> np.ndarray:
        return np.array([h.mass for h in self.holes])

    @property
    def means(self) -> np.ndarray:
        return np.array([h.centre for h in self.holes]).reshape(-1, 2)


def _structure(connectivity: int, source: str) -> np.ndarray:
    if connectivity == 8:
        return np.ones((3, 3), dtype=bool)
    if connectivity == 4:
        from scipy import ndimage        # here: importing scipy.ndimage takes ~0.2 s, a mixture never needs it
        return ndimage.generate_binary_structure(2, 1)
    raise ProblemError(source, "holes.connectivity", f"found {connectivity!r}, expected 4 or 8")


def _components(rho: np.ndarray, tau: float, structure, cell_area: float):
    from scipy import ndimage
    labels, n = ndimage.label(rho >= tau, structure=structure)
    masses = np.bincount(labels.ravel(), weights=rho.ravel(), minlength=n + 1) * cell_area
    return labels, n, masses


def find_holes(rho, lower, upper, *, mass: float | None = None, threshold: float | None = None,
               min_mass: float = DEFAULT_MIN_MASS, connectivity: int = 8, max_holes: int = MAX_HOLES,
               source: str = "") -> MapHoles:
    """Holes of ρ* (nx, ny) on the cell-centred grid tiling [lower, upper] (world units).

    Give ``mass`` ∈ (0, 1] (default 0.8): τ is the largest cell value at which the components holding
    at least ``min_mass`` hold at least ``mass`` of ρ* together (that kept mass only grows as τ falls,
    so a sort plus a bisection finds it; ties in ρ* can make the holes hold a little more). Or give
    ``threshold`` ∈ (0, 1]: τ = threshold · max ρ*. ``rho`` need not be normalised: masses are shares
    of its total.
    """
    rho = np.asarray(rho, dtype=float)
    if mass is not None and threshold is not None:
        raise ProblemError(source, "holes", f"found both mass = {mass!r} and threshold = {threshold!r}, "
                                            f"expected one of them")
    if threshold is None:
        mass = DEFAULT_MASS if mass is None else mass
        if isinstance(mass, bool) or not isinstance(mass, (int, float)) or not (0 < mass <= 1):
            raise ProblemError(source, "holes.mass", f"found {mass!r}, expected a share of ρ* in (0, 1]")
    elif isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not (0 < threshold <= 1):
        raise ProblemError(source, "holes.threshold",
                           f"found {threshold!r}, expected a share of ρ*'s peak in (0, 1]")
    if isinstance(min_mass, bool) or not isinstance(min_mass, (int, float)) or not (0 <= min_mass < 1):
        raise ProblemError(source, "holes.min_mass", f"found {min_mass!r}, expected a share of ρ* in [0, 1)")
    if rho.ndim != 2 or not np.all(np.isfinite(rho)) or rho.min(initial=0) < 0 or not rho.any():
        raise ProblemError(source, "reference", "found a ρ* that is not a 2-D array of finite values >= 0 "
                                                "with some mass, expected one")
    nx, ny = rho.shape
    lo, hi = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    dx, dy = (hi[0] - lo[0]) / nx, (hi[1] - lo[1]) / ny
    total = float(rho.sum())
    share = rho / total                              # cell masses as shares of ρ*: Σ = 1
    structure = _structure(connectivity, source)

    if threshold is not None:
        tau = float(threshold) * float(share.max())
        labels, n, masses = _components(share, tau, structure, 1.0)
        if not (masses[1:] >= min_mass).any():
            raise ProblemError(source, "holes.threshold",
                               f"found threshold {threshold:g} giving {n} components, the largest holding "
                               f"{masses[1:].max(initial=0):.4g} of ρ*, expected at least one holding min_mass "
                               f"{min_mass:g} (lower the threshold or min_mass)")
    else:
        labels, n, masses, tau = _bisect(share, float(mass), float(min_mass), structure)
        if not (masses[1:] >= min_mass).any():
            raise ProblemError(source, "holes.min_mass",
                               f"found no component of {{ρ* ≥ τ}} holding min_mass {min_mass:g} of ρ* at any τ, "
                               f"expected at least one (lower min_mass or smooth the map)")

    keep = np.flatnonzero(masses >= min_mass)
    keep = keep[keep > 0]
    # mass centres, world units
    flat = labels.ravel()
    xs = lo[0] + (np.arange(nx) + 0.5) * dx
    ys = lo[1] + (np.arange(ny) + 0.5) * dy
    wx = np.bincount(flat, weights=(share * xs[:, None]).ravel(), minlength=n + 1)
    wy = np.bincount(flat, weights=(share * ys[None, :]).ravel(), minlength=n + 1)
    count = np.bincount(flat, minlength=n + 1)
    centres = np.stack([wx[keep] / masses[keep], wy[keep] / masses[keep]], axis=1)
    order = np.lexsort((centres[:, 1], centres[:, 0], -masses[keep]))
    keep, centres = keep[order], centres[order]
    if keep.size > max_holes:
        raise ProblemError(source, "holes", f"found {keep.size} holes holding >= min_mass {min_mass:g}, expected at "
                                            f"most {max_holes} (raise holes.min_mass or smooth the map)")

    relabel = np.zeros(n + 1, dtype=np.int32)
    relabel[keep] = np.arange(1, keep.size + 1, dtype=np.int32)
    out_labels = relabel[labels]
    out_labels.setflags(write=False)
    holes = []
    for k, (lab, c) in enumerate(zip(keep, centres), start=1):
        m = out_labels == k
        m.setflags(write=False)
        c.setflags(write=False)
        holes.append(Hole(mask=m, mass=float(masses[lab]), centre=c, cells=int(count[lab])))
    held = float(masses[keep].sum())
    return MapHoles(tuple(holes), out_labels, tau * total, held, int(n - keep.size))


def _bisect(share: np.ndarray, mass: float, min_mass: float, structure):
    """The largest τ among the cell values whose kept components (≥ min_mass each) hold ≥ ``mass``."""
    values = np.sort(share.ravel())[::-1]            # descending
    values = values[values > 0]
    cum = np.cumsum(values)
    # lowest index whose super-level set holds the share, ignoring min_mass: kept mass ≤ this
    k = min(int(np.searchsorted(cum, mass * (1 - 1e-12))), values.size - 1)

    def kept(idx: int):
        lab, n, m = _components(share, float(values[idx]), structure, 1.0)
        return lab, n, m, float(m[1:][m[1:] >= min_mass].sum())

    best = kept(k)
    if best[3] >= mass * (1 - 1e-12) or k == values.size - 1:
        return best[0], best[1], best[2], float(values[k])
    # gallop down the sorted values to bracket, then bisect on the index
    lo, step = k, 1
    hi = None
    while hi is None:
        idx = min(lo + step, values.size - 1)
        trial = kept(idx)
        if trial[3] >= mass * (1 - 1e-12):
            hi, best_hi = idx, trial
        elif idx == values.size - 1:
            return trial[0], trial[1], trial[2], float(values[idx])   # best effort: every positive cell
        else:
            lo, step = idx, step * 2
    while hi - lo > 1:
        mid = (lo + hi) // 2
        trial = kept(mid)
        if trial[3] >= mass * (1 - 1e-12):
            hi, best_hi = mid, trial
        else:
            lo = mid
    return best_hi[0], best_hi[1], best_hi[2], float(values[hi])
