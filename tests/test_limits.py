"""Vehicle-aware step caps (issue 17): per-axis speed limits, the projection onto them, where the
limits come from, and that plans keep to them."""

from __future__ import annotations

import numpy as np
import pytest

from mbc_gcs.engine import build_safety, combine_step
from mbc_gcs.limits import (
    AUTOPILOT_DEFAULTS,
    SpeedLimits,
    StepCaps,
    fleet_limits,
    from_params,
    speed_limits,
    step_caps,
    with_speed_limits,
)
from mbc_gcs.mission import derive, load_mission
from mbc_gcs.planner import run_plan, summary

MISSION = "missions/9agents.yaml"


def _feasible(caps: StepCaps, y: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    return ~caps.outside(y, tol=tol)


@pytest.mark.parametrize("caps", [
    StepCaps(5.0, 12.0, 3.0, 1.5),   # PX4 defaults, 1 s period: the vertical caps bind
    StepCaps(5.0, 2.0, 3.0, 1.5),    # the horizontal cap below the norm cap
    StepCaps(5.0, 12.0, 8.0, 9.0),   # only the norm binds
    StepCaps(2.0, 1.0, 0.5, 0.25),
])
def test_projection_is_the_nearest_step_inside_the_caps(caps: StepCaps) -> None:
    rng = np.random.default_rng(3)
    d = rng.normal(0.0, 6.0, (4000, 3)) * rng.choice([0.1, 1.0, 10.0], (4000, 1))
    d[:50, :2] = 0.0  # straight up or down
    d[50:100, 2] = 0.0  # level
    p = caps.project(d)
    assert _feasible(caps, p).all()
    # the projection onto a convex set: (d - p) . (y - p) <= 0 for every y in the set
    y = rng.uniform(-1, 1, (3000, 3)) * np.array([caps.horizontal_m, caps.horizontal_m, max(caps.up_m, caps.down_m)])
    y = y[_feasible(caps, y, tol=0.0)]
    worst = np.max(np.einsum("nk,mnk->nm", d - p, y[:, None, :] - p[None, :, :]), axis=1)
    assert np.all(worst <= 1e-7 * (1 + np.linalg.norm(d, axis=1)))
    # inside rows are untouched, and projecting twice changes nothing
    inside = _feasible(caps, d, tol=0.0)
    assert np.array_equal(p[inside], d[inside])
    assert np.array_equal(caps.project(p), p)
    # the horizontal direction is kept
    r = np.linalg.norm(p[:, :2], axis=1) > 1e-9
    cos = np.sum(p[r, :2] * d[r, :2], axis=1) / (np.linalg.norm(p[r, :2], axis=1) * np.linalg.norm(d[r, :2], axis=1))
    assert np.all(cos > 1 - 1e-9)


def test_a_step_is_outside_when_it_breaks_any_cap_row_by_row() -> None:
    """``outside`` against the caps written out per row in plain floats, in 2D and 3D, with and
    without a tolerance, on random steps and on steps exactly at a cap."""
    caps = StepCaps(5.0, 4.0, 3.0, 1.5)
    rng = np.random.default_rng(11)
    for cols in (2, 3):
        d = rng.normal(0.0, 3.0, (3000, cols))
        d[:4, :] = 0.0
        d[0, 0], d[1, 1] = 4.0, -4.0  # at the horizontal cap
        if cols == 3:
            d[2, 2], d[3, 2] = 3.0, -1.5  # at the vertical caps
        for tol in (0.0, 1e-9):
            got = caps.outside(d, tol=tol)
            for row, bad in zip(d, got):
                r2 = float(row[0]) ** 2 + float(row[1]) ** 2
                z = float(row[2]) if cols == 3 else 0.0
                want = (r2 + z * z > (5.0 + tol) ** 2 or r2 > (4.0 + tol) ** 2 or z > 3.0 + tol or z < -1.5 - tol)
                assert bool(bad) == want, (row, tol)
            assert not got[:4].any()


def test_only_the_norm_binding_scales_as_before() -> None:
    caps = StepCaps(5.0, 12.0, 30.0, 30.0)
    d = np.array([[30.0, 40.0, 0.0], [0.0, 6.0, 8.0], [1.0, 1.0, 1.0]])
    assert np.allclose(caps.project(d), [[3.0, 4.0, 0.0], [0.0, 3.0, 4.0], [1.0, 1.0, 1.0]])


def test_a_climb_keeps_the_rest_of_the_norm_cap_for_the_horizontal_step() -> None:
    caps = StepCaps(5.0, 12.0, 3.0, 1.5)
    p = caps.project(np.array([[10.0, 0.0, 60.0], [1.0, 0.0, 60.0], [0.0, 10.0, -60.0]]))
    assert np.allclose(p, [[4.0, 0.0, 3.0], [1.0, 0.0, 3.0], [0.0, np.sqrt(25 - 2.25), -1.5]])


def test_parameters_give_the_limits_in_metres_per_second() -> None:
    assert from_params("px4", {"MPC_XY_VEL_MAX": 8.0, "MPC_Z_VEL_MAX_UP": 2.0, "MPC_Z_VEL_MAX_DN": 1.0}) == (
        {"horizontal_m_s": 8.0, "up_m_s": 2.0, "down_m_s": 1.0},
        {"horizontal_m_s": "MPC_XY_VEL_MAX", "up_m_s": "MPC_Z_VEL_MAX_UP", "down_m_s": "MPC_Z_VEL_MAX_DN"})
    # ArduCopter 4.6 and older: centimetres per second; 4.7: metres per second, and it wins
    old, _ = from_params("ardupilot", {"WPNAV_SPEED": 500.0, "WPNAV_SPEED_UP": 150.0, "WPNAV_SPEED_DN": 100.0})
    assert old == {"horizontal_m_s": 5.0, "up_m_s": 1.5, "down_m_s": 1.0}
    new, src = from_params("ardupilot", {"WP_SPD": 6.0, "WP_SPD_UP": 2.0, "WPNAV_SPEED_UP": 150.0})
    assert new == {"horizontal_m_s": 6.0, "up_m_s": 2.0} and src["up_m_s"] == "WP_SPD_UP"
    # garbage is not a limit
    assert from_params("px4", {"MPC_XY_VEL_MAX": float("nan"), "MPC_Z_VEL_MAX_UP": 0.0, "MPC_Z_VEL_MAX_DN": -3.0})[0] == {}


def test_the_mission_gives_limits_or_the_autopilot_default() -> None:
    m = load_mission(MISSION)
    lim, src = speed_limits(m)
    assert lim == SpeedLimits(*AUTOPILOT_DEFAULTS["px4"]) and src["up_m_s"] == "px4 default"
    m2 = derive(m, {"controller.speed_limits.up_m_s": 2.0, "agents.autopilot": "ardupilot"})
    lim2, src2 = speed_limits(m2)
    assert lim2 == SpeedLimits(10.0, 2.0, 1.5) and src2 == {"horizontal_m_s": "ardupilot default", "up_m_s": "mission",
                                                          "down_m_s": "ardupilot default"}
    m3 = derive(m, {"timing.iteration_period_s": 0.5})
    assert step_caps(m3) == StepCaps(5.0, 6.0, 1.5, 0.75)


def test_a_flight_takes_the_lowest_limit_never_above_the_mission() -> None:
    m = derive(load_mission(MISSION), {"controller.speed_limits.up_m_s": 2.5})
    lim, src, notes = fleet_limits(m, [
        (1, "px4", {"MPC_XY_VEL_MAX": 10.0, "MPC_Z_VEL_MAX_UP": 4.0, "MPC_Z_VEL_MAX_DN": 1.5}),
        (2, "px4", {"MPC_XY_VEL_MAX": 12.0, "MPC_Z_VEL_MAX_UP": 3.0, "MPC_Z_VEL_MAX_DN": 1.0}),
        (3, "px4", {"MPC_XY_VEL_MAX": 11.0}),
    ])
    assert lim == SpeedLimits(10.0, 2.5, 1.0)
    assert src == {"horizontal_m_s": "vehicle 1 MPC_XY_VEL_MAX", "up_m_s": "mission", "down_m_s": "vehicle 2 MPC_Z_VEL_MAX_DN"}
    assert len(notes) == 1 and notes[0].startswith("vehicle 3: no speed limit read from MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN")
    m2 = with_speed_limits(m, lim)
    assert speed_limits(m2)[0] == lim and m2.sha256 == m.sha256


def test_steps_and_the_safety_filter_keep_to_the_caps() -> None:
    m = load_mission(MISSION)
    caps = step_caps(m)
    rng = np.random.default_rng(0)
    n = 200
    xa = np.column_stack([rng.uniform(0, 200, (n, 2)), rng.uniform(0, 200, n)])
    v = rng.normal(0, 4, (n, 2))
    for prio in ("shared", "first"):
        mm = derive(m, {"altitude.priority": prio})
        step = combine_step(mm, xa, v, np.full(n, 200.0), caps)
        assert (~caps.outside(step)).all(), prio
    vol = derive(m, {"altitude.policy": "free"})
    step = combine_step(vol, xa, rng.normal(0, 8, (n, 3)), np.full(n, np.nan), caps)
    assert (~caps.outside(step)).all()
    sf = build_safety(m, caps)
    x = np.column_stack([rng.uniform(20, 180, (60, 2)), rng.uniform(10, 190, 60)])
    prop = x + rng.normal(0, 6, (60, 3))
    q, _ = sf.apply(x, prop)
    assert (~caps.outside(q - x, tol=1e-6)).all()


def test_the_plan_climbs_no_faster_than_the_vehicles_and_says_which_caps_it_used() -> None:
    m = derive(load_mission(MISSION), {"controller.iterations": 30, "controller.speed_limits.up_m_s": 2.0})
    res = run_plan(m, reference=False)
    z = np.asarray(res.run.history)[:, :, 2]
    assert np.max(np.diff(z, axis=0)) <= 2.0 + 1e-9
    assert np.max(np.diff(z, axis=0)) > 1.99  # the climb uses the limit
    s = summary(res)
    assert s["speed_limits"] == {"horizontal_m_s": 12.0, "up_m_s": 2.0, "down_m_s": 1.5,
                                 "source": {"horizontal_m_s": "px4 default", "up_m_s": "mission", "down_m_s": "px4 default"}}
    assert s["step_caps_m"] == {"norm_m": 5.0, "horizontal_m": 12.0, "up_m": 2.0, "down_m": 1.5}


async def test_a_flight_reads_its_vehicles_limits_and_steps_by_them(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Simulated PX4s that climb at 2 m/s (MPC_Z_VEL_MAX_UP): the ground station reads it at
    preflight, every commanded step climbs at most 2 m, summary.json says where the limit came
    from, and replay --verify re-runs the flight under the same limits."""
    import json

    from mbc_gcs.flight import FlightOptions, fly
    from mbc_gcs.replay import load_log, verify

    m = derive(load_mission("missions/4agents.yaml"), {"controller.iterations": 12})
    lines: list[str] = []
    summary, logdir = await fly(m, FlightOptions(dry_run=True, speedup=25, logs=tmp_path / "logs", say=lines.append,
                                                 sim_params={"MPC_Z_VEL_MAX_UP": 2.0}))
    assert summary["speed_limits"]["up_m_s"] == 2.0
    assert summary["speed_limits"]["source"]["up_m_s"].endswith("MPC_Z_VEL_MAX_UP")
    assert summary["step_caps_m"]["up_m"] == 2.0
    assert any(line.startswith("speed limits: horizontal 12 m/s") and "up 2 m/s" in line for line in lines)
    recs = [json.loads(x) for x in (logdir / "iterations.jsonl").read_text().splitlines()]
    start = next(r for r in recs if r.get("kind") == "start")
    assert start["speed_limits"] == {"horizontal_m_s": 12.0, "up_m_s": 2.0, "down_m_s": 1.5}
    its = [r for r in recs if r.get("kind", "iteration") == "iteration"]
    dz = [c[2] - p[2] for r in its for c, p in zip(r["commanded_enu"], r["measured_enu"])]
    assert max(dz) <= 2.0 + 1e-6 and max(dz) > 1.9
    ok, msg = verify(load_log(logdir))
    assert ok, msg


async def test_a_step_starts_where_the_vehicle_is_now_within_what_it_can_fly(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The engine steps from the last position moved on at the last velocity for the telemetry's
    age; a reported velocity beyond the speed limits (garbage, an attacker) moves it no farther
    than the vehicle could fly in that time."""
    from mbc_gcs.flight import Flight, FlightOptions
    from mbc_gcs.flight.loop import MAX_EXTRAPOLATION_S
    from mbc_gcs.frames import Geodetic
    from mbc_gcs.telemetry import VehicleTelemetry

    m = load_mission(MISSION)
    f = Flight(m, FlightOptions(logs=tmp_path / "logs"))
    try:
        o = m.origin
        v = VehicleTelemetry(1, origin=Geodetic(o.lat_deg, o.lon_deg, o.alt_m), pos_ned=(10.0, 20.0, -50.0),
                             vel_ned=(2.0, 1.0, -1.0), pos_t=100.0)
        f.fleet.cache.vehicles[1] = v
        here = f.loop._here(1, 100.1)
        assert here == pytest.approx([20.0 + 0.1, 10.0 + 0.2, 50.0 + 0.1])
        assert f.loop._here(1, 103.0) == pytest.approx([20.0 + 0.25, 10.0 + 0.5, 50.0 + 0.25])  # at most 0.25 s
        v.vel_ned = (3000.0, 0.0, -900.0)  # far beyond 12 m/s and a 3 m/s climb
        far = f.loop._here(1, 103.0)
        assert far == pytest.approx([20.0, 10.0 + 12.0 * MAX_EXTRAPOLATION_S, 50.0 + 3.0 * MAX_EXTRAPOLATION_S])
    finally:
        await f.close()
