"""``python -m sim`` (and ``mbc-gcs sim``): run simulated vehicles standalone.

Any ground station can fly them: the command prints where each vehicle listens. Homes come from
a mission file (its origin and agents' starts; only those fields are read, so the simulator does
not depend on the ground station) or from a grid 5 m apart.

With ``--mission`` the default layout serves every agent where its URL points, so ``mbc-gcs fly``
of the same file connects unchanged: a sending URL (``udp://127.0.0.1:14540``) is listened on,
a listening URL (``udpin://0.0.0.0:14540``) is sent to, ``tcp://`` is served, and ``serial://``
agents are served on ``--serial DEVICE`` (the simulator's end of the line). Every vehicle also
has a second, ground-station port sending to 127.0.0.1:14550 as PX4 SITL's, so
QGroundControl and ``mbc-gcs land-all`` reach the vehicles beside a flying ground station.
"""

from __future__ import annotations

import argparse
import asyncio
import errno
import math
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .autopilots import PERSONALITIES, VehicleConfig
from .fleet import FleetConfig, enu_home
from .quad import Wind
from .server import GCS_PORT, Faults, FleetServer, endpoint_for_url

__all__ = ("build_parser", "homes_from_mission", "main")

DEFAULT_ORIGIN = (47.397742, 8.545594, 488.0)


def build_parser(prog: str = "python -m sim") -> argparse.ArgumentParser:
    """The simulator's arguments (shared with ``mbc-gcs sim``)."""
    p = argparse.ArgumentParser(prog=prog, description="Run simulated quadrotors that speak MAVLink on 127.0.0.1.")
    p.add_argument("--count", type=int, help="number of vehicles (default: the mission's agents, or 1)")
    p.add_argument("--mission", metavar="FILE", help="take homes, ids and autopilots from a mission file")
    p.add_argument("--speedup", type=float, default=1.0, help="simulation speed-up over real time (default 1)")
    p.add_argument("--autopilot", choices=sorted(PERSONALITIES), help="personality (default: the mission's, or px4)")
    p.add_argument("--layout", choices=["auto", "mission", "px4", "ardupilot", "udp-server"], default="auto",
                   help="ports: mission = where each agent's URL points (the default with --mission); "
                        "px4 = UDP 14580+i sending to 14540+i; ardupilot = TCP 5760+10i; "
                        "udp-server = UDP base+i answering whoever sends (default without --mission: by autopilot)")
    p.add_argument("--serial", metavar="DEVICE[:BAUD]",
                   help="serve every serial:// agent of the mission on this device (the simulator's end of the line)")
    p.add_argument("--gcs-port", type=int, metavar="PORT",
                   help="second link per vehicle sending to 127.0.0.1:PORT, as PX4 SITL's GCS link (default 14550 with "
                        "--layout mission or px4; 0: none)")
    p.add_argument("--ekf-delay", type=float, metavar="S",
                   help="seconds from boot to a position estimate (default: 1 PX4, 8 ArduPilot; real ArduCopter SITL "
                        "takes about 42)")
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
    return [h[:5] for h in agents_from_mission(path)]


def agents_from_mission(path: str) -> list[tuple[int, str, float, float, float, str | None]]:
    """(sysid, autopilot, lat, lon, alt AMSL, url) per agent of a mission file; the URL as the
    ground station forms it (``url_template`` with ``{port}`` = base_port + index, ``{id}``)."""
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
            out.append((int(a["id"]), str(a.get("autopilot", "px4")), lat, lon, alt, a.get("url")))
    else:
        count = int(agents["count"])
        lay = agents["layout"]
        cols = max(1, math.ceil(math.sqrt(count)))
        rows = max(1, math.ceil(count / cols))

        def spaced(r: list[float], k: int) -> list[float]:
            return [0.5 * (r[0] + r[1])] if k == 1 else [r[0] + (r[1] - r[0]) * j / (k - 1) for j in range(k)]

        xs, ys = spaced(lay["x"], cols), spaced(lay["y"], rows)
        template = str(agents.get("url_template", "udp://127.0.0.1:{port}"))
        base = int(agents.get("base_port", 14540))
        for j in range(count):
            lat, lon, alt = enu_home(lat0, lon0, alt0, xs[j % cols], ys[j // cols], float(lay.get("z", 0.0)))
            try:
                url = template.format(port=base + j, id=j + 1, index=j)
            except (KeyError, IndexError, ValueError):
                raise SystemExit(f"error: {path}: agents.url_template {template!r}: use {{port}}, {{id}} or {{index}}") from None
            out.append((j + 1, str(agents.get("autopilot", "px4")), lat, lon, alt, url))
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
    homes: list[tuple[int, str, float, float, float, str | None]]
    if args.mission:
        try:
            homes = agents_from_mission(args.mission)
        except (KeyError, TypeError, ValueError) as e:
            raise SystemExit(f"error: {args.mission}: cannot read the agents ({e}); check it with `mbc-gcs validate`") from None
        if args.count:
            homes = homes[: args.count]
    else:
        n = args.count or 1
        homes = []
        for i in range(n):
            lat, lon, alt = enu_home(*DEFAULT_ORIGIN, 5.0 * (i % 10), 5.0 * (i // 10), 0.0)
            homes.append((i + 1, args.autopilot or "px4", lat, lon, alt, None))
    if not homes:
        raise SystemExit("error: no vehicles to simulate")
    if not args.speedup > 0:
        raise SystemExit("error: --speedup must be positive")
    vehicles = [
        VehicleConfig(sysid=sid, autopilot=args.autopilot or ap, home_lat_deg=lat, home_lon_deg=lon, home_alt_m=alt,
                      position_noise_m=args.noise, seed=sid, ekf_delay_s=args.ekf_delay)
        for sid, ap, lat, lon, alt, _ in homes
    ]
    wind = Wind(mean_ned=tuple(args.wind) if args.wind else (0.0, 0.0, 0.0), gust_m_s=args.gusts)
    layout = args.layout
    if layout == "auto":
        layout = "mission" if args.mission else PERSONALITIES[vehicles[0].autopilot].sitl_layout
    endpoints = None
    if layout == "mission":
        if not args.mission:
            raise SystemExit("error: --layout mission needs --mission FILE")
        missing = [sid for sid, *_, url in homes if not url]
        if missing:
            raise SystemExit(f"error: agents {missing} have no url in {args.mission}")
        try:
            endpoints = [[endpoint_for_url(str(url), args.serial)] for *_, url in homes]
        except ValueError as e:
            raise SystemExit(f"error: {e}") from None
        layout = "endpoints"
    gcs_port: int | None | str = "default"
    if args.gcs_port is not None:
        gcs_port = args.gcs_port or None
    elif layout == "endpoints":
        gcs_port = GCS_PORT
    key = read_key(args.signing_key) if args.signing_key else None
    faults = {i: Faults(packet_loss=args.packet_loss) for i in range(len(vehicles))} if args.packet_loss else None
    try:
        cfg = FleetConfig(vehicles, wind=wind)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    return FleetServer(cfg, layout=layout, speedup=args.speedup, base_port=args.base_port, signing_key=key, faults=faults,
                       endpoints=endpoints, gcs_port=gcs_port)


async def run(args: argparse.Namespace) -> int:
    srv = make_server(args)
    try:
        await srv.start()
    except OSError as e:
        hint = ""
        if e.errno == errno.EADDRINUSE:
            hint = (" (another program holds it: a running simulator, a flight listening there, QGroundControl on "
                    "14550. Stop it, or pick other ports: --base-port, --gcs-port 0)")
        print(f"error: cannot open the simulator's endpoints: {e.strerror or e}{hint}", file=sys.stderr)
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
            except TimeoutError:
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
