"""``python -m sim`` (and ``mbc-gcs sim``): run simulated vehicles standalone.

Any ground station can fly them: the command prints where each vehicle listens. Homes come from
a mission file (its origin and agents' starts; only those fields are read, so the simulator does
not depend on the ground station) or from a grid 5 m apart.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import signal
import sys
from pathlib import Path
from typing import Any, Sequence

from .autopilot import VehicleConfig
from .fleet import FleetConfig, enu_home
from .quad import Wind
from .server import Faults, FleetServer

__all__ = ("build_parser", "homes_from_mission", "main")

DEFAULT_ORIGIN = (47.397742, 8.545594, 488.0)


def build_parser(prog: str = "python -m sim") -> argparse.ArgumentParser:
    """The simulator's arguments (shared with ``mbc-gcs sim``)."""
    p = argparse.ArgumentParser(prog=prog, description="Run simulated quadrotors that speak MAVLink on 127.0.0.1.")
    p.add_argument("--count", type=int, help="number of vehicles (default: the mission's agents, or 1)")
    p.add_argument("--mission", metavar="FILE", help="take homes, ids and autopilots from a mission file")
    p.add_argument("--speedup", type=float, default=1.0, help="simulation speed-up over real time (default 1)")
    p.add_argument("--autopilot", choices=["px4", "ardupilot"], help="personality (default: the mission's, or px4)")
    p.add_argument("--layout", choices=["auto", "px4", "ardupilot", "udp-server"], default="auto",
                   help="ports: px4 = UDP 14580+i sending to 14540+i; ardupilot = TCP 5760+10i; "
                        "udp-server = UDP base+i answering whoever sends (default: by autopilot)")
    p.add_argument("--base-port", type=int, help="first port of the layout (0: any free port)")
    p.add_argument("--signing-key", metavar="FILE", help="32-byte MAVLink 2 signing key (raw, or 64 hex digits)")
    p.add_argument("--wind", type=float, nargs=3, metavar=("N", "E", "D"), help="mean wind [m/s, NED]")
    p.add_argument("--gusts", type=float, default=0.0, help="gust standard deviation [m/s]")
    p.add_argument("--noise", type=float, default=0.0, help="position noise standard deviation [m]")
    p.add_argument("--packet-loss", type=float, default=0.0, help="probability of losing each packet, both ways")
    p.add_argument("--duration", type=float, help="stop after this many simulated seconds")
    return p


def _load_yaml(path: str) -> Any:
    import yaml

    try:
        return yaml.safe_load(Path(path).read_text())
    except OSError as e:
        raise SystemExit(f"error: cannot read {path}: {e.strerror or e}") from None
    except yaml.YAMLError as e:
        raise SystemExit(f"error: {path}: not valid YAML: {e}") from None


def homes_from_mission(path: str) -> list[tuple[int, str, float, float, float]]:
    """(sysid, autopilot, lat, lon, alt AMSL) per agent of a mission file (ENU starts from its
    origin). Only ``origin`` and ``agents`` are read."""
    raw = _load_yaml(path)
    if not isinstance(raw, dict) or "agents" not in raw:
        raise SystemExit(f"error: {path}: no agents in the mission")
    o = raw.get("origin") or {}
    lat0 = float(o.get("lat_deg", DEFAULT_ORIGIN[0]))
    lon0 = float(o.get("lon_deg", DEFAULT_ORIGIN[1]))
    alt0 = float(o.get("alt_m", DEFAULT_ORIGIN[2]))
    agents = raw["agents"]
    out = []
    if isinstance(agents, list):
        for a in agents:
            e, n, u = (float(v) for v in a["start"])
            lat, lon, alt = enu_home(lat0, lon0, alt0, e, n, u)
            out.append((int(a["id"]), str(a.get("autopilot", "px4")), lat, lon, alt))
    else:
        count = int(agents["count"])
        lay = agents["layout"]
        cols = max(1, math.ceil(math.sqrt(count)))
        rows = max(1, math.ceil(count / cols))

        def spaced(r: list[float], k: int) -> list[float]:
            return [0.5 * (r[0] + r[1])] if k == 1 else [r[0] + (r[1] - r[0]) * j / (k - 1) for j in range(k)]

        xs, ys = spaced(lay["x"], cols), spaced(lay["y"], rows)
        for j in range(count):
            lat, lon, alt = enu_home(lat0, lon0, alt0, xs[j % cols], ys[j // cols], float(lay.get("z", 0.0)))
            out.append((j + 1, str(agents.get("autopilot", "px4")), lat, lon, alt))
    return out


def read_key(path: str) -> bytes:
    """A 32-byte signing key from a file: raw bytes or 64 hex digits."""
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise SystemExit(f"error: cannot read the signing key {path}: {e.strerror or e}") from None
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode())
        except ValueError:
            pass
    if len(data) == 32:
        return data
    raise SystemExit(f"error: {path}: a signing key is 32 bytes (or 64 hex digits), got {len(data)} bytes")


def make_server(args: argparse.Namespace) -> FleetServer:
    """The fleet server the arguments describe."""
    if args.mission:
        homes = homes_from_mission(args.mission)
        if args.count:
            homes = homes[: args.count]
    else:
        n = args.count or 1
        homes = []
        for i in range(n):
            lat, lon, alt = enu_home(*DEFAULT_ORIGIN, 5.0 * (i % 10), 5.0 * (i // 10), 0.0)
            homes.append((i + 1, args.autopilot or "px4", lat, lon, alt))
    if not homes:
        raise SystemExit("error: no vehicles to simulate")
    if not args.speedup > 0:
        raise SystemExit("error: --speedup must be positive")
    vehicles = [
        VehicleConfig(sysid=sid, autopilot=args.autopilot or ap, home_lat_deg=lat, home_lon_deg=lon, home_alt_m=alt,
                      position_noise_m=args.noise, seed=sid)
        for sid, ap, lat, lon, alt in homes
    ]
    wind = Wind(mean_ned=tuple(args.wind) if args.wind else (0.0, 0.0, 0.0), gust_m_s=args.gusts)
    layout = args.layout
    if layout == "auto":
        layout = "ardupilot" if vehicles[0].autopilot == "ardupilot" else "px4"
    key = read_key(args.signing_key) if args.signing_key else None
    faults = {i: Faults(packet_loss=args.packet_loss) for i in range(len(vehicles))} if args.packet_loss else None
    try:
        cfg = FleetConfig(vehicles, wind=wind)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    return FleetServer(cfg, layout=layout, speedup=args.speedup, base_port=args.base_port, signing_key=key, faults=faults)


async def run(args: argparse.Namespace) -> int:
    srv = make_server(args)
    try:
        await srv.start()
    except OSError as e:
        print(f"error: cannot bind the simulator's ports: {e.strerror or e}", file=sys.stderr)
        return 1
    print(f"simulating {len(srv.cfg.vehicles)} vehicle(s) at {args.speedup:g}x", flush=True)
    print(srv.ports_text(), flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError):
            pass
    try:
        if args.duration:
            try:
                await asyncio.wait_for(stop.wait(), srv.clock.wall(args.duration))
            except asyncio.TimeoutError:
                pass
        else:
            await stop.wait()
    finally:
        await srv.stop()
    print("simulator stopped", flush=True)
    return 0


def main(argv: Sequence[str] | None = None, prog: str = "python -m sim") -> int:
    """Run the simulator; returns the exit code."""
    args = build_parser(prog).parse_args(argv)
    try:
        return asyncio.run(run(args))
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # output piped into a command that stopped reading
        return 0
