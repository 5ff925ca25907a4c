"""Benchmark: what the browser view costs a flight. `mbc-gcs fly` at 100 vehicles, without
``--web`` and with ``--web`` and two open pages (headless Chromium), side by side in one run.

Each case is a whole flight as a user runs it against vehicles in another process: ``python -m
sim --mission M`` (PX4 personalities at real time, UDP), then ``mbc-gcs fly M --no-tui`` (real
time: preflight, take-off, the MBC iterations, landing). Figures over the MBC iterations (from
the first progress line to the last):

* CPU of the ground-station process (all threads) as a fraction of one core, from /proc;
* the set-point deadlines, from flight.tlog (every set-point the ground station sent, stamped
  when it was handed to the kernel): a deadline is missed for every 100 ms a vehicle goes
  without a new set-point beyond a 50 ms grace (as in bench/streaming.py), with the gaps' p99
  and max;
* the controller's per-iteration compute (summary.json) and J/J_opt;
* three cases: no view; ``--web`` with two WebSocket clients that only read (the server's own
  cost); ``--web`` with two Chromium pages (the server and the browsers on the same cores);
  and a fourth with the browser at a lower CPU priority (``nice``, as an operator can run it);
* with a view: the snapshots the view built and their mean cost (summary.json ``web``), and per
  page the snapshots received and drawn per second and the mean draw time (``window.mbcCounts``).

    python bench/web.py [--vehicles 100] [--iterations 60] [--pages 2] [--browser-nice 10] [--chromium /usr/bin/chromium]

Writes bench/results/web.json.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import deadlines, write  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PERIOD_S = 0.1
TICK_S = os.sysconf("SC_CLK_TCK")
COUNTS_JS = "JSON.parse(JSON.stringify({...window.mbcCounts, t: performance.now()}))"  # a page's counts, now


def free_udp_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def mission(n: int, iterations: int, ports: list[int]) -> dict[str, Any]:
    side = int(np.ceil(np.sqrt(n)))
    size = 10.0 * side
    agents = [{"id": i + 1, "start": [5.0 + 10.0 * (i % side), 5.0 + 10.0 * (i // side), 0.0], "url": f"udpout://127.0.0.1:{p}"}
              for i, p in enumerate(ports)]
    return {"fileversion": 1, "name": f"web-bench-{n}", "domain": {"min": [0, 0, 0], "max": [size, size, 40]},
            "agents": agents, "controller": {"iterations": iterations, "grid_m": 4.0, "seed": 1},
            "altitude": {"target_m": 20.0}, "safety": {"min_separation_m": 4.0}}


class Run:
    """A process whose stderr lines are kept with their wall time, and its CPU sampled."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        self.p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd)
        self.lines: list[tuple[float, str]] = []
        self.cpu: list[tuple[float, float]] = []
        threading.Thread(target=self._read, daemon=True).start()
        threading.Thread(target=self._sample, daemon=True).start()

    def _read(self) -> None:
        assert self.p.stderr is not None
        for line in self.p.stderr:
            self.lines.append((time.time(), line.rstrip()))

    def _sample(self) -> None:
        stat = Path(f"/proc/{self.p.pid}/stat")
        while self.p.poll() is None:
            try:
                f = stat.read_text().rsplit(")", 1)[1].split()
                self.cpu.append((time.time(), (int(f[11]) + int(f[12])) / TICK_S))
            except (OSError, IndexError, ValueError):
                pass
            time.sleep(0.25)

    def cpu_at(self, t: float) -> float:
        ts = np.array([a for a, _ in self.cpu])
        cs = np.array([b for _, b in self.cpu])
        return float(np.interp(t, ts, cs))

    def wait_line(self, pattern: str, timeout_s: float) -> re.Match[str] | None:
        end = time.time() + timeout_s
        k = 0
        while time.time() < end:
            while k < len(self.lines):
                if m := re.search(pattern, self.lines[k][1]):
                    return m
                k += 1
            if self.p.poll() is not None and k >= len(self.lines):
                return None
            time.sleep(0.05)
        return None


def sent_deadlines(tlog: Path, window: tuple[float, float], ids: list[int]) -> dict[str, Any]:
    """Set-point deadlines from what the ground station sent (flight.tlog)."""
    from pymavlink.dialects.v20 import ardupilotmega as apm

    from mbc_gcs.flight.options import GCS_SYSID
    from mbc_gcs.replay import iter_tlog

    mav = apm.MAVLink(None)
    mav.robust_parsing = True
    sends: dict[int, list[float]] = {a: [] for a in ids}
    for t, sysid, msgid, raw in iter_tlog(tlog.read_bytes()):
        if sysid == GCS_SYSID and msgid == 84 and window[0] <= t <= window[1]:
            msg = mav.decode(bytearray(raw))
            sends.setdefault(msg.target_system, []).append(t)
    out = deadlines([sends.get(a, []) for a in ids], window, PERIOD_S)
    del out["gaps"]
    return out


def open_pages(url: str, n: int, chromium: str, nice: int = 0) -> tuple[Any, Any, list[Any]]:
    from playwright.sync_api import sync_playwright

    if nice:  # the browser (all its processes) at a lower CPU priority than the flight
        wrapper = Path(tempfile.mkdtemp()) / "chromium-nice"
        wrapper.write_text(f'#!/bin/sh\nexec nice -n {nice} "{chromium}" "$@"\n')
        wrapper.chmod(0o755)
        chromium = str(wrapper)
    pw = sync_playwright().start()
    browser = pw.chromium.launch(executable_path=chromium)  # headless, as a user would run it (WebGL falls back to software)
    pages = []
    for _ in range(n):
        pg = browser.new_page(viewport={"width": 1400, "height": 820})
        pg.goto(url)
        pages.append(pg)
    return pw, browser, pages


def read_socket(url: str, counts: list[int]) -> None:
    """A client that only reads the snapshots (the server's cost without a browser's)."""
    from websockets.sync.client import connect

    ws_url = url.replace("http://", "ws://").split("?")[0].rstrip("/") + "/ws"
    try:
        with connect(ws_url, max_size=None) as ws:
            while True:
                ws.recv()
                counts[0] += 1
    except Exception:  # noqa: BLE001 - the flight ended and closed it
        pass


def one(n: int, iterations: int, pages: int, chromium: str | None, readers: int = 0, nice: int = 0) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        ports = free_udp_ports(n)
        mpath = Path(tmp) / "m.yaml"
        mpath.write_text(yaml.safe_dump(mission(n, iterations, ports)))
        sim = subprocess.Popen([sys.executable, "-m", "sim", "--mission", str(mpath), "--gcs-port", "0"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
        pw = browser = None
        page_list: list[Any] = []
        try:
            time.sleep(3.0)
            args = [sys.executable, "-m", "mbc_gcs", "fly", str(mpath), "--no-tui", "--logs", str(Path(tmp) / "logs"),
                    "--preflight-timeout", "60"]
            if pages or readers:
                args += ["--web", "127.0.0.1:0"]
            run = Run(args, ROOT)
            read_counts = [[0] for _ in range(readers)]
            url = ""
            if pages or readers:
                m = run.wait_line(r"web view: (http://\S+)", 60)
                assert m is not None, "no web view URL"
                url = m.group(1)
                for c in read_counts:
                    threading.Thread(target=read_socket, args=(url, c), daemon=True).start()
            if pages:
                assert chromium is not None
                pw, browser, page_list = open_pages(url, pages, chromium, nice)
            first = run.wait_line(r"^iteration \d+/", 600)
            assert first is not None, "\n".join(x for _, x in run.lines[-20:])
            samples: list[tuple[float, list[dict[str, Any]]]] = []  # (wall time, each page's counts)
            end = time.time() + 900
            while run.p.poll() is None and time.time() < end:
                if page_list:
                    samples.append((time.time(), [pg.evaluate(COUNTS_JS) for pg in page_list]))
                time.sleep(1.0)
            rc = run.p.wait(30)
        finally:
            if browser is not None:
                browser.close()
            if pw is not None:
                pw.stop()
            sim.terminate()
            sim.wait(20)
        prog = [(t, line) for t, line in run.lines if re.match(r"^iteration \d+/", line)]
        w0, w1 = prog[0][0], prog[-1][0]
        logdir = next((Path(tmp) / "logs").iterdir())
        summary = json.loads((logdir / "summary.json").read_text())
        out: dict[str, Any] = {
            "pages": pages, "readers": readers, "browser_nice": nice, "vehicles": n, "exit_code": rc,
            "iterations": summary["iterations"], "window_s": round(w1 - w0, 2),
            "cpu_core_fraction": round((run.cpu_at(w1) - run.cpu_at(w0)) / (w1 - w0), 3),
            "j_ratio": summary.get("j_ratio"),
            "landed_all": summary.get("landed_all"),
            **sent_deadlines(logdir / "flight.tlog", (w0, w1), [a["id"] for a in mission(n, iterations, ports)["agents"]]),
        }
        if readers:
            out["web"] = summary.get("web")
            out["readers_received"] = [c[0] for c in read_counts]
        if pages:
            inside = [c for t, c in samples if w0 <= t <= w1]  # the page counts over the iterations only
            c0, c1 = inside[0], inside[-1]
            out["web"] = summary.get("web")
            out["pages_seen"] = [{"received_per_s": round((b["received"] - a["received"]) / ((b["t"] - a["t"]) / 1e3), 2),
                                  "drawn_per_s": round((b["drawn"] - a["drawn"]) / ((b["t"] - a["t"]) / 1e3), 2),
                                  "draw_ms_mean": round((b["drawMs"] - a["drawMs"]) / max(1, b["drawn"] - a["drawn"]), 1),
                                  "part_ms_mean": {k: round((b["partMs"][k] - a["partMs"][k]) / max(1, b["partN"][k] - a["partN"][k]), 1)
                                                   for k in b["partMs"]}}
                                 for a, b in zip(c0, c1)]
        return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, default=100)
    ap.add_argument("--iterations", type=int, default=60)
    ap.add_argument("--pages", type=int, default=2)
    ap.add_argument("--chromium", default=shutil.which("chromium"))
    ap.add_argument("--browser-nice", type=int, default=10, help="a fourth case: the pages with the browser at this nice value (0: none)")
    ap.add_argument("--name", default="web")
    args = ap.parse_args()
    if args.pages and not args.chromium:
        sys.exit("no Chromium: apt-get install chromium, or --chromium PATH")
    cases = [one(args.vehicles, args.iterations, 0, None)]
    print(json.dumps(cases[-1]), flush=True)
    if args.pages:
        cases.append(one(args.vehicles, args.iterations, 0, None, readers=args.pages))
        print(json.dumps(cases[-1]), flush=True)
        cases.append(one(args.vehicles, args.iterations, args.pages, args.chromium))
        print(json.dumps(cases[-1]), flush=True)
        if args.browser_nice:
            cases.append(one(args.vehicles, args.iterations, args.pages, args.chromium, nice=args.browser_nice))
            print(json.dumps(cases[-1]), flush=True)
    base = cases[0]["cpu_core_fraction"]
    path = write(args.name, {"vehicles": args.vehicles, "iterations": args.iterations, "cases": cases,
                             "cpu_ratio_to_no_view": [round(c["cpu_core_fraction"] / base, 3) if base else None for c in cases]})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
