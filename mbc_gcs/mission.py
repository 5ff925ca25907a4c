"""Mission files: typed models, loading and validation with one clear line per problem.

A mission is a YAML file with ``fileversion: 1``. Coordinates are ENU metres from the mission
origin (x east, y north, z up). :func:`load_mission` returns a validated :class:`Mission` or raises
:class:`MissionError`, whose ``problems`` each name the field path and the bad value, for example
``agents[3].start: expected 3 numbers, got 2 ([75, 0])``.
"""

from __future__ import annotations

import copy
import hashlib
import math
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    ModelWrapValidatorHandler,
    PrivateAttr,
    Tag,
    ValidationError,
    field_validator,
    model_validator,
)

__all__ = (
    "broadcast_problems",
    "AgentSpec",
    "AgentsCount",
    "AltitudeSpec",
    "AoiCap",
    "BoxSpec",
    "ControllerSpec",
    "DensityBox",
    "DensitySpec",
    "GainsSpec",
    "IdCap",
    "LookaheadSpec",
    "Mission",
    "MissionError",
    "ObstacleSpec",
    "SafetySpec",
    "TimingSpec",
    "GEODESIC_SIZE_LIMIT",
    "VARIANT_DEFAULTS",
    "derive",
    "flown_lookahead",
    "load_mission",
    "read_yaml",
    "mission_schema",
    "parse_mission",
)

FILEVERSION = 1


def _vector(n: int) -> Any:
    def check(value: Any) -> Any:
        if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
            raise ValueError(f"expected {n} numbers, got {type(value).__name__}")
        if len(value) != n:
            raise ValueError(f"expected {n} numbers, got {len(value)}")
        out = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"expected {n} numbers, got a {type(v).__name__} ({v!r})")
            if not math.isfinite(float(v)):
                raise ValueError(f"expected {n} finite numbers, got {v!r}")
            out.append(float(v))
        return out

    return BeforeValidator(check)


Vec3 = Annotated[list[float], _vector(3), Field(json_schema_extra={"minItems": 3, "maxItems": 3})]
"""Three numbers [m]: east, north, up."""
Vec2 = Annotated[list[float], _vector(2), Field(json_schema_extra={"minItems": 2, "maxItems": 2})]
"""Two numbers [m]: east, north."""


Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_default=True)


class BoxSpec(_Model):
    """An axis-aligned box in mission ENU metres."""

    min: Vec3
    """Lower corner [m]."""
    max: Vec3
    """Upper corner [m]."""


class DensityBox(BoxSpec):
    """A weighted box: an area of interest with more (or less) density than elsewhere. Under
    altitude.policy target, J covers the ground plane and only the box's x, y footprint counts
    (its z range is ignored); under policy free, J covers the volume and the z range counts."""

    weight: NonNegative = Field(description="Density inside the box (elsewhere: density.default).")
    name: str | None = None


class DensitySpec(_Model):
    """The density phi of the coverage objective."""

    default: Positive = Field(1.0, description="Density outside every box.")
    boxes: list[DensityBox] = Field(
        default_factory=list, description="Weighted boxes; later boxes override earlier ones."
    )


class ObstacleSpec(BoxSpec):
    """A static obstacle (a building): a prohibited box agents never enter."""

    name: str | None = None


def _check_url(url: str) -> None:
    """A link URL the ground station can open (scheme, host, port, serial device form)."""
    from .link import LinkError, parse_url

    try:
        parse_url(url)
    except LinkError as e:
        raise ValueError(str(e)) from None


class AgentSpec(_Model):
    """One agent, listed explicitly."""

    id: int = Field(ge=1, le=65535, description="Agent id; also the default MAVLink system id (flying needs ids 1-250).")
    start: Vec3 = Field(description="Start position [m] (ENU from the mission origin).")
    url: str | None = Field(None, description="Connection URL used when flying (udp://, tcp://...).")
    autopilot: Literal["px4", "ardupilot"] = "px4"
    backend: Literal["mavlink", "mavsdk"] = Field(
        "mavlink", description="How the ground station talks to it: pymavlink (mavlink) or MAVSDK-Python (mavsdk, PX4 only).")

    @model_validator(mode="after")
    def _mavsdk_is_px4(self) -> AgentSpec:
        if self.backend == "mavsdk" and self.autopilot != "px4":
            raise ValueError("backend mavsdk flies PX4 vehicles only (use backend: mavlink for ArduPilot)")
        return self

    @field_validator("url")
    @classmethod
    def _url(cls, v: str | None) -> str | None:
        if v is not None:
            _check_url(v)
        return v


class GridLayout(_Model):
    """Start positions on a regular grid spanning x and y ranges at altitude z."""

    kind: Literal["grid"] = "grid"
    x: Vec2 = Field(description="[first, last] east coordinate of the grid [m].")
    y: Vec2 = Field(description="[first, last] north coordinate of the grid [m].")
    z: Finite = Field(0.0, description="Start altitude [m].")


class AgentsCount(_Model):
    """A count of agents with a start layout (ids 1..count)."""

    count: int = Field(ge=1, le=4096)
    layout: GridLayout
    autopilot: Literal["px4", "ardupilot"] = "px4"
    backend: Literal["mavlink", "mavsdk"] = Field("mavlink", description="mavlink (pymavlink) or mavsdk (MAVSDK-Python, PX4 only).")
    url_template: str = Field(
        "udp://127.0.0.1:{port}",
        description="Connection URL per agent; {port} = base_port + index, {id} = agent id.",
    )
    base_port: int = Field(14540, ge=1, le=65535)

    @model_validator(mode="after")
    def _mavsdk_is_px4(self) -> AgentsCount:
        if self.backend == "mavsdk" and self.autopilot != "px4":
            raise ValueError("backend mavsdk flies PX4 vehicles only (use backend: mavlink for ArduPilot)")
        return self

    @model_validator(mode="after")
    def _urls(self) -> AgentsCount:
        for i in range(self.count):
            try:
                url = self.url_template.format(port=self.base_port + i, id=i + 1, index=i)
            except (KeyError, IndexError, ValueError) as e:
                raise ValueError(f"url_template {self.url_template!r}: use {{port}}, {{id}} or {{index}} ({e})") from None
            try:
                _check_url(url)
            except ValueError as e:
                raise ValueError(f"agent {i + 1}: {e}") from None
        return self


def _auto_or_positive(value: Any) -> Any:
    if value == "auto":
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ValueError(f"expected a positive number or 'auto', got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"expected a finite number, got {value!r}")
    return value


def _agents_kind(value: Any) -> str:
    return "list" if isinstance(value, list) else "count"


class GainsSpec(_Model):
    """SPSA gains: a(t) = a0 / (t + 1 + A)^alpha, c(t) = c0 / (t + 1)^gamma."""

    a0: Annotated[Positive | Literal["auto"], BeforeValidator(_auto_or_positive)] = Field(
        "auto",
        description="Step gain numerator for the mass-normalised J; 'auto' makes the first step "
        "step_gain times a Lloyd step.",
    )
    step_gain: Positive = Field(1.0, description="With a0: auto, the first step as a fraction of a Lloyd step.")
    c0: Positive = Field(0.05, description="Virtual probe size at t = 0 [m].")
    A: NonNegative = Field(200.0, description="Stability constant of the a(t) decay [iterations].")
    alpha: Annotated[float, Field(ge=0, le=1)] = 0.602
    gamma: Annotated[float, Field(ge=0, le=1)] = 0.101


class LambdaSpec(_Model):
    """Weights lambda^(k) of the K virtual steps."""

    schedule: Literal["flat", "geometric", "linear"] = "flat"
    rho: Annotated[float, Field(gt=0, le=1)] = Field(0.5, description="Ratio for 'geometric'.")


class AnnealSpec(_Model):
    """Gain annealing when J stalls: less than `threshold` relative drop over `window` iterations."""

    window: int = Field(10, ge=1)
    threshold: Annotated[float, Field(ge=0, lt=1)] = 0.005
    factor: Annotated[float, Field(gt=0, le=1)] = 0.8


class LookaheadSpec(_Model):
    """Fly the controller's predicted way straight (central mode): every `every` iterations the
    ground station runs the controller `iterations` iterations ahead from the measured positions
    (a copy of it, on the same J, signs and safety filter; the run itself is not changed), and each
    agent flies in a straight line towards the farthest point of its predicted way that the line
    reaches clear of every obstacle and ceiling, at the speed its caps allow."""

    iterations: int = Field(60, ge=1, le=10_000, description="Iterations predicted ahead.")
    every: int = Field(5, ge=1, le=10_000, description="Iterations between two predictions.")


GEODESIC_SIZE_LIMIT = 60_000_000
"""Most distances (node to cell, node to node) the geodesic metric may keep (8 bytes each: about 0.5 GiB)."""

VARIANT_DEFAULTS: dict[str, dict[str, Any]] = {
    "mbc": {"deadband_m": 0.1, "smoothing": 0.0, "anneal": {}, "lookahead": {},
            "gains": {"step_gain": 1.0, "c0": 0.05, "A": 200.0}},
    "pbc": {"deadband_m": 0.1, "smoothing": 0.9, "anneal": None, "lookahead": None,
            "gains": {"step_gain": 1.0, "c0": 0.05, "A": 200.0}},
    "bc": {"deadband_m": 0.1, "smoothing": 0.8, "anneal": None, "lookahead": None,
           "gains": {"step_gain": 1.0, "c0": 0.05, "A": 200.0}},
    "lloyd": {"deadband_m": 0.1, "smoothing": 0.0, "anneal": {}, "lookahead": None,
              "gains": {"step_gain": 1.0, "c0": 0.05, "A": 200.0}},
}
"""What each variant uses for the controller fields a mission leaves out (the tuning of
docs/algorithm.md, 'Per-variant defaults'). A field the file sets is used as set, for any variant."""


class SpeedLimitsSpec(_Model):
    """What the vehicles can fly [m/s]; an axis left out takes the autopilot's default (PX4 12 / 3 / 1.5,
    ArduCopter 10 / 2.5 / 1.5). A flight lowers each axis to the lowest its vehicles report at preflight
    (PX4 MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN; ArduCopter WP_SPD, WP_SPD_UP, WP_SPD_DN, or
    WPNAV_SPEED, WPNAV_SPEED_UP, WPNAV_SPEED_DN before 4.7), never above the value given here."""

    horizontal_m_s: Positive | None = Field(None, description="Horizontal speed limit [m/s].")
    up_m_s: Positive | None = Field(None, description="Climb rate limit [m/s].")
    down_m_s: Positive | None = Field(None, description="Descent rate limit [m/s].")


class ControllerSpec(_Model):
    """The coverage controller. deadband_m, smoothing, anneal, lookahead and gains.step_gain, c0 and A
    default per variant (VARIANT_DEFAULTS; docs/algorithm.md): a field the file sets is used as set."""

    _defaulted: tuple[str, ...] = PrivateAttr(default=())

    @model_validator(mode="wrap")
    @classmethod
    def _variant_defaults(cls, data: Any, handler: ModelWrapValidatorHandler[ControllerSpec]) -> ControllerSpec:
        if not isinstance(data, dict):
            return handler(data)
        variant = data.get("variant", "mbc")
        table = VARIANT_DEFAULTS.get(variant) if isinstance(variant, str) else None
        if table is None:
            return handler(data)
        filled = dict(data)
        taken: list[str] = []
        for key, value in table.items():
            if key == "gains":
                gains = filled.get("gains", {})
                if isinstance(gains, dict):
                    gains = dict(gains)
                    for gk, gv in value.items():
                        if gk not in gains:
                            gains[gk] = gv
                            taken.append(f"gains.{gk}")
                    filled["gains"] = gains
            elif key not in filled:
                filled[key] = copy.deepcopy(value)
                taken.append(key)
        spec = handler(filled)
        spec._defaulted = tuple(taken)
        return spec

    @property
    def defaulted(self) -> tuple[str, ...]:
        """The per-variant fields the file left out (they hold the variant's defaults)."""
        return self._defaulted

    variant: Literal["bc", "pbc", "mbc", "lloyd"] = "mbc"
    dimension: Literal[2, 3] = Field(
        3,
        description="2: the thesis's 2D baseline (climb first, then planar MBC); 3: 3D MBC "
        "(climb and cover at once, or free volumetric coverage).",
    )
    K: int = Field(20, ge=1, le=1000, description="Virtual steps per iteration (MBC).")
    lambda_: LambdaSpec = Field(default_factory=LambdaSpec, alias="lambda")
    gains: GainsSpec = Field(default_factory=GainsSpec)
    perturbation: Literal["foldover", "hadamard", "rademacher"] = Field(
        "foldover",
        description="Signs of the virtual steps. rademacher: independent random signs (K as "
        "given); hadamard: each agent coordinate gets a distinct, randomly signed column of a "
        "Hadamard matrix (rows in random order), so the cross-talk between agents cancels over the "
        "chain; K becomes the matrix order, the power of two above n N; foldover: the same codes, "
        "each virtual step followed by its reverse, so the chain returns to x(t) every second step "
        "(K = twice the order). Above max_hadamard_k both fall back to rademacher.",
    )
    max_hadamard_k: int = Field(1024, ge=2, le=8192, description="Largest Hadamard order used.")
    iterations: int = Field(500, ge=1, le=1_000_000)
    seed: int = Field(1, ge=0)
    smoothing: Annotated[float, Field(ge=0, lt=1)] = Field(
        0.0, description="Smoothing factor s of an exponential moving average of the gradient step (see "
        "smoothing_mode). Default per variant."
    )
    smoothing_mode: Literal["target", "velocity"] = Field(
        "target",
        description="target: average the goal each step implies (x + u / Lloyd gain), then step "
        "towards it; velocity: v = s v_prev + (1 - s) u (the thesis code).",
    )
    step_cap_m: Positive = Field(5.0, description="Largest step per iteration in any direction [m]; the speed "
                                 "limits times the iteration period cap it per axis as well.")
    speed_limits: SpeedLimitsSpec = Field(
        default_factory=SpeedLimitsSpec,
        description="The vehicles' speed limits per axis [m/s]: every step stays within what they fly in one iteration.")
    grid_m: Positive = Field(2.0, description="Cell size of the grid J is evaluated on [m].")
    anneal: AnnealSpec | None = Field(
        default_factory=AnnealSpec, description="Gain annealing when J stalls (null: off). Default per variant.")
    lookahead: LookaheadSpec | None = Field(
        None,
        description="Fly the controller's predicted way straight (LookaheadSpec; null: fly each iteration's step). "
        "Central mode only: in broadcast mode every agent flies its own step. Default per variant (MBC on).",
    )
    metric: Literal["auto", "euclidean", "geodesic"] = Field(
        "auto",
        description="How J measures distance: euclidean (straight lines, through walls) or geodesic (along "
        "collision-free paths round the obstacles, with the obstacle margin: under altitude policy target those that "
        "reach the target altitude, under policy free every obstacle in the domain, which a path may also fly over). "
        "auto: geodesic when such an obstacle exists (in a volume, unless its distance tables would pass 60 "
        "million entries), else euclidean.",
    )
    mode: Literal["central", "broadcast"] = Field(
        "central",
        description="Flying only. central: the ground station computes every agent's step and streams each its "
        "set-points; broadcast: it sends one message per iteration for the whole fleet (the gains, the K values "
        "sigma, the active set, the targets the safety filter changed) and an agent beside each autopilot "
        "(mbc-gcs agent) computes its own step from it (docs/broadcast.md). MBC and PBC only.",
    )
    relocation: Literal["auto", "on", "off"] = Field(
        "auto",
        description="When J stalls, the ground station may move the one agent whose move lowers J most (checked by "
        "a Lloyd polish, at least 2 %) to where it is needed, along the free way: the way out of the local minima "
        "walls and courtyards make. auto: on under the geodesic metric, off otherwise.",
    )
    deadband_m: NonNegative = Field(
        0.1, description="Steps shorter than this are not flown [m] (a stopping rule; BC's probes always fly). "
        "Default per variant."
    )

    model_config = ConfigDict(extra="forbid", populate_by_name=True)


class AoiCap(_Model):
    """An altitude cap over an area of interest (x, y footprint)."""

    min: Vec2
    max: Vec2
    cap_m: Positive = Field(description="Highest altitude over the area [m].")
    name: str | None = None


class IdCap(_Model):
    """An altitude cap for some agent ids."""

    ids: list[int] = Field(min_length=1)
    cap_m: Positive


class AltitudeSpec(_Model):
    """How altitude enters.

    ``target``: planar coverage of the ground with every agent regulated to a target altitude
    (lowered by the caps); ``free``: volumetric 3D coverage of the domain.
    """

    policy: Literal["target", "free"] = "target"
    target_m: Positive = Field(200.0, description="Target altitude [m] (policy: target).")
    priority: Literal["first", "shared"] = Field(
        "shared",
        description="first: the climb takes the step cap first, xy gets the rest; shared: one "
        "capped 3D step towards (centroid, target altitude).",
    )
    gain: Annotated[float, Field(gt=0, le=1)] = Field(
        0.3, description="Altitude regulator gain b: the climb step is b (z_target - z), capped."
    )
    aoi_caps: list[AoiCap] = Field(default_factory=list)
    id_caps: list[IdCap] = Field(default_factory=list)
    lookahead_m: NonNegative = Field(
        10.0,
        description="An area's cap applies this far outside its border, so agents descend "
        "before they cross it [m].",
    )


class SafetySpec(_Model):
    """Hard limits enforced on every commanded position."""

    min_separation_m: NonNegative = 5.0
    geofence: BoxSpec | None = Field(None, description="Keep-in box; default: the domain.")
    geofence_margin_m: NonNegative = Field(
        2.0, description="Commanded positions stay this far inside the geofence (not below its floor)."
    )
    obstacle_margin_m: NonNegative = Field(2.0, description="Clearance kept from obstacles [m].")


class TimingSpec(_Model):
    """Timing of the closed loop when flying."""

    iteration_period_s: Positive = 1.0
    setpoint_rate_hz: Annotated[float, Field(ge=2, le=100)] = 10.0


class OriginSpec(_Model):
    """The mission origin: where ENU (0, 0, 0) is on Earth."""

    lat_deg: Annotated[float, Field(ge=-90, le=90)] = 47.397742
    lon_deg: Annotated[float, Field(ge=-180, le=180)] = 8.545594
    alt_m: Finite = 488.0


class Mission(_Model):
    """A coverage mission."""

    fileversion: int = Field(description="The format's version: 1.")
    name: str | None = Field(None, description="The mission's name (default: the file's name); names output folders.")
    description: str | None = Field(None, description="Free text.")
    origin: OriginSpec = Field(
        default_factory=OriginSpec, description="Where ENU (0, 0, 0) is on Earth; each vehicle's NED frame is derived from it.")
    domain: BoxSpec = Field(description="The covered box [m, ENU from the origin]: x east, y north, z up.")
    density: DensitySpec = Field(
        default_factory=DensitySpec, description="How much each place counts (uniform unless boxes weight some areas).")
    obstacles: list[ObstacleSpec] = Field(
        default_factory=list, description="Buildings and other no-go boxes [m, ENU]; agents never enter one (plus the margin).")
    agents: Annotated[
        Annotated[AgentsCount, Tag("count")] | Annotated[list[AgentSpec], Tag("list")],
        Discriminator(_agents_kind),
    ] = Field(description="A count with a start layout, or an explicit list of agents.")
    controller: ControllerSpec = Field(
        default_factory=ControllerSpec, description="The coverage controller (BC, PBC, MBC or Lloyd) and its settings.")
    altitude: AltitudeSpec = Field(
        default_factory=AltitudeSpec, description="How altitude enters: planar coverage from a target altitude, or volumetric.")
    safety: SafetySpec = Field(
        default_factory=SafetySpec, description="Hard limits on every commanded position: separation, geofence, obstacle margin.")
    timing: TimingSpec = Field(default_factory=TimingSpec, description="The closed loop's timing when flying.")
    end_action: Literal["land", "hold", "rtl"] = Field("land", description="What every vehicle does after the last iteration.")
    stop_action: Literal["land", "hold", "rtl"] = Field(
        "land", description="What every vehicle does on Ctrl-C / SIGTERM or a stalled controller (after braking).")

    source: str | None = Field(None, exclude=True)
    """Path the mission was read from (not part of the file)."""
    sha256: str | None = Field(None, exclude=True)
    """Hash of the file's bytes (not part of the file)."""
    _raw: dict[str, Any] = PrivateAttr(default_factory=dict)
    _overrides: dict[str, Any] = PrivateAttr(default_factory=dict)

    @property
    def overrides(self) -> dict[str, Any]:
        """The dotted-path changes :func:`derive` made to the file's mission (empty for the file)."""
        return dict(self._overrides)

    @field_validator("fileversion")
    @classmethod
    def _version(cls, v: int) -> int:
        if v != FILEVERSION:
            raise ValueError(f"expected {FILEVERSION}, got {v}")
        return v

    # -- derived views -----------------------------------------------------------------------
    def agent_list(self) -> list[AgentSpec]:
        """Every agent with id, start, URL and autopilot, in file order."""
        if isinstance(self.agents, list):
            return list(self.agents)
        spec = self.agents
        lay = spec.layout
        starts = grid_layout(spec.count, lay.x, lay.y, lay.z)
        out = []
        for i, start in enumerate(starts):
            url = spec.url_template.format(port=spec.base_port + i, id=i + 1, index=i)
            out.append(AgentSpec(id=i + 1, start=list(start), url=url, autopilot=spec.autopilot, backend=spec.backend))
        return out

    @property
    def n_agents(self) -> int:
        """Number of agents."""
        return len(self.agents) if isinstance(self.agents, list) else self.agents.count

    def blocking_obstacles(self) -> list[ObstacleSpec]:
        """The obstacles coverage paths go round. Policy target: those that reach the target
        altitude (no agent can hover over them, so their footprint is not covered either).
        Policy free: every obstacle inside the domain (a path may go over a low one)."""
        if self.altitude.policy != "target":
            lo, hi = self.domain.min, self.domain.max
            return [o for o in self.obstacles if all(o.min[k] < hi[k] and o.max[k] > lo[k] for k in range(3))]
        return [o for o in self.obstacles if o.max[2] >= self.altitude.target_m]

    def geodesic_size(self) -> int:
        """How many distances the geodesic metric would keep, node to cell and node to node: its
        memory is 8 bytes each (in space, nodes along every edge of every blocking obstacle)."""
        import numpy as np

        from .geodesic import box_nodes

        cells = 1
        dims = 2 if self.altitude.policy == "target" else 3
        g = self.safety.obstacle_margin_m
        grid_m = self.controller.grid_m
        for k in range(dims):
            cells *= max(1, int(round((self.domain.max[k] - self.domain.min[k]) / grid_m)))
        # the nodes the grid's geodesic would place (before those outside the field are dropped)
        nodes = sum(len(box_nodes(np.array(o.min[:dims]) - g, np.array(o.max[:dims]) + g, grid_m))
                    for o in self.blocking_obstacles())
        return nodes * (cells + nodes)

    @property
    def metric(self) -> str:
        """The distance J measures: ``controller.metric`` with ``auto`` resolved (geodesic where
        an obstacle blocks the paths, unless in a volume it would take more than
        GEODESIC_SIZE_LIMIT distances: then straight lines)."""
        want = self.controller.metric
        if want == "auto":
            if not self.blocking_obstacles() or self.geodesic_size() > GEODESIC_SIZE_LIMIT:
                return "euclidean"
            return "geodesic"
        return want

    @property
    def relocation(self) -> bool:
        """Whether the engine relocates agents out of local minima (``controller.relocation``
        with ``auto`` resolved: on under the geodesic metric)."""
        want = self.controller.relocation
        if want == "auto":
            return self.metric == "geodesic"
        return want == "on"

    @property
    def display_name(self) -> str:
        """The mission's name, or its file's stem."""
        if self.name:
            return self.name
        return Path(self.source).stem if self.source else "mission"

    def geofence_box(self) -> BoxSpec:
        """The keep-in box (the domain unless the file sets one)."""
        return self.safety.geofence or self.domain


def grid_layout(
    count: int, xr: list[float], yr: list[float], z: float
) -> list[tuple[float, float, float]]:
    """Start positions for ``count`` agents on a near-square grid over x and y ranges.

    Columns along x, rows along y; ``ceil(sqrt(count))`` columns. For 9 agents over x 75-125 and
    y 0-25 this is the thesis's 3 x 3 start grid.
    """
    cols = max(1, math.ceil(math.sqrt(count)))
    rows = max(1, math.ceil(count / cols))

    def spaced(r: list[float], k: int) -> list[float]:
        if k == 1:
            return [0.5 * (r[0] + r[1])]
        return [r[0] + (r[1] - r[0]) * j / (k - 1) for j in range(k)]

    xs = spaced(xr, cols)
    ys = spaced(yr, rows)
    out = []
    for j in range(count):
        out.append((xs[j % cols], ys[j // cols], z))
    return out


class MissionError(Exception):
    """A mission file that cannot be used; ``problems`` has one line per problem."""

    def __init__(self, source: str, problems: list[str]) -> None:
        self.source = source
        self.problems = problems
        super().__init__(f"{source}: " + "; ".join(problems))


def _loc_path(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def _short(value: Any) -> str:
    text = repr(value) if not isinstance(value, (list, dict)) else yaml.safe_dump(
        value, default_flow_style=True, width=1_000_000
    ).strip()
    return text if len(text) <= 60 else text[:57] + "..."


def _format_errors(err: ValidationError) -> list[str]:
    lines: list[str] = []
    seen: set[str] = set()
    for e in err.errors(include_url=False):
        loc = tuple(e["loc"])
        if len(loc) >= 2 and loc[0] == "agents" and loc[1] in _UNION_TAGS:
            loc = loc[:1] + loc[2:]
        path = _loc_path(loc)
        msg = str(e["msg"])
        for prefix in ("Value error, ", "Assertion failed, "):
            if msg.startswith(prefix):
                msg = msg[len(prefix) :]
        etype = e["type"]
        if etype == "extra_forbidden":
            msg = "unknown field"
        elif etype == "missing":
            msg = "required field is missing"
        line = f"{path}: {msg}"
        if etype not in ("missing",) and "input" in e and not msg.startswith("expected"):
            line += f" (got {_short(e['input'])})"
        elif msg.startswith("expected") and "input" in e and repr(e["input"]) not in msg:
            line += f" ({_short(e['input'])})"
        if line not in seen:
            seen.add(line)
            lines.append(line)
    return lines


_UNION_TAGS = {"count", "list"}


def flown_lookahead(m: Mission, mode: str | None = None) -> LookaheadSpec | None:
    """The lookahead a flight in ``mode`` (default the mission's ``controller.mode``) flies:
    ``controller.lookahead`` in central mode; None in broadcast mode, where every agent flies
    its own step."""
    return m.controller.lookahead if (mode or m.controller.mode) == "central" else None


def broadcast_problems(m: Mission, mode: str | None = None) -> list[str]:
    """Why the mission cannot fly in broadcast mode (``mode``, default its own), if it cannot."""
    if (mode or m.controller.mode) != "broadcast":
        return []
    p = []
    if m.controller.variant not in ("mbc", "pbc"):
        p.append(f"controller.mode: broadcast needs variant mbc or pbc (BC probes with the vehicles themselves, "
                 f"Lloyd needs every agent's cell); the variant is {m.controller.variant}")
    mavsdk = [a.id for a in m.agent_list() if a.backend == "mavsdk"]
    if mavsdk:
        p.append(f"controller.mode: broadcast needs backend mavlink (the agent relays MAVLink frames; agents "
                 f"{', '.join(map(str, mavsdk[:10]))} use mavsdk)")
    if any(a.id > 255 for a in m.agent_list()):
        p.append("controller.mode: broadcast carries agent ids 1-255")
    return p


def _semantic_problems(m: Mission) -> list[str]:
    """Checks that need the whole mission: geometry, ids, starts, caps."""
    p: list[str] = []
    if m.controller.variant == "bc" and m.controller.lookahead is not None:
        p.append("controller.lookahead: BC probes with the vehicles themselves, so they fly each iteration's step; "
                 "remove lookahead (null) or use mbc, pbc or lloyd")
    if m.controller.metric == "geodesic" and m.geodesic_size() > GEODESIC_SIZE_LIMIT:
        size = m.geodesic_size()
        p.append(f"controller.metric: geodesic would keep {size / 1e6:.0f} million distances, node to cell and node to node "
                 f"({size * 8 / 2**30:.1f} GiB; the limit is {GEODESIC_SIZE_LIMIT / 1e6:.0f} million): raise "
                 "controller.grid_m, use fewer obstacles, or use euclidean")

    def box_ok(path: str, b: BoxSpec | AoiCap) -> bool:
        bad = [i for i in range(len(b.min)) if not b.min[i] < b.max[i]]
        if bad:
            p.append(f"{path}: min must be below max on every axis (min {b.min}, max {b.max})")
            return False
        return True

    dom_ok = box_ok("domain", m.domain)
    for i, b in enumerate(m.density.boxes):
        box_ok(f"density.boxes[{i}]", b)
    for i, o in enumerate(m.obstacles):
        box_ok(f"obstacles[{i}]", o)
    for i, a in enumerate(m.altitude.aoi_caps):
        box_ok(f"altitude.aoi_caps[{i}]", a)
    fence = m.geofence_box()
    fence_ok = box_ok("safety.geofence", fence) if m.safety.geofence else dom_ok
    if not dom_ok or not fence_ok:
        return p
    c = m.controller
    p.extend(broadcast_problems(m))
    if m.altitude.policy == "free" and c.dimension == 2:
        p.append("altitude.policy: 'free' (volumetric coverage) needs controller.dimension 3 (got 2)")
    if m.altitude.policy == "target":
        t = m.altitude.target_m
        top = min(m.domain.max[2], fence.max[2] - m.safety.geofence_margin_m)
        if not (m.domain.min[2] < t <= top):
            p.append(
                f"altitude.target_m: must lie above the domain floor and at most {top:g} m "
                f"(domain top, less the geofence margin), got {t:g}"
            )
    m_fence = m.safety.geofence_margin_m
    for k in range(3):
        width = fence.max[k] - fence.min[k] - (2 * m_fence if k < 2 else m_fence)
        if width <= 0:
            p.append(f"safety.geofence_margin_m: leaves no room inside the geofence ({m_fence:g} m)")
            break
    # ids
    agents = m.agent_list()
    ids = [a.id for a in agents]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        p.append(f"agents: duplicate ids {dup}")
    for i, agent in enumerate(agents):
        s = agent.start
        path = f"agents[{i}].start" if isinstance(m.agents, list) else f"agents.layout (agent {agent.id})"
        inside = all(fence.min[k] <= s[k] <= fence.max[k] for k in range(3))
        if not inside:
            p.append(f"{path}: start {s} is outside the geofence {fence.min}..{fence.max}")
        for j, o in enumerate(m.obstacles):
            if all(o.min[k] <= s[k] <= o.max[k] for k in range(3)):
                p.append(f"{path}: start {s} is inside obstacles[{j}]")
    d_s = m.safety.min_separation_m
    for i in range(len(agents)):
        for j in range(i + 1, len(agents)):
            d = math.dist(agents[i].start, agents[j].start)
            if d < d_s:
                p.append(
                    f"agents: starts of ids {agents[i].id} and {agents[j].id} are {d:.2f} m apart, "
                    f"below safety.min_separation_m {d_s:g}"
                )
                if len(p) > 40:
                    return p
    known = set(ids)
    for i, cap in enumerate(m.altitude.id_caps):
        unknown = [x for x in cap.ids if x not in known]
        if unknown:
            p.append(f"altitude.id_caps[{i}].ids: no agent has id {unknown}")
    return p


def parse_mission(raw: Any, source: str = "<mission>", sha256: str | None = None) -> Mission:
    """Validate already-parsed YAML data into a :class:`Mission`.

    Raises:
        MissionError: with one line per problem.
    """
    if not isinstance(raw, dict):
        raise MissionError(source, [f"(top level): expected a mapping of fields, got {_short(raw)}"])
    if "fileversion" not in raw:
        raise MissionError(source, ["fileversion: required field is missing (this format: fileversion: 1)"])
    try:
        m = Mission.model_validate(raw)
    except ValidationError as err:
        raise MissionError(source, _format_errors(err)) from None
    problems = _semantic_problems(m)
    if problems:
        raise MissionError(source, problems)
    m.source = source
    m.sha256 = sha256
    m._raw = copy.deepcopy(raw)
    return m


def derive(mission: Mission, overrides: dict[str, Any]) -> Mission:
    """The mission with fields changed by dotted path (``{"controller.variant": "bc"}``),
    validated again from the file's data, so per-variant defaults follow the new variant.

    Raises:
        MissionError: a path crosses a value that is not a section, or the result is invalid.
    """
    raw = copy.deepcopy(mission._raw) if mission._raw else mission.model_dump(by_alias=True)
    src = mission.source or "<mission>"
    for path, value in overrides.items():
        obj: Any = raw
        parts = path.split(".")
        for k, part in enumerate(parts[:-1]):
            nxt = obj.get(part) if isinstance(obj, dict) else None
            if nxt is None and isinstance(obj, dict):
                nxt = obj[part] = {}
            if not isinstance(nxt, dict):
                raise MissionError(src, [f"{'.'.join(parts[:k + 1])}: not a section, cannot set {path}"])
            obj = nxt
        obj[parts[-1]] = value
    m = parse_mission(raw, src, mission.sha256)
    m._overrides = {**mission._overrides, **overrides}
    return m


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission file.

    Raises:
        MissionError: the file cannot be read, is not YAML, or is not a valid mission.
    """
    path = Path(path)
    data, raw = read_yaml(path)
    return parse_mission(raw, str(path), hashlib.sha256(data).hexdigest())


def read_yaml(path: Path, error: Callable[[str, list[str]], Exception] = MissionError) -> tuple[bytes, Any]:
    """A YAML file's bytes and data (mission and study files alike).

    Raises:
        error: (the file's path, one problem) when it cannot be read or is not YAML.
    """
    src = str(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise error(src, [f"cannot read the file: {e.strerror or e}"]) from None
    try:
        return data, yaml.safe_load(data)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(e, "problem", None) or str(e)
        raise error(src, [f"{where}YAML syntax error: {problem}"]) from None


def mission_schema() -> dict[str, Any]:
    """The JSON schema of mission files (for editors)."""
    schema = Mission.model_json_schema(by_alias=True)
    for internal in ("source", "sha256"):  # set on load, not part of the file
        schema["properties"].pop(internal, None)
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "mbc-gcs mission (fileversion 1)"
    return schema
