"""Shared fixtures: a tiny problem, an independent (slow, plain numpy) recomputation of the
discretisation of DESIGN.md, and the Agg backend."""
from __future__ import annotations

import contextlib
import fcntl
import functools
import math
import os
import re
import signal
import threading
from pathlib import Path

import matplotlib
import numpy as np
import pytest
from numba.core.caching import IndexDataCacheFile

from ergoplan.io import HELD   # the signals a command takes as its interrupt

matplotlib.use("Agg")
os.environ.setdefault("MPLBACKEND", "Agg")

# A suite started as a background job of a non-interactive shell (`make test &`) inherits SIGINT ignored, one
# started under `nohup` SIGHUP, and ergoplan rightly leaves an ignored signal alone: the probes that send
# these signals would then test nothing and fail. The suite takes them as a terminal gives them; the command
# that starts ignoring SIGHUP has its own test (test_a_command_started_under_nohup_ignores_the_hangup).
for _held in HELD:
    if signal.getsignal(_held) is signal.SIG_IGN:
        signal.signal(_held, signal.default_int_handler if _held == signal.SIGINT else signal.SIG_DFL)

ROOT = Path(__file__).resolve().parent.parent
PROBLEMS = ROOT / "problems"
#: The suite's lock on numba's on-disk cache (a file under the ignored ``__pycache__/``): its workers compile
#: in turn (``locked_cache_writes``, ``compiled_kernels``).
CACHE_LOCK = ROOT / "ergoplan" / "__pycache__" / "suite-numba-cache.lock"


_HELD = threading.local()   # how deep this thread is in cache_lock: an flock taken twice by one thread waits for ever


@contextlib.contextmanager
def cache_lock():
    """Hold the suite's cache lock (an exclusive ``flock``, per open file: threads and processes alike),
    re-entrant within a thread."""
    depth = getattr(_HELD, "depth", 0)
    if depth:
        _HELD.depth = depth + 1
        try:
            yield
        finally:
            _HELD.depth = depth
        return
    CACHE_LOCK.parent.mkdir(parents=True, exist_ok=True)
    with open(CACHE_LOCK, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        _HELD.depth = 1
        try:
            yield
        finally:
            _HELD.depth = 0
            fcntl.flock(f, fcntl.LOCK_UN)


def locked_cache_writes(save):
    """numba's ``IndexDataCacheFile.save`` under the suite's lock. The warm-up compiles what runs use; a
    test that calls a kernel with other argument types (read-only arrays, literal arguments) compiles it
    then, in its worker. numba's save reads the kernel's index, picks the first free data-file name, writes
    the index, then the data, with no lock: two workers adding two signatures of one kernel at once can
    both take the same name, and the index can then name one signature's machine code for the other's
    types. Under the lock each save reads the index the last one wrote (``tests/test_cache_lock.py``)."""
    if getattr(save, "suite_locked", False):   # this file imported again (``from conftest import …``)
        return save

    @functools.wraps(save)
    def save_locked(self, key, data):
        with cache_lock():
            return save(self, key, data)
    save_locked.suite_locked = True
    return save_locked


IndexDataCacheFile.save = locked_cache_writes(IndexDataCacheFile.save)


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """Compile (or load) numba's kernels once before any test runs, as ``make install`` does
    (``python -m ergoplan.warm``, which covers a report's kernels too: ``tests/test_warm.py``): on a fresh
    clone the first compile takes ~30 s, during which a process cannot take the Ctrl-C / SIGTERM the signal
    tests send it, and their time limits would measure numba, not ergoplan. ``--if-needed``: nothing when a
    warm-up of these kernel sources completed already (``make install``'s), else the whole warm-up — in one
    worker at a time (the cache lock), so that the others then find it done instead of compiling beside it."""
    import subprocess
    import sys

    with cache_lock():
        subprocess.run([sys.executable, "-m", "ergoplan.warm", "--problems", str(PROBLEMS), "--if-needed"],
                       check=True, capture_output=True, timeout=600)

TINY_TOML = """
name = "tiny"
[domain]
lower = [0.0, 0.0]
upper = [60.0, 40.0]
resolution = 1.0
[[components]]
weight = 0.6
mean = [15.0, 20.0]
cov = [[9.0, 2.0], [2.0, 6.0]]
[[components]]
weight = 0.4
mean = [45.0, 15.0]
cov = [[6.0, 0.0], [0.0, 8.0]]
[agents]
start = [[30.0, 35.0], [5.0, 5.0], [55.0, 35.0]]
v_max = 3.0
mass_cov = [[1.5, 0.0], [0.0, 1.5]]
[run]
steps = 400
"""


#: A tiny problem with three holes and the eight starts Fig. 4's teams need (the report's tests).
REPORT_TOML = """
name = "tiny-report"
[domain]
lower = [0.0, 0.0]
upper = [60.0, 60.0]
resolution = 1.0
[[components]]
weight = 0.5
mean = [15.0, 45.0]
cov = [[6.0, 0.0], [0.0, 4.0]]
[[components]]
weight = 0.2
mean = [18.0, 15.0]
cov = [[4.0, 0.0], [0.0, 5.0]]
[[components]]
weight = 0.3
mean = [45.0, 22.0]
cov = [[5.0, 0.0], [0.0, 5.0]]
[agents]
start = [[30.0, 30.0], [38.0, 45.0], [45.0, 38.0], [8.0, 30.0], [30.0, 8.0], [52.0, 52.0], [4.0, 56.0], [56.0, 4.0]]
v_max = 3.0
mass_cov = [[1.5, 0.0], [0.0, 1.5]]
team = 3
[run]
steps = 300
"""

#: A tiny problem with few SMC modes (the sweep's tests).
SWEEP_TOML = """
name = "tiny-sweep"
[domain]
lower = [0.0, 0.0]
upper = [60.0, 60.0]
resolution = 1.0
[[components]]
weight = 0.6
mean = [18.0, 40.0]
cov = [[9.0, 0.0], [0.0, 6.0]]
[[components]]
weight = 0.4
mean = [42.0, 18.0]
cov = [[6.0, 1.0], [1.0, 8.0]]
[agents]
start = [[30.0, 30.0], [10.0, 10.0], [50.0, 50.0]]
v_max = 2.0
mass_cov = [[1.5, 0.0], [0.0, 1.5]]
[smc]
modes = 8
[run]
steps = 500
"""

#: One hole, two agents, a short MPC horizon (the MPC's tests).
ONE_HOLE_TOML = """
name = "one-hole"
[domain]
lower = [0.0, 0.0]
upper = [50.0, 50.0]
resolution = 1.0
[[components]]
weight = 1.0
mean = [25.0, 25.0]
cov = [[16.0, 0.0], [0.0, 12.0]]
[agents]
start = [[25.0, 25.0], [20.0, 28.0]]
v_max = 4.0
mass_cov = [[1.5, 0.0], [0.0, 1.5]]
[mpc]
horizon = 4
"""

#: Every small problem of the tests, by name, for ``small_problem_text``.
SMALL_PROBLEMS = {"tiny": TINY_TOML, "report": REPORT_TOML, "sweep": SWEEP_TOML, "one-hole": ONE_HOLE_TOML}


@pytest.fixture
def tiny_toml() -> str:
    return TINY_TOML


@pytest.fixture
def tiny_problem():
    from ergoplan.problem import parse_problem
    return parse_problem(TINY_TOML, "tiny.toml")


@pytest.fixture
def paper_problem():
    from ergoplan.problem import load_problem
    return load_problem(PROBLEMS / "paper_4holes.toml")


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)


# ---------------------------------------------------------------------------------------------
# the oracle: DESIGN.md's discretisation written again, plainly, from the text
# ---------------------------------------------------------------------------------------------
class Oracle:
    """Cell centres, ρ* and the deposit f recomputed without any of ergoplan's code."""

    def __init__(self, problem):
        d = problem.domain
        self.res = d.resolution
        self.dA = d.resolution ** 2
        self.nx = int(round((d.upper[0] - d.lower[0]) / d.resolution))
        self.ny = int(round((d.upper[1] - d.lower[1]) / d.resolution))
        self.lower = np.array(d.lower)
        self.xs = d.lower[0] + (np.arange(self.nx) + 0.5) * d.resolution
        self.ys = d.lower[1] + (np.arange(self.ny) + 0.5) * d.resolution
        X, Y = np.meshgrid(self.xs, self.ys, indexing="ij")
        rho = np.zeros((self.nx, self.ny))
        for c in problem.components:
            rho += c.weight * self._gauss(X, Y, np.array(c.mean), np.array(c.cov))
        self.rho_star = rho / (rho.sum() * self.dA)
        self.X, self.Y = X, Y
        self.mass_cov = np.array(problem.agents.mass_cov)
        self.half = [math.ceil(4 * math.sqrt(self.mass_cov[a, a]) / self.res + 0.5) for a in (0, 1)]
        self.hole_masks = []
        for c in problem.components:
            inv = np.linalg.inv(np.array(c.cov))
            dx, dy = X - c.mean[0], Y - c.mean[1]
            q = inv[0, 0] * dx * dx + 2 * inv[0, 1] * dx * dy + inv[1, 1] * dy * dy
            self.hole_masks.append(q <= problem.holes.radius ** 2)

    @staticmethod
    def _gauss(X, Y, mu, cov):
        inv = np.linalg.inv(cov)
        dx, dy = X - mu[0], Y - mu[1]
        q = inv[0, 0] * dx * dx + 2 * inv[0, 1] * dx * dy + inv[1, 1] * dy * dy
        return np.exp(-0.5 * q) / (2 * math.pi * math.sqrt(np.linalg.det(cov)))

    def deposit(self, p) -> np.ndarray:
        """f for an agent at p: N(p, Σ^R) on the window cells, unit mass on the grid."""
        cx = min(max(int(math.floor((p[0] - self.lower[0]) / self.res)), 0), self.nx - 1)
        cy = min(max(int(math.floor((p[1] - self.lower[1]) / self.res)), 0), self.ny - 1)
        f = np.zeros((self.nx, self.ny))
        ix = slice(max(cx - self.half[0], 0), min(cx + self.half[0], self.nx - 1) + 1)
        iy = slice(max(cy - self.half[1], 0), min(cy + self.half[1], self.ny - 1) + 1)
        f[ix, iy] = self._gauss(self.X[ix, iy], self.Y[ix, iy], np.asarray(p, float), self.mass_cov)
        return f / (f.sum() * self.dA)

    def V_series(self, positions: np.ndarray) -> np.ndarray:
        """V_k for k = 0..K from a trace's positions (K+1, N, 2), eqs. 4–6."""
        S = np.zeros((self.nx, self.ny))
        out = []
        N = positions.shape[1]
        for k, step in enumerate(positions):
            for p in step:
                S += self.deposit(p)
            out.append(np.abs(S / (N * (k + 1)) - self.rho_star).sum() * self.dA)
        return np.array(out)


@pytest.fixture
def oracle_for():
    return Oracle


# ---------------------------------------------------------------------------------------------
# one factory for small problem files, one check for "bad input: one line, exit 2"
# ---------------------------------------------------------------------------------------------
def small_problem_text(text: str = TINY_TOML, *, steps: int | None = None, edits: dict | None = None) -> str:
    """A small problem's TOML: ``text`` is a name of ``SMALL_PROBLEMS`` or the TOML itself (default
    TINY_TOML), with ``steps`` as run.steps and each ``old: new`` of ``edits`` applied once (every ``old``
    must occur)."""
    text = SMALL_PROBLEMS.get(text, text)
    if steps is not None:
        text = re.sub(r"(?m)^steps = \d+", f"steps = {steps}", text) if "steps =" in text else \
            text + f"[run]\nsteps = {steps}\n"
    for old, new in (edits or {}).items():
        assert old in text, old
        text = text.replace(old, new, 1)
    return text


@pytest.fixture
def problem_file(tmp_path):
    """``problem_file(name="tiny.toml", text=TINY_TOML, steps=None, edits=None)`` writes a small problem
    file under tmp_path and returns its path."""
    def write(name: str = "tiny.toml", text: str = TINY_TOML, *, steps: int | None = None,
              edits: dict | None = None) -> Path:
        path = tmp_path / name
        path.write_text(small_problem_text(text, steps=steps, edits=edits))
        return path
    return write


def assert_one_line_error(code: int, err: str, *needles: str, exit_code: int = 2) -> str:
    """The contract for bad input: exit ``exit_code``, exactly one line on stderr starting with
    "ergoplan: ", no traceback, and every one of ``needles`` in it. Returns the line."""
    lines = err.strip().splitlines()
    assert code == exit_code, err
    assert len(lines) == 1 and lines[0].startswith("ergoplan: ") and "Traceback" not in err, err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def pytest_collection_modifyitems(config, items):
    """The long cases (marked ``early``) first, the rest in collection order: pytest-xdist hands the tests
    out in this order, so the workers do not end with one of them running a long case alone (measured:
    docs/results.md, session 30). ``ERGOPLAN_TEST_NO_EARLY=1`` keeps the collection order, to measure it."""
    if os.environ.get("ERGOPLAN_TEST_NO_EARLY"):
        return
    items.sort(key=lambda item: item.get_closest_marker("early") is None)


def pytest_terminal_summary(terminalreporter):
    """Two lines for whoever compares machines (not a test: nothing here can fail the run): whether this
    CPU's numpy exp differs from the C library's (it does where numpy runs SVML, on AVX-512), and the paper
    scenario's greedy V_integral here. ergoplan's runs use the C library's (ergoplan.libm), so the value
    should be the same on every x86-64 machine: 4978.875972290891 on an AVX2 machine (AMD EPYC, 2026-12-22) and
    on an AVX-512 one (AMD EPYC, 2026-12-25).
    Only after a run of the whole suite (100 tests or more), not after a few tests picked by hand."""
    if len(terminalreporter.stats.get("passed", [])) < 100:
        return
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as features
        from ergoplan import libm, load_problem, simulate

        x = np.random.default_rng(0).uniform(-50.0, 0.0, 100_000)
        differ = int(np.count_nonzero(np.exp(x) != libm.exp(x)))
        V = float(simulate(load_problem(PROBLEMS / "paper_4holes.toml"), progress=False).V.sum())
    except Exception as e:   # a diagnostic only
        terminalreporter.write_line(f"this CPU: not read ({type(e).__name__}: {e})")
        return
    terminalreporter.write_line(f"this CPU: AVX-512 {'yes' if features.get('AVX512F') else 'no'}; numpy's exp differs "
                                f"from the C library's at {differ:,} of 100,000 values")
    terminalreporter.write_line(f"paper scenario, greedy: V_integral = {V!r}")
