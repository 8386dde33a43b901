"""A priority raster → ρ* on the project's grid.

Image convention, for every format: ``values[r, c]`` with row 0 the TOP edge of the map (largest y) and
column 0 the LEFT edge (smallest x). The grid is indexed ``[ix, iy]`` with x along axis 0, so a raster
becomes a grid-shaped array by ``values[::-1, :].T``.

Units: a raster value is a priority density (any positive unit); a raster cell holds value × its area
of mass. ``resample`` moves that mass onto the grid's cells by exact area overlap and returns ρ* in
mass / grid unit², normalised so that Σ ρ*·dA = 1 (DESIGN.md's discretisation).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:   # annotations only: scipy.sparse is imported where a map is resampled
    from scipy import sparse

from ..errors import ProblemError

#: Largest raster read (cells); 2-D float64 at this size is 512 MB.
MAX_RASTER_CELLS = 64_000_000
#: Largest raster file read (bytes), checked before decoding.
MAX_RASTER_BYTES = 1 << 30
#: Aspect-ratio tolerance between a raster (without geo-reference) and the domain box: relative.
ASPECT_TOLERANCE = 0.01

FORMATS = (".npy", ".csv", ".png", ".tif", ".tiff")


@dataclass(frozen=True, eq=False)
class Raster:
    """A validated priority raster.

    ``values``: (rows, cols) float64, finite, ≥ 0, not all zero; row 0 = top edge (largest y).
    ``extent``: (xmin, ymin, xmax, ymax) world units of the raster's outer cell edges when the file is
    geo-referenced (GeoTIFF read with rasterio), else ``None``: the raster is then stretched over the
    domain box, whose aspect ratio it must match.
    """

    values: np.ndarray
    extent: tuple[float, float, float, float] | None = None
    source: str = ""

    @property
    def shape(self) -> tuple[int, int]:
        return self.values.shape


# ---------------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------------
def read_raster(path, *, source: str | None = None, field: str = "reference.file",
                max_cells: int = MAX_RASTER_CELLS, max_bytes: int = MAX_RASTER_BYTES, mask: bool = False) -> Raster:
    """Read ``path`` (.npy | .csv | .png | .tif | .tiff) into a validated :class:`Raster`.

    ``source`` names the problem file in errors (default: the raster path). Every failure is a
    :class:`ProblemError` on ``field``.
    """
    path = Path(path)
    source = str(path) if source is None else str(source)
    suffix = path.suffix.lower()

    def fail(message: str) -> ProblemError:
        return ProblemError(source, field, message)

    if suffix not in FORMATS:
        raise fail(f"found {path.name!r}, expected a raster ending in {' | '.join(FORMATS)}")
    if not path.is_file():
        if path.exists():   # a FIFO would block the read, a device never end it
            from ..io import file_kind
            raise fail(f"found {str(path)!r}, {file_kind(path.stat().st_mode)}, expected a {suffix} raster "
                       f"(a regular file)")
        raise fail(f"found no file {str(path)!r}, expected a readable {suffix} raster")
    st = path.stat()
    size = st.st_size
    from ..io import note_input
    note_input(st, f"raster map {path.name}")
    if size > max_bytes:
        raise fail(f"found {path.name!r} of {size / 2**20:.0f} MiB, expected at most {max_bytes / 2**20:.0f} MiB")

    extent = None
    try:
        with warnings.catch_warnings():   # a decoder's warnings (empty CSV, corrupt EXIF): its error, or ours, says it
            warnings.simplefilter("ignore")
            if suffix == ".npy":
                values = _read_npy(path, fail, max_cells)
            elif suffix == ".csv":
                values = _read_csv(path, fail, max_cells)
            elif suffix in (".tif", ".tiff") and _rasterio() is not None:
                values, extent = _read_geotiff(path, fail, max_cells)
            else:
                values = _read_image(path, fail, max_cells)
    except ProblemError:
        raise
    except Exception as exc:  # any decoder failure is an unreadable file, said on one line
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise fail(f"could not read {path.name!r} ({reason[:120]}), expected a {suffix} raster") from None
    return Raster(validate_values(values, source, field, name=path.name, mask=mask), extent, source)


def _read_npy(path: Path, fail, max_cells: int) -> np.ndarray:
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except ValueError as exc:   # numpy's word for any file that is not an .npy array: "pickled data"
        if "pickle" not in str(exc):
            raise
        raise fail(f"could not read {path.name!r} (not a numeric .npy array: an object array, a pickle, "
                   f"or another format renamed), expected a .npy raster") from None
    _check_shape(arr.shape, fail, max_cells, path.name)
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
            or arr.dtype == bool):
        raise fail(f"found {path.name!r} of dtype {arr.dtype}, expected a 2-D float array")
    return np.array(arr, dtype=float)


def _read_csv(path: Path, fail, max_cells: int) -> np.ndarray:
    arr = np.loadtxt(path, delimiter=",", dtype=float, ndmin=2)
    _check_shape(arr.shape, fail, max_cells, path.name)
    return arr


def _read_image(path: Path, fail, max_cells: int) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:                    # lazy: the header only
        cols, rows = im.size
        _check_shape((rows, cols), fail, max_cells, path.name)
        if im.mode == "P":
            im = im.convert("RGBA")                  # a palette may carry transparency
        return image_values(np.asarray(im), im.mode)


def image_values(pixels: np.ndarray, mode: str) -> np.ndarray:
    """Pixel array of a Pillow image → (rows, cols) float intensity.

    Greyscale is taken as is, RGB as luminance 0.299 R + 0.587 G + 0.114 B (ITU-R 601, Pillow's own
    "L"), and alpha multiplies the value (a transparent pixel — a GIS export's no-data — has zero
    priority). Integer pixels are scaled to [0, 1] by their type's maximum (8-bit: 255, 16-bit: 65535);
    float pixels ("F", a float TIFF) are taken as they are.
    """
    px = np.asarray(pixels)
    if px.dtype == bool:
        px = px.astype(np.uint8)
    scale = float(np.iinfo(px.dtype).max) if np.issubdtype(px.dtype, np.integer) else 1.0
    if mode.startswith("I;16"):
        scale = 65535.0
    elif mode == "I":                               # 32-bit integer images: scale by the data's own range
        scale = max(float(px.max(initial=0)), 1.0)
    elif mode == "1":
        scale = 1.0
    px = px.astype(float) / scale
    if px.ndim == 2:
        return px
    if px.ndim != 3 or px.shape[2] not in (2, 3, 4):
        raise ValueError(f"image mode {mode} with pixel shape {px.shape}")
    if px.shape[2] == 2:                            # LA
        grey, alpha = px[..., 0], px[..., 1]
    else:
        grey = px[..., 0] * 0.299 + px[..., 1] * 0.587 + px[..., 2] * 0.114
        alpha = px[..., 3] if px.shape[2] == 4 else None
    return grey if alpha is None else grey * alpha


def _rasterio():
    try:
        import rasterio
    except Exception:                                # optional extra: absent, or broken GDAL
        return None
    return rasterio


def _read_geotiff(path: Path, fail, max_cells: int):
    """Band 1 of a GeoTIFF with rasterio; no-data cells become 0; extent from the bounds (None if the
    file carries no geo-reference)."""
    import warnings

    rasterio = _rasterio()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")              # NotGeoreferencedWarning for plain TIFFs
        with rasterio.open(path) as src:
            _check_shape((src.height, src.width), fail, max_cells, path.name)
            band = src.read(1, masked=True)
            values = np.ma.filled(band.astype(float), 0.0)
            if src.dtypes[0].startswith(("uint", "int")) and src.nodata is None and values.max(initial=0) > 1:
                values /= float(np.iinfo(np.dtype(src.dtypes[0])).max)
            transform = src.transform
            georef = src.crs is not None or not transform.is_identity
            if not georef:
                return values, None
            if abs(transform.b) > 0 or abs(transform.d) > 0:
                raise fail(f"found a rotated geo-transform in {path.name!r}, expected a north-up GeoTIFF")
            if transform.e > 0:                      # south-up: row 0 is the bottom edge
                values = values[::-1]
            if transform.a < 0:
                values = values[:, ::-1]
            b = src.bounds
            extent = (min(b.left, b.right), min(b.bottom, b.top), max(b.left, b.right), max(b.bottom, b.top))
    return values, tuple(float(v) for v in extent)


def _check_shape(shape, fail, max_cells: int, name: str) -> None:
    if len(shape) != 2:
        raise fail(f"found {name!r} with shape {tuple(shape)}, expected a 2-D raster (rows, cols)")
    if min(shape) < 1:
        raise fail(f"found {name!r} with shape {tuple(shape)}, expected at least one row and one column")
    cells = int(shape[0]) * int(shape[1])
    if cells > max_cells:
        raise fail(f"found {name!r} of {shape[0]}x{shape[1]} = {cells} cells, expected at most {max_cells}")


def validate_values(values, source: str, field: str = "reference.file", name: str = "the raster", *,
                    mask: bool = False) -> np.ndarray:
    """Check a raster array: 2-D, finite, ≥ 0, not all zero, and (a priority map, not a no-go ``mask``,
    whose values only say > 0) a finite sum. Returns it as float64 (read-only)."""
    arr = np.asarray(values, dtype=float)

    def fail(message: str) -> ProblemError:
        return ProblemError(source, field, message)

    if arr.ndim != 2:
        raise fail(f"found {name} with shape {arr.shape}, expected a 2-D raster (rows, cols)")
    if arr.size == 0:
        raise fail(f"found {name} with shape {arr.shape}, expected at least one row and one column")
    bad = ~np.isfinite(arr)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise fail(f"found {int(bad.sum())} NaN/inf values in {name} (first at row {r}, column {c}), "
                   f"expected finite values")
    neg = arr < 0
    if neg.any():
        r, c = np.argwhere(neg)[0]
        raise fail(f"found {int(neg.sum())} negative values in {name} (min {arr.min():.6g} ; first at row {r}, "
                   f"column {c}), expected values >= 0")
    if not arr.any():
        raise fail(f"found {name} all zero, expected some cells > 0 "
                   f"({'the no-go cells' if mask else 'the priority map'})")
    with np.errstate(over="ignore"):
        total = float(arr.sum())
    if not mask and not math.isfinite(total):
        raise fail(f"found values in {name} whose sum overflows float64 (max {arr.max():.6g}), expected a map "
                   f"with a finite total (only its shape matters: divide it by its maximum)")
    arr = np.array(arr, dtype=float, copy=True) if arr is values else arr
    arr.setflags(write=False)
    return arr


def check_aspect(shape: tuple[int, int], lower, upper, source: str, field: str = "reference.file",
                 tolerance: float = ASPECT_TOLERANCE) -> None:
    """A raster stretched over the domain box must have the box's aspect ratio: within ``tolerance``
    (relative) or within one raster cell along either axis."""
    rows, cols = shape
    width, height = float(upper[0]) - float(lower[0]), float(upper[1]) - float(lower[1])
    box, raster = width / height, cols / rows
    if abs(raster - box) <= tolerance * box:
        return
    if abs(cols - rows * box) <= 1.0 or abs(rows - cols / box) <= 1.0:
        return
    raise ProblemError(source, field,
                       f"found a raster of {rows} rows x {cols} columns (aspect width/height {raster:.4g}), "
                       f"expected the domain's aspect {width:g}/{height:g} = {box:.4g} (within 1 % or one cell)")


# ---------------------------------------------------------------------------------------------
# conservative resampling
# ---------------------------------------------------------------------------------------------
def overlap_matrix(src_edges, dst_edges) -> sparse.csr_matrix:
    """(n_dst, n_src) sparse W with W[j, i] = |src cell i ∩ dst cell j| / |src cell i|.

    Column i says where source cell i's mass goes; a column sums to 1 when the source cell lies inside
    the destination's span (to rounding: one ulp per entry, so mass is preserved to ~1e-15 relative).
    Edges must be increasing.
    """
    from scipy import sparse                # here: ~0.1 s to import, and a mixture problem never resamples
    s = np.asarray(src_edges, dtype=float)
    d = np.asarray(dst_edges, dtype=float)
    cuts = np.union1d(s, d)
    cuts = cuts[(cuts >= max(s[0], d[0])) & (cuts <= min(s[-1], d[-1]))]
    if cuts.size < 2:
        return sparse.csr_matrix((d.size - 1, s.size - 1))
    mid = 0.5 * (cuts[:-1] + cuts[1:])
    length = np.diff(cuts)
    i = np.searchsorted(s, mid, side="right") - 1
    j = np.searchsorted(d, mid, side="right") - 1
    w = length / np.diff(s)[i]
    return sparse.csr_matrix((w, (j, i)), shape=(d.size - 1, s.size - 1))


def uniform_overlap(n_src: int, n_dst: int) -> sparse.csr_matrix:
    """:func:`overlap_matrix` for two uniform partitions of the same interval, in integer units of
    1/(n_src·n_dst): every overlap is an exact integer, so the only rounding is the final division."""
    from scipy import sparse
    s = np.arange(n_src + 1, dtype=np.int64) * n_dst
    d = np.arange(n_dst + 1, dtype=np.int64) * n_src
    cuts = np.union1d(s, d)
    mid2 = cuts[:-1] + cuts[1:]                      # twice the midpoints: still integers
    i = np.searchsorted(2 * s, mid2, side="right") - 1
    j = np.searchsorted(2 * d, mid2, side="right") - 1
    w = np.diff(cuts) / float(n_dst)
    return sparse.csr_matrix((w, (j, i)), shape=(n_dst, n_src))


def rebin_mass(mass_xy: np.ndarray, wx: sparse.spmatrix, wy: sparse.spmatrix) -> np.ndarray:
    """Wx @ M @ Wy.T for a (sx, sy) mass array → (nx, ny), without densifying W."""
    tmp = wx @ mass_xy                               # (nx, sy)
    return np.ascontiguousarray((wy @ tmp.T).T)      # (nx, ny)


def resample(raster, lower, upper, shape, *, smooth: float = 0.0, extent=None,
             source: str = "", field: str = "reference.file", check: bool = True) -> np.ndarray:
    """ρ* on the cell-centred grid of ``shape`` = (nx, ny) cells tiling [lower, upper], from a raster.

    ``raster``: a :class:`Raster` or a (rows, cols) array (row 0 = top edge). Each raster cell's mass
    (value × cell area) is spread over the grid cells it overlaps, in proportion to the overlap area
    (exact rebinning, separable in x and y; up- and down-sampling alike), so the total mass inside the
    domain is preserved. The raster covers ``extent`` = (xmin, ymin, xmax, ymax) world units (default:
    the Raster's own extent, else the domain box, whose aspect ratio it must then match); mass outside
    the domain box is dropped and grid cells outside the raster get none.

    ``smooth``: Gaussian σ in world units (0 = none), applied on the grid (scipy.ndimage.gaussian_filter's
    arithmetic with the C library's exp, ``libm.gaussian_filter``; mode="constant": mass blurred across the
    domain edge is lost, which the renormalisation restores).

    Returns (nx, ny) float64 ρ* with Σ ρ*·dA = 1, dA = the grid cell's area.
    """
    from .. import libm   # here: it loads numba, which a refused command never needs

    if isinstance(raster, Raster):
        values, extent = raster.values, (raster.extent if extent is None else extent)
        source = source or raster.source
    else:
        values = validate_values(raster, source, field) if check else np.asarray(raster, dtype=float)
    nx, ny = int(shape[0]), int(shape[1])
    lo = np.asarray(lower, dtype=float)
    hi = np.asarray(upper, dtype=float)
    rows, cols = values.shape
    grid_xy = values[::-1, :].T                      # [ix, iy]: column → x, reversed row → y

    if extent is None:
        if check:
            check_aspect(values.shape, lo, hi, source, field)
        wx, wy = uniform_overlap(cols, nx), uniform_overlap(rows, ny)
        mass = rebin_mass(grid_xy, wx, wy)          # raster cells of equal area: mass ∝ value
    else:
        x0, y0, x1, y1 = (float(v) for v in extent)
        if not (x1 > x0 and y1 > y0):
            raise ProblemError(source, field, f"found a raster extent {extent}, expected xmin < xmax, ymin < ymax")
        if x1 <= lo[0] or x0 >= hi[0] or y1 <= lo[1] or y0 >= hi[1]:
            raise ProblemError(source, field,
                               f"found a raster covering x {x0:g}..{x1:g}, y {y0:g}..{y1:g}, expected it to "
                               f"overlap the domain x {lo[0]:g}..{hi[0]:g}, y {lo[1]:g}..{hi[1]:g}")
        wx = overlap_matrix(np.linspace(x0, x1, cols + 1), np.linspace(lo[0], hi[0], nx + 1))
        wy = overlap_matrix(np.linspace(y0, y1, rows + 1), np.linspace(lo[1], hi[1], ny + 1))
        mass = rebin_mass(grid_xy, wx, wy)

    if smooth:
        if not (math.isfinite(smooth) and smooth > 0):
            raise ProblemError(source, "reference.smooth", f"found {smooth!r}, expected a number >= 0 (world units)")
        sigma = (float(smooth * nx / (hi[0] - lo[0])), float(smooth * ny / (hi[1] - lo[1])))   # cells per axis
        # scipy's kernel reaches 4σ; with mode "constant" its taps beyond n − 1 cells meet only zeros, so a
        # wider blur is cut there (the renormalisation below absorbs its kernel's own normalisation)
        radius = [min(int(4.0 * s + 0.5), n - 1) for s, n in zip(sigma, (nx, ny))]
        # scipy's filter with the C library's exp in its taps, the same on every CPU
        mass = libm.gaussian_filter(mass, sigma, mode="constant", cval=0.0, radius=radius)
        np.maximum(mass, 0.0, out=mass)
    total = float(mass.sum())
    if not total > 0:
        raise ProblemError(source, field, "found no raster mass inside the domain, expected some cells > 0 there")
    cell_area = (hi[0] - lo[0]) / nx * (hi[1] - lo[1]) / ny
    mass /= total * cell_area
    return mass
