"""The density core: the grid (ρ*, the holes X_i, Ω_1/Ω_2, the deposit kernel f) and the one
mutable accumulator, the DensityLedger (ρ_k, φ_k, V_k)."""
from .grid import Grid
from .ledger import DensityLedger

__all__ = ["Grid", "DensityLedger"]
