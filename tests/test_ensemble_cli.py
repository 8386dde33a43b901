"""``ergoplan compare --ensemble M`` and ``ergoplan report --ensemble M`` through the command line on a
tiny problem: reproducible start sets (run.seed, --seed), serial == Dask, every figure of ensemble.json
recomputed from ensemble.csv, each run re-simulated from its start set, bad input (exit 2, one line,
nothing written), a failing run kept as a row and left out, and the report's ensemble page."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ergoplan.cli import main
from ergoplan.ensemble import read_ensemble_csv, summarize_ensemble
from tests.conftest import TINY_TOML

STEPS = 60
METHODS = "greedy,planned-theorem1,smc"
#: tiny.toml's holes, written out again: (mean, cov), Mahalanobis radius 3 (the default).
HOLES = (((15.0, 20.0), ((9.0, 2.0), (2.0, 6.0))), ((45.0, 15.0), ((6.0, 0.0), (0.0, 8.0))))


def ensemble(tmp: Path, name: str, *flags: str, toml: str = TINY_TOML) -> Path:
    """Run ``compare --ensemble`` on the tiny problem and return its --out folder."""
    src = tmp / f"{name}.toml"
    src.write_text(toml)
    out = tmp / name
    argv = ["compare", str(src), "--steps", str(STEPS), "--agents", "2", "--methods", METHODS,
            "--look-ahead", "off", "--quiet", "--out", str(out), *flags]
    assert main(argv) == 0
    return out


def load(out: Path) -> tuple[dict, bytes]:
    return json.loads((out / "ensemble.json").read_text()), (out / "ensemble.csv").read_bytes()


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ens")
    return tmp, ensemble(tmp, "base", "--ensemble", "3")


def test_same_seed_bit_identical_csv_and_sets(base, capsys):
    tmp, out = base
    again = ensemble(tmp, "again", "--ensemble", "3")
    (doc1, csv1), (doc2, csv2) = load(out), load(again)
    assert csv1 == csv2
    assert doc1["start_sets"] == doc2["start_sets"]
    assert doc1["summary"] == doc2["summary"]
    printed = capsys.readouterr().out
    assert "failed runs: 0 of 9" in printed and "planned-theorem1" in printed


def test_seed_changes_the_sets_and_run_seed_is_the_seed(base):
    tmp, out = base
    doc0, _ = load(out)
    assert doc0["seed"] == 0
    flag = load(ensemble(tmp, "seed7", "--ensemble", "3", "--seed", "7"))[0]
    assert flag["seed"] == 7
    assert not np.allclose(flag["start_sets"], doc0["start_sets"])
    in_file = load(ensemble(tmp, "runseed7", "--ensemble", "3", toml=TINY_TOML.replace("steps = 400",
                                                                                          "steps = 400\nseed = 7")))[0]
    assert in_file["start_sets"] == flag["start_sets"]


def test_csv_layout_and_starts_outside_every_hole(base):
    _, out = base
    doc, raw = load(out)
    lines = raw.decode().splitlines()
    assert lines[0] == "method,set,V_integral,V_final,error"
    assert [ln.split(",")[:2] for ln in lines[1:]] == [[m, str(s)] for s in range(3) for m in METHODS.split(",")]
    sets = np.array(doc["start_sets"])
    assert sets.shape == (3, 2, 2)
    assert np.all((sets >= [0.0, 0.0]) & (sets <= [60.0, 40.0]))
    for mean, cov in HOLES:   # independent of the code's hole test
        d = sets - np.array(mean)
        q = np.einsum("...i,ij,...j->...", d, np.linalg.inv(np.array(cov)), d)
        assert np.all(q > 9.0)
    assert [m["method"] for m in doc["methods"]] == METHODS.split(",")
    assert doc["baseline"] == "greedy" and doc["steps"] == STEPS and doc["agents"] == 2
    assert [m["look_ahead"] for m in doc["methods"]] == [False, False, False]


def test_every_figure_recomputed_from_the_csv(base):
    _, out = base
    doc, raw = load(out)
    rows = read_ensemble_csv(raw)
    again = summarize_ensemble(rows, baseline=doc["baseline"], n_resamples=doc["summary"]["n_resamples"],
                               seed=doc["seed"])
    assert again == doc["summary"]
    # the paired ratio by hand from the CSV's rows
    V = {(r["method"], r["set"]): r["V_integral"] for r in rows}
    planned = next(m for m in doc["summary"]["methods"] if m["method"] == "planned-theorem1")["ratio"]
    assert planned["mean"] == pytest.approx(np.mean([V["planned-theorem1", s] / V["greedy", s] for s in range(3)]),
                                            rel=1e-12)


def test_each_row_is_the_run_from_its_start_set(base):
    """Set 1's greedy row equals a plain simulate() on a problem file that lists set 1's starts."""
    from ergoplan import parse_problem, simulate

    _, out = base
    doc, raw = load(out)
    (a, b) = doc["start_sets"][1]
    toml = TINY_TOML.replace("start = [[30.0, 35.0], [5.0, 5.0], [55.0, 35.0]]",
                             f"start = [[{a[0]!r}, {a[1]!r}], [{b[0]!r}, {b[1]!r}]]")
    trace = simulate(parse_problem(toml, "set1.toml"), schedule="greedy", steps=STEPS)
    row = next(r for r in read_ensemble_csv(raw) if r["method"] == "greedy" and r["set"] == 1)
    assert row["V_integral"] == float(trace.V.sum()) and row["V_final"] == float(trace.V[-1])


def _listing(toml: str, starts) -> str:
    """tiny.toml with its starts replaced by ``starts`` (written as repr: the same floats)."""
    listed = ", ".join(f"[{x!r}, {y!r}]" for x, y in starts)
    return toml.replace("start = [[30.0, 35.0], [5.0, 5.0], [55.0, 35.0]]", f"start = [{listed}]")


def test_split_methods_pair_split_teams_with_the_whole_team_on_the_same_sets(tmp_path):
    """``--methods greedy,greedy-split,planned-theorem1-split``: every row is a plain simulate() of its
    method from its start set, the split rows with ``split=True``, and the split's paired ratio to the
    whole team's greedy is the mean of the rows' quotients."""
    from ergoplan import parse_problem, simulate

    methods = ["greedy", "greedy-split", "planned-theorem1-split"]
    out = ensemble(tmp_path, "split", "--ensemble", "2", "--methods", ",".join(methods))
    doc, raw = load(out)
    assert [(m["method"], m["split"]) for m in doc["methods"]] == list(zip(methods, (False, True, True)))
    V = {(r["method"], r["set"]): r["V_integral"] for r in read_ensemble_csv(raw)}
    runs = {"greedy": {}, "greedy-split": {"split": True},
            "planned-theorem1-split": {"schedule": "planned", "split": True, "look_ahead": False}}
    for s, starts in enumerate(doc["start_sets"]):
        problem = parse_problem(_listing(TINY_TOML, starts), f"set{s}.toml")
        for method, kwargs in runs.items():
            assert V[method, s] == float(simulate(problem, steps=STEPS, **kwargs).V.sum())
    assert any(V["greedy-split", s] != V["greedy", s] for s in range(2))   # the split team ran
    ratio = next(m for m in doc["summary"]["methods"] if m["method"] == "greedy-split")["ratio"]
    assert ratio["mean"] == pytest.approx(np.mean([V["greedy-split", s] / V["greedy", s] for s in range(2)]),
                                          rel=1e-12)


def test_serial_and_dask_give_the_same_csv(base):
    tmp, out = base
    dask = ensemble(tmp, "dask", "--ensemble", "3", "--workers", "2")
    assert load(dask)[1] == load(out)[1]
    assert load(dask)[0]["workers"] == 2


def test_jitter_stays_within_its_radius(tmp_path):
    toml = TINY_TOML + '[ensemble]\nstarts = "jitter"\nradius = 2.5\n'
    doc = load(ensemble(tmp_path, "jit", "--ensemble", "3", toml=toml))[0]
    sets = np.array(doc["start_sets"])
    listed = np.array([[30.0, 35.0], [5.0, 5.0]])
    assert doc["starts"] == "jitter" and doc["radius"] == 2.5
    assert np.all(np.linalg.norm(sets - listed, axis=-1) <= 2.5)
    assert not np.allclose(sets, listed)


@pytest.mark.parametrize("flags, toml, names", [
    (["--ensemble", "0"], TINY_TOML, "--ensemble"),
    (["--ensemble", "-2"], TINY_TOML, "--ensemble"),
    (["--ensemble", "2.5"], TINY_TOML, "--ensemble"),
    (["--ensemble", "many"], TINY_TOML, "--ensemble"),
    (["--ensemble", "2", "--seed", "-1"], TINY_TOML, "--seed"),
    (["--seed", "3"], TINY_TOML, "--seed"),
    (["--ensemble", "2", "--methods", "greedy,nope"], TINY_TOML, "--methods"),
    (["--ensemble", "2", "--methods", "smc"], TINY_TOML, "--methods"),
    (["--ensemble", "2", "--methods", "smc-split"], TINY_TOML, "--methods"),
    (["--ensemble", "2", "--methods", "greedy,greedy-split", "--split", "on"], TINY_TOML, "--split"),
    (["--ensemble", "2"], TINY_TOML + "[holes]\nradius = 40.0\n", "ensemble.starts"),
    (["--ensemble", "2"], TINY_TOML + '[ensemble]\nstarts = "jitter"\nradius = 0.0\n', "ensemble.radius"),
    (["--ensemble", "2"], TINY_TOML + '[ensemble]\nstarts = "jitter"\nradius = -1.0\n', "ensemble.radius"),
    (["--ensemble", "2"], TINY_TOML + '[ensemble]\nstarts = "jitter"\n', "ensemble.radius"),
])
def test_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, flags, toml, names):
    src = tmp_path / "p.toml"
    src.write_text(toml)
    out = tmp_path / "out"
    code = main(["compare", str(src), "--steps", str(STEPS), "--quiet", "--out", str(out), *flags])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and names in err and "Traceback" not in err
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.toml"]


def test_a_failing_run_is_a_row_with_its_error_and_left_out(tmp_path, monkeypatch, capsys):
    import ergoplan.sim as sim

    real = sim.run

    def flaky(problem, spec, **options):
        if spec.method == "smc" and np.allclose(problem.agents.start, doc_sets[1]):
            raise RuntimeError("injected failure")
        return real(problem, spec, **options)

    from ergoplan.compare import draw_ensemble
    from ergoplan.problem import parse_problem
    doc_sets = draw_ensemble(parse_problem(TINY_TOML, "t.toml"), 3, 0, 2)
    monkeypatch.setattr(sim, "run", flaky)
    doc, raw = load(ensemble(tmp_path, "flaky", "--ensemble", "3"))
    rows = read_ensemble_csv(raw)
    bad = [r for r in rows if r["error"]]
    assert [(r["method"], r["set"]) for r in bad] == [("smc", 1)]
    assert bad[0]["error"] == "RuntimeError: injected failure" and bad[0]["V_integral"] is None
    smc = next(m for m in doc["summary"]["methods"] if m["method"] == "smc")
    assert smc["n"] == 2 and smc["n_failed"] == 1 and smc["failed_sets"] == [1] and smc["ratio"]["n"] == 2
    assert doc["summary"]["n_failed"] == 1
    assert "failed runs: 1 of 9" in capsys.readouterr().out
    assert summarize_ensemble(rows, seed=0) == doc["summary"]


@pytest.mark.early
def test_report_ensemble_page(tmp_path):
    pypdf = pytest.importorskip("pypdf")
    from ergoplan.report import build_report
    from tests.test_report import TINY

    src = tmp_path / "tiny.toml"
    src.write_text(TINY)
    texts = {}
    for name, ens in (("plain", None), ("ens", 2)):
        info = build_report(src, tmp_path / f"{name}.pdf", steps=STEPS, workers=1, methods=("greedy", "smc"),
                            log=None, ensemble=ens)
        texts[name] = [" ".join(p.extract_text().split()) for p in pypdf.PdfReader(info.path).pages]
    assert len(texts["ens"]) == len(texts["plain"]) + 1
    assert not any("Ensemble - every method" in t for t in texts["plain"])
    page = next(t for t in texts["ens"] if "Ensemble - every method on 2 start sets" in t)
    assert "paired ratio to greedy" in page and "SMC peer (Fourier)" in page
    assert "measured over 2 random start sets" in texts["ens"][-1]
    assert "not measured: no planned method" in texts["ens"][-1]
    doc = json.loads((tmp_path / "ens_runs" / "ensemble" / "ensemble.json").read_text())
    rows = read_ensemble_csv((tmp_path / "ens_runs" / "ensemble" / "ensemble.csv").read_bytes())
    assert summarize_ensemble(rows, seed=doc["seed"]) == doc["summary"]
    assert len(rows) == 4 and doc["agents"] == 3
