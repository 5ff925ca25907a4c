"""The closed MBC loop: measure, step the engine, send, record.

Per iteration :class:`MbcLoop` beats the watchdog, reads every active vehicle's measured
position (mission ENU, from the telemetry cache), runs one engine step
(:class:`~mbc_gcs.engine.Engine`), hands the new targets to the set-point stream
(:class:`~mbc_gcs.flight.context.Targets`), reports lagging vehicles and writes one line of
iterations.jsonl. It ends at the iteration count, on a stop request, or when no vehicle is left
in the MBC set (every one taken by an operator: an operator stop; otherwise an abort). The engine
(in a worker thread) and J_opt (in a worker process, :func:`j_opt_beside`) are prepared from
bring-up on (:meth:`prepare`). The iterations start as soon as the engine is built: J_opt only
says how far J is from its bound (the progress line, the live view; the summary computes its
own), and waiting for it kept the vehicles hovering for a second of wall time (35 mission s in
a 50x dry run).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import pickle
import subprocess
import sys
from collections import Counter
from typing import Any

import numpy as np
from scipy.spatial.distance import pdist

from ..engine import NUMERICS, Engine
from ..limits import speed_limits
from ..metrics import j_opt
from ..states import LagDetector
from .broadcasting import GroundBroadcast
from .context import FlightContext
from .record import FlightRecorder
from .supervisor import Supervisor

__all__ = ("MbcLoop",)

_HOW = {
    "operator": "switched to a landing mode by a ground station or pilot outside this one (land-all, QGroundControl, the RC)",
    "operator (disarmed: kill)": "disarmed from outside this ground station (kill)",
}


async def j_opt_beside(grid: Any, n: int) -> float:
    """J_opt computed in a process of its own (``mbc_gcs.flight.jopt_worker``). In a thread the
    busy event loop (a dry run's simulated vehicles at 25 x) starves it of the interpreter lock:
    seen, 49 s of waiting for 5 s of work on wall-gap.yaml, the vehicles hovering meanwhile. A
    plain subprocess, not multiprocessing: nothing of the caller's main module is imported again.
    Falls back to a thread where no process can be started or it fails; a cancelled flight kills
    it and reaps it before the cancellation goes on.

    The pipes are served by a worker thread (blocked in ``communicate``, off the interpreter
    lock), not by asyncio's subprocess transport: that one closes only after a chain of loop
    callbacks, and a loop that ends between them leaves it unclosed (seen: a ResourceWarning
    for a killed worker in a later test)."""
    try:
        data = pickle.dumps((grid, n))
        proc = subprocess.Popen([sys.executable, "-m", "mbc_gcs.flight.jopt_worker"], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    except (OSError, pickle.PicklingError):
        return (await asyncio.to_thread(j_opt, grid, n)).value
    try:
        out, _ = await asyncio.to_thread(proc.communicate, data)
    except BaseException:
        proc.kill()  # a no-op on a worker that has already exited
        proc.wait()  # milliseconds after a SIGKILL; the thread then sees end of file and returns
        raise
    try:
        value = float(out.decode().strip()) if proc.returncode == 0 else math.nan
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        return (await asyncio.to_thread(j_opt, grid, n)).value
    return value


MAX_EXTRAPOLATION_S = 0.25
"""Each iteration steps from where the vehicles are now: their last positions moved on at their
last velocities for the telemetry's age, up to this long [s] (at 3 m/s a telemetry frame 0.1 s
old is 0.3 m behind: a step from there would give away that much of every climb). The velocity
is first bounded by the flight's speed limits, so a vehicle that reports a wild one moves its
estimate by no more than it could fly in that time."""


class MbcLoop:
    """The controller. Keeps its history so a cancelled loop still has a record."""

    def __init__(self, ctx: FlightContext, flog: FlightRecorder, supervisor: Supervisor, links: Any = None) -> None:
        self.m, self.opts, self.fleet, self.clock, self.events = ctx.mission, ctx.opts, ctx.fleet, ctx.clock, ctx.events
        self.targets, self.outcome, self.say = ctx.targets, ctx.outcome, ctx.say
        self.ctx = ctx
        self.limits = speed_limits(ctx.mission)[0]
        """The speed limits the steps keep to (the mission's; the flight's once it runs)."""
        self.flog = flog
        self.supervisor = supervisor
        fleet = ctx.fleet
        self.total = ctx.opts.iterations or ctx.mission.controller.iterations
        self.iteration = 0
        self.started = asyncio.Event()
        """Set when the first iteration starts (the engine ready, the start record written)."""
        self.j_now: float | None = None
        self.j_opt_n: float | None = None
        """J_opt for the vehicles that fly, once it is known (None before: the first iterations)."""
        self.min_sep_m: float | None = None
        self.commanded: dict[int, np.ndarray] = {}
        self.lag = LagDetector(len(fleet.ids))
        self.history: list[np.ndarray] = []
        self.js: list[float] = []
        self.engine: Engine | None = None
        self._prepared: asyncio.Future[tuple[Engine, float]] | None = None
        self._engine_ready: asyncio.Future[Engine] | None = None
        self._j_opt_task: asyncio.Task[None] | None = None
        self.links = links
        self.mode = ctx.opts.mode or ctx.mission.controller.mode
        self.bcast = GroundBroadcast(ctx, flog, links) if self.mode == "broadcast" else None
        self.downlink: list[Counter[str]] = []
        """Bytes the ground station sent per iteration (from one iteration's start to the next's), by message."""
        self._tx_last: Counter[str] | None = None

    def _here(self, aid: int, now: float) -> np.ndarray | None:
        """Where vehicle ``aid`` is at ``now`` [m, mission ENU]: its last position moved on at its
        last velocity for the telemetry's age (at most :data:`MAX_EXTRAPOLATION_S`)."""
        p = self.fleet.enu(aid)
        v = self.fleet.cache.vehicles.get(aid)
        if p is None or v is None or v.vel_ned is None or v.pos_t is None or not all(math.isfinite(c) for c in v.vel_ned):
            return p
        age = min(max(now - v.pos_t, 0.0), MAX_EXTRAPOLATION_S)
        lim = self.limits
        vn, ve, vd = v.vel_ned
        h = math.hypot(vn, ve)
        k = min(1.0, lim.horizontal_m_s / h) if h > 0 else 1.0
        vu = min(max(-vd, -lim.down_m_s), lim.up_m_s)
        return p + age * np.array([ve * k, vn * k, vu])

    def _count_downlink(self) -> None:
        if self.links is None:
            return
        now: Counter[str] = Counter()
        for link in self.links.links.values():
            now.update(link.tx_bytes)
        if self._tx_last is not None:
            d = now.copy()
            d.subtract(self._tx_last)
            self.downlink.append(+d)
        self._tx_last = now

    def start_preparing(self) -> None:
        """Build the engine (a worker thread) and J_opt (a worker process), beside the bring-up."""
        if self._prepared is None:
            self._engine_ready = asyncio.ensure_future(asyncio.to_thread(self._build))
            self._prepared = asyncio.ensure_future(self._compute(len(self.fleet.ids)))

    async def prepare(self, n_active: int) -> tuple[Engine, float]:
        """The engine and J_opt for ``n_active`` vehicles, computed beside the event loop: J_opt
        takes seconds on a fresh cache (a volume mission: 3D restarted Lloyd), and on the event
        loop that would stop the set-point stream and trip every vehicle's offboard-loss
        failsafe (seen: all nine of volume.yaml in HOLD). Started at bring-up, awaited here."""
        self.start_preparing()
        assert self._prepared is not None
        engine, jo = await self._prepared
        if n_active != len(self.fleet.ids):
            jo = await j_opt_beside(engine.grid, n_active)
        return engine, jo

    def _build(self) -> Engine:
        engine = Engine(self.m, iterations=self.total, mode=self.mode)
        engine.warm()
        return engine

    async def _compute(self, n: int) -> tuple[Engine, float]:
        assert self._engine_ready is not None
        engine = await asyncio.shield(self._engine_ready)
        return engine, await j_opt_beside(engine.grid, n)

    async def _j_opt_later(self, n_active: int) -> None:
        """J_opt for ``n_active`` vehicles into :attr:`j_opt_n` when it is ready (meanwhile the
        progress shows J alone); a J_opt that fails is said and left unknown."""
        try:
            _, self.j_opt_n = await self.prepare(n_active)
        except asyncio.CancelledError:
            raise
        except Exception as e:  # noqa: BLE001 (a worker process that died: the flight goes on)
            self.ctx.say(f"J_opt could not be computed ({e}): the progress shows J alone")

    async def run(self, flying: list[int]) -> dict[str, Any]:
        """Fly the MBC iterations with the vehicles in ``flying``; returns :meth:`result`."""
        fleet, ids = self.fleet, self.fleet.ids
        fleet.active[:] = [aid in flying for aid in ids]
        self.start_preparing()
        assert self._engine_ready is not None
        engine = await asyncio.shield(self._engine_ready)  # J_opt follows during the first iterations
        self._j_opt_task = asyncio.ensure_future(self._j_opt_later(int(fleet.active.sum())))
        speed = self.ctx.speed
        if speed is not None:
            engine.use_limits(speed.limits)
            self.limits = speed.limits
        self.engine = engine
        iters = self.total
        period = self.m.timing.iteration_period_s
        for aid in flying:
            self.supervisor.machines[aid].request("control")
        last = fleet.starts()
        self.outcome.phase = "mbc"
        self.flog.record({"kind": "start", "t": round(self.clock.now(), 3), "seed": engine.seed, "ids": ids,
                          "active": flying, "speedup": self.clock.speedup, "dry_run": self.opts.dry_run,
                          "iterations": iters, "period_s": period, "mode": self.mode, "numerics": NUMERICS,
                          "lookahead": engine.lookahead.model_dump() if engine.lookahead is not None else None,
                          "speed_limits": self.limits.as_dict()})
        self.started.set()
        if self.bcast is not None:
            self.bcast.start(engine.seed)
        try:
            await self._iterate(engine, flying, last)
        finally:
            if self.bcast is not None:
                self.bcast.send_end()
        return self.result()

    async def _iterate(self, engine: Engine, flying: list[int], last: np.ndarray) -> None:
        fleet, ids = self.fleet, self.fleet.ids
        iters = self.total
        period = self.m.timing.iteration_period_s
        watchdog = self.supervisor.watchdog
        watchdog.arm(self.clock.now())
        t_next = self.clock.now()
        for it in range(iters):
            watchdog.beat(self.clock.now())
            self._count_downlink()
            if self.outcome.stop.is_set():
                self.events("operator_stop", iteration=it, signal=self.outcome.stopped_by)
                break
            active = fleet.active
            pos = last.copy()
            now = t_read = self.clock.now()
            for k, aid in enumerate(ids):
                if active[k] and aid in fleet.lost:
                    active[k] = False
                p = self._here(aid, now) if self.opts.feedforward else fleet.enu(aid)
                if p is not None:
                    pos[k] = p
            last = pos
            finite = np.isfinite(pos).all(axis=1)
            if (active & ~finite).any():  # never reached (the screen drops them); never given to the engine
                active &= finite
            if not active.any():
                self._nobody_left(flying, it)
                break
            fleet.last_active = active.copy()
            relocating = set(engine.transit)
            # Real vehicles: beside the event loop, so the set-point stream and the telemetry go on
            # while it computes (a vehicle that leaves the set meanwhile is not given its target;
            # the log keeps the set the engine saw, which replay --verify re-runs). A dry run: on
            # the loop, whose clock the simulator follows (a long step holds the simulated
            # vehicles too); in a thread the busy loop delayed the result by 0.25 s of mission time
            # on average at 50x (1.4 s at worst) against 0.09 s, and the vehicles tracked half as well.
            stepped = active.copy()
            if self.opts.dry_run:
                r = engine.step(pos, stepped)
            else:
                r = await asyncio.to_thread(engine.step, pos, stepped)
            for k, aid in enumerate(ids):
                if stepped[k] and active[k]:
                    # streamed until its agent takes over: a ramp from where it is to the target in
                    # one iteration, so it flies the step at the step's speed (or the target alone)
                    end = fleet.ned(aid, r.targets[k])
                    if self.opts.feedforward:
                        # from where it was when read, at that time: the ramp ends a period later
                        # whatever the step took to compute
                        self.targets.ramp(aid, fleet.ned(aid, pos[k]), end, t_read, period)
                    else:
                        self.targets.hold(aid, end)
                    self.commanded[aid] = r.targets[k]
            if self.bcast is not None:
                self.bcast.send(r, relocating)
            for e in r.events:
                if e.startswith("no motion"):
                    self.events("no_motion", iteration=it, text=e)
                    self.say(f"warning: iteration {it}: {e}")
                elif e.startswith("relocation"):
                    self.events("relocation", iteration=it, text=e)
                    self.say(f"iteration {it}: {e}")
            started, caught = self.lag.update(pos, r.targets, stepped)
            for k in started:
                self.events("lagging", vehicle=ids[k], error_m=round(float(self.lag.error_m[k]), 2), iteration=it)
            for k in caught:
                self.events("caught_up", vehicle=ids[k], iteration=it)
            self.history.append(pos)
            self.js.append(r.j_total)
            if stepped.sum() >= 2:
                self.min_sep_m = float(pdist(pos[stepped]).min())
            self.iteration, self.j_now = it + 1, r.j_total
            # full precision (JSON floats round-trip exactly): replay --verify re-runs the engine on these
            self.flog.record({"iteration": it, "t": round(self.clock.now(), 3), "measured_enu": pos.tolist(),
                              "commanded_enu": r.targets.tolist(), "j": r.j, "j_alt": r.j_alt, "sigma": r.sigma.tolist(),
                              "a": r.a, "c": r.c, "active": [ids[k] for k in np.flatnonzero(stepped)], "events": r.events})
            if it + 1 == iters:  # a flight shorter than J_opt's computation: its last report has it
                await self._j_opt_known(watchdog, period)
            if self.opts.progress:
                ratio = r.j_total / self.j_opt_n if self.j_opt_n else None
                ret = self.opts.progress(it + 1, iters, {"j": r.j_total, "j_ratio": ratio, "active": int(stepped.sum())})
                if asyncio.iscoroutine(ret) or isinstance(ret, asyncio.Future):
                    await ret
            t_next += period
            await self._until(t_next)
        self._count_downlink()

    async def _j_opt_known(self, watchdog: Any, period: float) -> None:
        """Wait (beating the watchdog every ``period``, the vehicles holding their last targets)
        until J_opt is known, or a stop."""
        task, stop = self._j_opt_task, self.outcome.stop
        while task is not None and not task.done() and not stop.is_set():
            watchdog.beat(self.clock.now())
            await asyncio.wait({task}, timeout=period / self.clock.speedup)

    async def _until(self, t: float) -> None:
        """Wait until the flight's clock reads ``t`` (or a stop). A dry run's clock stands still
        while its simulator is behind, so one wall-time wait can end early: waited again until
        the vehicles have had the iteration's time (before, iterations came early in their time
        under load, several at one recorded time)."""
        stop = self.outcome.stop
        while not stop.is_set() and (left := t - self.clock.now()) > 0:
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(stop.wait(), max(left / self.clock.speedup, 0.001))

    def _nobody_left(self, flying: list[int], it: int) -> None:
        """The MBC set is empty: an operator stop when every flown vehicle was taken from outside."""
        left = self.supervisor.left_control
        flown = [aid for aid in flying if aid not in self.fleet.lost]
        if flown and all(left.get(aid, "autopilot") != "autopilot" for aid in flown):
            self.outcome.stopped_by = "operator"
            by: dict[str, list[int]] = {}
            for aid in flown:
                by.setdefault(left[aid], []).append(aid)
            self.outcome.stop_detail = "; ".join(
                f"vehicle{'s' if len(ids) > 1 else ''} {', '.join(map(str, ids))} "
                + _HOW.get(who, f"switched to a landing mode by {who}") for who, ids in by.items())
            self.events("operator_stop", iteration=it, signal=None, detail=self.outcome.stop_detail)
        else:
            self.outcome.abort = "every vehicle was lost or failed safe"
            self.events("aborted", iteration=it, reason=self.outcome.abort)

    def result(self) -> dict[str, Any]:
        """The loop's record so far, closed with the positions measured now."""
        assert self.engine is not None
        fleet = self.fleet
        last = self.history[-1] if self.history else fleet.starts()
        final = np.array([p if (p := fleet.enu(aid)) is not None else last[k] for k, aid in enumerate(fleet.ids)])
        self.flog.record({"kind": "final", "t": round(self.clock.now(), 3), "measured_enu": final.tolist(),
                          "active": [fleet.ids[k] for k in np.flatnonzero(fleet.active)]})
        # the metrics are over the vehicles that flew the last iteration (all may have left since: an operator stop)
        return {"history": np.array(self.history + [final]), "j": list(self.js), "engine": self.engine,
                "active": fleet.active.copy() if fleet.active.any() else fleet.last_active.copy(),
                "mode": self.mode, "downlink": list(self.downlink),
                "broadcast": None if self.bcast is None else self.bcast}

    async def aclose(self) -> None:
        """:meth:`cancel`, then wait until the cancelled work has unwound (the J_opt process
        killed and reaped)."""
        self.cancel()
        pending = [t for t in (self._j_opt_task, self._prepared) if t is not None]
        await asyncio.gather(*pending, return_exceptions=True)

    def cancel(self) -> None:
        """Stop waiting for the preparation (the engine's thread finishes on its own; the J_opt
        process is killed when the cancelled task unwinds). One that has ended has its outcome
        retrieved, so that an error nobody awaited is never reported as unretrieved."""
        for fut in (self._j_opt_task, self._engine_ready, self._prepared):
            if fut is None:
                continue
            if not fut.done():
                fut.cancel()
            elif not fut.cancelled():
                fut.exception()
