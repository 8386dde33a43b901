"""The vocabulary every command shares: the schedules, motions, laws and planned modes, and the one
``RunSpec`` (a run's arguments) that run, compare, sweep, report and animate all build and execute."""
from __future__ import annotations

from dataclasses import dataclass, field, replace

from .errors import FlagError

#: Default guard: refuse grids above this many cells (raise with ``max_cells`` / ``--max-cells``).
MAX_CELLS = 20_000_000
#: The motions' guards shave a step that rounds past v_max by a fixed relative size this many times, then
#: by doubling sizes (an ulp of the position may be a large share of a tiny v_max).
SHAVES_BEFORE_DOUBLING = 16
#: A count of steps no run reaches: "until something else changes" (a schedule's ``Stay``, the visit
#: tracker's steps to a dwell or bound that can never be met).
FOREVER = 1 << 62

SCHEDULES = ("greedy", "planned", "none")
MOTIONS = ("paper", "mpc", "smc", "lawnmower")
#: The peers: motions with no hole schedule (no schedule, law, mode or split), each its own method.
PEERS = ("smc", "lawnmower")
LAWS = ("nearest", "gradient", "combined")
MODES = ("theorem1", "free")
#: The team MPC's stage-cost maps (``[mpc] objective``): the paper's ergodic deficit (the default), or
#: the search's marginal detection.
MPC_OBJECTIVES = ("ergodic", "pos")


@dataclass(frozen=True)
class RunSpec:
    """One run of the flow: the arguments of ``ergoplan run`` (``steps``/``agents`` None: the problem's).

    Construction normalises meaningless combinations, so two specs that run the same thing are equal:
    the peers (SMC, lawnmower) have no schedule, law or mode (schedule "none"); ``mode`` applies to the planned
    schedule only (default "theorem1") and ``look_ahead`` to the planned schedule with the paper's laws.
    ``label`` is how tables and legends show the run (default ``default_label``).
    """

    schedule: str = "greedy"          # greedy | planned | none (the peers)
    motion: str = "paper"             # paper | mpc | smc | lawnmower
    law: str | None = "combined"      # in-hole law of the paper motion (and the MPC's fallback)
    mode: str | None = None           # planned: theorem1 | free
    look_ahead: bool = True           # planned: simulate candidate departures (with a motion that can be cloned)
    agents: int | None = None         # N: the first N starts
    steps: int | None = None          # K (steps)
    label: str = field(default="", compare=False)
    split: bool = False               # each agent its own hole schedule (the paper: the whole team)

    def __post_init__(self):
        check_choice("--motion", self.motion, MOTIONS)
        if self.motion in PEERS and self.split:
            raise FlagError("--split", f"found 'on' with --motion {self.motion}, expected off: the {self.motion} peer "
                                       f"has no hole schedule to split")
        if self.motion in PEERS:
            values = {"schedule": "none", "law": None, "mode": None, "look_ahead": False}
        else:
            check_choice("--schedule", self.schedule, SCHEDULES[:2])
            check_choice("--law", self.law, LAWS)
            planned = self.schedule == "planned"
            if planned:
                check_choice("--mode", self.mode or "theorem1", MODES)
            values = {"mode": (self.mode or "theorem1") if planned else None,
                      "look_ahead": bool(self.look_ahead) and planned}
        for name, value in values.items():
            object.__setattr__(self, name, value)
        if not self.label:
            object.__setattr__(self, "label", self.default_label)

    @property
    def schedule_method(self) -> str:
        """The schedule's name in a comparison of one motion: greedy, planned-theorem1, planned-free, smc, lawnmower."""
        if self.motion in PEERS:
            return self.motion
        name = self.schedule if self.mode is None else f"{self.schedule}-{self.mode}"
        return name + ("-split" if self.split else "")

    @property
    def method(self) -> str:
        """The method's name across motions: greedy, planned-theorem1, greedy-mpc, planned-free-mpc, smc."""
        return self.schedule_method + ("-mpc" if self.motion == "mpc" else "")

    @property
    def default_label(self) -> str:
        if self.motion == "smc":
            return "SMC peer (Fourier)"
        if self.motion == "lawnmower":
            return "lawnmower (strips)"
        name = "greedy" if self.schedule == "greedy" else f"planned {self.mode}"
        return name + (" split" if self.split else "") + (" + MPC" if self.motion == "mpc" else "")

    @property
    def key(self) -> str:
        """A folder name for the run: ``<schedule>[-<mode>][-split]_<motion>_<law>_N<agents>``."""
        return f"{self.schedule_method if self.motion not in PEERS else 'none'}_{self.motion}_{self.law or 'none'}_N{self.agents}"

    def with_team(self, agents: int | None = None, steps: int | None = None) -> "RunSpec":
        """The same method for another team size or horizon."""
        return replace(self, agents=self.agents if agents is None else agents,
                       steps=self.steps if steps is None else steps)

    def simulate_kwargs(self) -> dict:
        """Keyword arguments of ``ergoplan.simulate`` for this run."""
        return {"schedule": self.schedule, "motion": self.motion, "law": self.law or "combined",
                "mode": self.mode or "theorem1", "look_ahead": self.look_ahead, "split": self.split,
                "steps": self.steps, "agents": self.agents}


def check_choice(flag: str, value, choices) -> None:
    if value not in choices:
        raise FlagError(flag, f"found {value!r}, expected one of {', '.join(choices)}")
