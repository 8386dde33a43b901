"""Real units (DESIGN "Round 3 → Units"): run.step_seconds, agents.speed, agents.sweep_width, run.duration,
each instead of its grid-unit twin. Oracles: the conversions by hand, and a problem in units running exactly
as its grid-unit twin."""
from __future__ import annotations

import numpy as np
import pytest

from ergoplan.errors import ProblemError
from ergoplan.problem import parse_problem

BASE = """
name = "units"
[domain]
lower = [0.0, 0.0]
upper = [200.0, 100.0]
resolution = 1.0
[[components]]
weight = 0.6
mean = [60.0, 50.0]
cov = [[40.0, 0.0], [0.0, 30.0]]
[[components]]
weight = 0.4
mean = [150.0, 40.0]
cov = [[30.0, 5.0], [5.0, 25.0]]
[agents]
start = [[100.0, 80.0], [20.0, 20.0]]
{agents}
[run]
{run}
"""


def problem(agents: str, run: str):
    return parse_problem(BASE.format(agents=agents, run=run), "u.toml")


def test_conversions_by_hand():
    p = problem("speed = 2.5\nsweep_width = 8.0", "step_seconds = 2.0\nduration = 1.5")
    assert p.agents.v_max == 5.0                      # 2.5 m/s × 2 s
    assert p.agents.mass_cov == ((4.0, 0.0), (0.0, 4.0))   # (8/4)²
    assert p.run.steps == 45                          # 1.5 min × 60 / 2 s
    assert p.units.step_seconds == 2.0 and p.units.speed == (2.5, 2.5) and p.units.sweep_width == (8.0, 8.0)
    assert p.units.duration == 1.5 and p.units.minutes(45) == 1.5


def test_duration_floors_to_whole_steps_and_forgives_rounding():
    assert problem("v_max = 3.0", "step_seconds = 7.0\nduration = 0.5").run.steps == 4      # 30 s / 7 s
    # 0.1 min × 60 / 0.2 s is 29.999999999999996 in floating point: 30 steps, not 29
    assert problem("v_max = 3.0", "step_seconds = 0.2\nduration = 0.1").run.steps == 30


def test_per_start_lists():
    p = problem("speed = [4.0, 4.0]\nsweep_width = [8.0, 8.0]", "step_seconds = 1.0\nsteps = 10")
    assert p.agents.v_max == 4.0 and p.units.speed == (4.0, 4.0)
    p = problem("v_max = [3.0, 3.0]\nmass_cov = [[[2.0, 0.0], [0.0, 2.0]], [[2.0, 0.0], [0.0, 2.0]]]", "steps = 10")
    assert p.agents.v_max == 3.0 and p.agents.mass_cov == ((2.0, 0.0), (0.0, 2.0))


@pytest.mark.parametrize("agents, run, field", [
    ("speed = 2.0\nv_max = 3.0", "step_seconds = 1.0", "agents.speed"),
    ("v_max = 3.0\nsweep_width = 4.0\nmass_cov = [[3.0, 0.0], [0.0, 3.0]]", "step_seconds = 1.0", "agents.sweep_width"),
    ("v_max = 3.0", "step_seconds = 1.0\nsteps = 10\nduration = 2.0", "run.duration"),
    ("speed = 2.0", "steps = 10", "agents.speed"),
    ("v_max = 2.0\nsweep_width = 4.0", "steps = 10", "agents.sweep_width"),
    ("v_max = 3.0", "duration = 2.0", "run.duration"),
    ("v_max = 3.0", "step_seconds = 0.0", "run.step_seconds"),
    ("v_max = 3.0", "step_seconds = 1.0\nduration = -1.0", "run.duration"),
    ("v_max = 3.0", "step_seconds = 60.0\nduration = 0.5", "run.duration"),     # shorter than one step
    ("speed = [2.0]", "step_seconds = 1.0", "agents.speed"),                     # one per start: 2 starts
    ("speed = [2.0, -3.0]", "step_seconds = 1.0", "agents.speed[2]"),
    ("v_max = 3.0\naltitude = 40.0", "steps = 10", "agents.altitude"),          # nothing is flown without [geo]
    ("v_max = 3.0\nlaunch = [[7.0, 46.0], [7.1, 46.0]]", "steps = 10", "agents.launch"),
    ("v_max = 3.0", "step_seconds = 1.0\nminutes = 3", "run.minutes"),
])
def test_bad_input_names_the_field(agents, run, field):
    with pytest.raises(ProblemError) as err:
        problem(agents, run)
    assert err.value.field == field, str(err.value)
    assert "\n" not in str(err.value)


def test_units_run_exactly_as_their_grid_unit_twin():
    """speed × step_seconds = v_max and (W/4)²·I = Σ^R: the same mission, the same numbers to the last bit."""
    from ergoplan.options import RunSpec
    from ergoplan.sim import run

    grid_units = problem("v_max = 5.0\nmass_cov = [[4.0, 0.0], [0.0, 4.0]]", "steps = 120")
    real_units = problem("speed = 2.5\nsweep_width = 8.0", "step_seconds = 2.0\nduration = 4.0")
    assert real_units.run.steps == 120
    a = run(grid_units, RunSpec(), progress=False)
    b = run(real_units, RunSpec(), progress=False)
    assert np.array_equal(a.V, b.V) and np.array_equal(a.positions, b.positions)
