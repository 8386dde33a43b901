"""The team MPC's compiled CasADi functions (``motion.mpc.jit``): the same run as the interpreter, bit for
bit; a second process loads the cache instead of compiling; without a compiler the interpreter runs and
the run says why."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import ONE_HOLE_TOML

ROOT = Path(__file__).resolve().parents[1]

# one MPC run of the one-hole problem in a fresh process: its V, positions and mpc_jit, printed
RUN = """
import sys
import numpy as np
from ergoplan.problem import parse_problem
from ergoplan.sim import simulate
t = simulate(parse_problem(sys.argv[1], "one.toml"), schedule="greedy", motion="mpc", steps=120, agents=2,
             progress=False)
s = t.summary()
np.savez(sys.argv[2], V=t.V, positions=t.positions)
print(s["mpc_jit"], s["mpc_solves"])
"""


def _run(tmp_path: Path, name: str, cache: Path, **env) -> tuple[str, int, dict]:
    full = {**os.environ, "ERGOPLAN_CASADI_CACHE": str(cache), "PYTHONPATH": str(ROOT), "ERGOPLAN_JIT": "1", **env}
    if "ERGOPLAN_NO_JIT" not in env:
        full.pop("ERGOPLAN_NO_JIT", None)
    out = tmp_path / f"{name}.npz"
    done = subprocess.run([sys.executable, "-c", RUN, ONE_HOLE_TOML, str(out)], capture_output=True, text=True,
                          cwd=tmp_path, env=full, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    how, solves = done.stdout.strip().rsplit(" ", 1)
    with np.load(out) as z:
        return how, int(solves), {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The interpreted run, the compiling run, and a second process's run on the same cache."""
    tmp = tmp_path_factory.mktemp("jit")
    cache = tmp / "cache"
    interpreted = _run(tmp, "interpreted", cache, ERGOPLAN_NO_JIT="1")
    compiled = _run(tmp, "compiled", cache)
    libs = {p.name: p.stat().st_mtime_ns for p in cache.glob("*.so")}
    loaded = _run(tmp, "loaded", cache)
    return interpreted, compiled, loaded, libs, {p.name: p.stat().st_mtime_ns for p in cache.glob("*.so")}, tmp


@pytest.mark.early
def test_compiled_run_is_the_interpreted_run_bit_for_bit(runs):
    (how_i, solves, ref), (how_c, solves_c, got), *_ = runs
    assert how_i == "interpreted: ERGOPLAN_NO_JIT is set" and how_c == "compiled"
    assert solves > 50 and solves_c == solves                    # the solver ran, as often
    assert ref["V"].tolist() == got["V"].tolist()
    assert ref["positions"].tolist() == got["positions"].tolist()


def test_a_second_process_loads_the_cache_without_compiling(runs):
    (_, _, ref), _, (how, _, got), before, after, tmp = runs
    assert how == "loaded"
    assert len(before) == 2 and before == after                  # the objective and sqpmethod's; not rebuilt
    assert ref["V"].tolist() == got["V"].tolist()
    assert not list(tmp.glob("*.c")) and not list(tmp.glob("*.so"))   # nothing left in the working folder
    assert not list((tmp / "cache").glob("*.c")) and not list((tmp / "cache").glob(".*"))   # nor in the cache


def test_off_unless_asked_for(runs, tmp_path):
    """Without ERGOPLAN_JIT=1 nothing is compiled (the default: docs/mpc.md says why)."""
    (_, _, ref), *_ = runs
    how, _, got = _run(tmp_path, "default", tmp_path / "none", ERGOPLAN_JIT="")
    assert how == "interpreted: off (ERGOPLAN_JIT=1 compiles them)"
    assert not (tmp_path / "none").exists() or not list((tmp_path / "none").glob("*.so"))
    assert ref["V"].tolist() == got["V"].tolist()


def test_without_a_compiler_the_interpreter_runs_and_the_run_says_why(runs, tmp_path):
    (_, _, ref), *_ = runs
    how, _, got = _run(tmp_path, "no_cc", tmp_path / "empty", CC="/nonexistent/cc")
    assert how == "interpreted: requested, but no C compiler (CC='/nonexistent/cc' not found)"
    assert not list((tmp_path / "empty").glob("*.so"))
    assert ref["V"].tolist() == got["V"].tolist()


def test_the_cache_key_follows_the_graph_and_the_compiler():
    from ergoplan.motion.mpc.jit import cache_key

    a = cache_key("f", (b"graph",), ["/usr/bin/cc"])
    assert a == cache_key("f", (b"graph",), ["/usr/bin/cc"])
    assert len({a, cache_key("f", (b"graph2",), ["/usr/bin/cc"]), cache_key("f", (b"graph",), ["/usr/bin/gcc"]),
                cache_key("g", (b"graph",), ["/usr/bin/cc"])}) == 4
