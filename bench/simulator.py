"""Benchmark: how much faster than real time the simulator runs 100 vehicles on one core.

Each vehicle is armed and flying (take-off, then hold): 250 Hz physics (compiled, a control
tick's five steps in one call), 50 Hz control, its telemetry encoded and sent over real UDP on
127.0.0.1 to a ground-station socket (drained by another process). Three telemetry sets: (a)
"position": LOCAL_POSITION_NED at 50 Hz plus HEARTBEAT and SYS_STATUS at 1 Hz each; (b)
"flight": what a flight asks every vehicle for (mbc_gcs.flight.options.STREAMS_HZ:
LOCAL_POSITION_NED 20 Hz, GLOBAL_POSITION_INT and ATTITUDE 5 Hz, the slow ones) and the 1 Hz
HEARTBEAT; (c) "px4": PX4 SITL's rates (LOCAL_POSITION_NED, GLOBAL_POSITION_INT, ATTITUDE,
POSITION_TARGET_LOCAL_NED at 50 Hz, and the slow ones); (d) "flight+setpoints": (b) with the
ground-station side answering each datagram with a position set-point, about 10 per vehicle per
simulated second as a flight streams them (each wakes the vehicle's logic and is parsed by
pymavlink). The clock is run far ahead so the loop
never sleeps; the factor is simulated seconds per wall second. The ground-station socket lives in
another process, so the simulator has its core to itself.

    python bench/simulator.py [--vehicles 100] [--seconds 10] [--telemetry position,flight,px4,flight+setpoints]

Writes bench/results/sim.json.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import socket
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from sim.autopilots import VehicleConfig  # noqa: E402
from sim.fleet import FleetConfig  # noqa: E402
from sim.server import FleetServer  # noqa: E402


def drain(port_q: mp.Queue[int], count_q: mp.Queue[object], seconds: float, setpoints: bool) -> None:
    """The ground-station side, in its own process (so it does not share the simulator's core).

    With ``setpoints``, it answers each datagram from a vehicle with a position set-point (one
    per pass of the simulator's loop, 10 per simulated second, as a flight streams them)."""
    from sim.codec import Codec

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    sock.bind(("127.0.0.1", 0))
    port_q.put(sock.getsockname()[1])
    targets = count_q.get()  # the vehicles' ports
    gcs = Codec(255, 190)
    frames = {}
    for i, port in enumerate(targets):
        addr = ("127.0.0.1", port)
        sock.sendto(b"\xfd\x09\x00\x00\x00\xfa\xbe\x00\x00\x00", addr)  # register as the peer
        frames[addr] = gcs.encode(("set_position_target_local_ned", {
            "time_boot_ms": 0, "target_system": i + 1, "target_component": 1, "coordinate_frame": 1, "type_mask": 0x0DF8,
            "x": 0.0, "y": 0.0, "z": -2.5, "vx": 0.0, "vy": 0.0, "vz": 0.0, "afx": 0.0, "afy": 0.0, "afz": 0.0, "yaw": 0.0,
            "yaw_rate": 0.0}))
    sock.settimeout(0.5)
    n = 0
    end = time.monotonic() + seconds + 5
    while time.monotonic() < end:
        try:
            _, addr = sock.recvfrom(65536)
            n += 1
            if setpoints:
                sock.sendto(frames[addr], addr)
        except TimeoutError:
            break
        except KeyError:
            pass
    count_q.put(n)


async def run(n: int, seconds: float, telemetry: str, setpoints: bool = False) -> dict:
    vehicles = [VehicleConfig(sysid=i + 1, autopilot="px4", ekf_delay_s=0.0) for i in range(n)]
    srv = FleetServer(FleetConfig(vehicles), layout="udp-server", speedup=10_000.0)
    for ap in srv.fleet.autopilots:
        if telemetry == "position":
            ap.intervals = {0: 1.0, 1: 1.0, 32: 1 / 50}
        elif telemetry == "flight":
            from mbc_gcs.flight.options import STREAMS_HZ

            ap.intervals = {0: 1.0, **{mid: 1.0 / hz for mid, hz in STREAMS_HZ.items()}}
        # flying, not parked: armed and taken off (to MIS_TAKEOFF_ALT), then holding
        ap._now = 0.0
        assert ap._arm_disarm([1.0] + [0.0] * 6, 0.0) == 0
        assert ap._takeoff([float("nan")] * 7, 0.0) == 0
    port_q: mp.Queue[int] = mp.Queue()
    count_q: mp.Queue[object] = mp.Queue()
    proc = mp.Process(target=drain, args=(port_q, count_q, seconds, setpoints), daemon=True)
    proc.start()
    port_q.get(timeout=10)
    await srv.start()
    count_q.put(list(srv.ports))
    await asyncio.sleep(0.5)
    t_sim0, sent0 = srv.fleet.t, sum(srv.sent)
    cpu0, t0 = time.process_time(), time.perf_counter()
    await asyncio.sleep(seconds)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - cpu0
    sim = srv.fleet.t - t_sim0
    sent = sum(srv.sent) - sent0
    await srv.stop()
    received = count_q.get(timeout=15)
    proc.join(5)
    return {
        "vehicles": n,
        "telemetry": telemetry,
        "setpoints": setpoints,
        "setpoints_received": sum(srv.received),
        "wall_s": wall,
        "cpu_s": cpu,
        "sim_s": sim,
        "factor": sim / wall,
        "messages_sent": sent,
        "messages_per_vehicle_per_sim_s": sent / n / sim if sim else 0.0,
        "datagrams_received_by_gcs": received,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vehicles", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--telemetry", default="position,flight,px4,flight+setpoints",
                    help="which telemetry sets (comma-separated; +setpoints: the ground-station side also sends "
                         "each vehicle a set-point per datagram it receives)")
    args = ap.parse_args()
    rows = []
    for telemetry in args.telemetry.split(","):
        name, plus, _ = telemetry.partition("+setpoints")
        r = asyncio.run(run(args.vehicles, args.seconds, name, setpoints=bool(plus)))
        print(r, flush=True)
        rows.append(r)
    print(write("sim", {"runs": rows}))


if __name__ == "__main__":
    main()
