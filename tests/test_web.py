"""The browser view (`fly --web`, `replay --web`): its plain data, its server over real sockets
(uvicorn on 127.0.0.1, real HTTP and WebSocket clients), and the page in a real headless browser
(Playwright driving Debian's Chromium; those tests skip when no Chromium is installed)."""

from __future__ import annotations

import asyncio
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import websockets
import yaml
from conftest import MISSIONS, ROOT, LineProc

from mbc_gcs.web import SnapshotHub, WebError, WebView, parse_web_address
from mbc_gcs.web.scene import SERIES_MAX, clean, is_loopback, live_snapshot, scene, timeline, to_json
from mbc_gcs.web.server import plotly_js

CHROMIUM = os.environ.get("MBC_GCS_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")


# -- plain data --------------------------------------------------------------------------------
@pytest.mark.parametrize(("text", "want"), [
    (None, ("127.0.0.1", 8765)), ("", ("127.0.0.1", 8765)), ("9000", ("127.0.0.1", 9000)), ("0", ("127.0.0.1", 0)),
    ("0.0.0.0:80", ("0.0.0.0", 80)), ("localhost", ("localhost", 8765)), ("[::1]:9000", ("::1", 9000)), ("myhost:", ("myhost", 8765)),
])
def test_web_addresses_parse(text: str | None, want: tuple[str, int]) -> None:
    assert parse_web_address(text) == want


@pytest.mark.parametrize("text", ["127.0.0.1:99999", "127.0.0.1:http", ":8080", "[::1", "[::1]x", "host:-1"])
def test_bad_web_addresses_say_what_is_wrong(text: str) -> None:
    with pytest.raises(ValueError, match="--web"):
        parse_web_address(text)


def test_loopback_names() -> None:
    assert is_loopback("127.0.0.1") and is_loopback("127.1.2.3") and is_loopback("::1") and is_loopback("LOCALHOST")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.5") and not is_loopback("example.com")


def test_snapshots_hold_no_nan_and_stride_long_series() -> None:
    s = clean({"a": math.nan, "b": [1.0, math.inf, {"c": -math.inf}], "d": (1, 2)})
    assert s == {"a": None, "b": [1.0, None, {"c": None}], "d": [1, 2]}
    js = [float(k) for k in range(5 * SERIES_MAX + 3)]
    snap = live_snapshot({"iteration": len(js), "vehicles": [], "j": math.nan, "min_separation_m": np.float64(math.inf)}, 2.0, js)
    assert len(snap["j_series"]) <= SERIES_MAX + 1
    assert snap["j_series"][-1] == js[-1] and snap["j_series"][1] == js[snap["j_series_stride"]]
    back = json.loads(to_json(snap))  # what the WebSocket sends
    assert back["j"] is None and back["min_separation_m"] is None and back["j_series"] == snap["j_series"]
    assert json.loads(to_json({"n": np.int64(3), "a": np.array([1.5, 2.5]), "b": np.bool_(True)})) == {"n": 3, "a": [1.5, 2.5], "b": True}


def test_the_scene_holds_the_missions_geometry() -> None:
    from mbc_gcs.mission import load_mission

    m = load_mission(MISSIONS / "u-building.yaml")
    sc = scene(m, kind="live")
    assert sc["domain"]["min"] == list(m.domain.min) and sc["domain"]["max"] == list(m.domain.max)
    assert len(sc["obstacles"]) == len(m.obstacles) > 0
    assert sc["ids"] == [a.id for a in m.agent_list()] and sc["kind"] == "live" and sc["control"] is False
    json.dumps(sc, allow_nan=False)


# -- the hub: latest only ------------------------------------------------------------------------
async def test_the_hub_builds_at_its_rate_while_watched_and_a_slow_client_gets_the_latest() -> None:
    calls = [0]

    def build() -> dict[str, Any]:
        calls[0] += 1
        return {"n": calls[0]}

    hub = SnapshotHub(build, rate_hz=50.0)
    task = asyncio.create_task(hub.run())
    try:
        await asyncio.sleep(0.1)
        assert calls[0] == 0  # nobody watches: nothing is built
        with hub.client(), hub.client(), hub.client():
            got = await asyncio.wait_for(hub.next(0), 2.0)
            assert got is not None
            await asyncio.sleep(0.5)  # a slow client: 0.5 s without reading
            seq, text = await asyncio.wait_for(hub.next(got[0]), 2.0)
            assert seq > got[0] + 5  # it skipped what it missed ...
            assert json.loads(text)["n"] == seq  # ... and got the newest one
            built = calls[0]
        assert built < 0.8 * 50  # at the rate (about 30 in 0.6 s), not once per client per tick
        await asyncio.sleep(0.1)
        idle = calls[0]
        await asyncio.sleep(0.2)
        assert calls[0] <= idle + 1  # every client gone: it stops building
    finally:
        await hub.close()
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


# -- the server over real sockets --------------------------------------------------------------
def _get(url: str, headers: dict[str, str] | None = None, data: bytes | None = None) -> tuple[int, bytes]:
    req = urllib.request.Request(url, headers=headers or {}, data=data, method="POST" if data is not None else "GET")
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def _view(host: str = "127.0.0.1", control: Any = None) -> WebView:
    from mbc_gcs.mission import load_mission

    n = [0]

    def build() -> dict[str, Any]:
        n[0] += 1
        return {"kind": "live", "iteration": n[0], "vehicles": []}

    return WebView(scene(load_mission(MISSIONS / "4agents.yaml"), kind="live"), host, 0, hub=SnapshotHub(build, 20.0), control=control)


async def test_on_the_loopback_the_page_plotly_and_snapshots_are_served() -> None:
    view = _view()
    url = await view.start()
    try:
        assert view.token is None and url == f"http://127.0.0.1:{view.port}/"
        st, body = await asyncio.to_thread(_get, url)
        assert st == 200 and b'id="scene3d"' in body and b"static/plotly.min.js" in body
        st, js = await asyncio.to_thread(_get, url + "static/plotly.min.js")
        assert st == 200 and js == plotly_js().read_bytes()  # the plotly package's own file
        st, body = await asyncio.to_thread(_get, url + "api/scene")
        assert st == 200 and json.loads(body)["control"] is False
        async with websockets.connect(f"ws://127.0.0.1:{view.port}/ws") as ws:
            a = json.loads(await asyncio.wait_for(ws.recv(), 5))
            b = json.loads(await asyncio.wait_for(ws.recv(), 5))
            assert b["iteration"] > a["iteration"]
        # a page of another site that resolves its name to 127.0.0.1 (DNS rebinding) is refused
        st, body = await asyncio.to_thread(_get, url + "api/scene", {"Host": f"evil.example:{view.port}"})
        assert st == 403
        st, body = await asyncio.to_thread(_get, url + "api/land-all", {}, b"")
        assert st == 403 and b"--web-control" in body  # no control without --web-control
        st, _ = await asyncio.to_thread(_get, url + "static/../../pyproject.toml")
        assert st == 404
    finally:
        await view.stop()


async def test_off_the_loopback_every_request_needs_the_token() -> None:
    view = _view("0.0.0.0")
    url = await view.start()
    try:
        assert view.token is not None and url.endswith(f"?token={view.token}")
        base = f"http://127.0.0.1:{view.port}/"
        for path in ("", "static/plotly.min.js", "static/app.js", "api/scene", "api/snapshot"):
            st, body = await asyncio.to_thread(_get, base + path)
            assert st == 403 and b"token" in body, path
            st, _ = await asyncio.to_thread(_get, base + path + "?token=wrong" + view.token[5:])
            assert st == 403, path
        st, body = await asyncio.to_thread(_get, base + f"?token={view.token}")
        assert st == 200 and view.token.encode() in body  # the page hands the token to its own requests
        st, _ = await asyncio.to_thread(_get, base + f"api/scene?token={view.token}")
        assert st == 200
        with pytest.raises(websockets.exceptions.InvalidStatus):
            async with websockets.connect(f"ws://127.0.0.1:{view.port}/ws"):
                pass
        async with websockets.connect(f"ws://127.0.0.1:{view.port}/ws?token={view.token}") as ws:
            assert json.loads(await asyncio.wait_for(ws.recv(), 5))["kind"] == "live"
        assert view.refused >= 11
    finally:
        await view.stop()


async def test_land_all_needs_the_pages_control_token_and_calls_the_stop() -> None:
    called: list[int] = []
    view = _view(control=lambda: called.append(1) or "stopping")
    url = await view.start()
    try:
        st, _ = await asyncio.to_thread(_get, url + "api/land-all", {}, b"")
        assert st == 403 and not called  # a cross-site form cannot send the header
        st, body = await asyncio.to_thread(_get, url + "api/land-all", {"X-MBC-Control": view.control_token}, b"")
        assert st == 200 and json.loads(body)["text"] == "stopping" and called == [1]
        st, _ = await asyncio.to_thread(_get, url + "api/land-all")
        assert st == 405  # a GET (a link, an image) does nothing
    finally:
        await view.stop()


async def test_a_taken_port_is_a_clear_error() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        view = _view()
        view.port = s.getsockname()[1]
        with pytest.raises(WebError, match="cannot listen"):
            await view.start()
        await view.stop()


def test_fly_refuses_web_control_without_web_and_a_bad_address() -> None:
    for extra, text in ((["--web-control"], "give --web too"), (["--web", "1.2.3.4:http"], "port must be a number")):
        p = subprocess.run([sys.executable, "-m", "mbc_gcs", "fly", "--dry-run", str(MISSIONS / "4agents.yaml"), *extra],
                           capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert p.returncode == 2 and text in p.stderr and "Traceback" not in p.stderr


# -- a recorded flight ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def flown(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from mbc_gcs.flight import FlightOptions, fly
    from mbc_gcs.mission import load_mission

    tmp = tmp_path_factory.mktemp("webflown")
    raw = yaml.safe_load((MISSIONS / "4agents.yaml").read_text())
    raw["controller"]["iterations"] = 25
    (tmp / "m.yaml").write_text(yaml.safe_dump(raw))
    _, run = asyncio.run(fly(load_mission(tmp / "m.yaml"), FlightOptions(dry_run=True, speedup=25, logs=tmp / "logs")))
    return run


@pytest.mark.xdist_group("flown")  # one recorded flight (a module fixture) for all three
def test_the_timeline_holds_every_iteration_and_the_state_changes(flown: Path) -> None:
    from mbc_gcs.replay import load_log

    log = load_log(flown)
    tl = timeline(log)
    assert [f["iteration"] for f in tl["frames"]] == list(range(25))
    assert tl["frames"][3]["measured_enu"] == log.records[3]["measured_enu"]
    assert tl["j_opt"] == log.summary["j_opt"] and tl["final"] is not None  # type: ignore[index]
    assert all(any(s == "offboard" for _, s in tl["states"][str(a)]) for a in log.ids)
    json.dumps(tl, allow_nan=False)


# -- the page in a real browser ----------------------------------------------------------------
def _browser() -> Any:
    if CHROMIUM is None:
        pytest.skip("no Chromium (apt-get install chromium)")
    pw = pytest.importorskip("playwright.sync_api")
    return pw


@pytest.fixture
def page() -> Iterator[Any]:
    pw = _browser()
    with pw.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--enable-unsafe-swiftshader", "--use-angle=swiftshader"])
        try:
            ctx = browser.new_context(viewport={"width": 1400, "height": 820})
            yield ctx.new_page()
        finally:
            browser.close()


def _offline(pg: Any, origin: str) -> dict[str, list[str]]:
    """Cut the page off every network but the view's own origin; returns the request log."""
    seen: dict[str, list[str]] = {"ours": [], "other": []}

    def route(r: Any) -> None:
        url = r.request.url
        if url.startswith(origin) or url.startswith("data:"):
            seen["ours"].append(url)
            r.continue_()
        else:
            seen["other"].append(url)
            r.abort()

    pg.route("**/*", route)
    pg.on("websocket", lambda ws: seen["ours" if ws.url.startswith(origin.replace("http", "ws")) else "other"].append(ws.url))
    return seen


def _vehicles_xy(pg: Any) -> list[list[float]]:
    return pg.evaluate("window.mbcState.vehicles.map(v => v.pos_enu)")  # type: ignore[no-any-return]


def test_the_live_page_follows_a_dry_run_and_its_land_all_stops_it(page: Any, tmp_path: Path) -> None:
    proc = LineProc([sys.executable, "-m", "mbc_gcs", "fly", "--dry-run", str(MISSIONS / "4agents.yaml"), "--no-tui", "--speedup", "5", "--iterations", "400",
                     "--web", "127.0.0.1:0", "--web-control", "--logs", str(tmp_path)])
    try:
        url = proc.wait_for(r"web view: (http://\S+)").group(1)
        origin = url.rstrip("/")
        seen = _offline(page, origin)
        page.goto(url)
        page.wait_for_function("window.mbcState && window.mbcState.phase === 'mbc' && window.mbcState.iteration >= 2", timeout=90_000)
        assert page.locator("#vehicles tbody tr[data-vehicle-id]").count() == 4
        assert sorted(page.eval_on_selector_all("[data-vehicle-id]", "els => els.map(e => e.dataset.vehicleId)")) == ["1", "2", "3", "4"]
        assert page.eval_on_selector_all("[data-vehicle-id]", "els => els.map(e => e.dataset.state)") == ["offboard"] * 4
        it0, xy0, n0 = page.evaluate("window.mbcState.iteration"), _vehicles_xy(page), page.evaluate("window.mbcCounts.received")
        j0 = page.evaluate("document.getElementById('jchart').data[0].y.length")
        page.wait_for_timeout(2000)
        n1 = page.evaluate("window.mbcCounts.received")
        assert n1 - n0 >= 10  # at least 5 snapshots a second (the view sends 10)
        # what is on screen moves on (a loaded machine may draw less often than it receives):
        # the iteration and the J series; the vehicles too while the team still spreads (a page
        # that came up late on a loaded machine may first see a team that has converged and holds)
        page.wait_for_function(f"window.mbcState.iteration > {it0} && document.getElementById('jchart').data[0].y.length > {j0}",
                               timeout=20_000)
        it1, xy1 = page.evaluate("window.mbcState.iteration"), _vehicles_xy(page)
        assert it1 > it0
        if it0 < 40:
            assert xy1 != xy0
        text, it = page.evaluate("[document.getElementById('iteration').textContent, window.mbcState.iteration]")
        assert text == f"{it} / 400"
        ratio, want = page.evaluate("[document.getElementById('jratio').textContent, window.mbcState.j_ratio]")  # the one on screen
        assert ratio == f"{want:.4f}" and want >= 0.99
        # the three plots are drawn: the 3D scene's vehicle trace holds four points, the top view a cell per agent
        n3d = page.evaluate("document.getElementById('scene3d').data.find(t => t.name === 'vehicles').x.length")
        cells = page.evaluate("document.getElementById('topview').data.find(t => t.name === 'Voronoi cells').x.filter(x => x === null).length")
        assert n3d == 4 and cells == 4
        assert page.evaluate("document.getElementById('jchart').data[0].y.length") >= 2
        assert page.evaluate("typeof Plotly") == "object" and seen["other"] == [] and len(seen["ours"]) >= 5
        page.on("dialog", lambda d: d.accept())
        page.click("#landall")
        rc = proc.wait(90)
        assert rc == 3, "".join(proc.lines[-20:])  # an operator stop, as on Ctrl-C
        summary = json.loads(next(tmp_path.glob("*/summary.json")).read_text())
        assert summary["stopped_by"] == "web land-all" and summary["landed_all"] and summary["iterations"] < 400
        assert any(e["event"] == "web_land_all" for e in summary["events"])
        assert summary["web"]["pages_max"] == 1 and summary["web"]["land_all"] == 1 and summary["web"]["snapshots"] > 20
    finally:
        proc.stop()


@pytest.mark.xdist_group("flown")  # one recorded flight (a module fixture) for all three
def test_a_log_with_several_iterations_at_one_time_replays_from_its_first(page: Any, flown: Path, tmp_path: Path) -> None:
    """Under load a flight once recorded three iterations at one clock reading: the replay still
    opens on iteration 1 and plays every iteration, in order."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(flown, run)
    lines = (run / "iterations.jsonl").read_text().splitlines()
    recs = [json.loads(line) for line in lines]
    first = next(k for k, r in enumerate(recs) if r.get("kind", "iteration") == "iteration")
    for r in recs[first + 1:first + 3]:
        r["t"] = recs[first]["t"]
    (run / "iterations.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    proc = LineProc([sys.executable, "-m", "mbc_gcs", "replay", str(run), "--web", "127.0.0.1:0"])
    try:
        url = proc.wait_for(r"web view: (http://\S+)").group(1)
        page.goto(url)
        page.wait_for_function("window.mbcState && window.mbcState.kind === 'replay'", timeout=30_000)
        assert page.evaluate("window.mbcState.iteration") == 1
        def seek(k: int) -> int:
            page.eval_on_selector("#slider", f"el => {{ el.value = '{k}'; el.dispatchEvent(new Event('input')); }}")
            page.wait_for_timeout(400)  # a redraw
            return int(page.evaluate("window.mbcState.iteration"))

        assert (seek(1000), seek(0), seek(500) > 3) == (25, 1, True)
    finally:
        proc.stop()


@pytest.mark.xdist_group("flown")  # one recorded flight (a module fixture) for all three
def test_the_replay_page_plays_a_log_and_the_slider_moves_the_scene(page: Any, flown: Path) -> None:
    proc = LineProc([sys.executable, "-m", "mbc_gcs", "replay", str(flown), "--web", "127.0.0.1:0"])
    try:
        url = proc.wait_for(r"web view: (http://\S+)").group(1)
        seen = _offline(page, url.rstrip("/"))
        page.goto(url)
        page.wait_for_function("window.mbcState && window.mbcState.kind === 'replay'", timeout=30_000)
        assert page.locator("#player").is_visible() and page.locator("#landall").is_hidden()
        assert page.evaluate("window.mbcState.iteration") == 1
        page.select_option("#speed", "5")
        page.click("#play")
        page.wait_for_function("window.mbcState.iteration >= 5", timeout=30_000)
        assert page.locator("#play").inner_text() == "Pause"  # still playing: 25 iterations take 5 s at 5x
        page.click("#play")  # pause
        page.wait_for_timeout(300)  # the page draws (and publishes mbcState) every 100 ms
        paused = page.evaluate("window.mbcState.t")
        page.wait_for_timeout(500)
        assert page.evaluate("window.mbcState.t") == paused

        def seek(k: int) -> list[float]:
            page.eval_on_selector("#slider", f"el => {{ el.value = '{k}'; el.dispatchEvent(new Event('input')); }}")
            page.wait_for_timeout(400)  # a redraw
            return page.evaluate("document.getElementById('scene3d').data.find(t => t.name === 'vehicles').x")  # type: ignore[no-any-return]

        start, end = seek(0), seek(1000)
        assert start != end and page.evaluate("window.mbcState.iteration") == 25
        assert start == [p[0] for p in json.loads((flown / "iterations.jsonl").read_text().splitlines()[1])["measured_enu"]]
        assert page.locator("#vehicles tbody tr[data-vehicle-id]").count() == 4 and seen["other"] == []
        proc.p.send_signal(signal.SIGINT)
        assert proc.wait(20) == 0
    finally:
        proc.stop()
