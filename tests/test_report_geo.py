"""The report of a geo-referenced problem (issue 31, item 5): map axes in metres of the frame with the CRS
named, a scale bar as long as its label says, the zones drawn as planned, time axes in minutes, and each
agent's flown distance and flight time — each against an independent recomputation (pyproj for the frame's
name, the trace's positions and phases for the flights, shapely for the zone's area)."""
from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

pypdf = pytest.importorskip("pypdf")
pytest.importorskip("rasterio")

from ergoplan import libm  # noqa: E402
from ergoplan.density import Grid  # noqa: E402
from ergoplan.problem import load_problem, parse_problem  # noqa: E402
from ergoplan.report import build_report, make_pages  # noqa: E402
from ergoplan.report import figures as F  # noqa: E402
from ergoplan.report.geo import MapFrame, airborne_steps, length_text, round_length, step_seconds  # noqa: E402
from ergoplan.report.runs import load_result, plan_runs  # noqa: E402
from conftest import REPORT_TOML  # noqa: E402

LON0, LAT0, PIXEL = 7.97, 46.61, 1.0 / 1500     # the map's top-left corner and pixel (degrees)
ROWS, COLS = 30, 45                              # about 2.2 km x 2.3 km
# a reserve with a clearing (an interior ring): the loader cuts it into several simple pieces
ZONE = [[7.990, 46.5905], [7.998, 46.5905], [7.998, 46.5945], [7.990, 46.5945], [7.990, 46.5905]]
CLEARING = [[7.993, 46.5918], [7.993, 46.5932], [7.995, 46.5932], [7.995, 46.5918], [7.993, 46.5918]]
STEP_S, DURATION = 2.0, 1.0                      # seconds per step, minutes: K = 30
PROBLEM = f"""
name = "geo-report-test"
[geo]
crs = "utm"
[domain]
resolution = 25.0
[reference]
file = "poa.tif"
[[nogo]]
file = "zone.geojson"
buffer = 10.0
[agents]
launch = [[7.985, 46.600], [7.982, 46.598]]
speed = 8.0
sweep_width = 50.0
[run]
step_seconds = {STEP_S}
duration = {DURATION}
"""
METHODS = ("greedy", "smc")


def write_geo_problem(folder: Path) -> Path:
    import rasterio
    from rasterio.transform import from_origin

    yy, xx = np.mgrid[0:ROWS, 0:COLS]
    values = (libm.exp(-((xx - 15) ** 2 + (yy - 12) ** 2) / 30.0)
              + 0.7 * libm.exp(-((xx - 33) ** 2 + (yy - 12) ** 2) / 40.0) + 0.001)
    with rasterio.open(folder / "poa.tif", "w", driver="GTiff", height=ROWS, width=COLS, count=1,
                       dtype="float32", crs="EPSG:4326", transform=from_origin(LON0, LAT0, PIXEL, PIXEL)) as dst:
        dst.write(values.astype("float32"), 1)
    zone = {"type": "Feature", "properties": {}, "geometry": {"type": "Polygon", "coordinates": [ZONE, CLEARING]}}
    (folder / "zone.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": [zone]}))
    (folder / "p.toml").write_text(PROBLEM)
    return folder / "p.toml"


@pytest.fixture(scope="module")
def geo_file(tmp_path_factory) -> Path:
    return write_geo_problem(tmp_path_factory.mktemp("geo_report"))


@pytest.fixture(scope="module")
def geo_report(geo_file, tmp_path_factory):
    """One report (greedy vs SMC, K from run.duration), its pages' text, and its pages rebuilt as figures
    from the same runs folder (so the axes' data can be read)."""
    out = tmp_path_factory.mktemp("geo_pdf") / "geo.pdf"
    info = build_report(geo_file, out, workers=2, command="pytest geo report", methods=METHODS)
    problem = load_problem(geo_file)
    grid = Grid.from_problem(problem)
    plan = plan_runs(problem, None, methods=METHODS)
    results = {s.key: load_result(s, info.runs_dir) for s in plan.specs}
    figures = list(make_pages(problem, grid, plan, results, command="again", workers=2, runs_seconds=0.0,
                              runs_dir=info.runs_dir))
    texts = [page.extract_text() for page in pypdf.PdfReader(out).pages]
    return info, problem, plan, figures, texts


def utm_name() -> str:
    """The frame's name, independently: the UTM zone of lon 7.99 is 32, north."""
    import pyproj
    zone = int((7.99 + 180) // 6) + 1
    return pyproj.CRS.from_epsg(32600 + zone).name


# ---------------------------------------------------------------------------------------------
def test_round_lengths_and_their_labels_by_hand():
    assert round_length(2960.0) == 500.0          # a quarter: 740 m
    assert round_length(4000.0) == 1000.0
    assert round_length(9000.0) == 2000.0
    assert round_length(400.0) == 100.0
    assert round_length(85.0) == 20.0
    assert [length_text(v) for v in (20.0, 500.0, 1000.0, 2000.0, 2500.0)] == \
        ["20 m", "500 m", "1 km", "2 km", "2.5 km"]


def test_airborne_steps_count_the_steps_off_the_ground():
    phase = np.array([[0, 3], [0, 3], [1, 3], [2, 0], [3, 0], [3, 1]])   # K = 5, two agents
    # agent 1 ends steps 1, 2, 3 airborne (0, 1, 2) and steps 4, 5 on the ground; agent 2 steps 3, 4, 5
    assert list(airborne_steps(phase, 2, 5)) == [3, 3]
    assert list(airborne_steps(None, 3, 7)) == [7, 7, 7]


def test_a_problem_without_units_keeps_its_grid_pages():
    problem = parse_problem(REPORT_TOML)
    assert MapFrame.from_problem(problem, Grid.from_problem(problem)) is None
    assert step_seconds(problem) is None


def test_map_axes_name_the_crs_and_the_scale_bar_is_as_long_as_its_label(geo_file):
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    problem = load_problem(geo_file)
    grid = Grid.from_problem(problem)
    frame = MapFrame.from_problem(problem, grid)
    fig = F.plot_reference(grid, problem.starts(), frame=frame)
    ax = fig.axes[0]
    name = utm_name()
    assert name == "WGS 84 / UTM zone 32N"
    assert "easting" in ax.get_xlabel() and name in ax.get_xlabel()
    assert "northing" in ax.get_ylabel() and name in ax.get_ylabel()
    # tick labels: km from the origin the label names (a round km at or below the domain's lower corner)
    x0 = float(re.search(r"km from ([\d\u2009]+) m", ax.get_xlabel()).group(1).replace("\u2009", ""))
    assert x0 % 1000 == 0 and grid.lower[0] - 1000 < x0 <= grid.lower[0]
    fig.canvas.draw()
    for tick in ax.get_xticklabels():
        if tick.get_text():
            assert float(tick.get_text()) == pytest.approx((tick.get_position()[0] - x0) / 1000)
    bars = [a for a in ax.get_children() if isinstance(a, AnchoredSizeBar)]
    assert len(bars) == 1
    bar = bars[0]
    width = bar.size_bar.get_children()[0].get_width()        # data units: metres of the frame
    value, unit = bar.txt_label.get_text().split()
    assert width == pytest.approx(float(value) * {"m": 1.0, "km": 1000.0}[unit])
    span = float(grid.upper[0] - grid.lower[0])
    assert span / 10 <= width <= span / 4
    assert bar.size_bar.get_children()[0].get_transform() is not None


def test_each_zone_is_one_patch_covering_its_area_and_not_its_clearing(geo_file):
    from matplotlib.patches import PathPatch
    from shapely.geometry import Point

    problem = load_problem(geo_file)
    zone = problem.nogo[0]
    assert len(zone.pieces) > 1            # planned as several simple pieces
    grid = Grid.from_problem(problem)
    fig = F.plot_reference(grid, problem.starts(), frame=MapFrame.from_problem(problem, grid))
    patches = [p for p in fig.axes[0].patches if isinstance(p, PathPatch) and p.get_hatch() == "//"]
    assert len(patches) == 1               # one patch per zone: no seams between the pieces
    path = patches[0].get_path()
    x0, y0, x1, y1 = zone.geometry.bounds
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(x0, x1, 400), rng.uniform(y0, y1, 400)])
    inside = np.array([zone.geometry.contains(Point(p)) for p in pts])
    near = np.array([zone.geometry.exterior.distance(Point(p)) < 1.0 or
                     any(r.distance(Point(p)) < 1.0 for r in zone.geometry.interiors) for p in pts])
    assert inside.any() and (~inside).any()
    # what the renderer fills (the non-zero rule; Path.contains_points ignores a ring's orientation)
    drawn = np.array([winding_number(path.to_polygons(closed_only=False), p) != 0 for p in pts])
    assert np.array_equal(drawn[~near], inside[~near])
    clearing = Point(np.mean(CLEARING[:4], axis=0))     # its centre, in lon/lat: in the frame, not drawn
    cx, cy = problem.geo.frame.to_lonlat(*zone.geometry.interiors[0].centroid.coords[0])
    assert abs(float(cx) - clearing.x) < 1e-4 and abs(float(cy) - clearing.y) < 1e-4
    assert winding_number(path.to_polygons(closed_only=False), zone.geometry.interiors[0].centroid.coords[0]) == 0


def winding_number(rings, point) -> int:
    """Σ over the rings of how many times each winds round ``point`` (counter-clockwise positive)."""
    px, py = point
    total = 0
    for ring in rings:
        ring = np.asarray(ring, dtype=float)
        for (x0, y0), (x1, y1) in zip(ring, np.roll(ring, -1, axis=0)):
            cross = (x1 - x0) * (py - y0) - (px - x0) * (y1 - y0)
            if y0 <= py < y1 and cross > 0:
                total += 1
            elif y1 <= py < y0 and cross < 0:
                total -= 1
    return total


def test_flight_table_against_the_traces(geo_report):
    info, problem, plan, _, texts = geo_report
    page = next(t for t in texts if "Flights - each agent" in t)
    K = int(DURATION * 60 / STEP_S)
    for key in plan.compare:
        with np.load(info.runs_dir / key / "trace.npz") as z:
            pos, phase = z["positions"], z["agent_phase"]
        assert pos.shape[0] == K + 1
        label = load_result(plan.by_key[key], info.runs_dir).label
        block = page[page.index(f"{label} (N = "):]
        for j in range(pos.shape[1]):
            flown = sum(math.hypot(*(pos[k + 1, j] - pos[k, j])) for k in range(K))   # metres
            airborne = sum(1 for k in range(1, K + 1) if phase[k, j] != 3)
            minutes = airborne * STEP_S / 60
            row = re.search(rf"^{j + 1} ([\d.]+) (\d+) ([\d.]+) ([\d.]+) ([\d.]+)$", block, re.M)
            assert row, block[:400]
            assert float(row.group(1)) == pytest.approx(flown / 1000, abs=6e-4)
            assert int(row.group(2)) == airborne
            assert float(row.group(3)) == pytest.approx(minutes, abs=0.06)
            assert float(row.group(4)) == pytest.approx(flown / (minutes * 60), abs=6e-3)
            assert float(row.group(5)) == 8.0
            assert flown > 0 and flown <= 8.0 * STEP_S * K + 1e-6      # never above its speed limit
        assert minutes == pytest.approx(DURATION)                    # today every agent flies the horizon


def test_time_axes_are_minutes_and_end_at_the_duration(geo_report):
    _, _, _, figures, _ = geo_report
    minute_axes, lines = 0, 0
    for fig in figures:
        for ax in fig.axes:
            label = ax.get_xlabel()
            assert "k (steps)" not in label
            if label.startswith("t (minutes"):
                minute_axes += 1
                first = STEP_S / 60.0 if ax.get_xscale() == "log" else 0.0   # a log axis (POS) starts at step 1
                for line in ax.get_lines():
                    x = line.get_xdata()
                    y = line.get_ydata()
                    if len(x) == 2 and (x[0] == x[1] or y[0] == y[1]):          # a marker line (axvline, axhline)
                        continue
                    assert x[0] == pytest.approx(first) and x[-1] == pytest.approx(DURATION)
                    lines += 1
                assert ax.get_xlim()[1] <= DURATION * 1.1 + 1e-9
    assert minute_axes >= 4 and lines >= 3    # Fig. 4 (a, b), the comparison, the schedules


def test_title_page_names_frame_map_crs_launches_and_units(geo_report):
    _, problem, _, _, texts = geo_report
    title = texts[0]
    assert utm_name() in title and "EPSG:32632" in title
    assert re.search(r"map CRS\s+EPSG:4326", title)
    for lon, lat in ((7.985, 46.600), (7.982, 46.598)):
        assert f"{lon:.6f}, {lat:.6f}" in title
    assert "2 s; K = 30 steps = 1.0 min" in title
    assert "8 m/s" in title and "width 50 m" in title
    fig3 = next(t for t in texts if "Fig. 3 - snapshots" in t)
    assert f"in {utm_name()}" in fig3 and "500 m" in fig3


def test_visit_rows_in_minutes_by_hand():
    from ergoplan.report.runs import RunResult
    visit = dict(complete=True, theorem1_ok=True, start=30, arrive=60, depart=150, hole=2, cycle=1,
                 transit_steps=30.0, dwell_steps=90.0, a=0.5, theorem1_bound=30.0)
    r = RunResult(spec=None, summary={"visits": [visit]}, V=np.linspace(2, 1, 200))
    row = F.theorem1_visit_rows(r, 2.0)[0]                 # 2 s a step: 30 steps = 1 minute
    assert row[3:8] == ["1.00", "2.00", "5.00", "1.00", "3.00"] and row[9] == "1.00"
    assert F.theorem1_visit_rows(r)[0][3:8] == ["30", "60", "150", "30.0", "90.0"]   # steps without units
