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


def test_a_dry_run_flies_the_relocation_logs_it_and_replay_re_runs_it(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import json
    import subprocess
    import sys

    from conftest import ROOT

    # real MAVLink to simulated vehicles; 120 iterations: the first move (about iteration 58) and its arrival
    # (each iteration's step flown: with the lookahead the agents find the gap without a move)
    from test_geodesic import no_lookahead

    path = tmp_path / "wall-gap.yaml"
    path.write_text(no_lookahead(MISSIONS / "wall-gap.yaml"))
    logs = tmp_path / "logs"
    proc = subprocess.run([sys.executable, "-m", "mbc_gcs", "fly", "--dry-run", str(path), "--no-tui",
                           "--iterations", "120", "--logs", str(logs)], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    (run,) = list(logs.iterdir())
    summ = json.loads((run / "summary.json").read_text())
    assert summ["relocation"] is True and summ["landed_all"]
    assert summ["separation_violations"] == 0 and summ["obstacle_violations"] == 0 and summ["geofence_violations"] == 0
    moves = [e for e in summ["events"] if e["event"] == "relocation"]
    assert any(" to (" in e["text"] for e in moves) and any("arrived" in e["text"] for e in moves)
    assert summ["relocations"] and "relocation: agent" in proc.stdout + proc.stderr
    started = next(e for e in moves if " to (" in e["text"])
    first = summ["relocations"][0]  # the records a plan's summary.json has
    assert first["iteration"] == started["iteration"]
    recs = [json.loads(line) for line in (run / "iterations.jsonl").read_text().splitlines()]
    rec = next(r for r in recs if r.get("iteration") == started["iteration"])
    assert started["text"] in rec["events"]  # in the iteration's record too
    # The move starts where the agent was measured and ends where it was sent. Which agent moves,
    # and where, depends on the flown trajectory: mostly one from the starts' side through the gap
    # (the plan's move), but a run whose agents found the gap by themselves moved one within the
    # starts' side (seen once in about a dozen runs), which is as legal.
    ids = next(r for r in recs if r.get("kind") == "start")["ids"]  # measured_enu's order
    k = ids.index(first["id"])
    assert first["from"] == pytest.approx(rec["measured_enu"][k][:2], abs=1e-6)
    assert not (47.0 < first["to"][0] < 53.0 and not 17.0 < first["to"][1] < 23.0)  # not in the wall
    done = next(e for e in moves if f"agent {first['id']} arrived" in e["text"])
    there = next(r for r in recs if r.get("iteration") == done["iteration"])
    arrived_at = there["measured_enu"][k][:2]
    assert float(np.hypot(*(np.array(arrived_at) - first["to"]))) <= 2.0 + 1e-6  # the grid's cell: the engine's arrival
    verify = subprocess.run([sys.executable, "-m", "mbc_gcs", "replay", "--verify", "--no-plots", str(run)],
                            capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert verify.returncode == 0 and "identical" in verify.stdout, verify.stdout + verify.stderr
