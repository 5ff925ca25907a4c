"""Benchmark: one ground-station process streaming position set-points at 10 Hz to N simulated
vehicles, the mbc-gcs stream beside MAVSDK-Python (v4, native), side by side in one run.

Three processes: the simulator (N PX4 vehicles at real time, UDP, each sending the telemetry set
a flight asks for: LOCAL_POSITION_NED 20 Hz, GLOBAL_POSITION_INT and ATTITUDE 5 Hz, the slow
ones), and each ground station in turn in its own process, connected to every vehicle:

* ``mbc``: the flight's own code path (``mbc_gcs.flight``): a link per vehicle, every packet
  decoded into the telemetry cache and written to flight.tlog, the 1 Hz heartbeat, the
  supervisor, and the set-point stream at ``timing.setpoint_rate_hz`` = 10 Hz.
* ``mbc-mavsdk``: the same flight code with every agent on ``backend: mavsdk`` (MAVSDK's
  Offboard and Telemetry plugins through the logging relays of ``mbc_gcs.mavsdk_backend``).
* ``mbc-nochecks``: ``mbc`` with the links' sticky routing and field checks switched off (their
  cost, measured beside).
* ``mavsdk``: one ``mavsdk.asyncio.Mavsdk`` with a connection per vehicle, an ``Offboard``
  plugin per system, ``set_position_ned`` called for every vehicle every 100 ms. (MAVSDK's
  Offboard plugin also re-sends the last set-point at 20 Hz by itself, so its vehicles receive
  about 30 per second.)

The simulator time-stamps every SET_POSITION_TARGET_LOCAL_NED it receives, per vehicle. Figures:
CPU of the ground-station process (all threads) as a fraction of one core, resident memory per
vehicle (after connecting minus before), the receiver-side gaps between set-points (p50, p99,
max), p99 jitter (|gap - 100 ms|, mbc only: MAVSDK's mixed 10 + 20 Hz stream has no single
period), and deadlines met: a deadline is missed for every 100 ms a vehicle goes without a new
set-point beyond a 50 ms grace (a gap of 150 ms or less misses none). The ``wire_`` figures take
the same from the kernel's receive time stamp of each set-point's datagram (SO_TIMESTAMPNS): when
it reached the vehicle's socket, whether or not the busy simulator read it at once. "Vehicles one core holds at
10 Hz" is N / CPU fraction, an extrapolation from this run.

    python bench/streaming.py [--vehicles 100] [--seconds 20] [--backends mbc,mavsdk] [--name streaming]

Writes bench/results/streaming.json (or NAME.json).
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import deadlines, write  # noqa: E402

PERIOD_S = 0.1
STREAMS_HZ = {0: 1.0, 1: 1.0, 32: 20.0, 33: 5.0, 30: 5.0, 85: 1.0, 242: 1.0, 245: 2.0, 147: 1.0}


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


# -- the simulator process -----------------------------------------------------------------------
def _kernel_timestamps() -> dict[str, float | None]:
    """Make the simulator's UDP sockets read with the kernel's receive time stamp
    (SO_TIMESTAMPNS, the wall clock): the time a set-point arrived, however late the busy
    simulator reads it. Returns where the stamp of the datagram being handled is kept."""
    import socket
    import struct

    from sim.udp import UdpSocket

    so_timestampns = getattr(socket, "SO_TIMESTAMPNS", 35)
    rx: dict[str, float | None] = {"t": None}
    plain_open = UdpSocket.open

    def open_stamped(self: Any, host: str, port: int) -> int:
        bound = plain_open(self, host, port)
        self.sock.setsockopt(socket.SOL_SOCKET, so_timestampns, 1)
        return bound

    def read(self: Any, stop_at: float = float("inf")) -> None:
        sock = self.sock
        for _ in range(self.batch):
            if sock is None or sock is not self.sock:
                return
            try:
                data, anc, _flags, addr = sock.recvmsg(65535, 64)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            rx["t"] = None
            for level, kind, cdata in anc:
                if level == socket.SOL_SOCKET and kind == so_timestampns and len(cdata) >= 16:
                    sec, nsec = struct.unpack("qq", cdata[:16])
                    rx["t"] = sec + nsec * 1e-9
            self.on_datagram(data, addr)
            if time.perf_counter() >= stop_at:
                return

    UdpSocket.open = open_stamped  # type: ignore[method-assign]
    if hasattr(UdpSocket, "_read"):  # (a tree before the per-pass budget read in _readable itself)
        UdpSocket._read = read  # type: ignore[method-assign]
    else:  # pragma: no cover - older trees, for side-by-side runs
        UdpSocket._readable = read  # type: ignore[method-assign]
    return rx


def sim_process(n: int, ports_q: Any, cmd_q: Any, out_q: Any) -> None:
    from sim.autopilots import VehicleConfig
    from sim.fleet import FleetConfig
    from sim.server import FleetServer

    rx = _kernel_timestamps()

    async def main() -> None:
        cfgs = [VehicleConfig(sysid=i + 1, autopilot="px4", ekf_delay_s=0.0,
                              home_lat_deg=47.3977 + 1e-4 * (i // 10), home_lon_deg=8.5456 + 1e-4 * (i % 10))
                for i in range(n)]
        srv = FleetServer(FleetConfig(cfgs), layout="udp-server", speedup=1.0)
        arrivals: list[list[float]] = [[] for _ in range(n)]
        wire: list[list[float]] = [[] for _ in range(n)]
        handle = srv.fleet.handle
        mono_minus_real = time.monotonic() - time.time()

        def timed(i: int, msg: Any, now: float) -> Any:
            if msg.get_msgId() == 84:  # SET_POSITION_TARGET_LOCAL_NED
                arrivals[i].append(time.monotonic())
                if rx["t"] is not None:  # when the kernel took the datagram, on the monotonic clock
                    wire[i].append(rx["t"] + mono_minus_real)
            elif msg.get_msgId() == 76 and msg.command == 511:  # keep the stream set fixed for both
                return []
            return handle(i, msg, now)

        srv.fleet.handle = timed  # type: ignore[method-assign]
        for ap in srv.fleet.autopilots:
            ap.intervals = {mid: 1.0 / hz for mid, hz in STREAMS_HZ.items()}
        await srv.start()
        ports_q.put(list(srv.ports))
        marks: list[tuple[float, int]] = []
        while True:
            await asyncio.sleep(0.2)
            if not cmd_q.empty():
                cmd = cmd_q.get()
                if cmd == "stop":
                    break
                if cmd == "mark":
                    marks.append((time.monotonic(), sum(srv.sent)))
        await srv.stop()
        out_q.put({"arrivals": arrivals, "wire": wire, "marks": marks})

    asyncio.run(main())


# -- the ground stations -------------------------------------------------------------------------
def _mission(ports: list[int], backend: str = "mavlink") -> Any:
    from mbc_gcs.mission import parse_mission

    n = len(ports)
    side = int(np.ceil(np.sqrt(n)))
    agents = [{"id": i + 1, "start": [10.0 * (i % side), 10.0 * (i // side), 0.0], "url": f"udpout://127.0.0.1:{p}",
               "backend": backend} for i, p in enumerate(ports)]
    size = 10.0 * side + 20
    return parse_mission({"fileversion": 1, "name": "stream-bench", "domain": {"min": [-10, -10, 0], "max": [size, size, 50]},
                          "agents": agents, "controller": {"grid_m": 10.0}, "altitude": {"target_m": 20},
                          "timing": {"setpoint_rate_hz": 1.0 / PERIOD_S}})


def gcs_mbc(ports: list[int], seconds: float, out_q: Any, backend: str = "mavlink", checks: bool = True) -> None:
    from mbc_gcs.flight import Flight, FlightOptions
    from mbc_gcs.mavsdk_backend import MavsdkVehicle
    from mbc_gcs.vehicle import MavlinkVehicle

    sent: dict[int, list[float]] = {}
    cls: Any = MavlinkVehicle if backend == "mavlink" else MavsdkVehicle
    send = cls.send_position_ned

    def timed(self: Any, *a: Any, **k: Any) -> None:
        send(self, *a, **k)
        sent.setdefault(self.sysid, []).append(time.monotonic())

    cls.send_position_ned = timed

    async def main() -> dict[str, Any]:
        m = _mission(ports, backend)
        base = _rss_mb()
        with tempfile.TemporaryDirectory() as tmp:
            f = Flight(m, FlightOptions(logs=Path(tmp)))
            urls = {a.id: a.url or "" for a in f.fleet.agents}
            t0 = time.perf_counter()
            await f.links.open(urls)
            if not checks:  # the same flight without sticky routing and the field checks: their cost
                for link in f.links.links.values():
                    link.bindings = None
                    link.screen = None
            f._tasks.append(asyncio.create_task(f.heartbeat()))
            f._tasks.append(asyncio.create_task(f.supervisor.run(lambda: 0, None, f.status)))
            end = time.monotonic() + 30.0
            while time.monotonic() < end and not all((v := f.fleet.cache.vehicles.get(a)) is not None and v.heartbeat_t is not None
                                                     for a in f.fleet.ids):
                await asyncio.sleep(0.1)
            found = [a for a in f.fleet.ids if (v := f.fleet.cache.vehicles.get(a)) is not None and v.heartbeat_t is not None]
            discovery = time.perf_counter() - t0
            for aid in found:
                f.targets.ned[aid] = (0.0, 0.0, -5.0)
                f.targets.streaming.add(aid)
            f._tasks.append(asyncio.create_task(f.setpoints()))
            await asyncio.sleep(2.0)  # settle
            w0, c0 = time.monotonic(), time.process_time()
            await asyncio.sleep(seconds)
            w1, c1 = time.monotonic(), time.process_time()
            rss = _rss_mb()
            await f.close()
        name = ("mbc" if checks else "mbc-nochecks") if backend == "mavlink" else "mbc-mavsdk"
        return {"backend": name, "connected": len(found), "discovery_s": discovery, "window": [w0, w1],
                "cpu_s": c1 - c0, "rss_base_mb": base, "rss_mb": rss, "sent": list(sent.values())}

    out_q.put(asyncio.run(main()))


def gcs_mavsdk(ports: list[int], seconds: float, out_q: Any) -> None:
    import mavsdk.asyncio as M
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw

    async def main() -> dict[str, Any]:
        base = _rss_mb()
        cfg = M.Configuration.create_with_component_type(M.ComponentType.GROUND_STATION)
        async with M.Mavsdk(cfg) as m:
            t0 = time.perf_counter()
            for p in ports:
                await m.add_any_connection(f"udpout://127.0.0.1:{p}")
            systems: list[Any] = []
            while time.perf_counter() - t0 < 60:
                systems = await m.get_systems()
                if len(systems) >= len(ports):
                    break
                await asyncio.sleep(0.2)
            discovery = time.perf_counter() - t0
            offs = [OffboardAsync(s) for s in systems]
            sp = PositionNedYaw(0.0, 0.0, -5.0, 0.0)
            stop = asyncio.Event()

            sent: list[list[float]] = [[] for _ in offs]

            async def one(k: int, o: Any) -> None:
                await o.set_position_ned(sp)
                sent[k].append(time.monotonic())

            async def stream() -> None:
                t_next = time.monotonic()
                while not stop.is_set():
                    await asyncio.gather(*(one(k, o) for k, o in enumerate(offs)))
                    t_next += PERIOD_S
                    await asyncio.sleep(max(0.0, t_next - time.monotonic()))

            task = asyncio.create_task(stream())
            await asyncio.sleep(2.0)
            w0, c0 = time.monotonic(), time.process_time()
            await asyncio.sleep(seconds)
            w1, c1 = time.monotonic(), time.process_time()
            rss = _rss_mb()
            stop.set()
            await task
        return {"backend": "mavsdk", "connected": len(systems), "discovery_s": discovery, "window": [w0, w1],
                "cpu_s": c1 - c0, "rss_base_mb": base, "rss_mb": rss, "sent": sent}

    out_q.put(asyncio.run(main()))


# -- analysis ------------------------------------------------------------------------------------
def analyse(res: dict[str, Any], arrivals: list[list[float]], n: int, wire: list[list[float]] | None = None) -> dict[str, Any]:
    w0, w1 = res["window"]
    wall = w1 - w0
    d = deadlines(arrivals, (w0, w1), PERIOD_S)
    gaps = d.pop("gaps")
    # on the wire: when the simulator's kernel received each set-point (the simulator's own
    # lateness in reading it, at 250 vehicles a busy core's, left out)
    dw = deadlines(wire, (w0, w1), PERIOD_S) if wire and any(wire) else None
    cpu_frac = res["cpu_s"] / wall
    out = {
        "backend": res["backend"], "vehicles": n, "connected": res["connected"], "discovery_s": round(res["discovery_s"], 2),
        "window_s": round(wall, 2), "cpu_core_fraction": round(cpu_frac, 3),
        "cpu_us_per_vehicle_s": round(res["cpu_s"] / wall / n * 1e6, 1),
        "rss_mb": round(res["rss_mb"], 1), "rss_per_vehicle_kb": round((res["rss_mb"] - res["rss_base_mb"]) * 1024 / n, 1),
        **{k: d[k] for k in ("setpoints_per_vehicle_s", "gap_p50_ms", "gap_p99_ms", "gap_max_ms", "deadlines_met_pct")},
        "vehicles_per_core_at_10hz": int(n / cpu_frac) if cpu_frac > 0 else None,
    }
    if dw is not None:
        out.update({f"wire_{k}": dw[k] for k in ("gap_p99_ms", "gap_max_ms", "deadlines_met_pct")})
    if res["backend"] == "mbc":  # a single 10 Hz stream (MAVSDK adds its own 20 Hz re-sends)
        out["jitter_p99_ms"] = round(float(np.percentile(np.abs(gaps - PERIOD_S), 99)) * 1e3, 2)
    # sender side: when the API call returned (mbc: the datagram was handed to the kernel)
    sg = [np.diff([x for x in a if w0 <= x <= w1]) for a in res.get("sent", [])]
    sg = np.concatenate([g for g in sg if len(g)]) if any(len(g) for g in sg) else np.array([np.nan])
    out["sender_gap_p99_ms"] = round(float(np.percentile(sg, 99)) * 1e3, 2)
    out["sender_gap_max_ms"] = round(float(np.max(sg)) * 1e3, 2)
    out["sender_jitter_p99_ms"] = round(float(np.percentile(np.abs(sg - PERIOD_S), 99)) * 1e3, 2)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vehicles", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--backends", default="mbc,mbc-mavsdk,mavsdk")
    ap.add_argument("--name", default="streaming", help="results file name (bench/results/NAME.json)")
    args = ap.parse_args()
    ctx = mp.get_context("spawn")
    rows = []
    for backend in args.backends.split(","):
        # a fresh simulator per ground station: the simulator keeps answering every address that
        # ever talked to it, so a shared one would load each later run with the earlier ones' peers
        ports_q, cmd_q, out_q = ctx.Queue(), ctx.Queue(), ctx.Queue()
        sim = ctx.Process(target=sim_process, args=(args.vehicles, ports_q, cmd_q, out_q), daemon=True)
        sim.start()
        ports = ports_q.get(timeout=60)
        q = ctx.Queue()
        target, extra = {"mbc": (gcs_mbc, ()), "mbc-nochecks": (gcs_mbc, ("mavlink", False)),
                         "mbc-mavsdk": (gcs_mbc, ("mavsdk",)), "mavsdk": (gcs_mavsdk, ())}[backend]
        p = ctx.Process(target=target, args=(ports, args.seconds, q, *extra), daemon=True)
        p.start()
        res = q.get(timeout=args.seconds + 180)
        p.join(30)
        cmd_q.put("stop")
        sim_out = out_q.get(timeout=120)
        sim.join(30)
        rows.append(analyse(res, sim_out["arrivals"], args.vehicles, sim_out.get("wire")))
        print(f"{backend}: {rows[-1]}", flush=True)
    print(write(args.name, {"period_s": PERIOD_S, "vehicle_streams_hz": STREAMS_HZ, "runs": rows}))


if __name__ == "__main__":
    main()
