"""The centralised team MPC for agents in different holes (``TeamNLP(..., agent_holes=True)``): with the
flag off the NLP is today's; with it on, the problems of groups far apart, gathered into one
(``TeamNLP.gather``), score the sum of the groups' scores (the cross-group overlaps are exp(−huge) = 0).
(A solve of the gathered problem is not the groups' solves: sqpmethod's few iterations take one line
search and one QP tolerance for the whole problem. ``examples/bench_split_central.py`` measures by how much.)"""
from __future__ import annotations

import numpy as np
import pytest

from ergoplan.motion.mpc.config import MPCConfig
from ergoplan.motion.mpc.nlp import TeamNLP

LOWER, UPPER = np.zeros(2), np.full(2, 400.0)
MASS_COV = np.eye(2) * 3.0
V_MAX = 10.0


def _nlp(cfg, n, **kw):
    return TeamNLP(cfg, n, V_MAX, 1.0, LOWER, UPPER, MASS_COV, **kw)


def _cfg(**kw):
    return MPCConfig(**{"horizon": 3, "separation": 0.0, "control_weight": 1e-3, "trust_radius": 3.0, **kw})


def _group(nlp, rng, x0, mean, radius):
    """A group's (p, w, lam_x, lam_g): random local models (c̃ and W with gradient and Hessian) around
    a plan that walks from ``x0``, and random multipliers."""
    H, n = nlp.H, nlp.N
    u = rng.uniform(-0.5, 0.5, (H, n, 2)) * V_MAX
    x = x0[None] + np.cumsum(u, axis=0)
    models = rng.normal(0.0, 0.3, (H * n, 12))
    models[:, 6] = np.abs(models[:, 6])               # W ≥ 0 at the centre
    planes = None
    if nlp.K:
        planes = rng.normal(size=(H, n, nlp.K, 3))
    p = nlp.parameters(x0, models, x, mean, radius, planes)
    w = nlp.encode(u + rng.normal(0.0, 0.1, u.shape), x + rng.normal(0.0, 0.1, x.shape))
    return p, w, rng.normal(size=nlp.n_w), rng.normal(size=nlp.n_g)


@pytest.mark.parametrize("cfg", [_cfg(), _cfg(separation=1.5, zone_slots=2, zone_margin=0.1)],
                         ids=["plain", "separation+zones"])
def test_flag_off_is_todays_nlp(cfg):
    """Off (the default, or said): the same sizes, the layout's n_p, and the same objective to the bit
    at random (w, p); on, with every agent given the same hole, the same objective too."""
    rng = np.random.default_rng(1)
    N, H, K = 3, cfg.horizon, cfg.zone_slots
    default, off, on = _nlp(cfg, N), _nlp(cfg, N, agent_holes=False), _nlp(cfg, N, agent_holes=True)
    assert not default.agent_holes and on.agent_holes
    assert (default.n_w, default.n_g, default.n_p) == (off.n_w, off.n_g, off.n_p)
    assert default.n_p == 2 * N + 14 * N * H + 3 + 3 * H * N * K             # x0, models, mean + radius, planes
    assert on.n_p == default.n_p + 3 * (N - 1)                             # a mean and a radius per agent
    assert (on.n_w, on.n_g) == (default.n_w, default.n_g)
    assert default.objective.serialize() == off.objective.serialize()
    for _ in range(5):
        w, p = rng.normal(size=default.n_w), rng.normal(size=default.n_p)
        assert default.score(w, p) == off.score(w, p) == float(default.objective(w, p))
        x0, models, centres = rng.normal(size=(N, 2)), rng.normal(size=(H * N, 12)), rng.normal(size=(H, N, 2))
        planes = rng.normal(size=(H, N, K, 3)) if K else None
        mean, radius = rng.normal(size=2), 3.0
        p_off = off.parameters(x0, models, centres, mean, radius, planes)
        p_on = on.parameters(x0, models, centres, np.tile(mean, (N, 1)), np.full(N, radius), planes)
        assert p_on.size == on.n_p
        np.testing.assert_array_equal(on.planes(p_on), off.planes(p_off))
        assert on.score(w, p_on) == pytest.approx(off.score(w, p_off), rel=1e-14, abs=1e-14)
        lx, lg = rng.normal(size=off.n_w), rng.normal(size=off.n_g)
        for a, b in zip(on.shift(w, lx, lg), off.shift(w, lx, lg)):
            np.testing.assert_array_equal(a, b)
        assert on.violation(w, x0, p_on) == off.violation(w, x0, p_off)


@pytest.mark.parametrize("cfg", [_cfg(), _cfg(separation=1.5)], ids=["plain", "separation"])
def test_far_apart_groups_in_one_nlp_score_as_the_groups(cfg):
    """Two single agents in different holes, far apart, and a group of two: the gathered problem scores
    the sum of the groups' scores (1e-12 relative), and holds each agent's x_0, plan and multipliers."""
    rng = np.random.default_rng(7)
    one, two = _nlp(cfg, 1), _nlp(cfg, 2)
    central = _nlp(cfg, 4, agent_holes=True)
    holes = [(np.array([40.0, 40.0]), 3.0), (np.array([360.0, 360.0]), 4.0), (np.array([40.0, 360.0]), 5.0)]
    specs = [(one, [2], np.array([[42.0, 41.0]]), holes[0]),                 # union places: agent 2 …
             (two, [0, 3], np.array([[361.0, 358.0], [356.0, 362.0]]), holes[1]),
             (one, [1], np.array([[38.0, 363.0]]), holes[2])]
    groups = []
    for nlp, places, x0, (mean, radius) in specs:
        groups.append((nlp, places, *_group(nlp, rng, x0, mean, radius)))
    p, w, lam_x, lam_g = central.gather(groups)
    assert (p.size, w.size, lam_x.size, lam_g.size) == (central.n_p, central.n_w, central.n_w, central.n_g)
    total = sum(nlp.score(gw, gp) for nlp, _, gp, gw, _, _ in groups)
    assert central.score(w, p) == pytest.approx(total, rel=1e-12, abs=1e-12)

    # the layout, agent by agent: x0, decoded plan, multipliers of each row kind
    u_c, x_c = central.decode(w)
    H, N = central.H, central.N
    lg_c = lam_g.reshape(H, central.gblock)
    for nlp, places, gp, gw, glx, glg in groups:
        n = nlp.N
        np.testing.assert_array_equal(p[:2 * N].reshape(N, 2)[places], gp[:2 * n].reshape(n, 2))
        u_g, x_g = nlp.decode(gw)
        np.testing.assert_array_equal(u_c[:, places], u_g)
        np.testing.assert_array_equal(x_c[:, places], x_g)
        np.testing.assert_array_equal(central.decode(lam_x)[0][:, places], nlp.decode(glx)[0])
        lg_g = glg.reshape(H, nlp.gblock)
        np.testing.assert_array_equal(lg_c[:, :2 * N].reshape(H, N, 2)[:, places], lg_g[:, :2 * n].reshape(H, n, 2))
        np.testing.assert_array_equal(lg_c[:, 2 * N:3 * N][:, places], lg_g[:, 2 * n:3 * n])
        np.testing.assert_array_equal(lg_c[:, 3 * N:4 * N][:, places], lg_g[:, 3 * n:4 * n])
    if cfg.separation > 0:                                                   # the group of two's pair (0, 3)
        sep = lg_c[:, 4 * N:]
        row = central.pairs.index((0, 3))
        np.testing.assert_array_equal(sep[:, row], groups[1][5].reshape(H, two.gblock)[:, 8])
        assert not np.delete(sep, row, axis=1).any()                         # pairs across groups: 0


def test_gather_checks_its_groups():
    cfg = _cfg()
    central, one = _nlp(cfg, 2, agent_holes=True), _nlp(cfg, 1)
    rng = np.random.default_rng(3)
    g = (one, [0], *_group(one, rng, np.array([10.0, 10.0]), np.array([12.0, 12.0]), 3.0))
    with pytest.raises(ValueError, match="each of this NLP's agents once"):
        central.gather([g, (one, [0], *g[2:])])
    with pytest.raises(ValueError, match="agent_holes"):
        _nlp(cfg, 2).gather([g])
    other = _nlp(_cfg(control_weight=2e-3), 1)
    with pytest.raises(ValueError, match="other settings"):
        central.gather([g, (other, [1], *g[2:])])
