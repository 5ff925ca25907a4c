"""Mission files: every shipped mission loads; every kind of invalid file gets a clear line."""

from __future__ import annotations

import copy
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import MISSIONS, thesis_raw

from mbc_gcs.mission import MissionError, load_mission, mission_schema, parse_mission


def shipped() -> list[Path]:
    return sorted(MISSIONS.glob("*.yaml"))


def test_the_shipped_missions_exist() -> None:
    names = {p.name for p in shipped()}
    for want in ("4agents.yaml", "9agents.yaml", "16agents.yaml", "buildings.yaml", "aoi-altitude.yaml",
                 "id-altitude.yaml", "volume.yaml", "planar-2d.yaml"):
        assert want in names


@pytest.mark.parametrize("path", shipped(), ids=lambda p: p.name)
def test_shipped_missions_are_valid(path: Path) -> None:
    m = load_mission(path)
    assert m.sha256 and len(m.sha256) == 64
    assert m.n_agents == len(m.agent_list())
    assert path.read_text().lstrip().startswith("#"), "missions are commented for users"


def thesis_start(n: int) -> list[list[float]]:
    return [a.start for a in parse_mission(thesis_raw(n)).agent_list()]


def test_thesis_start_grid() -> None:
    s = thesis_start(9)
    xs = sorted({p[0] for p in s})
    ys = sorted({p[1] for p in s})
    assert xs == [75, 100, 125] and ys == [0, 12.5, 25] and all(p[2] == 0 for p in s)


def _set(path: str, value: Any) -> Callable[[dict[str, Any]], None]:
    def f(raw: dict[str, Any]) -> None:
        obj = raw
        parts = path.split(".")
        for p in parts[:-1]:
            obj = obj[int(p)] if p.isdigit() else obj.setdefault(p, {})
        last = parts[-1]
        if value is _DELETE:
            del obj[last]
        else:
            obj[int(last) if last.isdigit() else last] = value

    return f


_DELETE = object()

EXPLICIT = [
    {"id": 1, "start": [75, 0, 0]},
    {"id": 2, "start": [100, 0, 0]},
    {"id": 3, "start": [125, 0, 0]},
    {"id": 4, "start": [75, 20, 0]},
]

CASES: list[tuple[str, Callable[[dict[str, Any]], None], str]] = [
    ("short-vector", lambda r: r.update(agents=[*EXPLICIT[:3], {"id": 4, "start": [75, 0]}]),
     "agents[3].start: expected 3 numbers, got 2"),
    ("text-in-vector", lambda r: r.update(agents=[*EXPLICIT[:3], {"id": 4, "start": [75, "a", 0]}]),
     "agents[3].start: expected 3 numbers, got a str"),
    ("nan-in-vector", lambda r: r.update(agents=[*EXPLICIT[:3], {"id": 4, "start": [75, float("nan"), 0]}]),
     "agents[3].start: expected 3 finite numbers"),
    ("duplicate-ids", lambda r: r.update(agents=[*EXPLICIT[:3], {"id": 3, "start": [75, 20, 0]}]),
     "agents: duplicate ids [3]"),
    ("too-close", lambda r: r.update(agents=[*EXPLICIT[:3], {"id": 4, "start": [76, 0, 0]}]),
     "are 1.00 m apart, below safety.min_separation_m"),
    ("start-outside-fence", lambda r: r.update(agents=[*EXPLICIT[:3], {"id": 4, "start": [500, 0, 0]}]),
     "agents[3].start: start [500.0, 0.0, 0.0] is outside the geofence"),
    ("start-in-obstacle", lambda r: r.update(obstacles=[{"min": [70, -5, 0], "max": [80, 5, 50]}]),
     "is inside obstacles[0]"),
    ("bad-autopilot", lambda r: r.update(agents=[*EXPLICIT[:3], {"id": 4, "start": [75, 20, 0], "autopilot": "inav"}]),
     "agents[3].autopilot: Input should be 'px4' or 'ardupilot'"),
    ("unknown-field", _set("controller.kk", 3), "controller.kk: unknown field"),
    ("bad-variant", _set("controller.variant", "mbd"), "controller.variant: Input should be 'bc', 'pbc', 'mbc' or 'lloyd'"),
    ("bad-dimension", _set("controller.dimension", 4), "controller.dimension: Input should be 2 or 3"),
    ("k-zero", _set("controller.K", 0), "controller.K: Input should be greater than or equal to 1"),
    ("bad-a0", _set("controller.gains.a0", "fast"), "controller.gains.a0: expected a positive number or 'auto'"),
    ("negative-c0", _set("controller.gains.c0", -1), "controller.gains.c0: Input should be greater than 0"),
    ("bad-lambda", _set("controller.lambda", {"schedule": "cubic"}), "controller.lambda.schedule"),
    ("smoothing-one", _set("controller.smoothing", 1.0), "controller.smoothing: Input should be less than 1"),
    ("cap-zero", _set("controller.step_cap_m", 0), "controller.step_cap_m: Input should be greater than 0"),
    ("iterations-text", _set("controller.iterations", "many"), "controller.iterations: Input should be a valid integer"),
    ("bad-policy", _set("altitude.policy", "high"), "altitude.policy: Input should be 'target' or 'free'"),
    ("target-too-high", _set("altitude.target_m", 300), "altitude.target_m: must lie above the domain floor"),
    ("free-in-2d", lambda r: (r["altitude"].update(policy="free"), r["controller"].update(dimension=2)),
     "altitude.policy: 'free' (volumetric coverage) needs controller.dimension 3"),
    ("id-cap-unknown", _set("altitude.id_caps", [{"ids": [42], "cap_m": 50}]), "altitude.id_caps[0].ids: no agent has id [42]"),
    ("aoi-cap-vector", _set("altitude.aoi_caps", [{"min": [0, 0, 0], "max": [10, 10], "cap_m": 50}]),
     "altitude.aoi_caps[0].min: expected 2 numbers, got 3"),
    ("inverted-domain", _set("domain", {"min": [0, 0, 0], "max": [200, -5, 200]}), "domain: min must be below max"),
    ("inverted-obstacle", _set("obstacles", [{"min": [10, 10, 10], "max": [5, 20, 20]}]), "obstacles[0]: min must be below max"),
    ("negative-density", _set("density.boxes", [{"min": [0, 0, 0], "max": [9, 9, 9], "weight": -2}]),
     "density.boxes[0].weight: Input should be greater than or equal to 0"),
    ("missing-domain", _set("domain", _DELETE), "domain: required field is missing"),
    ("bad-end-action", _set("end_action", "crash"), "end_action: Input should be 'land', 'hold' or 'rtl'"),
    ("setpoint-rate", _set("timing.setpoint_rate_hz", 1), "timing.setpoint_rate_hz: Input should be greater than or equal to 2"),
    ("fence-margin", _set("safety.geofence_margin_m", 500), "safety.geofence_margin_m: leaves no room"),
    ("wrong-version", _set("fileversion", 2), "fileversion: expected 1, got 2"),
    ("missing-version", _set("fileversion", _DELETE), "fileversion: required field is missing"),
    ("count-zero", _set("agents.count", 0), "agents.count: Input should be greater than or equal to 1"),
]


@pytest.mark.parametrize("name,mutate,expect", CASES, ids=[c[0] for c in CASES])
def test_invalid_missions_name_the_field_and_value(name: str, mutate: Callable[[dict[str, Any]], None], expect: str) -> None:
    raw = copy.deepcopy(thesis_raw(4))
    mutate(raw)
    with pytest.raises(MissionError) as info:
        parse_mission(raw, source="m.yaml")
    lines = info.value.problems
    assert any(expect in line for line in lines), lines
    assert all("\n" not in line for line in lines)


def test_many_problems_one_line_each() -> None:
    raw = thesis_raw(4)
    raw["controller"].update(K=0, variant="x", smoothing=2)
    raw["end_action"] = "boom"
    with pytest.raises(MissionError) as info:
        parse_mission(raw)
    assert len(info.value.problems) == 4


@pytest.mark.parametrize(
    "text,expect",
    [
        ("fileversion: 1\ndomain: {min: [0,0,0], max: [1,1,1]\n", "YAML syntax error"),
        ("- just\n- a list\n", "(top level): expected a mapping of fields"),
        ("", "(top level): expected a mapping"),
        ("\x00\x01binary", "YAML syntax error"),
    ],
)
def test_broken_files(tmp_path: Path, text: str, expect: str) -> None:
    p = tmp_path / "m.yaml"
    p.write_text(text)
    with pytest.raises(MissionError) as info:
        load_mission(p)
    assert any(expect in line for line in info.value.problems), info.value.problems


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(MissionError, match="cannot read the file"):
        load_mission(tmp_path / "nope.yaml")


def test_schema_is_json_schema_with_descriptions() -> None:
    s = mission_schema()
    assert s["type"] == "object"
    assert "agents" in s["properties"] and "fileversion" in s["required"]
    ctrl = s["$defs"]["ControllerSpec"]["properties"]
    assert "lambda" in ctrl and "description" in ctrl["K"]


def test_round_trip_through_yaml(tmp_path: Path) -> None:
    m = load_mission(MISSIONS / "9agents.yaml")
    dumped = m.model_dump(by_alias=True, exclude={"source", "sha256"})
    p = tmp_path / "copy.yaml"
    p.write_text(yaml.safe_dump(dumped))
    m2 = load_mission(p)
    assert m2.model_dump() == m.model_dump()


@pytest.mark.parametrize("path", shipped(), ids=lambda p: p.name)
def test_shipped_missions_plan_safely(path: Path) -> None:
    """Every shipped mission, shortened, with two seeds: no rule is ever broken."""
    from mbc_gcs.planner import run_plan

    raw = yaml.safe_load(path.read_text())
    raw["controller"]["iterations"] = 70
    if raw.get("altitude", {}).get("policy") == "free":
        raw["controller"]["grid_m"] = 10.0
    m = parse_mission(raw, source=str(path))
    for seed in (0, 1):
        r = run_plan(m, seed=seed, reference=False).metrics
        assert r["separation_violations"] == 0
        assert r["obstacle_violations"] == 0
        assert r["geofence_violations"] == 0
        assert r["min_separation_m"] >= m.safety.min_separation_m - 1e-9
