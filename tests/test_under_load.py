"""The ground station on a slow or busy machine, or on the first flight after an install.

numba compiles the coverage sweep and the simulator's physics on first use (seconds on a fresh
cache): that must happen before the vehicles fly, not in the middle of the set-point stream,
where a stall longer than COM_OF_LOSS_T trips every vehicle's offboard-loss failsafe (it did, on a
loaded CI machine: both vehicles of a two-vehicle flight in HOLD at iteration 2). And a dry run's
clock stands still while its simulator is behind: iterations must still be a period apart in it."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import ROOT, pair_mission, start_sim_process

from mbc_gcs import coverage
from mbc_gcs.engine import Engine
from mbc_gcs.flight import FlightOptions, fly
from mbc_gcs.mission import load_mission
from sim import quad
from sim.autopilots import VehicleConfig
from sim.fleet import Fleet, FleetConfig


@pytest.mark.parametrize("name", ["9agents.yaml", "volume.yaml"])
def test_a_warmed_grid_compiles_nothing_more_in_flight(name: str) -> None:
    engine = Engine(load_mission(ROOT / "missions" / name), iterations=3)
    engine.grid.warm()
    before = len(coverage._sweep.signatures)
    assert before >= 1
    x = np.array([[5.0 + 4 * i, 5.0 + 2 * (i % 3), 10.0] for i in range(engine.n)])
    for _ in range(3):
        x = engine.step(x).targets
    assert len(coverage._sweep.signatures) == before


def test_a_warmed_many_agent_engine_compiles_nothing_more_in_flight() -> None:
    # 64 agents (above the 48 where the passes search buckets) packed at the separation on the
    # ground, so the safety filter's fallback holds some from the first steps on.
    from mbc_gcs import safety
    from mbc_gcs.mission import parse_mission

    raw = yaml.safe_load((ROOT / "missions" / "9agents.yaml").read_text())
    raw["agents"] = {"count": 64, "layout": {"kind": "grid", "x": [5, 40], "y": [5, 40], "z": 0}}
    raw["safety"]["min_separation_m"] = 4.9
    engine = Engine(parse_mission(raw, source="<64 packed>"), iterations=4)
    engine.warm()
    from mbc_gcs import engine as engine_module

    kernels = (engine_module._accumulate, coverage._knn, coverage._candidate_sums, coverage._unsafe_cells, coverage._spread_centroids, coverage._brute_sums,
               coverage._reach_candidates, coverage._positions_by_agent,
               safety._hold_pairs, safety._swept, safety._close_pairs,
               safety._push_rounds, safety._group_labels)
    before = [len(k.signatures) for k in kernels]
    assert min(before) >= 1
    xs, ys = np.meshgrid(np.linspace(5, 40, 8), np.linspace(5, 40, 8))
    x = np.stack([xs.ravel(), ys.ravel(), np.zeros(64)], axis=1)
    held = 0
    for _ in range(4):
        r = engine.step(x)
        held += len(r.safety.held)
        x = r.targets
    assert held > 0
    assert [len(k.signatures) for k in kernels] == before


def test_a_fleet_has_its_physics_compiled_before_its_first_tick() -> None:
    fleet = Fleet(FleetConfig(vehicles=[VehicleConfig(sysid=1), VehicleConfig(sysid=2, autopilot="ardupilot")]))
    before = len(quad._physics.signatures)
    assert before >= 1
    fleet.advance(2.0)
    assert len(quad._physics.signatures) == before


def _slow_third_step(monkeypatch) -> list[int]:  # type: ignore[no-untyped-def]
    """Engine.step as it is, but the third call first sleeps 0.8 wall s; the calls so far."""
    calls: list[int] = []
    step = Engine.step

    def slow_step(self: Engine, *args: object, **kw: object) -> object:
        calls.append(1)
        if len(calls) == 3:
            time.sleep(0.8)
        return step(self, *args, **kw)

    monkeypatch.setattr(Engine, "step", slow_step)
    return calls


async def test_a_slow_engine_step_does_not_stop_the_set_point_stream(tmp_path: Path, monkeypatch) -> None:
    """With real vehicles an iteration's computation runs beside the event loop: one that takes
    0.8 s (a first call that loads or compiles the numba kernel, a large team) while real-time
    vehicles are in offboard must not starve them of set-points. The vehicles run at 2x, so their COM_OF_LOSS_T
    of 1 s is half a second of the ground station's time; on the loop the step tripped both
    vehicles' offboard-loss failsafe (HOLD)."""
    calls = _slow_third_step(monkeypatch)
    sim, ports = start_sim_process(2, "--speedup", "2")
    try:
        mission = pair_mission(tmp_path, "slow-step", ports, {"min": [-10, -10, 0], "max": [40, 40, 15]},
                               {"iterations": 5, "grid_m": 1.0}, {"policy": "target", "target_m": 8})
        summary, _ = await fly(load_mission(mission), FlightOptions(logs=tmp_path / "logs"))
    finally:
        sim.terminate()
        sim.communicate(timeout=20)
    assert len(calls) == 5
    kinds = [e["event"] for e in summary["events"]]
    assert "vehicle_failsafe" not in kinds, summary["events"]
    assert summary["iterations"] == 5 and summary["landed_all"] is True


async def test_in_a_dry_run_a_slow_step_holds_the_simulated_vehicles_too(tmp_path: Path, monkeypatch) -> None:
    """A dry run computes on the event loop (beside it, the result came back late and the vehicles
    tracked worse); the simulator follows the ground station's clock, so a step of 0.8 wall s
    (8 mission s at 10x, eight times COM_OF_LOSS_T) holds the vehicles too: none fails safe."""
    calls = _slow_third_step(monkeypatch)
    raw = {
        "fileversion": 1, "name": "slow-dry",
        "domain": {"min": [-10, -10, 0], "max": [40, 40, 15]},
        "agents": {"count": 2, "layout": {"kind": "grid", "x": [0, 5], "y": [0, 0], "z": 0}},
        "controller": {"iterations": 5, "grid_m": 1.0},
        "altitude": {"policy": "target", "target_m": 8},
        "safety": {"min_separation_m": 3, "geofence_margin_m": 2},
    }
    mission = tmp_path / "slow.yaml"
    mission.write_text(yaml.safe_dump(raw))
    summary, _ = await fly(load_mission(mission), FlightOptions(dry_run=True, speedup=10, logs=tmp_path / "logs"))
    assert len(calls) == 5
    assert "vehicle_failsafe" not in [e["event"] for e in summary["events"]], summary["events"]
    assert summary["iterations"] == 5 and summary["landed_all"] is True


async def test_an_iteration_waits_for_the_clock_not_for_the_wall() -> None:
    """The clock stands still for a while (a simulator that fell behind): the wait goes on until
    it reads the iteration's time."""
    import asyncio
    import types

    from mbc_gcs.flight.loop import MbcLoop

    class Frozen:
        speedup = 25.0

        def __init__(self) -> None:
            self.t0 = time.monotonic()

        def now(self) -> float:  # stands at 10 s for 0.3 s of wall time, then runs at 25x
            wall = time.monotonic() - self.t0
            return 10.0 if wall < 0.3 else 10.0 + (wall - 0.3) * self.speedup

    clock = Frozen()
    fake = types.SimpleNamespace(clock=clock, outcome=types.SimpleNamespace(stop=asyncio.Event()))
    await MbcLoop._until(fake, 11.0)  # type: ignore[arg-type]
    assert clock.now() >= 11.0
    assert time.monotonic() - clock.t0 >= 0.3 + 1.0 / 25 - 1e-3
    fake.outcome.stop.set()  # a stop ends the wait at once
    t = time.monotonic()
    await MbcLoop._until(fake, 1e9)  # type: ignore[arg-type]
    assert time.monotonic() - t < 0.1


async def test_what_the_stream_and_the_simulator_hold_at_their_start_is_out_of_the_collectors_way(tmp_path: Path) -> None:
    """A full garbage collection over the process's objects took 23-68 ms at 250 vehicles, in the
    event loop: a set-point deadline missed by every vehicle. While the set-point stream runs
    (and while a simulator runs) what they started with is frozen (gc.freeze); their end gives it
    back to the collector, so nothing stays frozen after a flight."""
    import asyncio
    import gc

    from mbc_gcs.flight import Flight
    from sim.server import FleetServer

    srv = FleetServer(FleetConfig([VehicleConfig(sysid=1, autopilot="px4", ekf_delay_s=0.0)]), layout="udp-server")
    await srv.start()
    try:
        assert gc.get_freeze_count() > 0
    finally:
        await srv.stop()
    assert gc.get_freeze_count() == 0
    m = load_mission(ROOT / "missions" / "4agents.yaml")
    f = Flight(m, FlightOptions(dry_run=True, speedup=50, logs=tmp_path / "logs"))
    try:
        task = asyncio.create_task(f.setpoints())
        await asyncio.sleep(0.05)
        assert gc.get_freeze_count() > 0
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        assert gc.get_freeze_count() == 0
    finally:
        await f.close()
