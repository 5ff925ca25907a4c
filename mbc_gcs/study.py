"""Studies: one mission run many times over a grid of its fields (``mbc-gcs sweep``).

A study file names a base mission, the kind of run (``plan``, or ``dry-run``: a whole simulated
flight), a grid of values per field (every combination is a run) and fixed overrides::

    fileversion: 1
    name: scaling
    base: ../missions/9agents.yaml      # relative to the study file
    runs: plan
    grid:
      agents.count: [4, 9, 16]
      controller.variant: [bc, pbc, mbc, lloyd]
      controller.seed: {range: [0, 5]}  # 0, 1, 2, 3, 4
    set:
      controller.iterations: 500

Any mission field is an axis by its dotted path; ``sim.*`` axes and overrides (packet_loss, wind,
gusts, noise, speedup) shape a dry run's simulated vehicles. Several fields that change together
(a team size and its start layout) are one axis with ``zip``::

    grid:
      zip:
        agents.count: [4, 100]
        agents.layout.x: [[75, 125], [0, 200]]

Pure: :func:`load_study` reads and validates the file and every run's mission before anything
runs, and names the axis, the value and the mission field of each problem. A run's identity is
the hash of what it runs (its kind, its whole mission, its simulator settings): ``--resume`` skips
runs whose hash already has a result.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from .mission import MissionError, _format_errors, _short, derive, load_mission, read_yaml

__all__ = ("SIM_FIELDS", "Run", "Study", "StudyError", "StudySpec", "load_study", "parse_study", "run_hash", "select_runs", "study_schema")

SIM_FIELDS: dict[str, str] = {
    "packet_loss": "share of packets each simulated vehicle loses, both ways (0 to 0.9)",
    "wind": "mean wind [m/s, NED], three numbers",
    "gusts": "gust standard deviation [m/s]",
    "noise": "position noise standard deviation [m]",
    "speedup": "simulation speed-up over real time (default 25)",
}
"""What ``sim.*`` sets in a dry-run study (``mbc-gcs fly --dry-run`` options)."""

MAX_RUNS = 100_000
"""A study larger than this is refused (a typo in a range, most likely)."""

HASH_VERSION = 1


class StudyError(Exception):
    """A study file that cannot be used; ``problems`` has one line per problem."""

    def __init__(self, source: str, problems: list[str]) -> None:
        self.source = source
        self.problems = problems
        super().__init__(f"{source}: " + "; ".join(problems))


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class RangeAxis(_Model):
    """Integers as Python's range: [start, stop] or [start, stop, step] (stop excluded)."""

    range: list[int] = Field(min_length=2, max_length=3)

    @field_validator("range")
    @classmethod
    def _step(cls, v: list[int]) -> list[int]:
        if len(v) == 3 and v[2] == 0:
            raise ValueError("the step of a range cannot be 0")
        if not list(range(*v)):
            raise ValueError(f"range {v} is empty")
        return v

    def values(self) -> list[Any]:
        return list(range(*self.range))


class LinspaceAxis(_Model):
    """Evenly spaced numbers: [first, last, count] (both ends included)."""

    linspace: list[float] = Field(min_length=3, max_length=3)

    @field_validator("linspace")
    @classmethod
    def _count(cls, v: list[float]) -> list[float]:
        if not all(math.isfinite(x) for x in v):
            raise ValueError("linspace needs finite numbers")
        if v[2] < 1 or v[2] != int(v[2]):
            raise ValueError("the count of a linspace is a whole number >= 1")
        return v

    def values(self) -> list[Any]:
        a, b, n = self.linspace[0], self.linspace[1], int(self.linspace[2])
        return [a] if n == 1 else [a + (b - a) * k / (n - 1) for k in range(n)]


Axis = list[Any] | RangeAxis | LinspaceAxis


class StudySpec(_Model):
    """A study file (``fileversion: 1``)."""

    fileversion: int = Field(description="The format's version: 1.")
    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$", description="Names the output folder (sweeps/<name>/).")
    description: str | None = Field(None, description="Free text.")
    base: str = Field(description="The mission every run derives from (a path relative to the study file).")
    runs: Literal["plan", "dry-run"] = Field(
        "plan", description="plan: the controller offline (mbc-gcs plan); dry-run: a whole simulated flight (mbc-gcs fly --dry-run).")
    grid: dict[str, Any] = Field(
        default_factory=dict,
        description="Axes: a mission field's dotted path (or sim.<field>) to a list of values, {range: [start, stop(, step)]} or "
                    "{linspace: [first, last, count]}; 'zip' maps several fields to lists of one length that change together.")
    set: dict[str, Any] = Field(default_factory=dict, description="Fixed overrides for every run (dotted paths, as the grid).")
    reference: bool = Field(False, description="plan runs: also run the capped Lloyd reference (its metrics, slower).")
    timeout_s: float = Field(3600.0, gt=0, description="A run taking longer than this [s] is a failed run.")

    @field_validator("fileversion")
    @classmethod
    def _version(cls, v: int) -> int:
        if v != 1:
            raise ValueError(f"this program reads study fileversion 1, not {v}")
        return v


@dataclass(frozen=True)
class Run:
    """One run of a study: its grid values, its validated mission (as file data), its simulator."""

    index: int
    values: dict[str, Any]
    """Every grid axis's value (zip axes by each of their fields)."""
    mission: dict[str, Any]
    """The derived mission's data, as a mission file would hold it (validated)."""
    sim: dict[str, Any]
    """Dry runs: the simulator settings (``SIM_FIELDS``)."""
    kind: str
    reference: bool
    timeout_s: float
    key: str
    """Hash of what the run runs (kind, mission, simulator): the same run has the same key."""

    def task(self) -> dict[str, Any]:
        """What a worker needs (plain data: it crosses process and machine boundaries)."""
        return {"index": self.index, "values": self.values, "mission": self.mission, "sim": self.sim, "kind": self.kind,
                "reference": self.reference, "timeout_s": self.timeout_s, "key": self.key}


@dataclass
class Study:
    spec: StudySpec
    source: str
    base_path: Path
    runs: list[Run] = field(default_factory=list)
    axes: list[str] = field(default_factory=list)
    """The grid's fields in file order (zip fields one by one): the result table's first columns."""


def run_hash(kind: str, mission: dict[str, Any], sim: dict[str, Any], reference: bool) -> str:
    blob = json.dumps({"v": HASH_VERSION, "kind": kind, "mission": mission, "sim": sim, "reference": reference},
                      sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _axis_values(name: str, spec: Any, problems: list[str]) -> list[Any] | None:
    try:
        if isinstance(spec, dict) and "range" in spec:
            return RangeAxis.model_validate(spec).values()
        if isinstance(spec, dict) and "linspace" in spec:
            return LinspaceAxis.model_validate(spec).values()
    except ValidationError as err:
        problems.extend(f"grid.{name}.{line}" for line in _format_errors(err))
        return None
    if not isinstance(spec, list) or not spec:
        problems.append(f"grid.{name}: expected a non-empty list of values, {{range: [start, stop]}} or {{linspace: [first, last, count]}}"
                        f" (got {_short(spec)})")
        return None
    return list(spec)


def _check_sim(path: str, value: Any, where: str, problems: list[str]) -> None:
    key = path.split(".", 1)[1] if "." in path else ""
    if key not in SIM_FIELDS:
        problems.append(f"{where}: unknown simulator field {path!r} (sim.{', sim.'.join(SIM_FIELDS)})")
        return
    ok = True
    if key == "wind":
        ok = isinstance(value, list) and len(value) == 3 and all(_finite(v) for v in value)
    elif key == "packet_loss":
        ok = _finite(value) and 0.0 <= float(value) <= 0.9
    elif key == "speedup":
        ok = _finite(value) and float(value) > 0
    else:
        ok = _finite(value) and float(value) >= 0
    if not ok:
        problems.append(f"{where}: {path} is the {SIM_FIELDS[key]} (got {_short(value)})")


def _finite(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def parse_study(raw: Any, source: str, base_dir: Path) -> Study:
    """Validate study data and expand it into runs, every run's mission validated.

    Raises:
        StudyError: one line per problem (the axis, its value, the mission field).
    """
    if not isinstance(raw, dict):
        raise StudyError(source, [f"(top level): expected a mapping of fields, got {_short(raw)}"])
    if "fileversion" not in raw:
        raise StudyError(source, ["fileversion: required field is missing (this format: fileversion: 1)"])
    try:
        spec = StudySpec.model_validate(raw)
    except ValidationError as err:
        raise StudyError(source, _format_errors(err)) from None
    base_path = (base_dir / spec.base).resolve()
    try:
        base = load_mission(base_path)
    except MissionError as err:
        raise StudyError(source, [f"base: {spec.base}: {p}" for p in err.problems]) from None

    problems: list[str] = []
    # the axes: (fields, list of value tuples)
    axes: list[tuple[list[str], list[tuple[Any, ...]]]] = []
    for name, spec_values in spec.grid.items():
        if name == "zip":
            if not isinstance(spec_values, dict) or not spec_values:
                problems.append(f"grid.zip: expected a mapping of fields to lists of one length (got {_short(spec_values)})")
                continue
            cols = {k: _axis_values(f"zip.{k}", v, problems) for k, v in spec_values.items()}
            if any(c is None for c in cols.values()):
                continue
            lengths = {k: len(c) for k, c in cols.items() if c is not None}
            if len(set(lengths.values())) > 1:
                problems.append(f"grid.zip: the lists change together, so they need one length (got {lengths})")
                continue
            fields = list(cols)
            axes.append((fields, [tuple(c[i] for c in cols.values() if c is not None) for i in range(next(iter(lengths.values())))]))
        else:
            vals = _axis_values(name, spec_values, problems)
            if vals is not None:
                axes.append(([name], [(v,) for v in vals]))
    fields = [f for fs, _ in axes for f in fs]
    for f in fields:
        if fields.count(f) > 1:
            problems.append(f"grid: {f} is on two axes")
            break
    for f in fields:
        if f in spec.set:
            problems.append(f"set.{f}: also a grid axis (one or the other)")
    sims = [f for f in fields + list(spec.set) if f.startswith("sim.")]
    if sims and spec.runs != "dry-run":
        problems.append(f"{sims[0]}: simulator fields shape dry runs only (runs: dry-run)")
    for f, v in spec.set.items():
        if f.startswith("sim."):
            _check_sim(f, v, f"set.{f}", problems)
    for fs, rows in axes:
        for f in fs:
            if f.startswith("sim."):
                for row in rows:
                    _check_sim(f, row[fs.index(f)], f"grid.{f} = {_short(row[fs.index(f)])}", problems)
    if problems:
        raise StudyError(source, problems)
    total = math.prod(len(rows) for _, rows in axes) if axes else 1
    if total > MAX_RUNS:
        raise StudyError(source, [f"grid: {total} runs (at most {MAX_RUNS}); check the ranges"])

    study = Study(spec=spec, source=source, base_path=base_path, axes=fields)
    fixed_mission = {k: v for k, v in spec.set.items() if not k.startswith("sim.")}
    fixed_sim = {k.split(".", 1)[1]: v for k, v in spec.set.items() if k.startswith("sim.")}
    seen_problems: set[str] = set()
    for index, combo in enumerate(itertools.product(*[rows for _, rows in axes])):
        values: dict[str, Any] = {}
        for (fs, _), row in zip(axes, combo):
            values.update(zip(fs, row))
        overrides = {**fixed_mission, **{k: v for k, v in values.items() if not k.startswith("sim.")}}
        sim = {**fixed_sim, **{k.split(".", 1)[1]: v for k, v in values.items() if k.startswith("sim.")}}
        try:
            m = derive(base, copy.deepcopy(overrides))
        except MissionError as err:
            what = ", ".join(f"{k} = {_short(v)}" for k, v in values.items()) or "the fixed overrides"
            for p in err.problems:
                line = f"run {index} ({what}): {p}"
                key = p + "|" + ",".join(k for k in values)
                if key not in seen_problems and len(problems) < 20:
                    seen_problems.add(key)
                    problems.append(line)
            continue
        data = copy.deepcopy(m._raw)  # the base file's data with the overrides: what `plan` of that file would read
        study.runs.append(Run(index=index, values=values, mission=data, sim=sim, kind=spec.runs, reference=spec.reference,
                              timeout_s=spec.timeout_s, key=run_hash(spec.runs, data, sim, spec.reference)))
    if problems:
        raise StudyError(source, problems)
    return study


def select_runs(study: Study, only: Sequence[str]) -> list[Run]:
    """The runs matching every ``AXIS=V1[,V2...]`` of ``only`` (values read as YAML scalars).

    Raises:
        StudyError: an item is not AXIS=VALUES, names no axis of the grid, or no run matches.
    """
    runs = list(study.runs)
    for item in only:
        axis, eq, values = item.partition("=")
        axis = axis.strip()
        if not eq or not axis or not values.strip():
            raise StudyError("--only", [f"{item!r}: expected AXIS=VALUE[,VALUE...], for example controller.seed=0,1"])
        if axis not in study.axes:
            raise StudyError("--only", [f"{item!r}: {axis} is not an axis of this study's grid (axes: {', '.join(study.axes) or 'none'})"])
        wanted = []
        for text in values.split(","):
            try:
                wanted.append(yaml.safe_load(text.strip()))
            except yaml.YAMLError:
                wanted.append(text.strip())
        runs = [r for r in runs if any(_same(r.values.get(axis), w) for w in wanted)]
    if not runs:
        raise StudyError("--only", [f"{' '.join(only)}: no run of the study has these values"])
    return runs


def _same(value: Any, wanted: Any) -> bool:
    if isinstance(value, bool) or isinstance(wanted, bool):
        return value is wanted
    if isinstance(value, int | float) and isinstance(wanted, int | float):
        return float(value) == float(wanted)
    return value == wanted or str(value) == str(wanted)


def load_study(path: str | Path) -> Study:
    """Read, validate and expand a study file.

    Raises:
        StudyError: the file cannot be read, is not YAML, or a run's mission is not valid.
    """
    path = Path(path)
    _, raw = read_yaml(path, StudyError)
    return parse_study(raw, str(path), path.resolve().parent)


def study_schema() -> dict[str, Any]:
    """The JSON schema of study files (for editors)."""
    schema = StudySpec.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "mbc-gcs study (fileversion 1)"
    return schema
