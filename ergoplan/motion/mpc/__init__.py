"""The team MPC: one centralised model-predictive controller moves the whole team, in transit and in the
target hole, with hard speed limits; the paper's law takes any step it cannot solve. The design note is
``docs/mpc.md``.

- ``config``: MPCConfig, everything the NLP's structure depends on, validated on construction;
- ``cost``: the ledger's cost maps c̃ and W as local quadratic models (numba sums over the cells);
- ``nlp``: TeamNLP, the CasADi NLP built once per run, its solvers and warm starts;
- ``motion``: MPCMotion, the per-step driver (initial guesses, fallbacks, stats).
"""
from .config import MPCConfig
from .motion import MPCMotion

__all__ = ["MPCConfig", "MPCMotion"]
