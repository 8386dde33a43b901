"""The vocabulary every command shares: the schedules, motions, laws and planned modes, and the one
``RunSpec`` (a run's arguments) that run, compare, sweep, report and animate all build and execute."""
from __future__ import annotations

from dataclasses import dataclass

SCHEDULES = ("greedy", "planned", "none")
MOTIONS = ("paper", "mpc", "smc")
LAWS = ("nearest", "gradient", "combined")
MODES = ("theorem1", "free")
