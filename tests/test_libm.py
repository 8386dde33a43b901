"""Every CPU gives the same numbers: the run's transcendental functions are the C library's (ergoplan.libm),
never numpy's, whose SIMD code differs by CPU (Intel's SVML on AVX-512)."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from ergoplan import libm

from conftest import PROBLEMS, ROOT

CASES = [
    (libm.exp, math.exp, (-745.0, 30.0)),
    (libm.cos, math.cos, (-300.0, 300.0)),
    (libm.sin, math.sin, (-300.0, 300.0)),
    (libm.log, math.log, (1e-300, 1e6)),
]


@pytest.mark.parametrize("ours, theirs, span", CASES, ids=["exp", "cos", "sin", "log"])
def test_each_function_is_the_c_librarys_to_the_bit(ours, theirs, span, rng):
    """CPython's math module calls the C library: the oracle, value by value."""
    x = rng.uniform(*span, size=(200, 150))
    got = ours(x)
    assert got.shape == x.shape and got.dtype == np.float64
    want = np.array([theirs(v) for v in x.ravel()]).reshape(x.shape)
    assert np.array_equal(got.view(np.int64), want.view(np.int64))


def test_lgamma_is_the_log_gamma_function(rng):
    """The C library's lgamma (CPython's math.lgamma is its own: agreement within a few ulp, not to the bit);
    exact where Γ is an integer's factorial."""
    x = rng.uniform(0.01, 2000.0, size=(50, 40))
    np.testing.assert_allclose(libm.lgamma(x), [[math.lgamma(v) for v in row] for row in x], rtol=1e-14, atol=1e-14)
    assert libm.lgamma(np.array([1.0, 2.0]))[0] == 0.0 and libm.lgamma(2.0) == 0.0
    assert float(libm.lgamma(11.0)) == pytest.approx(math.log(3628800.0), rel=1e-15)


def test_power_is_the_c_librarys_pow_and_keeps_the_shape(rng):
    x = rng.uniform(1.0, 400.0, size=(7, 9)).T                  # not contiguous
    got = libm.power(x, -1.5)
    assert got.shape == (9, 7)
    assert np.array_equal(got, np.array([[math.pow(v, -1.5) for v in row] for row in x]))
    assert libm.exp(0.0).shape == () and float(libm.exp(0.0)) == 1.0
    assert np.isneginf(libm.log(0.0)) and np.isnan(libm.log(-1.0))


def _taps(sigma: float, radius: int) -> np.ndarray:
    """The normalised Gaussian taps by hand: math.exp (the C library's) at x = −radius..radius."""
    t = np.array([math.exp(-0.5 * x * x / (sigma * sigma)) for x in range(-radius, radius + 1)])
    return t / t.sum()


def test_gaussian_filter_of_a_point_is_the_outer_product_of_its_taps():
    """A unit point mass blurred (mode constant) is the outer product of the two axes' taps, to rounding; one
    axis of σ = 0 is left as it is; the radius defaults to int(4σ + 0.5) and can be set per axis."""
    point = np.zeros((41, 31))
    point[20, 15] = 1.0
    got = libm.gaussian_filter(point, (2.0, 1.5), mode="constant")
    want = np.zeros_like(point)
    want[12:29, 9:22] = np.outer(_taps(2.0, 8), _taps(1.5, 6))
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-300)
    one_axis = libm.gaussian_filter(point, (2.0, 0.0), mode="constant")
    np.testing.assert_allclose(one_axis[12:29, 15], _taps(2.0, 8), rtol=1e-14)
    assert one_axis.sum() == pytest.approx(1.0) and np.count_nonzero(one_axis) == 17
    cut = libm.gaussian_filter(point, 2.0, mode="constant", radius=(3, 2))
    assert np.count_nonzero(cut) == 7 * 5
    np.testing.assert_allclose(cut[17:24, 13:18], np.outer(_taps(2.0, 3), _taps(2.0, 2)), rtol=1e-14)
    unchanged = libm.gaussian_filter(point, 0.0)
    assert np.array_equal(unchanged, point) and unchanged is not point


@pytest.mark.parametrize("sigma, kw", [((2.0, 1.5), {"mode": "constant"}), (0.7, {"radius": 3}),
                                       ((3.3, 0.0), {"truncate": 2.5, "mode": "constant"}),
                                       ((1.0, 2.0, 0.5), {"mode": "reflect"}), (1.2, {"mode": "nearest", "cval": 0.3})],
                         ids=["2d", "radius-reflect", "one-axis", "3d-reflect", "nearest"])
def test_gaussian_filter_is_scipys_with_the_c_librarys_exp(sigma, kw, rng, monkeypatch):
    """The same arithmetic as scipy.ndimage.gaussian_filter once scipy's own exp is the C library's: to the
    bit (on an AVX-512 CPU scipy's exp, numpy's, differs from it in the last bits)."""
    import scipy.ndimage as ndi
    from scipy.ndimage import _filters

    x = rng.random((30, 24) if np.ndim(sigma) < 1 or len(sigma) == 2 else (12, 10, 8))
    ours = libm.gaussian_filter(x, sigma, **kw)
    monkeypatch.setattr(_filters.np, "exp", libm.exp)
    theirs = ndi.gaussian_filter(x, sigma, **kw)
    assert ours.dtype == np.float64 and np.array_equal(ours.view(np.int64), theirs.view(np.int64))


#: runs with numpy's exp, cos, sin, log and power nudged one ulp up at 30 % of their float64 values
NUDGED = """
import hashlib, json, sys
import numpy as np

class Nudged:
    def __init__(self, f):
        self._f = f
    def __getattr__(self, name):
        return getattr(self._f, name)
    def __call__(self, *a, **k):
        y = self._f(*a, **k)
        if isinstance(y, np.ndarray) and y.dtype == np.float64:
            up = np.random.default_rng(y.size).random(y.shape) < 0.3
            y = np.where(up, np.nextafter(y, np.inf), y)
        return y

if sys.argv[1] == "nudged":
    for name in ("exp", "cos", "sin", "log", "power"):
        setattr(np, name, Nudged(getattr(np, name)))
from ergoplan import load_problem, simulate
from ergoplan.density import Grid
from ergoplan.compare import start_region
from ergoplan.ensemble import draw_start_sets
from ergoplan.motion.mpc.cost import LocalModels
from ergoplan.motion.smc import CosineBasis
from ergoplan.schedule.plan import fill_efficiency_prior
problem = load_problem(sys.argv[2])
steps = int(sys.argv[3])
grid = Grid.from_problem(problem)
models = LocalModels(grid, np.asarray(problem.agents.mass_cov))
basis = CosineBasis(grid.lower, grid.upper, 12)
points = np.random.default_rng(0).uniform(grid.lower, grid.upper, (50, 2))
arrays = [grid.rho_star, models.kernel_c, models.kernel_w, basis.weights, basis.values(points),
          basis.weighted_gradient(basis.weights, points), draw_start_sets(start_region(problem), 3, 4, 0, kind="jitter", radius=5.0),
          fill_efficiency_prior(grid, problem.agents.mass_cov)]
out = {"arrays": hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes() for a in arrays)).hexdigest()}
# short runs: a value read from numpy's functions shows in every one of them (ergoplan.libm's exp and cos swapped
# for numpy's moved all five; the arrays' hash too)
for key, kw in [("greedy", {"steps": steps}), ("split", {"split": True, "steps": steps}),
                ("smc", {"motion": "smc", "steps": steps}),
                ("planned", {"schedule": "planned", "steps": 2 * steps // 5}),
                ("mpc", {"motion": "mpc", "steps": steps // 20})]:
    out[key] = float(simulate(problem, progress=False, **kw).V.sum())
print(json.dumps(out))
"""


@pytest.mark.early
@pytest.mark.parametrize("name, steps", [("paper_4holes.toml", 2000), ("sar_map.toml", 600)], ids=["paper", "sar_map"])
def test_a_runs_numbers_do_not_read_numpys_transcendental_functions(name, steps):
    """Another CPU's numpy rounds exp & co. differently in the last bit; the runs are chaotic in such bits
    (one ulp in ρ*'s exp moves the paper greedy V_integral by 2.4 %). With numpy's functions nudged by an
    ulp, a greedy, planned, split, SMC and MPC run must give the same V_integral to the last digit. With
    ρ* from numpy's exp (or the SMC's basis from its cos) the nudged runs differ; on ``sar_map`` (its map
    smoothed, ``reference.smooth``) with scipy's gaussian_filter, whose taps are numpy's exp, they did too
    (greedy K = 10,000 gave 8,076.3 instead of 7,854.6 on an AVX-512 CPU)."""
    path = PROBLEMS / name
    values = {}
    for mode in ("plain", "nudged"):
        done = subprocess.run([sys.executable, "-c", NUDGED, mode, str(path), str(steps)], capture_output=True,
                              text=True, cwd=ROOT, timeout=300)
        assert done.returncode == 0, done.stderr
        values[mode] = json.loads(done.stdout.strip().splitlines()[-1])
    assert values["nudged"] == values["plain"]
