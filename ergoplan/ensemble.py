"""Ensembles of start sets for ``ergoplan compare --ensemble M``: the draws, the statistics, the CSV.

Every comparison method runs on the same M start sets; each run is one *row*::

    {"method": "greedy", "set": 3, "V_integral": 3815.7, "V_final": 0.31, "error": None}

(``set`` the 0-based start-set index; ``error`` a one-line message for a run that failed, else None).
The flow is pure: ``draw_start_sets`` → (the caller runs every method on every set) → rows →
``summarize_ensemble`` (JSON-ready dict) / ``ensemble_csv`` (bytes) / ``format_ensemble_table`` (text).
``read_ensemble_csv`` gives the rows back bit-exactly, so every figure can be recomputed from the CSV.

Statistics (lower V_integral is better):
- per method, V_integral and V_final: mean, median, sample sd and the two-sided t-interval of the mean,
  mean ± t_{(1+c)/2, n−1}·s/√n — the interval a reviewer reads as "CI of the mean".
- per method ≠ baseline, paired on the start sets where both ran: the ratio
  r_s = V_integral(method, s)/V_integral(baseline, s), its mean and median, a bootstrap CI of the mean
  ratio (resampling the sets, i.e. the r_s; BCa, percentile when BCa is degenerate, a fixed seed), the
  share of sets with strictly lower V_integral than the baseline, and the two-sided Wilcoxon
  signed-rank p-value of the differences V_integral(method, s) − V_integral(baseline, s).
Failed runs (``error`` set) enter no statistic; they are counted per method and listed by set.
"""
from __future__ import annotations

import csv
import io
import math
import warnings
from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import libm
from .errors import FlagError, ProblemError

KINDS = ("uniform", "jitter")

#: The CSV's columns, in order. Other keys of a row are not written (the JSON carries them).
CSV_COLUMNS = ("method", "set", "V_integral", "V_final", "error")

#: The domain is probed on a PROBE × PROBE cell-centred lattice to see whether starts can fit at all.
PROBE = 256
#: Starts need at least this share of the domain box outside every hole and no-go zone.
MIN_FREE_SHARE = 1e-3
#: Rejection sampling: candidates drawn per round (uniform, jitter), and the cap of candidates per start.
BATCH = 1024
JITTER_BATCH = 64
MAX_TRIES_PER_START = 16 * BATCH
#: At most this many start sets: each is a run of every method (a day of two cores at a second a run), and
#: the sets are drawn, and the rows kept, before the first run.
MAX_START_SETS = 100_000

INTERVAL = "t-interval of the mean"
RATIO_INTERVAL = "bootstrap CI of the mean paired ratio (BCa; percentile when BCa is degenerate)"
TEST = "Wilcoxon signed-rank, two-sided, on the paired V_integral differences"


# ---------------------------------------------------------------------------------------------
# Start-set draws

PointTest = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class StartRegion:
    """Where starts may go, without depending on ``Problem``: the domain box [lower, upper] (world
    units), ``in_any_hole(points (M, 2)) -> (M,) bool`` and optionally ``blocked(points) -> (M,) bool``
    (no-go zones), ``starts`` the problem's listed starts (L, 2) (world units; needed by "jitter"),
    and ``source`` the problem file, for messages."""

    lower: tuple[float, float]
    upper: tuple[float, float]
    in_any_hole: PointTest
    blocked: PointTest | None = None
    starts: np.ndarray | None = None
    source: str = "<problem>"


def set_rng(seed: int, index: int) -> np.random.Generator:
    """Start set ``index``'s generator: child ``index`` of ``SeedSequence(seed)`` — what
    ``SeedSequence(seed).spawn(n)[index]`` gives for any n > index, so set i never depends on M."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index,)))


def draw_start_sets(region: StartRegion, n_agents: int, count: int, seed: int, *, kind: str = "uniform",
                    radius: float | None = None) -> np.ndarray:
    """``count`` start sets of ``n_agents`` starts each, (count, N, 2) world units, reproducible from
    ``seed``; the first m sets of an ensemble of M > m are the ensemble of m.

    "uniform": every start uniform over the domain box outside every hole and no-go zone (rejection
    sampling, at most ``MAX_TRIES_PER_START`` candidates a start). "jitter": the problem's first N
    starts, each moved by a uniform draw in the disc of ``radius`` (world units) around it, redrawn
    while it lands outside the domain, in a hole or in a no-go zone.
    """
    source = region.source
    count = _integer("--ensemble", count, 1)
    if count > MAX_START_SETS:
        raise FlagError("--ensemble", f"found {count}, expected at most {MAX_START_SETS:,} start sets")
    n_agents = _integer("--agents", n_agents, 1)
    seed = _integer("--seed", seed, 0)
    if kind not in KINDS:
        raise ProblemError(source, "ensemble.kind", f"found {kind!r}, expected one of {', '.join(KINDS)}")
    lower, upper = np.asarray(region.lower, dtype=float), np.asarray(region.upper, dtype=float)
    if lower.shape != (2,) or upper.shape != (2,) or not (np.all(np.isfinite(upper - lower))
                                                           and np.all(upper > lower)):
        raise ProblemError(source, "domain", f"found lower {lower.tolist()}, upper {upper.tolist()}, "
                                             "expected finite 2-vectors with upper > lower")

    def free(points: np.ndarray) -> np.ndarray:
        ok = np.all((points >= lower) & (points <= upper), axis=-1)
        ok &= ~_test(region.in_any_hole, points, "in_any_hole")
        if region.blocked is not None:
            ok &= ~_test(region.blocked, points, "blocked")
        return ok

    share = _free_share(free, lower, upper)
    if share < MIN_FREE_SHARE:
        raise ProblemError(source, "ensemble.starts",
                           f"the holes and no-go zones leave {share:.3%} of the domain free, expected at "
                           f"least {MIN_FREE_SHARE:.1%} for random starts")
    if kind == "uniform":
        if radius is not None:
            raise ProblemError(source, "ensemble.radius", f"found {radius!r}, but a radius applies only to "
                                                          "kind 'jitter'")
        draw = lambda rng: _uniform_set(rng, free, lower, upper, n_agents, source)  # noqa: E731
    else:
        if (radius is None or isinstance(radius, bool) or not isinstance(radius, (int, float))
                or not math.isfinite(radius) or radius <= 0):
            raise ProblemError(source, "ensemble.radius", f"found {radius!r}, expected a radius > 0 "
                                                          "(world units)")
        diagonal = float(np.hypot(*(upper - lower)))
        if radius > diagonal:   # a wider disc only lands more draws outside the domain
            raise ProblemError(source, "ensemble.radius", f"found {radius!r}, expected at most the domain "
                                                          f"diagonal {diagonal:g} (world units)")
        if region.starts is None:
            raise ProblemError(source, "agents.start", "found no listed starts, expected them for kind 'jitter'")
        listed = np.asarray(region.starts, dtype=float).reshape(-1, 2)
        if n_agents > len(listed):
            raise FlagError("--agents", f"found {n_agents}, but {source} lists only {len(listed)} starts")
        draw = lambda rng: _jitter_set(rng, free, listed[:n_agents], float(radius), source)  # noqa: E731
    return np.stack([draw(set_rng(seed, i)) for i in range(count)])


def _integer(flag: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise FlagError(flag, f"found {value!r}, expected an integer ≥ {minimum}")
    return int(value)


def _test(test: PointTest, points: np.ndarray, name: str) -> np.ndarray:
    out = np.asarray(test(points))
    if out.shape != points.shape[:-1]:
        raise ValueError(f"{name} returned shape {out.shape} for {points.shape[0]} points, expected "
                         f"{points.shape[:-1]}")
    return out.astype(bool)


def _free_share(free, lower: np.ndarray, upper: np.ndarray) -> float:
    """Share of a PROBE² cell-centred lattice over the box that is free (deterministic, seed-free)."""
    t = (np.arange(PROBE) + 0.5) / PROBE
    xs, ys = lower[0] + t * (upper[0] - lower[0]), lower[1] + t * (upper[1] - lower[1])
    lattice = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    return float(free(lattice).mean())


def _uniform_set(rng, free, lower, upper, n_agents: int, source: str) -> np.ndarray:
    accepted: list[np.ndarray] = []
    found, tries = 0, 0
    while found < n_agents:
        if tries >= MAX_TRIES_PER_START * n_agents:
            raise ProblemError(source, "ensemble.starts",
                               f"found {found} of {n_agents} free starts after {tries} uniform draws, "
                               "expected room outside the holes and no-go zones")
        candidates = rng.uniform(lower, upper, size=(BATCH, 2))
        tries += BATCH
        good = candidates[free(candidates)][:n_agents - found]
        accepted.append(good)
        found += len(good)
    return np.concatenate(accepted)


def _jitter_set(rng, free, starts: np.ndarray, radius: float, source: str) -> np.ndarray:
    out = np.empty_like(starts)
    for j, start in enumerate(starts):
        for _ in range(MAX_TRIES_PER_START // JITTER_BATCH):
            # Uniform in the disc: r = R·√u (area element), θ uniform.
            r = radius * np.sqrt(rng.uniform(size=JITTER_BATCH))
            theta = rng.uniform(0.0, 2.0 * math.pi, size=JITTER_BATCH)
            candidates = start + np.stack([r * libm.cos(theta), r * libm.sin(theta)], axis=-1)
            good = np.flatnonzero(free(candidates))
            if len(good):
                out[j] = candidates[good[0]]
                break
        else:
            raise ProblemError(source, "ensemble.starts",
                               f"no point within radius {radius:g} of agents.start[{j + 1}] = {start.tolist()} "
                               f"is inside the domain and outside every hole and no-go zone after "
                               f"{MAX_TRIES_PER_START} draws, expected room around the start")
    return out


# ---------------------------------------------------------------------------------------------
# Statistics

def summarize_ensemble(rows, baseline: str = "greedy", *, confidence: float = 0.95, n_resamples: int = 9999,
                       seed: int = 0) -> dict:
    """The ensemble's statistics, a JSON-ready dict (floats, ints, strings, None; never NaN)::

        {"baseline", "confidence", "n_resamples", "seed", "interval", "ratio_interval", "test",
         "n_sets", "n_runs", "n_failed",
         "methods": [{"method", "n", "n_failed", "failed_sets",
                      "V_integral": {"n", "mean", "median", "sd", "ci_low", "ci_high", "ci_reason"},
                      "V_final": {…same…},
                      "ratio": None for the baseline, else
                               {"n", "mean", "median", "ci_low", "ci_high", "ci_method", "ci_reason",
                                "beats", "n_beats", "n_ties", "wilcoxon_statistic", "wilcoxon_p",
                                "p_reason"}}, …]}

    Methods in order of first appearance, the baseline first. A figure that cannot be computed is None
    with its ``*_reason``. The bootstrap uses ``numpy.random.default_rng(seed)`` afresh per method, so
    a method's figures do not depend on which other methods are present.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence: found {confidence!r}, expected a number in (0, 1)")
    if isinstance(n_resamples, bool) or not isinstance(n_resamples, int) or n_resamples < 1:
        raise ValueError(f"n_resamples: found {n_resamples!r}, expected an integer ≥ 1")
    rows = [_check_row(row, i) for i, row in enumerate(rows)]
    order = list(dict.fromkeys(r["method"] for r in rows))
    if baseline in order:
        order.remove(baseline)
        order.insert(0, baseline)
    by_method: dict[str, dict[int, dict]] = {m: {} for m in order}
    for i, row in enumerate(rows):
        if row["set"] in by_method[row["method"]]:
            raise ProblemError("<rows>", f"rows[{i}]", f"found a second run of {row['method']!r} on set "
                                                        f"{row['set']}, expected one run per method and set")
        by_method[row["method"]][row["set"]] = row

    def good(method: str) -> dict[int, dict]:
        return {s: r for s, r in sorted(by_method[method].items()) if r["error"] is None}

    base = good(baseline) if baseline in by_method else {}
    methods = []
    for method in order:
        ok = good(method)
        failed = sorted(s for s, r in by_method[method].items() if r["error"] is not None)
        entry = {
            "method": method, "n": len(ok), "n_failed": len(failed), "failed_sets": failed,
            "V_integral": describe([r["V_integral"] for r in ok.values()], confidence),
            "V_final": describe([r["V_final"] for r in ok.values()], confidence),
            "ratio": None,
        }
        if method != baseline:
            sets = [s for s in ok if s in base]
            entry["ratio"] = paired_ratio([ok[s]["V_integral"] for s in sets],
                                          [base[s]["V_integral"] for s in sets],
                                          confidence=confidence, n_resamples=n_resamples, seed=seed,
                                          baseline_missing=not base, baseline=baseline)
        methods.append(entry)
    return {
        "baseline": baseline, "confidence": float(confidence), "n_resamples": n_resamples, "seed": seed,
        "interval": INTERVAL, "ratio_interval": RATIO_INTERVAL, "test": TEST,
        "n_sets": len({r["set"] for r in rows}), "n_runs": len(rows),
        "n_failed": sum(m["n_failed"] for m in methods), "methods": methods,
    }


def describe(values, confidence: float = 0.95) -> dict:
    """n, mean, median, sample sd (ddof 1) and the t-interval of the mean of ``values``."""
    x = np.asarray(values, dtype=float)
    n = len(x)
    out = {"n": n, "mean": None, "median": None, "sd": None, "ci_low": None, "ci_high": None,
           "ci_reason": None}
    if n == 0:
        out["ci_reason"] = "no successful run"
        return out
    out["mean"], out["median"] = float(np.mean(x)), float(np.median(x))
    if n < 2:
        out["ci_reason"] = "fewer than 2 runs"
        return out
    from scipy import stats

    sd = float(np.std(x, ddof=1))
    half = float(stats.t.ppf(0.5 + confidence / 2.0, n - 1)) * sd / math.sqrt(n)
    out.update(sd=sd, ci_low=out["mean"] - half, ci_high=out["mean"] + half)
    return out


def paired_ratio(method_V, baseline_V, *, confidence: float = 0.95, n_resamples: int = 9999, seed: int = 0,
                 baseline_missing: bool = False, baseline: str = "greedy") -> dict:
    """The paired comparison of one method against the baseline on the same start sets
    (``method_V[s]`` and ``baseline_V[s]`` the V_integral of set s): see ``summarize_ensemble``."""
    a, b = np.asarray(method_V, dtype=float), np.asarray(baseline_V, dtype=float)
    n = len(a)
    out = {"n": n, "mean": None, "median": None, "ci_low": None, "ci_high": None, "ci_method": None,
           "ci_reason": None, "beats": None, "n_beats": 0, "n_ties": 0, "wilcoxon_statistic": None,
           "wilcoxon_p": None, "p_reason": None}
    if n == 0:
        reason = (f"baseline {baseline!r} has no successful run" if baseline_missing
                  else f"no start set where both this method and {baseline!r} ran")
        out["ci_reason"] = out["p_reason"] = reason
        return out
    ratio, diff = a / b, a - b
    out.update(mean=float(np.mean(ratio)), median=float(np.median(ratio)),
               n_beats=int(np.sum(a < b)), n_ties=int(np.sum(a == b)), beats=float(np.mean(a < b)))
    if n < 2:
        out["ci_reason"] = out["p_reason"] = "fewer than 2 paired start sets"
        return out
    out["ci_low"], out["ci_high"], out["ci_method"], out["ci_reason"] = bootstrap_mean_ci(
        ratio, confidence=confidence, n_resamples=n_resamples, seed=seed)
    out["wilcoxon_statistic"], out["wilcoxon_p"], out["p_reason"] = wilcoxon_p(diff)
    return out


def bootstrap_mean_ci(sample, *, confidence: float = 0.95, n_resamples: int = 9999, seed: int = 0):
    """(low, high, method, reason) of scipy.stats.bootstrap's CI of the mean of ``sample``: BCa, or
    percentile when BCa is degenerate (e.g. a constant sample, whose acceleration is 0/0)."""
    from scipy import stats

    x = np.asarray(sample, dtype=float)
    if len(x) < 2:
        return None, None, None, "fewer than 2 values"
    for method in ("BCa", "percentile"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")     # scipy's DegenerateDataWarning: handled by the fallback
            ci = stats.bootstrap((x,), np.mean, n_resamples=n_resamples, confidence_level=confidence,
                                 method=method, vectorized=True, rng=np.random.default_rng(seed)
                                 ).confidence_interval
        low, high = float(ci.low), float(ci.high)
        if math.isfinite(low) and math.isfinite(high):
            return low, high, method, None
    return None, None, None, "the bootstrap distribution is degenerate"


def wilcoxon_p(differences):
    """(statistic, p, reason) of scipy.stats.wilcoxon on the paired differences (two-sided, zeros
    dropped, scipy's default exact/approximate choice); None, None, reason when undefined."""
    from scipy import stats

    d = np.asarray(differences, dtype=float)
    if len(d) < 2:
        return None, None, "fewer than 2 paired start sets"
    if not np.any(d != 0):
        return None, None, "every paired difference is zero"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = stats.wilcoxon(d)
    stat, p = float(res.statistic), float(res.pvalue)
    if not (math.isfinite(stat) and math.isfinite(p)):
        return None, None, "scipy.stats.wilcoxon gave no finite p-value"
    return stat, p, None


def _check_row(row, i: int) -> dict:
    where = "<rows>"
    try:
        method, index, error = row["method"], row["set"], row.get("error")
        V_int, V_fin = row.get("V_integral"), row.get("V_final")
    except (KeyError, TypeError, AttributeError):
        raise ProblemError(where, f"rows[{i}]", f"found {row!r}, expected a dict with method, set, "
                                                "V_integral, V_final, error") from None
    if not isinstance(method, str) or not method:
        raise ProblemError(where, f"rows[{i}].method", f"found {method!r}, expected a method name")
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
        raise ProblemError(where, f"rows[{i}].set", f"found {index!r}, expected a start-set index ≥ 0")
    if error is not None and (not isinstance(error, str) or not error):
        raise ProblemError(where, f"rows[{i}].error", f"found {error!r}, expected None or a message")
    if error is None:
        for name, v, low in (("V_integral", V_int, "> 0"), ("V_final", V_fin, "≥ 0")):
            if (isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer))
                    or not math.isfinite(v) or (v <= 0 if name == "V_integral" else v < 0)):
                raise ProblemError(where, f"rows[{i}].{name}", f"found {v!r}, expected a finite value {low} "
                                                               "(or an error for a failed run)")
    V_int = None if V_int is None else float(V_int)
    V_fin = None if V_fin is None else float(V_fin)
    return {"method": method, "set": int(index), "V_integral": V_int, "V_final": V_fin, "error": error}


# ---------------------------------------------------------------------------------------------
# CSV and table

def ensemble_csv(rows) -> bytes:
    """One line per run, columns ``CSV_COLUMNS``; floats as repr (they read back bit-exactly), a missing
    value or no error as an empty field. UTF-8, "\\n" line ends."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for i, row in enumerate(rows):
        r = _check_row(row, i)
        writer.writerow([r["method"], str(r["set"]), _float_field(r["V_integral"]), _float_field(r["V_final"]),
                         r["error"] or ""])
    return buf.getvalue().encode("utf-8")


def _float_field(v: float | None) -> str:
    return "" if v is None else repr(float(v))


def read_ensemble_csv(raw: bytes | str, source: str = "ensemble.csv") -> list[dict]:
    """The rows of an ``ensemble_csv`` file, exactly as they were written (in order)."""
    text = raw.decode("utf-8") if isinstance(raw, (bytes, bytearray)) else raw
    reader = csv.reader(io.StringIO(text, newline=""))
    header = next(reader, None)
    if header is None or tuple(header) != CSV_COLUMNS:
        raise ProblemError(source, "header", f"found {header!r}, expected {','.join(CSV_COLUMNS)}")
    rows = []
    for line, fields in enumerate(reader, start=2):
        if len(fields) != len(CSV_COLUMNS):
            raise ProblemError(source, f"line {line}", f"found {len(fields)} fields, expected {len(CSV_COLUMNS)}")
        method, index, V_int, V_fin, error = fields
        try:
            index = int(index)
        except ValueError:
            raise ProblemError(source, f"line {line}.set", f"found {index!r}, expected an integer") from None
        values = []
        for name, v in (("V_integral", V_int), ("V_final", V_fin)):
            try:
                values.append(None if v == "" else float(v))
            except ValueError:
                raise ProblemError(source, f"line {line}.{name}", f"found {v!r}, expected a number") from None
        rows.append({"method": method, "set": index, "V_integral": values[0], "V_final": values[1],
                     "error": error or None})
    for i, row in enumerate(rows):
        try:
            _check_row(row, i)
        except ProblemError as e:
            raise ProblemError(source, f"line {i + 2}", e.message) from None
    return rows


def format_ensemble_table(summary: dict) -> str:
    """The summary as a fixed-width text table, one method a line, with the failed runs and what each
    interval and test is underneath."""
    base, conf = summary["baseline"], summary["confidence"]
    pct = f"{100 * conf:g} %"
    head = (f"{'method':<22} {'n':>4} {'V_integral mean ± ' + pct + ' CI':>30} {'median':>10} "
            f"{'ratio to ' + base + ' [' + pct + ' CI]':>30} {'beats':>6} {'p':>9}")
    lines = [head, "-" * len(head)]
    for m in summary["methods"]:
        v, r = m["V_integral"], m["ratio"]
        if v["mean"] is None:
            mean = "-"
        elif v["ci_low"] is None:
            mean = _num(v["mean"])
        else:
            mean = f"{_num(v['mean'])} ± {_num(v['ci_high'] - v['mean'])}"
        median = "-" if v["median"] is None else _num(v["median"])
        if m["method"] == base:
            ratio, beats, p = "1 (baseline)", "-", "-"
        elif r["mean"] is None:
            ratio, beats, p = "-", "-", "-"
        else:
            ci = "" if r["ci_low"] is None else f" [{r['ci_low']:.3f}, {r['ci_high']:.3f}]"
            ratio = f"{r['mean']:.3f}{ci}"
            beats = f"{100 * r['beats']:.0f} %"
            p = "-" if r["wilcoxon_p"] is None else f"{r['wilcoxon_p']:.2g}"
        lines.append(f"{m['method']:<22} {m['n']:>4} {mean:>30} {median:>10} {ratio:>30} {beats:>6} {p:>9}")
    failed = [m for m in summary["methods"] if m["n_failed"]]
    if failed:
        detail = "; ".join(f"{m['method']}: {m['n_failed']} (sets {', '.join(map(str, m['failed_sets']))})"
                           for m in failed)
        lines.append(f"failed runs: {summary['n_failed']} of {summary['n_runs']}, excluded from every figure "
                     f"— {detail}")
    else:
        lines.append(f"failed runs: 0 of {summary['n_runs']}")
    lines.append(f"{summary['n_sets']} start sets. CI: {pct} {INTERVAL}. Ratio: mean over the start sets "
                 f"where both ran of V_integral(method)/V_integral({base}), {pct} bootstrap CI "
                 f"({summary['n_resamples']} resamples, seed {summary['seed']}; BCa, or percentile when "
                 f"degenerate). Beats: share of those sets with strictly lower V_integral. p: {TEST}.")
    return "\n".join(lines)


def _num(x: float) -> str:
    return f"{x:.5g}" if abs(x) < 1e5 else f"{x:.4e}"
