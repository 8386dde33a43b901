"""The planner's settings: the sequential QP's solver options and the model's calibration, one frozen
dataclass validated on construction (the look-ahead's are ``schedule.rollout.LookAheadSettings``)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PlanSettings:
    """Solver and model settings of the planned schedule.

    Solver: ``quad`` dwell sub-intervals per visit in the QP's quadrature; ``eps`` OSQP's eps_abs =
    eps_rel for final solves, ``search_eps`` while searching orders and visit counts; ``prox`` the
    proximal weight of the sequential QP (per step², objective in steps × mass); ``sqp_iterations`` /
    ``search_iterations`` the most sequential-QP iterations for the final plan / per search candidate;
    ``stall`` stop once an iteration gains less than this fraction of the objective; ``margin`` Theorem
    1 is planned as h′ ≥ bound + margin (steps); ``max_visits`` the most visits a plan may hold.

    Model: ``eta_prior_weight`` steps of pseudo-observation behind the geometric prior of the fill
    efficiency η_i. ``overfill_weight`` c (0 = off, the default) and ``overfill_share`` δ: price a
    departure above (1+δ)·share at c·ln((K+1)/(k+1)) per team-step unit of excess — the excess the
    in-hole law spreads unlike ρ*, which the region bound does not see.
    """

    quad: int = 1
    eps: float = 1e-5
    search_eps: float = 1e-4
    prox: float = 1e-3
    sqp_iterations: int = 12
    search_iterations: int = 2
    stall: float = 1e-3
    margin: float = 1.0
    max_visits: int = 64
    eta_prior_weight: float = 20.0
    overfill_share: float = 0.05
    overfill_weight: float = 0.0

    def __post_init__(self):
        if self.quad < 1 or self.sqp_iterations < 1 or self.search_iterations < 1 or self.max_visits < 1:
            raise ValueError("quad, sqp_iterations, search_iterations and max_visits must be >= 1")
