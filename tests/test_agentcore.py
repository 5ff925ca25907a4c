"""A broadcast-mode agent's own computation (mbc_gcs/agentcore.py) against the engine: from the
broadcast alone (through its bytes) and its own position, every agent commands what the ground
station commanded for it, over whole runs of very different missions."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import MISSIONS

from mbc_gcs.agentcore import AgentCore, StepVerifier, ground_broadcast
from mbc_gcs.broadcast import (
    BROADCAST_PAYLOAD_TYPE,
    OVERRIDE_RELOCATION,
    OVERRIDE_SAFETY,
    REPORT_APPLIED,
    REPORT_HOLDING,
    Assembler,
    Broadcast,
    Report,
    decode_report,
    encode_report,
    frames,
)
from mbc_gcs.engine import Engine
from mbc_gcs.mission import derive, load_mission


def broadcast_of(eng: Engine, r, ids: list[int]) -> Broadcast:  # type: ignore[no-untyped-def]
    b = ground_broadcast(r, ids, set(eng.transit))
    assert all(o.kind in (OVERRIDE_SAFETY, OVERRIDE_RELOCATION) for o in b.overrides)
    return b


def over_the_air(b: Broadcast) -> Broadcast:
    asm = Assembler()
    out = [asm.feed(BROADCAST_PAYLOAD_TYPE, p) for p in frames(b)]
    assert out[-1] is not None
    return out[-1]


CASES = [
    ("9agents.yaml", {}, 120),                                       # MBC, foldover codes, altitude policy target
    ("volume.yaml", {"controller.grid_m": 10.0}, 60),                # MBC in a volume (policy free)
    ("4agents.yaml", {"controller.variant": "pbc"}, 120),            # PBC: one probe, target-mode smoothing 0.9
    ("wall-gap.yaml", {}, 140),                                      # geodesic, relocation and safety overrides
    ("aoi-altitude.yaml", {"controller.perturbation": "rademacher"}, 80),  # random signs, altitude caps
]


@pytest.mark.parametrize(("name", "changes", "iterations"), CASES, ids=[c[0] for c in CASES])
def test_every_agent_commands_what_the_ground_station_did(name: str, changes: dict, iterations: int) -> None:
    m = derive(load_mission(MISSIONS / name), changes) if changes else load_mission(MISSIONS / name)
    ids = [a.id for a in m.agent_list()]
    eng = Engine(m, mode="broadcast")
    agents = [AgentCore(m, aid) for aid in ids]
    x = np.array([a.start for a in m.agent_list()], dtype=float)
    x[:, 2] = np.maximum(x[:, 2], 1.0)
    worst = 0.0
    overrides = 0
    kinds: set[int] = set()
    for _ in range(iterations):
        r = eng.step(x)
        b = over_the_air(broadcast_of(eng, r, ids))
        overrides += len(b.overrides)
        kinds |= {o.kind for o in b.overrides}
        for k, agent in enumerate(agents):
            s = agent.step(b, x[k])
            assert s.active and s.iteration == r.t
            worst = max(worst, float(np.max(np.abs(s.target - r.targets[k]))))
        x = r.targets
    assert worst <= 1e-9, worst
    if name == "wall-gap.yaml":
        assert overrides > 0 and kinds == {OVERRIDE_SAFETY, OVERRIDE_RELOCATION}  # both travel as overrides


def test_an_agent_that_missed_broadcasts_draws_its_way_back_and_an_inactive_one_holds() -> None:
    m = load_mission(MISSIONS / "9agents.yaml")  # MBC: no smoothing, so a missed step leaves no state behind
    ids = [a.id for a in m.agent_list()]
    eng = Engine(m, mode="broadcast")
    late = AgentCore(m, ids[4])
    x = np.array([a.start for a in m.agent_list()], dtype=float)
    x[:, 2] = 1.0
    active = np.ones(len(ids), dtype=bool)
    for t in range(30):
        if t == 20:
            active[2] = False  # agent 3 leaves the set (lost): the others go on, it holds
        r = eng.step(x, active)
        b = broadcast_of(eng, r, ids)
        if t in (5, 6, 7, 12):  # lost on the radio
            x = r.targets
            continue
        s = late.step(b, x[4])
        assert np.max(np.abs(s.target - r.targets[4])) <= 1e-9
        if t >= 20:
            held = AgentCore(m, ids[2])
            held._signs(t - 1)  # noqa: SLF001 - brought to the same draw count
            assert not held.step(b, x[2]).active
        x = r.targets
    with pytest.raises(ValueError, match="behind"):
        late._signs(3)  # noqa: SLF001


def test_variants_that_are_no_broadcast_are_refused() -> None:
    m = load_mission(MISSIONS / "4agents.yaml")
    for v in ("lloyd", "bc"):
        with pytest.raises(ValueError, match="MBC or PBC"):
            AgentCore(derive(m, {"controller.variant": v}), 1)
    with pytest.raises(ValueError, match="not in the mission"):
        AgentCore(m, 99)


@pytest.mark.parametrize(("name", "changes"), [("4agents.yaml", {"controller.variant": "pbc"}), ("wall-gap.yaml", {})])
def test_the_ground_station_recomputes_each_report_and_an_altered_one_stands_out(name: str, changes: dict) -> None:
    # PBC with target-mode smoothing 0.9: the step depends on the agent's state, which the report
    # carries; agents fly from positions a little off the ground station's (fresher telemetry)
    m = derive(load_mission(MISSIONS / name), changes) if changes else load_mission(MISSIONS / name)
    ids = [a.id for a in m.agent_list()]
    eng = Engine(m, mode="broadcast")
    agents = [AgentCore(m, aid) for aid in ids]
    check = StepVerifier(m, m.controller.seed)
    rng = np.random.default_rng(5)
    x = np.array([a.start for a in m.agent_list()], dtype=float)
    x[:, 2] = np.maximum(x[:, 2], 1.0)
    worst, checked, altered = 0.0, 0, []
    for t in range(60):
        r = eng.step(x)
        b = over_the_air(broadcast_of(eng, r, ids))
        for k, agent in enumerate(agents):
            if (t + k) % 7 == 3:
                continue  # this report is lost: the next one still carries everything needed
            own = x[k] + rng.normal(0.0, 0.05, 3)
            velocity, goal = agent.state()
            s = agent.step(b, own)
            rep = Report(t, ids[k], REPORT_APPLIED, tuple(own), tuple(s.target), tuple(s.step), velocity, goal)
            mis = check.mismatch(b, decode_report(encode_report(rep)))
            assert mis is not None
            worst, checked = max(worst, mis), checked + 1
            bad = dataclasses.replace(rep, target_enu=(s.target[0] + 0.01, s.target[1], s.target[2]))
            altered.append(check.mismatch(b, bad))
        x = r.targets
    assert checked > 150 and worst <= 1e-9, worst
    assert min(a for a in altered if a is not None) >= 0.0099
    assert check.mismatch(b, dataclasses.replace(rep, status=REPORT_HOLDING)) is None
