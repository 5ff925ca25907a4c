"""The per-vehicle state machine, the lag detector and the controller watchdog (pure)."""

from __future__ import annotations

import numpy as np

from mbc_gcs.frames import Geodetic
from mbc_gcs.states import LagDetector, VehicleStateMachine, VState, Watchdog
from mbc_gcs.telemetry import VehicleTelemetry


def _tel(now: float, **kw: object) -> VehicleTelemetry:
    v = VehicleTelemetry(1, autopilot=12, heartbeat_t=now, last_heard_t=now)
    for k, val in kw.items():
        setattr(v, k, val)
    return v


def test_a_flight_walks_through_the_states() -> None:
    m = VehicleStateMachine(1, lost_after_s=3.0)
    assert m.update(None, 0.0) is None and m.state is VState.UNKNOWN
    seen = []
    home = Geodetic(47.0, 8.0, 400.0)
    steps = [
        _tel(1.0),  # heartbeat only
        _tel(2.0, pos_ned=(0, 0, 0), origin=home),
        _tel(3.0, pos_ned=(0, 0, 0), origin=home, armed=True, landed_state=1, mode="TAKEOFF"),
        _tel(4.0, pos_ned=(0, 0, -3), origin=home, armed=True, landed_state=2, mode="TAKEOFF"),
        _tel(5.0, pos_ned=(0, 0, -5), origin=home, armed=True, landed_state=2, mode="OFFBOARD"),
    ]
    for tel in steps:
        m.update(tel, tel.heartbeat_t or 0.0)
        seen.append(m.state)
    m.request("control")
    m.request("land")
    m.update(_tel(6.0, origin=home, pos_ned=(0, 0, -5), armed=True, landed_state=4, mode="OFFBOARD"), 6.0)
    seen.append(m.state)  # the land command is on its way: landing, not a failsafe
    m.update(_tel(7.0, origin=home, pos_ned=(0, 0, -2), armed=True, landed_state=4, mode="LAND"), 7.0)
    seen.append(m.state)
    m.update(_tel(9.0, origin=home, pos_ned=(0, 0, 0), armed=False, landed_state=1, mode="LAND"), 9.0)
    seen.append(m.state)
    assert seen == [VState.DISCOVERED, VState.HEALTHY, VState.ARMED, VState.AIRBORNE, VState.OFFBOARD,
                    VState.LANDING, VState.LANDING, VState.LANDED]
    assert [h[2] for h in m.history] == ["discovered", "healthy", "armed", "airborne", "offboard", "landing", "landed"]


def test_failsafe_when_the_vehicle_leaves_the_mode_it_was_asked_for() -> None:
    m = VehicleStateMachine(1)
    m.request("control")
    m.update(_tel(1.0, pos_ned=(0, 0, -5), armed=True, landed_state=2, mode="OFFBOARD"), 1.0)
    assert m.state is VState.OFFBOARD
    assert m.update(_tel(2.0, pos_ned=(0, 0, -5), armed=True, landed_state=2, mode="HOLD"), 2.0) == (VState.OFFBOARD, VState.FAILSAFE)
    # a critical system status is a failsafe too, even in the right mode
    m2 = VehicleStateMachine(2)
    m2.request("control")
    m2.update(_tel(1.0, pos_ned=(0, 0, -5), armed=True, landed_state=2, mode="OFFBOARD", system_status=5), 1.0)
    assert m2.state is VState.FAILSAFE
    # asked to land, found loitering: not what was asked
    m3 = VehicleStateMachine(3)
    m3.request("land")
    m3.update(_tel(1.0, pos_ned=(0, 0, -5), armed=True, landed_state=2, mode="LOITER"), 1.0)
    assert m3.state is VState.FAILSAFE


def test_lost_is_sticky() -> None:
    m = VehicleStateMachine(1, lost_after_s=3.0)
    tel = _tel(0.0, pos_ned=(0, 0, -5), armed=True, landed_state=2, mode="OFFBOARD")
    m.update(tel, 1.0)
    assert m.state is VState.OFFBOARD
    assert m.update(tel, 3.5) == (VState.OFFBOARD, VState.LOST)
    tel.last_heard_t = tel.heartbeat_t = 4.0  # it speaks again: still lost, never re-added silently
    assert m.update(tel, 4.0) is None and m.state is VState.LOST


def test_lag_detector_reports_a_vehicle_that_holds_and_not_one_that_is_slow() -> None:
    det = LagDetector(3, tolerance_m=1.0, fraction=0.9, iterations=3)
    pos = np.zeros((3, 3))
    active = np.ones(3, dtype=bool)
    started_all: list[int] = []
    caught_all: list[int] = []
    for it in range(8):
        targets = pos + np.array([5.0, 0.0, 0.0])
        s, c = det.update(pos, targets, active)
        started_all += s
        caught_all += c
        moved = pos.copy()
        moved[0] += [5.0, 0.0, 0.0]  # tracks
        moved[1] += [3.0, 0.0, 0.0]  # slower than the step cap: 2 m short every time
        if it >= 5:
            moved[2] += [5.0, 0.0, 0.0]  # held at first, then follows
        pos = moved
    assert started_all == [2]
    assert det.lagging.tolist() == [False, False, True] and caught_all == []  # needs 3 good iterations
    for _ in range(4):
        targets = pos + np.array([5.0, 0.0, 0.0])
        _, c = det.update(pos, targets, active)
        caught_all += c
        pos = pos + np.array([5.0, 0.0, 0.0])
    assert caught_all == [2] and not det.lagging.any()
    assert np.allclose(det.error_m, 0.0)


def test_lag_detector_ignores_small_steps_and_inactive_agents() -> None:
    det = LagDetector(2)
    pos = np.zeros((2, 3))
    active = np.array([True, False])
    for _ in range(6):
        det.update(pos, pos + 0.5, active)  # 0.87 m steps inside the 1 m tolerance, never taken
    assert not det.lagging.any()
    assert np.isnan(det.error_m[1])


def test_watchdog() -> None:
    w = Watchdog(timeout_s=3.0)
    assert w.healthy(100.0)  # not armed: bring-up and landing do not need a pulse
    w.arm(10.0)
    assert w.healthy(12.9)
    assert not w.healthy(13.1)
    w.beat(13.0)
    assert w.healthy(15.9)
    w.disarm()
    assert w.healthy(1e9)
