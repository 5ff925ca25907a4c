"""The simulated fleet in a process of its own (sim.process): real MAVLink over UDP on 127.0.0.1,
one clock shared by the two processes, held back by whichever side falls behind."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import socket
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim.autopilots import VehicleConfig
from sim.clock import ClockBoard, FollowerClock, SharedSimClock
from sim.fleet import FleetConfig
from sim.process import FleetProcess, pulse_before_waiting
from sim.server import EndpointSpec


def _fleet(n: int = 2) -> FleetConfig:
    return FleetConfig([VehicleConfig(sysid=i + 1, autopilot="px4") for i in range(n)])


async def _heartbeat_from(port: int, timeout_s: float = 5.0) -> mavlink.MAVLink_heartbeat_message:
    """Send a ground station's HEARTBEAT to a vehicle's UDP port; return the vehicle's first one."""
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setblocking(False)
    try:
        sock.sendto(mav.heartbeat_encode(6, 8, 0, 0, 0).pack(mav), ("127.0.0.1", port))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                data = sock.recv(65536)
            except BlockingIOError:
                await asyncio.sleep(0.01)
                continue
            for msg in mav.parse_buffer(data) or []:
                if msg.get_type() == "HEARTBEAT":
                    return msg
        raise AssertionError(f"no HEARTBEAT from port {port}")
    finally:
        sock.close()


async def test_the_fleet_answers_from_its_own_process_and_its_clock_is_followed() -> None:
    fp = FleetProcess(_fleet(2), speedup=10.0)
    await fp.start()
    try:
        pid = fp._proc.pid  # type: ignore[union-attr]
        assert pid != os.getpid() and len(fp.ports) == 2
        for port in fp.ports:
            hb = await _heartbeat_from(port)
            assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
        clock = fp.clock
        assert clock is not None
        t1 = clock.now()
        await asyncio.sleep(0.5)
        t2 = clock.now()
        assert 2.0 < t2 - t1 <= 5.0 + 0.2  # about 10 x the wall time, never more
        # the terminal's Ctrl-C is the ground station's: the simulator does not die of it
        os.kill(pid, signal.SIGINT)
        await asyncio.sleep(0.2)
        assert fp._proc is not None and fp._proc.poll() is None
        await _heartbeat_from(fp.ports[0])
    finally:
        await fp.stop()
    assert fp._proc is None  # reaped
    assert all(s > 0 for s in fp.sent) and all(r > 0 for r in fp.received)
    # stopped: the clock runs on unbounded from where it was, never back
    t3 = clock.now()
    await asyncio.sleep(0.05)
    assert clock.now() > t3 >= t2


async def test_a_follower_that_falls_behind_holds_the_simulation_back() -> None:
    """The ground station's event loop blocked for 0.6 wall s at 25 x: without the pulse the
    simulation would run 15 simulated seconds past it; it stands still 0.2 s past the last
    pulse, and the child books the rest as lost time."""
    fp = FleetProcess(_fleet(1), speedup=25.0, follower_lag_s=0.2)
    await fp.start()
    try:
        clock = fp.clock
        assert clock is not None
        await asyncio.sleep(0.3)
        lost0 = clock.lost_s
        t1 = clock.now()
        time.sleep(0.6)  # the event loop blocked: no pulses
        t2 = clock.now()
        assert t2 - t1 <= 0.2 + 1e-6
        await asyncio.sleep(0.1)  # the child books its lost time when it next reads its clock
        assert clock.lost_s - lost0 > 0.6 * 25 - 1.0
        t3 = clock.now()
        await asyncio.sleep(0.4)
        assert clock.now() - t3 > 3.0  # and it runs on once the pulses are back
    finally:
        await fp.stop()


async def test_the_loop_pulses_each_time_it_is_about_to_wait() -> None:
    """Pulsed before every wait of the event loop (two hooks in turn), none after the undo."""
    loop = asyncio.get_running_loop()
    calls: list[str] = []
    undo_a = pulse_before_waiting(loop, lambda: calls.append("a"))
    undo_b = pulse_before_waiting(loop, lambda: calls.append("b"))
    assert undo_a is not None and undo_b is not None
    try:
        for _ in range(5):
            await asyncio.sleep(0.001)  # each sleep: the loop waits in its selector at least once
        assert calls.count("a") >= 5 and calls.count("b") == calls.count("a")
        assert calls[:2] == ["a", "b"]
    finally:
        undo_a()
    n = len(calls)
    await asyncio.sleep(0.002)
    assert "a" not in calls[n:] and "b" in calls[n:]
    undo_b()
    n = len(calls)
    await asyncio.sleep(0.002)
    assert calls[n:] == []
    assert pulse_before_waiting(object(), lambda: None) is None  # type: ignore[arg-type]  # no selector: the timer alone


async def test_the_simulator_stops_when_its_caller_dies() -> None:
    """The child's life line is its standard input: closed without a word (the ground station
    killed), it stops its fleet and exits."""
    fp = FleetProcess(_fleet(1), speedup=5.0)
    await fp.start()
    proc = fp._proc
    assert proc is not None and proc.stdin is not None
    try:
        proc.stdin.close()
        await asyncio.to_thread(proc.wait, 15)
        assert proc.returncode == 0
    finally:
        await fp.stop()


async def test_a_simulator_that_cannot_bind_says_why() -> None:
    cfg = _fleet(1)
    fp = FleetProcess(cfg, layout="endpoints", endpoints=[[EndpointSpec("serial", "/nonexistent/tty-mbc", 57600)]])
    with pytest.raises(OSError, match="simulator process: /nonexistent/tty-mbc"):
        await fp.start()
    assert fp._proc is None
    await fp.stop()  # a no-op


def test_the_two_sides_of_a_board_read_the_same_time(tmp_path) -> None:
    """The follower computes what the simulator's clock reads: the same numbers give the same
    time (to the gap between the two reads), both stand still at the physics' bound and at
    the lag past the follower's pulse, and neither goes back."""
    board = ClockBoard.create(100.0)
    try:
        sim_clock = SharedSimClock(100.0, board, follower_lag_s=0.5)
        follower = FollowerClock(ClockBoard(board.path), follower_lag_s=0.5)
        board.unlink()
        time.sleep(0.02)
        a, b = sim_clock.now(), follower.now()
        assert abs(a - b) < 0.5 and b >= a
        sim_clock.bound = a + 1.0
        time.sleep(0.05)  # 5 simulated seconds: both stop at the bound
        assert sim_clock.now() == pytest.approx(a + 1.0) and follower.now() == pytest.approx(a + 1.0)
        assert sim_clock.lost_s > 3.0 and follower.lost_s == pytest.approx(sim_clock.lost_s)
        sim_clock.bound = math.inf
        follower.pulse()
        p = follower._pulse
        time.sleep(0.05)
        assert sim_clock.now() == pytest.approx(p + 0.5) and sim_clock.held()
        assert follower.now() == pytest.approx(p + 0.5)
        follower.release()
        time.sleep(0.01)
        assert sim_clock.now() > p + 0.5 and not sim_clock.held()
        last = follower.now()
        follower.detach()
        assert follower.now() >= last
        follower.board.close()
    finally:
        board.close()


async def test_a_simulator_that_dies_lets_the_clock_run_on() -> None:
    """Killed outright, the child's board would stand still for ever and with it every timer of
    the ground station; the follower notices and its clock runs on by itself."""
    fp = FleetProcess(_fleet(1), speedup=20.0)
    await fp.start()
    try:
        assert fp._proc is not None and fp.clock is not None
        os.kill(fp._proc.pid, signal.SIGKILL)
        await asyncio.sleep(0.3)
        assert fp.exited == -signal.SIGKILL
        t1 = fp.clock.now()
        await asyncio.sleep(0.2)
        assert fp.clock.now() - t1 > 2.0  # 20 x, unbounded
    finally:
        await fp.stop()


async def test_a_dry_run_whose_simulator_is_killed_ends_with_every_vehicle_lost(tmp_path, monkeypatch) -> None:
    """The simulator process killed mid-mission: the flight does not hang on a clock that no
    longer moves; its vehicles fall silent, are lost, and the flight ends with that reason and
    its summary written."""
    from mbc_gcs.flight import FlightError, FlightOptions, fly
    from mbc_gcs.mission import load_mission

    procs: list[FleetProcess] = []
    start = FleetProcess.start

    async def keep(self: FleetProcess) -> None:
        procs.append(self)
        await start(self)

    def kill_at_5(it: int, total: int, info: dict[str, object]) -> None:
        if it == 5 and procs and procs[0]._proc is not None:
            os.kill(procs[0]._proc.pid, signal.SIGKILL)

    root = Path(__file__).resolve().parent.parent
    m = load_mission(root / "missions" / "4agents.yaml")
    monkeypatch.setattr(FleetProcess, "start", keep)
    t0 = time.monotonic()
    with pytest.raises(FlightError, match="every vehicle was lost"):
        await asyncio.wait_for(fly(m, FlightOptions(dry_run=True, speedup=25, iterations=40, logs=tmp_path,
                                                    progress=kill_at_5)), 120)
    assert time.monotonic() - t0 < 120
    assert procs and procs[0].exited == -signal.SIGKILL
    (run,) = [d for d in tmp_path.iterdir() if d.is_dir()]
    summary = json.loads((run / "summary.json").read_text())
    assert sorted(summary["lost"]) == [1, 2, 3, 4] and summary["iterations"] < 40


async def test_a_dry_run_whose_simulator_cannot_start_says_so(tmp_path, monkeypatch) -> None:
    """No shared clock (a full or unwritable temporary directory): a FlightError that says what
    failed, no traceback, nothing flown."""
    from mbc_gcs.flight import FlightError, FlightOptions, fly
    from mbc_gcs.mission import load_mission

    def no_room(speedup: float) -> ClockBoard:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ClockBoard, "create", staticmethod(no_room))
    m = load_mission(Path(__file__).resolve().parent.parent / "missions" / "4agents.yaml")
    with pytest.raises(FlightError, match="simulated vehicles could not start: simulator process: cannot share its clock"):
        await fly(m, FlightOptions(dry_run=True, speedup=25, iterations=5, logs=tmp_path))


@pytest.mark.parametrize("reply", [{"ports": ["x", 1]}, {"ports": [1]}, {"ports": [-1, 2]}, {"ports": [1.5, 2]}, {"hello": 1}])
async def test_an_answer_from_the_child_that_is_not_its_ports_is_refused(reply: dict, monkeypatch) -> None:
    """What comes back on the child's pipe is checked before it is used: anything but one port
    per vehicle is an OSError that says what came, and the child is killed and reaped."""
    monkeypatch.setattr(FleetProcess, "_hello", lambda self, data: reply)
    fp = FleetProcess(_fleet(2), speedup=5.0)
    with pytest.raises(OSError, match="simulator process: "):
        await fp.start()
    assert fp._proc is None and fp.clock is None
