"""The problem model: the paper scenario read exactly, and validation naming file and field."""
from __future__ import annotations

import pytest

from ergoplan.errors import ProblemError
from ergoplan.problem import load_problem, parse_problem


def test_paper_scenario_is_section_vi(paper_problem):
    p = paper_problem
    assert p.weights.tolist() == [0.3, 0.2, 0.4, 0.1]
    assert p.means.tolist() == [[120, 320], [80, 100], [300, 120], [320, 320]]
    assert p.covs.tolist() == [[[25, 0], [0, 15]], [[15, 0], [0, 20]], [[20, 0], [0, 20]], [[10, 0], [0, 15]]]
    assert p.starts(3).tolist() == [[180, 175], [200, 300], [300, 200]]
    assert len(p.agents.start) == 8
    assert p.agents.v_max == 10 and p.agents.mass_cov == ((3, 0), (0, 3))
    assert p.run.steps == 10000 and p.domain.shape == (400, 400)


def test_problems_folder_is_all_valid():
    from conftest import PROBLEMS
    files = sorted(PROBLEMS.glob("*.toml"))
    assert len(files) >= 2
    for f in files:
        if not f.name.endswith(".sweep.toml"):
            load_problem(f)


def test_defaults_fill_optional_tables(tiny_problem):
    assert tiny_problem.holes.radius == 3.0
    assert (tiny_problem.greedy.beta, tiny_problem.greedy.gamma) == (0.05, 0.3)


def test_frozen(tiny_problem):
    with pytest.raises(AttributeError):
        tiny_problem.name = "x"


@pytest.mark.parametrize("edit, field", [
    (("weight = 0.6", "weight = 0.7"), "components.weight"),
    (("cov = [[9.0, 2.0], [2.0, 6.0]]", "cov = [[9.0, 2.0], [1.0, 6.0]]"), "components[1].cov"),
    (("cov = [[9.0, 2.0], [2.0, 6.0]]", "cov = [[1.0, 3.0], [3.0, 1.0]]"), "components[1].cov"),
    (("v_max = 3.0", "v_max = 0.0"), "agents.v_max"),
    (("v_max = 3.0", "v_max = nan"), "agents.v_max"),
    (("v_max = 3.0", "v_max = 7e-5"), "agents.v_max"),     # a 60 x 40 domain crossed in over 10⁶ steps
    (("mass_cov = [[1.5, 0.0], [0.0, 1.5]]", "mass_cov = [[3601.0, 0.0], [0.0, 1.0]]"), "agents.mass_cov"),  # σ > 60
    (("mean = [15.0, 20.0]", "mean = [15.0, 20.0, 1.0]"), "components[1].mean"),
    (("mean = [15.0, 20.0]", "mean = [75.0, 20.0]"), "components[1].mean"),
    (("[[55.0, 35.0]]".replace("[[", "[").replace("]]", "]"), "[55.0, 41.0]"), "agents.start[3]"),
    (("resolution = 1.0", "resolution = 1.0\ncolour = 3"), "domain.colour"),
    (("upper = [60.0, 40.0]", "upper = [-60.0, 40.0]"), "domain.upper[0]"),
    (("steps = 400", "steps = -4"), "run.steps"),
    (("cov = [[9.0, 2.0], [2.0, 6.0]]", "cov = [[1e300, 0.0], [0.0, 1e300]]"), "components[1].cov"),   # det = inf
    (("cov = [[9.0, 2.0], [2.0, 6.0]]", "cov = [[1e300, 1e300], [1e300, 1e300]]"), "components[1].cov"),
])
@pytest.mark.filterwarnings("error")   # and no numpy warning before the one line
def test_bad_fields_are_named(tiny_toml, edit, field):
    old, new = edit
    assert old in tiny_toml
    with pytest.raises(ProblemError) as err:
        parse_problem(tiny_toml.replace(old, new), "bad.toml")
    assert err.value.field == field
    assert str(err.value).startswith("bad.toml: " + field)
    assert "\n" not in str(err.value)


def test_not_toml_and_not_text():
    with pytest.raises(ProblemError, match="not valid TOML"):
        parse_problem("[domain\n", "x.toml")
    with pytest.raises(ProblemError, match="not UTF-8"):
        parse_problem(b"\xff\xfe\x00", "x.toml")
    with pytest.raises(ProblemError, match="empty"):
        parse_problem("", "x.toml")


def test_missing_file(tmp_path):
    with pytest.raises(ProblemError, match="no such file"):
        load_problem(tmp_path / "nope.toml")


def test_default_team_is_agents_team_else_every_start(paper_problem, tiny_toml):
    from ergoplan.resources import resolve_agents
    assert paper_problem.team_size == 3 and resolve_agents(paper_problem, None) == 3
    assert resolve_agents(paper_problem, 8) == 8
    assert parse_problem(tiny_toml, "t").team_size == 3  # no team: all three starts
    two = parse_problem(tiny_toml.replace("v_max = 3.0", "v_max = 3.0\nteam = 2"), "t")
    assert two.team_size == 2
    with pytest.raises(ProblemError, match="agents.team: found 4, but agents.start lists only 3"):
        parse_problem(tiny_toml.replace("v_max = 3.0", "v_max = 3.0\nteam = 4"), "t")
