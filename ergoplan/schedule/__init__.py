"""Schedules: which hole the team targets and when it leaves."""
