"""What the browser view shows, as plain data (no sockets, no clock).

- :func:`parse_web_address`: ``--web [HOST:]PORT`` into a host and a port, with a clear error.
- :func:`scene`: the static part of the page (domain, geofence, obstacles, density boxes, the
  altitude target, the ids), sent once.
- :func:`live_snapshot`: a flight's status (``Flight.status``) with J_opt and the J series added:
  what the WebSocket pushes and ``window.mbcState`` holds.
- :func:`timeline`: a recorded flight (:class:`~mbc_gcs.replay.FlightLog`) as frames for the
  replay player, in the same shape as the live snapshots.
- :func:`clean`: non-finite floats to ``None`` (JSON has no NaN), recursively; :func:`to_json`
  encodes with it only when there is a non-finite float (a snapshot at 100 vehicles is 1,500
  numbers, 10 times a second, in the flight's event loop).
"""

from __future__ import annotations

import ipaddress
import json
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from ..mission import Mission

if TYPE_CHECKING:
    from ..replay import FlightLog

__all__ = ("DEFAULT_HOST", "DEFAULT_PORT", "SERIES_MAX", "clean", "is_loopback", "live_snapshot", "parse_web_address", "scene",
           "timeline", "to_json")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
SERIES_MAX = 2000
"""At most this many points of the J series per snapshot (a longer run is strided, its last point kept)."""


def parse_web_address(text: str | None) -> tuple[str, int]:
    """``None`` or ``""`` -> the default; ``PORT``; ``HOST:PORT``; ``[IPv6]:PORT``; ``HOST:`` (default port).

    Raises:
        ValueError: with a sentence saying what is wrong.
    """
    if not text:
        return DEFAULT_HOST, DEFAULT_PORT
    host, port_text = DEFAULT_HOST, text
    if text.startswith("["):
        end = text.find("]")
        if end < 0 or (end + 1 < len(text) and text[end + 1] != ":"):
            raise ValueError(f"--web {text!r}: an IPv6 address is written [ADDRESS]:PORT")
        host, port_text = text[1:end], text[end + 2:]
    elif ":" in text:
        host, _, port_text = text.rpartition(":")
    elif not text.isdigit():
        host, port_text = text, ""
    if not host:
        raise ValueError(f"--web {text!r}: no host before the ':'")
    if not port_text:
        return host, DEFAULT_PORT
    if not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise ValueError(f"--web {text!r}: the port must be a number from 0 to 65535 (0: any free port)")
    return host, int(port_text)


def is_loopback(host: str) -> bool:
    """Whether ``host`` only listens on this machine (127.0.0.0/8, ::1, localhost)."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def clean(obj: Any) -> Any:
    """A copy of ``obj`` (dicts, lists, tuples, numpy arrays and scalars) with every non-finite
    float replaced by ``None`` and numpy values turned into Python ones."""
    if isinstance(obj, dict):
        return {str(k): clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return clean(obj.tolist())
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    return obj


def _plain(obj: Any) -> Any:
    """JSON for what ``json`` cannot encode by itself (numpy values)."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON")


def to_json(obj: Any) -> str:
    """Compact JSON of ``obj`` with every non-finite float as ``null`` (numpy values allowed)."""
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_plain)
    except ValueError:  # a NaN or an infinity somewhere (rare): the slow, recursive way
        return json.dumps(clean(obj), separators=(",", ":"), allow_nan=False)


def _box(b: Any, **extra: Any) -> dict[str, Any]:
    return {"min": [float(v) for v in b.min], "max": [float(v) for v in b.max], **extra}


def scene(m: Mission, *, kind: str, control: bool = False, iterations: int | None = None) -> dict[str, Any]:
    """The page's static part for mission ``m``; ``kind`` is ``live`` or ``replay``."""
    fence = m.safety.geofence or m.domain
    return {
        "kind": kind,
        "mission": m.display_name,
        "ids": [a.id for a in m.agent_list()],
        "dimension": m.controller.dimension,
        "variant": m.controller.variant,
        "mode": m.controller.mode,
        "domain": _box(m.domain),
        "geofence": _box(fence),
        "obstacles": [_box(o, name=o.name) for o in m.obstacles],
        "density": [_box(b, weight=b.weight, name=b.name) for b in m.density.boxes],
        "altitude": {"policy": m.altitude.policy, "target_m": m.altitude.target_m},
        "iterations": iterations or m.controller.iterations,
        "period_s": m.timing.iteration_period_s,
        "control": bool(control),
    }


def _series(js: list[float]) -> tuple[list[float], int]:
    """The J series, strided to at most :data:`SERIES_MAX` points (the last one kept); returns the
    points and the stride (iteration of point k: k * stride, the last: len(js) - 1)."""
    if len(js) <= SERIES_MAX:
        return list(js), 1
    step = math.ceil(len(js) / SERIES_MAX)
    pts = list(js[::step])
    if (len(js) - 1) % step:
        pts.append(js[-1])
    return pts, step


def live_snapshot(status: dict[str, Any], j_opt: float | None, js: list[float]) -> dict[str, Any]:
    """A live snapshot: the dashboard's status with J_opt and the J series (J per iteration, m^2);
    encode it with :func:`to_json` (it may hold NaN and numpy values)."""
    pts, step = _series(js)
    return {**status, "kind": "live", "j_opt": j_opt, "j_series": pts, "j_series_stride": step}


def _state_changes(events: list[dict[str, Any]], ids: list[int]) -> dict[str, list[list[Any]]]:
    """Per vehicle, ``[t, state]`` at every change (the flight's ``state`` events)."""
    out: dict[str, list[list[Any]]] = {str(a): [] for a in ids}
    for e in events:
        if e.get("event") == "state" and str(e.get("vehicle")) in out:
            try:
                out[str(e["vehicle"])].append([float(e["t"]), str(e["new"])])
            except (KeyError, TypeError, ValueError):
                continue
    return out


def timeline(log: FlightLog) -> dict[str, Any]:
    """A recorded flight for the replay player: one frame per iteration (mission time ``t``, the
    measured and commanded positions, J, the active ids) and the final positions; each vehicle's
    state changes, J_opt and the rejected-packet counts from summary.json where it is there."""
    ids = log.ids
    frames = [{"iteration": int(r["iteration"]), "t": float(r["t"]), "measured_enu": r["measured_enu"],
               "commanded_enu": r["commanded_enu"], "j": float(r["j"]) + float(r.get("j_alt") or 0.0),
               "active": list(r["active"])} for r in log.records]
    summary = log.summary or {}
    rejected: dict[str, int] = {}
    for key, counts in (summary.get("rejected") or {}).items():
        if isinstance(counts, dict):
            rejected[str(key)] = int(sum(v for why, v in counts.items() if isinstance(v, int | float) and why != "before_heartbeat"))
    final = None
    if log.final is not None:
        final = {"t": float(log.final["t"]), "measured_enu": log.final["measured_enu"], "active": list(log.final["active"])}
    out: dict[str, Any] = clean({
        "kind": "replay", "mission": log.mission.display_name if log.mission is not None else log.path.name,
        "ids": ids, "frames": frames, "final": final, "j_opt": summary.get("j_opt"),
        "states": _state_changes(list(summary.get("events") or []), ids), "rejected": rejected,
        "mode": (log.start or {}).get("mode", "central"), "total": (log.start or {}).get("iterations", len(frames)),
        "end": log.end_text(),
    })
    return out
