"""``ergoplan sweep``: expansion of the grids, validation through the CLI, and a 2-worker Dask sweep
compared bit for bit with serial runs (in-process ``simulate`` and the ``ergoplan run`` command)."""
from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ergoplan import load_problem, simulate
from ergoplan.cli import main
from ergoplan.options import RunSpec
from ergoplan.sweep import SweepRun, load_sweep, run_sweep
from conftest import SWEEP_TOML  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

TINY = SWEEP_TOML
# valid, but a grid of 6000 x 6000 cells: refused at run time (ResourceError), so its row fails
HUGE = TINY.replace("resolution = 1.0", "resolution = 0.01").replace('"tiny-sweep"', '"huge"')

STEPS = 120
SWEEP = f"""
problem = "tiny.toml"
steps = {STEPS}
[[grid]]
agents = [1, 2]
schedule = ["greedy"]
motion = ["paper", "smc"]
law = ["nearest", "combined"]
[[grid]]
problem = ["huge.toml"]
agents = [1]
"""


@pytest.fixture
def files(tmp_path):
    (tmp_path / "tiny.toml").write_text(TINY)
    (tmp_path / "huge.toml").write_text(HUGE)
    (tmp_path / "s.sweep.toml").write_text(SWEEP)
    return tmp_path


def write_sweep(tmp_path, text: str, name="bad.sweep.toml") -> Path:
    (tmp_path / "tiny.toml").write_text(TINY)
    (tmp_path / "sub").mkdir(exist_ok=True)
    (tmp_path / "sub" / "tiny.toml").write_text(TINY)
    path = tmp_path / name
    path.write_text(text)
    return path


# ---------------------------------------------------------------------------------------------
def test_grids_expand_to_the_hand_listed_runs(tmp_path):
    path = write_sweep(tmp_path, """
problem = "tiny.toml"
[[grid]]
agents = [1, 3]
schedule = ["greedy", "planned"]
motion = ["paper", "smc"]
law = ["nearest", "combined"]
mode = ["theorem1", "free"]
[[grid]]            # overlaps the first block: kept once
agents = [3]
law = ["combined"]
[[grid]]            # all defaults: every start, greedy, paper, combined
""")
    sweep = load_sweep(path)
    got = [(r.spec.agents, r.spec.schedule, r.spec.motion, r.spec.law, r.spec.mode, r.spec.steps) for r in sweep.runs]
    want = []
    for n in (1, 3):   # the first block, in its order: motion → schedule → law → mode, per agents value
        want += [(n, "greedy", "paper", "nearest", None, 500), (n, "greedy", "paper", "combined", None, 500),
                 (n, "planned", "paper", "nearest", "theorem1", 500), (n, "planned", "paper", "nearest", "free", 500),
                 (n, "planned", "paper", "combined", "theorem1", 500), (n, "planned", "paper", "combined", "free", 500),
                 (n, "none", "smc", None, None, 500)]
    assert got == want  # the two later blocks add nothing: N=3 greedy/paper/combined is already there
    names = [r.name for r in sweep.runs]
    assert len(set(names)) == len(names)
    assert "tiny-N3-smc" in names and "tiny-N1-planned-free-paper-nearest" in names


def test_fig4_sweep_file_lists_the_papers_runs_plus_planned_and_smc():
    sweep = load_sweep(ROOT / "problems" / "paper_fig4.sweep.toml")
    got = {(r.spec.agents, r.spec.schedule, r.spec.motion, r.spec.law) for r in sweep.runs}
    fig4 = {(1, "greedy", "paper", "nearest"), (1, "greedy", "paper", "combined"),
            (3, "greedy", "paper", "combined"), (5, "greedy", "paper", "combined"),
            (8, "greedy", "paper", "combined")}
    extra = {(n, "planned", "paper", "combined") for n in (1, 3, 5, 8)} | {(n, "none", "smc", None) for n in (1, 3, 5, 8)}
    assert got == fig4 | extra and len(sweep.runs) == len(got)
    assert {r.spec.steps for r in sweep.runs} == {10000}


def _check_against_serial(out: Path, expected: dict):
    doc = json.loads((out / "sweep.json").read_text())
    rows = {r["name"]: r for r in doc["runs"]}
    assert list(rows) == [spec.name for spec in expected]
    for spec, trace in expected.items():
        row = rows[spec.name]
        if trace is None:
            continue
        data = np.load(out / "runs" / spec.name / "trace.npz")
        assert np.array_equal(data["V"], trace.V)                      # bit-identical
        assert np.array_equal(data["positions"], trace.positions)
        assert row["V_integral"] == float(trace.V.sum()) and row["V_final"] == float(trace.V[-1])
        assert (row["agents"], row["steps"], row["motion"]) == (spec.spec.agents, STEPS, spec.spec.motion)
        assert "error" not in row
        summary = json.loads((out / "runs" / spec.name / "summary.json").read_text())
        assert summary["V_integral"] == row["V_integral"] and row["n_visits"] == len(summary["visits"])
    failed = [r for r in doc["runs"] if "error" in r]
    assert [r["name"] for r in failed] == ["huge-N1-greedy-paper-combined"]
    assert failed[0]["error_type"] == "ResourceError" and "domain.resolution" in failed[0]["error"]
    assert not (out / "runs" / failed[0]["name"]).exists()
    # the CSV is the same table
    with open(out / "sweep.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert [r["name"] for r in table] == list(rows)
    for r in table:
        j = rows[r["name"]]
        assert r["error"] == j.get("error", "")
        if "V_integral" in j:
            assert float(r["V_integral"]) == j["V_integral"] and int(r["agents"]) == j["agents"]
            assert r["law"] == (j["law"] or "")
    return doc


def test_sweep_on_two_workers_equals_serial_runs(files):
    tiny = load_problem(files / "tiny.toml")
    specs = load_sweep(files / "s.sweep.toml").runs
    assert len(specs) == 7  # 2 agents x (2 laws + smc) + the huge problem's one run
    expected = {}
    for spec in specs:
        if spec.problem_file == "huge.toml":
            expected[spec] = None
            continue
        expected[spec] = simulate(tiny, schedule=spec.spec.schedule, motion=spec.spec.motion, law=spec.spec.law or "combined",
                                  agents=spec.spec.agents, steps=STEPS, progress=False)

    result = run_sweep(files / "s.sweep.toml", files / "dask", workers=2, progress=False)
    assert result["workers"] == 2
    dask_doc = _check_against_serial(files / "dask", expected)

    serial = run_sweep(files / "s.sweep.toml", files / "serial", progress=False)
    serial_doc = _check_against_serial(files / "serial", expected)
    for a, b in zip(dask_doc["runs"], serial_doc["runs"]):
        assert {k: v for k, v in a.items() if k != "wall_seconds"} == {k: v for k, v in b.items() if k != "wall_seconds"}
    assert serial["runs"] == serial_doc["runs"]

    # and the `ergoplan run` command gives the same V for one run of each motion
    for name, flags in [("tiny-N2-smc", ["--motion", "smc"]),
                        ("tiny-N1-greedy-paper-nearest", ["--law", "nearest", "--agents", "1"])]:
        if "--agents" not in flags:
            flags += ["--agents", "2"]
        subprocess.run([sys.executable, "-m", "ergoplan", "run", str(files / "tiny.toml"), "--steps", str(STEPS),
                        "--quiet", "--out", str(files / name), *flags], check=True, capture_output=True)
        assert np.array_equal(np.load(files / name / "trace.npz")["V"], np.load(files / "dask" / "runs" / name / "trace.npz")["V"])


def test_sweep_through_an_existing_scheduler(files):
    import logging

    from distributed import LocalCluster

    (files / "one.sweep.toml").write_text('problem = "tiny.toml"\nsteps = 60\n[grid]\nagents = [2]\nmotion = ["smc", "paper"]\n')
    tiny = load_problem(files / "tiny.toml")
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, silence_logs=logging.ERROR) as cluster:
        doc = run_sweep(files / "one.sweep.toml", files / "out", scheduler=cluster.scheduler_address, progress=False)
    assert [r["name"] for r in doc["runs"]] == ["tiny-N2-smc", "tiny-N2-greedy-paper-combined"]
    for row, motion in zip(doc["runs"], ["smc", "paper"]):
        trace = simulate(tiny, motion=motion, agents=2, steps=60, progress=False)
        assert np.array_equal(np.load(files / "out" / "runs" / row["name"] / "trace.npz")["V"], trace.V)


def test_a_failing_run_is_reported_in_its_row_and_the_others_finish(files, monkeypatch, capsys):
    # serial, in-process: a run whose simulation raises an internal error mid-sweep
    import ergoplan.sim.loop as simulator   # sim.run calls the loop's simulate

    real = simulator.simulate

    def flaky(problem, **kw):
        if kw.get("law") == "nearest" and kw.get("agents") == 2:
            raise ZeroDivisionError("float division by zero")
        return real(problem, **kw)

    monkeypatch.setattr(simulator, "simulate", flaky)
    rc = main(["sweep", str(files / "s.sweep.toml"), "--out", str(files / "o")])
    assert rc == 0
    out = capsys.readouterr()
    assert "sweep: 7 runs, 2 failed" in out.out
    rows = json.loads((files / "o" / "sweep.json").read_text())["runs"]
    bad = {r["name"]: r for r in rows if "error" in r}
    assert set(bad) == {"tiny-N2-greedy-paper-nearest", "huge-N1-greedy-paper-combined"}
    assert bad["tiny-N2-greedy-paper-nearest"]["error"] == "ZeroDivisionError: float division by zero"
    assert sum("V_integral" in r for r in rows) == 5


def test_progress_bar_counts_finished_runs(files, capsys):
    (files / "two.sweep.toml").write_text('problem = "tiny.toml"\nsteps = 20\n[grid]\nagents = [1, 2]\n')
    run_sweep(files / "two.sweep.toml", files / "p", progress=True)
    err = capsys.readouterr().err
    assert "2/2" in err and "run" in err


# -- validation: one line, exit 2, naming the sweep file and the field -------------------------------
BAD = [
    ('problem = "tiny.toml"\ncolour = 3\n[grid]\n', "colour: unknown key"),
    ('problem = "tiny.toml"\n[grid]\nlaw = ["fastest"]\n', "grid.law[1]: found the string 'fastest', expected one of nearest, gradient, combined"),
    ('problem = "tiny.toml"\n[grid]\nagents = [1, 4]\n', "grid.agents[2]: found 4, but tiny.toml lists only 3 starts"),
    ('problem = "tiny.toml"\n[grid]\nagents = 3\n', "grid.agents: found 3, expected a non-empty list"),
    ('problem = "tiny.toml"\n[grid]\nagents = []\n', "grid.agents: found [], expected a non-empty list"),
    ('problem = "tiny.toml"\n[grid]\nagents = [1.5]\n', "grid.agents[1]: found 1.5, expected an integer >= 1"),
    ('problem = "tiny.toml"\n[grid]\nmotion = ["smc", "smc"]\n', "grid.motion[2]: found the string 'smc' a second time"),
    ('problem = "tiny.toml"\nsteps = 0\n[grid]\n', "steps: found 0, expected an integer >= 1"),
    ('problem = "tiny.toml"\nsteps = "many"\n[grid]\n', "steps: found the string 'many', expected an integer"),
    ('problem = "nowhere.toml"\n[grid]\n', "problem: found 'nowhere.toml': no such file"),
    ('problem = 7\n[grid]\n', "problem: found 7, expected the path of a problem file"),
    ('[grid]\nagents = [1]\n', "problem: missing"),
    ('problem = "tiny.toml"\n', "grid: missing"),
    ('problem = "tiny.toml"\ngrid = [1, 2]\n', "grid: found [1, 2], expected a [grid] table"),
    ('problem = "tiny.toml"\n[[grid]]\n[[grid]]\nschedule = ["random"]\n', "grid[2].schedule[1]: found the string 'random'"),
    ('problem = "tiny.toml"\n[[grid]]\nshape = 1\n', "grid[1].shape: unknown key"),
    ('problem = "tiny.toml"\n[grid\n', "not valid TOML"),
    ('', "empty file"),
    ('problem = "tiny.toml"\n[grid]\nproblem = ["tiny.toml", "sub/tiny.toml"]\n', "share the name 'tiny'"),
]


@pytest.mark.parametrize("text, message", BAD)
def test_bad_sweep_files_exit_2_with_one_line(tmp_path, capsys, text, message):
    path = write_sweep(tmp_path, text)
    assert main(["sweep", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"ergoplan: {path}: ")
    assert message in err
    assert not (tmp_path / "o").exists()


def test_a_bad_problem_named_by_a_sweep_is_reported_with_its_own_file_and_field(tmp_path, capsys):
    path = write_sweep(tmp_path, 'problem = "tiny.toml"\n[grid]\nproblem = ["broken.toml"]\n')
    (tmp_path / "broken.toml").write_text(TINY.replace("v_max = 2.0", "v_max = -2.0"))
    assert main(["sweep", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err == f"ergoplan: {tmp_path / 'broken.toml'}: agents.v_max: found -2, expected a number > 0\n"


@pytest.mark.parametrize("args, message", [
    (["{sweep}", "--agents", "3"], "ergoplan: --agents: unknown for 'ergoplan sweep'"),
    (["{sweep}", "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], "not allowed with argument"),
    (["{sweep}", "--scheduler", "nonsense:://x"], "--scheduler: cannot connect to 'nonsense:://x'"),
    (["{bad}"], "grid.law[1]: found the string 'fastest'"),
])
def test_cli_subprocess_exit_2_one_line(tmp_path, args, message):
    bad = write_sweep(tmp_path, 'problem = "tiny.toml"\n[grid]\nlaw = ["fastest"]\n')
    good = write_sweep(tmp_path, 'problem = "tiny.toml"\nsteps = 5\n[grid]\n', name="good.sweep.toml")
    argv = [a.format(sweep=good, bad=bad) for a in args]
    proc = subprocess.run([sys.executable, "-m", "ergoplan", "sweep", *argv, "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("ergoplan: ")
    assert message in proc.stderr and proc.stdout == ""


def test_runspec_names_are_the_run_folders():
    run = SweepRun("problems/paper_4holes.toml", RunSpec("planned", "paper", "combined", "free", agents=3, steps=10000))
    assert run.name == "paper_4holes-N3-planned-free-paper-combined"
    assert SweepRun("p.toml", RunSpec("greedy", "smc", "nearest", agents=8, steps=10)).name == "p-N8-smc"
