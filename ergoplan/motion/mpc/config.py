"""MPCConfig: the team MPC's settings that fix the NLP's structure, validated on construction."""
from __future__ import annotations

from dataclasses import dataclass

from ...options import MPC_OBJECTIVES


@dataclass(frozen=True)
class MPCConfig:
    """Everything the NLP's structure depends on.

    horizon: H (steps); separation: minimum distance between agents (grid units, 0 = off);
    control_weight: λ (units of one deposit's cost); trust_radius: Δ (grid units); seed_radius: the seed's
    candidate cells lie within this distance of the target hole's mean (grid units; 0 = the circle
    enclosing the hole plus the deposit window, ``[mpc] window`` of the problem); solver: "sqp"
    (sqpmethod + osqp, ipopt when it fails) or "ipopt"; max_iter: solver iterations per solve after a fresh
    initial guess (the best step or the seed); warm_iter: the sqp solver's iterations after the shifted
    previous solution (its warm start is close: one SQP iteration there, ``max_iter`` rounded up to whole
    calls of ``warm_iter`` after a fresh guess; ``warm_iter = max_iter`` is one call of max_iter iterations
    either way); polish: osqp's polishing of each QP (off: the QP's own solution to eps_abs = eps_rel = 1e-5);
    best_every_step: try the best single step (see ``MPCMotion._initial_guess``) at every solve; off, only
    where the shifted previous solution is not there or the seed is tried (the shifted plan deposits into
    surplus, or every ``seed_every`` steps); seed_every:
    try the deficit seed at least every this many solves (0 = only when the plan needs it); solve_every:
    steps per solve — after an accepted solve the next ``solve_every − 1`` steps fly that plan's next
    controls open loop (1, the default: a solve at every step; see ``MPCMotion._open_loop``); shortcut: skip
    the solver in far transit; lookahead: value deposits over their memory until the hole's next visit
    (see ``MPCMotion._counts``), not only at the horizon's counts. zone_slots: half-plane constraints
    per agent and stage against that many nearest convex pieces of the no-go zones (0 = none: a
    problem without zones gets exactly the NLP it had before); zone_margin: how far every planned
    position stays from a zone's supporting line (grid units, > 0 with zone slots). objective: the
    stage cost's map — "ergodic" (c̃, the change of V one deposit makes: the paper's objective) or "pos"
    (minus the detection a full-speed sweep there adds, under the random-search law, relative to a sweep
    over fresh ground of the grid's peak ρ*, times the stage's ‖u‖²/v_max²: ``cost.SearchModels``).
    """

    horizon: int
    separation: float
    control_weight: float
    trust_radius: float
    seed_radius: float = 0.0
    solver: str = "sqp"
    max_iter: int = 3
    warm_iter: int = 1
    polish: bool = False
    best_every_step: bool = True
    seed_every: int = 10
    solve_every: int = 1
    shortcut: bool = True
    lookahead: bool = True
    zone_slots: int = 0
    zone_margin: float = 0.0
    objective: str = "ergodic"

    def __post_init__(self):
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.separation < 0 or self.control_weight < 0:
            raise ValueError("separation and control_weight must be >= 0")
        if not self.trust_radius > 0:
            raise ValueError(f"trust_radius must be > 0, got {self.trust_radius}")
        if self.seed_radius < 0:
            raise ValueError(f"seed_radius must be >= 0, got {self.seed_radius}")
        if self.solver not in ("ipopt", "sqp"):
            raise ValueError(f"solver must be 'ipopt' or 'sqp', got {self.solver!r}")
        if self.max_iter < 1:
            raise ValueError(f"max_iter must be >= 1, got {self.max_iter}")
        if not 1 <= self.warm_iter <= self.max_iter:
            raise ValueError(f"warm_iter must be in [1, max_iter], got {self.warm_iter}")
        if self.seed_every < 0:
            raise ValueError(f"seed_every must be >= 0, got {self.seed_every}")
        if not 1 <= self.solve_every <= self.horizon:
            raise ValueError(f"solve_every must be in [1, horizon = {self.horizon}], got {self.solve_every}")
        if self.zone_slots < 0:
            raise ValueError(f"zone_slots must be >= 0, got {self.zone_slots}")
        if self.objective not in MPC_OBJECTIVES:
            raise ValueError(f"objective must be one of {', '.join(MPC_OBJECTIVES)}, got {self.objective!r}")
        if self.zone_slots and not self.zone_margin > 0:
            raise ValueError(f"zone_margin must be > 0 with zone slots, got {self.zone_margin}")

