"""Real units for a problem (DESIGN "Round 3 → Units"): ``run.step_seconds`` turns the flow's steps into
seconds, and three keys in real units each replace a grid-unit twin —

    agents.speed        m/s          v_max_j = speed_j × step_seconds (metres per step)   | agents.v_max
    agents.sweep_width  metres       Σ^R_j = (W_j/4)²·I (metres²)                         | agents.mass_cov
    run.duration        minutes      K = ⌊duration·60 / step_seconds⌋ (steps)             | run.steps

Exactly one key of each pair; each unit key needs ``run.step_seconds``. With units, every length of the
problem (domain, starts, means, covariances, zones) is metres. The agents' keys take a scalar or a list of
one value per start (``agents.v_max`` and ``agents.mass_cov`` too); unlike values make a mixed team, each
agent with its own speed limit and deposit kernel (``problem.Agents``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .checks import Checker, fmt, show

#: Longest step of the flow (seconds): a day. Far above any useful one; a larger value is a typo.
MAX_STEP_SECONDS = 86_400.0
#: Longest mission (minutes): a month of steps at the shortest useful step.
MAX_DURATION_MINUTES = 43_200.0
#: Default flight altitude above the launch point (metres) of a geo-referenced problem.
DEFAULT_ALTITUDE = 50.0


@dataclass(frozen=True)
class Units:
    """The real units of a problem with ``run.step_seconds``: seconds per step, and what the file gave in
    real units (None where it gave the grid-unit twin). Per-start tuples have one entry per listed start.

    ``speed`` m/s, ``sweep_width`` metres, ``duration`` minutes, ``altitude`` metres above the launch."""

    step_seconds: float
    speed: tuple[float, ...] | None = None
    sweep_width: tuple[float, ...] | None = None
    duration: float | None = None
    altitude: tuple[float, ...] | None = None

    def minutes(self, steps) -> float:
        """``steps`` (a count of steps) in minutes."""
        return steps * self.step_seconds / 60.0


def step_seconds(ck: Checker, run: dict) -> float | None:
    """``run.step_seconds`` (seconds per step, > 0), or None without units."""
    if "step_seconds" not in run:
        return None
    s = ck.positive(run["step_seconds"], "run.step_seconds")
    if s > MAX_STEP_SECONDS:
        raise ck.fail("run.step_seconds", f"found {fmt(s)}, expected at most {MAX_STEP_SECONDS:g} seconds (a day)")
    return s


def _exactly_one(ck: Checker, table: dict, grid_key: str, unit_key: str, prefix: str, step_s: float | None,
                 required: bool) -> str | None:
    """Which of the pair the table gives ("grid", "unit" or None); a mix, or a unit key without
    ``run.step_seconds``, is a ProblemError naming the unit key."""
    has_grid, has_unit = grid_key in table, unit_key in table
    if has_grid and has_unit:
        raise ck.fail(f"{prefix}.{unit_key}", f"found both {prefix}.{unit_key} and {prefix}.{grid_key}, expected "
                                              f"exactly one of them ({unit_key} in real units, {grid_key} in grid units)")
    if has_unit and step_s is None:
        raise ck.fail(f"{prefix}.{unit_key}", "needs run.step_seconds (seconds per step) to be turned into steps, "
                                              "expected run.step_seconds with it")
    if has_unit:
        return "unit"
    if has_grid:
        return "grid"
    if required:
        raise ck.fail(f"{prefix}.{grid_key}", f"missing, expected {prefix}.{grid_key} (grid units) or "
                                              f"{prefix}.{unit_key} (real units, with run.step_seconds)")
    return None


def per_start(ck: Checker, value: Any, name: str, n: int, check) -> tuple:
    """A scalar, or a list of one value per start, as a tuple of ``n`` values; ``check(value, field)``
    validates each (the field names a list entry 1-based: ``agents.speed[2]``)."""
    if isinstance(value, list):
        if len(value) != n:
            raise ck.fail(name, f"found a list of {len(value)} values, expected one value or a list of one per "
                                f"start ({n} starts in agents.start)")
        return tuple(check(v, f"{name}[{j + 1}]") for j, v in enumerate(value))
    return (check(value, name),) * n


def team_value(values: tuple, pick=min):
    """The team's common value of a per-start tuple: the one value of a uniform team, else ``pick`` of the
    values (a mixed team: the whole team's transits wait for its slowest member, ``min``)."""
    first = values[0]
    return first if all(v == first for v in values[1:]) else pick(values)


def v_max(ck: Checker, agents: dict, n: int, step_s: float | None) -> tuple[tuple[float, ...], tuple[float, ...] | None]:
    """(v_max per step of each listed start in the problem's length unit, the speeds in m/s or None) from
    agents.v_max or agents.speed, a scalar or one per start (unlike values: a mixed team). The range checks
    against the domain are the loader's."""
    which = _exactly_one(ck, agents, "v_max", "speed", "agents", step_s, required=True)
    if which == "unit":
        speeds = per_start(ck, agents["speed"], "agents.speed", n, ck.positive)
        values = []
        for j, speed in enumerate(speeds):
            v = speed * step_s
            if not math.isfinite(v):
                name = f"agents.speed[{j + 1}]" if isinstance(agents["speed"], list) else "agents.speed"
                raise ck.fail(name, f"found {fmt(speed)} m/s, expected a finite speed x step")
            values.append(v)
        return tuple(values), speeds
    return per_start(ck, agents["v_max"], "agents.v_max", n, ck.positive), None


def _is_matrix_list(value: Any) -> bool:
    """A list of 2×2 matrices (one Σ^R per start), not one matrix."""
    return (isinstance(value, list) and len(value) > 0 and isinstance(value[0], list) and len(value[0]) > 0
            and isinstance(value[0][0], list))


def mass_cov(ck: Checker, agents: dict, n: int, step_s: float | None, default):
    """(Σ^R of each listed start in the problem's length unit², the sweep widths in metres or None) from
    agents.mass_cov or agents.sweep_width (Σ^R_j = (W_j/4)²·I: the swath holds ±2σ of the deposit), a
    scalar (one matrix) or one per start (unlike values: a mixed team)."""
    which = _exactly_one(ck, agents, "mass_cov", "sweep_width", "agents", step_s, required=False)
    if which == "unit":
        widths = per_start(ck, agents["sweep_width"], "agents.sweep_width", n, ck.positive)
        covs = []
        for j, w in enumerate(widths):
            var = (w / 4.0) ** 2
            if not (math.isfinite(var) and var > 0):
                name = f"agents.sweep_width[{j + 1}]" if isinstance(agents["sweep_width"], list) \
                    else "agents.sweep_width"
                raise ck.fail(name, f"found {fmt(w)} m, expected a width whose (W/4)² is a finite positive "
                                    "variance")
            covs.append(((var, 0.0), (0.0, var)))
        return tuple(covs), widths
    raw = agents.get("mass_cov", default)
    if _is_matrix_list(raw):
        return per_start(ck, raw, "agents.mass_cov", n, ck.spd), None
    return (ck.spd(raw, "agents.mass_cov"),) * n, None


def steps(ck: Checker, run: dict, step_s: float | None, default: int) -> tuple[int, float | None]:
    """(K, the duration in minutes or None) from run.steps or run.duration: K = ⌊duration·60/step_seconds⌋
    (a product within 1e-9 of a whole number of steps counts as that number)."""
    which = _exactly_one(ck, run, "steps", "duration", "run", step_s, required=False)
    if which != "unit":
        return ck.integer(run.get("steps", default), "run.steps", 1), None
    minutes = ck.positive(run["duration"], "run.duration")
    if minutes > MAX_DURATION_MINUTES:
        raise ck.fail("run.duration", f"found {fmt(minutes)} minutes, expected at most {MAX_DURATION_MINUTES:g} "
                                      "(a month)")
    exact = minutes * 60.0 / step_s
    k = math.floor(exact + 1e-9 * max(1.0, exact))
    if k < 1:
        raise ck.fail("run.duration", f"found {fmt(minutes)} minutes, shorter than one step of "
                                      f"{fmt(step_s)} s, expected at least one step")
    return int(k), minutes


def altitude(ck: Checker, agents: dict, n: int, geo: bool) -> tuple[float, ...] | None:
    """``agents.altitude`` (metres above the launch, > 0) per start: a [geo] problem's flight plans fly it
    (default DEFAULT_ALTITUDE); refused without [geo], where nothing is flown."""
    if "altitude" not in agents:
        return (DEFAULT_ALTITUDE,) * n if geo else None
    if not geo:
        raise ck.fail("agents.altitude", "applies only to a [geo] problem (its flight plans fly it), expected "
                                         "no altitude without [geo]")
    return per_start(ck, agents["altitude"], "agents.altitude", n, ck.positive)


@dataclass(frozen=True)
class Sorties:
    """Endurance and landing (DESIGN "Round 3 → Endurance, sorties and landing"), one entry per listed start:
    ``endurance`` minutes airborne per sortie, ``reserve`` minutes left at landing, ``turnaround`` minutes on
    the ground between sorties, ``land`` the landing points in the frame (the problem's length unit),
    ``land_lonlat`` the points as given with [geo] (lon, lat) or None. ``step_seconds`` is run.step_seconds."""

    endurance: tuple[float, ...]
    reserve: tuple[float, ...]
    turnaround: tuple[float, ...]
    land: tuple[tuple[float, float], ...]
    step_seconds: float
    land_lonlat: tuple[tuple[float, float], ...] | None = None

    def budget_steps(self, j: int) -> int:
        """The most steps agent j may be airborne in one sortie: ⌊(endurance − reserve)·60/step_seconds⌋."""
        exact = (self.endurance[j] - self.reserve[j]) * 60.0 / self.step_seconds
        return int(math.floor(exact + 1e-9 * max(1.0, exact)))

    def ground_steps(self, j: int) -> int:
        """The fewest steps agent j stays on the ground between sorties: ⌈turnaround·60/step_seconds⌉, at
        least one (the landing step)."""
        exact = self.turnaround[j] * 60.0 / self.step_seconds
        return max(1, int(math.ceil(exact - 1e-9 * max(1.0, exact))))


SORTIE_KEYS = ("endurance", "reserve", "turnaround", "land")


def _nonnegative(ck: Checker, value, name: str) -> float:
    x = ck.number(value, name)
    if x < 0:
        raise ck.fail(name, f"found {fmt(x)}, expected a number >= 0")
    return x


def sorties(ck: Checker, agents: dict, n: int, step_s: float | None, geo, domain, zones=()) -> Sorties | None:
    """``agents.endurance``, ``reserve``, ``turnaround`` (minutes) and ``land`` (points; lon/lat with [geo])
    as a Sorties, or None without ``agents.endurance``. Each is a scalar (one point for ``land``) or one per
    start. What needs the grid (a hole within reach, a landing point cut off) is checked by ``sim.sorties``."""
    if "endurance" not in agents:
        for key in SORTIE_KEYS[1:]:
            if key in agents:
                raise ck.fail(f"agents.{key}", "applies only with agents.endurance (minutes airborne per sortie), "
                                               "expected agents.endurance beside it")
        return None
    if step_s is None:
        raise ck.fail("agents.endurance", "needs run.step_seconds (seconds per step) to be turned into steps, "
                                          "expected run.step_seconds with it")
    endurance = per_start(ck, agents["endurance"], "agents.endurance", n, ck.positive)
    nonneg = lambda v, name: _nonnegative(ck, v, name)   # noqa: E731
    reserve = per_start(ck, agents.get("reserve", 0.0), "agents.reserve", n, nonneg)
    turnaround = per_start(ck, agents.get("turnaround", 0.0), "agents.turnaround", n, nonneg)
    for j in range(n):
        name = "agents.reserve" if not isinstance(agents.get("reserve"), list) else f"agents.reserve[{j + 1}]"
        if reserve[j] >= endurance[j]:
            raise ck.fail(name, f"found {fmt(reserve[j])} minutes beside an endurance of {fmt(endurance[j])}, "
                                "expected a reserve below the endurance")
        if endurance[j] - reserve[j] < step_s / 60.0:
            raise ck.fail(f"agents.endurance[{j + 1}]", f"found {fmt(endurance[j])} minutes less a reserve of "
                                                        f"{fmt(reserve[j])}: less than one step of {fmt(step_s)} s")
    land_lonlat = None
    if "land" not in agents:
        land = None   # the starts (the loader fills them in)
    else:
        raw = agents["land"]
        one = isinstance(raw, list) and len(raw) == 2 and not isinstance(raw[0], list)
        points = [raw] if one else raw
        if not isinstance(points, list) or not points:
            raise ck.fail("agents.land", f"found {show(raw)}, expected a point or a list of one point per start")
        if len(points) != n:
            raise ck.fail("agents.land", f"found a list of {len(points)} points, expected one point or a list of one "
                                         f"per start ({n} starts)")
        if geo is not None:
            land_lonlat = geo.check_launch(ck, points, "agents.land")
            land = tuple(geo.to_frame_points(ck, points, "agents.land"))
        else:
            land = tuple(ck.vec2(p, f"agents.land[{j + 1}]") for j, p in enumerate(points))
        if one:
            land, land_lonlat = land * n, None if land_lonlat is None else land_lonlat * n
        for j, p in enumerate(land):
            if not domain.contains(p):
                raise ck.fail(f"agents.land[{j + 1}]", f"found {[round(v, 3) for v in p]} outside the domain "
                                                       f"{list(domain.lower)}..{list(domain.upper)}, expected a point "
                                                       "inside it")
        for index, zone in enumerate(zones, start=1):
            if zone.polygons:
                from .maps.nogo import NoGo
                inside = NoGo.from_points(list(zone.polygons), ck.source).contains(np.array(land))
                if inside.any():
                    j = int(np.flatnonzero(inside)[0])
                    raise ck.fail(f"agents.land[{j + 1}]", f"found the landing point {[round(v, 3) for v in land[j]]} "
                                                           f"inside no-go zone {index}, expected a point outside "
                                                           "every zone")
    return Sorties(endurance, reserve, turnaround, land, float(step_s), land_lonlat)
