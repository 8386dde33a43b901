"""Schedules: which hole the team targets and when it leaves. ``greedy`` is Algorithm 1; ``planned``
executes the plan that ``plan`` solves, with the look-ahead of ``rollout``; ``base`` (departures, eq. 15)
and ``tours`` (cyclic orders) are shared."""
