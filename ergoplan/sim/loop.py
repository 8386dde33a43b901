"""The simulator loop: schedule → motion → ledger, one step at a time.

    k = 0:      deposit the starts; the schedule picks the first hole
    k → k+1:    the schedule says stay or leave (reading ρ_k), the motion gives positions[k+1],
                the ledger deposits them and returns V_{k+1}

Where the schedule promises to stay for a while (``stay``), the mission makes those steps in one
compiled call (``Mission.advance_decided``): the same numbers as asking at every step.
"""
from __future__ import annotations

import time

import numpy as np

from ..density import DensityLedger, Grid
from ..density.search import StoneBound, ergodic_metric_series, sweep_widths
from ..errors import FlagError, SolverError
from ..io import interrupts_deferred, progress_bar
from ..options import LAWS, MOTIONS, PEERS, SCHEDULES, RunSpec
from ..problem import Problem
from ..resources import MAX_CELLS, check_resources, resolve_agents, resolve_steps
from ..trace import Trace
from .mission import Mission


def make_schedule(name: str, problem: Problem, grid: Grid, n_agents: int, steps: int, *,
                  mode: str = "theorem1", look_ahead: bool = True, split: bool = False, **options):
    """The schedule ``name`` (None for "none"); ``options`` are PlanSettings or LookAheadSettings fields
    of the planned one.
    ``split``: each agent its own hole schedule."""
    if split:
        from ..schedule.split import make_split_schedule
        return make_split_schedule(name, problem, grid, n_agents, steps, mode=mode, look_ahead=look_ahead, **options)
    if name == "greedy":
        from ..schedule.greedy import GreedySchedule
        return GreedySchedule.from_problem(problem, grid)
    if name == "planned":
        from ..schedule.planned import PlannedSchedule
        if not look_ahead:
            options = {**options, "rollout": False}
        return PlannedSchedule.from_problem(problem, grid, n_agents, steps, mode=mode, **options)
    if name == "none":
        return None
    raise FlagError("--schedule", f"found {name!r}, expected one of {', '.join(SCHEDULES)}")


def make_motion(name: str, problem: Problem, grid: Grid, n_agents: int, law: str, *, split: bool = False, **options):
    if law not in LAWS:
        raise FlagError("--law", f"found {law!r}, expected one of {', '.join(LAWS)}")
    if name == "paper":
        from ..motion.paper import PaperMotion
        return PaperMotion(grid, problem.agents.v_max_of(n_agents), law)
    if name == "mpc":
        if split:
            from ..motion.mpc.split import SplitMPCMotion
            return SplitMPCMotion(problem, grid, n_agents, law=law, **options)
        from ..motion.mpc import MPCMotion
        return MPCMotion(problem, grid, n_agents, law=law, **options)
    if name == "smc":
        from ..motion.smc import SMCMotion
        return SMCMotion(problem, grid, n_agents)
    if name == "lawnmower":
        from ..motion.lawnmower import LawnmowerMotion
        return LawnmowerMotion(problem, grid, n_agents)
    raise FlagError("--motion", f"found {name!r}, expected one of {', '.join(MOTIONS)}")


def schedule_options_for(schedule: str, motion: str, split: bool, problem: Problem, options: dict | None = None) -> dict:
    """The schedule's options for a run: ``options``, and no sweeps of Ω1 for the planned split under the MPC
    with ``[mpc] objective = "pos"``: a sweep serves V's background, where the detection a POS-seeking
    team is after is nearly nil (sar_geo: POS_K 0.636 with sweeps against 0.686 without)."""
    out = dict(options or {})
    if split and schedule == "planned" and motion == "mpc" and getattr(problem.mpc, "objective", "ergodic") == "pos":
        out.setdefault("sweeps", False)
    return out


#: The MPC's settings under the planned schedule's whole team on a mixture without zones or sorties: a
#: solve every other step, the plan flown open loop between, and the best single step only where the seed
#: is tried. Measured on paired start sets of the paper scenario (docs/mpc.md): Σ V no worse — theorem1
#: 1.0000 × [0.9945, 1.0060] (N = 3, K = 10,000, 30 sets) and 1.0044 × [0.9919, 1.0174] (N = 5), free
#: 1.0000 × [0.9868, 1.0139] (N = 3, K = 3,000, 20 sets) — in 0.40–0.47 of the time. Not under greedy (Σ V
#: +2.5 %), the split (+2.3 %; either option alone +0.7 %) or where nothing was measured.
PLANNED_WHOLE_TEAM_MPC = {"solve_every": 2, "best_every_step": False}

#: The MPC's settings under greedy's whole team, on the same problems: a solve every other step, each solve
#: running the SQP's full iterations from its warm start (``warm_iter`` = the default ``max_iter``, 3). Paired
#: start sets (docs/mpc.md): the paper scenario 1.0004 × [0.9995, 1.0012] (N = 3, K = 10,000, 30 sets) and
#: 1.0011 × [0.9999, 1.0031] (K = 3,000, 20 sets), eight_holes 0.9953 × [0.9881, 1.0047], fig2_3holes
#: 1.0011 × [0.9998, 1.0024], the suite's tiny problem at H = 4 1.0026 × [0.9989, 1.0071] (K = 160, 30 sets,
#: fewer fallbacks a run: 5.0 against 7.0) — in 0.64–0.74 of the time. With ``best_every_step`` off as well
#: Σ V was +2.5 %, with ``warm_iter`` 2 +0.2 % (outside 1): neither is taken.
GREEDY_WHOLE_TEAM_MPC = {"solve_every": 2, "warm_iter": 3}


def motion_options_for(motion: str, sched, problem: Problem, options: dict | None = None) -> dict:
    """The motion's options for a run of schedule ``sched``: ``options``, and for the MPC
    - under a schedule that sweeps Ω1 (the planned split on a map, no sorties) ``hole_edge`` — its agents
      keep to their holes' cells, Ω1 being swept (``motion.mpc.motion``);
    - on a mixture (no raster map) without no-go zones or sorties, with the ergodic objective and a horizon
      of at least 2: under the planned schedule's whole team ``PLANNED_WHOLE_TEAM_MPC``, under greedy's
      ``GREEDY_WHOLE_TEAM_MPC`` (its ``warm_iter`` only for the SQP solver at its own ``max_iter``).
    An option given in ``options`` is kept as given."""
    out = dict(options or {})
    if motion != "mpc":
        return out
    if getattr(sched, "sweeper", None) is not None and problem.sorties is None:
        out.setdefault("hole_edge", True)
    if not (problem.map is None and not problem.nogo and problem.sorties is None
            and problem.mpc.objective == "ergodic" and problem.mpc.horizon >= 2):
        return out
    from ..schedule.greedy import GreedySchedule
    from ..schedule.planned import PlannedSchedule
    if isinstance(sched, PlannedSchedule):
        preset = PLANNED_WHOLE_TEAM_MPC
    elif isinstance(sched, GreedySchedule):
        preset = dict(GREEDY_WHOLE_TEAM_MPC)
        if "max_iter" in out or out.get("solver", "sqp") != "sqp":
            del preset["warm_iter"]      # measured at the SQP's default cap only
    else:
        return out
    for key, value in preset.items():
        out.setdefault(key, value)
    return out


def simulate(problem: Problem, *, schedule: str = "greedy", motion: str = "paper", law: str = "combined",
             mode: str = "theorem1", look_ahead: bool = True, split: bool = False,
             steps: int | None = None, agents: int | None = None, progress: bool | None = None,
             schedule_options: dict | None = None, motion_options: dict | None = None,
             max_cells: int = MAX_CELLS, ledger_class=DensityLedger) -> Trace:
    """Run one mission on ``problem`` and return its Trace.

    ``steps`` (K) and ``agents`` (N, the first N starts) default to the problem file's (run.steps,
    agents.team). ``split``: each agent its own target hole and visits (default: the paper's whole
    team). ``mode`` (theorem1 | free) and ``look_ahead`` apply to the planned schedule;
    ``schedule_options`` are further PlanSettings / rollout.LookAheadSettings fields of it, ``motion_options``
    MPCMotion options.
    The peers (``motion="smc"``, ``"lawnmower"``) have no schedule; ``schedule`` is then ignored and
    reported as "none". The lawnmower labels each agent's hole and phase itself (``agent_target``).
    ``progress``: a tqdm bar on stderr (default: when stderr is a terminal). ``ledger_class`` swaps
    the density core for a drop-in reimplementation (the benchmark's numpy baseline).
    """
    t0 = time.perf_counter()
    K = resolve_steps(problem, steps)
    N = resolve_agents(problem, agents)
    if motion in PEERS:
        if split:
            raise FlagError("--split", f"found 'on' with --motion {motion}, expected off: the {motion} peer has no "
                                       f"hole schedule to split")
        schedule, law = "none", None
    elif schedule == "none":
        raise FlagError("--schedule", f"found 'none', expected one of greedy, planned with --motion {motion}")
    check_resources(problem, K, N, max_cells=max_cells, motion=motion)
    grid = Grid.from_problem(problem)
    ledger = ledger_class(grid, N, max_steps=K)
    track = getattr(ledger, "track_search", None)   # None: a ledger without the search (the benchmark's V_k-only rows)
    search = track(sweep_widths(problem, N)) if track is not None else None
    sched = make_schedule(schedule, problem, grid, N, K, mode=mode, look_ahead=look_ahead, split=split,
                          **schedule_options_for(schedule, motion, split, problem, schedule_options))
    mover = make_motion(motion, problem, grid, N, law or "combined", split=split,
                        **motion_options_for(motion, sched, problem, motion_options))

    V = np.empty(K + 1)
    positions = np.empty((K + 1, N, 2))
    target = np.zeros(K + 1, dtype=np.int64)
    phase = np.zeros(K + 1, dtype=np.int8)
    labels = getattr(mover, "labels", None)   # a motion that names each agent's hole and phase (the lawnmower)
    endurance = getattr(problem, "sorties", None) is not None   # sorties: every agent's phase (2, 3 away)
    agent_target = np.zeros((K + 1, N), dtype=np.int64) if split or labels or endurance else None
    agent_phase = np.zeros((K + 1, N), dtype=np.int8) if split or labels or endurance else None
    bar = None
    try:
        with interrupts_deferred() as interrupt:
            mission = Mission.begin(problem, grid, ledger, sched, mover, N, split=split, steps=K)
            mission.interrupt = interrupt
            if sched is not None:
                sched.attach(mission)   # a schedule that looks ahead simulates clones of this mission
            tracker = mission.tracker
            positions[0], V[0] = mission.pos, mission.V
            first = (tracker.target.tolist() if split else tracker.target) if sched is not None else None
            if split:   # no one team target: target 0, phase 1 once every agent is in its own hole
                agent_target[0], agent_phase[0] = tracker.target, tracker.in_hole
                phase[0] = tracker.all_arrived
            elif labels:   # the same, by the motion's own labels
                agent_target[0], agent_phase[0] = labels()
                phase[0] = agent_phase[0].all()
            else:
                target[0], phase[0] = tracker.target, tracker.all_arrived
            if endurance:
                _sortie_labels(mission, 0, agent_target, agent_phase, labels, split)
            bar = progress_bar(K, progress)
            shown = 0
            while mission.k < K:
                k = mission.k
                mission.check_interrupt()   # Ctrl-C, taken between steps (never inside a kernel)
                arrived = tracker.all_arrived
                try:
                    if sched is None:
                        V[k + 1] = mission.advance(None)
                        positions[k + 1] = mission.pos
                    else:   # one step, or the steps the schedule promises to stay (to k1)
                        mission.advance_decided(sched, K, (V, positions))
                except FloatingPointError as exc:
                    raise SolverError(f"motion {motion!r} gave a non-finite position at step {mission.k + 1} "
                                      f"({exc}); nothing was written") from None
                k1 = mission.k
                if split:
                    agent_target[k1], agent_phase[k1] = tracker.target, tracker.in_hole
                    phase[k1] = tracker.all_arrived
                elif labels:
                    agent_target[k1], agent_phase[k1] = labels()
                    phase[k1] = agent_phase[k1].all()
                else:   # only the last step of several can see an arrival
                    target[k + 1:k1 + 1] = tracker.target
                    phase[k + 1:k1], phase[k1] = arrived, tracker.all_arrived
                if endurance:   # one step at a time (no compiled stay with sorties)
                    _sortie_labels(mission, k1, agent_target, agent_phase, labels, split)
                if bar is not None and k1 - shown >= 100:
                    bar.update(k1 - shown)
                    shown = k1
    finally:
        if bar is not None:
            bar.close()
        close = getattr(mover, "close", None)   # a motion's worker processes, ended with the run
        if close is not None:
            close()
    mission.close(K)

    extra = {}
    for part in (sched, mover):
        if part is not None:
            extra.update(part.stats())
    lower, upper = problem.domain.lower, problem.domain.upper
    if not (split or labels or endurance):   # the whole team's target and phase, for every agent
        agent_target, agent_phase = np.repeat(target[:, None], N, axis=1), np.repeat(phase[:, None], N, axis=1)
    POS, POS_bound, metric = search_metrics(problem, grid, search, positions)
    return Trace(problem=problem.name, schedule=schedule, motion=motion, law=law, V=V, positions=positions,
                 target=target, phase=phase, agent_target=agent_target, agent_phase=agent_phase,
                 split=split, visits=tracker.visits, first_hole=first,
                 grid={"lower": list(lower), "upper": list(upper), "resolution": problem.domain.resolution,
                       "shape": list(grid.shape)},
                 wall_seconds=time.perf_counter() - t0, extra=extra,
                 POS=POS, POS_bound=POS_bound, ergodic_metric=metric,
                 sorties=None if mission.sorties is None else mission.sorties.summary())


def _sortie_labels(mission, k: int, agent_target, agent_phase, labels, split: bool) -> None:
    """Step k's agent_target and agent_phase with sorties: the motion's labels, the split or the team
    tracker's target and in-hole flags in flight, 2 returning, 3 on the ground."""
    tracker, st = mission.tracker, mission.sorties
    if labels:
        target, in_hole = labels()
    elif mission.scheduled:
        target, in_hole = tracker.target, tracker.in_hole
    else:
        target, in_hole = 0, np.zeros(len(st.mode), dtype=bool)
    agent_target[k] = target
    agent_phase[k] = st.phases(in_hole)


def search_metrics(problem: Problem, grid: Grid, search, positions: np.ndarray):
    """(POS, POS_bound, ergodic_metric), each (K+1,), of a run whose ledger kept ``search``
    (``density.search.SearchAccumulator``; None: POS and its bound are None) and whose positions are
    ``positions`` (K+1, N, 2). The ergodic metric uses the SMC peer's basis and φ_k."""
    steps = positions.shape[0]
    POS = POS_bound = None
    if search is not None:
        POS = search.POS(steps)
        POS_bound = StoneBound(grid.rho_star * grid.cell_area, grid.cell_area)(search.Z(steps))
    from ..motion.smc import reference_coefficients
    basis, phi = reference_coefficients(grid, problem.smc.modes, separable=True)
    return POS, POS_bound, ergodic_metric_series(basis, phi, positions)


def run(problem: Problem, spec: RunSpec, *, progress: bool | None = False, **options) -> Trace:
    """Simulate the run ``spec`` on ``problem`` (``options``: further keyword arguments of ``simulate``)."""
    return simulate(problem, progress=progress, **spec.simulate_kwargs(), **options)
