"""Hardening: every class of bad input gives exit 2 and one line naming the file and the field;
generated and mutated files give a Problem or a ProblemError and nothing else; resource guards;
determinism; Ctrl-C leaves no partial output; invariants under random problems."""
from __future__ import annotations

import json
import math
import os
import signal
import string
import subprocess
import sys
import time
import tomllib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from conftest import PROBLEMS, REPORT_TOML, ROOT, TINY_TOML, assert_one_line_error
from ergoplan.cli import main
from ergoplan.errors import ProblemError, ResourceError
from ergoplan.problem import parse_problem, problem_from_dict
from ergoplan.resources import check_resources
from ergoplan.sim import simulate

PAPER_TEXT = (PROBLEMS / "paper_4holes.toml").read_text()


# ---------------------------------------------------------------------------------------------
# every class of malformed problem file, through the CLI (in-process: same code path as the binary)
# ---------------------------------------------------------------------------------------------
def _swap(old, new):
    def edit(text):
        assert old in text, old
        return text.replace(old, new, 1)
    return edit


MALFORMED = {
    "empty": (lambda t: "", ""),
    "whitespace only": (lambda t: "  \n\n", ""),
    "binary": (lambda t: "\x00\x01\x02", ""),
    "not TOML": (lambda t: "this is [not toml", ""),
    "json instead": (lambda t: '{"domain": {}}', ""),
    "missing domain": (lambda t: t.replace("[domain]", "[domainx]"), "domainx"),
    "missing components": (lambda t: t.replace("[[components]]", "[[comps]]"), "comps"),
    "missing agents": (lambda t: t[:t.index("[agents]")], "agents"),
    "missing v_max": (_swap("v_max = 10.0\n", ""), "agents.v_max"),
    "unknown top key": (lambda t: "colour = 1\n" + t, "colour"),
    "unknown key in table": (_swap("radius = 3.0", "radius = 3.0\nshape = 2"), "holes.shape"),
    "wrong type string": (_swap("v_max = 10.0", 'v_max = "fast"'), "agents.v_max"),
    "wrong type bool": (_swap("resolution = 1.0", "resolution = true"), "domain.resolution"),
    "wrong type table": (_swap("radius = 3.0", "radius = {r = 3}"), "holes.radius"),
    "domain as a number": (lambda t: t.replace("[domain]\nlower = [0.0, 0.0]\nupper = [400.0, 400.0]\n"
                                               "resolution = 1.0\n", "domain = 5\n"), "domain"),
    "NaN": (_swap("weight = 0.3", "weight = nan"), "components[1].weight"),
    "inf": (_swap("v_max = 10.0", "v_max = inf"), "agents.v_max"),
    "-inf in a mean": (_swap("mean = [120.0, 320.0]", "mean = [-inf, 320.0]"), "components[1].mean[0]"),
    "huge integer": (_swap("v_max = 10.0", "v_max = " + "9" * 400), "agents.v_max"),
    "3-D mean": (_swap("mean = [120.0, 320.0]", "mean = [120.0, 320.0, 5.0]"), "components[1].mean"),
    "3-D start": (_swap("[180.0, 175.0]", "[180.0, 175.0, 1.0]"), "agents.start[1]"),
    "3x3 cov": (_swap("cov = [[25.0, 0.0], [0.0, 15.0]]", "cov = [[1.0,0,0],[0,1.0,0],[0,0,1.0]]"),
                "components[1].cov"),
    "non-symmetric cov": (_swap("cov = [[25.0, 0.0], [0.0, 15.0]]", "cov = [[25.0, 1.0], [0.0, 15.0]]"),
                          "components[1].cov"),
    "indefinite cov": (_swap("cov = [[25.0, 0.0], [0.0, 15.0]]", "cov = [[25.0, 30.0], [30.0, 15.0]]"),
                       "components[1].cov"),
    "negative-definite mass_cov": (_swap("mass_cov = [[3.0, 0.0], [0.0, 3.0]]", "mass_cov = [[-3.0, 0.0], [0.0, -3.0]]"),
                                   "agents.mass_cov"),
    "zero weight": (_swap("weight = 0.1", "weight = 0.0"), "components[4].weight"),
    "weights not summing to 1": (_swap("weight = 0.1", "weight = 0.2"), "components.weight"),
    "weight above 1": (_swap("weight = 0.3", "weight = 1.3"), "components[1].weight"),
    "inverted domain": (_swap("upper = [400.0, 400.0]", "upper = [400.0, -400.0]"), "domain.upper[1]"),
    "empty domain": (_swap("upper = [400.0, 400.0]", "upper = [0.0, 400.0]"), "domain.upper[0]"),
    "start outside": (_swap("[180.0, 175.0]", "[480.0, 175.0]"), "agents.start[1]"),
    "mean outside": (_swap("mean = [80.0, 100.0]", "mean = [80.0, -100.0]"), "components[2].mean"),
    "v_max zero": (_swap("v_max = 10.0", "v_max = 0"), "agents.v_max"),
    "v_max negative": (_swap("v_max = 10.0", "v_max = -10.0"), "agents.v_max"),
    "negative steps": (_swap("steps = 10000", "steps = -5"), "run.steps"),
    "float steps": (_swap("steps = 10000", "steps = 100.5"), "run.steps"),
    "zero resolution": (_swap("resolution = 1.0", "resolution = 0.0"), "domain.resolution"),
    "resolution wider than domain": (_swap("resolution = 1.0", "resolution = 500.0"), "domain.resolution"),
    "negative radius": (_swap("radius = 3.0", "radius = -1.0"), "holes.radius"),
    "no starts": (lambda t: t.replace(t[t.index("start = ["):t.index("v_max")], "start = []\n"), "agents.start"),
    "components not tables": (lambda t: "components = [1, 2]\n" + t.replace("[[components]]", "[[x]]"), "components"),
    "name not a string": (lambda t: t.replace('name = "paper-4holes"', "name = 4"), "name"),
    "negative max_dwell": (lambda t: t.replace("gamma = 0.3", "gamma = 0.3\nmax_dwell = 0"), "greedy.max_dwell"),
    "cov too narrow for the grid": (_swap("cov = [[10.0, 0.0], [0.0, 15.0]]", "cov = [[1e-9, 0.0], [0.0, 1e-9]]"),
                                    "components[4].cov"),
    "grid too large": (_swap("resolution = 1.0", "resolution = 0.01"), "domain.resolution"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_every_class_of_bad_file_is_one_line_exit_2_and_writes_nothing(case, tmp_path, capsys):
    edit, field = MALFORMED[case]
    src = tmp_path / "mission.toml"
    src.write_bytes(edit(PAPER_TEXT).encode("latin-1") if case == "binary" else edit(PAPER_TEXT).encode())
    out = tmp_path / "out"
    code = main(["run", str(src), "--steps", "5", "--quiet", "--out", str(out)])
    err = capsys.readouterr().err
    lines = [assert_one_line_error(code, err, str(src), *([field] if field else []))]
    assert not out.exists()
    # `check` says the same
    assert main(["check", str(src)]) == 2
    assert capsys.readouterr().err.strip() == lines[0]


@pytest.mark.parametrize("argv, flag", [
    (["run", "{p}", "--agents", "12"], "--agents"),
    (["run", "{p}", "--steps", "0"], "--steps"),
    (["run", "{p}", "--steps", "1e3"], "--steps"),
    (["run", "{p}", "--schedule", "random"], "--schedule"),
    (["run", "{p}", "--motion", "teleport"], "--motion"),
    (["run", "{p}", "--bogus"], "--bogus: unknown"),
    (["run"], "problem"),
    (["frobnicate"], "command"),
    (["run", "{missing}"], "no such file"),
    (["run", "{p}", "--out", "{file}"], "--out"),
    (["sweep", "{p}", "--workers", "2", "--scheduler", "x:1", "--out", "o"], "not allowed"),
])
def test_bad_flags_are_one_line_exit_2(argv, flag, tmp_path, capsys):
    afile = tmp_path / "a_file"
    afile.write_text("x")
    subs = {"p": str(PROBLEMS / "fig2_3holes.toml"), "missing": str(tmp_path / "nope.toml"), "file": str(afile)}
    code = main([a.format(**subs) for a in argv] + (["--out", str(tmp_path / "o")] if argv[0] == "run"
                                                    and "--out" not in argv and len(argv) > 1 else []))
    err = capsys.readouterr().err
    assert_one_line_error(code, err, flag)
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------------------------
# generated and mutated documents: a Problem or a ProblemError, nothing else
# ---------------------------------------------------------------------------------------------
KNOWN_KEYS = ["name", "domain", "components", "agents", "holes", "greedy", "run", "smc", "mpc", "lower", "upper",
              "resolution", "weight", "mean", "cov", "start", "v_max", "mass_cov", "radius", "beta", "gamma",
              "steps", "seed", "modes", "horizon", "separation", "max_dwell"]

scalars = st.one_of(
    st.integers(-10**30, 10**30), st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
    st.text(max_size=8), st.sampled_from([0, 1, 2, -1, 0.5, 1e-300, 1e300, 400.0, 3.0]))
keys = st.one_of(st.sampled_from(KNOWN_KEYS), st.text(string.ascii_letters + "_-", min_size=1, max_size=8))
values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(keys, inner, max_size=4)), max_leaves=20)


def to_toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(to_toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {to_toml_value(x)}" for k, x in v.items()) + "}"


def to_toml(doc: dict) -> str:
    return "\n".join(f"{json.dumps(k)} = {to_toml_value(v)}" for k, v in doc.items()) + "\n"


def _problem_or_problem_error(text_or_bytes) -> str:
    try:
        parse_problem(text_or_bytes, "gen.toml")
        return "problem"
    except ProblemError as exc:
        assert "\n" not in str(exc) and str(exc).startswith("gen.toml")
        return "error"


#: generated inputs per test: a quick default, and thousands in the `slow` run (make test-all)
FEW, MANY = 200, 3000


def _generated_documents(doc):
    _problem_or_problem_error(to_toml(doc))


generated = st.dictionaries(keys, values, max_size=8)


@settings(max_examples=FEW, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.binary(max_size=200) | st.text(max_size=200))
def test_arbitrary_bytes_and_text(data):
    _problem_or_problem_error(data)


def _paths(doc, prefix=()):
    yield prefix
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _paths(v, prefix + (i,))


PAPER_DOC = tomllib.loads(PAPER_TEXT)
PAPER_PATHS = [p for p in _paths(PAPER_DOC) if p]


structural = st.lists(st.tuples(st.sampled_from(PAPER_PATHS), st.one_of(values, st.just("<delete>"))),
                      min_size=1, max_size=3)


def _structurally_mutated(mutations):
    import copy
    doc = copy.deepcopy(PAPER_DOC)
    for path, value in mutations:
        node = doc
        try:
            for key in path[:-1]:
                node = node[key]
            if value == "<delete>":
                del node[path[-1]]
            else:
                node[path[-1]] = value
        except (KeyError, IndexError, TypeError):
            continue
    try:
        problem_from_dict(doc, "gen.toml")
    except ProblemError as exc:
        assert "\n" not in str(exc)


textual = st.lists(st.tuples(st.integers(0, len(PAPER_TEXT) - 1), st.sampled_from(["del", "ins", "rep"]),
                             st.characters(codec="utf-8")), min_size=1, max_size=6)


def _textually_mutated(edits):
    text = PAPER_TEXT
    for pos, op, ch in edits:
        pos = min(pos, len(text) - 1)
        text = text[:pos] + ("" if op == "del" else ch) + text[pos + (op != "ins"):]
    _problem_or_problem_error(text)


def _cases(fn, strategy, n):
    return settings(max_examples=n, deadline=None, suppress_health_check=list(HealthCheck))(given(strategy)(fn))


test_generated_documents = _cases(_generated_documents, generated, FEW)
test_generated_documents_many = pytest.mark.slow(_cases(_generated_documents, generated, MANY))
test_structurally_mutated_paper_file = _cases(_structurally_mutated, structural, FEW)
test_structurally_mutated_paper_file_many = pytest.mark.slow(_cases(_structurally_mutated, structural, MANY))
test_textually_mutated_paper_file = _cases(_textually_mutated, textual, FEW)
test_textually_mutated_paper_file_many = pytest.mark.slow(_cases(_textually_mutated, textual, MANY))


# ---------------------------------------------------------------------------------------------
# resource guards
# ---------------------------------------------------------------------------------------------
def test_grid_above_the_cell_limit_is_refused_before_allocating(tiny_problem):
    import dataclasses
    big = dataclasses.replace(tiny_problem, domain=dataclasses.replace(tiny_problem.domain, resolution=0.001))
    with pytest.raises(ResourceError, match="exceeds the limit of 20,000,000 cells"):
        simulate(big, steps=1)
    check_resources(big, 1, 1, max_cells=10**10, memory=64 * 2**40)  # raised limit, big machine: fine


def test_run_that_cannot_fit_in_memory_is_refused_with_its_size(tiny_problem):
    with pytest.raises(ResourceError, match=r"run\.steps: this run needs ~.* GiB"):
        check_resources(tiny_problem, 10**9, 3, memory=24 * 2**30)
    check_resources(tiny_problem, 10**8, 3, memory=24 * 2**30)  # 4.1 GiB of trace: accepted
    big = parse_problem(TINY_TOML.replace("resolution = 1.0", "resolution = 0.002"), "big.toml")  # 6·10⁸ cells
    with pytest.raises(ResourceError, match=r"domain\.resolution"):
        check_resources(big, 10, 1, max_cells=10**12, memory=24 * 2**30)


def test_too_many_smc_modes_says_when_the_count_is_the_default():
    # 60 x 40 at resolution 4: 15 cells along the longer axis, fewer than the default 20 modes
    coarse_toml = TINY_TOML.replace("resolution = 1.0", "resolution = 4.0")
    coarse = parse_problem(coarse_toml, "coarse.toml")
    with pytest.raises(ResourceError, match=r"smc\.modes: found 20 \(the default\), expected at most 15 "):
        check_resources(coarse, 10, 3, motion="smc")
    sixteen = parse_problem(coarse_toml + "[smc]\nmodes = 16\n", "sixteen.toml")
    with pytest.raises(ResourceError, match=r"smc\.modes: found 16, expected at most 15 "):
        check_resources(sixteen, 10, 3, motion="smc")


def test_cli_refuses_a_huge_horizon(tmp_path, capsys):
    code = main(["run", str(PROBLEMS / "fig2_3holes.toml"), "--steps", str(10**12), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert_one_line_error(code, err, "--steps (the horizon, run.steps in the file): found 1,000,000,000,000",
                          "GiB")   # the flag the user gave, and the field it stands for
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------------------------
# determinism and interruption
# ---------------------------------------------------------------------------------------------
def _npz(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def test_same_problem_same_flags_bit_identical_traces(tmp_path):
    src = tmp_path / "tiny.toml"
    src.write_text(TINY_TOML)
    for i in (1, 2):
        assert main(["run", str(src), "--steps", "300", "--quiet", "--out", str(tmp_path / f"r{i}")]) == 0
    r = subprocess.run([sys.executable, "-m", "ergoplan", "run", str(src), "--steps", "300", "--quiet",
                        "--out", str(tmp_path / "r3")], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    a, b, c = (_npz(tmp_path / f"r{i}" / "trace.npz") for i in (1, 2, 3))
    for key in a:
        assert a[key].tobytes() == b[key].tobytes() == c[key].tobytes(), key


def test_the_command_line_takes_its_interrupt_policy_before_the_heavy_imports():
    # a Ctrl-C during the second of imports (numpy, numba, the kernels) printed a KeyboardInterrupt traceback:
    # the console script's module imports none of them, and main enters the policy before it imports them
    probe = ("import sys, ergoplan.cli, ergoplan.io as io\n"
             "heavy = [m for m in ('numpy', 'numba', 'scipy', 'ergoplan.density') if m in sys.modules]\n"
             "seen = []\n"
             "real = io.interrupt_policy\n"
             "def policy(*args):\n"
             "    seen.append('numpy' in sys.modules)\n"
             "    return real(*args)\n"
             "io.interrupt_policy = policy\n"
             "assert ergoplan.cli.main(['check', sys.argv[1]]) == 0\n"
             "print(heavy, seen)\n")
    done = subprocess.run([sys.executable, "-c", probe, str(ROOT / "problems" / "fig2_3holes.toml")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "[] [False]"


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP], ids=["int", "term", "hangup"])
def test_sigint_exits_130_and_leaves_no_partial_output(signum, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "ergoplan", "run", str(PROBLEMS / "paper_4holes.toml"),
                             "--steps", "2000000", "--agents", "1", "--quiet", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    time.sleep(4.0)  # imports, compiled-kernel load, then well into the loop
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert len(err.strip().splitlines()) == 1 and "interrupted" in err
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.early
def test_a_command_started_under_nohup_ignores_the_hangup(tmp_path):
    """``nohup ergoplan run …`` ignores SIGHUP before ergoplan starts: the policy leaves it ignored, and
    the run ends as if nothing had come."""
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "ergoplan", "run", str(PROBLEMS / "paper_4holes.toml"),
                             "--steps", "300000", "--agents", "1", "--quiet", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_IGN))
    time.sleep(2.5)   # into the loop (which takes ~6 s at 50,000 steps/s)
    assert proc.poll() is None, proc.communicate()   # still in its loop: the hangup below reaches the run
    proc.send_signal(signal.SIGHUP)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert json.loads((out / "summary.json").read_text())["steps"] == 300000


def test_a_signal_a_library_swallows_is_still_exit_130_and_takes_back_the_outputs(tmp_path, monkeypatch, capsys):
    """A command that writes its output and returns 0 after a SIGINT whose KeyboardInterrupt something on
    the way caught: the policy saw the signal, so the command is interrupted (exit 130, nothing kept)."""
    import ergoplan.cli as cli
    from ergoplan import io
    from ergoplan.io import write_json_atomic

    monkeypatch.setattr(io._Signals, "fired", False)   # the policy leaves it set after the command: reset at teardown
    out = tmp_path / "out.json"

    def swallowing(args):
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)   # the handler runs here and raises
        except KeyboardInterrupt:
            pass              # a library's broad except on the way
        write_json_atomic(out, {"done": True})
        return 0

    monkeypatch.setitem(cli.COMMANDS, "check", swallowing)
    assert main(["check", "whatever.toml"]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == []


@pytest.mark.parametrize("teardown", ["as left", "reset to default"])
def test_a_signal_after_the_command_has_finished_changes_nothing(tmp_path, teardown):
    """A Ctrl-C after the command has finished (its output committed; here in the interpreter's teardown) is
    ignored: the exit is the command's 0, its output is kept, and nothing is printed. Before, the signal met
    the handler the policy gave back, and in the teardown's last part killed the process by SIGINT — a
    shell's 130, "interrupted", with the output kept. "reset to default": something in the teardown gives
    both signals their default disposition first (an interrupted sweep was once killed by SIGINT after
    printing its line); they are held, so still nothing happens."""
    reset = teardown == "reset to default"
    probe = ("import atexit, os, signal, sys, time\n"
             "def late():\n"
             + ("    signal.signal(signal.SIGINT, signal.SIG_DFL)\n"
                "    signal.signal(signal.SIGTERM, signal.SIG_DFL)\n" if reset else "") +
             "    os.kill(os.getpid(), signal.SIGINT)\n"
             "    time.sleep(0.3)\n"
             "    os.kill(os.getpid(), signal.SIGTERM)\n"
             "    time.sleep(0.3)\n"
             "atexit.register(late)\n"
             "from ergoplan.cli import console\n"
             "sys.exit(console())\n")
    out = tmp_path / "plan.json"
    done = subprocess.run([sys.executable, "-c", probe, "plan", str(PROBLEMS / "fig2_3holes.toml"), "--out", str(out)],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert (done.returncode, done.stderr) == (0, "")
    assert json.loads(out.read_text())["status"] == "solved"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="counts the threads in /proc/self/task")
@pytest.mark.parametrize("blas_threads", [None, "2"])
def test_the_command_line_runs_its_blas_in_its_own_thread(tmp_path, blas_threads):
    """The executable's process has no BLAS worker threads unless OPENBLAS_NUM_THREADS asks for them
    (``cli.console``): a thread that does not hold SIGINT while a solve holds it could take a Ctrl-C into
    OSQP's handler — in an MPC run this session, one that CasADi's sqpmethod then lost. Counted after an MPC
    run, which loads numpy's and CasADi's OpenBLAS; with the variable set to 2 they are there (the count works)."""
    problem = tmp_path / "tiny.toml"
    problem.write_text(TINY_TOML)
    probe = ("import atexit, os, sys\n"
             "atexit.register(lambda: print('threads', len(os.listdir('/proc/self/task'))))\n"
             "from ergoplan.cli import console\n"
             "sys.exit(console())\n")
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    if blas_threads is not None:
        env["OPENBLAS_NUM_THREADS"] = blas_threads
    done = subprocess.run([sys.executable, "-c", probe, "run", str(problem), "--motion", "mpc", "--steps", "5",
                           "--quiet", "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=300,
                          env=env, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    threads = int(done.stdout.strip().splitlines()[-1].split()[1])
    assert threads == 1 if blas_threads is None else threads > 1


def test_a_signal_during_the_last_step_is_not_lost(tiny_problem, monkeypatch):
    """SIGINT while the last step runs (the loop reads its flag only between steps): the run still
    ends in KeyboardInterrupt, not in a finished trace — which is how a sweep once exited 0 after a
    SIGTERM that landed in a run's last batch of steps."""
    from ergoplan.motion import paper
    step, calls = paper.PaperMotion.step, []

    def last_step_signalled(self, *a):
        calls.append(1)
        if len(calls) == 5:
            os.kill(os.getpid(), signal.SIGINT)
        return step(self, *a)

    monkeypatch.setattr(paper.PaperMotion, "step", last_step_signalled)
    monkeypatch.delattr(paper.PaperMotion, "steps")   # one step at a time, so the fifth call is the last
    with pytest.raises(KeyboardInterrupt):
        simulate(tiny_problem, agents=2, steps=5, progress=False)
    assert len(calls) == 5


# An OSQP solve of ~3 s (no termination check: it runs all its iterations), a SIGINT sent to the process
# from outside 0.3 s into it, and a handler that only notes when it ran. "alone": this thread is the only one
# that can take the signal; "thread": another thread is alive that does not hold SIGINT.
_OSQP_UNDER_SIGINT = """
import os, subprocess, sys, threading, time, signal
import numpy as np, scipy.sparse as sp, osqp
from ergoplan.schedule.plan.solver import solve_osqp
n, iters = 500, 16000
rng = np.random.default_rng(0)
M = sp.random(n, n, density=0.01, random_state=0, format="csc")
A = sp.vstack([sp.eye(n), sp.random(n, n, density=0.01, random_state=1)]).tocsc()
l = np.concatenate([-np.ones(n), -rng.random(n)])
s = osqp.OSQP()
s.setup((M @ M.T + sp.eye(n)).tocsc(), rng.normal(size=n), A, l, -l, verbose=False, max_iter=iters,
        eps_abs=1e-15, eps_rel=1e-15, adaptive_rho=False, check_termination=0, polishing=False)
seen = []
signal.signal(signal.SIGINT, lambda signum, frame: seen.append(time.perf_counter()))
if sys.argv[1] == "thread":
    threading.Thread(target=time.sleep, args=(30,), daemon=True).start()
subprocess.Popen(["sh", "-c", f"sleep 0.3; kill -INT {os.getpid()}"])
try:
    res = solve_osqp(s)
    outcome = f"{res.info.status}|{res.info.iter}"
except KeyboardInterrupt:
    outcome = "KeyboardInterrupt"
time.sleep(0.2)
print(outcome, len(seen), sep=";")
"""


@pytest.mark.parametrize("threads", ["alone", "thread"])
def test_a_ctrl_c_during_an_osqp_solve_is_not_taken_by_osqp(threads):
    """OSQP installs its own SIGINT handler while it solves, takes a Ctrl-C itself and returns "interrupted";
    Python's handler never ran, so the Ctrl-C was lost and the run went on (how `compare` once exited 0
    after a group Ctrl-C). Alone in the process, the solve now holds the signal: it completes all its
    iterations, and Python's handler runs once, as the solve returns (it cannot run inside the C call). With another thread that takes the
    signal into OSQP's handler, the interrupted solve hands it on: Python's handler runs, and the solve
    raises KeyboardInterrupt instead of returning its cut-short result."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")   # no BLAS threads: "alone" is alone
    done = subprocess.run([sys.executable, "-c", _OSQP_UNDER_SIGINT, threads], capture_output=True, text=True,
                          timeout=120, env=env, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    outcome, handled = done.stdout.strip().splitlines()[-1].split(";")   # OSQP prints when it is interrupted
    assert handled == "1"
    if threads == "alone":
        status, iterations = outcome.split("|")
        assert status != "interrupted" and iterations == "16000"
    else:
        assert outcome == "KeyboardInterrupt"


def test_every_osqp_and_casadi_sqp_solve_holds_sigint(monkeypatch):
    """The plan's QPs, the split's allocation QP and the MPC's sqpmethod (its QPs are OSQP's) are solved with
    SIGINT held, so none of them can take a Ctrl-C into its own handler (the test above)."""
    import osqp

    from ergoplan.motion.mpc.nlp import TeamNLP

    def held() -> bool:
        return signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, [])

    calls = {"osqp": [], "sqp": []}
    solve = osqp.OSQP.solve

    def osqp_solve(self, *a, **k):
        calls["osqp"].append(held())
        return solve(self, *a, **k)

    class Recorded:
        def __init__(self, inner):
            self.inner = inner

        def __call__(self, *a):
            calls["sqp"].append(held())
            return self.inner(*a)

        def stats(self):
            return self.inner.stats()

    memories = TeamNLP._memories

    def recorded_memories(self):
        memories(self)
        if self._sqp is not None:
            self._sqp = Recorded(self._sqp)

    monkeypatch.setattr(osqp.OSQP, "solve", osqp_solve)
    monkeypatch.setattr(TeamNLP, "_memories", recorded_memories)
    problem = parse_problem(TINY_TOML, "tiny.toml")
    simulate(problem, schedule="planned", agents=2, steps=60, progress=False)
    whole = len(calls["osqp"])
    simulate(problem, schedule="planned", split=True, agents=2, steps=60, progress=False)
    simulate(problem, schedule="greedy", motion="mpc", agents=2, steps=8, progress=False)
    assert whole > 0 and len(calls["osqp"]) > whole and calls["sqp"]
    assert all(calls["osqp"]) and all(calls["sqp"])
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, [])   # and let go after each


def test_interrupted_writes_leave_nothing(tmp_path, monkeypatch):
    from ergoplan import trace as trace_mod
    t = simulate(parse_problem(TINY_TOML, "tiny.toml"), steps=20, progress=False)

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(trace_mod, "waypoints_csv", boom)
    with pytest.raises(KeyboardInterrupt):
        trace_mod.write_run(t, tmp_path / "o")
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_a_non_finite_motion_is_a_clear_error(tiny_problem, monkeypatch):
    from ergoplan.errors import SolverError
    from ergoplan.motion import paper
    monkeypatch.setattr(paper.PaperMotion, "step", lambda self, *a: np.full((2, 2), np.nan))
    monkeypatch.delattr(paper.PaperMotion, "steps")   # one step at a time: the motion's step is the one called
    with pytest.raises(SolverError, match="non-finite position at step 1"):
        simulate(tiny_problem, agents=2, steps=5, progress=False)


# ---------------------------------------------------------------------------------------------
# invariants under random problems (small grids)
# ---------------------------------------------------------------------------------------------
@st.composite
def random_problems(draw):
    w, h = draw(st.integers(20, 50)), draw(st.integers(20, 50))
    m = draw(st.integers(1, 3))
    raw = [draw(st.floats(0.2, 1.0)) for _ in range(m)]
    weights = [round(x / sum(raw), 12) for x in raw]
    weights[-1] = round(1.0 - sum(weights[:-1]), 12)
    comps = []
    for wgt in weights:
        theta = draw(st.floats(0, math.pi))
        l1, l2 = draw(st.floats(1.5, 12.0)), draw(st.floats(1.5, 12.0))
        R = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
        cov = R @ np.diag([l1, l2]) @ R.T
        cov = (cov + cov.T) / 2
        mean = [draw(st.floats(2, w - 2)), draw(st.floats(2, h - 2))]
        comps.append(f"[[components]]\nweight = {wgt!r}\nmean = {mean!r}\ncov = {cov.tolist()!r}\n")
    n = draw(st.integers(1, 3))
    starts = [[draw(st.floats(0, w)), draw(st.floats(0, h))] for _ in range(n)]
    text = (f"[domain]\nlower = [0.0, 0.0]\nupper = [{w}.0, {h}.0]\nresolution = 1.0\n" + "".join(comps) +
            f"[agents]\nstart = {starts!r}\nv_max = {draw(st.floats(0.5, 8.0))!r}\n"
            f"mass_cov = [[{draw(st.floats(0.5, 3.0))!r}, 0.0], [0.0, 1.0]]\n"
            f"[greedy]\nmax_dwell = {draw(st.integers(5, 80))}\n")
    return parse_problem(text, "random.toml")


@settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
@given(random_problems(), st.sampled_from(["nearest", "gradient", "combined"]), st.integers(40, 120))
def test_invariants_on_random_problems(oracle_for, problem, law, K):
    trace = simulate(problem, law=law, steps=K, progress=False)
    V, pos = trace.V, trace.positions
    assert np.all((V >= 0) & (V <= 2))
    oracle = oracle_for(problem)
    assert np.abs(oracle.V_series(pos) - V).max() < 1e-9
    v_max = problem.agents.v_max
    assert np.all(np.linalg.norm(np.diff(pos, axis=0), axis=2) <= v_max * (1 + 1e-12))
    lo, hi = np.array(problem.domain.lower), np.array(problem.domain.upper)
    assert np.all((pos >= lo) & (pos <= hi))
    # Theorem 1 as recorded, recomputed from the trace alone
    union = np.logical_or.reduce(oracle.hole_masks)
    N = pos.shape[1]
    for v in trace.visits:
        if not v.complete:
            continue
        S = sum(oracle.deposit(p) for p in pos[:v.start + 1].reshape(-1, 2))
        a = S[union].sum() * oracle.dA / (N * (v.start + 1))
        assert v.a == pytest.approx(a, abs=1e-9)
        comp = problem.components[v.hole - 1]
        inv = np.linalg.inv(np.array(comp.cov))
        d = pos[:, :, :] - np.array(comp.mean)
        inside = np.einsum("kni,ij,knj->kn", d, inv, d) <= problem.holes.radius ** 2
        first = v.start + 1 if v.start > 0 else 0
        arrive = np.array([first + int(np.argmax(inside[first:v.depart + 1, j])) for j in range(N)])
        assert np.all(inside[arrive, range(N)])
        h = np.maximum(arrive - v.start - 1, 0).mean()
        hp = (v.depart - arrive + 1).mean()
        assert (v.transit_steps, v.dwell_steps) == (pytest.approx(h), pytest.approx(hp))
        # no transit: nothing to make up for; a = 1 (every deposit in a hole): no dwell is enough
        bound = 0.0 if h == 0 else (np.inf if a >= 1 else a / (1 - a) * h)
        if not np.isfinite(bound) or abs(hp - bound) > 1e-9 * max(1.0, bound):
            assert v.theorem1_ok == (hp > bound)
        else:   # on the boundary (hp = 3.5, bound 3.5 here and 3.4999999999999982 there, hypothesis found):
            # this oracle's a, equal to 1e-9, cannot decide; the visit's verdict must follow its own bound
            assert v.theorem1_ok == (hp > v.theorem1_bound)


def test_sigint_during_the_planned_look_ahead_exits_130_promptly(tmp_path):
    """Ctrl-C while the planned schedule simulates clones (order choice at step 0, ~20 s on the paper
    scenario) is taken within a few hundred simulated steps, not at the end of the look-ahead."""
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "ergoplan", "run", str(PROBLEMS / "paper_4holes.toml"),
                             "--schedule", "planned", "--quiet", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    time.sleep(6.0)
    assert proc.poll() is None, proc.communicate()
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert time.monotonic() - t0 < 5.0
    assert len(err.strip().splitlines()) == 1 and "interrupted" in err
    assert not out.exists() or not any(out.iterdir())


# ---------------------------------------------------------------------------------------------
# an output never replaces one of the command's inputs
# ---------------------------------------------------------------------------------------------
def test_plan_refuses_to_write_over_its_own_problem_file(tmp_path, capsys):
    problem = tmp_path / "p.toml"
    problem.write_text(TINY_TOML)
    code = main(["plan", str(problem), "--steps", "20", "--out", str(problem)])
    assert_one_line_error(code, capsys.readouterr().err, "--out", "input TOML problem file")
    assert problem.read_text() == TINY_TOML


def test_run_refuses_a_folder_whose_output_name_is_its_problem_file(tmp_path, capsys):
    """The problem file kept as DIR/summary.json (a hard link counts too): ``run … --out DIR`` would
    replace it with the summary."""
    out = tmp_path / "d"
    out.mkdir()
    (out / "summary.json").write_text(TINY_TOML)
    os.link(out / "summary.json", tmp_path / "p.toml")
    code = main(["run", str(tmp_path / "p.toml"), "--steps", "5", "--out", str(out)])
    assert_one_line_error(code, capsys.readouterr().err, "--out", "summary.json", "input TOML problem file")
    assert (out / "summary.json").read_text() == TINY_TOML
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]


@pytest.mark.parametrize("command", ["sweep", "compare", "report"])
def test_more_workers_than_the_machine_can_use_is_a_request_too_large(command, tmp_path, capsys):
    from ergoplan.cli import WORKERS_PER_CORE
    most = max(8, WORKERS_PER_CORE * (os.cpu_count() or 1))
    argv = {"sweep": ["sweep", str(tmp_path / "s.toml")],
            "compare": ["compare", str(PROBLEMS / "fig2_3holes.toml"), "--ensemble", "2"],
            "report": ["report", str(PROBLEMS / "fig2_3holes.toml")]}[command]
    out = tmp_path / ("r.pdf" if command == "report" else "o")
    code = main([*argv, "--workers", str(most + 1), "--out", str(out)])
    assert_one_line_error(code, capsys.readouterr().err, "--workers", f"found {most + 1}", f"at most {most}")
    assert not out.exists()


# ---------------------------------------------------------------------------------------------
# a local Dask cluster: a Ctrl-C while it starts is taken, and its workers ignore SIGINT
# ---------------------------------------------------------------------------------------------
CLUSTER_START_PROBE = r"""
import os, signal, sys
import distributed
from ergoplan import cli

start = distributed.LocalCluster.__init__
def ctrl_c_then_start(self, *args, **kwargs):   # a Ctrl-C just as the cluster begins to start
    os.kill(os.getpid(), signal.SIGINT)
    start(self, *args, **kwargs)

if __name__ == "__main__":   # the fork server imports this file as its main module
    distributed.LocalCluster.__init__ = ctrl_c_then_start
    sys.exit(cli.main(sys.argv[1:], final=True))
"""

WORKER_SIGNALS_PROBE = r"""
import signal, sys
from ergoplan.parallel import Job, run_jobs

def sigint_ignored():   # read in the worker process: SIGINT's bit in the kernel's set of ignored signals
    status = open("/proc/self/status").read()
    line = next(l for l in status.splitlines() if l.startswith("SigIgn:"))
    return bool(int(line.split()[1], 16) & (1 << (signal.SIGINT - 1)))

if __name__ == "__main__":   # the fork server imports this file as its main module
    got = {}
    run_jobs(sigint_ignored, [Job((), "probe-0"), Job((), "probe-1")], lambda i, r: got.__setitem__(i, r), workers=2)
    print(got[0], got[1])
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_ctrl_c_while_the_local_cluster_starts_is_exit_130_and_leaves_nothing(tmp_path):
    """Before, SIGINT was ignored while the cluster started (its workers had to inherit that): this
    Ctrl-C was lost, and the ensemble ran to its end with exit 0 and its outputs written."""
    script = tmp_path / "probe.py"
    script.write_text(CLUSTER_START_PROBE)
    out = tmp_path / "o"
    argv = [sys.executable, str(script), "compare", str(PROBLEMS / "fig2_3holes.toml"), "--steps", "3000",
            "--ensemble", "2", "--workers", "2", "--quiet", "--out", str(out)]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=300, cwd=tmp_path, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert r.returncode == 130, r.stderr[-2000:]
    assert r.stderr.strip() == "ergoplan: interrupted; no partial output was kept"
    assert not out.exists()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_the_local_clusters_workers_ignore_sigint(tmp_path):
    """A Ctrl-C to the process group is the parent's alone: a worker that took it would print a
    KeyboardInterrupt traceback."""
    script = tmp_path / "probe.py"
    script.write_text(WORKER_SIGNALS_PROBE)
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300, cwd=tmp_path,
                       preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["True", "True"]


@pytest.mark.parametrize("line, field, bound", [
    ("control_weight = 1e300", "mpc.control_weight", "at most 1e+06"),
    ("separation = 1e9", "mpc.separation", "the domain diagonal"),
    ("window = 1e9", "mpc.window", "the domain diagonal"),
])
def test_mpc_settings_beyond_any_use_are_refused(line, field, bound, problem_file, capsys):
    """Before, ``control_weight = 1e300`` passed check and the MPC's cost overflowed to inf: the run
    ended with exit 0, CasADi's warnings on stderr and agents that never moved."""
    path = problem_file(edits={"[run]": f"[mpc]\n{line}\n[run]"})
    code = main(["check", str(path)])
    assert_one_line_error(code, capsys.readouterr().err, str(path), field, bound)


def test_a_gaussian_narrower_than_the_grid_can_hold_is_refused(problem_file, capsys):
    """σ = 0.1 cells centred on a cell centre: sampled there it holds 1/(2π·0.01) ≈ 15.9 of its mass, so
    before, check passed and ρ* gave the 0.4-weight hole ~91 % of the mass (15.9·0.4 against 0.6)."""
    path = problem_file(edits={"mean = [45.0, 15.0]\ncov = [[6.0, 0.0], [0.0, 8.0]]":
                               "mean = [45.5, 15.5]\ncov = [[0.01, 0.0], [0.0, 0.01]]"})
    code = main(["check", str(path)])
    line = assert_one_line_error(code, capsys.readouterr().err, str(path), "components[2].cov", "narrower")
    assert "holds 15.9 of its mass" in line   # 1 / (2π · 0.01) = 15.92


@pytest.mark.parametrize("name, needle", [("x" * 201, "201 characters"), ("a\\u0000b", "control character"),
                                          ("tab\\there", "control character")])
def test_a_problem_name_too_long_or_with_control_characters_is_refused(name, needle, problem_file, capsys):
    """A 100,000-character name passed check and took a report minutes to lay out; a NUL in it went into
    every output's header."""
    path = problem_file(edits={'name = "tiny"': f'name = "{name}"'})
    code = main(["check", str(path)])
    assert_one_line_error(code, capsys.readouterr().err, str(path), "name", needle)


def test_a_problem_name_of_printable_unicode_is_kept(problem_file, capsys):
    path = problem_file(edits={'name = "tiny"': 'name = "Überflutung — Sektor ✓"'})
    assert main(["check", str(path)]) == 0
    assert "Überflutung — Sektor ✓" in capsys.readouterr().out


@pytest.mark.parametrize("flags, flag", [
    (["--motion", "smc", "--schedule", "planned"], "--schedule"),
    (["--motion", "smc", "--law", "nearest"], "--law"),
    (["--motion", "lawnmower", "--law", "nearest"], "--law"),
    (["--motion", "lawnmower", "--schedule", "greedy"], "--schedule"),
    (["--mode", "free"], "--mode"),
    (["--schedule", "greedy", "--look-ahead", "off"], "--look-ahead"),
    (["--schedule", "planned", "--motion", "mpc", "--look-ahead", "on"], "--look-ahead"),
])
@pytest.mark.parametrize("command", ["run", "animate"])
def test_a_run_flag_for_a_run_it_does_not_apply_to_is_refused(command, flags, flag, tmp_path, capsys):
    """Before, each was ignored: ``run --motion smc --schedule planned`` ran the SMC peer and recorded
    schedule "none"; ``--mode free`` with greedy ran greedy."""
    out = tmp_path / ("a.gif" if command == "animate" else "o")
    code = main([command, str(PROBLEMS / "fig2_3holes.toml"), *flags, "--steps", "5", "--out", str(out)])
    assert_one_line_error(code, capsys.readouterr().err, flag)
    assert not out.exists()


@pytest.mark.parametrize("flags, schedule, law", [
    (["--motion", "mpc", "--law", "nearest"], "greedy", "nearest"),   # the MPC's fallback law
    (["--schedule", "planned", "--mode", "free", "--look-ahead", "off"], "planned", "combined"),
    (["--motion", "smc"], "none", None),
])
def test_the_run_flags_that_apply_are_taken(flags, schedule, law, tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["run", str(PROBLEMS / "fig2_3holes.toml"), *flags, "--steps", "5", "--quiet", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["schedule"], summary["law"]) == (schedule, law)


def test_a_problem_file_with_a_byte_order_mark_is_read(tmp_path, capsys):
    """Some editors begin UTF-8 files with a byte-order mark; before, it gave "not valid TOML (Invalid
    statement (at line 1, column 1))"."""
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + TINY_TOML.encode())
    assert main(["check", str(path)]) == 0
    assert "problem 'tiny' is valid" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------
# a file system that refuses an output: before any work where it can be seen, else one line
# ---------------------------------------------------------------------------------------------
@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs Linux's /proc")
@pytest.mark.parametrize("command, name", [("run", "o"), ("plan", "p.json"), ("animate", "a.gif")])
def test_an_out_in_a_folder_that_refuses_files_is_a_flag_error(command, name, capsys):
    """/proc passes ``os.access`` for root (its permission bits allow writing) yet creates no file: before,
    the run did its work and failed at the write with "internal error: FileNotFoundError" (exit 1)."""
    out = f"/proc/ergoplan-test-{os.getpid()}/{name}"
    code = main([command, str(PROBLEMS / "fig2_3holes.toml"), "--steps", "5", "--out", out])
    line = assert_one_line_error(code, capsys.readouterr().err, "--out")
    # root passes os.access and meets the probe; another user is stopped by os.access
    assert "no file can be created in /proc" in line or "/proc is not writable" in line, line


LIMITED_FILE_SIZE = """
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # a write past the limit then fails with EFBIG
resource.setrlimit(resource.RLIMIT_FSIZE, (200, resource.RLIM_INFINITY))
from ergoplan.cli import console
sys.argv = ["ergoplan", *sys.argv[1:]]
sys.exit(console())
"""


def _with_file_size_limit(*argv) -> subprocess.CompletedProcess:
    """``ergoplan ARGV`` in a process whose files may not grow past 200 bytes."""
    return subprocess.run([sys.executable, "-c", LIMITED_FILE_SIZE, *map(str, argv)], capture_output=True,
                          text=True, cwd=ROOT, timeout=300)


@pytest.mark.skipif(not hasattr(signal, "SIGXFSZ"), reason="needs RLIMIT_FSIZE")
@pytest.mark.parametrize("command, name", [("run", "o"), ("plan", "p.json")])
def test_a_write_the_file_system_refuses_is_one_line_and_keeps_the_earlier_output(command, name, tmp_path):
    """A file-size limit of 200 bytes (as a full disk or a quota would, at the write): exit 1, one line
    naming the output, and what was there before is back. Before: "internal error: OSError"."""
    out = tmp_path / name
    if command == "run":
        out.mkdir()
        (out / "summary.json").write_text("{}\n")
        earlier = out / "summary.json"
    else:
        out.write_text("{}\n")
        earlier = out
    quiet = ["--quiet"] if command == "run" else []
    done = _with_file_size_limit(command, PROBLEMS / "fig2_3holes.toml", "--steps", "40", *quiet, "--out", out)
    line = assert_one_line_error(done.returncode, done.stderr, "--out: cannot write", "File too large", exit_code=1)
    assert "internal error" not in line
    assert earlier.read_text() == "{}\n"
    assert sorted(p.name for p in tmp_path.rglob("*")) == (["o", "summary.json"] if command == "run" else ["p.json"])


@pytest.mark.skipif(not hasattr(signal, "SIGXFSZ"), reason="needs RLIMIT_FSIZE")
def test_a_refused_write_inside_a_staged_folder_names_where_the_file_was_going(tmp_path):
    """A sweep writes its runs into a hidden stage (``.runs.*.part``) renamed at the end: the one line
    names ``OUT/runs/<run>/…``, the path the user asked for, and nothing is left."""
    (tmp_path / "fig2.sweep.toml").write_text(f'problem = "{PROBLEMS / "fig2_3holes.toml"}"\nsteps = 40\n'
                                              '[grid]\nagents = [1]\nschedule = ["greedy"]\n')
    out = tmp_path / "sw"
    done = _with_file_size_limit("sweep", tmp_path / "fig2.sweep.toml", "--quiet", "--out", out)
    line = assert_one_line_error(done.returncode, done.stderr, "File too large", exit_code=1)
    assert f"--out: cannot write {out}{os.sep}runs{os.sep}fig2_3holes-N1-greedy" in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig2.sweep.toml"]


@pytest.mark.skipif(not hasattr(signal, "SIGXFSZ"), reason="needs RLIMIT_FSIZE")
def test_a_refused_write_in_a_report_run_stops_the_report_in_one_line(tmp_path):
    """The report's runs write in their own processes: before, each refused run printed a traceback, the
    report drew its pages with every run "not available" and failed only at its own last write."""
    (tmp_path / "r.toml").write_text(REPORT_TOML)
    done = _with_file_size_limit("report", tmp_path / "r.toml", "--steps", "40", "--out", tmp_path / "r.pdf")
    line = assert_one_line_error(done.returncode, done.stderr, "File too large", exit_code=1)
    assert f"--out: cannot write {tmp_path / 'r_runs'}{os.sep}" in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.toml"]


@pytest.mark.parametrize("tail, needle", [(("a" * 300, "p.json"), "is 300 bytes, expected at most"),
                                          (("b" * 240 + ".json",), "written under a temporary name")])
def test_an_out_whose_names_the_file_system_cannot_hold_is_a_flag_error(tail, needle, tmp_path, capsys):
    """Before, a 300-byte folder name passed the check, the plan was solved, the write failed with "internal
    error: OSError" (exit 1) and the folder above it was left behind; a 240-byte file name fits the file
    system (255) but its temporary name does not."""
    name_max = os.pathconf(tmp_path, "PC_NAME_MAX")
    assert name_max < 264, name_max   # the cases are built for the usual 255
    out = tmp_path.joinpath("x", *tail)
    code = main(["plan", str(PROBLEMS / "fig2_3holes.toml"), "--steps", "5", "--out", str(out)])
    assert_one_line_error(code, capsys.readouterr().err, "--out", needle)
    assert list(tmp_path.iterdir()) == []


def test_folders_made_before_a_failing_one_are_taken_back(tmp_path):
    from ergoplan.errors import OutputError
    from ergoplan.io import make_dirs, output_transaction
    with pytest.raises(OutputError, match="cannot write"):
        with output_transaction():
            make_dirs(tmp_path / "a" / "b" / ("c" * 300) / "d")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_standard_output_the_system_refuses_is_one_line_and_keeps_nothing(tmp_path):
    """``ergoplan run … > file`` on a full disk: before, "internal error: OSError"."""
    out = tmp_path / "o"
    with open("/dev/full", "w") as full:
        done = subprocess.run([sys.executable, "-m", "ergoplan", "run", str(PROBLEMS / "fig2_3holes.toml"),
                               "--steps", "20", "--quiet", "--out", str(out)],
                              stdout=full, stderr=subprocess.PIPE, text=True, cwd=ROOT, timeout=300)
    assert_one_line_error(done.returncode, done.stderr, "cannot write standard output: No space left on device",
                          exit_code=1)
    assert list(tmp_path.iterdir()) == []


def test_memory_guard_counts_the_zones_paths(tmp_path):
    """The guard's share for the no-go zones (resources.zone_bytes) covers what building their free space
    and one shortest-path tree per hole really allocates (tracemalloc sees numpy's and scipy's arrays)."""
    import tracemalloc

    from ergoplan.density import Grid
    from ergoplan.maps.zones import Zones
    from ergoplan.resources import zone_bytes

    text = """
name = "zones-memory"
[domain]
lower = [0.0, 0.0]
upper = [600.0, 600.0]
resolution = 1.0
[[components]]
weight = 0.5
mean = [150.0, 300.0]
cov = [[400.0, 0.0], [0.0, 400.0]]
[[components]]
weight = 0.5
mean = [450.0, 300.0]
cov = [[400.0, 0.0], [0.0, 400.0]]
[[nogo]]
points = [[290.0, 100.0], [310.0, 100.0], [310.0, 500.0], [290.0, 500.0]]
[agents]
start = [[300.0, 50.0]]
v_max = 5.0
"""
    problem = parse_problem(text, "zones-memory.toml")
    grid = Grid.from_problem(problem)
    z = grid.zones
    tracemalloc.start()
    try:                                    # the zones built again, alone, and a path tree per hole
        zones = Zones.build(z.nogo, None, grid.lower, grid.upper, grid.shape)
        for hole in (1, 2):
            zones.space.distances(grid.hole_mask_2d(hole), key=("hole", hole))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < zone_bytes(problem), (peak, zone_bytes(problem))
    assert zone_bytes(problem) < 3 * peak   # and not a bound so loose that it refuses what would fit
