"""Scenario files: TOML decoded by msgspec into typed structs, every rule checked at load.

`load_scenario(path)` returns a `Scenario` or raises `ScenarioError` whose message names the
field and the rule it broke (``$.gains.sigma: must be in (0, 1], got 1.5``).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path as FsPath
from typing import Annotated, Literal

import msgspec
import numpy as np

from fleet.law import Controller, Gains
from fleet.leader import LeaderParams
from fleet.model import SHIP_MODELS, disturbance_from
from fleet.paths import Circle, Path, Sinusoid, StraightLine, WaypointSpline, path_angle

Pos = Annotated[float, msgspec.Meta(gt=0.0)]
Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]


class ScenarioError(ValueError):
    """A scenario file broke a rule; the message names the field and the rule."""


class _Base(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    pass


class LinePath(_Base, tag="line", tag_field="kind"):
    origin: Vec2 = (0.0, 0.0)
    heading_deg: float = 90.0


class SinusoidPath(_Base, tag="sinusoid", tag_field="kind"):
    amplitude: float
    wavenumber: Pos
    origin: Vec2 = (0.0, 0.0)
    heading_deg: float = 90.0


class CirclePath(_Base, tag="circle", tag_field="kind"):
    radius: Pos
    center: Vec2 = (0.0, 0.0)
    start_deg: float = 0.0
    clockwise: bool = True


class WaypointPath(_Base, tag="waypoints", tag_field="kind"):
    waypoints: list[Vec2]


PathSpec = LinePath | SinusoidPath | CirclePath | WaypointPath


class LeaderSpec(_Base):
    speed: float  # U_1 > 0
    varpi0: float = 0.0


class GainSpec(_Base):
    k_psi: float = 10.0
    K_nu: Mat3 = ((10.0, 0.0, 0.0), (0.0, 10.0, 0.0), (0.0, 0.0, 10.0))
    Gamma: Mat3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    gamma: float = 100.0
    delta_e: float = 1.0
    delta_omega: float = 1.0
    sigma: float = 0.9
    # b_hat under thrust saturation: "none" (the paper's adaptation as printed, the default, so every
    # existing run keeps its numbers) or "freeze" (conditional integration: no update over a step the
    # plant clipped on any axis). Without any limit both are one.
    anti_windup: Literal["freeze", "none"] = "none"


class FormationSpec(_Base):
    """The formation-level strategy (paper, Section 3). "trajectory_tracking": the paper's case, the
    virtual leader moves at U_1 whatever happens and every vessel rebuilds it from the clock.
    "path_following": a leader participant slows the virtual leader for the weakest member and
    broadcasts it (docs/strategic_path_following.md)."""

    strategy: Literal["trajectory_tracking", "path_following"] = "trajectory_tracking"
    kappa: float = 0.8  # how much the leader may slow: U >= (1 - kappa) U_1, in [0, 1)
    lag_scale: float = 1.0  # Delta_L, path-parameter units: the lag at which the leader is half-way slowed
    speed_rate: float = 0.5  # k_L, 1/s: how fast U follows its target U*


class CommsSpec(_Base):
    """Links between the leader and the ships: `range` (m) cuts leader <-> ship i while ship i is
    farther than that from the virtual leader's point p_1 (none: unlimited)."""

    range: float | None = None


class DisturbanceSpec(_Base):
    """Either `vector` [b_x, b_y, b_N] (earth-fixed, N and N m) or `magnitude` + `from_deg`."""

    vector: Vec3 | None = None
    magnitude: float | None = None
    from_deg: float | None = None


class TimingSpec(_Base):
    dt: float = 0.01
    duration: float = 200.0
    mode: Literal["lockstep", "realtime"] = "lockstep"
    speed: float = 1.0  # realtime: simulated seconds per wall second
    deadline_ms: float = 500.0  # lockstep: a vessel later than this is marked stale for the step


class ShipSpec(_Base):
    id: int
    slot: Vec2  # eps_f = [along-track, cross-track]
    eta0: Vec3
    nu0: Vec3 = (0.0, 0.0, 0.0)
    model: str = "cybership2"
    thrust_limit: Vec3 | None = None  # |X|, |Y|, |N| bounds; none in the paper's case


# Faults, validated like the rest.
class KillFault(_Base, tag="kill", tag_field="kind", kw_only=True):
    ship: int | None = None  # the ship whose process it hits (target = "ship")
    t: float
    target: Literal["ship", "leader"] = "ship"  # "leader": the formation leader's process (path following)


class RestartFault(_Base, tag="restart", tag_field="kind", kw_only=True):
    ship: int | None = None  # the ship whose process it hits (target = "ship")
    t: float
    target: Literal["ship", "leader"] = "ship"  # "leader": the formation leader's process (path following)


class FreezeFault(_Base, tag="freeze", tag_field="kind", kw_only=True):
    ship: int | None = None
    t: float
    duration: float
    target: Literal["ship", "leader"] = "ship"


class CommandLossFault(_Base, tag="command_loss", tag_field="kind"):
    ship: int
    t: float
    duration: float
    probability: float
    seed: int = 0


class CommandDelayFault(_Base, tag="command_delay", tag_field="kind"):
    ship: int
    t: float
    duration: float
    delay_ms: float


class LeaderLossFault(_Base, tag="leader_loss", tag_field="kind"):
    """The leader's broadcast lost on its way to ship `ship` (seeded), where the vessel takes it in."""

    ship: int
    t: float
    duration: float
    probability: float
    seed: int = 0


class LeaderDelayFault(_Base, tag="leader_delay", tag_field="kind"):
    ship: int
    t: float
    duration: float
    delay_ms: float


class FeedbackLossFault(_Base, tag="feedback_loss", tag_field="kind"):
    """Ship `ship`'s feedback lost on its way to the leader (seeded), where the leader takes it in."""

    ship: int
    t: float
    duration: float
    probability: float
    seed: int = 0


class FeedbackDelayFault(_Base, tag="feedback_delay", tag_field="kind"):
    ship: int
    t: float
    duration: float
    delay_ms: float


COORDINATION_LINK_FAULTS = (LeaderLossFault, LeaderDelayFault, FeedbackLossFault, FeedbackDelayFault)


class ThrustLimitFault(_Base, tag="thrust_limit", tag_field="kind"):
    ship: int
    t: float
    limit: Vec3


class DisturbanceFault(_Base, tag="disturbance", tag_field="kind"):
    t: float
    magnitude: float
    from_deg: float


class RecorderKillFault(_Base, tag="recorder_kill", tag_field="kind"):
    t: float


FaultSpec = (KillFault | RestartFault | FreezeFault | CommandLossFault | CommandDelayFault | ThrustLimitFault
             | DisturbanceFault | RecorderKillFault | LeaderLossFault | LeaderDelayFault | FeedbackLossFault
             | FeedbackDelayFault)


class RecordingSpec(_Base):
    chunk_size: int = 262144  # bytes per MCAP chunk: what a recorder killed mid-run can lose at most
    foxglove_hz: float = 10.0  # foxglove.PosesInFrame messages per simulated second (0: none)


class Scenario(_Base):
    name: str
    path: PathSpec
    leader: LeaderSpec
    ships: list[ShipSpec]
    description: str = ""
    gains: GainSpec = GainSpec()
    disturbance: DisturbanceSpec = DisturbanceSpec(vector=(0.0, 0.0, 0.0))
    timing: TimingSpec = TimingSpec()
    lost_command: Literal["zero", "hold"] = "zero"
    faults: list[FaultSpec] = []
    recording: RecordingSpec = RecordingSpec()
    formation: FormationSpec = FormationSpec()
    comms: CommsSpec = CommsSpec()

    @property
    def path_following(self) -> bool:
        return self.formation.strategy == "path_following"

    # Derived objects (pure functions of the fields above).
    @property
    def steps(self) -> int:
        return int(round(self.timing.duration / self.timing.dt))

    @property
    def ship_ids(self) -> list[int]:
        return [s.id for s in self.ships]

    def ship(self, ship_id: int) -> ShipSpec:
        for s in self.ships:
            if s.id == ship_id:
                return s
        raise KeyError(ship_id)

    def build_path(self) -> Path:
        return build_path(self.path)

    def b(self) -> np.ndarray:
        d = self.disturbance
        if d.vector is not None:
            return np.array(d.vector, dtype=float)
        return disturbance_from(d.magnitude or 0.0, d.from_deg or 0.0)

    def gain_set(self) -> Gains:
        g = self.gains
        return Gains(g.k_psi, g.K_nu, g.Gamma, g.gamma, g.delta_e, g.delta_omega, g.sigma)

    def controller_of(self, ship_id: int) -> Controller:
        """One vessel's guided-law constants (evaluated on floats)."""
        s = self.ship(ship_id)
        return Controller(self.build_path(), self.leader.speed, s.slot, self.gain_set(), SHIP_MODELS[s.model],
                          self.timing.dt, self.leader.varpi0, self.path_following, self.gains.anti_windup == "freeze")

    def leader_params(self) -> LeaderParams:
        """The formation leader's constants (strategic path following)."""
        f = self.formation
        return LeaderParams(self.build_path(), self.leader.speed, f.kappa, f.lag_scale, f.speed_rate, self.timing.dt,
                            self.leader.varpi0)

    def controller(self, ship_ids: list[int] | None = None) -> Controller:
        """The guided-law constants of the given ships (all if None) for batch evaluation, one row each."""
        ids = self.ship_ids if ship_ids is None else ship_ids
        specs = [self.ship(i) for i in ids]
        return Controller(self.build_path(), self.leader.speed, np.array([s.slot for s in specs]),
                          self.gain_set(), SHIP_MODELS[specs[0].model], self.timing.dt, self.leader.varpi0,
                          self.path_following, self.gains.anti_windup == "freeze")


def build_path(spec: PathSpec) -> Path:
    if isinstance(spec, LinePath):
        return StraightLine(spec.origin, math.radians(spec.heading_deg))
    if isinstance(spec, SinusoidPath):
        return Sinusoid(spec.origin, math.radians(spec.heading_deg), spec.amplitude, spec.wavenumber)
    if isinstance(spec, CirclePath):
        return Circle(spec.center, spec.radius, math.radians(spec.start_deg), spec.clockwise)
    return WaypointSpline(np.array(spec.waypoints))


def _fail(field: str, rule: str) -> None:
    raise ScenarioError(f"$.{field}: {rule}")


def _spd(field: str, m: Mat3) -> None:
    a = np.array(m, dtype=float)
    if not np.allclose(a, a.T, rtol=0, atol=1e-12):
        _fail(field, "must be symmetric")
    if np.linalg.eigvalsh(a).min() <= 0:
        _fail(field, f"must be positive definite (smallest eigenvalue {np.linalg.eigvalsh(a).min():.3g})")


def _positive(field: str, value: float) -> None:
    if not (value > 0 and math.isfinite(value)):
        _fail(field, f"must be > 0, got {value}")


MIN_PATH_SPEED = 1e-2  # |p'| bound for assumption A.1, m per unit of path parameter


MAX_STEPS = 10_000_000  # 28 h at dt = 0.01 s; a run keeps every step's state in memory
MAX_MAGNITUDE = 1e9  # any number in a scenario (m, s, N, gains): beyond this it is a typo, not a ship
MAX_SHIPS = 1000  # a fleet larger than this is not a formation one machine can simulate
MAX_SCENARIO_BYTES = 16 << 20  # a thousand ships with faults take well under 1 MiB
SLOT_TOLERANCE = 1e-9  # m: two slots closer than this in both coordinates are one slot
NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-")
MAX_NAME = 64


def name_problem(name: str) -> str | None:
    """Why `name` cannot name a run (it becomes a directory and a Zenoh key chunk), or None.

    One rule for scenario names and --run-name: 1-64 of letters, digits, '.', '_', '-', starting
    with a letter or digit, no '..': no path separators, wildcards, key-expression or control
    characters, so a run never reaches outside its output directory nor another run's keys."""
    if not 1 <= len(name) <= MAX_NAME:
        return f"must be 1 to {MAX_NAME} characters, got {len(name)}"
    bad = sorted(set(name) - NAME_CHARS)
    if bad:
        return f"may hold only letters, digits, '.', '_' and '-'; got {''.join(bad)!r} in {name!r}"
    if not name[0].isalnum():
        return f"must start with a letter or digit, got {name!r}"
    if ".." in name:
        return f"must not contain '..', got {name!r}"
    return None


def first_duplicate_slot(slots: list[tuple[float, float]], tol: float = SLOT_TOLERANCE) -> tuple[int, int] | None:
    """(i, j), j < i, of the first slot within `tol` of an earlier one in both coordinates, or None.
    O(n): slots are binned on a grid of cell `tol`, so a neighbour can only be in the 3x3 cells around."""
    cells: dict[tuple[int, int], list[int]] = {}
    for i, (x, y) in enumerate(slots):
        cx, cy = math.floor(x / tol), math.floor(y / tol)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for j in cells.get((cx + dx, cy + dy), ()):
                    if abs(slots[j][0] - x) <= tol and abs(slots[j][1] - y) <= tol:
                        return i, j
        cells.setdefault((cx, cy), []).append(i)
    return None


def _finite_numbers(value: object, field: str) -> None:
    """Every float anywhere in the scenario is finite and of sane magnitude (TOML admits nan and inf)."""
    if isinstance(value, float):
        if not (math.isfinite(value) and abs(value) <= MAX_MAGNITUDE):
            _fail(field, f"must be a finite number of magnitude <= {MAX_MAGNITUDE:g}, got {value}")
    elif isinstance(value, msgspec.Struct):
        for name in value.__struct_fields__:
            _finite_numbers(getattr(value, name), f"{field}.{name}" if field else name)
    elif isinstance(value, list | tuple):
        for i, v in enumerate(value):
            _finite_numbers(v, f"{field}[{i}]")


def validate(sc: Scenario) -> Scenario:
    """Rules across fields that the types cannot say. Raises ScenarioError naming the field."""
    _finite_numbers(sc, "")
    g = sc.gains
    if not (0.0 < g.sigma <= 1.0):
        _fail("gains.sigma", f"must be in (0, 1], got {g.sigma}")
    for name in ("k_psi", "gamma", "delta_e", "delta_omega"):
        _positive(f"gains.{name}", getattr(g, name))
    _spd("gains.K_nu", g.K_nu)
    _spd("gains.Gamma", g.Gamma)
    _positive("leader.speed", sc.leader.speed)
    t = sc.timing
    _positive("timing.dt", t.dt)
    _positive("timing.duration", t.duration)
    _positive("timing.speed", t.speed)
    _positive("timing.deadline_ms", t.deadline_ms)
    n = t.duration / t.dt
    if abs(n - round(n)) > 1e-6 * max(1.0, n):
        _fail("timing.duration", f"must be a whole multiple of timing.dt = {t.dt}, got {t.duration}")
    if not (1 <= round(n) <= MAX_STEPS):
        _fail("timing.duration", f"must be 1 to {MAX_STEPS:,} steps of timing.dt = {t.dt}, got {round(n):,}")
    if g.gamma * t.dt > 1.0:
        _fail("gains.gamma", f"gamma * dt must be <= 1 for the sampled collaborator update, got {g.gamma * t.dt}")
    problem = name_problem(sc.name)
    if problem:
        _fail("name", problem)
    if not sc.ships:
        _fail("ships", "needs at least one ship")
    if len(sc.ships) > MAX_SHIPS:
        _fail("ships", f"at most {MAX_SHIPS} ships, got {len(sc.ships)}")
    first_of: dict[int, int] = {}
    for i, s in enumerate(sc.ships):
        if s.id in first_of:
            _fail(f"ships[{i}].id", f"ship ids must be unique, {s.id} is also ships[{first_of[s.id]}].id")
        first_of[s.id] = i
        if s.id < 0:
            _fail(f"ships[{i}].id", f"must be >= 0, got {s.id}")
        if s.model not in SHIP_MODELS:
            _fail(f"ships[{i}].model", f"unknown ship model {s.model!r} (known: {', '.join(SHIP_MODELS)})")
        if s.thrust_limit is not None and min(s.thrust_limit) <= 0:
            _fail(f"ships[{i}].thrust_limit", "every axis limit must be > 0")
    dup = first_duplicate_slot([tuple(s.slot) for s in sc.ships])
    if dup is not None:
        _fail(f"ships[{dup[0]}].slot", f"no two formation slots may be equal (same as ships[{dup[1]}], "
                                       f"within {SLOT_TOLERANCE:g} m)")
    if len({s.model for s in sc.ships}) > 1:
        _fail("ships", "all ships of a scenario share one ship model for now")
    d = sc.disturbance
    if d.vector is None and (d.magnitude is None or d.from_deg is None):
        _fail("disturbance", "give either `vector` or both `magnitude` and `from_deg`")
    if d.vector is not None and (d.magnitude is not None or d.from_deg is not None):
        _fail("disturbance", "give either `vector` or `magnitude` + `from_deg`, not both")
    if isinstance(sc.path, WaypointPath):
        if len(sc.path.waypoints) < 3:
            _fail("path.waypoints", f"a C2 spline needs at least 3 waypoints, got {len(sc.path.waypoints)}")
        w = np.array(sc.path.waypoints)
        if np.any(np.linalg.norm(np.diff(w, axis=0), axis=1) <= 0):
            _fail("path.waypoints", "two consecutive waypoints coincide")
    path = sc.build_path()
    # A.1: |p'| bounded away from zero over everything the leader and the collaborators may visit.
    reach = sc.leader.speed * t.duration
    ws = np.linspace(sc.leader.varpi0 - 100.0, sc.leader.varpi0 + 10 * reach + 100.0, 20001)
    speed = path_angle(path.jet(ws)).speed
    if not np.all(np.isfinite(speed)) or speed.min() < MIN_PATH_SPEED:
        _fail("path", f"|p'| must stay >= {MIN_PATH_SPEED} (regular parameterization, A.1); "
                      f"min {speed.min():.3g} at varpi = {ws[np.argmin(speed)]:.3g}")
    if sc.recording.chunk_size < 1024:
        _fail("recording.chunk_size", f"must be >= 1024 bytes, got {sc.recording.chunk_size}")
    if sc.recording.foxglove_hz < 0:
        _fail("recording.foxglove_hz", f"must be >= 0, got {sc.recording.foxglove_hz}")
    fm = sc.formation
    if not (0.0 <= fm.kappa < 1.0):
        _fail("formation.kappa", f"must be in [0, 1) (the leader never stops), got {fm.kappa}")
    _positive("formation.lag_scale", fm.lag_scale)
    _positive("formation.speed_rate", fm.speed_rate)
    if fm.speed_rate * t.dt > 1.0:
        _fail("formation.speed_rate",
              f"speed_rate * dt must be <= 1 for the sampled leader, got {fm.speed_rate * t.dt}")
    if sc.comms.range is not None:
        _positive("comms.range", sc.comms.range)
    _validate_faults(sc)
    return sc


def _validate_faults(sc: Scenario) -> None:
    ids = set(sc.ship_ids)
    killed: dict[int | str, float] = {}
    for idx, f in sorted(enumerate(sc.faults), key=lambda x: x[1].t):
        where = f"faults[{idx}]"
        if not (0.0 <= f.t < sc.timing.duration):
            _fail(f"{where}.t", f"must be within the run [0, {sc.timing.duration}), got {f.t}")
        ship = getattr(f, "ship", None)
        target = getattr(f, "target", "ship")
        if isinstance(f, PROCESS_FAULT_KINDS):
            if target == "ship" and ship is None:
                _fail(f"{where}.ship", f"a {f.__struct_config__.tag} of a ship needs `ship` (or target = \"leader\")")
            if target == "leader" and ship is not None:
                _fail(f"{where}.ship", "a fault with target = \"leader\" takes no `ship`")
            if target == "leader" and not sc.path_following:
                _fail(f"{where}.target", "there is no leader process unless [formation] strategy = \"path_following\"")
            if target == "leader":
                ship = "leader"  # type: ignore[assignment]  # kill/restart pairing below
        if ship is not None and ship != "leader" and ship not in ids:
            _fail(f"{where}.ship", f"no ship with id {ship} (ships: {sorted(ids)})")
        dur = getattr(f, "duration", None)
        if dur is not None:
            _positive(f"{where}.duration", dur)
        who = "the leader" if ship == "leader" else f"ship {ship}"
        if isinstance(f, KillFault):
            if ship in killed:
                _fail(f"{where}", f"{who} is killed twice without a restart in between")
            killed[ship] = f.t
        if isinstance(f, RestartFault):
            if ship not in killed:
                _fail(f"{where}", f"restart of {who} without an earlier kill")
            del killed[ship]
        if isinstance(f, CommandLossFault | LeaderLossFault | FeedbackLossFault) and not (0.0 <= f.probability <= 1.0):
            _fail(f"{where}.probability", f"must be in [0, 1], got {f.probability}")
        if isinstance(f, CommandDelayFault | LeaderDelayFault | FeedbackDelayFault):
            _positive(f"{where}.delay_ms", f.delay_ms)
        if isinstance(f, COORDINATION_LINK_FAULTS) and not sc.path_following:
            _fail(f"{where}.kind", f"{f.__struct_config__.tag} acts on the leader's links: there are none unless "
                                   "[formation] strategy = \"path_following\"")
        if isinstance(f, ThrustLimitFault) and min(f.limit) <= 0:
            _fail(f"{where}.limit", "every axis limit must be > 0")


def fault_step(t: float, dt: float) -> int:
    """The step a fault due at time t lands on, whatever acts on it (the plant, the launcher, the
    replay): the step k with k dt - dt/2 <= t < k dt + dt/2."""
    k = math.floor(t / dt + 0.5)
    for c in (k, k - 1, k + 1):  # the rounding above may be one off at a boundary
        if c * dt - 0.5 * dt <= t < c * dt + 0.5 * dt:
            return c
    return k


def process_faults(sc: Scenario) -> list[tuple[float, str, int | None, int]]:
    """(t, action, ship, index) of every fault the launcher applies to processes, in time order;
    a freeze becomes a 'freeze' and a 'thaw'."""
    out = []
    for i, f in enumerate(sc.faults):
        pre = "leader_" if getattr(f, "target", "ship") == "leader" else ""
        if isinstance(f, KillFault):
            out.append((f.t, pre + "kill", f.ship, i))
        elif isinstance(f, RestartFault):
            out.append((f.t, pre + "restart", f.ship, i))
        elif isinstance(f, FreezeFault):
            out.append((f.t, pre + "freeze", f.ship, i))
            out.append((min(f.t + f.duration, sc.timing.duration), pre + "thaw", f.ship, i))
        elif isinstance(f, RecorderKillFault):
            out.append((f.t, "recorder_kill", None, i))
    return sorted(out)


PROCESS_FAULT_KINDS = (KillFault, RestartFault, FreezeFault)  # act on a vessel's whole process


def parse_scenario(text: str, source: str = "<scenario>") -> Scenario:
    try:
        tomllib.loads(text)  # syntax errors with their line and column
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: TOML syntax error: {exc}") from None
    try:
        sc = msgspec.toml.decode(text, type=Scenario)
    except msgspec.ValidationError as exc:
        raise ScenarioError(f"{source}: {exc}") from None
    try:
        return validate(sc)
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}") from None


def _toml_string(v: str) -> str:
    """A TOML basic string: any Unicode as is, quote and backslash escaped, control characters as
    \\uXXXX (JSON's \\ud83d-style surrogate pairs are not TOML)."""
    out = []
    for ch in v:
        if ch in ('"', "\\"):
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return _toml_string(v)
    return "[" + ", ".join(_toml_value(x) for x in v) + "]"  # type: ignore[union-attr]


def scenario_toml(sc: Scenario, header: str = "") -> str:
    """The scenario as TOML that `parse_scenario` reads back to an equal scenario (a test checks this
    for every shipped file): what a run records and serves when the command line changed a field."""
    tree = msgspec.to_builtins(sc)
    out = ["# " + "".join(ch if ch.isprintable() else "?" for ch in line) for line in header.splitlines()]
    tables: list[str] = []
    for key, value in tree.items():
        if isinstance(value, dict):
            tables.append(f"\n[{key}]")
            tables += [f"{k} = {_toml_value(v)}" for k, v in value.items() if v is not None]
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            for item in value:
                tables.append(f"\n[[{key}]]")
                tables += [f"{k} = {_toml_value(v)}" for k, v in item.items() if v is not None]
        elif value is not None and value != []:
            out.append(f"{key} = {_toml_value(value)}")
    return "\n".join(out + tables) + "\n"


def with_overrides(sc: Scenario, source: str, **timing: object) -> tuple[Scenario, str]:
    """The scenario with [timing] fields set on the command line (None: keep), re-validated, and its
    TOML text (what the run records and serves to the vessels)."""
    given = {k: v for k, v in timing.items() if v is not None}
    flags = " ".join(f"--{k} {v}" for k, v in given.items())
    try:
        new = msgspec.structs.replace(sc, timing=msgspec.structs.replace(sc.timing, **given))
        validate(msgspec.convert(msgspec.to_builtins(new), Scenario))  # the types' own rules too
    except (ScenarioError, msgspec.ValidationError) as exc:
        raise ScenarioError(f"{source} with {flags}: {exc}") from None
    text = scenario_toml(new, f"{source}, with {flags} set on the command line")
    if parse_scenario(text, source) != new:  # what the run records must be what it runs
        raise RuntimeError(f"internal error: the TOML of {source} with {flags} does not read back equal")
    return new, text


def load_scenario(path: str | FsPath) -> tuple[Scenario, str]:
    """Read, decode and validate a scenario file; returns the scenario and its text."""
    p = FsPath(path)
    try:
        with p.open("rb") as f:
            raw = f.read(MAX_SCENARIO_BYTES + 1)
    except OSError as exc:
        raise ScenarioError(f"{p}: cannot read scenario file: {exc.strerror or exc}") from None
    if len(raw) > MAX_SCENARIO_BYTES:
        raise ScenarioError(f"{p}: a scenario file is at most {MAX_SCENARIO_BYTES >> 20} MiB")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise ScenarioError(f"{p}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at line {line}); "
                            "TOML files are UTF-8") from None
    return parse_scenario(text, str(p)), text


def default_scenario_path() -> FsPath:
    return FsPath(__file__).resolve().parent.parent / "scenarios" / "paper.toml"
