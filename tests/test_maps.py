"""ergoplan.maps against oracles: hand-computed rebinning, the image row convention, hole finding on
two separated Gaussians, hand-counted polygon rasterisation, hand-made segment cases, and the
shortest path around a wall."""
from __future__ import annotations

import math
import os
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from ergoplan import libm
from ergoplan.errors import ProblemError
from ergoplan.maps import (FreeSpace, NoGo, cells_from_raster_mask, check_nogo, find_holes, mask_density,
                           read_raster, resample, validate_polygon, waypoints)
from ergoplan.maps.raster import overlap_matrix, rebin_mass, uniform_overlap


def _mass(raster: np.ndarray, lower, upper, shape) -> np.ndarray:
    """Grid cell masses (as shares of the raster's mass) from resample's ρ*."""
    rho = resample(raster, lower, upper, shape)
    dA = (upper[0] - lower[0]) / shape[0] * (upper[1] - lower[1]) / shape[1]
    return rho * dA


# -- conservative resampling ---------------------------------------------------------------------
def test_upsample_2x2_to_4x4_by_hand():
    raster = np.array([[1.0, 2.0],     # top row: largest y
                       [3.0, 4.0]])
    m = _mass(raster, (0, 0), (4, 4), (4, 4))
    # each raster cell's mass (value/10) splits evenly over its 2x2 block of grid cells
    expected = np.zeros((4, 4))
    expected[0:2, 2:4] = 1 / 40        # top-left → small x, large y
    expected[2:4, 2:4] = 2 / 40
    expected[0:2, 0:2] = 3 / 40
    expected[2:4, 0:2] = 4 / 40
    np.testing.assert_allclose(m, expected, rtol=0, atol=1e-15)


def test_downsample_3x3_to_2x2_by_hand():
    raster = np.arange(1.0, 10.0).reshape(3, 3)      # rows top→bottom: 1 2 3 / 4 5 6 / 7 8 9
    m = _mass(raster, (0, 0), (2, 2), (2, 2)) * raster.sum()
    # 1-D: grid cell 0 takes raster cell 0 whole and half of cell 1; grid cell 1 half of 1 and 2 whole
    w = np.array([[1.0, 0.5, 0.0], [0.0, 0.5, 1.0]])
    xy = raster[::-1].T                               # [ix, iy]
    np.testing.assert_allclose(m, w @ xy @ w.T, atol=1e-12)
    # the bottom-left grid cell: 7 + 0.5·(4 + 8) + 0.25·5
    assert m[0, 0] == pytest.approx(7 + 6 + 1.25)


def test_uniform_overlap_columns_sum_to_one_exactly():
    for ns, nd in [(7, 3), (3, 7), (400, 2000), (13, 13)]:
        w = uniform_overlap(ns, nd)
        np.testing.assert_allclose(np.asarray(w.sum(axis=0)).ravel(), 1.0, rtol=0, atol=4e-16)


def test_general_overlap_matches_uniform():
    a = overlap_matrix(np.linspace(0, 1, 6), np.linspace(0, 1, 4)).toarray()
    b = uniform_overlap(5, 3).toarray()
    np.testing.assert_allclose(a, b, atol=1e-15)


@settings(max_examples=40, deadline=None)
@given(rows=st.integers(1, 12), cols=st.integers(1, 12), nx=st.integers(1, 15), ny=st.integers(1, 15),
       seed=st.integers(0, 2**31 - 1))
def test_rebinning_preserves_mass(rows, cols, nx, ny, seed):
    values = np.random.default_rng(seed).random((rows, cols))
    mass = rebin_mass(values[::-1].T, uniform_overlap(cols, nx), uniform_overlap(rows, ny))
    assert mass.shape == (nx, ny)
    assert mass.sum() == pytest.approx(values.sum(), rel=1e-13)
    assert mass.min() >= 0


@settings(max_examples=25, deadline=None)
@given(n=st.integers(2, 9), m=st.integers(2, 20), seed=st.integers(0, 2**31 - 1))
def test_resample_normalises_and_rebins_block_sums(n, m, seed):
    values = np.random.default_rng(seed).random((n * m, n * m)) + 0.01
    rho = resample(values, (0, 0), (5.0, 5.0), (n, n))
    dA = (5.0 / n) ** 2
    assert (rho * dA).sum() == pytest.approx(1.0, rel=1e-12)
    # downsampling by an integer factor is plain block summation
    blocks = values[::-1].T.reshape(n, m, n, m).sum(axis=(1, 3))
    np.testing.assert_allclose(rho * dA, blocks / values.sum(), rtol=1e-12)


def test_extent_places_raster_inside_domain():
    # a 2x2 raster covering only the left half of a 4x2 domain: the right half gets no mass
    rho = resample(np.ones((2, 2)), (0, 0), (4, 2), (4, 2), extent=(0, 0, 2, 2))
    assert rho[2:].sum() == 0 and (rho[:2] > 0).all()
    assert rho.sum() * 1.0 == pytest.approx(1.0)


def test_smooth_spreads_and_renormalises():
    raster = np.zeros((21, 21))
    raster[10, 10] = 1.0
    rho = resample(raster, (0, 0), (21, 21), (21, 21), smooth=2.0)
    assert rho.sum() == pytest.approx(1.0)
    xs = np.arange(21) + 0.5
    var = (rho.sum(axis=1) * (xs - 10.5) ** 2).sum()
    assert var == pytest.approx(4.0, rel=0.02)        # σ² in world units²


# -- reading files and the image convention ------------------------------------------------------
def _bright_top_left(path, kind):
    a = np.zeros((4, 6))
    a[0, 0] = 1.0
    if kind == "npy":
        np.save(path, a)
    elif kind == "csv":
        np.savetxt(path, a, delimiter=",")
    elif kind == "png-L":
        Image.fromarray((a * 255).astype(np.uint8), mode="L").save(path)
    elif kind == "png-RGBA":
        rgba = np.zeros((4, 6, 4), dtype=np.uint8)
        rgba[..., 3] = 255
        rgba[0, 0, :3] = 255
        Image.fromarray(rgba, mode="RGBA").save(path)
    elif kind == "tif":
        Image.fromarray(a.astype(np.float32), mode="F").save(path)
    return a


@pytest.mark.parametrize("kind,suffix", [("npy", ".npy"), ("csv", ".csv"), ("png-L", ".png"),
                                         ("png-RGBA", ".png"), ("tif", ".tif")])
def test_bright_top_left_pixel_lands_at_small_x_large_y(tmp_path, kind, suffix):
    path = tmp_path / f"map{suffix}"
    _bright_top_left(path, kind)
    raster = read_raster(path)
    assert raster.values.shape == (4, 6)
    assert raster.values[0, 0] == pytest.approx(1.0) and raster.values.sum() == pytest.approx(1.0)
    rho = resample(raster, (0.0, 0.0), (60.0, 40.0), (6, 4))
    ix, iy = np.unravel_index(np.argmax(rho), rho.shape)
    assert (ix, iy) == (0, 3)
    assert rho.sum() * 100.0 == pytest.approx(1.0)


def test_png_luminance_and_alpha(tmp_path):
    rgba = np.zeros((1, 3, 4), dtype=np.uint8)
    rgba[0, 0] = (255, 0, 0, 255)                     # red: 0.299
    rgba[0, 1] = (0, 255, 0, 255)                     # green: 0.587
    rgba[0, 2] = (255, 255, 255, 0)                   # transparent white: no priority
    Image.fromarray(rgba, mode="RGBA").save(tmp_path / "c.png")
    v = read_raster(tmp_path / "c.png").values
    np.testing.assert_allclose(v[0], [0.299, 0.587, 0.0], atol=1e-9)


def _error(fn, *args, **kw) -> ProblemError:
    with pytest.raises(ProblemError) as info:
        fn(*args, **kw)
    assert "\n" not in str(info.value)
    return info.value


@pytest.mark.parametrize("make,needle", [
    (lambda p: None, "found no file"),
    (lambda p: os.mkfifo(p), "a FIFO, expected a .npy raster (a regular file)"),   # before: "found no file"
    (lambda p: p.mkdir(), "a folder, expected a .npy raster (a regular file)"),
    (lambda p: p.write_bytes(b"not a numpy file"), "could not read"),
    (lambda p: np.save(p, np.ones(5)), "2-D"),
    (lambda p: np.save(p, np.ones((2, 2, 2))), "2-D"),
    (lambda p: np.save(p, np.array([[1.0, -1.0]])), "negative"),
    (lambda p: np.save(p, np.array([[1.0, np.nan]])), "NaN"),
    (lambda p: np.save(p, np.array([[1.0, np.inf]])), "NaN/inf"),
    (lambda p: np.save(p, np.zeros((3, 3))), "all zero"),
    (lambda p: np.save(p, np.full((3, 3), np.finfo(float).max)), "sum overflows"),   # each finite, their sum not
])
@pytest.mark.filterwarnings("error")   # no numpy warning before the one line
def test_bad_raster_files(tmp_path, make, needle):
    path = tmp_path / "m.npy"
    make(path)
    err = _error(read_raster, path, source="sar.toml")
    assert err.field == "reference.file" and err.source == "sar.toml"
    assert needle in err.message


@pytest.mark.parametrize("name,raw,needle", [
    ("m.csv", b"", "at least one row"),                                 # numpy's loadtxt warns "no data"
    ("m.tif", b"II*\x00garbage", "could not read"),                   # a TIFF header, then bytes Pillow warns of
])
def test_a_decoders_warning_is_not_printed_before_the_error(tmp_path, name, raw, needle):
    (tmp_path / name).write_bytes(raw)
    with warnings.catch_warnings(record=True) as shown:   # recorded, not raised: a raised one would be "could not read"
        warnings.simplefilter("always")
        assert needle in _error(read_raster, tmp_path / name, source="sar.toml").message
    assert [str(w.message) for w in shown] == []


def test_a_no_go_mask_is_read_as_cells_above_zero(tmp_path):
    np.save(tmp_path / "zero.npy", np.zeros((3, 3)))
    err = _error(read_raster, tmp_path / "zero.npy", source="p.toml", field="nogo[1].file", mask=True)
    assert err.field == "nogo[1].file" and "(the no-go cells)" in err.message
    huge = np.full((3, 3), np.finfo(float).max)      # a sum that overflows says nothing against "> 0"
    np.save(tmp_path / "huge.npy", huge)
    assert (read_raster(tmp_path / "huge.npy", field="nogo[1].file", mask=True).values > 0).all()


def test_bad_suffix_and_caps(tmp_path):
    (tmp_path / "m.jpg").write_bytes(b"x")
    assert ".npy" in _error(read_raster, tmp_path / "m.jpg").message
    np.save(tmp_path / "big.npy", np.ones((10, 10)))
    assert "at most 50" in _error(read_raster, tmp_path / "big.npy", max_cells=50).message
    assert "MiB" in _error(read_raster, tmp_path / "big.npy", max_bytes=10).message
    Image.fromarray(np.ones((10, 10), dtype=np.uint8)).save(tmp_path / "big.png")
    assert "at most 50" in _error(read_raster, tmp_path / "big.png", max_cells=50).message


def test_aspect_mismatch_names_both_aspects():
    err = _error(resample, np.ones((10, 20)), (0, 0), (100, 100), (10, 10), source="p.toml")
    assert err.field == "reference.file" and "2" in err.message and "100/100 = 1" in err.message
    # within one raster cell: accepted
    resample(np.ones((10, 11)), (0, 0), (100, 100), (10, 10))
    # within 1 %: accepted
    resample(np.ones((200, 201)), (0, 0), (100, 100), (10, 10))


def test_a_blur_wider_than_the_grid_is_uniform_and_quick():
    # oracle: with σ ≫ the grid every cell's blur weight over the grid is the same (to (n/σ)²), so ρ* is
    # uniform; σ = 1e300 (σ² overflows) is exactly flat. Scipy's kernel would reach 4σ cells: 4·10⁶ taps.
    raster = np.zeros((40, 40))
    raster[3, 30] = 1.0
    for sigma in (1e6, 1e300):
        rho = resample(raster, (0, 0), (40, 40), (40, 40), smooth=sigma)
        np.testing.assert_allclose(rho, 1.0 / 1600, rtol=1e-8)


def test_a_blur_cut_at_the_grid_keeps_the_full_kernels_result():
    # with mode "constant" a tap beyond n − 1 cells meets only zeros: σ = 30 cells on 20 cells (scipy's
    # kernel 120 taps each way, cut to 19) is scipy's own uncut blur, renormalised
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(5)
    raster = rng.uniform(size=(20, 20))
    rho = resample(raster, (0, 0), (20, 20), (20, 20), smooth=30.0)
    full = gaussian_filter(raster[::-1, :].T, sigma=30.0, mode="constant", cval=0.0)
    np.testing.assert_allclose(rho, full / full.sum(), rtol=1e-12)


def test_bad_smooth():
    assert _error(resample, np.ones((2, 2)), (0, 0), (1, 1), (2, 2), smooth=-1.0).field == "reference.smooth"


# -- holes ---------------------------------------------------------------------------------------
def _two_gaussians(n=100):
    xs = np.arange(n) + 0.5
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    g1 = libm.exp(-((X - 25) ** 2 + (Y - 70) ** 2) / (2 * 5.0 ** 2))
    g2 = 0.5 * libm.exp(-((X - 70) ** 2 + (Y - 30) ** 2) / (2 * 6.0 ** 2))
    rho = g1 + g2
    return rho / rho.sum()


def test_two_gaussians_give_two_holes_holding_the_share():
    rho = _two_gaussians()
    h = find_holes(rho, (0, 0), (100, 100), mass=0.6)
    assert len(h) == 2
    # ≥ the share; above it only by the ring of tied values at τ (the grid's 8-fold symmetry)
    assert 0.6 <= h.held <= 0.6 + 8 * rho.max() * math.exp(-1)
    np.testing.assert_allclose(h.holes[0].centre, [25, 70], atol=0.3)   # heavier first
    np.testing.assert_allclose(h.holes[1].centre, [70, 30], atol=0.3)
    assert h.holes[0].mass > h.holes[1].mass
    # independent recomputation of the masses from the masks
    for hole in h.holes:
        assert rho[hole.mask].sum() == pytest.approx(hole.mass)
        assert (rho[hole.mask] >= h.threshold * (1 - 1e-12)).all()
    assert not (h.holes[0].mask & h.holes[1].mask).any()
    assert set(np.unique(h.labels)) == {0, 1, 2}


def test_min_mass_drops_small_component_and_tau_falls_to_compensate():
    rho = _two_gaussians()
    rho[5, 5] = rho.max()                              # a one-cell spike, far too light to be a hole
    rho /= rho.sum()
    h = find_holes(rho, (0, 0), (100, 100), mass=0.6, min_mass=0.01)
    assert len(h) == 2 and h.dropped >= 1 and h.held >= 0.6
    assert not any(hole.mask[5, 5] for hole in h.holes)


def test_threshold_share_of_peak():
    rho = _two_gaussians()
    h = find_holes(rho, (0, 0), (100, 100), threshold=0.6)   # only the taller Gaussian (g2 peaks at 0.5)
    assert len(h) == 1
    np.testing.assert_allclose(h.holes[0].centre, [25, 70], atol=0.3)
    # oracle: the super-level set of a Gaussian at 0.6·peak is the disc r² ≤ 2σ² ln(1/0.6)
    r2 = 2 * 25.0 * math.log(1 / 0.6)
    assert h.holes[0].cells == pytest.approx(math.pi * r2, rel=0.05)


def test_connectivity_diagonal_ridge():
    rho = np.eye(20) + 1e-9
    assert len(find_holes(rho, (0, 0), (20, 20), threshold=0.5, connectivity=8, min_mass=0.0)) == 1
    assert len(find_holes(rho, (0, 0), (20, 20), threshold=0.5, connectivity=4, min_mass=0.0)) == 20


@pytest.mark.parametrize("kw,field", [
    (dict(mass=0.0), "holes.mass"), (dict(mass=1.5), "holes.mass"), (dict(mass="a"), "holes.mass"),
    (dict(threshold=0.0), "holes.threshold"), (dict(threshold=2.0), "holes.threshold"),
    (dict(min_mass=-0.1), "holes.min_mass"), (dict(min_mass=1.0), "holes.min_mass"),
    (dict(mass=0.5, threshold=0.5), "holes"), (dict(connectivity=6), "holes.connectivity"),
    (dict(threshold=1.0, min_mass=0.5), "holes.threshold"),     # the peak alone holds far less
])
def test_bad_hole_options(kw, field):
    assert _error(find_holes, _two_gaussians(), (0, 0), (100, 100), source="p.toml", **kw).field == field


def test_too_many_holes():
    rho = np.zeros((20, 20))
    rho[::2, ::2] = 1.0
    assert _error(find_holes, rho, (0, 0), (20, 20), mass=1.0, min_mass=0.0, max_holes=62).field == "holes"


# -- no-go polygons ------------------------------------------------------------------------------
SQUARE = [[2.0, 2.0], [5.0, 2.0], [5.0, 5.0], [2.0, 5.0]]


def test_square_rasterises_to_hand_count():
    zones = NoGo.from_points([SQUARE])
    mask = zones.cell_mask((0, 0), (10, 10), (10, 10))
    # centres 2.5, 3.5, 4.5 on each axis are inside: 3 × 3 cells
    expected = np.zeros((10, 10), dtype=bool)
    expected[2:5, 2:5] = True
    assert np.array_equal(mask, expected)
    # raster convention: row 0 = top edge
    r = zones.raster_mask(10, 10, (0, 0), (10, 10))
    assert np.array_equal(r, expected[:, ::-1].T)
    # a half-resolution grid: centres 1, 3, 5, 7, 9 → only (3, 3)
    assert np.argwhere(zones.cell_mask((0, 0), (10, 10), (5, 5))).tolist() == [[1, 1]]


def test_triangle_even_odd_matches_half_plane():
    zones = NoGo.from_points([[[0, 0], [10, 0], [0, 10]]])
    mask = zones.cell_mask((0, 0), (10, 10), (10, 10))
    ix, iy = np.meshgrid(np.arange(10) + 0.5, np.arange(10) + 0.5, indexing="ij")
    assert np.array_equal(mask, ix + iy < 10)


@pytest.mark.parametrize("points,needle", [
    ([[0, 0], [2, 2], [2, 0], [0, 2]], "not self-intersecting"),    # bow-tie
    ([[0, 0], [1, 0]], "at least 3"),
    ([[0, 0], [1, 0], [2, 0]], "folding back"),
    ([[0, 0], [1, 0], [1, 1e-20]], "area"),
    ([[0, 0], [1, 0], [1, 0], [0, 1]], "repeated"),
    ([[0, 0], [float("nan"), 0], [0, 1]], "non-finite"),
    ([[-1e300, -1e300], [1e300, -1e300], [1e300, -1e299]], "at most 1e+12"),   # its area overflowed
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], "[x, y]"),
    ("abc", "[x, y]"),
    ([[0, 0], [4, 0], [4, 4], [2, 0], [0, 4]], "not self-intersecting"),   # vertex touching an edge
])
def test_bad_polygons(points, needle):
    err = _error(NoGo.from_points, [SQUARE, SQUARE, points], source="p.toml")
    assert err.field == "nogo[3].points" and needle in err.message


def test_closing_vertex_is_dropped():
    assert validate_polygon(SQUARE + [SQUARE[0]]).shape == (4, 2)


def test_segment_hand_cases():
    z = NoGo.from_points([SQUARE])
    assert z.segment_blocked((0, 3), (7, 3))           # crosses
    assert z.segment_blocked((0, 3), (3, 3))           # ends inside
    assert z.segment_blocked((3, 3), (4, 4))           # wholly inside
    assert z.segment_blocked((0, 2), (7, 2))           # runs along an edge (closed zone)
    assert z.segment_blocked((0, 7), (7, 0))           # diagonal through (3.5, 3.5)
    assert z.segment_blocked((4, 1), (6, 3))           # touches the corner (5, 2) only
    assert not z.segment_blocked((5, 1), (6, 2))       # parallel to that, below the corner
    assert z.segment_blocked((4, 6), (6, 4))           # touches the corner (5, 5)
    assert not z.segment_blocked((0, 6), (7, 6))       # passes above
    assert not z.segment_blocked((0, 0), (1, 1))
    p0 = np.array([[0, 3], [0, 6], [4, 6], [3, 3]], float)
    p1 = np.array([[7, 3], [7, 6], [6, 4], [4, 4]], float)
    assert z.segments_blocked(p0, p1).tolist() == [True, False, True, True]


def test_clip_step_stops_just_outside():
    z = NoGo.from_points([SQUARE])
    q = z.clip_step((0.0, 3.0), (7.0, 3.0))
    assert 2.0 - 1e-4 < q[0] < 2.0 and q[1] == 3.0 and not z.segment_blocked((0.0, 3.0), q)
    assert np.array_equal(z.clip_step((0.0, 6.0), (7.0, 6.0)), [7.0, 6.0])


def test_raster_mask_cells():
    m = np.zeros((4, 4), dtype=bool)
    m[0, 0] = True                                     # top-left raster cell
    cells = cells_from_raster_mask(m, (0, 0), (4, 4), (2, 2), cover=0.25)
    assert cells.tolist() == [[False, True], [False, False]]
    assert not cells_from_raster_mask(m, (0, 0), (4, 4), (2, 2), cover=0.5).any()


def test_mask_density_zeroes_and_renormalises():
    rho = np.full((4, 4), 1 / 16)
    blocked = np.zeros((4, 4), dtype=bool)
    blocked[0] = True
    out = mask_density(rho, blocked, 1.0)
    assert out[0].sum() == 0 and out.sum() == pytest.approx(1.0)
    assert _error(mask_density, rho, np.ones((4, 4), bool), 1.0, source="p.toml").field == "nogo"


# -- shortest free paths ---------------------------------------------------------------------------
WALL = [[9.0, 0.0], [11.0, 0.0], [11.0, 15.0], [9.0, 15.0]]   # from the bottom edge up to y = 15


def _wall_space(coarsen=None):
    zones = NoGo.from_points([WALL])
    blocked = zones.cell_mask((0, 0), (20, 20), (20, 20))
    return zones, FreeSpace(blocked, (0, 0), (20, 20), zones, coarsen=coarsen)


def test_shortest_path_around_a_wall():
    zones, space = _wall_space()
    target = np.zeros((20, 20), dtype=bool)
    target[17, 2] = True                               # cell centre (17.5, 2.5)
    start = np.array([2.5, 2.5])
    path = space.path(start, target)
    # the geodesic: start → corner (9, 15) → corner (11, 15) → target
    geodesic = math.dist(start, (9, 15)) + 2.0 + math.dist((11, 15), (17.5, 2.5))
    assert geodesic <= path.length <= geodesic * 1.0824 + 2 * math.sqrt(2)   # 8-grid: ≤ 8.24 % + a cell
    assert np.array_equal(path.points[0], start) and np.array_equal(path.points[-1], [17.5, 2.5])
    seg = zones.segments_blocked(path.points[:-1], path.points[1:])
    assert not seg.any()
    steps = waypoints(path, 1.5, zones)
    prev = np.vstack([start, steps[:-1]])
    assert np.all(np.hypot(*(steps - prev).T) <= 1.5 + 1e-9)
    assert not zones.segments_blocked(prev, steps).any()
    assert np.allclose(steps[-1], [17.5, 2.5])
    pulled = float(np.hypot(*(steps - prev).T).sum())
    assert geodesic <= pulled + 1e-9 and pulled < path.length      # string pulling shortens
    assert len(steps) >= math.ceil(geodesic / 1.5)


def test_path_cached_and_coarsened():
    zones, space = _wall_space()
    target = np.zeros((20, 20), dtype=bool)
    target[17, 2] = True
    a = space.distances(target, key="h1")
    assert space.distances(target, key="h1") is a
    _, coarse = _wall_space(coarsen=2)
    p = coarse.path((2.5, 2.5), target)
    assert coarse.factor == 2 and np.allclose(p.points[-1], [17.5, 2.5])
    assert not zones.segments_blocked(p.points[:-1], p.points[1:]).any()


@pytest.mark.parametrize("coarsen", [None, 2])
def test_a_paths_walk_from_its_entry_cell_is_kept_and_the_paths_stay_those_of_a_fresh_space(coarsen):
    """Two points entering the graph at the same cell share the walk down the predecessors (kept once);
    each path is still exactly what a space that never walked it gives, and starts at its own point."""
    _, space = _wall_space(coarsen)
    target = np.zeros((20, 20), dtype=bool)
    target[17, 2] = True
    points = [(2.2, 2.7), (2.8, 2.3), (5.5, 12.5), (2.2, 2.7)]
    paths = [space.path(p, target, key="h") for p in points]
    assert len(space._tails) < len(points)              # a walk per entry cell, not per path
    for p, got in zip(points, paths):
        want = _wall_space(coarsen)[1].path(p, target, key="h")
        assert np.array_equal(got.points, want.points) and got.length == want.length
        assert np.array_equal(got.points[0], p)


def _pocket_space():
    """A free cell (5, 5) whose eight neighbours each hold a small square zone at their centre: the
    neighbours are blocked cells, yet the point sees past them to some cells two away."""
    squares = [[[5.4 + dx, 5.4 + dy], [5.6 + dx, 5.4 + dy], [5.6 + dx, 5.6 + dy], [5.4 + dx, 5.6 + dy]]
               for dx in (-1, 0, 1) for dy in (-1, 0, 1) if dx or dy]
    zones = NoGo.from_points(squares)
    return zones, FreeSpace(zones.cell_mask((0, 0), (20, 20), (20, 20)), (0, 0), (20, 20), zones)


@pytest.mark.parametrize("where, coarsen", [("wall", None), ("wall", 2), ("pocket", None)])
def test_a_paths_entry_cell_is_the_cheapest_visible_cell_near_the_point(where, coarsen):
    """The cell a path enters the graph at, against its definition by hand: of the cells within one cell
    of the point's (clamped to the grid) that reach the target and that the point sees, the least
    |point − centre| + graph distance, ties to the point's own cell, then to the first in x-major order;
    if there is none, the same within two cells; else no path."""
    zones, space = _wall_space(coarsen) if where == "wall" else _pocket_space()
    target = np.zeros((20, 20), dtype=bool)
    target[17, 2] = True
    dist, _ = space.distances(target, key="h")
    cx, cy = space.shape
    rng = np.random.default_rng(11)
    if where == "wall":   # anywhere, and close around the wall (the cells whose sight lines it cuts), some inside it
        points = np.vstack([rng.random((300, 2)) * 20.0,
                            np.column_stack([8.0 + 4.0 * rng.random(300), 17.0 * rng.random(300)])])
    else:                 # in the pocket's cell, off the squares
        points = 5.0 + rng.random((200, 2))

    def by_hand(p, r):
        ix, iy = (min(max(int(math.floor((p[k] - space.lower[k]) / space.cell[k])), 0), n - 1)
                  for k, n in ((0, cx), (1, cy)))
        best = None
        for x in range(max(ix - r, 0), min(ix + r, cx - 1) + 1):
            for y in range(max(iy - r, 0), min(iy + r, cy - 1) + 1):
                c = x * cy + y
                centre = np.minimum(space.lower + (np.array([x, y]) + 0.5) * space.cell, space.upper)
                if not np.isfinite(dist[c]) or zones.segment_blocked(p, centre):
                    continue
                cost = math.hypot(*(centre - p)) + float(dist[c])
                own = (x, y) == (ix, iy)
                if best is None or cost < best[0] or (cost == best[0] and own):
                    best = (cost, c)
        return None if best is None else best[1]

    kinds = {"near": 0, "far": 0, "none": 0}
    for p in points:
        want = by_hand(p, 1)
        if want is None:
            want = by_hand(p, 2)
            kinds["none" if want is None else "far"] += 1
        else:
            kinds["near"] += 1
        assert space._entry(p, dist) == want, p
    # each outcome exercised: the wall's points near it or inside it, the pocket's past its neighbours
    assert (kinds["near"] > 0 and kinds["none"] > 0) if where == "wall" else kinds["far"] > 100, kinds


def test_hole_masks_are_made_once_read_only_and_not_pickled(paper_problem):
    import pickle

    from ergoplan.density import Grid

    grid = Grid.from_problem(paper_problem)
    for hole in range(1, grid.n_holes + 1):
        mask = grid.hole_mask_2d(hole)
        bits = (grid.hole_mask >> np.uint64(hole - 1)) & np.uint64(1)   # the bit field, read directly
        assert np.array_equal(mask.ravel(), bits.astype(bool)) and mask.sum() == len(grid.hole_cell_indices(hole))
        assert grid.hole_mask_2d(hole) is mask and not mask.flags.writeable
    copy = pickle.loads(pickle.dumps(grid))
    assert "_hole_masks" not in copy.__dict__ and np.array_equal(copy.hole_mask_2d(2), grid.hole_mask_2d(2))


def test_path_inside_target_is_empty():
    _, space = _wall_space()
    target = np.zeros((20, 20), dtype=bool)
    target[2, 2] = True
    p = space.path((2.2, 2.7), target)
    assert p.length == 0.0 and len(waypoints(p, 1.0)) == 0


def test_raster_mask_free_space_no_corner_cutting():
    blocked = np.zeros((3, 3), dtype=bool)
    blocked[1, 0] = blocked[0, 1] = True               # two blocked squares meeting at a corner
    space = FreeSpace(blocked, (0, 0), (3, 3))
    target = np.zeros((3, 3), dtype=bool)
    target[0, 0] = True
    assert space.path((1.5, 1.5), target) is None      # (0,0) only reachable diagonally past the corner


def test_check_nogo_errors():
    zones = NoGo.from_points([[[0, 10], [20, 10], [20, 12], [0, 12]]])   # wall across the whole domain
    blocked = zones.cell_mask((0, 0), (20, 20), (20, 20))
    space = FreeSpace(blocked, (0, 0), (20, 20), zones)
    above = np.zeros((20, 20), dtype=bool)
    above[5, 15] = True
    covered = np.zeros((20, 20), dtype=bool)
    covered[5, 10:12] = True
    check_nogo(space, [above], [(5, 18)], zones)       # reachable from the start above the wall
    err = _error(check_nogo, space, [above], [(5, 2)], zones, source="p.toml")
    assert err.field == "nogo" and "cut off" in err.message
    err = _error(check_nogo, space, [covered], [(5, 2)], zones, source="p.toml")
    assert err.field == "nogo" and "every cell" in err.message
    err = _error(check_nogo, space, [above], [(5, 18), (5, 11)], zones, source="p.toml")
    assert err.field == "agents.start[2]"
    # a start below the wall with the hole above it: the hole is reached from start 1, not from start 2,
    # and start 2 reaches no hole at all
    err = _error(check_nogo, space, [above], [(5, 18), (5, 2)], zones, source="p.toml")
    assert err.field == "agents.start[2]" and "cut off from every hole" in err.message
    below = np.zeros((20, 20), dtype=bool)
    below[5, 3] = True
    err = _error(check_nogo, space, [above, below], [(5, 18)], zones, source="p.toml")
    assert err.field == "nogo" and "hole 2 cut off from every start" in err.message
    # each start cut off from one hole but not from all: accepted, and which it reaches is returned
    reach = check_nogo(space, [above, below], [(5, 18), (5, 2)], zones)
    np.testing.assert_array_equal(reach, [[True, False], [False, True]])


def _walk_by_numpy(pts, v_max, nogo):
    """The walk of ``waypoints`` written with numpy's 2-vectors and searchsorted (its formula before it
    was written in Python floats): the oracle of the next test."""
    seg = np.hypot(*np.diff(pts, axis=0).T)
    pts = pts[np.concatenate([[True], seg > 0])]
    seg = seg[seg > 0]
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(arc[-1])
    out, pos, s = [], pts[0], 0.0
    while s < total - 1e-12 * max(total, 1.0):
        s_next = min(s + v_max, total)
        k = min(int(np.searchsorted(arc, s_next, side="right")) - 1, len(seg) - 1)
        nxt = pts[k] + (s_next - arc[k]) / seg[k] * (pts[k + 1] - pts[k])
        corner = int(np.searchsorted(arc, s, side="right"))
        if arc[corner] < s_next - 1e-12 and nogo is not None and nogo.segments_blocked(pos[None], nxt[None])[0]:
            s_next, nxt = float(arc[corner]), pts[corner]
        out.append(nxt)
        pos, s = nxt, s_next
    return np.array(out).reshape(-1, 2)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 20), st.floats(0, 20)), min_size=2, max_size=8),
       st.floats(0.05, 4.0), st.booleans())
def test_the_walk_is_numpys_to_the_bit(points, v_max, walled):
    """``waypoints`` (pull off) walks the polyline in Python floats: every position is the numpy
    formula's to the last bit, with and without a zone whose corners make steps stop at vertices."""
    zones = _wall_space()[0] if walled else None
    pts = np.array(points, dtype=float)
    got = waypoints(pts, v_max, zones, pull=False)
    want = _walk_by_numpy(pts, v_max, zones)
    assert got.shape == want.shape and got.tobytes() == want.tobytes()


@settings(max_examples=200, deadline=None)
@given(st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6)),
       st.tuples(st.floats(-1e-5, 1e-5), st.floats(-1e-5, 1e-5)), st.booleans())
def test_a_points_closeness_is_numpys(a, d, scaled):
    """The free path's test for a start on its first centre is ``np.allclose``'s, near its tolerance too."""
    from ergoplan.maps.nogo import _close

    a = np.array(a)
    b = a + np.array(d) * (np.abs(a) if scaled else 1.0)
    assert _close(a, b) == bool(np.allclose(a, b))
    assert _close(np.array([np.inf, 0.0]), np.array([np.inf, 0.0])) == bool(np.allclose([np.inf, 0.0], [np.inf, 0.0]))
