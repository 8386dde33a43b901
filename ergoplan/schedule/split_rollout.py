"""The planned split's look-ahead: whether a floater's move the plan wants now is better made now or
held a while, decided by simulating each choice on a clone of the mission.

The whole team's look-ahead (``rollout``) simulates every candidate dwell to the end of the run at each
arrival. A split team's events — one agent's departure — come about ten times as often, so this one
looks a finite ``rollout_window`` ahead: when the plan (``PlannedSplitSchedule.plan``) moves agents at
step k, it simulates W steps of "move now" and of "nobody leaves for d steps, then the plan" for each d
of ``rollout_holds``, each continued by the plain plan, and takes the lowest Σ V_k over the window
(every candidate shares the steps before k, so this is the lowest Σ_{0..k+W} V_k; "now" wins ties).
While a hold runs, the schedule moves no one; when it ends, the plan decides again, and so does the
look-ahead.

Each simulation's plan is a copy of the schedule's state with its own fresh allocation QP: OSQP's warm
start carries the solver's history, so sharing the run's solver would make the run depend on which
simulations ran in this process (serial) and which in a forked worker. The run's own solver is only
ever touched by the run. Active only with a motion that keeps no state between steps (the paper's
laws); the MPC's numbers never see it. Clones are ``ergoplan.sim.mission.Mission`` objects handed over
by the loop.
"""
from __future__ import annotations

import functools
import time
from dataclasses import dataclass

from .rollout import Simulations


@dataclass(frozen=True)
class SplitLookAheadSettings:
    """The split look-ahead's settings (``schedule_options`` of ``simulate`` with ``split=True``).

    ``rollout`` on/off; ``rollout_window`` W (steps simulated per candidate; at most to the horizon);
    ``rollout_holds`` the hold lengths d (steps) tried against "move now"; ``rollout_workers`` forked
    processes (None: one per core; serial where forking is unsafe, see ``parallel.fork_workers``) — the
    same numbers either way.

    The defaults W = 4,000 and d = 30 / 80 / 200 / 400 were chosen on the paper scenario against a shorter
    window and one to the horizon (the README's measured figures)."""

    rollout: bool = True
    rollout_window: int = 4000
    rollout_holds: tuple = (30, 80, 200, 400)
    rollout_workers: int | None = None

    def __post_init__(self):
        object.__setattr__(self, "rollout_holds", tuple(int(d) for d in self.rollout_holds))
        if self.rollout_window < 1:
            raise ValueError(f"rollout_window must be >= 1, got {self.rollout_window}")
        if any(d < 1 for d in self.rollout_holds):
            raise ValueError(f"rollout_holds must be steps >= 1, got {self.rollout_holds}")
        if self.rollout_workers is not None and self.rollout_workers < 1:
            raise ValueError(f"rollout_workers must be None or >= 1, got {self.rollout_workers}")


def simulate_window(mission, plan, first, hold_until: int, end: int) -> tuple[float, int]:
    """Advance ``mission`` (a clone, at the decision's step k0) to step ``end``: ``first`` (``{agent:
    Departure}``, possibly empty) at step k0, no one leaving before ``hold_until``, then ``plan`` (a
    plain split plan) decides. Returns (Σ_{0..end} V_k, steps simulated)."""
    k0 = mission.k
    while mission.k < end:
        mission.check_interrupt()
        if mission.k == k0:
            leave = first
        elif mission.k < hold_until:
            leave = {}
        else:
            leave = plan.decide(mission.k, mission.ledger, mission.tracker)
        mission.advance(leave)
    return mission.V_sum, mission.k - k0


class SplitLookAhead:
    """The split look-ahead's choices over one run (see the module docstring)."""

    def __init__(self, settings: SplitLookAheadSettings, horizon: int):
        self.settings, self.horizon = settings, int(horizon)
        self.mission = None               # the run's Mission, once ``attach`` found it can be cloned
        self.simulations = Simulations(settings.rollout_workers)
        self.hold_until = -1              # no one leaves before this step (a hold the look-ahead chose)
        self.seconds = 0.0
        self.choices: list[dict] = []     # per decision: k, the hold chosen (0: now), every candidate's value

    @property
    def active(self) -> bool:
        return self.mission is not None

    def attach(self, mission, has_floaters: bool) -> bool:
        """Use ``mission`` if the look-ahead is on, its motion keeps no state and some agent floats."""
        usable = self.settings.rollout and not mission.mover.stateful and has_floaters
        self.mission = mission if usable else None
        return self.active

    def decide(self, schedule, k: int, ledger, tracker) -> dict:
        """The run's departures at step k: the plan's, made now or held by the best simulated choice."""
        if k < self.hold_until:
            return {}
        before = schedule.state()
        moves = schedule.plan(k, ledger, tracker)
        end = min(self.horizon, k + self.settings.rollout_window)
        holds = [d for d in self.settings.rollout_holds if k + d < end]
        if not moves or not holds:
            return moves
        t0 = time.perf_counter()
        after = schedule.state()
        tasks = [functools.partial(self._simulate, schedule.plain(after), moves, k, end)]
        tasks += [functools.partial(self._simulate, schedule.plain(before), {}, k + d, end) for d in holds]
        values = self.simulations.evaluate(tasks, self.mission.interrupt)
        best = min(range(len(values)), key=lambda i: (values[i], i))   # "now" (index 0) wins ties
        hold = 0 if best == 0 else holds[best - 1]
        self.choices.append({"k": int(k), "hold": int(hold), "window_end": int(end),
                             "values": {str(d): v for d, v in zip([0, *holds], values)}})
        self.seconds += time.perf_counter() - t0
        if hold == 0:
            return moves
        schedule.restore(before)
        self.hold_until = k + hold
        return {}

    def _simulate(self, plan, first, hold_until: int, end: int) -> tuple[float, int]:
        """One candidate on a clone of the run, made where it runs (in the worker, when forked)."""
        return simulate_window(self.mission.clone(), plan, first, hold_until, end)

    def stats(self) -> dict:
        return {
            "plan_split_rollout": self.active,
            "plan_split_rollout_decisions": len(self.choices),
            "plan_split_rollout_held": sum(1 for c in self.choices if c["hold"]),
            **self.simulations.stats("plan_split_rollout"),
            "plan_split_rollout_seconds": self.seconds,
            "plan_split_rollout_choices": self.choices,
        }
