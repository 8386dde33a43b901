"""The thresholds' calendar of the density core (``kernels.calendar_arrays`` and the kernels on it)
against a plain model: the cells it takes at each M are those a scan of every tracked key and threshold
takes, with a ring small enough that keys wrap around it and spill past it; and a ledger on such a ring
deposits to the same bits as one on the default ring, and to an independent recomputation."""
from __future__ import annotations

import numpy as np
import pytest

from ergoplan.density import DensityLedger, Grid
from ergoplan.density import kernels as K


class Model:
    """What the calendar must do, by scanning: tracked cells with their keys, taken when key < M (a
    cell no longer in P dropped, one whose threshold is still ≥ M tracked again at it)."""

    def __init__(self):
        self.keys: dict[int, float] = {}

    def due(self, positive, thresholds, M, M_last):
        taken = set()
        for c, k in list(self.keys.items()):
            if k < M:
                del self.keys[c]
                if not positive[c]:
                    continue
                if thresholds[c] >= M:
                    if thresholds[c] < M_last:
                        self.keys[c] = thresholds[c]
                else:
                    taken.add(c)
        return taken


def tracked(slot, key):
    cells = np.flatnonzero(slot >= 0)
    return {int(c): float(key[c]) for c in cells}


def lists_consistent(nxt, slot, head):
    """Every tracked cell is in exactly the list of its slot."""
    seen = set()
    for s, h in enumerate(head):
        c = int(h)
        while c >= 0:
            assert slot[c] == s and c not in seen
            seen.add(c)
            c = int(nxt[c])
    assert seen == set(np.flatnonzero(slot >= 0).tolist())


@pytest.mark.parametrize("buckets, M_last", [(2, np.inf), (4, 150.0), (4096, np.inf)])
def test_the_calendar_takes_what_a_scan_of_every_key_takes(rng, buckets, M_last):
    n = 60
    key, nxt, slot, head, cal = K.calendar_arrays(n, buckets)
    S, rs = np.zeros(n), np.ones(n)   # a cell's threshold S/ρ* is S
    positive = np.zeros(n, dtype=np.bool_)
    popped = np.zeros(n, dtype=np.int64)
    model = Model()
    M = 0.0
    for _ in range(400):
        M += float(rng.choice([0.0, 0.5, 1.0, 3.0, 7.25, 40.0]))   # M only grows, not always by whole deposits
        for c in rng.choice(n, 8, replace=False):
            c = int(c)
            if not positive[c] and rng.random() < 0.7:   # into P
                positive[c] = True
                # its threshold (S only grows) at or above M, up to beyond the ring; a new key at or below it
                S[c] = max(S[c], M + float(rng.choice([0.0, rng.uniform(0, 3), rng.uniform(0, 3 * buckets), 1e6])))
                if slot[c] < 0:
                    value = S[c] - float(rng.choice([0.0, rng.uniform(0, S[c] - M)]))
                    K._cal_insert(key, nxt, slot, head, cal, c, value)
                    model.keys[c] = value
            elif positive[c] and rng.random() < 0.3:   # out of P: it stays tracked
                positive[c] = False
            elif positive[c]:   # a deposit raised the threshold; the key stays a lower bound
                S[c] += float(rng.uniform(0, 5))
        count = K._cal_due(S, rs, positive, key, nxt, slot, head, cal, M, M_last, popped)
        taken = set(popped[:count].tolist())
        assert taken == model.due(positive, S, M, M_last)
        positive[list(taken)] = False
        assert tracked(slot, key) == model.keys
        assert cal[K.CAL_CURSOR] == int(np.floor(M))
        lists_consistent(nxt, slot, head)


def test_a_ring_that_is_not_a_power_of_two_is_refused():
    with pytest.raises(ValueError, match="power of two"):
        K.calendar_arrays(10, 6)


@pytest.mark.parametrize("max_steps", [None, 12])
def test_a_ledger_on_a_tiny_ring_deposits_the_same_bits(tiny_problem, oracle_for, rng, max_steps):
    """Keys wrap around a ring of two buckets and most of them spill: V_k is the default ring's to the
    bit and the oracle's; past the announced horizon (12 steps) as well."""
    grid = Grid.from_problem(tiny_problem)
    N, steps = 3, 90
    positions = np.empty((steps + 1, N, 2))
    positions[0] = tiny_problem.starts(N)
    for k in range(steps):
        positions[k + 1] = np.clip(positions[k] + rng.normal(0, 2, (N, 2)), [0, 0], [60, 40])
    wide, tiny = DensityLedger(grid, N, max_steps=max_steps), DensityLedger(grid, N, max_steps=max_steps)
    tiny._key, tiny._nxt, tiny._slot, tiny._head, tiny._cal = K.calendar_arrays(grid.n_cells, 2)
    V_wide = np.array([wide.deposit(p) for p in positions])
    V_tiny = np.array([tiny.deposit(p) for p in positions])
    assert V_tiny.tobytes() == V_wide.tobytes()
    assert (tiny._cal[K.CAL_SPILL] < 2**62) and np.count_nonzero(tiny._slot == 2) > 0   # the spill was used
    np.testing.assert_allclose(V_tiny, oracle_for(tiny_problem).V_series(positions), rtol=0, atol=1e-12)
    lists_consistent(tiny._nxt, tiny._slot, tiny._head)
