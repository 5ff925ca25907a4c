"""Broadcast mode over real sockets: the agent alone beside a simulated vehicle (broadcast in,
set-points out), and whole dry runs through a shared, lossy radio channel (issue 14)."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import MISSIONS, ROOT

from mbc_gcs.agent import Agent
from mbc_gcs.agentcore import StepVerifier, ground_broadcast
from mbc_gcs.broadcast import (
    REPORT_APPLIED,
    REPORT_HOLDING,
    REPORT_PAYLOAD_TYPE,
    Broadcast,
    Override,
    Report,
    decode_report,
    tunnel_messages,
)
from mbc_gcs.engine import Engine
from mbc_gcs.frames import Geodetic, enu_to_geodetic, vehicle_ned_to_mission
from mbc_gcs.link import MavCodec, UdpLink
from mbc_gcs.mission import derive, load_mission
from mbc_gcs.telemetry import TelemetryCache
from mbc_gcs.vehicle import Clock, MavlinkVehicle


async def _until(cond: Any, timeout_s: float, what: str) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not cond():
        if loop.time() > end:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


async def test_the_agent_alone_flies_its_vehicle_from_broadcasts_and_holds_without_them() -> None:
    from sim.autopilots import VehicleConfig
    from sim.fleet import FleetConfig
    from sim.server import FleetServer

    m = load_mission(MISSIONS / "4agents.yaml")
    origin = Geodetic(m.origin.lat_deg, m.origin.lon_deg, m.origin.alt_m)
    start = np.array(m.agent_list()[0].start, dtype=float)
    lat, lon, alt = enu_to_geodetic(origin, start)
    sim = FleetServer(FleetConfig([VehicleConfig(sysid=1, autopilot="px4", home_lat_deg=float(lat), home_lon_deg=float(lon),
                                                 home_alt_m=float(alt), ekf_delay_s=0.5, params={"COM_OF_LOSS_T": 2.0})]),
                      layout="udp-server", speedup=10.0)
    await sim.start()
    clock = Clock(10.0)
    clock.follow(sim.clock)
    cache = TelemetryCache()
    reports: list[Any] = []
    ground: UdpLink | None = None
    veh: MavlinkVehicle | None = None

    def on_message(msg: Any, now: float) -> None:
        if msg.get_type() == "TUNNEL" and int(msg.payload_type) == REPORT_PAYLOAD_TYPE:
            reports.append(decode_report(bytes(msg.payload[: msg.payload_length])))
            return
        v = cache.feed(msg, clock.to_mission(now))
        if v is not None and veh is not None:
            veh.on_message(msg)

    ground = UdpLink("udpin://127.0.0.1:0", MavCodec(255, 190), on_message)
    await ground.open()
    agent = Agent(m, 1, f"udpout://127.0.0.1:{sim.ports[0]}", f"udpout://127.0.0.1:{ground.local_port}", clock=clock)
    await agent.start()
    hb = asyncio.create_task(_heartbeats(ground, clock))
    stream: asyncio.Task[None] = asyncio.create_task(asyncio.sleep(0))
    try:
        # everything the ground station knows of the vehicle came through the agent's relay
        await _until(lambda: 1 in cache.vehicles, 10, "the vehicle's heartbeat through the agent")
        tel = cache.vehicles[1]
        veh = MavlinkVehicle(1, ground, tel, clock, command_timeout_s=0.3)
        await veh.request_streams({32: 20.0, 49: 1.0, 242: 1.0, 245: 2.0}, wait=False)
        await _until(lambda: tel.origin is not None and tel.pos_ned is not None, 20, "an origin and a position")

        def here() -> np.ndarray:
            assert tel.origin is not None and tel.pos_ned is not None
            return vehicle_ned_to_mission(origin, tel.origin, np.array(tel.pos_ned))

        await veh.arm()  # commands reach the autopilot through the agent
        await veh.takeoff(5.0)
        await _until(lambda: here()[2] > 4.0, 30, "the climb")
        hover = here()
        hover_ned = tel.pos_ned
        assert hover_ned is not None

        async def ground_setpoints() -> None:  # PX4 wants set-points before OFFBOARD: the ground station's own,
            while not reports:                 # relayed, until the agent's first report (as a flight does)
                veh.send_position_ned(*hover_ned)
                await clock.sleep(0.1)

        stream = asyncio.create_task(ground_setpoints())
        await clock.sleep(1.5)
        await veh.set_mode("OFFBOARD")
        assert agent.controlling()

        # a garbage frame and a broadcast cut short change nothing
        goal = np.array([hover[0] + 3.0, hover[1] + 2.0, 5.0])
        b0 = Broadcast(0, 1.0, 0.05, tuple([0.0] * agent.core.signs.k), frozenset({1}),
                       (Override(1, 1, (float(goal[0]), float(goal[1]), float(goal[2]))),))
        specs = tunnel_messages(b0)
        assert len(specs) > 1
        ground.send(specs[0])
        ground.send(("tunnel", {**specs[1][1], "payload": [7] * 128, "payload_length": 128}))
        await clock.sleep(0.5)
        assert agent.target_enu is None and not reports
        # whole broadcasts, one per period: the agent flies its override (broadcast in, set-points out)
        it = 0
        loop = asyncio.get_running_loop()
        end = loop.time() + 30
        while np.linalg.norm(here() - goal) >= 0.5:
            assert loop.time() < end, "timed out waiting for the flight to the override"
            for spec in tunnel_messages(dataclasses.replace(b0, iteration=it)):
                ground.send(spec)
            it += 1
            await clock.sleep(1.0)
            assert reports and reports[-1].status == REPORT_APPLIED
            assert np.allclose(reports[-1].target_enu, goal)
        assert agent.counts["setpoints"] > 10 and not agent.holding and tel.mode == "OFFBOARD"
        await stream
        # the MBC law from an engine step, checked against the agent's report
        eng = Engine(m, mode="broadcast")
        x = np.array([a.start for a in m.agent_list()], dtype=float)
        check = StepVerifier(m, m.controller.seed)
        active = np.array([True, False, False, False])
        for _ in range(it):  # iterations 0 .. it - 1 went out above (the override)
            eng.step(x, active)
        for _ in range(5):
            x[0] = here()
            r = eng.step(x, active)
            b = ground_broadcast(r, [1, 2, 3, 4])
            n_before = len(reports)
            for s in tunnel_messages(b):
                ground.send(s)
            await _until(lambda n=n_before: len(reports) > n, 5, "a report")
            rep = reports[-1]
            assert rep.iteration == b.iteration and rep.status == REPORT_APPLIED
            mis = check.mismatch(b, rep)
            assert mis is not None and mis <= 1e-9
            await clock.sleep(1.0)
        # the broadcasts stop: after two periods it brakes, holds, and says so
        await _until(lambda: agent.holding, 5, "the hold")
        await _until(lambda: reports[-1].status == REPORT_HOLDING, 3, "a holding report")
        held = here()
        await clock.sleep(3.0)
        assert np.linalg.norm(here() - held) < 1.0 and tel.mode == "OFFBOARD"  # still streaming: no offboard loss
        assert agent.assembler.refused  # the cut-short broadcast was counted
        # the ground station goes silent: after 10 s the agent stops streaming, the autopilot's failsafe acts
        hb.cancel()
        await _until(lambda: agent.counts["ground_lost"] == 1, 5, "the ground station given up")
        await _until(lambda: tel.mode != "OFFBOARD", 5, "the offboard-loss failsafe")
    finally:
        for task in (hb, stream):
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        await agent.stop()
        await ground.close()
        await sim.stop()


async def _heartbeats(link: UdpLink, clock: Clock) -> None:
    from mbc_gcs.protocol import GCS_HEARTBEAT

    while True:
        with contextlib.suppress(Exception):
            link.send(GCS_HEARTBEAT)
        await clock.sleep(1.0)


def _broadcast_mission(tmp_path: Path, iterations: int) -> Path:
    raw = yaml.safe_load((MISSIONS / "4agents.yaml").read_text())
    raw["controller"]["iterations"] = iterations
    raw["controller"]["mode"] = "broadcast"
    p = tmp_path / "m.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


async def test_a_broadcast_dry_run_through_a_lossy_radio_that_is_cut_for_5_s(tmp_path: Path) -> None:
    from mbc_gcs.flight import FlightOptions, fly
    from mbc_gcs.replay import load_log, verify

    m = load_mission(_broadcast_mission(tmp_path, 40))
    # at 10 x the 5-s cut is 0.5 s of wall time: at 25 x (0.2 s) a loaded machine's event-loop stall
    # could outlast the agents' chance to notice it (seen once in CI: two agents never held)
    opts = FlightOptions(dry_run=True, speedup=10, logs=tmp_path / "logs", broadcast_loss=0.1, broadcast_cut=(12.0, 5.0))
    summary, run = await fly(m, opts)
    assert summary["mode"] == "broadcast" and summary["landed_all"] and summary["end_action_done"]
    assert summary["separation_violations"] == summary["geofence_violations"] == summary["obstacle_violations"] == 0
    b = summary["broadcast"]
    assert b["broadcasts"] == 41 and b["radio"]["lost"] > 0 and b["radio"]["cut"] > 0
    assert summary["agent_step_mismatch_max_m"] is not None and summary["agent_step_mismatch_max_m"] <= 1e-6
    # every applied report was checked; a lost frame loses its whole broadcast for that agent (3 frames here)
    assert b["reports"]["checked"] == sum(b["applied_per_vehicle"].values()) > 60 and not b["reports"].get("mismatch")
    # no set-points over the radio once the agents fly; the broadcast is the downlink's bulk
    per = summary["downlink_bytes_by_message"]
    assert per.get("set_position_target_local_ned", 0) == 0 and per["tunnel"] > 0
    assert summary["downlink_bytes_per_iteration"] < 4 * 10 * 40  # central streams 4 x 10 set-points of 53 bytes
    # the cut: every agent held, then flew on
    events = summary["events"]
    # counted from the first iteration (not from the wait for J_opt, which a loaded machine stretches)
    start = next(json.loads(x) for x in (run / "iterations.jsonl").read_text().splitlines() if '"start"' in x)
    assert next(e["t"] for e in events if e["event"] == "radio_cut_scheduled") >= start["t"]
    for kind in ("agent_holding", "agent_resumed"):
        assert {e["vehicle"] for e in events if e["event"] == kind} == {1, 2, 3, 4}, kind
    assert all(a["holds"] >= 1 for a in b["agents"])
    # the end: a broadcast with nobody active, every agent holds; expected, so no event for it
    assert all(e["iteration"] < 40 for e in events if e["event"] == "agent_holding")
    # replay --verify checks the ground station's computation, the broadcasts and every report
    ok, msg = verify(load_log(run))
    assert ok, msg
    assert "broadcasts identical" in msg and "agent reports match" in msg
    lines = (run / "iterations.jsonl").read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if '"report"' in line and decode_report(
        bytes.fromhex(json.loads(line)["payload"])).status == REPORT_APPLIED)
    rec = json.loads(lines[k])
    raw = bytearray.fromhex(rec["payload"])
    raw[31 + 7] ^= 0x01  # one bit of the target's x
    lines[k] = json.dumps({**rec, "payload": raw.hex()})
    (run / "iterations.jsonl").write_text("\n".join(lines) + "\n")
    ok, msg = verify(load_log(run))
    assert not ok and "report" in msg and "recomputed" in msg, msg


async def test_broadcast_mode_stops_before_take_off_when_the_vehicles_are_slower_than_the_mission(tmp_path: Path) -> None:
    """The agents step by the mission's speed limits: vehicles that climb at 2 m/s (of the 3 the
    mission assumes) stop the flight before any take-off, with the fix to make."""
    from mbc_gcs.flight import FlightError, FlightOptions, fly

    m = load_mission(_broadcast_mission(tmp_path, 10))
    with pytest.raises(FlightError) as e:
        await fly(m, FlightOptions(dry_run=True, speedup=10, logs=tmp_path / "logs", sim_params={"MPC_Z_VEL_MAX_UP": 2.0}))
    text = " ".join(e.value.args[0])
    assert "up_m_s 2 m/s" in text and "below the mission's 3" in text and "controller.speed_limits {up_m_s: 2}" in text
    run = next((tmp_path / "logs").iterdir())
    summary = json.loads((run / "summary.json").read_text())
    assert not any(ev["event"] == "takeoff_failed" for ev in summary["events"]) and summary["iterations"] == 0
    assert not any(ev["event"] in ("armed", "mbc_start") for ev in summary["events"])


def test_broadcast_mode_refuses_what_it_cannot_fly(tmp_path: Path) -> None:
    def fly(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "mbc_gcs", "fly", "--dry-run", *args, "--logs", str(tmp_path / "logs")],
                              capture_output=True, text=True, cwd=ROOT, timeout=60)

    raw = yaml.safe_load((MISSIONS / "4agents.yaml").read_text())
    raw["controller"]["variant"] = "lloyd"
    (tmp_path / "lloyd.yaml").write_text(yaml.safe_dump(raw))
    p = fly(str(tmp_path / "lloyd.yaml"), "--mode", "broadcast")
    assert p.returncode == 2 and "broadcast needs variant mbc or pbc" in p.stderr and "Traceback" not in p.stderr
    p = fly(str(MISSIONS / "4agents.yaml"), "--broadcast-loss", "0.1")
    assert p.returncode == 2 and "--mode broadcast" in p.stderr
    p = fly(str(MISSIONS / "4agents.yaml"), "--mode", "broadcast", "--broadcast-cut", "soon")
    assert p.returncode == 2 and "AT:SECONDS" in p.stderr
    assert not (tmp_path / "logs").exists()
    p = subprocess.run([sys.executable, "-m", "mbc_gcs", "agent", "--mission", str(MISSIONS / "4agents.yaml"), "--id", "9",
                        "--autopilot", "udpout://127.0.0.1:1", "--radio", "udpout://127.0.0.1:2"],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert p.returncode == 2 and "agent 9 is not in the mission" in p.stderr and "Traceback" not in p.stderr
    with pytest.raises(ValueError, match="MBC or PBC"):
        Agent(derive(load_mission(MISSIONS / "4agents.yaml"), {"controller.variant": "bc"}), 1, "udpout://127.0.0.1:1",
              "udpout://127.0.0.1:2")


async def test_the_ground_station_checks_every_report_before_it_counts(tmp_path: Path) -> None:
    from mbc_gcs.broadcast import encode_report, report_message
    from mbc_gcs.flight import Flight, FlightOptions

    m = load_mission(MISSIONS / "4agents.yaml")
    f = Flight(m, FlightOptions(logs=tmp_path / "logs", mode="broadcast"))
    gb = f.loop.bcast
    assert gb is not None
    try:
        gb.start(m.controller.seed)

        def frame(sender: int, spec: Any) -> Any:  # real bytes through pymavlink, as a link decodes them
            ((msg, _),) = MavCodec(255, 190).parse(MavCodec(sender, 191).pack(spec))
            return msg

        rep = Report(3, 2, REPORT_APPLIED, (1.0, 2.0, 3.0), (1.5, 2.0, 3.0), (0.5, 0.0, 0.0))
        gb.on_tunnel(frame(3, report_message(rep)))  # agent 3 speaking for vehicle 2
        good = report_message(rep)
        nan = bytearray(encode_report(rep))
        nan[7:15] = b"\x00\x00\x00\x00\x00\x00\xf8\x7f"  # the position's x: NaN
        short = {**good[1], "payload_length": 40}
        gb.on_tunnel(frame(2, ("tunnel", {**good[1], "payload": list(bytes(nan).ljust(128, b"\0"))})))
        gb.on_tunnel(frame(2, ("tunnel", short)))
        gb.on_tunnel(frame(2, ("tunnel", {**good[1], "payload_length": 255})))  # longer than the field: cut to it
        assert gb.reports == {"wrong_sender": 1, "malformed": 3}
        assert not gb.took_over and gb.mismatch_max_m == 0.0  # none of them counted
        gb.on_tunnel(frame(2, good))  # a good one, for an iteration never broadcast: counted, not checked
        assert gb.reports["received"] == 1 and gb.reports["unchecked"] == 1 and gb.took_over == {2}
    finally:
        await f.close()
