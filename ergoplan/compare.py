"""Planned vs greedy on the same density core: ``ergoplan compare``.

Greedy Algorithm 1, the planned schedule with Theorem 1 (``planned-theorem1``) and without it
(``planned-free``) run with the same motion model and law through ``ergoplan.simulate`` — each on a
fresh ledger from the same starts — and, with ``peers``, the SMC peer (``motion="smc"``, no holes, no
schedule). ``comparison.json`` holds every method's summary.json fields plus ``ratio_to_greedy``
(V_integral over greedy's); each run's own files go to OUT/<method>/.

``compare`` and ``format_table`` are pure of any file output, for the report to reuse.
"""
from __future__ import annotations

import math
import sys
import time
from pathlib import Path

#: (method, schedule, schedule options) of the schedule methods, in table order.
SCHEDULE_METHODS = (
    ("greedy", "greedy", None),
    ("planned-theorem1", "planned", {"mode": "theorem1"}),
    ("planned-free", "planned", {"mode": "free"}),
)
PEER_METHODS = (("smc", "none", None),)


def run_method(problem, method: str, schedule: str, options: dict | None, *, motion: str, law: str,
               steps: int, agents: int, progress: bool | None):
    """One method's run: (trace, None), or (None, error message) for a peer that cannot run."""
    from .sim import simulate

    if method in dict((m, s) for m, s, _ in PEER_METHODS):
        try:
            return simulate(problem, motion=method, steps=steps, agents=agents, progress=progress), None
        except ImportError as exc:          # the peer's module is not there (yet)
            return None, f"{type(exc).__name__}: {exc}"
    return simulate(problem, schedule=schedule, motion=motion, law=law, steps=steps, agents=agents,
                    progress=progress, schedule_options=options), None


def compare(problem, steps: int | None = None, agents: int | None = None, *, motion: str = "paper",
            law: str = "combined", peers: bool = False, progress: bool | None = None,
            on_trace=None) -> dict:
    """Run every method and return the comparison document (``comparison.json``'s content).

    ``on_trace(method, trace)`` is called after each successful run (e.g. to write its files)."""
    from .resources import resolve_agents, resolve_steps
    from .trace import summarize

    K = resolve_steps(problem, steps)
    N = resolve_agents(problem, agents)
    methods = []
    for method, schedule, options in SCHEDULE_METHODS + (PEER_METHODS if peers else ()):
        t0 = time.perf_counter()
        trace, error = run_method(problem, method, schedule, options, motion=motion, law=law, steps=K,
                                  agents=N, progress=progress)
        if trace is None:
            methods.append({"method": method, "schedule": "none", "motion": method, "law": None,
                            "error": error, "V_integral": None, "ratio_to_greedy": None,
                            "wall_seconds": time.perf_counter() - t0})
            continue
        if on_trace is not None:
            on_trace(method, trace)
        row = {"method": method}
        row.update(summarize(trace))
        methods.append(row)
    greedy = next(m["V_integral"] for m in methods if m["method"] == "greedy")
    for m in methods:
        v = m.get("V_integral")
        m["ratio_to_greedy"] = None if v is None or not greedy else float(v / greedy)
    return {"problem": problem.name, "steps": K, "agents": N, "methods": methods}


def format_table(comparison: dict) -> str:
    """The comparison as a fixed-width text table, one method a line."""
    head = (f"{'method':<18} {'schedule':<9} {'motion':<7} {'law':<9} {'V_integral':>10} {'ratio':>6} "
            f"{'V_final':>8} {'theorem1':>9} {'visits':>6} {'wall':>7}")
    lines = [f"{comparison['problem']}: N={comparison['agents']} K={comparison['steps']}", head, "-" * len(head)]
    for m in comparison["methods"]:
        if m.get("error"):
            lines.append(f"{m['method']:<18} {m['schedule']:<9} {m['motion']:<7} {'-':<9} "
                         f"error: {m['error']}")
            continue
        th = f"{m.get('theorem1_held', 0)}/{m.get('theorem1_checked', 0)}" if m["schedule"] != "none" else "-"
        ratio = m["ratio_to_greedy"]
        lines.append(
            f"{m['method']:<18} {m['schedule']:<9} {m['motion']:<7} {str(m['law'] or '-'):<9} "
            f"{m['V_integral']:>10.1f} {ratio:>6.3f} {m['V_final']:>8.4f} {th:>9} {len(m['visits']):>6} "
            f"{m['wall_seconds']:>6.1f}s")
    return "\n".join(lines)


def compare_command(problem, steps: int | None, agents: int | None, motion: str, law: str, peers: bool,
                    out, progress: bool | None) -> int:
    """``ergoplan compare``: OUT/comparison.json, OUT/<method>/ run files, and the table on stdout."""
    from .io import check_writable, write_json_atomic
    from .trace import write_run

    out = Path(out)
    check_writable(out, folder=True)
    comparison = compare(problem, steps, agents, motion=motion, law=law, peers=peers, progress=progress,
                         on_trace=lambda method, trace: write_run(trace, out / method))
    write_json_atomic(out / "comparison.json", comparison)
    print(format_table(comparison))
    planned = next(m for m in comparison["methods"] if m["method"] == "planned-theorem1")
    if planned.get("ratio_to_greedy") is not None and math.isfinite(planned["ratio_to_greedy"]):
        print(f"planned (theorem1) / greedy V_integral = {planned['ratio_to_greedy']:.3f} -> "
              f"{out / 'comparison.json'}")
    sys.stdout.flush()
    return 0
