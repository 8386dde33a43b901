"""DESIGN.md's command-line contract, probed on every command the same way, so that a command added to
``COMMANDS`` inherits every probe: an ``--out`` that is not a regular file or folder (or sits under a
file) is refused before any work with one line and exit 2 and is left as it was; a problem file that is
a FIFO, a device or over the size cap is refused without blocking; a request too large is exit 2 naming
the field; SIGTERM and SIGINT give exit 130, one line, nothing in ``--out``, no child process left."""
from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import PROBLEMS, ROOT, assert_one_line_error, small_problem_text

PAPER = PROBLEMS / "paper_4holes.toml"
INTERRUPTED = "ergoplan: interrupted; no partial output was kept"

#: every command: (argv before --out, what --out is: "folder" or a file suffix). {p} is the problem (or
#: sweep) file, {k} a horizon.
COMMANDS = {
    "check": (["check", "{p}"], None),
    "run": (["run", "{p}", "--steps", "{k}", "--quiet"], "folder"),
    "plan": (["plan", "{p}", "--steps", "{k}"], ".json"),
    "compare": (["compare", "{p}", "--steps", "{k}", "--quiet"], "folder"),
    "report": (["report", "{p}", "--steps", "{k}", "--workers", "2"], ".pdf"),
    "animate": (["animate", "{p}", "--steps", "{k}", "--quiet"], ".gif"),
    "sweep": (["sweep", "{p}", "--quiet"], "folder"),
}
WRITERS = [c for c, (_, out) in COMMANDS.items() if out is not None]


def ergoplan(*argv, timeout=120, **kw):
    return subprocess.run([sys.executable, "-m", "ergoplan", *map(str, argv)], capture_output=True, text=True,
                          cwd=ROOT, timeout=timeout, **kw)


def inputs(tmp_path: Path, command: str, problem: Path, steps: int) -> Path:
    """The positional file of ``command`` for ``problem``: the problem itself, or a sweep file of it."""
    if command != "sweep":
        return problem
    sweep = tmp_path / "s.sweep.toml"
    sweep.write_text(f'problem = "{problem}"\nsteps = {steps}\n[grid]\nagents = [1, 2]\n')
    return sweep


def argv_of(command: str, first: Path, steps: int, out: Path | None) -> list[str]:
    head, kind = COMMANDS[command]
    argv = [a.format(p=first, k=steps) for a in head]
    return argv + (["--out", str(out)] if kind is not None and out is not None else [])


def out_path(tmp_path: Path, command: str, name: str = "out") -> Path:
    kind = COMMANDS[command][1]
    return tmp_path / (name if kind == "folder" else name + kind)


# ---------------------------------------------------------------------------------------------
# --out: kinds of path that must be refused before any work, and left as they were
# ---------------------------------------------------------------------------------------------
def _fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


def _device_link(path: Path) -> Path:
    path.symlink_to("/dev/null")   # a symbolic link to a character device (the link, not /dev/null, is at risk)
    return path


def _under_a_file(path: Path) -> Path:
    blocker = path.parent / "a_file"
    blocker.write_text("x")
    return blocker / path.name


def _wrong_kind(path: Path) -> Path:
    """A folder where a file goes, a regular file where a folder goes."""
    if path.suffix:
        path.mkdir()
    else:
        path.write_text("not a folder")
    return path


BAD_OUTS = {"a FIFO": _fifo, "a link to a device": _device_link, "under a regular file": _under_a_file,
            "the wrong kind": _wrong_kind}


@pytest.mark.parametrize("probe", sorted(BAD_OUTS))
@pytest.mark.parametrize("command", WRITERS)
def test_a_bad_out_is_refused_before_any_work(command, probe, tmp_path, problem_file):
    problem = problem_file(steps=50)
    out = BAD_OUTS[probe](out_path(tmp_path, command))
    before = os.lstat(out).st_mode if os.path.lexists(out) else None
    t0 = time.monotonic()
    r = ergoplan(*argv_of(command, inputs(tmp_path, command, problem, 50), 50, out), timeout=60)
    assert_one_line_error(r.returncode, r.stderr, "--out")
    assert time.monotonic() - t0 < 30   # no run first
    if before is not None:
        assert os.lstat(out).st_mode == before   # still a FIFO, a link, a folder, a file
    assert not list(tmp_path.glob("**/*.part*")) and not list(tmp_path.glob("*_runs"))
    assert os.path.exists("/dev/null") and stat.S_ISCHR(os.stat("/dev/null").st_mode)


#: what a command refusing its --out must not have imported yet: numba (its kernels) and matplotlib
HEAVY = ("numba", "matplotlib", "ergoplan.density", "ergoplan.sim")


def test_a_bad_out_is_refused_before_the_heavy_imports(tmp_path, problem_file):
    """Each command checks its --out (here a FIFO) before it imports numba, matplotlib or the mission's
    modules, so bad input is a prompt exit 2: every command in one process, the modules it holds after each."""
    problem = problem_file(steps=20)
    argvs = {c: argv_of(c, inputs(tmp_path, c, problem, 20), 20, _fifo(tmp_path / f"{c}.out")) for c in WRITERS}
    argvs["check"] = ["check", problem, "--out", _fifo(tmp_path / "check.out")]   # check's --out is optional
    probe = ("import json, sys\nfrom ergoplan.cli import main\nout = {}\n"
             "for command, argv in json.loads(sys.argv[1]).items():\n"
             "    code = main(argv)\n"
             f"    out[command] = [code, [m for m in {HEAVY!r} if m in sys.modules]]\n"
             "print(json.dumps(out))\n")
    done = subprocess.run([sys.executable, "-c", probe, json.dumps({c: list(map(str, a)) for c, a in argvs.items()})],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr
    got = json.loads(done.stdout.strip().splitlines()[-1])
    assert got == {c: [2, []] for c in argvs}, got
    assert done.stderr.count("--out") == len(argvs), done.stderr


@pytest.mark.parametrize("command", WRITERS)
def test_an_empty_out_is_refused_and_writes_nothing_where_it_runs(command, tmp_path, problem_file):
    # Path("") is ".": an empty --out wrote run's three files into the folder the command ran in
    problem = problem_file(steps=20)
    head, _ = COMMANDS[command]
    argv = [a.format(p=inputs(tmp_path, command, problem, 20), k=20) for a in head] + ["--out", ""]
    work = tmp_path / "cwd"
    work.mkdir()
    r = subprocess.run([sys.executable, "-m", "ergoplan", *argv], capture_output=True, text=True, cwd=work,
                       timeout=120, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert_one_line_error(r.returncode, r.stderr, "--out")
    assert list(work.iterdir()) == []


def test_a_report_goes_to_a_pdf_path(tmp_path, problem_file):
    r = ergoplan("report", problem_file(steps=20), "--steps", 20, "--out", tmp_path / "r.txt", timeout=60)
    assert_one_line_error(r.returncode, r.stderr, "--out")
    assert "ending in .pdf" in r.stderr and list(tmp_path.glob("r*")) == []


@pytest.mark.parametrize("command", [c for c in WRITERS if COMMANDS[c][1] != "folder"])
def test_a_file_output_overwrites_its_own_earlier_output(command, tmp_path, problem_file, monkeypatch):
    from ergoplan.io import check_writable
    out = out_path(tmp_path, command)
    out.write_bytes(b"an earlier output")
    check_writable(out, folder=False)   # a regular file: accepted (and later replaced)


# ---------------------------------------------------------------------------------------------
# the problem (or sweep) file: only regular files, at most 1 MiB, never blocking
# ---------------------------------------------------------------------------------------------
def _fifo_input(tmp_path: Path) -> Path:
    return _fifo(tmp_path / "mission.toml")


def _big_input(tmp_path: Path) -> Path:
    path = tmp_path / "big.toml"
    path.write_text(small_problem_text() + "# padding\n" * 120_000)   # 1.2 MB
    return path


BAD_INPUTS = {"a FIFO": (_fifo_input, "FIFO"), "a device": (lambda tmp: Path("/dev/zero"), "device"),
              "over 1 MiB": (_big_input, "1 MiB"), "a folder": (lambda tmp: tmp, "directory")}


@pytest.mark.parametrize("probe", sorted(BAD_INPUTS))
@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_a_problem_file_that_is_not_a_small_regular_file_is_refused(command, probe, tmp_path):
    make, needle = BAD_INPUTS[probe]
    first = make(tmp_path)
    out = out_path(tmp_path, command) if COMMANDS[command][1] else None
    r = ergoplan(*argv_of(command, first, 50, out), timeout=30)
    assert_one_line_error(r.returncode, r.stderr, str(first), needle)
    assert out is None or not out.exists()


# ---------------------------------------------------------------------------------------------
# requests too large: exit 2 naming the field, before allocating
# ---------------------------------------------------------------------------------------------
TOO_LARGE = {
    "run.steps": ({}, 10**12, "run.steps"),
    "smc.modes": ({"[run]": "[smc]\nmodes = 100000\n[run]"}, 50, "smc.modes"),
    "mpc.horizon": ({"[run]": "[mpc]\nhorizon = 100000\n[run]"}, 50, "mpc.horizon"),
}
# which commands would run the motion the field belongs to (check validates the whole file)
USES = {"run.steps": set(COMMANDS) - {"plan"},   # plan allocates nothing per step
        "smc.modes": {"check", "report"}, "mpc.horizon": {"check", "report"}}


@pytest.mark.parametrize("field", sorted(TOO_LARGE))
@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_a_request_too_large_is_exit_2_naming_the_field(command, field, tmp_path, problem_file):
    if command not in USES[field]:
        pytest.skip(f"{command} does not run the motion {field} sizes")
    edits, steps, needle = TOO_LARGE[field]
    problem = problem_file(edits=edits, steps=steps if command == "check" else None)
    first = inputs(tmp_path, command, problem, steps)
    out = out_path(tmp_path, command) if COMMANDS[command][1] else None
    r = ergoplan(*argv_of(command, first, steps, out), timeout=60)
    where = str(first) if command == "sweep" else needle
    line = assert_one_line_error(r.returncode, r.stderr, where)
    assert (": steps:" in line) if command == "sweep" else (needle in line)
    assert out is None or not out.exists()


def test_a_large_v_max_is_refused_at_load(problem_file):
    r = ergoplan("run", problem_file(edits={"v_max = 3.0": "v_max = 1e200"}), "--out", "/nonexistent/x")
    assert_one_line_error(r.returncode, r.stderr, "agents.v_max")


def test_a_resolution_that_does_not_divide_the_domain_is_refused(problem_file):
    r = ergoplan("check", problem_file(edits={"resolution = 1.0": "resolution = 0.7"}))
    assert_one_line_error(r.returncode, r.stderr, "domain.resolution", "does not divide")
    ok = ergoplan("check", problem_file(name="ok.toml"))
    assert ok.returncode == 0 and "the resolution divides the domain" in ok.stdout


def test_a_hole_without_a_cell_is_refused(problem_file):
    text = small_problem_text(edits={   # hole 2 sits on a cell corner, 0.71 from every centre
        "cov = [[6.0, 0.0], [0.0, 8.0]]": "cov = [[1.0, 0.0], [0.0, 1.0]]",
        "[run]": "[holes]\nradius = 0.5\n[run]"})
    r = ergoplan("check", problem_file(text=text))
    assert_one_line_error(r.returncode, r.stderr, "components[2]", "no cell centre")


def test_a_long_unknown_key_is_cut_short(problem_file):
    r = ergoplan("check", problem_file(text="k" * 20_000 + " = 1\n" + small_problem_text()))
    line = assert_one_line_error(r.returncode, r.stderr, "unknown key")
    assert len(line) < 400 and "…" in line


@pytest.mark.early
def test_a_scheduler_that_is_not_dask_is_refused_in_bounded_time(tmp_path, problem_file):
    import socket
    import threading
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(4)
    conns = []

    def serve():
        while True:
            try:
                c, _ = listener.accept()
            except OSError:
                return
            conns.append(c)
            if len(conns) % 2 == 0:
                c.sendall(b"HTTP/1.0 200 OK\r\n\r\nnot dask\n" * 50)   # garbage; odd ones say nothing

    threading.Thread(target=serve, daemon=True).start()
    sweep = inputs(tmp_path, "sweep", problem_file(), 20)
    try:
        for _ in range(2):   # silent, then garbage
            t0 = time.monotonic()
            r = ergoplan("sweep", sweep, "--scheduler", f"tcp://127.0.0.1:{listener.getsockname()[1]}",
                         "--out", tmp_path / "o", timeout=90)
            assert_one_line_error(r.returncode, r.stderr, "--scheduler")
            assert time.monotonic() - t0 < 45
            assert not (tmp_path / "o").exists()
    finally:
        listener.close()


# ---------------------------------------------------------------------------------------------
# signals: SIGTERM and SIGINT are exit 130, one line, nothing partial, no child left
# ---------------------------------------------------------------------------------------------
def descendants(pid: int) -> set[int]:
    """Every live process below ``pid``, read from /proc."""
    parents = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if fields[0] != "Z":
                parents[int(entry)] = int(fields[1])
    out, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, pp in parents.items() if pp in frontier} - out
        out |= frontier
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


#: long enough that the signal lands mid-work: (argv, output kind, seconds to wait, children to wait
#: for); a sweep waits instead until its first run is written, so the signal lands in the second, longer one.
#: Each command lasts several times its wait on the slowest machine seen (run 12,000 steps: 30 s there;
#: compare 8,000: 35 s), since a faster CPU shortens it: 3,000 planned steps took 8.9 s there and under
#: 6 s on a CI machine, which then signalled a finished command and saw exit 0
SIGNALLED = {
    "run": (["run", PAPER, "--schedule", "planned", "--steps", 12000, "--quiet"], "folder", 6.0, 0),
    "compare": (["compare", PAPER, "--steps", 8000, "--quiet"], "folder", 8.0, 0),
    "report": (["report", PAPER, "--steps", 3000, "--workers", 2], ".pdf", 3.0, 2),
    "animate": (["animate", PAPER, "--steps", 400000, "--agents", 1, "--quiet"], ".gif", 4.0, 0),
    "sweep": (["sweep", "{sweep}", "--quiet"], "folder", "first run", 0),
    "sweep --workers 2": (["sweep", "{sweep}", "--workers", 2, "--quiet"], "folder", "first run", 2),
}


def _signal_case(tmp_path, case, sig, group=False):
    head, kind, wait, children = SIGNALLED[case]
    sweep = tmp_path / "s.sweep.toml"
    # a run of a few seconds finishes and is written, then a longer one (~20 s of MPC) is interrupted
    sweep.write_text(f'problem = "{PAPER}"\nsteps = 6000\n[[grid]]\nagents = [3]\n'
                     f'[[grid]]\nagents = [1]\nschedule = ["planned"]\nmotion = ["mpc"]\n')
    work = tmp_path / "work"
    work.mkdir()
    out = work / ("out" if kind == "folder" else "out" + kind)
    argv = [str(a).format(sweep=sweep) for a in head] + ["--out", str(out)]
    proc = subprocess.Popen([sys.executable, "-m", "ergoplan", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT, start_new_session=True)
    try:
        t0 = time.monotonic()

        def waiting() -> bool:
            if wait == "first run":   # a summary in the staged runs folder (io.staged_folder)
                return not list(work.glob("out/.runs.*.part/*/summary.json"))
            return time.monotonic() - t0 < wait

        while waiting() or len(descendants(proc.pid)) < children:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() - t0 < 60, "the workers never started"
            time.sleep(0.2)
        kids = descendants(proc.pid)
        sent = time.monotonic() - t0
        (os.killpg if group else os.kill)(proc.pid, sig)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode != 0 or not out.exists(), \
        f"the command had finished its work when signalled at {sent:.1f} s: lengthen it in SIGNALLED"
    assert proc.returncode == 130, err
    assert err.strip() == INTERRUPTED, err
    deadline = time.monotonic() + 2.0
    while any(alive(k) for k in kids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [k for k in kids if alive(k)], f"children left: {kids}"
    left = [str(p.relative_to(work)) for p in work.rglob("*")]
    assert left == [] or (kind == "folder" and left == ["out"] and not any(out.iterdir())), left


@pytest.mark.early
@pytest.mark.parametrize("case", sorted(SIGNALLED))
def test_sigterm_is_exit_130_and_leaves_nothing(case, tmp_path):
    _signal_case(tmp_path, case, signal.SIGTERM)


@pytest.mark.early
@pytest.mark.parametrize("case", ["compare", "report", "sweep"])
def test_ctrl_c_to_the_process_group_is_exit_130_and_leaves_nothing(case, tmp_path):
    _signal_case(tmp_path, case, signal.SIGINT, group=True)


def test_a_signal_between_a_workers_fork_and_its_child_signals_waits_for_them(tmp_path):
    """Each process that forks workers (the look-ahead's pool, the report's runs, the split MPC's
    groups) forks them with SIGINT/SIGTERM held, and a worker takes them only once ``child_signals``
    has set its own dispositions. Here that window is made a second wide (``child_signals`` sleeps
    first) and a Ctrl-C reaches the workers inside it: held, then ignored, so every worker finishes
    its task with nothing on stderr. Forked with the parent's handlers live, each worker raised
    KeyboardInterrupt in that window and printed its traceback (and the pool's tasks were lost)."""
    code = f"""
import multiprocessing as mp, os, signal, sys, threading, time
import numpy as np
import ergoplan.io as io
real = io.child_signals

def slow(parent=None):
    time.sleep(1.0)
    real(parent)

io.child_signals = slow
import ergoplan.report.runs as runs
runs.child_signals = slow
from ergoplan import load_problem
from ergoplan.density import DensityLedger, Grid
from ergoplan.motion.mpc.split import SplitMPCMotion, _Workers
from ergoplan.parallel import run_tasks

def poke():   # a Ctrl-C to the group, as the workers see it: inside their window
    time.sleep(0.5)
    for child in mp.active_children():
        os.kill(child.pid, signal.SIGINT)

def poked(start):
    threading.Thread(target=poke, daemon=True).start()
    return start()

print(poked(lambda: sum(pid != os.getpid() for pid in run_tasks([os.getpid, os.getpid], 2))))
problem = load_problem({str(PAPER)!r})
spec = runs.make_spec("greedy", "paper", "combined", 1, 20)
print(poked(lambda: runs.run_all(problem, [spec], sys.argv[1], workers=1)[spec.key].ok))
grid = Grid.from_problem(problem)
ledger = DensityLedger(grid, 2, 10)
workers = poked(lambda: _Workers(SplitMPCMotion(problem, grid, 2, workers=2), ledger, 1))
time.sleep(1.5)
print(workers.procs[1].is_alive())
workers.close()
"""
    done = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, cwd=ROOT,
                          timeout=120)
    assert (done.returncode, done.stdout.split(), done.stderr) == (0, ["2", "True", "True"], "")
