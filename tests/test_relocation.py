"""Relocation out of local minima and motion along the free way (issue 13): the proposal on the
configuration the wall-gap run used to stop in, the engine's transit through the gap, the safety
filter at a gap two agents need at once, and the switch."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import MISSIONS

from mbc_gcs.engine import Engine, build_grid, build_safety
from mbc_gcs.geodesic import BoxGeodesic
from mbc_gcs.mission import derive, load_mission
from mbc_gcs.relocation import donor_costs, propose

WALL = [((47.0, -1.0), (53.0, 18.0)), ((47.0, 22.0), (53.0, 41.0))]  # wall-gap's wall grown by 1 m
# where MBC and Lloyd used to stop on wall-gap.yaml: three agents on each side, J/J_opt 1.22
STUCK = np.array([[15.6, 9.3], [62.0, 20.0], [85.8, 9.4], [13.8, 30.3], [38.5, 20.8], [85.8, 30.6]])


@pytest.fixture(scope="module")
def wall_gap():  # type: ignore[no-untyped-def]
    return load_mission(MISSIONS / "wall-gap.yaml")


def test_the_route_bends_at_the_gap_corners_and_none_leads_into_a_closed_yard() -> None:
    g = BoxGeodesic(WALL, np.zeros((0, 2)), bounds=((0.0, 0.0), (100.0, 40.0)))
    way = g.route([20.0, 5.0], [80.0, 5.0])
    assert way is not None
    np.testing.assert_allclose(way, [[47.0, 18.0], [53.0, 18.0], [80.0, 5.0]], atol=1e-5)
    straight = g.route([20.0, 5.0], [30.0, 35.0])
    assert straight is not None and straight.shape == (1, 2)
    yard = [((10.0, 10.0), (30.0, 12.0)), ((10.0, 28.0), (30.0, 30.0)), ((10.0, 12.0), (12.0, 28.0)), ((28.0, 12.0), (30.0, 28.0))]
    g2 = BoxGeodesic(yard, np.zeros((0, 2)), bounds=((0.0, 0.0), (40.0, 40.0)))
    assert g2.route([5.0, 5.0], [20.0, 20.0]) is None


def test_the_stuck_configuration_gets_one_agent_moved_across_the_wall(wall_gap) -> None:  # type: ignore[no-untyped-def]
    grid = build_grid(wall_gap)
    base = grid.full_pass(STUCK)
    cost = donor_costs(grid, base)
    assert np.argmin(cost) in (0, 3)  # a west agent is the cheapest to spare
    move = propose(grid, STUCK, base, np.random.default_rng(0))
    assert move is not None
    assert STUCK[move.agent, 0] < 47.0 and move.target[0] > 53.0  # from the light side to the heavy one
    assert move.gain > 0.1 and move.j_after < move.j_now
    # at the optimum there is nothing to gain
    opt = np.array([[64.0, 10.0], [64.0, 30.0], [36.3, 20.0], [12.0, 20.0], [88.0, 30.0], [88.0, 10.0]])
    assert propose(grid, opt, grid.full_pass(opt), np.random.default_rng(0)) is None


def test_a_step_that_would_cut_a_corner_heads_for_the_corner(wall_gap) -> None:  # type: ignore[no-untyped-def]
    eng = Engine(wall_gap)
    xc = np.array([[44.0, 16.0]])
    step = np.array([[4.0, 2.5]])  # ends in the gap (48, 18.5), the straight line crosses the wall's grown corner
    out = eng._along_free_way(xc, step)
    corner = np.array([47.0, 18.0])
    np.testing.assert_allclose(out[0] / np.linalg.norm(out[0]), (corner - xc[0]) / np.linalg.norm(corner - xc[0]), atol=1e-5)
    assert np.linalg.norm(out[0]) <= np.linalg.norm(corner - xc[0]) + 1e-6
    # a step whose end is inside the wall is left to the safety filter; a free one is untouched
    np.testing.assert_array_equal(eng._along_free_way(xc, np.array([[5.0, 0.0]])), [[5.0, 0.0]])
    np.testing.assert_array_equal(eng._along_free_way(xc, np.array([[-3.0, 1.0]])), [[-3.0, 1.0]])


def test_two_agents_that_need_the_gap_at_once_do_not_hold_each_other_for_good(wall_gap) -> None:  # type: ignore[no-untyped-def]
    # Lloyd's symmetric run met here: both aim through the 4 m gap, their steps cross
    sf = build_safety(wall_gap)
    x = np.array([[46.05, 15.99, 20.0], [46.05, 24.01, 20.0]])
    p = x + np.array([[2.81, 8.49, 0.0], [2.81, -8.49, 0.0]])
    out, rep = sf.apply(x, p)
    assert len(rep.held) == 1  # one waits, the other goes
    assert not sf.violations(x, out).any()
    assert np.linalg.norm(out - x, axis=1).max() > 0.5


def test_the_engine_relocates_a_stalled_team_through_the_gap_and_logs_it(wall_gap) -> None:  # type: ignore[no-untyped-def]
    m = derive(wall_gap, {"controller.variant": "lloyd"})
    assert m.relocation  # auto: on under the geodesic metric
    eng = Engine(m, seed=0)
    x = np.column_stack([STUCK, np.full(6, 20.0)])
    events: list[str] = []
    sf = build_safety(m)
    for _ in range(120):
        r = eng.step(x)
        assert not sf.violations(x, r.targets).any()
        events += r.events
        x = r.targets
    assert any(e.startswith("relocation: agent") and "to (" in e for e in events)
    assert any("arrived" in e for e in events)
    assert eng.relocations and eng.relocations[0]["from"][0] < 47.0 and eng.relocations[0]["to"][0] > 53.0
    assert np.count_nonzero(x[:, 0] > 53.0) == 4  # the optimum's split: four on the weighted side
    assert not eng.transit


def test_relocation_is_off_under_the_straight_line_metric_unless_asked() -> None:
    m = load_mission(MISSIONS / "9agents.yaml")
    assert m.metric == "euclidean" and not m.relocation and not Engine(m).relocate
    assert derive(m, {"controller.relocation": "on"}).relocation
    wg = load_mission(MISSIONS / "wall-gap.yaml")
    assert not derive(wg, {"controller.relocation": "off"}).relocation
