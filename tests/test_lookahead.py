"""The lookahead (controller.lookahead): the controller run ahead on a copy, its way flown straight."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import MISSIONS, make_mission, thesis_raw

from mbc_gcs.engine import Engine
from mbc_gcs.limits import StepCaps
from mbc_gcs.metrics import j_opt
from mbc_gcs.mission import MissionError, derive, load_mission
from mbc_gcs.planner import history_metrics, run_trace, tuning
from mbc_gcs.safety import SafetyFilter


def starts(engine: Engine) -> np.ndarray:
    return np.array([a.start for a in engine.agents], dtype=float)


def test_running_ahead_changes_nothing_in_the_run() -> None:
    """The run with a lookahead draws the same signs, computes the same J and sigma and keeps
    the same gains as the run without, from the same positions: the copies run ahead on their
    own generators."""
    m = make_mission(thesis_raw(9, iterations=60))
    ahead, plain = Engine(m, seed=4), Engine(m, seed=4, lookahead=False)
    assert ahead.lookahead is not None and plain.lookahead is None
    x = starts(ahead)
    moved = 0.0
    for _ in range(40):
        ra, rb = ahead.step(x), plain.step(x)
        assert ra.j == rb.j
        np.testing.assert_array_equal(ra.sigma, rb.sigma)
        assert (ra.a, ra.c, ra.gain_scale) == (rb.a, rb.c, rb.gain_scale)
        moved = max(moved, float(np.abs(ra.targets - rb.targets).max()))
        x = ra.targets  # the lookahead's flight
    assert ahead.sign_source.drawn == plain.sign_source.drawn == 40
    assert moved > 1.0  # the targets themselves differ: the straight way


def test_the_prediction_is_the_plain_run_ahead() -> None:
    """predict() gives, position for position, what the controller without lookahead flies
    from the same state."""
    m = make_mission(thesis_raw(9, iterations=80))
    eng = Engine(m, seed=2, lookahead=False)
    x = starts(eng)
    for _ in range(5):
        x = eng.step(x).targets
    way = eng.predict(x, iterations=30)
    assert way.shape == (9, 31, 3)
    np.testing.assert_array_equal(way[:, 0], x)
    for k in range(1, 31):
        x = eng.step(x).targets
        np.testing.assert_array_equal(way[:, k], x)


def test_the_prediction_stops_when_nothing_moves() -> None:
    m = make_mission(thesis_raw(4, iterations=400))
    tr = run_trace(derive(m, {"controller.lookahead": None}))
    eng = Engine(m, seed=m.controller.seed)
    for x in tr.history[:-1]:
        eng.step(x)
    way = eng.predict(tr.history[-1], iterations=50)
    assert way.shape[1] < 5  # converged: the dead-band swallows every step at once


def test_paths_straighter_and_convergence_no_later() -> None:
    """The thesis's 4-agent mission: the path within 2 % of the straight-line bound (11 % over it
    without), within 5 % of J_opt no later, and the same final J within 0.1 %."""
    m = load_mission(MISSIONS / "4agents.yaml")
    off = derive(m, {"controller.lookahead": None})
    jo = j_opt(Engine(m).grid, m.n_agents).value
    got = {}
    for name, mm in (("on", m), ("off", off)):
        tr = run_trace(mm)
        got[name] = history_metrics(mm, tr.history, tr.j, jo)
    on, base = got["on"], got["off"]
    assert base["path_ratio"] > 1.08
    assert on["path_ratio"] < 1.02
    assert on["converged_iteration_5pct"] <= base["converged_iteration_5pct"]
    assert on["j_ratio"] == pytest.approx(base["j_ratio"], rel=1e-3)
    assert on["separation_violations"] == 0 and on["geofence_violations"] == 0


def test_straight_lines_never_cross_an_obstacle() -> None:
    """Among walls (l-street: an L-shaped street between buildings), every flown segment of the
    plan stays clear of every no-go box, though the predicted way bends round them."""
    m = load_mission(MISSIONS / "l-street.yaml")
    eng = Engine(m)
    x0 = starts(eng)
    way = eng.predict(x0, iterations=60)
    assert not eng.safety.clear_segments(x0, way[:, -1]).all()  # a straight line to the end would cross a building
    tr = run_trace(m)
    h = tr.history
    starts_, ends = h[:-1].reshape(-1, 3), h[1:].reshape(-1, 3)
    moved = np.any(starts_ != ends, axis=1)
    assert moved.sum() > 30
    assert eng.safety.clear_segments(starts_[moved], ends[moved]).all()
    met = history_metrics(m, h, tr.j, j_opt(eng.grid, m.n_agents).value)
    assert met["obstacle_violations"] == 0 and met["separation_violations"] == 0
    assert met["j_ratio"] < 1.01


def test_through_the_gap_sooner() -> None:
    """wall-gap: a wall with a 6 m gap, the weighted half behind it. Flying each step, MBC stops
    with three agents on each side until a relocation moves one through the gap, within 5 % of
    J_opt at iteration 60 (tests/test_relocation.py); with the lookahead the team flies the way
    its prediction found (the move included) and reaches the optimum's split of four behind the
    wall far sooner."""
    m = load_mission(MISSIONS / "wall-gap.yaml")
    tr = run_trace(m)
    final = tr.history[-1]
    assert np.count_nonzero(final[:, 0] > 53.0) == 4
    eng = Engine(m)
    met = history_metrics(m, tr.history, tr.j, j_opt(eng.grid, m.n_agents).value)
    assert met["j_ratio"] < 1.01 and met["converged_iteration_5pct"] < 30
    assert met["obstacle_violations"] == 0 and met["separation_violations"] == 0


def test_clear_segments_against_sampling() -> None:
    box = (np.array([10.0, 10.0, 0.0]), np.array([20.0, 30.0, 15.0]))
    f = SafetyFilter(np.array([-100.0] * 3), np.array([100.0] * 3), 0.0, [box], 0.0, 0.0, StepCaps(1e3, 1e3, 1e3, 1e3))
    rng = np.random.default_rng(5)
    x = rng.uniform(-10, 40, (4000, 3))
    p = rng.uniform(-10, 40, (4000, 3))
    got = f.clear_segments(x, p)
    s = np.linspace(0, 1, 801)[None, :, None]
    pts = x[:, None, :] + s * (p - x)[:, None, :]
    lo, hi = box
    sampled_hit = np.all((pts >= lo) & (pts <= hi), axis=2).any(axis=1)
    assert not np.any(got & sampled_hit)  # a sampled point inside: never called clear
    # segments called blocked that sampling missed only graze the box (within a sample spacing)
    missed = ~got & ~sampled_hit
    step = np.linalg.norm(p - x, axis=1) / 800
    d = np.linalg.norm(np.maximum(np.maximum(lo - pts, pts - hi), 0.0), axis=2).min(axis=1)
    assert np.all(d[missed] <= step[missed] + 1e-9)
    assert got.sum() > 500 and (~got).sum() > 500


def test_shrink_keeps_the_direction_inside_the_caps() -> None:
    caps = StepCaps(norm_m=5.0, horizontal_m=4.0, up_m=3.0, down_m=1.5)
    rng = np.random.default_rng(1)
    d = rng.normal(0, 6, (2000, 3))
    out = caps.shrink(d)
    assert not caps.outside(out, tol=1e-9).any()
    inside = ~caps.outside(d, tol=0.0)
    np.testing.assert_array_equal(out[inside], d[inside])
    scale = np.linalg.norm(out, axis=1) / np.linalg.norm(d, axis=1)
    np.testing.assert_allclose(out, d * scale[:, None], rtol=1e-12)
    # shrunk rows touch a cap: no longer step in that direction is allowed
    assert not caps.outside(out[~inside] * 0.999, tol=0.0).any()
    assert caps.outside(out[~inside] * 1.001, tol=0.0).all()


def test_where_the_lookahead_applies() -> None:
    m = make_mission(thesis_raw(9))
    assert m.controller.lookahead is not None and "lookahead" in m.controller.defaulted
    assert Engine(m).lookahead is not None
    assert Engine(m, mode="broadcast").lookahead is None  # each agent flies its own step
    assert Engine(m, variant="lloyd").lookahead is None  # the reference run is plain Lloyd
    assert make_mission(thesis_raw(9, variant="pbc")).controller.lookahead is None
    assert make_mission(thesis_raw(9, variant="lloyd")).controller.lookahead is None
    set_ = make_mission(thesis_raw(9, variant="pbc", lookahead={"iterations": 20, "every": 2}))
    assert Engine(set_).lookahead is not None and set_.controller.lookahead.every == 2
    with pytest.raises(MissionError, match="controller.lookahead: BC probes"):
        make_mission(thesis_raw(9, variant="bc", lookahead={}))
    with pytest.raises(MissionError, match="every"):
        make_mission(thesis_raw(9, lookahead={"every": 0}))
    # what summary.json says was used
    assert tuning(m)["lookahead"] == {"value": {"iterations": 60, "every": 5}, "from": "variant default"}
    assert tuning(m, "broadcast")["lookahead"] == {"value": None, "from": "broadcast mode"}
    assert tuning(make_mission(thesis_raw(9, mode="broadcast")))["lookahead"]["value"] is None
