"""A ``[geo]`` problem end to end through the command line (DESIGN "Round 3 → Geo-referenced problems"):
a GeoTIFF in EPSG:4326 warped into UTM, launches in lon/lat, a GeoJSON no-fly zone with a buffer, check
--out, run, export; and the bad input the issue lists, each exit 2 with one line naming the field."""
from __future__ import annotations

import json

import numpy as np
import pyproj
import pytest

from ergoplan import libm
from ergoplan.cli import main
from ergoplan.problem import load_problem

LON0, LAT0, PIXEL = 7.97, 46.61, 1.0 / 1500        # the map's top-left corner and pixel (degrees)
ROWS, COLS = 60, 90
ZONE = [[7.995, 46.585], [8.005, 46.585], [8.005, 46.592], [7.995, 46.592], [7.995, 46.585]]

PROBLEM = """
name = "geo-test"
[geo]
crs = "{crs}"
[domain]
resolution = 20.0
[reference]
file = "poa.tif"
[[nogo]]
file = "zone.geojson"
buffer = 15.0
[agents]
launch = {launch}
speed = 8.0
sweep_width = 60.0
altitude = 45.0
[run]
step_seconds = 2.0
duration = 4.0
"""
LAUNCH = "[[7.99, 46.595], [8.0, 46.6]]"


def write_map(folder, *, crs="EPSG:4326", values=None):
    import rasterio
    from rasterio.transform import from_origin

    yy, xx = np.mgrid[0:ROWS, 0:COLS]
    if values is None:
        values = (libm.exp(-((xx - 30) ** 2 + (yy - 25) ** 2) / 60.0)
                  + 0.7 * libm.exp(-((xx - 65) ** 2 + (yy - 40) ** 2) / 90.0) + 0.001)
    profile = dict(driver="GTiff", height=ROWS, width=COLS, count=1, dtype="float32",
                   transform=from_origin(LON0, LAT0, PIXEL, PIXEL))
    if crs is not None:
        profile["crs"] = crs
    with rasterio.open(folder / "poa.tif", "w", **profile) as dst:
        dst.write(values.astype("float32"), 1)


def write_problem(folder, *, crs="utm", launch=LAUNCH, zone=None, text=None):
    write_map(folder)
    feature = {"type": "Feature", "properties": {}, "geometry": {"type": "Polygon", "coordinates": [zone or ZONE]}}
    (folder / "zone.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": [feature]}))
    path = folder / "p.toml"
    path.write_text(text if text is not None else PROBLEM.format(crs=crs, launch=launch))
    return path


@pytest.fixture(scope="module")
def geo_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("geo")
    write_problem(folder)
    return folder


def test_loads_in_utm_with_launches_round_tripping(geo_dir):
    p = load_problem(geo_dir / "p.toml")
    assert p.geo.frame.epsg == 32632                 # lon 8 E, north: UTM 32N
    to_utm = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True)
    back = pyproj.Transformer.from_crs("EPSG:32632", "EPSG:4326", always_xy=True)
    geod = pyproj.Geod(ellps="WGS84")
    for (lon, lat), (x, y) in zip(p.agents.launch, p.agents.start):
        ex, ey = to_utm.transform(lon, lat)
        assert abs(ex - x) < 1e-6 and abs(ey - y) < 1e-6
        lon2, lat2 = back.transform(x, y)
        assert geod.inv(lon, lat, lon2, lat2)[2] < 1e-3   # round trip within a millimetre on the ground
    assert p.agents.v_max == 16.0 and p.run.steps == 120 and p.units.altitude == (45.0, 45.0)
    # the domain: whole multiples of the resolution that hold the map's footprint
    lo, hi = np.array(p.domain.lower), np.array(p.domain.upper)
    assert np.all(np.mod(lo, 20.0) == 0) and np.all(np.mod(hi, 20.0) == 0)
    corners = [to_utm.transform(LON0 + a * COLS * PIXEL, LAT0 - b * ROWS * PIXEL) for a in (0, 1) for b in (0, 1)]
    for cx, cy in corners:
        assert lo[0] <= cx <= hi[0] and lo[1] <= cy <= hi[1]


def test_rho_star_is_zero_in_the_buffered_zone_and_sums_to_one(geo_dir):
    import shapely

    from ergoplan.density import Grid

    p = load_problem(geo_dir / "p.toml")
    grid = Grid.from_problem(p)
    assert (grid.rho_star * grid.cell_area).sum() == pytest.approx(1.0, abs=1e-12)
    to_utm = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True)
    ring = [to_utm.transform(lon, lat) for lon, lat in ZONE]
    grown = shapely.Polygon(ring).buffer(15.0 - 1.0)      # well inside the 15 m buffer
    xs, ys = np.meshgrid(*grid.centres(), indexing="ij")
    inside = shapely.contains_xy(grown, xs, ys)
    assert inside.any() and (grid.rho_star[inside] == 0).all()
    assert grid.zones.blocked[inside].all()


def test_check_out_writes_the_geo_files(geo_dir, tmp_path):
    import rasterio

    out = tmp_path / "c"
    assert main(["check", str(geo_dir / "p.toml"), "--out", str(out)]) == 0
    assert sorted(f.name for f in out.iterdir()) == ["areas.geojson", "holes.npy", "reference.npy", "reference.tif"]
    ref = np.load(out / "reference.npy")
    with rasterio.open(out / "reference.tif") as src:
        assert src.crs.to_epsg() == 32632
        density = src.read(1)
        assert src.transform.a == 20.0 and src.transform.e == -20.0
    assert np.allclose(density * 400.0, ref, rtol=1e-12, atol=0)
    areas = json.loads((out / "areas.geojson").read_text())
    assert "crs" not in areas
    kinds = [f["properties"]["kind"] for f in areas["features"]]
    assert kinds.count("nogo") == 1 and kinds.count("hole") >= 1


def test_run_and_export_end_to_end(geo_dir, tmp_path):
    run_dir, plans = tmp_path / "r", tmp_path / "plans"
    assert main(["run", str(geo_dir / "p.toml"), "--quiet", "--out", str(run_dir)]) == 0
    rec = json.loads((run_dir / "problem.json").read_text())
    assert rec["geo"]["epsg"] == 32632 and rec["agents"]["speed_mps"] == [8.0, 8.0]
    assert rec["agents"]["altitude_m"] == [45.0, 45.0] and len(rec["zones"]) == 1
    assert main(["export", str(run_dir), "--out", str(plans)]) == 0
    names = sorted(f.name for f in plans.iterdir())
    assert {"agent1.plan", "agent2.plan", "agent1.waypoints", "agent2.waypoints", "mission.geojson",
            "mission.kml", "export.json"} <= set(names)
    plan = json.loads((plans / "agent1.plan").read_text())
    assert plan["fileType"] == "Plan" and plan["mission"]["cruiseSpeed"] == 8.0
    assert len(plan["geoFence"]["polygons"]) == 1


@pytest.mark.parametrize("edit, field", [
    (dict(crs="EPSG:4326"), "geo.crs"),                        # geographic: degrees
    (dict(crs="EPSG:999999"), "geo.crs"),                      # unknown
    (dict(launch="[[7.99, 46.595], [190.0, 46.6]]"), "agents.launch[2]"),
    (dict(launch="[[7.99, 46.595], [8.0, 96.6]]"), "agents.launch[2]"),
    (dict(launch="[[7.99, 46.595], [8.0, 46.588]]"), "agents.launch[2]"),   # inside the zone
    (dict(launch="[[7.99, 46.595], [9.5, 46.6]]"), "agents.launch[2]"),     # outside the map's domain
])
def test_bad_geo_input_is_one_line_naming_the_field(tmp_path, capsys, edit, field):
    path = write_problem(tmp_path, **edit)
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and f": {field}: " in err, err


def test_geotiff_without_crs_is_refused(tmp_path, capsys):
    path = write_problem(tmp_path)
    write_map(tmp_path, crs=None)
    assert main(["check", str(path)]) == 2
    assert ": reference.file: " in capsys.readouterr().err


def test_map_missing_the_domain_is_refused(tmp_path, capsys):
    text = PROBLEM.format(crs="utm", launch=LAUNCH).replace(
        "resolution = 20.0", "lower = [0.0, 0.0]\nupper = [2000.0, 2000.0]\nresolution = 20.0")
    path = write_problem(tmp_path, text=text)
    assert main(["check", str(path)]) == 2
    assert ": reference.file: " in capsys.readouterr().err


@pytest.mark.parametrize("geojson, kind", [
    ({"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {},
                                                 "geometry": {"type": "Point", "coordinates": [8.0, 46.59]}}]},
     "no polygon"),
    ({"type": "Polygon", "coordinates": [[[7.995, 46.585], [8.005, 46.592], [8.005, 46.585], [7.995, 46.592],
                                          [7.995, 46.585]]]}, "self-intersecting"),
    ("not json at all", "unreadable"),
])
def test_bad_zone_files_name_the_zone(tmp_path, capsys, geojson, kind):
    path = write_problem(tmp_path)
    (tmp_path / "zone.geojson").write_text(geojson if isinstance(geojson, str) else json.dumps(geojson))
    assert main(["check", str(path)]) == 2, kind
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and ": nogo[1].file: " in err, err


def test_export_refuses_a_run_without_geo_and_bad_flags(tmp_path, capsys):
    problem = tmp_path / "plain.toml"
    problem.write_text("""
[domain]
lower = [0.0, 0.0]
upper = [50.0, 50.0]
[[components]]
weight = 1.0
mean = [25.0, 25.0]
cov = [[20.0, 0.0], [0.0, 20.0]]
[agents]
start = [[5.0, 5.0]]
v_max = 2.0
[run]
steps = 20
""")
    run_dir = tmp_path / "r"
    assert main(["run", str(problem), "--quiet", "--out", str(run_dir)]) == 0
    assert main(["export", str(run_dir), "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert str(run_dir) in err and "[geo]" in err and not (tmp_path / "e").exists()
    for flags, flag in ((["--tolerance", "0"], "--tolerance"), (["--tolerance", "-3"], "--tolerance"),
                        (["--tolerance", "nan"], "--tolerance"), (["--max-items", "2"], "--max-items"),
                        (["--firmware", "dji"], "--firmware")):
        assert main(["export", str(run_dir), *flags, "--out", str(tmp_path / "e")]) == 2
        assert capsys.readouterr().err.startswith(f"ergoplan: {flag}: ")
    (tmp_path / "afile").write_text("x")          # --out policy: a file where a folder is wanted
    assert main(["export", str(run_dir), "--out", str(tmp_path / "afile")]) == 2
