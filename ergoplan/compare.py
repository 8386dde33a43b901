"""Planned vs greedy on the same density core: ``ergoplan compare``.

Greedy Algorithm 1, the planned schedule with Theorem 1 (``planned-theorem1``) and without it
(``planned-free``) run with the same motion model and law through ``ergoplan.simulate`` — each on a
fresh ledger from the same starts — and, with ``peers``, the SMC peer (``motion="smc"``, no holes, no
schedule). ``comparison.json`` holds every method's summary.json fields plus ``ratio_to_greedy``
(V_integral over greedy's); each run's own files go to OUT/<method>/.

``compare`` and ``format_table`` are pure of any file output.
"""
from __future__ import annotations

from .options import RunSpec

def comparison_specs(motion: str = "paper", law: str = "combined", peers: bool = False) -> list[RunSpec]:
    """The methods of a comparison, greedy first: greedy, planned (theorem1), planned (free) with ``motion``
    and ``law``, and with ``peers`` the SMC peer."""
    specs = [RunSpec("greedy", motion, law), RunSpec("planned", motion, law, "theorem1"),
             RunSpec("planned", motion, law, "free")]
    return specs + ([RunSpec(motion="smc")] if peers else [])


def compare(problem, steps: int | None = None, agents: int | None = None, *, motion: str = "paper",
            law: str = "combined", peers: bool = False, progress: bool | None = None,
            on_trace=None) -> dict:
    """Run every method and return the comparison document (``comparison.json``'s content).

    ``on_trace(method, trace)`` is called after each run (e.g. to write its files)."""
    from .resources import resolve_agents, resolve_steps
    from .sim import run
    from .trace import summarize

    K = resolve_steps(problem, steps)
    N = resolve_agents(problem, agents)
    methods = []
    for spec in comparison_specs(motion, law, peers):
        trace = run(problem, spec.with_team(N, K), progress=progress)
        if on_trace is not None:
            on_trace(spec.schedule_method, trace)
        methods.append({"method": spec.schedule_method, **summarize(trace)})
    greedy = methods[0]["V_integral"]
    for m in methods:
        m["ratio_to_greedy"] = float(m["V_integral"] / greedy) if greedy else None
    return {"problem": problem.name, "steps": K, "agents": N, "methods": methods}


def format_table(comparison: dict) -> str:
    """The comparison as a fixed-width text table, one method a line."""
    head = (f"{'method':<18} {'schedule':<9} {'motion':<7} {'law':<9} {'V_integral':>10} {'ratio':>6} "
            f"{'V_final':>8} {'theorem1':>9} {'visits':>6} {'wall':>7}")
    lines = [f"{comparison['problem']}: N={comparison['agents']} K={comparison['steps']}", head, "-" * len(head)]
    for m in comparison["methods"]:
        th = f"{m.get('theorem1_held', 0)}/{m.get('theorem1_checked', 0)}" if m["schedule"] != "none" else "-"
        ratio = m["ratio_to_greedy"]
        lines.append(
            f"{m['method']:<18} {m['schedule']:<9} {m['motion']:<7} {str(m['law'] or '-'):<9} "
            f"{m['V_integral']:>10.1f} {ratio:>6.3f} {m['V_final']:>8.4f} {th:>9} {len(m['visits']):>6} "
            f"{m['wall_seconds']:>6.1f}s")
    return "\n".join(lines)
