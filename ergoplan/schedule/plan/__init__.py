"""The planned schedule's plan: the cyclic hole order and every visit's dwell time solved up front as a
small optimisation (OSQP), under Theorem 1 (eq. 9) for every visit (``mode="theorem1"``) or without it
(``"free"``). ``model`` is the region-mass model, ``qp`` the QP's pure assembly, ``solver`` drives OSQP,
``calibration`` learns the model from the ledger, ``planner`` puts them together."""
from .calibration import Calibration, fill_efficiency_prior, region_targets
from .model import (Decoded, PlanInputs, check_theorem1, decode, free_transit_deposits, free_transit_matrix, model_V_sum,
                    transit_deposits, transit_matrix)
from .planner import MODES, Planner, PlanResult, solve_plan
from .settings import PlanSettings
from .solver import Outcome, PlanSolver, search_visits

__all__ = ["Calibration", "Decoded", "MODES", "Outcome", "PlanInputs", "PlanResult", "PlanSettings", "PlanSolver",
           "Planner", "check_theorem1", "decode", "fill_efficiency_prior", "free_transit_deposits", "free_transit_matrix",
           "model_V_sum", "region_targets",
           "search_visits", "solve_plan", "transit_deposits", "transit_matrix"]
