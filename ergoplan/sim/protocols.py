"""What the loop asks of a schedule and of a motion. Both read the ledger; neither deposits.

A schedule picks the first hole and at every step says stay (None) or leave (a Departure); one that
looks ahead is handed the mission at step 0 (``attach``) to simulate clones of it. A motion gives the
next positions, never more than v_max from the last; one that keeps state between steps (warm starts)
says so (``stateful``) and is then never cloned. Both may report method figures for summary.json
(``stats``).

Optional, looked up with ``hasattr``/``getattr``: a schedule's ``stay(k, ledger, tracker)`` — how many
steps it will surely stay from step k — and a motion's ``steps(…)`` — that many whole-team steps in one
compiled call — let ``Mission.advance_decided`` skip the per-step loop (paper laws, no zones); a
motion's ``close()`` is called once when the run ends, also by an error or an interrupt (worker
processes it started), before its ``stats()``.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np


class Schedule(Protocol):
    name: str

    def first_hole(self, ledger, positions: np.ndarray) -> int:
        """The 1-based hole of the first visit, read at step 0."""

    def decide(self, k: int, ledger, tracker):
        """At step k: None to stay, or a ``schedule.base.Departure`` (leave now, for its hole)."""

    def attach(self, mission) -> None:
        """Step 0: the mission this schedule runs in (a look-ahead clones it); may do nothing."""

    def stats(self) -> dict:
        """Method figures for summary.json (``plan_*``…); may be empty."""


class Motion(Protocol):
    name: str
    stateful: bool   # keeps state between steps: a mission using it cannot be cloned

    def step(self, ledger, positions: np.ndarray, in_hole: np.ndarray, target: int) -> np.ndarray:
        """positions[k+1] (N, 2) from positions[k], each move at most v_max (grid units)."""

    def stats(self) -> dict:
        """Method figures for summary.json (``mpc_*``…); may be empty."""
