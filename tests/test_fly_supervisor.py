"""The flight's supervisor against simulated vehicles over UDP: the controller watchdog tied to the
ground-station heartbeat, lag reports, and a failsafe vehicle leaving the MBC set."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import yaml
from conftest import MISSIONS

from mbc_gcs.flight import FlightOptions, fly
from mbc_gcs.mission import load_mission
from sim.server import Faults


def _mission(tmp_path: Path, iterations: int) -> Path:
    raw = yaml.safe_load((MISSIONS / "4agents.yaml").read_text())
    raw["controller"]["iterations"] = iterations
    p = tmp_path / "m.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


async def test_a_stalled_controller_silences_the_heartbeat_and_everyone_lands(tmp_path: Path) -> None:
    hang = asyncio.Event()

    def progress(it: int, total: int, info: dict[str, object]) -> object:
        if it == 15:
            return hang.wait()  # the controller never comes back from this iteration
        return None

    m = load_mission(_mission(tmp_path, 100))
    summary, run = await fly(m, FlightOptions(dry_run=True, speedup=25, logs=tmp_path / "logs", progress=progress))
    assert summary["controller_stalled"] is True
    assert summary["iterations"] == 15
    assert summary["landed_all"] is True
    kinds = [e["event"] for e in summary["events"]]
    stalled = next(e for e in summary["events"] if e["event"] == "controller_stalled")
    land = next(e for e in summary["events"] if e["event"] == "end_action")
    assert land["reason"] == "controller stalled" and kinds.index("controller_stalled") < kinds.index("end_action")
    # detected after the watchdog's time-out: three periods, at least a wall second (25 mission s at 25x)
    assert 25.0 <= stalled["silent_s"] < 30.0
    assert summary["final_states"] == {"1": "landed", "2": "landed", "3": "landed", "4": "landed"}
    kinds = [json.loads(line).get("kind", "iteration") for line in (run / "iterations.jsonl").read_text().splitlines()]
    assert kinds == ["start"] + ["iteration"] * 15 + ["final"]


async def test_heartbeat_and_setpoints_go_out_only_while_the_controller_beats(tmp_path: Path) -> None:
    from mbc_gcs.flight import Flight

    class Capture:
        def __init__(self) -> None:
            self.sent: list[str] = []

        def send(self, spec: tuple[str, dict[str, object]]) -> None:
            self.sent.append(spec[0])

        async def close(self) -> None:
            pass

    class Veh:
        def __init__(self, link: Capture) -> None:
            self.link = link

        def send_position_ned(self, n: float, e: float, d: float) -> None:
            self.link.sent.append("set_position_target_local_ned")

    m = load_mission(_mission(tmp_path, 10))
    f = Flight(m, FlightOptions(dry_run=True, speedup=50, logs=tmp_path / "logs"))
    try:
        link = Capture()
        f.links.links = {"x": link}  # type: ignore[dict-item]
        f.fleet.vehicles = {1: Veh(link)}
        f.targets.ned[1] = (0.0, 0.0, -5.0)
        f.targets.streaming.add(1)
        tasks = [asyncio.create_task(f.heartbeat()), asyncio.create_task(f.setpoints())]
        watchdog = f.supervisor.watchdog
        watchdog.arm(f.clock.now())
        await asyncio.sleep(0.2)  # 10 mission s, beating
        watchdog.beat(f.clock.now())
        beating = list(link.sent)
        assert beating.count("heartbeat") >= 5 and beating.count("set_position_target_local_ned") >= 50
        await asyncio.sleep(1.5)  # the beat stops: silent once the time-out (50 mission s) is past
        link.sent.clear()
        await asyncio.sleep(0.3)
        assert link.sent == []
        watchdog.disarm()  # the landing supervisor takes over: the heartbeat is back
        await asyncio.sleep(0.1)
        assert "heartbeat" in link.sent
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    finally:
        await f.close()


async def test_a_vehicle_that_follows_late_is_reported_lagging(tmp_path: Path) -> None:
    m = load_mission(_mission(tmp_path, 60))
    # 0.4 wall s each way at 25x: its set-points arrive 10 mission s late, its telemetry too (at
    # 0.2 s a loaded machine, whose iterations then take longer than 40 ms, once saw too little lag).
    # Its take-off command then reaches it 20 mission s after it armed: past PX4's default
    # COM_DISARM_PRFLT (10 s) it has disarmed again, so the vehicles allow 60 s, as an operator
    # of so slow a link would set them (with the simulator in its own process at a full 25x,
    # 10 s made the take-off fail in 2 of 3 runs)
    opts = FlightOptions(dry_run=True, speedup=25, logs=tmp_path / "logs", sim_faults={2: Faults(latency_s=0.4)},
                         sim_params={"COM_DISARM_PRFLT": 60.0})
    summary, _ = await fly(m, opts)
    assert summary["lagging"] == [3]
    assert summary["landed_all"] and summary["lost"] == []


async def test_a_failsafe_vehicle_leaves_the_set_and_is_not_fought(tmp_path: Path) -> None:
    m = load_mission(_mission(tmp_path, 100))
    opts = FlightOptions(dry_run=True, speedup=25, logs=tmp_path / "logs", sim_faults={3: Faults(low_battery_at=60.0)})
    summary, run = await fly(m, opts)
    assert summary["failsafe"] == [4]
    ev = next(e for e in summary["events"] if e["event"] == "vehicle_failsafe")
    assert ev["vehicle"] == 4 and ev["mode"] == "RTL"
    recs = [r for line in (run / "iterations.jsonl").read_text().splitlines() if "iteration" in (r := json.loads(line))]
    assert len(recs) == 100 and recs[-1]["active"] == [1, 2, 3]
    after = [r for r in recs if r["t"] > ev["t"] + 1.5]
    assert after and all(4 not in r["active"] for r in after)  # not re-added
    assert summary["landed_all"] and summary["final_states"]["4"] == "landed"


async def test_with_signing_on_unsigned_commands_injected_mid_flight_are_ignored(tmp_path: Path, monkeypatch) -> None:
    import os

    from pymavlink.dialects.v20 import common as mavlink2

    from sim.server import FleetServer

    servers: list[FleetServer] = []
    start = FleetServer.start

    async def spy(self: FleetServer) -> None:
        servers.append(self)
        await start(self)

    monkeypatch.setattr(FleetServer, "start", spy)
    key = os.urandom(32)
    injected: dict[str, int] = {"frames": 0}
    rejected_before: list[int] = []

    def attack(it: int, total: int, info: dict[str, object]) -> None:
        """A third party on the link, posing as the ground station (sysid 255), unsigned."""
        if it not in (10, 11, 12):
            return
        import socket

        (srv,) = servers
        if not rejected_before:
            rejected_before.extend(c.rejected + c.mav.signing.unsigned_count for c in srv.codecs)
        mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        frames = []
        for sysid in range(1, 5):
            frames += [
                mav.command_long_encode(sysid, 1, 400, 0, 0.0, 21196.0, 0, 0, 0, 0, 0).pack(mav),  # force disarm
                mav.command_long_encode(sysid, 1, 21, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav),  # land
                mav.set_position_target_local_ned_encode(0, sysid, 1, 1, 0b110111111000, 0.0, 0.0, -150.0,
                                                         0, 0, 0, 0, 0, 0, 0, 0).pack(mav),  # out of the fence
            ]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for port in srv.ports:
                for f in frames:
                    s.sendto(f, ("127.0.0.1", port))
                    injected["frames"] += 1

    m = load_mission(_mission(tmp_path, 40))
    # the simulator in this process: the test reads its vehicles' signing counters
    summary, run = await fly(m, FlightOptions(dry_run=True, speedup=25, logs=tmp_path / "logs", signing_key=key,
                                              progress=attack, sim_process=False))
    (srv,) = servers
    assert injected["frames"] == 3 * 4 * 3 * 4
    after = [c.rejected + c.mav.signing.unsigned_count for c in srv.codecs]
    assert all(a - b >= 9 for a, b in zip(after, rejected_before)), (rejected_before, after)  # every frame dropped
    # nobody disarmed, landed or left OFFBOARD before the end of the mission; all 40 iterations flown
    assert summary["iterations"] == 40 and summary["failsafe"] == [] and summary["lost"] == []
    end = next(e["t"] for e in summary["events"] if e["event"] == "end_action")
    early = [e for e in summary["events"] if e["event"] == "state" and e["t"] < end and e["old"] == "offboard"]
    assert early == []
    assert summary["landed_all"] and summary["geofence_violations"] == 0


async def test_sigterm_with_stop_action_hold_brakes_and_holds(tmp_path: Path) -> None:
    import os
    import signal

    def progress(it: int, total: int, info: dict[str, object]) -> None:
        if it == 10:
            os.kill(os.getpid(), signal.SIGTERM)  # the flight's handler takes it

    m = load_mission(_mission(tmp_path, 100))
    summary, run = await fly(m, FlightOptions(dry_run=True, speedup=25, logs=tmp_path / "logs", progress=progress,
                                              stop_action="hold"))
    assert summary["stopped_by"] == "SIGTERM" and summary["iterations"] <= 12
    assert summary["end_action"] == "hold" and summary["end_action_done"] is True
    assert summary["landed_all"] is False  # holding in the air, as asked
    assert set(summary["final_states"].values()) == {"airborne"}
    end = next(e for e in summary["events"] if e["event"] == "end_action")
    assert end["reason"] == "operator stop"


def test_an_ardupilot_vehicle_whose_gcs_id_is_not_ours_is_reported(tmp_path: Path) -> None:
    from mbc_gcs.flight import Flight
    from mbc_gcs.telemetry import VehicleTelemetry

    async def go() -> list[dict[str, object]]:
        f = Flight(load_mission(_mission(tmp_path, 10)), FlightOptions(logs=tmp_path / "logs", say=said.append))
        try:
            f.fleet.cache.vehicles[1] = VehicleTelemetry(1, params={"MAV_GCS_SYSID": 200.0})  # ArduPilot 4.7's name
            f.fleet.cache.vehicles[2] = VehicleTelemetry(2, params={"SYSID_MYGCS": 255.0})  # the older name, ours
            for aid in (1, 2, 1):
                f.preflight.check_gcs_sysid(aid)
            return f.events.items
        finally:
            await f.close()

    said: list[str] = []
    events = asyncio.run(go())
    assert [e["vehicle"] for e in events if e["event"] == "gcs_sysid_mismatch"] == [1]
    assert said == ["vehicle 1: warning: MAV_GCS_SYSID is 200, not this ground station's id 255: its GCS failsafe "
                    "does not count our heartbeat (set MAV_GCS_SYSID to 255)"]


async def test_the_engine_and_j_opt_are_prepared_off_the_event_loop(tmp_path: Path, monkeypatch) -> None:
    """J_opt of a volume mission takes seconds on a fresh cache: the set-point stream must go on
    meanwhile (on the loop it stopped, and real-time vehicles all failed safe in HOLD)."""
    import time

    from mbc_gcs.flight import Flight

    monkeypatch.setenv("MBC_GCS_CACHE", str(tmp_path / "fresh-cache"))
    sends: list[float] = []

    class Veh:
        def send_position_ned(self, n: float, e: float, d: float) -> None:
            sends.append(time.monotonic())

    f = Flight(load_mission(MISSIONS / "volume.yaml"), FlightOptions(logs=tmp_path / "logs"))
    try:
        f.fleet.vehicles = {1: Veh()}
        f.targets.ned[1] = (0.0, 0.0, -5.0)
        f.targets.streaming.add(1)
        stream = asyncio.create_task(f.setpoints())
        t0 = time.monotonic()
        engine, jo = await f.loop.prepare(9)
        took = time.monotonic() - t0
        stream.cancel()
        await asyncio.gather(stream, return_exceptions=True)
    finally:
        await f.close()
    assert jo > 0 and engine.grid is not None
    assert took > 0.5  # it did real work (a fresh cache)
    gaps = [b - a for a, b in zip(sends, sends[1:])]
    assert len(sends) >= 8 * took and max(gaps) < 0.35, (took, max(gaps))  # 10 Hz went on


async def test_the_iterations_start_before_j_opt_is_known(tmp_path: Path, monkeypatch) -> None:
    """J_opt only says how far J is from its bound: the first iterations run without it (their
    progress has no J/J_opt) instead of keeping the vehicles hovering while it is computed
    (here 1.5 wall s, 37 mission s at 25x); it shows once known, and the summary has its own."""
    import mbc_gcs.flight.loop as loop_mod

    real = loop_mod.j_opt_beside

    async def slow_j_opt(grid: object, n: int) -> float:
        await asyncio.sleep(1.5)
        return await real(grid, n)

    monkeypatch.setattr(loop_mod, "j_opt_beside", slow_j_opt)
    ratios: list[object] = []

    def progress(it: int, total: int, info: dict[str, object]) -> None:
        ratios.append(info["j_ratio"])

    m = load_mission(_mission(tmp_path, 60))
    summary, run = await fly(m, FlightOptions(dry_run=True, speedup=25, logs=tmp_path / "logs", progress=progress))
    assert summary["iterations"] == 60 and summary["landed_all"]
    assert ratios[0] is None and isinstance(ratios[-1], float) and ratios[-1] > 1.0
    start = next(e["t"] for e in summary["events"] if e["event"] == "mbc_start")
    first = next(json.loads(x)["t"] for x in (run / "iterations.jsonl").read_text().splitlines() if '"iteration"' in x)
    assert first - start < 10.0, (start, first)  # not the 37 s J_opt took
    assert summary["j_opt"] > 0 and summary["j_ratio"] >= 1.0
