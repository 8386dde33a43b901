"""The problem: a Gaussian-mixture reference density ρ* on a rectangular domain, a team of
velocity-limited agents, the hole regions and the horizon — loaded from TOML into frozen dataclasses
that validate themselves on construction.

Units: positions and lengths in grid units (the domain's own unit), time in steps, velocities in grid
units per step, covariances in grid units².
"""
from __future__ import annotations

import dataclasses
import math
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .checks import Checker, fmt, nonnegative, read_file, show, toml_document  # noqa: F401 (read_file, toml_document: re-exported)
from . import units
from .errors import ResourceError
from .options import MAX_CELLS, MPC_OBJECTIVES

#: Most holes a problem may have (hole membership is kept as a bit mask per cell).
MAX_HOLES = 62
#: Sanity bound on the grid per axis (the memory guard in the simulator is far tighter).
MAX_CELLS_PER_AXIS = 1e9
#: The resolution must divide each extent of the domain: (upper − lower)/resolution within this
#: relative distance of an integer (so the grid of cells covers the domain exactly).
RESOLUTION_TOLERANCE = 1e-9
#: agents.v_max at most this many domain diagonals: a step is clipped to the domain, so no speed above
#: one diagonal moves differently, and far above it a step's arithmetic (v_max²) overflows.
MAX_V_MAX_DIAGONALS = 1000.0
#: agents.v_max at least this share of the domain diagonal: a crossing within a million steps. A transit
#: round no-go zones is walked step by step (the planner's transit times, the motion's waypoints), and
#: below an ulp of the distance a step stops moving in floating point.
MIN_V_MAX_DIAGONALS = 1e-6
# the dataclasses
# ---------------------------------------------------------------------------------------------
Vec2 = tuple[float, float]
Mat22 = tuple[tuple[float, float], tuple[float, float]]


@dataclass(frozen=True)
class Domain:
    """The rectangle [lower, upper] (grid units), cut into square cells of side ``resolution``
    (grid units) with values at the cell centres."""

    lower: Vec2
    upper: Vec2
    resolution: float

    @property
    def shape(self) -> tuple[int, int]:
        """Cells along x and y: round((upper − lower)/resolution), at least 1."""
        return tuple(max(1, int(round((u - l) / self.resolution))) for l, u in zip(self.lower, self.upper))

    @property
    def cell_area(self) -> float:
        """dA, grid units²."""
        return self.resolution * self.resolution

    def contains(self, point) -> bool:
        return all(l <= p <= u for p, l, u in zip(point, self.lower, self.upper))


@dataclass(frozen=True)
class Component:
    """One Gaussian of ρ*: weight α_i (dimensionless), mean μ_i (grid units), covariance Σ_i (grid units²)."""

    weight: float
    mean: Vec2
    cov: Mat22


@dataclass(frozen=True)
class Agents:
    """Every listed start (grid units), the speed limit v_max (grid units / step) and the deposit
    covariance Σ^R (grid units²). ``--agents N`` takes the first N starts; without it the team is the
    first ``team`` starts (default: all of them).

    A mixed team (unlike per-start values) also carries ``v_maxes`` and ``mass_covs``, one per listed start;
    ``v_max`` is then the slowest start's (what a whole team moving together can keep) and ``mass_cov`` the
    first start's. Read per agent through ``v_max_of`` / ``mass_cov_of``; None: every start has the team's."""

    start: tuple[Vec2, ...]
    v_max: float
    mass_cov: Mat22
    team: int | None = None
    launch: tuple[Vec2, ...] | None = None   # [geo]: the starts as given, WGS84 (lon, lat) degrees
    land: tuple[Vec2, ...] | None = None     # the landing points (agents.land, else the starts) with endurance
    v_maxes: tuple[float, ...] | None = None  # a mixed team: v_max_j per listed start (grid units / step)
    mass_covs: tuple[Mat22, ...] | None = None  # a mixed team: Σ^R_j per listed start (grid units²)

    def v_max_of(self, n: int) -> np.ndarray:
        """(n,) v_max_j of the first n agents (grid units / step)."""
        if self.v_maxes is None:
            return np.full(int(n), float(self.v_max))
        return np.array(self.v_maxes[:int(n)], dtype=float)

    def mass_cov_of(self, n: int) -> np.ndarray:
        """(n, 2, 2) Σ^R_j of the first n agents (grid units²)."""
        if self.mass_covs is None:
            return np.repeat(np.array(self.mass_cov, dtype=float)[None], int(n), axis=0)
        return np.array(self.mass_covs[:int(n)], dtype=float)

    def mixed_speed(self, n: int) -> bool:
        """Whether the first n agents have unlike speed limits."""
        return self.v_maxes is not None and len(set(self.v_maxes[:int(n)])) > 1

    def mixed_kernel(self, n: int) -> bool:
        """Whether the first n agents have unlike deposit kernels."""
        return self.mass_covs is not None and len(set(self.mass_covs[:int(n)])) > 1

    def team_v_max(self, n: int) -> float:
        """The slowest v_max of the first n agents: the whole team's when it moves together."""
        return float(min(self.v_max_of(n)))


@dataclass(frozen=True)
class Holes:
    """Hole X_i = {x : (x−μ_i)ᵀΣ_i⁻¹(x−μ_i) ≤ radius²}; ``radius`` in Mahalanobis units.

    For a raster map (``[reference]``): hole X_i is a connected component of {ρ* ≥ τ}; τ makes the
    holes hold ``mass`` (share of ρ*, default 0.8) or is ``threshold`` × ρ*'s peak (share in (0, 1]);
    components holding under ``min_mass`` (share of ρ*) are dropped."""

    radius: float = 3.0
    mass: float | None = None
    min_mass: float = 0.01
    threshold: float | None = None


@dataclass(frozen=True)
class Reference:
    """ρ* from a priority raster: ``file`` as written in the problem file, ``path`` resolved against
    the problem file's folder, ``smooth`` Gaussian σ (grid units, 0 = none)."""

    file: str
    path: str
    smooth: float = 0.0
    values: str = "density"       # [geo] GeoTIFF: what a pixel holds, "density" | "per_cell"
    band: int | None = None       # [geo] GeoTIFF: the band read (1-based; None: a one-band file)


@dataclass(frozen=True)
class NoGoZone:
    """One ``[[nogo]]`` table: a polygon ``points`` (grid units), a no-go raster ``file`` (any value
    > 0 is no-go; ``path`` resolved like ``reference.file``), or — in a ``[geo]`` problem — a GeoJSON / KML
    ``file`` of polygons in lon/lat, projected into the frame and grown by ``buffer`` (metres): its
    ``pieces`` are simple polygons (frame metres) whose union is the zone as planned, and ``geometry``
    that union (a shapely geometry, for the files written from it)."""

    points: tuple[Vec2, ...] = ()
    file: str | None = None
    path: str | None = None
    buffer: float = 0.0
    pieces: tuple[tuple[Vec2, ...], ...] = ()
    geometry: Any = field(default=None, compare=False, repr=False)

    @property
    def is_raster(self) -> bool:
        """A no-go raster mask (not a polygon of any kind)."""
        return self.file is not None and not self.pieces

    @property
    def polygons(self) -> tuple[tuple[Vec2, ...], ...]:
        """The zone's simple polygons (one for ``points``; a zone file's pieces; none for a raster)."""
        return (self.points,) if self.points else self.pieces


@dataclass(frozen=True)
class Greedy:
    """Algorithm 1's departure rule: c_N = beta·exp(−gamma·cycle) (eq. 16, mass units); a visit
    whose departure condition is not met within ``max_dwell`` steps is cut there and flagged."""

    beta: float = 0.05
    gamma: float = 0.3
    max_dwell: int = 2000


@dataclass(frozen=True)
class RunSettings:
    """Default horizon K (steps) and the seed (an integer ≥ 0) for anything random: it seeds the start
    sets of ``ergoplan compare --ensemble`` (``--seed`` overrides it)."""

    steps: int = 10000
    seed: int = 0


@dataclass(frozen=True)
class EnsembleSettings:
    """How ``ergoplan compare --ensemble`` draws its start sets: ``starts`` "uniform" (each start
    uniform over the domain outside every hole) or "jitter" (the listed starts, each moved uniformly
    within a disc of ``radius``, grid units; jitter only)."""

    starts: str = "uniform"
    radius: float | None = None


@dataclass(frozen=True)
class SMCSettings:
    """Spectral multiscale coverage peer: cosine modes per axis."""

    modes: int = 20


@dataclass(frozen=True)
class MPCSettings:
    """Team MPC: horizon (steps), minimum agent separation (grid units, 0 = off), control penalty
    weight (dimensionless, relative to the ledger cost), cost-map window half-width (grid units, 0 = auto),
    objective: the stage cost's map, "ergodic" (the paper's: the change of V) or "pos" (the largest
    marginal detection under the random-search law; ``motion.mpc.cost.SearchModels``).
    The NLP's overlap terms grow as (H·N)², so the horizon is what sets an MPC run's cost (the README's
    measured figures give the default's)."""

    horizon: int = 6
    separation: float = 0.0
    control_weight: float = 1e-3
    window: float = 0.0
    objective: str = "ergodic"


@dataclass(frozen=True)
class Problem:
    """A whole mission problem. ``source`` is the file it came from (for messages)."""

    name: str
    domain: Domain
    components: tuple[Component, ...]
    agents: Agents
    holes: Holes = field(default_factory=Holes)
    greedy: Greedy = field(default_factory=Greedy)
    run: RunSettings = field(default_factory=RunSettings)
    smc: SMCSettings = field(default_factory=SMCSettings)
    mpc: MPCSettings = field(default_factory=MPCSettings)
    source: str = "<memory>"
    ensemble: EnsembleSettings = field(default_factory=EnsembleSettings)
    reference: Reference | None = None
    nogo: tuple[NoGoZone, ...] = ()
    map: Any = None   # maps.build.MapData of a [reference] problem, built by the loader
    units: Any = None  # units.Units of a problem with run.step_seconds, else None
    geo: Any = None    # geo.keys.GeoSettings of a [geo] problem (the frame), else None
    sorties: Any = None  # units.Sorties of a problem with agents.endurance, else None

    def zone_parts(self) -> tuple[list, list]:
        """([(zone index, polygon points)], [(zone index, mask path)]) of ``[[nogo]]``, zones numbered
        1.. in file order; a zone file gives one polygon per piece."""
        polygons = [(i, p) for i, z in enumerate(self.nogo, 1) for p in z.polygons]
        masks = [(i, z.path) for i, z in enumerate(self.nogo, 1) if z.is_raster]
        return polygons, masks

    @property
    def n_holes(self) -> int:
        return len(self.map.holes) if self.map is not None else len(self.components)

    @property
    def weights(self) -> np.ndarray:
        """(m,) hole weights: α_i, or a map hole's mass."""
        if self.map is not None:
            return self.map.weights
        return np.array([c.weight for c in self.components])

    @property
    def means(self) -> np.ndarray:
        """(m, 2) hole centres, grid units (a map hole's mass centre)."""
        if self.map is not None:
            return self.map.means
        return np.array([c.mean for c in self.components], dtype=float)

    @property
    def covs(self) -> np.ndarray:
        """(m, 2, 2) hole covariances, grid units² (a map hole's enclosing ellipse, maps.build)."""
        if self.map is not None:
            return np.array(self.map.covs)
        return np.array([c.cov for c in self.components], dtype=float)

    @property
    def team_size(self) -> int:
        """The default team: ``agents.team``, or every listed start."""
        return self.agents.team or len(self.agents.start)

    def starts(self, n_agents: int | None = None) -> np.ndarray:
        """(N, 2) starts of the first N agents (all listed when None)."""
        starts = np.array(self.agents.start, dtype=float)
        return starts if n_agents is None else starts[:n_agents]


# ---------------------------------------------------------------------------------------------
# loading
# ---------------------------------------------------------------------------------------------
#: The keys each table of a problem file accepts (``Checker.known``: any other key is an error, naming it).
#: ``GEO_*``: accepted only in a problem with ``[geo]``; the ``[geo]`` table's own keys are ``geo.keys``'.
TOP_KEYS = frozenset({"name", "domain", "components", "reference", "agents", "holes", "greedy", "run", "smc", "mpc",
                      "ensemble", "nogo", "geo"})
RUN_KEYS = frozenset({"steps", "seed", "step_seconds", "duration"})
DOMAIN_KEYS = frozenset({"lower", "upper", "resolution"})
COMPONENT_KEYS = frozenset({"weight", "mean", "cov"})
GEO_COMPONENT_KEYS = frozenset({"lonlat"})
AGENTS_KEYS = frozenset({"start", "v_max", "mass_cov", "team", "speed", "sweep_width", "altitude", "launch",
                         *units.SORTIE_KEYS})
GREEDY_KEYS = frozenset({"beta", "gamma", "max_dwell"})
SMC_KEYS = frozenset({"modes"})
MPC_KEYS = frozenset({"horizon", "separation", "control_weight", "window", "objective"})
REFERENCE_KEYS = frozenset({"file", "smooth"})
GEO_REFERENCE_KEYS = frozenset({"values", "band"})
HOLES_KEYS = frozenset({"radius", "mass", "min_mass", "threshold"})
NOGO_KEYS = frozenset({"points", "file"})
GEO_NOGO_KEYS = frozenset({"buffer"})
ENSEMBLE_KEYS = frozenset({"starts", "radius"})


#: Longest problem ``name`` (characters).
MAX_NAME_CHARS = 200

#: Largest ``[mpc] control_weight`` (dimensionless; the default is 1e-3).
MAX_CONTROL_WEIGHT = 1e6


def load_problem(path: str | Path, *, max_cells: int = MAX_CELLS) -> Problem:
    """Read and validate a problem file; raise ProblemError naming the file and field on any fault.
    ``max_cells``: a raster map is refused (ResourceError) before it is read and resampled onto a grid
    of more cells than this."""
    return parse_problem(read_file(path), str(path), max_cells=max_cells)


def parse_problem(raw: bytes | str, source: str = "<string>", *, max_cells: int = MAX_CELLS) -> Problem:
    """Parse TOML text (bytes or str) into a validated Problem."""
    doc = toml_document(raw, source, "a TOML problem with [domain], [[components]], [agents]")
    return problem_from_dict(doc, source, max_cells=max_cells)


def problem_from_dict(doc: dict, source: str = "<dict>", *, max_cells: int = MAX_CELLS) -> Problem:
    """Validate a TOML document (as a dict) into a Problem."""
    ck = Checker(source)
    ck.known(doc, TOP_KEYS, "")

    name = doc.get("name", Path(source).stem)
    if not isinstance(name, str) or not name.strip():
        raise ck.fail("name", f"found {show(name)}, expected a non-empty string")
    if len(name) > MAX_NAME_CHARS:
        raise ck.fail("name", f"found a string of {len(name):,} characters, expected at most {MAX_NAME_CHARS} "
                              f"(it heads every output and the report's pages)")
    if any(unicodedata.category(c) in ("Cc", "Cs") for c in name):
        raise ck.fail("name", f"found {show(name)} with a control character, expected printable text")

    r = ck.table(doc, "run", "run", required=False)
    ck.known(r, RUN_KEYS, "run")
    step_s = units.step_seconds(ck, r)
    geo = None
    if "geo" in doc:                  # the frame, and a GeoTIFF map warped into it (which may set the domain)
        from .geo.keys import read_geo
        geo = read_geo(ck, doc, max_cells=max_cells)

    d = ck.table(doc, "domain", "domain")
    ck.known(d, DOMAIN_KEYS, "domain")
    if geo is not None and geo.warped is not None and "lower" not in d and "upper" not in d:
        lower, upper = geo.warped.lower, geo.warped.upper   # the map's footprint, snapped to whole cells
    else:
        for key in ("lower", "upper"):
            if key not in d:
                raise ck.fail(f"domain.{key}", "missing, expected a 2-vector [x, y]")
        lower, upper = ck.vec2(d["lower"], "domain.lower"), ck.vec2(d["upper"], "domain.upper")
    for axis in (0, 1):
        if not upper[axis] > lower[axis]:
            raise ck.fail(f"domain.upper[{axis}]",
                          f"found {fmt(upper[axis])} <= lower {fmt(lower[axis])}, expected upper > lower")
        if not math.isfinite(upper[axis] - lower[axis]):
            raise ck.fail(f"domain.upper[{axis}]", "the domain width overflows, expected a finite width")
    resolution = ck.positive(d.get("resolution", 1.0), "domain.resolution")
    domain = Domain(lower, upper, resolution)
    for axis in (0, 1):
        cells = (upper[axis] - lower[axis]) / resolution
        if cells < 1.0:
            raise ck.fail("domain.resolution",
                          f"found {fmt(resolution)}, expected at most the domain width {fmt(upper[axis] - lower[axis])}")
        if not cells <= MAX_CELLS_PER_AXIS:
            raise ck.fail("domain.resolution", f"found {fmt(resolution)}: {fmt(cells)} cells along axis {axis}, "
                                               f"expected at most {MAX_CELLS_PER_AXIS:.0e}")
        if abs(cells - round(cells)) > RESOLUTION_TOLERANCE * max(1.0, cells):
            raise ck.fail("domain.resolution",
                          f"found {fmt(resolution)}, which does not divide the domain's "
                          f"{'xy'[axis]} extent {fmt(upper[axis] - lower[axis])} ({cells:.6g} cells), "
                          f"expected a resolution that divides both extents (the grid must cover the domain)")

    comps_raw = doc.get("components")
    reference = _reference(ck, doc, geo is not None)
    if reference is not None and comps_raw is not None:
        raise ck.fail("reference", "found both [reference] and [[components]], expected exactly one of them")
    if comps_raw is None and reference is None:
        raise ck.fail("components", "missing, expected one or more [[components]] tables or a [reference] map")
    if reference is not None:
        comps_raw = []
    if not isinstance(comps_raw, list) or not (comps_raw or reference) or not all(isinstance(c, dict) for c in comps_raw):
        raise ck.fail("components", f"found {show(comps_raw)}, expected one or more [[components]] tables")
    if len(comps_raw) > MAX_HOLES:
        raise ck.fail("components", f"found {len(comps_raw)} components, expected at most {MAX_HOLES}")
    components = []
    for i, c in enumerate(comps_raw):
        where = f"components[{i + 1}]"
        ck.known(c, COMPONENT_KEYS | (GEO_COMPONENT_KEYS if geo is not None else set()), where)
        if geo is not None and ("mean" in c) == ("lonlat" in c):
            raise ck.fail(f"{where}.lonlat", "expected exactly one of mean (frame metres) or lonlat (WGS84 degrees)")
        for key in ("weight", "cov") + (() if "lonlat" in c else ("mean",)):
            if key not in c:
                raise ck.fail(f"{where}.{key}", "missing")
        w = ck.number(c["weight"], f"{where}.weight")
        if not 0.0 < w <= 1.0:
            raise ck.fail(f"{where}.weight", f"found {fmt(w)}, expected a weight in (0, 1]")
        if "lonlat" in c:
            mean = geo.to_frame_points(ck, [c["lonlat"]], f"{where}.lonlat")[0]
        else:
            mean = ck.vec2(c["mean"], f"{where}.mean")
        if not domain.contains(mean):
            raise ck.fail(f"{where}.mean", f"found {list(mean)}, expected a point inside the domain "
                                           f"{list(lower)}..{list(upper)}")
        components.append(Component(w, mean, ck.spd(c["cov"], f"{where}.cov")))
    total = sum(c.weight for c in components)
    if reference is None and abs(total - 1.0) > 1e-9:
        raise ck.fail("components.weight", f"weights sum to {total:.12g}, expected 1 (within 1e-9)")

    a = ck.table(doc, "agents", "agents")
    ck.known(a, AGENTS_KEYS, "agents")
    launch = None
    if "launch" in a:
        if geo is None:
            raise ck.fail("agents.launch", "found launch points (lon/lat) without [geo], expected agents.start "
                                           "(grid units) or a [geo] table naming the planning frame")
        if "start" in a:
            raise ck.fail("agents.launch", "found both agents.launch and agents.start, expected exactly one of them")
        launch = geo.check_launch(ck, a["launch"], "agents.launch")
        starts_raw = [list(p) for p in geo.to_frame_points(ck, a["launch"], "agents.launch")]
        where = "agents.launch"
    else:
        if "start" not in a:
            raise ck.fail("agents.start", "missing" + (", expected agents.start or agents.launch (lon/lat)"
                                                       if geo is not None else ""))
        starts_raw, where = a["start"], "agents.start"
    if not isinstance(starts_raw, list) or not starts_raw:
        raise ck.fail(where, f"found {show(starts_raw)}, expected a list of [x, y] starts")
    starts = []
    for j, s in enumerate(starts_raw):
        p = ck.vec2(s, f"{where}[{j + 1}]")
        if not domain.contains(p):
            shown = f"{list(launch[j])} (lon, lat), at {[round(v, 3) for v in p]} in the frame," if launch else list(p)
            raise ck.fail(f"{where}[{j + 1}]", f"found {shown} outside the domain "
                                               f"{list(lower)}..{list(upper)}, expected a point inside it")
        starts.append(p)
    n = len(starts)
    v_maxes, speeds = units.v_max(ck, a, n, step_s)
    listed = isinstance(a.get("speed" if speeds is not None else "v_max"), list)
    diagonal = math.hypot(upper[0] - lower[0], upper[1] - lower[1])
    for j, v_max in enumerate(v_maxes):
        name_v = ("agents.speed" if speeds is not None else "agents.v_max") + (f"[{j + 1}]" if listed else "")
        if not (v_max <= MAX_V_MAX_DIAGONALS * diagonal and math.isfinite(v_max * v_max)):
            raise ck.fail(name_v, f"found {fmt(v_max)} per step, expected at most {MAX_V_MAX_DIAGONALS:g} x the "
                                  f"domain diagonal {fmt(diagonal)} (a step is clipped to the domain)")
        if not v_max >= MIN_V_MAX_DIAGONALS * diagonal:
            raise ck.fail(name_v, f"found {fmt(v_max)} per step, expected at least {MIN_V_MAX_DIAGONALS:g} x the "
                                  f"domain diagonal {fmt(diagonal)} (a crossing within a million steps)")
        if not listed:
            break
    mass_covs, widths = units.mass_cov(ck, a, n, step_s, [[3.0, 0.0], [0.0, 3.0]])
    side = max(upper[0] - lower[0], upper[1] - lower[1])
    listed_c = isinstance(a.get("sweep_width"), list) or units._is_matrix_list(a.get("mass_cov"))
    for j, mass_cov in enumerate(mass_covs):
        sigma = math.sqrt(max(mass_cov[0][0], mass_cov[1][1]))
        if sigma > side:   # each deposit would cover the whole grid
            name_c = ("agents.sweep_width" if widths is not None else "agents.mass_cov") \
                + (f"[{j + 1}]" if listed_c else "")
            raise ck.fail(name_c, f"found a deposit σ of {fmt(sigma)}, expected at most the domain's "
                                  f"longer side {fmt(side)} (grid units)")
    v_max, mass_cov = units.team_value(v_maxes), units.team_value(mass_covs, pick=lambda values: values[0])
    mixed_v = None if all(v == v_max for v in v_maxes) else tuple(v_maxes)
    mixed_c = None if all(c == mass_cov for c in mass_covs) else tuple(mass_covs)
    altitude = units.altitude(ck, a, n, geo is not None)
    team = None
    if "team" in a:
        team = ck.integer(a["team"], "agents.team", 1)
        if team > len(starts):
            raise ck.fail("agents.team", f"found {team}, but {where} lists only {len(starts)} starts")
    agents = Agents(tuple(starts), v_max, mass_cov, team, launch, v_maxes=mixed_v, mass_covs=mixed_c)

    holes = _holes(ck, doc, reference is not None)
    zones = _nogo(ck, doc, geo)
    for index, zone in enumerate(zones, start=1):   # a start inside a polygon; raster masks are checked on the grid
        if zone.polygons:
            from .maps.nogo import NoGo
            inside = NoGo.from_points(list(zone.polygons), source).contains(np.array(starts))
            if inside.any():
                j = int(np.flatnonzero(inside)[0])
                shown = f"{list(launch[j])} (lon, lat)" if launch else list(starts[j])
                grown = f" or its {fmt(zone.buffer)} m buffer" if zone.buffer else ""
                raise ck.fail(f"{where}[{j + 1}]", f"found the start {shown} inside no-go zone {index}{grown}, "
                                                   f"expected a start outside every zone")

    sorties = units.sorties(ck, a, n, step_s, geo, domain, zones)
    if sorties is not None:
        if sorties.land is None:
            sorties = dataclasses.replace(sorties, land=tuple(starts), land_lonlat=launch)
        agents = dataclasses.replace(agents, land=sorties.land)

    g = ck.table(doc, "greedy", "greedy", required=False)
    ck.known(g, GREEDY_KEYS, "greedy")
    greedy = Greedy(
        beta=ck.positive(g.get("beta", Greedy.beta), "greedy.beta"),
        gamma=nonnegative(ck, g.get("gamma", Greedy.gamma), "greedy.gamma"),
        max_dwell=ck.integer(g.get("max_dwell", Greedy.max_dwell), "greedy.max_dwell", 1),
    )

    K, duration = units.steps(ck, r, step_s, RunSettings.steps)
    run = RunSettings(steps=K, seed=ck.integer(r.get("seed", RunSettings.seed), "run.seed", 0))

    s = ck.table(doc, "smc", "smc", required=False)
    ck.known(s, SMC_KEYS, "smc")
    smc = SMCSettings(modes=ck.integer(s.get("modes", SMCSettings.modes), "smc.modes", 1))

    m = ck.table(doc, "mpc", "mpc", required=False)
    diagonal = math.hypot(*(u - lo for lo, u in zip(domain.lower, domain.upper)))
    ck.known(m, MPC_KEYS, "mpc")
    objective = m.get("objective", MPCSettings.objective)
    if not isinstance(objective, str) or objective not in MPC_OBJECTIVES:
        raise ck.fail("mpc.objective", f"found {show(objective)}, expected one of {', '.join(MPC_OBJECTIVES)}")
    mpc = MPCSettings(
        horizon=ck.integer(m.get("horizon", MPCSettings.horizon), "mpc.horizon", 1),
        separation=nonnegative(ck, m.get("separation", MPCSettings.separation), "mpc.separation",
                                diagonal, "the domain diagonal: no two agents could keep it"),
        control_weight=nonnegative(ck, m.get("control_weight", MPCSettings.control_weight), "mpc.control_weight",
                                    MAX_CONTROL_WEIGHT, "the ledger cost is of order 1: a weight above this "
                                    "only holds the agents still, and overflows the solver's cost"),
        window=nonnegative(ck, m.get("window", MPCSettings.window), "mpc.window",
                            diagonal, "the domain diagonal: the cost map would be the whole grid"),
        objective=objective,
    )
    if reference is not None or zones:
        nx, ny = domain.shape
        if nx * ny > max_cells:   # before a raster is read and resampled onto the grid
            raise ResourceError(f"{source}: domain.resolution: grid of {nx} x {ny} = {nx * ny:,} cells exceeds "
                                f"the limit of {max_cells:,} cells; coarsen the resolution or raise --max-cells")
    the_units = None if step_s is None else units.Units(step_s, speeds, widths, duration, altitude)
    raster = geo.map_raster() if geo is not None and geo.warped is not None else None
    return Problem(name.strip(), domain, tuple(components), agents, holes, greedy, run, smc, mpc, source,
                   _ensemble_settings(ck, doc), reference, zones,
                   _build_map(domain, reference, holes, zones, starts, source, raster) if reference is not None
                   else None, the_units, geo.settings if geo is not None else None, sorties)


def _reference(ck: Checker, doc: dict, is_geo: bool) -> Reference | None:
    """The optional [reference] table: file (relative to the problem file), smooth >= 0; with [geo] also
    what a GeoTIFF's pixels hold (values) and its band."""
    if "reference" not in doc:
        return None
    r = ck.table(doc, "reference", "reference")
    ck.known(r, REFERENCE_KEYS | (GEO_REFERENCE_KEYS if is_geo else set()), "reference")
    file, path = _map_file(ck, r, "reference.file", required=True)
    smooth = nonnegative(ck, r.get("smooth", 0.0), "reference.smooth")
    if not is_geo:
        return Reference(file, path, smooth=smooth)
    from .geo.keys import reference_values
    values, band = reference_values(ck, r)
    return Reference(file, path, smooth=smooth, values=values, band=band)


def _map_file(ck: Checker, table: dict, name: str, required: bool) -> tuple[str, str] | tuple[None, None]:
    """(as written, resolved against the problem file's folder) of a raster file key."""
    if name.rsplit(".", 1)[1] not in table:
        if required:
            raise ck.fail(name, "missing, expected a raster file (.npy | .csv | .png | .tif)")
        return None, None
    value = table[name.rsplit(".", 1)[1]]
    if not isinstance(value, str) or not value.strip():
        raise ck.fail(name, f"found {show(value)}, expected a raster file name (a string)")
    base = Path(ck.source).parent if not ck.source.startswith("<") else Path(".")
    return value, str(base / value)


def _holes(ck: Checker, doc: dict, is_map: bool) -> Holes:
    """[holes]: radius (ellipses); mass | threshold and min_mass (a [reference] map only)."""
    h = ck.table(doc, "holes", "holes", required=False)
    ck.known(h, HOLES_KEYS, "holes")
    radius = ck.positive(h.get("radius", Holes.radius), "holes.radius")
    if not is_map:
        for key in ("mass", "min_mass", "threshold"):
            if key in h:
                raise ck.fail(f"holes.{key}", "found it with [[components]], expected it only with a [reference] map")
        return Holes(radius)
    if "mass" in h and "threshold" in h:
        raise ck.fail("holes.threshold", "found both holes.mass and holes.threshold, expected one of them")
    mass = threshold = None
    if "threshold" in h:
        threshold = ck.positive(h["threshold"], "holes.threshold")
        if threshold > 1:
            raise ck.fail("holes.threshold", f"found {fmt(threshold)}, expected a share of rho*'s peak in (0, 1]")
    else:
        mass = ck.positive(h.get("mass", 0.8), "holes.mass")
        if mass > 1:
            raise ck.fail("holes.mass", f"found {fmt(mass)}, expected a share of rho* in (0, 1]")
    min_mass = nonnegative(ck, h.get("min_mass", Holes.min_mass), "holes.min_mass")
    if min_mass >= 1:
        raise ck.fail("holes.min_mass", f"found {fmt(min_mass)}, expected a share of rho* in [0, 1)")
    return Holes(radius, mass, min_mass, threshold)


#: Suffixes of a zone file of lon/lat polygons ([geo] problems); any other ``[[nogo]] file`` is a raster mask.
ZONE_FILES = (".geojson", ".json", ".kml")


def _nogo(ck: Checker, doc: dict, geo) -> tuple[NoGoZone, ...]:
    """[[nogo]] tables: each a polygon ``points``, a raster mask ``file`` or, with [geo], a GeoJSON / KML
    ``file`` of lon/lat polygons grown by ``buffer`` metres; polygons validated here."""
    raw = doc.get("nogo")
    if raw is None:
        return ()
    if not isinstance(raw, list) or not all(isinstance(z, dict) for z in raw):
        raise ck.fail("nogo", f"found {show(raw)}, expected [[nogo]] tables")
    from .maps.nogo import validate_polygon
    zones = []
    for i, z in enumerate(raw, start=1):
        where = f"nogo[{i}]"
        ck.known(z, NOGO_KEYS | (GEO_NOGO_KEYS if geo is not None else set()), where)
        if ("points" in z) == ("file" in z):
            raise ck.fail(where, "expected exactly one of points (a polygon) or file (a no-go raster mask"
                                 + (", a GeoJSON or a KML file)" if geo is not None else ")"))
        is_zone_file = "file" in z and isinstance(z["file"], str) and z["file"].lower().endswith(ZONE_FILES)
        if "buffer" in z and not is_zone_file:
            raise ck.fail(f"{where}.buffer", "applies only to a GeoJSON or KML zone file, expected no buffer here")
        if "file" in z:
            file, path = _map_file(ck, z, f"{where}.file", True)
            if not is_zone_file:
                zones.append(NoGoZone(file=file, path=path))
                continue
            if geo is None:
                raise ck.fail(f"{where}.file", f"found {show(file)}, a zone file of lon/lat polygons, without [geo], "
                                               "expected a [geo] table naming the planning frame")
            buffer = nonnegative(ck, z.get("buffer", 0.0), f"{where}.buffer")
            geometry, pieces = geo.zone(ck, path, f"{where}.file", buffer)
            zones.append(NoGoZone(file=file, path=path, buffer=buffer, pieces=pieces, geometry=geometry))
            continue
        pts = z["points"]
        if not isinstance(pts, list) or len(pts) > 10_000:
            raise ck.fail(f"{where}.points", f"found {show(pts)}, expected a list of [x, y] points (at most 10000)")
        pts = [ck.vec2(p, f"{where}.points[{k + 1}]") for k, p in enumerate(pts)]
        poly = validate_polygon(pts, ck.source, f"{where}.points")
        zones.append(NoGoZone(points=tuple((float(x), float(y)) for x, y in poly)))
    return tuple(zones)


def _build_map(domain: Domain, reference: Reference, holes: Holes, zones, starts, source: str, raster=None):
    """The map of a [reference] problem; ``raster`` a maps.raster.Raster already on the grid (a warped
    GeoTIFF), else the file is read."""
    from .maps.build import build_map, build_zones
    polygons = [(i, p) for i, zz in enumerate(zones, 1) for p in zz.polygons]
    z = build_zones(polygons, [(i, zz.path) for i, zz in enumerate(zones, 1) if zz.is_raster], domain.lower,
                    domain.upper, domain.shape, source)
    return build_map(reference.path, reference.smooth, domain.lower, domain.upper, domain.shape,
                     mass=holes.mass, threshold=holes.threshold, min_mass=holes.min_mass, radius=holes.radius,
                     zones=z, starts=starts, source=source, raster=raster)


def _ensemble_settings(ck: Checker, doc: dict) -> EnsembleSettings:
    """The optional [ensemble] table: starts = "uniform" | "jitter", radius > 0 (jitter only, required)."""
    e = ck.table(doc, "ensemble", "ensemble", required=False)
    ck.known(e, ENSEMBLE_KEYS, "ensemble")
    starts = e.get("starts", EnsembleSettings.starts)
    if starts not in ("uniform", "jitter"):
        raise ck.fail("ensemble.starts", f"found {show(starts)}, expected one of uniform, jitter")
    if "radius" not in e:
        if starts == "jitter":
            raise ck.fail("ensemble.radius", "missing, expected a radius > 0 (grid units) for starts = \"jitter\"")
        return EnsembleSettings(starts)
    if starts != "jitter":
        raise ck.fail("ensemble.radius", f"found {show(e['radius'])}, but a radius applies only to "
                                         "starts = \"jitter\"")
    return EnsembleSettings(starts, ck.positive(e["radius"], "ensemble.radius"))
