"""``ergoplan.ensemble``: start-set draws (reproducible, prefix-stable, outside holes, inside the domain,
jitter within its radius), the statistics against hand computations and scipy, failed runs excluded
and counted, the CSV round trip, the table, and bad input naming its field."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from ergoplan import ensemble as ens
from ergoplan.ensemble import (StartRegion, bootstrap_mean_ci, draw_start_sets, ensemble_csv,
                               format_ensemble_table, read_ensemble_csv, summarize_ensemble, wilcoxon_p)
from ergoplan.errors import FlagError, ProblemError

LOWER, UPPER = (0.0, 0.0), (60.0, 40.0)
HOLES = ((15.0, 20.0, 6.0), (45.0, 15.0, 5.0))       # (x, y, radius): two discs, world units
STARTS = np.array([[30.0, 35.0], [5.0, 5.0], [55.0, 35.0], [59.5, 0.5]])


def in_any_hole(points):
    p = np.asarray(points)
    return np.any([np.hypot(p[..., 0] - x, p[..., 1] - y) <= r for x, y, r in HOLES], axis=0)


@pytest.fixture
def region():
    return StartRegion(LOWER, UPPER, in_any_hole, starts=STARTS, source="tiny.toml")


def by_hand_holes(points):
    """Independent of ``in_any_hole``: a loop over points and holes."""
    return np.array([any((px - x) ** 2 + (py - y) ** 2 <= r * r for x, y, r in HOLES) for px, py in points])


# ---------------------------------------------------------------------------------------------
# Draws

def test_uniform_draws_are_reproducible_and_seed_dependent(region):
    a = draw_start_sets(region, 3, 20, 11)
    b = draw_start_sets(region, 3, 20, 11)
    c = draw_start_sets(region, 3, 20, 12)
    assert a.shape == (20, 3, 2) and a.dtype == np.float64
    assert np.array_equal(a, b)
    assert not np.any(np.all(a == c, axis=-1))
    # the sets of one ensemble differ from each other
    assert len({s.tobytes() for s in a}) == 20


@pytest.mark.parametrize("kind, radius", [("uniform", None), ("jitter", 2.5)])
def test_set_i_does_not_depend_on_the_ensemble_size(region, kind, radius):
    small = draw_start_sets(region, 3, 30, 5, kind=kind, radius=radius)
    large = draw_start_sets(region, 3, 100, 5, kind=kind, radius=radius)
    assert np.array_equal(small, large[:30])
    assert np.array_equal(draw_start_sets(region, 3, 1, 5, kind=kind, radius=radius), large[:1])


def test_uniform_starts_are_inside_the_domain_and_outside_every_hole(region):
    sets = draw_start_sets(region, 4, 250, 3)
    points = sets.reshape(-1, 2)
    assert np.all(points >= LOWER) and np.all(points <= UPPER)
    assert not by_hand_holes(points).any()
    # uniform over the free area: the share right of x = 30 is the free area there over the total
    free_left = 30 * 40 - math.pi * 6 ** 2
    free_right = 30 * 40 - math.pi * 5 ** 2
    share = np.mean(points[:, 0] > 30.0)
    expected = free_right / (free_left + free_right)
    sigma = math.sqrt(expected * (1 - expected) / len(points))
    assert abs(share - expected) < 4 * sigma


def test_uniform_starts_avoid_the_no_go_mask(region):
    wall = lambda p: (p[..., 0] > 20.0) & (p[..., 0] < 40.0)  # noqa: E731
    blocked = StartRegion(LOWER, UPPER, in_any_hole, blocked=wall, source="tiny.toml")
    points = draw_start_sets(blocked, 3, 100, 0).reshape(-1, 2)
    assert not np.any((points[:, 0] > 20.0) & (points[:, 0] < 40.0))
    assert not by_hand_holes(points).any()


def test_jitter_stays_within_its_radius_of_the_problem_starts(region):
    radius = 3.0
    sets = draw_start_sets(region, 4, 200, 9, kind="jitter", radius=radius)
    assert sets.shape == (200, 4, 2)
    dist = np.linalg.norm(sets - STARTS[None], axis=-1)
    assert np.all(dist <= radius + 1e-12)
    assert dist.max() > 0.9 * radius            # the whole disc is used, not a smaller one
    points = sets.reshape(-1, 2)
    # agent 3 starts 0.5 from the corner: redrawn until inside the domain
    assert np.all(points >= LOWER) and np.all(points <= UPPER)
    assert not by_hand_holes(points).any()
    # uniform in the disc: the share within R/2 of an unconstrained start is 1/4
    inner = np.mean(dist[:, 0] <= radius / 2)
    assert abs(inner - 0.25) < 4 * math.sqrt(0.25 * 0.75 / 200)


def test_jitter_redraws_a_start_next_to_a_hole(region):
    near = StartRegion(LOWER, UPPER, in_any_hole, starts=np.array([[22.0, 20.0]]), source="tiny.toml")
    points = draw_start_sets(near, 1, 300, 1, kind="jitter", radius=2.0)[:, 0]
    assert not by_hand_holes(points).any()
    assert np.all(np.linalg.norm(points - [22.0, 20.0], axis=-1) <= 2.0 + 1e-12)


def test_no_room_for_starts_is_a_problem_error():
    everywhere = lambda p: np.ones(p.shape[:-1], dtype=bool)  # noqa: E731
    with pytest.raises(ProblemError) as e:
        draw_start_sets(StartRegion(LOWER, UPPER, everywhere, source="full.toml"), 2, 3, 0)
    assert e.value.field == "ensemble.starts" and e.value.source == "full.toml"
    # a sliver of 0.05 % free: below the 0.1 % floor
    sliver = lambda p: p[..., 0] > 0.0005 * 60.0  # noqa: E731
    with pytest.raises(ProblemError, match="0.1%") as e:
        draw_start_sets(StartRegion(LOWER, UPPER, sliver), 2, 3, 0)
    assert e.value.field == "ensemble.starts"


def test_rejection_sampling_gives_up_after_a_bounded_number_of_draws():
    # free only on the probe lattice itself: the probe passes, a continuous draw never lands there
    t = (np.arange(ens.PROBE) + 0.5) / ens.PROBE

    def off_lattice(p):
        on_x = np.isin(p[..., 0], LOWER[0] + t * (UPPER[0] - LOWER[0]))
        on_y = np.isin(p[..., 1], LOWER[1] + t * (UPPER[1] - LOWER[1]))
        return ~(on_x & on_y)

    with pytest.raises(ProblemError, match="after") as e:
        draw_start_sets(StartRegion(LOWER, UPPER, off_lattice), 2, 1, 0)
    assert e.value.field == "ensemble.starts"


def test_jitter_around_a_start_buried_in_a_hole_is_a_problem_error():
    buried = StartRegion(LOWER, UPPER, in_any_hole, starts=np.array([[15.0, 20.0]]), source="b.toml")
    with pytest.raises(ProblemError, match=r"agents.start\[1\]") as e:   # counted from 1, as everywhere
        draw_start_sets(buried, 1, 2, 0, kind="jitter", radius=1.0)
    assert e.value.field == "ensemble.starts"


@pytest.mark.parametrize("radius", [0.0, -1.0, None, float("nan"), float("inf"), 1e300])   # 1e300: past the diagonal
def test_a_jitter_radius_must_be_positive(region, radius):
    with pytest.raises(ProblemError) as e:
        draw_start_sets(region, 2, 3, 0, kind="jitter", radius=radius)
    assert e.value.field == "ensemble.radius" and "tiny.toml" in str(e.value)


def test_bad_flags_and_fields(region):
    with pytest.raises(FlagError) as e:
        draw_start_sets(region, 2, 0, 0)
    assert e.value.flag == "--ensemble" and str(e.value) == "--ensemble: found 0, expected an integer ≥ 1"
    with pytest.raises(FlagError) as e:   # refused before any set is drawn (10⁸ took hours to draw)
        draw_start_sets(region, 2, 10 ** 8, 0)
    assert str(e.value) == "--ensemble: found 100000000, expected at most 100,000 start sets"
    with pytest.raises(FlagError) as e:
        draw_start_sets(region, 2, 3, -1)
    assert e.value.flag == "--seed"
    with pytest.raises(FlagError) as e:
        draw_start_sets(region, 0, 3, 0)
    assert e.value.flag == "--agents"
    with pytest.raises(FlagError, match="lists only 4 starts") as e:
        draw_start_sets(region, 5, 3, 0, kind="jitter", radius=1.0)
    assert e.value.flag == "--agents"
    with pytest.raises(ProblemError) as e:
        draw_start_sets(region, 2, 3, 0, kind="gaussian")
    assert e.value.field == "ensemble.kind"
    with pytest.raises(ProblemError) as e:
        draw_start_sets(region, 2, 3, 0, kind="uniform", radius=2.0)
    assert e.value.field == "ensemble.radius"
    with pytest.raises(ProblemError) as e:
        draw_start_sets(StartRegion(UPPER, LOWER, in_any_hole), 2, 3, 0)
    assert e.value.field == "domain"


# ---------------------------------------------------------------------------------------------
# Statistics: a hand-made ensemble

def row(method, s, V, Vf=None, error=None):
    """One run; V_final defaults to V_integral/100."""
    if Vf is None and V is not None:
        Vf = V / 100
    return {"method": method, "set": s, "V_integral": V, "V_final": Vf, "error": error}


# greedy on sets 0..3 (set 4 failed); planned on 0..4; smc ran only on set 2 (sets 0, 1 failed).
HAND_ROWS = (
    [row("planned", s, V) for s, V in enumerate([8.0, 20.0, 24.0, 50.0, 3.0])]
    + [row("greedy", s, V) for s, V in enumerate([10.0, 20.0, 30.0, 40.0])]
    + [row("greedy", 4, None, error="solver broke")]
    + [row("smc", 0, None, error="no peer"), row("smc", 1, None, error="no peer"), row("smc", 2, 27.0)]
)
T_975_3 = 3.182446305284263       # Student t, 97.5 % quantile, 3 degrees of freedom (tables)


@pytest.fixture(scope="module")
def hand():
    return summarize_ensemble(HAND_ROWS, n_resamples=199, seed=3)


def test_hand_means_medians_and_counts(hand):
    names = [m["method"] for m in hand["methods"]]
    assert names == ["greedy", "planned", "smc"]                   # the baseline first
    g, p, s = hand["methods"]
    assert (hand["n_sets"], hand["n_runs"], hand["n_failed"]) == (5, 13, 3)
    assert (g["n"], g["n_failed"], g["failed_sets"]) == (4, 1, [4])
    assert (p["n"], p["n_failed"], p["failed_sets"]) == (5, 0, [])
    assert (s["n"], s["n_failed"], s["failed_sets"]) == (1, 2, [0, 1])
    assert g["V_integral"]["mean"] == 25.0 and g["V_integral"]["median"] == 25.0
    assert p["V_integral"]["mean"] == 21.0 and p["V_integral"]["median"] == 20.0
    assert p["V_final"]["mean"] == pytest.approx(0.21, rel=1e-15)
    assert s["V_integral"]["mean"] == 27.0 and s["V_integral"]["ci_low"] is None
    assert s["V_integral"]["ci_reason"] == "fewer than 2 runs"
    assert g["ratio"] is None


def test_t_interval_against_a_hand_computation(hand):
    g = hand["methods"][0]["V_integral"]
    sd = math.sqrt((15 ** 2 + 5 ** 2 + 5 ** 2 + 15 ** 2) / 3)
    half = T_975_3 * sd / 2
    assert g["sd"] == pytest.approx(sd, rel=1e-14)
    assert g["ci_low"] == pytest.approx(25 - half, rel=1e-12)
    assert g["ci_high"] == pytest.approx(25 + half, rel=1e-12)
    # 90 %: t_{0.95, 3} = 2.353363434801823
    g90 = summarize_ensemble(HAND_ROWS, confidence=0.90, n_resamples=99)["methods"][0]["V_integral"]
    assert g90["ci_high"] - 25 == pytest.approx(2.353363434801823 * sd / 2, rel=1e-12)


def test_paired_ratio_uses_only_sets_where_both_ran(hand):
    r = hand["methods"][1]["ratio"]
    # sets 0..3 (greedy failed on 4): 8/10, 20/20, 24/30, 50/40
    assert r["n"] == 4
    assert r["mean"] == pytest.approx((0.8 + 1.0 + 0.8 + 1.25) / 4, rel=1e-15)
    assert r["median"] == pytest.approx(0.9, rel=1e-15)
    assert (r["n_beats"], r["n_ties"], r["beats"]) == (2, 1, 0.5)
    assert r["ci_low"] <= r["mean"] <= r["ci_high"]
    assert r["ci_method"] in ("BCa", "percentile")
    # Wilcoxon on the differences −2, 0, −6, 10, as scipy computes it
    assert r["wilcoxon_p"] == stats.wilcoxon([-2.0, 0.0, -6.0, 10.0]).pvalue
    smc = hand["methods"][2]["ratio"]
    assert smc["n"] == 1 and smc["mean"] == pytest.approx(0.9) and smc["beats"] == 1.0
    assert smc["ci_low"] is None and smc["wilcoxon_p"] is None
    assert smc["ci_reason"] == smc["p_reason"] == "fewer than 2 paired start sets"


def test_failed_runs_enter_no_statistic():
    clean = [r for r in HAND_ROWS if r["error"] is None]
    a = summarize_ensemble(HAND_ROWS, n_resamples=99)
    b = summarize_ensemble(clean, n_resamples=99)
    for ma, mb in zip(a["methods"], b["methods"]):
        assert ma["V_integral"] == mb["V_integral"] and ma["V_final"] == mb["V_final"]
        assert ma["ratio"] == mb["ratio"]
    # a failed run may still carry numbers: they are ignored all the same
    poisoned = HAND_ROWS + [row("planned", 7, 1e-9, error="diverged")]
    c = summarize_ensemble(poisoned, n_resamples=99)
    assert c["methods"][1]["V_integral"] == a["methods"][1]["V_integral"]
    assert c["methods"][1]["n_failed"] == 1 and c["methods"][1]["failed_sets"] == [7]


def test_wilcoxon_exact_hand_value_and_degenerate_cases():
    # five sets, every one won: all signs negative, exact two-sided p = 2 · (1/2)^5
    rows = [row("greedy", s, 10.0 + s) for s in range(5)] + [row("planned", s, 10.0 - 1.0) for s in range(5)]
    r = summarize_ensemble(rows, n_resamples=99)["methods"][1]["ratio"]
    assert r["wilcoxon_p"] == pytest.approx(0.0625, rel=1e-12)
    assert r["wilcoxon_statistic"] == 0.0 and r["beats"] == 1.0
    assert wilcoxon_p([0.0, 0.0, 0.0]) == (None, None, "every paired difference is zero")
    assert wilcoxon_p([1.5]) == (None, None, "fewer than 2 paired start sets")
    rng = np.random.default_rng(4)
    d = rng.normal(0.3, 1.0, size=40)
    assert wilcoxon_p(d)[1] == stats.wilcoxon(d).pvalue


def test_identical_methods_have_ratio_one_and_no_p_value():
    rows = [row(m, s, 5.0 + s) for m in ("greedy", "copy") for s in range(6)]
    r = summarize_ensemble(rows, n_resamples=99)["methods"][1]["ratio"]
    assert r["mean"] == 1.0 and r["beats"] == 0.0 and r["n_ties"] == 6
    assert (r["ci_low"], r["ci_high"], r["ci_method"]) == (1.0, 1.0, "percentile")   # BCa is 0/0 here
    assert r["wilcoxon_p"] is None and r["p_reason"] == "every paired difference is zero"


def test_a_missing_baseline_is_reported_not_raised():
    s = summarize_ensemble([row("planned", 0, 3.0), row("planned", 1, 4.0)], n_resamples=99)
    r = s["methods"][0]["ratio"]
    assert r["n"] == 0 and r["mean"] is None and "baseline 'greedy' has no successful run" in r["ci_reason"]


def test_bootstrap_ci_contains_the_true_mean_ratio_and_is_reproducible():
    rng = np.random.default_rng(20)
    ratios = rng.uniform(0.7, 0.9, size=60)             # true mean ratio 0.8
    low, high, method, reason = bootstrap_mean_ci(ratios, n_resamples=999, seed=1)
    assert method == "BCa" and reason is None and low < 0.8 < high
    # width close to the normal-theory 2·1.96·σ/√n, σ = 0.2/√12
    assert high - low == pytest.approx(2 * 1.96 * (0.2 / math.sqrt(12)) / math.sqrt(60), rel=0.25)
    assert bootstrap_mean_ci(ratios, n_resamples=999, seed=1) == (low, high, method, reason)
    assert bootstrap_mean_ci(ratios, n_resamples=999, seed=2)[:2] != (low, high)
    # coverage over 100 synthetic ensembles of 30 sets: near the nominal 95 %
    hits = 0
    for _ in range(100):
        x = rng.lognormal(mean=-0.2, sigma=0.1, size=30)     # true mean exp(−0.2 + 0.1²/2)
        lo, hi, _, _ = bootstrap_mean_ci(x, n_resamples=499, seed=0)
        hits += lo < math.exp(-0.2 + 0.005) < hi
    assert 85 <= hits <= 100


def test_summary_is_reproducible_and_order_independent():
    rng = np.random.default_rng(8)
    rows = [row(m, s, float(f * rng.uniform(90, 110))) for m, f in (("greedy", 1.0), ("planned", 0.8))
            for s in range(25)]
    a = summarize_ensemble(rows, n_resamples=299, seed=5)
    assert summarize_ensemble(rows, n_resamples=299, seed=5) == a
    shuffled = [rows[i] for i in rng.permutation(len(rows))]
    shuffled.sort(key=lambda r: r["method"] != "greedy")    # same method order, sets shuffled
    assert summarize_ensemble(shuffled, n_resamples=299, seed=5) == a
    r = a["methods"][1]["ratio"]
    assert r["ci_low"] < 0.8 < r["ci_high"] and r["beats"] > 0.9 and r["wilcoxon_p"] < 1e-4


@pytest.mark.parametrize("bad, field", [
    ({"method": "greedy", "set": 0, "V_integral": None, "V_final": 0.1, "error": None}, "rows[0].V_integral"),
    ({"method": "greedy", "set": 0, "V_integral": float("nan"), "V_final": 0.1, "error": None}, "rows[0].V_integral"),
    ({"method": "greedy", "set": -1, "V_integral": 1.0, "V_final": 0.1, "error": None}, "rows[0].set"),
    ({"method": "", "set": 0, "V_integral": 1.0, "V_final": 0.1, "error": None}, "rows[0].method"),
    ({"method": "greedy", "set": 0, "V_integral": 1.0, "V_final": 0.1, "error": ""}, "rows[0].error"),
    ({"method": "greedy", "V_integral": 1.0}, "rows[0]"),
])
def test_bad_rows_name_their_field(bad, field):
    with pytest.raises(ProblemError) as e:
        summarize_ensemble([bad], n_resamples=9)
    assert e.value.field == field


def test_a_second_run_on_the_same_set_is_rejected():
    with pytest.raises(ProblemError, match="second run") as e:
        summarize_ensemble([row("greedy", 0, 1.0), row("greedy", 0, 2.0)], n_resamples=9)
    assert e.value.field == "rows[1]"


# ---------------------------------------------------------------------------------------------
# CSV and table

def test_csv_round_trip_is_exact():
    rows = HAND_ROWS + [
        row("planned", 5, 0.1 + 0.2, 5e-324), row("greedy", 5, math.pi, 1e-300),
        row("planned", 6, float(np.float64(1) / 3), 0.0), row("greedy", 6, 2.0 ** 60, 2.0),
        row("smc", 3, None, error='broke, "badly": 3,4'),
    ]
    raw = ensemble_csv(rows)
    assert raw.splitlines()[0] == b"method,set,V_integral,V_final,error"
    back = read_ensemble_csv(raw)
    assert back == rows
    assert summarize_ensemble(back, n_resamples=199, seed=2) == summarize_ensemble(rows, n_resamples=199, seed=2)
    assert ensemble_csv(back) == raw
    # numpy scalars are written as plain reprs
    np_row = [{"method": "greedy", "set": np.int64(0), "V_integral": np.float64(0.1), "V_final": np.float64(0.2),
               "error": None}]
    assert ensemble_csv(np_row).splitlines()[1] == b"greedy,0,0.1,0.2,"


@pytest.mark.parametrize("raw, field", [
    (b"method,set,V\n", "header"),
    (b"method,set,V_integral,V_final,error\ngreedy,x,1.0,0.1,\n", "line 2.set"),
    (b"method,set,V_integral,V_final,error\ngreedy,0,one,0.1,\n", "line 2.V_integral"),
    (b"method,set,V_integral,V_final,error\ngreedy,0,1.0\n", "line 2"),
    (b"method,set,V_integral,V_final,error\ngreedy,0,,0.1,\n", "line 2"),
])
def test_a_bad_csv_names_its_line(raw, field):
    with pytest.raises(ProblemError) as e:
        read_ensemble_csv(raw, "out/ensemble.csv")
    assert e.value.field == field and e.value.source == "out/ensemble.csv"


def test_table_shows_the_figures_and_the_failed_runs(hand):
    table = format_ensemble_table(hand)
    lines = table.splitlines()
    assert lines[0].split()[:2] == ["method", "n"]
    assert len({len(line) for line in lines[:5]}) == 1             # fixed width
    greedy = next(line for line in lines if line.startswith("greedy "))
    half = T_975_3 * math.sqrt(500 / 3) / 2
    assert f"25 ± {half:.5g}" in greedy and "1 (baseline)" in greedy
    planned = next(line for line in lines if line.startswith("planned "))
    r = hand["methods"][1]["ratio"]
    assert f"0.963 [{r['ci_low']:.3f}, {r['ci_high']:.3f}]" in planned and "50 %" in planned
    smc = next(line for line in lines if line.startswith("smc "))
    assert "0.900" in smc and "100 %" in smc
    assert "failed runs: 3 of 13" in table and "smc: 2 (sets 0, 1)" in table and "greedy: 1 (sets 4)" in table
    assert "t-interval of the mean" in table and "Wilcoxon" in table


def test_an_ensemble_has_at_most_a_sweeps_runs():
    from ergoplan.compare import check_ensemble_runs

    check_ensemble_runs(50_000, 2)                    # 100,000 runs: the sweep's limit, allowed
    with pytest.raises(FlagError) as e:
        check_ensemble_runs(50_001, 2)
    assert str(e.value) == "--ensemble: found 50,001 start sets x 2 methods = 100,002 runs, expected at most 100,000"
