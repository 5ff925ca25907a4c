"""``fly()``: the parts of a flight, wired together, and the order they run in.

bring-up (simulator for a dry run, links, forwarding, the engine and J_opt prepared beside it) ->
streams + supervisor tasks -> preflight -> take-off -> the MBC loop (raced against the
watchdog) -> the end action -> summary.json. Every way out (the end of the mission, Ctrl-C /
SIGTERM, a stalled controller, a failed take-off, every vehicle lost) lands what flies and
writes the summary before it returns or raises.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import signal
import time
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

import numpy as np

from ..link import LinkError
from ..mission import Mission, broadcast_problems
from ..vehicle import Clock
from .bringup import Preflight, start_simulator, take_off
from .context import Events, Fleet, FlightContext, Outcome, Targets
from .end import end_flight
from .ingress import Links
from .loop import MbcLoop
from .options import MAVSDK_MAX_SPEEDUP, TLOG_MAX_DELAY_S, FlightError, FlightOptions
from .record import FlightRecorder, summary
from .streams import heartbeat, setpoints
from .supervisor import Supervisor

__all__ = ("Flight", "fly")

log = logging.getLogger("mbc_gcs").getChild("flight")


class Flight:
    """One flight's parts and the state they share (built, not yet started)."""

    def __init__(self, mission: Mission, opts: FlightOptions) -> None:
        self.m = mission
        self.opts = opts
        clock = Clock(opts.speedup if opts.dry_run else 1.0)
        ctx = self.ctx = FlightContext(mission, opts, clock, Events(clock), Fleet(mission), Targets(), Outcome(), self.say)
        self.clock, self.events, self.fleet, self.targets, self.outcome = clock, ctx.events, ctx.fleet, ctx.targets, ctx.outcome
        self.flog = FlightRecorder(opts.logs, mission)
        self.links = Links(ctx, self.flog)
        self.supervisor = Supervisor(ctx, self.links.gate, self.links.watcher_commands)
        self.preflight = Preflight(ctx, self.links)
        self.loop = MbcLoop(ctx, self.flog, self.supervisor, self.links)
        self.sim: Any = None
        self.radio: Any = None
        """Broadcast-mode dry runs: the shared radio channel (sim.radio.RadioChannel)."""
        self.agents: list[Any] = []
        """Broadcast-mode dry runs: the agents beside the simulated vehicles."""
        self.web: Any = None
        """``--web``: the browser view (mbc_gcs.web.WebView)."""
        self._tasks: list[asyncio.Task[None]] = []

    def say(self, line: str) -> None:
        if self.opts.say is not None:
            self.opts.say(line)
        else:
            log.info("%s", line)

    def heartbeat(self) -> Coroutine[Any, Any, None]:
        """The GCS heartbeat task's coroutine."""
        return heartbeat(self.links.all_outputs, self.supervisor.watchdog, self.clock)

    def setpoints(self) -> Coroutine[Any, Any, None]:
        """The set-point stream task's coroutine."""
        return setpoints(self.fleet, self.targets, self.supervisor.watchdog, self.clock, self.m.timing.setpoint_rate_hz)

    async def _flush_tlog(self) -> None:
        """flight.tlog's flushes when there is no traffic to trigger them (see TLOG_MAX_DELAY_S)."""
        while True:
            await asyncio.sleep(TLOG_MAX_DELAY_S / 2)
            self.flog.tlog.flush()

    def start_tasks(self) -> None:
        self._tasks.append(asyncio.create_task(self._flush_tlog(), name="tlog-flush"))
        self._tasks.append(asyncio.create_task(self.heartbeat(), name="gcs-heartbeat"))
        self._tasks.append(asyncio.create_task(self.setpoints(), name="setpoint-stream"))
        self._tasks.append(asyncio.create_task(
            self.supervisor.run(lambda: self.loop.iteration, self.opts.monitor, self.status), name="supervisor"))

    def status(self) -> dict[str, Any]:
        """A snapshot for the dashboard: the flight and a row per vehicle (plain data)."""
        now = self.clock.now()
        fleet, loop, phase = self.fleet, self.loop, self.outcome.phase
        rows = []
        for k, aid in enumerate(fleet.ids):
            v = fleet.cache.vehicles.get(aid)
            pos = fleet.enu(aid)
            tgt = loop.commanded.get(aid) if phase == "mbc" else None
            err = loop.lag.error_m[k] if phase == "mbc" else math.nan
            rows.append({
                "id": aid, "backend": getattr(fleet.vehicles.get(aid), "backend", None) or fleet.agents[k].backend,
                "state": self.supervisor.machines[aid].state.value,
                "mode": v.mode if v else None, "armed": bool(v.armed) if v else None,
                "active": bool(fleet.active[k]), "lagging": bool(loop.lag.lagging[k]),
                "pos_enu": None if pos is None else [round(float(x), 2) for x in pos],
                "target_enu": None if tgt is None else [round(float(x), 2) for x in tgt],
                "tracking_m": None if not np.isfinite(err) else round(float(err), 2),
                "battery_pct": v.battery_pct if v else None,
                "link_age_s": None if v is None or v.last_heard_t is None else round(v.age(now), 2),
                "rejected": self.links.rejected_count(str(aid)),
                "waiting": self.preflight.waiting.get(aid),
            })
        jr = None if loop.j_now is None or not loop.j_opt_n else loop.j_now / loop.j_opt_n
        deadline = self.preflight.deadline
        return {"mission": self.m.display_name, "phase": phase, "mode": loop.mode, "t": round(now, 1), "iteration": loop.iteration,
                "total": loop.total, "j": loop.j_now, "j_ratio": jr, "min_separation_m": loop.min_sep_m,
                "active": int(fleet.active.sum()), "vehicles": rows, "events": self.events.items[-5:],
                "rejected_other": self.links.rejected_count("other"),
                "wait_left_s": None if deadline is None else max(0.0, round(deadline - time.monotonic(), 1))}

    def web_snapshot(self) -> dict[str, Any]:
        """What the browser view is sent: the dashboard's status, J_opt and the J series."""
        from ..web.scene import live_snapshot

        return live_snapshot(self.status(), self.loop.j_opt_n, self.loop.js)

    async def start_web(self, control: Callable[[], str] | None) -> None:
        """Serve the browser view (``opts.web``) in this event loop; ``control`` is the land-all.

        Raises:
            FlightError: the address cannot be served.
        """
        from ..web import SnapshotHub, WebError, WebView
        from ..web.scene import scene

        assert self.opts.web is not None
        host, port = self.opts.web
        try:
            view = WebView(scene(self.m, kind="live", iterations=self.loop.total), host, port,
                           hub=SnapshotHub(self.web_snapshot, self.opts.web_rate_hz), control=control)
            url = await view.start()
        except WebError as e:
            raise FlightError([str(e)]) from None
        self.web = view
        self.events("web_view", url=url.split("?")[0], control=control is not None, token=view.token is not None)
        self.say(f"web view: {url}" + ("  (land-all button on)" if control is not None else ""))
        if view.token is not None:
            self.say("web view: not on the loopback, so every request must carry the token in that URL")

    async def end(self, reason: str, action: str) -> bool:
        return await end_flight(self.ctx, self.supervisor, reason, action)

    def summary(self, res: dict[str, Any] | None, done: bool, wall_s: float) -> dict[str, Any]:
        self.supervisor.update(self.clock.now())  # the last telemetry, not the last supervisor tick
        out = summary(self.m, res, dry_run=self.opts.dry_run, fleet=self.fleet, events=self.events,
                       outcome=self.outcome, final_states=self.supervisor.final_states(),
                       stalled=self.supervisor.stalled.is_set(), rejected=self.links.rejected_summary(),
                       mission_s=self.clock.now(), sim_lost_s=self.sim.clock.lost_s if self.sim is not None else None,
                       done=done, wall_s=wall_s, agents=[a.stats() for a in self.agents],
                       radio=None if self.radio is None else dataclasses.asdict(self.radio.stats),
                       speed_source=None if self.ctx.speed is None else self.ctx.speed.source)
        if self.web is not None:
            out["web"] = self.web.stats()
        return out

    async def close(self) -> None:
        if self.web is not None:
            await self.web.stop()
            self.web = None
        await self.loop.aclose()
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        await self.links.close()
        for agent in self.agents:
            await agent.stop()
        if self.radio is not None:
            self.radio.close()
        if self.sim is not None:
            await self.sim.stop()
        self.flog.close()


async def _bring_up(f: Flight) -> list[int]:
    """Links, tasks, preflight: the vehicles ready to take off."""
    if f.opts.dry_run:
        try:
            f.sim, urls = await start_simulator(f.fleet, f.clock, f.opts)
        except OSError as e:  # no process, no port, no shared clock: said, not a traceback
            raise FlightError([f"dry run: the simulated vehicles could not start: {e}"]) from None
        if f.loop.mode == "broadcast":
            urls = await _start_agents(f, urls)
    else:
        urls = {a.id: a.url or "" for a in f.fleet.agents}
    missing = [aid for aid, u in urls.items() if not u]
    if missing:
        raise FlightError([f"agent {aid}: no connection url in the mission" for aid in missing])
    try:
        await f.links.open(urls)
        await f.links.open_forwarding()
    except LinkError as e:
        raise FlightError([str(e)]) from None
    f.loop.start_preparing()  # beside the bring-up
    f.start_tasks()
    f.outcome.phase = "preflight"
    ok = await f.preflight.run()
    if f.loop.mode == "broadcast":  # the agents step by the mission's limits: checked before take-off
        f.ctx.speed = f.preflight.speed(ok)
    return ok


async def _start_agents(f: Flight, sim_urls: dict[int, str]) -> dict[int, str]:
    """A broadcast-mode dry run: the shared radio channel on the loopback and an agent per
    simulated vehicle (its own link to its vehicle, its radio side on the channel). Returns the
    ground station's URL per vehicle: every one is the channel's ground side (one radio)."""
    from sim.radio import RadioChannel

    from ..agent import Agent

    f.radio = RadioChannel(loss=f.opts.broadcast_loss, seed=f.m.controller.seed, clock=f.sim.clock.now)
    f.radio.open()
    for aid, url in sim_urls.items():
        agent = Agent(f.m, aid, url, f"udpout://127.0.0.1:{f.radio.air_port}", clock=f.clock,
                      signing_key=f.opts.signing_key, say=f.say, feedforward=f.opts.feedforward)
        await agent.start()
        f.agents.append(agent)
    loss = f" (each vehicle loses {f.opts.broadcast_loss:.0%} of the downlink)" if f.opts.broadcast_loss else ""
    f.say(f"radio: a shared channel on 127.0.0.1, ground side {f.radio.ground_port}, vehicle side {f.radio.air_port}{loss}")
    return dict.fromkeys(sim_urls, f"udpout://127.0.0.1:{f.radio.ground_port}")


async def _fly_mbc(f: Flight, flying: list[int]) -> dict[str, Any] | None:
    """The MBC loop, raced against the watchdog: a stalled controller is cancelled, its record kept."""
    f.events("mbc_start", vehicles=flying)
    cut: asyncio.Task[None] | None = None
    if f.radio is not None and f.opts.broadcast_cut is not None:
        at, dur = f.opts.broadcast_cut
        radio = f.radio

        async def schedule_cut() -> None:  # counted from the first iteration, not from the wait for J_opt
            await f.loop.started.wait()
            radio.cut(f.clock.now() + at, dur)
            f.events("radio_cut_scheduled", start_s=at, duration_s=dur)

        cut = asyncio.create_task(schedule_cut(), name="radio-cut")
    loop_task = asyncio.create_task(f.loop.run(flying), name="mbc-controller")
    stall = asyncio.create_task(f.supervisor.stalled.wait(), name="watchdog")
    res: dict[str, Any] | None = None
    try:
        await asyncio.wait({loop_task, stall}, return_when=asyncio.FIRST_COMPLETED)
        if loop_task.done():
            res = loop_task.result()
        else:  # the controller stopped beating: cancel it, keep what it recorded
            loop_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await loop_task
            res = f.loop.result()
    finally:
        stall.cancel()
        if cut is not None:
            cut.cancel()
        if not loop_task.done():
            loop_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await loop_task
        if res is None and f.loop.engine is not None:
            res = f.loop.result()
    return res


async def fly(mission: Mission, opts: FlightOptions) -> tuple[dict[str, Any], Path]:
    """Fly a mission; returns its summary and the log directory.

    Raises:
        FlightError: the flight could not start (preflight, take-off) or every vehicle was lost.
    """
    if opts.dry_run and opts.speedup > MAVSDK_MAX_SPEEDUP and any(a.backend == "mavsdk" for a in mission.agent_list()):
        log.warning("MAVSDK backend: the dry run runs at %gx instead of %gx (MAVSDK drops telemetry callbacks "
                    "beyond that on this clock)", MAVSDK_MAX_SPEEDUP, opts.speedup)
        opts = dataclasses.replace(opts, speedup=MAVSDK_MAX_SPEEDUP)
    bad = broadcast_problems(mission, opts.mode)
    if bad:
        raise FlightError(bad)
    f = Flight(mission, opts)
    outcome = f.outcome
    t0 = time.monotonic()
    loop = asyncio.get_running_loop()

    def _stop(name: str) -> None:
        if not outcome.stop.is_set():
            outcome.stopped_by = name
            log.warning("%s: stopping, every vehicle lands", name)
            outcome.stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, _stop, sig.name)

    def _web_land_all() -> str:
        if outcome.stop.is_set():
            return "already stopping: every vehicle lands"
        f.events("web_land_all")
        _stop("web land-all")
        return "stopping: every vehicle does the stop action"

    f.flog.keep_mission(mission)
    landed = False
    res: dict[str, Any] | None = None
    failure: FlightError | None = None
    took_off = False
    flying: list[int] = []
    try:
        try:
            if opts.web is not None:
                await f.start_web(_web_land_all if opts.web_control else None)
            ok = await _bring_up(f)
            outcome.phase = "takeoff"
            took_off = True
            flying = await take_off(f.ctx, ok)
            # the speed limits of the vehicles that fly, read meanwhile (the take-off gave the
            # slow parameter reads, MAVSDK's, time)
            f.ctx.speed = f.preflight.speed(flying)
        except FlightError as e:
            failure = e
        if failure is None:
            res = await _fly_mbc(f, flying)
        if failure is None or took_off:
            # every end lands the vehicles: a partial take-off leaves none in the air
            if failure is not None:
                why = "take-off failed"
            elif outcome.stop.is_set() or outcome.stopped_by == "operator":
                why = "operator stop"
            elif f.supervisor.stalled.is_set():
                why = "controller stalled"
            elif outcome.abort or res is None:
                why = "error"
            else:
                why = ""
            action = mission.end_action if not why else opts.stop_action or mission.stop_action
            landed = await f.end(why or "end of mission", action)
            outcome.phase = "done"
        out = f.summary(res, landed, time.monotonic() - t0)
        if failure is not None:
            out["aborted"] = " ".join(failure.args[0]) if failure.args and isinstance(failure.args[0], list) else str(failure)
        f.flog.write_summary(out)
        if failure is not None:
            raise failure
        if outcome.abort:
            raise FlightError([outcome.abort, f"log: {f.flog.dir}"])
        return out, f.flog.dir
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.remove_signal_handler(sig)
        await f.close()
