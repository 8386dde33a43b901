"""The mission loop: the visit bookkeeping (visits), the state one step changes (mission) and the loop
that drives schedule → motion → ledger (loop)."""
from .loop import run, simulate

__all__ = ["run", "simulate"]
